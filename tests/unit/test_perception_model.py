"""Perception model: shapes, units and dtypes of every stage, the VAE objective (a short training
run lowers it), local ImageNet weights, and safetensors checkpoints."""

from __future__ import annotations

import json
import math

import numpy as np
import pytest
import torch

from clients.sim.scene import CameraInfo
from services.perception.model import (
    VAE_BATCH_KEYS,
    PerceptionConfig,
    PerceptionNet,
    read_checkpoint_info,
)
from services.perception.oft import CameraBatch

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
)
TINY_CAMERA = CameraInfo.from_fov(width_px=128, height_px=64, hfov_deg=90.0)


@pytest.fixture(autouse=True)
def _one_torch_thread():
    """On a shared 2-core machine a second OpenMP thread often waits for a busy core (10x slower)."""
    previous = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(previous)


@pytest.fixture(scope="module")
def net() -> PerceptionNet:
    torch.manual_seed(0)
    return PerceptionNet().eval()


def _route(batch: int) -> torch.Tensor:
    return torch.stack([torch.arange(20.0) * 2.0, torch.zeros(20)], dim=-1).expand(batch, 20, 2).clone()


def _images(batch: int, h: int = 144, w: int = 256, seed: int = 0) -> torch.Tensor:
    return torch.randint(
        0, 256, (batch, 3, h, w), dtype=torch.uint8, generator=torch.Generator().manual_seed(seed)
    )


def test_default_config_matches_the_design() -> None:
    cfg = PerceptionConfig()
    assert (cfg.grid.nx, cfg.grid.ny) == (80, 80)
    assert cfg.z_edges_m[0] == 0.0 and cfg.z_edges_m[-1] == 3.0 and len(cfg.z_edges_m) == cfg.voxel_layers + 1
    assert cfg.bev_channels == cfg.attention_channels + cfg.resnet_channels + 1
    assert cfg.embedding_dim == 256
    assert PerceptionConfig.from_dict(json.loads(json.dumps(cfg.to_dict()))) == cfg
    with pytest.raises(ValueError, match="unknown"):
        PerceptionConfig.from_dict({"nope": 1})
    with pytest.raises(ValueError, match="attention"):
        PerceptionConfig(attention="dot")


def test_stage_shapes_and_dtypes(net: PerceptionNet) -> None:
    cfg = net.config
    image, route = _images(2), _route(2)
    with torch.inference_mode():
        f = net.front_view_features(image)
        layers = net.front(image)
        bev = net.bev_features(layers, CameraInfo())
        grid = net.route_grid(route)
        params = net.encode(image, CameraInfo(), route, 5.0, 9.0)
        m = net(image, CameraInfo(), route, 5.0, 9.0)
        dec = net.decode(m, net.dynamics_context(route, 5.0, 9.0))
    assert f.shape == (2, cfg.attention_channels + cfg.resnet_channels, 18, 32)
    assert layers.shape == (2, cfg.voxel_layers, cfg.feature_channels, 18, 32)
    assert bev.shape == (2, cfg.feature_channels, 80, 80) and bev.dtype == torch.float32
    assert grid.shape == (2, 1, 80, 80) and grid.sum() > 0
    assert net.encoder.blocks[0][0].in_channels == cfg.bev_channels  # C_attn + C_resnet + 1
    assert params.mean.shape == params.log_var.shape == (2, 256)
    assert m.shape == (2, 256) and m.dtype == torch.float32 and torch.isfinite(m).all()
    torch.testing.assert_close(m, params.mean)
    assert dec.image.shape == (2, 3, 36, 64) and dec.image.min() >= 0.0 and dec.image.max() <= 1.0
    assert dec.speed_mps.shape == dec.steer.shape == (2,) and dec.ego_mps.shape == (2, 2)
    assert net.encoder.state[0].in_features == cfg.state_dim == 2 * cfg.route_vector_points + 2


def test_uint8_and_unit_float_images_agree_and_head_mean_is_the_mean(net: PerceptionNet) -> None:
    image, route = _images(1, seed=3), _route(1)
    with torch.inference_mode():
        a = net(image, CameraInfo(), route, 5.0, 9.0)
        b = net(image.float() / 255.0, CameraInfo(), route, 5.0, 9.0)
        state = net.state_vector(route, net.ego_vector(5.0, 9.0, 1))
        c = net.head_mean(net.bev_features(net.front(image), CameraInfo()), net.route_grid(route), state)
    torch.testing.assert_close(a, b, atol=1e-5, rtol=1e-4)
    torch.testing.assert_close(a, c)


