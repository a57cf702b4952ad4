"""The `witness` encoding (SPEC §3), cut into parts that Z3 checks one by one, each in a fresh context.

A feasible set's EDF schedule is confirmed by Z3 as one or more **parts**. Part p holds a set of jobs
J_p (the J_p partition J) and exactly their schedule pieces, which lie inside [lo_p, hi_p], with
hi_p = lo_{p+1}. Its instance asserts, for the claimed min_slack m (the constant MS, the same in every
part):

* every job i of J_p: C_i fixed by its tracked fact, C_i >= 0, its pieces inside [r_i, d_i - MS] and
  their lengths summing to C_i;
* its pieces in time order do not overlap, between lo_p and hi_p: one chain
  `(<= lo_p s_0 e_0 s_1 e_1 ... hi_p)`;
* MS >= 0;
* for the tightest window W = [t1, t2] (bounding jobs a, b): W's jobs in J_p lie inside [t1, t2], and
  either their WCETs sum to the constant sigma_p (every part holding some of W's jobs but b), or, in the
  part holding b, MS = (D_b - t1) - (the C of W's jobs there + the sigma_q of the other parts).

**Why `sat` of every part proves the whole claim** (feasible, min_slack = m):

1. The parts' pieces together form one schedule of J: within a part they do not overlap (its chain), and
   part p's pieces end by hi_p = lo_{p+1}, where part p+1's begin, so the chains join into one. Every
   job has its pieces in one part, getting exactly C_i inside [r_i, d_i - m].
2. A schedule in which every job runs inside [r_i, d_i - m] gives every PDC window slack >= m: the jobs
   of window [t1, t2] (r_i >= t1, d_i <= t2) run, without overlap, inside [t1, t2 - m], so their demand
   is at most t2 - t1 - m. With m >= 0 every window fits: J is feasible.
3. W's listed jobs are distinct (the parts partition J) and lie in the window [t1, t2] = [r_a, d_b]; each
   part confirms its share sigma_q against its own facts, so their WCETs sum to t2 - t1 - m. The window's
   demand is at least that, its slack at most m. Hence min_slack = m exactly.

Where the parts are cut: only at a time t where no job is in progress (every job that ran before t has
finished by t), so no job's pieces cross a cut. Idle points of the schedule (the ends of busy periods) are
such times, but so is every moment between two jobs that no preempted job spans: ONE long busy period
splits too, and W may span several parts (3.). A schedule with no such time (one job preempted across
everything) stays one part, and Z3 may then run out of time on a large one: `best_effort`, with the reason.

W is found from the schedule: k = a job of least d_k - f_k (= min_slack, SPEC §2); walking back from f_k
over contiguous pieces of jobs with deadline <= d_k to t1, every job run in [t1, f_k] was released at or
after t1 (EDF would have run it before t1 otherwise) and finishes by f_k, so their WCETs sum to f_k - t1
and the window [t1, d_k] over them has slack d_k - f_k.

The script kept for the certificate (`GET .../smt`) is the parts' texts concatenated, each ending in
`(check-sat)` and `(reset)` (the last in `(exit)`): one standalone SMT-LIB2 script any solver answers
`sat` once per part, and exactly the bytes Z3 evaluated, part by part. The provenance lists every part's
byte range and SHA-256.
"""

from __future__ import annotations

import hashlib
import time
from bisect import bisect_right
from collections.abc import Sequence
from dataclasses import dataclass
from typing import TYPE_CHECKING

from app.gate.model import JobSet

if TYPE_CHECKING:
    from app.gate.pdc import Analysis
from app.gate.smt import ENCODING_WITNESS, Answer, SmtOutcome, evaluate, solver_name
from app.gate.smt import decimal_literal as _lit
from app.gate.smt import id_comment as _id_comment

# Parts are cut only for sets of at least SPLIT_MIN_JOBS jobs, into parts of at least PART_MIN_JOBS: a
# part costs a process round trip and a fresh context (a few ms), which small sets do not repay.
SPLIT_MIN_JOBS = 4000
PART_MIN_JOBS = 2000
# Enough parts that two worker processes share the load evenly ...
TARGET_PARTS = 8
# ... and none so large that Z3 nears the solver timeout on it (z3 5.5: 0.12-0.3 s for 2 000 jobs on
# a loaded 2-core machine, against VERIROS_SMT_TIMEOUT_MS = 2000 per part).
PART_MAX_JOBS = 2000

