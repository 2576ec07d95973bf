"""Semantic bird's-eye view: class map + depth -> vehicle-frame points -> S-BEV raster (paper III-B).

Raster layout: ``raster[row, col]``, vehicle at the bottom centre facing up. Cell (row, col)
covers x in [(size-1-row)*m, (size-row)*m) ahead and y in ((size/2-col-1)*m, (size/2-col)*m]
to the left, m being metres per pixel.

Several points in one cell: the highest point wins (what a view from above sees); equal heights
(to ``height_quantum_m``) go to the larger class id. Accumulation keeps, for each of the last
frames, the cells it filled (centre, height, class) and moves them into the current frame by the
relative motion between frames, then applies the same rule to all of them together.
"""

from __future__ import annotations

import struct
from collections import deque
from dataclasses import dataclass

import cv2
import numpy as np
from pydantic import BaseModel, ConfigDict, Field

from sbev.camera import StereoRig
from sbev.errors import BevError
from sbev.geometry import as_poses, se2_relative
from sbev.labels import SBEV_CLASSES, ClassTable


class BevSpec(BaseModel):
    """Everything that defines an S-BEV raster; saved in every map bundle."""

    model_config = ConfigDict(frozen=True, extra="forbid")

    size_px: int = Field(352, ge=8, le=4096, description="square raster side (paper: 352)")
    m_per_px: float = Field(0.1, gt=0.0, le=5.0)
    frames_accumulated: int = Field(5, ge=1, le=50, description="current + previous frames (paper: 5)")
    min_height_m: float = Field(-0.5, description="points below this (vehicle frame z) are dropped")
    max_height_m: float = Field(4.0, description="points above this are dropped")
    height_quantum_m: float = Field(0.05, gt=0.0)
    max_range_m: float = Field(40.0, gt=0.0, description="points farther than this are dropped")
    pixel_stride: int = Field(1, ge=1, le=16, description="project every n-th pixel in u and v")
    samples_per_cell: float = Field(
        1.0, ge=0.0, description="near pixels are thinned to about this many samples per cell side; 0 keeps all"
    )
    class_table: str = SBEV_CLASSES.name

    @property
    def extent_forward_m(self) -> float:
        return self.size_px * self.m_per_px

    def table(self) -> ClassTable:
        if self.class_table != SBEV_CLASSES.name:
            raise BevError(f"unknown class table {self.class_table!r}; known: {SBEV_CLASSES.name}")
        return SBEV_CLASSES


_MAX_THIN_LEVEL = 4  # thin by at most 2**4 = 16 pixels in u and in v
_min_depth_cache: dict[tuple, np.ndarray] = {}


def pix_from_vehicle(spec: BevSpec) -> np.ndarray:
    """3x3 affine: vehicle (x, y) m -> raster (col, row) with pixel centres at integers (the
    vehicle at the bottom centre, looking up the raster)."""
    n, m = spec.size_px, spec.m_per_px
    return np.array([[0.0, -1.0 / m, n / 2 - 0.5], [-1.0 / m, 0.0, n - 0.5], [0.0, 0.0, 1.0]])


def warp_sbev(
    raster: np.ndarray, spec: BevSpec, delta: np.ndarray, interpolation: int = cv2.INTER_NEAREST
) -> np.ndarray:
    """The S-BEV seen from a vehicle moved by ``delta`` = (dx, dy, dtheta) in its own frame.

    A point p' in the new frame is ``delta * p'`` in the old one; the new pose relative to any
    node is ``rel * delta``. ``raster`` is (S, S) class ids (nearest) or (S, S, C) float maps
    (pass ``cv2.INTER_LINEAR``).
    """
    c, s = np.cos(delta[2]), np.sin(delta[2])
    old_from_new = np.array([[c, -s, delta[0]], [s, c, delta[1]], [0.0, 0.0, 1.0]])
    pix = pix_from_vehicle(spec)
    src_from_dst = pix @ old_from_new @ np.linalg.inv(pix)
    n = spec.size_px
    return cv2.warpAffine(
        raster,
        src_from_dst[:2],
        (n, n),
        flags=interpolation | cv2.WARP_INVERSE_MAP,
        borderMode=cv2.BORDER_CONSTANT,
        borderValue=0,
    )


