"""Indexes for the dashboard: a certificate's non-evidence ledger entries, and certificates in issue order.

The status history reads a certificate's admission, status and revocation entries; without an index that is a
scan of the whole ledger (about 0.5 s at a million entries). The index is partial, so evidence appends, the
hot path, never touch it. The certificates table lists newest first; without an index every page sorts every
row (their payloads included: 70 ms at 10 000 certificates). `expires_at` is in the index so a status filter
(expiry is computed when read) counts without reading the rows.

Revision ID: 0006
Revises: 0004
"""

from __future__ import annotations

from alembic import op

revision = "0006"
down_revision = "0004"
branch_labels = None
depends_on = None


def upgrade() -> None:
    op.execute("CREATE INDEX ix_ledger_entries_certificate_history ON ledger_entries (certificate_id, seq) "
               "WHERE kind != 'evidence'")
    op.execute("CREATE INDEX ix_certificates_issued_at ON certificates (issued_at, id, expires_at)")


def downgrade() -> None:
    op.execute("DROP INDEX ix_certificates_issued_at")
    op.execute("DROP INDEX ix_ledger_entries_certificate_history")
