"""``dgp trace``: one episode of the DGP pipeline in one process, the planner's view logged per step.

``dgp eval`` says *that* an episode failed and what the ground truth shows at the failure
(:mod:`clients.harness.diagnosis`); this says *why the agent did it*. It drives the services'
own classes in one process, with no bus and no deadline: perception's
:class:`services.perception.service.Perceiver`, goal flow's sampler
(:func:`services.goal_flow.service.load_sampler`) and the mpc's
:class:`services.mpc.service.VehiclePlanners`, encoding and decoding every message exactly as
the services do, so the decisions are those of the served stack (up to the samples' random
draws and the absence of deadline misses). Planner settings can be overridden
(``--planner front_margin_m=0``) to measure a lever on one episode before an evaluation.

Output: one JSON object per step (``--out``, JSON lines), then a summary line on stdout:

* ``step``, ``time_s``, ``speed_mps``, ``target_speed_mps``;
* the plan: ``fail_safe``, ``creeping``, ``patient``, ``admissible`` (how many of the K candidates),
  ``chosen``, ``chosen_clearance_m`` (capped at 99), ``chosen_score``, ``chosen_log_prob``,
  ``chosen_max_offset_m`` (rear axle), ``accel_mps2``, ``steer_rad``, ``goal_speed_median_mps``,
  ``still_scene`` (the planner judged a still scene, ``PlannerConfig.still_scene_s``);
* perception: ``occupied_cells`` per time channel at the planner's threshold,
  ``coasted_pedestrians`` (tracked pedestrians the detector lost, painted where they are
  predicted to be: :mod:`services.perception.pedestrian_tracks`);
* ground truth (privileged, for the diagnosis only; the agent never sees it): ``gt_ahead_cells``,
  the cells of other road users in the corridor ``0 <= x < 12 m``, ``|y| < 1.6 m`` of the vehicle
  frame now, ``gt_ahead_x_m`` the nearest one's ``x``, ``predicted_p_on_gt`` the network's
  largest probability on them, and ``gt_yielding_to_ego`` how many NPCs stand yielding to the
  ego at a junction;
* ``lane_invasion``: the kind when one starts at this step.

Example::

    dgp trace --suite busy_town --route 9 --seed 32 --out results/trace-busy9.jsonl
    dgp trace --suite busy_town --route 9 --seed 32 --planner front_margin_m=0 memory_near_m=8
"""

from __future__ import annotations

import argparse
import contextlib
import dataclasses
import json
import sys
import time
from collections.abc import Sequence
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np

from clients.harness.diagnosis import STUCK_SPEED_MPS

if TYPE_CHECKING:
    from clients.sim.env import Obs, SimEnv, StepInfo
    from services.core.occupancy import OccupancySpec
    from services.core.types import Plan
    from services.goal_flow.service import GoalSampler
    from services.mpc.planner import Planner, PlannerConfig
    from services.mpc.service import MpcResult, VehiclePlanners
    from services.perception.service import Perceiver, Perception
    from services.runtime.codec import GoalSetMessage

__all__ = [
    "InProcessAgent",
    "PlannerOverrides",
    "apply_planner_overrides",
    "main",
    "parse_planner_overrides",
    "trace_episode",
]

CORRIDOR_X_M = 12.0
"""Forward extent of the ground-truth corridor [m]."""
CORRIDOR_HALF_WIDTH_M = 1.6
"""Half width of the ground-truth corridor [m]."""


PlannerOverrides = dict[str, float | list[float]]
"""``--planner`` overrides: a :class:`~services.mpc.planner.PlannerConfig` float field -> value, or
``"ilqr.<field>"`` -> value (a float field of :class:`~services.mpc.ilqr.ILQRConfig`) or list of
values (one of its tuple fields, e.g. ``ilqr.q_diag``)."""


