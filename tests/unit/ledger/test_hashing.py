"""Ledger hashing: RFC 8785 entry bytes, exact bodies, recorded-at times and the SHA-256 chain."""

from __future__ import annotations

import hashlib
from datetime import datetime, timezone
from decimal import Decimal
from typing import Any

import pytest
import rfc8785
from hypothesis import given, settings
from hypothesis import strategies as st

from app.ledger.hashing import (
    GENESIS_HASH,
    CanonicalError,
    LedgerEntry,
    canonical_body,
    diag_value,
    entry_bytes,
    format_recorded_at,
    ledger_value,
    parse_recorded_at,
    seal,
    verify_entries,
)

D = Decimal
T = "2025-12-13T12:00:00.000000Z"


# ---------------------------------------------------------------------------------------------------- hashing


def test_first_two_entry_hashes_by_hand() -> None:
    body = canonical_body({"t": "1.5", "seq": 7})
    assert body == '{"seq":7,"t":"1.5"}'
    e1 = seal(None, 1, "evidence", "cert_1", body, T)
    raw1 = b'{"body":{"seq":7,"t":"1.5"},"certificate_id":"cert_1","kind":"evidence",' \
           b'"recorded_at":"2025-12-13T12:00:00.000000Z","seq":1}'
    assert entry_bytes(1, "evidence", "cert_1", body, T) == raw1
    assert e1.hash == hashlib.sha256(bytes(32) + raw1).hexdigest()
    e2 = seal(e1.hash, 2, "status", None, "{}", T)
    raw2 = b'{"body":{},"certificate_id":null,"kind":"status","recorded_at":"2025-12-13T12:00:00.000000Z","seq":2}'
    assert e2.hash == hashlib.sha256(bytes.fromhex(e1.hash) + raw2).hexdigest()
    assert GENESIS_HASH == bytes(32)


def test_entry_bytes_are_rfc8785_of_the_entry() -> None:
    body = {"ü": ["a\u0001", True, None, -3], "a": {"z": 1, "é": "\u2028"}}
    text = canonical_body(body)
    got = entry_bytes(12, "evidence", "cért\n", text, T)
    assert got == rfc8785.dumps({"seq": 12, "kind": "evidence", "certificate_id": "cért\n", "body": body,
                                 "recorded_at": T})


json_values = st.recursive(
    st.none() | st.booleans() | st.integers(-(2**53) + 1, 2**53 - 1) | st.text()
    | st.floats(allow_nan=False, allow_infinity=False),
    lambda children: st.lists(children, max_size=4) | st.dictionaries(st.text(max_size=6), children, max_size=4),
    max_leaves=12)


@settings(max_examples=500, deadline=None)
@given(value=json_values)
def test_fast_canonical_body_equals_rfc8785(value: Any) -> None:
    try:
        expected = rfc8785.dumps(value).decode("utf-8")
    except rfc8785.CanonicalizationError:
        with pytest.raises(CanonicalError):
            canonical_body(value)
        return
    assert canonical_body(value) == expected


def test_canonical_body_refuses_what_it_cannot_hash_exactly() -> None:
    with pytest.raises(CanonicalError, match="Decimal"):
        canonical_body({"t": D("1.5")})
    with pytest.raises(CanonicalError, match="exact range"):
        canonical_body({"n": 2**53})
    with pytest.raises(CanonicalError, match="surrogate"):
        canonical_body({"s": "\ud800"})
    with pytest.raises(CanonicalError, match="unsupported"):
        canonical_body({"s": {1, 2}})


def test_ledger_value_writes_exact_numbers_as_canonical_text() -> None:
    doc = ledger_value({"t": D("12.50"), "r": D("123456789012.345678"), "tiny": D("1E-7"), "n": 3, "big": 2**60,
                        "nested": [D("-0"), {"x": D("2.4000")}]})
    assert doc == {"t": "12.5", "r": "123456789012.345678", "tiny": "0.0000001", "n": 3, "big": str(2**60),
                   "nested": ["0", {"x": "2.4"}]}
    with pytest.raises(CanonicalError, match="float"):
        ledger_value({"x": 0.1})


def test_diag_keeps_numbers_a_double_holds_exactly_and_writes_others_as_text() -> None:
    got = diag_value({"cpu": D("0.42"), "n": D("3"), "two": D("2.0"), "tiny": D("1E-7"),
                      "long": D("123456789012.345678"), "huge": 2**60, "nested": [D("1.5"), "x", None, True]})
    assert got == {"cpu": 0.42, "n": 3, "two": 2, "tiny": 1e-07, "long": "123456789012.345678",
                   "huge": str(2**60), "nested": [1.5, "x", None, True]}
    assert canonical_body(got) == rfc8785.dumps(got).decode()
    assert '"tiny":1e-7' in canonical_body(got)
    with pytest.raises(CanonicalError, match="out of range"):
        diag_value({"x": D("1E+400")})


def test_recorded_at_round_trip() -> None:
    when = datetime(2025, 12, 13, 12, 0, 0, 123456, tzinfo=timezone.utc)
    assert format_recorded_at(when) == "2025-12-13T12:00:00.123456Z"
    assert parse_recorded_at(format_recorded_at(when)) == when
    assert format_recorded_at(when.replace(tzinfo=None)) == "2025-12-13T12:00:00.123456Z"


def _chain(n: int) -> list[LedgerEntry]:
    out: list[LedgerEntry] = []
    prev = None
    for i in range(1, n + 1):
        e = seal(prev, i, "evidence", "c", canonical_body({"seq": i}), T)
        out.append(e)
        prev = e.hash
    return out


def test_verify_names_the_first_bad_seq() -> None:
    chain = _chain(6)
    assert verify_entries(chain).to_dict() == {"ok": True, "entries": 6, "first_bad_seq": None}
    edited = list(chain)
    edited[3] = LedgerEntry(4, "evidence", "c", '{"seq":40}', T, chain[3].hash)
    assert verify_entries(edited).first_bad_seq == 4
    deleted = chain[:2] + chain[3:]
    assert verify_entries(deleted).first_bad_seq == 3
    rehashed = list(chain)  # an edit with its own hash recomputed still breaks the next link
    rehashed[1] = seal(chain[0].hash, 2, "evidence", "c", '{"seq":99}', T)
    assert verify_entries(rehashed).first_bad_seq == 3
    assert verify_entries([]).ok
