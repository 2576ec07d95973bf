"""Virtual KITTI 2 layout: reader and writer of one variation folder.

::

    VARIATION/intrinsic.txt      frame cameraID K[0,0] K[1,1] K[0,2] K[1,2]
    VARIATION/extrinsic.txt      frame cameraID + row-major 4x4 camera_from_world (world: y down)
    VARIATION/colors.txt         Category r g b (also looked for in the scene folder above)
    VARIATION/frames/rgb/Camera_{0,1}/rgb_00000.jpg
    VARIATION/frames/depth/Camera_{0,1}/depth_00000.png                 uint16 centimetres
    VARIATION/frames/classSegmentation/Camera_{0,1}/classgt_00000.png   colours of colors.txt

Ours beside them (optional for real vKITTI2): ``rig.json`` (camera mounting), ``times.txt``,
``gnss.txt``, ``ins.txt`` (see :mod:`sbev.datasets.sensors`).
"""

from __future__ import annotations

import json
import os
import shutil
from pathlib import Path

import cv2
import numpy as np

from sbev.camera import CameraMount, StereoRig, read_vkitti2_extrinsics, read_vkitti2_intrinsics
from sbev.datasets.drive import Drive, read_depth_cm_png, read_rgb
from sbev.datasets.sensors import (
    GnssFixes,
    InsVelocities,
    format_gnss,
    format_ins,
    format_times,
    read_gnss,
    read_ins,
    read_times,
)
from sbev.errors import DatasetError
from sbev.geometry import MAP_FROM_CAMWORLD, as_poses, ground_pose_from_camworld
from sbev.io import atomic_write_text
from sbev.segmentation import LabelImageSegmenter

# vKITTI2's categories and colours, plus those SynthRoute adds.
VKITTI2_COLORS: list[tuple[str, tuple[int, int, int]]] = [
    ("Terrain", (210, 0, 200)),
    ("Sky", (90, 200, 255)),
    ("Tree", (0, 199, 0)),
    ("Vegetation", (90, 240, 0)),
    ("Building", (140, 140, 140)),
    ("Road", (100, 60, 100)),
    ("GuardRail", (250, 100, 255)),
    ("TrafficSign", (255, 255, 0)),
    ("TrafficLight", (200, 200, 0)),
    ("Pole", (255, 130, 0)),
    ("Misc", (80, 80, 80)),
    ("Truck", (160, 60, 60)),
    ("Car", (255, 127, 80)),
    ("Van", (0, 139, 139)),
    ("Undefined", (0, 0, 0)),
]
DEFAULT_FPS = 10.0


def is_vkitti2_variation(path: Path) -> bool:
    return (path / "frames" / "rgb" / "Camera_0").is_dir() and (path / "extrinsic.txt").is_file()


def read_colors(path: Path) -> list[tuple[str, tuple[int, int, int]]]:
    """``colors.txt``: a ``Category r g b`` header, then one category per line."""
    path = Path(path)
    if not path.is_file():
        raise DatasetError("file not found", path)
    out: list[tuple[str, tuple[int, int, int]]] = []
    with path.open() as fh:
        for lineno, line in enumerate(fh, start=1):
            parts = line.split()
            if not parts or (lineno == 1 and parts[0].lower() == "category"):
                continue
            if len(parts) != 4:
                raise DatasetError(f"expected 'Category r g b', found {len(parts)} columns", path, lineno)
            try:
                rgb = tuple(int(p) for p in parts[1:])
            except ValueError:
                raise DatasetError("colour values must be integers", path, lineno) from None
            if not all(0 <= c <= 255 for c in rgb):
                raise DatasetError("colour values must be in 0..255", path, lineno)
            out.append((parts[0], rgb))  # type: ignore[arg-type]
    if not out:
        raise DatasetError("no categories", path)
    return out


def _pose_se3(pose: np.ndarray) -> np.ndarray:
    """4x4 map_from_vehicle of a ground pose (z = 0 on the road)."""
    c, s = np.cos(pose[2]), np.sin(pose[2])
    m = np.eye(4)
    m[:2, :2] = [[c, -s], [s, c]]
    m[:2, 3] = pose[:2]
    return m


