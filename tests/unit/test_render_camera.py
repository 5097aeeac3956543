"""Camera renderer: pixels land where the pinhole maths says, horizon, occlusion, near-plane
clipping, hills, weather. Expected pixels are computed by hand here, not with the renderer's
own geometry helpers."""

from __future__ import annotations

import numpy as np
import pytest

from clients.sim.render.camera import GRASS_RGB, render_camera, render_camera_and_depth
from clients.sim.scene import Boxes, CameraInfo, CameraPose, GroundTexture, SceneDescription, Weather

GREY = (100, 100, 100)
FX, CX, CY = 128.0, 127.5, 71.5  # CameraInfo() defaults: 256x144, fx = fy = 128
RES, X0, Y0 = 0.25, -20.0, -50.0


def _ground(patches=(), elevation=None, elevation_res=1.0) -> GroundTexture:
    """Grey raster over x in [-20, 180), y in [-50, 50) at 0.25 m; ``patches`` are
    ``(x_lo, x_hi, y_lo, y_hi, rgb)`` rectangles."""
    rgb = np.empty((400, 800, 3), dtype=np.uint8)
    rgb[...] = GREY
    for x_lo, x_hi, y_lo, y_hi, colour in patches:
        j0, j1 = round((x_lo - X0) / RES), round((x_hi - X0) / RES)
        i0, i1 = round((y_lo - Y0) / RES), round((y_hi - Y0) / RES)
        rgb[i0:i1, j0:j1] = colour
    return GroundTexture(rgb, (X0, Y0), RES, elevation, elevation_res)


def _boxes(*specs) -> Boxes:
    """``(cx, cy, cz, l, w, h, yaw, rgb)`` per box."""
    if not specs:
        return Boxes()
    a = np.array([s[:7] for s in specs], dtype=float)
    return Boxes(a[:, :3], a[:, 3:6], a[:, 6], np.array([s[7] for s in specs], dtype=np.uint8))


def _scene(ground=None, boxes=None, pose=None, camera=None, weather=None) -> SceneDescription:
    return SceneDescription(
        ground=ground if ground is not None else _ground(),
        boxes=boxes if boxes is not None else Boxes(),
        camera=camera or CameraInfo(),
        camera_pose=pose or CameraPose(x_m=0.0, y_m=0.0, z_m=1.4, yaw_rad=0.0),
        weather=weather or Weather(),
    )


def test_ground_marking_lands_on_pinhole_pixel() -> None:
    # Camera at (0, 0, 1.4) facing +x: a ground point (x, y, 0) is at X = -y, Y = 1.4, Z = x.
    red = (250, 20, 20)
    image = render_camera(_scene(_ground([(9.5, 10.5, 1.5, 2.5, red)])))
    u, v = CX + FX * (-2.0) / 10.0, CY + FX * 1.4 / 10.0  # (101.9, 89.42)
    assert tuple(image[round(v), round(u)]) == red
    assert tuple(image[round(v), round(u) + 12]) == GREY  # 0.9 m further right: asphalt again
    # The same marking seen by a camera facing north from (12, -10): X = x - 12, Z = y + 10.
    pose = CameraPose(x_m=12.0, y_m=-10.0, z_m=1.4, yaw_rad=np.pi / 2)
    image = render_camera(_scene(_ground([(9.5, 10.5, 1.5, 2.5, red)]), pose=pose))
    u, v = CX + FX * (10.0 - 12.0) / 12.0, CY + FX * 1.4 / 12.0
    assert tuple(image[round(v), round(u)]) == red


def test_box_face_lands_on_pinhole_pixel_with_documented_shading() -> None:
    # A 0.6 m cube centred (12, -1, 1.2): its face towards the camera is at x = 11.7, its
    # centre at X = 1, Y = 0.2, Z = 11.7; the face normal (-1, 0, 0) gets no direct light,
    # so its colour is 0.55 x base.
    scene = _scene(boxes=_boxes((12.0, -1.0, 1.2, 0.6, 0.6, 0.6, 0.0, (250, 250, 0))))
    image, depth = render_camera_and_depth(scene)
    u, v = CX + FX * 1.0 / 11.7, CY + FX * 0.2 / 11.7  # (138.4, 73.7)
    np.testing.assert_allclose(image[round(v), round(u)], [0.55 * 250, 0.55 * 250, 0], atol=1)
    assert depth[round(v), round(u)] == pytest.approx(11.7)
    assert tuple(image[round(v), round(u) + 6]) != tuple(image[round(v), round(u)])  # past its edge


