"""``dgp serve mpc``: the conformant planner as a service.

Subscribes to ``GOALS`` (every vehicle, or ``DGP_MPC_VEHICLE``), and for each goal set runs
``Planner.plan`` + ``Planner.act`` with one :class:`~services.mpc.planner.Planner` per vehicle
(warm-started from its previous plan; reset when the header's ``episode_id`` changes), then
publishes ``CONTROL`` and then, encoded only after the control has been sent, ``PLAN`` for that
vehicle with the goal set's sequence number.
The goal set's predicted occupancy (if perception predicted one) makes candidates that come
closer than ``DGP_MPC_MIN_CLEARANCE_M`` to occupied cells inadmissible; with no admissible
candidate the control is the planner's fail-safe stop, flagged ``Control.fail_safe``
(:mod:`services.mpc.planner`). ``RPC("mpc")`` takes a ``GoalSet`` and replies a ``PlannerOutput`` (control + plan) without
publishing. Bad input becomes an ``Error`` on ``ERROR("mpc")``; the service keeps serving. The
solver is compiled and run once (warm-up) before the liveliness token ``ALIVE("mpc", <instance>)``
is declared.

Actuation map (physical ``[accel_mps2, steer_rad]`` -> normalised command): the file named by
``DGP_MPC_ACTUATION`` (or ``--actuation``; an unreadable file is an error, never a silent
fallback), else the calibration ``models/actuation.json`` written by ``dgp train actuation`` when
it exists, else the uncalibrated ``models/actuation_default.json`` with a warning. The startup log
names the file and its ``source``.
"""

from __future__ import annotations

import collections
import logging
import sys
import threading
from collections.abc import Callable, Mapping
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Literal

import numpy as np
from google.protobuf.message import Message
from pydantic import Field
from pydantic_settings import SettingsConfigDict

from services.core.types import EgoState, GoalSet, NormalisedControl, Plan, Route
from services.runtime import codec
from services.runtime.cli import configure_logging, service_parser, settings_from_args
from services.runtime.loop import ServiceSpec, run_service
from services.runtime.settings import ServiceSettings, env_prefix
from services.runtime.topics import CONTROL, GOALS, PLAN, Topic

if TYPE_CHECKING:
    from services.core.actuation import ActuationMap
    from services.mpc.planner import Planner, PlannerConfig

__all__ = [
    "SERVICE",
    "MpcResult",
    "MpcSettings",
    "VehiclePlanners",
    "build_spec",
    "load_actuation",
    "warmup_goal_set",
    "main",
]

SERVICE = "mpc"
"""Service name (metrics label, ``ERROR``/``RPC``/``ALIVE`` keys, ``DGP_MPC_`` env prefix)."""

log = logging.getLogger("dgp.mpc")