_CAMWORLD_FROM_MAP = np.eye(4)
_CAMWORLD_FROM_MAP[:3, :3] = MAP_FROM_CAMWORLD.T


class VKitti2Drive(Drive):
    kind = "vkitti2"

    def __init__(self, root: Path, mount: CameraMount | None = None):
        root = Path(root)
        intr = read_vkitti2_intrinsics(root / "intrinsic.txt")
        extr = read_vkitti2_extrinsics(root / "extrinsic.txt")
        frames = sorted({f for f, cam in extr if cam == 0})
        for f in frames:
            for cam in (0, 1):
                if (f, cam) not in extr:
                    raise DatasetError(f"frame {f} camera {cam} missing", root / "extrinsic.txt")
                if (f, cam) not in intr:
                    raise DatasetError(f"frame {f} camera {cam} missing", root / "intrinsic.txt")
        self.frames = frames
        images = sorted((root / "frames" / "rgb" / "Camera_0").glob("rgb_*.jpg"))
        if len(images) != len(frames):
            raise DatasetError(
                f"{len(images)} images in frames/rgb/Camera_0 but {len(frames)} frames in extrinsic.txt", root
            )
        first = read_rgb(self._rgb_path(root, 0, frames[0]))
        fx, fy, cx, cy = intr[(frames[0], 0)]
        cam0 = np.linalg.inv(extr[(frames[0], 0)])
        cam1 = np.linalg.inv(extr[(frames[0], 1)])
        baseline = float(np.linalg.norm(cam1[:3, 3] - cam0[:3, 3]))
        if baseline <= 0:
            raise DatasetError("camera 0 and camera 1 coincide in frame 0", root / "extrinsic.txt")
        rig_file = root / "rig.json"
        if mount is None and rig_file.is_file():
            try:
                mount = CameraMount.model_validate(json.loads(rig_file.read_text())["mount"])
            except (ValueError, KeyError) as exc:
                raise DatasetError(f"bad camera mounting: {exc}", rig_file) from None
        rig = StereoRig(
            width_px=first.shape[1],
            height_px=first.shape[0],
            fx_px=fx,
            fy_px=fy,
            cx_px=cx,
            cy_px=cy,
            baseline_m=baseline,
            mount=mount or CameraMount(),
        )
        world_from_cam = np.stack([np.linalg.inv(extr[(f, 0)]) for f in frames])
        cam_ground = ground_pose_from_camworld(world_from_cam)
        poses = rig.mount.vehicles_from_camera_ground(cam_ground)
        times = root / "times.txt"
        if times.is_file():
            timestamps = read_times(times)
            if len(timestamps) != len(frames):
                raise DatasetError(f"{len(timestamps)} timestamps for {len(frames)} frames", times)
        else:
            timestamps = np.arange(len(frames)) / DEFAULT_FPS
        gnss = read_gnss(root / "gnss.txt") if (root / "gnss.txt").is_file() else None
        ins = read_ins(root / "ins.txt") if (root / "ins.txt").is_file() else None
        super().__init__(root, rig, timestamps, poses, gnss, ins)
        colors = root / "colors.txt"
        if not colors.is_file() and (root.parent / "colors.txt").is_file():
            colors = root.parent / "colors.txt"
        self._colors_path = colors if colors.is_file() else None
        self._label_segmenter: LabelImageSegmenter | None = None

    @staticmethod
    def _rgb_path(root: Path, cam: int, frame: int) -> Path:
        return root / "frames" / "rgb" / f"Camera_{cam}" / f"rgb_{frame:05d}.jpg"

    def left_rgb(self, i: int) -> np.ndarray:
        self._check_index(i)
        return read_rgb(self._rgb_path(self.root, 0, self.frames[i]))

    def right_rgb(self, i: int) -> np.ndarray:
        self._check_index(i)
        return read_rgb(self._rgb_path(self.root, 1, self.frames[i]))

    def gt_depth_m(self, i: int) -> np.ndarray | None:
        self._check_index(i)
        path = self.root / "frames" / "depth" / "Camera_0" / f"depth_{self.frames[i]:05d}.png"
        return read_depth_cm_png(path) if path.is_file() else None

    def gt_label_image(self, i: int) -> np.ndarray | None:
        self._check_index(i)
        path = self.root / "frames" / "classSegmentation" / "Camera_0" / f"classgt_{self.frames[i]:05d}.png"
        return read_rgb(path) if path.is_file() else None

    def label_segmenter(self) -> LabelImageSegmenter:
        if self._colors_path is None:
            raise DatasetError("no colors.txt in the variation or scene folder", self.root)
        if self._label_segmenter is None:
            self._label_segmenter = LabelImageSegmenter(read_colors(self._colors_path))
        return self._label_segmenter

    def gt_class_ids(self, i: int) -> np.ndarray | None:
        image = self.gt_label_image(i)
        return None if image is None else self.label_segmenter().segment(image)


