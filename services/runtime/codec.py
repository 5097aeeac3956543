"""Protobuf messages <-> ``services.core`` values: the only module that imports both.

Encoders take core values (numpy-backed dataclasses from :mod:`services.core.types`) and
return protobuf messages; decoders take a message or its serialized bytes and return core
values, **validating** them on the way: every number finite, array lengths consistent, values
within their contract (see the ``MAX_*`` limits and ``SPEED_LIMIT_MPS``). A violation raises
:class:`~services.runtime.errors.DecodeError` whose message names the field, e.g.
``"GoalSet.goals[2].s_m: not finite (nan)"``; unparseable bytes raise it with
``code == CODE_MALFORMED``.

Decoded messages carry their protobuf ``Header`` (:class:`GoalSetMessage.header` etc.), which
the service loop copies into its outputs.

>>> from services.core.types import EgoState
>>> msg = encode_ego_state(EgoState(1.0, 2.0, 3.0, 0.5, time_s=4.0))
>>> decode_ego_state(msg)
EgoState(x_m=1.0, y_m=2.0, speed_mps=3.0, yaw_rad=0.5, time_s=4.0)
"""

from __future__ import annotations

import io
import math
import time
from collections.abc import Iterable, Sequence
from dataclasses import dataclass
from typing import TypeVar

import numpy as np
from google.protobuf.message import DecodeError as _ProtoDecodeError
from google.protobuf.message import Message

from protos.dgp.v1 import (
    control_pb2,
    embedding_pb2,
    error_pb2,
    goals_pb2,
    header_pb2,
    observation_pb2,
    occupancy_pb2,
    plan_pb2,
    sensors_pb2,
    state_pb2,
)
from services.core.camera import CAMERA_FIELDS, CameraLike, CameraModel, camera_problem
from services.core.occupancy import OccupancyGrid, OccupancySpec
from services.core.types import EgoState, GoalSet, NormalisedControl, Plan, Route
from services.runtime.errors import DecodeError
from services.runtime.topics import validate_id

__all__ = [
    "DecodeError",
    "SCHEMA_VERSION",
    "SPEED_LIMIT_MPS",
    "MAX_GOALS",
    "MAX_ROUTE_POINTS",
    "MAX_HORIZON_STEPS",
    "MAX_HISTORY",
    "MAX_EMBEDDING_DIM",
    "MAX_IMAGE_SIDE_PX",
    "MAX_OCCUPANCY_CHANNELS",
    "MAX_OCCUPANCY_SIDE",
    "encode_occupancy",
    "decode_occupancy",
    "GoalSetMessage",
    "PlanMessage",
    "ControlMessage",
    "ObservationMessage",
    "EmbeddingMessage",
    "parse",
    "make_header",
    "answer_header",
    "add_timing",
    "validate_header",
    "encode_ego_state",
    "decode_ego_state",
    "encode_route",
    "decode_route",
    "sniff_encoding",
    "decode_image_file",
    "encode_goal_set",
    "decode_goal_set",
    "encode_plan",
    "decode_plan",
    "encode_control",
    "decode_control",
    "encode_planner_output",
    "decode_planner_output",
    "encode_camera_info",
    "decode_camera_info",
    "encode_image",
    "decode_image",
    "encode_observation",
    "decode_observation",
    "encode_embedding",
    "decode_embedding",
    "decode_error",
]

SCHEMA_VERSION = 1
"""Value of ``Header.schema_version`` this build writes and accepts."""
SPEED_LIMIT_MPS = 100.0
"""Largest |speed| [m/s] accepted in any state or goal (360 km/h)."""
MAX_GOALS = 1024
"""Largest number of goals in a ``GoalSet`` / candidates in a ``Plan``."""
MAX_ROUTE_POINTS = 10_000
"""Largest number of route waypoints."""
MAX_HORIZON_STEPS = 1000
"""Largest number of steps N of a planned trajectory."""
MAX_HISTORY = 1000
"""Largest number of past ego states in an observation or embedding."""
MAX_EMBEDDING_DIM = 65_536
"""Largest embedding dimension."""
MAX_IMAGE_SIDE_PX = 8192
"""Largest image width or height [px]."""
MAX_VEHICLE_ID_CHARS = 64
"""Longest ``Header.vehicle_id`` (the HTTP schema's limit too)."""
HTTP_VEHICLE_PREFIX = "http."
"""Bus vehicle ids of HTTP requests: ``http.<vehicle_id>``. The services keep per-vehicle state
(the mpc's warm start, stop timer and creep state; reset on a new episode), so an HTTP request
must never share it with a vehicle on the bus: with its own namespace, ``vehicle_id: "ego"``
over HTTP is ``http.ego`` on the bus and cannot reset the live ``ego``'s planner, and the mpc
keeps HTTP planners in a pool of their own (`services.mpc.service.VehiclePlanners`), so
that many HTTP vehicle ids cannot push live vehicles out of its planner cache."""

MAX_EPISODE_ID_CHARS = 128
"""Longest ``Header.episode_id``."""
MAX_TIMINGS = 64
"""Most ``Header.timings`` entries (a full pipeline adds about 15; every answer copies them)."""
MAX_STAGE_CHARS = 64
"""Longest ``StageTiming.stage`` name."""
MAX_IMAGE_PIXELS = 4_194_304
"""Largest image area, width x height [px] (2048 x 2048; 12 MiB of RGB). Checked against the
declared size and, for PNG/JPEG, against the file's header before anything is decoded."""
MAX_ROUTE_LENGTH_M = 2_000.0
"""Largest total length of a route's polyline [m]. The services densify a route (perception's
rasteriser every 0.25 m, the splines' knots about every 0.5 m), so its length, not its point
count, sets their work: 2 km is 8 000 points at most. A route ahead is tens of metres."""
PNG_MAGIC = b"\x89PNG\r\n\x1a\n"
"""The first bytes of every PNG file."""
JPEG_MAGIC = b"\xff\xd8\xff"
"""The first bytes of every JPEG file."""
MAX_OCCUPANCY_CHANNELS = 16
"""Largest number of time channels of an ``OccupancyGrid``."""
MAX_OCCUPANCY_SIDE = 512
"""Largest number of cells along either side of an ``OccupancyGrid``."""
MAX_OCCUPANCY_EXTENT_M = 500.0
"""Largest |coordinate| of an ``OccupancyGrid``'s extent [m]."""

