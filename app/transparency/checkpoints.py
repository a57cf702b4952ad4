"""Signed checkpoints of the stored tree: publish (sign, get cosignatures, store), read the latest (SPEC §13).

A checkpoint is published when the tree grew since the last one, at most every `interval_ms` (measured
against the latest stored checkpoint, so several API processes on one database share the rate) — or, when the
new entries hold a decision (a status change, a revocation, an admission), after only `PROMPT_MS`: a robot
or an auditor waits for the proof of a decision, not of evidence, and decisions are few beside the evidence,
so they can be published promptly without multiplying checkpoints by the evidence rate. The thread looks
every `POLL_MS`, so it also sees entries appended by other processes (the worker child, other API processes). The note is
signed over a *committed* tree size (the tree is written in the ledger's own transaction), submitted to the
witnesses, and stored with the cosignatures obtained; the database refuses a smaller size than the latest.
A crash anywhere in between loses nothing: the entries and tiles are committed, and the next checkpoint is
signed over the same or a larger tree, which every witness that saw the unstored one accepts as consistent.
"""

from __future__ import annotations

import logging
import threading
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from datetime import datetime, timezone
from typing import Any, Protocol

from sqlalchemy import text
from sqlalchemy.engine import Connection, Engine

from app.transparency import store
from app.transparency.checkpoint import Checkpoint, sign_checkpoint
from app.transparency.note import Signer

log = logging.getLogger("veriros.transparency")

_LATEST = text("SELECT size, root_hash, note, created_ms FROM tlog_checkpoints ORDER BY size DESC LIMIT 1")
# Entries after `after` that are not evidence (the first one is enough); read only over new seqs (see _pending).
_DECISION_AFTER = text("SELECT seq FROM ledger_entries WHERE seq > :after AND seq <= :size AND kind != 'evidence' "
                       "ORDER BY seq LIMIT 1")
PROMPT_MS = 50   # least time between two checkpoints when a decision waits for one
POLL_MS = 20     # how often the thread looks for new entries
_INSERT = text("INSERT INTO tlog_checkpoints (size, root_hash, origin, note, created_at, created_ms) "
               "VALUES (:size, :root_hash, :origin, :note, :created_at, :created_ms)")


class Submitter(Protocol):
    """What the checkpointer needs of the witness client (app.transparency.submit.WitnessSubmitter)."""

    def submit(self, note: str, consistency: Callable[[int, int], Sequence[bytes]]) -> Any: ...


@dataclass(frozen=True, slots=True)
class StoredCheckpoint:
    """A published checkpoint: its size and root, the note as served (with cosignatures), when it was made."""

    size: int
    root_hash: bytes
    note: str
    created_ms: int


def latest(conn: Connection) -> StoredCheckpoint | None:
    """The checkpoint with the largest size, or None before the first one."""
    row = conn.execute(_LATEST).fetchone()
    if row is None:
        return None
    return StoredCheckpoint(int(row[0]), bytes(row[1]), str(row[2]), int(row[3]))


def _rfc3339(ms: int) -> str:
    return datetime.fromtimestamp(ms / 1000, timezone.utc).strftime("%Y-%m-%dT%H:%M:%S.%fZ")


