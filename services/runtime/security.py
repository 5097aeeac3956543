"""The secured bus: mutual TLS between every session and the router, and an access-control list
that says which role may publish, answer or declare what.

Identity. ``dgp certs`` (:func:`make_certs`) makes a local certificate authority and one
certificate per role, its common name the role: ``router``, the services (``perception``,
``goal-flow``, ``mpc``, ``cil``, ``gateway``), ``harness`` (a simulator or a car), ``supervisor``
(``dgp up``'s liveliness watcher) and ``drill``. Every session connects over ``tls/`` with its
role's certificate and checks the router's against the CA; the router checks theirs (mTLS), so
a process without a certificate of this CA cannot even open a session.

Authorisation (:func:`acl_config`, enforced by the router; ``default_permission: deny``). What
a role may send into the bus (ingress):

==============  =====================================================================
role            may publish / declare
==============  =====================================================================
harness         ``dgp/v1/*/obs``; ``dgp/v1/*/goals`` (the route-mpc baseline's own goals)
perception      ``*/embedding``, ``*/error/perception``; answer ``rpc/perception``;
                tokens ``alive/perception/*``, ``replica/perception/**``
goal-flow       ``*/goals``, ``*/error/goal-flow``; ``rpc/goal-flow``; its tokens
mpc             ``*/control``, ``*/plan``, ``*/error/mpc``; ``rpc/mpc``; its tokens
cil             ``*/control``, ``*/error/cil``; ``rpc/cil``; its tokens
gateway         its token ``alive/gateway/*``
every role      subscribe and watch liveliness anywhere under ``dgp/v1``; query ``rpc/*``
==============  =====================================================================

and every authenticated role may receive (egress) everything under ``dgp/v1``. So only the
mpc (or cil) can make a control reach a harness, only a service can answer its own RPC or
declare its own liveliness token, and a harness can only feed observations.

Files in the certificate folder: ``ca.pem`` (and ``ca.key``, which only ``dgp certs`` needs),
``<role>.pem`` / ``<role>.key`` (mode 0600) and ``router-acl.json5``, the router's
access-control block (for the official ``eclipse/zenoh`` image in compose).
"""

from __future__ import annotations

import datetime
import ipaddress
import json
import os
from collections.abc import Iterable, Sequence
from pathlib import Path
from typing import Any

__all__ = [
    "ROLES",
    "SERVICE_ROLES",
    "acl_config",
    "default_certs_dir",
    "make_certs",
    "missing_certs",
    "router_config",
    "tls_client_config",
    "tls_router_config",
]

SERVICE_ROLES = ("perception", "goal-flow", "mpc", "cil", "gateway")
"""Roles that are services (each answers ``rpc/<role>`` and declares ``alive/<role>/*``)."""
ROLES = ("router", *SERVICE_ROLES, "harness", "supervisor", "drill")
"""Every role ``dgp certs`` makes a certificate for."""

_PUBLISHES: dict[str, tuple[str, ...]] = {
    "harness": ("obs", "goals"),
    "perception": ("embedding",),
    "goal-flow": ("goals",),
    "mpc": ("control", "plan"),
    "cil": ("control",),
}
_CA_DAYS = 3650


def default_certs_dir() -> Path:
    """``$XDG_CONFIG_HOME/dgp/certs`` (``~/.config/dgp/certs`` when unset)."""
    base = os.environ.get("XDG_CONFIG_HOME") or str(Path.home() / ".config")
    return Path(base) / "dgp" / "certs"


def missing_certs(folder: str | os.PathLike[str], roles: Iterable[str] = ROLES) -> list[str]:
    """The files of ``roles`` (and the CA) that ``folder`` lacks."""
    d = Path(folder)
    names = ["ca.pem"] + [f"{r}.{ext}" for r in roles for ext in ("pem", "key")]
    return [n for n in names if not (d / n).is_file()]


def _rule(rule_id: str, flows: Sequence[str], messages: Sequence[str], keys: Sequence[str]) -> dict[str, Any]:
    return {
        "id": rule_id,
        "permission": "allow",
        "flows": list(flows),
        "messages": list(messages),
        "key_exprs": list(keys),
    }


