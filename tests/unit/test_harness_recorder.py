"""The recorder's ring buffer (last ~6 s), its stride, and the goal colours by log-probability."""

from __future__ import annotations

import tempfile
from pathlib import Path
from types import SimpleNamespace

import numpy as np
import pytest

from clients.harness.agents import FAIL_SAFE, AgentStep
from clients.harness.episode import Hooks
from clients.harness.recorder import GOAL_RGB, EpisodeRecorder, dots, goal_colours


class FakeEnv:
    """Counts scene descriptions (the snapshot's only call into the simulator)."""

    def __init__(self) -> None:
        self.calls = 0

    def scene_description(self):
        self.calls += 1
        return SimpleNamespace(n=self.calls)


def test_clip_keeps_the_last_six_seconds_at_every_second_step():
    rec = EpisodeRecorder.clip()
    assert rec.ring and rec.every == 2 and rec.max_frames == 60
    env = FakeEnv()
    for step in range(500):
        rec(env, SimpleNamespace(step=step), AgentStep(control=FAIL_SAFE))
    assert env.calls == 250  # only at the stride
    assert len(rec) == 60
    steps = [s.obs.step for s in rec._snaps]
    assert steps == list(range(500 - 120, 500, 2))
    rec.on_end(env, SimpleNamespace(step=500))
    assert len(rec) == 60 and rec._snaps[-1].obs.step == 500


def _obs(step: int, speed_mps: float) -> SimpleNamespace:
    return SimpleNamespace(step=step, ego=SimpleNamespace(speed_mps=speed_mps))


def test_a_clip_of_a_car_that_stopped_for_good_shows_the_stop_not_the_timeout(monkeypatch):
    rec = EpisodeRecorder.clip()
    env = FakeEnv()
    # drives until step 300, stands still from 300 to the timeout at 1500
    for step in range(1500):
        rec(env, _obs(step, 5.0 if step < 300 else 0.0), AgentStep(control=FAIL_SAFE))
    composed = []
    monkeypatch.setattr(
        rec, "compose_snapshot", lambda snap: composed.append(snap.obs.step) or np.zeros((4, 4, 3), np.uint8)
    )
    # the stuck interval starts at 300 (the diagnosis's failure step): the frozen copy covers it
    assert rec._covering(300) is not None
    rec.save_gif(tmp := Path(tempfile.mkdtemp()) / "c.gif", failure_step=300)
    assert tmp.exists() and composed[0] <= 300 - 10 and 300 + 90 <= composed[-1] <= 302 + 100
    # a failure inside the ring (e.g. the last step) uses the ring
    assert rec._covering(1490) is None and rec._covering(None) is None
    composed.clear()
    rec.save_gif(tmp, failure_step=1490)
    assert composed == list(range(1500 - 120, 1500, 2))


def test_default_recorder_keeps_the_first_frames():
    rec = EpisodeRecorder(every=3, max_frames=5)
    env = FakeEnv()
    for step in range(100):
        rec(env, SimpleNamespace(step=step), AgentStep(control=FAIL_SAFE))
    assert [s.obs.step for s in rec._snaps] == [0, 3, 6, 9, 12]
    rec.on_end(env, SimpleNamespace(step=100))  # only ring recorders keep the end
    assert len(rec) == 5
    with pytest.raises(ValueError):
        EpisodeRecorder(every=0)


def test_hooks_do_not_force_camera_rendering():
    assert Hooks(EpisodeRecorder.clip(), EpisodeRecorder()).needs_camera is False
    assert Hooks(EpisodeRecorder.clip(), lambda env, obs, answer: None).needs_camera is True


def test_goal_colours_follow_viridis_over_the_frame_range():
    c = goal_colours(np.array([-5.0, -1.0, -3.0]), 3)
    assert c.dtype == np.uint8 and c.shape == (3, 3)
    np.testing.assert_array_equal(c[0], [68, 1, 84])  # viridis(0): least likely, dark purple
    np.testing.assert_array_equal(c[1], [253, 231, 37])  # viridis(1): most likely, yellow
    assert c[2, 1] > c[0, 1] and c[2, 1] < c[1, 1]
    same = goal_colours(np.zeros(4), 4)
    assert (same == same[0]).all() and tuple(same[0]) == (253, 231, 37)
    assert (goal_colours(None, 2) == GOAL_RGB).all()
    assert (goal_colours(np.zeros(3), 2) == GOAL_RGB).all()  # mismatched length: plain


def test_dots_paint_in_bounds_only():
    image = np.zeros((10, 10, 3), dtype=np.uint8)
    uv = np.array([[0.2, 0.4], [5.0, 5.0], [np.nan, 1.0], [50.0, 3.0]])
    dots(image, uv, np.array([[1, 2, 3], [4, 5, 6], [7, 8, 9], [9, 9, 9]]), radius=1)
    assert tuple(image[0, 0]) == (1, 2, 3) and tuple(image[1, 1]) == (1, 2, 3)
    assert tuple(image[6, 6]) == (4, 5, 6) and tuple(image[4, 4]) == (4, 5, 6)
    assert not (image == 9).any() and not (image == 7).any()
