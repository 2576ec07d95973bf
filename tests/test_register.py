"""Registration of an S-BEV against a node reference: known motions are recovered, the search
window is respected, bad shapes are refused."""

import numpy as np
import pytest

from sbev.bev import BevSpec, warp_sbev
from sbev.errors import BevError
from sbev.geometry import angle_diff, se2_compose
from sbev.labels import SBEV_CLASSES
from sbev.localizer import prior_window
from sbev.register import KeyframeConfig, KeyframeRefiner, RegisterConfig, Registrar, Registration, spread

SPEC = BevSpec(size_px=128, m_per_px=0.25)
NAMES = SBEV_CLASSES.names


def street(seed: int) -> np.ndarray:
    """A node's view: a road with sidewalks, buildings and trees beside it, poles along the kerb."""
    rng = np.random.default_rng(seed)
    ids = {n: i for i, n in enumerate(NAMES)}
    a = np.zeros((SPEC.size_px, SPEC.size_px), np.uint8)
    a[:, 54:74] = ids["road"]
    a[:, 48:54] = a[:, 74:80] = ids["sidewalk"]
    for _ in range(14):
        r, c = int(rng.integers(0, 120)), int(rng.choice([rng.integers(10, 40), rng.integers(82, 112)]))
        a[r : r + int(rng.integers(3, 9)), c : c + int(rng.integers(3, 9))] = rng.choice([ids["building"], ids["tree"]])
    for r in rng.choice(126, 16, replace=False):
        a[r : r + 2, 46:48] = ids["pole"]
    return a


def seen_from(reference: np.ndarray, rel: np.ndarray) -> np.ndarray:
    """What a vehicle at ``rel`` in the node's frame sees of the node's view."""
    return warp_sbev(reference, SPEC, rel)


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_known_motions_are_recovered_from_a_guess_metres_off(seed):
    ref = street(seed)
    reg = Registrar(ref[None], SPEC, NAMES, RegisterConfig(search_x_m=5.0, search_y_m=2.0))
    rng = np.random.default_rng(seed + 10)
    errors = []
    for _ in range(4):
        rel = np.array([rng.uniform(-4, 4), rng.uniform(-1, 1), np.deg2rad(rng.uniform(-3, 3))])
        guess = rel + np.array([rng.uniform(-2.5, 2.5), rng.uniform(-0.8, 0.8), np.deg2rad(rng.uniform(-2, 2))])
        out = reg.register(seen_from(ref, rel), 0, guess)
        errors.append(np.abs(out.pose_rel - rel))
        assert np.isfinite(out.score) and out.score > 0
    e = np.array(errors)
    # the query was resampled to whole cells, so up to about one 0.25 m cell is the data's own error
    assert e[:, 0].max() < 0.3 and e[:, 1].max() < 0.3
    assert e[:, 0].mean() < 0.15 and e[:, 1].mean() < 0.15  # the guess alone was metres off
    assert np.rad2deg(e[:, 2].max()) < 0.5


def test_lane_markings_alone_fix_heading_and_lateral_offset():
    # a highway with road from edge to edge: only the painted lines say where the lane is and
    # which way it runs (merged with road, they said nothing: heading and offset were arbitrary)
    ids = {n: i for i, n in enumerate(NAMES)}
    ref = np.full((SPEC.size_px, SPEC.size_px), ids["road"], np.uint8)
    for c in (40, 86):
        ref[:, c : c + 1] = ids["lane_marking"]
    reg = Registrar(ref[None], SPEC, NAMES, RegisterConfig(search_x_m=1.0, search_y_m=1.5))
    for rel in ([0.0, 0.6, np.deg2rad(2.5)], [0.0, -0.8, np.deg2rad(-3.0)]):
        out = reg.register(seen_from(ref, np.array(rel)), 0, np.zeros(3))
        assert abs(out.pose_rel[1] - rel[1]) < 0.3
        assert np.rad2deg(abs(angle_diff(out.pose_rel[2], rel[2]))) < 0.6


def test_the_spread_along_x_says_whether_the_view_pins_the_position_along_the_road():
    # continuous lane lines look the same however far along the road they are seen; a street
    # with poles and buildings does not
    ids = {n: i for i, n in enumerate(NAMES)}
    plain = np.full((SPEC.size_px, SPEC.size_px), ids["road"], np.uint8)
    for c in (40, 86):
        plain[:, c : c + 1] = ids["lane_marking"]
    conf = RegisterConfig(search_x_m=1.5, search_y_m=1.0)
    rel = np.array([0.4, 0.2, 0.0])
    along_plain = Registrar(plain[None], SPEC, NAMES, conf).register(seen_from(plain, rel), 0, np.zeros(3))
    streets = [street(s) for s in (0, 1, 2)]
    along_street = [Registrar(r[None], SPEC, NAMES, conf).register(seen_from(r, rel), 0, np.zeros(3)) for r in streets]
    # (the plain road's profile is not quite flat: a shifted view overlaps the reference less)
    assert along_plain.spread_x_m > 2 * max(r.spread_x_m for r in along_street)
    assert max(r.spread_x_m for r in along_street) < 0.25
    assert all(abs(r.pose_rel[0] - rel[0]) < 0.3 for r in along_street)


def test_spread_of_a_profile():
    flat, sharp = np.full(9, 100.0), np.array([10.0, 20, 40, 70, 100, 70, 40, 20, 10])
    assert spread(flat, 0.5, 0.01) == pytest.approx(0.5 * np.sqrt((81 - 1) / 12))  # uniform over 9 shifts
    assert spread(sharp, 0.5, 0.01) < 1e-6
    assert 0.1 < spread(sharp, 0.5, 1.0) < spread(flat, 0.5, 1.0)  # a warmer temperature counts the shoulders


def test_the_true_pose_beats_a_wrong_node():
    a, b = street(3), street(4)
    reg = Registrar(np.stack([a, b]), SPEC, NAMES, RegisterConfig())
    query = seen_from(a, np.array([2.0, 0.3, 0.01]))
    assert reg.register(query, 0, np.zeros(3)).score > reg.register(query, 1, np.zeros(3)).score


def test_the_search_stays_inside_its_window():
    ref = street(5)
    conf = RegisterConfig(search_x_m=1.0, search_y_m=0.5, search_deg=1.0)
    reg = Registrar(ref[None], SPEC, NAMES, conf)
    out = reg.register(seen_from(ref, np.array([4.0, 0.0, 0.0])), 0, np.zeros(3))  # truth 4 m away
    cell = SPEC.m_per_px * conf.coarse_factor
    assert abs(out.pose_rel[0]) <= conf.search_x_m + 2 * cell
    assert abs(out.pose_rel[1]) <= conf.search_y_m + 2 * cell


