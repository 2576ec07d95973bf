"""The HTTP API against a real uvicorn server: sessions, frames, the stateless localize, auth,
limits, and every kind of bad input refused with a JSON error and the session unchanged."""

import json
import socket
import struct
import zlib
from urllib.parse import urlparse

import httpx
import numpy as np
import pytest

from client import LocalizationClient
from client.results import AuthError, Frame, NotFoundError, RateLimited
from sbev.datasets import open_drive
from sbev.io import png_bytes
from tests.servers import API_KEYS, start_server


@pytest.fixture
def http(server):
    with httpx.Client(base_url=server.http_url, headers={"X-API-Key": API_KEYS[0]}, timeout=30) as c:
        yield c


def meta(t, **kw):
    return {"meta": json.dumps({"timestamp_s": t, "speed_mps": 5.0, "yaw_rate_radps": 0.0, **kw})}


def sbev_file(raster):
    return {"sbev": ("s.png", png_bytes(raster), "image/png")}


def new_session(http, **body):
    r = http.post("/v1/sessions", json={"vehicle_id": "car-1", **body})
    assert r.status_code == 201, r.text
    return r.json()["session_id"]


def assert_error(r, status, code, fragment):
    assert r.status_code == status, r.text
    err = r.json()["error"]
    assert err["code"] == code and fragment in err["message"], err


def test_health_ready_metrics_and_docs(server, http):
    assert http.get("/healthz").json() == {"status": "ok"}
    assert http.get("/readyz").json()["map_version"] == 1
    assert "/v1/sessions/{session_id}/frames" in http.get("/openapi.json").json()["paths"]
    assert http.get("/docs").status_code == 200
    sid = new_session(http)
    http.post(f"/v1/sessions/{sid}/frames", data=meta(1.0))
    text = http.get("/metrics").text
    assert "sbev_live_sessions" in text and "sbev_active_map_version 1.0" in text
    assert 'sbev_request_seconds_count{protocol="http",route="/v1/sessions/{session_id}/frames"}' in text


def test_session_localizes_sbev_frames_on_the_route(http, tiny_sbevs, tiny_drive):
    drive = open_drive(tiny_drive)
    speed, yaw, _ = drive.sensor_rows()
    sid = new_session(http)
    answers = []
    for i in range(20):
        m = {"timestamp_s": float(drive.timestamps_s[i]), "speed_mps": speed[i], "yaw_rate_radps": yaw[i]}
        r = http.post(f"/v1/sessions/{sid}/frames", data={"meta": json.dumps(m)}, files=sbev_file(tiny_sbevs[i]))
        assert r.status_code == 200, r.text
        answers.append(r.json())
    last = answers[-1]
    assert set(last) >= {"pose", "covariance", "node", "measurement", "gated", "map_version", "timings_ms"}
    assert last["map_version"] == 1 and np.array(last["covariance"]).shape == (3, 3)
    assert {"decode", "encode", "match_regress", "total"} <= set(last["timings_ms"])
    assert last["timings_ms"]["track_queue"] >= 0.0  # the step ran in a tracking worker process (the default)
    meas = [a["measurement"] for a in answers]
    assert meas[-1]["direct"]  # a confident session registers straight from its prediction ...
    assert all((m["distance"] is None) == m["direct"] for m in meas)  # ... not retrieved, so no distance
    est = np.array([[a["pose"]["x"], a["pose"]["y"]] for a in answers])
    err = np.linalg.norm(est - drive.poses_map[:20, :2], axis=1)
    assert np.median(err) < 3.0, err  # the filter follows the mapped drive
    s = http.get(f"/v1/sessions/{sid}").json()
    assert s["frames"] == 20 and s["last_timestamp_s"] == pytest.approx(drive.timestamps_s[19])
    assert http.delete(f"/v1/sessions/{sid}").status_code == 204
    assert_error(http.get(f"/v1/sessions/{sid}"), 404, "not_found", "unknown session")


def test_stereo_frames_and_the_python_client(server, tiny_drive):
    drive = open_drive(tiny_drive)
    speed, yaw, fixes = drive.sensor_rows()
    with LocalizationClient(server.http_url, api_key=API_KEYS[1]) as c:
        s = c.create_session("car-2", calibration=drive.rig)
        for i in range(6):
            est = c.send_frame(
                s.session_id,
                Frame(float(drive.timestamps_s[i]), speed[i], yaw[i], left=drive.left_rgb(i), right=drive.right_rgb(i)),
            )
        assert est.measurement is not None and est.pose_map is not None
        assert {"stereo", "segment", "project", "accumulate"} <= set(est.timings_ms)
        assert np.linalg.norm(est.pose_map[:2] - drive.poses_map[5, :2]) < 5.0
        once = c.localize(left=drive.left_rgb(5), right=drive.right_rgb(5), calibration=drive.rig)
        assert once.session_id is None and once.node is not None and once.map_version == 1
        c.close_session(s.session_id)
        with pytest.raises(NotFoundError):
            c.close_session(s.session_id)


