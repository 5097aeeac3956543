"""The latest-only receive -> compute -> publish loop every service runs.

A service is a :class:`ServiceSpec`: its input topic, ``decode`` (bytes -> typed input),
``compute`` (typed input -> result), ``encode`` (input, result -> one message per output
topic) and, for request/reply, how to build the reply. The shell does the rest:

* **latest-only intake**: the zenoh callback (:meth:`ServiceLoop.offer`) keeps only the newest
  unprocessed sample per vehicle; a sample replaced before the worker took it is counted as
  dropped. Vehicles are served in the order they first became pending (no starvation). At most
  ``max_pending_vehicles`` vehicles wait at once: a sample of yet another vehicle is dropped
  (counted, logged a bounded number of times), so a publisher inventing vehicle ids cannot
  grow the map without bound.
* **batches**: a service with ``compute_batch`` takes up to ``max_batch`` pending vehicles at
  once and computes them in one call (one forward pass for several vehicles); each still gets
  its own outputs, errors and timings (``<name>/compute`` is the batch's duration). If the batch
  call raises, each input is computed alone, so one bad input costs only its own vehicle.
* **one worker thread** decodes, computes, encodes and publishes. Queries on ``RPC(name)`` go
  through the same worker (bounded queue, ``CODE_OVERLOADED`` when full), so ``compute`` never
  runs concurrently and may keep per-vehicle state. Queries are answered by reply only (nothing
  is published). **Fairness:** when both wait, stream samples (the vehicles driving, which have
  deadlines) go first, but a waiting query is taken after at most ``streams_per_query``
  stream samples, so neither side can starve the other. A query that has waited longer than
  ``max_query_wait_s`` is answered ``CODE_OVERLOADED`` without being computed: its client
  (the gateway waits 2 s by default) has given up already.
* **headers**: every output gets the input's header (vehicle, episode, sequence, sim time,
  earlier timings) plus this service's :class:`StageTiming` entries ``<name>/transport``
  (input send -> arrival), ``<name>/queue``, ``<name>/decode``, ``<name>/compute``,
  ``<name>/encode``; ``send_time_unix_s`` is stamped just before serialization.
* **errors**: any exception in decode/compute/encode becomes an ``Error`` published on
  ``ERROR(name)`` for the vehicle (and ``reply_err`` with the ``Error`` bytes for a query); the
  loop goes on.

:class:`ServiceLoop` is transport-free (``publish(topic, key, payload)`` is injected), so it is
unit-testable; :class:`Service` wires it to zenoh with settings, metrics, liveliness and signal
handling, and :func:`run_service` is the one call a ``service.py`` ``main`` needs.
"""

from __future__ import annotations

import collections
import contextlib
import logging
import signal
import threading
import time
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass
from typing import Any, Generic, Protocol, TypeVar

import zenoh
from google.protobuf.message import Message

from protos.dgp.v1 import header_pb2
from services.runtime import errors as _errors
from services.runtime.codec import SCHEMA_VERSION, add_timing
from services.runtime.topics import ERROR, RPC, Topic

__all__ = [
    "HasHeader",
    "ServiceSpec",
    "Publish",
    "ServiceLoop",
    "ZenohPublisher",
    "Service",
    "run_service",
]

log = logging.getLogger(__name__)

ACTIVE_VEHICLE_S = 1.0
"""A vehicle that sent a stream sample within this long [s] is active: queries wait for its slack."""
AVERAGE_WEIGHT = 0.3
"""Weight of the newest value in the exponential averages of a vehicle's period between samples
and of the queries' compute time."""
SLACK_MARGIN = 1.25
"""A query starts only if ``SLACK_MARGIN`` times its mean compute time fits before the next sample."""


def _averaged(mean: float, value: float) -> float:
    """One step of the exponential average: ``(1 - w) mean + w value``, ``w =`` :data:`AVERAGE_WEIGHT`."""
    return (1.0 - AVERAGE_WEIGHT) * mean + AVERAGE_WEIGHT * value


class HasHeader(Protocol):
    """A decoded input: anything with a protobuf ``header`` (all ``codec.*Message`` classes)."""

    header: header_pb2.Header


InT = TypeVar("InT", bound=HasHeader)
OutT = TypeVar("OutT")

Publish = Callable[[Topic, str, bytes], None]
"""``publish(topic, key_expr, payload)``: send one serialized message."""


