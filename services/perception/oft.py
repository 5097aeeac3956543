r"""Camera geometry in torch and the orthographic feature transform (OFT, Roddick et al. 2018).

Frames (the same as ``clients.sim.scene`` / ``clients.sim.render.geometry``, re-implemented here
because services never import clients; ``tests/unit/test_perception_oft.py`` checks the two agree):

* vehicle: origin at the rear-axle centre on the ground, x forward, y left, z up [m];
* camera body: x forward, y left, z up, mounted at ``t = (mount_x_m, mount_y_m, mount_z_m)``
  with ``R_vehicle_body = Rz(yaw) @ Ry(pitch) @ Rx(roll)`` of the mount angles, where a
  **positive pitch looks down** (``Ry(p) e_x = (cos p, 0, -sin p)``);
* optical (OpenCV): x right, y down, z forward: ``p_body = R_BODY_FROM_OPTICAL @ p_opt``;
* pinhole: ``u = fx X / Z + cx``, ``v = fy Y / Z + cy`` [px], pixel centres at integers.

So a vehicle-frame point ``p`` has optical coordinates
``p_opt = (R_vehicle_body @ R_BODY_FROM_OPTICAL)^T (p - t)``.

**BEV grid.** Cell ``(i, j)`` of a :class:`BevGrid` covers ``x in [x_min + i r, x_min + (i+1) r)``
(forward) and ``y in [y_min + j r, y_min + (j+1) r)`` (lateral, +y = left); BEV tensors are laid
out ``(B, C, X, Y)`` with ``X`` rows along x and ``Y`` columns along y.

**OFT.** Every cell and height layer ``k`` (``z in [z_k, z_{k+1}]``) is a voxel box; its 8 corners
are projected into the image and the box's projected bounding rectangle, rescaled to the feature
map (``a = (u + 0.5) W_f / width_px``, ``b = (v + 0.5) H_f / height_px``: feature pixel ``(r, c)``
covers ``[c, c+1) x [r, r+1)``) and clipped to it, is averaged with the integral image
``S[r, c] = sum_{r' < r, c' < c} f[r', c']``:

.. math::
    g_k(x, y) = \frac{S(b_1, a_1) - S(b_0, a_1) - S(b_1, a_0) + S(b_0, a_0)}{(a_1 - a_0)(b_1 - b_0)},

with ``S`` interpolated bilinearly at fractional corners (the exact integral of the
piecewise-constant feature map). Voxels with a corner closer than ``min_depth_m`` to the camera
plane, or whose clipped rectangle is empty, are invisible and give 0. Roddick collapses the
height axis with a learned linear map ``h = sum_k W_k g_k``; because the box average is linear
in ``f``, :class:`OrthographicFeatureTransform` takes the per-layer features ``W_k f`` (a 1x1
convolution on the small image feature map, done by the caller) and returns
``h(x, y) = sum_k OFT_k(W_k f)``, the same value at a fraction of the cost.

The four (bilinear: sixteen) integral-image lookups of every visible voxel, their signs and
``1 / area`` are fused into one sparse ``(cells x lattice)`` matrix per camera and feature-map
size, built once in float64 and cached (LRU) on the camera's parameters; the forward pass is
one ``cumsum`` pair and one ``embedding_bag`` (gather + weighted sum) in float32.

Example:
    >>> cam = CameraBatch.from_infos([dict(fx_px=128.0, fy_px=128.0, cx_px=127.5, cy_px=71.5,
    ...     width_px=256, height_px=144, mount_x_m=1.5, mount_z_m=1.4)])
    >>> uv, depth = project_vehicle_points(torch.tensor([[[11.5, 0.0, 0.0]]], dtype=torch.float64), cam)
    >>> [round(float(c), 3) for c in uv[0, 0]], float(depth[0, 0])
    ([127.5, 89.42], 10.0)
"""

from __future__ import annotations

import itertools
from collections import OrderedDict
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, fields
from typing import Any

import torch
import torch.nn.functional as F
from torch import Tensor, nn

from services.core.camera import CAMERA_FIELDS

__all__ = [
    "BevGrid",
    "CameraBatch",
    "OftPlan",
    "OrthographicFeatureTransform",
    "as_camera_batch",
    "rotation_from_euler",
    "body_from_optical",
    "vehicle_to_optical",
    "project_vehicle_points",
]

_CAMERA_DEFAULTS = {"mount_y_m": 0.0, "mount_yaw_rad": 0.0, "mount_pitch_rad": 0.0, "mount_roll_rad": 0.0}


