"""Stereo depth: OpenCV StereoSGBM plus the WLS filter of ``cv2.ximgproc`` with a right matcher.

Our default settings were chosen on the Middlebury 2014 Motorcycle pair (``sbev bench stereo``).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Literal

import cv2
import numpy as np
from pydantic import BaseModel, ConfigDict, Field

from sbev.camera import StereoRig, resize_nearest
from sbev.errors import StereoError

_MODES = {
    "sgbm": cv2.STEREO_SGBM_MODE_SGBM,
    "hh": cv2.STEREO_SGBM_MODE_HH,
    "sgbm_3way": cv2.STEREO_SGBM_MODE_SGBM_3WAY,
    "hh4": cv2.STEREO_SGBM_MODE_HH4,
}


class StereoConfig(BaseModel):
    """Matcher and filter settings; ``num_disparities`` is in pixels of the scaled image."""

    model_config = ConfigDict(frozen=True, extra="forbid")

    mode: Literal["sgbm", "hh", "sgbm_3way", "hh4"] = "sgbm_3way"
    image_scale: float = Field(1.0, gt=0.0, le=1.0, description="match on images resized by this")
    min_disparity: int = 0
    num_disparities: int = Field(64, gt=0, multiple_of=16)
    block_size: int = Field(5, ge=1, le=31)
    p1_per_pixel: int = Field(8, ge=0, description="P1 = this * channels * block_size^2")
    p2_per_pixel: int = Field(32, ge=0, description="P2 = this * channels * block_size^2")
    disp12_max_diff: int = 1
    uniqueness_ratio: int = Field(10, ge=0, le=100)
    speckle_window_size: int = Field(100, ge=0)
    speckle_range: int = Field(2, ge=0)
    pre_filter_cap: int = Field(63, ge=1, le=63)
    wls: bool = True
    wls_lambda: float = Field(4000.0, gt=0.0)
    wls_sigma_color: float = Field(1.0, gt=0.0)
    # The WLS factory turns the left matcher's own speckle filter, left-right check and uniqueness
    # test off, so every pixel WLS smoothed into is kept. With 0.5, in the highway's rain the far
    # pixels' disparity bias at 30-40 m fell 0.22 -> 0.05 px and depth errors halved, at 39 % of the
    # pixels; the maps rebuilt with it localized no better (mini suites, rain 98.0 -> 98.2 % but KITTI
    # 00 fog 99.7 -> 99.3 %): kept as an option, off
    wls_min_confidence: float = Field(
        0.0,
        ge=0.0,
        le=1.0,
        description="with WLS, pixels its confidence map (the left-right check it runs) rates below this are "
        "invalid (0: keep every pixel)",
    )
    min_depth_m: float = Field(0.5, ge=0.0)
    max_depth_m: float = Field(80.0, gt=0.0)


@dataclass(frozen=True)
class DepthResult:
    """Disparity and depth at the input resolution; ``valid`` marks pixels with an estimate."""

    disparity_px: np.ndarray  # float32 HxW, pixels of the input image
    depth_m: np.ndarray  # float32 HxW, 0 where invalid
    valid: np.ndarray  # bool HxW


def _gray(image: np.ndarray, what: str) -> np.ndarray:
    if image.dtype != np.uint8:
        raise StereoError(f"{what}: expected uint8 pixels, got {image.dtype}")
    if image.ndim == 2:
        return image
    if image.ndim == 3 and image.shape[2] == 3:
        return cv2.cvtColor(image, cv2.COLOR_RGB2GRAY)
    raise StereoError(f"{what}: expected HxW or HxWx3, got shape {image.shape}")


class StereoMatcher:
    """Computes disparity (and, with a rig, metric depth) for rectified pairs.

    One instance per thread: OpenCV matchers hold scratch state.
    """

    def __init__(self, config: StereoConfig | None = None):
        self.config = config or StereoConfig()
        c = self.config
        area = c.block_size * c.block_size
        self._left = cv2.StereoSGBM_create(
            minDisparity=c.min_disparity,
            numDisparities=c.num_disparities,
            blockSize=c.block_size,
            P1=c.p1_per_pixel * area,
            P2=c.p2_per_pixel * area,
            disp12MaxDiff=c.disp12_max_diff,
            uniquenessRatio=c.uniqueness_ratio,
            speckleWindowSize=c.speckle_window_size,
            speckleRange=c.speckle_range,
            preFilterCap=c.pre_filter_cap,
            mode=_MODES[c.mode],
        )
        if c.wls:
            self._right = cv2.ximgproc.createRightMatcher(self._left)
            self._wls = cv2.ximgproc.createDisparityWLSFilter(self._left)
            self._wls.setLambda(c.wls_lambda)
            self._wls.setSigmaColor(c.wls_sigma_color)

    def disparity(self, left: np.ndarray, right: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """(disparity in input-image pixels, validity mask) for a rectified pair."""
        if left.shape != right.shape:
            raise StereoError(f"left image is {left.shape} but right image is {right.shape}")
        gl, gr = _gray(left, "left"), _gray(right, "right")
        h, w = gl.shape
        c = self.config
        if c.image_scale != 1.0:
            size = (max(16, round(w * c.image_scale)), max(16, round(h * c.image_scale)))
            gl = cv2.resize(gl, size, interpolation=cv2.INTER_AREA)
            gr = cv2.resize(gr, size, interpolation=cv2.INTER_AREA)
        if gl.shape[1] <= c.num_disparities + c.block_size:
            raise StereoError(
                f"image is {gl.shape[1]} px wide after scaling, too narrow for {c.num_disparities} disparities"
            )
        raw = self._left.compute(gl, gr)
        if c.wls:
            raw_right = self._right.compute(gr, gl)
            raw = self._wls.filter(raw, gl, disparity_map_right=raw_right)
        disp = raw.astype(np.float32) / 16.0
        # WLS extrapolates into unmatched areas and can overflow; only the searched range is real.
        valid = (disp > max(c.min_disparity, 0)) & (disp <= c.min_disparity + c.num_disparities)
        if c.wls and c.wls_min_confidence > 0:
            valid &= self._wls.getConfidenceMap() >= 255.0 * c.wls_min_confidence  # the map is 0..255
        disp[~valid] = 0.0
        if c.image_scale != 1.0:
            disp = resize_nearest(disp, w, h) / c.image_scale
            valid = resize_nearest(valid.astype(np.uint8), w, h) > 0
        return disp, valid

    def depth(self, left: np.ndarray, right: np.ndarray, rig: StereoRig) -> DepthResult:
        """Metric depth of the left image, clipped to the configured depth range."""
        rig.check_image(left, "left")
        disp, valid = self.disparity(left, right)
        depth = rig.depth_from_disparity(disp)
        valid &= (depth >= self.config.min_depth_m) & (depth <= self.config.max_depth_m)
        depth[~valid] = 0.0
        return DepthResult(disparity_px=disp, depth_m=depth, valid=valid)


def bad_pixel_rate(
    disparity_px: np.ndarray,
    valid: np.ndarray,
    gt_px: np.ndarray,
    threshold_px: float = 2.0,
    missing_is_bad: bool = True,
) -> float:
    """Share of pixels with finite ground truth that have no estimate or err > threshold
    (``missing_is_bad`` False: the share of those with an estimate that err > threshold)."""
    finite = np.isfinite(gt_px)
    scored = finite if missing_is_bad else finite & valid
    if not scored.any():
        raise StereoError("ground truth has no finite pixels" + ("" if missing_is_bad else " with an estimate"))
    err = np.abs(disparity_px - np.where(finite, gt_px, 0.0))
    bad = ~valid | (err > threshold_px)
    return float(bad[scored].mean())


def end_point_error(disparity_px: np.ndarray, valid: np.ndarray, gt_px: np.ndarray) -> float:
    """Mean absolute disparity error over pixels with both an estimate and finite ground truth."""
    both = valid & np.isfinite(gt_px)
    if not both.any():
        return float("nan")
    return float(np.mean(np.abs(disparity_px[both] - gt_px[both])))
