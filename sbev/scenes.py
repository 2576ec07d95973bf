"""An analytic street: exact depth and labels by ray casting a flat road between two facades.

Used where an exact answer is needed without a renderer: the S-BEV benchmark, tests of the
projection, and the demo's first S-BEV.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from sbev.camera import StereoRig
from sbev.labels import SBEV_CLASSES


@dataclass(frozen=True)
class PlanarStreet:
    """Road |y| < road_half_width_m, sidewalks to sidewalk_outer_m, terrain beyond, facades at
    |y| = facade_m up to facade_height_m; a dashed centre line; vehicle frame, metres."""

    road_half_width_m: float = 4.0
    sidewalk_outer_m: float = 6.0
    facade_m: float = 10.0
    facade_height_m: float = 8.0
    dash_length_m: float = 3.0
    dash_period_m: float = 6.0
    marking_half_width_m: float = 0.075

    def render(self, rig: StereoRig, x_offset_m: float = 0.0) -> tuple[np.ndarray, np.ndarray]:
        """(depth_m, class ids) of the left camera with the vehicle ``x_offset_m`` along the street."""
        depth, ids, _ = self.render_view(rig, x_offset_m)
        return depth, ids

    def render_stereo(
        self, rig: StereoRig, x_offset_m: float = 0.0
    ) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        """(left rgb, right rgb, left depth_m, left class ids) with surface texture fixed to the world."""
        depth, ids, left = self.render_view(rig, x_offset_m)
        _, _, right = self.render_view(rig, x_offset_m, camera_shift_right_m=rig.baseline_m)
        return left, right, depth, ids

    def render_view(
        self, rig: StereoRig, x_offset_m: float = 0.0, camera_shift_right_m: float = 0.0
    ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """(depth_m, class ids, rgb) of the left camera, or of one shifted right along its x axis."""
        cls = SBEV_CLASSES
        v, u = np.mgrid[0 : rig.height_px, 0 : rig.width_px].astype(np.float64)
        rays_cam = np.stack([(u - rig.cx_px) / rig.fx_px, (v - rig.cy_px) / rig.fy_px, np.ones_like(u)], axis=-1)
        t = rig.mount.vehicle_from_camera()
        rays = rays_cam @ t[:3, :3].T  # z_cam = 1, so the ray parameter is the optical depth
        centre = t[:3, 3] + camera_shift_right_m * t[:3, 0]
        with np.errstate(divide="ignore", invalid="ignore"):
            s_ground = np.where(rays[..., 2] < 0, -centre[2] / rays[..., 2], np.inf)
            side = np.sign(rays[..., 1]) * self.facade_m
            s_wall = np.where(np.abs(rays[..., 1]) > 1e-9, (side - centre[1]) / rays[..., 1], np.inf)
        s_wall = np.where(s_wall > 0, s_wall, np.inf)
        wall_z = centre[2] + s_wall * rays[..., 2]
        s_wall = np.where(wall_z <= self.facade_height_m, s_wall, np.inf)
        depth = np.minimum(s_ground, s_wall)
        sky = ~np.isfinite(depth)
        depth = np.where(sky, 0.0, depth)
        hit = centre + depth[..., None] * rays
        ay = np.abs(hit[..., 1])
        x_along = hit[..., 0] + x_offset_m
        ids = np.full(depth.shape, cls.id_of("terrain"), dtype=np.uint8)
        ids[ay < self.sidewalk_outer_m] = cls.id_of("sidewalk")
        ids[ay < self.road_half_width_m] = cls.id_of("road")
        dash = (np.mod(x_along, self.dash_period_m) < self.dash_length_m) & (ay < self.marking_half_width_m)
        ids[dash] = cls.id_of("lane_marking")
        ids[s_wall <= s_ground] = cls.id_of("building")
        ids[sky] = 0
        rgb = self._texture(x_along, hit[..., 1], hit[..., 2], ids, sky)
        return depth.astype(np.float32), ids, rgb

    @staticmethod
    def _texture(x: np.ndarray, y: np.ndarray, z: np.ndarray, ids: np.ndarray, sky: np.ndarray) -> np.ndarray:
        """Colour from world position (so both cameras see the same surface) and class."""
        base = SBEV_CLASSES.palette()[ids].astype(np.float64) * 0.6 + 40.0
        # value noise on a 5 cm lattice of the surface coordinates, hashed deterministically
        qx, qy, qz = (np.floor(c * 20.0).astype(np.int64).astype(np.uint64) for c in (x, y, z))
        h = (qx * np.uint64(73856093)) ^ (qy * np.uint64(19349663)) ^ (qz * np.uint64(83492791))
        # avalanche (murmur finaliser) so that neighbouring cells get unrelated values: a plain
        # linear hash is nearly periodic, and periodic texture makes stereo matching ambiguous
        h ^= h >> np.uint64(33)
        h *= np.uint64(0xFF51AFD7ED558CCD)
        h ^= h >> np.uint64(33)
        noise = ((h >> np.uint64(40)).astype(np.float64) / float(1 << 24) - 0.5) * 90.0
        stripes = 25.0 * np.sin(x * 3.1 + 1.7 * y) * np.cos(z * 4.3)
        rgb = base + (noise + stripes)[..., None]
        rgb[sky] = (150, 190, 235)
        return np.clip(rgb, 0, 255).astype(np.uint8)
