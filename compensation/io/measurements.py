"""The measurements table of DESIGN.md (tracker or any other measuring instrument).

One row per measured pose: ``id, t_s, q1_deg ... qN_deg, x_mm, y_mm, z_mm`` and a ``target``
column when several reflectors are measured. Joint angles are the controller's commanded
angles at the stop; positions are in the instrument (world) frame. The reader takes
``_deg``/``_rad`` and ``_mm``/``_m``.
"""
from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np
import pandas as pd

from robots.io import TIME, TableError, angles, approach_directions, atomic_write_csv, has_columns, joint_angles, lengths, \
    quaternions, read_table


@dataclass
class Measurements:
    """A measurements table in SI: controller angles (rad) and tracker-frame positions (m)."""

    q: np.ndarray  # (N, n)
    positions: np.ndarray  # (N, 3)
    target: np.ndarray | None = None  # (N,) names, when several reflectors were measured
    id: np.ndarray | None = None  # (N,) pose ids
    t: np.ndarray | None = None  # (N,) s, measurement times
    direction: np.ndarray | None = None  # (N, n) +1/-1 each joint's approach direction (dir1..dirN columns)
    # optional columns of real exports (compensation/io/real_exports.py maps them)
    orientation: np.ndarray | None = None  # (N, 4) measured qw, qx, qy, qz (6-DoF probe), tracker frame
    position_std: np.ndarray | None = None  # (N, 3) m, x_std_mm ...
    orientation_std: np.ndarray | None = None  # (N, 3) rad, rx_std_deg ...
    temperature: np.ndarray | None = None  # (N,) deg C
    station: np.ndarray | None = None  # (N,) tracker placement names (one base frame each)

    def __len__(self) -> int:
        return self.q.shape[0]


def measurements_frame(m: Measurements) -> pd.DataFrame:
    data = {}
    if m.id is not None:
        data["id"] = np.asarray(m.id)
    if m.t is not None:
        data["t_s"] = np.asarray(m.t, dtype=float)
    for i in range(m.q.shape[1]):
        data[f"q{i + 1}_deg"] = np.rad2deg(m.q[:, i])
    for k, axis in enumerate("xyz"):
        data[f"{axis}_mm"] = m.positions[:, k] * 1e3
    if m.target is not None:
        data["target"] = np.asarray(m.target, dtype=str)
    if m.direction is not None:
        for i in range(m.q.shape[1]):
            data[f"dir{i + 1}"] = np.asarray(m.direction)[:, i].astype(int)
    return pd.DataFrame(data)


def write_measurements(path: str | Path, m: Measurements) -> None:
    """Write the measurements CSV atomically (angles 1e-10 deg, positions 1e-7 mm resolution)."""
    atomic_write_csv(measurements_frame(m), Path(path), float_format="%.10f")


def read_measurements(path: str | Path, n_joints: int | None = None) -> Measurements:
    """Read and validate a measurements CSV; a bad file raises TableError naming file and row."""
    path = Path(path)
    df = read_table(path)
    q = joint_angles(df, path, n_joints)
    p = lengths(df, ("x", "y", "z"), path)
    target = None
    if "target" in df.columns:
        col = df["target"]
        missing = col.isna().to_numpy() | (col.astype(str).str.strip() == "").to_numpy()
        if missing.any():
            row = int(np.nonzero(missing)[0][0])
            raise TableError(f"{path}: row {row + 2}: empty target name")
        target = col.astype(str).str.strip().to_numpy()
    ids = df["id"].to_numpy() if "id" in df.columns else None
    t = _measurement_times(df, path)
    direction = approach_directions(df, path, q.shape[1])
    out = Measurements(q=q, positions=p, target=target, id=ids, t=t, direction=direction)
    out.orientation = quaternions(df, path)
    if has_columns(df, ("x_std",)) or has_columns(df, ("y_std",)) or has_columns(df, ("z_std",)):
        out.position_std = _positive(lengths(df, ("x_std", "y_std", "z_std"), path), path, "x_std_mm")
    if any(c.startswith(("rx_std_", "ry_std_", "rz_std_")) for c in df.columns):
        if out.orientation is None:
            raise TableError(f"{path}: rx_std_deg ... given without an orientation (qw, qx, qy, qz)")
        out.orientation_std = _positive(angles(df, ("rx_std", "ry_std", "rz_std"), path), path, "rx_std_deg")
    if "temperature_c" in df.columns:
        out.temperature = df["temperature_c"].to_numpy(dtype=float)
    elif "temperature" in df.columns:
        raise TableError(f"{path}: column temperature: no unit (name it temperature_c)")
    if "station" in df.columns:
        col = df["station"]
        empty = col.isna().to_numpy() | (col.astype(str).str.strip() == "").to_numpy()
        if empty.any():
            raise TableError(f"{path}: row {int(np.nonzero(empty)[0][0]) + 2}: empty station name")
        out.station = col.astype(str).str.strip().to_numpy()
    return out


def _positive(values: np.ndarray, path: Path, what: str) -> np.ndarray:
    bad = np.argwhere(~(values > 0))
    if bad.size:
        raise TableError(f"{path}: row {bad[0][0] + 2}: standard deviation {values[bad[0][0], bad[0][1]]:g} "
                         f"({what} ...) is not positive")
    return values


def _measurement_times(df: pd.DataFrame, path: Path) -> np.ndarray | None:
    """Optional t_s (or t_ms, t_ns) column: not decreasing (rows of one visit share a time)."""
    if "t" in df.columns:
        raise TableError(f"{path}: column t: no unit (name it t_s)")
    cols = [c for c in df.columns if c.startswith("t_") and c[2:] in TIME]
    if not cols:
        return None
    t = df[cols[0]].to_numpy(dtype=float) * TIME[cols[0][2:]]
    back = np.nonzero(np.diff(t) < 0)[0]
    if back.size:
        raise TableError(f"{path}: row {back[0] + 3}: timestamps go backwards")
    return t
