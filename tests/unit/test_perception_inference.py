"""Perception runtime: precision detection and choice, eager paths agree with the model, bf16 is
close to fp32, compilation failures fall back to eager fp32, and the benchmark's JSON."""

from __future__ import annotations

import json

import numpy as np
import pytest
import torch

from clients.sim.scene import CameraInfo
from services.perception.inference import PerceptionRuntime, cpu_bf16_support, resolve_precision
from services.perception.model import PerceptionConfig, PerceptionNet

BF16, _ = cpu_bf16_support()


@pytest.fixture(autouse=True)
def _one_torch_thread():
    previous = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(previous)


@pytest.fixture(scope="module")
def model() -> PerceptionNet:
    torch.manual_seed(0)
    return PerceptionNet().eval()


def _frame(seed: int = 0) -> tuple[torch.Tensor, torch.Tensor]:
    image = torch.randint(
        0, 256, (1, 3, 144, 256), dtype=torch.uint8, generator=torch.Generator().manual_seed(seed)
    )
    route = torch.tensor([[[2.0 * k, 0.05 * k * k] for k in range(20)]])
    return image, route


def test_cpu_flags_decide_bf16_support(tmp_path) -> None:
    amx = tmp_path / "amx"
    amx.write_text("processor : 0\nflags\t\t: fpu sse avx512f amx_bf16 amx_tile\n")
    plain = tmp_path / "plain"
    plain.write_text("processor : 0\nflags\t\t: fpu sse avx2\n")
    assert cpu_bf16_support(amx) == (True, "cpu flags: amx_bf16")
    supported, why = cpu_bf16_support(plain)
    assert not supported and "lack" in why
    assert cpu_bf16_support(tmp_path / "missing")[1].startswith("no cpuinfo flags")
    assert resolve_precision("fp32") == ("fp32", "requested")
    assert resolve_precision("auto")[0] == ("bf16" if BF16 else "fp32")  # no calibration frames
    with pytest.raises(ValueError):
        resolve_precision("fp16")


def test_eager_fp32_runtime_equals_the_model(model: PerceptionNet) -> None:
    image, route = _frame(1)
    with torch.inference_mode():
        expected = model(image, CameraInfo(), route, 5.0, 9.0)
    runtime = PerceptionRuntime(model, precision="fp32", compile=False)
    assert (runtime.precision, runtime.compiled, runtime.fallback_reason) == ("fp32", False, None)
    got = runtime.embed(image, CameraInfo(), route, 5.0, 9.0)
    torch.testing.assert_close(got, expected, atol=1e-4, rtol=1e-4)
    one = runtime.embed_one(image[0].permute(1, 2, 0).numpy(), CameraInfo(), route[0].numpy(), 5.0, 9.0)
    assert one.shape == (256,) and one.dtype == np.float32
    np.testing.assert_allclose(one, expected[0].numpy(), atol=1e-4, rtol=1e-4)
    info = runtime.describe()
    assert {"precision", "compiled", "threads", "image", "model_version", "fallback_reason"} <= set(info)
    assert info["image"] == "144x256"


@pytest.mark.skipif(not BF16, reason="CPU without native bfloat16")
def test_bf16_and_fp32_embeddings_are_close(model: PerceptionNet) -> None:
    image, route = _frame(2)
    fp32 = PerceptionRuntime(model, precision="fp32", compile=False).embed(
        image, CameraInfo(), route, 5.0, 9.0
    )
    bf16 = PerceptionRuntime(model, precision="bf16", compile=False).embed(
        image, CameraInfo(), route, 5.0, 9.0
    )
    assert bf16.dtype == torch.float32
    cos = torch.nn.functional.cosine_similarity(fp32, bf16).item()
    rel = ((bf16 - fp32).norm() / fp32.norm()).item()
    assert cos > 0.9999 and rel < 0.02, (cos, rel)


def test_compile_failure_falls_back_to_eager_fp32(model: PerceptionNet, monkeypatch) -> None:
    image, route = _frame(3)
    expected = PerceptionRuntime(model, precision="fp32", compile=False).embed(
        image, CameraInfo(), route, 5.0, 9.0
    )

    def broken_compile(fn, **kwargs):
        def run(*args, **kw):
            raise RuntimeError("inductor exploded")

        return run

    monkeypatch.setattr(torch, "compile", broken_compile)
    runtime = PerceptionRuntime(model, precision="bf16", compile=True)
    assert runtime.compiled and runtime.precision == "bf16"
    got = runtime.embed(image, CameraInfo(), route, 5.0, 9.0)
    assert not runtime.compiled and runtime.precision == "fp32"
    assert "inductor exploded" in runtime.fallback_reason
    torch.testing.assert_close(got, expected, atol=1e-4, rtol=1e-4)

    # an input that eager fp32 rejects too is the input's fault: compilation stays on
    runtime = PerceptionRuntime(model, precision="bf16", compile=True)

    def bad_bev(*args, **kwargs):
        raise ValueError("bad input")

    monkeypatch.setattr(runtime.model, "bev_features", bad_bev)
    with pytest.raises(ValueError, match="bad input"):
        runtime.embed(image, CameraInfo(), route, 5.0, 9.0)
    assert runtime.compiled and runtime.precision == "bf16" and runtime.fallback_reason is None
    monkeypatch.undo()

    def refusing_compile(fn, **kwargs):
        raise RuntimeError("no compiler here")

    monkeypatch.setattr(torch, "compile", refusing_compile)
    runtime = PerceptionRuntime(model, precision="auto", compile=True)
    assert not runtime.compiled and runtime.precision == "fp32" and "no compiler" in runtime.fallback_reason


