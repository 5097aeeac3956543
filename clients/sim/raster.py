"""Top-down rasters of a town: the renderer's ground texture and the event-detection lookups.

Both are drawn once per town with PIL into label images (row index grows with +y, cell
``(i, j)`` covers ``x in [x0 + j r, x0 + (j+1) r)``, ``y in [y0 + i r, y0 + (i+1) r)``):

1. *sidewalk* — the band ``|d| <= w / 2 + kerb + sidewalk`` around every lane centre line (a
   filled polygon), junction polygons outlined ``2 (kerb + sidewalk)`` wide;
2. *kerb* — the same with ``w / 2 + kerb``;
3. *asphalt* — the bands ``|d| <= w / 2`` and the junction polygons filled;
4. everything else is grass (roundabout islands included); enclosed non-road slivers smaller
   than :data:`MIN_ISLAND_M2` are paved over.

The ground texture then adds markings (solid centre lines yellow, dashed white 3 m on / 3 m
off), stop lines, zebra crossings, and a fixed per-town texture noise. The event rasters are
the drivable mask (asphalt) and, for non-junction lanes, the index of the lane segment
covering each cell (to read the lane and its direction in O(1)).
"""

from __future__ import annotations

import functools
import math
from dataclasses import dataclass

import numpy as np
from PIL import Image, ImageDraw
from scipy import ndimage

from clients.sim.builder import CROSSWALK_WIDTH_M, KERB_M, SIDEWALK_M, Town
from clients.sim.geometry import arclength, offset_polyline, tangents
from clients.sim.scene import GroundTexture
from clients.sim.towns import get_town

__all__ = ["EventRasters", "event_rasters", "ground_texture"]

GRASS, SIDEWALK, KERB, ASPHALT = 0, 1, 2, 3
MIN_ISLAND_M2 = 8.0
"""Non-road areas enclosed by asphalt and smaller than this [m^2] are paved over."""
_COLOURS = {
    GRASS: (72, 110, 52),
    SIDEWALK: (150, 148, 140),
    KERB: (196, 194, 186),
    ASPHALT: (62, 62, 66),
}
_WHITE = (236, 236, 232)
_YELLOW = (222, 186, 44)


def _to_px(points: np.ndarray, origin: tuple[float, float], res: float) -> list[tuple[float, float]]:
    p = (np.asarray(points) - np.asarray(origin)) / res - 0.5
    return [(float(x), float(y)) for x, y in p]


def _strip(points: np.ndarray, half_width_m: float, extend_m: float = 0.3) -> np.ndarray:
    """Polygon of the band ``|d| <= half_width_m`` around a polyline, extended at both ends."""
    t = tangents(points)
    p = points.copy()
    p[0] -= extend_m * t[0]
    p[-1] += extend_m * t[-1]
    return np.vstack([offset_polyline(p, half_width_m), offset_polyline(p, -half_width_m)[::-1]])


def _size(town: Town, res: float) -> tuple[int, int]:
    x0, y0, x1, y1 = town.bounds
    return int(math.ceil((x1 - x0) / res)), int(math.ceil((y1 - y0) / res))


def _labels(town: Town, res: float) -> np.ndarray:
    """``(H, W)`` uint8 surface labels (grass, sidewalk, kerb, asphalt)."""
    origin = town.bounds[:2]
    img = Image.new("L", _size(town, res), GRASS)
    draw = ImageDraw.Draw(img)
    lanes = town.network.lanes
    for label, extra in ((SIDEWALK, KERB_M + SIDEWALK_M), (KERB, KERB_M), (ASPHALT, 0.0)):
        for ln in lanes:
            draw.polygon(_to_px(_strip(ln.points, ln.width_m / 2 + extra), origin, res), fill=label)
        for poly in town.junction_polygons:
            px = _to_px(poly, origin, res)
            if extra > 0:
                draw.line([*px, px[0]], fill=label, width=max(int(round(2 * extra / res)), 1), joint="curve")
            draw.polygon(px, fill=label)
    labels = np.array(img)
    # Slivers of non-road enclosed by asphalt (e.g. between a roundabout's entry and exit lanes)
    # smaller than MIN_ISLAND_M2 are paved over: they are drawing artefacts, not islands.
    holes, _ = ndimage.label(labels != ASPHALT)
    small = np.bincount(holes.ravel()) < MIN_ISLAND_M2 / (res * res)
    small[0] = False
    labels[small[holes]] = ASPHALT
    return labels


def _dashes(points: np.ndarray, on_m: float = 3.0, off_m: float = 3.0) -> list[np.ndarray]:
    s = arclength(points)
    out = []
    start = 0.0
    while start < s[-1]:
        m = (s >= start) & (s <= start + on_m)
        a = np.interp(start, s, points[:, 0]), np.interp(start, s, points[:, 1])
        e = min(start + on_m, s[-1])
        b = np.interp(e, s, points[:, 0]), np.interp(e, s, points[:, 1])
        out.append(np.vstack([a, points[m], b]))
        start += on_m + off_m
    return out


