"""RTAMT's STL expression syntax, parsed without RTAMT: for Pythons RTAMT does not install on (3.13).

RTAMT 0.4 pins an ANTLR 4.7 runtime that imports `typing.io`, gone in Python 3.13, so there the bridge (and a CA
on 3.13) would have no way to read an `stl` property at all. This module reads the same expressions into a
tree of the same shape as RTAMT's AST (node kinds named as RTAMT's classes, the same fields: `var`, `field`,
`val`, `operator`, `begin`, `end`, `begin_unit`, `end_unit`, `children`), so the streaming compiler in
`monitor.py` runs on either tree and gives the same values.

The grammar is RTAMT 0.4.10's `expression` rule, with its precedences (ANTLR numbers them by alternative;
a higher number binds tighter):

    *  26    /  25    +  24    -  23    comparisons  22          (binary, left-associative)
    not 21   always 20   eventually 19   historically 18   once 17   prev 16   next 15      (prefix)
    until 12   unless 11   since 10   and 9   or 8   implies 7   iff 6   xor 5             (binary)

A prefix operator's operand is an expression of at least its own precedence, so `always[0:1] x <= 0 and y > 0`
is `(always[0:1](x <= 0)) and (y > 0)`, and — RTAMT's quirk, kept — `a - b + c` is `a - (b + c)`. Tokens
follow RTAMT's lexer: keywords and their one-letter forms (`G`, `F`, `H`, `O`, `U`, `W`, `S`, `X`, `Y`), `!`,
`&`, `|`, `->`, `<->`, `!==` for "not equal"; identifiers may hold `.` and `/` (so `x/2` is one name, as in
RTAMT); `//` and `/* */` comments. Where RTAMT's parser reports an ambiguity as an error (`x - -1`), this one
reads the unambiguous meaning; everything RTAMT accepts is read as RTAMT reads it (tests/bridge compares the
two trees on generated formulas).
"""

from __future__ import annotations

import re
from dataclasses import dataclass, field
from fractions import Fraction

from veriros_bridge.errors import StlError

# Comparison spellings, and RTAMT's `StlComparisonOperator` values for them (what `monitor` compares).
COMPARISONS = {"<": 0, "<=": 1, "==": 2, "!==": 3, ">": 4, ">=": 5}


@dataclass(eq=False)
class Node:
    """One node of a formula, shaped like RTAMT's AST node of the same `kind`."""

    kind: str
    children: list[Node] = field(default_factory=list)
    name: str = ""
    var: str = ""
    field: str = ""
    val: float = 0.0
    operator: int = -1
    begin: Fraction | None = None
    end: Fraction | None = None
    begin_unit: str = ""
    end_unit: str = ""


_KEYWORDS = {
    "not": "NOT", "or": "OR", "and": "AND", "iff": "IFF", "implies": "IMPLIES", "xor": "XOR", "rise": "RISE",
    "fall": "FALL", "always": "ALWAYS", "G": "ALWAYS", "eventually": "EVENTUALLY", "F": "EVENTUALLY",
    "until": "UNTIL", "U": "UNTIL", "unless": "UNLESS", "W": "UNLESS", "historically": "HISTORICALLY",
    "H": "HISTORICALLY", "once": "ONCE", "O": "ONCE", "since": "SINCE", "S": "SINCE", "next": "NEXT",
    "X": "NEXT", "prev": "PREV", "Y": "PREV", "abs": "ABS", "sqrt": "SQRT", "exp": "EXP", "pow": "POW",
    "s": "UNIT", "ms": "UNIT", "us": "UNIT", "ns": "UNIT", "ps": "UNIT",
}
_RESERVED = {"topic", "import", "input", "output", "internal", "const", "real", "float", "long", "complex", "int",
             "bool", "assertion", "specification", "from", "true", "TRUE", "false", "FALSE"}

_DIGITS = r"[0-9](?:[0-9_]*[0-9])?"
_TOKEN = re.compile(
    r"(?P<space>[ \t\r\n\f]+|//[^\r\n]*|/\*.*?\*/)"
    rf"|(?P<real>(?:{_DIGITS}\.(?:{_DIGITS})?(?:[eE][+-]?[0-9]+)?|\.{_DIGITS}(?:[eE][+-]?[0-9]+)?"
    rf"|{_DIGITS}[eE][+-]?[0-9]+))"
    r"|(?P<int>0[xX][0-9a-fA-F_]+|0[bB][01_]+|0|[1-9](?:[0-9_]*[0-9])?)"
    r"|(?P<word>[A-Za-z_$][A-Za-z_$0-9./]*)"
    r"|(?P<op><->|->|!==|==|>=|<=|[-+*/()\[\]:,<>!&|])",
    re.DOTALL)