_CHAIN_LINK = 1024  # boundaries per `(<= ...)` link of the non-overlap chain


@dataclass(frozen=True)
class TightWindow:
    """The tightest window's bounding jobs and the jobs it lists (global indices, ascending)."""

    a: int
    b: int
    jobs: tuple[int, ...]


@dataclass(frozen=True)
class PartSpec:
    """Everything a worker needs to write and check one part (plain values, cheap to send to a process)."""

    index: int
    count: int
    total_jobs: int
    places: int
    seed: int
    min_slack: int
    lo: int | None                      # chain bounds; None when the part has no piece
    hi: int | None
    jobs: tuple[int, ...]               # global indices, ascending
    ids: tuple[str, ...]                # their ids
    r: tuple[int, ...]
    c: tuple[int, ...]
    d: tuple[int, ...]
    piece_job: tuple[int, ...]          # the part's pieces in time order (global job index, start, end)
    piece_start: tuple[int, ...]
    piece_end: tuple[int, ...]
    window_part: int                    # the part holding W's job b: it states MS = W's slack
    window_a: int                       # W's bounding jobs (global indices) and its bounds t1 = r_a, t2 = d_b
    window_b: int
    window_t1: int
    window_t2: int
    window_jobs: tuple[int, ...]        # W's jobs in this part (global indices, ascending)
    window_sums: tuple[int, ...]        # in the window part: the sum of C over W's jobs in every other part
                                        # that holds some (each such part asserts its own sum)


@dataclass(frozen=True)
class PartResult:
    """One part as Z3 saw it: its exact text and Z3's answer."""

    index: int
    jobs: int
    script: str
    answer: Answer
    elapsed_ms: float                   # building the text plus Z3
    build_ms: float = 0.0               # building the text alone


@dataclass(frozen=True)
class Plan:
    """How a feasible set's witness is cut, and why into this many parts."""

    parts: tuple[PartSpec, ...]
    reason: str


# ---------------------------------------------------------------------------------------------------
# Planning


def tightest_window(d: Sequence[int], finish: Sequence[int], pj: Sequence[int], ps: Sequence[int],
                    pe: Sequence[int], r: Sequence[int]) -> TightWindow:
    """W from the EDF schedule (see the module docstring)."""
    n = len(d)
    k = min(range(n), key=lambda i: (d[i] - finish[i], i))
    last = -1
    for idx in range(len(pj) - 1, -1, -1):
        if pj[idx] == k:
            last = idx
            break
    if last < 0:  # C_k = 0: k alone, in [r_k, d_k]
        return TightWindow(k, k, (k,))
    dk = d[k]
    first = last
    while first > 0 and pe[first - 1] == ps[first] and d[pj[first - 1]] <= dk:
        first -= 1
    jobs = tuple(sorted(set(pj[first:last + 1])))
    t1 = ps[first]
    a = min((j for j in jobs if r[j] == t1), default=-1)
    if a < 0:  # pragma: no cover - proved: the job running at t1 was released at t1
        raise RuntimeError("witness: the tightest stretch does not start at a release")
    b = min((j for j in jobs if d[j] == dk))
    return TightWindow(a, b, jobs)


@dataclass(frozen=True)
class Sizes:
    """When to cut and how large parts are (the defaults above; tests use small ones)."""

    split_min_jobs: int = SPLIT_MIN_JOBS
    part_min_jobs: int = PART_MIN_JOBS
    part_max_jobs: int = PART_MAX_JOBS
    parts_wanted: int = TARGET_PARTS


