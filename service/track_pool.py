"""Tracking steps (``sbev.tracking.track_step``) and session-less localizations in worker
processes, each with its own copy of the map's localizer.

Registration is numpy between many small calls, each taking the GIL back: two threads registering
at once reach about 1.5 times one thread's rate, and under 16 sessions the threaded server answered
fewer S-BEV frames/s than one thread alone registers (docs/experiments.md's service section). Processes do
not share a GIL. A step is a pure function of the map, the filter's bytes and the frame's inputs,
so it crosses the process boundary as bytes and small arrays; sessions, their store and the wire
stay in the server process.
"""

from __future__ import annotations

import multiprocessing
import os
import signal
import threading
import time
from collections import OrderedDict
from concurrent.futures import ProcessPoolExecutor
from concurrent.futures.process import BrokenProcessPool
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from sbev.bundle import load_bundle
from sbev.filter import LocalizationFilter
from sbev.localizer import Localizer, LocalizerOptions, Measurement
from sbev.tracking import StepResult, TrackConfig, track_step
from service.errors import Unavailable
from service.threads import configure_threads

_LOCALIZERS_KEPT = 2  # per worker: the active map version and the one before (frames in flight)
_PARENT_POLL_S = 1.0


@dataclass(frozen=True)
class MapRecipe:
    """How a worker opens a map version as the server did: the version's folder and the overrides."""

    root: Path
    version: int
    options: LocalizerOptions


@dataclass(frozen=True)
class StepInputs:
    """One frame's inputs to ``track_step``; ``raster`` None for a frame without an S-BEV."""

    t_s: float
    speed_mps: float
    yaw_rate_radps: float
    raster: np.ndarray | None
    gnss_xy_m: np.ndarray | None
    gnss_sigma_m: float | None


def step_bytes(
    localizer: Localizer, conf: TrackConfig, filter_bytes: bytes, inputs: StepInputs
) -> tuple[StepResult, bytes]:
    """``track_step`` on a filter given and returned as bytes (the form a session stores it in)."""
    filt = LocalizationFilter.from_bytes(filter_bytes)
    step = track_step(
        localizer,
        filt,
        conf,
        inputs.t_s,
        inputs.speed_mps,
        inputs.yaw_rate_radps,
        raster=inputs.raster,
        gnss_xy_m=inputs.gnss_xy_m,
        gnss_sigma_m=inputs.gnss_sigma_m,
    )
    return step, filt.to_bytes()


# -- in the worker processes ----------------------------------------------------------------------
_localizers: OrderedDict[tuple[str, int], Localizer] = OrderedDict()


def _init_worker(parent_pid: int) -> None:
    # the server process owns shutdown: a terminal's Ctrl-C reaches the whole process group, and a
    # worker that died of it would break the pool under the frames still draining
    signal.signal(signal.SIGINT, signal.SIG_IGN)
    configure_threads()
    threading.Thread(target=_exit_with, args=(parent_pid,), daemon=True, name="sbev-parent-watch").start()


def _exit_with(parent_pid: int) -> None:
    """A server killed outright (SIGKILL, out of memory) cannot shut its pool down, and an idle
    worker would wait on the pool's queue for ever: it goes when its parent has."""
    while os.getppid() == parent_pid:
        time.sleep(_PARENT_POLL_S)
    os._exit(0)


def _localizer(recipe: MapRecipe) -> Localizer:
    key = (str(recipe.root), recipe.version)
    got = _localizers.get(key)
    if got is None:
        got = Localizer(load_bundle(recipe.root), intra_op_threads=1, options=recipe.options)
        _localizers[key] = got
        while len(_localizers) > _LOCALIZERS_KEPT:
            _localizers.popitem(last=False)
    _localizers.move_to_end(key)
    return got


def _warm(recipe: MapRecipe) -> int:
    _localizer(recipe)
    return multiprocessing.current_process().pid or 0


def _step(recipe: MapRecipe, conf: TrackConfig, filter_bytes: bytes, inputs: StepInputs) -> tuple[StepResult, bytes]:
    return step_bytes(_localizer(recipe), conf, filter_bytes, inputs)


def _localize(recipe: MapRecipe, raster: np.ndarray, vote_k: int) -> Measurement:
    return _localizer(recipe).localize(raster, vote_k)


# -- in the server process ------------------------------------------------------------------------
class TrackPool:
    """``processes`` spawned workers (never forked: the server runs gRPC and uvicorn threads). A
    worker that dies (out of memory, killed) fails the frames it held with ``Unavailable`` and
    the pool is started anew for the next ones."""

    def __init__(self, processes: int):
        if processes < 1:
            raise ValueError("a track pool needs at least one process")
        self.processes = processes
        self._ctx = multiprocessing.get_context("spawn")
        self._lock = threading.Lock()
        self._executor = self._start()

    def _start(self) -> ProcessPoolExecutor:
        return ProcessPoolExecutor(
            self.processes, mp_context=self._ctx, initializer=_init_worker, initargs=(os.getpid(),)
        )

    def warm(self, recipe: MapRecipe) -> set[int]:
        """Start the workers and open the map in them (each worker otherwise opens it on its first
        frame); the pids that answered."""
        return set(self._call(_warm, recipe, times=self.processes))

    def step(
        self, recipe: MapRecipe, conf: TrackConfig, filter_bytes: bytes, inputs: StepInputs
    ) -> tuple[StepResult, bytes]:
        return self._call(_step, recipe, conf, filter_bytes, inputs)[0]

    def localize(self, recipe: MapRecipe, raster: np.ndarray, vote_k: int) -> Measurement:
        """``Localizer.localize`` (no session, no prior: the node step) in a worker."""
        return self._call(_localize, recipe, raster, vote_k)[0]

    def _call(self, fn, *args, times: int = 1) -> list:
        executor = self._executor
        try:
            futures = [executor.submit(fn, *args) for _ in range(times)]
            return [f.result() for f in futures]
        except BrokenProcessPool:
            with self._lock:
                if self._executor is executor:  # the first thread to see it restarts the pool
                    executor.shutdown(wait=False, cancel_futures=True)
                    self._executor = self._start()
            raise Unavailable("a tracking worker process died; the frame was not applied, send it again") from None

    def close(self) -> None:
        self._executor.shutdown(wait=True, cancel_futures=True)
