"""Perception OFT: camera maths against the simulator's reference, where image features land on
the ground, integral-image box averages, visibility, per-sample cameras and the plan cache."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch

from clients.sim.render.geometry import camera_pose_from_vehicle, project_points, rotation_world_from_body
from clients.sim.scene import CameraInfo
from services.perception.oft import (
    BevGrid,
    CameraBatch,
    OrthographicFeatureTransform,
    as_camera_batch,
    project_vehicle_points,
    rotation_from_euler,
)


@pytest.fixture(autouse=True)
def _one_torch_thread():
    previous = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(previous)


def _random_camera(rng: np.random.Generator) -> CameraInfo:
    w, h = int(rng.integers(160, 400)), int(rng.integers(90, 240))
    return CameraInfo(
        width_px=w,
        height_px=h,
        fx_px=float(rng.uniform(80, 300)),
        fy_px=float(rng.uniform(80, 300)),
        cx_px=float(rng.uniform(0.3, 0.7) * w),
        cy_px=float(rng.uniform(0.3, 0.7) * h),
        mount_x_m=float(rng.uniform(-1, 3)),
        mount_y_m=float(rng.uniform(-0.5, 0.5)),
        mount_z_m=float(rng.uniform(0.8, 2.5)),
        mount_yaw_rad=float(rng.uniform(-0.5, 0.5)),
        mount_pitch_rad=float(rng.uniform(-0.2, 0.4)),
        mount_roll_rad=float(rng.uniform(-0.1, 0.1)),
    )


def test_rotation_matches_the_reference_convention() -> None:
    rng = np.random.default_rng(0)
    angles = rng.uniform(-1.5, 1.5, size=(32, 3))
    ours = rotation_from_euler(*(torch.tensor(angles[:, k]) for k in range(3))).numpy()
    ref = rotation_world_from_body(angles[:, 0], angles[:, 1], angles[:, 2])
    np.testing.assert_allclose(ours, ref, atol=1e-12)


def test_projection_agrees_with_clients_sim_project_points() -> None:
    """Vehicle-frame points projected by us == world points projected by the simulator's geometry,
    for random cameras, vehicle poses and road pitch/roll (the vehicle frame tilts with the road)."""
    rng = np.random.default_rng(1)
    for _ in range(10):
        cam = _random_camera(rng)
        x0, y0, z0, yaw, road_pitch, road_roll = rng.uniform(
            [-50, -50, -2, -3, -0.1, -0.05], [50, 50, 2, 3, 0.1, 0.05]
        )
        pose = camera_pose_from_vehicle(x0, y0, z0, yaw, road_pitch, cam, road_roll_rad=road_roll)
        pts_v = rng.uniform([-5, -20, -1], [40, 20, 4], size=(200, 3))
        R_wv = rotation_world_from_body(yaw, road_pitch, road_roll)
        pts_w = pts_v @ R_wv.T + np.array([x0, y0, z0])
        uv_ref, depth_ref = project_points(pts_w, cam, pose)
        uv, depth = project_vehicle_points(torch.tensor(pts_v)[None], as_camera_batch(cam))
        np.testing.assert_allclose(depth[0].numpy(), depth_ref, atol=1e-9)
        front = depth_ref > 1e-6
        assert front.any() and (~front).any()
        np.testing.assert_allclose(uv[0].numpy()[front], uv_ref[front], rtol=1e-9, atol=1e-6)
        assert np.isnan(uv[0].numpy()[~front]).all()


def test_level_camera_projects_the_horizon_and_the_ground_by_hand() -> None:
    cam = as_camera_batch(CameraInfo())  # fx = fy = 128, (cx, cy) = (127.5, 71.5), mount (1.5, 0, 1.4)
    pts = torch.tensor([[[11.5, 0.0, 0.0], [1001.5, 0.0, 1.4], [11.5, 2.0, 1.4]]], dtype=torch.float64)
    uv, depth = project_vehicle_points(pts, cam)
    np.testing.assert_allclose(
        uv[0].numpy(), [[127.5, 71.5 + 128 * 0.14], [127.5, 71.5], [127.5 - 25.6, 71.5]]
    )
    np.testing.assert_allclose(depth[0].numpy(), [10.0, 1000.0, 10.0])


def _ground_point_by_hand(u: float, v: float, cam: CameraInfo) -> np.ndarray:
    """Where the ray through pixel (u, v) meets the ground z = 0, vehicle frame (mount yaw + pitch only)."""
    d_opt = np.array([(u - cam.cx_px) / cam.fx_px, (v - cam.cy_px) / cam.fy_px, 1.0])
    d_body = np.array([d_opt[2], -d_opt[0], -d_opt[1]])  # optical z = body x, x = -y_body, y = -z_body
    p, y = cam.mount_pitch_rad, cam.mount_yaw_rad
    ry = np.array([[math.cos(p), 0, math.sin(p)], [0, 1, 0], [-math.sin(p), 0, math.cos(p)]])  # +pitch: down
    rz = np.array([[math.cos(y), -math.sin(y), 0], [math.sin(y), math.cos(y), 0], [0, 0, 1]])
    d_v = rz @ ry @ d_body
    assert d_v[2] < 0, "pixel above the horizon"
    t = cam.mount_z_m / -d_v[2]
    return np.array([cam.mount_x_m, cam.mount_y_m, cam.mount_z_m]) + t * d_v


@pytest.mark.parametrize(
    ("pixel_rc", "yaw"), [((12, 16), 0.0), ((10, 8), 0.0), ((14, 25), 0.2), ((11, 5), 0.2), ((16, 16), -0.3)]
)
def test_feature_at_a_pixel_lands_in_the_ground_cell_that_pixel_sees(
    pixel_rc: tuple[int, int], yaw: float
) -> None:
    """A single lit feature pixel (stride-8 map, like the model's) lights the BEV cells of its own
    ground footprint and nothing else; the cell under the pixel centre is among the brightest."""
    cam = CameraInfo(mount_pitch_rad=0.08, mount_yaw_rad=yaw, mount_y_m=0.3)
    grid = BevGrid()
    oft = OrthographicFeatureTransform(grid, [0.0, 0.05])
    H, W, s = 18, 32, 8
    r, c = pixel_rc
    feats = torch.zeros(1, 1, 1, H, W)
    feats[0, 0, 0, r, c] = 1.0
    out = oft(feats, cam)[0, 0].numpy()
    centre = _ground_point_by_hand(s * c + (s - 1) / 2, s * r + (s - 1) / 2, cam)
    corners = np.array(
        [_ground_point_by_hand(s * cc - 0.5, s * rr - 0.5, cam) for rr in (r, r + 1) for cc in (c, c + 1)]
    )
    i_c, j_c = int((centre[0] - grid.x_min_m) // 0.5), int((centre[1] - grid.y_min_m) // 0.5)
    assert out.max() > 0.0
    assert out[i_c, j_c] >= 0.5 * out.max()
    # every lit cell overlaps the footprint, widened by one cell and by the 5 cm layer's parallax
    far = np.linalg.norm(corners[:, :2] - [cam.mount_x_m, cam.mount_y_m], axis=1).max()
    margin = grid.resolution_m + 0.05 * far / (cam.mount_z_m - 0.05)
    lo, hi = corners[:, :2].min(0) - margin, corners[:, :2].max(0) + margin
    ii, jj = np.nonzero(out > 1e-6)
    x_lo, y_lo = grid.x_min_m + ii * 0.5, grid.y_min_m + jj * 0.5
    assert (x_lo + 0.5 >= lo[0]).all() and (x_lo <= hi[0]).all()
    assert (y_lo + 0.5 >= lo[1]).all() and (y_lo <= hi[1]).all()


def test_box_average_of_a_constant_map_is_the_constant_on_visible_voxels() -> None:
    """Box averages reproduce a constant exactly, so OFT(sum over layers) = value x visible layers."""
    cam = as_camera_batch(CameraInfo(mount_pitch_rad=0.05))
    oft = OrthographicFeatureTransform(BevGrid(), [0.0, 0.75, 1.5, 2.25, 3.0])
    values = torch.tensor([1.0, -2.0, 0.5, 3.0]).reshape(1, 4, 1, 1, 1)
    feats = values.expand(1, 4, 2, 18, 32).clone()
    out = oft(feats, cam)[0]
    vis = oft.visibility(cam, (18, 32))[0].float()  # (Z, X, Y)
    expected = (vis * values.reshape(4, 1, 1)).sum(0)
    torch.testing.assert_close(out[0], expected, atol=2e-4, rtol=1e-5)
    torch.testing.assert_close(out[1], expected, atol=2e-4, rtol=1e-5)


def test_box_average_matches_brute_force_float64_on_random_features() -> None:
    """The sparse plan (merged integral-image lookups) equals area-weighted pixel averages."""
    cam = CameraBatch.from_infos([CameraInfo(mount_pitch_rad=0.1)])
    grid = BevGrid(0.0, 20.0, -10.0, 10.0, 2.0)
    oft = OrthographicFeatureTransform(grid, [0.0, 1.0, 2.0])
    H, W = 9, 16
    feats = torch.rand(1, 2, 3, H, W, generator=torch.Generator().manual_seed(0))
    out = oft(feats, cam)[0].double()
    # brute force: project the 8 corners of each voxel, rectangle in feature units, overlap areas
    xs, ys, zs = grid.x_edges(), grid.y_edges(), torch.tensor(oft.z_edges_m, dtype=torch.float64)
    ref = torch.zeros(3, grid.nx, grid.ny, dtype=torch.float64)
    for i in range(grid.nx):
        for j in range(grid.ny):
            for k in range(2):
                c = torch.tensor(
                    [[x, y, z] for x in xs[i : i + 2] for y in ys[j : j + 2] for z in zs[k : k + 2]],
                    dtype=torch.float64,
                )
                uv, depth = project_vehicle_points(c[None], cam)
                if (depth <= oft.min_depth_m).any():
                    continue
                a = ((uv[0, :, 0] + 0.5) * W / 256).clamp(0, W)
                b = ((uv[0, :, 1] + 0.5) * H / 144).clamp(0, H)
                a0, a1, b0, b1 = a.min(), a.max(), b.min(), b.max()
                if a1 - a0 <= 1e-9 or b1 - b0 <= 1e-9:
                    continue
                ov_a = (
                    torch.minimum(torch.arange(1, W + 1), a1) - torch.maximum(torch.arange(W), a0)
                ).clamp_min(0)
                ov_b = (
                    torch.minimum(torch.arange(1, H + 1), b1) - torch.maximum(torch.arange(H), b0)
                ).clamp_min(0)
                w = ov_b[:, None] * ov_a[None, :] / ((a1 - a0) * (b1 - b0))
                ref[:, i, j] += (feats[0, k].double() * w).sum((-1, -2))
    assert ref.abs().sum() > 0
    torch.testing.assert_close(out, ref, atol=1e-4, rtol=1e-4)


def test_voxels_behind_or_beside_the_camera_are_invisible_and_zero() -> None:
    grid = BevGrid()
    cam = as_camera_batch(CameraInfo())  # 90 deg hfov, mount x = 1.5 m, level
    oft = OrthographicFeatureTransform(grid, [0.0, 1.0, 2.0])
    vis = oft.visibility(cam, (18, 32))[0].any(0)  # (X, Y)
    cell = lambda x, y: (int(x / 0.5), int((y + 20) / 0.5))  # noqa: E731
    assert vis[cell(30.2, 0.2)] and vis[cell(20.2, -10.2)]
    assert not vis[cell(1.2, 0.2)]  # behind the camera plane (x < 1.5 m + min depth)
    assert not vis[cell(8.2, 15.2)] and not vis[cell(8.2, -15.2)]  # outside the 90 deg field of view
    out = oft(torch.ones(1, 2, 4, 18, 32), cam)[0]
    assert (out[:, ~vis] == 0).all() and (out[:, vis] > 0).all()


def test_camera_info_is_data_not_baked_in() -> None:
    """Another camera moves the features; a batch of two cameras equals two single-camera calls."""
    oft = OrthographicFeatureTransform(BevGrid(), [0.0, 1.0, 2.0])
    feats = torch.rand(2, 2, 8, 18, 32, generator=torch.Generator().manual_seed(1))
    level, pitched = CameraInfo(), CameraInfo(mount_pitch_rad=0.15, fx_px=150.0)
    a = oft(feats[:1], level)
    b = oft(feats[:1], pitched)
    assert (a - b).abs().max() > 0.1
    both = oft(feats, CameraBatch.from_infos([level, pitched]))
    torch.testing.assert_close(both[0], oft(feats[:1], level)[0])
    torch.testing.assert_close(both[1], oft(feats[1:], pitched)[0])
    as_dict = {k: torch.tensor([getattr(level, k)] * 2, dtype=torch.float64) for k in vars(level)}
    torch.testing.assert_close(oft(feats, as_dict), oft(feats, level))


def test_plan_is_cached_per_camera_and_bounded() -> None:
    oft = OrthographicFeatureTransform(BevGrid(0, 10, -5, 5, 1.0), [0.0, 1.0], cache_size=2)
    cams = [as_camera_batch(CameraInfo(mount_pitch_rad=p)) for p in (0.0, 0.1, 0.2)]
    first = oft.plan(cams[0], (18, 32))
    assert oft.plan(cams[0], (18, 32)) is first
    assert oft.plan(cams[0], (9, 16)) is not first  # the feature size is part of the key
    oft.plan(cams[1], (18, 32))
    oft.plan(cams[2], (18, 32))
    assert len(oft._plans) == 2
    assert oft.plan(cams[0], (18, 32)) is not first  # evicted, rebuilt


def test_oft_gradient_reaches_the_features() -> None:
    oft = OrthographicFeatureTransform(BevGrid(10, 30, -10, 10, 1.0), [0.0, 1.0, 2.0])
    feats = torch.rand(2, 2, 4, 18, 32, requires_grad=True)
    oft(feats, CameraInfo()).square().sum().backward()
    assert feats.grad is not None and feats.grad.abs().sum() > 0
    # level camera at 1.4 m, voxels 8.5..28.5 m ahead and below 2 m: nothing above v = 62.5 px (row 7)
    # (up to float32 rounding of the integral image's cancelling sums)
    g = feats.grad.abs()
    assert g[:, :, :, :7].max() < 1e-4 * g.max() and g[:, :, :, 7:].sum() > 0


def test_bad_inputs_raise() -> None:
    oft = OrthographicFeatureTransform(BevGrid(), [0.0, 1.0])
    with pytest.raises(ValueError, match="N_z=1"):
        oft(torch.zeros(1, 2, 4, 18, 32), CameraInfo())
    with pytest.raises(ValueError, match="batch"):
        oft(torch.zeros(3, 1, 4, 18, 32), CameraBatch.from_infos([CameraInfo(), CameraInfo()]))
    with pytest.raises(ValueError, match="fx"):
        CameraBatch.from_infos([CameraInfo(fx_px=0.0)])
    with pytest.raises(ValueError, match="increasing"):
        OrthographicFeatureTransform(BevGrid(), [1.0, 1.0])
    with pytest.raises(ValueError, match="multiple"):
        BevGrid(0.0, 10.0, -5.0, 5.0, 0.3)
