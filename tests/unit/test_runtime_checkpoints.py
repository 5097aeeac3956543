"""services.runtime.checkpoints: atomic writes, the content hash, checkpoint round trips."""

from __future__ import annotations

import json
import os
import stat
from pathlib import Path

import pytest
import torch
from safetensors import safe_open
from safetensors.torch import load_file, save_file
from torch import nn

from services.runtime.checkpoints import (
    add_metadata,
    atomic_replace,
    atomic_write_bytes,
    content_version,
    load_checkpoint_tensors,
    load_state_into,
    read_checkpoint_metadata,
    save_checkpoint,
    state_tensors,
)

FMT = {"format": "dgp.test", "format_version": "3"}
CONFIG = {"width": 4, "name": "tiny", "sizes": [2, 3]}


class _Net(nn.Module):
    """Float weights, a kept float buffer, an int64 0-d buffer (BatchNorm) and a bool mask."""

    def __init__(self) -> None:
        super().__init__()
        self.lin = nn.Linear(4, 3)
        self.bn = nn.BatchNorm1d(3)
        self.norm = nn.Module()
        self.norm.register_buffer("mean", torch.tensor([0.1, 0.2, 0.3], dtype=torch.float32))
        self.register_buffer("mask", torch.tensor([True, False, True]))


def _net(seed: int = 0) -> _Net:
    torch.manual_seed(seed)
    net = _Net()
    with torch.no_grad():
        net.bn.running_mean.uniform_(-1.0, 1.0)
        net.bn.num_batches_tracked.fill_(7)
    return net


def _save(path: Path, net: nn.Module, **kw) -> str:
    return save_checkpoint(path, state_tensors(net), **FMT, config=CONFIG, prefix="test", **kw)


def _read(path: Path) -> dict:
    return read_checkpoint_metadata(path, **FMT, kind="test-model")


# ----------------------------------------------------------------------------- atomic writes
def test_failing_writer_leaves_old_file_and_no_temp_files(tmp_path) -> None:
    target = tmp_path / "data.bin"
    atomic_write_bytes(target, b"old contents")

    def broken(tmp: Path) -> None:
        tmp.write_bytes(b"half a new fi")
        raise RuntimeError("disk on fire")

    with pytest.raises(RuntimeError, match="disk on fire"):
        atomic_replace(target, broken)
    assert target.read_bytes() == b"old contents"
    assert sorted(p.name for p in tmp_path.iterdir()) == ["data.bin"]


def test_atomic_write_creates_folders_replaces_and_respects_umask(tmp_path) -> None:
    target = tmp_path / "a" / "b" / "x.json"
    old_umask = os.umask(0o027)
    try:
        assert atomic_write_bytes(target, b"1") == target
        atomic_write_bytes(target, b"22")
    finally:
        os.umask(old_umask)
    assert target.read_bytes() == b"22"
    assert stat.S_IMODE(target.stat().st_mode) == 0o640  # not mkstemp's 0o600
    assert list(target.parent.iterdir()) == [target]


def test_saved_checkpoints_get_the_umask_mode_not_safetensors_0600(tmp_path) -> None:
    path = tmp_path / "m.safetensors"
    old_umask = os.umask(0o022)
    try:
        _save(path, _net())
    finally:
        os.umask(old_umask)
    assert stat.S_IMODE(path.stat().st_mode) == 0o644


def test_failed_checkpoint_save_keeps_the_previous_checkpoint(tmp_path) -> None:
    path = tmp_path / "m.safetensors"
    version = _save(path, _net())
    with pytest.raises(ValueError, match="non contiguous"):  # safetensors fails mid-write
        save_checkpoint(path, {"w": torch.zeros(3, 4).t()}, **FMT, config=CONFIG, prefix="test")
    assert _read(path)["model_version"] == version
    assert sorted(p.name for p in tmp_path.iterdir()) == ["m.safetensors"]


