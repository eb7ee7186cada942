"""Compensation tables: grids, CSV/Parquet files, the interpolator, held-out error, chunks."""
import builtins
import importlib.util
import os
import time
from pathlib import Path

import numpy as np
import pandas as pd
import pytest
from click.testing import CliRunner

from compensation.cli import cli
from compensation.correction.targets import correct_targets
from compensation.correction.table import TableFileError, cartesian_table, joint_table, load, run_chunks, write_table
from robots.description import load_robot, save_robot
from robots.error_model import ErrorTerms, with_error_terms
from robots.kinematics import tool_pose
from robots.transforms import make_transform, rpy_to_matrix


@pytest.fixture(scope="module")
def robots():
    nominal = load_robot("kuka_kr6_r900").replace(tool=make_transform(np.eye(3), [0.03, 0.02, 0.12]))
    rng = np.random.default_rng(3)
    model = nominal.replace(a=nominal.a + rng.normal(0, 3e-4, 6), d=nominal.d + rng.normal(0, 3e-4, 6),
                            theta_offset=nominal.theta_offset + rng.normal(0, 5e-4, 6))
    terms = ErrorTerms(compliance=np.deg2rad([0.02, 0.03, 0.03, 0.2, 0.2, 0.3]) * 1e-3,
                       gear=rng.normal(0, 1e-4, (6, 4)))
    return with_error_terms(model, terms), nominal


BOX = (0.45, 0.60, -0.10, 0.10, 0.25, 0.40)


def test_cartesian_table_interpolates_the_exact_correction(robots, tmp_path):
    model, nominal = robots
    res = cartesian_table(model, nominal, BOX, 0.025, np.deg2rad([180, 0, 0]), holdout=100)
    df = res.frame
    assert len(df) == 7 * 9 * 7 and (df["status"] == "ok").all()
    h = res.holdout
    assert h["points"] == 100 and h["position_error_mm"]["max"] < 0.005
    for path in (tmp_path / "t.csv", tmp_path / "t.parquet"):
        write_table(df, path)
        table = load(path)
        assert table.kind == "cartesian"
        # at random points: interpolated joint correction against the exact one
        rng = np.random.default_rng(1)
        p = rng.uniform(np.array(BOX[::2]), np.array(BOX[1::2]), (50, 3))
        T = make_transform(np.broadcast_to(rpy_to_matrix(np.deg2rad([180, 0, 0])), (50, 3, 3)), p)
        look = table(T)
        assert look.inside.all()
        exact = correct_targets(model, nominal, T, np.deg2rad([0, -60, 100, 0, 50, 0]))
        assert np.max(np.abs(look.joint_correction - (exact.q_corrected - exact.q_nominal))) < np.deg2rad(1e-3)
        assert np.max(np.abs(look.cartesian_correction - (exact.virtual_target[:, :3, 3] - p))) < 5e-6
        outside = table(np.array([[2.0, 0.0, 0.3]]))
        assert not outside.inside[0]


def test_joint_table_and_parallel_chunks_agree(robots):
    model, nominal = robots
    q_job = np.deg2rad([[0, -60, 100, 0, 50, 0], [6, -55, 95, 3, 45, 4]])
    one = joint_table(model, nominal, q_job, np.deg2rad(3.0), np.deg2rad(1.0), chunk=500, jobs=1, holdout=50)
    two = joint_table(model, nominal, q_job, np.deg2rad(3.0), np.deg2rad(1.0), chunk=500, jobs=2, holdout=0)
    assert one.chunks > 1 and two.workers == "2 forked processes"
    pd.testing.assert_frame_equal(one.frame, two.frame)  # the same arithmetic, whichever process runs a chunk
    assert one.holdout["position_error_mm"]["max"] < 0.01
    # the joint correction keeps the nominal pose: nominal FK of (q + dq) equals nominal FK of q? no:
    # the calibrated model at q + dq reaches the nominal pose of q
    from compensation.correction.models import CalibratedModel
    q = np.deg2rad(one.frame[[f"q{i}_deg" for i in range(1, 7)]].to_numpy()[:20])
    dq = np.deg2rad(one.frame[[f"dq{i}_deg" for i in range(1, 7)]].to_numpy()[:20])
    assert np.allclose(CalibratedModel(model).pose(q + dq)[:, :3, 3], tool_pose(nominal, q)[:, :3, 3], atol=1e-6)


