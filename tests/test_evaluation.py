"""``sbev eval`` on the tiny suite end to end, ``sbev localize``, the suite format, retrieval helpers."""

import json
from pathlib import Path

import numpy as np
import pytest

from sbev.bundle import BundleError
from sbev.errors import ConfigError
from sbev.evaluation.cache import drive_key, sim_key
from sbev.evaluation.suite import load_suite
from sbev.localizer import nodes_in_prior, vote_nodes
from sbev.routes import read_tum
from sbev.sim.scene import SIM_REVISION, SimConfig
from tests.test_cli import sbev

SUITES = Path(__file__).resolve().parents[1] / "suites"


@pytest.fixture(scope="module")
def tiny_eval(tmp_path_factory):
    root = tmp_path_factory.mktemp("eval")
    cache, out = root / "cache", root / "out"
    r = sbev("eval", str(SUITES / "tiny.json"), "--out", str(out), "--workers", "2", "--cache", str(cache))
    assert r.returncode == 0, r.stderr
    return cache, out, r


def test_a_drive_is_keyed_by_its_config_and_the_simulator_revision(tmp_path):
    """A drive an older simulator drew is never taken for the one this simulator would draw."""
    config = SimConfig(route="kitti00", seed=1, frames=2).model_dump()
    for name, meta in (("old", {"config": config}), ("new", {"config": config, "revision": SIM_REVISION})):
        (tmp_path / name).mkdir()
        (tmp_path / name / "sim.json").write_text(json.dumps(meta))
    assert drive_key(tmp_path / "new") == sim_key(config)  # where simulated_drive looks for it
    assert drive_key(tmp_path / "old") == sim_key(config, 1) != sim_key(config)


def test_a_map_is_keyed_by_its_segmenter_drives_too(tmp_path, monkeypatch):
    """A bundle whose segmenter learned from other drives is never taken for one that did not, and the
    key of a bundle built without any is what it was."""
    pytest.importorskip("torch")
    import models.build as build_mod
    from models.build import BUILD_REVISION, query_stereo_config, stereo_config
    from models.config import resolve
    from sbev.evaluation.cache import build_map, key_of

    built = []
    monkeypatch.setattr(build_mod, "main", lambda conf, d, out, progress, segmenter_drive_paths: built.append(
        (out, segmenter_drive_paths)) or out.write_bytes(b"bundle"))  # fmt: skip
    drives = []
    for name in ("car", "robot"):
        (tmp_path / name).mkdir()
        (tmp_path / name / "sim.json").write_text(json.dumps({"config": {"name": name}, "revision": SIM_REVISION}))
        drives.append(tmp_path / name)
    conf = resolve("tiny")
    plain = build_map(tmp_path / "cache", conf, drives[:1], False)
    taught = build_map(tmp_path / "cache", conf, drives[:1], False, drives[1:])
    assert plain != taught and built == [(plain, []), (taught, drives[1:])]
    stereo = [stereo_config(conf).model_dump(), query_stereo_config(conf).model_dump()]
    old = key_of("bundle", BUILD_REVISION, json.loads(conf.model_dump_json()), stereo, [drive_key(drives[0])])
    assert plain.name == f"{old}.tar.gz"
    assert build_map(tmp_path / "cache", conf, drives[:1], False, drives[1:]) == taught and len(built) == 2  # cached


