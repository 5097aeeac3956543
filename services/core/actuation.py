"""Actuation map: physical commands ``[accel_mps2, steer_rad]`` <-> normalised throttle/brake/steer.

Parametric model (parameters in :class:`ActuationParams`), at speed ``v >= 0`` [m/s]:

    coast(v)  = -(drag_per_m * v^2 + rolling_mps2 * [v > v_moving])      acceleration with no pedal
    accel     = throttle_gain_mps2 * throttle - brake_gain_mps2 * brake + coast(v)
    steer_rad = max_steer_rad * steer

with ``throttle, brake in [0, 1]`` (never both non-zero), ``steer in [-1, 1]`` (positive turns left)
and ``v_moving = 0.01 m/s`` (a standing vehicle has no rolling resistance). The inverse,
:meth:`ActuationMap.to_normalised`, asks for throttle when the wanted acceleration is at or above
the coast acceleration and for brake below it:

    throttle = clip((a - coast(v)) / throttle_gain_mps2, 0, 1)    if a >= coast(v)
    brake    = clip((coast(v) - a) / brake_gain_mps2, 0, 1)       if a <  coast(v)
    steer    = clip(steer_rad / max_steer_rad, -1, 1)

so physical -> normalised -> physical is the identity inside the feasible range
``coast(v) - brake_gain_mps2 <= a <= coast(v) + throttle_gain_mps2``, ``|steer_rad| <= max_steer_rad``
(see :meth:`ActuationMap.accel_limits_mps2`) and saturates outside it. :meth:`ActuationMap.to_physical`
returns the *commanded* acceleration; a kinematic model must still stop the speed at zero.

Parameters are stored as JSON (SI units in the key names, plus a free-text ``source``); the
shipped ``models/actuation_default.json`` holds defaults to use until a calibration exists, and
``dgp train actuation`` writes the calibration fitted on demonstrations to ``models/actuation.json``
(:data:`CALIBRATED_ACTUATION_PATH`). :meth:`ActuationMap.shipped` loads the calibration when that
file exists and the defaults otherwise.

>>> amap = ActuationMap(ActuationParams())
>>> cmd = amap.to_normalised(accel_mps2=1.0, steer_rad=0.3, speed_mps=10.0)
>>> round(cmd.throttle, 6), cmd.brake, round(cmd.steer, 6)
(0.2875, 0.0, 0.5)
>>> [round(v, 9) for v in amap.to_physical(cmd, speed_mps=10.0)]
[1.0, 0.3]
"""

from __future__ import annotations

import json
import math
import os
import tempfile
from dataclasses import asdict, dataclass, fields
from pathlib import Path
from typing import Any

import numpy as np

from services.core.paths import MODELS_DIR
from services.core.types import NormalisedControl

__all__ = [
    "CALIBRATED_ACTUATION_PATH",
    "DEFAULT_ACTUATION_PATH",
    "MOVING_SPEED_MPS",
    "ActuationMap",
    "ActuationParams",
    "shipped_actuation_path",
]

DEFAULT_ACTUATION_PATH = MODELS_DIR / "actuation_default.json"
"""The shipped default parameters (``<repo>/models/actuation_default.json``)."""
CALIBRATED_ACTUATION_PATH = DEFAULT_ACTUATION_PATH.with_name("actuation.json")
"""The fitted parameters written by ``dgp train actuation`` (``<repo>/models/actuation.json``)."""
MOVING_SPEED_MPS = 0.01
"""Speed [m/s] above which rolling resistance acts."""


def shipped_actuation_path(
    calibrated: str | os.PathLike[str] = CALIBRATED_ACTUATION_PATH,
    default: str | os.PathLike[str] = DEFAULT_ACTUATION_PATH,
) -> Path:
    """The parameters file to use when none is named: ``calibrated`` if it exists, else ``default``."""
    return Path(calibrated) if Path(calibrated).is_file() else Path(default)


