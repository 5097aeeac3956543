"""Top-down view: boxes and overlays land on the pixels of the documented mapping."""

from __future__ import annotations

import numpy as np
import pytest

from clients.sim.render.topdown import Points, Polyline, render_topdown, world_to_topdown
from clients.sim.scene import Boxes, CameraInfo, CameraPose, GroundTexture, SceneDescription

GREY = (90, 90, 90)


def _scene(box_xy=(10.0, 5.0), box_yaw=0.0) -> SceneDescription:
    rgb = np.empty((400, 400, 3), dtype=np.uint8)
    rgb[...] = GREY
    ground = GroundTexture(rgb, (-50.0, -50.0), 0.25)
    boxes = Boxes(
        centers_xyz_m=np.array([[*box_xy, 0.75]]),
        sizes_lwh_m=np.array([[4.0, 2.0, 1.5]]),
        yaws_rad=np.array([box_yaw]),
        colors_rgb=np.array([[255, 0, 0]], dtype=np.uint8),
    )
    return SceneDescription(ground, boxes, CameraInfo(), CameraPose(-20.0, -20.0, 1.4, 0.0))


def test_box_drawn_at_expected_pixel_north_up_and_heading_up() -> None:
    # 60 m over 256 px: 0.234375 m / px, centre pixel 127.5.
    m = 60.0 / 256
    view = render_topdown(_scene(), (0.0, 0.0), None, 60.0, 256, draw_camera=False)
    col, row = 127.5 + 10.0 / m, 127.5 - 5.0 / m  # east is right, north is up
    assert tuple(view[round(row), round(col)]) == (255, 0, 0)
    assert tuple(view[round(row), round(col + 2.5 / m)]) == GREY  # beyond the 2 m half length
    assert tuple(view[round(row - 1.5 / m), round(col)]) == GREY  # beyond the 1 m half width
    # Heading east (yaw 0) is up: the box is 10 m ahead and 5 m to the left.
    view = render_topdown(_scene(), (0.0, 0.0), 0.0, 60.0, 256, draw_camera=False)
    col, row = 127.5 - 5.0 / m, 127.5 - 10.0 / m
    assert tuple(view[round(row), round(col)]) == (255, 0, 0)
    assert tuple(view[round(row), round(col + 1.5 / m)]) == GREY  # box length now runs vertically
    assert tuple(view[round(row + 1.5 / m), round(col)]) == (255, 0, 0)
    np.testing.assert_allclose(world_to_topdown(np.array([10.0, 5.0]), (0.0, 0.0), 0.0), [col, row])


def test_overlays_and_outside_raster() -> None:
    route = Polyline(np.array([[0.0, -20.0], [0.0, 20.0]]), (0, 255, 0), 3)
    goal = Points(np.array([[-10.0, -10.0]]), (0, 0, 255), 3.0)
    view = render_topdown(_scene(), (0.0, 0.0), None, 60.0, 256, overlays=[route, goal], draw_camera=False)
    m = 60.0 / 256
    assert tuple(view[127, 127]) == (0, 255, 0)
    assert tuple(view[round(127.5 + 10 / m), round(127.5 - 10 / m)]) == (0, 0, 255)
    far = render_topdown(_scene(), (200.0, 0.0), None, 20.0, 32, draw_boxes=False, draw_camera=False)
    assert tuple(far[16, 16]) != GREY  # outside the raster: grass
    with pytest.raises(ValueError):
        render_topdown(_scene(), (0.0, 0.0), size_px=0)
