"""The policy worker: applies app/policy/rules.py to the ledger in ledger order, exactly once (SPEC §7).

Each pass reads the entries after the durable cursor (a read snapshot), folds the evidence of each certificate
into its stored policy state, and then, in ONE write transaction (under the write lock: BEGIN IMMEDIATE on
SQLite, the advisory lock on PostgreSQL), appends the status-change entries, stores the new states and
statuses, and advances the cursor. A crash before that commit leaves
nothing behind and the pass is redone from the same cursor and the same states; after it, nothing is redone.
So the statuses after any crash are those of an uninterrupted run.

One worker per database: the `policy_worker` row holds a lease (holder id, expiry). A worker works only while
it holds the lease and renews it every `lease_s / 3`; others wait and take over once it lapses (a stopped
worker releases it at once), once its holder is a dead process on this host, or once it has not been renewed
for `lease_s` on the waiting worker's monotonic clock. No wall clock decides (a step of the clock can
neither keep a dead lease alive nor end a live one; see app/leases.py); the worker's own belief that it holds
the lease is on its monotonic clock too. The write transaction re-checks holder and cursor, so even a worker that lost
its lease while computing cannot commit a stale pass. Status rows carry a version: a manual revocation that
lands between the read and the write makes the pass roll back and recompute.

Several API processes can share one database: run the worker in one of them (`veriros serve`, the default)
or alone (`veriros worker`), and start the others with `--no-worker`; even if several run it, the lease
keeps exactly one active.
"""

from __future__ import annotations

import json
import logging
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass
from datetime import datetime, timezone

from sqlalchemy.engine import Connection, Engine

from app import leases
from app.clock import SYSTEM, Clock
from app.ledger import repository as repo
from app.ledger.facts import CertFacts, CertMeta
from app.ledger.hashing import LedgerEntry, format_recorded_at
from app.ledger.ingest import KIND_EVIDENCE, AppendListeners
from app.ledger.models import StoredStatus
from app.ledger.status import state_text
from app.ledger.transitions import apply_transitions, evidence_observation
from app.policy import rules
from app.policy.rules import Observation, Transition

log = logging.getLogger("veriros.worker")


class _Retry(Exception):
    """The pass raced with another writer (lease lost, cursor moved, status row changed): recompute it."""


@dataclass
class PassResult:
    entries: int = 0
    transitions: int = 0


def observation(entry: LedgerEntry, *, with_time: bool) -> Observation:
    """An evidence entry as the policy sees it (wall-clock receipt time only when staleness needs it)."""
    return evidence_observation(entry, with_time=with_time)


