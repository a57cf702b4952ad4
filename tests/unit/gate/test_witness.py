"""The witness in parts (app/gate/witness.py): cuts, soundness against lies, the stored script, cvc5."""

from __future__ import annotations

import dataclasses
import hashlib
import random
from decimal import Decimal

import cvc5
import pytest
import z3
from hypothesis import given, settings
from hypothesis import strategies as st

from app.gate import pdc, witness
from app.gate.model import JobSet

TIMEOUT_MS = 20_000
SMALL = witness.Sizes(split_min_jobs=20, part_min_jobs=8, part_max_jobs=12, parts_wanted=8)


def cvc5_answers(script: str) -> list[str]:
    """Every check-sat answer cvc5 gives on a whole script (one per part, across `(reset)`)."""
    tm = cvc5.TermManager()
    solver = cvc5.Solver(tm)
    symbols = cvc5.SymbolManager(tm)
    parser = cvc5.InputParser(solver, symbols)
    parser.setStringInput(cvc5.InputLanguage.SMT_LIB_2_6, script, "veriros")
    answers = []
    while True:
        cmd = parser.nextCommand()
        if cmd.isNull():
            break
        out = cmd.invoke(solver, symbols)
        if cmd.getCommandName() == "check-sat":
            answers.append(out.strip())
        else:
            assert "error" not in out, out
    return answers


def z3_answers(script: str) -> list[str]:
    """Every check-sat answer Z3 gives on a whole script, in one fresh context."""
    ctx = z3.Context()
    out = z3.Z3_eval_smtlib2_string(ctx.ref(), script)
    return [line for line in str(out).split() if line]


def spread(n: int, seed: int, load: float = 0.6) -> JobSet:
    """Feasible jobs with idle gaps between groups (many busy periods)."""
    rng = random.Random(seed)
    rows = []
    t = 0
    for i in range(n):
        c = rng.randint(1, 6)
        gap = rng.randint(0, int(c / load))
        r = max(0, t - rng.randint(0, 3))
        rows.append((f"j{i}", Decimal(r) / 4, Decimal(c) / 4, Decimal(t + c + gap + rng.randint(0, 6)) / 4))
        t += c + gap
    return JobSet.from_tuples(rows)


def brute_min_slack(js: JobSet) -> int:
    best = None
    for t1 in set(js.r):
        for t2 in set(js.d):
            held = [i for i in range(len(js)) if js.r[i] >= t1 and js.d[i] <= t2]
            if t1 <= t2 and held:
                v = t2 - t1 - sum(js.c[i] for i in held)
                best = v if best is None else min(best, v)
    assert best is not None
    return best


def test_parts_partition_the_jobs_and_join_in_time() -> None:
    for seed in range(20):
        js = spread(60, seed)
        a = pdc.analyse(js)
        assert a.feasible
        plan = witness.plan_of(js, a, sizes=SMALL)
        assert len(plan.parts) > 1, plan.reason
        jobs = [j for part in plan.parts for j in part.jobs]
        assert sorted(jobs) == list(range(len(js)))            # a partition
        assert sum(len(p.piece_job) for p in plan.parts) == len(a.schedule)
        for before, after in zip(plan.parts, plan.parts[1:]):
            assert before.hi == after.lo                      # the chains join
        for part in plan.parts:
            assert set(part.piece_job) <= set(part.jobs)      # no job's pieces cross a cut
            assert part.lo is not None and part.hi is not None
            assert part.lo <= part.piece_start[0] and part.piece_end[-1] <= part.hi
        for part in plan.parts:
            assert set(part.window_jobs) <= set(part.jobs)
            assert part.window_part == plan.parts[0].window_part
        assert plan.parts[0].window_b in plan.parts[plan.parts[0].window_part].jobs


def test_every_part_is_sat_and_other_solvers_agree() -> None:
    for seed in range(12):
        js = spread(40, 100 + seed)
        a = pdc.analyse(js)
        assert a.min_slack == brute_min_slack(js)
        out = witness.confirm_feasible(js, a, timeout_ms=TIMEOUT_MS, sizes=SMALL)
        assert out.answer == "sat", out.reason
        assert len(out.parts) > 1
        assert [p["answer"] for p in out.parts] == ["sat"] * len(out.parts)
        # the stored script is standalone: one `sat` per part from cvc5, and from Z3 read in one go
        assert cvc5_answers(out.script) == ["sat"] * len(out.parts)
        assert z3_answers(out.script) == ["sat"] * len(out.parts)


