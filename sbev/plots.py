"""Pictures people look at: topological maps, S-BEV previews, disparity maps (PNG)."""

from __future__ import annotations

from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402

from sbev.io import atomic_write_bytes  # noqa: E402
from sbev.labels import SBEV_CLASSES, ClassTable  # noqa: E402
from sbev.topo import TopoMap  # noqa: E402


def save_figure(fig: plt.Figure, path: Path) -> None:
    import io

    buf = io.BytesIO()
    fig.savefig(buf, format="png", dpi=110, bbox_inches="tight")
    plt.close(fig)
    atomic_write_bytes(path, buf.getvalue())


def plot_topo_map(path: Path, poses_map: np.ndarray, topo: TopoMap, node_of_frame: np.ndarray, title: str) -> None:
    fig, ax = plt.subplots(figsize=(8, 8))
    ax.scatter(poses_map[:, 0], poses_map[:, 1], c=node_of_frame % 20, cmap="tab20", s=2, label="frames (by node)")
    n = topo.nodes_map
    ax.quiver(n[:, 0], n[:, 1], np.cos(n[:, 2]), np.sin(n[:, 2]), color="k", scale=40, width=0.003, label="nodes")
    ax.set_aspect("equal")
    ax.set_xlabel("x [m]")
    ax.set_ylabel("y [m]")
    c = topo.config
    ax.set_title(f"{title}: {len(topo)} nodes ({c.translation_m:g} m / {c.heading_deg:g} deg)")
    ax.legend(loc="best")
    save_figure(fig, path)


def plot_disparity(path: Path, left_rgb: np.ndarray, disparity_px: np.ndarray, valid: np.ndarray, title: str) -> None:
    fig, axes = plt.subplots(1, 2, figsize=(12, 4.5))
    axes[0].imshow(left_rgb)
    axes[0].set_title("left image")
    shown = np.where(valid, disparity_px, np.nan)
    im = axes[1].imshow(shown, cmap="magma")
    axes[1].set_title(title)
    fig.colorbar(im, ax=axes[1], label="disparity [px]")
    for ax in axes:
        ax.axis("off")
    save_figure(fig, path)


def plot_sbev(path: Path, raster: np.ndarray, m_per_px: float, title: str, table: ClassTable = SBEV_CLASSES) -> None:
    fig, ax = plt.subplots(figsize=(6, 6.5))
    n = raster.shape[0]
    extent = (n / 2 * m_per_px, -n / 2 * m_per_px, 0.0, n * m_per_px)  # y left, x forward
    ax.imshow(table.colorize(raster), extent=extent)
    ax.set_xlabel("y (left) [m]")
    ax.set_ylabel("x (forward) [m]")
    present = [i for i in np.unique(raster) if i > 0]
    handles = [plt.Rectangle((0, 0), 1, 1, color=np.array(table.colors_rgb[i]) / 255.0) for i in present]
    ax.legend(handles, [table.names[i] for i in present], loc="upper right", fontsize=7)
    ax.set_title(title)
    save_figure(fig, path)


def plot_bundle(path: Path, bundle, panels: int = 4) -> None:
    """The bundle's topological map (node poses, index rows per node) beside a few node averages."""
    m = bundle.manifest
    nodes = bundle.nodes_map
    rows = np.bincount(bundle.row_to_node(), minlength=len(nodes))
    avg = bundle.node_average()
    shown = np.linspace(0, len(nodes) - 1, min(panels, len(nodes))).astype(int) if avg is not None else []
    fig = plt.figure(figsize=(13, 6))
    ax = fig.add_axes([0.04, 0.08, 0.5, 0.84])
    sc = ax.scatter(nodes[:, 0], nodes[:, 1], c=rows, cmap="viridis", s=18, zorder=3)
    ax.quiver(nodes[:, 0], nodes[:, 1], np.cos(nodes[:, 2]), np.sin(nodes[:, 2]), scale=40, width=0.003, color="k")
    for k in shown:
        ax.annotate(str(k), nodes[k, :2], color="red", fontsize=9)
    fig.colorbar(sc, ax=ax, label="index rows per node")
    ax.set_aspect("equal")
    ax.set_xlabel("x [m]")
    ax.set_ylabel("y [m]")
    ax.set_title(
        f"{len(nodes)} nodes, {m.faiss_rows} index rows; "
        f"node accuracy {m.metrics.get('node_accuracy', float('nan')) * 100:.1f} %"
    )
    spec = m.bev_spec
    for j, k in enumerate(shown):
        sub = fig.add_axes([0.6 + 0.2 * (j % 2), 0.52 - 0.44 * (j // 2), 0.18, 0.4])
        sub.imshow(
            SBEV_CLASSES.colorize(avg[k]),
            extent=(
                spec.size_px / 2 * spec.m_per_px,
                -spec.size_px / 2 * spec.m_per_px,
                0,
                spec.size_px * spec.m_per_px,
            ),
        )
        sub.set_title(f"node {k} average", fontsize=9)
        sub.tick_params(labelsize=7)
    save_figure(fig, path)
