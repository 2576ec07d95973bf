"""Surface textures fixed to the world, with mip levels so distant surfaces do not alias.

Base images are real photographs shipped with scikit-image (grass, gravel, brick); each material
tints one of them. Sampling picks the mip level whose texel matches the pixel's footprint, so the
two cameras of a pair see the same filtered surface.
"""

from __future__ import annotations

from dataclasses import dataclass
from functools import lru_cache

import cv2
import numpy as np

TEXELS_PER_M = 64.0  # a 512-texel photo covers 8 m of surface before it repeats
LEVELS = 7


@dataclass(frozen=True)
class Material:
    photo: str  # grass | gravel | brick | smooth
    rgb: tuple[float, float, float]  # mean colour (0..255)
    contrast: float  # texture amplitude around the mean
    scale: float = 1.0  # texture coordinate multiplier (finer > 1)


def _smooth_noise(seed: int) -> np.ndarray:
    rng = np.random.default_rng(seed)
    img = rng.normal(0.0, 1.0, (512, 512)).astype(np.float32)
    pad = 16  # blur a wrapped copy so the texture tiles without seams
    img = cv2.GaussianBlur(np.pad(img, pad, mode="wrap"), (0, 0), 3.0)[pad:-pad, pad:-pad]
    img -= img.mean()
    return img / (img.std() + 1e-6)


@lru_cache(maxsize=8)
def photo_pyramid(name: str) -> tuple[np.ndarray, ...]:
    """Zero-mean, unit-std texture and its mip levels (each half the size), float32."""
    if name == "smooth":
        base = _smooth_noise(17)
    else:
        from skimage import data

        base = getattr(data, name)().astype(np.float32)
        base = (base - base.mean()) / (base.std() + 1e-6)
    levels = [base]
    for _ in range(LEVELS - 1):
        levels.append(cv2.pyrDown(levels[-1], borderType=cv2.BORDER_REFLECT))
    return tuple(levels)


def sample(photo: str, u_m: np.ndarray, v_m: np.ndarray, footprint_m: np.ndarray) -> np.ndarray:
    """Texture value (zero mean, unit-ish std) at surface coordinates in metres.

    ``footprint_m`` is the size of the pixel on the surface; it picks the mip level.
    """
    levels = photo_pyramid(photo)
    texel = footprint_m * TEXELS_PER_M
    level = np.clip(np.floor(np.log2(np.maximum(texel, 1.0))), 0, LEVELS - 1).astype(np.int8)
    out = np.empty(u_m.shape, dtype=np.float32)
    for lvl in np.unique(level):
        sel = level == lvl
        img = levels[lvl]
        n = img.shape[0]
        f = TEXELS_PER_M / (2**lvl)
        iu = np.floor(u_m[sel] * f).astype(np.int64) % n
        iv = np.floor(v_m[sel] * f).astype(np.int64) % n
        out[sel] = img[iv, iu]
    return out
