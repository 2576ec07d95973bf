"""Column ray marching through a :class:`FrameGrid` for a level pinhole camera.

For a level camera each image column is a vertical plane; marching it in optical depth z, a
sample whose surface top is ``top`` covers image rows from ``cy + fy * (h_cam - top) / z`` down.
The running minimum of that row over depth gives occlusion, and each pixel's surface is the first
sample whose running minimum reaches its row (one vectorised searchsorted for the whole image).
Flat tops (road, roofs) get their exact depth from the ray-plane intersection; vertical faces lie
within half a marching step.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from sbev.errors import ConfigError
from sbev.sim import textures
from sbev.sim.classes import SKY
from sbev.sim.materials import MATERIALS
from sbev.sim.raster import FrameGrid
from sbev.sim.weather import Weather, sky


@dataclass(frozen=True)
class Camera:
    width_px: int
    height_px: int
    fx_px: float
    fy_px: float
    cx_px: float
    cy_px: float
    x_m: float  # optical centre in the vehicle frame
    y_m: float
    z_m: float  # above the vehicle frame's ground plane (z = 0)


@dataclass(frozen=True)
class Render:
    rgb: np.ndarray  # (H, W, 3) uint8
    depth_m: np.ndarray  # (H, W) float32, 0 for sky
    cls: np.ndarray  # (H, W) uint8 world class ids


def depth_steps(z_max_m: float, cell_m: float, z_min_m: float = 0.3) -> np.ndarray:
    """Marching depths: half a cell apart near the camera, growing to z/250 far away."""
    out = [z_min_m]
    while out[-1] < z_max_m:
        out.append(out[-1] + max(cell_m / 2, out[-1] / 250.0))
    return np.array(out, dtype=np.float32)


def render(
    grid: FrameGrid,
    cam: Camera,
    pose_world: np.ndarray,
    w: Weather,
    steps: np.ndarray,
    rng: np.random.Generator,
    headlights: bool = True,
) -> Render:
    from sbev.sim.weather import apply

    h, wd = cam.height_px, cam.width_px
    a = (np.arange(wd, dtype=np.float32) - cam.cx_px) / cam.fx_px  # lateral slope per column (right +)
    z = steps[:, None]
    xs = np.broadcast_to(cam.x_m + z, (len(steps), wd))
    ys = cam.y_m - z * a[None, :]
    i, j, inside = grid.index(xs, ys)
    gid = np.where(inside, grid.ground[i, j], 0)
    sid = np.where(inside, grid.solid[i, j], 0)
    gz = grid.ground_z[gid]
    top = np.maximum(gz, grid.top[sid])
    v_top = cam.cy_px + cam.fy_px * (cam.z_m - top) / z
    run = np.minimum.accumulate(np.clip(v_top, -1e6, 1e6), axis=0)  # (K, W), non-increasing in k
    k_steps = len(steps)
    big = 4e6
    keys = (-run.T + big * np.arange(wd)[:, None]).ravel()  # per column ascending, columns apart
    rows = np.arange(h, dtype=np.float64)
    query = (-rows[:, None] + big * np.arange(wd)[None, :]).ravel()
    k = (np.searchsorted(keys, query, side="left") - np.repeat(np.arange(wd)[None, :], h, 0).ravel() * k_steps).reshape(
        h, wd
    )
    hit = k < k_steps
    kk = np.minimum(k, k_steps - 1)
    cols = np.broadcast_to(np.arange(wd), (h, wd))
    r = ((rows[:, None] - cam.cy_px) / cam.fy_px).astype(np.float32)  # downward slope per row
    r = np.broadcast_to(r, (h, wd))
    surf = top[kk, cols]
    z_k = steps[kk]
    z_prev = steps[np.maximum(kk - 1, 0)]
    with np.errstate(divide="ignore", invalid="ignore"):
        z_flat = np.where(r > 1e-6, (cam.z_m - surf) / r, np.inf)
    on_top = hit & (z_flat >= z_prev - 1e-4) & (z_flat <= z_k + 1e-4)
    depth = np.where(on_top, z_flat, 0.5 * (z_prev + z_k)).astype(np.float32)
    # rays that leave the grid below the horizon meet the default ground far away
    far_ground = ~hit & (r > 1e-6)
    depth = np.where(far_ground, cam.z_m / np.maximum(r, 1e-6), depth)
    sky_mask = ~hit & ~far_ground
    s_id = sid[kk, cols]
    g_id = gid[kk, cols]
    is_solid = hit & (grid.top[s_id] > grid.ground_z[g_id])
    height = cam.z_m - depth * r
    upper = height >= grid.split[s_id]
    cls = np.where(is_solid, np.where(upper, grid.cls_hi[s_id], grid.cls_lo[s_id]), grid.ground_cls[g_id])
    material = np.where(is_solid, np.where(upper, grid.mat_hi[s_id], grid.mat_lo[s_id]), grid.ground_mat[g_id])
    cls = np.where(far_ground, grid.ground_cls[0], cls)
    material = np.where(far_ground, grid.ground_mat[0], material)
    cls = np.where(sky_mask, SKY, cls).astype(np.uint8)

    # world coordinates of the hits, for textures fixed to the world
    c, s = np.cos(pose_world[2]), np.sin(pose_world[2])
    xv = cam.x_m + depth
    yv = cam.y_m - depth * a[None, :]
    xw = pose_world[0] + c * xv - s * yv
    yw = pose_world[1] + s * xv + c * yv
    face = hit & ~on_top
    ii, jj, _ = grid.index(xs[kk, cols], ys[kk, cols])
    nxv, nyv = grid.normal_x[ii, jj], grid.normal_y[ii, jj]
    nxw, nyw = c * nxv - s * nyv, s * nxv + c * nyv
    along = -nyw * xw + nxw * yw
    tu = np.where(face, along, xw)
    tv = np.where(face, height, yw)
    lateral_fp = depth / cam.fx_px
    footprint = np.where(face, lateral_fp, np.sqrt(lateral_fp * depth / (cam.fy_px * np.maximum(r, 1e-3))))

    sun_el, sun_az = np.deg2rad(w.sun_elevation_deg), np.deg2rad(w.sun_azimuth_deg)
    top_light = w.ambient + w.direct * max(np.sin(sun_el), 0.0)
    face_light = w.ambient + w.direct * max(np.cos(sun_el), 0.0) * np.maximum(
        0.0, nxw * np.cos(sun_az) + nyw * np.sin(sun_az)
    )
    light = np.where(face, face_light * 0.9, top_light).astype(np.float32)

    img = np.empty((h, wd, 3), np.float32)
    for m_id in np.unique(material[~sky_mask]):
        sel = (material == m_id) & ~sky_mask
        m = MATERIALS[int(m_id)]
        tex = textures.sample(m.photo, tu[sel] * m.scale, tv[sel] * m.scale, footprint[sel] * m.scale)
        shade = (1.0 + m.contrast * tex) * light[sel]
        img[sel] = np.array(m.rgb, np.float32)[None, :] * shade[:, None]
    img[sky_mask] = sky(w, h, wd, cam.cy_px)[sky_mask]
    headlight = None
    if w.night and headlights:
        # low beams: a cone ahead, falling off with distance
        cone = np.exp(-((a[None, :] / 0.45) ** 2)) * np.exp(-((np.maximum(height - 0.0, 0) / 2.5) ** 2))
        headlight = (cone / (1.0 + (depth / 12.0) ** 2)).astype(np.float32) * ~sky_mask
    out = apply(w, img, depth, sky_mask, rng, headlight)
    depth = np.where(sky_mask, 0.0, depth).astype(np.float32)
    return Render(out, depth, cls)


def check_level(pitch_rad: float, roll_rad: float, yaw_rad: float) -> None:
    if max(abs(pitch_rad), abs(roll_rad), abs(yaw_rad)) > 1e-9:
        raise ConfigError("the SynthRoute renderer needs a level, forward-looking camera (pitch, roll, yaw = 0)")
