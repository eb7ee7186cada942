"""Table files at the edges: unit-carrying CSV columns in, SI arrays out; atomic writes.

Column names carry their units (`q1_deg`, `x_mm`, `t_s`). A reader accepts `_deg`/`_rad`
and `_mm`/`_m` and refuses a quantity column without a unit. Errors are one line that
names the file and the row or column.
"""
from __future__ import annotations

import os
import re
import tempfile
from pathlib import Path

import numpy as np
import pandas as pd


class TableError(ValueError):
    """A table file that cannot be used; the message names the file and row or column."""


LENGTH = {"mm": 1e-3, "m": 1.0, "um": 1e-6}
ANGLE = {"deg": np.pi / 180.0, "rad": 1.0}
TIME = {"s": 1.0, "ns": 1e-9, "ms": 1e-3}
_JOINT = re.compile(r"^q(\d+)(?:_(\w+))?$")
_UNITLESS_QUANTITIES = {"x", "y", "z", "t", "time"}


def _atomic_write(path: Path, data: str | bytes, mode: str) -> None:
    """Write to a temporary file in the target's directory, then rename it over the target:
    a reader sees the old file or the whole new one, never a part."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=f".{path.name}.", suffix=".tmp")
    try:
        with os.fdopen(fd, mode) as fh:
            fh.write(data)
        umask = os.umask(0)
        os.umask(umask)
        os.chmod(tmp, 0o666 & ~umask)  # mkstemp makes 0600; outputs are for other users too
        os.replace(tmp, path)
    except BaseException:
        if os.path.exists(tmp):
            os.unlink(tmp)
        raise


def atomic_write_text(path: Path, text: str) -> None:
    _atomic_write(path, text, "w")


def atomic_write_bytes(path: Path, data: bytes) -> None:
    """Binary files (PNG figures, Parquet, ...), written atomically like atomic_write_text."""
    _atomic_write(path, bytes(data), "wb")


def atomic_write_csv(df: pd.DataFrame, path: Path, float_format: str = "%.9g") -> None:
    atomic_write_text(Path(path), df.to_csv(index=False, float_format=float_format))


TEXT_COLUMNS = ("target", "id", "name", "label", "segment", "kind", "station")


def read_table(path: str | Path, sep: str = ",", decimal: str = ".",
               text_columns: tuple[str, ...] = TEXT_COLUMNS) -> pd.DataFrame:
    """Read a CSV, refusing a missing file, an empty table and rows with empty or NaN cells.

    sep, decimal: the field separator and decimal mark (a European export: ';' and ',').
    text_columns: columns kept as text; every other column must hold numbers."""
    path = Path(path)
    if not path.exists():
        raise TableError(f"{path}: no such file")
    try:
        df = pd.read_csv(path, skipinitialspace=True, sep=sep, decimal=decimal)
    except (pd.errors.ParserError, pd.errors.EmptyDataError, UnicodeDecodeError) as exc:
        raise TableError(f"{path}: not a readable CSV table ({str(exc).splitlines()[0]})") from None
    df.columns = [str(c).strip().lstrip("#").strip() for c in df.columns]
    if df.empty:
        raise TableError(f"{path}: the table has no rows")
    if len(df.columns) == 1 and sep == "," and ";" in str(df.columns[0]):
        raise TableError(f"{path}: one column '{str(df.columns[0])[:40]}...': the file looks ';'-separated "
                         "(a European export, decimal commas?); map it with `compensate import --mapping M.yaml`")
    numeric = [c for c in df.columns if c not in text_columns]
    for col in numeric:
        if not pd.api.types.is_numeric_dtype(df[col]):
            text = df[col].astype(str).str.replace(decimal, ".", regex=False) if decimal != "." else df[col]
            converted = pd.to_numeric(text, errors="coerce")
            bad = converted.isna() & df[col].notna()
            if bad.any():
                row = int(np.nonzero(bad.to_numpy())[0][0])
                raise TableError(f"{path}: row {row + 2}, column {col}: '{df[col].iloc[row]}' is not a number")
            df[col] = converted
    nan_rows = df[numeric].isna().any(axis=1).to_numpy()
    if nan_rows.any():
        row = int(np.nonzero(nan_rows)[0][0])
        cols = [c for c in numeric if pd.isna(df[c].iloc[row])]
        raise TableError(f"{path}: row {row + 2}: empty or NaN value in {', '.join(cols)}")
    return df


def _split_unit(name: str) -> tuple[str, str | None]:
    if "_" in name:
        base, unit = name.rsplit("_", 1)
        return base, unit
    return name, None


def joint_angles(df: pd.DataFrame, path: str | Path = "<table>", n_joints: int | None = None) -> np.ndarray:
    """Joint columns q1..qN (any of _deg/_rad) as controller angles in rad, (rows, N)."""
    found = {}
    for col in df.columns:
        m = _JOINT.match(col)
        if not m:
            continue
        index, unit = int(m.group(1)), m.group(2)
        if unit is None:
            raise TableError(f"{path}: column {col}: no unit (name it {col}_deg or {col}_rad)")
        if unit not in ANGLE:
            raise TableError(f"{path}: column {col}: unknown angle unit '{unit}' (use _deg or _rad)")
        if index in found:
            raise TableError(f"{path}: column {col}: joint {index} appears twice")
        found[index] = df[col].to_numpy(dtype=float) * ANGLE[unit]
    if not found:
        raise TableError(f"{path}: no joint columns (expected q1_deg ... qN_deg)")
    n = max(found)
    missing = [i for i in range(1, n + 1) if i not in found]
    if missing:
        raise TableError(f"{path}: joint column q{missing[0]}_deg is missing")
    if n_joints is not None and n != n_joints:
        raise TableError(f"{path}: {n} joint columns but the robot has {n_joints} joints")
    return np.stack([found[i] for i in range(1, n + 1)], axis=1)


def has_columns(df: pd.DataFrame, quantities: tuple[str, ...]) -> bool:
    bases = {_split_unit(c)[0] for c in df.columns} | set(df.columns)
    return all(q in bases for q in quantities)


def lengths(df: pd.DataFrame, quantities=("x", "y", "z"), path: str | Path = "<table>") -> np.ndarray:
    """Length columns (x_mm or x_m, ...) in metres, (rows, len(quantities))."""
    out = []
    for q in quantities:
        if q in df.columns:
            raise TableError(f"{path}: column {q}: no unit (name it {q}_mm or {q}_m)")
        cols = [c for c in df.columns if _split_unit(c)[0] == q and _split_unit(c)[1] in LENGTH]
        others = [c for c in df.columns if _split_unit(c)[0] == q and _split_unit(c)[1] not in LENGTH]
        if not cols:
            if others:
                raise TableError(f"{path}: column {others[0]}: unknown length unit (use _mm or _m)")
            raise TableError(f"{path}: column {q}_mm is missing")
        unit = _split_unit(cols[0])[1]
        out.append(df[cols[0]].to_numpy(dtype=float) * LENGTH[unit])
    return np.stack(out, axis=1)


def angles(df: pd.DataFrame, quantities: tuple[str, ...], path: str | Path = "<table>") -> np.ndarray:
    """Angle columns (rx_std_deg or rx_std_rad, ...) in rad, (rows, len(quantities))."""
    out = []
    for q in quantities:
        cols = [c for c in df.columns if _split_unit(c)[0] == q and _split_unit(c)[1] in ANGLE]
        if not cols:
            others = [c for c in df.columns if _split_unit(c)[0] == q]
            if others or q in df.columns:
                raise TableError(f"{path}: column {(others or [q])[0]}: unknown angle unit (use _deg or _rad)")
            raise TableError(f"{path}: column {q}_deg is missing")
        out.append(df[cols[0]].to_numpy(dtype=float) * ANGLE[_split_unit(cols[0])[1]])
    return np.stack(out, axis=1)


def quaternions(df: pd.DataFrame, path: str | Path = "<table>") -> np.ndarray | None:
    """Unit quaternions (qw, qx, qy, qz) if the table has them, normalised; None otherwise."""
    names = ("qw", "qx", "qy", "qz")
    present = [c for c in names if c in df.columns]
    if not present:
        return None
    if len(present) != 4:
        raise TableError(f"{path}: orientation needs all of qw, qx, qy, qz (missing {set(names) - set(present)})")
    q = df[list(names)].to_numpy(dtype=float)
    norm = np.linalg.norm(q, axis=1)
    bad = np.nonzero(np.abs(norm - 1.0) > 1e-3)[0]
    if bad.size:
        raise TableError(f"{path}: row {bad[0] + 2}: quaternion norm {norm[bad[0]]:.4f} is not 1")
    return q / norm[:, None]


def times(df: pd.DataFrame, path: str | Path = "<table>", required: bool = False) -> np.ndarray | None:
    cols = [c for c in df.columns if _split_unit(c)[0] == "t" and _split_unit(c)[1] in TIME]
    if not cols:
        if "t" in df.columns:
            raise TableError(f"{path}: column t: no unit (name it t_s)")
        if required:
            raise TableError(f"{path}: column t_s is missing")
        return None
    t = df[cols[0]].to_numpy(dtype=float) * TIME[_split_unit(cols[0])[1]]
    back = np.nonzero(np.diff(t) <= 0)[0]
    if back.size:
        raise TableError(f"{path}: row {back[0] + 3}: timestamps are not increasing")
    return t


def joints_frame(q: np.ndarray, t: np.ndarray | None = None) -> pd.DataFrame:
    """A joints table (controller angles, rad in) with q*_deg columns."""
    data = {}
    if t is not None:
        data["t_s"] = np.asarray(t, dtype=float)
    q = np.atleast_2d(q)
    for i in range(q.shape[1]):
        data[f"q{i + 1}_deg"] = np.rad2deg(q[:, i])
    return pd.DataFrame(data)


def poses_frame(T: np.ndarray) -> pd.DataFrame:
    """A poses table from world poses (N, 4, 4): x_mm, y_mm, z_mm, qw, qx, qy, qz."""
    from .transforms import matrix_to_quaternion_wxyz  # noqa: PLC0415
    T = np.asarray(T).reshape(-1, 4, 4)
    quat = matrix_to_quaternion_wxyz(T[:, :3, :3])
    return pd.DataFrame({
        "x_mm": T[:, 0, 3] * 1e3, "y_mm": T[:, 1, 3] * 1e3, "z_mm": T[:, 2, 3] * 1e3,
        "qw": quat[:, 0], "qx": quat[:, 1], "qy": quat[:, 2], "qz": quat[:, 3],
    })
