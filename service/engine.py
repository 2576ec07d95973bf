"""The engine both protocols share: sessions, frames -> poses, the stateless localize.

Pure request logic on plain values; HTTP and gRPC only decode their wire formats into these calls
and encode the answers. Everything here is synchronous and CPU-bound: the edges run it on the
engine's bounded thread pool (:meth:`Engine.run`), never on the event loop.

A frame is checked whole (images decoded, sizes and class ids checked, timestamp not going back)
before the session changes; the change itself is a compare-and-set on the session store.
"""

from __future__ import annotations

import asyncio
import hmac
import threading
import time
from collections import OrderedDict
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass

import numpy as np

from sbev.bev import BevPoints, BevRasterizer, OnlineSbev
from sbev.camera import StereoRig
from sbev.filter import FilterError, LocalizationFilter
from sbev.geometry import covariance_map_from_vehicle
from sbev.localizer import Measurement
from sbev.pipeline import FramePipeline
from sbev.tracking import TrackConfig, measurement_covariance
from service import images
from service.errors import Conflict, Invalid, NotFound, TooMany, Unauthorized, Unavailable
from service.maps import MapRuntime, MapStore
from service.metrics import Metrics
from service.schemas import FrameMeta, FrameOut, MeasurementOut, Pose, SessionCreate, SessionOut
from service.sessions import SessionState, SessionStore, key_hash, new_session_id
from service.settings import Settings
from service.threads import configure_threads
from service.track_pool import StepInputs, TrackPool, step_bytes

_CAS_ATTEMPTS = 16
_LAST_SBEVS_KEPT = 256  # sessions whose latest S-BEV the live page can show


@dataclass(frozen=True)
class FrameInput:
    """One frame's payload, decoded from either protocol."""

    meta: FrameMeta | None  # None for the stateless localize
    left: bytes | None = None
    right: bytes | None = None
    sbev: bytes | None = None


def pose_of(x: np.ndarray) -> Pose:
    return Pose(x=float(x[0]), y=float(x[1]), theta=float(x[2]))


def measurement_out(m: Measurement, accepted: bool) -> MeasurementOut:
    """The raw measurement on the wire: a direct one was not retrieved, so it has no distance (JSON null)."""
    distance = m.distance if np.isfinite(m.distance) else None
    return MeasurementOut(pose=pose_of(m.pose_map), node=m.node, distance=distance, accepted=accepted, direct=m.direct)


