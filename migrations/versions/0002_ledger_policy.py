"""Ledger, evidence index, certificate status and the policy worker's cursor and lease (SPEC §6, §7).

The ledger and the evidence index are append-only: triggers refuse UPDATE and DELETE, and an insert trigger
refuses any ledger row that does not extend the chain (seq = head + 1, prev_hash = head's hash), so even a
buggy or foreign writer cannot fork it. `certificate_status` and `policy_worker` are the worker's mutable,
derived state; everything in them can be recomputed from the ledger.

SQLite and PostgreSQL get the same tables; where the dialects differ: 64-bit integers (SQLite's INTEGER is
already 64-bit, and `seq INTEGER PRIMARY KEY` is its rowid), the lease expiry as a double (PostgreSQL's REAL
is 4 bytes, too coarse for epoch seconds), `WITHOUT ROWID` (SQLite only) and the triggers (PL/pgSQL).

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
    pg = op.get_bind().dialect.name == "postgresql"
    big, real, without_rowid = ("BIGINT", "DOUBLE PRECISION", "") if pg else ("INTEGER", "REAL", " WITHOUT ROWID")
    op.execute(f"""
        CREATE TABLE ledger_entries (
            seq            {big} PRIMARY KEY,
            kind           TEXT NOT NULL,
            certificate_id TEXT,
            body           TEXT NOT NULL,
            recorded_at    TEXT NOT NULL,
            prev_hash      TEXT NOT NULL,
            hash           TEXT NOT NULL
        )""")
    op.execute(f"""
        CREATE TABLE evidence_index (
            certificate_id TEXT NOT NULL,
            robot_seq      {big} NOT NULL,
            ledger_seq     {big} NOT NULL,
            PRIMARY KEY (certificate_id, robot_seq)
        ){without_rowid}""")
    op.execute(f"""
        CREATE TABLE certificate_status (
            certificate_id   TEXT PRIMARY KEY,
            status           TEXT NOT NULL,
            reason           TEXT,
            property_id      TEXT,
            since            TEXT NOT NULL,
            since_seq        {big} NOT NULL,
            revoked_at       TEXT,
            revoked_seq      {big},
            stale_at         TEXT,
            state            TEXT NOT NULL,
            version          {big} NOT NULL DEFAULT 0
        )""")
    op.execute("CREATE INDEX ix_certificate_status_revoked ON certificate_status (revoked_seq) "
               "WHERE revoked_seq IS NOT NULL")
    op.execute("CREATE INDEX ix_certificate_status_stale ON certificate_status (stale_at) "
               "WHERE stale_at IS NOT NULL")
    op.execute("CREATE INDEX ix_certificate_status_status ON certificate_status (status)")
    op.execute(f"""
        CREATE TABLE policy_worker (
            id           INTEGER PRIMARY KEY CHECK (id = 1),
            cursor       {big} NOT NULL,
            holder       TEXT,
            lease_until  {real} NOT NULL DEFAULT 0,
            heartbeat_at TEXT
        )""")
    op.execute("INSERT INTO policy_worker (id, cursor, holder, lease_until) VALUES (1, 0, NULL, 0)")
    if pg:
        _postgres_triggers()
        return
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


def _postgres_triggers() -> None:
    """The same guards in PL/pgSQL: UPDATE and DELETE refused (TRUNCATE too, which PostgreSQL has and SQLite
    has not), and an insert must extend the head. A BEFORE ROW trigger sees the rows that earlier rows of the
    same statement inserted, so a multi-row append is checked row by row as on SQLite."""
    op.execute("""
        CREATE FUNCTION veriros_append_only() RETURNS trigger LANGUAGE plpgsql AS $$
        BEGIN RAISE EXCEPTION '% is append-only: % refused', TG_TABLE_NAME, TG_OP; END $$""")
    for table in APPEND_ONLY:
        for op_name in ("update", "delete"):
            op.execute(f"CREATE TRIGGER {table}_no_{op_name} BEFORE {op_name.upper()} ON {table} "
                       "FOR EACH ROW EXECUTE FUNCTION veriros_append_only()")
        op.execute(f"CREATE TRIGGER {table}_no_truncate BEFORE TRUNCATE ON {table} "
                   "FOR EACH STATEMENT EXECUTE FUNCTION veriros_append_only()")
    op.execute(f"""
        CREATE FUNCTION ledger_entries_extend_chain() RETURNS trigger LANGUAGE plpgsql AS $$
        BEGIN
          IF NEW.seq IS DISTINCT FROM COALESCE((SELECT MAX(seq) FROM ledger_entries), 0) + 1
             OR NEW.prev_hash IS DISTINCT FROM
                COALESCE((SELECT hash FROM ledger_entries WHERE seq = NEW.seq - 1), '{GENESIS}') THEN
            RAISE EXCEPTION 'ledger_entries: an entry must extend the chain head';
          END IF;
          RETURN NEW;
        END $$""")
    op.execute("CREATE TRIGGER ledger_entries_extend_chain BEFORE INSERT ON ledger_entries "
               "FOR EACH ROW EXECUTE FUNCTION ledger_entries_extend_chain()")


def downgrade() -> None:
    if op.get_bind().dialect.name == "postgresql":
        op.execute("DROP TRIGGER IF EXISTS ledger_entries_extend_chain ON ledger_entries")
        for table in APPEND_ONLY:
            for op_name in ("update", "delete", "truncate"):
                op.execute(f"DROP TRIGGER IF EXISTS {table}_no_{op_name} ON {table}")
        op.execute("DROP FUNCTION IF EXISTS ledger_entries_extend_chain()")
        op.execute("DROP FUNCTION IF EXISTS veriros_append_only()")
    else:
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
