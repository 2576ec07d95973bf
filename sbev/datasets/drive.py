"""The drive interface every reader serves, image loading, and reader detection."""

from __future__ import annotations

from abc import ABC, abstractmethod
from pathlib import Path

import cv2
import numpy as np

from sbev.camera import StereoRig
from sbev.datasets.sensors import GnssFixes, InsVelocities
from sbev.errors import DatasetError
from sbev.geometry import odometry_step


def read_rgb(path: Path) -> np.ndarray:
    """HxWx3 uint8 RGB (grey images are expanded), or a DatasetError naming the file."""
    path = Path(path)
    if not path.is_file():
        raise DatasetError("image not found", path)
    img = cv2.imread(str(path), cv2.IMREAD_COLOR)
    if img is None:
        raise DatasetError("cannot decode image", path)
    return cv2.cvtColor(img, cv2.COLOR_BGR2RGB)


def read_depth_cm_png(path: Path) -> np.ndarray:
    """vKITTI2 depth: uint16 PNG in centimetres -> float32 metres."""
    path = Path(path)
    if not path.is_file():
        raise DatasetError("depth image not found", path)
    img = cv2.imread(str(path), cv2.IMREAD_ANYDEPTH)
    if img is None or img.dtype != np.uint16:
        raise DatasetError("not a 16-bit depth PNG", path)
    return img.astype(np.float32) / 100.0


def integrate_odometry(timestamps_s: np.ndarray, speed_mps: np.ndarray, yaw_rate_radps: np.ndarray) -> np.ndarray:
    """Dead-reckoned poses (N, 3) from INS velocities, starting at the origin; the velocities of
    frame k-1 carry the vehicle to frame k."""
    n = len(timestamps_s)
    poses = np.zeros((n, 3))
    for k in range(1, n):
        dt = timestamps_s[k] - timestamps_s[k - 1]
        poses[k] = odometry_step(poses[k - 1], dt, speed_mps[k - 1], yaw_rate_radps[k - 1])
    return poses


class Drive(ABC):
    """One vehicle's recording: stereo images, rig, timestamps and, where known, poses and sensors."""

    kind: str = "drive"

    def __init__(
        self,
        root: Path,
        rig: StereoRig,
        timestamps_s: np.ndarray,
        poses_map: np.ndarray | None,
        gnss: GnssFixes | None = None,
        ins: InsVelocities | None = None,
    ):
        self.root = Path(root)
        self.rig = rig
        self.timestamps_s = np.asarray(timestamps_s, dtype=np.float64)
        self.poses_map = poses_map
        self.gnss = gnss
        self.ins = ins
        if poses_map is not None and len(poses_map) != len(self.timestamps_s):
            raise DatasetError(f"{len(poses_map)} poses for {len(self.timestamps_s)} frames", self.root)

    def __len__(self) -> int:
        return len(self.timestamps_s)

    @abstractmethod
    def left_rgb(self, i: int) -> np.ndarray: ...

    @abstractmethod
    def right_rgb(self, i: int) -> np.ndarray: ...

    def gt_depth_m(self, i: int) -> np.ndarray | None:
        """Ground-truth depth of the left image, where the dataset has it."""
        return None

    def gt_class_ids(self, i: int) -> np.ndarray | None:
        """Ground-truth S-BEV class ids of the left image, where the dataset has labels."""
        return None

    def has_full_ins(self) -> bool:
        """An ins.txt row for every frame: dead reckoning alone can compensate motion."""
        return self.ins is not None and len(self.ins.frame) == len(self)

    def deployed_odometry(self) -> str:
        """The ``odometry_poses`` source a deployed vehicle has: ``ins`` where it covers every frame."""
        return "ins" if self.has_full_ins() else "auto"

    def odometry_poses(self, source: str = "auto") -> np.ndarray:
        """Poses for motion compensation: ``auto`` takes ground truth where known, else INS dead
        reckoning; ``ins`` always dead-reckons (what a deployed vehicle has)."""
        if source not in ("auto", "ins"):
            raise DatasetError(f"unknown odometry source {source!r} (auto or ins)", self.root)
        if self.poses_map is not None and source == "auto":
            return self.poses_map
        if self.has_full_ins():
            return integrate_odometry(self.ins.timestamp_s, self.ins.speed_mps, self.ins.yaw_rate_radps)
        raise DatasetError("drive has neither poses nor a full ins.txt for motion compensation", self.root)

    def sensor_rows(self) -> tuple[np.ndarray, np.ndarray, dict[int, tuple[np.ndarray, float]]]:
        """Per frame speed and yaw rate (from ins.txt, or differenced poses when it is missing) and
        GNSS fixes by frame."""
        n = len(self)
        if self.ins is not None:
            speed = np.zeros(n)
            yaw = np.zeros(n)
            speed[self.ins.frame] = self.ins.speed_mps
            yaw[self.ins.frame] = self.ins.yaw_rate_radps
        elif self.poses_map is not None:
            dt = np.maximum(np.diff(self.timestamps_s), 1e-6)
            step = np.diff(self.poses_map, axis=0)
            speed = np.append(np.hypot(step[:, 0], step[:, 1]) / dt, 0.0)
            yaw = np.append(np.arctan2(np.sin(step[:, 2]), np.cos(step[:, 2])) / dt, 0.0)
        else:
            raise DatasetError("the drive has neither ins.txt nor poses: the filter needs odometry", self.root)
        fixes = {}
        if self.gnss is not None:
            for f, xy, s in zip(self.gnss.frame, self.gnss.xy_m, self.gnss.sigma_m, strict=True):
                fixes[int(f)] = (np.asarray(xy, float), float(s))
        return speed, yaw, fixes

    def _check_index(self, i: int) -> None:
        if not 0 <= i < len(self):
            raise DatasetError(f"frame {i} out of range 0..{len(self) - 1}", self.root)


def open_drive(path: Path | str, **kwargs) -> Drive:
    """Open a vKITTI2 variation folder or a KITTI odometry sequence folder."""
    from sbev.datasets.kitti import KittiDrive, is_kitti_sequence
    from sbev.datasets.vkitti2 import VKitti2Drive, is_vkitti2_variation

    path = Path(path)
    if not path.is_dir():
        raise DatasetError("drive folder not found", path)
    if is_vkitti2_variation(path):
        return VKitti2Drive(path, **kwargs)
    if is_kitti_sequence(path):
        return KittiDrive(path, **kwargs)
    raise DatasetError(
        "not a drive: expected a vKITTI2 variation (frames/rgb/Camera_0, intrinsic.txt, extrinsic.txt) "
        "or a KITTI odometry sequence (calib.txt, times.txt, image_0|image_2)",
        path,
    )
