"""Benchmark: perception embedding latency, one 144x256 frame -> m in R^256 (batch 1, CPU).

Times :meth:`~services.perception.inference.PerceptionRuntime.embed` end to end (route
rasterisation, ResNet-18 front end + attention + height-collapse weights, OFT, BEV encoder) on
an **untrained** model with the default :class:`~services.perception.model.PerceptionConfig`
(or ``--checkpoint``; the cost does not depend on the weights' values), after a warm-up that
compiles the graphs and builds the camera's OFT plan. Each timed call gets a different frame
from a pool of 8 random images; the stages are also timed on their own. The machine's load
average is recorded: on a shared 2-core machine a busy neighbour makes 2-thread timings much
worse than the code: with GNU OpenMP's default active waiting, 2 threads next to a busy
process can take ~400 ms a call; ``OMP_WAIT_POLICY=PASSIVE`` (set before torch is imported)
avoids that, and its value is recorded.

With ``--occupancy`` (default: the shipped network when ``--checkpoint`` is given) the attached
occupancy network is timed too (``occupancy_p50_ms``) and ``service_p50_ms`` is what the service
computes per observation (``PerceptionRuntime.perceive`` with the side networks in their own
thread, as served; ``service_sequential_p50_ms`` the same one after the other, in the same
run: embedding + occupancy, + the pedestrian detector's forward pass and
decoding when one is attached: ``--pedestrians``, default the shipped detector with
``--checkpoint``, timed alone as ``pedestrians_p50_ms``; and the vehicle detector's,
``--vehicles``, the same way: ``detectors_p50_ms`` times what the service runs, the attached
detectors in one pass when there are two; placing and painting its detections, a
few numpy calls, is in ``dgp bench pipeline``'s figures, not here). ``--reference fp32`` also measures the
compiled float32 path in the same run and reports the speed-up of the chosen path over it.

Usage: ``python -m bench.perception [--json PATH] [--precision auto|bf16|int8|fp32]
[--reference fp32] [--repeats 200] [--warmup 20] [--threads 2] [--no-compile] [--checkpoint PATH]
[--occupancy PATH|none] [--pedestrians PATH|none] [--vehicles PATH|none] [--calibration PATH]`` (also ``dgp bench perception``). With several
thread counts (``--threads 1,2``) each is measured and the fastest is reported at the top level.
Budget (docs/design.md §3): p50 <= 12 ms.
"""

from __future__ import annotations

import argparse
import os
import platform
import sys
import time
from pathlib import Path
from typing import TYPE_CHECKING, Any

from bench.timing import parse_threads, time_calls, write_report
from services.core.paths import MODELS_DIR

if TYPE_CHECKING:
    import torch

    from services.perception.inference import PerceptionRuntime
    from services.perception.model import PerceptionConfig
    from services.perception.oft import CameraBatch

__all__ = ["main"]

BUDGET_P50_MS = 12.0
_POOL = 8


def _make_runtime(
    precision: str,
    threads: int,
    compile_: bool,
    checkpoint: Path | None,
    occupancy: Path | None,
    calibration: Path | None,
    pedestrians: Path | None = None,
    vehicles: Path | None = None,
    int8_threads: int = 0,
) -> PerceptionRuntime:
    """The runtime to time: ``threads`` torch threads (and ``int8_threads`` ONNX Runtime threads
    on the int8 path; 0: ``threads``), seeded, untrained or ``checkpoint``'s model."""
    import torch

    from services.perception.inference import PerceptionRuntime
    from services.perception.model import PerceptionNet
    from services.perception.occupancy import OccupancyNet

    torch.set_num_threads(threads)
    torch.manual_seed(0)
    model = PerceptionNet.load(checkpoint) if checkpoint is not None else PerceptionNet()
    runtime = PerceptionRuntime(
        model,
        precision=precision,
        compile=compile_,
        calibration=calibration,
        int8_threads=int8_threads or threads,
    )
    if occupancy is not None:
        runtime.attach_occupancy(OccupancyNet.load(occupancy))
    if pedestrians is not None:
        from services.perception.pedestrians import PedestrianNet

        runtime.attach_pedestrians(PedestrianNet.load(pedestrians).eval())
    if vehicles is not None:
        from services.perception.vehicles import VehicleNet

        runtime.attach_vehicles(VehicleNet.load(vehicles).eval())
    return runtime


def _inputs(cfg: PerceptionConfig) -> tuple[torch.Tensor, torch.Tensor]:
    """The pool of random uint8 frames ``(_POOL, 1, 3, H, W)`` and a straight 20-point route [m]."""
    import torch

    gen = torch.Generator().manual_seed(1)
    images = torch.randint(
        0, 256, (_POOL, 1, 3, cfg.image_height_px, cfg.image_width_px), dtype=torch.uint8, generator=gen
    )
    route = torch.stack([torch.arange(20, dtype=torch.float32) * 2.0, torch.zeros(20)], dim=-1)[None]
    return images, route


