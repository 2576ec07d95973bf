"""One vehicle's drive along the route: speed profile, lane, wander, lane changes; its sensors;
and the other traffic it shares the road with."""

from __future__ import annotations

import hashlib
from dataclasses import dataclass

import numpy as np

from sbev.datasets.sensors import GnssFixes, InsVelocities
from sbev.errors import ConfigError
from sbev.geometry import wrap_angle
from sbev.sim.centreline import Centreline
from sbev.sim.classes import wid
from sbev.sim.materials import CAR_PAINTS
from sbev.sim.raster import Dynamic
from sbev.sim.world import WorldConfig, _rect


def name_seed(name: str) -> int:
    """A stable integer for a name (Python's hash() is salted per process)."""
    return int.from_bytes(hashlib.sha256(name.encode()).digest()[:8], "little")


@dataclass(frozen=True)
class DrivePlan:
    timestamps_s: np.ndarray  # (N,)
    s_m: np.ndarray  # (N,) arc length along the centreline
    offset_m: np.ndarray  # (N,) lateral offset, left positive
    poses_map: np.ndarray  # (N, 3)
    speed_mps: np.ndarray  # (N,) true forward speed (to the next frame)
    yaw_rate_radps: np.ndarray  # (N,)


def plan_drive(
    cl: Centreline,
    world: WorldConfig,
    seed: int,
    vehicle: str,
    base_offset_m: float,
    max_speed_mps: float | None,
    start_m: float,
    length_m: float | None,
    frames: int | None,
    fps: float = 10.0,
    lane: int | None = None,
    lane_changes: bool = False,
    wander_m: float = 0.15,
) -> DrivePlan:
    rng = np.random.default_rng([seed, name_seed(vehicle), 7])
    if not 0.0 <= start_m < cl.length_m - 1.0:
        raise ConfigError(f"start {start_m:.0f} m is outside the route (length {cl.length_m:.0f} m)")
    end_m = cl.length_m - 1.0 if length_m is None else min(cl.length_m - 1.0, start_m + length_m)
    scale = float(rng.uniform(0.93, 1.07))  # this driver is a little faster or slower
    dt = 1.0 / fps
    t0 = float(np.interp(start_m, cl.s_m, cl.time_s))
    n_max = frames if frames is not None else int((cl.time_s[-1] - t0) / (dt * scale) * 4 + 10)
    tau = t0 + np.arange(n_max + 1) * dt * scale
    s_route = np.interp(tau, cl.time_s, cl.s_m)
    step = np.diff(s_route)
    if max_speed_mps is not None:
        step = np.minimum(step, max_speed_mps * dt)
    s = start_m + np.concatenate([[0.0], np.cumsum(step)])
    inside = s <= end_m
    n = int(inside.sum()) if frames is None else min(frames, int(inside.sum()))
    if n < 2:
        raise ConfigError("the drive is shorter than two frames: check --start-m, --length-m and --frames")
    s = s[: n + 1]
    t = np.arange(n + 1) * dt
    clock_s = lateral_clock_s(s, step[:n], dt)
    offset = np.full(n + 1, base_offset_m)
    for amp, (lo, hi) in ((wander_m, (12, 30)), (wander_m * 0.6, (5, 12)), (wander_m * 0.3, (2, 5))):
        offset += amp * np.sin(2 * np.pi * clock_s / rng.uniform(lo, hi) + rng.uniform(0, 2 * np.pi))
    if lane_changes and lane is not None and world.lanes > 1:
        current = lane
        for when in np.sort(rng.uniform(0.15, 0.85, 2)) * clock_s[-1]:
            target = current + (1 if current == 0 else -1 if current == world.lanes - 1 else int(rng.choice([-1, 1])))
            shift = world.lane_offset_m(target) - world.lane_offset_m(current)
            ramp = np.clip((clock_s - when) / 4.0, 0.0, 1.0)
            offset += shift * (1 - np.cos(np.pi * ramp)) / 2
            current = target
    xy, heading, normal = cl.at(s)
    pos = xy + offset[:, None] * normal
    ds = np.gradient(s, dt)
    dd = np.gradient(offset, dt)
    yaw = wrap_angle(heading + np.arctan2(dd, np.maximum(ds, 0.3)))
    poses = np.stack([pos[:, 0], pos[:, 1], yaw], axis=1)
    speed = np.linalg.norm(np.diff(pos, axis=0), axis=1) / dt
    yaw_rate = wrap_angle(np.diff(yaw)) / dt
    return DrivePlan(t[:n], s[:n], offset[:n], poses[:n], speed[:n], yaw_rate[:n])


def lateral_clock_s(s_m: np.ndarray, steps_m: np.ndarray, dt_s: float) -> np.ndarray:
    """The clock that wander and lane changes run on: distance driven over the drive's median
    speed. A car standing at a light neither drifts sideways nor turns on the spot (on a time
    clock it did: sideways motion over a creeping speed is a heading swing of tens of degrees),
    and at constant speed this clock is the time itself."""
    pace_mps = max(float(np.median(steps_m)) / dt_s, 0.5)
    return (s_m - s_m[0]) / pace_mps


