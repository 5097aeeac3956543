"""The HTTP gateway as a real uvicorn server (``dgp serve gateway``) over a real zenoh router and
real perception (untrained, eager fp32), goal-flow (untrained, K = 8) and mpc processes.

The gateway runs with an API key, a 400 kB body limit, ``max_num_goals = 32`` and a 1 s mpc
query timeout, so each limit and failure path can be exercised.
"""

from __future__ import annotations

import base64
import dataclasses
import io
import json
import os
import subprocess
import sys
import time
from collections.abc import Iterator
from pathlib import Path

import httpx
import numpy as np
import pytest
from PIL import Image

from services.core.frenet import frenet_to_states
from services.core.spline import CubicSplinePath
from services.runtime import bus
from services.runtime.liveliness import wait_alive
from services.runtime.settings import env_prefix
from services.runtime.topics import RPC
from tests.integration.conftest import (
    READY_TIMEOUT_S,
    client_settings,
    free_port,
    start_process,
    stop_process,
    tail,
)

API_KEY = "it-secret-key"
HEADERS = {"X-API-Key": API_KEY}
SERVICE_K = 8  # goals per goal-flow reply
MAX_NUM_GOALS = 32
MAX_BODY_BYTES = 400_000
WAYPOINTS = [[2.0 * k, 0.0] for k in range(20)]  # straight ahead, vehicle frame

_RNG = np.random.default_rng(7)
FRAME = _RNG.integers(0, 256, (144, 256, 3), dtype=np.uint8)


def png_bytes(image: np.ndarray) -> bytes:
    buf = io.BytesIO()
    Image.fromarray(image).save(buf, format="PNG")
    return buf.getvalue()


PNG = png_bytes(FRAME)


def b64(data: bytes) -> str:
    return base64.b64encode(data).decode("ascii")


def body(**changes: object) -> dict:
    """A valid JSON request (PNG frame, straight route, 5 m/s, 5 goals) with ``changes`` applied."""
    out: dict = {"image": {"data": b64(PNG)}, "waypoints": WAYPOINTS, "speed_mps": 5.0, "num_goals": 5}
    out.update(changes)
    return out


# --------------------------------------------------------------------------- processes


class Services:
    """The service processes of this module; mpc can be stopped and started again."""

    def __init__(self, endpoint: str, workdir: Path) -> None:
        self.endpoint = endpoint
        self.workdir = workdir
        self.procs: dict[str, subprocess.Popen] = {}
        self.logs: dict[str, Path] = {}

    def spawn(self, name: str, env: dict[str, str] | None = None) -> None:
        prefix = env_prefix(name)
        full = {f"{prefix}ZENOH_CONNECT": self.endpoint, f"{prefix}INSTANCE_ID": f"gw-{name}-{os.getpid()}"}
        full.update(env or {})
        self.logs[name] = self.workdir / f"{name}-{len(self.logs)}.log"
        self.procs[name] = start_process(["serve", name], self.logs[name], full)

    def wait_alive(self, *names: str) -> None:
        session = bus.open_session(client_settings(self.endpoint))
        try:
            deadline = time.monotonic() + READY_TIMEOUT_S
            for name in names:
                instance = f"gw-{name}-{os.getpid()}"
                while not wait_alive(session, name, instance, timeout_s=1.0):
                    proc = self.procs[name]
                    if proc.poll() is not None or time.monotonic() > deadline:
                        pytest.fail(f"{name} did not become alive:\n{tail(self.logs[name])}")
        finally:
            session.close()

    def stop(self, name: str) -> int:
        return stop_process(self.procs.pop(name))

    def stop_all(self) -> None:
        for name in list(self.procs):
            self.stop(name)


