"""Why an episode failed: stuck intervals, fail-safe streaks, lane invasions, collision geometry
and one primary cause per failed episode.

:class:`EpisodeDiagnosis` is fed every step by :func:`clients.harness.episode.run_episode` and
reads the simulator's privileged state (``env.world``), which is harness-side only and never
reaches the agent. The detection itself is in pure functions (:func:`runs`,
:func:`fail_safe_streaks`, :func:`stuck_intervals`, :func:`collision_geometry`,
:func:`nearest_blocker`, :func:`classify`) that need no simulator.

Steps are the simulator's step counter: step ``k`` is the state at sim time ``k * 0.05 s``
(``Obs.step`` / ``StepInfo.step``). An agent answer "at step k" is the command computed from
the observation of step ``k`` and applied during the step to ``k + 1``; a collision or a lane
invasion "at step k" is detected in the state of step ``k``.

Detections:

* **Stuck interval**: a maximal run of steps with ego speed below :data:`STUCK_SPEED_MPS`
  (0.5 m/s) lasting more than :data:`STUCK_MIN_STEPS` (100 steps, 5 s). It is *blocked* when the
  lane ahead was actually blocked during at least half of its last 5 s: an NPC vehicle or a
  pedestrian in the ego's route corridor (``|d| <`` its half width + 1.35 m) with its near end
  at most :data:`BLOCK_GAP_M` (8 m) ahead of the ego's front bumper, an occupied crosswalk on
  the route within that distance, or a junction lane the ego asked a ticket for and was not
  granted / must yield on (stop point within that distance). ``blocker`` is the most frequent
  of those (``"vehicle 12"``, ``"pedestrian 3"``, ``"crosswalk 4"``, ``"junction 57: no
  ticket"``, ``"junction 57: yield"``), else None; a vehicle that stands because it yields to
  the ego at a junction (its nearest conflict zone waits for the ego's ticket) is labelled
  ``"vehicle 12 (yields to the ego)"``: the two wait for each other, a deadlock. A vehicle
  standing in front of the ego (its centre less than :data:`BLOCK_GAP_M` + its half length ahead
  of the ego's front bumper and within 4 m to either side, heading at least 30 degrees away from
  the ego's) because the object it follows is the ego's own body (``Traffic.lead_is_ego``) also
  blocks, labelled ``"vehicle 12 (stopped by the ego's body)"``: the ego took a junction out
  of turn and the two stand nose to nose, whether or not the other car is on the route.
* **Fail-safe streak**: a maximal run of consecutive steps whose answer was the harness's
  fail-safe brake (``AgentStep.fail_safe``: the control missed its deadline). Controls the
  services flagged ``fail_safe`` themselves (``AgentStep.service_fail_safe``: no admissible
  plan, stale inputs) are counted separately.
* **Lane invasion**: each new invasion (``StepEvents.lane_invasion``) with its step, kind
  (``off_road`` / ``wrong_side`` / ``solid_line``), the ego's rear-axle position ``x_m, y_m``
  (world) and route arc length ``route_s_m``.
* **Collision geometry**: the first actor the ego overlaps at the collision step, in the frame
  of the ego's **body centre** (the box centre, 1.35 m ahead of the rear axle; x forward, y
  left): the other's centre ``x_m, y_m``, heading relative to the ego's ``rel_heading_rad``
  (wrapped to (-pi, pi]), ``ego_speed_mps``, ``other_speed_mps``, the closing speed
  ``closing_speed_mps = -d|p|/dt`` of their centres (positive when approaching) and the side of
  the ego that was hit (``front`` / ``rear`` / ``left`` / ``right``: the ego box edge nearest to
  the centroid of the two boxes' overlap).

Causes (:data:`CAUSES`; successes have cause None), decided in this order:

``error``
    the agent raised an exception.
``fail_safe``
    a collision or timeout dominated by deadline-miss fail-safe brakes: at least half
    (:data:`DOMINANCE`) of the answers in the window before the failure (2 s before a collision;
    the final stuck interval, or the last 5 s, before a timeout) were harness fail-safe brakes.
``collision_vehicle``, ``collision_pedestrian``
    the episode ended on a collision with that kind of actor. (The simulator has no static
    obstacles: leaving the road is a lane invasion, never a collision, so there is no
    ``collision_static``.)
``service_fail_safe``
    a timeout whose window was dominated by controls the services flagged ``fail_safe``.
``stuck_blocked``
    a timeout that ends in a stuck interval whose lane ahead was blocked (see above).
``stuck_free``
    a timeout that ends in a stuck interval with free road ahead: the imitation "inertia"
    failure.
``slow``
    a timeout while moving (not ending stuck).

``failure_step`` is the collision step, the start of the final stuck interval for a stuck
timeout, the last step for other timeouts and the step the error was raised at.
"""