def test_tiny_suite_end_to_end(tiny_eval):
    cache, out, r = tiny_eval
    results = json.loads((out / "results.json").read_text())
    suite = load_suite(SUITES / "tiny.json")
    assert set(results["tests"]) == {t.name for t in suite.tests}
    keys = {
        "frames", "node_accuracy", "mae_x_m", "mae_y_m", "mae_theta_deg", "raw_mae_lat_m", "raw_mae_long_m",
        "fused_mae_lat_m", "fused_mae_long_m", "gnss_mae_lat_m", "gnss_mae_long_m", "ms_per_frame",
    }  # fmt: skip
    for name, row in results["tests"].items():
        assert keys <= set(row), name
        assert 0.0 <= row["node_accuracy"] <= 1.0 and row["ms_per_frame"] > 0
    same = results["tests"]["same-run"]
    # the 20 % held out of map drive 0, and only those
    assert 0.1 < same["frames"] / results["config"]["map_frames"] < 0.3
    assert same["node_accuracy"] > 0.85
    assert same["fused_mae_lat_m"] < same["gnss_mae_lat_m"]  # the map helps beyond GNSS on frames it knows
    assert set(results["ablations"]) == {"base", "avg"} and set(results["ablations"]["avg"]) == set(results["tests"])
    assert set(results["baselines"]) == {"gnss", "sbev-pixels", "rgb-global", "orb"}
    assert results["baselines"]["orb"]["fog"]["frames"] < results["tests"]["fog"]["frames"]  # every 5th
    assert set(results["retrieval"]) == {"nn", "vote", "gated", "gated+vote"}
    report = (out / "report.md").read_text()
    assert "## Tests" in report and "## Against the targets" in report and "| same-run |" in report
    for errors, route in results["plots"].values():
        assert (out / errors).stat().st_size > 10_000 and (out / route).stat().st_size > 10_000
    assert r.stdout.count("| fog |") == 1  # the summary table
    # what software made the report, the map it used and the drives (sbev.provenance)
    assert results["config"]["software"]["numpy"] == np.__version__
    assert f"on {results['config']['software']['cpu_count']} CPUs (" in report  # whose time the report's is
    assert results["config"]["map_software"] == results["config"]["software"]  # built in this run
    drive = json.loads((Path(results["config"]["drives"]["fog"]) / "sim.json").read_text())
    assert drive["software"]["opencv"] == results["config"]["software"]["opencv"]


def _entries(cache: Path) -> list[str]:
    return sorted(p.name for p in (cache / "drives").iterdir()) + sorted(p.name for p in (cache / "bundles").iterdir())


def test_second_run_reuses_cache(tiny_eval, tmp_path):
    cache, out, _ = tiny_eval
    before = _entries(cache)
    r = sbev("eval", str(SUITES / "tiny.json"), "--out", str(tmp_path / "again"), "--cache", str(cache))
    assert r.returncode == 0, r.stderr
    assert _entries(cache) == before
    first = json.loads((out / "results.json").read_text())["tests"]
    again = json.loads((tmp_path / "again" / "results.json").read_text())["tests"]
    for name in first:
        assert first[name]["node_accuracy"] == again[name]["node_accuracy"]


def test_localize_writes_a_tum_trajectory(tiny_eval, tmp_path):
    cache, out, _ = tiny_eval
    results = json.loads((out / "results.json").read_text())
    bundle = results["config"]["bundles"]["base"]
    drive = results["config"]["drives"]["V3-lane1"]
    traj = tmp_path / "traj.tum"
    r = sbev("localize", bundle, drive, "--out", str(traj))
    assert r.returncode == 0, r.stderr
    poses, times = read_tum(traj)
    frames = results["tests"]["V3-lane1"]["frames"]
    assert len(poses) == frames and np.all(np.diff(times) > 0)
    assert "against ground truth" in r.stdout
    raw = tmp_path / "raw.tum"
    assert sbev("localize", bundle, drive, "--out", str(raw), "--no-filter").returncode == 0
    assert len(read_tum(raw)[0]) == frames
    bad = sbev("localize", bundle, drive, "--out", str(tmp_path / "traj.json"), check=False)
    assert bad.returncode == 1 and "tum" in bad.stderr and not (tmp_path / "traj.json").exists()


