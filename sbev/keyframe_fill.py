"""Keyframes extended past what the map's camera usually sees, from the keyframes around them.

Registration counts the cells where a query and a keyframe agree. A keyframe sees a wedge ahead of
its camera; a query that sees wider (another rig) or less far (a short stereo baseline) loses cells
off the wedge's sides when it stands behind the keyframe's pose and none when it stands ahead of
it, so the count draws it ahead (the demo's robot on a car's map, registered from its true pose:
+0.80 m along the road). The keyframes a few metres behind saw those cells: filled from them, a
keyframe is the map around its pose rather than one view of it. Cells inside the usual footprint
keep the keyframe's own view (filling its sparse holes there too cost the car in fog).

In a turn the road bends out of a keyframe's wedge; a vehicle in another lane sees the bend where
the keyframes a few metres ahead saw it, and the count draws it towards the map's lane (two lanes
over in a left turn, Table II lateral -0.46 m on average). The keyframes ahead fill those cells.
"""

from __future__ import annotations

import numpy as np
from pydantic import BaseModel, ConfigDict, Field
from scipy.spatial import cKDTree

from sbev.bev import BevSpec, warp_sbev
from sbev.errors import BevError
from sbev.geometry import angle_diff, se2_relative


class KeyframeFillConfig(BaseModel):
    """How the localizer fills a map's keyframes (a setting of localization, not of the map: maps
    built before it are served with it as they are)."""

    model_config = ConfigDict(frozen=True, extra="forbid")

    # 6 m: three keyframes 2 m apart; 12 m or 20 m gained the robot nothing more (+0.52, +0.55 m)
    behind_m: float = Field(6.0, gt=0.0, description="keyframes up to this far behind a keyframe fill it")
    ahead_m: float = Field(
        6.0,
        ge=0.0,
        description="keyframes up to this far ahead of it fill it too, nearest first with those behind "
        "(0: those behind alone)",
    )
    footprint_share: float = Field(
        0.2, gt=0.0, lt=1.0, description="the footprint: the cells occupied in more than this share of the keyframes"
    )
    max_turn_deg: float = Field(30.0, ge=0.0, description="keyframes facing farther from it than this do not fill it")


def footprint(rasters: np.ndarray, share: float, chunk: int = 256) -> np.ndarray:
    """(S, S) bool: the cells occupied in more than ``share`` of ``rasters`` (K, S, S), what the
    map's camera usually sees (counted a chunk at a time: a map may hold thousands)."""
    counts = np.zeros(rasters.shape[1:], np.int64)
    for i in range(0, len(rasters), chunk):
        counts += np.count_nonzero(rasters[i : i + chunk], axis=0)
    return counts > share * max(len(rasters), 1)


def fill_from_neighbours(
    rasters: np.ndarray, poses_map: np.ndarray, spec: BevSpec, conf: KeyframeFillConfig
) -> np.ndarray:
    """``rasters`` (K, S, S) with each one's empty cells outside the ``footprint`` filled from the
    keyframes up to ``conf.behind_m`` behind it and ``conf.ahead_m`` ahead of it (in its own
    frame) that face within ``conf.max_turn_deg`` of it, nearest first, each warped into its frame
    (nearest cell). A new array; the fill reads the keyframes as seen, never a filled one."""
    rasters = np.asarray(rasters)
    poses_map = np.asarray(poses_map, np.float64)
    if rasters.ndim != 3 or rasters.shape[1:] != (spec.size_px, spec.size_px) or poses_map.shape != (len(rasters), 3):
        raise BevError(
            f"keyframe fill: rasters {rasters.shape} and poses {poses_map.shape} do not match {spec.size_px} px"
        )
    out = rasters.copy()
    if len(rasters) < 2:
        return out
    outside = ~footprint(rasters, conf.footprint_share)
    if not outside.any():
        return out
    tree = cKDTree(poses_map[:, :2])
    max_turn = np.deg2rad(conf.max_turn_deg)
    for k, near in enumerate(tree.query_ball_point(poses_map[:, :2], max(conf.behind_m, conf.ahead_m))):
        near = np.array([j for j in near if j != k], np.int64)
        if not len(near):
            continue
        in_k = se2_relative(poses_map[k][None], poses_map[near])  # the neighbours in k's frame
        dist = np.hypot(in_k[:, 0], in_k[:, 1])
        reach = np.where(in_k[:, 0] < 0.0, conf.behind_m, conf.ahead_m)
        keep = (dist <= reach) & (np.abs(angle_diff(poses_map[near, 2], poses_map[k, 2])) <= max_turn)
        near, dist = near[keep], dist[keep]
        todo = outside & (out[k] == 0)
        for j in near[np.argsort(dist, kind="stable")]:
            if not todo.any():
                break
            seen = warp_sbev(rasters[j], spec, se2_relative(poses_map[j], poses_map[k]))  # j's view from k
            take = todo & (seen != 0)
            out[k][take] = seen[take]
            todo &= ~take
    return out
