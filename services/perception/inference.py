"""Fast batch-1 CPU inference of the perception model: :class:`PerceptionRuntime`.

Three paths, chosen automatically (``precision="auto"``) or by argument:

* ``"bf16"`` — where the CPU has AMX (``amx_bf16`` in ``/proc/cpuinfo``, or an ``AMX``
  capability reported by torch): the image front end and the BEV encoder run under
  ``torch.autocast("cpu", torch.bfloat16)``, compiled with ``torch.compile`` (Inductor, weights
  frozen as constants so convolution + batch-norm are folded and pre-packed for oneDNN).
* ``"int8"`` — where there is no AMX but the CPU has AVX2 (or VNNI) and the runtime is given
  calibration frames (``calibration=``; the service passes the shipped
  ``models/perception.calibration.npz``): the front end and the BEV encoder run as statically
  quantised ONNX Runtime models built from the loaded checkpoint (:mod:`services.perception.int8`,
  cached after the first start). This includes CPUs with AVX512-BF16 but no AMX (AMD Zen 4/5):
  there the int8 path measured faster than compiled bf16 (p50 8.5 against 9.1 ms on two
  threads, 11.2 against 15.1 ms on one; observation -> control through the services 38.5
  against 56.2 ms; models/README.md, "perception, int8 path"). Without calibration frames such
  a CPU still runs bf16.
* ``"fp32"`` — everywhere else: the compiled stages in float32.

The OFT between the stages (integral images + one ``embedding_bag`` over a cached per-camera plan)
always runs eagerly in float32: its gather depends on the camera, and a bfloat16 integral image
would lose the small differences the box sums need. If compilation (or the first compiled
call) fails the runtime falls back to eager float32 and records why in
:attr:`PerceptionRuntime.fallback_reason`; :meth:`PerceptionRuntime.describe` gives the choice
for a service's startup log.

Example:
    >>> runtime = PerceptionRuntime(precision="fp32", compile=False)
    >>> import numpy as np
    >>> m = runtime.embed_one(np.zeros((144, 256, 3), np.uint8), runtime.default_camera(),
    ...                       np.array([[2.0 * k, 0.0] for k in range(20)]))
    >>> m.shape, m.dtype
    ((256,), dtype('float32'))
"""

from __future__ import annotations

import contextlib
import os
import time
from collections.abc import Callable
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import torch
from torch import Tensor

from services.perception.model import PerceptionConfig, PerceptionNet
from services.perception.oft import CameraBatch, as_camera_batch

__all__ = [
    "PRECISIONS",
    "Perceived",
    "PerceptionRuntime",
    "cpu_amx_support",
    "cpu_bf16_support",
    "resolve_precision",
]

PRECISIONS = ("auto", "bf16", "int8", "fp32")
"""Accepted values of the ``precision`` argument."""

_BF16_FLAGS = ("amx_bf16", "avx512_bf16")


def cpu_bf16_support(cpuinfo_path: str | os.PathLike[str] = "/proc/cpuinfo") -> tuple[bool, str]:
    """Whether this CPU does bfloat16 arithmetic natively, and the evidence.

    Reads the ``flags`` line of ``cpuinfo_path`` for ``amx_bf16`` / ``avx512_bf16``; where that
    file does not exist, asks ``torch.backends.cpu.get_cpu_capability()`` (``"AMX"``/``"BF16"``).
    """
    from services.perception.cpu import cpu_flags

    flags = cpu_flags(cpuinfo_path)
    if flags is not None:
        found = [f for f in _BF16_FLAGS if f in flags]
        if found:
            return True, f"cpu flags: {' '.join(found)}"
        return False, "cpu flags lack amx_bf16/avx512_bf16"
    capability = str(torch.backends.cpu.get_cpu_capability())
    if "AMX" in capability.upper() or "BF16" in capability.upper():
        return True, f"torch cpu capability {capability}"
    return False, f"no cpuinfo flags; torch cpu capability {capability}"


