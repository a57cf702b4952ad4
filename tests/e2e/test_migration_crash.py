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

# One child imports the app once, then forks a grandchild per kill point (importing per kill point was most
# of this test's time). The grandchild runs the migration on its own file and is SIGKILLed when statement N+1
# starts; the child reports each grandchild's wait status, one line per run.
CHILD = r"""
import os, signal, sys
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

url = sys.argv[1]
for arg in sys.argv[2:]:
    limit = int(arg)
    read, write = os.pipe()
    pid = os.fork()
    if pid == 0:
        os.close(read)
        upgrade(url.format(limit))
        os.write(write, str(count).encode())
        os._exit(0)
    os.close(write)
    with os.fdopen(read) as r:
        ran = r.read() or "-"
    _, status = os.waitpid(pid, 0)
    print(limit, os.waitstatus_to_exitcode(status), ran, flush=True)
"""


def run_children(url: str, limits: list[int]) -> dict[int, tuple[int, str]]:
    """Migrate `url.format(limit)` once per limit, each run killed when statement limit+1 starts:
    {limit: (exit code, statements run or "-" if killed)}."""
    out = subprocess.run([sys.executable, "-c", CHILD, url, *map(str, limits)], capture_output=True, text=True,
                         timeout=600)
    assert out.returncode == 0, out.stderr[-2000:]
    runs = {}
    for line in out.stdout.splitlines():
        limit, code, ran = line.split()
        runs[int(limit)] = (int(code), ran)
    assert sorted(runs) == sorted(limits), out.stderr[-2000:]
    return runs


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
    code, ran = run_children(url, [full])[full]
    assert code == 0
    statements = int(ran)
    assert statements > 20  # the two migrations' DDL, triggers and seed rows, one by one
    expected = snapshot(tmp_path / f"kill{full}.db")

    runs = run_children(url, list(range(statements)))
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