def test_horizon_at_cy_for_level_camera_and_moves_with_pitch_and_roll() -> None:
    far = {"max_distance_m": 1e7}
    _, depth = render_camera_and_depth(_scene(), **far)
    # cy = 71.5: row 72 looks (slightly) down, row 71 up.
    assert np.isfinite(depth[72]).all() and np.isinf(depth[71]).all()
    # Pitch down 0.1 rad: horizon at v = cy - fy tan(0.1) = 58.66.
    _, depth = render_camera_and_depth(_scene(pose=CameraPose(0.0, 0.0, 1.4, 0.0, pitch_rad=0.1)), **far)
    assert np.isfinite(depth[59]).all() and np.isinf(depth[58]).all()
    # Roll 0.2 rad (left side up): horizon v(u) = cy - tan(0.2) (u - cx) (fx = fy).
    _, depth = render_camera_and_depth(_scene(pose=CameraPose(0.0, 0.0, 1.4, 0.0, roll_rad=0.2)), **far)
    for u in (0, 255):
        v_h = CY - np.tan(0.2) * (u - CX)
        assert np.isinf(depth[int(np.floor(v_h)), u]) and np.isfinite(depth[int(np.ceil(v_h)), u])


def test_sky_gradient_follows_ray_elevation() -> None:
    weather = Weather(sky_top_rgb=(0, 0, 255), sky_horizon_rgb=(255, 255, 255))
    image = render_camera(_scene(weather=weather)).astype(int)
    assert image[0, 128, 0] < image[40, 128, 0] < image[70, 128, 0]  # bluer higher up
    image = render_camera(_scene(weather=weather, pose=CameraPose(0.0, 0.0, 1.4, 0.0, pitch_rad=-0.3)))
    assert image[0, 128, 0] < 60  # looking up: top of the image is sky-top colour


def test_nearer_box_occludes_farther_regardless_of_order() -> None:
    near = (10.0, 0.0, 1.0, 1.0, 1.0, 2.0, 0.0, (255, 0, 0))
    far = (20.0, 0.0, 2.0, 1.0, 6.0, 4.0, 0.0, (0, 0, 255))
    a = render_camera(_scene(boxes=_boxes(near, far)))
    b = render_camera(_scene(boxes=_boxes(far, near)))
    np.testing.assert_array_equal(a, b)
    centre = a[round(CY), round(CX)]
    assert centre[0] > 100 and centre[2] < 30  # red box in front
    side = a[round(CY), round(CX + FX * 2.0 / 19.5)]  # 2 m left of the axis: only the blue box
    assert side[2] > 100 and side[0] < 30


def test_box_crossing_near_plane_covers_bottom_of_image() -> None:
    # A 4 x 3 x 1 m box from x = -1 to 3 under the camera (top at z = 1 < 1.4): only its top is
    # visible, from behind the camera out to x = 3, i.e. rows v >= cy + fy 0.4 / 3 = 88.6.
    magenta = (255, 0, 255)
    image, depth = render_camera_and_depth(_scene(boxes=_boxes((1.0, 0.0, 0.5, 4.0, 3.0, 1.0, 0.0, magenta))))
    bottom = image[-1].astype(int)
    assert (bottom[:, 0] > 150).all() and (bottom[:, 1] < 30).all() and (bottom[:, 2] > 150).all()
    np.testing.assert_allclose(depth[-1], 0.4 / ((143 - CY) / FX))  # top face plane z = 1
    assert tuple(image[86, 128]) == GREY and image[91, 128, 1] < 30


def test_wall_crossing_near_plane_is_clipped_not_distorted() -> None:
    # Wall face at y = 2 from x = -5 to 50, z in [0, 3]: column u = 10 (xn = -0.918) meets it at
    # Z = 2 / 0.918 = 2.18 m, where z = 1.4 - yn Z spans [0, 3] over rows -22..154: the whole column.
    image, depth = render_camera_and_depth(
        _scene(boxes=_boxes((22.5, 2.1, 1.5, 55.0, 0.2, 3.0, 0.0, (0, 200, 0))))
    )
    np.testing.assert_allclose(depth[:, 10], 2.0 / ((CX - 10) / FX))
    assert (image[:, 10, 1] > 100).all() and (image[:, 10, 0] < 20).all()
    assert np.isinf(depth[:71, 200]).all()  # nothing of it on the right half


def _ramp(grade: float, start: float) -> np.ndarray:
    """Elevation raster (1 m, same origin as the texture): z = grade * max(0, x - start)."""
    x = X0 + np.arange(200) + 0.5
    return np.repeat((grade * np.maximum(0.0, x - start))[None, :], 100, axis=0)


