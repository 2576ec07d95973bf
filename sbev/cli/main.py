"""``sbev``: one command with sub-commands for everything a user runs.

Errors of the library end here as one line on stderr and exit code 1.
"""

from __future__ import annotations

import signal
import sys
from pathlib import Path
from typing import Annotated

import typer
from pydantic import ValidationError

from sbev.errors import SbevError, validation_message
from sbev.register import KeyframeCoarse
from service.errors import ServiceError

app = typer.Typer(
    no_args_is_help=True,
    add_completion=False,
    pretty_exceptions_enable=False,
    help="S-BEV localization: maps, benchmarks, tools.",
)
KeyframeCoarseOption = Annotated[
    KeyframeCoarse,
    typer.Option(help="registration's near step: heading search against each keyframe, or the nearest alone"),
]
KeyframeFillOption = Annotated[
    bool,
    typer.Option(
        "--keyframe-fill/--no-keyframe-fill",
        help="fill the keyframes from those around them where the map's camera rarely sees (sbev.keyframe_fill)",
    ),
]
bench_app = typer.Typer(no_args_is_help=True, help="Measured benchmarks, written as JSON.")
app.add_typer(bench_app, name="bench")
map_app = typer.Typer(no_args_is_help=True, help="Build, inspect and check map bundles.")
app.add_typer(map_app, name="map")


@map_app.command("build")
def map_build_cmd(
    drives: Annotated[list[Path], typer.Argument(help="mapping drives (vKITTI2 or KITTI layout, with poses)")],
    out: Annotated[Path, typer.Option("--out", help="bundle: a .tar.gz, or a directory")],
    preset: Annotated[
        str, typer.Option(help="tiny (tests), demo (1 km in 15 min), paper (the paper's sizes)")
    ] = "demo",
    ablation: Annotated[str, typer.Option(help="base, avg (reconstruct the input) or aug (no augmentation)")] = "base",
    seed: Annotated[int, typer.Option()] = 0,
    device: Annotated[str, typer.Option(help="cpu or cuda")] = "cpu",
    oracle: Annotated[list[str] | None, typer.Option(help="use ground-truth labels and/or depth (repeatable)")] = None,
    segmenter: Annotated[
        Path | None, typer.Option(help="an external ONNX segmenter's config JSON instead of training one")
    ] = None,
    build: Annotated[
        Path | None,
        typer.Option(
            help='JSON of map-building settings merged into the preset at every depth, as a suite\'s "build" '
            "section (a highway's: suites/highway.json)"
        ),
    ] = None,
    segmenter_drive: Annotated[
        list[Path] | None,
        typer.Option(
            help="a labelled drive that only trains the segmenter, of any rig the map will serve, e.g. a robot's "
            "for a map driven by a car (repeatable)"
        ),
    ] = None,
) -> None:
    """Train the segmenter, autoencoder, index and regressor on drives; write a validated bundle."""
    from sbev.cli.mapping import run_build

    run_build(
        drives, out, preset, ablation, seed, device, tuple(oracle or ()), segmenter, build, list(segmenter_drive or ())
    )


@map_app.command("inspect")
def map_inspect_cmd(
    bundle: Annotated[Path, typer.Argument(help="a bundle (.tar.gz or directory)")],
    png: Annotated[Path | None, typer.Option(help="where to draw the map (default: BUNDLE.png)")] = None,
) -> None:
    """Validate a bundle, print its summary and draw its topological map with node-average S-BEVs."""
    from sbev.cli.mapping import run_inspect

    run_inspect(bundle, png)


@map_app.command("segeval")
def map_segeval_cmd(
    bundle: Annotated[Path, typer.Argument(help="a bundle with a segmenter")],
    drives: Annotated[list[Path], typer.Argument(help="drives with label images, e.g. one per weather")],
    every: Annotated[int, typer.Option(min=1, help="use every n-th frame")] = 5,
    json_path: Annotated[Path | None, typer.Option("--json", help="write the table as JSON")] = None,
) -> None:
    """Mean IoU of the bundle's segmenter on each drive (seen and unseen weathers)."""
    from sbev.cli.mapping import run_segeval

    run_segeval(bundle, drives, every, json_path)


def _write_bench(json_path: Path, result: dict) -> None:
    """Every benchmark's JSON names the software and the CPU it measured: the same code reads
    differently on another machine."""
    from sbev.io import atomic_write_json
    from sbev.provenance import software

    atomic_write_json(json_path, {**result, "software": software()})


