"""Topological map: nodes along a trajectory every ``translation_m`` / ``heading_deg`` (paper III-A).

A frame makes a new node only when no existing node is within both thresholds of it, so a route
that drives a street again (same direction) reuses the nodes it already has there. The opposite
direction makes its own nodes: the view, and so the S-BEV, differs.

Topo-metric distance between a frame and a node: ``d / translation_m + |dtheta| / heading``, the
translation and heading gaps each measured against their threshold. Every frame is assigned to
the node with the smallest such distance among the nodes within both thresholds (the
admissible ones), so each assignment is bounded by the thresholds.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from pydantic import BaseModel, ConfigDict, Field

from sbev.errors import TopoError
from sbev.geometry import angle_diff, as_poses

TOPO_PRESETS = {"urban": (20.0, 30.0), "highway": (40.0, 30.0)}


class TopoConfig(BaseModel):
    model_config = ConfigDict(frozen=True, extra="forbid")

    translation_m: float = Field(20.0, gt=0.0)
    heading_deg: float = Field(30.0, gt=0.0, le=180.0)

    @classmethod
    def preset(cls, name: str) -> TopoConfig:
        if name not in TOPO_PRESETS:
            raise TopoError(f"unknown topological preset {name!r}; known: {sorted(TOPO_PRESETS)}")
        t, a = TOPO_PRESETS[name]
        return cls(translation_m=t, heading_deg=a)


@dataclass(frozen=True)
class Assignment:
    node: np.ndarray  # (N,) node index per frame
    translation_m: np.ndarray  # (N,) distance to the node
    heading_rad: np.ndarray  # (N,) absolute heading gap to the node
    admissible: np.ndarray  # (N,) bool: within both thresholds


class TopoMap:
    """Nodes (M, 3) [x_m, y_m, theta_rad] in the map frame, with the thresholds that made them."""

    def __init__(self, nodes_map: np.ndarray, config: TopoConfig):
        self.nodes_map = as_poses(np.asarray(nodes_map).reshape(-1, 3), "nodes_map")
        if len(self.nodes_map) == 0:
            raise TopoError("a topological map needs at least one node")
        self.config = config

    def __len__(self) -> int:
        return len(self.nodes_map)

    def _gaps(self, poses: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        d = np.linalg.norm(poses[:, None, :2] - self.nodes_map[None, :, :2], axis=-1)
        a = np.abs(angle_diff(poses[:, None, 2], self.nodes_map[None, :, 2]))
        return d, a

    def assign(self, poses_map: np.ndarray, chunk: int = 4096) -> Assignment:
        """Nearest admissible node by topo-metric distance; frames with none get the nearest overall."""
        poses = as_poses(np.asarray(poses_map).reshape(-1, 3), "poses_map")
        t, h = self.config.translation_m, np.deg2rad(self.config.heading_deg)
        if not len(poses):
            empty = np.zeros(0)
            return Assignment(
                node=np.zeros(0, np.int64), translation_m=empty, heading_rad=empty, admissible=empty.astype(bool)
            )
        parts = []
        for start in range(0, len(poses), chunk):
            d, a = self._gaps(poses[start : start + chunk])
            metric = d / t + a / h
            ok = (d <= t) & (a <= h)
            has = ok.any(axis=1)
            node = np.where(has, np.where(ok, metric, np.inf).argmin(axis=1), metric.argmin(axis=1))
            rows = np.arange(len(node))
            parts.append((node, d[rows, node], a[rows, node], has))
        node, dist, gap, has = (np.concatenate(x) for x in zip(*parts, strict=True))
        return Assignment(node=node, translation_m=dist, heading_rad=gap, admissible=has)

    def to_dict(self) -> dict:
        return {
            "config": self.config.model_dump(),
            "nodes": [
                {"id": i, "x": float(x), "y": float(y), "theta": float(th)}
                for i, (x, y, th) in enumerate(self.nodes_map)
            ],
        }


def build_topo_map(poses_map: np.ndarray, config: TopoConfig | None = None) -> TopoMap:
    """Place nodes along a trajectory (N, 3); see the module docstring for the rule."""
    config = config or TopoConfig()
    poses = as_poses(np.asarray(poses_map).reshape(-1, 3), "poses_map")
    if len(poses) == 0:
        raise TopoError("trajectory is empty")
    t, h = config.translation_m, np.deg2rad(config.heading_deg)
    nodes = np.empty((len(poses), 3))
    nodes[0] = poses[0]
    count = 1
    for pose in poses[1:]:
        d = np.hypot(nodes[:count, 0] - pose[0], nodes[:count, 1] - pose[1])
        if np.any(d <= t):
            a = np.abs(angle_diff(pose[2], nodes[:count, 2]))
            if np.any((d <= t) & (a <= h)):
                continue
        nodes[count] = pose
        count += 1
    return TopoMap(nodes[:count].copy(), config)
