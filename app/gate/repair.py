"""Minimal, verified repair hints for an infeasible job set (SPEC §4).

Every hint is applied and re-checked by the direct algorithm (`pdc`); that re-check is the only source of
`verified` and `resulting_min_slack`, and a candidate that does not re-check feasible is dropped. Single-job
hints (on the jobs of the UNSAT core) are exactly minimal; their deltas are computed on the job set's scaled
integers, never on floats. A rejection is never turned into anything but hints: when no single change
suffices, `plan` is a short sequence of re-checked changes, or None with a reason.

Notation below: all values are scaled integers of one job set; for a job j, `M_j` is its wcet_margin (least
slack of the windows holding j) and `X_j` the least slack of the windows not holding j.
"""

from __future__ import annotations

import heapq
from collections.abc import Callable
from dataclasses import dataclass, replace
from decimal import Decimal

from app.errors import InvalidInput
from app.gate import pdc
from app.gate.model import Job, JobSet
from app.numbers import decimals_of, from_scaled, to_scaled

EXTEND_DEADLINE = "extend_deadline"
REDUCE_WCET = "reduce_wcet"
ADVANCE_RELEASE = "advance_release"
EXTEND_ALL_DEADLINES = "extend_all_deadlines"
SCALE_WCETS = "scale_wcets"

# The kinds in the row order of SPEC §4's table; the row is the second ordering key of hints.
KINDS: tuple[str, ...] = (EXTEND_DEADLINE, REDUCE_WCET, ADVANCE_RELEASE, EXTEND_ALL_DEADLINES, SCALE_WCETS)
SINGLE_JOB_KINDS: frozenset[str] = frozenset({EXTEND_DEADLINE, REDUCE_WCET, ADVANCE_RELEASE})
_ROW: dict[str, int] = {kind: row for row, kind in enumerate(KINDS)}

FACTOR_PLACES = 6
_FACTOR_SCALE = 10**FACTOR_PLACES

PAPER_HEURISTIC = "paper"


@dataclass(frozen=True)
class Hint:
    """One repair: what to change, by how much, and what the gate's re-check of the repaired set found."""

    kind: str                      # one of KINDS
    job_id: str | None             # single-job kinds
    jobs: tuple[str, ...] | None   # scale_wcets: the core's job ids, request order
    delta: Decimal                 # exact; for scale_wcets the total WCET removed
    factor: Decimal | None         # scale_wcets only (rounded down to 6 decimals)
    new_value: Decimal | None      # single-job kinds: the new deadline / WCET / release
    resulting_min_slack: Decimal   # from the gate's re-check of the repaired set
    heuristic: str | None          # "paper" on the paper's heuristic hint, else None
    verified: bool = True          # the re-check found the repaired set feasible


@dataclass(frozen=True)
class RepairResult:
    """Hints for a job set; `feasible` says the input needed none."""

    feasible: bool
    hints: tuple[Hint, ...]
    plan: tuple[Hint, ...] | None
    plan_reason: str | None        # why plan is None


# ---------------------------------------------------------------- applying a hint


