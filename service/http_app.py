"""The HTTP API (FastAPI), versioned under ``/v1``, plus ``/healthz``, ``/readyz``, ``/metrics``.

Only wire work happens here: parse, check the media type, hand the engine plain values on its
thread pool, encode. Every error leaves as ``{"error": {"code", "message"}}``.
"""

from __future__ import annotations

import hmac
import logging
import time
from pathlib import Path
from typing import Annotated

from fastapi import APIRouter, Depends, FastAPI, Header, Request, Response
from fastapi.exceptions import RequestValidationError
from fastapi.responses import JSONResponse
from pydantic import ValidationError
from starlette.exceptions import HTTPException as StarletteHTTPException

from sbev.errors import SbevError
from service.deps import ApiKey, EngineDep
from service.engine import Engine, FrameInput
from service.errors import BadRequest, Invalid, PayloadTooLarge, ServiceError, Unauthorized, UnsupportedMedia
from service.schemas import (
    ErrorOut,
    FrameMeta,
    FrameOut,
    LocalizeMeta,
    MapVersion,
    SessionCreate,
    SessionOut,
)

log = logging.getLogger("sbev.http")
ADMIN_MAPS = "/v1/admin/maps"
_FILE_FIELDS = ("left", "right", "sbev")
_ERRORS = {s: {"model": ErrorOut} for s in (400, 401, 404, 409, 413, 415, 422, 429, 503)}


def error_response(status: int, code: str, message: str) -> JSONResponse:
    return JSONResponse({"error": {"code": code, "message": message}}, status_code=status)


def validation_message(exc: ValidationError | RequestValidationError, prefix: str = "") -> str:
    first = exc.errors()[0]
    loc = ".".join(str(p) for p in first.get("loc", ()) if p != "body")
    where = ".".join(p for p in (prefix, loc) if p)
    return f"{where}: {first['msg']}" if where else first["msg"]


class BodyLimit:
    """ASGI middleware: 413 before reading a body whose Content-Length is over the route's limit,
    and 413 as soon as a streamed body passes it (nothing more is buffered or written)."""

    def __init__(self, app, limit_for):
        self.app = app
        self.limit_for = limit_for

    async def __call__(self, scope, receive, send):
        if scope["type"] != "http":
            return await self.app(scope, receive, send)
        limit = self.limit_for(scope["path"])
        length = dict(scope["headers"]).get(b"content-length")
        if length is not None and (not length.isdigit() or int(length) > limit):
            response = error_response(413, PayloadTooLarge.code, f"request body is over the {limit} byte limit")
            return await response(scope, receive, send)
        seen = 0

        async def limited():
            nonlocal seen
            message = await receive()
            if message["type"] == "http.request":
                seen += len(message.get("body", b""))
                if seen > limit:
                    raise PayloadTooLarge(f"request body is over the {limit} byte limit")
            return message

        await self.app(scope, limited, send)


class RequestTimer:
    """ASGI middleware: request latency per route template into the metrics (pure ASGI: the
    call_next kind costs a task and two streams per request)."""

    def __init__(self, app, metrics):
        self.app = app
        self.metrics = metrics

    async def __call__(self, scope, receive, send):
        if scope["type"] != "http":
            return await self.app(scope, receive, send)
        t = time.perf_counter()
        try:
            await self.app(scope, receive, send)
        finally:
            route = getattr(scope.get("route"), "path", "unmatched")
            self.metrics.request_seconds.labels("http", route).observe(time.perf_counter() - t)


# -- dependencies ---------------------------------------------------------------------------
def require_admin(request: Request, authorization: Annotated[str | None, Header()] = None) -> None:
    token = request.app.state.engine.settings.admin_token
    given = (authorization or "").removeprefix("Bearer ").strip()
    if token is None or not given or not hmac.compare_digest(given.encode(), token.get_secret_value().encode()):
        raise Unauthorized("admin endpoints need 'Authorization: Bearer <SBEV_ADMIN_TOKEN>'")


async def read_frame_form(request: Request, meta_model):
    """(meta, files) of a multipart frame; the media type, fields and sizes checked."""
    ctype = request.headers.get("content-type", "")
    if not ctype.startswith(("multipart/form-data", "application/x-www-form-urlencoded")):
        raise UnsupportedMedia(f"content type {ctype or 'none'!r}: send multipart/form-data")
    limit = request.app.state.engine.settings.max_body_bytes
    try:
        form = await request.form(max_files=3, max_fields=1, max_part_size=limit)
    except PayloadTooLarge:
        raise
    except Exception as exc:  # starlette's multipart errors are untyped
        raise BadRequest(f"malformed multipart body ({exc})") from None
    try:
        unknown = sorted(set(form.keys()) - {"meta", *_FILE_FIELDS})
        if unknown:
            raise BadRequest(f"unknown form fields {unknown}; expected meta, left, right, sbev")
        files = {}
        for name in _FILE_FIELDS:
            value = form.get(name)
            if value is None:
                continue
            if isinstance(value, str):
                raise BadRequest(f"{name}: must be a file part")
            files[name] = await value.read()
        raw = form.get("meta")
        if raw is not None and not isinstance(raw, str):
            raw = (await raw.read()).decode("utf-8", "replace")
        if raw is None:
            if meta_model is FrameMeta:
                raise Invalid("meta: required form field (JSON with timestamp_s, speed_mps, yaw_rate_radps)")
            meta = None
        else:
            try:
                meta = meta_model.model_validate_json(raw)
            except ValidationError as exc:
                raise Invalid(validation_message(exc, "meta")) from None
        return meta, files
    finally:
        await form.close()