def test_runtime_from_checkpoint_uses_its_config_precision(tmp_path) -> None:
    cfg = PerceptionConfig(
        image_height_px=64,
        image_width_px=128,
        resnet_channels=16,
        attention_channels=8,
        precision="fp32",
        encoder_channels=(16, 32),
        encoder_hidden=32,
        embedding_dim=16,
    )
    torch.manual_seed(0)
    path = tmp_path / "p.safetensors"
    version = PerceptionNet(cfg).save(path)
    runtime = PerceptionRuntime.from_checkpoint(path, compile=False)
    assert runtime.precision == "fp32" and runtime.model_version == version
    seconds = runtime.warmup(iterations=1)
    assert seconds > 0
    cam = runtime.default_camera()
    assert float(cam.width_px[0]) == 128 and float(cam.fx_px[0]) == pytest.approx(64.0)


def test_bench_writes_the_documented_json(tmp_path) -> None:
    from bench.perception import main

    out = tmp_path / "perception.json"
    assert (
        main(
            [
                "--json",
                str(out),
                "--precision",
                "fp32",
                "--no-compile",
                "--repeats",
                "2",
                "--warmup",
                "0",
                "--threads",
                "1",
            ]
        )
        == 0
    )
    report = json.loads(out.read_text())
    assert {"p50_ms", "p99_ms", "precision", "image", "compiled", "threads"} <= set(report)
    assert report["precision"] == "fp32" and report["compiled"] is False and report["image"] == "144x256"
    assert report["threads"] == 1 and report["p50_ms"] > 0


@pytest.mark.slow
def test_compiled_paths_match_eager(model: PerceptionNet) -> None:
    """torch.compile (Inductor, frozen weights): fp32 matches eager, bf16 stays close (slow: compiles)."""
    image, route = _frame(4)
    eager = PerceptionRuntime(model, precision="fp32", compile=False).embed(
        image, CameraInfo(), route, 5.0, 9.0
    )
    fp32 = PerceptionRuntime(model, precision="fp32", compile=True)
    got = fp32.embed(image, CameraInfo(), route, 5.0, 9.0)
    assert fp32.compiled, fp32.fallback_reason
    torch.testing.assert_close(got, eager, atol=1e-3, rtol=1e-3)
    if BF16:
        bf16 = PerceptionRuntime(model, precision="bf16", compile=True)
        b = bf16.embed(image, CameraInfo(), route, 5.0, 9.0)
        assert bf16.compiled, bf16.fallback_reason
        assert torch.nn.functional.cosine_similarity(b, eager).item() > 0.995


def test_bench_times_an_attached_pedestrian_detector(tmp_path) -> None:
    """``--pedestrians PATH``: the detector's own p50 and the service's per-observation figure
    (embedding + detection) are in every run, with the detector's version."""
    from bench.perception import main
    from services.perception.pedestrians import PedestrianNet

    detector = tmp_path / "pedestrians.safetensors"
    version = PedestrianNet().save(detector)
    out = tmp_path / "perception.json"
    argv = ["--json", str(out), "--precision", "fp32", "--no-compile", "--repeats", "2", "--warmup", "0"]
    assert main([*argv, "--threads", "1", "--occupancy", "none", "--pedestrians", str(detector)]) == 0
    run = json.loads(out.read_text())["runs"][0]
    assert run["pedestrians_version"] == version
    assert run["pedestrians_p50_ms"] > 0 and run["service_p50_ms"] > 0


def test_bench_times_both_detectors_in_the_services_one_pass(tmp_path) -> None:
    """``--pedestrians PATH --vehicles PATH``: both versions, the pedestrian detector alone and
    ``detectors_p50_ms`` (the one pass the service runs) are in the run; ``--vehicles none``
    leaves the vehicle detector out."""
    from bench.perception import main
    from services.perception.pedestrians import PedestrianNet
    from services.perception.vehicles import VehicleNet

    peds, cars = tmp_path / "pedestrians.safetensors", tmp_path / "vehicles.safetensors"
    ped_version, car_version = PedestrianNet().save(peds), VehicleNet().save(cars)
    out = tmp_path / "perception.json"
    argv = ["--json", str(out), "--precision", "fp32", "--no-compile", "--repeats", "2", "--warmup", "0"]
    argv += ["--threads", "1", "--occupancy", "none", "--pedestrians", str(peds)]
    assert main([*argv, "--vehicles", str(cars)]) == 0
    run = json.loads(out.read_text())["runs"][0]
    assert (run["pedestrians_version"], run["vehicles_version"]) == (ped_version, car_version)
    assert run["pedestrians_p50_ms"] > 0 and run["detectors_p50_ms"] > 0 and run["service_p50_ms"] > 0
    assert main([*argv, "--vehicles", "none"]) == 0
    assert json.loads(out.read_text())["runs"][0]["vehicles_version"] is None
