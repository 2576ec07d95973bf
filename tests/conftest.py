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


@pytest.fixture(scope="session")
def tiny_drive(tmp_path_factory) -> Path:
    """150 m of the synthetic world on KITTI 00 (clone weather): the mapping drive of the tests."""
    from sbev.sim.run import simulate
    from sbev.sim.scene import SimConfig

    root = tmp_path_factory.mktemp("map")
    return simulate(
        SimConfig(route="kitti00", seed=7, vehicle="V1", length_m=150.0),
        root / "Scene00" / "clone",
        workers=2,
        progress=False,
    )


@pytest.fixture(scope="session")
def tiny_bundle(tiny_drive, tmp_path_factory) -> Path:
    """A bundle of the ``tiny`` preset built on :func:`tiny_drive` (about a minute on two cores)."""
    from models.build import main
    from models.config import resolve

    out = tmp_path_factory.mktemp("bundle") / "tiny.tar.gz"
    main(resolve("tiny"), [tiny_drive], out, progress=False)
    return out


@pytest.fixture(scope="session")
def tiny_sbevs(tiny_drive, tiny_bundle) -> np.ndarray:
    """The first 40 frames of the mapping drive as S-BEVs in the bundle's spec, made the way a
    client makes them (INS dead reckoning, the bundle's segmenter and stereo settings)."""
    from client.local_sbev import LocalSbev
    from sbev.datasets import open_drive

    drive = open_drive(tiny_drive)
    return LocalSbev(tiny_bundle, drive.rig).drive_frames(drive, 40)


@pytest.fixture(scope="session")
def redis_url(tmp_path_factory):
    from tests.servers import redis_server

    url, proc = redis_server(tmp_path_factory.mktemp("redis"))
    yield url
    if proc is not None:
        proc.terminate()
        proc.wait(10)


@pytest.fixture(scope="module")
def server(tiny_bundle, tmp_path_factory):
    """One real server (memory sessions) with API keys and admin on; generous rate limits."""
    from tests.servers import ADMIN_TOKEN, API_KEYS, start_server

    srv = start_server(
        tiny_bundle,
        tmp_path_factory.mktemp("server"),
        env={
            "SBEV_API_KEYS": ",".join(API_KEYS),
            "SBEV_ADMIN_TOKEN": ADMIN_TOKEN,
            "SBEV_MAX_FPS": "1000",
            "SBEV_MAX_BODY_BYTES": str(4 << 20),
        },
        args=("--admin",),
    )
    yield srv
    assert srv.stop() == 0, srv.log.read_text()[-3000:]