def test_cartesian_table_is_the_same_on_forked_and_spawned_workers(robots, monkeypatch):
    """Two forked workers (the models and arrays inherited, seeding in the chunks), and, where
    the platform cannot fork, joblib's spawned workers: the table of one process, exactly."""
    import multiprocessing

    model, nominal = robots
    rpy = np.deg2rad([180, 0, 0])
    one = cartesian_table(model, nominal, BOX, 0.025, rpy, chunk=100, holdout=0)
    forked = cartesian_table(model, nominal, BOX, 0.025, rpy, chunk=100, jobs=2, holdout=0)
    assert one.chunks == 5 and one.workers == "1 process" and forked.workers == "2 forked processes"
    pd.testing.assert_frame_equal(one.frame, forked.frame)
    monkeypatch.setattr(multiprocessing, "get_all_start_methods", lambda: ["spawn"])
    spawned = cartesian_table(model, nominal, BOX, 0.025, rpy, chunk=100, jobs=2, holdout=0)
    assert spawned.workers == "joblib x 2"
    pd.testing.assert_frame_equal(one.frame, spawned.frame)


def test_nodes_out_of_reach_are_refused_in_the_status_column(robots):
    """A box reaching past the arm: the status column says refused exactly where the exact correction
    of the node fails, ok elsewhere; the same table, bit for bit, on one process and on two (a refused
    node's numbers depend on the chunk it was solved in, so the chunks must not depend on the processes)."""
    model, nominal = robots
    rpy = np.deg2rad([180, 0, 0])
    box = (0.45, 1.25, -0.10, 0.10, 0.25, 0.40)
    one = cartesian_table(model, nominal, box, 0.1, rpy, chunk=20, holdout=0)
    two = cartesian_table(model, nominal, box, 0.1, rpy, chunk=20, jobs=2, holdout=0)
    status = one.frame["status"].to_numpy()
    assert set(status) == {"ok", "refused"}
    assert one.frame.equals(two.frame)
    p = one.frame[["x_mm", "y_mm", "z_mm"]].to_numpy() * 1e-3
    T = make_transform(np.broadcast_to(rpy_to_matrix(rpy), (len(p), 3, 3)), p)
    q_start = one.frame[[f"qnom{i}_deg" for i in range(1, 7)]].to_numpy()
    exact = correct_targets(model, nominal, T, np.deg2rad(q_start))
    np.testing.assert_array_equal(status == "ok", exact.ok)


def test_a_failing_chunk_fails_the_table_with_its_own_error():
    def boom(x):  # a local function: the forked workers inherit it, nothing is pickled
        if x == 2:
            raise ValueError(f"chunk {x} is bad")
        return x

    assert run_chunks(boom, [(1,), (3,)], jobs=2) == ([1, 3], "2 forked processes")
    assert run_chunks(boom, [(1,), (3,)], jobs=-1)[0] == [1, 3]  # joblib's -1: one a core
    with pytest.raises(ValueError, match="chunk 2 is bad"):
        run_chunks(boom, [(1,), (2,), (3,)], jobs=2)


def _children() -> set[int]:
    """The processes whose parent is this one (zombies included), from /proc."""
    me, found = os.getpid(), set()
    for stat in Path("/proc").glob("[0-9]*/stat"):
        try:
            if int(stat.read_text().rsplit(")", 1)[1].split()[1]) == me:
                found.add(int(stat.parent.name))
        except (OSError, IndexError, ValueError):
            continue
    return found


def _in_parent_wait_for(marker: Path) -> None:
    """In the calling process: wait until a forked worker has written ``marker`` (it took a chunk)."""
    t0 = time.monotonic()
    while not marker.exists():
        assert time.monotonic() - t0 < 60, "no forked worker took a chunk"
        time.sleep(0.005)


