"""The latest-only service loop with a fake transport and a trivial compute."""

from __future__ import annotations

import time

import numpy as np
import pytest

from protos.dgp.v1 import error_pb2
from services.core.types import NormalisedControl
from services.runtime import codec
from services.runtime.loop import ServiceLoop, ServiceSpec
from services.runtime.metrics import ServiceMetrics
from services.runtime.topics import CONTROL, ERROR, GOALS, PLAN, RPC
from tests.unit.loop_helpers import Recorder, goals_payload, make_loop


def test_output_answers_the_input_sequence_with_stage_timings():
    loop, rec, metrics, _ = make_loop()
    loop.offer(GOALS.key("ego-1"), goals_payload(sequence=42, k=4))
    assert loop.process_once()
    [(key, payload)] = rec.on("control")
    assert key == CONTROL.key("ego-1")
    out = codec.decode_control(payload)
    assert out.header.sequence == 42 and out.header.episode_id == "ep-1"
    assert out.control.throttle == pytest.approx(0.4)
    stages = [t.stage for t in out.header.timings]
    assert stages == ["mpc/transport", "mpc/queue", "mpc/decode", "mpc/compute", "mpc/encode"]
    assert all(t.duration_ms >= 0 for t in out.header.timings)
    assert out.header.send_time_unix_s >= out.header.timings[-1].start_unix_s
    assert metrics.value("dgp_messages_processed_total", source="stream") == 1
    assert not loop.process_once()


def test_latest_only_keeps_the_newest_sample_per_vehicle_and_counts_drops():
    loop, rec, metrics, seen = make_loop()
    for seq in range(3):
        loop.offer(GOALS.key("ego-1"), goals_payload("ego-1", seq))
    loop.offer(GOALS.key("ego-2"), goals_payload("ego-2", 7))
    loop.offer(GOALS.key("ego-1"), goals_payload("ego-1", 3))
    assert loop.pending() == 2
    while loop.process_once():
        pass
    assert seen == [3, 7]  # ego-1 first: it became pending first
    assert [k for k, _ in rec.on("control")] == [CONTROL.key("ego-1"), CONTROL.key("ego-2")]
    assert metrics.value("dgp_messages_dropped_total", source="stream") == 3
    assert metrics.value("dgp_messages_received_total", source="stream") == 5


def test_malformed_payload_becomes_an_error_report_and_the_loop_goes_on():
    loop, rec, metrics, _ = make_loop()
    loop.offer(GOALS.key("ego-1"), b"\xff\x00garbage")
    loop.process_once()
    [(key, payload)] = rec.on("error/mpc")
    assert key == ERROR("mpc").key("ego-1")
    err = codec.decode_error(payload)
    assert err.code == error_pb2.Error.CODE_MALFORMED
    assert err.service == "mpc" and err.key_expr == GOALS.key("ego-1")
    assert err.header.vehicle_id == "ego-1" and "GoalSet" in err.message
    loop.offer(GOALS.key("ego-1"), goals_payload(sequence=5))
    loop.process_once()
    assert codec.decode_control(rec.on("control")[0][1]).header.sequence == 5
    assert metrics.value("dgp_errors_total", code="malformed") == 1


def test_out_of_contract_input_is_an_invalid_argument_error():
    loop, rec, _, _ = make_loop()
    msg = codec.parse(codec.goals_pb2.GoalSet, goals_payload(sequence=9))
    msg.goals[1].s_m = float("nan")
    loop.offer(GOALS.key("ego-1"), msg.SerializeToString())
    loop.process_once()
    err = codec.decode_error(rec.on("error/mpc")[0][1])
    assert err.code == error_pb2.Error.CODE_INVALID_ARGUMENT
    assert "goals[1].s_m" in err.message
    assert not rec.on("control")


def test_header_vehicle_must_match_the_key():
    loop, rec, _, _ = make_loop()
    loop.offer(GOALS.key("ego-1"), goals_payload(vehicle="ego-2"))
    loop.process_once()
    err = codec.decode_error(rec.on("error/mpc")[0][1])
    assert err.code == error_pb2.Error.CODE_INVALID_ARGUMENT and "ego-2" in err.message
    assert not rec.on("control")


def test_compute_failure_is_reported_with_the_input_header():
    def boom(inp):
        raise ZeroDivisionError("solver exploded")

    loop, rec, metrics, _ = make_loop(compute=boom)
    loop.offer(GOALS.key("ego-1"), goals_payload(sequence=11))
    loop.process_once()
    err = codec.decode_error(rec.on("error/mpc")[0][1])
    assert err.code == error_pb2.Error.CODE_INTERNAL
    assert err.header.sequence == 11 and "ZeroDivisionError: solver exploded" in err.message
    assert metrics.value("dgp_errors_total", code="internal") == 1


