from collections.abc import Callable
from types import SimpleNamespace

import numpy as np
import pytest

from sbev.filter import FilterConfig, FilterError, LocalizationFilter

COV = np.diag([0.3**2, 0.1**2, np.deg2rad(1.0) ** 2])


def drive(n=200, v=10.0, w=0.02, dt=0.1, heading=0.0):
    """Ground truth of a constant-velocity, constant-turn drive."""
    poses = np.zeros((n, 3))
    poses[0, 2] = heading
    for k in range(1, n):
        th = poses[k - 1, 2] + 0.5 * w * dt
        poses[k] = poses[k - 1] + [v * dt * np.cos(th), v * dt * np.sin(th), w * dt]
    return poses, np.arange(n) * dt


def test_constant_velocity_drive_converges_from_a_bad_start():
    rng = np.random.default_rng(0)
    truth, t = drive(heading=1.0)
    f = LocalizationFilter()
    f.update_gnss(t[0], truth[0, :2] + [8.0, -6.0], 10.0)  # a poor first fix, heading unknown
    start_error = np.hypot(*(f.x[:2] - truth[0, :2]))
    errors = []
    for k in range(1, len(t)):
        f.predict(t[k], 10.0 + rng.normal(0, 0.05), 0.02 + rng.normal(0, 0.002))
        n_long, n_lat, n_th = rng.normal(0, np.sqrt(np.diag(COV)))  # noise as COV states it, vehicle frame
        c, s = np.cos(truth[k, 2]), np.sin(truth[k, 2])
        noisy = truth[k] + [c * n_long - s * n_lat, s * n_long + c * n_lat, n_th]
        f.update_pose(t[k], noisy, COV)
        errors.append(np.hypot(*(f.x[:2] - truth[k, :2])))
    assert start_error > 5.0 and np.mean(errors[-50:]) < 0.25
    assert abs(np.angle(np.exp(1j * (f.x[2] - truth[-1, 2])))) < np.deg2rad(2)
    assert np.all(np.linalg.eigvalsh(f.P) > 0)
    assert f.rejected <= 2


def test_wrong_measurement_is_gated_and_counted():
    truth, t = drive(50)
    f = LocalizationFilter()
    f.update_pose(t[0], truth[0], COV)
    for k in range(1, 40):
        f.predict(t[k], 10.0, 0.02)
        f.update_pose(t[k], truth[k], COV)
    before = f.x.copy()
    f.predict(t[40], 10.0, 0.02)
    assert f.update_pose(t[40], truth[40] + [50.0, 0.0, 0.0], COV) is False
    assert f.rejected == 1 and np.hypot(*(f.x[:2] - truth[40, :2])) < 0.5
    assert not f.update_gnss(t[40], truth[40, :2] + [0, 50.0], 2.0) and f.rejected == 2
    assert np.linalg.norm(before[:2] - f.x[:2]) < 2.0


def test_heading_innovation_wraps():
    f = LocalizationFilter()
    f.update_pose(0.0, [0.0, 0.0, np.pi - 0.01], COV)
    assert f.update_pose(0.1, [0.0, 0.0, -np.pi + 0.01], COV)  # 0.02 rad apart, not 2 pi
    assert abs(abs(f.x[2]) - np.pi) < 0.02


def test_serialisation_round_trips_exactly():
    truth, t = drive(20)
    f = LocalizationFilter()
    f.update_gnss(t[0], truth[0, :2], 2.0)
    for k in range(1, 20):
        f.predict(t[k], 10.0, 0.02)
        f.update_pose(t[k], truth[k] + 0.1, COV)
        if k % 5 == 0:
            f.update_gnss(t[k], truth[k, :2] + 0.5, 2.0)
    g = LocalizationFilter.from_bytes(f.to_bytes())
    assert np.array_equal(g.x, f.x) and np.array_equal(g.P, f.P)
    counters = (
        "t_s",
        "updates",
        "rejected",
        "rejected_in_row",
        "unfused_in_row",
        "last_rejected_source",
        "gnss_rejected_in_row",
        "gnss_fixes",
        "resets",
        "initialised",
        "anchored",
    )
    assert [getattr(g, c) for c in counters] == [getattr(f, c) for c in counters]
    assert g.gnss_fixes == 3 and np.array_equal(g.gnss_innovation_m, f.gnss_innovation_m)
    assert g.dim == f.dim == 4 and g.speed_scale == f.speed_scale and f.speed_scale[1] < 0.02
    f.predict(2.0, 10.0, 0.0)
    g.predict(2.0, 10.0, 0.0)
    assert np.array_equal(g.x, f.x)
    with pytest.raises(FilterError, match="not a serialised"):
        LocalizationFilter.from_bytes(b"garbage")