M = TypeVar("M", bound=Message)


# --------------------------------------------------------------------------- helpers


def parse(message_type: type[M], payload: bytes | bytearray | memoryview | M) -> M:
    """Parse ``payload`` as ``message_type`` (a message instance is returned as is).

    Raises :class:`DecodeError` (``CODE_MALFORMED``) when the bytes are not such a message.
    """
    if isinstance(payload, message_type):
        return payload
    if isinstance(payload, Message):
        raise DecodeError(
            f"expected a {message_type.DESCRIPTOR.name}, got a {payload.DESCRIPTOR.name}", malformed=True
        )
    try:
        return message_type.FromString(bytes(payload))
    except (_ProtoDecodeError, RuntimeError, ValueError, TypeError) as exc:
        raise DecodeError(
            f"payload ({len(payload)} bytes) is not a valid {message_type.DESCRIPTOR.name}: {exc}",
            malformed=True,
        ) from exc


def _finite(where: str, value: float) -> float:
    v = float(value)
    if not math.isfinite(v):
        raise DecodeError(f"{where}: not finite ({v})")
    return v


def _finite_array(where: str, values: Iterable[float], dtype: type = np.float64) -> np.ndarray:
    arr = np.asarray(values, dtype=dtype)
    if not np.all(np.isfinite(arr)):
        bad = int(np.flatnonzero(~np.isfinite(arr))[0])
        raise DecodeError(f"{where}[{bad}]: not finite ({arr.reshape(-1)[bad]})")
    return arr


def _in_range(where: str, value: float, lo: float, hi: float) -> float:
    v = _finite(where, value)
    if not lo <= v <= hi:
        raise DecodeError(f"{where}: {v} outside [{lo}, {hi}]")
    return v


def _count(where: str, n: int, lo: int, hi: int) -> int:
    if not lo <= n <= hi:
        raise DecodeError(f"{where}: {n} entries, expected {lo}..{hi}")
    return n


def _int_range(where: str, value: int, lo: int, hi: int) -> int:
    if not lo <= value <= hi:
        raise DecodeError(f"{where}: {value} outside {lo}..{hi}")
    return int(value)


# --------------------------------------------------------------------------- headers


def make_header(
    vehicle_id: str,
    *,
    episode_id: str = "",
    sequence: int = 0,
    sim_time_s: float = 0.0,
    send_time_unix_s: float | None = None,
) -> header_pb2.Header:
    """A new header with :data:`SCHEMA_VERSION` (``send_time_unix_s`` defaults to now)."""
    return header_pb2.Header(
        schema_version=SCHEMA_VERSION,
        vehicle_id=validate_id(vehicle_id, "vehicle id"),
        episode_id=episode_id,
        sequence=sequence,
        sim_time_s=sim_time_s,
        send_time_unix_s=time.time() if send_time_unix_s is None else send_time_unix_s,
    )


def answer_header(request: header_pb2.Header) -> header_pb2.Header:
    """Header for a message answering ``request``: same vehicle, episode, sequence, sim time and
    timings so far, this build's schema version, send time now (restamp before sending)."""
    out = header_pb2.Header()
    out.CopyFrom(request)
    out.schema_version = SCHEMA_VERSION
    out.send_time_unix_s = time.time()
    return out


def add_timing(header: header_pb2.Header, stage: str, start_unix_s: float, duration_ms: float) -> None:
    """Append a :class:`StageTiming` ``(stage, start_unix_s, duration_ms)`` to ``header`` in place."""
    header.timings.add(stage=stage, start_unix_s=start_unix_s, duration_ms=duration_ms)


def validate_header(header: header_pb2.Header, where: str = "header") -> header_pb2.Header:
    """Check schema version, vehicle id, the lengths of the ids and of the timings (they are copied
    into every answer: ``MAX_VEHICLE_ID_CHARS``, ``MAX_EPISODE_ID_CHARS``, ``MAX_TIMINGS``,
    ``MAX_STAGE_CHARS``) and that all times are finite; returns ``header``."""
    if header.schema_version != SCHEMA_VERSION:
        raise DecodeError(
            f"{where}.schema_version: {header.schema_version} is not supported (this build reads "
            f"{SCHEMA_VERSION}; 0 means the header is missing)"
        )
    try:
        validate_id(header.vehicle_id, "vehicle id")
    except ValueError as exc:
        raise DecodeError(f"{where}.vehicle_id: {exc}") from None
    for name, limit in (("vehicle_id", MAX_VEHICLE_ID_CHARS), ("episode_id", MAX_EPISODE_ID_CHARS)):
        if len(getattr(header, name)) > limit:
            raise DecodeError(f"{where}.{name}: {len(getattr(header, name))} characters; at most {limit}")
    if len(header.timings) > MAX_TIMINGS:
        raise DecodeError(f"{where}.timings: {len(header.timings)} entries; at most {MAX_TIMINGS}")
    _finite(f"{where}.sim_time_s", header.sim_time_s)
    _finite(f"{where}.send_time_unix_s", header.send_time_unix_s)
    for i, t in enumerate(header.timings):
        if len(t.stage) > MAX_STAGE_CHARS:
            raise DecodeError(
                f"{where}.timings[{i}].stage: {len(t.stage)} characters; at most {MAX_STAGE_CHARS}"
            )
        _finite(f"{where}.timings[{i}].start_unix_s", t.start_unix_s)
        _finite(f"{where}.timings[{i}].duration_ms", t.duration_ms)
    return header


# --------------------------------------------------------------------------- state and route


