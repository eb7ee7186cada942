"""robots/so3_kernels.py (the compiled SO(3) helpers) against robots.transforms, their
batched numpy reference, on rotation vectors from 1e-9 rad to 3 rad (both branches of
every small-angle switch)."""
from __future__ import annotations

import numpy as np
import pytest

from robots import so3_kernels as k
from robots.transforms import (_NAMES, skew, so3_exp, so3_log, so3_log_small, so3_right_jacobian,
                               so3_right_jacobian_inv, so3_series_coefficients)


@pytest.fixture
def phis():
    rng = np.random.default_rng(17)
    axes = rng.normal(size=(40, 3))
    axes /= np.linalg.norm(axes, axis=1, keepdims=True)
    angles = np.geomspace(1e-9, 3.0, 40)        # below and above 1e-4 (exp), 0.2 (Jr^-1) and 1 (series)
    return axes * angles[:, None]


def test_exp_log_and_the_right_jacobians_match_robots_transforms(phis):
    R, out, Jr, Ji, K = np.empty((3, 3)), np.empty(3), np.empty((3, 3)), np.empty((3, 3)), np.empty((3, 3))
    for phi in phis:
        k.exp_so3(*phi, R)
        np.testing.assert_allclose(R, so3_exp(phi), rtol=0, atol=1e-15)
        far = k.log_so3(R, out)
        assert far == (np.cos(np.linalg.norm(phi)) < -0.9)     # near pi: left to the caller (scipy)
        if not far:
            np.testing.assert_allclose(out, so3_log(R), rtol=0, atol=1e-15)
            np.testing.assert_allclose(out, phi, rtol=1e-9, atol=1e-15)
        if np.linalg.norm(phi) < 0.17:          # so3_log_small's range
            np.testing.assert_allclose(k.log_so3_small(R), so3_log_small(R), rtol=0, atol=1e-16)
        k.right_jacobian(*phi, Jr)
        np.testing.assert_allclose(Jr, so3_right_jacobian(phi), rtol=0, atol=1e-15)
        k.right_jacobian_inv(*phi, Ji)
        np.testing.assert_allclose(Ji, so3_right_jacobian_inv(phi), rtol=0, atol=1e-14)
        np.testing.assert_allclose(Ji @ Jr, np.eye(3), rtol=0, atol=1e-12)
        k.hat(*phi, K)
        np.testing.assert_array_equal(K, skew(phi))


def test_log_flags_the_matrices_its_closed_form_does_not_take():
    out = np.empty(3)
    near_pi = so3_exp(np.array([0.0, 3.1, 0.0]))
    assert k.log_so3(near_pi, out)
    assert k.log_so3(1.001 * np.eye(3), out)            # not quite a rotation


def test_series_coefficients_and_products_match_numpy(phis):
    c = np.empty(7)
    for theta in np.linalg.norm(phis, axis=1):
        k.series(theta, c)
        ref = so3_series_coefficients(np.array(theta))
        np.testing.assert_allclose(c, [float(ref[n]) for n in _NAMES], rtol=1e-13, atol=1e-16)
    rng = np.random.default_rng(3)
    A, B, out = rng.normal(size=(4, 5)), rng.normal(size=(5, 3)), np.empty((4, 3))
    k.mm(A, B, out)
    np.testing.assert_allclose(out, A @ B, rtol=1e-14)
    k.mtm(A.T.copy(), B, out)
    np.testing.assert_allclose(out, A @ B, rtol=1e-14)
    k.mmt(A, B.T.copy(), out)
    np.testing.assert_allclose(out, A @ B, rtol=1e-14)
