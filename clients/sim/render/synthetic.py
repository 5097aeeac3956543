"""Synthetic scenes for the renderer's tests, examples and benchmarks (no town needed).

:func:`straight_road_scene` builds a two-lane road along +x (lanes 3.5 m, white dashed centre
line, solid edge lines, 0.2 m kerbs, 2.3 m pavements, grass), optional terrain, parked/driving vehicles and
pedestrians, and the ego camera at ``(ego_x_m, -1.75)`` looking along +x.
"""

from __future__ import annotations

from functools import lru_cache

import numpy as np

from clients.sim.render.geometry import camera_pose_from_vehicle, elevation_at
from clients.sim.scene import Boxes, CameraInfo, GroundTexture, SceneDescription, Weather
from services.core.constants import WHEELBASE_M

__all__ = ["ASPHALT_RGB", "MARKING_RGB", "road_ground", "hill_elevation", "straight_road_scene"]

ASPHALT_RGB = (62, 62, 66)
MARKING_RGB = (235, 235, 230)
KERB_RGB = (165, 165, 160)
PAVEMENT_RGB = (128, 124, 116)
GRASS_RGB = (78, 118, 56)
LANE_WIDTH_M = 3.5

_CAR_COLOURS = np.array(
    [
        [180, 30, 30],
        [30, 60, 160],
        [220, 220, 220],
        [30, 30, 30],
        [200, 160, 40],
        [90, 90, 100],
        [40, 120, 70],
    ],
    dtype=np.uint8,
)
_PED_COLOURS = np.array(
    [[200, 60, 60], [60, 90, 170], [230, 200, 60], [90, 160, 90], [150, 80, 150]], dtype=np.uint8
)


def hill_elevation(
    x_m: np.ndarray, start_m: float = 20.0, grade: float = 0.08, ramp_m: float = 10.0
) -> np.ndarray:
    """A road that is (nearly) flat well before ``start_m`` and climbs at ``grade`` (dz/dx) well
    after it, the grade blended in over ``ramp_m``: ``z = grade ramp_m softplus((x - start_m) / ramp_m)``."""
    u = (np.asarray(x_m, dtype=float) - start_m) / ramp_m
    return grade * ramp_m * np.logaddexp(0.0, u)


@lru_cache(maxsize=8)
def road_ground(
    x_start_m: float = -30.0,
    length_m: float = 330.0,
    half_width_m: float = 30.0,
    resolution_m: float = 0.1,
    hill_grade: float = 0.0,
    hill_start_m: float = 20.0,
    elevation_resolution_m: float = 1.0,
) -> GroundTexture:
    """Raster of a straight two-lane road along +x centred on ``y = 0`` (cached: the same arguments
    return the same object, which the renderer's caches rely on). With ``hill_grade != 0`` the
    terrain follows :func:`hill_elevation` along x (constant across y)."""
    w = round(length_m / resolution_m)
    h = round(2 * half_width_m / resolution_m)
    x = x_start_m + (np.arange(w) + 0.5) * resolution_m
    y = -half_width_m + (np.arange(h) + 0.5) * resolution_m
    ay = np.abs(y)[:, None]
    rng = np.random.default_rng(0)
    rgb = np.empty((h, w, 3), dtype=np.uint8)
    rgb[...] = GRASS_RGB
    noise = rng.integers(-10, 11, size=(h, w, 1))
    rgb[:] = np.clip(rgb.astype(np.int16) + noise, 0, 255).astype(np.uint8)
    road = np.broadcast_to(ay < LANE_WIDTH_M, (h, w))
    pavement = np.broadcast_to((ay >= LANE_WIDTH_M + 0.2) & (ay < LANE_WIDTH_M + 2.5), (h, w))
    kerb = np.broadcast_to((ay >= LANE_WIDTH_M) & (ay < LANE_WIDTH_M + 0.2), (h, w))
    rgb[road] = ASPHALT_RGB
    rgb[pavement] = PAVEMENT_RGB
    rgb[kerb] = KERB_RGB
    edge = np.broadcast_to((ay > LANE_WIDTH_M - 0.35) & (ay < LANE_WIDTH_M - 0.2), (h, w))
    dashes = (np.abs(y) < 0.075)[:, None] & (np.mod(x, 8.0) < 3.0)[None, :]
    rgb[edge | dashes] = MARKING_RGB
    elevation = None
    if hill_grade != 0.0:
        we = int(np.ceil(length_m / elevation_resolution_m))
        he = int(np.ceil(2 * half_width_m / elevation_resolution_m))
        xe = x_start_m + (np.arange(we) + 0.5) * elevation_resolution_m
        elevation = np.repeat(hill_elevation(xe, hill_start_m, hill_grade)[None, :], he, axis=0).astype(
            np.float32
        )
    rgb.setflags(write=False)
    return GroundTexture(
        rgb=rgb,
        origin_xy_m=(x_start_m, -half_width_m),
        resolution_m=resolution_m,
        elevation_m=elevation,
        elevation_resolution_m=elevation_resolution_m,
    )


