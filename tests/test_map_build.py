"""Map building end to end on a tiny synthetic drive, and the bundle's validation."""

import hashlib
import json
import re
import shutil
import tarfile

import numpy as np
import pytest

from models import build as build_mod
from models.build import BuildError, main, split_frames
from models.config import resolve
from sbev.bundle import BundleError, load_bundle
from sbev.datasets import open_drive
from sbev.errors import BevError, ConfigError, SbevError
from sbev.geometry import angle_diff, se2_relative
from sbev.localizer import Localizer, LocalizerOptions, prior_window
from sbev.pipeline import drive_sbevs
from sbev.register import KeyframeConfig
from sbev.segmentation import OnnxSegmenter, OnnxSegmenterConfig
from sbev.sim.run import simulate
from sbev.sim.scene import SimConfig
from tests.test_cli import sbev


@pytest.fixture(scope="module")
def drive(tiny_drive):
    return tiny_drive


@pytest.fixture(scope="module")
def bundle_path(tiny_bundle):
    return tiny_bundle


def test_an_archive_is_extracted_for_as_long_as_its_bundle_lives(bundle_path):
    import gc

    bundle = load_bundle(bundle_path)
    root = bundle.root
    assert bundle_path.is_file() and root != bundle_path and (root / "manifest.json").is_file()
    del bundle
    gc.collect()
    assert not root.exists()


def test_tiny_bundle_localizes_held_out_frames(drive, bundle_path):
    bundle = load_bundle(bundle_path)
    m = bundle.manifest
    assert m.metrics["encoder_onnx_max_abs_diff"] < 1e-4 and m.metrics["regressor_onnx_max_abs_diff"] < 1e-4
    assert m.metrics["segmenter_onnx_max_abs_diff"] < 1e-4
    assert m.training["preset"] == "tiny" and m.training["bev"]["size_px"] == 64  # resolved config saved
    # the paper's same-run test, redone from the files alone: held-out frames through the camera pipeline
    frames = split_frames([drive], resolve("tiny"))
    d = open_drive(drive)
    seg = OnnxSegmenter(
        OnnxSegmenterConfig.model_validate({**m.segmenter_config, "model_path": bundle.path(m.segmenter.file)})
    )
    sbev = np.stack([r for _, r in drive_sbevs(d, m.bev_spec, seg, "stereo")])
    test = np.nonzero(~frames.train)[0]
    truth = se2_relative(bundle.nodes_map[frames.node[test]], d.poses_map[test])
    assert m.fine_pose.method == "register" and "register" in m.fine_pose_covariance
    kf_rasters, kf_poses = bundle.keyframes()
    train_poses = frames.poses_map[frames.train]
    # training frames only, metres apart: a held-out frame is never its own reference
    assert len(kf_rasters) == len(kf_poses) > 5
    assert all(np.min(np.abs(train_poses - p).sum(axis=1)) < 1e-9 for p in kf_poses)
    kc = m.fine_pose.keyframes
    apart = np.hypot(*np.diff(kf_poses[:, :2], axis=0).T) >= kc.spacing_m - 1e-9
    turned = np.abs(angle_diff(kf_poses[1:, 2], kf_poses[:-1, 2])) >= np.deg2rad(kc.spacing_deg) - 1e-9
    assert np.all(apart | turned)
    for method, suffix in (("regressor", ""), ("register", "_register")):
        loc = Localizer(bundle, options=LocalizerOptions(fine_pose=method))
        meas = loc.localize_batch(sbev[test])
        pred = np.array([x.node for x in meas])
        accuracy = np.mean(pred == frames.node[test])
        assert accuracy > 0.9
        assert accuracy == pytest.approx(m.metrics[f"node_accuracy{suffix}"], abs=0.03)  # ONNX agrees with torch
        fine = loc.fine_given_node(frames.node[test], loc.encode(sbev[test]), sbev[test])
        mae_x, mae_y = np.abs(fine[:, 0] - truth[:, 0]).mean(), np.abs(fine[:, 1] - truth[:, 1]).mean()
        mae_theta = np.rad2deg(np.abs(angle_diff(fine[:, 2], truth[:, 2])).mean())
        assert mae_x == pytest.approx(m.metrics[f"mae_x_m{suffix}"], abs=0.05)
        assert mae_y < 1.0 and mae_theta < 5.0 and mae_x < np.abs(truth[:, 0]).mean()  # better than guessing the node
        glob = np.array([x.pose_map for x in meas])
        assert np.median(np.linalg.norm(glob[:, :2] - d.poses_map[test, :2], axis=1)) < 3.0
        if method == "register":
            assert loc.refiner is not None  # the second step, against keyframes
            assert all(x.score is not None for x in meas)
            assert mae_x < m.metrics["mae_x_m"]  # registration refines the regressor's guess
        assert all(np.isfinite(x.distance) for x in meas)  # JSON answers carry it: never NaN
        # what tracking compares a sparse S-BEV with, whichever the fine pose
        assert loc.map_filled_share == pytest.approx(np.median((kf_rasters > 0).mean(axis=(1, 2))))
    # a confident prior (what a tracking filter gives): straight to the keyframes near it, no node step
    loc = Localizer(bundle)
    prior = d.poses_map[test] + np.array([0.4, -0.3, np.deg2rad(0.5)])
    cov = np.tile(np.diag([0.2**2, 0.2**2, np.deg2rad(0.3) ** 2]), (len(test), 1, 1))
    calls = []
    node_step = loc.registrar.register_best
    loc.registrar.register_best = lambda *a, **k: calls.append(1) or node_step(*a, **k)
    emb = loc.encode(sbev[test])
    direct = loc.measure(emb, 1, None, sbev[test], prior, cov, 3.0, direct=True)
    used = np.array([x.direct for x in direct])
    assert used.mean() > 0.8 and len(calls) == (~used).sum()  # the node step only where direct fell back
    # given no embeddings, the localizer encodes only the rows the node step needs
    encoded = []
    encode = loc.encode
    loc.encode = lambda r: encoded.append(len(r)) or encode(r)
    lazy = loc.measure(None, 1, None, sbev[test], prior, cov, 3.0, direct=True)
    assert sum(encoded) == (~used).sum() < len(test)
    assert np.array_equal([x.pose_map for x in lazy], [x.pose_map for x in direct])
    assert all(np.isnan(x.distance) and not x.candidates for x in lazy if x.direct)  # not retrieved
    assert all(np.isfinite(x.distance) and x.candidates for x in lazy if not x.direct)
    assert all(np.isfinite(x.spread_long_m) == x.direct for x in lazy)  # the spread sets a direct one's sigma
    want, scores, _ = loc.refiner.register(sbev[test], prior, prior_window(prior[:, 2], cov, 3.0))
    assert np.allclose(np.array([x.pose_map for x in direct])[used], want[used])
    err = np.linalg.norm(np.array([x.pose_map for x in direct])[:, :2] - d.poses_map[test, :2], axis=1)
    assert np.median(err) < np.hypot(0.4, 0.3)  # better than the prior it started from
    assert np.mean([x.node for x in direct] == frames.node[test]) > 0.9


