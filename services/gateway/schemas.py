"""Request and response models of the HTTP gateway (pydantic), split by role.

Units are SI and spelled in every field name. Frames follow :mod:`services.core.types`: the route
waypoints and the ego pose are in one planar frame (x, y [m], yaw from +x towards +y [rad]);
with the default pose ``(0, 0, 0)`` that frame is the vehicle's own (rear-axle centre, x forward,
y left), and every Cartesian goal and planned state comes back in the same frame.

* :class:`PredictGoalsRequest` — the JSON body of ``POST /v1/predict-goals`` (image inline, base64).
* :class:`PredictGoalsOptions` + :class:`ImageMeta` — the ``request`` part of the multipart form
  (:class:`MultipartRequest`), whose ``image`` part carries the file itself.
* :class:`PredictGoalsResponse` — goals (Frenet and Cartesian, log-density), the plan when asked,
  model versions and timings.
* :class:`ErrorResponse` — every error: ``{"error": {"code": ..., "message": ...}}``.

Floats must be finite (``NaN``/``Infinity`` are refused with a message naming the field).
"""

from __future__ import annotations

from typing import Literal

import numpy as np
from pydantic import BaseModel, ConfigDict, Field, field_validator, model_validator

from services.core.camera import DEFAULT_CAMERA as CORE_DEFAULT_CAMERA
from services.core.camera import CameraModel, camera_problem
from services.core.types import NormalisedControl
from services.runtime import codec

__all__ = [
    "DEFAULT_CAMERA",
    "ID_PATTERN",
    "bus_vehicle_id",
    "CameraIn",
    "EgoPose",
    "ImageMeta",
    "ImageIn",
    "PredictGoalsOptions",
    "PredictGoalsRequest",
    "MultipartRequest",
    "GoalOut",
    "ControlOut",
    "CandidateOut",
    "PlanOut",
    "ModelVersions",
    "PredictGoalsResponse",
    "ErrorBody",
    "ErrorResponse",
    "LiveResponse",
    "ReadyResponse",
]

ID_PATTERN = r"^[A-Za-z0-9][A-Za-z0-9_.\-]*$"
"""Vehicle and episode ids: one zenoh key-expression chunk."""


def bus_vehicle_id(vehicle_id: str) -> str:
    """The bus vehicle id of an HTTP request's ``vehicle_id``: it behind
    :data:`services.runtime.codec.HTTP_VEHICLE_PREFIX`."""
    return codec.HTTP_VEHICLE_PREFIX + vehicle_id


_STRICT = ConfigDict(extra="forbid", allow_inf_nan=False)
_D = CORE_DEFAULT_CAMERA


class CameraIn(BaseModel):
    """Pinhole intrinsics and the camera's mounting on the vehicle (``dgp.v1.CameraInfo``).

    Projection ``u = fx X/Z + cx``, ``v = fy Y/Z + cy`` in the optical frame (x right, y down,
    z forward), pixel centres at integer coordinates. Mount: position in the vehicle frame
    (rear-axle centre on the ground, x forward, y left, z up) [m] and body yaw/pitch/roll
    [rad], positive pitch looking down. Defaults are the built-in simulator's front camera:
    256x144 px, ``fx = fy = 128`` (90 deg horizontal field of view), principal point at the image
    centre, 1.5 m ahead of the rear axle, 1.4 m high, level.
    """

    model_config = _STRICT

    width_px: int = Field(_D.width_px, ge=1, le=codec.MAX_IMAGE_SIDE_PX, description="image width [px]")
    height_px: int = Field(_D.height_px, ge=1, le=codec.MAX_IMAGE_SIDE_PX, description="image height [px]")
    fx_px: float = Field(_D.fx_px, gt=0.0, description="focal length along u [px]")
    fy_px: float = Field(_D.fy_px, gt=0.0, description="focal length along v [px]")
    cx_px: float = Field(_D.cx_px, description="principal point u [px]")
    cy_px: float = Field(_D.cy_px, description="principal point v [px]")
    mount_x_m: float = Field(_D.mount_x_m, description="camera position forward of the rear axle [m]")
    mount_y_m: float = Field(_D.mount_y_m, description="camera position to the left [m]")
    mount_z_m: float = Field(_D.mount_z_m, description="camera height above the ground [m]")
    mount_yaw_rad: float = Field(_D.mount_yaw_rad, description="camera yaw relative to the vehicle [rad]")
    mount_pitch_rad: float = Field(_D.mount_pitch_rad, description="camera pitch, positive looks down [rad]")
    mount_roll_rad: float = Field(_D.mount_roll_rad, description="camera roll [rad]")

    @model_validator(mode="after")
    def _within_bounds(self) -> CameraIn:
        problem = camera_problem(self.model_dump())
        if problem is not None:
            raise ValueError(problem)
        return self

    def to_model(self) -> CameraModel:
        """The :class:`~services.core.camera.CameraModel` with these values."""
        return CameraModel(**self.model_dump())


