"""The dashboard's own queries: status history uses its partial index; pages count and order correctly."""

from __future__ import annotations

from pathlib import Path

import pytest

from app.db import make_engine, upgrade
from app.ui import queries


def test_history_query_uses_the_partial_index(tmp_path: Path) -> None:
    url = f"sqlite:///{tmp_path / 'v.db'}"
    upgrade(url)
    engine = make_engine(url, begin="DEFERRED")
    try:
        with engine.connect() as conn:
            plan = conn.exec_driver_sql("EXPLAIN QUERY PLAN " + queries.HISTORY_QUERY, ("cert_x",)).fetchall()
            assert "ix_ledger_entries_certificate_history" in " ".join(str(r) for r in plan)
            assert queries.history(conn, "cert_x") == []
    finally:
        engine.dispose()


def test_pretty_json_keeps_exact_decimals() -> None:
    from decimal import Decimal

    from app import jsonio

    text = queries.pretty_json({"jobs": [{"id": "a", "release": Decimal("0.10"), "wcet": Decimal("1E-7"),
                                          "deadline": 3}], "x": None, "n": "é"})
    assert jsonio.loads(text) == {"jobs": [{"id": "a", "release": Decimal("0.1"), "wcet": Decimal("0.0000001"),
                                            "deadline": 3}], "x": None, "n": "é"}
    assert "1E-7" not in text and "0.0000001" in text


@pytest.mark.both_databases
def test_page_applies_expiry_with_an_injected_clock(client, auth, cases) -> None:  # type: ignore[no-untyped-def]
    from datetime import datetime, timedelta, timezone

    from sqlmodel import Session

    r = client.post("/v1/admissions", json={**cases["A"]["request"], "validity_s": 60}, headers=auth("fleet"))
    assert r.status_code == 201
    cid = r.json()["certificate"]["id"]
    later = datetime.now(timezone.utc) + timedelta(seconds=120)
    with Session(client.app.state.read_engine) as s:
        conn = s.connection()
        now_page = queries.certificate_page(conn, robot_id=None, mission_id=None, status="valid", page=1, per_page=5)
        assert [row.id for row in now_page.rows] == [cid] and now_page.total == 1
        expired = queries.certificate_page(conn, robot_id=None, mission_id=None, status="expired", page=1,
                                           per_page=5, now=later)
        assert [(row.id, row.status, row.reason) for row in expired.rows] == [(cid, "expired", "expired")]
        from app.certificates import repository
        from app.ledger.hashing import format_recorded_at

        expires_at = repository.get(s, cid).expires_at.replace(tzinfo=timezone.utc)
        assert expired.rows[0].since == format_recorded_at(expires_at)  # an expired status began at expiry
        assert queries.certificate_page(conn, robot_id=None, mission_id=None, status="valid", page=1, per_page=5,
                                        now=later).total == 0
        assert queries.statuses(conn, [cid, "cert_unknown"], now=later) == {
            cid: {"status": "expired", "reason": "expired", "property_id": None, "since": expired.rows[0].since}}


def test_certificate_pages_walk_the_issue_order_index(tmp_path: Path) -> None:
    url = f"sqlite:///{tmp_path / 'v.db'}"
    upgrade(url)
    engine = make_engine(url, begin="DEFERRED")
    try:
        with engine.connect() as conn:
            plan = conn.exec_driver_sql(
                "EXPLAIN QUERY PLAN SELECT c.id FROM certificates c LEFT JOIN certificate_status s "
                "ON s.certificate_id = c.id ORDER BY c.issued_at DESC, c.id DESC LIMIT 50").fetchall()
            text = " ".join(str(r) for r in plan)
            assert "ix_certificates_issued_at" in text and "TEMP B-TREE" not in text
    finally:
        engine.dispose()


def test_transparency_view_reads_what_the_log_reports() -> None:
    import base64
    from dataclasses import dataclass
    from datetime import datetime, timezone
    from typing import Any

    @dataclass
    class Check:
        detail: dict[str, Any]

    class FakeLog:
        verifier_key = "origin+01020304+AQ=="

        def checkpoint_check(self) -> Check:
            return Check({"tree_size": 9, "checkpoint_size": 7, "problem": None})

        def witness_check(self) -> Check:
            return Check({"witnesses": [{"name": "w1", "url": "http://127.0.0.1:1", "size": 7,
                                         "cosignature_age_s": 1.5, "refusals": 0, "errors": 0,
                                         "last_problem": None}]})

    @dataclass
    class Stored:
        size: int
        note: str
        created_ms: int

    sig = base64.b64encode(b"\x01\x02\x03\x04" + b"s" * 64).decode()
    cosig = base64.b64encode(b"\x0a\x0b\x0c\x0d" + (1_800_000_000).to_bytes(8, "big") + b"c" * 64).decode()
    note = f"origin\n7\nroot=\n\n\u2014 origin {sig}\n\u2014 w1 {cosig}\n"
    now = datetime.fromtimestamp(1_800_000_010, timezone.utc)
    view = queries.transparency_view(None, FakeLog(), now,  # type: ignore[arg-type]
                                     latest=lambda _c: Stored(7, note, 1_800_000_004_000))
    assert view is not None and view.checkpoint is not None
    assert (view.checkpoint.size, view.tree_size, view.age_s) == (7, 9, 6.0)
    assert [s.age_s(now) for s in view.checkpoint.cosignatures] == [10]
    assert view.witnesses[0]["name"] == "w1" and view.verifier_key == FakeLog.verifier_key
    assert queries.transparency_view(None, None, now) is None  # type: ignore[arg-type]
    assert queries.published_size(None, None) is None  # type: ignore[arg-type]