def straight_road_scene(
    n_vehicles: int = 8,
    n_pedestrians: int = 6,
    seed: int = 0,
    ego_x_m: float = 0.0,
    hill_grade: float = 0.0,
    weather: Weather | None = None,
    camera: CameraInfo | None = None,
    spread_m: tuple[float, float] = (8.0, 120.0),
) -> SceneDescription:
    """A road scene: vehicles in both lanes from ``ego_x_m + spread_m[0]``, at least 7 m apart
    (centre to centre) and spread over about ``spread_m`` (cars 4.5 x 1.9 x 1.5 m, some vans
    5.5 x 2.1 x 2.2 m), pedestrians (0.5 x 0.5 x 1.75 m) on the
    pavements, ego camera (default ``CameraInfo.from_fov()``: 90 deg, 256x144, 1.4 m high) in the
    right-hand (y < 0) lane. Boxes stand on the terrain."""
    rng = np.random.default_rng(seed)
    ground = road_ground(hill_grade=hill_grade)
    camera = camera or CameraInfo.from_fov()
    lo, hi = spread_m
    # Per lane, vehicles from lo on with gaps of 7 m + exponential, mean span / n_lane (no overlaps).
    lane = rng.integers(0, 2, n_vehicles)
    vx = np.empty(n_vehicles)
    for k in (0, 1):
        idx = np.nonzero(lane == k)[0]
        if len(idx) == 0:
            continue
        gaps = 7.0 + rng.exponential(max(0.5, (hi - lo) / max(len(idx), 1) - 7.0), len(idx))
        vx[idx] = ego_x_m + lo + np.cumsum(gaps) - gaps[0] * rng.random()
    vy = np.where(lane == 1, LANE_WIDTH_M / 2, -LANE_WIDTH_M / 2) + rng.normal(0.0, 0.15, n_vehicles)
    van = rng.random(n_vehicles) < 0.2
    vsize = np.where(van[:, None], [5.5, 2.1, 2.2], [4.5, 1.9, 1.5])
    vyaw = np.where(vy > 0, np.pi, 0.0) + rng.normal(0.0, 0.05, n_vehicles)
    px = ego_x_m + rng.uniform(lo, hi, n_pedestrians)
    py = rng.choice([-1.0, 1.0], n_pedestrians) * rng.uniform(
        LANE_WIDTH_M + 0.5, LANE_WIDTH_M + 2.3, n_pedestrians
    )
    psize = np.tile([0.5, 0.5, 1.75], (n_pedestrians, 1))
    xy = np.concatenate([np.stack([vx, vy], -1), np.stack([px, py], -1)])
    sizes = np.concatenate([vsize, psize]).reshape(-1, 3)
    z = elevation_at(ground, xy[:, 0], xy[:, 1]) + sizes[:, 2] / 2
    boxes = Boxes(
        centers_xyz_m=np.column_stack([xy, z]),
        sizes_lwh_m=sizes,
        yaws_rad=np.concatenate([vyaw, rng.uniform(-np.pi, np.pi, n_pedestrians)]),
        colors_rgb=np.concatenate(
            [
                _CAR_COLOURS[rng.integers(0, len(_CAR_COLOURS), n_vehicles)],
                _PED_COLOURS[rng.integers(0, len(_PED_COLOURS), n_pedestrians)],
            ]
        ).reshape(-1, 3),
    )
    ego_y = -LANE_WIDTH_M / 2
    z0 = float(elevation_at(ground, ego_x_m, ego_y))
    # Vehicle pitch from the terrain under the wheelbase (positive = nose down).
    z_front = float(elevation_at(ground, ego_x_m + WHEELBASE_M, ego_y))
    pitch = -float(np.arctan2(z_front - z0, WHEELBASE_M))
    pose = camera_pose_from_vehicle(ego_x_m, ego_y, z0, 0.0, pitch, camera)
    return SceneDescription(
        ground=ground, boxes=boxes, camera=camera, camera_pose=pose, weather=weather or Weather()
    )