def _trailing_levels(n: int) -> np.ndarray:
    """For 0..n-1, the largest L <= max with index a multiple of 2**L."""
    idx = np.arange(n)
    lvl = np.zeros(n, dtype=np.int8)
    for k in range(1, _MAX_THIN_LEVEL + 1):
        lvl[idx % (1 << k) == 0] = k
    return lvl


def _thinning_min_depth(rig: StereoRig, shape: tuple[int, int], spec: BevSpec) -> np.ndarray:
    """Per pixel, the depth beyond which it is projected (cached per rig, shape and spec).

    A pixel on a 2**L grid is kept when the grid is fine enough for ``samples_per_cell`` samples
    across a cell: across (u) a pixel spans z/fx metres, so step 2**L suffices beyond
    z > m*fx/(s*k*2**(L+1)); along (v) a road pixel spans z**2/(fy*h) metres, so beyond
    z > sqrt(m*fy*h/(s*k*2**(L+1))). Walls need less along v; the road sets the bound.
    """
    key = (rig.model_dump_json(), shape, spec.m_per_px, spec.pixel_stride, spec.samples_per_cell)
    if key not in _min_depth_cache:
        if len(_min_depth_cache) > 8:
            _min_depth_cache.clear()
        step = np.array([2.0 ** (lvl + 1) for lvl in range(_MAX_THIN_LEVEL + 1)])
        k = spec.pixel_stride * spec.samples_per_cell
        zmin_u = spec.m_per_px * rig.fx_px / (k * step)
        zmin_v = np.sqrt(spec.m_per_px * rig.fy_px * rig.mount.height_m / (k * step))
        zmin_u[-1] = zmin_v[-1] = 0.0  # the coarsest grid is always kept
        lu = _trailing_levels(shape[1])
        lv = _trailing_levels(shape[0])
        _min_depth_cache[key] = np.maximum(zmin_v[lv][:, None], zmin_u[lu][None, :]).astype(np.float32)
    return _min_depth_cache[key]


@dataclass(frozen=True)
class BevPoints:
    """Semantic points in the vehicle frame: xyz (N, 3) metres, class ids (N,) uint8."""

    xyz_m: np.ndarray
    class_ids: np.ndarray


def project_to_vehicle(
    depth_m: np.ndarray, class_ids: np.ndarray, rig: StereoRig, spec: BevSpec, valid: np.ndarray | None = None
) -> BevPoints:
    """Back-project labelled pixels with depth into the vehicle frame (dropped classes removed).

    Near the camera one raster cell spans many pixels; with ``samples_per_cell`` > 0 a pixel at
    depth z is kept only on a grid of step 2**L fine enough to leave that many samples across a
    cell (footprint z / fx per pixel), which thins the near field and keeps the far field whole.
    """
    if depth_m.shape != class_ids.shape:
        raise BevError(f"depth {depth_m.shape} and class map {class_ids.shape} differ in size")
    if depth_m.shape != (rig.height_px, rig.width_px):
        raise BevError(f"depth is {depth_m.shape[::-1]} px but the rig is {rig.width_px}x{rig.height_px}")
    s = spec.pixel_stride
    depth = depth_m[::s, ::s]
    ids = class_ids[::s, ::s]
    keep = (depth > 0) & np.isfinite(depth) & (ids > 0)
    if spec.samples_per_cell > 0:
        keep &= depth > _thinning_min_depth(rig, depth.shape, spec)
    if valid is not None:
        keep &= valid[::s, ::s]
    idx = np.flatnonzero(keep)
    z = np.take(depth.ravel(), idx).astype(np.float32, copy=False)
    rays, origin = _vehicle_rays(rig, s)
    xyz = np.empty((len(idx), 3), dtype=np.float32)
    for axis in range(3):  # per-axis np.take is several times faster than 2-D fancy indexing
        np.multiply(np.take(rays[axis], idx), z, out=xyz[:, axis])
        xyz[:, axis] += origin[axis]
    return BevPoints(xyz_m=xyz, class_ids=np.take(ids.ravel(), idx))