@dataclass(frozen=True)
class ServiceSpec(Generic[InT, OutT]):
    """Everything service-specific the shell needs.

    Attributes:
        name: service name (``"mpc"``): metrics label, stage prefix, ``ERROR``/``RPC``/``ALIVE`` keys.
        input: topic subscribed to (for every vehicle, or the one in the settings).
        outputs: topics ``encode`` returns messages for.
        decode: payload bytes -> typed input with a ``header``; raise ``DecodeError`` on bad input.
        compute: typed input -> result. May keep state per ``input.header.vehicle_id``.
        encode: ``(input, result)`` -> ``{topic: message}``, one message (with a ``header``
            field) per output topic; headers are overwritten by the shell.
        reply: builds the RPC reply from the encoded (header-stamped) outputs; ``None`` replies
            the single output message (only valid with one output).
        rpc: whether to serve ``RPC(name)``.
        warmup: called once before the service subscribes and declares itself alive (e.g. to
            compile a solver).
        compute_batch: optional; typed inputs of several vehicles -> their results, in order
            (what ``compute`` would give each, up to floating-point reassociation).
        max_batch: most stream samples one ``compute_batch`` call takes.
        encode_late: optional; ``(input, result)`` -> the messages of ``late_outputs``, encoded
            and published only after ``encode``'s have been sent (the mpc's plan, whose encoding
            costs milliseconds the control should not wait for). They carry the same header as
            the early outputs. An RPC reply waits for both.
        late_outputs: the topics ``encode_late`` returns (a subset of ``outputs``).
    """

    name: str
    input: Topic
    outputs: tuple[Topic, ...]
    decode: Callable[[bytes], InT]
    compute: Callable[[InT], OutT]
    encode: Callable[[InT, OutT], Mapping[Topic, Message]]
    reply: Callable[[Mapping[Topic, Message]], Message] | None = None
    rpc: bool = True
    warmup: Callable[[], None] | None = None
    compute_batch: Callable[[Sequence[InT]], Sequence[OutT]] | None = None
    max_batch: int = 8
    encode_late: Callable[[InT, OutT], Mapping[Topic, Message]] | None = None
    late_outputs: tuple[Topic, ...] = ()

    def __post_init__(self) -> None:
        if (self.encode_late is None) != (not self.late_outputs) or not set(self.late_outputs) <= set(
            self.outputs
        ):
            raise ValueError(f"{self.name}: encode_late and late_outputs (a subset of outputs) go together")
        if self.rpc and self.reply is None and len(self.outputs) != 1:
            raise ValueError(f"{self.name}: a reply builder is needed with {len(self.outputs)} outputs")
        if self.max_batch < 1:
            raise ValueError(f"{self.name}: max_batch must be >= 1, got {self.max_batch}")


@dataclass
class _StreamItem:
    key_expr: str
    payload: bytes
    arrival_unix_s: float


@dataclass
class _QueryItem:
    key_expr: str
    payload: bytes
    arrival_unix_s: float
    reply: Callable[[bytes], None]
    reply_err: Callable[[bytes], None]
    finish: Callable[[], None] | None


