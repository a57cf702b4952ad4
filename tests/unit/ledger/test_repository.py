"""The ledger table in SQLite: append-only triggers, chain extension, tamper detection, concurrent appenders."""

from __future__ import annotations

import json
import sqlite3
import threading
from collections.abc import Iterator
from decimal import Decimal
from pathlib import Path
from typing import Any

import pytest
from sqlalchemy.engine import Engine

from app.cli import main as cli_main
from app.db import insert_rows, make_engine, upgrade
from app.ledger import repository
from app.ledger.hashing import (
    canonical_body,
    seal,
)

D = Decimal
T = "2025-12-13T12:00:00.000000Z"


# ---------------------------------------------------------------------------------------------------- SQLite


@pytest.fixture
def db(tmp_path: Path, db_backend: str, request: pytest.FixtureRequest) -> Iterator[tuple[str, Engine]]:
    """A migrated database: SQLite at tmp_path/veriros.db (tests open the file directly), or the test's own
    PostgreSQL database for the second run of a `both_databases` test."""
    if db_backend == "postgresql":
        url = request.getfixturevalue("settings").database_url
    else:
        url = f"sqlite:///{tmp_path / 'veriros.db'}"
        upgrade(url)
    engine = make_engine(url)
    yield url, engine
    engine.dispose()


def _append(engine: Engine, n: int, start: int = 0) -> None:
    with engine.connect() as conn, conn.begin():
        repository.append(conn, [("evidence", "c", canonical_body({"i": start + i})) for i in range(n)], T)


_LEDGER_COLS = "ledger_entries (seq, kind, certificate_id, body, recorded_at, prev_hash, hash)"
_LEDGER_TYPES = ("bigint", "text", "text", "text", "text", "text", "text")
Row = tuple[int, str, None, str, str, str, str]


def _row(seq: int, prev: str) -> Row:
    """A ledger row at `seq` linked to `prev`, sealed as the project seals it (right or wrong for the head)."""
    return (seq, "evidence", None, "{}", T, prev, seal(prev, seq, "evidence", None, "{}", T).hash)


def _insert(engine: Engine, rows: list[Row]) -> None:
    """Rows straight into the ledger through the project's multi-row insert, in one write transaction."""
    with engine.connect() as conn, conn.begin():
        insert_rows(conn, _LEDGER_COLS, _LEDGER_TYPES, rows)


@pytest.mark.both_databases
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


@pytest.mark.both_databases
def test_the_insert_trigger_refuses_every_statement_that_does_not_extend_the_head(db: tuple[str, Engine]) -> None:
    """Through the project's own multi-row insert (one unnest statement on PostgreSQL, checked by a statement
    trigger; executemany on SQLite, checked row by row): a gap, a wrong prev_hash, a bad row in the middle of
    an otherwise good run, a second copy of a seq, a wrong genesis link are refused, and nothing of the
    refused statement is stored; a correct run is accepted."""
    from sqlalchemy import exc as sa_exc

    def refused(rows: list[Row]) -> None:
        with pytest.raises(sa_exc.DBAPIError, match="extend the chain|duplicate key|UNIQUE constraint"):
            _insert(db[1], rows)

    refused([_row(1, "f" * 64)])                                  # the first entry must link to genesis
    _append(db[1], 2)
    with db[1].connect() as conn:
        h = repository.head(conn)
    good3 = _row(3, h.hash)
    refused([_row(4, h.hash)])                                    # a gap
    refused([_row(3, "0" * 64)])                                  # not the head's hash
    refused([good3, _row(4, "e" * 64), _row(5, "e" * 64)])         # one bad link inside a run
    refused([good3, _row(5, good3[6])])                           # a gap inside a run
    refused([_row(2, "0" * 64)])                                  # a seq stored twice
    with db[1].connect() as conn:
        assert repository.head(conn) == h
    _insert(db[1], [good3, _row(4, good3[6])])
    with db[1].connect() as conn:
        assert repository.verify(conn).to_dict() == {"ok": True, "entries": 4, "first_bad_seq": None}


