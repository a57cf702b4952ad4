"""The exact direct feasibility check (SPEC §2): PDC windows, slack, EDF witness, UNSAT core (SPEC §3).

Everything works on the scaled integers of a `JobSet` (`r`, `c`, `d`), so every comparison is exact.
Windows are `(t1, t2)` with `t1` a release, `t2` a deadline, `t1 <= t2`, holding at least one job;
`slack = (t2 - t1) - demand`, `demand` = sum of C_i over jobs with `r_i >= t1` and `d_i <= t2`.

No window is enumerated; every quantity comes from EDF runs (O(n log n)) and one segment-tree sweep:

* min window slack == min_i (d_i - f_i) over the EDF schedule. (Any window's last job to finish
  cannot finish before t1 + demand; conversely for the job k of least d_k - f_k, the last time t1 <= f_k
  before which the processor idled or ran a job with deadline > d_k is a release with
  f_k - t1 <= demand(t1, d_k).) C = 0 jobs count with f = r.
* column minimum: min over t1 of slack(t1, D) == D - max{f_j : d_j <= D}: EDF runs the jobs with
  deadline <= D as if they were alone and work-conserving, so their last finish is their makespan
  max_t1 (t1 + demand(t1, D)).
* row minimum: by time reversal ((r, C, d) -> (-d, C, -r), window (t1, t2) -> (-t2, -t1), same demand),
  min over t2 of slack(t1, t2) == min{s_j : r_j >= t1} - t1, with s_j the start of job j in the
  reversed EDF schedule (as late as possible, latest release first).
* wcet_margin_i: see `_margins`.
"""

from __future__ import annotations

from bisect import bisect_left, bisect_right
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from heapq import heappop, heappush, heappushpop
from itertools import accumulate
from operator import sub

from app.gate.model import JobSet

__all__ = [
    "MAX_LISTED_JOBS",
    "Analysis",
    "Piece",
    "Window",
    "analyse",
    "edf_schedule",
    "exclusive_min_slack",
    "is_feasible",
    "min_slack",
    "unsat_core",
    "wcet_margins",
]

Ints = Sequence[int]

# A violation lists at most this many of its jobs on the wire (SPEC §17): an overloaded 100 000-job set
# would otherwise answer 100 windows x 100 000 ids. The UNSAT core and the SMT instance stay complete.
MAX_LISTED_JOBS = 1000


@dataclass(frozen=True)
class Window:
    """A PDC window in scaled-integer units and the jobs it holds (indices, ascending = request order)."""

    t1: int
    t2: int
    jobs: tuple[int, ...]
    demand: int

    @property
    def length(self) -> int:
        return self.t2 - self.t1

    @property
    def slack(self) -> int:
        return self.t2 - self.t1 - self.demand

    @property
    def deficit(self) -> int:
        return self.demand - (self.t2 - self.t1)

    def listed_jobs(self, limit: int = MAX_LISTED_JOBS) -> tuple[tuple[int, ...], int, bool]:
        """The first `limit` jobs in request order, how many the window holds, and whether some were left out."""
        total = len(self.jobs)
        return self.jobs[:limit], total, total > limit


@dataclass(frozen=True)
class Piece:
    """One maximal execution interval `[start, end)` of job `job` in the EDF schedule."""

    job: int
    start: int
    end: int


@dataclass(frozen=True)
class Analysis:
    """Everything SPEC §2 asks of the direct algorithm for one job set (scaled-integer units).

    `violations` is empty when the set is feasible; when it is not, its first entry is `tightest`.
    """

    feasible: bool
    min_slack: int
    tightest: Window
    finish: tuple[int, ...]
    slack: tuple[int, ...]
    wcet_margin: tuple[int, ...]
    schedule: tuple[Piece, ...]
    violations: tuple[Window, ...]


# --------------------------------------------------------------------------------------------------
# EDF simulation