def highway(seed: int) -> np.ndarray:
    """A road between kerbs and fences, the same all along but for its dashed lines and a few posts."""
    rng = np.random.default_rng(seed)
    ids = {n: i for i, n in enumerate(NAMES)}
    a = np.full((SPEC.size_px, SPEC.size_px), ids["terrain"], np.uint8)
    a[:, 44:84] = ids["road"]
    a[:, 40:44] = a[:, 84:88] = ids["sidewalk"]
    a[:, 30:32] = a[:, 96:98] = ids["fence"]
    for r in range(seed * 7, SPEC.size_px, 40):  # dashes 3 m long, 10 m apart
        a[r : r + 12, 57:59] = a[r : r + 12, 69:71] = ids["lane_marking"]
    for r in rng.integers(0, SPEC.size_px - 2, 5):
        a[r : r + 2, 38:40] = ids["pole"]
    return a


def in_view(raster: np.ndarray, reach_m: float) -> np.ndarray:
    """What a camera sees of ``raster``: a wedge widening ahead, ``reach_m`` deep."""
    n, m = SPEC.size_px, SPEC.m_per_px
    x = (n - 0.5 - np.arange(n))[:, None] * m
    y = (n / 2 - 0.5 - np.arange(n))[None, :] * m
    out = raster.copy()
    out[~((np.abs(y) <= 2.0 + 0.9 * x) & (x <= reach_m))] = 0
    return out


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_a_view_fog_cuts_short_is_placed_along_the_road_by_its_dashes_and_posts(seed):
    # the map saw the whole wedge; the query sees 12 m of it. Shifted ahead its road still lies on
    # the map's road, shifted back it leaves the map's narrower near field: over all classes the
    # registration reads ahead. Dashes and posts are where they are, however far one sees
    world = highway(seed)
    ref = in_view(world, 40.0)
    conf = RegisterConfig(search_x_m=4.0, search_y_m=1.0)
    along = Registrar(ref[None], SPEC, NAMES, conf)
    every_class = Registrar(ref[None], SPEC, NAMES, conf.model_copy(update={"along_classes": ()}))
    errors_along, errors_all = [], []
    for dx in (-1.5, -0.5, 0.7, 1.6):
        rel = np.array([dx, 0.2, 0.0])
        query = in_view(seen_from(world, rel), 12.0)
        errors_along.append(along.register(query, 0, np.zeros(3)).pose_rel[0] - dx)
        errors_all.append(every_class.register(query, 0, np.zeros(3)).pose_rel[0] - dx)
    assert max(errors_all) > 1.0  # read ahead
    assert np.abs(errors_along).max() < 0.3


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_a_prior_metres_wide_is_searched_as_wide_along_the_road(seed):
    # a tracker's first frames: the prior is 2 m behind the vehicle and says so (window 2.5 m).
    # Searched within the near step's own 1.5 m it cannot reach the truth; with prior_search_x_m
    # it does, its dashes placing it (the highway's other lane in fog, docs/experiments.md)
    world = highway(seed)
    ref = in_view(world, 40.0)
    rel = np.array([2.0, 0.1, 0.0])
    query = in_view(seen_from(world, rel), 12.0)
    prior, window = np.zeros((1, 3)), np.array([[2.5, 1.0, np.deg2rad(1.5)]])
    own = KeyframeConfig()
    wide = own.model_copy(
        update={"prior_search_x_m": 2.5, "search": own.search.model_copy(update={"along_window_m": 2.5})}
    )
    found = {}
    for name, conf in (("own", own), ("wide", wide)):
        refiner = KeyframeRefiner(ref[None], np.zeros((1, 3)), SPEC, NAMES, conf)
        pose = refiner.register(query[None], prior, window).poses_map[0]
        found[name] = (pose, bool(refiner.at_edge(prior, pose[None], window)[0]))
    assert found["own"][1]  # the near step's window held it: stopped at its edge, not a direct measurement
    pose, edge = found["wide"]
    assert abs(pose[0] - rel[0]) < 0.3 and abs(pose[1] - rel[1]) < 0.3 and not edge
    # without a prior's window the near step keeps its own
    refiner = KeyframeRefiner(ref[None], np.zeros((1, 3)), SPEC, NAMES, wide)
    assert refiner.at_edge(prior, refiner.register(query[None], prior).poses_map, None)[0]


def test_along_classes_must_be_the_maps():
    with pytest.raises(BevError, match="along_classes.*kerbstone"):
        Registrar(street(0)[None], SPEC, NAMES, RegisterConfig(along_classes=("lane_marking", "kerbstone")))


def test_bad_shapes_are_refused():
    with pytest.raises(BevError, match="references must be"):
        Registrar(np.zeros((2, 10, 10), np.uint8), SPEC, NAMES, RegisterConfig())
    with pytest.raises(BevError, match="divisible"):
        Registrar(np.zeros((1, 128, 128), np.uint8), SPEC, NAMES, RegisterConfig(coarse_factor=3))


def test_prior_window_is_the_prediction_sigmas_along_the_node_axes():
    cov = np.diag([4.0, 1.0, np.deg2rad(0.5) ** 2])[None]  # 2 m sigma along map x, 1 m along map y
    one_deg = np.deg2rad(1.0)
    assert np.allclose(prior_window(np.array([0.0]), cov, 3.0), [[7.0, 4.0, 2.5 * one_deg]])
    assert np.allclose(prior_window(np.array([np.pi / 2]), cov, 3.0), [[4.0, 7.0, 2.5 * one_deg]])  # facing map y


def test_a_heading_window_keeps_the_search_near_the_guessed_heading():
    ref = street(7)
    reg = Registrar(ref[None], SPEC, NAMES, RegisterConfig())
    rel = np.array([1.0, 0.2, np.deg2rad(3.0)])
    free = reg.register(seen_from(ref, rel), 0, np.zeros(3))
    assert abs(np.rad2deg(free.pose_rel[2]) - 3.0) < 0.5
    held = reg.register(seen_from(ref, rel), 0, np.zeros(3), half_window=(5.0, 2.0, np.deg2rad(1.0)))
    assert abs(np.rad2deg(held.pose_rel[2])) <= 1.0 + 0.5 + 0.25  # window, the fine step, its parabola


def test_a_narrow_window_keeps_an_ambiguous_street_to_the_plausible_shift():
    ref = street(6)
    reg = Registrar(ref[None], SPEC, NAMES, RegisterConfig())
    rel = np.array([3.0, 0.4, 0.0])
    out = reg.register(seen_from(ref, rel), 0, rel + np.array([0.8, 0.0, 0.0]), half_window=(1.5, 1.0))
    assert np.abs(out.pose_rel[:2] - rel[:2]).max() < 0.3