def _time_stages(
    runtime: PerceptionRuntime,
    images: torch.Tensor,
    camera: CameraBatch,
    route: torch.Tensor,
    repeats: int,
    warmup: int,
) -> tuple[dict[str, float], torch.Tensor]:
    """The p50 of each stage on its own [ms] (front, OFT, route, head, occupancy) and the front's layers."""
    import torch

    stages: dict[str, float] = {}
    with torch.inference_mode():
        with runtime._autocast():
            layers = runtime._front(images[0])
        bev = runtime.model.bev_features(layers, camera)
        grid = runtime.model.route_grid(route)
        state = runtime.model.state_vector(route, runtime.model.ego_vector(5.0, 9.0, 1))
        n, w = max(repeats // 2, 20), max(warmup // 2, 3)

        def front(i: int) -> object:
            with runtime._autocast():
                return runtime._front(images[i % _POOL])

        def head(i: int) -> object:
            with runtime._autocast():
                return runtime._head(bev, grid, state)

        stages["front_p50_ms"] = time_calls(front, n, w)["p50_ms"]
        stages["oft_p50_ms"] = time_calls(lambda i: runtime.model.bev_features(layers, camera), n, w)[
            "p50_ms"
        ]
        stages["route_p50_ms"] = time_calls(lambda i: runtime.model.route_grid(route), n, w)["p50_ms"]
        stages["head_p50_ms"] = time_calls(head, n, w)["p50_ms"]
        if runtime.occupancy_net is not None:
            occ = runtime.occupancy_net
            stages["occupancy_p50_ms"] = time_calls(lambda i: occ(images[i % _POOL], camera), n, w)["p50_ms"]
    if runtime.pedestrian_net is not None:
        detect = runtime.detect_pedestrians
        stages["pedestrians_p50_ms"] = time_calls(lambda i: detect(images[i % _POOL]), n, w)["p50_ms"]
    if runtime.pedestrian_net is not None or runtime.vehicle_net is not None:
        both = runtime.detect  # what the service runs: the attached detectors, in one pass when two
        stages["detectors_p50_ms"] = time_calls(lambda i: both(images[i % _POOL]), n, w)["p50_ms"]
    return stages, layers


def _time_service(
    runtime: PerceptionRuntime,
    images: torch.Tensor,
    camera: CameraBatch,
    route: torch.Tensor,
    repeats: int,
    warmup: int,
) -> dict[str, float]:
    """p50/p99 [ms] of what the service computes per observation
    (:meth:`PerceptionRuntime.perceive`: embedding, occupancy, detections), with the side
    networks in their own thread as the service runs them, and one after the other in the same
    run (``service_sequential_*``) for the ratio."""

    def service_call(i: int) -> object:
        return runtime.perceive(images[i % _POOL], camera, route, 5.0, 9.0)

    side = runtime.side_thread
    try:
        runtime.side_thread = True
        concurrent = time_calls(service_call, repeats, warmup)
        runtime.side_thread = False
        sequential = time_calls(service_call, repeats, warmup)
    finally:
        runtime.side_thread = side
    return {
        "service_p50_ms": concurrent["p50_ms"],
        "service_p99_ms": concurrent["p99_ms"],
        "service_sequential_p50_ms": sequential["p50_ms"],
        "service_sequential_p99_ms": sequential["p99_ms"],
    }


def _measure(
    precision: str,
    threads: int,
    compile_: bool,
    repeats: int,
    warmup: int,
    checkpoint: Path | None,
    occupancy: Path | None = None,
    calibration: Path | None = None,
    pedestrians: Path | None = None,
    vehicles: Path | None = None,
    int8_threads: int = 0,
) -> dict[str, Any]:
    """One run at ``precision`` with ``threads`` threads: end-to-end and per-stage timings [ms]."""
    runtime = _make_runtime(
        precision, threads, compile_, checkpoint, occupancy, calibration, pedestrians, vehicles, int8_threads
    )
    cfg = runtime.config
    camera = runtime.default_camera()
    images, route = _inputs(cfg)
    t0 = time.perf_counter()
    runtime.warmup(iterations=3, camera=camera)
    warmup_s = time.perf_counter() - t0

    full = time_calls(lambda i: runtime.embed(images[i % _POOL], camera, route, 5.0, 9.0), repeats, warmup)
    stages, layers = _time_stages(runtime, images, camera, route, repeats, warmup)
    if runtime.occupancy_net is not None or runtime.pedestrian_net is not None:
        stages.update(_time_service(runtime, images, camera, route, repeats, warmup))
    plan = runtime.model.oft.plan(camera, tuple(layers.shape[-2:]))
    info = runtime.describe()
    return {
        **{key: full[key] for key in ("p50_ms", "p90_ms", "p99_ms", "mean_ms")},
        **stages,
        "precision": runtime.precision,
        "precision_reason": runtime.precision_reason,
        "compiled": runtime.compiled,
        "fallback_reason": runtime.fallback_reason,
        "int8_models": info["int8_models"],
        "threads": threads,
        "int8_threads": info["int8_threads"],
        "image": info["image"],
        "warmup_s": warmup_s,
        "visible_voxels": int(plan.visible.sum()),
        "oft_lookups": int(plan.indices.numel()),
        "load_average_1min": os.getloadavg()[0],
        "model_version": info["model_version"],
        "pedestrians_version": getattr(runtime.pedestrian_net, "model_version", None),
        "vehicles_version": getattr(runtime.vehicle_net, "model_version", None),
    }


def _parser() -> argparse.ArgumentParser:
    """The command line of ``dgp bench perception``."""
    parser = argparse.ArgumentParser(prog="dgp bench perception", description=__doc__.split("\n\n")[0])
    parser.add_argument("--json", type=Path, default=None, help="write the results as JSON to this path")
    parser.add_argument(
        "--precision",
        choices=("auto", "bf16", "int8", "fp32"),
        default="auto",
        help="inference precision (default auto: bf16 with AMX, else int8 (AVX2/VNNI), else bf16 with AVX512-BF16, else fp32)",
    )
    parser.add_argument(
        "--reference",
        choices=("none", "bf16", "int8", "fp32"),
        default="none",
        help="also measure this path in the same run and report the speed-up over it (default none)",
    )
    parser.add_argument(
        "--occupancy",
        default="",
        help="occupancy network to time with it, or none (default: models/occupancy.safetensors with --checkpoint)",
    )
    parser.add_argument(
        "--pedestrians",
        default="",
        help="pedestrian detector to time with it, or none (default: models/pedestrians.safetensors with --checkpoint, when it exists)",
    )
    parser.add_argument(
        "--vehicles",
        default="",
        help="vehicle detector to time with it (in one pass with the pedestrian detector when both are attached), or none (default: models/vehicles.safetensors with --checkpoint, when it exists)",
    )
    parser.add_argument(
        "--calibration",
        type=Path,
        default=None,
        help="int8 calibration frames (default models/perception.calibration.npz)",
    )
    parser.add_argument("--repeats", type=int, default=200, help="timed calls (default 200)")
    parser.add_argument("--warmup", type=int, default=20, help="untimed calls after compilation (default 20)")
    parser.add_argument(
        "--threads", type=parse_threads, default=[2], help="torch threads, e.g. 2 or 1,2 (default 2)"
    )
    parser.add_argument(
        "--int8-threads",
        type=int,
        default=0,
        help="ONNX Runtime threads of the int8 stages (default 0: as --threads; the service runs 2 "
        "beside 1 torch thread: --threads 1 --int8-threads 2)",
    )
    parser.add_argument("--no-compile", action="store_true", help="eager mode (no torch.compile)")
    parser.add_argument(
        "--checkpoint", type=Path, default=None, help="safetensors checkpoint (default: untrained)"
    )
    return parser


def _attached_path(option: str, checkpoint: Path | None, shipped_name: str) -> Path | None:
    """The network ``--occupancy`` / ``--pedestrians`` names: none, a path, or the shipped
    ``models/<shipped_name>`` with ``--checkpoint`` (when it exists)."""
    if option.strip().lower() == "none":
        return None
    if option:
        return Path(option)
    shipped = MODELS_DIR / shipped_name
    return shipped if checkpoint is not None and shipped.is_file() else None


def _measure_threads(
    args: argparse.Namespace,
    precision: str,
    occupancy: Path | None,
    calibration: Path,
    pedestrians: Path | None = None,
    vehicles: Path | None = None,
) -> list[dict[str, Any]]:
    """One :func:`_measure` run at ``precision`` for each ``--threads`` count."""
    return [
        _measure(
            precision,
            t,
            not args.no_compile,
            args.repeats,
            args.warmup,
            args.checkpoint,
            occupancy,
            calibration,
            pedestrians,
            vehicles,
            args.int8_threads,
        )
        for t in args.threads
    ]


def _print_run(r: dict[str, Any]) -> None:
    """Print one run's summary line (timings in ms)."""
    occ = f", occupancy {r['occupancy_p50_ms']:.2f}" if "occupancy_p50_ms" in r else ""
    occ += f", pedestrians {r['pedestrians_p50_ms']:.2f}" if "pedestrians_p50_ms" in r else ""
    occ += f", detectors {r['detectors_p50_ms']:.2f}" if "detectors_p50_ms" in r else ""
    svc = ""
    if "service_p50_ms" in r:
        svc = (
            f"; as the service computes it p50 {r['service_p50_ms']:.2f} ms, side networks in their own "
            f"thread (one after the other {r['service_sequential_p50_ms']:.2f} ms)"
        )
    print(
        f"precision={r['precision']} compiled={r['compiled']} threads={r['threads']}: p50 {r['p50_ms']:.2f} ms, "
        f"p99 {r['p99_ms']:.2f} ms (front {r['front_p50_ms']:.2f}, oft {r['oft_p50_ms']:.2f}, route "
        f"{r['route_p50_ms']:.2f}, head {r['head_p50_ms']:.2f}{occ}{svc}; load avg "
        f"{r['load_average_1min']:.2f})",
        flush=True,
    )


def _comparison(
    reference: str, runs: list[dict[str, Any]], reference_runs: list[dict[str, Any]]
) -> dict[str, Any]:
    """The report's reference block (p50 speed-up by threads), printed; empty without reference runs."""
    if not reference_runs:
        return {}
    same = {r["threads"]: r for r in reference_runs}
    comparison = {
        "reference": reference,
        "reference_runs": reference_runs,
        "speedup_vs_reference_by_threads": {
            str(r["threads"]): round(same[r["threads"]]["p50_ms"] / r["p50_ms"], 3) for r in runs
        },
    }
    print(
        f"speed-up over {reference} (p50 ratio, by threads): {comparison['speedup_vs_reference_by_threads']}"
    )
    return comparison


def _machine_info() -> dict[str, Any]:
    """The report's ``machine`` block: CPU model and capabilities, Python, OpenMP wait policy."""
    import torch

    from services.perception.cpu import cpu_model
    from services.perception.inference import cpu_bf16_support
    from services.perception.int8 import cpu_int8_support

    return {
        "cpu_model": cpu_model() or platform.processor() or platform.machine(),
        "bf16": cpu_bf16_support()[1],
        "int8": cpu_int8_support()[1],
        "python": platform.python_version(),
        "processor": platform.processor() or platform.machine(),
        "cpu_count": os.cpu_count(),
        "cpu_capability": str(torch.backends.cpu.get_cpu_capability()),
        "omp_wait_policy": os.environ.get("OMP_WAIT_POLICY", "(unset)"),
    }


def _report(
    args: argparse.Namespace,
    best: dict[str, Any],
    runs: list[dict[str, Any]],
    comparison: dict[str, Any],
    torch_version: str,
) -> dict[str, Any]:
    """The JSON report: the fastest run at the top level, then every run and the machine."""
    return {
        "p50_ms": best["p50_ms"],
        "p99_ms": best["p99_ms"],
        "precision": best["precision"],
        "image": best["image"],
        "compiled": best["compiled"],
        "threads": best["threads"],
        "batch": 1,
        "torch": torch_version,
        "model": str(args.checkpoint) if args.checkpoint else "untrained, default PerceptionConfig",
        "budget_p50_ms": BUDGET_P50_MS,
        "within_budget": best["p50_ms"] <= BUDGET_P50_MS,
        "repeats": args.repeats,
        "warmup": args.warmup,
        "service_p50_ms": best.get("service_p50_ms"),
        "service_sequential_p50_ms": best.get("service_sequential_p50_ms"),
        "precision_reason": best["precision_reason"],
        "runs": runs,
        **comparison,
        "machine": _machine_info(),
    }


def main(argv: list[str] | None = None) -> int:
    """CLI entry point (``dgp bench perception``); returns the process exit status."""
    parser = _parser()
    args = parser.parse_args(argv)
    if args.repeats < 1 or args.warmup < 0:
        parser.error("--repeats must be >= 1 and --warmup >= 0")

    import torch

    from services.perception.int8 import DEFAULT_CALIBRATION

    calibration = args.calibration if args.calibration is not None else DEFAULT_CALIBRATION
    occupancy = _attached_path(args.occupancy, args.checkpoint, "occupancy.safetensors")
    pedestrians = _attached_path(args.pedestrians, args.checkpoint, "pedestrians.safetensors")
    vehicles = _attached_path(args.vehicles, args.checkpoint, "vehicles.safetensors")
    previous = torch.get_num_threads()
    try:
        runs = _measure_threads(args, args.precision, occupancy, calibration, pedestrians, vehicles)
        reference_runs = (
            _measure_threads(args, args.reference, occupancy, calibration, pedestrians, vehicles)
            if args.reference != "none"
            else []
        )
    finally:
        torch.set_num_threads(previous)
    for r in runs + reference_runs:
        _print_run(r)
    best = min(runs, key=lambda r: r["p50_ms"])
    comparison = _comparison(args.reference, runs, reference_runs)
    write_report(_report(args, best, runs, comparison, torch.__version__), args.json)
    return 0


if __name__ == "__main__":
    sys.exit(main())