# ------------------------------------------------------------------------------- the hash
def test_content_version_is_pinned_and_sensitive_to_every_part() -> None:
    tensors = {"b": torch.arange(6, dtype=torch.float32).reshape(2, 3), "a": torch.tensor(3)}
    # Pinned: changing the hashing scheme silently changes every model's version.
    v = content_version("p", {"k": 1, "j": [1, 2]}, tensors)
    assert v == "p-d1ef2caddf1c"
    assert content_version("p", {"j": [1, 2], "k": 1}, dict(reversed(tensors.items()))) == v
    variants = [
        content_version("q", {"k": 1, "j": [1, 2]}, tensors),
        content_version("p", {"k": 2, "j": [1, 2]}, tensors),
        content_version("p", {"k": 1, "j": [1, 2]}, {**tensors, "b": tensors["b"].reshape(3, 2)}),
        content_version("p", {"k": 1, "j": [1, 2]}, {**tensors, "b": tensors["b"].double()}),
        content_version("p", {"k": 1, "j": [1, 2]}, {"c": tensors["b"], "a": tensors["a"]}),
        content_version("p", {"k": 1, "j": [1, 2]}, {**tensors, "b": tensors["b"] + 1e-6}),
        content_version("p", {"k": 1, "j": [1, 2]}, {"b": tensors["b"]}),
    ]
    assert len({v, *variants}) == len(variants) + 1
    assert content_version("p", {}, {"b": tensors["b"].t()}) == content_version(
        "p", {}, {"b": tensors["b"].t().contiguous()}
    )


def test_state_tensors_are_detached_contiguous_cpu_and_half_respects_keep() -> None:
    net = _net()
    full = state_tensors(net)
    assert set(full) == set(net.state_dict())
    assert all(t.is_contiguous() and t.device.type == "cpu" and not t.requires_grad for t in full.values())
    half = state_tensors(net, True, keep=("norm.",))
    assert half["lin.weight"].dtype == torch.float16 and half["bn.running_var"].dtype == torch.float16
    assert half["norm.mean"].dtype == torch.float32
    assert half["mask"].dtype == torch.bool and half["bn.num_batches_tracked"].dtype == torch.int64


# ----------------------------------------------------------------------------- round trips
def test_round_trip_restores_metadata_tensors_and_version(tmp_path) -> None:
    net, path = _net(1), tmp_path / "sub" / "m.safetensors"
    version = _save(path, net, extra_metadata={"weights_dtype": "float32"})
    assert version == content_version("test", CONFIG, state_tensors(net)) and version.startswith("test-")
    meta = _read(path)
    assert meta == {**FMT, "config": CONFIG, "model_version": version, "weights_dtype": "float32"}
    tensors = load_checkpoint_tensors(path, meta, prefix="test")
    other = _net(2)
    load_state_into(other, tensors, source=path)
    for name, t in net.state_dict().items():
        assert torch.equal(other.state_dict()[name], t), name
    assert list(path.parent.iterdir()) == [path]


def test_half_storage_is_smaller_has_its_own_version_and_loads_as_float32(tmp_path) -> None:
    torch.manual_seed(3)
    net = nn.Sequential(nn.Linear(64, 64), nn.Linear(64, 8))
    full_path, half_path = tmp_path / "f.safetensors", tmp_path / "h.safetensors"
    v_full = save_checkpoint(full_path, state_tensors(net), **FMT, config=CONFIG, prefix="t")
    v_half = save_checkpoint(half_path, state_tensors(net, True), **FMT, config=CONFIG, prefix="t")
    assert v_full != v_half
    assert half_path.stat().st_size < 0.6 * full_path.stat().st_size
    tensors = load_checkpoint_tensors(half_path, _read(half_path), prefix="t")
    assert tensors["0.weight"].dtype == torch.float16
    back = nn.Sequential(nn.Linear(64, 64), nn.Linear(64, 8))
    load_state_into(back, tensors)
    assert back[0].weight.dtype == torch.float32
    torch.testing.assert_close(back[0].weight, net[0].weight, atol=1e-3, rtol=1e-3)
    assert not torch.equal(back[0].weight, net[0].weight)  # really went through float16


