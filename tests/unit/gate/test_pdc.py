"""The exact direct check (app/gate/pdc.py) against the paper's cases and an independent brute force.

The brute force enumerates every window with Fractions straight from the Decimal job facts, and the
reference EDF walks event times with plain lists; neither shares code or integer scaling with pdc.
"""

from __future__ import annotations

import random
from collections.abc import Sequence
from decimal import Decimal
from fractions import Fraction
from typing import NamedTuple

import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from app.gate import pdc
from app.gate.model import Job, JobSet
from app.numbers import canonical_text
from tests.support import exact_cases

# --------------------------------------------------------------------------------------------------
# Independent reference


class BWindow(NamedTuple):
    slack: Fraction
    t1: Fraction
    t2: Fraction
    jobs: tuple[int, ...]
    demand: Fraction


def facts(js: JobSet) -> list[tuple[Fraction, Fraction, Fraction]]:
    return [(Fraction(j.release), Fraction(j.wcet), Fraction(j.deadline)) for j in js.jobs]


def brute_windows(jobs: list[tuple[Fraction, Fraction, Fraction]]) -> list[BWindow]:
    """Every window (t1 a release, t2 a deadline, t1 <= t2, holding >= 1 job), sorted by (slack, t1, t2)."""
    out = []
    for t1 in sorted({r for r, _, _ in jobs}):
        for t2 in sorted({d for _, _, d in jobs}):
            if t1 > t2:
                continue
            held = tuple(i for i, (r, _, d) in enumerate(jobs) if r >= t1 and d <= t2)
            if held:
                demand = sum((jobs[i][1] for i in held), Fraction(0))
                out.append(BWindow(t2 - t1 - demand, t1, t2, held, demand))
    out.sort(key=lambda w: (w.slack, w.t1, w.t2))
    return out


def brute_feasible(jobs: list[tuple[Fraction, Fraction, Fraction]]) -> bool:
    return all(w.slack >= 0 for w in brute_windows(jobs))


def brute_core(jobs: list[tuple[Fraction, Fraction, Fraction]]) -> list[int]:
    """SPEC §3's deletion filter, literally: start from the worst window, drop jobs in request order."""
    current = list(brute_windows(jobs)[0].jobs)
    for j in list(current):
        rest = [i for i in current if i != j]
        if not brute_feasible([jobs[i] for i in rest]):
            current = rest
    return current


def reference_edf(jobs: list[tuple[Fraction, Fraction, Fraction]]) -> tuple[list[tuple[int, Fraction, Fraction]],
                                                                            list[Fraction]]:
    """EDF by walking event times; ties: deadline, release, request position. Pieces merged."""
    n = len(jobs)
    left = [c for _, c, _ in jobs]
    finish: list[Fraction | None] = [None] * n
    for i, (r, c, _) in enumerate(jobs):
        if c == 0:
            finish[i] = r
    t = min(r for r, _, _ in jobs)
    pieces: list[tuple[int, Fraction, Fraction]] = []
    while any(x > 0 for x in left):
        ready = [i for i in range(n) if jobs[i][0] <= t and left[i] > 0]
        if not ready:
            t = min(jobs[i][0] for i in range(n) if left[i] > 0)
            continue
        j = min(ready, key=lambda i: (jobs[i][2], jobs[i][0], i))
        later = [jobs[i][0] for i in range(n) if jobs[i][0] > t]
        end = min([t + left[j]] + later)
        left[j] -= end - t
        if pieces and pieces[-1][0] == j and pieces[-1][2] == t:
            pieces[-1] = (j, pieces[-1][1], end)
        else:
            pieces.append((j, t, end))
        if left[j] == 0:
            finish[j] = end
        t = end
    assert all(f is not None for f in finish)
    return pieces, [f for f in finish if f is not None]


def F(js: JobSet, v: int) -> Fraction:
    return Fraction(js.dec(v))


