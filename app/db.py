"""Engines and SQL. SQLite (WAL, busy timeout) or PostgreSQL (psycopg 3); schema comes only from Alembic migrations.

Writers are serialised on both: SQLite's write transactions begin with BEGIN IMMEDIATE (its one write lock),
PostgreSQL's take a transaction-level advisory lock first (`pg_advisory_xact_lock`), so on either an append
reads the ledger head only while no other writer of any process can append, and the chain never forks.

Repository SQL is written once, with `?` placeholders, and runs through `run` (or `sql` for a raw cursor),
which gives the driver its own paramstyle (`%s` for psycopg). Plain driver SQL, not `text()`: a statement
costs microseconds instead of SQLAlchemy's compilation on every call (the ingest hot path makes several).
"""

from __future__ import annotations

import contextlib
import functools
import logging
import threading
import time
from collections.abc import Callable, Iterator, Mapping, Sequence
from pathlib import Path
from typing import Any

from alembic import command
from alembic.config import Config
from alembic.runtime.migration import MigrationContext
from alembic.script import ScriptDirectory
from sqlalchemy import event, pool
from sqlalchemy.engine import Connection, Dialect, Engine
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
# One advisory lock per database serialises every write transaction on PostgreSQL (the key is arbitrary but
# fixed: "vROS" in ASCII; advisory locks are scoped to the database, so databases on one server never contend).
PG_WRITE_LOCK = 0x76524F53
# PostgreSQL connections are a shared, bounded resource (max_connections, 100 by default): a process keeps a
# few open and opens more only under concurrency; a connection never waits longer than this for the server.
PG_POOL_SIZE, PG_MAX_OVERFLOW, PG_CONNECT_TIMEOUT_S = 5, 35, 5
PG_SOCKET_TIMEOUT_MS, PG_STATEMENT_TIMEOUT_MS, PG_IDLE_IN_TRANSACTION_MS = 15_000, 60_000, 15_000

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


def is_postgresql(url: str) -> bool:
    return url.startswith("postgresql")


def make_engine(url: str, *, begin: str = "IMMEDIATE", lock_wait_s: float = 30.0) -> Engine:
    """An engine whose transactions are durable on commit (a 2xx means durable) and whose lock waits are bounded.

    `begin="IMMEDIATE"` (the write engine) takes the database's write lock when a transaction starts (SQLite:
    BEGIN IMMEDIATE; PostgreSQL: the advisory lock `PG_WRITE_LOCK`), so an append reads the ledger head only
    while holding it and two writers never fork the chain; `"DEFERRED"` is for read-only work, which never
    waits for writers (SQLite WAL; PostgreSQL REPEATABLE READ: one snapshot per transaction, as SQLite gives).
    `lock_wait_s` bounds the wait for the write lock (busy_timeout; lock_timeout); on an IMMEDIATE engine a
    stalled lock turns new transactions away (`_WriteGate`).
    """
    if begin not in ("IMMEDIATE", "DEFERRED"):
        raise ValueError("begin must be IMMEDIATE or DEFERRED")
    if is_postgresql(url):
        return _postgresql_engine(url, begin, lock_wait_s)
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
                _gated(gate, conn, "BEGIN IMMEDIATE")
                return
            conn.exec_driver_sql(f"BEGIN {begin}")
    return engine


def _gated(gate: _WriteGate, conn: Any, statement: str) -> None:
    """Take the write lock with `statement`, counted by the gate (so a stalled lock refuses, not queues)."""
    gate.enter()
    ok = False
    try:
        conn.exec_driver_sql(statement)
        ok = True
    finally:
        gate.leave(ok)