def acl_config() -> dict[str, Any]:
    """The router's ``access_control`` block (module docstring)."""
    from services.runtime.topics import PREFIX

    everyone = [r for r in ROLES if r != "router"]
    rules = [
        _rule(
            "receive-all",
            ["egress"],
            [
                "put",
                "delete",
                "query",
                "reply",
                "declare_subscriber",
                "declare_queryable",
                "liveliness_token",
                "declare_liveliness_subscriber",
                "liveliness_query",
            ],
            [f"{PREFIX}/**"],
        ),
        _rule(
            "watch-all",
            ["ingress"],
            ["declare_subscriber", "declare_liveliness_subscriber", "liveliness_query"],
            [f"{PREFIX}/**"],
        ),
        _rule("query-services", ["ingress"], ["query"], [f"{PREFIX}/rpc/*"]),
    ]
    policies = [
        {"id": "everyone", "rules": ["receive-all", "watch-all", "query-services"], "subjects": everyone}
    ]
    for role in everyone:
        keys = [f"{PREFIX}/*/{stream}" for stream in _PUBLISHES.get(role, ())]
        own: list[str] = []
        if role in SERVICE_ROLES:
            if role != "gateway":
                keys.append(f"{PREFIX}/*/error/{role}")
                rules.append(
                    _rule(
                        f"answer-{role}",
                        ["ingress"],
                        ["declare_queryable", "reply"],
                        [f"{PREFIX}/rpc/{role}"],
                    )
                )
                own.append(f"answer-{role}")
            rules.append(
                _rule(
                    f"alive-{role}",
                    ["ingress"],
                    ["liveliness_token"],
                    [f"{PREFIX}/alive/{role}/*", f"{PREFIX}/replica/{role}/**"],
                )
            )
            own.append(f"alive-{role}")
        if keys:
            rules.append(_rule(f"publish-{role}", ["ingress"], ["put", "delete"], keys))
            own.append(f"publish-{role}")
        if own:
            policies.append({"id": f"role-{role}", "rules": own, "subjects": [role]})
    return {
        "enabled": True,
        "default_permission": "deny",
        "rules": rules,
        "subjects": [{"id": role, "cert_common_names": [role]} for role in everyone],
        "policies": policies,
    }


def tls_client_config(folder: str | os.PathLike[str], role: str) -> dict[str, Any]:
    """The ``transport/link/tls`` block of a client session of ``role``."""
    d = Path(folder)
    return {
        "root_ca_certificate": str(d / "ca.pem"),
        "enable_mtls": True,
        "connect_certificate": str(d / f"{role}.pem"),
        "connect_private_key": str(d / f"{role}.key"),
        "verify_name_on_connect": True,
    }


def tls_router_config(folder: str | os.PathLike[str]) -> dict[str, Any]:
    """The ``transport/link/tls`` block of the router (it listens and checks client certificates)."""
    d = Path(folder)
    return {
        "root_ca_certificate": str(d / "ca.pem"),
        "enable_mtls": True,
        "listen_certificate": str(d / "router.pem"),
        "listen_private_key": str(d / "router.key"),
        "connect_certificate": str(d / "router.pem"),
        "connect_private_key": str(d / "router.key"),
    }


def _write_private(path: Path, data: bytes, mode: int) -> None:
    fd = os.open(path, os.O_WRONLY | os.O_CREAT | os.O_TRUNC, mode)
    with os.fdopen(fd, "wb") as f:
        f.write(data)
    os.chmod(path, mode)


def _key_bytes(key: Any) -> bytes:
    """A private key as unencrypted PKCS#8 PEM."""
    from cryptography.hazmat.primitives import serialization

    return key.private_bytes(
        serialization.Encoding.PEM, serialization.PrivateFormat.PKCS8, serialization.NoEncryption()
    )


