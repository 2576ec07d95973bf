"""Relocalization settings compared on one map: each drive's tracked replay (as ``sbev eval``'s
main row, every frame measured) and Table II on every N-th frame (diagnostic behind docs/experiments.md's
relocalization figures; not part of the package).

    python docs/eval/relocalize/ab.py BUNDLE EVERY DRIVE [DRIVE ...] [--cache DIR] [--settings NAME ...]

Settings (``KeyframeConfig``'s relocalize_* fields): "c9b88e4-before": ``relocalize_y_m`` 1 m (the
near step's), ``relocalize_share`` 0.9, no ``relocalize_along_weight`` and no second relocalization
(``relocalize_disagreement`` 1); "c9b88e4": 3.5 m, 0.7, 2, none; "now": the defaults; "always":
the defaults with every relocalization's second pass taken (disagreements always counted
``relocalize_mismatch_weight``).
"""

from __future__ import annotations

import argparse
from pathlib import Path

import numpy as np
from candidates import load_test, relocalizing  # this folder's: the script's directory is on sys.path

from sbev.evaluation.metrics import fine_errors
from sbev.evaluation.replay import replay
from sbev.evaluation.runner import _metrics
from sbev.geometry import se2_relative
from sbev.register import KeyframeConfig
from sbev.tracking import TrackConfig

FIELDS = ("relocalize_y_m", "relocalize_share", "relocalize_along_weight", "relocalize_disagreement")
SETTINGS = {
    "c9b88e4-before": dict(zip(FIELDS, (1.0, 0.9, 0.0, 1.0), strict=True)),
    "c9b88e4": dict(zip(FIELDS, (3.5, 0.7, 2.0, 1.0), strict=True)),
    "now": {k: getattr(KeyframeConfig(), k) for k in (*FIELDS, "relocalize_mismatch_weight")},
}
SETTINGS["always"] = {**SETTINGS["now"], "relocalize_disagreement": 1e-9}  # every second pass taken


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("bundle", type=Path)
    ap.add_argument("every", type=int)
    ap.add_argument("drives", type=Path, nargs="+")
    ap.add_argument("--cache", type=Path, default=Path.home() / ".cache" / "sbev")
    ap.add_argument("--settings", nargs="+", choices=list(SETTINGS), default=list(SETTINGS))
    args = ap.parse_args()
    for path in args.drives:
        bundle, drive, rasters, true_node = load_test(args.bundle, path, args.cache)
        truth = drive.poses_map
        every, sampled = np.arange(len(drive)), np.arange(0, len(drive), args.every)
        truth_rel = se2_relative(bundle.nodes_map[true_node[sampled]], truth[sampled])
        for name in args.settings:
            loc = relocalizing(bundle, SETTINGS[name])
            tracked = _metrics(truth, true_node, replay(loc, drive, TrackConfig(), rasters=rasters), every)
            emb = loc.encode(rasters[sampled])
            table2 = fine_errors(loc.fine_given_node(true_node[sampled], emb, rasters[sampled]), truth_rel)
            row = {**tracked, **table2}
            print(path.name, name, " ".join(f"{k} {v:.3f}" for k, v in row.items() if isinstance(v, float)), flush=True)


if __name__ == "__main__":
    main()
