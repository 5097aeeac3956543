"""Codec of the occupancy grid: round trips through bytes (alone, in a SceneEmbedding, in a
GoalSet) and every bound rejected with the field's name, before any array is built."""

from __future__ import annotations

import time
import tracemalloc

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from protos.dgp.v1 import error_pb2, occupancy_pb2
from services.core.occupancy import OccupancyGrid, OccupancySpec
from services.core.types import EgoState, GoalSet, Route
from services.runtime import codec
from services.runtime.codec import DecodeError

SPEC = OccupancySpec(
    x_min_m=-4.0, x_max_m=12.0, y_min_m=-6.0, y_max_m=6.0, resolution_m=0.5, times_s=(0.0, 0.5, 1.25)
)
POSE = (152.5, -33.25, 2.7)
ROUTE = Route(np.c_[np.arange(0.0, 40.0, 2.0), np.zeros(20)])
EGO = EgoState(152.5, -33.25, 4.0, 2.7)


def _grid(seed: int = 0, spec: OccupancySpec = SPEC, pose=POSE) -> OccupancyGrid:
    probs = np.random.default_rng(seed).random(spec.shape)
    probs.flat[:3] = [0.0, 1.0, 0.5]
    return OccupancyGrid(spec=spec, probs=probs, pose=pose)


def _assert_same_grid(back: OccupancyGrid, grid: OccupancyGrid) -> None:
    assert back.spec == grid.spec and back.pose == grid.pose
    assert back.probs.shape == grid.probs.shape and back.probs.dtype == np.float32
    assert np.abs(back.probs - grid.probs).max() <= 0.5 / 255 + 1e-6
    np.testing.assert_array_equal(back.probs, np.rint(grid.probs * 255) / np.float32(255))


def test_occupancy_round_trip_through_bytes() -> None:
    grid = _grid()
    msg = codec.encode_occupancy(grid, model_version="occupancy-abc")
    assert len(msg.probs_u8) == int(np.prod(SPEC.shape)) and msg.model_version == "occupancy-abc"
    back = codec.decode_occupancy(msg.SerializeToString())
    _assert_same_grid(back, grid)
    assert back.probs.flat[0] == 0.0 and back.probs.flat[1] == 1.0  # the ends are exact
    # channel-major, then x, then y: the byte of (c, i, j) is at (c * nx + i) * ny + j
    c, i, j = 2, 5, 7
    raw = np.frombuffer(msg.probs_u8, np.uint8)
    assert raw[(c * SPEC.nx + i) * SPEC.ny + j] == round(float(grid.probs[c, i, j]) * 255)
    # decoding the message object (not bytes) gives the same
    _assert_same_grid(codec.decode_occupancy(msg), grid)


@settings(max_examples=40, deadline=None)
@given(
    nx=st.integers(1, 12),
    ny=st.integers(1, 12),
    res=st.sampled_from([0.25, 0.5, 1.0, 2.0]),
    x_min=st.integers(-20, 20),
    y_min=st.integers(-20, 20),
    times=st.lists(st.floats(0.0, 5.0), min_size=1, max_size=codec.MAX_OCCUPANCY_CHANNELS, unique=True),
    pose=st.tuples(st.floats(-1e4, 1e4), st.floats(-1e4, 1e4), st.floats(-4.0, 4.0)),
    seed=st.integers(0, 1000),
)
def test_any_valid_grid_round_trips(nx, ny, res, x_min, y_min, times, pose, seed) -> None:
    spec = OccupancySpec(
        float(x_min), x_min + nx * res, float(y_min), y_min + ny * res, res, tuple(sorted(times))
    )
    grid = _grid(seed, spec, pose)
    _assert_same_grid(codec.decode_occupancy(codec.encode_occupancy(grid).SerializeToString()), grid)


def test_scene_embedding_carries_the_occupancy_and_target_speed() -> None:
    header = codec.make_header("v1", episode_id="e", sequence=9)
    grid = _grid(1)
    msg = codec.encode_embedding(
        header,
        np.ones(8),
        ROUTE,
        EGO,
        model_version="p-1",
        occupancy=grid,
        occupancy_version="occ-7",
        target_speed_mps=7.5,
    )
    back = codec.decode_embedding(msg.SerializeToString())
    _assert_same_grid(back.occupancy, grid)
    assert back.occupancy_msg is not None and back.occupancy_msg.model_version == "occ-7"
    assert back.target_speed_mps == 7.5 and back.model_version == "p-1"
    plain = codec.decode_embedding(codec.encode_embedding(header, np.ones(8), ROUTE, EGO).SerializeToString())
    assert plain.occupancy is None and plain.occupancy_msg is None and plain.target_speed_mps == 0.0
    bad = codec.encode_embedding(header, np.ones(8), ROUTE, EGO, target_speed_mps=-1.0)
    with pytest.raises(DecodeError, match=r"SceneEmbedding\.target_speed_mps"):
        codec.decode_embedding(bad.SerializeToString())