DEFAULT_CAMERA: CameraModel = CameraIn().to_model()
"""Camera assumed when a request has none: :data:`services.core.camera.DEFAULT_CAMERA`, the simulator's."""


class EgoPose(BaseModel):
    """Ego pose in the frame of the waypoints: rear-axle centre ``(x_m, y_m)`` [m], heading
    ``yaw_rad`` [rad] from +x towards +y. The default ``(0, 0, 0)`` makes that frame the vehicle's."""

    model_config = _STRICT

    x_m: float = 0.0
    y_m: float = 0.0
    yaw_rad: float = 0.0


class LastControlIn(BaseModel):
    """The normalised command the vehicle applied at the previous control step."""

    model_config = _STRICT

    throttle: float = Field(..., ge=0.0, le=1.0)
    brake: float = Field(..., ge=0.0, le=1.0)
    steer: float = Field(..., ge=-1.0, le=1.0, description="positive turns left")

    def to_model(self) -> NormalisedControl:
        """As a :class:`services.core.types.NormalisedControl`."""
        return NormalisedControl(throttle=self.throttle, brake=self.brake, steer=self.steer)


class ImageMeta(BaseModel):
    """How to read the image bytes.

    ``encoding``: ``"png"``, ``"jpeg"``, ``"rgb8"`` (raw rows of ``width_px * 3`` bytes, top row
    first) or ``"auto"`` (PNG or JPEG by their magic bytes). ``width_px``/``height_px`` are
    required for ``rgb8``; for PNG/JPEG they are optional and, when given, must match the file.
    """

    model_config = _STRICT

    encoding: Literal["auto", "png", "jpeg", "rgb8"] = "auto"
    width_px: int | None = Field(None, ge=1, le=codec.MAX_IMAGE_SIDE_PX)
    height_px: int | None = Field(None, ge=1, le=codec.MAX_IMAGE_SIDE_PX)


class ImageIn(ImageMeta):
    """The front camera image inline: ``data`` is base64 (standard or URL-safe alphabet; a
    ``data:image/...;base64,`` prefix is accepted)."""

    data: str = Field(..., min_length=1, description="base64 of the PNG/JPEG file or the raw RGB rows")


