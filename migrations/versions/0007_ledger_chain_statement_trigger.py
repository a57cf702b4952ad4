"""PostgreSQL: the chain-extension guard checks a whole INSERT statement at once, not each row.

Migration 0002's BEFORE ROW trigger ran two subqueries per inserted row in PL/pgSQL (the head's seq, the
previous entry's hash): 17 µs a row, two thirds of a 100-row append's time inside the fleet-wide write lock.
This AFTER STATEMENT trigger sees the statement's rows as a transition table and checks them in one query:
every new row must follow an entry that exists once the statement has run, with `prev_hash` that entry's hash
(genesis for seq 1). With `seq` the primary key (no seq stored twice) that is exactly "the rows extend the
head as one run, leaving no gap": a row whose predecessor is missing (a gap, or one ahead of the head) or whose
`prev_hash` is not its predecessor's hash fails the statement, and nothing of it is stored. Unlike the row
trigger it does not care in which order one statement lists its rows (the stored chain is the same). Same
name, same message. SQLite has no statement-level triggers and keeps its row trigger (no network round trips there).

Revision ID: 0007
Revises: 0006
"""

from __future__ import annotations

from alembic import op

revision = "0007"
down_revision = "0006"
branch_labels = None
depends_on = None

GENESIS = "0" * 64


def upgrade() -> None:
    if op.get_bind().dialect.name != "postgresql":
        return
    op.execute("DROP TRIGGER ledger_entries_extend_chain ON ledger_entries")
    op.execute("DROP FUNCTION ledger_entries_extend_chain()")
    op.execute(f"""
        CREATE FUNCTION ledger_entries_extend_chain() RETURNS trigger LANGUAGE plpgsql AS $$
        BEGIN
          IF EXISTS (SELECT 1 FROM new_entries n LEFT JOIN ledger_entries p ON p.seq = n.seq - 1
                     WHERE n.prev_hash IS DISTINCT FROM (CASE WHEN n.seq = 1 THEN '{GENESIS}' ELSE p.hash END)
                        OR (n.seq IS DISTINCT FROM 1 AND p.seq IS NULL)) THEN
            RAISE EXCEPTION 'ledger_entries: an entry must extend the chain head';
          END IF;
          RETURN NULL;
        END $$""")
    op.execute("CREATE TRIGGER ledger_entries_extend_chain AFTER INSERT ON ledger_entries "
               "REFERENCING NEW TABLE AS new_entries FOR EACH STATEMENT EXECUTE FUNCTION ledger_entries_extend_chain()")


def downgrade() -> None:
    if op.get_bind().dialect.name != "postgresql":
        return
    op.execute("DROP TRIGGER ledger_entries_extend_chain ON ledger_entries")
    op.execute("DROP FUNCTION ledger_entries_extend_chain()")
    # Migration 0002's row trigger, as it was.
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