class PolicyWorker:
    """Run `run_once` in a loop on a daemon thread (`start`/`stop`), or call it directly (tests, CLI)."""

    def __init__(self, engine: Engine, read_engine: Engine | None = None, *, poll_s: float = 0.02,
                 lease_s: float = 10.0, batch: int = 5000, timer_every_s: float = 1.0, holder: str | None = None,
                 clock: Clock = SYSTEM, listeners: AppendListeners | None = None,
                 facts: CertFacts | None = None) -> None:
        self.engine = engine
        self.facts = facts if facts is not None else CertFacts()
        self.listeners = listeners if listeners is not None else AppendListeners()
        self.read_engine = read_engine or engine
        self.poll_s = poll_s
        self.lease_s = lease_s
        self.batch = batch
        self.timer_every_s = timer_every_s
        self.holder = holder or str(leases.this_process())
        self.clock = clock
        self._seen: tuple[str | None, float, str | None] | None = None  # the other holder's row, as last read
        self._seen_since = 0.0  # when (monotonic) it was first read unchanged
        self._wake = threading.Event()
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None
        self._lease_until = 0.0
        self._next_timer = 0.0
        self._unregister: Callable[[], None] | None = None
        self._progress = threading.Condition()
        self.passes = 0

    # ------------------------------------------------------------------------------------------------ lifecycle

    def start(self) -> "PolicyWorker":
        self._unregister = self.listeners.add(self.notify)
        self._thread = threading.Thread(target=self._loop, name="veriros-policy-worker", daemon=True)
        self._thread.start()
        return self

    def notify(self) -> None:
        """Wake the loop now (called in-process after each committed append)."""
        self._wake.set()

    def request_stop(self) -> None:
        """Ask the loop to finish its pass and return (safe from a signal handler)."""
        self._stop.set()
        self._wake.set()

    def stop(self, timeout: float = 10.0) -> None:
        self._stop.set()
        self._wake.set()
        if self._thread is not None:
            self._thread.join(timeout)
        if self._unregister is not None:
            self._unregister()
        try:
            with self.engine.begin() as conn:
                repo.release_lease(conn, self.holder)
        except Exception:  # noqa: BLE001 - shutting down; the lease lapses by itself
            log.warning("could not release the worker lease", exc_info=True)
        self._lease_until = 0.0

    def run_forever(self) -> None:
        """Run in the calling thread until `stop` (from a signal handler) is called."""
        self._unregister = self.listeners.add(self.notify)
        self._loop()

    def _loop(self) -> None:
        log.info("policy worker %s started", self.holder)
        while not self._stop.is_set():
            try:
                res = self.run_once()
            except Exception:  # noqa: BLE001 - keep the worker alive; the pass is redone
                log.exception("policy worker pass failed; retrying")
                res = PassResult()
                self._stop.wait(0.5)
            with self._progress:
                self._progress.notify_all()
            if res.entries == 0:
                self._wake.wait(self.poll_s if self.has_lease() else min(1.0, self.lease_s / 3))
                self._wake.clear()
        log.info("policy worker %s stopped", self.holder)

    # ------------------------------------------------------------------------------------------------ lease

    def wait_for(self, seq: int, timeout: float = 10.0) -> bool:
        """Block until the running loop has applied the ledger up to `seq` (False after `timeout` seconds).

        For callers that must read a status after posting (tests, tools): it waits on the loop's own progress
        signal instead of polling.
        """
        deadline = time.monotonic() + timeout
        with self._progress:
            while True:
                with self.read_engine.connect() as conn:
                    if repo.worker_cursor(conn)[0] >= seq:
                        return True
                left = deadline - time.monotonic()
                if left <= 0 or self._thread is None or not self._thread.is_alive():
                    return False
                self._progress.wait(left)

    def _now_s(self) -> float:
        return self.clock.now().timestamp()

    def has_lease(self) -> bool:
        """Whether this worker holds the lease (by its monotonic clock)."""
        return self.clock.monotonic() < self._lease_until

    def ensure_lease(self) -> bool:
        """Take or renew the lease when a third of it has passed; True while this worker holds it."""
        mono = self.clock.monotonic()
        if mono < self._lease_until - 2 * self.lease_s / 3:
            return True
        now = self._now_s()
        heartbeat = format_recorded_at(datetime.fromtimestamp(now, timezone.utc))
        with self.engine.begin() as conn:
            # `now=0`: never judge another holder's expiry by this host's wall clock (lease_until is only
            # informational); a lapsed lease is one nobody renewed, see _may_take_over.
            ok = repo.try_lease(conn, self.holder, 0.0, now + self.lease_s, heartbeat)
            if not ok:
                row = leases.lease_row(conn)
                if self._may_take_over(row, mono):
                    ok = leases.take_over(conn, self.holder, row, now + self.lease_s, heartbeat)
        self._lease_until = mono + self.lease_s if ok else 0.0
        if ok:
            self._seen = None
        return ok

    def _may_take_over(self, row: tuple[str | None, float, str | None], mono: float) -> bool:
        """Whether another holder's unexpired-looking lease is in fact dead (see the module docstring)."""
        if leases.holder_is_dead(row[0]):
            log.warning("worker lease holder %s is a dead process on this host; taking over", row[0])
            return True
        if row != self._seen:
            self._seen, self._seen_since = row, mono
            return False
        if mono - self._seen_since >= self.lease_s:
            log.warning("worker lease holder %s has not renewed for %.0f s (monotonic); taking over", row[0],
                        mono - self._seen_since)
            return True
        return False

    # ------------------------------------------------------------------------------------------------ passes

    def run_once(self) -> PassResult:
        """One pass: lease, one batch of entries, and (when caught up) the stale-evidence timers."""
        for _ in range(20):
            if not self.ensure_lease():
                return PassResult()
            try:
                res = self._evidence_pass()
                # Timers run on their own schedule, backlog or not: under steady evidence from other robots a
                # silent robot's certificate must still turn stale (SPEC §7).
                if self._now_s() >= self._next_timer:
                    res.transitions += self._timer_pass()
                    self._next_timer = self._now_s() + self.timer_every_s
                self.passes += 1
                return res
            except _Retry:
                continue
        raise RuntimeError("policy worker pass kept racing with other writers")

    def drain(self, timeout: float = 30.0) -> int:
        """Run passes until the cursor reaches the head (tests and the CLI); returns entries applied."""
        total = 0
        deadline = time.monotonic() + timeout
        while time.monotonic() < deadline:
            res = self.run_once()
            total += res.entries
            if res.entries == 0 and self.has_lease():
                with self.read_engine.connect() as conn:
                    if repo.worker_cursor(conn)[0] >= repo.head(conn).seq:
                        return total
        raise TimeoutError("policy worker did not catch up in time")

    def _evidence_pass(self) -> PassResult:
        with self.read_engine.connect() as rc:
            cursor, holder, _ = repo.worker_cursor(rc)
            entries = repo.read_range(rc, cursor + 1, self.batch)
            if not entries:
                return PassResult()
            cert_ids = {e.certificate_id for e in entries if e.kind == KIND_EVIDENCE and e.certificate_id}
            stored = repo.load_statuses(rc, sorted(cert_ids))
            metas = self.facts.many(rc, cert_ids)
            rc.rollback()
        states: dict[str, rules.CertState] = {}
        for cid in cert_ids:
            s = stored.get(cid)
            states[cid] = (rules.state_from_json(json.loads(s.state_json)) if s is not None
                           else rules.initial_state(metas[cid].issued_at))
        pending: dict[str, list[Transition]] = {cid: [] for cid in cert_ids}
        for e in entries:
            if e.kind != KIND_EVIDENCE or e.certificate_id is None:
                continue
            if e.seq <= states[e.certificate_id].applied_through:
                continue  # folded in already, by a manual revocation ahead of this pass
            meta = metas[e.certificate_id]
            obs = observation(e, with_time=meta.policy.stale_after_s is not None)
            states[e.certificate_id], tr = rules.observe(meta.policy, states[e.certificate_id], obs)
            if tr is not None:
                pending[e.certificate_id].append(tr)
        last = entries[-1].seq
        n_tr = sum(len(v) for v in pending.values())
        with self.engine.connect() as wc:
            with wc.begin():
                self._fence(wc, cursor)
                before = repo.head(wc).seq
                recorded_at = format_recorded_at(self.clock.now())
                updates: list[tuple[StoredStatus, int, str | None]] = []
                for cid in sorted(cert_ids):
                    old = stored.get(cid)
                    if old is None:
                        old = self._insert_missing(wc, cid, metas[cid], entries[0])
                    row, stale_at = apply_transitions(wc, old, metas[cid].policy, states[cid], pending[cid],
                                                              recorded_at)
                    updates.append((row, old.version, stale_at))
                if not repo.update_statuses(wc, updates):
                    raise _Retry()
                # The worker's own entries need no policy: skip past them when nothing else arrived meanwhile.
                repo.set_cursor(wc, repo.head(wc).seq if before == last else last)
        return PassResult(len(entries), n_tr)

    def _fence(self, wc: Connection, cursor: int) -> None:
        """Inside the write transaction: still our lease (renewed here) and nobody moved the cursor."""
        now = self._now_s()
        if not repo.try_lease(wc, self.holder, 0.0, now + self.lease_s,
                              format_recorded_at(datetime.fromtimestamp(now, timezone.utc))):
            self._lease_until = 0.0
            raise _Retry()
        self._lease_until = self.clock.monotonic() + self.lease_s
        if repo.worker_cursor(wc)[0] != cursor:
            raise _Retry()

    def _insert_missing(self, wc: Connection, cid: str, meta: CertMeta, at: LedgerEntry) -> StoredStatus:
        """A certificate without a status row (issued before the ledger existed): start it as valid."""
        s = StoredStatus(cid, rules.VALID, None, None, at.recorded_at, at.seq,
                         state_text(rules.initial_state(meta.issued_at)), 0)
        repo.insert_status(wc, s, None)
        return s

    def _timer_pass(self) -> int:
        now = self.clock.now()
        with self.read_engine.connect() as rc:
            due = repo.due_stale(rc, format_recorded_at(now), 500)
            if not due:
                return 0
            cursor = repo.worker_cursor(rc)[0]
            metas = self.facts.many(rc, {d.certificate_id for d in due})
            rc.rollback()
        n = 0
        with self.engine.connect() as wc:
            with wc.begin():
                self._fence(wc, cursor)
                # A certificate with evidence not yet applied is left to the evidence pass: it may refresh it.
                busy = repo.with_evidence_after(wc, cursor, [d.certificate_id for d in due])
                recorded_at = format_recorded_at(now)
                updates = []
                for old in due:
                    if old.certificate_id in busy:
                        continue
                    meta = metas[old.certificate_id]
                    state = rules.state_from_json(json.loads(old.state_json))
                    state, tr = rules.check_stale(meta.policy, state, now)
                    row, stale_at = apply_transitions(wc, old, meta.policy, state, [tr] if tr else [],
                                                              recorded_at)
                    updates.append((row, old.version, stale_at))
                    n += tr is not None
                if not repo.update_statuses(wc, updates):
                    raise _Retry()
        return n
