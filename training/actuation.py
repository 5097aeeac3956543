r"""``dgp train actuation``: fit the learned actuation map on demonstrations (docs/design.md §1.3).

One readable file, CleanRL style: the arguments are the :class:`Args` dataclass (argparse flags
of the same names), recorded in the metrics file.

**What is fitted.** The five parameters ``theta`` of :class:`services.core.actuation.ActuationParams`
(throttle gain ``g_t`` [m/s^2], brake gain ``g_b`` [m/s^2], max steer ``delta_max`` [rad], drag
``c_d`` [1/m], rolling resistance ``c_r`` [m/s^2]) of the map normalised -> physical command

.. math::
    a = g_t\,throttle - g_b\,brake - c_d v^2 - c_r [v > 0.01], \qquad \delta = \delta_{max}\,steer,

so that the planner's model — the kinematic bicycle of :mod:`services.core.bicycle` (explicit
Euler, wheelbase ``L`` = 2.7 m, ``dt`` from the manifest) driven by
``ActuationMap(theta).to_physical_array(command, v)`` with the speed stopped at zero — reproduces
the recorded motion. The planner plans in ``[a, delta]`` and maps its first action back through
the same map, so this is the quantity that matters to it.

**Data.** A ``dgp collect`` folder (:mod:`clients.harness.dataset`, episodes read without images),
split **by episode** into training and held-out sets (:func:`split_episodes`). The command used is
``applied_controls``: what was actually sent to the vehicle (the expert's command plus the
collection's action noise). The clean ``expert_controls`` labels are *not* what moved the car; fitting
on them (``--controls expert``, for comparison only) biases every gain towards explaining the
noise-driven motion by the clean command.

**Objective.** Windows of ``H = --horizon`` steps (default 20 = 1 s) start at every
``--stride``-th recorded state ``s_t``. From ``s_t`` the model is rolled out open loop under the
recorded commands ``c_t .. c_{t+H-1}`` to predictions ``\hat s_{t+1} .. \hat s_{t+H}``;
the residuals are

.. math::
    r = \frac{1}{\sqrt{W H}} \big[w_p (\hat x - x),\ w_p (\hat y - y),\ w_v (\hat v - v),\
        w_\psi\,\mathrm{wrap}(\hat\psi - \psi)\big]

over all ``W`` windows and ``H`` steps, with weights ``w_p`` = ``--position-weight`` [1/m]
(default 1), ``w_v`` = ``--speed-weight`` [s/m] (default 1), ``w_psi`` = ``--yaw-weight``
[1/rad] (default 5: 0.2 rad of heading costs as much as 1 m of position). ``0.5 |r|^2`` is
minimised by :func:`scipy.optimize.least_squares` (trust-region reflective, 2-point finite
differences; the optimiser works on ``theta / scale`` with ``scale`` = (1, 1, 0.1, 1e-4, 0.1) so
every coordinate is of order one) inside the bounds :data:`LOWER` .. :data:`UPPER` (gains strictly
positive, resistances non-negative). All windows are simulated at once, vectorised in numpy.

**What it cannot capture.** The simulated vehicle's actuation is richer than this map: a
throttle curve and speed-dependent drive force, a brake dead zone and first-order lags on
acceleration and steering (``clients/sim/vehicle.py``); the map has none of them, and the lag
states at the start of a window are not observed. The fit finds the *static, lag-free*
parameters that best explain the 1 s motion; what remains is in the held-out figures.

**Outputs.** ``--out`` (default ``models/actuation.json``, written with :meth:`ActuationMap.save`;
its ``source`` names the data set, the date and the held-out figures) and
``<stem>.metrics.json``: the held-out (and training) open-loop rollout errors over the horizon
— ``position_rmse_m`` (Euclidean), ``speed_rmse_mps``, ``yaw_rmse_rad`` over every step, and
``final_*`` at the last step — for the **fitted** map, the shipped **default** map
(``models/actuation_default.json``) and the starting point (``--init``) side by side, with the
parameters, the fit's cost and the run's arguments. The mpc service uses ``models/actuation.json``
when it exists (``DGP_MPC_ACTUATION`` overrides).

Example::

    OMP_NUM_THREADS=1 dgp train actuation --data data/town01
"""