def test_the_embedding_depends_on_route_and_camera(net: PerceptionNet) -> None:
    image = _images(1, seed=4)
    left = torch.tensor([[[2.0 * k, 0.3 * k * k] for k in range(10)]])
    with torch.inference_mode():
        m0 = net(image, CameraInfo(), _route(1), 5.0, 9.0)
        m_route = net(image, CameraInfo(), left, 5.0, 9.0)
        m_cam = net(image, CameraInfo(mount_pitch_rad=0.2), _route(1), 5.0, 9.0)
        m_speed = net(image, CameraInfo(), _route(1), 2.0, 9.0)
    assert (m0 - m_route).abs().max() > 1e-4
    assert (m0 - m_cam).abs().max() > 1e-4
    assert (m0 - m_speed).abs().max() > 1e-4


def test_split_first_convolution_equals_the_concatenated_bev() -> None:
    """The encoder never builds [h, route]; its split first convolution must give the same value."""
    torch.manual_seed(2)
    enc = PerceptionNet(TINY).eval().encoder
    h = torch.rand(2, TINY.feature_channels, 16, 16)
    route = (torch.rand(2, 1, 16, 16) > 0.8).float()
    state = torch.rand(2, TINY.state_dim)
    with torch.no_grad():
        flat = enc.blocks(torch.cat([h, route], dim=1)).flatten(1)
        expected = enc.hidden(torch.cat([flat, enc.state(state)], dim=1))
        torch.testing.assert_close(enc.features(h, route, state), expected, atol=1e-5, rtol=1e-5)


def test_bad_inputs_raise_value_errors(net: PerceptionNet) -> None:
    with pytest.raises(ValueError, match="expects 144x256"):
        net(_images(1, 72, 128), CameraInfo(), _route(1), 5.0, 9.0)
    with pytest.raises(ValueError, match="waypoints_vehicle"):
        net(_images(2), CameraInfo(), _route(1), 5.0, 9.0)
    with pytest.raises(ValueError, match="camera batch"):
        net(_images(2), CameraBatch.from_infos([CameraInfo()] * 3), _route(2), 5.0, 9.0)
    with pytest.raises(ValueError, match="missing"):
        net.vae_loss({"image": _images(1)})


def _tiny_batch(batch: int) -> dict[str, object]:
    g = torch.Generator().manual_seed(7)
    u = torch.linspace(0, 1, TINY.image_width_px)
    base = (0.5 + 0.5 * torch.sin(6.0 * u))[None, None, None, :].expand(batch, 3, TINY.image_height_px, -1)
    image = (base + 0.1 * torch.rand(batch, 3, TINY.image_height_px, TINY.image_width_px, generator=g)).clamp(
        0, 1
    )
    return {
        "image": image,
        "camera": TINY_CAMERA,
        "waypoints_vehicle": torch.stack([torch.arange(10.0) * 1.5, torch.zeros(10)], dim=-1).expand(
            batch, 10, 2
        ),
        "next_image": image.roll(2, dims=-1),
        "speed_mps": torch.tensor([4.1, 5.9][:batch]),
        "target_speed_mps": torch.tensor([9.0, 6.0][:batch]),
        "next_speed_mps": torch.tensor([4.0, 6.0][:batch]),
        "next_steer": torch.tensor([0.1, -0.05][:batch]),
        "last_control": torch.tensor([[0.3, 0.0, 0.05], [0.0, 0.2, -0.1]][:batch]),
        "ego_history": torch.zeros(batch, 3, 4),
    }