def cpu_amx_support(cpuinfo_path: str | os.PathLike[str] = "/proc/cpuinfo") -> tuple[bool, str]:
    """Whether this CPU has AMX bfloat16 tiles (``amx_bf16``), and the evidence; where
    ``cpuinfo_path`` does not exist, asks ``torch.backends.cpu.get_cpu_capability()``."""
    from services.perception.cpu import cpu_flags

    flags = cpu_flags(cpuinfo_path)
    if flags is not None:
        if "amx_bf16" in flags:
            return True, "cpu flags: amx_bf16"
        return False, "cpu flags lack amx_bf16"
    capability = str(torch.backends.cpu.get_cpu_capability())
    if "AMX" in capability.upper():
        return True, f"torch cpu capability {capability}"
    return False, f"no cpuinfo flags; torch cpu capability {capability}"


def resolve_precision(
    requested: str,
    calibration: str | os.PathLike[str] | None = None,
    cpuinfo_path: str | os.PathLike[str] = "/proc/cpuinfo",
) -> tuple[str, str]:
    """``("bf16" | "int8" | "fp32", reason)`` for ``requested`` in :data:`PRECISIONS`.

    ``"auto"`` picks, in order: bf16 where the CPU has AMX (:func:`cpu_amx_support`); int8 where
    :func:`~services.perception.int8.cpu_int8_support` says so and ``calibration`` (the int8
    calibration frames) is an existing file; bf16 where the CPU has native bfloat16 without AMX
    (AVX512-BF16, :func:`cpu_bf16_support`), i.e. without calibration frames; else fp32. The
    order is measured, not assumed: without AMX the int8 models beat compiled bf16 (module
    docstring). An explicit ``"bf16"`` is honoured even without native support (it then runs
    emulated and slowly); an explicit ``"int8"`` needs the calibration file (``ValueError``
    otherwise). ``cpuinfo_path`` is the flags file (tests pass their own)."""
    if requested not in PRECISIONS:
        raise ValueError(f"precision must be one of {PRECISIONS}, got {requested!r}")
    has_calibration = calibration is not None and Path(calibration).is_file()
    if requested == "int8" and not has_calibration:
        raise ValueError(f"precision int8 needs the calibration frames, not found: {calibration}")
    if requested != "auto":
        return requested, "requested"
    amx, amx_why = cpu_amx_support(cpuinfo_path)
    if amx:
        return "bf16", f"auto: {amx_why}"
    from services.perception.int8 import cpu_int8_support

    int8, int8_why = cpu_int8_support(cpuinfo_path)
    if int8 and has_calibration:
        return "int8", f"auto: {amx_why}; {int8_why}"
    bf16, bf16_why = cpu_bf16_support(cpuinfo_path)
    no_frames = f"no int8 calibration frames ({calibration})" if int8 else int8_why
    if bf16:
        return "bf16", f"auto: {amx_why}; {no_frames}; {bf16_why}"
    return "fp32", f"auto: {amx_why}; {no_frames}; {bf16_why}"


@dataclass(frozen=True)
class Perceived:
    """What the runtime's networks compute for a batch of ``B`` frames (:meth:`PerceptionRuntime.perceive`).

    Attributes:
        embeddings: ``(B, embedding_dim)`` float32.
        occupancy: ``(B, C, X, Y)`` float32 occupancy probabilities of the attached occupancy
            network, or None without one.
        pedestrians: per frame ``(n, 3)`` rows ``[u_px, v_px, score]`` of the attached pedestrian
            detector, or None without one.
        vehicles: the same for the vehicle detector, or None.
    """

    embeddings: np.ndarray
    occupancy: np.ndarray | None
    pedestrians: list[np.ndarray] | None
    vehicles: list[np.ndarray] | None


