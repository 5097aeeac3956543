"""The HTTP client's pure parts: waypoint files, request building, response and error parsing
(``httpx.MockTransport`` stands in for the server only to check what the client sends and how it
reads answers; the real server is exercised in tests/integration/test_gateway.py)."""

from __future__ import annotations

import base64
import io
import json
import socket

import httpx
import numpy as np
import pytest
from PIL import Image

from clients.http import cli
from clients.http.client import (
    GatewayClient,
    GatewayError,
    Prediction,
    load_waypoints,
    parse_waypoints,
)

ROUTE = np.array([[0.0, 0.0], [2.0, 0.5], [4.0, 1.5]])


@pytest.mark.parametrize(
    "text",
    [
        "[[0, 0], [2, 0.5], [4, 1.5]]",
        '{"waypoints": [[0, 0], [2, 0.5], [4, 1.5]]}',
        '[{"x_m": 0, "y_m": 0}, {"x_m": 2, "y_m": 0.5}, {"x": 4, "y": 1.5}]',
        "x_m,y_m\n0,0\n2,0.5\n4,1.5\n",
        "# a route\n0 0\n2\t0.5   # comment\n\n4 1.5\n",
        "0;0\n2;0.5\n4;1.5",
        "0, 0\n2, 0.5\n4, 1.5",
    ],
    ids=[
        "json-pairs",
        "json-object",
        "json-dicts",
        "csv-header",
        "whitespace-comments",
        "semicolons",
        "csv-spaces",
    ],
)
def test_waypoint_formats_parse_to_the_same_array(text):
    np.testing.assert_array_equal(parse_waypoints(text), ROUTE)


@pytest.mark.parametrize(
    ("text", "message"),
    [
        ("", "empty"),
        ("[[0, 0]]", "at least 2 waypoints"),
        ("[[0, 0], [1]]", "item 1 is not an [x, y] pair"),
        ("[[0, 0], [1, 2", "not valid JSON"),
        ('{"route": []}', "'waypoints' list"),
        ("0,0\n1,1,1\n", "route.csv:2: expected 2 columns"),
        ("x,y\n0,0\nabc,1\n", "route.csv:3: not numeric"),
        ("0,0\nnan,1\n", "finite"),
    ],
)
def test_bad_waypoint_files_name_the_problem(text, message):
    with pytest.raises(ValueError) as info:
        parse_waypoints(text, "route.csv")
    assert message in str(info.value)


def test_load_waypoints_reads_a_file(tmp_path):
    path = tmp_path / "route.json"
    path.write_text(json.dumps(ROUTE.tolist()))
    np.testing.assert_array_equal(load_waypoints(path), ROUTE)


def _response_json(k: int = 2, plan: bool = False) -> dict:
    goals = [
        dict(
            s_m=10.0 + i,
            d_m=0.1 * i,
            speed_mps=5.0,
            dyaw_rad=0.0,
            x_m=10.0 + i,
            y_m=0.1 * i,
            yaw_rad=0.0,
            log_prob=-i,
        )
        for i in range(k)
    ]
    out = {
        "request_id": "http-1",
        "num_goals": k,
        "horizon_s": 2.0,
        "goals": goals,
        "plan": None,
        "model_version": {"perception": "p1", "goal_flow": "g1"},
        "timings_ms": {"perception": 10.0, "total": 15.0},
        "service_timings_ms": {"perception/compute": 8.0},
    }
    if plan:
        out["plan"] = {
            "chosen": 1,
            "control": dict(throttle=0.2, brake=0.0, steer=0.1, accel_mps2=1.0, steer_rad=0.05),
            "states": [[0.0, 0.0, 5.0, 0.0], [0.25, 0.0, 5.0, 0.0]],
            "controls": [[1.0, 0.05]],
            "dt_s": 0.05,
            "iterations": 3,
            "converged": True,
            "solve_time_ms": 1.5,
            "candidates": [
                dict(cost=1.0, goal_log_prob=0.0, max_route_offset_m=0.1, admissible=True, score=1.0)
            ]
            * k,
        }
    return out


class Recorder:
    """A MockTransport handler that records requests and answers a fixed response."""

    def __init__(self, status: int = 200, body: object = None, raw: bytes | None = None) -> None:
        self.requests: list[httpx.Request] = []
        self.status, self.body, self.raw = status, body, raw

    def __call__(self, request: httpx.Request) -> httpx.Response:
        self.requests.append(request)
        if self.raw is not None:
            return httpx.Response(self.status, content=self.raw)
        return httpx.Response(self.status, json=self.body)


def client_with(handler: Recorder, api_key: str | None = None) -> GatewayClient:
    return GatewayClient("http://gw.test", api_key=api_key, transport=httpx.MockTransport(handler))