def test_bad_input_is_refused_and_changes_nothing():
    f = LocalizationFilter()
    f.update_pose(1.0, [0.0, 0.0, 0.0], COV)
    state = f.to_bytes()
    with pytest.raises(FilterError, match="goes back"):
        f.predict(0.5, 1.0, 0.0)
    with pytest.raises(FilterError, match="NaN"):
        f.update_pose(2.0, [np.nan, 0, 0], COV)
    with pytest.raises(FilterError, match="NaN"):
        f.predict(2.0, np.inf, 0.0)
    with pytest.raises(FilterError, match="sigma"):
        f.update_gnss(2.0, [0, 0], 0.0)
    assert f.to_bytes() == state


def test_a_state_gnss_keeps_contradicting_is_restarted_from_the_fix():
    truth, t = drive(60)
    f = LocalizationFilter()
    f.update_pose(t[0], truth[0] + [25.0, 0.0, 0.0], COV)  # two wrong first measurements that agree ...
    f.predict(t[1], 10.0, 0.02)
    assert f.update_pose(t[1], truth[1] + [25.0, 0.0, 0.0], COV)  # ... are taken as truth
    for k in range(2, 60):
        f.predict(t[k], 10.0, 0.02)
        f.update_gnss(t[k], truth[k, :2], 1.5)
    assert f.resets >= 1 and f.rejected >= f.config.gnss_reset_after
    assert np.hypot(*(f.x[:2] - truth[-1, :2])) < 3.0  # back on the fixes
    assert f.gnss_rejected_in_row < f.config.gnss_reset_after


def test_confidence_needs_both_position_and_heading_sigmas_below_their_limits():
    from sbev.tracking import confident

    f = LocalizationFilter()
    f.initialise(np.zeros(3), 0.5, np.deg2rad(0.4))
    assert confident(f, 0.75, 1.0)
    assert not confident(f, 0.4, 1.0)  # position sigma 0.5 m
    assert not confident(f, 0.75, 0.3)
    assert not confident(f, 0.0, 1.0)  # 0: never


def test_the_measurement_covariance_floor_raises_small_sigmas_and_keeps_correlations():
    from sbev.tracking import measurement_covariance

    cov = np.array([[0.01, 0.002, 0.0], [0.002, 0.25, 0.0], [0.0, 0.0, np.deg2rad(0.2) ** 2]])
    out = measurement_covariance(cov, (1.0, 0.3, 1.0))
    assert np.allclose(np.sqrt(np.diag(out)), [1.0, 0.5, np.deg2rad(1.0)])  # lateral 0.5 m stays
    corr = lambda c: c[0, 1] / np.sqrt(c[0, 0] * c[1, 1])  # noqa: E731
    assert np.isclose(corr(out), corr(cov))
    assert np.all(np.linalg.eigvalsh(out) > 0)
    wide = cov.copy()
    wide[0, 0] = 12.0**2  # a map fitted on relocalizations: metres along the road
    for given, want in [(1.5, 1.5), (0.2, 1.0), (20.0, 20.0)]:  # replaced, never below the floor
        out = measurement_covariance(wide, (1.0, 0.3, 1.0), long_sigma_m=given)
        assert np.isclose(np.sqrt(out[0, 0]), want) and np.isclose(corr(out), corr(wide))


