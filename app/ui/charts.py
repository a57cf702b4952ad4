"""Inline SVG charts of the dashboard: pure functions from exact values to SVG text.

Every chart is a plain `<svg>` element (no script, no external reference) with a `<title>` and `<desc>` for
screen readers, and carries the exact decimal values it draws in `data-*` attributes, so a test (or a user
with the inspector) can check a bar against the certificate without trusting pixel arithmetic.

Numbers arrive as `Decimal` (the certificate's exact values); they are turned into floats only to place
pixels. Nothing here decides anything: the gate and the policy do, and these functions draw what they said.

Scales are linear: `x(t) = PLOT_LEFT + (t - t_min) * (PLOT_WIDTH / (t_max - t_min))`, written with two
decimals. `gantt_scale` returns that mapping so tests and templates use the same one.
"""

from __future__ import annotations

import math
from collections.abc import Iterable, Sequence
from dataclasses import dataclass
from decimal import Decimal
from html import escape

import numpy as np

from app.gate.model import Job, JobSet
from app.numbers import EXACT

# Geometry shared by the time charts (pixels of the SVG user space; the SVG scales with the page).
PLOT_LEFT = 150
PLOT_WIDTH = 760
PLOT_RIGHT_PAD = 20
LANE_MAX = 22
LANE_MIN = 6
AXIS_H = 34
TOP_PAD = 10
MAX_LABEL = 18


def _f(v: Decimal | float | int) -> float:
    return float(v)


def _n(v: float) -> str:
    """A pixel coordinate with two decimals and no trailing zeros (small, stable SVG text)."""
    text = f"{v:.2f}".rstrip("0").rstrip(".")
    return "0" if text in ("-0", "") else text


def dec_text(v: Decimal | int) -> str:
    """Canonical decimal text (plain notation, no trailing zeros), as the certificate writes numbers."""
    if isinstance(v, int):
        return str(v)
    text = str(v)
    if "E" in text or "e" in text:
        text = format(v.normalize(), "f")
    if "." in text:
        text = text.rstrip("0").rstrip(".")
    return "0" if text in ("-0", "", "-") else text


def _attr(v: object) -> str:
    return escape(str(v), quote=True)


def _short(label: str) -> str:
    return label if len(label) <= MAX_LABEL else label[: MAX_LABEL - 1] + "…"


# ------------------------------------------------------------------------------------------------ inputs


@dataclass(frozen=True)
class GanttJob:
    """One job (leg) of the EDF witness: its facts and, when the schedule ran it, its finish."""

    id: str
    release: Decimal
    wcet: Decimal
    deadline: Decimal
    finish: Decimal | None = None


@dataclass(frozen=True)
class GanttPiece:
    """One maximal execution piece `[start, end)` of job `job` (SPEC §2)."""

    job: str
    start: Decimal
    end: Decimal


@dataclass(frozen=True)
class Band:
    """A time window drawn across the chart: the tightest window (`tightest`) or a violated one (`violated`)."""

    t1: Decimal
    t2: Decimal
    kind: str
    label: str


@dataclass(frozen=True)
class Scale:
    """The linear map from mission time to x pixels used by the Gantt and the robustness chart."""

    t_min: Decimal
    t_max: Decimal

    @property
    def px_per_s(self) -> float:
        span = _f(self.t_max - self.t_min)
        return PLOT_WIDTH / span if span > 0 else 0.0

    def x(self, t: Decimal) -> float:
        """x pixel of mission time t."""
        if self.t_max == self.t_min:
            return PLOT_LEFT + PLOT_WIDTH / 2
        return PLOT_LEFT + _f(t - self.t_min) * self.px_per_s


