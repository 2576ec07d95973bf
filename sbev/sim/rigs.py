"""The simulated rigs: a KITTI-like car and a delivery robot, at full or half resolution."""

from __future__ import annotations

from dataclasses import dataclass

from sbev.camera import CameraMount, StereoRig
from sbev.errors import ConfigError


@dataclass(frozen=True)
class SimRig:
    rig: StereoRig
    z_max_m: float  # render distance
    max_speed_mps: float | None  # robots cap the route's speed
    on_sidewalk: bool


_CAR = StereoRig(
    width_px=1242,
    height_px=375,
    fx_px=721.5377,
    fy_px=721.5377,
    cx_px=609.5593,
    cy_px=172.854,
    baseline_m=0.54,
    mount=CameraMount(height_m=1.65),
)
_ROBOT = StereoRig(
    width_px=960,
    height_px=400,
    fx_px=480.0,
    fy_px=480.0,
    cx_px=479.5,
    cy_px=199.5,
    baseline_m=0.12,
    mount=CameraMount(height_m=0.7),
)


def sim_rig(name: str, resolution: str) -> SimRig:
    if resolution not in ("full", "half"):
        raise ConfigError(f"resolution must be full or half, not {resolution!r}")
    if name == "car":
        base, z_max, vmax, walk = _CAR, 80.0, None, False
    elif name == "robot":
        base, z_max, vmax, walk = _ROBOT, 45.0, 1.6, True
    else:
        raise ConfigError(f"unknown rig {name!r}; known: car, robot")
    rig = base if resolution == "full" else base.scaled(0.5)
    return SimRig(rig, z_max, vmax, walk)
