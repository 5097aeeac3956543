"""Every HTTP path of the gateway in process, without a router: the app is built around a
stand-in pipeline (``create_app(settings, pipeline=...)``) and driven with FastAPI's
``TestClient``. What is checked is the contract of ``docs/http.md``: each failure's status,
stable code and a message that names the field; a good request reaches the pipeline with what
the client sent."""

from __future__ import annotations

import base64
import json
from typing import Any

import pytest
from fastapi.testclient import TestClient

from services.gateway.app import create_app
from services.gateway.errors import GatewayError
from services.gateway.schemas import GoalOut, ModelVersions, PredictGoalsResponse
from services.gateway.settings import GatewaySettings

KEY = "test-key-0123456789"
PATH = "/v1/predict-goals"
WAYPOINTS = [[2.0 * k, 0.0] for k in range(5)]
BODY = {
    "image": {"data": base64.b64encode(b"\x89PNG-not-decoded-here").decode()},
    "waypoints": WAYPOINTS,
    "speed_mps": 3.0,
}


class FakeBus:
    def __init__(self, services: dict[str, list[str]] | Exception) -> None:
        self.services = services

    def live_instances(self) -> dict[str, list[str]]:
        if isinstance(self.services, Exception):
            raise self.services
        return self.services


class FakePipeline:
    """Records what it was asked; answers one goal, or raises ``fail``."""

    def __init__(self, fail: Exception | None = None, services: Any = None) -> None:
        self.calls: list[tuple[Any, Any, int]] = []
        self.fail = fail
        self.bus = FakeBus(
            services if services is not None else {"perception": ["p"], "goal-flow": ["g"], "mpc": ["m"]}
        )

    def predict(self, options: Any, image: Any, num_goals: int) -> PredictGoalsResponse:
        self.calls.append((options, image, num_goals))
        if self.fail is not None:
            raise self.fail
        goal = GoalOut(
            s_m=8.0, d_m=0.0, speed_mps=3.0, dyaw_rad=0.0, x_m=8.0, y_m=0.0, yaw_rad=0.0, log_prob=-1.5
        )
        return PredictGoalsResponse(
            request_id="r-1",
            num_goals=1,
            horizon_s=2.0,
            goals=[goal],
            model_version=ModelVersions(perception="p-1", goal_flow="g-1"),
            timings_ms={"total": 1.0},
            service_timings_ms={},
        )


def _client(pipeline: FakePipeline, **overrides: Any) -> TestClient:
    settings = GatewaySettings(
        **{"instance_id": "t-http", "api_key": KEY, "allowed_hosts": ["testserver"], **overrides}
    )
    return TestClient(create_app(settings, pipeline=pipeline), raise_server_exceptions=False)


def _error(response, status: int, code: str) -> str:
    assert response.status_code == status, response.text
    body = response.json()
    assert set(body) == {"error"} and body["error"]["code"] == code, body
    return body["error"]["message"]


AUTH = {"X-API-Key": KEY}


def test_a_good_json_request_reaches_the_pipeline_and_its_answer_comes_back() -> None:
    pipeline = FakePipeline()
    with _client(pipeline) as client:
        out = client.post(PATH, json={**BODY, "num_goals": 4}, headers=AUTH)
        assert out.status_code == 200, out.text
        assert (
            out.json()["goals"][0]["log_prob"] == -1.5 and out.json()["model_version"]["goal_flow"] == "g-1"
        )
        bearer = client.post(PATH, json=BODY, headers={"Authorization": f"Bearer {KEY}"})
        assert bearer.status_code == 200
    (options, image, k), (_, _, default_k) = pipeline.calls
    assert k == 4 and default_k == GatewaySettings().default_num_goals
    assert [list(p) for p in options.waypoints] == WAYPOINTS and image.data == BODY["image"]["data"]


def test_a_missing_or_wrong_key_is_401_and_never_reaches_the_pipeline() -> None:
    pipeline = FakePipeline()
    with _client(pipeline) as client:
        missing = client.post(PATH, json=BODY)
        assert "missing API key" in _error(missing, 401, "unauthorized")
        assert missing.headers["www-authenticate"] == "Bearer"
        assert "wrong API key" in _error(
            client.post(PATH, json=BODY, headers={"X-API-Key": "nope"}), 401, "unauthorized"
        )
        _error(client.post(PATH, json=BODY, headers={"Authorization": "Basic abc"}), 401, "unauthorized")
        _error(client.get("/metrics"), 401, "unauthorized")
    assert pipeline.calls == []


def test_bodies_over_the_limit_are_413_declared_or_streamed() -> None:
    pipeline = FakePipeline()
    with _client(pipeline, max_body_bytes=4096) as client:
        big = json.dumps({**BODY, "image": {"data": "A" * 8000}})
        declared = client.post(PATH, content=big, headers={**AUTH, "Content-Type": "application/json"})
        assert "the limit is 4096 bytes" in _error(declared, 413, "payload_too_large")

        def chunks():
            for _ in range(8):
                yield b"A" * 1024

        streamed = client.post(PATH, content=chunks(), headers={**AUTH, "Content-Type": "application/json"})
        assert "exceeds the limit of 4096 bytes" in _error(streamed, 413, "payload_too_large")
    assert pipeline.calls == []


