"""The static world around a route: road cross-section strips and solid objects, from a seed.

Offsets are metres from the centreline, positive to the left of the direction of travel. The road
is centred on the centreline; lane 0 is the rightmost. Objects are generated block by block along
the route, each block seeded from (seed, block), so a block's contents do not depend on others.
Blocks draw their style from a small set and repeat templates inside a block, so long stretches
look alike (aliasing), as real streets and highways do. Places the route revisits get no second
set of objects.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Literal

import numpy as np
from pydantic import BaseModel, ConfigDict, Field

from sbev.sim.centreline import Centreline
from sbev.sim.classes import wid
from sbev.sim.materials import CAR_PAINTS, FACADES, FOLIAGE, mat


class WorldConfig(BaseModel):
    model_config = ConfigDict(frozen=True, extra="forbid")

    kind: Literal["urban", "highway"] = "urban"
    lanes: int = Field(2, ge=1, le=6)
    lane_width_m: float = Field(3.5, gt=2.0, le=5.0)
    parking_m: float = Field(2.2, ge=0.0, description="urban: parking strip beyond the outer lanes")
    shoulder_m: float = Field(2.5, ge=0.0, description="highway: paved shoulder")
    sidewalk_m: float = Field(3.0, ge=0.0, description="urban: sidewalk beyond the kerb")
    kerb_height_m: float = Field(0.15, ge=0.0)
    block_min_m: float = 40.0
    block_max_m: float = 140.0

    @classmethod
    def preset(cls, kind: str, lanes: int | None = None) -> WorldConfig:
        if kind == "highway":
            return cls(kind="highway", lanes=lanes or 3, lane_width_m=3.6, parking_m=0.0, sidewalk_m=0.0)
        return cls(kind="urban", lanes=lanes or 2, lane_width_m=3.4)

    @property
    def road_half_m(self) -> float:
        return self.lanes * self.lane_width_m / 2

    def lane_offset_m(self, lane: int) -> float:
        return -self.road_half_m + (lane + 0.5) * self.lane_width_m

    @property
    def sidewalk_centre_m(self) -> float:
        """Right-hand sidewalk centre (robots drive there)."""
        return -(self.road_half_m + self.parking_m + self.sidewalk_m / 2)


@dataclass(frozen=True)
class Strip:
    """A band of ground along the whole route between two offsets."""

    lo_m: float
    hi_m: float
    material: int
    cls: int
    z_m: float
    paved: bool  # objects of other streets are cleared from it
    dash: tuple[float, float] | None = None  # (dash length, period) in metres of arc length


@dataclass
class Solids:
    """Solid objects: footprint polygon (world xy), extruded from the ground to ``top``."""

    verts: list[np.ndarray] = field(default_factory=list)
    top: list[float] = field(default_factory=list)
    split: list[float] = field(default_factory=list)  # below: cls_lo / mat_lo; above: cls_hi / mat_hi
    cls_hi: list[int] = field(default_factory=list)
    cls_lo: list[int] = field(default_factory=list)
    mat_hi: list[int] = field(default_factory=list)
    mat_lo: list[int] = field(default_factory=list)
    on_paved: list[bool] = field(default_factory=list)

    def add(self, verts, top, cls, material, split=0.0, cls_lo=None, mat_lo=None, on_paved=False) -> None:
        self.verts.append(np.asarray(verts, dtype=np.float64))
        self.top.append(float(top))
        self.split.append(float(split))
        self.cls_hi.append(cls)
        self.cls_lo.append(cls if cls_lo is None else cls_lo)
        self.mat_hi.append(material)
        self.mat_lo.append(material if mat_lo is None else mat_lo)
        self.on_paved.append(on_paved)

    def freeze(self) -> SolidTable:
        n = len(self.verts)
        bbox = np.array([[v[:, 0].min(), v[:, 1].min(), v[:, 0].max(), v[:, 1].max()] for v in self.verts]).reshape(
            n, 4
        )
        return SolidTable(
            verts=self.verts,
            bbox=bbox,
            top=np.array(self.top, np.float32),
            split=np.array(self.split, np.float32),
            cls_hi=np.array(self.cls_hi, np.uint8),
            cls_lo=np.array(self.cls_lo, np.uint8),
            mat_hi=np.array(self.mat_hi, np.uint8),
            mat_lo=np.array(self.mat_lo, np.uint8),
            on_paved=np.array(self.on_paved, bool),
        )


@dataclass(frozen=True)
class SolidTable:
    verts: list[np.ndarray]
    bbox: np.ndarray
    top: np.ndarray
    split: np.ndarray
    cls_hi: np.ndarray
    cls_lo: np.ndarray
    mat_hi: np.ndarray
    mat_lo: np.ndarray
    on_paved: np.ndarray

    def __len__(self) -> int:
        return len(self.verts)


@dataclass(frozen=True)
class World:
    config: WorldConfig
    seed: int
    centreline: Centreline
    strips: tuple[Strip, ...]
    solids: SolidTable
    snow: bool
    default_material: int
    default_cls: int


def _strips(c: WorldConfig, snow: bool) -> list[Strip]:
    """Cross-section bands, drawn in order (later ones over earlier ones)."""
    grass, terrain = (mat("snow"), wid("Snow")) if snow else (mat("grass"), wid("Terrain"))
    road, marking = wid("Road"), wid("LaneMarking")
    e = c.road_half_m
    out: list[Strip] = []
    for side in (1.0, -1.0):

        def band(
            a: float, b: float, material: int, cls: int, z: float = 0.0, paved: bool = True, dash=None, side=side
        ) -> None:
            lo, hi = sorted((side * a, side * b))
            out.append(Strip(lo, hi, material, cls, z, paved, dash))

        if c.kind == "urban":
            outer = e + c.parking_m
            band(outer + c.sidewalk_m, outer + c.sidewalk_m + 2.5, grass, terrain, 0.10, paved=False)
            sidewalk_mat, sidewalk_cls = (mat("snow"), wid("Snow")) if snow else (mat("pavers"), wid("Sidewalk"))
            band(outer, outer + c.sidewalk_m, sidewalk_mat, sidewalk_cls, c.kerb_height_m)
            band(outer, outer + 0.25, mat("kerb"), wid("Sidewalk"), c.kerb_height_m)
            band(e, outer, mat("asphalt"), road)
        else:
            # banks rising away from the road in 0.3 m steps: a cutting, on both sides
            for k in range(6):
                band(
                    e + c.shoulder_m + 10 + 3 * k,
                    e + c.shoulder_m + 13 + 3 * k,
                    grass,
                    terrain,
                    0.3 * (k + 1),
                    paved=False,
                )
            band(e, e + c.shoulder_m, mat("shoulder"), road)
    out.append(Strip(-e, e, mat("asphalt"), road, 0.0, True))
    # markings: solid edge lines, dashed lines between lanes
    for side in (1.0, -1.0):
        a = side * (e - 0.15)
        out.append(Strip(min(a, a - side * 0.15), max(a, a - side * 0.15), mat("marking"), marking, 0.0, True))
    dash = (3.0, 6.0) if c.kind == "urban" else (3.0, 12.0)
    for k in range(1, c.lanes):
        off = -e + k * c.lane_width_m
        out.append(Strip(off - 0.075, off + 0.075, mat("marking"), marking, 0.0, True, dash))
    return out


def _rect(
    xy: np.ndarray, heading: float, along: float, across: float, centre_offset: np.ndarray | None = None
) -> np.ndarray:
    t = np.array([np.cos(heading), np.sin(heading)])
    n = np.array([-t[1], t[0]])
    corners = np.array([[-0.5, -0.5], [0.5, -0.5], [0.5, 0.5], [-0.5, 0.5]]) * [along, across]
    return xy + corners[:, :1] * t + corners[:, 1:] * n


def _ngon(xy: np.ndarray, radius: float, sides: int = 8) -> np.ndarray:
    a = np.arange(sides) * 2 * np.pi / sides
    return xy + radius * np.stack([np.cos(a), np.sin(a)], axis=1)


class _Placer:
    """Places objects at (arc length, offset) on one side of the route, skipping revisits."""

    def __init__(self, centreline: Centreline, solids: Solids):
        self.c = centreline
        self.solids = solids

    def ok(self, s: float) -> bool:
        i = int(np.clip(np.searchsorted(self.c.s_m, s), 0, len(self.c.s_m) - 1))
        return not self.c.revisit[i] and 0.0 <= s <= self.c.length_m

    def frame(self, s: float, offset: float) -> tuple[np.ndarray, float]:
        xy, heading, normal = self.c.at(s)
        return xy + offset * normal, float(heading)

    def box(self, s, offset, along, across, top, cls, material, **kw) -> None:
        if self.ok(s):
            xy, h = self.frame(s, offset)
            self.solids.add(_rect(xy, h, along, across), top, cls, material, **kw)

    def tree(self, s, offset, radius, top, foliage) -> None:
        if not self.ok(s):
            return
        xy, _ = self.frame(s, offset)
        tree = wid("Tree")
        # a rounded crown: three rings, lower outside; the trunk shows under the outer ring's split
        for r, frac in ((radius, 0.75), (radius * 0.66, 0.9), (radius * 0.33, 1.0)):
            self.solids.add(_ngon(xy, r), top * frac, tree, foliage, split=top * 0.3, mat_lo=mat("bark"))

    def bush(self, s, offset, radius, top) -> None:
        if self.ok(s):
            xy, _ = self.frame(s, offset)
            self.solids.add(_ngon(xy, radius, 7), top, wid("Vegetation"), mat("bush"))

    def pole(self, s, offset, top, head_cls=None, head_from=None, head_mat=None) -> None:
        if not self.ok(s):
            return
        xy, h = self.frame(s, offset)
        pole = wid("Pole")
        self.solids.add(_rect(xy, h, 0.2, 0.2), top, pole, mat("metal"), on_paved=True)
        if head_cls is not None:
            self.solids.add(
                _rect(xy, h, 0.12, 0.8),
                top + 0.8,
                head_cls,
                head_mat,
                split=head_from,
                cls_lo=pole,
                mat_lo=mat("metal"),
                on_paved=True,
            )

    def strip_object(self, s0, s1, offset, width, top, cls, material, step=2.0, on_paved=False) -> None:
        """A thin object along the route (guardrail, fence, wall, snow mound) in short pieces."""
        for s in np.arange(s0, s1, step):
            self.box(s + step / 2, offset, step + 0.05, width, top, cls, material, on_paved=on_paved)


def _urban_block(p: _Placer, rng: np.random.Generator, c: WorldConfig, s0: float, s1: float, side: float) -> None:
    e = c.road_half_m
    kerb = e + c.parking_m
    walk_out = kerb + c.sidewalk_m
    style = rng.choice(["houses", "houses", "terrace", "park", "open"])
    facade = int(rng.choice(FACADES))
    # street lights at the kerb, one block rhythm
    for s in np.arange(s0 + rng.uniform(0, 10), s1, rng.uniform(24, 36)):
        p.pole(s, side * (kerb + 0.4), 7.0, head_cls=wid("Pole"), head_from=7.0, head_mat=mat("metal"))
    if rng.random() < 0.35:
        sign = wid("TrafficSign")
        p.pole(s0 + rng.uniform(2, 10), side * (kerb + 0.5), 2.2, head_cls=sign, head_from=2.2, head_mat=mat("sign"))
    if rng.random() < 0.2:
        light = wid("TrafficLight")
        p.pole(s0 + 1.0, side * (kerb + 0.6), 3.2, head_cls=light, head_from=3.2, head_mat=mat("light"))
    # parked cars in the parking strip
    if c.parking_m > 1.5:
        for s in np.arange(s0 + 3, s1 - 3, 6.5):
            if rng.random() < 0.35:
                paint = int(rng.choice(CAR_PAINTS))
                p.box(s, side * (e + c.parking_m / 2), 4.3, 1.8, 1.5, wid("Car"), paint, on_paved=True)
    if style in ("houses", "terrace"):
        along = rng.uniform(8, 14) if style == "houses" else rng.uniform(18, 30)
        depth = rng.uniform(8, 12)
        height = rng.uniform(5, 9) if style == "houses" else rng.uniform(10, 16)
        setback = rng.uniform(3, 8) if style == "houses" else rng.uniform(0.5, 1.5)
        gap = rng.uniform(3, 8) if style == "houses" else rng.uniform(0.0, 1.0)
        s = s0 + rng.uniform(1, 4)
        fence = style == "houses" and rng.random() < 0.5
        while s + along < s1:
            p.box(s + along / 2, side * (walk_out + setback + depth / 2), along, depth, height, wid("Building"), facade)
            if fence:
                p.strip_object(s, s + along + gap, side * (walk_out + 0.3), 0.08, 1.2, wid("Fence"), mat("fence"))
            if style == "houses" and rng.random() < 0.6:
                p.tree(
                    s + along + gap / 2,
                    side * (walk_out + setback / 2 + 1),
                    rng.uniform(1.2, 2.2),
                    rng.uniform(5, 8),
                    int(rng.choice(FOLIAGE)),
                )
            s += along + gap
        for s in np.arange(s0 + rng.uniform(0, 6), s1, rng.uniform(9, 15)):
            if rng.random() < 0.5:
                p.tree(s, side * (walk_out + 1.2), rng.uniform(1.0, 1.8), rng.uniform(5, 9), int(rng.choice(FOLIAGE)))
    elif style == "park":
        for _ in range(int((s1 - s0) / 6)):
            p.tree(
                rng.uniform(s0, s1),
                side * (walk_out + rng.uniform(2, 25)),
                rng.uniform(1.5, 3.0),
                rng.uniform(6, 12),
                int(rng.choice(FOLIAGE)),
            )
        for _ in range(int((s1 - s0) / 10)):
            p.bush(
                rng.uniform(s0, s1),
                side * (walk_out + rng.uniform(1.5, 8)),
                rng.uniform(0.6, 1.2),
                rng.uniform(0.6, 1.4),
            )
    else:  # open: a fence line and a few bushes
        p.strip_object(s0, s1, side * (walk_out + rng.uniform(4, 12)), 0.08, 1.5, wid("Fence"), mat("fence"))
        for _ in range(int((s1 - s0) / 20)):
            p.bush(
                rng.uniform(s0, s1),
                side * (walk_out + rng.uniform(1.5, 4)),
                rng.uniform(0.5, 1.0),
                rng.uniform(0.5, 1.2),
            )


def _highway_block(p: _Placer, rng: np.random.Generator, c: WorldConfig, s0: float, s1: float, side: float) -> None:
    e = c.road_half_m
    rail = e + c.shoulder_m + 0.6
    style = rng.choice(["plain", "plain", "plain", "trees", "wall", "fence"])
    if rng.random() < 0.8:
        p.strip_object(s0, s1, side * rail, 0.15, 0.75, wid("GuardRail"), mat("rail"))
        for s in np.arange(s0, s1, 4.0):
            p.box(s, side * (rail + 0.1), 0.12, 0.12, 0.6, wid("GuardRail"), mat("metal"))
    if style == "trees":
        for _ in range(int((s1 - s0) / 8)):
            p.tree(
                rng.uniform(s0, s1),
                side * (e + rng.uniform(14, 45)),
                rng.uniform(2, 3.5),
                rng.uniform(7, 14),
                int(rng.choice(FOLIAGE)),
            )
    elif style == "wall":
        p.strip_object(s0, s1, side * (e + c.shoulder_m + 6.0), 0.3, 4.0, wid("Misc"), mat("kerb"), step=4.0)
    elif style == "fence":
        p.strip_object(s0, s1, side * (e + 30.0), 0.08, 1.8, wid("Fence"), mat("fence"), step=4.0)
    for _ in range(int((s1 - s0) / 60)):
        p.bush(rng.uniform(s0, s1), side * (e + rng.uniform(6, 12)), rng.uniform(0.6, 1.5), rng.uniform(0.6, 1.6))
    if rng.random() < 0.15:
        s = rng.uniform(s0, s1)
        sign = wid("TrafficSign")
        p.pole(s, side * (e + c.shoulder_m + 3.0), 4.0, head_cls=sign, head_from=4.0, head_mat=mat("sign"))
    if style != "plain" and rng.random() < 0.5:
        for s in np.arange(s0, s1, 50.0):
            p.pole(s, side * (e + c.shoulder_m + 1.5), 10.0)


def _snow_mounds(p: _Placer, rng: np.random.Generator, c: WorldConfig, s0: float, s1: float, side: float) -> None:
    """Ploughed snow along the road edge: a structural change only the snow weather has."""
    edge = c.road_half_m + (c.parking_m if c.kind == "urban" else c.shoulder_m) - 0.4
    for s in np.arange(s0, s1, 2.5):
        if rng.random() < 0.7:
            p.box(
                s,
                side * (edge + rng.uniform(-0.2, 0.3)),
                2.6,
                rng.uniform(0.6, 1.1),
                rng.uniform(0.3, 0.9),
                wid("Snow"),
                mat("snow_mound"),
                on_paved=True,
            )


def block_spans(length_m: float, config: WorldConfig, seed: int) -> list[tuple[float, float]]:
    """(start, end) arc lengths of a seed's blocks along a route ``length_m`` long."""
    rng = np.random.default_rng([seed, 1])
    spans, s0 = [], 0.0
    while s0 < length_m:
        s1 = min(s0 + float(rng.uniform(config.block_min_m, config.block_max_m)), length_m)
        spans.append((s0, s1))
        s0 = s1
    return spans


