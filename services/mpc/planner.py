"""Conformant planner: K goal hypotheses -> K iLQR trajectories -> one choice -> first action.

``Planner.plan`` solves one box-constrained iLQR problem per goal (batched, :mod:`services.mpc.ilqr`)
from the ego state, measures every candidate's lateral offset from the route (closest-point
Frenet projection of all ``K * (N + 1)`` states on the route's cubic spline), and chooses.

Choice rule. A candidate is *admissible* when its body stays in the road band,
``max_k b_k <= max(road_half_width_m, b_0)`` with ``b_k`` the largest ``|d|`` of the body's four
corners at state ``k`` (``body_*`` settings; the rear axle alone lets the front corners cut a
bend off the road), or, when the ego is already out of the band, gets no further out than
``b_0 + recovery_slack_m`` (a car that left the road may still plan its way back; its rear
swings out a little as it turns). With ``swept_path_allowance > 0`` each ``b_k`` is first reduced
by that times the *swept-path widening* of a car whose rear axle follows the route at state
``k``: its outer front corner lies ``e(kappa) = f^2 |kappa| / (sqrt((1 + w|kappa|)^2 + f^2 kappa^2)
+ 1 + w|kappa|)`` further out than on a straight road (``f = body_front_m``, ``w =
body_half_width_m``, ``kappa`` the route's curvature at the state; ``sqrt((R + w)^2 + f^2) - (R +
w)`` with ``R = 1 / |kappa|``), so that following a tight junction turn exactly stays
admissible (off by default, models/README.md). Its clearance is at least
``min_clearance_m``: the clearance against the predicted
occupancy grid the goal set carries (:meth:`services.core.occupancy.OccupancyGrid.clearance`:
the smallest gap between the ego's footprint discs and an occupied cell of the channel nearest
in time, over the horizon; also for a disc reaching ``front_margin_m`` past the front bumper,
since the occupancy network places a car closer than ~8 m about a metre too far away), after
the near-range memory, when it is on (``memory_near_m > 0``; off by default, see
models/README.md), has added what the camera saw of the near range and can no longer see
(:class:`services.core.occupancy.NearRangeMemory`, one per planner, i.e. per vehicle), and
against an optional static clearance hook. Among the
admissible candidates the planner picks the maximiser of::

    score = w_log_prob * log_prob - w_cost * cost - w_route_offset * mean_k |d_k| + w_progress * s_N
            - w_clearance * max(0, comfort_clearance_m - c_soft)

(``log_prob`` of the goal under the goal model [nats], ``cost`` the iLQR objective, ``d`` in
metres, ``s_N`` the arc length along the route of the candidate's final state [m]: with
obstacles in view the goal model alone does not say how far is safe, and among the safe
candidates the one that gets on with the route is preferred; ``c_soft`` the candidate's occupancy
clearance with every state charged ``comfort_time_gap_s`` times its speed: a soft cost that
prefers keeping one's distance, and passing slowly, without making anything inadmissible; off by
default, ``w_clearance = 0``). If no candidate is admissible
the plan is a **fail-safe**: ``Planner.act`` answers a controlled stop (``fail_safe_decel_mps2``)
instead of a candidate's first action, and ``chosen`` is only the least-bad candidate to draw
(largest clearance, then smallest ``max |d|``). The stop follows the route: each step steers by
pure pursuit towards the route point ``max(stop_lookahead_min_m, stop_lookahead_s * v)`` ahead of
the ego's projection, ``delta = atan(2 L y_l / D^2)`` (a straight-wheeled stop from speed in a
bend leaves the road, and then nothing is admissible again).

Creeping out of a stop. Imitation with speed inputs learns "stay stopped once stopped" (the
inertia problem of behaviour cloning): the goal model's samples collapse onto "stop" although
the road ahead is free. Once the ego has been below ``creep_trigger_speed_mps`` (0.3 m/s) for ``creep_after_s``
the planner *creeps*: among the admissible candidates it picks the one with the most route
progress ``s_N - s_0`` (the score breaks ties) until the ego is faster than
``creep_release_speed_mps``. Admissibility, i.e. the predicted occupancy, still decides what is
safe, and with nothing admissible the plan is the fail-safe stop as always. A stopped car
that already stands within ``min_clearance_m`` of an occupied cell (a pedestrian beside it, a
hallucinated blob at its side) would find nothing admissible for as long as the cell stays,
since every candidate starts where the car stands; while stopped, a candidate is therefore also
admissible when it gets no closer to any occupied cell than standing still
(``release_hold_m``, :meth:`Planner._hold_clearance`; off by default, since it measured worse).
``creep_after_s = 0`` turns this off.

Brake latch. A fail-safe stop from speed often alternates with plans that have one or two
admissible candidates passing 0.3-0.5 m from a car crossing ahead; the score then picks one
that keeps rolling, or even accelerates, towards it, and the car stops metres further on,
in the other car's path (the nose-to-nose junction deadlock of models/README.md). With
``brake_latch_s > 0``, for that long after a fail-safe plan and until the ego has stopped
(``stopped_speed_mps``), a candidate is admissible only when its clearance is at least
``brake_latch_clearance_m``; otherwise the fail-safe stop goes on. Once stopped, the normal rule
(and creeping, patience) applies again. Off by default.

Patience: breaking a deadlock. A car held by the fail-safe in a junction often waits for a
car that waits for it: the other driver yields to the ego, stands a metre or two from its
path, and the occupancy network's blob of it reaches further towards the ego than the car
does (its edge cells sit just above ``occupancy_threshold``; the core of a car is at
p > 0.9). Nothing is admissible for as long as both wait. Once the ego has been held (stopped,
the last plan a fail-safe) for ``patience_after_s``, a plan with nothing admissible is
re-judged against the cells with ``p >= patience_threshold`` only (the confident core; the
road band and ``min_clearance_m`` unchanged), and a candidate admissible there is taken
(``Plan.patient``; creeping chooses among them, by route progress). The hold time adds up over
the fail-safe plans while stopped, also across moments when a creep candidate was admissible
(a hold that flickers is still a hold), and starts again from 0 once the ego is faster than
``creep_release_speed_mps``. A plan admissible at the normal threshold is always preferred.
``patience_after_s = 0`` turns it off.

The still scene. The occupancy network predicts a car that stands yielding to the ego to
drive off into the ego's path, frame after frame. With ``still_scene_s > 0`` the grid first goes
through a :class:`services.core.still_scene.StillScene`: once the ego is slow and the present
occupancy near it has not changed for ``still_scene_s``, the future channels there are replaced
by the present one (what stands goes on standing; the present channel itself is untouched, so
nothing standing becomes admissible to drive into). Off by default here; on in the mpc service.

Time comes from :meth:`Planner.plan`'s ``time_s`` (the
observation's simulation time), else one ``ilqr.dt_s`` per call.

Warm start. The planner keeps the chosen control sequence of its last plan (one planner per
vehicle). The next ``plan`` shifts it by one step (drops ``u_0``, repeats the last control)
and hands it to iLQR as the initial guess for all K problems, so a steady scene converges in
a few iterations. Without a previous plan (first call, after :meth:`Planner.reset`, or when
the horizon changed) the solve is cold (iLQR's zero and pure-pursuit starts). The warm solve
is a single start: about a third fewer iterations than a cold one and it keeps the chosen plan
continuous, but goals far from the previous choice can settle in a worse local minimum than a
cold solve would find (a few percent of candidates on S-bends; set ``warm_start=False`` to
always solve cold).

``Planner.act`` maps the chosen trajectory's first control (or the fail-safe stop) ``[accel_mps2, steer_rad]`` to a
normalised throttle/brake/steer command with the actuation map: the one given to the planner, else
:meth:`ActuationMap.shipped` (the fitted ``models/actuation.json`` if it exists, else the
uncalibrated ``models/actuation_default.json``).
"""

