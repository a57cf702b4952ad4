"""Certificate listing: one SQL query per page (status joined, LIMIT, filters and expiry in SQL)."""

from __future__ import annotations

from collections.abc import Iterator
from pathlib import Path
from typing import Any

import pytest
from sqlalchemy import event

from app.certificates.schemas import AdmissionRequest
from app.certificates.service import Lifecycle
from app.certs.keys import KeyStore
from app.clock import ManualClock
from app.config import Settings
from app.db import make_engine, upgrade
from app.ledger.core import Ledger


class World:
    def __init__(self, path: Path) -> None:
        url = f"sqlite:///{path / 'veriros.db'}"
        upgrade(url)
        self.engine, self.read = make_engine(url), make_engine(url, begin="DEFERRED")
        ks = KeyStore(path)
        ks.ensure()
        self.clock = ManualClock()
        self.lifecycle = Lifecycle(self.engine, self.read, ks, Ledger(self.engine, self.read, clock=self.clock),
                                   Settings(data_dir=path), clock=self.clock)
        self.statements: list[str] = []
        self.params: list[Any] = []
        event.listen(self.read, "before_cursor_execute", self._seen)

    def _seen(self, _conn: Any, _cur: Any, statement: str, parameters: Any, *_rest: Any) -> None:
        self.statements.append(statement)
        self.params.append(parameters)

    def admit(self, robot: str, validity_s: int = 3600) -> str:
        out = self.lifecycle.admit(AdmissionRequest.model_validate(
            {"robot_id": robot, "validity_s": validity_s,
             "jobs": [{"id": "leg-1", "release": 0, "wcet": 1, "deadline": 10}]}))
        assert out.certificate_id is not None
        self.clock.advance(0.001)          # issue order is by issued_at
        return out.certificate_id

    def page(self, **kw: Any) -> tuple[list[tuple[str, str]], str | None]:
        self.statements.clear()
        self.params.clear()
        rows, nxt = self.lifecycle.list(**kw)
        return [(r.id, st) for r, st in rows], nxt


@pytest.fixture
def world(tmp_path: Path) -> Iterator[World]:
    w = World(tmp_path)
    yield w
    w.lifecycle.ledger.stop()
    w.engine.dispose()
    w.read.dispose()


def _selects(w: World) -> list[str]:
    return [s for s in w.statements if s.lstrip().upper().startswith("SELECT")]


def test_a_page_is_one_query_with_limit_and_the_status_join(world: World) -> None:
    ids = [world.admit(f"r{i % 2}") for i in range(5)]
    rows, nxt = world.page(limit=2)
    assert rows == [(ids[0], "valid"), (ids[1], "valid")] and nxt == ids[1]
    [sql] = _selects(world)
    assert "LIMIT" in sql.upper() and "certificate_status" in sql
    rows, nxt = world.page(limit=2, cursor=nxt)
    assert [r for r, _ in rows] == ids[2:4] and nxt == ids[3]
    rows, nxt = world.page(limit=2, cursor=nxt)
    assert [r for r, _ in rows] == ids[4:] and nxt is None


def test_filters_run_in_sql_and_keep_the_page_full(world: World) -> None:
    ids = [world.admit("r1" if i < 3 else "r2") for i in range(6)]
    assert world.lifecycle.revoke(ids[0]) and world.lifecycle.revoke(ids[4])
    rows, _ = world.page(status="revoked", limit=10)
    assert rows == [(ids[0], "revoked"), (ids[4], "revoked")]
    assert len(_selects(world)) == 1
    rows, nxt = world.page(robot_id="r2", status="valid", limit=1)
    assert rows == [(ids[3], "valid")] and nxt == ids[3]
    rows, nxt = world.page(robot_id="r2", status="valid", limit=1, cursor=nxt)
    assert rows == [(ids[5], "valid")] and nxt is None


def test_expiry_is_applied_in_the_query_but_never_hides_a_revocation(world: World) -> None:
    short = world.admit("r1", validity_s=10)
    long = world.admit("r1", validity_s=3600)
    revoked_short = world.admit("r1", validity_s=10)
    world.lifecycle.revoke(revoked_short)
    world.clock.advance(11)
    rows, _ = world.page()
    assert rows == [(short, "expired"), (long, "valid"), (revoked_short, "revoked")]
    assert world.page(status="expired")[0] == [(short, "expired")]
    assert world.page(status="valid")[0] == [(long, "valid")]


def test_the_page_query_uses_the_indexes(world: World) -> None:
    world.admit("r1")
    world.page(robot_id="r1", limit=5)
    [(sql, params)] = [(s, p) for s, p in zip(world.statements, world.params) if s.lstrip().startswith("SELECT")]
    with world.read.connect() as conn:
        plan = " ".join(str(row) for row in conn.exec_driver_sql("EXPLAIN QUERY PLAN " + sql, params))
    assert "ix_certificates_robot_id" in plan          # the filter
    assert "certificate_status USING INDEX" in plan     # the status join by primary key, not a scan


def test_an_unknown_cursor_is_refused_by_name(world: World) -> None:
    from app.errors import InvalidInput

    with pytest.raises(InvalidInput) as info:
        world.page(cursor="cert_nope")
    assert info.value.field == "cursor"