def parse_planner_overrides(items: Sequence[str]) -> PlannerOverrides:
    """``["front_margin_m=0", "ilqr.q_diag=10,10,1,3", ...]`` -> ``{"front_margin_m": 0.0,
    "ilqr.q_diag": [10.0, 10.0, 1.0, 3.0]}``: the float fields of
    :class:`services.mpc.planner.PlannerConfig`, and with an ``ilqr.`` prefix the float and float
    tuple fields of :class:`services.mpc.ilqr.ILQRConfig` (a tuple as comma-separated numbers of
    the field's length); ``ValueError`` naming them for anything else. The values are checked
    by the configs themselves when :func:`apply_planner_overrides` builds them."""
    from services.mpc.ilqr import ILQRConfig
    from services.mpc.planner import PlannerConfig

    numeric = {f.name for f in dataclasses.fields(PlannerConfig) if f.type in ("float", float)}
    defaults = ILQRConfig()
    ilqr_float = {f.name for f in dataclasses.fields(ILQRConfig) if f.type in ("float", float)}
    ilqr_tuple = {
        f.name: len(getattr(defaults, f.name))
        for f in dataclasses.fields(ILQRConfig)
        if isinstance(getattr(defaults, f.name), tuple)
    }
    known = sorted(numeric) + sorted(f"ilqr.{n}" for n in ilqr_float | set(ilqr_tuple))
    out: PlannerOverrides = {}
    for item in items:
        name, sep, value = item.partition("=")
        field = name.removeprefix("ilqr.")
        is_ilqr = name.startswith("ilqr.")
        if not sep or not (
            (not is_ilqr and name in numeric) or (is_ilqr and (field in ilqr_float or field in ilqr_tuple))
        ):
            raise ValueError(f"--planner {item!r}: expected NAME=NUMBER with NAME one of {known}")
        try:
            if is_ilqr and field in ilqr_tuple:
                values = [float(v) for v in value.split(",")]
                if len(values) != ilqr_tuple[field]:
                    raise ValueError(
                        f"--planner {item!r}: {name} takes {ilqr_tuple[field]} comma-separated numbers"
                    )
                out[name] = values
            else:
                out[name] = float(value)
        except ValueError as exc:
            if str(exc).startswith("--planner"):
                raise
            raise ValueError(f"--planner {item!r}: {value!r} is not a number") from None
    return out


def apply_planner_overrides(config: PlannerConfig, overrides: PlannerOverrides | None) -> PlannerConfig:
    """``config`` with the :func:`parse_planner_overrides` values in place (``ilqr.*`` ones in its
    :class:`~services.mpc.ilqr.ILQRConfig`, tuples from lists)."""
    overrides = overrides or {}
    plain = {k: v for k, v in overrides.items() if not k.startswith("ilqr.")}
    nested = {
        k.removeprefix("ilqr."): tuple(v) if isinstance(v, list) else v
        for k, v in overrides.items()
        if k.startswith("ilqr.")
    }
    if nested:
        plain["ilqr"] = dataclasses.replace(config.ilqr, **nested)
    return dataclasses.replace(config, **plain)


@dataclasses.dataclass(frozen=True)
class _Pipeline:
    """The served stack's classes, run in process: perception, goal sampler and the mpc's planners
    (``planner`` the one every step's compute uses), with the planner settings in force."""

    perceiver: Perceiver
    sampler: GoalSampler
    planners: VehiclePlanners
    planner: Planner
    config: PlannerConfig


@dataclasses.dataclass(frozen=True)
class _Corridor:
    """The ground-truth corridor ahead of the vehicle on the present-time occupancy grid: the grid
    spec, its cell-centre ``x`` [m] and the ``(X, Y)`` mask of cells in the corridor."""

    present: OccupancySpec
    xc: np.ndarray
    mask: np.ndarray


@dataclasses.dataclass
class _Tally:
    """What the summary counts over the steps: lane invasions ``[step, kind]``, the fail-safe,
    creeping and patient plans, the plans that judged a still scene, the steps with a coasted
    pedestrian, the largest |longitudinal correction| [m/s^2], and the steps
    the ego stood (below :data:`STUCK_SPEED_MPS`) with something (``held_blocked_steps``) or nothing
    (``held_free_steps``) of the ground truth in the corridor ahead; of the blocked ones, those
    while some NPC stood yielding to the ego at a junction (``held_mutual_steps``: the two may
    be waiting for each other)."""

    invasions: list[list[Any]] = dataclasses.field(default_factory=list)
    fail_safe_steps: int = 0
    creeping_steps: int = 0
    patient_steps: int = 0
    still_scene_steps: int = 0
    coasted_steps: int = 0
    max_abs_accel_offset: float = 0.0
    held_blocked_steps: int = 0
    held_free_steps: int = 0
    held_mutual_steps: int = 0

    def count(self, plan: Plan, row: dict[str, Any]) -> None:
        """Add one step's plan and its row."""
        self.fail_safe_steps += int(plan.fail_safe)
        self.creeping_steps += int(plan.creeping)
        self.patient_steps += int(plan.patient)
        self.still_scene_steps += int(row.get("still_scene", False))
        self.coasted_steps += int(row.get("coasted_pedestrians", 0) > 0)
        self.max_abs_accel_offset = max(self.max_abs_accel_offset, abs(row["accel_offset_mps2"]))
        if row["speed_mps"] < STUCK_SPEED_MPS:
            if row["gt_ahead_cells"] > 0:
                self.held_blocked_steps += 1
                self.held_mutual_steps += int(row.get("gt_yielding_to_ego", 0) > 0)
            else:
                self.held_free_steps += 1