def _red_rows(image: np.ndarray, u: int = 128) -> np.ndarray:
    col = image[:, u].astype(int)
    return np.nonzero(col[:, 0] > col[:, 1] + 60)[0]


def test_rising_road_appears_higher_than_flat() -> None:
    band = [(28.0, 34.0, -3.0, 3.0, (250, 20, 20))]
    flat = _red_rows(render_camera(_scene(_ground(band))))
    hill = _red_rows(render_camera(_scene(_ground(band, _ramp(0.1, 10.0)))))
    # Flat: v = cy + fy 1.4 / x; on z = 0.1 (x - 10): v = cy + fy (1.4 - 0.1 (x - 10)) / x.
    for rows, z in ((flat, lambda x: 0.0), (hill, lambda x: 0.1 * (x - 10.0))):
        v_lo, v_hi = (CY + FX * (1.4 - z(x)) / x for x in (34.0, 28.0))
        assert len(rows) > 0 and rows.min() >= v_lo - 1.0 and rows.max() <= v_hi + 1.0
    assert hill.max() < flat.min()


def test_road_rising_beyond_a_valley_is_found() -> None:
    # V-shaped valley z = 0.05 |x - 20|; the camera (2.4 m = 1.4 above its ground) looks level.
    # Rays through rows ~75 pass above the descending side and hit the rising side at x ~ 40.
    x = X0 + np.arange(200) + 0.5
    elev = np.repeat((0.05 * np.abs(x - 20.0))[None, :], 100, axis=0)
    pose = CameraPose(0.0, 0.0, 2.4, 0.0)
    rows = _red_rows(
        render_camera(_scene(_ground([(40.0, 46.0, -3.0, 3.0, (250, 20, 20))], elev), pose=pose))
    )
    v_lo, v_hi = (CY + FX * (2.4 - 0.05 * (x - 20.0)) / x for x in (46.0, 40.0))  # 74.6 .. 76.0
    assert len(rows) > 0 and rows.min() >= v_lo - 1.0 and rows.max() <= v_hi + 1.0


def test_box_behind_hill_crest_is_hidden() -> None:
    x = X0 + np.arange(200) + 0.5
    crest = np.repeat(
        np.maximum(0.0, 2.0 - 0.1 * np.abs(x - 20.0))[None, :], 100, axis=0
    )  # top 2 m at x = 20
    box = _boxes((40.0, 0.0, 0.75, 2.0, 2.0, 1.5, 0.0, (255, 0, 255)))

    def magenta(img: np.ndarray) -> int:
        i = img.astype(int)
        return int(((i[..., 0] > 120) & (i[..., 2] > 120) & (i[..., 1] < 60)).sum())

    assert magenta(render_camera(_scene(_ground(), box))) > 10
    assert magenta(render_camera(_scene(_ground(elevation=crest), box))) == 0


def test_weather_light_tint_fog_and_grass_outside_raster() -> None:
    base = render_camera(_scene()).astype(int)
    dark = render_camera(_scene(weather=Weather(light_scale=0.5, tint_rgb=(1.0, 1.0, 0.5)))).astype(int)
    np.testing.assert_allclose(dark[-1, 128], [50, 50, 25], atol=1)
    foggy = render_camera(_scene(weather=Weather(fog_distance_m=10.0, sky_horizon_rgb=(200, 200, 200))))
    # Row v: ground at Z = 1.4 fy / (v - cy); range = Z |ray|. Half-way to the horizon colour at 10 m.
    v = round(CY + FX * 1.4 / 10.0)
    z = 1.4 * FX / (v - CY)
    dist = z * np.sqrt(1 + ((128 - CX) / FX) ** 2 + ((v - CY) / FX) ** 2)
    f = 1 - 2 ** (-dist / 10.0)
    assert foggy[v, 128, 0] == pytest.approx(100 + (200 - 100) * f, abs=1)
    assert base[v, 128, 0] == 100
    # Camera beyond the raster's edge looking outwards: grass.
    out = render_camera(_scene(pose=CameraPose(179.0, 0.0, 1.4, 0.0)))
    assert tuple(out[-1, 128]) == GRASS_RGB


@pytest.mark.parametrize("size", [(17, 9), (640, 360), (1, 1)])
def test_any_image_size(size: tuple[int, int]) -> None:
    w, h = size
    cam = CameraInfo.from_fov(w, h, 70.0)
    boxes = _boxes((8.0, 0.0, 0.75, 4.5, 1.9, 1.5, 0.3, (200, 30, 30)))
    image = render_camera(_scene(boxes=boxes, camera=cam))
    assert image.shape == (h, w, 3) and image.dtype == np.uint8