def test_a_direct_measurement_counts_as_much_as_its_registration_spread_says():
    from sbev.localizer import Measurement
    from sbev.tracking import TrackConfig, track_step

    localizer = SimpleNamespace(covariance_vehicle=np.diag([12.0**2, 0.1**2, np.deg2rad(0.5) ** 2]))

    def pulled(spread_m: float, direct: bool = True, **conf) -> float:
        f = LocalizationFilter(FilterConfig(consensus_m=0.0))  # fused at once, not held for a second
        f.initialise(np.zeros(3), 1.0, 0.05)
        ahead = np.array([1.0, 0.0, 0.0])  # a measurement 1 m along the road
        m = Measurement(-1, ahead, ahead, float("nan"), (), 1.0, direct, spread_m)
        track_step(localizer, f, TrackConfig(**conf), 0.0, 0.0, 0.0, measurement=m)
        return float(f.x[0])

    sharp, flat, off = pulled(0.1), pulled(1.0), pulled(0.1, spread_sigma_scale=0.0)
    assert sharp > 0.4 and 0.05 < flat < sharp - 0.2  # sigma 1 m (the floor), then 3 m
    assert off < 0.02 and pulled(0.1, direct=False) < 0.02  # the map's 12 m: hardly moved


def test_a_registration_that_agreed_nowhere_is_reported_not_fused():
    from sbev.localizer import Measurement
    from sbev.tracking import TrackConfig, track_step

    # score 0: the query overlapped no reference cell, its pose is the search window's corner
    localizer = SimpleNamespace(covariance_vehicle=np.diag([1.0, 0.1**2, np.deg2rad(0.5) ** 2]))
    pose = np.array([12.0, 5.0, 0.1])
    for score, started in [(0.0, False), (0.3, True), (None, True)]:  # None: the regressor's pose (no score)
        f = LocalizationFilter(FilterConfig())
        r = track_step(
            localizer, f, TrackConfig(), 0.0, 0.0, 0.0, measurement=Measurement(3, pose, pose, 1.0, (), score)
        )
        assert r.measurement is not None and f.initialised == started  # reported either way


def two_node_localizer(measure: Callable[..., list]) -> SimpleNamespace:
    """What ``track_step`` asks of a localizer, over two nodes 20 m apart, measuring by ``measure``."""
    return SimpleNamespace(
        covariance_vehicle=np.diag([1.0, 0.1**2, np.deg2rad(0.5) ** 2]),
        nodes_map=np.array([[0.0, 0.0, 0.0], [20.0, 0.0, 0.0]]),
        reach_m=10.0,
        reach_rad=0.5,
        check_raster=lambda raster: None,
        has_content=lambda raster: True,
        measure=measure,
        map_filled_share=0.5,
    )


def test_a_refused_node_step_leaves_the_next_frame_direct_a_refused_direct_one_does_not():
    from sbev.localizer import Measurement
    from sbev.tracking import TrackConfig, track_step

    asked = []
    far = np.array([0.0, 30.0, 0.0])  # 30 m aside: every measurement here is gated out

    def measure(_emb, _k, _allowed, _rasters, _prior, _cov, _sigmas, direct, _timings, _climb):
        asked.append(direct)
        return [Measurement(0, far, far, 1.0, (), 1.0, direct, 0.5 if direct else float("nan"))]

    localizer = two_node_localizer(measure)
    raster = np.ones((4, 4), np.uint8)
    f = LocalizationFilter(FilterConfig(consensus_m=0.0, reanchor_after=0))
    f.initialise(np.zeros(3), 1.5, np.deg2rad(0.5))  # a prior of 1.5 m: wider than the node step's own error
    conf = TrackConfig()
    track_step(localizer, f, conf, 0.0, 0.0, 0.0, raster=raster)
    assert asked == [True] and f.rejected_in_row == 1 and f.last_rejected_source == "direct"
    track_step(localizer, f, conf, 0.1, 0.0, 0.0, raster=raster)  # the filter refused a direct one:
    assert not asked[-1] and f.last_rejected_source == "node_step"  # the node step decides
    track_step(localizer, f, conf, 0.2, 0.0, 0.0, raster=raster)  # a refused node step: direct again
    assert asked[-1] and f.rejected_in_row == 3
    g = LocalizationFilter.from_bytes(f.to_bytes())
    assert g.last_rejected_source == "direct"  # a session's next frame, on another worker, knows it too
    track_step(localizer, f, TrackConfig(direct_max_sigma_m=1.0), 0.3, 0.0, 0.0, raster=raster)
    assert not asked[-1]  # a prior wider than the limit: the node step


