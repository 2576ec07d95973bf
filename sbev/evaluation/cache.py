"""What ``sbev eval`` makes once and reuses: simulated drives, map bundles, and the S-BEVs of a
drive through a bundle's camera pipeline. Each is stored under a key hashed from every argument
that determines it, written to a temporary path first and renamed, so a killed run leaves no
half-written entry and a changed argument never reuses a stale one.
"""

from __future__ import annotations

import hashlib
import json
import os
import shutil
from pathlib import Path

import numpy as np

from sbev.bundle import Bundle, Side
from sbev.datasets import open_drive
from sbev.errors import ConfigError
from sbev.io import atomic_write_json
from sbev.pipeline import PIPELINE_REVISION, drive_sbev_array
from sbev.sim.scene import SIM_REVISION, SimConfig

CACHE_VERSION = 1  # bump when what a key produces changes


def default_cache_dir() -> Path:
    return Path(os.environ.get("SBEV_CACHE", Path.home() / ".cache" / "sbev"))


def key_of(*parts: object) -> str:
    text = json.dumps([CACHE_VERSION, *parts], sort_keys=True, default=str)
    return hashlib.sha256(text.encode()).hexdigest()[:20]


def sim_key(config: dict, revision: int = SIM_REVISION) -> str:
    """A simulated drive's identity: its configuration and the simulator revision that drew it."""
    return key_of("sim", revision, config)


def drive_key(path: Path) -> str:
    """A drive's identity: its sim.json when simulated, else its path and file stamps."""
    path = Path(path)
    sim = path / "sim.json"
    if sim.is_file():
        meta = json.loads(sim.read_text())
        return sim_key(meta["config"], meta.get("revision", 1))  # drives from before revisions: 1
    stamps = [(p.name, p.stat().st_size, p.stat().st_mtime_ns) for p in sorted(path.iterdir()) if p.is_file()]
    return key_of("drive", str(path.resolve()), stamps)


def simulated_drive(cache: Path, config: SimConfig, workers: int, progress: bool) -> Path:
    """The drive for ``config``, rendered only if not cached."""
    from sbev.sim.run import simulate

    out = cache / "drives" / sim_key(config.model_dump())
    if (out / "sim.json").is_file():
        return out
    if out.exists():  # an interrupted render of an older layout: start over
        shutil.rmtree(out)
    out.parent.mkdir(parents=True, exist_ok=True)
    return simulate(config, out, workers=workers, progress=progress)


def sbev_key(drive_path: Path, bundle: Bundle, oracle: tuple[str, ...], odometry: str, side: Side) -> str:
    """The cache key of a drive's S-BEVs through ``bundle``'s camera pipeline: everything that makes
    them (the segmenter's file and its config, since input size and normalisation change its labels;
    the raster's spec, the stereo settings of that ``side``, the oracle, the odometry) and nothing else."""
    m = bundle.manifest
    if "labels" in oracle:
        segmenter: object = "labels"
    elif m.segmenter is None or m.segmenter_config is None:
        raise ConfigError(f"{bundle.source}: the map has no segmenter; run with the labels oracle")
    else:
        segmenter = [m.files.get(m.segmenter.file), m.segmenter_config]
    return key_of(
        "sbev", PIPELINE_REVISION, drive_key(drive_path), segmenter, m.bev_spec.model_dump(),
        m.stereo_settings(side), sorted(oracle), odometry,
    )  # fmt: skip


def bundle_sbevs(
    cache: Path,
    drive_path: Path,
    bundle: Bundle,
    oracle: tuple[str, ...] = (),
    odometry: str = "ins",
    progress: bool = True,
    threads: int = 1,
    *,
    side: Side,
) -> tuple[np.ndarray, float]:
    """Every frame's S-BEV in ``bundle``'s spec, through its camera pipeline (SGBM+WLS with the
    ``side``'s settings, and its segmenter) unless ``oracle`` names labels/depth. Returns the rasters
    and the measured camera-pipeline milliseconds per frame."""
    m = bundle.manifest
    out = cache / "sbev" / f"{sbev_key(drive_path, bundle, oracle, odometry, side)}.npy"
    meta = out.with_suffix(".json")
    if out.is_file() and meta.is_file():
        return np.load(out, allow_pickle=False), json.loads(meta.read_text())["ms_per_frame"]
    drive = open_drive(drive_path)
    segmenter = drive.label_segmenter() if "labels" in oracle else bundle.segmenter(threads)
    depth = "gt" if "depth" in oracle else "stereo"
    stereo = m.stereo_config(side)
    rasters, ms = drive_sbev_array(drive, m.bev_spec, segmenter, depth, stereo, odometry, progress)
    out.parent.mkdir(parents=True, exist_ok=True)
    tmp = out.with_suffix(f".tmp{os.getpid()}.npy")
    np.save(tmp, rasters, allow_pickle=False)
    os.replace(tmp, out)
    atomic_write_json(meta, {"drive": str(drive_path), "ms_per_frame": ms, "oracle": sorted(oracle)})
    return rasters, ms


def build_map(cache: Path, conf, drives: list[Path], progress: bool, segmenter_drives: list[Path] = ()) -> Path:
    """The bundle for ``conf`` on ``drives`` (and ``segmenter_drives``), built only when not cached."""
    from models.build import BUILD_REVISION, query_stereo_config, stereo_config
    from models.build import main as build

    # the stereo settings too: their defaults are code, not config, and make every S-BEV of the map
    # (and the queries' settings it saves)
    stereo = [stereo_config(conf).model_dump(), query_stereo_config(conf).model_dump()]
    parts = ["bundle", BUILD_REVISION, json.loads(conf.model_dump_json()), stereo, [drive_key(p) for p in drives]]
    if segmenter_drives:  # a key part only when given, so bundles cached without any keep their keys
        parts.append({"segmenter_drives": [drive_key(p) for p in segmenter_drives]})
    out = cache / "bundles" / f"{key_of(*parts)}.tar.gz"
    if not out.is_file():
        out.parent.mkdir(parents=True, exist_ok=True)
        build(conf, drives, out, progress=progress, segmenter_drive_paths=list(segmenter_drives))
    return out