from __future__ import annotations

import logging
import math
from collections import Counter
from collections.abc import Sequence

import numpy as np

from clients.harness.metrics import INFRASTRUCTURE
from services.core.constants import STEP_S

__all__ = [
    "CAUSES",
    "STEP_S",
    "STUCK_SPEED_MPS",
    "STUCK_MIN_STEPS",
    "BLOCK_GAP_M",
    "DOMINANCE",
    "EpisodeDiagnosis",
    "runs",
    "fail_safe_streaks",
    "stuck_intervals",
    "collision_geometry",
    "world_collision",
    "hit_side",
    "nearest_blocker",
    "lane_blocker",
    "classify",
]

CAUSES = (
    "collision_vehicle",
    "collision_pedestrian",
    "stuck_blocked",
    "stuck_free",
    "slow",
    "fail_safe",
    "service_fail_safe",
    "error",
)
"""The primary-cause vocabulary of failed episodes (see the module docstring)."""

STUCK_SPEED_MPS = 0.5
"""Below this ego speed a step counts as stopped [m/s]."""
STUCK_MIN_STEPS = 100
"""A stopped run is a stuck interval when longer than this many steps (5 s)."""
BLOCK_GAP_M = 8.0
"""An obstacle or stop point at most this far ahead of the front bumper blocks the lane [m]."""
CORRIDOR_MARGIN_M = 1.35
"""Route corridor half width beyond the obstacle's own half width [m] (as the expert's)."""
DOMINANCE = 0.5
"""Fraction of fail-safe answers in the failure window that makes fail-safe the cause."""
COLLISION_WINDOW_STEPS = 40
"""Window of answers before a collision that decides fail-safe dominance (2 s)."""
TIMEOUT_WINDOW_STEPS = 100
"""Window before a moving timeout that decides fail-safe dominance (5 s)."""
BLOCKED_TAIL_STEPS = 100
"""A stuck interval's blocked state is judged over its last this many steps (5 s)."""
BLOCK_CHECK_EVERY = 4
"""While stopped, the lane ahead is checked every this many steps (5 Hz); the steps between
repeat the last answer."""


log = logging.getLogger(__name__)

# --------------------------------------------------------------------------- pure functions


def runs(flags: Sequence[bool] | np.ndarray) -> list[tuple[int, int]]:
    """Maximal runs of True in ``flags`` as ``(start index, length)``."""
    f = np.asarray(flags, dtype=bool)
    if f.size == 0:
        return []
    d = np.diff(np.concatenate([[0], f.view(np.int8), [0]]))
    starts = np.flatnonzero(d == 1)
    ends = np.flatnonzero(d == -1)
    return [(int(a), int(b - a)) for a, b in zip(starts, ends, strict=True)]


def fail_safe_streaks(flags: Sequence[bool] | np.ndarray, first_step: int = 0) -> list[dict]:
    """Consecutive fail-safe answers as ``{"start_step", "steps"}``; ``flags[i]`` is the answer
    at step ``first_step + i``."""
    return [{"start_step": first_step + a, "steps": n} for a, n in runs(flags)]


