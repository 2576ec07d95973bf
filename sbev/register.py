"""Fine pose by registration: slide and turn an S-BEV over a node's reference S-BEV (the node's
usual view, in the node's frame) and keep the pose where their classes agree most.

Beyond the paper: its regressor learns the pose from the embedding; here the raster itself is
aligned, coarse to fine. At each candidate heading the query is turned about the vehicle and
every translation is scored by

    score(t) = (1 + w) * [cells whose classes agree] - w * [cells occupied in both]

so a shift that lays road on building loses what one that lays road on road wins: the coarse
pass scores all shifts at once by a DFT cross-correlation summed over class groups (cells twice
as large), the fine pass counts the few shifts around its optimum cell by cell. The position
along x is then searched again, near that optimum, with dashes and posts alone (``along_classes``).
numpy and OpenCV, no training; thread-safe (references are cached under a lock).
"""

from __future__ import annotations

import dataclasses
import functools
import threading
from collections import OrderedDict
from dataclasses import dataclass
from typing import Literal, NamedTuple

import cv2
import numpy as np
from pydantic import BaseModel, ConfigDict, Field

from sbev.bev import BevSpec, pix_from_vehicle
from sbev.errors import BevError
from sbev.geometry import angle_diff, se2_compose, se2_relative, se2_weighted_mean
from sbev.keyframe_fill import KeyframeFillConfig, fill_from_neighbours
from sbev.keyframe_gaps import relocalize_reach_m

# class id -> group (0 = not scored). Classes a segmenter confuses in bad weather share a group;
# few groups keep the DFTs few. Lane markings have their own: they are the long thin lines that fix
# heading and lateral offset, and merged with road they counted for nothing (registered from the
# truth, KITTI 00 night: heading MAE 0.67 deg merged, 0.37 apart).
_GROUPS_BY_NAME = {
    "road": 1,
    "lane_marking": 6,
    "sidewalk": 2,
    "terrain": 3,
    "snow": 3,
    "vegetation": 3,
    "tree": 4,
    "fence": 5,
    "wall": 5,
    "building": 5,
    "pole": 4,
    "traffic_sign": 4,
    "traffic_light": 4,
    "static_other": 5,
}


class RegisterConfig(BaseModel):
    """How far from the first guess the search reaches and how finely it steps."""

    model_config = ConfigDict(frozen=True, extra="forbid")

    search_x_m: float = Field(10.0, gt=0.0, description="half-window along the node's x around the guess")
    search_y_m: float = Field(3.0, gt=0.0, description="half-window along the node's y around the guess")
    search_deg: float = Field(4.0, ge=0.0, description="half-window of headings around the guess")
    coarse_step_deg: float = Field(1.0, gt=0.0)
    coarse_factor: int = Field(2, ge=1, le=8, description="the coarse pass runs on rasters this many times smaller")
    fine: bool = Field(True, description="refine at full resolution around the coarse optimum")
    fine_step_deg: float = Field(0.5, gt=0.0)
    mismatch_weight: float = Field(1.0, ge=0.0)
    # Road, kerbs and walls run along the road: along it they say only where they start and stop
    # being seen, which fog moves (its S-BEVs see road 15 m ahead, the map 38: registered from the
    # truth they read +3.5 m, highway other lane). Dashes and posts say where along the road one is.
    along_classes: tuple[str, ...] = Field(
        ("lane_marking", "pole", "tree", "traffic_sign", "traffic_light"),
        description="once heading and offset are found, the position along x is searched again with "
        "these classes alone (where the query shows enough of them); (): all classes decide it",
    )
    # dashes repeat (urban: every 6 m): searched wider, the along pass takes a wrong one
    along_window_m: float = Field(
        1.5, gt=0.0, description="half-window of that search, around the position all classes found"
    )


# how the near step searches headings: against each keyframe, or the nearest alone (KeyframeRefiner)
KeyframeCoarse = Literal["each", "nearest"]


