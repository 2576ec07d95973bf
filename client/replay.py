"""Replay a recorded drive against a running service, frame by frame, over HTTP or gRPC."""

from __future__ import annotations

import time
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
from tqdm import tqdm

from client.http import LocalizationClient
from client.local_sbev import LocalSbev
from client.results import Estimate, Frame
from client.streaming import StreamingClient
from sbev.datasets import open_drive
from sbev.evaluation.metrics import errors_vehicle
from sbev.io import atomic_write_text
from sbev.routes import tum_text
from sbev.topo import TopoConfig, TopoMap


@dataclass
class ReplayResult:
    """Per frame: filtered pose (NaN until the filter starts), node (-1 when none), latency."""

    timestamps_s: np.ndarray
    poses_map: np.ndarray
    nodes: np.ndarray
    gated: np.ndarray
    latency_ms: np.ndarray
    truth_map: np.ndarray | None
    truth_node: np.ndarray | None
    summary: dict = field(default_factory=dict)


def _summary(r: ReplayResult, protocol: str) -> dict:
    lat = r.latency_ms
    out = {
        "protocol": protocol,
        "frames": int(len(lat)),
        "latency_ms_p50": float(np.percentile(lat, 50)) if len(lat) else None,
        "latency_ms_p99": float(np.percentile(lat, 99)) if len(lat) else None,
        "gated": int(r.gated.sum()),
    }
    if r.truth_map is not None:
        ok = np.isfinite(r.poses_map[:, 0])
        err = errors_vehicle(r.truth_map[ok], r.poses_map[ok]) if ok.any() else np.zeros((0, 3))
        out["filtered_mae_long_m"] = float(np.abs(err[:, 0]).mean()) if len(err) else None
        out["filtered_mae_lat_m"] = float(np.abs(err[:, 1]).mean()) if len(err) else None
        out["filtered_mae_m"] = float(np.hypot(err[:, 0], err[:, 1]).mean()) if len(err) else None
    if r.truth_node is not None:
        has = r.nodes >= 0
        out["node_accuracy"] = float((r.nodes[has] == r.truth_node[has]).mean()) if has.any() else None
    return out


def drive_frame(t_s: float, speed_mps: float, yaw_rate_radps: float, fix, **payload) -> Frame:
    """A drive's frame as a client sends it: time, INS velocities, the GNSS fix ``(xy_m, sigma_m)``
    where the frame has one (from ``Drive.sensor_rows``), and the ``payload`` (stereo pair or S-BEV)."""
    common = dict(timestamp_s=float(t_s), speed_mps=float(speed_mps), yaw_rate_radps=float(yaw_rate_radps))
    if fix is not None:
        common.update(gnss_xy_m=(float(fix[0][0]), float(fix[0][1])), gnss_sigma_m=float(fix[1]))
    return Frame(**common, **payload)


def replay_drive(
    drive_path: Path,
    http: str | None = None,
    grpc_target: str | None = None,
    sbev_on_client: bool = False,
    map_path: Path | None = None,
    realtime: bool = False,
    out: Path | None = None,
    api_key: str | None = None,
    vehicle_id: str = "replay",
    frames: int | None = None,
    progress: bool = True,
    on_estimate=None,
    map_info_url: str | None = None,
    stop=None,
    bar_position: int = 0,
    label: str | None = None,
) -> ReplayResult:
    """Send every frame (stereo pair, or an S-BEV made here with ``sbev_on_client``) with its INS
    velocities and GNSS fix; the live error is shown when the drive has ground truth."""
    if (http is None) == (grpc_target is None):
        raise ValueError("give exactly one of http or grpc_target")
    drive = open_drive(drive_path)
    n = len(drive) if frames is None else min(frames, len(drive))
    speed, yaw, fixes = drive.sensor_rows()
    local = LocalSbev(map_path, drive.rig) if sbev_on_client else None
    http_client = LocalizationClient(http, api_key) if http else None
    grpc_client = StreamingClient(grpc_target, api_key) if grpc_target else None
    client = http_client or grpc_client
    # node accuracy needs the map's nodes; over gRPC they come from the HTTP side if given
    info_client = http_client or (LocalizationClient(map_info_url, api_key) if map_info_url else None)
    topo = None
    try:
        session = client.create_session(vehicle_id, calibration=None if local else drive.rig)
        if info_client is not None and drive.poses_map is not None:
            m = info_client.map_info()
            topo = TopoMap(np.array(m["nodes"]), TopoConfig(**m["topo"]))
        stream = grpc_client.stream(session.session_id) if grpc_client else None
        poses = np.full((n, 3), np.nan)
        nodes = np.full(n, -1, np.int64)
        gated = np.zeros(n, bool)
        latency = np.zeros(n)
        t_wall0 = time.monotonic()
        desc = label or f"replay {drive.root.name}"
        bar = tqdm(range(n), desc=desc, unit="frame", disable=not progress, position=bar_position)
        for i in bar:
            if stop is not None and stop.is_set():  # Ctrl-C in the caller: end here, cleanly
                n = i
                break
            t = float(drive.timestamps_s[i])
            if realtime:
                wait = (t - drive.timestamps_s[0]) - (time.monotonic() - t_wall0)
                if wait > 0:
                    time.sleep(wait)
            left, right = drive.left_rgb(i), drive.right_rgb(i)
            if local is not None:
                frame = drive_frame(
                    t, speed[i], yaw[i], fixes.get(i), sbev=local.frame(t, speed[i], yaw[i], left, right)
                )
            else:
                frame = drive_frame(t, speed[i], yaw[i], fixes.get(i), left=left, right=right)
            t0 = time.perf_counter()
            est: Estimate = stream.localize(frame) if stream else http_client.send_frame(session.session_id, frame)
            latency[i] = (time.perf_counter() - t0) * 1e3
            if est.pose_map is not None:
                poses[i] = est.pose_map
            nodes[i] = -1 if est.node is None else est.node
            gated[i] = est.gated
            if on_estimate is not None:
                on_estimate(i, est)
            if drive.poses_map is not None and est.pose_map is not None:
                err = errors_vehicle(drive.poses_map[i : i + 1], est.pose_map[None])[0]
                bar.set_postfix(long=f"{err[0]:+.2f}m", lat=f"{err[1]:+.2f}m", node=nodes[i], ms=f"{latency[i]:.0f}")
        if stream is not None:
            stream.close()
        client.close_session(session.session_id)
    finally:
        for c in {id(x): x for x in (http_client, grpc_client, info_client) if x is not None}.values():
            c.close()
    truth = drive.poses_map[:n] if drive.poses_map is not None else None
    result = ReplayResult(
        drive.timestamps_s[:n].copy(),
        poses[:n],
        nodes[:n],
        gated[:n],
        latency[:n],
        truth,
        topo.assign(truth).node if topo is not None and truth is not None else None,
    )
    result.summary = _summary(result, "http" if http else "grpc")
    if out is not None:
        ok = np.isfinite(result.poses_map[:, 0])
        atomic_write_text(out, tum_text(result.timestamps_s[ok], result.poses_map[ok]))
    return result
