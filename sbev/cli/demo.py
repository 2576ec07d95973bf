"""``sbev demo`` (``make demo``): from nothing to a live localization service driven by two clients.

1. the demo map: the synthetic world on the real KITTI 00 route, 1 km mapped once in clear weather
   (``demo`` preset), its segmenter also taught a robot's view on another stretch of sidewalk, built
   only when not cached;
2. ``sbev serve`` (HTTP and gRPC, in-memory sessions) with the live map page at ``/``;
3. two simulated clients at real-time speed, in weathers the map never saw: a car over HTTP in fog
   and a delivery robot on the sidewalk over gRPC in rain;
4. a table per client: frames, node accuracy, filtered error against ground truth, latency.

Ctrl-C stops the clients, then the server (which drains), and exits.
"""

from __future__ import annotations

import threading
import time
from dataclasses import dataclass
from pathlib import Path

from sbev.evaluation.cache import build_map, default_cache_dir, simulated_drive
from sbev.sim.scene import SimConfig

WORLD = dict(route="kitti00", seed=7, resolution="half")


@dataclass(frozen=True)
class DemoClient:
    name: str
    protocol: str  # http or grpc
    sim: SimConfig


def demo_clients(frames: int) -> list[DemoClient]:
    return [
        DemoClient(
            "car (HTTP, fog)", "http", SimConfig(**WORLD, vehicle="V2", weather="fog", start_m=100.0, frames=frames)
        ),
        DemoClient(
            "robot (gRPC, rain)",
            "grpc",
            SimConfig(**WORLD, vehicle="R1", rig="robot", weather="rain", start_m=100.0, frames=frames),
        ),
    ]


def _map_drive_config(length_m: float) -> SimConfig:
    return SimConfig(**WORLD, vehicle="V1", weather="clone", length_m=length_m)


def _segmenter_drive_configs() -> list[SimConfig]:
    """What the segmenter learns besides the map's car: a robot on the sidewalk, in the map's clear
    weather, 400 m further along the route than the robot client's drive (no rain, not its place)."""
    return [SimConfig(**WORLD, vehicle="R2", rig="robot", weather="clone", start_m=500.0, frames=600)]


def bench_drive(cache: Path, frames: int, workers: int) -> Path:
    """``sbev bench service``'s default drive: a car of the demo world (the demo map's), cached."""
    return simulated_drive(
        cache, SimConfig(**WORLD, vehicle="V2", weather="clone", start_m=100.0, frames=frames), workers, True
    )


def demo_map(cache: Path, preset: str, length_m: float, workers: int) -> Path:
    """The map bundle, from the cache when it is there (seconds), else simulated and trained."""
    try:
        from models.config import resolve
    except ImportError as exc:
        from sbev.errors import ConfigError

        raise ConfigError(f"building the demo map needs the training extras ({exc}); or pass --map") from None
    t = time.perf_counter()
    drive = simulated_drive(cache, _map_drive_config(length_m), workers, True)
    seg_drives = [simulated_drive(cache, c, workers, True) for c in _segmenter_drive_configs()]
    bundle = build_map(cache, resolve(preset, threads=workers), [drive], True, seg_drives)
    print(f"demo map ready in {time.perf_counter() - t:.0f} s: {bundle}")
    return bundle


def _table(rows: list[tuple[str, dict]]) -> str:
    head = f"{'client':22s} {'frames':>6s} {'node acc':>9s} {'filtered err':>13s} {'lat/long':>13s}"
    head += f" {'p50 ms':>7s} {'p99 ms':>7s}"
    lines = [head, "-" * len(head)]

    def f(v, fmt):
        return "-" if v is None else format(v, fmt)

    for name, s in rows:
        acc = None if s.get("node_accuracy") is None else 100 * s["node_accuracy"]
        latlong = (
            "-"
            if s.get("filtered_mae_lat_m") is None
            else f"{s['filtered_mae_lat_m']:.2f}/{s['filtered_mae_long_m']:.2f} m"
        )
        lines.append(
            f"{name:22s} {s['frames']:6d} {f(acc, '8.1f') + '%':>9s} {f(s.get('filtered_mae_m'), '11.2f') + ' m':>13s} "
            f"{latlong:>13s} {f(s.get('latency_ms_p50'), '7.1f'):>7s} {f(s.get('latency_ms_p99'), '7.1f'):>7s}"
        )
    return "\n".join(lines)


def run_demo(
    out: Path,
    cache: Path | None,
    map_path: Path | None,
    preset: str,
    length_m: float,
    frames: int,
    realtime: bool,
    http_port: int,
    grpc_port: int,
    keep_serving: bool,
    workers: int,
) -> dict:
    from client.replay import replay_drive
    from sbev.io import atomic_write_json
    from service.process import start_server

    cache = Path(cache or default_cache_dir())
    out.mkdir(parents=True, exist_ok=True)
    bundle = map_path or demo_map(cache, preset, length_m, workers)
    clients = demo_clients(frames)
    drives = [simulated_drive(cache, c.sim, workers, True) for c in clients]
    server = start_server(
        bundle, out / "server", env={"SBEV_SESSIONS": "memory"}, http_port=http_port, grpc_port=grpc_port
    )
    stop = threading.Event()
    results: dict[str, dict] = {}
    errors: list[str] = []
    try:
        print(f"\nlive map: {server.http_url}/   (HTTP {server.http_url}, gRPC {server.grpc_target})\n", flush=True)

        def drive(k: int) -> None:
            c = clients[k]
            try:
                r = replay_drive(
                    drives[k],
                    http=server.http_url if c.protocol == "http" else None,
                    grpc_target=server.grpc_target if c.protocol == "grpc" else None,
                    map_info_url=server.http_url,
                    realtime=realtime,
                    out=out / f"{c.sim.vehicle}.tum",
                    vehicle_id=c.name.split()[0] + "-" + c.sim.vehicle,
                    stop=stop,
                    bar_position=k,
                    label=c.name,
                )
                results[c.name] = r.summary
            except Exception as exc:  # shown in the table's place, never swallowed
                errors.append(f"{c.name}: {type(exc).__name__}: {exc}")

        threads = [threading.Thread(target=drive, args=(k,), daemon=True) for k in range(len(clients))]
        for th in threads:
            th.start()
        try:
            while any(th.is_alive() for th in threads):
                time.sleep(0.2)
            if keep_serving:
                print(f"drives done; still serving {server.http_url}/ until Ctrl-C", flush=True)
                while True:
                    time.sleep(1.0)
        except KeyboardInterrupt:
            print("\nCtrl-C: stopping the clients and the server", flush=True)
            stop.set()
            for th in threads:
                th.join(30)
    finally:
        stop.set()
        rc = server.stop()
    rows = [(c.name, results[c.name]) for c in clients if c.name in results]
    print("\n" + _table(rows))
    for e in errors:
        print("error:", e)
    summary = {"bundle": str(bundle), "clients": dict(rows), "errors": errors, "server_exit": rc}
    atomic_write_json(out / "demo.json", summary)
    print(f"\ntrajectories (TUM) and demo.json in {out}/; server stopped (exit {rc})")
    return summary