def _edf(r: Ints, c: Ints, d: Ints, want_pieces: bool) -> tuple[list[int], list[int], list[int], list[int]]:
    """Preemptive EDF (ties: earlier release, then lower index). Returns finish and, if asked, the pieces.

    Pieces come as parallel lists (job, start, end), maximal: a job that keeps the processor across a
    release gets one piece. A job with C = 0 finishes at its release and gets no piece.
    """
    n = len(r)
    finish = [0] * n
    pj: list[int] = []
    ps: list[int] = []
    pe: list[int] = []
    if n == 0:
        return finish, pj, ps, pe
    order = sorted(range(n), key=r.__getitem__)
    rem = list(c)
    heap: list[tuple[int, int, int]] = []
    t = r[order[0]]
    last = -1  # job of the last piece, for merging
    for j in order:
        x = r[j]
        while heap and t < x:  # run the pending jobs up to the next release
            run = heap[0][2]
            end = t + rem[run]
            if end <= x:
                heappop(heap)
                finish[run] = end
            else:
                rem[run] -= x - t
                end = x
            if want_pieces:
                if last == run and pe[-1] == t:
                    pe[-1] = end
                else:
                    pj.append(run)
                    ps.append(t)
                    pe.append(end)
                    last = run
            t = end
        t = max(t, x)
        if c[j]:
            heappush(heap, (d[j], x, j))
        else:
            finish[j] = x
    while heap:
        run = heappop(heap)[2]
        end = t + rem[run]
        finish[run] = end
        if want_pieces:
            if last == run and pe[-1] == t:
                pe[-1] = end
            else:
                pj.append(run)
                ps.append(t)
                pe.append(end)
                last = run
        t = end
    return finish, pj, ps, pe


def _reverse_starts(r: Ints, c: Ints, d: Ints) -> list[int]:
    """Start s_j of every job in EDF run backwards in time (as late as possible, latest release first)."""
    f, _, _, _ = _edf([-x for x in d], c, [-x for x in r], False)
    return [-x for x in f]


# --------------------------------------------------------------------------------------------------
# Row and column minima, single-row and single-column scans


def _rows(r: Ints, d: Ints, s: Ints) -> tuple[list[int], list[int], list[int]]:
    """Per distinct release t1 (ascending): (t1, min slack of row t1, least deadline of jobs with r >= t1)."""
    order = sorted(range(len(r)), key=r.__getitem__, reverse=True)
    t1s: list[int] = []
    mins: list[int] = []
    minds: list[int] = []
    n = len(order)
    best_s = s[order[0]]
    best_d = d[order[0]]
    for idx, j in enumerate(order):
        best_s = min(best_s, s[j])
        best_d = min(best_d, d[j])
        rj = r[j]
        if idx + 1 == n or r[order[idx + 1]] != rj:
            t1s.append(rj)
            mins.append(best_s - rj)
            minds.append(best_d)
    t1s.reverse()
    mins.reverse()
    minds.reverse()
    return t1s, mins, minds


def _cols(d: Ints, f: Ints) -> tuple[list[int], list[int]]:
    """Per distinct deadline D (ascending): (D, min slack of column D = D - max{f_j : d_j <= D})."""
    order = sorted(range(len(d)), key=d.__getitem__)
    ds: list[int] = []
    mins: list[int] = []
    n = len(order)
    best = f[order[0]]
    for idx, j in enumerate(order):
        best = max(best, f[j])
        dj = d[j]
        if idx + 1 == n or d[order[idx + 1]] != dj:
            ds.append(dj)
            mins.append(dj - best)
    return ds, mins


