"""The image pedestrian detector: ground projection round trips, decoding of peaks and offsets,
the painting of detections (and the crossing sweep) into the occupancy grid, the route
projection, the checkpoint round trip, and the training targets and a short training run."""

from __future__ import annotations

import dataclasses
import math
from types import SimpleNamespace

import numpy as np
import pytest
import torch

from services.core.camera import DEFAULT_CAMERA
from services.core.occupancy import OccupancySpec
from services.perception.oft import CameraBatch, project_vehicle_points
from services.perception.pedestrians import (
    PaintSettings,
    PedestrianNet,
    PedestrianNetConfig,
    decode_detections,
    foot_points_to_vehicle,
    paint_pedestrians,
    project_ground_points,
    route_frenet,
)
from training import pedestrians as tp

TILTED = dataclasses.replace(DEFAULT_CAMERA, mount_pitch_rad=0.05, mount_yaw_rad=-0.03, mount_y_m=0.2)


@pytest.mark.parametrize("camera", [DEFAULT_CAMERA, TILTED])
def test_ground_points_round_trip_through_the_image(camera) -> None:
    rng = np.random.default_rng(0)
    xy = np.column_stack([rng.uniform(5.0, 40.0, 50), rng.uniform(-10.0, 10.0, 50)])
    uv, depth = project_ground_points(np.c_[xy, np.zeros(50)], camera)
    assert (depth > 0).all()
    back, valid = foot_points_to_vehicle(uv, camera)
    assert valid.all()
    np.testing.assert_allclose(back, xy, atol=1e-9)


def test_projection_equals_the_oft_pinhole() -> None:
    pts = np.array([[10.0, 2.0, 0.0], [25.0, -4.0, 1.2], [7.0, 0.5, 0.3]])
    uv, depth = project_ground_points(pts, TILTED)
    ref_uv, ref_depth = project_vehicle_points(
        torch.from_numpy(pts)[None], CameraBatch.from_infos([TILTED.as_dict()])
    )
    np.testing.assert_allclose(uv, ref_uv[0].numpy(), atol=1e-6)
    np.testing.assert_allclose(depth, ref_depth[0].numpy(), atol=1e-9)


def test_rays_above_the_horizon_are_invalid() -> None:
    xy, valid = foot_points_to_vehicle(np.array([[128.0, 10.0], [128.0, 120.0]]), DEFAULT_CAMERA)
    assert valid.tolist() == [False, True]
    assert np.isnan(xy[0]).all() and xy[1, 0] > 1.5


def test_decode_finds_the_peaks_with_their_offsets() -> None:
    out = torch.full((1, 3, 36, 64), -8.0)
    out[0, 1:] = 0.0
    out[0, 0, 20, 30] = 3.0  # p = 0.95
    out[0, 1, 20, 30], out[0, 2, 20, 30] = 0.25, -0.4
    out[0, 0, 20, 31] = 1.0  # beside it, lower: not a local maximum
    out[0, 0, 5, 10] = -0.5  # p = 0.38: under the threshold
    dets = decode_detections(out, threshold=0.4)
    assert len(dets) == 1 and dets[0].shape == (1, 3)
    u, v, score = dets[0][0]
    assert u == pytest.approx((30 + 0.5 + 0.25) * 4) and v == pytest.approx((20 + 0.5 - 0.4) * 4)
    assert score == pytest.approx(1 / (1 + math.exp(-3.0)), rel=1e-6)


SPEC = OccupancySpec(times_s=(0.0, 0.5, 1.0, 2.0))
STRAIGHT = np.column_stack([np.arange(0.0, 40.0, 2.0), np.zeros(20)])


def _occupied(probs: np.ndarray, ch: int, x: float, y: float) -> bool:
    i = int((x - SPEC.x_min_m) / SPEC.resolution_m)
    j = int((y - SPEC.y_min_m) / SPEC.resolution_m)
    return bool(probs[ch, i, j] >= 0.85)


