"""The gate's Z3 side (SPEC §3, §10): gate vs the naive encoding at 300 jobs, and the witness check at scale.

1. gate vs naive (target >= 50x): random feasible sets of 300 jobs, a few seeds, in one process. Naive =
   `smt.naive_check`: every release/deadline window as one constraint through Z3's Python API, one solver
   call. Gate = `pdc.analyse` + `smt.confirm_feasible` (the `witness` script through Z3). The ratio is
   printed against the whole naive check and against its solver call alone.
2. confirm_feasible at 10 / 1 000 / 10 000 / 100 000 jobs: pdc.analyse, script building, Z3 (parse + check)
   with the service's default timeout, Z3 parsing alone (not bounded by Z3's own timeout, so measured),
   and Z3 without a deadline.
3. with --free: the witness with free piece boundaries (real variables) against constant boundaries.

Usage: python -m bench bench_gate_vs_naive   (or python bench/bench_gate_vs_naive.py [--quick] [--free])
"""

from __future__ import annotations

import statistics
import sys
import threading
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from app.gate import pdc, smt  # noqa: E402
from app.gate.model import Job, JobSet  # noqa: E402
from bench.jobsets import feasible_jobs  # noqa: E402

QUICK = "--quick" in sys.argv
FREE = "--free" in sys.argv
DEFAULT_TIMEOUT_MS = 2000  # VERIROS_SMT_TIMEOUT_MS's default
NO_DEADLINE_MS = 600_000


def settle() -> None:
    """Wait until big Z3 contexts freed in the background are gone, so they do not slow the next timing."""
    for thread in threading.enumerate():
        if thread.name == "z3-free":
            thread.join()


def jobset(n: int, seed: int) -> JobSet:
    return JobSet.of(Job(j["id"], j["release"], j["wcet"], j["deadline"]) for j in feasible_jobs(n, seed=seed))


def gate_path(js: JobSet) -> tuple[float, str]:
    t0 = time.perf_counter()
    analysis = pdc.analyse(js)
    out = smt.confirm_feasible(js, analysis, timeout_ms=DEFAULT_TIMEOUT_MS)
    return time.perf_counter() - t0, out.answer


def gate_vs_naive(n: int, seeds: list[int]) -> None:
    print(f"-- gate vs naive encoding, {n} jobs (target >= 50x)")
    print(f"{'seed':>4} {'windows':>8} {'naive build':>12} {'naive check':>12} {'naive total':>12} "
          f"{'gate':>9} {'ratio':>7} {'ratio vs check':>15}  answers")
    gate_path(jobset(10, 0))  # warm up Z3 and the import caches, as a running service is
    ratios, check_ratios = [], []
    for seed in seeds:
        js = jobset(n, seed)
        t0 = time.perf_counter()
        ctx, solver = smt.naive_solver(js, timeout_ms=NO_DEADLINE_MS)
        t1 = time.perf_counter()
        naive = str(solver.check())
        t2 = time.perf_counter()
        windows = len(solver.assertions()) - 2 * len(js)
        del solver, ctx
        gate_times = []
        answer = ""
        for _ in range(5):
            dt, answer = gate_path(js)
            gate_times.append(dt)
        gate = statistics.median(gate_times)
        ratios.append((t2 - t0) / gate)
        check_ratios.append((t2 - t1) / gate)
        print(f"{seed:>4} {windows:>8} {(t1 - t0) * 1000:>10.0f}ms {(t2 - t1) * 1000:>10.0f}ms "
              f"{(t2 - t0) * 1000:>10.0f}ms {gate * 1000:>7.1f}ms {ratios[-1]:>6.0f}x {check_ratios[-1]:>14.0f}x"
              f"  naive {naive}, gate {answer}")
    print(f"median ratio {statistics.median(ratios):.0f}x (vs the naive solver call alone: "
          f"{statistics.median(check_ratios):.0f}x)")


def scaling(sizes: list[int]) -> None:
    print(f"-- confirm_feasible (witness) by size; Z3 deadline {DEFAULT_TIMEOUT_MS} ms")
    print(f"{'jobs':>7} {'pieces':>7} {'script':>8} {'analyse':>9} {'build':>9} {'z3':>9} {'answer':>8} "
          f"{'z3 parse':>9} {'z3 no deadline':>15}")
    for n in sizes:
        js = jobset(n, 1)
        settle()
        t0 = time.perf_counter()
        analysis = pdc.analyse(js)
        analyse_ms = (time.perf_counter() - t0) * 1000
        out = smt.confirm_feasible(js, analysis, timeout_ms=DEFAULT_TIMEOUT_MS)
        # Parsing alone: the same script without its check-sat, run to the end
        parse_only = out.script.replace("(check-sat)\n", "")
        settle()
        t0 = time.perf_counter()
        smt.evaluate(parse_only, timeout_ms=NO_DEADLINE_MS)
        parse_ms = (time.perf_counter() - t0) * 1000
        if QUICK and n > 10_000:
            unbounded = "skipped"
        else:
            settle()
            full = smt.confirm_feasible(js, analysis, timeout_ms=NO_DEADLINE_MS)
            unbounded = f"{full.elapsed_ms - full.build_ms:.0f}ms {full.answer}"
        print(f"{n:>7} {len(analysis.schedule):>7} {len(out.script) / 1e6:>6.1f}MB {analyse_ms:>7.0f}ms "
              f"{out.build_ms:>7.0f}ms {out.elapsed_ms - out.build_ms:>7.0f}ms {out.answer:>8} "
              f"{parse_ms:>7.0f}ms {unbounded:>15}", flush=True)


def boundaries(sizes: list[int]) -> None:
    print("-- witness piece boundaries: constants vs free real variables (Z3 time, no deadline)")
    for n in sizes:
        js = jobset(n, 1)
        analysis = pdc.analyse(js)
        cells = []
        for free in (False, True):
            settle()
            out = smt.confirm_feasible(js, analysis, timeout_ms=NO_DEADLINE_MS, free_boundaries=free)
            cells.append(f"{'free' if free else 'constant'} {out.elapsed_ms - out.build_ms:.0f}ms {out.answer}")
        print(f"{n:>7} jobs: " + ", ".join(cells), flush=True)


def main() -> None:
    print(smt.solver_name())
    gate_vs_naive(300, [1] if QUICK else [1, 2, 3])
    scaling([10, 1_000, 10_000, 100_000])
    if FREE:
        boundaries([10, 100, 1_000])


if __name__ == "__main__":
    main()
