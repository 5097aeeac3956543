"""Gym-like API of the built-in simulator ("CARNOVEL-lite").

>>> env = SimEnv("town01", route_index=0, seed=0, render=False)
>>> obs = env.reset()
>>> obs, info = env.step(NormalisedControl(throttle=0.5, brake=0.0, steer=0.0))
>>> obs.waypoints_xy_m.shape, info.done
((20, 2), False)

An episode ends on a collision (``reason="collision"``), on reaching within 7.5 m of the
destination (``"success"``) or after ``max_steps`` steps (``"timeout"``, 1500 by default).
Steps are 0.05 s (20 Hz). The camera image comes from :func:`clients.sim.render.render_camera`
when ``render=True``.
"""

from __future__ import annotations

from collections import deque
from dataclasses import dataclass

import numpy as np

from clients.sim.builder import Town
from clients.sim.network import RoadNetwork
from clients.sim.pedestrians import Pedestrians
from clients.sim.route import PlannedRoute
from clients.sim.scene import CameraInfo, SceneDescription
from clients.sim.suites import SUITES
from clients.sim.traffic import Traffic
from clients.sim.vehicle import ActuationParams, EgoVehicle
from clients.sim.world import DT_S, StepEvents, World
from services.core.camera import DEFAULT_CAMERA as CORE_DEFAULT_CAMERA
from services.core.types import EgoState, NormalisedControl, Route

__all__ = ["ACTOR_COLUMNS", "ACTOR_KIND", "DEFAULT_CAMERA", "Obs", "Privileged", "SimEnv", "StepInfo"]

ACTOR_COLUMNS = ("x_m", "y_m", "yaw_rad", "length_m", "width_m", "speed_mps", "kind")
"""Columns of :meth:`SimEnv.actor_boxes` (world frame; ``kind`` from :data:`ACTOR_KIND`)."""
ACTOR_KIND = {"none": 0, "vehicle": 1, "pedestrian": 2}
"""Actor kind codes of :meth:`SimEnv.actor_boxes` (0 pads unused rows)."""

DEFAULT_CAMERA = CameraInfo(**CORE_DEFAULT_CAMERA.as_dict())
"""144 x 256 pinhole, 90 deg horizontal field of view, 1.4 m above the ground, 1.5 m ahead of the rear axle."""


@dataclass(frozen=True)
class Obs:
    """What an agent sees at one step.

    Attributes:
        step: step index (0 after reset).
        sim_time_s: simulation time [s].
        ego: the ego's rear-axle state.
        ego_history: ``(H, 4)`` past states ``[x_m, y_m, speed_mps, yaw_rad]``, oldest first, the
            last row the current state (padded with the first state after a reset).
        waypoints_xy_m: ``(20, 2)`` route points ahead, 2 m apart, world frame (the first at the
            ego's projection onto the route).
        target_speed_mps: the route's speed limit at the ego (curves and limits ahead included).
        image: ``(H, W, 3)`` uint8 camera frame, or ``None`` when not rendering.
        camera: the camera's intrinsics and mounting.
        ego_z_m, ego_pitch_rad: ground height under the rear axle [m] and body pitch (positive nose down).
        last_control: the command :meth:`SimEnv.step` applied to reach this state (``None``
            after a reset).
        road_half_width_m: half the width of the lane the ego drives in [m] (map knowledge:
            the band around the route centre line the body may use without a lane invasion).
    """

    step: int
    sim_time_s: float
    ego: EgoState
    ego_history: np.ndarray
    waypoints_xy_m: np.ndarray
    target_speed_mps: float
    image: np.ndarray | None
    camera: CameraInfo
    ego_z_m: float = 0.0
    ego_pitch_rad: float = 0.0
    last_control: NormalisedControl | None = None
    road_half_width_m: float = 1.75

    @property
    def route(self) -> Route:
        """The waypoints and the lane's half width as a :class:`services.core.types.Route`."""
        return Route(self.waypoints_xy_m, road_half_width_m=self.road_half_width_m)


