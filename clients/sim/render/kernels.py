"""Compiled per-pixel kernels of the camera renderer (numba, compiled lazily on first call).

Imported only from inside :func:`clients.sim.render.camera.render_camera`, so importing the
render package never imports numba. The maths is documented in :mod:`clients.sim.render.camera`;
everything here works in float64 on contiguous arrays:

* ``R``: ``R_world_optical`` (3, 3); a pixel's unit-depth ray in the world is
  ``d = R @ ((u - cx) / fx, (v - cy) / fy, 1)``, so ``position + t d`` has optical depth ``t``.
* ``depth``: optical depth ``Z`` per pixel [m], ``inf`` where the pixel shows sky.
"""

from __future__ import annotations

import math

import numpy as np
from numba import njit

__all__ = ["render_ground", "draw_boxes"]

_INF = np.inf
_FM = {"nsz", "arcp", "contract", "afn", "reassoc"}  # fast maths, but inf/nan stay meaningful


@njit(cache=True, fastmath=_FM, inline="always")
def _height(elev, inv_res, x0, y0, x, y):
    """Bilinear terrain height at (x, y) (``inv_res = 1 / elevation_resolution_m``); samples at
    cell centres, border held (as :func:`clients.sim.render.geometry.elevation_at`)."""
    he, we = elev.shape
    fx = (x - x0) * inv_res - 0.5
    fy = (y - y0) * inv_res - 0.5
    fx = min(max(fx, 0.0), we - 1.0)
    fy = min(max(fy, 0.0), he - 1.0)
    j0 = min(int(fx), max(we - 2, 0))
    i0 = min(int(fy), max(he - 2, 0))
    j1 = min(j0 + 1, we - 1)
    i1 = min(i0 + 1, he - 1)
    ax = fx - j0
    ay = fy - i0
    top = elev[i0, j0] * (1.0 - ax) + elev[i0, j1] * ax
    bottom = elev[i1, j0] * (1.0 - ax) + elev[i1, j1] * ax
    return top * (1.0 - ay) + bottom * ay


@njit(cache=True, fastmath=_FM, inline="always")
def _terrain_hit(
    elev, inv_eres, x0, y0, elev_max, px, py, pz, ux, uy, slope, s0, f0, g0, s_max, step_min, step_rel
):
    """First crossing of the ray ``z(s) = pz + slope s`` at ``(px, py) + s (ux, uy)`` below the
    terrain, searched forwards from horizontal distance ``s0`` where the ray is ``f0 > 0`` above it.

    The first trial point is where the ray meets the tangent line of slope ``g0`` (the terrain
    slope found at the previous pixel's hit), overshot by 10 % + 2 cm (no jump longer than 8
    steps); then steps of ``max(step_min, step_rel s)`` until the ray is below the terrain (or
    rising above ``elev_max``); then false position to a vertical miss below 2 mm + 0.05 % of ``s`` (at most
    4 steps; under 0.05 px of image error).
    Returns ``(s_hit, slope_at_hit)``; ``s_hit = -1`` when there is no hit before ``s_max``.
    """
    s_a = s0
    f_a = f0
    step = max(step_min, step_rel * s_a)
    den = g0 - slope
    s_b = s_a + (min(1.1 * f_a / den + 0.02, 8.0 * step) if den > 1e-9 else step)
    while True:
        if s_b > s_max:
            s_b = s_max
        f_b = pz + s_b * slope - _height(elev, inv_eres, x0, y0, px + s_b * ux, py + s_b * uy)
        if f_b <= 0.0:
            break
        if s_b >= s_max or (
            slope >= 0.0 and f_b + _height(elev, inv_eres, x0, y0, px + s_b * ux, py + s_b * uy) > elev_max
        ):
            return -1.0, g0
        s_a, f_a = s_b, f_b
        s_b = s_a + max(step_min, step_rel * s_a)
    tol = 2e-3 + 5e-4 * s_a
    for _ in range(4):
        s_m = s_a + (s_b - s_a) * f_a / (f_a - f_b)
        f_m = pz + s_m * slope - _height(elev, inv_eres, x0, y0, px + s_m * ux, py + s_m * uy)
        if abs(f_m) < tol:
            return s_m, slope - (f_b - f_a) / (s_b - s_a)
        if f_m > 0.0:
            s_a, f_a = s_m, f_m
        else:
            s_b, f_b = s_m, f_m
    return s_a + (s_b - s_a) * f_a / (f_a - f_b), slope - (f_b - f_a) / (s_b - s_a)


