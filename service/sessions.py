"""Session state and the stores that keep it: in memory (one process) or in Redis (replicas).

A session is one blob: a JSON header (ids, rig, counters) followed by its trail as float64 rows
and the exact byte states of its filter and its online S-BEV (odometry and accumulated frames).
Both stores give each blob a version and write only when the version is still the one read
(compare-and-set), so two frames of one session arriving at once are applied one after the other:
the loser re-reads and re-applies, never writes over the winner.
"""

from __future__ import annotations

import hashlib
import json
import secrets
import struct
import threading
import time
from collections import OrderedDict
from dataclasses import dataclass, field, fields
from typing import Protocol

import numpy as np

from service.errors import TooMany, Unavailable

# SBEVSS2: the trail as float64 rows (JSON's floats were half of the server's per-frame work on a
# session, 0.5 ms of 100 poses). SBEVSS1, the trail in the JSON, is still read: a Redis store
# shared with a server of the version before keeps its sessions through an upgrade.
_MAGIC = b"SBEVSS2\0"
_MAGIC_V1 = b"SBEVSS1\0"
TRAIL_COLUMNS = 4  # t_s, x_m, y_m, theta_rad


@dataclass
class SessionState:
    session_id: str
    vehicle_id: str
    key_hash: str | None  # sha256 of the API key that created it
    rig_json: str | None  # StereoRig, for stereo frames
    created_s: float
    map_version: int
    map_id: str
    frames: int = 0
    gated: int = 0
    last_timestamp_s: float | None = None
    rate_tokens: float = 0.0
    rate_t_s: float = 0.0  # wall clock of the last refill
    trail: list[list[float]] = field(default_factory=list)  # [t_s, x_m, y_m, theta_rad] filtered
    last: dict | None = None  # the last answer (for the live page)
    filter_bytes: bytes = b""
    sbev_bytes: bytes = b""

    def to_bytes(self) -> bytes:
        # shallow: the fields are JSON values already (asdict's deep copy cost more than the frame)
        skip = ("trail", "filter_bytes", "sbev_bytes")
        head = {f.name: getattr(self, f.name) for f in fields(self) if f.name not in skip}
        h = json.dumps(head, separators=(",", ":")).encode()
        trail = np.asarray(self.trail, "<f8").reshape(-1, TRAIL_COLUMNS).tobytes()
        return b"".join(
            [
                _MAGIC,
                struct.pack("<IIII", len(h), len(trail), len(self.filter_bytes), len(self.sbev_bytes)),
                h,
                trail,
                self.filter_bytes,
                self.sbev_bytes,
            ]
        )

    @classmethod
    def from_bytes(cls, data: bytes) -> SessionState:
        if not data.startswith((_MAGIC, _MAGIC_V1)):
            raise Unavailable("session store holds a record this server cannot read")
        try:
            return cls._parse(data)
        except (struct.error, ValueError, TypeError, KeyError) as exc:  # a record cut short or garbled
            raise Unavailable(f"session store holds a corrupt session record ({type(exc).__name__})") from None

    @classmethod
    def _parse(cls, data: bytes) -> SessionState:
        off = len(_MAGIC)
        if data.startswith(_MAGIC_V1):  # the trail in the header
            (nh, nf, na), nt = struct.unpack_from("<III", data, off), None
            off += 12
        else:
            nh, nt, nf, na = struct.unpack_from("<IIII", data, off)
            off += 16
        if off + nh + (nt or 0) + nf + na != len(data):
            raise ValueError("the record's lengths do not add up to its size")
        head = json.loads(data[off : off + nh])
        off += nh
        if nt is None:
            head["trail"] = [row[:TRAIL_COLUMNS] for row in head["trail"]]  # v1 kept the speed scale too
        else:
            head["trail"] = np.frombuffer(data[off : off + nt], "<f8").reshape(-1, TRAIL_COLUMNS).tolist()
            off += nt
        return cls(**head, filter_bytes=data[off : off + nf], sbev_bytes=data[off + nf : off + nf + na])


def new_session_id() -> str:
    return secrets.token_urlsafe(24)  # 192 random bits


def key_hash(api_key: str | None) -> str | None:
    return None if api_key is None else hashlib.sha256(api_key.encode()).hexdigest()


class SessionStore(Protocol):
    def create(self, state: SessionState) -> None: ...
    def get(self, session_id: str) -> tuple[SessionState, int] | None: ...
    def put(self, state: SessionState, version: int) -> bool: ...
    def delete(self, session_id: str) -> bool: ...
    def count(self) -> int: ...
    def ids(self) -> list[str]: ...
    def ping(self) -> bool: ...
    def close(self) -> None: ...


