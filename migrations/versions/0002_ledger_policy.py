"""Ledger, evidence index, certificate status and the policy worker's cursor and lease (SPEC §6, §7).

The ledger and the evidence index are append-only: triggers refuse UPDATE and DELETE, and an insert trigger
refuses any ledger row that does not extend the chain (seq = head + 1, prev_hash = head's hash), so even a
buggy or foreign writer cannot fork it. `certificate_status` and `policy_worker` are the worker's mutable,
derived state; everything in them can be recomputed from the ledger.

Revision ID: 0002
Revises: 0001
"""

from __future__ import annotations

from alembic import op

revision = "0002"
down_revision = "0001"
branch_labels = None
depends_on = None

GENESIS = "0" * 64
APPEND_ONLY = ("ledger_entries", "evidence_index")


def upgrade() -> None:
    op.execute("""
        CREATE TABLE ledger_entries (
            seq            INTEGER PRIMARY KEY,
            kind           TEXT NOT NULL,
            certificate_id TEXT,
            body           TEXT NOT NULL,
            recorded_at    TEXT NOT NULL,
            prev_hash      TEXT NOT NULL,
            hash           TEXT NOT NULL
        )""")
    op.execute("""
        CREATE TABLE evidence_index (
            certificate_id TEXT NOT NULL,
            robot_seq      INTEGER NOT NULL,
            ledger_seq     INTEGER NOT NULL,
            PRIMARY KEY (certificate_id, robot_seq)
        ) WITHOUT ROWID""")
    op.execute("""
        CREATE TABLE certificate_status (
            certificate_id   TEXT PRIMARY KEY,
            status           TEXT NOT NULL,
            reason           TEXT,
            property_id      TEXT,
            since            TEXT NOT NULL,
            since_seq        INTEGER NOT NULL,
            revoked_at       TEXT,
            revoked_seq      INTEGER,
            stale_at         TEXT,
            state            TEXT NOT NULL,
            version          INTEGER NOT NULL DEFAULT 0
        )""")
    op.execute("CREATE INDEX ix_certificate_status_revoked ON certificate_status (revoked_seq) "
               "WHERE revoked_seq IS NOT NULL")
    op.execute("CREATE INDEX ix_certificate_status_stale ON certificate_status (stale_at) "
               "WHERE stale_at IS NOT NULL")
    op.execute("CREATE INDEX ix_certificate_status_status ON certificate_status (status)")
    op.execute("""
        CREATE TABLE policy_worker (
            id           INTEGER PRIMARY KEY CHECK (id = 1),
            cursor       INTEGER NOT NULL,
            holder       TEXT,
            lease_until  REAL NOT NULL DEFAULT 0,
            heartbeat_at TEXT
        )""")
    op.execute("INSERT INTO policy_worker (id, cursor, holder, lease_until) VALUES (1, 0, NULL, 0)")
    for table in APPEND_ONLY:
        op.execute(f"""
            CREATE TRIGGER {table}_no_update BEFORE UPDATE ON {table}
            BEGIN SELECT RAISE(ABORT, '{table} is append-only: UPDATE refused'); END""")
        op.execute(f"""
            CREATE TRIGGER {table}_no_delete BEFORE DELETE ON {table}
            BEGIN SELECT RAISE(ABORT, '{table} is append-only: DELETE refused'); END""")
    op.execute(f"""
        CREATE TRIGGER ledger_entries_extend_chain BEFORE INSERT ON ledger_entries
        WHEN NEW.seq IS NOT COALESCE((SELECT MAX(seq) FROM ledger_entries), 0) + 1
          OR NEW.prev_hash IS NOT COALESCE((SELECT hash FROM ledger_entries WHERE seq = NEW.seq - 1), '{GENESIS}')
        BEGIN SELECT RAISE(ABORT, 'ledger_entries: an entry must extend the chain head'); END""")


def downgrade() -> None:
    op.execute("DROP TRIGGER IF EXISTS ledger_entries_extend_chain")
    for table in APPEND_ONLY:
        op.execute(f"DROP TRIGGER IF EXISTS {table}_no_update")
        op.execute(f"DROP TRIGGER IF EXISTS {table}_no_delete")
    op.execute("DROP TABLE policy_worker")
    op.execute("DROP INDEX ix_certificate_status_status")
    op.execute("DROP INDEX ix_certificate_status_stale")
    op.execute("DROP INDEX ix_certificate_status_revoked")
    op.execute("DROP TABLE certificate_status")
    op.execute("DROP TABLE evidence_index")
    op.execute("DROP TABLE ledger_entries")
