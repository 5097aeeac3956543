"""Backend-neutral scene description: everything the camera renderer needs, nothing else.

Any simulator backend (the built-in one, later highway-env or CARLA replays) fills a
:class:`SceneDescription` per frame and hands it to :mod:`clients.sim.render`.

Frames and conventions:

* World: x east, y north, z up [m]; yaw from +x towards +y [rad].
* Ground raster: ``ground.rgb[i, j]`` is the colour of the cell
  ``x in [x0 + j r, x0 + (j + 1) r)``, ``y in [y0 + i r, y0 + (i + 1) r)`` with
  ``(x0, y0) = ground.origin_xy_m`` and ``r = ground.resolution_m``. Row index grows with +y.
* Elevation (optional): ``ground.elevation_m[i, j]`` is the terrain height [m] at the centre of
  the same-indexed cell of a raster with its own ``elevation_resolution_m`` and the same
  origin. ``None`` means flat ground at z = 0.
* Camera: OpenCV optical frame (x right, y down, z forward). Its pose in the world is given by
  position and yaw/pitch/roll of the camera body (body x forward, y left, z up):
  ``R_world_body = Rz(yaw) @ Ry(pitch) @ Rx(roll)`` where a positive ``pitch_rad`` tilts the
  view *down* (so ``Ry`` here rotates forward towards -z), and the optical frame is the body
  frame with axes permuted (optical z = body x, optical x = -body y, optical y = -body z).
* Camera intrinsics: pinhole ``u = fx X/Z + cx``, ``v = fy Y/Z + cy`` in pixels, with pixel
  centres at integer coordinates (pixel (0, 0) is the top-left pixel's centre).
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from services.core.camera import DEFAULT_CAMERA, pinhole_from_fov

__all__ = ["CameraInfo", "CameraPose", "GroundTexture", "Boxes", "Weather", "SceneDescription"]


@dataclass(frozen=True)
class CameraInfo:
    """Pinhole intrinsics and the mounting of the camera on the vehicle.

    Attributes:
        width_px, height_px: image size.
        fx_px, fy_px, cx_px, cy_px: pinhole intrinsics [px].
        mount_x_m, mount_y_m, mount_z_m: camera position in the vehicle frame (origin at the
            rear-axle centre on the ground, x forward, y left, z up) [m].
        mount_yaw_rad, mount_pitch_rad, mount_roll_rad: camera body orientation relative to the
            vehicle frame (same convention as :class:`CameraPose`; positive pitch looks down).
    """

    width_px: int = DEFAULT_CAMERA.width_px
    height_px: int = DEFAULT_CAMERA.height_px
    fx_px: float = DEFAULT_CAMERA.fx_px
    fy_px: float = DEFAULT_CAMERA.fy_px
    cx_px: float = DEFAULT_CAMERA.cx_px
    cy_px: float = DEFAULT_CAMERA.cy_px
    mount_x_m: float = DEFAULT_CAMERA.mount_x_m
    mount_y_m: float = DEFAULT_CAMERA.mount_y_m
    mount_z_m: float = DEFAULT_CAMERA.mount_z_m
    mount_yaw_rad: float = DEFAULT_CAMERA.mount_yaw_rad
    mount_pitch_rad: float = DEFAULT_CAMERA.mount_pitch_rad
    mount_roll_rad: float = DEFAULT_CAMERA.mount_roll_rad

    @classmethod
    def from_fov(
        cls, width_px: int = 256, height_px: int = 144, hfov_deg: float = 90.0, **mount
    ) -> CameraInfo:
        """Square-pixel pinhole with horizontal field of view ``hfov_deg``
        (:func:`services.core.camera.pinhole_from_fov`): ``fx = fy = (W / 2) / tan(hfov / 2)``,
        principal point at the image centre."""
        return cls(**pinhole_from_fov(width_px, height_px, hfov_deg), **mount)


@dataclass(frozen=True)
class CameraPose:
    """Camera body pose in the world frame (see module docstring for the rotation convention)."""

    x_m: float
    y_m: float
    z_m: float
    yaw_rad: float
    pitch_rad: float = 0.0
    roll_rad: float = 0.0


@dataclass(frozen=True)
class GroundTexture:
    """Top-down raster of the ground (asphalt, markings, kerbs, grass) and optional terrain."""

    rgb: np.ndarray  # (H, W, 3) uint8
    origin_xy_m: tuple[float, float]
    resolution_m: float
    elevation_m: np.ndarray | None = None  # (He, We) float32, or None for flat ground
    elevation_resolution_m: float = 1.0


@dataclass(frozen=True)
class Boxes:
    """Oriented 3-D boxes (vehicles, pedestrians) standing on the ground.

    Attributes:
        centers_xyz_m: ``(M, 3)`` box centres (z is the centre height, not the base).
        sizes_lwh_m: ``(M, 3)`` length (along yaw), width, height.
        yaws_rad: ``(M,)`` heading of each box.
        colors_rgb: ``(M, 3)`` uint8 base colours.
    """

    centers_xyz_m: np.ndarray = field(default_factory=lambda: np.zeros((0, 3)))
    sizes_lwh_m: np.ndarray = field(default_factory=lambda: np.zeros((0, 3)))
    yaws_rad: np.ndarray = field(default_factory=lambda: np.zeros(0))
    colors_rgb: np.ndarray = field(default_factory=lambda: np.zeros((0, 3), dtype=np.uint8))

    def __len__(self) -> int:
        return int(self.yaws_rad.shape[0])


@dataclass(frozen=True)
class Weather:
    """Lighting / colour variant.

    Attributes:
        name: e.g. ``"clear_noon"``, ``"overcast"``, ``"wet_sunset"``, ``"night"``.
        sky_top_rgb, sky_horizon_rgb: sky gradient colours.
        light_scale: multiplier on ground and box colours (1 = as rasterised).
        tint_rgb: per-channel multiplier applied after ``light_scale``.
        fog_distance_m: distance at which colours are half blended to the horizon colour
            (``inf`` for no fog).
    """

    name: str = "clear_noon"
    sky_top_rgb: tuple[int, int, int] = (70, 130, 200)
    sky_horizon_rgb: tuple[int, int, int] = (180, 205, 230)
    light_scale: float = 1.0
    tint_rgb: tuple[float, float, float] = (1.0, 1.0, 1.0)
    fog_distance_m: float = float("inf")


@dataclass(frozen=True)
class SceneDescription:
    """One frame to render: ground, boxes, the camera's intrinsics and world pose, weather."""

    ground: GroundTexture
    boxes: Boxes
    camera: CameraInfo
    camera_pose: CameraPose
    weather: Weather = field(default_factory=Weather)