@pytest.mark.parametrize("coarse, climb", [("each", False), ("nearest", False), ("each", True)])
def test_keyframe_refinement_recovers_the_pose_from_a_metre_off(coarse, climb):
    ref = street(8)
    # two keyframes: the street seen from (0, 0, 0) and from 2 m further on, both in the map frame
    poses = np.array([[10.0, 5.0, 0.3], [10.0 + 2 * np.cos(0.3), 5.0 + 2 * np.sin(0.3), 0.3]])
    rasters = np.stack([ref, seen_from(ref, np.array([2.0, 0.0, 0.0]))])
    refiner = KeyframeRefiner(rasters, poses, SPEC, NAMES, KeyframeConfig(), coarse=coarse)
    truth_rel = np.array([2.6, 0.3, np.deg2rad(0.8)])  # seen from keyframe 0's frame
    truth = se2_compose(poses[0], truth_rel)
    query = seen_from(ref, truth_rel)
    start = se2_compose(truth, np.array([0.9, -0.5, np.deg2rad(-0.7)]))
    assert list(refiner.near(start)) == [1, 0]  # nearest first
    got = refiner.register(query[None], start[None], climb=climb).poses_map[0]
    assert np.hypot(*(got[:2] - truth[:2])) < 0.3 and abs(np.rad2deg(angle_diff(got[2], truth[2]))) < 0.5


def test_keyframes_far_away_or_facing_back_leave_the_pose_alone():
    ref = street(9)
    poses = np.array([[0.0, 0.0, 0.0], [30.0, 0.0, 0.0], [3.0, 0.0, np.pi]])
    refiner = KeyframeRefiner(np.stack([ref] * 3), poses, SPEC, NAMES, KeyframeConfig())
    far = np.array([[15.0, 0.0, 0.0]])
    assert np.array_equal(refiner.refine(ref[None], far), far)
    assert list(refiner.near(np.array([3.0, 0.0, 0.0]))) == [0]  # the one facing back is no candidate
    with pytest.raises(BevError, match="keyframes"):
        KeyframeRefiner(np.stack([ref] * 2), poses, SPEC, NAMES, KeyframeConfig())


def test_behind_first_takes_the_keyframes_behind_the_vehicle_before_nearer_ones_ahead():
    ref = street(9)
    theta = np.deg2rad(30.0)  # along a road at 30 deg: behind and ahead in the keyframes' own heading
    along = np.array([-3.0, -1.2, 0.3, 2.0, 4.5])
    poses = np.stack([along * np.cos(theta), along * np.sin(theta), np.full(5, theta)], axis=1)
    vehicle = np.array([0.0, 0.0, theta])
    rasters = np.stack([ref] * 5)
    assert list(KeyframeRefiner(rasters, poses, SPEC, NAMES, KeyframeConfig()).near(vehicle)) == [2, 1]
    behind = KeyframeRefiner(rasters, poses, SPEC, NAMES, KeyframeConfig(behind_first=True, candidates=3))
    assert list(behind.near(vehicle)) == [1, 0, 2]  # both behind, nearest first, then the nearest ahead
    assert list(behind.near(np.array([-4.0 * np.cos(theta), -4.0 * np.sin(theta), theta]))) == [0, 1, 2]  # none behind


def test_the_reference_cache_is_bounded():
    refs = np.stack([street(s) for s in range(4)])
    reg = Registrar(refs, SPEC, NAMES, RegisterConfig(), cache_size=2)
    for n in range(4):
        reg.register(refs[n], n, np.zeros(3))
    assert list(reg._cache) == [2, 3]


def test_relocalization_finds_the_keyframe_the_query_was_seen_near_without_a_guess():
    # four keyframes 3 m apart along one street, each from its own pose; the query stands 0.5 m
    # past the third, turned 2 degrees: wider than the near step's heading window
    ref = street(10)
    along = np.array([[3.0 * k, 0.0, 0.0] for k in range(4)])
    rasters = np.stack([seen_from(ref, p) for p in along])
    poses_map = np.array([se2_compose(np.array([4.0, -2.0, 0.5]), p) for p in along])
    refiner = KeyframeRefiner(rasters, poses_map, SPEC, NAMES, KeyframeConfig(), relocalize_deg=4.0)
    truth_rel = np.array([6.5, 0.2, np.deg2rad(2.0)])  # in keyframe 0's frame
    truth = se2_compose(poses_map[0], truth_rel)
    pose, score = refiner.relocalize(seen_from(ref, truth_rel), np.arange(4))
    assert np.isfinite(score)
    assert np.hypot(*(pose[:2] - truth[:2])) < 0.3 and abs(np.rad2deg(angle_diff(pose[2], truth[2]))) < 1.0
    assert np.isnan(refiner.relocalize(ref, np.zeros(0, np.int64))[1])  # nothing to try


def test_relocalization_fuses_its_own_count_of_keyframes_and_tracking_keeps_candidates():
    # keyframes 2 m apart along a street, each seen 0.5 m across from where its pose says (its own
    # stereo error): the two nearest the query err the same way, the next two the other way, so
    # four fused cancel what two do not
    ref = street(12)
    along = np.array([0.0, 2.0, 4.0, 6.0, 8.0, 10.0])
    error_y_m = np.array([-0.5, -0.5, 0.5, 0.5, -0.5, -0.5])
    rasters = np.stack([seen_from(ref, np.array([x, e, 0.0])) for x, e in zip(along, error_y_m, strict=True)])
    poses_map = np.stack([along, np.zeros(6), np.zeros(6)], axis=1)
    truth = np.array([5.0, 0.0, 0.0])
    query = seen_from(ref, truth)

    def refiner(**update) -> KeyframeRefiner:
        conf = KeyframeConfig(relocalize_landmark_tie=0.0, relocalize_along_weight=0.0, **update)
        return KeyframeRefiner(rasters, poses_map, SPEC, NAMES, conf, relocalize_deg=4.0)

    def across_m(pose: np.ndarray) -> float:
        return float(abs(pose[1] - truth[1]))

    two = refiner(relocalize_candidates=2, relocalize_fuse_share=1.0)
    four = refiner(relocalize_candidates=4, relocalize_fuse_share=0.5)
    assert across_m(two.relocalize(query, np.arange(6))[0]) > 0.35  # both nearest err +0.5 m alike
    assert across_m(four.relocalize(query, np.arange(6))[0]) < 0.2
    # tracking fuses candidates (2) whatever relocalizing does
    tracked = four.register(query[None], truth[None]).poses_map[0]
    assert across_m(tracked) > 0.35
    assert KeyframeConfig().relocalize_candidates > KeyframeConfig().candidates


