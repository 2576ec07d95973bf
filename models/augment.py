"""Augmentations. S-BEV: rotation and shifts are exact in a bird's-eye view (``sbev.bev.warp_sbev``),
so the relative-pose label is corrected by the same motion. Images: photometric only (the segmenter must not learn
other weathers from their pictures)."""

from __future__ import annotations

import cv2
import numpy as np

from models.config import PhotometricConf


def random_delta(rng: np.random.Generator, rotate_deg: float, lateral_m: float, longitudinal_m: float) -> np.ndarray:
    return np.array(
        [
            rng.uniform(-longitudinal_m, longitudinal_m),
            rng.uniform(-lateral_m, lateral_m),
            np.deg2rad(rng.uniform(-rotate_deg, rotate_deg)),
        ]
    )


def _lighting(
    img: np.ndarray, rng: np.random.Generator, conf: PhotometricConf, labels: np.ndarray | None
) -> np.ndarray:
    """Light that differs across the image: a gain and tint per labelled class (surfaces facing a
    low sun or away from it), and a smooth field of gains (shadows, light falling off)."""
    # no draw where a change is off: the random stream, so the segmenter, stays that of a config without it
    if labels is not None and conf.surface_p > 0 and rng.random() < conf.surface_p:
        classes = np.unique(labels)
        gains = np.ones((int(classes.max()) + 1, 3), np.float32)
        gains[classes] = rng.uniform(*conf.surface_gain, (len(classes), 1)) * rng.uniform(0.85, 1.15, (len(classes), 3))
        img = img * gains[labels]
    if conf.shade_p > 0 and rng.random() < conf.shade_p:
        h, w = img.shape[:2]
        knots = rng.uniform(*conf.shade_gain, (3, 5)).astype(np.float32)
        img = img * cv2.resize(knots, (w, h), interpolation=cv2.INTER_CUBIC)[..., None]
    return img


def photometric(
    image: np.ndarray,
    rng: np.random.Generator,
    conf: PhotometricConf | None = None,
    labels: np.ndarray | None = None,
) -> np.ndarray:
    """Generic camera changes on a uint8 RGB image: light that differs across the image (per class of
    ``labels`` (H, W) where given, and a smooth field), gamma, contrast, white balance, exposure (now
    and then a dim one lit from the bottom centre, as headlights light a road), haze towards a pale
    grey that grows up the image, blur and noise. None of it is rendered from a weather of the suites."""
    conf = conf or PhotometricConf()
    img = _lighting(image.astype(np.float32) / 255.0, rng, conf, labels)
    img = np.clip(img, 0.0, 1.0)
    img = img ** rng.uniform(*conf.gamma)
    img = (img - 0.5) * rng.uniform(*conf.contrast) + 0.5
    img = img * rng.uniform(*conf.channel_gain, 3)
    h, w = img.shape[:2]
    if rng.random() < conf.low_light_p:
        rows, cols = np.mgrid[0:h, 0:w].astype(np.float32)
        beam = np.exp(-(((cols - w / 2) / (0.3 * w)) ** 2)) * np.clip((rows - 0.4 * h) / (0.6 * h), 0.0, 1.0)
        img = img * (rng.uniform(*conf.low_light_gain) + rng.uniform(*conf.beam_gain) * beam[..., None])
    else:
        img = img * rng.uniform(*conf.exposure)
    if rng.random() < conf.haze_p:
        t = np.clip(1.2 - np.arange(h, dtype=np.float32) / h, 0.0, 1.0)[:, None, None] * rng.uniform(*conf.haze)
        img = img * (1 - t) + rng.uniform(*conf.haze_level) * t
    if rng.random() < conf.blur_p:
        img = cv2.GaussianBlur(img, (0, 0), rng.uniform(0.5, 1.5))
    img = img + rng.normal(0, rng.uniform(0.0, conf.noise_sigma), img.shape)
    return np.clip(img * 255.0, 0, 255).astype(np.uint8)