_BINARY = {"type": "string", "format": "binary"}
_MULTIPART_DOC = {
    "requestBody": {
        "required": True,
        "content": {
            "multipart/form-data": {
                "schema": {
                    "type": "object",
                    "properties": {
                        "meta": {"type": "string", "description": "JSON metadata"},
                        "left": {**_BINARY, "description": "left image, PNG/JPEG"},
                        "right": {**_BINARY, "description": "right image, PNG/JPEG"},
                        "sbev": {**_BINARY, "description": "S-BEV class-id PNG"},
                    },
                }
            }
        },
    }
}


def _json(model) -> Response:
    """A response model already validated by the engine, serialised once (FastAPI would validate
    and serialise it again: a millisecond per frame on the hot path)."""
    return Response(model.model_dump_json(), media_type="application/json")


# -- client routes --------------------------------------------------------------------------
v1 = APIRouter(prefix="/v1", responses=_ERRORS)


@v1.post("/sessions", status_code=201, response_model=SessionOut, summary="Open a session")
async def create_session(body: SessionCreate, engine: EngineDep, x_api_key: ApiKey = None) -> SessionOut:
    return await engine.run(engine.create_session, body, x_api_key)


@v1.get("/sessions/{session_id}", response_model=SessionOut, summary="A session's state")
async def get_session(session_id: str, engine: EngineDep, x_api_key: ApiKey = None) -> SessionOut:
    return await engine.run(engine.get_session, session_id, x_api_key)


@v1.delete("/sessions/{session_id}", status_code=204, summary="Close a session")
async def delete_session(session_id: str, engine: EngineDep, x_api_key: ApiKey = None) -> Response:
    await engine.run(engine.close_session, session_id, x_api_key)
    return Response(status_code=204)


@v1.post(
    "/sessions/{session_id}/frames",
    response_model=FrameOut,
    summary="Localize one frame of a session",
    description="multipart: `meta` (FrameMeta JSON) and either `left`+`right` images or an `sbev` PNG "
    "(or neither: odometry/GNSS only).",
    openapi_extra=_MULTIPART_DOC,
)
async def post_frame(session_id: str, request: Request, engine: EngineDep, x_api_key: ApiKey = None) -> FrameOut:
    engine.check_api_key(x_api_key)
    meta, files = await read_frame_form(request, FrameMeta)
    frame = FrameInput(meta=meta, **files)
    out = await engine.run(engine.process_frame, session_id, x_api_key, frame, "http")
    return _json(out)


@v1.post(
    "/localize",
    response_model=FrameOut,
    summary="Localize one frame without a session",
    description="multipart: an `sbev` PNG, or `left`+`right` with `meta` = LocalizeMeta JSON holding the rig.",
    openapi_extra=_MULTIPART_DOC,
)
async def localize(request: Request, engine: EngineDep, x_api_key: ApiKey = None) -> FrameOut:
    engine.check_api_key(x_api_key)
    meta, files = await read_frame_form(request, LocalizeMeta)
    frame = FrameInput(meta=None, **files)
    return await engine.run(engine.localize_once, x_api_key, frame, meta.calibration if meta else None)


@v1.get("/map", summary="The active map: version, S-BEV spec, class table and nodes")
async def active_map(engine: EngineDep, x_api_key: ApiKey = None) -> dict:
    engine.check_api_key(x_api_key)
    rt = engine.runtime()
    m = rt.bundle.manifest
    return {
        "map_version": rt.version,
        "map_id": m.map_id,
        "bev_spec": m.bev_spec.model_dump(),
        "class_names": list(m.class_names),
        "topo": dict(m.topo),
        "nodes": [[n.x, n.y, n.theta] for n in m.nodes],
    }


# -- admin routes ---------------------------------------------------------------------------
admin = APIRouter(prefix="/v1/admin", dependencies=[Depends(require_admin)], responses=_ERRORS, tags=["admin"])


@admin.get("/maps", response_model=list[MapVersion], summary="Map versions in the store")
async def list_maps(engine: EngineDep) -> list[dict]:
    return await engine.run(engine.maps.versions)


