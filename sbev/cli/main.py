"""``sbev``: one command with sub-commands for everything a user runs.

Errors of the library end here as one line on stderr and exit code 1.
"""

from __future__ import annotations

import sys
from pathlib import Path
from typing import Annotated

import typer
from pydantic import ValidationError

from sbev.errors import SbevError

app = typer.Typer(no_args_is_help=True, add_completion=False, help="S-BEV localization: maps, benchmarks, tools.")
bench_app = typer.Typer(no_args_is_help=True, help="Measured benchmarks, written as JSON.")
app.add_typer(bench_app, name="bench")


@bench_app.command("stereo")
def bench_stereo_cmd(
    json_path: Annotated[Path, typer.Option("--json", help="where to write the figures")],
    repeats: Annotated[int, typer.Option(min=1)] = 5,
) -> None:
    """SGBM and SGBM+WLS on the Middlebury 2014 Motorcycle pair, and their speed."""
    from sbev.bench import bench_stereo
    from sbev.io import atomic_write_json

    result = bench_stereo(repeats=repeats)
    atomic_write_json(json_path, result)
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
    from sbev.io import atomic_write_json

    result = bench_bev(frames=frames)
    atomic_write_json(json_path, result)
    typer.echo(
        f"{result['ms_per_frame']:.2f} ms per frame median, {result['ms_per_frame_p90']:.2f} ms p90 "
        f"({result['points_per_frame']} points) -> {json_path}"
    )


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
) -> None:
    """Write the S-BEV of every frame: class-id PNG plus a colour preview."""
    from sbev.cli.bev import run_bev

    run_bev(drive, out, depth, segmenter, size, m_per_px, frames_accumulated, pixel_stride, image_scale)


@app.command("topo")
def topo_cmd(
    route: Annotated[str, typer.Argument(help="kitti00, a KITTI poses file or a TUM trajectory")],
    out: Annotated[Path, typer.Option("--out", help="output folder (nodes.json, topo.png)")],
    preset: Annotated[str, typer.Option(help="urban (20 m / 30 deg) or highway (40 m / 30 deg)")] = "urban",
) -> None:
    """Build the topological map of a route and plot it."""
    from sbev.cli.topo import run_topo

    run_topo(route, out, preset)


@app.command("demo")
def demo_cmd(out: Annotated[Path, typer.Option("--out")] = Path("demo_out")) -> None:
    """The offline pipeline on embedded data: topological map, stereo depth, an S-BEV."""
    from sbev.cli.demo import run_demo

    run_demo(out)


def main() -> None:
    try:
        app(standalone_mode=False)
    except SbevError as exc:
        typer.echo(f"error: {exc}", err=True)
        sys.exit(1)
    except ValidationError as exc:
        first = exc.errors()[0]
        where = ".".join(str(p) for p in first["loc"]) or "input"
        typer.echo(f"error: invalid setting {where}: {first['msg']}", err=True)
        sys.exit(1)
    except (typer.Abort, KeyboardInterrupt):
        typer.echo("aborted", err=True)
        sys.exit(130)
    except Exception as exc:  # click usage errors carry their own exit code
        import click

        if isinstance(exc, click.ClickException):
            exc.show()
            sys.exit(exc.exit_code)
        raise


if __name__ == "__main__":
    main()
