"""Pieces of the service that need no server: byte states, image headers, settings, wire messages."""

import json
import struct

import cv2
import numpy as np
import pytest

from sbev.bev import BevPoints, BevSpec, OnlineSbev
from sbev.errors import BevError
from sbev.filter import FilterError, LocalizationFilter
from service import images
from service.errors import Invalid, PayloadTooLarge, SettingsError, Unavailable, UnsupportedMedia
from service.sessions import SessionState
from service.settings import load_settings


def random_points(rng, n=400):
    xyz = np.stack([rng.uniform(0, 20, n), rng.uniform(-8, 8, n), rng.uniform(-0.3, 2, n)], axis=1)
    return BevPoints(xyz.astype(np.float32), rng.integers(1, 8, n).astype(np.uint8))


def test_online_sbev_survives_bytes_exactly():
    rng = np.random.default_rng(3)
    spec = BevSpec(size_px=48, m_per_px=0.5, frames_accumulated=4)
    a = OnlineSbev(spec)
    for k in range(5):
        a.advance(0.1 * k, 4.0, 0.2)
        a.push(random_points(rng))
    b = OnlineSbev.from_bytes(spec, a.to_bytes())
    assert b.to_bytes() == a.to_bytes() and b.accumulator.frames_held == 3
    pts = random_points(rng)
    a.advance(0.5, 4.0, 0.2)
    b.advance(0.5, 4.0, 0.2)
    np.testing.assert_array_equal(a.push(pts), b.push(pts))
    with pytest.raises(BevError, match="corrupt"):
        OnlineSbev.from_bytes(spec, a.to_bytes()[:-5])
    other = BevSpec(size_px=32, m_per_px=0.5, frames_accumulated=2)
    with pytest.raises(BevError, match="corrupt"):
        OnlineSbev.from_bytes(other, a.to_bytes())
    moved = OnlineSbev.from_bytes(other, a.to_bytes(), cells=False)  # a new map's spec: odometry only
    assert moved.accumulator.frames_held == 0 and moved.t_s == a.t_s
    np.testing.assert_array_equal(moved.pose_odom, a.pose_odom)


def test_session_state_round_trip():
    s = SessionState(
        "id",
        "car",
        "h",
        None,
        1.5,
        3,
        "map",
        frames=7,
        trail=[[0.1, 1.0, 2.0, 3.0], [0.2, 1.1, 2.2, 1 / 3]],
        filter_bytes=LocalizationFilter().to_bytes(),
        sbev_bytes=b"\x00\x01",
    )
    assert SessionState.from_bytes(s.to_bytes()) == s  # the trail's floats bit for bit
    empty = SessionState("id", "car", None, None, 0.0, 1, "map")
    assert SessionState.from_bytes(empty.to_bytes()) == empty
    with pytest.raises(Unavailable, match="cannot read"):
        SessionState.from_bytes(b"SBEVSS9\0" + s.to_bytes()[8:])
    blob = s.to_bytes()
    for broken in (blob[:-1], blob[:12], blob + b"\0", blob[:24] + b"x" + blob[25:]):  # cut, padded, garbled
        with pytest.raises(Unavailable, match="corrupt session record"):
            SessionState.from_bytes(broken)


def test_a_session_written_by_the_version_before_is_read():
    """SBEVSS1 kept the trail in the JSON header, with the filter's speed scale in each row."""
    filt = LocalizationFilter().to_bytes()
    head = {
        "session_id": "id",
        "vehicle_id": "car",
        "key_hash": None,
        "rig_json": None,
        "created_s": 1.5,
        "map_version": 3,
        "map_id": "map",
        "frames": 7,
        "gated": 0,
        "last_timestamp_s": 0.2,
        "rate_tokens": 0.0,
        "rate_t_s": 0.0,
        "trail": [[0.1, 1.0, 2.0, 3.0, 1.01]],
        "last": None,
    }
    h = json.dumps(head).encode()
    blob = b"SBEVSS1\0" + struct.pack("<III", len(h), len(filt), 2) + h + filt + b"\x00\x01"
    s = SessionState.from_bytes(blob)
    assert (
        s.trail == [[0.1, 1.0, 2.0, 3.0]] and s.frames == 7 and s.filter_bytes == filt and s.sbev_bytes == b"\x00\x01"
    )
    assert SessionState.from_bytes(s.to_bytes()) == s  # and written on in the new form


def test_image_headers_are_read_before_decoding():
    img = np.zeros((30, 50, 3), np.uint8)
    png = cv2.imencode(".png", img)[1].tobytes()
    jpg = cv2.imencode(".jpg", img)[1].tobytes()
    assert images.header_size(png, "x") == (50, 30) == images.header_size(jpg, "x")
    assert images.decode(jpg, "x", 100, 10_000, color=True).shape == (30, 50, 3)
    with pytest.raises(PayloadTooLarge, match="50x30"):
        images.decode(png, "left", 40, 10_000, color=True)
    with pytest.raises(UnsupportedMedia, match="left: not a PNG or JPEG"):
        images.decode(b"GIF89a", "left", 100, 10_000, color=True)
    with pytest.raises(Invalid, match="corrupt"):
        images.decode(png[:40] + b"\0" * 30, "left", 100, 10_000, color=True)


