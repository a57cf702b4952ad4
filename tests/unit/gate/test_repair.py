"""Repair hints (SPEC §4), checked against an independent brute-force PDC on Fractions over all windows."""

from __future__ import annotations

import random
from dataclasses import replace
from decimal import Decimal
from fractions import Fraction

import pytest

from app.errors import InvalidInput
from app.gate import pdc
from app.gate.model import JobSet
from app.gate.repair import (
    ADVANCE_RELEASE,
    EXTEND_ALL_DEADLINES,
    EXTEND_DEADLINE,
    KINDS,
    REDUCE_WCET,
    SCALE_WCETS,
    SINGLE_JOB_KINDS,
    Hint,
    RepairResult,
    apply_hint,
    repair,
)

Row = tuple[Fraction, Fraction, Fraction]          # release, wcet, deadline

# ---------------------------------------------------------------- the independent checker


def rows_of(js: JobSet) -> list[Row]:
    return [(Fraction(j.release), Fraction(j.wcet), Fraction(j.deadline)) for j in js.jobs]


def brute_min_slack(rows: list[Row]) -> Fraction:
    """SPEC §2 literally: every t1 in {r_i}, t2 in {d_i}, t1 <= t2, windows holding at least one job."""
    best: Fraction | None = None
    for t1 in {r for r, _, _ in rows}:
        for t2 in {d for _, _, d in rows}:
            if t1 > t2:
                continue
            held = [c for r, c, d in rows if r >= t1 and d <= t2]
            if held:
                s = (t2 - t1) - sum(held, Fraction(0))
                best = s if best is None or s < best else best
    assert best is not None
    return best


def feasible(rows: list[Row]) -> bool:
    return brute_min_slack(rows) >= 0


def changed(rows: list[Row], i: int, kind: str, delta: Fraction) -> list[Row]:
    r, c, d = rows[i]
    new = {EXTEND_DEADLINE: (r, c, d + delta), REDUCE_WCET: (r, c - delta, d),
           ADVANCE_RELEASE: (r - delta, c, d)}[kind]
    return [*rows[:i], new, *rows[i + 1:]]


def scaled(rows: list[Row], members: set[int], factor: Fraction) -> list[Row]:
    return [(r, c * factor, d) if i in members else (r, c, d) for i, (r, c, d) in enumerate(rows)]


def key(js: JobSet, h: Hint) -> tuple[Decimal, int, int]:
    return h.delta, KINDS.index(h.kind), js.ids.index(h.job_id) if h.job_id is not None else -1


# ---------------------------------------------------------------- the paper's case B


CASE_B = JobSet.from_tuples([("leg-1", 0, "3.0", 5), ("leg-2", 0, "3.2", 7),
                             ("leg-3", 0, "3.1", 10), ("leg-4", 0, "3.1", 10)])


def find(res: RepairResult, kind: str, job_id: str | None = None) -> Hint:
    (h,) = [h for h in res.hints if h.kind == kind and h.job_id == job_id]
    return h


def test_case_b_exact_hints() -> None:
    res = repair(CASE_B)
    assert not res.feasible
    paper = find(res, EXTEND_DEADLINE, "leg-4")
    assert (paper.delta, paper.new_value, paper.resulting_min_slack) == (Decimal("2.4"), Decimal("12.4"), 0)
    assert paper.heuristic == "paper" and paper.verified
    assert find(res, EXTEND_DEADLINE, "leg-1").delta == Decimal("7.4")
    assert find(res, EXTEND_DEADLINE, "leg-2").delta == Decimal("5.4")
    assert find(res, EXTEND_DEADLINE, "leg-3").delta == Decimal("2.4")
    red = find(res, REDUCE_WCET, "leg-2")
    assert (red.delta, red.new_value) == (Decimal("2.4"), Decimal("0.8"))
    assert find(res, EXTEND_ALL_DEADLINES).delta == Decimal("2.4")
    scale = find(res, SCALE_WCETS)
    # 10 / 12.4 = 0.80645161..., rounded down; the removed WCET is 12.4 * (1 - 0.806451) exactly
    assert scale.factor == Decimal("0.806451")
    assert scale.delta == Decimal("2.4000076")
    assert scale.jobs == ("leg-1", "leg-2", "leg-3", "leg-4")
    assert scale.resulting_min_slack == Decimal("0.0000076")
    assert not [h for h in res.hints if h.kind == ADVANCE_RELEASE]      # every release is already 0
    assert [h.heuristic for h in res.hints].count("paper") == 1
    assert [(h.kind, h.job_id) for h in res.hints] == [
        (EXTEND_DEADLINE, "leg-3"), (EXTEND_DEADLINE, "leg-4"),
        (REDUCE_WCET, "leg-1"), (REDUCE_WCET, "leg-2"), (REDUCE_WCET, "leg-3"), (REDUCE_WCET, "leg-4"),
        (EXTEND_ALL_DEADLINES, None), (SCALE_WCETS, None),
        (EXTEND_DEADLINE, "leg-2"), (EXTEND_DEADLINE, "leg-1")]
    assert (res.plan, res.plan_reason) == (None, "single_change_suffices")