class KeyframeConfig(BaseModel):
    """Registration's second step: against the mapping frames nearest to the first step's pose,
    each in its own frame. A node's average is seen from the node; a query metres away sees the
    same things from elsewhere, and stereo's range errors do not cancel. A mapping frame seen from
    nearly where the query stands does: the longitudinal error falls several times."""

    model_config = ConfigDict(frozen=True, extra="forbid")

    spacing_m: float = Field(2.0, ge=0.0, description="the build keeps training frames this far apart (0: none)")
    # At a corner the vehicle turns 20 degrees in 2 m: a query between two keyframes stood beyond the
    # relocalizing heading window of both, and took a keyframe metres off (KITTI 00 on one map,
    # Table II heading MAE morning 0.47 -> 0.19 deg with 4)
    spacing_deg: float = Field(
        4.0, ge=0.0, description="... or turned this far from the last one kept (0: distance alone)"
    )
    search: RegisterConfig = RegisterConfig(search_x_m=1.5, search_y_m=1.0, search_deg=1.5)
    candidates: int = Field(2, ge=1, le=8, description="nearest keyframes registered against")
    # A relocalization has one frame and no filter to average its noise: each keyframe's own stereo
    # and segmenter errors move its registration a few centimetres its own way, and more keyframes
    # fused average that out (KITTI 00, Table II; docs/experiments.md's "Relocalization fuses more keyframes").
    # Tracking keeps candidates: the filter averages frames, and each keyframe costs a tracked frame time
    relocalize_candidates: int | None = Field(
        6,
        ge=1,
        le=8,
        description="relocalizing, the near step from the keyframe found fuses this many nearest keyframes "
        "(None: candidates)",
    )
    relocalize_fuse_share: float | None = Field(
        0.6,
        gt=0.0,
        le=1.0,
        description="relocalizing, the near step's fuse_share (None: fuse_share)",
    )
    # A registration is drawn toward its keyframe's viewpoint, more from behind it: on the highway
    # (a keyframe every 2.4 m) from the truth against one keyframe, 0.6 m ahead for a vehicle 1-2.5 m
    # behind it, 0.05-0.3 m back for one as far ahead; on KITTI 00 (a keyframe every 2 m, frames a
    # metre apart) under 0.1 m either way, and the two nearest, one either side, cancel it better
    behind_first: bool = Field(
        False,
        description="the candidates are the nearest keyframes behind the vehicle (nearest first), those ahead "
        "only where too few are behind",
    )
    # Each keyframe's S-BEV carries its own stereo range errors; two seen from either side of the
    # vehicle err apart, and their poses' mean errs less than the better one's (replays of KITTI 00
    # fog, rain and night on one map: wrong nodes 31 -> 19, fog's raw longitudinal MAE 0.18 -> 0.12 m)
    fuse_share: float = Field(
        0.8,
        gt=0.0,
        le=1.0,
        description="the near step refines every candidate whose coarse agreement is at least this share of "
        "the best's, and averages the poses of those whose refined agreement is too, weighted by agreement "
        "(1: the best alone)",
    )
    # the coarse pass runs on cells twice as large: of keyframes agreeing nearly alike there, the
    # best may be metres off (KITTI 00 fog on one map, Table II x MAE 0.33 -> 0.27 m with 0.9)
    relocalize_share: float = Field(
        0.7,
        gt=0.0,
        le=1.0,
        description="relocalizing, every keyframe whose coarse agreement is at least this share of the best's is "
        "refined, and of those whose refined agreement is too the best by relocalize_along_weight is taken "
        "(1: the best coarse one)",
    )
    # Road, terrain and walls agree along a straight road wherever one stands: in snow a keyframe
    # 16 m behind the vehicle outscored those beside it (1323 against 1182 cells) while the
    # along_classes agreed 86 against 355 cells; KITTI 00 on one map, Table II x MAE snow 0.40 ->
    # 0.16 m, fog 0.32 -> 0.23 m, other lane 0.54 -> 0.34 m with 0.7 and 2 (docs/experiments.md)
    relocalize_along_weight: float = Field(
        2.0,
        ge=0.0,
        description="relocalizing, the keyframe taken is that of the best agreement plus this many times the "
        "agreement of search.along_classes alone at its pose (0: all classes alike)",
    )
    # The highway repeats every 12 m (its dashes, the guardrail's posts every 4 m): of a node's
    # keyframes several stretches agree within a few percent, and how much road each filled, not
    # where the vehicle stands, ranks them. What does not repeat (a bush, a tree, a pole, a sign)
    # says which; few cells, so it breaks near-ties instead of adding to the total (replays of the
    # shipped suites' maps, Table II x MAE: docs/experiments.md's "Landmarks break relocalization's ties")
    relocalize_landmark_tie: float = Field(
        0.05,
        ge=0.0,
        lt=1.0,
        description="relocalizing, of the keyframes whose total (agreement plus relocalize_along_weight's) is "
        "within this share of the best's, the one on whose landmark_classes the query agrees most is taken "
        "(a tie by the total; 0: off, the best total)",
    )
    # Stretches that repeat lie metres apart and face alike. On KITTI 00 near-ties are mostly
    # neighbouring keyframes, which the near step (all classes) settles; and at one sunset corner
    # the landmarks took a keyframe 6 m off facing 25 deg away (its Table II heading MAE 0.47 ->
    # 0.55 deg for that one frame of 319)
    relocalize_landmark_min_m: float = Field(
        4.0,
        ge=0.0,
        description="the landmarks' keyframe replaces the best total's only this far from it or farther",
    )
    relocalize_landmark_max_turn_deg: float = Field(3.0, ge=0.0, description="... and only facing within this of it")
    # A vehicle in the other lane matches a lane aside as well, on another stretch: with the
    # highway's 144 x 480 segmenter and a 0.3 tie, 8 of 227 of its frames took such a keyframe,
    # 3.5 m across and 9-33 m along; with this guard at 1 m, 1 did (Table II y MAE 0.185 -> 0.078 m,
    # a replay; docs/experiments.md's "A finer segmenter for the highway")
    relocalize_landmark_max_across_m: float = Field(
        1.0,
        ge=0.0,
        description="... and only where it places the vehicle within this across the road of where the best "
        "total's does (repeating stretches lie along the road, not across it)",
    )
    # A keyframe strewn with landmarks (a bush-lined stretch, or terrain the segmenter took for
    # bush in rain) agreed with the query's few here and there wherever it was registered, and
    # outscored the keyframe where the vehicle stood, whose landmarks agreed in 0-4 cells (the
    # highway on adc1695's map, every 4th frame: 13-27 % of frames 4 m or more off along the road).
    # Off: on the highway suite it took Table II x in the other lane 3.70 -> 3.27 m but in its fog
    # 3.92 -> 4.05 m, and that fog's node accuracy 98.8 -> 98.6 % (docs/experiments.md's "Landmarks beyond chance")
    relocalize_landmark_beyond_chance: bool = Field(
        False,
        description="relocalize_landmark_tie counts the landmarks' agreement beyond the agreement they would "
        "reach strewn at random over the cells both the query and the keyframe fill (false: as counted)",
    )
    landmark_classes: tuple[str, ...] = Field(
        ("vegetation", "tree", "pole", "traffic_sign", "traffic_light"),
        description="what stands in one place along the road (relocalize_landmark_tie): no lane markings, which repeat",
    )
    # the other lane's vehicle stands a lane (3.5 m) aside of every keyframe: within 1 m across it
    # was registered a metre short (KITTI 00 on one map, other lane Table II y MAE 0.52 -> 0.14 m,
    # docs/experiments.md). Two lanes aside (7 m) lay beyond the 3.5 m there was: a three-lane urban
    # road's car two lanes over, Table II y 1.84 -> 0.29 m, theta 4.2 -> 1.1 deg with 7.5 (a replay;
    # docs/experiments.md's "Lanes further aside"), KITTI 00 and the highway within a few mm. Relocalization
    # has a registrar of its own, so the tracked frames' DFT stays the size their windows need
    relocalize_y_m: float = Field(
        7.5, gt=0.0, description="relocalizing, the half-window across each keyframe (the near step keeps search's)"
    )
    # A relocalization has one frame and no filter to average its heading. Refined at three headings
    # 0.75 deg apart instead of 0.5, its parabola spans more of the agreement's peak: Table II heading
    # MAE fell in every car's new drive of four suites (KITTI 00 sunset 0.209 -> 0.188 deg, urban fog
    # 0.244 -> 0.205). The tracked frames keep search's: their climbs step by it, and 0.75 there cost
    # a tracked frame 43 % more time (docs/experiments.md's "Relocalization's own fine heading step")
    relocalize_fine_step_deg: float | None = Field(
        0.75,
        gt=0.0,
        description="relocalizing, the fine heading step of its registrations (the node's keyframes and the near "
        "step after them); None: search.fine_step_deg",
    )
    # Keyframes stand spacing_m apart but twice that where the build held a frame out (the same-run
    # split) or the mapping vehicle sped up: a vehicle half-way between two lay beyond both windows,
    # and a repeating stretch elsewhere won (the highway's same-run, Table II x MAE 1.70 -> 0.11 m
    # with 0.3, its new drives' 2.5-3.6 -> 2.4-3.5 m, every 2nd frame; 0.6 reached too far:
    # docs/experiments.md's "Relocalization reaches across the keyframes' gaps")
    relocalize_gap_margin_m: float | None = Field(
        0.3,
        ge=0.0,
        description="relocalizing, each keyframe's half-window along the road reaches half-way to its farther "
        "neighbour in its lane plus this (sbev.keyframe_gaps), never under search.search_x_m nor over "
        "prior_window_m (a quarter of the dashes' period); None: search.search_x_m for every keyframe",
    )
    # In fog and snow the segmenter labels whole regions another class than the map's (terrain as
    # building, 1658 cells of one fog frame); counted against, they drew the relocalized pose metres
    # off. Counting them less everywhere cost the other lane what it gained in fog (KITTI 00 on one
    # map, Table II x MAE fog 0.24 -> 0.14 m, other lane 0.13 -> 0.20 m with 0.5; tracking with it,
    # the highway's node accuracy fell 99.1 -> 98.4 %), so only a relocalization that disagrees
    # widely runs again with it (Table II x MAE fog 0.25 -> 0.14 m, the other lane's unchanged:
    # docs/experiments.md's KITTI 00 section)
    relocalize_mismatch_weight: float = Field(
        0.5,
        ge=0.0,
        description="relocalizing, where the pose found disagrees too much (relocalize_disagreement), the "
        "relocalization runs again with this mismatch_weight, and its pose is taken",
    )
    # the share of the cells the query and its nearest keyframe both fill whose groups differ, at the
    # relocalized pose: KITTI 00 on one map, median 0.14 in morning, 0.16 in the other lane, 0.22 in
    # fog, 0.25 in snow; frames above 0.3 erred 0.2-1.3 m along (every 6th frame, docs/experiments.md)
    relocalize_disagreement: float = Field(
        0.25,
        gt=0.0,
        le=1.0,
        description="relocalizing, a pose that disagrees with its nearest keyframe on more than this share of the "
        "cells both fill is relocalized again with relocalize_mismatch_weight (1: never)",
    )
    # A tracker's prior that is metres wide (its first frames, from GNSS and the node step) was
    # searched within search.search_x_m of it alone: a registration 2-4 m off could not come back,
    # was fused as direct and tight, and every later one was seeded there (the highway's other lane
    # in fog locked 3.5-5 m ahead at frame 18 and walked on to 9 m). Where dashes repeat every P m,
    # keep this and search.along_window_m under P / 4, so the dashes decide within half a period
    prior_search_x_m: float | None = Field(
        None,
        gt=0.0,
        description="the half-window along the road a tracker's prior may widen the near step's search to "
        "(where the prior is that uncertain); None: search.search_x_m, the near step's own",
    )
    # The highway's 3 m windows (P / 4 of its 12 m dashes) had to be set in its suite; a user's road
    # with other dashes had no way to get them. The build measures P from the keyframes themselves
    # (sbev.dashes: the KITTI 00 route 5.9 m, the highway 12.0 m)
    windows_from_dashes: bool = Field(
        True,
        description="the build measures the period P at which the map's dashed lane lines repeat and widens "
        "prior_search_x_m and search.along_window_m to P / 4 (P to the half metre, at most relocalize_y_m) "
        "where they are narrower; the bundle's metrics record P",
    )
    max_distance_m: float = Field(
        6.0, gt=0.0, description="no keyframe this near (nor beside_m): the first step's pose stands"
    )
    # A car two lanes aside of the mapping one (7 m) had no keyframe within max_distance_m, and its
    # tracked frames kept the first step's pose (a three-lane urban road: raw lat / long MAE 1.68 /
    # 2.45 m, 0.08 / 0.18 with (4, 8)). Wider everywhere, a keyframe metres along the road stood in
    # where none was near (the highway's other lane, fused longitudinal 0.19 -> 0.21 m with 10 m)
    beside_m: tuple[float, float] = Field(
        (4.0, 8.0),
        description="a keyframe beyond max_distance_m is still a candidate within this far along and across its "
        "own axes (x, y m: a vehicle lanes aside of the mapping one); (0, 0): none",
    )
    max_heading_deg: float = Field(30.0, gt=0.0, description="keyframes facing another way are not candidates")
    cache_size: int = Field(64, ge=0, description="keyframe spectra kept (least recently used go)")

    @property
    def relocalize_near(self) -> tuple[int, float]:
        """How many nearest keyframes the near step after a relocalization fuses, and its
        fuse share: ``relocalize_candidates`` and ``relocalize_fuse_share``, or tracking's where None."""
        return self.relocalize_candidates or self.candidates, self.relocalize_fuse_share or self.fuse_share

    @property
    def prior_window_m(self) -> float:
        """How far along the road a prior's window may reach: ``prior_search_x_m``, never under
        the near step's own ``search.search_x_m``."""
        return max(self.search.search_x_m, self.prior_search_x_m or self.search.search_x_m)

    def widened_for_dashes(self, period_m: float) -> KeyframeConfig:
        """This config with the windows along the road widened to a quarter of a dash period (never
        narrowed: a window under P / 4 already lets the dashes decide). Painted periods are whole or
        half metres; rounding to them keeps a map whose windows are already P / 4 exactly as it is."""
        window = min(round(2.0 * period_m) / 8.0, self.relocalize_y_m)
        update: dict = {}
        if window > self.prior_window_m:
            update["prior_search_x_m"] = window
        if window > self.search.along_window_m:
            update["search"] = self.search.model_copy(update={"along_window_m": window})
        return self.model_copy(update=update) if update else self