class ServiceLoop(Generic[InT, OutT]):
    """Latest-only intake + one worker; transport-free.

    Args:
        spec: the service.
        publish: sends one serialized message (see :data:`Publish`).
        metrics: counters/histograms (``services.runtime.metrics.ServiceMetrics``); optional.
        max_queries: bound of the query queue; a query beyond it is refused with ``CODE_OVERLOADED``.
        max_pending_vehicles: most vehicles with a waiting stream sample; a sample of another
            vehicle beyond it is dropped.
        streams_per_query: while queries wait, at most this many stream samples go before one.
        max_query_wait_s: a query that waited longer [s] is refused with ``CODE_OVERLOADED``
            instead of computed.
        queries_in_slack: queries are computed only in the vehicles' slack: with no stream
            sample waiting, and only when every vehicle that sent a sample within the last
            :data:`ACTIVE_VEHICLE_S` would get its next one no earlier than the query ends,
            ``last arrival + period >= now + SLACK_MARGIN * query_cost_s`` (``period`` the
            vehicle's mean time between samples, an exponential average with weight
            :data:`AVERAGE_WEIGHT`; ``query_cost_s`` the same average of the queries' compute times).
            A query that never fits waits, and after ``max_query_wait_s`` is refused as
            overloaded. Off: a waiting query goes after at most ``streams_per_query`` samples.
        clock: wall clock [s since the Unix epoch] (injectable for tests).
    """

    def __init__(
        self,
        spec: ServiceSpec[InT, OutT],
        publish: Publish,
        metrics: Any | None = None,
        *,
        max_queries: int = 32,
        max_pending_vehicles: int = 256,
        streams_per_query: int = 4,
        max_query_wait_s: float = 2.0,
        queries_in_slack: bool = False,
        clock: Callable[[], float] = time.time,
    ) -> None:
        if max_queries < 1 or max_pending_vehicles < 1 or streams_per_query < 1 or not max_query_wait_s > 0.0:
            raise ValueError(
                "max_queries, max_pending_vehicles and streams_per_query must be >= 1 and "
                f"max_query_wait_s > 0, got {max_queries}, {max_pending_vehicles}, {streams_per_query}, "
                f"{max_query_wait_s}"
            )
        self.spec = spec
        self._publish = publish
        self.metrics = metrics
        self._clock = clock
        self._max_queries = max_queries
        self._max_pending_vehicles = max_pending_vehicles
        self._streams_per_query = streams_per_query
        self._max_query_wait_s = max_query_wait_s
        self._streams_since_query = 0
        self._overflow_logged = 0
        self._error_topic = ERROR(spec.name)
        self._lock = threading.Condition()
        self._pending: collections.OrderedDict[str, _StreamItem] = collections.OrderedDict()
        self._queries: collections.deque[_QueryItem] = collections.deque()
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None
        self._errors_logged = 0
        self._busy_since: float | None = None
        self._queries_in_slack = queries_in_slack
        self._arrivals: dict[str, tuple[float, float]] = {}  # vehicle -> (last arrival, mean period) [s]
        self.query_cost_s = 0.0
        """Exponential average of the queries' compute times [s] (0 until the first query)."""

    def busy_s(self) -> float:
        """How long the worker has been handling its current item [s] (monotonic); 0 when it is
        waiting for work. What :class:`services.runtime.watchdog.Watchdog` watches."""
        since = self._busy_since
        return 0.0 if since is None else max(0.0, time.monotonic() - since)

    # ------------------------------------------------------------------ intake (any thread)

    def offer(self, key_expr: str, payload: bytes) -> None:
        """Take one stream sample; replaces (and counts as dropped) an unprocessed older one of
        the same vehicle."""
        now = self._clock()
        try:
            vehicle = self.spec.input.vehicle_of(key_expr)
        except ValueError:
            vehicle = key_expr
        self._count("received", "stream")
        with self._lock:
            self._note_arrival(vehicle, now)
            item = self._pending.get(vehicle)
            if item is not None:
                item.key_expr, item.payload, item.arrival_unix_s = key_expr, payload, now
                self._count("dropped", "stream")
            elif len(self._pending) >= self._max_pending_vehicles:
                self._count("dropped", "stream")
                if self._overflow_logged < 10:
                    self._overflow_logged += 1
                    log.warning(
                        "%s: %d vehicles already waiting; dropped a sample of another (%s)",
                        self.spec.name,
                        len(self._pending),
                        key_expr[:200],
                    )
                return
            else:
                self._pending[vehicle] = _StreamItem(key_expr, payload, now)
            self._lock.notify()

    def offer_query(
        self,
        payload: bytes,
        reply: Callable[[bytes], None],
        reply_err: Callable[[bytes], None],
        *,
        key_expr: str = "",
        finish: Callable[[], None] | None = None,
    ) -> None:
        """Queue one query; ``reply``/``reply_err`` send the answer, ``finish`` ends the query."""
        item = _QueryItem(
            key_expr or RPC(self.spec.name).key, payload, self._clock(), reply, reply_err, finish
        )
        self._count("received", "rpc")
        with self._lock:
            if len(self._queries) < self._max_queries:
                self._queries.append(item)
                self._lock.notify()
                return
        self._refuse_query(item, f"{self.spec.name}: query queue full ({self._max_queries})")

    def _refuse_query(self, item: _QueryItem, message: str) -> None:
        """Answer ``item`` with ``CODE_OVERLOADED`` without computing it (counted as dropped)."""
        self._count("dropped", "rpc")
        err = _errors.make_error(
            self.spec.name, _errors.OverloadedError.code, message, key_expr=item.key_expr
        )
        self._count_error(err.code)
        self._answer_query(item, None, err.SerializeToString())

    def pending(self) -> int:
        """Number of stream samples and queries waiting for the worker."""
        with self._lock:
            return len(self._pending) + len(self._queries)

    # ------------------------------------------------------------------ worker

    def process_once(self, timeout_s: float = 0.0) -> bool:
        """Process one waiting query or sample (waiting up to ``timeout_s``); ``False`` if none."""
        with self._lock:
            if not self._queries and not self._pending:
                self._lock.wait_for(
                    lambda: self._queries or self._pending or self._stop.is_set(), timeout=timeout_s
                )
            batch: list[_StreamItem] = []
            if self._queries_in_slack:
                query_turn = not self._pending and self._query_may_start()
            else:
                query_turn = not self._pending or self._streams_since_query >= self._streams_per_query
            if self._queries and query_turn:
                item: _StreamItem | _QueryItem = self._queries.popleft()
                self._streams_since_query = 0
            elif self._pending:
                if self._queries:
                    self._streams_since_query += 1
                _vehicle, item = self._pending.popitem(last=False)
                if self.spec.compute_batch is not None:
                    batch.append(item)
                    while self._pending and len(batch) < self.spec.max_batch:
                        batch.append(self._pending.popitem(last=False)[1])
            else:
                if self._queries and timeout_s > 0.0:  # a query waits for slack: sleep until it may fit
                    self._lock.wait_for(
                        lambda: self._pending or self._stop.is_set(),
                        timeout=min(timeout_s, self._slack_wait_s()),
                    )
                return False
        self._busy_since = time.monotonic()
        try:
            if isinstance(item, _QueryItem):
                self._handle_query(item)
            elif len(batch) > 1:
                self._handle_streams(batch)
            else:
                self._handle_stream(item)
        except Exception:  # the loop must survive anything, including a broken transport
            log.exception("%s: unexpected failure while handling %s", self.spec.name, item.key_expr)
        finally:
            self._busy_since = None
        return True

    def _note_arrival(self, vehicle: str, now: float) -> None:
        """Update ``vehicle``'s last arrival and mean period (under the lock); forget idle ones."""
        last = self._arrivals.get(vehicle)
        period = 0.0
        if last is not None:
            gap = now - last[0]
            period = last[1]
            if 0.0 < gap <= ACTIVE_VEHICLE_S:
                period = gap if period <= 0.0 else _averaged(period, gap)
        self._arrivals[vehicle] = (now, period)
        if len(self._arrivals) > self._max_pending_vehicles:
            for v in [v for v, (t, _) in self._arrivals.items() if now - t > ACTIVE_VEHICLE_S]:
                del self._arrivals[v]

    def _slack_wait_s(self) -> float:
        """Seconds until a waiting query may start without a new sample arriving (under the lock):
        until the oldest one expires or an active vehicle turns idle, at least 1 ms."""
        now = self._clock()
        wake = self._queries[0].arrival_unix_s + self._max_query_wait_s if self._queries else now + 1.0
        for last, _ in self._arrivals.values():
            if now - last <= ACTIVE_VEHICLE_S:
                wake = min(wake, last + ACTIVE_VEHICLE_S)
        return max(wake - now, 0.001)

    def _query_may_start(self) -> bool:
        """Whether the oldest query may be computed now (``queries_in_slack``; under the lock): it
        has waited too long (it is then refused, which costs nothing), or it ends before any active
        vehicle's next sample is due."""
        now = self._clock()
        if self._queries and now - self._queries[0].arrival_unix_s > self._max_query_wait_s:
            return True
        need = SLACK_MARGIN * self.query_cost_s
        for last, period in self._arrivals.values():
            if now - last > ACTIVE_VEHICLE_S:
                continue  # idle: an episode ended, or the vehicle is gone
            if period <= 0.0 or now + need > last + period:
                return False
        return True

    def start(self) -> None:
        """Run the worker in a daemon thread until :meth:`stop`."""
        if self._thread is not None:
            return
        self._stop.clear()
        self._thread = threading.Thread(target=self._run, name=f"{self.spec.name}-worker", daemon=True)
        self._thread.start()

    def stop(self, timeout_s: float = 5.0) -> None:
        """Stop the worker (after the item it is processing) and end waiting queries."""
        self._stop.set()
        with self._lock:
            self._lock.notify_all()
        if self._thread is not None:
            self._thread.join(timeout_s)
            self._thread = None
        with self._lock:
            queries, self._queries = list(self._queries), collections.deque()
        for q in queries:
            self._finish(q)

    def _run(self) -> None:
        while not self._stop.is_set():
            self.process_once(timeout_s=0.5)

    # ------------------------------------------------------------------ processing

    def _decode(self, payload: bytes, expected_vehicle: str | None) -> InT:
        """decode, and check the header's vehicle against the key's (``DecodeError``; the input
        attached as ``exc.dgp_input``)."""
        inp = self.spec.decode(payload)
        if expected_vehicle is not None and inp.header.vehicle_id != expected_vehicle:
            exc = _errors.DecodeError(
                f"header.vehicle_id {inp.header.vehicle_id!r} does not match the key's vehicle "
                f"{expected_vehicle!r}"
            )
            exc.dgp_input = inp  # type: ignore[attr-defined]
            raise exc
        return inp

    def _process(
        self, payload: bytes, arrival_unix_s: float, expected_vehicle: str | None = None
    ) -> tuple[InT, OutT, dict[Topic, Message]]:
        """decode -> compute -> encode -> stamp headers (the early outputs); exceptions propagate
        (with the input attached as ``exc.dgp_input`` once decoded)."""
        t_start = self._clock()
        inp = self._decode(payload, expected_vehicle)
        t_decoded = self._clock()
        try:
            out = self.spec.compute(inp)
        except Exception as exc:
            exc.dgp_input = inp  # type: ignore[attr-defined]
            raise
        t_computed = self._clock()
        return inp, out, self._encode(inp, out, (arrival_unix_s, t_start, t_decoded, t_computed))

    def _late(self, inp: InT, out: OutT, messages: Mapping[Topic, Message]) -> dict[Topic, Message]:
        """``encode_late``'s messages with the header of the early ``messages`` (send time now)."""
        if self.spec.encode_late is None:
            return {}
        try:
            late = dict(self.spec.encode_late(inp, out))
        except Exception as exc:
            exc.dgp_input = inp  # type: ignore[attr-defined]
            raise
        missing = [t.name for t in self.spec.late_outputs if t not in late]
        if missing:
            raise RuntimeError(f"{self.spec.name}: encode_late returned no message for {missing}")
        header = header_pb2.Header()
        header.CopyFrom(next(iter(messages.values())).header)  # type: ignore[attr-defined]
        header.send_time_unix_s = self._clock()
        for msg in late.values():
            msg.header.CopyFrom(header)  # type: ignore[attr-defined]
        return late

    def _encode(self, inp: InT, out: OutT, times: tuple[float, float, float, float]) -> dict[Topic, Message]:
        """encode -> stamp headers; ``times`` = (arrival, decode start, decode end, compute end)."""
        name = self.spec.name
        arrival_unix_s, t_start, t_decoded, t_computed = times
        try:
            messages = dict(self.spec.encode(inp, out))
        except Exception as exc:
            exc.dgp_input = inp  # type: ignore[attr-defined]
            raise
        t_encoded = self._clock()
        missing = [t.name for t in self.spec.outputs if t not in messages and t not in self.spec.late_outputs]
        if missing:
            raise RuntimeError(f"{name}: encode returned no message for {missing}")
        header = header_pb2.Header()
        header.CopyFrom(inp.header)
        header.schema_version = SCHEMA_VERSION
        sent = inp.header.send_time_unix_s
        stages = [
            ("transport", sent, arrival_unix_s),
            ("queue", arrival_unix_s, t_start),
            ("decode", t_start, t_decoded),
            ("compute", t_decoded, t_computed),
            ("encode", t_computed, t_encoded),
        ]
        for stage, start, end in stages:
            if stage == "transport" and sent <= 0.0:
                continue
            add_timing(header, f"{name}/{stage}", start, (end - start) * 1e3)
            self._observe(stage, end - start)
        self._observe("total", t_encoded - arrival_unix_s)
        now = self._clock()
        header.send_time_unix_s = now
        for msg in messages.values():
            msg.header.CopyFrom(header)  # type: ignore[attr-defined]
        return messages

    def _handle_streams(self, items: list[_StreamItem]) -> None:
        """Several vehicles' samples: decode each, one ``compute_batch`` call (each alone if it
        raises), then encode and publish each; errors are reported per vehicle."""
        assert self.spec.compute_batch is not None
        decoded: list[tuple[_StreamItem, InT, float, float]] = []
        for item in items:
            t_start = self._clock()
            try:
                inp = self._decode(item.payload, self._vehicle_of_key(item.key_expr))
            except Exception as exc:
                self._report(exc, item.key_expr, vehicle=self._vehicle_of_key(item.key_expr))
                continue
            decoded.append((item, inp, t_start, self._clock()))
        if not decoded:
            return
        t_batch = self._clock()
        try:
            outs = list(self.spec.compute_batch([inp for _, inp, _, _ in decoded]))
            if len(outs) != len(decoded):
                raise RuntimeError(f"compute_batch returned {len(outs)} results for {len(decoded)} inputs")
        except Exception as exc:
            log.debug("%s: batch of %d failed (%s); computing each alone", self.spec.name, len(decoded), exc)
            for item, _inp, _t0, _t1 in decoded:
                self._handle_stream(item)
            return
        t_computed = self._clock()
        for (item, inp, t_start, t_decoded), out in zip(decoded, outs, strict=True):
            # every input waited for the batch: its compute stage is the batch's
            compute_start = max(t_decoded, t_batch)
            try:
                messages = self._encode(inp, out, (item.arrival_unix_s, t_start, compute_start, t_computed))
            except Exception as exc:
                self._report(exc, item.key_expr, vehicle=inp.header.vehicle_id)
                continue
            self._publish_stream(item, inp, out, messages)

    def _handle_stream(self, item: _StreamItem) -> None:
        vehicle_of_key = self._vehicle_of_key(item.key_expr)
        try:
            inp, out, messages = self._process(item.payload, item.arrival_unix_s, vehicle_of_key)
        except Exception as exc:
            self._report(exc, item.key_expr, vehicle=vehicle_of_key)
            return
        self._publish_stream(item, inp, out, messages)

    def _publish_stream(
        self, item: _StreamItem, inp: InT, out: OutT, messages: Mapping[Topic, Message]
    ) -> None:
        """Publish the early messages, then encode and publish the late ones (an error there is
        reported; the early ones are already out)."""
        vehicle = inp.header.vehicle_id
        for topic in self.spec.outputs:
            if topic in messages:
                self._publish(topic, topic.key(vehicle), messages[topic].SerializeToString())
        try:
            late = self._late(inp, out, messages)
        except Exception as exc:
            self._report(exc, item.key_expr, vehicle=vehicle)
            return
        for topic, msg in late.items():
            self._publish(topic, topic.key(vehicle), msg.SerializeToString())
        self._count("processed", "stream")

    def _handle_query(self, item: _QueryItem) -> None:
        waited_s = self._clock() - item.arrival_unix_s
        if waited_s > self._max_query_wait_s:
            self._refuse_query(
                item,
                f"{self.spec.name}: query waited {waited_s:.2f} s, over {self._max_query_wait_s:g} s; not computed",
            )
            return
        t0 = time.perf_counter()
        try:
            inp, out, messages = self._process(item.payload, item.arrival_unix_s)
            messages |= self._late(inp, out, messages)
            if self.spec.reply is not None:
                reply = self.spec.reply(messages)
            else:
                (reply,) = messages.values()
        except Exception as exc:
            inp = getattr(exc, "dgp_input", None)
            vehicle = inp.header.vehicle_id if inp is not None else None
            err = self._report(exc, item.key_expr, vehicle=vehicle)
            self._answer_query(item, None, err.SerializeToString())
            return
        cost = time.perf_counter() - t0
        self.query_cost_s = cost if self.query_cost_s <= 0.0 else _averaged(self.query_cost_s, cost)
        self._answer_query(item, reply.SerializeToString(), None)
        self._count("processed", "rpc")

    def _answer_query(self, item: _QueryItem, ok: bytes | None, err: bytes | None) -> None:
        try:
            if ok is not None:
                item.reply(ok)
            else:
                item.reply_err(err or b"")
        except Exception:
            log.exception("%s: cannot answer query on %s", self.spec.name, item.key_expr)
        finally:
            self._finish(item)

    @staticmethod
    def _finish(item: _QueryItem) -> None:
        if item.finish is not None:
            try:
                item.finish()
            except Exception:
                log.debug("query finish failed", exc_info=True)

    def _vehicle_of_key(self, key_expr: str) -> str | None:
        try:
            return self.spec.input.vehicle_of(key_expr)
        except ValueError:
            return None

    def _report(self, exc: Exception, key_expr: str, vehicle: str | None) -> Any:
        """Build the ``Error`` for ``exc``, publish it for ``vehicle`` (if known), count and log it."""
        code = _errors.error_code_of(exc)
        inp = getattr(exc, "dgp_input", None)
        text = str(exc) or type(exc).__name__
        if not isinstance(exc, _errors.ServiceError):
            text = f"{type(exc).__name__}: {text}"
        err = _errors.make_error(
            self.spec.name,
            code,
            text,
            key_expr=key_expr,
            header=inp.header if inp is not None else None,
            vehicle_id=vehicle or "",
        )
        self._count_error(code)
        self._errors_logged += 1
        if self._errors_logged <= 20 or self._errors_logged % 100 == 0:
            level = logging.ERROR if code == _errors.ServiceError.code else logging.WARNING
            log.log(
                level,
                "%s: %s on %s: %s (error #%d)",
                self.spec.name,
                _errors.code_name(code),
                key_expr,
                text,
                self._errors_logged,
                exc_info=exc if level == logging.ERROR else None,
            )
        if vehicle:
            try:
                self._publish(self._error_topic, self._error_topic.key(vehicle), err.SerializeToString())
            except Exception:
                log.exception("%s: cannot publish error report", self.spec.name)
        return err

    # ------------------------------------------------------------------ metrics

    def _count(self, what: str, source: str) -> None:
        if self.metrics is not None:
            getattr(self.metrics, what)(source)

    def _count_error(self, code: int) -> None:
        if self.metrics is not None:
            self.metrics.error(_errors.code_name(code))

    def _observe(self, stage: str, seconds: float) -> None:
        if self.metrics is not None:
            self.metrics.stage(stage, seconds)