def test_case_b_paper_hint_survives_a_tight_cap() -> None:
    # in order the paper's hint is 2nd (leg-3's equal extension comes first by request position)
    assert [(h.kind, h.job_id, h.heuristic) for h in repair(CASE_B, max_hints=1).hints] == [
        (EXTEND_DEADLINE, "leg-4", "paper")]
    assert [h.job_id for h in repair(CASE_B, max_hints=2).hints] == ["leg-3", "leg-4"]
    assert [(h.kind, h.job_id) for h in repair(CASE_B, max_hints=3).hints] == [
        (EXTEND_DEADLINE, "leg-3"), (EXTEND_DEADLINE, "leg-4"), (REDUCE_WCET, "leg-1")]


def test_case_b_accepts_the_callers_analysis_and_core() -> None:
    a = pdc.analyse(CASE_B)
    assert repair(CASE_B, analysis=a, core=pdc.unsat_core(CASE_B, a)) == repair(CASE_B)


def test_feasible_set_needs_no_hints() -> None:
    js = JobSet.from_tuples([("a", 0, "0.1", "0.1"), ("b", "0.1", "0.2", "0.3")])
    assert repair(js) == RepairResult(feasible=True, hints=(), plan=None, plan_reason="already_feasible")


# ---------------------------------------------------------------- plans


TWO_CLUSTERS = JobSet.from_tuples([("a", 0, 3, 2), ("b", 10, 3, 12)])


def test_two_separate_violations_need_a_plan() -> None:
    res = repair(TWO_CLUSTERS)
    # no single change fixes both windows; scaling core {a} cannot fix b's window, so it is omitted
    assert [h.kind for h in res.hints] == [EXTEND_ALL_DEADLINES]
    assert res.hints[0].delta == 1 and res.hints[0].resulting_min_slack == 0
    assert res.plan is not None and res.plan_reason is None
    assert [(h.kind, h.job_id, h.delta, h.new_value) for h in res.plan] == [
        (EXTEND_DEADLINE, "a", 1, 3), (EXTEND_DEADLINE, "b", 1, 13)]
    assert [(h.resulting_min_slack, h.verified) for h in res.plan] == [(-1, False), (0, True)]
    check_plan(TWO_CLUSTERS, res, 5)


def test_plan_may_use_exactly_max_iterations() -> None:
    res = repair(TWO_CLUSTERS, max_iterations=2)
    assert res.plan is not None and len(res.plan) == 2
    check_plan(TWO_CLUSTERS, res, 2)


def test_plan_gives_up_after_max_iterations() -> None:
    res = repair(TWO_CLUSTERS, max_iterations=1)
    assert (res.plan, res.plan_reason) == (None, "no_plan_within_iterations")
    assert repair(TWO_CLUSTERS, max_iterations=0).plan_reason == "no_plan_within_iterations"


