"""Error measures of the paper (Tables I-II, Fig. 5), on arrays; no I/O.

Errors of an estimate are taken in the true vehicle frame: longitudinal along its heading,
lateral to its left.
"""

from __future__ import annotations

import numpy as np

from sbev.geometry import angle_diff, se2_relative


def errors_vehicle(truth_map: np.ndarray, est_map: np.ndarray) -> np.ndarray:
    """(N, 3) [long_m, lat_m, theta_rad] of ``est`` in ``truth``'s frame; NaN rows where ``est`` is NaN."""
    out = np.full(est_map.shape, np.nan)
    ok = np.isfinite(est_map).all(axis=1)
    if ok.any():
        out[ok] = se2_relative(truth_map[ok], est_map[ok])
    return out


def _mae(values: np.ndarray) -> float | None:
    values = np.abs(values[np.isfinite(values)])
    return float(values.mean()) if len(values) else None


def fine_errors(fine_rel: np.ndarray, truth_rel: np.ndarray) -> dict[str, float | None]:
    """Table II: the regressor's pose relative to the true node, given the true node."""
    return {
        "mae_x_m": _mae(fine_rel[:, 0] - truth_rel[:, 0]),
        "mae_y_m": _mae(fine_rel[:, 1] - truth_rel[:, 1]),
        "mae_theta_deg": _mae(np.rad2deg(angle_diff(fine_rel[:, 2], truth_rel[:, 2]))),
    }


def end_to_end(prefix: str, truth_map: np.ndarray, est_map: np.ndarray) -> dict[str, float | None]:
    e = errors_vehicle(truth_map, est_map)
    return {f"{prefix}_mae_lat_m": _mae(e[:, 1]), f"{prefix}_mae_long_m": _mae(e[:, 0])}


def gnss_errors(truth_map: np.ndarray, frames: np.ndarray, fix_xy_m: np.ndarray) -> dict[str, float | None]:
    """The GNSS fixes alone, at the frames that have one."""
    if not len(frames):
        return {"gnss_mae_lat_m": None, "gnss_mae_long_m": None}
    est = np.concatenate([fix_xy_m, truth_map[frames, 2:3]], axis=1)  # heading is not a GNSS output
    return end_to_end("gnss", truth_map[frames], est)


def node_accuracy(pred: np.ndarray, truth: np.ndarray) -> float | None:
    have = pred >= 0
    return float(np.mean(pred[have] == truth[have])) if have.any() else None


def summarise(values: list[float | None]) -> float | None:
    have = [v for v in values if v is not None]
    return float(np.mean(have)) if have else None