_SYMBOLS = {"!": "NOT", "&": "AND", "|": "OR", "->": "IMPLIES", "<->": "IFF"}

# Binary operators: precedence and node kind (the timed kind where an interval may follow).
_BINARY: dict[str, tuple[int, str, str | None]] = {
    "*": (26, "Multiplication", None), "/": (25, "Division", None), "+": (24, "Addition", None),
    "-": (23, "Subtraction", None), "CMP": (22, "Predicate", None), "UNTIL": (12, "Until", "TimedUntil"),
    "UNLESS": (11, "Unless", "TimedUnless"), "SINCE": (10, "Since", "TimedSince"), "AND": (9, "Conjunction", None),
    "OR": (8, "Disjunction", None), "IMPLIES": (7, "Implies", None), "IFF": (6, "Iff", None),
    "XOR": (5, "Xor", None),
}
# Prefix operators: the precedence of their operand, node kind, timed kind.
_PREFIX: dict[str, tuple[int, str, str | None]] = {
    "NOT": (21, "Neg", None), "ALWAYS": (20, "Always", "TimedAlways"),
    "EVENTUALLY": (19, "Eventually", "TimedEventually"), "HISTORICALLY": (18, "Historically", "TimedHistorically"),
    "ONCE": (17, "Once", "TimedOnce"), "PREV": (16, "Previous", None), "NEXT": (15, "Next", None),
}
_CALLS = {"ABS": "Abs", "SQRT": "Sqrt", "EXP": "Exp", "RISE": "Rise", "FALL": "Fall"}
_SPELLING = {"Neg": "not", "Always": "always", "Eventually": "eventually", "Historically": "historically",
             "Once": "once", "Previous": "prev", "Next": "next", "Until": "until", "Unless": "unless",
             "Since": "since", "Conjunction": "and", "Disjunction": "or", "Implies": "->", "Iff": "<->",
             "Xor": "xor", "Multiplication": "*", "Division": "/", "Addition": "+", "Subtraction": "-"}


@dataclass(frozen=True)
class _Tok:
    kind: str   # "NUM", "ID", a keyword kind, "CMP", or the symbol itself
    text: str
    pos: int


def _tokens(formula: str) -> list[_Tok]:
    out: list[_Tok] = []
    pos = 0
    while pos < len(formula):
        m = _TOKEN.match(formula, pos)
        if m is None:
            raise StlError(f"formula {formula!r}: unexpected character {formula[pos]!r} at {pos}")
        text, kind = m.group(), m.lastgroup
        if kind == "word":
            if text in _RESERVED:
                raise StlError(f"formula {formula!r}: {text!r} at {pos} is a reserved word, not a signal")
            out.append(_Tok(_KEYWORDS.get(text, "ID"), text, pos))
        elif kind in ("real", "int"):
            out.append(_Tok("NUM", text, pos))
        elif kind == "op":
            out.append(_Tok("CMP" if text in COMPARISONS else _SYMBOLS.get(text, text), text, pos))
        pos = m.end()
    out.append(_Tok("END", "", len(formula)))
    return out


