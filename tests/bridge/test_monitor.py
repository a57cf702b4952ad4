"""The STL monitors against RTAMT: streaming == RTAMT offline (delayed by the horizon) == RTAMT online."""

from __future__ import annotations

import math
import random

import pytest
from hypothesis import HealthCheck, example, given, settings
from hypothesis import strategies as st
from veriros_bridge.errors import StlError
from veriros_bridge.monitor import RTAMT, STREAMING, compile_monitor, plan_of, rtamt_offline

SIGNALS = ("x", "y")
S = 1_000_000_000


def run_online(formula: str, xs: list[float], ys: list[float], engine: str = "auto", period: str = "1") -> tuple[
        list[float], object]:
    m = compile_monitor(formula, SIGNALS, period, engine=engine)
    p = int(float(period) * S)
    return [m.update(k * p, (xs[k], ys[k])) for k in range(len(xs))], m


def offline(formula: str, xs: list[float], ys: list[float], period: str = "1") -> list[float]:
    p = int(float(period) * S)
    return rtamt_offline(formula, SIGNALS, period, [k * p for k in range(len(xs))], {"x": xs, "y": ys})


# -- formulas of the streaming fragment, as text -----------------------------------------------------------

VALUES = st.sampled_from([-2.5, -1.0, -0.0, 0.0, 0.5, 1.0, 1.0, 2.0, 3.25])
CONST = st.sampled_from(["0", "1", "-1", "0.5", "2"])


@st.composite
def atoms(draw: st.DrawFn) -> str:
    lhs = draw(st.sampled_from(["x", "y", "x - y", "x + y", "abs(x)", "2 * y"]))
    op = draw(st.sampled_from(["<=", "<", ">=", ">", "==", "!=="]))
    return f"({lhs} {op} {draw(CONST)})"


@st.composite
def formulas(draw: st.DrawFn, depth: int = 3) -> str:
    if depth == 0 or draw(st.integers(0, 3)) == 0:
        return draw(atoms())
    kind = draw(st.sampled_from(["not", "and", "or", "implies", "always", "eventually", "historically", "once",
                                 "historically_u", "once_u"]))
    sub = formulas(depth - 1)
    if kind == "not":
        return f"not({draw(sub)})"
    if kind in ("and", "or"):
        return f"({draw(sub)}) {kind} ({draw(sub)})"
    if kind == "implies":
        return f"({draw(sub)}) -> ({draw(sub)})"
    if kind.endswith("_u"):
        return f"{kind[:-2]}({draw(sub)})"
    a = draw(st.integers(0, 3))
    b = a + draw(st.integers(0, 3))
    return f"{kind}[{a}:{b}]({draw(sub)})"


traces = st.integers(12, 40).flatmap(lambda n: st.tuples(st.lists(VALUES, min_size=n, max_size=n),
                                                         st.lists(VALUES, min_size=n, max_size=n)))


