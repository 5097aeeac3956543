"""Where the gateway's API key lives on this machine, for the gateway and its local clients.

The gateway (``services.gateway.auth``) writes a new key to :func:`default_api_key_path` when it
needs one and none is given; ``dgp predict-goals`` and ``dgp drill`` read the same file, so a
local user needs no setup. The path is ``$XDG_CONFIG_HOME/dgp/gateway-api-key``, else
``~/.config/dgp/gateway-api-key``.

Example:
    >>> default_api_key_path().parts[-2:]
    ('dgp', 'gateway-api-key')
"""

from __future__ import annotations

import os
from pathlib import Path

__all__ = ["API_KEY_FILE_NAME", "default_api_key_path", "read_api_key_file"]

API_KEY_FILE_NAME = "gateway-api-key"
"""The key file's name, in the ``dgp`` folder of the user's configuration folder."""


def default_api_key_path() -> Path:
    """``$XDG_CONFIG_HOME/dgp/gateway-api-key`` (``~/.config`` when unset)."""
    base = os.environ.get("XDG_CONFIG_HOME") or str(Path.home() / ".config")
    return Path(base) / "dgp" / API_KEY_FILE_NAME


def read_api_key_file(path: str | os.PathLike[str]) -> str | None:
    """The key stored in ``path`` (stripped), ``None`` when the file is missing or empty."""
    try:
        text = Path(path).read_text(encoding="utf-8").strip()
    except FileNotFoundError:
        return None
    return text or None
