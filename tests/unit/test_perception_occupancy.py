"""Occupancy in perception: the head on the runtime's BEV features (same pass as the embedding),
its checkpoint keyed to the perception version, the Perceiver's SceneEmbedding occupancy in the
ego's frame, and ``load_occupancy``'s choices (untrained tiny models, eager fp32)."""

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
from services.perception.occupancy import OccupancyHead, OccupancyHeadConfig, read_occupancy_info
from services.perception.oft import CameraBatch
from services.perception.service import DEFAULT_OCCUPANCY, Perceiver, load_occupancy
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


def _head(seed: int = 1, **overrides) -> OccupancyHead:
    torch.manual_seed(seed)
    cfg = OccupancyHeadConfig(
        in_channels=TINY.feature_channels,
        hidden=8,
        x_min_m=TINY.bev_x_min_m,
        x_max_m=TINY.bev_x_max_m,
        y_min_m=TINY.bev_y_min_m,
        y_max_m=TINY.bev_y_max_m,
        resolution_m=TINY.bev_resolution_m,
        **overrides,
    )
    head = OccupancyHead(cfg)
    # non-trivial batch-norm statistics, so that a save/load that lost them would show
    with torch.no_grad():
        for m in head.modules():
            if isinstance(m, torch.nn.BatchNorm2d):
                m.running_mean.uniform_(-0.5, 0.5)
                m.running_var.uniform_(0.5, 2.0)
    return head.eval()


def _image(seed: int = 0) -> np.ndarray:
    return np.random.default_rng(seed).integers(0, 256, (64, 128, 3), dtype=np.uint8)


@pytest.fixture
def fresh(runtime: PerceptionRuntime):
    """The shared runtime with no head attached before and after the test."""
    runtime.occupancy_head = None
    yield runtime
    runtime.occupancy_head = None


def test_attach_refuses_a_head_of_another_perception_model(fresh: PerceptionRuntime) -> None:
    head = _head()
    head.perception_model_version = "perception-0123456789ab"
    with pytest.raises(ValueError, match="perception-0123456789ab"):
        fresh.attach_occupancy(head)
    assert fresh.occupancy_head is None
    head.perception_model_version = fresh.model_version
    head.train()
    fresh.attach_occupancy(head)
    assert fresh.occupancy_head is head and not head.training
    assert not any(p.requires_grad for p in head.parameters())


def test_embed_one_with_occupancy_is_embed_one_plus_the_heads_probabilities(fresh: PerceptionRuntime) -> None:
    image = _image(3)
    m_plain, none = fresh.embed_one_with_occupancy(image, CAMERA, WAYPOINTS, 5.0, 9.0)
    assert none is None
    head = _head()
    fresh.attach_occupancy(head)
    m, probs = fresh.embed_one_with_occupancy(image, CAMERA, WAYPOINTS, 5.0, 9.0)
    expected_m = fresh.embed_one(image, CAMERA, WAYPOINTS, 5.0, 9.0)
    np.testing.assert_allclose(m, expected_m, rtol=1e-6, atol=1e-6)
    np.testing.assert_allclose(m_plain, expected_m, rtol=1e-6, atol=1e-6)
    assert m.shape == (TINY.embedding_dim,) and m.dtype == np.float32
    assert probs.shape == head.config.spec.shape == (5, 16, 16) and probs.dtype == np.float32
    assert probs.min() >= 0.0 and probs.max() <= 1.0 and probs.std() > 0.0
    # they are the head's sigmoid on the model's own BEV features of this frame
    model = fresh.model
    batch = torch.from_numpy(image).permute(2, 0, 1)[None]
    with torch.inference_mode():
        bev = model.bev_features(model.front(batch), CameraBatch.from_infos([CAMERA]))
        expected = torch.sigmoid(head(bev))[0].numpy()
    np.testing.assert_allclose(probs, expected, atol=1e-5)
    # another image, other probabilities
    _, other = fresh.embed_one_with_occupancy(_image(4), CAMERA, WAYPOINTS, 5.0, 9.0)
    assert np.abs(other - probs).max() > 1e-4


def test_head_checkpoint_round_trip_keeps_outputs_and_version(tmp_path, runtime: PerceptionRuntime) -> None:
    head = _head(times_s=(0.0, 1.0, 2.0))
    features = torch.randn(2, TINY.feature_channels, 16, 16, generator=torch.Generator().manual_seed(5))
    with torch.no_grad():
        expected = head(features)
    exact = tmp_path / "occ32.safetensors"
    version = head.save(exact, runtime.model_version, half=False)
    assert version.startswith("occupancy-") and head.model_version == version
    loaded = OccupancyHead.load(exact)
    assert loaded.model_version == version and loaded.perception_model_version == runtime.model_version
    assert loaded.config == head.config and loaded.config.times_s == (0.0, 1.0, 2.0) and not loaded.training
    with torch.no_grad():
        torch.testing.assert_close(loaded(features), expected, rtol=0, atol=0)
    # the default float16 file: its own version, outputs within half precision
    half = tmp_path / "occ16.safetensors"
    version16 = head.save(half, runtime.model_version)
    assert version16 != version and OccupancyHead.load(half).model_version == version16
    with torch.no_grad():
        torch.testing.assert_close(OccupancyHead.load(half)(features), expected, rtol=2e-2, atol=2e-2)
    info = read_occupancy_info(half)
    assert info["perception_model_version"] == runtime.model_version and info["format"] == "dgp.occupancy"


