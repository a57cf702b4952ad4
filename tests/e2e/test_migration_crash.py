"""SIGKILL during the first migration, after every single SQL statement: a restart always ends in the same,
complete schema (tables, triggers, seed rows, version), never in `table ... already exists`.

Each run (a fork of one child, `tests/support/killpoints.py`) counts the statements SQLite executes (sqlite3's
trace callback fires as each one starts) and kills itself with SIGKILL when statement N+1 starts, so
statements 1..N ran and nothing after them did.
"""

from __future__ import annotations

import signal
import sqlite3
from pathlib import Path

from app.db import upgrade
from tests.support.killpoints import fork_each

CHILD = r"""
import os, signal
from sqlalchemy import event
from sqlalchemy.engine import Engine

from app.db import upgrade

limit = 0
count = 0

@event.listens_for(Engine, "connect")
def _trace(dbapi_conn, _record):
    def on_statement(_sql):
        global count
        count += 1
        if count > limit:
            os.kill(os.getpid(), signal.SIGKILL)
    dbapi_conn.set_trace_callback(on_statement)

def run(n):
    global limit
    limit = n
    upgrade(ARGS[0].format(n))
    return count
"""


def snapshot(db: Path) -> tuple[object, ...]:
    """Everything a migration makes: schema objects with their SQL, the version, the seeded worker row."""
    con = sqlite3.connect(db)
    try:
        schema = sorted(con.execute("SELECT type, name, tbl_name, sql FROM sqlite_master").fetchall(),
                        key=repr)
        version = con.execute("SELECT version_num FROM alembic_version").fetchall()
        worker = con.execute("SELECT * FROM policy_worker").fetchall()
    finally:
        con.close()
    return tuple(schema), tuple(version), tuple(worker)


def test_a_kill_after_any_statement_of_the_first_migration_restarts_cleanly(tmp_path: Path) -> None:
    url = f"sqlite:///{tmp_path}/kill{{}}.db"
    full = 10**9
    code, ran = fork_each(CHILD, [full], url)[full]
    assert code == 0
    statements = int(ran)
    assert statements > 20  # the two migrations' DDL, triggers and seed rows, one by one
    expected = snapshot(tmp_path / f"kill{full}.db")

    runs = fork_each(CHILD, list(range(statements)), url)
    for limit in range(statements):
        assert runs[limit] == (-signal.SIGKILL, "-"), limit
        db = tmp_path / f"kill{limit}.db"
        upgrade(f"sqlite:///{db}")  # the restart
        assert snapshot(db) == expected, f"killed before statement {limit + 1} of {statements}"


def test_a_completed_migration_is_not_redone(tmp_path: Path) -> None:
    db = tmp_path / "v.db"
    upgrade(f"sqlite:///{db}")
    before = snapshot(db)
    upgrade(f"sqlite:///{db}")
    assert snapshot(db) == before
