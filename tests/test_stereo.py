import numpy as np
import pytest

from sbev.bench import motorcycle_pair
from sbev.errors import StereoError
from sbev.stereo import StereoConfig, StereoMatcher, bad_pixel_rate, end_point_error
from tests.conftest import tiny_rig


def shifted_pair(disparity_px: int, h: int = 120, w: int = 320, seed: int = 0):
    """A fronto-parallel textured plane: the right image is the left shifted by the disparity."""
    rng = np.random.default_rng(seed)
    tex = rng.integers(0, 256, size=(h, w + disparity_px), dtype=np.uint8)
    tex = np.repeat(np.repeat(tex[::2, ::2], 2, axis=0), 2, axis=1)[:h, : w + disparity_px]
    left = tex[:, :w]  # left[x] == right[x - d]
    right = tex[:, disparity_px : disparity_px + w]
    return np.ascontiguousarray(left), np.ascontiguousarray(right)


@pytest.mark.parametrize("wls", [False, True])
def test_recovers_known_disparity(wls):
    left, right = shifted_pair(20)
    disp, valid = StereoMatcher(StereoConfig(wls=wls)).disparity(left, right)
    inner = valid[:, 80:-10]
    assert inner.mean() > 0.9
    assert np.median(disp[:, 80:-10][inner]) == pytest.approx(20.0, abs=0.3)


def test_image_scale_reports_full_resolution_disparity():
    left, right = shifted_pair(24, h=160, w=400)
    disp, valid = StereoMatcher(StereoConfig(image_scale=0.5, num_disparities=32)).disparity(left, right)
    assert disp.shape == left.shape
    assert np.median(disp[:, 100:-10][valid[:, 100:-10]]) == pytest.approx(24.0, abs=1.0)


def test_metric_depth_and_range_clip():
    rig = tiny_rig(width=320, height=120, fx=200.0)
    left, right = shifted_pair(20)
    result = StereoMatcher().depth(left, right, rig)
    expected = rig.fx_px * rig.baseline_m / 20.0  # 5.4 m
    assert np.median(result.depth_m[result.valid]) == pytest.approx(expected, rel=0.02)
    clipped = StereoMatcher(StereoConfig(max_depth_m=4.0)).depth(left, right, rig)
    assert clipped.valid.mean() < 0.05
    assert np.all(clipped.depth_m[~clipped.valid] == 0)


def test_bad_inputs():
    m = StereoMatcher()
    left, right = shifted_pair(10)
    with pytest.raises(StereoError, match="right image"):
        m.disparity(left, right[:, :-1])
    with pytest.raises(StereoError, match="uint8"):
        m.disparity(left.astype(np.float32), right.astype(np.float32))
    with pytest.raises(StereoError, match="too narrow"):
        m.disparity(left[:, :60], right[:, :60])


def test_metrics():
    gt = np.array([[1.0, 2.0, np.inf, 4.0]])
    est = np.array([[1.0, 5.0, 0.0, 0.0]])
    valid = np.array([[True, True, False, False]])
    assert bad_pixel_rate(est, valid, gt) == pytest.approx(2 / 3)  # one wrong, one missing, inf ignored
    assert bad_pixel_rate(est, valid, gt, missing_is_bad=False) == pytest.approx(1 / 2)  # one wrong of two
    assert end_point_error(est, valid, gt) == pytest.approx(1.5)


def test_default_beats_plain_sgbm_on_middlebury_motorcycle():
    left, right, gt = motorcycle_pair()
    d, v = StereoMatcher().disparity(left, right)
    p, pv = StereoMatcher(StereoConfig(wls=False)).disparity(left, right)
    ours, plain = bad_pixel_rate(d, v, gt), bad_pixel_rate(p, pv, gt)
    assert ours <= 0.20
    assert ours < plain


def test_the_wls_confidence_keeps_fewer_pixels_each_nearer_the_truth():
    left, right, gt = motorcycle_pair()
    d, v = StereoMatcher().disparity(left, right)
    c, cv = StereoMatcher(StereoConfig(wls_min_confidence=0.5)).disparity(left, right)
    assert 0.7 <= cv.mean() < v.mean()
    assert cv[~v].sum() == 0  # a subset: the same filtered disparities, fewer of them kept
    assert end_point_error(c, cv, gt) < 0.6 * end_point_error(d, v, gt)
    assert bad_pixel_rate(c, cv, gt, missing_is_bad=False) < 0.5 * bad_pixel_rate(d, v, gt, missing_is_bad=False)