@settings(max_examples=300, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(formulas(), traces)
# a horizon (13 samples) longer than the trace (12): no sample gets a value online, and none is compared
@example("always[0:1](always[3:6](always[3:6]((x <= 0))))",
         ([float(i % 3) - 1 for i in range(12)], [0.5] * 12))
def test_streaming_equals_rtamt_offline_delayed_by_the_horizon(formula: str, trace: tuple[list[float], list[float]]
                                                               ) -> None:
    xs, ys = trace
    online, m = run_online(formula, xs, ys, engine=STREAMING)
    ref = offline(formula, xs, ys)
    h = m.delay  # type: ignore[attr-defined]
    assert online[h:] == ref[:max(0, len(xs) - h)], formula


@settings(max_examples=60, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(formulas(depth=2), traces)
def test_streaming_equals_rtamt_online_wherever_rtamt_is_aligned(formula: str,
                                                                 trace: tuple[list[float], list[float]]) -> None:
    xs, ys = trace
    try:
        reference, r = run_online(formula, xs, ys, engine=RTAMT)
    except StlError as exc:
        assert "would misreport it" in exc.message
        return
    fast, m = run_online(formula, xs, ys, engine=STREAMING)
    h = m.delay  # type: ignore[attr-defined]
    assert r.delay == h  # type: ignore[attr-defined]
    assert fast[h:] == reference[h:], formula


def test_the_papers_operators_at_a_1000_sample_window_match_rtamt_exactly() -> None:
    rng = random.Random(7)
    xs = [rng.uniform(-3, 3) for _ in range(2500)]
    ys = [0.0] * len(xs)
    for formula in ("always[0:1000](x <= 2)", "eventually[0:1000](x >= 2.9)", "historically[0:1000](x > -2.9)",
                    "once[0:1000](x < -2.99)"):
        fast, m = run_online(formula, xs, ys, engine=STREAMING)
        slow, _ = run_online(formula, xs, ys, engine=RTAMT)
        assert m.engine == STREAMING and m.delay == (1000 if formula[0] in "ae" else 0)  # type: ignore[attr-defined]
        assert fast[m.delay:] == slow[m.delay:]  # type: ignore[attr-defined]
        assert fast[m.delay:] == offline(formula, xs, ys)[:len(xs) - m.delay]  # type: ignore[attr-defined]


def test_delay_is_the_horizon_in_samples_and_bounds_follow_the_period() -> None:
    assert compile_monitor("always[0:2](x <= 1)", SIGNALS, "0.5").delay == 4
    assert compile_monitor("eventually[1:3](always[0:2](x > 0))", SIGNALS, 1).delay == 5
    assert compile_monitor("historically[0:5](x > 0) and once(y > 0)", SIGNALS, 1).delay == 0
    m = compile_monitor("(x > 0) and eventually[0:2](y > 0)", SIGNALS, "0.5")
    assert m.delay == 4 and m.engine == STREAMING


def test_a_top_level_unbounded_always_is_an_invariant_whose_minimum_is_rtamts_value() -> None:
    rng = random.Random(3)
    xs = [rng.uniform(-1, 3) for _ in range(50)]
    ys = [rng.uniform(-1, 3) for _ in range(50)]
    formula = "always((x <= 2.5) and eventually[0:3](y >= 0))"
    online, m = run_online(formula, xs, ys)
    assert m.invariant and m.delay == 3  # type: ignore[attr-defined]
    reported = online[3:]
    body = offline("(x <= 2.5) and eventually[0:3](y >= 0)", xs, ys)
    assert reported == body[:len(xs) - 3]
    # RTAMT's offline always(...) at sample 0 is the least body value over the trace; online, the least
    # reported value covers every sample that can be decided (all but the last 3, which need look-ahead).
    whole = offline(formula, xs, ys)[0]
    assert min(reported) == min(body[:47]) and whole == min(body)


def test_operators_outside_the_fragment_run_on_rtamt_and_match_its_offline_values() -> None:
    rng = random.Random(11)
    xs = [rng.choice([-1.0, 0.0, 1.5, 2.0]) for _ in range(40)]
    ys = [rng.choice([-1.0, 0.5, 2.0]) for _ in range(40)]
    for formula in ("(x <= 2) until[0:2] (y > 1)", "rise(x > 1)", "(x > 0) since[0:3] (y > 0)", "x / 2 <= 1"):
        online, m = run_online(formula, xs, ys)
        assert m.engine == RTAMT, formula  # type: ignore[attr-defined]
        h = m.delay  # type: ignore[attr-defined]
        assert online[h:] == offline(formula, xs, ys)[:len(xs) - h], formula
    p = plan_of("rise(x > 1)", SIGNALS)
    assert p.engine == RTAMT and p.fallback_reason and "Rise" in p.fallback_reason


@pytest.mark.parametrize("formula, match", [
    ("eventually(x > 1)", "unboundedly far ahead"),
    ("always[0:2](always(x > 1))", "unboundedly far ahead"),
    ("always[0:500ms](x > 1)", "without a unit"),
    ("always[0:1.5](x > 1)", "whole number of sampling periods"),
    ("always(z <= 1)", "uses z"),
    ("always(x <=", "cannot parse"),
    ("((x <= 2) until[0:2] (y > 1)) and (x > 0)", "different horizons"),
    ("rise(x > 1) and rise(x > 1)", "repeats the temporal subformula"),
])
def test_formulas_the_bridge_cannot_monitor_are_refused_with_the_reason(formula: str, match: str) -> None:
    with pytest.raises(StlError, match=match):
        compile_monitor(formula, SIGNALS, 1)


def test_bad_periods_and_signal_names_are_refused() -> None:
    with pytest.raises(StlError, match="positive"):
        compile_monitor("x > 0", SIGNALS, 0)
    with pytest.raises(StlError, match="nanoseconds"):
        compile_monitor("x > 0", SIGNALS, "1e-10")
    with pytest.raises(StlError, match="identifier"):
        compile_monitor("x > 0", ("x", "linear.x"), 1)
    with pytest.raises(StlError, match="outside the streaming fragment"):
        compile_monitor("rise(x > 1)", SIGNALS, 1, engine=STREAMING)


def test_empty_windows_give_rtamts_padding() -> None:
    online, _ = run_online("once[2:3](x > 0)", [1.0, 2.0, 3.0, 4.0], [0.0] * 4)
    assert online == [-math.inf, -math.inf, 1.0, 2.0]
    online, _ = run_online("historically[1:3](x > 0)", [1.0, 2.0, 3.0, 4.0], [0.0] * 4)
    assert online == [math.inf, 1.0, 1.0, 1.0]
