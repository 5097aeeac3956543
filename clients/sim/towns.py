"""Deterministic road layouts of the built-in towns (one per suite) and their cached builds.

* ``town01``: 5 x 4 grid (70 m x 60 m blocks), two-lane roads, 90 deg T- and X-junctions.
* ``town01_hills``: town01's roads over rolling terrain (four hills and two valleys, grades up to
  about 9 %): a *training* town, so that the learned parts see slopes without ever seeing the
  ``hills`` test town (whose layout and terrain differ).
* ``busy_town``: denser 6 x 5 grid (55 m x 50 m blocks), all X-junctions inside.
* ``abnormal_turns``: junctions at 50-70 deg and 110-130 deg, a five-road junction, and two
  hairpin roads (180 deg bends of 12-14 m radius).
* ``hills``: a ladder of roads over a terrain of Gaussian hills and a valley (grades up to
  about 9 %).
* ``roundabouts``: three roundabouts (4, 4 and 3 arms) linked by straight roads and a loop.

:func:`get_town` builds a town once per process and caches it (towns are immutable).
"""

from __future__ import annotations

import functools

from clients.sim.builder import EdgeSpec, Layout, NodeSpec, Town, build_town
from clients.sim.terrain import Terrain

__all__ = ["TOWN_NAMES", "get_town", "layout"]


def _grid(name: str, xs: list[float], ys: list[float], removed: set[tuple[str, str]], limit: float) -> Layout:
    nodes = [NodeSpec(f"n{i}{j}", x, y) for j, y in enumerate(ys) for i, x in enumerate(xs)]
    edges = []
    for j in range(len(ys)):
        for i in range(len(xs)):
            right, up = (f"n{i}{j}", f"n{i + 1}{j}"), (f"n{i}{j}", f"n{i}{j + 1}")
            if i + 1 < len(xs) and right not in removed:
                edges.append(EdgeSpec(*right, limit_mps=limit, centre="dashed"))
            if j + 1 < len(ys) and up not in removed:
                edges.append(EdgeSpec(*up, limit_mps=limit, centre="solid"))
    return Layout(name, tuple(nodes), tuple(edges))


def _town01() -> Layout:
    removed = {("n11", "n21"), ("n22", "n32")}
    return _grid("town01", [0.0, 70.0, 140.0, 210.0, 280.0], [0.0, 60.0, 120.0, 180.0], removed, 9.0)


def _town01_hills() -> Layout:
    grid = _town01()
    terrain = Terrain(
        bumps=(
            (70.0, 60.0, 5.2, 42.0, 38.0),  # hill on the junction n11
            (210.0, 120.0, 5.6, 45.0, 40.0),  # hill on n32
            (140.0, 180.0, 4.0, 50.0, 35.0),  # bump on the north road
            (280.0, 30.0, 4.4, 38.0, 45.0),  # bump on the east road
            (35.0, 150.0, -4.0, 40.0, 40.0),  # valley in the west
            (175.0, 30.0, -3.6, 45.0, 35.0),  # valley in the south
        )
    )
    return Layout("town01_hills", grid.nodes, grid.edges, terrain)


def _busy_town() -> Layout:
    xs = [0.0, 55.0, 110.0, 165.0, 220.0, 275.0]
    ys = [0.0, 50.0, 100.0, 150.0, 200.0]
    return _grid("busy_town", xs, ys, set(), 8.5)


