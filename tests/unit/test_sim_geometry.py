"""Geometry of the built-in simulator: polylines, boxes, lane network, route planner."""

from __future__ import annotations

import math

import numpy as np
import pytest

from clients.sim.geometry import PolylineSet, boxes_overlap, fillet_polyline
from clients.sim.network import CONFLICT_DISTANCE_M
from clients.sim.route import RoutePlanner
from clients.sim.suites import SUITES, UNSEEN_SUITES, num_routes, resolve_route, sample_route
from clients.sim.towns import TOWN_NAMES, get_town


def test_fillet_has_exact_radius():
    pts = fillet_polyline(np.array([[0.0, 0.0], [50.0, 0.0], [50.0, 50.0]]), 10.0, spacing_m=0.5)
    # Points on the arc are exactly 10 m from the centre (40, 10).
    r = np.hypot(pts[:, 0] - 40.0, pts[:, 1] - 10.0)
    on_arc = (pts[:, 0] > 40.0) & (pts[:, 1] < 10.0)
    assert on_arc.sum() > 10
    assert np.allclose(r[on_arc], 10.0, atol=5e-3)  # chords of 0.5 m sag by <= 0.5^2 / (8 r)
    assert np.all(np.linalg.norm(np.diff(pts, axis=0), axis=1) <= 0.5 + 1e-9)


def test_fillet_rejects_radius_too_large():
    with pytest.raises(ValueError):
        fillet_polyline(np.array([[0.0, 0.0], [5.0, 0.0], [5.0, 5.0]]), 20.0)


def test_projection_recovers_frenet_coordinates():
    lane = get_town("town01").network.lanes[0]
    rng = np.random.default_rng(0)
    for s, d in zip(rng.uniform(1, lane.length_m - 1, 20), rng.uniform(-1.5, 1.5, 20), strict=True):
        p = lane.position(s, d)
        s2, d2 = lane.frenet(p)
        assert s2 == pytest.approx(s, abs=1e-6)
        assert d2 == pytest.approx(d, abs=1e-6)


def test_polyline_set_matches_per_lane_interpolation():
    net = get_town("roundabouts").network
    ids = np.arange(len(net.lanes))
    s = net.length * 0.37
    xy, hdg = net.polys.sample(ids, s)
    for i in (0, 7, len(ids) - 1):
        assert np.allclose(xy[i], net.lanes[i].position(s[i]), atol=1e-9)
        assert math.cos(hdg[i] - net.lanes[i].heading_at(s[i])) > 0.999
    with pytest.raises(ValueError):
        PolylineSet([np.zeros((1, 2))])


def test_separating_axis_test():
    # Rotated 45 deg box whose bounding box overlaps the other box but which itself does not.
    a = np.array([0.0, 0.0])
    b = np.array([[3.0, 3.0], [2.0, 0.0], [0.0, 2.4], [0.0, 1.0]])
    hit = boxes_overlap(
        a, 0.0, 4.0, 2.0, b, np.array([math.pi / 4, 0.0, 0.0, 0.3]), np.full(4, 4.0), np.full(4, 2.0)
    )
    assert hit.tolist() == [False, True, False, True]
    # Symmetric.
    assert (
        boxes_overlap(b[0], math.pi / 4, 4.0, 2.0, a[None], np.zeros(1), np.full(1, 4.0), np.full(1, 2.0))[0]
        == hit[0]
    )


@pytest.mark.parametrize("name", TOWN_NAMES)
def test_network_is_strongly_connected_and_drivable(name):
    net = get_town(name).network
    assert net.strongly_connected()
    for ln in net.lanes:
        assert ln.successors, ln.id
        assert np.all(np.diff(ln.s) > 0)
        # The ego's minimum turning radius at full lock is 2.7 / tan(0.62) = 3.8 m: keep a margin.
        assert 1.0 / max(np.max(np.abs(ln.kappa)), 1e-9) > 5.5, (ln.id, ln.kind)
        for j in ln.successors:  # consecutive lanes join without a gap or a kink
            nxt = net.lanes[j]
            assert np.linalg.norm(ln.points[-1] - nxt.points[0]) < 1e-6
            assert math.cos(ln.heading[-1] - nxt.heading[0]) > 0.99


