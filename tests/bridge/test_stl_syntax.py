"""`veriros_bridge.stl_syntax` reads RTAMT's syntax as RTAMT does, and the monitors built on its trees give RTAMT's
values: the path a Python without RTAMT (3.13) takes, checked here against RTAMT itself."""

from __future__ import annotations

import math
from collections.abc import Iterator
from typing import Any

import pytest
from hypothesis import example, given
from hypothesis import strategies as st
from veriros_bridge import monitor, stl_syntax
from veriros_bridge.errors import StlError
from veriros_bridge.monitor import STREAMING, compile_monitor

from app.errors import InvalidInput
from app.stl import check_stl

rtamt = pytest.importorskip("rtamt")

SIGNALS = ("x", "y")
ARITY = {"Variable": 0, "Constant": 0}
UNARY = {"Neg", "Abs", "Sqrt", "Exp", "Rise", "Fall", "Always", "Eventually", "Historically", "Once", "Previous",
         "Next", "TimedAlways", "TimedEventually", "TimedHistorically", "TimedOnce"}


def shape(node: Any) -> Any:
    """A node as nested tuples: kind, its fields, and its children (RTAMT lists some children twice)."""
    kind = node.kind if isinstance(node, stl_syntax.Node) else type(node).__name__
    arity = ARITY.get(kind, 1 if kind in UNARY else 2)
    if kind == "Variable":
        fields: tuple[Any, ...] = (node.var, node.field)
    elif kind == "Constant":
        fields = (node.val,)
    elif kind == "Predicate":
        fields = (node.operator if isinstance(node.operator, int) else node.operator.value,)
    elif kind.startswith("Timed"):
        fields = (node.begin, node.end, node.begin_unit, node.end_unit)
    else:
        fields = ()
    return (kind, fields, tuple(shape(c) for c in (node.children or ())[:arity]))


def rtamt_tree(formula: str) -> Any:
    spec = rtamt.StlDiscreteTimeSpecification()
    for name in SIGNALS:
        spec.declare_var(name, "float")
    spec.spec = formula
    spec.parse()
    return spec.ast.specs[0]


# -- generated formulas: every operator, every spelling, with and without parentheses and spaces ---------------

atoms = st.sampled_from(["x", "y", "0", "1", "2.5", "-1", ".5", "1e2", "-0.25", "1_0"])
spaces = st.sampled_from(["", " ", "  "])


def joined(parts: list[str], gaps: list[str]) -> str:
    return "".join(p + g for p, g in zip(parts, gaps + [""] * len(parts), strict=False))


@st.composite
def intervals(draw: st.DrawFn) -> str:
    a, b = draw(st.sampled_from(["0", "1", "2", "0.5"])), draw(st.sampled_from(["1", "2", "3", "1.5"]))
    return f"[{a}{draw(st.sampled_from([':', ',']))}{b}]"


def formulas() -> st.SearchStrategy[str]:
    def extend(inner: st.SearchStrategy[str]) -> st.SearchStrategy[str]:
        paren = inner.map(lambda f: f"({f})")
        operand = st.one_of(paren, inner)
        binary = st.tuples(operand, st.sampled_from(
            ["+", "-", "*", "/", "<=", "<", ">=", ">", "==", "!==", "and", "&", "or", "|", "->", "implies",
             "<->", "iff", "xor", "until", "U", "since", "S", "unless"]), operand, spaces
        ).map(lambda t: f"{t[0]} {t[1]}{t[3] or ' '}{t[2]}")
        timed_binary = st.tuples(operand, st.sampled_from(["until", "since"]), intervals(), operand
                                 ).map(lambda t: f"{t[0]} {t[1]}{t[2]} {t[3]}")
        prefix = st.tuples(st.sampled_from(["not ", "!", "always", "G", "eventually", "F", "historically", "H",
                                            "once", "O", "prev ", "next ", "X "]),
                           st.one_of(st.just(""), intervals()), spaces, paren
                           ).map(lambda t: (t[0] if t[0].endswith(" ") or t[0] == "!" else t[0] + t[1]) + t[2] + t[3])
        call = st.tuples(st.sampled_from(["abs", "rise", "fall", "sqrt", "exp"]), inner).map(lambda t: f"{t[0]}({t[1]})")
        return st.one_of(binary, timed_binary, prefix, call)

    return st.recursive(atoms, extend, max_leaves=7)


