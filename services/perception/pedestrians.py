r"""Pedestrians found in the image, placed on the ground, painted into the occupancy grid.

Why. The occupancy network (:mod:`services.perception.occupancy`) lifts coarse image features
to the ground before it decides; a pedestrian 10-25 m ahead, 10-20 px tall and 2-5 px wide in
the 256x144 image, is mostly lost on the way: in closed loop a pedestrian crossing from the
left reached p < 0.2 from 18 m until the ego hit it (models/README.md, "Fourteenth round").
This module finds pedestrians where they are large, in the image, and places them with the
camera geometry.

1. **Detection** (:class:`PedestrianNet`, CenterNet-style): the full-resolution image through
   six 3x3 conv/BN/ReLU layers (strides 2, 1, 2, 1, 1, 1; the last two dilated 2 and 4) to a
   stride-4 map with three channels: the logit of "a pedestrian's foot point (the centre of its
   footprint on the ground) projects into this cell", and the foot point's sub-cell offset
   ``(du, dv)`` in cells. :func:`decode_detections` keeps the local maxima (3x3) above a score.
2. **Placement** (:func:`foot_points_to_vehicle`): the foot pixel's ray from the camera meets
   the ground plane ``z = 0`` of the vehicle frame (flat ground around the ego):
   ``p = t + lambda R d`` with ``d = ((u - c_x) / f_x, (v - c_y) / f_y, 1)`` in the optical
   frame, ``R``, ``t`` the mount's rotation and position, ``lambda = -t_z / (R d)_z``.
   :func:`project_ground_points` is its inverse (the training labels).
3. **Painting** (:func:`paint_pedestrians`): every detection marks a disc (``radius_m`` plus
   ``range_growth`` times its range, since a pixel of foot position is more ground far away) as
   occupied at probability ``paint_p`` in every time channel (a pedestrian moves little in 2
   s). One on the *opposing lane* (Frenet offset from the route ``lane_half_width_m < d <=
   3 lane_half_width_m + kerb_margin_m``, left of the ego's lane) is taken to be crossing
   towards the ego's lane: channel ``tau`` also gets the segment its disc sweeps walking
   ``walk_speed_mps * tau`` towards smaller ``d`` (perpendicular to the route). Pedestrians cross
   only at crosswalks, and one that starts from the left is in the opposing lane for seconds
   before it steps into the ego's; without this the planner sees it only then.

Checkpoint: one safetensors file (format ``dgp.pedestrians``, content-hashed ``model_version``),
trained by ``dgp train pedestrians`` (:mod:`training.pedestrians`).
"""

from __future__ import annotations

import math
import os
from dataclasses import asdict, dataclass
from typing import Any

import numpy as np
import torch
from torch import Tensor, nn
from torch.nn import functional as F

from services.core.camera import mount_pose
from services.core.occupancy import OccupancySpec
from services.runtime import checkpoints

__all__ = [
    "CHECKPOINT_FORMAT",
    "PaintSettings",
    "PedestrianNet",
    "PedestrianNetConfig",
    "decode_detections",
    "foot_points_to_vehicle",
    "paint_pedestrians",
    "project_ground_points",
    "route_frenet",
]

CHECKPOINT_FORMAT = "dgp.pedestrians"
CHECKPOINT_FORMAT_VERSION = "1"


@dataclass(frozen=True)
class PedestrianNetConfig:
    """Shape of a :class:`PedestrianNet` and its decoding.

    Attributes:
        image_height_px, image_width_px: the camera image it takes.
        channels: output channels of the six conv layers.
        score_threshold: a local maximum of the heat map counts as a pedestrian from this score
            on (chosen on held-out frames by ``dgp train pedestrians``).
        max_range_m: detections placed farther than this are dropped [m].
    """

    image_height_px: int = 144
    image_width_px: int = 256
    channels: tuple[int, ...] = (16, 24, 32, 32, 48, 48)
    score_threshold: float = 0.4
    max_range_m: float = 40.0

    def __post_init__(self) -> None:
        if len(self.channels) != 6 or min(self.channels) < 1:
            raise ValueError(f"channels must be six positive ints, got {self.channels}")
        if self.image_height_px % 4 or self.image_width_px % 4:
            raise ValueError("image size must be a multiple of 4")
        if not (0.0 < self.score_threshold < 1.0):
            raise ValueError(f"score_threshold must be in (0, 1), got {self.score_threshold}")

    def to_dict(self) -> dict[str, Any]:
        d = asdict(self)
        d["channels"] = list(self.channels)
        return d

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> PedestrianNetConfig:
        d = dict(d)
        d["channels"] = tuple(d["channels"])
        return cls(**d)