def _load_pipeline(num_goals: int, planner_overrides: PlannerOverrides | None) -> _Pipeline:
    """Load perception, the goal sampler (``num_goals`` samples, seed 0) and the planners with the
    overrides, on one torch thread."""
    import torch

    from services.goal_flow.service import GoalFlowSettings, load_sampler
    from services.mpc.service import MpcSettings, VehiclePlanners
    from services.perception.service import Perceiver, PerceptionSettings, load_runtime, vehicle_tracks
    from services.runtime.settings import load_settings

    torch.set_num_threads(1)
    perception_settings = load_settings("perception", PerceptionSettings)
    runtime, version, _ = load_runtime(perception_settings)
    perceiver = Perceiver(runtime, version, tracks=vehicle_tracks(perception_settings))
    flow_settings = load_settings("goal-flow", GoalFlowSettings)  # DGP_GOAL_FLOW_CHECKPOINT, as the service
    sampler = load_sampler(
        flow_settings.checkpoint or None,
        num_goals=num_goals,
        seed=0,
        route_proposals=flow_settings.route_proposals,
    )
    config = apply_planner_overrides(MpcSettings().planner_config(), planner_overrides)
    planners = VehiclePlanners(config)
    planner = planners.get("ego", "trace")  # the one every step's compute uses
    return _Pipeline(perceiver=perceiver, sampler=sampler, planners=planners, planner=planner, config=config)


class InProcessAgent:
    """The DGP agent as :func:`trace_episode` drives it (the served stack's classes in one
    process, every message encoded and decoded as the services do), for a caller that runs its
    own simulator loop (``dgp collect --driver dgp``). Loading is done once per agent; make one
    per episode so that the goal samples' random draws and the planner's state start afresh (an
    episode then drives exactly as ``dgp trace`` drives it)."""

    def __init__(self, num_goals: int = 64, planner_overrides: PlannerOverrides | None = None) -> None:
        self._pipeline = _load_pipeline(num_goals, planner_overrides)
        self._sequence = 0

    def act(self, obs: Obs) -> MpcResult:
        """Plan for ``obs``; the result's ``control`` is the command to apply."""
        self._sequence += 1
        return _run_pipeline(self._pipeline, obs, self._sequence)[2]


def _corridor() -> _Corridor:
    """The ground-truth corridor ``0 <= x < CORRIDOR_X_M``, ``|y| < CORRIDOR_HALF_WIDTH_M``."""
    from services.core.occupancy import OccupancySpec

    present = OccupancySpec(times_s=(0.0,))
    xc, yc = present.cell_centres()
    mask = (xc[:, None] < CORRIDOR_X_M) & (np.abs(yc)[None, :] < CORRIDOR_HALF_WIDTH_M)
    return _Corridor(present=present, xc=xc, mask=mask)


def _run_pipeline(
    pipeline: _Pipeline, obs: Obs, sequence: int
) -> tuple[Perception, GoalSetMessage, MpcResult]:
    """One observation through perception, goal sampling and planning, every message encoded and
    decoded as the services do; returns ``(perceived, goal message, planner result)``."""
    from clients.harness.remote import encode_sim_observation
    from services.runtime import codec

    header = codec.make_header("ego", episode_id="trace", sequence=sequence, sim_time_s=obs.sim_time_s)
    observation = encode_sim_observation(header, obs)
    msg = codec.decode_observation(observation.SerializeToString())
    perceiver, sampler = pipeline.perceiver, pipeline.sampler
    perceived = perceiver.compute(msg)
    embedding = codec.decode_embedding(
        next(iter(perceiver.encode(msg, perceived).values())).SerializeToString()
    )
    goals = sampler.sample_goals(embedding)
    goal_msg = codec.decode_goal_set(
        next(iter(sampler.encode(embedding, goals).values())).SerializeToString()
    )
    return perceived, goal_msg, pipeline.planners.compute(goal_msg)