@pytest.mark.parametrize(
    "edit, message",
    [
        (lambda s: s.pop("tests"), "tests"),
        (lambda s: s.update(colour="red"), "colour"),
        (lambda s: s["tests"].append({"name": "x", "split_of": 3}), "split_of 3"),
        (lambda s: s["tests"].append({"name": "y", "split_of": 0, "vehicle": "V9"}), "either split_of"),
        (lambda s: s["tests"].append({"name": "fog", "vehicle": "V9"}), "unique"),
        (lambda s: s.update(ablations=["base", "nope"]), "ablations"),
        (lambda s: s["map"][0].update(rig="robot"), "map drive 0: rig robot"),
        (lambda s: s["tests"][0].update(rig="robot"), "same-run test"),
        (lambda s: s["tests"][1].update(rig="drone"), "rig"),
    ],
)
def test_bad_suites_are_refused_with_the_key(tmp_path, edit, message):
    suite = json.loads((SUITES / "tiny.json").read_text())
    edit(suite)
    path = tmp_path / "suite.json"
    path.write_text(json.dumps(suite))
    with pytest.raises(ConfigError, match=message):
        load_suite(path)
    r = sbev("eval", str(path), "--out", str(tmp_path / "out"), check=False)
    assert r.returncode == 1 and str(path) in r.stderr and len(r.stderr.strip().splitlines()) == 1
    assert not (tmp_path / "out").exists()


def test_suite_file_errors(tmp_path):
    with pytest.raises(ConfigError, match="not found"):
        load_suite(tmp_path / "missing.json")
    (tmp_path / "broken.json").write_text("{")
    with pytest.raises(ConfigError, match="not valid JSON"):
        load_suite(tmp_path / "broken.json")


def test_shipped_suites_are_valid():
    for path in SUITES.glob("*.json"):
        load_suite(path)


def test_a_suites_run_time_options_are_the_localizers(tmp_path):
    """A suite states the fill and the near step with the fields (defaults, checks) of
    LocalizerOptions, and its tests are served with exactly those."""
    from sbev.keyframe_fill import KeyframeFillConfig
    from sbev.localizer import LocalizerOptions

    suite = json.loads((SUITES / "tiny.json").read_text())
    assert load_suite(SUITES / "tiny.json").localizer_options() == LocalizerOptions()
    path = tmp_path / "suite.json"
    path.write_text(json.dumps({**suite, "keyframe_fill": None, "keyframe_coarse": "nearest"}))
    assert load_suite(path).localizer_options() == LocalizerOptions(keyframe_coarse="nearest", keyframe_fill=None)
    path.write_text(json.dumps({**suite, "keyframe_fill": {"behind_m": 3.0}}))
    assert load_suite(path).localizer_options().keyframe_fill == KeyframeFillConfig(behind_m=3.0)
    for bad, key in (({"keyframe_coarse": "all"}, "keyframe_coarse"), ({"keyframe_fill": {"behnd_m": 3}}, "behnd_m")):
        path.write_text(json.dumps({**suite, **bad}))
        with pytest.raises(ConfigError, match=key):
            load_suite(path)
    # their JSON schema says the defaults a suite that leaves them out gets
    from sbev.evaluation.suite import Suite

    defaults = LocalizerOptions()
    for model in (Suite, LocalizerOptions):
        schema = model.model_json_schema()["properties"]
        assert schema["keyframe_coarse"]["default"] == defaults.keyframe_coarse
        assert schema["keyframe_fill"]["default"] == defaults.keyframe_fill.model_dump()


def test_a_suites_build_overrides_merge_into_the_defaults_at_every_depth():
    from sbev.evaluation.runner import build_conf

    suite = load_suite(SUITES / "highway.json")
    conf = build_conf(suite, "base", (), None)
    keyframes = conf.fine_pose.keyframes
    assert keyframes.behind_first is True and keyframes.candidates == 1  # the highway's: the nearest behind
    assert conf.fine_pose.method == "register" and keyframes.fuse_share == 0.8  # the rest: defaults
    assert conf.augment.lateral_m == 3.5 and conf.augment.longitudinal_m == 1.5
    # the windows along the road are the build's to widen from the dashes it measures
    assert keyframes.windows_from_dashes and keyframes.prior_search_x_m is None
    assert keyframes.search.search_x_m == 1.5 and keyframes.search.along_window_m == 1.5
    kitti = build_conf(load_suite(SUITES / "kitti00-weathers.json"), "base", (), None)
    assert kitti.fine_pose.keyframes.behind_first is False
    photometric = kitti.segmenter.photometric  # three levels down: the one key set, its siblings the preset's
    assert photometric.surface_p == 0.8 and kitti.segmenter.epochs == 18
    assert photometric.shade_p == 0.0 and photometric.gamma == conf.segmenter.photometric.gamma


