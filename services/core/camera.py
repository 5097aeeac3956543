"""The camera model: one home for its parameters, their bounds and the default camera.

A camera is a pinhole with its mounting on the vehicle, twelve numbers in
:data:`CAMERA_FIELDS` order (the ``dgp.v1.CameraInfo`` message's): image size ``width_px``,
``height_px``; intrinsics ``fx_px``, ``fy_px``, ``cx_px``, ``cy_px`` [px]; mount position
``mount_x_m``, ``mount_y_m``, ``mount_z_m`` in the vehicle frame (origin at the rear-axle centre
on the ground, x forward, y left, z up) [m]; mount orientation ``mount_yaw_rad``,
``mount_pitch_rad`` (positive looks down), ``mount_roll_rad`` [rad].

The simulator's ``clients.sim.scene.CameraInfo``, the codec's decoded camera
(:class:`CameraModel`), the OFT's ``CameraBatch`` and the HTTP schema all use these fields, and
:func:`camera_problem` is the one validity rule of the bus and the HTTP API. No
protobuf (numpy for the tangent, so that the default camera is bit-identical to the one the
training data were rendered with).

Example:
    >>> DEFAULT_CAMERA.width_px, DEFAULT_CAMERA.height_px, round(DEFAULT_CAMERA.fx_px, 6)
    (256, 144, 128.0)
    >>> camera_problem({**DEFAULT_CAMERA.as_dict(), "mount_z_m": -1.0})
    'mount_z_m: -1.0 must be > 0 (above the ground)'
"""

from __future__ import annotations

import math
from collections.abc import Mapping
from dataclasses import asdict, dataclass, fields
from typing import Any, Protocol

import numpy as np

__all__ = [
    "CAMERA_FIELDS",
    "DEFAULT_CAMERA",
    "DEFAULT_HFOV_DEG",
    "DEFAULT_MOUNT",
    "MAX_FOCAL_PX",
    "MAX_MOUNT_OFFSET_M",
    "CameraLike",
    "CameraModel",
    "camera_problem",
    "mount_pose",
    "pinhole_from_fov",
]


class CameraLike(Protocol):
    """Anything with the :data:`CAMERA_FIELDS` attributes (``clients.sim.scene.CameraInfo``,
    :class:`CameraModel`)."""

    width_px: int
    height_px: int
    fx_px: float
    fy_px: float
    cx_px: float
    cy_px: float
    mount_x_m: float
    mount_y_m: float
    mount_z_m: float
    mount_yaw_rad: float
    mount_pitch_rad: float
    mount_roll_rad: float


@dataclass(frozen=True)
class CameraModel:
    """A camera's twelve parameters (module docstring); the codec decodes ``dgp.v1.CameraInfo``
    into it, and ``clients.sim.scene.CameraInfo(**model.as_dict())`` works."""

    width_px: int
    height_px: int
    fx_px: float
    fy_px: float
    cx_px: float
    cy_px: float
    mount_x_m: float
    mount_y_m: float
    mount_z_m: float
    mount_yaw_rad: float
    mount_pitch_rad: float
    mount_roll_rad: float

    def as_dict(self) -> dict[str, Any]:
        """The parameters by name, in :data:`CAMERA_FIELDS` order."""
        return asdict(self)


CAMERA_FIELDS: tuple[str, ...] = tuple(f.name for f in fields(CameraModel))
"""The camera parameters in ``dgp.v1.CameraInfo`` order: pixels, metres, radians."""

DEFAULT_HFOV_DEG = 90.0
"""Horizontal field of view of the default camera [deg]."""
DEFAULT_MOUNT: dict[str, float] = {
    "mount_x_m": 1.5,
    "mount_y_m": 0.0,
    "mount_z_m": 1.4,
    "mount_yaw_rad": 0.0,
    "mount_pitch_rad": 0.0,
    "mount_roll_rad": 0.0,
}
"""The default mount: 1.5 m ahead of the rear axle, 1.4 m above the ground, level, straight ahead."""


