"""Seeded procedural routes: an urban grid of streets with turns, and a long curving highway."""

from __future__ import annotations

import numpy as np

from sbev.geometry import wrap_angle
from sbev.routes import Route


def _integrate(
    segments: list[tuple[float, float]], speed_mps: np.ndarray | float, step_m: float = 0.5
) -> tuple[np.ndarray, np.ndarray]:
    """(poses, timestamps) from (length, curvature) pieces and a speed per sample."""
    xs, ys, hs = [0.0], [0.0], [0.0]
    for length, curvature in segments:
        n = max(1, int(round(length / step_m)))
        for _ in range(n):
            h = hs[-1] + curvature * step_m
            xs.append(xs[-1] + step_m * np.cos(hs[-1] + 0.5 * curvature * step_m))
            ys.append(ys[-1] + step_m * np.sin(hs[-1] + 0.5 * curvature * step_m))
            hs.append(h)
    poses = np.stack([xs, ys, wrap_angle(np.array(hs))], axis=1)
    speed = np.broadcast_to(np.asarray(speed_mps, dtype=np.float64), (len(poses),))
    dt = step_m / np.maximum(speed[:-1], 0.1)
    times = np.concatenate([[0.0], np.cumsum(dt)])
    return poses, times


def urban(seed: int, length_m: float = 3000.0) -> Route:
    """Straight blocks of 60-220 m joined by right-angle turns of 12 m radius; ~9 m/s, slower in turns."""
    rng = np.random.default_rng([seed, 101])
    segments: list[tuple[float, float]] = []
    total = 0.0
    while total < length_m:
        straight = float(rng.uniform(60.0, 220.0))
        segments.append((straight, 0.0))
        radius = 12.0
        turn = float(rng.choice([-1.0, 1.0]))
        segments.append((radius * np.pi / 2, turn / radius))
        total += straight + radius * np.pi / 2
    poses, _ = _integrate(segments, 9.0)
    # slow to 5 m/s within the turns
    curv = np.abs(np.gradient(np.unwrap(poses[:, 2]))) / 0.5
    speed = np.where(curv > 1e-3, 5.0, 9.0)
    speed = np.convolve(speed, np.ones(41) / 41, mode="same")
    poses, times = _integrate(segments, speed)
    return Route(name=f"procedural-urban-{seed}", poses_map=poses, timestamps_s=times, origin_m=np.zeros(2))


def highway(seed: int, length_m: float = 25000.0) -> Route:
    """Long straights and gentle curves (radius 800-2500 m) at 25-30 m/s."""
    rng = np.random.default_rng([seed, 202])
    segments: list[tuple[float, float]] = []
    total = 0.0
    while total < length_m:
        straight = float(rng.uniform(400.0, 2000.0))
        arc = float(rng.uniform(200.0, 900.0))
        radius = float(rng.uniform(800.0, 2500.0)) * float(rng.choice([-1.0, 1.0]))
        segments += [(straight, 0.0), (arc, 1.0 / radius)]
        total += straight + arc
    poses, times = _integrate(segments, float(rng.uniform(25.0, 30.0)), step_m=1.0)
    return Route(name=f"procedural-highway-{seed}", poses_map=poses, timestamps_s=times, origin_m=np.zeros(2))
