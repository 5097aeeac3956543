"""Remote agents: the harness on one side of the bus, the services on the other.

Each step a remote agent publishes one request message for its vehicle (an ``Observation`` on
``OBS``, or a ``GoalSet`` on ``GOALS`` for the classical route-MPC agent) with a fresh sequence
number, then waits for the ``Control`` on ``CONTROL`` whose header carries that sequence
number. If none arrives within the deadline (default 100 ms) it answers the fail-safe brake
(:data:`clients.harness.agents.FAIL_SAFE`) for that step, flagged ``fail_safe`` so the episode
counts the miss; a late control for an old sequence number is ignored. A control the services
flagged ``fail_safe`` themselves is passed on as ``AgentStep.service_fail_safe``. The latest
``Plan`` for the vehicle is kept for drawing (candidate trajectories, the chosen one); the
pipeline agent also keeps the latest ``GoalSet`` (goal positions and log-probabilities), the
route-MPC agent draws the goals it published.

Key expressions come from :mod:`services.runtime.topics`, messages from
:mod:`services.runtime.codec` (the platform's public API; no service module is imported).
"""

from __future__ import annotations

import logging
import threading
import time

from clients.harness.agents import FAIL_SAFE, AgentStep, EpisodeContext
from protos.dgp.v1 import embedding_pb2, goals_pb2
from services.core.route_goals import route_goals
from services.core.types import EgoState, GoalSet
from services.runtime import codec, topics

__all__ = [
    "RemoteAgent",
    "PipelineAgent",
    "CilAgent",
    "RouteMpcAgent",
    "encode_sim_observation",
    "route_goals",
]

log = logging.getLogger(__name__)


def encode_sim_observation(header: object, obs: object) -> object:
    """The wire ``Observation`` of a simulator observation (:class:`clients.sim.env.Obs`): its
    camera frame and parameters, route, ego state and history, target speed and last command."""
    return codec.encode_observation(
        header,
        obs.image,
        obs.camera,
        obs.route,
        obs.ego,
        [EgoState.from_array(s) for s in obs.ego_history],
        target_speed_mps=obs.target_speed_mps,
        last_control=obs.last_control,
    )


