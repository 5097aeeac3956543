"""The gateway computes at most ``max_inflight_predictions`` predict-goals requests at once; one
more is answered 503 ``overloaded`` with ``Retry-After`` at once, and a slot frees when a
request ends (the app over a stand-in bus session: the pipeline's work is replaced by a wait)."""

from __future__ import annotations

import threading
from concurrent.futures import ThreadPoolExecutor

from fastapi.testclient import TestClient

from services.gateway.app import create_app
from services.gateway.pipeline import Pipeline
from services.gateway.schemas import PredictGoalsResponse
from services.gateway.settings import GatewaySettings
from tests.unit.gateway_session import Session


def test_the_ninth_concurrent_prediction_gets_503_and_a_finished_one_frees_its_slot(monkeypatch) -> None:
    release = threading.Event()
    started = threading.Semaphore(0)

    def slow_predict(self, options, image, num_goals):
        started.release()
        assert release.wait(10.0)
        raise RuntimeError("not computed in this test")

    monkeypatch.setattr(Pipeline, "predict", slow_predict)
    settings = GatewaySettings(
        max_inflight_predictions=2, instance_id="t-inflight", allowed_hosts=["testserver"], auth="none"
    )
    body = {"image": {"data": "AAAA"}, "waypoints": [[0.0, 0.0], [5.0, 0.0]], "speed_mps": 1.0}
    with TestClient(create_app(settings, session=Session()), raise_server_exceptions=False) as client:
        with ThreadPoolExecutor(2) as pool:
            busy = [pool.submit(client.post, "/v1/predict-goals", json=body) for _ in range(2)]
            for _ in range(2):
                assert started.acquire(timeout=10.0)
            refused = client.post("/v1/predict-goals", json=body)
            assert refused.status_code == 503
            assert refused.headers["retry-after"] == "1"
            assert refused.json()["error"]["code"] == "overloaded"
            release.set()
            assert [f.result().status_code for f in busy] == [500, 500]
        # the slots are free again
        monkeypatch.setattr(Pipeline, "predict", lambda self, o, i, n: PredictGoalsResponse.model_construct())
        again = client.post("/v1/predict-goals", json=body)
        assert again.status_code == 200, again.text


def test_a_host_header_the_gateway_does_not_serve_is_refused_in_the_error_envelope() -> None:
    settings = GatewaySettings(instance_id="t-host")  # default: the loopback names only
    with TestClient(create_app(settings, session=Session()), base_url="http://127.0.0.1:8080") as client:
        assert client.get("/v2/health/live").status_code == 200
        assert client.get("/v2/health/live", headers={"Host": "localhost:8080"}).status_code == 200
        rebound = client.get("/v2/health/live", headers={"Host": "evil.example:8080"})
        assert rebound.status_code == 400 and rebound.json()["error"]["code"] == "bad_host"
        post = client.post("/v1/predict-goals", headers={"Host": "evil.example"}, json={})
        assert post.status_code == 400 and post.json()["error"]["code"] == "bad_host"
    anything = GatewaySettings(instance_id="t-host", allowed_hosts=["*"])
    with TestClient(create_app(anything, session=Session())) as client:
        assert client.get("/v2/health/live", headers={"Host": "evil.example"}).status_code == 200
