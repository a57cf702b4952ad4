"""The request-number fast path of app/certificates/schemas.py accepts only what the full SPEC §1 check
accepts (app/numbers.py), and returns the same value."""

from __future__ import annotations

import random
from decimal import Decimal

import pytest

from app.certificates.schemas import _exact, _plainly_valid
from app.numbers import NumberError, to_decimal

EDGES = ["0", "-0", "0.000", "-0.0", "1", "1000", "1E+3", "1e-7", "0.0000001", "2.40", "999999999999",
         "999999999999.999999", "1000000000000", "-999999999999", "123456789012345678", "1234567890123456789",
         "1.23456789012345678", "0.000000000000000000000000000000000000001",
         "0.0000000000000000000000000000000000000001", "0.00000000000000000000000000000000000000001",
         "100000000000000000.0", "12345678901234567800", "0.1000000000000000000000", "NaN", "Infinity",
         "-Infinity", "1E+12", "9.99E+11", "00012.5000"]


def _full(d: Decimal) -> Decimal | None:
    try:
        return to_decimal(d)
    except NumberError:
        return None


@pytest.mark.parametrize("text", EDGES)
def test_fast_path_agrees_on_edges(text: str) -> None:
    d = Decimal(text)
    full = _full(d)
    if _plainly_valid(d):
        assert full is not None and full == d
    if full is None:
        with pytest.raises(ValueError):
            _exact(d)
    else:
        assert _exact(d) == full


def test_fast_path_agrees_on_random_numbers() -> None:
    rng = random.Random(5)
    shown = 0
    for _ in range(20000):
        digits = "".join(rng.choice("0123456789") for _ in range(rng.randint(1, 24)))
        d = Decimal(digits).scaleb(-rng.randint(0, 45)) * rng.choice([1, -1])
        full = _full(d)
        if _plainly_valid(d):
            shown += 1
            assert full is not None and full == d
        elif full is not None and "E" not in str(d):
            pytest.fail(f"{d} is valid and plain but took the slow path")
    assert shown > 1000


@pytest.mark.parametrize("value", [0, 7, -3, 10**12 - 1, -(10**12) + 1])
def test_small_ints(value: int) -> None:
    assert _exact(value) == Decimal(value)


@pytest.mark.parametrize("value", [10**12, True, "1", 1.5])
def test_others_take_the_full_check(value: object) -> None:
    if isinstance(value, float):
        assert _exact(value) == Decimal("1.5")
    else:
        with pytest.raises(ValueError):
            _exact(value)
