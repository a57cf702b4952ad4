"""Certificate rows (SPEC §8): one, a page of them with their status, and idempotency records.

The status a listing shows is computed in SQL from the policy's stored status and the certificate's expiry
(`expired` once exp has passed unless revoked; `valid` for a certificate the policy has no row for), so one
query with LIMIT answers a page whatever the filters.
"""

from __future__ import annotations

from dataclasses import dataclass
from datetime import datetime, timezone

from sqlalchemy import String, and_, case, func, literal, or_
from sqlmodel import Session, col, select

from app import jsonio
from app.errors import InvalidInput, NotFound
from app.ledger.models import CertificateStatusRow
from app.models import Certificate, IdempotencyRecord
from app.policy import rules

# Idempotency records predate this package and keep their columns: `status_code` 201 means the stored answer
# admitted (and `location` ends with the certificate id), 200 that it rejected.
_STORED_CODE = {"admitted": 201, "rejected": 200}


@dataclass(frozen=True)
class StoredAnswer:
    """An admission answer kept for an Idempotency-Key."""

    request_sha256: str
    decision: str
    document: dict[str, object]
    certificate_id: str | None


def get(session: Session, cert_id: str) -> Certificate:
    """The certificate row, or NotFound."""
    row = session.get(Certificate, cert_id)
    if row is None:
        raise NotFound(f"no certificate {cert_id}", field="id")
    return row


def list_page(session: Session, *, robot_id: str | None, mission_id: str | None, status: str | None,
              limit: int, cursor: str | None, now: datetime) -> tuple[list[tuple[Certificate, str]], str | None]:
    """Keyset pagination in issue order (`cursor` is the last id of the previous page), in one query."""
    stored = func.coalesce(col(CertificateStatusRow.status), literal(rules.VALID, String))
    utc_now = now.replace(tzinfo=timezone.utc) if now.tzinfo is None else now.astimezone(timezone.utc)
    effective = case((and_(stored != rules.REVOKED, col(Certificate.expires_at) <= utc_now), rules.EXPIRED),
                     else_=stored).label("effective_status")
    q = (select(Certificate, effective)
         .join(CertificateStatusRow, col(CertificateStatusRow.certificate_id) == col(Certificate.id), isouter=True)
         .order_by(col(Certificate.issued_at), col(Certificate.id)))
    if robot_id is not None:
        q = q.where(col(Certificate.robot_id) == robot_id)
    if mission_id is not None:
        q = q.where(col(Certificate.mission_id) == mission_id)
    if status is not None:
        q = q.where(effective == status)
    if cursor is not None:
        last = session.get(Certificate, cursor)
        if last is None:
            raise InvalidInput("unknown cursor", field="cursor")
        q = q.where(or_(col(Certificate.issued_at) > last.issued_at,
                        and_(col(Certificate.issued_at) == last.issued_at, col(Certificate.id) > last.id)))
    rows = [(r, str(st)) for r, st in session.exec(q.limit(limit + 1))]
    more = len(rows) > limit
    rows = rows[:limit]
    return rows, (rows[-1][0].id if more and rows else None)


def stored_answer(session: Session, key: str) -> StoredAnswer | None:
    """The answer kept for an Idempotency-Key, if any."""
    rec = session.get(IdempotencyRecord, key)
    if rec is None:
        return None
    decision = "admitted" if rec.status_code == _STORED_CODE["admitted"] else "rejected"
    cert_id = rec.location.rsplit("/", 1)[-1] if rec.location else None
    return StoredAnswer(rec.request_sha256, decision, jsonio.loads(rec.response_body), cert_id)


def keep_answer(session: Session, key: str, request_sha256: str, decision: str, document_text: str,
                certificate_id: str | None, now: datetime) -> None:
    """Stage the answer for an Idempotency-Key in `session` (committed with the certificate)."""
    session.add(IdempotencyRecord(key=key, request_sha256=request_sha256, status_code=_STORED_CODE[decision],
                                  response_body=document_text,
                                  location=None if certificate_id is None else f"/v1/certificates/{certificate_id}",
                                  created_at=now))