class ZenohPublisher:
    """:data:`Publish` over a zenoh session: one declared publisher per key, with the topic's QoS
    and encoding ``application/protobuf;<message full name>``."""

    def __init__(self, session: zenoh.Session, max_publishers: int = 512) -> None:
        self._session = session
        self._max = max_publishers
        self._publishers: collections.OrderedDict[str, zenoh.Publisher] = collections.OrderedDict()
        self._lock = threading.Lock()

    def __call__(self, topic: Topic, key_expr: str, payload: bytes) -> None:
        with self._lock:
            pub = self._publishers.get(key_expr)
            if pub is None:
                encoding = zenoh.Encoding.APPLICATION_PROTOBUF.with_schema(topic.message.DESCRIPTOR.full_name)
                pub = self._session.declare_publisher(
                    key_expr, encoding=encoding, **topic.publisher_options()
                )
                self._publishers[key_expr] = pub
                if len(self._publishers) > self._max:
                    _key, old = self._publishers.popitem(last=False)
                    old.undeclare()
            else:
                self._publishers.move_to_end(key_expr)
        pub.put(payload)

    def close(self) -> None:
        """Undeclare every publisher."""
        with self._lock:
            pubs, self._publishers = list(self._publishers.values()), collections.OrderedDict()
        for pub in pubs:
            with contextlib.suppress(zenoh.ZError):
                pub.undeclare()


