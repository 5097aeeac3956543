"""Typed client of the DGP gateway's HTTP API (httpx), and the waypoint file reader.

>>> with GatewayClient("http://127.0.0.1:8080") as gw:          # doctest: +SKIP
...     out = gw.predict_goals(image_rgb, waypoints, speed_mps=5.0, num_goals=8, plan=True)
...     out.cartesian.shape, out.plan.control.throttle
((8, 4), 0.31)

Conventions are the gateway's (``docs/http.md``): waypoints ``(P, 2)`` ``[x_m, y_m]`` in the frame
of the ego pose (default: the vehicle frame, x forward, y left), goals as Frenet
``[s_m, d_m, speed_mps, dyaw_rad]`` and Cartesian ``[x_m, y_m, speed_mps, yaw_rad]`` with their
natural-log density. Errors come back as :class:`GatewayError` with the server's ``code`` and
``message``. Of the services it imports only the camera's field list (:mod:`services.core.camera`,
pure maths, no messaging).
"""

from __future__ import annotations

import base64
import dataclasses
import io
import json
import re
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import httpx
import numpy as np

from services.core.camera import CAMERA_FIELDS

__all__ = [
    "DEFAULT_URL",
    "CAMERA_FIELDS",
    "GatewayError",
    "Goal",
    "Control",
    "Candidate",
    "PlanResult",
    "Prediction",
    "ReadyStatus",
    "GatewayClient",
    "load_waypoints",
    "parse_waypoints",
    "encode_png",
]

DEFAULT_URL = "http://127.0.0.1:8080"
"""Where ``dgp up`` serves the gateway."""

PREDICT_PATH = "/v1/predict-goals"


class GatewayError(Exception):
    """The gateway answered an error, or could not be reached.

    Attributes:
        status: HTTP status (0 when no HTTP answer came: connection refused, timeout).
        code: the error body's ``code`` (``"connection"``/``"timeout"`` for transport failures,
            ``"bad_response"`` for an answer that is not the documented JSON).
        message: the error body's ``message``.
    """

    def __init__(self, status: int, code: str, message: str) -> None:
        super().__init__(f"{status or 'no answer'} {code}: {message}")
        self.status = status
        self.code = code
        self.message = message


def _float(d: Mapping[str, Any], key: str) -> float:
    try:
        return float(d[key])
    except (KeyError, TypeError, ValueError):
        raise GatewayError(200, "bad_response", f"missing or non-numeric field {key!r}") from None


@dataclass(frozen=True)
class Goal:
    """One goal hypothesis: Frenet ``(s_m, d_m, speed_mps, dyaw_rad)``, Cartesian
    ``(x_m, y_m, yaw_rad)`` (same speed) and the natural-log density ``log_prob``."""

    s_m: float
    d_m: float
    speed_mps: float
    dyaw_rad: float
    x_m: float
    y_m: float
    yaw_rad: float
    log_prob: float

    @classmethod
    def from_json(cls, d: Mapping[str, Any]) -> Goal:
        return cls(**{f.name: _float(d, f.name) for f in dataclasses.fields(cls)})


@dataclass(frozen=True)
class Control:
    """First command of the chosen trajectory: normalised ``throttle``/``brake`` in [0, 1],
    ``steer`` in [-1, 1], and the physical ``accel_mps2`` [m/s^2], ``steer_rad`` [rad]."""

    throttle: float
    brake: float
    steer: float
    accel_mps2: float
    steer_rad: float

    @classmethod
    def from_json(cls, d: Mapping[str, Any]) -> Control:
        return cls(**{f.name: _float(d, f.name) for f in dataclasses.fields(cls)})


@dataclass(frozen=True)
class Candidate:
    """Summary of one planned candidate (candidate ``k`` aims at goal ``k``)."""

    cost: float
    goal_log_prob: float
    max_route_offset_m: float
    admissible: bool
    score: float

    @classmethod
    def from_json(cls, d: Mapping[str, Any]) -> Candidate:
        return cls(
            cost=_float(d, "cost"),
            goal_log_prob=_float(d, "goal_log_prob"),
            max_route_offset_m=_float(d, "max_route_offset_m"),
            admissible=bool(d.get("admissible", False)),
            score=_float(d, "score"),
        )