class _Parser:
    def __init__(self, formula: str) -> None:
        self.formula = formula
        self.toks = _tokens(formula)
        self.i = 0

    def peek(self) -> _Tok:
        return self.toks[self.i]

    def take(self, kind: str | None = None) -> _Tok:
        tok = self.toks[self.i]
        if kind is not None and tok.kind != kind:
            self.fail(tok, f"expected {kind!r}")
        self.i += 1
        return tok

    def fail(self, tok: _Tok, what: str) -> None:
        found = repr(tok.text) if tok.text else "the end"
        raise StlError(f"formula {self.formula!r} does not parse: {what}, found {found} at {tok.pos}")

    def parse(self) -> Node:
        root = self.expression(0)
        if self.peek().kind != "END":
            self.fail(self.peek(), "expected an operator or the end")
        return root

    def expression(self, min_prec: int) -> Node:
        left = self.primary()
        while True:
            tok = self.peek()
            op = _BINARY.get(tok.kind)
            if op is None or op[0] < min_prec:
                return left
            self.take()
            prec, kind, timed = op
            interval = self.interval() if timed is not None and self.peek().kind == "[" else None
            right = self.expression(prec + 1)
            if kind == "Predicate":
                left = Node("Predicate", [left, right], f"({left.name}){tok.text}({right.name})",
                            operator=COMPARISONS[tok.text])
            elif interval is not None:
                assert timed is not None
                left = _timed(timed, _SPELLING[kind], interval, [left, right])
            else:
                left = Node(kind, [left, right], f"({left.name}){_SPELLING[kind]}({right.name})")

    def primary(self) -> Node:
        tok = self.take()
        if tok.kind == "(":
            inner = self.expression(0)
            self.take(")")
            return inner
        if tok.kind in _CALLS:
            self.take("(")
            arg = self.expression(0)
            self.take(")")
            return Node(_CALLS[tok.kind], [arg], f"{tok.text}({arg.name})")
        if tok.kind == "POW":
            self.take("(")
            base = self.expression(0)
            self.take(",")
            exponent = self.expression(0)
            self.take(")")
            return Node("Pow", [base, exponent], f"pow({base.name},{exponent.name})")
        if tok.kind in _PREFIX:
            prec, kind, timed = _PREFIX[tok.kind]
            interval = self.interval() if timed is not None and self.peek().kind == "[" else None
            operand = self.expression(prec)
            if interval is not None:
                assert timed is not None
                return _timed(timed, _SPELLING[kind], interval, [operand])
            return Node(kind, [operand], f"{_SPELLING[kind]}({operand.name})")
        if tok.kind == "ID":
            if "." in tok.text or "/" in tok.text:
                # RTAMT reads `a.b` as field b of a (which a float signal does not have) and `a/b` as one name.
                var, _, rest = tok.text.partition(".")
                return Node("Variable", name=tok.text, var=var, field=rest)
            return Node("Variable", name=tok.text, var=tok.text)
        if tok.kind in ("NUM", "-"):
            self.i -= 1
            value = self.literal()
            try:
                val = float(value)
            except ValueError:
                raise StlError(f"formula {self.formula!r}: {value!r} is not a decimal number") from None
            return Node("Constant", name=str(val), val=val)
        self.fail(tok, "expected a signal, a number, '(' or an operator")
        raise AssertionError("unreachable")

    def literal(self) -> str:
        """RTAMT's `literal`: a number, or `-` before a literal."""
        sign = ""
        while self.peek().kind == "-":
            sign += self.take().text
        tok = self.peek()
        if tok.kind != "NUM":
            self.fail(tok, "expected a number")
        self.take()
        return sign + tok.text

    def interval(self) -> tuple[Fraction, str, Fraction, str]:
        self.take("[")
        begin, begin_unit = self.bound()
        if self.peek().kind not in (":", ","):
            self.fail(self.peek(), "expected ':' or ',' in the interval")
        self.take()
        end, end_unit = self.bound()
        self.take("]")
        return begin, begin_unit, end, end_unit

    def bound(self) -> tuple[Fraction, str]:
        tok = self.peek()
        if tok.kind == "ID":
            raise StlError(f"formula {self.formula!r}: the bound {tok.text!r} at {tok.pos} is a name; "
                           "write interval bounds as numbers")
        text = self.literal()
        try:
            value = Fraction(text.replace("_", ""))
        except (ValueError, ZeroDivisionError):
            raise StlError(f"formula {self.formula!r}: the bound {text!r} is not a decimal number") from None
        unit = self.take().text if self.peek().kind == "UNIT" else ""
        return value, unit


def _timed(kind: str, spelling: str, interval: tuple[Fraction, str, Fraction, str], children: list[Node]) -> Node:
    begin, begin_unit, end, end_unit = interval
    bounds = f"[{begin}{begin_unit},{end}{end_unit}]"
    if len(children) == 1:
        name = f"{spelling}{bounds}({children[0].name})"
    else:
        name = f"({children[0].name}){spelling}{bounds}({children[1].name})"
    return Node(kind, children, name, begin=begin, end=end, begin_unit=begin_unit, end_unit=end_unit)


def parse(formula: str) -> Node:
    """The formula's tree (StlError, saying where, when it does not parse)."""
    if not formula.strip():
        raise StlError("the formula is empty")
    return _Parser(formula).parse()


def variables(root: Node) -> set[str]:
    """The signal names a tree reads."""
    out, stack = set(), [root]
    while stack:
        n = stack.pop()
        if n.kind == "Variable":
            out.add(n.var)
        stack.extend(n.children)
    return out
