"""``sbev demo`` (``make demo``): the offline pipeline on what ships with the package."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from sbev.bench import motorcycle_pair
from sbev.bev import BevAccumulator, BevSpec, project_to_vehicle
from sbev.camera import RIG_PRESETS
from sbev.cli.topo import run_topo
from sbev.plots import plot_disparity, plot_sbev
from sbev.scenes import PlanarStreet
from sbev.stereo import StereoMatcher, bad_pixel_rate


def run_demo(out: Path) -> None:
    out.mkdir(parents=True, exist_ok=True)
    print("1/3 topological map of the real KITTI 00 route")
    run_topo("kitti00", out / "kitti00", "urban")

    print("2/3 stereo depth (SGBM+WLS) on the Middlebury 2014 Motorcycle pair")
    left, right, gt = motorcycle_pair()
    disp, valid = StereoMatcher().disparity(left, right)
    bad2 = bad_pixel_rate(disp, valid, gt)
    plot_disparity(out / "motorcycle_disparity.png", left, disp, valid, f"SGBM+WLS, bad2 = {bad2:.3f}")
    print(f"    bad2 = {bad2:.4f} -> {out / 'motorcycle_disparity.png'}")

    print("3/3 a five-frame S-BEV of an analytic street seen by the KITTI rig")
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
    print(f"demo outputs in {out}/")