@bench_app.command("stereo")
def bench_stereo_cmd(
    json_path: Annotated[Path, typer.Option("--json", help="where to write the figures")],
    repeats: Annotated[int, typer.Option(min=1)] = 5,
) -> None:
    """SGBM and SGBM+WLS on the Middlebury 2014 Motorcycle pair, and their speed."""
    from sbev.bench import bench_stereo

    result = bench_stereo(repeats=repeats)
    _write_bench(json_path, result)
    typer.echo(
        f"bad2 sgbm {result['bad2_sgbm']:.4f}  default {result['bad2_default']:.4f}  "
        f"epe {result['epe_default_px']:.3f} px  density {result['density_default']:.3f}  "
        f"{result['ms_motorcycle']:.1f} ms (motorcycle)  {result['ms_kitti_size']:.1f} ms (1242x375) -> {json_path}"
    )


@bench_app.command("bev")
def bench_bev_cmd(
    json_path: Annotated[Path, typer.Option("--json", help="where to write the figures")],
    frames: Annotated[int, typer.Option(min=1)] = 50,
) -> None:
    """Projection, rasterization and 5-frame accumulation of a KITTI-size frame."""
    from sbev.bench import bench_bev

    result = bench_bev(frames=frames)
    _write_bench(json_path, result)
    typer.echo(
        f"{result['ms_per_frame']:.2f} ms per frame median, {result['ms_per_frame_p90']:.2f} ms p90 "
        f"({result['points_per_frame']} points) -> {json_path}"
    )


@bench_app.command("localize")
def bench_localize_cmd(
    json_path: Annotated[Path, typer.Option("--json", help="where to write the figures")],
    map_path: Annotated[Path, typer.Option("--map", help="bundle to localize against")],
    drive: Annotated[Path, typer.Option(help="drive of the map's world (vKITTI2 or KITTI layout)")],
    cache: Annotated[Path | None, typer.Option(help="S-BEV cache, shared with sbev eval")] = None,
    keyframe_coarse: KeyframeCoarseOption = "each",
    keyframe_fill: KeyframeFillOption = True,
) -> None:
    """Server time of one session's S-BEV frames, by step (direct or node step), with the accuracy."""
    from sbev.bench import bench_localize
    from sbev.evaluation.cache import default_cache_dir
    from sbev.localizer import LocalizerOptions

    options = LocalizerOptions.from_flags(keyframe_coarse=keyframe_coarse, keyframe_fill=keyframe_fill)
    result = bench_localize(map_path, drive, cache or default_cache_dir(), options)
    _write_bench(json_path, result)
    acc = result.get("node_accuracy")
    p50 = {k: "-" if result[k]["p50"] is None else f"{result[k]['p50']:.1f} ms" for k in ("ms_direct", "ms_node_step")}
    typer.echo(
        f"{result['ms_per_frame']['p50']:.1f} ms p50, {result['ms_per_frame']['mean']:.1f} mean over "
        f"{result['frames']} frames; direct {result['ms_direct']['frames']} at {p50['ms_direct']} p50, node step "
        f"{result['ms_node_step']['frames']} at {p50['ms_node_step']}"
        + (f"; node accuracy {acc * 100:.2f} %" if acc is not None else "")
        + f" -> {json_path}"
    )


