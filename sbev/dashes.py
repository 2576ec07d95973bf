"""How often the dashed lane lines repeat along a mapped road, measured from the map's own S-BEVs.

The fine step's windows along the road must stay under a quarter of the dash period P, so that the
dashes decide within half a period (``KeyframeConfig.prior_search_x_m``): urban roads repeat every
6 m, the simulated highway every 12 m, real ones 9-18 m. A map is built from one road; it can
measure its own P instead of a user setting it per suite.

Each S-BEV's near field (where stereo is dense and its range rows do not band) is laid along the
mapping path in path coordinates (arc length ``s``, offset ``d``, metres), cell-sized bins; each
offset's share of lane-marking cells along ``s`` is autocorrelated, and the first strong peak is
the period. Dashed lines alternate there; solid lines, road and kerbs do not. numpy only.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from sbev.bev import BevSpec
from sbev.geometry import angle_diff

# near field, vehicle frame (m): stereo is dense there and the rows of a far range do not band
NEAR_X_M = (3.0, 15.0)
NEAR_Y_M = 8.0
LAGS_M = (2.0, 40.0)
# A mean-removed 50 % square wave correlates +1 with itself a period on and -1 half a period on;
# segmentation noise lowers both, gaps filled by stereo's smear raise the trough. Measured peak and
# its rise over the trough before it: the KITTI 00 route's map 0.57 and 0.20, the highway's 0.60
# and 0.36; with solid lines alone no rise above 0.1 at all (tests/test_dashes.py)
MIN_PEAK = 0.15
MIN_RISE = 0.1
# consecutive S-BEVs further apart than this, or turned further, start a new path (another drive,
# a gap in the training frames)
BREAK_M = 10.0
BREAK_DEG = 60.0


# the bundle's metrics keys the build writes (models.build) and the report and inspect read
PERIOD_KEY, PEAK_KEY = "dash_period_m", "dash_period_peak"


@dataclass(frozen=True)
class DashPeriod:
    period_m: float
    peak: float  # normalised autocorrelation at the period (1: a clean square wave)
    cells: int  # lane-marking cells laid along the paths


def _paths(poses_map: np.ndarray) -> list[np.ndarray]:
    """Indices of ``poses_map`` split into runs a vehicle drove through without a break."""
    if len(poses_map) == 0:
        return []
    step = np.hypot(*np.diff(poses_map[:, :2], axis=0).T)
    turn = np.abs(angle_diff(poses_map[1:, 2], poses_map[:-1, 2]))
    cuts = np.nonzero((step > BREAK_M) | (turn > np.deg2rad(BREAK_DEG)))[0] + 1
    return [p for p in np.split(np.arange(len(poses_map)), cuts) if len(p) >= 2]


def _near_cells(spec: BevSpec) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(rows, cols) of the near-field cells and their vehicle-frame (x, y) in metres, (N, 2)."""
    n, m = spec.size_px, spec.m_per_px
    rows, cols = np.mgrid[0:n, 0:n]
    x = (n - 0.5 - rows) * m
    y = (n / 2 - 0.5 - cols) * m
    keep = (x >= NEAR_X_M[0]) & (x <= NEAR_X_M[1]) & (np.abs(y) <= NEAR_Y_M)
    return rows[keep], cols[keep], np.stack([x[keep], y[keep]], axis=1)


def _path_grids(
    rasters: np.ndarray, poses_map: np.ndarray, path: np.ndarray, spec: BevSpec, marking_id: int
) -> tuple[np.ndarray, np.ndarray]:
    """(D, S) counts of observed and of lane-marking cells along one path, in cells of the raster's
    size: ``s`` from the path's first pose, ``d`` from -NEAR_Y_M to +NEAR_Y_M."""
    m = spec.m_per_px
    rows, cols, xy = _near_cells(spec)
    p = poses_map[path]
    s_v = np.concatenate([[0.0], np.cumsum(np.hypot(*np.diff(p[:, :2], axis=0).T))])
    n_s = int(np.ceil((s_v[-1] + NEAR_X_M[1] + 2.0) / m)) + 1
    n_d = int(np.ceil(2 * NEAR_Y_M / m)) + 1
    observed = np.zeros(n_d * n_s, np.int64)
    marked = np.zeros(n_d * n_s, np.int64)
    tangent = np.stack([np.cos(p[:, 2]), np.sin(p[:, 2])], axis=1)
    for k, i in enumerate(path):
        ids = rasters[i][rows, cols]
        seen = ids != 0
        if not seen.any():
            continue
        c, s = tangent[k]
        pts = p[k, :2] + xy[seen] @ np.array([[c, s], [-s, c]])
        # the nearest path pose among those the near field can reach, then its tangent plane
        reach = np.nonzero((s_v >= s_v[k] - 2.0) & (s_v <= s_v[k] + NEAR_X_M[1] + 2.0))[0]
        near = reach[np.argmin(((pts[:, None, :] - p[reach, None, :2].transpose(1, 0, 2)) ** 2).sum(-1), axis=1)]
        rel = pts - p[near, :2]
        along = s_v[near] + (rel * tangent[near]).sum(1)
        across = rel[:, 1] * tangent[near, 0] - rel[:, 0] * tangent[near, 1]
        bs = np.floor(along / m).astype(np.int64)
        bd = np.floor((across + NEAR_Y_M) / m).astype(np.int64)
        ok = (bs >= 0) & (bs < n_s) & (bd >= 0) & (bd < n_d)
        flat = bd[ok] * n_s + bs[ok]
        observed += np.bincount(flat, minlength=n_d * n_s)
        marked += np.bincount(flat, weights=(ids[seen] == marking_id)[ok], minlength=n_d * n_s).astype(np.int64)
    return observed.reshape(n_d, n_s), marked.reshape(n_d, n_s)