def test_keyframes_are_kept_by_distance_and_by_turn():
    # 0.5 m steps: 10 m straight, then a corner turning 5 degrees a step; a held-out frame is never kept
    heading = np.concatenate([np.zeros(20), np.deg2rad(5.0) * np.arange(1, 13)])
    xy = np.cumsum(0.5 * np.stack([np.cos(heading), np.sin(heading)], axis=1), axis=0)
    poses = np.column_stack([xy, heading])
    train = np.ones(len(poses), bool)
    train[25] = False
    n = len(poses)
    frames = build_mod.Frames(np.zeros(n, int), np.arange(n), poses, np.zeros(n, int), train)
    by_distance = build_mod._keyframes(frames, KeyframeConfig(spacing_m=2.0, spacing_deg=0.0))
    assert list(by_distance[:5]) == [0, 4, 8, 12, 16]  # every fourth along the straight
    both = build_mod._keyframes(frames, KeyframeConfig(spacing_m=2.0, spacing_deg=4.0))
    corner = both[both >= 20]
    assert list(corner) == [20, 21, 22, 23, 24, 26, 27, 28, 29, 30, 31]  # every step turns 5 degrees; 25 is held out
    assert list(both[:5]) == [0, 4, 8, 12, 16]  # the straight as before
    assert len(build_mod._keyframes(frames, KeyframeConfig(spacing_m=0.0))) == 0  # none asked for