@pytest.mark.skipif(not hasattr(os, "fork"), reason="the forked path needs fork")
def test_a_failing_chunk_is_named_and_no_worker_is_left_behind(tmp_path):
    """A chunk's exception, in this process or in a forked worker, reaches the caller as itself with
    a note naming the chunk; a worker that dies is named with its chunk; after every run, success
    or failure, no worker process is left (running or zombie)."""
    before = _children()
    parent = os.getpid()
    for where in ("parent", "worker"):
        marker = tmp_path / f"{where}.taken"

        def fails(x, where=where, marker=marker):
            if os.getpid() != parent:
                marker.touch()
                if where == "worker":
                    raise KeyError(f"bad row in chunk argument {x}")
                time.sleep(0.05)
                return x
            _in_parent_wait_for(marker)
            if where == "parent":
                raise KeyError(f"bad row in chunk argument {x}")
            return x

        with pytest.raises(KeyError, match="bad row in chunk argument") as info:
            run_chunks(fails, [(k,) for k in range(4)], jobs=2)
        notes = "\n".join(info.value.__notes__)
        assert f"in chunk {info.value.args[0].split()[-1]} of 4" in notes
        assert ("worker traceback" in notes) == (where == "worker")
        assert _children() <= before

    marker = tmp_path / "died.taken"

    def dies(x):
        if os.getpid() != parent:
            marker.touch()
            os._exit(3)
        _in_parent_wait_for(marker)
        return x

    with pytest.raises(RuntimeError, match=r"worker process \d+ died \(exit code 3\) in chunk [0-3] of 4"):
        run_chunks(dies, [(k,) for k in range(4)], jobs=2)
    assert _children() <= before
    assert run_chunks(lambda x: x * 2, [(k,) for k in range(5)], jobs=2) == ([0, 2, 4, 6, 8], "2 forked processes")
    assert _children() <= before


def test_gathered_chunks_come_back_in_order_and_a_wrong_layout_is_named():
    """rows: the chunks' dicts of arrays gathered in chunk order, through shared memory on the forked
    path, by concatenation in one process; a chunk whose arrays differ from the warm-up's is named."""
    def part(a, b):
        return {"x": np.arange(a, b, dtype=float)[:, None] * [1.0, -1.0], "ok": np.arange(a, b) % 3 == 0}

    bounds = [(a, min(a + 64, 1000)) for a in range(0, 1000, 64)]
    chunks = bounds
    rows = [b - a for a, b in bounds]
    one, label1 = run_chunks(part, chunks, jobs=1, rows=rows)
    two, label2 = run_chunks(part, chunks, jobs=2, rows=rows, warm_up=(0, 2))
    assert (label1, label2) == ("1 process", "2 forked processes")
    np.testing.assert_array_equal(two["x"][:, 0], np.arange(1000.0))
    np.testing.assert_array_equal(two["x"], one["x"])
    np.testing.assert_array_equal(two["ok"], np.arange(1000) % 3 == 0)
    assert two["ok"].dtype == bool

    def wrong(a, b):
        out = part(a, b)
        if a >= 500:
            out["ok"] = out["ok"].astype(int)
        return out

    k = next(i for i, (a, _) in enumerate(bounds) if a >= 500)
    with pytest.raises(ValueError, match=f"chunk {k}'s 'ok' is int64 .* expected bool"):
        run_chunks(wrong, chunks, jobs=2, rows=rows, warm_up=(0, 2))


def test_table_on_a_dask_local_cluster_is_identical(robots):
    """The chunks run on a Dask LocalCluster (two worker processes, the models scattered once)
    and give exactly the table of one process."""
    distributed = pytest.importorskip("dask.distributed", reason="dask[distributed] is not installed")
    model, nominal = robots
    rpy = np.deg2rad([180, 0, 0])
    one = cartesian_table(model, nominal, BOX, 0.05, rpy, chunk=10, holdout=0)
    with distributed.LocalCluster(n_workers=2, threads_per_worker=1, processes=True, dashboard_address=None,
                                  host="127.0.0.1") as cluster:
        on_dask = cartesian_table(model, nominal, BOX, 0.05, rpy, chunk=10, holdout=0, scheduler=cluster.scheduler_address)
    assert one.chunks > 2 and on_dask.workers.startswith("dask tcp://127.0.0.1") and "(2 workers)" in on_dask.workers
    pd.testing.assert_frame_equal(one.frame, on_dask.frame)


