"""The robot controller's joint stream file (``joints/data.csv`` of a EuRoC-like log).

EuRoC style: SI units, integer nanosecond stamps on the IMU/controller clock::

    #timestamp [ns],q1_rad,...,qN_rad,cmd_q1_rad,...,cmd_qN_rad

``q*_rad`` is the measured (encoder) angle, ``cmd_q*_rad`` the commanded one; both are
controller angles as the pendant shows them. The reader also accepts ``_deg`` columns
and a file without the commanded columns, and rejects missing or unit-less columns,
NaN rows and timestamps that do not increase, naming the file and the row.
"""
from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import pandas as pd

from robots.io import TableError, atomic_write_csv, joint_angles, read_table


TIMESTAMP_COLUMN = "#timestamp [ns]"


@dataclass
class JointStream:
    """Controller joint stream: stamps (int64 ns), measured and commanded angles (rad)."""

    stamp_ns: np.ndarray  # (N,)
    q: np.ndarray  # (N, n) measured (encoder)
    q_cmd: np.ndarray | None = None  # (N, n) commanded
    extra: dict = field(default_factory=dict)

    def __len__(self) -> int:
        return self.q.shape[0]


def joint_stream_frame(stream: JointStream) -> pd.DataFrame:
    data = {TIMESTAMP_COLUMN: np.asarray(stream.stamp_ns, dtype=np.int64)}
    for i in range(stream.q.shape[1]):
        data[f"q{i + 1}_rad"] = stream.q[:, i]
    if stream.q_cmd is not None:
        for i in range(stream.q_cmd.shape[1]):
            data[f"cmd_q{i + 1}_rad"] = stream.q_cmd[:, i]
    return pd.DataFrame(data)


def write_joint_stream(path: str | Path, stream: JointStream) -> None:
    """Write joints/data.csv atomically (angles to 1e-12 rad, below the encoder's count)."""
    stamps = np.asarray(stream.stamp_ns, dtype=np.int64)
    if stamps.size > 1 and np.any(np.diff(stamps) <= 0):
        raise ValueError("joint stream stamps must increase")
    atomic_write_csv(joint_stream_frame(stream), Path(path), float_format="%.12f")


def read_joint_stream(path: str | Path, n_joints: int | None = None) -> JointStream:
    """Read and validate joints/data.csv (see the module docstring)."""
    path = Path(path)
    df = read_table(path)
    stamp_col = next((c for c in df.columns if c.replace(" ", "") in ("timestamp[ns]",)), None)
    if stamp_col is None:
        if "timestamp" in df.columns:
            raise TableError(f"{path}: column timestamp: no unit (name it '#timestamp [ns]')")
        raise TableError(f"{path}: column '#timestamp [ns]' is missing")
    raw = df[stamp_col]
    if not np.issubdtype(raw.dtype, np.integer):
        values = raw.to_numpy(dtype=float)
        bad = np.nonzero(values != np.round(values))[0]
        if bad.size:
            raise TableError(f"{path}: row {bad[0] + 2}: timestamp {values[bad[0]]} is not an integer of ns")
    stamps = raw.to_numpy().astype(np.int64)
    back = np.nonzero(np.diff(stamps) <= 0)[0]
    if back.size:
        raise TableError(f"{path}: row {back[0] + 3}: timestamps are not increasing "
                         f"({stamps[back[0] + 1]} after {stamps[back[0]]})")
    measured = df[[c for c in df.columns if not c.startswith("cmd_") and c != stamp_col]]
    q = joint_angles(measured, path, n_joints)
    cmd_cols = [c for c in df.columns if c.startswith("cmd_")]
    q_cmd = None
    if cmd_cols:
        commanded = df[cmd_cols].rename(columns=lambda c: c[len("cmd_"):])
        q_cmd = joint_angles(commanded, f"{path} (commanded, cmd_ columns)", q.shape[1])
    return JointStream(stamp_ns=stamps, q=q, q_cmd=q_cmd)
