"""One stereo session against a real server, its answers' ``timings_ms`` medians (docs/experiments.md's
"Tracking in worker processes"): ``python docs/bench/track_pool/stereo_session_timings.py
TRACK_PROCESSES BUNDLE DRIVE``. 31 frames of DRIVE, each sent 0.1 s after the last answer; the
first five (the start, relocalizing) are left out of the medians."""

import sys
import tempfile
import time
from pathlib import Path

import numpy as np

from client.bench import _frames, _RawFramePoster
from client.http import LocalizationClient
from sbev.datasets import open_drive
from service.process import start_server

processes, bundle, drive_path = sys.argv[1], Path(sys.argv[2]), Path(sys.argv[3])
drive = open_drive(drive_path)
frames, _ = _frames(drive, 31, None)
with tempfile.TemporaryDirectory() as tmp:
    env = {"SBEV_TRACK_PROCESSES": processes, "SBEV_MAX_FPS": "1000", "SBEV_CPU_WORKERS": "2"}
    server = start_server(bundle, Path(tmp), env=env)
    try:
        client = LocalizationClient(server.http_url)
        session = client.create_session("stereo-timings", calibration=drive.rig).session_id
        post = _RawFramePoster(server.http_url, session, frames)
        rows = []
        for f in frames:
            rows.append(post.send(f).timings_ms)
            time.sleep(0.1)
    finally:
        server.stop()
for key in sorted(set().union(*rows[5:])):
    print(processes, key, round(float(np.nanmedian([r.get(key, np.nan) for r in rows[5:]])), 1))
