import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from sbev.errors import GeometryError
from sbev.geometry import (
    covariance_with_sigmas,
    ground_pose_from_camworld,
    matrix_to_se2,
    path_length_m,
    se2_apply,
    se2_compose,
    se2_inverse,
    se2_relative,
    se2_to_matrix,
    se2_weighted_mean,
    wrap_angle,
)

coord = st.floats(-1e4, 1e4, allow_nan=False)
angle = st.floats(-20.0, 20.0, allow_nan=False)
pose = st.tuples(coord, coord, angle).map(np.array)


def close(a, b, tol=1e-6):
    a, b = np.asarray(a), np.asarray(b)
    assert np.allclose(a[..., :2], b[..., :2], atol=tol * (1 + np.abs(b[..., :2]).max()))
    assert np.allclose(wrap_angle(a[..., 2] - b[..., 2]), 0.0, atol=1e-7)


@given(pose, pose, pose)
def test_compose_is_associative(a, b, c):
    close(se2_compose(se2_compose(a, b), c), se2_compose(a, se2_compose(b, c)))


@given(pose)
def test_inverse_gives_identity(a):
    close(se2_compose(a, se2_inverse(a)), np.zeros(3))
    close(se2_compose(se2_inverse(a), a), np.zeros(3))


@given(pose, pose)
def test_frame_is_node_times_relative(node, frame):
    close(se2_compose(node, se2_relative(node, frame)), frame)


@given(pose)
def test_matrix_round_trip_and_angles_wrapped(a):
    back = matrix_to_se2(se2_to_matrix(a))
    close(back, a)
    assert -np.pi < back[2] <= np.pi


@settings(max_examples=50)
@given(st.floats(-100, 100, allow_nan=False))
def test_wrap_range(theta):
    w = wrap_angle(theta)
    assert -np.pi < w <= np.pi
    assert np.isclose(np.cos(w), np.cos(theta), atol=1e-9) and np.isclose(np.sin(w), np.sin(theta), atol=1e-9)


def test_wrap_pi_boundary():
    assert wrap_angle(np.pi) == pytest.approx(np.pi)
    assert wrap_angle(-np.pi) == pytest.approx(np.pi)


def test_batched_matches_loop():
    rng = np.random.default_rng(0)
    a, b = rng.normal(size=(50, 3)) * 10, rng.normal(size=(50, 3)) * 10
    batched = se2_compose(a, b)
    for i in range(50):
        close(batched[i], se2_compose(a[i], b[i]))
    # broadcasting one node over many frames
    rel = se2_relative(a[0], b)
    close(se2_compose(a[0], rel), b)


def test_compose_example():
    # a quarter turn left, then 1 m forward ends up 1 m to the left of the origin
    close(se2_compose([0, 0, np.pi / 2], [1, 0, 0]), [0, 1, np.pi / 2])
    assert np.allclose(se2_apply(np.array([1.0, 2.0, np.pi]), np.array([[1.0, 0.0]])), [[0.0, 2.0]])


def test_bad_input_raises():
    with pytest.raises(GeometryError, match="shape"):
        se2_compose(np.zeros(2), np.zeros(3))
    with pytest.raises(GeometryError, match="NaN"):
        se2_inverse(np.array([np.nan, 0, 0]))


def test_ground_pose_from_camera_world():
    # camera at x_w = -2 (2 m left in camera convention), z_w = 5 forward, turned 90 deg left
    yaw = np.pi / 2
    m = np.eye(4)
    # camera axes in world (y down): forward (z_cam) points to world -x (= map +y)
    m[:3, 2] = [-np.sin(yaw), 0, np.cos(yaw)]
    m[:3, 0] = [np.cos(yaw), 0, np.sin(yaw)]
    m[:3, 1] = [0, 1, 0]
    m[:3, 3] = [-2.0, -1.65, 5.0]
    p = ground_pose_from_camworld(m[None])[0]
    close(p, [5.0, 2.0, np.pi / 2])


def test_path_length():
    assert path_length_m(np.array([[0, 0, 0], [3, 4, 0], [3, 5, 1.0]])) == pytest.approx(6.0)


def test_a_covariance_given_new_sigmas_keeps_its_correlations():
    cov = np.array([[4.0, 1.2, 0.1], [1.2, 1.0, 0.0], [0.1, 0.0, 0.01]])
    out = covariance_with_sigmas(cov, [1.0, 3.0, 0.1])
    assert np.allclose(np.sqrt(np.diag(out)), [1.0, 3.0, 0.1])
    corr = lambda c: c / np.sqrt(np.outer(np.diag(c), np.diag(c)))  # noqa: E731
    assert np.allclose(corr(out), corr(cov))


def test_weighted_mean_of_poses_averages_headings_across_the_wrap():
    poses = np.array([[0.0, 0.0, np.deg2rad(179.0)], [2.0, 4.0, np.deg2rad(-179.0)]])
    mean = se2_weighted_mean(poses, [1.0, 1.0])
    assert np.allclose(mean[:2], [1.0, 2.0]) and np.isclose(abs(mean[2]), np.pi)
    assert np.allclose(se2_weighted_mean(poses, [3.0, 1.0])[:2], [0.5, 1.0])
    for bad in ([1.0], [-1.0, 2.0], [0.0, 0.0]):
        with pytest.raises(GeometryError, match="weights"):
            se2_weighted_mean(poses, bad)
