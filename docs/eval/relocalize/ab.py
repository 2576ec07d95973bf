"""Relocalization before and after c9b88e4 on one map: each drive's tracked replay (as ``sbev
eval``'s main row, every frame measured) and Table II on every N-th frame (diagnostic behind the
README's highway figures; not part of the package).

    python docs/eval/relocalize/ab.py BUNDLE EVERY DRIVE [DRIVE ...] [--cache DIR]

"before": ``relocalize_y_m`` 1 m (the near step's), ``relocalize_share`` 0.9, no
``relocalize_along_weight``; "after": the defaults since c9b88e4 (3.5 m, 0.7, 2).
"""

from __future__ import annotations

import argparse
from pathlib import Path

import numpy as np

from sbev.bundle import load_bundle
from sbev.datasets.drive import open_drive
from sbev.evaluation.cache import bundle_sbevs
from sbev.evaluation.metrics import fine_errors
from sbev.evaluation.replay import replay
from sbev.evaluation.runner import _metrics
from sbev.geometry import se2_relative
from sbev.localizer import Localizer
from sbev.register import KeyframeConfig, KeyframeRefiner
from sbev.topo import TopoConfig, TopoMap
from sbev.tracking import TrackConfig

DEFAULTS = KeyframeConfig()
SETTINGS = {
    "before": {"relocalize_y_m": 1.0, "relocalize_share": 0.9, "relocalize_along_weight": 0.0},
    "after": {k: getattr(DEFAULTS, k) for k in ("relocalize_y_m", "relocalize_share", "relocalize_along_weight")},
}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("bundle", type=Path)
    ap.add_argument("every", type=int)
    ap.add_argument("drives", type=Path, nargs="+")
    ap.add_argument("--cache", type=Path, default=Path.home() / ".cache" / "sbev")
    args = ap.parse_args()
    bundle = load_bundle(args.bundle)
    m = bundle.manifest
    topo = TopoMap(bundle.nodes_map, TopoConfig(**m.topo))
    for path in args.drives:
        drive = open_drive(path)
        rasters, _ = bundle_sbevs(args.cache, path, bundle, (), "ins", False)
        truth = drive.poses_map
        true_node = topo.assign(truth).node
        every, sampled = np.arange(len(drive)), np.arange(0, len(drive), args.every)
        truth_rel = se2_relative(bundle.nodes_map[true_node[sampled]], truth[sampled])
        for name, update in SETTINGS.items():
            loc = Localizer(bundle)
            conf = m.fine_pose.keyframes.model_copy(update=update)
            loc.refiner = KeyframeRefiner(
                *bundle.keyframes(), loc.spec, m.class_names, conf, relocalize_deg=m.fine_pose.search.search_deg
            )
            tracked = _metrics(truth, true_node, replay(loc, drive, TrackConfig(), rasters=rasters), every)
            emb = loc.encode(rasters[sampled])
            table2 = fine_errors(loc.fine_given_node(true_node[sampled], emb, rasters[sampled]), truth_rel)
            row = {**tracked, **table2}
            print(path.name, name, " ".join(f"{k} {v:.3f}" for k, v in row.items() if isinstance(v, float)), flush=True)


if __name__ == "__main__":
    main()