def test_json_request_carries_the_image_as_base64_png_and_the_options():
    handler = Recorder(body=_response_json(2))
    image = np.random.default_rng(0).integers(0, 256, (6, 8, 3), dtype=np.uint8)
    with client_with(handler, api_key="k") as client:
        pred = client.predict_goals(
            image, ROUTE, 5.0, num_goals=2, plan=False, target_speed_mps=7.0, ego_pose=(1.0, 2.0, 0.5)
        )
    (req,) = handler.requests
    assert req.url.path == "/v1/predict-goals" and req.headers["x-api-key"] == "k"
    sent = json.loads(req.content)
    assert sent["waypoints"] == ROUTE.tolist() and sent["speed_mps"] == 5.0 and sent["num_goals"] == 2
    assert sent["target_speed_mps"] == 7.0 and sent["ego"] == {"x_m": 1.0, "y_m": 2.0, "yaw_rad": 0.5}
    assert "camera" not in sent and sent["image"]["encoding"] == "png"
    decoded = np.asarray(Image.open(io.BytesIO(base64.b64decode(sent["image"]["data"]))))
    np.testing.assert_array_equal(decoded, image)
    assert isinstance(pred, Prediction) and len(pred.goals) == 2
    np.testing.assert_array_equal(pred.frenet[:, 0], [10.0, 11.0])
    assert pred.cartesian.shape == (2, 4) and pred.log_prob.tolist() == [0.0, -1.0]
    assert pred.model_version == {"perception": "p1", "goal_flow": "g1"} and pred.plan is None


def test_raw_rgb_and_multipart_requests():
    handler = Recorder(body=_response_json(1))
    image = np.zeros((4, 5, 3), np.uint8)
    with client_with(handler) as client:
        client.predict_goals(image, ROUTE, 1.0, raw_rgb=True)
        client.predict_goals(b"\x89PNG-file-bytes", ROUTE, 1.0, multipart=True, camera={"width_px": 5})
    raw = json.loads(handler.requests[0].content)["image"]
    assert raw["encoding"] == "rgb8" and (raw["width_px"], raw["height_px"]) == (5, 4)
    assert base64.b64decode(raw["data"]) == bytes(4 * 5 * 3)
    multipart = handler.requests[1]
    assert multipart.headers["content-type"].startswith("multipart/form-data")
    content = multipart.content
    assert b'name="image"' in content and b"\x89PNG-file-bytes" in content
    assert b'name="request"' in content and b'"camera": {"width_px": 5}' in content
    assert "x-api-key" not in multipart.headers


def test_plan_is_parsed_into_arrays():
    with client_with(Recorder(body=_response_json(2, plan=True))) as client:
        pred = client.predict_goals(b"png", ROUTE, 5.0, plan=True)
    assert pred.plan is not None and pred.plan.chosen == 1
    assert pred.plan.states.shape == (2, 4) and pred.plan.controls.shape == (1, 2)
    assert pred.plan.control.throttle == pytest.approx(0.2) and len(pred.plan.candidates) == 2


def test_error_bodies_become_gateway_errors():
    body = {"error": {"code": "invalid_argument", "message": "num_goals: 500 exceeds the limit"}}
    with client_with(Recorder(status=422, body=body)) as client, pytest.raises(GatewayError) as info:
        client.predict_goals(b"png", ROUTE, 5.0, num_goals=500)
    assert (info.value.status, info.value.code) == (422, "invalid_argument")
    assert info.value.message == "num_goals: 500 exceeds the limit"

    proxy = Recorder(status=502, raw=b"<html>proxy error</html>")
    with client_with(proxy) as client, pytest.raises(GatewayError) as info:
        client.predict_goals(b"png", ROUTE, 5.0)
    assert info.value.code == "bad_response" and "proxy error" in info.value.message

    with client_with(Recorder(body={"goals": [{"s_m": 1.0}]})) as client, pytest.raises(GatewayError) as info:
        client.predict_goals(b"png", ROUTE, 5.0)
    assert info.value.code == "bad_response"


def test_ready_reads_both_statuses():
    body = {"ready": False, "services": {"mpc": []}, "missing": ["mpc"], "message": "no live instance of mpc"}
    with client_with(Recorder(status=503, body=body)) as client:
        status = client.ready()
    assert not status.ready and status.missing == ["mpc"]


def test_bad_arguments_are_refused_before_sending():
    handler = Recorder(body=_response_json(1))
    with client_with(handler) as client:
        with pytest.raises(ValueError, match=r"\(P, 2\)"):
            client.predict_goals(b"png", np.zeros(4), 1.0)
        with pytest.raises(ValueError, match="unknown camera field"):
            client.predict_goals(b"png", ROUTE, 1.0, camera={"focal": 1.0})
    assert handler.requests == []


def test_cli_exit_statuses(tmp_path, capsys):
    image = tmp_path / "f.png"
    image.write_bytes(b"\x89PNG")
    route = tmp_path / "r.csv"
    route.write_text("0 0\n1 0\n")
    assert cli.main(["--image", str(image), "--waypoints", str(tmp_path / "missing.csv")]) == 2
    assert "missing.csv" in capsys.readouterr().err
    (tmp_path / "bad.csv").write_text("0 0\n")
    assert cli.main(["--image", str(image), "--waypoints", str(tmp_path / "bad.csv")]) == 2
    assert "at least 2 waypoints" in capsys.readouterr().err
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        url = f"http://127.0.0.1:{s.getsockname()[1]}"  # nothing listens there once closed
    assert cli.main(["--image", str(image), "--waypoints", str(route), "--url", url, "--timeout", "2"]) == 1
    assert "connection" in capsys.readouterr().err


def test_format_prediction_lists_goals_plan_and_timings():
    text = cli.format_prediction(Prediction.from_json(_response_json(2, plan=True)))
    assert text.startswith("2 goals, horizon 2.00 s (perception p1, goal_flow g1)")
    assert "  1    11.00    0.10" in text and "plan: candidate 1 of 2 (2 admissible)" in text
    assert "timings: perception 10.0 ms, total 15.0 ms" in text
