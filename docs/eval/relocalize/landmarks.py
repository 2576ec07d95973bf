"""Table II's x split by what a frame can see that does not repeat along the road, and the least x
any fine pose can have on this world (the diagnostic behind docs/experiments.md's highway bound; not part
of the package).

    python docs/eval/relocalize/landmarks.py BUNDLE DRIVE EVERY [--oracle labels depth] [--cache DIR]
        [--period M]

DRIVE must be one ``sbev sim`` wrote (its ``sim.json`` rebuilds the world). A frame is *bare* when
no tree, bush, pole or sign centre lies in its S-BEV's raster within 40 m and the field of view
of any of the frames the S-BEV accumulates, and no block boundary (where a roadside's style, its
guardrail or its posts' phase may change) lies within the raster's reach along the road.
Occlusion is ignored, so a bare frame sees no such object. What it sees (the road, its dashes
every 12 m, the guardrail and its posts every 4 m from the block's start, the continuous banks,
walls and fences) is then the same at an offset ``PERIOD`` m along the road wherever that view too
is bare, in the same block, on the same curvature (its heading turns alike over the raster): its
*aliases*. Of a bare frame's aliases among its node's keyframes each is as likely as the truth,
so one answer for all errs along the road on average at least their mean distance from their
median. Prints the share of bare frames, Table II's x MAE (``Localizer.fine_given_node``, the
eval's) over bare frames and the others, and that least error.
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import numpy as np

from sbev.bundle import load_bundle
from sbev.datasets import open_drive
from sbev.evaluation.cache import bundle_sbevs
from sbev.geometry import se2_relative
from sbev.localizer import Localizer
from sbev.sim.centreline import Centreline
from sbev.sim.classes import wid
from sbev.sim.scene import Scene, SimConfig
from sbev.sim.world import block_spans
from sbev.topo import TopoConfig, TopoMap

LANDMARKS = ("Tree", "Vegetation", "Pole", "TrafficSign")
RANGE_M = 40.0  # the S-BEV's max_range_m
SAME_TURN_RAD = 0.003  # over the raster: 0.06 m aside at 38 m, a third of a cell


class View:
    """What a frame of a drive sees of the world's landmarks, at its own place or shifted along
    the road."""

    def __init__(self, scene: Scene, poses_map: np.ndarray, extent_m: float, half_fov_rad: float, frames: int):
        w = scene.world
        marks = {wid(c) for c in LANDMARKS}
        sol = w.solids
        self.marks_xy = np.array(
            [v.mean(axis=0) for v, hi, lo in zip(sol.verts, sol.cls_hi, sol.cls_lo, strict=True) if {hi, lo} & marks]
        ).reshape(-1, 2)
        self.bounds_s = np.array([s1 for _, s1 in block_spans(w.centreline.length_m, w.config, w.seed)][:-1])
        self.c: Centreline = w.centreline
        self.extent_m, self.half_fov, self.frames = extent_m, half_fov_rad, frames
        # each pose as (arc length, offset, heading off the centreline's)
        i = np.argmin(np.hypot(*(poses_map[:, None, :2] - self.c.xy_m[None]).transpose(2, 0, 1)), axis=1)
        self.s = self.c.s_m[i]
        xy, h, n = self.c.at(self.s)
        self.off = np.sum((poses_map[:, :2] - xy) * n, axis=1)
        self.dh = poses_map[:, 2] - h

    def pose(self, k: int, shift_m: float) -> np.ndarray:
        xy, h, n = self.c.at(self.s[k] + shift_m)
        return np.array([*(xy + self.off[k] * n), h + self.dh[k]])

    def turn(self, k: int, shift_m: float) -> float:
        s = self.s[k] + shift_m
        return float(
            np.interp(s + self.extent_m, self.c.s_m, self.c.heading_unwrapped)
            - np.interp(s, self.c.s_m, self.c.heading_unwrapped)
        )

    def block(self, k: int, shift_m: float) -> int:
        return int(np.searchsorted(self.bounds_s, self.s[k] + shift_m + self.extent_m / 2))

    def bare(self, k: int, shift_m: float = 0.0) -> bool:
        s = self.s[k] + shift_m
        if np.any((self.bounds_s > s - 1.0) & (self.bounds_s < s + self.extent_m + 1.0)):
            return False
        now = self.pose(k, shift_m)
        inside = _in_raster(self.marks_xy, now, self.extent_m)
        seen = np.zeros(len(self.marks_xy), bool)
        for j in range(max(0, k - self.frames + 1), k + 1):
            seen |= _in_cone(self.marks_xy, self.pose(j, shift_m), self.half_fov)
        return not np.any(inside & seen)


def _local(xy_map: np.ndarray, pose_map: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    c, s = np.cos(pose_map[2]), np.sin(pose_map[2])
    d = xy_map - pose_map[:2]
    return c * d[:, 0] + s * d[:, 1], -s * d[:, 0] + c * d[:, 1]


def _in_raster(xy_map: np.ndarray, pose_map: np.ndarray, extent_m: float) -> np.ndarray:
    x, y = _local(xy_map, pose_map)
    return (x > 0) & (x < extent_m) & (np.abs(y) < extent_m / 2)


def _in_cone(xy_map: np.ndarray, pose_map: np.ndarray, half_fov_rad: float) -> np.ndarray:
    x, y = _local(xy_map, pose_map)
    return (x > 0) & (np.hypot(x, y) < RANGE_M) & (np.abs(np.arctan2(y, x)) < half_fov_rad)


def least_mae(view: View, k: int, span_m: tuple[float, float], period_m: float) -> float:
    """The least mean |error| along the road of one answer for a bare frame ``k`` and its aliases
    within ``span_m`` (its node's keyframes, along the frame's heading)."""
    turn = view.turn(k, 0.0)
    aliases = [0.0]
    for d in np.arange(np.ceil(span_m[0] / period_m), np.floor(span_m[1] / period_m) + 1) * period_m:
        if d != 0 and view.block(k, d) == view.block(k, 0.0) and abs(view.turn(k, d) - turn) < SAME_TURN_RAD:
            if view.bare(k, d):
                aliases.append(float(d))
    a = np.array(aliases)
    return float(np.mean(np.abs(a - np.median(a))))


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("bundle", type=Path)
    ap.add_argument("drive", type=Path)
    ap.add_argument("every", type=int)
    ap.add_argument("--oracle", nargs="*", choices=["labels", "depth"], default=[])
    ap.add_argument("--cache", type=Path, default=Path.home() / ".cache" / "sbev")
    ap.add_argument("--period", type=float, default=12.0, help="what a bare frame sees repeats every PERIOD m")
    args = ap.parse_args()
    scene = Scene.build(SimConfig(**json.loads((args.drive / "sim.json").read_text())["config"]))
    bundle, drive = load_bundle(args.bundle), open_drive(args.drive)
    oracle = tuple(sorted(args.oracle))
    rasters, _ = bundle_sbevs(args.cache, args.drive, bundle, oracle, "ins", False, side="query")
    truth = drive.poses_map
    topo = TopoMap(bundle.nodes_map, TopoConfig(**bundle.manifest.topo))
    true_node = topo.assign(truth).node
    _, keyframes_map = bundle.keyframes()
    keyframe_node = topo.assign(keyframes_map).node
    sel = np.arange(0, len(drive), args.every)
    loc = Localizer(bundle)
    fine = loc.fine_given_node(true_node[sel], loc.encode(rasters[sel]), rasters[sel])
    err_x = np.abs(fine[:, 0] - se2_relative(bundle.nodes_map[true_node[sel]], truth[sel])[:, 0])
    half_fov = float(np.arctan(drive.rig.width_px / 2 / drive.rig.fx_px))
    view = View(scene, truth, loc.spec.extent_forward_m, half_fov, loc.spec.frames_accumulated)
    bare = np.array([view.bare(int(k)) for k in sel])
    least = np.zeros(len(sel))
    for i, k in enumerate(sel):
        if bare[i]:
            keys = keyframes_map[keyframe_node == true_node[k]]
            along = (keys[:, :2] - truth[k, :2]) @ np.array([np.cos(truth[k, 2]), np.sin(truth[k, 2])])
            least[i] = least_mae(view, int(k), (float(along.min()), float(along.max())), args.period)
    print(f"{args.drive} ({'+'.join(oracle) or 'camera pipeline'}): {len(sel)} frames, bare {bare.mean():.1%}")
    print(
        f"Table II x MAE {err_x.mean():.2f} m: bare {err_x[bare].mean():.2f} m, the others {err_x[~bare].mean():.2f} m"
    )
    print(
        f"least x MAE of any fine pose on the bare frames {least[bare].mean():.2f} m, "
        f"so on all frames at least {least.sum() / len(sel):.2f} m"
    )


if __name__ == "__main__":
    main()
