"""The dash period a map measures from its own S-BEVs (sbev.dashes), and the windows it sets."""

from __future__ import annotations

import numpy as np
import pytest

from sbev.bev import BevSpec
from sbev.dashes import dash_period
from sbev.labels import SBEV_CLASSES
from sbev.register import KeyframeConfig

SPEC = BevSpec(size_px=96, m_per_px=0.2)
ROAD, MARK, TERRAIN = (SBEV_CLASSES.id_of(n) for n in ("road", "lane_marking", "terrain"))


def curved_road_sbevs(
    period_m: float | None,
    radius_m: float = 120.0,
    length_m: float = 150.0,
    step_m: float = 2.0,
    noise: float = 0.0,
    seed: int = 0,
) -> tuple[np.ndarray, np.ndarray]:
    """S-BEVs (class ids) and map poses of a vehicle driving a left-hand arc of a two-lane road:
    solid edge lines and, with ``period_m``, a centre line dashed 3 m in every ``period_m``
    (None: solid too); ``noise`` of the cells relabelled at random."""
    rng = np.random.default_rng(seed)
    n, m = SPEC.size_px, SPEC.m_per_px
    rows, cols = np.mgrid[0:n, 0:n]
    x_veh, y_veh = (n - 0.5 - rows) * m, (n / 2 - 0.5 - cols) * m
    s_k = np.arange(0.0, length_m, step_m)
    phi = s_k / radius_m  # the arc's centre at (0, R): the vehicle at R (sin phi, 1 - cos phi)
    poses = np.stack([radius_m * np.sin(phi), radius_m * (1 - np.cos(phi)), phi], axis=1)
    rasters = np.zeros((len(s_k), n, n), np.uint8)
    for k, (px, py, th) in enumerate(poses):
        gx = px + np.cos(th) * x_veh - np.sin(th) * y_veh
        gy = py + np.sin(th) * x_veh + np.cos(th) * y_veh
        d = radius_m - np.hypot(gx, gy - radius_m)  # left of the vehicle's lane centre line
        s = radius_m * np.arctan2(gx, radius_m - gy)
        ids = np.where(np.abs(d - 1.7) < 5.0, ROAD, TERRAIN).astype(np.uint8)
        ids[(np.abs(d + 1.7) < 0.1) | (np.abs(d - 5.1) < 0.1)] = MARK
        centre = np.abs(d - 1.7) < 0.1
        ids[centre & ((np.mod(s, period_m) < 3.0) if period_m else True)] = MARK
        ids[x_veh > 20.0] = 0  # nothing seen beyond 20 m
        flip = rng.random(ids.shape) < noise
        ids[flip] = rng.choice([ROAD, MARK, TERRAIN], int(flip.sum()))
        rasters[k] = ids
    return rasters, poses


@pytest.mark.parametrize("period_m", [6.0, 9.0, 12.0])
def test_the_dash_period_is_measured_along_a_curved_road(period_m):
    rasters, poses = curved_road_sbevs(period_m, noise=0.03)
    found = dash_period(rasters, poses, SPEC, MARK)
    assert found is not None and found.period_m == pytest.approx(period_m, abs=0.15)


def test_solid_lines_alone_claim_no_period():
    rasters, poses = curved_road_sbevs(None, noise=0.05)
    assert dash_period(rasters, poses, SPEC, MARK) is None
    assert dash_period(rasters[:0], poses[:0], SPEC, MARK) is None


def test_two_drives_are_two_paths():
    """A second drive's poses after the first's are not one road: the jump between them would
    otherwise shift every later dash's arc length."""
    a, pa = curved_road_sbevs(9.0)
    b, pb = curved_road_sbevs(9.0, radius_m=200.0)
    pb = pb + np.array([500.0, -300.0, 0.0])
    found = dash_period(np.concatenate([a, b]), np.concatenate([pa, pb]), SPEC, MARK)
    assert found is not None and found.period_m == pytest.approx(9.0, abs=0.15)


def test_the_windows_widen_to_a_quarter_period_never_narrow():
    conf = KeyframeConfig()
    assert conf.widened_for_dashes(5.9) is conf  # a town's 6 m: already P / 4 (1.5 m), unchanged
    assert conf.widened_for_dashes(3.0) is conf  # tighter dashes never narrow the given windows
    highway = conf.widened_for_dashes(11.8)  # painted to the half metre: 12 m
    assert highway.prior_search_x_m == 3.0 and highway.search.along_window_m == 3.0
    assert highway.search.search_x_m == conf.search.search_x_m  # the near step's own window stays
    assert conf.widened_for_dashes(40.0).prior_search_x_m == conf.relocalize_y_m  # the DFT's reach
    wide = KeyframeConfig(prior_search_x_m=3.4).widened_for_dashes(12.0)
    assert wide.prior_search_x_m == 3.4 and wide.search.along_window_m == 3.0


def test_the_build_widens_its_windows_to_the_dashes_it_measures():
    from models.build import _windows_from_dashes
    from models.config import resolve

    conf = resolve("tiny", {"bev": {"size_px": SPEC.size_px, "m_per_px": SPEC.m_per_px}})
    highway, metrics = _windows_from_dashes(conf, *curved_road_sbevs(12.0))
    assert metrics["dash_period_m"] == pytest.approx(12.0, abs=0.15)
    keyframes = highway.fine_pose.keyframes
    assert keyframes.prior_search_x_m == 3.0 and keyframes.search.along_window_m == 3.0
    assert highway.model_dump(exclude={"fine_pose"}) == conf.model_dump(exclude={"fine_pose"})
    town, metrics = _windows_from_dashes(conf, *curved_road_sbevs(6.0))
    assert town == conf and metrics["dash_period_m"] == pytest.approx(6.0, abs=0.15)
    assert _windows_from_dashes(conf, *curved_road_sbevs(None)) == (conf, {"dash_period_m": None})
    off = resolve("tiny", {"bev": conf.bev.model_dump(), "fine_pose": {"keyframes": {"windows_from_dashes": False}}})
    assert _windows_from_dashes(off, *curved_road_sbevs(12.0)) == (off, {})