@admin.post(
    "/maps",
    status_code=201,
    response_model=MapVersion,
    summary="Upload a bundle (.tar.gz as the body); validated fully before it is kept",
    openapi_extra={
        "requestBody": {
            "required": True,
            "content": {"application/gzip": {"schema": _BINARY}, "application/octet-stream": {"schema": _BINARY}},
        }
    },
)
async def upload_map(request: Request, engine: EngineDep, activate: bool = False) -> dict:
    ctype = request.headers.get("content-type", "").split(";")[0].strip()
    if ctype not in ("application/gzip", "application/x-gzip", "application/octet-stream", "application/x-tar"):
        raise UnsupportedMedia(f"content type {ctype or 'none'!r}: send the bundle as application/gzip")
    limit = engine.settings.max_bundle_bytes
    with engine.maps.incoming_file() as fh:
        size = 0
        async for chunk in request.stream():
            size += len(chunk)
            if size > limit:
                raise PayloadTooLarge(f"bundle is over the {limit} byte limit")
            fh.write(chunk)
        fh.flush()
        if size == 0:
            raise Invalid("empty upload: send the bundle .tar.gz as the request body")
        record = await engine.run(engine.maps.add_file, Path(fh.name), f"upload {time.strftime('%Y-%m-%dT%H:%M:%SZ')}")
    if activate:
        await engine.run(engine.maps.activate, record["version"])
        record["active"] = True
    return record


@admin.post("/maps/{version}/activate", response_model=MapVersion, summary="Make a version the active map")
async def activate_map(version: int, engine: EngineDep) -> dict:
    await engine.run(engine.maps.activate, version)
    return next(v for v in engine.maps.versions() if v["version"] == version)


@admin.post("/maps/rollback", response_model=MapVersion, summary="Back to the previously active version")
async def rollback_map(engine: EngineDep) -> dict:
    rt = await engine.run(engine.maps.rollback)
    return next(v for v in engine.maps.versions() if v["version"] == rt.version)


@admin.delete("/maps/{version}", status_code=204, summary="Delete a version that is not active")
async def delete_map(version: int, engine: EngineDep) -> Response:
    await engine.run(engine.maps.delete, version)
    return Response(status_code=204)


# -- the app --------------------------------------------------------------------------------
def create_app(engine: Engine) -> FastAPI:
    app = FastAPI(
        title="S-BEV localization",
        version="1",
        description="Stereo semantic bird's-eye-view localization against a topological map.",
        responses={422: {"model": ErrorOut}},
    )
    app.state.engine = engine
    settings = engine.settings
    app.add_middleware(
        BodyLimit,
        limit_for=lambda path: settings.max_bundle_bytes if path.startswith(ADMIN_MAPS) else settings.max_body_bytes,
    )

    app.add_middleware(RequestTimer, metrics=engine.metrics)

    def counted(status: int, code: str, message: str) -> JSONResponse:
        engine.metrics.errors.labels(code).inc()
        return error_response(status, code, message)

    @app.exception_handler(ServiceError)
    async def service_error(_request, exc: ServiceError):
        return counted(exc.status, exc.code, exc.message)

    @app.exception_handler(SbevError)
    async def core_error(_request, exc: SbevError):
        return counted(422, "invalid_input", str(exc))

    @app.exception_handler(RequestValidationError)
    async def request_invalid(_request, exc: RequestValidationError):
        return counted(422, "invalid_input", validation_message(exc))

    @app.exception_handler(StarletteHTTPException)
    async def http_error(_request, exc: StarletteHTTPException):
        code = {404: "not_found", 405: "method_not_allowed"}.get(exc.status_code, "http_error")
        return counted(exc.status_code, code, str(exc.detail))

    @app.exception_handler(Exception)
    async def unexpected(_request, exc: Exception):
        log.exception("unexpected error")
        return counted(500, "internal", f"internal error ({type(exc).__name__})")

    @app.get("/healthz", summary="Alive")
    async def healthz() -> dict:
        return {"status": "ok"}

    @app.get("/readyz", summary="A map is loaded and the session store answers")
    async def readyz():
        ok, why = await engine.run(engine.ready)
        if not ok:
            return error_response(503, "not_ready", why)
        return {"status": "ready", "map_version": engine.maps.active.version}

    @app.get("/metrics", summary="Prometheus metrics")
    async def metrics() -> Response:
        rt = engine.maps.active
        count = await engine.run(engine.store.count)
        body = engine.metrics.render(count, rt.version if rt else 0)
        return Response(body, media_type="text/plain; version=0.0.4")

    from fastapi.staticfiles import StaticFiles

    from service import live

    app.state.live = live.LiveView(engine)
    app.include_router(live.router)
    app.mount("/static", StaticFiles(directory=live.STATIC), name="static")
    app.include_router(v1)
    if settings.admin:
        app.include_router(admin)
    return app
