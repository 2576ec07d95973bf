"""``sbev eval SUITE.json --out DIR``: drives (simulated or cached), maps (built or cached), every
test through the deployed camera pipeline, the filter, the retrieval options, the ablations and
the baselines; then ``results.json``, ``report.md`` and the plots.
"""

from __future__ import annotations

import json
import time
from dataclasses import asdict, dataclass
from pathlib import Path

import numpy as np

from sbev.bundle import Bundle, load_bundle
from sbev.datasets import open_drive
from sbev.datasets.drive import Drive
from sbev.errors import ConfigError
from sbev.evaluation import baselines as bl
from sbev.evaluation.cache import build_map, bundle_sbevs, default_cache_dir, simulated_drive
from sbev.evaluation.metrics import end_to_end, fine_errors, gnss_errors, node_accuracy
from sbev.evaluation.replay import Replay, replay
from sbev.evaluation.suite import DriveSpec, Suite
from sbev.filter import FilterConfig
from sbev.geometry import se2_relative
from sbev.io import atomic_write_json
from sbev.localizer import Localizer
from sbev.provenance import software
from sbev.sim.scene import SimConfig
from sbev.topo import TopoConfig, TopoMap
from sbev.tracking import TrackConfig

RETRIEVAL_ROWS = {
    "nn": TrackConfig(vote_k=1, gated=False),
    "vote": TrackConfig(vote_k=5, gated=False),
    "gated": TrackConfig(vote_k=1, gated=True),
    "gated+vote": TrackConfig(vote_k=5, gated=True),
}


def _log(progress: bool, text: str) -> None:
    if progress:
        print(text, flush=True)


def sim_config(suite: Suite, spec: DriveSpec) -> SimConfig:
    w = suite.world
    rig = spec.rig or suite.rig
    return SimConfig(
        route=w.route,
        seed=w.seed,
        vehicle=spec.vehicle,
        lane=spec.lane if rig == "car" else None,
        rig=rig,
        weather=spec.weather,
        resolution=suite.resolution,
        start_m=spec.start_m if spec.start_m is not None else w.start_m,
        length_m=spec.length_m if spec.length_m is not None else w.length_m,
        world=w.kind,
        lanes=w.lanes,
        lane_changes=spec.lane_changes,
        fps=suite.fps,
    )


def build_conf(suite: Suite, ablation: str, oracle: tuple[str, ...], segmenter: Path | None):
    """The map-building config a suite's map (of ``ablation``, on ground truth where ``oracle``
    says, with ``segmenter`` instead of training one) is built with: its preset and its overrides."""
    try:
        from models.config import resolve
    except ImportError as exc:
        raise ConfigError(f"sbev eval builds maps: install the training extras ({exc})") from None
    return resolve(
        suite.preset, suite.build, ablation=ablation, seed=suite.seed, oracle=oracle, segmenter_config=segmenter
    )


def shared_segmenter(cache: Path, bundle: Bundle) -> Path | None:
    """The base map's segmenter as a config file, so the ablations' maps see the same S-BEVs."""
    import shutil

    m = bundle.manifest
    if m.segmenter is None or m.segmenter_config is None:
        return None
    sha = m.files[m.segmenter.file]
    folder = cache / "segmenters" / sha[:20]
    conf_path = folder / "segmenter.json"
    if not conf_path.is_file():
        folder.mkdir(parents=True, exist_ok=True)
        shutil.copyfile(bundle.path(m.segmenter.file), folder / "segmenter.onnx")
        atomic_write_json(conf_path, {**m.segmenter_config, "model_path": str((folder / "segmenter.onnx").resolve())})
    return conf_path


@dataclass
class TestData:
    name: str
    drive: Drive
    path: Path
    scored: np.ndarray  # frame ids the metrics use
    lane: int | None
    weather: str
    rig: str


@dataclass
class TestRun:
    metrics: dict
    replay: Replay
    truth_map: np.ndarray
    scored: np.ndarray