@given(formulas())
@example("always[0:1](x <= 0 and y >= 1)")
@example("a - b + c >= 0".replace("a", "x").replace("b", "y").replace("c", "1"))  # RTAMT: x - (y + 1)
@example("not x + 1 <= 0")
@example("always[0:1] x <= 0 and y > 0")
@example("eventually[0,2] x>=0.5 or y < -1")
@example("x >= 0 -> y>=0 <-> x>=1")
@example("G[0:1] x>=0 & y<=0 | x > 1")
@example("x >= /* c */ 0 // and a comment")
@example("x /2>=0")
def test_the_tree_is_rtamts(formula: str) -> None:
    try:
        reference = rtamt_tree(formula)
    except Exception:  # noqa: BLE001 - RTAMT refuses it (ambiguities, types); ours may read it or refuse it
        try:
            stl_syntax.parse(formula)
        except StlError:
            pass
        return
    assert shape(stl_syntax.parse(formula)) == shape(reference)


@pytest.mark.parametrize("formula, where", [
    ("x >=", "the end"), ("(x >= 1", "the end"), ("x >= 1)", "')' at 6"), ("x # 1", "'#' at 2"),
    ("always[0 1](x > 0)", "'1' at 9"), ("x >= 0x1g", "0x1"),
])
def test_what_does_not_parse_is_refused_saying_where(formula: str, where: str) -> None:
    with pytest.raises(StlError) as err:
        stl_syntax.parse(formula)
    assert where in err.value.message, err.value.message


def test_a_name_or_a_reserved_word_is_not_a_bound_or_a_signal() -> None:
    with pytest.raises(StlError, match="is a name"):
        stl_syntax.parse("always[a:2](x >= 0)")
    with pytest.raises(StlError, match="reserved word"):
        stl_syntax.parse("true and x >= 0")


# -- without RTAMT: the monitors, and the CA's admission check -------------------------------------------------

def block_rtamt(mp: pytest.MonkeyPatch) -> None:
    """What a Python without RTAMT sees: `import rtamt` fails."""
    import builtins

    real_import = builtins.__import__

    def guarded(name: str, *args: Any, **kwargs: Any) -> Any:
        if name.split(".")[0] == "rtamt":
            raise ImportError("No module named 'rtamt' (simulated)")
        return real_import(name, *args, **kwargs)

    mp.setattr(builtins, "__import__", guarded)
    assert not monitor.rtamt_available()


@pytest.fixture
def no_rtamt(monkeypatch: pytest.MonkeyPatch) -> Iterator[None]:
    """The bridge's monitors and the CA's check on stl_syntax's trees, as on Python 3.13."""
    block_rtamt(monkeypatch)
    yield


FRAGMENT = ["always[0:2](x <= 1)", "eventually[1:3](always[0:2](x > 0))", "historically[0:5](x > 0) and once(y > 0)",
            "(x > 0) and eventually[0:2](y > 0)", "always((x - y >= -1) -> eventually[0:2](abs(y) < 2))",
            "once[1:3](x == 0) or not historically[0:2](y !== 1)", "always[0:1](always[3:6](always[3:6](x <= 0)))"]


@pytest.mark.parametrize("formula", FRAGMENT)
def test_without_rtamt_the_streaming_monitor_gives_the_same_values(formula: str, monkeypatch: pytest.MonkeyPatch
                                                                  ) -> None:
    xs = [math.sin(k / 3) * 2 for k in range(60)]
    ys = [math.cos(k / 5) for k in range(60)]

    def run() -> tuple[int, bool, list[float]]:
        m = compile_monitor(formula, SIGNALS, 1)
        assert m.engine == STREAMING
        return m.delay, m.invariant, [m.update(k * 10**9, (x, y)) for k, (x, y) in enumerate(zip(xs, ys, strict=True))]

    with_rtamt = run()
    with monkeypatch.context() as mp:
        block_rtamt(mp)
        without = run()
    assert without == with_rtamt


def test_without_rtamt_what_needs_its_interpreter_is_refused_saying_so(no_rtamt: None) -> None:
    with pytest.raises(StlError, match="RTAMT is not installed here"):
        compile_monitor("rise(x > 1)", SIGNALS, 1)
    with pytest.raises(StlError, match="uses z"):
        compile_monitor("always(z > 1)", SIGNALS, 1)
    with pytest.raises(StlError, match="without a unit"):
        compile_monitor("always[0:1s](x > 1)", SIGNALS, 1)


def test_without_rtamt_the_ca_still_checks_stl_properties(no_rtamt: None) -> None:
    signals = {"x": "/odom:twist.twist.linear.x"}
    check_stl("always[0:2](x <= 1)", signals, "properties.timing[0]")
    with pytest.raises(InvalidInput) as err:
        check_stl("always[0:2](v <= 1)", signals, "properties.timing[0]")
    assert err.value.field == "properties.timing[0].stl" and "'v'" in err.value.message
    with pytest.raises(InvalidInput) as err:
        check_stl("always[0:2](x <=", signals, "properties.timing[0]")
    assert err.value.field == "properties.timing[0].stl" and "does not parse" in err.value.message