class RemoteAgent:
    """Common machinery: sequence numbers, the control subscription, the deadline.

    Warm-up. Before its first episode the agent sends ``warmup_steps`` requests built from that
    episode's first observation under the episode id ``warmup`` and waits up to
    ``warmup_timeout_s`` for each answer (nothing is applied or recorded). The services' own
    warm-up runs on a synthetic frame; the first real camera, route and vehicle still cost extra
    (a new camera's feature-transform plan, the vehicle's planner) and would otherwise show as
    deadline misses in the first steps of the first episode. The mpc resets the vehicle's
    planner when the real episode id arrives.

    Args:
        session: an open zenoh session (client of the router the services use).
        vehicle_id: the vehicle's id on the bus.
        deadline_ms: how long to wait for the answering control [ms].
    """

    name = "remote"
    needs_camera = False
    warmup_steps = 5
    warmup_timeout_s = 30.0
    WARMUP_EPISODE_ID = "warmup"
    PLAN_WAIT_S = 0.02
    """How long ``act`` waits, after the control, for the plan of the same step (drawing only)."""

    def __init__(self, session, vehicle_id: str = "ego", deadline_ms: float = 100.0) -> None:
        self._warmed_up = False
        self._expects_plan = True
        self.session = session
        self.vehicle_id = topics.validate_id(vehicle_id, "vehicle id")
        self.deadline_s = deadline_ms / 1000.0
        self._lock = threading.Lock()
        self._answered = threading.Condition(self._lock)
        self._waiting_for = -1
        self._control: codec.ControlMessage | None = None
        self._plan: codec.PlanMessage | None = None
        self._sequence = 0
        self._episode_id = ""
        self._context: EpisodeContext | None = None
        self.last_control: codec.ControlMessage | None = None
        """The control that answered the last step (None after a miss); its header's timings
        show where the pipeline's latency went."""
        self.last_plan: codec.PlanMessage | None = None
        """The newest plan when the last step was answered (that step's, unless it came more
        than ``PLAN_WAIT_S`` after the control)."""
        self.model_versions: dict[str, str] = {}
        """Versions of the models that answered this episode (``perception``, ``occupancy``,
        ``goal-flow``), read off the vehicle's embeddings and goal sets; recorded per episode."""
        self._subs = [
            session.declare_subscriber(topics.CONTROL.key(self.vehicle_id), self._on_control),
            session.declare_subscriber(topics.PLAN.key(self.vehicle_id), self._on_plan),
            session.declare_subscriber(topics.EMBEDDING.key(self.vehicle_id), self._on_embedding),
            session.declare_subscriber(topics.GOALS.key(self.vehicle_id), self._on_goals),
        ]

    # ------------------------------------------------------------------ bus callbacks
    def _on_control(self, sample) -> None:
        try:
            msg = codec.decode_control(bytes(sample.payload))
        except codec.DecodeError as exc:
            log.warning("ignoring malformed control: %s", exc)
            return
        with self._answered:
            if msg.header.episode_id == self._episode_id and msg.header.sequence == self._waiting_for:
                self._control = msg
                self._answered.notify_all()

    def _on_plan(self, sample) -> None:
        try:
            msg = codec.decode_plan(bytes(sample.payload))
        except codec.DecodeError:
            return
        with self._answered:
            if msg.header.episode_id == self._episode_id:
                self._plan = msg
                self._answered.notify_all()

    def _seen(self, episode_id: str, versions: dict[str, str]) -> None:
        with self._lock:
            if episode_id != self._episode_id or episode_id == self.WARMUP_EPISODE_ID:
                return
            for name, version in versions.items():
                if not version:
                    continue
                known = self.model_versions.get(name)
                if known is None:
                    self.model_versions[name] = version
                elif version not in known.split("|"):
                    self.model_versions[name] = f"{known}|{version}"

    def _on_embedding(self, sample) -> None:
        try:  # only the version fields are read: the services validate the rest
            msg = embedding_pb2.SceneEmbedding.FromString(bytes(sample.payload))
        except Exception:
            return
        occupancy = msg.occupancy.model_version if msg.HasField("occupancy") else ""
        self._seen(msg.header.episode_id, {"perception": msg.model_version, "occupancy": occupancy})

    def _on_goals(self, sample) -> None:
        try:
            msg = goals_pb2.GoalSet.FromString(bytes(sample.payload))
        except Exception:
            return
        self._seen(msg.header.episode_id, {"goal-flow": msg.model_version})

    # ------------------------------------------------------------------ agent protocol
    def reset(self, env, context: EpisodeContext) -> None:
        if not self._warmed_up and self.warmup_steps > 0:
            self._warm_up(env.observe())
        self._warmed_up = True
        with self._lock:
            self._context = context
            self._episode_id = context.episode_id
            self._sequence = 0
            self._control = None
            self._plan = None
            self.model_versions = {}

    def _warm_up(self, obs) -> None:
        """Exchange ``warmup_steps`` requests for ``obs`` (class docstring); logs their latencies."""
        saved_deadline = self.deadline_s
        with self._lock:
            self._episode_id = self.WARMUP_EPISODE_ID
            self._sequence = 0
        self.deadline_s = self.warmup_timeout_s
        latencies = []
        try:
            for _ in range(self.warmup_steps):
                step = self.act(obs)
                latencies.append(step.latency_ms)
                if step.fail_safe:  # no answer within warmup_timeout_s: the stack is not there
                    log.warning("%s warm-up: no control within %.0f s", self.name, self.warmup_timeout_s)
                    break
        finally:
            self.deadline_s = saved_deadline
        log.info("%s warm-up: %s ms", self.name, ", ".join(f"{ms:.0f}" for ms in latencies))

    def _header(self, obs) -> object:
        self._sequence += 1
        return codec.make_header(
            self.vehicle_id, episode_id=self._episode_id, sequence=self._sequence, sim_time_s=obs.sim_time_s
        )

    def _request(self, obs) -> tuple[object, bytes]:
        """The topic and payload to publish for ``obs`` (subclasses)."""
        raise NotImplementedError

    def act(self, obs) -> AgentStep:
        topic, payload = self._request(obs)
        with self._answered:
            self._waiting_for = self._sequence
            self._control = None
        start = time.perf_counter()
        self.session.put(topic.key(self.vehicle_id), payload, **topic.publisher_options())
        deadline = start + self.deadline_s
        with self._answered:
            while self._control is None:
                left = deadline - time.perf_counter()
                if left <= 0 or not self._answered.wait(left):
                    break
            control = self._control
            self._waiting_for = -1
        latency_ms = (time.perf_counter() - start) * 1000.0
        with self._answered:
            # the mpc publishes the plan just after the control (only for drawing: the latency
            # above is the control's); wait a little for the one of this step
            plan_deadline = time.perf_counter() + self.PLAN_WAIT_S
            while control is not None and self._expects_plan:
                plan = self._plan
                if plan is not None and plan.header.sequence >= control.header.sequence:
                    break
                left = plan_deadline - time.perf_counter()
                if left <= 0 or not self._answered.wait(left):
                    break
            plan = self._plan
        self.last_control = control
        self.last_plan = plan
        drawn = self._drawn(plan)
        if control is None:
            return AgentStep(control=FAIL_SAFE, fail_safe=True, latency_ms=latency_ms, **drawn)
        return AgentStep(
            control=control.control,
            latency_ms=latency_ms,
            service_fail_safe=bool(control.fail_safe),
            **drawn,
        )

    def _drawn(self, plan: codec.PlanMessage | None) -> dict:
        if plan is None:
            return {}
        return {"trajectories_xy_m": plan.plan.states[:, :, :2], "chosen": int(plan.plan.chosen)}

    def close(self) -> None:
        for sub in self._subs:
            sub.undeclare()
        self._subs = []


