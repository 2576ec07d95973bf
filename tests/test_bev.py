import numpy as np
import pytest

from sbev.bev import BevAccumulator, BevPoints, BevRasterizer, BevSpec, project_to_vehicle
from sbev.camera import RIG_PRESETS
from sbev.errors import BevError
from sbev.labels import SBEV_CLASSES
from sbev.scenes import PlanarStreet
from tests.conftest import tiny_rig

ROAD, BUILDING, TERRAIN = (SBEV_CLASSES.id_of(n) for n in ("road", "building", "terrain"))


def points(xyz, ids):
    return BevPoints(np.asarray(xyz, np.float32).reshape(-1, 3), np.asarray(ids, np.uint8))


def test_cell_layout_vehicle_bottom_centre_facing_up():
    spec = BevSpec(size_px=20, m_per_px=0.5, frames_accumulated=1, samples_per_cell=0)
    r = BevRasterizer(spec).rasterize(points([[0.25, 0.25, 0], [9.75, -4.9, 0], [3.0, 4.9, 0]], [1, 2, 3]))
    assert r[19, 9] == 1  # just ahead and just left of the vehicle: bottom row, left of centre
    assert r[0, 19] == 2  # far ahead, right edge
    assert r[13, 0] == 3  # 3 m ahead, left edge
    assert (r > 0).sum() == 3


def test_highest_point_wins_then_larger_class():
    spec = BevSpec(size_px=10, m_per_px=1.0, frames_accumulated=1, samples_per_cell=0)
    rast = BevRasterizer(spec)
    r = rast.rasterize(points([[1.5, 0.5, 0.0], [1.5, 0.5, 3.0], [1.5, 0.5, 1.0]], [ROAD, BUILDING, TERRAIN]))
    assert r[8, 4] == BUILDING
    r = rast.rasterize(points([[1.5, 0.5, 0.0], [1.5, 0.5, 0.0]], [TERRAIN, ROAD]))
    assert r[8, 4] == max(TERRAIN, ROAD)


def test_limits_drop_points():
    spec = BevSpec(
        size_px=10, m_per_px=1.0, frames_accumulated=1, max_height_m=2.0, max_range_m=5.0, samples_per_cell=0
    )
    r = BevRasterizer(spec).rasterize(
        points([[1.5, 0.5, 2.5], [7.5, 0.5, 0.0], [-1.0, 0, 0], [2.5, 0.5, 0.0]], [1, 1, 1, 2])
    )
    assert (r > 0).sum() == 1 and r[7, 4] == 2
    with pytest.raises(BevError, match="outside"):
        BevRasterizer(spec).rasterize(points([[1, 0, 0]], [200]))


def test_planar_street_projects_to_its_layout():
    rig = RIG_PRESETS["kitti"]
    spec = BevSpec(frames_accumulated=1)
    street = PlanarStreet()
    depth, ids = street.render(rig)
    pts = project_to_vehicle(depth, ids, rig, spec)
    ground = pts.class_ids == ROAD
    assert np.abs(pts.xyz_m[ground, 2]).max() < 1e-3  # road points lie on the road plane
    assert np.abs(pts.xyz_m[ground, 1]).max() <= street.road_half_width_m + 1e-3
    walls = pts.class_ids == BUILDING
    assert np.allclose(np.abs(pts.xyz_m[walls, 1]), street.facade_m, atol=1e-3)
    r = BevRasterizer(spec).rasterize(pts)
    row = r[352 - 1 - 150]  # 15 m ahead
    road_cols = np.nonzero(row == ROAD)[0]
    assert len(road_cols) == pytest.approx(2 * street.road_half_width_m / spec.m_per_px, abs=2)
    assert road_cols.mean() == pytest.approx(175.5, abs=1.0)  # centred
    assert BUILDING in row[74:78] and BUILDING in row[274:278]  # facades at +-10 m (cell edges)
    assert BUILDING not in row[80:272]


def test_thinning_keeps_coverage_with_fewer_points():
    rig = RIG_PRESETS["kitti"]
    depth, ids = PlanarStreet().render(rig)
    full_spec = BevSpec(frames_accumulated=1, samples_per_cell=0)
    thin_spec = BevSpec(frames_accumulated=1)
    full = project_to_vehicle(depth, ids, rig, full_spec)
    thin = project_to_vehicle(depth, ids, rig, thin_spec)
    assert len(thin.class_ids) < 0.6 * len(full.class_ids)
    a = BevRasterizer(full_spec).rasterize(full)
    b = BevRasterizer(thin_spec).rasterize(thin)
    filled = a > 0
    assert (b[filled] == a[filled]).mean() > 0.97
    assert (b > 0).sum() >= 0.97 * filled.sum()


def test_validity_mask_and_shape_checks():
    rig = tiny_rig()
    spec = BevSpec(frames_accumulated=1, samples_per_cell=0)
    depth, ids = PlanarStreet().render(rig)
    none_valid = project_to_vehicle(depth, ids, rig, spec, valid=np.zeros_like(depth, bool))
    assert len(none_valid.class_ids) == 0
    with pytest.raises(BevError, match="differ"):
        project_to_vehicle(depth, ids[:-1], rig, spec)
    with pytest.raises(BevError, match="rig is"):
        project_to_vehicle(depth[:-1], ids[:-1], rig, spec)


def test_accumulation_moves_past_frames_by_relative_motion():
    spec = BevSpec(size_px=40, m_per_px=0.5, frames_accumulated=3, samples_per_cell=0)
    acc = BevAccumulator(spec)
    marker = points([[10.25, 0.25, 0.0]], [ROAD])
    r0 = acc.push(marker, np.array([0.0, 0.0, 0.0]))
    assert r0[39 - 20, 19] == ROAD
    # drive 2 m forward and see nothing new: the marker is now 8.25 m ahead
    r1 = acc.push(points(np.zeros((0, 3)), []), np.array([2.0, 0.0, 0.0]))
    assert r1[39 - 16, 19] == ROAD and (r1 > 0).sum() == 1
    # turn 90 deg left in place: the marker is now 8.25 m to the right, 0.25 m ahead
    r2 = acc.push(points(np.zeros((0, 3)), []), np.array([2.0, 0.0, np.pi / 2]))
    assert r2[39, 36] == ROAD and (r2 > 0).sum() == 1


def test_accumulation_window_and_turn():
    spec = BevSpec(size_px=40, m_per_px=0.5, frames_accumulated=2, samples_per_cell=0)
    acc = BevAccumulator(spec)
    acc.push(points([[5.25, 2.25, 0.0]], [ROAD]), np.array([0.0, 0.0, 0.0]))
    # a quarter turn left about the origin: the point (5.25, 2.25) is now at (2.25, -5.25)
    r = acc.push(points(np.zeros((0, 3)), []), np.array([0.0, 0.0, np.pi / 2]))
    assert r[39 - 4, 20 + 10] == ROAD
    # the window holds one past frame: two frames later the marker is gone
    acc.push(points(np.zeros((0, 3)), []), np.array([0.0, 0.0, np.pi / 2]))
    r = acc.push(points(np.zeros((0, 3)), []), np.array([0.0, 0.0, np.pi / 2]))
    assert (r > 0).sum() == 0
    with pytest.raises(BevError, match="one pose"):
        acc.push(points(np.zeros((0, 3)), []), np.zeros((2, 3)))
