"""SynthRoute: determinism, the vKITTI2 round trip, weathers, stereo on rendered pairs, traffic,
several vehicles in one world, routes of every kind."""

import hashlib
import json

import numpy as np
import pytest
from scipy.spatial import cKDTree

from sbev.datasets import open_drive
from sbev.errors import ConfigError, SbevError
from sbev.geometry import wrap_angle
from sbev.routes import Route
from sbev.sim.centreline import build_centreline
from sbev.sim.classes import DYNAMIC, wid
from sbev.sim.run import simulate
from sbev.sim.scene import SIM_REVISION, Scene, SimConfig
from sbev.sim.vehicle import lateral_clock_s, plan_drive
from sbev.sim.world import WorldConfig
from sbev.stereo import StereoMatcher

BASE = dict(route="kitti00", seed=7, resolution="half")


def digest(folder):
    h = {}
    for p in sorted(folder.rglob("*")):
        if p.is_file():
            h[str(p.relative_to(folder))] = hashlib.sha256(p.read_bytes()).hexdigest()
    return h


def test_same_arguments_give_byte_identical_drives(tmp_path):
    cfg = SimConfig(**BASE, frames=3, weather="rain")
    a = digest(simulate(cfg, tmp_path / "a", progress=False))
    b = digest(simulate(cfg, tmp_path / "b", workers=2, progress=False))
    assert a == b and len(a) == 3 * 6 + 8  # 6 images a frame; 8 text files
    other = digest(simulate(cfg.model_copy(update={"seed": 8}), tmp_path / "c", progress=False))
    assert other["frames/rgb/Camera_0/rgb_00000.jpg"] != a["frames/rgb/Camera_0/rgb_00000.jpg"]


def test_reader_reads_what_the_writer_wrote(tmp_path):
    cfg = SimConfig(**BASE, frames=4, start_m=100.0)
    scene = Scene.build(cfg)
    drive = open_drive(simulate(cfg, tmp_path / "Scene00" / "clone", progress=False))
    assert len(drive) == 4
    want = scene.sim_rig.rig
    got = drive.rig
    assert (got.width_px, got.height_px, got.mount) == (want.width_px, want.height_px, want.mount)
    assert np.allclose(
        [got.fx_px, got.fy_px, got.cx_px, got.cy_px, got.baseline_m],
        [want.fx_px, want.fy_px, want.cx_px, want.cy_px, want.baseline_m],
        atol=1e-5,
    )
    assert np.allclose(drive.poses_map, scene.plan.poses_map, atol=1e-5)
    assert np.allclose(drive.timestamps_s, np.arange(4) * 0.1)
    left, _ = scene.render_frame(2)
    assert np.array_equal(
        drive.gt_class_ids(2), open_drive(drive.root).label_segmenter().segment(drive.gt_label_image(2))
    )
    gt = drive.gt_depth_m(2)
    hit = left.depth_m > 0
    assert np.allclose(gt[hit], np.minimum(np.round(left.depth_m[hit] * 100) / 100, 655.35), atol=0.006)  # uint16 cm
    assert drive.gnss is not None and drive.ins is not None
    err = np.linalg.norm(drive.gnss.xy_m - drive.poses_map[drive.gnss.frame, :2], axis=1)
    assert 0.1 < err.mean() < 6.0  # metres-level, not exact
    assert np.allclose(drive.ins.speed_mps, scene.plan.speed_mps, atol=0.5)
    meta = json.loads((drive.root / "sim.json").read_text())
    assert meta["config"]["seed"] == 7 and meta["world"]["kind"] == "urban"
    assert meta["revision"] == SIM_REVISION


def test_weather_changes_pixels_not_labels_or_depth():
    scene = Scene.build(SimConfig(**BASE, frames=3))
    clear, _ = scene.render_frame(2, "clone")
    for name in ("morning", "overcast", "fog", "rain", "sunset", "night"):
        other, _ = scene.render_frame(2, name)
        assert np.abs(other.rgb.astype(int) - clear.rgb).mean() > 4, name
        assert np.array_equal(other.cls, clear.cls), name
        assert np.array_equal(other.depth_m, clear.depth_m), name
    # snow is a structural change: white ground cover and mounds, labelled as snow
    snowy, _ = Scene.build(SimConfig(**BASE, frames=3, weather="snow")).render_frame(2)
    assert (snowy.cls == wid("Snow")).mean() > 0.05 and (clear.cls == wid("Snow")).sum() == 0
    road = clear.cls == wid("Road")
    assert (snowy.cls[road] == wid("Road")).mean() > 0.7  # the road itself is ploughed