def plan(js: JobSet, finish: Sequence[int], pj: Sequence[int], ps: Sequence[int], pe: Sequence[int],
         min_slack: int, *, seed: int = 0, sizes: Sizes = Sizes()) -> Plan:
    """Cut the EDF witness of a feasible set into parts (see the module docstring for the soundness)."""
    n = len(js)
    r, c, d = js.r, js.c, js.d
    window = tightest_window(d, finish, pj, ps, pe, r)
    npieces = len(pj)
    cuts: list[int] = []           # piece positions where a new part starts
    reason: str
    if n < sizes.split_min_jobs or sizes.parts_wanted <= 1 or npieces == 0:
        reason = f"one part: {n} jobs (parts are cut from {sizes.split_min_jobs} jobs on)"
    else:
        size = min(sizes.part_max_jobs, max(sizes.part_min_jobs, -(-n // sizes.parts_wanted)))
        first_piece = [-1] * n
        last_piece = [-1] * n
        for idx, j in enumerate(pj):
            if first_piece[j] < 0:
                first_piece[j] = idx
            last_piece[j] = idx
        open_jobs = 0
        since = 0                  # jobs begun since the last cut
        begun = 0
        for idx in range(npieces - 1):
            j = pj[idx]
            if first_piece[j] == idx:
                open_jobs += 1
                since += 1
                begun += 1
            if last_piece[j] == idx:
                open_jobs -= 1
            if open_jobs == 0 and since >= size and n - begun >= size // 2:
                cuts.append(idx + 1)
                since = 0
        if cuts:
            reason = f"{len(cuts) + 1} parts cut where no job is in progress"
        else:
            reason = ("one part: the EDF schedule has no moment between jobs where no preempted job is"
                      " still in progress")
    bounds = [0, *cuts, npieces]
    count = len(bounds) - 1
    # chain bounds: part p spans [lo_p, hi_p], hi_p = lo_{p+1} = the end of its last piece
    los = [ps[0] if npieces else 0] + [pe[k - 1] for k in cuts]
    members: list[list[int]] = [[] for _ in range(count)]
    seen = [False] * n
    for p in range(count):
        for idx in range(bounds[p], bounds[p + 1]):
            j = pj[idx]
            if not seen[j]:
                seen[j] = True
                members[p].append(j)
    for j in range(n):
        if not seen[j]:  # C_j = 0: no piece; it goes with the part its release falls in
            members[max(0, bisect_right(los, r[j]) - 1)].append(j)
    part_of = [0] * n
    for p in range(count):
        for j in members[p]:
            part_of[j] = p
    wpart = part_of[window.b]
    wjobs: list[list[int]] = [[] for _ in range(count)]
    for j in window.jobs:
        wjobs[part_of[j]].append(j)
    sums = [sum(c[j] for j in wjobs[p]) for p in range(count)]
    ids = js.ids
    specs = []
    for p in range(count):
        jobs = tuple(sorted(members[p]))
        lo = hi = None
        if bounds[p + 1] > bounds[p]:
            lo = los[p]
            hi = pe[bounds[p + 1] - 1]
        specs.append(PartSpec(
            index=p, count=count, total_jobs=n, places=js.places, seed=seed, min_slack=min_slack, lo=lo, hi=hi,
            jobs=jobs, ids=tuple(ids[j] for j in jobs), r=tuple(r[j] for j in jobs), c=tuple(c[j] for j in jobs),
            d=tuple(d[j] for j in jobs), piece_job=tuple(pj[bounds[p]:bounds[p + 1]]),
            piece_start=tuple(ps[bounds[p]:bounds[p + 1]]), piece_end=tuple(pe[bounds[p]:bounds[p + 1]]),
            window_part=wpart, window_a=window.a, window_b=window.b, window_t1=r[window.a], window_t2=d[window.b],
            window_jobs=tuple(sorted(wjobs[p])),
            window_sums=tuple(sums[q] for q in range(count) if q != p and wjobs[q]) if p == wpart else ()))
    return Plan(tuple(specs), reason)


# ---------------------------------------------------------------------------------------------------
# Text


def part_script(spec: PartSpec) -> str:
    """The exact SMT-LIB2 text of one part (expected answer: sat)."""
    if spec.seed < 0:
        raise ValueError("the solver seed must be a non-negative integer")
    p = spec.places
    lit = _lit
    npieces = len(spec.piece_job)
    last_part = spec.index == spec.count - 1
    pos = {j: k for k, j in enumerate(spec.jobs)}
    here = spec.index == spec.window_part
    # R_a and D_b are declared where the window's slack is stated (a may lie in an earlier part)
    wa = spec.window_a if here and spec.window_a in pos else -1
    wb = spec.window_b if here else -1
    lo_w = f"R_{wa}" if wa >= 0 else lit(spec.window_t1, p)
    hi_w = f"D_{wb}" if wb >= 0 else lit(spec.window_t2, p)
    mine = sum(spec.c[pos[j]] for j in spec.window_jobs)
    lines = [
        "; VeriROS CA gate instance (SMT-LIB 2.6, QF_LRA)",
        f"; encoding: {ENCODING_WITNESS}",
        "; expected answer: sat (this part's schedule is valid with every job ending by its deadline - MS)",
        "; times in seconds; symbols are indexed by the job's position in the request",
        f"; part {spec.index + 1} of {spec.count}: {len(spec.jobs)} of {spec.total_jobs} jobs,"
        f" {npieces} EDF schedule pieces"
        + ("" if spec.lo is None or spec.hi is None else f" inside [{lit(spec.lo, p)}, {lit(spec.hi, p)}]"),
        "; parts are separated by (reset) and each is checked on its own; together they are the whole set's"
        " witness:",
        ";   the parts partition the jobs, and each part's pieces end by the time the next part's begin",
        f"; claimed min_slack of the whole set: {lit(spec.min_slack, p)}; the tightest window"
        f" [{lit(spec.window_t1, p)}, {lit(spec.window_t2, p)}] (jobs {spec.window_a} to {spec.window_b}) has"
        f" {len(spec.window_jobs)} of its jobs here"
        + (f" and its slack is stated here, with the WCET sums of its jobs in other parts ({len(spec.window_sums)}"
           " part(s), each asserted there)" if here else
           "" if not spec.window_jobs else f"; their WCETs sum to {lit(mine, p)}, used in part {spec.window_part + 1}"),
        "; facts are named job_i; add (set-option :produce-unsat-cores true) to ask a solver for a core",
        "; job index -> job id (JSON string):",
    ]
    lines.extend(f"; job_{j} {_id_comment(job_id)}" for j, job_id in zip(spec.jobs, spec.ids))
    lines.append("(set-info :smt-lib-version 2.6)")
    lines.append(f"(set-option :random-seed {int(spec.seed)})")
    lines.append("(set-logic QF_LRA)")
    lines.append("(declare-const MS Real)")
    lines.append(f"(assert (! (= MS {lit(spec.min_slack, p)}) :named min_slack_claim))")
    lines.append("(assert (>= MS 0))")
    r, c, d = spec.r, spec.c, spec.d
    # facts: C_i for every job, and R_a, D_b for the window's bounding jobs
    for k, j in enumerate(spec.jobs):
        if j == wa or j == wb:
            decl = f"(declare-const C_{j} Real)"
            fact = [f"(= C_{j} {lit(c[k], p)})"]
            if j == wa:
                decl += f"(declare-const R_{j} Real)"
                fact.append(f"(= R_{j} {lit(r[k], p)})")
            if j == wb:
                decl += f"(declare-const D_{j} Real)"
                fact.append(f"(= D_{j} {lit(d[k], p)})")
            lines.append(f"{decl}(assert (! (and {' '.join(fact)}) :named job_{j}))")
        else:
            lines.append(f"(declare-const C_{j} Real)(assert (! (= C_{j} {lit(c[k], p)}) :named job_{j}))")
    if spec.window_jobs:
        terms = [f"C_{j}" for j in spec.window_jobs]
        if here:
            # MS is the window's slack over the jobs it lists (here and in other parts), and they lie inside
            # it: min_slack <= MS
            terms += [lit(x, p) for x in spec.window_sums]
            total = terms[0] if len(terms) == 1 else "(+ " + " ".join(terms) + ")"
            lines.append(f"(assert (= MS (- (- {hi_w} {lo_w}) {total})))")
        else:
            total = terms[0] if len(terms) == 1 else "(+ " + " ".join(terms) + ")"
            lines.append(f"(assert (= {total} {lit(mine, p)}))")
        inside = []
        for j in spec.window_jobs:
            k = pos[j]
            if j != wa:
                inside.append(f"(<= {lo_w} {lit(r[k], p)})")
            if j != wb:
                inside.append(f"(<= {lit(d[k], p)} {hi_w})")
        if inside:
            lines.append("(assert (and " + " ".join(inside) + "))")
    starts = [lit(x, p) for x in spec.piece_start]
    ends = [lit(x, p) for x in spec.piece_end]
    if npieces:
        assert spec.lo is not None and spec.hi is not None
        chain = [lit(spec.lo, p)]
        for k in range(npieces):
            chain.append(starts[k])
            chain.append(ends[k])
        chain.append(lit(spec.hi, p))
        for lo in range(0, len(chain) - 1, _CHAIN_LINK):
            lines.append("(assert (<= " + " ".join(chain[lo:lo + _CHAIN_LINK + 1]) + "))")
    pieces_of: dict[int, list[int]] = {}
    for k, j in enumerate(spec.piece_job):
        pieces_of.setdefault(j, []).append(k)
    for k, j in enumerate(spec.jobs):
        ks = pieces_of.get(j)
        if ks:
            work = [f"(- {ends[q]} {starts[q]})" for q in ks]
            total = work[0] if len(work) == 1 else "(+ " + " ".join(work) + ")"
            lines.append(f"(assert (and (>= C_{j} 0) (<= {lit(r[k], p)} {starts[ks[0]]} {ends[ks[-1]]}"
                         f" (- {lit(d[k], p)} MS)) (= C_{j} {total})))")
        else:  # no piece: C_j = 0, and the job finishes at its release
            lines.append(f"(assert (and (>= C_{j} 0) (= C_{j} 0.0) (<= {lit(r[k], p)} (- {lit(d[k], p)} MS))))")
    lines.append("(check-sat)")
    lines.append("(exit)" if last_part else "(reset)")
    return "\n".join(lines) + "\n"


def check_part(spec: PartSpec, timeout_ms: int) -> PartResult:
    """Write one part and have Z3 answer it in a fresh context (what a worker process runs)."""
    started = time.perf_counter()
    script = part_script(spec)
    built = time.perf_counter()
    answer, _ = evaluate(script, timeout_ms=timeout_ms)
    return PartResult(spec.index, len(spec.jobs), script, answer, (time.perf_counter() - started) * 1000.0,
                      (built - started) * 1000.0)


def combined_answer(answers: Sequence[Answer]) -> Answer:
    """All parts sat → sat; any unsat → unsat (the claim is false); otherwise unknown."""
    if any(a == "unsat" for a in answers):
        return "unsat"
    if answers and all(a == "sat" for a in answers):
        return "sat"
    return "unknown"


def parts_provenance(results: Sequence[PartResult]) -> list[dict[str, object]]:
    """Per part: its byte range in the stored script, its SHA-256, its job count and Z3's answer."""
    out: list[dict[str, object]] = []
    offset = 0
    for res in results:
        raw = res.script.encode("utf-8")
        out.append({"part": res.index + 1, "jobs": res.jobs, "offset": offset, "length": len(raw),
                    "sha256": hashlib.sha256(raw).hexdigest(), "answer": res.answer})
        offset += len(raw)
    return out


def outcome(plan_: Plan, results: Sequence[PartResult], started: float) -> SmtOutcome:
    """The parts' results as one SmtOutcome: the concatenated script, its hash, the combined answer."""
    script = "".join(res.script for res in results)
    answer = combined_answer([res.answer for res in results])
    reason = plan_.reason
    if answer == "unknown":
        late = [str(res.index + 1) for res in results if res.answer == "unknown"]
        reason = (f"Z3 did not answer part(s) {', '.join(late)} of {len(results)} within the solver timeout;"
                  f" {plan_.reason}")
    return SmtOutcome(answer=answer, encoding=ENCODING_WITNESS, script=script,
                      sha256=hashlib.sha256(script.encode("utf-8")).hexdigest(), core=None, solver=solver_name(),
                      elapsed_ms=(time.perf_counter() - started) * 1000.0,
                      build_ms=sum(res.build_ms for res in results),
                      parts=tuple(parts_provenance(results)), reason=reason)


def plan_of(js: JobSet, analysis: Analysis, *, seed: int = 0, sizes: Sizes = Sizes()) -> Plan:
    """`plan` from a finished analysis (its schedule, finish times and min_slack)."""
    sched = analysis.schedule
    return plan(js, analysis.finish, [x.job for x in sched], [x.start for x in sched], [x.end for x in sched],
                analysis.min_slack, seed=seed, sizes=sizes)


def confirm_feasible(js: JobSet, analysis: Analysis, *, timeout_ms: int, seed: int = 0,
                     sizes: Sizes = Sizes()) -> SmtOutcome:
    """Z3's check of a feasible verdict and its min_slack, part by part in this process (expect sat)."""
    started = time.perf_counter()
    p = plan_of(js, analysis, seed=seed, sizes=sizes)
    return outcome(p, [check_part(spec, timeout_ms) for spec in p.parts], started)
