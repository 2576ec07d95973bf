"""The suite file ``sbev eval`` runs: one world, the drives that make the map, the tests.

Required keys are the ones the issue fixed (name, world, rig, resolution, preset, map, tests,
ablations); everything else is optional with a default. Unknown keys are refused so a typo fails.
"""

from __future__ import annotations

from pathlib import Path
from typing import Literal

from pydantic import BaseModel, ConfigDict, Field, ValidationError, model_validator

from sbev.errors import ConfigError, validation_message
from sbev.io import read_json_object
from sbev.localizer import KeyframeCoarseField, KeyframeFillField, LocalizerOptions
from sbev.tracking import TrackConfig

BASELINES = ("gnss", "sbev-pixels", "rgb-global", "orb")
ABLATIONS = ("base", "avg", "aug")


class _Strict(BaseModel):
    model_config = ConfigDict(frozen=True, extra="forbid")


class WorldSpec(_Strict):
    route: str = "kitti00"
    seed: int = 0
    start_m: float = Field(0.0, ge=0.0)
    length_m: float | None = Field(None, gt=0.0)
    lanes: int | None = Field(None, ge=1, le=6)
    kind: Literal["urban", "highway"] | None = None


Rig = Literal["car", "robot"]


class DriveSpec(_Strict):
    """One simulated drive of the suite's world; start and length default to the world's, the rig
    to the suite's."""

    vehicle: str
    rig: Rig | None = None
    lane: int | None = Field(None, ge=0)
    weather: str = "clone"
    lane_changes: bool = False
    start_m: float | None = Field(None, ge=0.0)
    length_m: float | None = Field(None, gt=0.0)


class TestSpec(_Strict):
    """Either the same-run split of map drive ``split_of`` or a new drive."""

    name: str = Field(min_length=1, max_length=64)
    split_of: int | None = Field(None, ge=0)
    vehicle: str | None = None
    rig: Rig | None = Field(None, description="a new drive's rig, if not the suite's (a robot on a car's map)")
    lane: int | None = Field(None, ge=0)
    weather: str = "clone"
    lane_changes: bool = False
    start_m: float | None = Field(None, ge=0.0)
    length_m: float | None = Field(None, gt=0.0)

    @model_validator(mode="after")
    def _one_kind(self) -> TestSpec:
        if (self.split_of is None) == (self.vehicle is None):
            raise ValueError(f"test {self.name!r}: give either split_of (same-run) or vehicle (a new drive)")
        if self.split_of is not None and self.rig is not None:
            raise ValueError(f"test {self.name!r}: a same-run test is its map drive's rig; drop rig")
        return self

    def drive(self) -> DriveSpec:
        return DriveSpec(
            vehicle=self.vehicle or "",
            rig=self.rig,
            lane=self.lane,
            weather=self.weather,
            lane_changes=self.lane_changes,
            start_m=self.start_m,
            length_m=self.length_m,
        )


class Suite(_Strict):
    name: str = Field(min_length=1, max_length=64, pattern=r"^[A-Za-z0-9_.\-]+$")
    world: WorldSpec
    rig: Rig = "car"
    resolution: Literal["full", "half"] = "half"
    preset: str = "demo"
    map: list[DriveSpec] = Field(min_length=1)
    tests: list[TestSpec] = Field(min_length=1)
    ablations: list[Literal["base", "avg", "aug"]] = ["base"]
    # optional
    segmenter_drives: list[DriveSpec] = Field(
        [],
        description="labelled drives of any rig that only train the map's segmenter (sbev map build --segmenter-drive)",
    )
    seed: int = Field(0, description="map-building seed")
    build: dict = Field({}, description="overrides of the preset's map-building config, e.g. {'augment': {...}}")
    oracle: list[Literal["labels", "depth"]] = Field(
        [], description="also run with ground-truth labels and/or depth, as separate rows"
    )
    track: TrackConfig = TrackConfig()
    keyframe_coarse: KeyframeCoarseField
    keyframe_fill: KeyframeFillField
    retrieval_rows: bool = Field(True, description="measure nn, vote, gated and gated+vote as separate rows")
    baselines: list[Literal["gnss", "sbev-pixels", "rgb-global", "orb"]] = list(BASELINES)
    orb_every: int = Field(5, ge=1, description="the ORB baseline runs on every n-th test frame (it is slow)")
    orb_frames_per_node: int = Field(5, ge=1, description="mapping frames per node ORB matches against")
    fps: float = Field(10.0, gt=0.0, le=100.0)

    def localizer_options(self) -> LocalizerOptions:
        """How the suite's tests serve the map (the run-time options it states)."""
        return LocalizerOptions(keyframe_coarse=self.keyframe_coarse, keyframe_fill=self.keyframe_fill)

    @model_validator(mode="after")
    def _check(self) -> Suite:
        names = [t.name for t in self.tests]
        dup = {n for n in names if names.count(n) > 1}
        if dup:
            raise ValueError(f"test names must be unique: {sorted(dup)} repeat")
        for t in self.tests:
            if t.split_of is not None and t.split_of >= len(self.map):
                raise ValueError(f"test {t.name!r}: split_of {t.split_of} but the map has {len(self.map)} drive(s)")
        for i, d in enumerate(self.map):
            if d.rig not in (None, self.rig):
                raise ValueError(
                    f"map drive {i}: rig {d.rig} but the suite's is {self.rig}; a map is one rig's "
                    "(segmenter_drives teach its segmenter other cameras)"
                )
        if len(set(self.ablations)) != len(self.ablations):
            raise ValueError("ablations repeat")
        return self


def load_suite(path: Path) -> Suite:
    """Read and check a suite file; errors name the file and the key."""
    path = Path(path)
    raw = read_json_object(path, "suite file")
    try:
        return Suite.model_validate(raw)
    except ValidationError as exc:
        raise ConfigError(f"{path}: {validation_message(exc, 'suite')}") from None