from __future__ import annotations

import copy
import math
from collections.abc import Callable
from dataclasses import dataclass, field

import numpy as np

from services.core.actuation import ActuationMap
from services.core.bicycle import rollout
from services.core.checks import require_non_negative
from services.core.frenet import frenet_to_states
from services.core.occupancy import EgoFootprint, NearRangeMemory, OccupancyGrid
from services.core.occupancy_motion import OccupancyMotion
from services.core.spline import CubicSplinePath
from services.core.still_scene import StillScene
from services.core.types import EgoState, GoalSet, NormalisedControl, Plan, Route
from services.mpc import ilqr
from services.mpc.accel_observer import AccelObserver
from services.mpc.ilqr import ILQRConfig

__all__ = ["ClearanceFn", "Planner", "PlannerConfig", "goal_set_from_frenet"]

ClearanceFn = Callable[[np.ndarray], np.ndarray]
"""Obstacle clearance hook: candidate states ``(K, N + 1, 4)`` -> ``(K,)`` clearance [m]
(e.g. the smallest distance to any obstacle along each candidate)."""


@dataclass(frozen=True)
class PlannerConfig:
    """Planner settings.

    Attributes:
        ilqr: the trajectory optimiser's settings (horizon, weights, control box).
        w_log_prob: weight of the goal's log-probability in the score [1/nat].
        w_cost: weight of the iLQR objective in the score.
        w_route_offset: weight of the mean |lateral offset| from the route [1/m].
        road_half_width_m: admissible |lateral offset| [m]; ``None`` uses the route's
            ``road_half_width_m``.
        w_progress: weight of the route arc length of the final state in the score [1/m].
        clearance_fn: optional static obstacle clearance hook (:data:`ClearanceFn`).
        min_clearance_m: candidates whose clearance is below this [m] are inadmissible.
        occupancy_threshold: probability from which an occupancy cell counts as occupied
            (0.6 since 2026-12-21; with the near range at 0.5, models/README.md "Ninth round").
        near_range_m, near_occupancy_threshold: closer than ``near_range_m`` ahead [m] a cell
            counts as occupied from ``near_occupancy_threshold`` on (:meth:`Planner._near_boosted`);
            a threshold >= ``occupancy_threshold`` turns this off.
        clearance_extension_s: the clearance check continues each candidate past its horizon
            for this long at its final speed and heading [s] (only as far as the occupancy grid
            has time channels): a candidate that ends at speed in front of a crossing car is not
            safe just because the horizon ends first.
        clearance_horizon_s: check the (extended) candidates' states up to this time [s] against
            the occupancy, those later than the grid's last channel against that channel (a
            standing car stays where it is); 0: up to the last channel only, so that the
            ``clearance_extension_s`` states past it are not checked.
        clearance_speed_margin_s: each state's occupancy clearance is reduced by this times its
            speed [s] (:meth:`services.core.occupancy.OccupancyGrid.clearance`): passing close
            to predicted occupancy is admissible only slowly (0: off).
        w_clearance, comfort_clearance_m, comfort_time_gap_s: a soft clearance cost in the
            score (it never changes admissibility): ``- w_clearance * max(0, comfort_clearance_m
            - c_soft)`` [1/m], where ``c_soft`` is the occupancy clearance with each state charged
            ``comfort_time_gap_s`` times its speed (:meth:`Planner._soft_clearance_penalty`). Among the
            admissible candidates it prefers those that keep their distance, and slower ones
            near predicted occupancy, without the fail-safe holds a hard margin causes
            (``w_clearance = 0``: off).
        footprint: the ego's discs for the occupancy clearance.
        body_front_m, body_rear_m, body_half_width_m: the body corners checked against the road
            band, from the rear axle: ``body_front_m`` ahead, ``body_rear_m`` behind,
            ``body_half_width_m`` to each side [m] (the built-in simulator's 4.6 m x 1.9 m ego,
            less the 0.1 m its lane-invasion detector insets the corners); all 0 checks the rear
            axle alone.
        front_margin_m: the clearance also holds for a disc reaching this far past the front
            bumper [m] (:meth:`Planner._clearance`); 0 turns it off.
        swept_path_allowance: the road band widens by this times the swept-path widening of a
            car following the route's curvature (module docstring); 0 (the default) turns it off.
        recovery_slack_m: out of the road band, a candidate may take its corners this much
            further out than they are now [m] (the rear swings out while the car turns back).
        memory_near_m, memory_corridor_half_width_m, memory_support_p, memory_support_radius_m,
            memory_max_hold_s: the near-range occupancy memory
            (:class:`services.core.occupancy.NearRangeMemory`: its ``near_m``,
            ``corridor_half_width_m``, ``support_p``, ``support_radius_m``, ``max_hold_s``);
            ``memory_near_m = 0`` turns it off.
        motion_min_speed_mps: the occupancy blob tracker
            (:class:`services.core.occupancy_motion.OccupancyMotion`, one per planner): blobs of the
            present channel moving at least this fast [m/s] are extrapolated at constant velocity
            into the future channels before the clearance check; 0 (the default) turns it off.
        still_scene_s, still_scene_radius_m, still_scene_speed_mps, still_scene_release_s: the
            still scene (:class:`services.core.still_scene.StillScene`, one per planner: its
            ``still_s``, ``radius_m``, ``slow_speed_mps``, ``release_s``; released above
            ``creep_release_speed_mps``): while the ego is slower than ``still_scene_speed_mps``
            and the present occupancy within ``still_scene_radius_m`` has not changed for
            ``still_scene_s`` [s], the future channels there are replaced by the present one (what
            stands is predicted to go on standing), also for ``still_scene_release_s`` [s] as it
            moves off; 0 (the default) turns it off.
        fail_safe_decel_mps2: deceleration of the fail-safe controlled stop [m/s^2] (> 0).
        stop_lookahead_min_m, stop_lookahead_s: pure-pursuit lookahead of the fail-safe stop,
            ``max(min, s * speed)`` [m], [s].
        stopped_speed_mps: below this speed the ego counts as stopped [m/s].
        release_hold_m: while stopped, a candidate whose occupancy clearance is below
            ``min_clearance_m`` is still admissible when it gets no closer to an occupied cell
            than standing still would, less this tolerance [m] (:meth:`Planner._hold_clearance`);
            a negative value (the default) turns the release off. It is off because it measured
            worse: it turned held stops into collisions (the camera sees nothing closer than
            ~4 m, so "no closer to what is seen" is not "safe"; models/README.md).
        creep_after_s: stopped this long, the planner creeps (module docstring) [s]; 0: never.
        creep_trigger_speed_mps: the creep timer runs while the ego is slower than this [m/s]
            (at most ``creep_release_speed_mps``); the default is ``stopped_speed_mps``'s 0.3.
            Higher values also count a crawl: the goal flow's inertia can hold the car at
            0.3-0.5 m/s on a free road, just fast enough never to count as stopped.
        creep_release_speed_mps: creeping ends above this speed [m/s].
        patience_after_s: held by the fail-safe while stopped this long, the planner re-judges
            plans with nothing admissible at ``patience_threshold`` (module docstring) [s];
            0 turns patience off.
        patience_threshold: the occupancy probability from which a cell counts as occupied
            for a patient plan (at least ``occupancy_threshold``).
        brake_latch_s, brake_latch_clearance_m: the brake latch (module docstring): for
            ``brake_latch_s`` [s] after a fail-safe plan, until the ego has stopped, a candidate is
            admissible only with an occupancy clearance of at least ``brake_latch_clearance_m``
            [m]; 0 (the default) turns it off.
        accel_gain_per_s, accel_correction_max_mps2, accel_lag_s: the integral correction of the
            longitudinal command (:class:`services.mpc.accel_observer.AccelObserver`: its
            ``gain_per_s``, ``max_mps2``, ``lag_s``; ``accel_deadband_mps2`` its
            ``deadband_mps2``): the pedal command is the actuation map's for the wanted
            acceleration plus what the car's measured speed says the map misses (a slope), less
            the dead band; ``accel_gain_per_s = 0`` turns it off.
        warm_start: initialise iLQR from the previous chosen controls, shifted by one step.
        solver: ``"ilqr"`` (ours, :func:`services.mpc.ilqr.solve`) or ``"mpc-pytorch"`` (the
            paper's, :func:`services.mpc.reference.solve`; slow, for side-by-side benchmarks).
    """

    ilqr: ILQRConfig = field(default_factory=ILQRConfig)
    w_log_prob: float = 1.0
    w_cost: float = 0.1
    w_route_offset: float = 0.5
    w_progress: float = 0.0
    road_half_width_m: float | None = None
    clearance_fn: ClearanceFn | None = None
    min_clearance_m: float = 0.3
    occupancy_threshold: float = 0.6
    near_range_m: float = 8.0
    near_occupancy_threshold: float = 0.5
    clearance_extension_s: float = 1.0
    clearance_speed_margin_s: float = 0.0
    clearance_horizon_s: float = 0.0
    w_clearance: float = 0.0
    comfort_clearance_m: float = 2.0
    comfort_time_gap_s: float = 0.5
    footprint: EgoFootprint = field(default_factory=EgoFootprint)
    body_front_m: float = 3.55
    body_rear_m: float = 0.85
    body_half_width_m: float = 0.85
    recovery_slack_m: float = 0.3
    swept_path_allowance: float = 0.0
    front_margin_m: float = 1.0
    memory_near_m: float = 0.0
    memory_support_p: float = 0.2
    memory_support_radius_m: float = 2.0
    memory_corridor_half_width_m: float = 2.0
    memory_max_hold_s: float = 10.0
    motion_min_speed_mps: float = 0.0
    still_scene_s: float = 0.0
    still_scene_radius_m: float = 15.0
    still_scene_speed_mps: float = 1.0
    still_scene_release_s: float = 3.0
    fail_safe_decel_mps2: float = 2.5
    stop_lookahead_min_m: float = 4.0
    stop_lookahead_s: float = 1.0
    stopped_speed_mps: float = 0.3
    release_hold_m: float = -1.0
    creep_after_s: float = 2.0
    creep_trigger_speed_mps: float = 0.3
    creep_release_speed_mps: float = 2.0
    patience_after_s: float = 0.0
    patience_threshold: float = 0.8
    brake_latch_s: float = 0.0
    brake_latch_clearance_m: float = 1.0
    accel_gain_per_s: float = 0.0
    accel_correction_max_mps2: float = 2.0
    accel_lag_s: float = 0.2
    accel_deadband_mps2: float = 0.0
    warm_start: bool = True
    solver: str = "ilqr"

    def __post_init__(self) -> None:
        if self.solver not in ("ilqr", "mpc-pytorch"):
            raise ValueError(f"solver must be 'ilqr' or 'mpc-pytorch', got {self.solver!r}")
        for name in ("occupancy_threshold", "near_occupancy_threshold", "patience_threshold"):
            value = getattr(self, name)
            if not (0.0 < value <= 1.0):
                raise ValueError(f"{name} must be in (0, 1], got {value}")
        if not (math.isfinite(self.fail_safe_decel_mps2) and self.fail_safe_decel_mps2 > 0.0):
            raise ValueError(f"fail_safe_decel_mps2 must be positive, got {self.fail_safe_decel_mps2}")
        require_non_negative(
            self,
            (
                "w_log_prob",
                "w_cost",
                "w_route_offset",
                "w_progress",
                "w_clearance",
                "comfort_clearance_m",
                "comfort_time_gap_s",
                "min_clearance_m",
                "clearance_extension_s",
                "body_front_m",
                "body_rear_m",
                "body_half_width_m",
                "recovery_slack_m",
                "swept_path_allowance",
                "front_margin_m",
                "near_range_m",
                "memory_near_m",
                "memory_support_p",
                "memory_support_radius_m",
                "memory_corridor_half_width_m",
                "memory_max_hold_s",
                "motion_min_speed_mps",
                "still_scene_s",
                "still_scene_radius_m",
                "still_scene_speed_mps",
                "still_scene_release_s",
                "stop_lookahead_min_m",
                "stop_lookahead_s",
                "stopped_speed_mps",
                "creep_after_s",
                "creep_trigger_speed_mps",
                "creep_release_speed_mps",
                "patience_after_s",
                "brake_latch_s",
                "brake_latch_clearance_m",
                "accel_gain_per_s",
                "accel_correction_max_mps2",
                "accel_lag_s",
                "accel_deadband_mps2",
            ),
        )
        if self.creep_trigger_speed_mps > self.creep_release_speed_mps:
            raise ValueError(
                f"creep_trigger_speed_mps ({self.creep_trigger_speed_mps}) must not exceed "
                f"creep_release_speed_mps ({self.creep_release_speed_mps})"
            )
        if self.patience_threshold < self.occupancy_threshold:
            raise ValueError(
                f"patience_threshold ({self.patience_threshold}) must not be below "
                f"occupancy_threshold ({self.occupancy_threshold})"
            )
        if not math.isfinite(self.release_hold_m):
            raise ValueError(f"release_hold_m must be finite, got {self.release_hold_m}")
        if self.road_half_width_m is not None and not (
            math.isfinite(self.road_half_width_m) and self.road_half_width_m > 0.0
        ):
            raise ValueError(f"road_half_width_m must be positive, got {self.road_half_width_m}")


