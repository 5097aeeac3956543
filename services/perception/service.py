"""``dgp serve perception``: front camera + route -> scene embedding m, as a service.

Subscribes to ``OBS`` (every vehicle, or ``DGP_PERCEPTION_VEHICLE``). For each observation the
route is moved into the vehicle frame of the ego's rear axle,

.. math:: p_v = R(-\\psi) (p - (x, y)),

and :class:`~services.perception.inference.PerceptionRuntime` embeds image + camera + route into
``m in R^256``; the service publishes ``EMBEDDING`` for that vehicle with the observation's
sequence number, carrying the route, ego state and history the goal-flow and mpc stages need.
``RPC("perception")`` takes an ``Observation`` and replies the ``SceneEmbedding`` without
publishing. Bad input (image size other than the model's, broken camera info, non-finite route)
becomes an ``Error`` on ``ERROR("perception")``; the service keeps serving.

The model comes from ``DGP_PERCEPTION_CHECKPOINT``, else the shipped
``<repo>/models/perception.safetensors`` when that file exists (an absolute path,
:data:`services.core.paths.MODELS_DIR`, so the working directory does not matter), else an
**untrained** network (a loud warning; ``model_version`` "untrained"); ``none`` asks for the
untrained network.

Occupancy. With an occupancy network (``DGP_PERCEPTION_OCCUPANCY``, else
``<repo>/models/occupancy.safetensors`` when it exists; ``none`` disables it) the service also predicts,
from the same frame and camera, the bird's-eye-view occupancy of vehicles and pedestrians now
and up to 2 s ahead (:mod:`services.perception.occupancy`: a small image network of its own
with an orthographic feature transform); it travels in ``SceneEmbedding.occupancy`` with the
observation's ego pose, and goal-flow forwards it to the mpc's clearance check. The embedding
also carries the observation's ``target_speed_mps``.
The runtime is warmed up with the default camera before the liveliness token is declared.
"""

from __future__ import annotations

import argparse
import logging
import os
import sys
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Any, Literal

import numpy as np
from google.protobuf.message import Message
from pydantic import Field
from pydantic_settings import SettingsConfigDict

from services.core.occupancy import DEFAULT_SPEC, OccupancyGrid, OccupancySpec
from services.core.paths import MODELS_DIR
from services.runtime import codec
from services.runtime.cli import configure_logging, service_parser, settings_from_args
from services.runtime.loop import ServiceSpec, run_service
from services.runtime.settings import ServiceSettings, env_prefix
from services.runtime.topics import EMBEDDING, OBS, Topic

if TYPE_CHECKING:
    from services.perception.inference import PerceptionRuntime
    from services.perception.pedestrian_tracks import VehicleTracks

__all__ = [
    "SERVICE",
    "DEFAULT_CHECKPOINT",
    "UNTRAINED_VERSION",
    "PerceptionSettings",
    "Perceiver",
    "Perception",
    "load_occupancy",
    "load_pedestrians",
    "load_runtime",
    "build_spec",
    "main",
]

SERVICE = "perception"
"""Service name (metrics label, ``ERROR``/``RPC``/``ALIVE`` keys, ``DGP_PERCEPTION_`` env prefix)."""

DEFAULT_CHECKPOINT = MODELS_DIR / "perception.safetensors"
"""Checkpoint used when ``DGP_PERCEPTION_CHECKPOINT`` is not set (the shipped one, found from any working directory)."""
DEFAULT_OCCUPANCY = MODELS_DIR / "occupancy.safetensors"
"""Occupancy network used when ``DGP_PERCEPTION_OCCUPANCY`` is not set (the shipped one)."""
DEFAULT_PEDESTRIANS = MODELS_DIR / "pedestrians.safetensors"
"""Pedestrian detector used when ``DGP_PERCEPTION_PEDESTRIANS`` is not set (if it exists)."""
DEFAULT_VEHICLES = MODELS_DIR / "vehicles.safetensors"
"""Vehicle detector used when ``DGP_PERCEPTION_VEHICLES`` is not set (if it exists)."""

UNTRAINED_VERSION = "untrained"
"""``model_version`` published when no checkpoint was found."""

log = logging.getLogger("dgp.perception")