class Checkpointer:
    """Publishes checkpoints of the tree; `publish_if_due` is one step, `start` runs it on a thread.

    The thread wakes when this process appends to the ledger (`wake`) and otherwise every interval, which
    also picks up entries appended by other processes on the same database.
    """

    def __init__(self, engine: Engine, read_engine: Engine, signer: Signer, *, interval_ms: int = 500,
                 submitter: Submitter | None = None, clock: Callable[[], float] = time.time) -> None:
        self.engine = engine
        self.read_engine = read_engine
        self.signer = signer
        self.interval_ms = interval_ms
        self.submitter = submitter
        self.clock = clock
        self.published = 0
        self.problem: str | None = None
        self._wake = threading.Event()
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None
        self._lock = threading.Lock()
        self._scanned = 0   # every entry up to here was looked at for decisions (none pending among them)

    # ------------------------------------------------------------------------------------------------ one step

    def publish_if_due(self, *, force: bool = False) -> StoredCheckpoint | None:
        """Publish a checkpoint if the tree grew (or none exists yet) and the interval has passed.

        Returns the new checkpoint, or None when nothing was due. `force` ignores the interval (start-up).
        """
        with self._lock:
            now_ms = int(self.clock() * 1000)
            with self.read_engine.connect() as conn:
                size = store.tree_size(conn)
                last = latest(conn)
                if last is not None:
                    if size < last.size:
                        self._report(f"the tree has {size} leaves but checkpoint {last.size} was published: "
                                     "the database was rolled back or replaced; no checkpoint is signed")
                        return None
                    if size == last.size:
                        return None
                    since = now_ms - last.created_ms
                    if not force and since < self.interval_ms and (
                            since < PROMPT_MS or not self._decision_pending(conn, last.size, size)):
                        return None
                root = store.root_hash(conn, size)
            note = sign_checkpoint(Checkpoint(self.signer.name, size, root), self.signer)
            if self.submitter is not None:
                note = self.submitter.submit(note, self._consistency).note
            made = StoredCheckpoint(size, root, note, now_ms)
            with self.engine.connect() as conn, conn.begin():
                again = latest(conn)
                if again is not None and again.size >= size:
                    return None  # another process published this size or a larger one meanwhile
                conn.execute(_INSERT, {"size": size, "root_hash": root, "origin": self.signer.name, "note": note,
                                       "created_at": _rfc3339(now_ms), "created_ms": now_ms})
            self.published += 1
            self.problem = None
            return made

    def _decision_pending(self, conn: Connection, covered: int, size: int) -> bool:
        """Whether an entry in (covered, size] is a decision; looks at each new entry once."""
        after = max(covered, self._scanned)
        if after >= size:
            return False
        found = conn.execute(_DECISION_AFTER, {"after": after, "size": size}).fetchone()
        if found is None:
            self._scanned = size
            return False
        self._scanned = int(found[0]) - 1
        return True

    def _consistency(self, old_size: int, new_size: int) -> list[bytes]:
        with self.read_engine.connect() as conn:
            return store.consistency_proof(conn, old_size, new_size)

    def _report(self, problem: str) -> None:
        if problem != self.problem:
            log.error("transparency log: %s", problem)
        self.problem = problem

    # ------------------------------------------------------------------------------------------------ thread

    def wake(self) -> None:
        """Called after a ledger append in this process: look now rather than at the next poll."""
        self._wake.set()

    def start(self) -> Checkpointer:
        """Publish the first checkpoint now if none covers the tree, then keep publishing on a thread."""
        try:
            self.publish_if_due(force=True)
        except Exception:  # noqa: BLE001 - a failed first attempt is retried by the thread
            log.exception("transparency log: the first checkpoint failed; retrying")
        self._thread = threading.Thread(target=self._run, name="veriros-checkpointer", daemon=True)
        self._thread.start()
        return self

    def stop(self) -> None:
        self._stop.set()
        self._wake.set()
        if self._thread is not None:
            self._thread.join(timeout=10)
            self._thread = None

    def _run(self) -> None:
        poll = min(POLL_MS, self.interval_ms) / 1000
        while not self._stop.is_set():
            self._wake.wait(timeout=poll)
            if self._stop.is_set():
                return
            self._wake.clear()
            try:
                self.publish_if_due()
            except Exception:  # noqa: BLE001 - keep the log publishing after a transient storage error
                log.exception("transparency log: publishing a checkpoint failed")
                self._stop.wait(max(poll, 0.5))
                continue
            # At most one look per poll period however often appends wake it (a batch commit every few ms).
            self._stop.wait(poll)
