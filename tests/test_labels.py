import numpy as np
import pytest

from sbev.errors import SegmentationError
from sbev.labels import (
    ADE20K_NAMES,
    CITYSCAPES_NAMES,
    SBEV_CLASSES,
    VKITTI2_TO_SBEV,
    builtin_lookup,
    lookup_table,
)

DYNAMIC = {"car", "truck", "van", "person", "bus", "bicycle", "rider", "train", "motorcycle", "minibike"}


def test_table_shape_and_order():
    names = SBEV_CLASSES.names
    assert names[0] == "empty"
    # similar classes are neighbours
    assert abs(names.index("road") - names.index("lane_marking")) == 1
    assert abs(names.index("tree") - names.index("vegetation")) == 1
    assert abs(names.index("wall") - names.index("building")) == 1
    assert abs(names.index("traffic_sign") - names.index("traffic_light")) == 1
    assert not DYNAMIC & set(names) and "sky" not in names


@pytest.mark.parametrize("label_set,names,count", [("cityscapes", CITYSCAPES_NAMES, 19), ("ade20k", ADE20K_NAMES, 150)])
def test_builtin_sets_drop_dynamic_and_sky(label_set, names, count):
    assert len(names) == count
    lut = builtin_lookup(label_set)
    for i, name in enumerate(names):
        if name in DYNAMIC or name == "sky":
            assert lut[i] == 0, name
    assert lut[names.index("road")] == SBEV_CLASSES.id_of("road")
    assert lut[names.index("building")] == SBEV_CLASSES.id_of("building")
    assert lut[names.index("traffic light")] == SBEV_CLASSES.id_of("traffic_light")
    assert lut[: len(names)].max() < SBEV_CLASSES.num_classes


def test_ade20k_outdoor_classes():
    lut = builtin_lookup("ade20k")
    assert lut[ADE20K_NAMES.index("tree")] == SBEV_CLASSES.id_of("tree")
    assert lut[ADE20K_NAMES.index("grass")] == SBEV_CLASSES.id_of("terrain")
    assert lut[ADE20K_NAMES.index("sidewalk")] == SBEV_CLASSES.id_of("sidewalk")
    assert lut[ADE20K_NAMES.index("fence")] == SBEV_CLASSES.id_of("fence")


def test_vkitti2_mapping_and_unknown_names():
    lut = lookup_table(["Road", "Car", "Sky", "GuardRail"], VKITTI2_TO_SBEV)
    assert list(lut[:4]) == [SBEV_CLASSES.id_of("road"), 0, 0, SBEV_CLASSES.id_of("fence")]
    with pytest.raises(SegmentationError, match="'Spaceship'"):
        lookup_table(["Road", "Spaceship"], VKITTI2_TO_SBEV)
    with pytest.raises(SegmentationError, match="unknown label set"):
        builtin_lookup("nope")


def test_colorize():
    img = SBEV_CLASSES.colorize(np.array([[0, 1]], dtype=np.uint8))
    assert img.shape == (1, 2, 3) and tuple(img[0, 1]) == SBEV_CLASSES.colors_rgb[1]