def _metrics(truth: np.ndarray, true_node: np.ndarray, run: Replay, scored: np.ndarray) -> dict:
    return {
        "frames": int(len(scored)),
        "node_accuracy": node_accuracy(run.node[scored], true_node[scored]),
        **end_to_end("raw", truth[scored], run.pose_raw[scored]),
        **end_to_end("fused", truth[scored], run.pose_fused[scored]),
        "gated_out_share": float(1.0 - run.accepted[scored][run.node[scored] >= 0].mean())
        if (run.node[scored] >= 0).any()
        else None,
    }


def _gnss_metrics(drive: Drive, truth: np.ndarray, scored: np.ndarray) -> dict:
    if drive.gnss is None:
        return {"gnss_mae_lat_m": None, "gnss_mae_long_m": None}
    keep = np.isin(drive.gnss.frame, scored)
    return gnss_errors(truth, drive.gnss.frame[keep].astype(int), drive.gnss.xy_m[keep])


def evaluate_test(
    cache: Path,
    bundle: Bundle,
    localizer: Localizer,
    test: TestData,
    track: TrackConfig,
    oracle,
    rows: bool,
    progress,
    workers: int = 1,
) -> tuple[TestRun, dict, np.ndarray]:
    """The main row of one test (and its retrieval rows); returns the run, the rows and the S-BEVs.
    The main row runs alone (its server time is reported); Table II and the retrieval rows then
    share ``workers`` threads (the localizer is thread-safe, its FFTs and models release the GIL)."""
    from concurrent.futures import ThreadPoolExecutor

    m = bundle.manifest
    drive = test.drive
    if drive.poses_map is None:
        raise ConfigError(f"test {test.name}: {test.path} has no ground-truth poses to score against")
    truth = drive.poses_map
    rasters, pipeline_ms = bundle_sbevs(cache, test.path, bundle, oracle, "ins", progress, side="query")
    topo = TopoMap(bundle.nodes_map, TopoConfig(**m.topo))
    true_node = topo.assign(truth).node
    scored = test.scored
    run = replay(localizer, drive, track, rasters=rasters, measure_at=scored)
    emb = localizer.encode(rasters[scored])
    all_emb = np.zeros((len(drive), emb.shape[1]), np.float32)
    all_emb[scored] = emb

    def row(conf: TrackConfig) -> dict:
        r = replay(localizer, drive, conf, rasters=rasters, embeddings=all_emb, measure_at=scored)
        return _metrics(truth, true_node, r, scored)

    pool = ThreadPoolExecutor(max(1, workers))
    try:
        fine = pool.submit(localizer.fine_given_node, true_node[scored], emb, rasters[scored])
        pending = {name: pool.submit(row, conf) for name, conf in RETRIEVAL_ROWS.items()} if rows else {}
        retrieval = {name: f.result() for name, f in pending.items()}
        truth_rel = se2_relative(bundle.nodes_map[true_node[scored]], truth[scored])
        metrics = {
            **_metrics(truth, true_node, run, scored),
            **fine_errors(fine.result(), truth_rel),
            **_gnss_metrics(drive, truth, scored),
            "ms_per_frame": float(np.mean(run.ms[scored])),
            "pipeline_ms_per_frame": pipeline_ms,
        }
    finally:  # on Ctrl-C or SIGTERM the rows not started are dropped; running ones finish (threads can't be stopped)
        pool.shutdown(wait=True, cancel_futures=True)
    return TestRun(metrics, run, truth, scored), retrieval, (rasters, true_node)


def _map_frames(cache: Path, bundle: Bundle, map_paths: list[Path], split, progress: bool) -> bl.MapFrames:
    drives = [open_drive(p) for p in map_paths]
    sbev = np.concatenate([bundle_sbevs(cache, p, bundle, (), "auto", progress, side="map")[0] for p in map_paths])
    keep = split.train
    return bl.MapFrames(
        drives, split.drive[keep], split.index[keep], split.poses_map[keep], split.node[keep], sbev[keep]
    )


