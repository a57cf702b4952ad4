"""Certificate status reads (SPEC §7): the stored status with expiry applied, and the policy state's text form."""

from __future__ import annotations

import json
import threading
from datetime import datetime
from typing import Any

from sqlalchemy.engine import Connection, Engine

from app.clock import SYSTEM, Clock
from app.db import sql
from app.errors import StorageUnavailable
from app.ledger import repository as repo
from app.ledger.facts import cert_meta, parse_db_time
from app.ledger.hashing import format_recorded_at
from app.ledger.models import StatusView, utc
from app.policy import rules
from app.policy.rules import CertificatePolicy


def stale_at(policy: CertificatePolicy, state: rules.CertState) -> str | None:
    due = rules.stale_deadline(policy, state)
    return None if due is None else format_recorded_at(due)


def state_text(state: rules.CertState) -> str:
    """The policy state as stored in `certificate_status.state`."""
    return json.dumps(rules.state_to_json(state), separators=(",", ":"), sort_keys=True)


def _since_for(stored_since: str, status: str, expires_at: datetime) -> str:
    return format_recorded_at(expires_at) if status == rules.EXPIRED else stored_since


def read_status(conn: Connection, cert_id: str, now: datetime | None = None) -> StatusView:
    """The certificate's status as of `now` (expiry computed here, SPEC §7), or NotFound."""
    now = now or SYSTEM.now()
    r = repo.status_for_query(conn, cert_id)
    if r is None:  # issued before the ledger existed (or NotFound): valid since issuance until evidence says more
        meta = cert_meta(conn, cert_id)
        r = (rules.VALID, None, None, format_recorded_at(meta.issued_at), meta.expires_at,
             repo.worker_cursor(conn)[0])
    status, reason, pid, since, expires_at, cursor = r
    exp = parse_db_time(expires_at)
    st, rs, p = rules.effective_status(status, reason, pid, exp, now)
    return StatusView(cert_id, st, rs, p, _since_for(since, st, exp), int(cursor))


def current_status(conn: Connection, cert_id: str, expires_at: datetime, now: datetime | None = None) -> str:
    """Just the status word, for certificate listings (expired applied)."""
    now = utc(now) if now is not None else SYSTEM.now()
    r = repo.status_for_query(conn, cert_id)
    if r is None:
        return rules.EXPIRED if now >= utc(expires_at) else rules.VALID
    return rules.effective_status(r[0], r[1], r[2], utc(expires_at), now)[0]


class StatusReader:
    """One long-lived read connection for status queries: no session, no pool checkout, no thread hop.

    Status reads are single indexed SELECTs in WAL mode (readers never wait for writers), cheap enough to run
    on the event loop; this is what lets the status endpoint serve thousands of requests a second.
    """

    def __init__(self, read_engine: Engine, clock: Clock = SYSTEM) -> None:
        self.engine = read_engine
        self.clock = clock
        self._lock = threading.Lock()
        self._raw: Any = None
        self._query = sql(read_engine.dialect, repo.STATUS_QUERY)

    def view(self, cert_id: str, now: datetime | None = None) -> StatusView:
        """The certificate's status view, or NotFound."""
        now = now or self.clock.now()
        with self._lock:
            if self._raw is None:
                self._raw = self.engine.raw_connection()
                if self.engine.dialect.name != "sqlite":
                    # One statement per read, each its own transaction: a connection held for the process's
                    # life must not sit idle inside a transaction (that would pin PostgreSQL's old row versions).
                    # Detached: changed so, it must never go back to the pool.
                    dbapi_conn = self._raw.dbapi_connection
                    self._raw.detach()
                    dbapi_conn.rollback()  # the pool's pre-ping may have begun a transaction
                    dbapi_conn.autocommit = True
            try:
                cur = self._raw.cursor()
                try:
                    cur.execute(self._query, (cert_id,))
                    rows = cur.fetchall()
                finally:
                    cur.close()
            except Exception as exc:
                # A broken connection (the server restarted) is dropped; the next read opens a fresh one. The
                # driver's own errors reach here unwrapped: a database error is storage trouble (503), not a bug.
                self._close()
                dbapi = self.engine.dialect.dbapi
                if dbapi is not None and isinstance(exc, (dbapi.OperationalError, dbapi.InterfaceError)):
                    raise StorageUnavailable(f"storage unavailable: {str(exc).strip().splitlines()[0]}") from exc
                raise
        if not rows:
            with self.engine.connect() as conn:
                return read_status(conn, cert_id, now)  # NotFound, or the slow path's answer
        status, reason, pid, since, expires_at, cursor = rows[0]
        exp = parse_db_time(expires_at)
        st, rs, p = rules.effective_status(status, reason, pid, exp, now)
        return StatusView(cert_id, st, rs, p, _since_for(since, st, exp), int(cursor))

    def stop(self) -> None:
        """Close the connection (it reopens on the next `view`)."""
        with self._lock:
            self._close()

    def _close(self) -> None:
        if self._raw is not None:
            raw, self._raw = self._raw, None
            try:
                raw.close()
            except Exception:  # noqa: BLE001 - closing a connection that already broke
                pass
