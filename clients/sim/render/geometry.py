"""Camera geometry: the single source of the simulator's camera maths (pure numpy).

The renderer (:mod:`clients.sim.render.camera`) and the perception model's orthographic
feature transform use these functions, so an image and the model's idea of where its pixels
lie on the ground can never disagree.

Frames (see :mod:`clients.sim.scene`):

* world: x east, y north, z up [m];
* camera body: x forward, y left, z up, with
  ``R_world_body = Rz(yaw) @ Ry(pitch) @ Rx(roll)`` and a positive pitch looking *down*
  (``Ry(p) e_x = (cos p, 0, -sin p)``);
* optical (OpenCV): x right, y down, z forward, i.e. ``optical z = body x``,
  ``optical x = -body y``, ``optical y = -body z``;
* pinhole: ``u = fx X / Z + cx``, ``v = fy Y / Z + cy`` with pixel centres at integer ``(u, v)``.

Example:
    >>> from clients.sim.scene import CameraInfo, CameraPose
    >>> cam = CameraInfo()  # 256x144, fx = fy = 128, level camera
    >>> pose = CameraPose(x_m=0.0, y_m=0.0, z_m=1.4, yaw_rad=0.0)
    >>> uv, depth = project_points(np.array([10.0, 0.0, 0.0]), cam, pose)
    >>> [round(float(c), 3) for c in uv], float(depth)
    ([127.5, 89.42], 10.0)
"""

from __future__ import annotations

from functools import lru_cache

import numpy as np

from clients.sim.scene import CameraInfo, CameraPose, GroundTexture

__all__ = [
    "R_BODY_FROM_OPTICAL",
    "rotation_world_from_body",
    "euler_from_rotation",
    "rotation_world_from_optical",
    "intrinsic_matrix",
    "transform_world_from_camera",
    "world_to_camera",
    "camera_to_world",
    "project_points",
    "pixel_rays_camera",
    "pixel_rays_world",
    "camera_pose_from_vehicle",
    "elevation_at",
]

R_BODY_FROM_OPTICAL = np.array(
    [
        [0.0, 0.0, 1.0],
        [-1.0, 0.0, 0.0],
        [0.0, -1.0, 0.0],
    ]
)
"""Columns are the optical axes expressed in the body frame: ``x_opt = -y_body``,
``y_opt = -z_body``, ``z_opt = x_body``. ``p_body = R_BODY_FROM_OPTICAL @ p_optical``."""
R_BODY_FROM_OPTICAL.setflags(write=False)


def rotation_world_from_body(
    yaw_rad: float | np.ndarray, pitch_rad: float | np.ndarray = 0.0, roll_rad: float | np.ndarray = 0.0
) -> np.ndarray:
    """``R = Rz(yaw) @ Ry(pitch) @ Rx(roll)``, shape ``(..., 3, 3)`` (inputs broadcast).

    With ``c = cos, s = sin`` and ``y, p, r`` the three angles::

        R = [[cy cp, cy sp sr - sy cr, cy sp cr + sy sr],
             [sy cp, sy sp sr + cy cr, sy sp cr - cy sr],
             [-sp,   cp sr,            cp cr          ]]

    The first column is the body's forward axis in the world: ``(cy cp, sy cp, -sp)``, so a
    positive pitch looks down; a positive roll lifts the body's left (+y) side.

    >>> np.round(rotation_world_from_body(0.0, np.pi / 2)[:, 0], 6).tolist()
    [0.0, 0.0, -1.0]
    """
    y, p, r = np.broadcast_arrays(
        np.asarray(yaw_rad, dtype=float),
        np.asarray(pitch_rad, dtype=float),
        np.asarray(roll_rad, dtype=float),
    )
    cy, sy = np.cos(y), np.sin(y)
    cp, sp = np.cos(p), np.sin(p)
    cr, sr = np.cos(r), np.sin(r)
    rows = [
        [cy * cp, cy * sp * sr - sy * cr, cy * sp * cr + sy * sr],
        [sy * cp, sy * sp * sr + cy * cr, sy * sp * cr - cy * sr],
        [-sp, cp * sr, cp * cr],
    ]
    return np.stack([np.stack(row, axis=-1) for row in rows], axis=-2)


