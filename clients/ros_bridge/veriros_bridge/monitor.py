"""Online STL robustness for `stl` timing properties, with RTAMT as the reference semantics.

RTAMT parses every formula (its syntax, discrete time, bounds in seconds). The *values* the bridge reports
are RTAMT's discrete-time robustness of the formula at each sample, the same numbers RTAMT's offline
`evaluate` gives on the whole trace. Online, a bounded-future operator needs samples that have not arrived
yet, so the value for sample j is known only at sample j + h, where h is the formula's horizon in samples:
`update` at sample k returns the robustness at sample k - `delay` (delay = h), and the first h calls refer to
no sample and are not evidence. At the end of a recording the last h samples therefore get no value.

Two evaluators:

* `StreamingMonitor` (the fast path). The formula is compiled into one Python function that keeps, per
  temporal operator, a monotonic deque over a sliding window (Lemire's streaming min/max: O(1) amortized per
  sample whatever the window), a running min/max for unbounded `historically`/`once`, and delay lines that
  align subformulas of different horizons. Fragment: predicates over signals and constants with `+`, `-`, `*`,
  `abs`; `not`, `and`, `or`, `->`; `always[a:b]`, `eventually[a:b]`, `historically[a:b]`, `once[a:b]`,
  `historically`, `once`. Every operation is the float expression RTAMT uses, windows pad with RTAMT's +/-inf
  and keep RTAMT's choice among equal values (the oldest), so its outputs are identical to RTAMT's offline
  values, delayed by h, and to RTAMT's online monitor wherever that one is aligned (below).
* `RtamtMonitor` (everything else: `since`, `until`, `rise`, `fall`, `prev`, `/`, `sqrt`, `exp`, `pow`, ...):
  RTAMT's own discrete-time online interpreter on RTAMT's pastified formula, O(window) per sample.
  RTAMT 0.4's pastifier misaligns formulas whose subformulas have different horizons (it delays a predicate
  twice, and drops a `historically` under a delay), pads a past operator over a future one with values for
  samples before the trace, and RTAMT keys operator state by subformula text, so a repeated temporal
  subformula shares one buffer. Such formulas are refused unless the streaming fragment covers them.

A top-level unbounded `always(psi)` (which RTAMT cannot pastify) is read as the mission invariant: the
monitor evaluates `psi` and the bridge reports psi's robustness at every sample; RTAMT's running value of
`always(psi)` is the least reported value so far. Unbounded future operators anywhere else (`eventually`,
`until`, a nested unbounded `always`) cannot be decided online and are refused (StlError).

Bounds are written in seconds without units (RTAMT's pastifier drops units, so `[0:500ms]` would silently
change meaning online; it is refused) and must be whole numbers of sampling periods.
"""

from __future__ import annotations

import math
from collections import deque
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass
from decimal import Decimal
from fractions import Fraction
from typing import Any, Protocol

from veriros_bridge import stl_syntax
from veriros_bridge.errors import StlError

STREAMING = "streaming"
RTAMT = "rtamt"
DEFAULT_TOLERANCE = 0.1  # RTAMT's default sampling tolerance, a fraction of the period

# Node kinds (RTAMT class names) that look back in time; RTAMT pads them before the trace starts.
_PAST = {"TimedOnce", "TimedHistorically", "Once", "Historically", "Since", "TimedSince", "Previous",
         "StrongPrevious", "Rise", "Fall"}


class OnlineMonitor(Protocol):
    """One property's online monitor: feed samples in order, get the (delayed) robustness back."""

    delay: int
    invariant: bool
    engine: str
    signals: tuple[str, ...]

    def update(self, ts_ns: int, values: Sequence[float]) -> float:
        """Add sample k (signal values in `signals` order); return the robustness at sample k - delay."""
        ...


def period_ns_of(period_s: Fraction | Decimal | str | int) -> int:
    """A sampling period in seconds as whole nanoseconds (RTAMT's finest unit); refuses anything else."""
    try:
        f = period_s if isinstance(period_s, Fraction) else Fraction(str(period_s))
    except (ValueError, ZeroDivisionError):
        raise StlError(f"sampling period {period_s!r} is not a number") from None
    ns = f * 1_000_000_000
    if ns <= 0 or ns.denominator != 1:
        raise StlError(f"sampling period {period_s} s must be positive and a whole number of nanoseconds")
    return int(ns)


