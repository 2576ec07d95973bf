"""The S-BEV class table and the tables mapping other label sets onto it.

S-BEV classes are static only and ordered so that similar classes get neighbouring ids (paper
III-B): ground surfaces, then ground cover and vegetation, then vertical structures, then street
furniture. Dynamic classes (vehicles, people, animals) and sky map to ``None`` and are dropped;
id 0 means empty in a raster and "no point" in a class map.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from sbev.errors import SegmentationError


@dataclass(frozen=True)
class ClassTable:
    """Names (index = id) and preview colours (RGB) of an S-BEV class table."""

    name: str
    names: tuple[str, ...]
    colors_rgb: tuple[tuple[int, int, int], ...]

    def __post_init__(self) -> None:
        if len(self.names) != len(self.colors_rgb) or self.names[0] != "empty":
            raise SegmentationError(f"class table {self.name}: id 0 must be 'empty' and every class needs a colour")
        if len(self.names) > 255:
            raise SegmentationError(f"class table {self.name}: at most 255 classes fit a uint8 raster")

    @property
    def num_classes(self) -> int:
        return len(self.names)

    def id_of(self, name: str) -> int:
        try:
            return self.names.index(name)
        except ValueError:
            raise SegmentationError(f"class table {self.name} has no class {name!r}") from None

    def palette(self) -> np.ndarray:
        """(256, 3) uint8 colours for previews; ids past the table are magenta."""
        pal = np.full((256, 3), (255, 0, 255), dtype=np.uint8)
        pal[: self.num_classes] = np.array(self.colors_rgb, dtype=np.uint8)
        return pal

    def colorize(self, ids: np.ndarray) -> np.ndarray:
        return self.palette()[np.asarray(ids, dtype=np.uint8)]

    def to_dict(self) -> dict:
        return {"name": self.name, "names": list(self.names), "colors_rgb": [list(c) for c in self.colors_rgb]}


SBEV_CLASSES = ClassTable(
    name="sbev-v1",
    names=(
        "empty",
        "road",
        "lane_marking",
        "sidewalk",
        "terrain",
        "snow",
        "vegetation",
        "tree",
        "fence",
        "wall",
        "building",
        "pole",
        "traffic_sign",
        "traffic_light",
        "static_other",
    ),
    colors_rgb=(
        (0, 0, 0),
        (128, 64, 128),
        (255, 255, 255),
        (244, 35, 232),
        (152, 251, 152),
        (200, 230, 255),
        (107, 142, 35),
        (0, 110, 0),
        (190, 153, 153),
        (102, 102, 156),
        (70, 70, 70),
        (153, 153, 153),
        (220, 220, 0),
        (250, 170, 30),
        (120, 90, 60),
    ),
)

# Virtual KITTI 2 categories (colors.txt), plus the extra categories our synthetic world writes.
VKITTI2_TO_SBEV: dict[str, str | None] = {
    "terrain": "terrain",
    "sky": None,
    "tree": "tree",
    "vegetation": "vegetation",
    "building": "building",
    "road": "road",
    "guardrail": "fence",
    "trafficsign": "traffic_sign",
    "trafficlight": "traffic_light",
    "pole": "pole",
    "misc": "static_other",
    "truck": None,
    "car": None,
    "van": None,
    "undefined": None,
    # ours (SynthRoute)
    "lanemarking": "lane_marking",
    "sidewalk": "sidewalk",
    "kerb": "sidewalk",
    "fence": "fence",
    "wall": "wall",
    "snow": "snow",
    "person": None,
    "bus": None,
    "bicycle": None,
}

# Cityscapes' 19 training classes in train-id order.
CITYSCAPES_NAMES = (
    "road",
    "sidewalk",
    "building",
    "wall",
    "fence",
    "pole",
    "traffic light",
    "traffic sign",
    "vegetation",
    "terrain",
    "sky",
    "person",
    "rider",
    "car",
    "truck",
    "bus",
    "train",
    "motorcycle",
    "bicycle",
)
CITYSCAPES_TO_SBEV: dict[str, str | None] = {
    "road": "road",
    "sidewalk": "sidewalk",
    "building": "building",
    "wall": "wall",
    "fence": "fence",
    "pole": "pole",
    "traffic light": "traffic_light",
    "traffic sign": "traffic_sign",
    "vegetation": "vegetation",
    "terrain": "terrain",
    "sky": None,
    "person": None,
    "rider": None,
    "car": None,
    "truck": None,
    "bus": None,
    "train": None,
    "motorcycle": None,
    "bicycle": None,
}

# ADE20K SceneParsing 150 classes in model-output order (first name of each objectInfo150 row).
ADE20K_NAMES = (
    "wall",
    "building",
    "sky",
    "floor",
    "tree",
    "ceiling",
    "road",
    "bed",
    "windowpane",
    "grass",
    "cabinet",
    "sidewalk",
    "person",
    "earth",
    "door",
    "table",
    "mountain",
    "plant",
    "curtain",
    "chair",
    "car",
    "water",
    "painting",
    "sofa",
    "shelf",
    "house",
    "sea",
    "mirror",
    "rug",
    "field",
    "armchair",
    "seat",
    "fence",
    "desk",
    "rock",
    "wardrobe",
    "lamp",
    "bathtub",
    "railing",
    "cushion",
    "base",
    "box",
    "column",
    "signboard",
    "chest of drawers",
    "counter",
    "sand",
    "sink",
    "skyscraper",
    "fireplace",
    "refrigerator",
    "grandstand",
    "path",
    "stairs",
    "runway",
    "case",
    "pool table",
    "pillow",
    "screen door",
    "stairway",
    "river",
    "bridge",
    "bookcase",
    "blind",
    "coffee table",
    "toilet",
    "flower",
    "book",
    "hill",
    "bench",
    "countertop",
    "stove",
    "palm",
    "kitchen island",
    "computer",
    "swivel chair",
    "boat",
    "bar",
    "arcade machine",
    "hovel",
    "bus",
    "towel",
    "light",
    "truck",
    "tower",
    "chandelier",
    "awning",
    "streetlight",
    "booth",
    "television receiver",
    "airplane",
    "dirt track",
    "apparel",
    "pole",
    "land",
    "bannister",
    "escalator",
    "ottoman",
    "bottle",
    "buffet",
    "poster",
    "stage",
    "van",
    "ship",
    "fountain",
    "conveyer belt",
    "canopy",
    "washer",
    "plaything",
    "swimming pool",
    "stool",
    "barrel",
    "basket",
    "waterfall",
    "tent",
    "bag",
    "minibike",
    "cradle",
    "oven",
    "ball",
    "food",
    "step",
    "tank",
    "trade name",
    "microwave",
    "pot",
    "animal",
    "bicycle",
    "lake",
    "dishwasher",
    "screen",
    "blanket",
    "sculpture",
    "hood",
    "sconce",
    "vase",
    "traffic light",
    "tray",
    "ashcan",
    "fan",
    "pier",
    "crt screen",
    "plate",
    "monitor",
    "bulletin board",
    "shower",
    "radiator",
    "glass",
    "clock",
    "flag",
)
_ADE_SPECIFIC: dict[str, str | None] = {
    "wall": "wall",
    "building": "building",
    "house": "building",
    "skyscraper": "building",
    "hovel": "building",
    "tower": "building",
    "booth": "building",
    "grandstand": "building",
    "sky": None,
    "floor": "road",
    "road": "road",
    "runway": "road",
    "path": "sidewalk",
    "sidewalk": "sidewalk",
    "stairs": "sidewalk",
    "stairway": "sidewalk",
    "step": "sidewalk",
    "rug": "road",
    "grass": "terrain",
    "field": "terrain",
    "earth": "terrain",
    "land": "terrain",
    "dirt track": "terrain",
    "sand": "terrain",
    "hill": "terrain",
    "mountain": "terrain",
    "rock": "terrain",
    "plant": "vegetation",
    "flower": "vegetation",
    "tree": "tree",
    "palm": "tree",
    "fence": "fence",
    "railing": "fence",
    "bannister": "fence",
    "column": "pole",
    "pole": "pole",
    "streetlight": "pole",
    "signboard": "traffic_sign",
    "trade name": "traffic_sign",
    "poster": "traffic_sign",
    "bulletin board": "traffic_sign",
    "traffic light": "traffic_light",
    # dynamic: dropped
    "person": None,
    "car": None,
    "bus": None,
    "truck": None,
    "van": None,
    "boat": None,
    "ship": None,
    "airplane": None,
    "minibike": None,
    "bicycle": None,
    "animal": None,
}
ADE20K_TO_SBEV: dict[str, str | None] = {name: _ADE_SPECIFIC.get(name, "static_other") for name in ADE20K_NAMES}

LABEL_SETS: dict[str, tuple[tuple[str, ...] | None, dict[str, str | None]]] = {
    "vkitti2": (None, VKITTI2_TO_SBEV),
    "cityscapes": (CITYSCAPES_NAMES, CITYSCAPES_TO_SBEV),
    "ade20k": (ADE20K_NAMES, ADE20K_TO_SBEV),
}


def _normalise(name: str) -> str:
    return name.strip().lower().replace("_", "").replace("-", "") if name else name


def lookup_table(
    source_names: list[str] | tuple[str, ...], mapping: dict[str, str | None], table: ClassTable = SBEV_CLASSES
) -> np.ndarray:
    """A (256,) uint8 LUT from source ids (index in ``source_names``) to S-BEV ids; 0 = dropped.

    Unknown source names raise, so a label set we cannot interpret never passes silently.
    """
    normalised = {_normalise(k): v for k, v in mapping.items()}
    if len(source_names) > 256:
        raise SegmentationError(f"{len(source_names)} source classes do not fit a uint8 lookup")
    lut = np.zeros(256, dtype=np.uint8)
    for idx, name in enumerate(source_names):
        key = _normalise(name)
        if key not in normalised:
            raise SegmentationError(f"label {name!r} (id {idx}) has no S-BEV mapping")
        target = normalised[key]
        lut[idx] = 0 if target is None else table.id_of(target)
    return lut


def builtin_lookup(label_set: str, table: ClassTable = SBEV_CLASSES) -> np.ndarray:
    """LUT for a built-in label set with a fixed id order (``cityscapes`` or ``ade20k``)."""
    if label_set not in LABEL_SETS or LABEL_SETS[label_set][0] is None:
        fixed = [k for k, (names, _) in LABEL_SETS.items() if names is not None]
        raise SegmentationError(f"unknown label set {label_set!r}; built-in ones with fixed ids: {fixed}")
    names, mapping = LABEL_SETS[label_set]
    return lookup_table(names, mapping, table)
