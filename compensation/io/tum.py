"""Pose files in the TUM format, and the covariance file that goes beside them.

TUM trajectory (what evo, rpg_trajectory_evaluation and most SLAM tools read)::

    # any number of comment lines starting with '#'
    t x y z qx qy qz qw

one pose a line, separated by single spaces: t in seconds, position in metres, the unit
quaternion (Hamilton, scalar last, qw >= 0) of the rotation body -> world. ``compensate
vio`` writes t as seconds since 1970 on the IMU clock (the EuRoC stamps / 1e9) so that the
files associate by time with ground truth converted from the same log.

Covariance side file (CSV, one row per pose of the TUM file, same t)::

    t_s, cov_x_x_m2, cov_x_y_m2, ..., cov_x_rx_m_rad, ..., cov_rz_rz_rad2

the 21 entries of the upper triangle (row by row) of the 6 x 6 covariance of
[x, y, z, rx, ry, rz]: position in the world frame (m) and a small rotation about the
world axes (rad, left perturbation R <- Exp(r) R), the order and meaning of a ROS
PoseWithCovariance. Column names carry their units (m2, m_rad, rad2).

Pure file helpers: arrays in, arrays out; the writers are atomic (robots.io).
"""
from __future__ import annotations

from pathlib import Path

import numpy as np
import pandas as pd

from robots.io import TableError, atomic_write_csv, atomic_write_text
from robots.transforms import make_transform, matrix_to_quaternion_wxyz, quaternion_wxyz_to_matrix

AXES = ("x", "y", "z", "rx", "ry", "rz")
_UPPER = [(i, j) for i in range(6) for j in range(i, 6)]


def _unit(i: int, j: int) -> str:
    kinds = ("m" if i < 3 else "rad", "m" if j < 3 else "rad")
    if kinds[0] == kinds[1]:
        return f"{kinds[0]}2"
    return "m_rad"


COVARIANCE_COLUMNS = [f"cov_{AXES[i]}_{AXES[j]}_{_unit(i, j)}" for i, j in _UPPER]


def tum_lines(t: np.ndarray, T: np.ndarray) -> list[str]:
    t = np.asarray(t, dtype=float)
    T = np.asarray(T, dtype=float)
    if T.ndim != 3 or T.shape[1:] != (4, 4) or len(t) != len(T):
        raise ValueError(f"write_tum: expected t (N,) and T (N, 4, 4), got {t.shape} and {T.shape}")
    if not (np.all(np.isfinite(T)) and np.all(np.isfinite(t))):
        raise ValueError("write_tum: times and poses must be finite (leave unsupported frames out)")
    if len(t) == 0:
        return []
    q = matrix_to_quaternion_wxyz(T[:, :3, :3])
    p = T[:, :3, 3]
    return [f"{ti:.9f} {x:.9f} {y:.9f} {z:.9f} {qx:.12f} {qy:.12f} {qz:.12f} {qw:.12f}"
            for ti, (x, y, z), (qw, qx, qy, qz) in zip(t, p, q)]


def write_tum(path: str | Path, t: np.ndarray, T: np.ndarray, comments: tuple[str, ...] | list[str] = ()) -> None:
    """Write poses T (N, 4, 4) at times t (N,) s as a TUM file (atomic); comments become
    '# ' lines at the top."""
    head = [f"# {c}" for c in comments]
    atomic_write_text(Path(path), "\n".join(head + tum_lines(t, T)) + "\n")


def read_tum(path: str | Path) -> tuple[np.ndarray, np.ndarray]:
    """(t (N,), T (N, 4, 4)) of a TUM file; '#' lines and blank lines are skipped."""
    path = Path(path)
    if not path.exists():
        raise TableError(f"{path}: no such file")
    rows = []
    for n, line in enumerate(path.read_text().splitlines(), start=1):
        s = line.strip()
        if not s or s.startswith("#"):
            continue
        parts = s.replace(",", " ").split()
        if len(parts) != 8:
            raise TableError(f"{path}: line {n}: expected 8 values 't x y z qx qy qz qw', got {len(parts)}")
        try:
            rows.append([float(v) for v in parts])
        except ValueError:
            raise TableError(f"{path}: line {n}: not a number") from None
    a = np.array(rows, dtype=float).reshape(-1, 8)
    if not np.all(np.isfinite(a)):
        raise TableError(f"{path}: non-finite values")
    q = a[:, [7, 4, 5, 6]]
    norm = np.linalg.norm(q, axis=1)
    if np.any(norm < 1e-9):
        raise TableError(f"{path}: a quaternion of zero norm")
    return a[:, 0], make_transform(quaternion_wxyz_to_matrix(q / norm[:, None]), a[:, 1:4])


def covariance_frame(t: np.ndarray, cov: np.ndarray) -> pd.DataFrame:
    cov = np.asarray(cov, dtype=float)
    if cov.ndim != 3 or cov.shape[1:] != (6, 6) or len(cov) != len(t):
        raise ValueError(f"write_covariance: expected cov (N, 6, 6) for N times, got {cov.shape}")
    data = {"t_s": np.asarray(t, dtype=float)}
    for name, (i, j) in zip(COVARIANCE_COLUMNS, _UPPER):
        data[name] = cov[:, i, j]
    return pd.DataFrame(data)


def write_covariance(path: str | Path, t: np.ndarray, cov: np.ndarray) -> None:
    """The covariance side file (CSV: t_s and the 21 upper-triangle entries), atomic."""
    atomic_write_csv(covariance_frame(t, cov), Path(path), float_format="%.9g")


def read_covariance(path: str | Path) -> tuple[np.ndarray, np.ndarray]:
    """(t (N,), cov (N, 6, 6)) of a covariance side file (symmetric, filled from the upper triangle)."""
    path = Path(path)
    if not path.exists():
        raise TableError(f"{path}: no such file")
    df = pd.read_csv(path)
    missing = [c for c in ["t_s"] + COVARIANCE_COLUMNS if c not in df.columns]
    if missing:
        raise TableError(f"{path}: column {missing[0]} is missing")
    cov = np.zeros((len(df), 6, 6))
    for name, (i, j) in zip(COVARIANCE_COLUMNS, _UPPER):
        cov[:, i, j] = cov[:, j, i] = df[name].to_numpy(dtype=float)
    return df["t_s"].to_numpy(dtype=float), cov
