"""Perception's int8 path (:mod:`services.perception.int8`): calibration files, the quantised
ONNX Runtime stages against the float32 model, the cache, the precision choice and the fallback."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from services.perception.inference import PerceptionRuntime, resolve_precision
from services.perception.int8 import (
    DEFAULT_CALIBRATION,
    Calibration,
    cpu_int8_support,
    load_int8,
)
from services.perception.model import PerceptionNet

SHIPPED = "models/perception.safetensors"


def _tiny_calibration(n: int = 3) -> Calibration:
    rng = np.random.default_rng(0)
    return Calibration(
        images=rng.integers(0, 256, (n, 144, 256, 3), dtype=np.uint8),
        waypoints_vehicle=np.stack([np.column_stack([np.arange(20) * 2.0, np.zeros(20)])] * n).astype(
            np.float32
        ),
        speed_mps=np.full(n, 4.0, np.float32),
        target_speed_mps=np.full(n, 8.0, np.float32),
        camera={"width_px": 256.0, "height_px": 144.0, "fx_px": 128.0, "fy_px": 128.0, "cx_px": 127.5},
        source="test",
    )


def test_calibration_round_trip(tmp_path) -> None:
    cal = _tiny_calibration()
    digest = cal.save(tmp_path / "c.npz")
    back = Calibration.load(tmp_path / "c.npz")
    assert len(digest) == 12
    np.testing.assert_array_equal(back.images, cal.images)
    np.testing.assert_allclose(back.waypoints_vehicle, cal.waypoints_vehicle)
    assert back.camera == cal.camera and back.source == "test"


def test_bad_calibration_files_are_refused(tmp_path) -> None:
    (tmp_path / "junk.npz").write_bytes(b"not an archive")
    with pytest.raises(ValueError, match="unreadable"):
        Calibration.load(tmp_path / "junk.npz")
    np.savez(tmp_path / "other.npz", meta=np.frombuffer(b'{"format": "x"}', np.uint8))
    with pytest.raises(ValueError, match="not a"):
        Calibration.load(tmp_path / "other.npz")
    with pytest.raises(ValueError, match="uint8"):
        Calibration(
            images=np.zeros((1, 4, 4, 3), np.float32),
            waypoints_vehicle=np.zeros((1, 2, 2)),
            speed_mps=np.zeros(1),
            target_speed_mps=np.zeros(1),
            camera={},
        )


def test_explicit_int8_needs_calibration_frames(tmp_path) -> None:
    with pytest.raises(ValueError, match="calibration"):
        resolve_precision("int8", tmp_path / "absent.npz")
    assert resolve_precision("int8", DEFAULT_CALIBRATION) == ("int8", "requested")


def test_auto_picks_int8_only_with_calibration_and_without_amx(tmp_path) -> None:
    from services.perception.inference import cpu_amx_support

    with_frames, reason = resolve_precision("auto", DEFAULT_CALIBRATION)
    without, why_not = resolve_precision("auto", tmp_path / "absent.npz")
    if cpu_amx_support()[0]:
        assert with_frames == without == "bf16"
    elif cpu_int8_support()[0]:
        assert with_frames == "int8" and "int8" in reason
        assert without in ("bf16", "fp32") and "calibration" in why_not
    else:
        assert with_frames == without == "fp32"


@pytest.mark.parametrize(
    ("flags", "with_frames", "without_frames"),
    [
        ("avx512f avx512_bf16 amx_bf16 amx_tile avx512_vnni avx2", "bf16", "bf16"),  # Sapphire Rapids
        ("avx512f avx512_bf16 avx512_vnni avx2", "int8", "bf16"),  # Zen 4/5: int8 measured faster
        ("avx512f avx512_vnni avx2", "int8", "fp32"),  # Ice Lake
        ("avx2 fma", "int8", "fp32"),  # AVX2 only
        ("sse4_2", "fp32", "fp32"),
    ],
)
def test_auto_order_by_cpu_flags(tmp_path, flags: str, with_frames: str, without_frames: str) -> None:
    """AMX -> bf16; else int8 with calibration frames; else native bf16; else fp32."""
    cpuinfo = tmp_path / "cpuinfo"
    cpuinfo.write_text(f"processor : 0\nflags\t\t: fpu {flags}\n")
    got, reason = resolve_precision("auto", DEFAULT_CALIBRATION, cpuinfo_path=cpuinfo)
    assert got == with_frames, reason
    got, reason = resolve_precision("auto", tmp_path / "absent.npz", cpuinfo_path=cpuinfo)
    assert got == without_frames, reason
    assert reason.startswith("auto: ")


def test_a_broken_int8_path_falls_back_to_fp32_and_says_why(tmp_path) -> None:
    bad = tmp_path / "bad.npz"
    bad.write_bytes(b"junk")
    runtime = PerceptionRuntime(precision="int8", compile=False, calibration=bad, int8_cache_dir=tmp_path)
    assert runtime.precision == "fp32" and "int8" in (runtime.fallback_reason or "")
    out = runtime.embed_one(
        np.zeros((144, 256, 3), np.uint8),
        runtime.default_camera(),
        np.column_stack([np.arange(20.0), np.zeros(20)]),
        3.0,
        6.0,
    )
    assert out.shape == (256,) and np.isfinite(out).all()


@pytest.fixture(scope="module")
def shipped_int8(tmp_path_factory):
    torch.set_num_threads(1)
    model = PerceptionNet.load(SHIPPED).eval()
    cache = tmp_path_factory.mktemp("int8-cache")
    stages, where = load_int8(model, model.model_version, DEFAULT_CALIBRATION, cache_dir=cache)
    return model, stages, where, cache


@pytest.mark.slow
def test_int8_embeddings_match_fp32_on_frames_not_calibrated_on(shipped_int8) -> None:
    from services.perception.oft import CameraBatch

    model, stages, _, _ = shipped_int8
    cal = Calibration.load(DEFAULT_CALIBRATION)
    idx = np.arange(0, len(cal.images), 8)
    images = torch.from_numpy(cal.images[idx][:, :, ::-1].copy()).permute(0, 3, 1, 2)  # mirrored frames
    n = images.shape[0]
    cams = CameraBatch.from_infos([cal.camera] * n)
    wp = torch.from_numpy(cal.waypoints_vehicle[idx]).float()
    route = model.route_grid(wp)
    state = model.state_vector(wp, model.ego_vector(torch.from_numpy(cal.speed_mps[idx]), 8.0, n))
    with torch.inference_mode():
        m32 = model.head_mean(model.bev_features(model.front(images), cams), route, state)
        m8 = stages.head(model.bev_features(stages.front(images), cams), route, state)
        singles = torch.cat([stages.front(images[i : i + 1]) for i in range(2)])
    cos = torch.nn.functional.cosine_similarity(m8, m32, dim=1)
    assert float(cos.mean()) > 0.995 and float(cos.min()) > 0.98
    # a batch is the same as its frames one at a time (dynamic batch axis)
    torch.testing.assert_close(stages.front(images[:2]), singles, rtol=1e-4, atol=1e-4)


@pytest.mark.slow
def test_int8_models_are_cached_by_checkpoint_and_calibration(shipped_int8) -> None:
    model, _, where, cache = shipped_int8
    stamp = (where / "front.int8.onnx").stat().st_mtime_ns
    _, again = load_int8(model, model.model_version, DEFAULT_CALIBRATION, cache_dir=cache)
    assert again == where and (where / "front.int8.onnx").stat().st_mtime_ns == stamp
    assert model.model_version in where.name


@pytest.mark.slow
def test_the_runtime_serves_the_int8_path_end_to_end(shipped_int8) -> None:
    _, _, where, cache = shipped_int8
    runtime = PerceptionRuntime(
        PerceptionNet.load(SHIPPED), precision="int8", calibration=DEFAULT_CALIBRATION, int8_cache_dir=cache
    )
    info = runtime.describe()
    assert info["precision"] == "int8" and info["int8_models"] == str(where) and not runtime.compiled
    cal = Calibration.load(DEFAULT_CALIBRATION)
    frame, wp = cal.images[5], cal.waypoints_vehicle[5]
    m8 = runtime.embed_one(frame, runtime.default_camera(), wp, float(cal.speed_mps[5]), 8.0)
    reference = PerceptionRuntime(PerceptionNet.load(SHIPPED), precision="fp32", compile=False)
    m32 = reference.embed_one(frame, reference.default_camera(), wp, float(cal.speed_mps[5]), 8.0)
    cos = float(np.dot(m8, m32) / np.linalg.norm(m8) / np.linalg.norm(m32))
    assert cos > 0.99


@pytest.mark.slow
def test_the_service_default_configuration_picks_the_path_auto_says(tmp_path, monkeypatch) -> None:
    """``load_runtime`` with the default settings and an empty cache: the shipped checkpoint on
    the path :func:`resolve_precision` picks here, int8 models built into ``$DGP_CACHE_DIR``; the
    model card's int8 metrics belong to the shipped checkpoint and the shipped frames."""
    import json
    from pathlib import Path

    from services.perception.service import PerceptionSettings, load_runtime

    repo = Path(__file__).resolve().parents[2]
    monkeypatch.chdir(tmp_path)  # the defaults are found from any working directory
    monkeypatch.setenv("DGP_CACHE_DIR", str(tmp_path))
    for name in ("DGP_PERCEPTION_PRECISION", "DGP_PERCEPTION_CHECKPOINT", "DGP_PERCEPTION_INT8_CALIBRATION"):
        monkeypatch.delenv(name, raising=False)
    runtime, version, _ = load_runtime(PerceptionSettings(compile=False))
    expected, _ = resolve_precision("auto", DEFAULT_CALIBRATION)
    assert runtime.precision == expected and runtime.fallback_reason is None
    if expected == "int8":
        assert runtime.int8_models is not None and tmp_path in runtime.int8_models.parents
    metrics = json.loads((repo / "models" / "perception.int8.metrics.json").read_text())
    assert metrics["model_version"] == version
    from services.perception.int8 import file_hash

    assert metrics["calibration_sha256_12"] == file_hash(DEFAULT_CALIBRATION)
    assert metrics["embedding_cosine_mean"] > 0.999  # the card's figure for the shipped files