@bench_app.command("service")
def bench_service_cmd(
    json_path: Annotated[Path, typer.Option("--json", help="where to write the figures")],
    map_path: Annotated[
        Path | None, typer.Option("--map", help="bundle to serve (default: the demo map, built if not cached)")
    ] = None,
    drive: Annotated[
        Path | None,
        typer.Option(
            help="drive every session sends, of the map's world (default: a simulated car drive of the demo "
            "world, which the demo map is of)"
        ),
    ] = None,
    sessions: Annotated[int, typer.Option(min=1, help="concurrent S-BEV sessions")] = 16,
    frames: Annotated[
        int,
        typer.Option(
            min=2,
            help="S-BEV frames per session (30 s at 10 Hz: its first frames relocalize, which a vehicle does "
            "once a trip, and a short run weighs them more)",
        ),
    ] = 300,
    stereo_frames: Annotated[int, typer.Option(min=2, help="stereo frames per session")] = 30,
    track_processes: Annotated[
        int | None,
        typer.Option(min=0, help="the server's tracking worker processes (0: its threads; default: the server's)"),
    ] = None,
) -> None:
    """A real server driven by concurrent sessions over HTTP and gRPC: frames/s, p50/p99 latency."""
    from client.bench import bench_service

    if map_path is None or drive is None:
        from sbev.cli.demo import bench_drive, demo_map
        from sbev.evaluation.cache import default_cache_dir

        map_path = map_path or demo_map(default_cache_dir(), "demo", 1000.0, 2)
        drive = drive or bench_drive(default_cache_dir(), max(frames, stereo_frames) + 1, 2)
    result = bench_service(
        map_path, drive, sessions, frames, stereo_frames=stereo_frames, track_processes=track_processes
    )
    _write_bench(json_path, result)
    for r in result["scenarios"]:
        pace = f"at {r['rate_hz_per_session']:.0f} Hz" if r["rate_hz_per_session"] else "saturated"
        typer.echo(
            f"{r['protocol']:5s} {r['kind']:6s} x{r['sessions']:<3d} "
            f"{pace:10s} "
            f"{r['frames_per_s'] or 0:7.1f} frames/s  "
            f"p50 {r['latency_ms_p50'] or 0:7.1f} ms  p99 {r['latency_ms_p99'] or 0:7.1f} ms  "
            f"server p50 {r['server_ms_p50'] or 0:6.1f} ms  accepted {100 * (r['accepted_share'] or 0):3.0f} %  "
            f"direct {100 * (r['direct_share'] or 0):3.0f} %" + (f"  ERRORS {r['errors'][:1]}" if r["errors"] else "")
        )
    if any(r["accepted_share"] is not None and r["accepted_share"] < 0.5 for r in result["scenarios"]):
        typer.echo("warning: the filter accepted under half the measurements: is --drive of the map's world?")
    typer.echo(f"-> {json_path}")


@app.command("bev")
def bev_cmd(
    drive: Annotated[Path, typer.Argument(help="vKITTI2 variation or KITTI sequence folder")],
    out: Annotated[Path, typer.Option("--out", help="output folder")],
    depth: Annotated[str, typer.Option(help="stereo (SGBM+WLS) or gt (oracle depth)")] = "stereo",
    segmenter: Annotated[
        Path | None, typer.Option(help="ONNX segmenter config (JSON); default: the drive's label images")
    ] = None,
    size: Annotated[int, typer.Option(help="raster side in pixels")] = 352,
    m_per_px: Annotated[float, typer.Option(help="metres per pixel")] = 0.1,
    frames_accumulated: Annotated[int, typer.Option(help="current + previous frames")] = 5,
    pixel_stride: Annotated[int, typer.Option(help="project every n-th pixel")] = 1,
    image_scale: Annotated[float, typer.Option(help="stereo matching scale")] = 1.0,
    map_path: Annotated[
        Path | None, typer.Option("--map", help="render in this bundle's spec (overrides the options above)")
    ] = None,
) -> None:
    """Write the S-BEV of every frame: class-id PNG plus a colour preview."""
    from sbev.cli.bev import run_bev

    run_bev(drive, out, depth, segmenter, size, m_per_px, frames_accumulated, pixel_stride, image_scale, map_path)


@app.command("sim")
def sim_cmd(
    action: Annotated[
        str, typer.Argument(help="render (default): write the drive; preview: a contact sheet")
    ] = "render",
    out: Annotated[Path, typer.Option("--out", help="variation folder, or the sheet's PNG for preview")] = ...,
    route: Annotated[
        str, typer.Option(help="kitti00, procedural:urban, procedural:highway, or a TUM/KITTI file")
    ] = "kitti00",
    seed: Annotated[int, typer.Option(help="the world's seed: same seed, same world")] = 0,
    vehicle: Annotated[str, typer.Option(help="vehicle name: seeds its noise, driving and traffic")] = "V1",
    lane: Annotated[int | None, typer.Option(help="lane, 0 = rightmost (cars; robots use the sidewalk)")] = None,
    rig: Annotated[str, typer.Option(help="car or robot")] = "car",
    weather: Annotated[str, typer.Option(help="clone morning overcast fog rain sunset night snow")] = "clone",
    resolution: Annotated[str, typer.Option(help="full or half")] = "half",
    frames: Annotated[int | None, typer.Option(help="number of frames")] = None,
    start_m: Annotated[float, typer.Option(help="start along the route, metres")] = 0.0,
    length_m: Annotated[float | None, typer.Option(help="drive length, metres")] = None,
    world: Annotated[str | None, typer.Option(help="urban or highway (default: from the route)")] = None,
    lanes: Annotated[int | None, typer.Option(help="number of lanes")] = None,
    lane_changes: Annotated[bool, typer.Option(help="change lanes twice during the drive")] = False,
    workers: Annotated[int, typer.Option(min=1, help="processes rendering frames")] = 1,
    frame: Annotated[int, typer.Option(help="preview: which frame")] = 0,
) -> None:
    """Render a synthetic drive in the Virtual KITTI 2 layout (or a preview sheet of one frame)."""
    from sbev.cli.sim import run_sim

    run_sim(
        action,
        out,
        dict(
            route=route,
            seed=seed,
            vehicle=vehicle,
            lane=lane,
            rig=rig,
            weather=weather,
            resolution=resolution,
            frames=frames,
            start_m=start_m,
            length_m=length_m,
            world=world,
            lanes=lanes,
            lane_changes=lane_changes,
        ),
        workers,
        frame,
    )