def gantt_scale(jobs: Sequence[GanttJob], bands: Sequence[Band] = ()) -> Scale:
    """The time range a Gantt shows: from the least release to the latest deadline, finish or band end."""
    lows = [j.release for j in jobs] + [b.t1 for b in bands]
    highs = [j.deadline for j in jobs] + [j.finish for j in jobs if j.finish is not None] + [b.t2 for b in bands]
    lo, hi = (min(lows), max(highs)) if lows else (Decimal(0), Decimal(1))
    return Scale(lo, hi if hi > lo else lo + 1)


def _ticks(lo: float, hi: float, want: int = 8) -> list[float]:
    """Round tick values (1, 2, 5 times a power of ten) covering [lo, hi]."""
    span = hi - lo
    if span <= 0 or not math.isfinite(span):
        return [lo]
    raw = span / want
    mag = 10 ** math.floor(math.log10(raw))
    step = next(m * mag for m in (1, 2, 5, 10) if m * mag >= raw)
    first = math.ceil(lo / step) * step
    out: list[float] = []
    v = first
    while v <= hi + step * 1e-9 and len(out) < 50:
        out.append(round(v, 12))
        v += step
    return out


def _tick_label(v: float) -> str:
    text = f"{v:.6f}".rstrip("0").rstrip(".")
    return "0" if text in ("-0", "") else text


# ------------------------------------------------------------------------------------------------ Gantt


