"""Camera maths: rotation convention, projection, pixel rays, vehicle mount, elevation."""

from __future__ import annotations

import numpy as np
import pytest

from clients.sim.render.geometry import (
    camera_pose_from_vehicle,
    camera_to_world,
    elevation_at,
    euler_from_rotation,
    intrinsic_matrix,
    pixel_rays_world,
    project_points,
    rotation_world_from_body,
    rotation_world_from_optical,
    transform_world_from_camera,
    world_to_camera,
)
from clients.sim.scene import CameraInfo, CameraPose, GroundTexture


def _rz(a: float) -> np.ndarray:
    c, s = np.cos(a), np.sin(a)
    return np.array([[c, -s, 0], [s, c, 0], [0, 0, 1.0]])


def _ry(a: float) -> np.ndarray:
    c, s = np.cos(a), np.sin(a)
    return np.array([[c, 0, s], [0, 1.0, 0], [-s, 0, c]])


def _rx(a: float) -> np.ndarray:
    c, s = np.cos(a), np.sin(a)
    return np.array([[1.0, 0, 0], [0, c, -s], [0, s, c]])


def test_rotation_is_rz_ry_rx_and_positive_pitch_looks_down() -> None:
    rng = np.random.default_rng(1)
    for yaw, pitch, roll in rng.uniform(-1.5, 1.5, size=(20, 3)):
        R = rotation_world_from_body(yaw, pitch, roll)
        np.testing.assert_allclose(R, _rz(yaw) @ _ry(pitch) @ _rx(roll), atol=1e-12)
        np.testing.assert_allclose(R @ R.T, np.eye(3), atol=1e-12)
        assert np.linalg.det(R) == pytest.approx(1.0)
        assert euler_from_rotation(R) == pytest.approx((yaw, pitch, roll), abs=1e-9)
    forward = rotation_world_from_body(0.3, 0.2, 0.0)[:, 0]
    assert forward[2] < 0.0  # pitch > 0: looking down
    left = rotation_world_from_body(0.0, 0.0, 0.2)[:, 1]
    assert left[2] > 0.0  # roll > 0: left side up
    batch = rotation_world_from_body(np.zeros(5), np.linspace(0, 1, 5), 0.0)
    assert batch.shape == (5, 3, 3)


def test_optical_axes_follow_the_convention() -> None:
    pose = CameraPose(x_m=1.0, y_m=2.0, z_m=3.0, yaw_rad=np.pi / 2)  # looking north
    ahead, left, up = np.array([1.0, 12.0, 3.0]), np.array([-4.0, 2.0, 3.0]), np.array([1.0, 2.0, 5.0])
    np.testing.assert_allclose(world_to_camera(ahead, pose), [0.0, 0.0, 10.0], atol=1e-12)
    np.testing.assert_allclose(world_to_camera(left, pose), [-5.0, 0.0, 0.0], atol=1e-12)  # x right
    np.testing.assert_allclose(world_to_camera(up, pose), [0.0, -2.0, 0.0], atol=1e-12)  # y down
    pts = np.random.default_rng(0).normal(size=(7, 3)) * 10
    np.testing.assert_allclose(camera_to_world(world_to_camera(pts, pose), pose), pts, atol=1e-9)
    T = transform_world_from_camera(pose)
    np.testing.assert_allclose(T[:3, :3] @ world_to_camera(pts, pose).T + T[:3, 3:4], pts.T, atol=1e-9)


def test_project_points_by_hand() -> None:
    cam = CameraInfo()  # fx = fy = 128, cx = 127.5, cy = 71.5
    pose = CameraPose(x_m=0.0, y_m=0.0, z_m=1.4, yaw_rad=np.pi / 2)  # facing +y
    # (2, 10, 0): 2 m right, 1.4 m below, 10 m ahead.
    uv, depth = project_points(np.array([[2.0, 10.0, 0.0], [0.0, -5.0, 0.0]]), cam, pose)
    np.testing.assert_allclose(uv[0], [127.5 + 128 * 0.2, 71.5 + 128 * 0.14])
    assert depth[0] == pytest.approx(10.0)
    assert np.isnan(uv[1]).all() and depth[1] < 0  # behind the camera
    K = intrinsic_matrix(cam)
    p = world_to_camera(np.array([2.0, 10.0, 0.0]), pose)
    np.testing.assert_allclose((K @ p)[:2] / p[2], uv[0])


