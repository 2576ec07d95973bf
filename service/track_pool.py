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

import logging
import multiprocessing
import os
import queue
import signal
import threading
import time
from collections import OrderedDict
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from sbev.bundle import load_bundle
from sbev.filter import LocalizationFilter
from sbev.localizer import Localizer, LocalizerOptions, Measurement
from sbev.tracking import StepResult, TrackConfig, track_step
from service.errors import Unavailable
from service.threads import configure_threads

log = logging.getLogger("sbev.track_pool")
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
def _serve(conn, parent_pid: int) -> None:
    """A worker's loop: (function, arguments) in, (ok, result or exception) out, over its own pipe."""
    _init_worker(parent_pid)
    while True:
        try:
            fn, args = conn.recv()
        except (EOFError, OSError):  # the server closed its end, or died
            return
        try:
            reply = (True, fn(*args))
        except Exception as exc:  # the caller re-raises it: a core error stays a core error
            reply = (False, exc)
        try:
            conn.send(reply)
        except (EOFError, OSError):
            return
        except Exception as exc:  # an exception or result that does not pickle
            conn.send((False, RuntimeError(f"a tracking worker's answer did not pickle: {exc}")))


class _WorkerGone(Exception):
    """The worker's pipe broke: the process died (out of memory, killed)."""


class _Worker:
    """One spawned worker process and the server's end of its pipe; one thread uses it at a time."""

    def __init__(self, ctx):
        self._ctx = ctx
        self.start()

    def start(self) -> None:
        """A new process behind this handle; the old one, if any, stopped first by the caller."""
        here, there = self._ctx.Pipe(duplex=True)
        process = self._ctx.Process(target=_serve, args=(there, os.getpid()), daemon=True, name="sbev-track")
        try:
            process.start()
        except BaseException:
            here.close()
            raise
        finally:
            there.close()  # only the worker holds that end: its death reads as EOF here
        self.process, self.conn = process, here

    def call(self, fn, args: tuple):
        """``fn(*args)`` there; its exception raised here as it was; ``_WorkerGone`` if it died."""
        try:
            self.conn.send((fn, args))  # pickled whole before a byte goes: what does not pickle sends nothing
        except (EOFError, OSError):
            raise _WorkerGone from None
        try:
            ok, value = self.conn.recv()
        except (EOFError, OSError):
            raise _WorkerGone from None
        except BaseException:  # cut off mid-answer: the rest of it would answer the next frame, so
            self.stop(timeout_s=0.0)  # this process goes; the pool starts another before the next call
            raise
        if not ok:
            raise value
        return value

    def restart(self) -> None:
        self.stop(timeout_s=0.0)
        self.start()

    def stop(self, timeout_s: float = 5.0) -> None:
        self.conn.close()  # the worker reads EOF and returns
        self.process.join(timeout_s)
        if self.process.is_alive():
            self.process.kill()
            self.process.join()


class TrackPool:
    """``processes`` spawned workers (never forked: the server runs gRPC and uvicorn threads), each
    behind its own pipe: a frame goes from the calling thread straight to a free worker and back,
    two wake-ups, where a ``ProcessPoolExecutor`` took five (its manager and feeder threads): the
    trip adds 0.7-0.9 ms to a step, not 1.2-1.5 (docs/experiments.md). A thread waits for a free worker
    when all are busy. A worker that dies (out of memory, killed) fails the frame it held with
    ``Unavailable`` and is replaced for the next ones."""

    def __init__(self, processes: int):
        if processes < 1:
            raise ValueError("a track pool needs at least one process")
        self.processes = processes
        self._ctx = multiprocessing.get_context("spawn")
        self._idle: queue.SimpleQueue[_Worker] = queue.SimpleQueue()
        for _ in range(processes):
            self._idle.put(_Worker(self._ctx))

    def warm(self, recipe: MapRecipe) -> set[int]:
        """Open the map in every worker (each otherwise opens it on its first frame); their pids."""
        workers = [self._idle.get() for _ in range(self.processes)]  # all of them, each once
        pids = set()
        try:
            for w in workers:
                pids.add(self._call_on(w, _warm, (recipe,)))
        finally:
            for w in workers:
                self._idle.put(w)
        return pids

    def step(
        self, recipe: MapRecipe, conf: TrackConfig, filter_bytes: bytes, inputs: StepInputs
    ) -> tuple[StepResult, bytes]:
        return self._call(_step, recipe, conf, filter_bytes, inputs)

    def localize(self, recipe: MapRecipe, raster: np.ndarray, vote_k: int) -> Measurement:
        """``Localizer.localize`` (no session, no prior: the node step) in a worker."""
        return self._call(_localize, recipe, raster, vote_k)

    def _call(self, fn, *args):
        worker = self._idle.get()
        try:
            return self._call_on(worker, fn, args)
        finally:
            self._idle.put(worker)

    def _call_on(self, worker: _Worker, fn, args: tuple):
        """``fn(*args)`` in ``worker``; a dead one is replaced in place and its frame fails."""
        if worker.conn.closed:  # stopped, and no new process since (a restart that failed): try now
            try:
                worker.start()
            except Exception as exc:
                raise Unavailable(
                    f"no tracking worker process could be started ({exc}); send the frame again"
                ) from None
        try:
            return worker.call(fn, args)
        except _WorkerGone:
            try:
                worker.restart()  # the same handle, a new process behind it
            except Exception:  # cannot start one now (out of memory, say): the next frame tries again
                log.exception("a tracking worker could not be started again")
            raise Unavailable("a tracking worker process died; the frame was not applied, send it again") from None

    def close(self) -> None:
        for _ in range(self.processes):
            self._idle.get().stop()