def _conv(c_in: int, c_out: int, stride: int = 1, dilation: int = 1) -> nn.Sequential:
    return nn.Sequential(
        nn.Conv2d(c_in, c_out, 3, stride=stride, padding=dilation, dilation=dilation, bias=False),
        nn.BatchNorm2d(c_out),
        nn.ReLU(inplace=True),
    )


class PedestrianNet(nn.Module):
    """Image ``(B, 3, H, W)`` (uint8 or [0, 1]) -> ``(B, 3, H/4, W/4)``: foot-point heat logit and
    sub-cell offset ``(du, dv)`` (module docstring)."""

    stride = 4
    kind = "pedestrians"
    """What it detects: the checkpoint's kind and its version prefix."""
    checkpoint_format = CHECKPOINT_FORMAT
    _MEAN = (0.485, 0.456, 0.406)
    _STD = (0.229, 0.224, 0.225)

    def __init__(self, config: PedestrianNetConfig | None = None) -> None:
        super().__init__()
        self.config = cfg = config or PedestrianNetConfig()
        c = cfg.channels
        self.body = nn.Sequential(
            _conv(3, c[0], 2),
            _conv(c[0], c[1]),
            _conv(c[1], c[2], 2),
            _conv(c[2], c[3]),
            _conv(c[3], c[4], dilation=2),
            _conv(c[4], c[5], dilation=4),
        )
        self.head = nn.Conv2d(c[5], 3, 1)
        nn.init.constant_(self.head.bias, 0.0)
        with torch.no_grad():
            self.head.bias[0] = -4.0  # a rare class: start near p = 0.02
        self.register_buffer("_mean", torch.tensor(self._MEAN).view(1, 3, 1, 1), persistent=False)
        self.register_buffer("_std", torch.tensor(self._STD).view(1, 3, 1, 1), persistent=False)
        self._model_version: str | None = None

    def forward(self, image: Tensor) -> Tensor:
        x = image.float() / 255.0 if image.dtype == torch.uint8 else image.float()
        return self.head(self.body((x - self._mean) / self._std))

    @property
    def model_version(self) -> str:
        """``<kind>-<hash>`` of the config and weights (``pedestrians-...``)."""
        if self._model_version is None:
            self._model_version = checkpoints.content_version(
                self.kind, self.config.to_dict(), checkpoints.state_tensors(self)
            )
        return self._model_version

    def save(self, path: str | os.PathLike[str], *, half: bool = True) -> str:
        """Write the network (float16 weights by default) atomically; returns its version."""
        version = checkpoints.save_checkpoint(
            path,
            checkpoints.state_tensors(self, half),
            format=self.checkpoint_format,
            format_version=CHECKPOINT_FORMAT_VERSION,
            config=self.config.to_dict(),
            prefix=self.kind,
        )
        self._model_version = version
        return version

    @classmethod
    def load(cls, path: str | os.PathLike[str]) -> PedestrianNet:
        """Load a network written by :meth:`save` (eval mode, float32); verifies its content hash."""
        info = checkpoints.read_checkpoint_metadata(
            path, format=cls.checkpoint_format, format_version=CHECKPOINT_FORMAT_VERSION, kind=cls.kind
        )
        net = cls(PedestrianNetConfig.from_dict(info["config"]))
        tensors = checkpoints.load_checkpoint_tensors(path, info, prefix=cls.kind)
        checkpoints.load_state_into(net, tensors, source=path)
        net._model_version = info["model_version"]
        return net.eval()


def decode_detections(out: Tensor, threshold: float, max_detections: int = 32) -> list[np.ndarray]:
    """Per image of ``out (B, 3, h, w)`` (:class:`PedestrianNet` output) the local maxima (3x3) of
    the heat map with ``sigmoid >= threshold``, as ``(n, 3)`` float64 rows ``[u_px, v_px, score]``
    in full-image pixels (cell centre plus offset, times the stride), best first."""
    heat = torch.sigmoid(out[:, 0].float())
    peaks = (heat == F.max_pool2d(heat[:, None], 3, stride=1, padding=1)[:, 0]) & (heat >= threshold)
    stride = PedestrianNet.stride
    result = []
    for b in range(out.shape[0]):
        ii, jj = torch.nonzero(peaks[b], as_tuple=True)
        scores = heat[b, ii, jj]
        order = torch.argsort(scores, descending=True)[:max_detections]
        ii, jj, scores = ii[order], jj[order], scores[order]
        u = (jj.float() + 0.5 + out[b, 1, ii, jj].float()) * stride
        v = (ii.float() + 0.5 + out[b, 2, ii, jj].float()) * stride
        result.append(torch.stack([u, v, scores], dim=-1).double().numpy().reshape(-1, 3))
    return result