class PerceptionSettings(ServiceSettings):
    """:class:`ServiceSettings` plus the perception runtime's (``DGP_PERCEPTION_*``).

    Attributes:
        checkpoint: safetensors checkpoint path; empty = the shipped ``<repo>/models/perception.safetensors``
            if present (found from any working directory); ``none`` = an untrained model, deliberately
            (tests, latency without weights).
        precision: ``auto`` (bf16 where the CPU has AMX, else int8 where it has AVX2/VNNI and
            there are calibration frames, else bf16 where it has AVX512-BF16, else fp32; see
            :func:`services.perception.inference.resolve_precision`), ``bf16``, ``int8`` or ``fp32``.
        int8_calibration: the int8 calibration frames; empty = the shipped
            ``models/perception.calibration.npz``. The int8 models built from them and the
            checkpoint are cached in ``$DGP_CACHE_DIR`` (default ``~/.cache/dgp``).
        compile: compile the image front end and BEV encoder with ``torch.compile``.
        torch_threads: torch intra-op threads (1: other services share the CPU; the name the goal-flow
            and cil services use too).
        occupancy: occupancy network checkpoint; empty = the shipped ``<repo>/models/occupancy.safetensors``
            if present; ``none`` = no occupancy.
        pedestrians: image pedestrian detector (:mod:`services.perception.pedestrians`) whose
            detections are painted into the occupancy grid; empty = ``<repo>/models/pedestrians.safetensors``
            if present (skipped quietly otherwise); ``none`` = off.
        vehicles: image vehicle detector (:mod:`services.perception.vehicles`) whose detections
            in the ego's lane are painted into the occupancy grid; empty =
            ``<repo>/models/vehicles.safetensors`` if present (skipped quietly otherwise); ``none`` = off.
        max_batch: most vehicles embedded in one forward pass (1: one at a time; 0, the default:
            8 on the int8 and eager paths, 1 on a torch.compile'd path, where batches would cost a
            second compilation at start-up: 48 s measured for fp32 on the 2-core AMD EPYC).
        pedestrian_coast_s: a pedestrian the detector tracked and then lost goes on being painted
            at its predicted position for this long [s] (:mod:`services.perception.pedestrian_tracks`;
            0: off, each frame's detections alone).
        side_thread: run the occupancy network and the detectors in a second thread beside the
            embedding (:meth:`~services.perception.inference.PerceptionRuntime.perceive`): the
            frame costs the longer branch, not the sum; false: one after the other.
        int8_threads: ONNX Runtime threads of the int8 stages (default 2; they do not spin, so
            they take a core only while they compute). On the 2-core AMD EPYC (AVX2) 2 gave
            21.1 against 25.3 ms per frame (p99 24.6 against 35.3) alone; through the whole
            stack, two paired runs each were within the run-to-run noise (49.4 / 66.0 ms
            against 50.8 / 62.6 ms obs -> control p50).
    """

    model_config = SettingsConfigDict(
        env_prefix=env_prefix("perception")
    )  # PerceptionSettings() reads DGP_PERCEPTION_*

    checkpoint: str = ""
    occupancy: str = ""
    pedestrians: str = ""
    vehicles: str = ""
    precision: Literal["auto", "bf16", "int8", "fp32"] = "auto"
    int8_calibration: str = ""
    compile: bool = True
    torch_threads: int = 1
    max_batch: int = 0
    pedestrian_coast_s: float = Field(default=2.0, ge=0.0, le=10.0)
    side_thread: bool = True
    int8_threads: int = 2


