"""The Z3 side of the gate (SPEC §3): encodings, three-valued answers, cores, timeouts, cvc5 agreement."""

from __future__ import annotations

import dataclasses
import hashlib
import json
import random
import threading
import time
from concurrent.futures import ThreadPoolExecutor
from decimal import Decimal
from fractions import Fraction
from typing import Any

import cvc5
import pytest
import z3
from hypothesis import given, settings
from hypothesis import strategies as st

from app.gate import pdc, smt, witness
from app.gate.model import Job, JobSet
from tests.support import exact_cases

CASES: dict[str, Any] = exact_cases()
TIMEOUT_MS = 20_000  # generous: these checks must answer, not time out, on a loaded CI machine


def case_jobset(name: str) -> JobSet:
    return JobSet.of(Job(j["id"], Decimal(j["release"]), Decimal(j["wcet"]), Decimal(j["deadline"]))
                     for j in CASES[name]["request"]["jobs"])


def cvc5_run(script: str) -> tuple[str, tuple[str, ...] | None]:
    """Evaluate a whole SMT-LIB2 script with cvc5: (check-sat answer, unsat core names if printed)."""
    tm = cvc5.TermManager()
    solver = cvc5.Solver(tm)
    symbols = cvc5.SymbolManager(tm)
    parser = cvc5.InputParser(solver, symbols)
    parser.setStringInput(cvc5.InputLanguage.SMT_LIB_2_6, script, "veriros")
    answer, core = "none", None
    while True:
        cmd = parser.nextCommand()
        if cmd.isNull():
            break
        out = cmd.invoke(solver, symbols)
        name = cmd.getCommandName()
        if name == "check-sat":
            answer = out.strip()
        elif name == "get-unsat-core":
            core = tuple(out.replace("(", " ").replace(")", " ").split())
        else:
            assert "error" not in out, out
    return answer, core


def brute(js: JobSet) -> int | None:
    """Reference min window slack over every release/deadline window that holds a job (None: no window)."""
    best: int | None = None
    for t1 in set(js.r):
        for t2 in set(js.d):
            if t1 > t2:
                continue
            held = [i for i in range(len(js)) if js.r[i] >= t1 and js.d[i] <= t2]
            if held:
                slack = t2 - t1 - sum(js.c[i] for i in held)
                best = slack if best is None else min(best, slack)
    return best


def random_jobset(rng: random.Random, n: int) -> JobSet:
    rows = []
    for i in range(n):
        r = rng.randint(0, 40)
        c = rng.randint(0, 15)
        d = r + rng.randint(0, 30)
        rows.append((f"j{i}", Decimal(r) / 10, Decimal(c) / 10, Decimal(d) / 10))
    return JobSet.from_tuples(rows)


def check(js: JobSet, timeout_ms: int = TIMEOUT_MS) -> tuple[pdc.Analysis, smt.SmtOutcome]:
    """The gate's two Z3 calls as the service makes them."""
    analysis = pdc.analyse(js)
    if analysis.feasible:
        return analysis, witness.confirm_feasible(js, analysis, timeout_ms=timeout_ms)
    return analysis, smt.confirm_infeasible(js, pdc.unsat_core(js, analysis), timeout_ms=timeout_ms)


# --------------------------------------------------------------------------------------------------
# The paper's cases and exact arithmetic


def test_case_a_is_sat_with_the_witness_encoding() -> None:
    js = case_jobset("A")
    analysis, out = check(js)
    assert out.answer == "sat"
    assert out.encoding == "witness"
    assert out.core is None
    assert out.solver == f"z3 {z3.get_version_string()}"
    assert out.elapsed_ms >= out.build_ms > 0
    assert "(set-logic QF_LRA)" in out.script
    assert "(assert (! (= MS 2.4) :named min_slack_claim))" in out.script
    # one tracked fact assertion per job, the WCET untracked as non-negative
    assert "(assert (! (and (= C_0 3.6) (= R_0 0.0) (= D_0 6.0)) :named job_0))" in out.script
    assert out.script.count(":named job_") == 3
    assert "(>= C_2 0)" in out.script
    assert cvc5_run(out.script) == ("sat", None)


