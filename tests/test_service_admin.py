"""Map management through the admin API of a real server: upload, validate, activate, roll back,
delete; hostile archives refused with nothing changed; a map swap under live traffic drops nothing."""

import hashlib
import io
import json
import tarfile
import threading
import time
from pathlib import Path

import httpx
import pytest

from tests.servers import ADMIN_TOKEN, start_server

AUTH = {"Authorization": f"Bearer {ADMIN_TOKEN}"}
GZIP = {"Content-Type": "application/gzip"}


@pytest.fixture(scope="module")
def admin_server(tiny_bundle, tmp_path_factory):
    srv = start_server(
        tiny_bundle,
        tmp_path_factory.mktemp("admin"),
        env={"SBEV_ADMIN_TOKEN": ADMIN_TOKEN, "SBEV_MAX_FPS": "1000", "SBEV_MAX_BUNDLE_BYTES": str(64 << 20)},
        args=("--admin", "--no-grpc"),
    )
    yield srv
    assert srv.stop() == 0


@pytest.fixture
def admin(admin_server):
    with httpx.Client(base_url=admin_server.http_url, headers=AUTH, timeout=120) as c:
        yield c


def members(bundle):
    with tarfile.open(bundle) as tar:
        return {m.name: tar.extractfile(m).read() for m in tar.getmembers()}


def pack(files: dict[str, bytes], extra=()) -> bytes:
    buf = io.BytesIO()
    with tarfile.open(fileobj=buf, mode="w:gz") as tar:
        for name, data in files.items():
            info = tarfile.TarInfo(name)
            info.size = len(data)
            tar.addfile(info, io.BytesIO(data))
        for info in extra:
            tar.addfile(info)
    return buf.getvalue()


def with_sha(files, name, data):
    files = {**files, name: data}
    manifest = json.loads(files["manifest.json"])
    manifest["files"][name] = hashlib.sha256(data).hexdigest()
    files["manifest.json"] = json.dumps(manifest).encode()
    return files


def active_version(c):
    return next(v["version"] for v in c.get("/v1/admin/maps").json() if v["active"])


def test_upload_activate_rollback_delete(admin, tiny_bundle):
    before = admin.get("/v1/admin/maps").json()
    assert [v["active"] for v in before] == [True]
    r = admin.post("/v1/admin/maps", content=tiny_bundle.read_bytes(), headers=GZIP)
    assert r.status_code == 201, r.text
    new = r.json()["version"]
    assert new == before[-1]["version"] + 1 and not r.json()["active"]
    assert admin.post(f"/v1/admin/maps/{new}/activate").json()["active"]
    assert admin.get("/readyz").json()["map_version"] == new
    assert admin.post("/v1/admin/maps/rollback").json()["version"] == before[0]["version"]
    r = admin.delete(f"/v1/admin/maps/{before[0]['version']}")
    assert r.status_code == 409 and "active" in r.json()["error"]["message"]
    assert admin.delete(f"/v1/admin/maps/{new}").status_code == 204
    assert admin.get("/v1/admin/maps").json() == before
    assert admin.post("/v1/admin/maps/999/activate").status_code == 404


def test_hostile_or_broken_bundles_change_nothing(admin, admin_server, tiny_bundle, tmp_path):
    import onnx

    good = members(tiny_bundle)
    before = admin.get("/v1/admin/maps").json()
    link = tarfile.TarInfo("encoder.onnx")
    link.type, link.linkname = tarfile.SYMTYPE, "/etc/passwd"
    dev = tarfile.TarInfo("dev")
    dev.type = tarfile.CHRTYPE
    model = onnx.load_from_string(good["regressor.onnx"])
    onnx.external_data_helper.convert_model_to_external_data(model, location="weights.bin", size_threshold=0)
    external = model.SerializeToString()  # initializers point at weights.bin, which is not shipped
    cases = {
        "dotdot": pack({**good, "../escape": b"x"}),
        "absolute": pack({**good, "/tmp/sbev-absolute-escape": b"x"}),
        "link": pack({k: v for k, v in good.items() if k != "encoder.onnx"}, [link]),
        "device": pack(good, [dev]),
        "many": pack({**good, **{f"f{i}": b"x" for i in range(70)}}),
        "external": pack(with_sha(good, "regressor.onnx", external)),
        "faiss": pack(with_sha(good, [k for k in good if k.endswith((".faiss", ".index"))][0], b"not faiss")),
        "sha": pack({**good, "encoder.onnx": good["encoder.onnx"][:-10] + b"0" * 10}),
        "junk": b"\x1f\x8b" + b"junk" * 100,
    }
    expect = {
        "dotdot": "not a plain file name",
        "absolute": "not a plain file name",
        "link": "not a regular file",
        "device": "not a regular file",
        "many": "members",
        "external": "external data",
        "faiss": "not a FAISS index",
        "sha": "sha256",
        "junk": "tar",
    }
    for name, body in cases.items():
        r = admin.post("/v1/admin/maps", content=body, headers=GZIP)
        assert r.status_code == 422, (name, r.text)
        assert expect[name] in r.json()["error"]["message"], (name, r.json())
        assert admin.get("/v1/admin/maps").json() == before, name
    r = admin.post("/v1/admin/maps", content=tiny_bundle.read_bytes(), headers={"Content-Type": "text/plain"})
    assert r.status_code == 415
    r = admin.post("/v1/admin/maps", content=b"x" * (65 << 20), headers=GZIP)
    assert r.status_code == 413 and r.json()["error"]["code"] == "payload_too_large"
    assert admin.get("/v1/admin/maps").json() == before
    store = admin_server.map_store
    assert not (store / "escape").exists() and not (store.parent / "escape").exists()
    assert not list((store / "incoming").iterdir())  # nothing half-written left behind
    assert not Path("/tmp/sbev-absolute-escape").exists()


def test_map_swaps_under_live_traffic_fail_no_request(admin, admin_server, tiny_bundle, tiny_sbevs):
    from sbev.io import png_bytes

    first = active_version(admin)
    stop = threading.Event()
    results: list[list[tuple[int, int | None]]] = [[] for _ in range(4)]

    def drive(k):
        with httpx.Client(base_url=admin_server.http_url, timeout=60) as c:
            sid = c.post("/v1/sessions", json={"vehicle_id": f"car-{k}"}).json()["session_id"]
            t = 0.0
            while not stop.is_set():
                t += 0.1
                i = int(t * 10) % len(tiny_sbevs)
                r = c.post(
                    f"/v1/sessions/{sid}/frames",
                    data={"meta": json.dumps({"timestamp_s": t, "speed_mps": 5.0})},
                    files={"sbev": ("s.png", png_bytes(tiny_sbevs[i]), "image/png")},
                )
                results[k].append((r.status_code, r.json().get("map_version")))

    threads = [threading.Thread(target=drive, args=(k,)) for k in range(4)]
    for th in threads:
        th.start()
    try:
        new = admin.post("/v1/admin/maps?activate=true", content=tiny_bundle.read_bytes(), headers=GZIP).json()
        assert new["active"]
        assert admin.post("/v1/admin/maps/rollback").json()["version"] == first
        assert admin.post(f"/v1/admin/maps/{new['version']}/activate").status_code == 200
        time.sleep(1.0)  # traffic on the final map too
    finally:
        stop.set()
        for th in threads:
            th.join()
    every = [x for r in results for x in r]
    assert len(every) > 20 and {code for code, _ in every} == {200}
    versions = [v for _, v in every]
    assert set(versions) <= {first, new["version"]} and versions[-1] == new["version"]
    assert all(results[k][-1][1] == new["version"] for k in range(4))