def _why(exc: BaseException) -> str:
    text = str(exc).replace("RTAMT Exception: ", "").strip()
    return text or type(exc).__name__


def _nodes(node: Any) -> list[Any]:
    out, stack = [], [node]
    while stack:
        n = stack.pop()
        out.append(n)
        stack.extend(getattr(n, "children", ()) or ())
    return out


def _kind(node: Any) -> str:
    """A node's kind: RTAMT's AST class name, or the same name on a `stl_syntax.Node`."""
    return node.kind if isinstance(node, stl_syntax.Node) else type(node).__name__


def rtamt_available() -> bool:
    """Whether RTAMT imports here (RTAMT 0.4 does not install on Python 3.13)."""
    try:
        import rtamt  # noqa: F401  # deferred: the ANTLR runtime is slow to import
    except ImportError:
        return False
    return True


def _check_signals(signals: Sequence[str]) -> None:
    for name in signals:
        if not name.isidentifier():
            raise StlError(f"signal name {name!r} is not an identifier RTAMT can use")


def _check_tree(root: Any, signals: Sequence[str], formula: str) -> None:
    """Every name is a signal, and no bound carries a unit (whichever parser read the formula)."""
    unknown = sorted({n.var for n in _nodes(root) if _kind(n) == "Variable"} - set(signals))
    if unknown:
        raise StlError(f"formula {formula!r} uses {', '.join(unknown)}, which its signals do not name")
    for n in _nodes(root):
        if getattr(n, "begin_unit", "") or getattr(n, "end_unit", ""):
            raise StlError(f"formula {formula!r}: write time bounds in seconds without a unit "
                           f"(RTAMT's online pastifier drops units, as in {n.name})")


def _parsed(formula: str, signals: Sequence[str], period_ns: int) -> tuple[Any, Any]:
    """The formula's tree and its RTAMT specification; without RTAMT, `stl_syntax`'s tree and None."""
    if rtamt_available():
        spec = _parsed_spec(formula, signals, period_ns)
        return spec.ast.specs[0], spec
    _check_signals(signals)
    root = stl_syntax.parse(formula)
    _check_tree(root, signals, formula)
    return root, None


def _parsed_spec(formula: str, signals: Sequence[str], period_ns: int) -> Any:
    """An RTAMT discrete-time specification, parsed, with the signals declared as floats."""
    try:
        import rtamt
    except ImportError:
        raise StlError(f"stl property {formula!r}: this needs RTAMT, which is not installed here (RTAMT 0.4 "
                       "does not install on Python 3.13; run the bridge on Python 3.10-3.12 for it)") from None

    _check_signals(signals)
    spec = rtamt.StlDiscreteTimeSpecification()
    for name in signals:
        spec.declare_var(name, "float")
    spec.spec = formula
    spec.set_sampling_period(period_ns, "ns", DEFAULT_TOLERANCE)
    try:
        spec.parse()
    except KeyError as exc:  # RTAMT's way of saying: an undeclared variable
        raise StlError(f"formula {formula!r} uses {exc.args[0]}, which its signals do not name") from None
    except Exception as exc:  # noqa: BLE001 - RTAMT reports parse errors as bare Exceptions
        raise StlError(f"RTAMT cannot parse {formula!r}: {_why(exc)}") from None
    _check_tree(spec.ast.specs[0], signals, formula)
    return spec


def _steps(node: Any, bound: Any, period_ns: int, formula: str) -> int:
    steps = Fraction(str(bound)) * 1_000_000_000 / period_ns
    if steps.denominator != 1:
        raise StlError(f"formula {formula!r}: the bound {bound} s in {node.name} is not a whole number of "
                       f"sampling periods ({Fraction(period_ns, 1_000_000_000)} s)")
    return int(steps)


