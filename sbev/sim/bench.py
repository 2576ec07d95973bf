"""``sbev bench sim``: frames per second, rendering and writing included."""

from __future__ import annotations

import tempfile
import time
from pathlib import Path

from sbev.sim.run import _render_and_write, simulate
from sbev.sim.scene import Scene, SimConfig


def bench_sim(frames: int = 20) -> dict:
    result: dict = {}
    with tempfile.TemporaryDirectory() as tmp:
        for rig in ("car", "robot"):
            for res in ("half", "full"):
                scene = Scene.build(SimConfig(route="kitti00", seed=0, rig=rig, resolution=res, frames=frames + 1))
                staging = Path(tmp) / f"{rig}_{res}"
                for sub in ("rgb", "depth", "classSegmentation"):
                    for cam in (0, 1):
                        (staging / "frames" / sub / f"Camera_{cam}").mkdir(parents=True)
                _render_and_write(scene, staging, 0)  # warm-up: textures, caches
                t0 = time.perf_counter()
                for k in range(1, frames + 1):
                    _render_and_write(scene, staging, k)
                result[f"{rig}_{res}_fps"] = frames / (time.perf_counter() - t0)
        n = 5 * frames
        t0 = time.perf_counter()
        simulate(SimConfig(route="kitti00", seed=0, frames=n), Path(tmp) / "two_workers", workers=2, progress=False)
        elapsed = time.perf_counter() - t0
    result["car_half_2workers_fps"] = n / elapsed
    result["car_half_2workers_frames"] = n
    result["car_half_1000_frames_est_s"] = 1000 / result["car_half_2workers_fps"]
    for res in ("half", "full"):
        result[f"stereo_median_rel_err_{res}"] = stereo_error(res)
    return result


def stereo_error(resolution: str, frames: tuple[int, ...] = (5, 25, 45), max_depth_m: float = 30.0) -> float:
    """Median relative error of SGBM+WLS depth against ground truth on rendered pairs (clone),
    over road, terrain, sidewalk and building pixels within ``max_depth_m``."""
    import numpy as np

    from sbev.sim.classes import wid
    from sbev.stereo import StereoMatcher

    scene = Scene.build(SimConfig(route="kitti00", seed=7, resolution=resolution, frames=max(frames) + 1))
    matcher = StereoMatcher()
    surfaces = [wid("Road"), wid("Terrain"), wid("Sidewalk"), wid("Building")]
    errors = []
    for k in frames:
        left, right = scene.render_frame(k)
        est = matcher.depth(left.rgb, right.rgb, scene.sim_rig.rig)
        sel = np.isin(left.cls, surfaces) & (left.depth_m > 0) & (left.depth_m < max_depth_m) & est.valid
        errors.append(np.abs(est.depth_m[sel] - left.depth_m[sel]) / left.depth_m[sel])
    return float(np.median(np.concatenate(errors)))