def test_query_replies_without_publishing_and_errors_reply_err():
    loop, rec, _, _ = make_loop()
    answers: list[tuple[str, bytes]] = []
    finished: list[int] = []

    def submit(payload: bytes) -> None:
        loop.offer_query(
            payload,
            reply=lambda b: answers.append(("ok", b)),
            reply_err=lambda b: answers.append(("err", b)),
            finish=lambda: finished.append(1),
        )

    submit(goals_payload(sequence=3, k=2))
    submit(b"not a goal set")
    while loop.process_once():
        pass
    assert [kind for kind, _ in answers] == ["ok", "err"]
    assert codec.decode_control(answers[0][1]).header.sequence == 3
    err = codec.decode_error(answers[1][1])
    assert err.code == error_pb2.Error.CODE_MALFORMED and err.key_expr == RPC("mpc").key
    assert len(finished) == 2
    assert not rec.on("control") and not rec.on("error/mpc")  # vehicle unknown: reply only


def test_full_query_queue_is_refused_as_overloaded():
    loop, _, metrics, _ = make_loop(max_queries=1)
    answers: list[tuple[str, bytes]] = []
    for _ in range(2):
        loop.offer_query(
            goals_payload(),
            reply=lambda b: answers.append(("ok", b)),
            reply_err=lambda b: answers.append(("err", b)),
        )
    assert [kind for kind, _ in answers] == ["err"]
    assert codec.decode_error(answers[0][1]).code == error_pb2.Error.CODE_OVERLOADED
    loop.process_once()
    assert [kind for kind, _ in answers] == ["err", "ok"]
    assert metrics.value("dgp_messages_dropped_total", source="rpc") == 1


def test_worker_thread_serves_until_stopped():
    loop, rec, _, _ = make_loop()
    loop.start()
    try:
        loop.offer(GOALS.key("ego-1"), goals_payload(sequence=1))
        assert rec.event.wait(5.0)
    finally:
        t0 = time.monotonic()
        loop.stop()
        assert time.monotonic() - t0 < 2.0
    assert codec.decode_control(rec.on("control")[0][1]).header.sequence == 1


def test_spec_with_several_outputs_needs_a_reply_builder():
    with pytest.raises(ValueError, match="reply builder"):
        ServiceSpec(
            name="x",
            input=GOALS,
            outputs=(CONTROL, GOALS),
            decode=codec.decode_goal_set,
            compute=len,
            encode=lambda i, o: {},
        )


def make_batch_loop(fail_on: int | None = None, max_batch: int = 8):
    """A batching service: ``compute_batch`` answers each goal set like ``compute`` and records
    the batches it got; ``fail_on`` makes any batch (and ``compute``) with that sequence raise."""
    batches: list[list[int]] = []
    alone: list[int] = []

    def compute(inp: codec.GoalSetMessage) -> int:
        alone.append(inp.header.sequence)
        if inp.header.sequence == fail_on:
            raise ValueError("bad goal set")
        return len(inp.goals)

    def compute_batch(inps) -> list[int]:
        batches.append([i.header.sequence for i in inps])
        if any(i.header.sequence == fail_on for i in inps):
            raise ValueError("bad goal set in the batch")
        return [len(i.goals) for i in inps]

    spec = ServiceSpec(
        name="mpc",
        input=GOALS,
        outputs=(CONTROL,),
        decode=codec.decode_goal_set,
        compute=compute,
        encode=lambda inp, k: {
            CONTROL: codec.encode_control(inp.header, NormalisedControl(k / 10, 0.0, 0.0))
        },
        compute_batch=compute_batch,
        max_batch=max_batch,
    )
    recorder = Recorder()
    return ServiceLoop(spec, recorder, ServiceMetrics("mpc")), recorder, batches, alone


def test_pending_vehicles_are_computed_in_one_batch_each_with_its_own_output():
    loop, rec, batches, alone = make_batch_loop(max_batch=3)
    for i in range(4):
        loop.offer(GOALS.key(f"ego-{i}"), goals_payload(f"ego-{i}", sequence=10 + i, k=i + 1))
    assert loop.process_once() and batches == [[10, 11, 12]] and alone == []
    assert loop.process_once() and batches == [[10, 11, 12]] and alone == [13]  # one left: compute
    controls = {k: codec.decode_control(p) for k, p in rec.on("control")}
    assert set(controls) == {CONTROL.key(f"ego-{i}") for i in range(4)}
    for i in range(4):
        out = controls[CONTROL.key(f"ego-{i}")]
        assert out.header.vehicle_id == f"ego-{i}" and out.header.sequence == 10 + i
        assert out.control.throttle == pytest.approx((i + 1) / 10)  # its own result, not a neighbour's
        assert [t.stage for t in out.header.timings][-2:] == ["mpc/compute", "mpc/encode"]