def apply_hint(js: JobSet, hint: Hint) -> JobSet:
    """The job set with `hint` applied, exactly.

    The result keeps `js`'s scale, or a finer one when the hint's numbers need more decimals (a
    scale_wcets factor adds 6); like `JobSet.subset`, its scale may exceed the least one that fits, which
    changes no value. Built on the scaled integers directly: re-parsing every job would dominate the
    re-checks of large sets. Raises InvalidInput for an unknown kind or job, a negative delta, a WCET
    reduced below zero, a release advanced before 0, or a factor outside [0, 1].
    """
    if hint.kind in SINGLE_JOB_KINDS:
        if hint.job_id is None:
            raise InvalidInput(f"{hint.kind} needs a job_id", field="job_id")
        try:
            i = js.ids.index(hint.job_id)
        except ValueError:
            raise InvalidInput(f"job {hint.job_id!r} is not in the job set", field="job_id") from None
        base = _at_places(js, max(js.places, decimals_of(hint.delta)))
        delta = _nonnegative(hint.delta, base.places)
        if hint.kind == EXTEND_DEADLINE:
            return _with_job(base, i, d=base.d[i] + delta)
        if hint.kind == REDUCE_WCET:
            if base.c[i] < delta:
                raise InvalidInput(f"job {hint.job_id!r}: reduce_wcet delta exceeds its wcet", field="delta")
            return _with_job(base, i, c=base.c[i] - delta)
        if base.r[i] < delta:
            raise InvalidInput(f"job {hint.job_id!r}: advance_release would release before 0", field="delta")
        return _with_job(base, i, r=base.r[i] - delta)
    if hint.kind == EXTEND_ALL_DEADLINES:
        base = _at_places(js, max(js.places, decimals_of(hint.delta)))
        delta = _nonnegative(hint.delta, base.places)
        d = tuple(v + delta for v in base.d)
        return JobSet(jobs=tuple(Job(j.id, j.release, j.wcet, base.dec(v)) for j, v in zip(base.jobs, d)),
                      places=base.places, r=base.r, c=base.c, d=d)
    if hint.kind == SCALE_WCETS:
        if hint.factor is None or not Decimal(0) <= hint.factor <= Decimal(1):
            raise InvalidInput("scale_wcets needs a factor in [0, 1]", field="factor")
        if hint.jobs is None:
            raise InvalidInput("scale_wcets needs its jobs", field="jobs")
        position = {job_id: i for i, job_id in enumerate(js.ids)}
        unknown = [job_id for job_id in hint.jobs if job_id not in position]
        if unknown:
            raise InvalidInput(f"job {unknown[0]!r} is not in the job set", field="jobs")
        fplaces = decimals_of(hint.factor)
        return _scaled_wcets(js, frozenset(position[job_id] for job_id in hint.jobs),
                             to_scaled(hint.factor, fplaces), fplaces)
    raise InvalidInput(f"unknown repair kind {hint.kind!r}", field="kind")


def _nonnegative(delta: Decimal, places: int) -> int:
    v = to_scaled(delta, places)
    if v < 0:
        raise InvalidInput("a repair delta must not be negative", field="delta")
    return v


# ---------------------------------------------------------------- fast variants at one fixed scale


def _with_job(js: JobSet, i: int, *, r: int | None = None, c: int | None = None, d: int | None = None) -> JobSet:
    """`js` with job i's scaled release, WCET or deadline replaced, kept at js's scale (no re-parsing).

    The search below evaluates many such variants; a fixed scale keeps their slacks comparable.
    """
    old = js.jobs[i]
    ri = js.r[i] if r is None else r
    ci = js.c[i] if c is None else c
    di = js.d[i] if d is None else d
    new = Job(old.id,
              old.release if r is None else js.dec(ri),
              old.wcet if c is None else js.dec(ci),
              old.deadline if d is None else js.dec(di))
    return JobSet(jobs=(*js.jobs[:i], new, *js.jobs[i + 1:]), places=js.places,
                  r=(*js.r[:i], ri, *js.r[i + 1:]), c=(*js.c[:i], ci, *js.c[i + 1:]),
                  d=(*js.d[:i], di, *js.d[i + 1:]))


def _at_places(js: JobSet, places: int) -> JobSet:
    """`js` on the finer scale 10**places (same jobs; the integers times a power of ten)."""
    if places == js.places:
        return js
    k = 10 ** (places - js.places)
    return JobSet(jobs=js.jobs, places=places, r=tuple(v * k for v in js.r), c=tuple(v * k for v in js.c),
                  d=tuple(v * k for v in js.d))


def _scaled_wcets(js: JobSet, members: frozenset[int], f: int, fplaces: int = FACTOR_PLACES) -> JobSet:
    """`js` with the WCETs of `members` times f / 10**fplaces, at scale 10**(places + fplaces) so it is exact."""
    base = _at_places(js, js.places + fplaces)
    c = tuple(js.c[i] * f if i in members else ci for i, ci in enumerate(base.c))
    jobs = tuple(Job(j.id, j.release, base.dec(c[i]), j.deadline) if i in members else j
                 for i, j in enumerate(js.jobs))
    return JobSet(jobs=jobs, places=base.places, r=base.r, c=c, d=base.d)


# ---------------------------------------------------------------- exact minimal deltas