from __future__ import annotations

import dataclasses
import datetime
import sys
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from services.core.constants import STEP_S, WHEELBASE_M
from training.artefacts import write_json
from training.cli import dataclass_parser

__all__ = [
    "Args",
    "CONTROL_KEYS",
    "LOWER",
    "PARAM_NAMES",
    "UPPER",
    "Windows",
    "fit",
    "load_windows",
    "main",
    "make_windows",
    "metrics_path",
    "parse_args",
    "rollout_errors",
    "simulate",
    "train",
]

PARAM_NAMES = ("throttle_gain_mps2", "brake_gain_mps2", "max_steer_rad", "drag_per_m", "rolling_mps2")
"""The fitted fields of :class:`~services.core.actuation.ActuationParams`, in vector order."""
LOWER = (0.1, 0.1, 0.01, 0.0, 0.0)
"""Lower bounds of the fit, per :data:`PARAM_NAMES` (gains strictly positive)."""
UPPER = (30.0, 40.0, 1.5, 0.02, 3.0)
"""Upper bounds of the fit, per :data:`PARAM_NAMES`."""
_SCALE = np.array([1.0, 1.0, 0.1, 1e-4, 0.1])
CONTROL_KEYS = {"applied": "applied_controls", "expert": "expert_controls"}
"""``--controls`` -> the episode array holding ``[throttle, brake, steer]``."""


@dataclass
class Args:
    """Arguments of ``dgp train actuation`` (each is a ``--flag`` of the same name, ``_`` -> ``-``)."""

    data: str = "data/town01"
    """data set folder written by ``dgp collect`` (read without images)"""
    out: str = "models/actuation.json"
    """fitted parameters (JSON); the metrics go to <stem>.metrics.json beside it"""
    init: str = ""
    """parameters to start from (JSON; default: the shipped models/actuation_default.json)"""
    controls: str = "applied"
    """``applied`` (the command sent to the vehicle, noise included) or ``expert`` (clean labels: biased)"""
    horizon: int = 20
    """open-loop rollout window, steps of dt (20 x 0.05 s = 1 s)"""
    stride: int = 5
    """a training window starts at every stride-th step"""
    eval_stride: int = 1
    """a held-out window starts at every eval-stride-th step"""
    max_windows: int = 20000
    """at most this many training windows (random subset; 0 = all)"""
    holdout_fraction: float = 0.2
    """share of episodes held out"""
    split_seed: int = 0
    """seed of the episode split"""
    position_weight: float = 1.0
    """residual weight of the x and y errors [1/m]"""
    speed_weight: float = 1.0
    """residual weight of the speed error [s/m]"""
    yaw_weight: float = 5.0
    """residual weight of the yaw error [1/rad]"""
    wheelbase_m: float = WHEELBASE_M
    """bicycle wheelbase L [m] (the planner's)"""
    loss: str = "linear"
    """least_squares loss: linear, soft_l1, huber or cauchy"""
    max_nfev: int = 200
    """at most this many residual evaluations"""
    seed: int = 0
    """seed of the training-window subset"""
    quiet: bool = False
    """no progress output"""


def parse_args(argv: list[str] | None = None) -> Args:
    """:class:`Args` from the command line (one flag per field, help from the field docs)."""
    parser = dataclass_parser(
        Args,
        "dgp train actuation",
        "Fit the actuation map (normalised throttle/brake/steer -> accel, steering angle) on expert "
        "demonstrations by minimising the kinematic bicycle's open-loop rollout error.",
    )
    args = Args(**vars(parser.parse_args(argv)))
    if args.controls not in CONTROL_KEYS:
        parser.error(f"--controls must be applied or expert, got {args.controls!r}")
    if args.loss not in ("linear", "soft_l1", "huber", "cauchy"):
        parser.error(f"--loss must be linear, soft_l1, huber or cauchy, got {args.loss!r}")
    if min(args.horizon, args.stride, args.eval_stride, args.max_nfev) < 1 or args.max_windows < 0:
        parser.error("--horizon, --stride, --eval-stride and --max-nfev must be >= 1, --max-windows >= 0")
    weights = (args.position_weight, args.speed_weight, args.yaw_weight)
    if not all(np.isfinite(w) and w >= 0.0 for w in weights) or sum(weights) == 0.0:
        parser.error("--position-weight, --speed-weight, --yaw-weight must be >= 0, not all zero")
    if not (0.0 < args.holdout_fraction < 1.0):
        parser.error(f"--holdout-fraction must be in (0, 1), got {args.holdout_fraction}")
    if not (np.isfinite(args.wheelbase_m) and args.wheelbase_m > 0.0):
        parser.error(f"--wheelbase-m must be > 0, got {args.wheelbase_m}")
    return args


