"""A route resampled by arc length: positions, headings and normals every ``step_m``."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from sbev.errors import ConfigError
from sbev.geometry import wrap_angle
from sbev.routes import Route


@dataclass(frozen=True)
class Centreline:
    s_m: np.ndarray  # (M,) arc length
    xy_m: np.ndarray  # (M, 2)
    heading_rad: np.ndarray  # (M,) direction of travel
    normal: np.ndarray  # (M, 2) unit, pointing left
    revisit: np.ndarray  # (M,) bool: a place the route already passed (objects not generated again)
    time_s: np.ndarray  # (M,) route time at which the original drive passed s
    heading_unwrapped: np.ndarray  # (M,) continuous heading, for interpolation

    @property
    def length_m(self) -> float:
        return float(self.s_m[-1])

    def at(self, s: np.ndarray | float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """(xy, heading, normal) at arc lengths ``s`` (linear interpolation, heading unwrapped)."""
        s = np.clip(np.asarray(s, dtype=np.float64), 0.0, self.length_m)
        x = np.interp(s, self.s_m, self.xy_m[:, 0])
        y = np.interp(s, self.s_m, self.xy_m[:, 1])
        h = np.interp(s, self.s_m, self.heading_unwrapped)
        return np.stack([x, y], axis=-1), wrap_angle(h), np.stack([-np.sin(h), np.cos(h)], axis=-1)


def build_centreline(route: Route, step_m: float = 1.0, revisit_radius_m: float = 12.0) -> Centreline:
    xy = route.poses_map[:, :2]
    seg = np.linalg.norm(np.diff(xy, axis=0), axis=1)
    keep = np.concatenate([[True], seg > 1e-3])  # drop standstill samples, keep their time
    xy_k, t_k = xy[keep], route.timestamps_s[keep]
    s_k = np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(xy_k, axis=0), axis=1))])
    if s_k[-1] < 5 * step_m:
        raise ConfigError(f"route {route.name} is only {s_k[-1]:.1f} m long")
    s = np.arange(0.0, s_k[-1], step_m)
    pts = np.stack([np.interp(s, s_k, xy_k[:, 0]), np.interp(s, s_k, xy_k[:, 1])], axis=1)
    # heading from a centred difference over a few metres: robust to jitter in the source poses
    d = max(1, int(round(2.0 / step_m)))
    ahead = pts[np.minimum(np.arange(len(s)) + d, len(s) - 1)]
    behind = pts[np.maximum(np.arange(len(s)) - d, 0)]
    delta = ahead - behind
    heading = np.arctan2(delta[:, 1], delta[:, 0])
    normal = np.stack([-np.sin(heading), np.cos(heading)], axis=1)
    time = np.interp(s, s_k, t_k)
    return Centreline(s, pts, heading, normal, _revisits(pts, s, revisit_radius_m), time, np.unwrap(heading))


def _revisits(pts: np.ndarray, s: np.ndarray, radius: float) -> np.ndarray:
    """True where an earlier, not-adjacent part of the route lies within ``radius``."""
    from scipy.spatial import cKDTree

    out = np.zeros(len(pts), dtype=bool)
    pairs = cKDTree(pts).query_pairs(radius, output_type="ndarray")
    if len(pairs):
        later = np.where(s[pairs[:, 0]] > s[pairs[:, 1]], pairs[:, 0], pairs[:, 1])
        gap = np.abs(s[pairs[:, 0]] - s[pairs[:, 1]])
        out[later[gap > 3 * radius]] = True
    return out
