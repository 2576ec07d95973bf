"""The world around one frame as a 2.5-D grid in the vehicle frame.

Cell (i, j) covers x in [x0 + i*c, x0 + (i+1)*c) ahead and y in [y0 + j*c, y0 + (j+1)*c) to the
left. Layers: the ground band under each cell (height, class, material) and the solid standing on
it (an index into the frame's solid table, 0 = none).
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np

from sbev.sim.world import World

SHIFT = 3  # fillPoly fixed-point bits: vertices to 1/8 of a cell


@dataclass(frozen=True)
class Dynamic:
    """Solids that exist only at this frame (moving traffic): world polygons and attributes."""

    verts: list[np.ndarray]
    top: np.ndarray
    cls: np.ndarray
    mat: np.ndarray


@dataclass
class FrameGrid:
    x0: float
    y0: float
    cell_m: float
    ground: np.ndarray  # (nx, ny) uint8: 0 = the world's default ground, k = strip k-1
    solid: np.ndarray  # (nx, ny) int32: 0 = none, k = row k of the tables below
    ground_z: np.ndarray  # (strips+1,) float32
    ground_cls: np.ndarray  # (strips+1,) uint8
    ground_mat: np.ndarray  # (strips+1,) uint8
    top: np.ndarray  # (solids+1,) float32, row 0 = no solid (-inf)
    split: np.ndarray
    cls_hi: np.ndarray
    cls_lo: np.ndarray
    mat_hi: np.ndarray
    mat_lo: np.ndarray
    normal_x: np.ndarray  # (nx, ny) float32: outward normal of solid boundaries, vehicle frame
    normal_y: np.ndarray

    def index(self, x_m: np.ndarray, y_m: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        i = np.floor((x_m - self.x0) / self.cell_m).astype(np.int32)
        j = np.floor((y_m - self.y0) / self.cell_m).astype(np.int32)
        inside = (i >= 0) & (i < self.ground.shape[0]) & (j >= 0) & (j < self.ground.shape[1])
        return np.where(inside, i, 0), np.where(inside, j, 0), inside


def _to_grid(verts_world: np.ndarray, pose: np.ndarray, x0: float, y0: float, cell: float) -> np.ndarray:
    """World polygon(s) (..., 2) -> fixed-point (col, row) vertices for fillPoly."""
    c, s = np.cos(pose[2]), np.sin(pose[2])
    d = verts_world - pose[:2]
    xv = c * d[..., 0] + s * d[..., 1]
    yv = -s * d[..., 0] + c * d[..., 1]
    scale = float(1 << SHIFT) / cell
    return np.stack([(yv - y0) * scale, (xv - x0) * scale], axis=-1).round().astype(np.int32)


def build_frame_grid(
    world: World,
    pose_world: np.ndarray,
    x_range_m: tuple[float, float],
    y_half_m: float,
    cell_m: float,
    dynamic: Dynamic | None = None,
) -> FrameGrid:
    x0, y0 = x_range_m[0], -y_half_m
    nx = int(np.ceil((x_range_m[1] - x_range_m[0]) / cell_m))
    ny = int(np.ceil(2 * y_half_m / cell_m))
    ground = np.zeros((nx, ny), np.uint8)
    solid = np.zeros((nx, ny), np.int32)
    # world-frame box around the window, for culling
    c, s = np.cos(pose_world[2]), np.sin(pose_world[2])
    corners_v = np.array(
        [[x_range_m[0], -y_half_m], [x_range_m[1], -y_half_m], [x_range_m[1], y_half_m], [x_range_m[0], y_half_m]]
    )
    corners_w = pose_world[:2] + corners_v @ np.array([[c, s], [-s, c]])
    lo, hi = corners_w.min(axis=0), corners_w.max(axis=0)

    # ground bands: quads between consecutive centreline samples near the window
    cl = world.centreline
    reach = max(max(abs(st.lo_m), abs(st.hi_m)) for st in world.strips) + 2.0
    near = np.all((cl.xy_m >= lo - reach) & (cl.xy_m <= hi + reach), axis=1)
    seg = np.nonzero(near[:-1] & near[1:])[0]
    for k, strip in enumerate(world.strips):
        if not len(seg):
            break
        sel = seg
        if strip.dash is not None:
            sel = seg[np.mod(cl.s_m[seg], strip.dash[1]) < strip.dash[0]]
        a, b = cl.xy_m[sel], cl.xy_m[sel + 1]
        na, nb = cl.normal[sel], cl.normal[sel + 1]
        quads = np.stack([a + strip.lo_m * na, b + strip.lo_m * nb, b + strip.hi_m * nb, a + strip.hi_m * na], axis=1)
        # one convex fill per quad: a multi-polygon fillPoly cancels where neighbouring quads overlap
        for quad in _to_grid(quads, pose_world, x0, y0, cell_m):
            cv2.fillConvexPoly(ground, quad, k + 1, shift=SHIFT)

    table = world.solids
    ids = np.nonzero(np.all(table.bbox[:, :2] <= hi, axis=1) & np.all(table.bbox[:, 2:] >= lo, axis=1))[0]
    late = table.on_paved[ids]
    for idx in ids[~late]:
        cv2.fillPoly(solid, [_to_grid(table.verts[idx], pose_world, x0, y0, cell_m)], int(idx) + 1, shift=SHIFT)
    # roads and sidewalks (of this street and any other the route crosses) clear what stands on them
    paved = np.array([False] + [st.paved for st in world.strips])
    solid[paved[ground]] = 0
    for idx in ids[late]:
        cv2.fillPoly(solid, [_to_grid(table.verts[idx], pose_world, x0, y0, cell_m)], int(idx) + 1, shift=SHIFT)

    n_static = len(table)
    top = np.concatenate([[-np.inf], table.top]).astype(np.float32)
    split = np.concatenate([[0.0], table.split]).astype(np.float32)
    cls_hi = np.concatenate([[0], table.cls_hi]).astype(np.uint8)
    cls_lo = np.concatenate([[0], table.cls_lo]).astype(np.uint8)
    mat_hi = np.concatenate([[0], table.mat_hi]).astype(np.uint8)
    mat_lo = np.concatenate([[0], table.mat_lo]).astype(np.uint8)
    if dynamic is not None and len(dynamic.verts):
        for k, verts in enumerate(dynamic.verts):
            cv2.fillPoly(solid, [_to_grid(verts, pose_world, x0, y0, cell_m)], n_static + 1 + k, shift=SHIFT)
        top = np.concatenate([top, dynamic.top.astype(np.float32)])
        split = np.concatenate([split, np.zeros(len(dynamic.verts), np.float32)])
        cls_hi = np.concatenate([cls_hi, dynamic.cls.astype(np.uint8)])
        cls_lo = np.concatenate([cls_lo, dynamic.cls.astype(np.uint8)])
        mat_hi = np.concatenate([mat_hi, dynamic.mat.astype(np.uint8)])
        mat_lo = np.concatenate([mat_lo, dynamic.mat.astype(np.uint8)])

    ground_z = np.array([0.0] + [st.z_m for st in world.strips], np.float32)
    ground_cls = np.array([world.default_cls] + [st.cls for st in world.strips], np.uint8)
    ground_mat = np.array([world.default_material] + [st.material for st in world.strips], np.uint8)
    occ = (solid > 0).astype(np.float32)
    gx = cv2.Sobel(occ, cv2.CV_32F, 0, 1, ksize=3)  # d/di: along x (rows)
    gy = cv2.Sobel(occ, cv2.CV_32F, 1, 0, ksize=3)  # d/dj: along y (columns)
    norm = np.sqrt(gx * gx + gy * gy) + 1e-6
    return FrameGrid(
        x0,
        y0,
        cell_m,
        ground,
        solid,
        ground_z,
        ground_cls,
        ground_mat,
        top,
        split,
        cls_hi,
        cls_lo,
        mat_hi,
        mat_lo,
        -gx / norm,
        -gy / norm,
    )
