"""How far along the road each keyframe must search when relocalizing so that every point of its
lane lies within reach of a keyframe: half-way to its farther neighbour in the lane.

A map keeps training frames some metres apart; where the build held frames out (the same-run
split's 20 %) or the mapping vehicle sped up, two keyframes stand twice as far apart, and a
vehicle half-way between them lay beyond both windows. Its own stretch then agreed less than a
repeating one elsewhere that it did reach: the highway's same-run frames, held out between
keyframes 4.8 m apart, were relocalized 2.4-24 m off (Table II x MAE 1.70 m; docs/experiments.md's
"Relocalization reaches across the keyframes' gaps"). numpy only."""

from __future__ import annotations

import numpy as np

from sbev.geometry import angle_diff

# keyframes of one lane: a neighbour this near across the keyframe's heading (lanes are 3-3.5 m apart)
SAME_LANE_M = 1.0
_CHUNK = 256  # keyframes per block of the pairwise table (256 x N floats at a time)


def gaps_m(poses_map: np.ndarray, max_turn_rad: float) -> tuple[np.ndarray, np.ndarray]:
    """(ahead, behind) (N,) each: the distance along each keyframe's heading to the nearest
    keyframe of its lane ahead of it and behind it (facing within ``max_turn_rad``, within
    ``SAME_LANE_M`` across); inf where there is none (a route's ends)."""
    poses_map = np.asarray(poses_map, np.float64)
    n = len(poses_map)
    ahead, behind = np.full(n, np.inf), np.full(n, np.inf)
    for start in range(0, n, _CHUNK):
        kf = poses_map[start : start + _CHUNK]
        dx = poses_map[None, :, 0] - kf[:, None, 0]
        dy = poses_map[None, :, 1] - kf[:, None, 1]
        c, s = np.cos(kf[:, 2])[:, None], np.sin(kf[:, 2])[:, None]
        along, across = c * dx + s * dy, c * dy - s * dx
        lane = (np.abs(across) <= SAME_LANE_M) & (
            np.abs(angle_diff(poses_map[None, :, 2], kf[:, None, 2])) <= max_turn_rad
        )
        ahead[start : start + len(kf)] = np.where(lane & (along > 0.0), along, np.inf).min(axis=1)
        behind[start : start + len(kf)] = np.where(lane & (along < 0.0), -along, np.inf).min(axis=1)
    return ahead, behind


def relocalize_reach_m(
    poses_map: np.ndarray, floor_m: float, cap_m: float, margin_m: float | None, max_turn_rad: float
) -> np.ndarray:
    """(N,) half-windows along the road, one per keyframe: half its farther neighbour's distance
    (at a route's end, where one side has none, the whole distance on the other: the mapping
    drive's frames before its first keyframe lie about as far), plus ``margin_m`` (an optimum at a
    window's very edge is found poorly), clipped to [``floor_m``, ``cap_m``]. ``cap_m`` keeps it
    under a quarter of the dashes' period, so they still decide; ``margin_m`` None: ``floor_m`` for all."""
    n = len(poses_map)
    if margin_m is None or cap_m <= floor_m or n < 2:
        return np.full(n, float(floor_m))
    ahead, behind = gaps_m(poses_map, max_turn_rad)
    both = np.isfinite(ahead) & np.isfinite(behind)
    one_side = np.where(np.isfinite(ahead), ahead, np.where(np.isfinite(behind), behind, 0.0))
    reach = np.where(both, 0.5 * np.maximum(ahead, behind), one_side)
    return np.clip(reach + margin_m, floor_m, cap_m)