def encode_ego_state(ego: EgoState, out: state_pb2.EgoState | None = None) -> state_pb2.EgoState:
    """``EgoState`` -> ``dgp.v1.EgoState`` (written into ``out`` when given)."""
    msg = state_pb2.EgoState() if out is None else out
    msg.x_m, msg.y_m, msg.speed_mps, msg.yaw_rad, msg.time_s = (
        float(ego.x_m),
        float(ego.y_m),
        float(ego.speed_mps),
        float(ego.yaw_rad),
        float(ego.time_s),
    )
    return msg


def decode_ego_state(msg: state_pb2.EgoState, where: str = "EgoState") -> EgoState:
    """``dgp.v1.EgoState`` -> ``EgoState``; all finite, ``|speed_mps| <= SPEED_LIMIT_MPS``."""
    return EgoState(
        x_m=_finite(f"{where}.x_m", msg.x_m),
        y_m=_finite(f"{where}.y_m", msg.y_m),
        speed_mps=_in_range(f"{where}.speed_mps", msg.speed_mps, -SPEED_LIMIT_MPS, SPEED_LIMIT_MPS),
        yaw_rad=_finite(f"{where}.yaw_rad", msg.yaw_rad),
        time_s=_finite(f"{where}.time_s", msg.time_s),
    )


def encode_route(route: Route, out: state_pb2.Route | None = None) -> state_pb2.Route:
    """``Route`` -> ``dgp.v1.Route`` (packed x and y arrays)."""
    msg = state_pb2.Route() if out is None else out
    pts = np.asarray(route.waypoints_xy_m, dtype=np.float64)
    msg.x_m[:] = pts[:, 0].tolist()
    msg.y_m[:] = pts[:, 1].tolist()
    msg.road_half_width_m = float(route.road_half_width_m)
    return msg


def decode_route(msg: state_pb2.Route, where: str = "Route") -> Route:
    """``dgp.v1.Route`` -> ``Route``: ``2 <= P <= MAX_ROUTE_POINTS`` finite waypoints, consecutive
    points distinct, total length at most ``MAX_ROUTE_LENGTH_M``, ``road_half_width_m > 0``."""
    n = _count(f"{where}.x_m", len(msg.x_m), 2, MAX_ROUTE_POINTS)
    if len(msg.y_m) != n:
        raise DecodeError(f"{where}: x_m has {n} values but y_m has {len(msg.y_m)}")
    pts = np.empty((n, 2))
    pts[:, 0] = _finite_array(f"{where}.x_m", msg.x_m)
    pts[:, 1] = _finite_array(f"{where}.y_m", msg.y_m)
    steps = np.hypot(*np.diff(pts, axis=0).T)
    if np.any(steps <= 0.0):
        i = int(np.flatnonzero(steps <= 0.0)[0])
        raise DecodeError(f"{where}: waypoints {i} and {i + 1} coincide")
    length = float(steps.sum())
    if length > MAX_ROUTE_LENGTH_M:
        raise DecodeError(f"{where}: the route is {length:.6g} m long; at most {MAX_ROUTE_LENGTH_M:g} m")
    half = _finite(f"{where}.road_half_width_m", msg.road_half_width_m)
    if half <= 0.0:
        raise DecodeError(f"{where}.road_half_width_m: {half} must be > 0")
    return Route(waypoints_xy_m=pts, road_half_width_m=half)


def _decode_history(items: Sequence[state_pb2.EgoState], where: str) -> tuple[EgoState, ...]:
    _count(where, len(items), 0, MAX_HISTORY)
    return tuple(decode_ego_state(s, f"{where}[{i}]") for i, s in enumerate(items))


# --------------------------------------------------------------------------- goals


@dataclass(frozen=True)
class GoalSetMessage:
    """A decoded ``dgp.v1.GoalSet``.

    Attributes:
        header: the message header.
        goals: the K goals (``cartesian[:, 2]`` equals ``frenet[:, 2]``: one speed per goal).
        route: route the Frenet coordinates refer to.
        ego: ego state at the observation.
        model_version: goal model identifier.
        horizon_s: time from the observation to the goals [s].
        occupancy: predicted occupancy of other road users, forwarded from perception (or None).
    """

    header: header_pb2.Header
    goals: GoalSet
    route: Route
    ego: EgoState
    model_version: str = ""
    horizon_s: float = 0.0
    occupancy: OccupancyGrid | None = None


def encode_goal_set(
    header: header_pb2.Header,
    goals: GoalSet,
    route: Route,
    ego: EgoState,
    *,
    model_version: str = "",
    horizon_s: float = 0.0,
    occupancy: OccupancyGrid | occupancy_pb2.OccupancyGrid | None = None,
) -> goals_pb2.GoalSet:
    """Core goals + context -> ``dgp.v1.GoalSet``. Each goal's speed is ``goals.frenet[k, 2]``;
    ``occupancy`` (a core grid, or the message as received, copied without re-encoding) is
    forwarded to the planner."""
    msg = goals_pb2.GoalSet(model_version=model_version, horizon_s=float(horizon_s))
    if occupancy is not None:
        _set_occupancy(msg.occupancy, occupancy)
    msg.header.CopyFrom(header)
    f = np.asarray(goals.frenet, dtype=np.float64).tolist()
    c = np.asarray(goals.cartesian, dtype=np.float64).tolist()
    lp = np.asarray(goals.log_prob, dtype=np.float64).tolist()
    for (s, d, v, dyaw), (x, y, _v, yaw), logp in zip(f, c, lp, strict=True):
        msg.goals.add(s_m=s, d_m=d, speed_mps=v, dyaw_rad=dyaw, x_m=x, y_m=y, yaw_rad=yaw, log_prob=logp)
    encode_route(route, msg.route)
    encode_ego_state(ego, msg.ego)
    return msg


