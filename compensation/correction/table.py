"""Compensation tables: corrections on a grid, written as CSV or Parquet, and their interpolator.

Two kinds of grid:

- Cartesian: a box in the world frame with one fixed tool orientation; at every node the
  nominal command, the joint correction (corrected - nominal) and the Cartesian
  correction (virtual target - target: where the controller must be told to go).
  Columns: x_mm, y_mm, z_mm, qw..qz (the fixed orientation), qnom*_deg, dq*_deg,
  dx_mm, dy_mm, dz_mm, status.
- joint space around a job: a regular grid of controller angles spanning the job's
  joint range plus a margin; at every node the joint correction that keeps the nominal
  pose of that command (what a controller's joint-space compensation adds) and the
  Cartesian error of the uncorrected command. Columns: q*_deg, dq*_deg, dx_mm..dz_mm, status.

Both add outside_region (1: the node's corrected command lies outside the joint ranges of the
model's calibration data, as predict and correct flag it) when the model records its region.

``load(T)(x)`` interpolates a table (scipy's RegularGridInterpolator, linear) at
positions (N, 3) or poses (N, 4, 4) for a Cartesian table, at controller angles (N, n)
for a joint table. The work is cut in chunks that run in parallel with joblib, or on a
Dask cluster (``scheduler``: the address of a dask.distributed scheduler; dask is an
optional dependency, imported only then).
"""
from __future__ import annotations

import time
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import pandas as pd

from robots.description import Robot
from robots.kinematics import tool_pose
from robots.transforms import make_transform, matrix_to_quaternion_wxyz, quaternion_wxyz_to_matrix, rpy_to_matrix

from compensation.calibration.region import outside_region
from compensation.correction.models import CalibratedModel
from compensation.correction.solve import solve_nominal
from compensation.correction.targets import correct_targets


class TableFileError(ValueError):
    """A table that cannot be written or read; the message says why."""


@dataclass
class TableResult:
    frame: pd.DataFrame
    kind: str  # cartesian | joint
    seconds: float
    chunks: int
    workers: str  # "1 process", "N forked processes", "joblib x N" (no fork) or "dask <address> (N workers)"
    holdout: dict = field(default_factory=dict)


def _chunk_cartesian(model: Robot, controller: Robot, targets: np.ndarray, seeds: np.ndarray) -> dict:
    corr = correct_targets(model, controller, targets, seeds)
    return {"q_nom": corr.q_nominal, "q_cor": corr.q_corrected,
            "dxyz": corr.virtual_target[:, :3, 3] - targets[:, :3, 3], "ok": corr.ok}


def _chunk_cartesian_seeded(model: Robot, controller: Robot, targets: np.ndarray, seed_q: np.ndarray) -> dict:
    """_chunk_cartesian() from one seed (n,) for every node: the nominal solution from it,
    where it converges, seeds the node (each node's solve is its own, so the chunks give the
    seeds of one solve over the whole grid, and the seeding runs in the chunks' processes)."""
    q_seed = np.broadcast_to(seed_q, (len(targets), controller.n_joints)).copy()
    q0, ok0, _, _ = solve_nominal(controller, targets, q_seed)
    q_seed[ok0] = q0[ok0]
    return _chunk_cartesian(model, controller, targets, q_seed)


def _chunk_joint(model: Robot, controller: Robot, q: np.ndarray) -> dict:
    targets = tool_pose(controller, q)
    corr = correct_targets(model, controller, targets, q, q_nominal=q)
    actual = CalibratedModel(model).pose(q)[:, :3, 3]
    return {"q_nom": q, "q_cor": corr.q_corrected, "dxyz": targets[:, :3, 3] - actual, "ok": corr.ok}


# what the forked workers of run_chunks() read: (function, shared, chunks), set in the parent
# just before the fork and inherited by the children (no pickling); None outside a run
_FORKED: tuple | None = None


def _forked_chunk(i: int):
    function, shared, chunks = _FORKED
    return function(*shared, *chunks[i])