def test_case_b_is_unsat_and_the_core_is_all_four_jobs() -> None:
    js = case_jobset("B")
    analysis, out = check(js)
    assert out.answer == "unsat"
    assert out.encoding == "violated-window"
    assert out.core == (0, 1, 2, 3)
    assert [js.ids[i] for i in out.core] == CASES["B"]["expect"]["core"]
    assert cvc5_run(out.script) == ("unsat", ("job_0", "job_1", "job_2", "job_3"))


def test_case_c_is_sat() -> None:
    _, out = check(case_jobset("C"))
    assert out.answer == "sat"
    assert "(= MS 4.0)" in out.script


def test_point_one_plus_point_two_fits_in_point_three_exactly() -> None:
    fits = JobSet.from_tuples([("a", "0", "0.1", "0.3"), ("b", "0", "0.2", "0.3")])
    analysis, out = check(fits)
    assert analysis.min_slack == 0
    assert out.answer == "sat"
    assert "(= C_0 0.1)" in out.script and "(= C_1 0.2)" in out.script and "(= D_0 0.3)" in out.script
    assert cvc5_run(out.script)[0] == "sat"

    too_tight = JobSet.from_tuples([("a", "0", "0.1", "0.2999999999"), ("b", "0", "0.2", "0.2999999999")])
    _, out = check(too_tight)
    assert out.answer == "unsat"
    assert out.core == (0, 1)
    assert cvc5_run(out.script)[0] == "unsat"


def test_numbers_are_exact_decimals_at_every_scale() -> None:
    assert smt.decimal_literal(36, 1) == "3.6"
    assert smt.decimal_literal(100, 1) == "10.0"
    assert smt.decimal_literal(7, 0) == "7.0"
    assert smt.decimal_literal(5, 7) == "0.0000005"
    assert smt.decimal_literal(-24, 1) == "(- 2.4)"
    assert smt.decimal_literal(0, 3) == "0.0"
    # 18 significant digits just below 10^12, next to a tiny WCET
    js = JobSet.from_tuples([("big", "999999999999.999999", "0.000001", "1000000000000.000000"),
                             ("small", "0", "0.000001", "0.000001")])
    analysis, out = check(js)
    assert analysis.feasible and analysis.min_slack == 0
    assert out.answer == "sat"
    assert "(= R_0 999999999999.999999)" in out.script


def test_the_sha256_covers_the_exact_script() -> None:
    for name in ("A", "B"):
        _, out = check(case_jobset(name))
        assert out.sha256 == hashlib.sha256(out.script.encode("utf-8")).hexdigest()
        assert len(out.sha256) == 64


def test_scripts_are_deterministic() -> None:
    js = case_jobset("A")
    analysis = pdc.analyse(js)
    first = witness.confirm_feasible(js, analysis, timeout_ms=TIMEOUT_MS)
    second = witness.confirm_feasible(js, analysis, timeout_ms=TIMEOUT_MS)
    assert first.script == second.script and first.sha256 == second.sha256
    other_seed = witness.confirm_feasible(js, analysis, timeout_ms=TIMEOUT_MS, seed=7)
    assert "(set-option :random-seed 7)" in other_seed.script
    assert other_seed.answer == "sat"


def test_zero_wcet_jobs_finish_at_their_release() -> None:
    js = JobSet.from_tuples([("z", "2", "0", "2"), ("a", "0", "1", "3"), ("z2", "1", "0", "5")])
    analysis, out = check(js)
    assert analysis.feasible and analysis.min_slack == 0
    assert out.answer == "sat"
    assert "(assert (and (>= C_0 0) (= C_0 0.0) (<= 2.0 (- 2.0 MS))))" in out.script

    lone = JobSet.from_tuples([("x", "1", "0.5", "1")])  # C > 0 with r = d is infeasible on its own
    _, out = check(lone)
    assert out.answer == "unsat" and out.core == (0,)


# --------------------------------------------------------------------------------------------------
# Job ids that could break a script