def test_a_sparse_s_bev_reports_its_pose_but_does_not_anchor_the_filter():
    """The first S-BEVs of a drive (accumulation just begun) fill little of the raster; two such
    matched 11 m off agreed with each other and anchored the filter there (KITTI 00, night)."""
    from sbev.localizer import Measurement
    from sbev.tracking import TrackConfig, track_step

    def measure(_emb, _k, _allowed, rasters, _prior, _cov, _sigmas, direct, _timings, _climb):
        sparse = np.count_nonzero(rasters[0]) < rasters[0].size // 10
        pose = np.array([11.0, 2.0, 0.0]) if sparse else np.zeros(3)  # the sparse ones matched off
        return [Measurement(0, pose, pose, 1.0, (), 1.0, False)]

    localizer = two_node_localizer(measure)  # the map's keyframes fill half the raster
    few, full = np.zeros((10, 10), np.uint8), np.ones((10, 10), np.uint8)
    few[0, :3] = 1  # 3 % of the raster: 6 % of the map's fill, under its 15 %

    def run(frames: list[np.ndarray], conf: TrackConfig) -> LocalizationFilter:
        f = LocalizationFilter()
        f.initialise(np.zeros(3), 10.0, 0.5)  # a GNSS start: wide
        for k, raster in enumerate(frames):
            r = track_step(localizer, f, conf, 0.1 * k, 0.0, 0.0, raster=raster)
            assert r.measurement is not None  # reported either way
        return f

    f = run([few, few], TrackConfig())
    assert not f.anchored and f.held is None and f.unfused_in_row == 0 and np.allclose(f.x[:2], 0.0)
    f = run([few, few, full, full], TrackConfig())  # the full ones anchor it, where they say
    assert f.anchored and np.hypot(*f.x[:2]) < 0.1
    assert run([few, few], TrackConfig(anchor_min_fill=0.0)).anchored  # off: the two sparse ones anchor it ...
    assert np.hypot(*run([few, few], TrackConfig(anchor_min_fill=0.0)).x[:2]) > 5.0  # ... metres off
    f = run([full, full, few], TrackConfig())
    assert f.anchored and f.updates == 1 and f.rejected_in_row == 1  # once anchored, a sparse one meets the gate


def test_a_confident_filter_climbs_from_its_prediction_a_looser_one_searches_around_it():
    from sbev.localizer import Measurement
    from sbev.tracking import TrackConfig, track_step

    asked = []

    def measure(_emb, _k, _allowed, _rasters, prior, _cov, _sigmas, direct, _timings, climb):
        asked.append((direct, climb))
        return [Measurement(0, prior[0], prior[0], 1.0, (), 1.0, direct, 0.1)]

    localizer = two_node_localizer(measure)
    raster = np.ones((4, 4), np.uint8)

    def step(sigma_m: float, sigma_deg: float, conf: TrackConfig = TrackConfig()) -> tuple[bool, bool]:
        f = LocalizationFilter()
        f.initialise(np.zeros(3), sigma_m, np.deg2rad(sigma_deg))
        track_step(localizer, f, conf, 0.0, 0.0, 0.0, raster=raster)
        return asked[-1]

    assert step(0.3, 0.3) == (True, True)
    assert step(1.5, 0.3) == (True, False)  # direct, but searched: the prediction may be metres off
    assert step(0.3, 1.5) == (True, False)
    assert step(0.3, 0.3, TrackConfig(climb_max_sigma_m=0.0)) == (True, False)


def test_a_lost_filter_retries_the_whole_map_periodically_and_its_gate_in_between():
    from sbev.tracking import TrackConfig, lost

    f = LocalizationFilter()
    every = TrackConfig(gate_release_after=10, lost_global_every=5)
    always = TrackConfig(gate_release_after=10, lost_global_every=1)
    searched = {}
    for conf, name in ((every, "every"), (always, "always")):
        searched[name] = []
        for k in range(25):
            f.unfused_in_row = k
            searched[name].append(lost(f, conf))
    assert [k for k, g in enumerate(searched["every"]) if g] == [10, 15, 20]
    assert [k for k, g in enumerate(searched["always"]) if g] == list(range(10, 25))