@pytest.fixture(scope="module")
def services(router_endpoint: str, tmp_path_factory: pytest.TempPathFactory) -> Iterator[Services]:
    from services.goal_flow.model import GoalFlow, GoalFlowConfig

    workdir = tmp_path_factory.mktemp("gateway-services")
    checkpoint = workdir / "goal_flow.safetensors"
    GoalFlow(GoalFlowConfig()).save(checkpoint)
    svc = Services(router_endpoint, workdir)
    svc.spawn(
        "perception",
        {
            "DGP_PERCEPTION_PRECISION": "fp32",
            "DGP_PERCEPTION_COMPILE": "0",
            "DGP_PERCEPTION_CHECKPOINT": "none",
            "DGP_PERCEPTION_OCCUPANCY": "none",
        },
    )
    svc.spawn(
        "goal-flow",
        {
            "DGP_GOAL_FLOW_CHECKPOINT": str(checkpoint),
            "DGP_GOAL_FLOW_NUM_GOALS": str(SERVICE_K),
            "DGP_GOAL_FLOW_SEED": "0",
        },
    )
    svc.spawn("mpc")
    try:
        svc.wait_alive("goal-flow", "mpc", "perception")
        yield svc
    finally:
        svc.stop_all()


@pytest.fixture(scope="module")
def gateway(
    router_endpoint: str, services: Services, tmp_path_factory: pytest.TempPathFactory
) -> Iterator[tuple[str, subprocess.Popen]]:
    port = free_port()
    log_path = tmp_path_factory.mktemp("gateway") / "gateway.log"
    env = {
        "DGP_GATEWAY_ZENOH_CONNECT": router_endpoint,
        "DGP_GATEWAY_PORT": str(port),
        "DGP_GATEWAY_API_KEY": API_KEY,
        "DGP_GATEWAY_MAX_BODY_BYTES": str(MAX_BODY_BYTES),
        "DGP_GATEWAY_MAX_NUM_GOALS": str(MAX_NUM_GOALS),
        "DGP_GATEWAY_MPC_TIMEOUT_S": "1.0",
        "DGP_GATEWAY_INSTANCE_ID": f"it-gw-{os.getpid()}",
    }
    proc = start_process(["serve", "gateway"], log_path, env)
    url = f"http://127.0.0.1:{port}"
    deadline = time.monotonic() + 60.0
    while True:
        try:
            if httpx.get(f"{url}/v2/health/live", timeout=1.0).status_code == 200:
                break
        except httpx.HTTPError:
            pass
        if proc.poll() is not None or time.monotonic() > deadline:
            stop_process(proc)
            pytest.fail(f"gateway did not serve on {url}:\n{tail(log_path)}")
        time.sleep(0.1)
    yield url, proc
    assert proc.poll() is None, f"the gateway died during the tests:\n{tail(log_path)}"
    assert stop_process(proc) == 0, tail(log_path)  # SIGTERM: a clean uvicorn shutdown


@pytest.fixture
def http(gateway: tuple[str, subprocess.Popen]) -> Iterator[httpx.Client]:
    with httpx.Client(base_url=gateway[0], timeout=30.0) as client:
        yield client


def predict(http: httpx.Client, payload: dict, headers: dict[str, str] = HEADERS) -> httpx.Response:
    return http.post("/v1/predict-goals", json=payload, headers=headers)


# --------------------------------------------------------------------------- tests


def test_default_camera_is_the_simulators():
    from clients.sim.scene import CameraInfo
    from services.gateway.schemas import DEFAULT_CAMERA

    assert dataclasses.asdict(DEFAULT_CAMERA) == dataclasses.asdict(CameraInfo())


def check_goals(out: dict, k: int, waypoints: list[list[float]] = WAYPOINTS) -> np.ndarray:
    """K goals with both coordinate forms consistent on the request's route, sorted by log_prob."""
    assert out["num_goals"] == k and len(out["goals"]) == k
    frenet = np.array([[g["s_m"], g["d_m"], g["speed_mps"], g["dyaw_rad"]] for g in out["goals"]])
    cart = np.array([[g["x_m"], g["y_m"], g["speed_mps"], g["yaw_rad"]] for g in out["goals"]])
    log_prob = np.array([g["log_prob"] for g in out["goals"]])
    assert np.isfinite(frenet).all() and np.isfinite(cart).all() and np.isfinite(log_prob).all()
    expected = frenet_to_states(CubicSplinePath(np.asarray(waypoints)), frenet)
    np.testing.assert_allclose(cart, expected, atol=1e-6)
    assert np.all(np.diff(log_prob) <= 0.0)  # most likely first
    assert np.unique(frenet[:, 0]).size == k  # distinct samples, not one goal repeated
    return frenet


