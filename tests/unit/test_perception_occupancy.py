"""Occupancy in perception: the :class:`OccupancyNet` (its own image network + OFT + BEV head)
attached to the runtime beside the embedding (same frame and camera), its checkpoint (format
``dgp.occupancy`` version 2, content-hashed, no perception version), the image-size check on
attach, the Perceiver's SceneEmbedding occupancy in the ego's frame, and ``load_occupancy``'s
choices (untrained tiny models, eager fp32)."""

from __future__ import annotations

import json
import logging

import numpy as np
import pytest
import torch

from clients.sim.scene import CameraInfo
from services.core.types import EgoState, Route
from services.perception.inference import PerceptionRuntime
from services.perception.model import PerceptionConfig, PerceptionNet
from services.perception.occupancy import (
    CHECKPOINT_FORMAT,
    OccupancyHeadConfig,
    OccupancyNet,
    OccupancyNetConfig,
    read_occupancy_info,
)
from services.perception.oft import CameraBatch
from services.perception.service import Perceiver, load_occupancy
from services.runtime import codec
from services.runtime.topics import EMBEDDING

TINY = PerceptionConfig(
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
CAMERA = CameraInfo.from_fov(width_px=128, height_px=64, hfov_deg=90.0, mount_x_m=1.5, mount_z_m=1.4)
WAYPOINTS = np.array([[2.0 * k, 0.05 * k * k] for k in range(20)], dtype=np.float32)


@pytest.fixture(autouse=True)
def _one_torch_thread():
    previous = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(previous)


@pytest.fixture(scope="module")
def runtime() -> PerceptionRuntime:
    torch.manual_seed(0)
    return PerceptionRuntime(PerceptionNet(TINY, load_pretrained=False), precision="fp32", compile=False)


def _config(height: int = 64, width: int = 128, **head_overrides) -> OccupancyNetConfig:
    head = OccupancyHeadConfig(
        in_channels=8,
        hidden=8,
        x_min_m=0.0,
        x_max_m=16.0,
        y_min_m=-8.0,
        y_max_m=8.0,
        resolution_m=1.0,
        **head_overrides,
    )
    return OccupancyNetConfig(
        image_height_px=height,
        image_width_px=width,
        channels=(8, 8, 16, 16),
        layer_channels=8,
        voxel_layers=2,
        head=head,
    )


def _net(seed: int = 1, **kwargs) -> OccupancyNet:
    torch.manual_seed(seed)
    net = OccupancyNet(_config(**kwargs))
    # non-trivial batch-norm statistics, so that a save/load that lost them would show
    with torch.no_grad():
        for m in net.modules():
            if isinstance(m, torch.nn.BatchNorm2d):
                m.running_mean.uniform_(-0.5, 0.5)
                m.running_var.uniform_(0.5, 2.0)
    return net.eval()


def _image(seed: int = 0) -> np.ndarray:
    return np.random.default_rng(seed).integers(0, 256, (64, 128, 3), dtype=np.uint8)


def _batch(*seeds: int) -> torch.Tensor:
    return torch.stack([torch.from_numpy(_image(s)).permute(2, 0, 1) for s in seeds])


@pytest.fixture
def fresh(runtime: PerceptionRuntime):
    """The shared runtime with no network attached before and after the test."""
    runtime.occupancy_net = None
    yield runtime
    runtime.occupancy_net = None


def test_config_checks_and_dict_round_trip() -> None:
    cfg = _config(times_s=(0.0, 1.0))
    assert OccupancyNetConfig.from_dict(json.loads(json.dumps(cfg.to_dict()))) == cfg
    assert cfg.spec == cfg.head.spec and cfg.spec.shape == (2, 16, 16)
    assert OccupancyNetConfig().spec.shape == (5, 80, 80)  # the default: perception's BEV grid
    with pytest.raises(ValueError, match="in_channels"):
        OccupancyNetConfig(layer_channels=16)  # the default head reads 24 channels
    with pytest.raises(ValueError, match="multiples of 16"):
        _config(height=72)


def test_full_resolution_variant_and_the_first_networks_config_dict() -> None:
    # the first networks' dict has neither input_pool nor strides (their content hash keeps)
    legacy = OccupancyNetConfig().to_dict()
    assert "input_pool" not in legacy and "strides" not in legacy
    assert OccupancyNetConfig.from_dict(legacy) == OccupancyNetConfig()
    full = OccupancyNetConfig(input_pool=1, strides=(2, 2, 1, 1))
    assert full.to_dict()["input_pool"] == 1
    assert OccupancyNetConfig.from_dict(json.loads(json.dumps(full.to_dict()))) == full
    cam = CameraBatch.from_infos([CameraInfo.from_fov(width_px=256, height_px=144, hfov_deg=90.0)])
    net = OccupancyNet(full).eval()
    image = torch.randint(0, 255, (1, 3, 144, 256), dtype=torch.uint8)
    with torch.no_grad():
        feats = net.layers(net.image(torch.zeros(1, 3, 144, 256)))
        assert feats.shape[-2:] == (36, 64)  # stride 4 of the full image: twice the rows
        assert net(image, cam).shape == (1, 5, 80, 80)
    with pytest.raises(ValueError, match="input_pool"):
        OccupancyNetConfig(input_pool=0)
    with pytest.raises(ValueError, match="strides"):
        OccupancyNetConfig(strides=(2, 2, 1))


def test_attach_refuses_a_network_for_another_image_size(fresh: PerceptionRuntime) -> None:
    other = _net(height=144, width=256)
    with pytest.raises(ValueError, match="256x144") as info:
        fresh.attach_occupancy(other)
    assert "128x64" in str(info.value)
    assert fresh.occupancy_net is None
    net = _net()
    net.train()
    fresh.attach_occupancy(net)
    assert fresh.occupancy_net is net and not net.training
    assert not any(p.requires_grad for p in net.parameters())


def test_embed_one_with_occupancy_is_embed_one_plus_the_networks_probabilities(
    fresh: PerceptionRuntime,
) -> None:
    image = _image(3)
    m_plain, none = fresh.embed_one_with_occupancy(image, CAMERA, WAYPOINTS, 5.0, 9.0)
    assert none is None
    net = _net()
    fresh.attach_occupancy(net)
    m, probs = fresh.embed_one_with_occupancy(image, CAMERA, WAYPOINTS, 5.0, 9.0)
    expected_m = fresh.embed_one(image, CAMERA, WAYPOINTS, 5.0, 9.0)
    np.testing.assert_allclose(m, expected_m, rtol=1e-6, atol=1e-6)
    np.testing.assert_allclose(m_plain, expected_m, rtol=1e-6, atol=1e-6)
    assert m.shape == (TINY.embedding_dim,) and m.dtype == np.float32
    assert probs.shape == net.config.spec.shape == (5, 16, 16) and probs.dtype == np.float32
    assert probs.min() >= 0.0 and probs.max() <= 1.0 and probs.std() > 0.0
    # they are the sigmoid of the network's logits for this frame and camera
    with torch.inference_mode():
        expected = torch.sigmoid(net(_batch(3), CameraBatch.from_infos([CAMERA])))[0].numpy()
    np.testing.assert_allclose(probs, expected, atol=1e-5)
    # another image, other probabilities
    _, other = fresh.embed_one_with_occupancy(_image(4), CAMERA, WAYPOINTS, 5.0, 9.0)
    assert np.abs(other - probs).max() > 1e-4
    # the observation's camera is the one projected: a pitched camera, other probabilities
    pitched = CameraInfo.from_fov(
        width_px=128, height_px=64, hfov_deg=90.0, mount_x_m=1.5, mount_z_m=1.4, mount_pitch_rad=0.15
    )
    m_pitched, by_pitched = fresh.embed_one_with_occupancy(image, pitched, WAYPOINTS, 5.0, 9.0)
    with torch.inference_mode():
        expected = torch.sigmoid(net(_batch(3), CameraBatch.from_infos([pitched])))[0].numpy()
    np.testing.assert_allclose(by_pitched, expected, atol=1e-5)
    assert np.abs(by_pitched - probs).max() > 1e-4
    np.testing.assert_allclose(m_pitched, fresh.embed_one(image, pitched, WAYPOINTS, 5.0, 9.0), atol=1e-6)


def test_network_takes_uint8_or_unit_float_images_per_camera() -> None:
    net = _net()
    images = _batch(5, 6)
    cams = CameraBatch.from_infos([CAMERA, CAMERA])
    with torch.no_grad():
        logits = net(images, cams)
        torch.testing.assert_close(net(images.float() / 255.0, cams), logits, rtol=1e-5, atol=1e-5)
        # a batch is its frames one by one
        torch.testing.assert_close(
            net(images[1:], CameraBatch.from_infos([CAMERA])), logits[1:], atol=1e-5, rtol=1e-5
        )
    assert logits.shape == (2, 5, 16, 16) and logits.dtype == torch.float32


def test_checkpoint_round_trip_keeps_outputs_and_version(tmp_path) -> None:
    net = _net(times_s=(0.0, 1.0, 2.0))
    images, cams = _batch(5, 6), CameraBatch.from_infos([CAMERA, CAMERA])
    with torch.no_grad():
        expected = net(images, cams)
    exact = tmp_path / "occ32.safetensors"
    version = net.save(exact, half=False)
    assert version.startswith("occupancy-") and net.model_version == version
    loaded = OccupancyNet.load(exact)
    assert loaded.model_version == version
    assert (
        loaded.config == net.config and loaded.config.spec.times_s == (0.0, 1.0, 2.0) and not loaded.training
    )
    with torch.no_grad():
        torch.testing.assert_close(loaded(images, cams), expected, rtol=0, atol=0)
    # the default float16 file: its own version, outputs within half precision
    half = tmp_path / "occ16.safetensors"
    version16 = net.save(half)
    assert version16 != version and OccupancyNet.load(half).model_version == version16
    with torch.no_grad():
        torch.testing.assert_close(OccupancyNet.load(half)(images, cams), expected, rtol=2e-2, atol=2e-2)
    info = read_occupancy_info(half)
    assert info["format"] == CHECKPOINT_FORMAT == "dgp.occupancy" and info["format_version"] == "2"
    assert info["model_version"] == version16 and "perception_model_version" not in info
    assert OccupancyNetConfig.from_dict(info["config"]) == net.config


def test_a_tampered_foreign_or_old_format_file_is_refused(tmp_path, runtime: PerceptionRuntime) -> None:
    from safetensors.torch import load_file, save_file

    path = tmp_path / "occ.safetensors"
    _net().save(path)
    info = read_occupancy_info(path)
    tensors = load_file(str(path))
    name = "head.out.bias"
    assert name in tensors
    meta = {k: (json.dumps(v) if k == "config" else v) for k, v in info.items()}
    bad = tmp_path / "tampered.safetensors"
    save_file({**tensors, name: tensors[name] + 1.0}, str(bad), metadata=meta)
    with pytest.raises(ValueError, match="content hash"):
        OccupancyNet.load(bad)
    # a version-1 file (the head on perception's features) is not read as a network
    old = tmp_path / "old.safetensors"
    save_file(tensors, str(old), metadata={**meta, "format_version": "1"})
    with pytest.raises(ValueError, match="unsupported occupancy checkpoint version '1'"):
        OccupancyNet.load(old)
    perception = tmp_path / "perception.safetensors"
    runtime.model.save(perception)
    with pytest.raises(ValueError, match="not a occupancy checkpoint"):
        OccupancyNet.load(perception)


def _observation(
    ego: EgoState,
    target: float = 8.5,
    image_seed: int = 7,
    camera: CameraInfo = CAMERA,
    vehicle: str = "veh-1",
) -> codec.ObservationMessage:
    header = codec.make_header(vehicle, episode_id="ep", sequence=12, sim_time_s=3.5)
    c, s = np.cos(ego.yaw_rad), np.sin(ego.yaw_rad)
    route = Route(
        np.column_stack(
            [
                ego.x_m + c * WAYPOINTS[:, 0] - s * WAYPOINTS[:, 1],
                ego.y_m + s * WAYPOINTS[:, 0] + c * WAYPOINTS[:, 1],
            ]
        )
    )
    history = [EgoState(ego.x_m - 1.0, ego.y_m, ego.speed_mps, ego.yaw_rad)]
    payload = codec.encode_observation(
        header, _image(image_seed), camera, route, ego, history, target_speed_mps=target
    )
    return codec.decode_observation(payload.SerializeToString())


def test_a_batch_of_vehicles_gets_what_each_would_get_alone(fresh: PerceptionRuntime) -> None:
    import dataclasses

    fresh.attach_occupancy(_net())
    pitched = dataclasses.replace(CAMERA, mount_pitch_rad=0.05)
    msgs = [
        _observation(EgoState(57.0, -21.5, 4.0, 0.9), 8.5, 7, CAMERA, "veh-1"),
        _observation(EgoState(-3.0, 10.0, 0.0, -2.0), 5.0, 8, pitched, "veh-2"),
        _observation(EgoState(100.0, 4.0, 9.0, 3.0), 12.0, 9, CAMERA, "veh-3"),
    ]
    perceiver = Perceiver(fresh, "perception-test")
    batch = perceiver.compute_batch(msgs)
    assert len(batch) == 3
    for msg, got in zip(msgs, batch, strict=True):
        alone = perceiver.compute(msg)
        np.testing.assert_allclose(got.embedding, alone.embedding, rtol=1e-4, atol=1e-5)
        np.testing.assert_allclose(got.occupancy.probs, alone.occupancy.probs, atol=1e-5)
        assert got.occupancy.pose == (msg.ego.x_m, msg.ego.y_m, msg.ego.yaw_rad)
    # the inputs differ, and so do the outputs: nothing of one vehicle leaks into another's
    assert np.abs(batch[0].embedding - batch[1].embedding).max() > 1e-3
    # one observation with an image of the wrong size: the batch raises (the loop then computes
    # each alone and reports that one)
    wrong = codec.decode_observation(
        codec.encode_observation(
            codec.make_header("veh-4", sequence=1),
            np.zeros((32, 64, 3), np.uint8),
            CameraInfo.from_fov(width_px=64, height_px=32, hfov_deg=90.0),
            Route(np.column_stack([np.arange(20) * 2.0, np.zeros(20)])),
            EgoState(0.0, 0.0, 1.0, 0.0),
            [],
        ).SerializeToString()
    )
    with pytest.raises(codec.DecodeError, match="expects"):
        perceiver.compute_batch([msgs[0], wrong])
    # the service batches only with max_batch > 1
    from services.perception.service import build_spec

    assert build_spec(perceiver).compute_batch is not None
    assert build_spec(Perceiver(fresh, "perception-test", max_batch=1)).compute_batch is None


def test_perceiver_puts_the_occupancy_in_the_ego_frame_into_the_scene_embedding(
    fresh: PerceptionRuntime,
) -> None:
    ego = EgoState(x_m=57.0, y_m=-21.5, speed_mps=4.0, yaw_rad=0.9)
    msg = _observation(ego)
    perceiver = Perceiver(fresh, "perception-test")
    plain = perceiver.compute(msg)
    assert plain.occupancy is None
    out = perceiver.encode(msg, plain)[EMBEDDING]
    assert not out.HasField("occupancy") and out.target_speed_mps == 8.5

    net = _net()
    fresh.attach_occupancy(net)
    perceiver.warmup()  # the warm-up runs the occupancy path too
    result = perceiver.compute(msg)
    np.testing.assert_allclose(result.embedding, plain.embedding, rtol=1e-6, atol=1e-6)
    grid = result.occupancy
    assert grid.pose == (ego.x_m, ego.y_m, ego.yaw_rad) and grid.spec == net.config.spec
    # the same frame with the route already in the vehicle frame gives the same probabilities,
    # and they are the network's on the observation's image and camera
    _, probs = fresh.embed_one_with_occupancy(np.array(msg.image_rgb), msg.camera, WAYPOINTS, 4.0, 8.5)
    np.testing.assert_allclose(grid.probs, probs, atol=1e-5)
    with torch.inference_mode():
        expected = torch.sigmoid(net(_batch(7), CameraBatch.from_infos([CAMERA])))[0].numpy()
    np.testing.assert_allclose(grid.probs, expected, atol=1e-5)

    encoded = perceiver.encode(msg, result)
    assert set(encoded) == {EMBEDDING}
    back = codec.decode_embedding(encoded[EMBEDDING].SerializeToString())
    assert back.occupancy is not None and back.occupancy.pose == (ego.x_m, ego.y_m, ego.yaw_rad)
    assert back.occupancy.spec == net.config.spec
    assert np.abs(back.occupancy.probs - grid.probs).max() <= 0.5 / 255 + 1e-6
    assert back.occupancy_msg.model_version == net.model_version
    assert back.target_speed_mps == 8.5 and back.model_version == "perception-test"
    assert back.header.sequence == 12 and back.ego == msg.ego
    np.testing.assert_allclose(back.values, result.embedding)


def test_load_occupancy_none_default_and_explicit(
    tmp_path, monkeypatch, caplog, fresh: PerceptionRuntime
) -> None:
    from services.perception import service as perception_service

    default = tmp_path / "models" / "occupancy.safetensors"
    monkeypatch.setattr(perception_service, "DEFAULT_OCCUPANCY", default)
    # no default network here: nothing attached, no error, a warning
    with caplog.at_level(logging.WARNING, logger="dgp.perception"):
        load_occupancy(fresh, "")
    assert fresh.occupancy_net is None
    assert "no network" in caplog.text
    with pytest.raises(ValueError, match="does not exist"):
        load_occupancy(fresh, str(tmp_path / "missing.safetensors"))
    assert fresh.occupancy_net is None
    garbage = tmp_path / "garbage.safetensors"
    garbage.write_bytes(b"not a checkpoint")
    with pytest.raises(ValueError, match="not a readable safetensors file"):
        load_occupancy(fresh, str(garbage))
    assert fresh.occupancy_net is None

    default.parent.mkdir(parents=True)
    net = _net()
    version = net.save(default)
    load_occupancy(fresh, "none")  # disabled even though a default network exists
    assert fresh.occupancy_net is None
    load_occupancy(fresh, " None ")
    assert fresh.occupancy_net is None
    load_occupancy(fresh, "")  # the default network
    assert isinstance(fresh.occupancy_net, OccupancyNet) and fresh.occupancy_net.model_version == version
    assert not fresh.occupancy_net.training
    fresh.occupancy_net = None
    load_occupancy(fresh, str(default))
    assert fresh.occupancy_net.model_version == version

    # a network for another image size is refused when named
    fresh.occupancy_net = None
    other = tmp_path / "other.safetensors"
    _net(height=144, width=256).save(other)
    with pytest.raises(ValueError, match="256x144"):
        load_occupancy(fresh, str(other))
    assert fresh.occupancy_net is None


def test_perceive_gives_the_same_outputs_with_the_side_networks_in_their_own_thread(
    fresh: PerceptionRuntime,
) -> None:
    """The side networks (occupancy, detectors) run in the side thread and change nothing: the
    embeddings, probabilities and detections equal the one-after-the-other run's; an error in
    the embedding still reaches the caller, after the side branch has finished."""
    import threading

    from services.perception.pedestrians import PedestrianNet, PedestrianNetConfig

    torch.manual_seed(3)
    detector = PedestrianNet(
        PedestrianNetConfig(image_height_px=64, image_width_px=128, score_threshold=0.05)
    )
    with torch.no_grad():
        detector.head.bias[0] = 1.0  # some detections to compare
    fresh.attach_occupancy(_net())
    fresh.attach_pedestrians(detector)
    seen: list[str] = []
    side = fresh._side

    def recording_side(*args):
        seen.append(threading.current_thread().name)
        return side(*args)

    fresh._side = recording_side
    try:
        images = _batch(3, 4)
        cams = CameraBatch.from_infos([CAMERA, CAMERA])
        wp = torch.from_numpy(np.stack([WAYPOINTS, WAYPOINTS]))
        speeds, targets = torch.tensor([5.0, 2.0]), torch.tensor([9.0, 8.0])
        fresh.side_thread = False
        alone = fresh.perceive(images, cams, wp, speeds, targets)
        fresh.side_thread = True
        beside = fresh.perceive(images, cams, wp, speeds, targets)
        assert seen[0] == threading.current_thread().name and seen[1].startswith("perception-side")
        np.testing.assert_allclose(beside.embeddings, alone.embeddings, rtol=1e-6, atol=1e-6)
        np.testing.assert_allclose(
            beside.embeddings, fresh.embed(images, cams, wp, speeds, targets).numpy(), atol=1e-6
        )
        np.testing.assert_allclose(beside.occupancy, alone.occupancy, atol=1e-6)
        assert beside.occupancy.shape == (2, 5, 16, 16) and beside.vehicles is None
        assert sum(len(d) for d in alone.pedestrians) > 0
        for got, want in zip(beside.pedestrians, alone.pedestrians, strict=True):
            np.testing.assert_allclose(got, want, atol=1e-6)
        with pytest.raises(ValueError, match="waypoints_vehicle"):
            fresh.perceive(images, cams, wp[:1], speeds, targets)
        assert len(seen) == 3  # the side branch ran and finished before the error came back
    finally:
        del fresh._side
        fresh.close()
        fresh.pedestrian_net = None
        fresh._restack()
