"""The gateway's API key is on by default: generated once into a private file that the client
reads; ``/metrics`` needs it too and ``/docs`` is off unless asked for."""

from __future__ import annotations

import stat

import pytest
from fastapi.testclient import TestClient

from services.gateway.app import create_app
from services.gateway.auth import resolve_api_key
from services.gateway.settings import GatewaySettings
from services.runtime.api_key_file import default_api_key_path, read_api_key_file
from tests.unit.gateway_session import Session


def test_no_key_given_makes_a_private_key_file_once_and_reuses_it(tmp_path) -> None:
    path = tmp_path / "cfg" / "dgp" / "gateway-api-key"
    key = resolve_api_key("api-key", None, path)
    assert key and len(key) >= 40 and read_api_key_file(path) == key
    assert stat.S_IMODE(path.stat().st_mode) == 0o600
    assert stat.S_IMODE(path.parent.stat().st_mode) == 0o700
    assert resolve_api_key("api-key", None, path) == key  # the same key on the next start
    assert resolve_api_key("api-key", "given", path) == "given"
    assert resolve_api_key("none", None, path) is None


def test_an_unwritable_key_file_is_a_clear_error(tmp_path) -> None:
    blocked = tmp_path / "file"
    blocked.write_text("")
    with pytest.raises(OSError, match="DGP_GATEWAY_API_KEY"):
        resolve_api_key("api-key", None, blocked / "gateway-api-key")
    with pytest.raises(ValueError, match="auth must be"):
        resolve_api_key("basic", None, tmp_path / "k")


def test_the_default_path_follows_xdg_config_home(monkeypatch, tmp_path) -> None:
    monkeypatch.setenv("XDG_CONFIG_HOME", str(tmp_path))
    assert default_api_key_path() == tmp_path / "dgp" / "gateway-api-key"


def test_by_default_predictions_and_metrics_need_the_key_and_docs_are_off(tmp_path) -> None:
    settings = GatewaySettings(instance_id="t-auth", api_key_file=tmp_path / "key", allowed_hosts=["*"])
    with TestClient(create_app(settings, session=Session())) as client:
        key = read_api_key_file(tmp_path / "key")
        assert key
        assert client.get("/v2/health/live").status_code == 200  # health stays open for probes
        assert client.get("/openapi.json").status_code == 200  # the contract stays readable
        assert client.get("/docs").status_code == 404
        denied = client.get("/metrics")
        assert denied.status_code == 401 and denied.json()["error"]["code"] == "unauthorized"
        assert client.get("/metrics", headers={"X-API-Key": "wrong"}).status_code == 401
        assert client.get("/metrics", headers={"X-API-Key": key}).status_code == 200
        body = {"image": {"data": "AAAA"}, "waypoints": [[0.0, 0.0], [5.0, 0.0]], "speed_mps": 1.0}
        assert client.post("/v1/predict-goals", json=body).status_code == 401


def test_opened_on_purpose_metrics_and_docs_are_served_without_a_key(tmp_path) -> None:
    settings = GatewaySettings(
        instance_id="t-open", auth="none", metrics_public=True, docs=True, allowed_hosts=["*"]
    )
    with TestClient(create_app(settings, session=Session())) as client:
        assert client.get("/metrics").status_code == 200
        assert client.get("/docs").status_code == 200
    public = GatewaySettings(instance_id="t-pub", api_key="k", metrics_public=True, allowed_hosts=["*"])
    with TestClient(create_app(public, session=Session())) as client:
        assert client.get("/metrics").status_code == 200
