"""Tables of the ledger and the policy (schema: migrations/versions/0002_ledger_policy.py) and their values.

`ledger_entries` and `evidence_index` are append-only (the database refuses UPDATE and DELETE);
`certificate_status` and `policy_worker` hold the worker's derived, recomputable state.
"""

from __future__ import annotations

from dataclasses import dataclass
from datetime import datetime, timezone

from sqlalchemy import REAL, BigInteger, Double, Index, Integer, Text, text
from sqlalchemy.types import TypeEngine
from sqlmodel import Field, SQLModel

# Migration 0002 writes these tables in raw SQL, so the declarations below say exactly what SQLite reports:
# TEXT columns (not VARCHAR), REAL for the lease, and primary keys declared without NOT NULL (an INTEGER
# PRIMARY KEY is the rowid and is never NULL, but SQLite reports both kinds as nullable).
# On PostgreSQL the migration creates BIGINT and DOUBLE PRECISION where SQLite has INTEGER (64-bit there) and REAL.
_PK_AS_CREATED = {"nullable": True}
BIG: TypeEngine[int] = BigInteger().with_variant(Integer(), "sqlite")
DOUBLE: TypeEngine[float] = Double[float]().with_variant(REAL(), "sqlite")


class LedgerRow(SQLModel, table=True):
    """One chained ledger entry; `body` is its RFC 8785 text (see app/ledger/hashing.py)."""

    __tablename__ = "ledger_entries"
    __table_args__ = (  # migration 0006: a certificate's non-evidence entries (the dashboard's status history)
        Index("ix_ledger_entries_certificate_history", "certificate_id", "seq",
              sqlite_where=text("kind != 'evidence'")),
    )

    seq: int = Field(primary_key=True, sa_type=BIG, sa_column_kwargs=_PK_AS_CREATED)
    kind: str = Field(sa_type=Text)         # admission | evidence | status | revocation
    certificate_id: str | None = Field(default=None, sa_type=Text)
    body: str = Field(sa_type=Text)
    recorded_at: str = Field(sa_type=Text)  # RFC 3339 UTC, exactly as hashed
    prev_hash: str = Field(sa_type=Text)
    hash: str = Field(sa_type=Text)


class EvidenceIndexRow(SQLModel, table=True):
    """(certificate, robot seq) -> ledger seq: idempotency of retried tuples and per-certificate reads."""

    __tablename__ = "evidence_index"

    certificate_id: str = Field(primary_key=True, sa_type=Text)
    robot_seq: int = Field(primary_key=True, sa_type=BIG)
    ledger_seq: int = Field(sa_type=BIG)


class CertificateStatusRow(SQLModel, table=True):
    """A certificate's current status and the policy state it was computed from (JSON, rules.state_to_json)."""

    __tablename__ = "certificate_status"
    __table_args__ = (
        Index("ix_certificate_status_revoked", "revoked_seq", sqlite_where=text("revoked_seq IS NOT NULL")),
        Index("ix_certificate_status_stale", "stale_at", sqlite_where=text("stale_at IS NOT NULL")),
        Index("ix_certificate_status_status", "status"),
    )

    certificate_id: str = Field(primary_key=True, sa_type=Text, sa_column_kwargs=_PK_AS_CREATED)
    status: str = Field(sa_type=Text)
    reason: str | None = Field(default=None, sa_type=Text)
    property_id: str | None = Field(default=None, sa_type=Text)
    since: str = Field(sa_type=Text)        # RFC 3339: recorded_at of the entry that set the status
    since_seq: int = Field(sa_type=BIG)
    revoked_at: str | None = Field(default=None, sa_type=Text)
    revoked_seq: int | None = Field(default=None, sa_type=BIG)
    stale_at: str | None = Field(default=None, sa_type=Text)  # when the stale timer fires (stale_after_s)
    state: str = Field(sa_type=Text)
    version: int = Field(default=0, sa_type=BIG)  # bumped on every write; the worker's optimistic check


class PolicyWorkerRow(SQLModel, table=True):
    """The single row of the worker: its durable cursor (last ledger seq applied) and the lease."""

    __tablename__ = "policy_worker"

    id: int = Field(primary_key=True, sa_column_kwargs=_PK_AS_CREATED)
    cursor: int = Field(sa_type=BIG)
    holder: str | None = Field(default=None, sa_type=Text)
    lease_until: float = Field(default=0, sa_type=DOUBLE)
    heartbeat_at: str | None = Field(default=None, sa_type=Text)


@dataclass(frozen=True, slots=True)
class LedgerHead:
    """The last entry's seq and hash (seq 0 and 64 zeros for an empty ledger)."""

    seq: int
    hash: str

    def to_dict(self) -> dict[str, int | str]:
        return {"seq": self.seq, "hash": self.hash}


@dataclass(frozen=True, slots=True)
class IngestResult:
    """What `POST .../evidence` answers: new tuples, ignored retries, the head after the commit."""

    accepted: int
    duplicates: int
    ledger_head: LedgerHead

    def to_dict(self) -> dict[str, object]:
        return {"accepted": self.accepted, "duplicates": self.duplicates, "ledger_head": self.ledger_head.to_dict()}


@dataclass(frozen=True, slots=True)
class StatusView:
    """A certificate's status as a query reports it (expiry applied), before signing."""

    certificate_id: str
    status: str
    reason: str | None
    property_id: str | None
    since: str
    evaluated_through: int


@dataclass(frozen=True, slots=True)
class Revocation:
    certificate_id: str
    reason: str | None
    revoked_at: str
    ledger_seq: int


@dataclass(frozen=True, slots=True)
class StoredStatus:
    """A `certificate_status` row as the worker and the revoke path read it."""

    certificate_id: str
    status: str
    reason: str | None
    property_id: str | None
    since: str
    since_seq: int
    state_json: str
    version: int
    revoked_at: str | None = None
    revoked_seq: int | None = None


def utc(dt: datetime) -> datetime:
    """Naive datetimes in this project are UTC; make them aware."""
    return dt.replace(tzinfo=timezone.utc) if dt.tzinfo is None else dt.astimezone(timezone.utc)
