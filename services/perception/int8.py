"""The int8 path of perception: ONNX Runtime with statically quantised front end and BEV encoder.

Where the CPU has no AMX (``inference.resolve_precision``), :class:`Int8Stages` runs the two
dense stages of :class:`~services.perception.model.PerceptionNet` in int8 with ONNX Runtime's
CPU kernels (MLAS: ``VPDPBUSD`` where the CPU has VNNI, ``VPMADDUBSW`` on AVX2):

* ``front``: uint8 image ``(B, 3, H, W)`` -> per-layer features ``(B, N_z, C_f, H/8, W/8)``
  (ResNet-18 + FPN + attention + height-collapse weights, :meth:`PerceptionNet.front`);
* ``head``: raw OFT sum ``(B, C_f, X, Y)``, route grid ``(B, 1, X, Y)``, state ``(B, S)`` ->
  embedding ``(B, 256)`` (:meth:`PerceptionNet.head_mean`).

The OFT between them stays in float32 torch (its gather depends on the camera).

How the int8 models are made (:func:`build_int8_models`): both stages are exported to ONNX
(opset 17, dynamic batch) from the loaded checkpoint, pre-processed (constant folding,
batch-norm fusion) and quantised statically in the QDQ format: weights per output channel to
int8 (symmetric), activations per tensor to uint8 with ranges from min-max calibration on
**training frames** (``models/perception.calibration.npz``, written by ``dgp train
perception-int8`` from the training split of the data set). ``reduce_range`` (7-bit weights)
avoids the saturation of ``VPMADDUBSW``'s 16-bit intermediate sums on CPUs without VNNI. The
models are built at start-up from the checkpoint and the calibration frames and cached
(:func:`load_int8`: a directory keyed by the checkpoint's version, the calibration file's
hash, the ONNX Runtime version and these settings), so any checkpoint gets its own int8
models and nothing binary beyond the calibration frames is shipped.

Accuracy is measured, not assumed: ``dgp train perception-int8`` writes the embedding cosine
to fp32 on held-out frames (``models/perception.int8.metrics.json``, see models/README.md).
"""

from __future__ import annotations

import hashlib
import json
import logging
import os
import shutil
import tempfile
from collections.abc import Iterator, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from services.core.paths import MODELS_DIR

__all__ = [
    "CALIBRATION_FORMAT",
    "DEFAULT_CALIBRATION",
    "Calibration",
    "Int8Stages",
    "build_int8_models",
    "cpu_int8_support",
    "default_cache_dir",
    "load_int8",
]

log = logging.getLogger(__name__)

DEFAULT_CALIBRATION = MODELS_DIR / "perception.calibration.npz"
"""The shipped calibration frames (training frames of the shipped checkpoint's data set)."""
CALIBRATION_FORMAT = "dgp-perception-calibration/1"
OPSET = 17
QUANT_SETTINGS = "qdq/u8-act-per-tensor/s8-weight-per-channel/minmax/reduce-range"
"""The quantisation recipe; part of the cache key (change it and the models are rebuilt)."""
_FRONT_INPUTS = ("image",)
_HEAD_INPUTS = ("bev", "route", "state")


def cpu_int8_support(cpuinfo_path: str | os.PathLike[str] = "/proc/cpuinfo") -> tuple[bool, str]:
    """``(supported, reason)``: whether ONNX Runtime is importable and the CPU has the integer
    SIMD its int8 kernels are fast with (``avx512_vnni`` / ``avx_vnni`` / ``avx2``)."""
    try:
        import onnxruntime  # noqa: F401
    except ImportError as exc:  # pragma: no cover - a dependency of the project
        return False, f"onnxruntime not importable ({exc})"
    from services.perception.cpu import cpu_flags

    flags = cpu_flags(cpuinfo_path) or frozenset()
    for flag, what in (("avx512_vnni", "AVX512-VNNI"), ("avx_vnni", "AVX-VNNI"), ("avx2", "AVX2")):
        if flag in flags:
            return True, f"cpu has {what} int8 (onnxruntime)"
    return False, "cpu flags lack avx2/avx_vnni/avx512_vnni"


