"""``sbev bench service``'s two 10 Hz S-BEV scenarios (16 sessions, HTTP then gRPC) against servers
run from several source trees in turn, with the CPU time the server process and its tracking
workers spent per frame (docs/experiments.md's "Tracking workers behind their own pipes"):
``python docs/bench/track_pipes/service_ab.py TREE,TREE,... ROUNDS BUNDLE DRIVE OUT.json``.

The machine's speed drifts by up to 2x within minutes, and latency at 160 frames/s on two cores
follows it steeply; the server's CPU time over its workers' (same worker code in every tree) is the
steadier comparison. The S-BEVs are made once, from the drive's stereo pairs, as a client does."""

import json
import os
import sys
import tempfile
import time
from pathlib import Path

from tqdm import tqdm

from client.bench import _frames, _scenario
from client.local_sbev import LocalSbev
from sbev.datasets import open_drive
from service.process import start_server

_TICK_S = 1.0 / os.sysconf("SC_CLK_TCK")


def _cpu_s(pid: int) -> float:
    """User + system CPU seconds of a process, all its threads."""
    try:
        fields = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()
    except OSError:
        return 0.0
    return (int(fields[11]) + int(fields[12])) * _TICK_S


def _server_and_workers_s(pid: int) -> tuple[float, float]:
    children = Path(f"/proc/{pid}/task/{pid}/children").read_text().split()
    return _cpu_s(pid), sum(_cpu_s(int(c)) for c in children)


def main(trees: list[str], rounds: int, bundle: Path, drive_path: Path, out: Path) -> None:
    drive = open_drive(drive_path)
    frames, _ = _frames(drive, 301, LocalSbev(bundle, drive.rig).drive_frames(drive, 301, progress=True))
    rows = []
    here = os.getcwd()
    for r in range(rounds):
        for tree in trees:
            os.chdir(tree)  # the server runs ``python -m sbev.cli.main`` from here
            env = {"SBEV_MAX_FPS": "100000", "SBEV_CPU_WORKERS": "2", "SBEV_TRACK_PROCESSES": "2", "PYTHONPATH": tree}
            with tempfile.TemporaryDirectory() as tmp:
                server = start_server(bundle, Path(tmp), env=env)
                try:
                    for protocol in ("http", "grpc"):
                        before = _server_and_workers_s(server.proc.pid)
                        row = _scenario(
                            server.http_url, server.grpc_target, protocol, 16, frames, None, tqdm(disable=True), 10.0
                        )
                        after = _server_and_workers_s(server.proc.pid)
                        k = max(row["frames"], 1)
                        row.update(tree=tree, round=r, time=time.strftime("%H:%M:%S"),
                                   server_cpu_ms_per_frame=(after[0] - before[0]) / k * 1e3,
                                   workers_cpu_ms_per_frame=(after[1] - before[1]) / k * 1e3)  # fmt: skip
                        rows.append(row)
                        print(
                            f"{row['time']} {Path(tree).name} {protocol}: {row['frames_per_s']:.1f} frames/s, p50 "
                            f"{row['latency_ms_p50']:.1f} ms, server {row['server_cpu_ms_per_frame']:.2f} / workers "
                            f"{row['workers_cpu_ms_per_frame']:.2f} CPU ms a frame, {len(row['errors'])} errors",
                            flush=True,
                        )
                finally:
                    server.stop()
            os.chdir(here)
            out.write_text(json.dumps(rows, indent=1))


if __name__ == "__main__":
    main(sys.argv[1].split(","), int(sys.argv[2]), Path(sys.argv[3]), Path(sys.argv[4]), Path(sys.argv[5]))