def test_the_segmenters_class_weights_lift_thin_classes_and_keep_the_mean_pixel_at_one():
    # four classes: 0 covers 90 % of the pixels, 1 9 %, 2 (a pole) 1 %, 3 none
    labels = np.repeat(np.array([0, 1, 2], np.uint8), [900, 90, 10]).reshape(10, 100)
    share = np.array([0.9, 0.09, 0.01, 0.0])
    alike = build_mod.class_weights(labels, 4, 0.0, 10.0)
    assert alike.tolist() == [1.0, 1.0, 1.0, 0.0]  # the plain loss; an absent class weighs nothing
    w = build_mod.class_weights(labels, 4, 0.5, 10.0)
    assert w[2] > w[1] > w[0] and w[3] == 0.0
    assert w[2] / w[0] == pytest.approx(np.sqrt(0.9 / 0.01), rel=1e-5)  # inverse square root of the share
    assert float((w * share).sum()) == pytest.approx(1.0, rel=1e-5)  # the mean pixel weighs 1
    capped = build_mod.class_weights(labels, 4, 1.0, 5.0)
    assert capped.max() == pytest.approx(5.0) and capped[0] < 1.0


def test_build_is_deterministic(drive, bundle_path, tmp_path):
    again = tmp_path / "again"
    main(resolve("tiny"), [drive], again, progress=False)
    with tarfile.open(bundle_path) as tar:
        first = {
            m.name: hashlib.sha256(tar.extractfile(m).read()).hexdigest()
            for m in tar.getmembers()
            if m.name != "manifest.json"
        }
    second = {p.name: hashlib.sha256(p.read_bytes()).hexdigest() for p in again.iterdir() if p.name != "manifest.json"}
    assert first == second


def test_parity_check_refuses_a_mismatch(drive, tmp_path, monkeypatch):
    monkeypatch.setattr(build_mod, "PARITY_TOL", -1.0)  # nothing can pass
    with pytest.raises(BuildError, match="onnxruntime differs from torch"):
        main(resolve("tiny"), [drive], tmp_path / "b.tar.gz", progress=False)
    assert not (tmp_path / "b.tar.gz").exists()


def test_builder_refuses_bad_input_early(drive, tmp_path):
    short = simulate(SimConfig(route="kitti00", seed=7, frames=5), tmp_path / "short", progress=False)
    with pytest.raises(BuildError, match="too short"):
        main(resolve("tiny"), [short], tmp_path / "x.tar.gz", progress=False)
    robot = simulate(SimConfig(route="kitti00", seed=7, rig="robot", frames=12), tmp_path / "robot", progress=False)
    with pytest.raises(BuildError, match="camera"):
        main(resolve("tiny"), [drive, robot], tmp_path / "x.tar.gz", progress=False)
    still = simulate(SimConfig(route="kitti00", seed=7, frames=12, start_m=0), tmp_path / "still", progress=False)
    with pytest.raises(BuildError, match="node"):
        main(resolve("tiny", topo_translation_m=500.0), [still], tmp_path / "x.tar.gz", progress=False)
    nolabels = tmp_path / "nolabels"
    shutil.copytree(drive, nolabels)
    shutil.rmtree(nolabels / "frames" / "classSegmentation")
    with pytest.raises(BuildError, match="segmentation"):
        main(resolve("tiny"), [nolabels], tmp_path / "x.tar.gz", progress=False)
    assert not (tmp_path / "x.tar.gz").exists()