def test_vae_loss_terms_and_a_short_training_run_lowers_the_loss() -> None:
    torch.manual_seed(0)
    model = PerceptionNet(TINY).train()
    batch = _tiny_batch(2)
    assert set(batch) == set(VAE_BATCH_KEYS)
    terms = model.vae_loss(batch, generator=torch.Generator().manual_seed(0))
    assert set(terms) == {"loss", "recon", "speed", "steer", "state", "kl"}
    assert all(t.ndim == 0 and torch.isfinite(t) for t in terms.values())
    expected = terms["recon"] + terms["speed"] + terms["steer"] + terms["state"] + TINY.kl_beta * terms["kl"]
    torch.testing.assert_close(terms["loss"], expected)
    terms["loss"].backward()
    assert model.backbone.resnet.conv1.weight.grad.abs().sum() > 0  # through OFT into the ResNet
    assert model.height_collapse.weight.grad.abs().sum() > 0

    opt = torch.optim.Adam(model.parameters(), lr=1e-3)
    first = None
    for step in range(25):
        opt.zero_grad()
        loss = model.vae_loss(batch, generator=torch.Generator().manual_seed(step))["loss"]
        loss.backward()
        opt.step()
        first = float(loss.detach()) if first is None else first
    with torch.no_grad():
        final = float(model.vae_loss(batch, generator=torch.Generator().manual_seed(99))["loss"])
    assert final < 0.5 * first, (first, final)


def test_kl_is_zero_at_the_prior_and_beta_scales_it() -> None:
    torch.manual_seed(0)
    model = PerceptionNet(TINY).eval()
    batch = _tiny_batch(2)
    with torch.no_grad():
        for head in (model.encoder.mean, model.encoder.log_var):
            head.weight.zero_()
            head.bias.zero_()
        assert float(model.vae_loss(batch, beta=10.0)["kl"]) == pytest.approx(0.0, abs=1e-7)
        model.encoder.log_var.bias.fill_(1.0)  # KL per dimension = (e - 2) / 2
        terms = {
            b: model.vae_loss(batch, beta=b, generator=torch.Generator().manual_seed(0)) for b in (0.0, 2.0)
        }
    kl = float(terms[2.0]["kl"])
    assert kl == pytest.approx(TINY.embedding_dim * (np.e - 2.0) / 2.0, rel=1e-5)
    assert float(terms[2.0]["loss"] - terms[0.0]["loss"]) == pytest.approx(2.0 * kl, rel=1e-5)


def test_checkpoint_roundtrip_and_tamper_detection(tmp_path) -> None:
    torch.manual_seed(1)
    model = PerceptionNet(TINY).eval()
    path = tmp_path / "perception.safetensors"
    version = model.save(path)
    info = read_checkpoint_info(path)
    assert info["model_version"] == version and PerceptionConfig.from_dict(info["config"]) == TINY
    loaded = PerceptionNet.load(path)
    assert loaded.model_version == version and loaded.config == TINY
    batch = _tiny_batch(1)
    with torch.inference_mode():
        a = model(batch["image"], TINY_CAMERA, batch["waypoints_vehicle"], 5.0, 9.0)
        b = loaded(batch["image"], TINY_CAMERA, batch["waypoints_vehicle"], 5.0, 9.0)
    torch.testing.assert_close(a, b, rtol=0, atol=0)

    from safetensors.torch import load_file, save_file

    tensors = load_file(str(path))
    tensors["encoder.mean.bias"] = tensors["encoder.mean.bias"] + 1.0
    bad = tmp_path / "tampered.safetensors"
    save_file(
        tensors, str(bad), metadata={k: (json.dumps(v) if k == "config" else v) for k, v in info.items()}
    )
    with pytest.raises(ValueError, match="content hash"):
        PerceptionNet.load(bad)
    other = tmp_path / "other.safetensors"
    save_file({"x": torch.zeros(1)}, str(other), metadata={"format": "something-else"})
    with pytest.raises(ValueError, match="not a perception checkpoint"):
        PerceptionNet.load(other)


@pytest.mark.parametrize("suffix", [".pth", ".safetensors"])
def test_imagenet_weights_load_from_a_local_file(tmp_path, suffix: str) -> None:
    from torchvision.models import resnet18

    torch.manual_seed(5)
    reference = resnet18(weights=None).state_dict()  # torchvision layout, fc included
    path = tmp_path / f"resnet18{suffix}"
    if suffix == ".pth":
        torch.save(reference, path)
    else:
        from safetensors.torch import save_file

        save_file({k: v.contiguous() for k, v in reference.items()}, str(path))
    model = PerceptionNet(PerceptionConfig(**{**TINY.to_dict(), "pretrained_path": str(path)}))
    ours = model.backbone.resnet.state_dict()
    for name in ("conv1.weight", "layer4.1.bn2.running_var", "layer2.0.downsample.0.weight"):
        torch.testing.assert_close(ours[name], reference[name], rtol=0, atol=0)
    with pytest.raises(FileNotFoundError):
        PerceptionNet(
            PerceptionConfig(**{**TINY.to_dict(), "pretrained_path": str(tmp_path / "missing.pth")})
        )