def test_a_filter_waiting_for_a_consensus_after_a_reanchoring_retries_the_whole_map_periodically_only():
    # highway, other lane: 20 measurements gated out doubted the filter, which then held each one
    # for the next to agree. Counted by rejections alone (none while holding), every held frame
    # searched the whole map, and no two whole-map matches agreed for 33 frames.
    from sbev.tracking import TrackConfig, lost

    truth, t = drive(80)
    f = LocalizationFilter(FilterConfig(reanchor_after=20))
    conf = TrackConfig(gate_release_after=10, lost_global_every=5)
    f.update_gnss(t[0], truth[0, :2], 1.0)
    schedule = []
    for k in range(1, len(t)):
        f.predict(t[k], 10.0, 0.02)
        schedule.append(lost(f, conf))  # what track_step asks before it measures
        if k <= 2:
            f.update_pose(t[k], truth[k], COV)  # two that agree: anchored
            continue
        off = [50.0, 0.0, 0.0] if f.anchored else [5.0 * (-1) ** k, 0.0, 0.0]  # gated out; then never agreeing
        f.update_pose(t[k], truth[k] + off, COV)
    assert f.reanchors == 1 and not f.anchored and f.rejected == 20 and f.unfused_in_row == len(t) - 3
    whole_map = [i + 1 for i, g in enumerate(schedule) if g]  # frame numbers
    assert whole_map == list(range(13, len(t), 5))  # 10 unfused after frame 2, then every 5th
    assert LocalizationFilter.from_bytes(f.to_bytes()).unfused_in_row == f.unfused_in_row


def test_a_first_measurement_is_fused_only_once_the_next_agrees_with_it():
    truth, t = drive(30)
    f = LocalizationFilter()
    f.update_gnss(t[0], truth[0, :2], 1.5)
    aliased = truth[0] + [10.0, 0.0, 0.0]  # a sparse first S-BEV matched 10 m along the road
    assert not f.update_pose(t[0], aliased, COV) and f.rejected == 0 and not f.anchored  # held, not rejected
    for k in range(1, 4):
        f.predict(t[k], 10.0, 0.02)
        got = f.update_pose(t[k], truth[k], COV)
        assert got == (k >= 2)  # frame 1 disagrees with the held one; frame 2 agrees with frame 1
    assert f.anchored and np.hypot(*(f.x[:2] - truth[3, :2])) < 0.5
    # once anchored, measurements go straight to the gate; a restart from a fix asks again
    f.predict(t[4], 10.0, 0.02)
    assert f.update_pose(t[4], truth[4], COV)
    f._init(np.array([*truth[4, :2], truth[4, 2]]), 10.0, 0.5)
    assert not f.anchored and not f.update_pose(t[4], truth[4], COV)
    # the held measurement survives serialisation (the service keeps the filter in Redis) ...
    g = LocalizationFilter.from_bytes(f.to_bytes())
    assert np.array_equal(g.held, f.held) and g.held_t_s == f.held_t_s and not g.anchored
    # ... is dead-reckoned with the state, and ages out
    for h in (f, g):
        h.predict(t[5], 10.0, 0.02)
    assert np.array_equal(g.held, f.held) and f.update_pose(t[5], truth[5], COV)
    late = LocalizationFilter.from_bytes(g.to_bytes())
    late.predict(t[5] + 5.0, 0.0, 0.0)
    assert not late.update_pose(t[5] + 5.0, truth[5], COV)  # held 5 s ago: dropped, not compared
    off = LocalizationFilter(FilterConfig(consensus_m=0.0))
    assert off.update_pose(t[0], aliased, COV)  # consensus off: the first measurement is fused


