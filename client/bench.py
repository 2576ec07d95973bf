"""``sbev bench service``: start a real server, drive it with concurrent sessions over HTTP and gRPC,
with S-BEV frames and with stereo frames, and report frames/s and latency percentiles.

Frames are encoded before the clock starts (a client's encoding is not server time); each session
sends its next frame when the answer to the last one has come (closed loop), the way a vehicle does.
The load generator shares the machine with the server, as it does on the 2-core CI machine; HTTP
frames go as pre-built multipart bodies over keep-alive connections so that the generator's own
CPU time stays small.
"""

from __future__ import annotations

import json
import tempfile
import threading
import time
from pathlib import Path

import numpy as np
from tqdm import tqdm

from client.http import LocalizationClient
from client.local_sbev import LocalSbev
from client.replay import drive_frame
from client.results import Frame
from client.streaming import StreamingClient
from sbev.datasets import open_drive
from sbev.io import png_bytes


def _frames(drive, n: int, sbevs: np.ndarray | None) -> tuple[list[Frame], bool]:
    """``n`` consecutive frames from the drive's first, as its vehicle sends them (time, INS
    velocities, GNSS fixes where the drive has them): the S-BEVs given, one per frame, or the
    stereo pairs. A drive shorter than ``n`` is looped, time running on; the vehicle then jumps
    back to the start, which a tracking filter sees as a teleport (the flag says so)."""
    speed, yaw, fixes = drive.sensor_rows()
    length = len(drive) if sbevs is None else min(len(drive), len(sbevs))
    t0 = float(drive.timestamps_s[0])
    period = float(drive.timestamps_s[length - 1]) - t0 + 0.1
    out = []
    for i in range(n):
        j = i % length
        t = float(drive.timestamps_s[j]) - t0 + (i // length) * period
        fix = fixes.get(j) if i < length else None  # a looped pass sends no fixes of the old place
        if sbevs is not None:
            out.append(drive_frame(t, speed[j], yaw[j], fix, sbev=png_bytes(sbevs[j])))
        else:
            out.append(drive_frame(t, speed[j], yaw[j], fix, left=png_bytes(drive.left_rgb(j), True),
                                   right=png_bytes(drive.right_rgb(j), True)))  # fmt: skip
    return out, n > length


class _RawFramePoster:
    """Frames over one keep-alive ``http.client`` connection, the multipart body built with no
    per-request work beyond a join: the load generator shares the 2 cores with the server, so its
    own cost is kept to the least (the typed client is tested elsewhere, not timed here)."""

    _BOUNDARY = "sbevbenchboundary"

    def __init__(self, http_url: str, session_id: str, frames: list[Frame]):
        import http.client
        from urllib.parse import urlparse

        u = urlparse(http_url)
        self.conn = http.client.HTTPConnection(u.hostname, u.port, timeout=60)
        self.path = f"/v1/sessions/{session_id}/frames"
        self.bodies = {id(f): self._body(f) for f in frames}  # built before the clock starts

    def _body(self, frame: Frame) -> bytes:
        b = self._BOUNDARY.encode()
        parts = [
            b"--" + b + b'\r\nContent-Disposition: form-data; name="meta"\r\n\r\n' + json.dumps(frame.meta()).encode()
        ]
        for name, data in frame.encoded().items():
            head = f'Content-Disposition: form-data; name="{name}"; filename="{name}.png"\r\nContent-Type: image/png'
            parts.append(b"--" + b + b"\r\n" + head.encode() + b"\r\n\r\n" + data)
        return b"\r\n".join(parts) + b"\r\n--" + b + b"--\r\n"

    def send(self, frame: Frame):
        from client.results import Estimate

        body = self.bodies[id(frame)]
        self.conn.request("POST", self.path, body, {"Content-Type": f"multipart/form-data; boundary={self._BOUNDARY}"})
        r = self.conn.getresponse()
        data = r.read()
        if r.status != 200:
            raise RuntimeError(f"HTTP {r.status}: {data[:200]!r}")
        return Estimate.from_json(json.loads(data))


def _joined(per_session: list[list], dtype) -> np.ndarray:
    """The sessions' values in one array (empty when no session recorded any)."""
    return np.concatenate([np.array(x, dtype) for x in per_session]) if any(per_session) else np.zeros(0, dtype)


def _scenario(http_url, grpc_target, protocol, sessions, frames, rig, bar, rate_hz: float | None) -> dict:
    """``rate_hz`` None: each session sends as fast as answers come (saturation); else at that rate
    (a camera's), the next frame on its slot or at once when late."""
    latencies: list[list[float]] = [[] for _ in range(sessions)]
    server_ms: list[list[float]] = [[] for _ in range(sessions)]
    accepted: list[list[bool]] = [[] for _ in range(sessions)]
    direct: list[list[bool]] = [[] for _ in range(sessions)]
    errors: list[str] = []
    barrier = threading.Barrier(sessions + 1)

    def run(k: int) -> None:
        try:
            if protocol == "http":
                client = LocalizationClient(http_url)
                sid = client.create_session(f"bench-{k}", calibration=rig).session_id
                send = _RawFramePoster(http_url, sid, frames).send
            else:
                client = StreamingClient(grpc_target)
                sid = client.create_session(f"bench-{k}", calibration=rig).session_id
                stream = client.stream(sid)
                send = stream.localize
            send(frames[0])  # warm-up: thread-local pipelines, connections
            barrier.wait()
            start = time.perf_counter() + (k / sessions / rate_hz if rate_hz else 0.0)  # spread the slots
            for j, f in enumerate(frames[1:]):
                if rate_hz:
                    time.sleep(max(0.0, start + j / rate_hz - time.perf_counter()))
                t = time.perf_counter()
                est = send(f)
                latencies[k].append((time.perf_counter() - t) * 1e3)
                server_ms[k].append(est.timings_ms.get("total", float("nan")))
                accepted[k].append(est.measurement is not None and est.measurement.accepted)
                direct[k].append(est.measurement is not None and est.measurement.direct)
                bar.update(1)
            if protocol == "grpc":
                stream.close()
            client.close()
        except Exception as exc:  # reported in the result, never hidden
            errors.append(f"{type(exc).__name__}: {exc}")
            barrier.abort()

    threads = [threading.Thread(target=run, args=(k,)) for k in range(sessions)]
    for th in threads:
        th.start()
    try:
        barrier.wait()
    except threading.BrokenBarrierError:
        pass
    t0 = time.perf_counter()
    for th in threads:
        th.join()
    wall = time.perf_counter() - t0
    lat, srv = _joined(latencies, float), _joined(server_ms, float)
    acc, dire = _joined(accepted, bool), _joined(direct, bool)
    return {
        "protocol": protocol,
        "sessions": sessions,
        "rate_hz_per_session": rate_hz,
        "frames": int(len(lat)),
        "frames_per_s": float(len(lat) / wall) if wall > 0 else None,
        "latency_ms_p50": float(np.percentile(lat, 50)) if len(lat) else None,
        "latency_ms_p99": float(np.percentile(lat, 99)) if len(lat) else None,
        "server_ms_p50": float(np.nanpercentile(srv, 50)) if len(srv) else None,
        # frames whose S-BEV measurement the session's filter accepted: low says the sessions are
        # lost (a drive of another world, say), and the figures are those of lost sessions
        "accepted_share": float(acc.mean()) if len(acc) else None,
        # frames registered straight from a confident filter's prediction (a tracked vehicle's
        # frame); the rest relocalized (a session's first frames, a lost filter), several times dearer
        "direct_share": float(dire.mean()) if len(dire) else None,
        "errors": errors,
    }


def bench_service(
    bundle: Path,
    drive_path: Path,
    sessions: int = 16,
    sbev_frames: int = 300,
    stereo_sessions: tuple[int, ...] = (1, 2),
    stereo_frames: int = 30,
    workers: int | None = None,
    rate_hz: float = 10.0,
    track_processes: int | None = None,
) -> dict:
    """S-BEV frames from ``sessions`` sessions at ``rate_hz`` each (the target case) and as fast as
    they are answered (the ceiling); stereo frames at ``rate_hz`` from one and two sessions. Every
    session drives ``drive_path`` (a drive of the map's world) from its start, with its odometry
    and GNSS, so the server tracks it as it would a vehicle. ``workers`` and ``track_processes``
    None: the server's defaults, one per usable core."""
    from service.settings import usable_cores

    workers = workers or usable_cores()
    if track_processes is None:
        track_processes = usable_cores()
    drive = open_drive(drive_path)
    sbevs = LocalSbev(bundle, drive.rig).drive_frames(drive, sbev_frames + 1, progress=True)
    sbev_list, sbev_looped = _frames(drive, sbev_frames + 1, sbevs)
    stereo_list, stereo_looped = _frames(drive, stereo_frames + 1, None)
    from service.process import start_server

    with tempfile.TemporaryDirectory(prefix="sbev-bench-") as tmp:
        env = {"SBEV_MAX_FPS": "100000", "SBEV_CPU_WORKERS": str(workers), "SBEV_TRACK_PROCESSES": str(track_processes)}
        server = start_server(bundle, Path(tmp), env=env)
        http_url, grpc_target = server.http_url, server.grpc_target
        results = []
        try:
            plan = [(p, "sbev", sessions, sbev_list, r) for r in (rate_hz, None) for p in ("http", "grpc")]
            plan += [(p, "stereo", s, stereo_list, rate_hz) for p in ("http", "grpc") for s in stereo_sessions]
            total = sum(s * (len(f) - 1) for _, _, s, f, _ in plan)
            with tqdm(total=total, desc="bench service", unit="frame") as bar:
                for protocol, kind, s, frames, rate in plan:
                    rig = drive.rig if kind == "stereo" else None
                    row = _scenario(http_url, grpc_target, protocol, s, frames, rig, bar, rate)
                    row["kind"] = kind
                    results.append(row)
        finally:
            server.stop()
    return {
        "server": {"cpu_workers": workers, "track_processes": track_processes},
        "bundle": str(bundle),
        "drive": str(drive_path),
        "drive_looped": {"sbev": sbev_looped, "stereo": stereo_looped},
        "sbev_px": int(sbevs.shape[1]),
        "stereo_image_px": [drive.rig.width_px, drive.rig.height_px],
        "note": "client and server share the machine; latency is measured at the client, frames pre-encoded; "
        "each session drives the drive from its start (first frame before the clock: no prior yet)",
        "scenarios": results,
    }
