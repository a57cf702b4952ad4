"""The ledger: RFC 8785 entry bytes, the SHA-256 chain, exact bodies, and the append-only SQLite table."""

from __future__ import annotations

import hashlib
import json
import sqlite3
import threading
from datetime import datetime, timezone
from decimal import Decimal
from pathlib import Path
from typing import Any

import pytest
import rfc8785
from hypothesis import given, settings
from hypothesis import strategies as st
from sqlalchemy.engine import Engine

from app.cli import main as cli_main
from app.db import make_engine, upgrade
from app.errors import Conflict, InvalidInput
from app.ledger import evidence, facts, hashing, repository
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
from app.policy.rules import CertificatePolicy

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


# ---------------------------------------------------------------------------------------------------- evidence bodies


def _meta(kinds: dict[str, str], jobs: dict[str, frozenset[str]] | None = None) -> facts.CertMeta:
    when = datetime(2025, 1, 1, tzinfo=timezone.utc)
    payload = {"properties": {"timing": [{"id": k, "kind": v, "min_slack": D(1)} for k, v in kinds.items()
                                         if v != "probabilistic"],
                              "probabilistic": [{"id": k, "bound": D("0.05")} for k, v in kinds.items()
                                                if v == "probabilistic"]}, "policy": {}, "bindings": {}}
    return facts.CertMeta("cert_x", "r1", "sha256:" + "a" * 64, None, when, when,
                            CertificatePolicy.from_payload(payload), kinds, jobs or {})


META = _meta({"leg_deadlines": "deadlines", "speed": "stl", "perception": "probabilistic"},
             {"leg_deadlines": frozenset({"leg-1", "légs ✓"})})
decimals = st.decimals(min_value=D("-999999999999"), max_value=D("999999999999"), allow_nan=False,
                       allow_infinity=False, places=6)


@st.composite
def posted_tuples(draw: Any) -> dict[str, Any]:
    kind = draw(st.sampled_from(["leg_deadlines", "speed", "perception"]))
    tup: dict[str, Any] = {"seq": draw(st.integers(0, 2**53 - 1)), "t": abs(draw(decimals)), "property_id": kind,
                           "pta_hash": META.pta_hash}
    if kind == "perception":
        n = draw(st.integers(0, 10**6))
        tup["counters"] = {"failures": draw(st.integers(0, n)), "trials": n}
    else:
        tup["robustness"] = draw(decimals)
    if kind == "leg_deadlines":
        tup["job_id"] = draw(st.sampled_from(["leg-1", "légs ✓"]))
    if draw(st.booleans()):
        tup["config_sha256"] = draw(st.none() | st.text(min_size=1, max_size=64))
    if draw(st.booleans()):
        tup["diag"] = draw(st.dictionaries(st.text(max_size=5), st.integers() | st.text(max_size=5) | decimals,
                                           max_size=3))
    return tup


@settings(max_examples=300, deadline=None)
@given(tup=posted_tuples())
def test_prepared_body_is_the_canonical_json_of_the_exact_tuple(tup: dict[str, Any]) -> None:
    try:
        prepared = evidence.prepare_tuple(META, tup, "tuples[0]")
    except InvalidInput as exc:  # only the documented refusals: lone surrogates in strings
        assert "surrogate" in exc.message or "string" in exc.message
        return
    doc = dict(tup)
    doc["t"] = hashing.exact_text(D(tup["t"]))
    if "robustness" in doc:
        doc["robustness"] = hashing.exact_text(D(tup["robustness"]))
    if "diag" in doc:
        doc["diag"] = diag_value(doc["diag"])
    assert prepared.body_text == canonical_body(doc)
    assert prepared.robot_seq == tup["seq"]
    back = json.loads(evidence.evidence_line(prepared.body_text, 5, T))
    assert back["ledger_seq"] == 5 and back["received_at"] == T and back["seq"] == tup["seq"]


def _tuple(**kw: Any) -> dict[str, Any]:
    base: dict[str, Any] = {"seq": 1, "t": D("1.5"), "property_id": "leg_deadlines", "job_id": "leg-1",
                            "robustness": D("2.4"), "pta_hash": META.pta_hash}
    base.update(kw)
    return {k: v for k, v in base.items() if v is not ...}