def _horizon(node: Any, period_ns: int, formula: str) -> int:
    """Samples of look-ahead a node needs (RTAMT's horizon, in steps); StlError for unbounded future."""
    kind = _kind(node)
    children = getattr(node, "children", ()) or ()
    below = max((_horizon(c, period_ns, formula) for c in children), default=0)
    if kind in ("TimedAlways", "TimedEventually", "TimedUntil"):
        return below + _steps(node, node.end, period_ns, formula)
    if kind in ("Always", "Eventually", "Until", "Next", "StrongNext"):
        raise StlError(f"formula {formula!r} cannot be monitored online: {node.name} looks unboundedly far "
                       "ahead (only bounded future operators, past operators and a top-level unbounded "
                       "always are supported)")
    return below


def _strip_invariant(root: Any, spec: Any) -> tuple[Any, bool]:
    """A top-level unbounded `always(psi)` replaced by `psi` (in RTAMT's specification too): (root, whether)."""
    if _kind(root) == "Always":
        root = root.children[0]
        if spec is not None:
            spec.ast.specs = [root]
        return root, True
    return root, False


@dataclass(frozen=True)
class Plan:
    """What compiling a formula decided: its delay, whether it is an invariant, and which evaluator runs it."""

    formula: str
    signals: tuple[str, ...]
    period_ns: int
    delay: int
    invariant: bool
    engine: str
    fallback_reason: str | None


class RtamtMonitor:
    """RTAMT's discrete-time online interpreter on RTAMT's pastified formula (O(window) per sample)."""

    engine = RTAMT

    def __init__(self, spec: Any, signals: Sequence[str], delay: int, invariant: bool) -> None:
        self._spec = spec
        self.signals = tuple(signals)
        self.delay = delay
        self.invariant = invariant

    def update(self, ts_ns: int, values: Sequence[float]) -> float:
        return float(self._spec.update(ts_ns, list(zip(self.signals, values, strict=True))))


class StreamingMonitor:
    """The formula compiled to one Python function: O(1) amortized per sample, RTAMT's exact values."""

    engine = STREAMING

    def __init__(self, step: Callable[..., float], signals: Sequence[str], delay: int, invariant: bool,
                 source: str) -> None:
        self._step = step
        self._k = 0
        self.signals = tuple(signals)
        self.delay = delay
        self.invariant = invariant
        self.source = source  # the generated code (for debugging)

    def update(self, ts_ns: int, values: Sequence[float]) -> float:
        k = self._k
        self._k = k + 1
        return self._step(k, *values)


class _Unsupported(Exception):
    """The formula uses an operator outside the streaming fragment; RTAMT's interpreter may run it instead."""