def test_a_segmenter_drive_of_another_rig_trains_the_segmenter_only(drive, bundle_path, tmp_path):
    robot = simulate(SimConfig(route="kitti00", seed=7, rig="robot", frames=12), tmp_path / "robot", progress=False)
    with pytest.raises(ConfigError, match="labels oracle"):  # refused before any training
        main(resolve("tiny", oracle=("labels",)), [drive], tmp_path / "x.tar.gz", segmenter_drive_paths=[robot])
    nolabels = tmp_path / "nolabels"
    shutil.copytree(robot, nolabels)
    shutil.rmtree(nolabels / "frames" / "classSegmentation")
    with pytest.raises(BuildError, match="segmentation"):
        main(resolve("tiny"), [drive], tmp_path / "x.tar.gz", segmenter_drive_paths=[nolabels])
    assert not (tmp_path / "x.tar.gz").exists()
    shutil.rmtree(robot / "frames" / "rgb" / "Camera_1")  # its left images and labels alone are read
    with pytest.raises(SbevError, match="Camera_1"):  # a mapping drive's right images are matched
        main(resolve("tiny"), [robot], tmp_path / "x.tar.gz")
    out = tmp_path / "m.tar.gz"
    sbev("map", "build", drive, "--out", out, "--preset", "tiny", "--segmenter-drive", robot)  # its camera: allowed
    m = load_bundle(out).manifest
    assert m.training["segmenter_drives"] == [str(robot)] and m.training["drives"] == [str(drive)]
    # the car's frames as many as without the robot (tiny: at most 100), the robot's 12 on top
    car = min(resolve("tiny").segmenter.max_frames, int(split_frames([drive], resolve("tiny")).train.sum()))
    assert m.metrics["segmenter_extra_frames"] == 12
    assert m.metrics["segmenter_train_frames"] == car + 12
    assert m.nodes == load_bundle(bundle_path).manifest.nodes  # the map is the car's drive's alone
    r = sbev("map", "inspect", out, "--png", tmp_path / "m.png")
    assert "also trained on 12 frames of 1 segmenter drive(s)" in r.stdout


def extracted(bundle_path, tmp_path):
    root = tmp_path / "b"
    root.mkdir()
    with tarfile.open(bundle_path) as tar:
        tar.extractall(root, filter="data")
    return root


def rewrite_manifest(root, **changes):
    m = json.loads((root / "manifest.json").read_text())
    m.update(changes)
    (root / "manifest.json").write_text(json.dumps(m))
    return m


def refresh_sha(root, name):
    m = json.loads((root / "manifest.json").read_text())
    m["files"][name] = hashlib.sha256((root / name).read_bytes()).hexdigest()
    (root / "manifest.json").write_text(json.dumps(m))


def test_loading_refuses_what_does_not_match(bundle_path, tmp_path):
    root = extracted(bundle_path, tmp_path)
    assert load_bundle(root).manifest.faiss_rows > 0  # intact: fine
    cases = []

    def case(name, mutate, match):
        cases.append((name, mutate, match))

    case(
        "checksum",
        lambda r: (r / "index.faiss").write_bytes((r / "index.faiss").read_bytes()[:-1] + b"\0"),
        "sha256 does not match",
    )
    case("missing", lambda r: (r / "regressor.onnx").unlink(), "differ from the manifest")
    case("version", lambda r: rewrite_manifest(r, format_version=99), "format version 99")
    case("dims", lambda r: rewrite_manifest(r, embedding_dim=7), "manifest says")
    case(
        "faiss",
        lambda r: ((r / "index.faiss").write_bytes(b"garbage"), refresh_sha(r, "index.faiss")),
        "not a FAISS index",
    )
    case(
        "rows",
        lambda r: (
            np.save(
                r / "row_to_node.npy", np.array([999] * json.loads((r / "manifest.json").read_text())["faiss_rows"])
            ),
            refresh_sha(r, "row_to_node.npy"),
        ),
        "node ids",
    )
    case(
        "onnx",
        lambda r: ((r / "encoder.onnx").write_bytes(b"not onnx"), refresh_sha(r, "encoder.onnx")),
        "encoder is not a valid ONNX",
    )
    case(
        "io",
        lambda r: rewrite_manifest(
            r,
            encoder={
                **json.loads((r / "manifest.json").read_text())["encoder"],
                "inputs": [{"name": "nope", "dtype": "float32", "shape": [-1]}],
            },
        ),
        "no input 'nope'",
    )
    case(
        "covariance",
        lambda r: rewrite_manifest(r, measurement_covariance=[[1, 0, 0], [0, -1, 0], [0, 0, 1]]),
        "positive-definite",
    )
    case(
        "register-covariance",
        lambda r: rewrite_manifest(r, fine_pose_covariance={}),
        "no entry in fine_pose_covariance",
    )
    case(
        "register-references",
        lambda r: rewrite_manifest(r, node_average=None),
        "needs node_average",
    )
    case("keyframes-alone", lambda r: rewrite_manifest(r, keyframe_poses=None), "come together")
    case(
        "keyframe-poses",
        lambda r: (np.save(r / "keyframe_poses.npy", np.zeros((1, 3))), refresh_sha(r, "keyframe_poses.npy")),
        "finite poses",
    )
    case(
        "register-bad-covariance",
        lambda r: rewrite_manifest(r, fine_pose_covariance={"register": [[1, 2, 0], [0, 1, 0], [0, 0, 1]]}),
        "fine_pose_covariance.register must be",
    )
    for name, mutate, match in cases:
        work = tmp_path / name
        shutil.copytree(root, work)
        mutate(work)
        with pytest.raises(BundleError, match=match):
            load_bundle(work)


