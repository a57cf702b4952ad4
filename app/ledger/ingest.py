"""Storing evidence (SPEC §6): group commit of validated batches, and the in-process append notifications."""

from __future__ import annotations

import threading
import uuid
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass, field
from typing import Any

from sqlalchemy.engine import Connection, Engine

from app.clock import SYSTEM, Clock
from app.db import storage_unavailable
from app.errors import Conflict, InternalError
from app.ledger import repository as repo
from app.ledger.evidence import PreparedTuple, with_actor, without_actor
from app.ledger.facts import CertMeta
from app.ledger.hashing import LedgerEntry, format_recorded_at
from app.ledger.models import IngestResult, LedgerHead

KIND_EVIDENCE = "evidence"


class AppendListeners:
    """In-process wake-ups (the policy worker's) called after each committed append."""

    def __init__(self) -> None:
        self._fns: list[Callable[[], None]] = []
        self._lock = threading.Lock()

    def add(self, fn: Callable[[], None]) -> Callable[[], None]:
        """Register `fn`; returns a function that unregisters it."""
        with self._lock:
            self._fns.append(fn)

        def unregister() -> None:
            with self._lock:
                if fn in self._fns:
                    self._fns.remove(fn)
        return unregister

    def notify(self) -> None:
        """Call every registered function (after a commit that appended entries)."""
        with self._lock:
            fns = list(self._fns)
        for fn in fns:
            fn()


@dataclass(eq=False)
class Batch:
    """One request's validated tuples on their way into a group commit, and what became of them."""

    meta: CertMeta
    prepared: list[PreparedTuple]
    actor: Mapping[str, Any] | None = None
    stored: list[str] = field(init=False)  # the ledger bodies (tuple + actor): built before the lock is taken
    size: int = field(init=False)  # characters of those bodies: the batch's share of its group's one message
    result: IngestResult | None = None
    error: BaseException | None = None
    done: bool = False

    def __post_init__(self) -> None:
        self.stored = [with_actor(p.body_text, self.actor) for p in self.prepared]
        self.size = sum(len(b) for b in self.stored)


def store_batches(conn: Connection, jobs: Sequence[Batch], recorded_at: str) -> None:
    """Inside the write transaction: drop retries, refuse reused seqs (before writing anything), append, index.

    Each batch is judged on its own against what is stored and what earlier batches of the group accepted, so
    a conflict refuses only its batch (`job.error`); the accepted tuples of all batches are then appended as
    one run of entries: one existing-evidence query, one head read, one insert per table and one tree update
    for the whole group, which is what the group holds the write lock for. Stored bodies carry the poster as
    `actor`; a retry is compared without it, so the same tuple resent with another token of the same robot is
    a duplicate, not a conflict."""
    existing = repo.existing_evidence_many(conn, [(j.meta.id, [p.robot_seq for p in j.prepared]) for j in jobs])
    taken = {key: without_actor(text) for key, text in existing.items()}
    accepted: list[tuple[Batch, list[int], int]] = []  # job, indexes of its new tuples, its duplicates
    for job in jobs:
        cid = job.meta.id
        seen: dict[int, str] = {}
        new: list[int] = []
        duplicates = 0
        try:
            for i, p in enumerate(job.prepared):
                before = seen.get(p.robot_seq, taken.get((cid, p.robot_seq)))
                if before is not None:
                    if before != p.body_text:
                        raise Conflict(f"tuples[{i}].seq {p.robot_seq} is already taken by a tuple with different "
                                       "content; nothing stored", field=f"tuples[{i}].seq")
                    duplicates += 1
                    continue
                seen[p.robot_seq] = p.body_text
                new.append(i)
        except Conflict as exc:
            job.error = exc
            continue
        taken.update(((cid, rseq), text) for rseq, text in seen.items())
        accepted.append((job, new, duplicates))
    rows = [(job, i) for job, new, _ in accepted for i in new]

    def index(entries: list[LedgerEntry]) -> None:
        repo.insert_evidence_index(conn, [(job.meta.id, job.prepared[i].robot_seq, e.seq)
                                          for (job, i), e in zip(rows, entries)])

    entries = repo.append(conn, [(KIND_EVIDENCE, job.meta.id, job.stored[i]) for job, i in rows], recorded_at,
                          then=index)
    final = LedgerHead(entries[-1].seq, entries[-1].hash) if entries else repo.head(conn)
    at = 0
    for job, new, duplicates in accepted:
        at += len(new)
        own = LedgerHead(entries[at - 1].seq, entries[at - 1].hash) if new else final
        job.result = IngestResult(len(new), duplicates, own)