class _Codegen:
    """Compile an RTAMT AST (not pastified) into `make() -> step(k, v0, v1, ...)`.

    Each node yields a local holding its value and its horizon hz: at step k the local holds the node's
    robustness at sample k - hz (meaningful once k >= hz). Siblings of different horizons are aligned with
    delay lines; windows take in a child's value only once it refers to a real sample (index >= 0), so an
    empty window gives RTAMT's padding (+inf for min, -inf for max), as RTAMT's offline evaluation does.
    """

    def __init__(self, signals: Sequence[str], period_ns: int, formula: str) -> None:
        self.index = {name: i for i, name in enumerate(signals)}
        self.nsignals = len(signals)
        self.period_ns = period_ns
        self.formula = formula
        self.env: dict[str, Any] = {"deque": deque, "INF": math.inf, "NINF": -math.inf, "min": min, "max": max,
                                    "abs": abs}
        self.state: list[str] = []   # lines of make(), before step()
        self.cells: list[str] = []   # closure variables step() rebinds
        self.body: list[str] = []
        self.n = 0

    def fresh(self, prefix: str = "n") -> str:
        self.n += 1
        return f"{prefix}{self.n}"

    def emit(self, line: str, indent: int = 0) -> None:
        self.body.append("        " + "    " * indent + line)

    def visit(self, node: Any) -> tuple[str, int]:
        handler = getattr(self, "_" + _kind(node), None)
        if handler is None:
            raise _Unsupported(f"operator {_kind(node)} ({node.name})")
        out: tuple[str, int] = handler(node)
        return out

    def delayed(self, value: str, by: int) -> str:
        """`value` as it was `by` steps ago (a FIFO primed with `by` placeholders)."""
        if by == 0:
            return value
        line, out = self.fresh("dl"), self.fresh()
        self.state.append(f"{line} = deque([INF] * {by}); {line}_push = {line}.append; {line}_pop = {line}.popleft")
        self.emit(f"{line}_push({value})")
        self.emit(f"{out} = {line}_pop()")
        return out

    # -- leaves and pointwise operators (RTAMT's expressions, verbatim) -----------------------------------

    def _Variable(self, node: Any) -> tuple[str, int]:
        if node.field:
            raise _Unsupported(f"field access {node.name}")
        return f"v{self.index[node.var]}", 0

    def _Constant(self, node: Any) -> tuple[str, int]:
        name = self.fresh("c")
        self.env[name] = node.val
        return name, 0

    def _pair(self, node: Any) -> tuple[str, str, int]:
        (left, hl), (right, hr) = self.visit(node.children[0]), self.visit(node.children[1])
        hz = max(hl, hr)
        return self.delayed(left, hz - hl), self.delayed(right, hz - hr), hz

    def _binary(self, node: Any, template: str) -> tuple[str, int]:
        left, right, hz = self._pair(node)
        out = self.fresh()
        self.emit(f"{out} = " + template.format(l=left, r=right))
        return out, hz

    def _unary(self, node: Any, template: str) -> tuple[str, int]:
        child, hz = self.visit(node.children[0])
        out = self.fresh()
        self.emit(f"{out} = " + template.format(c=child))
        return out, hz

    def _Predicate(self, node: Any) -> tuple[str, int]:
        # RTAMT's StlComparisonOperator values (stl_syntax.COMPARISONS gives the same numbers)
        op = node.operator if isinstance(node.operator, int) else node.operator.value
        c = stl_syntax.COMPARISONS
        if op == c["=="]:
            return self._binary(node, "- abs({l} - {r})")
        if op == c["!=="]:
            return self._binary(node, "abs({l} - {r})")
        if op in (c["<="], c["<"]):
            return self._binary(node, "{r} - {l}")
        if op in (c[">="], c[">"]):
            return self._binary(node, "{l} - {r}")
        raise _Unsupported(f"comparison {op}")

    def _Conjunction(self, node: Any) -> tuple[str, int]:
        return self._binary(node, "min({l}, {r})")

    def _Disjunction(self, node: Any) -> tuple[str, int]:
        return self._binary(node, "max({l}, {r})")

    def _Implies(self, node: Any) -> tuple[str, int]:
        return self._binary(node, "max(-{l}, {r})")

    def _Addition(self, node: Any) -> tuple[str, int]:
        return self._binary(node, "{l} + {r}")

    def _Subtraction(self, node: Any) -> tuple[str, int]:
        return self._binary(node, "{l} - {r}")

    def _Multiplication(self, node: Any) -> tuple[str, int]:
        return self._binary(node, "{l} * {r}")

    def _Neg(self, node: Any) -> tuple[str, int]:
        return self._unary(node, "- {c}")

    def _Abs(self, node: Any) -> tuple[str, int]:
        return self._unary(node, "abs({c})")

    # -- temporal operators --------------------------------------------------------------------------------

    def _running(self, node: Any, fn: str, pad: str) -> tuple[str, int]:
        child, hz = self.visit(node.children[0])
        cell = self.fresh("s")
        self.state.append(f"{cell} = {pad}")
        self.cells.append(cell)
        if hz:
            self.emit(f"if k >= {hz}:")
            self.emit(f"{cell} = {fn}({child}, {cell})", 1)  # RTAMT: min(sample, prev_out)
        else:
            self.emit(f"{cell} = {fn}({child}, {cell})")
        return cell, hz

    def _Historically(self, node: Any) -> tuple[str, int]:
        return self._running(node, "min", "INF")

    def _Once(self, node: Any) -> tuple[str, int]:
        return self._running(node, "max", "NINF")

    def _window(self, node: Any, worse: str, pad: str, future: bool) -> tuple[str, int]:
        """Sliding min (`worse` '>') or max (`worse` '<') with a monotonic deque of (sample index, value).

        The deque pops only strictly worse values, so its front is the oldest of the window's best values:
        the same float RTAMT's `min(list)` / `max(list)` returns.
        """
        a = _steps(node, node.begin, self.period_ns, self.formula)
        b = _steps(node, node.end, self.period_ns, self.formula)
        child, hc = self.visit(node.children[0])
        out = self.fresh()
        tag = out[1:]
        mi, mv = f"mi{tag}", f"mv{tag}"
        self.state.append(f"{mi} = deque(); {mv} = deque(); {mi}_push = {mi}.append; {mv}_push = {mv}.append; "
                          f"{mi}_drop = {mi}.pop; {mv}_drop = {mv}.pop; {mi}_old = {mi}.popleft; "
                          f"{mv}_old = {mv}.popleft")
        ind = 0
        if hc:
            self.emit(f"if k >= {hc}:")
            ind = 1
        self.emit(f"i = k - {hc}" if hc else "i = k", ind)  # the sample the child's value refers to
        if future:
            # eventually/always[a:b] at sample j = i - b: samples j+a .. j+b, i.e. i-(b-a) .. i.
            lo, newest, value = f"i - {b - a}", "i", child
        else:
            # once/historically[a:b] at sample j = i: samples i-b .. i-a; the newest a values wait in a FIFO.
            lo, newest, value = f"i - {b}", f"i - {a}", child
            if a:
                fifo = f"ff{tag}"
                self.state.append(f"{fifo} = deque(); {fifo}_push = {fifo}.append; {fifo}_pop = {fifo}.popleft")
                self.emit(f"{fifo}_push({child})", ind)
                self.emit(f"if i >= {a}:", ind)
                ind += 1
                value = f"{fifo}_pop()"
        self.emit(f"x = {value}", ind)
        self.emit(f"while {mv} and {mv}[-1] {worse} x: {mv}_drop(); {mi}_drop()", ind)
        self.emit(f"{mi}_push({newest}); {mv}_push(x)", ind)
        self.emit(f"if {mi}[0] < {lo}: {mi}_old(); {mv}_old()", ind)
        self.emit(f"{out} = {mv}[0] if {mv} else {pad}", 1 if hc else 0)
        if hc:
            self.emit("else:")
            self.emit(f"{out} = {pad}", 1)
        return out, hc + (b if future else 0)

    def _TimedAlways(self, node: Any) -> tuple[str, int]:
        return self._window(node, ">", "INF", future=True)

    def _TimedEventually(self, node: Any) -> tuple[str, int]:
        return self._window(node, "<", "NINF", future=True)

    def _TimedHistorically(self, node: Any) -> tuple[str, int]:
        return self._window(node, ">", "INF", future=False)

    def _TimedOnce(self, node: Any) -> tuple[str, int]:
        return self._window(node, "<", "NINF", future=False)

    def build(self, root: Any) -> tuple[Callable[..., float], str, int]:
        result, hz = self.visit(root)
        params = ", ".join(["k", *[f"v{i}" for i in range(self.nsignals)]])
        lines = ["def make():"]
        lines += ["    " + s for s in self.state]
        lines.append(f"    def step({params}):")
        if self.cells:
            lines.append("        nonlocal " + ", ".join(self.cells))
        lines += self.body
        lines.append(f"        return {result}")
        lines.append("    return step")
        source = "\n".join(lines) + "\n"
        namespace = dict(self.env)
        exec(compile(source, "<veriros-stl>", "exec"), namespace)  # noqa: S102 - code we generated ourselves
        return namespace["make"](), source, hz