@dataclass(frozen=True)
class ActuationParams:
    """Parameters of the actuation model (see the module docstring for the equations).

    Attributes:
        throttle_gain_mps2: acceleration at full throttle, before drag and rolling [m/s^2] (> 0).
        brake_gain_mps2: deceleration at full brake [m/s^2] (> 0).
        max_steer_rad: road-wheel angle at full steer [rad] (> 0).
        drag_per_m: quadratic drag coefficient, deceleration ``drag_per_m * v^2`` [1/m] (>= 0).
        rolling_mps2: rolling-resistance deceleration while moving [m/s^2] (>= 0).
        source: where the numbers come from (e.g. ``"default, uncalibrated"`` or a fit's id).
    """

    throttle_gain_mps2: float = 4.0
    brake_gain_mps2: float = 8.0
    max_steer_rad: float = 0.6
    drag_per_m: float = 0.0005
    rolling_mps2: float = 0.1
    source: str = "default, uncalibrated"

    def __post_init__(self) -> None:
        for name in ("throttle_gain_mps2", "brake_gain_mps2", "max_steer_rad", "drag_per_m", "rolling_mps2"):
            value = getattr(self, name)
            if isinstance(value, bool) or not isinstance(value, int | float):
                raise ValueError(f"actuation parameter {name} must be a number, got {value!r}")
            if not math.isfinite(value):
                raise ValueError(f"actuation parameter {name} must be finite, got {value}")
            object.__setattr__(self, name, float(value))
        for name in ("throttle_gain_mps2", "brake_gain_mps2", "max_steer_rad"):
            if getattr(self, name) <= 0.0:
                raise ValueError(f"actuation parameter {name} must be > 0, got {getattr(self, name)}")
        for name in ("drag_per_m", "rolling_mps2"):
            if getattr(self, name) < 0.0:
                raise ValueError(f"actuation parameter {name} must be >= 0, got {getattr(self, name)}")
        if not isinstance(self.source, str):
            raise ValueError(f"actuation parameter source must be a string, got {self.source!r}")

    def to_dict(self) -> dict[str, Any]:
        """The parameters as a JSON-ready dict (one key per field)."""
        return asdict(self)

    @classmethod
    def from_dict(cls, data: Any) -> ActuationParams:
        """Parameters from a dict with exactly the fields of this class; else ValueError."""
        if not isinstance(data, dict):
            raise ValueError(f"actuation parameters must be a JSON object, got {type(data).__name__}")
        expected = {f.name for f in fields(cls)}
        missing, unknown = sorted(expected - data.keys()), sorted(data.keys() - expected)
        if missing or unknown:
            raise ValueError(f"actuation parameters: missing keys {missing}, unknown keys {unknown}")
        return cls(**data)