def test_a_bad_input_in_a_batch_costs_only_its_own_vehicle():
    loop, rec, batches, alone = make_batch_loop(fail_on=21)
    loop.offer(GOALS.key("ego-0"), goals_payload("ego-0", sequence=20))
    loop.offer(GOALS.key("ego-1"), goals_payload("ego-1", sequence=21))
    loop.offer(GOALS.key("ego-2"), b"\xff\x00garbage")  # fails to decode: never reaches the batch
    loop.offer(GOALS.key("ego-3"), goals_payload("ego-3", sequence=23))
    assert loop.process_once()
    assert batches == [[20, 21, 23]] and alone == [20, 21, 23]  # the batch raised: each alone
    assert {k for k, _ in rec.on("control")} == {CONTROL.key("ego-0"), CONTROL.key("ego-3")}
    errors = {k: codec.decode_error(p) for k, p in rec.on("error/mpc")}
    assert set(errors) == {ERROR("mpc").key("ego-1"), ERROR("mpc").key("ego-2")}
    assert errors[ERROR("mpc").key("ego-2")].code == error_pb2.Error.CODE_MALFORMED


def test_max_batch_must_be_positive():
    with pytest.raises(ValueError, match="max_batch"):
        ServiceSpec(
            name="x", input=GOALS, outputs=(CONTROL,), decode=codec.decode_goal_set,
            compute=len, encode=lambda i, o: {}, max_batch=0,
        )  # fmt: skip


def _tiny_plan():
    from services.core.types import Plan

    k, n = 2, 3
    return Plan(
        states=np.zeros((k, n + 1, 4)),
        controls=np.zeros((k, n, 2)),
        costs=np.zeros(k),
        goal_log_prob=np.zeros(k),
        max_route_offset_m=np.zeros(k),
        admissible=np.ones(k, bool),
        chosen=0,
        iterations=1,
        converged=True,
        solve_time_ms=1.0,
        dt_s=0.05,
        scores=np.zeros(k),
    )


def test_late_outputs_are_encoded_only_after_the_early_ones_are_sent():
    """encode_late runs after the early messages are published (the mpc's plan after its
    control); both carry the input's header; an RPC reply waits for both; a failing late
    encode is reported without taking back the early message."""
    events: list[str] = []

    class Ordered(Recorder):
        def __call__(self, topic, key, payload) -> None:
            events.append(f"publish {topic.name}")
            super().__call__(topic, key, payload)

    def late(inp, k):
        events.append("encode_late")
        if inp.header.sequence == 99:
            raise ValueError("plan encoding failed")
        return {PLAN: codec.encode_plan(inp.header, _tiny_plan())}

    spec = ServiceSpec(
        name="mpc",
        input=GOALS,
        outputs=(CONTROL, PLAN),
        decode=codec.decode_goal_set,
        compute=lambda inp: len(inp.goals),
        encode=lambda inp, k: {
            CONTROL: codec.encode_control(inp.header, NormalisedControl(k / 10, 0.0, 0.0))
        },
        reply=lambda m: codec.encode_planner_output(m[CONTROL], m[PLAN]),
        encode_late=late,
        late_outputs=(PLAN,),
    )
    rec = Ordered()
    loop = ServiceLoop(spec, rec, ServiceMetrics("mpc"))
    loop.offer(GOALS.key("ego-1"), goals_payload(sequence=5))
    loop.process_once()
    assert events == ["publish control", "encode_late", "publish plan"]
    control = codec.decode_control(rec.on("control")[0][1])
    plan = codec.parse(codec.plan_pb2.Plan, rec.on("plan")[0][1])
    assert plan.header.sequence == control.header.sequence == 5
    assert [t.stage for t in plan.header.timings] == [t.stage for t in control.header.timings]

    events.clear()
    loop.offer(GOALS.key("ego-1"), goals_payload(sequence=99))
    loop.process_once()
    assert events == ["publish control", "encode_late", "publish error/mpc"]

    replies: list[bytes] = []
    loop.offer_query(goals_payload(sequence=7), replies.append, replies.append)
    loop.process_once()
    out = codec.parse(codec.control_pb2.PlannerOutput, replies[0])
    assert out.control.header.sequence == 7 and out.plan.header.sequence == 7
    with pytest.raises(ValueError, match="encode_late"):
        ServiceSpec(
            name="x", input=GOALS, outputs=(CONTROL,), decode=codec.decode_goal_set,
            compute=len, encode=lambda i, o: {}, late_outputs=(PLAN,),
        )  # fmt: skip