def load_runtime(settings: PerceptionSettings) -> tuple[PerceptionRuntime, str, str]:
    """``(runtime, model_version, source)`` for the settings. ``source`` is the checkpoint path or
    ``"untrained"``. A configured checkpoint that cannot be read raises (no silent fallback)."""
    from services.perception.inference import PerceptionRuntime
    from services.perception.int8 import DEFAULT_CALIBRATION

    kwargs: dict[str, Any] = dict(
        precision=settings.precision,
        compile=settings.compile,
        num_threads=settings.torch_threads,
        side_thread=settings.side_thread,
        int8_threads=settings.int8_threads,
    )
    untrained_asked = settings.checkpoint.strip().lower() == "none"
    path = Path(settings.checkpoint) if settings.checkpoint and not untrained_asked else DEFAULT_CHECKPOINT
    if not untrained_asked and (settings.checkpoint or path.is_file()):
        calibration = Path(settings.int8_calibration) if settings.int8_calibration else DEFAULT_CALIBRATION
        runtime = PerceptionRuntime.from_checkpoint(path, calibration=calibration, **kwargs)
        load_occupancy(runtime, settings.occupancy)
        load_pedestrians(runtime, settings.pedestrians)
        load_vehicles(runtime, settings.vehicles)
        return runtime, runtime.model_version, str(path)
    if untrained_asked:
        log.warning("%sCHECKPOINT=none: serving an UNTRAINED model, as asked", env_prefix(SERVICE))
    else:
        log.warning(
            "!!! NO PERCEPTION CHECKPOINT (%s absent, %sCHECKPOINT unset): serving an UNTRAINED model; "
            "its embeddings carry no scene information. Train one with `dgp train perception`. !!!",
            DEFAULT_CHECKPOINT,
            env_prefix(SERVICE),
        )
    if kwargs["precision"] == "int8":
        raise ValueError("precision int8 needs a checkpoint (an untrained model is not quantised)")
    return PerceptionRuntime(**kwargs), UNTRAINED_VERSION, UNTRAINED_VERSION


def load_occupancy(runtime: PerceptionRuntime, setting: str) -> None:
    """Attach the occupancy network named by ``setting`` (see :class:`PerceptionSettings`). A
    named file that is missing or unreadable raises ``ValueError``; a missing default is skipped
    with a warning (the mpc then sees no obstacles)."""
    from services.perception.occupancy import OccupancyNet

    if setting.strip().lower() == "none":
        log.info("occupancy: disabled (%sOCCUPANCY=none)", env_prefix(SERVICE))
        return
    path = Path(setting) if setting else DEFAULT_OCCUPANCY
    if not path.is_file():
        if setting:
            raise ValueError(f"occupancy network {path} does not exist")
        log.warning(
            "occupancy: no network at %s: embeddings carry no occupancy (the mpc sees no obstacles)", path
        )
        return
    net = OccupancyNet.load(path)
    runtime.attach_occupancy(net)
    log.info("occupancy: network %s from %s", net.model_version, path)


def load_vehicles(runtime: PerceptionRuntime, setting: str) -> None:
    """Attach the vehicle detector named by ``setting`` (see :class:`PerceptionSettings`). A
    named file that is missing or unreadable raises ``ValueError``; a missing default is skipped."""
    from services.perception.vehicles import VehicleNet

    net = _load_detector(VehicleNet, setting, DEFAULT_VEHICLES, "vehicle")
    if net is not None:
        runtime.attach_vehicles(net)


def load_pedestrians(runtime: PerceptionRuntime, setting: str) -> None:
    """Attach the pedestrian detector named by ``setting`` (see :class:`PerceptionSettings`). A
    named file that is missing or unreadable raises ``ValueError``; a missing default is skipped."""
    from services.perception.pedestrians import PedestrianNet

    net = _load_detector(PedestrianNet, setting, DEFAULT_PEDESTRIANS, "pedestrian")
    if net is not None:
        runtime.attach_pedestrians(net)


def _load_detector(net_cls: Any, setting: str, default: Path, what: str) -> Any:
    """The detector ``setting`` names (``none``: None; empty: ``default`` if it exists, else None;
    a path: that file, ``ValueError`` if missing), loaded with ``net_cls.load``."""
    env = f"{env_prefix(SERVICE)}{net_cls.kind.upper()}"
    if setting.strip().lower() == "none":
        log.info("%ss: detector disabled (%s=none)", what, env)
        return None
    path = Path(setting) if setting else default
    if not path.is_file():
        if setting:
            raise ValueError(f"{what} detector {path} does not exist")
        log.info("%ss: no detector at %s", what, path)
        return None
    net = net_cls.load(path)
    log.info(
        "%ss: detector %s from %s (threshold %.2f)", what, net.model_version, path, net.config.score_threshold
    )
    return net


@dataclass(frozen=True)
class Perception:
    """What perception computes for one observation: the embedding ``m`` and, with an occupancy
    head, the predicted occupancy grid in the observation's vehicle frame."""

    embedding: np.ndarray
    occupancy: OccupancyGrid | None = None


