"""Exact decimals (SPEC §1), the few the bridge needs: canonical text and integers scaled by 10^places.

A documented copy of the server's `app/numbers.py` (`EXACT`, `canonical_text`, `scaled_text`): the bridge is
its own distribution and must not import the server. tests/bridge/test_shared_copies.py checks that both
give the same text for the same values, so the copies cannot drift apart unnoticed.
"""

from __future__ import annotations

from decimal import Context, Decimal

# normalize() under the default context rounds to 28 digits; this one is wide enough for any value we make.
EXACT = Context(prec=100000)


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
        body = s[:-k] + "." + s[-k:] if len(s) > k else "0." + "0" * (k - len(s)) + s
    return ("-" if sign else "") + body


def scaled_text(v: int, places: int) -> str:
    """Canonical decimal text of `v / 10**places`, straight from the integer (no Decimal on the hot path)."""
    if places == 0:
        return str(v)
    q, rem = divmod(-v if v < 0 else v, 10**places)
    sign = "-" if v < 0 else ""
    if rem == 0:
        return f"{sign}{q}"
    return f"{sign}{q}.{rem:0{places}d}".rstrip("0")
