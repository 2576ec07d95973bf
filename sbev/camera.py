"""Stereo rig: pinhole intrinsics, baseline and the left camera's mounting in the vehicle frame.

Vehicle frame: x forward, y left, z up, origin on the ground. Camera optical frame: x right,
y down, z forward. ``pitch_rad`` positive tilts the camera down towards the road.
"""

from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np
from pydantic import BaseModel, ConfigDict, Field

from sbev.errors import CameraError, DatasetError

# Columns are the camera axes (x right, y down, z forward) written in the vehicle frame.
VEHICLE_FROM_OPTICAL = np.array([[0.0, 0.0, 1.0], [-1.0, 0.0, 0.0], [0.0, -1.0, 0.0]])


def resize_nearest(image: np.ndarray, width_px: int, height_px: int) -> np.ndarray:
    """Nearest-neighbour resize on the pixel-centre convention of INTER_AREA, INTER_LINEAR and
    ``StereoRig.scaled``: each output pixel takes the input pixel under its centre. OpenCV's
    INTER_NEAREST takes the one under its top-left corner instead: a label image downsampled
    621 -> 320 with it sat a pixel up and left of its image, and the segmenter trained on it saw
    kerbs and markings a pixel lower, nearer, and narrower apart (KITTI 00, the other lane 3.5 m
    aside registered 0.14 m short of it, docs/experiments.md)."""
    return cv2.resize(image, (width_px, height_px), interpolation=cv2.INTER_NEAREST_EXACT)


def _rot_x(a: float) -> np.ndarray:
    c, s = np.cos(a), np.sin(a)
    return np.array([[1.0, 0.0, 0.0], [0.0, c, -s], [0.0, s, c]])


def _rot_y(a: float) -> np.ndarray:
    c, s = np.cos(a), np.sin(a)
    return np.array([[c, 0.0, s], [0.0, 1.0, 0.0], [-s, 0.0, c]])


def _rot_z(a: float) -> np.ndarray:
    c, s = np.cos(a), np.sin(a)
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


class CameraMount(BaseModel):
    """Where the left camera sits on the vehicle."""

    model_config = ConfigDict(frozen=True, extra="forbid")

    height_m: float = Field(1.65, gt=0.0, description="optical centre above the road")
    pitch_rad: float = Field(0.0, ge=-1.2, le=1.2, description="positive looks down")
    roll_rad: float = Field(0.0, ge=-1.2, le=1.2)
    yaw_rad: float = Field(0.0, ge=-np.pi, le=np.pi, description="positive looks left")
    forward_m: float = Field(0.0, description="ahead of the vehicle origin")
    lateral_m: float = Field(0.0, description="left of the vehicle origin")

    def vehicles_from_camera_ground(self, camera_ground_poses: np.ndarray) -> np.ndarray:
        """Vehicle ground poses (N, 3) from the left camera's ground poses, undoing the mounting's
        forward / lateral offset and yaw."""
        from sbev.geometry import se2_compose, se2_inverse

        return se2_compose(camera_ground_poses, se2_inverse(np.array([self.forward_m, self.lateral_m, self.yaw_rad])))

    def vehicle_from_camera(self) -> np.ndarray:
        """4x4 transform taking left-camera optical coordinates to the vehicle frame."""
        rot = _rot_z(self.yaw_rad) @ _rot_y(self.pitch_rad) @ _rot_x(self.roll_rad) @ VEHICLE_FROM_OPTICAL
        out = np.eye(4)
        out[:3, :3] = rot
        out[:3, 3] = [self.forward_m, self.lateral_m, self.height_m]
        return out


class StereoRig(BaseModel):
    """A rectified stereo pair: shared intrinsics, horizontal baseline, left-camera mounting."""

    model_config = ConfigDict(frozen=True, extra="forbid")

    width_px: int = Field(gt=0)
    height_px: int = Field(gt=0)
    fx_px: float = Field(gt=0.0)
    fy_px: float = Field(gt=0.0)
    cx_px: float
    cy_px: float
    baseline_m: float = Field(gt=0.0)
    mount: CameraMount = CameraMount()

    def intrinsic_matrix(self) -> np.ndarray:
        return np.array([[self.fx_px, 0.0, self.cx_px], [0.0, self.fy_px, self.cy_px], [0.0, 0.0, 1.0]])

    def scaled(self, scale: float) -> StereoRig:
        """The same rig seen at another image scale (pixel-centre convention of OpenCV resize)."""
        if not 0.0 < scale <= 4.0:
            raise CameraError(f"image scale must be in (0, 4], got {scale}")
        w, h = max(1, round(self.width_px * scale)), max(1, round(self.height_px * scale))
        sx, sy = w / self.width_px, h / self.height_px
        return self.model_copy(
            update={
                "width_px": w,
                "height_px": h,
                "fx_px": self.fx_px * sx,
                "fy_px": self.fy_px * sy,
                "cx_px": (self.cx_px + 0.5) * sx - 0.5,
                "cy_px": (self.cy_px + 0.5) * sy - 0.5,
            }
        )

    def depth_from_disparity(self, disparity_px: np.ndarray) -> np.ndarray:
        """Metric depth along the optical axis; 0 where the disparity is not positive."""
        disp = np.asarray(disparity_px, dtype=np.float32)
        depth = np.zeros_like(disp)
        ok = disp > 0
        depth[ok] = self.fx_px * self.baseline_m / disp[ok]
        return depth

    def check_image(self, image: np.ndarray, what: str) -> None:
        if image.shape[0] != self.height_px or image.shape[1] != self.width_px:
            raise CameraError(
                f"{what}: image is {image.shape[1]}x{image.shape[0]} px but the rig is "
                f"{self.width_px}x{self.height_px} px"
            )


