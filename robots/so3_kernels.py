"""The robot's rotation math compiled (numba), for compiled inner loops: SO(3) on 3-vectors
and 3 x 3 matrices, the same formulas as ``robots.transforms`` (the batched numpy
reference):

- ``exp_so3`` (``so3_exp``), ``log_so3`` (``so3_log``'s closed form; it flags the matrices
  that function hands to scipy instead, near pi or not quite a rotation, for the caller to
  redo), ``rotvec_of`` (the rotation vector at any angle, by a quaternion as scipy's
  ``Rotation.from_matrix(...).as_rotvec()``: the fallback near a half turn),
  ``log_so3_small`` (``so3_log_small``), ``hat`` (the skew matrix);
- ``series`` (``so3_series_coefficients``, from the same Taylor table ``_SERIES``),
  ``right_jacobian`` and ``right_jacobian_inv`` (``so3_right_jacobian`` and its inverse);
- ``mm``, ``mtm``, ``mmt``: the small dense products A B, A^T B, A B^T they and their
  callers use (into a given output, distinct from the inputs).

Each takes and fills float64 arrays (no allocation of its result). Compiled with
``numba.njit(cache=True)``: no ``parallel``, no ``fastmath`` (the same operations in the
same order as the numpy reference). Used by the VIO's kernels (``compensation.vio.kernels``,
``compensation.vio.window_kernels``) and the robot's row kernels (``robots.kernels``).
"""
from __future__ import annotations

import math

import numba
import numpy as np

from robots.transforms import _SERIES, _SERIES_BELOW


@numba.njit(cache=True)
def exp_so3(x, y, z, R):
    """R = Exp([x, y, z]) (robots.transforms.so3_exp)."""
    th2 = x * x + y * y + z * z
    if th2 < 1e-8:
        a = 1.0 - th2 / 6.0
        b = 0.5 - th2 / 24.0
    else:
        ths = np.sqrt(th2)
        a = np.sin(ths) / ths
        b = (1.0 - np.cos(ths)) / (ths * ths)
    c = 1.0 - b * th2
    bx, by, bz = b * x, b * y, b * z
    ax, ay, az = a * x, a * y, a * z
    R[0, 0] = c + bx * x
    R[1, 1] = c + by * y
    R[2, 2] = c + bz * z
    R[0, 1] = bx * y - az
    R[1, 0] = bx * y + az
    R[0, 2] = bx * z + ay
    R[2, 0] = bx * z - ay
    R[1, 2] = by * z - ax
    R[2, 1] = by * z + ax


@numba.njit(cache=True)
def log_so3_small(R):
    """Log(R) within ~10 degrees of the identity (robots.transforms.so3_log_small), as 3 floats."""
    w0 = 0.5 * (R[2, 1] - R[1, 2])
    w1 = 0.5 * (R[0, 2] - R[2, 0])
    w2 = 0.5 * (R[1, 0] - R[0, 1])
    s2 = w0 * w0 + w1 * w1 + w2 * w2
    f = 1.0 + s2 * (1.0 / 6.0 + s2 * (3.0 / 40.0 + s2 * (5.0 / 112.0 + s2 * 35.0 / 1152.0)))
    return w0 * f, w1 * f, w2 * f


@numba.njit(cache=True)
def log_so3(R, out):
    """out = Log(R) by robots.transforms.so3_log's closed form; returns True where that
    function hands the matrix to scipy instead (near pi, or not quite a rotation)."""
    w0 = 0.5 * (R[2, 1] - R[1, 2])
    w1 = 0.5 * (R[0, 2] - R[2, 0])
    w2 = 0.5 * (R[1, 0] - R[0, 1])
    c = 0.5 * ((R[0, 0] + R[1, 1] + R[2, 2]) - 1.0)
    c = min(max(c, -1.0), 1.0)
    s = np.sqrt(w0 * w0 + w1 * w1 + w2 * w2)
    th = np.arctan2(s, c)
    f = 1.0 + th * th / 6.0 if s < 1e-6 else th / s
    out[0] = w0 * f
    out[1] = w1 * f
    out[2] = w2 * f
    drift = 0.0
    for i in range(3):
        for k in range(3):
            e = R[i, 0] * R[k, 0] + R[i, 1] * R[k, 1] + R[i, 2] * R[k, 2] - (1.0 if i == k else 0.0)
            drift = max(drift, abs(e))
    return c < -0.9 or drift > 1e-9