class FinePoseConfig(BaseModel):
    """Which fine pose a map's measurements use: the paper's regressor, or registration seeded by it."""

    model_config = ConfigDict(frozen=True, extra="forbid")

    method: Literal["regressor", "register"] = "register"
    search: RegisterConfig = RegisterConfig()
    candidates: int = Field(
        3, ge=1, le=16, description="distinct retrieved nodes registered against; best agreement wins"
    )
    keyframes: KeyframeConfig = KeyframeConfig()


@dataclass(frozen=True)
class Registration:
    pose_rel: np.ndarray  # (3,) vehicle in the node's frame
    score: float  # agreement at the optimum, in full-resolution cells (higher is better)
    spread_x_m: float  # how far along the reference's x the agreement stays near its peak (std, m)


def class_groups(class_names: tuple[str, ...]) -> np.ndarray:
    """Lookup table class id -> group id (0: not scored), for a map's class table."""
    return np.array([_GROUPS_BY_NAME.get(n, 0) for n in class_names], np.uint8)


def _move(raster: np.ndarray, spec: BevSpec, theta_rad: float, shift_rc: tuple[int, int] = (0, 0)) -> np.ndarray:
    """The raster turned by ``theta`` about the vehicle, then shifted by whole cells:
    out(v) = in(R(-theta) (v - s)). A vehicle at (t, theta) in a node's frame sees the node's
    view as the turned raster shifted by t; what the move carries off the raster is dropped."""
    c, s = np.cos(-theta_rad), np.sin(-theta_rad)
    pix, inv = _pix_and_inverse(spec)
    turn = pix @ np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]]) @ inv
    shift = np.array([[1.0, 0.0, -shift_rc[1]], [0.0, 1.0, -shift_rc[0]], [0.0, 0.0, 1.0]])
    n = spec.size_px
    return cv2.warpAffine(
        raster, (turn @ shift)[:2], (n, n), flags=cv2.INTER_NEAREST | cv2.WARP_INVERSE_MAP, borderValue=0
    )


@functools.lru_cache(maxsize=8)
def _pix_and_inverse(spec: BevSpec) -> tuple[np.ndarray, np.ndarray]:
    pix = pix_from_vehicle(spec)
    return pix, np.linalg.inv(pix)


@functools.lru_cache(maxsize=16)
def _block_fields(n_groups: int, factor: int) -> tuple[np.ndarray, np.ndarray, int]:
    """For ``_channels``: (group id -> its one bit-field set to 1, each field's shift, field width).
    A field holds one group's count over an (f x f) block, 0..f^2, so a block's fields sum
    without carrying into each other."""
    bits = (factor * factor).bit_length()
    dtype = np.uint32 if n_groups * bits <= 32 else np.uint64
    shifts = (bits * np.arange(n_groups)).astype(dtype)
    code = np.zeros(256, dtype)
    code[1 : n_groups + 1] = np.ones(n_groups, dtype) << shifts
    return code, shifts[:, None, None], bits


def _channels(groups: np.ndarray, n_groups: int, factor: int) -> np.ndarray:
    """(S, S) group ids -> (G, S/f, S/f) float32 shares of each group 1..G per (f x f) block, C-contiguous
    (a transposed view's planes cost OpenCV a copy each). The counts are added as bit-fields of
    one word per cell, all groups at once: a quarter faster than a bincount over (block, group)."""
    if factor == 1:
        return (groups[None] == np.arange(1, n_groups + 1, dtype=groups.dtype)[:, None, None]).astype(np.float32)
    code, shifts, bits = _block_fields(n_groups, factor)
    cells = code[groups]
    total = cells[::factor, ::factor].copy()
    for i in range(factor):
        for j in range(factor):
            if i or j:
                total += cells[i::factor, j::factor]
    counts = (total[None] >> shifts) & code.dtype.type((1 << bits) - 1)
    return counts.astype(np.float32) * (1.0 / factor**2)


def _vertex(a: float, b: float, c: float) -> float:
    """Offset of a parabola's peak through three equally spaced samples, in steps (|.| <= 0.5)."""
    d = a - 2 * b + c
    return 0.0 if d >= 0 else float(min(max(0.5 * (a - c) / d, -0.5), 0.5))  # np.clip: 15x as long


def _spectrum(plane: np.ndarray, pad: int) -> np.ndarray:
    """OpenCV's packed (CCS) real DFT of one (S, S) plane zero-padded to (pad, pad)."""
    n = plane.shape[0]
    padded = cv2.copyMakeBorder(plane, 0, pad - n, 0, pad - plane.shape[1], cv2.BORDER_CONSTANT, value=0)
    return cv2.dft(padded, nonzeroRows=n)


class _Level:
    """One resolution: padded DFT size and the spectra of a reference. OpenCV's real DFT, a plane
    at a time (as fast as scipy's over a (P, P, G) stack at the coarse pass's size, three times
    faster at full resolution); empty query planes are skipped."""

    def __init__(self, channels: np.ndarray, pad: int, weight: float):
        spectra = np.stack([_spectrum(c, pad) for c in channels])  # (G, P, P) packed
        self.pad = pad
        # score = (1 + w) sum_g A_g Q_g - w (sum_g A_g)(sum_g Q_g) = sum_g Q_g [(1 + w) A_g - w sum_h A_h]
        self.kernel = np.ascontiguousarray((1.0 + weight) * spectra - weight * spectra.sum(axis=0, keepdims=True))

    def scores(self, query: np.ndarray) -> np.ndarray:
        """score[drow, dcol] (circular indices) of the query (G, S, S) shifted by (drow, dcol) cells."""
        acc = np.zeros((self.pad, self.pad), np.float32)
        present = query.reshape(len(query), -1).any(axis=1)  # an empty plane's spectrum is zero
        for g in np.flatnonzero(present):
            acc += cv2.mulSpectrums(self.kernel[g], _spectrum(query[g], self.pad), 0, conjB=True)
        return cv2.idft(acc, flags=cv2.DFT_REAL_OUTPUT | cv2.DFT_SCALE)


def _peak(score: np.ndarray, rows: np.ndarray, cols: np.ndarray) -> tuple[float, float, float, np.ndarray]:
    """Peak of ``score`` over the shifts ``rows`` x ``cols`` (signed cells), refined to a
    fraction of a cell by a parabola through the peak and its neighbours; and the best score
    of each row shift (len(rows),)."""
    pad = score.shape[0]
    window = score[np.ix_(rows % pad, cols % pad)]
    i, j = np.unravel_index(int(np.argmax(window)), window.shape)
    r, c = int(rows[i]), int(cols[j])
    at = lambda dr, dc: float(score[(r + dr) % pad, (c + dc) % pad])  # noqa: E731
    dr, dc = _vertex(at(-1, 0), at(0, 0), at(1, 0)), _vertex(at(0, -1), at(0, 0), at(0, 1))
    return float(window[i, j]), r + dr, c + dc, window.max(axis=1)


# a group id as one bit per group plus 0x80 for "occupied": two cells' AND is nonzero where both
# are occupied and above 0x80 where their groups agree (groups 1..7)
_OCCUPIED = 0x80
_BITS = np.zeros(256, np.uint8)
_BITS[1:8] = _OCCUPIED | (1 << np.arange(7))
if max(_GROUPS_BY_NAME.values()) > 7:  # an eighth group would count as empty
    raise BevError("class groups must fit the seven group bits of _BITS")


def _bits(groups: np.ndarray) -> np.ndarray:
    """Group ids (0: empty) -> cells for ``_agreement``."""
    return _BITS[groups]


def _windows(raster: np.ndarray, n: int) -> np.ndarray:
    """(M, M, n, n) view: the (n, n) window of a square raster at each (row, column) offset. As
    numpy's ``sliding_window_view``, without its checks (15 of the 16 µs it took a call)."""
    raster = np.ascontiguousarray(raster)
    step_r, step_c = raster.strides
    m = raster.shape[0] - n + 1
    return np.ndarray((m, m, n, n), raster.dtype, buffer=raster, strides=(step_r, step_c, step_r, step_c))