def pinhole_from_fov(
    width_px: int, height_px: int, hfov_deg: float = DEFAULT_HFOV_DEG
) -> dict[str, float | int]:
    """Square-pixel intrinsics with horizontal field of view ``hfov_deg``: ``fx = fy = (W / 2) /
    tan(hfov / 2)``, principal point at the image centre ``((W - 1) / 2, (H - 1) / 2)``."""
    f = (width_px / 2.0) / np.tan(np.deg2rad(hfov_deg) / 2.0)
    return {
        "width_px": int(width_px),
        "height_px": int(height_px),
        "fx_px": float(f),
        "fy_px": float(f),
        "cx_px": (width_px - 1) / 2.0,
        "cy_px": (height_px - 1) / 2.0,
    }


DEFAULT_CAMERA = CameraModel(**pinhole_from_fov(256, 144), **DEFAULT_MOUNT)  # type: ignore[arg-type]
"""The simulator's front camera: 256 x 144 px, 90 deg horizontal field of view, default mount."""

MAX_FOCAL_PX = 100_000.0
"""Largest focal length [px] (a 0.15 degree field of view across 256 px)."""
MAX_MOUNT_OFFSET_M = 10.0
"""Largest |camera mount position| along each vehicle axis [m]."""


def camera_problem(values: Mapping[str, float | int]) -> str | None:
    """What is wrong with camera parameters (the :data:`CAMERA_FIELDS`), or None: focal lengths
    in ``(0, MAX_FOCAL_PX]``, the principal point within the image (``0 <= cx <= width``,
    ``0 <= cy <= height``), the mount within ``MAX_MOUNT_OFFSET_M`` along each axis and above
    the ground (``z > 0``), angles within ``[-pi, pi]``. One rule for the bus and the HTTP schema
    (a principal point of 10^300 would give an empty bird's-eye view, not an error)."""
    for name in ("fx_px", "fy_px"):
        if not 0.0 < values[name] <= MAX_FOCAL_PX:
            return f"{name}: {values[name]} must be in (0, {MAX_FOCAL_PX:g}]"
    for name, side in (("cx_px", "width_px"), ("cy_px", "height_px")):
        if not 0.0 <= values[name] <= values[side]:
            return f"{name}: {values[name]} must be within the image, [0, {side} = {values[side]}]"
    for name in ("mount_x_m", "mount_y_m", "mount_z_m"):
        if not abs(values[name]) <= MAX_MOUNT_OFFSET_M:
            return f"{name}: {values[name]} must be within +-{MAX_MOUNT_OFFSET_M:g} m"
    if not values["mount_z_m"] > 0.0:
        return f"mount_z_m: {values['mount_z_m']} must be > 0 (above the ground)"
    for name in ("mount_yaw_rad", "mount_pitch_rad", "mount_roll_rad"):
        if not abs(values[name]) <= math.pi:
            return f"{name}: {values[name]} must be within [-pi, pi]"
    return None


BODY_FROM_OPTICAL = np.array([[0.0, 0.0, 1.0], [-1.0, 0.0, 0.0], [0.0, -1.0, 0.0]])
"""``M`` with ``p_body = M @ p_opt``: optical z (the viewing direction) = body x, optical x
(image right) = -body y, optical y (image down) = -body z."""


def mount_pose(camera: CameraLike) -> tuple[np.ndarray, np.ndarray]:
    """``(R_vo (3, 3), t (3,))``: the optical-to-vehicle rotation and the mount position [m].

    ``R_vo = R_z(yaw) R_y(pitch) R_x(roll) M`` with ``M`` = :data:`BODY_FROM_OPTICAL`, so a
    vehicle-frame point ``p`` is ``p_opt = R_vo^T (p - t)`` in the optical frame (the numpy twin
    of ``services.perception.oft.vehicle_to_optical``, which a test holds it to).
    """
    yaw, pitch, roll = (
        float(camera.mount_yaw_rad),
        float(camera.mount_pitch_rad),
        float(camera.mount_roll_rad),
    )
    cy, sy, cp, sp, cr, sr = (
        math.cos(yaw),
        math.sin(yaw),
        math.cos(pitch),
        math.sin(pitch),
        math.cos(roll),
        math.sin(roll),
    )
    r_vb = np.array(
        [
            [cy * cp, cy * sp * sr - sy * cr, cy * sp * cr + sy * sr],
            [sy * cp, sy * sp * sr + cy * cr, sy * sp * cr - cy * sr],
            [-sp, cp * sr, cp * cr],
        ]
    )
    t = np.array([float(camera.mount_x_m), float(camera.mount_y_m), float(camera.mount_z_m)])
    return r_vb @ BODY_FROM_OPTICAL, t
