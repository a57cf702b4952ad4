"""The dashboard's SVG charts: exact windows, one bar per piece at the documented coordinates, no dropped dips."""

from __future__ import annotations

import re
import xml.etree.ElementTree as ET
from decimal import Decimal, localcontext

import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from app.ui import charts
from app.ui.charts import Band, DemandWindow, GanttJob, GanttPiece, Point, WilsonStep

D = Decimal
SVG = "{http://www.w3.org/2000/svg}"


def parse(svg: str) -> ET.Element:
    # Charts are inlined into HTML without a namespace; give the parser one so the text is well-formed XML.
    return ET.fromstring(svg.replace("<svg ", '<svg xmlns="http://www.w3.org/2000/svg" ', 1))


def brute_rows(jobs: list[GanttJob]) -> list[tuple[Decimal, Decimal, Decimal]]:
    """Every window, by definition (SPEC §2): per release, the least-slack window holding a job (leftmost t2)."""
    with localcontext() as ctx:
        ctx.prec = 200  # exact for every value these tests build
        return _brute_rows(jobs)


def _brute_rows(jobs: list[GanttJob]) -> list[tuple[Decimal, Decimal, Decimal]]:
    out = []
    for t1 in sorted({j.release for j in jobs}):
        best = None
        for t2 in sorted({j.deadline for j in jobs}):
            held = [j for j in jobs if j.release >= t1 and j.deadline <= t2]
            if t2 < t1 or not held:
                continue
            demand = sum((j.wcet for j in held), D(0))
            slack = t2 - t1 - demand
            if best is None or slack < best[0]:
                best = (slack, t2, demand)
        assert best is not None
        out.append((t1, best[1], best[2]))
    return out


PAPER_A = [GanttJob("wp1", D(0), D("1.5"), D(4), D("1.5")), GanttJob("wp2", D(1), D("2.0"), D(6), D("3.5")),
           GanttJob("wp3", D(2), D("1.6"), D("7.5"), D("5.1"))]


def test_critical_windows_of_paper_case_a() -> None:
    rows = charts.critical_windows(PAPER_A)
    assert [(w.t1, w.t2, w.demand) for w in rows] == brute_rows(PAPER_A)
    assert min(w.slack for w in rows) == D("2.4")


job_st = st.tuples(st.integers(0, 20), st.integers(0, 8), st.integers(0, 15))


@settings(max_examples=200, deadline=None)
@given(st.lists(job_st, min_size=1, max_size=9))
def test_critical_windows_match_brute_force(rows: list[tuple[int, int, int]]) -> None:
    jobs = [GanttJob(f"j{i}", D(r) / 4, D(c) / 4, D(r + dd) / 4) for i, (r, c, dd) in enumerate(rows)]
    want = brute_rows(jobs)
    for method in ("tree", "array"):
        assert [(w.t1, w.t2, w.demand) for w in charts.critical_windows(jobs, method=method)] == want


def test_critical_windows_beyond_int64_use_the_tree() -> None:
    big = D("999999999999.999999")  # 18 significant digits: scaled by 10^6 the sums pass 2^62
    jobs = [GanttJob(f"j{i}", D(0), big, big * 4) for i in range(4)]
    with pytest.raises(ValueError, match="overflow"):
        charts.critical_windows(jobs, method="array")
    [w] = charts.critical_windows(jobs)
    assert (w.t1, w.t2, w.demand) == (D(0), big * 4, big * 4)


def test_gantt_one_bar_per_piece_at_the_scale() -> None:
    pieces = [GanttPiece("wp1", D(0), D("1.5")), GanttPiece("wp2", D("1.5"), D("3.5")),
              GanttPiece("wp3", D("3.5"), D("5.1"))]
    svg = charts.gantt_svg(PAPER_A, pieces, bands=[Band(D(0), D("7.5"), "tightest", "tightest")])
    root = parse(svg)
    bars = [e for e in root.iter(SVG + "rect") if e.get("class") == "piece"]
    assert len(bars) == 3
    scale = charts.gantt_scale(PAPER_A)
    assert scale.t_min == 0 and scale.t_max == D("7.5")
    for bar, p in zip(bars, pieces):
        assert bar.get("data-job") == p.job
        assert D(bar.get("data-start", "")) == p.start
        x = float(bar.get("x", "nan"))
        w = float(bar.get("width", "nan"))
        assert abs(x - (charts.PLOT_LEFT + float(p.start) * charts.PLOT_WIDTH / 7.5)) < 0.01
        assert abs(w - float(p.end - p.start) * charts.PLOT_WIDTH / 7.5) < 0.01
    assert len([e for e in root.iter(SVG + "path") if e.get("class") == "release"]) == 3
    assert len([e for e in root.iter(SVG + "line") if e.get("class") == "deadline"]) == 3
    slack = [e for e in root.iter(SVG + "rect") if e.get("class") == "slack"]
    assert [e.get("data-job") for e in slack] == ["wp1", "wp2", "wp3"]
    assert root.find(SVG + "title") is not None


def test_gantt_marks_late_jobs_and_escapes_ids() -> None:
    jobs = [GanttJob('<a&"b>', D(0), D(3), D(2), D(3))]
    svg = charts.gantt_svg(jobs, [GanttPiece('<a&"b>', D(0), D(3))])
    root = parse(svg)
    assert [e.get("class") for e in root.iter(SVG + "rect") if e.get("class") in ("slack", "late")] == ["late"]
    assert "<a&" not in svg