# --------------------------------------------------------------------------------- BEV grid
@dataclass(frozen=True)
class BevGrid:
    """Top-down grid in the vehicle frame.

    Attributes:
        x_min_m, x_max_m: forward extent [m] (cells along x: ``X = (x_max - x_min) / resolution``).
        y_min_m, y_max_m: lateral extent [m], +y to the left.
        resolution_m: cell side [m].
    """

    x_min_m: float = 0.0
    x_max_m: float = 40.0
    y_min_m: float = -20.0
    y_max_m: float = 20.0
    resolution_m: float = 0.5

    def __post_init__(self) -> None:
        if not self.resolution_m > 0.0:
            raise ValueError(f"resolution_m must be > 0, got {self.resolution_m}")
        for lo, hi, axis in ((self.x_min_m, self.x_max_m, "x"), (self.y_min_m, self.y_max_m, "y")):
            cells = (hi - lo) / self.resolution_m
            if not cells >= 1 or abs(cells - round(cells)) > 1e-6:
                raise ValueError(f"{axis} extent [{lo}, {hi}] must be a positive multiple of the resolution")

    @property
    def nx(self) -> int:
        """Number of cells along x (forward)."""
        return round((self.x_max_m - self.x_min_m) / self.resolution_m)

    @property
    def ny(self) -> int:
        """Number of cells along y (lateral)."""
        return round((self.y_max_m - self.y_min_m) / self.resolution_m)

    def x_edges(self, dtype: torch.dtype = torch.float64) -> Tensor:
        """``(X + 1,)`` cell boundaries along x [m]."""
        return self.x_min_m + self.resolution_m * torch.arange(self.nx + 1, dtype=dtype)

    def y_edges(self, dtype: torch.dtype = torch.float64) -> Tensor:
        """``(Y + 1,)`` cell boundaries along y [m]."""
        return self.y_min_m + self.resolution_m * torch.arange(self.ny + 1, dtype=dtype)

    def cell_of(self, x_m: Tensor, y_m: Tensor) -> tuple[Tensor, Tensor, Tensor]:
        """Cell indices ``(i, j)`` (int64) of points and a mask of those inside the grid."""
        i = torch.floor((x_m - self.x_min_m) / self.resolution_m)
        j = torch.floor((y_m - self.y_min_m) / self.resolution_m)
        inside = (i >= 0) & (i < self.nx) & (j >= 0) & (j < self.ny)
        return i.nan_to_num(-1).long(), j.nan_to_num(-1).long(), inside


# --------------------------------------------------------------------------- camera values
@dataclass(frozen=True)
class CameraBatch:
    """Camera intrinsics and mounts of a batch, each field a ``(B,)`` tensor (units as in
    :data:`CAMERA_FIELDS`: pixels, metres, radians). Build with :meth:`from_infos` or
    :func:`as_camera_batch`; it is data, not a module, so one model serves any camera."""

    width_px: Tensor
    height_px: Tensor
    fx_px: Tensor
    fy_px: Tensor
    cx_px: Tensor
    cy_px: Tensor
    mount_x_m: Tensor
    mount_y_m: Tensor
    mount_z_m: Tensor
    mount_yaw_rad: Tensor
    mount_pitch_rad: Tensor
    mount_roll_rad: Tensor

    def __post_init__(self) -> None:
        values = [
            torch.as_tensor(getattr(self, name), dtype=torch.float64).reshape(-1) for name in CAMERA_FIELDS
        ]
        sizes = {v.shape[0] for v in values}
        if len(sizes) != 1:
            raise ValueError(f"camera fields have different batch sizes {sorted(sizes)}")
        table = torch.stack(values, dim=-1)
        if not bool(torch.isfinite(table).all()):
            raise ValueError("camera parameters must be finite")
        if bool((table[:, :4] <= 0).any()):
            raise ValueError("camera width, height, fx and fy must be > 0")
        for name, v in zip(CAMERA_FIELDS, values, strict=True):
            object.__setattr__(self, name, v)

    def __len__(self) -> int:
        return int(self.fx_px.shape[0])

    @classmethod
    def from_infos(cls, cameras: Sequence[Any]) -> CameraBatch:
        """From objects with the :data:`CAMERA_FIELDS` attributes (``clients.sim.scene.CameraInfo``,
        the codec's ``CameraModel``) or mappings with those keys (mount angles and ``mount_y_m``
        default to 0)."""
        if len(cameras) == 0:
            raise ValueError("need at least one camera")
        columns: dict[str, list[float]] = {name: [] for name in CAMERA_FIELDS}
        for cam in cameras:
            for name in CAMERA_FIELDS:
                if isinstance(cam, Mapping):
                    value = cam.get(name, _CAMERA_DEFAULTS.get(name))
                else:
                    value = getattr(cam, name, _CAMERA_DEFAULTS.get(name))
                if value is None:
                    raise ValueError(f"camera is missing {name!r}")
                columns[name].append(float(value))
        return cls(**{name: torch.tensor(v, dtype=torch.float64) for name, v in columns.items()})

    def table(self) -> Tensor:
        """``(B, 12)`` float64 parameters in :data:`CAMERA_FIELDS` order."""
        return torch.stack([getattr(self, name) for name in CAMERA_FIELDS], dim=-1)

    def select(self, index: int) -> CameraBatch:
        """The one-camera batch of sample ``index``."""
        return CameraBatch(**{f.name: getattr(self, f.name)[index : index + 1] for f in fields(self)})


