"""Relocalization's reach per keyframe: half-way to the farther neighbour in its lane."""

import numpy as np

from sbev.geometry import se2_compose
from sbev.keyframe_gaps import SAME_LANE_M, gaps_m, relocalize_reach_m


def lane(xs_m: list[float], start: np.ndarray, lateral_m: float = 0.0) -> np.ndarray:
    """Keyframes at ``xs_m`` along a straight lane starting at ``start`` (x, y, heading)."""
    return np.array([se2_compose(start, np.array([x, lateral_m, 0.0])) for x in xs_m])


def test_gaps_are_to_the_nearest_keyframe_of_the_lane_each_way():
    start = np.array([5.0, -3.0, 0.7])
    poses = lane([0.0, 2.4, 7.2, 9.6], start)
    ahead, behind = gaps_m(poses, np.deg2rad(30.0))
    np.testing.assert_allclose(ahead, [2.4, 4.8, 2.4, np.inf])
    np.testing.assert_allclose(behind, [np.inf, 2.4, 4.8, 2.4])
    # a lane aside, facing back, or further across than SAME_LANE_M: not neighbours
    aside = lane([3.6], start, lateral_m=3.5)
    back = se2_compose(start, np.array([4.8, 0.0, np.pi]))[None]
    shifted = lane([4.8], start, lateral_m=SAME_LANE_M + 0.2)
    ahead, behind = gaps_m(np.concatenate([poses, aside, back, shifted]), np.deg2rad(30.0))
    np.testing.assert_allclose(ahead[:4], [2.4, 4.8, 2.4, np.inf])
    np.testing.assert_allclose(behind[:4], [np.inf, 2.4, 4.8, 2.4])
    assert np.isinf(ahead[4]) and np.isinf(behind[4])  # the lane aside's one keyframe stands alone


def test_the_reach_covers_half_a_gap_and_a_routes_ends_within_its_bounds():
    poses = lane([0.0, 2.4, 7.2, 9.6, 30.0], np.array([0.0, 0.0, 0.0]))
    turn = np.deg2rad(30.0)
    reach = relocalize_reach_m(poses, 1.5, 3.0, 0.3, turn)
    # 0: the route's start, its neighbour 2.4 m ahead (2.7); 1, 2: half of 4.8 (2.7); 3: half of
    # 20.4, capped; 4: its one neighbour 20.4 m behind, capped
    np.testing.assert_allclose(reach, [2.7, 2.7, 2.7, 3.0, 3.0])
    dense = lane([0.0, 2.4, 4.8, 7.2], np.array([0.0, 0.0, 0.0]))
    np.testing.assert_allclose(relocalize_reach_m(dense, 1.5, 3.0, 0.3, turn)[1:3], 1.5)  # never under the floor
    np.testing.assert_allclose(relocalize_reach_m(poses, 1.5, 3.0, None, turn), 1.5)  # off
    np.testing.assert_allclose(relocalize_reach_m(poses, 1.5, 1.5, 0.3, turn), 1.5)  # a cap at the floor: off
    assert relocalize_reach_m(poses[:1], 1.5, 3.0, 0.3, turn).tolist() == [1.5]  # alone: nothing to reach


def test_a_long_map_is_tabled_in_blocks_alike():
    rng = np.random.default_rng(0)
    xs = np.sort(rng.uniform(0.0, 2000.0, 700))  # more keyframes than one block holds
    poses = lane(xs.tolist(), np.array([1.0, 2.0, -0.4]))
    ahead, behind = gaps_m(poses, np.deg2rad(30.0))
    np.testing.assert_allclose(ahead[:-1], np.diff(xs), atol=1e-9)
    np.testing.assert_allclose(behind[1:], np.diff(xs), atol=1e-9)