def test_gantt_skips_pieces_of_jobs_not_shown() -> None:
    svg = charts.gantt_svg(PAPER_A[:1], [GanttPiece("wp1", D(0), D(1)), GanttPiece("wp2", D(1), D(2))])
    assert svg.count('class="piece"') == 1


def test_demand_chart_marks_windows_over_the_line() -> None:
    ok = DemandWindow(D(0), D(10), D(4))
    bad = DemandWindow(D(0), D(10), D("12.4"))
    root = parse(charts.demand_svg([ok, bad], highlight=[bad]))
    circles = list(root.iter(SVG + "circle"))
    assert [c.get("class") for c in circles] == ["window", "window over", "window highlight over"]
    assert circles[1].get("data-demand") == "12.4"
    assert root.find(SVG + "line[@class='identity']") is not None


def test_downsample_keeps_every_bucket_extreme() -> None:
    pts = [Point(D(i), D(5)) for i in range(10000)]
    pts[4321] = Point(D(4321), D(-3))
    out = charts.downsample(pts, 100)
    assert len(out) <= 200
    assert min(p.value for p in out) == D(-3)
    assert [p.t for p in out] == sorted(p.t for p in out)
    assert charts.downsample(pts[:50], 100) == pts[:50]


def test_robustness_chart_marks_failures() -> None:
    pts = [Point(D(1), D("2.5")), Point(D(2), D("0.5")), Point(D(3), D("1.2"))]
    root = parse(charts.robustness_svg(pts, D("1.2"), t_range=(D(0), D(4)), title="leg_deadlines"))
    obs = [c for c in root.iter(SVG + "circle")]
    assert [c.get("class") for c in obs] == ["obs", "obs fail", "obs"]  # exactly at the threshold passes
    assert root.find(SVG + "line[@class='threshold']").get("data-value") == "1.2"  # type: ignore[union-attr]


def test_wilson_chart_final_interval_against_bound() -> None:
    steps = [WilsonStep(D(i), 8 * i // 100, i, D("0.05"), D("0.12")) for i in range(1, 101)]
    root = parse(charts.wilson_svg(steps, D("0.05"), title="perception_fail"))
    final = root.find(SVG + "line[@data-trials='100']")
    assert final is not None and final.get("data-failures") == "8"
    assert "open" in (final.get("class") or "")
    empty = charts.wilson_svg([], D("0.05"), title="none")
    assert "no trials yet" in empty


def test_dec_text_is_canonical() -> None:
    assert [charts.dec_text(v) for v in (D("2.40"), D("-0"), D("1E+2"), D("0.0000001"), 7)] == \
        ["2.4", "0", "100", "0.0000001", "7"]


def test_no_external_reference_in_any_chart() -> None:
    svg = charts.gantt_svg(PAPER_A, []) + charts.demand_svg(charts.critical_windows(PAPER_A))
    assert not re.search(r"(href|src)=", svg)


def test_demand_curve_is_the_row_staircase() -> None:
    curve = charts.demand_curve(PAPER_A, D(0))
    assert [(w.t2, w.demand) for w in curve] == [(D(4), D("1.5")), (D(6), D("3.5")), (D("7.5"), D("5.1"))]
    assert [(w.t2, w.demand) for w in charts.demand_curve(PAPER_A, D(1))] == [(D(6), D(2)), (D("7.5"), D("3.6"))]
    root = parse(charts.demand_svg(charts.critical_windows(PAPER_A), curve=curve))
    line = root.find(SVG + "polyline[@class='dbf']")
    assert line is not None and len((line.get("points") or "").split()) == 1 + 2 * len(curve)


@settings(max_examples=150, deadline=None)
@given(st.lists(job_st, min_size=1, max_size=9))
def test_tightest_from_margins_is_the_least_row_minimum(rows: list[tuple[int, int, int]]) -> None:
    from app.gate import pdc
    from app.gate.model import JobSet
    from app.ui.queries import witness_tightest

    jobs = [GanttJob(f"j{i}", D(r) / 4, D(c) / 4, D(r + dd) / 4) for i, (r, c, dd) in enumerate(rows)]
    js = JobSet.from_tuples([(j.id, j.release, j.wcet, j.deadline) for j in jobs])
    margins = [js.dec(m) for m in pdc.analyse(js).wcet_margin]
    got = witness_tightest(jobs, margins)
    best = min(charts.critical_windows(jobs), key=lambda w: (w.slack, w.t1, w.t2))
    assert got is not None and (got.t1, got.t2, got.demand) == (best.t1, best.t2, best.demand)


def test_thin_staircase_keeps_the_least_slack_step_and_the_end() -> None:
    curve = [DemandWindow(D(0), D(i + 1), D(i) / 2) for i in range(5000)]
    curve[1234] = DemandWindow(D(0), D(1235), D(1300))
    thin = charts.thin_staircase(curve, 100)
    assert len(thin) <= 102 and curve[1234] in thin and thin[-1] == curve[-1]
    assert [w.t2 for w in thin] == sorted(w.t2 for w in thin)


def test_critical_windows_stay_exact_with_many_digits() -> None:
    tiny = D("0." + "0" * 39 + "1")                  # 40 decimal places: scaled values of 52 digits
    big = D("999999999999." + "0" * 39 + "1")
    jobs = [GanttJob("a", D(0), big, D("999999999999.5")), GanttJob("b", tiny, tiny, D(1))]
    got = [(w.t1, w.t2, w.demand) for w in charts.critical_windows(jobs)]
    assert got == brute_rows(jobs)
    assert got[0][2] == D("999999999999." + "0" * 39 + "2")
    assert charts.critical_windows(jobs)[0].slack == D("0.4" + "9" * 38 + "8")
