import numpy as np
import pytest

from sbev.errors import TopoError
from sbev.geometry import angle_diff, path_length_m
from sbev.routes import load_route
from sbev.topo import TopoConfig, build_topo_map
from tests.conftest import KITTI00


def straight(length_m: float, step_m: float = 1.0, y: float = 0.0, heading: float = 0.0) -> np.ndarray:
    s = np.arange(0.0, length_m, step_m)
    return np.stack([s * np.cos(heading), y + s * np.sin(heading), np.full_like(s, heading)], axis=1)


def test_straight_route_node_spacing():
    topo = build_topo_map(straight(200.0), TopoConfig(translation_m=20, heading_deg=30))
    assert len(topo) == 10  # a node every 21 m of 1 m steps (0, 21, ..., 189)
    gaps = np.diff(topo.nodes_map[:, 0])
    assert np.all((gaps > 20) & (gaps <= 21.0 + 1e-9))


def test_turning_in_place_makes_nodes_by_heading():
    spin = np.stack([np.zeros(13), np.zeros(13), np.deg2rad(np.arange(13) * 15.0)], axis=1)
    topo = build_topo_map(spin, TopoConfig(translation_m=20, heading_deg=30))
    assert 5 <= len(topo) <= 7  # 180 deg in 31..45 deg jumps


def test_second_pass_in_another_lane_reuses_nodes_opposite_direction_does_not():
    first = straight(200.0)
    again = straight(200.0, y=3.5)  # same street, next lane, same direction
    topo = build_topo_map(np.concatenate([first, again]))
    assert len(topo) == len(build_topo_map(first))
    back = straight(200.0, heading=np.pi) + np.array([199.0, 0.0, 0.0])  # 199 m -> 0 m, facing -x
    topo2 = build_topo_map(np.concatenate([first, back]))
    assert len(topo2) == 2 * len(build_topo_map(first))


def test_kitti00_real_route():
    route = load_route("kitti00")
    poses = route.poses_map
    assert len(poses) == 4541
    length = path_length_m(poses)
    assert 3600 < length < 3800  # KITTI 00 is about 3.7 km
    config = TopoConfig.preset("urban")
    topo = build_topo_map(poses, config)
    a = topo.assign(poses)
    # every frame within both thresholds of its node
    assert a.admissible.all()
    assert a.translation_m.max() <= config.translation_m
    assert np.rad2deg(a.heading_rad.max()) <= config.heading_deg
    # node count: at most one per threshold of driven length, fewer because of the revisits
    no_reuse, last = 1, poses[0]
    for p in poses[1:]:
        if np.hypot(*(p[:2] - last[:2])) > 20 or abs(angle_diff(p[2], last[2])) > np.deg2rad(30):
            no_reuse, last = no_reuse + 1, p
    assert 0.5 * length / 20 < len(topo) < 0.9 * no_reuse
    # revisits reuse nodes: many frames sit on a node made long before they were driven
    first_frame = np.array([np.argmin(np.linalg.norm(poses - n, axis=1)) for n in topo.nodes_map])  # node = a frame
    revisit = np.arange(len(poses)) - first_frame[a.node] > 600
    assert revisit.mean() > 0.10
    # no duplicates stacked: nodes with similar heading are more than a threshold apart
    n = topo.nodes_map
    d = np.linalg.norm(n[:, None, :2] - n[None, :, :2], axis=-1)
    same_heading = np.abs(angle_diff(n[:, None, 2], n[None, :, 2])) <= np.deg2rad(30)
    np.fill_diagonal(same_heading, False)
    assert d[same_heading].min() > config.translation_m


def test_kitti00_matches_shared_copy():
    from sbev.datasets.kitti import kitti_ground_poses

    shipped = load_route("kitti00").poses_map
    shared = kitti_ground_poses(KITTI00 / "poses.txt")
    assert np.allclose(shipped[:, :2], shared[:, :2] - shared[0, :2]) and np.allclose(shipped[:, 2], shared[:, 2])


def test_highway_preset_and_errors():
    topo = build_topo_map(straight(400.0), TopoConfig.preset("highway"))
    assert len(topo) == 10
    with pytest.raises(TopoError, match="unknown"):
        TopoConfig.preset("moon")
    with pytest.raises(TopoError, match="empty"):
        build_topo_map(np.zeros((0, 3)))


def test_assigning_no_poses_gives_empty_arrays():
    topo = build_topo_map(np.array([[0.0, 0.0, 0.0], [30.0, 0.0, 0.0]]))
    a = topo.assign(np.zeros((0, 3)))
    assert a.node.shape == (0,) and a.node.dtype == np.int64 and a.admissible.dtype == bool