def build_world(
    centreline: Centreline,
    config: WorldConfig,
    seed: int,
    snow: bool = False,
    near_xy: np.ndarray | None = None,
    near_radius_m: float = 150.0,
) -> World:
    """The world of a seed. With ``near_xy`` (a drive's positions) only the blocks that come within
    ``near_radius_m`` of them are generated: a block's contents never depend on other blocks, so
    this is the same world, built faster."""
    wanted = None
    if near_xy is not None:
        from scipy.spatial import cKDTree

        dist, _ = cKDTree(np.asarray(near_xy)[:: max(1, len(near_xy) // 2000)]).query(centreline.xy_m, k=1)
        wanted = dist <= near_radius_m
    solids = Solids()
    placer = _Placer(centreline, solids)
    for block, (s0, s1) in enumerate(block_spans(centreline.length_m, config, seed)):
        if wanted is not None and not wanted[(centreline.s_m >= s0) & (centreline.s_m <= s1)].any():
            continue
        for side_index, side in enumerate((1.0, -1.0)):
            rng = np.random.default_rng([seed, 2, block, side_index])
            (_urban_block if config.kind == "urban" else _highway_block)(placer, rng, config, s0, s1, side)
            if snow:
                _snow_mounds(placer, np.random.default_rng([seed, 3, block, side_index]), config, s0, s1, side)
    default_material, default_cls = (mat("snow"), wid("Snow")) if snow else (mat("dry_grass"), wid("Terrain"))
    return World(
        config, seed, centreline, tuple(_strips(config, snow)), solids.freeze(), snow, default_material, default_cls
    )