def _row_scan(r: Ints, c: Ints, d: Ints, by_deadline: Sequence[int], t1: int) -> tuple[int, int]:
    """Leftmost (t2, slack) of least slack in row t1, over windows holding >= 1 job (one must exist)."""
    acc = 0
    held = found = False
    best_t2 = best = 0
    n = len(by_deadline)
    for idx, j in enumerate(by_deadline):
        if r[j] >= t1:
            acc += c[j]
            held = True
        dj = d[j]
        if held and (idx + 1 == n or d[by_deadline[idx + 1]] != dj):
            v = dj - t1 - acc
            if not found or v < best:
                best, best_t2, found = v, dj, True
    if not found:  # pragma: no cover - callers pass a release of the set
        raise ValueError(f"row {t1} holds no job")
    return best_t2, best


def _col_scan(r: Ints, c: Ints, d: Ints, by_release_desc: Sequence[int], t2: int) -> tuple[int, int]:
    """Rightmost (t1, slack) of least slack in column t2, over windows holding >= 1 job (one must exist)."""
    acc = 0
    held = found = False
    best_t1 = best = 0
    n = len(by_release_desc)
    for idx, j in enumerate(by_release_desc):
        if d[j] <= t2:
            acc += c[j]
            held = True
        rj = r[j]
        if held and (idx + 1 == n or r[by_release_desc[idx + 1]] != rj):
            v = t2 - rj - acc
            if not found or v < best:
                best, best_t1, found = v, rj, True
    if not found:  # pragma: no cover - callers pass a deadline of the set
        raise ValueError(f"column {t2} holds no job")
    return best_t1, best


def _tightest(r: Ints, c: Ints, d: Ints, rows: tuple[list[int], list[int], list[int]],
              by_deadline: Sequence[int]) -> tuple[int, int, int]:
    """(t1, t2, slack) of least slack; ties: earliest t1, then earliest t2."""
    t1s, mins, _ = rows
    low = min(mins)
    t1 = t1s[mins.index(low)]
    t2, v = _row_scan(r, c, d, by_deadline, t1)
    if v != low:  # pragma: no cover - the two reductions are proved equal
        raise RuntimeError("pdc: row minimum and row scan disagree")
    return t1, t2, v


def _window(r: Ints, c: Ints, d: Ints, t1: int, t2: int, index: Sequence[int] | None = None) -> Window:
    """The window (t1, t2) with its jobs (mapped through `index` when the arrays are a subset)."""
    held = [j for j in range(len(r)) if r[j] >= t1 and d[j] <= t2]
    demand = sum(c[j] for j in held)
    jobs = tuple(held) if index is None else tuple(index[j] for j in held)
    return Window(t1, t2, jobs, demand)


# --------------------------------------------------------------------------------------------------
# wcet margins