# ------------------------------------------------------------------------------ rejection
def test_tampered_tensors_or_config_fail_the_hash_check(tmp_path) -> None:
    path = tmp_path / "m.safetensors"
    _save(path, _net())
    raw = {k: v for k, v in _read(path).items() if k != "config"} | {"config": json.dumps(CONFIG)}
    tensors = load_file(str(path))
    tensors["lin.bias"] = tensors["lin.bias"].clone()
    tensors["lin.bias"][0] += 1e-3
    bad = tmp_path / "tensors.safetensors"
    save_file(tensors, str(bad), metadata=raw)
    with pytest.raises(ValueError, match="content hash does not match"):
        load_checkpoint_tensors(bad, _read(bad), prefix="test")
    bad_config = tmp_path / "config.safetensors"
    save_file(
        load_file(str(path)), str(bad_config), metadata=raw | {"config": json.dumps({**CONFIG, "width": 5})}
    )
    with pytest.raises(ValueError, match="content hash does not match"):
        load_checkpoint_tensors(bad_config, _read(bad_config), prefix="test")
    with pytest.raises(ValueError, match="content hash does not match"):
        load_checkpoint_tensors(path, _read(path), prefix="other")


def test_foreign_or_broken_files_are_rejected_with_clear_messages(tmp_path) -> None:
    path = tmp_path / "m.safetensors"
    _save(path, _net())
    with pytest.raises(ValueError, match="not a test-model checkpoint"):
        read_checkpoint_metadata(path, format="dgp.other", format_version="3", kind="test-model")
    with pytest.raises(ValueError, match="unsupported test-model checkpoint version '3'"):
        read_checkpoint_metadata(path, format="dgp.test", format_version="4", kind="test-model")
    junk = tmp_path / "junk.safetensors"
    junk.write_bytes(b"\x80\x04 not safetensors")
    with pytest.raises(ValueError, match="not a readable safetensors file"):
        _read(junk)
    no_config = tmp_path / "no_config.safetensors"
    save_file({"x": torch.zeros(1)}, str(no_config), metadata={**FMT, "model_version": "test-0"})
    with pytest.raises(ValueError, match="malformed checkpoint metadata"):
        _read(no_config)
    with pytest.raises(ValueError, match=r"tensors do not match the config \(missing \['mask'\]"):
        tensors = state_tensors(_net())
        del tensors["mask"]
        load_state_into(_net(), tensors, source=path)
    with pytest.raises(ValueError, match="reserved"):
        _save(tmp_path / "x.safetensors", _net(), extra_metadata={"model_version": "forged"})
    assert not (tmp_path / "x.safetensors").exists()


# ---------------------------------------------------------------------------- add_metadata
def test_add_metadata_keeps_tensors_and_hash(tmp_path) -> None:
    path = tmp_path / "m.safetensors"
    version = _save(path, _net(), extra_metadata={"weights_dtype": "float32"})
    before = load_file(str(path))
    add_metadata(path, {"horizon_steps": "40", "weights_dtype": "float16", "model_version": version})
    meta = _read(path)
    assert meta["horizon_steps"] == "40" and meta["weights_dtype"] == "float16"
    assert meta["model_version"] == version and meta["config"] == CONFIG
    after = load_checkpoint_tensors(path, meta, prefix="test")  # hash still verifies
    assert set(after) == set(before)
    assert all(after[k].dtype == before[k].dtype and torch.equal(after[k], before[k]) for k in before)
    assert list(tmp_path.iterdir()) == [path]


def test_add_metadata_refuses_reserved_or_non_string_values_and_leaves_the_file(tmp_path) -> None:
    path = tmp_path / "m.safetensors"
    _save(path, _net())
    original = path.read_bytes()
    with pytest.raises(ValueError, match="'config' is reserved"):
        add_metadata(path, {"config": "{}"})
    with pytest.raises(ValueError, match="str -> str"):
        add_metadata(path, {"horizon_steps": 40})  # type: ignore[dict-item]
    assert path.read_bytes() == original
    with safe_open(str(path), framework="pt") as f:
        assert "horizon_steps" not in (f.metadata() or {})
    assert list(tmp_path.iterdir()) == [path]