WEIRD_IDS = ["line\nbreak", "semi;colon", "pipe|quoted|", "ünï©ødé ✓", "paren) (assert false)",
             'quote"back\\slash', "cr\rlf\r\n", "sep\u2028\u2029", "nul\x00del\x7f", "tab\there", ";", "|"]


@pytest.mark.parametrize("feasible", [True, False])
def test_weird_ids_give_valid_standalone_scripts(feasible: bool) -> None:
    wcet = "1" if feasible else "2"
    js = JobSet.from_tuples([(job_id, str(i), wcet, str(i + 2)) for i, job_id in enumerate(WEIRD_IDS)])
    _, out = check(js)
    assert out.answer == ("sat" if feasible else "unsat")
    assert out.script.isascii() and "\r" not in out.script
    lines = out.script.split("\n")
    mapping = [line for line in lines if line.startswith("; job_")]
    in_script = range(len(WEIRD_IDS)) if feasible else out.core or ()
    assert len(mapping) == len(in_script)
    # every id survives its comment line and maps back to the right index
    for line in mapping:
        index, encoded = line[len("; job_"):].split(" ", 1)
        assert json.loads(encoded) == WEIRD_IDS[int(index)]
    # nothing but comments and commands: no id text leaked onto a line of its own
    assert all(line.startswith((";", "(")) for line in lines if line)
    assert cvc5_run(out.script)[0] == out.answer


@settings(max_examples=300, deadline=None)
@given(st.text(min_size=1, max_size=40))
def test_id_comments_are_the_json_string_in_printable_ascii(job_id: str) -> None:
    encoded = smt.id_comment(job_id)
    assert json.loads(encoded) == job_id
    assert encoded.isascii() and encoded.isprintable()


# --------------------------------------------------------------------------------------------------
# Agreement: Z3, cvc5, the direct algorithm and a brute-force reference


def test_random_small_sets_agree_with_cvc5_and_brute_force() -> None:
    rng = random.Random(20240611)
    seen = {"sat": 0, "unsat": 0}
    for _ in range(120):
        js = random_jobset(rng, rng.randint(1, 7))
        analysis, out = check(js)
        reference = brute(js)
        assert reference is not None
        assert out.answer == ("sat" if reference >= 0 else "unsat")
        answer, core = cvc5_run(out.script)
        assert answer == out.answer
        if out.answer == "sat":
            assert analysis.min_slack == reference  # the value the script claims and Z3 confirmed
        else:
            irreducible = pdc.unsat_core(js, analysis).jobs
            assert out.core == tuple(sorted(irreducible))
            assert core is not None and sorted(int(n[4:]) for n in core) == sorted(irreducible)
        seen[out.answer] += 1
    assert seen["sat"] >= 20 and seen["unsat"] >= 20


@settings(max_examples=60, deadline=None)
@given(st.lists(st.tuples(st.integers(0, 30), st.integers(0, 12), st.integers(0, 25)), min_size=1, max_size=6))
def test_witness_rejects_a_wrong_min_slack_claim(rows: list[tuple[int, int, int]]) -> None:
    js = JobSet.from_tuples([(f"j{i}", Decimal(r) / 4, Decimal(c) / 4, Decimal(r + w) / 4)
                             for i, (r, c, w) in enumerate(rows)])
    analysis = pdc.analyse(js)
    if not analysis.feasible:
        # the EDF schedule of an infeasible set is no witness
        assert witness.confirm_feasible(js, analysis, timeout_ms=TIMEOUT_MS).answer == "unsat"
        return
    assert witness.confirm_feasible(js, analysis, timeout_ms=TIMEOUT_MS).answer == "sat"
    for wrong in (analysis.min_slack + 1, analysis.min_slack - 1):
        lying = dataclasses.replace(analysis, min_slack=wrong)
        assert witness.confirm_feasible(js, lying, timeout_ms=TIMEOUT_MS).answer == "unsat"


