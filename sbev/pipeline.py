"""One frame's camera pipeline: stereo depth + segmentation -> vehicle-frame points -> S-BEV."""

from __future__ import annotations

import time
from collections.abc import Iterator
from typing import Literal

import numpy as np

from sbev.bev import BevAccumulator, BevPoints, BevSpec, project_to_vehicle
from sbev.camera import StereoRig
from sbev.datasets.drive import Drive
from sbev.errors import DatasetError, SbevError
from sbev.segmentation import Segmenter
from sbev.stereo import StereoConfig, StereoMatcher

DepthSource = Literal["stereo", "gt"]

# Raised whenever this module's code, or what it calls, changes the S-BEV of the same frame under
# the same bundle: S-BEVs cached by older code are then not reused (``sbev.evaluation.cache``).
# 2: segmenter labels and downscaled disparities resized on pixel centres (``resize_nearest``)
PIPELINE_REVISION = 2


class FramePipeline:
    """Turns one stereo frame into semantic points; one instance per thread."""

    def __init__(self, rig: StereoRig, spec: BevSpec, segmenter: Segmenter, stereo: StereoConfig | None = None):
        self.rig = rig
        self.spec = spec
        self.segmenter = segmenter
        self.matcher = StereoMatcher(stereo)

    def points(
        self,
        left_rgb: np.ndarray,
        right_rgb: np.ndarray | None,
        segmenter_input: np.ndarray | None = None,
        depth_m: np.ndarray | None = None,
        timings_ms: dict[str, float] | None = None,
    ) -> BevPoints:
        """``depth_m`` given: used as is (oracle); else stereo from the pair.

        ``segmenter_input`` is the label image for a label-image segmenter; an RGB segmenter
        reads the left image. ``timings_ms`` receives the milliseconds of each stage.
        """
        clock = _Clock(timings_ms)
        valid = None
        if depth_m is None:
            if right_rgb is None:
                raise SbevError("stereo depth needs the right image")
            result = self.matcher.depth(left_rgb, right_rgb, self.rig)
            depth_m, valid = result.depth_m, result.valid
            clock.lap("stereo")
        if self.segmenter.input_kind == "rgb":
            ids = self.segmenter.segment(left_rgb)
        else:
            if segmenter_input is None:
                raise SbevError("the label-image segmenter needs a label image for this frame")
            ids = self.segmenter.segment(segmenter_input)
        clock.lap("segment")
        points = project_to_vehicle(depth_m, ids, self.rig, self.spec, valid)
        clock.lap("project")
        return points


class _Clock:
    """Laps of a stopwatch into a dict of milliseconds (or nowhere)."""

    def __init__(self, into: dict[str, float] | None):
        self.into = into
        self.t = time.perf_counter()

    def lap(self, name: str) -> None:
        if self.into is not None:
            now = time.perf_counter()
            self.into[name] = (now - self.t) * 1e3
            self.t = now


def drive_sbevs(
    drive: Drive,
    spec: BevSpec,
    segmenter: Segmenter,
    depth: DepthSource = "stereo",
    stereo: StereoConfig | None = None,
    frames: range | None = None,
    odometry: str = "auto",
) -> Iterator[tuple[int, np.ndarray]]:
    """(frame index, accumulated S-BEV) for each frame of a drive, in order. ``odometry`` as in
    :meth:`Drive.odometry_poses` (``ins`` for a test drive: no ground truth in the S-BEV)."""
    pipeline = FramePipeline(drive.rig, spec, segmenter, stereo)
    odometry_poses = drive.odometry_poses(odometry)
    accumulator = BevAccumulator(spec)
    label_images = getattr(drive, "gt_label_image", None)
    for i in frames or range(len(drive)):
        gt_depth = None
        if depth == "gt":
            gt_depth = drive.gt_depth_m(i)
            if gt_depth is None:
                raise DatasetError(f"frame {i} has no ground-truth depth", drive.root)
        seg_input = None
        if segmenter.input_kind == "label_image":
            if label_images is None:
                raise DatasetError("this drive has no label images; use an RGB segmenter", drive.root)
            seg_input = label_images(i)
            if seg_input is None:
                raise DatasetError(f"frame {i} has no class segmentation image", drive.root)
        right = drive.right_rgb(i) if depth == "stereo" else None
        pts = pipeline.points(drive.left_rgb(i), right, seg_input, gt_depth)
        yield i, accumulator.push(pts, odometry_poses[i])


def drive_sbev_array(
    drive: Drive,
    spec: BevSpec,
    segmenter: Segmenter,
    depth: DepthSource = "stereo",
    stereo: StereoConfig | None = None,
    odometry: str = "auto",
    progress: bool = True,
) -> tuple[np.ndarray, float]:
    """Every frame's S-BEV as one (N, S, S) uint8 array, with a progress bar, and the measured
    milliseconds per frame of the camera pipeline."""
    from tqdm import tqdm

    rasters = np.zeros((len(drive), spec.size_px, spec.size_px), np.uint8)
    t0 = time.perf_counter()
    frames = drive_sbevs(drive, spec, segmenter, depth, stereo, None, odometry)
    for i, raster in tqdm(
        frames, total=len(drive), desc=f"S-BEV {drive.root.name}", unit="frame", disable=not progress
    ):
        rasters[i] = raster
    return rasters, (time.perf_counter() - t0) * 1e3 / max(len(drive), 1)