@dataclass(frozen=True)
class StepInfo:
    """Outcome of one step and the episode counters so far.

    Attributes:
        step: step index after this step.
        events: this step's events.
        done: whether the episode has ended.
        reason: ``"success"``, ``"collision"``, ``"timeout"`` or ``""`` while running.
        distance_m: distance driven so far [m].
        collisions: steps with a collision so far (0 or 1: a collision ends the episode).
        lane_invasions: distinct lane invasions so far.
        route_progress: fraction of the route length covered (0..1).
    """

    step: int
    events: StepEvents
    done: bool
    reason: str
    distance_m: float
    collisions: int
    lane_invasions: int
    route_progress: float


@dataclass(frozen=True)
class Privileged:
    """Ground truth for the expert autopilot (live objects: read, never modify).

    ``ego_tickets`` are the junction lanes the ego holds a ticket for (issued in arrival order,
    like an NPC's); ``traffic.ego_stop_on(lane)`` says where on such a lane it must yield.
    ``route_crosswalks`` maps the crosswalks the route crosses to their route arc length [m]."""

    town: Town
    network: RoadNetwork
    route: PlannedRoute
    route_s_m: float
    route_d_m: float
    traffic: Traffic
    pedestrians: Pedestrians
    ego: EgoVehicle
    actuation: ActuationParams
    ego_tickets: frozenset[int]
    route_crosswalks: dict[int, float]

    @property
    def route_lanes(self) -> list[int]:
        """Lane ids of the route, in order (including the extension past the destination)."""
        return self.route.lanes


