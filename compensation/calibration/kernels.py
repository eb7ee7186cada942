"""The calibration's compiled inner loops (numba): where numpy's cost per call, not its arithmetic, dominates.

Arrays in, arrays out (float64, C-contiguous); no Python objects. Compiled once per machine and cached
(``cache=True``: the cold compile is paid on the first call of a clean checkout, then read from
__pycache__); never ``parallel`` (the compensation table forks worker processes) and never ``fastmath``
(the answers must not change).

- The squared-exponential kernels of the GP residual layer's marginal likelihood
  (compensation.calibration.residual_gp._nll): the kernel matrix over the pairs of distinct rows
  (``se_kernel_pairs``) and the gradient's contractions over the same pairs (``se_gradient_pairs``),
  one pass each instead of a dozen numpy calls with their (n, M) temporaries (the GP tests check the
  likelihood against the full matrix's, written out, and its gradient against central differences);
- the calibration model's Jacobian columns from robots.kinematics' chart Jacobian (``parameter_columns``:
  geometry, compliance, gear, backlash) and the joint deflection of the gear and compliance terms
  (``joint_deflection``), called at every step of every fit (tests/test_calibration_kernels.py checks the
  columns of every layer against central differences of the prediction).

The kinematic chain itself is robots' (robots.kinematics); nothing here walks it.
"""
from __future__ import annotations

import numba
import numpy as np


@numba.njit(cache=True)
def se_kernel_pairs(D2: np.ndarray, inv: np.ndarray, signal2: np.ndarray, additive: bool, K: np.ndarray,
                    E: np.ndarray) -> None:
    """The off-diagonal kernel values of the M pairs (i < j) of N rows, in pair order (i, then j > i).

    D2 (n, M): the pairs' squared differences per joint; inv (n,): 1 / length^2; signal2: the squared
    signal size(s), (1,) for the product ("ard") kernel, (n,) for the additive one. Writes K[i, j] (i < j)
    of K (N, N) (its strict upper triangle: the lower one of its transpose, which LAPACK reads) and E: the
    pairs' kernel values (1, M) for ard, each joint's exp(-d^2 / (2 l^2)) (n, M) for additive (what the
    gradient needs). One joint at a time along the pairs (contiguous), then the pairs into K."""
    N = K.shape[0]
    n, M = D2.shape
    ks = np.zeros(M)
    if additive:
        for c in range(n):
            kc = -0.5 * inv[c]
            for m in range(M):
                E[c, m] = np.exp(kc * D2[c, m])
        for c in range(n):
            s2 = signal2[c]
            for m in range(M):
                ks[m] += s2 * E[c, m]
    else:
        for c in range(n):
            ic = inv[c]
            for m in range(M):
                ks[m] += ic * D2[c, m]
        s2 = signal2[0]
        for m in range(M):
            ks[m] = s2 * np.exp(-0.5 * ks[m])
            E[0, m] = ks[m]
    m = 0
    for i in range(N):
        for j in range(i + 1, N):
            K[i, j] = ks[m]
            m += 1


