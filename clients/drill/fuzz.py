"""Decoder fuzzing: every decoder that takes bytes off the wire, fed thousands of generated
inputs (hypothesis), must answer each with a value or a ``DecodeError``, nothing else, and
quickly.

Inputs per decoder, drawn evenly by hypothesis from three kinds:

* random bytes (up to 4 KiB);
* a valid message (:mod:`clients.drill.samples`) with bytes overwritten, inserted or cut off;
* a valid message with one scalar field anywhere in it (nested and repeated included) set to
  an extreme value (NaN, +-inf, +-1e300, huge or negative integers, long or odd strings).

The claim: no exception other than :class:`services.runtime.codec.DecodeError`, and no input
takes longer than ``max_input_s`` to decode (an input over it is timed twice more and its fastest
time counts: a slow decoder is slow every time, a pause of the machine is not).
"""

from __future__ import annotations

import contextlib
import time
from typing import Any

from clients.drill.report import DrillReport

__all__ = ["run_fuzz"]

_EXTREME_FLOATS = (float("nan"), float("inf"), -float("inf"), 1e300, -1e300, 0.0, -0.0, 5e-324)
_EXTREME_INTS = (0, 1, -1, 2**31 - 1, -(2**31), 2**63 - 1, -(2**63), 2**32 - 1, 2**64 - 1)
_ODD_STRINGS = ("", "a" * 10_000, "../../etc", "é\u202e", "*", "dgp/v1/**", "\x00")


def _scalar_paths(msg: Any, prefix: tuple = ()) -> list[tuple]:
    """Every settable scalar in ``msg``: tuples of (field name | index) steps."""
    paths: list[tuple] = []
    for field, value in msg.ListFields():
        if field.message_type is not None:
            items = list(value) if field.is_repeated else [value]
            for i, item in enumerate(items):
                step = (field.name, i) if field.is_repeated else (field.name,)
                paths += _scalar_paths(item, prefix + step)
        elif field.is_repeated:
            paths += [(*prefix, field.name, i) for i in range(min(len(value), 8))]
        else:
            paths.append((*prefix, field.name))
    return paths


def _set_scalar(msg: Any, path: tuple, choose: Any) -> None:
    """Set the scalar at ``path`` in ``msg`` to a value ``choose(candidates)`` picks for its type."""
    target, steps = msg, list(path)
    while len(steps) > 2 or (len(steps) == 2 and not isinstance(steps[1], int)):
        name = steps.pop(0)
        if steps and isinstance(steps[0], int):
            target = getattr(target, name)[steps.pop(0)]
        else:
            target = getattr(target, name)
    name = steps[0]
    index = steps[1] if len(steps) > 1 else None
    field = target.DESCRIPTOR.fields_by_name[name]
    t = field.type
    if t in (field.TYPE_DOUBLE, field.TYPE_FLOAT):
        value: Any = choose(_EXTREME_FLOATS)
    elif t == field.TYPE_BOOL:
        value = choose((True, False))
    elif t == field.TYPE_STRING:
        value = choose(_ODD_STRINGS)
    elif t == field.TYPE_BYTES:
        value = choose((b"", b"\x89PNG\r\n\x1a\n" + b"\x00" * 64, b"\xff" * 4096))
    elif t == field.TYPE_ENUM:
        value = choose((0, 1, 2, 99, -1))
    else:
        lo = (
            0 if t in (field.TYPE_UINT32, field.TYPE_UINT64, field.TYPE_FIXED32, field.TYPE_FIXED64) else None
        )
        bits = (
            32
            if t
            in (
                field.TYPE_INT32,
                field.TYPE_UINT32,
                field.TYPE_SINT32,
                field.TYPE_FIXED32,
                field.TYPE_SFIXED32,
            )
            else 64
        )
        cands = [v for v in _EXTREME_INTS if (lo is None or v >= 0) and abs(v) < 2**bits]
        cands = [v for v in cands if lo is not None or v < 2 ** (bits - 1)]
        value = choose(tuple(cands))
    try:
        if index is None:
            setattr(target, name, value)
        else:
            getattr(target, name)[index] = value
    except (ValueError, TypeError):  # the protobuf runtime refuses it: not a wire input
        pass


def _time_decode(decode: Any, payload: bytes) -> float:
    """Seconds one decode of ``payload`` takes (whatever it raises)."""
    t0 = time.perf_counter()
    with contextlib.suppress(Exception):
        decode(payload)
    return time.perf_counter() - t0


