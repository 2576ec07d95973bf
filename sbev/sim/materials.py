"""Materials: how each surface looks (photo texture, colour, contrast), indexed by id."""

from __future__ import annotations

from sbev.sim.textures import Material

MATERIALS: list[Material] = []
_INDEX: dict[str, int] = {}


def _add(name: str, material: Material) -> int:
    _INDEX[name] = len(MATERIALS)
    MATERIALS.append(material)
    return _INDEX[name]


def mat(name: str) -> int:
    return _INDEX[name]


_add("none", Material("smooth", (0, 0, 0), 0.0))
_add("asphalt", Material("gravel", (92, 92, 96), 0.22, 2.0))
_add("shoulder", Material("gravel", (112, 108, 102), 0.28, 1.5))
_add("marking", Material("gravel", (225, 225, 220), 0.06, 2.0))
_add("pavers", Material("brick", (150, 140, 132), 0.20, 2.5))
_add("kerb", Material("gravel", (170, 168, 160), 0.15, 3.0))
_add("grass", Material("grass", (88, 128, 58), 0.35))
_add("dry_grass", Material("grass", (128, 130, 72), 0.35))
_add("snow", Material("smooth", (236, 240, 246), 0.05))
_add("snow_mound", Material("gravel", (225, 228, 236), 0.08, 0.5))
for i, rgb in enumerate([(150, 82, 64), (176, 160, 140), (120, 118, 116), (196, 186, 160), (138, 104, 84)]):
    _add(f"facade{i}", Material("brick", rgb, 0.30, 1.0))
for i, rgb in enumerate([(46, 96, 40), (62, 110, 44), (38, 80, 36)]):
    _add(f"foliage{i}", Material("grass", rgb, 0.45, 0.7))
_add("bark", Material("gravel", (82, 64, 50), 0.3))
_add("bush", Material("grass", (70, 118, 48), 0.45, 1.2))
_add("metal", Material("smooth", (150, 152, 156), 0.25))
_add("rail", Material("smooth", (176, 178, 182), 0.15))
_add("sign", Material("smooth", (40, 90, 170), 0.10))
_add("light", Material("smooth", (40, 40, 40), 0.10))
_add("fence", Material("gravel", (132, 110, 86), 0.35, 3.0))
for i, rgb in enumerate([(160, 20, 24), (30, 50, 120), (200, 200, 205), (25, 25, 28), (90, 92, 96), (190, 160, 40)]):
    _add(f"paint{i}", Material("smooth", rgb, 0.08))
CAR_PAINTS = [mat(f"paint{i}") for i in range(6)]
FACADES = [mat(f"facade{i}") for i in range(5)]
FOLIAGE = [mat(f"foliage{i}") for i in range(3)]