def test_a_pedestrian_on_the_sidewalk_is_painted_where_it_is_in_every_channel() -> None:
    before = np.zeros(SPEC.shape, np.float32)
    probs = paint_pedestrians(before, SPEC, np.array([[15.0, -3.2]]), STRAIGHT, 1.75)
    assert not before.any()  # a copy
    for ch in range(len(SPEC.times_s)):
        assert _occupied(probs, ch, 15.0, -3.2)
        assert not _occupied(probs, ch, 15.0, -1.0)  # not swept into the ego's lane


def test_a_pedestrian_on_the_opposing_lane_is_swept_towards_the_ego_lane() -> None:
    probs = paint_pedestrians(None, SPEC, np.array([[15.0, 3.5]]), STRAIGHT, 1.75)
    assert _occupied(probs, 0, 15.0, 3.5) and not _occupied(probs, 0, 15.0, 1.0)
    assert _occupied(probs, 1, 15.0, 3.5 - 0.75)  # 0.5 s at 1.5 m/s
    assert _occupied(probs, 3, 15.0, 0.5) and not _occupied(probs, 3, 15.0, -1.5)  # 2 s: 3 m
    none = paint_pedestrians(
        None, SPEC, np.array([[15.0, 3.5]]), STRAIGHT, 1.75, PaintSettings(walk_speed_mps=0)
    )
    assert not _occupied(none, 3, 15.0, 0.5)


def test_the_sweep_follows_the_route_direction() -> None:
    # a route heading +y (a left turn done): "towards the ego lane" is +x
    route = np.column_stack([np.full(20, 10.0), np.arange(-10.0, 30.0, 2.0)])
    probs = paint_pedestrians(None, SPEC, np.array([[6.5, 5.0]]), route, 1.75)  # d = +3.5
    assert _occupied(probs, 3, 9.5, 5.0)


def test_route_frenet_signs_and_arc_length() -> None:
    s, d, tangent = route_frenet(np.array([[5.0, 1.0], [9.0, -2.0]]), STRAIGHT)
    np.testing.assert_allclose(s, [5.0, 9.0])
    np.testing.assert_allclose(d, [1.0, -2.0])
    np.testing.assert_allclose(tangent, [[1.0, 0.0], [1.0, 0.0]])
    with pytest.raises(ValueError):
        route_frenet(np.zeros((1, 2)), np.zeros((3, 2)))


def test_checkpoint_round_trip(tmp_path) -> None:
    torch.manual_seed(0)
    net = PedestrianNet(PedestrianNetConfig(score_threshold=0.35)).eval()
    image = torch.randint(0, 256, (2, 3, 144, 256), dtype=torch.uint8)
    out = net(image)
    assert out.shape == (2, 3, 36, 64)
    version = net.save(tmp_path / "p.safetensors", half=False)
    loaded = PedestrianNet.load(tmp_path / "p.safetensors")
    assert loaded.model_version == version and loaded.config.score_threshold == 0.35
    torch.testing.assert_close(loaded(image), out)


def _actors(*rows) -> np.ndarray:
    a = np.zeros((4, 7), np.float32)
    for k, row in enumerate(rows):
        a[k] = row
    return a


EGO = np.array([100.0, 50.0, 5.0, 0.5])


def _world(x: float, y: float) -> tuple[float, float]:
    c, s = math.cos(EGO[3]), math.sin(EGO[3])
    return EGO[0] + c * x - s * y, EGO[1] + s * x + c * y