def _autocorrelation(observed: np.ndarray, marked: np.ndarray, n_lags: int) -> tuple[np.ndarray, np.ndarray]:
    """Sums over offsets of the mean-removed marking share's products and of the pairs behind
    them, for lags 0..n_lags-1 (bins where nothing was seen count for nothing)."""
    w = (observed > 0).astype(np.float64)
    share = np.where(w > 0, marked / np.maximum(observed, 1), 0.0)
    mean = (share * w).sum(1, keepdims=True) / np.maximum(w.sum(1, keepdims=True), 1)
    x = (share - mean) * w
    n = 1 << int(np.ceil(np.log2(2 * observed.shape[1])))
    fx, fw = np.fft.rfft(x, n, axis=1), np.fft.rfft(w, n, axis=1)
    num = np.fft.irfft(fx * np.conj(fx), n, axis=1)[:, :n_lags].sum(0)
    pairs = np.fft.irfft(fw * np.conj(fw), n, axis=1)[:, :n_lags].sum(0)
    return num, pairs


def dash_period(rasters: np.ndarray, poses_map: np.ndarray, spec: BevSpec, marking_id: int) -> DashPeriod | None:
    """The period (m) at which lane markings repeat along the road in these S-BEVs ((N, S, S)
    class ids, in drive order, with their (N, 3) map poses); None where none repeats (no dashed
    line, too short a road)."""
    m = spec.m_per_px
    n_lags = int(LAGS_M[1] / m) + 2
    num, pairs, cells = np.zeros(n_lags), np.zeros(n_lags), 0
    for path in _paths(poses_map):
        observed, marked = _path_grids(rasters, poses_map, path, spec, marking_id)
        cells += int(marked.sum())
        if observed.shape[1] > n_lags:
            a, b = _autocorrelation(observed, marked, n_lags)
            num, pairs = num + a, pairs + b
    if cells == 0 or num[0] <= 0:
        return None
    ac = np.where(pairs > 0, num / np.maximum(pairs, 1e-9), 0.0) / (num[0] / pairs[0])
    lo = int(np.ceil(LAGS_M[0] / m))
    peaks = [
        lag
        for lag in range(lo, n_lags - 1)
        if ac[lag] >= MIN_PEAK
        and ac[lag] > ac[lag - 1]
        and ac[lag] >= ac[lag + 1]
        and ac[lag] - ac[1:lag].min() >= MIN_RISE
    ]
    if not peaks:
        return None
    # a period's multiples peak nearly as high: the first that comes near the highest
    best = max(ac[lag] for lag in peaks)
    lag = next(lag for lag in peaks if ac[lag] >= 0.8 * best)
    a, b, c = ac[lag - 1], ac[lag], ac[lag + 1]
    offset = 0.5 * (a - c) / (a - 2 * b + c) if a - 2 * b + c < 0 else 0.0
    return DashPeriod(period_m=float((lag + offset) * m), peak=float(b), cells=cells)


def describe(metrics: dict) -> str | None:
    """What a bundle's build measured of its road's dashes, for a person; None where it did not
    measure (an older bundle, ``windows_from_dashes`` off, no keyframes)."""
    if PERIOD_KEY not in metrics:
        return None
    if metrics[PERIOD_KEY] is None:
        return "the build found no dashed line repeating"
    return f"the build measured the dashes repeating every {metrics[PERIOD_KEY]:.1f} m"
