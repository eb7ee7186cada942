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
from compensation.vio import kernels
from compensation.vio.kernels import as_rows
from robots.transforms import matrix_to_rotvec, rotvec_to_matrix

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


def residual_rows(rows: tuple, k: np.ndarray, states: tuple, i: np.ndarray, j: np.ndarray, gravity,
                  with_jacobians: bool):
    """(r (m, 15), J_i, J_j (m, 15, 15), zeros without with_jacobians) of m intervals by
    ``kernels.imu_residual_jacobians``: interval a is row k[a] of the preintegration rows
    (dR, dv, dp, dt, bias_jacobian, bg, ba), between the states i[a] and j[a] of one table
    (p, v, R, ba, bg); arrays of rows, float64 and C-contiguous (``kernels.as_rows``).
    r_theta = Log(X_r) is robots.transforms.so3_log's closed form; where that function goes
    to scipy instead (near pi, or X_r not quite a rotation) the kernel runs again with
    so3_log's answer."""
    m = len(k)
    theta, use = np.zeros((m, 3)), np.zeros(m, bool)
    g = np.array(gravity, dtype=float).reshape(3)
    r, Ji, Jj, Xr, far = kernels.imu_residual_jacobians(*rows, k, *states, i, j, g, theta, use, with_jacobians)
    if far.any():
        theta[far], use[far] = matrix_to_rotvec(Xr[far]), True
        r, Ji, Jj, _, _ = kernels.imu_residual_jacobians(*rows, k, *states, i, j, g, theta, use, with_jacobians)
    return r, Ji, Jj


def _evaluate(pre: Preintegrated, xi: ImuState, xj: ImuState, gravity, with_jacobians: bool):
    """``residual_rows`` over the broadcast leading shape of pre, xi and xj."""
    shape = np.broadcast_shapes(np.shape(pre.dt), np.shape(xi.p)[:-1], np.shape(xj.p)[:-1])

    def rows(x, *tail):
        return as_rows(np.broadcast_to(x, shape + tail), *tail)
    pre_rows = (rows(pre.dR, 3, 3), rows(pre.dv, 3), rows(pre.dp, 3), rows(pre.dt), rows(pre.bias_jacobian, 9, 6),
                rows(pre.bg, 3), rows(pre.ba, 3))
    states = tuple(np.concatenate([rows(getattr(xi, f), *t), rows(getattr(xj, f), *t)])
                   for f, t in (("p", (3,)), ("v", (3,)), ("R", (3, 3)), ("ba", (3,)), ("bg", (3,))))
    n = len(pre_rows[0])
    k = np.arange(n)
    r, Ji, Jj = residual_rows(pre_rows, k, states, k, k + n, gravity, with_jacobians)
    r = r.reshape(shape + (15,))
    if not with_jacobians:
        return r, None, None
    return r, Ji.reshape(shape + (15, 15)), Jj.reshape(shape + (15, 15))


def imu_residual(pre: Preintegrated, xi: ImuState, xj: ImuState, gravity=GRAVITY) -> np.ndarray:
    """r_B (..., 15) of the paper's equation 3, blocks [p, v, theta, b_a, b_g]."""
    return _evaluate(pre, xi, xj, gravity, False)[0]


def imu_residual_jacobians(pre: Preintegrated, xi: ImuState, xj: ImuState, gravity=GRAVITY):
    """(r, J_i, J_j): the residual and its analytic Jacobians (..., 15, 15) with respect to
    the perturbations [d_p, d_v, d_theta, d_ba, d_bg] of x_i and of x_j (compiled:
    ``kernels.imu_residual_jacobians``). With dp_w = p_j - p_i - v_i dt - 1/2 g dt^2,
    dv_w = v_j - v_i - g dt, X_r = dR_c^T R_i^T R_j, Jr^-1 = Jr^-1(r_theta):

        J_i[p] = [-R_i^T, -R_i^T dt, [R_i^T dp_w]x, -J_p_ba, -J_p_bg]
        J_i[v] = [0, -R_i^T, [R_i^T dv_w]x, -J_v_ba, -J_v_bg]
        J_i[theta] = [0, 0, -Jr^-1 R_j^T R_i, 0, -Jr^-1 X_r^T Jr(J_R_bg db_g) J_R_bg]
        J_j[p, p] = J_j[v, v] = R_i^T,  J_j[theta, theta] = Jr^-1
        J_i[b, b] = -I, J_j[b, b] = I   (the bias random walks)
    """
    return _evaluate(pre, xi, xj, gravity, True)


def _bias_walk_variances(pre: Preintegrated) -> np.ndarray:
    """The bias random walks' variances (..., 6) over each interval; refused unless positive."""
    walk = pre.noise.bias_walk_variances(pre.dt)
    if np.any(walk <= 0):
        raise ValueError("the bias random walks must be positive to weight the bias terms")
    return walk


def imu_covariance(pre: Preintegrated) -> np.ndarray:
    """Covariance (..., 15, 15) of r_B: preintegration [p, v, theta] and bias random walk."""
    walk = _bias_walk_variances(pre)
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
    """L^T (..., 15, 15), L the lower Cholesky factor of the information (L L^T = info).
    The covariance (``imu_covariance``) is block diagonal, the preintegration's 9 x 9 and the
    bias walks' diagonal: so are the information and L, factored per block."""
    walk = _bias_walk_variances(pre)
    info = np.linalg.inv(pre.cov)
    Lt = np.zeros(np.shape(pre.dt) + (15, 15))
    Lt[..., :9, :9] = _T(np.linalg.cholesky(0.5 * (info + _T(info))))
    idx = np.arange(9, 15)
    Lt[..., idx, idx] = np.sqrt(1.0 / walk)
    return Lt


def whitened(pre: Preintegrated, xi: ImuState, xj: ImuState, gravity=GRAVITY, sqrt_info=None):
    """(L^T r, L^T J_i, L^T J_j); pass ``sqrt_info`` (``imu_sqrt_information``) to reuse it."""
    r, Ji, Jj = imu_residual_jacobians(pre, xi, xj, gravity)
    Lt = imu_sqrt_information(pre) if sqrt_info is None else np.asarray(sqrt_info)
    return _mv(Lt, r), Lt @ Ji, Lt @ Jj