class Engine:
    def __init__(self, settings: Settings, maps: MapStore, store: SessionStore, metrics: Metrics | None = None):
        configure_threads()
        self.settings = settings
        self.maps = maps
        self.store = store
        self.metrics = metrics or Metrics()
        self.track = TrackConfig()
        # a thread waiting on a tracking process holds no core: one more per process keeps them fed
        # while other threads decode frames and talk to the session store
        self.executor = ThreadPoolExecutor(
            settings.cpu_workers + settings.track_processes, thread_name_prefix="sbev-cpu"
        )
        self.track_pool = TrackPool(settings.track_processes) if settings.track_processes else None
        if self.track_pool is not None and maps.active is not None:
            self.track_pool.warm(maps.active.recipe())  # before the server says it is ready
        self._local = threading.local()
        self._in_flight: asyncio.Semaphore | None = None
        self.closing = False  # set at shutdown: live streams end so the server can drain
        # this replica's latest S-BEV per session, for the live page; bounded, since sessions that
        # expire in the store are never closed here
        self.last_sbev: OrderedDict[str, np.ndarray] = OrderedDict()
        self._last_sbev_lock = threading.Lock()

    # -- running ---------------------------------------------------------------------------
    async def run(self, fn, *args):
        """Run CPU work on the pool; at most ``max_in_flight`` at once, the rest wait their turn."""
        if self._in_flight is None:
            self._in_flight = asyncio.Semaphore(self.settings.max_in_flight)
        async with self._in_flight:
            return await asyncio.get_running_loop().run_in_executor(self.executor, fn, *args)

    def close(self) -> None:
        self.executor.shutdown(wait=True, cancel_futures=True)
        if self.track_pool is not None:
            self.track_pool.close()
        self.store.close()

    def runtime(self) -> MapRuntime:
        rt = self.maps.active
        if rt is None:
            raise Unavailable("no map is active; an operator must upload and activate one")
        return rt

    # -- auth ------------------------------------------------------------------------------
    def check_api_key(self, api_key: str | None) -> None:
        keys = self.settings.api_keys
        if not keys:
            return
        if api_key is None or not any(hmac.compare_digest(api_key.encode(), k.encode()) for k in keys):
            raise Unauthorized("missing or unknown API key")

    def _session(self, session_id: str, api_key: str | None) -> tuple[SessionState, int]:
        self.check_api_key(api_key)
        got = self.store.get(session_id) if len(session_id) <= 64 else None
        # another key's session answers exactly like a missing one: ids cannot be probed
        if got is None or (self.settings.api_keys and got[0].key_hash != key_hash(api_key)):
            raise NotFound("unknown session")
        return got

    # -- sessions --------------------------------------------------------------------------
    def create_session(self, req: SessionCreate, api_key: str | None) -> SessionOut:
        self.check_api_key(api_key)
        rt = self.runtime()
        if req.calibration is not None:
            self._check_rig(req.calibration)
        filt = LocalizationFilter()
        if req.initial_pose is not None:
            p = req.initial_pose
            filt.initialise(np.array([p.pose.x, p.pose.y, p.pose.theta]), p.sigma_xy_m, p.sigma_theta_rad)
        elif req.initial_gnss is not None:
            g = req.initial_gnss
            filt.initialise(np.array([g.x_m, g.y_m, 0.0]), max(g.sigma_m, filt.config.init_sigma_xy_m), np.pi)
        state = SessionState(
            session_id=new_session_id(),
            vehicle_id=req.vehicle_id,
            key_hash=key_hash(api_key) if self.settings.api_keys else None,
            rig_json=req.calibration.model_dump_json() if req.calibration else None,
            created_s=time.time(),
            map_version=rt.version,
            map_id=rt.map_id,
            rate_tokens=self.settings.max_fps,
            rate_t_s=time.monotonic(),
            filter_bytes=filt.to_bytes(),
            sbev_bytes=OnlineSbev(rt.spec).to_bytes(),
        )
        self.store.create(state)
        self.metrics.sessions_created.inc()
        return self._session_out(state)

    def get_session(self, session_id: str, api_key: str | None) -> SessionOut:
        return self._session_out(self._session(session_id, api_key)[0])

    def close_session(self, session_id: str, api_key: str | None) -> None:
        self._session(session_id, api_key)
        self.store.delete(session_id)
        with self._last_sbev_lock:
            self.last_sbev.pop(session_id, None)

    def _session_out(self, s: SessionState) -> SessionOut:
        filt = LocalizationFilter.from_bytes(s.filter_bytes)
        return SessionOut(
            session_id=s.session_id,
            vehicle_id=s.vehicle_id,
            map_version=s.map_version,
            frames=s.frames,
            gated=s.gated,
            created_s=s.created_s,
            last_timestamp_s=s.last_timestamp_s,
            pose=pose_of(filt.x) if filt.initialised else None,
            covariance=filt.P.tolist() if filt.initialised else None,
        )

    # -- frames ----------------------------------------------------------------------------
    def _check_rig(self, rig: StereoRig) -> None:
        s = self.settings
        if max(rig.width_px, rig.height_px) > s.max_image_side_px or rig.width_px * rig.height_px > s.max_image_pixels:
            raise Invalid(f"calibration: {rig.width_px}x{rig.height_px} px is over the server's image limit")

    def _pipeline(self, rt: MapRuntime, rig: StereoRig) -> FramePipeline:
        """This thread's pipeline for (map version, rig): OpenCV matchers are not shared by threads."""
        cache = getattr(self._local, "pipelines", None)
        if cache is None or len(cache) > 32:
            cache = self._local.pipelines = {}
        key = (rt.version, rig.model_dump_json())
        if key not in cache:
            cache[key] = FramePipeline(rig, rt.spec, rt.segmenter, rt.stereo)
        return cache[key]

    def _decode_sbev(self, rt: MapRuntime, data: bytes) -> np.ndarray:
        s = self.settings
        raster = images.decode(data, "sbev", s.max_image_side_px, s.max_image_pixels, color=False)
        n = rt.spec.size_px
        if raster.shape != (n, n):
            raise Invalid(f"sbev: {raster.shape[1]}x{raster.shape[0]} px, map version {rt.version} wants {n}x{n}")
        if int(raster.max()) >= rt.num_classes:
            raise Invalid(f"sbev: class id {int(raster.max())} is unknown; the map has {rt.num_classes} classes")
        return raster

    def _stereo_points(self, rt: MapRuntime, rig: StereoRig, frame: FrameInput, timings: dict) -> BevPoints:
        s = self.settings
        if rt.segmenter is None:
            raise Invalid(f"map version {rt.version} has no segmenter; send S-BEVs instead of stereo pairs")
        t = time.perf_counter()
        left = images.decode(frame.left, "left", s.max_image_side_px, s.max_image_pixels, color=True)
        right = images.decode(frame.right, "right", s.max_image_side_px, s.max_image_pixels, color=True)
        for name, img in (("left", left), ("right", right)):
            if img.shape[:2] != (rig.height_px, rig.width_px):
                raise Invalid(
                    f"{name}: image is {img.shape[1]}x{img.shape[0]} px, the session's calibration "
                    f"{rig.width_px}x{rig.height_px} px"
                )
        timings["decode"] = (time.perf_counter() - t) * 1e3
        return self._pipeline(rt, rig).points(left, right, timings_ms=timings)

    def _payload(self, rt: MapRuntime, rig: StereoRig | None, frame: FrameInput, timings: dict):
        """(raster, points) of a frame: one of them, or neither for an odometry/GNSS-only frame."""
        has_stereo = frame.left is not None or frame.right is not None
        if frame.sbev is not None and has_stereo:
            raise Invalid("send either an S-BEV or a stereo pair, not both")
        if frame.sbev is not None:
            t = time.perf_counter()
            raster = self._decode_sbev(rt, frame.sbev)
            timings["decode"] = (time.perf_counter() - t) * 1e3
            return raster, None
        if has_stereo:
            if frame.left is None or frame.right is None:
                raise Invalid("a stereo frame needs both left and right images")
            if rig is None:
                raise Invalid("this session has no stereo calibration; create it with one to send stereo pairs")
            return None, self._stereo_points(rt, rig, frame, timings)
        return None, None

    def _take_token(self, s: SessionState) -> None:
        now = time.monotonic()
        cap = self.settings.max_fps
        tokens = min(cap, s.rate_tokens + (now - s.rate_t_s) * cap)
        if tokens < 1.0:
            raise TooMany(f"session sends more than {cap:g} frames per second")
        s.rate_tokens, s.rate_t_s = tokens - 1.0, now

    def process_frame(self, session_id: str, api_key: str | None, frame: FrameInput, protocol: str) -> FrameOut:
        t0 = time.perf_counter()
        rt = self.runtime()  # this frame finishes on this map, whatever is activated meanwhile
        state, version = self._session(session_id, api_key)
        rig = StereoRig.model_validate_json(state.rig_json) if state.rig_json else None
        timings: dict[str, float] = {}
        raster, points = self._payload(rt, rig, frame, timings)
        meta = frame.meta
        if meta is None:
            raise Invalid("meta: a frame needs its timestamp and velocities")
        for _ in range(_CAS_ATTEMPTS):
            state = self._migrate(state, rt)
            self._take_token(state)
            filt = LocalizationFilter.from_bytes(state.filter_bytes)
            try:
                filt.check_time(meta.timestamp_s)
            except FilterError as exc:
                raise Conflict(f"meta.timestamp_s: {exc}") from None
            online = OnlineSbev.from_bytes(rt.spec, state.sbev_bytes)
            online.advance(meta.timestamp_s, meta.speed_mps, meta.yaw_rate_radps)
            sbev = raster
            if points is not None:
                t = time.perf_counter()
                sbev = online.push(points)
                timings["accumulate"] = (time.perf_counter() - t) * 1e3
            state.sbev_bytes = online.to_bytes()
            gnss = meta.gnss
            inputs = StepInputs(
                meta.timestamp_s,
                meta.speed_mps,
                meta.yaw_rate_radps,
                sbev,
                None if gnss is None else np.array([gnss.x_m, gnss.y_m]),
                None if gnss is None else gnss.sigma_m,
            )
            if self.track_pool is None:
                step, state.filter_bytes = step_bytes(rt.localizer, self.track, state.filter_bytes, inputs)
            else:
                t = time.perf_counter()
                step, state.filter_bytes = self.track_pool.step(rt.recipe(), self.track, state.filter_bytes, inputs)
                # waiting for a free worker process, and the trip there and back
                timings["track_queue"] = (time.perf_counter() - t) * 1e3 - step.timings_ms["total"]
            filt = LocalizationFilter.from_bytes(state.filter_bytes)
            out = self._frame_out(rt, session_id, meta.timestamp_s, filt, step, timings)
            state.frames += 1
            state.gated += int(out.gated)
            state.last_timestamp_s = meta.timestamp_s
            if filt.initialised and self.settings.trail_length:
                pose = [meta.timestamp_s, *filt.x[:3].tolist()]  # x, y, theta: not the speed scale
                state.trail = (state.trail + [pose])[-self.settings.trail_length :]
            state.last = out.model_dump(exclude={"timings_ms"})
            if self.store.put(state, version):
                break
            got = self.store.get(session_id)  # another frame of this session won: apply ours on top
            if got is None:
                raise NotFound("unknown session")
            state, version = got
        else:
            raise Conflict("session is busy with other frames; try again")
        if sbev is not None:
            self._keep_sbev(session_id, sbev)
        out.timings_ms["total"] = (time.perf_counter() - t0) * 1e3
        self.metrics.frame(protocol, "stereo" if points is not None else "sbev", out)
        return out

    def latest_sbevs(self) -> list[tuple[str, np.ndarray]]:
        """(session id, latest S-BEV) of the sessions this replica has seen lately."""
        with self._last_sbev_lock:
            return list(self.last_sbev.items())

    def _keep_sbev(self, session_id: str, raster: np.ndarray) -> None:
        with self._last_sbev_lock:
            self.last_sbev[session_id] = raster
            self.last_sbev.move_to_end(session_id)
            while len(self.last_sbev) > _LAST_SBEVS_KEPT:
                self.last_sbev.popitem(last=False)

    def _migrate(self, state: SessionState, rt: MapRuntime) -> SessionState:
        """A session meets a newly activated map: its accumulated cells go (they were drawn under
        the old version's S-BEV spec, which may differ), its odometry stays; another map's frame
        also restarts the filter."""
        if state.map_version == rt.version:
            return state
        if state.map_id != rt.map_id:
            fresh = LocalizationFilter()
            fresh.t_s = LocalizationFilter.from_bytes(state.filter_bytes).t_s
            state.filter_bytes = fresh.to_bytes()
            state.trail = []
        state.sbev_bytes = OnlineSbev.from_bytes(rt.spec, state.sbev_bytes, cells=False).to_bytes()
        state.map_version, state.map_id = rt.version, rt.map_id
        return state

    def _frame_out(self, rt, session_id, t_s, filt, step, timings) -> FrameOut:
        m = step.measurement
        timings.update({k: v for k, v in step.timings_ms.items() if k != "total"})
        return FrameOut(
            session_id=session_id,
            timestamp_s=t_s,
            pose=pose_of(filt.x) if filt.initialised else None,
            covariance=filt.P.tolist() if filt.initialised else None,
            node=None if m is None else m.node,
            measurement=None if m is None else measurement_out(m, step.accepted),
            gated=m is not None and not step.accepted,
            map_version=rt.version,
            timings_ms=timings,
        )

    # -- stateless -------------------------------------------------------------------------
    def localize_once(self, api_key: str | None, frame: FrameInput, rig: StereoRig | None) -> FrameOut:
        """One frame without a session: its own S-BEV (no accumulation), no filter."""
        t0 = time.perf_counter()
        self.check_api_key(api_key)
        rt = self.runtime()
        if rig is not None:
            self._check_rig(rig)
        timings: dict[str, float] = {}
        raster, points = self._payload(rt, rig, frame, timings)
        if points is not None:
            raster = BevRasterizer(rt.spec).rasterize(points)
        if raster is None:
            raise Invalid("send an S-BEV, or a stereo pair with its calibration")
        t = time.perf_counter()
        if self.track_pool is None:
            m = rt.localizer.localize(raster, self.track.vote_k)
        else:
            m = self.track_pool.localize(rt.recipe(), raster, self.track.vote_k)
        timings["match_regress"] = (time.perf_counter() - t) * 1e3
        cov = covariance_map_from_vehicle(
            m.pose_map[2], measurement_covariance(rt.localizer.covariance_vehicle, self.track.min_sigma)
        )
        timings["total"] = (time.perf_counter() - t0) * 1e3
        out = FrameOut(
            session_id=None,
            timestamp_s=frame.meta.timestamp_s if frame.meta else None,
            pose=pose_of(m.pose_map),
            covariance=cov.tolist(),
            node=m.node,
            measurement=measurement_out(m, True),
            gated=False,
            map_version=rt.version,
            timings_ms=timings,
        )
        self.metrics.frame("http", "stateless", out)
        return out

    def ready(self) -> tuple[bool, str]:
        if self.maps.active is None:
            return False, "no map is active"
        if not self.store.ping():
            return False, "session store does not answer"
        return True, "ready"
