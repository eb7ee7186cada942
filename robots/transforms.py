"""Rigid transforms and the Lie groups SO(3) / SE(3): the one home for rotations, 4x4
transforms, their exp and log maps, Jacobians and perturbations.

Everything is batched: a leading shape (..., ) is carried through. Conversions lean on
scipy's Rotation (``rotvec_to_matrix``, ``matrix_to_rotvec``: exact everywhere, also near
pi); ``so3_exp`` / ``so3_log`` are the same maps in plain numpy for hot loops, where a
scipy call costs ~0.1 ms; the elementary DH factors are built by hand too.

Perturbation convention (one for the whole product): on the right, in the body (child)
frame.

    R (+) d  = R Exp(d)                          d (3,) rad
    T (+) xi = T [Exp(w), v; 0, 1]               xi = (w, v): rotation first, both in T's frame
    T_a (-) T_b = xi with T_a = T_b (+) xi       (``boxplus``, ``boxminus``)

so that Exp(phi + d) ~ Exp(phi) Exp(Jr(phi) d) with the right Jacobian Jr
(``so3_right_jacobian``), Log(Exp(phi) Exp(d)) ~ phi + Jr(phi)^-1 d, and the left Jacobian
Jl(phi) = Jr(-phi) = int_0^1 Exp(s phi) ds. A covariance of a pose is a covariance of xi.
Modules that state residuals in another chart say so where they do and convert at their
edge (the camera fusion's pose residual is [position, rotation vector] in the parent frame,
its covariances from this module's by ``parent_frame_covariance``; the VIO's and the IMU
residual's states order (p, v, theta, ...) with theta a right perturbation as here).
"""
from __future__ import annotations

from math import factorial

import numpy as np
from scipy.spatial.transform import Rotation


def rpy_to_matrix(rpy: np.ndarray) -> np.ndarray:
    """URDF roll-pitch-yaw (fixed axes x, y, z) to rotation matrix: R = Rz(y) Ry(p) Rx(r)."""
    rpy = np.asarray(rpy, dtype=float)
    return Rotation.from_euler("xyz", rpy.reshape(-1, 3)).as_matrix().reshape(rpy.shape[:-1] + (3, 3))


def matrix_to_rpy(R: np.ndarray) -> np.ndarray:
    R = np.asarray(R, dtype=float)
    return Rotation.from_matrix(R.reshape(-1, 3, 3)).as_euler("xyz").reshape(R.shape[:-2] + (3,))


def matrix_to_quaternion_wxyz(R: np.ndarray) -> np.ndarray:
    """Rotation matrices to unit quaternions (w, x, y, z) with w >= 0."""
    R = np.asarray(R, dtype=float)
    xyzw = Rotation.from_matrix(R.reshape(-1, 3, 3)).as_quat()
    wxyz = np.concatenate([xyzw[:, 3:], xyzw[:, :3]], axis=1)
    wxyz *= np.where(wxyz[:, :1] < 0, -1.0, 1.0)
    return wxyz.reshape(R.shape[:-2] + (4,))


def quaternion_wxyz_to_matrix(q: np.ndarray) -> np.ndarray:
    q = np.asarray(q, dtype=float)
    flat = q.reshape(-1, 4)
    return Rotation.from_quat(np.concatenate([flat[:, 1:], flat[:, :1]], axis=1)).as_matrix().reshape(q.shape[:-1] + (3, 3))


def rotvec_to_matrix(v: np.ndarray) -> np.ndarray:
    """Rotation matrices (..., 3, 3) of rotation vectors (..., 3) (``so3_exp``: plain numpy)."""
    return so3_exp(v)


def matrix_to_rotvec(R: np.ndarray) -> np.ndarray:
    """Rotation vectors (..., 3) of rotation matrices (..., 3, 3) (``so3_log``: plain numpy,
    scipy near pi)."""
    return so3_log(R)


def _scipy_log(R: np.ndarray) -> np.ndarray:
    return Rotation.from_matrix(R.reshape(-1, 3, 3)).as_rotvec().reshape(R.shape[:-2] + (3,))