def decode_goal_set(payload: bytes | goals_pb2.GoalSet) -> GoalSetMessage:
    """``dgp.v1.GoalSet`` (message or bytes) -> :class:`GoalSetMessage`, validated:
    ``1 <= K <= MAX_GOALS``, all values finite, ``|speed_mps| <= SPEED_LIMIT_MPS``,
    ``horizon_s >= 0``, valid header, route and ego state."""
    msg = parse(goals_pb2.GoalSet, payload)
    header = validate_header(msg.header, "GoalSet.header")
    k = _count("GoalSet.goals", len(msg.goals), 1, MAX_GOALS)
    raw = np.array(
        [(g.s_m, g.d_m, g.speed_mps, g.dyaw_rad, g.x_m, g.y_m, g.yaw_rad, g.log_prob) for g in msg.goals],
        dtype=np.float64,
    ).reshape(k, 8)
    if not np.all(np.isfinite(raw)):
        i, j = (int(a[0]) for a in np.nonzero(~np.isfinite(raw)))
        name = ("s_m", "d_m", "speed_mps", "dyaw_rad", "x_m", "y_m", "yaw_rad", "log_prob")[j]
        raise DecodeError(f"GoalSet.goals[{i}].{name}: not finite ({raw[i, j]})")
    if np.any(np.abs(raw[:, 2]) > SPEED_LIMIT_MPS):
        i = int(np.flatnonzero(np.abs(raw[:, 2]) > SPEED_LIMIT_MPS)[0])
        raise DecodeError(f"GoalSet.goals[{i}].speed_mps: {raw[i, 2]} outside +-{SPEED_LIMIT_MPS}")
    horizon = _finite("GoalSet.horizon_s", msg.horizon_s)
    if horizon < 0.0:
        raise DecodeError(f"GoalSet.horizon_s: {horizon} must be >= 0")
    goals = GoalSet(frenet=raw[:, 0:4], cartesian=raw[:, [4, 5, 2, 6]], log_prob=raw[:, 7])
    return GoalSetMessage(
        header=header,
        goals=goals,
        route=decode_route(msg.route, "GoalSet.route"),
        ego=decode_ego_state(msg.ego, "GoalSet.ego"),
        model_version=msg.model_version,
        horizon_s=horizon,
        occupancy=decode_occupancy(msg.occupancy, "GoalSet.occupancy") if msg.HasField("occupancy") else None,
    )


# --------------------------------------------------------------------------- plan


@dataclass(frozen=True)
class PlanMessage:
    """A decoded ``dgp.v1.Plan``: its header and the core :class:`~services.core.types.Plan`
    (``scores`` always has K entries; trajectories travel as float32)."""

    header: header_pb2.Header
    plan: Plan


def encode_plan(header: header_pb2.Header, plan: Plan) -> plan_pb2.Plan:
    """Core ``Plan`` -> ``dgp.v1.Plan`` (one ``Trajectory`` per candidate, float32 arrays)."""
    states = np.asarray(plan.states, dtype=np.float32)
    controls = np.asarray(plan.controls, dtype=np.float32)
    k = states.shape[0]
    scores = np.asarray(plan.scores, dtype=np.float64).reshape(-1)
    scores = scores if scores.shape[0] == k else np.zeros(k)
    msg = plan_pb2.Plan(chosen_index=int(plan.chosen), dt_s=float(plan.dt_s))
    msg.header.CopyFrom(header)
    msg.status.iterations = int(plan.iterations)
    msg.status.converged = bool(plan.converged)
    msg.status.solve_time_ms = float(plan.solve_time_ms)
    costs = np.asarray(plan.costs, dtype=np.float64).tolist()
    logp = np.asarray(plan.goal_log_prob, dtype=np.float64).tolist()
    offset = np.asarray(plan.max_route_offset_m, dtype=np.float64).tolist()
    admissible = np.asarray(plan.admissible, dtype=bool).tolist()
    for i in range(k):
        st, ct = states[i].T.tolist(), controls[i].T.tolist()
        msg.candidates.add(
            x_m=st[0],
            y_m=st[1],
            speed_mps=st[2],
            yaw_rad=st[3],
            accel_mps2=ct[0],
            steer_rad=ct[1],
            cost=costs[i],
            goal_log_prob=logp[i],
            max_route_offset_m=offset[i],
            admissible=admissible[i],
            score=float(scores[i]),
        )
    return msg


_STATE_NAMES = ("x_m", "y_m", "speed_mps", "yaw_rad")
_SCALAR_NAMES = ("cost", "goal_log_prob", "max_route_offset_m", "score")
_TRAJ_LENGTHS = (
    *((name, 1, "N + 1") for name in _STATE_NAMES),
    ("accel_mps2", 0, "N"),
    ("steer_rad", 0, "N"),
)