def test_stateless_localize_of_an_sbev(http, tiny_sbevs):
    r = http.post("/v1/localize", files=sbev_file(tiny_sbevs[10]))
    assert r.status_code == 200, r.text
    body = r.json()
    assert body["node"] == body["measurement"]["node"] and body["session_id"] is None


def test_a_blank_sbev_is_refused_alone_and_left_out_of_a_session(http, tiny_sbevs):
    # a covered or black camera: no cell filled. It was matched to a node all the same, and a
    # session sent nothing but blank ones had its filter started from them.
    blank = np.zeros_like(tiny_sbevs[0])
    assert_error(http.post("/v1/localize", files=sbev_file(blank)), 422, "invalid_input", "cells filled")
    sid = new_session(http)
    for t in (1.0, 1.1, 1.2):
        r = http.post(f"/v1/sessions/{sid}/frames", data=meta(t, speed_mps=0.0), files=sbev_file(blank))
        assert r.status_code == 200, r.text
        assert r.json()["measurement"] is None and r.json()["pose"] is None  # odometry alone: nothing to start from
    r = http.post(f"/v1/sessions/{sid}/frames", data=meta(1.3, speed_mps=0.0), files=sbev_file(tiny_sbevs[10]))
    assert r.status_code == 200 and r.json()["measurement"] is not None  # the camera back: measured again


def test_initial_pose_and_gnss_start_the_filter(http):
    sid = new_session(http, initial_pose={"pose": {"x": 1.0, "y": 2.0, "theta": 0.5}, "sigma_xy_m": 1.0})
    s = http.get(f"/v1/sessions/{sid}").json()
    assert s["pose"] == {"x": 1.0, "y": 2.0, "theta": 0.5} and s["covariance"][0][0] == pytest.approx(1.0)
    sid = new_session(http, initial_gnss={"x_m": 5.0, "y_m": 6.0, "sigma_m": 3.0})
    assert http.get(f"/v1/sessions/{sid}").json()["pose"]["x"] == 5.0


def test_api_keys_are_required_and_sessions_belong_to_theirs(server, http):
    with httpx.Client(base_url=server.http_url, timeout=30) as anon:
        assert_error(anon.post("/v1/sessions", json={"vehicle_id": "x"}), 401, "unauthorized", "API key")
        r = anon.post("/v1/sessions", json={"vehicle_id": "x"}, headers={"X-API-Key": "wrong"})
        assert_error(r, 401, "unauthorized", "API key")
    sid = new_session(http)  # made with key-a
    other = {"X-API-Key": API_KEYS[1]}
    assert_error(http.get(f"/v1/sessions/{sid}", headers=other), 404, "not_found", "unknown session")
    r = http.post(f"/v1/sessions/{sid}/frames", data=meta(1.0), headers=other)
    assert_error(r, 404, "not_found", "unknown session")
    assert http.get(f"/v1/sessions/{sid}").json()["frames"] == 0
    assert len(sid) >= 32  # 192 random bits, url-safe


def _png_header_claiming(width, height):
    """A PNG whose header claims a huge image (a decompression bomb's first bytes)."""
    ihdr = struct.pack(">IIBBBBB", width, height, 8, 0, 0, 0, 0)
    chunk = struct.pack(">I", 13) + b"IHDR" + ihdr + struct.pack(">I", zlib.crc32(b"IHDR" + ihdr))
    return b"\x89PNG\r\n\x1a\n" + chunk