def lane_height(n_jobs: int) -> int:
    """Lane height for n jobs: 22 px for small missions, shrinking to 6 px so large ones stay scrollable."""
    if n_jobs <= 0:
        return LANE_MAX
    return max(LANE_MIN, min(LANE_MAX, 900 // n_jobs))


def gantt_svg(jobs: Sequence[GanttJob], pieces: Iterable[GanttPiece], *, bands: Sequence[Band] = (),
              title: str = "EDF schedule", scale: Scale | None = None) -> str:
    """The EDF witness as a Gantt chart: one lane per job, one bar (`rect.piece`) per execution piece.

    Per job: a release mark (`.release`) and a deadline mark (`.deadline`); the slack between finish and
    deadline shaded (`.slack`), or the lateness between deadline and finish when the job misses it (`.late`).
    `bands` draw windows across all lanes: the tightest window or violated ones. Pieces of jobs not in `jobs`
    are skipped (the caller shows a page of lanes).
    """
    scale = scale or gantt_scale(jobs, bands)
    lane = lane_height(len(jobs))
    bar = max(3, lane - 6)
    lane_of = {j.id: i for i, j in enumerate(jobs)}
    height = TOP_PAD + lane * len(jobs) + AXIS_H
    width = PLOT_LEFT + PLOT_WIDTH + PLOT_RIGHT_PAD
    desc = (f"{len(jobs)} jobs from t={dec_text(scale.t_min)} s to t={dec_text(scale.t_max)} s; "
            "bars are execution pieces, triangles releases, thick lines deadlines, hatched slack.")
    out: list[str] = [
        f'<svg class="chart gantt" viewBox="0 0 {width} {height}" width="{width}" height="{height}" '
        f'role="img" aria-labelledby="gantt-title gantt-desc" data-px-per-s="{_n(scale.px_per_s)}" '
        f'data-t-min="{dec_text(scale.t_min)}" data-t-max="{dec_text(scale.t_max)}" data-left="{PLOT_LEFT}">',
        f'<title id="gantt-title">{escape(title)}</title><desc id="gantt-desc">{escape(desc)}</desc>',
    ]
    plot_h = lane * len(jobs)
    for i in range(1, len(jobs), 2):
        out.append(f'<rect class="lane-alt" x="{PLOT_LEFT}" y="{TOP_PAD + i * lane}" width="{PLOT_WIDTH}" '
                   f'height="{lane}"/>')
    for b in bands:
        x1, x2 = scale.x(b.t1), scale.x(b.t2)
        out.append(f'<rect class="band {_attr(b.kind)}" x="{_n(x1)}" y="{TOP_PAD}" width="{_n(max(x2 - x1, 1))}" '
                   f'height="{plot_h}" data-t1="{dec_text(b.t1)}" data-t2="{dec_text(b.t2)}">'
                   f'<title>{escape(b.label)}</title></rect>')
    for i, j in enumerate(jobs):
        y = TOP_PAD + i * lane
        mid = y + lane / 2
        if lane >= 10:
            out.append(f'<text class="lane-label" x="{PLOT_LEFT - 6}" y="{_n(mid + 4)}" text-anchor="end">'
                       f'{escape(_short(j.id))}</text>')
        if j.finish is not None:
            xf, xd = scale.x(j.finish), scale.x(j.deadline)
            cls, lo, hi = ("slack", xf, xd) if j.finish <= j.deadline else ("late", xd, xf)
            out.append(f'<rect class="{cls}" x="{_n(lo)}" y="{_n(y + 2)}" width="{_n(hi - lo)}" '
                       f'height="{lane - 4}" data-job="{_attr(j.id)}"><title>{escape(j.id)}: '
                       f'{"slack" if cls == "slack" else "late by"} {dec_text(abs(EXACT.subtract(j.deadline, j.finish)))} s'
                       '</title></rect>')
        xr = scale.x(j.release)
        tri = min(5.0, lane / 3)
        out.append(f'<path class="release" data-job="{_attr(j.id)}" data-t="{dec_text(j.release)}" '
                   f'd="M{_n(xr)} {_n(y + lane - 1)} l{_n(-tri)} {_n(-tri * 1.4)} h{_n(2 * tri)} z">'
                   f'<title>{escape(j.id)} released at {dec_text(j.release)} s</title></path>')
        xd = scale.x(j.deadline)
        out.append(f'<line class="deadline" data-job="{_attr(j.id)}" data-t="{dec_text(j.deadline)}" '
                   f'x1="{_n(xd)}" x2="{_n(xd)}" y1="{y + 1}" y2="{y + lane - 1}">'
                   f'<title>{escape(j.id)} deadline {dec_text(j.deadline)} s</title></line>')
    for p in pieces:
        at = lane_of.get(p.job)
        if at is None:
            continue
        x1, x2 = scale.x(p.start), scale.x(p.end)
        top = TOP_PAD + at * lane + (lane - bar) / 2
        out.append(f'<rect class="piece" x="{_n(x1)}" y="{_n(top)}" width="{_n(max(x2 - x1, 0))}" height="{bar}" '
                   f'data-job="{_attr(p.job)}" data-start="{dec_text(p.start)}" data-end="{dec_text(p.end)}">'
                   f'<title>{escape(p.job)} runs {dec_text(p.start)}–{dec_text(p.end)} s</title></rect>')
    out.append(_time_axis(scale, TOP_PAD + plot_h))
    out.append("</svg>")
    return "".join(out)


def _time_axis(scale: Scale, y: float, label: str = "mission time (s)") -> str:
    parts = [f'<g class="axis"><line x1="{PLOT_LEFT}" x2="{PLOT_LEFT + PLOT_WIDTH}" y1="{_n(y)}" y2="{_n(y)}"/>']
    for v in _ticks(_f(scale.t_min), _f(scale.t_max)):
        x = scale.x(Decimal(repr(v)))
        parts.append(f'<line x1="{_n(x)}" x2="{_n(x)}" y1="{_n(y)}" y2="{_n(y + 4)}"/>'
                     f'<text x="{_n(x)}" y="{_n(y + 16)}" text-anchor="middle">{_tick_label(v)}</text>')
    parts.append(f'<text x="{PLOT_LEFT + PLOT_WIDTH / 2}" y="{_n(y + 30)}" text-anchor="middle">{escape(label)}'
                 '</text></g>')
    return "".join(parts)


# ------------------------------------------------------------------------------------------------ demand


@dataclass(frozen=True)
class DemandWindow:
    """A PDC window [t1, t2] and the WCET demand of the jobs released and due inside it."""

    t1: Decimal
    t2: Decimal
    demand: Decimal

    @property
    def length(self) -> Decimal:
        return EXACT.subtract(self.t2, self.t1)

    @property
    def slack(self) -> Decimal:
        return EXACT.subtract(self.length, self.demand)


_BIG = 10**80  # beyond any scaled value or demand a mission can hold (SPEC §1 limits)


class _MinTree:
    """Segment tree with suffix add and leftmost suffix minimum (lazy propagation, exact integers)."""

    def __init__(self, values: Sequence[int]) -> None:
        self.n = len(values)
        size = 1
        while size < self.n:
            size *= 2
        self.size = size
        self.lo = [_BIG] * (2 * size)
        self.idx = [0] * (2 * size)
        self.lazy = [0] * (2 * size)
        for i in range(size):
            self.lo[size + i] = values[i] if i < self.n else _BIG
            self.idx[size + i] = i
        for k in range(size - 1, 0, -1):
            self._pull(k)

    def _pull(self, k: int) -> None:
        a, b = 2 * k, 2 * k + 1
        best = b if self.lo[b] < self.lo[a] else a
        self.lo[k], self.idx[k] = self.lo[best] + self.lazy[k], self.idx[best]

    def add(self, start: int, v: int, k: int = 1, lo: int = 0, hi: int = -1) -> None:
        """values[start:n] += v."""
        hi = self.size if hi < 0 else hi
        if hi <= start or lo >= self.n:
            return
        if start <= lo and hi <= self.n:
            self.lo[k] += v
            self.lazy[k] += v
            return
        mid = (lo + hi) // 2
        self.add(start, v, 2 * k, lo, mid)
        self.add(start, v, 2 * k + 1, mid, hi)
        self._pull(k)

    def suffix_min(self, start: int, k: int = 1, lo: int = 0, hi: int = -1) -> tuple[int, int]:
        """(min, leftmost index) of values[start:n]; (_BIG, -1) when empty."""
        hi = self.size if hi < 0 else hi
        if hi <= start or lo >= self.n:
            return _BIG, -1
        if start <= lo and hi <= self.n:
            return self.lo[k], self.idx[k]
        mid = (lo + hi) // 2
        a = self.suffix_min(start, 2 * k, lo, mid)
        b = self.suffix_min(start, 2 * k + 1, mid, hi)
        best = b if b[0] < a[0] else a
        return (best[0] + self.lazy[k], best[1]) if best[1] >= 0 else best


class _ArrayColumns:
    """The same two operations on a numpy int64 array: O(m) each, but in C (used while sums cannot overflow)."""

    def __init__(self, values: Sequence[int]) -> None:
        self.v = np.array(values, dtype=np.int64)

    def add(self, start: int, v: int) -> None:
        self.v[start:] += v

    def suffix_min(self, start: int) -> tuple[int, int]:
        seg = self.v[start:]
        i = int(np.argmin(seg))          # the first minimum: the leftmost t2
        return int(seg[i]), start + i


_INT64_SAFE = 2**62


def critical_windows(jobs: Sequence[GanttJob], *, method: str = "auto") -> list[DemandWindow]:
    """For every distinct release t1, the window [t1, t2] of least slack starting there (leftmost t2).

    These row minima are the windows the Processor Demand Criterion is decided on: the job set is feasible
    iff none lies above `demand = length` (SPEC §2), and the least of them is the tightest window.
    Releases are swept from the latest down, each job adding its WCET to every deadline column at or after its
    own deadline; a row's answer is the least `t2 - demand` over columns holding a job. `method`: "tree" (a
    lazy segment tree on Python integers, O(n log n)), "array" (numpy int64, O(n·m) in C: faster up to
    thousands of jobs, used only when no sum can overflow), or "auto" (array when it is exact, else tree).
    """
    if not jobs:
        return []
    js = JobSet.of(Job(j.id, j.release, j.wcet, j.deadline) for j in jobs)
    r, c, d = js.r, js.c, js.d
    cols = sorted(set(d))
    col = {v: i for i, v in enumerate(cols)}
    fits = max(max(map(abs, d)), max(map(abs, r))) + sum(c) < _INT64_SAFE
    if method == "auto":
        method = "array" if fits else "tree"
    if method == "array" and not fits:
        raise ValueError("these values overflow int64: use the tree")
    columns: _MinTree | _ArrayColumns = _ArrayColumns(cols) if method == "array" else _MinTree(cols)
    order = sorted(range(len(r)), key=lambda i: -r[i])
    places = -js.places

    def back(v: int) -> Decimal:  # exact: a power-of-ten scale only moves the exponent
        return Decimal(int(v)).scaleb(places, EXACT)

    out: list[DemandWindow] = []
    least_col = len(cols)
    k = 0
    while k < len(order):
        t1 = r[order[k]]
        while k < len(order) and r[order[k]] == t1:
            j = order[k]
            columns.add(col[d[j]], -c[j])
            least_col = min(least_col, col[d[j]])
            k += 1
        value, at = columns.suffix_min(least_col)
        t2 = cols[at]
        slack = value - t1
        out.append(DemandWindow(back(t1), back(t2), back(t2 - t1 - slack)))
    out.reverse()
    return out


def demand_curve(jobs: Sequence[GanttJob], t1: Decimal) -> list[DemandWindow]:
    """The demand of every window [t1, t2] holding a job, t2 over the deadlines: the classic demand-bound
    staircase of one row (for t1 = 0 and equal releases, exactly the demand bound function)."""
    held = sorted((j for j in jobs if j.release >= t1), key=lambda j: j.deadline)
    out: list[DemandWindow] = []
    acc = Decimal(0)
    for k, j in enumerate(held):
        acc = EXACT.add(acc, j.wcet)
        if k + 1 == len(held) or held[k + 1].deadline != j.deadline:
            out.append(DemandWindow(t1, j.deadline, acc))
    return out


def least_slack(curve: Sequence[DemandWindow]) -> DemandWindow | None:
    """The window of least slack of one row (leftmost t2 on ties)."""
    return min(curve, key=lambda w: (w.slack, w.t2)) if curve else None


def thin_staircase(curve: Sequence[DemandWindow], max_steps: int) -> list[DemandWindow]:
    """At most about `max_steps` steps of a staircase, evenly spaced, always keeping its least-slack step and
    its last one (merged steps still rise monotonically, so the drawing stays a staircase)."""
    if len(curve) <= max_steps:
        return list(curve)
    stride = -(-len(curve) // max_steps)
    keep = set(range(stride - 1, len(curve), stride)) | {len(curve) - 1}
    low = least_slack(curve)
    return [w for i, w in enumerate(curve) if i in keep or w is low]


def demand_svg(windows: Sequence[DemandWindow], *, highlight: Sequence[DemandWindow] = (),
               curve: Sequence[DemandWindow] = (), title: str = "Processor demand") -> str:
    """Demand against window length for the critical windows, with the line `demand = length`.

    A point on or below the line fits (its slack is what is left); a point above it is a violated window.
    `highlight` (the tightest window, or the UNSAT core's) is drawn larger; `curve` (see `demand_curve`) is
    drawn as a staircase through the highlighted window's row. Both axes share one scale, so the line is the
    diagonal.
    """
    size, left, bottom, pad = 420, 60, 44, 16
    plot = size - left - pad
    top = pad
    pts = list(windows) + list(highlight) + list(curve)
    hi = max([_f(w.length) for w in pts] + [_f(w.demand) for w in pts] + [1e-9])
    hi *= 1.05

    def px(v: Decimal) -> float:
        return left + _f(v) / hi * plot

    def py(v: Decimal) -> float:
        return top + plot - _f(v) / hi * plot

    h = top + plot + bottom
    w = left + plot + pad
    desc = (f"{len(windows)} critical windows; points above the diagonal demand more than their length "
            "(infeasible), points below have slack.")
    out = [f'<svg class="chart demand" viewBox="0 0 {w} {h}" width="{w}" height="{h}" role="img" '
           f'aria-labelledby="demand-title demand-desc">'
           f'<title id="demand-title">{escape(title)}</title><desc id="demand-desc">{escape(desc)}</desc>',
           f'<line class="identity" x1="{left}" y1="{_n(top + plot)}" x2="{_n(left + plot)}" y2="{top}">'
           '<title>demand = length</title></line>']
    if curve:
        steps: list[str] = []
        prev = Decimal(0)
        for win in curve:
            steps.append(f"{_n(px(win.length))},{_n(py(prev))} {_n(px(win.length))},{_n(py(win.demand))}")
            prev = win.demand
        t1 = dec_text(curve[0].t1)
        out.append(f'<polyline class="dbf" points="{_n(px(Decimal(0)))},{_n(py(Decimal(0)))} {" ".join(steps)}" '
                   f'data-t1="{t1}"><title>demand of [{t1}, t2] as t2 grows</title></polyline>')
    for cls, group in (("window", windows), ("window highlight", highlight)):
        for win in group:
            bad = win.demand > win.length
            out.append(f'<circle class="{cls}{" over" if bad else ""}" cx="{_n(px(win.length))}" '
                       f'cy="{_n(py(win.demand))}" r="{5 if "highlight" in cls else 3}" '
                       f'data-t1="{dec_text(win.t1)}" data-t2="{dec_text(win.t2)}" '
                       f'data-demand="{dec_text(win.demand)}"><title>[{dec_text(win.t1)}, {dec_text(win.t2)}]: '
                       f'demand {dec_text(win.demand)} s in {dec_text(win.length)} s '
                       f'({"deficit" if bad else "slack"} {dec_text(abs(win.slack))} s)</title></circle>')
    out.append(f'<g class="axis"><line x1="{left}" x2="{left + plot}" y1="{top + plot}" y2="{top + plot}"/>'
               f'<line x1="{left}" x2="{left}" y1="{top}" y2="{top + plot}"/>')
    for v in _ticks(0, hi, 5):
        dv = Decimal(repr(v))
        out.append(f'<text x="{_n(px(dv))}" y="{_n(top + plot + 16)}" text-anchor="middle">{_tick_label(v)}</text>'
                   f'<text x="{left - 6}" y="{_n(py(dv) + 4)}" text-anchor="end">{_tick_label(v)}</text>')
    out.append(f'<text x="{left + plot / 2}" y="{top + plot + 36}" text-anchor="middle">window length (s)</text>'
               f'<text transform="translate(14 {top + plot / 2}) rotate(-90)" text-anchor="middle">demand (s)</text>'
               '</g></svg>')
    return "".join(out)


# ------------------------------------------------------------------------------------------------ evidence


@dataclass(frozen=True)
class Point:
    """One observation: mission time t and a value (robustness, or a Wilson bound)."""

    t: Decimal
    value: Decimal


def downsample(points: Sequence[Point], buckets: int) -> list[Point]:
    """At most 2 * buckets points: the lowest and highest value of each equal-time bucket, in time order.

    Keeping each bucket's extremes keeps every dip below a threshold visible, which is what a reader of a
    robustness chart looks for; a plain stride would drop them.
    """
    if len(points) <= 2 * buckets or buckets <= 0:
        return list(points)
    lo_t, hi_t = points[0].t, points[-1].t
    span = hi_t - lo_t
    groups: dict[int, list[Point]] = {}
    for p in points:
        b = 0 if span == 0 else min(buckets - 1, int((p.t - lo_t) / span * buckets))
        groups.setdefault(b, []).append(p)
    out: list[Point] = []
    for b in sorted(groups):
        g = groups[b]
        lo = min(g, key=lambda p: p.value)
        hi = max(g, key=lambda p: p.value)
        out.extend(sorted({id(lo): lo, id(hi): hi}.values(), key=lambda p: p.t))
    return out


def robustness_svg(points: Sequence[Point], threshold: Decimal, *, t_range: tuple[Decimal, Decimal],
                   title: str, total: int | None = None) -> str:
    """Robustness over mission time against the pass threshold `alpha * min_slack` (a dashed line).

    Points below the threshold are the property's `fail` observations (SPEC §7) and are drawn as `.fail`.
    """
    scale = Scale(t_range[0], t_range[1] if t_range[1] > t_range[0] else t_range[0] + 1)
    values = [p.value for p in points] + [threshold, Decimal(0)]
    v_lo, v_hi = _f(min(values)), _f(max(values))
    if v_hi <= v_lo:
        v_hi = v_lo + 1
    margin = (v_hi - v_lo) * 0.08
    v_lo, v_hi = v_lo - margin, v_hi + margin
    plot_h, top = 180, TOP_PAD
    width = PLOT_LEFT + PLOT_WIDTH + PLOT_RIGHT_PAD
    height = top + plot_h + AXIS_H

    def py(v: Decimal | float) -> float:
        return top + plot_h - (_f(v) - v_lo) / (v_hi - v_lo) * plot_h

    shown = len(points)
    desc = (f"{total if total is not None else shown} observations"
            f"{f' ({shown} drawn: the lowest and highest of each time bucket)' if total and total > shown else ''}; "
            f"threshold {dec_text(threshold)}; points below it fail.")
    slug = _attr(title.replace(" ", "-"))
    out = [f'<svg class="chart robustness" viewBox="0 0 {width} {height}" width="{width}" height="{height}" '
           f'role="img" aria-labelledby="rob-{slug}-t rob-{slug}-d">'
           f'<title id="rob-{slug}-t">{escape(title)}</title><desc id="rob-{slug}-d">{escape(desc)}</desc>',
           f'<line class="threshold" x1="{PLOT_LEFT}" x2="{PLOT_LEFT + PLOT_WIDTH}" y1="{_n(py(threshold))}" '
           f'y2="{_n(py(threshold))}" data-value="{dec_text(threshold)}"><title>alpha × min_slack = '
           f'{dec_text(threshold)}</title></line>']
    if len(points) > 1:
        path = " ".join(f"{_n(scale.x(p.t))},{_n(py(p.value))}" for p in points)
        out.append(f'<polyline class="series" points="{path}"/>')
    for p in points:
        cls = "obs fail" if p.value < threshold else "obs"
        out.append(f'<circle class="{cls}" cx="{_n(scale.x(p.t))}" cy="{_n(py(p.value))}" r="3" '
                   f'data-t="{dec_text(p.t)}" data-value="{dec_text(p.value)}"><title>t={dec_text(p.t)} s: '
                   f'robustness {dec_text(p.value)}</title></circle>')
    out.append(f'<g class="axis"><line x1="{PLOT_LEFT}" x2="{PLOT_LEFT}" y1="{top}" y2="{top + plot_h}"/>')
    for v in _ticks(v_lo, v_hi, 4):
        out.append(f'<text x="{PLOT_LEFT - 6}" y="{_n(py(v) + 4)}" text-anchor="end">{_tick_label(v)}</text>')
    out.append(f'<text transform="translate({PLOT_LEFT - 60} {top + plot_h / 2}) rotate(-90)" '
               'text-anchor="middle">robustness (s)</text></g>')
    out.append(_time_axis(scale, top + plot_h))
    out.append("</svg>")
    return "".join(out)


@dataclass(frozen=True)
class WilsonStep:
    """The accumulated counters after one tuple and their Wilson interval at 1 - gamma."""

    t: Decimal
    failures: int
    trials: int
    lower: Decimal
    upper: Decimal


def wilson_svg(steps: Sequence[WilsonStep], bound: Decimal, *, title: str) -> str:
    """The Wilson interval of the failure rate over trials (a band) against the property's bound (a line).

    The interval narrows as trials accumulate; the property fails once the band lies above the bound and
    passes once it lies below (SPEC §7, `significant` test; `conservative` fails on the upper edge).
    """
    width, left, plot_w, plot_h, top = PLOT_LEFT + PLOT_WIDTH + PLOT_RIGHT_PAD, PLOT_LEFT, PLOT_WIDTH, 160, TOP_PAD
    height = top + plot_h + AXIS_H
    n_max = max([s.trials for s in steps] + [1])
    v_hi = max([_f(s.upper) for s in steps] + [_f(bound) * 1.5, 0.01])
    v_hi = min(1.0, v_hi * 1.05)

    def px(n: int) -> float:
        return left + n / n_max * plot_w

    def py(v: Decimal | float) -> float:
        return top + plot_h - _f(v) / v_hi * plot_h

    slug = _attr(title.replace(" ", "-"))
    last = steps[-1] if steps else None
    desc = ("no trials yet" if last is None else
            f"{last.failures} failures in {last.trials} trials; interval [{dec_text(last.lower)}, "
            f"{dec_text(last.upper)}] against bound {dec_text(bound)}")
    out = [f'<svg class="chart wilson" viewBox="0 0 {width} {height}" width="{width}" height="{height}" role="img" '
           f'aria-labelledby="wil-{slug}-t wil-{slug}-d">'
           f'<title id="wil-{slug}-t">{escape(title)}</title><desc id="wil-{slug}-d">{escape(desc)}</desc>']
    if steps:
        upper = " ".join(f"{_n(px(s.trials))},{_n(py(s.upper))}" for s in steps)
        lower = " ".join(f"{_n(px(s.trials))},{_n(py(s.lower))}" for s in reversed(steps))
        out.append(f'<polygon class="interval" points="{upper} {lower}"><title>Wilson interval</title></polygon>')
        rate = " ".join(f"{_n(px(s.trials))},{_n(py(Decimal(s.failures) / s.trials))}" for s in steps if s.trials)
        out.append(f'<polyline class="series" points="{rate}"/>')
        if last is not None:
            state = "over" if last.lower > bound else ("under" if last.upper <= bound else "open")
            out.append(f'<line class="final {state}" x1="{_n(px(last.trials))}" x2="{_n(px(last.trials))}" '
                       f'y1="{_n(py(last.lower))}" y2="{_n(py(last.upper))}" data-lower="{dec_text(last.lower)}" '
                       f'data-upper="{dec_text(last.upper)}" data-trials="{last.trials}" '
                       f'data-failures="{last.failures}"><title>{escape(desc)}</title></line>')
    out.append(f'<line class="threshold" x1="{left}" x2="{left + plot_w}" y1="{_n(py(bound))}" '
               f'y2="{_n(py(bound))}" data-value="{dec_text(bound)}"><title>bound {dec_text(bound)}</title></line>')
    out.append(f'<g class="axis"><line x1="{left}" x2="{left + plot_w}" y1="{top + plot_h}" y2="{top + plot_h}"/>'
               f'<line x1="{left}" x2="{left}" y1="{top}" y2="{top + plot_h}"/>')
    for v in _ticks(0, v_hi, 4):
        out.append(f'<text x="{left - 6}" y="{_n(py(v) + 4)}" text-anchor="end">{_tick_label(v)}</text>')
    for v in _ticks(0, n_max, 6):
        out.append(f'<text x="{_n(px(int(v)))}" y="{top + plot_h + 16}" text-anchor="middle">{int(v)}</text>')
    out.append(f'<text x="{left + plot_w / 2}" y="{top + plot_h + 30}" text-anchor="middle">trials</text>'
               f'<text transform="translate({left - 60} {top + plot_h / 2}) rotate(-90)" text-anchor="middle">'
               'failure rate</text></g></svg>')
    return "".join(out)