def run_baselines(
    suite: Suite, cache, bundle, localizer, mapf: bl.MapFrames, test: TestData, truth, true_node, rasters
) -> dict:
    out = {}
    drive, scored = test.drive, test.scored
    for name in suite.baselines:
        if name == "gnss":
            r = replay(localizer, drive, TrackConfig(use_sbev=False), measure_at=scored)
            row = {
                "frames": int(len(scored)),
                "node_accuracy": None,
                **{k.replace("gnss", "raw"): v for k, v in _gnss_metrics(drive, truth, scored).items()},
                **end_to_end("fused", truth[scored], r.pose_fused[scored]),
                "ms_per_frame": float(np.mean(r.ms[scored])),
            }
            out[name] = row
            continue
        frames = scored[:: suite.orb_every] if name == "orb" else scored
        if name == "sbev-pixels":
            b = bl.sbev_pixels(mapf, rasters, frames, len(bundle.manifest.class_names))
        elif name == "rgb-global":
            b = bl.rgb_global(mapf, drive, frames)
        else:
            b = bl.orb(mapf, drive, frames, suite.orb_frames_per_node)
        r = replay(localizer, drive, TrackConfig(), measure_at=frames, external=(b.node, b.pose_map))
        out[name] = {
            **_metrics(truth, true_node, r, frames),
            "ms_per_frame": b.ms_per_frame,
        }
    return out


def held_out_frames(split, drive: int) -> np.ndarray:
    """The frames of map drive ``drive`` that the build held out of training (a same-run test's),
    in order; ``split`` is ``models.build.split_frames``'s table."""
    return np.sort(split.index[(split.drive == drive) & ~split.train])