@dataclass
class Perceiver:
    """Check and embed decoded observations with one runtime (shared by every vehicle).

    Args:
        runtime: the prepared model.
        model_version: published in every ``SceneEmbedding``.
        max_batch: most observations :meth:`compute_batch` gets from the service loop.
        tracks: the pedestrian tracks per vehicle (the only state: what the detector lost is
            painted a little longer, :mod:`services.perception.pedestrian_tracks`); None: off.
    """

    runtime: PerceptionRuntime
    model_version: str
    max_batch: int = 8
    tracks: VehicleTracks | None = None

    def compute(self, msg: codec.ObservationMessage) -> Perception:
        """Embedding ``(embedding_dim,)`` float32 (and occupancy) of one decoded observation: route waypoints
        rotated into the ego's vehicle frame, the ego speed and the route's target speed, then
        :meth:`PerceptionRuntime.perceive` (a batch of one).

        Raises ``DecodeError`` (reported with the observation's header) when the image is not the
        model's ``H x W``, the route is not finite or the speeds are not finite."""
        return self.compute_batch([msg])[0]

    def compute_batch(self, msgs: Sequence[codec.ObservationMessage]) -> list[Perception]:
        """:meth:`compute` of several vehicles' observations in one forward pass of each network
        (each with its own camera; :meth:`PerceptionRuntime.perceive`, whose side networks run
        beside the embedding); equal to computing each alone up to floating-point
        reassociation in the batched kernels. Any bad input raises (the service loop then
        computes each alone, so that only that vehicle gets the error)."""
        import torch

        from services.perception.oft import CameraBatch

        prepared = [self._prepare(msg) for msg in msgs]
        images = torch.stack([torch.from_numpy(img).permute(2, 0, 1) for img, _, _ in prepared])
        waypoints = torch.from_numpy(np.stack([wp for _, wp, _ in prepared]))
        speed = torch.tensor([s[0] for _, _, s in prepared], dtype=torch.float32)
        target = torch.tensor([s[1] for _, _, s in prepared], dtype=torch.float32)
        cameras = CameraBatch.from_infos([msg.camera for msg in msgs])
        out = self.runtime.perceive(images, cameras, waypoints, speed, target)
        results = []
        for i, (msg, (_, wp, _)) in enumerate(zip(msgs, prepared, strict=True)):
            grid = None if out.occupancy is None else out.occupancy[i]
            if out.pedestrians is not None or out.vehicles is not None:
                grid = self._paint(
                    msg,
                    wp,
                    grid,
                    None if out.pedestrians is None else out.pedestrians[i],
                    None if out.vehicles is None else out.vehicles[i],
                )
            results.append(self._result(msg, out.embeddings[i], grid))
        return results

    def _paint(
        self,
        msg: codec.ObservationMessage,
        local: np.ndarray,
        probs: np.ndarray | None,
        pedestrians: np.ndarray | None,
        vehicles: np.ndarray | None,
    ) -> np.ndarray:
        """``probs`` with the detected pedestrians (:meth:`_with_pedestrians`) and vehicles
        (:func:`services.perception.vehicles.paint_vehicles`: nearest ground points placed with
        the observation's camera) painted in; either may be None (no such detector)."""
        if pedestrians is not None:
            probs = self._with_pedestrians(msg, local, probs, pedestrians)
        if vehicles is not None:
            from services.perception.pedestrians import foot_points_to_vehicle
            from services.perception.vehicles import paint_vehicles

            net = self.runtime.vehicle_net
            xy, valid = foot_points_to_vehicle(vehicles[:, :2], msg.camera)
            keep = valid & (np.hypot(xy[:, 0], xy[:, 1]) <= net.config.max_range_m)
            probs = paint_vehicles(
                probs, self.grid_spec, xy[keep], local, float(msg.route.road_half_width_m), msg.camera
            )
        return probs if probs is not None else np.zeros(self.grid_spec.shape, dtype=np.float32)

    def _with_pedestrians(
        self,
        msg: codec.ObservationMessage,
        local: np.ndarray,
        probs: np.ndarray | None,
        detections: np.ndarray,
    ) -> np.ndarray:
        """``probs (C, X, Y)`` (zeros without an occupancy network) with the detector's pedestrians
        ``detections (n, 3)`` ``[u_px, v_px, score]`` placed on the ground with the observation's
        camera and painted in (:func:`services.perception.pedestrians.paint_pedestrians`; the route
        ``local (P, 2)`` in the vehicle frame, the lane's half width from the route)."""
        from services.perception.pedestrians import foot_points_to_vehicle, paint_pedestrians

        net = self.runtime.pedestrian_net
        xy, valid = foot_points_to_vehicle(detections[:, :2], msg.camera)
        keep = valid & (np.hypot(xy[:, 0], xy[:, 1]) <= net.config.max_range_m)
        points, grow = xy[keep], None
        if self.tracks is not None:
            ego = msg.ego
            coasted = self.tracks.update(
                msg.header.vehicle_id,
                msg.header.episode_id,
                float(ego.time_s),
                (ego.x_m, ego.y_m, ego.yaw_rad),
                points,
            )
            if len(coasted):
                grow = np.concatenate(
                    [np.zeros(len(points)), self.tracks.settings.growth_mps * coasted.coasted_s]
                )
                points = np.concatenate([points, coasted.xy_m])
        return paint_pedestrians(
            probs, self.grid_spec, points, local, float(msg.route.road_half_width_m), extra_radius_m=grow
        )

    @property
    def grid_spec(self) -> OccupancySpec:
        """The occupancy grid's geometry: the occupancy network's, else perception's BEV grid."""
        net = self.runtime.occupancy_net
        return net.config.spec if net is not None else DEFAULT_SPEC

    def _prepare(self, msg: codec.ObservationMessage) -> tuple[np.ndarray, np.ndarray, tuple[float, float]]:
        """Check one observation; ``(image (H, W, 3) uint8 writable, waypoints (P, 2) float32 in
        the vehicle frame, (speed, target speed))`` (``DecodeError`` as in :meth:`compute`)."""
        from services.perception.waypoints import waypoints_to_vehicle

        cfg = self.runtime.config
        h, w = msg.image_rgb.shape[:2]
        if (h, w) != (cfg.image_height_px, cfg.image_width_px):
            raise codec.DecodeError(
                f"Observation.camera.image: {w}x{h} px, the perception model expects "
                f"{cfg.image_width_px}x{cfg.image_height_px} (WxH)"
            )
        ego = msg.ego
        wp = np.asarray(msg.route.waypoints_xy_m, dtype=np.float64)
        if wp.ndim != 2 or wp.shape[-1] != 2 or not np.isfinite(wp).all():
            raise codec.DecodeError("Observation.route: waypoints must be finite (P, 2) values")
        speeds = (float(ego.speed_mps), float(msg.target_speed_mps))
        if not np.isfinite(speeds).all():
            raise codec.DecodeError(
                f"Observation: ego.speed_mps {speeds[0]} and target_speed_mps {speeds[1]} must be finite"
            )
        local = waypoints_to_vehicle(wp, np.array([ego.x_m, ego.y_m]), ego.yaw_rad).float().numpy()
        image = np.array(msg.image_rgb)  # the decoded RGB8 view is read-only; torch wants writable
        return image, local, speeds

    def _result(self, msg: codec.ObservationMessage, m: np.ndarray, probs: np.ndarray | None) -> Perception:
        if not np.isfinite(m).all():
            raise ValueError("perception produced a non-finite embedding")
        grid = None
        if probs is not None:
            ego = msg.ego
            grid = OccupancyGrid(spec=self.grid_spec, probs=probs, pose=(ego.x_m, ego.y_m, ego.yaw_rad))
        return Perception(m, grid)

    def encode(self, msg: codec.ObservationMessage, out: Perception) -> dict[Topic, Message]:
        """``{EMBEDDING: SceneEmbedding}`` with the observation's route, ego, history, target
        speed and the predicted occupancy."""
        return {
            EMBEDDING: codec.encode_embedding(
                msg.header,
                out.embedding,
                msg.route,
                msg.ego,
                msg.history,
                model_version=self.model_version,
                occupancy=out.occupancy,
                occupancy_version=self.runtime.occupancy_version,
                target_speed_mps=msg.target_speed_mps,
            )
        }

    def warmup(self) -> None:
        """Load the image decoders, compile (if enabled) and run the model on synthetic
        default-camera frames: batched
        (``runtime.warmup``), then twice through :meth:`compute_batch`'s own path
        (:meth:`~services.perception.inference.PerceptionRuntime.perceive` of frames stacked as it
        stacks them, so the compiled graphs are specialised for the input layout the service
        feeds and the side thread is started)."""
        import torch

        codec.warm_image_decoders()
        seconds = self.runtime.warmup(iterations=3)
        cfg = self.runtime.config
        frame = np.random.default_rng(0).integers(
            0, 256, (cfg.image_height_px, cfg.image_width_px, 3), np.uint8
        )
        route = np.column_stack([np.arange(20) * 2.0, np.zeros(20)])
        one = torch.stack([torch.from_numpy(frame).permute(2, 0, 1)])  # as compute_batch stacks it
        route_one = torch.from_numpy(route[None].astype(np.float32))
        for _ in range(2):
            self.runtime.perceive(
                one, self.runtime.default_camera(), route_one, torch.tensor([5.0]), torch.tensor([9.0])
            )
        if self.max_batch > 1:
            # a second batch size makes torch.compile build its dynamic-batch graph now, not at the
            # first two vehicles (the batch-1 graph stays cached beside it)
            frames = torch.cat([one, one])
            routes = torch.from_numpy(np.stack([route, route]).astype(np.float32))
            speeds = torch.tensor([5.0, 5.0])
            self.runtime.perceive(frames, self.runtime.default_camera(), routes, speeds, speeds + 4)
        info = self.runtime.describe()
        log.info(
            "perception warm-up: 3 embeddings in %.2f s; now precision %s, compiled %s%s",
            seconds,
            info["precision"],
            info["compiled"],
            f" (fell back: {info['fallback_reason']})" if info["fallback_reason"] else "",
        )