def check_plan(js: JobSet, res: RepairResult, max_iterations: int) -> None:
    assert res.plan is not None
    assert 1 <= len(res.plan) <= max_iterations
    current = js
    for n, step in enumerate(res.plan, 1):
        assert step.kind in SINGLE_JOB_KINDS and step.heuristic is None
        current = apply_hint(current, step)
        s = brute_min_slack(rows_of(current))
        assert Fraction(step.resulting_min_slack) == s
        assert step.verified == (s >= 0) == (n == len(res.plan))


# ---------------------------------------------------------------- apply_hint


def single(kind: str, job_id: str, delta: str) -> Hint:
    return Hint(kind=kind, job_id=job_id, jobs=None, delta=Decimal(delta), factor=None, new_value=None,
                resulting_min_slack=Decimal(0), heuristic=None)


def test_apply_hint_is_exact_and_rescales() -> None:
    js = JobSet.from_tuples([("a", "999999999999", "0.5", "999999999999.5")])
    out = apply_hint(js, single(EXTEND_DEADLINE, "a", "0.000000000000001"))
    assert out.jobs[0].deadline == Decimal("999999999999.500000000000001")
    assert out.places == 15
    out = apply_hint(js, single(ADVANCE_RELEASE, "a", "0.25"))
    assert out.jobs[0].release == Decimal("999999999998.75") and out.places == 2
    both = Hint(kind=SCALE_WCETS, job_id=None, jobs=("a",), delta=Decimal("0.1"), factor=Decimal("0.123457"),
                new_value=None, resulting_min_slack=Decimal(0), heuristic=None)
    assert apply_hint(js, both).jobs[0].wcet == Decimal("0.0617285")


@pytest.mark.parametrize(("hint", "match"), [
    (single("shrink", "a", "1"), "unknown repair kind"),
    (single(EXTEND_DEADLINE, "zz", "1"), "not in the job set"),
    (single(REDUCE_WCET, "a", "2.5"), "exceeds its wcet"),
    (single(ADVANCE_RELEASE, "a", "1.5"), "before 0"),
    (single(EXTEND_DEADLINE, "a", "-1"), "must not be negative"),
    (Hint(kind=SCALE_WCETS, job_id=None, jobs=("a",), delta=Decimal(0), factor=Decimal("1.5"), new_value=None,
          resulting_min_slack=Decimal(0), heuristic=None), "factor"),
])
def test_apply_hint_refuses_impossible_changes(hint: Hint, match: str) -> None:
    js = JobSet.from_tuples([("a", 1, 2, 3)])
    with pytest.raises(InvalidInput, match=match):
        apply_hint(js, hint)


# ---------------------------------------------------------------- properties over many small sets


def random_infeasible(rng: random.Random) -> JobSet:
    while True:
        places = rng.choice((0, 0, 1, 2))
        unit = 10**places
        n = rng.randint(1, 6)
        rows = []
        for k in range(n):
            r = rng.randint(0, 6 * unit)
            c = rng.randint(0, 4 * unit)
            d = r + rng.randint(0, 6 * unit)
            rows.append((f"j{k}", Decimal(r) / unit, Decimal(c) / unit, Decimal(d) / unit))
        js = JobSet.from_tuples(rows)
        if not feasible(rows_of(js)):
            return js


