"""robots.transforms.fit_rigid_transform: the one rigid / similarity point fit."""
from __future__ import annotations

import numpy as np
import pytest

from robots.transforms import fit_rigid_transform, make_transform, rotvec_to_matrix


@pytest.fixture
def points():
    rng = np.random.default_rng(4)
    P = rng.normal(size=(60, 3))
    R = rotvec_to_matrix(np.array([0.3, -1.2, 2.0]))
    return rng, P, R, np.array([1.0, -2.0, 0.5])


def test_recovers_a_rigid_transform(points):
    rng, P, R, t = points
    T, s = fit_rigid_transform(P, P @ R.T + t)
    assert s == 1.0
    assert np.allclose(T, make_transform(R, t), atol=1e-12)


def test_recovers_a_similarity_with_scale(points):
    rng, P, R, t = points
    T, s = fit_rigid_transform(P, 2.5 * P @ R.T + t, with_scale=True)
    assert s == pytest.approx(2.5, rel=1e-12)
    assert np.allclose(T, make_transform(R, t), atol=1e-12)
    # Umeyama's scale is the least-squares one: scaled, rotated source against target
    Q = 2.5 * P @ R.T + t + rng.normal(scale=0.05, size=P.shape)
    T, s = fit_rigid_transform(P, Q, with_scale=True)
    fitted = s * P @ T[:3, :3].T + T[:3, 3]
    for ds in (-1e-3, 1e-3):
        worse = (s + ds) * P @ T[:3, :3].T + (Q.mean(0) - (s + ds) * T[:3, :3] @ P.mean(0))
        assert np.sum((worse - Q) ** 2) > np.sum((fitted - Q) ** 2)


def test_weights_ignore_rows_of_weight_zero(points):
    rng, P, R, t = points
    Q = P @ R.T + t
    Q[:10] += rng.normal(scale=1.0, size=(10, 3))  # outliers
    w = np.ones(len(P))
    w[:10] = 0.0
    T, _ = fit_rigid_transform(P, Q, w)
    assert np.allclose(T, make_transform(R, t), atol=1e-12)
    T_unweighted, _ = fit_rigid_transform(P, Q)
    assert not np.allclose(T_unweighted, make_transform(R, t), atol=1e-3)


def test_bad_input():
    with pytest.raises(ValueError, match="both be"):
        fit_rigid_transform(np.zeros((5, 3)), np.zeros((4, 3)))
    with pytest.raises(ValueError, match="weights"):
        fit_rigid_transform(np.eye(3), np.eye(3), np.zeros(3))
    with pytest.raises(ValueError, match="coincide"):
        fit_rigid_transform(np.ones((4, 3)), np.ones((4, 3)), with_scale=True)


def test_so3_maps_and_jacobians_follow_the_right_perturbation_convention():
    from robots.transforms import (boxminus, boxplus, rotvec_to_matrix, so3_exp, so3_left_jacobian, so3_log,
                                   so3_log_small, so3_right_jacobian, so3_right_jacobian_inv)
    rng = np.random.default_rng(5)
    phi = np.concatenate([rng.normal(0, 1.0, (20, 3)), rng.normal(0, 1e-5, (5, 3)), np.zeros((1, 3))])
    assert np.allclose(so3_exp(phi), rotvec_to_matrix(phi), atol=1e-13)
    assert np.allclose(so3_log(so3_exp(phi)), phi, atol=1e-10)
    small = rng.normal(0, 0.05, (20, 3))
    assert np.allclose(so3_log_small(so3_exp(small)), small, atol=1e-9)
    h = 1e-6
    Jr, Jl, Jri = so3_right_jacobian(phi), so3_left_jacobian(phi), so3_right_jacobian_inv(phi)
    for k in range(3):
        d = np.zeros(3)
        d[k] = h
        # Exp(phi + d) = Exp(phi) Exp(Jr d) = Exp(Jl d) Exp(phi)
        right = so3_log(np.swapaxes(so3_exp(phi), -1, -2) @ so3_exp(phi + d)) / h
        left = so3_log(so3_exp(phi + d) @ np.swapaxes(so3_exp(phi), -1, -2)) / h
        assert np.allclose(right, Jr[..., k], atol=1e-5) and np.allclose(left, Jl[..., k], atol=1e-5)
        # Log(Exp(phi) Exp(d)) = phi + Jr^-1 d
        assert np.allclose((so3_log(so3_exp(phi) @ so3_exp(d)) - phi) / h, Jri[..., k], atol=1e-5)
    assert np.allclose(Jri @ Jr, np.eye(3), atol=1e-12)
    T = boxplus(np.eye(4), rng.normal(0, 0.5, 6))
    xi = rng.normal(0, 0.1, (4, 6))
    assert np.allclose(boxminus(boxplus(T, xi), T), xi, atol=1e-12)


def test_parent_frame_covariance_maps_the_right_perturbation():
    from robots.transforms import boxplus, matrix_to_rotvec, parent_frame_covariance
    rng = np.random.default_rng(6)
    T = boxplus(np.eye(4), rng.normal(0, 0.7, 6))
    xi = rng.normal(0, 1e-3, 6)
    Tp = boxplus(T, xi)
    y = np.concatenate([Tp[:3, 3] - T[:3, 3], matrix_to_rotvec(Tp[:3, :3] @ T[:3, :3].T)])
    assert np.allclose(parent_frame_covariance(T, np.outer(xi, xi)), np.outer(y, y), atol=1e-15)


def test_numpy_rotation_maps_agree_with_scipy_to_rounding_and_cross3_with_numpy():
    from scipy.spatial.transform import Rotation

    from robots.transforms import cross3, matrix_to_rotvec
    rng = np.random.default_rng(3)
    axes = rng.normal(size=(400, 3))
    axes /= np.linalg.norm(axes, axis=1, keepdims=True)
    angles = np.concatenate([[0.0, 1e-12, 1e-7, 1e-4], rng.uniform(0.0, np.pi - 1e-6, 395), [np.pi - 1e-9]])
    v = axes * angles[:, None]
    R = Rotation.from_rotvec(v).as_matrix()
    np.testing.assert_allclose(rotvec_to_matrix(v), R, atol=2e-15)
    np.testing.assert_allclose(matrix_to_rotvec(R), Rotation.from_matrix(R).as_rotvec(), atol=2e-9)
    np.testing.assert_allclose(matrix_to_rotvec(R[:-1]), v[:-1], atol=2e-14)   # up to pi - 1e-6 exactly
    assert rotvec_to_matrix(v[5]).shape == (3, 3) and matrix_to_rotvec(R[5]).shape == (3,)
    a, b = rng.normal(size=(7, 1, 3)), rng.normal(size=(5, 3))
    np.testing.assert_allclose(cross3(a, b), np.cross(a, b), atol=1e-15)
