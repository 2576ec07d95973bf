"""``results.json``, ``report.md`` and the plots of an evaluation."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from sbev import dashes
from sbev.bundle import Bundle
from sbev.evaluation.suite import Suite
from sbev.io import atomic_write_json, atomic_write_text

# the targets (the paper's figures where it has them)
TARGETS = {
    "node_accuracy": 0.99,
    "node_accuracy_other_lane": 0.95,
    "mae_x_m": 0.27,
    "mae_y_m": 0.04,
    "mae_theta_deg": 0.2,
    "fused_mae_lat_m": 0.5,
    "fused_mae_long_m": 0.5,
}
HARD_WEATHERS = ("fog", "rain", "night")
SECTIONS = (  # results.json key -> report heading, in report order
    ("fine_pose", "Fine pose options (same map, same retrieval, same filter)"),
    ("retrieval", "Retrieval options (same S-BEVs, same filter)"),
    ("ablations", "Ablations (paper Table III)"),
    ("oracle", "Oracle rows (ground truth where named)"),
    ("baselines", "Baselines (same frames; fused with the same filter)"),
)
COLUMNS = [
    ("frames", "frames", "{:d}"),
    ("node_accuracy", "node acc", "{:.1%}"),
    ("mae_x_m", "x m", "{:.2f}"),
    ("mae_y_m", "y m", "{:.2f}"),
    ("mae_theta_deg", "θ deg", "{:.2f}"),
    ("raw_mae_lat_m", "raw lat m", "{:.2f}"),
    ("raw_mae_long_m", "raw long m", "{:.2f}"),
    ("fused_mae_lat_m", "fused lat m", "{:.2f}"),
    ("fused_mae_long_m", "fused long m", "{:.2f}"),
    ("gnss_mae_lat_m", "GNSS lat m", "{:.2f}"),
    ("gnss_mae_long_m", "GNSS long m", "{:.2f}"),
    ("ms_per_frame", "ms/frame", "{:.1f}"),
]


def _cell(value, fmt: str) -> str:
    if value is None or (isinstance(value, float) and not np.isfinite(value)):
        return "–"
    return fmt.format(value)


def table(rows: dict[str, dict], first: str = "test") -> str:
    cols = [c for c in COLUMNS if any(c[0] in r for r in rows.values())]
    lines = ["| " + " | ".join([first] + [c[1] for c in cols]) + " |", "|" + "---|" * (len(cols) + 1)]
    for name, r in rows.items():
        lines.append("| " + " | ".join([name] + [_cell(r.get(c[0]), c[2]) for c in cols]) + " |")
    return "\n".join(lines)


def shortfalls(suite: Suite, results: dict) -> list[str]:
    """Each target missed, and by how much."""
    map_lanes = {d.lane or 0 for d in suite.map}
    notes = []
    for name, r in results["tests"].items():
        rig = r.get("rig") or suite.rig  # another rig's view is the other lane's case at least
        other_lane = rig != suite.rig or (rig == "car" and (r.get("lane") or 0) not in map_lanes)
        key = "node_accuracy_other_lane" if other_lane else "node_accuracy"
        acc = r.get("node_accuracy")
        if acc is not None and acc < TARGETS[key]:  # two decimals: one read 98.99 % as "99.0%, short by 0.0%"
            notes.append(
                f"{name}: node accuracy {acc:.2%}, target {TARGETS[key]:.0%} "
                f"(short by {100 * (TARGETS[key] - acc):.2f} points)"
            )
        for k in ("mae_x_m", "mae_y_m", "mae_theta_deg", "fused_mae_lat_m", "fused_mae_long_m"):
            v = r.get(k)
            if v is not None and v > TARGETS[k]:
                notes.append(f"{name}: {k} {v:.3g}, target ≤ {TARGETS[k]:g} ({v / TARGETS[k]:.1f}x)")
        if r.get("weather") in HARD_WEATHERS:
            for b, per_test in results["baselines"].items():
                other = per_test.get(name, {})
                for k in ("fused_mae_lat_m", "fused_mae_long_m"):
                    if other.get(k) is not None and r.get(k) is not None and other[k] < r[k]:
                        notes.append(f"{name}: baseline {b} has lower {k} ({other[k]:.2f} vs ours {r[k]:.2f})")
                if other.get("node_accuracy") is not None and acc is not None and other["node_accuracy"] > acc:
                    notes.append(
                        f"{name}: baseline {b} has higher node accuracy "
                        f"({other['node_accuracy']:.1%} vs ours {acc:.1%})"
                    )
    return notes


def _dash_note(metrics: dict) -> str:
    note = dashes.describe(metrics)
    return f"; {note}" if note else ""


def write(out: Path, suite: Suite, results: dict, runs: dict, bundle: Bundle) -> None:
    from sbev.evaluation.plots import plot_errors, plot_route

    plots = out / "plots"
    plots.mkdir(parents=True, exist_ok=True)
    figures = {}
    for name, run in runs.items():
        safe = "".join(ch if ch.isalnum() or ch in "-_." else "_" for ch in name)
        figures[name] = (plots / f"{safe}_errors.png", plots / f"{safe}_route.png")
        plot_errors(figures[name][0], run, f"{suite.name} / {name}: error distribution (paper Fig. 5)")
        plot_route(figures[name][1], run, bundle.nodes_map, f"{suite.name} / {name}: route (paper Fig. 7)")
    results["plots"] = {k: [str(p.relative_to(out)) for p in v] for k, v in figures.items()}
    atomic_write_json(out / "results.json", results)

    cfg = results["config"]
    kf = bundle.manifest.fine_pose.keyframes
    md = [
        f"# sbev eval: {suite.name}",
        "",
        f"World `{suite.world.route}` seed {suite.world.seed}, rig {suite.rig} ({suite.resolution}), preset "
        f"`{suite.preset}`; map of {cfg['map_nodes']} nodes from {cfg['map_frames']} frames. Every frame went "
        "through SGBM+WLS depth and the map's segmenter (oracle rows say otherwise). Retrieval "
        f"`vote_k={suite.track.vote_k}`, `gated={suite.track.gated}`. Time: {cfg['timings_s']['total_s']:.0f} s "
        f"on {cfg['software']['cpu_count']} CPUs ({cfg['software']['cpu']['model']}).",
        "",
        f"Fine pose: `{bundle.manifest.fine_pose.method}`"
        + (
            f" (registration against the node references of the {bundle.manifest.fine_pose.candidates} nearest "
            "retrieved nodes, seeded by the filter's prediction while retrieval is gated and by the regressor "
            "otherwise"
            + (
                f", then against the {kf.candidates} nearest keyframes "
                f"({kf.spacing_m:g} m apart or turned "
                f"{kf.spacing_deg:g}°; the poses of those agreeing within "
                f"{kf.fuse_share:g} of the best averaged), or, without a prior, "
                "every keyframe of the node reached"
                + (
                    f" (each searched along the road half-way to its farther neighbour in its lane plus "
                    f"{kf.relocalize_gap_margin_m:g} m, {kf.search.search_x_m:g}-{kf.prior_window_m:g} m)"
                    if kf.relocalize_gap_margin_m is not None and kf.prior_window_m > kf.search.search_x_m
                    else ""
                )
                + ", of those within "
                f"{kf.relocalize_share:g} of the best coarse agreement the best "
                "refined agreement plus "
                f"{kf.relocalize_along_weight:g} times that of the classes that "
                "say where along the road one stands taken"
                + (
                    f" (of those within {kf.relocalize_landmark_tie:g} of that total, "
                    f"{kf.relocalize_landmark_min_m:g} m or more from it and facing within "
                    f"{kf.relocalize_landmark_max_turn_deg:g}° and placing the vehicle within "
                    f"{kf.relocalize_landmark_max_across_m:g} m across of it, the one whose "
                    f"{', '.join(kf.landmark_classes)} "
                    + ("agree most beyond chance)" if kf.relocalize_landmark_beyond_chance else "agree most)")
                    if kf.relocalize_landmark_tie > 0
                    else ""
                )
                + f", then the near step from its pose against its {kf.relocalize_near[0]} "
                f"nearest keyframes (those within {kf.relocalize_near[1]:g} of the best "
                "averaged; all of it again with "
                f"mismatch weight {kf.relocalize_mismatch_weight:g} where that pose "
                "disagrees with its nearest keyframe on more than "
                f"{kf.relocalize_disagreement:g} of the cells both fill)"
                + (
                    f"; each keyframe's empty cells outside the map's footprint (cells filled in over "
                    f"{suite.keyframe_fill.footprint_share:g} of the keyframes) filled from the keyframes up to "
                    f"{suite.keyframe_fill.behind_m:g} m behind it"
                    + (f" and {suite.keyframe_fill.ahead_m:g} m ahead" if suite.keyframe_fill.ahead_m > 0 else "")
                    if suite.keyframe_fill is not None
                    else ""
                )
                + "; while the "
                "filter's position sigma is below "
                f"{suite.track.direct_max_sigma_m:g} m and its heading sigma below "
                f"{suite.track.direct_max_sigma_deg:g}°, straight against the keyframes near its prediction "
                f"(within {suite.track.prior_window_sigmas:g} of its sigmas, at most "
                f"{kf.prior_window_m:g} m along the road; dashes and posts searched "
                f"{kf.search.along_window_m:g} m around the optimum{_dash_note(bundle.manifest.metrics)}). "
                "Table II relocalizes over the true node's keyframes"
                if bundle.manifest.keyframes
                else ""
            )
            + "; the measurement's node is the node nearest to the registered pose)."
            if bundle.manifest.fine_pose.method == "register"
            else " (the paper's regressor)."
        ),
        "",
        "node acc: share of frames matched to their true nearest node; x, y, θ: the fine localizer relative "
        "to the true node given the true node (Table II); raw/fused: end-to-end before/after the filter, "
        "in the vehicle frame; ms/frame: server time of one S-BEV step (encoder, search, fine pose, filter).",
        "",
        "## Tests",
        "",
        table(results["tests"]),
    ]
    for key, heading in SECTIONS:
        if results[key]:
            md += ["", f"## {heading}", ""]
            for row, per_test in results[key].items():
                md += [f"### {row}", "", table(per_test), ""]
    notes = shortfalls(suite, results)
    md += ["", "## Against the targets", ""]
    md += [f"- {n}" for n in notes] if notes else ["- every target met"]
    md += ["", "## Plots", ""]
    for name, (errors, route) in figures.items():
        md += [f"- {name}: [{errors.name}](plots/{errors.name}), [{route.name}](plots/{route.name})"]
    md += ["", "## Configuration", "", "```json", _json(cfg), "```", ""]
    atomic_write_text(out / "report.md", "\n".join(md))


def _json(obj) -> str:
    import json

    return json.dumps(obj, indent=2, default=str)