@njit(cache=True, fastmath=_FM)
def render_ground(
    img,
    depth,
    R,
    cam,
    fx,
    fy,
    cx,
    cy,
    norms,
    inv_norms,
    tex,
    lvl_off,
    lvl_h,
    lvl_w,
    tex_res,
    tex_x0,
    tex_y0,
    elev,
    inv_eres,
    elev_max,
    has_elev,
    grass,
    light,
    sky_top,
    sky_horizon,
    fog_k,
    max_dist,
    sin_sky_top,
    step_min,
    step_rel,
):
    """Fill ``img`` (H, W, 3) uint8 and ``depth`` (H, W) with ground and sky.

    Rows are processed bottom-up. On terrain each pixel's search starts at the horizontal
    distance ``s`` of the hit of the pixel below it (a higher ray in a near-vertical image column
    cannot hit the terrain nearer than a lower one), taking the new ray's height above the
    terrain there as ``s (slope_new - slope_below)`` (exact for vertical columns); once a ray
    misses, the pixels above it in that column show sky.
    """
    H, W = depth.shape
    px, py, pz = cam[0], cam[1], cam[2]
    n_levels = lvl_off.shape[0]
    f2 = fx * fy
    tex_w0 = lvl_w[0]
    tex_h0 = lvl_h[0]
    res2 = tex_res * tex_res
    inv_tex_res = 1.0 / tex_res
    inv_fade = 1.0 / (0.3 * max_dist)
    inv_sky_top = 1.0 / sin_sky_top
    s_prev = np.zeros(W)
    slope_prev = np.zeros(W)
    g_prev = np.zeros(W)
    missed = np.zeros(W, dtype=np.bool_)
    z_cam_ground = 0.0
    if has_elev:
        z_cam_ground = _height(elev, inv_eres, tex_x0, tex_y0, px, py)
    inv_fx = 1.0 / fx
    for ii in range(H):
        i = H - 1 - ii
        yn = (i - cy) / fy
        ax = R[0, 1] * yn + R[0, 2]
        ay = R[1, 1] * yn + R[1, 2]
        az = R[2, 1] * yn + R[2, 2]
        for j in range(W):
            xn = (j - cx) * inv_fx
            dx = R[0, 0] * xn + ax
            dy = R[1, 0] * xn + ay
            dz = R[2, 0] * xn + az
            nrm = norms[i, j]
            t = -1.0
            if has_elev:
                if not missed[j]:
                    hxy = math.sqrt(dx * dx + dy * dy)
                    s = -1.0
                    if hxy > 1e-9:
                        inv_h = 1.0 / hxy
                        slope = dz * inv_h
                        s0 = s_prev[j]
                        f0 = pz - z_cam_ground if ii == 0 else s0 * (slope - slope_prev[j])
                        if f0 <= 0.0:
                            s = s0
                        else:
                            s, g = _terrain_hit(
                                elev,
                                inv_eres,
                                tex_x0,
                                tex_y0,
                                elev_max,
                                px,
                                py,
                                pz,
                                dx * inv_h,
                                dy * inv_h,
                                slope,
                                s0,
                                f0,
                                g_prev[j],
                                max_dist,
                                step_min,
                                step_rel,
                            )
                            g_prev[j] = g
                        slope_prev[j] = slope
                    if s > 0.0:
                        s_prev[j] = s
                        t = s * inv_h
                    else:
                        missed[j] = True
            elif dz < -1e-12 and pz > 0.0:
                t = -pz / dz
            dist = t * nrm
            if t > 0.0 and dist <= max_dist:
                hx = px + t * dx
                hy = py + t * dy
                # Mip level from the pixel footprint: across-ray size dist / f, stretched by
                # 1 / sin(grazing) along the ray; the geometric mean of the two, squared,
                # dist^2 / (f^2 sin_graze), picks the level k with res 2^k <= footprint < res 2^(k+1).
                dist2 = dist * dist
                lim = 4.0 * res2 * f2 * max(-dz * inv_norms[i, j], 0.02)
                level = 0
                while dist2 >= lim and level < n_levels - 1:
                    level += 1
                    lim *= 4.0
                gx = (hx - tex_x0) * inv_tex_res
                gy = (hy - tex_y0) * inv_tex_res
                if gx >= 0.0 and gy >= 0.0 and gx < tex_w0 and gy < tex_h0:
                    jj = min(int(gx) >> level, lvl_w[level] - 1)
                    ib = min(int(gy) >> level, lvl_h[level] - 1)
                    k = lvl_off[level] + (ib * lvl_w[level] + jj) * 3
                    r = tex[k] * light[0]
                    g = tex[k + 1] * light[1]
                    b = tex[k + 2] * light[2]
                else:
                    r = grass[0] * light[0]
                    g = grass[1] * light[1]
                    b = grass[2] * light[2]
                # Fog: half-blended to the horizon colour at fog distance; a fade over the last
                # 30 % of max_dist hides the cut-off.
                fog = (dist - 0.7 * max_dist) * inv_fade
                if fog_k > 0.0:
                    fog = max(fog, 1.0 - math.exp(-fog_k * dist))
                if fog > 0.0:
                    r = r + (sky_horizon[0] - r) * fog
                    g = g + (sky_horizon[1] - g) * fog
                    b = b + (sky_horizon[2] - b) * fog
                depth[i, j] = t
            else:
                w = dz * inv_norms[i, j] * inv_sky_top
                w = min(max(w, 0.0), 1.0)
                r = sky_horizon[0] + (sky_top[0] - sky_horizon[0]) * w
                g = sky_horizon[1] + (sky_top[1] - sky_horizon[1]) * w
                b = sky_horizon[2] + (sky_top[2] - sky_horizon[2]) * w
                depth[i, j] = _INF
            img[i, j, 0] = min(r, 255.0) + 0.5
            img[i, j, 1] = min(g, 255.0) + 0.5
            img[i, j, 2] = min(b, 255.0) + 0.5


