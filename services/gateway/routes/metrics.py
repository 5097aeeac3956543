"""``GET /metrics``: the gateway's Prometheus text; it needs the API key unless
``metrics_public`` opens it on purpose."""

from __future__ import annotations

from fastapi import APIRouter, Depends
from fastapi.responses import Response

from services.gateway.dependencies import StateDep, require_api_key_for_metrics
from services.gateway.metrics import CONTENT_TYPE_LATEST
from services.gateway.routes.paths import METRICS_PATH

__all__ = ["router"]

router = APIRouter()


@router.get(
    METRICS_PATH,
    summary="Prometheus metrics (needs the API key unless metrics_public)",
    response_class=Response,
    dependencies=[Depends(require_api_key_for_metrics)],
)
async def prometheus(state: StateDep) -> Response:
    return Response(state.metrics.exposition(), media_type=CONTENT_TYPE_LATEST)