@functools.lru_cache(maxsize=8)
def _no_bits(cells: int) -> np.ndarray:
    """(1, cells) zeros: a row's Hamming distance to it is its count of set bits."""
    row = np.zeros((1, cells), np.uint8)
    row.flags.writeable = False
    return row


def _set_bits(rows: np.ndarray) -> np.ndarray:
    """(K,) int64 count of set bits of each row of ``rows`` (K, C) uint8, contiguous: OpenCV's
    Hamming distance to a zero row, one SIMD pass (numpy's bitwise_count and a sum over the
    counts took five times as long)."""
    dist, _ = cv2.batchDistance(rows, _no_bits(rows.shape[1]), cv2.CV_32S, normType=cv2.NORM_HAMMING, K=1)
    return dist[:, 0].astype(np.int64)


def _agreement(
    reference: np.ndarray, border: int, query: np.ndarray, shifts_rc: np.ndarray, weight: float
) -> np.ndarray:
    """(K,) agreement of ``query`` (S, S) moved by each of ``shifts_rc`` (K, 2: whole rows, columns)
    with ``reference``, which lies inside a zero border of ``border`` cells (S + 2 border square),
    both as ``_bits``: (1 + w) [groups agree] - w [both occupied], over the raster (a cell moved
    off it sees nothing). Each shift's window of the reference ANDed with the query, its bits
    counted (a cell's AND holds the occupied bit where both are occupied, and a group bit too where
    they agree), all shifts in a few whole-array calls: a call per shift (OpenCV's) was as
    fast on one thread, and three times slower with 8 threads passing the GIL between its many calls."""
    n = query.shape[0]
    shifts_rc = np.asarray(shifts_rc, np.int64).reshape(-1, 2)
    if len(shifts_rc) and np.abs(shifts_rc).max() > border:
        raise BevError(f"a shift of {np.abs(shifts_rc).max()} cells reaches past the {border}-cell border")
    if not len(shifts_rc):
        return np.zeros(0)
    both_at = _windows(reference, n)[border + shifts_rc[:, 0], border + shifts_rc[:, 1]]  # (K, S, S), a copy
    both_at &= query
    flat = both_at.reshape(len(shifts_rc), -1)
    bits = _set_bits(flat)  # both occupied + agreeing
    flat &= np.uint8(_OCCUPIED)
    both = _set_bits(flat)
    return (1.0 + weight) * (bits - both) - weight * both


def _counted_peak(
    reference: np.ndarray, border: int, query: np.ndarray, weight: float, window: int
) -> tuple[float, float, float]:
    """Peak (score, row shift, column shift; cells, refined by a parabola) of ``query``'s
    agreement with ``reference`` over shifts within ``window`` < ``border`` cells (``_agreement``'s
    arguments): for a few shifts at full resolution this is several times cheaper than a
    correlation by DFT, and exact."""
    if reference.shape != (query.shape[0] + 2 * border,) * 2:
        raise BevError(f"query {query.shape} and reference {reference.shape} with a {border}-cell border differ")

    def at(shifts: np.ndarray) -> np.ndarray:  # (K, 2) row, column shifts -> (K,) scores
        return _agreement(reference, border, query, shifts, weight)

    d = np.arange(-window, window + 1)
    grid = np.stack(np.meshgrid(d, d, indexing="ij"), axis=-1).reshape(-1, 2)
    score = at(grid).reshape(len(d), len(d))
    i, j = np.unravel_index(int(np.argmax(score)), score.shape)
    around = np.array([(-1, 0), (1, 0), (0, -1), (0, 1)]) + (i, j)
    inside = ((around >= 0) & (around < len(d))).all(axis=1)
    near = np.empty(4)
    near[inside] = score[around[inside, 0], around[inside, 1]]
    if not inside.all():
        near[~inside] = at(around[~inside] - window)
    return (
        float(score[i, j]),
        i - window + _vertex(near[0], score[i, j], near[1]),
        j - window + _vertex(near[2], score[i, j], near[3]),
    )


class _Lattice:
    """A query's agreement with a reference at whole-cell shifts and headings ``theta0 + k * step``,
    for the points (k, row shift, column shift) of the box ``lo``..``hi`` (inclusive), counted as
    ``_agreement`` counts and kept: a climb asks for the same points again. Both rasters as
    ``_bits``; ``reference`` lies inside a zero border of ``margin`` cells."""

    def __init__(
        self,
        reference: np.ndarray,
        margin: int,
        query: np.ndarray,
        spec: BevSpec,
        weight: float,
        theta0_rad: float,
        step_rad: float,
        lo: np.ndarray,
        hi: np.ndarray,
    ):
        n = spec.size_px
        border = int(np.abs(np.concatenate([lo[1:], hi[1:]])).max())  # the largest shift asked for
        self._reference = np.zeros((n + 2 * border,) * 2, np.uint8)
        self._reference[border : border + n, border : border + n] = reference[margin : margin + n, margin : margin + n]
        self._border = border
        self._query, self._spec, self._weight = query, spec, weight
        self._theta0, self._step, self._lo = theta0_rad, step_rad, np.asarray(lo)
        self._known = np.full(tuple(np.asarray(hi) - self._lo + 1), np.nan)
        self._turned: dict[int, np.ndarray] = {}

    def scores(self, points: np.ndarray) -> np.ndarray:
        """(K,) agreement at ``points`` (K, 3) of the box."""
        at = tuple((np.asarray(points) - self._lo).T)
        todo: dict[int, set[tuple[int, int]]] = {}  # heading -> shifts (a point asked twice is counted once)
        for k, r, c in points[np.isnan(self._known[at])].tolist():
            todo.setdefault(k, set()).add((r, c))
        for k, shifts in todo.items():
            rc = np.array(sorted(shifts))
            self._known[k - self._lo[0], rc[:, 0] - self._lo[1], rc[:, 1] - self._lo[2]] = _agreement(
                self._reference, self._border, self._turn(k), rc, self._weight
            )
        return self._known[at]

    def heading(self, k: float) -> float:
        return self._theta0 + k * self._step

    def _turn(self, k: int) -> np.ndarray:
        if k not in self._turned:
            self._turned[k] = _move(self._query, self._spec, self.heading(k))
        return self._turned[k]


def _keep_close(found: list[tuple[int, Registration]], share: float) -> list[tuple[int, Registration]]:
    """Registrations whose agreement is at least ``share`` of the best's (the best alone where
    that is not positive), best first."""
    found = sorted(found, key=lambda f: -f[1].score)
    top = found[0][1].score
    return [f for f in found if f[1].score >= share * top] if top > 0 else found[:1]


def _window(conf: RegisterConfig, half: tuple[float, ...] | None) -> tuple[float, float, float]:
    """Half-window (x m, y m, heading deg) searched: ``half`` (x m, y m and optionally heading
    rad) where given, never wider than the config's."""
    hx, hy, h_deg = conf.search_x_m, conf.search_y_m, conf.search_deg
    if half is not None:
        hx, hy = min(half[0], hx), min(half[1], hy)
        if len(half) > 2:
            h_deg = min(float(np.rad2deg(half[2])), h_deg)
    return hx, hy, h_deg


def spread(profile: np.ndarray, step_m: float, temperature: float) -> float:
    """Standard deviation (m) of the shift, each of ``profile``'s shifts (``step_m`` apart)
    weighted exp((score - peak) / (temperature * |peak|)): near 0 for a sharp peak, 0.29 of
    the window's width for a flat one (uniform)."""
    peak = float(profile.max())
    w = np.exp((profile - peak) / (temperature * max(abs(peak), 1e-9)))
    at = np.arange(len(profile)) * step_m
    mean = float(w @ at / w.sum())
    return float(np.sqrt(w @ (at - mean) ** 2 / w.sum()))


class _References(NamedTuple):
    """What registration keeps of one reference raster."""

    coarse: _Level  # the coarse pass's spectra
    fine: np.ndarray | None  # ``_bits`` inside a FINE_WINDOW + 1 border, for ``_agreement``
    along: np.ndarray | None  # ``_bits`` of along_classes inside ``Registrar._along_border``