def stuck_intervals(
    speeds_mps: Sequence[float] | np.ndarray,
    blockers: Sequence[str | None],
    first_step: int = 1,
    speed_mps: float = STUCK_SPEED_MPS,
    min_steps: int = STUCK_MIN_STEPS,
    tail_steps: int = BLOCKED_TAIL_STEPS,
) -> list[dict]:
    """Stuck intervals from per-step ego speeds [m/s] and lane blockers.

    Args:
        speeds_mps: ego speed at steps ``first_step, first_step + 1, ...``.
        blockers: per step, what blocked the lane ahead (a label), or None / ``""`` when the
            lane was free (or was not checked: only stopped steps are).
        speed_mps, min_steps: a run of steps below ``speed_mps`` longer than ``min_steps``.
        tail_steps: the blocked state is judged over the interval's last ``tail_steps``.

    Returns:
        ``{"start_step", "steps", "blocked", "blocker", "blocked_fraction"}`` per interval, in
        order; ``blocked_fraction`` is the fraction of the whole interval's steps that were blocked.
    """
    v = np.asarray(speeds_mps, dtype=float)
    out = []
    for a, n in runs(v < speed_mps):
        if n <= min_steps:
            continue
        labels = [blockers[i] or None for i in range(a, a + n)]
        tail = labels[-tail_steps:]
        blocked_tail = [b for b in tail if b]
        blocked = 2 * len(blocked_tail) >= len(tail)
        blocker = Counter(blocked_tail).most_common(1)[0][0] if blocked else None
        out.append(
            {
                "start_step": first_step + a,
                "steps": n,
                "blocked": bool(blocked),
                "blocker": blocker,
                "blocked_fraction": round(sum(b is not None for b in labels) / n, 3),
            }
        )
    return out


def _wrap(a: float) -> float:
    return math.atan2(math.sin(a), math.cos(a))


def _clip_polygon(poly: np.ndarray, hx: float, hy: float) -> np.ndarray:
    """Sutherland-Hodgman: the part of convex polygon ``poly`` ``(M, 2)`` inside the box
    ``|x| <= hx, |y| <= hy``."""
    pts = [tuple(p) for p in poly]
    for axis, sign, lim in ((0, 1.0, hx), (0, -1.0, hx), (1, 1.0, hy), (1, -1.0, hy)):
        if not pts:
            break
        out = []
        for i, cur in enumerate(pts):
            prev = pts[i - 1]
            c_in = sign * cur[axis] <= lim
            p_in = sign * prev[axis] <= lim
            if c_in != p_in:
                t = (lim - sign * prev[axis]) / (sign * (cur[axis] - prev[axis]))
                out.append((prev[0] + t * (cur[0] - prev[0]), prev[1] + t * (cur[1] - prev[1])))
            if c_in:
                out.append(cur)
        pts = out
    return np.asarray(pts, dtype=float).reshape(-1, 2)


def hit_side(
    ego_len_m: float, ego_wid_m: float, other_xy_m: np.ndarray, other_yaw_rad: float, other_lw_m: tuple
) -> str:
    """Side of the ego box (``front`` / ``rear`` / ``left`` / ``right``) that the other box hits.

    ``other_xy_m`` and ``other_yaw_rad`` are in the ego body-centre frame (x forward, y left),
    ``other_lw_m`` its (length, width) [m]. The side is the ego edge nearest to the centroid of
    the overlap (the other's centre when the boxes only touch)."""
    hx, hy = ego_len_m / 2.0, ego_wid_m / 2.0
    c, s = math.cos(other_yaw_rad), math.sin(other_yaw_rad)
    local = np.array([[1, 1], [1, -1], [-1, -1], [-1, 1]], dtype=float) * 0.5 * np.asarray(other_lw_m)
    corners = np.asarray(other_xy_m, dtype=float) + local @ np.array([[c, s], [-s, c]])
    overlap = _clip_polygon(corners, hx, hy)
    px, py = overlap.mean(axis=0) if len(overlap) else np.asarray(other_xy_m, dtype=float)
    if len(overlap) == 0:  # no overlap: by direction, normalised by the half extents
        if abs(px) / hx >= abs(py) / hy:
            return "front" if px >= 0 else "rear"
        return "left" if py >= 0 else "right"
    to_edge = {"front": hx - px, "rear": hx + px, "left": hy - py, "right": hy + py}
    return min(to_edge, key=to_edge.get)