def _least_move(stops: list[int], slack_at: Callable[[int], int], base_slack: int) -> int:
    """Least move x >= 0 of one job's deadline later (or its release earlier) that makes the set feasible.

    `stops` are the distances, ascending, from the job's value to the other jobs' distinct deadlines after
    it (releases before it); `slack_at(x)` is the min_slack with the job moved by x; `base_slack < 0` is
    the unmoved set's. Exact whenever some move works; when none does, the returned candidate fails its
    re-check (the caller drops it).
    """
    # Why this is exact (deadline case, job j; the release case is its mirror image in time).
    # 1. Monotone: a schedule meeting d_j + x meets any later deadline, so feasible at x => feasible at
    #    every x' >= x; binary search over the stops is sound.
    # 2. Let a be the last infeasible stop (0, the unmoved set, if the first stop is feasible) and b the
    #    next stop (none past the last one). For a < x < b, the windows holding j are [t1, d_j + x] with
    #    t1 <= r_j, holding j and the same other jobs as at x = a (no other deadline lies in (a, x]),
    #    and [t1, e] with e an other deadline >= d_j + b; the rest do not hold j. Only the first family
    #    changes with x, and its slack is (its slack at a) + (x - a).
    # 3. At b the set is feasible, so the second family and every window not holding j are fine, and
    #    they are the same windows (same jobs, same slack) at a. Hence the min_slack s < 0 at a is the
    #    first family's, and x in (a, b) is feasible iff x >= a - s. Also a - s <= b: the window
    #    [t1, d_j + b] holds all that [t1, d_j + a] holds, so its slack, >= 0 at b, is at most
    #    (slack at a) + (b - a). So the least move is a - s, an integer on the set's own scale (no
    #    smaller decimal, at any scale, works).
    # 4. Past the last stop there is no b: if the jobs other than j are feasible, step 3 holds with
    #    "feasible at b" replaced by that, and a - s is exact; if they are not, no move works, and the
    #    candidate a - s fails its re-check.
    slack = {0: base_slack}
    lo, hi = 0, len(stops)                    # find the first stop index whose move is feasible
    while lo < hi:
        mid = (lo + hi) // 2
        s = slack_at(stops[mid])
        if s >= 0:
            hi = mid
        else:
            slack[stops[mid]] = s
            lo = mid + 1
    below = stops[lo - 1] if lo > 0 else 0    # the last infeasible move (0: the unmoved set)
    return below - slack[below]


def _least_extension(js: JobSet, i: int, base_slack: int) -> int:
    d_i = js.d[i]
    stops = sorted({d - d_i for k, d in enumerate(js.d) if k != i and d > d_i})
    return _least_move(stops, lambda x: pdc.min_slack(_with_job(js, i, d=d_i + x)), base_slack)


def _least_advance(js: JobSet, i: int, base_slack: int) -> int | None:
    r_i = js.r[i]
    stops = sorted({r_i - r for k, r in enumerate(js.r) if k != i and r < r_i})
    x = _least_move(stops, lambda x: pdc.min_slack(_with_job(js, i, r=r_i - x)), base_slack)
    return x if x <= r_i else None           # a release stays >= 0


def _least_wcet_cut(margin: int, exclusive: int | None, wcet: int) -> int | None:
    """Closed form: cutting C_j by x raises the slack of exactly the windows holding j by x and leaves the
    window set and every other window as it is, so min_slack becomes min(X_j, M_j + x): the least
    feasible cut is -M_j, provided X_j >= 0 (or no window lacks j) and -M_j <= C_j."""
    if exclusive is not None and exclusive < 0:
        return None
    cut = max(0, -margin)
    return cut if cut <= wcet else None


def _largest_factor(js: JobSet, members: frozenset[int]) -> int | None:
    """Largest k in [0, 10**6) with the core's WCETs times k / 10**6 feasible, or None if even k = 0 fails.

    Smaller WCETs only relax the problem, so feasibility is monotone in k; the set itself (k = 10**6) is
    infeasible, so a binary search over the 10**6 six-decimal factors is exact.
    """
    def ok(k: int) -> bool:
        return pdc.min_slack(_scaled_wcets(js, members, k)) >= 0

    if not ok(0):
        return None
    lo, hi = 0, _FACTOR_SCALE                 # ok(lo), not ok(hi)
    while hi - lo > 1:
        mid = (lo + hi) // 2
        if ok(mid):
            lo = mid
        else:
            hi = mid
    return lo