def test_dask_and_parquet_errors_are_one_line(monkeypatch, tmp_path, robots):
    if importlib.util.find_spec("dask") is None:
        with pytest.raises(TableFileError, match="dask"):
            run_chunks(len, [([1],)], scheduler="tcp://127.0.0.1:1")
    else:
        with pytest.raises(TableFileError, match="no Dask scheduler answers"):
            run_chunks(len, [([1],)], scheduler="tcp://127.0.0.1:1")
    real_import = builtins.__import__

    def no_pyarrow(name, *args, **kwargs):
        if name.startswith("pyarrow"):
            raise ImportError("no pyarrow")
        return real_import(name, *args, **kwargs)

    monkeypatch.setattr(builtins, "__import__", no_pyarrow)
    with pytest.raises(TableFileError, match=r"pyarrow.*\[parquet\]"):
        write_table(cartesian_table(*robots, BOX, 0.1, np.deg2rad([180, 0, 0]), holdout=0).frame, tmp_path / "t.parquet")


def test_table_command(robots, tmp_path):
    model, nominal = robots
    save_robot(model, tmp_path / "m.yaml")
    save_robot(nominal, tmp_path / "n.yaml")
    out = tmp_path / "t.csv"
    result = CliRunner().invoke(cli, ["table", "--model", str(tmp_path / "m.yaml"), "--nominal", str(tmp_path / "n.yaml"),
                                      "--box", "450,600,-100,100,250,400", "--step", "50", "--out", str(out),
                                      "--jobs", "1", "--holdout", "20"])
    assert result.exit_code == 0, result.output
    assert "interpolation error on 20 held-out points" in result.output
    assert load(out).kind == "cartesian"


def test_table_flags_nodes_outside_the_models_calibrated_joint_ranges(robots, tmp_path):
    """Like predict and correct: a node whose corrected command leaves the calibration data's joint
    ranges is flagged (outside_region = 1), the others not; a model without a region gets no column."""
    model, nominal = robots
    q_job = np.deg2rad([[0, -60, 100, 0, 50, 0], [6, -55, 95, 3, 45, 4]])
    plain = joint_table(model, nominal, q_job, np.deg2rad(3.0), np.deg2rad(1.0), chunk=500, holdout=0)
    assert "outside_region" not in plain.frame.columns
    calibrated = model.copy()
    # calibrated on q1 in [0, 3] deg only: the grid spans q1 -1 .. 7 deg
    calibrated.extras["calibration"] = {"region": {"q_min_deg": [0.0, -90, 0, -180, -180, -180],
                                                   "q_max_deg": [3.0, 0, 180, 180, 180, 180]}}
    res = joint_table(calibrated, nominal, q_job, np.deg2rad(3.0), np.deg2rad(1.0), chunk=500, holdout=0)
    q1 = res.frame["q1_deg"].to_numpy() + res.frame["dq1_deg"].to_numpy()  # the corrected command's q1
    expected = ((q1 < 0.0) | (q1 > 3.0)).astype(int)
    assert 0 < expected.sum() < len(expected)
    np.testing.assert_array_equal(res.frame["outside_region"].to_numpy(), expected)
    save_robot(calibrated, tmp_path / "m.yaml")
    save_robot(nominal, tmp_path / "n.yaml")
    result = CliRunner().invoke(cli, ["table", "--model", str(tmp_path / "m.yaml"), "--nominal", str(tmp_path / "n.yaml"),
                                      "--box", "450,600,-100,100,250,400", "--step", "50", "--out", str(tmp_path / "t.csv"),
                                      "--jobs", "1", "--holdout", "0"])
    assert result.exit_code == 0, result.output
    df = pd.read_csv(tmp_path / "t.csv")
    q = df[[f"qnom{i}_deg" for i in range(1, 7)]].to_numpy() + df[[f"dq{i}_deg" for i in range(1, 7)]].to_numpy()
    region = calibrated.extras["calibration"]["region"]
    outside = np.any((q < region["q_min_deg"]) | (q > region["q_max_deg"]), axis=1)
    np.testing.assert_array_equal(df["outside_region"].to_numpy(), outside.astype(int))
    assert df["outside_region"].any() and "grid nodes lie outside the joint ranges" in result.output