@numba.njit(cache=True)
def rotvec_of(R, out):
    """The rotation vector of a rotation matrix R (3, 3) into out (3,), accurate at any angle
    (a quaternion by the largest of its four squares, as scipy's Rotation.from_matrix, then its
    rotation vector): the residual's fallback near a half turn."""
    tr = R[0, 0] + R[1, 1] + R[2, 2]
    d0, d1, d2 = R[0, 0], R[1, 1], R[2, 2]
    x = y = z = w = 0.0
    if tr >= d0 and tr >= d1 and tr >= d2:
        w = 1.0 + tr
        x = R[2, 1] - R[1, 2]
        y = R[0, 2] - R[2, 0]
        z = R[1, 0] - R[0, 1]
    elif d0 >= d1 and d0 >= d2:
        x = 1.0 + d0 - d1 - d2
        y = R[0, 1] + R[1, 0]
        z = R[0, 2] + R[2, 0]
        w = R[2, 1] - R[1, 2]
    elif d1 >= d2:
        x = R[0, 1] + R[1, 0]
        y = 1.0 + d1 - d0 - d2
        z = R[1, 2] + R[2, 1]
        w = R[0, 2] - R[2, 0]
    else:
        x = R[0, 2] + R[2, 0]
        y = R[1, 2] + R[2, 1]
        z = 1.0 + d2 - d0 - d1
        w = R[1, 0] - R[0, 1]
    norm = math.sqrt(x * x + y * y + z * z + w * w)
    x, y, z, w = x / norm, y / norm, z / norm, w / norm
    if w < 0.0:
        x, y, z, w = -x, -y, -z, -w
    v = math.sqrt(x * x + y * y + z * z)
    angle = 2.0 * math.atan2(v, w)
    if angle <= 1e-3:  # the series of angle / sin(angle / 2), as scipy's as_rotvec
        a2 = angle * angle
        scale = 2.0 + a2 / 12.0 + 7.0 * a2 * a2 / 2880.0
    else:
        scale = angle / math.sin(0.5 * angle)
    out[0] = scale * x
    out[1] = scale * y
    out[2] = scale * z


@numba.njit(cache=True)
def hat(x, y, z, K):
    K[0, 0] = 0.0
    K[0, 1] = -z
    K[0, 2] = y
    K[1, 0] = z
    K[1, 1] = 0.0
    K[1, 2] = -x
    K[2, 0] = -y
    K[2, 1] = x
    K[2, 2] = 0.0


@numba.njit(cache=True)
def mm(A, B, out):
    """out = A @ B (small dense matrices; out distinct from A and B)."""
    n, k = A.shape
    m = B.shape[1]
    for i in range(n):
        for j in range(m):
            s = 0.0
            for q in range(k):
                s += A[i, q] * B[q, j]
            out[i, j] = s


@numba.njit(cache=True)
def mtm(A, B, out):
    """out = A^T @ B."""
    k, n = A.shape
    m = B.shape[1]
    for i in range(n):
        for j in range(m):
            s = 0.0
            for q in range(k):
                s += A[q, i] * B[q, j]
            out[i, j] = s


@numba.njit(cache=True)
def mmt(A, B, out):
    """out = A @ B^T."""
    n, k = A.shape
    m = B.shape[0]
    for i in range(n):
        for j in range(m):
            s = 0.0
            for q in range(k):
                s += A[i, q] * B[j, q]
            out[i, j] = s


@numba.njit(cache=True)
def series(theta, out):
    """out = (c1, c2, c3, c4, d2, d3, d4) of robots.transforms.so3_series_coefficients."""
    if theta < _SERIES_BELOW:
        t2 = theta * theta
        for col in range(7):
            out[col] = 0.0
        for k in range(_SERIES.shape[0]):
            pk = t2 ** float(k)
            for col in range(7):
                out[col] += pk * _SERIES[k, col]
        return
    t = theta
    s, c = np.sin(t), np.cos(t)
    out[0] = s / t
    out[1] = (1 - c) / (t * t)
    out[2] = (t - s) / t ** 3.0
    out[3] = (t * t / 2 - 1 + c) / t ** 4.0
    out[4] = (t * s + 2 * c - 2) / t ** 4.0
    out[5] = (3 * s - 2 * t - t * c) / t ** 5.0
    out[6] = (4 - 4 * c - t * t - t * s) / t ** 6.0


@numba.njit(cache=True)
def right_jacobian(x, y, z, out):
    """out = Jr([x, y, z]) (robots.transforms.so3_right_jacobian)."""
    k = np.empty(7)
    series(np.sqrt(x * x + y * y + z * z), k)
    K = np.empty((3, 3))
    hat(x, y, z, K)
    KK = np.empty((3, 3))
    mm(K, K, KK)
    for i in range(3):
        for j in range(3):
            out[i, j] = (1.0 if i == j else 0.0) - k[1] * K[i, j] + k[2] * KK[i, j]


@numba.njit(cache=True)
def right_jacobian_inv(x, y, z, out):
    """out = Jr^-1([x, y, z]) (robots.transforms.so3_right_jacobian_inv)."""
    th2 = x * x + y * y + z * z
    theta = np.sqrt(th2)
    if theta < 0.2:
        th2 = theta * theta
        e = 1 / 12 + th2 * (1 / 720 + th2 * (1 / 30240 + th2 * (1 / 1209600 + th2 / 47900160)))
    else:
        e = 1 / (theta * theta) - (1 + np.cos(theta)) / (2 * theta * np.sin(theta))
    K = np.empty((3, 3))
    hat(x, y, z, K)
    KK = np.empty((3, 3))
    mm(K, K, KK)
    for i in range(3):
        for j in range(3):
            out[i, j] = (1.0 if i == j else 0.0) + 0.5 * K[i, j] + e * KK[i, j]