def metrics_path(out: str | Path) -> Path:
    """``<stem>.metrics.json`` beside the parameters file ``out``."""
    p = Path(out)
    return p.with_name(f"{p.stem}.metrics.json")


# ----------------------------------------------------------------------------- data


@dataclass(frozen=True)
class Windows:
    """Open-loop rollout windows, ``W`` of them, ``H`` steps each.

    Attributes:
        x0: ``(W, 4)`` recorded state ``[x_m, y_m, speed_mps, yaw_rad]`` at each window's start ``t``.
        controls: ``(W, H, 3)`` recorded commands ``[throttle, brake, steer]`` at ``t .. t + H - 1``.
        targets: ``(W, H, 4)`` recorded states at ``t + 1 .. t + H``.
        dt_s: step length [s].
    """

    x0: np.ndarray
    controls: np.ndarray
    targets: np.ndarray
    dt_s: float

    def __len__(self) -> int:
        return int(self.x0.shape[0])

    @property
    def horizon(self) -> int:
        """Steps per window."""
        return int(self.controls.shape[1])

    def subset(self, index: np.ndarray) -> Windows:
        """The windows at ``index``."""
        return Windows(self.x0[index], self.controls[index], self.targets[index], self.dt_s)


def make_windows(
    states: np.ndarray, controls: np.ndarray, horizon: int, stride: int = 1, dt_s: float = STEP_S
) -> Windows:
    """Windows of one episode: command ``controls[t]`` moves ``states[t]`` to ``states[t + 1]``.

    Args:
        states: ``(T, 4)`` ``[x_m, y_m, speed_mps, yaw_rad]``.
        controls: ``(T, 3)`` ``[throttle, brake, steer]`` applied at each step.
        horizon: ``H`` steps per window.
        stride: a window starts at ``t = 0, stride, 2 stride, ... <= T - 1 - H``.
        dt_s: step length [s].

    Windows containing a non-finite value are dropped; an episode shorter than ``H + 1`` steps
    gives none.
    """
    s = np.asarray(states, dtype=np.float64)
    c = np.asarray(controls, dtype=np.float64)
    if s.ndim != 2 or s.shape[1] != 4 or c.shape != (s.shape[0], 3):
        raise ValueError(f"states must be (T, 4) and controls (T, 3), got {s.shape} and {c.shape}")
    starts = np.arange(0, s.shape[0] - horizon, stride)
    idx = starts[:, None] + np.arange(horizon)[None, :]
    x0, u, target = s[starts], c[idx], s[idx + 1]
    ok = np.isfinite(x0).all(1) & np.isfinite(u).all((1, 2)) & np.isfinite(target).all((1, 2))
    return Windows(x0[ok], u[ok], target[ok], float(dt_s))


