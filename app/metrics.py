"""Prometheus metrics, one registry per app instance (tests build many apps in one process).

Two kinds of series (SPEC §14):
* this process's request counters, fed by `app.accesslog.AccessLog` (HTTP by route template, admissions by
  decision, evidence tuples accepted / duplicate and batches refused as conflicts);
* the CA's state, read from the database at scrape time by `LedgerCollector` (status changes by status and
  reason, certificates by status, ledger head, worker lease and lag), so every API process reports the
  same numbers whichever of them did the work.
Plus the standard process, platform and GC collectors.
"""

from __future__ import annotations

import json
import threading
import time
from collections.abc import Iterator
from datetime import datetime
from typing import Any

from prometheus_client import (
    CollectorRegistry,
    Counter,
    Gauge,
    Histogram,
    PlatformCollector,
    ProcessCollector,
)
from prometheus_client.core import CounterMetricFamily, GaugeMetricFamily
from prometheus_client.gc_collector import GCCollector
from prometheus_client.registry import Collector
from sqlalchemy.engine import Engine

from app.db import run


class Metrics:
    def __init__(self) -> None:
        self.registry = CollectorRegistry()
        self.requests = Counter("veriros_http_requests_total", "HTTP requests by route and status",
                                ["method", "route", "status"], registry=self.registry)
        self.latency = Histogram("veriros_http_request_seconds", "HTTP request latency by route",
                                 ["method", "route"], registry=self.registry,
                                 buckets=(0.001, 0.0025, 0.005, 0.01, 0.025, 0.05, 0.1, 0.25, 0.5, 1, 2.5, 5, 10))
        self.admissions = Counter("veriros_admissions_total", "Admission and recertification decisions by this "
                                  "process", ["decision"], registry=self.registry)
        self.evidence_tuples = Counter("veriros_evidence_tuples_total", "Evidence tuples received by this process",
                                       ["result"], registry=self.registry)
        self.evidence_conflicts = Counter("veriros_evidence_conflicts_total", "Evidence batches refused with 409 "
                                          "(foreign pta_hash or a reused seq with other content)",
                                          registry=self.registry)
        self.ready = Gauge("veriros_ready_check", "Last /readyz result per check (1 ok, 0 failing)", ["check"],
                           registry=self.registry)
        ProcessCollector(registry=self.registry)
        PlatformCollector(registry=self.registry)
        GCCollector(registry=self.registry)
        self.ledger_collector: LedgerCollector | None = None

    def attach_database(self, engine: Engine) -> None:
        """Report the CA's state from this (read) engine at each scrape."""
        if self.ledger_collector is None:
            self.ledger_collector = LedgerCollector(engine)
            self.registry.register(self.ledger_collector)
        else:  # the app was started again (a new lifespan): same registry, new engine
            self.ledger_collector.engine = engine

    def observe_readiness(self, body: dict[str, Any]) -> None:
        for name, check in body.get("checks", {}).items():
            self.ready.labels(name).set(1 if check.get("ok") else 0)


def _epoch(text: Any) -> float | None:
    if not isinstance(text, str):
        return None
    try:
        return datetime.fromisoformat(text.replace("Z", "+00:00")).timestamp()
    except ValueError:
        return None


class LedgerCollector(Collector):
    """Series computed from the ledger and status tables; status changes are counted incrementally (each
    scrape reads only the entries appended since the last one, by primary key)."""

    def __init__(self, engine: Engine) -> None:
        self.engine = engine
        self._lock = threading.Lock()
        self._scanned = 0
        self._changes: dict[tuple[str, str], int] = {}

    def _scan(self, conn: Any) -> None:
        rows = run(conn, "SELECT seq, body FROM ledger_entries WHERE seq > ? AND kind IN "
                                    "('status', 'revocation') ORDER BY seq", (self._scanned,)).fetchall()
        for seq, body in rows:
            try:
                b = json.loads(body)
                key = (str(b.get("status")), str(b.get("reason")))
            except (ValueError, AttributeError):
                key = ("unknown", "unknown")
            self._changes[key] = self._changes.get(key, 0) + 1
            self._scanned = max(self._scanned, int(seq))

    def collect(self) -> Iterator[Any]:
        changes = CounterMetricFamily("veriros_status_changes", "Certificate status changes in the ledger, by new "
                                      "status and reason", labels=["status", "reason"])
        certs = GaugeMetricFamily("veriros_certificates", "Certificates by current status", labels=["status"])
        head = GaugeMetricFamily("veriros_ledger_head_seq", "Seq of the last ledger entry")
        lag = GaugeMetricFamily("veriros_worker_lag_entries", "Ledger entries the policy worker has not applied")
        lag_s = GaugeMetricFamily("veriros_worker_lag_seconds", "Age of the oldest entry the worker has not applied")
        lease = GaugeMetricFamily("veriros_worker_lease_held", "1 when some worker holds an unexpired lease")
        try:
            with self._lock, self.engine.connect() as conn:
                head_seq = run(conn, "SELECT MAX(seq) FROM ledger_entries").scalar() or 0
                if head_seq < self._scanned:  # a restored or replaced database: count again from the start
                    self._scanned, self._changes = 0, {}
                self._scan(conn)
                by_status = run(conn, "SELECT status, COUNT(*) FROM certificate_status GROUP BY status"
                                                 ).fetchall()
                w = run(conn, "SELECT cursor, holder, lease_until FROM policy_worker WHERE id = 1").first()
                cursor = int(w[0]) if w else 0
                oldest = run(conn, "SELECT recorded_at FROM ledger_entries WHERE seq = ?",
                                              (cursor + 1,)).scalar() if head_seq > cursor else None
                now = time.time()
                for (st, reason), n in sorted(self._changes.items()):
                    changes.add_metric([st, reason], n)
                for st, n in by_status:
                    certs.add_metric([str(st)], n)
                head.add_metric([], head_seq)
                lag.add_metric([], head_seq - cursor)
                t = _epoch(oldest)
                lag_s.add_metric([], max(0.0, now - t) if t is not None else 0.0)
                lease.add_metric([], 1 if w is not None and w[1] is not None and float(w[2]) >= now else 0)
        except Exception:  # noqa: BLE001 - a scrape during a storage fault reports what it has, never a 500
            return
        yield from (changes, certs, head, lag, lag_s, lease)
