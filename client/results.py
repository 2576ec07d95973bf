"""Typed results and errors shared by the HTTP and gRPC clients."""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np


class Closing:
    """``with Client(...) as c:`` closes the connection at the end of the block."""

    def __enter__(self):
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    def close(self) -> None:
        raise NotImplementedError


class ClientError(Exception):
    """The server refused a request, or could not be reached. ``status`` is the HTTP status (or
    the gRPC status name), ``code`` the server's error code."""

    def __init__(self, status: int | str, code: str, message: str):
        super().__init__(f"{status} {code}: {message}")
        self.status, self.code, self.message = status, code, message


class AuthError(ClientError):
    """Missing or wrong API key (or admin token)."""


class NotFoundError(ClientError):
    """Unknown session (or one that belongs to another key)."""


class RateLimited(ClientError):
    """Too many frames per second for one session, or too many sessions."""


class Unavailable(ClientError):
    """The server or its session store is down, or no map is active."""


_BY_STATUS = {401: AuthError, 404: NotFoundError, 429: RateLimited, 503: Unavailable}
_BY_GRPC = {"UNAUTHENTICATED": AuthError, "NOT_FOUND": NotFoundError, "RESOURCE_EXHAUSTED": RateLimited}
_BY_GRPC["UNAVAILABLE"] = Unavailable


def error_for(status: int | str, code: str, message: str) -> ClientError:
    cls = _BY_STATUS.get(status) if isinstance(status, int) else _BY_GRPC.get(status)
    return (cls or ClientError)(status, code, message)


@dataclass(frozen=True)
class Measurement:
    pose_map: np.ndarray  # (3,) x m, y m, theta rad
    node: int
    distance: float  # NaN for a direct measurement (registered from the session's prediction, not retrieved)
    accepted: bool
    direct: bool = False


@dataclass(frozen=True)
class Estimate:
    """One answer to a frame: the filtered pose, the raw S-BEV measurement and server timings."""

    session_id: str | None
    timestamp_s: float | None
    pose_map: np.ndarray | None  # (3,) filtered; None until the filter has started
    covariance: np.ndarray | None  # (3, 3)
    node: int | None
    measurement: Measurement | None
    gated: bool
    map_version: int
    timings_ms: dict[str, float] = field(default_factory=dict)

    @classmethod
    def from_json(cls, d: dict) -> Estimate:
        def pose(p):
            return None if p is None else np.array([p["x"], p["y"], p["theta"]])

        m = d.get("measurement")
        return cls(
            session_id=d.get("session_id"),
            timestamp_s=d.get("timestamp_s"),
            pose_map=pose(d.get("pose")),
            covariance=None if d.get("covariance") is None else np.array(d["covariance"]),
            node=d.get("node"),
            measurement=None
            if m is None
            else Measurement(
                pose(m["pose"]),
                int(m["node"]),
                float("nan") if m["distance"] is None else float(m["distance"]),
                bool(m["accepted"]),
                bool(m.get("direct", False)),
            ),
            gated=bool(d["gated"]),
            map_version=int(d["map_version"]),
            timings_ms=dict(d.get("timings_ms", {})),
        )

    @classmethod
    def from_message(cls, msg) -> Estimate:
        has_pose = msg.HasField("pose")
        m = msg.measurement if msg.HasField("measurement") else None
        return cls(
            session_id=msg.session_id or None,
            timestamp_s=msg.timestamp_s,
            pose_map=np.array([msg.pose.x, msg.pose.y, msg.pose.theta]) if has_pose else None,
            covariance=np.array(msg.covariance).reshape(3, 3) if has_pose else None,
            node=None if msg.node < 0 else int(msg.node),
            measurement=None
            if m is None
            else Measurement(
                np.array([m.pose.x, m.pose.y, m.pose.theta]), int(m.node), m.distance, m.accepted, m.direct
            ),
            gated=msg.gated,
            map_version=int(msg.map_version),
            timings_ms=dict(msg.timings_ms),
        )


@dataclass(frozen=True)
class SessionInfo:
    session_id: str
    vehicle_id: str
    map_version: int
    frames: int


@dataclass(frozen=True)
class Frame:
    """What a client sends per frame: its time and INS velocities, optionally a GNSS fix, and
    either a stereo pair (RGB arrays or encoded PNG/JPEG bytes) or an S-BEV (class-id raster)."""

    timestamp_s: float
    speed_mps: float = 0.0
    yaw_rate_radps: float = 0.0
    gnss_xy_m: tuple[float, float] | None = None
    gnss_sigma_m: float = 5.0
    left: np.ndarray | bytes | None = None
    right: np.ndarray | bytes | None = None
    sbev: np.ndarray | bytes | None = None

    def meta(self) -> dict:
        out = {"timestamp_s": self.timestamp_s, "speed_mps": self.speed_mps, "yaw_rate_radps": self.yaw_rate_radps}
        if self.gnss_xy_m is not None:
            out["gnss"] = {"x_m": self.gnss_xy_m[0], "y_m": self.gnss_xy_m[1], "sigma_m": self.gnss_sigma_m}
        return out

    def encoded(self) -> dict[str, bytes]:
        """The image parts as PNG bytes by field name (left/right/sbev)."""
        from sbev.io import png_bytes

        parts = {}
        for name, rgb in (("left", True), ("right", True), ("sbev", False)):
            value = getattr(self, name)
            if value is not None:
                parts[name] = value if isinstance(value, bytes) else png_bytes(value, rgb=rgb)
        return parts
