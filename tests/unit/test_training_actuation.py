"""``dgp train actuation``: windows, the fit on synthetic and collected data, the CLI, and the mpc
service's choice of actuation file."""

from __future__ import annotations

import json
import logging
from pathlib import Path

import numpy as np
import pytest

from clients.harness import collect
from clients.harness.dataset import load_episode, read_manifest, split_episodes
from services.core.actuation import ActuationMap, ActuationParams, shipped_actuation_path
from training import actuation as ta

WRONG = ActuationParams(1.0, 20.0, 1.0, 0.005, 1.0, source="deliberately wrong")


@pytest.fixture(scope="module")
def dataset(tmp_path_factory: pytest.TempPathFactory) -> Path:
    root = tmp_path_factory.mktemp("actdata")
    argv = ["--town", "town01", "--episodes", "2", "--max-steps", "60", "--no-images", "--out", str(root)]
    assert collect.main(argv) == 0
    return root


def _smooth(rng: np.random.Generator, n: int, lo: float, hi: float) -> np.ndarray:
    """A smooth random signal spanning [lo, hi] (a leaky random walk, rescaled)."""
    z, out = 0.0, np.empty(n)
    for i in range(n):
        z += 0.3 * rng.normal() - 0.015 * z
        out[i] = z
    return lo + (hi - lo) * (out - out.min()) / (np.ptp(out) + 1e-12)


def _synthetic_episode(
    true: ActuationParams, steps: int = 500, seed: int = 0
) -> tuple[np.ndarray, np.ndarray]:
    """States ``(T, 4)`` and commands ``(T, 3)`` of a vehicle driven through the map ``true``."""
    rng = np.random.default_rng(seed)
    lon, steer = _smooth(rng, steps, -0.6, 1.0), _smooth(rng, steps, -0.7, 0.7)
    controls = np.column_stack([np.maximum(lon, 0.0), np.maximum(-lon, 0.0), steer])
    one = ta.Windows(
        np.array([[3.0, -2.0, 5.0, 0.4]]), controls[None, :-1], np.zeros((1, steps - 1, 4)), 0.05
    )
    states = np.vstack([one.x0, ta.simulate(true, one)[0]])
    return states, controls


def test_windows_pair_each_command_with_the_state_it_produced():
    states = np.arange(40.0).reshape(10, 4)
    controls = np.arange(30.0).reshape(10, 3)
    w = ta.make_windows(states, controls, horizon=3, stride=2, dt_s=0.1)
    assert len(w) == 4 and w.horizon == 3 and w.dt_s == 0.1  # starts 0, 2, 4, 6 (6 + 3 <= 9)
    np.testing.assert_array_equal(w.x0[1], states[2])
    np.testing.assert_array_equal(w.controls[1], controls[2:5])
    np.testing.assert_array_equal(w.targets[1], states[3:6])
    states[4, 0] = np.nan  # windows touching a non-finite state are dropped
    assert len(ta.make_windows(states, controls, horizon=3, stride=2)) == 2
    assert len(ta.make_windows(states[:3], controls[:3], horizon=3)) == 0


def test_fit_recovers_the_parameters_that_generated_the_motion():
    true = ActuationParams(3.3, 7.1, 0.52, 0.0008, 0.2, source="truth")
    states, controls = _synthetic_episode(true)
    assert states[:, 2].min() >= 0.0 and np.ptp(states[:, 2]) > 5.0  # a range of speeds excites the drag
    windows = ta.make_windows(states, controls, horizon=20, stride=2)
    fitted, info = ta.fit(windows, WRONG)
    for name in ta.PARAM_NAMES:
        assert getattr(fitted, name) == pytest.approx(getattr(true, name), rel=1e-3, abs=1e-6), name
    assert info["cost_final"] < 1e-12 * info["cost_initial"] and info["at_bounds"] == []
    errors = ta.rollout_errors(fitted, windows)
    assert errors["position_rmse_m"] < 1e-6 and errors["horizon_s"] == pytest.approx(1.0)
    assert ta.rollout_errors(WRONG, windows)["position_rmse_m"] > 0.5


