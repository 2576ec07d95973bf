"""S-BEVs computed on the client, in a map bundle's spec: send a small PNG instead of two images."""

from __future__ import annotations

from pathlib import Path

import numpy as np
from tqdm import tqdm

from client.results import ClientError
from sbev.bev import OnlineSbev
from sbev.bundle import load_bundle
from sbev.camera import StereoRig
from sbev.pipeline import FramePipeline


class LocalSbev:
    """Stereo pair + INS velocities -> the accumulated S-BEV the server would have made."""

    def __init__(self, bundle_path: Path, rig: StereoRig):
        bundle = load_bundle(bundle_path)
        segmenter = bundle.segmenter()
        if segmenter is None:
            raise ClientError("local", "no_segmenter", f"{bundle_path}: the map has no segmenter to run on the client")
        m = bundle.manifest
        self.spec = m.bev_spec
        self.pipeline = FramePipeline(rig, self.spec, segmenter, m.stereo_config("query"))  # what the server would use
        self.online = OnlineSbev(self.spec)

    def frame(self, t_s: float, speed_mps: float, yaw_rate_radps: float, left, right) -> np.ndarray:
        self.online.advance(t_s, speed_mps, yaw_rate_radps)
        return self.online.push(self.pipeline.points(left, right))

    def drive_frames(self, drive, n: int, progress: bool = False) -> np.ndarray:
        """(n, S, S): the S-BEVs of a drive's first ``n`` frames (fewer if it is shorter), with its
        INS velocities, as its vehicle's client makes them one after the other."""
        speed, yaw, _ = drive.sensor_rows()
        frames = range(min(len(drive), n))
        if progress:
            frames = tqdm(frames, desc="client S-BEVs", unit="frame")
        ts = drive.timestamps_s
        return np.stack(
            [self.frame(float(ts[i]), speed[i], yaw[i], drive.left_rgb(i), drive.right_rgb(i)) for i in frames]
        )