def test_conflicts_are_symmetric_and_geometric():
    net = get_town("town01").network
    for ln in net.lanes:
        for c in ln.conflicts:
            other = net.lanes[c]
            assert ln.id in other.conflicts and other.group == ln.group
            dmin = np.min(np.linalg.norm(ln.points[:, None] - other.points[None], axis=2))
            assert dmin < CONFLICT_DISTANCE_M
            s_in, s_out = ln.conflict_span[c]
            assert 0.0 <= s_in <= s_out <= ln.length_m + 1e-9


def test_x_junction_straights_conflict_only_when_crossing():
    net = get_town("busy_town").network
    groups: dict[int, list] = {}
    for ln in net.lanes:
        if ln.kind == "junction":
            groups.setdefault(ln.group, []).append(ln)
    x_junctions = [g for g in groups.values() if len(g) == 12]
    assert len(x_junctions) == 12  # the 4 x 3 interior nodes of the 6 x 5 grid
    for group in x_junctions:
        straights = [
            ln for ln in group if abs(math.remainder(ln.heading[-1] - ln.heading[0], 2 * math.pi)) < 0.05
        ]
        assert len(straights) == 4
        for a in straights:
            for b in straights:
                if a.id != b.id:
                    parallel = abs(math.cos(a.heading[0] - b.heading[0])) > 0.99
                    assert (b.id in a.conflicts) == (not parallel)


def test_nearest_lane_respects_heading():
    town = get_town("town01")
    net = town.network
    fwd = town.lane_between("n00", "n10")
    p = net.lanes[fwd].position(20.0)
    assert net.nearest_lane(p, yaw_rad=0.0).lane == fwd
    back = net.nearest_lane(p, yaw_rad=math.pi)
    assert back.lane == town.lane_between("n10", "n00")
    assert back.distance_m == pytest.approx(3.5, abs=1e-6)
    lanes, _, d, _ = net.lanes_near(p, 2.0)
    assert fwd in lanes.tolist() and abs(d[lanes.tolist().index(fwd)]) < 1e-6
    assert net.lane_at(p, yaw_rad=0.0) == fwd
    assert net.lane_at(p + np.array([0.0, -30.0])) == -1


@pytest.mark.parametrize("suite", UNSEEN_SUITES)
def test_every_suite_route_reaches_its_destination(suite):
    assert num_routes(suite) == {"abnormal_turns": 7, "busy_town": 11, "hills": 4, "roundabouts": 5}[suite]
    net = get_town(SUITES[suite].town).network
    planner = RoutePlanner(net)
    for r in range(num_routes(suite)):
        ends = resolve_route(suite, r)
        route = planner.plan_lanes(ends.origin_lane, ends.origin_s_m, ends.dest_lane, ends.dest_s_m)
        assert route.lanes[0] == ends.origin_lane and route.lanes[route.n_route_lanes - 1] == ends.dest_lane
        for a, b in zip(route.lanes[:-1], route.lanes[1:], strict=True):
            assert b in net.lanes[a].successors
        assert np.linalg.norm(route.point_at(route.length_m) - route.destination) < 1e-6
        assert np.all(np.diff(route.s) > 0) and np.max(np.diff(route.s)) < 1.2
        assert 100.0 < route.length_m < 360.0, (suite, r, route.length_m)
        wps = route.waypoints_ahead(route.points[0], n=20, spacing_m=2.0, hint_s=0.0)
        assert wps.shape == (20, 2)
        assert np.allclose(np.linalg.norm(np.diff(wps, axis=0), axis=1), 2.0, atol=0.05)


def test_sampled_town01_routes_are_deterministic_and_in_range():
    a, b = sample_route(3), sample_route(3)
    assert a == b
    assert sample_route(4) != a
    net = get_town("town01").network
    route = RoutePlanner(net).plan_lanes(a.origin_lane, a.origin_s_m, a.dest_lane, a.dest_s_m)
    assert 120.0 <= route.length_m <= 260.0


def test_route_projection_tracks_hint_on_hairpin():
    suite_route = resolve_route("abnormal_turns", 2)  # starts on the hairpin road
    net = get_town("abnormal_turns").network
    route = RoutePlanner(net).plan_lanes(
        suite_route.origin_lane, suite_route.origin_s_m, suite_route.dest_lane, suite_route.dest_s_m
    )
    for s in np.linspace(0.0, route.length_m, 40):
        p = route.point_at(s)
        s2, d2, _ = route.project(p, hint_s=s - 1.0)
        assert s2 == pytest.approx(s, abs=0.05) and abs(d2) < 0.05