def W(js: JobSet, w: pdc.Window) -> tuple[Fraction, Fraction, Fraction, tuple[int, ...], Fraction]:
    return (F(js, w.slack), F(js, w.t1), F(js, w.t2), w.jobs, F(js, w.demand))


def check_against_brute(js: JobSet, *, max_violations: int = 100) -> None:
    """Every output of analyse() and friends equals the brute force / reference on this job set."""
    jobs = facts(js)
    windows = brute_windows(jobs)
    a = pdc.analyse(js, max_violations=max_violations)
    assert a.feasible == all(w.slack >= 0 for w in windows) == pdc.is_feasible(js)
    assert F(js, a.min_slack) == windows[0].slack
    assert pdc.min_slack(js) == a.min_slack
    assert W(js, a.tightest) == tuple(windows[0])
    n = len(jobs)
    margins = [min(w.slack for w in windows if i in w.jobs) for i in range(n)]
    assert [F(js, m) for m in a.wcet_margin] == margins
    assert pdc.wcet_margins(js) == a.wcet_margin
    excl = [min((w.slack for w in windows if i not in w.jobs), default=None) for i in range(n)]
    assert [None if v is None else F(js, v) for v in pdc.exclusive_min_slack(js)] == excl
    violated = [tuple(w) for w in windows if w.slack < 0][:max_violations]
    assert [W(js, v) for v in a.violations] == violated
    if a.violations:
        assert a.violations[0] == a.tightest
    # the witness schedule
    pieces, finish = reference_edf(jobs)
    assert [(p.job, F(js, p.start), F(js, p.end)) for p in a.schedule] == pieces
    assert [F(js, f) for f in a.finish] == finish
    assert a.slack == tuple(di - fi for di, fi in zip(js.d, a.finish))
    assert pdc.edf_schedule(js) == (a.schedule, a.finish)
    check_schedule(js, a)
    if not a.feasible:
        core = pdc.unsat_core(js, a)
        expected = brute_core(jobs)
        assert list(core.jobs) == expected
        sub = [jobs[i] for i in expected]
        assert not brute_feasible(sub)
        for k in range(len(sub)):
            assert brute_feasible(sub[:k] + sub[k + 1:])
        own = brute_windows(sub)[0]
        assert (F(js, core.t1), F(js, core.t2), F(js, core.demand)) == (own.t1, own.t2, own.demand)
        assert own.jobs == tuple(range(len(sub)))  # an irreducible core lies in each of its violated windows
        assert core.deficit > 0


def check_schedule(js: JobSet, a: pdc.Analysis) -> None:
    """Validity of the witness on its own: exact work inside [r_i, d_i] when feasible, no overlap, merged."""
    got = [0] * len(js)
    prev = None
    for p in a.schedule:
        assert p.start < p.end
        assert js.r[p.job] <= p.start and p.end <= a.finish[p.job]
        if prev is not None:
            assert prev.end <= p.start
            assert not (prev.job == p.job and prev.end == p.start)
        got[p.job] += p.end - p.start
        prev = p
    assert got == list(js.c)
    for i in range(len(js)):
        if js.c[i] == 0:
            assert a.finish[i] == js.r[i]
        else:
            assert max(p.end for p in a.schedule if p.job == i) == a.finish[i]
    if a.feasible:
        assert all(f <= dl for f, dl in zip(a.finish, js.d))


def text(js: JobSet, *values: int) -> tuple[str, ...]:
    """Scaled values as canonical decimal text, for readable expectations."""
    return tuple(canonical_text(js.dec(v)) for v in values)


def make(rows: Sequence[tuple[object, object, object]]) -> JobSet:
    return JobSet.from_tuples([(f"j{i}", r, c, d) for i, (r, c, d) in enumerate(rows)])


# --------------------------------------------------------------------------------------------------
# The paper's cases and hand-made ones


def paper_case(name: str) -> JobSet:
    case = exact_cases()[name]
    return JobSet.of(Job(j["id"], Decimal(j["release"]), Decimal(j["wcet"]), Decimal(j["deadline"]))
                     for j in case["request"]["jobs"])


