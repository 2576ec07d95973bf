"""``sbev-client replay`` and ``sbev bev --map`` against a real server: what is served equals what
``sbev localize`` computes offline, over HTTP and gRPC, with S-BEVs made on either side."""

import json
import subprocess
import sys
from pathlib import Path

import cv2
import numpy as np

from tests.servers import API_KEYS
from tests.test_cli import sbev

CLIENT = Path(sys.executable).parent / "sbev-client"


def replay(*args):
    r = subprocess.run([str(CLIENT), "replay", *map(str, args)], capture_output=True, text=True, timeout=600)
    assert r.returncode == 0, r.stderr[-3000:]
    return r


def test_replays_over_both_protocols_match_offline_localize(server, tiny_drive, tiny_bundle, tmp_path):
    offline = tmp_path / "offline.tum"
    sbev("localize", tiny_bundle, tiny_drive, "--out", offline)
    ref = np.loadtxt(offline)[:30]
    key = ("--api-key", API_KEYS[0], "--frames", 30)
    replay(tiny_drive, "--http", server.http_url, "--out", tmp_path / "http.tum", "--json", tmp_path / "s.json", *key)
    replay(tiny_drive, "--grpc", server.grpc_target, "--out", tmp_path / "grpc.tum", *key)
    replay(
        tiny_drive,
        "--grpc",
        server.grpc_target,
        "--sbev-on-client",
        "--map",
        tiny_bundle,
        "--out",
        tmp_path / "local.tum",
        *key,
    )
    for name in ("http", "grpc", "local"):
        got = np.loadtxt(tmp_path / f"{name}.tum")
        np.testing.assert_allclose(got, ref, atol=2e-4, err_msg=name)
    summary = json.loads((tmp_path / "s.json").read_text())
    assert summary["frames"] == 30 and summary["node_accuracy"] > 0.9 and summary["filtered_mae_m"] < 3.0


def test_replay_needs_one_target_and_a_map_for_client_sbevs(tiny_drive, tmp_path):
    r = subprocess.run([str(CLIENT), "replay", str(tiny_drive)], capture_output=True, text=True)
    assert r.returncode == 1 and "exactly one of --http" in r.stderr
    r = subprocess.run(
        [str(CLIENT), "replay", str(tiny_drive), "--http", "http://127.0.0.1:9", "--sbev-on-client"],
        capture_output=True,
        text=True,
    )
    assert r.returncode == 1 and "--map" in r.stderr
    r = subprocess.run(
        [str(CLIENT), "replay", str(tiny_drive), "--http", "http://127.0.0.1:9"], capture_output=True, text=True
    )
    assert r.returncode == 1 and "unreachable" in r.stderr and r.stderr.strip().count("\n") == 0


def test_bev_in_a_bundles_spec_is_what_a_client_sends(tiny_drive, tiny_bundle, tiny_sbevs, tmp_path):
    out = tmp_path / "bev"
    sbev("bev", tiny_drive, "--map", tiny_bundle, "--out", out)
    meta = json.loads((out / "sbev.json").read_text())
    assert meta["spec"]["size_px"] == tiny_sbevs.shape[1] and meta["odometry"] == "ins"
    for i in (0, 7, 39):
        r = cv2.imread(str(out / f"sbev_{i:05d}.png"), cv2.IMREAD_UNCHANGED)
        np.testing.assert_array_equal(r, tiny_sbevs[i])


def test_the_service_benchmark_sends_a_drive_as_its_vehicle_does(tiny_drive, tiny_sbevs):
    from client.bench import _frames
    from sbev.datasets import open_drive

    drive = open_drive(tiny_drive)
    _, _, fixes = drive.sensor_rows()
    frames, looped = _frames(drive, 30, tiny_sbevs)
    assert not looped and len(frames) == 30
    t = np.array([f.timestamp_s for f in frames])
    assert np.allclose(t, drive.timestamps_s[:30] - drive.timestamps_s[0])  # consecutive, from the start
    with_fix = [i for i, f in enumerate(frames) if f.gnss_xy_m is not None]
    assert with_fix == sorted(k for k in fixes if k < 30) and with_fix  # the drive's GNSS goes along
    assert np.allclose(frames[with_fix[0]].gnss_xy_m, fixes[with_fix[0]][0])
    # a drive shorter than the run loops: time runs on, the flag says the vehicle jumped back
    frames, looped = _frames(drive, 50, tiny_sbevs)
    t = np.array([f.timestamp_s for f in frames])
    assert looped and np.all(np.diff(t) > 0)
    assert all(f.gnss_xy_m is None for f in frames[40:])  # no fixes of the place it left


def test_the_service_benchmark_counts_the_frames_a_tracked_session_registers_directly(
    tiny_drive, tiny_bundle, tiny_sbevs, tmp_path
):
    from tqdm import tqdm

    from client.bench import _frames, _scenario
    from sbev.datasets import open_drive
    from tests.servers import start_server

    frames, _ = _frames(open_drive(tiny_drive), 25, tiny_sbevs)
    srv = start_server(tiny_bundle, tmp_path, env={"SBEV_MAX_FPS": "1000", "SBEV_TRACK_PROCESSES": "1"})
    try:
        with tqdm(disable=True) as bar:
            rows = [_scenario(srv.http_url, srv.grpc_target, p, 2, frames, None, bar, None) for p in ("http", "grpc")]
    finally:
        assert srv.stop() == 0, srv.log.read_text()[-3000:]
    for row in rows:
        assert row["errors"] == [] and row["frames"] == 2 * 24  # the first frame of each is the warm-up
        assert row["accepted_share"] > 0.5  # a drive of the map's world, tracked
        # the first frames relocalize, the rest follow the filter's prediction
        assert 0.5 < row["direct_share"] < 1.0, row


def test_a_drive_s_first_frames_are_the_s_bevs_its_client_makes_in_turn(tiny_drive, tiny_bundle):
    from client.local_sbev import LocalSbev
    from sbev.datasets import open_drive

    drive = open_drive(tiny_drive)
    speed, yaw, _ = drive.sensor_rows()
    one_by_one = LocalSbev(tiny_bundle, drive.rig)
    expected = [
        one_by_one.frame(float(drive.timestamps_s[i]), speed[i], yaw[i], drive.left_rgb(i), drive.right_rgb(i))
        for i in range(4)
    ]
    np.testing.assert_array_equal(LocalSbev(tiny_bundle, drive.rig).drive_frames(drive, 4), np.stack(expected))