def test_the_provenance_names_each_part_by_its_bytes() -> None:
    js = spread(50, 7)
    out = witness.confirm_feasible(js, pdc.analyse(js), timeout_ms=TIMEOUT_MS, sizes=SMALL)
    raw = out.script.encode("utf-8")
    assert out.sha256 == hashlib.sha256(raw).hexdigest()
    offset = 0
    for k, part in enumerate(out.parts):
        assert part["part"] == k + 1 and part["offset"] == offset
        text = raw[offset:offset + int(part["length"])]  # type: ignore[call-overload]
        assert hashlib.sha256(text).hexdigest() == part["sha256"]
        assert text.startswith(b"; VeriROS CA gate instance")
        assert text.endswith(b"(check-sat)\n(exit)\n" if k == len(out.parts) - 1 else b"(check-sat)\n(reset)\n")
        assert cvc5_answers(text.decode()) == ["sat"]        # each part stands alone too
        offset += int(part["length"])  # type: ignore[call-overload]
    assert offset == len(raw)
    assert sum(int(p["jobs"]) for p in out.parts) == len(js)  # type: ignore[call-overload]


def test_a_lie_in_any_part_is_caught() -> None:
    js = spread(60, 3)
    a = pdc.analyse(js)
    for wrong in (a.min_slack + 1, a.min_slack - 1):
        out = witness.confirm_feasible(js, dataclasses.replace(a, min_slack=wrong), timeout_ms=TIMEOUT_MS,
                                       sizes=SMALL)
        assert out.answer == "unsat"
    plan = witness.plan_of(js, a, sizes=SMALL)
    last = plan.parts[-1]
    # the last part's first piece one unit shorter: its job no longer gets its WCET
    shorter = dataclasses.replace(last, piece_end=(last.piece_end[0] - 1, *last.piece_end[1:]))
    assert witness.check_part(shorter, TIMEOUT_MS).answer == "unsat"
    # a part whose pieces begin before the previous part's end: the chain does not join
    early = dataclasses.replace(last, lo=last.piece_start[0] + 1)
    assert witness.check_part(early, TIMEOUT_MS).answer == "unsat"


def test_an_infeasible_schedule_is_no_witness_in_parts() -> None:
    rows = [(f"j{i}", i, 1, i + 1) for i in range(30)] + [("late", 30, 2, 31)]
    js = JobSet.from_tuples(rows)
    a = pdc.analyse(js)
    assert not a.feasible
    assert witness.confirm_feasible(js, a, timeout_ms=TIMEOUT_MS, sizes=SMALL).answer == "unsat"


def test_one_busy_period_still_splits_between_jobs() -> None:
    # back to back, never idle: one busy period, yet no job is in progress between two jobs
    js = JobSet.from_tuples([(f"j{i}", i, 1, i + 3) for i in range(40)])
    a = pdc.analyse(js)
    plan = witness.plan_of(js, a, sizes=SMALL)
    assert len(plan.parts) > 1 and "no job is in progress" in plan.reason
    out = witness.confirm_feasible(js, a, timeout_ms=TIMEOUT_MS, sizes=SMALL)
    assert out.answer == "sat" and js.dec(a.min_slack) == 2


def test_a_window_spanning_parts_is_summed_across_them() -> None:
    # released together, run in deadline order: the tightest window is [0, 100], the whole schedule
    js = JobSet.from_tuples([(f"j{i}", 0, 1, 50 + i) for i in range(39)] + [("last", 0, 61, 100)])
    a = pdc.analyse(js)
    assert js.dec(a.min_slack) == 0
    plan = witness.plan_of(js, a, sizes=SMALL)
    assert len(plan.parts) > 1
    assert sum(len(p.window_jobs) for p in plan.parts) == 40
    out = witness.confirm_feasible(js, a, timeout_ms=TIMEOUT_MS, sizes=SMALL)
    assert out.answer == "sat" and cvc5_answers(out.script) == ["sat"] * len(plan.parts)
    # a wrong share in the part that states the slack, or a wrong sum claimed by another part, is caught
    home = plan.parts[plan.parts[0].window_part]
    assert home.window_sums
    lying = dataclasses.replace(home, window_sums=(home.window_sums[0] + 1, *home.window_sums[1:]))
    assert witness.check_part(lying, TIMEOUT_MS).answer == "unsat"
    other = next(p for p in plan.parts if p.window_jobs and p.index != home.index)
    shifted = dataclasses.replace(other, c=tuple(x + 1 if j == other.window_jobs[0] else x
                                                 for j, x in zip(other.jobs, other.c)))
    assert witness.check_part(shifted, TIMEOUT_MS).answer == "unsat"
    # a job outside the window claimed inside it: t1 past its release
    late_t1 = dataclasses.replace(other, window_t1=other.window_t1 + 1)
    assert witness.check_part(late_t1, TIMEOUT_MS).answer == "unsat"