def _goals() -> GoalSet:
    return GoalSet(frenet=np.ones((2, 4)), cartesian=np.ones((2, 4)), log_prob=np.zeros(2))


def test_goal_set_carries_the_occupancy_as_a_grid_or_forwarded_unchanged() -> None:
    header = codec.make_header("v1", sequence=3)
    grid = _grid(2)
    back = codec.decode_goal_set(
        codec.encode_goal_set(header, _goals(), ROUTE, EGO, occupancy=grid).SerializeToString()
    )
    _assert_same_grid(back.occupancy, grid)
    # goal-flow forwards the embedding's message as received: bytes and version unchanged
    emb = codec.decode_embedding(
        codec.encode_embedding(
            header, np.ones(4), ROUTE, EGO, occupancy=grid, occupancy_version="occ-7"
        ).SerializeToString()
    )
    forwarded = codec.encode_goal_set(header, _goals(), ROUTE, EGO, occupancy=emb.occupancy_msg)
    assert forwarded.occupancy.SerializeToString() == emb.occupancy_msg.SerializeToString()
    assert forwarded.occupancy.model_version == "occ-7"
    _assert_same_grid(codec.decode_goal_set(forwarded.SerializeToString()).occupancy, grid)
    assert (
        codec.decode_goal_set(
            codec.encode_goal_set(header, _goals(), ROUTE, EGO).SerializeToString()
        ).occupancy
        is None
    )


# ---------------------------------------------------------------------------- rejections


def _msg() -> occupancy_pb2.OccupancyGrid:
    return codec.encode_occupancy(_grid())


def _set_times(m, values) -> None:
    m.times_s[:] = values


@pytest.mark.parametrize(
    ("edit", "match"),
    [
        (lambda m: setattr(m, "probs_u8", m.probs_u8[:-1]), r"\.probs_u8: 2303 bytes, expected 2304"),
        (lambda m: setattr(m, "probs_u8", m.probs_u8 + b"\x00"), r"\.probs_u8: 2305 bytes"),
        (lambda m: setattr(m, "probs_u8", b""), r"\.probs_u8: 0 bytes"),
        (lambda m: setattr(m, "x_max_m", -4.0 + 513 * 0.5), r": x extent .* must be 1\.\.512 whole cells"),
        (lambda m: setattr(m, "y_max_m", -6.0 + 600 * 0.5), r": y extent"),
        (lambda m: setattr(m, "x_max_m", -4.0), r": x extent"),  # no cell
        (lambda m: setattr(m, "x_max_m", 12.2), r": x extent"),  # not whole cells
        (lambda m: _set_times(m, [0.1 * k for k in range(17)]), r"\.times_s: 17 entries, expected 1\.\.16"),
        (lambda m: _set_times(m, []), r"\.times_s: 0 entries"),
        (lambda m: _set_times(m, [0.0, 0.5, 0.5]), r": times_s must be non-negative and increasing"),
        (lambda m: _set_times(m, [0.0, 1.0, 0.5]), r": times_s must be non-negative and increasing"),
        (lambda m: _set_times(m, [-0.5, 0.0, 0.5]), r": times_s must be non-negative"),
        (lambda m: _set_times(m, [0.0, 0.5, float("nan")]), r"\.times_s\[2\]: not finite"),
        (lambda m: setattr(m, "x_min_m", float("nan")), r"\.x_min_m: not finite"),
        (lambda m: setattr(m, "y_max_m", float("inf")), r"\.y_max_m: not finite"),
        (lambda m: setattr(m, "x_max_m", 1e6), r"\.x_max_m: 1000000\.0 outside \[-500\.0, 500\.0\]"),
        (lambda m: setattr(m, "y_min_m", -501.0), r"\.y_min_m: -501\.0 outside"),
        (lambda m: setattr(m, "resolution_m", 0.0), r"\.resolution_m: 0\.0 must be > 0"),
        (lambda m: setattr(m, "resolution_m", -0.5), r"\.resolution_m: -0\.5 must be > 0"),
        (lambda m: setattr(m, "resolution_m", float("nan")), r"\.resolution_m: not finite"),
        # a denormal resolution makes the cell count infinite (found by `dgp drill fuzz`)
        (lambda m: setattr(m, "resolution_m", 5e-324), r": x extent .* must be 1\.\.512 whole cells"),
        (lambda m: setattr(m, "origin_x_m", float("nan")), r"\.origin_x_m: not finite"),
        (lambda m: setattr(m, "origin_y_m", float("-inf")), r"\.origin_y_m: not finite"),
        (lambda m: setattr(m, "origin_yaw_rad", float("inf")), r"\.origin_yaw_rad: not finite"),
    ],
)
def test_out_of_contract_occupancy_is_rejected_with_the_field_name(edit, match) -> None:
    header = codec.make_header("v1")
    emb = codec.encode_embedding(header, np.ones(4), ROUTE, EGO)
    emb.occupancy.CopyFrom(_msg())
    edit(emb.occupancy)
    with pytest.raises(DecodeError, match=r"^SceneEmbedding\.occupancy" + match) as info:
        codec.decode_embedding(emb.SerializeToString())
    assert info.value.code == error_pb2.Error.CODE_INVALID_ARGUMENT
    goals = codec.encode_goal_set(header, _goals(), ROUTE, EGO, occupancy=emb.occupancy)
    with pytest.raises(DecodeError, match=r"^GoalSet\.occupancy" + match):
        codec.decode_goal_set(goals.SerializeToString())


