"""Routes: ground-plane trajectories to lay worlds along or build topological maps from.

``kitti00`` is the real KITTI odometry 00 ground truth, shipped inside the package. A path reads a
KITTI poses file (12 columns) or a TUM trajectory (``t x y z qx qy qz qw``, z up). Coordinates in
any metric frame are accepted; the first position becomes the local origin, and ``origin_m``
keeps the offset so that georeferenced routes (millions of metres) lose no precision.
"""

from __future__ import annotations

import gzip
from dataclasses import dataclass
from importlib import resources
from pathlib import Path

import numpy as np

from sbev.datasets.kitti import read_kitti_poses
from sbev.datasets.sensors import read_table, read_times
from sbev.errors import DatasetError
from sbev.geometry import ground_pose_from_camworld, wrap_angle

BUILTIN_ROUTES = ("kitti00",)
KITTI_FPS = 10.0


@dataclass(frozen=True)
class Route:
    name: str
    poses_map: np.ndarray  # (N, 3) local map frame
    timestamps_s: np.ndarray  # (N,)
    origin_m: np.ndarray  # (2,) subtracted from the source coordinates


def _localise(name: str, poses: np.ndarray, times: np.ndarray) -> Route:
    origin = poses[0, :2].copy()
    local = poses.copy()
    local[:, :2] -= origin
    return Route(name=name, poses_map=local, timestamps_s=times - times[0], origin_m=origin)


def _kitti00() -> Route:
    data = resources.files("sbev.data")
    with gzip.open(data.joinpath("kitti00_poses.txt.gz").open("rb"), "rt") as fh:
        mats = np.loadtxt(fh).reshape(-1, 3, 4)
    with gzip.open(data.joinpath("kitti00_times.txt.gz").open("rb"), "rt") as fh:
        times = np.loadtxt(fh)
    return _localise("kitti00", ground_pose_from_camworld(mats), times)


def read_tum(path: Path) -> tuple[np.ndarray, np.ndarray]:
    """(poses (N, 3), timestamps (N,)) of a TUM trajectory; heading is the yaw of the quaternion."""
    data, lines = read_table(Path(path), 8)
    if len(data) == 0:
        raise DatasetError("no poses", path)
    t, x, y = data[:, 0], data[:, 1], data[:, 2]
    qx, qy, qz, qw = data[:, 4], data[:, 5], data[:, 6], data[:, 7]
    norm = np.sqrt(qx**2 + qy**2 + qz**2 + qw**2)
    bad = np.nonzero(np.abs(norm - 1.0) > 1e-2)[0]
    if len(bad):
        raise DatasetError("quaternion is not unit length", path, lines[bad[0]])
    yaw = np.arctan2(2 * (qw * qz + qx * qy), 1 - 2 * (qy**2 + qz**2))
    back = np.nonzero(np.diff(t) < 0)[0]
    if len(back):
        raise DatasetError("timestamp goes backwards", path, lines[back[0] + 1])
    return np.stack([x, y, wrap_angle(yaw)], axis=1), t


def load_route(spec: str | Path) -> Route:
    """A built-in route by name, or a trajectory file (KITTI poses or TUM, told apart by columns)."""
    if str(spec) == "kitti00":
        return _kitti00()
    path = Path(spec)
    if not path.is_file():
        raise DatasetError(f"not a built-in route ({', '.join(BUILTIN_ROUTES)}) nor a file", path)
    first = next((ln.split() for ln in path.read_text().splitlines() if ln.strip() and not ln.startswith("#")), [])
    if len(first) == 12:
        poses = ground_pose_from_camworld(read_kitti_poses(path))
        times = np.arange(len(poses)) / KITTI_FPS
        sibling = path.with_name("times.txt")
        if sibling.is_file():
            times = read_times(sibling)
            if len(times) != len(poses):
                raise DatasetError(f"{len(times)} timestamps for {len(poses)} poses", sibling)
        return _localise(path.stem, poses, times)
    if len(first) == 8:
        poses, times = read_tum(path)
        return _localise(path.stem, poses, times)
    raise DatasetError(f"expected 12 columns (KITTI poses) or 8 (TUM), found {len(first)}", path, 1)


def tum_text(timestamps_s: np.ndarray, poses_map: np.ndarray) -> str:
    """A TUM trajectory (``t x y z qx qy qz qw``, z = 0, yaw about z), what ``read_tum`` and the
    ``evo`` tools read."""
    lines = ["# timestamp x y z qx qy qz qw"]
    for t, (x, y, th) in zip(timestamps_s, poses_map, strict=True):
        lines.append(f"{t:.6f} {x:.4f} {y:.4f} 0.0 0.0 0.0 {np.sin(th / 2):.8f} {np.cos(th / 2):.8f}")
    return "\n".join(lines) + "\n"
