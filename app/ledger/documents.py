"""Signed documents for relying parties and auditors (SPEC §6, §7): status, revocation list, ledger head,
and the ledger itself as JSON lines.
"""

from __future__ import annotations

from collections.abc import Iterator
from datetime import datetime, timedelta
from typing import Any

from sqlalchemy.engine import Connection, Engine

from app import jsonio
from app.certs import jws
from app.certs.jws import SigningKeySource
from app.clock import SYSTEM, Clock
from app.ledger import repository as repo
from app.ledger.facts import LRU
from app.ledger.hashing import VerifyResult, format_recorded_at, parse_recorded_at
from app.ledger.models import StatusView

STATUS_CACHE_S = 1.0


class StatusDocuments:
    """Signed status documents, each reused for up to STATUS_CACHE_S seconds (per key store and view)."""

    def __init__(self, keystore: SigningKeySource, ttl_s: int, clock: Clock = SYSTEM, size: int = 20000) -> None:
        self.keystore = keystore
        self.ttl_s = ttl_s
        self.clock = clock
        self._cache = LRU(size)
        self._latest = LRU(size)       # view -> the last document signed for it, whatever its log proof
        self._encoded = LRU(size)      # id(document) -> (document, its JSON bytes)

    def encoded(self, doc: dict[str, Any]) -> bytes:
        """`jsonio.dumps_bytes(doc)`, encoded once per document (a fresh one is answered many times a second)."""
        got = self._encoded.get(id(doc))
        if got is not None and got[0] is doc:   # the entry keeps `doc` alive, so its id is not reused meanwhile
            data: bytes = got[1]
            return data
        data = jsonio.dumps_bytes(doc)
        self._encoded.put(id(doc), (doc, data))
        return data

    def recent_with_proof(self, view: StatusView) -> dict[str, Any] | None:
        """The document last signed for `view`, if it carries a log proof and is younger than STATUS_CACHE_S.

        Lets a status query skip looking up the proof while the document is fresh: the same view (status,
        reason, property, `since`, `evaluated_through`) has the same ledger entry behind it, so the proof is
        still that entry's, against a checkpoint at most STATUS_CACHE_S older than the newest. A document
        without a proof is not reused this way: the proof is served as soon as a checkpoint covers the entry.
        """
        if view.status == "expired":
            # An expired view ignores the stored status, so a later entry (a timer after expiry) can leave the
            # view unchanged while the entry behind it moves on: look the proof up each time.
            return None
        cached = self._latest.get(view)
        if (cached is not None and cached[1]["log"] is not None
                and self.clock.monotonic() - cached[0] < STATUS_CACHE_S):
            doc: dict[str, Any] = cached[1]
            return doc
        return None

    def document(self, view: StatusView, log: dict[str, Any] | None = None) -> dict[str, Any]:
        """The signed document for `view` (a cached copy while it is younger than STATUS_CACHE_S).

        `log` is the transparency-log proof of the entry behind the status (SPEC §13), signed with the rest.
        """
        mono = self.clock.monotonic()
        key = (view, None if log is None else (log["entry_seq"], log["checkpoint"]))
        cached = self._cache.get(key)
        if cached is not None and mono - cached[0] < STATUS_CACHE_S:
            doc: dict[str, Any] = cached[1]
            return doc
        doc = status_document(view, self.keystore, self.ttl_s, self.clock.now(), log=log)
        self._cache.put(key, (mono, doc))
        self._latest.put(view, (mono, doc))
        return doc


def status_document(view: StatusView, keystore: SigningKeySource, ttl_s: int,
                    now: datetime | None = None, *, log: dict[str, Any] | None = None) -> dict[str, Any]:
    """The signed OCSP-style status (SPEC §7): the fields plus `jws` over exactly those fields.

    Signed anew on each call; `StatusDocuments` reuses one for a short while, as OCSP responders pre-produce.
    """
    now = now or SYSTEM.now()
    since = parse_recorded_at(view.since) if isinstance(view.since, str) else None
    if since is not None and since > now:  # `since` (another process's clock) never after `produced_at`
        now = since
    fields: dict[str, Any] = {
        "certificate_id": view.certificate_id, "status": view.status, "reason": view.reason,
        "property_id": view.property_id, "since": view.since, "evaluated_through": view.evaluated_through,
        "produced_at": format_recorded_at(now), "next_update": format_recorded_at(now + timedelta(seconds=ttl_s)),
        "log": log,
    }
    return {**fields, "jws": jws.sign(fields, typ=jws.TYP_STATUS, keystore=keystore)}


def revocation_document(conn: Connection, since: int, limit: int, keystore: SigningKeySource, ttl_s: int,
                        now: datetime | None = None) -> dict[str, Any]:
    """Signed list of revocations after ledger seq `since`, oldest first; `next_since` continues it."""
    now = now or SYSTEM.now()
    revs = repo.revocations(conn, since, limit)
    head = repo.head(conn)  # same read transaction: the head this list is complete up to
    fields: dict[str, Any] = {
        "revocations": [{"certificate_id": r.certificate_id, "reason": r.reason, "revoked_at": r.revoked_at,
                         "ledger_seq": r.ledger_seq} for r in revs],
        "next_since": revs[-1].ledger_seq if revs else since,
        "ledger_head": {"seq": head.seq, "hash": head.hash},
        "produced_at": format_recorded_at(now), "next_update": format_recorded_at(now + timedelta(seconds=ttl_s)),
    }
    return {**fields, "jws": jws.sign(fields, typ=jws.TYP_REVOCATIONS, keystore=keystore)}


def head_document(conn: Connection, keystore: SigningKeySource, now: datetime | None = None) -> dict[str, Any]:
    """The signed ledger head `{"seq", "hash", "produced_at"}`."""
    h = repo.head(conn)
    fields: dict[str, Any] = {"seq": h.seq, "hash": h.hash, "produced_at": format_recorded_at(now or SYSTEM.now())}
    return {**fields, "jws": jws.sign(fields, typ=jws.TYP_LEDGER_HEAD, keystore=keystore)}


def verify_ledger(conn: Connection) -> VerifyResult:
    """Recompute the whole chain from the stored rows."""
    return repo.verify(conn)


def entry_lines(engine: Engine, from_seq: int, limit: int, page: int = 5000) -> Iterator[bytes]:
    """Ledger entries as JSON lines (the hashed fields plus `hash`), read in pages."""
    nxt, left = from_seq, limit
    with engine.connect() as conn:
        while left > 0:
            rows = repo.read_range(conn, nxt, min(page, left))
            conn.rollback()
            for e in rows:
                yield (e.to_json_line() + "\n").encode("utf-8")
            if len(rows) < min(page, left):
                return
            left -= len(rows)
            nxt = rows[-1].seq + 1
