"""Status changes in the ledger (SPEC §6, §7): the admission entry with the initial status, the policy's
transitions, and revocation. Callers hold the write transaction and commit.
"""

from __future__ import annotations

import hashlib
import json
from collections.abc import Mapping
from dataclasses import replace
from datetime import datetime
from decimal import Decimal
from typing import Any

from sqlalchemy.engine import Connection

from app.db import run
from app.errors import Conflict, NotFound
from app.ledger import repository as repo
from app.ledger.facts import cert_meta
from app.ledger.hashing import LedgerEntry, canonical_body, format_recorded_at, ledger_value, parse_recorded_at
from app.ledger.models import StoredStatus, utc
from app.ledger.status import stale_at, state_text
from app.models import Certificate
from app.policy import rules
from app.policy.rules import CertificatePolicy, Observation, Transition

KIND_ADMISSION = "admission"
KIND_STATUS = "status"
KIND_REVOCATION = "revocation"


def record_admission(conn: Connection, row: Certificate, payload: Mapping[str, Any], now: datetime,
                     actor: Mapping[str, Any] | None = None) -> None:
    """Inside the issuing transaction: the `admission` ledger entry and the certificate's initial status.

    `actor` ({"token_id", "role", "robot_id"}) is who asked for it (SPEC §14); None when no request did."""
    issued = utc(row.issued_at)
    body = ledger_value({
        "robot_id": row.robot_id, "mission_id": row.mission_id, "pta_hash": row.pta_hash,
        "jobset_sha256": row.jobset_sha256, "config_sha256": row.config_sha256, "cert_quality": row.cert_quality,
        "issued_at": format_recorded_at(issued), "expires_at": format_recorded_at(utc(row.expires_at)),
        "jws_sha256": hashlib.sha256(row.jws.encode("ascii")).hexdigest(), "supersedes": row.supersedes,
        "actor": None if actor is None else dict(actor),
    })
    recorded_at = format_recorded_at(now)
    [entry] = repo.append(conn, [(KIND_ADMISSION, row.id, canonical_body(body))], recorded_at)
    policy = CertificatePolicy.from_payload(payload)
    state = rules.initial_state(issued)
    repo.insert_status(conn, StoredStatus(row.id, rules.VALID, None, None, entry.recorded_at, entry.seq,
                                          state_text(state), 0), stale_at(policy, state))


def transition_kind(tr: Transition) -> str:
    """The ledger entry kind of a transition."""
    return KIND_REVOCATION if tr.status == rules.REVOKED else KIND_STATUS


def apply_transitions(conn: Connection, old: StoredStatus, policy: CertificatePolicy, state: rules.CertState,
                      transitions: list[Transition], recorded_at: str,
                      actor: Mapping[str, Any] | None = None) -> tuple[StoredStatus, str | None]:
    """Append the transitions' ledger entries and return the row to store (caller holds the lock).

    Each body carries `actor`: the request's caller, or null for the worker's own transitions (SPEC §14)."""
    who = None if actor is None else dict(actor)
    entries = repo.append(conn, [(transition_kind(tr), old.certificate_id,
                                  canonical_body(ledger_value({**tr.body(), "actor": who})))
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


def evidence_observation(entry: LedgerEntry, *, with_time: bool) -> Observation:
    """An evidence entry as the policy sees it (wall-clock receipt time only when staleness needs it)."""
    b = json.loads(entry.body_text)
    c = b.get("counters") or {}
    rob = b.get("robustness")
    return Observation(
        ledger_seq=entry.seq, property_id=b["property_id"], t=Decimal(b["t"]),
        robustness=None if rob is None else Decimal(rob), failures=int(c.get("failures", 0)),
        trials=int(c.get("trials", 0)), config_sha256=b.get("config_sha256"),
        recorded_at=parse_recorded_at(entry.recorded_at) if with_time else None)


def pending_evidence(conn: Connection, cert_id: str, after_seq: int) -> list[LedgerEntry]:
    """The certificate's evidence entries after `after_seq` (the worker's backlog for it), in ledger order."""
    rows = run(conn,
        "SELECT seq, kind, certificate_id, body, recorded_at, hash FROM ledger_entries "
        "WHERE seq > ? AND kind = 'evidence' AND certificate_id = ? ORDER BY seq", (after_seq, cert_id)).fetchall()
    return [LedgerEntry(r[0], r[1], r[2], r[3], r[4], r[5]) for r in rows]


def revoke_certificate(conn: Connection, cert_id: str, now: datetime, *, reason: str = rules.MANUAL_REASON,
                       cause: Mapping[str, Any] | None = None, detail: Mapping[str, Any] | None = None,
                       actor: Mapping[str, Any] | None = None) -> bool:
    """Revoke (manual, or superseded by recertify): ledger entries and the new status, in the caller's write
    transaction (the caller commits, then notifies the worker).

    Evidence of the certificate that the worker has not applied yet is folded in first, in ledger order, and
    its status changes (the worker's own, actor null) are written before the revocation (SPEC §7: statuses
    follow from the ledger in order). If that evidence already revokes the certificate, it keeps that reason
    and no manual revocation is written. Returns False when nothing was written (it was revoked already).
    """
    meta = cert_meta(conn, cert_id)                     # NotFound for an unknown id
    stored = repo.load_status(conn, cert_id)
    if stored is None:
        raise NotFound(f"certificate {cert_id} has no status", field="id")
    state = rules.state_from_json(json.loads(stored.state_json))
    folded: list[Transition] = []
    backlog = pending_evidence(conn, cert_id, max(repo.worker_cursor(conn)[0], state.applied_through))
    with_time = meta.policy.stale_after_s is not None
    for e in backlog:
        state, ftr = rules.observe(meta.policy, state, evidence_observation(e, with_time=with_time))
        if ftr is not None:
            folded.append(ftr)
    if backlog:
        state = replace(state, applied_through=backlog[-1].seq)
    recorded_at = format_recorded_at(now)
    row = stored
    if backlog:
        row, _ = apply_transitions(conn, row, meta.policy, state, folded, recorded_at)
    state, tr = rules.revoke(state, reason, cause or {"kind": "manual"}, detail)
    if tr is None and not backlog:
        return False
    row, due = apply_transitions(conn, row, meta.policy, state, [tr] if tr is not None else [], recorded_at, actor)
    if not repo.update_statuses(conn, [(row, stored.version, due)]):
        raise Conflict("the certificate's status changed concurrently; retry", field="id")
    return bool(folded) or tr is not None
