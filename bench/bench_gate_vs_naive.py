"""The gate's Z3 side (SPEC §3, §10): gate vs the naive encoding at 300 jobs, and the witness check at scale.

1. gate vs naive (target >= 50x): random feasible sets of 300 jobs, a few seeds, in one process. Naive =
   `smt.naive_check`: every release/deadline window as one constraint through Z3's Python API, one solver
   call. Gate = `pdc.analyse` + `witness.confirm_feasible` (the `witness` script through Z3). The ratio is
   printed against the whole naive check and against its solver call alone.
2. the witness by size (10 / 1 000 / 10 000 / 100 000 jobs, in this process, parts one after the other):
   pdc.analyse, the parts, writing their text, Z3 (parse + check) in CPU seconds, and the same instance as
   ONE part (the previous code path: one script for the whole set) as the baseline.
3. text vs API: one 2 000-job part written as SMT-LIB2 text and evaluated, against the same constraints
   built through Z3's C API (ctypes entry points called directly, skipping z3py's per-call error check, so
   the API path is measured at its fastest), CPU time of each.

Usage: python -m bench bench_gate_vs_naive   (or python bench/bench_gate_vs_naive.py [--quick])
"""

from __future__ import annotations

import statistics
import sys
import threading
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

import z3  # noqa: E402

from app.gate import pdc, smt, witness  # noqa: E402
from app.gate.model import Job, JobSet  # noqa: E402
from bench.jobsets import feasible_jobs  # noqa: E402

QUICK = "--quick" in sys.argv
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
    out = witness.confirm_feasible(js, analysis, timeout_ms=DEFAULT_TIMEOUT_MS)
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


def cpu_of(fn):  # type: ignore[no-untyped-def]
    t0 = time.process_time()
    out = fn()
    return time.process_time() - t0, out


def scaling(sizes: list[int]) -> None:
    print("-- the witness by size, checked in this process (CPU seconds; no solver deadline)")
    print(f"{'jobs':>7} {'parts':>6} {'script':>8} {'analyse':>8} {'parts: write':>12} {'z3':>8} {'answer':>7}"
          f"   {'one part (before): z3':>22} {'answer':>7} {'ratio':>6}")
    for n in sizes:
        js = jobset(n, 1)
        settle()
        t_an, analysis = cpu_of(lambda: pdc.analyse(js))  # noqa: B023
        plan = witness.plan_of(js, analysis)
        results = []
        for spec in plan.parts:
            settle()
            results.append(cpu_of(lambda: witness.check_part(spec, NO_DEADLINE_MS)))  # noqa: B023
        z3_cpu = sum(t for t, _ in results)
        write = sum(r.build_ms for _, r in results) / 1000
        answer = witness.combined_answer([r.answer for _, r in results])
        size = sum(len(r.script) for _, r in results)
        if QUICK and n > 10_000:
            single, one_answer = float("nan"), "skipped"
        else:
            [one] = witness.plan_of(js, analysis, sizes=witness.Sizes(parts_wanted=1)).parts
            settle()
            single, res = cpu_of(lambda: witness.check_part(one, NO_DEADLINE_MS))  # noqa: B023
            one_answer = res.answer
        print(f"{n:>7} {len(plan.parts):>6} {size / 1e6:>6.1f}MB {t_an:>7.2f}s {write:>11.2f}s {z3_cpu:>7.2f}s"
              f" {answer:>7}   {single:>21.2f}s {one_answer:>7} {single / z3_cpu:>5.2f}x", flush=True)


def _raw(name: str):  # type: ignore[no-untyped-def]
    # z3core wraps each C function with an error check after the call; its `f` is the bare ctypes function
    return getattr(z3.z3core, name).__defaults__[0].f