def default_cache_dir() -> Path:
    """``$DGP_CACHE_DIR``, else ``$XDG_CACHE_HOME/dgp``, else ``~/.cache/dgp``."""
    if os.environ.get("DGP_CACHE_DIR"):
        return Path(os.environ["DGP_CACHE_DIR"])
    base = os.environ.get("XDG_CACHE_HOME") or str(Path.home() / ".cache")
    return Path(base) / "dgp"


@dataclass(frozen=True)
class Calibration:
    """Calibration frames: ``images (N, H, W, 3)`` uint8, ``waypoints_vehicle (N, P, 2)`` [m],
    ``speed_mps``, ``target_speed_mps`` ``(N,)``, the camera (a manifest ``camera`` dict) and
    where they came from (``source``)."""

    images: np.ndarray
    waypoints_vehicle: np.ndarray
    speed_mps: np.ndarray
    target_speed_mps: np.ndarray
    camera: dict[str, float]
    source: str = ""

    def __post_init__(self) -> None:
        n = len(self.images)
        if self.images.ndim != 4 or self.images.shape[-1] != 3 or self.images.dtype != np.uint8 or n == 0:
            raise ValueError(f"calibration images must be (N>0, H, W, 3) uint8, got {self.images.shape}")
        if self.waypoints_vehicle.shape[0] != n or self.waypoints_vehicle.shape[-1] != 2:
            raise ValueError("calibration waypoints must be (N, P, 2)")
        if self.speed_mps.shape != (n,) or self.target_speed_mps.shape != (n,):
            raise ValueError("calibration speeds must be (N,)")

    def save(self, path: str | os.PathLike[str]) -> str:
        """Write an ``.npz`` atomically; returns its sha256 (first 12 hex digits)."""
        path = Path(path)
        path.parent.mkdir(parents=True, exist_ok=True)
        meta = json.dumps({"format": CALIBRATION_FORMAT, "camera": self.camera, "source": self.source})
        with tempfile.NamedTemporaryFile(dir=path.parent, suffix=".npz", delete=False) as tmp:
            np.savez_compressed(
                tmp,
                images=self.images,
                waypoints_vehicle=self.waypoints_vehicle.astype(np.float32),
                speed_mps=self.speed_mps.astype(np.float32),
                target_speed_mps=self.target_speed_mps.astype(np.float32),
                meta=np.frombuffer(meta.encode(), dtype=np.uint8),
            )
        os.chmod(tmp.name, 0o644)
        os.replace(tmp.name, path)
        return file_hash(path)

    @classmethod
    def load(cls, path: str | os.PathLike[str]) -> Calibration:
        """Read a file written by :meth:`save`; ``ValueError`` for anything else."""
        try:
            with np.load(path) as z:
                meta = json.loads(bytes(z["meta"]).decode())
                arrays = {k: z[k] for k in ("images", "waypoints_vehicle", "speed_mps", "target_speed_mps")}
        except (OSError, KeyError, ValueError, UnicodeDecodeError) as exc:  # JSONDecodeError is a ValueError
            raise ValueError(f"{path}: unreadable calibration file ({exc})") from exc
        if not isinstance(meta, dict) or meta.get("format") != CALIBRATION_FORMAT:
            raise ValueError(f"{path}: not a {CALIBRATION_FORMAT} file")
        return cls(
            **arrays,
            camera={k: float(v) for k, v in meta["camera"].items()},
            source=str(meta.get("source", "")),
        )

    def batches(self, size: int = 8) -> Iterator[slice]:
        """Slices of at most ``size`` frames."""
        for start in range(0, len(self.images), size):
            yield slice(start, min(start + size, len(self.images)))


def file_hash(path: Path) -> str:
    h = hashlib.sha256()
    with open(path, "rb") as fh:
        for chunk in iter(lambda: fh.read(1 << 20), b""):
            h.update(chunk)
    return h.hexdigest()[:12]