def _new_ca(now: datetime.datetime) -> tuple[Any, Any]:
    """A fresh self-signed CA (``dgp-local-ca``, ECDSA P-256, valid ``_CA_DAYS`` days): ``(cert, key)``."""
    from cryptography import x509
    from cryptography.hazmat.primitives import hashes
    from cryptography.hazmat.primitives.asymmetric import ec
    from cryptography.x509.oid import NameOID

    ca_key = ec.generate_private_key(ec.SECP256R1())
    name = x509.Name([x509.NameAttribute(NameOID.COMMON_NAME, "dgp-local-ca")])
    ca_cert = (
        x509.CertificateBuilder()
        .subject_name(name)
        .issuer_name(name)
        .public_key(ca_key.public_key())
        .serial_number(x509.random_serial_number())
        .not_valid_before(now - datetime.timedelta(minutes=5))
        .not_valid_after(now + datetime.timedelta(days=_CA_DAYS))
        .add_extension(x509.BasicConstraints(ca=True, path_length=0), critical=True)
        .add_extension(
            x509.KeyUsage(
                digital_signature=True,
                key_cert_sign=True,
                crl_sign=True,
                content_commitment=False,
                key_encipherment=False,
                data_encipherment=False,
                key_agreement=False,
                encipher_only=False,
                decipher_only=False,
            ),
            critical=True,
        )
        .sign(ca_key, hashes.SHA256())
    )
    return ca_cert, ca_key


def _load_or_make_ca(
    ca: Path, d: Path, force: bool, now: datetime.datetime
) -> tuple[Any, Any, list[Path], bool]:
    """Reuse the CA in ``ca`` (copying ``ca.pem`` into ``d`` when missing) or make a new one there.

    Returns ``(cert, key, files written, whether a new CA was made)``.
    """
    from cryptography import x509
    from cryptography.hazmat.primitives import serialization

    pem = serialization.Encoding.PEM
    written: list[Path] = []
    if (ca / "ca.pem").is_file() and (ca / "ca.key").is_file() and not force:
        ca_cert = x509.load_pem_x509_certificate((ca / "ca.pem").read_bytes())
        ca_key = serialization.load_pem_private_key((ca / "ca.key").read_bytes(), password=None)
        if not (d / "ca.pem").is_file():
            (d / "ca.pem").write_bytes(ca_cert.public_bytes(pem))
            written.append(d / "ca.pem")
        return ca_cert, ca_key, written, False
    ca_cert, ca_key = _new_ca(now)
    _write_private(ca / "ca.key", _key_bytes(ca_key), 0o600)
    for where in {ca, d}:
        (where / "ca.pem").write_bytes(ca_cert.public_bytes(pem))
        written.append(where / "ca.pem")
    written.append(ca / "ca.key")
    return ca_cert, ca_key, written, True


def _subject_alt_names(hosts: Sequence[str]) -> list[Any]:
    """``hosts`` as subject alternative names: IP addresses where they parse, else DNS names."""
    from cryptography import x509

    sans: list[Any] = []
    for host in hosts:
        try:
            sans.append(x509.IPAddress(ipaddress.ip_address(host)))
        except ValueError:
            sans.append(x509.DNSName(host))
    return sans


def _role_cert(
    role: str, ca_cert: Any, ca_key: Any, sans: list[Any], now: datetime.datetime, days: int
) -> tuple[Any, Any]:
    """A new ECDSA P-256 key and a ``days``-day server+client certificate for ``role``: ``(cert, key)``."""
    from cryptography import x509
    from cryptography.hazmat.primitives import hashes
    from cryptography.hazmat.primitives.asymmetric import ec
    from cryptography.x509.oid import ExtendedKeyUsageOID, NameOID

    key = ec.generate_private_key(ec.SECP256R1())
    cert = (
        x509.CertificateBuilder()
        .subject_name(x509.Name([x509.NameAttribute(NameOID.COMMON_NAME, role)]))
        .issuer_name(ca_cert.subject)
        .public_key(key.public_key())
        .serial_number(x509.random_serial_number())
        .not_valid_before(now - datetime.timedelta(minutes=5))
        .not_valid_after(now + datetime.timedelta(days=days))
        .add_extension(x509.SubjectAlternativeName(sans), critical=False)
        .add_extension(
            x509.ExtendedKeyUsage([ExtendedKeyUsageOID.SERVER_AUTH, ExtendedKeyUsageOID.CLIENT_AUTH]),
            critical=False,
        )
        .add_extension(x509.BasicConstraints(ca=False, path_length=None), critical=True)
        .sign(ca_key, hashes.SHA256())
    )
    return cert, key