def run_chunks(function, chunks: list[tuple], jobs: int = 1, scheduler: str | None = None, shared: tuple = (),
               warm_up: tuple | None = None):
    """[function(*shared, *args) for args in chunks], on a Dask cluster (``scheduler``: the
    address of a dask.distributed scheduler), in ``jobs`` worker processes (negative: joblib's
    convention, -1 one a core), or in this process. ``shared`` (the models) goes to each Dask
    worker once (scattered, broadcast) instead of with every chunk.

    Worker processes are forked from this one where the platform can fork (Linux): they start
    in milliseconds with every module already imported, and read the models and the chunks'
    arrays from the parent's memory (copy on write, nothing pickled on the way in; only the
    results come back); the chunks are handed out one at a time, so a worker that finishes
    early takes the next. Each worker keeps BLAS to one thread (threadpoolctl), so that
    jobs processes do not run jobs x cores BLAS threads. Without fork (Windows, macOS'
    default), joblib's loky workers (spawned, the arguments pickled) take the chunks.

    Why not loky everywhere: a spawned worker imports numpy, scipy, pandas and this package
    again (0.7-0.9 s measured on the 2-core reference machine, the order of a whole
    100 000-node table), which is why the chunks ran no faster on two processes than on one.

    ``warm_up``: a chunk of a row or two, run in this process before the fork, so that the
    compiled kernels (numba: loaded from their cache, or compiled on a fresh install) are
    loaded once here and inherited, not once in every worker (0.45 s each from the cache,
    half a minute each on a clean install)."""
    global _FORKED
    if scheduler:
        try:
            from dask.distributed import Client  # noqa: PLC0415
        except ImportError:
            raise TableFileError("--scheduler needs dask.distributed, which is not installed "
                                 "(pip install 'dask[distributed]')") from None
        try:
            client = Client(scheduler, timeout="10s")
        except (OSError, TimeoutError) as exc:
            raise TableFileError(f"--scheduler {scheduler}: no Dask scheduler answers there ({exc})") from None
        with client:
            shared_futures = client.scatter(list(shared), broadcast=True) if shared else []
            futures = [client.submit(function, *shared_futures, *args, pure=False) for args in chunks]
            n_workers = len(client.scheduler_info().get("workers", {}))
            return client.gather(futures), f"dask {scheduler} ({n_workers} workers)"
    if jobs < 0:  # joblib's convention: -1 every core, -2 all but one, ...
        import os  # noqa: PLC0415
        jobs = max(1, (os.cpu_count() or 1) + 1 + int(jobs))
    jobs = min(int(jobs), len(chunks))
    if jobs <= 1:
        return [function(*shared, *args) for args in chunks], "1 process"
    import multiprocessing  # noqa: PLC0415

    from threadpoolctl import threadpool_limits  # noqa: PLC0415
    if "fork" not in multiprocessing.get_all_start_methods():
        from joblib import Parallel, delayed  # noqa: PLC0415
        out = Parallel(n_jobs=jobs, backend="loky")(delayed(function)(*shared, *args) for args in chunks)
        return out, f"joblib x {jobs}"
    if _FORKED is not None:
        raise RuntimeError("run_chunks: called again from inside one of its own workers")
    if warm_up is not None:
        function(*shared, *warm_up)
    _FORKED = (function, shared, chunks)
    try:
        # the limit is set before the fork, so that the children inherit one BLAS thread
        with threadpool_limits(limits=1), multiprocessing.get_context("fork").Pool(jobs) as pool:
            out = pool.map(_forked_chunk, range(len(chunks)), chunksize=1)
    finally:
        _FORKED = None
    return out, f"{jobs} forked processes"


BYTES_PER_NODE = 1200  # an estimate of the working arrays (targets, seeds, solutions) and columns per node


def check_grid_size(counts, max_nodes: int, kind: str, hint: str) -> int:
    """The number of nodes of a grid with these counts per axis; refuses (before anything is
    allocated) a grid above max_nodes, with its size in memory."""
    nodes = int(np.prod([float(c) for c in counts]))
    if nodes > max_nodes:
        size = nodes * BYTES_PER_NODE
        unit = next((u, f) for u, f in (("TiB", 2 ** 40), ("GiB", 2 ** 30), ("MiB", 2 ** 20), ("kiB", 1))
                    if size >= f)
        raise TableFileError(f"a {kind} grid of {nodes:.4g} nodes ({' x '.join(str(int(c)) for c in counts)}, about "
                             f"{size / unit[1]:.3g} {unit[0]}) is above the limit of {max_nodes} nodes: {hint} "
                             "(or raise --max-nodes)")
    return nodes


def _grid_axis(lo: float, hi: float, step: float) -> np.ndarray:
    if hi < lo:
        lo, hi = hi, lo
    k = max(1, int(np.ceil((hi - lo) / step - 1e-9)))
    return np.linspace(lo, hi, k + 1)


