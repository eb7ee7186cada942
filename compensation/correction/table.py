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
for a joint table. The work is cut in chunks of ``chunk`` nodes that run in this process and
processes forked from it (run_chunks; joblib's spawned workers where the platform cannot
fork), or on a Dask cluster (``scheduler``: the address of a dask.distributed scheduler;
dask is an optional dependency, imported only then).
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
    # "1 process", "N forked processes" (N processes: this one and N - 1 forked from it), "joblib x N"
    # (no fork) or "dask <address> (N workers)"
    workers: str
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


def _call(function, shared: tuple, chunks: list[tuple], i: int):
    """function(*shared, *chunks[i]); an exception leaves with a note naming the chunk (and the process)."""
    try:
        return function(*shared, *chunks[i])
    except Exception as exc:
        import os  # noqa: PLC0415
        exc.add_note(f"run_chunks: in chunk {i} of {len(chunks)} (chunks counted from 0), process {os.getpid()}")
        raise


def _gathered(parts: list, rows) -> dict:
    """The chunks' results (dicts of arrays, rows[i] rows each) concatenated key by key, in order."""
    for i, (part, n) in enumerate(zip(parts, rows)):
        if not isinstance(part, dict) or any(len(v) != n for v in part.values()):
            raise ValueError(f"run_chunks: chunk {i} did not return a dict of arrays of {n} rows each")
    return {k: np.concatenate([part[k] for part in parts]) for k in parts[0]}