@pytest.mark.parametrize("tup,field", [
    (_tuple(seq=-1), "seq"), (_tuple(seq=True), "seq"), (_tuple(seq=D("1.5")), "seq"), (_tuple(seq=...), "seq"),
    (_tuple(t="1.5"), "t"), (_tuple(t=D(-1)), "t"), (_tuple(t=D("1E12")), "t"), (_tuple(t=...), "t"),
    (_tuple(t=D("1.0000000000000000001")), "t"), (_tuple(robustness=...), "robustness"),
    (_tuple(robustness=None), "robustness"), (_tuple(job_id=...), "job_id"), (_tuple(job_id="leg-9"), "job_id"),
    (_tuple(property_id="nope"), "property_id"), (_tuple(property_id=...), "property_id"),
    (_tuple(counters={"failures": 0, "trials": 1}), "counters"), (_tuple(extra=1), "extra"),
    (_tuple(diag=[1]), "diag"), (_tuple(config_sha256=5), "config_sha256"), (_tuple(pta_hash=None), "pta_hash"),
    (_tuple(property_id="perception", robustness=..., job_id=..., counters={"failures": 2, "trials": 1}), "counters"),
    (_tuple(property_id="perception", robustness=..., job_id=..., counters={"failures": 0}), "counters"),
    (_tuple(property_id="perception", job_id=..., counters={"failures": 0, "trials": 1}), "robustness"),
])
def test_malformed_tuples_are_422_naming_the_field(tup: dict[str, Any], field: str) -> None:
    with pytest.raises(InvalidInput) as info:
        evidence.prepare_tuple(META, tup, "tuples[0]")
    assert info.value.field is not None and info.value.field.startswith(f"tuples[0].{field}")


def test_foreign_pta_hash_is_a_conflict() -> None:
    with pytest.raises(Conflict, match="PTA"):
        evidence.prepare_tuple(META, _tuple(pta_hash="sha256:" + "b" * 64), "tuples[0]")


def test_request_shape() -> None:
    with pytest.raises(InvalidInput, match="1 to 1000"):
        evidence.prepare_evidence(META, {"tuples": []})
    with pytest.raises(InvalidInput, match="1 to 1000"):
        evidence.prepare_evidence(META, {"tuples": [_tuple(seq=i) for i in range(1001)]})
    with pytest.raises(InvalidInput, match="unknown"):
        evidence.prepare_evidence(META, {"tuples": [_tuple()], "more": 1})
    with pytest.raises(InvalidInput, match="object"):
        evidence.prepare_evidence(META, [_tuple()])
    assert len(evidence.prepare_evidence(META, {"tuples": [_tuple(seq=i) for i in range(1000)]})) == 1000


# ---------------------------------------------------------------------------------------------------- SQLite


@pytest.fixture
def db(tmp_path: Path) -> tuple[str, Engine]:
    url = f"sqlite:///{tmp_path / 'veriros.db'}"
    upgrade(url)
    return url, make_engine(url)


def _append(engine: Engine, n: int, start: int = 0) -> None:
    with engine.connect() as conn, conn.begin():
        repository.append(conn, [("evidence", "c", canonical_body({"i": start + i})) for i in range(n)], T)


def test_append_only_triggers_exist_after_upgrade_head(db: tuple[str, Engine]) -> None:
    with db[1].connect() as conn:
        names = set(repository.triggers(conn))
    assert set(repository.APPEND_ONLY_TRIGGERS) <= names


