"""Certificate facts the ledger needs (robot, PTA hash, policy, property kinds), read once and cached.

Certificates never change after issuance, so a cache never goes stale; each `Ledger` (one per database) and
each worker holds its own `CertFacts`, so several databases in one process (tests) never mix.
"""

from __future__ import annotations

import threading
from collections import OrderedDict
from collections.abc import Mapping
from dataclasses import dataclass
from datetime import datetime
from typing import Any

from sqlalchemy.engine import Connection, Engine

from app import jsonio
from app.db import run
from app.errors import NotFound
from app.ledger.models import utc
from app.policy.rules import CertificatePolicy


def parse_db_time(v: Any) -> datetime:
    """A DateTime column as SQLite stores it (naive UTC text) or as SQLAlchemy returns it."""
    if isinstance(v, datetime):
        return utc(v)
    return utc(datetime.fromisoformat(str(v)))


@dataclass(frozen=True)
class CertMeta:
    """The immutable facts of a certificate that ingestion and the policy need (cached per process)."""

    id: str
    robot_id: str
    pta_hash: str
    config_sha256: str | None
    issued_at: datetime
    expires_at: datetime
    policy: CertificatePolicy
    kinds: Mapping[str, str]                 # property id -> deadlines | stl | probabilistic
    deadline_jobs: Mapping[str, frozenset[str]]
    supersedes: str | None = None            # the certificate this one was recertified from


class LRU:
    """A small thread-safe least-recently-used map."""

    def __init__(self, size: int) -> None:
        self.size = size
        self._d: OrderedDict[Any, Any] = OrderedDict()
        self._lock = threading.Lock()

    def get(self, key: Any) -> Any:
        with self._lock:
            v = self._d.get(key)
            if v is not None:
                self._d.move_to_end(key)
            return v

    def put(self, key: Any, value: Any) -> None:
        with self._lock:
            self._d[key] = value
            self._d.move_to_end(key)
            while len(self._d) > self.size:
                self._d.popitem(last=False)


def meta_from_row(cert_id: str, robot_id: str, pta_hash: str, config_sha256: str | None, issued_at: Any,
                  expires_at: Any, payload_json: str) -> CertMeta:
    """The facts of one `certificates` row."""
    payload = jsonio.loads(payload_json)
    props = payload.get("properties") or {}
    kinds: dict[str, str] = {}
    jobs: dict[str, frozenset[str]] = {}
    for p in props.get("timing") or []:
        kinds[p["id"]] = p.get("kind", "deadlines")
        if kinds[p["id"]] == "deadlines":
            jobs[p["id"]] = frozenset(p.get("jobs") or [j["id"] for j in props["schedulability"]["jobs"]])
    for p in props.get("probabilistic") or []:
        kinds[p["id"]] = "probabilistic"
    supersedes = payload.get("supersedes")
    return CertMeta(cert_id, robot_id, pta_hash, config_sha256, parse_db_time(issued_at),
                    parse_db_time(expires_at), CertificatePolicy.from_payload(payload), kinds, jobs,
                    supersedes if isinstance(supersedes, str) else None)


def cert_meta(conn: Connection, cert_id: str) -> CertMeta:
    """The certificate's facts read from its row (uncached), or NotFound."""
    rows = run(conn, "SELECT id, robot_id, pta_hash, config_sha256, issued_at, expires_at, payload_json "
                                "FROM certificates WHERE id = ?", (cert_id,)).fetchall()
    if not rows:
        raise NotFound(f"no certificate {cert_id}", field="id")
    return meta_from_row(*rows[0])


class CertFacts:
    """A cache of certificate facts for one database (certificates never change after issuance)."""

    def __init__(self, size: int = 20000) -> None:
        self._lru = LRU(size)

    def get(self, conn: Connection, cert_id: str) -> CertMeta:
        """The facts, from the cache or read on `conn`; NotFound for an unknown id."""
        m: CertMeta | None = self._lru.get(cert_id)
        if m is None:
            m = cert_meta(conn, cert_id)
            self._lru.put(cert_id, m)
        return m

    def get_from(self, engine: Engine, cert_id: str) -> CertMeta:
        """`get`, opening a read connection on `engine` only on a cache miss."""
        m: CertMeta | None = self._lru.get(cert_id)
        if m is not None:
            return m
        with engine.connect() as conn:
            return self.get(conn, cert_id)

    def many(self, conn: Connection, cert_ids: set[str]) -> dict[str, CertMeta]:
        """`get` for each id."""
        return {cid: self.get(conn, cid) for cid in cert_ids}