def load_windows(
    root: str | Path, names: list[str], horizon: int, stride: int, controls: str = "applied"
) -> Windows:
    """Windows (:func:`make_windows`) of the episodes ``names`` of a data set, concatenated.

    ``controls`` picks the command array (:data:`CONTROL_KEYS`); every episode must have the same
    ``dt_s`` (from the manifest). ValueError if the array is missing or the steps differ.
    """
    from clients.harness.dataset import load_episode, read_manifest

    key = CONTROL_KEYS[controls]
    entries = {e["name"]: e for e in read_manifest(root)["episodes"]}
    dts = {float(entries[n].get("dt_s", STEP_S)) for n in names}
    if len(dts) > 1:
        raise ValueError(f"episodes of {root} have different steps dt_s {sorted(dts)}; fit them separately")
    dt_s = dts.pop() if dts else STEP_S
    parts = []
    for name in names:
        ep = load_episode(root, name, images=False)
        if key not in ep:
            raise ValueError(
                f"episode {name} of {root} has no {key!r} array (keys {sorted(ep)}); "
                "re-collect it with this build of `dgp collect`"
            )
        parts.append(make_windows(ep["ego_states"], ep[key], horizon, stride, dt_s))
    if not parts:
        return Windows(np.zeros((0, 4)), np.zeros((0, horizon, 3)), np.zeros((0, horizon, 4)), dt_s)
    return Windows(
        np.concatenate([p.x0 for p in parts]),
        np.concatenate([p.controls for p in parts]),
        np.concatenate([p.targets for p in parts]),
        dt_s,
    )


# ----------------------------------------------------------------------------- model


def simulate(params: Any, windows: Windows, wheelbase_m: float = WHEELBASE_M) -> np.ndarray:
    """Open-loop predictions ``(W, H, 4)`` of every window under the map with ``params``.

    Each step: ``[a, delta] = ActuationMap(params).to_physical_array(c_k, v_k)``, one explicit-Euler
    step of :func:`services.core.bicycle.rollout`, then ``v <- max(v, 0)`` (the vehicle stops; it
    does not reverse under braking). ``params`` is an :class:`ActuationParams`.
    """
    from services.core import bicycle
    from services.core.actuation import ActuationMap

    amap = ActuationMap(params)
    state = windows.x0.copy()
    out = np.empty_like(windows.targets)
    for k in range(windows.horizon):
        u = amap.to_physical_array(windows.controls[:, k], state[:, 2])
        state = bicycle.rollout(state, u[:, None, :], wheelbase_m, windows.dt_s)[:, 1]
        np.maximum(state[:, 2], 0.0, out=state[:, 2])
        out[:, k] = state
    return out


def _errors(pred: np.ndarray, windows: Windows) -> np.ndarray:
    """``(W, H, 4)`` prediction errors ``[dx_m, dy_m, dv_mps, wrap(dyaw)_rad]``."""
    err = pred - windows.targets
    err[..., 3] = np.angle(np.exp(1j * err[..., 3]))
    return err


def rollout_errors(params: Any, windows: Windows, wheelbase_m: float = WHEELBASE_M) -> dict[str, float | int]:
    """Open-loop rollout errors of the map with ``params`` on ``windows``.

    ``position_rmse_m = sqrt(mean(dx^2 + dy^2))``, ``speed_rmse_mps = sqrt(mean(dv^2))``,
    ``yaw_rmse_rad = sqrt(mean(wrap(dyaw)^2))`` over every window and step; ``final_*`` the same at
    the window's last step (``horizon_s`` ahead).
    """
    if len(windows) == 0:
        raise ValueError("no windows to evaluate")
    err = _errors(simulate(params, windows, wheelbase_m), windows)

    def rms(a: np.ndarray) -> float:
        return float(np.sqrt(np.mean(a)))

    pos2, v2, yaw2 = err[..., 0] ** 2 + err[..., 1] ** 2, err[..., 2] ** 2, err[..., 3] ** 2
    return {
        "windows": len(windows),
        "horizon_s": round(windows.horizon * windows.dt_s, 9),
        "position_rmse_m": rms(pos2),
        "speed_rmse_mps": rms(v2),
        "yaw_rmse_rad": rms(yaw2),
        "final_position_rmse_m": rms(pos2[:, -1]),
        "final_speed_rmse_mps": rms(v2[:, -1]),
        "final_yaw_rmse_rad": rms(yaw2[:, -1]),
    }


def _params(theta: np.ndarray, source: str) -> Any:
    from services.core.actuation import ActuationParams

    values = np.asarray(theta, dtype=float) * _SCALE
    return ActuationParams(**{n: float(v) for n, v in zip(PARAM_NAMES, values, strict=True)}, source=source)