@bench_app.command("sim")
def bench_sim_cmd(
    json_path: Annotated[Path, typer.Option("--json", help="where to write the figures")],
    frames: Annotated[int, typer.Option(min=2)] = 20,
) -> None:
    """Rendering speed per rig and resolution (frames written), and with two workers."""
    from sbev.sim.bench import bench_sim

    result = bench_sim(frames)
    _write_bench(json_path, result)
    shown = {k: v for k, v in result.items() if k.endswith("fps") or k.startswith("stereo")}
    typer.echo(" ".join(f"{k} {v:.3g}" for k, v in shown.items()) + f" -> {json_path}")


@app.command("topo")
def topo_cmd(
    route: Annotated[str, typer.Argument(help="kitti00, a KITTI poses file or a TUM trajectory")],
    out: Annotated[Path, typer.Option("--out", help="output folder (nodes.json, topo.png)")],
    preset: Annotated[str, typer.Option(help="urban (20 m / 30 deg) or highway (40 m / 30 deg)")] = "urban",
) -> None:
    """Build the topological map of a route and plot it."""
    from sbev.cli.topo import run_topo

    run_topo(route, out, preset)


@app.command("eval")
def eval_cmd(
    suite: Annotated[Path, typer.Argument(help="suite JSON (see suites/)")],
    out: Annotated[Path, typer.Option("--out", help="folder for report.md, results.json, plots/")],
    workers: Annotated[int, typer.Option(min=1, help="processes rendering drives")] = 1,
    cache: Annotated[
        Path | None, typer.Option(help="where drives, maps and S-BEVs are kept (default $SBEV_CACHE or ~/.cache/sbev)")
    ] = None,
) -> None:
    """Run an evaluation suite: drives, map, tests, retrieval options, ablations, baselines, report."""
    from sbev.cli.evaluate import run_eval

    run_eval(suite, out, workers, cache)


@app.command("localize")
def localize_cmd(
    bundle: Annotated[Path, typer.Argument(help="map bundle")],
    drive: Annotated[Path, typer.Argument(help="vKITTI2 variation or KITTI sequence folder")],
    out: Annotated[Path, typer.Option("--out", help="trajectory file (TUM format, .tum or .txt)")],
    use_filter: Annotated[bool, typer.Option("--filter/--no-filter", help="filtered or raw S-BEV poses")] = True,
    gated: Annotated[bool, typer.Option("--gated/--no-gated", help="search only nodes the filter allows")] = True,
    vote_k: Annotated[int, typer.Option(min=1, help="k-NN vote over this many index rows (1: nearest)")] = 5,
    gnss: Annotated[bool, typer.Option("--gnss/--no-gnss", help="fuse the drive's GNSS fixes")] = True,
    fine_pose: Annotated[
        str | None, typer.Option(help="regressor or register (default: the map's own, see its manifest)")
    ] = None,
    keyframe_coarse: KeyframeCoarseOption = "each",
    keyframe_fill: KeyframeFillOption = True,
) -> None:
    """Localize every frame of a drive against a map and write the trajectory (TUM, for evo)."""
    from sbev.cli.evaluate import run_localize
    from sbev.localizer import LocalizerOptions

    options = LocalizerOptions.from_flags(fine_pose, keyframe_coarse, keyframe_fill)
    run_localize(bundle, drive, out, use_filter, gated, vote_k, gnss, options)