def test_a_tampered_or_foreign_head_file_is_refused(tmp_path, runtime: PerceptionRuntime) -> None:
    from safetensors.torch import load_file, save_file

    path = tmp_path / "occ.safetensors"
    _head().save(path, runtime.model_version)
    info = read_occupancy_info(path)
    tensors = load_file(str(path))
    name = "out.bias"
    tensors[name] = tensors[name] + 1.0
    bad = tmp_path / "tampered.safetensors"
    save_file(
        tensors, str(bad), metadata={k: (json.dumps(v) if k == "config" else v) for k, v in info.items()}
    )
    with pytest.raises(ValueError, match="content hash"):
        OccupancyHead.load(bad)
    perception = tmp_path / "perception.safetensors"
    runtime.model.save(perception)
    with pytest.raises(ValueError, match="not a occupancy checkpoint"):
        OccupancyHead.load(perception)


def _observation(ego: EgoState, target: float = 8.5) -> codec.ObservationMessage:
    header = codec.make_header("veh-1", episode_id="ep", sequence=12, sim_time_s=3.5)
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
        header, _image(7), CAMERA, route, ego, history, target_speed_mps=target
    )
    return codec.decode_observation(payload.SerializeToString())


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

    head = _head()
    fresh.attach_occupancy(head)
    result = perceiver.compute(msg)
    np.testing.assert_allclose(result.embedding, plain.embedding, rtol=1e-6, atol=1e-6)
    grid = result.occupancy
    assert grid.pose == (ego.x_m, ego.y_m, ego.yaw_rad) and grid.spec == head.config.spec
    # the same frame with the route already in the vehicle frame gives the same probabilities
    _, probs = fresh.embed_one_with_occupancy(np.array(msg.image_rgb), msg.camera, WAYPOINTS, 4.0, 8.5)
    np.testing.assert_allclose(grid.probs, probs, atol=1e-5)

    encoded = perceiver.encode(msg, result)
    assert set(encoded) == {EMBEDDING}
    back = codec.decode_embedding(encoded[EMBEDDING].SerializeToString())
    assert back.occupancy is not None and back.occupancy.pose == (ego.x_m, ego.y_m, ego.yaw_rad)
    assert back.occupancy.spec == head.config.spec
    assert np.abs(back.occupancy.probs - grid.probs).max() <= 0.5 / 255 + 1e-6
    assert back.occupancy_msg.model_version == head.model_version
    assert back.target_speed_mps == 8.5 and back.model_version == "perception-test"
    assert back.header.sequence == 12 and back.ego == msg.ego
    np.testing.assert_allclose(back.values, result.embedding)


def test_load_occupancy_none_default_and_explicit(
    tmp_path, monkeypatch, caplog, fresh: PerceptionRuntime
) -> None:
    monkeypatch.chdir(tmp_path)
    # no default head here: nothing attached, no error, a warning
    with caplog.at_level(logging.WARNING, logger="dgp.perception"):
        load_occupancy(fresh, "")
    assert fresh.occupancy_head is None
    assert "no head" in caplog.text
    with pytest.raises(ValueError, match="does not exist"):
        load_occupancy(fresh, str(tmp_path / "missing.safetensors"))
    assert fresh.occupancy_head is None

    DEFAULT_OCCUPANCY.parent.mkdir(parents=True)
    head = _head()
    version = head.save(DEFAULT_OCCUPANCY, fresh.model_version)
    load_occupancy(fresh, "none")  # disabled even though a matching default head exists
    assert fresh.occupancy_head is None
    load_occupancy(fresh, " None ")
    assert fresh.occupancy_head is None
    load_occupancy(fresh, "")  # the default head, matching this perception model
    assert fresh.occupancy_head is not None and fresh.occupancy_head.model_version == version
    fresh.occupancy_head = None
    load_occupancy(fresh, str(DEFAULT_OCCUPANCY))
    assert fresh.occupancy_head.model_version == version

    # a head of another perception model: refused when named, skipped (with a warning) by default
    fresh.occupancy_head = None
    other = tmp_path / "other.safetensors"
    head.save(other, "perception-ffffffffffff")
    with pytest.raises(ValueError, match="perception-ffffffffffff"):
        load_occupancy(fresh, str(other))
    head.save(DEFAULT_OCCUPANCY, "perception-ffffffffffff")
    caplog.clear()
    with caplog.at_level(logging.WARNING, logger="dgp.perception"):
        load_occupancy(fresh, "")
    assert fresh.occupancy_head is None and "without occupancy" in caplog.text