# Box corner order: index bits (bx, by, bz) select -/+ half length, width, height.
_FACES = np.array(
    [
        [1, 3, 7, 5],  # front  (+x_box)
        [2, 0, 4, 6],  # back   (-x_box)
        [3, 2, 6, 7],  # left   (+y_box)
        [0, 1, 5, 4],  # right  (-y_box)
        [4, 5, 7, 6],  # top    (+z)
        [0, 2, 3, 1],  # bottom (-z)
    ],
    dtype=np.int64,
)


@njit(cache=True, fastmath=_FM)
def _fill_polygon(
    img,
    depth,
    poly_u,
    poly_v,
    n,
    a,
    b,
    c,
    base,
    lit,
    kind,
    z_lo,
    h,
    is_side,
    R,
    pz,
    fx,
    fy,
    cx,
    cy,
    norms,
    fog_k,
    sky_horizon,
):
    """Scanline-fill a convex polygon (``n`` projected vertices) with a per-pixel depth test.
    ``1 / Z = a u + b v + c`` holds exactly on the face's plane. ``base`` is the shaded, lit face
    colour, ``lit`` the per-channel shade x light factor applied to detail colours."""
    H, W = depth.shape
    vmin = 1e30
    vmax = -1e30
    for k in range(n):
        vmin = min(vmin, poly_v[k])
        vmax = max(vmax, poly_v[k])
    i0 = max(0, math.ceil(vmin))
    i1 = min(H - 1, math.floor(vmax))
    for i in range(i0, i1 + 1):
        xl = 1e30
        xr = -1e30
        for k in range(n):
            k2 = k + 1 if k + 1 < n else 0
            va = poly_v[k]
            vb = poly_v[k2]
            if (va <= i <= vb) or (vb <= i <= va):
                ua = poly_u[k]
                ub = poly_u[k2]
                if va == vb:
                    xl = min(xl, min(ua, ub))
                    xr = max(xr, max(ua, ub))
                else:
                    x = ua + (i - va) * (ub - ua) / (vb - va)
                    xl = min(xl, x)
                    xr = max(xr, x)
        j0 = max(0, math.ceil(xl))
        j1 = min(W - 1, math.floor(xr))
        yn = (i - cy) / fy
        for j in range(j0, j1 + 1):
            iz = a * j + b * i + c
            if iz <= 0.0:
                continue
            z_opt = 1.0 / iz
            if depth[i, j] <= z_opt:
                continue
            depth[i, j] = z_opt
            r = base[0]
            g = base[1]
            bl = base[2]
            if kind != 0 and is_side:
                xn = (j - cx) / fx
                zrel = (pz + z_opt * (R[2, 0] * xn + R[2, 1] * yn + R[2, 2]) - z_lo) / h
                if kind == 1:  # vehicle: dark tyre strip, glass band
                    if zrel < 0.18:
                        r, g, bl = r * 0.35, g * 0.35, bl * 0.35
                    elif 0.55 < zrel < 0.9:
                        r, g, bl = 0.2 * r + 40.0 * lit[0], 0.2 * g + 52.0 * lit[1], 0.2 * bl + 70.0 * lit[2]
                else:  # pedestrian: trousers, head
                    if zrel < 0.45:
                        r, g, bl = r * 0.45, g * 0.45, bl * 0.5
                    elif zrel > 0.84:
                        r, g, bl = 190.0 * lit[0], 150.0 * lit[1], 120.0 * lit[2]
            fog = 1.0 - math.exp(-fog_k * z_opt * norms[i, j])
            r = r + (sky_horizon[0] - r) * fog
            g = g + (sky_horizon[1] - g) * fog
            bl = bl + (sky_horizon[2] - bl) * fog
            img[i, j, 0] = min(r, 255.0) + 0.5
            img[i, j, 1] = min(g, 255.0) + 0.5
            img[i, j, 2] = min(bl, 255.0) + 0.5