def build_spec(perceiver: Perceiver) -> ServiceSpec:
    """The perception :class:`~services.runtime.loop.ServiceSpec` (OBS -> EMBEDDING, RPC -> SceneEmbedding)."""
    return ServiceSpec(
        name=SERVICE,
        input=OBS,
        outputs=(EMBEDDING,),
        decode=codec.decode_observation,
        compute=perceiver.compute,
        encode=perceiver.encode,
        warmup=perceiver.warmup,
        compute_batch=perceiver.compute_batch if perceiver.max_batch > 1 else None,
        max_batch=max(perceiver.max_batch, 1),
    )


def main(argv: list[str] | None = None) -> int:
    """Run the perception service until SIGINT/SIGTERM; returns the exit status."""
    settings = settings_from_args(SERVICE, PerceptionSettings, _parser().parse_args(argv))
    if settings is None:
        return 2
    problem = _settings_problem(settings)
    if problem is not None:
        print(problem, file=sys.stderr)
        return 2
    configure_logging(settings)
    try:
        runtime, version, source = load_runtime(settings)
    except (OSError, ValueError) as exc:
        log.error("cannot load the perception checkpoint: %s", exc)
        return 2
    _log_start(settings, runtime, version, source)
    max_batch = settings.max_batch or (1 if runtime.compiled else 8)
    log.info("perception: up to %d vehicle(s) per forward pass", max_batch)
    return run_service(build_spec(Perceiver(runtime, version, max_batch, vehicle_tracks(settings))), settings)