def test_case_a() -> None:
    js = paper_case("A")
    a = pdc.analyse(js)
    assert a.feasible and text(js, a.min_slack) == ("2.4",)
    assert text(js, *a.wcet_margin) == ("2.4", "5", "3")
    assert text(js, *a.finish) == ("3.6", "6", "11")
    assert text(js, *a.slack) == ("2.4", "5", "3")
    assert text(js, a.tightest.t1, a.tightest.t2) == ("0", "6") and a.tightest.jobs == (0,)
    assert [(p.job, *text(js, p.start, p.end)) for p in a.schedule] == [(0, "0", "3.6"), (1, "4", "6"), (2, "8", "11")]
    assert a.violations == ()
    check_against_brute(js)


def test_case_b() -> None:
    js = paper_case("B")
    a = pdc.analyse(js)
    assert not a.feasible and text(js, a.min_slack) == ("-2.4",)
    core = pdc.unsat_core(js, a)
    assert [js.ids[i] for i in core.jobs] == ["leg-1", "leg-2", "leg-3", "leg-4"]
    assert text(js, core.t1, core.t2, core.demand, core.length, core.deficit) == ("0", "10", "12.4", "10", "2.4")
    assert len(a.violations) == 1 and a.violations[0] == core
    check_against_brute(js)


def test_case_c() -> None:
    js = paper_case("C")
    assert text(js, pdc.min_slack(js)) == ("4",)
    check_against_brute(js)


def test_exact_fit_is_feasible() -> None:
    js = make([(0, "0.1", "0.3"), (0, "0.2", "0.3")])
    a = pdc.analyse(js)
    assert a.feasible and a.min_slack == 0
    assert a.tightest.demand == a.tightest.length == js.to_int(Decimal("0.3"))


def test_zero_wcet_jobs() -> None:
    js = make([(1, 0, 5), (0, 2, 2), (3, 0, 3)])
    a = pdc.analyse(js)
    assert a.feasible
    assert [p.job for p in a.schedule] == [1]
    assert a.finish == (js.to_int(Decimal(1)), js.to_int(Decimal(2)), js.to_int(Decimal(3)))
    # job 2 alone: the zero-length window [3, 3] holds it with slack 0
    assert a.min_slack == 0 and a.wcet_margin[2] == 0
    check_against_brute(js)


def test_release_equals_deadline() -> None:
    js = make([(2, "0.5", 2)])
    a = pdc.analyse(js)
    assert not a.feasible and a.min_slack == -js.to_int(Decimal("0.5"))
    assert (a.tightest.t1, a.tightest.t2) == (js.to_int(Decimal(2)),) * 2
    assert pdc.unsat_core(js, a).jobs == (0,)
    assert make([(2, 0, 2)]).dec(pdc.min_slack(make([(2, 0, 2)]))) == 0


def test_tie_rules() -> None:
    # same deadline: earlier release first; same release too: earlier position first
    js = make([(1, 1, 10), (0, 1, 10), (0, 1, 10)])
    a = pdc.analyse(js)
    assert [p.job for p in a.schedule] == [1, 2, 0]
    # tightest: all windows below have slack 0; earliest t1, then earliest t2 wins
    js = make([(0, 1, 1), (1, 1, 2), (2, 1, 3)])
    a = pdc.analyse(js)
    assert a.min_slack == 0 and text(js, a.tightest.t1, a.tightest.t2) == ("0", "1")
    check_against_brute(js)


def test_preemption_and_merging() -> None:
    js = make([(0, 4, 10), (1, 1, 3), (2, 1, 20)])
    a = pdc.analyse(js)
    assert [(p.job, *text(js, p.start, p.end)) for p in a.schedule] == [
        (0, "0", "1"), (1, "1", "2"), (0, "2", "5"), (2, "5", "6")]
    check_against_brute(js)


