"""Tables of the ledger and the policy (schema: migrations/versions/0002_ledger_policy.py) and their values.

`ledger_entries` and `evidence_index` are append-only (the database refuses UPDATE and DELETE);
`certificate_status` and `policy_worker` hold the worker's derived, recomputable state.
"""

from __future__ import annotations

from dataclasses import dataclass
from datetime import datetime, timezone

from sqlmodel import Field, SQLModel


class LedgerRow(SQLModel, table=True):
    """One chained ledger entry; `body` is its RFC 8785 text (see app/ledger/hashing.py)."""

    __tablename__ = "ledger_entries"

    seq: int = Field(primary_key=True)
    kind: str                               # admission | evidence | status | revocation
    certificate_id: str | None = None
    body: str
    recorded_at: str                        # RFC 3339 UTC, exactly as hashed
    prev_hash: str
    hash: str


class EvidenceIndexRow(SQLModel, table=True):
    """(certificate, robot seq) -> ledger seq: idempotency of retried tuples and per-certificate reads."""

    __tablename__ = "evidence_index"

    certificate_id: str = Field(primary_key=True)
    robot_seq: int = Field(primary_key=True)
    ledger_seq: int


class CertificateStatusRow(SQLModel, table=True):
    """A certificate's current status and the policy state it was computed from (JSON, rules.state_to_json)."""

    __tablename__ = "certificate_status"

    certificate_id: str = Field(primary_key=True)
    status: str
    reason: str | None = None
    property_id: str | None = None
    since: str                              # RFC 3339: recorded_at of the entry that set the status
    since_seq: int
    revoked_at: str | None = None
    revoked_seq: int | None = None
    stale_at: str | None = None             # when the stale timer would fire (stale_after_s), RFC 3339
    state: str
    version: int = 0                        # bumped on every write; the worker's optimistic check


class PolicyWorkerRow(SQLModel, table=True):
    """The single row of the worker: its durable cursor (last ledger seq applied) and the lease."""

    __tablename__ = "policy_worker"

    id: int = Field(primary_key=True)
    cursor: int
    holder: str | None = None
    lease_until: float = 0
    heartbeat_at: str | None = None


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