def test_windows_use_the_applied_commands(dataset: Path):
    name = read_manifest(dataset)["episodes"][0]["name"]
    ep = load_episode(dataset, name, images=False)
    assert np.abs(ep["applied_controls"] - ep["expert_controls"]).max() > 0.01  # collected with noise
    w = ta.load_windows(dataset, [name], horizon=20, stride=1)
    np.testing.assert_allclose(w.controls[:, 0], ep["applied_controls"][: len(w)])
    np.testing.assert_allclose(w.x0, ep["ego_states"][: len(w)])


def test_train_on_collected_data_beats_the_wrong_start_and_writes_a_loadable_map(
    dataset: Path, tmp_path: Path
):
    init = tmp_path / "wrong.json"
    ActuationMap(WRONG).save(init)
    out = tmp_path / "actuation.json"
    argv = ["--data", str(dataset), "--out", str(out), "--init", str(init), "--stride", "1", "--quiet"]
    assert ta.main(argv) == 0
    fitted = ActuationMap.from_file(out).params
    assert str(dataset) in fitted.source and "held-out" in fitted.source
    metrics = json.loads(ta.metrics_path(out).read_text())
    assert metrics["controls"] == "applied_controls" and metrics["horizon_steps"] == 20
    _, held_names = split_episodes(read_manifest(dataset))
    assert metrics["held_out_episodes"] == held_names
    held = metrics["held_out"]
    assert set(held) == {"fitted", "default", "initial"}
    for key in ("position_rmse_m", "speed_rmse_mps"):
        assert held["fitted"][key] < held["initial"][key], key
    assert metrics["train"]["fitted"]["position_rmse_m"] < metrics["train"]["initial"]["position_rmse_m"]
    assert metrics["params"]["fitted"]["max_steer_rad"] == pytest.approx(fitted.max_steer_rad)
    assert metrics["fit"]["cost_final"] < metrics["fit"]["cost_initial"]


def test_cli_errors(dataset: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str]):
    assert ta.main(["--data", str(tmp_path / "absent"), "--out", str(tmp_path / "a.json"), "--quiet"]) == 2
    assert "dgp collect" in capsys.readouterr().err
    argv = ["--data", str(dataset), "--out", str(tmp_path / "a.json"), "--horizon", "80", "--quiet"]
    assert ta.main(argv) == 2
    assert "shorter than --horizon + 1 = 81 steps" in capsys.readouterr().err
    assert not (tmp_path / "a.json").exists()
    for bad in (["--controls", "clean"], ["--horizon", "0"], ["--yaw-weight", "-1"], ["--loss", "l1"]):
        with pytest.raises(SystemExit) as exc:
            ta.parse_args(bad)
        assert exc.value.code == 2, bad


def test_mpc_service_prefers_the_override_then_the_calibration_then_the_defaults(
    tmp_path: Path, caplog: pytest.LogCaptureFixture
):
    from services.mpc.service import MpcSettings, load_actuation

    default, calibrated, override = tmp_path / "default.json", tmp_path / "cal.json", tmp_path / "mine.json"
    ActuationMap(ActuationParams(source="defaults")).save(default)
    ActuationMap(ActuationParams(max_steer_rad=0.5, source="override")).save(override)
    paths = {"calibrated": calibrated, "default": default}
    with caplog.at_level(logging.WARNING, logger="dgp.mpc"):
        amap, path = load_actuation(MpcSettings(), **paths)
    assert path == default and amap.params.source == "defaults" and "UNCALIBRATED" in caplog.text
    assert shipped_actuation_path(calibrated, default) == default
    ActuationMap(ActuationParams(max_steer_rad=0.55, source="fit")).save(calibrated)
    caplog.clear()
    with caplog.at_level(logging.WARNING, logger="dgp.mpc"):
        amap, path = load_actuation(MpcSettings(), **paths)
    assert path == calibrated and amap.params.max_steer_rad == 0.55 and not caplog.text
    amap, path = load_actuation(MpcSettings(actuation=str(override)), **paths)
    assert path == override and amap.params.source == "override"
    with pytest.raises(FileNotFoundError):  # a named file that is absent is an error, not a fallback
        load_actuation(MpcSettings(actuation=str(tmp_path / "absent.json")), **paths)
