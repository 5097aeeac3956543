"""The bus side of the gateway: one request -> perception -> goal-flow -> (mpc) over zenoh queries.

For ``POST /v1/predict-goals`` (:meth:`Pipeline.predict`, blocking; the app runs it in a worker
thread):

1. **decode**: the image (base64 -> PNG/JPEG/raw RGB -> ``(H, W, 3)`` uint8), checked against the
   camera (default :data:`~services.gateway.schemas.DEFAULT_CAMERA`); the route, ego state
   ``[x_m, y_m, speed_mps, yaw_rad]``, history and target speed (default: the ego speed) become
   a ``dgp.v1.Observation`` with a fresh episode id (unless the request names one).
2. **perception**: query ``RPC("perception")`` with the observation -> ``SceneEmbedding``.
3. **goal_flow**: query ``RPC("goal-flow")`` with the embedding -> ``GoalSet`` of the service's
   K i.i.d. samples. The first ``num_goals`` of them are an i.i.d. sample of that size; when
   ``num_goals > K`` the query is repeated (each reply holds fresh samples) and the samples are
   concatenated. Goals are then ordered by ``log_prob``, most likely first.
4. **mpc** (when ``plan``): query ``RPC("mpc")`` with those goals -> ``PlannerOutput``; candidate
   ``k`` of the plan aims at goal ``k``.

A query that gets no reply fails with 503 (``unavailable``: the query ended before its timeout
with no answer, i.e. no live instance) or 504 (``timeout``: the timeout passed, which zenoh
reports as an error reply ``b"Timeout"``); a service's ``Error`` reply maps as in
:mod:`services.gateway.errors`. Every stage's wall time is returned and recorded in
the ``dgp_stage_seconds{service="gateway", stage}`` histogram.
"""

from __future__ import annotations

import logging
import time
import uuid
from collections import defaultdict
from dataclasses import dataclass
from typing import TYPE_CHECKING, Any

import numpy as np

from protos.dgp.v1 import embedding_pb2
from services.core.types import EgoState, GoalSet, Route
from services.gateway.errors import GatewayError, from_service_error, parse_service_error
from services.gateway.images import ImageError, decode_base64, decode_image
from services.gateway.schemas import (
    DEFAULT_CAMERA,
    CandidateOut,
    ControlOut,
    GoalOut,
    ModelVersions,
    PlanOut,
    PredictGoalsOptions,
    PredictGoalsResponse,
    bus_vehicle_id,
)
from services.gateway.settings import REQUIRED_SERVICES, GatewaySettings
from services.runtime import codec
from services.runtime.topics import RPC

if TYPE_CHECKING:
    import zenoh

    from services.runtime.metrics import ServiceMetrics

__all__ = ["MAX_GOAL_QUERIES", "ImageSource", "BusClient", "Pipeline"]

log = logging.getLogger("dgp.gateway")

MAX_GOAL_QUERIES = 16
"""Most goal-flow queries one request may take to collect ``num_goals`` samples."""


@dataclass(frozen=True)
class ImageSource:
    """The request's image before decoding.

    Attributes:
        data: the bytes (multipart upload), or base64 text (JSON body).
        encoding: ``"auto"``, ``"png"``, ``"jpeg"`` or ``"rgb8"``.
        width_px, height_px: declared size (required for ``rgb8``).
        field: name of the base64 field in error messages (``"image.data"``).
    """

    data: bytes | str
    encoding: str = "auto"
    width_px: int | None = None
    height_px: int | None = None
    field: str = "image.data"


