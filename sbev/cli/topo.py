"""``sbev topo``: a route's topological map, as JSON and a plot."""

from __future__ import annotations

from pathlib import Path

from sbev.geometry import path_length_m
from sbev.io import atomic_write_json
from sbev.plots import plot_topo_map
from sbev.routes import load_route
from sbev.topo import TopoConfig, build_topo_map


def run_topo(route_spec: str, out: Path, preset: str) -> dict:
    route = load_route(route_spec)
    config = TopoConfig.preset(preset)
    topo = build_topo_map(route.poses_map, config)
    assignment = topo.assign(route.poses_map)
    summary = {
        "route": route.name,
        "frames": len(route.poses_map),
        "length_m": path_length_m(route.poses_map),
        "nodes": len(topo),
        "max_translation_m": float(assignment.translation_m.max()),
        "max_heading_deg": float(assignment.heading_rad.max() * 180 / 3.141592653589793),
        "origin_m": route.origin_m.tolist(),
    }
    out.mkdir(parents=True, exist_ok=True)
    atomic_write_json(out / "nodes.json", {**summary, **topo.to_dict()})
    plot_topo_map(out / "topo.png", route.poses_map, topo, assignment.node, route.name)
    print(
        f"{route.name}: {summary['length_m']:.0f} m, {summary['frames']} frames -> {len(topo)} nodes "
        f"(frames within {summary['max_translation_m']:.1f} m / {summary['max_heading_deg']:.1f} deg of their node); "
        f"{out / 'topo.png'}"
    )
    return summary
