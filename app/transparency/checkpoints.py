"""Signed checkpoints of the stored tree: publish (sign, get cosignatures, store), read the latest (SPEC §13).

A checkpoint is published when the tree grew since the last one, at most every `interval_ms` (measured
against the latest stored checkpoint, so several API processes on one database share the rate). The note is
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
                if not force and now_ms - last.created_ms < self.interval_ms:
                    return None
            with self.read_engine.connect() as conn:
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

    def _consistency(self, old_size: int, new_size: int) -> list[bytes]:
        with self.read_engine.connect() as conn:
            return store.consistency_proof(conn, old_size, new_size)

    def _report(self, problem: str) -> None:
        if problem != self.problem:
            log.error("transparency log: %s", problem)
        self.problem = problem

    # ------------------------------------------------------------------------------------------------ thread

    def wake(self) -> None:
        """Called after a ledger append: publish as soon as the interval allows."""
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
        interval = self.interval_ms / 1000
        while not self._stop.is_set():
            self._wake.wait(timeout=interval)
            if self._stop.is_set():
                return
            self._wake.clear()
            try:
                if self.publish_if_due() is None:
                    # Not due yet, or nothing new: look again once the interval since the last one has passed.
                    self._sleep_until_due()
            except Exception:  # noqa: BLE001 - keep the log publishing after a transient storage error
                log.exception("transparency log: publishing a checkpoint failed")
                self._stop.wait(interval)

    def _sleep_until_due(self) -> None:
        with self.read_engine.connect() as conn:
            last = latest(conn)
            size = store.tree_size(conn)
        if last is None or size <= last.size:
            return
        left_ms = last.created_ms + self.interval_ms - int(self.clock() * 1000)
        if left_ms > 0:
            self._stop.wait(left_ms / 1000)
        self._wake.set()