def test_json_png_request_returns_k_goals_with_versions_and_timings(http):
    r = predict(http, body(num_goals=5))
    assert r.status_code == 200, r.text
    out = r.json()
    check_goals(out, 5)
    assert out["plan"] is None
    assert out["horizon_s"] == pytest.approx(2.0)
    assert out["model_version"]["goal_flow"].startswith("goal-flow-maf-")
    assert out["model_version"]["perception"]
    assert {"decode", "perception", "goal_flow", "encode", "total"} <= set(out["timings_ms"])
    assert "mpc" not in out["timings_ms"]
    assert out["timings_ms"]["total"] >= out["timings_ms"]["perception"] > 0.0
    assert {"perception/compute", "goal-flow/compute"} <= set(out["service_timings_ms"])


def test_the_last_applied_command_is_accepted(http):
    r = predict(http, body(last_control={"throttle": 0.3, "brake": 0.0, "steer": -0.2}, num_goals=4))
    assert r.status_code == 200, r.text
    check_goals(r.json(), 4)


def test_more_goals_than_one_goal_flow_reply_are_collected_from_several(http):
    r = predict(http, body(num_goals=SERVICE_K + 4))
    assert r.status_code == 200, r.text
    check_goals(r.json(), SERVICE_K + 4)


def test_multipart_upload_and_raw_rgb_are_accepted(http):
    options = {"waypoints": WAYPOINTS, "speed_mps": 3.0, "num_goals": 4}
    r = http.post(
        "/v1/predict-goals",
        files={"image": ("frame.png", PNG, "image/png")},
        data={"request": json.dumps(options)},
        headers=HEADERS,
    )
    assert r.status_code == 200, r.text
    check_goals(r.json(), 4)

    raw = {"data": b64(FRAME.tobytes()), "encoding": "rgb8", "width_px": 256, "height_px": 144}
    r = predict(http, body(image=raw, num_goals=3))
    assert r.status_code == 200, r.text
    check_goals(r.json(), 3)

    raw_options = {**options, "image": {"encoding": "rgb8", "width_px": 256, "height_px": 144}}
    r = http.post(
        "/v1/predict-goals",
        files={"image": ("frame.rgb", FRAME.tobytes(), "application/octet-stream")},
        data={"request": json.dumps(raw_options)},
        headers=HEADERS,
    )
    assert r.status_code == 200, r.text


def test_plan_true_returns_a_plan_from_the_ego_pose(http):
    # The route runs north from (100, 50) and the ego stands on it facing north: world frame.
    waypoints = [[100.0, 50.0 + 2.0 * k] for k in range(20)]
    ego = {"x_m": 100.0, "y_m": 50.0, "yaw_rad": np.pi / 2}
    r = predict(http, body(waypoints=waypoints, ego=ego, plan=True, num_goals=6, target_speed_mps=7.0))
    assert r.status_code == 200, r.text
    out = r.json()
    check_goals(out, 6, waypoints)
    plan = out["plan"]
    assert len(plan["candidates"]) == 6 and 0 <= plan["chosen"] < 6
    states, controls = np.array(plan["states"]), np.array(plan["controls"])
    assert states.shape[1] == 4 and controls.shape == (states.shape[0] - 1, 2)
    np.testing.assert_allclose(states[0], [100.0, 50.0, 5.0, np.pi / 2], atol=1e-4)
    c = plan["control"]
    assert 0.0 <= c["throttle"] <= 1.0 and 0.0 <= c["brake"] <= 1.0 and -1.0 <= c["steer"] <= 1.0
    assert c["accel_mps2"] == pytest.approx(controls[0, 0], abs=1e-5)
    assert plan["dt_s"] > 0 and plan["iterations"] >= 1
    assert "mpc" in out["timings_ms"] and "mpc/compute" in out["service_timings_ms"]


def _nan_waypoint_body() -> bytes:
    text = json.dumps(body())  # the image and the other fields are valid
    return text.replace(
        '"waypoints": [[0.0, 0.0], [2.0, 0.0]', '"waypoints": [[0.0, 0.0], [NaN, 0.0]'
    ).encode()