class Service(Generic[InT, OutT]):
    """A :class:`ServiceSpec` running on zenoh.

    ``start()``: open the session (unless one is given), start the metrics exporter, run
    ``spec.warmup`` (then, with ``freeze_heap``, :func:`services.runtime.heap.settle_heap`), start the worker, subscribe to ``spec.input`` for ``settings.vehicle``,
    declare the ``RPC(name)`` queryable, then the liveliness token ``ALIVE(name, instance_id)``.
    With ``settings.replica_group`` it also watches and joins that replica group and computes
    only the samples of the vehicles the group assigns to it (:mod:`services.runtime.partition`;
    RPC queries are answered by any instance).
    ``stop()`` undoes it in reverse order and closes the session it opened.

    Args:
        spec: the service.
        settings: a ``services.runtime.settings.ServiceSettings``.
        session: an open session to use (not closed by :meth:`stop`); ``None`` opens one.
        freeze_heap: after the warm-up, collect and freeze the heap so that full garbage
            collections no longer walk the loaded models (:mod:`services.runtime.heap`; what
            :func:`run_service`, a service process's body, does; off for services started
            inside another program, e.g. a test, whose heap is not theirs).
    """

    def __init__(
        self,
        spec: ServiceSpec[InT, OutT],
        settings: Any,
        *,
        session: zenoh.Session | None = None,
        freeze_heap: bool = False,
    ) -> None:
        from services.runtime.metrics import ServiceMetrics

        self.spec = spec
        self.settings = settings
        self.freeze_heap = freeze_heap
        self.metrics = ServiceMetrics(spec.name)
        self._own_session = session is None
        self.session = session
        self.loop: ServiceLoop[InT, OutT] | None = None
        self._publisher: ZenohPublisher | None = None
        self._declared: list[Any] = []
        self._alive: Any = None
        self._alive_lock = threading.Lock()
        self.watchdog: Any = None
        """The :class:`~services.runtime.watchdog.Watchdog` (``None`` when off)."""
        self._started = False
        self.partition: Any = None
        """The :class:`~services.runtime.partition.VehiclePartition` of a replica, else None."""

    def start(self) -> Service[InT, OutT]:
        """Bring the service up (see the class docstring); returns ``self``."""
        from services.runtime.bus import open_session
        from services.runtime.liveliness import declare_alive

        if self._started:
            return self
        try:
            if self.session is None:
                self.session = open_session(self.settings)
            self.metrics.serve(self.settings.metrics_port, self.settings.metrics_host)
            if self.spec.warmup is not None:
                t0 = time.perf_counter()
                self.spec.warmup()
                log.info("%s: warm-up done in %.2f s", self.spec.name, time.perf_counter() - t0)
            if self.freeze_heap:
                # the loaded models and modules live as long as the process: keep full
                # collections from walking them mid-request (services.runtime.heap)
                from services.runtime.heap import settle_heap

                settle_heap(self.spec.name)
            self._publisher = ZenohPublisher(self.session)
            self.loop = ServiceLoop(
                self.spec,
                self._publisher,
                self.metrics,
                max_pending_vehicles=self.settings.max_pending_vehicles,
                max_query_wait_s=self.settings.max_query_wait_s,
                queries_in_slack=self.settings.queries_in_slack,
            )
            self.loop.start()
            loop = self.loop
            group = getattr(self.settings, "replica_group", "")
            if group:
                from services.runtime.partition import VehiclePartition, replica_key, watch_members

                self.partition = partition = VehiclePartition(self.settings.instance_id)
                self._declared.append(watch_members(self.session, self.spec.name, group, partition))
                topic = self.spec.input

                def on_sample(sample: zenoh.Sample) -> None:
                    key = str(sample.key_expr)
                    try:
                        vehicle = topic.vehicle_of(key)
                    except ValueError:
                        vehicle = key
                    if partition.owns(vehicle):
                        loop.offer(key, sample.payload.to_bytes())

            else:

                def on_sample(sample: zenoh.Sample) -> None:
                    loop.offer(str(sample.key_expr), sample.payload.to_bytes())

            self._declared.append(
                self.session.declare_subscriber(self.spec.input.wildcard(self.settings.vehicle), on_sample)
            )
            if self.spec.rpc:
                self._declared.append(self.session.declare_queryable(RPC(self.spec.name).key, self._on_query))
            if group:
                token = replica_key(self.spec.name, group, self.settings.instance_id)
                self._declared.append(self.session.liveliness().declare_token(token))
            self._alive = declare_alive(self.session, self.spec.name, self.settings.instance_id)
            self._start_watchdog()
        except BaseException:
            self.stop()
            raise
        self._started = True
        log.info(
            "%s: serving %s for vehicle %r as instance %r (rpc %s%s)",
            self.spec.name,
            self.spec.input.wildcard(self.settings.vehicle),
            self.settings.vehicle,
            self.settings.instance_id,
            RPC(self.spec.name).key if self.spec.rpc else "off",
            f"; replica group {group!r}, members {', '.join(sorted(self.partition.members))}"
            if group
            else "",
        )
        return self

    def _start_watchdog(self) -> None:
        """Tie the liveliness token to the worker's progress (:mod:`services.runtime.watchdog`)."""
        from services.runtime.watchdog import Watchdog

        stall_s = float(getattr(self.settings, "watchdog_stall_s", 0.0))
        if stall_s <= 0.0 or self.loop is None:
            return
        self.watchdog = Watchdog(
            self.loop.busy_s,
            stall_after_s=stall_s,
            exit_after_s=float(getattr(self.settings, "watchdog_exit_s", 0.0)),
            on_stall=self._withdraw_alive,
            on_recover=self._restore_alive,
            on_exit=self._exit_stalled,
        ).start()

    def _withdraw_alive(self, busy_s: float) -> None:
        self.metrics.stalled()
        log.error(
            "%s: worker busy with one item for %.1f s (watchdog %.1f s): liveliness withdrawn",
            self.spec.name,
            busy_s,
            self.settings.watchdog_stall_s,
        )
        with self._alive_lock:
            token, self._alive = self._alive, None
        if token is not None:
            token.undeclare()

    def _restore_alive(self) -> None:
        from services.runtime.liveliness import declare_alive

        with self._alive_lock:
            if self._alive is not None or self.session is None or not self._started:
                return
            self._alive = declare_alive(self.session, self.spec.name, self.settings.instance_id)
        log.warning("%s: worker progressing again: liveliness restored", self.spec.name)

    def _exit_stalled(self, busy_s: float) -> None:
        import os

        from services.runtime.watchdog import WATCHDOG_EXIT_STATUS

        log.critical(
            "%s: worker stuck for %.1f s (watchdog_exit_s %.1f): ending the process (status %d) "
            "for its supervisor to restart",
            self.spec.name,
            busy_s,
            self.settings.watchdog_exit_s,
            WATCHDOG_EXIT_STATUS,
        )
        logging.shutdown()
        os._exit(WATCHDOG_EXIT_STATUS)

    def _on_query(self, query: zenoh.Query) -> None:
        assert self.loop is not None
        key = RPC(self.spec.name).key
        payload = query.payload.to_bytes() if query.payload is not None else b""
        self.loop.offer_query(
            payload,
            reply=lambda data: query.reply(key, data),
            reply_err=lambda data: query.reply_err(data),
            key_expr=str(query.key_expr),
            finish=query.drop,
        )

    def stop(self) -> None:
        """Go away: token, queryable and subscriber first, then the worker, then the session."""
        if self.watchdog is not None:
            self.watchdog.stop()
            self.watchdog = None
        with self._alive_lock:
            token, self._alive = self._alive, None
        if token is not None:
            with contextlib.suppress(Exception):
                token.undeclare()
        for entity in reversed(self._declared):
            try:
                entity.undeclare()
            except Exception:
                log.debug("undeclare failed", exc_info=True)
        self._declared.clear()
        if self.loop is not None:
            self.loop.stop()
        if self._publisher is not None:
            self._publisher.close()
            self._publisher = None
        if self.session is not None and self._own_session:
            self.session.close()
            self.session = None
        self.metrics.close()
        self._started = False

    def __enter__(self) -> Service[InT, OutT]:
        return self.start()

    def __exit__(self, *_exc: object) -> None:
        self.stop()


def run_service(
    spec: ServiceSpec[Any, Any], settings: Any, *, stop_event: threading.Event | None = None
) -> int:
    """Run ``spec`` until SIGINT/SIGTERM (or ``stop_event``); the body of a service ``main``.

    Returns the process exit status: 0 after a clean stop, 1 if the service could not start.
    """
    from services.runtime.bus import BusError

    stop = stop_event or threading.Event()
    previous: dict[int, Any] = {}
    if threading.current_thread() is threading.main_thread():
        for sig in (signal.SIGINT, signal.SIGTERM):
            previous[sig] = signal.signal(sig, lambda *_: stop.set())
    service = Service(spec, settings, freeze_heap=True)
    try:
        try:
            service.start()
        except BusError as exc:
            log.error("%s: %s", spec.name, exc)
            return 1
        while not stop.wait(0.5):
            pass
        log.info("%s: stopping", spec.name)
        return 0
    finally:
        service.stop()
        for sig, handler in previous.items():
            signal.signal(sig, handler)
