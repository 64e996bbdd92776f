"""The pose convention R = Ry(beta) Rx(alpha) Rz(gamma) and its derivatives."""

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from conftest import central_differences
from hexcal.rotation import (
    angles_from_matrix,
    angular_velocity_matrix,
    compose_poses,
    invert_poses,
    rotation_derivatives,
    rotation_matrix,
    rotation_rows,
    wrap_angles,
)


def random_angles(rng, count):
    """Angles inside the range angles_from_matrix returns: |alpha| < pi/2, |beta|, |gamma| < pi."""
    return rng.uniform([-1.5, -3.1, -3.1], [1.5, 3.1, 3.1], size=(count, 3))


def random_poses(rng, count):
    return np.hstack([rng.uniform(-100, 100, size=(count, 3)), random_angles(rng, count)])


def test_matches_scipy_zxy(rng):
    angles = random_angles(rng, 50)
    expected = Rotation.from_euler("zxy", angles[:, [2, 0, 1]]).as_matrix()
    np.testing.assert_allclose(rotation_matrix(angles), expected, atol=1e-14)


def test_matches_elementary_product(rng):
    alpha, beta, gamma = random_angles(rng, 1)[0]
    c, s = np.cos, np.sin
    rx = np.array([[1, 0, 0], [0, c(alpha), -s(alpha)], [0, s(alpha), c(alpha)]])
    ry = np.array([[c(beta), 0, s(beta)], [0, 1, 0], [-s(beta), 0, c(beta)]])
    rz = np.array([[c(gamma), -s(gamma), 0], [s(gamma), c(gamma), 0], [0, 0, 1]])
    np.testing.assert_allclose(rotation_matrix([alpha, beta, gamma]), ry @ rx @ rz, atol=1e-14)


def test_rotation_rows_are_rotation_matrix_bit_for_bit(rng):
    # poses last, from a strided view of a (6, n) pose array (rows not adjacent), an odd count: the
    # sines and cosines of all angles in one call each give each matrix entry's bits of rotation_matrix
    poses = random_poses(rng, 1001).T
    view = poses[3:, 1:]
    rows = rotation_rows(view)
    assert rows.shape == (9, 1000)
    assert np.array_equal(rows, rotation_matrix(view.T).reshape(1000, 9).T)
    expected = Rotation.from_euler("zxy", view.T[:, [2, 0, 1]]).as_matrix().reshape(1000, 9).T
    np.testing.assert_allclose(rows, expected, atol=1e-14)


def test_single_and_batched_shapes():
    assert rotation_matrix(np.zeros(3)).shape == (3, 3)
    assert rotation_matrix(np.zeros((4, 2, 3))).shape == (4, 2, 3, 3)
    np.testing.assert_array_equal(rotation_matrix(np.zeros(3)), np.eye(3))


def test_derivatives_match_central_differences(rng):
    angles = random_angles(rng, 20)
    rotation, derivatives = rotation_derivatives(angles)
    np.testing.assert_allclose(rotation, rotation_matrix(angles), atol=0)
    numeric = central_differences(rotation_matrix, angles, 1e-6)  # (n, 3, 3, angle)
    for axis in range(3):
        error = np.max(np.abs(derivatives[:, axis] - numeric[..., axis])) / np.max(np.abs(numeric[..., axis]))
        assert error < 1e-6, f"dR/d angle {axis}: relative error {error:.2e}"


def test_angular_velocity_matrix_is_skew_part_of_dR_RT(rng):
    angles = random_angles(rng, 20)
    rotation, derivatives = rotation_derivatives(angles)
    rates = angular_velocity_matrix(angles)
    for axis in range(3):
        omega_hat = derivatives[:, axis] @ np.swapaxes(rotation, 1, 2)
        # dR R^T is skew-symmetric, and its axial vector is the angular velocity per unit rate
        np.testing.assert_allclose(omega_hat, -np.swapaxes(omega_hat, 1, 2), atol=1e-12)
        omega = np.stack([omega_hat[:, 2, 1], omega_hat[:, 0, 2], omega_hat[:, 1, 0]], axis=1)
        np.testing.assert_allclose(omega, rates[:, :, axis], atol=1e-12)


def test_angles_from_matrix_round_trip(rng):
    angles = random_angles(rng, 100)
    np.testing.assert_allclose(angles_from_matrix(rotation_matrix(angles)), angles, atol=1e-12)
    assert angles_from_matrix(np.eye(3)).shape == (3,)


def test_compose_with_inverse_is_identity(rng):
    poses = random_poses(rng, 30)
    np.testing.assert_allclose(compose_poses(poses, invert_poses(poses)), 0.0, atol=1e-11)
    np.testing.assert_allclose(compose_poses(invert_poses(poses), poses), 0.0, atol=1e-11)
    np.testing.assert_allclose(invert_poses(invert_poses(poses)), poses, atol=1e-11)


def test_compose_is_associative_and_maps_points(rng):
    a, b, c = random_poses(rng, 3)
    np.testing.assert_allclose(compose_poses(compose_poses(a, b), c), compose_poses(a, compose_poses(b, c)),
                               atol=1e-10)
    point = rng.normal(size=3)
    ab = compose_poses(a, b)

    def transform(pose, p):
        return pose[:3] + rotation_matrix(pose[3:]) @ p

    np.testing.assert_allclose(transform(ab, point), transform(a, transform(b, point)), atol=1e-11)


@pytest.mark.filterwarnings("ignore:Gimbal lock")
@pytest.mark.parametrize("angle", [np.pi / 2 - 1e-9, -np.pi / 2 + 1e-9])
def test_angles_near_gimbal_lock_give_the_same_matrix(angle):
    rotation = rotation_matrix([angle, 0.3, -0.2])
    np.testing.assert_allclose(rotation_matrix(angles_from_matrix(rotation)), rotation, atol=1e-8)


def test_wrap_angles_keeps_the_rotation_and_lands_in_a_half_open_turn(rng):
    angles = rng.uniform(-20, 20, (200, 3))
    angles[:4] = [[np.pi, -np.pi, 3 * np.pi], [-3 * np.pi, 0, 0], [0, 0, 0], [1e-17, -1e-17, 2 * np.pi]]
    wrapped = wrap_angles(angles)
    assert np.all((wrapped > -np.pi) & (wrapped <= np.pi))
    np.testing.assert_allclose(rotation_matrix(wrapped), rotation_matrix(angles), atol=1e-12)
    np.testing.assert_allclose(wrapped[:2], [[np.pi, np.pi, np.pi], [np.pi, 0, 0]], atol=1e-12)
    turns = (angles - wrapped) / (2 * np.pi)
    np.testing.assert_allclose(turns, np.round(turns), atol=1e-9)
    inside = np.abs(angles) < 3
    assert np.array_equal(wrapped[inside], angles[inside])  # untouched: no rounding of poses already in range