def simulate_gnss(plan: DrivePlan, seed: int, vehicle: str) -> GnssFixes:
    """Fixes with white noise, a slowly drifting (Gauss-Markov) bias and occasional dropouts."""
    rng = np.random.default_rng([seed, name_seed(vehicle), 8])
    n = len(plan.timestamps_s)
    dt = np.diff(plan.timestamps_s, prepend=plan.timestamps_s[0])
    tau, bias_sigma, noise_sigma = 60.0, 1.5, 0.7
    bias = np.zeros((n, 2))
    bias[0] = rng.normal(0, bias_sigma, 2)
    for k in range(1, n):
        a = np.exp(-dt[k] / tau)
        bias[k] = a * bias[k - 1] + rng.normal(0, bias_sigma * np.sqrt(1 - a * a), 2)
    xy = plan.poses_map[:, :2] + bias + rng.normal(0, noise_sigma, (n, 2))
    valid = np.ones(n, bool)
    k = 0
    while k < n:
        if rng.random() < 0.002:  # ~2 % of seconds start an outage at 10 Hz
            length = int(rng.uniform(2.0, 6.0) / max(dt[k], 1e-3)) if dt[k] > 0 else 20
            valid[k : k + length] = False
            k += length
        k += 1
    valid[0] = True
    sigma = np.full(n, np.hypot(bias_sigma, noise_sigma))
    frames = np.nonzero(valid)[0]
    return GnssFixes(frames, plan.timestamps_s[frames], xy[frames], sigma[frames])


def simulate_ins(plan: DrivePlan, seed: int, vehicle: str) -> InsVelocities:
    rng = np.random.default_rng([seed, name_seed(vehicle), 9])
    n = len(plan.timestamps_s)
    scale = 1.0 + rng.normal(0, 0.005)
    speed = plan.speed_mps * scale + rng.normal(0, 0.02) + rng.normal(0, 0.05, n)
    yaw_rate = plan.yaw_rate_radps + rng.normal(0, 0.001) + rng.normal(0, 0.002, n)
    return InsVelocities(np.arange(n), plan.timestamps_s.copy(), np.maximum(speed, 0.0), yaw_rate)


@dataclass(frozen=True)
class Traffic:
    """Other vehicles: lane, start arc length, speed, size, paint; positions follow from time."""

    lane: np.ndarray
    s0_m: np.ndarray
    speed_mps: np.ndarray
    length_m: np.ndarray
    width_m: np.ndarray
    height_m: np.ndarray
    cls: np.ndarray
    paint: np.ndarray

    def at(
        self, cl: Centreline, world: WorldConfig, t_s: float, ego_xy: np.ndarray, ego_s: float, radius_m: float
    ) -> Dynamic:
        s = self.s0_m + self.speed_mps * t_s
        near = (s > 0) & (s < cl.length_m) & (np.abs(s - ego_s) < radius_m)
        verts, top, cls, mats = [], [], [], []
        for k in np.nonzero(near)[0]:
            xy, heading, normal = cl.at(s[k])
            pos = xy + world.lane_offset_m(int(self.lane[k])) * normal
            if np.hypot(*(pos - ego_xy)) < 0.6 * self.length_m[k] + 4.0:
                continue  # never inside or on top of the ego vehicle
            verts.append(_rect(pos, float(heading), self.length_m[k], self.width_m[k]))
            top.append(self.height_m[k])
            cls.append(self.cls[k])
            mats.append(self.paint[k])
        return Dynamic(verts, np.array(top, np.float32), np.array(cls, np.uint8), np.array(mats, np.uint8))


def make_traffic(cl: Centreline, world: WorldConfig, seed: int, vehicle: str) -> Traffic:
    rng = np.random.default_rng([seed, name_seed(vehicle), 10])
    per_km = 6.0 if world.kind == "urban" else 10.0
    n = int(per_km * world.lanes * cl.length_m / 1000.0) + 1
    kind = rng.choice(3, n, p=[0.75, 0.15, 0.10])  # car, van, truck
    lo, hi = (6.0, 11.0) if world.kind == "urban" else (22.0, 33.0)
    length = np.choose(kind, [rng.uniform(4.0, 4.8, n), rng.uniform(5.0, 5.8, n), rng.uniform(8.0, 12.0, n)])
    height = np.choose(kind, [rng.uniform(1.4, 1.6, n), rng.uniform(2.0, 2.5, n), rng.uniform(3.0, 3.8, n)])
    width = np.choose(kind, [np.full(n, 1.8), np.full(n, 2.0), np.full(n, 2.5)])
    classes = np.array([wid("Car"), wid("Van"), wid("Truck")])[kind]
    return Traffic(
        lane=rng.integers(0, world.lanes, n),
        s0_m=rng.uniform(-0.2 * cl.length_m, cl.length_m, n),
        speed_mps=rng.uniform(lo, hi, n),
        length_m=length,
        width_m=width,
        height_m=height,
        cls=classes,
        paint=rng.choice(CAR_PAINTS, n),
    )