def euler_from_rotation(R_world_body: np.ndarray) -> tuple[float, float, float]:
    """Invert :func:`rotation_world_from_body`: ``(yaw_rad, pitch_rad, roll_rad)`` of a ``(3, 3)``
    rotation, with ``pitch = asin(-R[2, 0])`` in ``[-pi/2, pi/2]``, ``yaw = atan2(R[1, 0], R[0, 0])``,
    ``roll = atan2(R[2, 1], R[2, 2])``. At ``|pitch| = pi/2`` (gimbal lock) the split of the
    remaining angle between yaw and roll is arbitrary."""
    R = np.asarray(R_world_body, dtype=float)
    pitch = float(np.arcsin(np.clip(-R[2, 0], -1.0, 1.0)))
    yaw = float(np.arctan2(R[1, 0], R[0, 0]))
    roll = float(np.arctan2(R[2, 1], R[2, 2]))
    return yaw, pitch, roll


def rotation_world_from_optical(pose: CameraPose) -> np.ndarray:
    """``R_world_optical = R_world_body(pose) @ R_BODY_FROM_OPTICAL``, shape ``(3, 3)``:
    ``p_world = R @ p_optical + position``."""
    return rotation_world_from_body(pose.yaw_rad, pose.pitch_rad, pose.roll_rad) @ R_BODY_FROM_OPTICAL


def intrinsic_matrix(camera: CameraInfo) -> np.ndarray:
    """Pinhole matrix ``K = [[fx, 0, cx], [0, fy, cy], [0, 0, 1]]`` [px], shape ``(3, 3)``."""
    return np.array(
        [
            [camera.fx_px, 0.0, camera.cx_px],
            [0.0, camera.fy_px, camera.cy_px],
            [0.0, 0.0, 1.0],
        ]
    )


def transform_world_from_camera(pose: CameraPose) -> np.ndarray:
    """Homogeneous ``(4, 4)`` transform from the optical frame to the world frame:
    ``[[R_world_optical, t], [0, 1]]`` with ``t`` the camera position [m]. Its inverse maps
    world points into the optical frame (what OFT-style lifting needs with :func:`intrinsic_matrix`)."""
    T = np.eye(4)
    T[:3, :3] = rotation_world_from_optical(pose)
    T[:3, 3] = (pose.x_m, pose.y_m, pose.z_m)
    return T


def world_to_camera(points_world: np.ndarray, pose: CameraPose) -> np.ndarray:
    """Points ``(..., 3)`` in the world frame -> the optical frame [m]:
    ``p_opt = R_world_optical^T (p_world - position)``."""
    p = np.asarray(points_world, dtype=float)
    centre = np.array([pose.x_m, pose.y_m, pose.z_m])
    return (p - centre) @ rotation_world_from_optical(pose)


def camera_to_world(points_camera: np.ndarray, pose: CameraPose) -> np.ndarray:
    """Points ``(..., 3)`` in the optical frame -> the world frame [m] (inverse of
    :func:`world_to_camera`)."""
    p = np.asarray(points_camera, dtype=float)
    centre = np.array([pose.x_m, pose.y_m, pose.z_m])
    return p @ rotation_world_from_optical(pose).T + centre


def project_points(
    points_world: np.ndarray, camera: CameraInfo, pose: CameraPose, min_depth_m: float = 1e-6
) -> tuple[np.ndarray, np.ndarray]:
    """Pinhole projection of world points ``(..., 3)``.

    Returns:
        uv: ``(..., 2)`` pixel coordinates ``(fx X / Z + cx, fy Y / Z + cy)`` [px]; NaN for points
            with depth ``Z <= min_depth_m`` (on or behind the camera plane). Points outside the
            image are not masked: compare with ``width_px`` / ``height_px`` yourself.
        depth: ``(...)`` optical depth ``Z`` [m] (distance along the optical axis, not the
            Euclidean range).
    """
    p = world_to_camera(points_world, pose)
    depth = p[..., 2]
    valid = depth > min_depth_m
    safe = np.where(valid, depth, 1.0)
    u = camera.fx_px * p[..., 0] / safe + camera.cx_px
    v = camera.fy_px * p[..., 1] / safe + camera.cy_px
    uv = np.stack([u, v], axis=-1)
    uv[~valid] = np.nan
    return uv, depth


@lru_cache(maxsize=16)
def pixel_rays_camera(camera: CameraInfo) -> np.ndarray:
    """Ray direction of every pixel centre in the optical frame, scaled to unit depth:
    ``((u - cx) / fx, (v - cy) / fy, 1)``, shape ``(H, W, 3)``, read-only and cached per camera.
    A point at optical depth ``Z`` along pixel ``(u, v)``'s ray is ``Z * rays[v, u]``."""
    u = (np.arange(camera.width_px, dtype=float) - camera.cx_px) / camera.fx_px
    v = (np.arange(camera.height_px, dtype=float) - camera.cy_px) / camera.fy_px
    rays = np.empty((camera.height_px, camera.width_px, 3))
    rays[..., 0] = u[None, :]
    rays[..., 1] = v[:, None]
    rays[..., 2] = 1.0
    rays.setflags(write=False)
    return rays


