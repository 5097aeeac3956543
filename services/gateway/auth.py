"""The gateway's API key: on by default, generated and kept in a file when none is given.

Rule (:func:`resolve_api_key`):

* ``auth = "none"``: no key; every client that reaches the port may query (say so in the log).
* ``auth = "api-key"`` (the default) and ``api_key`` set (``DGP_GATEWAY_API_KEY``): that key.
* ``auth = "api-key"`` and no ``api_key``: the key in ``api_key_file``
  (``$XDG_CONFIG_HOME/dgp/gateway-api-key``, else ``~/.config/dgp/gateway-api-key``); when the
  file does not exist, a new random key (``secrets.token_urlsafe(32)``, 256 bits) is written
  there with mode 0600 in a 0700 folder. ``dgp predict-goals`` reads the same file
  (:mod:`services.runtime.api_key_file`), so a local user needs no setup, and other local users
  cannot read it.

The key guards ``/v1/*`` and, unless ``metrics_public``, ``/metrics``. Keys are compared in
constant time (``hmac.compare_digest``).
"""

from __future__ import annotations

import logging
import os
import secrets
from pathlib import Path

from services.runtime.api_key_file import read_api_key_file

__all__ = ["resolve_api_key"]

log = logging.getLogger("dgp.gateway")


def _write_new_key(path: Path) -> str:
    key = secrets.token_urlsafe(32)
    path.parent.mkdir(mode=0o700, parents=True, exist_ok=True)
    fd = os.open(path, os.O_WRONLY | os.O_CREAT | os.O_EXCL, 0o600)
    with os.fdopen(fd, "w", encoding="utf-8") as f:
        f.write(key + "\n")
    return key


def resolve_api_key(auth: str, api_key: str | None, api_key_file: str | os.PathLike[str]) -> str | None:
    """The key the gateway requires (module docstring), ``None`` for ``auth = "none"``.

    Raises:
        ValueError: ``auth`` is neither ``"api-key"`` nor ``"none"``.
        OSError: the key file can neither be read nor created (a clear message names it).
    """
    if auth == "none":
        log.warning("gateway: API key OFF (auth=none): any client that reaches the port may query")
        return None
    if auth != "api-key":
        raise ValueError(f"auth must be 'api-key' or 'none', got {auth!r}")
    if api_key:
        return api_key
    path = Path(api_key_file)
    try:
        key = read_api_key_file(path)
        if key is None:
            try:
                key = _write_new_key(path)
            except FileExistsError:  # another gateway wrote it just now
                key = read_api_key_file(path)
                if key is None:
                    raise OSError(f"{path} exists but holds no key") from None
            else:
                log.warning("gateway: generated an API key in %s (mode 0600)", path)
    except OSError as exc:
        raise OSError(
            f"cannot read or create the API key file {path}: {exc}; set DGP_GATEWAY_API_KEY, or "
            "DGP_GATEWAY_API_KEY_FILE to a writable path (DGP_GATEWAY_AUTH=none turns the key off)"
        ) from exc
    log.info("gateway: API key from %s", path)
    return key