class Int8Stages:
    """ONNX Runtime sessions of the quantised ``front`` and ``head`` (module docstring).

    ``threads``: intra-op threads (the service's torch thread count); spinning is off, since the
    cores are shared with the other services.
    """

    def __init__(
        self, front_path: str | os.PathLike[str], head_path: str | os.PathLike[str], threads: int = 1
    ):
        import onnxruntime as ort

        options = ort.SessionOptions()
        options.intra_op_num_threads = max(1, int(threads))
        options.inter_op_num_threads = 1
        options.execution_mode = ort.ExecutionMode.ORT_SEQUENTIAL
        options.graph_optimization_level = ort.GraphOptimizationLevel.ORT_ENABLE_ALL
        options.add_session_config_entry("session.intra_op.allow_spinning", "0")
        providers = ["CPUExecutionProvider"]
        self._front = ort.InferenceSession(str(front_path), options, providers=providers)
        self._head = ort.InferenceSession(str(head_path), options, providers=providers)
        self.threads = options.intra_op_num_threads

    def front(self, image: Any) -> Any:
        """``(B, 3, H, W)`` uint8 image (torch; a float image in [0, 1] is rounded to uint8 first)
        -> per-layer features (torch float32)."""
        import torch

        image = torch.as_tensor(image)
        if image.is_floating_point():
            image = (image * 255.0).round().clamp(0, 255)
        x = np.ascontiguousarray(image.to(torch.uint8).numpy())
        return torch.from_numpy(self._front.run(None, {"image": x})[0])

    def head(self, bev: Any, route: Any, state: Any) -> Any:
        """Raw OFT sum, route grid, state (torch) -> embedding ``(B, embedding_dim)`` (torch)."""
        import torch

        feeds = {
            "bev": np.ascontiguousarray(bev.float().numpy()),
            "route": np.ascontiguousarray(route.float().numpy()),
            "state": np.ascontiguousarray(state.float().numpy()),
        }
        return torch.from_numpy(self._head.run(None, feeds)[0])


def _stage_modules(model: Any) -> tuple[Any, Any]:
    import torch

    class Front(torch.nn.Module):
        def __init__(self) -> None:
            super().__init__()
            self.net = model

        def forward(self, image: torch.Tensor) -> torch.Tensor:
            return self.net.front(image)

    class Head(torch.nn.Module):
        def __init__(self) -> None:
            super().__init__()
            self.net = model

        def forward(self, bev: torch.Tensor, route: torch.Tensor, state: torch.Tensor) -> torch.Tensor:
            return self.net.head_mean(bev, route, state)

    return Front().eval(), Head().eval()


def calibration_inputs(model: Any, calibration: Calibration, batch: int = 8) -> tuple[list[dict], list[dict]]:
    """The fp32 inputs of both stages for the calibration frames: ``(front feeds, head feeds)``,
    lists of ONNX feed dicts of at most ``batch`` frames."""
    import torch

    from services.perception.oft import CameraBatch

    front_feeds, head_feeds = [], []
    with torch.inference_mode():
        for sl in calibration.batches(batch):
            image = torch.from_numpy(calibration.images[sl]).permute(0, 3, 1, 2).contiguous()
            n = image.shape[0]
            cams = CameraBatch.from_infos([calibration.camera] * n)
            wp = torch.from_numpy(calibration.waypoints_vehicle[sl]).float()
            route = model.route_grid(wp)
            ego = model.ego_vector(
                torch.from_numpy(calibration.speed_mps[sl]),
                torch.from_numpy(calibration.target_speed_mps[sl]),
                n,
            )
            state = model.state_vector(wp, ego)
            bev = model.bev_features(model.front(image), cams)
            front_feeds.append({"image": image.numpy()})
            head_feeds.append(
                {"bev": bev.float().numpy(), "route": route.float().numpy(), "state": state.float().numpy()}
            )
    return front_feeds, head_feeds


def _export(module: Any, args: Sequence[Any], names: Sequence[str], path: Path) -> None:
    import warnings

    import torch

    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        torch.onnx.export(
            module,
            tuple(args),
            str(path),
            input_names=list(names),
            output_names=["out"],
            dynamic_axes={**{n: {0: "batch"} for n in names}, "out": {0: "batch"}},
            opset_version=OPSET,
            dynamo=False,
        )


