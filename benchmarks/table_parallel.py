"""Compensation table: two worker processes against one, in the same run.

    python benchmarks/table_parallel.py [--nodes 250000] [--repeats 3] [--jobs 2]

On the calibrated-style KR 210 model of benchmarks/correction.py, a Cartesian table
(compensation.correction.table.cartesian_table, seeding and correction in the chunks) in one
process and on ``jobs`` processes (run_chunks: this one and jobs - 1 forked from it, the
results written into shared memory), in turn (A B B A ...),
after one untimed first run (it loads the compiled kernels, or compiles them on a clean
checkout: its seconds are printed apart and excluded), and, once,
with joblib's spawned loky workers (the pre-fork path, which the table still takes where the
platform cannot fork). For each run: the seconds of the chunks with their results gathered
(TableResult.seconds; the one-process run concatenates its chunks' results inside this figure,
which runs 1-7, before the shared-memory results, left outside), the whole call, and the CPU
seconds of this process and of its children, so that a slow parallel run can be told apart
from a busy machine (other users' load takes the second core: the CPU seconds stay the same,
the wall seconds do not). Prints the speedup of each pair, their median, the ratio of the CPU
seconds (1-process CPU / parallel CPU: near 1 when the parallel runs add no work of their
own, no imports or pickling), and whether every table equals the one-process table exactly.
With k other busy processes on 2 cores, a fair scheduler gives one process min(1, 2/(k+1))
of a core and two min(2, 4/(k+2)): the speedup is bounded by 1.5 x at k = 2, 2 x at k = 0.
Results go to benchmarks/results/table_parallel.txt.
"""
from __future__ import annotations

import argparse
import multiprocessing
import os
import platform
import resource
import sys
import time

from table_common import RESULTS, table_case, write_results

import numpy as np

from compensation.correction.table import cartesian_table


def _cpu() -> tuple[float, float]:
    me = resource.getrusage(resource.RUSAGE_SELF)
    kids = resource.getrusage(resource.RUSAGE_CHILDREN)
    return me.ru_utime + me.ru_stime, kids.ru_utime + kids.ru_stime


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--nodes", type=int, default=250_000)
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--jobs", type=int, default=2)
    ap.add_argument("--chunk", type=int, default=20000,
                    help="grid nodes per chunk (compensate table's default; 0: two chunks a worker)")
    ap.add_argument("--out", default=str(RESULTS / "table_parallel.txt"))
    args = ap.parse_args(argv)

    case = table_case(args.nodes)
    model, controller, side, step, nodes = case.model, case.controller, case.side, case.step, case.nodes
    # compensate table's own default (20,000 nodes): a dozen chunks on the default grid, so that a
    # worker that draws the fast (unreachable) chunks takes more of them; two chunks a worker left
    # one worker idle at the end (1.60x against 1.79x at 16 chunks on the quiet machine, 2026-12-18)
    chunk = args.chunk or -(-nodes // (2 * args.jobs))

    def run(jobs: int):
        cpu0, kids0 = _cpu()
        t0 = time.perf_counter()
        res = cartesian_table(model, controller, case.box, step, case.rpy, chunk=chunk, jobs=jobs, holdout=0,
                              frame=controller.base)
        whole = time.perf_counter() - t0
        cpu1, kids1 = _cpu()
        return res, whole, (cpu1 - cpu0) + (kids1 - kids0)

    lines = [f"# compensation table, {args.jobs} processes against 1 ({platform.node()}, {os.cpu_count()} cores, "
             f"Python {platform.python_version()}, numpy {np.__version__}, BLAS 1 thread)",
             f"{nodes} nodes ({side}^3, step {step * 1e3:.2f} mm), chunks of {chunk}; load average at the start "
             f"{os.getloadavg()[0]:.2f} (other users' work takes cores too)"]
    print("\n".join(lines), flush=True)
    reference, first, _ = run(1)  # warm-up, and the table every run is compared with
    lines.append(f"first run (loads the compiled kernels from their cache, or compiles them; excluded from the "
                 f"timings): {first:.2f} s")
    print(lines[-1], flush=True)
    ratios, ratios_whole, eff, identical = [], [], [], True
    for r in range(args.repeats):
        order = (1, args.jobs) if r % 2 == 0 else (args.jobs, 1)
        got = {}
        for jobs in order:
            res, whole, cpu = run(jobs)
            got[jobs] = (res, whole, cpu)
            identical &= res.frame.equals(reference.frame)
        (r1, w1, c1), (r2, w2, c2) = got[1], got[args.jobs]
        ratios.append(r1.seconds / r2.seconds)
        ratios_whole.append(w1 / w2)
        eff.append(c1 / c2)
        line = (f"pair {r + 1}: 1 process {r1.seconds:.2f} s ({r1.chunks} chunks; whole call {w1:.2f} s, CPU {c1:.2f} s); "
                f"{r2.workers} {r2.seconds:.2f} s ({r2.chunks} chunks; whole call {w2:.2f} s, CPU {c2:.2f} s): "
                f"speedup {ratios[-1]:.2f} x (whole call {ratios_whole[-1]:.2f} x); load average {os.getloadavg()[0]:.2f}")
        print(line, flush=True)
        lines.append(line)
    # the pre-fork path, once: joblib's spawned workers (imports and pickled arguments in every worker)
    from joblib.externals.loky import get_reusable_executor  # noqa: PLC0415
    forkable = multiprocessing.get_all_start_methods
    multiprocessing.get_all_start_methods = lambda: ["spawn"]
    cpu0, kids0 = _cpu()
    try:
        res, whole, _ = run(args.jobs)
    finally:
        multiprocessing.get_all_start_methods = forkable
    get_reusable_executor().shutdown(wait=True)  # the workers exit and are reaped: their CPU seconds count
    cpu1, kids1 = _cpu()
    identical &= res.frame.equals(reference.frame)
    line = (f"{res.workers} (spawned, as before; once): {res.seconds:.2f} s (whole call {whole:.2f} s, "
            f"CPU {(cpu1 - cpu0) + (kids1 - kids0):.2f} s with the workers' start and imports)")
    print(line, flush=True)
    lines.append(line)
    lines.append(f"median speedup {args.jobs} processes / 1: chunks {np.median(ratios):.2f} x, whole call "
                 f"{np.median(ratios_whole):.2f} x (min {min(ratios):.2f}, max {max(ratios):.2f}); CPU seconds 1 process / "
                 f"{args.jobs} processes {np.median(eff):.2f} (near 1: the parallel runs add no work of their own; on "
                 "a shared machine the CPU seconds of one run also move with the neighbours' load)")
    lines.append(f"every table identical to the one-process table: {identical}")
    lines.append(f"goal >= 1.8 x: {'met' if np.median(ratios) >= 1.8 else 'NOT met'} (median of the pairs, chunks)")
    print("\n".join(lines[-3:]))
    return write_results(lines, args.out, echo=False)


if __name__ == "__main__":
    sys.exit(main())