# Presets a user can name; KITTI geometry from its calibration (P0/P1 of odometry sequence 00).
RIG_PRESETS: dict[str, StereoRig] = {
    "kitti": StereoRig(
        width_px=1241,
        height_px=376,
        fx_px=718.856,
        fy_px=718.856,
        cx_px=607.1928,
        cy_px=185.2157,
        baseline_m=0.5371,
        mount=CameraMount(height_m=1.65),
    ),
}


def _numeric_rows(path: Path, min_cols: int, max_cols: int | None = None) -> list[tuple[int, list[float]]]:
    """(line number, values) of each data row of a whitespace-separated file with one header line."""
    if not path.is_file():
        raise DatasetError("file not found", path)
    rows = []
    max_cols = max_cols or min_cols
    with path.open() as fh:
        for lineno, line in enumerate(fh, start=1):
            text = line.strip()
            if not text or text.startswith("#"):
                continue
            parts = text.split()
            if lineno == 1 and not _is_number(parts[0]):
                continue  # header
            if not min_cols <= len(parts) <= max_cols:
                want = f"{min_cols}" if min_cols == max_cols else f"{min_cols}..{max_cols}"
                raise DatasetError(f"expected {want} columns, found {len(parts)}", path, lineno)
            try:
                rows.append((lineno, [float(p) for p in parts]))
            except ValueError as exc:
                raise DatasetError(f"not a number: {exc}", path, lineno) from None
    if not rows:
        raise DatasetError("no data rows", path)
    return rows


def _is_number(text: str) -> bool:
    try:
        float(text)
    except ValueError:
        return False
    return True


def read_vkitti2_intrinsics(path: Path) -> dict[tuple[int, int], np.ndarray]:
    """vKITTI2 ``intrinsic.txt``: ``frame cameraID fx fy cx cy`` -> {(frame, camera): [fx, fy, cx, cy]}."""
    out: dict[tuple[int, int], np.ndarray] = {}
    for lineno, vals in _numeric_rows(Path(path), 6):
        key = (int(vals[0]), int(vals[1]))
        if key in out:
            raise DatasetError(f"frame {key[0]} camera {key[1]} listed twice", path, lineno)
        if vals[2] <= 0 or vals[3] <= 0:
            raise DatasetError("focal lengths must be positive", path, lineno)
        out[key] = np.array(vals[2:6])
    return out


def read_vkitti2_extrinsics(path: Path) -> dict[tuple[int, int], np.ndarray]:
    """vKITTI2 ``extrinsic.txt``: ``frame cameraID`` + row-major 4x4 camera_from_world."""
    out: dict[tuple[int, int], np.ndarray] = {}
    for lineno, vals in _numeric_rows(Path(path), 18):
        key = (int(vals[0]), int(vals[1]))
        if key in out:
            raise DatasetError(f"frame {key[0]} camera {key[1]} listed twice", path, lineno)
        m = np.array(vals[2:]).reshape(4, 4)
        if not np.allclose(m[3], [0, 0, 0, 1]) or abs(np.linalg.det(m[:3, :3]) - 1.0) > 1e-3:
            raise DatasetError("not a rigid 4x4 transform", path, lineno)
        out[key] = m
    return out


def read_kitti_calib(path: Path, mount: CameraMount | None = None, cameras: tuple[int, int] = (0, 1)) -> StereoRig:
    """KITTI odometry ``calib.txt`` (``P0: 12 numbers`` ...) -> the rig of cameras (left, right).

    The file holds no image size: the rig starts at twice the principal point, and the drive
    reader sets the real size from the first image with :func:`with_image_size`.
    """
    path = Path(path)
    if not path.is_file():
        raise DatasetError("file not found", path)
    proj: dict[str, np.ndarray] = {}
    with path.open() as fh:
        for lineno, line in enumerate(fh, start=1):
            if not line.strip():
                continue
            key, _, rest = line.partition(":")
            parts = rest.split()
            if len(parts) != 12:
                raise DatasetError(f"{key.strip()}: expected 12 numbers, found {len(parts)}", path, lineno)
            try:
                proj[key.strip()] = np.array([float(p) for p in parts]).reshape(3, 4)
            except ValueError as exc:
                raise DatasetError(f"not a number: {exc}", path, lineno) from None
    left, right = (f"P{c}" for c in cameras)
    for key in (left, right):
        if key not in proj:
            raise DatasetError(f"no {key} line", path)
    pl, pr = proj[left], proj[right]
    fx = pl[0, 0]
    # P = K [I | t]: the x translation of each camera is P[0,3] / fx; the baseline is their gap.
    baseline = (pl[0, 3] - pr[0, 3]) / fx
    if baseline <= 0:
        raise DatasetError(f"{right} is not to the right of {left} (baseline {baseline:.3f} m)", path)
    return StereoRig(
        width_px=int(round(2 * pl[0, 2])),
        height_px=int(round(2 * pl[1, 2])),
        fx_px=fx,
        fy_px=pl[1, 1],
        cx_px=pl[0, 2],
        cy_px=pl[1, 2],
        baseline_m=baseline,
        mount=mount or CameraMount(),
    )


def with_image_size(rig: StereoRig, width_px: int, height_px: int) -> StereoRig:
    return rig.model_copy(update={"width_px": int(width_px), "height_px": int(height_px)})