def test_a_state_every_measurement_contradicts_is_doubted_and_re_anchored():
    truth, t = drive(60, w=0.0)
    wrong = np.deg2rad(6.0)  # a heading taken from two agreeing but wrong first S-BEVs

    def run(config):
        f = LocalizationFilter(config)
        f.initialise(truth[0] + [0.0, 0.0, wrong], 0.2, 0.005)
        for k in (0, 1):  # the two wrong ones, consensus reached on the second
            if k:
                f.predict(t[k], 10.0, 0.0)
            f.update_pose(t[k], truth[k] + [10.0 * t[k] * (np.cos(wrong) - 1), 10.0 * t[k] * np.sin(wrong), wrong], COV)
        assert f.anchored
        fused = []
        for k in range(2, len(t)):
            f.predict(t[k], 10.0, 0.0)
            fused.append(f.update_pose(t[k], truth[k], COV))
        return f, fused

    stuck, fused = run(FilterConfig(reanchor_after=0))
    assert not any(fused) and stuck.reanchors == 0  # every right measurement gated out ...
    assert abs(stuck.x[2] - truth[-1, 2]) > np.deg2rad(5) and abs(stuck.x[1] - truth[-1, 1]) > 4.0  # ... drifting aside
    f, fused = run(FilterConfig())
    n = f.config.reanchor_after
    assert f.reanchors == 1 and not any(fused[:n]) and not fused[n]  # doubted, then the next one is held ...
    assert all(fused[n + 1 :])  # ... fused once the one after agrees, and from then on
    assert abs(f.x[2] - truth[-1, 2]) < np.deg2rad(1.0) and np.hypot(*(f.x[:2] - truth[-1, :2])) < 0.5
    assert LocalizationFilter.from_bytes(f.to_bytes()).reanchors == 1


def test_a_frames_velocities_carry_it_to_the_next_frame_as_dead_reckoning_does():
    from sbev.datasets.drive import integrate_odometry

    t = np.arange(6) * 0.1
    speed = np.array([0.0, 0.0, 8.0, 8.0, 2.0, 0.0])  # turns from standstill, drives, brakes
    yaw = np.array([0.0, 1.5, 1.5, 0.0, -0.5, 0.0])
    dead_reckoned = integrate_odometry(t, speed, yaw)  # frame k-1's velocities carry it to frame k
    f = LocalizationFilter()
    f.initialise(np.zeros(3), 0.1, 0.01)
    for k in range(len(t)):
        f.predict(t[k], speed[k], yaw[k])
        np.testing.assert_allclose(f.x, dead_reckoned[k], atol=1e-12, err_msg=f"frame {k}")
    g = LocalizationFilter.from_bytes(f.to_bytes())  # the service keeps the velocities with the state
    assert g.velocities == f.velocities == (0.0, 0.0)


def test_a_state_saved_before_the_speed_scale_loads_and_runs_on_the_pose_alone():
    import json
    import struct

    f = LocalizationFilter(FilterConfig(speed_scale_sigma=0.0))
    f.initialise(np.array([1.0, 2.0, 0.3]), 0.5, 0.1)
    data = f.to_bytes()
    (n,) = struct.unpack("<I", data[8:12])
    head = json.loads(data[12 : 12 + n])
    for k in ("speed_scale_sigma", "speed_scale_walk", "speed_scale_bounds"):
        del head["config"][k]  # as an older release wrote it
    old = json.dumps(head).encode()
    g = LocalizationFilter.from_bytes(data[:8] + struct.pack("<I", len(old)) + old + data[12 + n :])
    assert g.dim == 3 and g.speed_scale == (1.0, 0.0) and np.array_equal(g.x, f.x)
    g.predict(1.0, 10.0, 0.0)
    g.predict(2.0, 10.0, 0.0)
    assert g.x[0] == pytest.approx(1.0 + 10.0 * np.cos(0.3))
    with pytest.raises(FilterError, match="corrupt filter state arrays"):
        LocalizationFilter.from_bytes(data[:-8])
    with pytest.raises(FilterError, match="must not be negative"):
        LocalizationFilter(FilterConfig(speed_scale_sigma=-0.1))


def lagging_drive(config: FilterConfig, odometry_scale: float, every: int = 5) -> tuple[LocalizationFilter, np.ndarray]:
    """A straight 25 m/s drive whose odometry reads ``odometry_scale`` times the speed, an S-BEV
    measurement on every ``every``-th frame (longitudinal sigma 1 m, unbiased noise) and no GNSS;
    the filter and its longitudinal errors (m, signed) at the measured frames of the last half."""
    rng = np.random.default_rng(3)
    truth, t = drive(600, v=25.0, w=0.0)
    cov = np.diag([1.0, 0.1**2, np.deg2rad(0.5) ** 2])
    f = LocalizationFilter(config)
    f.initialise(truth[0], 0.5, 0.01)
    errors = []
    for k in range(1, len(t)):
        f.predict(t[k], 25.0 * odometry_scale, 0.0)
        if k % every == 0:
            f.update_pose(t[k], truth[k] + [rng.normal(0, 1.0), rng.normal(0, 0.1), 0.0], cov)
            if k >= len(t) // 2:
                errors.append(f.x[0] - truth[k, 0])
    return f, np.array(errors)