def test_settings_refuse_what_cannot_run(monkeypatch):
    monkeypatch.delenv("SBEV_ADMIN_TOKEN", raising=False)
    with pytest.raises(SettingsError, match="SBEV_ADMIN_TOKEN"):
        load_settings(admin=True)
    with pytest.raises(SettingsError, match="sessions"):
        load_settings(sessions="postgres://x")
    monkeypatch.setenv("SBEV_API_KEYS", " a , b,")
    assert load_settings().api_keys == ("a", "b")
    with pytest.raises(SettingsError, match="http_port"):
        load_settings(http_port=70000)


def test_filter_initialise_refuses_nan():
    f = LocalizationFilter()
    with pytest.raises(FilterError):
        f.initialise(np.array([0.0, np.nan, 0.0]), 1.0, 0.1)
    assert not f.initialised


def test_wire_messages_come_from_the_proto(monkeypatch, tmp_path):
    from sbev import wire

    m = wire.messages()
    frame = m.Frame(session_id="s", timestamp_s=1.0, sbev_png=b"png")
    assert m.Frame.FromString(frame.SerializeToString()).WhichOneof("image") == "sbev_png"
    monkeypatch.setenv("SBEV_PROTO_DIR", str(tmp_path))
    with pytest.raises(wire.WireError, match="SBEV_PROTO_DIR"):
        wire.proto_root()


@pytest.mark.parametrize(
    "env, field, good, bad",
    [
        ("SBEV_FINE_POSE", "fine_pose", "regressor", "nope"),
        ("SBEV_KEYFRAME_COARSE", "keyframe_coarse", "nearest", "fastest"),
    ],
)
def test_the_localizer_settings_are_checked(monkeypatch, env, field, good, bad):
    monkeypatch.setenv(env, good)
    assert getattr(load_settings(), field) == good
    monkeypatch.setenv(env, bad)
    with pytest.raises(SettingsError, match=field):
        load_settings()


def test_the_localizer_settings_pick_each_maps_localizer(tiny_bundle, tmp_path, monkeypatch):
    from service.maps import MapStore
    from service.settings import load_settings

    for fine_pose, method in (("map", "register"), ("regressor", "regressor")):  # "map": the map's own
        monkeypatch.setenv("SBEV_FINE_POSE", fine_pose)
        store = MapStore(tmp_path / f"store-{method}", load_settings().localizer_options())
        store.activate(store.add_file(tiny_bundle, "test")["version"])
        loc = store.active.localizer
        assert loc.fine_pose == method and (loc.registrar is None) == (method == "regressor")
    monkeypatch.setenv("SBEV_FINE_POSE", "map")
    monkeypatch.setenv("SBEV_KEYFRAME_COARSE", "nearest")
    monkeypatch.setenv("SBEV_KEYFRAME_FILL", "false")
    options = load_settings().localizer_options()
    store = MapStore(tmp_path / "store-nearest", options)
    store.activate(store.add_file(tiny_bundle, "test")["version"])
    active = store.active
    assert active.localizer.refiner.coarse == "nearest" and active.localizer.options.keyframe_fill is None
    assert active.recipe().options == options  # the tracking workers open it the same way
    # the fill on (the default) serves the keyframes filled: some cell differs from the map's own
    monkeypatch.delenv("SBEV_KEYFRAME_FILL")
    filled = MapStore(tmp_path / "store-filled", load_settings().localizer_options())
    filled.activate(filled.add_file(tiny_bundle, "test")["version"])
    assert filled.active.localizer.options.keyframe_fill is not None
    as_seen = active.localizer.refiner._registrar._references
    assert not np.array_equal(filled.active.localizer.refiner._registrar._references, as_seen)


def test_the_server_and_a_client_match_stereo_frames_with_the_maps_query_settings(tiny_bundle, tiny_drive, tmp_path):
    """A frame sent to the server is a query: its stereo is the map's query settings (the confidence
    cut), not those its own frames were made with; a client computing S-BEVs uses the same."""
    from client.local_sbev import LocalSbev
    from sbev.datasets import open_drive
    from service.maps import MapStore

    store = MapStore(tmp_path / "store")
    store.activate(store.add_file(tiny_bundle, "test")["version"])
    m = store.active.bundle.manifest
    assert store.active.stereo == m.stereo_config("query") != m.stereo_config("map")
    assert LocalSbev(tiny_bundle, open_drive(tiny_drive).rig).pipeline.matcher.config == store.active.stereo
