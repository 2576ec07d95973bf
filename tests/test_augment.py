"""The segmenter's image augmentation and its input normalisation."""

import numpy as np
import pytest

torch = pytest.importorskip("torch")

from models.augment import photometric  # noqa: E402
from models.config import PhotometricConf  # noqa: E402
from models.nets import SegNet  # noqa: E402

# every random change off, so one effect at a time can be switched on
PLAIN = PhotometricConf(
    gamma=(1.0, 1.0),
    contrast=(1.0, 1.0),
    channel_gain=(1.0, 1.0),
    exposure=(1.0, 1.0),
    low_light_p=0.0,
    haze_p=0.0,
    blur_p=0.0,
    noise_sigma=0.0,
    surface_p=0.0,
    shade_p=0.0,
)


def grey(value: int, h: int = 60, w: int = 200) -> np.ndarray:
    return np.full((h, w, 3), value, np.uint8)


def test_plain_settings_leave_the_image_alone():
    img = np.random.default_rng(0).integers(0, 256, (40, 90, 3), dtype=np.uint8)
    out = photometric(img, np.random.default_rng(1), PLAIN)
    assert np.abs(out.astype(int) - img).max() <= 1


def test_low_light_is_dim_and_brightest_at_the_bottom_centre():
    conf = PLAIN.model_copy(update={"low_light_p": 1.0, "low_light_gain": (0.1, 0.1), "beam_gain": (0.5, 0.5)})
    out = photometric(grey(200), np.random.default_rng(2), conf).astype(float)
    top_corner, bottom_centre = out[:5, :10].mean(), out[-5:, 95:105].mean()
    assert top_corner == pytest.approx(20, abs=2)  # 200 * 0.1
    assert bottom_centre > 3 * top_corner


def test_haze_pulls_the_top_towards_a_pale_grey():
    conf = PLAIN.model_copy(update={"haze_p": 1.0, "haze": (0.8, 0.8), "haze_level": (0.8, 0.8)})
    out = photometric(grey(20), np.random.default_rng(3), conf).astype(float)
    assert out[0].mean() > 150 and out[-1].mean() < 80  # 0.2 * 20 + 0.8 * 204 at the top, less below


def test_white_balance_changes_channels_apart():
    conf = PLAIN.model_copy(update={"channel_gain": (0.6, 1.4)})
    out = photometric(grey(100), np.random.default_rng(4), conf).reshape(-1, 3).mean(axis=0)
    assert out.max() - out.min() > 5


def test_each_labelled_class_is_lit_on_its_own():
    labels = np.zeros((60, 200), np.uint8)
    labels[:, 100:] = 3
    conf = PLAIN.model_copy(update={"surface_p": 1.0, "surface_gain": (0.4, 1.8)})
    out = photometric(grey(100), np.random.default_rng(5), conf, labels).astype(float)
    left, right = out[:, :100].reshape(-1, 3), out[:, 100:].reshape(-1, 3)
    assert np.ptp(left, axis=0).max() <= 1 and np.ptp(right, axis=0).max() <= 1  # one gain per class
    assert np.abs(left.mean(axis=0) - right.mean(axis=0)).max() > 5
    untouched = photometric(grey(100), np.random.default_rng(5), conf).astype(float)  # no labels: no such change
    assert np.ptp(untouched) <= 1


def test_labels_change_nothing_while_the_lighting_is_off():
    labels = np.zeros((60, 200), np.uint8)
    labels[:, 100:] = 3
    img = np.random.default_rng(0).integers(0, 256, (60, 200, 3), dtype=np.uint8)
    off = PhotometricConf(surface_p=0.0, shade_p=0.0)  # a map built before these options trains as it did
    with_labels, without = np.random.default_rng(7), np.random.default_rng(7)
    assert np.array_equal(photometric(img, with_labels, off, labels), photometric(img, without, off))
    assert with_labels.random() == without.random()  # the same draws were taken


def test_shade_varies_smoothly_across_the_image():
    conf = PLAIN.model_copy(update={"shade_p": 1.0, "shade_gain": (0.35, 1.6)})
    out = photometric(grey(120), np.random.default_rng(6), conf).astype(float)[..., 0]
    assert np.ptp(out) > 20
    step = max(np.abs(np.diff(out, axis=1)).max(), np.abs(np.diff(out, axis=0)).max())
    assert step < np.ptp(out) / 5  # no edges: neighbours differ far less than the image's range


def test_input_norm_makes_the_segmenter_blind_to_exposure_and_tint():
    torch.manual_seed(0)
    x = torch.rand(1, 3, 48, 64)
    gain, offset = torch.tensor([0.2, 0.5, 1.7]).view(1, 3, 1, 1), torch.tensor([0.1, -0.3, 0.2]).view(1, 3, 1, 1)
    with torch.no_grad():
        normed = SegNet(5, width=4, input_norm=True).eval()
        moved_normed = (normed(x) - normed(x * gain + offset)).abs().max()
        plain = SegNet(5, width=4, input_norm=False).eval()
        moved_plain = (plain(x) - plain(x * gain + offset)).abs().max()
    assert moved_normed < 0.01 * moved_plain  # up to the norm's epsilon