def as_camera_batch(camera: Any, batch_size: int | None = None) -> CameraBatch:
    """A :class:`CameraBatch` from a ``CameraBatch``, a mapping of ``(B,)`` tensors / scalars, one
    camera object, or a sequence of camera objects; a single camera is repeated ``batch_size``
    times. Raises ``ValueError`` if the batch size does not match ``batch_size``."""
    if isinstance(camera, CameraBatch):
        cams = camera
    elif isinstance(camera, Mapping) and any(torch.is_tensor(v) and v.ndim > 0 for v in camera.values()):
        values = {name: camera.get(name, _CAMERA_DEFAULTS.get(name)) for name in CAMERA_FIELDS}
        missing = [name for name, v in values.items() if v is None]
        if missing:
            raise ValueError(f"camera is missing {missing}")
        n = max(torch.as_tensor(v).numel() for v in values.values())
        cams = CameraBatch(
            **{
                k: torch.as_tensor(v, dtype=torch.float64).reshape(-1).expand(n).clone()
                for k, v in values.items()
            }
        )
    elif isinstance(camera, Sequence) and not isinstance(camera, str | bytes):
        cams = CameraBatch.from_infos(list(camera))
    else:
        cams = CameraBatch.from_infos([camera])
    if batch_size is not None and len(cams) != batch_size:
        if len(cams) != 1:
            raise ValueError(f"camera batch has {len(cams)} entries but the input batch is {batch_size}")
        cams = CameraBatch(**{f.name: getattr(cams, f.name).expand(batch_size).clone() for f in fields(cams)})
    return cams


# ---------------------------------------------------------------------------------- geometry
def rotation_from_euler(yaw_rad: Tensor, pitch_rad: Tensor, roll_rad: Tensor) -> Tensor:
    """``R = Rz(yaw) @ Ry(pitch) @ Rx(roll)``, shape ``(..., 3, 3)``; first column
    ``(cy cp, sy cp, -sp)`` so a positive pitch turns forward towards -z (looks down)."""
    yaw_rad, pitch_rad, roll_rad = torch.broadcast_tensors(yaw_rad, pitch_rad, roll_rad)
    cy, sy = torch.cos(yaw_rad), torch.sin(yaw_rad)
    cp, sp = torch.cos(pitch_rad), torch.sin(pitch_rad)
    cr, sr = torch.cos(roll_rad), torch.sin(roll_rad)
    rows = [
        torch.stack([cy * cp, cy * sp * sr - sy * cr, cy * sp * cr + sy * sr], dim=-1),
        torch.stack([sy * cp, sy * sp * sr + cy * cr, sy * sp * cr - cy * sr], dim=-1),
        torch.stack([-sp, cp * sr, cp * cr], dim=-1),
    ]
    return torch.stack(rows, dim=-2)


def body_from_optical(dtype: torch.dtype = torch.float64) -> Tensor:
    """``(3, 3)`` matrix with ``p_body = M @ p_opt``: optical z = body x, optical x = -body y,
    optical y = -body z."""
    return torch.tensor([[0.0, 0.0, 1.0], [-1.0, 0.0, 0.0], [0.0, -1.0, 0.0]], dtype=dtype)


