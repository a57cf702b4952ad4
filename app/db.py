"""Engine and sessions. SQLite in WAL mode with a busy timeout; schema comes only from Alembic migrations."""

from __future__ import annotations

from pathlib import Path
from typing import Any

from alembic import command
from alembic.config import Config
from sqlalchemy import event
from sqlalchemy.engine import Engine
from sqlmodel import create_engine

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