def fit(
    windows: Windows,
    init: Any,
    *,
    weights: tuple[float, float, float] = (1.0, 1.0, 5.0),
    wheelbase_m: float = WHEELBASE_M,
    loss: str = "linear",
    max_nfev: int = 200,
    progress: bool = False,
) -> tuple[Any, dict[str, Any]]:
    """Least-squares fit of the actuation parameters on rollout windows (module docstring).

    Args:
        windows: training windows.
        init: starting :class:`ActuationParams` (clipped into the bounds).
        weights: ``(w_p [1/m], w_v [s/m], w_psi [1/rad])`` residual weights.
        wheelbase_m: bicycle wheelbase ``L`` [m].
        loss: :func:`scipy.optimize.least_squares` loss.
        max_nfev: residual evaluations at most.
        progress: print the cost after each iteration.

    Returns:
        ``(params, info)``: the fitted :class:`ActuationParams` (``source`` ``"fit"``) and a dict
        with ``cost_initial``, ``cost_final``, ``nfev``, ``status``, ``message``, ``seconds`` and
        ``at_bounds`` (parameters that ended on a bound).
    """
    from scipy.optimize import least_squares

    if len(windows) == 0:
        raise ValueError("no training windows")
    w = np.array([weights[0], weights[0], weights[1], weights[2]]) / np.sqrt(len(windows) * windows.horizon)
    lo, hi = np.array(LOWER) / _SCALE, np.array(UPPER) / _SCALE
    theta0 = np.array([getattr(init, n) for n in PARAM_NAMES]) / _SCALE
    theta0 = np.clip(theta0, lo + 1e-9 * (hi - lo), hi - 1e-9 * (hi - lo))

    def residuals(theta: np.ndarray) -> np.ndarray:
        return (_errors(simulate(_params(theta, "fit"), windows, wheelbase_m), windows) * w).ravel()

    iteration = [0]

    def report(intermediate_result: Any) -> None:
        iteration[0] += 1
        if progress:
            p = _params(intermediate_result.x, "fit")
            values = ", ".join(f"{n}={getattr(p, n):.5g}" for n in PARAM_NAMES)
            print(f"  iteration {iteration[0]}: cost {intermediate_result.cost:.6g}  ({values})", flush=True)

    t0 = time.perf_counter()
    cost_initial = 0.5 * float(np.sum(residuals(theta0) ** 2))
    result = least_squares(
        residuals, theta0, bounds=(lo, hi), loss=loss, max_nfev=max_nfev, x_scale=1.0, callback=report
    )
    params = _params(result.x, "fit")
    at_bounds = [n for n, active in zip(PARAM_NAMES, result.active_mask, strict=True) if active != 0]
    return params, {
        "cost_initial": cost_initial,
        "cost_final": 0.5 * float(np.sum(result.fun**2)),
        "nfev": int(result.nfev),
        "iterations": iteration[0],
        "status": int(result.status),
        "message": str(result.message),
        "seconds": round(time.perf_counter() - t0, 3),
        "at_bounds": at_bounds,
    }


# ----------------------------------------------------------------------------- script


def _param_values(params: Any) -> dict[str, float]:
    return {n: float(getattr(params, n)) for n in PARAM_NAMES}


def _line(m: dict[str, Any]) -> str:
    return (
        f"position {m['position_rmse_m']:.3f} m, speed {m['speed_rmse_mps']:.3f} m/s, "
        f"yaw {m['yaw_rmse_rad']:.4f} rad"
    )


