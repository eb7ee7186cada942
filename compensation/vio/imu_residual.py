"""The IMU preintegration residual r_B of the seed paper's equation 3, with analytic Jacobians.

States (the paper's equation 1, world frame, z up): x = (p, v, R, b_a, b_g), R the
body-to-world rotation. Perturbations, in this order (15-vector, ``STATE_DIM``):

    [d_p (3), d_v (3), d_theta (3), d_ba (3), d_bg (3)]
    p <- p + d_p,  v <- v + d_v,  R <- R Exp(d_theta),  b_a <- b_a + d_ba,  b_g <- b_g + d_bg

(``ImuState.retract``). The residual, in the same block order, with g = (0, 0, -9.81)
pointing down (the paper's +1/2 g dt^2 is VINS-Mono's upward g; the signs below are the
same physics), dt = t_j - t_i and the preintegrated deltas corrected to the biases of x_i
(first order, ``Preintegrated.corrected``):

    r_p  = R_i^T (p_j - p_i - v_i dt - 1/2 g dt^2) - dp_c
    r_v  = R_i^T (v_j - v_i - g dt) - dv_c
    r_th = Log(dR_c^T R_i^T R_j)
    r_ba = b_a,j - b_a,i
    r_bg = b_g,j - b_g,i

Its covariance is blockdiag(preintegration covariance [p, v, theta], accelerometer
random walk^2 dt I, gyro random walk^2 dt I); the information is its inverse, and
``whitened`` returns L^T r and L^T J with L L^T = information (L lower Cholesky), so that
||L^T r||^2 is the paper's ||r_B||^2 in the metric P^-1.

Every function takes single states or batches (leading dimensions broadcast against a
batched ``Preintegrated``).
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from compensation.vio.preintegration import Preintegrated
from robots.transforms import matrix_to_rotvec, rotvec_to_matrix, skew, so3_right_jacobian, so3_right_jacobian_inv

GRAVITY = np.array([0.0, 0.0, -9.81])
STATE_DIM = 15
# blocks of the state perturbation and of the residual
P, V, THETA, BA, BG = (slice(3 * k, 3 * k + 3) for k in range(5))


@dataclass(frozen=True)
class ImuState:
    """x = (p, v, R, b_a, b_g); arrays (..., 3) and R (..., 3, 3), world frame."""

    p: np.ndarray
    v: np.ndarray
    R: np.ndarray
    ba: np.ndarray
    bg: np.ndarray

    def retract(self, dx) -> "ImuState":
        """x boxplus dx, dx (..., 15) = [d_p, d_v, d_theta, d_ba, d_bg] (right perturbation)."""
        dx = np.asarray(dx, dtype=float)
        return ImuState(self.p + dx[..., P], self.v + dx[..., V],
                        self.R @ rotvec_to_matrix(dx[..., THETA]),
                        self.ba + dx[..., BA], self.bg + dx[..., BG])


def _mv(M, x):
    return np.einsum("...ij,...j->...i", M, x)


def _T(M):
    return np.swapaxes(M, -1, -2)


def _parts(pre: Preintegrated, xi: ImuState, xj: ImuState, gravity):
    """The residual and what its Jacobians reuse: R_i^T, R_i^T [dp_w, dv_w] (..., 2, 3), Xr, dt."""
    g = np.asarray(gravity, dtype=float)
    dt = np.asarray(pre.dt, dtype=float)[..., None]
    dR, dv, dp = pre.corrected(xi.bg, xi.ba)
    Rit = _T(xi.R)
    dp_w = xj.p - xi.p - xi.v * dt - 0.5 * g * dt**2
    dv_w = xj.v - xi.v - g * dt
    Rd = _mv(Rit[..., None, :, :], np.stack([dp_w, dv_w], axis=-2))     # both rotated in one product
    Xr = _T(dR) @ Rit @ xj.R
    r = np.concatenate([Rd[..., 0, :] - dp, Rd[..., 1, :] - dv, matrix_to_rotvec(Xr),
                        xj.ba - xi.ba, xj.bg - xi.bg], axis=-1)
    return r, Rit, Rd, Xr, dt


def imu_residual(pre: Preintegrated, xi: ImuState, xj: ImuState, gravity=GRAVITY) -> np.ndarray:
    """r_B (..., 15) of the paper's equation 3, blocks [p, v, theta, b_a, b_g]."""
    return _parts(pre, xi, xj, gravity)[0]