def test_relocalization_refines_headings_at_its_own_step_and_tracking_at_the_near_steps(monkeypatch):
    ref = street(13)
    poses_map = np.array([[0.0, 0.0, 0.0], [2.0, 0.0, 0.0]])
    rasters = np.stack([ref, seen_from(ref, poses_map[1])])
    truth = np.array([1.0, 0.1, np.deg2rad(1.2)])
    query = seen_from(ref, truth)
    steps, real = [], Registrar.register_close

    def spy(self, *args, **kwargs):
        steps.append(self.conf.fine_step_deg)
        return real(self, *args, **kwargs)

    monkeypatch.setattr(Registrar, "register_close", spy)
    for own, relocalizing in ((0.75, 0.75), (None, 0.5)):
        conf = KeyframeConfig(relocalize_fine_step_deg=own)
        refiner = KeyframeRefiner(rasters, poses_map, SPEC, NAMES, conf, relocalize_deg=4.0)
        steps.clear()
        pose, score = refiner.relocalize(query, np.arange(2))
        assert steps and set(steps) == {relocalizing} and np.isfinite(score)
        # a quarter-metre grid at a few metres' reach: a few tenths of a degree at either step
        assert abs(np.rad2deg(angle_diff(pose[2], truth[2]))) < 0.5 and np.hypot(*(pose[:2] - truth[:2])) < 0.3
        steps.clear()
        refiner.register(query[None], truth[None])
        assert set(steps) == {conf.search.fine_step_deg} == {0.5}  # the tracked frames keep the near step's


def test_keyframe_registration_keeps_to_the_windows_it_is_given():
    ref = street(11)
    poses_map = np.array([[0.0, 0.0, 0.0]])
    refiner = KeyframeRefiner(ref[None], poses_map, SPEC, NAMES, KeyframeConfig(), relocalize_deg=4.0)
    query = seen_from(ref, np.array([1.2, 0.0, np.deg2rad(3.0)]))
    start = np.zeros((1, 3))
    # a heading window of 0.5 degrees holds the answer near the guess even on a map that relocalizes at 4
    pose, score, _ = refiner.register(query[None], start, np.array([[1.5, 1.0, np.deg2rad(0.5)]]))
    assert np.isfinite(score[0]) and abs(np.rad2deg(pose[0, 2])) <= 0.5 + 0.5 + 0.25
    pose, _, _ = refiner.register(query[None], start)  # the near step's own 1.5 degrees: two 1-degree steps
    assert abs(np.rad2deg(pose[0, 2])) <= 2.0 + 0.5 + 0.25
    far, score, _ = refiner.register(query[None], np.array([[40.0, 0.0, 0.0]]))
    assert np.isnan(score[0]) and np.isnan(far).all()


def test_an_optimum_at_the_window_edge_is_flagged():
    ref = street(12)
    refiner = KeyframeRefiner(ref[None], np.zeros((1, 3)), SPEC, NAMES, KeyframeConfig())
    guess = np.zeros((3, 3))
    poses = np.array([[0.3, 0.1, 0.0], [1.45, 0.0, 0.0], [0.0, 0.0, np.deg2rad(2.4)]])
    assert list(refiner.at_edge(guess, poses, None)) == [False, True, True]  # 1.5 m, and 2 + 0.5 degrees
    narrow = np.array([[0.3, 0.3, np.deg2rad(0.5)]] * 3)
    assert list(refiner.at_edge(guess, poses, narrow)) == [True, True, True]
    # where no keyframe was near (NaN pose; a robot on the sidewalk of a car's map) nothing is at an edge
    poses[1] = np.nan
    assert list(refiner.at_edge(guess, poses, None)) == [False, False, True]


def test_the_near_step_averages_keyframes_that_agree_alike_so_their_own_errors_cancel():
    # two keyframes 2 m apart whose S-BEVs were each seen 0.5 m off their recorded poses, towards
    # each other (stereo range errors of the mapping drive); the vehicle stands midway
    ref = street(11)
    poses_map = np.array([[0.0, 0.0, 0.0], [2.0, 0.0, 0.0]])
    rasters = np.stack([seen_from(ref, np.array([0.5, 0.0, 0.0])), seen_from(ref, np.array([1.5, 0.0, 0.0]))])
    truth = np.array([1.0, 0.0, 0.0])
    query = seen_from(ref, truth)
    start = truth + np.array([0.3, 0.2, 0.0])

    def along_error(share: float, coarse: str = "each", climb: bool = False) -> float:
        refiner = KeyframeRefiner(rasters, poses_map, SPEC, NAMES, KeyframeConfig(fuse_share=share), coarse=coarse)
        fit = refiner.register(query[None], start[None], climb=climb)
        assert np.isfinite(fit.scores[0])
        return abs(float(fit.poses_map[0, 0] - truth[0]))

    assert along_error(1.0) > 0.35  # the better one alone carries its keyframe's error
    assert along_error(0.8) < 0.15
    assert along_error(0.8, "nearest") < 0.15  # the others searched at the nearest's heading still average
    assert along_error(0.8, climb=True) < 0.15


def test_the_nearest_coarse_searches_headings_against_the_nearest_keyframe_alone(monkeypatch):
    ref = street(11)
    poses_map = np.array([[0.0, 0.0, 0.0], [2.0, 0.0, np.deg2rad(1.0)]])
    rasters = np.stack([ref, seen_from(ref, np.array([2.0, 0.0, np.deg2rad(1.0)]))])
    query = seen_from(ref, np.array([1.6, 0.1, np.deg2rad(0.6)]))
    for coarse, windows in (("each", [1.5, 1.5]), ("nearest", [1.5, 0.0])):
        refiner = KeyframeRefiner(rasters, poses_map, SPEC, NAMES, KeyframeConfig(), coarse=coarse)
        seen = []
        real = refiner._registrar._coarse

        def spy(q, node, guess, half=None, real=real, seen=seen):
            seen.append((node, float(np.rad2deg(half[2])), float(guess[2])))
            return real(q, node, guess, half)

        monkeypatch.setattr(refiner._registrar, "_coarse", spy)
        fit = refiner.register(query[None], np.array([[1.5, 0.0, 0.0]]))
        assert [n for n, _, _ in seen] == [1, 0]  # nearest first
        assert [w for _, w, _ in seen] == pytest.approx(windows)
        if coarse == "nearest":  # keyframe 0 is searched at the heading found against keyframe 1, in its own frame
            assert np.rad2deg(seen[1][2]) == pytest.approx(0.6, abs=0.5)
        assert np.hypot(*(fit.poses_map[0, :2] - [1.6, 0.1])) < 0.3