def test_violations_order_and_limit() -> None:
    js = make([(0, 3, 2), (1, 3, 3), (2, 3, 4), (0, 1, 9)])
    a = pdc.analyse(js, max_violations=3)
    assert len(a.violations) == 3
    deficits = [v.deficit for v in a.violations]
    assert deficits == sorted(deficits, reverse=True)
    check_against_brute(js, max_violations=3)
    check_against_brute(js)
    assert pdc.analyse(js, max_violations=0).violations == ()


def test_extreme_magnitudes_stay_exact() -> None:
    """18 significant digits near 10^12 next to tiny units: no value is ever rounded."""
    big = Decimal("999999999990.000001")
    js = make([(big, "0.000003", big + Decimal("0.000005")), (big, "0.000002", big + Decimal("0.000005")),
               (0, "0.00000000000000001", "0.00000000000000001"), (0, "999999999989", "999999999999.9")])
    a = pdc.analyse(js)
    assert a.feasible and a.min_slack == 0  # the first two fill their 5 µs exactly, the tiny job its own window
    check_against_brute(js)
    js = js.replace_job(1, wcet=Decimal("0.00000200000000001"))
    assert not pdc.is_feasible(js)
    assert text(js, pdc.min_slack(js)) == ("-0.00000000000000001",)
    check_against_brute(js)


def test_unsat_core_needs_infeasible() -> None:
    js = paper_case("A")
    with pytest.raises(ValueError, match="infeasible"):
        pdc.unsat_core(js, pdc.analyse(js))


def test_empty_set() -> None:
    empty = JobSet.of([])
    assert pdc.is_feasible(empty)
    with pytest.raises(ValueError, match="empty"):
        pdc.analyse(empty)


# --------------------------------------------------------------------------------------------------
# Property tests


def halves(lo: int, hi: int) -> st.SearchStrategy[Decimal]:
    return st.integers(lo, hi).map(lambda k: Decimal(k) / 2)


@st.composite
def job_sets(draw: st.DrawFn, max_jobs: int = 6) -> JobSet:
    """Small sets on a half-second grid (many ties); WCETs mostly a tenth-multiple share of the job's span."""
    n = draw(st.integers(1, max_jobs))
    rows = []
    for _ in range(n):
        r = draw(halves(0, 12))
        span = draw(halves(0, 14))
        share = span * draw(st.integers(0, 10)) / 10
        c = draw(st.one_of(st.just(share), st.just(Decimal(0)), halves(1, 8), st.decimals("0", "4", places=1)))
        rows.append((r, c, r + span))
    return make(rows)


@pytest.mark.slow
@settings(max_examples=400, deadline=None)
@given(job_sets())
def test_against_brute_force(js: JobSet) -> None:
    check_against_brute(js)


@settings(max_examples=100, deadline=None)
@given(job_sets(), st.integers(0, 5))
def test_violation_limits(js: JobSet, limit: int) -> None:
    check_against_brute(js, max_violations=limit)


def random_set(rng: random.Random, n: int, horizon: int, zero_span: float = 0.1, load: float = 1.0) -> JobSet:
    """Integer releases and spans, WCETs in tenths up to `load` times the span (conflicts need several jobs)."""
    rows = []
    for _ in range(n):
        r = rng.randrange(horizon)
        span = 0 if rng.random() < zero_span else rng.randrange(1, horizon + 1)
        top = int(10 * span * load) if span else rng.choice([0, 0, 5])
        c = Decimal(rng.randrange(0, top + 1)) / 10 if rng.random() < 0.9 else Decimal(0)
        rows.append((r, c, r + span))
    return make(rows)


def test_seeded_random_small() -> None:
    rng = random.Random(20240601)
    for _ in range(2500):
        check_against_brute(random_set(rng, rng.randrange(1, 8), rng.choice([3, 6, 12])))


def test_seeded_random_medium() -> None:
    rng = random.Random(7)
    for _ in range(25):
        check_against_brute(random_set(rng, rng.randrange(15, 35), rng.choice([10, 40]), load=rng.choice([1.0, 0.1])))


