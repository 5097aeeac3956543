r"""Atomic file writes and the one safetensors checkpoint layout every DGP model uses.

A checkpoint is one safetensors file (loading never unpickles) whose string metadata holds

* ``format`` / ``format_version``: what the file is (e.g. ``"dgp.goal_flow"`` / ``"1"``),
* ``config``: the model's configuration as JSON (``sort_keys=True``),
* ``model_version``: ``"<prefix>-<h>"`` where ``h`` is the first 12 hex digits of

  .. math::
      \mathrm{SHA256}\big(\mathrm{json}(config) \,\Vert\, \Vert_{n \in sorted(names)}
      n | dtype_n | shape_n | bytes_n\big)

  over the stored tensors (their dtype, so a float16 copy has its own version),
* any extra string keys a caller adds (:func:`save_checkpoint`'s ``extra_metadata``, or later
  :func:`add_metadata`), which do not enter the hash.

Files are written atomically: to a temporary file in the target's folder, then ``os.replace``,
so a reader sees the old file or the new one, never a torn one, and a write that raises leaves
no temporary file behind (a ``SIGKILL``-ed process may leave a ``.<name>.<random>.tmp``). The data
is not ``fsync``-ed: this guards against failing or killed processes, not against a power cut.

Nothing heavy is imported here: ``torch`` and ``safetensors`` are imported by the functions that
need them.

Example:
    >>> import tempfile, torch
    >>> from pathlib import Path
    >>> path = Path(tempfile.mkdtemp()) / "m.safetensors"
    >>> v = save_checkpoint(path, {"w": torch.ones(2)}, format="demo", format_version="1",
    ...                     config={"n": 2}, prefix="demo")
    >>> meta = read_checkpoint_metadata(path, format="demo", format_version="1", kind="demo")
    >>> meta["model_version"] == v, meta["config"]
    (True, {'n': 2})
    >>> load_checkpoint_tensors(path, meta, prefix="demo")["w"].tolist()
    [1.0, 1.0]
"""

from __future__ import annotations

import hashlib
import json
import os
import secrets
from collections.abc import Callable, Iterable, Mapping
from pathlib import Path
from typing import TYPE_CHECKING, Any

if TYPE_CHECKING:
    from torch import Tensor, nn

__all__ = [
    "RESERVED_KEYS",
    "atomic_replace",
    "atomic_write_bytes",
    "state_tensors",
    "content_version",
    "save_checkpoint",
    "read_checkpoint_metadata",
    "load_checkpoint_tensors",
    "load_state_into",
    "add_metadata",
]

RESERVED_KEYS = ("format", "format_version", "config", "model_version")
"""Metadata keys :func:`save_checkpoint` writes itself; extra metadata may not replace them."""

_TEMP_SUFFIX = ".tmp"
_MAX_TEMP_TRIES = 100


# ----------------------------------------------------------------------------- atomic writes
def atomic_replace(path: str | os.PathLike[str], writer: Callable[[Path], None]) -> Path:
    """Create ``path`` atomically: ``writer(tmp)`` writes a new temporary file ``tmp`` (named
    ``.<name>.<random>.tmp``, in ``path``'s folder, which is created), then ``os.replace(tmp, path)``.

    If ``writer`` raises (or the process is interrupted in Python), the temporary file is removed
    and any old ``path`` is left untouched. The temporary file is created empty with mode
    ``0o666`` minus the umask (like ``open(path, "w")``; not ``tempfile.mkstemp``'s ``0o600``),
    and ``writer`` may replace or truncate it; the mode is restored if ``writer`` replaced the file
    (safetensors writes ``0o600`` files). Returns ``path`` as a ``Path``.
    """
    target = Path(path)
    target.parent.mkdir(parents=True, exist_ok=True)
    tmp = _create_temp(target)
    mode = tmp.stat().st_mode & 0o777
    try:
        writer(tmp)
        os.chmod(tmp, mode)
        os.replace(tmp, target)
    except BaseException:
        tmp.unlink(missing_ok=True)
        raise
    return target