def vehicle_to_optical(points_vehicle: Tensor, camera: CameraBatch) -> Tensor:
    """Vehicle-frame points ``(B, N, 3)`` [m] -> optical frame ``(B, N, 3)`` [m]:
    ``p_opt = (R_vb M)^T (p - t)`` with ``R_vb`` the mount rotation, ``M`` = :func:`body_from_optical`,
    ``t`` the mount position."""
    dtype = points_vehicle.dtype
    R_vb = rotation_from_euler(
        camera.mount_yaw_rad.to(dtype), camera.mount_pitch_rad.to(dtype), camera.mount_roll_rad.to(dtype)
    )
    R_vo = R_vb @ body_from_optical(dtype)
    t = torch.stack([camera.mount_x_m, camera.mount_y_m, camera.mount_z_m], dim=-1).to(dtype)
    return (points_vehicle - t[:, None, :]) @ R_vo


def project_vehicle_points(
    points_vehicle: Tensor, camera: CameraBatch, min_depth_m: float = 1e-6
) -> tuple[Tensor, Tensor]:
    """Pinhole projection of vehicle-frame points ``(B, N, 3)``.

    Returns:
        uv: ``(B, N, 2)`` pixels ``(fx X / Z + cx, fy Y / Z + cy)``; NaN where the optical depth
            ``Z <= min_depth_m``. Points outside the image are not masked.
        depth: ``(B, N)`` optical depth ``Z`` [m].
    """
    p = vehicle_to_optical(points_vehicle, camera)
    dtype = p.dtype
    depth = p[..., 2]
    valid = depth > min_depth_m
    safe = torch.where(valid, depth, torch.ones_like(depth))
    u = camera.fx_px.to(dtype)[:, None] * p[..., 0] / safe + camera.cx_px.to(dtype)[:, None]
    v = camera.fy_px.to(dtype)[:, None] * p[..., 1] / safe + camera.cy_px.to(dtype)[:, None]
    uv = torch.stack([u, v], dim=-1)
    return torch.where(valid[..., None], uv, torch.full_like(uv, float("nan"))), depth


# ---------------------------------------------------------------------------------------- OFT
@dataclass(frozen=True)
class OftPlan:
    """The OFT of one camera and feature-map size as a sparse matrix over the integral images.

    Row ``n`` of the integral-image lattice is ``(r (W_f + 1) + c) N_z + k`` for lattice point
    ``(r, c)`` of layer ``k``; bag ``i Y + j`` (one per BEV cell, empty when no voxel of the cell
    is visible) holds the entries of cell ``(i, j)``.

    Attributes:
        indices: ``(nnz,)`` int64 lattice rows.
        weights: ``(nnz,)`` float32 signed weights (bilinear weight x +-1 / box area).
        offsets: ``(X Y,)`` int64 start of each cell's entries in ``indices``.
        visible: ``(N_z, X, Y)`` bool voxel visibility.
    """

    indices: Tensor
    weights: Tensor
    offsets: Tensor
    visible: Tensor

    def to(self, device: torch.device | str) -> OftPlan:
        """The plan on ``device``."""
        return OftPlan(*(t.to(device) for t in (self.indices, self.weights, self.offsets, self.visible)))


