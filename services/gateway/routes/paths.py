"""The gateway's URL paths, in one place (routes, metrics labels, OpenAPI)."""

from __future__ import annotations

__all__ = ["LIVE_PATH", "METRICS_PATH", "PREDICT_PATH", "READY_PATH", "ROUTES"]

PREDICT_PATH = "/v1/predict-goals"
LIVE_PATH = "/v2/health/live"
READY_PATH = "/v2/health/ready"
METRICS_PATH = "/metrics"
ROUTES = (PREDICT_PATH, LIVE_PATH, READY_PATH, METRICS_PATH, "/openapi.json", "/docs")
"""Route templates used as the ``route`` metrics label (anything else counts as ``"other"``)."""
