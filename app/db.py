"""Engine and sessions. SQLite in WAL mode with a busy timeout; schema comes only from Alembic migrations."""

from __future__ import annotations

from pathlib import Path
from typing import Any

from alembic import command
from alembic.config import Config
from alembic.runtime.migration import MigrationContext
from alembic.script import ScriptDirectory
from sqlalchemy import event, pool
from sqlalchemy.engine import Engine
from sqlmodel import create_engine

from app.errors import SchemaNotAtHead

MIGRATIONS_DIR = Path(__file__).resolve().parent.parent / "migrations"


def make_engine(url: str, *, begin: str = "IMMEDIATE") -> Engine:
    """An engine whose SQLite connections use WAL, synchronous=FULL (a 2xx means durable) and busy_timeout.

    `begin="IMMEDIATE"` (the write engine) takes SQLite's write lock when a transaction starts, so an append
    reads the ledger head only while holding it and two writers never fork the chain; `"DEFERRED"` is for
    read-only work, which in WAL mode never waits for writers.
    """
    if begin not in ("IMMEDIATE", "DEFERRED"):
        raise ValueError("begin must be IMMEDIATE or DEFERRED")
    is_sqlite = url.startswith("sqlite")
    kwargs: dict[str, Any] = {}
    if is_sqlite:
        kwargs["connect_args"] = {"check_same_thread": False, "timeout": 30}
    engine = create_engine(url, **kwargs)
    if is_sqlite:
        @event.listens_for(engine, "connect")
        def _pragmas(dbapi_conn: Any, _record: Any) -> None:
            # Let SQLAlchemy not start transactions implicitly; we issue BEGIN (IMMEDIATE) ourselves.
            dbapi_conn.isolation_level = None
            cur = dbapi_conn.cursor()
            cur.execute("PRAGMA journal_mode=WAL")
            cur.execute("PRAGMA synchronous=FULL")
            cur.execute("PRAGMA busy_timeout=30000")
            cur.execute("PRAGMA foreign_keys=ON")
            cur.close()

        @event.listens_for(engine, "begin")
        def _begin(conn: Any) -> None:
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