class BusClient:
    """Request/reply with the services over one open zenoh session.

    Args:
        session: a zenoh client session of the router the services use.
        settings: the gateway's settings (query timeouts, readiness timeout).
    """

    def __init__(self, session: zenoh.Session, settings: GatewaySettings) -> None:
        self.session = session
        self.settings = settings

    def query(self, service: str, payload: bytes) -> bytes:
        """Send ``payload`` to ``RPC(service)`` and return the first successful reply's bytes.

        Raises:
            GatewayError: 503 when nothing answered and the timeout had not passed (no live
                instance), 504 after the timeout, or the mapping of the service's error reply.
        """
        import zenoh

        timeout_s = self.settings.timeout_of(service)
        start = time.monotonic()
        try:
            replies = self.session.get(
                RPC(service).key,
                payload=payload,
                timeout=timeout_s,
                target=zenoh.QueryTarget.BEST_MATCHING,
            )
            for reply in replies:
                if reply.ok is not None:
                    return reply.ok.payload.to_bytes()
                data = reply.err.payload.to_bytes()
                if parse_service_error(data) is None and time.monotonic() - start >= 0.9 * timeout_s:
                    break  # zenoh's own "Timeout" reply
                raise from_service_error(service, data)
        except zenoh.ZError as exc:
            raise GatewayError(
                503, "unavailable", f"{service}: the zenoh bus refused the query: {exc}"
            ) from None
        if time.monotonic() - start >= 0.9 * timeout_s:
            raise GatewayError(504, "timeout", f"{service} did not answer within {timeout_s:g} s")
        raise GatewayError(503, "unavailable", f"no {service} service answered (none is alive on the bus)")

    def live_instances(self) -> dict[str, list[str]]:
        """Live instance ids of each of :data:`REQUIRED_SERVICES` (liveliness tokens)."""
        from services.runtime.liveliness import alive_instances

        found: dict[str, list[str]] = {name: [] for name in REQUIRED_SERVICES}
        for service, instance in alive_instances(self.session, None, timeout_s=self.settings.ready_timeout_s):
            if service in found:
                found[service].append(instance)
        return found


def _stage_ms(timings: Any, prefix: str = "") -> dict[str, float]:
    out: dict[str, float] = defaultdict(float)
    for t in timings:
        if t.stage.startswith(prefix):
            out[t.stage] += float(t.duration_ms)
    return out


def _merged_goals(goal_sets: list[codec.GoalSetMessage], num_goals: int) -> GoalSet:
    """The first ``num_goals`` goals of the goal-flow replies, most likely (highest ``log_prob``) first."""
    frenet = np.concatenate([g.goals.frenet for g in goal_sets])[:num_goals]
    cartesian = np.concatenate([g.goals.cartesian for g in goal_sets])[:num_goals]
    log_prob = np.concatenate([g.goals.log_prob for g in goal_sets])[:num_goals]
    order = np.argsort(-log_prob, kind="stable")
    return GoalSet(frenet=frenet[order], cartesian=cartesian[order], log_prob=log_prob[order])


def _service_timings_ms(last_header: Any, goal_sets: list[codec.GoalSetMessage]) -> dict[str, float]:
    """Stage durations [ms] the services reported in the last reply's header, plus the goal-flow stages
    of the repeated goal-flow queries."""
    service_ms = _stage_ms(last_header.timings)
    for extra in goal_sets[1:]:
        for stage, ms in _stage_ms(extra.header.timings, "goal-flow/").items():
            service_ms[stage] += ms
    return dict(service_ms)