_TEMPORAL = _PAST | {"TimedAlways", "TimedEventually", "TimedUntil", "TimedPrecedes"}


def _rtamt_online_problem(root: Any, period_ns: int, formula: str) -> str | None:
    """Why RTAMT's online monitor would not give RTAMT's offline values for this formula, or None."""
    seen: set[str] = set()
    for n in _nodes(root):
        if _kind(n) in _TEMPORAL:
            if n.name in seen:
                return (f"it repeats the temporal subformula {n.name}, and RTAMT keys operator state by "
                        "subformula text, so both copies would share (and double-feed) one buffer")
            seen.add(n.name)
    return _rtamt_alignment_problem(root, period_ns, formula)


def _rtamt_alignment_problem(node: Any, period_ns: int, formula: str) -> str | None:
    """Where RTAMT 0.4's pastifier would misalign the formula, or None."""
    children = getattr(node, "children", ()) or ()
    horizons = [_horizon(c, period_ns, formula) for c in children]
    if len(set(horizons)) > 1:
        return f"its subformulas {', '.join(c.name for c in children)} have different horizons"
    if _kind(node) in _PAST and any(horizons):
        return f"the past operator in {node.name} ranges over a future one"
    for c in children:
        problem = _rtamt_alignment_problem(c, period_ns, formula)
        if problem:
            return problem
    return None


