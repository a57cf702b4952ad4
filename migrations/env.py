"""Alembic environment: runs migrations on the URL given by app.db.alembic_config (or alembic.ini)."""

from __future__ import annotations

from typing import Any

from alembic import context
from sqlalchemy import event, pool
from sqlmodel import SQLModel, create_engine

# Every module that declares tables, so autogenerate compares the whole schema (tests/unit/test_migrations.py).
import app.ledger.models  # noqa: F401
import app.models  # noqa: F401

config = context.config
target_metadata = SQLModel.metadata


def _transactional_sqlite(engine: Any) -> None:
    """Make the whole upgrade one real SQLite transaction, so a kill at any statement leaves nothing half-done.

    Python's sqlite3 module commits before every DDL statement on its own; with its isolation handling
    switched off and an explicit BEGIN IMMEDIATE, SQLite's own transactional DDL applies: every table,
    trigger, seed row and the alembic_version row commit together or not at all. IMMEDIATE also makes two
    processes starting on a fresh directory migrate one after the other instead of racing.
    """

    @event.listens_for(engine, "connect")
    def _connect(dbapi_conn: Any, _record: Any) -> None:
        dbapi_conn.isolation_level = None
        # journal_mode cannot change inside a transaction: set it before the migration's BEGIN.
        dbapi_conn.execute("PRAGMA journal_mode=WAL")
        dbapi_conn.execute("PRAGMA busy_timeout=30000")

    @event.listens_for(engine, "begin")
    def _begin(conn: Any) -> None:
        conn.exec_driver_sql("BEGIN IMMEDIATE")


def run_migrations_online() -> None:
    url = config.get_main_option("sqlalchemy.url")
    assert url, "sqlalchemy.url must be set"
    engine = create_engine(url, poolclass=pool.NullPool)
    if engine.dialect.name == "sqlite":
        _transactional_sqlite(engine)
    with engine.connect() as connection:
        # One transaction for every pending migration: Alembic sees an external transaction and does not
        # commit between revisions (on SQLite it would otherwise treat DDL as non-transactional).
        with connection.begin():
            if engine.dialect.name == "postgresql":
                # PostgreSQL's DDL is transactional already; the writers' advisory lock makes two processes
                # starting on a fresh database migrate one after the other (as BEGIN IMMEDIATE does on SQLite).
                from app.db import PG_WRITE_LOCK

                connection.exec_driver_sql(f"SELECT pg_advisory_xact_lock({PG_WRITE_LOCK})")
            context.configure(connection=connection, target_metadata=target_metadata, render_as_batch=True,
                              transactional_ddl=True)
            context.run_migrations()


if context.is_offline_mode():
    context.configure(url=config.get_main_option("sqlalchemy.url"), target_metadata=target_metadata,
                      literal_binds=True)
    with context.begin_transaction():
        context.run_migrations()
else:
    run_migrations_online()
