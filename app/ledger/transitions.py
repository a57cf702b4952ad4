"""Status changes in the ledger (SPEC §6, §7): the admission entry with the initial status, the policy's
transitions, and revocation. Callers hold the write transaction and commit.
"""

from __future__ import annotations

import hashlib
import json
from collections.abc import Mapping
from dataclasses import replace
from datetime import datetime
from typing import Any

from sqlalchemy.engine import Connection

from app.errors import Conflict, NotFound
from app.ledger import repository as repo
from app.ledger.facts import cert_meta
from app.ledger.hashing import canonical_body, format_recorded_at, ledger_value
from app.ledger.models import StoredStatus, utc
from app.ledger.status import stale_at, state_text
from app.models import Certificate
from app.policy import rules
from app.policy.rules import CertificatePolicy, Transition

KIND_ADMISSION = "admission"
KIND_STATUS = "status"
KIND_REVOCATION = "revocation"


def record_admission(conn: Connection, row: Certificate, payload: Mapping[str, Any], now: datetime) -> None:
    """Inside the issuing transaction: the `admission` ledger entry and the certificate's initial status."""
    issued = utc(row.issued_at)
    body = ledger_value({
        "robot_id": row.robot_id, "mission_id": row.mission_id, "pta_hash": row.pta_hash,
        "jobset_sha256": row.jobset_sha256, "config_sha256": row.config_sha256, "cert_quality": row.cert_quality,
        "issued_at": format_recorded_at(issued), "expires_at": format_recorded_at(utc(row.expires_at)),
        "jws_sha256": hashlib.sha256(row.jws.encode("ascii")).hexdigest(), "supersedes": row.supersedes,
    })
    recorded_at = format_recorded_at(now)
    [entry] = repo.append(conn, [(KIND_ADMISSION, row.id, canonical_body(body))], recorded_at)
    policy = CertificatePolicy.from_payload(payload)
    state = rules.initial_state(issued)
    repo.insert_status(conn, StoredStatus(row.id, rules.VALID, None, None, recorded_at, entry.seq, state_text(state),
                                          0), stale_at(policy, state))


def transition_kind(tr: Transition) -> str:
    """The ledger entry kind of a transition."""
    return KIND_REVOCATION if tr.status == rules.REVOKED else KIND_STATUS


def apply_transitions(conn: Connection, old: StoredStatus, policy: CertificatePolicy, state: rules.CertState,
                      transitions: list[Transition], recorded_at: str) -> tuple[StoredStatus, str | None]:
    """Append the transitions' ledger entries and return the row to store (caller holds the lock)."""
    entries = repo.append(conn, [(transition_kind(tr), old.certificate_id, canonical_body(ledger_value(tr.body())))
                                 for tr in transitions], recorded_at)
    row = replace(old, state_json=state_text(state), version=old.version + 1)
    status = old.status
    for tr, e in zip(transitions, entries):
        if tr.status != status:
            row = replace(row, since=e.recorded_at, since_seq=e.seq)
            status = tr.status
        row = replace(row, status=tr.status, reason=tr.reason, property_id=tr.property_id)
        if tr.status == rules.REVOKED and row.revoked_seq is None:
            row = replace(row, revoked_at=e.recorded_at, revoked_seq=e.seq)
    return row, stale_at(policy, state)


def revoke_certificate(conn: Connection, cert_id: str, now: datetime, *, reason: str = rules.MANUAL_REASON,
                       cause: Mapping[str, Any] | None = None, detail: Mapping[str, Any] | None = None) -> bool:
    """Revoke (manual, or superseded by recertify): a ledger entry and the new status, in the caller's write
    transaction (the caller commits, then notifies the worker).

    Returns False when the certificate was already revoked (it keeps its first reason; nothing is written).
    """
    stored = repo.load_status(conn, cert_id)
    if stored is None:
        cert_meta(conn, cert_id)
        raise NotFound(f"certificate {cert_id} has no status", field="id")
    meta = cert_meta(conn, cert_id)
    state = rules.state_from_json(json.loads(stored.state_json))
    new_state, tr = rules.revoke(state, reason, cause or {"kind": "manual"}, detail)
    if tr is None:
        return False
    row, due = apply_transitions(conn, stored, meta.policy, new_state, [tr], format_recorded_at(now))
    if not repo.update_statuses(conn, [(row, stored.version, due)]):
        raise Conflict("the certificate's status changed concurrently; retry", field="id")
    return True