def _big_png() -> str:
    return b64(png_bytes(np.zeros((240, 320, 3), np.uint8)))


BAD_JSON_REQUESTS = [
    ("bad base64", body(image={"data": "not*base64!"}), 400, "malformed", "image.data: not valid base64"),
    ("not an image", body(image={"data": b64(b"GIF89a garbage")}), 400, "malformed", "not a PNG or JPEG"),
    ("corrupt png", body(image={"data": b64(PNG[:200])}), 400, "malformed", "png"),
    (
        "wrong size",
        body(image={"data": _big_png()}),
        422,
        "invalid_argument",
        "320x240 px, but the default camera is 256x144",
    ),
    (
        "rgb8 byte count",
        body(image={"data": b64(b"\0" * 100), "encoding": "rgb8", "width_px": 256, "height_px": 144}),
        422,
        "invalid_argument",
        "110592 bytes",
    ),
    (
        "one waypoint",
        body(waypoints=[[0.0, 0.0]]),
        422,
        "invalid_argument",
        "waypoints: List should have at least 2",
    ),
    (
        "coincident waypoints",
        body(waypoints=[[0, 0], [1, 1], [1, 1]]),
        422,
        "invalid_argument",
        "waypoints 1 and 2 coincide",
    ),
    (
        "route bomb",
        body(waypoints=[[0.0, 0.0], [1e8, 0.0]]),
        422,
        "invalid_argument",
        "the route is 1e+08 m long; at most 2000 m",
    ),
    (
        "num_goals over limit",
        body(num_goals=MAX_NUM_GOALS + 1),
        422,
        "invalid_argument",
        f"limit of {MAX_NUM_GOALS}",
    ),
    ("num_goals zero", body(num_goals=0), 422, "invalid_argument", "num_goals"),
    ("negative speed", body(speed_mps=-1.0), 422, "invalid_argument", "speed_mps"),
    (
        "missing speed",
        {k: v for k, v in body().items() if k != "speed_mps"},
        422,
        "invalid_argument",
        "speed_mps: Field required",
    ),
    ("unknown field", body(colour="red"), 422, "invalid_argument", "colour: Extra inputs are not permitted"),
    ("bad camera", body(camera={"fx_px": -1.0}), 422, "invalid_argument", "camera.fx_px"),
    (
        "last_control out of range",
        body(last_control={"throttle": 0.2, "brake": 0.0, "steer": 1.5}),
        422,
        "invalid_argument",
        "last_control.steer",
    ),
]


@pytest.mark.parametrize(
    ("name", "payload", "status", "code", "text"), BAD_JSON_REQUESTS, ids=[b[0] for b in BAD_JSON_REQUESTS]
)
def test_bad_json_requests_get_4xx_with_a_clear_message(http, name, payload, status, code, text):
    r = predict(http, payload)
    assert r.status_code == status, r.text
    err = r.json()["error"]
    assert err["code"] == code and text in err["message"], err