def atomic_write_bytes(path: str | os.PathLike[str], data: bytes) -> Path:
    """Write ``data`` to ``path`` atomically (see :func:`atomic_replace`); returns ``path``."""
    return atomic_replace(path, lambda tmp: tmp.write_bytes(data))


def _create_temp(target: Path) -> Path:
    """A new empty file ``.<target name>.<8 hex>.tmp`` beside ``target`` (``O_EXCL``: never reused)."""
    for _ in range(_MAX_TEMP_TRIES):
        tmp = target.with_name(f".{target.name}.{secrets.token_hex(4)}{_TEMP_SUFFIX}")
        try:
            fd = os.open(tmp, os.O_WRONLY | os.O_CREAT | os.O_EXCL, 0o666)
        except FileExistsError:
            continue
        os.close(fd)
        return tmp
    raise FileExistsError(f"could not create a temporary file beside {target}")


# ------------------------------------------------------------------------------- hashing
def state_tensors(module: nn.Module, half: bool = False, *, keep: Iterable[str] = ()) -> dict[str, Tensor]:
    """``module.state_dict()`` as detached, contiguous CPU tensors.

    ``half=True`` casts floating-point tensors to float16, except those whose name starts with
    one of the ``keep`` prefixes (e.g. ``("normaliser.",)``); other dtypes are unchanged.
    """
    import torch

    prefixes = tuple(keep)
    out: dict[str, Tensor] = {}
    for name, t in module.state_dict().items():
        t = t.detach().cpu()
        if half and t.is_floating_point() and not name.startswith(prefixes):
            t = t.to(torch.float16)
        out[name] = t.contiguous()
    return out


def content_version(prefix: str, config: Mapping[str, Any], tensors: Mapping[str, Tensor]) -> str:
    """``"<prefix>-<sha256[:12]>"`` over ``json.dumps(config, sort_keys=True)`` and, in name order,
    every tensor's ``"<name>|<dtype>|<shape>|"`` and raw (native-endian) bytes (module docstring)."""
    import torch

    digest = hashlib.sha256(json.dumps(dict(config), sort_keys=True).encode())
    for name in sorted(tensors):
        t = tensors[name].detach().cpu().contiguous()
        digest.update(f"{name}|{t.dtype}|{tuple(t.shape)}|".encode())
        flat = t.reshape(-1)
        digest.update(flat.view(torch.uint8).numpy().tobytes() if flat.numel() else b"")
    return f"{prefix}-{digest.hexdigest()[:12]}"


# ----------------------------------------------------------------------------- checkpoints
def save_checkpoint(
    path: str | os.PathLike[str],
    tensors: Mapping[str, Tensor],
    *,
    format: str,
    format_version: str,
    config: Mapping[str, Any],
    prefix: str,
    extra_metadata: Mapping[str, str] | None = None,
) -> str:
    """Write ``tensors`` (stored with their dtypes) and the metadata of the module docstring to
    ``path`` atomically; returns the ``model_version``.

    ``extra_metadata`` adds string keys outside the hash; ``ValueError`` if one is reserved
    (:data:`RESERVED_KEYS`) or not a string.
    """
    from safetensors.torch import save_file

    extra = _checked_extra(extra_metadata or {}, allow_reserved=None)
    version = content_version(prefix, config, tensors)
    metadata = {
        "format": str(format),
        "format_version": str(format_version),
        "config": json.dumps(dict(config), sort_keys=True),
        "model_version": version,
        **extra,
    }
    data = dict(tensors)
    atomic_replace(path, lambda tmp: save_file(data, str(tmp), metadata=metadata))
    return version


