"""Prometheus metrics of the gateway, served at ``GET /metrics`` on its HTTP port.

One registry holding the shared service metrics (:class:`~services.runtime.metrics.ServiceMetrics`
with ``service="gateway"``: ``dgp_stage_seconds{stage}`` for ``decode``, ``perception``,
``goal_flow``, ``mpc``, ``encode``, ``total``; ``dgp_errors_total{code}``) plus the HTTP ones:

* ``dgp_http_requests_total{method, route, status}``: finished requests by route template and
  status code;
* ``dgp_http_request_seconds{route}``: histogram of the whole request's time in the server [s];
* ``dgp_http_in_flight``: requests being served now.

>>> m = GatewayMetrics()
>>> m.request("POST", "/v1/predict-goals", 200, 0.012)
>>> m.value("dgp_http_requests_total", method="POST", route="/v1/predict-goals", status="200")
1.0
"""

from __future__ import annotations

from prometheus_client import CONTENT_TYPE_LATEST, Counter, Gauge, Histogram, generate_latest

from services.runtime.metrics import STAGE_BUCKETS_S, ServiceMetrics

__all__ = ["GatewayMetrics", "CONTENT_TYPE_LATEST"]


class GatewayMetrics(ServiceMetrics):
    """:class:`ServiceMetrics` of ``"gateway"`` plus HTTP request counters and latency."""

    def __init__(self) -> None:
        super().__init__("gateway")
        self._requests = Counter(
            "dgp_http_requests",
            "HTTP requests finished, by route template and status code",
            ["method", "route", "status"],
            registry=self.registry,
        )
        self._latency = Histogram(
            "dgp_http_request_seconds",
            "Time from the request's arrival to the end of its response [s]",
            ["route"],
            buckets=(*STAGE_BUCKETS_S[:-1], 0.5, 1.0, 2.5, 5.0),
            registry=self.registry,
        )
        self._in_flight = Gauge("dgp_http_in_flight", "HTTP requests being served", registry=self.registry)

    def request(self, method: str, route: str, status: int, seconds: float) -> None:
        """Count one finished request and record its duration [s]."""
        self._requests.labels(method, route, str(status)).inc()
        self._latency.labels(route).observe(max(seconds, 0.0))

    def started(self) -> None:
        """One more request in flight."""
        self._in_flight.inc()

    def finished(self) -> None:
        """One request fewer in flight."""
        self._in_flight.dec()

    def value(self, name: str, **labels: str) -> float:
        """Current value of a sample; HTTP samples have no ``service`` label."""
        if name.startswith("dgp_http_"):
            got = self.registry.get_sample_value(name, labels)
            return 0.0 if got is None else float(got)
        return super().value(name, **labels)

    def exposition(self) -> bytes:
        """The registry in the Prometheus text format."""
        return generate_latest(self.registry)