def test_bad_bodies_limits_and_api_key_get_4xx_with_a_clear_message(http, gateway):
    def expect(r: httpx.Response, status: int, code: str, text: str) -> None:
        assert r.status_code == status, r.text
        err = r.json()["error"]
        assert err["code"] == code and text in err["message"], err

    json_headers = {**HEADERS, "content-type": "application/json"}
    post = "/v1/predict-goals"
    expect(
        http.post(post, content=_nan_waypoint_body(), headers=json_headers),
        422,
        "invalid_argument",
        "waypoints[1][0]: Input should be a finite number",
    )
    expect(
        http.post(post, content=b'{"waypoints": [', headers=json_headers), 400, "malformed", "not valid JSON"
    )
    expect(
        http.post(post, content=b"hello", headers={**HEADERS, "content-type": "text/plain"}),
        415,
        "unsupported_media_type",
        "text/plain",
    )
    too_big = b" " * (MAX_BODY_BYTES + 1)
    expect(
        http.post(post, content=too_big, headers=json_headers),
        413,
        "payload_too_large",
        f"limit is {MAX_BODY_BYTES}",
    )
    chunks = (b" " * 65536 for _ in range(MAX_BODY_BYTES // 65536 + 2))  # chunked: no Content-Length
    expect(
        http.post(post, content=chunks, headers=json_headers), 413, "payload_too_large", "exceeds the limit"
    )
    expect(predict(http, body(), headers={}), 401, "unauthorized", "missing API key")
    expect(predict(http, body(), headers={"X-API-Key": "wrong"}), 401, "unauthorized", "wrong API key")
    r = predict(http, body(num_goals=2), headers={"Authorization": f"Bearer {API_KEY}"})
    assert r.status_code == 200, r.text
    files = {"image": ("frame.png", PNG, "image/png")}
    expect(http.post(post, files=files, headers=HEADERS), 422, "invalid_argument", "'request' part")
    expect(
        http.post(post, files=files, data={"request": "{nope"}, headers=HEADERS),
        400,
        "malformed",
        "'request' part is not valid JSON",
    )
    expect(
        http.post(post, data={"request": "{}"}, files={"other": ("x", b"1")}, headers=HEADERS),
        422,
        "invalid_argument",
        "other",
    )
    # the server is still up and serving
    assert gateway[1].poll() is None
    assert predict(http, body(num_goals=2)).status_code == 200


def test_health_metrics_and_openapi_respond(http):
    assert http.get("/v2/health/live").json() == {"live": True}
    assert predict(http, body(num_goals=2)).status_code == 200
    assert http.get("/metrics").status_code == 401  # the key guards the metrics too
    metrics = http.get("/metrics", headers=HEADERS)
    assert metrics.status_code == 200 and metrics.headers["content-type"].startswith("text/plain")
    text = metrics.text
    assert 'dgp_http_requests_total{method="POST",route="/v1/predict-goals",status="200"}' in text
    assert 'dgp_http_requests_total{method="POST",route="/v1/predict-goals",status="422"}' in text
    assert 'dgp_stage_seconds_count{service="gateway",stage="perception"}' in text
    spec = http.get("/openapi.json").json()
    content = spec["paths"]["/v1/predict-goals"]["post"]["requestBody"]["content"]
    assert {"application/json", "multipart/form-data"} <= set(content)
    assert "PredictGoalsRequest" in spec["components"]["schemas"]
    assert http.get("/docs").status_code == 404  # off unless DGP_GATEWAY_DOCS=true
    r = http.get("/v1/nowhere")
    assert r.status_code == 404 and r.json()["error"]["code"] == "not_found"


def test_cli_predict_goals_against_the_server(gateway, tmp_path):
    (tmp_path / "frame.png").write_bytes(PNG)
    (tmp_path / "route.csv").write_text("x_m,y_m\n" + "".join(f"{x},{y}\n" for x, y in WAYPOINTS))
    cmd = [sys.executable, "-m", "clients.cli", "predict-goals", "--image", str(tmp_path / "frame.png")]
    cmd += [
        "--waypoints",
        str(tmp_path / "route.csv"),
        "--speed",
        "4",
        "--num-goals",
        "3",
        "--url",
        gateway[0],
    ]
    env = {**os.environ, "DGP_GATEWAY_API_KEY": API_KEY, "XDG_CONFIG_HOME": str(tmp_path / "config")}
    done = subprocess.run([*cmd, "--json"], capture_output=True, text=True, timeout=60, env=env, check=False)
    assert done.returncode == 0, done.stderr
    check_goals(json.loads(done.stdout), 3)
    done = subprocess.run(
        [*cmd, "--plan", "--multipart"], capture_output=True, text=True, timeout=60, env=env, check=False
    )
    assert done.returncode == 0, done.stderr
    assert "3 goals" in done.stdout and "plan: candidate" in done.stdout
    env.pop("DGP_GATEWAY_API_KEY")
    done = subprocess.run(cmd, capture_output=True, text=True, timeout=60, env=env, check=False)
    assert done.returncode == 1 and "401 unauthorized: missing API key" in done.stderr
    key_file = tmp_path / "config" / "dgp" / "gateway-api-key"  # what a local gateway keeps
    key_file.parent.mkdir(parents=True)
    key_file.write_text(API_KEY + "\n")
    done = subprocess.run(cmd, capture_output=True, text=True, timeout=60, env=env, check=False)
    assert done.returncode == 0 and "3 goals" in done.stdout, done.stderr


def _wait_ready(http: httpx.Client, ready: bool, timeout_s: float) -> dict:
    deadline = time.monotonic() + timeout_s
    while True:
        r = http.get("/v2/health/ready")
        out = r.json()
        assert r.status_code == (200 if out["ready"] else 503)
        if out["ready"] == ready or time.monotonic() > deadline:
            return out
        time.sleep(0.2)


def test_readiness_follows_the_services_and_a_missing_one_gives_503_or_504(http, services, router_endpoint):
    out = _wait_ready(http, True, 10.0)
    assert out["ready"] and out["missing"] == [] and all(out["services"].values())

    assert services.stop("mpc") == 0
    out = _wait_ready(http, False, 15.0)
    assert not out["ready"] and out["missing"] == ["mpc"] and "mpc" in out["message"]
    r = predict(http, body(plan=True))
    assert r.status_code == 503 and r.json()["error"]["code"] == "unavailable", r.text
    assert "mpc" in r.json()["error"]["message"]
    assert predict(http, body(plan=False)).status_code == 200  # goals alone need no mpc

    # An mpc that takes the query and never answers: 504 after the gateway's 1 s mpc timeout.
    session = bus.open_session(client_settings(router_endpoint))
    held: list = []
    silent = session.declare_queryable(RPC("mpc").key, held.append)
    try:
        time.sleep(0.3)
        start = time.monotonic()
        r = predict(http, body(plan=True))
        assert r.status_code == 504 and r.json()["error"]["code"] == "timeout", r.text
        assert "mpc did not answer within 1 s" in r.json()["error"]["message"]
        assert 0.9 <= time.monotonic() - start < 10.0
    finally:
        silent.undeclare()
        held.clear()
        session.close()

    services.spawn("mpc")
    services.wait_alive("mpc")
    out = _wait_ready(http, True, 15.0)
    assert out["ready"], out
    assert predict(http, body(plan=True)).status_code == 200


def test_gateway_token_is_on_the_bus(gateway, router_endpoint):
    session = bus.open_session(client_settings(router_endpoint))
    try:
        assert wait_alive(session, "gateway", f"it-gw-{os.getpid()}", timeout_s=5.0)
    finally:
        session.close()


def test_route_and_png_bombs_on_the_bus_and_over_http_get_clear_errors(gateway, router_endpoint, zclient):
    from clients.drill.bombs import run_bombs

    # generous time bound: the figures come from `dgp drill bombs`, this checks the behaviour
    report = run_bombs(zclient, gateway_url=gateway[0], api_key=API_KEY, answer_within_s=5.0)
    assert report.held, report.render()
    assert len([c for c in report.claims if "clear error" in c.text or "4xx" in c.text]) == 6


def test_the_schemas_own_example_request_is_accepted(http):
    spec = http.get("/openapi.json").json()
    example = spec["components"]["schemas"]["PredictGoalsRequest"]["examples"][0]
    r = predict(http, example)
    assert r.status_code == 200, r.text
    assert len(r.json()["goals"]) == example["num_goals"]


def test_schemathesis_requests_from_the_gateways_own_schema_get_documented_answers(gateway):
    from clients.drill.schema import run_schema

    report = run_schema(gateway[0], api_key=API_KEY, max_examples=40)
    assert report.held, report.render()
    statuses = report.figures["POST /v1/predict-goals"]["statuses"]
    assert sum(statuses.values()) >= 40 and any(s.startswith("4") for s in statuses)


def test_the_load_drill_drives_an_episode_under_http_load_and_counts_its_misses(gateway, router_endpoint):
    from clients.drill.load import run_load

    # a generous deadline: this checks the drill and the stack's fairness, not this machine's speed
    report = run_load(
        router_endpoint,
        gateway[0],
        api_key=API_KEY,
        agent="route-mpc",
        concurrency=4,
        num_goals=16,
        max_steps=60,
        deadline_ms=2000.0,
    )
    assert report.held, report.render()
    assert report.figures["steps"] > 0 and sum(report.figures["http_statuses"].values()) > 0