def test_pixel_rays_project_back_to_their_pixels() -> None:
    cam = CameraInfo.from_fov(64, 36, 100.0)
    pose = CameraPose(x_m=3.0, y_m=-2.0, z_m=1.7, yaw_rad=0.7, pitch_rad=0.15, roll_rad=-0.05)
    origin = np.array([pose.x_m, pose.y_m, pose.z_m])
    vv, uu = np.mgrid[0 : cam.height_px, 0 : cam.width_px]
    unit = pixel_rays_world(cam, pose)
    np.testing.assert_allclose(np.linalg.norm(unit, axis=-1), 1.0)
    uv, _ = project_points(origin + 17.0 * unit, cam, pose)
    np.testing.assert_allclose(uv[..., 0], uu, atol=1e-9)
    np.testing.assert_allclose(uv[..., 1], vv, atol=1e-9)
    scaled = pixel_rays_world(cam, pose, normalize=False)
    uv, depth = project_points(origin + 5.0 * scaled, cam, pose)
    np.testing.assert_allclose(depth, 5.0)
    np.testing.assert_allclose(uv[..., 0], uu, atol=1e-9)
    # The optical axis is the body's forward axis.
    forward = rotation_world_from_body(pose.yaw_rad, pose.pitch_rad, pose.roll_rad)[:, 0]
    np.testing.assert_allclose(rotation_world_from_optical(pose)[:, 2], forward, atol=1e-12)


def test_camera_pose_from_vehicle_composes_mount() -> None:
    cam = CameraInfo(mount_x_m=1.5, mount_z_m=1.4, mount_pitch_rad=0.05)
    pose = camera_pose_from_vehicle(10.0, 20.0, 3.0, np.pi / 2, 0.0, cam)
    assert (pose.x_m, pose.y_m, pose.z_m) == pytest.approx((10.0, 21.5, 4.4))
    assert (pose.yaw_rad, pose.pitch_rad, pose.roll_rad) == pytest.approx((np.pi / 2, 0.05, 0.0))
    # Climbing a 10 % grade: nose up, i.e. road_pitch = -atan(0.1) in the nose-down-positive convention.
    g = np.arctan(0.1)
    pose = camera_pose_from_vehicle(0.0, 0.0, 0.0, 0.0, -g, cam)
    assert pose.x_m == pytest.approx(1.5 * np.cos(g) - 1.4 * np.sin(g))
    assert pose.z_m == pytest.approx(1.5 * np.sin(g) + 1.4 * np.cos(g))
    assert pose.pitch_rad == pytest.approx(0.05 - g)


def test_elevation_bilinear_at_cell_centres_and_clamped() -> None:
    elev = np.array([[0.0, 1.0, 2.0], [10.0, 11.0, 12.0]])
    g = GroundTexture(np.zeros((4, 6, 3), np.uint8), (100.0, 200.0), 0.5, elev, 2.0)
    # Cell (i, j) centre at (100 + 2 (j + 0.5), 200 + 2 (i + 0.5)).
    assert elevation_at(g, 101.0, 201.0) == pytest.approx(0.0)
    assert elevation_at(g, 104.0, 203.0) == pytest.approx(11.5)
    assert elevation_at(g, 102.0, 202.0) == pytest.approx(0.5 * (0.5 + 10.5))
    assert elevation_at(g, 50.0, 500.0) == pytest.approx(10.0)  # clamped to the border
    flat = GroundTexture(np.zeros((4, 6, 3), np.uint8), (0.0, 0.0), 1.0)
    assert np.all(elevation_at(flat, np.ones(3), np.ones(3)) == 0.0)