@dataclass(frozen=True)
class PlanResult:
    """The MPC's plan.

    Attributes:
        chosen: index of the chosen candidate (and of the goal it aims at).
        control: its first command.
        states: ``(N + 1, 4)`` ``[x_m, y_m, speed_mps, yaw_rad]`` of the chosen trajectory.
        controls: ``(N, 2)`` ``[accel_mps2, steer_rad]``.
        dt_s: step length [s].
        iterations, converged, solve_time_ms: solver status.
        candidates: every candidate's cost, admissibility and score.
    """

    chosen: int
    control: Control
    states: np.ndarray
    controls: np.ndarray
    dt_s: float
    iterations: int
    converged: bool
    solve_time_ms: float
    candidates: tuple[Candidate, ...]

    @classmethod
    def from_json(cls, d: Mapping[str, Any]) -> PlanResult:
        try:
            states = np.asarray(d["states"], dtype=float).reshape(-1, 4)
            controls = np.asarray(d["controls"], dtype=float).reshape(-1, 2)
            return cls(
                chosen=int(d["chosen"]),
                control=Control.from_json(d["control"]),
                states=states,
                controls=controls,
                dt_s=_float(d, "dt_s"),
                iterations=int(d["iterations"]),
                converged=bool(d["converged"]),
                solve_time_ms=_float(d, "solve_time_ms"),
                candidates=tuple(Candidate.from_json(c) for c in d["candidates"]),
            )
        except (KeyError, TypeError, ValueError) as exc:
            raise GatewayError(200, "bad_response", f"plan: {exc}") from None


@dataclass(frozen=True)
class Prediction:
    """Answer of ``POST /v1/predict-goals``.

    Attributes:
        request_id: the request's id on the bus.
        goals: K goals, most likely first.
        horizon_s: time from the observation to the goals [s].
        plan: the plan when it was asked for, else ``None``.
        model_version: ``{"perception": ..., "goal_flow": ...}``.
        timings_ms: the gateway's per-stage wall times [ms] (``total`` included).
        service_timings_ms: the services' own stage timings [ms].
        raw: the JSON body as received.
    """

    request_id: str
    goals: tuple[Goal, ...]
    horizon_s: float
    plan: PlanResult | None
    model_version: dict[str, str]
    timings_ms: dict[str, float]
    service_timings_ms: dict[str, float]
    raw: dict[str, Any] = dataclasses.field(repr=False, compare=False, default_factory=dict)

    @property
    def frenet(self) -> np.ndarray:
        """``(K, 4)`` goals ``[s_m, d_m, speed_mps, dyaw_rad]``."""
        return np.array([[g.s_m, g.d_m, g.speed_mps, g.dyaw_rad] for g in self.goals]).reshape(-1, 4)

    @property
    def cartesian(self) -> np.ndarray:
        """``(K, 4)`` goals as states ``[x_m, y_m, speed_mps, yaw_rad]``."""
        return np.array([[g.x_m, g.y_m, g.speed_mps, g.yaw_rad] for g in self.goals]).reshape(-1, 4)

    @property
    def log_prob(self) -> np.ndarray:
        """``(K,)`` natural-log densities."""
        return np.array([g.log_prob for g in self.goals])

    @classmethod
    def from_json(cls, d: Mapping[str, Any]) -> Prediction:
        """Parse the response body; :class:`GatewayError` (``bad_response``) if it is not one."""
        if not isinstance(d, Mapping):
            raise GatewayError(200, "bad_response", "the response body is not a JSON object")
        try:
            goals = tuple(Goal.from_json(g) for g in d["goals"])
            plan = None if d.get("plan") is None else PlanResult.from_json(d["plan"])
            return cls(
                request_id=str(d.get("request_id", "")),
                goals=goals,
                horizon_s=_float(d, "horizon_s"),
                plan=plan,
                model_version={str(k): str(v) for k, v in dict(d.get("model_version") or {}).items()},
                timings_ms={str(k): float(v) for k, v in dict(d.get("timings_ms") or {}).items()},
                service_timings_ms={
                    str(k): float(v) for k, v in dict(d.get("service_timings_ms") or {}).items()
                },
                raw=dict(d),
            )
        except (KeyError, TypeError, ValueError) as exc:
            raise GatewayError(200, "bad_response", f"unexpected response: {exc}") from None