def test_a_job_preempted_across_everything_leaves_one_part() -> None:
    rows = [("long", 0, 100, 1000)] + [(f"s{i}", 2 * i, 1, 2 * i + 1) for i in range(1, 40)]
    js = JobSet.from_tuples(rows)
    a = pdc.analyse(js)
    plan = witness.plan_of(js, a, sizes=SMALL)
    assert len(plan.parts) == 1 and plan.reason.startswith("one part")
    out = witness.confirm_feasible(js, a, timeout_ms=TIMEOUT_MS, sizes=SMALL)
    assert out.answer == "sat" and out.reason == plan.reason


def test_zero_wcet_jobs_go_with_the_part_of_their_release() -> None:
    rows = [(f"j{i}", 2 * i, 1, 2 * i + 1) for i in range(40)] + [("z", 61, 0, 61)]
    js = JobSet.from_tuples(rows)
    a = pdc.analyse(js)
    plan = witness.plan_of(js, a, sizes=SMALL)
    [home] = [p for p in plan.parts if 40 in p.jobs]
    assert home.lo is not None and home.hi is not None and home.lo <= js.r[40] <= home.hi
    assert witness.confirm_feasible(js, a, timeout_ms=TIMEOUT_MS, sizes=SMALL).answer == "sat"


def test_small_sets_are_one_part_with_the_defaults() -> None:
    js = spread(50, 1)
    plan = witness.plan_of(js, pdc.analyse(js))
    assert len(plan.parts) == 1 and str(witness.SPLIT_MIN_JOBS) in plan.reason


@pytest.mark.parametrize("answers,expected", [
    (["sat", "sat"], "sat"), (["sat", "unknown"], "unknown"), (["unknown", "unsat", "sat"], "unsat"),
    ([], "unknown"), (["unknown"], "unknown"),
])
def test_unknown_is_never_read_as_a_verdict(answers: list[str], expected: str) -> None:
    assert witness.combined_answer(answers) == expected  # type: ignore[arg-type]


def test_a_timeout_in_one_part_names_it() -> None:
    js = spread(60, 5)
    a = pdc.analyse(js)
    plan = witness.plan_of(js, a, sizes=SMALL)
    results = [witness.check_part(p, TIMEOUT_MS) for p in plan.parts]
    results[1] = dataclasses.replace(results[1], answer="unknown")
    out = witness.outcome(plan, results, 0.0)
    assert out.answer == "unknown"
    assert out.reason is not None and out.reason.startswith(f"Z3 did not answer part(s) 2 of {len(results)}")


TINY = witness.Sizes(split_min_jobs=4, part_min_jobs=2, part_max_jobs=3, parts_wanted=8)


@settings(max_examples=80, deadline=None)
@given(st.lists(st.tuples(st.integers(0, 40), st.integers(0, 6), st.integers(0, 20)), min_size=4, max_size=14))
def test_random_sets_in_tiny_parts_agree_with_brute_force(rows: list[tuple[int, int, int]]) -> None:
    js = JobSet.from_tuples([(f"j{i}", Decimal(r) / 2, Decimal(c) / 2, Decimal(r + w) / 2)
                             for i, (r, c, w) in enumerate(rows)])
    a = pdc.analyse(js)
    assert a.min_slack == brute_min_slack(js)
    out = witness.confirm_feasible(js, a, timeout_ms=TIMEOUT_MS, sizes=TINY)
    assert out.answer == ("sat" if a.feasible else "unsat")
    assert cvc5_answers(out.script).count("unsat") == [p["answer"] for p in out.parts].count("unsat")
    if a.feasible:
        for wrong in (a.min_slack + 1, a.min_slack - 1):
            lie = witness.confirm_feasible(js, dataclasses.replace(a, min_slack=wrong), timeout_ms=TIMEOUT_MS,
                                           sizes=TINY)
            assert lie.answer == "unsat"
