"""Every setting of the server, its default and its environment variable (``SBEV_`` + name)."""

from __future__ import annotations

import os
from pathlib import Path
from typing import Annotated, Literal

from pydantic import Field, SecretStr, field_validator, model_validator
from pydantic_settings import BaseSettings, NoDecode, SettingsConfigDict

from sbev.errors import validation_message
from sbev.localizer import LocalizerOptions
from sbev.register import KeyframeCoarse
from service.errors import SettingsError


def usable_cores() -> int:
    """Cores this process may run on (its CPU affinity, which a container's cpuset narrows; a CPU
    quota, ``docker --cpus``, is not seen: set the worker counts there)."""
    try:
        return max(1, len(os.sched_getaffinity(0)))
    except AttributeError:  # not on Linux
        return max(1, os.cpu_count() or 1)


class Settings(BaseSettings):
    model_config = SettingsConfigDict(env_prefix="SBEV_", extra="forbid", frozen=True)

    map: Path | None = Field(None, description="bundle imported into the map store and activated at start")
    map_store: Path = Field(Path("sbev_maps"), description="folder of numbered map versions")
    host: str = "127.0.0.1"
    http_port: int = Field(8000, ge=0, le=65535)
    grpc_port: int | None = Field(50051, ge=0, le=65535, description="None: no gRPC server")
    sessions: str = Field("memory", description="memory, or a redis:// URL shared by replicas")
    session_ttl_s: float = Field(900.0, gt=0, description="idle sessions expire after this")
    max_sessions: int = Field(10000, ge=1, description="live sessions at most (429 beyond)")
    max_fps: float = Field(30.0, gt=0, description="frames per second per session (429 beyond)")
    api_keys: Annotated[tuple[str, ...], NoDecode] = Field(
        (), description="client API keys (comma separated); empty: client endpoints are open"
    )
    admin: bool = Field(False, description="serve the admin endpoints (needs admin_token)")
    admin_token: SecretStr | None = Field(None, description="bearer token of the admin endpoints")
    max_body_bytes: int = Field(16 << 20, gt=0, description="request body limit of client endpoints")
    max_bundle_bytes: int = Field(1 << 30, gt=0, description="bundle upload limit")
    max_image_side_px: int = Field(4096, gt=0)
    max_image_pixels: int = Field(16_000_000, gt=0)
    cpu_workers: int = Field(usable_cores(), ge=1, description="threads for stereo/ONNX/FAISS work")
    track_processes: int = Field(
        usable_cores(),
        ge=0,
        description="worker processes for S-BEV tracking steps, each with its own copy of the map (registration "
        "holds the GIL between its numpy calls); 0: on the cpu_workers threads",
    )
    max_in_flight: int = Field(64, ge=1, description="frames being worked on at once; more wait")
    trail_length: int = Field(100, ge=0, description="poses kept per session for the live page")
    grace_s: float = Field(5.0, ge=0, description="shutdown: time for requests in flight to finish")
    fine_pose: Literal["map", "regressor", "register"] = Field(
        "map", description="fine pose of S-BEV measurements: the map's own (its manifest), or one named"
    )
    keyframe_coarse: KeyframeCoarse = Field(
        "each",
        description="registration's near step: a coarse heading search against each keyframe, or against the "
        "nearest alone (about 30 % less server time per tracked frame, a few mm more lateral error)",
    )
    keyframe_fill: bool = Field(
        True,
        description="fill the keyframes from those around them where the map's camera rarely sees "
        "(sbev.keyframe_fill): for clients whose camera sees wider or less far than the map's",
    )

    @field_validator("api_keys", mode="before")
    @classmethod
    def _split(cls, v):
        if isinstance(v, str):
            return tuple(k.strip() for k in v.split(",") if k.strip())
        return v

    @field_validator("sessions")
    @classmethod
    def _store(cls, v: str) -> str:
        if v != "memory" and not v.startswith(("redis://", "rediss://", "unix://")):
            raise ValueError("must be 'memory' or a redis:// URL")
        return v

    @model_validator(mode="after")
    def _admin_needs_token(self):
        if self.admin and (self.admin_token is None or not self.admin_token.get_secret_value()):
            raise ValueError("admin endpoints are enabled but SBEV_ADMIN_TOKEN is not set")
        return self

    def localizer_options(self) -> LocalizerOptions:
        """How the map store serves every map version (``fine_pose`` "map": each map's own)."""
        fine_pose = None if self.fine_pose == "map" else self.fine_pose
        return LocalizerOptions.from_flags(fine_pose, self.keyframe_coarse, self.keyframe_fill)


def load_settings(**overrides) -> Settings:
    """Environment plus explicit overrides (CLI flags); a bad value raises SettingsError naming it."""
    from pydantic import ValidationError

    try:
        return Settings(**{k: v for k, v in overrides.items() if v is not None})
    except ValidationError as exc:
        raise SettingsError(f"setting {validation_message(exc, 'settings')}") from None
