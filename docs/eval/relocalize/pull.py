"""Where registration puts a vehicle registered from its true pose: the near step
(``KeyframeRefiner.register``) against the keyframes nearest the truth, on every N-th frame of a
drive, with the keyframes and the drive's S-BEVs made through the bundle's camera pipeline or with
ground-truth depth and/or labels. Prints the signed mean error in the true vehicle frame
(longitudinal, lateral m, heading deg) and the MAE, per oracle: a bias that ground-truth labels
remove is the segmenter's (diagnostic behind docs/experiments.md's pixel-centre figures; not part of the
package).

    python docs/eval/relocalize/pull.py BUNDLE MAP_DRIVE DRIVE EVERY [--oracle none depth labels depth+labels]
        [--cache DIR] [--no-fill]

The keyframes are filled from those behind them as the localizer fills them (``sbev.keyframe_fill``)
unless ``--no-fill``.

The keyframes are the bundle's poses with S-BEVs recomputed from the mapping drive's frames at
those poses (the eval's S-BEV cache, INS odometry), so even without an oracle they match the
bundle's own to about 99 % of cells, not exactly.
"""

from __future__ import annotations

import argparse
from pathlib import Path

import numpy as np

from sbev.bundle import load_bundle
from sbev.datasets import open_drive
from sbev.evaluation.cache import bundle_sbevs
from sbev.geometry import se2_relative
from sbev.keyframe_fill import KeyframeFillConfig
from sbev.register import KeyframeRefiner

ORACLES = {"none": (), "depth": ("depth",), "labels": ("labels",), "depth+labels": ("depth", "labels")}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("bundle", type=Path)
    ap.add_argument("map_drive", type=Path, help="the drive the map was built from")
    ap.add_argument("drive", type=Path)
    ap.add_argument("every", type=int)
    ap.add_argument("--oracle", nargs="+", choices=list(ORACLES), default=["none"])
    ap.add_argument("--cache", type=Path, default=Path.home() / ".cache" / "sbev")
    ap.add_argument("--no-fill", action="store_true", help="each keyframe as it saw (no sbev.keyframe_fill)")
    args = ap.parse_args()
    bundle = load_bundle(args.bundle)
    m = bundle.manifest
    _, keyframes_map = bundle.keyframes()
    mapping = open_drive(args.map_drive)
    gap = np.hypot(*(mapping.poses_map[None, :, :2] - keyframes_map[:, None, :2]).transpose(2, 0, 1))
    frame_of_keyframe = gap.argmin(axis=1)
    if gap.min(axis=1).max() > 1e-6:
        raise SystemExit(f"{args.map_drive}: not the drive this map's keyframes come from")
    drive = open_drive(args.drive)
    sampled = np.arange(0, len(drive), args.every)
    truth = drive.poses_map[sampled]
    for name in args.oracle:
        oracle = ORACLES[name]
        mapping_sbevs, _ = bundle_sbevs(args.cache, args.map_drive, bundle, oracle, "ins", False, side="map")
        sbevs, _ = bundle_sbevs(args.cache, args.drive, bundle, oracle, "ins", False, side="query")
        refiner = KeyframeRefiner(
            mapping_sbevs[frame_of_keyframe],
            keyframes_map,
            m.bev_spec,
            m.class_names,
            m.fine_pose.keyframes,
            fill=None if args.no_fill else KeyframeFillConfig(),
        )
        found = refiner.register(sbevs[sampled], truth).poses_map
        ok = np.isfinite(found).all(axis=1)
        err = se2_relative(truth[ok], found[ok])  # the found pose in the true vehicle frame
        err[:, 2] = np.rad2deg(err[:, 2])
        mean, mae = err.mean(axis=0), np.abs(err).mean(axis=0)
        print(
            f"{args.drive.name} {name}: {ok.sum()} frames, signed mean long {mean[0]:+.3f} lat {mean[1]:+.3f} m "
            f"heading {mean[2]:+.3f} deg; MAE {mae[0]:.3f} / {mae[1]:.3f} m / {mae[2]:.3f} deg",
            flush=True,
        )


if __name__ == "__main__":
    main()
