"""``sbev serve``: HTTP (uvicorn) and gRPC (grpc.aio) in one process and one event loop, sharing
one engine. Ctrl-C or SIGTERM: gRPC health turns NOT_SERVING, both servers drain for ``grace_s``,
then the pool and the session store close."""

from __future__ import annotations

import asyncio
import contextlib
import logging
import signal

from service.engine import Engine
from service.maps import MapStore
from service.sessions import open_store
from service.settings import Settings

log = logging.getLogger("sbev.server")


def build_engine(settings: Settings) -> Engine:
    maps = MapStore(settings.map_store, settings.localizer_options())
    if settings.map is not None:
        version = maps.import_if_new(settings.map)
        if maps.active is None or maps.active.version != version:
            maps.activate(version)
    store = open_store(settings.sessions, settings.max_sessions, settings.session_ttl_s)
    return Engine(settings, maps, store)


def _uvicorn_server(config):
    """uvicorn's server with its signal handling left to :func:`serve`, which must stop gRPC too
    (uvicorn would re-raise the signal after its own shutdown and cut ours short)."""
    import uvicorn

    class Server(uvicorn.Server):
        @contextlib.contextmanager
        def capture_signals(self):
            yield

    return Server(config)


def _stop(http, engine: Engine, health) -> None:
    """On SIGINT/SIGTERM: health NOT_SERVING at once (balancers stop sending), live streams end,
    uvicorn drains; gRPC drains after it in :func:`serve`."""
    engine.closing = True
    http.should_exit = True
    if health is not None:
        asyncio.get_running_loop().create_task(health.enter_graceful_shutdown())


async def serve(settings: Settings, engine: Engine | None = None, on_ready=None) -> None:
    import uvicorn
    from grpc_health.v1 import health_pb2

    from service.grpc_api import build_server
    from service.http_app import create_app

    engine = engine or build_engine(settings)
    app = create_app(engine)
    config = uvicorn.Config(
        app,
        host=settings.host,
        port=settings.http_port,
        log_level="warning",
        timeout_graceful_shutdown=int(settings.grace_s) or None,
        limit_concurrency=settings.max_in_flight * 4,
    )
    http = _uvicorn_server(config)
    grpc_server = health = None
    if settings.grpc_port is not None:
        grpc_server, health, port = build_server(engine, f"{settings.host}:{settings.grpc_port}")
        await grpc_server.start()
        await health.set("", health_pb2.HealthCheckResponse.SERVING)
        await health.set("sbev.v1.Localization", health_pb2.HealthCheckResponse.SERVING)
        log.warning("gRPC on %s:%d", settings.host, port)
    loop = asyncio.get_running_loop()
    for sig in (signal.SIGINT, signal.SIGTERM):
        loop.add_signal_handler(sig, _stop, http, engine, health)
    task = asyncio.create_task(http.serve())
    while not http.started and not task.done():
        await asyncio.sleep(0.05)
    if http.started:
        ports = [s.getsockname()[1] for srv in http.servers for s in srv.sockets]
        log.warning("HTTP on http://%s:%d", settings.host, ports[0])
        if on_ready is not None:
            on_ready(ports[0], port if grpc_server else None)
    try:
        await task  # returns once a signal has set should_exit and uvicorn has drained
    finally:
        if grpc_server is not None:
            await health.enter_graceful_shutdown()  # already, when a signal stopped us
            await grpc_server.stop(settings.grace_s)
        engine.close()
