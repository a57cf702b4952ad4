"""Engine and sessions. SQLite in WAL mode with a busy timeout; schema comes only from Alembic migrations."""

from __future__ import annotations

import logging
import threading
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

from alembic import command
from alembic.config import Config
from alembic.runtime.migration import MigrationContext
from alembic.script import ScriptDirectory
from sqlalchemy import event, pool
from sqlalchemy.engine import Engine
from sqlmodel import create_engine

from app.errors import SchemaNotAtHead, StorageUnavailable

MIGRATIONS_DIR = Path(__file__).resolve().parent.parent / "migrations"


# The API's write engine waits at most this long for SQLite's write lock (another process may hold it, or be
# stopped inside its commit), then answers 503 with Retry-After instead of holding a worker thread for 30 s.
API_LOCK_WAIT_S = 5.0
# When the write lock has made no progress for STALL_S while WRITE_WAITERS of this engine's transactions wait
# for it (a writer elsewhere is stuck, e.g. stopped inside its commit), further transactions are refused at
# once (503) instead of queueing: the thread pool that health checks and reads need is never exhausted.
# A lock that keeps changing hands (normal load, however heavy) is never refused.
WRITE_WAITERS = 4
STALL_S = 1.0

log = logging.getLogger("veriros.db")


class WriteLockBusy(StorageUnavailable):
    """Too many transactions of this process are already waiting for the database's write lock."""

    code = "storage_unavailable"


class _WriteGate:
    """Counts this engine's transactions waiting for the write lock and when it last changed hands."""

    def __init__(self, clock: Callable[[], float] = time.monotonic) -> None:
        self.clock = clock
        self.waiting = 0
        self.progress = 0.0  # last time a BEGIN IMMEDIATE succeeded, or waiting began after an idle spell
        self.lock = threading.Lock()

    def enter(self) -> None:
        with self.lock:
            now = self.clock()
            if self.waiting == 0:
                self.progress = max(self.progress, now)
            elif self.waiting >= WRITE_WAITERS and now - self.progress > STALL_S:
                log.warning("write lock held elsewhere for %.1f s with %d transactions waiting; refusing (503)",
                            now - self.progress, self.waiting)
                raise WriteLockBusy("the database is busy (its write lock is held elsewhere); retry shortly")
            self.waiting += 1

    def leave(self, acquired: bool) -> None:
        with self.lock:
            self.waiting -= 1
            if acquired:
                self.progress = self.clock()


def make_engine(url: str, *, begin: str = "IMMEDIATE", lock_wait_s: float = 30.0) -> Engine:
    """An engine whose SQLite connections use WAL, synchronous=FULL (a 2xx means durable) and busy_timeout.

    `begin="IMMEDIATE"` (the write engine) takes SQLite's write lock when a transaction starts, so an append
    reads the ledger head only while holding it and two writers never fork the chain; `"DEFERRED"` is for
    read-only work, which in WAL mode never waits for writers. `lock_wait_s` bounds the wait for the write
    lock (busy_timeout); on an IMMEDIATE engine a stalled lock turns new transactions away (`_WriteGate`).
    """
    if begin not in ("IMMEDIATE", "DEFERRED"):
        raise ValueError("begin must be IMMEDIATE or DEFERRED")
    is_sqlite = url.startswith("sqlite")
    kwargs: dict[str, Any] = {}
    if is_sqlite:
        kwargs["connect_args"] = {"check_same_thread": False, "timeout": lock_wait_s}
        # More connections than the server's worker threads (40): a thread never waits for a pooled
        # connection (a 30 s pool timeout would be a 500), only, boundedly, for the lock.
        if ":memory:" not in url and "mode=memory" not in url:
            kwargs["pool_size"], kwargs["max_overflow"] = 20, 40
    engine = create_engine(url, **kwargs)
    if is_sqlite:
        busy_ms = int(lock_wait_s * 1000)
        gate = _WriteGate()

        @event.listens_for(engine, "connect")
        def _pragmas(dbapi_conn: Any, _record: Any) -> None:
            # Let SQLAlchemy not start transactions implicitly; we issue BEGIN (IMMEDIATE) ourselves.
            dbapi_conn.isolation_level = None
            cur = dbapi_conn.cursor()
            cur.execute("PRAGMA journal_mode=WAL")
            cur.execute("PRAGMA synchronous=FULL")
            cur.execute(f"PRAGMA busy_timeout={busy_ms}")
            cur.execute("PRAGMA foreign_keys=ON")
            cur.close()

        @event.listens_for(engine, "begin")
        def _begin(conn: Any) -> None:
            if begin == "IMMEDIATE":
                gate.enter()
                ok = False
                try:
                    conn.exec_driver_sql("BEGIN IMMEDIATE")
                    ok = True
                finally:
                    gate.leave(ok)
                return
            conn.exec_driver_sql(f"BEGIN {begin}")
    return engine


def alembic_config(url: str) -> Config:
    cfg = Config()
    cfg.set_main_option("script_location", str(MIGRATIONS_DIR))
    cfg.set_main_option("sqlalchemy.url", url)
    return cfg


def upgrade(url: str) -> None:
    """Apply every migration up to head (what `veriros serve` does on start)."""
    command.upgrade(alembic_config(url), "head")


def head_revision() -> str:
    """The newest migration's revision id."""
    head = ScriptDirectory.from_config(alembic_config("sqlite://")).get_current_head()
    assert head is not None, "migrations/ has no revisions"
    return head


def current_revision(url: str) -> str | None:
    """The revision the database at `url` is at (None for a database no migration has touched)."""
    engine = create_engine(url, poolclass=pool.NullPool)
    try:
        with engine.connect() as conn:
            return MigrationContext.configure(conn).get_current_revision()
    finally:
        engine.dispose()


def require_head(url: str) -> None:
    """Refuse a database whose schema is not at head, without changing it (what read-only commands call).

    Migrating is `veriros serve`'s and `veriros migrate`'s job: a command that only reads must not alter the
    schema under a running server of another version.
    """
    current, head = current_revision(url), head_revision()
    if current == head:
        return
    script = ScriptDirectory.from_config(alembic_config(url))
    known = current is None or any(r.revision == current for r in script.walk_revisions())
    if not known:
        raise SchemaNotAtHead(f"the database is at revision {current}, which this veriros does not know "
                              f"(head is {head}): it was written by a newer version")
    raise SchemaNotAtHead(f"the database is at revision {current or 'none'}, behind head {head}: "
                          "run `veriros migrate` (with the same --data-dir) first")
