"""Top-down (bird's-eye) view for reports and GIFs: a crop of the ground raster around a centre,
north-up or rotated to a heading, with boxes and optional overlays (route, goals, trajectories).

Pixel mapping (pixel centres at integer ``(col, row)``, ``m = extent_m / size_px`` metres per
pixel, ``c = (size_px - 1) / 2``): the image's *up* direction is ``e_up = (cos yaw, sin yaw)``
(``e_up = (0, 1)``, north, when ``yaw_rad is None``) and *right* is ``e_right = (sin yaw, -cos yaw)``
(east when north-up); a world point ``q`` is drawn at::

    col = c + ((q - center) . e_right) / m,    row = c - ((q - center) . e_up) / m

Weather is not applied: this is a map view.

Example:
    >>> from clients.sim.render.synthetic import straight_road_scene
    >>> view = render_topdown(straight_road_scene(), (0.0, 0.0), yaw_rad=0.0, extent_m=40.0, size_px=128)
    >>> view.shape
    (128, 128, 3)
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
from typing import TYPE_CHECKING

import numpy as np

from clients.sim.scene import Boxes, CameraPose, SceneDescription

if TYPE_CHECKING:
    from PIL import ImageDraw

__all__ = ["Polyline", "Points", "Overlay", "world_to_topdown", "render_topdown"]

_GRASS_RGB = (78, 118, 56)  # same as clients.sim.render.camera.GRASS_RGB, without importing it


@dataclass(frozen=True)
class Polyline:
    """A world-frame polyline ``points_xy_m`` ``(N, 2)`` [m] drawn ``width_px`` wide."""

    points_xy_m: np.ndarray
    color_rgb: tuple[int, int, int] = (255, 60, 60)
    width_px: int = 2


@dataclass(frozen=True)
class Points:
    """World-frame points ``points_xy_m`` ``(N, 2)`` [m] drawn as discs of ``radius_px``."""

    points_xy_m: np.ndarray
    color_rgb: tuple[int, int, int] = (255, 220, 0)
    radius_px: float = 3.0


Overlay = Polyline | Points


def _axes(yaw_rad: float | None) -> tuple[np.ndarray, np.ndarray]:
    if yaw_rad is None:
        return np.array([0.0, 1.0]), np.array([1.0, 0.0])
    c, s = np.cos(yaw_rad), np.sin(yaw_rad)
    return np.array([c, s]), np.array([s, -c])


def world_to_topdown(
    points_xy_m: np.ndarray,
    center_xy_m: Sequence[float],
    yaw_rad: float | None = None,
    extent_m: float = 60.0,
    size_px: int = 256,
) -> np.ndarray:
    """World points ``(..., 2)`` -> top-down pixel coordinates ``(..., 2)`` as ``(col, row)``
    (see the module docstring for the mapping)."""
    up, right = _axes(yaw_rad)
    q = np.asarray(points_xy_m, dtype=float)[..., :2] - np.asarray(center_xy_m, dtype=float)[:2]
    m = extent_m / size_px
    c = (size_px - 1) / 2.0
    return np.stack([c + (q @ right) / m, c - (q @ up) / m], axis=-1)


@dataclass(frozen=True)
class _PixelMap:
    """The world -> pixel mapping of one top-down view (:func:`world_to_topdown`'s arguments)."""

    center_xy_m: Sequence[float]
    yaw_rad: float | None
    extent_m: float
    size_px: int

    def to_px(self, points: np.ndarray) -> list[tuple[float, float]]:
        """World points ``(N, 2)`` [m] -> ``(col, row)`` pixel tuples for ``ImageDraw``."""
        uv = world_to_topdown(points, self.center_xy_m, self.yaw_rad, self.extent_m, self.size_px)
        return [(float(a), float(b)) for a, b in uv]


def _ground_crop(
    scene: SceneDescription,
    center_xy_m: Sequence[float],
    yaw_rad: float | None,
    extent_m: float,
    size_px: int,
) -> np.ndarray:
    """``(size_px, size_px, 3)`` uint8: the nearest ground raster cell under every pixel centre,
    grass outside the raster."""
    up, right = _axes(yaw_rad)
    m = extent_m / size_px
    c = (size_px - 1) / 2.0
    k = (np.arange(size_px, dtype=float) - c) * m
    # World xy of every pixel centre: center + col_offset * e_right - row_offset * e_up.
    wx = center_xy_m[0] + k[None, :] * right[0] - k[:, None] * up[0]
    wy = center_xy_m[1] + k[None, :] * right[1] - k[:, None] * up[1]
    g = scene.ground
    res = g.resolution_m
    jj = np.floor((wx - g.origin_xy_m[0]) / res).astype(np.int64)
    ii = np.floor((wy - g.origin_xy_m[1]) / res).astype(np.int64)
    gh, gw = g.rgb.shape[:2]
    inside = (ii >= 0) & (ii < gh) & (jj >= 0) & (jj < gw)
    out = np.empty((size_px, size_px, 3), dtype=np.uint8)
    out[...] = _GRASS_RGB
    out[inside] = g.rgb[ii[inside], jj[inside]]
    return out


def _draw_boxes(draw: ImageDraw.ImageDraw, boxes: Boxes, pixels: _PixelMap) -> None:
    """Draw the boxes near the view (centre within ``0.75 extent_m`` plus their length [m]) as filled
    oriented rectangles with a dark outline."""
    local = np.array([[1, 1], [1, -1], [-1, -1], [-1, 1]], dtype=float) * 0.5
    reach = 0.75 * pixels.extent_m
    for centre, size, yaw, colour in zip(
        boxes.centers_xyz_m, boxes.sizes_lwh_m, boxes.yaws_rad, boxes.colors_rgb, strict=True
    ):
        if np.abs(centre[:2] - np.asarray(pixels.center_xy_m[:2], dtype=float)).max() > reach + size[0]:
            continue
        cy, sy = np.cos(yaw), np.sin(yaw)
        pts = local * size[:2]
        world = centre[:2] + np.stack([cy * pts[:, 0] - sy * pts[:, 1], sy * pts[:, 0] + cy * pts[:, 1]], -1)
        fill = tuple(int(v) for v in colour)
        draw.polygon(pixels.to_px(world), fill=fill, outline=(20, 20, 20))


def _draw_overlays(draw: ImageDraw.ImageDraw, overlays: Sequence[Overlay], pixels: _PixelMap) -> None:
    """Draw ``overlays`` in order (``TypeError`` for anything but :class:`Polyline` and :class:`Points`)."""
    for overlay in overlays:
        pts = np.asarray(overlay.points_xy_m, dtype=float).reshape(-1, 2)
        if len(pts) == 0:
            continue
        if isinstance(overlay, Polyline):
            if len(pts) >= 2:
                draw.line(
                    pixels.to_px(pts),
                    fill=tuple(overlay.color_rgb),
                    width=int(overlay.width_px),
                    joint="curve",
                )
        elif isinstance(overlay, Points):
            r = float(overlay.radius_px)
            for a, b in pixels.to_px(pts):
                draw.ellipse((a - r, b - r, a + r, b + r), fill=tuple(overlay.color_rgb))
        else:
            raise TypeError(f"unknown overlay {type(overlay).__name__}")


def _draw_camera(draw: ImageDraw.ImageDraw, pose: CameraPose, pixels: _PixelMap) -> None:
    """Draw the camera as a white triangle pointing along its yaw, of half-size max(1.2 m, 4 pixels)."""
    fwd = np.array([np.cos(pose.yaw_rad), np.sin(pose.yaw_rad)])
    left = np.array([-fwd[1], fwd[0]])
    p = np.array([pose.x_m, pose.y_m])
    s = max(1.2, 4.0 * (pixels.extent_m / pixels.size_px))
    tri = np.stack([p + 1.5 * s * fwd, p - s * fwd + s * left, p - s * fwd - s * left])
    draw.polygon(pixels.to_px(tri), fill=(255, 255, 255), outline=(0, 0, 0))


def render_topdown(
    scene: SceneDescription,
    center_xy_m: Sequence[float],
    yaw_rad: float | None = None,
    extent_m: float = 60.0,
    size_px: int = 256,
    overlays: Sequence[Overlay] = (),
    draw_boxes: bool = True,
    draw_camera: bool = True,
) -> np.ndarray:
    """Top-down view ``(size_px, size_px, 3)`` uint8 of the square of side ``extent_m`` [m]
    centred on ``center_xy_m``, heading-up if ``yaw_rad`` is given, else north-up.

    Ground: nearest raster cell per pixel, grass outside the raster. Boxes: filled oriented
    rectangles (length along the box yaw) with a dark outline. ``overlays`` are drawn in order
    on top; ``draw_camera`` adds a white triangle at the camera pointing along its yaw.
    """
    from PIL import Image, ImageDraw

    if size_px <= 0 or extent_m <= 0:
        raise ValueError("size_px and extent_m must be positive")
    image = Image.fromarray(_ground_crop(scene, center_xy_m, yaw_rad, extent_m, size_px))
    draw = ImageDraw.Draw(image)
    pixels = _PixelMap(center_xy_m, yaw_rad, extent_m, size_px)
    if draw_boxes and len(scene.boxes):
        _draw_boxes(draw, scene.boxes, pixels)
    _draw_overlays(draw, overlays, pixels)
    if draw_camera:
        _draw_camera(draw, scene.camera_pose, pixels)
    return np.asarray(image)