class OrthographicFeatureTransform(nn.Module):
    """Integral-image OFT of per-layer feature maps onto a :class:`BevGrid` (no parameters).

    Args:
        grid: the BEV grid.
        z_edges_m: ``N_z + 1`` increasing layer boundaries [m] above the ground.
        min_depth_m: voxels with a corner nearer than this to the camera plane are invisible [m].
        cache_size: number of (camera, feature size, device) plans kept (least recently used
            dropped).

    ``forward(features (B, N_z, C, H_f, W_f), camera) -> (B, C, X, Y)`` float32 returns
    ``sum_k OFT_k(features[:, k])`` (see the module docstring). The integral images are two
    small matrix products with lower-triangular ones matrices, in float32 whatever the input
    dtype (a bfloat16 integral image would lose the small differences the box sums need).
    """

    def __init__(
        self, grid: BevGrid, z_edges_m: Sequence[float], min_depth_m: float = 0.1, cache_size: int = 8
    ) -> None:
        super().__init__()
        edges = [float(z) for z in z_edges_m]
        if len(edges) < 2 or any(b <= a for a, b in itertools.pairwise(edges)):
            raise ValueError(f"z_edges_m must be >= 2 increasing values, got {edges}")
        if not min_depth_m > 0.0:
            raise ValueError(f"min_depth_m must be > 0, got {min_depth_m}")
        self.grid = grid
        self.z_edges_m = tuple(edges)
        self.min_depth_m = float(min_depth_m)
        self.cache_size = int(cache_size)
        self._plans: OrderedDict[tuple[Any, ...], OftPlan] = OrderedDict()
        self._prefix: dict[tuple[int, str], Tensor] = {}

    @property
    def num_layers(self) -> int:
        """``N_z``, the number of height layers."""
        return len(self.z_edges_m) - 1

    def plan(
        self,
        camera: CameraBatch,
        feature_hw: tuple[int, int],
        index: int = 0,
        device: torch.device | str = "cpu",
    ) -> OftPlan:
        """The (cached) plan of sample ``index``'s camera for a feature map of ``feature_hw``."""
        key = (*camera.table()[index].tolist(), int(feature_hw[0]), int(feature_hw[1]), str(device))
        return self._plan_for_key(key)

    def visibility(self, camera: Any, feature_hw: tuple[int, int]) -> Tensor:
        """``(B, N_z, X, Y)`` bool: which voxels project into the feature map."""
        cams = as_camera_batch(camera)
        return torch.stack([self.plan(cams, feature_hw, b).visible for b in range(len(cams))])

    def integral_images(self, features: Tensor) -> Tensor:
        """``(B, N_z, C, H, W)`` -> float32 integral images laid out ``(B, H + 1, W + 1, N_z, C)``:
        ``S[r, c] = L_H f L_W^T`` with ``L_n[s, t] = 1 if t < s`` (``(n + 1) x n``)."""
        B, Z, C, H, W = features.shape
        x = features.float().permute(0, 3, 4, 1, 2).reshape(B, H, W * Z * C)
        t = torch.matmul(self._lower(H, x.device), x).reshape(B * (H + 1), W, Z * C)
        t = torch.matmul(self._lower(W, x.device), t)
        return t.reshape(B, H + 1, W + 1, Z, C)

    def forward(self, features: Tensor, camera: Any) -> Tensor:
        """Always in float32 (autocast off): integral images lose precision in bf16."""
        with torch.autocast(features.device.type, enabled=False):
            return self._forward(features.float(), camera)

    def _forward(self, features: Tensor, camera: Any) -> Tensor:
        if features.ndim != 5 or features.shape[1] != self.num_layers:
            raise ValueError(
                f"features must be (B, N_z={self.num_layers}, C, H_f, W_f), got {tuple(features.shape)}"
            )
        B, Z, C, H, W = features.shape
        cams = as_camera_batch(camera, B)
        sat = self.integral_images(features)
        rows = (H + 1) * (W + 1) * Z
        X, Y = self.grid.nx, self.grid.ny
        groups: dict[tuple[Any, ...], list[int]] = {}
        for b, row in enumerate(cams.table().tolist()):
            groups.setdefault((*row, H, W, str(features.device)), []).append(b)
        out: Tensor | None = None
        for key, members in groups.items():
            plan = self._plan_for_key(key)
            G = len(members)
            if G == B:
                lattice = sat.reshape(B, rows, C).transpose(0, 1).reshape(rows, B * C)
            else:
                idx = torch.tensor(members, device=features.device)
                lattice = sat.index_select(0, idx).reshape(G, rows, C).transpose(0, 1).reshape(rows, G * C)
            # rows = lattice points, columns = (sample, channel): one gather serves the whole group
            cells = F.embedding_bag(
                plan.indices, lattice, plan.offsets, mode="sum", per_sample_weights=plan.weights
            )
            bev = cells.reshape(X, Y, G, C).permute(2, 3, 0, 1)  # (G, C, X, Y), channels-last strides
            if G == B:
                return bev
            if out is None:
                out = features.new_zeros((B, C, X, Y), dtype=torch.float32)
            out[members] = bev
        assert out is not None
        return out

    # ------------------------------------------------------------------------------ planning
    def _lower(self, n: int, device: torch.device) -> Tensor:
        key = (n, str(device))
        m = self._prefix.get(key)
        if m is None:
            m = torch.tril(torch.ones(n + 1, n, device=device), diagonal=-1)
            self._prefix[key] = m
        return m

    def _plan_for_key(self, key: tuple[Any, ...]) -> OftPlan:
        plan = self._plans.get(key)
        if plan is not None:
            self._plans.move_to_end(key)
            return plan
        values = key[: len(CAMERA_FIELDS)]
        camera = CameraBatch(
            **{
                name: torch.tensor([v], dtype=torch.float64)
                for name, v in zip(CAMERA_FIELDS, values, strict=True)
            }
        )
        H, W, device = int(key[-3]), int(key[-2]), key[-1]
        plan = _build_plan(self.grid, self.z_edges_m, camera, H, W, self.min_depth_m).to(device)
        self._plans[key] = plan
        while len(self._plans) > self.cache_size:
            self._plans.popitem(last=False)
        return plan


