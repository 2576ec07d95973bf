"""One localization step of a moving vehicle: predict from odometry, fuse GNSS, match the S-BEV
(optionally only among the nodes the filter allows), update the filter.

The service's sessions and ``sbev localize`` / ``sbev eval`` all run this same step, so what is
measured is what is served.
"""

from __future__ import annotations

import time
from dataclasses import dataclass

import numpy as np
from pydantic import BaseModel, ConfigDict, Field

from sbev.filter import LocalizationFilter
from sbev.geometry import covariance_with_sigmas
from sbev.localizer import Localizer, Measurement, filled_share, nodes_in_prior

# how a fused measurement was made, as the filter keeps it for the one it last refused
SOURCE_DIRECT, SOURCE_NODE, SOURCE_EXTERNAL = "direct", "node_step", "external"


class TrackConfig(BaseModel):
    """How a session turns S-BEVs into poses; each switch is measured in its own row by ``sbev eval``."""

    model_config = ConfigDict(frozen=True, extra="forbid")

    vote_k: int = Field(5, ge=1, description="k-NN vote over this many index rows (1: plain nearest neighbour)")
    gated: bool = Field(True, description="search only nodes inside the filter's uncertainty ellipse")
    gate_max_sigma_m: float = Field(
        15.0, gt=0.0, description="gate retrieval only while the filter's position sigma is below this"
    )
    gate_release_after: int = Field(
        10,
        ge=1,
        description="after this many measurements in a row not fused (rejected, or held for a consensus), "
        "search the whole map again",
    )
    lost_global_every: int = Field(
        5,
        ge=1,
        description="once released, search the whole map on every this many frames only and keep the prior's "
        "gate in between (1: every frame). A whole-map match the filter rejects too says nothing against the "
        "prior, and on a road whose stretches look alike (a highway) it is rejected for good: with 1 the gate "
        "never closed again while GNSS held the filter (highway rain: node accuracy 73.5 %, with 5 94.2 %)",
    )
    prior_seeded: bool = Field(
        True,
        description="registration starts from the filter's prediction while retrieval is gated, not the regressor's",
    )
    prior_window_sigmas: float = Field(
        3.0,
        ge=0.0,
        description="prior-seeded registration searches this many sigmas of the prediction (0: the map's window)",
    )
    direct_max_sigma_m: float = Field(
        2.5,
        ge=0.0,
        description="while prior-seeded and the filter's position sigma is below this (and its heading sigma "
        "below direct_max_sigma_deg), register straight against the keyframes near the prediction, "
        "skipping the node references (0: never). The search reaches prior_window_sigmas of the prediction "
        "and falls back to the node step at its edge, so a wider prior costs a wider window, not a wrong "
        "match; the node step meanwhile errs metres along the road where the vehicle is far from its node "
        "(a node's reference sees less of what the vehicle sees): with 0.75 the highway rain drive's first "
        "40 frames went through it, 4-7 m behind from 15 m past each node (replays: V2-rain node accuracy "
        "97.3 -> 98.7 %, V3->V2-fog 94.1 -> 96.2 %)",
    )
    # Where S-BEVs come rarely (the same-run test measures one frame in five) the heading sigma stays
    # above 1 deg between them, and most went through the node step, which slid metres along the
    # highway's look-alike stretches (replays of the highway same-run: 17 of 89 direct with 1, 84 with 2)
    direct_max_sigma_deg: float = Field(2.0, ge=0.0)
    # Searching the whole window cost most of a tracked frame, and from a good prediction it finds
    # what a climb from it finds, or a look-alike a metre off: `sbev bench localize` on every test
    # of both suites, 10-14 ms a frame instead of 16-19, raw longitudinal MAE lower in all 11
    # (KITTI 00 sunset 0.140 -> 0.124 m, its node accuracy 98.95 -> 99.37 %)
    climb_max_sigma_m: float = Field(
        0.6,
        ge=0.0,
        description="while the direct step runs and the filter's position sigma is below this (and its heading "
        "sigma below climb_max_sigma_deg), registration climbs from the prediction instead of searching the "
        "window around it (0: always search). Steady tracking holds 0.25-0.4 m; the first frames and those "
        "after the filter was lost are searched",
    )
    climb_max_sigma_deg: float = Field(1.0, ge=0.0)
    min_sigma_direct: tuple[float, float, float] = Field(
        (0.5, 0.3, 2.0),
        description="as min_sigma, for measurements registered straight from a confident prior: their "
        "errors are local (no node step to slide metres along the road), so they may count for more. With "
        "1 m the odometry's scale error outweighed them: the filter ran 0.5 m ahead of measurements right "
        "to 0.05 m (replays with direct_max_sigma_deg 2, highway same-run: fused longitudinal MAE 0.50 -> "
        "0.30 m; KITTI 00 same-run 0.10 -> 0.04 m)",
    )
    min_sigma: tuple[float, float, float] = Field(
        (2.4, 0.3, 2.0),
        description="floor of the S-BEV measurement's sigmas (longitudinal m, lateral m, heading deg): the map's "
        "covariance is fitted on its own held-out frames, easier than other weathers and lanes, and a "
        "registration seeded by the filter is not independent of it. With a 1 m floor one wrong first "
        "measurement (10 m along the road, at night) collapsed the filter onto itself. Heading 2 deg, not "
        "the map's 0.4: from the highway's other lane the heading errs 3 deg (node step) and 0.6 (direct); "
        "with 1 deg a run of them turned the filter 5 deg and odometry carried it 6 m aside",
    )
    spread_sigma_scale: float = Field(
        3.0,
        ge=0.0,
        description="a direct measurement's longitudinal sigma is this many times its registration's spread "
        "along the road (never below min_sigma_direct), not the map's (0: the map's, floored). The map's is "
        "fitted on frames relocalized without a prior: on a highway whose stretches look alike, metres (11.7 m); "
        "a registration near a confident prior errs only within its window, and its spread says how much",
    )
    # The first S-BEVs of a drive are sparse (accumulation has just begun): KITTI 00 at night
    # filled 1.0 and 1.6 % of the raster in its first two frames (its median 10.8 %, the map's
    # keyframes 25.7 %), both were matched 11 m ahead and 2 m aside, agreed with each other (the
    # filter's consensus), and the filter, tight on them, gated out the right ones for 2 s
    anchor_min_fill: float = Field(
        0.15,
        ge=0.0,
        le=1.0,
        description="until an S-BEV measurement has been fused since the filter's (re)start, an S-BEV "
        "filling less than this share of what the map's keyframes fill (their median) is measured and "
        "reported but not fused, nor held for a consensus (0: every S-BEV may anchor)",
    )
    use_gnss: bool = True
    use_sbev: bool = True