def _write_image(path: Path, rgb: np.ndarray, params: list[int] | None = None) -> None:
    ok = cv2.imwrite(str(path), cv2.cvtColor(np.ascontiguousarray(rgb), cv2.COLOR_RGB2BGR), params or [])
    if not ok:
        raise DatasetError("cannot write image", path)


def _depth_cm(depth_m: np.ndarray) -> np.ndarray:
    d = np.where(np.isfinite(depth_m) & (depth_m > 0), depth_m * 100.0, 65535.0)
    return np.clip(np.round(d), 0, 65535).astype(np.uint16)


def write_frame_files(
    root: Path,
    frame: int,
    left_rgb: np.ndarray,
    right_rgb: np.ndarray,
    depth_m: tuple[np.ndarray, np.ndarray] | None = None,
    class_rgb: tuple[np.ndarray, np.ndarray] | None = None,
    jpeg_quality: int = 95,
) -> None:
    """The image files of one frame under a variation folder ``root``."""
    frames = Path(root) / "frames"
    quality = [cv2.IMWRITE_JPEG_QUALITY, jpeg_quality]
    for cam, img in enumerate((left_rgb, right_rgb)):
        _write_image(frames / "rgb" / f"Camera_{cam}" / f"rgb_{frame:05d}.jpg", img, quality)
    if depth_m is not None:
        for cam, d in enumerate(depth_m):
            path = frames / "depth" / f"Camera_{cam}" / f"depth_{frame:05d}.png"
            if not cv2.imwrite(str(path), _depth_cm(d)):
                raise DatasetError("cannot write depth image", path)
    if class_rgb is not None:
        for cam, img in enumerate(class_rgb):
            _write_image(frames / "classSegmentation" / f"Camera_{cam}" / f"classgt_{frame:05d}.png", img)