def _quantise(fp32_path: Path, out_path: Path, feeds: list[dict]) -> None:
    """Pre-process ``fp32_path`` and quantise it statically (:data:`QUANT_SETTINGS`) with the
    calibration ``feeds`` into ``out_path``."""
    from onnxruntime.quantization import (
        CalibrationDataReader,
        CalibrationMethod,
        QuantFormat,
        QuantType,
        quantize_static,
    )
    from onnxruntime.quantization.shape_inference import quant_pre_process

    class Reader(CalibrationDataReader):
        def __init__(self) -> None:
            self._it = iter(feeds)

        def get_next(self) -> dict | None:
            return next(self._it, None)

    pre = fp32_path.with_suffix(".pre.onnx")
    quant_pre_process(str(fp32_path), str(pre), skip_symbolic_shape=True)
    root = logging.getLogger()
    level = root.level
    root.setLevel(logging.ERROR)  # the quantiser logs a note per batch-norm scale it keeps in float
    try:
        quantize_static(
            str(pre),
            str(out_path),
            Reader(),
            quant_format=QuantFormat.QDQ,
            activation_type=QuantType.QUInt8,
            weight_type=QuantType.QInt8,
            per_channel=True,
            reduce_range=True,
            calibrate_method=CalibrationMethod.MinMax,
        )
    finally:
        root.setLevel(level)


def build_int8_models(
    model: Any, calibration: Calibration, out_dir: str | os.PathLike[str]
) -> tuple[Path, Path]:
    """Export, calibrate and quantise both stages of ``model`` (a float32
    :class:`~services.perception.model.PerceptionNet` in eval mode) into ``out_dir``; returns
    ``(front.int8.onnx, head.int8.onnx)`` paths (module docstring)."""
    import torch

    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    front, head = _stage_modules(model)
    front_feeds, head_feeds = calibration_inputs(model, calibration)
    with tempfile.TemporaryDirectory(dir=out) as tmp:
        work = Path(tmp)
        with torch.inference_mode():
            _export(front, [torch.from_numpy(front_feeds[0]["image"])], _FRONT_INPUTS, work / "front.onnx")
            _export(
                head,
                [torch.from_numpy(head_feeds[0][n]) for n in _HEAD_INPUTS],
                _HEAD_INPUTS,
                work / "head.onnx",
            )
        _quantise(work / "front.onnx", work / "front.int8.onnx", front_feeds)
        _quantise(work / "head.onnx", work / "head.int8.onnx", head_feeds)
        for name in ("front.int8.onnx", "head.int8.onnx"):
            os.replace(work / name, out / name)
    return out / "front.int8.onnx", out / "head.int8.onnx"


def load_int8(
    model: Any,
    model_version: str,
    calibration_path: str | os.PathLike[str],
    *,
    cache_dir: str | os.PathLike[str] | None = None,
    threads: int = 1,
) -> tuple[Int8Stages, Path]:
    """The int8 stages of ``model`` (version ``model_version``), from the cache when they were
    built before for the same checkpoint, calibration file, ONNX Runtime version and recipe,
    otherwise built now (tens of seconds) and cached. Returns ``(stages, model directory)``.

    Raises ``FileNotFoundError`` without the calibration file and ``ValueError`` for an
    unreadable one."""
    import onnxruntime as ort

    calibration_path = Path(calibration_path)
    if not calibration_path.is_file():
        raise FileNotFoundError(
            f"no int8 calibration frames at {calibration_path} (`dgp train perception-int8`)"
        )
    key_text = json.dumps(
        [model_version, file_hash(calibration_path), ort.__version__, OPSET, QUANT_SETTINGS], sort_keys=True
    )
    key = hashlib.sha256(key_text.encode()).hexdigest()[:16]
    root = Path(cache_dir) if cache_dir is not None else default_cache_dir()
    target = root / "perception-int8" / f"{model_version}-{key}"
    front, head = target / "front.int8.onnx", target / "head.int8.onnx"
    if not (front.is_file() and head.is_file()):
        log.info("perception int8: building the quantised models for %s in %s", model_version, target)
        calibration = Calibration.load(calibration_path)
        staging = Path(tempfile.mkdtemp(prefix=".build-", dir=_ensure(root / "perception-int8")))
        try:
            build_int8_models(model, calibration, staging)
            (staging / "key.json").write_text(key_text)
            try:
                os.replace(staging, target)  # atomic: a concurrent builder's result is as good
            except OSError:
                if not (front.is_file() and head.is_file()):
                    raise
        finally:
            shutil.rmtree(staging, ignore_errors=True)
    return Int8Stages(front, head, threads=threads), target


def _ensure(path: Path) -> Path:
    path.mkdir(parents=True, exist_ok=True)
    return path
