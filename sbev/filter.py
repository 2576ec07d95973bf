"""The per-session localization filter (paper III-F): state [x_m, y_m, theta_rad] in the map frame,
and (``FilterConfig.speed_scale_sigma`` > 0, the default) the odometry's speed scale factor.

Prediction from INS velocities with a unicycle model, process noise growing with dt; updates from
S-BEV measurements (covariance from the bundle, given in the vehicle frame) and GNSS fixes (their own
sigma), through filterpy's EKF update (Joseph-form covariance) with a wrapped heading innovation.
Every update is gated by its Mahalanobis distance against H P H' + R; rejections are counted.
The whole state serialises to bytes and back exactly, without pickle. ``x`` and ``P`` are the pose
and its covariance whatever the state holds.
"""

from __future__ import annotations

import json
import struct
from dataclasses import dataclass, field

import numpy as np
from filterpy.kalman import ExtendedKalmanFilter

from sbev.errors import SbevError
from sbev.geometry import covariance_map_from_vehicle, covariance_with_sigmas, se2_relative, wrap_angle

CHI2_99 = {2: 9.210, 3: 11.345}  # chi-square 99 % quantiles by degrees of freedom
_MAGIC = b"SBEVKF1\0"


class FilterError(SbevError):
    """Input the filter refuses: non-finite values, time going backwards, no initialisation."""


@dataclass
class FilterConfig:
    speed_sigma_mps: float = 0.3  # process noise, per sqrt(second)
    yaw_rate_sigma_radps: float = 0.02
    lateral_sigma_mps: float = 0.1
    gate_chi2: dict[int, float] = field(default_factory=lambda: dict(CHI2_99))
    init_sigma_xy_m: float = 10.0
    init_sigma_theta_rad: float = 0.5
    # GNSS fixes rejected this many times in a row mean the state has drifted off (a wrong
    # measurement accepted early, say): restart from the fix instead of trusting the state forever
    gnss_reset_after: int = 5
    # fixes arrive at the camera rate with a slowly drifting bias: they are not independent, so
    # each one counts for less than its own sigma says
    gnss_sigma_scale: float = 3.0
    # A filter held off by tight S-BEV measurements that agree among themselves (a dash period,
    # 12 m, along a highway in fog) takes each fix at a few centimetres and keeps every one inside
    # the gate: averaged, the fixes' innovations say so. Where their running mean (over about
    # gnss_drift_fixes fixes) exceeds gnss_drift_sigmas of the fixes' own sigma, the filter restarts
    # from the fixes as after gnss_reset_after rejections (0 sigmas: never)
    gnss_drift_fixes: int = 50
    gnss_drift_sigmas: float = 4.0
    # Until an S-BEV measurement has been fused since the (re)start, one is fused only when the one
    # before it, dead-reckoned to its time, agrees within these (0 m: off). A filter started from a
    # fix takes whatever comes first, and the first S-BEVs of a drive are sparse (accumulation has
    # just begun): one matched 10 m along a straight, and the filter, tight on it, then seeded every
    # registration there (fog, KITTI 00: the first 13 frames 10 m off).
    consensus_m: float = 1.0
    consensus_deg: float = 2.0
    consensus_gap_s: float = 2.0  # a held measurement older than this is dropped, not compared
    # After this many S-BEV measurements in a row gated out (0: never), the state is doubted: its
    # heading and position sigmas are raised to at least these and the next fused S-BEV must again
    # be agreed by the one after it (the consensus above). A wrong heading taken early is otherwise
    # kept: odometry turns it into lateral drift, GNSS (weighted low) corrects that only slowly, and
    # every right measurement is gated out against it (highway, other lane, fog: the first frames
    # fixed the heading 7 deg off and the filter drifted up to 7 m aside for the next 9 s).
    reanchor_after: int = 20
    reanchor_sigma_m: float = 1.0
    reanchor_sigma_deg: float = 5.0
    # The odometry's speed errs by a scale factor (wheel wear, tyre pressure, a calibration: the
    # simulator's INS by 1 + N(0, 0.5 %)), and the filter, taking it as truth, ran ahead or behind
    # by a steady lag wherever its measurements count for less than the odometry (sigmas of 0.5-1 m
    # along the road): highway same-run, one frame in five measured and the speed 1.5 % high, fused
    # 0.30 m ahead of measurements 0.16 m behind (fused MAE 0.453 m; with this state 0.257 m, a
    # replay). A fourth state, the factor the INS speed is multiplied by, starts at 1 with this
    # sigma (a calibrated odometry errs within a percent; with 2 %, replays of the three suites' 12
    # tests: highway rain 99.55 -> 99.33 %, their fused longitudinal MAE summed 1.447 m, not 1.399) and walks by
    # speed_scale_walk per sqrt(second) (0 sigma: no such state, the pose alone). Only S-BEV
    # measurements teach it (see update_gnss). It is kept across restarts: it belongs to the
    # vehicle, not to where the filter thinks the vehicle is.
    speed_scale_sigma: float = 0.01
    speed_scale_walk: float = 1e-4
    speed_scale_bounds: tuple[float, float] = (0.8, 1.2)  # never outside: a factor this far off is a bug


