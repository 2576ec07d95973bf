"""``sbev demo`` (what ``make demo`` runs) end to end on the tiny map: two clients, the table, and a
clean shutdown on Ctrl-C."""

import json
import signal
import subprocess
import sys
import time


def demo_cmd(tiny_bundle, tmp_path, *extra):
    return [sys.executable, "-m", "sbev.cli.main", "demo", "--map", str(tiny_bundle), "--frames", "12",
            "--http-port", "0", "--grpc-port", "0", "--cache", str(tmp_path / "cache"), "--out",
            str(tmp_path / "out"), *extra]  # fmt: skip


def test_demo_drives_two_clients_and_prints_the_table(tiny_bundle, tmp_path):
    r = subprocess.run(demo_cmd(tiny_bundle, tmp_path, "--no-realtime"), capture_output=True, text=True, timeout=900)
    assert r.returncode == 0, r.stderr[-3000:]
    assert "live map: http://127.0.0.1:" in r.stdout
    assert "car (HTTP, fog)" in r.stdout and "robot (gRPC, rain)" in r.stdout and "node acc" in r.stdout
    summary = json.loads((tmp_path / "out" / "demo.json").read_text())
    assert summary["server_exit"] == 0 and not summary["errors"]
    for name in ("car (HTTP, fog)", "robot (gRPC, rain)"):
        c = summary["clients"][name]
        assert c["frames"] == 12 and c["latency_ms_p50"] > 0 and c["filtered_mae_m"] is not None


def _sigint_default() -> None:
    # a runner started in the background (`cmd &`, nohup) hands its children SIGINT ignored, and
    # Python keeps it so: then no Ctrl-C reaches the demo. A terminal's Ctrl-C is what is tested
    signal.signal(signal.SIGINT, signal.SIG_DFL)


def test_ctrl_c_stops_everything_cleanly(tiny_bundle, tmp_path):
    proc = subprocess.Popen(demo_cmd(tiny_bundle, tmp_path, "--keep-serving"), stdout=subprocess.PIPE,
                            stderr=subprocess.STDOUT, text=True, preexec_fn=_sigint_default)  # fmt: skip
    lines = []
    deadline = time.monotonic() + 600
    for line in proc.stdout:
        lines.append(line)
        if "live map:" in line or time.monotonic() > deadline:
            break
    time.sleep(2.0)  # the clients are driving
    proc.send_signal(signal.SIGINT)
    rest, _ = proc.communicate(timeout=60)
    out = "".join(lines) + rest
    assert proc.returncode == 0, out[-3000:]
    assert "Ctrl-C: stopping" in out and "server stopped (exit 0)" in out


def test_the_demo_segmenter_drives_see_neither_a_client_weather_nor_its_stretch():
    from sbev.cli.demo import _map_drive_config, _segmenter_drive_configs, demo_clients
    from sbev.sim.rigs import sim_rig

    clients = [c.sim for c in demo_clients(300)]
    seg = _segmenter_drive_configs()
    assert {c.rig for c in seg} == {c.rig for c in clients} - {_map_drive_config(1000.0).rig}  # the other cameras
    for s in seg:
        assert s.weather == _map_drive_config(1000.0).weather and s.weather not in {c.weather for c in clients}
        for c in clients:
            top = sim_rig(c.rig, c.resolution).max_speed_mps
            if c.rig == s.rig and top is not None:  # each drive's stretch of route at its top speed
                client_m = (c.start_m, c.start_m + c.frames / c.fps * top)
                seg_m = (s.start_m, s.start_m + s.frames / s.fps * top)
                assert seg_m[0] > client_m[1] or seg_m[1] < client_m[0]
