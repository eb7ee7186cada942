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

from robots.error_model import last_move_directions
from robots.transforms import quaternion_wxyz_to_matrix
from robots.io import TIME, TableError, angles, approach_directions, atomic_write_csv, has_columns, joint_angles, lengths, \
    quaternions, read_table


@dataclass
class Measurements:
    """Measured positions of a target point at joint configurations, in SI: the one form of a
    measurements table, for its reader and writer and for every estimator that uses it.

    q: (N, n) controller angles, rad. p: (N, 3) positions in the tracker (world) frame, m.
    target: (N,) index into target_names. rows: (N,) row numbers of the source file (the
    header being row 1), used in every message and report. named_targets: the file had a
    `target` column, so the model stores every target's offset under its name.
    """

    q: np.ndarray
    p: np.ndarray
    target: np.ndarray | None = None
    target_names: tuple[str, ...] = ("tool",)
    rows: np.ndarray | None = None
    named_targets: bool = False
    direction: np.ndarray | None = None  # (N, n) +1/-1: the sign each joint last moved (backlash);
    # None: from the row order (robots.error_model.last_move_directions)
    # optional, from real exports (attach): measured orientation (N, 3, 3) in the tracker frame,
    # per-row standard deviations of position (N, 3) m and orientation (N, 3) rad, temperature
    # (N,) deg C, station (N,) index into station_names (one tracker placement, one base frame, each)
    orientation: np.ndarray | None = None
    position_std: np.ndarray | None = None
    orientation_std: np.ndarray | None = None
    temperature: np.ndarray | None = None
    station: np.ndarray | None = None
    station_names: tuple[str, ...] = ("",)
    id: np.ndarray | None = None  # (N,) pose ids (the file's id column)
    t: np.ndarray | None = None  # (N,) s, measurement times (t_s)
    measured_direction: bool | None = None  # direction was given (dir1..dirN columns), not taken from
    # the row order; None: whether direction is given here. The writer writes dir columns only then.

    def __post_init__(self):
        self.q = np.atleast_2d(np.asarray(self.q, dtype=float))
        self.p = np.atleast_2d(np.asarray(self.p, dtype=float))
        N = self.q.shape[0]
        self.target = np.zeros(N, dtype=int) if self.target is None else np.asarray(self.target, dtype=int)
        self.rows = np.arange(N) + 2 if self.rows is None else np.asarray(self.rows, dtype=int)
        self.target_names = tuple(self.target_names)
        if self.measured_direction is None:
            self.measured_direction = self.direction is not None
        if self.direction is None:
            self.direction = last_move_directions(self.q)
        self.direction = np.asarray(self.direction, dtype=float)
        self.station = np.zeros(N, dtype=int) if self.station is None else np.asarray(self.station, dtype=int)
        self.station_names = tuple(self.station_names)

    def attach(self, orientation=None, position_std=None, orientation_std=None, temperature=None,
               station=None) -> "Measurements":
        """Add the optional columns of a measurements table: orientation as (N, 4) qw, qx, qy, qz or
        (N, 3, 3); station as (N,) names (numbered in order of first appearance)."""
        if orientation is not None:
            o = np.asarray(orientation, dtype=float)
            self.orientation = quaternion_wxyz_to_matrix(o) if o.shape[-1] == 4 else o
        if position_std is not None:
            self.position_std = np.asarray(position_std, dtype=float).reshape(len(self), 3)
        if orientation_std is not None:
            self.orientation_std = np.asarray(orientation_std, dtype=float).reshape(len(self), 3)
        if temperature is not None:
            self.temperature = np.asarray(temperature, dtype=float).reshape(len(self))
        if station is not None:
            names = [str(t) for t in np.asarray(station)]
            order = list(dict.fromkeys(names))
            index = {t: k for k, t in enumerate(order)}
            self.station = np.array([index[t] for t in names], dtype=int)
            self.station_names = tuple(order)
        return self

    @property
    def n_stations(self) -> int:
        return len(self.station_names)

    def __len__(self) -> int:
        return self.q.shape[0]

    @classmethod
    def from_columns(cls, q: np.ndarray, p: np.ndarray, target_names=None, rows=None, **columns) -> "Measurements":
        """From table columns: target_names is the (N,) `target` column or None (one unnamed point);
        columns: the other fields (id, t, direction ...).

        Targets are numbered in order of first appearance; the first is the model's tool."""
        if target_names is None:
            return cls(q, p, rows=rows, **columns)
        names = [str(t) for t in np.asarray(target_names)]
        order = list(dict.fromkeys(names))
        index = {t: k for k, t in enumerate(order)}
        return cls(q, p, np.array([index[t] for t in names], dtype=int), tuple(order), rows, named_targets=True,
                   **columns)

    def target_labels(self) -> np.ndarray | None:
        """(N,) the target name of each row (the file's target column); None when it had none."""
        return np.asarray(self.target_names, dtype=object)[self.target].astype(str) if self.named_targets else None

    def station_labels(self) -> np.ndarray | None:
        """(N,) the station name of each row (the file's station column); None when it had none."""
        return None if self.station_names == ("",) else np.asarray(self.station_names)[self.station]

    def subset(self, index) -> "Measurements":
        pick = lambda a: None if a is None else a[index]  # noqa: E731
        return Measurements(self.q[index], self.p[index], self.target[index], self.target_names,
                            self.rows[index], self.named_targets, self.direction[index],
                            pick(self.orientation), pick(self.position_std), pick(self.orientation_std),
                            pick(self.temperature), self.station[index], self.station_names,
                            pick(self.id), pick(self.t), self.measured_direction)

    def pose_ids(self, tolerance: float = 1e-6) -> np.ndarray:
        """Index of the distinct joint configuration of each row (revisits share one)."""
        key = np.round(self.q / tolerance).astype(np.int64)
        _, inverse = np.unique(key, axis=0, return_inverse=True)
        return inverse.reshape(-1)