class GroupCommitter:
    """Group commit: concurrent batches share one write transaction and one fsync.

    Leader/follower: a request whose batch arrives while a commit is running waits; when that commit ends, the
    first waiter leads the next transaction with every batch queued by the time it holds the write lock. Each
    batch is checked (retries, reused seqs) before any of its rows are written, so a conflict in one batch
    refuses that batch only; a failed commit fails every batch of the group, and none of them was answered
    before it.
    """

    MAX_GROUP = 64
    # A group's bodies travel to PostgreSQL as one array parameter, and a server message is capped at 1 GB:
    # past this many stored bytes a group closes (the batch that would cross it waits for the next one).
    MAX_GROUP_BYTES = 256 * 1024 * 1024

    def __init__(self, engine: Engine, listeners: AppendListeners | None = None, clock: Clock = SYSTEM) -> None:
        self.engine = engine
        self.listeners = listeners or AppendListeners()
        self.clock = clock
        self._cond = threading.Condition()
        self._pending: list[Batch] = []
        self._leading = False
        self.commits = 0
        self.batches = 0

    def submit(self, meta: CertMeta, prepared: list[PreparedTuple],
               actor: Mapping[str, Any] | None = None) -> IngestResult:
        """Store a validated batch durably (with whatever batches arrive meanwhile); retries are counted."""
        job = Batch(meta, prepared, actor)
        with self._cond:
            self._pending.append(job)
            while self._leading and not job.done:
                self._cond.wait()
            lead = not job.done
            if lead:
                self._leading = True
        if lead:
            group: list[Batch] = []  # filled once taken, so the finally below releases it even if _run raises
            try:
                self._run(job, group)
            finally:
                with self._cond:
                    self._leading = False
                    for j in group:
                        j.done = True
                    self._cond.notify_all()
        if job.error is not None:
            raise job.error
        assert job.result is not None
        return job.result

    @property
    def queued(self) -> int:
        """Batches waiting for a transaction (the one being led is not counted once it took them)."""
        with self._cond:
            return len(self._pending)

    def _take(self, leader: Batch, into: list[Batch]) -> None:
        """Move the leader's batch and the oldest others (up to MAX_GROUP, MAX_GROUP_BYTES) into `into`.

        The leader's own batch always goes first: any waiter may win the wake-up, and a leader whose batch was
        left queued would return without an answer."""
        with self._cond:
            rest = [b for b in self._pending if b is not leader]
            into.append(leader)
            size = leader.size
            while rest and len(into) < self.MAX_GROUP and size + rest[0].size <= self.MAX_GROUP_BYTES:
                size += rest[0].size
                into.append(rest.pop(0))
            self._pending = rest

    def _run(self, leader: Batch, group: list[Batch]) -> None:
        """Lead one transaction, for the batches it moves into `group`.

        The group is taken once the write lock is held, not before: while another process's transaction
        holds the lock, the batches that arrive here join this one instead of waiting for the next, so
        processes that take turns at the lock still commit big groups."""
        try:
            with self.engine.connect() as conn:
                with conn.begin():  # BEGIN IMMEDIATE: the head is read under the lock
                    self._take(leader, group)
                    store_batches(conn, group, format_recorded_at(self.clock.now()))
        except BaseException as exc:  # noqa: BLE001 - every batch of the group learns the commit failed
            if not group:  # failed before it held the lock: fail what would have been this group
                self._take(leader, group)
            for job in group:
                job.result = None
                job.error = job.error if isinstance(job.error, Conflict) else _shared_error(exc)
            return
        self.commits += 1
        self.batches += len(group)
        if any(j.result is not None and j.result.accepted for j in group):
            self.listeners.notify()


def _shared_error(exc: BaseException) -> BaseException:
    """A fresh exception per waiting request (one instance must not be raised in several threads).

    Lock timeout, a busy write lock, lost or refused connection (also lost inside the transaction, seen when
    the database restarted under load), no pooled connection free in time, a read-only standby: the database
    is unavailable for now (503 with Retry-After); a batch whose commit was lost is a duplicate when the client
    retries it. Anything else is a bug (500 with an error id)."""
    unavailable = storage_unavailable(exc)
    if unavailable is not None:
        return unavailable
    return InternalError(f"evidence commit failed: {type(exc).__name__}", error_id=uuid.uuid4().hex)