def test_a_map_made_before_registration_localizes_with_its_regressor(bundle_path, tmp_path):
    root = extracted(bundle_path, tmp_path)
    m = json.loads((root / "manifest.json").read_text())
    for key in ("fine_pose", "fine_pose_covariance"):
        m.pop(key)
    (root / "manifest.json").write_text(json.dumps(m))
    bundle = load_bundle(root)
    assert bundle.manifest.fine_pose.method == "regressor"
    loc = Localizer(bundle)
    assert loc.registrar is None and np.allclose(loc.covariance_vehicle, m["measurement_covariance"])
    raster = np.ones((loc.spec.size_px,) * 2, np.uint8)  # filled: a blank one is refused
    assert loc.localize(raster).score is None
    with pytest.raises(BundleError, match="no measurement covariance for fine pose 'register'"):
        Localizer(bundle, options=LocalizerOptions(fine_pose="register"))
    with pytest.raises(BevError, match="fine pose 'nope'"):
        Localizer(bundle, options=LocalizerOptions(fine_pose="nope"))


def test_external_data_and_unsafe_archives_are_refused(bundle_path, tmp_path):
    import onnx

    root = extracted(bundle_path, tmp_path)
    model = onnx.load(str(root / "regressor.onnx"))
    onnx.save_model(
        model,
        str(root / "regressor.onnx"),
        save_as_external_data=True,
        all_tensors_to_one_file=True,
        location="weights.bin",
        size_threshold=0,
    )
    (root / "weights.bin").unlink()
    refresh_sha(root, "regressor.onnx")
    with pytest.raises(BundleError, match="external data"):
        load_bundle(root)
    evil = tmp_path / "evil.tar.gz"
    with tarfile.open(evil, "w:gz") as tar:
        (tmp_path / "x").write_text("x")
        tar.add(tmp_path / "x", arcname="../escape")
    with pytest.raises(BundleError, match="not a plain file name"):
        load_bundle(evil)
    link = tmp_path / "link.tar.gz"
    with tarfile.open(link, "w:gz") as tar:
        info = tarfile.TarInfo("manifest.json")
        info.type = tarfile.SYMTYPE
        info.linkname = "/etc/passwd"
        tar.addfile(info)
    with pytest.raises(BundleError, match="not a regular file"):
        load_bundle(link)
    (tmp_path / "junk.tar.gz").write_bytes(b"junk")
    with pytest.raises(BundleError, match="not a readable tar"):
        load_bundle(tmp_path / "junk.tar.gz")
    assert not (tmp_path.parent / "escape").exists()


def test_inspect_and_segeval_commands(bundle_path, drive, tmp_path):
    r = sbev("map", "inspect", bundle_path, "--png", tmp_path / "map.png")
    assert "valid" in r.stdout and "nodes" in r.stdout and (tmp_path / "map.png").stat().st_size > 10000
    assert re.search(r"fine pose: register, \d+ keyframes", r.stdout) and "held-out node_accuracy" in r.stdout
    # what the build measured of the road's dashes, and the windows it left
    assert re.search(r"up to [\d.]+ m from a prior and [\d.]+ m by the dashes \(the build (measured|found)", r.stdout)
    # the map's frames keep every stereo pixel; queries cut the doubtful ones (the build's default)
    assert "WLS confidence cut 0 on the map's frames, 0.5 on queries" in r.stdout
    fog = simulate(
        SimConfig(route="kitti00", seed=7, vehicle="V1", weather="fog", frames=20), tmp_path / "fog", progress=False
    )
    r = sbev("map", "segeval", bundle_path, drive, fog, "--every", "10", "--json", tmp_path / "seg.json", check=False)
    assert r.returncode == 0, r.stderr
    table = json.loads((tmp_path / "seg.json").read_text())
    seen, unseen = table[str(drive)], table[str(fog)]
    assert seen["weather"] == "clone" and unseen["weather"] == "fog"
    assert 0.15 < seen["miou"] <= 1.0 and seen["pixel_accuracy"] > 0.6 and 0.0 <= unseen["miou"] <= 1.0
    r = sbev("map", "build", tmp_path / "nothing", "--out", tmp_path / "x.tar.gz", "--preset", "tiny", check=False)
    assert r.returncode == 1 and "not found" in r.stderr


