"""Codec: every message round-trips through bytes, and decoding rejects out-of-contract input."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from hypothesis.extra import numpy as hnp

from protos.dgp.v1 import control_pb2, error_pb2, goals_pb2, observation_pb2, plan_pb2
from services.core.camera import CameraModel, camera_problem
from services.core.types import EgoState, GoalSet, NormalisedControl, Plan, Route
from services.runtime import codec, errors
from services.runtime.codec import DecodeError

finite = st.floats(-1e4, 1e4, allow_nan=False, allow_infinity=False)
speeds = st.floats(-codec.SPEED_LIMIT_MPS, codec.SPEED_LIMIT_MPS, allow_nan=False)
ids = st.from_regex(r"[A-Za-z0-9][A-Za-z0-9_.\-]{0,12}", fullmatch=True)


@st.composite
def headers(draw):
    h = codec.make_header(
        draw(ids),
        episode_id=draw(st.text(max_size=8)),
        sequence=draw(st.integers(0, 2**63)),
        sim_time_s=draw(finite),
    )
    for i in range(draw(st.integers(0, 3))):
        codec.add_timing(h, f"stage/{i}", draw(finite), draw(st.floats(0, 1e3)))
    return h


@st.composite
def egos(draw):
    return EgoState(draw(finite), draw(finite), draw(speeds), draw(finite), time_s=draw(finite))


@st.composite
def routes(draw):
    n = draw(st.integers(2, 30))
    steps = draw(hnp.arrays(float, (n - 1, 2), elements=st.floats(0.1, 10.0)))
    start = np.array([draw(finite), draw(finite)])
    pts = np.vstack([start, start + np.cumsum(steps, axis=0)])
    return Route(pts, road_half_width_m=draw(st.floats(0.5, 10.0)))


@st.composite
def goal_sets(draw):
    k = draw(st.integers(1, 16))
    f = draw(hnp.arrays(float, (k, 4), elements=finite))
    f[:, 2] = draw(hnp.arrays(float, k, elements=speeds))
    c = draw(hnp.arrays(float, (k, 4), elements=finite))
    c[:, 2] = f[:, 2]
    return GoalSet(frenet=f, cartesian=c, log_prob=draw(hnp.arrays(float, k, elements=finite)))


@st.composite
def plans(draw):
    k, n = draw(st.integers(1, 6)), draw(st.integers(1, 12))
    f32 = st.floats(-1e3, 1e3, allow_nan=False, width=32)
    return Plan(
        states=draw(hnp.arrays(np.float32, (k, n + 1, 4), elements=f32)).astype(float),
        controls=draw(hnp.arrays(np.float32, (k, n, 2), elements=f32)).astype(float),
        costs=draw(hnp.arrays(float, k, elements=finite)),
        goal_log_prob=draw(hnp.arrays(float, k, elements=finite)),
        max_route_offset_m=draw(hnp.arrays(float, k, elements=st.floats(0, 100))),
        admissible=draw(hnp.arrays(bool, k)),
        chosen=draw(st.integers(0, k - 1)),
        iterations=draw(st.integers(0, 100)),
        converged=draw(st.booleans()),
        solve_time_ms=draw(st.floats(0, 100)),
        dt_s=draw(st.floats(0.01, 1.0)),
        scores=draw(hnp.arrays(float, k, elements=finite)),
    )


controls = st.builds(
    NormalisedControl, throttle=st.floats(0, 1), brake=st.floats(0, 1), steer=st.floats(-1, 1)
)


def assert_headers_equal(a, b):
    assert a.SerializeToString(deterministic=True) == b.SerializeToString(deterministic=True)


@settings(deadline=None)
@given(ego=egos())
def test_ego_state_round_trip(ego):
    msg = type(codec.encode_ego_state(ego)).FromString(codec.encode_ego_state(ego).SerializeToString())
    assert codec.decode_ego_state(msg) == ego


@settings(deadline=None)
@given(route=routes())
def test_route_round_trip(route):
    back = codec.decode_route(codec.encode_route(route))
    np.testing.assert_array_equal(back.waypoints_xy_m, route.waypoints_xy_m)
    assert back.road_half_width_m == route.road_half_width_m


@settings(max_examples=50, deadline=None)
@given(header=headers(), goals=goal_sets(), route=routes(), ego=egos(), horizon=st.floats(0, 10))
def test_goal_set_round_trip(header, goals, route, ego, horizon):
    payload = codec.encode_goal_set(
        header, goals, route, ego, model_version="flow-1", horizon_s=horizon
    ).SerializeToString()
    msg = codec.decode_goal_set(payload)
    assert_headers_equal(msg.header, header)
    np.testing.assert_array_equal(msg.goals.frenet, goals.frenet)
    np.testing.assert_array_equal(msg.goals.cartesian, goals.cartesian)
    np.testing.assert_array_equal(msg.goals.log_prob, goals.log_prob)
    np.testing.assert_array_equal(msg.route.waypoints_xy_m, route.waypoints_xy_m)
    assert msg.ego == ego and msg.model_version == "flow-1" and msg.horizon_s == horizon


@settings(max_examples=50, deadline=None)
@given(header=headers(), plan=plans())
def test_plan_round_trip(header, plan):
    msg = codec.decode_plan(codec.encode_plan(header, plan).SerializeToString())
    assert_headers_equal(msg.header, header)
    back = msg.plan
    np.testing.assert_array_equal(back.states, plan.states)  # float32-representable inputs: exact
    np.testing.assert_array_equal(back.controls, plan.controls)
    for name in ("costs", "goal_log_prob", "max_route_offset_m", "admissible", "scores"):
        np.testing.assert_array_equal(getattr(back, name), getattr(plan, name))
    assert (back.chosen, back.iterations, back.converged) == (plan.chosen, plan.iterations, plan.converged)
    assert back.solve_time_ms == plan.solve_time_ms and back.dt_s == plan.dt_s


def test_plan_without_scores_decodes_zero_scores():
    plan = Plan(
        states=np.zeros((2, 3, 4)),
        controls=np.zeros((2, 2, 2)),
        costs=np.ones(2),
        goal_log_prob=np.zeros(2),
        max_route_offset_m=np.zeros(2),
        admissible=np.ones(2, bool),
        chosen=1,
        iterations=1,
        converged=True,
        solve_time_ms=1.0,
        dt_s=0.05,
    )
    back = codec.decode_plan(codec.encode_plan(codec.make_header("v"), plan)).plan
    np.testing.assert_array_equal(back.scores, np.zeros(2))


@settings(deadline=None)
@given(header=headers(), control=controls, accel=finite, steer=finite, fail_safe=st.booleans())
def test_control_round_trip(header, control, accel, steer, fail_safe):
    msg = codec.encode_control(header, control, accel_mps2=accel, steer_rad=steer, fail_safe=fail_safe)
    back = codec.decode_control(msg.SerializeToString())
    assert_headers_equal(back.header, header)
    assert back.control == control
    assert (back.accel_mps2, back.steer_rad, back.fail_safe) == (accel, steer, fail_safe)


@settings(max_examples=25, deadline=None)
@given(header=headers(), plan=plans(), control=controls)
def test_planner_output_round_trip(header, plan, control):
    out = codec.encode_planner_output(codec.encode_control(header, control), codec.encode_plan(header, plan))
    ctrl, pl = codec.decode_planner_output(out.SerializeToString())
    assert ctrl.control == control and pl.plan.chosen == plan.chosen


CAMERA = CameraModel(
    width_px=8,
    height_px=6,
    fx_px=4.0,
    fy_px=4.0,
    cx_px=3.5,
    cy_px=2.5,
    mount_x_m=1.5,
    mount_y_m=0.0,
    mount_z_m=1.4,
    mount_yaw_rad=0.0,
    mount_pitch_rad=0.1,
    mount_roll_rad=0.0,
)


@settings(max_examples=25, deadline=None)
@given(
    header=headers(),
    image=hnp.arrays(np.uint8, (6, 8, 3)),
    route=routes(),
    ego=egos(),
    history=st.lists(egos(), max_size=4),
    target=st.floats(0, 30),
    encoding=st.sampled_from(["rgb8", "png"]),
)
def test_observation_round_trip(header, image, route, ego, history, target, encoding):
    msg = codec.encode_observation(
        header, image, CAMERA, route, ego, history, target_speed_mps=target, image_encoding=encoding
    )
    back = codec.decode_observation(msg.SerializeToString())
    assert_headers_equal(back.header, header)
    np.testing.assert_array_equal(back.image_rgb, image)  # rgb8 and png are lossless
    assert back.camera == CAMERA and back.ego == ego and back.history == tuple(history)
    assert back.target_speed_mps == target


def test_observation_last_control_round_trip_and_validation():
    args = (
        codec.make_header("v"),
        np.zeros((6, 8, 3), np.uint8),
        CAMERA,
        Route(np.eye(2)),
        EgoState(0, 0, 0, 0),
    )
    assert codec.decode_observation(codec.encode_observation(*args)).last_control is None  # unset
    last = NormalisedControl(throttle=0.25, brake=0.0, steer=-0.5)
    msg = codec.encode_observation(*args, last_control=last)
    assert codec.decode_observation(msg.SerializeToString()).last_control == last
    msg.last_control.steer = 1.5
    with pytest.raises(DecodeError, match=r"last_control\.steer"):
        codec.decode_observation(msg)
    msg.last_control.steer = float("nan")
    with pytest.raises(DecodeError, match=r"last_control\.steer"):
        codec.decode_observation(msg)


def test_jpeg_observation_keeps_the_size():
    image = np.full((6, 8, 3), 120, np.uint8)
    msg = codec.encode_observation(
        codec.make_header("v"), image, CAMERA, Route(np.eye(2)), EgoState(0, 0, 0, 0), image_encoding="jpeg"
    )
    back = codec.decode_observation(msg)
    assert back.image_rgb.shape == (6, 8, 3) and np.abs(back.image_rgb.astype(int) - 120).max() <= 3


def test_camera_info_matches_the_simulator_camera_fields():
    from clients.sim.scene import CameraInfo

    cam = CameraInfo.from_fov(256, 144, 90.0, mount_pitch_rad=0.05)
    back = codec.decode_camera_info(codec.encode_camera_info(cam))
    assert CameraInfo(**dataclasses.asdict(back)) == cam


@settings(max_examples=25, deadline=None)
@given(
    header=headers(),
    values=hnp.arrays(np.float32, st.integers(1, 300), elements=st.floats(-10, 10, width=32)),
    route=routes(),
    ego=egos(),
    history=st.lists(egos(), max_size=3),
)
def test_embedding_round_trip(header, values, route, ego, history):
    msg = codec.encode_embedding(header, values, route, ego, history, model_version="oa-1")
    back = codec.decode_embedding(msg.SerializeToString())
    np.testing.assert_array_equal(back.values, values)
    assert back.values.dtype == np.float32 and back.model_version == "oa-1"
    assert back.ego == ego and back.history == tuple(history)


def test_error_round_trip():
    header = codec.make_header("v", sequence=3)
    err = errors.make_error("mpc", error_pb2.Error.CODE_INTERNAL, "x" * 5000, key_expr="k", header=header)
    back = codec.decode_error(err.SerializeToString())
    assert back.service == "mpc" and back.header.sequence == 3 and back.key_expr == "k"
    assert len(back.message) == errors.MAX_ERROR_MESSAGE_CHARS
    assert errors.code_name(back.code) == "internal"


def test_answer_header_keeps_identity_and_timings():
    h = codec.make_header("v", episode_id="e", sequence=5, sim_time_s=1.25)
    codec.add_timing(h, "perception/compute", 10.0, 3.0)
    out = codec.answer_header(h)
    assert (out.vehicle_id, out.episode_id, out.sequence, out.sim_time_s) == ("v", "e", 5, 1.25)
    assert [t.stage for t in out.timings] == ["perception/compute"]


# ---------------------------------------------------------------------------- rejections


def goal_msg() -> goals_pb2.GoalSet:
    goals = GoalSet(frenet=np.ones((2, 4)), cartesian=np.ones((2, 4)), log_prob=np.zeros(2))
    route = Route(np.c_[np.arange(5.0), np.zeros(5)])
    return codec.encode_goal_set(codec.make_header("v"), goals, route, EgoState(0, 0, 1, 0))


@pytest.mark.parametrize(
    ("edit", "match"),
    [
        (lambda m: setattr(m.goals[1], "s_m", float("nan")), r"goals\[1\]\.s_m: not finite"),
        (lambda m: setattr(m.goals[0], "log_prob", float("-inf")), r"goals\[0\]\.log_prob"),
        (lambda m: setattr(m.goals[0], "speed_mps", 500.0), r"goals\[0\]\.speed_mps"),
        (lambda m: m.ClearField("goals"), r"GoalSet\.goals: 0 entries"),
        (lambda m: setattr(m.header, "schema_version", 2), r"schema_version: 2 is not supported"),
        (lambda m: setattr(m.header, "vehicle_id", "a/b"), r"vehicle_id"),
        (lambda m: setattr(m.header, "sim_time_s", float("inf")), r"sim_time_s"),
        (lambda m: setattr(m, "horizon_s", -1.0), r"horizon_s"),
        (lambda m: m.route.y_m.append(1.0), r"x_m has 5 values but y_m has 6"),
        (lambda m: m.route.ClearField("x_m"), r"GoalSet\.route\.x_m: 0 entries"),
        (lambda m: setattr(m.route, "road_half_width_m", 0.0), r"road_half_width_m"),
        (lambda m: m.route.x_m.__setitem__(1, 0.0), r"waypoints 0 and 1 coincide"),
        (lambda m: setattr(m.ego, "yaw_rad", float("nan")), r"GoalSet\.ego\.yaw_rad"),
        (lambda m: setattr(m.ego, "speed_mps", 101.0), r"GoalSet\.ego\.speed_mps"),
    ],
)
def test_goal_set_out_of_contract_is_rejected_with_the_field_name(edit, match):
    msg = goal_msg()
    edit(msg)
    with pytest.raises(DecodeError, match=match) as info:
        codec.decode_goal_set(msg.SerializeToString())
    assert info.value.code == error_pb2.Error.CODE_INVALID_ARGUMENT


@pytest.mark.parametrize("payload", [b"\xff\xff\xff", b"\x0a\x05ab", b"\x12"])
def test_garbage_is_malformed(payload):
    with pytest.raises(DecodeError) as info:
        codec.decode_goal_set(payload)
    assert info.value.code == error_pb2.Error.CODE_MALFORMED


def test_empty_payload_is_a_missing_header():
    with pytest.raises(DecodeError, match="0 means the header is missing"):
        codec.decode_control(b"")


def test_wrong_message_instance_is_malformed():
    with pytest.raises(DecodeError, match="expected a Plan"):
        codec.decode_plan(control_pb2.Control())


def plan_msg() -> plan_pb2.Plan:
    plan = Plan(
        states=np.zeros((2, 4, 4)),
        controls=np.zeros((2, 3, 2)),
        costs=np.ones(2),
        goal_log_prob=np.zeros(2),
        max_route_offset_m=np.zeros(2),
        admissible=np.ones(2, bool),
        chosen=0,
        iterations=1,
        converged=True,
        solve_time_ms=1.0,
        dt_s=0.05,
    )
    return codec.encode_plan(codec.make_header("v"), plan)


@pytest.mark.parametrize(
    ("edit", "match"),
    [
        (lambda m: m.candidates[1].x_m.append(0.0), r"candidates\[1\]\.x_m: 5 values, expected N \+ 1 = 4"),
        (lambda m: m.candidates[1].steer_rad.pop(), r"candidates\[1\]\.steer_rad: 2 values, expected N = 3"),
        (lambda m: m.candidates[0].yaw_rad.__setitem__(2, float("nan")), r"candidates\[0\]\.yaw_rad\[2\]"),
        (lambda m: setattr(m.candidates[1], "cost", float("inf")), r"candidates\[1\]\.cost"),
        (lambda m: setattr(m, "chosen_index", 2), r"chosen_index: 2 but only 2"),
        (lambda m: setattr(m, "dt_s", 0.0), r"dt_s"),
        (lambda m: m.ClearField("candidates"), r"candidates: 0 entries"),
    ],
)
def test_plan_out_of_contract_is_rejected(edit, match):
    msg = plan_msg()
    edit(msg)
    with pytest.raises(DecodeError, match=match):
        codec.decode_plan(msg.SerializeToString())


@pytest.mark.parametrize(
    ("field", "value"), [("throttle", 1.5), ("brake", -0.1), ("steer", -1.01), ("accel_mps2", float("nan"))]
)
def test_control_out_of_range_is_rejected(field, value):
    msg = codec.encode_control(codec.make_header("v"), NormalisedControl(0.5, 0.0, 0.0))
    setattr(msg, field, value)
    with pytest.raises(DecodeError, match=f"Control.{field}"):
        codec.decode_control(msg)


def obs_msg() -> observation_pb2.Observation:
    return codec.encode_observation(
        codec.make_header("v"), np.zeros((6, 8, 3), np.uint8), CAMERA, Route(np.eye(2)), EgoState(0, 0, 0, 0)
    )


@pytest.mark.parametrize(
    ("edit", "match"),
    [
        (lambda m: setattr(m.camera.image, "data", b"\x00" * 10), r"image\.data: 10 bytes, expected"),
        (lambda m: setattr(m.camera.image, "step_bytes", 3), r"step_bytes: 3 < 3 \* width_px"),
        (lambda m: setattr(m.camera.image, "width_px", 0), r"width_px: 0 outside"),
        (lambda m: setattr(m.camera.image, "encoding", 0), r"encoding: unsupported"),
        (lambda m: setattr(m.camera.info, "fx_px", 0.0), r"fx_px: 0.0 must be in \(0, "),
        (lambda m: setattr(m.camera.info, "width_px", 9), r"image is 8x6 but camera info says 9x6"),
        (lambda m: setattr(m, "target_speed_mps", -1.0), r"target_speed_mps"),
        (lambda m: setattr(m.history.add(), "x_m", float("nan")), r"history\[0\]\.x_m"),
    ],
)
def test_observation_out_of_contract_is_rejected(edit, match):
    msg = obs_msg()
    edit(msg)
    with pytest.raises(DecodeError, match=match):
        codec.decode_observation(msg.SerializeToString())


def test_corrupt_png_is_malformed():
    msg = obs_msg()
    msg.camera.image.encoding = msg.camera.image.ENCODING_PNG
    msg.camera.image.data = codec.PNG_MAGIC + b" not really"
    with pytest.raises(DecodeError, match="cannot decode compressed image") as info:
        codec.decode_observation(msg)
    assert info.value.code == error_pb2.Error.CODE_MALFORMED


def _png_bytes(width_px: int, height_px: int, mode: str = "1", fmt: str = "PNG") -> bytes:
    import io

    from PIL import Image as PILImage

    buf = io.BytesIO()
    PILImage.new(mode, (width_px, height_px)).save(buf, format=fmt)
    return buf.getvalue()


@pytest.mark.filterwarnings("ignore::PIL.Image.DecompressionBombWarning")
def test_a_png_bomb_is_refused_from_its_header_before_decoding(monkeypatch):
    """A ~20 KB PNG of 13000 x 13000 px (it would decode to ~500 MB of RGB): declared at its
    size it is over the limits; declared as the camera's 8 x 6 the header's size disagrees. In
    neither case does PIL decode a pixel (``convert`` is never called)."""
    from PIL import Image as PILImage

    bomb = _png_bytes(13_000, 13_000)
    assert len(bomb) < 100_000
    calls = []
    monkeypatch.setattr(PILImage.Image, "convert", lambda self, *a, **k: calls.append(a))
    msg = obs_msg()
    msg.camera.image.encoding = msg.camera.image.ENCODING_PNG
    msg.camera.image.data = bomb
    with pytest.raises(DecodeError, match=r"png file is 13000x13000 px, declared 8x6"):
        codec.decode_observation(msg)
    big = obs_msg()
    big.camera.image.encoding = big.camera.image.ENCODING_PNG
    big.camera.image.data = bomb
    big.camera.image.width_px = big.camera.info.width_px = 4096
    big.camera.image.height_px = big.camera.info.height_px = 4096
    with pytest.raises(DecodeError, match="exceeds the limit of 4194304 pixels"):
        codec.decode_observation(big)
    assert calls == []


@pytest.mark.parametrize(("fmt", "declared"), [("BMP", "ENCODING_PNG"), ("TIFF", "ENCODING_JPEG")])
def test_other_formats_do_not_pass_as_png_or_jpeg(fmt, declared):
    msg = obs_msg()
    msg.camera.image.encoding = getattr(msg.camera.image, declared)
    msg.camera.image.data = _png_bytes(8, 6, "RGB", fmt)
    with pytest.raises(DecodeError, match="neither PNG nor JPEG") as info:
        codec.decode_observation(msg)
    assert info.value.code == error_pb2.Error.CODE_MALFORMED


def test_a_route_bomb_is_refused():
    """Two waypoints 10^8 m apart: the services would densify it into ~10^9 points."""
    msg = codec.encode_route(Route(np.array([[0.0, 0.0], [1e8, 0.0]])))
    with pytest.raises(DecodeError, match=r"Route: the route is 1e\+08 m long; at most 2000 m"):
        codec.decode_route(msg)
    ok = codec.encode_route(Route(np.array([[0.0, 0.0], [codec.MAX_ROUTE_LENGTH_M, 0.0]])))
    assert codec.decode_route(ok).waypoints_xy_m.shape == (2, 2)


def test_embedding_dim_must_match():
    msg = codec.encode_embedding(codec.make_header("v"), np.ones(4), Route(np.eye(2)), EgoState(0, 0, 0, 0))
    msg.dim = 5
    with pytest.raises(DecodeError, match="dim: 5 but 4 values"):
        codec.decode_embedding(msg)
    msg.dim = 4
    msg.values[2] = float("nan")
    with pytest.raises(DecodeError, match=r"values\[2\]"):
        codec.decode_embedding(msg)


@pytest.mark.parametrize(
    ("field", "value", "match"),
    [
        ("cx_px", 1e300, r"cx_px: 1e\+300 must be within the image"),
        ("cy_px", -1.0, r"cy_px: -1.0 must be within the image"),
        ("fx_px", 1e9, r"fx_px: 1000000000.0 must be in \(0, 100000\]"),
        ("mount_z_m", -0.5, r"mount_z_m: -0.5 must be > 0"),
        ("mount_x_m", 50.0, r"mount_x_m: 50.0 must be within"),
        ("mount_pitch_rad", 7.0, r"mount_pitch_rad: 7.0 must be within \[-pi, pi\]"),
    ],
)
def test_camera_parameters_out_of_bounds_are_rejected(field, value, match):
    msg = obs_msg()
    setattr(msg.camera.info, field, value)
    with pytest.raises(DecodeError, match=r"Observation\.camera\.info\." + match):
        codec.decode_observation(msg.SerializeToString())


def test_the_simulators_camera_is_within_bounds():
    import dataclasses as dc

    from clients.sim.scene import CameraInfo

    assert camera_problem(dc.asdict(CameraInfo())) is None


@pytest.mark.parametrize(
    ("edit", "match"),
    [
        (lambda h: setattr(h, "episode_id", "e" * 129), r"episode_id: 129 characters; at most 128"),
        (lambda h: setattr(h, "vehicle_id", "v" * 65), r"vehicle_id: 65 characters; at most 64"),
        (lambda h: [h.timings.add(stage="s") for _ in range(65)], r"timings: 65 entries; at most 64"),
        (lambda h: h.timings.add(stage="x" * 65), r"timings\[0\]\.stage: 65 characters"),
    ],
)
def test_header_fields_copied_into_every_answer_are_bounded(edit, match):
    msg = obs_msg()
    edit(msg.header)
    with pytest.raises(DecodeError, match=match):
        codec.decode_observation(msg.SerializeToString())