def test_bad_frames_are_refused_and_change_nothing(http, tiny_sbevs):
    sid = new_session(http)
    url = f"/v1/sessions/{sid}/frames"
    assert http.post(url, data=meta(10.0), files=sbev_file(tiny_sbevs[0])).status_code == 200
    before = http.get(f"/v1/sessions/{sid}").json()
    n = tiny_sbevs.shape[1]
    cases = [
        (dict(json={"meta": {}}), 415, "unsupported_media_type", "multipart/form-data"),
        (dict(files={"sbev": ("s.png", b"hi", "image/png")}, data=meta(11.0)), 415, "unsupported_media_type", "PNG"),
        (
            dict(files={"sbev": ("s.png", b"\x89PNG\r\n\x1a\n" + b"\0" * 40, "image/png")}, data=meta(11.0)),
            422,
            "invalid_input",
            "sbev: corrupt",
        ),
        (dict(files=sbev_file(np.zeros((n + 1, n), np.uint8)), data=meta(11.0)), 422, "invalid_input", f"{n}x{n}"),
        (dict(files=sbev_file(np.full((n, n), 200, np.uint8)), data=meta(11.0)), 422, "invalid_input", "class id 200"),
        (dict(files=sbev_file(np.zeros((n, n, 3), np.uint8)), data=meta(11.0)), 422, "invalid_input", "single-channel"),
        (
            dict(files={"sbev": ("s.png", _png_header_claiming(100000, 100000), "image/png")}, data=meta(11.0)),
            413,
            "payload_too_large",
            "100000x100000",
        ),
        (dict(files=sbev_file(tiny_sbevs[1]), data={"meta": '{"timestamp_s": NaN}'}), 422, "invalid_input", "meta"),
        (dict(files=sbev_file(tiny_sbevs[1]), data={"meta": "not json"}), 422, "invalid_input", "meta"),
        (dict(files=sbev_file(tiny_sbevs[1]), data={"meta": '{"timestamp_s": 11, "x": 1}'}), 422, "invalid_input", "x"),
        (dict(files=sbev_file(tiny_sbevs[1])), 422, "invalid_input", "meta: required"),
        (dict(files=sbev_file(tiny_sbevs[1]), data=meta(9.0)), 409, "conflict", "goes back"),
        (
            dict(files={"left": ("l.png", png_bytes(tiny_sbevs[1]), "image/png")}, data=meta(11.0)),
            422,
            "invalid_input",
            "both left and right",
        ),
        (
            dict(files={"left": ("l.png", b"x", "image/png"), "right": ("r.png", b"x", "image/png")}, data=meta(11.0)),
            422,
            "invalid_input",
            "no stereo calibration",
        ),
        (
            dict(files={**sbev_file(tiny_sbevs[1]), "other": ("o", b"x", "text/plain")}, data=meta(11.0)),
            400,
            "bad_request",
            "unknown form fields",
        ),
    ]
    for kwargs, status, code, fragment in cases:
        assert_error(http.post(url, **kwargs), status, code, fragment)
    assert http.get(f"/v1/sessions/{sid}").json() == before
    assert_error(
        http.post("/v1/sessions/nope/frames", data=meta(1.0), files=sbev_file(tiny_sbevs[0])),
        404,
        "not_found",
        "unknown session",
    )
    r = http.post("/v1/sessions", json={"vehicle_id": "bad id with spaces"})
    assert_error(r, 422, "invalid_input", "vehicle_id")
    rig = {"width_px": 100000, "height_px": 100000, "fx_px": 1, "fy_px": 1, "cx_px": 0, "cy_px": 0, "baseline_m": 1}
    assert_error(http.post("/v1/sessions", json={"vehicle_id": "a", "calibration": rig}), 422, "invalid_input", "limit")


def test_a_body_over_the_limit_is_refused_before_it_is_read(server):
    u = urlparse(server.http_url)
    with socket.create_connection((u.hostname, u.port), timeout=10) as s:
        s.sendall(
            b"POST /v1/localize HTTP/1.1\r\nHost: x\r\nX-API-Key: key-a\r\n"
            b"Content-Type: multipart/form-data; boundary=b\r\nContent-Length: 1000000000\r\n\r\n"
        )
        answer = b""  # answered with no body sent at all
        while b"payload_too_large" not in answer and (chunk := s.recv(65536)):
            answer += chunk
    assert answer.startswith(b"HTTP/1.1 413") and b"payload_too_large" in answer
    with httpx.Client(base_url=server.http_url, headers={"X-API-Key": "key-a"}, timeout=30) as c:

        def chunks():  # no Content-Length: cut off while streaming
            yield b'--b\r\nContent-Disposition: form-data; name="sbev"; filename="s.png"\r\n\r\n'
            for _ in range(10):
                yield b"x" * (1 << 20)

        r = c.post("/v1/localize", content=chunks(), headers={"Content-Type": "multipart/form-data; boundary=b"})
        assert_error(r, 413, "payload_too_large", "limit")


def test_session_and_rate_limits(tiny_bundle, tiny_sbevs, tmp_path):
    srv = start_server(tiny_bundle, tmp_path, env={"SBEV_MAX_SESSIONS": "2", "SBEV_MAX_FPS": "5"}, args=("--no-grpc",))
    try:
        with LocalizationClient(srv.http_url) as c:
            a = c.create_session("a")
            c.create_session("b")
            with pytest.raises(RateLimited, match="live sessions"):
                c.create_session("c")
            codes = []
            for i in range(12):
                try:
                    c.send_frame(a.session_id, Frame(float(i), sbev=tiny_sbevs[i]))
                    codes.append(200)
                except RateLimited:
                    codes.append(429)
            assert codes[:5] == [200] * 5 and 429 in codes
            assert c.session(a.session_id)["frames"] == codes.count(200)  # refused frames left no trace
    finally:
        assert srv.stop() == 0


def test_admin_needs_its_token(server):
    with httpx.Client(base_url=server.http_url, timeout=30) as c:
        assert_error(c.get("/v1/admin/maps"), 401, "unauthorized", "Bearer")
        assert_error(c.get("/v1/admin/maps", headers={"Authorization": "Bearer nope"}), 401, "unauthorized", "Bearer")


def test_the_server_refuses_to_start_with_admin_and_no_token(tiny_bundle, tmp_path):
    from tests.test_cli import sbev

    r = sbev("serve", "--map", tiny_bundle, "--admin", "--map-store", tmp_path / "m", check=False)
    assert r.returncode == 1 and "SBEV_ADMIN_TOKEN" in r.stderr and r.stderr.strip().count("\n") == 0


def test_client_errors_are_typed(server):
    with LocalizationClient(server.http_url) as c:
        with pytest.raises(AuthError):
            c.create_session("x")
