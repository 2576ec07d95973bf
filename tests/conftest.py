"""Factories shared by the tests: tiny rigs, random poses, tiny drives written to disk."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from sbev.camera import CameraMount, StereoRig
from sbev.datasets.sensors import GnssFixes, InsVelocities
from sbev.datasets.vkitti2 import VKITTI2_COLORS, VKitti2Writer
from sbev.labels import SBEV_CLASSES
from sbev.scenes import PlanarStreet

SHARED = Path(__file__).resolve().parents[1].parent / "shared"
KITTI00 = SHARED / "data" / "kitti00"


def tiny_rig(width: int = 320, height: int = 96, fx: float = 180.0) -> StereoRig:
    """A KITTI-shaped rig at about a quarter of KITTI's resolution."""
    return StereoRig(
        width_px=width,
        height_px=height,
        fx_px=fx,
        fy_px=fx,
        cx_px=width / 2 - 0.5,
        cy_px=height / 2 - 0.5,
        baseline_m=0.54,
        mount=CameraMount(height_m=1.65),
    )


def random_poses(rng: np.random.Generator, n: int, scale: float = 100.0) -> np.ndarray:
    return np.stack(
        [rng.uniform(-scale, scale, n), rng.uniform(-scale, scale, n), rng.uniform(-np.pi, np.pi, n)], axis=1
    )


# Map S-BEV ids of the analytic street onto vKITTI2 categories so the writer can colour them.
_SBEV_TO_VKITTI = {
    "road": "Road",
    "lane_marking": "LaneMarking",
    "sidewalk": "Sidewalk",
    "terrain": "Terrain",
    "building": "Building",
    "empty": "Sky",
}
SYNTH_COLORS = VKITTI2_COLORS + [("LaneMarking", (255, 255, 255)), ("Sidewalk", (244, 35, 232))]


def class_rgb_of(ids: np.ndarray) -> np.ndarray:
    colours = dict(SYNTH_COLORS)
    out = np.zeros(ids.shape + (3,), dtype=np.uint8)
    for sbev_name, cat in _SBEV_TO_VKITTI.items():
        out[ids == SBEV_CLASSES.id_of(sbev_name)] = colours[cat]
    return out


def write_street_drive(out: Path, frames: int = 6, step_m: float = 1.0, rig: StereoRig | None = None) -> Path:
    """A straight drive down the analytic street, in the vKITTI2 layout, with sensors."""
    rig = rig or tiny_rig()
    street = PlanarStreet()
    poses = np.stack([np.arange(frames) * step_m, np.zeros(frames), np.zeros(frames)], axis=1)
    times = np.arange(frames) * 0.1
    with VKitti2Writer(out, rig, SYNTH_COLORS) as writer:
        for k in range(frames):
            left, right, depth, ids = street.render_stereo(rig, x_offset_m=poses[k, 0])
            _, _, right_depth = street.render_view(rig, poses[k, 0], camera_shift_right_m=rig.baseline_m)
            cls = class_rgb_of(ids)
            writer.write_frame(k, poses[k], left, right, depth_m=(depth, depth), class_rgb=(cls, cls))
        gnss = GnssFixes(np.arange(frames), times, poses[:, :2] + 0.5, np.full(frames, 2.0))
        ins = InsVelocities(np.arange(frames), times, np.full(frames, step_m / 0.1), np.zeros(frames))
        writer.finish(times, gnss, ins)
    return out


@pytest.fixture
def street_drive(tmp_path: Path) -> Path:
    return write_street_drive(tmp_path / "Scene01" / "clone")