def pixel_rays_world(camera: CameraInfo, pose: CameraPose, normalize: bool = True) -> np.ndarray:
    """World-frame direction of the ray through every pixel centre, shape ``(H, W, 3)``.

    With ``normalize=True`` the rays are unit vectors; otherwise they are
    ``R_world_optical @ pixel_rays_camera`` (unit optical depth), so that
    ``position + Z * ray`` is the point at optical depth ``Z``.
    """
    rays = pixel_rays_camera(camera) @ rotation_world_from_optical(pose).T
    if normalize:
        rays = rays / np.linalg.norm(rays, axis=-1, keepdims=True)
    return rays


def camera_pose_from_vehicle(
    x_m: float,
    y_m: float,
    z_ground_m: float,
    yaw_rad: float,
    road_pitch_rad: float,
    camera: CameraInfo,
    road_roll_rad: float = 0.0,
) -> CameraPose:
    """World pose of a vehicle-mounted camera.

    The vehicle frame has its origin at the rear-axle centre on the ground
    ``(x_m, y_m, z_ground_m)`` and orientation ``R_wv = Rz(yaw) Ry(road_pitch) Rx(road_roll)``,
    in the same convention as :class:`~clients.sim.scene.CameraPose`: **a positive
    ``road_pitch_rad`` is nose down**, so a road climbing with slope ``dz/ds`` along the heading
    gives ``road_pitch_rad = -atan(dz/ds)``. The camera sits at
    ``p = origin + R_wv @ mount_xyz`` with ``R_world_body = R_wv @ R(mount yaw, pitch, roll)``.

    >>> from clients.sim.scene import CameraInfo
    >>> pose = camera_pose_from_vehicle(10.0, 20.0, 3.0, np.pi / 2, 0.0, CameraInfo())
    >>> [round(v, 6) for v in (pose.x_m, pose.y_m, pose.z_m, pose.yaw_rad)]
    [10.0, 21.5, 4.4, 1.570796]
    """
    R_wv = rotation_world_from_body(yaw_rad, road_pitch_rad, road_roll_rad)
    mount = np.array([camera.mount_x_m, camera.mount_y_m, camera.mount_z_m])
    position = np.array([x_m, y_m, z_ground_m]) + R_wv @ mount
    R_vc = rotation_world_from_body(camera.mount_yaw_rad, camera.mount_pitch_rad, camera.mount_roll_rad)
    yaw, pitch, roll = euler_from_rotation(R_wv @ R_vc)
    return CameraPose(
        x_m=float(position[0]),
        y_m=float(position[1]),
        z_m=float(position[2]),
        yaw_rad=yaw,
        pitch_rad=pitch,
        roll_rad=roll,
    )


def elevation_at(ground: GroundTexture, x_m: np.ndarray | float, y_m: np.ndarray | float) -> np.ndarray:
    """Terrain height [m] at world ``(x_m, y_m)`` by bilinear interpolation of the elevation
    raster (samples at cell centres ``origin + (index + 0.5) * elevation_resolution_m``), with
    the border value held constant outside the raster. Zero everywhere for flat ground.

    This is the height function the renderer intersects camera rays with.
    """
    x = np.asarray(x_m, dtype=float)
    y = np.asarray(y_m, dtype=float)
    if ground.elevation_m is None:
        return np.zeros(np.broadcast(x, y).shape)
    elev = np.asarray(ground.elevation_m, dtype=float)
    he, we = elev.shape
    res = ground.elevation_resolution_m
    fx = np.clip((x - ground.origin_xy_m[0]) / res - 0.5, 0.0, we - 1.0)
    fy = np.clip((y - ground.origin_xy_m[1]) / res - 0.5, 0.0, he - 1.0)
    j0 = np.minimum(np.floor(fx).astype(np.int64), max(we - 2, 0))
    i0 = np.minimum(np.floor(fy).astype(np.int64), max(he - 2, 0))
    j1 = np.minimum(j0 + 1, we - 1)
    i1 = np.minimum(i0 + 1, he - 1)
    ax = fx - j0
    ay = fy - i0
    top = elev[i0, j0] * (1.0 - ax) + elev[i0, j1] * ax
    bottom = elev[i1, j0] * (1.0 - ax) + elev[i1, j1] * ax
    return top * (1.0 - ay) + bottom * ay