class MemoryStore:
    """Bounded, idle sessions expire after ``ttl_s``; thread-safe."""

    def __init__(self, max_sessions: int, ttl_s: float):
        self.max_sessions = max_sessions
        self.ttl_s = ttl_s
        self._lock = threading.Lock()
        self._data: OrderedDict[str, tuple[bytes, int, float]] = OrderedDict()  # id -> blob, version, last use

    def _expire(self, now: float) -> None:
        while self._data:
            sid, (_, _, seen) = next(iter(self._data.items()))
            if now - seen <= self.ttl_s:
                break
            del self._data[sid]

    def create(self, state: SessionState) -> None:
        now = time.monotonic()
        with self._lock:
            self._expire(now)
            if len(self._data) >= self.max_sessions:
                raise TooMany(f"{len(self._data)} live sessions, the server's limit")
            self._data[state.session_id] = (state.to_bytes(), 1, now)

    def get(self, session_id: str) -> tuple[SessionState, int] | None:
        now = time.monotonic()
        with self._lock:
            self._expire(now)
            item = self._data.get(session_id)
        if item is None:
            return None
        return SessionState.from_bytes(item[0]), item[1]

    def put(self, state: SessionState, version: int) -> bool:
        now = time.monotonic()
        with self._lock:
            item = self._data.get(state.session_id)
            if item is None or item[1] != version:
                return False
            self._data[state.session_id] = (state.to_bytes(), version + 1, now)
            self._data.move_to_end(state.session_id)  # oldest use first, for expiry
            return True

    def delete(self, session_id: str) -> bool:
        with self._lock:
            return self._data.pop(session_id, None) is not None

    def count(self) -> int:
        with self._lock:
            self._expire(time.monotonic())
            return len(self._data)

    def ids(self) -> list[str]:
        with self._lock:
            self._expire(time.monotonic())
            return list(self._data)

    def ping(self) -> bool:
        return True

    def close(self) -> None:
        pass


class RedisStore:
    """Sessions in Redis, shared by every replica pointed at the same server.

    ``sbev:s:{id}`` is a hash {blob, ver} with the idle TTL; ``sbev:live`` a sorted set of ids by
    last use, for counting and listing. Compare-and-set runs as one Lua script, atomic in Redis.
    """

    _PUT = """
    if redis.call('HGET', KEYS[1], 'ver') ~= ARGV[1] then return 0 end
    redis.call('HSET', KEYS[1], 'blob', ARGV[2], 'ver', tostring(tonumber(ARGV[1]) + 1))
    redis.call('PEXPIRE', KEYS[1], ARGV[3])
    redis.call('ZADD', KEYS[2], ARGV[4], ARGV[5])
    return 1
    """
    _CREATE = """
    redis.call('ZREMRANGEBYSCORE', KEYS[2], '-inf', ARGV[4])
    if redis.call('ZCARD', KEYS[2]) >= tonumber(ARGV[5]) then return -1 end
    if redis.call('EXISTS', KEYS[1]) == 1 then return 0 end
    redis.call('HSET', KEYS[1], 'blob', ARGV[1], 'ver', '1')
    redis.call('PEXPIRE', KEYS[1], ARGV[2])
    redis.call('ZADD', KEYS[2], ARGV[3], ARGV[6])
    return 1
    """

    def __init__(self, url: str, max_sessions: int, ttl_s: float, prefix: str = "sbev"):
        import redis

        self.max_sessions = max_sessions
        self.ttl_ms = int(ttl_s * 1000)
        self.prefix = prefix
        self._redis = redis.Redis.from_url(url, socket_timeout=5.0, socket_connect_timeout=5.0)
        self._put = self._redis.register_script(self._PUT)
        self._create = self._redis.register_script(self._CREATE)
        self._errors = (redis.RedisError, OSError)

    def _key(self, sid: str) -> str:
        return f"{self.prefix}:s:{sid}"

    @property
    def _live(self) -> str:
        return f"{self.prefix}:live"

    def _call(self, fn, *args, **kwargs):
        try:
            return fn(*args, **kwargs)
        except self._errors as exc:
            raise Unavailable(f"session store unreachable ({exc})") from None

    def create(self, state: SessionState) -> None:
        now = time.time()
        rc = self._call(
            self._create,
            keys=[self._key(state.session_id), self._live],
            args=[state.to_bytes(), self.ttl_ms, now, now - self.ttl_ms / 1000, self.max_sessions, state.session_id],
        )
        if rc == -1:
            raise TooMany("live sessions are at the server's limit")
        if rc == 0:
            raise Unavailable("session id collision; try again")

    def get(self, session_id: str) -> tuple[SessionState, int] | None:
        blob, ver = self._call(self._redis.hmget, self._key(session_id), ["blob", "ver"])
        if blob is None or ver is None:
            return None
        return SessionState.from_bytes(blob), int(ver)

    def put(self, state: SessionState, version: int) -> bool:
        keys = [self._key(state.session_id), self._live]
        args = [str(version), state.to_bytes(), self.ttl_ms, time.time(), state.session_id]
        return bool(self._call(self._put, keys=keys, args=args))

    def delete(self, session_id: str) -> bool:
        pipe = self._redis.pipeline()
        pipe.delete(self._key(session_id))
        pipe.zrem(self._live, session_id)
        removed, _ = self._call(pipe.execute)
        return bool(removed)

    def count(self) -> int:
        self._call(self._redis.zremrangebyscore, self._live, "-inf", time.time() - self.ttl_ms / 1000)
        return int(self._call(self._redis.zcard, self._live))

    def ids(self) -> list[str]:
        self.count()
        return [i.decode() for i in self._call(self._redis.zrange, self._live, 0, -1)]

    def ping(self) -> bool:
        try:
            return bool(self._redis.ping())
        except self._errors:
            return False

    def close(self) -> None:
        self._redis.close()


def open_store(url: str, max_sessions: int, ttl_s: float) -> SessionStore:
    if url == "memory":
        return MemoryStore(max_sessions, ttl_s)
    return RedisStore(url, max_sessions, ttl_s)