def project_ground_points(points_vehicle: np.ndarray, camera: Any) -> tuple[np.ndarray, np.ndarray]:
    """Vehicle-frame points ``(n, 3)`` [m] -> pixels ``(n, 2)`` and optical depth ``(n,)`` [m]
    (pixels NaN where the depth is not positive). The same pinhole as
    :func:`services.perception.oft.project_vehicle_points`, in numpy."""
    r_vo, t = mount_pose(camera)
    p = (np.asarray(points_vehicle, dtype=float).reshape(-1, 3) - t) @ r_vo
    depth = p[:, 2]
    with np.errstate(divide="ignore", invalid="ignore"):
        u = float(camera.fx_px) * p[:, 0] / depth + float(camera.cx_px)
        v = float(camera.fy_px) * p[:, 1] / depth + float(camera.cy_px)
    uv = np.stack([u, v], axis=-1)
    uv[depth <= 1e-6] = np.nan
    return uv, depth


def foot_points_to_vehicle(uv: np.ndarray, camera: Any) -> tuple[np.ndarray, np.ndarray]:
    """Pixels ``(n, 2)`` -> where their rays meet the ground ``z = 0``: ``(n, 2)`` vehicle-frame
    ``(x, y)`` [m] and a validity mask (the ray points down and meets the ground ahead of the
    camera); invalid rows are NaN."""
    uv = np.asarray(uv, dtype=float).reshape(-1, 2)
    r_vo, t = mount_pose(camera)
    rays = np.stack(
        [
            (uv[:, 0] - float(camera.cx_px)) / float(camera.fx_px),
            (uv[:, 1] - float(camera.cy_px)) / float(camera.fy_px),
            np.ones(len(uv)),
        ],
        axis=-1,
    )
    d = rays @ r_vo.T
    valid = d[:, 2] < -1e-9
    lam = np.where(valid, -t[2] / np.where(valid, d[:, 2], -1.0), np.nan)
    xy = t[None, :2] + lam[:, None] * d[:, :2]
    valid &= xy[:, 0] > 0.0
    xy[~valid] = np.nan
    return xy, valid