class SimEnv:
    """One episode of a suite, stepped at 20 Hz.

    Args:
        suite: one of :data:`clients.sim.suites.SUITE_NAMES`.
        route_index: route of the suite (for ``town01``: the seed of a sampled route).
        seed: traffic, pedestrians and weather.
        camera: camera intrinsics/mounting (default :data:`DEFAULT_CAMERA`).
        render: render the camera image each step (needs :mod:`clients.sim.render`).
        max_steps: step limit (default: the suite's, 1500).
        history: number of ego states in :attr:`Obs.ego_history`.
        ground_resolution_m: cell size of the renderer's ground raster [m].
    """

    dt_s = DT_S

    def __init__(
        self,
        suite: str,
        route_index: int,
        seed: int,
        camera: CameraInfo | None = None,
        render: bool = True,
        max_steps: int | None = None,
        history: int = 10,
        ground_resolution_m: float = 0.1,
    ):
        if suite not in SUITES:
            raise KeyError(f"unknown suite {suite!r}; known: {', '.join(SUITES)}")
        self.suite, self.route_index, self.seed = suite, route_index, seed
        self.camera = camera or DEFAULT_CAMERA
        self.render = render
        self.max_steps = max_steps or SUITES[suite].max_steps
        self.history_len = history
        self.ground_resolution_m = ground_resolution_m
        self._render_fn = None
        self.world: World | None = None
        self.done = False

    # ------------------------------------------------------------------ api
    def reset(self) -> Obs:
        """Start the episode afresh (identical for identical arguments)."""
        self.world = World(self.suite, self.route_index, self.seed)
        self.done = False
        self.reason = ""
        state = self.world.ego.state(0.0).as_array()
        self._history: deque[np.ndarray] = deque([state] * self.history_len, maxlen=self.history_len)
        self._last_control: NormalisedControl | None = None
        return self._obs()

    def observe(self) -> Obs:
        """The current observation once more (the camera rendered again); changes nothing."""
        return self._obs()

    def step(self, control: NormalisedControl) -> tuple[Obs, StepInfo]:
        """Apply one command for 0.05 s."""
        w = self._world()
        if self.done:
            raise RuntimeError("episode is over; call reset()")
        events = w.step(control)
        self._last_control = control
        self._history.append(w.ego.state(w.time_s).as_array())
        if events.collisions:
            self.done, self.reason = True, "collision"
        elif events.success:
            self.done, self.reason = True, "success"
        elif w.step_count >= self.max_steps:
            self.done, self.reason = True, "timeout"
        info = StepInfo(
            step=w.step_count,
            events=events,
            done=self.done,
            reason=self.reason,
            distance_m=w.distance_m,
            collisions=w.collisions,
            lane_invasions=w.invasions.count,
            route_progress=float(np.clip(w.route_s / w.route.length_m, 0.0, 1.0)),
        )
        return self._obs(), info

    def scene_description(self) -> SceneDescription:
        """The current frame for the renderer (ground raster, actor boxes, camera pose, weather)."""
        return self._world().scene_description(self.camera, self.ground_resolution_m)

    def privileged(self) -> Privileged:
        """Ground truth for the expert."""
        w = self._world()
        return Privileged(
            w.town,
            w.net,
            w.route,
            w.route_s,
            w.route_d,
            w.traffic,
            w.pedestrians,
            w.ego,
            w.params,
            frozenset(w.traffic.ego_tickets),
            w.route_crosswalks,
        )

    def actor_boxes(self, max_actors: int = 48, radius_m: float = 60.0) -> np.ndarray:
        """Ground-truth boxes of the NPC vehicles and pedestrians nearest the ego (privileged:
        training labels and evaluation diagnosis only, never an agent's input).

        Returns ``(max_actors, 7)`` float32 rows ``[x_m, y_m, yaw_rad, length_m, width_m,
        speed_mps, kind]`` (:data:`ACTOR_COLUMNS`, world frame, box centres) of the actors within
        ``radius_m`` of the ego's rear axle, nearest first; rows past the last actor are zeros
        (``kind`` 0). A pedestrian's speed is its walking speed (0 while it waits).
        """
        from clients.sim.pedestrians import PED_LENGTH_M, PED_WIDTH_M, WAIT

        w = self._world()
        tr, pd = w.traffic, w.pedestrians
        rows = np.zeros((tr.n + pd.n, 7))
        if tr.n:
            rows[: tr.n] = np.column_stack(
                [tr.xy, tr.yaw, tr.length, tr.width, tr.v, np.full(tr.n, ACTOR_KIND["vehicle"])]
            )
        if pd.n:
            speed = np.where(pd.mode == WAIT, 0.0, pd.speed)
            rows[tr.n :] = np.column_stack(
                [
                    pd.xy,
                    pd.yaw,
                    np.full(pd.n, PED_LENGTH_M),
                    np.full(pd.n, PED_WIDTH_M),
                    speed,
                    np.full(pd.n, ACTOR_KIND["pedestrian"]),
                ]
            )
        dist = np.hypot(rows[:, 0] - w.ego.x, rows[:, 1] - w.ego.y)
        order = np.argsort(dist, kind="stable")
        order = order[dist[order] <= radius_m][:max_actors]
        out = np.zeros((max_actors, 7), dtype=np.float32)
        out[: len(order)] = rows[order]
        return out

    # ------------------------------------------------------------- helpers
    def _world(self) -> World:
        if self.world is None:
            raise RuntimeError("call reset() first")
        return self.world

    def _obs(self) -> Obs:
        w = self._world()
        image = None
        if self.render:
            if self._render_fn is None:
                from clients.sim.render import render_camera

                self._render_fn = render_camera
            image = self._render_fn(self.scene_description())
        ego = w.ego
        wps = w.route.point_at(w.route_s + 2.0 * np.arange(20))
        return Obs(
            step=w.step_count,
            sim_time_s=w.time_s,
            ego=ego.state(w.time_s),
            ego_history=np.array(self._history),
            waypoints_xy_m=wps,
            target_speed_mps=w.target_speed(),
            image=image,
            camera=self.camera,
            ego_z_m=float(w.town.terrain.height(ego.x, ego.y)),
            ego_pitch_rad=ego.pitch(),
            last_control=self._last_control,
            road_half_width_m=0.5
            * float(w.town.network.lanes[w.route.lanes[w.route.lane_index_at(w.route_s)]].width_m),
        )