def _plan_row(obs: Obs, result: MpcResult, goal_msg: GoalSetMessage, planner: Planner) -> dict[str, Any]:
    """The step's fields and the plan's (module docstring), rounded as logged."""
    plan = result.plan
    return {
        "step": obs.step,
        "time_s": round(obs.sim_time_s, 3),
        "speed_mps": round(obs.ego.speed_mps, 3),
        "target_speed_mps": round(obs.target_speed_mps, 3),
        "fail_safe": bool(plan.fail_safe),
        "creeping": bool(plan.creeping),
        "patient": bool(plan.patient),
        "admissible": int(plan.admissible.sum()),
        "chosen": int(plan.chosen),
        "chosen_clearance_m": round(float(min(plan.clearance_m[plan.chosen], 99.0)), 3),
        "chosen_score": round(float(plan.scores[plan.chosen]), 3),
        "chosen_log_prob": round(float(plan.goal_log_prob[plan.chosen]), 3),
        "chosen_max_offset_m": round(float(plan.max_route_offset_m[plan.chosen]), 3),
        "accel_mps2": round(result.accel_mps2, 3),
        "accel_offset_mps2": round(planner.accel_correction_mps2, 3),
        "still_scene": planner.still_scene,
        "steer_rad": round(result.steer_rad, 4),
        "goal_speed_median_mps": round(float(np.median(goal_msg.goals.frenet[:, 2])), 3),
    }


def _perception_fields(
    row: dict[str, Any], perceived: Perception, threshold: float, env: SimEnv, obs: Obs, corridor: _Corridor
) -> None:
    """Add to ``row`` the occupied cells per time channel at ``threshold`` and the ground-truth
    corridor fields (module docstring)."""
    from services.core.occupancy import rasterize_boxes

    occupancy = perceived.occupancy
    if occupancy is not None:
        row["occupied_cells"] = [int(n) for n in (occupancy.probs >= threshold).sum(axis=(1, 2))]
    truth = rasterize_boxes(
        corridor.present, (obs.ego.x_m, obs.ego.y_m, obs.ego.yaw_rad), [env.actor_boxes()]
    )
    ahead = (truth.probs[0] > 0.5) & corridor.mask
    row["gt_ahead_cells"] = int(ahead.sum())
    row["gt_ahead_x_m"] = (
        round(float(np.broadcast_to(corridor.xc[:, None], ahead.shape)[ahead].min()), 2)
        if ahead.any()
        else None
    )
    row["predicted_p_on_gt"] = (
        round(float(occupancy.probs[0][ahead].max()), 3) if occupancy is not None and ahead.any() else None
    )
    world = env.world
    row["gt_yielding_to_ego"] = 0 if world is None else len(world.traffic.junctions.yielding_to_ego)


def _summary(
    suite: str,
    route: int,
    seed: int,
    env: SimEnv,
    obs: Obs,
    info: StepInfo,
    tally: _Tally,
    planner_overrides: PlannerOverrides | None,
    t0: float,
) -> dict[str, Any]:
    """The episode's summary (:func:`trace_episode`) once it is done; ``t0`` its start
    (``time.perf_counter``, [s])."""
    from clients.harness.diagnosis import world_collision

    collision_with = sorted({hit.kind for hit in info.events.collisions})
    collision = world_collision(env.world, info.events.collisions) if info.events.collisions else None
    return {
        "suite": suite,
        "route": route,
        "seed": seed,
        "reason": info.reason,
        "collision_with": collision_with,
        "collision": collision,
        "steps": obs.step,
        "distance_m": round(info.distance_m, 2),
        "route_progress": round(info.route_progress, 4),
        "lane_invasions": tally.invasions,
        "fail_safe_steps": tally.fail_safe_steps,
        "creeping_steps": tally.creeping_steps,
        "patient_steps": tally.patient_steps,
        "still_scene_steps": tally.still_scene_steps,
        "coasted_steps": tally.coasted_steps,
        "max_abs_accel_offset_mps2": tally.max_abs_accel_offset,
        "held_blocked_steps": tally.held_blocked_steps,
        "held_free_steps": tally.held_free_steps,
        "held_mutual_steps": tally.held_mutual_steps,
        "planner_overrides": planner_overrides or {},
        "wall_s": round(time.perf_counter() - t0, 1),
    }


