"""The schema: tables declared as migrations create them, and the head check read-only commands make."""

from __future__ import annotations

from pathlib import Path

import pytest
from alembic import command
from alembic.autogenerate import compare_metadata
from alembic.runtime.migration import MigrationContext
from sqlmodel import SQLModel

import app.ledger.models  # noqa: F401  (tables registered on SQLModel.metadata)
import app.models  # noqa: F401
from app.db import alembic_config, current_revision, head_revision, make_engine, require_head, upgrade
from app.errors import SchemaNotAtHead


def _url(tmp_path: Path) -> str:
    return f"sqlite:///{tmp_path / 'veriros.db'}"


def test_autogenerate_against_a_database_at_head_finds_nothing(tmp_path: Path) -> None:
    url = _url(tmp_path)
    upgrade(url)
    engine = make_engine(url, begin="DEFERRED")
    try:
        with engine.connect() as conn:
            diff = compare_metadata(MigrationContext.configure(conn, opts={"compare_type": True}),
                                    SQLModel.metadata)
    finally:
        engine.dispose()
    assert diff == []
    assert {"ledger_entries", "evidence_index", "certificate_status", "policy_worker", "certificates",
            "api_tokens", "idempotency_records"} <= set(SQLModel.metadata.tables)


def test_alembic_check_through_migrations_env_finds_nothing(tmp_path: Path) -> None:
    # `alembic check` runs migrations/env.py: its target metadata must hold every table too
    url = _url(tmp_path)
    upgrade(url)
    command.check(alembic_config(url))


def test_require_head_passes_at_head_and_refuses_behind_without_migrating(tmp_path: Path) -> None:
    url = _url(tmp_path)
    upgrade(url)
    require_head(url)
    command.downgrade(alembic_config(url), "0001")
    with pytest.raises(SchemaNotAtHead, match="behind head .*veriros migrate"):
        require_head(url)
    assert current_revision(url) == "0001"          # refused, not migrated


def test_require_head_refuses_an_unknown_revision(tmp_path: Path) -> None:
    url = _url(tmp_path)
    upgrade(url)
    engine = make_engine(url)
    with engine.begin() as conn:
        conn.exec_driver_sql("UPDATE alembic_version SET version_num = 'from_the_future'")
    engine.dispose()
    with pytest.raises(SchemaNotAtHead, match="newer version"):
        require_head(url)


def test_head_revision_is_a_known_revision(tmp_path: Path) -> None:
    url = _url(tmp_path)
    upgrade(url)
    assert current_revision(url) == head_revision()