def test_witness_rejects_a_schedule_with_overlapping_or_short_pieces() -> None:
    js = case_jobset("A")
    analysis = pdc.analyse(js)
    first, second, third = analysis.schedule
    overlap = (first, pdc.Piece(second.job, second.start - 1, second.end - 1), third)  # [3, 5) runs into [0, 3.6)
    short = (first, pdc.Piece(second.job, second.start, second.end - 1), third)
    early = (pdc.Piece(first.job, first.start, first.end), second, pdc.Piece(third.job, 7, 10))  # before r = 8
    for schedule in (overlap, short, early):
        bad = dataclasses.replace(analysis, schedule=schedule)
        assert witness.confirm_feasible(js, bad, timeout_ms=TIMEOUT_MS).answer == "unsat"


def test_witness_rejects_a_window_that_is_not_the_tightest() -> None:
    js = JobSet.from_tuples([("a", "0", "1", "4"), ("b", "5", "0.5", "6"), ("c", "0", "1", "10")])
    analysis = pdc.analyse(js)
    assert js.dec(analysis.min_slack) == Decimal("0.5")
    out = witness.confirm_feasible(js, analysis, timeout_ms=TIMEOUT_MS)
    assert out.answer == "sat"
    assert "(assert (= MS (- (- D_1 R_1) C_1)))" in out.script
    [part] = witness.plan_of(js, analysis).parts
    # [0, 10] holding all three: slack 7.5, not the claimed 0.5
    wide = dataclasses.replace(part, window_a=0, window_b=2, window_t1=0, window_t2=100, window_jobs=(0, 1, 2))
    bad = witness.check_part(wide, TIMEOUT_MS)
    assert bad.answer == "unsat"
    # the script itself states that the window's jobs lie inside it
    assert "(assert (and (<= 4.0 D_2) (<= R_0 5.0) (<= 6.0 D_2) (<= R_0 0.0)))" in bad.script


def test_violated_window_is_sat_for_a_window_that_fits() -> None:
    js = case_jobset("A")
    out = smt.confirm_infeasible(js, pdc.Window(0, 11, (0, 1), 56), timeout_ms=TIMEOUT_MS)
    assert out.answer == "sat" and out.core is None
    assert cvc5_run(out.script)[0] == "sat"


def test_naive_baseline_agrees_with_the_gate() -> None:
    assert smt.naive_check(case_jobset("A"), timeout_ms=TIMEOUT_MS) == "sat"
    assert smt.naive_check(case_jobset("B"), timeout_ms=TIMEOUT_MS) == "unsat"
    rng = random.Random(7)
    for _ in range(40):
        js = random_jobset(rng, rng.randint(1, 8))
        reference = brute(js)
        assert reference is not None
        assert smt.naive_check(js, timeout_ms=TIMEOUT_MS) == ("sat" if reference >= 0 else "unsat")


# --------------------------------------------------------------------------------------------------
# Three-valued answers: errors and timeouts are `unknown`, never a verdict


def pigeonhole(n: int) -> str:
    """n pigeons, n - 1 holes, as QF_LRA: unsat, and hard enough to take Z3 tens of seconds at n = 11."""
    lines = ["(set-logic QF_LRA)"]
    for i in range(n):
        lines.append(f"(declare-const x{i} Real)")
        lines.append("(assert (or " + " ".join(f"(= x{i} {h}.0)" for h in range(n - 1)) + "))")
    lines.append("(assert (distinct " + " ".join(f"x{i}" for i in range(n)) + "))")
    lines.append("(check-sat)")
    return "\n".join(lines) + "\n"


def test_a_timeout_during_the_check_is_unknown_and_prompt() -> None:
    global_timeout = z3.get_param("timeout")
    started = time.perf_counter()
    assert smt.evaluate(pigeonhole(11), timeout_ms=200) == ("unknown", None)
    assert time.perf_counter() - started < 5
    # the timeout is per context: Z3's process-global parameters are untouched
    assert z3.get_param("timeout") == global_timeout