def test_stereo_on_rendered_pairs_matches_ground_truth():
    scene = Scene.build(SimConfig(**BASE, frames=45))
    matcher = StereoMatcher()
    errors = []
    for k in (5, 40):
        left, right = scene.render_frame(k)
        est = matcher.depth(left.rgb, right.rgb, scene.sim_rig.rig)
        surfaces = np.isin(left.cls, [wid("Road"), wid("Terrain"), wid("Sidewalk"), wid("Building")])
        sel = surfaces & (left.depth_m > 0) & (left.depth_m < 30) & est.valid
        assert sel.sum() > 0.5 * (surfaces & (left.depth_m > 0) & (left.depth_m < 30)).sum()
        errors.append(np.abs(est.depth_m[sel] - left.depth_m[sel]) / left.depth_m[sel])
    assert np.median(np.concatenate(errors)) < 0.05


def test_traffic_is_rendered_labelled_and_dropped_by_the_pipeline():
    scene = Scene.build(SimConfig(route="procedural:highway", seed=3, lane=1, frames=60))
    seen = 0
    for k in range(0, 60, 6):
        left, _ = scene.render_frame(k)
        dyn = np.isin(left.cls, list(DYNAMIC))
        if dyn.any():
            seen += 1
            assert (left.depth_m[dyn] > 0).all()
    assert seen >= 3
    # moving traffic moves: the same vehicle set differs between times
    a = scene.traffic.at(scene.centreline, scene.world.config, 0.0, np.array([1e9, 1e9]), 500.0, 300.0)
    b = scene.traffic.at(scene.centreline, scene.world.config, 5.0, np.array([1e9, 1e9]), 500.0, 300.0)
    assert len(a.verts) and not np.allclose(a.verts[0], b.verts[0])
    from sbev.sim.preview import WORLD_TO_SBEV

    assert all(WORLD_TO_SBEV[c] == 0 for c in DYNAMIC)


def world_points(scene, k, classes):
    left, _ = scene.render_frame(k)
    rig = scene.sim_rig.rig
    v, u = np.nonzero(np.isin(left.cls, classes) & (left.depth_m > 0) & (left.depth_m < 40))
    z = left.depth_m[v, u]
    xv, yv = z, -(u - rig.cx_px) / rig.fx_px * z
    x, y, th = scene.plan.poses_map[k]
    return np.stack([x + np.cos(th) * xv - np.sin(th) * yv, y + np.sin(th) * xv + np.cos(th) * yv], axis=1)


def test_vehicles_on_one_seed_see_the_same_world_from_different_lanes():
    v2 = Scene.build(SimConfig(**BASE, vehicle="V2", lane=0, frames=40, start_m=300.0))
    v3 = Scene.build(SimConfig(**BASE, vehicle="V3", lane=1, frames=40, start_m=300.0))
    lateral = np.abs(np.mean(v2.plan.offset_m) - np.mean(v3.plan.offset_m))
    assert 2.5 < lateral < 4.5  # one lane apart
    static = [wid("Building"), wid("Tree"), wid("Pole")]
    k3 = int(np.argmin(np.abs(v3.plan.s_m - v2.plan.s_m[20])))  # V3 at the place V2 is at frame 20
    a = world_points(v2, 20, static)
    b = world_points(v3, k3, static)
    assert len(a) > 500 and len(b) > 500
    dist, _ = cKDTree(a).query(b)
    # many of the same surfaces, seen from elsewhere (each also sees some the other cannot) ...
    assert (dist < 0.3).mean() > 0.4
    # ... which another seed's world does not have
    v4 = Scene.build(SimConfig(**{**BASE, "seed": 8}, vehicle="V3", lane=1, frames=40, start_m=300.0))
    other, _ = cKDTree(a).query(world_points(v4, int(np.argmin(np.abs(v4.plan.s_m - v2.plan.s_m[20]))), static))
    assert (other < 0.3).mean() < 0.2
    # the world itself is the same data: every object one scene built, the other built identically
    key = lambda w: {tuple(np.round(v, 6).ravel()) for v in w.solids.verts}  # noqa: E731
    ka, kb = key(v2.world), key(v3.world)
    assert len(ka & kb) > 0.9 * min(len(ka), len(kb))
    # and the images differ: another viewpoint
    assert np.abs(v2.render_frame(20)[0].rgb.astype(int) - v3.render_frame(k3)[0].rgb).mean() > 10