class PerceptionRuntime:
    """A :class:`~services.perception.model.PerceptionNet` prepared for fast inference.

    Args:
        model: the network (put in eval mode and owned by the runtime: do not train it
            afterwards, compiled stages hold its weights as constants). ``None`` builds an
            untrained model from ``config``.
        config: used when ``model`` is ``None``.
        precision: ``"auto"``, ``"bf16"``, ``"int8"`` or ``"fp32"`` (``"auto"`` defers to
            ``model.config.precision`` when that is not ``"auto"``; see :func:`resolve_precision`).
        compile: compile the front end and encoder with ``torch.compile`` (bf16 and fp32 paths).
        num_threads: if given, ``torch.set_num_threads(num_threads)``.
        calibration: the int8 calibration frames (:class:`~services.perception.int8.Calibration`
            file), or None (no int8 path).
        int8_cache_dir: where the int8 models are cached (default
            :func:`~services.perception.int8.default_cache_dir`).
        side_thread: in :meth:`perceive`, run the side networks (occupancy, detectors), which
            read the same image as the embedding but nothing it computes, in a second thread
            while the embedding runs in the caller's: the per-frame latency becomes the longer
            branch instead of the sum of both (each branch's kernels run on one core with one
            intra-op thread, and both ONNX Runtime and torch release the GIL inside them). The
            outputs are the same either way.
        int8_threads: ONNX Runtime intra-op threads of the int8 stages (default: torch's
            thread count). Its threads do not spin, so a second one costs nothing while the
            other core is busy; on the 2-core AMD EPYC (AVX2) 2 took the service's per-frame
            p50 from 25.3 to 21.1 ms and p99 from 35.3 to 24.6 ms beside one-thread torch.

    Attributes:
        precision: the precision in use, ``"bf16"``, ``"int8"`` or ``"fp32"``.
        compiled: whether compiled stages are in use (``False`` after a fallback).
        precision_reason: why that precision was chosen.
        fallback_reason: ``None``, or the error that made the runtime fall back to fp32.
        int8_models: the directory of the int8 ONNX models in use, or None.
    """

    def __init__(
        self,
        model: PerceptionNet | None = None,
        *,
        config: PerceptionConfig | None = None,
        precision: str = "auto",
        compile: bool = True,
        num_threads: int | None = None,
        calibration: str | os.PathLike[str] | None = None,
        int8_cache_dir: str | os.PathLike[str] | None = None,
        side_thread: bool = True,
        int8_threads: int | None = None,
    ) -> None:
        self.side_thread = bool(side_thread)
        self.int8_threads = int8_threads
        self._side_pool: ThreadPoolExecutor | None = None  # made on first use by :meth:`perceive`
        if num_threads is not None:
            torch.set_num_threads(int(num_threads))
        self.model = (model if model is not None else PerceptionNet(config or PerceptionConfig())).eval()
        for p in self.model.parameters():
            p.requires_grad_(False)
        self.model.to(memory_format=torch.channels_last)  # oneDNN's preferred layout on CPU
        if precision == "auto" and self.model.config.precision != "auto":
            precision = self.model.config.precision
        self.requested_precision = precision
        self.precision, self.precision_reason = resolve_precision(precision, calibration)
        self.compile_requested = bool(compile)
        self.compiled = False
        self.fallback_reason: str | None = None
        self._model_version: str | None = None
        self.occupancy_net: Any = None
        """The attached occupancy network (:meth:`attach_occupancy`), or None."""
        self.pedestrian_net: Any = None
        """The attached pedestrian detector (:meth:`attach_pedestrians`), or None."""
        self.vehicle_net: Any = None
        """The attached vehicle detector (:meth:`attach_vehicles`), or None."""
        self._stacked: Any = None  # both detectors as one network (:meth:`detect`), set by :meth:`_restack`
        self._front: Callable[[Tensor], Tensor] = self.model.front
        self._head: Callable[[Tensor, Tensor, Tensor], Tensor] = self.model.head_mean
        self.int8_models: Path | None = None
        if self.precision == "int8":
            self._build_int8(calibration, int8_cache_dir)
        if compile and self.precision != "int8":
            self._build_compiled()

    @classmethod
    def from_checkpoint(cls, path: str | os.PathLike[str], **kwargs: Any) -> PerceptionRuntime:
        """A runtime over :meth:`PerceptionNet.load(path) <PerceptionNet.load>` (safetensors)."""
        return cls(PerceptionNet.load(path), **kwargs)

    @property
    def config(self) -> PerceptionConfig:
        """The model's configuration."""
        return self.model.config

    @property
    def model_version(self) -> str:
        """The model's content hash (see :attr:`PerceptionNet.model_version`), computed once: the
        runtime's weights do not change."""
        if self._model_version is None:
            self._model_version = self.model.model_version
        return self._model_version

    def describe(self) -> dict[str, Any]:
        """What a service logs at startup: precision, compilation, threads, model version."""
        return {
            "precision": self.precision,
            "precision_reason": self.precision_reason,
            "compiled": self.compiled,
            "fallback_reason": self.fallback_reason,
            "int8_models": str(self.int8_models) if self.int8_models is not None else None,
            "threads": torch.get_num_threads(),
            "int8_threads": self.int8_threads if self.precision == "int8" else None,
            "side_thread": self.side_thread,
            "image": f"{self.config.image_height_px}x{self.config.image_width_px}",
            "model_version": self.model_version,
        }

    def default_camera(self) -> CameraBatch:
        """A 90 deg horizontal-FOV pinhole of the config's image size at the simulator's default
        mount (1.5 m ahead of the rear axle, 1.4 m high, level)."""
        from services.core.camera import DEFAULT_MOUNT, pinhole_from_fov

        intrinsics = pinhole_from_fov(self.config.image_width_px, self.config.image_height_px)
        return CameraBatch.from_infos([{**intrinsics, **DEFAULT_MOUNT}])

    # ---------------------------------------------------------------------------- inference
    def embed(
        self, image: Tensor, camera: Any, waypoints_vehicle: Tensor, speed_mps: Any, target_speed_mps: Any
    ) -> Tensor:
        """Embeddings ``(B, embedding_dim)`` float32 for ``image (B, 3, H, W)`` (uint8 or [0, 1]),
        a camera (see :meth:`PerceptionNet.encode`), ``waypoints_vehicle (B, P, 2)`` [m] and the
        ego and target speeds [m/s] (floats or ``(B,)``)."""
        model = self.model
        B = model._check_image(image)
        cams = as_camera_batch(camera, B)
        wp = torch.as_tensor(waypoints_vehicle)
        if wp.ndim != 3 or wp.shape[0] != B or wp.shape[-1] != 2:
            raise ValueError(f"waypoints_vehicle must be (B={B}, P, 2), got {tuple(wp.shape)}")
        with torch.inference_mode():
            route = model.route_grid(wp)
            state = model.state_vector(wp, model.ego_vector(speed_mps, target_speed_mps, B))
            try:
                return self._run(image, cams, route, state)
            except Exception as exc:
                if not self.compiled:
                    raise
                # compiled call failed: if eager fp32 handles the same input, compilation is at fault
                compiled = (self.precision, self.precision_reason, self._front, self._head)
                self._fall_back(exc)
                try:
                    return self._run(image, cams, route, state)
                except Exception:
                    self.precision, self.precision_reason, self._front, self._head = compiled
                    self.compiled, self.fallback_reason = True, None
                    raise

    def embed_one(
        self,
        image_rgb: np.ndarray | Tensor,
        camera: Any,
        waypoints_vehicle: np.ndarray | Tensor,
        speed_mps: float,
        target_speed_mps: float,
    ) -> np.ndarray:
        """One frame: ``image_rgb (H, W, 3)`` uint8 (as decoded from the wire), one camera,
        ``waypoints_vehicle (P, 2)`` [m], ego and target speed [m/s] -> embedding
        ``(embedding_dim,)`` float32 numpy."""
        batch, wp = self._one(image_rgb, waypoints_vehicle)
        return self.embed(batch, camera, wp, speed_mps, target_speed_mps)[0].numpy()

    @staticmethod
    def _one(image_rgb: np.ndarray | Tensor, waypoints_vehicle: np.ndarray | Tensor) -> tuple[Tensor, Tensor]:
        """One ``(H, W, 3)`` frame and ``(P, 2)`` waypoints as a batch of one."""
        img = torch.as_tensor(np.asarray(image_rgb))
        if img.ndim != 3 or img.shape[-1] != 3:
            raise ValueError(f"image_rgb must be (H, W, 3), got {tuple(img.shape)}")
        wp = torch.as_tensor(np.asarray(waypoints_vehicle, dtype=np.float32)).unsqueeze(0)
        return img.permute(2, 0, 1).unsqueeze(0), wp

    def warmup(self, iterations: int = 3, camera: Any = None) -> float:
        """Run ``iterations`` embeddings of a synthetic frame (compiling on the first); returns the
        seconds taken. ``camera`` defaults to :meth:`default_camera`; the OFT plan of the camera
        used is cached, so warm up with the camera the service will see."""
        cfg = self.config
        cam = self.default_camera() if camera is None else camera
        gen = torch.Generator().manual_seed(0)
        image = torch.randint(
            0, 256, (1, 3, cfg.image_height_px, cfg.image_width_px), dtype=torch.uint8, generator=gen
        )
        route = torch.stack([torch.arange(20, dtype=torch.float32) * 2.0, torch.zeros(20)], dim=-1)[None]
        t0 = time.perf_counter()
        for _ in range(max(1, int(iterations))):
            self.embed(image, cam, route, 5.0, 9.0)
        return time.perf_counter() - t0

    def attach_occupancy(self, net: Any) -> None:
        """Also predict occupancy with ``net`` (an :class:`~services.perception.occupancy.OccupancyNet`,
        its own small image network) in :meth:`embed_one_with_occupancy`. ``ValueError`` if it
        expects another image size than this model."""
        cfg, occ = self.config, net.config
        if (occ.image_height_px, occ.image_width_px) != (cfg.image_height_px, cfg.image_width_px):
            raise ValueError(
                f"occupancy network {net.model_version} takes {occ.image_width_px}x{occ.image_height_px} images, "
                f"perception {cfg.image_width_px}x{cfg.image_height_px}"
            )
        net.eval()
        for p in net.parameters():
            p.requires_grad_(False)
        self.occupancy_net = net

    def attach_pedestrians(self, net: Any) -> None:
        """Also detect pedestrians with ``net`` (a :class:`~services.perception.pedestrians.PedestrianNet`)
        in :meth:`detect_pedestrians`. ``ValueError`` if it expects another image size."""
        self._check_detector(net)
        self.pedestrian_net = net
        self._restack()

    def attach_vehicles(self, net: Any) -> None:
        """Also detect vehicles with ``net`` (a :class:`~services.perception.vehicles.VehicleNet`)
        in :meth:`detect_vehicles`. ``ValueError`` if it expects another image size."""
        self._check_detector(net)
        self.vehicle_net = net
        self._restack()

    def _restack(self) -> None:
        """Build the one-pass network of the attached detectors when there are two of one
        architecture (:class:`~services.perception.detectors.StackedDetectors`), else none."""
        from services.perception.detectors import StackedDetectors, stackable

        nets = [n for n in (self.pedestrian_net, self.vehicle_net) if n is not None]
        self._stacked = StackedDetectors(nets) if stackable(nets) else None

    def _check_detector(self, net: Any) -> None:
        """``ValueError`` unless the detector takes this model's image size; eval mode, no grads."""
        cfg, ped = self.config, net.config
        if (ped.image_height_px, ped.image_width_px) != (cfg.image_height_px, cfg.image_width_px):
            raise ValueError(
                f"pedestrian detector {net.model_version} takes {ped.image_width_px}x{ped.image_height_px} "
                f"images, perception {cfg.image_width_px}x{cfg.image_height_px}"
            )
        net.eval()
        for p in net.parameters():
            p.requires_grad_(False)

    def detect_pedestrians(self, images: Tensor) -> list[np.ndarray]:
        """Per image of ``images (B, 3, H, W)`` uint8 the attached detector's pedestrians as
        ``(n, 3)`` rows ``[u_px, v_px, score]`` at its threshold
        (:func:`~services.perception.pedestrians.decode_detections`); ``ValueError`` without one."""
        return self._detect(self.pedestrian_net, images, "pedestrian")

    def detect_vehicles(self, images: Tensor) -> list[np.ndarray]:
        """:meth:`detect_pedestrians` with the vehicle detector: ``[u_px, v_px, score]`` of each
        vehicle's nearest ground point."""
        return self._detect(self.vehicle_net, images, "vehicle")

    def detect(self, images: Tensor) -> tuple[list[np.ndarray] | None, list[np.ndarray] | None]:
        """``(pedestrians, vehicles)``: :meth:`detect_pedestrians` and :meth:`detect_vehicles` of
        ``images`` (``None`` for a detector not attached). With both attached and of one
        architecture they run as one network in one pass
        (:class:`~services.perception.detectors.StackedDetectors`, the same outputs)."""
        from services.perception.pedestrians import decode_detections

        peds, cars = self.pedestrian_net, self.vehicle_net
        if self._stacked is None:
            return (
                None if peds is None else self.detect_pedestrians(images),
                None if cars is None else self.detect_vehicles(images),
            )
        with torch.inference_mode():
            out_peds, out_cars = self._stacked(images)
            return (
                decode_detections(out_peds, peds.config.score_threshold),
                decode_detections(out_cars, cars.config.score_threshold),
            )

    @staticmethod
    def _detect(net: Any, images: Tensor, what: str) -> list[np.ndarray]:
        from services.perception.pedestrians import decode_detections

        if net is None:
            raise ValueError(f"no {what} detector attached")
        with torch.inference_mode():
            return decode_detections(net(images), net.config.score_threshold)

    @property
    def occupancy_version(self) -> str:
        """What produced the occupancy grid: the occupancy network's version, ``+`` the pedestrian
        detector's when one is attached (empty with neither)."""
        nets = (self.occupancy_net, self.pedestrian_net, self.vehicle_net)
        parts = [n.model_version for n in nets if n is not None]
        return "+".join(parts)

    def perceive(
        self, images: Tensor, camera: Any, waypoints_vehicle: Tensor, speed_mps: Any, target_speed_mps: Any
    ) -> Perceived:
        """Everything the service computes for ``images (B, 3, H, W)`` uint8: the embeddings
        (:meth:`embed`, same arguments), the occupancy probabilities and the detections of the
        attached networks. With :attr:`side_thread` the side networks run in a second thread
        while the embedding runs in this one (class docstring); the outputs do not depend on it.
        Not re-entrant: one call at a time per runtime (the service computes one batch at a time)."""
        B = self.model._check_image(images)
        cams = as_camera_batch(camera, B)
        if self.occupancy_net is None and self.pedestrian_net is None and self.vehicle_net is None:
            m = self.embed(images, cams, waypoints_vehicle, speed_mps, target_speed_mps).numpy()
            return Perceived(m, None, None, None)
        if not self.side_thread:
            m = self.embed(images, cams, waypoints_vehicle, speed_mps, target_speed_mps).numpy()
            return Perceived(m, *self._side(images, cams))
        if self._side_pool is None:
            self._side_pool = ThreadPoolExecutor(max_workers=1, thread_name_prefix="perception-side")
        side = self._side_pool.submit(self._side, images, cams)
        try:
            m = self.embed(images, cams, waypoints_vehicle, speed_mps, target_speed_mps).numpy()
        except BaseException:
            side.exception()  # let the side branch finish before the caller goes on
            raise
        return Perceived(m, *side.result())

    def _side(
        self, images: Tensor, cams: CameraBatch
    ) -> tuple[np.ndarray | None, list[np.ndarray] | None, list[np.ndarray] | None]:
        """``(occupancy probabilities, pedestrians, vehicles)`` of the attached side networks."""
        with torch.inference_mode():
            occupancy = None
            if self.occupancy_net is not None:
                occupancy = torch.sigmoid(self.occupancy_net(images, cams)).numpy()
            pedestrians, vehicles = self.detect(images)
        return occupancy, pedestrians, vehicles

    def close(self) -> None:
        """Stop the side thread (if one was started); :meth:`perceive` starts a new one if called again."""
        if self._side_pool is not None:
            self._side_pool.shutdown(wait=True)
            self._side_pool = None

    def embed_one_with_occupancy(
        self,
        image_rgb: np.ndarray,
        camera: Any,
        waypoints_vehicle: np.ndarray,
        speed_mps: float,
        target_speed_mps: float,
    ) -> tuple[np.ndarray, np.ndarray | None]:
        """:meth:`embed_one` plus the occupancy probabilities ``(C, X, Y)`` float32 of the attached
        network for the same frame and camera (``None`` without one): :meth:`perceive` of one frame."""
        batch, wp = self._one(image_rgb, waypoints_vehicle)
        out = self.perceive(batch, camera, wp, speed_mps, target_speed_mps)
        return out.embeddings[0], None if out.occupancy is None else out.occupancy[0]

    # ------------------------------------------------------------------------------ internals
    def _run(self, image: Tensor, cams: CameraBatch, route: Tensor, state: Tensor) -> Tensor:
        with self._autocast():
            layers = self._front(image)
        bev = self.model.bev_features(layers, cams)
        with self._autocast():
            mean = self._head(bev, route, state)
        return mean.float()

    def _autocast(self) -> contextlib.AbstractContextManager[Any]:
        """bf16 autocast on the bf16 path; while compiled, Inductor weight freezing and in-process
        compilation (no worker pool competing for the cores). Inductor reads its config when a
        graph compiles (a first or guard-failing call), so it is set around every call."""
        stack = contextlib.ExitStack()
        if self.compiled:
            import torch._inductor.config as inductor_config

            stack.enter_context(inductor_config.patch(freezing=True, compile_threads=1))
        if self.precision == "bf16":
            stack.enter_context(torch.autocast("cpu", dtype=torch.bfloat16))
        return stack

    def _build_int8(
        self, calibration: str | os.PathLike[str] | None, cache_dir: str | os.PathLike[str] | None
    ) -> None:
        """Load (or build and cache) the int8 stages; on any failure fall back to fp32 and say why."""
        from services.perception.int8 import load_int8

        try:
            if calibration is None:
                raise ValueError("no calibration frames")
            stages, self.int8_models = load_int8(
                self.model,
                self.model_version,
                calibration,
                cache_dir=cache_dir,
                threads=self.int8_threads or torch.get_num_threads(),
            )
        except Exception as exc:  # onnxruntime missing or failing, an unreadable file
            self.fallback_reason = f"int8: {type(exc).__name__}: {exc}"[:500]
            self.precision, self.precision_reason = "fp32", "fallback after the int8 path failed"
            return
        self._front, self._head = stages.front, stages.head
        self.int8_threads = stages.threads

    def _build_compiled(self) -> None:
        try:
            self._front = torch.compile(self.model.front, dynamic=False)
            self._head = torch.compile(self.model.head_mean, dynamic=False)
            self.compiled = True
        except Exception as exc:  # torch.compile itself failing (unsupported platform)
            self._fall_back(exc)

    def _fall_back(self, exc: BaseException) -> None:
        self.fallback_reason = f"{type(exc).__name__}: {exc}"[:500]
        self.compiled = False
        self.precision = "fp32"
        self.precision_reason = "fallback after compilation failure"
        self._front = self.model.front
        self._head = self.model.head_mean