def make_transform(R: np.ndarray, p: np.ndarray) -> np.ndarray:
    R = np.asarray(R, dtype=float)
    p = np.asarray(p, dtype=float)
    T = np.zeros(np.broadcast_shapes(R.shape[:-2], p.shape[:-1]) + (4, 4))
    T[..., :3, :3] = R
    T[..., :3, 3] = p
    T[..., 3, 3] = 1.0
    return T


def xyz_rpy_to_transform(xyz, rpy) -> np.ndarray:
    return make_transform(rpy_to_matrix(np.asarray(rpy, dtype=float)), np.asarray(xyz, dtype=float))


def transform_to_xyz_rpy(T: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    T = np.asarray(T, dtype=float)
    return T[..., :3, 3].copy(), matrix_to_rpy(T[..., :3, :3])


def invert_transform(T: np.ndarray) -> np.ndarray:
    T = np.asarray(T, dtype=float)
    Rt = np.swapaxes(T[..., :3, :3], -1, -2)
    return make_transform(Rt, -np.einsum("...ij,...j->...i", Rt, T[..., :3, 3]))


def cross3(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """a x b of 3-vectors (..., 3), broadcast (np.cross without its per-call overhead)."""
    a, b = np.asarray(a, dtype=float), np.asarray(b, dtype=float)
    a0, a1, a2 = a[..., 0], a[..., 1], a[..., 2]
    b0, b1, b2 = b[..., 0], b[..., 1], b[..., 2]
    out = np.empty(np.broadcast_shapes(a.shape, b.shape))
    out[..., 0] = a1 * b2 - a2 * b1
    out[..., 1] = a2 * b0 - a0 * b2
    out[..., 2] = a0 * b1 - a1 * b0
    return out


def skew(v: np.ndarray) -> np.ndarray:
    v = np.asarray(v, dtype=float)
    S = np.zeros(v.shape[:-1] + (3, 3))
    S[..., 0, 1], S[..., 0, 2] = -v[..., 2], v[..., 1]
    S[..., 1, 0], S[..., 1, 2] = v[..., 2], -v[..., 0]
    S[..., 2, 0], S[..., 2, 1] = -v[..., 1], v[..., 0]
    return S


def rot_x(angle: np.ndarray) -> np.ndarray:
    c, s = np.cos(angle), np.sin(angle)
    T = _identity_like(angle)
    T[..., 1, 1], T[..., 1, 2], T[..., 2, 1], T[..., 2, 2] = c, -s, s, c
    return T


def rot_y(angle: np.ndarray) -> np.ndarray:
    c, s = np.cos(angle), np.sin(angle)
    T = _identity_like(angle)
    T[..., 0, 0], T[..., 0, 2], T[..., 2, 0], T[..., 2, 2] = c, s, -s, c
    return T


def rot_z(angle: np.ndarray) -> np.ndarray:
    c, s = np.cos(angle), np.sin(angle)
    T = _identity_like(angle)
    T[..., 0, 0], T[..., 0, 1], T[..., 1, 0], T[..., 1, 1] = c, -s, s, c
    return T


def trans(x=0.0, y=0.0, z=0.0) -> np.ndarray:
    shape = np.broadcast_shapes(np.shape(x), np.shape(y), np.shape(z))
    T = np.broadcast_to(np.eye(4), shape + (4, 4)).copy()
    T[..., 0, 3], T[..., 1, 3], T[..., 2, 3] = x, y, z
    return T


def _identity_like(angle) -> np.ndarray:
    return np.broadcast_to(np.eye(4), np.shape(angle) + (4, 4)).copy()


def rotation_error(R_a: np.ndarray, R_b: np.ndarray) -> np.ndarray:
    """Rotation vector of R_a R_b^T: the small-angle orientation error, expressed in the world."""
    return matrix_to_rotvec(np.asarray(R_a) @ np.swapaxes(np.asarray(R_b), -1, -2))


def fit_rigid_transform(source: np.ndarray, target: np.ndarray, weights: np.ndarray | None = None,
                        with_scale: bool = False) -> tuple[np.ndarray, float]:
    """Least-squares rigid (or, with_scale, similarity) transform of source points onto target points.

    Minimises sum_k w_k |target_k - (s R source_k + t)|^2 over R in SO(3), t and (with_scale)
    s: weighted Kabsch for R (scipy's Rotation.align_vectors on the weighted centred points)
    and Umeyama's least-squares scale s = sum w (y_c . R x_c) / sum w |x_c|^2 (Sim3).
    source, target: (N, 3); weights: (N,) or None (all equal). Returns T = [R t; 0 1] (4, 4)
    and s (1.0 without with_scale): a source point maps to ``s * R @ x + t``, so for a rigid
    fit ``T`` alone maps source onto target.
    """
    x = np.asarray(source, dtype=float)
    y = np.asarray(target, dtype=float)
    if x.ndim != 2 or x.shape[1] != 3 or x.shape != y.shape:
        raise ValueError(f"fit_rigid_transform: source and target must both be (N, 3), got {x.shape} and {y.shape}")
    w = None
    if weights is not None:
        w = np.asarray(weights, dtype=float)
        if w.shape != (x.shape[0],) or np.any(w < 0) or not np.any(w > 0):
            raise ValueError(f"fit_rigid_transform: weights must be ({x.shape[0]},), non-negative, not all zero")
    mx = np.average(x, axis=0, weights=w)
    my = np.average(y, axis=0, weights=w)
    xc, yc = x - mx, y - my
    R = Rotation.align_vectors(yc, xc, weights=w)[0].as_matrix()
    if not with_scale:
        return make_transform(R, my - R @ mx), 1.0
    ww = np.ones(x.shape[0]) if w is None else w
    spread = float(np.sum(ww * np.einsum("ij,ij->i", xc, xc)))
    if spread <= 0.0:
        raise ValueError("fit_rigid_transform: the source points coincide, no scale")
    scale = float(np.sum(ww * np.einsum("ij,ij->i", yc, xc @ R.T)) / spread)
    return make_transform(R, my - scale * R @ mx), scale


# ------------------------------------------------------------------------------------
# SO(3) in plain numpy (batched; scipy's Rotation costs ~0.1 ms a call in this hot loop)


def so3_exp(phi: np.ndarray) -> np.ndarray:
    """Exp of rotation vectors (..., 3) -> (..., 3, 3) (Rodrigues, series near 0)."""
    phi = np.asarray(phi, dtype=float)
    x, y, z = phi[..., 0], phi[..., 1], phi[..., 2]
    th2 = x * x + y * y + z * z
    small = th2 < 1e-8
    ths = np.sqrt(np.where(small, 1.0, th2))
    a = np.where(small, 1.0 - th2 / 6.0, np.sin(ths) / ths)
    b = np.where(small, 0.5 - th2 / 24.0, (1.0 - np.cos(ths)) / (ths * ths))
    # I + a K + b K^2 with K^2 = phi phi^T - th^2 I, entry by entry (no batched 3 x 3 products)
    c = 1.0 - b * th2
    bx, by, bz = b * x, b * y, b * z
    ax, ay, az = a * x, a * y, a * z
    R = np.empty(phi.shape[:-1] + (3, 3))
    R[..., 0, 0] = c + bx * x
    R[..., 1, 1] = c + by * y
    R[..., 2, 2] = c + bz * z
    R[..., 0, 1] = bx * y - az
    R[..., 1, 0] = bx * y + az
    R[..., 0, 2] = bx * z + ay
    R[..., 2, 0] = bx * z - ay
    R[..., 1, 2] = by * z - ax
    R[..., 2, 1] = by * z + ax
    return R


def so3_log(R: np.ndarray) -> np.ndarray:
    """Log of rotations (..., 3, 3) -> (..., 3); near pi through scipy."""
    R = np.asarray(R, dtype=float)
    w = vee(R)
    c = np.clip(0.5 * (np.trace(R, axis1=-2, axis2=-1) - 1.0), -1.0, 1.0)
    s = np.linalg.norm(w, axis=-1)
    th = np.arctan2(s, c)
    small = s < 1e-6
    f = np.where(small, 1.0 + th * th / 6.0, th / np.where(small, 1.0, s))
    out = w * f[..., None]
    # scipy near pi, and for matrices that are not quite rotations (averages, accumulated
    # products): scipy projects them onto SO(3) first, the closed form would not
    drift = np.abs(np.einsum("...ij,...kj->...ik", R, R) - np.eye(3)).max(axis=(-2, -1))
    far = (c < -0.9) | (drift > 1e-9)
    if np.any(far):
        out[far] = _scipy_log(R[far])
    return out


def vee(M: np.ndarray) -> np.ndarray:
    """The axial vector (..., 3) of the skew part (M - M^T) / 2 of matrices (..., 3, 3): skew(vee(S)) = S."""
    w = np.empty(M.shape[:-2] + (3,))
    w[..., 0] = 0.5 * (M[..., 2, 1] - M[..., 1, 2])
    w[..., 1] = 0.5 * (M[..., 0, 2] - M[..., 2, 0])
    w[..., 2] = 0.5 * (M[..., 1, 0] - M[..., 0, 1])
    return w


def so3_log_small(R: np.ndarray) -> np.ndarray:
    """Log of rotations within ~10 degrees of the identity (..., 3, 3) -> (..., 3): the skew
    part w = sin(theta) axis and theta = asin |w| by its series (error < 1e-9 below 10 deg)."""
    w = vee(R)
    s2 = np.sum(w * w, axis=-1)[..., None]
    return w * (1.0 + s2 * (1.0 / 6.0 + s2 * (3.0 / 40.0 + s2 * (5.0 / 112.0 + s2 * 35.0 / 1152.0))))


# ------------------------------------------------------------------------------------
# SO(3) Jacobians: series coefficients, right and left Jacobians, the inverse right Jacobian

_SERIES_TERMS = 9          # terms of the Taylor series, enough to 1e-16 below _SERIES_BELOW
_SERIES_BELOW = 1.0        # use the series for |phi| below this (radians)


_NAMES = ("c1", "c2", "c3", "c4", "d2", "d3", "d4")


def _series_table() -> np.ndarray:
    """Taylor coefficients in theta^2, shape (_SERIES_TERMS, 7), of the columns _NAMES:
    c_n = sum_k (-1)^k theta^2k / (2k+n)!  and  d_n = c_n'(theta) / theta."""
    table = np.zeros((_SERIES_TERMS, len(_NAMES)))
    for col, name in enumerate(_NAMES):
        n = int(name[1])
        for k in range(_SERIES_TERMS + 1):
            if name[0] == "c" and k < _SERIES_TERMS:
                table[k, col] = (-1) ** k / factorial(2 * k + n)
            elif name[0] == "d" and 1 <= k:
                table[k - 1, col] = (-1) ** k * 2 * k / factorial(2 * k + n)
    return table


_SERIES = _series_table()


def so3_series_coefficients(theta: np.ndarray) -> dict[str, np.ndarray]:
    """c_n = sum_k (-1)^k theta^2k / (2k+n)!, n = 1..4, and d_n = c_n'(theta)/theta.

    c1 = sin t / t, c2 = (1 - cos t)/t^2, c3 = (t - sin t)/t^3, c4 = (t^2/2 - 1 + cos t)/t^4:
    closed forms above _SERIES_BELOW, Taylor series (no cancellation) below.
    """
    theta = np.asarray(theta, dtype=float)
    small = theta < _SERIES_BELOW
    powers = (theta**2)[..., None] ** np.arange(_SERIES_TERMS)
    series = powers @ _SERIES                              # (..., 7)
    out = {name: series[..., col] for col, name in enumerate(_NAMES)}
    if np.all(small):
        return out
    t = np.where(small, 1.0, theta)          # keep the closed forms finite where unused
    s, c = np.sin(t), np.cos(t)
    closed = {
        "c1": s / t,
        "c2": (1 - c) / t**2,
        "c3": (t - s) / t**3,
        "c4": (t**2 / 2 - 1 + c) / t**4,
        "d2": (t * s + 2 * c - 2) / t**4,
        "d3": (3 * s - 2 * t - t * c) / t**5,
        "d4": (4 - 4 * c - t**2 - t * s) / t**6,
    }
    return {name: np.where(small, out[name], closed[name]) for name in _NAMES}


def so3_right_jacobian(phi: np.ndarray) -> np.ndarray:
    """Right Jacobian of SO(3): Exp(phi + d) ~ Exp(phi) Exp(Jr(phi) d). Batched (..., 3)."""
    phi = np.asarray(phi, dtype=float)
    k = so3_series_coefficients(np.linalg.norm(phi, axis=-1))
    K = skew(phi)
    return np.eye(3) - k["c2"][..., None, None] * K + k["c3"][..., None, None] * (K @ K)


def so3_right_jacobian_inv(phi: np.ndarray) -> np.ndarray:
    """Inverse right Jacobian: Log(Exp(phi) Exp(d)) ~ phi + Jr^-1(phi) d  (|phi| < pi)."""
    phi = np.asarray(phi, dtype=float)
    theta = np.linalg.norm(phi, axis=-1)
    small = theta < 0.2
    t = np.where(small, 1.0, theta)
    closed = 1 / t**2 - (1 + np.cos(t)) / (2 * t * np.sin(t))
    th2 = theta**2
    series = 1 / 12 + th2 * (1 / 720 + th2 * (1 / 30240 + th2 * (1 / 1209600 + th2 / 47900160)))
    e = np.where(small, series, closed)
    K = skew(phi)
    return np.eye(3) + 0.5 * K + e[..., None, None] * (K @ K)


def so3_left_jacobian(phi: np.ndarray) -> np.ndarray:
    """Left Jacobian J_l(phi) = int_0^1 Exp(s phi) ds = Jr(-phi) (Gamma1 of the step)."""
    return so3_right_jacobian(-np.asarray(phi, dtype=float))


# ------------------------------------------------------------------------------------
# pose perturbations (the convention of the module docstring) and the mean pose


def boxplus(T: np.ndarray, xi: np.ndarray) -> np.ndarray:
    """T (+) xi = T [Exp(w), v] (batched over leading axes of both)."""
    xi = np.asarray(xi, dtype=float)
    return np.asarray(T, dtype=float) @ make_transform(rotvec_to_matrix(xi[..., :3]), xi[..., 3:])


def boxminus(T_a: np.ndarray, T_b: np.ndarray) -> np.ndarray:
    """xi with T_a = T_b (+) xi: (log(R_b^T R_a), R_b^T (t_a - t_b)), (..., 6)."""
    T_a, T_b = np.asarray(T_a, dtype=float), np.asarray(T_b, dtype=float)
    Rbt = np.swapaxes(T_b[..., :3, :3], -1, -2)
    w = matrix_to_rotvec(Rbt @ T_a[..., :3, :3])
    v = np.einsum("...ij,...j->...i", Rbt, T_a[..., :3, 3] - T_b[..., :3, 3])
    return np.concatenate([w, v], axis=-1)


def conjugation_jacobian(X: np.ndarray) -> np.ndarray:
    """M (6, 6) with X^-1 [Exp(w), v] X = [Exp(w'), v'] and (w', v') = M (w, v) to first
    order: how a perturbation of A maps onto A X (the flange pose's error on the camera's)."""
    R, t = X[:3, :3], X[:3, 3]
    M = np.zeros((6, 6))
    M[:3, :3] = R.T
    M[3:, :3] = -R.T @ skew(t)
    M[3:, 3:] = R.T
    return M


def parent_frame_covariance(T: np.ndarray, cov_xi: np.ndarray) -> np.ndarray:
    """The covariance (..., 6, 6) of a pose T's [position, rotation vector] perturbation in its
    parent frame (p <- p + dp, R <- Exp(dtheta) R: the camera fusion's pose residual) from the
    covariance of xi = (w, v) of this module's convention: dp = R v, dtheta = R w."""
    R = np.asarray(T, dtype=float)[..., :3, :3]
    B = np.zeros(R.shape[:-2] + (6, 6))
    B[..., :3, 3:] = R
    B[..., 3:, :3] = R
    return B @ cov_xi @ np.swapaxes(B, -1, -2)


def mean_pose(T: np.ndarray) -> np.ndarray:
    """Mean of poses (N, 4, 4): mean translation, chordal-mean rotation (SVD projection)."""
    T = np.asarray(T, dtype=float)
    U, _, Vt = np.linalg.svd(T[:, :3, :3].sum(axis=0))
    D = np.diag([1.0, 1.0, np.sign(np.linalg.det(U @ Vt))])
    return make_transform(U @ D @ Vt, T[:, :3, 3].mean(axis=0))