def read_checkpoint_metadata(
    path: str | os.PathLike[str],
    *,
    format: str,
    format_version: str,
    kind: str,
) -> dict[str, Any]:
    """The metadata of a checkpoint without reading its tensors: every key as stored, with
    ``config`` parsed from JSON to a dict.

    ``ValueError`` (``kind`` names the model in the message, e.g. ``"goal-flow"``) if the file
    is not a readable safetensors file, its ``format`` or ``format_version`` differ, or
    ``config`` / ``model_version`` are missing or malformed.
    """
    from safetensors import SafetensorError, safe_open

    try:
        with safe_open(str(path), framework="pt") as f:
            meta: dict[str, Any] = dict(f.metadata() or {})
    except (OSError, SafetensorError) as exc:
        raise ValueError(f"{path}: not a readable safetensors file ({exc})") from exc
    if meta.get("format") != format:
        raise ValueError(f"{path}: not a {kind} checkpoint (format={meta.get('format')!r})")
    if meta.get("format_version") != format_version:
        raise ValueError(f"{path}: unsupported {kind} checkpoint version {meta.get('format_version')!r}")
    try:
        meta["config"] = json.loads(meta["config"])
        meta["model_version"] = str(meta["model_version"])
    except (KeyError, json.JSONDecodeError) as exc:
        raise ValueError(f"{path}: malformed checkpoint metadata ({exc})") from exc
    if not isinstance(meta["config"], dict):
        raise ValueError(f"{path}: malformed checkpoint metadata (config is not a JSON object)")
    return meta


def load_checkpoint_tensors(
    path: str | os.PathLike[str], metadata: Mapping[str, Any], *, prefix: str
) -> dict[str, Tensor]:
    """All tensors of the checkpoint at ``path`` (CPU, stored dtypes), after checking that
    :func:`content_version` of ``metadata["config"]`` (a dict, as from
    :func:`read_checkpoint_metadata`) and the tensors equals ``metadata["model_version"]``.

    ``ValueError`` if the tensors are unreadable or the hash differs (a tampered or corrupted file).
    """
    from safetensors import SafetensorError
    from safetensors.torch import load_file

    try:
        tensors = load_file(str(path), device="cpu")
    except (OSError, SafetensorError) as exc:
        raise ValueError(f"{path}: unreadable checkpoint tensors ({exc})") from exc
    expected = str(metadata["model_version"])
    if content_version(prefix, metadata["config"], tensors) != expected:
        raise ValueError(f"{path}: content hash does not match model_version {expected}")
    return tensors


def load_state_into(module: nn.Module, tensors: Mapping[str, Tensor], *, source: object = "") -> None:
    """``module.load_state_dict`` with each tensor cast to the dtype of the module's own entry.

    ``ValueError`` naming ``source`` (e.g. the path) if the tensor names differ from the state
    dict's (the checkpoint does not fit the module built from its config).
    """
    expected = module.state_dict()
    if set(tensors) != set(expected):
        missing, extra = sorted(set(expected) - set(tensors)), sorted(set(tensors) - set(expected))
        raise ValueError(f"{source}: tensors do not match the config (missing {missing}, unexpected {extra})")
    module.load_state_dict({k: v.to(expected[k].dtype) for k, v in tensors.items()})


def add_metadata(path: str | os.PathLike[str], extra: Mapping[str, str]) -> None:
    """Rewrite the safetensors file at ``path`` atomically with the string keys ``extra`` added to
    (or replacing) its metadata; the tensors, and so the ``model_version`` hash, are unchanged.

    ``ValueError`` if a value is not a string or ``extra`` would change a :data:`RESERVED_KEYS`
    entry (that would break the file's identity or its hash check).
    """
    from safetensors import safe_open
    from safetensors.torch import load_file, save_file

    with safe_open(str(path), framework="pt") as f:
        meta = dict(f.metadata() or {})
    new = _checked_extra(extra, allow_reserved=meta)
    tensors = load_file(str(path), device="cpu")
    metadata = {**meta, **new}
    atomic_replace(path, lambda tmp: save_file(tensors, str(tmp), metadata=metadata))


def _checked_extra(extra: Mapping[str, str], allow_reserved: Mapping[str, str] | None) -> dict[str, str]:
    """``extra`` as a dict of strings; a reserved key is allowed only with its current value in
    ``allow_reserved`` (``None``: never)."""
    out: dict[str, str] = {}
    for key, value in extra.items():
        if not isinstance(key, str) or not isinstance(value, str):
            raise ValueError(f"checkpoint metadata must be str -> str, got {key!r}: {type(value).__name__}")
        if key in RESERVED_KEYS and (allow_reserved is None or allow_reserved.get(key) != value):
            raise ValueError(f"checkpoint metadata key {key!r} is reserved")
        out[key] = value
    return out