def _build_plan(
    grid: BevGrid, z_edges: Sequence[float], camera: CameraBatch, H: int, W: int, min_depth_m: float
) -> OftPlan:
    """Project the voxel lattice once and turn every visible voxel's box average into signed
    integral-image weights (float64 maths, duplicates within a cell merged)."""
    X, Y, Z = grid.nx, grid.ny, len(z_edges) - 1
    xs, ys = grid.x_edges(), grid.y_edges()
    zs = torch.tensor(z_edges, dtype=torch.float64)
    corners = torch.stack(torch.meshgrid(xs, ys, zs, indexing="ij"), dim=-1)  # (X+1, Y+1, Z+1, 3)
    p = vehicle_to_optical(corners.reshape(1, -1, 3), camera)[0].reshape(X + 1, Y + 1, Z + 1, 3)
    depth = p[..., 2]
    safe = depth.clamp_min(min_depth_m)
    # feature-map edge coordinates: a in [0, W] across, b in [0, H] down
    a = (camera.fx_px * p[..., 0] / safe + camera.cx_px + 0.5) * (W / camera.width_px)
    b = (camera.fy_px * p[..., 1] / safe + camera.cy_px + 0.5) * (H / camera.height_px)

    def box(t: Tensor, reduce: str) -> Tensor:
        """min/max over each voxel's 2x2x2 block of lattice corners -> (X, Y, Z)."""
        op = torch.minimum if reduce == "min" else torch.maximum
        t = op(t[:-1], t[1:])
        t = op(t[:, :-1], t[:, 1:])
        return op(t[:, :, :-1], t[:, :, 1:])

    in_front = box(depth, "min") > min_depth_m
    a0, a1 = box(a, "min").clamp(0.0, W), box(a, "max").clamp(0.0, W)
    b0, b1 = box(b, "min").clamp(0.0, H), box(b, "max").clamp(0.0, H)
    visible = in_front & (a1 - a0 > 1e-9) & (b1 - b0 > 1e-9)  # (X, Y, Z)

    vi, vj, vk = torch.nonzero(visible, as_tuple=True)
    sel = (vi, vj, vk)
    inv_area = 1.0 / ((a1[sel] - a0[sel]) * (b1[sel] - b0[sel]))
    terms = (
        (b1[sel], a1[sel], 1.0),
        (b0[sel], a1[sel], -1.0),
        (b1[sel], a0[sel], -1.0),
        (b0[sel], a0[sel], 1.0),
    )
    idx_parts, w_parts = [], []
    for bb, aa, sign in terms:
        r0 = torch.floor(bb).clamp(0, H - 1)
        c0 = torch.floor(aa).clamp(0, W - 1)
        wb, wa = bb - r0, aa - c0
        r0, c0 = r0.long(), c0.long()
        for dr, dc, w in (
            (0, 0, (1 - wb) * (1 - wa)),
            (0, 1, (1 - wb) * wa),
            (1, 0, wb * (1 - wa)),
            (1, 1, wb * wa),
        ):
            idx_parts.append(((r0 + dr) * (W + 1) + (c0 + dc)) * Z + vk)
            w_parts.append(sign * w * inv_area)
    rows = torch.stack(idx_parts, dim=-1)  # (V, 16)
    weights = torch.stack(w_parts, dim=-1)
    cell = (vi * Y + vj)[:, None].expand_as(rows)
    keep = weights != 0.0
    R = (H + 1) * (W + 1) * Z
    keys, inverse = torch.unique(cell[keep] * R + rows[keep], return_inverse=True)  # sorted by cell
    merged = torch.zeros(keys.shape[0], dtype=torch.float64).index_add_(0, inverse, weights[keep])
    counts = torch.bincount(keys // R, minlength=X * Y)
    offsets = torch.cumsum(counts, 0) - counts
    return OftPlan(
        indices=(keys % R).contiguous(),
        weights=merged.float().contiguous(),
        offsets=offsets.contiguous(),
        visible=visible.permute(2, 0, 1).contiguous(),
    )
