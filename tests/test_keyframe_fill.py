"""Keyframes filled from those around them: the cells outside the map's footprint come from the
keyframes behind and, in a turn, ahead, where they lie; a query that sees wider and less far than
the map's camera is no longer drawn ahead of its pose."""

import numpy as np
import pytest

from sbev.errors import BevError
from sbev.geometry import se2_relative
from sbev.keyframe_fill import KeyframeFillConfig, fill_from_neighbours, footprint
from sbev.register import KeyframeConfig, KeyframeRefiner
from tests.test_register import NAMES, SPEC, seen_from, street


def wedge(raster: np.ndarray, half_angle_deg: float, reach_m: float) -> np.ndarray:
    """What a camera of that half field of view sees of ``raster``, ``reach_m`` deep."""
    n, m = SPEC.size_px, SPEC.m_per_px
    x = (n - 0.5 - np.arange(n))[:, None] * m
    y = (n / 2 - 0.5 - np.arange(n))[None, :] * m
    out = raster.copy()
    out[~((np.abs(y) <= np.tan(np.deg2rad(half_angle_deg)) * x) & (x <= reach_m))] = 0
    return out


def drive(world: np.ndarray, spacing_m: float = 2.0, count: int = 8) -> tuple[np.ndarray, np.ndarray]:
    """Keyframes along the road (the map frame is the world raster's vehicle frame), each the
    map camera's 35-degree wedge of the world."""
    xs = np.arange(count) * spacing_m
    poses = np.stack([xs, np.zeros(count), np.zeros(count)], axis=1)
    return np.stack([wedge(seen_from(world, p), 35.0, 40.0) for p in poses]), poses


def test_cells_outside_the_footprint_come_from_the_keyframe_behind_where_they_lie():
    world = street(4)
    rasters, poses = drive(world)  # 2 m apart: whole 0.25 m cells, so the warps are exact
    before = rasters.copy()
    filled = fill_from_neighbours(rasters, poses, SPEC, KeyframeFillConfig())
    assert np.array_equal(rasters, before)  # the input is left as it was
    inside = footprint(rasters, 0.2)
    assert inside.any() and not inside.all()
    assert np.array_equal(filled[:, inside], rasters[:, inside])  # inside the footprint: as seen
    assert np.array_equal(filled[0], rasters[0])  # nothing behind the first keyframe, one ahead of it
    for k in range(1, len(rasters)):
        new = filled[k] != rasters[k]
        assert new.sum() > 100  # the near corners beside the wedge's apex
        assert not (new & inside).any()
        truth = seen_from(world, poses[k])  # what stands there
        assert np.array_equal(filled[k][new], truth[new])


def test_keyframes_ahead_when_told_not_to_or_facing_away_do_not_fill():
    world = street(4)
    rasters, poses = drive(world, count=2)
    behind_only = KeyframeFillConfig(ahead_m=0.0)
    filled = fill_from_neighbours(rasters, poses, SPEC, behind_only)
    assert np.array_equal(filled[0], rasters[0]) and not np.array_equal(filled[1], rasters[1])  # 1 is ahead of 0
    flipped = poses.copy()
    flipped[0, 2] = np.pi  # the keyframe behind faces back
    assert np.array_equal(fill_from_neighbours(rasters, flipped, SPEC, behind_only)[1], rasters[1])
    assert np.array_equal(fill_from_neighbours(rasters, flipped, SPEC, KeyframeFillConfig())[1], rasters[1])
    far = fill_from_neighbours(rasters, poses, SPEC, KeyframeFillConfig(behind_m=1.5, ahead_m=1.5))  # 2 m apart
    assert np.array_equal(far, rasters)


def test_the_keyframes_ahead_fill_what_they_saw_beyond_a_keyframes_reach_where_it_lies():
    # a camera that sees 20 m: the keyframes 2 and 4 m ahead saw 2 and 4 m farther (in a turn it is
    # beside the wedge, where the road bends out of it, that they saw)
    world = street(4)
    xs = np.arange(6) * 2.0
    poses = np.stack([xs, np.zeros(6), np.zeros(6)], axis=1)
    rasters = np.stack([wedge(seen_from(world, p), 35.0, 20.0) for p in poses])
    behind = fill_from_neighbours(rasters, poses, SPEC, KeyframeFillConfig(ahead_m=0.0))
    around = fill_from_neighbours(rasters, poses, SPEC, KeyframeFillConfig())
    ahead_m = (SPEC.size_px - 0.5 - np.arange(SPEC.size_px)) * SPEC.m_per_px  # each row's distance ahead
    x_m = np.repeat(ahead_m[:, None], SPEC.size_px, axis=1)
    assert np.array_equal(around[-1], behind[-1])  # nothing ahead of the last one
    for k in range(len(poses) - 1):
        new = around[k] != behind[k]
        assert new.sum() > 50
        assert not behind[k][new].any()  # cells the fill from behind left empty
        assert (x_m[new] > 20.0).all() and (x_m[new] <= 20.0 + 2.0 * (len(poses) - 1 - k) + 0.5).all()
        truth = seen_from(world, poses[k])
        assert np.array_equal(around[k][new], truth[new])  # whole-cell warps: exact


def test_bad_shapes_are_refused():
    rasters, poses = drive(street(4), count=2)
    with pytest.raises(BevError, match="keyframe fill"):
        fill_from_neighbours(rasters, poses[:1], SPEC, KeyframeFillConfig())
    with pytest.raises(BevError, match="keyframe fill"):
        fill_from_neighbours(rasters[:, :64], poses, SPEC, KeyframeFillConfig())
    with pytest.raises(ValueError):
        KeyframeFillConfig(behind_m=3.0, typo=1.0)


@pytest.mark.parametrize("seed", [3, 5])
def test_a_query_seeing_wider_and_less_far_than_the_map_is_no_longer_drawn_ahead(seed):
    # a robot's camera on a car's map: 50 degrees each side where the map saw 35, and 12 m deep.
    # Behind a keyframe its wedge's sides fall off the keyframe's, ahead of it they do not
    world = street(seed)
    rasters, poses = drive(world)
    errors = {}
    for name, fill in (("as seen", None), ("filled", KeyframeFillConfig())):
        refiner = KeyframeRefiner(rasters, poses, SPEC, NAMES, KeyframeConfig(), fill=fill)
        along = []
        for x in np.arange(6.3, 11.0, 0.5):  # between keyframes, from the truth
            truth = np.array([x, 0.1, 0.0])
            query = wedge(seen_from(world, truth), 50.0, 12.0)
            found = refiner.register(query[None], truth[None]).poses_map[0]
            along.append(se2_relative(truth, found)[0])
        errors[name] = np.array(along)
    assert errors["as seen"].mean() > 1.0  # drawn metres ahead
    assert abs(errors["filled"].mean()) < 0.2 and np.abs(errors["filled"]).max() < 0.5