def test_vote_prefers_the_node_with_most_weight():
    rows = np.array([[3, 5, 5, 5, 5], [3, 5, 5, 5, 3], [4, -1, -1, -1, -1]])
    # weights 1, 1/2, 1/3, 1/4, 1/5: 5 outvotes the nearest row (1.28 > 1), but not 3 + 1/5 (1.08 < 1.2)
    assert vote_nodes(rows).tolist() == [5, 3, 4]
    assert vote_nodes(np.array([[7, 8]])).tolist() == [7]  # 1 vs 1/2


def test_prior_region_keeps_reachable_nodes_only():
    nodes = np.array([[0.0, 0.0, 0.0], [20.0, 0.0, 0.0], [200.0, 0.0, 0.0], [10.0, 0.0, np.pi]])
    cov = np.diag([4.0, 4.0, 0.01])
    allowed = nodes_in_prior(nodes, np.array([5.0, 0.0, 0.0]), cov, reach_m=20.0, reach_rad=np.deg2rad(30))
    assert allowed.tolist() == [0, 1]  # the far node and the one facing the other way are out
    wide = nodes_in_prior(nodes, np.array([5.0, 0.0, 0.0]), np.diag([1e5, 1e5, 0.01]), 20.0, np.deg2rad(30))
    assert 2 in wide.tolist()


def test_cache_entries_are_whole(tiny_eval):
    cache, _, _ = tiny_eval
    assert not list(cache.rglob("*.tmp*"))
    for d in (cache / "drives").iterdir():
        assert (d / "sim.json").is_file()
    assert all(p.with_suffix(".json").is_file() for p in (cache / "sbev").glob("*.npy"))


def test_cached_sbevs_are_keyed_by_the_segmenters_config_too(tiny_eval):
    """Two maps with the same segmenter file but another input size or normalisation label
    frames differently: their S-BEVs never share a cache entry."""
    import dataclasses

    from sbev.bundle import load_bundle
    from sbev.evaluation.cache import sbev_key

    cache, _, _ = tiny_eval
    bundle = load_bundle(next((cache / "bundles").glob("*.tar.gz")))
    drives = sorted((cache / "drives").iterdir())
    keys = {sbev_key(d, bundle, (), "ins", "query") for d in drives}
    assert keys <= {p.stem for p in (cache / "sbev").glob("*.npy")}  # the eval's own entries
    m = bundle.manifest
    other = dataclasses.replace(
        bundle, manifest=m.model_copy(update={"segmenter_config": {**m.segmenter_config, "input_size_hw": [32, 64]}})
    )
    assert sbev_key(drives[0], other, (), "ins", "query") != sbev_key(drives[0], bundle, (), "ins", "query")
    # with the labels oracle the segmenter makes nothing: its config is no part of the key
    labels = ("labels",)
    assert sbev_key(drives[0], other, labels, "ins", "query") == sbev_key(drives[0], bundle, labels, "ins", "query")
    unsegmented = dataclasses.replace(bundle, manifest=m.model_copy(update={"segmenter_config": None}))
    with pytest.raises(ConfigError, match="no segmenter"):
        sbev_key(drives[0], unsegmented, (), "ins", "query")


def test_queries_and_the_maps_own_frames_are_cached_apart(tiny_eval):
    """The map's frames and the queries' go through different stereo settings (the queries' cut): the
    eval computed and cached both sides of the mapping drive, under different keys; a map that gives its
    queries no settings of their own (built before they existed) shares one entry."""
    import dataclasses

    from sbev.bundle import load_bundle
    from sbev.evaluation.cache import sbev_key

    cache, out, _ = tiny_eval
    bundle = load_bundle(next((cache / "bundles").glob("*.tar.gz")))
    m = bundle.manifest
    assert m.stereo_config("map").wls_min_confidence == 0.0
    assert m.stereo_config("query").wls_min_confidence == m.training["query_wls_min_confidence"] > 0
    mapping = Path(json.loads((out / "results.json").read_text())["config"]["drives"]["map"][0])
    cached = {p.stem for p in (cache / "sbev").glob("*.npy")}
    as_map, as_query = (sbev_key(mapping, bundle, (), "auto", side) for side in ("map", "query"))
    assert as_map in cached and as_map != as_query
    assert sbev_key(mapping, bundle, (), "ins", "query") in cached  # the same-run test's frames
    older = dataclasses.replace(bundle, manifest=m.model_copy(update={"query_stereo": None}))
    assert older.manifest.stereo_config("query") == m.stereo_config("map")
    assert sbev_key(mapping, older, (), "auto", "query") == as_map
    with pytest.raises(BundleError, match="map or query"):
        m.stereo_config("both")


