"""The evaluation's figures: error distributions (paper Fig. 5) and the route coloured by error
(paper Fig. 7)."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from sbev.evaluation.metrics import errors_vehicle
from sbev.plots import plt, save_figure


def plot_errors(path: Path, run, title: str) -> None:
    s = run.scored
    raw = errors_vehicle(run.truth_map[s], run.replay.pose_raw[s])
    fused = errors_vehicle(run.truth_map[s], run.replay.pose_fused[s])
    fig, axes = plt.subplots(1, 2, figsize=(11, 4))
    for ax, col, what in ((axes[0], 0, "longitudinal"), (axes[1], 1, "lateral")):
        both = np.concatenate([raw[:, col], fused[:, col]])
        both = both[np.isfinite(both)]
        lim = float(np.percentile(np.abs(both), 98)) if len(both) else 1.0
        bins = np.linspace(-max(lim, 0.1), max(lim, 0.1), 61)
        for e, label, colour in ((raw[:, col], "raw S-BEV", "tab:orange"), (fused[:, col], "filtered", "tab:blue")):
            e = e[np.isfinite(e)]
            if len(e):
                ax.hist(np.clip(e, bins[0], bins[-1]), bins=bins, alpha=0.6, color=colour,
                        label=f"{label} (MAE {np.abs(e).mean():.2f} m)")  # fmt: skip
        ax.set_xlabel(f"{what} error [m]")
        ax.set_ylabel("frames")
        ax.legend()
    fig.suptitle(title)
    save_figure(fig, path)


def route_view(xy_m: np.ndarray, margin_share: float = 0.05, min_margin_m: float = 5.0) -> np.ndarray:
    """(2, 2) x and y limits (m) that hold every finite point of ``xy_m`` (N, 2), with a margin
    of ``margin_share`` of the larger span and at least ``min_margin_m``: a test driven over part
    of a map is drawn at its own scale, not the whole map's."""
    xy_m = xy_m[np.isfinite(xy_m).all(axis=1)]
    if not len(xy_m):
        return np.array([[-1.0, 1.0], [-1.0, 1.0]])
    lo, hi = xy_m.min(axis=0), xy_m.max(axis=0)
    margin = max(margin_share * float(np.max(hi - lo)), min_margin_m)
    return np.stack([lo - margin, hi + margin], axis=1)


def _route_layout(view_m: np.ndarray) -> tuple[int, int, dict]:
    """Rows, columns and figure size for the two route panels at equal axes over ``view_m``
    (``route_view``'s limits): side by side for a compact route, one above the other for a long
    thin one (a highway), so neither fills its canvas with blank margins."""
    span = view_m[:, 1] - view_m[:, 0]
    ratio = max(float(span[1]) / max(float(span[0]), 1e-6), 0.12)  # height / width; the caps bound tall ones
    if ratio < 0.3:
        return 2, 1, {"figsize": (14, min(24.0 * ratio + 2.0, 14.0))}  # two 12-inch-wide panels
    return 1, 2, {"figsize": (14, min(5.2 * ratio + 1.3, 9.0))}  # two panels about 5.2 inches wide


def plot_route(path: Path, run, nodes_map: np.ndarray, title: str) -> None:
    s = run.scored
    truth = run.truth_map
    raw, fused = run.replay.pose_raw[s], run.replay.pose_fused[s]
    err_raw = np.linalg.norm(raw[:, :2] - truth[s, :2], axis=1)
    err_fused = np.linalg.norm(fused[:, :2] - truth[s, :2], axis=1)
    vmax = float(np.nanpercentile(np.concatenate([err_raw, err_fused]), 95)) if np.isfinite(err_fused).any() else 1.0
    # the test's ground truth and what was estimated: map nodes beyond them are cut off
    view = route_view(np.concatenate([truth[:, :2], raw[:, :2], fused[:, :2]]))
    rows, cols, size = _route_layout(view)
    # "compressed": the layout for equal-aspect panels (no blank band between them and the title)
    fig, axes = plt.subplots(rows, cols, sharex=True, sharey=True, layout="compressed", **size)
    axes = axes.ravel()
    for ax, est, err, label in ((axes[0], raw, err_raw, "raw S-BEV"), (axes[1], fused, err_fused, "filtered")):
        ax.plot(truth[:, 0], truth[:, 1], color="0.6", lw=1, label="ground truth")
        ax.scatter(nodes_map[:, 0], nodes_map[:, 1], marker="^", s=18, color="k", label="map nodes")
        ok = np.isfinite(err)
        sc = ax.scatter(
            est[ok, 0], est[ok, 1], c=err[ok], s=4, cmap="viridis", vmin=0, vmax=max(vmax, 0.1), label=label
        )
        ax.set_aspect("equal")
        ax.set_xlim(*view[0])
        ax.set_ylim(*view[1])
        ax.set_title(f"{label}: mean position error {np.nanmean(err):.2f} m")
        if ax is axes[-1] or rows == 1:
            ax.set_xlabel("x [m]")
        ax.legend(loc="best", fontsize=8)
    for ax in axes[:1] if rows == 1 else axes:
        ax.set_ylabel("y [m]")
    fig.colorbar(sc, ax=axes, shrink=0.7, label="position error [m]")
    fig.suptitle(title)
    save_figure(fig, path)
