"""World classes: vKITTI2's categories plus those SynthRoute adds (lane marking, sidewalk...)."""

from __future__ import annotations

import numpy as np

from sbev.datasets.vkitti2 import VKITTI2_COLORS

SYNTH_EXTRA_COLORS: list[tuple[str, tuple[int, int, int]]] = [
    ("LaneMarking", (255, 255, 255)),
    ("Sidewalk", (244, 35, 232)),
    ("Fence", (190, 153, 153)),
    ("Snow", (220, 240, 255)),
]
WORLD_COLORS = VKITTI2_COLORS + SYNTH_EXTRA_COLORS
WORLD_CLASS_NAMES = tuple(name for name, _ in WORLD_COLORS)
WORLD_CLASS_RGB = np.array([rgb for _, rgb in WORLD_COLORS], dtype=np.uint8)


def wid(name: str) -> int:
    """World class id of a category name."""
    return WORLD_CLASS_NAMES.index(name)


SKY = wid("Sky")
DYNAMIC = {wid("Car"), wid("Van"), wid("Truck")}