def grid_check(js: JobSet) -> None:
    """An O(n^2) window grid on the scaled integers (row by row) for sets too big for `brute_windows`."""
    r, c, d = js.r, js.c, js.d
    rel, dls = sorted(set(r)), sorted(set(d))
    col = {v: b for b, v in enumerate(dls)}
    inf = 1 << 200
    grid = [[inf] * len(dls) for _ in rel]
    cnt = [0] * len(dls)
    held = [0] * len(dls)
    for a in range(len(rel) - 1, -1, -1):
        for j in range(len(r)):
            if r[j] == rel[a]:
                cnt[col[d[j]]] += c[j]
                held[col[d[j]]] += 1
        acc = jobs = 0
        for b, t2 in enumerate(dls):
            acc += cnt[b]
            jobs += held[b]
            if jobs:
                grid[a][b] = t2 - rel[a] - acc
    cells = [(grid[a][b], rel[a], dls[b]) for a in range(len(rel)) for b in range(len(dls)) if grid[a][b] < inf]
    cells.sort()
    an = pdc.analyse(js)
    assert an.min_slack == cells[0][0] and (an.tightest.t1, an.tightest.t2) == cells[0][1:]
    assert [(w.slack, w.t1, w.t2) for w in an.violations] == [x for x in cells if x[0] < 0][:100]
    for w in an.violations[:3]:
        assert w.jobs == tuple(j for j in range(len(r)) if r[j] >= w.t1 and d[j] <= w.t2)
    # wcet_margin_i: least cell with t1 <= r_i and t2 >= d_i, via prefix minima over rows, suffix over columns
    quad = [row[:] for row in grid]
    for a in range(len(rel)):
        for b in range(len(dls) - 2, -1, -1):
            quad[a][b] = min(quad[a][b], quad[a][b + 1])
        if a:
            quad[a] = [min(x, y) for x, y in zip(quad[a], quad[a - 1])]
    row_of = {v: a for a, v in enumerate(rel)}
    assert an.wcet_margin == tuple(quad[row_of[r[i]]][col[d[i]]] for i in range(len(r)))
    rowmin = [min(row) for row in grid]
    colmin = [min(grid[a][b] for a in range(len(rel))) for b in range(len(dls))]
    excl = []
    for i in range(len(r)):
        cand = rowmin[row_of[r[i]] + 1:] + colmin[:col[d[i]]]
        excl.append(min(cand) if cand and min(cand) < inf else None)
    assert pdc.exclusive_min_slack(js) == tuple(excl)
    check_schedule(js, an)


@pytest.mark.parametrize(("seed", "zero_span", "load"), [
    (5, 0, 0.02),  # feasible
    (20, 0, 0.022),  # 32 violated windows
    (10, 0, 0.022),  # over 100
    (4, 0.05, 1.0),  # heavily overloaded
])
def test_grid_medium(seed: int, zero_span: float, load: float) -> None:
    grid_check(random_set(random.Random(seed), 400, 300, zero_span=zero_span, load=load))


def test_unsat_core_large_window() -> None:
    """A wide violated window of many jobs: the core is computed quickly and passes the brute checks."""
    rng = random.Random(11)
    rows = [(rng.randrange(0, 50), Decimal(rng.randrange(1, 30)) / 10, 0) for _ in range(60)]
    js = make([(r, c, r + rng.randrange(5, 40)) for r, c, _ in rows])
    a = pdc.analyse(js)
    assert not a.feasible
    core = pdc.unsat_core(js, a)
    jobs = facts(js)
    assert list(core.jobs) == brute_core(jobs)


def test_listed_jobs_caps_at_the_limit_in_request_order() -> None:
    w = pdc.Window(0, 10, tuple(range(5)), 12)
    assert w.listed_jobs(3) == ((0, 1, 2), 5, True)
    assert w.listed_jobs(5) == ((0, 1, 2, 3, 4), 5, False)
    assert pdc.MAX_LISTED_JOBS == 1000