def goal_set_from_frenet(route: Route, frenet: np.ndarray, log_prob: np.ndarray | None = None) -> GoalSet:
    """Build a :class:`GoalSet` from Frenet goals ``(K, 4)`` ``[s_m, d_m, speed_mps, dyaw_rad]``.

    The Cartesian goals are ``frenet_to_states`` on the route's cubic spline; ``log_prob``
    defaults to zeros.
    """
    f = np.asarray(frenet, dtype=float).reshape(-1, 4)
    path = CubicSplinePath(route.waypoints_xy_m)
    lp = np.zeros(f.shape[0]) if log_prob is None else np.asarray(log_prob, dtype=float)
    return GoalSet(frenet=f, cartesian=frenet_to_states(path, f), log_prob=lp)


@dataclass(frozen=True)
class _RouteFit:
    """The candidates against the route, each ``(K,)``: largest and mean |lateral offset| of the
    rear axle [m], progress ``s_N - s_0`` [m], largest body-corner |offset| [m], in the road band."""

    max_offset: np.ndarray
    mean_offset: np.ndarray
    progress: np.ndarray
    body_max: np.ndarray
    in_band: np.ndarray


@dataclass(frozen=True)
class _ClearanceChecks:
    """The candidates against obstacles: ``admissible``, ``clearance`` [m], ``soft_penalty`` and
    ``static_ok`` ``(K,)``; the occupancy as checked (after tracking, memory and near boost) and
    the extended states it was checked on (None without occupancy)."""

    admissible: np.ndarray
    clearance: np.ndarray
    soft_penalty: np.ndarray
    static_ok: np.ndarray
    occupancy: OccupancyGrid | None
    extended: np.ndarray | None


