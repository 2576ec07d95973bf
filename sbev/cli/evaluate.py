"""``sbev eval`` and ``sbev localize``."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from sbev.errors import ConfigError
from sbev.localizer import Localizer, LocalizerOptions


def run_eval(suite_path: Path, out: Path, workers: int, cache: Path | None) -> None:
    from sbev.evaluation.report import table
    from sbev.evaluation.runner import main
    from sbev.evaluation.suite import load_suite

    suite = load_suite(suite_path)
    results = main(suite, out, workers=workers, cache=cache)
    print(table(results["tests"]))


def run_localize(
    bundle_path: Path,
    drive_path: Path,
    out: Path,
    use_filter: bool,
    gated: bool,
    vote_k: int,
    gnss: bool,
    options: LocalizerOptions = LocalizerOptions(),
) -> None:
    from sbev.bundle import load_bundle
    from sbev.datasets import open_drive
    from sbev.evaluation.metrics import end_to_end
    from sbev.evaluation.replay import replay
    from sbev.io import atomic_write_text
    from sbev.pipeline import drive_sbev_array
    from sbev.routes import tum_text
    from sbev.tracking import TrackConfig

    if out.suffix.lower() not in (".tum", ".txt"):
        raise ConfigError(f"--out {out}: write the trajectory to a .tum or .txt file")
    bundle = load_bundle(bundle_path)
    m = bundle.manifest
    loc = Localizer(bundle, k=max(5, vote_k), options=options)  # before the slow part: a bad choice fails now
    drive = open_drive(drive_path)
    segmenter = bundle.segmenter()
    if segmenter is None:
        segmenter = getattr(drive, "label_segmenter", lambda: None)()
        if segmenter is None:
            raise ConfigError(f"{bundle_path}: the map has no segmenter and the drive has no label images")
    stereo = m.stereo_config("query")
    rasters, _ = drive_sbev_array(drive, m.bev_spec, segmenter, "stereo", stereo, drive.deployed_odometry())
    run = replay(loc, drive, TrackConfig(vote_k=vote_k, gated=gated and use_filter, use_gnss=gnss), rasters=rasters)
    poses = run.pose_fused if use_filter else run.pose_raw
    keep = np.isfinite(poses).all(axis=1)
    out.parent.mkdir(parents=True, exist_ok=True)
    atomic_write_text(out, tum_text(run.timestamps_s[keep], poses[keep]))
    line = (
        f"wrote {out}: {int(keep.sum())} poses ({'filtered' if use_filter else 'raw'}), {np.mean(run.ms):.1f} ms/frame"
    )
    if drive.poses_map is not None:
        e = end_to_end("err", drive.poses_map[keep], poses[keep])
        line += f"; against ground truth: lateral {e['err_mae_lat_m']:.2f} m, longitudinal {e['err_mae_long_m']:.2f} m"
    print(line)