class VKitti2Writer:
    """Writes one variation folder; files appear at ``out_dir`` only when :meth:`finish` succeeds.

    Frames are written into a hidden sibling folder which is renamed into place at the end, so
    an interrupted run leaves no half-written drive behind.
    """

    def __init__(
        self,
        out_dir: Path,
        rig: StereoRig,
        categories: list[tuple[str, tuple[int, int, int]]] | None = None,
        jpeg_quality: int = 95,
    ):
        self.out_dir = Path(out_dir)
        self.rig = rig
        self.categories = categories or VKITTI2_COLORS
        self.jpeg_quality = jpeg_quality
        self.out_dir.parent.mkdir(parents=True, exist_ok=True)
        self._tmp = self.out_dir.parent / f".{self.out_dir.name}.partial-{os.getpid()}"
        if self._tmp.exists():
            shutil.rmtree(self._tmp)
        for sub in ("rgb", "depth", "classSegmentation"):
            for cam in (0, 1):
                (self._tmp / "frames" / sub / f"Camera_{cam}").mkdir(parents=True)
        self._poses: dict[int, np.ndarray] = {}

    def __enter__(self) -> VKitti2Writer:
        return self

    def __exit__(self, exc_type, exc, tb) -> None:
        if exc_type is not None:
            self.abort()

    def abort(self) -> None:
        shutil.rmtree(self._tmp, ignore_errors=True)

    @property
    def staging_dir(self) -> Path:
        """Where frames go until :meth:`finish`; other processes may write frames there too."""
        return self._tmp

    def record_pose(self, frame: int, pose_map_from_vehicle: np.ndarray) -> None:
        self._poses[frame] = as_poses(pose_map_from_vehicle, "pose_map_from_vehicle")

    def write_frame(
        self,
        frame: int,
        pose_map_from_vehicle: np.ndarray,
        left_rgb: np.ndarray,
        right_rgb: np.ndarray,
        depth_m: tuple[np.ndarray, np.ndarray] | None = None,
        class_rgb: tuple[np.ndarray, np.ndarray] | None = None,
    ) -> None:
        """One stereo frame; ``depth_m`` and ``class_rgb`` are (left, right) pairs when given."""
        self.rig.check_image(left_rgb, f"frame {frame} left")
        self.rig.check_image(right_rgb, f"frame {frame} right")
        self.record_pose(frame, pose_map_from_vehicle)
        write_frame_files(self._tmp, frame, left_rgb, right_rgb, depth_m, class_rgb, self.jpeg_quality)

    def camera_from_world(self, pose: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """(camera 0, camera 1) camera_from_world matrices of a vehicle pose."""
        world_from_cam0 = _CAMWORLD_FROM_MAP @ _pose_se3(pose) @ self.rig.mount.vehicle_from_camera()
        cam0_from_cam1 = np.eye(4)
        cam0_from_cam1[0, 3] = self.rig.baseline_m
        world_from_cam1 = world_from_cam0 @ cam0_from_cam1
        return np.linalg.inv(world_from_cam0), np.linalg.inv(world_from_cam1)

    def finish(self, timestamps_s: np.ndarray, gnss: GnssFixes | None = None, ins: InsVelocities | None = None) -> Path:
        frames = sorted(self._poses)
        if len(timestamps_s) != len(frames):
            raise DatasetError(f"{len(timestamps_s)} timestamps for {len(frames)} frames written", self.out_dir)
        r = self.rig
        intr = ["frame cameraID K[0,0] K[1,1] K[0,2] K[1,2]"]
        extr = ["frame cameraID r1,1 r1,2 r1,3 t1 r2,1 r2,2 r2,3 t2 r3,1 r3,2 r3,3 t3 0 0 0 1"]
        for f in frames:
            mats = self.camera_from_world(self._poses[f])
            for cam in (0, 1):
                intr.append(f"{f} {cam} {r.fx_px:.6f} {r.fy_px:.6f} {r.cx_px:.6f} {r.cy_px:.6f}")
                extr.append(f"{f} {cam} " + " ".join(f"{v:.9f}" for v in mats[cam].ravel()))
        atomic_write_text(self._tmp / "intrinsic.txt", "\n".join(intr) + "\n")
        atomic_write_text(self._tmp / "extrinsic.txt", "\n".join(extr) + "\n")
        colors = ["Category r g b"] + [f"{n} {c[0]} {c[1]} {c[2]}" for n, c in self.categories]
        atomic_write_text(self._tmp / "colors.txt", "\n".join(colors) + "\n")
        atomic_write_text(
            self._tmp / "rig.json", json.dumps({"rig": r.model_dump(), "mount": r.mount.model_dump()}, indent=2) + "\n"
        )
        atomic_write_text(self._tmp / "times.txt", format_times(np.asarray(timestamps_s)))
        if gnss is not None:
            atomic_write_text(self._tmp / "gnss.txt", format_gnss(gnss))
        if ins is not None:
            atomic_write_text(self._tmp / "ins.txt", format_ins(ins))
        if self.out_dir.exists():
            old = self.out_dir.parent / f".{self.out_dir.name}.old-{os.getpid()}"
            os.replace(self.out_dir, old)
            os.replace(self._tmp, self.out_dir)
            shutil.rmtree(old)
        else:
            os.replace(self._tmp, self.out_dir)
        return self.out_dir