def collision_geometry(
    kind: str,
    index: int,
    ego_center_xy_m: Sequence[float],
    ego_yaw_rad: float,
    ego_speed_mps: float,
    ego_lw_m: tuple[float, float],
    other_xy_m: Sequence[float],
    other_yaw_rad: float,
    other_speed_mps: float,
    other_lw_m: tuple[float, float],
) -> dict:
    """Relative geometry of a collision in the ego body-centre frame (see the module docstring).

    Args:
        kind, index: the other actor (``"vehicle"`` / ``"pedestrian"``) and its index.
        ego_center_xy_m, ego_yaw_rad, ego_speed_mps, ego_lw_m: ego box centre (world) [m],
            heading [rad], speed along the heading [m/s], (length, width) [m].
        other_*: the same for the other actor.
    """
    c, s = math.cos(ego_yaw_rad), math.sin(ego_yaw_rad)
    dx = float(other_xy_m[0]) - float(ego_center_xy_m[0])
    dy = float(other_xy_m[1]) - float(ego_center_xy_m[1])
    x, y = c * dx + s * dy, -s * dx + c * dy
    rel = _wrap(float(other_yaw_rad) - float(ego_yaw_rad))
    uvx = other_speed_mps * math.cos(other_yaw_rad) - ego_speed_mps * c
    uvy = other_speed_mps * math.sin(other_yaw_rad) - ego_speed_mps * s
    dist = math.hypot(dx, dy)
    closing = -(dx * uvx + dy * uvy) / dist if dist > 1e-6 else math.hypot(uvx, uvy)
    return {
        "kind": kind,
        "index": int(index),
        "frame": "ego body centre, x forward, y left",
        "x_m": round(x, 3),
        "y_m": round(y, 3),
        "rel_heading_rad": round(rel, 4),
        "ego_speed_mps": round(float(ego_speed_mps), 3),
        "other_speed_mps": round(float(other_speed_mps), 3),
        "closing_speed_mps": round(closing, 3),
        "side": hit_side(ego_lw_m[0], ego_lw_m[1], np.array([x, y]), rel, other_lw_m),
    }


def world_collision(world, hits) -> dict:
    """:func:`collision_geometry` of the first of ``hits`` (the simulator's ``CollisionHit`` list of
    one step) from the simulator's privileged ``world``, with ``others``: how many more actors the
    ego overlapped at that step."""
    from clients.sim.pedestrians import PED_LENGTH_M, PED_WIDTH_M, WAIT

    ego = world.ego
    hit = hits[0]
    i = hit.index
    if hit.kind == "pedestrian":
        pd = world.pedestrians
        xy, yaw, lw = pd.xy[i], float(pd.yaw[i]), (PED_LENGTH_M, PED_WIDTH_M)
        v = 0.0 if pd.mode[i] == WAIT else float(pd.speed[i])
    else:
        tr = world.traffic
        xy, yaw, v = tr.xy[i], float(tr.yaw[i]), float(tr.v[i])
        lw = (float(tr.length[i]), float(tr.width[i]))
    geo = collision_geometry(
        hit.kind, i, ego.center(), ego.yaw, ego.v, (ego.length_m, ego.width_m), xy, yaw, v, lw
    )
    geo["others"] = len(hits) - 1
    return geo


def nearest_blocker(candidates: Sequence[tuple[float, str]], gap_m: float = BLOCK_GAP_M) -> str | None:
    """The label of the nearest candidate ``(gap ahead of the front bumper [m], label)`` with
    ``gap <= gap_m``, or None."""
    best = min((c for c in candidates if c[0] <= gap_m), default=None, key=lambda c: c[0])
    return None if best is None else best[1]