class Pipeline:
    """Run predict-goals requests through the services (see the module docstring).

    Args:
        bus: the query side (a :class:`BusClient` or anything with its ``query`` method).
        settings: limits (image pixels).
        metrics: ``ServiceMetrics("gateway")`` to record stage durations in; optional.
    """

    def __init__(
        self, bus: BusClient, settings: GatewaySettings, metrics: ServiceMetrics | None = None
    ) -> None:
        self.bus = bus
        self.settings = settings
        self.metrics = metrics

    def _observe(self, stage: str, seconds: float) -> None:
        if self.metrics is not None:
            self.metrics.stage(stage, seconds)

    def observation(
        self, options: PredictGoalsOptions, image: ImageSource, episode_id: str
    ) -> codec.observation_pb2.Observation:
        """Decode the image, check it against the camera and build the ``Observation``.

        Raises ``GatewayError`` 400 (unparseable image) or 422 (wrong size, too many pixels)."""
        try:
            raw = decode_base64(image.data, image.field) if isinstance(image.data, str) else image.data
            rgb = decode_image(
                raw,
                image.encoding,
                width_px=image.width_px,
                height_px=image.height_px,
                max_pixels=self.settings.max_image_pixels,
            )
        except ImageError as exc:
            status, code = (400, "malformed") if exc.malformed else (422, "invalid_argument")
            raise GatewayError(status, code, str(exc)) from None
        camera = options.camera.to_model() if options.camera is not None else DEFAULT_CAMERA
        h, w = rgb.shape[:2]
        if (w, h) != (camera.width_px, camera.height_px):
            which = "the camera in the request" if options.camera is not None else "the default camera"
            raise GatewayError(
                422,
                "invalid_argument",
                f"image: {w}x{h} px, but {which} is {camera.width_px}x{camera.height_px} px "
                "(send the camera's intrinsics in 'camera' for another size)",
            )
        route = Route(np.asarray(options.waypoints, dtype=float), road_half_width_m=options.road_half_width_m)
        ego = EgoState(options.ego.x_m, options.ego.y_m, options.speed_mps, options.ego.yaw_rad)
        history = [EgoState(x, y, v, yaw) for x, y, v, yaw in options.history]
        target = options.speed_mps if options.target_speed_mps is None else options.target_speed_mps
        header = codec.make_header(bus_vehicle_id(options.vehicle_id), episode_id=episode_id)
        last = options.last_control.to_model() if options.last_control is not None else None
        return codec.encode_observation(
            header, rgb, camera, route, ego, history, target_speed_mps=target, last_control=last
        )

    def predict(
        self, options: PredictGoalsOptions, image: ImageSource, num_goals: int
    ) -> PredictGoalsResponse:
        """One request end to end; raises :class:`GatewayError` with the status to answer."""
        t_start = time.perf_counter()
        request_id = f"http-{uuid.uuid4().hex[:20]}"
        obs = self.observation(options, image, options.episode_id or request_id)
        payload = obs.SerializeToString()
        t_decoded = time.perf_counter()

        emb, emb_payload, t_perceived = self._perceive(payload)
        goal_sets = self._goal_sets(emb_payload, num_goals)
        t_goals = time.perf_counter()
        first = goal_sets[0]
        goals = _merged_goals(goal_sets, num_goals)

        plan_out: PlanOut | None = None
        last_header = first.header
        t_planned = t_goals
        if options.plan:
            plan_out, last_header, t_planned = self._plan(first, goals)

        response = PredictGoalsResponse(
            request_id=request_id,
            num_goals=len(goals),
            horizon_s=first.horizon_s,
            goals=[GoalOut(**self._goal_fields(goals, k)) for k in range(len(goals))],
            plan=plan_out,
            model_version=ModelVersions(perception=emb.model_version, goal_flow=first.model_version),
            timings_ms={},
            service_timings_ms=_service_timings_ms(last_header, goal_sets),
        )
        t_end = time.perf_counter()
        stages = {
            "decode": t_decoded - t_start,
            "perception": t_perceived - t_decoded,
            "goal_flow": t_goals - t_perceived,
            **({"mpc": t_planned - t_goals} if options.plan else {}),
            "encode": t_end - t_planned,
            "total": t_end - t_start,
        }
        for stage, seconds in stages.items():
            self._observe(stage, seconds)
        response.timings_ms = {k: round(v * 1e3, 4) for k, v in stages.items()}
        return response

    def _perceive(self, payload: bytes) -> tuple[Any, bytes, float]:
        """Query perception with the observation ``payload``: ``(decoded embedding, the embedding re-stamped
        with the send time and serialised, perf_counter time [s] of the reply)``."""
        emb_bytes = self.bus.query("perception", payload)
        t_perceived = time.perf_counter()
        emb_msg = self._parse_reply("perception", embedding_pb2.SceneEmbedding, emb_bytes)
        emb = self._checked("perception", codec.decode_embedding, emb_msg)
        emb_msg.header.send_time_unix_s = time.time()
        return emb, emb_msg.SerializeToString(), t_perceived

    def _goal_sets(self, emb_payload: bytes, num_goals: int) -> list[codec.GoalSetMessage]:
        """Query goal-flow with the embedding until the replies hold ``num_goals`` goals (502 after
        :data:`MAX_GOAL_QUERIES` queries)."""
        goal_sets: list[codec.GoalSetMessage] = []
        collected = 0
        while collected < num_goals:
            if len(goal_sets) == MAX_GOAL_QUERIES:
                raise GatewayError(
                    502,
                    "upstream_error",
                    f"goal-flow gave {collected} goals in {MAX_GOAL_QUERIES} queries, fewer than "
                    f"num_goals={num_goals}",
                )
            gs = self._checked("goal-flow", codec.decode_goal_set, self.bus.query("goal-flow", emb_payload))
            goal_sets.append(gs)
            collected += len(gs.goals)
        return goal_sets

    def _plan(self, first: codec.GoalSetMessage, goals: GoalSet) -> tuple[PlanOut, Any, float]:
        """Query the mpc with ``goals`` (and the route, ego and model of the first goal-flow reply):
        ``(plan, the control's header, perf_counter time [s] of the reply)``."""
        msg = codec.encode_goal_set(
            codec.answer_header(first.header),
            goals,
            first.route,
            first.ego,
            model_version=first.model_version,
            horizon_s=first.horizon_s,
        )
        out = self.bus.query("mpc", msg.SerializeToString())
        t_planned = time.perf_counter()
        control, plan = self._checked("mpc", codec.decode_planner_output, out)
        return self._plan_out(control, plan.plan), control.header, t_planned

    @staticmethod
    def _goal_fields(goals: GoalSet, k: int) -> dict[str, float]:
        s, d, v, dyaw = goals.frenet[k].tolist()
        x, y, _v, yaw = goals.cartesian[k].tolist()
        return dict(
            s_m=s,
            d_m=d,
            speed_mps=v,
            dyaw_rad=dyaw,
            x_m=x,
            y_m=y,
            yaw_rad=yaw,
            log_prob=float(goals.log_prob[k]),
        )

    @staticmethod
    def _plan_out(control: codec.ControlMessage, plan: Any) -> PlanOut:
        k = int(plan.chosen)
        scores = np.asarray(plan.scores, dtype=float).reshape(-1)
        candidates = [
            CandidateOut(
                cost=float(plan.costs[i]),
                goal_log_prob=float(plan.goal_log_prob[i]),
                max_route_offset_m=float(plan.max_route_offset_m[i]),
                admissible=bool(plan.admissible[i]),
                score=float(scores[i]) if i < scores.shape[0] else 0.0,
            )
            for i in range(plan.states.shape[0])
        ]
        return PlanOut(
            chosen=k,
            control=ControlOut(
                throttle=control.control.throttle,
                brake=control.control.brake,
                steer=control.control.steer,
                accel_mps2=control.accel_mps2,
                steer_rad=control.steer_rad,
            ),
            states=np.asarray(plan.states[k], dtype=float).tolist(),
            controls=np.asarray(plan.controls[k], dtype=float).tolist(),
            dt_s=float(plan.dt_s),
            iterations=int(plan.iterations),
            converged=bool(plan.converged),
            solve_time_ms=float(plan.solve_time_ms),
            candidates=candidates,
        )

    @staticmethod
    def _parse_reply(service: str, message_type: Any, payload: bytes) -> Any:
        try:
            return codec.parse(message_type, payload)
        except codec.DecodeError as exc:
            raise GatewayError(
                502, "upstream_error", f"{service} replied something unreadable: {exc}"
            ) from None

    @staticmethod
    def _checked(service: str, decode: Any, payload: Any) -> Any:
        try:
            return decode(payload)
        except codec.DecodeError as exc:
            raise GatewayError(
                502, "upstream_error", f"{service} replied an invalid message: {exc}"
            ) from None