def _postgresql_engine(url: str, begin: str, lock_wait_s: float) -> Engine:
    """PostgreSQL: READ COMMITTED writers behind the advisory lock, REPEATABLE READ readers, bounded waits.

    Under READ COMMITTED every statement sees what was committed before it started, so once the lock is held
    the head an append reads is the real head. `lock_timeout` bounds the lock wait (then 503, as SQLite's
    busy timeout does); `pool_pre_ping` drops connections a restarted server closed, so the pool recovers on
    its own once the server is back.
    """
    lock_ms = max(1, int(lock_wait_s * 1000))
    engine = create_engine(
        url, pool_pre_ping=True, pool_size=PG_POOL_SIZE, max_overflow=PG_MAX_OVERFLOW,
        pool_timeout=lock_wait_s,
        isolation_level="READ COMMITTED" if begin == "IMMEDIATE" else "REPEATABLE READ",
        connect_args={"connect_timeout": PG_CONNECT_TIMEOUT_S, "application_name": "veriros",
                      # A frozen server or a partition must end in an error (503), not a call blocked for the
                      # kernel's TCP timeouts (minutes to hours): keepalives find a dead peer, tcp_user_timeout
                      # bounds unacknowledged sends, statement_timeout any statement.
                      "keepalives": 1, "keepalives_idle": 10, "keepalives_interval": 5, "keepalives_count": 3,
                      "tcp_user_timeout": PG_SOCKET_TIMEOUT_MS,
                      "options": f"-c lock_timeout={lock_ms} -c timezone=UTC "
                                 f"-c statement_timeout={PG_STATEMENT_TIMEOUT_MS}" + (
                                     # A writer that hangs inside its transaction (stopped, partitioned) would
                                     # hold the fleet-wide write lock until the server noticed; this ends it.
                                     # Not on readers: a slow client's streamed export idles in its snapshot.
                                     f" -c idle_in_transaction_session_timeout={PG_IDLE_IN_TRANSACTION_MS}"
                                     if begin == "IMMEDIATE" else "")})
    if begin == "IMMEDIATE":
        gate = _WriteGate()

        @event.listens_for(engine, "begin")
        def _begin(conn: Any) -> None:
            _gated(gate, conn, f"SELECT pg_advisory_xact_lock({PG_WRITE_LOCK})")
    return engine


# SQLSTATEs that mean "the database cannot serve us right now", not "this request is wrong": connection
# exceptions (08), operator intervention (57P: shutdown, crash, cancelled), insufficient resources (53: too many
# connections, disk full), a read-only transaction (25006: writing to a standby after a failover), a lock not
# available (55P03) and an idle-in-transaction timeout (25P03).
_UNAVAILABLE_SQLSTATE = ("08", "57P", "53", "25006", "55P03", "25P03")


def storage_unavailable(exc: BaseException) -> StorageUnavailable | None:
    """The 503 that a database failure `exc` means, or None when it is not one (a bug: the caller's 500).

    Always a fresh exception (one instance must not be raised in several threads), its message the driver's
    first line without parameters or paths of ours."""
    import sqlite3

    from sqlalchemy import exc as sa_exc

    if isinstance(exc, StorageUnavailable):
        return StorageUnavailable(exc.message)
    if isinstance(exc, sa_exc.TimeoutError):
        return StorageUnavailable("storage unavailable: no database connection was free in time")
    orig = getattr(exc, "orig", None) or exc
    sqlstate = str(getattr(orig, "sqlstate", "") or "")
    if not (isinstance(exc, (sa_exc.OperationalError, sa_exc.InterfaceError, sa_exc.PendingRollbackError,
                             sqlite3.OperationalError))
            or (isinstance(exc, sa_exc.DBAPIError) and exc.connection_invalidated)
            or sqlstate.startswith(_UNAVAILABLE_SQLSTATE)):
        return None
    text = str(orig).strip()
    return StorageUnavailable(f"storage unavailable: {text.splitlines()[0] if text else type(orig).__name__}")


# ---------------------------------------------------------------------------------------------------- SQL


@functools.lru_cache(maxsize=4096)
def _format_style(statement: str) -> str:
    return statement.replace("%", "%%").replace("?", "%s")


def sql(dialect: Dialect, statement: str) -> str:
    """`statement`, written with `?` placeholders, in the dialect's driver paramstyle (for parameterised calls)."""
    return statement if dialect.paramstyle == "qmark" else _format_style(statement)


def run(conn: Connection, statement: str, params: Any = None) -> Any:
    """Execute `?`-placeholder SQL straight on the driver; `params` a tuple, or a list of tuples (executemany).

    Returns the CursorResult (typed Any: its row type differs between SQLAlchemy 2.0 and 2.1)."""
    if not params:  # no parameters: the driver does no placeholder (or %) processing
        return conn.exec_driver_sql(statement)
    return conn.exec_driver_sql(sql(conn.dialect, statement), params)