def lane_blocker(world, gap_m: float = BLOCK_GAP_M) -> str | None:
    """What blocks the lane ahead of the ego in ``world`` (:class:`clients.sim.world.World`,
    privileged), or None: see the module docstring for the rule."""
    from clients.sim.builder import CROSSWALK_WIDTH_M
    from clients.sim.pedestrians import PED_LENGTH_M, PED_WIDTH_M

    ego, route, s = world.ego, world.route, world.route_s
    front = s + ego.front_offset_m()
    cands: list[tuple[float, str]] = []
    tr, pd = world.traffic, world.pedestrians
    tickets = tr.junctions.ego
    request = getattr(world.ego_input, "request", -1)
    for lane, s0, s1, _after in route.junctions:
        if s1 < front:
            continue
        if s0 - front > gap_m:
            break
        if lane not in tickets:
            if lane == request and s0 >= front - 0.3:
                cands.append((s0 - front, f"junction {lane}: no ticket"))
            break
        stop = s0 + tr.ego_stop_on(lane) - 0.5
        if math.isfinite(stop) and stop > front - 0.5:
            cands.append((stop - front, f"junction {lane}: yield"))
            break
    for cw, s_cw in world.route_crosswalks.items():
        if pd.occupancy[cw] > 0:
            stop = s_cw - CROSSWALK_WIDTH_M / 2.0 - 1.0
            if stop > front - 0.5:
                cands.append((stop - front, f"crosswalk {cw}"))
    # Vehicles and pedestrians: a cheap box prefilter in the ego frame, then one projection onto
    # the route of those left.
    n_tr = tr.n
    xy = np.concatenate([tr.xy.reshape(-1, 2), pd.xy.reshape(-1, 2)])
    if len(xy):
        c, si = math.cos(ego.yaw), math.sin(ego.yaw)
        dx, dy = xy[:, 0] - ego.x, xy[:, 1] - ego.y
        fwd, lat = c * dx + si * dy, -si * dx + c * dy
        near = np.flatnonzero((fwd > -3.0) & (fwd < gap_m + 10.0) & (np.abs(lat) < gap_m + 4.0))
        if len(near):
            half_len = np.concatenate([tr.length, np.full(pd.n, PED_LENGTH_M)])[near] / 2.0
            half_wid = np.concatenate([tr.width, np.full(pd.n, PED_WIDTH_M)])[near] / 2.0
            so, do, _ = route.project_many(xy[near], s - 5.0, s + gap_m + 15.0)
            gap = so - half_len - front
            inside = (np.abs(do) < half_wid + CORRIDOR_MARGIN_M) & (gap > -1.0) & (gap <= gap_m)
            yielding = tr.junctions.yielding_to_ego
            for k in np.flatnonzero(inside):
                i = int(near[k])
                label = f"vehicle {i}" if i < n_tr else f"pedestrian {i - n_tr}"
                if i in yielding:
                    label += " (yields to the ego)"
                cands.append((float(gap[k]), label))
        cands.extend(_stopped_by_the_ego(world, near[near < n_tr], fwd, lat, gap_m))
    return nearest_blocker(cands, gap_m)


def _stopped_by_the_ego(
    world, near: np.ndarray, fwd: np.ndarray, lat: np.ndarray, gap_m: float
) -> list[tuple[float, str]]:
    """Blocker candidates ``(gap [m], label)``: NPC vehicles among ``near`` (indices; ``fwd``, ``lat``
    every actor's centre in the ego frame from its reference point [m]) that stand in front of the
    ego, cross or face it, and follow the ego's body (module docstring)."""
    tr, ego = world.traffic, world.ego
    out = []
    front = ego.front_offset_m()
    for i in near.tolist():
        gap = float(fwd[i]) - front - float(tr.length[i]) / 2.0
        facing = abs(_wrap(float(tr.yaw[i]) - ego.yaw)) >= math.radians(30.0) and abs(lat[i]) < 4.0
        if tr.lead_is_ego[i] and tr.v[i] < 0.1 and facing and -float(tr.length[i]) < gap <= gap_m:
            out.append((max(gap, 0.0), f"vehicle {i} (stopped by the ego's body)"))
    return out


def _dominated(flags: Sequence[bool], lo: int, hi: int, first_step: int, share: float) -> bool:
    """Whether at least ``share`` of ``flags`` over steps ``[lo, hi)`` are True (``flags[i]`` is
    step ``first_step + i``)."""
    a, b = max(lo - first_step, 0), max(min(hi - first_step, len(flags)), 0)
    if b <= a:
        return False
    return sum(bool(f) for f in flags[a:b]) >= share * (b - a)


