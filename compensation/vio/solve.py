"""The window's solve: Levenberg-Marquardt on the dense normal equations (dimension
15 W + 9, + 3 per landmark), assembled by ``factors.WindowFactors.linearize``, Cholesky
(LAPACK's dpotrf / dpotrs, what scipy.linalg.cho_factor / cho_solve call, without their
per-call checks), once per ``frames_per_solve`` new frames (their factors
linearised in one batch); and the marginal covariances from the final factor.
"""
from __future__ import annotations

import numpy as np
from scipy.linalg.lapack import dpotrf, dpotrs, dtrtrs


def cho_factor(A: np.ndarray) -> tuple[np.ndarray, bool]:
    """scipy.linalg.cho_factor(A, overwrite_a=True, check_finite=False) (upper factor, the
    other triangle left as it was) by LAPACK's dpotrf directly; LinAlgError when A is not
    positive definite."""
    c, info = dpotrf(A, lower=0, clean=0, overwrite_a=1)
    if info != 0:
        raise np.linalg.LinAlgError(f"dpotrf: info {info}")
    return c, False


def cho_solve(factor: tuple[np.ndarray, bool], b: np.ndarray) -> np.ndarray:
    """scipy.linalg.cho_solve(factor, b, check_finite=False) by LAPACK's dpotrs directly."""
    x, info = dpotrs(factor[0], b, lower=int(factor[1]))
    if info != 0:
        raise ValueError(f"dpotrs: info {info}")
    return x


def _damped(H, lam: float) -> np.ndarray:
    """H + diag(lam diag(H) + 1e-15), a new array in Fortran order (LAPACK's: the
    factorisation then overwrites it without a copy of its own)."""
    A = np.array(H, order="F")
    d = np.einsum("ii->i", A)       # a view of the diagonal
    d += lam * d + 1e-15
    return A


def factorize(H):
    """Cholesky factor of H (a tiny relative damping for rank-deficient directions), or None."""
    try:
        return cho_factor(_damped(H, 1e-12))
    except np.linalg.LinAlgError:
        return None


def solve_window(win):
    """LM on the window (a ``window.Window``). Returns (iterations, final cost, Cholesky factor of H at the
    final state: for the covariances)."""
    H, g, cost = win.linearize()
    H, g = win.fix(H, g)
    lam = 1e-10
    its = 0
    factor = None
    fresh = False          # factor is of the current H (up to the tiny damping)
    for _ in range(win.o.max_iterations):
        try:
            factor = cho_factor(_damped(H, lam))
        except np.linalg.LinAlgError:
            lam = max(lam * 100.0, 1e-6)
            factor = None
            continue
        fresh = lam <= 1e-8
        dx = -cho_solve(factor, g)
        pred = -float(g @ dx)
        if not np.isfinite(pred) or pred < win.o.stop_decrease:
            break
        snap = win.snapshot()
        win.retract(dx)
        its += 1
        stale = None
        if fresh:
            exact, stale = win.exact_quadratic()
            if exact:
                break      # a Gauss-Newton step on the exact quadratic: converged, H unchanged
        H2, g2, cost2 = win.linearize(stale=stale)
        if cost2 <= cost:
            H, g = win.fix(H2, g2)
            cost = cost2
            lam = max(lam / 10.0, 1e-10)
            fresh = False
        else:
            win.restore(snap)
            lam = max(lam * 10.0, 1e-6)
            fresh = False
    if not fresh or factor is None:
        factor = factorize(H)
    return its, cost, factor


def covariance(factor, dim: int, index, length: int | None = None) -> np.ndarray:
    """Marginal covariance of the window indices ``index`` (an array, or a start with
    ``length``) from the Cholesky factor of the window's information matrix (dimension dim)."""
    idx = np.arange(index, index + length) if length is not None else np.asarray(index, int)
    if factor is None:
        return np.full((len(idx), len(idx)), np.nan)
    if factor[1]:       # a lower factor: both solves over the whole dimension
        E = np.zeros((dim, len(idx)))
        E[idx, np.arange(len(idx))] = 1.0
        C = cho_solve(factor, E)[idx]
        return 0.5 * (C + C.T)
    # H = U^T U: the trailing block U22 of U (from the first index asked for) factors the Schur
    # complement of the leading block, whose inverse is H^-1's trailing block; so
    # C = Y^T Y with U22^T Y = E (one triangular solve over the trailing rows only)
    i0 = int(idx.min())
    E = np.zeros((dim - i0, len(idx)))
    E[idx - i0, np.arange(len(idx))] = 1.0
    Y, info = dtrtrs(factor[0][i0:, i0:], E, lower=0, trans=1)
    if info != 0:
        raise np.linalg.LinAlgError(f"dtrtrs: info {info}")
    C = Y.T @ Y
    return 0.5 * (C + C.T)