def _abnormal_turns() -> Layout:
    nodes = (
        NodeSpec("A", 0.0, 0.0),
        NodeSpec("B", 130.0, 0.0),
        NodeSpec("C", 260.0, 0.0),
        NodeSpec("D", 60.0, 115.0),
        NodeSpec("E", 195.0, 120.0),
        NodeSpec("F", 330.0, 110.0),
    )
    edges = (
        EdgeSpec("A", "B", centre="dashed"),
        EdgeSpec("B", "C", centre="dashed"),
        EdgeSpec("A", "D", centre="solid"),
        EdgeSpec("B", "D", centre="solid"),
        EdgeSpec("B", "E", centre="solid"),
        EdgeSpec("C", "E", centre="solid"),
        EdgeSpec("C", "F", centre="solid"),
        EdgeSpec("D", "E", centre="dashed"),
        EdgeSpec("E", "F", centre="dashed"),
        # Hairpin up the hill behind D and back down to E (a 180 deg bend of radius 12 m).
        EdgeSpec(
            "D",
            "E",
            via=((55.0, 210.0), (79.0, 210.0), (84.0, 165.0)),
            radius_m=12.0,
            limit_mps=8.0,
            centre="solid",
        ),
        # Hairpin loop from F out east and back to C (radius 14 m).
        EdgeSpec(
            "F",
            "C",
            via=((400.0, 110.0), (400.0, 82.0), (330.0, -40.0)),
            radius_m=14.0,
            limit_mps=8.0,
            centre="solid",
        ),
    )
    return Layout("abnormal_turns", nodes, edges)


def _hills() -> Layout:
    nodes = (
        NodeSpec("SW", 0.0, 0.0),
        NodeSpec("S", 130.0, 0.0),
        NodeSpec("SE", 260.0, 0.0),
        NodeSpec("NW", 0.0, 170.0),
        NodeSpec("N", 130.0, 170.0),
        NodeSpec("NE", 260.0, 170.0),
    )
    edges = (
        EdgeSpec("SW", "S", centre="dashed"),
        EdgeSpec("S", "SE", centre="dashed"),
        EdgeSpec("NW", "N", centre="dashed"),
        EdgeSpec("N", "NE", centre="dashed"),
        EdgeSpec("SW", "NW", centre="solid"),
        EdgeSpec("S", "N", centre="solid"),
        EdgeSpec("SE", "NE", centre="solid"),
    )
    terrain = Terrain(
        bumps=(
            (130.0, 85.0, 9.0, 45.0, 55.0),  # hill under the middle road
            (0.0, 80.0, 7.0, 40.0, 45.0),  # hill on the west road
            (260.0, 90.0, -6.0, 45.0, 45.0),  # valley on the east road
            (195.0, 0.0, 6.0, 35.0, 40.0),  # bump on the south road
            (65.0, 175.0, 5.0, 35.0, 35.0),  # bump on the north road
        )
    )
    return Layout("hills", nodes, edges, terrain)


def _roundabouts() -> Layout:
    nodes = (
        NodeSpec("R1", 0.0, 0.0, "roundabout", 16.0),
        NodeSpec("R2", 200.0, 0.0, "roundabout", 18.0),
        NodeSpec("R3", 100.0, 160.0, "roundabout", 15.0),
        NodeSpec("N", 100.0, 280.0),
    )
    edges = (
        EdgeSpec("R1", "R2", centre="dashed"),
        EdgeSpec("R1", "R3", centre="solid"),
        EdgeSpec("R2", "R3", centre="solid"),
        EdgeSpec("R3", "N", centre="dashed"),
        EdgeSpec("R1", "N", via=((-120.0, 0.0), (-120.0, 280.0)), radius_m=25.0, centre="dashed"),
        EdgeSpec("R2", "N", via=((320.0, 0.0), (320.0, 280.0)), radius_m=25.0, centre="dashed"),
        EdgeSpec("R1", "R2", via=((0.0, -110.0), (200.0, -110.0)), radius_m=25.0, centre="dashed"),
    )
    return Layout("roundabouts", nodes, edges)


_LAYOUTS = {
    "town01": _town01,
    "town01_hills": _town01_hills,
    "busy_town": _busy_town,
    "abnormal_turns": _abnormal_turns,
    "hills": _hills,
    "roundabouts": _roundabouts,
}
TOWN_NAMES = tuple(_LAYOUTS)
"""Names of the built-in towns."""


def layout(name: str) -> Layout:
    """The road layout of town ``name``."""
    if name not in _LAYOUTS:
        raise KeyError(f"unknown town {name!r}; known: {', '.join(TOWN_NAMES)}")
    return _LAYOUTS[name]()


@functools.cache
def get_town(name: str) -> Town:
    """The built town ``name`` (built on first use, then cached for the process)."""
    return build_town(layout(name))
