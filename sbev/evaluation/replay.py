"""Replay a drive through the localizer and the filter, frame by frame, as a session would."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from sbev.datasets.drive import Drive
from sbev.filter import FilterConfig, LocalizationFilter
from sbev.localizer import Localizer, Measurement
from sbev.tracking import TrackConfig, track_step


@dataclass
class Replay:
    """Per frame: the S-BEV measurement (node -1 and NaN pose where none) and the filtered pose."""

    timestamps_s: np.ndarray
    node: np.ndarray  # (N,) int
    pose_raw: np.ndarray  # (N, 3)
    pose_fused: np.ndarray  # (N, 3)
    covariance: np.ndarray  # (N, 3, 3)
    accepted: np.ndarray  # (N,) bool
    searched_nodes: np.ndarray  # (N,) int
    ms: np.ndarray  # (N,) server time of the step (encode, match, regress, filter)
    direct: np.ndarray  # (N,) bool: the measurement was registered straight from the filter's prior


def _external(external: tuple[np.ndarray, np.ndarray], i: int) -> Measurement | None:
    nodes, poses = external
    if nodes[i] < 0 or not np.isfinite(poses[i]).all():
        return None
    return Measurement(int(nodes[i]), np.full(3, np.nan), poses[i], float("nan"), ())


def replay(
    localizer: Localizer,
    drive: Drive,
    conf: TrackConfig,
    rasters: np.ndarray | None = None,
    embeddings: np.ndarray | None = None,
    measure_at: np.ndarray | None = None,
    filter_config: FilterConfig | None = None,
    external: tuple[np.ndarray, np.ndarray] | None = None,
) -> Replay:
    """Run every frame. S-BEV measurements are made at ``measure_at`` frames (default all) from
    ``rasters`` (encoded per frame, timed as the service would) or precomputed ``embeddings``, or
    taken from ``external`` (nodes (N,), poses (N, 3), NaN where none: a baseline's). Give the
    rasters with the embeddings when the localizer registers."""
    n = len(drive)
    speed, yaw, fixes = drive.sensor_rows()
    use = np.ones(n, bool) if measure_at is None else np.isin(np.arange(n), measure_at)
    filt = LocalizationFilter(filter_config)
    out = Replay(
        drive.timestamps_s.copy(),
        np.full(n, -1, np.int64),
        np.full((n, 3), np.nan),
        np.full((n, 3), np.nan),
        np.full((n, 3, 3), np.nan),
        np.zeros(n, bool),
        np.zeros(n, np.int64),
        np.zeros(n),
        np.zeros(n, bool),
    )
    for i in range(n):
        xy, sigma = fixes.get(i, (None, None))
        r = track_step(
            localizer,
            filt,
            conf,
            float(drive.timestamps_s[i]),
            float(speed[i]),
            float(yaw[i]),
            embedding=embeddings[i] if embeddings is not None and use[i] else None,
            raster=rasters[i] if rasters is not None and use[i] else None,
            gnss_xy_m=xy,
            gnss_sigma_m=sigma,
            measurement=_external(external, i) if external is not None and use[i] else None,
        )
        if r.measurement is not None:
            out.node[i] = r.measurement.node
            out.pose_raw[i] = r.measurement.pose_map
            out.direct[i] = r.measurement.direct
        if filt.initialised:
            out.pose_fused[i] = r.pose_map
            out.covariance[i] = r.covariance
        out.accepted[i] = r.accepted
        out.searched_nodes[i] = r.searched_nodes
        out.ms[i] = r.timings_ms["total"]
    return out