def placed(meas: Measurement) -> bool:
    """False for a registration that agreed nowhere (score 0: the query overlapped no reference
    cell of its class, and its pose is the search window's corner, not a place)."""
    return meas.score is None or not meas.score <= 0.0  # None (the regressor's pose) and NaN are not judged


@dataclass(frozen=True)
class StepResult:
    measurement: Measurement | None
    accepted: bool  # the measurement passed the filter's gate
    searched_nodes: int  # how many nodes the retrieval considered
    pose_map: np.ndarray  # filtered (3,)
    covariance: np.ndarray  # (3, 3)
    timings_ms: dict[str, float]


def too_sparse_to_anchor(localizer: Localizer, filt: LocalizationFilter, conf: TrackConfig, raster: np.ndarray) -> bool:
    """The filter awaits its anchor (no S-BEV fused since its (re)start) and ``raster`` fills less
    than ``anchor_min_fill`` of what the map's keyframes fill (never on a map without keyframes)."""
    if filt.anchored or conf.anchor_min_fill <= 0 or not np.isfinite(localizer.map_filled_share):
        return False
    return filled_share(raster) < conf.anchor_min_fill * localizer.map_filled_share


def allowed_nodes(localizer: Localizer, filt: LocalizationFilter, conf: TrackConfig) -> np.ndarray | None:
    """Nodes the prior allows, or None to search the whole map (not gated, not confident, or lost)."""
    if not conf.gated or not filt.initialised or lost(filt, conf):
        return None
    if position_sigma_m(filt) > conf.gate_max_sigma_m:
        return None
    nodes = nodes_in_prior(localizer.nodes_map, filt.x, filt.P, localizer.reach_m, localizer.reach_rad)
    return nodes if len(nodes) else None


def lost(filt: LocalizationFilter, conf: TrackConfig) -> bool:
    """This frame searches the whole map: ``gate_release_after`` measurements in a row not fused
    (gated out, or held for a consensus that none gave), and (with ``lost_global_every`` > 1) it is
    one of the frames that retry globally. (Counted by rejections alone, a filter waiting for a
    consensus after a re-anchoring searched the whole map on every frame, and no two agreed.)"""
    extra = filt.unfused_in_row - conf.gate_release_after
    return extra >= 0 and extra % conf.lost_global_every == 0


def measurement_covariance(
    cov_vehicle: np.ndarray, min_sigma: tuple[float, float, float], long_sigma_m: float | None = None
) -> np.ndarray:
    """``cov_vehicle`` (3, 3; long, lat, heading) with each sigma raised to at least ``min_sigma``
    (m, m, deg); with ``long_sigma_m``, the longitudinal sigma is that instead (never below its
    floor); correlations kept."""
    floor = np.array([min_sigma[0], min_sigma[1], np.deg2rad(min_sigma[2])])
    sigmas = np.maximum(np.sqrt(np.maximum(np.diag(cov_vehicle), 0.0)), floor)
    if long_sigma_m is not None:
        sigmas[0] = max(long_sigma_m, floor[0])
    return covariance_with_sigmas(cov_vehicle, sigmas)