@app.command("serve")
def serve_cmd(
    map_path: Annotated[Path | None, typer.Option("--map", help="bundle to import and activate at start")] = None,
    host: Annotated[str | None, typer.Option(help="listen address [SBEV_HOST, 127.0.0.1]")] = None,
    http_port: Annotated[int | None, typer.Option(help="HTTP port, 0 = any free [SBEV_HTTP_PORT, 8000]")] = None,
    grpc_port: Annotated[int | None, typer.Option(help="gRPC port, 0 = any free [SBEV_GRPC_PORT, 50051]")] = None,
    no_grpc: Annotated[bool, typer.Option("--no-grpc", help="serve HTTP only")] = False,
    sessions: Annotated[str | None, typer.Option(help="memory or redis://HOST:PORT/DB [SBEV_SESSIONS]")] = None,
    map_store: Annotated[Path | None, typer.Option(help="folder of map versions [SBEV_MAP_STORE, sbev_maps]")] = None,
    admin: Annotated[
        bool | None, typer.Option("--admin/--no-admin", help="admin endpoints; token from SBEV_ADMIN_TOKEN")
    ] = None,
    ready_file: Annotated[Path | None, typer.Option(help="write {http_port, grpc_port} JSON here once up")] = None,
) -> None:
    """Serve localization over HTTP and gRPC (every setting also from SBEV_* variables)."""
    from sbev.cli.serve import run_serve

    run_serve(
        dict(
            map=map_path,
            host=host,
            http_port=http_port,
            grpc_port=grpc_port,
            sessions=sessions,
            map_store=map_store,
            admin=admin,
        ),
        no_grpc,
        ready_file,
    )


@app.command("demo")
def demo_cmd(
    out: Annotated[Path, typer.Option("--out", help="trajectories, demo.json, server log")] = Path("demo_out"),
    cache: Annotated[
        Path | None, typer.Option(help="drives and maps are kept here [$SBEV_CACHE, ~/.cache/sbev]")
    ] = None,
    map_path: Annotated[Path | None, typer.Option("--map", help="serve this bundle instead of the demo map")] = None,
    preset: Annotated[str, typer.Option(help="map preset when the demo map is built")] = "demo",
    length_m: Annotated[float, typer.Option(help="mapped length of the KITTI 00 route, metres")] = 1000.0,
    frames: Annotated[int, typer.Option(min=2, help="frames each client sends (10 per second)")] = 300,
    realtime: Annotated[bool, typer.Option(help="send at the camera rate (10 Hz), not as fast as answered")] = True,
    http_port: Annotated[int, typer.Option(help="0: any free port")] = 8000,
    grpc_port: Annotated[int, typer.Option(help="0: any free port")] = 50051,
    keep_serving: Annotated[bool, typer.Option(help="keep the service up after the drives, until Ctrl-C")] = False,
    workers: Annotated[int, typer.Option(min=1, help="processes/threads for simulation and training")] = 2,
) -> None:
    """Build (or reuse) the demo map, serve it, drive a car (HTTP, fog) and a robot (gRPC, rain)."""
    from sbev.cli.demo import run_demo

    run_demo(out, cache, map_path, preset, length_m, frames, realtime, http_port, grpc_port, keep_serving, workers)


@app.command("tour")
def tour_cmd(out: Annotated[Path, typer.Option("--out")] = Path("tour_out")) -> None:
    """The offline pipeline step by step on embedded data: topological map, stereo depth, S-BEVs."""
    from sbev.cli.tour import run_tour

    run_tour(out)


_terminated = False


def _terminate(_signum, _frame) -> None:
    """SIGTERM (``kill``, a supervisor, a CI timeout) stops a command as Ctrl-C does: ``finally``
    blocks and exit handlers run, so temporary map extractions and staging folders are removed
    (the default action of SIGTERM ends the process without either)."""
    global _terminated
    _terminated = True
    raise KeyboardInterrupt


def main() -> None:
    """Usage errors are typer's (exit 2); the library's errors become one line and exit 1;
    Ctrl-C exits 130 and SIGTERM 143, both after cleaning up."""
    signal.signal(signal.SIGTERM, _terminate)
    try:
        app()
    except (SbevError, ServiceError) as exc:
        typer.echo(f"error: {exc}", err=True)
        sys.exit(1)
    except ValidationError as exc:
        typer.echo(f"error: invalid setting {validation_message(exc)}", err=True)
        sys.exit(1)
    except SystemExit as exc:
        if exc.code != 130:  # typer's exit for a KeyboardInterrupt
            raise
        typer.echo("terminated" if _terminated else "aborted", err=True)
        sys.exit(143 if _terminated else 130)


if __name__ == "__main__":
    main()
