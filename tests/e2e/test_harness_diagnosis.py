"""Diagnosis end to end on the built-in simulator: short episodes that time out (the expert,
moving: ``slow``), one that stands still on a free road (``stuck_free``) and one under
deadline-miss brakes (``fail_safe``); a clip of the failure and report.md with the failure table."""

from __future__ import annotations

from PIL import Image

from clients.harness.agents import FAIL_SAFE, AgentStep, ExpertAgent
from clients.harness.episode import run_episode
from clients.harness.recorder import EpisodeRecorder
from clients.harness.report import write_report


class BrakeAgent:
    """Stands still: full brake every step (flagged as a deadline miss when ``missed``); keeps
    the episode ids it was given."""

    needs_camera = False

    def __init__(self, missed: bool = False) -> None:
        self.missed = missed
        self.name = "brake"
        self.episode_ids: list[str] = []

    def reset(self, env, context) -> None:
        self.episode_ids.append(context.episode_id)

    def act(self, obs) -> AgentStep:
        return AgentStep(control=FAIL_SAFE, fail_safe=self.missed)

    def close(self) -> None:
        pass


def test_timeouts_are_diagnosed_with_a_clip_and_a_report(tmp_path):
    clip = EpisodeRecorder.clip()
    expert = run_episode("hills", 0, 0, ExpertAgent(), max_steps=60, hook=clip)
    assert expert.termination == "timeout" and not expert.success
    assert expert.cause == "slow" and expert.failure_step == 60
    assert expert.collision is None and expert.stuck_intervals == [] and expert.fail_safe_streaks == []
    assert expert.lane_invasions_detail == [] and expert.service_fail_safes == 0
    assert 0.0 < expert.route_progress < 1.0
    assert len(clip) == 31  # 60 steps at every 2nd, plus the final state
    gif = clip.save_gif(tmp_path / "clips" / f"{expert.key}.gif")
    with Image.open(gif) as im:
        assert im.n_frames == 31 and im.size == (256 + 144, 144)

    stuck = run_episode("hills", 0, 0, BrakeAgent(), max_steps=130, render=False)
    assert stuck.cause == "stuck_free" and stuck.failure_step == 1
    (interval,) = stuck.stuck_intervals
    assert interval["start_step"] == 1 and interval["steps"] == 130 and interval["blocked"] is False

    missed = run_episode(
        "hills", 0, 0, BrakeAgent(missed=True), max_steps=130, render=False, infrastructure_streak_steps=1000
    )
    assert missed.cause == "fail_safe" and missed.deadline_misses == 130
    assert missed.fail_safe_streaks == [{"start_step": 0, "steps": 130}]

    md = write_report(tmp_path, agent="expert", records=[expert, stuck, missed]).read_text()
    assert "| hills | 3 | 0 | 0 | 0 | 1 | 1 | 1 | 0 | 0 |" in md  # failed, then CAUSES in order
    assert f"[clip](clips/{expert.key}.gif)" in md
    assert "**stuck_free** at step 1 (0.05 s)" in md and "free road ahead" in md


def test_two_runs_of_one_episode_get_different_episode_ids():
    agent = BrakeAgent()
    first = run_episode("hills", 0, 0, agent, max_steps=2, render=False)
    run_episode("hills", 0, 0, agent, max_steps=2, render=False)
    a, b = agent.episode_ids
    assert a != b and a.startswith(first.key + "-") and b.startswith(first.key + "-")


def test_no_control_for_two_seconds_ends_the_episode_as_an_infrastructure_failure_rerun_on_resume(tmp_path):
    from clients.harness.episode import INFRASTRUCTURE_STREAK_STEPS
    from clients.harness.metrics import EpisodeStore

    down = run_episode("hills", 0, 0, BrakeAgent(missed=True), max_steps=1500, render=False)
    assert down.termination == "infrastructure" and not down.success
    assert down.steps == INFRASTRUCTURE_STREAK_STEPS == 40 and down.cause == "infrastructure"
    store = EpisodeStore(tmp_path)
    store.write(down)
    assert not store.has("hills", 0, 0)  # a resumed evaluation drives it again
    assert store.load_all() == [] and [r.key for r in store.load_all(infrastructure=True)] == [down.key]
    fine = run_episode("hills", 0, 0, BrakeAgent(), max_steps=3, render=False)
    store.write(fine)  # the rerun replaces it
    assert store.has("hills", 0, 0) and store.load_all()[0].termination == "timeout"
