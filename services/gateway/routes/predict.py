"""``POST /v1/predict-goals``: goal hypotheses (and optionally a plan) for one camera frame and
route.

The body is JSON (:class:`~services.gateway.schemas.PredictGoalsRequest`, the image inline as
base64) or ``multipart/form-data`` (an ``image`` file part and a ``request`` part holding
:class:`~services.gateway.schemas.MultipartRequest` JSON); both are parsed here by hand, so that
an image is read once and every failure has its own status (400 malformed, 415 neither form,
422 a value out of contract or over this gateway's limits). At most
``max_inflight_predictions`` are computed at once; one more gets 503 ``overloaded`` with
``Retry-After`` at once.
"""

from __future__ import annotations

from fastapi import APIRouter, Depends, Request
from fastapi.responses import Response
from starlette.concurrency import run_in_threadpool
from starlette.exceptions import HTTPException as StarletteHTTPException

from services.gateway.dependencies import StateDep, current_pipeline, require_api_key
from services.gateway.errors import GatewayError
from services.gateway.handlers import parse_json_body
from services.gateway.pipeline import ImageSource
from services.gateway.routes.paths import PREDICT_PATH
from services.gateway.schemas import (
    ErrorResponse,
    ImageMeta,
    MultipartRequest,
    PredictGoalsOptions,
    PredictGoalsRequest,
    PredictGoalsResponse,
)
from services.gateway.settings import GatewaySettings

__all__ = ["check_limits", "router"]

router = APIRouter()

_ERRORS = {
    400: "malformed body, base64 or image file",
    401: "missing or wrong API key",
    413: "body too large",
    415: "neither JSON nor multipart",
    422: "a value breaks the contract (the message names it)",
    502: "a service failed",
    503: "a service is unavailable or overloaded",
    504: "a service did not answer in time",
}


def check_limits(options: PredictGoalsOptions, settings: GatewaySettings) -> int:
    """The number of goals to draw (the request's, else the default); 422 when it or the route's
    waypoints exceed this gateway's limits."""
    num_goals = settings.default_num_goals if options.num_goals is None else options.num_goals
    if num_goals > settings.max_num_goals:
        raise GatewayError(
            422,
            "invalid_argument",
            f"num_goals: {num_goals} exceeds this gateway's limit of {settings.max_num_goals}",
        )
    if len(options.waypoints) > settings.max_waypoints:
        raise GatewayError(
            422,
            "invalid_argument",
            f"waypoints: {len(options.waypoints)} points exceed this gateway's limit of {settings.max_waypoints}",
        )
    return num_goals


async def _read_multipart(request: Request, max_part_bytes: int) -> tuple[MultipartRequest, ImageSource]:
    try:
        form = await request.form(max_files=1, max_fields=1, max_part_size=max_part_bytes)
    except StarletteHTTPException as exc:
        raise GatewayError(400, "malformed", f"multipart body cannot be parsed: {exc.detail}") from None
    try:
        unknown = sorted(set(form.keys()) - {"image", "request"})
        if unknown:
            raise GatewayError(
                422, "invalid_argument", f"unknown form part(s) {unknown}; expected 'image' and 'request'"
            )
        upload, text = form.get("image"), form.get("request")
        if upload is None or isinstance(upload, str):
            raise GatewayError(
                422, "invalid_argument", "image: the multipart form needs an 'image' file part"
            )
        if text is None:
            raise GatewayError(
                422,
                "invalid_argument",
                "request: the multipart form needs a 'request' part with the JSON options",
            )
        if not isinstance(text, str):
            text = (await text.read()).decode("utf-8", errors="replace")
        options = parse_json_body(MultipartRequest, text, "the 'request' part")
        data = await upload.read()
    finally:
        await form.close()
    meta = options.image or ImageMeta()
    return options, ImageSource(data, meta.encoding, meta.width_px, meta.height_px, field="image")


async def _read_request(
    request: Request, settings: GatewaySettings
) -> tuple[PredictGoalsOptions, ImageSource]:
    content_type = request.headers.get("content-type", "").split(";")[0].strip().lower()
    if content_type == "application/json":
        req = parse_json_body(PredictGoalsRequest, await request.body(), "the request body")
        return req, ImageSource(req.image.data, req.image.encoding, req.image.width_px, req.image.height_px)
    if content_type == "multipart/form-data":
        return await _read_multipart(request, settings.max_body_bytes)
    raise GatewayError(
        415,
        "unsupported_media_type",
        f"Content-Type {content_type or '(none)'!r}: send application/json or multipart/form-data",
    )


@router.post(
    PREDICT_PATH,
    response_model=PredictGoalsResponse,
    summary="Goal hypotheses (and optionally a plan) for one camera frame and route",
    responses={status: {"model": ErrorResponse, "description": text} for status, text in _ERRORS.items()},
    dependencies=[Depends(require_api_key)],
)
async def predict_goals(request: Request, state: StateDep) -> Response:
    """Parse, check the limits, and run the pipeline in a worker thread."""
    settings = state.settings
    if state.inflight >= settings.max_inflight_predictions:
        raise GatewayError(
            503,
            "overloaded",
            f"{settings.max_inflight_predictions} predictions are being computed; retry later",
            {"Retry-After": "1"},
        )
    state.inflight += 1  # one event loop: no lock needed
    try:
        options, image = await _read_request(request, settings)
        num_goals = check_limits(options, settings)
        pipeline = current_pipeline(state)
        response = await run_in_threadpool(pipeline.predict, options, image, num_goals)
    finally:
        state.inflight -= 1
    # Serialized once here; returning the model would make FastAPI validate it a second time.
    return Response(response.model_dump_json(), media_type="application/json")