def vehicle_tracks(settings: PerceptionSettings) -> VehicleTracks | None:
    """The pedestrian tracks the settings ask for (None with ``pedestrian_coast_s = 0``)."""
    from services.perception.pedestrian_tracks import TrackSettings, VehicleTracks

    if settings.pedestrian_coast_s <= 0.0:
        return None
    return VehicleTracks(TrackSettings(coast_s=settings.pedestrian_coast_s))


def _parser() -> argparse.ArgumentParser:
    """The ``dgp serve perception`` argument parser (the shared service options, the model's settings)."""
    parser = service_parser(
        SERVICE,
        "The perception service. Subscribes to dgp/v1/<vehicle>/obs, embeds the front camera\n"
        "image and the route (vehicle frame) into m in R^256, publishes dgp/v1/<vehicle>/embedding\n"
        "(same sequence number, with the route, ego state and history), serves request/reply on\n"
        "dgp/v1/rpc/perception (Observation -> SceneEmbedding), reports bad input on\n"
        "dgp/v1/<vehicle>/error/perception and declares dgp/v1/alive/perception/<instance> once\n"
        "warmed up.",
        extra_env=(
            (
                "CHECKPOINT",
                f"model checkpoint (default {DEFAULT_CHECKPOINT} if present, else untrained; none = untrained)",
            ),
            ("PRECISION", "auto | bf16 | int8 | fp32 (default auto: bf16 where the CPU has it, else int8)"),
            ("INT8_CALIBRATION", "int8 calibration frames (default models/perception.calibration.npz)"),
            ("COMPILE", "1 | 0: torch.compile the model (default 1)"),
            ("TORCH_THREADS", "torch intra-op threads (default 1)"),
            ("INT8_THREADS", "ONNX Runtime threads of the int8 stages (default 2)"),
            ("SIDE_THREAD", "1 | 0: occupancy and detectors in a thread beside the embedding (default 1)"),
            ("MAX_BATCH", "most vehicles per forward pass (default 0: 8, or 1 on a compiled path)"),
            ("OCCUPANCY", f"occupancy network (default {DEFAULT_OCCUPANCY} if present; none = off)"),
            ("PEDESTRIANS", f"pedestrian detector (default {DEFAULT_PEDESTRIANS} if present; none = off)"),
            ("VEHICLES", f"vehicle detector (default {DEFAULT_VEHICLES} if present; none = off)"),
        ),
    )
    parser.add_argument("--checkpoint", help="model checkpoint (safetensors)")
    parser.add_argument("--precision", choices=("auto", "bf16", "int8", "fp32"), help="inference precision")
    parser.add_argument(
        "--compile", action=argparse.BooleanOptionalAction, default=None, help="torch.compile the model"
    )
    parser.add_argument(
        "--torch-threads", "--threads", dest="torch_threads", type=int, help="torch intra-op threads"
    )
    parser.add_argument("--occupancy", help="occupancy network checkpoint (safetensors), or none")
    parser.add_argument("--pedestrians", help="pedestrian detector checkpoint (safetensors), or none")
    return parser


