"""Tracking steps in worker processes (service.track_pool) against the same steps in this process."""

from __future__ import annotations

import os
import pickle
import signal
import time
from multiprocessing.context import SpawnProcess

import numpy as np
import pytest

from sbev.bundle import load_bundle
from sbev.datasets import open_drive
from sbev.errors import BevError
from sbev.filter import LocalizationFilter
from sbev.localizer import Localizer, LocalizerOptions
from sbev.tracking import TrackConfig
from service.errors import Unavailable
from service.track_pool import MapRecipe, StepInputs, TrackPool, step_bytes


def _inputs(drive, sbevs: np.ndarray, n: int) -> list[StepInputs]:
    speed, yaw, fixes = drive.sensor_rows()
    out = []
    for i in range(n):
        xy, sigma = fixes.get(i, (None, None))
        out.append(StepInputs(float(drive.timestamps_s[i]), float(speed[i]), float(yaw[i]), sbevs[i], xy, sigma))
    return out


@pytest.fixture(scope="module")
def pool():
    p = TrackPool(1)
    yield p
    p.close()


def test_pool_steps_equal_in_process_steps(tiny_bundle, tiny_drive, tiny_sbevs, pool):
    recipe = MapRecipe(tiny_bundle, 1, LocalizerOptions())
    localizer = Localizer(load_bundle(tiny_bundle))
    conf = TrackConfig()
    here = there = LocalizationFilter().to_bytes()
    steps = 0
    for inputs in _inputs(open_drive(tiny_drive), tiny_sbevs, 12):
        a, here = step_bytes(localizer, conf, here, inputs)
        b, there = pool.step(recipe, conf, there, inputs)
        assert there == here  # the filter's whole state, bit for bit
        assert (a.measurement is None) == (b.measurement is None) and a.accepted == b.accepted
        if a.measurement is not None:
            steps += 1
            assert a.measurement.node == b.measurement.node
            np.testing.assert_array_equal(a.measurement.pose_map, b.measurement.pose_map)
    assert steps > 0, "no frame was measured: the comparison says nothing"
    assert LocalizationFilter.from_bytes(there).initialised


def test_pool_localize_equals_in_process(tiny_bundle, tiny_sbevs, pool):
    recipe = MapRecipe(tiny_bundle, 1, LocalizerOptions())
    localizer = Localizer(load_bundle(tiny_bundle))
    for raster in tiny_sbevs[10:30:10]:
        a, b = localizer.localize(raster, 5), pool.localize(recipe, raster, 5)
        assert a.node == b.node and a.candidates == b.candidates
        np.testing.assert_array_equal(a.pose_map, b.pose_map)


def test_a_worker_error_arrives_as_the_core_error(tiny_bundle, pool):
    recipe = MapRecipe(tiny_bundle, 1, LocalizerOptions())
    bad = StepInputs(0.1, 1.0, 0.0, np.zeros((7, 7), np.uint8), None, None)
    with pytest.raises(BevError, match="uint8 raster"):
        pool.step(recipe, TrackConfig(), LocalizationFilter().to_bytes(), bad)


def test_a_dead_worker_fails_its_frame_and_a_new_one_takes_its_place(tiny_bundle, tiny_drive, tiny_sbevs):
    recipe = MapRecipe(tiny_bundle, 1, LocalizerOptions())
    first = _inputs(open_drive(tiny_drive), tiny_sbevs, 1)[0]
    p = TrackPool(1)
    try:
        (pid,) = p.warm(recipe)
        os.kill(pid, signal.SIGKILL)
        time.sleep(0.5)
        with pytest.raises(Unavailable, match="worker process died"):
            p.step(recipe, TrackConfig(), LocalizationFilter().to_bytes(), first)
        step, state = p.step(recipe, TrackConfig(), LocalizationFilter().to_bytes(), first)  # a new worker
        assert p.warm(recipe) != {pid}
        assert LocalizationFilter.from_bytes(state).t_s == first.t_s
    finally:
        p.close()


def test_a_worker_os_error_is_the_frame_s_not_a_dead_worker(tiny_bundle, pool):
    """An OSError raised by the work itself (a map folder gone, say) arrives as that error, and the
    worker that raised it stays: only a broken pipe means a dead worker."""
    recipe = MapRecipe(tiny_bundle, 1, LocalizerOptions())
    before = pool.warm(recipe)
    with pytest.raises(FileNotFoundError):
        pool._call(os.stat, "/nonexistent/sbev-map")
    assert pool.warm(recipe) == before


def test_an_argument_that_does_not_pickle_leaves_the_worker_answering(tiny_bundle, tiny_drive, tiny_sbevs, pool):
    recipe = MapRecipe(tiny_bundle, 1, LocalizerOptions())
    before = pool.warm(recipe)
    with pytest.raises((TypeError, AttributeError, pickle.PicklingError)):
        pool._call(os.stat, lambda: None)
    first = _inputs(open_drive(tiny_drive), tiny_sbevs, 1)[0]
    step, state = pool.step(recipe, TrackConfig(), LocalizationFilter().to_bytes(), first)
    assert LocalizationFilter.from_bytes(state).t_s == first.t_s
    assert pool.warm(recipe) == before


def test_a_worker_that_cannot_start_again_fails_frames_until_it_can(tiny_bundle, tiny_drive, tiny_sbevs, monkeypatch):
    """Out of memory when a dead worker is replaced: its frames get 503 (never a 500, never a hang),
    and the first frame after a start succeeds again is answered."""
    recipe = MapRecipe(tiny_bundle, 1, LocalizerOptions())
    first = _inputs(open_drive(tiny_drive), tiny_sbevs, 1)[0]
    empty = LocalizationFilter().to_bytes()
    p = TrackPool(1)
    try:
        (pid,) = p.warm(recipe)
        os.kill(pid, signal.SIGKILL)
        time.sleep(0.5)
        real = SpawnProcess.start

        def refuse(self):
            raise OSError("no memory for a new process")

        monkeypatch.setattr(SpawnProcess, "start", refuse)
        with pytest.raises(Unavailable, match="worker process died"):
            p.step(recipe, TrackConfig(), empty, first)
        with pytest.raises(Unavailable, match="could be started.*no memory"):
            p.step(recipe, TrackConfig(), empty, first)
        monkeypatch.setattr(SpawnProcess, "start", real)
        step, state = p.step(recipe, TrackConfig(), empty, first)
        assert LocalizationFilter.from_bytes(state).t_s == first.t_s
    finally:
        p.close()
