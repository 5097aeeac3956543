"""Prometheus metrics of one service, in its own registry.

Each :class:`ServiceMetrics` owns a ``CollectorRegistry`` (tests can create several) with:

* ``dgp_messages_received_total{service, source}``: samples/queries that arrived;
* ``dgp_messages_processed_total{service, source}``: inputs that produced outputs;
* ``dgp_messages_dropped_total{service, source}``: latest-only inputs replaced by a newer one
  before the worker took them (or queries refused because the queue was full);
* ``dgp_errors_total{service, code}``: inputs that ended in an ``Error`` report;
* ``dgp_stage_seconds{service, stage}``: histogram of per-stage durations [s] (``transport``,
  ``queue``, ``decode``, ``compute``, ``encode``, ``total``).

``source`` is ``"stream"`` (subscription) or ``"rpc"`` (queryable).

>>> m = ServiceMetrics("demo")
>>> m.received("stream")
>>> m.value("dgp_messages_received_total", source="stream")
1.0
"""

from __future__ import annotations

import logging
from typing import Any

from prometheus_client import CollectorRegistry, Counter, Histogram, start_http_server

__all__ = ["ServiceMetrics", "STAGE_BUCKETS_S"]

log = logging.getLogger(__name__)

STAGE_BUCKETS_S = (
    0.0001,
    0.00025,
    0.0005,
    0.001,
    0.002,
    0.003,
    0.005,
    0.0075,
    0.01,
    0.015,
    0.025,
    0.05,
    0.1,
    0.25,
    1.0,
)
"""Histogram buckets [s]: fine around the 1-50 ms budgets of a 20 Hz pipeline."""


class ServiceMetrics:
    """Counters and latency histograms of one service.

    Args:
        service: service name (the ``service`` label).
        registry: registry to register into; a fresh one when ``None``.
    """

    def __init__(self, service: str, registry: CollectorRegistry | None = None) -> None:
        self.service = service
        self.registry = registry if registry is not None else CollectorRegistry()
        self._received = Counter(
            "dgp_messages_received", "Inputs that arrived", ["service", "source"], registry=self.registry
        )
        self._processed = Counter(
            "dgp_messages_processed",
            "Inputs that produced outputs",
            ["service", "source"],
            registry=self.registry,
        )
        self._dropped = Counter(
            "dgp_messages_dropped",
            "Inputs dropped unprocessed (superseded or refused)",
            ["service", "source"],
            registry=self.registry,
        )
        self._errors = Counter(
            "dgp_errors", "Inputs that ended in an Error report", ["service", "code"], registry=self.registry
        )
        self._stalls = Counter(
            "dgp_watchdog_stalls",
            "Times the worker was busy with one item past the watchdog's stall time",
            ["service"],
            registry=self.registry,
        )
        self._stage = Histogram(
            "dgp_stage_seconds",
            "Duration of a processing stage [s]",
            ["service", "stage"],
            buckets=STAGE_BUCKETS_S,
            registry=self.registry,
        )
        self._server: Any = None

    def received(self, source: str = "stream") -> None:
        """Count one arrived input."""
        self._received.labels(self.service, source).inc()

    def processed(self, source: str = "stream") -> None:
        """Count one input turned into outputs."""
        self._processed.labels(self.service, source).inc()

    def dropped(self, source: str = "stream", n: int = 1) -> None:
        """Count ``n`` inputs dropped unprocessed."""
        self._dropped.labels(self.service, source).inc(n)

    def error(self, code: str) -> None:
        """Count one error report with ``code`` (e.g. ``"malformed"``)."""
        self._errors.labels(self.service, code).inc()

    def stalled(self) -> None:
        """Count one watchdog stall."""
        self._stalls.labels(self.service).inc()

    def stage(self, stage: str, seconds: float) -> None:
        """Record one duration of ``stage`` [s]."""
        self._stage.labels(self.service, stage).observe(max(seconds, 0.0))

    def value(self, name: str, **labels: str) -> float:
        """Current value of a sample, e.g. ``value("dgp_errors_total", code="malformed")``; 0 if absent."""
        got = self.registry.get_sample_value(name, {"service": self.service, **labels})
        return 0.0 if got is None else float(got)

    def serve(self, port: int, addr: str = "127.0.0.1") -> int:
        """Start the Prometheus HTTP exporter on ``addr:port`` (0 = do nothing); returns the port."""
        if port == 0 or self._server is not None:
            return port
        self._server, _thread = start_http_server(port, addr=addr, registry=self.registry)
        bound = int(self._server.server_address[1])
        log.info("%s: metrics on http://%s:%d/metrics", self.service, addr, bound)
        return bound

    def close(self) -> None:
        """Stop the HTTP exporter if it runs."""
        if self._server is not None:
            self._server.shutdown()
            self._server.server_close()
            self._server = None