class MpcSettings(ServiceSettings):
    """:class:`ServiceSettings` plus the planner's (``DGP_MPC_*``).

    Attributes:
        actuation: actuation-map parameters file (JSON); empty = ``models/actuation.json`` if it
            exists, else the uncalibrated ``models/actuation_default.json``.
        min_clearance_m: smallest admissible gap to predicted occupancy [m].
        w_progress: weight of the route progress in the choice rule [1/m].
        accel_gain_per_s: gain of the longitudinal integral correction
            (:class:`services.mpc.accel_observer.AccelObserver`) [1/s]; 0 turns it off. On (1/s)
            since the vehicle detector shipped (models/README.md, "Fifteenth round").
        solver: ``ilqr`` (ours) or ``mpc-pytorch`` (the paper's; slow, for
            ``dgp bench pipeline --reference-solver``).
        w_lane_per_m2: weight of the running lane cost of the trajectory optimiser
            (:class:`services.mpc.ilqr.ILQRConfig` ``w_lane_per_m2``; the reference along the route
            from :meth:`services.mpc.planner.Planner.lane_reference`) [1/m^2]; 0 gives the paper's
            terminal-only objective. On since 2026-12-25 (models/README.md, "Eighteenth round").
        still_scene_s: how long the occupancy near a slow ego must stay unchanged before its
            predicted motion is dropped there (:class:`services.core.still_scene.StillScene`,
            ``PlannerConfig.still_scene_s``) [s]; 0 turns it off. On (3 s) since 2026-12-25
            (models/README.md, "Nineteenth round").
    """

    model_config = SettingsConfigDict(env_prefix=env_prefix("mpc"))  # MpcSettings() reads DGP_MPC_*

    actuation: str = ""
    min_clearance_m: float = Field(default=0.3, ge=0.0, le=10.0)
    w_progress: float = Field(default=0.1, ge=0.0, le=10.0)
    accel_gain_per_s: float = Field(default=1.0, ge=0.0, le=10.0)
    solver: Literal["ilqr", "mpc-pytorch"] = "ilqr"
    w_lane_per_m2: float = Field(default=0.5, ge=0.0, le=100.0)
    still_scene_s: float = Field(default=3.0, ge=0.0, le=60.0)

    def planner_config(self) -> PlannerConfig:
        """The :class:`PlannerConfig` these settings select."""
        from services.mpc.ilqr import ILQRConfig
        from services.mpc.planner import PlannerConfig

        return PlannerConfig(
            ilqr=ILQRConfig(w_lane_per_m2=self.w_lane_per_m2),
            min_clearance_m=self.min_clearance_m,
            w_progress=self.w_progress,
            accel_gain_per_s=self.accel_gain_per_s,
            solver=self.solver,
            still_scene_s=self.still_scene_s,
        )


def load_actuation(
    settings: MpcSettings, calibrated: Path | None = None, default: Path | None = None
) -> tuple[ActuationMap, Path]:
    """``(map, path)``: the actuation map the settings select and the file it came from.

    ``settings.actuation`` when set (``FileNotFoundError`` / ``ValueError`` if unreadable), else
    ``calibrated`` (default ``models/actuation.json``) when it exists, else ``default`` (the
    shipped uncalibrated parameters, with a warning in the log).
    """
    from services.core.actuation import (
        CALIBRATED_ACTUATION_PATH,
        DEFAULT_ACTUATION_PATH,
        ActuationMap,
        shipped_actuation_path,
    )

    calibrated = CALIBRATED_ACTUATION_PATH if calibrated is None else calibrated
    default = DEFAULT_ACTUATION_PATH if default is None else default
    if settings.actuation:
        path = Path(settings.actuation)
    else:
        path = shipped_actuation_path(calibrated, default)
        if path == Path(default):
            log.warning(
                "no calibrated actuation map (%s absent, %sACTUATION unset): using the UNCALIBRATED "
                "defaults %s; fit one with `dgp train actuation`",
                calibrated,
                env_prefix(SERVICE),
                default,
            )
    return ActuationMap.from_file(path), path


@dataclass(frozen=True)
class MpcResult:
    """What one planning step produced.

    Attributes:
        plan: candidates and choice.
        control: normalised command of the chosen trajectory's first step.
        accel_mps2: its physical acceleration [m/s^2].
        steer_rad: its physical steering angle [rad].
    """

    plan: Plan
    control: NormalisedControl
    accel_mps2: float
    steer_rad: float


