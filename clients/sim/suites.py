"""Evaluation suites ("CARNOVEL-lite"): towns, fixed routes, traffic density and weathers.

An episode is ``(suite, route_index, seed)``. The route is fixed per suite and index (for
``town01`` route ``i`` is :func:`sample_route` with seed ``i``, used for data collection);
the seed sets the traffic spawn, pedestrians and the weather.

==============  ======  ================  ===========  =====================================
suite           routes  vehicles          pedestrians  what is new
==============  ======  ================  ===========  =====================================
town01          any     30-60             50-100       training town (grid, 90 deg junctions)
town01_hills    any     30-60             50-100       training town: town01's roads on slopes
town01_busy     any     70-80             60-100       training town: town01 in dense traffic
abnormal_turns  7       25-40             40-60        junctions at odd angles, hairpins
busy_town       11      95-105            80-100       dense grid, heavy traffic
hills           4       15-30             30-50        road grade up to ~9 %
roundabouts     5       25-40             30-50        multi-exit roundabouts
==============  ======  ================  ===========  =====================================

A route is given by node names: ``origin = (a, b, fraction[, k])`` is the point at
``fraction`` of the lane driven from node ``a`` to node ``b`` (on the ``k``-th road joining
them), likewise the destination.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from clients.sim.route import RoutePlanner
from clients.sim.scene import Weather
from clients.sim.towns import get_town

__all__ = [
    "SUITES",
    "SUITE_NAMES",
    "UNSEEN_SUITES",
    "WEATHERS",
    "RouteEnds",
    "RouteSpec",
    "SuiteSpec",
    "num_routes",
    "resolve_route",
    "sample_route",
]

WEATHERS: dict[str, Weather] = {
    "clear_noon": Weather("clear_noon"),
    "overcast": Weather("overcast", (120, 128, 138), (172, 176, 182), 0.8, (0.95, 0.97, 1.0), 250.0),
    "wet_sunset": Weather("wet_sunset", (60, 70, 130), (240, 160, 110), 0.75, (1.1, 0.9, 0.8), 200.0),
    "night": Weather("night", (5, 8, 20), (25, 30, 50), 0.35, (0.8, 0.85, 1.1), 120.0),
}
"""The four lighting/colour variants, chosen per episode by the seed."""


@dataclass(frozen=True)
class RouteSpec:
    """Fixed origin and destination, each ``(node_a, node_b, fraction[, k])``."""

    origin: tuple
    destination: tuple


@dataclass(frozen=True)
class RouteEnds:
    """A resolved route: origin and destination as ``(lane id, s [m])``."""

    origin_lane: int
    origin_s_m: float
    dest_lane: int
    dest_s_m: float


@dataclass(frozen=True)
class SuiteSpec:
    """One suite: its town, fixed routes and the traffic ranges (inclusive) sampled per seed."""

    name: str
    town: str
    routes: tuple[RouteSpec, ...]
    vehicles: tuple[int, int]
    pedestrians: tuple[int, int]
    weathers: tuple[str, ...] = tuple(WEATHERS)
    max_steps: int = 1500


def _r(o: tuple, d: tuple) -> RouteSpec:
    return RouteSpec(o, d)


SUITES: dict[str, SuiteSpec] = {
    "town01": SuiteSpec("town01", "town01", (), (30, 60), (50, 100)),
    "town01_hills": SuiteSpec("town01_hills", "town01_hills", (), (30, 60), (50, 100)),
    # town01's roads with about busy_town's vehicles per km of road (37-42): junction traffic
    # that the expert yields to, for the goal flow's data (a training town, not a test suite)
    "town01_busy": SuiteSpec("town01_busy", "town01", (), (70, 80), (60, 100)),
    "abnormal_turns": SuiteSpec(
        "abnormal_turns",
        "abnormal_turns",
        (
            _r(("A", "B", 0.4), ("D", "E", 0.5)),
            _r(("D", "A", 0.3), ("B", "E", 0.6)),
            _r(("D", "E", 0.6, 1), ("E", "F", 0.5)),
            _r(("F", "E", 0.3), ("C", "B", 0.5)),
            _r(("B", "C", 0.5), ("C", "F", 0.8, 1)),
            _r(("E", "D", 0.3, 1), ("D", "A", 0.6)),
            _r(("C", "E", 0.4), ("D", "A", 0.5)),
        ),
        (25, 40),
        (40, 60),
    ),
    "busy_town": SuiteSpec(
        "busy_town",
        "busy_town",
        (
            _r(("n01", "n11", 0.4), ("n31", "n32", 0.3)),
            _r(("n50", "n40", 0.4), ("n31", "n21", 0.5)),
            _r(("n14", "n13", 0.5), ("n22", "n32", 0.5)),
            _r(("n53", "n43", 0.5), ("n32", "n31", 0.5)),
            _r(("n20", "n21", 0.3), ("n12", "n02", 0.5)),
            _r(("n44", "n34", 0.5), ("n23", "n22", 0.5)),
            _r(("n02", "n12", 0.5), ("n23", "n33", 0.5)),
            _r(("n33", "n32", 0.5), ("n41", "n51", 0.5)),
            _r(("n10", "n20", 0.5), ("n22", "n32", 0.5)),
            _r(("n51", "n52", 0.5), ("n43", "n33", 0.5)),
            _r(("n22", "n23", 0.5), ("n32", "n31", 0.5)),
        ),
        (95, 105),
        (80, 100),
    ),
    "hills": SuiteSpec(
        "hills",
        "hills",
        (
            _r(("SW", "S", 0.3), ("N", "NE", 0.5)),
            _r(("NE", "SE", 0.2), ("S", "SW", 0.6)),
            _r(("NW", "SW", 0.3), ("S", "N", 0.6)),
            _r(("N", "S", 0.2), ("SE", "NE", 0.6)),
        ),
        (15, 30),
        (30, 50),
    ),
    "roundabouts": SuiteSpec(
        "roundabouts",
        "roundabouts",
        (
            _r(("R1", "R3", 0.5), ("R2", "R1", 0.3)),
            _r(("N", "R3", 0.3), ("R3", "R1", 0.7)),
            _r(("R2", "R1", 0.6), ("R1", "N", 0.1)),
            _r(("R3", "R2", 0.5), ("R2", "N", 0.1)),
            _r(("R2", "R1", 0.9, 1), ("R1", "R3", 0.6)),
        ),
        (25, 40),
        (30, 50),
    ),
}
"""All suites by name."""
SUITE_NAMES = tuple(SUITES)
"""``("town01", "town01_hills", "town01_busy", "abnormal_turns", "busy_town", "hills", "roundabouts")``."""
UNSEEN_SUITES = ("abnormal_turns", "busy_town", "hills", "roundabouts")
"""The test suites (never used for training)."""


def num_routes(suite: str) -> int:
    """Number of fixed routes of ``suite`` (``town01`` has none: its routes are sampled)."""
    return len(SUITES[suite].routes)


def _end(town_name: str, spec: tuple) -> tuple[int, float]:
    town = get_town(town_name)
    a, b, frac, *k = spec
    lane = town.lane_between(a, b, *k)
    return lane, float(frac * town.network.length[lane])


def sample_route(
    seed: int, town: str = "town01", min_length_m: float = 120.0, max_length_m: float = 260.0
) -> RouteEnds:
    """A random route on ``town`` whose length is in ``[min_length_m, max_length_m]`` (deterministic in ``seed``)."""
    net = get_town(town).network
    planner = RoutePlanner(net)
    rng = np.random.default_rng([seed, 7_919])
    roads = [ln.id for ln in net.lanes if ln.kind == "road"]
    for _ in range(1000):
        o, d = rng.choice(roads, size=2)
        so = float(rng.uniform(0.25, 0.75) * net.length[o])
        sd = float(rng.uniform(0.25, 0.75) * net.length[d])
        route = planner.plan_lanes(int(o), so, int(d), sd)
        if min_length_m <= route.length_m <= max_length_m:
            return RouteEnds(int(o), so, int(d), sd)
    raise RuntimeError("no route found in the length range")


def resolve_route(suite: str, route_index: int) -> RouteEnds:
    """Origin and destination lanes of route ``route_index`` of ``suite``."""
    spec = SUITES[suite]
    if not spec.routes:
        return sample_route(route_index, spec.town)
    if not 0 <= route_index < len(spec.routes):
        raise IndexError(f"{suite} has {len(spec.routes)} routes, got index {route_index}")
    r = spec.routes[route_index]
    (ol, os_), (dl, ds) = _end(spec.town, r.origin), _end(spec.town, r.destination)
    return RouteEnds(ol, os_, dl, ds)