def test_targets_mark_the_visible_pedestrian_and_mask_the_hidden_one() -> None:
    cam = SimpleNamespace(**DEFAULT_CAMERA.as_dict())
    visible = (*_world(15.0, 2.0), 0.0, 0.5, 0.6, 1.2, 2)
    hidden = (*_world(20.0, -2.0), 0.0, 0.5, 0.6, 1.2, 2)
    car = (*_world(10.0, -1.3), EGO[3], 4.5, 1.9, 5.0, 1)  # in front of the hidden one
    behind = (*_world(-5.0, 0.0), 0.0, 0.5, 0.6, 1.2, 2)
    heat, offset, mask, vis = tp.frame_targets(_actors(visible, hidden, car, behind), EGO, cam, (36, 64))
    assert len(vis) == 1 and vis[0][:2] == pytest.approx((15.0, 2.0))
    uv, _ = project_ground_points(np.array([[15.0, 2.0, 0.0]]), cam)
    i, j = int(uv[0, 1] // 4), int(uv[0, 0] // 4)
    assert heat[i, j] == 1.0 and (heat >= 1.0).sum() == 1
    assert offset[0, i, j] == pytest.approx(uv[0, 0] / 4 - (j + 0.5), abs=1e-5)  # float32
    assert (mask == 0).sum() > 0  # the hidden pedestrian's cells
    huv, _ = project_ground_points(np.array([[20.0, -2.0, 0.0]]), cam)
    assert mask[int(huv[0, 1] // 4), int(huv[0, 0] // 4)] == 0.0


def test_the_loss_falls_on_a_fixed_batch() -> None:
    torch.manual_seed(0)
    net = PedestrianNet()
    images = torch.randint(0, 256, (4, 3, 144, 256), dtype=torch.uint8)
    images[:, :, 80:100, 100:106] = 200  # a bright upright figure
    heat = torch.zeros(4, 36, 64)
    heat[:, 24, 25] = 1.0
    offset, mask = torch.zeros(4, 2, 36, 64), torch.ones(4, 36, 64)
    opt = torch.optim.AdamW(net.parameters(), lr=3e-3)
    first = None
    for _ in range(40):
        loss = tp.loss_fn(net(images), heat, offset, mask)
        first = float(loss.detach()) if first is None else first
        opt.zero_grad()
        loss.backward()
        opt.step()
    assert float(loss.detach()) < 0.5 * first


# ---------------------------------------------------------------- in the perception service
TINY_CAMERA_KW = dict(width_px=128, height_px=64, hfov_deg=90.0, mount_x_m=1.5, mount_z_m=1.4)


class _FixedDetector(PedestrianNet):
    """A detector that always finds one pedestrian, at the foot pixel of ``ground_xy``."""

    def __init__(self, ground_xy: tuple[float, float], camera) -> None:
        super().__init__(PedestrianNetConfig(image_height_px=64, image_width_px=128, score_threshold=0.5))
        uv, _ = project_ground_points(np.array([[*ground_xy, 0.0]]), camera)
        self.cell = (int(uv[0, 1] // 4), int(uv[0, 0] // 4))
        self.offset = (uv[0, 0] / 4 - (self.cell[1] + 0.5), uv[0, 1] / 4 - (self.cell[0] + 0.5))

    def forward(self, image: torch.Tensor) -> torch.Tensor:
        out = torch.full((image.shape[0], 3, 16, 32), -9.0)
        out[:, 1:] = 0.0
        i, j = self.cell
        out[:, 0, i, j] = 4.0
        out[:, 1, i, j], out[:, 2, i, j] = self.offset
        return out


def _tiny_runtime():
    from services.perception.inference import PerceptionRuntime
    from services.perception.model import PerceptionConfig, PerceptionNet

    torch.manual_seed(0)
    cfg = PerceptionConfig(
        image_height_px=64,
        image_width_px=128,
        bev_x_min_m=0.0,
        bev_x_max_m=16.0,
        bev_y_min_m=-8.0,
        bev_y_max_m=8.0,
        bev_resolution_m=1.0,
        voxel_layers=2,
        resnet_channels=16,
        attention_channels=8,
        encoder_channels=(16, 32),
        encoder_hidden=64,
        embedding_dim=32,
        decoder_height_px=16,
        decoder_width_px=32,
        decoder_channels=16,
        precision="fp32",
    )
    return PerceptionRuntime(PerceptionNet(cfg, load_pretrained=False), precision="fp32", compile=False)


def _observation(ego, camera, vehicle: str = "veh-1"):
    from services.core.types import Route
    from services.runtime import codec

    c, s = math.cos(ego.yaw_rad), math.sin(ego.yaw_rad)
    wp = np.column_stack([np.arange(20) * 2.0, np.zeros(20)])
    route = Route(
        np.column_stack([ego.x_m + c * wp[:, 0] - s * wp[:, 1], ego.y_m + s * wp[:, 0] + c * wp[:, 1]])
    )
    image = np.random.default_rng(3).integers(0, 256, (64, 128, 3), dtype=np.uint8)
    header = codec.make_header(vehicle, episode_id="ep", sequence=1, sim_time_s=1.0)
    payload = codec.encode_observation(header, image, camera, route, ego, [], target_speed_mps=8.0)
    return codec.decode_observation(payload.SerializeToString())


def test_the_perceiver_paints_the_detectors_pedestrians_into_the_grid() -> None:
    from clients.sim.scene import CameraInfo
    from services.core.occupancy import DEFAULT_SPEC
    from services.core.types import EgoState
    from services.perception.service import Perceiver
    from services.runtime import codec
    from services.runtime.topics import EMBEDDING

    camera = CameraInfo.from_fov(**TINY_CAMERA_KW)
    runtime = _tiny_runtime()
    perceiver = Perceiver(runtime, "perception-test")
    msg = _observation(EgoState(30.0, -4.0, 5.0, 0.7), camera)
    assert perceiver.compute(msg).occupancy is None  # neither network
    runtime.attach_pedestrians(_FixedDetector((12.0, 3.5), camera))  # on the opposing lane
    grid = perceiver.compute(msg).occupancy
    assert grid.spec == DEFAULT_SPEC and grid.pose == (30.0, -4.0, 0.7)
    i, j = int(12.0 / 0.5), int((3.5 + 20.0) / 0.5)
    assert grid.probs[0, i, j] >= 0.85 and grid.probs[-1, i, int((0.5 + 20.0) / 0.5)] >= 0.85  # swept
    assert grid.probs[0, i, int((0.5 + 20.0) / 0.5)] == 0.0
    other = _observation(EgoState(-5.0, 2.0, 3.0, -1.0), camera, "veh-2")
    batch = perceiver.compute_batch([msg, other])
    for got, one in zip(batch, (msg, other), strict=True):
        np.testing.assert_array_equal(got.occupancy.probs, perceiver.compute(one).occupancy.probs)
    back = codec.decode_embedding(perceiver.encode(msg, batch[0])[EMBEDDING].SerializeToString())
    assert back.occupancy_msg.model_version.startswith("pedestrians-")


def test_load_pedestrians_none_missing_default_and_explicit(tmp_path, monkeypatch) -> None:
    from services.perception import service

    runtime = _tiny_runtime()
    service.load_pedestrians(runtime, "none")
    assert runtime.pedestrian_net is None
    monkeypatch.setattr(service, "DEFAULT_PEDESTRIANS", tmp_path / "absent.safetensors")
    service.load_pedestrians(runtime, "")
    assert runtime.pedestrian_net is None
    with pytest.raises(ValueError, match="does not exist"):
        service.load_pedestrians(runtime, str(tmp_path / "named.safetensors"))
    net = PedestrianNet(PedestrianNetConfig(image_height_px=64, image_width_px=128))
    net.save(tmp_path / "p.safetensors")
    service.load_pedestrians(runtime, str(tmp_path / "p.safetensors"))
    assert (
        runtime.pedestrian_net.model_version == PedestrianNet.load(tmp_path / "p.safetensors").model_version
    )
    with pytest.raises(ValueError, match="takes 256x144"):
        runtime.attach_pedestrians(PedestrianNet())