@numba.njit(cache=True)
def se_gradient_pairs(D2: np.ndarray, E: np.ndarray, alpha: np.ndarray, Kinv: np.ndarray, outputs: float,
                      additive: bool) -> tuple[np.ndarray, np.ndarray]:
    """The pair sums of the likelihood's gradient, with w_ij = 2 (alpha_i . alpha_j - outputs Kinv[i, j]) the
    weight of pair (i < j) in -1/2 tr((alpha alpha^T - outputs K^-1) dK) (each pair stands for both entries).

    D2, E: as se_kernel_pairs took and wrote them; alpha (N, m): K^-1 y; Kinv (N, N): K^-1 in its strict
    upper triangle (Kinv[i, j], i < j). Returns (a, b): for ard a_c = sum D2_c w k, b_0 = sum w k (k the
    pair's kernel value); for additive a_c = sum E_c D2_c w and b_c = sum E_c w, per joint c."""
    N, mo = alpha.shape
    n, M = D2.shape
    w = np.empty(M)
    m = 0
    for i in range(N):
        for j in range(i + 1, N):
            dot = 0.0
            for c in range(mo):
                dot += alpha[i, c] * alpha[j, c]
            w[m] = 2.0 * (dot - outputs * Kinv[i, j])
            m += 1
    a = np.zeros(n)
    b = np.zeros(E.shape[0])
    if not additive:  # the kernel values once into the weights
        for m in range(M):
            w[m] *= E[0, m]
    for c in range(n):
        e = E[c if additive else 0]
        # four partial sums (pairs m = 4 k + l into sum l): one chain of dependent additions would bound the loop
        a0 = a1 = a2 = a3 = b0 = b1 = b2 = b3 = 0.0
        d = D2[c]
        for k in range(M // 4):
            m = 4 * k
            e0 = e[m] * w[m] if additive else w[m]
            e1 = e[m + 1] * w[m + 1] if additive else w[m + 1]
            e2 = e[m + 2] * w[m + 2] if additive else w[m + 2]
            e3 = e[m + 3] * w[m + 3] if additive else w[m + 3]
            b0 += e0
            b1 += e1
            b2 += e2
            b3 += e3
            a0 += e0 * d[m]
            a1 += e1 * d[m + 1]
            a2 += e2 * d[m + 2]
            a3 += e3 * d[m + 3]
        for m in range(4 * (M // 4), M):
            ew = e[m] * w[m] if additive else w[m]
            b0 += ew
            a0 += ew * d[m]
        a[c] = (a0 + a1) + (a2 + a3)
        if additive or c == 0:
            b[c] = (b0 + b1) + (b2 + b3)
    return a, b


COLUMN_ZERO, COLUMN_CHART, COLUMN_COMPLIANCE, COLUMN_GEAR, COLUMN_BACKLASH = 0, 1, 2, 3, 4  # parameter_columns' kinds


@numba.njit(cache=True)
def parameter_columns(J_chart: np.ndarray, kind: np.ndarray, index: np.ndarray, term: np.ndarray, tau: np.ndarray,
                      basis: np.ndarray, direction: np.ndarray, joint_map: np.ndarray) -> np.ndarray:
    """The Jacobian (N, m, P) of a pose quantity w.r.t. the model's parameters from the chart Jacobian J_chart
    (N, m, C) (robots.kinematics' identification columns, 5 per joint, joint i's angle at 5 i + 3).

    Per column c, by kind[c] (int64): COLUMN_CHART the chart's column index[c]; COLUMN_COMPLIANCE joint
    index[c]'s angle column times its torque tau (N, n); COLUMN_GEAR joint index[c]'s angle column times its
    gear basis term basis (N, n, k)[:, index[c], term[c]]; COLUMN_BACKLASH -1/2 the derivative w.r.t.
    controller angle index[c] (the angle columns times joint_map (n, n)) times the direction (N, n) it last
    moved; COLUMN_ZERO zero (columns the caller fills)."""
    N, m = J_chart.shape[0], J_chart.shape[1]
    P = kind.shape[0]
    n = joint_map.shape[0]
    J = np.zeros((N, m, P))
    for c in range(P):  # one column at a time: its kind decided once, not at every row
        k = kind[c]
        i = index[c]
        if k == COLUMN_CHART:
            for r in range(N):
                for a in range(m):
                    J[r, a, c] = J_chart[r, a, i]
        elif k == COLUMN_COMPLIANCE:
            for r in range(N):
                for a in range(m):
                    J[r, a, c] = J_chart[r, a, 5 * i + 3] * tau[r, i]
        elif k == COLUMN_GEAR:
            t = term[c]
            for r in range(N):
                for a in range(m):
                    J[r, a, c] = J_chart[r, a, 5 * i + 3] * basis[r, i, t]
        elif k == COLUMN_BACKLASH:
            for r in range(N):
                for a in range(m):
                    s = 0.0
                    for j in range(n):
                        s += J_chart[r, a, 5 * j + 3] * joint_map[j, i]
                    J[r, a, c] = -0.5 * s * direction[r, i]
    return J


@numba.njit(cache=True)
def joint_deflection(basis: np.ndarray, gear: np.ndarray, gear_high: np.ndarray, compliance: np.ndarray,
                     tau: np.ndarray) -> np.ndarray:
    """Model-space joint deflection (N, n): the gear harmonics, basis (N, n, 4 or 8) times gear (n, 4) (and the
    basis' columns 4..7 times gear_high (n, 4) when it has them), plus compliance (n,) times the torques tau
    (N, n) (an empty (0, n) tau: none)."""
    N, n, k = basis.shape
    delta = np.empty((N, n))
    for r in range(N):
        for i in range(n):
            s = 0.0
            for t in range(4):
                s += basis[r, i, t] * gear[i, t]
            if k > 4:
                h = 0.0
                for t in range(4):
                    h += basis[r, i, 4 + t] * gear_high[i, t]
                s = s + h
            if tau.shape[0] > 0:
                s = s + compliance[i] * tau[r, i]
            delta[r, i] = s
    return delta
