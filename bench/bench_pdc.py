"""Timings of the direct algorithm (app/gate/pdc.py) on random job sets.

Run: `.venv/bin/python bench/bench_pdc.py [n ...]` (default 1000 10000 100000). Prints, per n, the best of
a few runs (CPU time of this process, so other load on the machine matters less) of each entry point on
a random feasible set, then analyse + unsat_core on an overloaded one.
"""

from __future__ import annotations

import random
import sys
import time
from collections.abc import Callable
from decimal import Decimal
from functools import partial

from app.gate import pdc
from app.gate.model import Job, JobSet


def random_jobs(n: int, rng: random.Random, share: float) -> JobSet:
    """n jobs, one released every ~10 s, spans 1-100 s, WCET a random share (< `share`) of the span."""
    jobs = []
    for i in range(n):
        r = Decimal(rng.randrange(0, 100 * n)) / 10
        span = Decimal(rng.randrange(10, 1001)) / 10
        c = (span * Decimal(rng.randrange(0, int(share * 1000))) / 1000).quantize(Decimal("0.001"))
        jobs.append(Job(f"job-{i}", r, c, r + span))
    return JobSet.of(jobs)


def feasible_jobs(n: int, seed: int) -> JobSet:
    rng = random.Random(seed)
    share = 0.3
    while True:
        js = random_jobs(n, rng, share)
        if pdc.is_feasible(js):
            return js
        share *= 0.8


def best_of(fn: Callable[[], object], runs: int) -> float:
    best = float("inf")
    for _ in range(runs):
        t = time.process_time()
        fn()
        best = min(best, time.process_time() - t)
    return best


def main(sizes: list[int]) -> None:
    print(f"{'n':>7} {'case':<10} {'edf_schedule':>12} {'min_slack':>10} {'wcet_margins':>12} "
          f"{'exclusive':>10} {'analyse':>9} {'unsat_core':>10}")
    for n in sizes:
        runs = 5 if n <= 10_000 else 2
        js = feasible_jobs(n, seed=n)
        entry_points = (pdc.edf_schedule, pdc.min_slack, pdc.wcet_margins, pdc.exclusive_min_slack, pdc.analyse)
        times = [best_of(partial(fn, js), runs) for fn in entry_points]
        print(f"{n:>7} {'feasible':<10} " + " ".join(f"{t * 1000:>{w}.1f}" for t, w in zip(times, (12, 10, 12, 10, 9)))
              + f" {'-':>10}   (ms)")
        bad = random_jobs(n, random.Random(n + 1), 0.9)
        a = pdc.analyse(bad)
        t_an = best_of(partial(pdc.analyse, bad), runs)
        t_core = best_of(partial(pdc.unsat_core, bad, a), runs)
        core = pdc.unsat_core(bad, a)
        print(f"{n:>7} {'overloaded':<10} {'':>12} {'':>10} {'':>12} {'':>10} {t_an * 1000:>9.1f} {t_core * 1000:>10.1f}"
              f"   (ms; {len(a.violations)} violations, worst window {len(a.tightest.jobs)} jobs, core {len(core.jobs)})")


if __name__ == "__main__":
    main([int(a) for a in sys.argv[1:]] or [1_000, 10_000, 100_000])