class PredictGoalsOptions(BaseModel):
    """Everything of a request except the image.

    Attributes:
        waypoints: route ahead ``[[x_m, y_m], ...]``, ordered along the route, at least 2,
            consecutive points distinct, at most ``codec.MAX_ROUTE_LENGTH_M`` (2 km) long in all,
            in the frame of ``ego``.
        speed_mps: current ego speed [m/s].
        target_speed_mps: speed the route asks for [m/s]; default ``speed_mps``.
        ego: ego pose in the waypoints' frame (default: the vehicle frame).
        history: past ego states ``[[x_m, y_m, speed_mps, yaw_rad], ...]``, oldest first.
        last_control: the command applied at the previous step, when the caller knows it.
        camera: the camera that took the image (default: the simulator's, 256x144).
        num_goals: goal hypotheses K to return (limit: the gateway's ``max_num_goals``).
        plan: also plan a trajectory to the goals with the MPC and return it.
        road_half_width_m: half the drivable width around the route [m] (the planner's
            admissibility bound).
        vehicle_id, episode_id: ids of the request; on the bus the vehicle is
            ``http.<vehicle_id>`` (:func:`bus_vehicle_id`). Requests with the same vehicle and
            episode share the planner's warm start; the default episode is new for every request.
    """

    model_config = ConfigDict(
        extra="forbid",
        allow_inf_nan=False,
        json_schema_extra={
            "examples": [
                {
                    "waypoints": [[2.0 * k, 0.0] for k in range(10)],
                    "speed_mps": 5.0,
                    "num_goals": 8,
                    "plan": True,
                }
            ]
        },
    )

    waypoints: list[tuple[float, float]] = Field(
        ...,
        min_length=2,
        max_length=codec.MAX_ROUTE_POINTS,
        description=(
            f"route ahead [[x_m, y_m], ...]: consecutive points distinct, at most "
            f"{codec.MAX_ROUTE_LENGTH_M:g} m long in all"
        ),
    )
    speed_mps: float = Field(..., ge=0.0, le=codec.SPEED_LIMIT_MPS)
    target_speed_mps: float | None = Field(None, ge=0.0, le=codec.SPEED_LIMIT_MPS)
    ego: EgoPose = Field(default_factory=EgoPose)
    history: list[tuple[float, float, float, float]] = Field(
        default_factory=list, max_length=codec.MAX_HISTORY
    )
    last_control: LastControlIn | None = None
    camera: CameraIn | None = None
    num_goals: int | None = Field(None, ge=1, description="default: the gateway's default_num_goals")
    plan: bool = False
    road_half_width_m: float = Field(3.5, gt=0.0, le=100.0)
    vehicle_id: str = Field(
        "http",
        pattern=ID_PATTERN,
        max_length=codec.MAX_VEHICLE_ID_CHARS - len(codec.HTTP_VEHICLE_PREFIX),
        description=f"the bus sees '{codec.HTTP_VEHICLE_PREFIX}<vehicle_id>' (HTTP never shares a bus vehicle's state)",
    )
    episode_id: str | None = Field(None, pattern=ID_PATTERN, max_length=codec.MAX_EPISODE_ID_CHARS)

    @field_validator("waypoints")
    @classmethod
    def _distinct_consecutive(cls, value: list[tuple[float, float]]) -> list[tuple[float, float]]:
        steps = np.hypot(*np.diff(np.asarray(value, dtype=float), axis=0).T)
        if np.any(steps <= 0.0):
            i = int(np.flatnonzero(steps <= 0.0)[0])
            raise ValueError(f"waypoints {i} and {i + 1} coincide; consecutive waypoints must differ")
        length = float(steps.sum())
        if not length <= codec.MAX_ROUTE_LENGTH_M:
            raise ValueError(f"the route is {length:.6g} m long; at most {codec.MAX_ROUTE_LENGTH_M:g} m")
        return value

    @field_validator("history")
    @classmethod
    def _history_speeds(
        cls, value: list[tuple[float, float, float, float]]
    ) -> list[tuple[float, float, float, float]]:
        for i, (_x, _y, v, _yaw) in enumerate(value):
            if abs(v) > codec.SPEED_LIMIT_MPS:
                raise ValueError(f"history[{i}] speed {v} m/s outside +-{codec.SPEED_LIMIT_MPS}")
        return value


EXAMPLE_PNG_BASE64 = (
    "iVBORw0KGgoAAAANSUhEUgAAAQAAAACQCAIAAABoASLGAAABK0lEQVR42u3TMQ0AAAgEMUDw+x/xwEor4ZLrJAVfjQ"
    "QYAAwABgADgAHAAGAAMAAYAAwABgADgAHAAGAAMAAYAAwABgADgAHAAGAAMAAYAAwABgADgAHAAGAAMAAYAAwABgAD"
    "gAHAAGAAMAAYAAwABgADgAHAAGAAMAAYAAwABsAAYAAwABgADAAGAAOAAcAAYAAwABgADAAGAAOAAcAAYAAwABgADA"
    "AGAAOAAcAAYAAwABgADAAGAAOAAcAAYAAwABgADAAGAAOAAcAAYAAwABgADAAGAAOAAcAAYAAwABgAA4ABwABgADAA"
    "GAAMAAYAA4ABwABgADAAGAAMAAYAA4ABwABgADAAGAAMAAYAA4ABwABgADAAGAAMAAYAA4ABwABgADAAGAAMAHcLx5"
    "oCatEr6kIAAAAASUVORK5CYII="
)
"""A valid request image for the schema's example: base64 of a 256x144 grey PNG (the default
camera's size), so that a client generated from the schema can send its own example."""


class PredictGoalsRequest(PredictGoalsOptions):
    """JSON body of ``POST /v1/predict-goals``: :class:`PredictGoalsOptions` plus the image."""

    model_config = ConfigDict(
        extra="forbid",
        allow_inf_nan=False,
        json_schema_extra={
            "examples": [
                {
                    "image": {"data": EXAMPLE_PNG_BASE64, "encoding": "png"},
                    "waypoints": [[2.0 * k, 0.0] for k in range(10)],
                    "speed_mps": 5.0,
                    "num_goals": 8,
                    "plan": True,
                }
            ]
        },
    )

    image: ImageIn