def test_a_timeout_during_parsing_is_unknown() -> None:
    rng = random.Random(3)
    rows = []
    t = 0
    for i in range(4000):
        t += rng.randint(0, 20)
        rows.append((f"j{i}", t, rng.randint(1, 8), t + rng.randint(60, 200)))
    js = JobSet.from_tuples(rows)
    analysis = pdc.analyse(js)
    assert analysis.feasible
    out = witness.confirm_feasible(js, analysis, timeout_ms=1)
    assert len(smt.script_slices(out.script)) > 1
    assert out.answer == "unknown"
    assert [part["answer"] for part in out.parts] == ["unknown"] * len(out.parts)
    assert out.elapsed_ms < 2000
    # with time to spare the same instance is confirmed
    assert witness.confirm_feasible(js, analysis, timeout_ms=60_000).answer == "sat"


def test_errors_are_unknown_even_when_z3_goes_on_to_answer() -> None:
    # Z3 reports the bad assertion, skips it and would print `sat`: that is no answer
    script = "(declare-const x Real)\n(assert (= x y))\n(assert (> x 0.0))\n(check-sat)\n"
    assert smt.evaluate(script, timeout_ms=TIMEOUT_MS) == ("unknown", None)
    assert smt.evaluate("(check-sat-please)\n", timeout_ms=TIMEOUT_MS) == ("unknown", None)
    assert smt.evaluate("", timeout_ms=TIMEOUT_MS) == ("unknown", None)
    with pytest.raises(ValueError, match="timeout_ms"):
        smt.evaluate("(check-sat)\n", timeout_ms=0)


@pytest.mark.parametrize("text, want_core, expected", [
    ("sat\n", False, ("sat", None)),
    ("sat\n(error \"line 9 column 1: unsat core is not available\")\n", True, ("sat", None)),
    ("unsat\n(job_3 job_1 min_slack_claim)\n", True, ("unsat", (1, 3))),
    ("unsat\n(\njob_0\njob_12\n)\n", True, ("unsat", (0, 12))),
    ("unsat\n(error \"no core\")\n", True, ("unsat", None)),
    ("unsat\n", False, ("unsat", None)),
    ("unknown\n", False, ("unknown", None)),
    ("timeout\n", False, ("unknown", None)),
    ("(error \"line 2 column 10: unknown constant y\")\nsat\n", False, ("unknown", None)),
    ("", True, ("unknown", None)),
    ("satisfiable\n", False, ("unknown", None)),
])
def test_parse_output(text: str, want_core: bool, expected: tuple[str, tuple[int, ...] | None]) -> None:
    assert smt.parse_output(text, want_core) == expected


def test_concurrent_checks_use_their_own_contexts() -> None:
    rng = random.Random(11)
    sets = [random_jobset(rng, rng.randint(2, 7)) for _ in range(24)]
    expected = {i: ("sat" if (brute(js) or 0) >= 0 else "unsat") for i, js in enumerate(sets)}

    def run(i: int) -> tuple[int, str, str]:
        _, out = check(sets[i])
        return i, out.answer, threading.current_thread().name

    with ThreadPoolExecutor(max_workers=6) as pool:
        results = list(pool.map(run, range(len(sets))))
    assert {i: answer for i, answer, _ in results} == expected
    assert len({name for _, _, name in results}) > 1


def test_exact_decimals_reach_the_solver_unrounded() -> None:
    # one part in 10^18 decides: a float would round both sides to the same value
    js = JobSet.from_tuples([("a", "0", "0.300000000000000001", "0.3")])
    _, out = check(js)
    assert out.answer == "unsat"
    assert Fraction("0.300000000000000001") > Fraction("0.3")


def test_a_negative_seed_is_refused() -> None:
    js = case_jobset("A")
    with pytest.raises(ValueError, match="seed"):
        witness.confirm_feasible(js, pdc.analyse(js), timeout_ms=TIMEOUT_MS, seed=-1)


def test_only_the_rejection_script_asks_for_unsat_cores() -> None:
    # core tracking slows Z3 down on 100 000 named facts; the witness is expected sat and needs none
    _, admitted = check(case_jobset("A"))
    _, rejected = check(case_jobset("B"))
    assert "(set-option :produce-unsat-cores true)" not in admitted.script.splitlines()
    assert "(set-option :produce-unsat-cores true)" in rejected.script.splitlines()
    assert rejected.script.rstrip().endswith("(check-sat)\n(get-unsat-core)\n(exit)")