@njit(cache=True, fastmath=_FM)
def draw_boxes(
    img,
    depth,
    centers,
    sizes,
    yaws,
    colors,
    R,
    cam,
    fx,
    fy,
    cx,
    cy,
    norms,
    near,
    cull_dist,
    light_dir,
    light,
    sky_horizon,
    fog_k,
):
    """Draw oriented boxes over the ground with a per-pixel depth test.

    Per box: distance cull (horizontal range of the centre), frustum cull (all 8 corners outside
    one of the near/left/right/top/bottom half-spaces), back-face cull, Lambert shading
    ``0.55 + 0.45 max(0, n . light_dir)``, Sutherland-Hodgman clipping of each face to
    ``Z >= near``, scanline fill. Vehicle-sized boxes (2-13 m long, 1-3 m wide, 0.8-4.5 m tall) get
    a tyre strip and a glass band, pedestrian-sized ones (under 1.2 x 1.2 m, 1.2-2.3 m tall)
    trousers and a head (colour bands by height on the side faces).
    """
    H, W = depth.shape
    px, py, pz = cam[0], cam[1], cam[2]
    ul = (-0.5 - cx) / fx
    ur = (W - 0.5 - cx) / fx
    vt = (-0.5 - cy) / fy
    vb = (H - 0.5 - cy) / fy
    corners_w = np.empty((8, 3))
    corners_c = np.empty((8, 3))
    clip_x = np.empty(8)
    clip_y = np.empty(8)
    clip_z = np.empty(8)
    poly_u = np.empty(8)
    poly_v = np.empty(8)
    base = np.empty(3)
    lit = np.empty(3)
    for m in range(centers.shape[0]):
        ex = centers[m, 0] - px
        ey = centers[m, 1] - py
        if ex * ex + ey * ey > cull_dist * cull_dist:
            continue
        hl = 0.5 * sizes[m, 0]
        hw = 0.5 * sizes[m, 1]
        hh = 0.5 * sizes[m, 2]
        if hl <= 0.0 or hw <= 0.0 or hh <= 0.0:
            continue
        cyaw = math.cos(yaws[m])
        syaw = math.sin(yaws[m])
        n_near = 0
        n_l = 0
        n_r = 0
        n_t = 0
        n_b = 0
        for k in range(8):
            lx = hl if (k & 1) else -hl
            ly = hw if (k & 2) else -hw
            lz = hh if (k & 4) else -hh
            wx = centers[m, 0] + cyaw * lx - syaw * ly
            wy = centers[m, 1] + syaw * lx + cyaw * ly
            wz = centers[m, 2] + lz
            corners_w[k, 0] = wx
            corners_w[k, 1] = wy
            corners_w[k, 2] = wz
            qx = wx - px
            qy = wy - py
            qz = wz - pz
            xc = R[0, 0] * qx + R[1, 0] * qy + R[2, 0] * qz
            yc = R[0, 1] * qx + R[1, 1] * qy + R[2, 1] * qz
            zc = R[0, 2] * qx + R[1, 2] * qy + R[2, 2] * qz
            corners_c[k, 0] = xc
            corners_c[k, 1] = yc
            corners_c[k, 2] = zc
            # Frustum planes pass through the camera centre, so these half-space tests hold for
            # corners behind the camera too.
            if zc < near:
                n_near += 1
            if xc - ul * zc < 0.0:
                n_l += 1
            if xc - ur * zc > 0.0:
                n_r += 1
            if yc - vt * zc < 0.0:
                n_t += 1
            if yc - vb * zc > 0.0:
                n_b += 1
        if n_near == 8 or n_l == 8 or n_r == 8 or n_t == 8 or n_b == 8:
            continue
        length = sizes[m, 0]
        width = sizes[m, 1]
        height = sizes[m, 2]
        kind = 0
        if 2.0 < length < 13.0 and 1.0 < width < 3.0 and 0.8 < height < 4.5:
            kind = 1
        elif length < 1.2 and width < 1.2 and 1.2 < height < 2.3:
            kind = 2
        z_lo = centers[m, 2] - hh
        for f in range(6):
            # Outward world normal of the face.
            if f == 0:
                nx, ny, nz = cyaw, syaw, 0.0
                off = hl
            elif f == 1:
                nx, ny, nz = -cyaw, -syaw, 0.0
                off = hl
            elif f == 2:
                nx, ny, nz = -syaw, cyaw, 0.0
                off = hw
            elif f == 3:
                nx, ny, nz = syaw, -cyaw, 0.0
                off = hw
            elif f == 4:
                nx, ny, nz = 0.0, 0.0, 1.0
                off = hh
            else:
                nx, ny, nz = 0.0, 0.0, -1.0
                off = hh
            # Back-face cull: the camera must be strictly on the outer side of the face plane.
            side = nx * (px - centers[m, 0]) + ny * (py - centers[m, 1]) + nz * (pz - centers[m, 2]) - off
            if side <= 1e-9:
                continue
            # Clip the quad to Z >= near (Sutherland-Hodgman against one plane).
            n_out = 0
            for k in range(4):
                ca = _FACES[f, k]
                cb = _FACES[f, (k + 1) % 4]
                za = corners_c[ca, 2]
                zb = corners_c[cb, 2]
                if za >= near:
                    clip_x[n_out] = corners_c[ca, 0]
                    clip_y[n_out] = corners_c[ca, 1]
                    clip_z[n_out] = za
                    n_out += 1
                if (za >= near) != (zb >= near):
                    s = (near - za) / (zb - za)
                    clip_x[n_out] = corners_c[ca, 0] + s * (corners_c[cb, 0] - corners_c[ca, 0])
                    clip_y[n_out] = corners_c[ca, 1] + s * (corners_c[cb, 1] - corners_c[ca, 1])
                    clip_z[n_out] = near
                    n_out += 1
            if n_out < 3:
                continue
            for k in range(n_out):
                poly_u[k] = fx * clip_x[k] / clip_z[k] + cx
                poly_v[k] = fy * clip_y[k] / clip_z[k] + cy
            # Face plane in the optical frame: n_c . X = d_c, so 1/Z = (n_c . (xn, yn, 1)) / d_c.
            ncx = R[0, 0] * nx + R[1, 0] * ny + R[2, 0] * nz
            ncy = R[0, 1] * nx + R[1, 1] * ny + R[2, 1] * nz
            ncz = R[0, 2] * nx + R[1, 2] * ny + R[2, 2] * nz
            d_c = ncx * clip_x[0] + ncy * clip_y[0] + ncz * clip_z[0]
            if abs(d_c) < 1e-12:
                continue
            a = ncx / (fx * d_c)
            b = ncy / (fy * d_c)
            c = (ncz - ncx * cx / fx - ncy * cy / fy) / d_c
            shade = 0.55 + 0.45 * max(0.0, nx * light_dir[0] + ny * light_dir[1] + nz * light_dir[2])
            if kind == 1 and f == 4:
                shade *= 0.92  # roofs a touch darker than a pure Lambert top
            for ch in range(3):
                lit[ch] = shade * light[ch]
                base[ch] = colors[m, ch] * lit[ch]
            _fill_polygon(
                img,
                depth,
                poly_u,
                poly_v,
                n_out,
                a,
                b,
                c,
                base,
                lit,
                kind,
                z_lo,
                2.0 * hh,
                f < 4,
                R,
                pz,
                fx,
                fy,
                cx,
                cy,
                norms,
                fog_k,
                sky_horizon,
            )