def run_fuzz(inputs_per_decoder: int = 5000, *, max_input_s: float = 0.5, seed: int = 0) -> DrillReport:
    """Fuzz every payload decoder with ``inputs_per_decoder`` inputs (module docstring)."""
    from clients.drill.samples import PAYLOAD_DECODERS, valid_messages

    report = DrillReport("fuzz")
    seeds = valid_messages()
    for name, decode in PAYLOAD_DECODERS().items():
        report.figures[name] = fuzz_one(
            name, decode, seeds[name], inputs_per_decoder, max_input_s, seed, report
        )
    return report


def _payloads(base: Any) -> Any:
    """The hypothesis strategy of inputs for a decoder whose valid message is ``base``."""
    from hypothesis import strategies as st

    raw = base.SerializeToString()
    paths = _scalar_paths(base)

    def mutate_bytes(edits: list[tuple[int, int, int]], cut: int) -> bytes:
        out = bytearray(raw)
        for kind, pos, byte in edits:
            pos %= max(len(out), 1)
            if kind == 0 and out:
                out[pos] = byte
            elif kind == 1:
                out.insert(pos, byte)
            elif out:
                del out[pos]
        return bytes(out[: max(0, len(out) - cut)])

    @st.composite
    def field_mutations(draw: Any) -> bytes:
        msg = type(base)()
        msg.CopyFrom(base)
        for _ in range(draw(st.integers(1, 3))):
            _set_scalar(msg, draw(st.sampled_from(paths)), lambda options: draw(st.sampled_from(options)))
        return msg.SerializeToString()

    edit = st.tuples(st.integers(0, 2), st.integers(0, 2**20), st.integers(0, 255))
    return st.one_of(
        st.binary(max_size=4096),
        st.builds(mutate_bytes, st.lists(edit, max_size=8), st.integers(0, 64)),
        field_mutations(),
    )


def fuzz_one(
    name: str,
    decode: Any,
    base: Any,
    inputs_per_decoder: int,
    max_input_s: float,
    seed: int,
    report: DrillReport,
) -> dict[str, Any]:
    """Fuzz one decoder; adds its lines and claims to ``report``; returns its figures."""
    from hypothesis import HealthCheck, Phase, given, settings
    from hypothesis import seed as hypothesis_seed

    from services.runtime.codec import DecodeError

    counts = {"inputs": 0, "decode_errors": 0, "accepted": 0}
    failures: list[str] = []
    slowest = [0.0]

    @hypothesis_seed(seed)
    @settings(
        max_examples=inputs_per_decoder,
        database=None,
        deadline=None,
        phases=[Phase.generate],
        suppress_health_check=list(HealthCheck),
    )
    @given(payload=_payloads(base))
    def check(payload: bytes) -> None:
        counts["inputs"] += 1
        t0 = time.perf_counter()
        try:
            decode(payload)
            counts["accepted"] += 1
        except DecodeError:
            counts["decode_errors"] += 1
        except Exception as exc:  # what the claim is about
            if len(failures) < 5:
                failures.append(f"{type(exc).__name__}: {exc} (input {payload[:40].hex()}...)")
        took = time.perf_counter() - t0
        if took > max_input_s:  # slow every time, or a pause of the machine's (GC, a preempted core)?
            took = min(took, *(_time_decode(decode, payload) for _ in range(2)))
        slowest[0] = max(slowest[0], took)

    t_start = time.perf_counter()
    check()
    wall = time.perf_counter() - t_start
    report.tried.append(
        f"{name}: {counts['inputs']} inputs ({counts['decode_errors']} DecodeError, "
        f"{counts['accepted']} accepted) in {wall:.1f} s"
    )
    report.check(
        f"{name}: {counts['inputs']} inputs, each a value or a DecodeError",
        not failures and counts["inputs"] >= inputs_per_decoder,
        "; ".join(failures)
        if failures
        else f"{counts['decode_errors']} refused, {counts['accepted']} accepted",
    )
    report.check(
        f"{name}: every input decoded within {max_input_s * 1000:.0f} ms",
        slowest[0] <= max_input_s,
        f"slowest {slowest[0] * 1000:.1f} ms",
    )
    return {**counts, "slowest_input_s": round(slowest[0], 4), "wall_s": round(wall, 2)}