@contextlib.contextmanager
def pipelined(conn: Connection) -> Iterator[None]:
    """On PostgreSQL, the statements issued inside go to the server as one batch (psycopg's pipeline mode) and
    are checked when the block ends: one round trip for several writes. Only statements that return no rows
    (SQLAlchemy reads a result before the batch is sent, and would see none). Elsewhere it does nothing.

    A statement that fails inside the batch is raised at the end as the SQLAlchemy error its driver error maps
    to (OperationalError for a lost connection, ...), as for a statement run alone, so callers classify it the
    same way (`storage_unavailable`)."""
    if conn.dialect.name != "postgresql":
        yield
        return
    import psycopg
    from sqlalchemy import exc as sa_exc

    raw: Any = conn.connection.driver_connection
    try:
        with raw.pipeline():
            yield
    except psycopg.Error as exc:
        raise sa_exc.DBAPIError.instance("(pipelined writes)", None, exc, psycopg.Error,
                                         connection_invalidated=bool(raw.closed)) from exc


def insert_rows(conn: Connection, table_columns: str, pg_types: Sequence[str], rows: Sequence[Sequence[Any]]) -> None:
    """INSERT `rows` into `table_columns` ("table (col, ...)"), in the order given.

    PostgreSQL gets ONE statement, each column as one array sent in binary (`unnest`): one executor run
    instead of one per row, and no text escaping of the bodies on either side (half the time of a pipelined
    executemany at 100 ledger rows). Row triggers still fire per row, in array order. `pg_types` are the
    columns' PostgreSQL types. SQLite keeps its executemany (a loop inside one call, no round trips)."""
    if not rows:
        return
    if conn.dialect.name == "postgresql":
        arrays = tuple(list(col) for col in zip(*rows))
        args = ", ".join(f"%b::{t}[]" for t in pg_types)
        conn.exec_driver_sql(f"INSERT INTO {table_columns} SELECT * FROM unnest({args})", arrays)
        return
    run(conn, f"INSERT INTO {table_columns} VALUES ({', '.join('?' * len(pg_types))})", list(rows))


def run_named(conn: Connection, statement: str, params: Mapping[str, Any]) -> Any:
    """`run` for SQL with `:name` placeholders (a name may occur several times): bound in SQL order."""
    positional, values = _named_to_qmark(statement, tuple(sorted(params)))
    return run(conn, positional, tuple(params[n] for n in values))


def json_field(dialect: Dialect, column: str, *keys: str) -> str:
    """SQL for the value at `keys` inside the JSON text of `column` (keys are identifiers, not user input)."""
    if dialect.name == "postgresql":
        return f"(({column})::jsonb #>> '{{{','.join(keys)}}}')"
    return f"json_extract({column}, '$.{'.'.join(keys)}')"


@functools.lru_cache(maxsize=1024)
def _named_to_qmark(statement: str, names: tuple[str, ...]) -> tuple[str, tuple[str, ...]]:
    out: list[str] = []
    order: list[str] = []
    i = 0
    while True:
        j = statement.find(":", i)
        if j < 0:
            out.append(statement[i:])
            return "".join(out), tuple(order)
        k = j + 1
        while k < len(statement) and (statement[k].isalnum() or statement[k] == "_"):
            k += 1
        name = statement[j + 1:k]
        if name in names:
            out.append(statement[i:j] + "?")
            order.append(name)
        else:
            out.append(statement[i:k])
        i = k


def alembic_config(url: str) -> Config:
    cfg = Config()
    cfg.set_main_option("script_location", str(MIGRATIONS_DIR))
    cfg.set_main_option("sqlalchemy.url", url)
    return cfg


def upgrade(url: str) -> None:
    """Apply every migration up to head (what `veriros serve` does on start).

    A database already at head (every start but the first) is left alone after one read of its revision:
    Alembic's own no-op upgrade loads env.py and every migration script each time, which costs more than the
    rest of a start."""
    if current_revision(url) == head_revision():
        return
    command.upgrade(alembic_config(url), "head")


@functools.lru_cache(maxsize=1)
def head_revision() -> str:
    """The newest migration's revision id (read once: the scripts ship with the code of this process)."""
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