class ActuationMap:
    """Maps physical commands to normalised ones and back (model in the module docstring).

    Args:
        params: the model parameters.
    """

    def __init__(self, params: ActuationParams) -> None:
        if not isinstance(params, ActuationParams):
            raise TypeError(f"params must be ActuationParams, got {type(params).__name__}")
        self.params = params

    # ------------------------------------------------------------------ files
    @classmethod
    def from_file(cls, path: str | os.PathLike[str]) -> ActuationMap:
        """Load parameters from a JSON file; ValueError (naming the file) if it is malformed."""
        p = Path(path)
        try:
            data = json.loads(p.read_text(encoding="utf-8"))
        except FileNotFoundError:
            raise
        except (OSError, UnicodeDecodeError, json.JSONDecodeError) as exc:
            raise ValueError(f"cannot read actuation parameters from {p}: {exc}") from exc
        try:
            return cls(ActuationParams.from_dict(data))
        except (TypeError, ValueError) as exc:
            raise ValueError(f"bad actuation parameters in {p}: {exc}") from exc

    @classmethod
    def default(cls, path: str | os.PathLike[str] | None = None) -> ActuationMap:
        """The shipped defaults (``models/actuation_default.json``), or the file at ``path``."""
        return cls.from_file(DEFAULT_ACTUATION_PATH if path is None else path)

    @classmethod
    def shipped(cls) -> ActuationMap:
        """The calibration ``models/actuation.json`` if it exists, else the defaults
        (:func:`shipped_actuation_path`)."""
        return cls.from_file(shipped_actuation_path())

    def save(self, path: str | os.PathLike[str]) -> None:
        """Write the parameters as JSON, atomically (temporary file, then rename)."""
        p = Path(path)
        p.parent.mkdir(parents=True, exist_ok=True)
        text = json.dumps(self.params.to_dict(), indent=2) + "\n"
        fd, tmp = tempfile.mkstemp(dir=p.parent, prefix=f".{p.name}.", suffix=".tmp")
        try:
            with os.fdopen(fd, "w", encoding="utf-8") as f:
                f.write(text)
            os.replace(tmp, p)
        except BaseException:
            Path(tmp).unlink(missing_ok=True)
            raise

    # ------------------------------------------------------------------ model
    def coast_accel_mps2(self, speed_mps: Any) -> np.ndarray | float:
        """Acceleration with neither pedal, ``-(drag v^2 + rolling [v > v_moving])`` [m/s^2]."""
        v = np.abs(np.asarray(speed_mps, dtype=float))
        p = self.params
        a = -(p.drag_per_m * v * v + np.where(v > MOVING_SPEED_MPS, p.rolling_mps2, 0.0))
        return float(a) if a.ndim == 0 else a

    def accel_limits_mps2(self, speed_mps: Any) -> tuple[np.ndarray | float, np.ndarray | float]:
        """Feasible ``(min, max)`` acceleration at ``speed_mps``: full brake and full throttle [m/s^2]."""
        coast = np.asarray(self.coast_accel_mps2(speed_mps))
        lo, hi = coast - self.params.brake_gain_mps2, coast + self.params.throttle_gain_mps2
        return (float(lo), float(hi)) if coast.ndim == 0 else (lo, hi)

    def to_normalised_array(self, accel_mps2: Any, steer_rad: Any, speed_mps: Any) -> np.ndarray:
        """Vectorised :meth:`to_normalised`: broadcast inputs -> ``(..., 3)`` ``[throttle, brake, steer]``.

        NaN inputs give NaN outputs (no error is raised here).
        """
        a, delta, v = np.broadcast_arrays(
            *(np.asarray(x, dtype=float) for x in (accel_mps2, steer_rad, speed_mps))
        )
        p = self.params
        excess = a - np.asarray(self.coast_accel_mps2(v))
        throttle = np.clip(np.maximum(excess, 0.0) / p.throttle_gain_mps2, 0.0, 1.0)
        brake = np.clip(np.maximum(-excess, 0.0) / p.brake_gain_mps2, 0.0, 1.0)
        steer = np.clip(delta / p.max_steer_rad, -1.0, 1.0)
        return np.stack([throttle, brake, steer], axis=-1)

    def to_physical_array(self, controls: Any, speed_mps: Any) -> np.ndarray:
        """Vectorised :meth:`to_physical`: ``(..., 3)`` ``[throttle, brake, steer]`` -> ``(..., 2)`` control.

        Inputs are clipped to their ranges first; returns ``[accel_mps2, steer_rad]``.
        """
        c = np.asarray(controls, dtype=float)
        if c.ndim == 0 or c.shape[-1] != 3:
            raise ValueError(f"controls must have shape (..., 3) [throttle, brake, steer], got {c.shape}")
        p = self.params
        throttle = np.clip(c[..., 0], 0.0, 1.0)
        brake = np.clip(c[..., 1], 0.0, 1.0)
        steer = np.clip(c[..., 2], -1.0, 1.0)
        accel = p.throttle_gain_mps2 * throttle - p.brake_gain_mps2 * brake + self.coast_accel_mps2(speed_mps)
        accel, steer_rad = np.broadcast_arrays(accel, p.max_steer_rad * steer)
        return np.stack([accel, steer_rad], axis=-1)

    def to_normalised(self, accel_mps2: float, steer_rad: float, speed_mps: float) -> NormalisedControl:
        """The normalised command for a wanted acceleration [m/s^2] and steering angle [rad] at a speed.

        Raises ValueError for non-finite inputs.
        """
        for name, value in (("accel_mps2", accel_mps2), ("steer_rad", steer_rad), ("speed_mps", speed_mps)):
            if not math.isfinite(value):
                raise ValueError(f"{name} must be finite, got {value}")
        throttle, brake, steer = (
            float(x) for x in self.to_normalised_array(accel_mps2, steer_rad, speed_mps)
        )
        return NormalisedControl(throttle=throttle, brake=brake, steer=steer)

    def to_physical(self, control: NormalisedControl, speed_mps: float) -> tuple[float, float]:
        """``(accel_mps2, steer_rad)`` commanded by a normalised control at ``speed_mps``."""
        accel, steer = self.to_physical_array([control.throttle, control.brake, control.steer], speed_mps)
        return float(accel), float(steer)

    def __repr__(self) -> str:
        return f"ActuationMap({self.params!r})"
