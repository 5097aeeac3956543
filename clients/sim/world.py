"""One episode's world: town, route, ego, NPC vehicles, pedestrians and event detection.

Step order (``dt = 0.05 s``): ego actuation and kinematics; ego route tracking; the ego's
lane occupancy and junction ticket request; NPC vehicles (and junction tickets); pedestrians;
events.

Randomness: the generator streams are derived from ``(seed, route_index, suite)``
(``numpy.random.default_rng([seed, route_index, crc32(suite), stream])``), so the same
episode and the same controls give identical trajectories.
"""

from __future__ import annotations

import math
import zlib
from dataclasses import dataclass, field

import numpy as np

from clients.sim.builder import CROSSWALK_WIDTH_M, Town
from clients.sim.events import SUCCESS_RADIUS_M, CollisionHit, LaneInvasionDetector, find_collisions
from clients.sim.pedestrians import PED_LENGTH_M, PED_WIDTH_M, Pedestrians
from clients.sim.raster import event_rasters, ground_texture
from clients.sim.route import PlannedRoute, RoutePlanner
from clients.sim.scene import Boxes, CameraInfo, SceneDescription, Weather
from clients.sim.suites import SUITES, WEATHERS, resolve_route
from clients.sim.towns import get_town
from clients.sim.traffic import EgoInput, Traffic
from clients.sim.vehicle import ActuationParams, EgoVehicle
from services.core.constants import STEP_S
from services.core.types import NormalisedControl

__all__ = ["DT_S", "StepEvents", "World"]

DT_S = STEP_S
"""Simulation step [s] (20 Hz)."""
EGO_LANE_RADIUS_M = 2.1
"""The ego blocks an NPC lane when one of its body points (:data:`EGO_BODY_POINTS_M`) is within
this of the lane centre line [m]: a 1.2 m disc around the point meets a 1.9 m wide NPC."""
EGO_BODY_POINTS_M = (-1.35, 0.0, 1.35)
"""Points along the ego's axis, from its body centre [m], that stand for the body when NPC lanes
are checked (rear, centre, front); each covers a disc of :data:`EGO_BODY_DISC_M`."""
EGO_BODY_DISC_M = 1.2
"""Radius of the body discs around :data:`EGO_BODY_POINTS_M` along a lane [m]."""


@dataclass(frozen=True)
class StepEvents:
    """What happened in one step.

    Attributes:
        collisions: actors the ego overlaps.
        lane_invasion: kind of a newly started invasion (``"off_road"``, ``"wrong_side"``,
            ``"solid_line"``) or ``""``.
        success: the ego reached the destination.
        distance_m: distance driven in this step [m].
    """

    collisions: tuple[CollisionHit, ...] = ()
    lane_invasion: str = ""
    success: bool = False
    distance_m: float = 0.0