_ray_cache: dict[tuple[str, int], tuple[np.ndarray, np.ndarray]] = {}


def _vehicle_rays(rig: StereoRig, stride: int) -> tuple[np.ndarray, np.ndarray]:
    """Vehicle-frame rays of unit optical depth, (3, pixels) per strided pixel, and the camera centre."""
    key = (rig.model_dump_json(), stride)
    if key not in _ray_cache:
        if len(_ray_cache) > 8:
            _ray_cache.clear()
        v, u = np.mgrid[0 : rig.height_px : stride, 0 : rig.width_px : stride].astype(np.float64)
        cam = np.stack([(u - rig.cx_px) / rig.fx_px, (v - rig.cy_px) / rig.fy_px, np.ones_like(u)], axis=-1)
        t = rig.mount.vehicle_from_camera()
        rays = np.ascontiguousarray((cam.reshape(-1, 3) @ t[:3, :3].T).T.astype(np.float32))  # (3, H*W)
        _ray_cache[key] = (rays, t[:3, 3].astype(np.float32))
    return _ray_cache[key]


@dataclass(frozen=True)
class BevCells:
    """One frame's filled cells: centres (N, 2) in its vehicle frame and packed keys (N,)."""

    xy_m: np.ndarray
    keys: np.ndarray  # (height level << 8) | class id
    flat: np.ndarray  # (N,) raster cell index (row * size + col) of each centre