def trace_episode(
    suite: str,
    route: int,
    seed: int,
    *,
    max_steps: int = 1500,
    num_goals: int = 64,
    planner_overrides: PlannerOverrides | None = None,
    out: Any = None,
) -> dict[str, Any]:
    """Drive one episode and write one JSON line per step to ``out`` (a text file, or None);
    returns the summary (``reason``, ``collision_with``: the kinds of the actors hit, ``[]``
    without a collision, ``collision``: the first hit's geometry
    (:func:`clients.harness.diagnosis.collision_geometry`, None without one), ``steps``, ``distance_m``, ``route_progress``, ``lane_invasions`` as
    ``[step, kind]``, ``fail_safe_steps``, ``creeping_steps``, ``patient_steps``, ``still_scene_steps``, ``coasted_steps`` (steps with a coasted pedestrian), ``held_blocked_steps`` and
    ``held_free_steps`` (below 0.5 m/s with / without ground truth in the corridor ahead), ``wall_s``)."""
    from clients.sim.env import SimEnv

    pipeline = _load_pipeline(num_goals, planner_overrides)
    env = SimEnv(suite, route, seed, render=True, max_steps=max_steps)
    obs = env.reset()
    corridor = _corridor()
    tally = _Tally()
    t0 = time.perf_counter()
    sequence = 0
    while True:
        sequence += 1
        perceived, goal_msg, result = _run_pipeline(pipeline, obs, sequence)
        row = _plan_row(obs, result, goal_msg, pipeline.planner)
        _perception_fields(row, perceived, pipeline.config.occupancy_threshold, env, obs, corridor)
        tracks = pipeline.perceiver.tracks
        row["coasted_pedestrians"] = 0 if tracks is None else tracks.coasting("ego")
        tally.count(result.plan, row)
        obs, info = env.step(result.control)
        kind = info.events.lane_invasion
        row["lane_invasion"] = kind or None
        if kind:
            tally.invasions.append([obs.step, kind])
        if out is not None:
            out.write(json.dumps(row) + "\n")
        if info.done:
            break
    return _summary(suite, route, seed, env, obs, info, tally, planner_overrides, t0)


def build_parser() -> argparse.ArgumentParser:
    """The ``dgp trace`` argument parser."""
    from clients.sim.suites import SUITES

    parser = argparse.ArgumentParser(
        prog="dgp trace",
        description="Drive one episode with the DGP pipeline in one process (the services' classes, no bus, "
        "no deadline) and log the planner's view per step as JSON lines. See the module docstring of "
        "clients/harness/trace.py for the fields.",
    )
    parser.add_argument("--suite", required=True, choices=sorted(SUITES), help="the suite")
    parser.add_argument("--route", type=int, required=True, help="route index in the suite")
    parser.add_argument("--seed", type=int, required=True, help="episode seed")
    parser.add_argument("--max-steps", type=int, default=1500, help="step limit (default: 1500)")
    parser.add_argument("--goals", type=int, default=64, help="goal samples per step (default: 64)")
    parser.add_argument(
        "--planner",
        nargs="*",
        default=[],
        metavar="NAME=VALUE",
        help="override numeric PlannerConfig fields, or ILQRConfig ones as ilqr.NAME (tuples comma-"
        "separated), e.g. front_margin_m=0 memory_near_m=8 ilqr.q_diag=10,10,1,3",
    )
    parser.add_argument(
        "--out", type=Path, default=None, help="JSON-lines file for the per-step log (default: none)"
    )
    return parser


def main(argv: Sequence[str] | None = None) -> int:
    """Run ``dgp trace``; prints the summary as one JSON line; returns the exit status."""
    parser = build_parser()
    args = parser.parse_args(argv)
    try:
        overrides = parse_planner_overrides(args.planner)
    except ValueError as exc:
        parser.error(str(exc))
    from clients.sim.suites import num_routes

    if not 0 <= args.route < num_routes(args.suite):
        parser.error(f"--route must be in [0, {num_routes(args.suite)}) for {args.suite}")
    if args.max_steps < 1 or args.goals < 1:
        parser.error("--max-steps and --goals must be positive")
    if args.out is not None:
        args.out.parent.mkdir(parents=True, exist_ok=True)
    with args.out.open("w") if args.out is not None else contextlib.nullcontext() as out:
        summary = trace_episode(
            args.suite,
            args.route,
            args.seed,
            max_steps=args.max_steps,
            num_goals=args.goals,
            planner_overrides=overrides,
            out=out,
        )
    print(json.dumps(summary))
    return 0


if __name__ == "__main__":
    sys.exit(main())