def test_routes_procedural_and_from_files(tmp_path):
    urban = Scene.build(SimConfig(route="procedural:urban", seed=1, frames=3))
    highway = Scene.build(SimConfig(route="procedural:highway", seed=1, frames=3))
    assert urban.world.config.kind == "urban" and highway.world.config.kind == "highway"
    assert highway.plan.speed_mps.mean() > 20 and urban.plan.speed_mps.mean() < 12
    # a georeferenced robot route with a stop and a sharp turn, as TUM
    t = np.arange(0, 120, 0.5)
    s = np.minimum(t, 40) * 1.2 + np.maximum(t - 60, 0) * 1.2  # drives, stops 20 s, drives on
    x = np.where(s < 48, s, 48.0)
    y = np.where(s < 48, 0.0, s - 48.0)
    yaw = np.where(s < 48, 0.0, np.pi / 2)
    rows = [
        f"{ti:.2f} {500000 + xi:.3f} {5400000 + yi:.3f} 0 0 0 {np.sin(a / 2):.6f} {np.cos(a / 2):.6f}"
        for ti, xi, yi, a in zip(t, x, y, yaw, strict=True)
    ]
    path = tmp_path / "robot.tum"
    path.write_text("\n".join(rows) + "\n")
    robot = Scene.build(SimConfig(route=str(path), seed=2, rig="robot", frames=30, start_m=20.0))
    assert robot.sim_rig.rig.baseline_m < 0.2
    assert np.all(np.abs(robot.plan.offset_m - robot.world.config.sidewalk_centre_m) < 0.5)
    left, right = robot.render_frame(10)
    assert left.rgb.shape == (robot.sim_rig.rig.height_px, robot.sim_rig.rig.width_px, 3)
    assert (left.cls == wid("Sidewalk")).mean() > 0.05


def _stop_and_go_route(stop_s: float = 20.0) -> Route:
    """A straight road driven at 8 m/s, with a stop of ``stop_s`` after 40 m."""
    t = np.arange(0.0, 30.0 + stop_s, 0.1)
    x = 8.0 * (np.minimum(t, 5.0) + np.maximum(t - 5.0 - stop_s, 0.0))
    poses = np.stack([x, np.zeros_like(x), np.zeros_like(x)], axis=1)
    return Route("stop-and-go", poses, t, np.zeros(2))


def test_a_stopped_car_keeps_still_and_a_moving_one_wanders():
    """Wander runs on distance: at a standstill the car neither drifts sideways nor turns (on a
    time clock it swung its heading by tens of degrees while creeping), and at constant speed
    it wanders as before, on the clock of time itself."""
    cl = build_centreline(_stop_and_go_route(), step_m=1.0)
    world = WorldConfig.preset("urban")
    plan = plan_drive(cl, world, 7, "V2", world.lane_offset_m(0), None, 0.0, None, None, wander_m=0.15)
    stopped = plan.speed_mps < 0.05
    assert stopped.sum() > 100  # the 20 s stop is in the drive
    heading_off_deg = np.degrees(np.abs(wrap_angle(plan.poses_map[:, 2] - cl.at(plan.s_m)[1])))
    assert heading_off_deg[stopped].max() < 0.5  # creeping 1 m in the 20 s: the route has no finer stop
    assert np.ptp(plan.offset_m[stopped]) < 0.01  # (on the time clock: 0.47 m)
    moving = plan.speed_mps > 7.0
    assert np.ptp(plan.offset_m[moving]) > 0.05  # the wander itself is still there
    assert heading_off_deg[moving].max() < 5.0
    # at constant speed the distance clock is the time
    s = np.arange(50) * 0.8
    np.testing.assert_allclose(lateral_clock_s(s, np.diff(s), 0.1), np.arange(50) * 0.1)


def test_bad_configurations_are_refused():
    with pytest.raises(ConfigError, match="unknown weather 'hail'"):
        Scene.build(SimConfig(**BASE, frames=3, weather="hail"))
    with pytest.raises(ConfigError, match="lane 5 does not exist"):
        Scene.build(SimConfig(**BASE, frames=3, lane=5))
    with pytest.raises(ConfigError, match="sidewalk"):
        Scene.build(SimConfig(**BASE, frames=3, rig="robot", lane=0))
    with pytest.raises(ConfigError, match="outside the route"):
        Scene.build(SimConfig(**BASE, frames=3, start_m=1e6))
    with pytest.raises(SbevError):
        Scene.build(SimConfig(route="procedural:moon", frames=3))
