"""``sbev bev``: the S-BEV of every frame of a drive."""

from __future__ import annotations

from pathlib import Path

from tqdm import tqdm

from sbev.bev import BevSpec
from sbev.datasets import open_drive
from sbev.errors import ConfigError, SbevError
from sbev.io import atomic_write_json, write_png
from sbev.pipeline import drive_sbevs
from sbev.segmentation import OnnxSegmenter, read_segmenter_config
from sbev.stereo import StereoConfig


def _segmenter(drive, config_path: Path | None):
    if config_path is None:
        if not hasattr(drive, "label_segmenter"):
            raise ConfigError(f"{drive.root}: this drive has no label images; pass --segmenter CONFIG.json")
        return drive.label_segmenter(), {"kind": "label_image"}
    config = read_segmenter_config(config_path)
    return OnnxSegmenter(config), {"kind": "onnx", **config.model_dump(mode="json")}


def run_bev(
    drive_path: Path,
    out: Path,
    depth: str,
    segmenter_config: Path | None,
    size: int,
    m_per_px: float,
    frames_accumulated: int,
    pixel_stride: int,
    image_scale: float,
    bundle_path: Path | None = None,
) -> None:
    """With ``bundle_path``, everything that shapes the S-BEV comes from the bundle (spec, class
    table, segmenter, stereo settings) and frames are accumulated by INS dead reckoning: the
    S-BEVs a client sends to a server running that map."""
    if depth not in ("stereo", "gt"):
        raise ConfigError(f"--depth must be stereo or gt, not {depth!r}")
    drive = open_drive(drive_path)
    if len(drive) == 0:
        raise SbevError(f"{drive_path}: drive has no frames")
    odometry = "auto"
    if bundle_path is not None:
        from sbev.bundle import load_bundle

        bundle = load_bundle(bundle_path)
        m = bundle.manifest
        spec, stereo = m.bev_spec, m.stereo_config("query")
        segmenter = bundle.segmenter()
        seg_info = {"kind": "bundle", "bundle": str(bundle_path), "map_id": m.map_id}
        if segmenter is None:  # a map built on label images
            segmenter, seg_info = _segmenter(drive, None)
        odometry = "ins" if drive.ins is not None else "auto"
    else:
        spec = BevSpec(
            size_px=size, m_per_px=m_per_px, frames_accumulated=frames_accumulated, pixel_stride=pixel_stride
        )
        stereo = StereoConfig(image_scale=image_scale)
        segmenter, seg_info = _segmenter(drive, segmenter_config)
    table = spec.table()
    out.mkdir(parents=True, exist_ok=True)
    atomic_write_json(
        out / "sbev.json",
        {
            "drive": str(drive_path),
            "drive_kind": drive.kind,
            "frames": len(drive),
            "depth": depth,
            "odometry": odometry,
            "spec": spec.model_dump(),
            "stereo": stereo.model_dump(),
            "segmenter": seg_info,
            "class_table": table.to_dict(),
        },
    )
    for i, raster in tqdm(
        drive_sbevs(drive, spec, segmenter, depth, stereo, odometry=odometry),
        total=len(drive),
        desc="S-BEV",
        unit="frame",
    ):
        write_png(out / f"sbev_{i:05d}.png", raster)
        write_png(out / "preview" / f"sbev_{i:05d}.png", table.colorize(raster), rgb=True)
    print(f"wrote {len(drive)} S-BEVs ({spec.size_px}x{spec.size_px} px, {spec.m_per_px} m/px) to {out}")
