"""Table files at the edges: unit-carrying CSV columns in, SI arrays out; atomic writes.

Column names carry their units (`q1_deg`, `x_mm`, `t_s`). A reader accepts `_deg`/`_rad`
and `_mm`/`_m` and refuses a quantity column without a unit. Errors are one line that
names the file and the row or column.
"""
from __future__ import annotations

import json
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


def json_ready(value):
    """A value as plain JSON: numpy scalars and arrays as numbers and lists, tuples as
    lists, dict keys as strings; JSON has no inf or NaN, so such numbers (an infinite
    condition number) become null."""
    if isinstance(value, dict):
        return {str(k): json_ready(v) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return [json_ready(v) for v in value]
    if isinstance(value, np.ndarray):
        return json_ready(value.tolist())
    if isinstance(value, (float, np.floating)):
        return float(value) if np.isfinite(value) else None
    if isinstance(value, np.integer):
        return int(value)
    if isinstance(value, np.bool_):
        return bool(value)
    return value


def atomic_write_json(path: Path, value) -> None:
    """``value`` (see json_ready) as indented JSON, atomically."""
    atomic_write_text(Path(path), json.dumps(json_ready(value), indent=2) + "\n")


TEXT_COLUMNS = ("target", "id", "name", "label", "segment", "kind", "station")


def read_table(path: str | Path, sep: str = ",", decimal: str = ".",
               text_columns: tuple[str, ...] = TEXT_COLUMNS) -> pd.DataFrame:
    """Read a CSV, refusing a missing file, an empty table and rows with empty or NaN cells.

    sep, decimal: the field separator and decimal mark (a European export: ';' and ',').
    text_columns: columns kept as text; every other column must hold numbers."""
    path = Path(path)
    if not path.exists():
        raise TableError(f"{path}: no such file")
    if sep == "," and decimal == ".":
        _check_delimiter(path)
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


def _check_delimiter(path: Path, lines: int = 20) -> None:
    """Refuse, with a hint, a table written with ';' or tabs between values, or with decimal
    commas (a spreadsheet in a European locale): pandas would read one column, or shift
    values into the wrong columns."""
    try:
        with open(path, encoding="utf-8", errors="replace") as fh:
            head = [line.rstrip("\r\n") for _, line in zip(range(lines), fh)]
    except OSError:
        return
    rows = [(k + 1, line) for k, line in enumerate(head) if line.strip() and not line.lstrip().startswith("#")]
    if not rows:
        return
    _, header = rows[0]
    hint = ("write the table with ',' between values and '.' as the decimal point, or map the export with "
            "`compensate import --mapping M.yaml`")
    for sep, name in ((";", "';'"), ("\t", "tabs")):
        if header.count(sep) >= 1 and header.count(",") == 0:
            decimal = any(re.search(r"\d,\d", line) for _, line in rows[1:])
            raise TableError(f"{path}: row 1: the columns are separated by {name}"
                             f"{' and the numbers have decimal commas' if decimal else ''}: {hint}")
    n = header.count(",") + 1
    for k, line in rows[1:]:
        line = re.sub(r'"[^"]*"', '""', line)  # commas inside quoted text are not separators
        fields = line.count(",") + 1
        if fields > n and re.search(r"\d,\d", line):
            raise TableError(f"{path}: row {k}: {fields} values for {n} columns: decimal commas? {hint}")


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


def check_angle_units(df: pd.DataFrame, q: np.ndarray, q_min: np.ndarray, q_max: np.ndarray,
                      path: str | Path = "<table>") -> None:
    """Refuse a `_rad` joint column holding degrees: most of its values outside the joint's
    limits read as radians, all of them inside read as degrees (q from joint_angles, rad)."""
    for col in df.columns:
        m = _JOINT.match(col)
        if not m or m.group(2) != "rad" or int(m.group(1)) > q.shape[1]:
            continue
        j = int(m.group(1)) - 1
        v = q[:, j]
        outside = (v < q_min[j] - 1e-9) | (v > q_max[j] + 1e-9)
        as_deg = v * ANGLE["deg"]
        if outside.mean() > 0.5 and np.all((as_deg >= q_min[j]) & (as_deg <= q_max[j])):
            raise TableError(f"{path}: column {col}: values up to {np.max(np.abs(v)):g} lie outside joint {j + 1}'s "
                             f"limits in rad ({q_min[j]:.3f}..{q_max[j]:.3f}) but inside them in degrees: name the "
                             f"column q{j + 1}_deg")


def limit_problems(q: np.ndarray, q_min: np.ndarray, q_max: np.ndarray) -> list[str]:
    """One text per row (table row numbers, header = 1) with a joint outside its limits."""
    out = []
    bad = (q < q_min - 1e-9) | (q > q_max + 1e-9)
    for k in np.nonzero(bad.any(axis=1))[0]:
        j = int(np.nonzero(bad[k])[0][0])
        out.append(f"row {k + 2}: q{j + 1} = {np.rad2deg(q[k, j]):.4f} deg outside its limits "
                   f"{np.rad2deg(q_min[j]):g}..{np.rad2deg(q_max[j]):g} deg")
    return out


_DIRECTION = re.compile(r"^dir(\d+)$")


def approach_directions(df: pd.DataFrame, path: str | Path = "<table>", n_joints: int | None = None
                        ) -> np.ndarray | None:
    """The approach direction per row and joint from columns dir1 ... dirN (+1: the joint
    last moved in +, -1: in -), for backlash; None when the table has no such columns (the
    readers then take the directions from the row order). All N columns, values +1 or -1."""
    found = {int(m.group(1)): c for c in df.columns if (m := _DIRECTION.match(str(c)))}
    if not found:
        return None
    n = n_joints or max(found)
    missing = [i for i in range(1, n + 1) if i not in found]
    if missing:
        raise TableError(f"{path}: column dir{missing[0]} is missing (give dir1 ... dir{n}, one per joint, or none)")
    extra = [i for i in found if i > n]
    if extra:
        raise TableError(f"{path}: column dir{extra[0]}: the robot has {n} joints")
    d = np.stack([df[found[i]].to_numpy(dtype=float) for i in range(1, n + 1)], axis=1)
    bad = np.nonzero(~np.isin(d, (-1.0, 1.0)))
    if bad[0].size:
        k, j = int(bad[0][0]), int(bad[1][0])
        raise TableError(f"{path}: row {k + 2}, column dir{j + 1}: '{d[k, j]:g}' is not +1 or -1 "
                         "(the direction the joint last moved before the row)")
    return d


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
    from robots.transforms import matrix_to_quaternion_wxyz  # noqa: PLC0415
    T = np.asarray(T).reshape(-1, 4, 4)
    quat = matrix_to_quaternion_wxyz(T[:, :3, :3])
    return pd.DataFrame({
        "x_mm": T[:, 0, 3] * 1e3, "y_mm": T[:, 1, 3] * 1e3, "z_mm": T[:, 2, 3] * 1e3,
        "qw": quat[:, 0], "qx": quat[:, 1], "qy": quat[:, 2], "qz": quat[:, 3],
    })


# ------------------------------------------------------------------------------------
# outputs: writable before the work, several files published together


class OutputError(ValueError):
    """An output path that cannot be written; the message names the path."""


MANIFEST = "manifest.json"


def check_writable(path: str | Path, directory: bool = False, command: str | None = None) -> None:
    """Refuse, before any computation, an output that could not be written: an existing
    path of the wrong kind, a parent that is a file, or a folder where files cannot be
    created (checked by creating and removing a temporary file, which also holds for root);
    with command, an output folder whose manifest holds the result of another command."""
    path = Path(path)
    if directory and command and path.is_dir():
        previous = read_manifest(path)
        other = previous.get("command") if previous else None
        if other and other != command:  # one result per folder: never mix or delete another's files
            raise OutputError(f"{path}: holds the result of {other} ({MANIFEST}); write the result of "
                              f"{command} into another folder")
    if path.exists() and path.is_dir() != directory:
        raise OutputError(f"{path}: exists and is {'not ' if directory else ''}a directory")
    folder = path if directory else path.parent
    probe = folder
    while not probe.exists():
        probe = probe.parent
    if not probe.is_dir():
        raise OutputError(f"{path}: cannot be written: {probe} is a file, not a directory")
    try:
        fd, tmp = tempfile.mkstemp(dir=probe, prefix=".write-check-")
        os.close(fd)
        os.unlink(tmp)
    except OSError as exc:
        raise OutputError(f"{path}: cannot be written: {probe}: {exc.strerror or exc}") from None


def _file_entry(path: Path) -> dict:
    if path.is_dir():
        return {"kind": "directory", "entries": sum(1 for _ in path.rglob("*"))}
    return {"kind": "file", "bytes": path.stat().st_size}


class atomic_directory:  # noqa: N801 (used as a context manager, like open)
    """Several output files published together: the command writes them into a staging
    folder, DIR/.stage-* (``with atomic_directory(DIR) as stage: ... write into stage``); at
    the end they move into DIR and DIR/manifest.json (names and sizes) is written last.

    An interrupted or failed run leaves DIR as it was (the staging folder is removed; after
    a kill it stays as a hidden folder, ignored). Publishing first marks
    the old manifest incomplete, so that a run killed while moving files (a few renames)
    leaves a set that ``check_complete`` refuses. Files of the previous manifest that the new
    run does not write are removed, so no old file stands beside new ones; a folder holding
    the result of another command is refused before any work (its files are never touched).

    replace=True swaps the whole of DIR for the staging folder (for a run directory that
    must not mix with anything else); manifest=None writes no manifest (two program files
    published side by side in a user's folder).
    """

    def __init__(self, out: str | Path, *, manifest: str | None = MANIFEST, replace: bool = False,
                 command: str = ""):
        self.out = Path(out)
        self.manifest = manifest
        self.replace = replace
        self.command = command
        self.stage: Path | None = None

    def __enter__(self) -> Path:
        check_writable(self.out, directory=True, command=None if self.replace or not self.manifest else self.command)
        self.created = not self.out.exists()
        if self.replace:  # staged beside DIR, renamed onto it
            self.out.absolute().parent.mkdir(parents=True, exist_ok=True)
            self.stage = Path(tempfile.mkdtemp(dir=self.out.absolute().parent, prefix=f".{self.out.name}.stage-"))
        else:  # staged inside DIR (the user's folder may be the only writable one), moved up file by file
            self.out.mkdir(parents=True, exist_ok=True)
            self.stage = Path(tempfile.mkdtemp(dir=self.out, prefix=".stage-"))
        umask = os.umask(0)
        os.umask(umask)
        os.chmod(self.stage, 0o777 & ~umask)  # mkdtemp makes it private; the result is an ordinary folder
        return self.stage

    def __exit__(self, exc_type, exc, tb) -> bool:
        import shutil  # noqa: PLC0415
        try:
            if exc_type is None:
                self._publish()
        finally:
            if self.stage is not None and self.stage.exists():
                shutil.rmtree(self.stage, ignore_errors=True)
            if exc_type is not None and self.created and self.out.is_dir() and not any(self.out.iterdir()):
                self.out.rmdir()  # a failed first run leaves nothing
        return False

    def _entries(self) -> dict:
        return {p.name: _file_entry(p) for p in sorted(self.stage.iterdir()) if not p.name.startswith(".")}

    def _write_manifest(self, folder: Path, entries: dict, complete: bool) -> None:
        import json  # noqa: PLC0415
        data = {"complete": complete, "command": self.command, "files": entries}
        atomic_write_text(folder / self.manifest, json.dumps(data, indent=1) + "\n")

    def _publish(self) -> None:
        import shutil  # noqa: PLC0415
        entries = self._entries()
        if self.replace:
            if self.manifest:
                self._write_manifest(self.stage, entries, True)
            if self.out.exists():
                old = Path(tempfile.mkdtemp(dir=self.out.absolute().parent, prefix=f".{self.out.name}.old-"))
                os.replace(self.out, old / "d")
                os.replace(self.stage, self.out)
                shutil.rmtree(old, ignore_errors=True)
            else:
                os.replace(self.stage, self.out)
            return
        self.out.mkdir(parents=True, exist_ok=True)
        stale = []
        if self.manifest:
            previous = read_manifest(self.out, self.manifest)
            if previous is not None:
                stale = [n for n in previous.get("files", {}) if n not in entries]
            self._write_manifest(self.out, entries, False)  # from here until the end: incomplete
        for name in entries:
            src, dst = self.stage / name, self.out / name
            if src.is_dir() and dst.exists():
                trash = Path(tempfile.mkdtemp(dir=self.out, prefix=".old-"))
                os.replace(dst, trash / name)
                os.replace(src, dst)
                shutil.rmtree(trash, ignore_errors=True)
            else:
                os.replace(src, dst)
        for name in stale:
            p = self.out / name
            if p.is_dir():
                shutil.rmtree(p, ignore_errors=True)
            elif p.exists():
                p.unlink()
        if self.manifest:
            self._write_manifest(self.out, entries, True)


def read_manifest(folder: str | Path, name: str = MANIFEST) -> dict | None:
    """The manifest an atomic_directory wrote into folder, or None if there is none."""
    import json  # noqa: PLC0415
    path = Path(folder) / name
    if not path.exists():
        return None
    try:
        data = json.loads(path.read_text())
    except (OSError, ValueError):
        raise OutputError(f"{path}: not a readable manifest (an interrupted run? re-run the command)") from None
    if not isinstance(data, dict) or not isinstance(data.get("files"), dict):
        raise OutputError(f"{path}: not a manifest of compensate (no files listed)")
    return data


def check_complete(folder: str | Path, needed: tuple[str, ...] = ()) -> None:
    """Refuse an output folder whose manifest says it is incomplete (a run interrupted while
    publishing) or lists a file that is missing. Files edited by hand are the user's to
    edit; a folder without a manifest (written before manifests, or by hand) is taken as is."""
    folder = Path(folder)
    data = read_manifest(folder)
    if data is None:
        return
    who = f" ({data['command']})" if data.get("command") else ""
    if not data.get("complete"):
        raise OutputError(f"{folder}: incomplete result: the run that wrote it{who} was interrupted; re-run it")
    for name in data["files"]:
        if not (folder / name).exists():
            raise OutputError(f"{folder}: {name} is missing although {MANIFEST} lists it; re-run the command{who}")
    for name in needed:
        if name not in data["files"]:
            raise OutputError(f"{folder}: {name} is not part of the result{who} ({MANIFEST} does not list it)")