def test_update_and_delete_are_refused(db: tuple[str, Engine], tmp_path: Path) -> None:
    _append(db[1], 3)
    raw = sqlite3.connect(tmp_path / "veriros.db")
    with pytest.raises(sqlite3.DatabaseError, match="append-only: UPDATE refused"):
        raw.execute("UPDATE ledger_entries SET body = '{}' WHERE seq = 2")
    with pytest.raises(sqlite3.DatabaseError, match="append-only: DELETE refused"):
        raw.execute("DELETE FROM ledger_entries WHERE seq = 3")
    raw.execute("INSERT INTO evidence_index VALUES ('c', 1, 1)")
    with pytest.raises(sqlite3.DatabaseError, match="evidence_index is append-only"):
        raw.execute("UPDATE evidence_index SET ledger_seq = 2")
    with pytest.raises(sqlite3.DatabaseError, match="evidence_index is append-only"):
        raw.execute("DELETE FROM evidence_index")
    raw.close()
    with db[1].connect() as conn:
        assert repository.verify(conn).to_dict() == {"ok": True, "entries": 3, "first_bad_seq": None}


def test_inserts_that_do_not_extend_the_head_are_refused(db: tuple[str, Engine], tmp_path: Path) -> None:
    _append(db[1], 2)
    with db[1].connect() as conn:
        h = repository.head(conn)
    raw = sqlite3.connect(tmp_path / "veriros.db")
    for seq, prev in [(2, "0" * 64), (4, h.hash), (3, "0" * 64)]:
        with pytest.raises(sqlite3.DatabaseError, match="extend the chain"):
            raw.execute("INSERT INTO ledger_entries VALUES (?, 'x', NULL, '{}', ?, ?, ?)", (seq, T, prev, "f" * 64))
    raw.close()


def test_a_row_edited_behind_the_databases_back_is_found(db: tuple[str, Engine], tmp_path: Path,
                                                         capsys: pytest.CaptureFixture[str]) -> None:
    _append(db[1], 5)
    data_dir = tmp_path
    assert cli_main(["ledger", "verify", "--data-dir", str(data_dir)]) == 0
    assert json.loads(capsys.readouterr().out) == {"ok": True, "entries": 5, "first_bad_seq": None}
    raw = sqlite3.connect(tmp_path / "veriros.db")
    raw.execute("DROP TRIGGER ledger_entries_no_update")
    raw.execute("""UPDATE ledger_entries SET body = '{"i":30}' WHERE seq = 3""")
    raw.commit()
    raw.close()
    assert cli_main(["ledger", "verify", "--data-dir", str(data_dir)]) == 1
    captured = capsys.readouterr()
    assert json.loads(captured.out) == {"ok": False, "entries": 5, "first_bad_seq": 3}
    assert "seq 3" in captured.err


def test_a_deleted_row_is_found(db: tuple[str, Engine], tmp_path: Path) -> None:
    _append(db[1], 5)
    raw = sqlite3.connect(tmp_path / "veriros.db")
    raw.execute("DROP TRIGGER ledger_entries_no_delete")
    raw.execute("DELETE FROM ledger_entries WHERE seq = 4")
    raw.commit()
    raw.close()
    with db[1].connect() as conn:
        assert repository.verify(conn).to_dict() == {"ok": False, "entries": 4, "first_bad_seq": 4}


def test_concurrent_appenders_never_fork_the_chain(db: tuple[str, Engine]) -> None:
    url = db[0]
    engines = [make_engine(url) for _ in range(4)]
    errors: list[BaseException] = []

    def run(i: int) -> None:
        try:
            for k in range(25):
                _append(engines[i], 3, start=1000 * i + 10 * k)
        except BaseException as exc:  # noqa: BLE001 - reported below
            errors.append(exc)

    threads = [threading.Thread(target=run, args=(i,)) for i in range(4)]
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    assert not errors
    with db[1].connect() as conn:
        assert repository.verify(conn).to_dict() == {"ok": True, "entries": 300, "first_bad_seq": None}
        assert repository.head(conn).seq == 300


def test_empty_ledger_head_and_range(db: tuple[str, Engine]) -> None:
    with db[1].connect() as conn:
        assert repository.head(conn).to_dict() == {"seq": 0, "hash": "0" * 64}
        assert repository.read_range(conn, 1, 10) == []
    _append(db[1], 7)
    with db[1].connect() as conn:
        assert [e.seq for e in repository.read_range(conn, 3, 2)] == [3, 4]
        assert [e.seq for e in repository.iter_entries(conn, 2, chunk=2)] == [2, 3, 4, 5, 6, 7]