def decode_plan(payload: bytes | plan_pb2.Plan) -> PlanMessage:
    """``dgp.v1.Plan`` -> :class:`PlanMessage`, validated: ``1 <= K <= MAX_GOALS`` candidates of
    the same horizon ``1 <= N <= MAX_HORIZON_STEPS`` (N + 1 states, N controls), finite values,
    ``chosen_index < K``, ``dt_s > 0``."""
    msg = parse(plan_pb2.Plan, payload)
    header = validate_header(msg.header, "Plan.header")
    k = _count("Plan.candidates", len(msg.candidates), 1, MAX_GOALS)
    n = len(msg.candidates[0].accel_mps2)
    _count("Plan.candidates[0].accel_mps2", n, 1, MAX_HORIZON_STEPS)
    cands = msg.candidates
    for i, c in enumerate(cands):
        for name, expected, label in _TRAJ_LENGTHS:
            got = len(getattr(c, name))
            if got != n + expected:
                raise DecodeError(
                    f"Plan.candidates[{i}].{name}: {got} values, expected {label} = {n + expected}"
                )
    states = np.array([[c.x_m[:], c.y_m[:], c.speed_mps[:], c.yaw_rad[:]] for c in cands]).transpose(0, 2, 1)
    controls = np.array([[c.accel_mps2[:], c.steer_rad[:]] for c in cands]).transpose(0, 2, 1)
    scalars = np.array([[c.cost, c.goal_log_prob, c.max_route_offset_m, c.score] for c in cands])
    admissible = np.array([c.admissible for c in cands], dtype=bool)
    for arr, names in (
        (states, _STATE_NAMES),
        (controls, ("accel_mps2", "steer_rad")),
        (scalars, _SCALAR_NAMES),
    ):
        bad = ~np.isfinite(arr)
        if np.any(bad):
            i, *rest = (int(a[0]) for a in np.nonzero(bad))
            step = f"[{rest[0]}]" if arr.ndim == 3 else ""
            raise DecodeError(f"Plan.candidates[{i}].{names[rest[-1]]}{step}: not finite ({arr[(i, *rest)]})")
    if msg.chosen_index >= k:
        raise DecodeError(f"Plan.chosen_index: {msg.chosen_index} but only {k} candidates")
    dt = _finite("Plan.dt_s", msg.dt_s)
    if dt <= 0.0:
        raise DecodeError(f"Plan.dt_s: {dt} must be > 0")
    plan = Plan(
        states=states,
        controls=controls,
        costs=scalars[:, 0].copy(),
        goal_log_prob=scalars[:, 1].copy(),
        max_route_offset_m=scalars[:, 2].copy(),
        admissible=admissible,
        chosen=int(msg.chosen_index),
        iterations=int(msg.status.iterations),
        converged=bool(msg.status.converged),
        solve_time_ms=_finite("Plan.status.solve_time_ms", msg.status.solve_time_ms),
        dt_s=dt,
        scores=scalars[:, 3].copy(),
    )
    return PlanMessage(header=header, plan=plan)


# --------------------------------------------------------------------------- control


@dataclass(frozen=True)
class ControlMessage:
    """A decoded ``dgp.v1.Control``.

    Attributes:
        header: the message header (its ``sequence`` is the observation it answers).
        control: normalised throttle/brake/steer.
        accel_mps2: physical acceleration the planner asked for [m/s^2].
        steer_rad: physical steering angle the planner asked for [rad].
        fail_safe: whether this is a fail-safe command rather than a plan's.
    """

    header: header_pb2.Header
    control: NormalisedControl
    accel_mps2: float = 0.0
    steer_rad: float = 0.0
    fail_safe: bool = False


def encode_control(
    header: header_pb2.Header,
    control: NormalisedControl,
    *,
    accel_mps2: float = 0.0,
    steer_rad: float = 0.0,
    fail_safe: bool = False,
) -> control_pb2.Control:
    """Normalised command + the physical command behind it -> ``dgp.v1.Control``."""
    msg = control_pb2.Control(
        throttle=float(control.throttle),
        brake=float(control.brake),
        steer=float(control.steer),
        accel_mps2=float(accel_mps2),
        steer_rad=float(steer_rad),
        fail_safe=bool(fail_safe),
    )
    msg.header.CopyFrom(header)
    return msg


def decode_control(payload: bytes | control_pb2.Control) -> ControlMessage:
    """``dgp.v1.Control`` -> :class:`ControlMessage`: throttle and brake in [0, 1], steer in
    [-1, 1], physical values finite."""
    msg = parse(control_pb2.Control, payload)
    header = validate_header(msg.header, "Control.header")
    control = NormalisedControl(
        throttle=_in_range("Control.throttle", msg.throttle, 0.0, 1.0),
        brake=_in_range("Control.brake", msg.brake, 0.0, 1.0),
        steer=_in_range("Control.steer", msg.steer, -1.0, 1.0),
    )
    return ControlMessage(
        header=header,
        control=control,
        accel_mps2=_finite("Control.accel_mps2", msg.accel_mps2),
        steer_rad=_finite("Control.steer_rad", msg.steer_rad),
        fail_safe=msg.fail_safe,
    )


def encode_planner_output(control: control_pb2.Control, plan: plan_pb2.Plan) -> control_pb2.PlannerOutput:
    """Bundle an encoded ``Control`` and ``Plan`` into the mpc RPC reply."""
    out = control_pb2.PlannerOutput()
    out.control.CopyFrom(control)
    out.plan.CopyFrom(plan)
    return out


def decode_planner_output(payload: bytes | control_pb2.PlannerOutput) -> tuple[ControlMessage, PlanMessage]:
    """``dgp.v1.PlannerOutput`` -> ``(ControlMessage, PlanMessage)``, both validated."""
    msg = parse(control_pb2.PlannerOutput, payload)
    return decode_control(msg.control), decode_plan(msg.plan)


# --------------------------------------------------------------------------- camera and observation


def encode_camera_info(
    camera: CameraLike, out: sensors_pb2.CameraInfo | None = None
) -> sensors_pb2.CameraInfo:
    """Camera intrinsics and mounting -> ``dgp.v1.CameraInfo``."""
    msg = sensors_pb2.CameraInfo() if out is None else out
    for name in CAMERA_FIELDS:
        value = getattr(camera, name)
        setattr(msg, name, int(value) if name.endswith("_px") and name[0] in "wh" else float(value))
    return msg


def decode_camera_info(msg: sensors_pb2.CameraInfo, where: str = "CameraInfo") -> CameraModel:
    """``dgp.v1.CameraInfo`` -> :class:`CameraModel`: sizes in ``1..MAX_IMAGE_SIDE_PX``,
    everything finite and within :func:`camera_problem`'s bounds."""
    values: dict[str, float | int] = {}
    for name in CAMERA_FIELDS:
        if name in ("width_px", "height_px"):
            values[name] = _int_range(f"{where}.{name}", getattr(msg, name), 1, MAX_IMAGE_SIDE_PX)
        else:
            values[name] = _finite(f"{where}.{name}", getattr(msg, name))
    problem = camera_problem(values)
    if problem is not None:
        raise DecodeError(f"{where}.{problem}")
    return CameraModel(**values)  # type: ignore[arg-type]