def cartesian_table(model: Robot, controller: Robot, box: tuple, step: float, rpy: np.ndarray, *,
                    seed_q: np.ndarray | None = None, chunk: int = 20000, jobs: int = 1,
                    scheduler: str | None = None, holdout: int = 200, seed: int = 0, frame: np.ndarray | None = None,
                    max_nodes: int = 2_000_000, progress=None) -> TableResult:
    """Corrections on a Cartesian box (x0, x1, y0, y1, z0, z1) m with a step (m) and one
    tool orientation (rpy, rad), both in the world frame or, given ``frame`` (4x4 world
    pose of the box's frame, e.g. the robot base), in that frame; the table's columns are
    world coordinates when frame is None, box-frame coordinates otherwise."""
    from trajectories.plan_options import PlanningError  # noqa: PLC0415
    from trajectories.configurations import choose_configuration  # noqa: PLC0415
    say = progress or (lambda _m: None)
    counts = [max(1, int(np.ceil(abs(box[2 * i + 1] - box[2 * i]) / step - 1e-9))) + 1 for i in range(3)]
    check_grid_size(counts, max_nodes, "box", "raise --step or shrink --box")
    axes = [_grid_axis(box[0], box[1], step), _grid_axis(box[2], box[3], step), _grid_axis(box[4], box[5], step)]
    X, Y, Z = np.meshgrid(*axes, indexing="ij")
    p = np.stack([X.ravel(), Y.ravel(), Z.ravel()], axis=1)
    R = rpy_to_matrix(np.asarray(rpy, dtype=float))
    F = np.eye(4) if frame is None else np.asarray(frame, dtype=float)
    targets = F @ make_transform(np.broadcast_to(R, (len(p), 3, 3)), p)
    centre = F @ make_transform(R, p.mean(axis=0))
    if seed_q is None:
        try:
            seed_q = choose_configuration(controller, centre)
        except PlanningError as exc:
            raise TableFileError(f"the box centre is out of reach with this orientation: {exc}") from None
    say(f"grid {len(axes[0])} x {len(axes[1])} x {len(axes[2])} = {len(p)} nodes, chunks of {chunk}")
    # seeds: the centre's configuration, refined node by node in the chunks (_chunk_cartesian_seeded)
    seed_q = np.asarray(seed_q, dtype=float)
    chunks = [(targets[i:i + chunk], seed_q) for i in range(0, len(p), chunk)]
    t0 = time.perf_counter()
    parts, workers = run_chunks(_chunk_cartesian_seeded, chunks, jobs, scheduler, shared=(model, controller),
                                warm_up=(targets[:2], seed_q))
    seconds = time.perf_counter() - t0
    res = {k: np.concatenate([part[k] for part in parts]) for k in parts[0]}
    quat = matrix_to_quaternion_wxyz(R)
    df = pd.DataFrame({"x_mm": p[:, 0] * 1e3, "y_mm": p[:, 1] * 1e3, "z_mm": p[:, 2] * 1e3,
                       "qw": quat[0], "qx": quat[1], "qy": quat[2], "qz": quat[3]})
    _fill(df, res, controller.n_joints)
    _flag_region(df, model, res["q_cor"])
    out = TableResult(frame=df, kind="cartesian", seconds=seconds, chunks=len(chunks), workers=workers)
    if holdout:
        rng = np.random.default_rng(seed)
        lo, hi = np.array([a[0] for a in axes]), np.array([a[-1] for a in axes])
        ph = rng.uniform(lo, hi, size=(holdout, 3))
        th = F @ make_transform(np.broadcast_to(R, (holdout, 3, 3)), ph)
        lookup = TableInterpolator(df)
        out.holdout = _holdout(model, controller, lambda T: lookup(np.linalg.solve(F, T) if frame is not None else T),
                               th, np.broadcast_to(seed_q, (holdout, controller.n_joints)))
    return out