def _margins(r: Ints, c: Ints, d: Ints, pj: Ints, ps: Ints, pe: Ints) -> list[int]:
    """wcet_margin_i = min slack over windows holding i, from the EDF pieces in one time sweep.

    For a deadline D >= d_i let X = {j : d_j <= D}. EDF runs X as if alone and work-conserving, so
    max over t1 <= r_i of (t1 + demand(t1, D)) = r_i + (X's backlog at r_i) + (X's work released at or
    after r_i) (Lindley; t1 not a release of X is dominated by X's next release, which is <= r_i because
    r_i is one). Hence min over t1 <= r_i of slack(t1, D) = D - r_i - W(r_i, D), W(x, D) = work of
    deadline <= D not yet done at x, and wcet_margin_i = min_{D >= d_i} (D - Ctot(D) + Done(r_i, D)) - r_i,
    Done(x, D) = processor time before x spent on jobs with deadline <= D.

    F(D) = D - Ctot(D) + Done(x, D) is kept as prefix sums of a[] over the sorted distinct deadlines in a
    segment tree holding (sum, least prefix sum) per node: EDF running a job of deadline e for dt adds dt
    to a[pos(e)]; a query is a least prefix sum over the positions >= pos(d_i).
    """
    n = len(r)
    ds = sorted(set(d))
    p = len(ds)
    qpos = {v: q for q, v in enumerate(ds)}
    qd = [qpos[v] for v in d]
    ctot = [0] * p
    for j in range(n):
        ctot[qd[j]] += c[j]
    a = [ds[0] - ctot[0]] + [ds[q] - ds[q - 1] - ctot[q] for q in range(1, p)]
    S, M, size = _prefix_tree(a, 4 * (ds[-1] + sum(c)) + 1)  # big: above every |prefix sum|

    margin = [0] * n
    order = sorted(range(n), key=r.__getitem__)
    npieces = len(pj)
    pi = 0
    applied = 0  # part of piece pi already added
    k = 0
    while k < n:
        x = r[order[k]]
        # add all processor time before x
        while pi < npieces:
            s0 = ps[pi]
            if s0 >= x:
                break
            e0 = pe[pi]
            if e0 <= x:
                v = e0 - s0 - applied
                applied = 0
                job = pj[pi]
                pi += 1
            else:
                v = x - s0 - applied
                applied += v
                job = pj[pi]
            if v:
                _tree_add(S, M, size, qd[job], v)
            if e0 > x:
                break
        total = S[1]
        cache: dict[int, int] = {}
        while k < n:
            j = order[k]
            if r[j] != x:
                break
            k += 1
            q0 = qd[j]
            got = cache.get(q0)
            if got is None:
                i = q0 + size
                run = best = S[i]
                while i > 1:
                    if not i & 1:
                        v = run + M[i + 1]
                        if v < best:  # noqa: PLR1730 - hot loop, faster than min()
                            best = v
                        run += S[i + 1]
                    i >>= 1
                got = cache[q0] = best + total - run - x
            margin[j] = got
    return margin


# --------------------------------------------------------------------------------------------------
# Public API


def _check(js: JobSet) -> None:
    if len(js) == 0:
        raise ValueError("the job set is empty")


def edf_schedule(js: JobSet) -> tuple[tuple[Piece, ...], tuple[int, ...]]:
    """The EDF witness (SPEC §2): maximal pieces in time order, and the finish time of every job."""
    f, pj, ps, pe = _edf(js.r, js.c, js.d, True)
    return tuple(map(Piece, pj, ps, pe)), tuple(f)


def min_slack(js: JobSet) -> int:
    """The least window slack, as min_i (d_i - f_i) over the EDF schedule: O(n log n)."""
    _check(js)
    f, _, _, _ = _edf(js.r, js.c, js.d, False)
    low: int = min(map(sub, js.d, f))
    return low


def is_feasible(js: JobSet) -> bool:
    """True iff every window's demand fits its length (an empty set is feasible)."""
    return len(js) == 0 or min_slack(js) >= 0


def wcet_margins(js: JobSet) -> tuple[int, ...]:
    """Per job, the least slack over windows holding it: how much its WCET alone may grow."""
    _check(js)
    _, pj, ps, pe = _edf(js.r, js.c, js.d, True)
    return tuple(_margins(js.r, js.c, js.d, pj, ps, pe))


def exclusive_min_slack(js: JobSet) -> tuple[int | None, ...]:
    """Per job, the least slack over windows NOT holding it (None when every window holds it).

    A window misses job i iff t1 > r_i or t2 < d_i: the minimum is that of the row minima past r_i and
    the column minima before d_i.
    """
    _check(js)
    r, c, d = js.r, js.c, js.d
    f, _, _, _ = _edf(r, c, d, False)
    t1s, rmins, _ = _rows(r, d, _reverse_starts(r, c, d))
    t2s, cmins = _cols(d, f)
    suffix = list(accumulate(reversed(rmins), min))[::-1]
    prefix = list(accumulate(cmins, min))
    out: list[int | None] = []
    for i in range(len(r)):
        a = bisect_right(t1s, r[i])  # rows t1 > r_i start here
        b = bisect_left(t2s, d[i])  # columns t2 < d_i end here
        best = suffix[a] if a < len(suffix) else None
        if b and (best is None or prefix[b - 1] < best):
            best = prefix[b - 1]
        out.append(best)
    return tuple(out)


