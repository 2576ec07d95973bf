"""Benchmarks behind ``sbev bench``: each returns a JSON-ready dict of measured figures."""

from __future__ import annotations

import time
from collections.abc import Callable
from pathlib import Path

import cv2
import numpy as np

from sbev.bev import BevAccumulator, BevSpec, project_to_vehicle
from sbev.camera import RIG_PRESETS
from sbev.localizer import LocalizerOptions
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
        "bad2_sgbm_estimated": bad_pixel_rate(d_plain, v_plain, gt, missing_is_bad=False),
        "bad2_default_estimated": bad_pixel_rate(d_def, v_def, gt, missing_is_bad=False),
        "epe_sgbm_px": end_point_error(d_plain, v_plain, gt),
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


def _stats_ms(ms: np.ndarray) -> dict:
    if not len(ms):
        return {"frames": 0, "mean": None, "p50": None, "p90": None}
    return {
        "frames": int(len(ms)),
        "mean": float(ms.mean()),
        "p50": float(np.median(ms)),
        "p90": float(np.percentile(ms, 90)),
    }


def bench_localize(
    map_path: Path, drive_path: Path, cache: Path, options: LocalizerOptions = LocalizerOptions(), progress: bool = True
) -> dict:
    """A drive's S-BEVs (the map's camera pipeline, cached as ``sbev eval`` caches them) through
    one session's ``track_step``, one thread, with its INS and GNSS: server time per frame by the
    step it took (direct registration from the filter's prior, or the node step), and the
    accuracy that time bought where the drive has ground truth."""
    from sbev.bundle import load_bundle
    from sbev.datasets import open_drive
    from sbev.evaluation.cache import bundle_sbevs
    from sbev.evaluation.metrics import end_to_end, node_accuracy
    from sbev.evaluation.replay import replay
    from sbev.localizer import Localizer
    from sbev.tracking import TrackConfig

    bundle = load_bundle(map_path)
    drive = open_drive(drive_path)
    loc = Localizer(bundle, options=options)
    rasters, camera_ms = bundle_sbevs(cache, drive_path, bundle, (), drive.deployed_odometry(), progress, side="query")
    run = replay(loc, drive, TrackConfig(), rasters=rasters)
    measured = run.node >= 0
    out = {
        "map": str(map_path),
        "drive": str(drive_path),
        "frames": len(drive),
        "fine_pose": loc.fine_pose,
        "keyframe_coarse": options.keyframe_coarse,
        "options": options.model_dump(),
        "ms_per_frame": _stats_ms(run.ms),
        "ms_direct": _stats_ms(run.ms[measured & run.direct]),
        "ms_node_step": _stats_ms(run.ms[measured & ~run.direct]),
        "camera_ms_per_frame": camera_ms,
        "note": "one thread, S-BEVs made beforehand; ms: track_step (filter, encoder, search, registration)",
    }
    if drive.poses_map is not None:
        out["node_accuracy"] = node_accuracy(run.node, loc.topo.assign(drive.poses_map).node)
        out.update(end_to_end("raw", drive.poses_map, run.pose_raw))
        out.update(end_to_end("fused", drive.poses_map, run.pose_fused))
    return out