def joint_table(model: Robot, controller: Robot, q_job: np.ndarray, step: float, margin: float, *,
                chunk: int = 20000, jobs: int = 1, scheduler: str | None = None, holdout: int = 200,
                seed: int = 0, max_nodes: int = 2_000_000, progress=None) -> TableResult:
    """Corrections on a joint grid spanning the job's joint range plus margin (rad)."""
    say = progress or (lambda _m: None)
    lo = np.maximum(q_job.min(axis=0) - margin, controller.q_min)
    hi = np.minimum(q_job.max(axis=0) + margin, controller.q_max)
    axes = [_grid_axis(a, b, step) for a, b in zip(lo, hi)]
    nodes = check_grid_size([len(a) for a in axes], max_nodes, "joint", "raise --joint-step or lower --joint-margin")
    mesh = np.meshgrid(*axes, indexing="ij")
    q = np.stack([m.ravel() for m in mesh], axis=1)
    say(f"joint grid {' x '.join(str(len(a)) for a in axes)} = {nodes} nodes, chunks of {chunk}")
    chunks = [(q[i:i + chunk],) for i in range(0, len(q), chunk)]
    t0 = time.perf_counter()
    parts, workers = run_chunks(_chunk_joint, chunks, jobs, scheduler, shared=(model, controller),
                                warm_up=(q[:2],))
    seconds = time.perf_counter() - t0
    res = {k: np.concatenate([part[k] for part in parts]) for k in parts[0]}
    df = pd.DataFrame({f"q{i + 1}_deg": np.rad2deg(q[:, i]) for i in range(q.shape[1])})
    _fill(df, res, controller.n_joints, nominal_columns=False)
    _flag_region(df, model, res["q_cor"])
    out = TableResult(frame=df, kind="joint", seconds=seconds, chunks=len(chunks), workers=workers)
    if holdout:
        rng = np.random.default_rng(seed)
        qh = rng.uniform(lo, hi, size=(holdout, len(lo)))
        out.holdout = _holdout(model, controller, TableInterpolator(df), tool_pose(controller, qh), qh, joint=True)
    return out


def _fill(df: pd.DataFrame, res: dict, n: int, nominal_columns: bool = True) -> None:
    if nominal_columns:
        for i in range(n):
            df[f"qnom{i + 1}_deg"] = np.rad2deg(res["q_nom"][:, i])
    dq = res["q_cor"] - res["q_nom"]
    for i in range(n):
        df[f"dq{i + 1}_deg"] = np.rad2deg(dq[:, i])
    for k, a in enumerate("xyz"):
        df[f"d{a}_mm"] = res["dxyz"][:, k] * 1e3
    df["status"] = np.where(res["ok"], "ok", "refused")


def _flag_region(df: pd.DataFrame, model: Robot, q_corrected: np.ndarray) -> None:
    """Column outside_region (1: the node's corrected command lies outside the joint ranges the model was
    calibrated on, compensation.calibration.region), as predict and correct write it; none without a region."""
    outside = outside_region(model, q_corrected)
    if outside is not None:
        df["outside_region"] = outside.astype(int)


def _holdout(model, controller, table, targets, seeds, joint: bool = False) -> dict:
    """The table's own interpolation error at random points inside it, against exact correction."""
    exact = correct_targets(model, controller, targets, seeds, q_nominal=seeds if joint else None)
    look = table(seeds if joint else targets)
    use = exact.ok & look.inside
    if not use.any():
        return {"points": 0}
    dq = look.joint_correction[use] - (exact.q_corrected - exact.q_nominal)[use]
    q = exact.q_nominal[use] + look.joint_correction[use]
    pos = np.linalg.norm(CalibratedModel(model).pose(q)[:, :3, 3] - targets[use, :3, 3], axis=1)
    return {"points": int(use.sum()),
            "joint_error_deg": {"mean": float(np.rad2deg(np.abs(dq)).max(axis=1).mean()),
                                "max": float(np.rad2deg(np.abs(dq)).max())},
            "position_error_mm": {"mean": float(pos.mean() * 1e3), "p95": float(np.percentile(pos, 95) * 1e3),
                                  "max": float(pos.max() * 1e3)},
            "note": "targets reached by the calibrated model with the interpolated joint correction "
                    "added to the exact nominal command, at random points inside the grid"}


# --------------------------------------------------------------------------- files and the interpolator


def write_table(df: pd.DataFrame, path: str | Path) -> None:
    path = Path(path)
    if path.suffix == ".parquet":
        try:
            import pyarrow  # noqa: F401, PLC0415
        except ImportError:
            raise TableFileError(f"{path}: writing Parquet needs pyarrow "
                                 "(pip install 'robot-compensation[parquet]'); or write a .csv") from None
        import os  # noqa: PLC0415
        import tempfile  # noqa: PLC0415
        path.parent.mkdir(parents=True, exist_ok=True)
        fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=f".{path.name}.", suffix=".tmp")
        os.close(fd)
        try:
            df.to_parquet(tmp, index=False)
            os.replace(tmp, path)
        except BaseException:
            if os.path.exists(tmp):
                os.unlink(tmp)
            raise
    elif path.suffix == ".csv":
        from robots.io import atomic_write_csv  # noqa: PLC0415
        atomic_write_csv(df, path, float_format="%.9f")
    else:
        raise TableFileError(f"{path}: the table is written as .csv or .parquet")


