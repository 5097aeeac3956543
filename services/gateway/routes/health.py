"""Health: ``GET /v2/health/live`` answers 200 while the process serves HTTP;
``GET /v2/health/ready`` answers 200 when perception, goal flow and mpc each have a live
instance on the bus, else 503, and its body says which are missing either way."""

from __future__ import annotations

from fastapi import APIRouter
from fastapi.responses import JSONResponse
from starlette.concurrency import run_in_threadpool

from services.gateway.dependencies import StateDep, current_pipeline
from services.gateway.errors import GatewayError
from services.gateway.routes.paths import LIVE_PATH, READY_PATH
from services.gateway.schemas import LiveResponse, ReadyResponse

__all__ = ["router"]

router = APIRouter()


@router.get(LIVE_PATH, response_model=LiveResponse, summary="The process serves HTTP")
async def live() -> LiveResponse:
    return LiveResponse()


@router.get(
    READY_PATH,
    response_model=ReadyResponse,
    summary="Every needed service has a live instance",
    responses={503: {"model": ReadyResponse, "description": "not ready"}},
)
async def ready(state: StateDep) -> JSONResponse:
    try:
        services = await run_in_threadpool(current_pipeline(state).bus.live_instances)
    except GatewayError as exc:
        body = ReadyResponse(ready=False, services={}, missing=[], message=exc.message)
        return JSONResponse(body.model_dump(), status_code=503)
    except Exception as exc:  # the bus itself is unusable
        body = ReadyResponse(ready=False, services={}, missing=[], message=f"zenoh bus: {exc}")
        return JSONResponse(body.model_dump(), status_code=503)
    missing = [name for name, instances in services.items() if not instances]
    message = f"no live instance of {', '.join(missing)}" if missing else ""
    body = ReadyResponse(ready=not missing, services=services, missing=missing, message=message)
    return JSONResponse(body.model_dump(), status_code=503 if missing else 200)
