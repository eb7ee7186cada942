"""Time correlation of residuals: how much less an estimate knows than its information matrix
says when its measurement errors are not white.

An estimate from N measurements whose errors are correlated in time has the variance of
N / tau independent ones, tau the integrated autocorrelation time of the errors,

    tau = 1 + 2 sum_{k >= 1} rho_k,

rho_k their correlation at lag k (Sokal's estimator; the sum is cut at the first lag
where rho falls to or below zero, Geyer's initial positive sequence, or past c tau, Sokal's
window). The residuals of a fit stand in for the errors (a fit removes the slowest part of
them, so tau from residuals is a lower bound of the errors'). The factor is exact for a
constant parameter estimated from a stationary series and an approximation for the
parameters of a sliding-window estimator whose regressors vary slowly against tau.
"""
from __future__ import annotations

import numpy as np


def lag_correlations(series: np.ndarray, max_lag: int) -> np.ndarray:
    """rho_k, k = 1..max_lag, of series (T, K, d): T time steps of K tracks of d-vectors,
    NaN where a track has no value; pooled over tracks and components, each lag over the
    pairs present at both ends."""
    X = np.asarray(series, dtype=float)
    if X.ndim == 2:
        X = X[:, :, None]
    T = X.shape[0]
    out = np.zeros(max(0, min(max_lag, T - 1)))
    # each lag's sums as dot products of contiguous row blocks (no per-lag masks or copies):
    # with A the series, 0 where missing, and M its presence, sum a b = A[:-k] . A[k:],
    # sum a^2 = A^2[:-k] . M[k:], sum b^2 = M[:-k] . A^2[k:], pairs = M[:-k] . M[k:]
    M = np.isfinite(X).reshape(T, -1).astype(float)
    A = np.where(M > 0, X.reshape(T, -1), 0.0)
    A2 = A * A
    width = A.shape[1]
    a, a2, m = A.ravel(), A2.ravel(), M.ravel()
    for k in range(1, len(out) + 1):
        h = (T - k) * width           # the first T - k rows; rows k.. start at k * width
        if m[:h] @ m[k * width:] < 10:
            out = out[:k - 1]
            break
        den = np.sqrt((a2[:h] @ m[k * width:]) * (m[:h] @ a2[k * width:]))
        out[k - 1] = float((a[:h] @ a[k * width:]) / den) if den > 0 else 0.0
    return out


def integrated_autocorrelation_time(series: np.ndarray, max_lag: int | None = None, window: float = 5.0) -> float:
    """tau (>= 1) of series (T, K, d) (see the module docstring); max_lag defaults to T / 4."""
    T = np.asarray(series).shape[0]
    max_lag = max(1, T // 4) if max_lag is None else int(max_lag)
    rho = lag_correlations(series, max_lag)
    tau = 1.0
    for k, r in enumerate(rho, start=1):
        if r <= 0.0:
            break
        tau += 2.0 * r
        if k >= window * tau:
            break
    return float(tau)


def variance_factor(whitened: np.ndarray, dof: int | None = None) -> float:
    """sum r^2 / dof of whitened residuals (dof: their count unless given): 1 when the assumed
    noise is the real one."""
    r = np.asarray(whitened, dtype=float)
    n = r.size if dof is None else int(dof)
    return float(np.sum(r * r) / n) if n > 0 else float("nan")