def _finite(name: str, *values) -> None:
    for v in values:
        if not np.all(np.isfinite(np.asarray(v, dtype=np.float64))):
            raise FilterError(f"{name}: NaN or infinite value")


def _unicycle(pose: np.ndarray, speed_mps: float, yaw_rate_radps: float, dt: float) -> tuple[np.ndarray, float]:
    """``pose`` (3,) moved for ``dt`` s at these velocities (mid-point heading); and that heading."""
    mid = pose[2] + 0.5 * yaw_rate_radps * dt
    moved = np.array(
        [
            pose[0] + speed_mps * dt * np.cos(mid),
            pose[1] + speed_mps * dt * np.sin(mid),
            wrap_angle(pose[2] + yaw_rate_radps * dt),
        ]
    )
    return moved, mid


def _residual(z: np.ndarray, hx: np.ndarray) -> np.ndarray:
    y = z - hx
    if len(y) == 3:
        y[2] = wrap_angle(y[2])
    return y


class LocalizationFilter:
    """One session's filter. Not thread-safe: the service serialises a session's frames."""

    def __init__(self, config: FilterConfig | None = None):
        self.config = config or FilterConfig()
        c = self.config
        lo, hi = c.speed_scale_bounds
        if c.speed_scale_sigma < 0 or c.speed_scale_walk < 0 or not 0 < lo <= 1 <= hi:
            raise FilterError("speed_scale_sigma and speed_scale_walk must not be negative, the bounds hold 1")
        self._k = 3 if c.speed_scale_sigma > 0 else None  # the speed scale's index in the state
        self.dim = 3 if self._k is None else 4
        self._ekf = ExtendedKalmanFilter(dim_x=self.dim, dim_z=3)
        if self._k is not None:
            self._ekf.x[self._k, 0] = 1.0
            self._ekf.P[self._k, self._k] = c.speed_scale_sigma**2
        self.initialised = False
        self.t_s: float | None = None
        self.updates = 0
        self.rejected = 0
        self.rejected_in_row = 0  # S-BEV measurements gated out since the last accepted one
        # ... and those gated out or held for a consensus: how long the filter has gone without one
        self.unfused_in_row = 0
        self.last_rejected_source: str | None = None  # the caller's name for the last one gated out
        self.gnss_rejected_in_row = 0
        self.gnss_innovation_m = np.zeros(2)  # running mean of fix - state since the (re)start
        self.gnss_fixes = 0  # fixes in that mean
        self.resets = 0
        self.reanchors = 0  # times the state was doubted after a run of rejections
        self.anchored = False  # an S-BEV measurement fused since the (re)start
        self.held: np.ndarray | None = None  # the S-BEV measurement waiting for one to agree, dead-reckoned
        self.held_t_s: float | None = None  # when it was measured
        self.velocities: tuple[float, float] | None = None  # the last step's (speed m/s, yaw rate rad/s)

    @property
    def x(self) -> np.ndarray:
        """The pose [x_m, y_m, theta_rad]."""
        return self._ekf.x[:3, 0].copy()

    @property
    def P(self) -> np.ndarray:
        """The pose's covariance (3, 3)."""
        return self._ekf.P[:3, :3].copy()

    @property
    def speed_scale(self) -> tuple[float, float]:
        """The odometry speed's estimated scale factor and its sigma ((1, 0) without that state)."""
        if self._k is None:
            return 1.0, 0.0
        return float(self._ekf.x[self._k, 0]), float(np.sqrt(max(self._ekf.P[self._k, self._k], 0.0)))

    def check_time(self, t_s: float) -> None:
        """Refuse a timestamp that is not finite or goes back, without changing anything."""
        _finite("timestamp", t_s)
        if self.t_s is not None and t_s < self.t_s:
            raise FilterError(f"timestamp {t_s:.6f} s goes back from {self.t_s:.6f} s")

    def _advance(self, t_s: float) -> float:
        self.check_time(t_s)
        dt = 0.0 if self.t_s is None else t_s - self.t_s
        self.t_s = float(t_s)
        return dt

    def _init(self, x: np.ndarray, sigma_xy: float, sigma_theta: float) -> None:
        """A new pose; the speed scale factor and its variance kept, uncorrelated with the pose."""
        diag = [sigma_xy**2, sigma_xy**2, sigma_theta**2] + ([] if self._k is None else [self._ekf.P[self._k, self._k]])
        self._ekf.x[:3, 0] = np.asarray(x, dtype=np.float64)
        self._ekf.x[2, 0] = wrap_angle(self._ekf.x[2, 0])
        self._ekf.P = np.diag(diag)
        self.initialised = True
        self.anchored, self.held, self.held_t_s = False, None, None
        self.gnss_innovation_m, self.gnss_fixes = np.zeros(2), 0

    def initialise(self, pose_map: np.ndarray, sigma_xy_m: float, sigma_theta_rad: float) -> None:
        """Start from a known pose (a client's initial pose, or a GNSS fix with heading unknown)."""
        _finite("initial pose", pose_map, sigma_xy_m, sigma_theta_rad)
        if np.asarray(pose_map).shape != (3,) or sigma_xy_m <= 0 or sigma_theta_rad <= 0:
            raise FilterError("initial pose must be [x, y, theta] with positive sigmas")
        self._init(np.asarray(pose_map, dtype=np.float64), float(sigma_xy_m), float(sigma_theta_rad))

    def predict(self, t_s: float, speed_mps: float, yaw_rate_radps: float) -> None:
        """Move the state to ``t_s`` with the velocities of the last step, and keep these (the
        frame's INS row, measured at ``t_s``) for the next: a frame's velocities carry the vehicle
        to the next frame, as in ``integrate_odometry`` and the simulator's rows. Moved by its own
        velocities, the filter ran a frame ahead of the vehicle: where the velocities change
        (a sharp turn from standstill, KITTI 00 fog) it turned 6.5 degrees off in one frame."""
        _finite("velocities", speed_mps, yaw_rate_radps)
        dt = self._advance(t_s)
        now = (float(speed_mps), float(yaw_rate_radps))
        # no earlier step (a new filter, or a state saved before this was kept): the frame's own
        speed_mps, yaw_rate_radps = self.velocities if self.velocities is not None else now
        self.velocities = now
        if not self.initialised or dt == 0.0:
            return
        c = self.config
        scale = self.speed_scale[0]
        if self.held is not None:
            self.held = _unicycle(self.held, scale * speed_mps, yaw_rate_radps, dt)[0]
        moved, mid = _unicycle(self._ekf.x[:3, 0], scale * speed_mps, yaw_rate_radps, dt)
        self._ekf.x[:3, 0] = moved
        F = np.eye(self.dim)
        F[0, 2], F[1, 2] = -scale * speed_mps * dt * np.sin(mid), scale * speed_mps * dt * np.cos(mid)
        if self._k is not None:  # the distance driven is the factor times the odometry's
            F[0, self._k], F[1, self._k] = speed_mps * dt * np.cos(mid), speed_mps * dt * np.sin(mid)
        R = np.array([[np.cos(mid), -np.sin(mid)], [np.sin(mid), np.cos(mid)]])
        q_xy = R @ np.diag([c.speed_sigma_mps**2, c.lateral_sigma_mps**2]) @ R.T * dt
        Q = np.zeros((self.dim, self.dim))
        Q[:2, :2] = q_xy
        Q[2, 2] = c.yaw_rate_sigma_radps**2 * dt
        if self._k is not None:
            Q[self._k, self._k] = c.speed_scale_walk**2 * dt
        self._ekf.P = F @ self._ekf.P @ F.T + Q

    def _gated_update(self, z: np.ndarray, H: np.ndarray, R: np.ndarray, scale_learns: bool = True) -> bool:
        """Fuse ``z`` unless its Mahalanobis distance fails the gate. With ``scale_learns`` False the
        speed scale is a consider state (Schmidt): its uncertainty weighs in, its value is left as it is."""
        hx = H @ self._ekf.x
        y = _residual(z.reshape(-1, 1).copy(), hx)
        S = H @ self._ekf.P @ H.T + R
        d2 = (y.T @ np.linalg.solve(S, y)).item()
        if d2 > self.config.gate_chi2[len(z)]:
            self.rejected += 1
            return False
        if scale_learns or self._k is None:
            self._ekf.update(z.reshape(-1, 1), lambda _x: H, lambda x: H @ x, R=R, residual=_residual)
        else:  # the gain's row of the scale zeroed; the Joseph form keeps P right for any gain
            K = self._ekf.P @ H.T @ np.linalg.inv(S)
            K[self._k] = 0.0
            I_KH = np.eye(self.dim) - K @ H
            self._ekf.x = self._ekf.x + K @ y
            self._ekf.P = I_KH @ self._ekf.P @ I_KH.T + K @ R @ K.T
        self._ekf.x[2, 0] = wrap_angle(self._ekf.x[2, 0])
        if self._k is not None:
            self._ekf.x[self._k, 0] = float(np.clip(self._ekf.x[self._k, 0], *self.config.speed_scale_bounds))
        self.updates += 1
        return True

    def update_pose(self, t_s: float, pose_map: np.ndarray, cov_vehicle: np.ndarray, source: str | None = None) -> bool:
        """An S-BEV measurement (x, y, theta) with its covariance in the vehicle frame
        (longitudinal, lateral, heading). Returns False when gated out; ``source`` (how the
        caller made it) is kept as ``last_rejected_source`` when it is."""
        pose_map = np.asarray(pose_map, dtype=np.float64)
        cov_vehicle = np.asarray(cov_vehicle, dtype=np.float64)
        _finite("measurement", pose_map, cov_vehicle)
        self._advance(t_s)
        R = covariance_map_from_vehicle(pose_map[2], cov_vehicle)
        if not self.initialised:
            self._init(pose_map, self.config.init_sigma_xy_m, self.config.init_sigma_theta_rad)
        if not self.anchored and self.config.consensus_m > 0 and not self._agrees_with_held(t_s, pose_map):
            self.held, self.held_t_s = pose_map.copy(), float(t_s)  # not fused, not rejected: it waits
            self.unfused_in_row += 1
            return False
        accepted = self._gated_update(pose_map, np.eye(3, self.dim), R)
        self.rejected_in_row = 0 if accepted else self.rejected_in_row + 1
        self.unfused_in_row = 0 if accepted else self.unfused_in_row + 1
        if accepted:
            self.anchored, self.held, self.held_t_s = True, None, None
        else:
            self.last_rejected_source = source
            if self.config.reanchor_after and self.rejected_in_row % self.config.reanchor_after == 0:
                self._doubt()
        return accepted

    def _doubt(self) -> None:
        """Raise the heading and position sigmas to the re-anchoring floor (correlations kept)
        and wait for two S-BEV measurements that agree before fusing one."""
        c = self.config
        floor = np.zeros(self.dim)
        floor[:3] = [c.reanchor_sigma_m, c.reanchor_sigma_m, np.deg2rad(c.reanchor_sigma_deg)]
        P = self._ekf.P
        self._ekf.P = covariance_with_sigmas(P, np.maximum(np.sqrt(np.maximum(np.diag(P), 0.0)), floor))
        self.anchored, self.held, self.held_t_s = False, None, None
        self.reanchors += 1

    def _agrees_with_held(self, t_s: float, pose_map: np.ndarray) -> bool:
        """The held measurement, dead-reckoned to now, is within the consensus of ``pose_map``."""
        c = self.config
        if self.held is None or self.held_t_s is None or t_s - self.held_t_s > c.consensus_gap_s:
            return False
        d = se2_relative(self.held, pose_map)
        return bool(np.all(np.abs(d[:2]) <= c.consensus_m) and abs(d[2]) <= np.deg2rad(c.consensus_deg))

    def update_gnss(self, t_s: float, xy_m: np.ndarray, sigma_m: float) -> bool:
        xy_m = np.asarray(xy_m, dtype=np.float64)
        _finite("gnss", xy_m, sigma_m)
        if sigma_m <= 0:
            raise FilterError("gnss sigma must be positive")
        self._advance(t_s)
        if not self.initialised:
            self._init(np.array([xy_m[0], xy_m[1], 0.0]), max(sigma_m, self.config.init_sigma_xy_m), np.pi)
            return True
        c = self.config
        innovation = xy_m - self._ekf.x[:2, 0]
        self.gnss_fixes += 1
        self.gnss_innovation_m += (innovation - self.gnss_innovation_m) / min(self.gnss_fixes, c.gnss_drift_fixes)
        H = np.eye(2, self.dim)
        # fixes do not teach the speed scale: their bias drifts (1.5 m over a minute, the simulator's),
        # and a drifting bias reads as a speed error (the GNSS baseline, highway rain: fused
        # longitudinal 1.29 m without the scale, 1.76 m with fixes teaching it, 1.46 m as here;
        # the urban ORB baseline's same-run lateral 0.47 -> 1.10 m with fixes teaching it)
        accepted = self._gated_update(xy_m, H, np.eye(2) * (sigma_m * c.gnss_sigma_scale) ** 2, scale_learns=False)
        self.gnss_rejected_in_row = 0 if accepted else self.gnss_rejected_in_row + 1
        drifted = (
            c.gnss_drift_sigmas > 0
            and self.gnss_fixes >= c.gnss_drift_fixes
            and float(np.hypot(*self.gnss_innovation_m)) > c.gnss_drift_sigmas * sigma_m
        )
        if self.gnss_rejected_in_row >= c.gnss_reset_after or drifted:
            theta = self._ekf.x[2, 0]
            self._init(np.array([xy_m[0], xy_m[1], theta]), max(sigma_m, c.init_sigma_xy_m), 0.5)
            self.gnss_rejected_in_row = 0
            self.rejected_in_row = self.unfused_in_row = 0
            self.resets += 1
        return accepted

    def to_bytes(self) -> bytes:
        """Exact state: a JSON header (counters, config) and the float64 arrays, bit for bit."""
        header = json.dumps(
            {
                "initialised": self.initialised,
                "t_s": self.t_s,
                "updates": self.updates,
                "rejected": self.rejected,
                "rejected_in_row": self.rejected_in_row,
                "unfused_in_row": self.unfused_in_row,
                "last_rejected_source": self.last_rejected_source,
                "gnss_rejected_in_row": self.gnss_rejected_in_row,
                "gnss_innovation_m": self.gnss_innovation_m.tolist(),
                "gnss_fixes": self.gnss_fixes,
                "resets": self.resets,
                "reanchors": self.reanchors,
                "anchored": self.anchored,
                "held": None if self.held is None else self.held.tolist(),
                "held_t_s": self.held_t_s,
                "velocities": None if self.velocities is None else list(self.velocities),
                "config": {k: v for k, v in self.config.__dict__.items() if k != "gate_chi2"},
                "gate_chi2": {str(k): v for k, v in self.config.gate_chi2.items()},
            }
        ).encode()
        arrays = np.concatenate([self._ekf.x.ravel(), self._ekf.P.ravel()]).astype("<f8").tobytes()
        return _MAGIC + struct.pack("<I", len(header)) + header + arrays

    @classmethod
    def from_bytes(cls, data: bytes) -> LocalizationFilter:
        if not data.startswith(_MAGIC) or len(data) < len(_MAGIC) + 4:
            raise FilterError("not a serialised filter state")
        (n,) = struct.unpack("<I", data[len(_MAGIC) : len(_MAGIC) + 4])
        start = len(_MAGIC) + 4
        try:
            head = json.loads(data[start : start + n])
        except ValueError:
            raise FilterError("corrupt filter state header") from None
        arrays = np.frombuffer(data[start + n :], dtype="<f8")
        dim = {12: 3, 20: 4}.get(arrays.size)
        if dim is None:
            raise FilterError("corrupt filter state arrays")
        conf = dict(head["config"])
        if "speed_scale_bounds" in conf:
            conf["speed_scale_bounds"] = tuple(conf["speed_scale_bounds"])
        elif dim == 3:  # saved before the speed scale state: it runs on as it was saved
            conf["speed_scale_sigma"] = 0.0
        try:
            cfg = FilterConfig(**conf, gate_chi2={int(k): v for k, v in head["gate_chi2"].items()})
        except TypeError as e:
            raise FilterError(f"filter state of another version: {e}") from None
        f = cls(cfg)
        if f.dim != dim:
            raise FilterError(f"corrupt filter state: {dim} states for a config of {f.dim}")
        f.initialised, f.t_s, f.updates, f.rejected = (
            head["initialised"],
            head["t_s"],
            head["updates"],
            head["rejected"],
        )
        f.rejected_in_row = int(head.get("rejected_in_row", 0))
        f.unfused_in_row = int(head.get("unfused_in_row", f.rejected_in_row))
        f.last_rejected_source = head.get("last_rejected_source")
        f.gnss_rejected_in_row = int(head.get("gnss_rejected_in_row", 0))
        f.gnss_innovation_m = np.array(head.get("gnss_innovation_m", [0.0, 0.0]), np.float64)
        f.gnss_fixes = int(head.get("gnss_fixes", 0))
        f.resets = int(head.get("resets", 0))
        f.reanchors = int(head.get("reanchors", 0))
        f.anchored = bool(head.get("anchored", f.initialised))  # states saved before consensus: as they ran
        f.held = None if head.get("held") is None else np.array(head["held"], np.float64)
        f.held_t_s = head.get("held_t_s")
        v = head.get("velocities")
        f.velocities = None if v is None else (float(v[0]), float(v[1]))
        f._ekf.x = arrays[:dim].reshape(dim, 1).copy()
        f._ekf.P = arrays[dim:].reshape(dim, dim).copy()
        return f