def measurements_frame(m: Measurements) -> pd.DataFrame:
    data = {}
    if m.id is not None:
        data["id"] = np.asarray(m.id)
    if m.t is not None:
        data["t_s"] = np.asarray(m.t, dtype=float)
    for i in range(m.q.shape[1]):
        data[f"q{i + 1}_deg"] = np.rad2deg(m.q[:, i])
    for k, axis in enumerate("xyz"):
        data[f"{axis}_mm"] = m.p[:, k] * 1e3
    if m.named_targets:
        data["target"] = m.target_labels()
    if m.measured_direction:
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
    out = Measurements.from_columns(q, p, target, id=ids, t=t, direction=direction)
    out.attach(orientation=quaternions(df, path))
    if has_columns(df, ("x_std",)) or has_columns(df, ("y_std",)) or has_columns(df, ("z_std",)):
        out.attach(position_std=_positive(lengths(df, ("x_std", "y_std", "z_std"), path), path, "x_std_mm"))
    if any(c.startswith(("rx_std_", "ry_std_", "rz_std_")) for c in df.columns):
        if out.orientation is None:
            raise TableError(f"{path}: rx_std_deg ... given without an orientation (qw, qx, qy, qz)")
        out.attach(orientation_std=_positive(angles(df, ("rx_std", "ry_std", "rz_std"), path), path, "rx_std_deg"))
    if "temperature_c" in df.columns:
        out.attach(temperature=df["temperature_c"].to_numpy(dtype=float))
    elif "temperature" in df.columns:
        raise TableError(f"{path}: column temperature: no unit (name it temperature_c)")
    if "station" in df.columns:
        col = df["station"]
        empty = col.isna().to_numpy() | (col.astype(str).str.strip() == "").to_numpy()
        if empty.any():
            raise TableError(f"{path}: row {int(np.nonzero(empty)[0][0]) + 2}: empty station name")
        out.attach(station=col.astype(str).str.strip().to_numpy())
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