@dataclass(frozen=True)
class ReadyStatus:
    """``GET /v2/health/ready``: ``ready``, live instances per needed service, what is missing."""

    ready: bool
    services: dict[str, list[str]]
    missing: list[str]
    message: str = ""


def encode_png(image_rgb: np.ndarray) -> bytes:
    """``(H, W, 3)`` uint8 RGB -> PNG file bytes."""
    from PIL import Image

    img = np.asarray(image_rgb)
    if img.ndim != 3 or img.shape[2] != 3 or img.dtype != np.uint8:
        raise ValueError(f"image must be (H, W, 3) uint8, got {img.shape} {img.dtype}")
    buf = io.BytesIO()
    Image.fromarray(img).save(buf, format="PNG")
    return buf.getvalue()


def _camera_dict(camera: Any) -> dict[str, Any]:
    if isinstance(camera, Mapping):
        unknown = set(camera) - set(CAMERA_FIELDS)
        if unknown:
            raise ValueError(f"unknown camera field(s) {sorted(unknown)}; known: {', '.join(CAMERA_FIELDS)}")
        return dict(camera)
    return {name: getattr(camera, name) for name in CAMERA_FIELDS}


_SPLIT_RE = re.compile(r"[,;\s]+")


def parse_waypoints(text: str, source: str = "waypoints") -> np.ndarray:
    """Waypoints ``(P, 2)`` ``[x_m, y_m]`` from text.

    Accepted: JSON (a list of ``[x, y]`` pairs, a list of ``{"x_m": .., "y_m": ..}`` objects, or an
    object with such a list under ``"waypoints"``), or text with two columns per line separated
    by commas, semicolons or whitespace (CSV); ``#`` starts a comment; a first line that is not
    numeric is a header. Raises ``ValueError`` naming ``source`` and the line.

    >>> parse_waypoints("x,y\\n0,0\\n2,0.5\\n")
    array([[0. , 0. ],
           [2. , 0.5]])
    """
    stripped = text.strip()
    if not stripped:
        raise ValueError(f"{source}: empty")
    if stripped[0] in "[{":
        try:
            data = json.loads(stripped)
        except json.JSONDecodeError as exc:
            raise ValueError(f"{source}: not valid JSON: {exc}") from None
        if isinstance(data, Mapping):
            if "waypoints" not in data:
                raise ValueError(f"{source}: a JSON object needs a 'waypoints' list")
            data = data["waypoints"]
        if not isinstance(data, list):
            raise ValueError(f"{source}: expected a JSON list of [x, y] pairs")
        rows = []
        for i, item in enumerate(data):
            if isinstance(item, Mapping):
                item = [item.get("x_m", item.get("x")), item.get("y_m", item.get("y"))]
            if not isinstance(item, list | tuple) or len(item) != 2:
                raise ValueError(f"{source}: item {i} is not an [x, y] pair: {item!r}")
            try:
                rows.append([float(item[0]), float(item[1])])
            except (TypeError, ValueError):
                raise ValueError(f"{source}: item {i} is not numeric: {item!r}") from None
        pts = np.asarray(rows, dtype=float).reshape(-1, 2)
    else:
        rows = []
        first = True
        for lineno, line in enumerate(text.splitlines(), start=1):
            body = line.split("#", 1)[0].strip()
            if not body:
                continue
            cells = [c for c in _SPLIT_RE.split(body) if c]
            try:
                values = [float(c) for c in cells]
            except ValueError:
                if first:  # a header line
                    first = False
                    continue
                raise ValueError(f"{source}:{lineno}: not numeric: {line.strip()!r}") from None
            first = False
            if len(values) != 2:
                raise ValueError(f"{source}:{lineno}: expected 2 columns (x, y), got {len(values)}")
            rows.append(values)
        pts = np.asarray(rows, dtype=float).reshape(-1, 2)
    if pts.shape[0] < 2:
        raise ValueError(f"{source}: need at least 2 waypoints, got {pts.shape[0]}")
    if not np.isfinite(pts).all():
        raise ValueError(f"{source}: waypoints must be finite")
    return pts