def test_the_odometrys_speed_scale_is_learnt_and_its_lag_removed():
    f, with_scale = lagging_drive(FilterConfig(), 1.015)
    assert f.speed_scale[0] == pytest.approx(1 / 1.015, abs=0.003) and f.speed_scale[1] < 0.005
    _, pose_alone = lagging_drive(FilterConfig(speed_scale_sigma=0.0), 1.015)
    assert np.mean(pose_alone) > 0.2  # the pose alone runs ahead by a steady lag ...
    assert abs(np.mean(with_scale)) < 0.1 and np.mean(np.abs(with_scale)) < 0.6 * np.mean(np.abs(pose_alone))
    g, _ = lagging_drive(FilterConfig(), 1.0)  # ... and a right odometry is left as it is
    assert g.speed_scale[0] == pytest.approx(1.0, abs=0.003)
    g.initialise(np.zeros(3), 5.0, 0.5)  # a restart keeps the factor: it is the vehicle's
    assert g.speed_scale[0] == pytest.approx(1.0, abs=0.003) and g.speed_scale[1] < 0.005
    f.initialise(np.zeros(3), 5.0, 0.5)
    assert f.speed_scale[0] == pytest.approx(1 / 1.015, abs=0.003)
    assert np.allclose(f._ekf.P[:3, 3], 0.0)  # ... uncorrelated with the new pose


def test_gnss_fixes_do_not_teach_the_speed_scale_but_weigh_its_doubt():
    truth, t = drive(300, v=25.0, w=0.0)
    f = LocalizationFilter()
    for k in range(len(t)):
        if k:
            f.predict(t[k], 25.0, 0.0)
        f.update_gnss(t[k], truth[k, :2] + [0.01 * k, 0.0], 1.66)  # a bias drifting ahead, 0.1 m/s
    assert f.speed_scale[0] == 1.0 and f.speed_scale[1] >= 0.01  # its value held, its doubt only grew (the walk)
    assert f.x[0] - truth[-1, 0] > 1.0  # the pose follows the fixes
    assert np.all(np.linalg.eigvalsh(f._ekf.P) > 0)


def held_off_by_agreeing_measurements(
    offset_long_m: float, fix_bias_m: float, config: FilterConfig | None = None, n: int = 200
) -> LocalizationFilter:
    """A filter fed S-BEV poses ``offset_long_m`` ahead of the truth, tight and agreeing, and a
    fix every frame ``fix_bias_m`` aside of the truth (sigma 1.66 m, the simulator's)."""
    truth, t = drive(n, w=0.0)
    f = LocalizationFilter(config)
    for k in range(n):
        if k:
            f.predict(t[k], 10.0, 0.0)
        f.update_gnss(t[k], truth[k, :2] + [0.0, fix_bias_m], 1.66)
        f.update_pose(t[k], truth[k] + [offset_long_m, 0.0, 0.0], np.diag([0.25**2, 0.1**2, 1e-4]))
    return f


def test_a_state_the_fixes_keep_disagreeing_with_inside_the_gate_is_restarted():
    # 12 m ahead (a highway's dash period) every fix passes the gate at a few centimetres
    f = held_off_by_agreeing_measurements(12.0, 0.0)
    assert f.resets >= 1 and f.rejected < f.config.gnss_reset_after
    # a fix bias of 5 m, 3 of its sigmas, is not a drift (the simulator's drives reach 2.9)
    g = held_off_by_agreeing_measurements(0.0, 5.0)
    assert g.resets == 0 and g.gnss_fixes == 199  # the first fix starts the filter
    # off, the first is never restarted
    assert held_off_by_agreeing_measurements(12.0, 0.0, FilterConfig(gnss_drift_sigmas=0.0)).resets == 0