class BevRasterizer:
    """Rasterizes points or cells under one :class:`BevSpec`."""

    def __init__(self, spec: BevSpec):
        self.spec = spec
        self._table = spec.table()
        n, m = spec.size_px, spec.m_per_px
        # cell centres of every (row, col), for turning filled cells back into points
        self._centre_x = (n - 1 - np.arange(n) + 0.5) * m
        self._centre_y = (n / 2 - np.arange(n) - 0.5) * m

    def _cell_index(self, xy: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        n, m = self.spec.size_px, self.spec.m_per_px
        row = (n - 1 - np.floor(xy[:, 0] / m)).astype(np.int64)
        col = np.floor(n / 2 - xy[:, 1] / m).astype(np.int64)
        inside = (row >= 0) & (row < n) & (col >= 0) & (col < n)
        return row * n + col, inside

    def keys_for(self, points: BevPoints) -> tuple[np.ndarray, np.ndarray]:
        """(flat cell index, packed key) of the points inside the raster and the height/range limits."""
        spec = self.spec
        xyz, ids = points.xyz_m, points.class_ids
        if len(ids) and int(ids.max()) >= self._table.num_classes:
            raise BevError(f"class id {int(ids.max())} is outside the {self._table.name} table")
        x, y, z = xyz[:, 0], xyz[:, 1], xyz[:, 2]
        n, m = spec.size_px, spec.m_per_px
        row = (n - 1) - np.floor(x * (1.0 / m)).astype(np.int32)
        col = np.floor(n / 2 - y * (1.0 / m)).astype(np.int32)
        keep = (z >= spec.min_height_m) & (z <= spec.max_height_m) & (x * x + y * y <= spec.max_range_m**2)
        keep &= (row >= 0) & (row < n) & (col >= 0) & (col < n)
        level = np.floor((z[keep] - spec.min_height_m) * (1.0 / spec.height_quantum_m)).astype(np.int64)
        return row[keep].astype(np.int64) * n + col[keep], (level << 8) | ids[keep]

    def reduce_flat(self, flat: np.ndarray, keys: np.ndarray, into: np.ndarray | None = None) -> np.ndarray:
        """Flat array (size*size,) of winning keys per cell, -1 where empty; ``into`` adds to one."""
        n = self.spec.size_px
        best = np.full(n * n, -1, dtype=np.int64) if into is None else into
        np.maximum.at(best, flat, keys)
        return best

    def reduce(self, xy: np.ndarray, keys: np.ndarray, into: np.ndarray | None = None) -> np.ndarray:
        """As :meth:`reduce_flat`, for points given by vehicle-frame xy."""
        flat, inside = self._cell_index(xy)
        return self.reduce_flat(flat[inside], keys[inside], into)

    def cells(self, best: np.ndarray) -> BevCells:
        n = self.spec.size_px
        filled = np.nonzero(best >= 0)[0]
        rows, cols = np.divmod(filled, n)
        xy = np.stack([self._centre_x[rows], self._centre_y[cols]], axis=1)
        return BevCells(xy_m=xy, keys=best[filled], flat=filled)

    def to_raster(self, best: np.ndarray) -> np.ndarray:
        n = self.spec.size_px
        raster = np.where(best >= 0, best & 0xFF, 0).astype(np.uint8)
        return raster.reshape(n, n)

    def rasterize(self, points: BevPoints) -> np.ndarray:
        """Single-frame S-BEV (size x size uint8 class ids)."""
        return self.to_raster(self.reduce_flat(*self.keys_for(points)))


class BevAccumulator:
    """The paper's motion-compensated S-BEV of the current plus the last frames.

    ``push`` takes each frame's points and its pose in any fixed odometry frame (GNSS/INS,
    visual odometry or ground truth); only relative motion between frames is used.
    """

    def __init__(self, spec: BevSpec):
        self.spec = spec
        self.rasterizer = BevRasterizer(spec)
        self._history: deque[tuple[np.ndarray, BevCells]] = deque(maxlen=max(spec.frames_accumulated - 1, 1))
        self._keep_history = spec.frames_accumulated > 1

    def reset(self) -> None:
        self._history.clear()

    @property
    def frames_held(self) -> int:
        return len(self._history)

    def push(self, points: BevPoints, pose_odom_from_vehicle: np.ndarray) -> np.ndarray:
        pose = as_poses(pose_odom_from_vehicle, "pose_odom_from_vehicle")
        if pose.shape != (3,):
            raise BevError(f"expected one pose [x, y, theta], got shape {pose.shape}")
        current = self.rasterizer.reduce_flat(*self.rasterizer.keys_for(points))
        if self._history:
            all_xy = []
            all_keys = []
            for past_pose, cells in self._history:
                rel = se2_relative(pose, past_pose)  # past vehicle frame seen from the current one
                c, s = np.cos(rel[2]), np.sin(rel[2])
                moved = np.empty_like(cells.xy_m)
                moved[:, 0] = rel[0] + c * cells.xy_m[:, 0] - s * cells.xy_m[:, 1]
                moved[:, 1] = rel[1] + s * cells.xy_m[:, 0] + c * cells.xy_m[:, 1]
                all_xy.append(moved)
                all_keys.append(cells.keys)
            best = self.rasterizer.reduce(np.concatenate(all_xy), np.concatenate(all_keys), into=current.copy())
        else:
            best = current
        if self._keep_history:
            self._history.append((pose, self.rasterizer.cells(current)))
        return self.rasterizer.to_raster(best)

    # The history as bytes, exactly (a service keeps it in a shared session store): per frame its
    # pose (3 float64), then its filled cells as flat indices and keys (int64); the centres are
    # rebuilt from the indices, so nothing is rounded.
    _STATE_MAGIC = b"SBEVACC1"

    def to_bytes(self) -> bytes:
        parts = [self._STATE_MAGIC, struct.pack("<I", len(self._history))]
        for pose, cells in self._history:
            parts += [pose.astype("<f8").tobytes(), struct.pack("<I", len(cells.flat))]
            parts += [cells.flat.astype("<i8").tobytes(), cells.keys.astype("<i8").tobytes()]
        return b"".join(parts)

    @classmethod
    def from_bytes(cls, spec: BevSpec, data: bytes) -> BevAccumulator:
        """An accumulator with the history ``to_bytes`` wrote under the same spec."""
        acc = cls(spec)
        magic = cls._STATE_MAGIC
        try:
            if not data.startswith(magic):
                raise ValueError("not an accumulator state")
            off = len(magic)
            (frames,) = struct.unpack_from("<I", data, off)
            off += 4
            if frames > acc._history.maxlen:
                raise ValueError(f"{frames} frames held, the spec keeps {acc._history.maxlen}")
            for _ in range(frames):
                pose = np.frombuffer(data, "<f8", 3, off).astype(np.float64)
                (cells,) = struct.unpack_from("<I", data, off + 24)
                off += 28
                flat = np.frombuffer(data, "<i8", cells, off).astype(np.int64)
                keys = np.frombuffer(data, "<i8", cells, off + 8 * cells).astype(np.int64)
                off += 16 * cells
                if cells and (flat.min() < 0 or flat.max() >= spec.size_px**2):
                    raise ValueError("cell index outside the raster")
                best = np.full(spec.size_px**2, -1, np.int64)
                best[flat] = keys
                acc._history.append((pose, acc.rasterizer.cells(best)))
            if off != len(data):
                raise ValueError("trailing bytes")
        except (ValueError, struct.error) as exc:
            raise BevError(f"corrupt S-BEV accumulator state ({exc})") from None
        return acc


class OnlineSbev:
    """The S-BEV of a vehicle on the move, frame by frame: dead-reckons its own odometry from each
    frame's INS velocities (those of frame k-1 carry it to frame k, as
    :func:`sbev.datasets.drive.integrate_odometry` does offline) and accumulates the last frames.

    The server keeps one per session (as bytes, in the session store); a client that sends
    S-BEVs keeps one itself.
    """

    _MAGIC = b"SBEVONL1"

    def __init__(self, spec: BevSpec):
        self.spec = spec
        self.accumulator = BevAccumulator(spec)
        self.pose_odom = np.zeros(3)
        self.velocity = (0.0, 0.0)  # speed m/s, yaw rate rad/s of the last frame
        self.t_s: float | None = None

    def advance(self, t_s: float, speed_mps: float, yaw_rate_radps: float) -> None:
        """Move to frame time ``t_s`` (whether or not the frame has images)."""
        from sbev.geometry import odometry_step

        dt = 0.0 if self.t_s is None else t_s - self.t_s
        self.pose_odom = odometry_step(self.pose_odom, dt, *self.velocity)
        self.velocity = (float(speed_mps), float(yaw_rate_radps))
        self.t_s = float(t_s)

    def push(self, points: BevPoints) -> np.ndarray:
        """This frame's points -> the accumulated S-BEV at the current odometry pose."""
        return self.accumulator.push(points, self.pose_odom)

    def to_bytes(self) -> bytes:
        t = np.nan if self.t_s is None else self.t_s
        head = np.array([t, *self.pose_odom, *self.velocity], "<f8").tobytes()
        return self._MAGIC + head + self.accumulator.to_bytes()

    @classmethod
    def from_bytes(cls, spec: BevSpec, data: bytes, cells: bool = True) -> OnlineSbev:
        """The state ``to_bytes`` wrote under ``spec``; ``cells=False`` keeps only its odometry
        (for a new spec, under which the old cells would not parse or would mean nothing)."""
        if not data.startswith(cls._MAGIC) or len(data) < len(cls._MAGIC) + 48:
            raise BevError("corrupt online S-BEV state")
        head = np.frombuffer(data, "<f8", 6, len(cls._MAGIC)).astype(np.float64)
        out = cls(spec)
        out.t_s = None if np.isnan(head[0]) else float(head[0])
        out.pose_odom = head[1:4].copy()
        out.velocity = (float(head[4]), float(head[5]))
        if cells:
            out.accumulator = BevAccumulator.from_bytes(spec, data[len(cls._MAGIC) + 48 :])
        return out