class MultipartRequest(PredictGoalsOptions):
    """The ``request`` part of a ``multipart/form-data`` call: the options plus, optionally, how
    to read the ``image`` part (``encoding``, and the size for ``rgb8``)."""

    image: ImageMeta | None = None


class GoalOut(BaseModel):
    """One goal hypothesis: Frenet coordinates on the route, the same goal as a world-frame
    state, and its natural-log density under the goal model."""

    s_m: float = Field(..., description="arc length along the route [m]")
    d_m: float = Field(..., description="lateral offset, positive left [m]")
    speed_mps: float = Field(..., description="speed at the goal [m/s]")
    dyaw_rad: float = Field(..., description="goal yaw minus the route heading at s_m [rad]")
    x_m: float
    y_m: float
    yaw_rad: float
    log_prob: float


class ControlOut(BaseModel):
    """First command of the chosen trajectory: normalised and physical."""

    throttle: float = Field(..., description="[0, 1]")
    brake: float = Field(..., description="[0, 1]")
    steer: float = Field(..., description="[-1, 1], positive left")
    accel_mps2: float
    steer_rad: float


class CandidateOut(BaseModel):
    """Summary of one planned candidate (index k aims at ``goals[k]``)."""

    cost: float
    goal_log_prob: float
    max_route_offset_m: float
    admissible: bool
    score: float


class PlanOut(BaseModel):
    """The MPC's plan: the chosen trajectory in full, every candidate summarised.

    ``states`` is ``(N + 1) x [x_m, y_m, speed_mps, yaw_rad]`` from the current state,
    ``controls`` is ``N x [accel_mps2, steer_rad]``, one step every ``dt_s`` seconds.
    """

    chosen: int
    control: ControlOut
    states: list[list[float]]
    controls: list[list[float]]
    dt_s: float
    iterations: int
    converged: bool
    solve_time_ms: float
    candidates: list[CandidateOut]


class ModelVersions(BaseModel):
    """Identifiers of the models that answered (``"untrained"`` for an untrained one)."""

    perception: str
    goal_flow: str


class PredictGoalsResponse(BaseModel):
    """Answer of ``POST /v1/predict-goals``.

    Attributes:
        request_id: the id this request had on the bus (its episode id).
        num_goals: K, ``len(goals)``.
        horizon_s: time from the observation to the goals [s].
        goals: K goals, most likely (highest ``log_prob``) first.
        plan: the MPC's plan when ``plan`` was asked, else ``null``.
        model_version: the perception and goal-flow model versions.
        timings_ms: wall time the gateway spent per stage [ms]: ``decode`` (image and request),
            ``perception``, ``goal_flow``, ``mpc`` (zenoh round trips), ``encode``, ``total``.
        service_timings_ms: the services' own stage timings from the message headers [ms],
            e.g. ``"perception/compute"``.
    """

    request_id: str
    num_goals: int
    horizon_s: float
    goals: list[GoalOut]
    plan: PlanOut | None = None
    model_version: ModelVersions
    timings_ms: dict[str, float]
    service_timings_ms: dict[str, float]


class ErrorBody(BaseModel):
    """What went wrong: a stable ``code`` and a ``message`` that names the field or service.

    Codes: ``malformed`` and ``bad_host`` (400), ``unauthorized`` (401), ``not_found`` (404),
    ``method_not_allowed`` (405), ``payload_too_large`` (413), ``unsupported_media_type`` (415),
    ``invalid_argument`` (422), ``internal`` (500), ``upstream_error`` (502), ``unavailable``
    and ``overloaded`` (503), ``timeout`` (504).
    """

    code: str
    message: str


class ErrorResponse(BaseModel):
    """Body of every error response."""

    error: ErrorBody


class LiveResponse(BaseModel):
    """``GET /v2/health/live``: the process serves HTTP."""

    live: bool = True


class ReadyResponse(BaseModel):
    """``GET /v2/health/ready``: whether every needed service has a live instance.

    Attributes:
        ready: all of ``services`` have at least one instance.
        services: live instance ids per needed service.
        missing: needed services without a live instance.
        message: why not ready (empty when ready).
    """

    ready: bool
    services: dict[str, list[str]]
    missing: list[str]
    message: str = ""