def _shared_outputs(sample: dict, total: int) -> dict:
    """Arrays of ``total`` rows laid out like the dict of arrays ``sample`` (its dtypes, its shapes
    after the first axis), in one anonymous shared mapping: forked processes write into them and
    this one reads them, nothing pickled or concatenated."""
    import mmap  # noqa: PLC0415
    layout, size = [], 0
    for key, value in sample.items():
        value = np.asarray(value)
        shape = (total,) + value.shape[1:]
        layout.append((key, value.dtype, shape, size))
        size += -(-int(np.prod(shape)) * value.dtype.itemsize // 64) * 64  # each array on 64 bytes
    buffer = mmap.mmap(-1, max(size, 1))  # MAP_SHARED | MAP_ANONYMOUS: the fork keeps it shared
    return {key: np.frombuffer(buffer, dtype, int(np.prod(shape)), offset).reshape(shape)
            for key, dtype, shape, offset in layout}


def _put(out: dict, part, begin: int, end: int, i: int) -> None:
    """Chunk i's result (a dict of arrays) into rows begin:end of the shared outputs."""
    if not isinstance(part, dict) or part.keys() != out.keys():
        raise ValueError(f"run_chunks: chunk {i} returned {sorted(part) if isinstance(part, dict) else type(part).__name__},"
                         f" the warm-up chunk {sorted(out)}")
    for key, value in part.items():
        value = np.asarray(value)
        if value.dtype != out[key].dtype or value.shape != (end - begin,) + out[key].shape[1:]:
            raise ValueError(f"run_chunks: chunk {i}'s {key!r} is {value.dtype} {value.shape}, expected "
                             f"{out[key].dtype} {(end - begin,) + out[key].shape[1:]} (the warm-up chunk's layout)")
        out[key][begin:end] = value


class _ForkedRun:
    """run_chunks() on this process and jobs - 1 processes forked from it (Linux).

    The chunks are handed out one at a time from a counter in shared memory, so a process that
    finishes early takes the next. Gathered results (``rows``) are written straight into
    shared arrays laid out by the warm-up chunk's result (_shared_outputs); other results come
    back pickled through a pipe once a worker is done. The first exception stops the hand-out
    and is raised here with a note naming its chunk; a worker that dies is named with the chunk
    it had taken; every worker is joined on every path (no zombies), the others stopped first
    after a failure."""

    def __init__(self, function, shared: tuple, chunks: list[tuple], jobs: int, warm_up: tuple | None, rows):
        import mmap  # noqa: PLC0415
        import multiprocessing  # noqa: PLC0415
        self.function, self.shared, self.chunks, self.jobs = function, shared, chunks, jobs
        self.ctx = multiprocessing.get_context("fork")
        sample = function(*shared, *warm_up) if warm_up is not None else None
        self.out = None
        if rows is not None:
            if not isinstance(sample, dict):
                raise ValueError("run_chunks: gathered results (rows) on forked processes need a warm_up chunk "
                                 "returning a dict of arrays (it lays out the shared outputs)")
            self.bounds = np.concatenate([[0], np.cumsum(rows, dtype=np.int64)])
            self.out = _shared_outputs(sample, int(self.bounds[-1]))
        # [next chunk, stop, the chunk each process took last (-1: none yet)]
        self.control = np.frombuffer(mmap.mmap(-1, 8 * (2 + jobs)), dtype=np.int64)
        self.control[2:] = -1
        self.lock = self.ctx.Lock()

    def take(self, me: int) -> int | None:
        with self.lock:
            i = int(self.control[0])
            if self.control[1] or i >= len(self.chunks):
                return None
            self.control[0] = i + 1
        self.control[2 + me] = i
        return i

    def work(self, me: int) -> dict:
        """Chunks until none is left (or a process failed); the results not gathered, by chunk."""
        done = {}
        while (i := self.take(me)) is not None:
            part = _call(self.function, self.shared, self.chunks, i)
            if self.out is None:
                done[i] = part
            else:
                _put(self.out, part, int(self.bounds[i]), int(self.bounds[i + 1]), i)
        return done

    def child(self, me: int, conn) -> None:
        import traceback  # noqa: PLC0415
        try:
            conn.send(("done", self.work(me)))
        except BaseException as exc:  # noqa: BLE001 - every failure goes back to the parent
            self.control[1] = 1
            exc.add_note("worker traceback:\n" + traceback.format_exc().rstrip())
            try:
                conn.send(("failed", exc))
            except Exception:  # noqa: BLE001 - an exception that does not pickle goes back as text
                conn.send(("failed", RuntimeError(f"{type(exc).__name__}: {exc}\n" + "\n".join(exc.__notes__))))
        finally:
            conn.close()

    def run(self) -> list | dict:
        workers, finished = [], False
        try:
            for me in range(1, self.jobs):
                receive, send = self.ctx.Pipe(duplex=False)
                process = self.ctx.Process(target=self.child, args=(me, send), name=f"run_chunks-{me}")
                process.start()
                send.close()
                workers.append((process, receive))
            results = self.work(0)
            for me, (process, receive) in enumerate(workers, start=1):
                results.update(self._result_of(me, process, receive))
            finished = True
        finally:
            if not finished:
                self.control[1] = 1  # no more chunks handed out
            for process, receive in workers:
                if not finished and process.is_alive():
                    process.terminate()  # a failure elsewhere: the rest of its work is not wanted
                process.join()
                receive.close()
        return self.out if self.out is not None else [results[i] for i in range(len(self.chunks))]

    def _result_of(self, me: int, process, receive) -> dict:
        try:
            status, payload = receive.recv()
        except EOFError:
            process.join()
            taken = int(self.control[2 + me])
            where = f"in chunk {taken} of {len(self.chunks)}" if taken >= 0 else "before it took a chunk"
            raise RuntimeError(f"run_chunks: worker process {process.pid} died (exit code {process.exitcode}) "
                               f"{where}") from None
        if status == "failed":
            raise payload
        return payload


def run_chunks(function, chunks: list[tuple], jobs: int = 1, scheduler: str | None = None, shared: tuple = (),
               warm_up: tuple | None = None, rows: list[int] | None = None):
    """[function(*shared, *args) for args in chunks], on a Dask cluster (``scheduler``: the
    address of a dask.distributed scheduler), in ``jobs`` processes (negative: joblib's
    convention, -1 one a core), or in this process; returns (the results, a label of where they
    ran). ``shared`` (the models) goes to each Dask worker once (scattered, broadcast) instead of
    with every chunk. ``rows``: function returns a dict of arrays of rows[i] rows for chunk i; the
    results are then one dict of arrays, the chunks' rows concatenated in order.

    Where the platform can fork (Linux), this process runs chunks itself and jobs - 1 processes
    forked from it run the others (_ForkedRun): they start in milliseconds with every module
    already imported, and read the models and the chunks' arrays from this process' memory (copy
    on write, nothing pickled on the way in); gathered results come back through shared memory
    (nothing pickled on the way out either). BLAS is kept to one thread (threadpoolctl), so
    that jobs processes do not run jobs x cores BLAS threads. Without fork (Windows, macOS'
    default), joblib's loky workers (spawned, the arguments pickled) take the chunks.

    Why not loky everywhere: a spawned worker imports numpy, scipy, pandas and this package
    again (0.7-0.9 s measured on the 2-core reference machine, the order of a whole
    100 000-node table), which is why the chunks ran no faster on two processes than on one.

    ``warm_up``: a chunk of a row or two, run in this process before the fork, so that the
    compiled kernels (numba: loaded from their cache, or compiled on a fresh install) are
    loaded once here and inherited, not once in every worker (0.45 s each from the cache,
    half a minute each on a clean install); with ``rows``, its result lays out the shared
    outputs (needed on the fork path).

    An exception in a chunk reaches the caller as itself, with a note naming the chunk."""
    if rows is not None and len(rows) != len(chunks):
        raise ValueError(f"run_chunks: {len(rows)} row counts for {len(chunks)} chunks")
    finish = (lambda parts: _gathered(parts, rows)) if rows is not None else (lambda parts: parts)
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
            return finish(client.gather(futures)), f"dask {scheduler} ({n_workers} workers)"
    if jobs < 0:  # joblib's convention: -1 every core, -2 all but one, ...
        import os  # noqa: PLC0415
        jobs = max(1, (os.cpu_count() or 1) + 1 + int(jobs))
    jobs = min(int(jobs), len(chunks))
    if jobs <= 1:
        return finish([_call(function, shared, chunks, i) for i in range(len(chunks))]), "1 process"
    import multiprocessing  # noqa: PLC0415

    from threadpoolctl import threadpool_limits  # noqa: PLC0415
    if "fork" not in multiprocessing.get_all_start_methods():
        from joblib import Parallel, delayed  # noqa: PLC0415
        out = Parallel(n_jobs=jobs, backend="loky")(delayed(function)(*shared, *args) for args in chunks)
        return finish(out), f"joblib x {jobs}"
    # the limit is set before the fork, so that the workers inherit one BLAS thread
    with threadpool_limits(limits=1):
        return _ForkedRun(function, shared, chunks, jobs, warm_up, rows).run(), f"{jobs} forked processes"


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
    targets = _posed_grid(F, R, p)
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
    res, workers = run_chunks(_chunk_cartesian_seeded, chunks, jobs, scheduler, shared=(model, controller),
                              warm_up=(targets[:2], seed_q), rows=[len(c[0]) for c in chunks])
    seconds = time.perf_counter() - t0
    quat = matrix_to_quaternion_wxyz(R)
    df = _table_frame({"x_mm": p[:, 0] * 1e3, "y_mm": p[:, 1] * 1e3, "z_mm": p[:, 2] * 1e3,
                       "qw": quat[0], "qx": quat[1], "qy": quat[2], "qz": quat[3]}, res, controller.n_joints)
    _flag_region(df, model, res["q_cor"])
    out = TableResult(frame=df, kind="cartesian", seconds=seconds, chunks=len(chunks), workers=workers)
    if holdout:
        rng = np.random.default_rng(seed)
        lo, hi = np.array([a[0] for a in axes]), np.array([a[-1] for a in axes])
        ph = rng.uniform(lo, hi, size=(holdout, 3))
        th = _posed_grid(F, R, ph)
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
    res, workers = run_chunks(_chunk_joint, chunks, jobs, scheduler, shared=(model, controller),
                              warm_up=(q[:2],), rows=[len(c[0]) for c in chunks])
    seconds = time.perf_counter() - t0
    df = _table_frame({f"q{i + 1}_deg": np.rad2deg(q[:, i]) for i in range(q.shape[1])}, res, controller.n_joints,
                      nominal_columns=False)
    _flag_region(df, model, res["q_cor"])
    out = TableResult(frame=df, kind="joint", seconds=seconds, chunks=len(chunks), workers=workers)
    if holdout:
        rng = np.random.default_rng(seed)
        qh = rng.uniform(lo, hi, size=(holdout, len(lo)))
        out.holdout = _holdout(model, controller, TableInterpolator(df), tool_pose(controller, qh), qh, joint=True)
    return out


def _posed_grid(F: np.ndarray, R: np.ndarray, p: np.ndarray) -> np.ndarray:
    """(n, 4, 4) poses F @ [R p; 0 1] of grid points p (n, 3) with one orientation R: the rotation
    is the same for every node, so it is made once and the points are moved as an (n, 3) product
    (the stacked 4 x 4 products took 32 ms on 250,000 nodes, this takes a few)."""
    out = np.empty((len(p), 4, 4))
    out[:] = F @ make_transform(R, np.zeros(3))
    out[:, :3, 3] = p @ F[:3, :3].T + F[:3, 3]
    return out


def _table_frame(grid_columns: dict, res: dict, n: int, nominal_columns: bool = True) -> pd.DataFrame:
    """The table's frame: the grid's columns, then the results gathered from the chunks (nominal
    command, joint correction, position error, status). The numeric columns are written into one
    column-major array that the frame takes as its block without a copy (a frame built from a dict
    of columns stacked them into that block: 40 ms of the 250,000-node table, on one core)."""
    names = list(grid_columns)
    names += [f"qnom{i + 1}_deg" for i in range(n)] if nominal_columns else []
    names += [f"dq{i + 1}_deg" for i in range(n)] + [f"d{a}_mm" for a in "xyz"]
    rows = len(res["ok"])
    block = np.empty((rows, len(names)), order="F")
    for k, column in enumerate(grid_columns.values()):
        block[:, k] = column
    k = len(grid_columns)
    if nominal_columns:
        np.rad2deg(res["q_nom"], out=block[:, k:k + n])
        k += n
    np.rad2deg(res["q_cor"] - res["q_nom"], out=block[:, k:k + n])
    np.multiply(res["dxyz"], 1e3, out=block[:, k + n:k + n + 3])
    df = pd.DataFrame(block, columns=names, copy=False)
    # the same words as np.where(ok, "ok", "refused") gave, without a new str object per node
    df["status"] = np.array(["refused", "ok"], dtype=object)[np.asarray(res["ok"], dtype=np.intp)]
    return df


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
