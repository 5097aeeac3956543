"""One ``dgp eval --out`` folder, one configuration: another agent, deadline or step limit is
refused before anything runs, and services answering with other models stop the run before a
mixed record is stored."""

from __future__ import annotations

import json

import pytest

from clients.harness.eval import main as eval_main
from clients.harness.metrics import EpisodeRecord, EpisodeStore
from clients.harness.run_config import RUN_FILE, RunConfigError, check_model_versions, check_run_config

CONFIG = {"agent": "dgp", "deadline_ms": 100.0, "max_steps": None}


def test_the_first_run_pins_its_configuration_and_the_same_one_may_resume(tmp_path) -> None:
    check_run_config(tmp_path, CONFIG)
    assert json.loads((tmp_path / RUN_FILE).read_text()) == {**CONFIG, "model_versions": {}}
    check_run_config(tmp_path, dict(CONFIG))  # a resume


@pytest.mark.parametrize(
    ("change", "text"),
    [({"agent": "cil"}, "agent 'dgp' (now 'cil')"), ({"deadline_ms": 50.0}, "deadline_ms 100.0 (now 50.0)")],
)
def test_another_configuration_is_refused_unless_fresh(tmp_path, change, text) -> None:
    check_run_config(tmp_path, CONFIG)
    with pytest.raises(
        RunConfigError, match=r"another configuration: " + text.replace("(", r"\(").replace(")", r"\)")
    ):
        check_run_config(tmp_path, {**CONFIG, **change})
    check_run_config(tmp_path, {**CONFIG, **change}, fresh=True)
    assert json.loads((tmp_path / RUN_FILE).read_text())[next(iter(change))] == next(iter(change.values()))


def test_a_folder_from_before_run_json_with_another_agents_episodes_is_refused(tmp_path) -> None:
    EpisodeStore(tmp_path).write(EpisodeRecord("hills", 0, 0, "expert", True, "success", 0, 0, 10.0, 5))
    with pytest.raises(RunConfigError, match="episodes of agent\\(s\\) expert"):
        check_run_config(tmp_path, CONFIG)
    check_run_config(tmp_path, {**CONFIG, "agent": "expert"})


def test_the_first_episode_pins_the_model_versions_and_others_stop_the_run(tmp_path) -> None:
    check_run_config(tmp_path, CONFIG)
    check_model_versions(tmp_path, {})  # an agent without models pins nothing
    versions = {"perception": "perception-aaa", "goal-flow": "goal-flow-bbb"}
    check_model_versions(tmp_path, versions)
    check_model_versions(tmp_path, dict(versions))
    with pytest.raises(RunConfigError, match="now answer with models"):
        check_model_versions(tmp_path, {**versions, "goal-flow": "goal-flow-ccc"})
    with pytest.raises(RunConfigError, match="now answer with models"):
        check_model_versions(tmp_path, {"goal-flow": "goal-flow-bbb"})  # perception missing
    # a model the pin lacks (an older harness did not record it) joins the pin
    check_model_versions(tmp_path, {**versions, "occupancy": "occupancy-ddd"})
    with pytest.raises(RunConfigError, match="now answer with models"):
        check_model_versions(tmp_path, {**versions, "occupancy": "occupancy-eee"})


def test_dgp_eval_refuses_a_second_agent_in_the_same_out_before_driving(tmp_path, capsys) -> None:
    args = ["--suite", "hills", "--seeds", "1", "--routes", "0", "--max-steps", "5", "--quiet", "--no-video"]
    assert eval_main([*args, "--agent", "expert", "--out", str(tmp_path)]) == 0
    assert eval_main([*args, "--agent", "route-mpc", "--out", str(tmp_path)]) == 2
    assert "another configuration: agent 'expert' (now 'route-mpc')" in capsys.readouterr().err
    assert {r.agent for r in EpisodeStore(tmp_path).load_all()} == {"expert"}