def _check_goals(goals: GoalSet) -> None:
    """``ValueError`` for an empty goal set or non-finite goal log-probabilities."""
    if len(goals) == 0:
        raise ValueError("goal set is empty")
    if not np.all(np.isfinite(goals.log_prob)):
        raise ValueError("goal log-probabilities must be finite")


def _choose(
    admissible: np.ndarray, scores: np.ndarray, fit: _RouteFit, clearance: np.ndarray, *, creeping: bool
) -> int:
    """Index of the chosen candidate: the best-scoring admissible one (creeping: the most progress,
    the score breaking ties); with none admissible the least bad (largest clearance, then
    smallest body offset)."""
    if admissible.any():
        candidates = np.flatnonzero(admissible)
        if creeping:  # most progress first, the score breaks ties
            order = np.lexsort((-scores[candidates], -fit.progress[candidates]))
            return int(candidates[order[0]])
        return int(candidates[np.argmax(scores[candidates])])
    return int(np.lexsort((fit.body_max, -np.minimum(clearance, 1e9)))[0])


class Planner:
    """Goals -> trajectories -> choice -> control, for one vehicle (it keeps a warm start).

    Args:
        config: planner settings (default :class:`PlannerConfig`).
        actuation: the physical -> normalised command map (default ``ActuationMap.shipped()``:
            ``models/actuation.json`` if present, else the defaults; loaded on first use of :meth:`act`).

    >>> import numpy as np
    >>> from services.core.types import EgoState, GoalSet, Route
    >>> route = Route(np.column_stack([np.arange(0.0, 40.0, 2.0), np.zeros(20)]))
    >>> goals = GoalSet(frenet=np.zeros((2, 4)), cartesian=[[12.0, 0.0, 6.0, 0.0], [12.0, 9.0, 6.0, 0.0]],
    ...                 log_prob=[0.0, 0.0])
    >>> plan = Planner().plan(EgoState(0.0, 0.0, 6.0, 0.0), route, goals)
    >>> plan.chosen, plan.admissible.tolist()
    (0, [True, False])
    """

    _RUN_STATE = (
        "_previous_controls",
        "_stopped_s",
        "_creeping",
        "_held_s",
        "_last_fail_safe",
        "_last_time_s",
        "_latch_left_s",
    )
    """What :meth:`plan` changes from one call to the next (besides the memory, the tracker and
    the longitudinal correction); :meth:`warmup` keeps it."""

    def __init__(self, config: PlannerConfig | None = None, actuation: ActuationMap | None = None) -> None:
        self.config = config or PlannerConfig()
        self._actuation = actuation
        self._previous_controls: np.ndarray | None = None
        self._path: CubicSplinePath | None = None
        self._path_waypoints: np.ndarray | None = None
        self._stopped_s = 0.0
        self._creeping = False
        self._held_s = 0.0
        self._last_fail_safe = False
        self._last_time_s: float | None = None
        self._latch_left_s = 0.0
        self._memory = NearRangeMemory(
            near_m=self.config.memory_near_m,
            support_p=self.config.memory_support_p,
            support_radius_m=self.config.memory_support_radius_m,
            corridor_half_width_m=self.config.memory_corridor_half_width_m,
            max_hold_s=self.config.memory_max_hold_s,
        )
        self._motion = OccupancyMotion(
            threshold=self.config.occupancy_threshold, min_speed_mps=self.config.motion_min_speed_mps
        )
        self._still = StillScene(
            still_s=self.config.still_scene_s,
            radius_m=self.config.still_scene_radius_m,
            threshold=self.config.occupancy_threshold,
            slow_speed_mps=self.config.still_scene_speed_mps,
            release_s=self.config.still_scene_release_s,
            release_speed_mps=self.config.creep_release_speed_mps,
        )
        self._accel = AccelObserver(
            gain_per_s=self.config.accel_gain_per_s,
            max_mps2=self.config.accel_correction_max_mps2,
            lag_s=self.config.accel_lag_s,
            deadband_mps2=self.config.accel_deadband_mps2,
        )

    @property
    def still_scene(self) -> bool:
        """Whether the last plan judged the future channels as a still scene (``still_scene_s``)."""
        return self._still.active

    @property
    def accel_correction_mps2(self) -> float:
        """The longitudinal correction ``o`` [m/s^2] of the next command (0 while it is off)."""
        return self._accel.offset_mps2

    @property
    def actuation(self) -> ActuationMap:
        """The actuation map in use."""
        if self._actuation is None:
            self._actuation = ActuationMap.shipped()
        return self._actuation

    def warmup(self) -> None:
        """Compile (or load from cache) the iLQR and spline kernels with one tiny plan; keeps no state."""
        route = Route(np.array([[0.0, 0.0], [10.0, 0.0], [20.0, 0.0]]))
        goals = GoalSet(frenet=np.zeros((1, 4)), cartesian=[[5.0, 0.0, 2.0, 0.0]], log_prob=[0.0])
        saved = {name: getattr(self, name) for name in self._RUN_STATE}
        accel = copy.copy(self._accel)
        self.plan(EgoState(0.0, 0.0, 2.0, 0.0), route, goals)
        for name, value in saved.items():
            setattr(self, name, value)
        self._accel = accel

    def reset(self) -> None:
        """Forget the warm start, the stop timer and the occupancy memory (e.g. at a new episode)."""
        self._previous_controls = None
        self._memory.reset()
        self._motion.reset()
        self._still.reset()
        self._stopped_s = 0.0
        self._creeping = False
        self._held_s = 0.0
        self._last_fail_safe = False
        self._last_time_s = None
        self._latch_left_s = 0.0
        self._accel.reset()

    def _update_creep(self, speed_mps: float, time_s: float | None) -> bool:
        """Advance the stop and hold timers by the time since the last plan; True while creeping."""
        cfg = self.config
        if time_s is None or self._last_time_s is None or time_s < self._last_time_s:
            elapsed = cfg.ilqr.dt_s
        else:
            elapsed = time_s - self._last_time_s
        self._last_time_s = time_s
        if speed_mps > cfg.creep_release_speed_mps:
            self._held_s = 0.0
        elif speed_mps < cfg.stopped_speed_mps and self._last_fail_safe:
            self._held_s += elapsed
        if speed_mps < cfg.creep_trigger_speed_mps:
            self._stopped_s += elapsed
        else:
            self._stopped_s = 0.0
        if cfg.creep_after_s <= 0.0:
            self._creeping = False
        elif self._stopped_s >= cfg.creep_after_s:
            self._creeping = True
        elif speed_mps > cfg.creep_release_speed_mps:
            self._creeping = False
        return self._creeping

    def warm_start_controls(self) -> np.ndarray | None:
        """The initial guess the next :meth:`plan` will use, ``(N, 2)``, or None for a cold start."""
        prev = self._previous_controls
        if not self.config.warm_start or prev is None or prev.shape[0] != self.config.ilqr.horizon:
            return None
        return np.concatenate([prev[1:], prev[-1:]], axis=0)

    def _route_path(self, route: Route) -> CubicSplinePath:
        wp = route.waypoints_xy_m
        if self._path is None or self._path_waypoints is None or not np.array_equal(wp, self._path_waypoints):
            self._path = CubicSplinePath(wp)
            self._path_waypoints = wp.copy()
        return self._path

    def plan(
        self,
        ego: EgoState,
        route: Route,
        goals: GoalSet,
        occupancy: OccupancyGrid | None = None,
        time_s: float | None = None,
    ) -> Plan:
        """Solve for every goal, score the candidates and choose one (see the module docstring).

        ``occupancy``: the predicted occupancy of other road users (the goal set's), if any.
        ``time_s``: the observation's time [s] for the creep timer (None: one ``ilqr.dt_s`` per call).

        Raises:
            ValueError: for an empty goal set, non-finite ego state, goals or log-probabilities.
        """
        cfg = self.config
        _check_goals(goals)
        x0 = ego.as_array()
        path = self._route_path(route)
        sol = self._solve(x0, goals, path)
        fit = self._route_fit(sol.states, path, route)
        checks = self._clearance_checks(sol.states, x0, fit.in_band, occupancy, time_s)
        scores = (
            cfg.w_log_prob * goals.log_prob
            - cfg.w_cost * sol.costs
            - cfg.w_route_offset * fit.mean_offset
            + cfg.w_progress * fit.progress
            - checks.soft_penalty
        )
        creeping = self._update_creep(ego.speed_mps, time_s)
        self._accel.update(time_s, ego.speed_mps)
        admissible, patient = self._patient_admissible(checks, fit.in_band)
        if cfg.brake_latch_s > 0.0 and not admissible.any():  # a normal-rule fail-safe arms the latch
            self._latch_left_s = cfg.brake_latch_s + cfg.ilqr.dt_s
        admissible = self._latched(admissible, checks.clearance, ego.speed_mps, patient)
        fail_safe = not admissible.any()
        self._last_fail_safe = fail_safe
        stop_decel, stop_steer = self._stop(x0, path, checks.occupancy) if fail_safe else (0.0, 0.0)
        chosen = _choose(admissible, scores, fit, checks.clearance, creeping=creeping)
        # the stop is not a candidate: after a fail-safe the next solve starts cold
        self._previous_controls = None if fail_safe else sol.controls[chosen].copy()
        return Plan(
            states=sol.states,
            controls=sol.controls,
            costs=sol.costs,
            goal_log_prob=goals.log_prob,
            max_route_offset_m=fit.max_offset,
            admissible=admissible,
            chosen=chosen,
            iterations=int(sol.iterations.max()),
            converged=bool(sol.converged.all()),
            solve_time_ms=sol.solve_time_ms,
            dt_s=cfg.ilqr.dt_s,
            scores=scores,
            clearance_m=checks.clearance,
            fail_safe=fail_safe,
            stop_decel_mps2=stop_decel,
            stop_steer_rad=stop_steer,
            creeping=creeping and not fail_safe,
            patient=patient,
        )

    def _solve(self, x0: np.ndarray, goals: GoalSet, path: CubicSplinePath) -> ilqr.ILQRSolution:
        """The K candidate trajectories from ``x0`` to the goals, by the configured solver (ours
        warm-started from the last plan, or the reference ``mpc-pytorch`` one), with the lane
        reference along ``path`` when the running lane cost is on."""
        cfg = self.config
        lane = self.lane_reference(x0, goals, path) if cfg.ilqr.w_lane_per_m2 > 0.0 else None
        if cfg.solver == "mpc-pytorch":
            from services.mpc import reference

            return reference.solve(x0, goals.cartesian, cfg.ilqr, lane=lane)
        return ilqr.solve(x0, goals.cartesian, cfg.ilqr, u_init=self.warm_start_controls(), lane=lane)

    def lane_reference(self, x0: np.ndarray, goals: GoalSet, path: CubicSplinePath) -> np.ndarray:
        """The running lane cost's reference ``(K, N + 1, 4)`` ``[r_x_m, r_y_m, n_x, n_y]``.

        For goal ``k`` at Frenet ``(s_g, d_g)`` and the ego at ``(s_0, d_0)``, state ``j`` (time
        ``t = j dt``, horizon ``T``) refers to the route point at ``s_j = s_0 + v_0 t + a t^2 / 2``
        with ``a = 2 (s_g - s_0 - v_0 T) / T^2`` (constant acceleration from the ego's speed,
        covering the goal's progress in the horizon; held at ``s_0`` or beyond when the goal lies
        behind, never past the goal and never going back once a braking schedule has stopped),
        offset to ``d_j = d_0 + (d_g - d_0) (s_j - s_0) / (s_g - s_0)`` along the route's
        unit normal ``n(s_j)`` there: so the cost measures how far each state is from the lane
        line that runs from the ego to its goal, not from the route's centre line, and a goal
        off the centre (overtaking, a stop at the kerb) costs nothing for being there.
        """
        n = self.config.ilqr.horizon
        dt = self.config.ilqr.dt_s
        s0, d0 = (float(v) for v in path.to_frenet(x0[:2]))
        s_goal, d_goal = path.to_frenet(goals.cartesian[:, :2])  # on this planner's own spline
        s_goal, d_goal = s_goal[:, None], d_goal[:, None]
        t = np.arange(n + 1)[None, :] * dt
        horizon_s = n * dt
        v0 = max(float(x0[2]), 0.0)
        accel = 2.0 * (s_goal - s0 - v0 * horizon_s) / horizon_s**2
        s = np.maximum.accumulate(np.maximum(s0 + v0 * t + 0.5 * accel * t * t, s0), axis=1)
        s = np.minimum(s, np.maximum(s_goal, s0))  # a braking schedule stops at its goal
        span = s_goal - s0  # s stays at s0 when span <= 0, so only a positive span divides
        frac = np.divide(s - s0, span, out=np.ones_like(s), where=span > 1e-6)
        d = d0 + (d_goal - d0) * np.clip(frac, 0.0, 1.0)
        centre, tangent = path.frame(s)
        normal = np.stack([-tangent[..., 1], tangent[..., 0]], axis=-1)
        return np.concatenate([centre + d[..., None] * normal, normal], axis=-1)

    def _route_fit(self, states: np.ndarray, path: CubicSplinePath, route: Route) -> _RouteFit:
        """How the candidates ``states (K, N + 1, 4)`` lie along the route: lateral offsets [m],
        progress [m] and whether their bodies stay in the road band."""
        cfg = self.config
        k = states.shape[0]
        s_along, d = path.to_frenet(states[..., :2])
        abs_d = np.abs(d.reshape(k, -1))
        max_offset = abs_d.max(axis=1)
        mean_offset = abs_d.mean(axis=1)
        progress = s_along.reshape(k, -1)[:, -1] - s_along.reshape(k, -1)[:, 0]
        half_width = route.road_half_width_m if cfg.road_half_width_m is None else cfg.road_half_width_m
        body = self._body_offsets(states, path)  # (K, N + 1): max |d| over the body corners
        body_max = body.max(axis=1)
        if cfg.swept_path_allowance > 0.0:
            beyond = body - cfg.swept_path_allowance * self._swept_widening(path, s_along.reshape(body.shape))
        else:
            beyond = body
        in_band = beyond.max(axis=1) <= np.maximum(half_width, beyond[:, 0] + cfg.recovery_slack_m)
        return _RouteFit(
            max_offset=max_offset,
            mean_offset=mean_offset,
            progress=progress,
            body_max=body_max,
            in_band=in_band,
        )

    def _clearance_checks(
        self,
        states: np.ndarray,
        x0: np.ndarray,
        in_band: np.ndarray,
        occupancy: OccupancyGrid | None,
        time_s: float | None,
    ) -> _ClearanceChecks:
        """Admissibility of the candidates ``states (K, N + 1, 4)`` in the road band (``in_band``)
        against the static clearance hook and the (tracked, remembered, near-boosted) occupancy,
        with their clearances [m] and soft clearance costs."""
        cfg = self.config
        k = states.shape[0]
        admissible = in_band.copy()
        clearance = np.full(k, np.inf)
        soft_penalty = np.zeros(k)
        static_ok = np.ones(k, dtype=bool)
        extended = None
        if cfg.clearance_fn is not None:
            static = np.asarray(cfg.clearance_fn(states), dtype=float).reshape(-1)
            if static.shape != (k,):
                raise ValueError(f"clearance_fn must return shape ({k},), got {static.shape}")
            static_ok = static >= cfg.min_clearance_m
        if occupancy is not None:
            occupancy = self._still.update(occupancy, float(x0[2]), time_s)
            occupancy = self._motion.update(occupancy, time_s)
            occupancy = self._near_boosted(self._memory.fuse(occupancy, time_s))
            extended = self._extended(states)
            clearance = self._clearance(extended, occupancy)
            admissible &= clearance >= self._hold_clearance(x0, occupancy)
            soft_penalty = self._soft_clearance_penalty(extended, occupancy)
        admissible &= static_ok
        if cfg.clearance_fn is not None:
            clearance = np.minimum(clearance, static)
        return _ClearanceChecks(
            admissible=admissible,
            clearance=clearance,
            soft_penalty=soft_penalty,
            static_ok=static_ok,
            occupancy=occupancy,
            extended=extended,
        )

    def _patient_admissible(self, checks: _ClearanceChecks, in_band: np.ndarray) -> tuple[np.ndarray, bool]:
        """``(admissible (K,), patient)``: the checks' admissibility, or, with nothing admissible
        while the patience rule applies, the re-judgement against the confident occupancy only."""
        cfg = self.config
        admissible = checks.admissible
        if not admissible.any() and self._patient() and checks.occupancy is not None:
            lenient = self._clearance(checks.extended, checks.occupancy, threshold=cfg.patience_threshold)
            admissible = in_band & checks.static_ok & (lenient >= cfg.min_clearance_m)
            return admissible, bool(admissible.any())
        return admissible, False

    def _latched(
        self, admissible: np.ndarray, clearance_m: np.ndarray, speed_mps: float, patient: bool
    ) -> np.ndarray:
        """``admissible`` less the candidates closer than ``brake_latch_clearance_m`` to occupancy
        while the brake latch holds (module docstring); counts the latch down by one step."""
        cfg = self.config
        if self._latch_left_s <= 0.0:
            return admissible
        self._latch_left_s -= cfg.ilqr.dt_s
        if speed_mps < cfg.stopped_speed_mps or patient:
            self._latch_left_s = 0.0
            return admissible
        return admissible & (clearance_m >= cfg.brake_latch_clearance_m)

    def _patient(self) -> bool:
        """Whether the patience rule applies now (held by the fail-safe for ``patience_after_s``)."""
        cfg = self.config
        return cfg.patience_after_s > 0.0 and self._held_s >= cfg.patience_after_s

    def _hold_clearance(self, x0: np.ndarray, occupancy: OccupancyGrid) -> float:
        """The occupancy clearance [m] a candidate needs: ``min_clearance_m``, except while the ego
        is stopped (``speed < stopped_speed_mps``) with less than that around it already, where it
        is ``c_stand - release_hold_m``, ``c_stand`` the clearance of standing still at ``x0``
        over the horizon (the same check as the candidates', future channels included).

        Every candidate starts at ``x0``, so a stopped car whose own position is within
        ``min_clearance_m`` of an occupied cell (a pedestrian beside it, a car that pulled in
        behind, a hallucinated blob at the side) would otherwise find nothing admissible for as
        long as that cell stays: a fail-safe hold that never ends. A candidate that never gets
        closer to any occupied cell than standing still is no less safe than the hold."""
        cfg = self.config
        if cfg.release_hold_m < 0.0 or x0[2] >= cfg.stopped_speed_mps:
            return cfg.min_clearance_m
        n = cfg.ilqr.horizon + int(round(cfg.clearance_extension_s / cfg.ilqr.dt_s))
        standing = np.repeat(np.asarray(x0, dtype=float)[None, None, :], n + 1, axis=1)
        standing[..., 2] = 0.0
        stand = float(self._clearance(standing, occupancy)[0])
        return min(cfg.min_clearance_m, stand - cfg.release_hold_m - 1e-9)

    def _near_boosted(self, occupancy: OccupancyGrid) -> OccupancyGrid:
        """``occupancy`` with the cells closer than ``near_range_m`` ahead counting as occupied
        from ``near_occupancy_threshold`` on: ``p' = min(1, p * occupancy_threshold /
        near_occupancy_threshold)`` there (the network's recall is lowest at short range)."""
        cfg = self.config
        if cfg.near_range_m <= 0.0 or cfg.near_occupancy_threshold >= cfg.occupancy_threshold:
            return occupancy
        xc, _ = occupancy.spec.cell_centres()
        rows = xc < cfg.near_range_m
        if not rows.any():
            return occupancy
        probs = occupancy.probs.copy()
        gain = cfg.occupancy_threshold / cfg.near_occupancy_threshold
        probs[:, rows] = np.minimum(1.0, probs[:, rows] * gain)
        return OccupancyGrid(spec=occupancy.spec, probs=probs, pose=occupancy.pose)

    def _soft_clearance_penalty(self, states: np.ndarray, occupancy: OccupancyGrid) -> np.ndarray:
        """``(K,)`` soft clearance cost ``w_clearance * max(0, comfort_clearance_m - c_soft)``
        of ``states (K, n, 4)``, with ``c_soft`` the clearance (:meth:`_clearance`) whose states
        are each charged ``comfort_time_gap_s * v`` [m]; zeros when ``w_clearance = 0``."""
        cfg = self.config
        if cfg.w_clearance <= 0.0:
            return np.zeros(states.shape[0])
        soft = self._clearance(states, occupancy, speed_margin_s=cfg.comfort_time_gap_s)
        return cfg.w_clearance * np.maximum(0.0, cfg.comfort_clearance_m - soft)

    def _clearance(
        self,
        states: np.ndarray,
        occupancy: OccupancyGrid,
        *,
        speed_margin_s: float | None = None,
        threshold: float | None = None,
    ) -> np.ndarray:
        """``(K,)`` clearance [m] of ``states (K, n, 4)`` against ``occupancy``: the footprint's,
        and, with ``front_margin_m > 0``, that of a disc of radius ``body_half_width_m`` whose
        front reaches ``front_margin_m`` past the bumper (``body_front_m``): the occupancy network
        places a car closer than ~8 m about a metre too far away. ``speed_margin_s``: the
        per-state speed charge [s] (default ``clearance_speed_margin_s``); ``threshold`` the
        occupancy probability from which a cell counts (default ``occupancy_threshold``)."""
        cfg = self.config
        threshold = cfg.occupancy_threshold if threshold is None else threshold
        margin = cfg.clearance_speed_margin_s if speed_margin_s is None else speed_margin_s
        horizon = cfg.clearance_horizon_s if cfg.clearance_horizon_s > 0.0 else None
        clear = occupancy.clearance(
            states,
            cfg.ilqr.dt_s,
            threshold=threshold,
            footprint=cfg.footprint,
            speed_margin_s=margin,
            horizon_s=horizon,
        )
        if cfg.front_margin_m > 0.0:
            radius = max(cfg.body_half_width_m, 0.1)
            front = EgoFootprint(offsets_m=(cfg.body_front_m + cfg.front_margin_m - radius,), radius_m=radius)
            ahead = occupancy.clearance(
                states,
                cfg.ilqr.dt_s,
                threshold=threshold,
                footprint=front,
                speed_margin_s=margin,
                horizon_s=horizon,
            )
            clear = np.minimum(clear, ahead)
        return clear

    def _body_offsets(self, states: np.ndarray, path: CubicSplinePath) -> np.ndarray:
        """``(K, N + 1)`` largest ``|d|`` [m] of the body's four corners (``body_*`` settings) at
        each state ``(K, N + 1, 4)``, by closest-point projection on the route."""
        cfg = self.config
        along = np.array([cfg.body_front_m, cfg.body_front_m, -cfg.body_rear_m, -cfg.body_rear_m])
        across = np.array([cfg.body_half_width_m, -cfg.body_half_width_m] * 2)
        c, s = np.cos(states[..., 3:4]), np.sin(states[..., 3:4])
        x = states[..., 0:1] + along * c - across * s
        y = states[..., 1:2] + along * s + across * c
        _, d = path.to_frenet(np.stack([x, y], axis=-1))
        return np.abs(d).max(axis=-1)

    def _swept_widening(self, path: CubicSplinePath, s_m: np.ndarray) -> np.ndarray:
        """How much further out [m] the outer front corner of a car whose rear axle follows the
        route at arc length ``s_m`` lies than on a straight road (module docstring), same shape."""
        cfg = self.config
        kappa = np.abs(path.curvature(s_m))
        f, w = cfg.body_front_m, cfg.body_half_width_m
        inner = 1.0 + w * kappa
        return f * f * kappa / (np.sqrt(inner * inner + (f * kappa) ** 2) + inner)

    def _extended(self, states: np.ndarray) -> np.ndarray:
        """``states (K, N + 1, 4)`` continued for ``clearance_extension_s`` at the final speed and
        heading (straight, constant speed), ``dt`` apart."""
        cfg = self.config
        steps = int(round(cfg.clearance_extension_s / cfg.ilqr.dt_s))
        if steps <= 0:
            return states
        last = states[:, -1:, :]
        t = cfg.ilqr.dt_s * np.arange(1, steps + 1)[None, :]
        v = np.maximum(last[..., 2], 0.0)
        ext = np.repeat(last, steps, axis=1).copy()
        ext[..., 0] += v * t * np.cos(last[..., 3])
        ext[..., 1] += v * t * np.sin(last[..., 3])
        return np.concatenate([states, ext], axis=1)

    def _stop_rollout(self, x0: np.ndarray, path: CubicSplinePath, decel_mps2: float) -> np.ndarray:
        """States ``(1, N + 1, 4)`` of a stop at ``decel_mps2`` steered along the route by pure pursuit
        (module docstring); steering within the control box."""
        cfg = self.config
        n, dt, wheelbase = cfg.ilqr.horizon, cfg.ilqr.dt_s, cfg.ilqr.wheelbase_m
        lo, hi = cfg.ilqr.u_min[1], cfg.ilqr.u_max[1]
        states = np.empty((1, n + 1, 4))
        x = np.array(x0, dtype=float)
        states[0, 0] = x
        for k in range(n):
            v = max(x[2], 0.0)
            accel = -min(decel_mps2, v / dt)  # stop at zero speed, no reversing
            steer = float(np.clip(self._pursuit_steer(x, path), lo, hi))
            controls = np.array([[[accel, steer]]])
            x = rollout(x, controls, wheelbase, dt)[0, -1]
            states[0, k + 1] = x
        return states

    def _pursuit_steer(self, x: np.ndarray, path: CubicSplinePath) -> float:
        """Pure-pursuit steering [rad] from state ``x`` towards the route point
        ``max(stop_lookahead_min_m, stop_lookahead_s * v)`` ahead of its projection."""
        cfg = self.config
        s0, _ = path.to_frenet(np.asarray(x[:2], dtype=float)[None, :])
        lookahead = max(cfg.stop_lookahead_min_m, cfg.stop_lookahead_s * max(float(x[2]), 0.0))
        target = np.asarray(path.position(float(s0[0]) + lookahead), dtype=float).reshape(2)
        dx, dy = target[0] - x[0], target[1] - x[1]
        y_l = -math.sin(x[3]) * dx + math.cos(x[3]) * dy
        d2 = dx * dx + dy * dy
        return math.atan(2.0 * cfg.ilqr.wheelbase_m * y_l / d2) if d2 > 1e-12 else 0.0

    def _stop(
        self, x0: np.ndarray, path: CubicSplinePath, occupancy: OccupancyGrid | None
    ) -> tuple[float, float]:
        """``(deceleration [m/s^2], first steering [rad])`` of the fail-safe stop along the route."""
        return self._stop_decel(x0, occupancy, path), float(
            np.clip(self._pursuit_steer(x0, path), self.config.ilqr.u_min[1], self.config.ilqr.u_max[1])
        )

    def _stop_decel(
        self, x0: np.ndarray, occupancy: OccupancyGrid | None, path: CubicSplinePath | None = None
    ) -> float:
        """Deceleration of the fail-safe stop [m/s^2]: the controlled ``fail_safe_decel_mps2``
        when stopping at that rate along the route (``path``; wheels straight without one) keeps
        ``min_clearance_m`` from the predicted occupancy; otherwise the hardest the control box
        allows (an emergency stop)."""
        cfg = self.config
        decel = cfg.fail_safe_decel_mps2
        if occupancy is None or x0[2] <= 0.0:
            return decel
        if path is not None:
            states = self._stop_rollout(x0, path, decel)
        else:
            n, dt = cfg.ilqr.horizon, cfg.ilqr.dt_s
            speeds = np.maximum(x0[2] - decel * dt * np.arange(n + 1), 0.0)
            controls = np.zeros((1, n, 2))
            controls[0, :, 0] = np.diff(speeds) / dt
            states = rollout(x0, controls, cfg.ilqr.wheelbase_m, dt)
        clear = self._clearance(states, occupancy)[0]
        return decel if clear >= cfg.min_clearance_m else max(decel, -cfg.ilqr.u_min[0])

    def act(self, plan: Plan, speed_mps: float) -> tuple[NormalisedControl, float, float]:
        """The chosen trajectory's first control as ``(normalised command, accel_mps2, steer_rad)``;
        for a fail-safe plan the stop: ``-stop_decel_mps2`` (0 once stopped), steered along the
        route (``plan.stop_steer_rad``).

        ``speed_mps`` is the ego's current speed (the actuation map depends on it). With the
        longitudinal correction on (``accel_gain_per_s > 0``) the pedal command is the map's for
        ``accel_mps2`` plus the correction (:meth:`AccelObserver.applied_mps2`: never weakening a
        brake); ``accel_mps2`` is what the plan asked for.
        """
        if plan.fail_safe:
            decel = plan.stop_decel_mps2 or self.config.fail_safe_decel_mps2
            moving = speed_mps > 0.05
            accel = -decel if moving else 0.0
            steer = plan.stop_steer_rad if moving else 0.0
            if not moving:  # hold the car: full brake, no creeping off
                self._accel.record(None, speed_mps, 0.0)
                return NormalisedControl(throttle=0.0, brake=1.0, steer=0.0), accel, steer
        else:
            accel, steer = (float(c) for c in plan.controls[plan.chosen, 0])
        offset = self._accel.applied_mps2(accel)
        self._accel.record(self._last_time_s, speed_mps, accel, offset)
        return self.actuation.to_normalised(accel + offset, steer, speed_mps), accel, steer
