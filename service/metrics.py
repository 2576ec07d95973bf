"""Prometheus metrics of one server process (its own registry, so tests can run several)."""

from __future__ import annotations

from prometheus_client import CollectorRegistry, Counter, Gauge, Histogram, generate_latest

_BUCKETS_S = (0.001, 0.0025, 0.005, 0.01, 0.025, 0.05, 0.1, 0.25, 0.5, 1.0, 2.5, 5.0, 10.0)


class Metrics:
    def __init__(self) -> None:
        r = self.registry = CollectorRegistry()
        self.request_seconds = Histogram(
            "sbev_request_seconds", "Request latency by route", ["protocol", "route"], buckets=_BUCKETS_S, registry=r
        )
        self.stage_seconds = Histogram(
            "sbev_stage_seconds", "Server time per frame stage", ["stage"], buckets=_BUCKETS_S, registry=r
        )
        self.frames = Counter("sbev_frames_total", "Frames localized", ["protocol", "kind"], registry=r)
        self.gated = Counter("sbev_gated_measurements_total", "S-BEV measurements the filter gated out", registry=r)
        self.errors = Counter("sbev_errors_total", "Refused requests by error code", ["code"], registry=r)
        self.sessions_created = Counter("sbev_sessions_created_total", "Sessions created", registry=r)
        self.live_sessions = Gauge("sbev_live_sessions", "Live sessions in the store", registry=r)
        self.map_version = Gauge("sbev_active_map_version", "Active map version (0: none)", registry=r)

    def frame(self, protocol: str, kind: str, out) -> None:
        self.frames.labels(protocol, kind).inc()
        if out.gated:
            self.gated.inc()
        for stage, ms in out.timings_ms.items():
            self.stage_seconds.labels(stage).observe(ms / 1e3)

    def render(self, live_sessions: int, map_version: int) -> bytes:
        self.live_sessions.set(live_sessions)
        self.map_version.set(map_version)
        return generate_latest(self.registry)