@pytest.mark.parametrize(
    ("content", "content_type", "status", "code", "words"),
    [
        (b'{"image": ', "application/json", 400, "malformed", "is not valid JSON"),
        (b"hello", "text/plain", 415, "unsupported_media_type", "send application/json or multipart"),
        (b"", "", 415, "unsupported_media_type", "(none)"),
        (
            json.dumps({**BODY, "waypoints": [[0, 0]]}).encode(),
            "application/json",
            422,
            "invalid_argument",
            "waypoints",
        ),
        (
            json.dumps({**BODY, "speed_mps": "fast"}).encode(),
            "application/json",
            422,
            "invalid_argument",
            "speed_mps",
        ),
        (json.dumps({**BODY, "extra": 1}).encode(), "application/json", 422, "invalid_argument", "extra"),
        (
            json.dumps({**BODY, "num_goals": 300}).encode(),
            "application/json",
            422,
            "invalid_argument",
            "limit of 256",
        ),
        (
            json.dumps({**BODY, "camera": {"mount_z_m": -1.0}}).encode(),
            "application/json",
            422,
            "invalid_argument",
            "mount_z_m",
        ),
    ],
)
def test_a_broken_request_gets_its_status_and_a_message_naming_the_problem(
    content: bytes, content_type: str, status: int, code: str, words: str
) -> None:
    pipeline = FakePipeline()
    headers = {**AUTH, **({"Content-Type": content_type} if content_type else {})}
    with _client(pipeline) as client:
        message = _error(client.post(PATH, content=content, headers=headers), status, code)
    assert words in message and pipeline.calls == []


def test_more_waypoints_than_the_gateway_allows_is_422() -> None:
    with _client(FakePipeline(), max_waypoints=10) as client:
        body = {**BODY, "waypoints": [[1.0 * k, 0.0] for k in range(11)]}
        assert "11 points exceed this gateway's limit of 10" in _error(
            client.post(PATH, json=body, headers=AUTH), 422, "invalid_argument"
        )


def test_multipart_needs_its_two_parts_and_passes_the_file_on() -> None:
    pipeline = FakePipeline()
    options = json.dumps({"waypoints": WAYPOINTS, "speed_mps": 2.0, "image": {"encoding": "png"}})
    with _client(pipeline) as client:
        good = client.post(
            PATH,
            files={"image": ("f.png", b"PNGBYTES", "image/png")},
            data={"request": options},
            headers=AUTH,
        )
        assert good.status_code == 200, good.text
        no_image = client.post(PATH, data={"request": options}, files={"x": ("a", b"b")}, headers=AUTH)
        assert "unknown form part" in _error(no_image, 422, "invalid_argument")
        only_request = client.post(PATH, files={"request": (None, options)}, headers=AUTH)
        assert "needs an 'image' file part" in _error(only_request, 422, "invalid_argument")
        only_image = client.post(PATH, files={"image": ("f.png", b"PNG", "image/png")}, headers=AUTH)
        assert "needs a 'request' part" in _error(only_image, 422, "invalid_argument")
        bad_json = client.post(
            PATH, files={"image": ("f.png", b"PNG", "image/png")}, data={"request": "{"}, headers=AUTH
        )
        assert "the 'request' part is not valid JSON" in _error(bad_json, 400, "malformed")
    ((_, image, _),) = pipeline.calls
    assert image.data == b"PNGBYTES" and image.encoding == "png" and image.field == "image"


@pytest.mark.parametrize(
    ("fail", "status", "code", "leaks"),
    [
        (GatewayError(504, "timeout", "mpc did not answer within 2.0 s"), 504, "timeout", True),
        (
            GatewayError(503, "overloaded", "perception is overloaded", {"Retry-After": "1"}),
            503,
            "overloaded",
            True,
        ),
        (RuntimeError("secret path /app/x.py"), 500, "internal", False),
    ],
)
def test_a_failing_pipeline_answers_in_the_envelope_and_internal_text_stays_in_the_log(
    fail: Exception, status: int, code: str, leaks: bool
) -> None:
    with _client(FakePipeline(fail=fail)) as client:
        message = _error(client.post(PATH, json=BODY, headers=AUTH), status, code)
        assert (str(fail) in message) == leaks
        metrics = client.get("/metrics", headers=AUTH).text
    assert f'dgp_http_requests_total{{method="POST",route="{PATH}",status="{status}"}} 1.0' in metrics


def test_unknown_paths_and_methods_answer_in_the_envelope() -> None:
    with _client(FakePipeline()) as client:
        _error(client.get("/v1/nothing-here"), 404, "not_found")
        _error(client.get(PATH, headers=AUTH), 405, "method_not_allowed")


def test_ready_says_which_services_are_missing_or_that_the_bus_failed() -> None:
    with _client(FakePipeline()) as client:
        ok = client.get("/v2/health/ready")
        assert ok.status_code == 200 and ok.json()["ready"] is True
    with _client(FakePipeline(services={"perception": ["p"], "goal-flow": [], "mpc": []})) as client:
        body = client.get("/v2/health/ready")
        assert body.status_code == 503
        assert (
            body.json()["missing"] == ["goal-flow", "mpc"]
            and "no live instance of goal-flow, mpc" in body.json()["message"]
        )
    with _client(FakePipeline(services=OSError("session closed"))) as client:
        broken = client.get("/v2/health/ready")
        assert broken.status_code == 503 and "zenoh bus: session closed" in broken.json()["message"]
        assert client.get("/v2/health/live").status_code == 200
