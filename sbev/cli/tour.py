"""``sbev tour``: the offline pipeline, step by step, on what ships with the package."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from sbev.bench import motorcycle_pair
from sbev.bev import BevAccumulator, BevSpec, project_to_vehicle
from sbev.camera import RIG_PRESETS
from sbev.cli.topo import run_topo
from sbev.datasets import open_drive
from sbev.pipeline import drive_sbevs
from sbev.plots import plot_disparity, plot_sbev
from sbev.scenes import PlanarStreet
from sbev.sim.preview import preview
from sbev.sim.run import simulate
from sbev.sim.scene import SimConfig
from sbev.stereo import StereoMatcher, bad_pixel_rate


def run_tour(out: Path) -> None:
    out.mkdir(parents=True, exist_ok=True)
    print("1/4 topological map of the real KITTI 00 route")
    run_topo("kitti00", out / "kitti00", "urban")

    print("2/4 stereo depth (SGBM+WLS) on the Middlebury 2014 Motorcycle pair")
    left, right, gt = motorcycle_pair()
    disp, valid = StereoMatcher().disparity(left, right)
    bad2 = bad_pixel_rate(disp, valid, gt)
    plot_disparity(out / "motorcycle_disparity.png", left, disp, valid, f"SGBM+WLS, bad2 = {bad2:.3f}")
    print(f"    bad2 = {bad2:.4f} -> {out / 'motorcycle_disparity.png'}")

    print("3/4 a five-frame S-BEV of an analytic street seen by the KITTI rig")
    rig = RIG_PRESETS["kitti"]
    spec = BevSpec()
    acc = BevAccumulator(spec)
    street = PlanarStreet()
    raster = None
    for k in range(spec.frames_accumulated):
        depth, ids = street.render(rig, x_offset_m=1.0 * k)
        raster = acc.push(project_to_vehicle(depth, ids, rig, spec), np.array([1.0 * k, 0.0, 0.0]))
    plot_sbev(out / "street_sbev.png", raster, spec.m_per_px, "S-BEV, 5 frames accumulated")
    print(f"    -> {out / 'street_sbev.png'}")
    print("4/4 a synthetic drive on the KITTI 00 route in fog, and its S-BEVs from stereo depth")
    config = SimConfig(route="kitti00", seed=7, vehicle="V1", weather="fog", frames=40, start_m=150.0)
    drive_dir = simulate(config, out / "kitti00_fog", workers=2)
    drive = open_drive(drive_dir)
    *_, (_, last) = drive_sbevs(drive, spec, drive.label_segmenter(), depth="stereo")  # the whole drive, keep the last
    plot_sbev(out / "kitti00_fog_sbev.png", last, spec.m_per_px, "S-BEV from SGBM+WLS depth, frame 39 (fog)")
    preview(config, out / "kitti00_preview.png", frame=39)
    print(
        f"    drive -> {drive_dir}, S-BEV -> {out / 'kitti00_fog_sbev.png'}, weathers -> {out / 'kitti00_preview.png'}"
    )
    print(f"tour outputs in {out}/")