def _settings_problem(settings: PerceptionSettings) -> str | None:
    """Why the settings cannot be served (the renamed ``THREADS`` variable set, bad thread or batch
    counts), as the message for stderr; None when they can."""
    if os.environ.get(f"{env_prefix(SERVICE)}THREADS") is not None:
        return (
            f"dgp serve perception: {env_prefix(SERVICE)}THREADS was renamed {env_prefix(SERVICE)}TORCH_THREADS "
            "(the goal-flow and cil services' name); set that instead"
        )
    if settings.torch_threads < 1 or settings.max_batch < 0 or settings.int8_threads < 1:
        return (
            "dgp serve perception: bad settings: torch_threads and int8_threads must be >= 1 and "
            f"max_batch >= 0, got {settings.torch_threads}, {settings.int8_threads} and {settings.max_batch}"
        )
    return None


def _compile_note(runtime: PerceptionRuntime, settings: PerceptionSettings) -> str:
    """How the model runs, for the start-up log: int8 ONNX models, compiled, or why not compiled."""
    if runtime.precision == "int8":
        return f"int8 ONNX Runtime models in {runtime.int8_models} ({runtime.int8_threads} thread(s))"
    if runtime.compiled:
        return "compiled (torch.compile, Inductor)"
    if settings.compile:
        return f"NOT compiled (fell back: {runtime.fallback_reason})"
    return f"NOT compiled ({env_prefix(SERVICE)}COMPILE=0)"


def _log_start(settings: PerceptionSettings, runtime: PerceptionRuntime, version: str, source: str) -> None:
    """Log the model (version, source, precision, compilation, threads, image size) and the bus settings."""
    info = runtime.describe()
    log.info(
        "perception starting: model %s from %s, precision %s (%s), %s, %d thread(s), image %s; "
        "connect %s, vehicle %r, instance %r, metrics port %d",
        version,
        source,
        info["precision"],
        info["precision_reason"],
        _compile_note(runtime, settings),
        info["threads"],
        info["image"],
        ",".join(settings.zenoh_connect),
        settings.vehicle,
        settings.instance_id,
        settings.metrics_port,
    )


if __name__ == "__main__":
    sys.exit(main())
