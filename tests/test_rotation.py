"""Rotation conversions and the exact derivative of Rodrigues' formula (issue 3)."""

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from stages.rotation import (
    axis_angle_to_matrix,
    axis_angle_to_matrix_with_jacobian,
    compose_axis_angle,
    matrix_to_axis_angle,
    skew,
)


@pytest.fixture
def rng():
    return np.random.default_rng(0)


def test_matches_scipy_and_is_orthonormal(rng):
    r = rng.normal(size=(5, 7, 3))
    R = axis_angle_to_matrix(r)
    assert R.shape == (5, 7, 3, 3)
    ref = Rotation.from_rotvec(r.reshape(-1, 3)).as_matrix().reshape(5, 7, 3, 3)
    np.testing.assert_allclose(R, ref, atol=1e-14)
    np.testing.assert_allclose(R @ np.swapaxes(R, -1, -2), np.broadcast_to(np.eye(3), R.shape), atol=1e-14)
    np.testing.assert_allclose(np.linalg.det(R), 1.0, atol=1e-13)


def test_zero_and_tiny_angles_are_exact():
    assert np.array_equal(axis_angle_to_matrix(np.zeros(3)), np.eye(3))
    r = np.array([1e-7, -2e-7, 3e-8])
    np.testing.assert_allclose(axis_angle_to_matrix(r), Rotation.from_rotvec(r).as_matrix(), atol=1e-16)


def test_round_trip(rng):
    r = rng.normal(size=(50, 3))
    r *= (rng.uniform(0, np.pi - 1e-3, 50) / np.linalg.norm(r, axis=1))[:, None]
    np.testing.assert_allclose(matrix_to_axis_angle(axis_angle_to_matrix(r)), r, atol=1e-12)
    assert matrix_to_axis_angle(np.zeros((0, 3, 3))).shape == (0, 3)


@pytest.mark.parametrize("scale", [0.0, 1e-6, 1e-3, 0.5, 2.0, 3.1])
def test_derivative_matches_central_differences(rng, scale):
    r = rng.normal(size=(4, 3))
    norms = np.linalg.norm(r, axis=1, keepdims=True)
    r = r / norms * scale
    R, dR = axis_angle_to_matrix_with_jacobian(r)
    np.testing.assert_allclose(R, axis_angle_to_matrix(r), atol=1e-15)
    h = 1e-6
    for i in range(3):
        e = np.zeros(3)
        e[i] = h
        fd = (axis_angle_to_matrix(r + e) - axis_angle_to_matrix(r - e)) / (2 * h)
        np.testing.assert_allclose(dR[:, i], fd, atol=1e-9)


def test_derivative_at_zero_is_generator():
    _, dR = axis_angle_to_matrix_with_jacobian(np.zeros(3))
    np.testing.assert_allclose(dR, skew(np.eye(3)), atol=1e-15)


def test_skew_and_compose(rng):
    a, b = rng.normal(size=(2, 6, 3))
    np.testing.assert_allclose(np.einsum("nij,nj->ni", skew(a), b), np.cross(a, b), atol=1e-14)
    r = compose_axis_angle(a * 0.3, b * 0.3)
    ref = (Rotation.from_rotvec(a * 0.3) * Rotation.from_rotvec(b * 0.3)).as_rotvec()
    np.testing.assert_allclose(r, ref, atol=1e-12)


def test_bad_shapes_raise():
    with pytest.raises(ValueError, match="got shape"):
        axis_angle_to_matrix(np.zeros((2, 4)))
    with pytest.raises(ValueError, match="got shape"):
        matrix_to_axis_angle(np.zeros((3, 4)))