# ---------------------------------------------------------------- candidates and their re-check


def _single_hint(js: JobSet, kind: str, i: int, delta: int) -> Hint:
    """An unverified single-job hint (the re-check fills in the result)."""
    if kind == EXTEND_DEADLINE:
        new = js.d[i] + delta
    elif kind == REDUCE_WCET:
        new = js.c[i] - delta
    else:
        new = js.r[i] - delta
    return Hint(kind=kind, job_id=js.jobs[i].id, jobs=None, delta=js.dec(delta), factor=None,
                new_value=js.dec(new), resulting_min_slack=Decimal(0), heuristic=None, verified=False)


def _recheck(js: JobSet, hint: Hint) -> tuple[Hint, JobSet]:
    """Apply the hint and re-check the repaired set with the direct algorithm."""
    repaired = apply_hint(js, hint)
    s = pdc.min_slack(repaired)
    return replace(hint, resulting_min_slack=repaired.dec(s), verified=s >= 0), repaired


def _verified(js: JobSet, hint: Hint | None) -> Hint | None:
    """The hint with its re-check filled in, or None if it is absent or does not re-check feasible."""
    if hint is None:
        return None
    checked, _ = _recheck(js, hint)
    return checked if checked.verified else None


class _Candidates:
    """Exact single-job candidates for one job set, computed on demand and remembered."""

    def __init__(self, js: JobSet, min_slack: int, margins: tuple[int, ...],
                 exclusive: tuple[int | None, ...]) -> None:
        self.js = js
        self.min_slack = min_slack
        self.margins = margins
        self.exclusive = exclusive
        self._memo: dict[tuple[str, int], Hint | None] = {}

    def possible(self, i: int) -> bool:
        """No single change on j helps when a window without j is violated: none of the three kinds
        changes such a window or lets it come to hold j."""
        x = self.exclusive[i]
        return x is None or x >= 0

    def exact(self, kind: str, i: int) -> Hint | None:
        """The minimal unverified hint of `kind` on job i, or None when that kind cannot help."""
        if (kind, i) not in self._memo:
            self._memo[kind, i] = self._compute(kind, i)
        return self._memo[kind, i]

    def _compute(self, kind: str, i: int) -> Hint | None:
        js = self.js
        if not self.possible(i):
            return None
        delta: int | None
        if kind == REDUCE_WCET:
            delta = _least_wcet_cut(self.margins[i], self.exclusive[i], js.c[i])
        elif kind == EXTEND_DEADLINE:
            delta = _least_extension(js, i, self.min_slack)
        else:
            delta = _least_advance(js, i, self.min_slack)
        return None if delta is None else _single_hint(js, kind, i, delta)


# ---------------------------------------------------------------- the hints


def repair(js: JobSet, *, max_hints: int = 50, max_iterations: int = 5, analysis: pdc.Analysis | None = None,
           core: pdc.Window | None = None) -> RepairResult:
    """Verified repair hints for `js` (SPEC §4): single-job hints for its UNSAT core, extend_all_deadlines,
    scale_wcets, the paper's heuristic, and a plan when no single change suffices.

    `analysis` and `core` may be passed when the caller has them (they must be pdc's for this `js`).
    """
    if max_hints < 1:
        raise ValueError("max_hints must be at least 1")
    if max_iterations < 0:
        raise ValueError("max_iterations must not be negative")
    a = pdc.analyse(js) if analysis is None else analysis
    if a.feasible:
        return RepairResult(feasible=True, hints=(), plan=None, plan_reason="already_feasible")
    window = pdc.unsat_core(js, a) if core is None else core
    members = tuple(sorted(window.jobs))
    cands = _Candidates(js, a.min_slack, tuple(a.wcet_margin), pdc.exclusive_min_slack(js))

    # The paper's heuristic: the minimal deadline extension of the core job with the least EDF slack.
    paper_job = min(members, key=lambda i: (a.slack[i], i))
    paper = _verified(js, cands.exact(EXTEND_DEADLINE, paper_job))
    if paper is not None:
        paper = replace(paper, heuristic=PAPER_HEURISTIC)

    violated = (a.tightest, *a.violations)
    hints, single_found = _ordered_hints(js, a.min_slack, members, cands, violated, paper, paper_job, max_hints)
    if single_found:
        return RepairResult(feasible=False, hints=hints, plan=None, plan_reason="single_change_suffices")
    if _disjoint_violations(violated) > max_iterations:
        # A single-job change on j leaves every violated window not holding j violated (it keeps its
        # jobs, or gains j), so k violated windows with pairwise disjoint jobs need k changes.
        return RepairResult(feasible=False, hints=hints, plan=None, plan_reason="no_plan_within_iterations")
    plan, reason = _plan(js, a, window, max_iterations)
    return RepairResult(feasible=False, hints=hints, plan=plan, plan_reason=reason)