def check_repair(js: JobSet, res: RepairResult, max_iterations: int = 5) -> None:
    rows = rows_of(js)
    base = brute_min_slack(rows)
    eps = Fraction(1, 10 ** (js.places + 3))       # far below the input's grid
    assert not res.feasible
    a = pdc.analyse(js)
    core = sorted(pdc.unsat_core(js, a).jobs)
    core_ids = {js.ids[i] for i in core}

    keys = [key(js, h) for h in res.hints]
    assert keys == sorted(keys) and len(set(keys)) == len(keys)
    for h in res.hints:
        out = apply_hint(js, h)
        s = brute_min_slack(rows_of(out))
        assert h.verified and s >= 0
        assert Fraction(h.resulting_min_slack) == s
        delta = Fraction(h.delta)
        if h.kind in SINGLE_JOB_KINDS:
            assert h.job_id in core_ids and h.jobs is None and h.factor is None
            i = js.ids.index(h.job_id)
            r, c, d = rows[i]
            assert Fraction(h.new_value) == {EXTEND_DEADLINE: d + delta, REDUCE_WCET: c - delta,
                                             ADVANCE_RELEASE: r - delta}[h.kind]
            assert delta > 0 and (h.kind != REDUCE_WCET or delta <= c) and (h.kind != ADVANCE_RELEASE or delta <= r)
            # minimal: feasibility is monotone in delta, so failing just below it fails everywhere below
            assert not feasible(changed(rows, i, h.kind, delta - eps))
        elif h.kind == EXTEND_ALL_DEADLINES:
            assert delta == -base and s == 0
        else:
            assert h.kind == SCALE_WCETS and h.factor is not None and h.jobs is not None
            assert set(h.jobs) == core_ids and list(h.jobs) == [js.ids[i] for i in core]
            f = Fraction(h.factor)
            assert 0 <= f < 1 and (f * 10**6).denominator == 1
            assert delta == (1 - f) * sum((rows[i][1] for i in core), Fraction(0))
            if f + Fraction(1, 10**6) < 1:
                assert not feasible(scaled(rows, set(core), f + Fraction(1, 10**6)))

    # completeness: a kind on a core job is offered exactly when its largest possible change works
    kinds_of = {(h.kind, h.job_id) for h in res.hints}
    huge = Fraction(10**6)
    for i in core:
        r, c, d = rows[i]
        for kind, most in ((EXTEND_DEADLINE, huge), (REDUCE_WCET, c), (ADVANCE_RELEASE, r)):
            works = most > 0 and feasible(changed(rows, i, kind, most))
            assert ((kind, js.ids[i]) in kinds_of) == works, (kind, js.ids[i])
    assert sum(h.kind == EXTEND_ALL_DEADLINES for h in res.hints) == 1
    assert any(h.kind == SCALE_WCETS for h in res.hints) == feasible(scaled(rows, set(core), Fraction(0)))

    # the paper's heuristic: the minimal extension of the core job with the least EDF slack
    least = min(core, key=lambda i: (a.slack[i], i))
    papers = [h for h in res.hints if h.heuristic == "paper"]
    ext = [h for h in res.hints if h.kind == EXTEND_DEADLINE and h.job_id == js.ids[least]]
    assert papers == [replace(ext[0], heuristic="paper")] if ext else papers == []

    singles = [h for h in res.hints if h.kind in SINGLE_JOB_KINDS]
    if singles:
        assert (res.plan, res.plan_reason) == (None, "single_change_suffices")
    elif res.plan is None:
        assert res.plan_reason == "no_plan_within_iterations"
    else:
        check_plan(js, res, max_iterations)


@pytest.mark.slow
def test_random_sets_hints_are_verified_minimal_complete_and_ordered() -> None:
    rng = random.Random(20240611)
    plans = cut = 0
    for _ in range(1500):
        js = random_infeasible(rng)
        res = repair(js, max_hints=100)
        check_repair(js, res)
        plans += res.plan is not None
        cap = rng.randint(1, 4)
        capped = repair(js, max_hints=cap)
        paper = [h for h in res.hints if h.heuristic == "paper"]
        expect = list(res.hints[:cap])
        if paper and paper[0] not in expect:
            expect[-1] = paper[0]
            cut += 1
        assert list(capped.hints) == expect
        assert (capped.plan, capped.plan_reason) == (res.plan, res.plan_reason)
    assert plans > 10 and cut > 10                  # the generator reaches both paths


def test_random_multi_violation_sets_get_checked_plans() -> None:
    rng = random.Random(7)
    plans = 0
    for _ in range(300):
        # two or three independent clusters far apart, each likely infeasible on its own
        rows = []
        for k in range(rng.randint(2, 3)):
            offset = 100 * k
            for m in range(rng.randint(1, 3)):
                r = offset + rng.randint(0, 4)
                rows.append((f"c{k}j{m}", r, rng.randint(1, 4), r + rng.randint(0, 5)))
        js = JobSet.from_tuples(rows)
        if feasible(rows_of(js)):
            continue
        for its in (1, 2, 5):
            res = repair(js, max_iterations=its)
            check_repair(js, res, its)
            plans += res.plan is not None
    assert plans > 50