def test_the_climb_searches_no_headings_coarsely_and_follows_the_agreement_from_a_guess_cells_off(monkeypatch):
    ref = street(14)
    reg = Registrar(ref[None], SPEC, NAMES, RegisterConfig(search_x_m=1.5, search_y_m=1.0, search_deg=1.5))
    coarse_windows = []
    real = reg._coarse
    monkeypatch.setattr(reg, "_coarse", lambda q, n, g, half: coarse_windows.append(half) or real(q, n, g, half))
    truth = np.array([0.4, -0.2, np.deg2rad(0.4)])
    query = seen_from(ref, truth)
    guess = truth + np.array([-1.2, 0.9, np.deg2rad(-0.3)])  # 4.8 and 3.6 cells: several moves

    def climbed(guess: np.ndarray) -> Registration:
        [(i, got)] = reg.register_close(query, [0], [guess], None, 0.8, climb=True)
        assert i == 0 and got.score > 0
        return got

    got = climbed(guess)
    # the coarse pass runs at the climbed heading alone, for the spread along x
    assert len(coarse_windows) == 1 and coarse_windows[0][2] == 0.0
    assert np.abs(got.pose_rel[:2] - truth[:2]).max() < 0.2 and abs(np.rad2deg(got.pose_rel[2] - truth[2])) < 0.4
    monkeypatch.setattr(reg, "CLIMB_STEPS", 1)  # one move reaches CLIMB_REACH cells at most
    # (across: the along pass moves x on)
    assert abs(climbed(guess).pose_rel[1] - guess[1]) <= (Registrar.CLIMB_REACH + 0.5) * SPEC.m_per_px
    monkeypatch.undo()
    # it stays inside its window: from a guess 3 m off (twice the window) it stops at the window's edge
    far = climbed(truth + np.array([-3.0, 0.0, 0.0]))
    assert far.pose_rel[0] <= truth[0] - 3.0 + 1.5 + 0.5 * SPEC.m_per_px
    # its spread along x is as the coarse pass's: wide where nothing along the road pins the position
    ids = {n: i for i, n in enumerate(NAMES)}
    plain = np.full((SPEC.size_px, SPEC.size_px), ids["road"], np.uint8)
    plain[:, 40:41] = plain[:, 86:87] = ids["lane_marking"]
    on_plain = Registrar(plain[None], SPEC, NAMES, reg.conf).register_close(
        seen_from(plain, truth), [0], [truth], None, 1, climb=True
    )
    assert on_plain[0][1].spread_x_m > 1.5 * got.spread_x_m
    with pytest.raises(BevError, match="fine pass"):
        Registrar(ref[None], SPEC, NAMES, RegisterConfig(fine=False)).register_close(
            query, [0], [truth], None, 1, climb=True
        )


def test_register_close_refines_every_near_agreement_best_first():
    ref = street(12)
    reg = Registrar(
        np.stack([ref, np.ascontiguousarray(street(13).T), seen_from(ref, np.array([1.0, 0.0, 0.0]))]),
        SPEC,
        NAMES,
        RegisterConfig(),
    )
    query = seen_from(ref, np.array([0.5, 0.0, 0.0]))
    guesses = np.zeros((3, 3))
    close = reg.register_close(query, [0, 1, 2], guesses, None, 0.5)
    assert {i for i, _ in close} == {0, 2}  # the crossing street agrees with little of it
    assert [r.score for _, r in close] == sorted((r.score for _, r in close), reverse=True)
    best = reg.register_best(query, [0, 1, 2], guesses)
    assert best[0] == close[0][0] and np.allclose(best[1].pose_rel, close[0][1].pose_rel)


def _agreement_by_brute_force(ref: np.ndarray, query: np.ndarray, shift_rc: tuple[int, int], weight: float) -> float:
    """(1 + w) [classes agree] - w [both occupied], cell by cell, the query shifted by ``shift_rc``."""
    n = ref.shape[0]
    total = 0.0
    for r, c in zip(*np.nonzero(query), strict=True):
        rr, cc = r + shift_rc[0], c + shift_rc[1]
        if 0 <= rr < n and 0 <= cc < n and ref[rr, cc]:
            total += 1.0 if ref[rr, cc] == query[r, c] else -weight
    return total


