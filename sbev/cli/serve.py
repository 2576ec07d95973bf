"""``sbev serve``: settings from flags over SBEV_* variables, then the servers until Ctrl-C."""

from __future__ import annotations

import asyncio
import logging
from pathlib import Path

from sbev.io import atomic_write_json


def run_serve(flags: dict, no_grpc: bool, ready_file: Path | None) -> None:
    from service.server import build_engine, serve
    from service.settings import load_settings

    overrides = {k: v for k, v in flags.items() if v is not None}
    settings = load_settings(**overrides)
    if no_grpc:
        settings = settings.model_copy(update={"grpc_port": None})
    logging.basicConfig(level=logging.WARNING, format="%(asctime)s %(name)s %(message)s")
    logging.getLogger("python_multipart").setLevel(logging.ERROR)  # malformed bodies are answered 400
    engine = build_engine(settings)

    def ready(http_port: int, grpc_port: int | None) -> None:
        rt = engine.maps.active
        print(
            f"serving map version {rt.version if rt else '-'} on http://{settings.host}:{http_port}"
            + (f" and grpc {settings.host}:{grpc_port}" if grpc_port else ""),
            flush=True,
        )
        if ready_file is not None:
            atomic_write_json(ready_file, {"http_port": http_port, "grpc_port": grpc_port})

    asyncio.run(serve(settings, engine, ready))