def imu_residual_jacobians(pre: Preintegrated, xi: ImuState, xj: ImuState, gravity=GRAVITY):
    """(r, J_i, J_j): the residual and its analytic Jacobians (..., 15, 15) with respect to
    the perturbations [d_p, d_v, d_theta, d_ba, d_bg] of x_i and of x_j."""
    r, Rit, Rd, Xr, dt = _parts(pre, xi, xj, gravity)
    shape = r.shape[:-1]
    I6 = np.eye(6)
    dtm = dt[..., None]
    Ji = np.zeros(shape + (15, 15))
    Jj = np.zeros(shape + (15, 15))
    Jr_inv = so3_right_jacobian_inv(r[..., THETA])
    dbg = xi.bg - pre.bg
    J_R_bg = pre.J_R_bg
    nRit = -Rit
    S = skew(Rd)                                   # [R_i^T dp_w]x, [R_i^T dv_w]x
    # position and velocity blocks
    Ji[..., P, P] = nRit
    Ji[..., P, V] = nRit * dtm
    Ji[..., P, THETA] = S[..., 0, :, :]
    Ji[..., V, V] = nRit
    Ji[..., V, THETA] = S[..., 1, :, :]
    Ji[..., 0:6, 9:15] = -pre.bias_jacobian[..., 0:6, :]    # [p, v] rows x [b_a, b_g]: -J_p_ba ... -J_v_bg
    Jj[..., P, P] = Rit
    Jj[..., V, V] = Rit
    # rotation block: r = Log(dR_c^T R_i^T R_j)
    Ji[..., THETA, THETA] = -Jr_inv @ _T(xj.R) @ xi.R
    Ji[..., THETA, BG] = -Jr_inv @ _T(Xr) @ so3_right_jacobian(_mv(J_R_bg, dbg)) @ J_R_bg
    Jj[..., THETA, THETA] = Jr_inv
    # bias random walks
    Ji[..., 9:15, 9:15] = -I6
    Jj[..., 9:15, 9:15] = I6
    return r, Ji, Jj


def imu_covariance(pre: Preintegrated) -> np.ndarray:
    """Covariance (..., 15, 15) of r_B: preintegration [p, v, theta] and bias random walk."""
    walk = pre.noise.bias_walk_variances(pre.dt)
    if np.any(walk <= 0):
        raise ValueError("the bias random walks must be positive to weight the bias terms")
    cov = np.zeros(np.shape(pre.dt) + (15, 15))
    cov[..., :9, :9] = pre.cov
    idx = np.arange(9, 15)
    cov[..., idx, idx] = walk
    return cov


def imu_information(pre: Preintegrated) -> np.ndarray:
    """Information matrix (..., 15, 15): the inverse of ``imu_covariance``."""
    info = np.linalg.inv(imu_covariance(pre))
    return 0.5 * (info + _T(info))


def imu_sqrt_information(pre: Preintegrated) -> np.ndarray:
    """L^T (..., 15, 15), L the lower Cholesky factor of the information (L L^T = info)."""
    return _T(np.linalg.cholesky(imu_information(pre)))


def whitened(pre: Preintegrated, xi: ImuState, xj: ImuState, gravity=GRAVITY, sqrt_info=None):
    """(L^T r, L^T J_i, L^T J_j); pass ``sqrt_info`` (``imu_sqrt_information``) to reuse it."""
    r, Ji, Jj = imu_residual_jacobians(pre, xi, xj, gravity)
    Lt = imu_sqrt_information(pre) if sqrt_info is None else np.asarray(sqrt_info)
    return _mv(Lt, r), Lt @ Ji, Lt @ Jj
