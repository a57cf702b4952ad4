"""Exact decimals at the boundary (SPEC §1): parse, validate, render, and scale to integers.

JSON numbers are parsed as `Decimal` (never binary floats). The gate computes on integers after
scaling every value of a job set by one power of ten, so all its arithmetic is exact.
"""

from __future__ import annotations

from decimal import Context, Decimal, InvalidOperation
from typing import Any

# normalize() under the default context rounds to 28 digits; this one is wide enough for any value we make.
EXACT = Context(prec=100000)

MAX_SIGNIFICANT_DIGITS = 18
MAX_MAGNITUDE = Decimal(10) ** 12
# Not in SPEC §1: without a bound a value like 1e-5000 (one significant digit) makes every scaled integer of
# its job set thousands of digits long (memory and time grow with it). 40 places is far below any clock.
MAX_DECIMAL_PLACES = 40
_INT_LIMIT = 10**12


class NumberError(ValueError):
    """A value is not a finite decimal within SPEC §1's limits."""


def as_decimal(value: Any) -> Decimal:
    """A Decimal from a parsed number or decimal text, exactly (floats through their shortest repr), unchecked.

    Booleans and None are refused: in JSON and YAML they are not numbers even where Python says so.
    """
    if isinstance(value, bool) or value is None:
        raise NumberError(f"must be a number, not {value!r}")
    if isinstance(value, Decimal):
        return value
    if isinstance(value, int):
        return Decimal(value)
    if isinstance(value, float):
        return Decimal(repr(value))
    if isinstance(value, str):
        try:
            return Decimal(value.strip())
        except InvalidOperation:
            raise NumberError(f"{value!r} is not a number") from None
    raise NumberError(f"must be a number, not {type(value).__name__}")


def check_range(d: Decimal) -> Decimal:
    """`d` if finite and below 10^12 in magnitude (the limits every number we read or sign keeps)."""
    if not d.is_finite():
        raise NumberError("must be finite")
    if abs(d) >= MAX_MAGNITUDE:
        raise NumberError("must be below 10^12 in magnitude")
    return d


def check_input(d: Decimal) -> Decimal:
    """`d` if it is a request number (SPEC §1): in range, at most 18 significant digits and 40 decimal places."""
    check_range(d)
    digits = d.normalize(EXACT).as_tuple().digits if d != 0 else (0,)
    if len(digits) > MAX_SIGNIFICANT_DIGITS:
        raise NumberError(f"has more than {MAX_SIGNIFICANT_DIGITS} significant digits")
    if decimals_of(d) > MAX_DECIMAL_PLACES:
        raise NumberError(f"has more than {MAX_DECIMAL_PLACES} decimal places")
    return d


def to_decimal(value: Any) -> Decimal:
    """A checked request number (SPEC §1) from anything `as_decimal` takes."""
    return check_input(as_decimal(value))


def json_number(value: Any, *, request: bool = True) -> Decimal:
    """A parsed JSON number (int or Decimal; never bool, text or float), checked.

    `request=True` applies every SPEC §1 input limit (request bodies, evidence); `request=False` only the range,
    for numbers the CA derived and signed itself (a verifier re-checks those exactly, whatever their length).
    """
    if type(value) is int:
        if -_INT_LIMIT < value < _INT_LIMIT:
            return Decimal(value)
        raise NumberError("must be below 10^12 in magnitude")
    if type(value) is not Decimal:
        raise NumberError(f"must be a JSON number, not {type(value).__name__}")
    return check_input(value) if request else check_range(value)


def json_number_text(value: Any) -> tuple[Decimal | int, str]:
    """A request JSON number and its canonical text (SPEC §1), with a fast path for small integers."""
    if type(value) is int and -_INT_LIMIT < value < _INT_LIMIT:
        return value, str(value)
    d = json_number(value)
    return d, canonical_text(d)


def canonical_text(d: Decimal) -> str:
    """Plain notation, no exponent, no trailing zeros or point, -0 as 0 (SPEC §1): `2.4`, `3`, `0.0000001`."""
    if d == 0:
        return "0"
    n = d.normalize(EXACT)
    sign, digits, exp = n.as_tuple()
    assert isinstance(exp, int)
    s = "".join(map(str, digits))
    if exp >= 0:
        body = s + "0" * exp
    else:
        k = -exp
        if len(s) > k:
            body = s[:-k] + "." + s[-k:]
        else:
            body = "0." + "0" * (k - len(s)) + s
    return ("-" if sign else "") + body


def decimals_of(d: Decimal) -> int:
    """Number of digits after the point in the shortest exact form (0 for integers)."""
    if d == 0:
        return 0
    exp = d.normalize(EXACT).as_tuple().exponent
    assert isinstance(exp, int)
    return max(0, -exp)


def scaled_text(v: int, places: int) -> str:
    """Canonical decimal text of `v / 10**places` straight from the integer (the hot path of big responses)."""
    if places == 0:
        return str(v)
    q, rem = divmod(-v if v < 0 else v, 10**places)
    sign = "-" if v < 0 else ""
    if rem == 0:
        return f"{sign}{q}"
    return f"{sign}{q}.{rem:0{places}d}".rstrip("0")


def to_scaled(d: Decimal, places: int) -> int:
    """`d * 10**places` as an exact int (no Decimal context rounding); `places >= decimals_of(d)`."""
    sign, digits, exp = d.as_tuple()
    assert isinstance(exp, int)
    mant = int("".join(map(str, digits))) if digits else 0
    shift = exp + places
    if shift >= 0:
        v = mant * 10**shift
    else:
        q, rem = divmod(mant, 10**-shift)
        if rem:
            raise ValueError(f"{d} needs more than {places} decimal places")
        v = q
    return int(-v if sign else v)


def from_scaled(v: int, places: int) -> Decimal:
    """`v / 10**places` as an exact, normalized Decimal."""
    if v == 0:
        return Decimal(0)
    sign = 1 if v < 0 else 0
    return Decimal((sign, tuple(int(ch) for ch in str(abs(v))), -places)).normalize(EXACT)
