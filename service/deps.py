"""FastAPI dependencies shared by the routers: the engine, the client API key header."""

from __future__ import annotations

from typing import Annotated

from fastapi import Depends, Header, Request

from service.engine import Engine


async def get_engine(request: Request) -> Engine:
    # async: FastAPI runs a plain def dependency on a worker thread, a hop per request
    return request.app.state.engine


EngineDep = Annotated[Engine, Depends(get_engine)]
ApiKey = Annotated[str | None, Header(alias="X-API-Key", description="client API key, where the server needs one")]