_ENCODINGS = {
    "rgb8": sensors_pb2.Image.ENCODING_RGB8,
    "png": sensors_pb2.Image.ENCODING_PNG,
    "jpeg": sensors_pb2.Image.ENCODING_JPEG,
}


def encode_image(
    image_rgb: np.ndarray,
    encoding: str = "rgb8",
    out: sensors_pb2.Image | None = None,
    jpeg_quality: int = 90,
) -> sensors_pb2.Image:
    """``(H, W, 3)`` uint8 RGB array -> ``dgp.v1.Image`` as raw rows (``"rgb8"``), PNG or JPEG."""
    img = np.asarray(image_rgb)
    if img.ndim != 3 or img.shape[2] != 3 or img.dtype != np.uint8:
        raise ValueError(f"image must be (H, W, 3) uint8, got {img.shape} {img.dtype}")
    if encoding not in _ENCODINGS:
        raise ValueError(f"unknown image encoding {encoding!r}; expected one of {sorted(_ENCODINGS)}")
    h, w = img.shape[:2]
    msg = sensors_pb2.Image() if out is None else out
    msg.width_px, msg.height_px, msg.encoding = w, h, _ENCODINGS[encoding]
    if encoding == "rgb8":
        msg.step_bytes = 3 * w
        msg.data = np.ascontiguousarray(img).tobytes()
    else:
        from PIL import Image as PILImage  # only for compressed encodings

        buf = io.BytesIO()
        options = {"quality": jpeg_quality} if encoding == "jpeg" else {}
        PILImage.fromarray(img).save(buf, format=encoding.upper(), **options)
        msg.step_bytes = 0
        msg.data = buf.getvalue()
    return msg


def sniff_encoding(data: bytes) -> str | None:
    """``"png"`` or ``"jpeg"`` from a file's magic bytes; ``None`` for anything else."""
    if data.startswith(PNG_MAGIC):
        return "png"
    if data.startswith(JPEG_MAGIC):
        return "jpeg"
    return None


def warm_image_decoders() -> None:
    """Decode a tiny PNG and JPEG once, so PIL's lazy plugin imports happen at a service's
    warm-up and not in its first request (measured: the first PNG a loaded perception service
    refused took 1.0 s, the next ones 1.5 ms, with ``dgp drill bombs``)."""
    from PIL import Image as PILImage

    tiny = np.zeros((2, 2, 3), np.uint8)
    for encoding in ("png", "jpeg"):
        buf = io.BytesIO()
        PILImage.fromarray(tiny).save(buf, format=encoding.upper())
        decode_image_file(buf.getvalue(), encoding, width_px=2, height_px=2)


def decode_image_file(
    data: bytes,
    encoding: str,
    *,
    width_px: int | None = None,
    height_px: int | None = None,
    max_pixels: int = MAX_IMAGE_PIXELS,
    where: str = "image",
) -> np.ndarray:
    """PNG or JPEG file bytes -> C-contiguous ``(H, W, 3)`` uint8 RGB, for the bus and the gateway.

    Before a pixel is decoded: the bytes must be ``encoding`` (``"png"`` / ``"jpeg"``) by their
    magic bytes, PIL opens them with that decoder only (BMP bytes do not pass as PNG), and the
    header's size must be within ``max_pixels`` and equal ``width_px`` x ``height_px`` where given,
    so a small file that would decode to gigabytes is refused unread.

    Raises:
        DecodeError: ``MALFORMED`` for bytes that are not a readable file of that format,
            ``INVALID_ARGUMENT`` for a size over the limit or other than the declared one.
    """
    from PIL import Image as PILImage

    sniffed = sniff_encoding(data)
    if sniffed != encoding:
        raise DecodeError(
            f"{where}: declared {encoding} but the bytes are {sniffed or 'neither PNG nor JPEG'}",
            malformed=True,
        )
    try:
        with PILImage.open(io.BytesIO(data), formats=[encoding.upper()]) as pil:
            w, h = pil.size
            if (width_px is not None and width_px != w) or (height_px is not None and height_px != h):
                raise DecodeError(
                    f"{where}: the {encoding} file is {w}x{h} px, declared {width_px}x{height_px}"
                )
            if w * h > max_pixels:
                raise DecodeError(f"{where}: {w}x{h} px exceeds the limit of {max_pixels} pixels")
            rgb = np.asarray(pil.convert("RGB"), dtype=np.uint8)
    except DecodeError:
        raise
    except PILImage.DecompressionBombError as exc:
        raise DecodeError(f"{where}: {exc}") from None
    except Exception as exc:  # PIL raises several types for corrupt or truncated files
        raise DecodeError(
            f"{where}: cannot decode compressed image ({encoding}): {exc}", malformed=True
        ) from None
    return np.ascontiguousarray(rgb)


def decode_image(msg: sensors_pb2.Image, where: str = "Image") -> np.ndarray:
    """``dgp.v1.Image`` -> ``(H, W, 3)`` uint8 RGB array (a read-only view for ``RGB8``).

    The declared size must be within ``MAX_IMAGE_SIDE_PX`` and ``MAX_IMAGE_PIXELS``; a PNG or JPEG
    goes through :func:`decode_image_file` with that size."""
    w = _int_range(f"{where}.width_px", msg.width_px, 1, MAX_IMAGE_SIDE_PX)
    h = _int_range(f"{where}.height_px", msg.height_px, 1, MAX_IMAGE_SIDE_PX)
    if w * h > MAX_IMAGE_PIXELS:
        raise DecodeError(f"{where}: {w}x{h} px exceeds the limit of {MAX_IMAGE_PIXELS} pixels")
    if msg.encoding == sensors_pb2.Image.ENCODING_RGB8:
        step = msg.step_bytes
        if step < 3 * w:
            raise DecodeError(f"{where}.step_bytes: {step} < 3 * width_px = {3 * w}")
        if len(msg.data) != step * h:
            raise DecodeError(
                f"{where}.data: {len(msg.data)} bytes, expected step_bytes * height_px = {step * h}"
            )
        rows = np.frombuffer(msg.data, dtype=np.uint8).reshape(h, step)
        return rows[:, : 3 * w].reshape(h, w, 3)
    if msg.encoding in (sensors_pb2.Image.ENCODING_PNG, sensors_pb2.Image.ENCODING_JPEG):
        declared = "png" if msg.encoding == sensors_pb2.Image.ENCODING_PNG else "jpeg"
        return decode_image_file(msg.data, declared, width_px=w, height_px=h, where=f"{where}.data")
    raise DecodeError(f"{where}.encoding: unsupported value {msg.encoding}")