def load_waypoints(path: str | Path) -> np.ndarray:
    """:func:`parse_waypoints` of a file's contents."""
    p = Path(path)
    return parse_waypoints(p.read_text(encoding="utf-8"), str(p))


class GatewayClient:
    """Blocking client of one gateway.

    Args:
        url: base URL, e.g. ``http://127.0.0.1:8080``.
        api_key: sent as ``X-API-Key`` when given.
        timeout_s: per-request timeout [s].
        transport: an ``httpx`` transport (tests: ``httpx.MockTransport``); default: TCP.
    """

    def __init__(
        self,
        url: str = DEFAULT_URL,
        *,
        api_key: str | None = None,
        timeout_s: float = 10.0,
        transport: httpx.BaseTransport | None = None,
    ) -> None:
        headers = {"X-API-Key": api_key} if api_key else {}
        self.url = url.rstrip("/")
        self._http = httpx.Client(base_url=self.url, headers=headers, timeout=timeout_s, transport=transport)

    def close(self) -> None:
        """Close the connection pool."""
        self._http.close()

    def __enter__(self) -> GatewayClient:
        return self

    def __exit__(self, *_exc: object) -> None:
        self.close()

    # ------------------------------------------------------------------ requests

    def build_request(
        self,
        waypoints: np.ndarray | Sequence[Sequence[float]],
        speed_mps: float,
        *,
        num_goals: int | None = None,
        plan: bool = False,
        target_speed_mps: float | None = None,
        camera: Any = None,
        ego_pose: tuple[float, float, float] | None = None,
        history: np.ndarray | Sequence[Sequence[float]] | None = None,
        road_half_width_m: float | None = None,
        vehicle_id: str | None = None,
        episode_id: str | None = None,
    ) -> dict[str, Any]:
        """The JSON options (everything but the image) of a predict-goals request."""
        pts = np.asarray(waypoints, dtype=float)
        if pts.ndim != 2 or pts.shape[1] != 2:
            raise ValueError(f"waypoints must be (P, 2), got shape {pts.shape}")
        body: dict[str, Any] = {"waypoints": pts.tolist(), "speed_mps": float(speed_mps), "plan": bool(plan)}
        optional = {
            "num_goals": None if num_goals is None else int(num_goals),
            "target_speed_mps": None if target_speed_mps is None else float(target_speed_mps),
            "camera": None if camera is None else _camera_dict(camera),
            "road_half_width_m": None if road_half_width_m is None else float(road_half_width_m),
            "vehicle_id": vehicle_id,
            "episode_id": episode_id,
        }
        body.update({k: v for k, v in optional.items() if v is not None})
        if ego_pose is not None:
            x, y, yaw = (float(v) for v in ego_pose)
            body["ego"] = {"x_m": x, "y_m": y, "yaw_rad": yaw}
        if history is not None:
            body["history"] = np.asarray(history, dtype=float).reshape(-1, 4).tolist()
        return body

    def predict_goals(
        self,
        image: np.ndarray | bytes | str | Path,
        waypoints: np.ndarray | Sequence[Sequence[float]],
        speed_mps: float,
        *,
        multipart: bool = False,
        raw_rgb: bool = False,
        **options: Any,
    ) -> Prediction:
        """Goals (and, with ``plan=True``, a plan) for one image and route.

        Args:
            image: ``(H, W, 3)`` uint8 RGB array (sent as PNG, or as raw rows with ``raw_rgb``),
                PNG/JPEG file bytes, or the path of such a file.
            waypoints: ``(P, 2)`` ``[x_m, y_m]``.
            speed_mps: ego speed [m/s].
            multipart: upload as ``multipart/form-data`` instead of JSON with base64.
            raw_rgb: send an array as raw RGB rows (``rgb8``) instead of PNG.
            **options: :meth:`build_request` keywords (``num_goals``, ``plan``, ``camera``, ...).

        Raises:
            GatewayError: the server's error (status, code, message) or a transport failure.
        """
        body = self.build_request(waypoints, speed_mps, **options)
        meta: dict[str, Any] = {}
        if isinstance(image, str | Path):
            data = Path(image).read_bytes()
        elif isinstance(image, bytes | bytearray | memoryview):
            data = bytes(image)
        else:
            arr = np.asarray(image)
            if raw_rgb:
                if arr.ndim != 3 or arr.shape[2] != 3 or arr.dtype != np.uint8:
                    raise ValueError(f"image must be (H, W, 3) uint8, got {arr.shape} {arr.dtype}")
                data = np.ascontiguousarray(arr).tobytes()
                meta = {"encoding": "rgb8", "width_px": int(arr.shape[1]), "height_px": int(arr.shape[0])}
            else:
                data = encode_png(arr)
                meta = {"encoding": "png"}
        if multipart:
            if meta:
                body["image"] = meta
            files = {"image": ("image", data, "application/octet-stream")}
            return Prediction.from_json(self._post(files=files, data={"request": json.dumps(body)}))
        body["image"] = {"data": base64.b64encode(data).decode("ascii"), **meta}
        return Prediction.from_json(self._post(json=body))

    def live(self) -> bool:
        """Whether ``GET /v2/health/live`` answers 200."""
        try:
            return self._http.get("/v2/health/live").status_code == 200
        except httpx.HTTPError:
            return False

    def ready(self) -> ReadyStatus:
        """``GET /v2/health/ready`` (200 or 503 both carry the status)."""
        response = self._send("GET", "/v2/health/ready")
        if response.status_code not in (200, 503):
            raise self._error(response)
        d = self._json(response)
        return ReadyStatus(
            ready=bool(d.get("ready")),
            services={str(k): [str(i) for i in v] for k, v in dict(d.get("services") or {}).items()},
            missing=[str(m) for m in d.get("missing") or []],
            message=str(d.get("message", "")),
        )

    # ------------------------------------------------------------------ plumbing

    def _send(self, method: str, path: str, **kwargs: Any) -> httpx.Response:
        try:
            return self._http.request(method, path, **kwargs)
        except httpx.TimeoutException as exc:
            raise GatewayError(0, "timeout", f"{self.url}{path}: no answer in time ({exc})") from None
        except httpx.HTTPError as exc:
            raise GatewayError(0, "connection", f"{self.url}{path}: {exc}") from None

    def _post(self, **kwargs: Any) -> dict[str, Any]:
        response = self._send("POST", PREDICT_PATH, **kwargs)
        if response.status_code != 200:
            raise self._error(response)
        return self._json(response)

    @staticmethod
    def _json(response: httpx.Response) -> dict[str, Any]:
        try:
            data = response.json()
        except ValueError:
            raise GatewayError(response.status_code, "bad_response", response.text[:200]) from None
        if not isinstance(data, dict):
            raise GatewayError(response.status_code, "bad_response", "the response body is not a JSON object")
        return data

    @staticmethod
    def _error(response: httpx.Response) -> GatewayError:
        try:
            err = response.json()["error"]
            return GatewayError(response.status_code, str(err["code"]), str(err["message"]))
        except (ValueError, KeyError, TypeError):
            return GatewayError(
                response.status_code, "bad_response", response.text[:200] or response.reason_phrase
            )
