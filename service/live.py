"""The live map page: static files at ``/`` and a server-sent-event stream of every live session's
ground-truth-free view (filtered pose and covariance, raw measurement, trail, matched node), plus
PNGs of a session's latest S-BEV and of a node's average S-BEV.

Sessions are shown by a tag (a hash of the id), never by their id: the page must not hand out
what would let a viewer post frames into someone's session.
"""

from __future__ import annotations

import asyncio
import hashlib
import json
import threading
import time
from pathlib import Path
from typing import Annotated

from fastapi import APIRouter, Depends, Query, Request, Response
from fastapi.responses import FileResponse, StreamingResponse

from sbev.io import png_bytes
from service.deps import ApiKey, EngineDep
from service.engine import Engine
from service.errors import NotFound

STATIC = Path(__file__).parent / "static"
SNAPSHOT_EVERY_S = 0.25


def tag_of(session_id: str) -> str:
    return hashlib.sha256(session_id.encode()).hexdigest()[:12]


class LiveView:
    """One snapshot of all sessions at most every ``SNAPSHOT_EVERY_S``, shared by all viewers."""

    def __init__(self, engine: Engine):
        self.engine = engine
        self._lock = threading.Lock()
        self._at = 0.0
        self._body = b""

    def snapshot(self) -> bytes:
        with self._lock:
            if time.monotonic() - self._at < SNAPSHOT_EVERY_S * 0.8:
                return self._body
            sessions = []
            for sid in self.engine.store.ids():
                got = self.engine.store.get(sid)
                if got is None:
                    continue
                s = got[0]
                last = s.last or {}
                sessions.append(
                    {
                        "tag": tag_of(sid),
                        "vehicle_id": s.vehicle_id,
                        "frames": s.frames,
                        "gated": s.gated,
                        "map_version": s.map_version,
                        "pose": last.get("pose"),
                        "covariance": last.get("covariance"),
                        "measurement": last.get("measurement"),
                        "node": last.get("node"),
                        "trail": [p[1:3] for p in s.trail],
                        "has_sbev": sid in self.engine.last_sbev,
                    }
                )
            rt = self.engine.maps.active
            self._body = json.dumps(
                {"t": time.time(), "map_version": rt.version if rt else None, "sessions": sessions},
                separators=(",", ":"),
            ).encode()
            self._at = time.monotonic()
            return self._body

    def sbev_png(self, tag: str) -> bytes:
        rt = self.engine.runtime()
        for sid, raster in self.engine.latest_sbevs():
            if tag_of(sid) == tag:
                return png_bytes(rt.spec.table().colorize(raster), rgb=True)
        raise NotFound("no S-BEV of that session on this server")

    def node_png(self, node: int) -> bytes:
        rt = self.engine.runtime()
        if rt.node_average is None or not 0 <= node < len(rt.node_average):
            raise NotFound(f"map version {rt.version} has no average S-BEV of node {node}")
        return png_bytes(rt.spec.table().colorize(rt.node_average[node]), rgb=True)


def get_live(request: Request) -> LiveView:
    return request.app.state.live


LiveDep = Annotated[LiveView, Depends(get_live)]
KeyParam = Annotated[str | None, Query(alias="key", description="API key (EventSource cannot send headers)")]

router = APIRouter(tags=["live"])


@router.get("/", include_in_schema=False)
async def index() -> FileResponse:
    return FileResponse(STATIC / "index.html", media_type="text/html")


@router.get("/v1/live/stream", summary="Server-sent events: every live session, a few times a second")
async def stream(request: Request, engine: EngineDep, live: LiveDep, x_api_key: ApiKey = None, key: KeyParam = None):
    engine.check_api_key(x_api_key or key)

    async def events():
        while not engine.closing and not await request.is_disconnected():
            body = await engine.run(live.snapshot)
            yield b"data: " + body + b"\n\n"
            await asyncio.sleep(SNAPSHOT_EVERY_S)

    headers = {"Cache-Control": "no-store", "X-Accel-Buffering": "no"}
    return StreamingResponse(events(), media_type="text/event-stream", headers=headers)


@router.get("/v1/live/sessions/{tag}/sbev.png", summary="A session's latest S-BEV, coloured")
async def session_sbev(tag: str, engine: EngineDep, live: LiveDep, x_api_key: ApiKey = None, key: KeyParam = None):
    engine.check_api_key(x_api_key or key)
    return Response(await engine.run(live.sbev_png, tag), media_type="image/png", headers={"Cache-Control": "no-store"})


@router.get("/v1/live/nodes/{node}/average.png", summary="A node's average S-BEV, coloured")
async def node_average(node: int, engine: EngineDep, live: LiveDep, x_api_key: ApiKey = None, key: KeyParam = None):
    engine.check_api_key(x_api_key or key)
    return Response(await engine.run(live.node_png, node), media_type="image/png")