def position_sigma_m(filt: LocalizationFilter) -> float:
    """The filter's largest position sigma (the major axis of its position ellipse)."""
    return float(np.sqrt(max(np.linalg.eigvalsh(filt.P[:2, :2]))))


def confident(filt: LocalizationFilter, max_sigma_m: float, max_sigma_deg: float) -> bool:
    """The filter's largest position sigma and its heading sigma are both below these."""
    return position_sigma_m(filt) < max_sigma_m and np.sqrt(max(filt.P[2, 2], 0.0)) < np.deg2rad(max_sigma_deg)


def track_step(
    localizer: Localizer,
    filt: LocalizationFilter,
    conf: TrackConfig,
    t_s: float,
    speed_mps: float,
    yaw_rate_radps: float,
    embedding: np.ndarray | None = None,
    raster: np.ndarray | None = None,
    gnss_xy_m: np.ndarray | None = None,
    gnss_sigma_m: float | None = None,
    measurement: Measurement | None = None,
) -> StepResult:
    """Advance ``filt`` in place by one frame. Give the S-BEV ``raster`` (with its ``embedding``
    when already encoded; a registering localizer needs the raster), or a ``measurement`` made
    elsewhere (a baseline's) to fuse as it is.

    Inputs are checked before the filter changes (the filter itself refuses NaN and time going back).
    """
    timings: dict[str, float] = {}
    t0 = time.perf_counter()
    filt.check_time(t_s)
    filt.predict(t_s, speed_mps, yaw_rate_radps)
    if conf.use_gnss and gnss_xy_m is not None:
        filt.update_gnss(t_s, gnss_xy_m, float(gnss_sigma_m if gnss_sigma_m is not None else 5.0))
    timings["filter_predict"] = (time.perf_counter() - t0) * 1e3
    meas, accepted, searched = None, False, 0
    if measurement is not None:
        meas = measurement
    elif conf.use_sbev and (embedding is not None or raster is not None):
        if raster is not None:
            localizer.check_raster(raster)
        if raster is None or localizer.has_content(raster):  # a blank S-BEV says nothing: odometry alone
            meas, searched = _measure_sbev(localizer, filt, conf, embedding, raster, timings)
    # one placed nowhere is reported, not fused: it would start or move the filter to a place
    # nothing was seen at; nor is a sparse one fused before the filter is anchored
    if (
        meas is not None
        and placed(meas)
        and not (raster is not None and too_sparse_to_anchor(localizer, filt, conf, raster))
    ):
        t = time.perf_counter()
        floor = conf.min_sigma_direct if meas.direct else conf.min_sigma
        long_sigma = None
        if meas.direct and conf.spread_sigma_scale > 0 and np.isfinite(meas.spread_long_m):
            long_sigma = conf.spread_sigma_scale * meas.spread_long_m
        cov = measurement_covariance(localizer.covariance_vehicle, floor, long_sigma)
        source = SOURCE_EXTERNAL if measurement is not None else SOURCE_DIRECT if meas.direct else SOURCE_NODE
        accepted = filt.update_pose(t_s, meas.pose_map, cov, source)
        timings["filter_update"] = (time.perf_counter() - t) * 1e3
    timings["total"] = (time.perf_counter() - t0) * 1e3
    return StepResult(meas, accepted, searched, filt.x, filt.P, timings)


def _measure_sbev(
    localizer: Localizer,
    filt: LocalizationFilter,
    conf: TrackConfig,
    embedding: np.ndarray | None,
    raster: np.ndarray | None,
    timings: dict[str, float],
) -> tuple[Measurement, int]:
    """The S-BEV's measurement, searched and seeded as the filter's state allows, and how many
    nodes the search considered."""
    t = time.perf_counter()
    timings["encode"] = 0.0  # a direct measurement needs no embedding: the localizer encodes only if it must
    allowed = allowed_nodes(localizer, filt, conf)
    seeded = conf.prior_seeded and allowed is not None
    meas = localizer.measure(
        None if embedding is None else embedding[None],
        conf.vote_k,
        allowed,
        None if raster is None else raster[None],
        filt.x[None] if seeded else None,
        filt.P[None] if seeded and conf.prior_window_sigmas > 0 else None,
        conf.prior_window_sigmas,
        # not right after the filter refused a direct one: that says the filter is off. A refused
        # node step says nothing of the prior (from the other lane it can read the wrong lane)
        seeded
        and (filt.rejected_in_row == 0 or filt.last_rejected_source != SOURCE_DIRECT)
        and confident(filt, conf.direct_max_sigma_m, conf.direct_max_sigma_deg),
        timings,
        confident(filt, conf.climb_max_sigma_m, conf.climb_max_sigma_deg),
    )[0]
    timings["match_regress"] = (time.perf_counter() - t) * 1e3 - timings["encode"]
    return meas, len(localizer.nodes_map) if allowed is None else len(allowed)
