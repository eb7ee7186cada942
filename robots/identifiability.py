"""Identifiability of a model's parameters from a Jacobian: which columns the data (or the
model's own structure) can tell apart, and what absorbs the others. The one home of this
analysis: the calibration (compensation.calibration.identification, and the camera fusion
through it) and the error attribution and residual fits (analysis) call it. Everything
takes arrays: a Jacobian A (rows, P) or (N, 3, P), already weighted by the caller.

Redundant columns (theta_offset_1 against a base rotation, joint 6 against the tool offset
when the tool point lies on axis 6, ...) cannot be told apart by any measurement; the
analysis keeps one of each redundant set, chosen by one of two rules:

- ``identifiable_columns``: in a fixed preference order (the columns' own), greedily: a
  column is kept when the part of it the columns kept before it cannot explain is at least
  ``tol`` times its norm. The attribution uses it, so that an unobservable difference
  always lands in the same, canonical parameter.
- ``pivoted_columns``: by priority, on unit columns: QR with column pivoting of the
  priority-scaled columns orders them, and a column whose distance from the span of the
  columns pivoted before it (the diagonal of R over its priority) is below ``tolerance`` is
  dropped. The calibration uses it: the best-determined parameters come first, and the
  priorities say which of a redundant pair should carry the error.

For each dropped column ``absorption`` gives its least-squares expansion on the kept ones
(what absorbs it), and ``kept_spectrum`` the singular values, the condition number and the
observability index O1 (Borm & Menq) of the kept columns.
"""
from __future__ import annotations

import numpy as np
import scipy.linalg

ZERO_COLUMN = 1e-9  # m per unit parameter, RMS over poses: a column this small is not observable


def identifiable_columns(A: np.ndarray, tol: float = 1e-3) -> np.ndarray:
    """Which columns of A (N, 3, p) or (m, p) can be told apart, kept greedily in column order.

    A column is dropped when it is (numerically) zero, or when the part of it that the
    columns kept before it cannot explain is smaller than ``tol`` times its norm (the sine
    of its angle to their span). Columns come in preference order, so the first of a
    redundant pair is kept.
    """
    A2 = A.reshape(-1, A.shape[-1])
    m, p = A2.shape
    kept = np.zeros(p, dtype=bool)
    basis = np.zeros((m, 0))
    norms = np.linalg.norm(A2, axis=0)
    for j in range(p):
        if norms[j] <= ZERO_COLUMN * np.sqrt(m):
            continue
        v = A2[:, j] / norms[j]
        for _ in range(2):  # Gram-Schmidt twice for numerical orthogonality
            v = v - basis @ (basis.T @ v)
        r = np.linalg.norm(v)
        if r >= tol:
            kept[j] = True
            basis = np.column_stack([basis, v / r])
    return kept


def pivoted_columns(A_unit: np.ndarray, priority: np.ndarray, tolerance: float,
                    zero: np.ndarray) -> tuple[list[int], list[int]]:
    """(kept, dropped) column indices of unit columns A_unit (rows, P), both sorted: QR with
    column pivoting of the priority-scaled columns; a column is kept when the diagonal of R
    over its priority (its distance from the span of the columns pivoted before it) is above
    tolerance. Columns flagged zero (no effect) are dropped whatever their place."""
    P = A_unit.shape[1]
    R, order = scipy.linalg.qr(A_unit * priority, mode="r", pivoting=True)
    diag = np.abs(np.diag(R))[:len(order)] / priority[order[:R.shape[0]]] if R.size else np.zeros(0)
    kept, dropped = [], [j for j in range(P) if zero[j]]
    for pos, j in enumerate(order):
        if not zero[j]:
            (kept if pos < len(diag) and diag[pos] > tolerance else dropped).append(j)
    return sorted(kept), sorted(dropped)


def absorption(gram: np.ndarray, kept: list[int], j: int) -> tuple[np.ndarray, float]:
    """(coefficients, explained) of column j on the kept columns, from the Gram matrix of unit
    columns (P, P): the least-squares expansion a_j ~ A_kept c (its normal equations) and the
    norm of a_j's projection on their span (1: fully absorbed)."""
    coef = np.linalg.lstsq(gram[np.ix_(kept, kept)], gram[kept, j], rcond=None)[0]
    return coef, float(np.sqrt(max(coef @ gram[kept, j], 0.0)))


def kept_spectrum(gram_kept: np.ndarray, scales: np.ndarray, n_poses: int) -> tuple[np.ndarray, float, float]:
    """(singular values, condition number, O1) of the kept unit columns, from their Gram matrix
    (K, K) rather than the tall Jacobian; O1, the observability index, on the columns scaled
    by scales (K,) (prior size times column norm), per sqrt(pose)."""
    kept = len(gram_kept) > 0
    s = np.sqrt(np.clip(np.linalg.eigvalsh(gram_kept), 0.0, None))[::-1] if kept else np.zeros(0)
    cond = float(s[0] / s[-1]) if len(s) and s[-1] > 0 else float("inf")
    sp = np.sqrt(np.clip(np.linalg.eigvalsh(gram_kept * np.outer(scales, scales)), 0.0, None)) if kept else np.zeros(0)
    o1 = float(np.exp(np.mean(np.log(np.maximum(sp, 1e-300)))) / np.sqrt(n_poses)) if len(sp) else 0.0
    return s, cond, o1
