"""SE(2) pose algebra on arrays of shape (..., 3) holding [x_m, y_m, theta_rad].

Conventions (DESIGN.md): map frame x/y in metres, theta counter-clockwise from the map's x axis,
always wrapped to (-pi, pi]. ``rel = inv(node) * frame`` and ``frame = node * rel`` (paper III-E).
All functions broadcast over leading dimensions.
"""

from __future__ import annotations

import numpy as np

from sbev.errors import GeometryError

Array = np.ndarray


def wrap_angle(theta_rad: Array | float) -> Array:
    """Wrap angles to (-pi, pi]."""
    theta = np.asarray(theta_rad, dtype=np.float64)
    wrapped = np.pi - np.mod(np.pi - theta, 2.0 * np.pi)
    return wrapped


def angle_diff(a_rad: Array | float, b_rad: Array | float) -> Array:
    """Signed smallest difference a - b, wrapped to (-pi, pi]."""
    return wrap_angle(np.asarray(a_rad) - np.asarray(b_rad))


def as_poses(poses: Array, name: str = "poses") -> Array:
    """Validate and return a float64 array of SE(2) poses with last dimension 3."""
    arr = np.asarray(poses, dtype=np.float64)
    if arr.ndim == 0 or arr.shape[-1] != 3:
        raise GeometryError(f"{name}: expected shape (..., 3) [x, y, theta], got {arr.shape}")
    if not np.all(np.isfinite(arr)):
        raise GeometryError(f"{name}: contains NaN or infinite values")
    return arr


def se2_compose(a: Array, b: Array) -> Array:
    """a * b: the pose b expressed in a's frame, moved into a's parent frame."""
    a = as_poses(a, "a")
    b = as_poses(b, "b")
    ca, sa = np.cos(a[..., 2]), np.sin(a[..., 2])
    x = a[..., 0] + ca * b[..., 0] - sa * b[..., 1]
    y = a[..., 1] + sa * b[..., 0] + ca * b[..., 1]
    t = wrap_angle(a[..., 2] + b[..., 2])
    return np.stack(np.broadcast_arrays(x, y, t), axis=-1)


def se2_inverse(a: Array) -> Array:
    """inv(a), so that a * inv(a) is the identity."""
    a = as_poses(a, "a")
    c, s = np.cos(a[..., 2]), np.sin(a[..., 2])
    x = -(c * a[..., 0] + s * a[..., 1])
    y = -(-s * a[..., 0] + c * a[..., 1])
    return np.stack([x, y, wrap_angle(-a[..., 2])], axis=-1)


def se2_relative(node: Array, frame: Array) -> Array:
    """inv(node) * frame: the frame's pose in the node's frame (paper III-D)."""
    return se2_compose(se2_inverse(node), frame)


def se2_to_matrix(pose: Array) -> Array:
    """Homogeneous 3x3 matrices of shape (..., 3, 3)."""
    pose = as_poses(pose)
    c, s = np.cos(pose[..., 2]), np.sin(pose[..., 2])
    m = np.zeros(pose.shape[:-1] + (3, 3))
    m[..., 0, 0], m[..., 0, 1], m[..., 0, 2] = c, -s, pose[..., 0]
    m[..., 1, 0], m[..., 1, 1], m[..., 1, 2] = s, c, pose[..., 1]
    m[..., 2, 2] = 1.0
    return m


def matrix_to_se2(m: Array) -> Array:
    """Inverse of :func:`se2_to_matrix` (rotation part taken by its angle)."""
    m = np.asarray(m, dtype=np.float64)
    if m.shape[-2:] != (3, 3):
        raise GeometryError(f"expected (..., 3, 3) matrices, got {m.shape}")
    theta = np.arctan2(m[..., 1, 0], m[..., 0, 0])
    return np.stack([m[..., 0, 2], m[..., 1, 2], wrap_angle(theta)], axis=-1)


