"""SIGKILL during the first migration, after every single SQL statement: a restart always ends in the same,
complete schema (tables, triggers, seed rows, version), never in `table ... already exists`.

The child process counts the statements SQLite executes (sqlite3's trace callback fires as each one starts)
and kills itself with SIGKILL when statement N+1 starts, so statements 1..N ran and nothing after them did.
"""

from __future__ import annotations

import signal
import sqlite3
import subprocess
import sys
from pathlib import Path

from app.db import upgrade

CHILD = r"""
import os, signal, sys
from sqlalchemy import event
from sqlalchemy.engine import Engine

limit = int(sys.argv[2])
count = 0

@event.listens_for(Engine, "connect")
def _trace(dbapi_conn, _record):
    def on_statement(_sql):
        global count
        count += 1
        if count > limit:
            os.kill(os.getpid(), signal.SIGKILL)
    dbapi_conn.set_trace_callback(on_statement)

from app.db import upgrade
upgrade(sys.argv[1])
print(count)
"""


def run_child(url: str, limit: int) -> subprocess.CompletedProcess[str]:
    return subprocess.run([sys.executable, "-c", CHILD, url, str(limit)], capture_output=True, text=True,
                          timeout=60)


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
    ref = tmp_path / "ref.db"
    full = run_child(f"sqlite:///{ref}", 10**9)
    assert full.returncode == 0, full.stderr
    statements = int(full.stdout.strip())
    assert statements > 20  # the two migrations' DDL, triggers and seed rows, one by one
    expected = snapshot(ref)

    for limit in range(statements):
        db = tmp_path / f"kill{limit}.db"
        killed = run_child(f"sqlite:///{db}", limit)
        assert killed.returncode == -signal.SIGKILL, (limit, killed.stderr[-2000:])
        upgrade(f"sqlite:///{db}")  # the restart
        assert snapshot(db) == expected, f"killed before statement {limit + 1} of {statements}"


def test_a_completed_migration_is_not_redone(tmp_path: Path) -> None:
    db = tmp_path / "v.db"
    upgrade(f"sqlite:///{db}")
    before = snapshot(db)
    upgrade(f"sqlite:///{db}")
    assert snapshot(db) == before