def compile_monitor(formula: str, signals: Sequence[str], period_s: Fraction | Decimal | str | int = 1,
                    *, engine: str = "auto") -> OnlineMonitor:
    """Compile `formula` over `signals` (one sample every `period_s` seconds) into an online monitor.

    engine: "auto" (streaming where the fragment covers the formula, else RTAMT), "streaming" (StlError
    outside the fragment) or "rtamt" (RTAMT's online interpreter; StlError where it would misalign).
    """
    if engine not in ("auto", STREAMING, RTAMT):
        raise StlError(f"unknown monitor engine {engine!r}")
    signals = tuple(signals)
    period_ns = period_ns_of(period_s)
    root, spec = _parsed(formula, signals, period_ns)
    root, invariant = _strip_invariant(root, spec)
    delay = _horizon(root, period_ns, formula)
    why_not = "engine 'rtamt' requested"
    if engine != RTAMT:
        try:
            step, source, hz = _Codegen(signals, period_ns, formula).build(root)
        except _Unsupported as exc:
            if engine == STREAMING:
                raise StlError(f"formula {formula!r} is outside the streaming fragment: {exc}") from None
            why_not = str(exc)
        else:
            assert hz == delay
            return StreamingMonitor(step, signals, delay, invariant, source)
    if spec is None:
        raise StlError(f"formula {formula!r} needs RTAMT's interpreter ({why_not}), and RTAMT is not installed "
                       "here (RTAMT 0.4 does not install on Python 3.13; the streaming fragment runs without it)")
    problem = _rtamt_online_problem(root, period_ns, formula)
    if problem:
        raise StlError(f"formula {formula!r} cannot be monitored online: it needs RTAMT's interpreter "
                       f"({why_not}), and RTAMT 0.4's online monitor would misreport it: {problem}")
    try:
        spec.pastify()
        spec.online_interpreter.set_ast(spec.ast)
    except Exception as exc:  # noqa: BLE001
        raise StlError(f"formula {formula!r} cannot be monitored online: {_why(exc)}") from None
    spec.set_ast_flag = True
    return RtamtMonitor(spec, signals, delay, invariant)


def plan_of(formula: str, signals: Sequence[str], period_s: Fraction | Decimal | str | int = 1) -> Plan:
    """How `compile_monitor` runs a formula (for logs and the docs)."""
    m = compile_monitor(formula, signals, period_s)
    reason = None
    if m.engine == RTAMT:
        try:
            compile_monitor(formula, signals, period_s, engine=STREAMING)
        except StlError as exc:
            reason = exc.message
    return Plan(formula, tuple(signals), period_ns_of(period_s), m.delay, m.invariant, m.engine, reason)


def rtamt_offline(formula: str, signals: Sequence[str], period_s: Fraction | Decimal | str | int,
                  times_ns: Sequence[int], columns: Mapping[str, Sequence[float]]) -> list[float]:
    """RTAMT's offline (whole-trace) robustness of `formula` at every sample: the cross-check for the monitors."""
    spec = _parsed_spec(formula, signals, period_ns_of(period_s))
    dataset: dict[str, Any] = {"time": list(times_ns)}
    for name in signals:
        dataset[name] = [float(v) for v in columns[name]]
    try:
        result = spec.evaluate(dataset)
    except Exception as exc:  # noqa: BLE001
        raise StlError(f"RTAMT cannot evaluate {formula!r} offline: {_why(exc)}") from None
    return [float(v) for _, v in result]
