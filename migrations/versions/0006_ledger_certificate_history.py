"""Index a certificate's non-evidence ledger entries (admission, status changes, revocations).

The dashboard's status history reads them per certificate; without an index that is a scan of the whole
ledger (about 0.5 s at a million entries). The index is partial, so evidence appends, the hot path, never
touch it.

Revision ID: 0006
Revises: 0002
"""

from __future__ import annotations

from alembic import op

revision = "0006"
down_revision = "0002"
branch_labels = None
depends_on = None


def upgrade() -> None:
    op.execute("CREATE INDEX ix_ledger_entries_certificate_history ON ledger_entries (certificate_id, seq) "
               "WHERE kind != 'evidence'")


def downgrade() -> None:
    op.execute("DROP INDEX ix_ledger_entries_certificate_history")