def main(suite: Suite, out: Path, workers: int = 1, cache: Path | None = None, progress: bool = True) -> dict:
    from models.build import split_frames
    from sbev.evaluation import report

    cache = Path(cache or default_cache_dir())
    out = Path(out)
    t0 = time.perf_counter()
    timings: dict[str, float] = {}
    _log(progress, f"suite {suite.name}: {len(suite.map)} mapping drive(s), {len(suite.tests)} test(s); cache {cache}")
    map_paths = [simulated_drive(cache, sim_config(suite, s), workers, progress) for s in suite.map]
    tests: list[TestData] = []
    base_conf = build_conf(suite, "base", (), None)
    split = split_frames(map_paths, base_conf)
    for t in suite.tests:
        if t.split_of is not None:
            path = map_paths[t.split_of]
            scored = held_out_frames(split, t.split_of)
            sim = sim_config(suite, suite.map[t.split_of])
        else:
            sim = sim_config(suite, t.drive())
            path = simulated_drive(cache, sim, workers, progress)
            scored = None
        drive = open_drive(path)
        tests.append(
            TestData(
                t.name,
                drive,
                path,
                np.arange(len(drive)) if scored is None else scored,
                sim.lane,  # None for a robot: it rides the sidewalk
                sim.weather,
                sim.rig,
            )
        )
    seg_paths = [simulated_drive(cache, sim_config(suite, s), workers, progress) for s in suite.segmenter_drives]
    timings["drives_s"] = time.perf_counter() - t0

    t = time.perf_counter()
    _log(progress, "map: base")
    # the ablations share the base map's segmenter, so what it learnt from the segmenter drives
    base_path = build_map(cache, base_conf, map_paths, progress, seg_paths)
    base = load_bundle(base_path)
    variants: dict[str, tuple[Path, tuple[str, ...]]] = {"base": (base_path, ())}
    seg = shared_segmenter(cache, base)
    for abl in suite.ablations:
        if abl != "base":
            _log(progress, f"map: ablation {abl}")
            variants[abl] = (build_map(cache, build_conf(suite, abl, (), seg), map_paths, progress), ())
    if suite.oracle:
        oracle = tuple(sorted(suite.oracle))
        _log(progress, f"map: oracle {'+'.join(oracle)}")
        variants["oracle:" + "+".join(oracle)] = (
            build_map(cache, build_conf(suite, "base", oracle, None), map_paths, progress),
            oracle,
        )
    timings["maps_s"] = time.perf_counter() - t

    t = time.perf_counter()
    results: dict = {"tests": {}, "fine_pose": {}, "ablations": {}, "baselines": {}, "retrieval": {}, "oracle": {}}
    runs: dict[str, TestRun] = {}
    options = suite.localizer_options()
    loc = Localizer(base, k=max(5, suite.track.vote_k), options=options)
    mapf = _map_frames(cache, base, map_paths, split, progress) if set(suite.baselines) - {"gnss"} else None
    for test in tests:
        _log(progress, f"test {test.name}: {len(test.scored)} frames")
        run, retrieval, (rasters, true_node) = evaluate_test(
            cache, base, loc, test, suite.track, (), suite.retrieval_rows, progress, workers
        )
        results["tests"][test.name] = {**run.metrics, "lane": test.lane, "weather": test.weather, "rig": test.rig}
        runs[test.name] = run
        if retrieval:
            for row, metrics in retrieval.items():
                results["retrieval"].setdefault(row, {})[test.name] = metrics
        for name, metrics in run_baselines(
            suite, cache, base, loc, mapf, test, run.truth_map, true_node, rasters
        ).items():
            results["baselines"].setdefault(name, {})[test.name] = metrics
    if loc.fine_pose != "regressor":  # the paper's fine pose on the same map, as its own row
        reg_loc = Localizer(
            base, k=max(5, suite.track.vote_k), options=options.model_copy(update={"fine_pose": "regressor"})
        )
        results["fine_pose"]["regressor"] = {}
        for test in tests:
            _log(progress, f"fine pose regressor: test {test.name}")
            run, _, _ = evaluate_test(cache, base, reg_loc, test, suite.track, (), False, progress, workers)
            results["fine_pose"]["regressor"][test.name] = run.metrics
    if "base" in suite.ablations:
        results["ablations"]["base"] = {k: dict(v) for k, v in results["tests"].items()}
    for name, (path, oracle) in variants.items():
        if name == "base":
            continue
        bundle = load_bundle(path)
        vloc = Localizer(bundle, k=max(5, suite.track.vote_k), options=options)
        section = results["oracle"] if oracle else results["ablations"]
        section[name.removeprefix("oracle:")] = {}
        for test in tests:
            _log(progress, f"{name}: test {test.name}")
            run, _, _ = evaluate_test(cache, bundle, vloc, test, suite.track, oracle, False, progress, workers)
            section[name.removeprefix("oracle:")][test.name] = run.metrics
    timings["tests_s"] = time.perf_counter() - t
    timings["total_s"] = time.perf_counter() - t0
    results["config"] = {
        "suite": json.loads(suite.model_dump_json()),
        "map_build": json.loads(base_conf.model_dump_json()),
        "filter": asdict(FilterConfig()),  # every replay's (the service's default)
        "bundles": {k: str(v[0]) for k, v in variants.items()},
        "map_nodes": len(base.manifest.nodes),
        "map_frames": int(len(split.node)),
        "drives": {"map": [str(p) for p in map_paths], **{t.name: str(t.path) for t in tests}},
        "timings_s": timings,
        "software": software(),
        # a cached map may have been built elsewhere, by other package builds (sbev.provenance)
        "map_software": base.manifest.training.get("software"),
    }
    out.mkdir(parents=True, exist_ok=True)
    report.write(out, suite, results, runs, base)
    _log(progress, f"wrote {out / 'report.md'}, {out / 'results.json'} ({timings['total_s']:.0f} s)")
    return results