class Registrar:
    """Registers S-BEVs against a fixed set of reference rasters (one per node)."""

    FINE_WINDOW = 2  # full-resolution cells searched around the coarse optimum
    # for the spread along x: a shift whose agreement is this share of the peak's below it counts
    # e times less likely. Not in RegisterConfig: it changes no map, and a map's cache key is its config
    SPREAD_TEMPERATURE = 0.01
    # cells a climb looks (and moves) at most, each way, at a step: with 1, KITTI 00 snow's node
    # accuracy 99.24 -> 98.81 % (sbev bench localize), for no measurable time
    CLIMB_REACH = 2
    CLIMB_STEPS = 6  # moves a climb makes at most (each CLIMB_REACH cells and a fine heading step at most)
    ALONG_MIN_CELLS = 50  # fewer cells of along_classes than this: the search over all classes stands

    def __init__(
        self,
        references: np.ndarray,
        spec: BevSpec,
        class_names: tuple[str, ...],
        conf: RegisterConfig,
        cache_size: int | None = None,
    ):
        if references.ndim != 3 or references.shape[1:] != (spec.size_px, spec.size_px):
            raise BevError(f"references must be (nodes, {spec.size_px}, {spec.size_px}), got {references.shape}")
        if spec.size_px % conf.coarse_factor:
            raise BevError(f"S-BEV size {spec.size_px} is not divisible by coarse_factor {conf.coarse_factor}")
        self.spec, self.conf = spec, conf
        self._lut = class_groups(class_names)
        self._class_names = tuple(class_names)
        # class id -> _bits of its group (of its group among along_classes)
        self._bits_lut = _BITS[self._lut]
        self._filled_lut = np.where(self._lut > 0, _OCCUPIED, 0).astype(np.uint8)  # class id -> occupied alone
        self._along_bits = self.bits_of(conf.along_classes, "along_classes") if conf.along_classes else None
        self._n_groups = int(self._lut.max())
        self._references = references
        # spectra per reference; bounded where references are many (keyframes), least recent out
        self._cache: OrderedDict[int, _References] = OrderedDict()
        self._cache_size = cache_size
        self._lock = threading.Lock()
        n, f = spec.size_px, conf.coarse_factor
        # correlation is circular: the pad must exceed the raster by the largest shift searched.
        # The coarse pass searches around the guess, the fine one around a query pre-shifted there.
        self._reach_c = int(np.ceil(max(conf.search_x_m, conf.search_y_m) / (spec.m_per_px * f))) + 2
        self._pad_c = cv2.getOptimalDFTSize(n // f + self._reach_c + 1)
        # the along pass's shifts stay within its window of an optimum inside the search window
        # (from a guess near the reference); a wider one pads anew
        self._along_border = int(np.ceil((conf.search_x_m + conf.along_window_m) / spec.m_per_px)) + 2

    def _levels(self, node: int) -> _References:
        with self._lock:
            got = self._cache.get(node)
            if got is not None:
                self._cache.move_to_end(node)
        if got is None:
            g = self._lut[self._references[node]]
            w = self.conf.mismatch_weight
            coarse = _Level(_channels(g, self._n_groups, self.conf.coarse_factor), self._pad_c, w)
            fine = np.pad(_bits(g), self.FINE_WINDOW + 1) if self.conf.fine else None  # for _agreement
            along = None
            if self._along_bits is not None:
                along = np.pad(self._along_bits[self._references[node]], self._along_border)
            got = _References(coarse, fine, along)
            with self._lock:
                self._cache[node] = got
                while self._cache_size is not None and len(self._cache) > self._cache_size:
                    self._cache.popitem(last=False)
        return got

    def register(
        self, query: np.ndarray, node: int, guess_rel: np.ndarray, half_window: tuple[float, ...] | None = None
    ) -> Registration:
        """The pose of the vehicle that saw ``query`` in ``node``'s frame, searched around ``guess_rel``."""
        return self.register_best(query, [node], [guess_rel], None if half_window is None else [half_window])[1]

    def register_best(
        self,
        query: np.ndarray,
        nodes: list[int] | np.ndarray,
        guesses_rel: list[np.ndarray] | np.ndarray,
        half_windows: list[tuple[float, ...]] | np.ndarray | None = None,
    ) -> tuple[int, Registration]:
        """Coarse registration against each node (from its guess; within its half-window when
        given: x m, y m and optionally heading rad, never wider than the config's), the fine pass
        against the best only: (index of the best node, its registration)."""
        return self.register_close(query, nodes, guesses_rel, half_windows, 1.0)[0]

    def register_close(
        self,
        query: np.ndarray,
        nodes: list[int] | np.ndarray,
        guesses_rel: list[np.ndarray] | np.ndarray,
        half_windows: list[tuple[float, ...]] | np.ndarray | None,
        share: float,
        first_heading_rel: np.ndarray | None = None,
        climb: bool = False,
    ) -> list[tuple[int, Registration]]:
        """As ``register_best``, with the fine pass against every node whose coarse agreement is at
        least ``share`` of the best's (the best alone where that is not positive): [(index of the
        node, its registration)] of those whose refined agreement is too, best first.
        ``first_heading_rel`` (len(nodes),): the first node's heading in each node's frame (rad);
        the coarse pass then searches headings against the first node alone, and against the
        others at its optimum's heading alone (for references seen from nearly one place).
        ``climb``: no search of the window; against every node the fine pass climbs from the
        guess (``_climb``; for guesses a few cells from the truth); the spread along x is the best's
        alone (NaN for the others)."""
        q_groups = self._lut[query]
        q_bits = self._bits_lut[query] if self.conf.fine else None
        windows = half_windows if half_windows is not None else [None] * len(nodes)
        if climb:
            return self._climbed(query, q_groups, q_bits, nodes, guesses_rel, windows, share)
        coarse = []
        for k, (n, g, w) in enumerate(zip(nodes, guesses_rel, windows, strict=True)):
            g = np.asarray(g, np.float64)
            if first_heading_rel is not None and k > 0:
                g = np.array([g[0], g[1], coarse[0][3] + first_heading_rel[k]])
                w = (self.conf.search_x_m, self.conf.search_y_m, 0.0) if w is None else (w[0], w[1], 0.0)
            coarse.append(self._coarse(q_groups, int(n), g, w))
        scores = np.array([c[0] for c in coarse])
        best = int(np.argmax(scores))
        close = np.nonzero(scores >= share * scores[best])[0] if scores[best] > 0 else [best]
        found = []
        for i in close:
            score, r, col, theta, spread_x_m = coarse[i]
            if self.conf.fine:
                score, r, col, theta = self._fine(q_bits, int(nodes[i]), r, col, theta)
            guess = np.asarray(guesses_rel[i], np.float64)
            found.append(
                (int(i), self._finish(query, int(nodes[i]), guess, windows[i], (score, r, col, theta, spread_x_m)))
            )
        return _keep_close(found, share)

    def _climbed(
        self,
        query: np.ndarray,
        q_groups: np.ndarray,
        q_bits: np.ndarray | None,
        nodes: list[int] | np.ndarray,
        guesses_rel: list[np.ndarray] | np.ndarray,
        windows: list[tuple[float, ...] | None] | np.ndarray,
        share: float,
    ) -> list[tuple[int, Registration]]:
        """``register_close`` with ``climb``."""
        if q_bits is None:
            raise BevError("registration without the coarse pass needs the fine pass (RegisterConfig.fine)")
        found, headings = [], []
        for k, (n, g, w) in enumerate(zip(nodes, guesses_rel, windows, strict=True)):
            guess = np.asarray(g, np.float64)
            score, r, col, theta = self._climb(q_bits, int(n), guess, w)
            headings.append(theta)
            found.append((k, self._finish(query, int(n), guess, w, (score, r, col, theta, float("nan")))))
        kept = _keep_close(found, share)
        # the spread along x is the coarse pass's at the climbed heading (counted at full resolution
        # its peak is sharper, and the filter trusted the climb too much: highway other lane in fog,
        # fused longitudinal MAE 0.16 -> 0.33 m); the near step uses the best's alone
        i = kept[0][0]
        hx, hy, _ = _window(self.conf, windows[i])
        guess = np.array([*np.asarray(guesses_rel[i], np.float64)[:2], headings[i]])
        spread_x_m = self._coarse(q_groups, int(nodes[i]), guess, (hx, hy, 0.0))[4]
        return [(i, dataclasses.replace(kept[0][1], spread_x_m=spread_x_m)), *kept[1:]]

    def _finish(
        self,
        query: np.ndarray,
        node: int,
        guess: np.ndarray,
        half: tuple[float, ...] | None,
        optimum: tuple[float, float, float, float, float],
    ) -> Registration:
        """An optimum (score, row and column shift in full cells, heading, spread along x in m)
        through the along pass, as a registration."""
        score, r, col, theta, spread_x_m = optimum
        # the spread along x stays that of all classes: the along profile's made the highway's
        # other lane over-confident in a replay (the issue note)
        if self._along_bits is not None:
            r = self._along(query, node, guess, half, r, col, theta)
        m = self.spec.m_per_px
        # translation t (m) shows as a shift of (drow, dcol) = -(t_x, t_y) / m_per_px
        return Registration(np.array([-r * m, -col * m, theta]), float(score), spread_x_m)

    def _coarse(
        self, q_groups: np.ndarray, node: int, guess: np.ndarray, half: tuple[float, ...] | None = None
    ) -> tuple[float, float, float, float, float]:
        """(score in full-resolution cells, row and column shift in full cells, heading, spread
        along x in m) of the best coarse alignment. The query is pre-shifted to the guess (whole
        coarse cells) and the search runs around zero."""
        c, spec = self.conf, self.spec
        m, f = spec.m_per_px, c.coarse_factor
        level = self._levels(node).coarse
        pre = (int(round(-guess[0] / (m * f))), int(round(-guess[1] / (m * f))))
        hx, hy, h_deg = _window(c, half)
        half_r = min(int(np.ceil(hx / (m * f))), self._reach_c - 1)
        half_c = min(int(np.ceil(hy / (m * f))), self._reach_c - 1)
        rows, cols = np.arange(-half_r, half_r + 1), np.arange(-half_c, half_c + 1)
        best = (float("-inf"), 0.0, 0.0, float(guess[2]), 0, np.zeros(1))
        steps = int(round(h_deg / c.coarse_step_deg))
        thetas = float(guess[2]) + np.deg2rad(c.coarse_step_deg) * np.arange(-steps, steps + 1)
        scores = []
        for k, theta in enumerate(thetas):
            q = _channels(_move(q_groups, spec, float(theta), (pre[0] * f, pre[1] * f)), self._n_groups, f)
            s, r, col, profile = _peak(level.scores(q), rows, cols)
            scores.append(s)
            if s > best[0]:
                best = (s, pre[0] + r, pre[1] + col, float(theta), k, profile)
        score, r_c, c_c, theta, k, profile = best
        if 0 < k < len(thetas) - 1:
            theta += _vertex(*scores[k - 1 : k + 2]) * np.deg2rad(c.coarse_step_deg)
        return score * f * f, r_c * f, c_c * f, theta, spread(profile, m * f, self.SPREAD_TEMPERATURE)

    def _fine(
        self, q_bits: np.ndarray, node: int, r: float, col: float, theta: float
    ) -> tuple[float, float, float, float]:
        """The coarse optimum refined at full resolution: a few cells and three headings around it."""
        reference = self._levels(node).fine
        step, w, weight = self.conf.fine_step_deg, self.FINE_WINDOW, self.conf.mismatch_weight
        pre = (int(round(r)), int(round(col)))
        found = []
        for dt in (-step, 0.0, step):
            th = theta + np.deg2rad(dt)
            s, dr, dc = _counted_peak(reference, w + 1, _move(q_bits, self.spec, th, pre), weight, w)
            found.append((s, pre[0] + dr, pre[1] + dc, th))
        scores = [x[0] for x in found]
        i = int(np.argmax(scores))
        score, r, col, theta = found[i]
        if i == 1:
            theta += _vertex(*scores) * np.deg2rad(step)
        return score, r, col, theta

    def _climb(
        self, q_bits: np.ndarray, node: int, guess: np.ndarray, half: tuple[float, ...] | None
    ) -> tuple[float, float, float, float]:
        """As ``_coarse`` then ``_fine`` (score, row and column shift in full cells, heading), without
        searching the window: from ``guess``, on to the best of the whole-cell shifts within
        CLIMB_REACH and the fine heading steps either side until none is better (inside the window
        around the guess), refined by a parabola per axis. Local: for a guess a few cells from the
        truth (a confident tracker's prediction)."""
        c, m = self.conf, self.spec.m_per_px
        hx, hy, h_deg = _window(c, half)
        start = np.array([-guess[0] / m, -guess[1] / m])  # translation t shows as a shift of -t / m_per_px
        reach = np.array([hx / m, hy / m])
        steps = int(np.floor(h_deg / c.fine_step_deg + 1e-9))  # heading steps either side
        at = np.array([0, *np.round(start).astype(int)])
        lo = np.minimum(np.array([-steps, *np.ceil(start - reach).astype(int)]), at)  # a window under half a cell:
        hi = np.maximum(np.array([steps, *np.floor(start + reach).astype(int)]), at)  # the guess's cell alone
        step_rad = float(np.deg2rad(c.fine_step_deg))
        reference = self._levels(node).fine
        lattice = _Lattice(
            reference, self.FINE_WINDOW + 1, q_bits, self.spec, c.mismatch_weight, guess[2], step_rad, lo, hi
        )
        w = self.CLIMB_REACH
        shifts = np.array([0, *[d for j in range(1, w + 1) for d in (-j, j)]])  # centre first
        around = np.stack(np.meshgrid(np.array([0, -1, 1]), shifts, shifts, indexing="ij"), axis=-1).reshape(-1, 3)
        for _ in range(self.CLIMB_STEPS):
            near = np.clip(at + around, lo, hi)
            best = near[int(np.argmax(lattice.scores(near)))]  # the centre on a tie
            if (best == at).all():
                break
            at = best
        score = float(lattice.scores(at[None])[0])
        unit = np.array([-1, 0, 1])[:, None] * np.eye(3, dtype=int)[:, None, :]  # (axis, 3, 3): neighbours per axis
        dk, dr, dc = (
            _vertex(*lattice.scores(at + unit[axis])) if lo[axis] < at[axis] < hi[axis] else 0.0 for axis in range(3)
        )
        return score, at[1] + dr, at[2] + dc, lattice.heading(at[0] + dk)

    def _along(
        self,
        query: np.ndarray,
        node: int,
        guess: np.ndarray,
        half: tuple[float, ...] | None,
        r: float,
        col: float,
        theta: float,
    ) -> float:
        """The row shift (full cells) of the query turned by ``theta`` and shifted ``col`` cells
        across, searched along x with ``along_classes`` alone (full resolution) within
        ``along_window_m`` of ``r`` and the step's window around ``guess``; ``r`` where the query
        shows too few of them."""
        turned = _move(self._along_bits[query], self.spec, theta)
        if cv2.countNonZero(turned) < self.ALONG_MIN_CELLS:
            return r
        m = self.spec.m_per_px
        hx = self.conf.search_x_m if half is None else min(half[0], self.conf.search_x_m)
        centre = -guess[0] / m  # translation t shows as a shift of -t / m_per_px
        near = self.conf.along_window_m / m
        lo, hi = max(centre - hx / m, r - near), min(centre + hx / m, r + near)
        shifts = np.arange(int(np.floor(lo)), int(np.ceil(hi)) + 1)
        if not len(shifts):
            return r
        across = int(round(col))
        border = int(max(abs(shifts[0]), abs(shifts[-1]), abs(across)))
        rc = np.stack([shifts, np.full(len(shifts), across)], axis=1)
        reference, border = self._along_reference(node, border)
        profile = _agreement(reference, border, turned, rc, self.conf.mismatch_weight)
        k = int(np.argmax(profile))
        if profile[k] <= 0:  # nothing of them agrees anywhere in the window
            return r
        frac = _vertex(*profile[k - 1 : k + 2]) if 0 < k < len(profile) - 1 else 0.0
        return float(shifts[k] + frac)

    def _along_reference(self, node: int, border: int) -> tuple[np.ndarray, int]:
        """``node``'s reference as ``_bits`` of ``along_classes`` inside a zero border of at least
        ``border`` cells (cells moved off the raster see nothing), for ``_agreement``, and that
        border: the cached one, padded once per reference, where it is wide enough."""
        kept = self._levels(node).along
        if kept is not None and border <= self._along_border:
            return kept, self._along_border
        return np.pad(self._along_bits[self._references[node]], border), border

    def along_agreement(self, query: np.ndarray, node: int, pose_rel: np.ndarray) -> float:
        """Agreement (cells, as ``_agreement`` counts) of ``query``'s ``along_classes`` with
        ``node``'s at ``pose_rel`` (x m, y m, heading rad in the node's frame; the shift rounded to
        whole cells); 0 without ``along_classes``."""
        if self._along_bits is None:
            return 0.0
        return self.agreement_of(self._along_bits, query, node, pose_rel)

    def bits_of(self, classes: tuple[str, ...], what: str = "classes") -> np.ndarray:
        """Class id -> ``_bits`` of its group, for ``classes`` alone (the others: none), for
        ``agreement_of``; ``what`` names them in the error where one is not the map's."""
        unknown = sorted(set(classes) - set(self._class_names))
        if unknown:
            raise BevError(f"{what} {', '.join(unknown)} are not classes of this map")
        return _BITS[np.where(np.isin(np.asarray(self._class_names), classes), self._lut, 0)]

    def agreement_of(self, bits: np.ndarray, query: np.ndarray, node: int, pose_rel: np.ndarray) -> float:
        """As ``along_agreement``, of the classes a ``bits_of`` table keeps."""
        return self._agreement_at(bits[query], bits[self._references[node]], pose_rel, self.conf.mismatch_weight)

    def chance_agreement(self, bits: np.ndarray, query: np.ndarray, node: int, pose_rel: np.ndarray) -> float:
        """How many cells of a ``bits_of`` table's classes ``query`` at ``pose_rel`` (as
        ``along_agreement``) and ``node``'s reference would share by chance: the query's cells of
        them on cells the reference fills, times the reference's on cells the query fills, over the
        cells both fill (0 where none is filled by both). A reference full of them shares many with
        any query wherever it stands."""
        filled, marked = self._filled_lut, np.where(bits > 0, _OCCUPIED, 0).astype(np.uint8)
        reference = self._references[node]
        # weight -1 counts the cells both occupy: (1 - 1) [agree] + [both occupied]
        both = self._agreement_at(filled[query], filled[reference], pose_rel, -1.0)
        if both <= 0:
            return 0.0
        q_on = self._agreement_at(marked[query], filled[reference], pose_rel, -1.0)
        reference_on = self._agreement_at(filled[query], marked[reference], pose_rel, -1.0)
        return q_on * reference_on / both

    def disagreement(self, query: np.ndarray, node: int, pose_rel: np.ndarray) -> float:
        """Share of the cells that ``query`` at ``pose_rel`` (as ``along_agreement``) and ``node``'s
        reference both fill whose class groups differ (0 where none are filled by both)."""
        q, reference = self._bits_lut[query], self._bits_lut[self._references[node]]
        agree = self._agreement_at(q, reference, pose_rel, 0.0)
        both = 2.0 * agree - self._agreement_at(q, reference, pose_rel, 1.0)  # weight 1: agree - (both - agree)
        return (both - agree) / both if both > 0 else 0.0

    def _agreement_at(
        self, query_bits: np.ndarray, reference_bits: np.ndarray, pose_rel: np.ndarray, weight: float
    ) -> float:
        """``_agreement`` of two rasters of ``_bits`` at one pose (the shift rounded to whole cells)."""
        m = self.spec.m_per_px
        turned = _move(query_bits, self.spec, float(pose_rel[2]))
        # translation t (m) shows as a shift of -t / m_per_px
        shift = np.array([[int(round(-pose_rel[0] / m)), int(round(-pose_rel[1] / m))]])
        border = max(1, int(np.abs(shift).max()))
        return float(_agreement(np.pad(reference_bits, border), border, turned, shift, weight)[0])


class KeyframeFit(NamedTuple):
    poses_map: np.ndarray  # (N, 3)
    scores: np.ndarray  # (N,) agreement
    spreads_long_m: np.ndarray  # (N,) the registration's spread along the keyframe's x (its heading)


class KeyframeRefiner:
    """The second registration step (``KeyframeConfig``) over a map's keyframes, filled from the
    keyframes around them where ``fill`` is given (``sbev.keyframe_fill``)."""

    def __init__(
        self,
        rasters: np.ndarray,
        poses_map: np.ndarray,
        spec: BevSpec,
        class_names: tuple[str, ...],
        conf: KeyframeConfig,
        relocalize_deg: float = 0.0,
        coarse: KeyframeCoarse = "each",
        fill: KeyframeFillConfig | None = None,
    ):
        if len(rasters) != len(poses_map) or poses_map.shape[1:] != (3,):
            raise BevError(f"keyframes: {len(rasters)} rasters but poses of shape {poses_map.shape}")
        self.poses_map = np.asarray(poses_map, np.float64)
        self.conf = conf
        if fill is not None:
            rasters = fill_from_neighbours(rasters, self.poses_map, spec, fill)
        # "nearest": the near step searches headings against the nearest keyframe alone, the others
        # at its heading (their coarse pass is most of a tracked frame's time: 17 -> 12 ms a frame
        # on KITTI 00, raw lateral error +3 mm; docs/experiments.md's service section)
        self.coarse = coarse
        # headings reach the node step's window when relocalizing, and along the road as far as a
        # prior may widen it; each call passes its own window. Offsets across reach relocalize_y_m
        # in relocalization's registrar alone: the DFT's pad grows with the reach (KITTI 00's 108 ->
        # 120 cells at 7.5 m), and the tracked frames need only the near step's. Its fine heading
        # step is its own too (relocalize_fine_step_deg)
        near_x, prior_x = conf.search.search_x_m, conf.prior_window_m
        search = conf.search.model_copy(
            update={"search_x_m": prior_x, "search_deg": max(conf.search.search_deg, relocalize_deg)}
        )
        wide = search.model_copy(
            update={
                "search_y_m": max(conf.search.search_y_m, conf.relocalize_y_m),
                "fine_step_deg": conf.relocalize_fine_step_deg or conf.search.fine_step_deg,
            }
        )
        self._near_window = (near_x, conf.search.search_y_m, float(np.deg2rad(conf.search.search_deg)))
        self._prior_cap = (prior_x, *self._near_window[1:])  # a prior's window may reach this far
        # along the road each keyframe reaches its own way (relocalize_windows); across and in heading alike
        self._relocalize_y_heading = (wide.search_y_m, float(np.deg2rad(relocalize_deg)))
        self._relocalize_x_m = relocalize_reach_m(
            self.poses_map, near_x, prior_x, conf.relocalize_gap_margin_m, float(np.deg2rad(conf.max_heading_deg))
        )
        self._registrar = Registrar(rasters, spec, class_names, search, cache_size=conf.cache_size)
        # relocalization's, the tracked frames' where its reach across is theirs
        self._relocalizer = (
            Registrar(rasters, spec, class_names, wide, cache_size=conf.cache_size)
            if wide != search
            else self._registrar
        )
        self._landmark_bits = (
            self._registrar.bits_of(conf.landmark_classes, "landmark_classes") if conf.relocalize_landmark_tie else None
        )
        # the second relocalization's (relocalize_disagreement); None where it would be the same
        robust = wide.model_copy(update={"mismatch_weight": conf.relocalize_mismatch_weight})
        self._robust = (
            Registrar(rasters, spec, class_names, robust, cache_size=conf.cache_size)
            if robust != wide and conf.relocalize_disagreement < 1.0
            else None
        )

    def near(self, pose_map: np.ndarray, count: int | None = None) -> np.ndarray:
        """Ids of the ``count`` (default ``candidates``) candidate keyframes for a vehicle at
        ``pose_map``: facing within ``max_heading_deg`` of it, within ``max_distance_m`` or
        ``beside_m``; nearest first (with ``behind_first``, those behind it first)."""
        c = self.conf
        kf = self.poses_map
        if not np.all(np.isfinite(pose_map)):
            return np.empty(0, dtype=np.intp)  # no guess: no keyframe is near it
        # the vehicle in each keyframe's frame: ahead of it along x, aside along y, turned from it
        ahead_m, aside_m, turn_rad = se2_relative(kf, np.asarray(pose_map, np.float64)[None]).T
        dist, turn = np.hypot(ahead_m, aside_m), np.abs(turn_rad)
        beside = (np.abs(ahead_m) <= c.beside_m[0]) & (np.abs(aside_m) <= c.beside_m[1])
        ok = np.nonzero(((dist <= c.max_distance_m) | beside) & (turn <= np.deg2rad(c.max_heading_deg)))[0]
        rank = dist[ok]
        if c.behind_first:
            rank = rank + np.where(ahead_m[ok] >= 0.0, 0.0, 2.0 * c.max_distance_m)  # the vehicle ahead of it first
        return ok[np.argsort(rank, kind="stable")[: count or c.candidates]]

    def register(
        self,
        rasters: np.ndarray,
        poses_map: np.ndarray,
        half_windows: np.ndarray | None = None,
        climb: bool = False,
    ) -> KeyframeFit:
        """Each raster registered against the keyframes nearest its guess in ``poses_map`` (N, 3),
        within ``half_windows`` (N, 3: x m, y m, heading rad; never wider than the near step's,
        but along x up to ``prior_search_x_m``) where given; NaN where no keyframe is near. The pose
        is the agreement-weighted mean of those within ``fuse_share`` of the best (see
        ``KeyframeConfig``); score and spread are the best's.
        ``climb``: the guesses are within a few cells of the truth (a confident tracker's), and the
        registration climbs from them instead of searching the window (``Registrar.register_close``)."""
        c = self.conf
        return self._register(rasters, poses_map, half_windows, climb, self._registrar, c.candidates, c.fuse_share)

    def _register(
        self,
        rasters: np.ndarray,
        poses_map: np.ndarray,
        half_windows: np.ndarray | None,
        climb: bool,
        registrar: Registrar,
        candidates: int,
        share: float,
    ) -> KeyframeFit:
        out = np.full((len(rasters), 3), np.nan)
        scores, spreads = np.full(len(rasters), np.nan), np.full(len(rasters), np.nan)
        wins = self._windows(half_windows, len(rasters))
        for i, (raster, pose) in enumerate(zip(rasters, np.asarray(poses_map, np.float64), strict=True)):
            ids = self.near(pose, candidates)
            if len(ids):
                kf = self.poses_map[ids]
                rel, win = se2_relative(kf, pose[None]), [wins[i]] * len(ids)
                first = angle_diff(kf[0, 2], kf[:, 2]) if self.coarse == "nearest" else None  # unused by a climb
                close = registrar.register_close(raster, ids, rel, win, share, first, climb)
                found = np.array([se2_compose(kf[j], r.pose_rel) for j, r in close])
                # more than one only where all agree positively (register_close): weights > 0
                agree = [r.score for _, r in close] if len(close) > 1 else [1.0]
                out[i] = se2_weighted_mean(found, agree)
                scores[i], spreads[i] = close[0][1].score, close[0][1].spread_x_m
        return KeyframeFit(out, scores, spreads)

    def _windows(self, half_windows: np.ndarray | None, n: int) -> np.ndarray:
        """(n, 3) half-windows of the near step: its own, or those given (a prior's), never wider
        than its own but along the road, where they may reach ``prior_search_x_m``."""
        if half_windows is None:
            return np.broadcast_to(np.asarray(self._near_window), (n, 3))
        return np.broadcast_to(np.minimum(half_windows, np.asarray(self._prior_cap)), (n, 3))

    def at_edge(self, guesses_map: np.ndarray, poses_map: np.ndarray, half_windows: np.ndarray | None) -> np.ndarray:
        """(N,) bool: registered ``poses_map`` that stopped within a tenth of the window's edge
        around ``guesses_map`` in x, y or heading (in the guess's frame; the near step's window
        bounds ``half_windows``)."""
        win = self._windows(half_windows, len(poses_map))
        c = self.conf.search
        # the heading grid reaches whole coarse steps past the window, then one fine step
        steps = np.round(np.rad2deg(win[:, 2]) / c.coarse_step_deg) * c.coarse_step_deg
        reach = np.stack([win[:, 0], win[:, 1], np.deg2rad(steps + (c.fine_step_deg if c.fine else 0.0))], axis=1)
        poses_map = np.asarray(poses_map, np.float64)
        found = np.isfinite(poses_map).all(axis=1)  # NaN where no keyframe was near: not at an edge
        off = np.zeros_like(poses_map)
        off[found] = np.abs(se2_relative(np.asarray(guesses_map, np.float64)[found], poses_map[found]))
        return found & np.any(off >= 0.9 * reach, axis=1)

    def relocalize(self, raster: np.ndarray, ids: np.ndarray) -> tuple[np.ndarray, float]:
        """Without a prior worth trusting: ``raster`` registered against each keyframe in ``ids``
        (a node's), from the keyframe's own pose, within its ``relocalize_windows`` (along the road
        as far as its gaps to its neighbours need, across ``relocalize_y_m``, in heading
        ``relocalize_deg``); the best refined agreement of those within
        ``relocalize_share`` wins, and the near step (``register``) runs from its pose. Where that
        pose disagrees with its nearest keyframe on more than ``relocalize_disagreement`` of the
        cells both fill, all of it runs again with ``relocalize_mismatch_weight``, and its pose is
        taken. Pose (3,) in the map frame and its score; NaN where ``ids`` is empty."""
        if not len(ids):
            return np.full(3, np.nan), float("nan")
        ids = np.asarray(ids)
        pose, score = self._relocalize(raster, ids, self._relocalizer)
        if self._robust is not None and self.disagreement(raster, pose) > self.conf.relocalize_disagreement:
            pose, score = self._relocalize(raster, ids, self._robust)
        return pose, score

    def relocalize_windows(self, ids: np.ndarray) -> list[tuple[float, float, float]]:
        """Relocalization's half-windows (x m, y m, heading rad), one per keyframe in ``ids``: along
        the road as far as ``relocalize_gap_margin_m`` says, across and in heading alike."""
        y_m, heading_rad = self._relocalize_y_heading
        return [(float(self._relocalize_x_m[i]), y_m, heading_rad) for i in np.asarray(ids, int)]

    def _relocalize(self, raster: np.ndarray, ids: np.ndarray, registrar: Registrar) -> tuple[np.ndarray, float]:
        windows = self.relocalize_windows(ids)
        found = registrar.register_close(raster, ids, np.zeros((len(ids), 3)), windows, self.conf.relocalize_share)
        w = self.conf.relocalize_along_weight
        if len(found) > 1 and (w > 0 or self._landmark_bits is not None):
            totals = np.array(
                [
                    r.score + (w * registrar.along_agreement(raster, int(ids[j]), r.pose_rel) if w > 0 else 0.0)
                    for j, r in found
                ]
            )
            found = [found[self._pick(raster, ids, found, totals, registrar)]]
        j, r = found[0]
        pose, score = se2_compose(self.poses_map[ids[j]], r.pose_rel), r.score
        # the keyframe that agreed best may stand metres from the vehicle, and alone: the near step
        # fuses the nearest ones (KITTI 00 on one map, Table II x MAE fog 0.44 -> 0.36 m, rain 0.21 -> 0.15)
        near = self._register(raster[None], pose[None], None, False, registrar, *self.conf.relocalize_near)
        if np.isfinite(near.scores[0]):
            pose, score = near.poses_map[0], float(near.scores[0])
        return pose, score

    def _pick(self, raster: np.ndarray, ids: np.ndarray, found: list, totals: np.ndarray, registrar: Registrar) -> int:
        """Of ``found`` (keyframe index, registration), the best total, or, with
        ``relocalize_landmark_tie``, of those within that share of it the one whose landmarks
        agree most (a tie by the total), where its keyframe stands ``relocalize_landmark_min_m`` or
        more from the best total's, faces within ``relocalize_landmark_max_turn_deg`` of it and
        places the vehicle within ``relocalize_landmark_max_across_m`` across the road of where it
        does: on another stretch of the same lane. Landmarks that point to a neighbour of the best
        point to its own stretch, and those a lane aside to another lane's alias: the best stands."""
        best = int(np.argmax(totals))
        tie = self.conf.relocalize_landmark_tie
        if self._landmark_bits is None or totals[best] <= 0:
            return best
        near = np.nonzero(totals >= (1.0 - tie) * totals[best])[0]
        if len(near) < 2:
            return best
        marks = [self._landmarks(registrar, raster, int(ids[found[i][0]]), found[i][1].pose_rel) for i in near]
        pick = int(max(zip(marks, totals[near], near, strict=True))[2])
        a, b = self.poses_map[ids[found[pick][0]]], self.poses_map[ids[found[best][0]]]
        alias = (
            np.hypot(*(a[:2] - b[:2])) >= self.conf.relocalize_landmark_min_m
            and abs(np.rad2deg(angle_diff(a[2], b[2]))) <= self.conf.relocalize_landmark_max_turn_deg
            and self._across_m(ids, found[pick], found[best]) <= self.conf.relocalize_landmark_max_across_m
        )
        return pick if alias else best

    def _landmarks(self, registrar: Registrar, raster: np.ndarray, keyframe: int, pose_rel: np.ndarray) -> float:
        """The agreement of ``raster``'s landmarks with a keyframe's at ``pose_rel``, less what
        chance gives (``relocalize_landmark_beyond_chance``)."""
        bits = self._landmark_bits
        agree = registrar.agreement_of(bits, raster, keyframe, pose_rel)
        if self.conf.relocalize_landmark_beyond_chance:
            agree -= registrar.chance_agreement(bits, raster, keyframe, pose_rel)
        return agree

    def _across_m(self, ids: np.ndarray, one: tuple, other: tuple) -> float:
        """How far across the road two registrations (keyframe index, registration) place the
        vehicle: their offset normal to their mean heading, along which a chord of a road of
        constant curvature runs, so stretches of one lane read 0 however far apart they are."""
        a, b = (se2_compose(self.poses_map[ids[j]], r.pose_rel) for j, r in (one, other))
        mean_heading = b[2] + 0.5 * angle_diff(a[2], b[2])
        return float(abs(se2_relative(np.array([b[0], b[1], mean_heading]), a)[1]))

    def disagreement(self, raster: np.ndarray, pose_map: np.ndarray) -> float:
        """``Registrar.disagreement`` of ``raster`` at ``pose_map`` with the keyframe nearest it (0
        where none is near)."""
        ids = self.near(pose_map)
        if not len(ids):
            return 0.0
        j = int(ids[0])
        return self._registrar.disagreement(raster, j, se2_relative(self.poses_map[j][None], pose_map[None])[0])

    def refine(self, rasters: np.ndarray, poses_map: np.ndarray) -> np.ndarray:
        """Poses (N, 3) in the map frame, each registered against its nearest keyframes from
        ``poses_map`` (N, 3); where none is near, the pose given."""
        fit = self.register(rasters, poses_map)
        return np.where(np.isfinite(fit.scores)[:, None], fit.poses_map, poses_map)