def route_frenet(points_xy: np.ndarray, route_xy: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Closest-point projection of ``points_xy (n, 2)`` on the polyline ``route_xy (P, 2)`` (same
    frame): arc length ``s (n,)`` [m], signed offset ``d (n,)`` [m] (+ left of the direction of
    travel) and the unit tangent ``(n, 2)`` of the segment found."""
    pts = np.asarray(points_xy, dtype=float).reshape(-1, 2)
    route = np.asarray(route_xy, dtype=float).reshape(-1, 2)
    if len(route) < 2:
        raise ValueError("the route needs at least two points")
    a, b = route[:-1], route[1:]
    seg = b - a
    length = np.linalg.norm(seg, axis=-1)
    keep = length > 1e-9
    a, seg, length = a[keep], seg[keep], length[keep]
    if len(a) == 0:
        raise ValueError("the route's points coincide")
    start_s = np.concatenate([[0.0], np.cumsum(length)[:-1]])
    rel = pts[:, None, :] - a[None]
    f = np.clip((rel * seg[None]).sum(-1) / (length**2)[None], 0.0, 1.0)
    closest = a[None] + f[..., None] * seg[None]
    dist = np.linalg.norm(pts[:, None, :] - closest, axis=-1)
    k = np.argmin(dist, axis=1)
    rows = np.arange(len(pts))
    tangent = seg[k] / length[k, None]
    rel_k = rel[rows, k]
    d = tangent[:, 0] * rel_k[:, 1] - tangent[:, 1] * rel_k[:, 0]
    s = start_s[k] + f[rows, k] * length[k]
    return s, d, tangent


@dataclass(frozen=True)
class PaintSettings:
    """How detections enter the occupancy grid (module docstring, step 3).

    Attributes:
        paint_p: probability painted on a detection's cells.
        radius_m: disc radius around a detection [m] (a pedestrian is 0.5 x 0.6 m).
        range_growth: the radius grows by this times the detection's range [m/m].
        walk_speed_mps: assumed walking speed of a crossing pedestrian [m/s] (0: no sweep).
        kerb_margin_m: the opposing lane counts this far past its far edge [m].
    """

    paint_p: float = 0.9
    radius_m: float = 0.5
    range_growth: float = 0.03
    walk_speed_mps: float = 1.5
    kerb_margin_m: float = 0.5


def _disc(
    probs: np.ndarray, spec: OccupancySpec, channel: int, x: float, y: float, r: float, p: float
) -> None:
    """``probs[channel] = max(probs[channel], p)`` on the cells whose centres lie within ``r`` of ``(x, y)``."""
    res = spec.resolution_m
    i0, i1 = int(math.floor((x - r - spec.x_min_m) / res)), int(math.ceil((x + r - spec.x_min_m) / res))
    j0, j1 = int(math.floor((y - r - spec.y_min_m) / res)), int(math.ceil((y + r - spec.y_min_m) / res))
    i0, j0 = max(i0, 0), max(j0, 0)
    i1, j1 = min(i1, spec.nx - 1), min(j1, spec.ny - 1)
    if i0 > i1 or j0 > j1:
        return
    xs = spec.x_min_m + (np.arange(i0, i1 + 1) + 0.5) * res
    ys = spec.y_min_m + (np.arange(j0, j1 + 1) + 0.5) * res
    inside = (xs[:, None] - x) ** 2 + (ys[None, :] - y) ** 2 <= r * r
    block = probs[channel, i0 : i1 + 1, j0 : j1 + 1]
    np.maximum(block, np.where(inside, p, 0.0), out=block)


def paint_pedestrians(
    probs: np.ndarray | None,
    spec: OccupancySpec,
    points_xy: np.ndarray,
    route_xy: np.ndarray,
    lane_half_width_m: float,
    settings: PaintSettings | None = None,
    extra_radius_m: np.ndarray | None = None,
) -> np.ndarray:
    """``probs (C, X, Y)`` (a copy; zeros when None) with the pedestrians at ``points_xy (n, 2)``
    (vehicle frame [m]) painted in, the crossing ones swept towards the ego's lane (module
    docstring). ``route_xy (P, 2)``: the route ahead in the vehicle frame; ``lane_half_width_m``:
    half the ego lane's width [m]; ``extra_radius_m (n,)``: added to each point's disc radius
    (a tracked pedestrian's uncertainty, :mod:`services.perception.pedestrian_tracks`; zeros
    when None)."""
    cfg = settings or PaintSettings()
    out = (
        np.zeros(spec.shape, dtype=np.float32)
        if probs is None
        else np.array(probs, dtype=np.float32, copy=True)
    )
    pts = np.asarray(points_xy, dtype=float).reshape(-1, 2)
    extra = (
        np.zeros(len(pts)) if extra_radius_m is None else np.asarray(extra_radius_m, dtype=float).reshape(-1)
    )
    if len(extra) != len(pts):
        raise ValueError(f"extra_radius_m has {len(extra)} values for {len(pts)} points")
    finite = np.isfinite(pts).all(axis=1) & np.isfinite(extra)
    pts, extra = pts[finite], extra[finite]
    if len(pts) == 0:
        return out
    try:
        _, d, tangent = route_frenet(pts, route_xy)
    except ValueError:
        d, tangent = np.full(len(pts), np.nan), np.zeros((len(pts), 2))
    far_edge = 3.0 * lane_half_width_m + cfg.kerb_margin_m
    for (x, y), di, tan, grow in zip(pts, d, tangent, extra, strict=True):
        r = cfg.radius_m + cfg.range_growth * math.hypot(x, y) + grow
        crossing = cfg.walk_speed_mps > 0.0 and lane_half_width_m < di <= far_edge
        right = np.array([tan[1], -tan[0]])  # towards smaller d
        for ch, tau in enumerate(spec.times_s):
            _disc(out, spec, ch, x, y, r, cfg.paint_p)
            if crossing and tau > 0.0:
                reach = cfg.walk_speed_mps * tau
                for step in np.arange(spec.resolution_m, reach + 1e-9, spec.resolution_m):
                    _disc(out, spec, ch, x + right[0] * step, y + right[1] * step, r, cfg.paint_p)
    return out