@dataclass(frozen=True)
class ObservationMessage:
    """A decoded ``dgp.v1.Observation``.

    Attributes:
        header: the message header.
        image_rgb: ``(H, W, 3)`` uint8 front camera image.
        camera: the camera's intrinsics and mounting.
        route: route waypoints ahead.
        ego: current ego state.
        history: past ego states, oldest first.
        target_speed_mps: speed the route asks for [m/s].
        last_control: the command applied at the previous step, ``None`` when unset (an
            episode's first step, or a sender that does not know it).
    """

    header: header_pb2.Header
    image_rgb: np.ndarray
    camera: CameraModel
    route: Route
    ego: EgoState
    history: tuple[EgoState, ...] = ()
    target_speed_mps: float = 0.0
    last_control: NormalisedControl | None = None


def encode_observation(
    header: header_pb2.Header,
    image_rgb: np.ndarray,
    camera: CameraLike,
    route: Route,
    ego: EgoState,
    history: Sequence[EgoState] = (),
    *,
    target_speed_mps: float = 0.0,
    image_encoding: str = "rgb8",
    last_control: NormalisedControl | None = None,
) -> observation_pb2.Observation:
    """Camera frame, route and ego states (and the last applied command, when known) ->
    ``dgp.v1.Observation``."""
    msg = observation_pb2.Observation(target_speed_mps=float(target_speed_mps))
    if last_control is not None:
        msg.last_control.throttle = float(last_control.throttle)
        msg.last_control.brake = float(last_control.brake)
        msg.last_control.steer = float(last_control.steer)
    msg.header.CopyFrom(header)
    encode_image(image_rgb, image_encoding, msg.camera.image)
    encode_camera_info(camera, msg.camera.info)
    encode_route(route, msg.route)
    encode_ego_state(ego, msg.ego)
    for past in history:
        encode_ego_state(past, msg.history.add())
    return msg


def decode_observation(payload: bytes | observation_pb2.Observation) -> ObservationMessage:
    """``dgp.v1.Observation`` -> :class:`ObservationMessage`, validated; the image size must equal
    the camera info's."""
    msg = parse(observation_pb2.Observation, payload)
    header = validate_header(msg.header, "Observation.header")
    camera = decode_camera_info(msg.camera.info, "Observation.camera.info")
    image = decode_image(msg.camera.image, "Observation.camera.image")
    if image.shape[:2] != (camera.height_px, camera.width_px):
        raise DecodeError(
            f"Observation.camera: image is {image.shape[1]}x{image.shape[0]} but camera info says "
            f"{camera.width_px}x{camera.height_px}"
        )
    target = _in_range("Observation.target_speed_mps", msg.target_speed_mps, 0.0, SPEED_LIMIT_MPS)
    last = None
    if msg.HasField("last_control"):
        c = msg.last_control
        last = NormalisedControl(
            throttle=_in_range("Observation.last_control.throttle", c.throttle, 0.0, 1.0),
            brake=_in_range("Observation.last_control.brake", c.brake, 0.0, 1.0),
            steer=_in_range("Observation.last_control.steer", c.steer, -1.0, 1.0),
        )
    return ObservationMessage(
        header=header,
        image_rgb=image,
        camera=camera,
        route=decode_route(msg.route, "Observation.route"),
        ego=decode_ego_state(msg.ego, "Observation.ego"),
        history=_decode_history(msg.history, "Observation.history"),
        target_speed_mps=target,
        last_control=last,
    )


# --------------------------------------------------------------------------- embedding


@dataclass(frozen=True)
class EmbeddingMessage:
    """A decoded ``dgp.v1.SceneEmbedding``.

    Attributes:
        header: the message header.
        values: ``(dim,)`` float32 embedding m.
        model_version: perception model identifier.
        route: route of the observation.
        ego: ego state of the observation.
        history: past ego states, oldest first.
        occupancy: predicted occupancy of other road users (None without an occupancy head).
        occupancy_msg: the same grid as received (forwarded to the goal set without re-encoding).
        target_speed_mps: the route's target speed at the observation [m/s] (0 when unknown).
    """

    header: header_pb2.Header
    values: np.ndarray
    route: Route
    ego: EgoState
    history: tuple[EgoState, ...] = ()
    model_version: str = ""
    occupancy: OccupancyGrid | None = None
    occupancy_msg: occupancy_pb2.OccupancyGrid | None = None
    target_speed_mps: float = 0.0


def encode_embedding(
    header: header_pb2.Header,
    values: np.ndarray,
    route: Route,
    ego: EgoState,
    history: Sequence[EgoState] = (),
    *,
    model_version: str = "",
    occupancy: OccupancyGrid | None = None,
    occupancy_version: str = "",
    target_speed_mps: float = 0.0,
) -> embedding_pb2.SceneEmbedding:
    """Embedding vector + context (and optionally the predicted occupancy, with the version of
    the model that predicted it) -> ``dgp.v1.SceneEmbedding``."""
    vec = np.asarray(values, dtype=np.float32).reshape(-1)
    msg = embedding_pb2.SceneEmbedding(
        dim=vec.shape[0], model_version=model_version, target_speed_mps=float(target_speed_mps)
    )
    if occupancy is not None:
        encode_occupancy(occupancy, msg.occupancy, model_version=occupancy_version)
    msg.header.CopyFrom(header)
    msg.values[:] = vec.tolist()
    encode_route(route, msg.route)
    encode_ego_state(ego, msg.ego)
    for past in history:
        encode_ego_state(past, msg.history.add())
    return msg


