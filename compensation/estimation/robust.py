"""Robust losses and the robust scale: the one home for both.

Every estimator here re-weights its residuals by a loss of the *normalised residual norm*
z = |r| / (sigma s): the residual of one observation (a position, a pose, a corner)
whitened by its own sigma, over a robust scale s of the whole set. Iteratively
re-weighted least squares then minimises sum rho(z^2) by weighting each squared residual
with rho'(z^2):

    huber  (threshold k)  rho'(z^2) = 1 for z <= k, k / z above
    cauchy (scale k)      rho'(z^2) = 1 / (1 + (z / k)^2)

The robust scale is the median of the norms over the median the model predicts: a norm of
a whitened d-vector is chi-distributed with d degrees of freedom, so
s = median(z) / CHI_MEDIAN[d]. For d = 1 this is the MAD scale, median |r| * 1.4826.
"""
from __future__ import annotations

import numpy as np

# Median of the chi distribution with d degrees of freedom (the norm of d unit normals),
# rounded to the four decimals the estimators have always used (scipy.stats.chi(d).median()).
# d = 1 gives the MAD constant: 1 / CHI_MEDIAN[1] = 1.4826.
CHI_MEDIAN = {1: 1.0 / 1.4826, 2: 1.1774, 3: 1.5382, 6: 2.3126}

LOSSES = ("huber", "cauchy", "linear")


def robust_scale(norms: np.ndarray, dof: int, mask: np.ndarray | None = None, floor: float = 1e-9) -> float:
    """The robust sigma multiplier of normalised residual norms (chi_dof under the model):
    median(norms[mask]) / CHI_MEDIAN[dof], never below floor. mask selects the residuals the
    scale is taken from (the inliers); an empty mask falls back to all of them."""
    norms = np.asarray(norms, dtype=float)
    values = norms[mask] if mask is not None and np.any(mask) else norms
    return max(_median(values.ravel()) / CHI_MEDIAN[dof], floor)


def _median(values: np.ndarray) -> float:
    """np.median of a 1-D array, the same value (the middle order statistic, or the mean of the two middle ones;
    NaN when one is NaN), from one partition: np.median's general-axis path costs five times as much at the few
    hundred values of a fit's rows, and the fits take a robust scale at every iteration."""
    n = values.size
    if n < 2:
        return float(np.median(values))
    k = n // 2
    part = np.partition(values, (k - 1, k, n - 1))  # the largest last: NaN sorts there
    if np.isnan(part[-1]):
        return float("nan")
    return float(part[k]) if n % 2 else float((part[k - 1] + part[k]) / 2)


def huber_weight(z: np.ndarray, k: float) -> np.ndarray:
    """IRLS weight rho'(z^2) of the Huber loss with threshold k on norms z: 1 inside, k / z beyond."""
    z = np.asarray(z, dtype=float)
    return np.where(z <= k, 1.0, k / np.maximum(z, 1e-300))


def cauchy_weight(z: np.ndarray, k: float) -> np.ndarray:
    """IRLS weight rho'(z^2) of the Cauchy loss with scale k on norms z: 1 / (1 + (z / k)^2)."""
    z = np.asarray(z, dtype=float)
    return 1.0 / (1.0 + (z / k) ** 2)


def robust_weight(z: np.ndarray, loss: str, k: float) -> np.ndarray:
    """IRLS weight of norms z for a loss named in LOSSES (linear: all ones)."""
    if loss == "linear":
        return np.ones_like(np.asarray(z, dtype=float))
    if loss == "cauchy":
        return cauchy_weight(z, k)
    if loss == "huber":
        return huber_weight(z, k)
    raise ValueError(f"unknown robust loss {loss!r}: one of {', '.join(LOSSES)}")


def huber_sqrt_weights(r: np.ndarray, k: float) -> np.ndarray:
    """sqrt(rho'(|r|^2)) of whitened residual vectors r (n, d): the factor a residual and its
    Jacobian rows are scaled by (IRLS without the second-order term, like Ceres's robustified
    Gauss-Newton). A threshold k that is not finite and positive means no robust loss."""
    s = np.linalg.norm(r, axis=-1)
    if not np.isfinite(k) or k <= 0:
        return np.ones_like(s)
    return np.where(s > k, np.sqrt(k / np.maximum(s, 1e-300)), 1.0)


def huber_cost(r: np.ndarray, k: float) -> np.ndarray:
    """rho(|r|^2) per residual vector (n,): |r|^2 inside k, 2 k |r| - k^2 beyond (the cost
    ``huber_sqrt_weights`` minimises)."""
    s2 = np.sum(r * r, axis=-1)
    if not np.isfinite(k) or k <= 0:
        return s2
    s = np.sqrt(s2)
    return np.where(s > k, 2.0 * k * s - k * k, s2)