@functools.lru_cache(maxsize=8)
def ground_texture(
    town_name: str, resolution_m: float = 0.1, elevation_resolution_m: float = 1.0
) -> GroundTexture:
    """The renderer's ground raster of a built-in town (drawn once, cached)."""
    town = get_town(town_name)
    res = resolution_m
    origin = town.bounds[:2]
    labels = _labels(town, res)
    lut = np.array([_COLOURS[k] for k in range(4)], dtype=np.uint8)
    img = Image.fromarray(lut[labels])
    draw = ImageDraw.Draw(img)
    line_px = max(int(round(0.15 / res)), 1)
    for road in town.roads:
        if road.centre_marking == "solid":
            draw.line(_to_px(road.centre, origin, res), fill=_YELLOW, width=line_px, joint="curve")
        elif road.centre_marking == "dashed":
            for dash in _dashes(road.centre):
                draw.line(_to_px(dash, origin, res), fill=_WHITE, width=line_px)
    for a, b in town.stop_lines:
        draw.line(_to_px(np.stack([a, b]), origin, res), fill=_WHITE, width=max(int(round(0.4 / res)), 1))
    w = town.network.lanes[0].width_m
    for cw in town.crosswalks:
        p, q = cw.points
        across = (q - p) / np.linalg.norm(q - p)
        along = np.array([across[1], -across[0]])
        mid = 0.5 * (p + q)
        for off in np.arange(-w + 0.25, w, 1.0):
            c = mid + off * across
            corners = [
                c + sa * along * CROSSWALK_WIDTH_M / 2 + sb * across * 0.25
                for sa, sb in ((1, 1), (1, -1), (-1, -1), (-1, 1))
            ]
            draw.polygon(_to_px(np.array(corners), origin, res), fill=_WHITE)
    rgb = np.asarray(img).astype(np.int16)
    noise = np.random.default_rng(12345).integers(-6, 7, size=rgb.shape[:2], dtype=np.int16)
    rgb = np.clip(rgb + noise[..., None], 0, 255).astype(np.uint8)
    elevation = None
    if not town.terrain.flat:
        er = elevation_resolution_m
        x0, y0, x1, y1 = town.bounds
        xs = x0 + (np.arange(int(math.ceil((x1 - x0) / er))) + 0.5) * er
        ys = y0 + (np.arange(int(math.ceil((y1 - y0) / er))) + 0.5) * er
        elevation = town.terrain.height(xs[None, :], ys[:, None]).astype(np.float32)
    return GroundTexture(
        rgb=rgb,
        origin_xy_m=(float(origin[0]), float(origin[1])),
        resolution_m=res,
        elevation_m=elevation,
        elevation_resolution_m=elevation_resolution_m,
    )


@dataclass(frozen=True)
class EventRasters:
    """O(1) lookups for lane-invasion detection.

    Attributes:
        drivable: ``(H, W)`` bool, True on asphalt.
        segment: ``(H, W)`` int32 index of the network segment (non-junction lanes) covering the cell, -1 if none.
        origin_xy_m, resolution_m: raster placement.
    """

    drivable: np.ndarray
    segment: np.ndarray
    origin_xy_m: tuple[float, float]
    resolution_m: float

    def cells(self, xy: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Row, column and in-bounds mask of points ``(M, 2)``."""
        ij = np.floor((np.asarray(xy) - np.asarray(self.origin_xy_m)) / self.resolution_m).astype(np.int64)
        h, w = self.drivable.shape
        ok = (ij[:, 0] >= 0) & (ij[:, 0] < w) & (ij[:, 1] >= 0) & (ij[:, 1] < h)
        return np.clip(ij[:, 1], 0, h - 1), np.clip(ij[:, 0], 0, w - 1), ok

    def is_drivable(self, xy: np.ndarray) -> np.ndarray:
        """Whether each point lies on asphalt."""
        r, c, ok = self.cells(xy)
        return ok & self.drivable[r, c]

    def segment_at(self, xy: np.ndarray) -> np.ndarray:
        """Segment index under each point (-1 off non-junction lanes)."""
        r, c, ok = self.cells(xy)
        return np.where(ok, self.segment[r, c], -1)


@functools.lru_cache(maxsize=8)
def event_rasters(town_name: str, resolution_m: float = 0.2) -> EventRasters:
    """Drivable mask and lane-segment index of a built-in town (drawn once, cached)."""
    town = get_town(town_name)
    net = town.network
    origin = town.bounds[:2]
    drivable = _labels(town, resolution_m) == ASPHALT
    img = Image.new("I", _size(town, resolution_m), 0)
    draw = ImageDraw.Draw(img)
    width = max(int(round(net.lanes[0].width_m / resolution_m)), 1)
    a = net.seg_a
    b = net.seg_a + net.seg_u * net.seg_len[:, None]
    for k in np.flatnonzero(~net.is_junction[net.seg_lane]):
        draw.line(_to_px(np.stack([a[k], b[k]]), origin, resolution_m), fill=int(k) + 1, width=width)
    segment = np.asarray(img).astype(np.int32) - 1
    return EventRasters(drivable, segment, (float(origin[0]), float(origin[1])), resolution_m)