def classify(
    termination: str,
    steps: int,
    *,
    collision_kind: str | None = None,
    stuck: Sequence[dict] = (),
    fail_safe: Sequence[bool] = (),
    service_fail_safe: Sequence[bool] = (),
    error_step: int | None = None,
    share: float = DOMINANCE,
) -> tuple[str | None, int | None]:
    """``(cause, failure_step)`` of an episode (both None for a success).

    Args:
        termination: ``"success"``, ``"collision"``, ``"timeout"``, ``"error"`` or
            ``"infrastructure"`` (cause ``"infrastructure"``, which is not one of :data:`CAUSES`:
            such episodes are not counted, :mod:`clients.harness.episode`).
        steps: simulator steps run (the last step's index).
        collision_kind: the other party of the collision (``"vehicle"`` / ``"pedestrian"``).
        stuck: the episode's stuck intervals (:func:`stuck_intervals`).
        fail_safe, service_fail_safe: per answer (step 0, 1, ...) whether it was the harness's
            deadline-miss brake / a control the services flagged fail-safe.
        error_step: the step an agent error was raised at (default ``steps``).
    """
    if termination == "success":
        return None, None
    if termination == "error":
        return "error", steps if error_step is None else error_step
    if termination == INFRASTRUCTURE:  # not the agent's failure; not in CAUSES, never counted
        return INFRASTRUCTURE, steps
    if termination == "collision":
        failure = steps
        if _dominated(fail_safe, failure - COLLISION_WINDOW_STEPS, failure, 0, share):
            return "fail_safe", failure
        kind = collision_kind if collision_kind in ("vehicle", "pedestrian") else "vehicle"
        return f"collision_{kind}", failure
    final = stuck[-1] if stuck and stuck[-1]["start_step"] + stuck[-1]["steps"] - 1 >= steps else None
    lo = final["start_step"] if final else steps - TIMEOUT_WINDOW_STEPS
    if _dominated(fail_safe, lo, steps, 0, share):
        return "fail_safe", final["start_step"] if final else steps
    if _dominated(service_fail_safe, lo, steps, 0, share):
        return "service_fail_safe", final["start_step"] if final else steps
    if final is not None:
        return ("stuck_blocked" if final["blocked"] else "stuck_free"), final["start_step"]
    return "slow", steps


# --------------------------------------------------------------------------- accumulator


class EpisodeDiagnosis:
    """Accumulates one episode's diagnosis, step by step.

    Call :meth:`observe` after every simulator step with ``(env, obs, answer, info)``: ``obs``
    the observation the agent answered, ``answer`` its :class:`~clients.harness.agents.AgentStep`
    and ``info`` the step's :class:`~clients.sim.env.StepInfo`; then :meth:`result`. The lane
    blocker is only computed on stopped steps (below :data:`STUCK_SPEED_MPS`), every
    :data:`BLOCK_CHECK_EVERY` of them.
    """

    def __init__(self) -> None:
        self.speeds: list[float] = []
        self.blockers: list[str | None] = []
        self.fail_safe: list[bool] = []
        self.service_fail_safe: list[bool] = []
        self.invasions: list[dict] = []
        self.collision: dict | None = None
        self.broken = False
        self._stopped = 0
        self._blocker = ""

    def observe(self, env, obs, answer, info) -> None:
        """Record one step (see the class docstring). A bug here must not end the episode as
        the agent's error: it is logged once and the diagnosis stops."""
        if self.broken:
            return
        try:
            self._observe(env, answer, info)
        except Exception:
            log.exception("episode diagnosis failed; the record will lack it")
            self.broken = True

    def _observe(self, env, answer, info) -> None:
        world = env.world
        ego = world.ego
        self.fail_safe.append(bool(answer.fail_safe))
        self.service_fail_safe.append(bool(getattr(answer, "service_fail_safe", False)))
        v = float(ego.v)
        self.speeds.append(v)
        if v < STUCK_SPEED_MPS:
            if self._stopped % BLOCK_CHECK_EVERY == 0:
                self._blocker = lane_blocker(world) or ""
            self._stopped += 1
            self.blockers.append(self._blocker)
        else:
            self._stopped = 0
            self.blockers.append(None)
        events = info.events
        if events.lane_invasion:
            self.invasions.append(
                {
                    "step": int(info.step),
                    "kind": events.lane_invasion,
                    "x_m": round(float(ego.x), 3),
                    "y_m": round(float(ego.y), 3),
                    "route_s_m": round(float(world.route_s), 3),
                }
            )
        if events.collisions and self.collision is None:
            self.collision = world_collision(world, events.collisions)

    def result(self, termination: str, steps: int) -> dict:
        """The diagnosis fields of :class:`~clients.harness.metrics.EpisodeRecord` (empty when
        the diagnosis broke)."""
        if self.broken:
            return {}
        stuck = stuck_intervals(self.speeds, self.blockers, first_step=1)
        cause, failure = classify(
            termination,
            steps,
            collision_kind=self.collision["kind"] if self.collision else None,
            stuck=stuck,
            fail_safe=self.fail_safe,
            service_fail_safe=self.service_fail_safe,
        )
        return {
            "failure_step": failure,
            "cause": cause,
            "collision": self.collision,
            "lane_invasions_detail": list(self.invasions),
            "stuck_intervals": stuck,
            "fail_safe_streaks": fail_safe_streaks(self.fail_safe, first_step=0),
            "service_fail_safes": int(sum(self.service_fail_safe)),
        }