def api_check(spec: witness.PartSpec) -> int:
    """The part's constraints built through the C API (no text) and checked: 1 = sat."""
    mk_ctx, mk_real, sym, const = _raw("Z3_mk_context"), _raw("Z3_mk_real_sort"), _raw("Z3_mk_int_symbol"), \
        _raw("Z3_mk_const")
    numeral, le, eq, ge, sub, add, conj = (_raw(x) for x in ("Z3_mk_numeral", "Z3_mk_le", "Z3_mk_eq", "Z3_mk_ge",
                                                             "Z3_mk_sub", "Z3_mk_add", "Z3_mk_and"))
    mk_solver, add_fact, track, check = (_raw(x) for x in ("Z3_mk_solver", "Z3_solver_assert",
                                                           "Z3_solver_assert_and_track", "Z3_solver_check"))
    bool_sort = _raw("Z3_mk_bool_sort")
    Ast = z3.z3core.Ast
    ctx = mk_ctx(z3.z3core.Z3_mk_config())
    real, boolean = mk_real(ctx), bool_sort(ctx)
    cache: dict[int, object] = {}

    def num(v: int) -> object:
        a = cache.get(v)
        if a is None:
            a = cache[v] = numeral(ctx, smt.decimal_literal(v, spec.places).encode(), real)
        return a

    solver = mk_solver(ctx)
    ms = const(ctx, sym(ctx, 10**8), real)
    add_fact(ctx, solver, eq(ctx, ms, num(spec.min_slack)))
    add_fact(ctx, solver, ge(ctx, ms, num(0)))
    cs = {}
    for k, j in enumerate(spec.jobs):
        cs[j] = const(ctx, sym(ctx, j), real)
        track(ctx, solver, eq(ctx, cs[j], num(spec.c[k])), const(ctx, sym(ctx, 2 * 10**8 + j), boolean))
    assert spec.lo is not None and spec.hi is not None
    chain = [num(spec.lo)] + [num(x) for k in range(len(spec.piece_job))
                              for x in (spec.piece_start[k], spec.piece_end[k])] + [num(spec.hi)]
    for a, b in zip(chain, chain[1:]):
        add_fact(ctx, solver, le(ctx, a, b))
    pieces: dict[int, list[int]] = {}
    for k, j in enumerate(spec.piece_job):
        pieces.setdefault(j, []).append(k)
    for k, j in enumerate(spec.jobs):
        ks = pieces.get(j)
        if not ks:
            continue
        s0, e1 = num(spec.piece_start[ks[0]]), num(spec.piece_end[ks[-1]])
        work = [sub(ctx, 2, (Ast * 2)(num(spec.piece_end[q]), num(spec.piece_start[q]))) for q in ks]
        total = work[0] if len(work) == 1 else add(ctx, len(work), (Ast * len(work))(*work))
        latest = sub(ctx, 2, (Ast * 2)(num(spec.d[k]), ms))
        atoms = [ge(ctx, cs[j], num(0)), le(ctx, num(spec.r[k]), s0), le(ctx, s0, e1), le(ctx, e1, latest),
                 eq(ctx, cs[j], total)]
        add_fact(ctx, solver, conj(ctx, len(atoms), (Ast * len(atoms))(*atoms)))
    answer: int = check(ctx, solver)
    return answer


def text_vs_api() -> None:
    print("-- one 2 000-job part: SMT-LIB2 text vs Z3's C API (CPU ms, best of 3, same constraints; the API"
          " path leaves out the tightest window's few assertions)")
    js = jobset(20_000, 1)
    plan = witness.plan_of(js, pdc.analyse(js))
    for spec in plan.parts[2:5]:
        text = min(cpu_of(lambda: witness.check_part(spec, NO_DEADLINE_MS))[0] for _ in range(3))  # noqa: B023
        api = min(cpu_of(lambda: api_check(spec))[0] for _ in range(3))  # noqa: B023
        print(f"{len(spec.jobs)} jobs: text {text * 1000:.0f} ms, API {api * 1000:.0f} ms"
              f" (API/text {api / text:.2f})", flush=True)


def main() -> None:
    print(smt.solver_name())
    gate_vs_naive(300, [1] if QUICK else [1, 2, 3])
    scaling([10, 1_000, 10_000, 100_000])
    text_vs_api()


if __name__ == "__main__":
    main()
