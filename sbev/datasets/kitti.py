"""KITTI odometry layout: ``SEQ/calib.txt``, ``SEQ/times.txt``, ``SEQ/image_0|1`` (grey) or
``SEQ/image_2|3`` (colour), and poses (``SEQ/poses.txt``, or ``SEQ/../../poses/SEQ.txt`` as the
benchmark ships them; 12 numbers per row, the row-major 3x4 world_from_camera of the left camera).
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from sbev.camera import CameraMount, read_kitti_calib, with_image_size
from sbev.datasets.drive import Drive, read_rgb
from sbev.datasets.sensors import read_gnss, read_ins, read_table, read_times
from sbev.errors import DatasetError
from sbev.geometry import ground_pose_from_camworld


def is_kitti_sequence(path: Path) -> bool:
    return (path / "calib.txt").is_file() and ((path / "image_0").is_dir() or (path / "image_2").is_dir())


def read_kitti_poses(path: Path) -> np.ndarray:
    """(N, 3, 4) world_from_camera matrices of a KITTI poses file."""
    data, lines = read_table(Path(path), 12)
    if len(data) == 0:
        raise DatasetError("no poses", path)
    mats = data.reshape(-1, 3, 4)
    det = np.linalg.det(mats[:, :, :3])
    bad = np.nonzero(np.abs(det - 1.0) > 1e-2)[0]
    if len(bad):
        raise DatasetError("rotation part is not a rotation", path, lines[bad[0]])
    return mats


def kitti_ground_poses(path: Path, mount: CameraMount | None = None) -> np.ndarray:
    """Vehicle ground poses (N, 3) from a KITTI poses file, the camera offset by its mounting."""
    cam = ground_pose_from_camworld(read_kitti_poses(path))
    return (mount or CameraMount()).vehicles_from_camera_ground(cam)


class KittiDrive(Drive):
    kind = "kitti"

    def __init__(
        self, root: Path, mount: CameraMount | None = None, poses: Path | None = None, color: bool | None = None
    ):
        root = Path(root)
        if color is None:
            color = (root / "image_2").is_dir()
        cams = (2, 3) if color else (0, 1)
        self._dirs = [root / f"image_{c}" for c in cams]
        for d in self._dirs:
            if not d.is_dir():
                raise DatasetError("image folder not found", d)
        self._images = [sorted(d.glob("*.png")) for d in self._dirs]
        timestamps = read_times(root / "times.txt")
        for d, imgs in zip(self._dirs, self._images, strict=True):
            if len(imgs) != len(timestamps):
                raise DatasetError(f"{len(imgs)} images but {len(timestamps)} rows in times.txt", d)
        if not len(timestamps):
            raise DatasetError("no frames", root / "times.txt")
        mount = mount or CameraMount(height_m=1.65)
        rig = read_kitti_calib(root / "calib.txt", mount=mount, cameras=cams)
        first = read_rgb(self._images[0][0])
        rig = with_image_size(rig, first.shape[1], first.shape[0])
        pose_file = poses or next(
            (p for p in (root / "poses.txt", root.parent.parent / "poses" / f"{root.name}.txt") if p.is_file()), None
        )
        poses_map = None
        if pose_file is not None:
            poses_map = kitti_ground_poses(pose_file, mount)
            if len(poses_map) != len(timestamps):
                raise DatasetError(f"{len(poses_map)} poses for {len(timestamps)} frames", pose_file)
        gnss = read_gnss(root / "gnss.txt") if (root / "gnss.txt").is_file() else None
        ins = read_ins(root / "ins.txt") if (root / "ins.txt").is_file() else None
        super().__init__(root, rig, timestamps, poses_map, gnss, ins)

    def left_rgb(self, i: int) -> np.ndarray:
        self._check_index(i)
        return read_rgb(self._images[0][i])

    def right_rgb(self, i: int) -> np.ndarray:
        self._check_index(i)
        return read_rgb(self._images[1][i])