def _write_router_files(d: Path, router_listen: str) -> list[Path]:
    """Write ``router-acl.json5`` and ``router.json5`` into ``d``; returns their paths."""
    acl_path = d / "router-acl.json5"
    acl_path.write_text(json.dumps({"access_control": acl_config()}, indent=2) + "\n")
    router_path = d / "router.json5"
    router_path.write_text(json.dumps(router_config(d.resolve(), router_listen), indent=2) + "\n")
    return [acl_path, router_path]


def make_certs(
    folder: str | os.PathLike[str],
    *,
    roles: Sequence[str] = ROLES,
    hosts: Sequence[str] = ("localhost", "127.0.0.1", "router"),
    days: int = 365,
    force: bool = False,
    ca_dir: str | os.PathLike[str] | None = None,
    group_readable: bool = False,
    router_listen: str = "tls/0.0.0.0:7447",
) -> list[Path]:
    """Make (or complete) the CA and role certificates in ``folder``; returns the files written.

    An existing CA (``ca.pem`` + ``ca.key`` in ``ca_dir``, default ``folder``) is reused, so new
    roles join the same bus; an existing role certificate is kept unless ``force``. With a
    separate ``ca_dir`` the CA's key never enters ``folder`` (compose shares ``folder`` with every
    container, but not the key that could mint certificates). Every certificate names ``hosts``
    as subject alternative names (DNS names and IP addresses), so the router's verifies for any
    of them. Keys are ECDSA P-256, mode 0600 (0640 with ``group_readable``: containers of one
    group); the folder is made with mode 0700 (0750). Also written: ``router-acl.json5`` (the
    access-control block) and ``router.json5``, a whole router configuration (listen on
    ``router_listen`` with mTLS, the access-control list, no scouting, no plugins) for the
    official ``eclipse/zenoh`` image (``-c router.json5``), with this folder's absolute paths.
    """
    from cryptography.hazmat.primitives import serialization

    d = Path(folder)
    folder_mode, key_mode = (0o750, 0o640) if group_readable else (0o700, 0o600)
    d.mkdir(mode=folder_mode, parents=True, exist_ok=True)
    ca = Path(ca_dir) if ca_dir is not None else d
    ca.mkdir(mode=0o700, parents=True, exist_ok=True)
    now = datetime.datetime.now(datetime.UTC)
    ca_cert, ca_key, written, new_ca = _load_or_make_ca(ca, d, force, now)
    force = force or new_ca  # certificates of an old CA would not verify
    sans = _subject_alt_names(hosts)
    for role in roles:
        cert_path, key_path = d / f"{role}.pem", d / f"{role}.key"
        if cert_path.is_file() and key_path.is_file() and not force:
            continue
        cert, key = _role_cert(role, ca_cert, ca_key, sans, now, days)
        _write_private(key_path, _key_bytes(key), key_mode)
        cert_path.write_bytes(cert.public_bytes(serialization.Encoding.PEM))
        written += [key_path, cert_path]
    written += _write_router_files(d, router_listen)
    return written


def router_config(folder: str | os.PathLike[str], listen: str = "tls/0.0.0.0:7447") -> dict[str, Any]:
    """A whole zenoh router configuration for the secured bus (see :func:`make_certs`)."""
    return {
        "mode": "router",
        "listen": {"endpoints": [listen]},
        "scouting": {"multicast": {"enabled": False}},
        "transport": {"link": {"tls": tls_router_config(folder)}},
        "access_control": acl_config(),
    }
