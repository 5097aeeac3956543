"""Front-camera renderer: ground raster + terrain + oriented boxes -> an RGB image.

Per pixel ``(u, v)`` the world ray is ``d = R_world_optical @ ((u - cx) / fx, (v - cy) / fy, 1)``
from the camera position ``p`` (see :mod:`clients.sim.render.geometry`); ``p + t d`` has optical
depth ``t``.

Ground:
    * Flat (``elevation_m is None``): ``t = -p_z / d_z`` for rays going down (``d_z < 0``).
    * Terrain: the first crossing of the ray ``z(s) = p_z + s d_z / |d_xy|`` below the bilinear
      height field ``h(x, y)`` (:func:`~clients.sim.render.geometry.elevation_at`), in horizontal
      distance ``s``. Rows are processed bottom-up and each pixel's search starts at the hit of
      the pixel below it: first trial where the ray meets the tangent line of the terrain slope
      found there (+10 %), then steps of ``max(step_min, 0.02 s)`` (``step_min =
      max(0.25, 0.5 res_elev)`` m) until the ray is below the terrain, then false position to a
      vertical miss under ``2 mm + 0.05 % s``; once a ray misses (or rises above the highest
      terrain), the rest of its column is sky. Typically two height lookups per pixel.
      Approximations: terrain features narrower than a step (or than a tangent jump of at most
      8 steps) can be missed, and "a higher ray hits farther" is exact for vertical image
      columns only (zero roll and pitch), close enough for the few degrees a vehicle pitches.
      Unlike a fixed-point iteration from the flat intersection, which diverges for rays
      shallower than the road grade, this finds a road rising ahead of a descending car and
      hides what lies behind a crest.
    * Colour: the raster cell under the hit ``(x, y)`` (nearest) from a mip level chosen by the
      pixel footprint ``dist / f / sqrt(sin(grazing))`` (pyramid of 2x2 box averages, built once
      per raster and cached); outside the raster: :data:`GRASS_RGB`.
    * Lighting: colour x ``light_scale`` x ``tint_rgb``. Fog: blend towards ``sky_horizon_rgb``
      with factor ``1 - 2^(-dist / fog_distance_m)`` (one half at ``fog_distance_m``), raised to
      ``(dist - 0.7 D) / (0.3 D)`` near ``D = max_distance_m`` so the ground fades out instead of
      ending; ``dist`` is the Euclidean range ``t |d|``. Hits beyond ``D`` show the sky.

Sky: ``horizon + (top - horizon) * clip(sin(elevation) / sin(36 deg), 0, 1)`` with
``sin(elevation) = d_z / |d|`` of the pixel's own ray, so the gradient pitches and rolls with the camera.

Boxes: culled by horizontal range (``box_cull_distance_m``) and frustum; back faces culled;
Lambert shading ``0.55 + 0.45 max(0, n . l)`` with the fixed light direction :data:`LIGHT_DIR`;
faces clipped to ``Z >= near_m`` (Sutherland-Hodgman) and scan-filled with a per-pixel depth test
against the ground and the other boxes (``1/Z`` is affine in ``(u, v)`` on a plane, so depth is
exact), so a box behind a hill crest or behind a nearer box is hidden. :class:`Boxes` carry no
class, so details go by size: vehicle-sized boxes (2-13 x 1-3 x 0.8-4.5 m) get a tyre strip and
a glass band on their sides, pedestrian-sized ones (under 1.2 x 1.2 m, 1.2-2.3 m tall) trousers
and a head; anything else is a plain shaded box.

The renderer assumes the ground arrays are static: the mip pyramid and the float64 elevation
copy are cached by array identity (pass the same array objects every frame; do not mutate them).

Example:
    >>> from clients.sim.render.synthetic import straight_road_scene
    >>> image = render_camera(straight_road_scene())
    >>> image.shape, image.dtype
    ((144, 256, 3), dtype('uint8'))
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from functools import lru_cache

import numpy as np

from clients.sim.render.geometry import pixel_rays_camera, rotation_world_from_optical
from clients.sim.scene import Boxes, CameraInfo, GroundTexture, SceneDescription, Weather

__all__ = ["GRASS_RGB", "LIGHT_DIR", "render_camera", "render_camera_and_depth"]

GRASS_RGB: tuple[int, int, int] = (78, 118, 56)
"""Ground colour outside the raster."""
LIGHT_DIR: tuple[float, float, float] = (0.35, 0.25, 0.9)
"""Direction towards the light (normalised before use) for box shading, world frame."""
SKY_TOP_ELEVATION_RAD = math.radians(36.0)
"""Ray elevation at which the sky reaches ``sky_top_rgb``."""
_MAX_MIP_LEVELS = 8
_CACHE_SIZE = 4


class _GroundCache:
    """Per-raster constants: mip pyramid packed flat for the kernel, float64 elevation and its
    maximum (rays rising above it cannot hit the terrain)."""

    def __init__(self) -> None:
        self._entries: list[tuple[np.ndarray, np.ndarray | None, tuple]] = []

    def get(self, ground: GroundTexture) -> tuple:
        for rgb, elev, packed in self._entries:
            if rgb is ground.rgb and elev is ground.elevation_m:
                return packed
        elev = _elevation_f64(ground.elevation_m)
        elev_max = float(elev.max()) if elev is not None else 0.0
        packed = (*_build_pyramid(ground.rgb), elev, elev_max)
        self._entries.insert(0, (ground.rgb, ground.elevation_m, packed))
        del self._entries[_CACHE_SIZE:]
        return packed


def _build_pyramid(rgb: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Mip levels ``k = 0..`` of 2x2 box averages (odd sizes padded by edge replication), level
    ``k`` of size ``ceil(H / 2^k) x ceil(W / 2^k)``; returned as one flat uint8 buffer plus
    per-level offsets, heights and widths."""
    level = np.asarray(rgb)
    if level.ndim != 3 or level.shape[2] != 3:
        raise ValueError(f"ground.rgb must be (H, W, 3), got {level.shape}")
    level = np.ascontiguousarray(level, dtype=np.uint8)
    levels = [level]
    while len(levels) < _MAX_MIP_LEVELS and min(levels[-1].shape[:2]) > 1:
        a = levels[-1].astype(np.uint16)
        if a.shape[0] % 2:
            a = np.concatenate([a, a[-1:]], axis=0)
        if a.shape[1] % 2:
            a = np.concatenate([a, a[:, -1:]], axis=1)
        s = a[0::2, 0::2] + a[1::2, 0::2] + a[0::2, 1::2] + a[1::2, 1::2]
        levels.append(((s + 2) // 4).astype(np.uint8))
    sizes = np.array([lv.size for lv in levels], dtype=np.int64)
    offsets = np.concatenate([[0], np.cumsum(sizes)[:-1]]).astype(np.int64)
    flat = np.concatenate([lv.ravel() for lv in levels])
    heights = np.array([lv.shape[0] for lv in levels], dtype=np.int64)
    widths = np.array([lv.shape[1] for lv in levels], dtype=np.int64)
    return flat, offsets, heights, widths


def _elevation_f64(elevation: np.ndarray | None) -> np.ndarray | None:
    if elevation is None:
        return None
    e = np.ascontiguousarray(elevation, dtype=np.float64)
    if e.ndim != 2 or e.size == 0:
        raise ValueError(f"ground.elevation_m must be a non-empty 2-D array, got {e.shape}")
    return e


_GROUND_CACHE = _GroundCache()
_FLAT = np.zeros((1, 1))


@lru_cache(maxsize=16)
def _ray_norms(camera: CameraInfo) -> np.ndarray:
    """``|((u - cx) / fx, (v - cy) / fy, 1)|`` per pixel: Euclidean range per unit optical depth."""
    norms = np.linalg.norm(pixel_rays_camera(camera), axis=-1)
    norms.setflags(write=False)
    return norms


@lru_cache(maxsize=16)
def _inv_ray_norms(camera: CameraInfo) -> np.ndarray:
    inv = 1.0 / _ray_norms(camera)
    inv.setflags(write=False)
    return inv


@dataclass(frozen=True)
class _View:
    """The camera's pose and intrinsics as the kernels take them: ``R`` world-from-optical,
    ``position`` [m], focal lengths and principal point [px], per-pixel ray norms and their
    inverses (Euclidean range per unit optical depth)."""

    R: np.ndarray
    position: np.ndarray
    fx_px: float
    fy_px: float
    cx_px: float
    cy_px: float
    norms: np.ndarray
    inv_norms: np.ndarray


@dataclass(frozen=True)
class _Ground:
    """The ground raster's cached constants (:class:`_GroundCache`: the packed mip pyramid, the
    float64 elevation or None and its maximum [m]) and the elevation resolution [m]."""

    flat: np.ndarray
    offsets: np.ndarray
    heights: np.ndarray
    widths: np.ndarray
    elev: np.ndarray | None
    elev_max: float
    elev_res: float


@dataclass(frozen=True)
class _Shading:
    """The weather as the kernels take it: ``light`` (``light_scale`` x tint), the sky's top and
    horizon colours and the fog rate ``fog_k`` [1/m] (0: no fog)."""

    light: np.ndarray
    sky_top: np.ndarray
    sky_horizon: np.ndarray
    fog_k: float


def _camera_view(scene: SceneDescription) -> _View:
    """The camera of ``scene`` as the kernels take it."""
    cam = scene.camera
    pose = scene.camera_pose
    return _View(
        R=np.ascontiguousarray(rotation_world_from_optical(pose)),
        position=np.array([pose.x_m, pose.y_m, pose.z_m]),
        fx_px=float(cam.fx_px),
        fy_px=float(cam.fy_px),
        cx_px=float(cam.cx_px),
        cy_px=float(cam.cy_px),
        norms=_ray_norms(cam),
        inv_norms=_inv_ray_norms(cam),
    )


def _ground_constants(ground: GroundTexture) -> _Ground:
    """The cached constants of ``ground`` (built on first sight of its arrays)."""
    flat, offsets, heights, widths, elev, elev_max = _GROUND_CACHE.get(ground)
    return _Ground(flat, offsets, heights, widths, elev, elev_max, float(ground.elevation_resolution_m))


def _shading(weather: Weather) -> _Shading:
    """Lighting, sky colours and fog rate of ``weather``."""
    light = float(weather.light_scale) * np.asarray(weather.tint_rgb, dtype=np.float64)
    sky_top = np.asarray(weather.sky_top_rgb, dtype=np.float64)
    sky_horizon = np.asarray(weather.sky_horizon_rgb, dtype=np.float64)
    fog_d = float(weather.fog_distance_m)
    fog_k = math.log(2.0) / fog_d if math.isfinite(fog_d) and fog_d > 0.0 else 0.0
    return _Shading(light=light, sky_top=sky_top, sky_horizon=sky_horizon, fog_k=fog_k)


def _ground_kernel_args(
    texture: GroundTexture, view: _View, ground: _Ground, shading: _Shading, max_distance_m: float
) -> tuple[object, ...]:
    """The arguments of :func:`kernels.render_ground` after ``img`` and ``depth``, in its order."""
    has_elev = ground.elev is not None
    elev_res = ground.elev_res
    return (
        view.R,
        view.position,
        view.fx_px,
        view.fy_px,
        view.cx_px,
        view.cy_px,
        view.norms,
        view.inv_norms,
        ground.flat,
        ground.offsets,
        ground.heights,
        ground.widths,
        float(texture.resolution_m),
        float(texture.origin_xy_m[0]),
        float(texture.origin_xy_m[1]),
        ground.elev if has_elev else _FLAT,
        1.0 / elev_res if has_elev else 1.0,
        ground.elev_max,
        has_elev,
        np.asarray(GRASS_RGB, dtype=np.float64),
        shading.light,
        shading.sky_top,
        shading.sky_horizon,
        shading.fog_k,
        float(max_distance_m),
        math.sin(SKY_TOP_ELEVATION_RAD),
        max(0.25, 0.5 * elev_res),
        0.02,
    )


def _box_kernel_args(
    boxes: Boxes, view: _View, shading: _Shading, near_m: float, box_cull_distance_m: float
) -> tuple[object, ...]:
    """The arguments of :func:`kernels.draw_boxes` after ``img`` and ``depth``, in its order."""
    light_dir = np.asarray(LIGHT_DIR, dtype=np.float64)
    return (
        np.ascontiguousarray(boxes.centers_xyz_m, dtype=np.float64).reshape(-1, 3),
        np.ascontiguousarray(boxes.sizes_lwh_m, dtype=np.float64).reshape(-1, 3),
        np.ascontiguousarray(boxes.yaws_rad, dtype=np.float64).reshape(-1),
        np.ascontiguousarray(boxes.colors_rgb, dtype=np.float64).reshape(-1, 3),
        view.R,
        view.position,
        view.fx_px,
        view.fy_px,
        view.cx_px,
        view.cy_px,
        view.norms,
        float(near_m),
        float(box_cull_distance_m),
        light_dir / np.linalg.norm(light_dir),
        shading.light,
        shading.sky_horizon,
        shading.fog_k,
    )


def render_camera_and_depth(
    scene: SceneDescription,
    *,
    max_distance_m: float = 250.0,
    box_cull_distance_m: float = 80.0,
    near_m: float = 0.1,
) -> tuple[np.ndarray, np.ndarray]:
    """Render the front camera and return ``(rgb (H, W, 3) uint8, depth (H, W) float64)``, where
    ``depth`` is the optical depth ``Z`` [m] of what each pixel shows (``inf`` for sky).

    Args:
        scene: ground, boxes, camera intrinsics and pose, weather.
        max_distance_m: ground beyond this Euclidean range is not drawn (fades out before it).
        box_cull_distance_m: boxes whose centre is farther (horizontally) are skipped.
        near_m: near clipping plane for boxes [m].
    """
    from clients.sim.render import kernels  # numba: imported and compiled on first use

    cam = scene.camera
    H, W = int(cam.height_px), int(cam.width_px)
    if H <= 0 or W <= 0:
        raise ValueError(f"image size must be positive, got {W}x{H}")
    view = _camera_view(scene)
    ground = _ground_constants(scene.ground)
    shading = _shading(scene.weather)

    img = np.empty((H, W, 3), dtype=np.uint8)
    depth = np.empty((H, W), dtype=np.float64)
    kernels.render_ground(
        img, depth, *_ground_kernel_args(scene.ground, view, ground, shading, max_distance_m)
    )
    boxes = scene.boxes
    if len(boxes):
        kernels.draw_boxes(img, depth, *_box_kernel_args(boxes, view, shading, near_m, box_cull_distance_m))
    return img, depth


def render_camera(
    scene: SceneDescription,
    *,
    max_distance_m: float = 250.0,
    box_cull_distance_m: float = 80.0,
    near_m: float = 0.1,
) -> np.ndarray:
    """Render the front camera: ``(H, W, 3)`` uint8 RGB of size ``scene.camera``.
    See :func:`render_camera_and_depth` for the arguments and the module docstring for the maths."""
    return render_camera_and_depth(
        scene, max_distance_m=max_distance_m, box_cull_distance_m=box_cull_distance_m, near_m=near_m
    )[0]