def test_the_correlation_and_the_cell_count_agree_with_a_brute_force_count():
    from sbev.register import _agreement, _bits, _channels, _counted_peak, _Level

    rng = np.random.default_rng(5)
    n, groups, weight = 24, 6, 0.7
    ref = np.where(rng.random((n, n)) < 0.6, rng.integers(1, groups + 1, (n, n)), 0).astype(np.uint8)
    query = np.where(rng.random((n, n)) < 0.5, rng.integers(1, groups + 1, (n, n)), 0).astype(np.uint8)
    query[:, :3] = 0  # a group-free border and an absent group: empty planes are skipped
    query[query == 4] = 0
    scores = _Level(_channels(ref, groups, 1), 32, weight).scores(_channels(query, groups, 1))
    for shift in [(0, 0), (2, -1), (-3, 4), (5, 5)]:
        assert scores[shift[0] % 32, shift[1] % 32] == pytest.approx(
            _agreement_by_brute_force(ref, query, shift, weight), abs=1e-3
        )
    # the cell count at whole shifts, those reaching off the raster included
    m = 6
    shifts = np.array([(0, 0), (2, -1), (-3, 4), (5, 5), (-6, 6), (6, -6), (-6, 0)])
    np.testing.assert_allclose(
        _agreement(np.pad(_bits(ref), m), m, _bits(query), shifts, weight),
        [_agreement_by_brute_force(ref, query, tuple(s), weight) for s in shifts],
        atol=1e-9,
    )
    with pytest.raises(BevError, match="border"):
        _agreement(np.pad(_bits(ref), m), m, _bits(query), np.array([(7, 0)]), weight)
    # the count's peak is the best whole shift within its window, moved by a parabola
    m, w = 3, 2
    best, dr, dc = _counted_peak(np.pad(_bits(ref), m), m, _bits(query), weight, w)
    brute = {
        (r, c): _agreement_by_brute_force(ref, query, (r, c), weight)
        for r in range(-w, w + 1)
        for c in range(-w, w + 1)
    }
    top = max(brute, key=brute.get)
    assert best == pytest.approx(brute[top])
    assert abs(dr - top[0]) <= 0.5 and abs(dc - top[1]) <= 0.5
    # block shares: every coarse cell's shares sum to its occupied share
    coarse = _channels(ref, groups, 2)
    assert coarse.shape == (groups, n // 2, n // 2)
    occupied = (ref > 0).reshape(n // 2, 2, n // 2, 2).mean(axis=(1, 3))
    np.testing.assert_allclose(coarse.sum(axis=0), occupied, atol=1e-6)


def test_the_cell_count_holds_for_rasters_of_any_size_and_no_shifts():
    from sbev.register import _agreement, _bits

    rng = np.random.default_rng(11)
    n, m, weight = 13, 3, 0.4  # 169 cells: not a whole number of 8-cell words
    ref = np.where(rng.random((n, n)) < 0.7, rng.integers(1, 7, (n, n)), 0).astype(np.uint8)
    query = np.where(rng.random((n, n)) < 0.7, rng.integers(1, 7, (n, n)), 0).astype(np.uint8)
    shifts = np.array([(r, c) for r in range(-m, m + 1) for c in range(-m, m + 1)])
    np.testing.assert_allclose(
        _agreement(np.pad(_bits(ref), m), m, _bits(query), shifts, weight),
        [_agreement_by_brute_force(ref, query, tuple(s), weight) for s in shifts],
        atol=1e-9,
    )
    assert _agreement(np.pad(_bits(ref), m), m, _bits(query), np.zeros((0, 2), int), weight).shape == (0,)


@pytest.mark.parametrize("factor", [2, 3, 4, 8])
def test_coarse_planes_hold_each_groups_share_of_every_block(factor):
    from sbev.register import _channels

    rng = np.random.default_rng(factor)
    n, groups = 48, 7  # seven groups of an 8x8 block's counts (0..64): the widest fields there are
    ids = np.where(rng.random((n, n)) < 0.6, rng.integers(1, groups + 1, (n, n)), 0).astype(np.uint8)
    ids[:factor, :factor] = 3  # a block all of one group: its share is 1
    planes = _channels(ids, groups, factor)
    s = n // factor
    blocks = ids.reshape(s, factor, s, factor).transpose(0, 2, 1, 3).reshape(s, s, -1)
    expected = np.stack([(blocks == g).mean(axis=2) for g in range(1, groups + 1)]).astype(np.float32)
    np.testing.assert_array_equal(planes, expected)
    assert planes.flags["C_CONTIGUOUS"] and planes[2, 0, 0] == 1.0


def test_a_parabola_through_three_samples_finds_its_peak_within_half_a_step():
    from sbev.register import _vertex

    def f(x):
        return -((x - 0.3) ** 2)

    assert _vertex(f(-1.0), f(0.0), f(1.0)) == pytest.approx(0.3)
    assert _vertex(f(-1.0) - 9, f(0.0), f(1.0) + 9) == 0.5  # a peak past the next sample: held at half a step
    assert _vertex(1.0, 0.0, 1.0) == 0.0 and _vertex(1.0, 1.0, 1.0) == 0.0  # no peak


def test_the_along_pass_counts_alike_on_the_kept_border_and_on_a_wider_one():
    reg = Registrar(street(3)[None], SPEC, NAMES, RegisterConfig())
    query = reg._along_bits[seen_from(street(3), np.array([1.0, 0.5, 0.02]))]
    kept, border = reg._along_reference(0, 4)
    assert border > 4 and reg._along_reference(0, 4)[0] is kept  # padded once, then kept
    wider, wide = reg._along_reference(0, border + 5)  # past the kept border: padded anew
    assert wide == border + 5
    shifts = np.array([(r, 1) for r in range(-6, 7)])
    np.testing.assert_array_equal(_agreement_of(kept, border, query, shifts), _agreement_of(wider, wide, query, shifts))


def _agreement_of(reference: np.ndarray, border: int, query: np.ndarray, shifts: np.ndarray) -> np.ndarray:
    from sbev.register import _agreement

    return _agreement(reference, border, query, shifts, RegisterConfig().mismatch_weight)


def test_relocalization_weighs_the_classes_that_say_where_along_the_road_one_stands():
    # two keyframes 12 m apart see the same straight road. The one the query was seen from saw its
    # posts but none of its buildings; the other saw the buildings, and posts elsewhere. Over all
    # classes the other agrees more (the buildings' 72 cells against the posts' 36); the posts,
    # one of along_classes, say which one the query stands beside
    ids = {n: i for i, n in enumerate(NAMES)}
    n = SPEC.size_px
    road = np.zeros((n, n), np.uint8)
    road[:, 54:74] = ids["road"]
    road[:, 48:54] = road[:, 74:80] = ids["sidewalk"]

    def with_posts(a: np.ndarray, first_row: int) -> np.ndarray:
        a = a.copy()
        for r in range(first_row, n - 2, 15):
            a[r : r + 2, 46:48] = ids["pole"]
        return a

    buildings = road.copy()
    buildings[30:36, 20:26] = buildings[80:86, 100:106] = ids["building"]
    query = with_posts(buildings, 5)
    beside, elsewhere = with_posts(road, 5), with_posts(buildings, 12)
    poses_map = np.array([[10.0, 3.0, 0.2], [10.0 + 12.0 * np.cos(0.2), 3.0 + 12.0 * np.sin(0.2), 0.2]])
    rasters = np.stack([beside, elsewhere])

    def relocalized(weight: float) -> np.ndarray:
        # the along weight alone: landmarks (the posts) would break this tie too
        conf = KeyframeConfig(relocalize_along_weight=weight, relocalize_landmark_tie=0.0, max_distance_m=3.0)
        return KeyframeRefiner(rasters, poses_map, SPEC, NAMES, conf, relocalize_deg=4.0).relocalize(
            query, np.arange(2)
        )[0]

    assert np.hypot(*(relocalized(0.0)[:2] - poses_map[1, :2])) < 0.5  # all classes alike: the buildings win
    pose = relocalized(KeyframeConfig().relocalize_along_weight)
    assert np.hypot(*(pose[:2] - poses_map[0, :2])) < 0.5
    refiner = KeyframeRefiner(rasters, poses_map, SPEC, NAMES, KeyframeConfig())
    along = [refiner._registrar.along_agreement(query, k, np.zeros(3)) for k in range(2)]
    assert along == [36.0, 0.0]  # the posts: 9 of them agree, 2 x 2 cells each; elsewhere none meet


def test_a_landmark_breaks_a_near_tie_between_stretches_that_repeat():
    # two keyframes 12 m apart on a road that repeats (dashes, posts): the one the query was seen
    # from saw the bush the query sees; the other, 12 m on, filled a patch of terrain the query
    # filled too and that one missed, and wins the total by a fraction of a percent. Within
    # relocalize_landmark_tie of the best, the bush decides; beyond it, the total stands
    ids = {n: i for i, n in enumerate(NAMES)}
    base = highway(0)
    base[:24] = 0  # far off: neither keyframe saw it
    bush = np.zeros_like(base, bool)
    bush[60:64, 20:24] = True

    def patch(cols: int) -> np.ndarray:
        m = np.zeros_like(base, bool)
        m[14:24, :cols] = True
        return m

    def scene(with_bush: bool, patch_cells: np.ndarray | None) -> np.ndarray:
        a = base.copy()
        if with_bush:
            a[bush] = ids["vegetation"]
        if patch_cells is not None:
            a[patch_cells] = ids["terrain"]
        return a

    poses_map = np.array([[10.0, 3.0, 0.2], [10.0 + 12.0 * np.cos(0.2), 3.0 + 12.0 * np.sin(0.2), 0.2]])

    def relocalized(
        tie: float, patch_cols: int, min_m: float = 4.0, across_m: float = 1.0, poses_map: np.ndarray = poses_map
    ) -> np.ndarray:
        query = scene(True, patch(patch_cols))
        rasters = np.stack([scene(True, None), scene(False, patch(patch_cols))])
        conf = KeyframeConfig(
            relocalize_landmark_tie=tie,
            relocalize_landmark_min_m=min_m,
            relocalize_landmark_max_across_m=across_m,
            max_distance_m=3.0,
        )
        return KeyframeRefiner(rasters, poses_map, SPEC, NAMES, conf, relocalize_deg=4.0).relocalize(
            query, np.arange(2)
        )[0]

    def at(pose: np.ndarray) -> int:
        return int(np.argmin(np.hypot(*(poses_map[:, :2] - pose[:2]).T)))

    assert at(relocalized(0.0, 4)) == 1  # off: the best total, 12 m off
    assert at(relocalized(0.05, 4)) == 0  # 40 cells of terrain against 16 of bush: the bush breaks the tie
    assert at(relocalized(0.05, 128)) == 1  # 1280 cells, a tenth of the total: no longer a tie
    assert at(relocalized(0.05, 4, min_m=13.0)) == 1  # 12 m apart: neighbours, which the total settles
    # the bush's keyframe a lane (3.5 m) across: it would place the vehicle in the other lane, not
    # on another stretch of this one, and the total stands unless the guard is wider than a lane
    lane_aside = poses_map.copy()
    lane_aside[0, :2] += 3.5 * np.array([-np.sin(0.2), np.cos(0.2)])
    assert at(relocalized(0.05, 4, poses_map=lane_aside)) == 1
    assert at(relocalized(0.05, 4, across_m=4.0, poses_map=lane_aside)) == 0
    with pytest.raises(BevError, match="landmark_classes.*kerbstone"):
        KeyframeRefiner(
            base[None],
            poses_map[:1],
            SPEC,
            NAMES,
            KeyframeConfig(relocalize_landmark_tie=0.05, landmark_classes=("kerbstone",)),
        )


def test_landmarks_count_beyond_what_chance_gives():
    # two keyframes 12 m apart on a road that repeats. The query sees two bushes. The one it was
    # seen from saw them too, and missed a patch of terrain the query filled. The other, 12 m on,
    # took the terrain on both sides for vegetation (a segmenter in rain): it agrees with both
    # bushes as well, as it would with any bush anywhere, and wins the total by the patch
    ids = {n: i for i, n in enumerate(NAMES)}
    base = highway(0)
    bushes = [(60, 20), (90, 110)]
    query = base.copy()
    for r, c in bushes:
        query[r : r + 2, c : c + 2] = ids["vegetation"]
    seen = query.copy()
    seen[14:24, :4] = 0  # the patch it missed
    strewn = base.copy()
    strewn[:, :30] = strewn[:, 98:] = ids["vegetation"]
    rasters = np.stack([seen, strewn])
    poses_map = np.array([[10.0, 3.0, 0.2], [10.0 + 12.0 * np.cos(0.2), 3.0 + 12.0 * np.sin(0.2), 0.2]])
    reg = Registrar(rasters, SPEC, NAMES, RegisterConfig())
    bits = reg.bits_of(("vegetation",))
    # by chance: the query's 8 bush cells on cells the keyframe fills, times the keyframe's
    # vegetation on cells the query fills, over the cells both fill
    filled_both = np.count_nonzero((strewn > 0) & (query > 0))
    assert reg.agreement_of(bits, query, 1, np.zeros(3)) == 8
    assert reg.chance_agreement(bits, query, 1, np.zeros(3)) == pytest.approx(8 * 2 * 30 * 128 / filled_both)
    assert reg.chance_agreement(bits, query, 0, np.zeros(3)) == pytest.approx(8 * 8 / np.count_nonzero(seen))
    assert reg.chance_agreement(bits, np.zeros_like(query), 0, np.zeros(3)) == 0.0  # nothing filled by both

    def relocalized(beyond_chance: bool) -> int:
        conf = KeyframeConfig(
            relocalize_landmark_tie=0.05, relocalize_landmark_beyond_chance=beyond_chance, max_distance_m=3.0
        )
        pose = KeyframeRefiner(rasters, poses_map, SPEC, NAMES, conf, relocalize_deg=4.0).relocalize(
            query, np.arange(2)
        )[0]
        return int(np.argmin(np.hypot(*(poses_map[:, :2] - pose[:2]).T)))

    assert relocalized(False) == 1  # 8 cells each: the total decides, 12 m off
    assert relocalized(True) == 0  # 8 against 8 less the 3.8 any query's bushes would find there


@pytest.mark.parametrize("aside_m", [3.0, 7.0])
def test_relocalization_reaches_a_vehicle_lanes_aside_of_the_keyframes(aside_m):
    # the map's vehicle drove one lane, the query's the next (3 m across) or the one after (7 m):
    # beyond the near step's window across a keyframe (0.5 m here, run after relocalizing too),
    # within relocalize_y_m's
    near = RegisterConfig(search_x_m=1.5, search_y_m=0.5, search_deg=1.5)
    ref = street(11)
    along = np.array([[3.0 * k, 0.0, 0.0] for k in range(3)])
    rasters = np.stack([seen_from(ref, p) for p in along])
    poses_map = np.array([se2_compose(np.array([-5.0, 1.0, -0.3]), p) for p in along])
    truth_rel = np.array([3.4, aside_m, np.deg2rad(1.0)])  # in keyframe 0's frame
    truth = se2_compose(poses_map[0], truth_rel)
    query = seen_from(ref, truth_rel)

    def error_m(conf: KeyframeConfig) -> float:
        pose = KeyframeRefiner(rasters, poses_map, SPEC, NAMES, conf, relocalize_deg=4.0).relocalize(
            query, np.arange(3)
        )[0]
        return float(np.hypot(*(pose[:2] - truth[:2])))

    assert KeyframeConfig().relocalize_y_m >= 7.0
    assert error_m(KeyframeConfig(search=near)) < 0.3
    assert error_m(KeyframeConfig(search=near, relocalize_y_m=aside_m - 2.0)) > 0.5


def test_tracking_takes_the_keyframes_beside_a_vehicle_lanes_aside_but_none_far_along():
    # keyframes every 2 m along one lane; a vehicle two lanes over (7 m across) has none within
    # max_distance_m, but those beside it are still the map's view of where it stands
    poses_map = np.array([[2.0 * k, 0.0, 0.0] for k in range(10)])
    rasters = np.stack([street(k) for k in range(10)])
    refiner = KeyframeRefiner(rasters, poses_map, SPEC, NAMES, KeyframeConfig())
    assert list(refiner.near(np.array([8.3, 7.0, 0.0]))) == [4, 5]
    assert list(refiner.near(np.array([8.3, -7.5, 0.05]))) == [4, 5]
    assert not len(refiner.near(np.array([25.0, 0.0, 0.0])))  # 7 m past the last keyframe, along the road
    assert not len(refiner.near(np.array([8.3, 9.0, 0.0])))  # beyond beside_m across
    assert not len(refiner.near(np.array([np.nan, 0.0, 0.0])))  # no guess (a robot's lost frame)
    off = KeyframeRefiner(rasters, poses_map, SPEC, NAMES, KeyframeConfig(beside_m=(0.0, 0.0)))
    assert not len(off.near(np.array([8.3, 7.0, 0.0])))


def test_relocalization_reaches_a_vehicle_half_way_across_a_gap_between_keyframes():
    # keyframes 3 m apart where the build held the frame between them out: the query, half-way,
    # stands 1.5 m from both, beyond the near step's 1 m. A stretch 40 m on that repeats it (the
    # query's own view but for its farthest row) was within reach and won; reaching half-way plus
    # 0.3 m (up to prior_search_x_m), the query's own stretch wins
    base = highway(0)
    truth_rel = np.array([1.5, 0.0, 0.0])  # in keyframe 0's frame
    query = seen_from(base, truth_rel)
    alias = query.copy()
    alias[:2] = 0
    start = np.array([2.0, 1.0, 0.3])
    poses_map = np.array([se2_compose(start, np.array([x, 0.0, 0.0])) for x in (0.0, 3.0, 40.0)])
    rasters = np.stack([base, seen_from(base, np.array([3.0, 0.0, 0.0])), alias])
    truth = se2_compose(start, truth_rel)
    near = RegisterConfig(search_x_m=1.0, search_y_m=0.5, search_deg=1.5)

    def error_m(margin_m: float | None) -> float:
        conf = KeyframeConfig(
            search=near,
            prior_search_x_m=2.0,
            relocalize_gap_margin_m=margin_m,
            relocalize_landmark_tie=0.0,
            max_distance_m=3.0,
        )
        refiner = KeyframeRefiner(rasters, poses_map, SPEC, NAMES, conf, relocalize_deg=4.0)
        assert [w[0] for w in refiner.relocalize_windows(np.arange(3))] == (
            [1.0] * 3 if margin_m is None else [2.0] * 3
        )
        return float(np.hypot(*(refiner.relocalize(query, np.arange(3))[0][:2] - truth[:2])))

    assert error_m(None) > 30.0  # the near step's window everywhere: the stretch 40 m on
    assert error_m(0.3) < 0.2
    assert KeyframeConfig().relocalize_gap_margin_m == 0.3


def test_disagreement_is_the_share_of_cells_both_fill_whose_groups_differ():
    ids = {n: i for i, n in enumerate(NAMES)}
    ref = street(3)
    query = ref.copy()
    query[:40] = np.where(query[:40] == ids["road"], ids["terrain"], query[:40])  # fog: road read as terrain
    query[100:] = 0  # and nothing seen up close
    both = np.count_nonzero(ref[:100])
    relabelled = np.count_nonzero(ref[:40] == ids["road"])
    reg = Registrar(ref[None], SPEC, NAMES, RegisterConfig())
    assert reg.disagreement(query, 0, np.zeros(3)) == pytest.approx(relabelled / both)
    assert reg.disagreement(ref, 0, np.zeros(3)) == 0.0
    assert reg.disagreement(np.zeros_like(ref), 0, np.zeros(3)) == 0.0  # nothing filled by both
    # a query seen from 1 m aside agrees with the reference where it is moved to, not where it lies
    aside = np.array([0.0, 1.0, 0.0])
    moved = seen_from(ref, aside)
    assert reg.disagreement(moved, 0, aside) < 0.02 < 0.1 < reg.disagreement(moved, 0, np.zeros(3))


def test_relocalization_runs_again_with_the_robust_weight_only_where_its_pose_disagrees(monkeypatch):
    ref = street(11)
    poses_map = np.array([[0.0, 0.0, 0.0], [3.0, 0.0, 0.0]])
    rasters = np.stack([ref, seen_from(ref, poses_map[1])])
    query = seen_from(ref, np.array([1.0, 0.2, 0.0]))
    conf = KeyframeConfig(relocalize_mismatch_weight=0.5, relocalize_disagreement=0.25)
    refiner = KeyframeRefiner(rasters, poses_map, SPEC, NAMES, conf, relocalize_deg=4.0)
    weights, real = [], refiner._relocalize

    def spy(raster, ids, registrar):
        weights.append(registrar.conf.mismatch_weight)
        pose, score = real(raster, ids, registrar)
        return pose + (0.0, 0.0, 0.01 * len(weights)), score  # tell the passes apart

    monkeypatch.setattr(refiner, "_relocalize", spy)
    for share, passes in ((0.2, [1.0]), (0.3, [1.0, 0.5])):
        weights.clear()
        monkeypatch.setattr(refiner, "disagreement", lambda raster, pose, share=share: share)
        pose, score = refiner.relocalize(query, np.arange(2))
        assert weights == passes and np.isfinite(score)
        assert pose[2] == pytest.approx(0.01 * len(passes), abs=0.005)  # the last pass's pose is taken
        assert np.hypot(pose[0] - 1.0, pose[1] - 0.2) < 0.3
    # without a weight of its own, or with relocalize_disagreement 1, there is no second pass
    for off in (KeyframeConfig(relocalize_mismatch_weight=1.0), KeyframeConfig(relocalize_disagreement=1.0)):
        assert KeyframeRefiner(rasters, poses_map, SPEC, NAMES, off)._robust is None