class VehiclePlanners:
    """One planner per vehicle (warm starts are per vehicle), reset on a new episode.

    Two pools, each forgetting its least recently used planner beyond its size: the HTTP
    gateway's vehicles (ids starting with :data:`services.runtime.codec.HTTP_VEHICLE_PREFIX`)
    and every other vehicle, so that requests under many HTTP vehicle ids can never push a
    live vehicle's planner (its warm start, stop and creep timers) out of the cache.

    Args:
        config: planner settings (default ``PlannerConfig()``).
        factory: makes a planner, ``factory() -> Planner``; default
            ``Planner(config, actuation=<the one shared actuation map>)``.
        max_vehicles: planners kept for the vehicles on the bus.
        max_http_vehicles: planners kept for the HTTP gateway's vehicles.
        actuation: the actuation map every planner shares (default ``ActuationMap.shipped()``,
            loaded on first use).
    """

    def __init__(
        self,
        config: PlannerConfig | None = None,
        *,
        factory: Callable[[], Planner] | None = None,
        max_vehicles: int = 64,
        max_http_vehicles: int = 16,
        actuation: ActuationMap | None = None,
    ) -> None:
        if max_vehicles < 1 or max_http_vehicles < 1:
            raise ValueError(f"pool sizes must be positive, got {max_vehicles} and {max_http_vehicles}")
        self._factory = factory
        self._config = config
        self._actuation = actuation
        self._limits = {False: max_vehicles, True: max_http_vehicles}
        self._pools: dict[bool, collections.OrderedDict[str, tuple[str, Planner]]] = {
            False: collections.OrderedDict(),
            True: collections.OrderedDict(),
        }
        self._lock = threading.Lock()

    def _make(self) -> Planner:
        if self._factory is not None:
            return self._factory()
        from services.core.actuation import ActuationMap
        from services.mpc.planner import Planner

        if self._actuation is None:
            self._actuation = ActuationMap.shipped()
        return Planner(self._config, actuation=self._actuation)

    def get(self, vehicle: str, episode: str) -> Planner:
        """The planner of ``vehicle``, reset first if ``episode`` differs from its last one."""
        http = vehicle.startswith(codec.HTTP_VEHICLE_PREFIX)
        pool = self._pools[http]
        level = logging.DEBUG if http else logging.INFO  # HTTP makes a planner per request
        with self._lock:
            entry = pool.get(vehicle)
            if entry is None:
                planner = self._make()
                log.log(level, "new planner for vehicle %r (episode %r)", vehicle, episode)
            else:
                last_episode, planner = entry
                if last_episode != episode:
                    planner.reset()
                    log.log(level, "vehicle %r: new episode %r, planner reset", vehicle, episode)
            pool[vehicle] = (episode, planner)
            pool.move_to_end(vehicle)
            while len(pool) > self._limits[http]:
                pool.popitem(last=False)
            return planner

    def forget(self, vehicle: str) -> None:
        """Drop the planner of ``vehicle``."""
        with self._lock:
            for pool in self._pools.values():
                pool.pop(vehicle, None)

    def vehicles(self) -> list[str]:
        """The vehicles with a planner, bus vehicles first, least recently used first."""
        with self._lock:
            return [*self._pools[False], *self._pools[True]]

    def __len__(self) -> int:
        return sum(len(pool) for pool in self._pools.values())

    def compute(self, msg: codec.GoalSetMessage) -> MpcResult:
        """Plan for one decoded goal set and pick the first action."""
        planner = self.get(msg.header.vehicle_id, msg.header.episode_id)
        plan = planner.plan(msg.ego, msg.route, msg.goals, msg.occupancy, time_s=msg.header.sim_time_s)
        control, accel, steer = planner.act(plan, msg.ego.speed_mps)
        return MpcResult(plan=plan, control=control, accel_mps2=float(accel), steer_rad=float(steer))


def _encode(msg: codec.GoalSetMessage, result: MpcResult) -> dict[Topic, Message]:
    """The control, published before the plan is encoded (:func:`_encode_plan`, a few ms)."""
    return {
        CONTROL: codec.encode_control(
            msg.header,
            result.control,
            accel_mps2=result.accel_mps2,
            steer_rad=result.steer_rad,
            fail_safe=result.plan.fail_safe,
        )
    }


def _encode_plan(msg: codec.GoalSetMessage, result: MpcResult) -> dict[Topic, Message]:
    """The plan (every candidate trajectory): encoded after the control has gone out."""
    return {PLAN: codec.encode_plan(msg.header, result.plan)}


def _reply(messages: Mapping[Topic, Message]) -> Message:
    return codec.encode_planner_output(messages[CONTROL], messages[PLAN])


