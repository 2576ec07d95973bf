"""A simulation run's resolved pieces: route, world, vehicle plan, traffic; and frame rendering."""

from __future__ import annotations

from dataclasses import dataclass
from typing import Literal

import numpy as np
from pydantic import BaseModel, ConfigDict, Field

from sbev.errors import ConfigError
from sbev.routes import Route, load_route
from sbev.sim import procedural
from sbev.sim.centreline import Centreline, build_centreline
from sbev.sim.classes import WORLD_CLASS_RGB
from sbev.sim.raster import build_frame_grid
from sbev.sim.render import Camera, Render, check_level, depth_steps, render
from sbev.sim.rigs import SimRig, sim_rig
from sbev.sim.vehicle import DrivePlan, Traffic, make_traffic, name_seed, plan_drive
from sbev.sim.weather import WEATHERS, weather
from sbev.sim.world import World, WorldConfig, build_world

CELL_M = 0.1
# Bump when one SimConfig comes to render a different drive; sim.json records it and the eval
# cache keys on it (2: wander and lane changes on a distance clock, so a stopped car keeps still).
SIM_REVISION = 2


class SimConfig(BaseModel):
    """Everything that determines a simulated drive; saved beside it as ``sim.json``."""

    model_config = ConfigDict(frozen=True, extra="forbid")

    route: str = "kitti00"
    seed: int = 0
    vehicle: str = "V1"
    lane: int | None = Field(None, ge=0, description="car lane, 0 = rightmost; default 0 (robots: sidewalk)")
    rig: Literal["car", "robot"] = "car"
    weather: str = "clone"
    resolution: Literal["full", "half"] = "half"
    frames: int | None = Field(None, ge=2)
    start_m: float = Field(0.0, ge=0.0)
    length_m: float | None = Field(None, gt=0.0)
    world: Literal["urban", "highway"] | None = None
    lanes: int | None = Field(None, ge=1, le=6)
    lane_changes: bool = False
    fps: float = Field(10.0, gt=0.0, le=100.0)
    jpeg_quality: int = Field(95, ge=50, le=100)

    def world_kind(self) -> str:
        if self.world is not None:
            return self.world
        return "highway" if self.route == "procedural:highway" else "urban"


def resolve_route(spec: str, seed: int) -> Route:
    if spec == "procedural:urban":
        return procedural.urban(seed)
    if spec == "procedural:highway":
        return procedural.highway(seed)
    if spec.startswith("procedural:"):
        raise ConfigError(f"unknown procedural route {spec!r}; known: procedural:urban, procedural:highway")
    return load_route(spec)


@dataclass
class Scene:
    config: SimConfig
    route: Route
    centreline: Centreline
    world: World
    sim_rig: SimRig
    plan: DrivePlan
    traffic: Traffic

    @classmethod
    def build(cls, config: SimConfig) -> Scene:
        if config.weather not in WEATHERS:
            weather(config.weather)  # raises with the list of known weathers
        route = resolve_route(config.route, config.seed)
        centreline = build_centreline(route)
        wcfg = WorldConfig.preset(config.world_kind(), config.lanes)
        rig = sim_rig(config.rig, config.resolution)
        check_level(rig.rig.mount.pitch_rad, rig.rig.mount.roll_rad, rig.rig.mount.yaw_rad)
        if rig.on_sidewalk:
            if config.lane is not None:
                raise ConfigError("robots drive on the sidewalk: --lane is for cars")
            if wcfg.kind != "urban":
                raise ConfigError("a highway has no sidewalk for a robot")
            base, lane = wcfg.sidewalk_centre_m, None
        else:
            lane = 0 if config.lane is None else config.lane
            if lane >= wcfg.lanes:
                raise ConfigError(f"lane {lane} does not exist: the road has {wcfg.lanes} lanes (0..{wcfg.lanes - 1})")
            base = wcfg.lane_offset_m(lane)
        plan = plan_drive(
            centreline,
            wcfg,
            config.seed,
            config.vehicle,
            base,
            rig.max_speed_mps,
            config.start_m,
            config.length_m,
            config.frames,
            config.fps,
            lane,
            config.lane_changes,
            wander_m=0.1 if rig.on_sidewalk else 0.15,
        )
        world = build_world(centreline, wcfg, config.seed, snow=config.weather == "snow", near_xy=plan.poses_map[:, :2])
        traffic = make_traffic(centreline, wcfg, config.seed, config.vehicle)
        return cls(config, route, centreline, world, rig, plan, traffic)

    @property
    def base_z_m(self) -> float:
        return self.world.config.kerb_height_m if self.sim_rig.on_sidewalk else 0.0

    def render_frame(self, k: int, weather_name: str | None = None) -> tuple[Render, Render]:
        """(left, right) renders of frame k."""
        w = weather(weather_name or self.config.weather)
        rig = self.sim_rig.rig
        pose = self.plan.poses_map[k]
        dynamic = self.traffic.at(
            self.centreline,
            self.world.config,
            float(self.plan.timestamps_s[k]),
            pose[:2],
            float(self.plan.s_m[k]),
            130.0,
        )
        y_half = self.sim_rig.z_max_m * max(rig.cx_px, rig.width_px - rig.cx_px) / rig.fx_px + 5.0
        grid = build_frame_grid(self.world, pose, (-1.0, self.sim_rig.z_max_m + 1.0), y_half, CELL_M, dynamic)
        steps = depth_steps(self.sim_rig.z_max_m, CELL_M)
        m = rig.mount
        out = []
        for cam_index, shift in enumerate((0.0, rig.baseline_m)):
            cam = Camera(
                rig.width_px,
                rig.height_px,
                rig.fx_px,
                rig.fy_px,
                rig.cx_px,
                rig.cy_px,
                m.forward_m,
                m.lateral_m - shift,
                self.base_z_m + m.height_m,
            )
            rng = np.random.default_rng(
                [self.config.seed, name_seed(self.config.vehicle), k, cam_index, name_seed(w.name)]
            )
            out.append(render(grid, cam, pose, w, steps, rng))
        return out[0], out[1]


def class_rgb(cls: np.ndarray) -> np.ndarray:
    return WORLD_CLASS_RGB[cls]