@dataclass
class World:
    """The simulated world of one episode ``(suite, route_index, seed)``."""

    suite: str
    route_index: int
    seed: int
    town: Town = field(init=False)
    route: PlannedRoute = field(init=False)

    def __post_init__(self) -> None:
        spec = SUITES[self.suite]
        self.town = get_town(spec.town)
        net = self.town.network
        self.net = net

        def rng(stream: int) -> np.random.Generator:
            return np.random.default_rng(
                [self.seed, self.route_index, zlib.crc32(self.suite.encode()), stream]
            )

        ends = resolve_route(self.suite, self.route_index)
        self.route = RoutePlanner(net).plan_lanes(
            ends.origin_lane, ends.origin_s_m, ends.dest_lane, ends.dest_s_m
        )
        r0 = rng(0)
        self.weather: Weather = WEATHERS[spec.weathers[int(r0.integers(len(spec.weathers)))]]
        n_veh = int(r0.integers(spec.vehicles[0], spec.vehicles[1] + 1))
        n_ped = int(r0.integers(spec.pedestrians[0], spec.pedestrians[1] + 1))
        start = net.lanes[ends.origin_lane].position(ends.origin_s_m)
        yaw = net.lanes[ends.origin_lane].heading_at(ends.origin_s_m)
        self.params = ActuationParams()
        self.ego = EgoVehicle(start[0], start[1], yaw, 0.0, self.params, self.town.terrain)
        ahead = self.route.point_at(15.0)
        keep = np.array([[*start, 14.0], [*ahead, 14.0]])
        self.traffic = Traffic(net, n_veh, rng(1), keep)
        self.pedestrians = Pedestrians(self.town, n_ped, rng(2))
        self.invasions = LaneInvasionDetector(net, event_rasters(self.town.name))
        self.step_count = 0
        self.time_s = 0.0
        self.route_s = 0.0
        self.route_d = 0.0
        self.distance_m = 0.0
        self.collisions = 0
        self.ego_objects: list[tuple[int, float, float, float]] = []
        self.stationary_s = 0.0
        self.route_lane_index = np.full(len(net.lanes), -1, dtype=np.int64)
        for k, lane in reversed(list(enumerate(self.route.lanes))):
            self.route_lane_index[lane] = k
        # Crosswalks on the route: id -> route s of the crossing.
        lane_pos = {lane: k for k, lane in enumerate(self.route.lanes)}
        self.route_crosswalks: dict[int, float] = {}
        cws = self.town.crosswalks
        self.cw_lanes = np.array([[ln for ln, _ in c.lanes] for c in cws], dtype=np.int64).reshape(
            len(cws), 2
        )
        self.cw_s = np.array([[s for _, s in c.lanes] for c in cws], dtype=float).reshape(len(cws), 2)
        self.cw_centre = np.array([c.points.mean(axis=0) for c in cws]).reshape(len(cws), 2)
        for cw in self.town.crosswalks:
            for lane, s in cw.lanes:
                if lane in lane_pos:
                    self.route_crosswalks[cw.id] = float(self.route.lane_start_s[lane_pos[lane]] + s)
        self._update_ego_context()

    # ------------------------------------------------------------ the ego
    def _update_ego_context(self) -> None:
        """Route tracking, the lanes the ego body blocks, and its junction window/ticket request."""
        ego = self.ego
        self.route_s, self.route_d, _ = self.route.project((ego.x, ego.y), self.route_s, (-3.0, 12.0))
        self.ego_objects = self._blocked_lanes()
        self.stationary_s = self.stationary_s + DT_S if ego.v < 0.1 else 0.0
        window: set[int] = set()
        rear_on: dict[int, float] = {}
        request, exit_lane, request_dist = -1, -1, 0.0
        if abs(self.route_d) < 4.0:  # junction lanes within reach ahead, or under the body
            front = self.route_s + ego.front_offset_m()
            rear = self.route_s - (ego.length_m - ego.front_offset_m())
            reach = max(15.0, ego.v**2 / 3.0 + 12.0)
            for lane, s0, s1, after in self.route.junctions:
                if not (s0 - front < reach and s1 > rear - 1.0):
                    continue
                window.add(lane)
                rear_on[lane] = rear - s0
                wants = request < 0 and front < s0 + 0.5 and lane not in self.traffic.junctions.ego
                if wants and (ego.v > 0.2 or s0 - front < 3.0) and self._first_in_queue(front, s0):
                    request, exit_lane, request_dist = lane, after, s0 - front
        self.ego_input = EgoInput(
            self.ego_objects,
            window,
            rear_on,
            request,
            exit_lane,
            request_dist,
            self.stationary_s,
            ego.length_m,
            ego.v,
        )

    def _blocked_lanes(self) -> list[tuple[int, float, float, float]]:
        """``(lane, s, speed along the lane, length)`` of every NPC lane the ego's body blocks.

        The body is three points on its axis (:data:`EGO_BODY_POINTS_M`); a lane is blocked when
        one of them is within :data:`EGO_LANE_RADIUS_M` of its centre line. The object spans the
        hitting points' arc lengths ``[s_min - r, s_max + r]`` on that lane (``r`` =
        :data:`EGO_BODY_DISC_M`), so an ego standing across a lane with only its front or rear
        in it still stops the NPCs there (its centre alone is not enough: a car turning left that
        waits with its nose in the oncoming lane was rammed)."""
        ego = self.ego
        cx, cy = ego.center()
        c, sn = math.cos(ego.yaw), math.sin(ego.yaw)
        spans: dict[int, list[float]] = {}
        for offset in EGO_BODY_POINTS_M:
            lanes, s, _, _ = self.net.lanes_near((cx + offset * c, cy + offset * sn), EGO_LANE_RADIUS_M)
            for lane, s_m in zip(lanes, s, strict=True):
                span = spans.setdefault(int(lane), [float(s_m), float(s_m)])
                span[0], span[1] = min(span[0], float(s_m)), max(span[1], float(s_m))
        if not spans:
            return []
        lanes = np.fromiter(spans, dtype=np.int64)
        lo = np.array([spans[int(k)][0] for k in lanes])
        hi = np.array([spans[int(k)][1] for k in lanes])
        mid = (lo + hi) / 2.0
        _, hdg = self.net.polys.sample(lanes, mid)
        v_along = ego.v * np.cos(ego.yaw - hdg)
        length = hi - lo + 2.0 * EGO_BODY_DISC_M
        return [
            (int(a), float(b), float(v), float(n))
            for a, b, v, n in zip(lanes, mid, v_along, length, strict=True)
        ]

    def _first_in_queue(self, front_s: float, stop_s: float) -> bool:
        """No NPC on the route between the ego's front and the junction start."""
        tr = self.traffic
        if tr.n == 0:
            return True
        k = self.route_lane_index[tr.lane]
        on = k >= 0
        rs = self.route.lane_start_s[np.maximum(k, 0)] + tr.s - tr.length / 2.0
        return not np.any(on & (rs > front_s) & (rs < stop_s - 0.5))

    def crosswalks_safe(self, cws: np.ndarray) -> np.ndarray:
        """For each crosswalk id: no vehicle over it or due there within 4 s (+6 m)."""
        cws = np.asarray(cws, dtype=np.int64)
        lanes = self.cw_lanes[cws].reshape(-1)
        s = self.cw_s[cws].reshape(-1)
        safe = np.ones(len(cws), dtype=bool)
        tr = self.traffic
        half = CROSSWALK_WIDTH_M / 2.0
        if tr.n:
            d = tr.distance_to(lanes, s).reshape(tr.n, len(cws), -1)
            behind = (tr.length / 2.0 + half + 0.5)[:, None, None]
            ahead = (tr.length / 2.0 + half + 4.0 * tr.v + 6.0)[:, None, None]
            safe &= ~np.any((d > -behind) & (d < ahead), axis=(0, 2))
        ego = self.ego
        cx, cy = ego.center()
        safe &= np.hypot(self.cw_centre[cws, 0] - cx, self.cw_centre[cws, 1] - cy) >= 7.0
        for m, cw in enumerate(cws):
            if safe[m] and cw in self.route_crosswalks:
                d = self.route_crosswalks[cw] - (self.route_s + 1.35)
                if -(ego.length_m / 2 + half + 0.5) < d < ego.length_m / 2 + half + 4.0 * ego.v + 6.0:
                    safe[m] = False
        return safe

    # --------------------------------------------------------------- step
    def step(self, control: NormalisedControl) -> StepEvents:
        """Advance the world by one step of :data:`DT_S` under the ego command."""
        ego = self.ego
        ego.step(control, DT_S)
        dist = ego.v * DT_S
        self.distance_m += dist
        self.step_count += 1
        self.time_s = self.step_count * DT_S
        self._update_ego_context()
        self.traffic.step(DT_S, self.ego_input, self.pedestrians.stop_points())
        self.pedestrians.step(DT_S, self.crosswalks_safe)
        cx, cy = ego.center()
        hits: list[CollisionHit] = []
        tr, pd = self.traffic, self.pedestrians
        for i in find_collisions(
            (cx, cy), ego.yaw, ego.length_m, ego.width_m, tr.xy, tr.yaw, tr.length, tr.width
        ):
            hits.append(CollisionHit("vehicle", int(i)))
        n = pd.n
        for i in find_collisions(
            (cx, cy),
            ego.yaw,
            ego.length_m,
            ego.width_m,
            pd.xy,
            pd.yaw,
            np.full(n, PED_LENGTH_M),
            np.full(n, PED_WIDTH_M),
        ):
            hits.append(CollisionHit("pedestrian", int(i)))
        self.collisions += len(hits) > 0
        invasion = self.invasions.update(cx, cy, ego.yaw, ego.length_m, ego.width_m)
        to_dest = math.hypot(ego.x - self.route.destination[0], ego.y - self.route.destination[1])
        success = to_dest <= SUCCESS_RADIUS_M and self.route_s >= self.route.length_m - 30.0
        return StepEvents(tuple(hits), invasion, success, dist)

    # ------------------------------------------------------------ outputs
    def target_speed(self) -> float:
        """Route speed limit at the ego (curvature- and limit-aware, obstacles ignored) [m/s]."""
        return self.route.speed_at(self.route_s)

    def scene_description(self, camera: CameraInfo, ground_resolution_m: float = 0.1) -> SceneDescription:
        """Everything the camera renderer needs for the current frame."""
        from clients.sim.render.geometry import camera_pose_from_vehicle

        ground = ground_texture(self.town.name, ground_resolution_m)
        terrain = self.town.terrain
        tr, pd = self.traffic, self.pedestrians
        xy = np.concatenate([tr.xy.reshape(-1, 2), pd.xy.reshape(-1, 2)])
        h = np.concatenate([tr.height, pd.height])
        z = terrain.height(xy[:, 0], xy[:, 1]) + h / 2.0 if len(xy) else np.zeros(0)
        boxes = Boxes(
            centers_xyz_m=np.column_stack([xy, z]) if len(xy) else np.zeros((0, 3)),
            sizes_lwh_m=np.column_stack(
                [
                    np.concatenate([tr.length, np.full(pd.n, PED_LENGTH_M)]),
                    np.concatenate([tr.width, np.full(pd.n, PED_WIDTH_M)]),
                    h,
                ]
            )
            if len(xy)
            else np.zeros((0, 3)),
            yaws_rad=np.concatenate([tr.yaw, pd.yaw]),
            colors_rgb=np.concatenate([tr.color.reshape(-1, 3), pd.color.reshape(-1, 3)]).astype(np.uint8),
        )
        ego = self.ego
        z_ground = float(terrain.height(ego.x, ego.y))
        pose = camera_pose_from_vehicle(ego.x, ego.y, z_ground, ego.yaw, ego.pitch(), camera)
        return SceneDescription(
            ground=ground, boxes=boxes, camera=camera, camera_pose=pose, weather=self.weather
        )