def se2_apply(pose: Array, xy: Array) -> Array:
    """Move points (N, 2) given in the pose's frame into its parent frame."""
    pose = as_poses(pose, "pose")
    xy = np.asarray(xy, dtype=np.float64)
    c, s = np.cos(pose[2]), np.sin(pose[2])
    out = np.empty_like(xy)
    out[:, 0] = pose[0] + c * xy[:, 0] - s * xy[:, 1]
    out[:, 1] = pose[1] + s * xy[:, 0] + c * xy[:, 1]
    return out


# The camera-convention world of KITTI and vKITTI2 (x right, y down, z forward at frame 0) maps to
# our z-up map frame as map_x = z_w, map_y = -x_w, map_z = -y_w (a proper rotation).
MAP_FROM_CAMWORLD = np.array([[0.0, 0.0, 1.0], [-1.0, 0.0, 0.0], [0.0, -1.0, 0.0]])


def ground_pose_from_camworld(world_from_camera: Array) -> Array:
    """Ground-plane poses (N, 3) of cameras given as world_from_camera (N, 3, 4) or (N, 4, 4).

    The world is in camera convention (y down). Position is the camera centre projected on the
    ground plane; heading is the optical axis projected on it.
    """
    m = np.asarray(world_from_camera, dtype=np.float64)
    if m.ndim != 3 or m.shape[1:] not in ((3, 4), (4, 4)):
        raise GeometryError(f"expected (N, 3, 4) or (N, 4, 4) camera poses, got {m.shape}")
    centre_map = m[:, :3, 3] @ MAP_FROM_CAMWORLD.T
    forward_map = m[:, :3, 2] @ MAP_FROM_CAMWORLD.T
    theta = np.arctan2(forward_map[:, 1], forward_map[:, 0])
    return np.stack([centre_map[:, 0], centre_map[:, 1], wrap_angle(theta)], axis=-1)


def path_length_m(poses: Array) -> float:
    """Length of the polyline through the poses' positions."""
    poses = as_poses(poses)
    if len(poses) < 2:
        return 0.0
    return float(np.sum(np.linalg.norm(np.diff(poses[:, :2], axis=0), axis=1)))


def se2_weighted_mean(poses: Array, weights: Array) -> Array:
    """Weighted mean (3,) of nearby poses (N, 3): positions averaged, headings averaged as turns
    from the first pose's (so 179 and -179 degrees average to 180, not 0)."""
    poses = as_poses(poses)
    w = np.asarray(weights, np.float64).reshape(-1)
    if len(w) != len(poses) or not len(w) or np.any(w < 0) or w.sum() <= 0:
        raise GeometryError(f"weights must be {len(poses)} non-negative values with a positive sum")
    w = w / w.sum()
    turns = wrap_angle(poses[:, 2] - poses[0, 2])
    return np.array([w @ poses[:, 0], w @ poses[:, 1], wrap_angle(poses[0, 2] + w @ turns)])


def covariance_map_from_vehicle(theta_rad: float, cov_vehicle: Array) -> Array:
    """A (longitudinal, lateral, heading) covariance of a pose with heading ``theta_rad``, turned
    into the map frame's (x, y, heading)."""
    c, s = np.cos(theta_rad), np.sin(theta_rad)
    rot = np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])
    return rot @ np.asarray(cov_vehicle, dtype=np.float64) @ rot.T


def covariance_with_sigmas(cov: Array, sigmas: Array) -> Array:
    """``cov`` (n, n) with its standard deviations set to ``sigmas`` (n,), correlations kept."""
    now = np.sqrt(np.maximum(np.diag(cov), 1e-18))
    scale = np.asarray(sigmas, np.float64) / now
    return cov * np.outer(scale, scale)


def odometry_step(pose: np.ndarray, dt_s: float, speed_mps: float, yaw_rate_radps: float) -> np.ndarray:
    """One dead-reckoning step of the unicycle model (midpoint heading); pose is [x, y, theta]."""
    th = pose[2] + 0.5 * yaw_rate_radps * dt_s
    return np.array(
        [
            pose[0] + speed_mps * dt_s * np.cos(th),
            pose[1] + speed_mps * dt_s * np.sin(th),
            wrap_angle(pose[2] + yaw_rate_radps * dt_s),
        ]
    )