class PipelineAgent(RemoteAgent):
    """The full DGP pipeline: publishes observations (camera, camera info, route, ego state)
    on ``OBS``; perception, goal-flow and mpc answer with a control."""

    name = "dgp"
    needs_camera = True

    def __init__(self, session, vehicle_id: str = "ego", deadline_ms: float = 100.0) -> None:
        super().__init__(session, vehicle_id, deadline_ms)
        self._goal_set: codec.GoalSetMessage | None = None

    def _on_goals(self, sample) -> None:
        """The base class's version record (the goal flow's ``model_version``) plus the goals
        themselves, for drawing (the base class subscribes ``GOALS`` to this method)."""
        try:
            msg = codec.decode_goal_set(bytes(sample.payload))
        except codec.DecodeError:
            return
        self._seen(msg.header.episode_id, {"goal-flow": msg.model_version})
        with self._lock:
            if msg.header.episode_id == self._episode_id:
                self._goal_set = msg

    def reset(self, env, context: EpisodeContext) -> None:
        super().reset(env, context)
        with self._lock:
            self._goal_set = None

    def _drawn(self, plan: codec.PlanMessage | None) -> dict:
        drawn = super()._drawn(plan)
        with self._lock:
            goal_set = self._goal_set
        if goal_set is not None:
            drawn["goals_xy_m"] = goal_set.goals.cartesian[:, :2]
            drawn["goal_log_prob"] = goal_set.goals.log_prob
        return drawn

    def _request(self, obs) -> tuple[object, bytes]:
        return topics.OBS, encode_sim_observation(self._header(obs), obs).SerializeToString()


class CilAgent(PipelineAgent):
    """The conditional-imitation baseline: the same observations on ``OBS``; perception and the
    cil service (a head regressing the command from the embedding) answer with a control. No
    goals or plan are published, so nothing is drawn beyond the camera."""

    name = "cil"

    def __init__(self, *args, **kwargs) -> None:
        super().__init__(*args, **kwargs)
        self._expects_plan = False  # the cil service publishes no plan: nothing to wait for


class RouteMpcAgent(RemoteAgent):
    """Classical baseline: goals from the route ahead at the target speed (:func:`route_goals`),
    planned by the mpc service. No perception: it does not see other road users."""

    name = "route-mpc"
    needs_camera = False

    def __init__(
        self, session, vehicle_id: str = "ego", deadline_ms: float = 100.0, horizon_s: float = 2.0
    ) -> None:
        super().__init__(session, vehicle_id, deadline_ms)
        self.horizon_s = horizon_s
        self._goals: GoalSet | None = None

    def _request(self, obs) -> tuple[object, bytes]:
        header = self._header(obs)
        goals = route_goals(obs.ego, obs.route, obs.target_speed_mps, self.horizon_s)
        self._goals = goals
        msg = codec.encode_goal_set(
            header, goals, obs.route, obs.ego, model_version="route-goals", horizon_s=self.horizon_s
        )
        return topics.GOALS, msg.SerializeToString()

    def _drawn(self, plan) -> dict:
        drawn = super()._drawn(plan)
        if self._goals is not None:
            drawn["goals_xy_m"] = self._goals.cartesian[:, :2]
            drawn["goal_log_prob"] = self._goals.log_prob
        return drawn