ScheduleHook = Callable[[Sequence[int], Sequence[int], Sequence[int], Sequence[int], int], None]


def analyse(js: JobSet, *, max_violations: int = 100, on_schedule: ScheduleHook | None = None) -> Analysis:
    """The full SPEC §2 analysis: feasibility, min_slack, tightest window, EDF witness, margins, violations.

    `on_schedule(finish, piece_jobs, piece_starts, piece_ends, min_slack)` is called as soon as the EDF
    schedule is known, before the margins (the larger part of the work): the gate starts Z3 there.
    """
    _check(js)
    r, c, d = js.r, js.c, js.d
    n = len(r)
    f, pj, ps, pe = _edf(r, c, d, True)
    slack = tuple(map(sub, d, f))
    low = min(slack)
    if on_schedule is not None:
        on_schedule(f, pj, ps, pe, low)
    margin = _margins(r, c, d, pj, ps, pe)
    if min(margin) != low:  # pragma: no cover - proved equal; a cheap guard on the proofs
        raise RuntimeError("pdc: EDF lateness and wcet margins disagree on min_slack")
    # A window of least slack starts at the earliest release it holds (else moving t1 up would lower its
    # slack), and that job's margin is min_slack; so the earliest such t1 is the least release of a job
    # whose margin is min_slack.
    t1 = min(r[i] for i in range(n) if margin[i] == low)
    t2, v = _row_scan(r, c, d, sorted(range(n), key=d.__getitem__), t1)
    if v != low:  # pragma: no cover - proved equal; a cheap guard on the proofs
        raise RuntimeError("pdc: EDF lateness, margins and the row scan disagree on min_slack")
    tightest = _window(r, c, d, t1, t2)
    violations: tuple[Window, ...] = ()
    if low < 0 and max_violations > 0:
        rows = _rows(r, d, _reverse_starts(r, c, d))
        if min(rows[1]) != low:  # pragma: no cover - proved equal
            raise RuntimeError("pdc: row minima disagree with EDF lateness")
        violations = _violations(r, c, d, rows, max_violations)
    return Analysis(
        feasible=low >= 0,
        min_slack=low,
        tightest=tightest,
        finish=tuple(f),
        slack=slack,
        wcet_margin=tuple(margin),
        schedule=tuple(map(Piece, pj, ps, pe)),
        violations=violations,
    )