def _disjoint_violations(windows: tuple[pdc.Window, ...]) -> int:
    """How many of the violated `windows` a greedy pick finds with pairwise disjoint jobs (a lower bound
    on the number of single-job changes any plan needs)."""
    taken: set[int] = set()
    count = 0
    for w in windows:
        if w.slack < 0 and taken.isdisjoint(w.jobs):
            taken.update(w.jobs)
            count += 1
    return count


# Heap entries: a lower bound of the entry's final key, a tie-break counter, the step due, its payload.
_Key = tuple[Decimal, int, int]
_Entry = tuple[_Key, int, str, "tuple[str, int] | Hint | None"]


def _ordered_hints(js: JobSet, min_slack: int, members: tuple[int, ...], cands: _Candidates,
                   violated: tuple[pdc.Window, ...], paper: Hint | None, paper_job: int,
                   max_hints: int, *, single_only: bool = False) -> tuple[tuple[Hint, ...], bool]:
    """The first `max_hints` verified hints in SPEC order (the paper's one forced in), and whether any
    single-job hint exists; `single_only` leaves out the two kinds that change many jobs.

    Exact deltas of extensions and advances cost re-checks, so they are computed lazily, best-first:
    each waits in the heap under a lower bound of its delta, and an entry is only emitted once it is
    exact and re-checked, so every entry left has a key at least as large.

    Lower bounds. A violated window W = [t1, t2] holding j stays violated while d_j <= t2 (same jobs);
    past t2, [t1, d_j'] holds j and all of W's jobs, so d_j' >= t2 + deficit(W); by the mirror argument
    r_j' <= t1 - deficit(W). Both moves are >= deficit(W), and -M_j is the largest deficit of a window
    holding j. A job only gets candidates when no violated window misses it (`possible`), so every
    window in `violated` holds it. Scaling WCETs must remove at least the deficit -min_slack from the
    most violated window, so scale_wcets' delta is >= -min_slack.
    """
    heap: list[_Entry] = []
    counter = 0

    def push(key: _Key, what: str, payload: tuple[str, int] | Hint | None) -> None:
        nonlocal counter
        heapq.heappush(heap, (key, counter, what, payload))
        counter += 1

    late = max(w.t2 + w.deficit for w in violated)      # a fixing deadline is at least this
    early = min(w.t1 - w.deficit for w in violated)     # a fixing release is at most this
    for i in members:
        if not cands.possible(i):
            continue
        cut = max(0, -cands.margins[i])
        push((js.dec(max(cut, late - js.d[i])), _ROW[EXTEND_DEADLINE], i), "bound", (EXTEND_DEADLINE, i))
        push((js.dec(cut), _ROW[REDUCE_WCET], i), "bound", (REDUCE_WCET, i))
        if js.r[i] > 0:
            push((js.dec(max(cut, js.r[i] - early)), _ROW[ADVANCE_RELEASE], i), "bound", (ADVANCE_RELEASE, i))
    if not single_only:
        # Shifting every deadline by x maps each window [t1, t2] to [t1, t2 + x] with the same jobs (a
        # job is in it iff r_i >= t1 and d_i <= t2), so every slack rises by exactly x; windows that
        # newly have t1 <= t2 + x hold no job (r_i > t2 >= d_i is impossible). Hence min_slack becomes
        # min_slack + x, and the least x is -min_slack, leaving min_slack 0.
        everyone = Hint(kind=EXTEND_ALL_DEADLINES, job_id=None, jobs=None, delta=js.dec(-min_slack),
                        factor=None, new_value=None, resulting_min_slack=Decimal(0), heuristic=None,
                        verified=False)
        push((everyone.delta, _ROW[EXTEND_ALL_DEADLINES], -1), "exact", everyone)
        push((js.dec(-min_slack), _ROW[SCALE_WCETS], -1), "scale", None)

    out: list[Hint] = []
    single_found = paper is not None
    while heap and (len(out) < max_hints or not single_found):
        _, _, what, payload = heapq.heappop(heap)
        if what == "bound":
            assert isinstance(payload, tuple)
            kind, i = payload
            if paper is not None and kind == EXTEND_DEADLINE and i == paper_job:
                push((paper.delta, _ROW[kind], i), "checked", paper)
            else:
                found = cands.exact(kind, i)
                if found is not None:
                    push((found.delta, _ROW[kind], i), "exact", found)
            continue
        if what == "scale":
            found = _scale_hint(js, frozenset(members))
            if found is not None:
                push((found.delta, _ROW[SCALE_WCETS], -1), "exact", found)
            continue
        assert isinstance(payload, Hint)
        checked = payload if what == "checked" else _verified(js, payload)
        if checked is None:
            continue
        if checked.kind in SINGLE_JOB_KINDS:
            single_found = True
        if len(out) < max_hints:
            out.append(checked)

    if paper is not None and paper not in out:
        out[-1:] = [paper]                    # its key is past every emitted one, so order holds
    return tuple(out), single_found