def test_the_largest_grid_is_accepted_and_one_more_is_not() -> None:
    side = codec.MAX_OCCUPANCY_SIDE
    spec = OccupancySpec(0.0, side * 0.5, -side * 0.25, side * 0.25, 0.5, tuple(0.1 * k for k in range(16)))
    assert spec.shape == (codec.MAX_OCCUPANCY_CHANNELS, side, side)
    grid = OccupancyGrid(spec=spec, probs=np.zeros(spec.shape, np.float32), pose=(0.0, 0.0, 0.0))
    assert codec.decode_occupancy(codec.encode_occupancy(grid).SerializeToString()).spec == spec
    msg = codec.encode_occupancy(grid)
    msg.x_max_m += 0.5
    with pytest.raises(DecodeError, match="x extent"):
        codec.decode_occupancy(msg)
    # a large extent within +-500 m needs a coarse resolution to stay under the cell limit
    msg = codec.encode_occupancy(grid)
    msg.x_min_m, msg.x_max_m = -500.0, 500.0
    with pytest.raises(DecodeError, match="x extent"):
        codec.decode_occupancy(msg)


@pytest.mark.parametrize(
    "edit",
    [
        # a 10^6 m x 10^6 m extent at millimetres: 10^18 cells per channel
        lambda m: (
            setattr(m, "x_min_m", -5e5),
            setattr(m, "x_max_m", 5e5),
            setattr(m, "y_min_m", -5e5),
            setattr(m, "y_max_m", 5e5),
            setattr(m, "resolution_m", 1e-3),
        ),
        # within +-500 m but at micrometre cells: 10^9 cells a side
        lambda m: (
            setattr(m, "x_min_m", -500.0),
            setattr(m, "x_max_m", 500.0),
            setattr(m, "resolution_m", 1e-6),
        ),
        # 10^5 channels
        lambda m: _set_times(m, [float(k) for k in range(100_000)]),
        # 20 MB of probability bytes for a grid of 2304 cells
        lambda m: setattr(m, "probs_u8", bytes(20_000_000)),
    ],
)
def test_huge_claims_are_refused_quickly_without_building_arrays(edit) -> None:
    msg = _msg()
    edit(msg)
    payload = msg.SerializeToString()
    tracemalloc.start()
    t0 = time.perf_counter()
    try:
        with pytest.raises(DecodeError):
            codec.decode_occupancy(payload)
        elapsed = time.perf_counter() - t0
        _, peak = tracemalloc.get_traced_memory()
    finally:
        tracemalloc.stop()
    assert elapsed < 1.0
    # the payload itself is parsed (and may be big); beyond it nothing grid-sized is allocated
    assert peak < len(payload) + 8_000_000, peak
