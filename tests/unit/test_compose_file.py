"""docker-compose.yml runs the secured bus by default, with the same commands as ``dgp up
--secure``: certificates made once, the official router on router.json5 (no REST plugin), every
service and the evaluation on tls/router:7447 with its role's certificate, nothing published
beyond the host's loopback. (The file's syntax is checked with ``docker-compose config -q``.)"""

from __future__ import annotations

from pathlib import Path

import yaml

from services.runtime.security import SERVICE_ROLES

COMPOSE = Path(__file__).resolve().parents[2] / "docker-compose.yml"


def _services() -> dict:
    return yaml.safe_load(COMPOSE.read_text())["services"]


def test_the_router_is_the_official_image_on_the_generated_secured_configuration() -> None:
    services = _services()
    router = services["router"]
    assert router["image"] == "eclipse/zenoh:1.10.2"
    assert router["command"] == ["-c", "/certs/router.json5"]
    assert not any("rest" in str(part) for part in router["command"])
    assert router["depends_on"]["certs"]["condition"] == "service_completed_successfully"
    certs = services["certs"]["command"]
    assert certs[:2] == ["dgp", "certs"] and "--ca-dir" in certs and "--group-readable" in certs
    assert "dgp-ca:/ca" in services["certs"]["volumes"]
    assert all(
        "dgp-ca:" not in str(svc.get("volumes", [])) for name, svc in services.items() if name != "certs"
    )


def test_every_service_and_the_eval_connect_over_tls_with_their_certificates() -> None:
    services = _services()
    for name in ("mpc", "goal-flow", "perception", "gateway"):
        assert name in SERVICE_ROLES
        env = services[name]["environment"]
        prefix = "DGP_" + name.upper().replace("-", "_") + "_"
        assert env[prefix + "ZENOH_CONNECT"] == "tls/router:7447", name
        assert env[prefix + "TLS_DIR"] == "/certs", name
        assert "dgp-certs:/certs:ro" in services[name]["volumes"], name
        health = " ".join(map(str, services[name]["healthcheck"]["test"]))
        if name != "gateway":
            assert "--tls-dir /certs" in health, name
    command = services["eval"]["command"]
    assert command[command.index("--router") + 1] == "tls/router:7447"
    assert command[command.index("--tls-dir") + 1] == "/certs"
    assert command[command.index("--agent") + 1] == "dgp"  # what `make eval` runs


def test_only_loopback_ports_are_published() -> None:
    for name, svc in _services().items():
        for port in svc.get("ports", []):
            assert str(port).startswith("127.0.0.1:"), (name, port)
