"""Sessions in a real Redis: compare-and-set, expiry, two server processes sharing the fleet, a
replica restart, and concurrent frames of one session with no lost update."""

import time
from concurrent.futures import ThreadPoolExecutor

import httpx
import numpy as np
import pytest

from client import LocalizationClient
from client.results import ClientError, Frame
from sbev.datasets import open_drive
from service.errors import TooMany
from service.sessions import MemoryStore, RedisStore, SessionState
from tests.servers import free_port, start_server


def state(sid="s1"):
    return SessionState(sid, "v", None, None, 0.0, 1, "m", filter_bytes=b"f", sbev_bytes=b"a")


@pytest.mark.parametrize("kind", ["memory", "redis"])
def test_stores_compare_and_set_and_expire(kind, redis_url):
    store = MemoryStore(2, 0.5) if kind == "memory" else RedisStore(redis_url, 2, 0.5, prefix=f"t{time.time_ns()}")
    store.create(state("a"))
    got, ver = store.get("a")
    assert got == state("a") and ver == 1
    got.frames = 1
    assert store.put(got, ver) and not store.put(got, ver)  # a second writer of version 1 loses
    assert store.get("a")[0].frames == 1 and store.get("a")[1] == 2
    store.create(state("b"))
    with pytest.raises(TooMany):
        store.create(state("c"))
    assert sorted(store.ids()) == ["a", "b"] and store.count() == 2
    time.sleep(0.7)
    assert store.get("a") is None and store.count() == 0  # idle sessions expire
    store.create(state("c"))
    assert store.delete("c") and not store.delete("c")
    store.close()


@pytest.fixture(scope="module")
def replicas(tiny_bundle, redis_url, tmp_path_factory):
    root = tmp_path_factory.mktemp("replicas")
    env = {"SBEV_SESSIONS": redis_url, "SBEV_MAX_FPS": "1000"}
    a = start_server(tiny_bundle, root / "a", env=env, args=("--no-grpc",))
    b = start_server(tiny_bundle, root / "b", env=env, args=("--no-grpc",))
    servers = [a, b]  # a test may replace one (a restart)
    yield servers, env, root
    for srv in servers:
        srv.stop()


def _frames(tiny_drive, tiny_sbevs, n=20):
    drive = open_drive(tiny_drive)
    speed, yaw, fixes = drive.sensor_rows()
    out = []
    for i in range(n):
        fix = fixes.get(i)
        gnss = dict(gnss_xy_m=tuple(fix[0]), gnss_sigma_m=fix[1]) if fix else {}
        out.append(Frame(float(drive.timestamps_s[i]), float(speed[i]), float(yaw[i]), sbev=tiny_sbevs[i], **gnss))
    return out


def test_two_replicas_alternating_give_the_poses_of_one(replicas, tiny_drive, tiny_sbevs):
    (a, b), _, _ = replicas
    frames = _frames(tiny_drive, tiny_sbevs)
    with LocalizationClient(a.http_url) as ca, LocalizationClient(b.http_url) as cb:
        one = ca.create_session("solo")
        ref = np.array([ca.send_frame(one.session_id, f).pose_map for f in frames])
        two = cb.create_session("shared")
        got = np.array([(ca, cb)[i % 2].send_frame(two.session_id, f).pose_map for i, f in enumerate(frames)])
        np.testing.assert_array_equal(got, ref)
        assert ca.session(two.session_id)["frames"] == len(frames)


def test_a_restarted_replica_loses_no_session(replicas, tiny_drive, tiny_sbevs, tiny_bundle):
    (a, b), env, root = replicas
    frames = _frames(tiny_drive, tiny_sbevs, 12)
    with LocalizationClient(b.http_url) as cb:
        s = cb.create_session("survivor")
        for f in frames[:6]:
            cb.send_frame(s.session_id, f)
    assert b.stop() == 0
    replicas[0][1] = b2 = start_server(tiny_bundle, root / "b2", env=env, args=("--no-grpc",))
    with LocalizationClient(b2.http_url) as cb2:
        assert cb2.session(s.session_id)["frames"] == 6
        for f in frames[6:]:
            est = cb2.send_frame(s.session_id, f)
        assert cb2.session(s.session_id)["frames"] == 12 and est.pose_map is not None


def test_concurrent_frames_of_one_session_lose_no_update(replicas):
    (a, b), _, _ = replicas
    with LocalizationClient(a.http_url) as ca:
        sid = ca.create_session("busy").session_id
    urls = [a.http_url, b.http_url]

    def post(k):  # odometry-only frames, all at once, over both replicas
        with httpx.Client(base_url=urls[k % 2], timeout=60) as c:
            r = c.post(f"/v1/sessions/{sid}/frames", data={"meta": f'{{"timestamp_s": {100 + k}, "speed_mps": 1}}'})
            return r.status_code

    with ThreadPoolExecutor(16) as pool:
        codes = list(pool.map(post, range(48)))
    assert set(codes) <= {200, 409}, codes  # 409: a frame older than one applied before it
    with LocalizationClient(b.http_url) as cb:
        assert cb.session(sid)["frames"] == codes.count(200)  # every accepted frame counted once


def test_an_unreachable_store_is_not_ready(tiny_bundle, tmp_path):
    srv = start_server(
        tiny_bundle, tmp_path, env={"SBEV_SESSIONS": f"redis://127.0.0.1:{free_port()}/0"}, args=("--no-grpc",)
    )
    try:
        r = httpx.get(f"{srv.http_url}/readyz", timeout=30)
        assert r.status_code == 503 and r.json()["error"]["code"] == "not_ready"
        with LocalizationClient(srv.http_url) as c, pytest.raises(ClientError) as err:
            c.create_session("x")
        assert err.value.status == 503 and "unreachable" in err.value.message
    finally:
        assert srv.stop() == 0
