"""Weathers and lighting: they change pixels, never geometry (snow aside, which the world builds).

Lighting enters the shading (sun direction, ambient and direct light, colour); the rest is applied
to the rendered image with its depth: fog attenuation, rain streaks and wet darkening, night
headlights and sensor noise. Noise and streaks are seeded per frame and camera.
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np

from sbev.errors import ConfigError


@dataclass(frozen=True)
class Weather:
    name: str
    sun_elevation_deg: float
    sun_azimuth_deg: float  # in the world frame, counter-clockwise from x
    ambient: float
    direct: float
    tint: tuple[float, float, float]
    sky_top: tuple[int, int, int]
    sky_horizon: tuple[int, int, int]
    fog_visibility_m: float | None = None
    fog_rgb: tuple[int, int, int] = (200, 200, 205)
    rain: bool = False
    night: bool = False
    snow: bool = False
    noise_sigma: float = 1.5
    saturation: float = 1.0


WEATHERS: dict[str, Weather] = {
    w.name: w
    for w in (
        Weather("clone", 50, 30, 0.55, 0.55, (1.0, 1.0, 1.0), (90, 140, 215), (170, 200, 235)),
        Weather("morning", 25, 80, 0.45, 0.85, (1.06, 1.0, 0.92), (110, 160, 230), (215, 215, 225)),
        Weather("overcast", 60, 0, 0.85, 0.10, (0.95, 0.97, 1.0), (150, 155, 162), (185, 188, 192), saturation=0.7),
        Weather(
            "fog",
            40,
            0,
            0.8,
            0.15,
            (0.98, 0.98, 1.0),
            (190, 190, 195),
            (200, 200, 205),
            fog_visibility_m=45.0,
            saturation=0.6,
        ),
        Weather(
            "rain",
            50,
            0,
            0.55,
            0.05,
            (0.9, 0.92, 0.97),
            (110, 115, 125),
            (140, 145, 152),
            rain=True,
            noise_sigma=4.0,
            saturation=0.7,
        ),
        Weather("sunset", 6, 250, 0.35, 0.7, (1.25, 0.86, 0.62), (80, 90, 150), (250, 150, 90)),
        Weather("night", -20, 0, 0.10, 0.0, (0.85, 0.9, 1.1), (6, 8, 16), (14, 16, 26), night=True, noise_sigma=6.0),
        Weather(
            "snow",
            30,
            0,
            0.8,
            0.2,
            (0.96, 0.98, 1.04),
            (175, 180, 190),
            (210, 212, 218),
            snow=True,
            fog_visibility_m=140.0,
            fog_rgb=(220, 222, 228),
            noise_sigma=2.5,
        ),
    )
}


def weather(name: str) -> Weather:
    if name not in WEATHERS:
        raise ConfigError(f"unknown weather {name!r}; known: {', '.join(WEATHERS)}")
    return WEATHERS[name]


def sky(w: Weather, height: int, width: int, horizon_row: float) -> np.ndarray:
    """(H, W, 3) float sky gradient, horizon colour at the horizon row."""
    rows = np.arange(height, dtype=np.float32)
    t = np.clip((horizon_row - rows) / max(horizon_row, 1.0), 0.0, 1.0)[:, None, None]
    top, hor = np.array(w.sky_top, np.float32), np.array(w.sky_horizon, np.float32)
    return np.broadcast_to(hor * (1 - t) + top * t, (height, width, 3))


def apply(
    w: Weather,
    rgb: np.ndarray,
    depth_m: np.ndarray,
    sky_mask: np.ndarray,
    rng: np.random.Generator,
    headlight: np.ndarray | None = None,
) -> np.ndarray:
    """Post effects on a float RGB image (0..255); returns uint8."""
    img = rgb * np.array(w.tint, np.float32)
    if w.saturation != 1.0:
        grey = img.mean(axis=2, keepdims=True)
        img = grey + (img - grey) * w.saturation
    if w.night and headlight is not None:
        img = img + rgb * headlight[..., None] * 2.0
    if w.fog_visibility_m is not None:
        d = np.where(sky_mask, 1e4, depth_m)
        keep = np.exp(-d / w.fog_visibility_m)[..., None]
        img = img * keep + np.array(w.fog_rgb, np.float32) * (1 - keep)
    if w.rain:
        img *= 0.85
        streaks = np.zeros(img.shape[:2], np.float32)
        h, wd = streaks.shape
        n = int(h * wd / 900)
        x = rng.uniform(0, wd, n)
        y = rng.uniform(0, h, n)
        length = rng.uniform(0.04, 0.12, n) * h
        for xi, yi, li in zip(x, y, length, strict=True):
            cv2.line(streaks, (int(xi), int(yi)), (int(xi + 0.15 * li), int(yi + li)), 1.0, 1, cv2.LINE_AA)
        img = img * (1 - 0.35 * streaks[..., None]) + 200.0 * 0.35 * streaks[..., None]
        img = cv2.GaussianBlur(img, (0, 0), 0.7)
    if w.snow:
        flakes = rng.random(img.shape[:2]) < 0.002
        img[flakes] = 245.0
    img = img + rng.normal(0.0, w.noise_sigma, img.shape).astype(np.float32)
    return np.clip(img, 0, 255).astype(np.uint8)