def train(args: Args) -> dict[str, Any]:
    """Fit, evaluate and write ``--out`` and its metrics file; returns the metrics dict."""
    from clients.harness.dataset import read_manifest, split_episodes
    from services.core.actuation import ActuationMap

    say = (lambda *a: None) if args.quiet else (lambda *a: print(*a, flush=True))
    manifest = read_manifest(args.data)
    if len(manifest.get("episodes", [])) < 2:
        raise ValueError(f"{args.data} has fewer than 2 episodes: need one to fit and one to hold out")
    train_names, held_names = split_episodes(manifest, args.holdout_fraction, args.split_seed)
    train_w = load_windows(args.data, train_names, args.horizon, args.stride, args.controls)
    held_w = load_windows(args.data, held_names, args.horizon, args.eval_stride, args.controls)
    for label, w in (("training", train_w), ("held-out", held_w)):
        if len(w) == 0:
            raise ValueError(
                f"no {label} windows: every {label} episode of {args.data} is shorter than "
                f"--horizon + 1 = {args.horizon + 1} steps"
            )
    total_train_windows = len(train_w)
    if args.max_windows and len(train_w) > args.max_windows:
        rng = np.random.default_rng(args.seed)
        train_w = train_w.subset(np.sort(rng.choice(len(train_w), args.max_windows, replace=False)))
    say(
        f"dgp train actuation: {len(train_names)} training episodes ({len(train_w)} of "
        f"{total_train_windows} windows), {len(held_names)} held out ({len(held_w)} windows), "
        f"{args.horizon} steps x {train_w.dt_s} s, commands {CONTROL_KEYS[args.controls]!r}"
    )

    default = ActuationMap.default().params
    init = ActuationMap.from_file(args.init).params if args.init else default
    weights = (args.position_weight, args.speed_weight, args.yaw_weight)
    fitted, info = fit(
        train_w,
        init,
        weights=weights,
        wheelbase_m=args.wheelbase_m,
        loss=args.loss,
        max_nfev=args.max_nfev,
        progress=not args.quiet,
    )
    candidates = {"fitted": fitted, "default": default, "initial": init}
    held = {k: rollout_errors(p, held_w, args.wheelbase_m) for k, p in candidates.items()}
    trained = {k: rollout_errors(p, train_w, args.wheelbase_m) for k, p in candidates.items()}
    now = datetime.datetime.now(datetime.UTC).replace(microsecond=0)
    h, d = held["fitted"], held["default"]
    source = (
        f"dgp train actuation on {args.data} ({len(train_names)} episodes, {CONTROL_KEYS[args.controls]}, "
        f"{args.horizon}-step windows), {now.date().isoformat()}; held-out {h['horizon_s']:g} s rollout "
        f"RMSE: position {h['position_rmse_m']:.3f} m, speed {h['speed_rmse_mps']:.3f} m/s, "
        f"yaw {h['yaw_rmse_rad']:.4f} rad (defaults {d['position_rmse_m']:.3f} m, "
        f"{d['speed_rmse_mps']:.3f} m/s, {d['yaw_rmse_rad']:.4f} rad)"
    )
    result = dataclasses.replace(fitted, source=source)
    metrics: dict[str, Any] = {
        "created_utc": now.isoformat(),
        "data": args.data,
        "controls": CONTROL_KEYS[args.controls],
        "dt_s": train_w.dt_s,
        "horizon_steps": args.horizon,
        "weights": {"position_per_m": weights[0], "speed_s_per_m": weights[1], "yaw_per_rad": weights[2]},
        "train_episodes": train_names,
        "held_out_episodes": held_names,
        "held_out": held,
        "train": trained,
        "params": {k: _param_values(p) for k, p in candidates.items()},
        "fit": info,
        "out": args.out,
        "args": dataclasses.asdict(args),
    }
    ActuationMap(result).save(args.out)
    write_json(metrics_path(args.out), metrics, sort_keys=False)
    say(f"  fit: {info['message']} ({info['nfev']} evaluations, {info['seconds']:.1f} s)")
    if info["at_bounds"]:
        say(f"  warning: parameters ended on a bound: {', '.join(info['at_bounds'])}")
    return metrics


def main(argv: list[str] | None = None) -> int:
    """``dgp train actuation``; returns the exit status."""
    args = parse_args(argv)
    try:
        metrics = train(args)
    except (ValueError, FileNotFoundError) as exc:
        print(f"dgp train actuation: {exc}", file=sys.stderr)
        return 2
    held = metrics["held_out"]
    values = ", ".join(f"{k} {v:.5g}" for k, v in metrics["params"]["fitted"].items())
    print(f"actuation map -> {args.out} ({values})")
    print(f"  held-out {held['fitted']['horizon_s']:g} s rollout RMSE, fitted:  {_line(held['fitted'])}")
    print(f"  held-out {held['default']['horizon_s']:g} s rollout RMSE, default: {_line(held['default'])}")
    print(f"  metrics -> {metrics_path(args.out)}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