@pytest.mark.both_databases
def test_the_chain_guard_holds_on_a_ledger_with_entries_across_a_downgrade_and_upgrade(
        db: tuple[str, Engine]) -> None:
    """Migration 0007 swaps PostgreSQL's row trigger for a statement check (and back on downgrade); at no
    revision does a ledger with entries take a non-extending insert, and at each it takes a good one."""
    from alembic import command
    from sqlalchemy import exc as sa_exc

    from app.db import alembic_config, current_revision, head_revision

    url, engine = db
    _append(engine, 2)
    for revision in ("0006", "head"):
        engine.dispose()
        if revision == "head":
            upgrade(url)
        else:
            command.downgrade(alembic_config(url), revision)
        with engine.connect() as conn:
            h = repository.head(conn)
        with pytest.raises(sa_exc.DBAPIError, match="extend the chain"):
            _insert(engine, [_row(h.seq + 2, h.hash)])  # a gap
        _insert(engine, [_row(h.seq + 1, h.hash)])
    assert current_revision(url) == head_revision()
    with engine.connect() as conn:
        assert repository.verify(conn).to_dict() == {"ok": True, "entries": 4, "first_bad_seq": None}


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
    assert cli_main(["ledger", "verify", "--data-dir", str(data_dir)]) == 4  # exit 4: verification failed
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


@pytest.mark.both_databases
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
    for e in engines:
        e.dispose()
    assert not errors
    with db[1].connect() as conn:
        assert repository.verify(conn).to_dict() == {"ok": True, "entries": 300, "first_bad_seq": None}
        assert repository.head(conn).seq == 300


@pytest.mark.both_databases
def test_empty_ledger_head_and_range(db: tuple[str, Engine]) -> None:
    with db[1].connect() as conn:
        assert repository.head(conn).to_dict() == {"seq": 0, "hash": "0" * 64}
        assert repository.read_range(conn, 1, 10) == []
    _append(db[1], 7)
    with db[1].connect() as conn:
        assert [e.seq for e in repository.read_range(conn, 3, 2)] == [3, 4]
        assert [e.seq for e in repository.iter_entries(conn, 2, chunk=2)] == [2, 3, 4, 5, 6, 7]


@pytest.mark.both_databases
def test_a_write_refused_inside_the_batched_append_fails_the_append_with_the_usual_error(
        db: tuple[str, Engine]) -> None:
    """The append's writes go out as one batch on PostgreSQL; one refused write (here a second copy of an
    evidence index row) still surfaces as SQLAlchemy's IntegrityError, as a statement run alone does, and the
    transaction stores nothing."""
    from sqlalchemy import exc as sa_exc

    def index_twice(entries: list[Any]) -> None:
        repository.insert_evidence_index(conn, [("c", 1, entries[0].seq), ("c", 1, entries[1].seq)])

    with pytest.raises(sa_exc.IntegrityError):
        with db[1].connect() as conn, conn.begin():
            repository.append(conn, [("evidence", "c", canonical_body({"i": i})) for i in range(2)], T,
                              then=index_twice)
    with db[1].connect() as conn:
        assert repository.head(conn).seq == 0
    _append(db[1], 3)  # the connection went back to the pool usable
    with db[1].connect() as conn:
        assert repository.verify(conn).to_dict() == {"ok": True, "entries": 3, "first_bad_seq": None}


@pytest.mark.both_databases
def test_a_connection_lost_inside_the_batched_append_is_storage_unavailable_and_the_pool_recovers(
        db: tuple[str, Engine], db_backend: str) -> None:
    """The server ends the writer's session while its batched writes are in flight (a restart, a failover):
    the append fails with what a lost connection means elsewhere (503, `storage_unavailable`), nothing is
    stored, and the next transaction gets a working connection."""
    if db_backend != "postgresql":
        pytest.skip("a pipelined batch exists only on PostgreSQL")
    import psycopg

    from app.db import storage_unavailable

    def killed(entries: list[Any]) -> None:
        with psycopg.connect(db[0].replace("postgresql+psycopg://", "postgresql://", 1), autocommit=True) as admin:
            admin.execute("SELECT pg_terminate_backend(%s)", (pid,))

    with pytest.raises(Exception) as failure:
        with db[1].connect() as conn, conn.begin():
            pid = conn.exec_driver_sql("SELECT pg_backend_pid()").scalar_one()
            repository.append(conn, [("evidence", "c", canonical_body({"i": 1}))], T, then=killed)
    assert storage_unavailable(failure.value) is not None, repr(failure.value)
    _append(db[1], 2)
    with db[1].connect() as conn:
        assert repository.verify(conn).to_dict() == {"ok": True, "entries": 2, "first_bad_seq": None}