def test_external_onnx_segmenter_goes_into_the_bundle(drive, tmp_path):
    from models.config import AutoencoderConf, RegressorConf
    from sbev.labels import CITYSCAPES_NAMES
    from tests.test_segmentation import conv_segmenter

    weights = np.zeros((19, 3))
    weights[CITYSCAPES_NAMES.index("road"), :] = 1.0  # a "model" that calls everything road
    conv_segmenter(tmp_path / "city.onnx", weights)
    (tmp_path / "city.json").write_text(json.dumps({"model_path": "city.onnx", "label_set": "cityscapes"}))
    quick = resolve(
        "tiny",
        segmenter_config=tmp_path / "city.json",
        autoencoder=AutoencoderConf(width=8, latent_channels=16, epochs=1, samples_per_node=4),
        regressor=RegressorConf(hidden=32, epochs=2, samples_per_node=4),
    )
    out = tmp_path / "ext"
    main(quick, [drive], out, progress=False)
    m = load_bundle(out).manifest
    assert m.segmenter is not None and m.segmenter.inputs[0].name == "image"
    assert m.segmenter_config["label_set"] == "cityscapes" and m.segmenter_config["model_path"] == "segmenter.onnx"
    assert "segmenter_train_frames" not in m.metrics  # not trained: the user's model
    assert (load_bundle(out).node_average() == 1).mean() > 0.05  # everything it saw was 'road'


def held_out_sbevs(drive, bundle_path, pick):
    """The bundle, the drive, its split and the S-BEVs (through the camera pipeline) of the
    held-out frames ``pick(split, drive, held_out_ids)`` chooses, and those ids."""
    bundle = load_bundle(bundle_path)
    m = bundle.manifest
    frames = split_frames([drive], resolve("tiny"))
    d = open_drive(drive)
    seg = OnnxSegmenter(
        OnnxSegmenterConfig.model_validate({**m.segmenter_config, "model_path": bundle.path(m.segmenter.file)})
    )
    test = pick(frames, d, np.nonzero(~frames.train)[0])
    span = range(max(0, int(test[0]) - 5), int(test[-1]) + 1)  # a few frames before, to accumulate
    sbev = np.stack([r for i, r in drive_sbevs(d, m.bev_spec, seg, "stereo", frames=span) if i in set(test.tolist())])
    return bundle, d, frames, test, sbev


def test_a_prior_that_knows_no_heading_seeds_the_position_only(drive, bundle_path):
    # a filter started from a GNSS fix: position known to metres, heading 0 with a sigma of pi.
    # Seeded with that heading, registration searched a few degrees around 0, and a car past a
    # corner was matched to the street before it.
    past_corner = lambda _f, d, ids: ids[np.abs(d.poses_map[ids, 2]) > np.deg2rad(30.0)][:8]  # noqa: E731
    bundle, d, _, test, sbev = held_out_sbevs(drive, bundle_path, past_corner)
    assert len(test) >= 5
    loc = Localizer(bundle)
    prior = np.column_stack([d.poses_map[test, :2] + [1.5, -1.0], np.zeros(len(test))])
    cov = np.tile(np.diag([10.0**2, 10.0**2, np.pi**2]), (len(test), 1, 1))
    meas = loc.measure(loc.encode(sbev), 1, None, sbev, prior, cov, 3.0)
    heading_err = np.rad2deg(np.abs(angle_diff(np.array([x.pose_map[2] for x in meas]), d.poses_map[test, 2])))
    assert np.median(heading_err) < 5.0
    # the same prior with a confident heading is trusted: its window stays around heading 0
    tight = cov.copy()
    tight[:, 2, 2] = np.deg2rad(0.5) ** 2
    held = loc.measure(loc.encode(sbev), 1, None, sbev, prior, tight, 3.0)
    assert np.median(np.rad2deg(np.abs([x.pose_map[2] for x in held]))) < 5.0


