"""``sbev sim``: render a drive into a vKITTI2 variation folder, optionally on several processes."""

from __future__ import annotations

import json
import multiprocessing as mp
from collections.abc import Iterator
from pathlib import Path

import numpy as np
from tqdm import tqdm

from sbev.datasets.vkitti2 import VKitti2Writer, write_frame_files
from sbev.io import atomic_write_text
from sbev.provenance import software
from sbev.sim.classes import WORLD_COLORS
from sbev.sim.scene import SIM_REVISION, Scene, SimConfig, class_rgb
from sbev.sim.vehicle import simulate_gnss, simulate_ins

_worker_scene: Scene | None = None
_worker_dir: Path | None = None


def _init_worker(config_json: str, staging: str) -> None:
    global _worker_scene, _worker_dir
    import cv2

    cv2.setNumThreads(1)  # one process per core; OpenCV threads would fight them
    _worker_scene = Scene.build(SimConfig.model_validate_json(config_json))
    _worker_dir = Path(staging)


def _render_and_write(scene: Scene, staging: Path, k: int) -> int:
    left, right = scene.render_frame(k)
    write_frame_files(
        staging,
        k,
        left.rgb,
        right.rgb,
        (left.depth_m, right.depth_m),
        (class_rgb(left.cls), class_rgb(right.cls)),
        scene.config.jpeg_quality,
    )
    return k


def _worker_frame(k: int) -> int:
    assert _worker_scene is not None and _worker_dir is not None  # set by _init_worker
    return _render_and_write(_worker_scene, _worker_dir, k)


def _frames(scene: Scene, staging: Path, workers: int) -> Iterator[int]:
    n = len(scene.plan.timestamps_s)
    if workers <= 1:
        for k in range(n):
            yield _render_and_write(scene, staging, k)
        return
    ctx = mp.get_context("spawn")  # fresh interpreters: no inherited locks or thread pools
    with ctx.Pool(workers, initializer=_init_worker, initargs=(scene.config.model_dump_json(), str(staging))) as pool:
        yield from pool.imap_unordered(_worker_frame, range(n), chunksize=4)


def simulate(config: SimConfig, out: Path, workers: int = 1, progress: bool = True) -> Path:
    """Render the drive and write it; files appear at ``out`` only when every frame is done."""
    scene = Scene.build(config)
    plan = scene.plan
    with VKitti2Writer(out, scene.sim_rig.rig, WORLD_COLORS, jpeg_quality=config.jpeg_quality) as writer:
        for k in tqdm(
            _frames(scene, writer.staging_dir, workers),
            total=len(plan.timestamps_s),
            desc="sim",
            unit="frame",
            disable=not progress,
        ):
            writer.record_pose(k, plan.poses_map[k])
        atomic_write_text(
            writer.staging_dir / "sim.json",
            json.dumps(
                {
                    "config": config.model_dump(),
                    "revision": SIM_REVISION,
                    "world": scene.world.config.model_dump(),
                    "route": scene.route.name,
                    "route_origin_m": np.asarray(scene.route.origin_m).tolist(),
                    "frames": int(len(plan.timestamps_s)),
                    "start_s_m": float(plan.s_m[0]),
                    "end_s_m": float(plan.s_m[-1]),
                    "software": software(),
                },
                indent=2,
            )
            + "\n",
        )
        return writer.finish(
            plan.timestamps_s,
            simulate_gnss(plan, config.seed, config.vehicle),
            simulate_ins(plan, config.seed, config.vehicle),
        )
