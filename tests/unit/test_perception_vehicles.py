"""The image vehicle detector: nearest footprint points against brute force, the training
targets of a car ahead (label pixel -> ground round trip), the painting of a detection into the
occupancy grid (along the ray, only in the ego's corridor), the checkpoint's own format, and the
perception service painting a detector's vehicle."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch

from services.core.camera import DEFAULT_CAMERA
from services.core.occupancy import DEFAULT_SPEC
from services.perception.pedestrians import (
    PedestrianNet,
    PedestrianNetConfig,
    foot_points_to_vehicle,
)
from services.perception.vehicles import (
    VehicleNet,
    VehiclePaintSettings,
    nearest_footprint_points,
    paint_vehicles,
)
from training import pedestrians as tp


def test_nearest_footprint_point_is_the_closest_point_of_the_rectangle() -> None:
    rng = np.random.default_rng(0)
    boxes = np.column_stack(
        [
            rng.uniform(-20, 20, 40),
            rng.uniform(-20, 20, 40),
            rng.uniform(-math.pi, math.pi, 40),
            rng.uniform(3.5, 5.0, 40),
            rng.uniform(1.6, 2.1, 40),
        ]
    )
    origin = np.array([1.5, 0.2])
    got = nearest_footprint_points(boxes, origin)
    a, w = np.meshgrid(np.linspace(-0.5, 0.5, 201), np.linspace(-0.5, 0.5, 201))
    for box, p in zip(boxes, got, strict=True):
        x, y, yaw, length, width = box
        c, s = math.cos(yaw), math.sin(yaw)
        pts = np.stack([x + c * a * length - s * w * width, y + s * a * length + c * w * width], -1).reshape(
            -1, 2
        )
        best = np.min(np.hypot(*(pts - origin).T))
        assert math.hypot(*(p - origin)) == pytest.approx(best, abs=0.02)
        local = np.array([c * (p[0] - x) + s * (p[1] - y), -s * (p[0] - x) + c * (p[1] - y)])
        assert abs(local[0]) <= length / 2 + 1e-9 and abs(local[1]) <= width / 2 + 1e-9


def test_the_label_of_a_car_ahead_is_its_rear_bumper_on_the_ground() -> None:
    """A car 15 m ahead in the ego's direction: the positive cell's pixel (centre + offset) is
    placed back on the ground at its rear-centre, 15 - 2.25 m ahead."""
    ego = np.array([10.0, 5.0, 0.0, 0.3])  # x, y, speed, yaw
    c, s = math.cos(0.3), math.sin(0.3)
    centre = ego[:2] + 15.0 * np.array([c, s])
    actors = np.zeros((1, 7))
    actors[0, :5] = [centre[0], centre[1], 0.3, 4.5, 1.9]
    actors[0, 6] = tp.VEHICLE_KIND
    heat, offset, mask, visible = tp.frame_targets(actors, ego, DEFAULT_CAMERA, (36, 64), target="vehicles")
    assert len(visible) == 1 and mask.min() == 1.0
    i, j = np.argwhere(heat >= 1.0)[0]
    uv = np.array([[(j + 0.5 + offset[0, i, j]) * 4, (i + 0.5 + offset[1, i, j]) * 4]])
    xy, ok = foot_points_to_vehicle(uv, DEFAULT_CAMERA)
    assert ok[0]
    np.testing.assert_allclose(xy[0], [15.0 - 2.25, 0.0], atol=1e-6)
    np.testing.assert_allclose(visible[0][:2], [12.75, 0.0], atol=1e-9)


def test_a_car_hidden_behind_a_nearer_one_is_masked_not_negative() -> None:
    ego = np.array([0.0, 0.0, 0.0, 0.0])
    actors = np.zeros((2, 7))
    actors[0, :5] = [10.0, 0.0, 0.0, 4.5, 1.9]
    actors[1, :5] = [25.0, 0.0, 0.0, 4.5, 1.9]
    actors[:, 6] = tp.VEHICLE_KIND
    heat, _, mask, visible = tp.frame_targets(actors, ego, DEFAULT_CAMERA, (36, 64), target="vehicles")
    assert len(visible) == 1 and visible[0][0] == pytest.approx(10.0 - 2.25)
    assert (mask == 0).sum() > 0 and int((heat >= 1.0).sum()) == 1


def test_painting_covers_the_car_beyond_its_nearest_point_in_every_channel() -> None:
    spec = DEFAULT_SPEC
    route = np.column_stack([np.arange(30) * 1.5, np.zeros(30)])
    cfg = VehiclePaintSettings()
    got = paint_vehicles(None, spec, np.array([[10.0, 0.0], [12.0, 8.0]]), route, 1.75, DEFAULT_CAMERA, cfg)
    assert got.shape == spec.shape and got.dtype == np.float32

    def cell(x: float, y: float) -> tuple[int, int]:
        return int((x - spec.x_min_m) / spec.resolution_m), int((y - spec.y_min_m) / spec.resolution_m)

    for x in (10.25, 12.0, 14.25):
        np.testing.assert_allclose(got[:, cell(x, 0.0)[0], cell(x, 0.0)[1]], cfg.paint_p, rtol=1e-6)
    assert got[0, cell(9.4, 0.0)[0], cell(9.4, 0.0)[1]] == 0.0  # nothing before its near edge
    assert got[0, cell(15.5, 0.0)[0], cell(15.5, 0.0)[1]] == 0.0  # nor past its length
    assert got[:, cell(13.0, 8.0)[0], cell(13.0, 8.0)[1]].max() == 0.0  # outside the ego's corridor
    oncoming = paint_vehicles(None, spec, np.array([[15.0, 2.55]]), route, 1.75, DEFAULT_CAMERA, cfg)
    assert oncoming.max() == 0.0  # an oncoming car's nearest corner, in the next lane
    everywhere = paint_vehicles(
        got,
        spec,
        np.array([[12.0, 8.0]]),
        route,
        1.75,
        DEFAULT_CAMERA,
        VehiclePaintSettings(corridor_margin_m=math.inf),
    )
    assert everywhere[0, cell(13.0, 8.0)[0], cell(13.0, 8.0)[1]] == pytest.approx(cfg.paint_p)
    assert (everywhere >= got).all()


def test_the_vehicle_checkpoint_has_its_own_format_and_version(tmp_path) -> None:
    net = VehicleNet(PedestrianNetConfig(score_threshold=0.45))
    version = net.save(tmp_path / "v.safetensors", half=False)
    assert version.startswith("vehicles-")
    back = VehicleNet.load(tmp_path / "v.safetensors")
    assert isinstance(back, VehicleNet) and back.model_version == version
    assert back.config.score_threshold == 0.45
    image = torch.randint(0, 256, (1, 3, 144, 256), dtype=torch.uint8)
    torch.testing.assert_close(back(image), net.eval()(image))
    with pytest.raises(ValueError):
        PedestrianNet.load(tmp_path / "v.safetensors")


def _fixed_vehicle_detector(ground_xy: tuple[float, float], camera) -> VehicleNet:
    """A vehicle detector that always finds one vehicle, whose nearest ground point is ``ground_xy``
    (the pedestrian tests' fixed detector, as a :class:`VehicleNet`)."""
    from tests.unit.test_perception_pedestrians import _FixedDetector

    class _FixedVehicleDetector(_FixedDetector, VehicleNet):
        pass

    return _FixedVehicleDetector(ground_xy, camera)


def test_the_perceiver_paints_the_detectors_vehicle_in_the_ego_lane(tmp_path, monkeypatch) -> None:
    from clients.sim.scene import CameraInfo
    from services.core.types import EgoState
    from services.perception import service
    from services.perception.service import Perceiver
    from tests.unit.test_perception_pedestrians import TINY_CAMERA_KW, _observation, _tiny_runtime

    camera = CameraInfo.from_fov(**TINY_CAMERA_KW)
    runtime = _tiny_runtime()
    perceiver = Perceiver(runtime, "perception-test")
    msg = _observation(EgoState(30.0, -4.0, 5.0, 0.7), camera)
    runtime.attach_vehicles(_fixed_vehicle_detector((11.0, 0.0), camera))
    grid = perceiver.compute(msg).occupancy
    i = int(13.0 / 0.5)
    j = int((0.0 + 20.0) / 0.5)
    assert grid.probs[:, i, j].min() >= 0.85 and grid.probs[0, int(9.0 / 0.5), j] == 0.0
    assert runtime.occupancy_version.startswith("vehicles-")
    batch = perceiver.compute_batch([msg, _observation(EgoState(-5.0, 2.0, 3.0, -1.0), camera, "veh-2")])
    np.testing.assert_array_equal(batch[0].occupancy.probs, grid.probs)

    service.load_vehicles(runtime, "none")
    monkeypatch.setattr(service, "DEFAULT_VEHICLES", tmp_path / "absent.safetensors")
    with pytest.raises(ValueError, match="does not exist"):
        service.load_vehicles(runtime, str(tmp_path / "named.safetensors"))
    VehicleNet(PedestrianNetConfig(image_height_px=64, image_width_px=128)).save(tmp_path / "v.safetensors")
    service.load_vehicles(runtime, str(tmp_path / "v.safetensors"))
    assert runtime.vehicle_net.model_version.startswith("vehicles-")