def test_a_prior_registers_against_the_node_under_it_when_retrieval_picks_one_far_off(drive, bundle_path):
    # highway, fog, the first frames: retrieval voted a node 40 m ahead of a GNSS prior; registered
    # from the prior against that node's reference, the query overlapped nothing (score 0), the
    # window's edge was taken for a pose, and two such frames agreed and anchored the filter.
    one_node = lambda f, _d, ids: ids[f.node[ids] == np.bincount(f.node[ids]).argmax()][:6]  # noqa: E731
    bundle, d, frames, near, sbev = held_out_sbevs(drive, bundle_path, one_node)
    node = int(frames.node[near[0]])
    far = int(np.argmax(np.linalg.norm(bundle.nodes_map[:, :2] - bundle.nodes_map[node, :2], axis=1)))
    loc = Localizer(bundle)
    prior = d.poses_map[near] + np.array([1.0, -0.5, np.deg2rad(1.0)])
    cov = np.tile(np.diag([2.0**2, 2.0**2, np.deg2rad(2.0) ** 2]), (len(near), 1, 1))
    meas = loc.measure(loc.encode(sbev), 1, np.array([far]), sbev, prior, cov, 3.0)  # retrieval can give only `far`
    err_m = np.linalg.norm(np.array([x.pose_map[:2] for x in meas]) - d.poses_map[near, :2], axis=1)
    assert np.median(err_m) < 1.0 and all(x.score > 0 for x in meas)
    assert all(x.node != far for x in meas)


def test_build_settings_merge_into_the_preset_at_every_depth():
    highway = {
        "topo_translation_m": 40.0,
        "fine_pose": {"keyframes": {"prior_search_x_m": 3.0, "search": {"along_window_m": 3.0}}},
    }
    conf = resolve("tiny", highway, seed=3)
    kf = conf.fine_pose.keyframes
    assert conf.topo_translation_m == 40.0 and conf.seed == 3 and conf.bev.size_px == 64  # the preset's raster kept
    assert kf.prior_search_x_m == 3.0 and kf.search.along_window_m == 3.0
    assert kf.search.search_x_m == 1.5 and kf.candidates == 2  # the keyframes' own defaults, not RegisterConfig's


def test_map_build_takes_its_settings_from_a_file_and_names_a_bad_one(tmp_path, monkeypatch, capsys):
    from sbev.cli.mapping import run_build

    built = {}
    metrics = {"heldout_frames": 1, "node_accuracy": 1.0, "mae_x_m": 0.0, "mae_y_m": 0.0, "mae_theta_deg": 0.0}
    metrics["dash_period_m"] = 12.0

    def build(conf, drives, out, segmenter_drive_paths=()):  # stands in for training: what reached it is the point
        built["conf"], built["segmenter_drives"] = conf, segmenter_drive_paths
        return {"metrics": metrics, "timings_s": {"total_s": 0.0}, "nodes": 1, "frames": 1}

    monkeypatch.setattr(build_mod, "main", build)
    settings = tmp_path / "highway.json"
    settings.write_text(json.dumps({"fine_pose": {"keyframes": {"behind_first": True, "candidates": 1}}}))
    run_build([tmp_path], tmp_path / "m.tar.gz", "tiny", "base", 0, "cpu", (), None, settings)
    kf = built["conf"].fine_pose.keyframes
    assert kf.behind_first is True and kf.candidates == 1 and kf.fuse_share == 0.8
    assert "the build measured the dashes repeating every 12.0 m" in capsys.readouterr().out
    for text, message in (
        (None, "build settings file not found"),
        ("{", "not valid JSON"),
        ("[1]", "must be a JSON object"),
        ('{"fine_pose": {"keyframes": {"prior_search_xm": 3}}}', "fine_pose.keyframes.prior_search_xm"),
        ('{"fine_pose": {"keyframes": {"prior_search_x_m": -1}}}', "greater than 0"),
    ):
        path = tmp_path / "bad.json"
        path.unlink(missing_ok=True)
        if text is not None:
            path.write_text(text)
        r = sbev("map", "build", tmp_path, "--out", tmp_path / "x.tar.gz", "--build", path, check=False)
        assert r.returncode == 1 and message in r.stderr and r.stderr.strip().count("\n") == 0, r.stderr
        assert str(path) in r.stderr
    assert not (tmp_path / "x.tar.gz").exists()