def _violations(r: Ints, c: Ints, d: Ints, rows: tuple[list[int], list[int], list[int]],
                limit: int) -> tuple[Window, ...]:
    """The `limit` violated windows of largest deficit (ties: t1, then t2).

    A row's best window precedes its others, so the top `limit` windows lie in the `limit` rows whose best
    windows rank first, and the row ranked j-th (from 0) holds at most limit - j of them. A sweep over t1
    (descending, adding jobs) keeps row t1 as prefix sums over the deadlines in a tree of (sum, least
    prefix) per node; each chosen row gives its windows in (slack, t2) order by best-first search,
    stopping at slack >= 0, at its share, or past the worst of the best `limit` found so far.
    """
    t1s, rmins, minds = rows
    ranked = sorted((m, t) for m, t in zip(rmins, t1s) if m < 0)[:limit]
    rank = {t: j for j, (_, t) in enumerate(ranked)}
    mind = dict(zip(t1s, minds))
    n = len(r)
    ds = sorted(set(d))
    qpos = {v: q for q, v in enumerate(ds)}
    S, M, size = _prefix_tree([ds[0]] + list(map(sub, ds[1:], ds[:-1])), 4 * (ds[-1] + sum(c)) + 1)
    by_release_desc = sorted(range(n), key=r.__getitem__, reverse=True)
    ptr = 0
    worst: list[tuple[int, int, int]] = []  # max-heap of the best found so far, as (-slack, -t1, -t2)
    for t1 in sorted(rank, reverse=True):
        while ptr < n and r[by_release_desc[ptr]] >= t1:
            j = by_release_desc[ptr]
            ptr += 1
            if c[j]:
                _tree_add(S, M, size, qpos[d[j]], -c[j])
        share = limit - rank[t1]
        # canonical nodes of [q0, size), left to right, with the prefix sum before each
        i = qpos[mind[t1]] + size
        span = 1
        nodes = [(i, span)]
        while i > 1:
            if not i & 1:
                nodes.append((i + 1, span))
            i >>= 1
            span <<= 1
        off = S[1] - sum(S[k] for k, _ in nodes)
        heap: list[tuple[int, int, int, int, int]] = []  # (least value, first position, node, offset, span)
        for k, sp in nodes:
            heappush(heap, (off + M[k], (k - size // sp) * sp, k, off, sp))
            off += S[k]
        while heap and share:
            value, lo, k, off, sp = heappop(heap)
            slack = value - t1
            if slack >= 0:
                break
            if len(worst) == limit and (-slack, -t1, -ds[lo]) <= worst[0]:
                break  # this and everything after it ranks below the current top `limit`
            if k >= size:
                key = (-slack, -t1, -ds[lo])
                if len(worst) < limit:
                    heappush(worst, key)
                else:
                    heappushpop(worst, key)
                share -= 1
                continue
            lc = k + k
            sp >>= 1
            heappush(heap, (off + M[lc], lo, lc, off, sp))
            heappush(heap, (off + S[lc] + M[lc + 1], lo + sp, lc + 1, off + S[lc], sp))
    found = sorted((-a, -b, -e) for a, b, e in worst)
    out: list[Window] = []
    base_t1 = None
    base: list[int] = []
    for slack, t1, t2 in found:
        if t1 != base_t1:
            base_t1 = t1
            base = [j for j in range(n) if r[j] >= t1]
        out.append(Window(t1, t2, tuple([j for j in base if d[j] <= t2]), t2 - t1 - slack))
    return tuple(out)


def _prefix_tree(a: list[int], big: int) -> tuple[list[int], list[int], int]:
    """A tree over a[] holding per node (sum, least prefix sum); padding leaves have least prefix `big`."""
    p = len(a)
    size = 1 << (p - 1).bit_length() if p > 1 else 1
    S = [0] * (2 * size)
    M = [big] * (2 * size)
    S[size:size + p] = a
    M[size:size + p] = a
    for i in range(size - 1, 0, -1):
        lc = i + i
        sl = S[lc]
        S[i] = sl + S[lc + 1]
        m2 = sl + M[lc + 1]
        ml = M[lc]
        M[i] = ml if ml < m2 else m2  # noqa: FURB136 - hot loop, faster than min()
    return S, M, size


def _tree_add(S: list[int], M: list[int], size: int, q: int, v: int) -> None:
    """a[q] += v."""
    i = q + size
    S[i] += v
    M[i] += v
    i >>= 1
    while i:
        lc = i + i
        sl = S[lc]
        S[i] = sl + S[lc + 1]
        m2 = sl + M[lc + 1]
        ml = M[lc]
        M[i] = ml if ml < m2 else m2  # noqa: FURB136 - hot loop, faster than min()
        i >>= 1


# --------------------------------------------------------------------------------------------------
# UNSAT core


def unsat_core(js: JobSet, analysis: Analysis) -> Window:
    """The irreducible infeasible subset of SPEC §3, with its own tightest violated window.

    Deletion filter: S = the jobs of the window of largest deficit (ties t1, t2); in request order, drop
    j when S \\ {j} is still infeasible. Without j, a window's slack rises by C_j if it holds j and is
    unchanged otherwise, so S \\ {j} is feasible iff j lies in every violated window of S (r_j >= T1,
    the greatest t1 of a violated window, and d_j <= T2, the least t2) and C_j >= the greatest deficit.
    Those three numbers come from one forward and one reversed EDF run. Between runs, known violated
    windows (deficits kept up to date) prove drops, and the last run's numbers prove keeps (S only
    shrinks, and a subset of a feasible set is feasible); a run is needed only when neither applies.
    """
    if analysis.feasible:
        raise ValueError("unsat_core needs an infeasible job set")
    w0 = analysis.tightest
    members = list(w0.jobs)
    r, c, d = js.r, js.c, js.d
    alive = [True] * len(members)
    # witnesses: [t1, t2, deficit] of windows violated in the current S (deficit over current members)
    witnesses: list[list[int]] = [[w0.t1, w0.t2, w0.deficit]]
    exact: tuple[int, int, int] | None = None  # (T1, T2, greatest deficit) of S when last computed
    fresh = False  # no job dropped since
    for pos, j in enumerate(members):
        rj, cj, dj = r[j], c[j], d[j]
        if not fresh:
            if any(rj < w[0] or dj > w[1] or w[2] > cj for w in witnesses):
                drop = True  # a window violated without j
            elif exact is not None and rj >= exact[0] and dj <= exact[1] and cj >= exact[2]:
                drop = False  # j was needed in a superset of S, so it still is: subsets of feasible sets are feasible
            else:
                current = [members[k] for k in range(len(members)) if alive[k]]
                exact, witnesses = _core_state(r, c, d, current)
                fresh = True
        if fresh:
            assert exact is not None
            drop = rj < exact[0] or dj > exact[1] or cj < exact[2]
        if drop:
            alive[pos] = False
            fresh = False
            kept: list[list[int]] = []
            for w in witnesses:
                if w[0] <= rj and dj <= w[1]:
                    w[2] -= cj
                if w[2] > 0:
                    kept.append(w)
            witnesses = kept
    core = [members[k] for k in range(len(members)) if alive[k]]
    cr = [r[j] for j in core]
    cc = [c[j] for j in core]
    cd = [d[j] for j in core]
    rows = _rows(cr, cd, _reverse_starts(cr, cc, cd))
    t1, t2, v = _tightest(cr, cc, cd, rows, sorted(range(len(core)), key=cd.__getitem__))
    if v >= 0:  # pragma: no cover - the filter only drops jobs that leave S infeasible
        raise RuntimeError("pdc: unsat core is feasible")
    return _window(cr, cc, cd, t1, t2, core)


def _core_state(r: Ints, c: Ints, d: Ints, current: list[int]) -> tuple[tuple[int, int, int], list[list[int]]]:
    """(T1, T2, max deficit) of the infeasible subset `current`, and three violated windows as witnesses."""
    sr = [r[j] for j in current]
    sc = [c[j] for j in current]
    sd = [d[j] for j in current]
    f, _, _, _ = _edf(sr, sc, sd, False)
    rows = _rows(sr, sd, _reverse_starts(sr, sc, sd))
    t1s, rmins, _ = rows
    t2s, cmins = _cols(sd, f)
    t1_max = max(t for t, m in zip(t1s, rmins) if m < 0)
    t2_min = min(t for t, m in zip(t2s, cmins) if m < 0)
    by_deadline = sorted(range(len(sr)), key=sd.__getitem__)
    by_release_desc = sorted(range(len(sr)), key=sr.__getitem__, reverse=True)
    a1, a2, worst = _tightest(sr, sc, sd, rows, by_deadline)
    b2, vb = _row_scan(sr, sc, sd, by_deadline, t1_max)
    b1, vc = _col_scan(sr, sc, sd, by_release_desc, t2_min)
    witnesses = [[a1, a2, -worst], [t1_max, b2, -vb], [b1, t2_min, -vc]]
    return (t1_max, t2_min, -worst), witnesses
