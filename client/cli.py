"""``sbev-client``: talk to a running service from the command line."""

from __future__ import annotations

import json
import sys
from pathlib import Path
from typing import Annotated

import typer

from client.results import ClientError
from sbev.errors import SbevError

app = typer.Typer(no_args_is_help=True, add_completion=False, pretty_exceptions_enable=False)


@app.callback()
def _root() -> None:
    """Clients of the S-BEV localization service."""


@app.command("replay")
def replay_cmd(
    drive: Annotated[Path, typer.Argument(help="vKITTI2 variation or KITTI sequence folder")],
    http: Annotated[str | None, typer.Option(help="service base URL, e.g. http://127.0.0.1:8000")] = None,
    grpc: Annotated[str | None, typer.Option(help="gRPC target, e.g. 127.0.0.1:50051")] = None,
    sbev_on_client: Annotated[bool, typer.Option(help="compute S-BEVs here (needs --map) and send those")] = False,
    map_path: Annotated[Path | None, typer.Option("--map", help="the bundle served, for --sbev-on-client")] = None,
    realtime: Annotated[bool, typer.Option(help="send at the drive's own frame rate")] = False,
    out: Annotated[Path, typer.Option(help="filtered trajectory (TUM)")] = Path("replay.tum"),
    api_key: Annotated[str | None, typer.Option(envvar="SBEV_API_KEY", help="client API key")] = None,
    frames: Annotated[int | None, typer.Option(min=1, help="only the first N frames")] = None,
    map_info: Annotated[str | None, typer.Option(help="with --grpc: HTTP URL for node accuracy")] = None,
    json_path: Annotated[Path | None, typer.Option("--json", help="write the summary as JSON")] = None,
) -> None:
    """Replay a drive frame by frame; show the live error where it has ground truth; write TUM."""
    from client.replay import replay_drive
    from sbev.io import atomic_write_json

    if (http is None) == (grpc is None):
        raise ClientError("usage", "usage", "give exactly one of --http URL or --grpc HOST:PORT")
    if sbev_on_client and map_path is None:
        raise ClientError("usage", "usage", "--sbev-on-client needs --map BUNDLE")
    result = replay_drive(
        drive, http, grpc, sbev_on_client, map_path, realtime, out, api_key, frames=frames, map_info_url=map_info
    )
    typer.echo(json.dumps(result.summary, indent=2))
    if json_path is not None:
        atomic_write_json(json_path, result.summary)
    typer.echo(f"trajectory -> {out}")


def main() -> None:
    try:
        app()
    except (ClientError, SbevError) as exc:
        typer.echo(f"error: {exc}", err=True)
        sys.exit(1)
    except KeyboardInterrupt:
        typer.echo("aborted", err=True)
        sys.exit(130)