def decode_embedding(payload: bytes | embedding_pb2.SceneEmbedding) -> EmbeddingMessage:
    """``dgp.v1.SceneEmbedding`` -> :class:`EmbeddingMessage`: ``dim == len(values)`` in
    ``1..MAX_EMBEDDING_DIM``, values finite."""
    msg = parse(embedding_pb2.SceneEmbedding, payload)
    header = validate_header(msg.header, "SceneEmbedding.header")
    dim = _count("SceneEmbedding.values", len(msg.values), 1, MAX_EMBEDDING_DIM)
    if msg.dim != dim:
        raise DecodeError(f"SceneEmbedding.dim: {msg.dim} but {dim} values")
    has_occupancy = msg.HasField("occupancy")
    return EmbeddingMessage(
        header=header,
        values=_finite_array("SceneEmbedding.values", msg.values, np.float32),
        route=decode_route(msg.route, "SceneEmbedding.route"),
        ego=decode_ego_state(msg.ego, "SceneEmbedding.ego"),
        history=_decode_history(msg.history, "SceneEmbedding.history"),
        model_version=msg.model_version,
        occupancy=decode_occupancy(msg.occupancy, "SceneEmbedding.occupancy") if has_occupancy else None,
        occupancy_msg=msg.occupancy if has_occupancy else None,
        target_speed_mps=_in_range(
            "SceneEmbedding.target_speed_mps", msg.target_speed_mps, 0.0, SPEED_LIMIT_MPS
        ),
    )


# --------------------------------------------------------------------------- occupancy


def encode_occupancy(
    grid: OccupancyGrid, out: occupancy_pb2.OccupancyGrid | None = None, *, model_version: str = ""
) -> occupancy_pb2.OccupancyGrid:
    """Core :class:`~services.core.occupancy.OccupancyGrid` -> ``dgp.v1.OccupancyGrid``
    (probabilities quantised to bytes, ``round(255 p)``)."""
    msg = out if out is not None else occupancy_pb2.OccupancyGrid()
    spec = grid.spec
    msg.x_min_m, msg.x_max_m = spec.x_min_m, spec.x_max_m
    msg.y_min_m, msg.y_max_m = spec.y_min_m, spec.y_max_m
    msg.resolution_m = spec.resolution_m
    msg.times_s[:] = [float(t) for t in spec.times_s]
    msg.probs_u8 = np.clip(np.rint(np.asarray(grid.probs) * 255.0), 0, 255).astype(np.uint8).tobytes()
    msg.origin_x_m, msg.origin_y_m, msg.origin_yaw_rad = (float(v) for v in grid.pose)
    msg.model_version = model_version
    return msg


def _set_occupancy(
    out: occupancy_pb2.OccupancyGrid, grid: OccupancyGrid | occupancy_pb2.OccupancyGrid
) -> None:
    if isinstance(grid, occupancy_pb2.OccupancyGrid):
        out.CopyFrom(grid)
    else:
        encode_occupancy(grid, out)


def decode_occupancy(
    payload: bytes | occupancy_pb2.OccupancyGrid, where: str = "OccupancyGrid"
) -> OccupancyGrid:
    """``dgp.v1.OccupancyGrid`` -> core grid, validated *before* any array is built: finite
    extent within ``+-MAX_OCCUPANCY_EXTENT_M``, positive resolution, at most
    ``MAX_OCCUPANCY_SIDE`` cells a side and ``MAX_OCCUPANCY_CHANNELS`` increasing non-negative
    times, exactly ``C * nx * ny`` probability bytes, finite pose."""
    msg = parse(occupancy_pb2.OccupancyGrid, payload)
    ext = [
        _in_range(f"{where}.{name}", getattr(msg, name), -MAX_OCCUPANCY_EXTENT_M, MAX_OCCUPANCY_EXTENT_M)
        for name in ("x_min_m", "x_max_m", "y_min_m", "y_max_m")
    ]
    res = _finite(f"{where}.resolution_m", msg.resolution_m)
    if res <= 0.0:
        raise DecodeError(f"{where}.resolution_m: {res} must be > 0")
    for lo, hi, axis in ((ext[0], ext[1], "x"), (ext[2], ext[3], "y")):
        cells = (hi - lo) / res  # inf for a denormal resolution: refused, not rounded
        if not (
            math.isfinite(cells)
            and 1 <= round(cells) <= MAX_OCCUPANCY_SIDE
            and abs(cells - round(cells)) < 1e-6
        ):
            raise DecodeError(
                f"{where}: {axis} extent [{lo}, {hi}] must be 1..{MAX_OCCUPANCY_SIDE} whole cells of {res} m"
            )
    _count(f"{where}.times_s", len(msg.times_s), 1, MAX_OCCUPANCY_CHANNELS)
    times = tuple(_finite_array(f"{where}.times_s", msg.times_s).tolist())
    try:
        spec = OccupancySpec(ext[0], ext[1], ext[2], ext[3], res, times)
    except ValueError as exc:
        raise DecodeError(f"{where}: {exc}") from exc
    expected = int(np.prod(spec.shape))
    if len(msg.probs_u8) != expected:
        raise DecodeError(f"{where}.probs_u8: {len(msg.probs_u8)} bytes, expected {expected} (C x nx x ny)")
    pose = tuple(
        _finite(f"{where}.{name}", getattr(msg, name))
        for name in ("origin_x_m", "origin_y_m", "origin_yaw_rad")
    )
    probs = np.frombuffer(msg.probs_u8, dtype=np.uint8).reshape(spec.shape).astype(np.float32) / 255.0
    return OccupancyGrid(spec=spec, probs=probs, pose=pose)


# --------------------------------------------------------------------------- error


def decode_error(payload: bytes | error_pb2.Error) -> error_pb2.Error:
    """Parse an ``Error`` report (the header is not validated: it may describe a bad input)."""
    return parse(error_pb2.Error, payload)
