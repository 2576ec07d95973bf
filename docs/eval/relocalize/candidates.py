"""Table II's relocalization, candidate by candidate (the diagnostic behind docs/experiments.md's
relocalization figures; not part of the package).

    python docs/eval/relocalize/candidates.py collect BUNDLE DRIVE EVERY OUT.npy [--relocalize-y M] [--cache DIR]
    python docs/eval/relocalize/candidates.py select BUNDLE OUT.npy [OUT.npy ...]
    python docs/eval/relocalize/candidates.py window BUNDLE DRIVE EVERY Y [Y ...] [--cache DIR]
    python docs/eval/relocalize/candidates.py tie BUNDLE DRIVE EVERY SHARE [SHARE ...] [--cache DIR]
        [--oracle labels depth] [--beyond-chance on|off] [--gap-margin M|none] [--held-out SUITE]
    python docs/eval/relocalize/candidates.py config BUNDLE DRIVE EVERY JSON [JSON ...] [--cache DIR]
        [--oracle labels depth] [--held-out SUITE]
    python docs/eval/relocalize/candidates.py shares BUNDLE DRIVE EVERY [--cache DIR]

``collect`` registers every ``EVERY``-th frame of a drive against each keyframe of its true node,
from the keyframe's own pose (as ``KeyframeRefiner.relocalize`` does), and keeps per candidate the
refined agreement, the ``along_classes`` agreement at its pose and the near step's pose from it.
``select`` prints Table II (x, y m, heading deg MAE) for rules "refined agreement within SHARE of
the best, the best of agreement + WEIGHT x along agreement", over a grid. The share is applied to
the refined agreements only (``relocalize`` applies it to the coarse ones first). ``window``
prints Table II on every ``EVERY``-th frame as ``sbev eval`` computes it, for each ``relocalize_y_m``
``Y`` (the map's other keyframe settings, share 0.7 and weight 2, no second relocalization).
``tie`` prints Table II on every ``EVERY``-th frame as ``sbev eval`` computes it for each
``relocalize_landmark_tie`` ``SHARE`` (the map's other settings; ``relocalize_landmark_beyond_chance``
as ``--beyond-chance`` says, ``relocalize_gap_margin_m`` as ``--gap-margin`` does), with the median
of the x errors and the share of frames 4 m or more off; ``--held-out SUITE`` scores the suite's
same-run frames instead (DRIVE its first map drive). ``config`` prints the same Table II once per
``KeyframeConfig`` update given as JSON (``{}``: the map's own settings). ``shares`` relocalizes every ``EVERY``-th
frame once (no second pass) and prints how much its pose disagrees with its nearest keyframe
(``KeyframeRefiner.disagreement``), and Table II by that share.
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import numpy as np

from sbev.bundle import Bundle, load_bundle
from sbev.datasets.drive import Drive, open_drive
from sbev.evaluation.cache import bundle_sbevs
from sbev.evaluation.metrics import fine_errors
from sbev.geometry import angle_diff, se2_compose, se2_relative
from sbev.localizer import Localizer
from sbev.register import KeyframeRefiner
from sbev.topo import TopoConfig, TopoMap

GRID = [(0.9, 0.0), (0.9, 1.0), (0.9, 2.0), (0.8, 2.0), (0.7, 2.0), (0.7, 3.0), (0.6, 2.0)]


def load_test(
    bundle_path: Path, drive_path: Path, cache: Path, oracle: tuple[str, ...] = ()
) -> tuple[Bundle, Drive, np.ndarray, np.ndarray]:
    """The map, the drive, its S-BEVs (the eval's cache; ground truth where ``oracle`` says) and
    each frame's true node."""
    bundle = load_bundle(bundle_path)
    drive = open_drive(drive_path)
    rasters, _ = bundle_sbevs(cache, drive_path, bundle, tuple(sorted(oracle)), "ins", False, side="query")
    true_node = TopoMap(bundle.nodes_map, TopoConfig(**bundle.manifest.topo)).assign(drive.poses_map).node
    return bundle, drive, rasters, true_node


def relocalizing(bundle: Bundle, update: dict) -> Localizer:
    """The map's localizer with its keyframe settings updated (``KeyframeConfig`` fields), its
    keyframes filled as the localizer's are (``LocalizerOptions.keyframe_fill``)."""
    loc = Localizer(bundle)
    m = bundle.manifest
    conf = m.fine_pose.keyframes.model_copy(update=update)
    loc.refiner = KeyframeRefiner(
        *bundle.keyframes(),
        loc.spec,
        m.class_names,
        conf,
        m.fine_pose.search.search_deg,
        fill=loc.options.keyframe_fill,
    )
    return loc


def collect(args: argparse.Namespace) -> None:
    bundle, drive, rasters, true_node = load_test(args.bundle, args.drive, args.cache)
    update = {"relocalize_share": 0.0}
    if args.relocalize_y is not None:
        update["relocalize_y_m"] = args.relocalize_y
    loc = relocalizing(bundle, update)
    refiner = loc.refiner
    registrar = refiner._relocalizer
    truth = drive.poses_map
    rows = []
    for f in range(0, len(drive), args.every):
        ids = loc._keyframes_of_node[int(true_node[f])]
        if not len(ids):
            continue
        window = refiner.relocalize_windows(ids)
        for j, r in registrar.register_close(rasters[f], ids, np.zeros((len(ids), 3)), window, 0.0):
            pose = se2_compose(refiner.poses_map[ids[j]], r.pose_rel)
            near = refiner.register(rasters[f][None], pose[None])
            if np.isfinite(near.scores[0]):
                pose = near.poses_map[0]
            along = registrar.along_agreement(rasters[f], int(ids[j]), r.pose_rel)
            rows.append([f, true_node[f], ids[j], r.score, along, *pose, *truth[f]])
    np.save(args.out, np.array(rows))
    print(f"{args.out}: {len(rows)} candidates")


def table2(rows: np.ndarray, nodes_map: np.ndarray, share: float, weight: float) -> np.ndarray:
    errors = []
    for f in np.unique(rows[:, 0]):
        r = rows[rows[:, 0] == f]
        top = r[:, 3].max()
        r = r[r[:, 3] >= share * top] if top > 0 else r[r[:, 3] == top]
        best = r[int(np.argmax(r[:, 3] + weight * r[:, 4]))]
        node, est, truth = nodes_map[int(best[1])], best[5:8], best[8:11]
        e = se2_relative(node, est) - se2_relative(node, truth)
        e[2] = np.rad2deg(angle_diff(est[2], truth[2]))
        errors.append(np.abs(e))
    return np.mean(errors, axis=0)


def select(args: argparse.Namespace) -> None:
    nodes_map = load_bundle(args.bundle).nodes_map
    data = {p.stem: np.load(p) for p in args.files}
    for share, weight in GRID:
        cells = [
            f"{name} " + " / ".join(f"{v:.3f}" for v in table2(d, nodes_map, share, weight)) for name, d in data.items()
        ]
        print(f"share {share} weight {weight}: " + "  ".join(cells))


def window(args: argparse.Namespace) -> None:
    bundle, drive, rasters, true_node = load_test(args.bundle, args.drive, args.cache)
    truth = drive.poses_map
    at = np.arange(0, len(drive), args.every)
    truth_rel = se2_relative(bundle.nodes_map[true_node[at]], truth[at])
    for y in args.y:
        update = {"relocalize_y_m": y, "relocalize_share": 0.7, "relocalize_along_weight": 2.0}
        loc = relocalizing(bundle, {**update, "relocalize_disagreement": 1.0})  # c9b88e4's: no second pass
        fine = loc.fine_given_node(true_node[at], loc.encode(rasters[at]), rasters[at])
        e = fine_errors(fine, truth_rel)
        print(
            f"relocalize_y_m {y:g}: x {e['mae_x_m']:.3f} y {e['mae_y_m']:.3f} theta {e['mae_theta_deg']:.3f}",
            flush=True,
        )


def held_out(suite_path: Path, drive_path: Path) -> np.ndarray:
    """The frames of a suite's same-run test (``split_of`` 0): those of its first map drive,
    ``drive_path``, that the build held out of training, as ``sbev eval`` scores them."""
    from models.build import split_frames
    from sbev.evaluation.runner import build_conf, held_out_frames
    from sbev.evaluation.suite import load_suite

    return held_out_frames(split_frames([drive_path], build_conf(load_suite(suite_path), "base", (), None)), 0)


def _table2(args: argparse.Namespace, updates: list[tuple[str, dict]]) -> None:
    """Table II on every ``args.every``-th frame (of the same-run's with ``--held-out``) as ``sbev
    eval`` computes it, once per labelled ``KeyframeConfig`` update, with the median of the x
    errors and the share of frames 4 m or more off."""
    bundle, drive, rasters, true_node = load_test(args.bundle, args.drive, args.cache, tuple(args.oracle))
    at = held_out(args.held_out, args.drive)[:: args.every] if args.held_out else np.arange(0, len(drive), args.every)
    truth_rel = se2_relative(bundle.nodes_map[true_node[at]], drive.poses_map[at])
    for label, update in updates:
        loc = relocalizing(bundle, update)
        fine = loc.fine_given_node(true_node[at], loc.encode(rasters[at]), rasters[at])
        e = fine_errors(fine, truth_rel)
        off = np.abs(fine[:, 0] - truth_rel[:, 0])
        print(
            f"{args.drive.name} {label}: x {e['mae_x_m']:.3f} y {e['mae_y_m']:.3f} "
            f"theta {e['mae_theta_deg']:.3f}; x median {np.median(off):.3f}, 4 m or more off {np.mean(off >= 4):.3f}",
            flush=True,
        )


def tie(args: argparse.Namespace) -> None:
    updates = []
    for share in args.share:
        update = {"relocalize_landmark_tie": share}
        if args.beyond_chance is not None:
            update["relocalize_landmark_beyond_chance"] = args.beyond_chance == "on"
        if args.gap_margin is not None:
            update["relocalize_gap_margin_m"] = None if args.gap_margin == "none" else float(args.gap_margin)
        updates.append((f"relocalize_landmark_tie {share:g}", update))
    _table2(args, updates)


def config(args: argparse.Namespace) -> None:
    _table2(args, [(u, json.loads(u)) for u in args.update])


def shares(args: argparse.Namespace) -> None:
    bundle, drive, rasters, true_node = load_test(args.bundle, args.drive, args.cache)
    loc = relocalizing(bundle, {"relocalize_disagreement": 1.0})  # the first relocalization alone
    found, errors = [], []
    for f in range(0, len(drive), args.every):
        pose, score = loc.refiner.relocalize(rasters[f], loc._keyframes_of_node[int(true_node[f])])
        if not np.isfinite(score):
            continue
        found.append(loc.refiner.disagreement(rasters[f], pose))
        node = bundle.nodes_map[int(true_node[f])]
        e = np.abs(se2_relative(node, pose) - se2_relative(node, drive.poses_map[f]))
        e[2] = np.rad2deg(abs(angle_diff(pose[2], drive.poses_map[f, 2])))
        errors.append(e)
    share, err = np.array(found), np.array(errors)
    p10, p50, p90 = np.percentile(share, [10, 50, 90])
    print(f"{args.drive.name}: {len(share)} frames, disagreement p10 {p10:.2f} median {p50:.2f} p90 {p90:.2f}")
    for lo, hi in ((0.0, 0.2), (0.2, 0.25), (0.25, 0.3), (0.3, 0.4), (0.4, 1.0)):
        k = (share >= lo) & (share < hi)
        if k.any():
            x, y, t = err[k].mean(axis=0)
            print(f"  {lo:.2f}-{hi:.2f}: {int(k.sum())} frames, Table II x {x:.3f} y {y:.3f} theta {t:.3f}")


def _on_a_drive(sub, name: str) -> argparse.ArgumentParser:
    """A subcommand on every EVERY-th frame of a drive, with the eval's cache."""
    p = sub.add_parser(name)
    p.add_argument("bundle", type=Path)
    p.add_argument("drive", type=Path)
    p.add_argument("every", type=int)
    p.add_argument("--cache", type=Path, default=Path.home() / ".cache" / "sbev")
    return p


def _table2_parser(sub, name: str) -> argparse.ArgumentParser:
    """A Table II subcommand (``_table2``): the drive's options, ground truth and the same-run's frames."""
    p = _on_a_drive(sub, name)
    p.add_argument(
        "--oracle",
        nargs="*",
        choices=["labels", "depth"],
        default=[],
        help="ground truth instead of the camera pipeline (a map built so)",
    )
    p.add_argument(
        "--held-out",
        type=Path,
        default=None,
        metavar="SUITE",
        help="score the suite's same-run frames (DRIVE its first map drive; every EVERY-th of them)",
    )
    return p


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    sub = ap.add_subparsers(dest="cmd", required=True)
    c = _on_a_drive(sub, "collect")
    c.add_argument("out", type=Path)
    c.add_argument("--relocalize-y", type=float, default=None, help="relocalize_y_m instead of the map's")
    s = sub.add_parser("select")
    s.add_argument("bundle", type=Path)
    s.add_argument("files", type=Path, nargs="+")
    _on_a_drive(sub, "window").add_argument("y", type=float, nargs="+")
    t = _table2_parser(sub, "tie")
    t.add_argument("share", type=float, nargs="+")
    t.add_argument(
        "--beyond-chance",
        choices=["on", "off"],
        default=None,
        help="relocalize_landmark_beyond_chance instead of the map's",
    )
    t.add_argument(
        "--gap-margin",
        default=None,
        metavar="M|none",
        help="relocalize_gap_margin_m instead of the map's (none: the near step's window for every keyframe)",
    )
    _table2_parser(sub, "config").add_argument(
        "update", nargs="+", help="KeyframeConfig fields as JSON, e.g. '{\"relocalize_candidates\": 2}'; {} the map's"
    )
    _on_a_drive(sub, "shares")
    args = ap.parse_args()
    {"collect": collect, "select": select, "window": window, "tie": tie, "config": config, "shares": shares}[args.cmd](
        args
    )


if __name__ == "__main__":
    main()