def warmup_goal_set(vehicle: str = "warmup", k: int = 8) -> bytes:
    """A valid serialized ``GoalSet``: a straight 40 m route along +x, ego at 5 m/s, ``k`` goals
    12 m ahead spread over +-1.5 m laterally."""
    route = Route(np.column_stack([np.arange(0.0, 40.0, 2.0), np.zeros(20)]), road_half_width_m=3.5)
    d = np.linspace(-1.5, 1.5, k)
    frenet = np.column_stack([np.full(k, 12.0), d, np.full(k, 5.0), np.zeros(k)])
    cartesian = np.column_stack([np.full(k, 12.0), d, np.full(k, 5.0), np.zeros(k)])
    goals = GoalSet(frenet=frenet, cartesian=cartesian, log_prob=np.zeros(k))
    header = codec.make_header(vehicle, episode_id="warmup")
    return codec.encode_goal_set(header, goals, route, EgoState(0.0, 0.0, 5.0, 0.0)).SerializeToString()


def build_spec(planners: VehiclePlanners | None = None) -> ServiceSpec:
    """The mpc :class:`~services.runtime.loop.ServiceSpec` (GOALS -> CONTROL + PLAN, RPC -> PlannerOutput)."""
    planners = planners if planners is not None else VehiclePlanners()  # an empty one is falsy (__len__)

    def warmup() -> None:
        # Compile the solver and load the actuation map, end to end through the codec.
        msg = codec.decode_goal_set(warmup_goal_set())
        for _ in range(2):  # cold start, then warm start
            result = planners.compute(msg)
            _encode(msg, result), _encode_plan(msg, result)
        planners.forget(msg.header.vehicle_id)

    return ServiceSpec(
        name=SERVICE,
        input=GOALS,
        outputs=(CONTROL, PLAN),
        decode=codec.decode_goal_set,
        compute=planners.compute,
        encode=_encode,
        reply=_reply,
        warmup=warmup,
        encode_late=_encode_plan,
        late_outputs=(PLAN,),
    )


def main(argv: list[str] | None = None) -> int:
    """Run the mpc service until SIGINT/SIGTERM; returns the exit status."""
    parser = service_parser(
        SERVICE,
        "The conformant planner service. Subscribes to dgp/v1/<vehicle>/goals, plans with one\n"
        "warm-started iLQR planner per vehicle, publishes dgp/v1/<vehicle>/control and .../plan\n"
        "(same sequence number as the goal set), serves request/reply on dgp/v1/rpc/mpc\n"
        "(GoalSet -> PlannerOutput), reports bad input on dgp/v1/<vehicle>/error/mpc and declares\n"
        "dgp/v1/alive/mpc/<instance> once warmed up.",
        extra_env=(
            ("ACTUATION", "actuation-map JSON (default models/actuation.json, else actuation_default.json)"),
            ("MIN_CLEARANCE_M", "smallest admissible gap to predicted occupancy [m] (default 0.3)"),
            ("W_PROGRESS", "weight of route progress in the choice rule [1/m] (default 0.1)"),
            (
                "SOLVER",
                "ilqr | mpc-pytorch: the trajectory solver (default ilqr; mpc-pytorch is the paper's, slow)",
            ),
        ),
    )
    parser.add_argument("--actuation", help="actuation-map parameters file (JSON)")
    settings = settings_from_args(SERVICE, MpcSettings, parser.parse_args(argv))
    if settings is None:
        return 2
    configure_logging(settings)
    try:
        actuation, actuation_path = load_actuation(settings)
    except (OSError, ValueError) as exc:
        log.error("cannot load the actuation map: %s", exc)
        return 2
    log.info(
        "mpc starting: solver %s, actuation map %s (source: %s); connect %s, vehicle %r, instance %r, "
        "metrics port %d",
        settings.solver,
        actuation_path,
        actuation.params.source,
        ",".join(settings.zenoh_connect),
        settings.vehicle,
        settings.instance_id,
        settings.metrics_port,
    )
    return run_service(build_spec(VehiclePlanners(settings.planner_config(), actuation=actuation)), settings)


if __name__ == "__main__":
    sys.exit(main())