def _scale_hint(js: JobSet, members: frozenset[int]) -> Hint | None:
    """scale_wcets on the core: the largest 6-decimal factor that makes the set feasible (unverified)."""
    k = _largest_factor(js, members)
    if k is None:
        return None
    ordered = sorted(members)
    total = sum(js.c[i] for i in ordered)
    removed = from_scaled(total * _FACTOR_SCALE - total * k, js.places + FACTOR_PLACES)
    return Hint(kind=SCALE_WCETS, job_id=None, jobs=tuple(js.jobs[i].id for i in ordered), delta=removed,
                factor=from_scaled(k, FACTOR_PLACES), new_value=None, resulting_min_slack=Decimal(0),
                heuristic=None, verified=False)


# ---------------------------------------------------------------- the plan


def _plan(js: JobSet, analysis: pdc.Analysis, core: pdc.Window,
          max_iterations: int) -> tuple[tuple[Hint, ...] | None, str | None]:
    """Greedy: repeatedly take the minimal single change that makes the current UNSAT core feasible by
    itself, apply it to the whole set and re-check, until the set is feasible or the iterations run out.

    Each step's `resulting_min_slack` and `verified` are its own re-check of the cumulative set, so only
    the last step of a plan is `verified` (feasible).
    """
    current = js
    steps: list[Hint] = []
    for n in range(max_iterations):
        if n:
            # only the tightest window matters for the core; listing violations would dominate the cost
            analysis = pdc.analyse(current, max_violations=1)
            core = pdc.unsat_core(current, analysis)
        step = _core_fix(current, core)
        if step is None:
            return None, "no_single_change_fixes_core"
        checked, current = _recheck(current, step)
        steps.append(checked)
        if checked.verified:
            return tuple(steps), None
    return None, "no_plan_within_iterations"


def _core_fix(js: JobSet, window: pdc.Window) -> Hint | None:
    """The minimal single-job change (SPEC order) that makes the core's jobs feasible by themselves.

    The core is irreducible, so without any one of its jobs it is feasible: cutting that job's WCET to 0
    always works, and the exact searches apply (their precondition is that feasibility).
    """
    members = sorted(window.jobs)
    core = js.subset(members)                 # request order kept, so positions in it order as in js
    a = pdc.analyse(core)
    cands = _Candidates(core, a.min_slack, tuple(a.wcet_margin), pdc.exclusive_min_slack(core))
    best, _ = _ordered_hints(core, a.min_slack, tuple(range(len(core))), cands, (a.tightest, *a.violations),
                             None, -1, 1, single_only=True)
    return best[0] if best else None
