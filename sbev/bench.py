"""Benchmarks behind ``sbev bench``: each returns a JSON-ready dict of measured figures."""

from __future__ import annotations

import time
from collections.abc import Callable

import cv2
import numpy as np

from sbev.bev import BevAccumulator, BevSpec, project_to_vehicle
from sbev.camera import RIG_PRESETS
from sbev.scenes import PlanarStreet
from sbev.stereo import StereoConfig, StereoMatcher, bad_pixel_rate, end_point_error

KITTI_SIZE = (1242, 375)


def _times_ms(fn: Callable[[], object], repeats: int) -> np.ndarray:
    fn()  # warm-up: first calls allocate
    times = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        fn()
        times.append((time.perf_counter() - t0) * 1000.0)
    return np.array(times)


def _median_ms(fn: Callable[[], object], repeats: int) -> float:
    return float(np.median(_times_ms(fn, repeats)))


def motorcycle_pair() -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Middlebury 2014 Motorcycle (as shipped by scikit-image): left, right, gt disparity (inf = unknown)."""
    from skimage import data

    left, right, disp = data.stereo_motorcycle()
    return left, right, disp.astype(np.float32)


def bench_stereo(config: StereoConfig | None = None, repeats: int = 5) -> dict:
    config = config or StereoConfig()
    left, right, gt = motorcycle_pair()
    default = StereoMatcher(config)
    plain = StereoMatcher(config.model_copy(update={"wls": False}))
    d_plain, v_plain = plain.disparity(left, right)
    d_def, v_def = default.disparity(left, right)
    kl = cv2.resize(left, KITTI_SIZE, interpolation=cv2.INTER_AREA)
    kr = cv2.resize(right, KITTI_SIZE, interpolation=cv2.INTER_AREA)
    return {
        "bad2_sgbm": bad_pixel_rate(d_plain, v_plain, gt),
        "bad2_default": bad_pixel_rate(d_def, v_def, gt),
        "epe_default_px": end_point_error(d_def, v_def, gt),
        "density_default": float(v_def.mean()),
        "ms_motorcycle": _median_ms(lambda: default.disparity(left, right), repeats),
        "ms_kitti_size": _median_ms(lambda: default.disparity(kl, kr), repeats),
        "image_motorcycle_wh": [int(left.shape[1]), int(left.shape[0])],
        "image_kitti_wh": list(KITTI_SIZE),
        "opencv_threads": cv2.getNumThreads(),
        "config": config.model_dump(),
    }


def bench_bev(spec: BevSpec | None = None, frames: int = 50, step_m: float = 1.0) -> dict:
    """Projection + rasterization + accumulation of a KITTI-size frame, per frame, one thread."""
    spec = spec or BevSpec()
    rig = RIG_PRESETS["kitti"].model_copy(update={"width_px": KITTI_SIZE[0], "height_px": KITTI_SIZE[1]})
    street = PlanarStreet()
    views = [street.render(rig, x_offset_m=k * step_m) for k in range(4)]
    acc = BevAccumulator(spec)
    state = {"k": 0}

    def one_frame() -> None:
        k = state["k"]
        depth, ids = views[k % len(views)]
        pts = project_to_vehicle(depth, ids, rig, spec)
        acc.push(pts, np.array([k * step_m, 0.0, 0.0]))
        state["k"] = k + 1

    for _ in range(spec.frames_accumulated):
        one_frame()  # fill the history so every timed frame accumulates the full window
    times = _times_ms(one_frame, frames)
    pts = project_to_vehicle(*views[0], rig, spec)
    return {
        "ms_per_frame": float(np.median(times)),
        "ms_per_frame_p90": float(np.percentile(times, 90)),
        "points_per_frame": int(len(pts.class_ids)),
        "image_wh": list(KITTI_SIZE),
        "frames_timed": frames,
        "spec": spec.model_dump(),
    }