def test_the_next_speed_is_a_residual_on_the_current_speed(net: PerceptionNet) -> None:
    """With the dynamics head's last layer zeroed the predicted next speed is the current one."""
    z = torch.randn(3, net.config.embedding_dim)
    speeds = torch.tensor([0.0, 4.5, 11.0])
    last = net.decoder.dynamics[-1]
    saved = (last.weight.clone(), last.bias.clone())
    try:
        with torch.no_grad():
            last.weight.zero_()
            last.bias.zero_()
            out = net.decode(z, net.dynamics_context(_route(3), speeds, 9.0))
    finally:
        with torch.no_grad():
            last.weight.copy_(saved[0])
            last.bias.copy_(saved[1])
    torch.testing.assert_close(out.speed_mps, speeds)
    assert out.steer.abs().max() == 0
    with pytest.raises(ValueError, match="finite"):
        net.dynamics_context(_route(3), float("nan"), 9.0)
    with pytest.raises(ValueError, match="context must be"):
        net.decode(z, torch.zeros(3, 2))


def test_dynamics_context_layout_and_standardisation(net: PerceptionNet) -> None:
    """q = [v / s_v, v_ref / s_v, u_steer, u_throttle - u_brake, route geometry]; decode
    standardises it with the stored statistics, so shifting both leaves the output unchanged."""
    from services.perception.waypoints import route_geometry, route_vector

    cfg = net.config
    route = _route(2)
    u = torch.tensor([[0.4, 0.0, 0.2], [0.0, 0.7, -0.3]])
    q = net.dynamics_context(route, torch.tensor([5.0, 2.0]), 9.0, u)
    assert q.shape == (2, cfg.context_dim) and cfg.context_dim == 4 + 2 * 5 + 1 + 10 + 12 + 2 * 10
    torch.testing.assert_close(q[:, :4], torch.tensor([[0.5, 0.9, 0.2, 0.4], [0.2, 0.9, -0.3, -0.7]]))
    torch.testing.assert_close(q[:, 14:37], route_geometry(route, 10, 12))
    torch.testing.assert_close(q[:, 37:], route_vector(route, 10))
    assert not q[:, 2 + 2 : 14].any()  # no history given: zero changes
    assert not net.dynamics_context(route, 5.0, 9.0)[:, 2:4].any()  # unknown command: zeros
    # history: states t-3..t; yaw crosses +-pi (the change is wrapped), speed rises 1 m/s per step
    yaw = torch.tensor([3.10, -3.13, -3.08, -3.00])
    hist = torch.stack([torch.zeros(4), torch.zeros(4), torch.arange(4.0), yaw], dim=-1)[None].expand(2, 4, 4)
    qh = net.dynamics_context(route, 5.0, 9.0, None, hist)
    dyaw = [0.08, 0.05, 2 * math.pi - 6.23]  # most recent first
    torch.testing.assert_close(qh[0, 4:9], torch.tensor([*dyaw, 0.0, 0.0]), atol=1e-5, rtol=0)
    torch.testing.assert_close(qh[0, 9:14], torch.tensor([1.0, 1.0, 1.0, 0.0, 0.0]))
    z = torch.randn(2, cfg.embedding_dim)
    with torch.inference_mode():
        a = net.decode(z, q)
        shift = torch.linspace(-1.0, 1.0, cfg.context_dim)
        shift[0] = 0.0  # column 0 is also the speed the residual adds to
        saved = net.context_mean.clone(), net.context_std.clone()
        net.set_context_normalisation(saved[0] + shift, saved[1])
        b = net.decode(z, q + shift)
        net.set_context_normalisation(*saved)
    torch.testing.assert_close(a.steer, b.steer)
    torch.testing.assert_close(a.speed_mps, b.speed_mps)
    with pytest.raises(ValueError, match="last_control"):
        net.dynamics_context(route, 5.0, 9.0, torch.zeros(3, 3))
