"""The whole gate against an independent re-check: decide() (direct algorithm + Z3) on thousands of job sets.

The re-check here shares no code with app/gate: it enumerates every PDC window with Fractions. Witness
schedules are checked by app/certs/verify.py's own witness checker (what `veriros verify` runs).
"""

from __future__ import annotations

import random
from decimal import Decimal
from fractions import Fraction
from itertools import combinations
from typing import Sequence

import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from app.certs.verify import check_schedule, parse_jobs
from app.gate.model import Job, JobSet
from app.gate.repair import apply_hint
from app.gate.service import Admitted, GateOptions, Rejected, decide

Row = tuple[Fraction, Fraction, Fraction]


def brute_min_slack(jobs: Sequence[Row]) -> Fraction | None:
    """min over windows [t1 in releases, t2 in deadlines, t1 <= t2] holding >= 1 job of (t2 - t1) - demand."""
    best = None
    for t1 in {r for r, _, _ in jobs}:
        for t2 in {d for _, _, d in jobs}:
            if t1 > t2:
                continue
            inside = [c for r, c, d in jobs if r >= t1 and d <= t2]
            if inside:
                s = (t2 - t1) - sum(inside)
                best = s if best is None or s < best else best
    return best


def rows(js: JobSet) -> list[Row]:
    return [(Fraction(j.release), Fraction(j.wcet), Fraction(j.deadline)) for j in js.jobs]


def feasible(jobs: Sequence[Row]) -> bool:
    m = brute_min_slack(jobs)
    return m is None or m >= 0


def random_jobset(rng: random.Random, n: int) -> JobSet:
    out = []
    for i in range(n):
        r = Decimal(rng.randint(0, 20)) / rng.choice([1, 2, 10])
        c = Decimal(rng.randint(0, 12)) / rng.choice([1, 2, 10])
        d = r + Decimal(rng.randint(0, 25)) / rng.choice([1, 2, 10])
        out.append(Job(f"j{i}", r, c, d))
    return JobSet.of(out)


def check_decision(js: JobSet) -> str:
    dec = decide(js, GateOptions(timeout_ms=10_000))
    truth = brute_min_slack(rows(js))
    assert truth is not None
    if isinstance(dec, Admitted):
        assert truth >= 0
        assert dec.cert_quality == "exact" and dec.smt.answer == "sat"
        assert Fraction(js.dec(dec.analysis.min_slack)) == truth
        raw_jobs = [{"id": j.id, "release": j.release, "wcet": j.wcet, "deadline": j.deadline,
                     "finish": js.dec(dec.analysis.finish[i]), "slack": js.dec(dec.analysis.slack[i])}
                    for i, j in enumerate(js.jobs)]
        sched = [{"job": js.jobs[p.job].id, "start": js.dec(p.start), "end": js.dec(p.end)}
                 for p in dec.analysis.schedule]
        check_schedule(parse_jobs(raw_jobs), raw_jobs, sched)      # raises on an invalid witness
        for i in range(len(js)):                                      # wcet_margin: exactly how far C_i may grow
            m = Fraction(js.dec(dec.analysis.wcet_margin[i]))
            grown = list(rows(js))
            r, c, d = grown[i]
            grown[i] = (r, c + m, d)
            assert feasible(grown)
            grown[i] = (r, c + m + Fraction(1, 1000), d)
            assert not feasible(grown)
        return "sat"
    assert isinstance(dec, Rejected)
    assert truth < 0
    assert dec.smt.answer == "unsat"
    core = list(dec.core.jobs)
    core_rows = [rows(js)[i] for i in core]
    assert not feasible(core_rows)                                   # infeasible by itself
    for k in range(len(core)):                                       # irreducible
        assert feasible(core_rows[:k] + core_rows[k + 1:])
    assert set(dec.smt.core or ()) == set(core)
    for h in dec.repairs.hints:                                      # verified by the independent re-check
        fixed = rows(apply_hint(js, h))
        assert feasible(fixed)
        assert Fraction(h.resulting_min_slack) == brute_min_slack(fixed)
    return "unsat"


@pytest.mark.slow
def test_thousands_of_seeded_random_sets_agree() -> None:
    rng = random.Random(20261213)
    seen = {"sat": 0, "unsat": 0}
    for _ in range(1500):
        seen[check_decision(random_jobset(rng, rng.randint(1, 6)))] += 1
    assert seen["sat"] > 200 and seen["unsat"] > 200, seen


decimals = st.integers(min_value=0, max_value=40).map(lambda v: Decimal(v) / 4)


@st.composite
def jobsets(draw: st.DrawFn) -> JobSet:
    n = draw(st.integers(min_value=1, max_value=5))
    out = []
    for i in range(n):
        r = draw(decimals)
        out.append(Job(f"h{i}", r, draw(decimals) / 2, r + draw(decimals)))
    return JobSet.of(out)


@settings(max_examples=400, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(jobsets())
def test_hypothesis_job_sets_agree(js: JobSet) -> None:
    check_decision(js)


def test_solver_timeout_gives_best_effort_never_a_wrong_answer() -> None:
    rng = random.Random(7)
    jobs = []
    t = 0
    for i in range(3000):
        c = rng.randint(1, 9)
        jobs.append(Job(f"l{i}", Decimal(t), Decimal(c), Decimal(t + 2 * c + rng.randint(0, 5))))
        t += 2 * c
    js = JobSet.of(jobs)
    dec = decide(js, GateOptions(timeout_ms=1))
    assert isinstance(dec, Admitted)
    assert dec.smt.answer in ("unknown", "sat")
    if dec.smt.answer == "unknown":
        assert dec.cert_quality == "best_effort"
    else:
        pytest.skip("Z3 answered within 1 ms on this machine; nothing to check")


def test_brute_force_itself_is_right_on_the_paper_numbers() -> None:
    a = [(Fraction(0), Fraction("3.6"), Fraction(6)), (Fraction(4), Fraction(2), Fraction(11)),
         (Fraction(8), Fraction(3), Fraction(14))]
    assert brute_min_slack(a) == Fraction("2.4")
    b = [(Fraction(0), Fraction(c), Fraction(d)) for c, d in (("3", 5), ("3.2", 7), ("3.1", 10), ("3.1", 10))]
    assert brute_min_slack(b) == Fraction("-2.4")
    assert all(feasible(list(x)) for x in combinations(b, 3))      # B's core is all four legs
