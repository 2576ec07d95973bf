"""``sbev map build | inspect | segeval``."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
from pydantic import ValidationError

from sbev.bundle import load_bundle
from sbev.dashes import describe
from sbev.errors import ConfigError, validation_message
from sbev.io import atomic_write_json, read_json_object
from sbev.labels import SBEV_CLASSES


def run_build(
    drives: list[Path],
    out: Path,
    preset: str,
    ablation: str,
    seed: int,
    device: str,
    oracle: tuple[str, ...],
    segmenter: Path | None = None,
    build: Path | None = None,
    segmenter_drives: list[Path] = (),
) -> None:
    try:
        from models.build import main
        from models.config import resolve
    except ImportError as exc:
        raise ConfigError(
            f"map building needs the training extras (pip install 'sbev-localization[train]'): {exc}"
        ) from None
    settings = read_json_object(build, "build settings file") if build is not None else None
    try:
        conf = resolve(
            preset, settings, ablation=ablation, seed=seed, device=device, oracle=oracle, segmenter_config=segmenter
        )
    except ValidationError as exc:  # the file's key, not the whole config's
        raise ConfigError(f"{build or 'map build'}: {validation_message(exc, 'build')}") from None
    result = main(conf, drives, out, segmenter_drive_paths=segmenter_drives)
    m, t = result["metrics"], result["timings_s"]
    print(
        f"wrote {out} ({out.stat().st_size / 1e6 if out.is_file() else 0:.1f} MB): {result['nodes']} nodes, "
        f"{result['frames']} frames, built in {t['total_s']:.0f} s\n"
        f"held-out {m['heldout_frames']} frames: node accuracy {m['node_accuracy'] * 100:.1f} %, "
        f"x {m['mae_x_m']:.2f} m, y {m['mae_y_m']:.2f} m, theta {m['mae_theta_deg']:.2f} deg (given the true node)"
        + (f"\n{note} (sbev map inspect prints the windows it set)" if (note := describe(m)) else "")
    )


def run_inspect(path: Path, png: Path | None) -> None:
    from sbev.plots import plot_bundle

    bundle = load_bundle(path)
    m = bundle.manifest
    rows = bundle.row_to_node()
    per_node = np.bincount(rows, minlength=len(m.nodes))
    print(f"bundle {path}: valid (format {m.format_version}, map {m.map_id} v{m.map_version}, created {m.created_utc})")
    print(
        f"  S-BEV {m.bev_spec.size_px}x{m.bev_spec.size_px} at {m.bev_spec.m_per_px} m/px, "
        f"{m.bev_spec.frames_accumulated} frames, {len(m.class_names)} classes"
    )
    print(
        f"  {len(m.nodes)} nodes ({m.topo['translation_m']:g} m / {m.topo['heading_deg']:g} deg), "
        f"index {m.faiss_rows} rows x {m.embedding_dim} dims, {per_node.min()}-{per_node.max()} rows per node"
    )
    taught = m.training.get("segmenter_drives") or []
    print(
        f"  segmenter: {'ONNX' if m.segmenter else 'none (ground-truth labels)'}"
        + (f", also trained on {m.metrics.get('segmenter_extra_frames')} frames of {len(taught)} segmenter drive(s)"
           if taught else "")
        + f"; preset {m.training.get('preset')}, ablation {m.training.get('ablation')}"
    )  # fmt: skip
    mapped, query = m.stereo_config("map"), m.stereo_config("query")
    print(
        f"  stereo: SGBM {mapped.mode} at scale {mapped.image_scale:g}, "
        f"WLS confidence cut {mapped.wls_min_confidence:g} on the map's frames, {query.wls_min_confidence:g} on queries"
        + ("" if query.model_copy(update={"wls_min_confidence": mapped.wls_min_confidence}) == mapped
           else " (other query settings too)")
    )  # fmt: skip
    method = m.fine_pose.method
    keyframes = bundle.keyframes()
    kf = m.fine_pose.keyframes
    print(
        f"  fine pose: {method}"
        + (
            f", {len(keyframes[0])} keyframes, searched along the road up to "
            f"{kf.prior_window_m:g} m from a prior and {kf.search.along_window_m:g} m "
            f"by the dashes" + (f" ({note})" if (note := describe(m.metrics)) else "")
            if method == "register" and keyframes is not None
            else ""
        )
    )
    suffix = "" if method == "regressor" else f"_{method}"
    for key in ("node_accuracy", "mae_x_m", "mae_y_m", "mae_theta_deg", "raw_mae_long_m", "raw_mae_lat_m"):
        if key + suffix in m.metrics:
            print(f"  held-out {key}: {m.metrics[key + suffix]:.4g}")
    print(f"  measurement sigma (long, lat, theta): {np.sqrt(np.diag(m.covariance(method))).round(4).tolist()}")
    out = png or Path(str(path).removesuffix(".tar.gz").removesuffix("/") + ".png")
    plot_bundle(out, bundle)
    print(f"  map drawn to {out}")


def _confusion(pred: np.ndarray, truth: np.ndarray, n: int) -> np.ndarray:
    return np.bincount((truth.astype(np.int64) * n + pred).ravel(), minlength=n * n).reshape(n, n)


def run_segeval(path: Path, drives: list[Path], every: int, json_path: Path | None) -> None:
    from sbev.datasets import open_drive

    bundle = load_bundle(path)
    seg = bundle.segmenter()
    if seg is None:
        raise ConfigError(f"{path}: this bundle has no segmenter")
    n = SBEV_CLASSES.num_classes
    table = {}
    for d_path in drives:
        drive = open_drive(d_path)
        conf = np.zeros((n, n), np.int64)
        for i in range(0, len(drive), every):
            truth = drive.gt_class_ids(i)
            if truth is None:
                raise ConfigError(f"{d_path}: frame {i} has no labels to score against")
            conf += _confusion(seg.segment(drive.left_rgb(i)), truth, n)
        inter = np.diag(conf)
        union = conf.sum(0) + conf.sum(1) - inter
        present = conf.sum(1) > 0
        iou = np.where(union > 0, inter / np.maximum(union, 1), np.nan)
        weather = (
            json.loads((Path(d_path) / "sim.json").read_text())["config"]["weather"]
            if (Path(d_path) / "sim.json").is_file()
            else Path(d_path).name
        )
        table[str(d_path)] = {
            "weather": weather,
            "miou": float(np.nanmean(iou[present])),
            "pixel_accuracy": float(inter.sum() / conf.sum()),
            "iou": {SBEV_CLASSES.names[k]: float(iou[k]) for k in range(n) if present[k]},
        }
        print(
            f"{weather:>10}  mIoU {table[str(d_path)]['miou']:.3f}  "
            f"pixel accuracy {table[str(d_path)]['pixel_accuracy']:.3f}  ({d_path})"
        )
    if json_path:
        atomic_write_json(json_path, table)
