"""Actuation map: physical <-> normalised round trips, clipping, pedal logic, JSON files."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from services.core.actuation import DEFAULT_ACTUATION_PATH, ActuationMap, ActuationParams
from services.core.types import NormalisedControl

AMAP = ActuationMap(ActuationParams())


@settings(max_examples=200, deadline=None)
@given(speed=st.floats(0.0, 40.0), frac=st.floats(0.0, 1.0), steer_frac=st.floats(-1.0, 1.0))
def test_physical_normalised_physical_round_trip(speed: float, frac: float, steer_frac: float) -> None:
    """Inside the feasible range the map is invertible."""
    lo, hi = AMAP.accel_limits_mps2(speed)
    accel = lo + frac * (hi - lo)
    steer = steer_frac * AMAP.params.max_steer_rad
    cmd = AMAP.to_normalised(accel, steer, speed)
    assert cmd.throttle == 0.0 or cmd.brake == 0.0  # never both pedals
    back_accel, back_steer = AMAP.to_physical(cmd, speed)
    assert back_accel == pytest.approx(accel, abs=1e-9)
    assert back_steer == pytest.approx(steer, abs=1e-12)


@settings(max_examples=100, deadline=None)
@given(
    throttle=st.floats(0.0, 1.0),
    brake=st.floats(0.0, 1.0),
    steer=st.floats(-1.0, 1.0),
    speed=st.floats(0, 40),
)
def test_normalised_physical_normalised_round_trip(
    throttle: float, brake: float, steer: float, speed: float
) -> None:
    """A single-pedal command survives normalised -> physical -> normalised."""
    cmd = NormalisedControl(throttle=throttle, brake=0.0, steer=steer) if throttle >= brake else None
    cmd = cmd or NormalisedControl(throttle=0.0, brake=brake, steer=steer)
    back = AMAP.to_normalised(*AMAP.to_physical(cmd, speed), speed)
    assert back.throttle == pytest.approx(cmd.throttle, abs=1e-9)
    assert back.brake == pytest.approx(cmd.brake, abs=1e-9)
    assert back.steer == pytest.approx(cmd.steer, abs=1e-12)


def test_model_values() -> None:
    p = AMAP.params
    v = 10.0
    coast = -(p.drag_per_m * v**2 + p.rolling_mps2)
    assert AMAP.coast_accel_mps2(v) == pytest.approx(coast)
    assert AMAP.coast_accel_mps2(0.0) == 0.0  # no rolling resistance at standstill
    assert AMAP.accel_limits_mps2(v) == pytest.approx(
        (coast - p.brake_gain_mps2, coast + p.throttle_gain_mps2)
    )
    assert AMAP.to_physical(NormalisedControl(1.0, 0.0, -1.0), v) == pytest.approx(
        (p.throttle_gain_mps2 + coast, -p.max_steer_rad)
    )
    assert AMAP.to_physical(NormalisedControl(0.0, 1.0, 0.5), 0.0) == pytest.approx((-p.brake_gain_mps2, 0.3))


def test_pedal_choice_around_the_coast_acceleration() -> None:
    v = 15.0
    coast = AMAP.coast_accel_mps2(v)
    at = AMAP.to_normalised(coast, 0.0, v)
    assert (at.throttle, at.brake) == (0.0, 0.0)
    below = AMAP.to_normalised(coast - 0.4, 0.0, v)
    assert below.throttle == 0.0 and below.brake == pytest.approx(0.4 / AMAP.params.brake_gain_mps2)
    # a small deceleration milder than drag still needs throttle
    above = AMAP.to_normalised(coast + 0.1, 0.0, v)
    assert above.brake == 0.0 and above.throttle == pytest.approx(0.1 / AMAP.params.throttle_gain_mps2)


def test_clipping_outside_the_feasible_range() -> None:
    v = 5.0
    lo, hi = AMAP.accel_limits_mps2(v)
    high = AMAP.to_normalised(hi + 3.0, 2.0, v)
    assert (high.throttle, high.brake, high.steer) == (1.0, 0.0, 1.0)
    low = AMAP.to_normalised(lo - 3.0, -2.0, v)
    assert (low.throttle, low.brake, low.steer) == (0.0, 1.0, -1.0)
    # saturated commands map back to the limits
    assert AMAP.to_physical(high, v) == pytest.approx((hi, AMAP.params.max_steer_rad))
    assert AMAP.to_physical(low, v) == pytest.approx((lo, -AMAP.params.max_steer_rad))


def test_array_variants_broadcast_and_match_scalar() -> None:
    rng = np.random.default_rng(0)
    accel = rng.uniform(-12, 6, (4, 5))
    steer = rng.uniform(-1, 1, (4, 5))
    speed = rng.uniform(0, 30, (5,))
    cmds = AMAP.to_normalised_array(accel, steer, speed)
    assert cmds.shape == (4, 5, 3)
    assert np.all((cmds[..., :2] >= 0) & (cmds[..., :2] <= 1)) and np.all(np.abs(cmds[..., 2]) <= 1)
    cmd = AMAP.to_normalised(float(accel[2, 3]), float(steer[2, 3]), float(speed[3]))
    np.testing.assert_allclose(cmds[2, 3], [cmd.throttle, cmd.brake, cmd.steer], atol=1e-15)
    phys = AMAP.to_physical_array(cmds, speed)
    assert phys.shape == (4, 5, 2)
    np.testing.assert_allclose(phys[2, 3], AMAP.to_physical(cmd, float(speed[3])), atol=1e-12)
    with pytest.raises(ValueError, match=r"\(\.\.\., 3\)"):
        AMAP.to_physical_array(np.zeros((4, 2)), 1.0)


def test_non_finite_scalar_input_is_rejected() -> None:
    with pytest.raises(ValueError, match="accel_mps2"):
        AMAP.to_normalised(float("nan"), 0.0, 1.0)
    with pytest.raises(ValueError, match="speed_mps"):
        AMAP.to_normalised(0.0, 0.0, float("inf"))


def test_default_file_holds_the_documented_defaults() -> None:
    assert DEFAULT_ACTUATION_PATH.is_file()
    params = ActuationMap.default().params
    assert params == ActuationParams(
        throttle_gain_mps2=4.0,
        brake_gain_mps2=8.0,
        max_steer_rad=0.6,
        drag_per_m=0.0005,
        rolling_mps2=0.1,
        source=params.source,
    )
    assert params.source.startswith("default, uncalibrated")


def test_save_and_load_round_trip(tmp_path: Path) -> None:
    amap = ActuationMap(ActuationParams(3.1, 7.2, 0.55, 0.0007, 0.05, source="fit 2026-01-01"))
    target = tmp_path / "sub" / "actuation.json"
    amap.save(target)
    assert ActuationMap.from_file(target).params == amap.params
    assert ActuationMap.default(target).params == amap.params  # the default path can be overridden
    assert json.loads(target.read_text())["max_steer_rad"] == 0.55
    assert list(target.parent.iterdir()) == [target]  # no temporary files left behind


@pytest.mark.parametrize(
    ("content", "message"),
    [
        ("{not json", "cannot read"),
        ("[1, 2]", "JSON object"),
        ('{"throttle_gain_mps2": 4.0}', "missing keys"),
        (None, "unknown keys"),
        (None, "must be a number"),
        (None, "must be > 0"),
        (None, "must be >= 0"),
        (None, "must be finite"),
    ],
)
def test_bad_files_are_rejected_with_clear_errors(tmp_path: Path, content: str | None, message: str) -> None:
    good = ActuationParams().to_dict()
    if content is None:
        changes = {
            "unknown keys": {"extra": 1.0},
            "must be a number": {"brake_gain_mps2": "8"},
            "must be > 0": {"max_steer_rad": 0.0},
            "must be >= 0": {"drag_per_m": -1e-3},
            "must be finite": {"rolling_mps2": float("nan")},
        }[message]
        content = json.dumps({**good, **changes})
    path = tmp_path / "bad.json"
    path.write_text(content)
    with pytest.raises(ValueError, match=message) as info:
        ActuationMap.from_file(path)
    assert str(path) in str(info.value)


def test_missing_file_raises_file_not_found(tmp_path: Path) -> None:
    with pytest.raises(FileNotFoundError):
        ActuationMap.from_file(tmp_path / "absent.json")