def test_a_node_accuracy_just_short_of_its_target_says_by_how_much():
    from sbev.evaluation.report import shortfalls

    suite = load_suite(SUITES / "tiny.json")
    results = {"tests": {"fog": {"node_accuracy": 0.98992, "lane": 0, "weather": "fog"}}, "baselines": {}}
    (line,) = shortfalls(suite, results)
    assert "98.99%" in line and "short by 0.01 points" in line, line


def test_a_suite_can_test_another_rig_and_teach_the_segmenter_its_view(tmp_path):
    """A robot's test on a car's map: simulated as a robot (on the sidewalk, no lane), scored
    against the other lane's target; segmenter drives parse as drives."""
    from sbev.evaluation.report import shortfalls
    from sbev.evaluation.runner import sim_config

    suite = json.loads((SUITES / "tiny.json").read_text())
    suite["tests"].append({"name": "robot-rain", "vehicle": "R1", "rig": "robot", "lane": 1, "weather": "rain"})
    suite["segmenter_drives"] = [{"vehicle": "R2", "rig": "robot", "start_m": 60}]
    path = tmp_path / "suite.json"
    path.write_text(json.dumps(suite))
    s = load_suite(path)
    robot = sim_config(s, s.tests[-1].drive())
    assert robot.rig == "robot" and robot.lane is None and robot.weather == "rain"
    car = sim_config(s, s.tests[2].drive())
    assert car.rig == "car" and car.lane == 1
    taught = sim_config(s, s.segmenter_drives[0])
    assert taught.rig == "robot" and taught.start_m == 60 and taught.weather == "clone"
    row = {"node_accuracy": 0.96, "lane": None, "weather": "rain"}
    assert shortfalls(s, {"tests": {"robot-rain": {**row, "rig": "robot"}}, "baselines": {}}) == []  # 95 %
    (line,) = shortfalls(s, {"tests": {"car-rain": {**row, "rig": "car"}}, "baselines": {}})
    assert "target 99%" in line


def test_the_route_plot_is_drawn_at_the_tests_scale_not_the_maps(tmp_path, monkeypatch):
    from types import SimpleNamespace

    from sbev.evaluation import plots

    truth = np.stack([np.full(51, 100.0), np.arange(51.0), np.full(51, np.pi / 2)], axis=1)  # 50 m north
    raw = truth + [3.0, 0.0, 0.0]
    raw[::10] = np.nan  # frames with no measurement are not drawn and do not widen the view
    nodes = np.stack(np.meshgrid(np.arange(-300.0, 301, 20), [0.0, 400.0]), axis=-1).reshape(-1, 2)
    run = SimpleNamespace(scored=np.arange(51), truth_map=truth, replay=SimpleNamespace(pose_raw=raw, pose_fused=truth))
    drawn = {}
    monkeypatch.setattr(plots, "save_figure", lambda fig, path: drawn.update(fig=fig, path=path))
    plots.plot_route(tmp_path / "r.png", run, nodes, "t")
    view = np.array([drawn["fig"].axes[0].get_xlim(), drawn["fig"].axes[0].get_ylim()])
    assert view[0, 0] <= 100.0 - 5.0 and view[0, 1] >= 103.0 + 5.0  # truth and estimates, with a margin
    assert view[1, 0] <= -5.0 and view[1, 1] >= 55.0
    assert view[0, 1] - view[0, 0] < 100.0 and view[1, 1] - view[1, 0] < 100.0  # not the 600 x 400 m map
    np.testing.assert_allclose(plots.route_view(np.array([[0.0, 0.0], [np.nan, 5.0]])), [[-5, 5], [-5, 5]])