def read_table_file(path: str | Path) -> pd.DataFrame:
    path = Path(path)
    if not path.exists():
        raise TableFileError(f"{path}: no such file")
    if path.suffix == ".parquet":
        try:
            return pd.read_parquet(path)
        except ImportError:
            raise TableFileError(f"{path}: reading Parquet needs pyarrow (pip install 'robot-compensation[parquet]')") from None
    try:
        return pd.read_csv(path)
    except (pd.errors.ParserError, pd.errors.EmptyDataError, UnicodeDecodeError) as exc:
        raise TableFileError(f"{path}: not a readable CSV table ({str(exc).splitlines()[0]})") from None


@dataclass
class Lookup:
    joint_correction: np.ndarray  # (N, n) rad: add to the nominal command
    cartesian_correction: np.ndarray  # (N, 3) m: virtual target - target (Cartesian table) / error (joint table)
    inside: np.ndarray  # (N,) the point lies inside the grid (outside: nearest-edge extrapolation is not done: NaN)


class TableInterpolator:
    """Linear interpolation of a compensation table (``load(path)`` builds one)."""

    def __init__(self, df: pd.DataFrame, origin: str = "<table>"):
        from scipy.interpolate import RegularGridInterpolator  # noqa: PLC0415
        self.origin = origin
        if {"x_mm", "y_mm", "z_mm"} <= set(df.columns):
            self.kind = "cartesian"
            coords = ["x_mm", "y_mm", "z_mm"]
            scale = 1e-3
        elif "q1_deg" in df.columns and "dq1_deg" in df.columns:
            self.kind = "joint"
            coords = sorted([c for c in df.columns if c.startswith("q") and c.endswith("_deg") and c[1:-4].isdigit()],
                            key=lambda c: int(c[1:-4]))
            scale = np.pi / 180.0
        else:
            raise TableFileError(f"{origin}: not a compensation table (no x_mm, y_mm, z_mm or q*_deg grid columns)")
        dq_cols = sorted([c for c in df.columns if c.startswith("dq") and c.endswith("_deg")], key=lambda c: int(c[2:-4]))
        if not dq_cols:
            raise TableFileError(f"{origin}: no dq*_deg columns")
        self.n = len(dq_cols)
        axes = [np.unique(df[c].to_numpy(dtype=float)) for c in coords]
        shape = tuple(len(a) for a in axes)
        if int(np.prod(shape)) != len(df):
            raise TableFileError(f"{origin}: the rows do not form a regular grid ({len(df)} rows, axes {shape})")
        order = np.lexsort([df[c].to_numpy(dtype=float) for c in coords[::-1]])
        values = np.concatenate([np.deg2rad(df[dq_cols].to_numpy(dtype=float)),
                                 df[["dx_mm", "dy_mm", "dz_mm"]].to_numpy(dtype=float) * 1e-3], axis=1)[order]
        if "status" in df.columns:
            values[(df["status"].to_numpy()[order] != "ok")] = np.nan
        self.axes = [a * scale for a in axes]
        self.orientation = None
        if self.kind == "cartesian" and {"qw", "qx", "qy", "qz"} <= set(df.columns):
            self.orientation = quaternion_wxyz_to_matrix(df[["qw", "qx", "qy", "qz"]].to_numpy(dtype=float)[0])
        self._interp = RegularGridInterpolator(self.axes, values.reshape(shape + (values.shape[1],)),
                                               bounds_error=False, fill_value=np.nan)

    def __call__(self, x: np.ndarray) -> Lookup:
        x = np.asarray(x, dtype=float)
        if self.kind == "cartesian":
            pts = x[:, :3, 3] if x.ndim == 3 else np.atleast_2d(x)
        else:
            pts = np.atleast_2d(x)
        v = self._interp(pts)
        inside = np.all(np.isfinite(v), axis=1)
        return Lookup(joint_correction=v[:, :self.n], cartesian_correction=v[:, self.n:], inside=inside)


def load(path: str | Path) -> TableInterpolator:
    """The interpolator of a table written by ``compensate table`` (CSV or Parquet)."""
    return TableInterpolator(read_table_file(path), str(path))
