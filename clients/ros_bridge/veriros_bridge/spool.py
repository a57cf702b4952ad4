"""The local spool: every tuple is on disk (SQLite) before it is sent, and leaves only after the CA's 202.

One database per certificate, `<spool dir>/<certificate id>.sqlite`, WAL mode, `synchronous=FULL` by default
(a commit survives power loss, not only a killed process). Tables:

* `outbox(seq, body, created_ns)`: tuples not yet acknowledged, `body` the exact JSON that is posted.
* `sources(source_id, produced, seq_offset, complete)`: per message source (a recording, or a live run),
  how many of its tuples were spooled and which seqs they got (`seq = index + seq_offset`). A replay of the
  same recording regenerates the same tuples in the same order, so a restarted bridge skips the first
  `produced` ones instead of spooling them again under new seqs: nothing is counted twice.
* `meta`: the next free seq and the last verified certificate (JWS and JWKS), so a bridge restarted while
  the CA is down can go on without fetching it.

Seqs start at 1 and never repeat within a spool. One spool must serve one certificate on one robot: a lock
file keeps a second bridge out.
"""

from __future__ import annotations

import json
import os
import re
import sqlite3
import threading
import time
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from veriros_bridge.engine import Evidence
from veriros_bridge.errors import SpoolError

_SCHEMA = """
CREATE TABLE IF NOT EXISTS meta (key TEXT PRIMARY KEY, value TEXT NOT NULL);
CREATE TABLE IF NOT EXISTS sources (
    source_id TEXT PRIMARY KEY, produced INTEGER NOT NULL, seq_offset INTEGER NOT NULL,
    complete INTEGER NOT NULL DEFAULT 0, description TEXT NOT NULL DEFAULT '');
CREATE TABLE IF NOT EXISTS outbox (seq INTEGER PRIMARY KEY, body TEXT NOT NULL, created_ns INTEGER NOT NULL);
"""
_SAFE = re.compile(r"^[A-Za-z0-9_.-]{1,128}$")
FIRST_SEQ = 1


@dataclass(frozen=True)
class SourceCursor:
    """Where a source stands: tuples with index < produced are spooled already; seq = index + seq_offset."""

    source_id: str
    produced: int
    seq_offset: int
    complete: bool


@dataclass(frozen=True)
class Pending:
    seq: int
    body: str
    created_ns: int


class Spool:
    """The outbox of one certificate (see the module docstring). Safe to share between two threads."""

    def __init__(self, directory: Path | str, cert_id: str, *, sync: str = "full", read_only: bool = False) -> None:
        if not _SAFE.match(cert_id):
            raise SpoolError(f"certificate id {cert_id!r} cannot name a spool file")
        if sync not in ("full", "normal"):
            raise SpoolError(f"spool sync must be 'full' or 'normal', not {sync!r}")
        self.directory = Path(directory)
        try:
            self.directory.mkdir(parents=True, exist_ok=True)
        except OSError as exc:
            raise SpoolError(f"cannot create spool directory {self.directory}: {exc.strerror}") from None
        self.path = self.directory / f"{cert_id}.sqlite"
        self.cert_id = cert_id
        self._lock = threading.Lock()
        if read_only:  # `pending` next to a running bridge: no lock, no writes
            self._lockfile = None
            try:
                self._db = sqlite3.connect(f"file:{self.path}?mode=ro", uri=True, isolation_level=None,
                                           check_same_thread=False, timeout=30)
                self._db.execute("PRAGMA busy_timeout=30000")
                self._db.execute("SELECT count(*) FROM outbox").fetchone()
            except sqlite3.Error as exc:
                raise SpoolError(f"cannot read spool {self.path}: {exc}") from None
            return
        self._lockfile = self._take_lock(self.directory / f"{cert_id}.lock")
        try:
            self._db = sqlite3.connect(self.path, isolation_level=None, check_same_thread=False, timeout=30)
            self._db.execute("PRAGMA journal_mode=WAL")
            self._db.execute(f"PRAGMA synchronous={sync.upper()}")
            self._db.execute("PRAGMA busy_timeout=30000")
            self._db.executescript(_SCHEMA)
        except sqlite3.Error as exc:
            self._release_lock()
            raise SpoolError(f"cannot open spool {self.path}: {exc}") from None

    # -- locking -------------------------------------------------------------------------------------------

    def _take_lock(self, path: Path) -> Any:
        f = open(path, "a+")  # noqa: SIM115 - held for the spool's lifetime
        try:
            import fcntl

            fcntl.flock(f.fileno(), fcntl.LOCK_EX | fcntl.LOCK_NB)
        except ImportError:  # not POSIX: no advisory lock, one bridge per spool is then the user's job
            pass
        except OSError:
            f.close()
            raise SpoolError(f"spool {path.parent} for {path.stem} is in use by another veriros-bridge") from None
        f.seek(0)
        f.truncate()
        f.write(str(os.getpid()))
        f.flush()
        return f

    def _release_lock(self) -> None:
        if self._lockfile is not None:
            self._lockfile.close()
            self._lockfile = None

    def close(self) -> None:
        with self._lock:
            self._db.close()
        self._release_lock()

    def __enter__(self) -> "Spool":
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    # -- meta ----------------------------------------------------------------------------------------------

    def _meta(self, key: str) -> str | None:
        row = self._db.execute("SELECT value FROM meta WHERE key = ?", (key,)).fetchone()
        return None if row is None else str(row[0])

    def _next_seq(self) -> int:
        v = self._meta("next_seq")
        return FIRST_SEQ if v is None else int(v)

    def cached_certificate(self) -> dict[str, Any] | None:
        """The last certificate this spool verified: {"jws", "jwks", "verified_at"}, or None."""
        with self._lock:
            v = self._meta("certificate")
        return None if v is None else dict(json.loads(v))

    def store_certificate(self, jws: str, jwks: Any, verified_at: float) -> None:
        doc = json.dumps({"jws": jws, "jwks": jwks, "verified_at": verified_at}, default=str)
        with self._lock:
            self._db.execute("INSERT OR REPLACE INTO meta(key, value) VALUES ('certificate', ?)", (doc,))

    # -- sources and appends -------------------------------------------------------------------------------

    def source(self, source_id: str, description: str = "") -> SourceCursor:
        """Open (or resume) a source; tuples it adds from now on take the next free seqs."""
        with self._lock:
            self._db.execute("BEGIN IMMEDIATE")
            try:
                row = self._db.execute("SELECT produced, seq_offset, complete FROM sources WHERE source_id = ?",
                                       (source_id,)).fetchone()
                nxt = self._next_seq()
                if row is None:
                    produced, offset, complete = 0, nxt, 0
                    self._db.execute("INSERT INTO sources(source_id, produced, seq_offset, description) "
                                     "VALUES (?, 0, ?, ?)", (source_id, offset, description))
                else:
                    produced, offset, complete = int(row[0]), int(row[1]), int(row[2])
                    if produced + offset != nxt:
                        offset = nxt - produced  # another source took seqs meanwhile: continue after them
                        self._db.execute("UPDATE sources SET seq_offset = ? WHERE source_id = ?", (offset, source_id))
                self._db.execute("COMMIT")
            except BaseException:
                self._db.execute("ROLLBACK")
                raise
        return SourceCursor(source_id, produced, offset, bool(complete))

    def append(self, cursor: SourceCursor, first_index: int, items: Sequence[Evidence],
               created_ns: Sequence[int] | None = None) -> SourceCursor:
        """Spool tuples `first_index ...` of a source in one durable transaction; returns the new cursor.

        `created_ns` (wall clock per tuple, default now) is when its message was handled; the sender measures
        the delay from there to the CA's 202.
        """
        if first_index != cursor.produced:
            raise SpoolError(f"spool append out of order: index {first_index}, expected {cursor.produced}")
        if not items:
            return cursor
        stamps = created_ns if created_ns is not None else [time.time_ns()] * len(items)
        rows = [(first_index + n + cursor.seq_offset, ev.to_json(first_index + n + cursor.seq_offset), stamps[n])
                for n, ev in enumerate(items)]
        produced = first_index + len(items)
        with self._lock:
            self._db.execute("BEGIN IMMEDIATE")
            try:
                self._db.executemany("INSERT INTO outbox(seq, body, created_ns) VALUES (?, ?, ?)", rows)
                self._db.execute("UPDATE sources SET produced = ? WHERE source_id = ?", (produced, cursor.source_id))
                self._db.execute("INSERT OR REPLACE INTO meta(key, value) VALUES ('next_seq', ?)",
                                 (str(max(self._next_seq(), produced + cursor.seq_offset)),))
                self._db.execute("COMMIT")
            except BaseException:
                self._db.execute("ROLLBACK")
                raise
        return SourceCursor(cursor.source_id, produced, cursor.seq_offset, cursor.complete)

    def mark_complete(self, cursor: SourceCursor) -> None:
        with self._lock:
            self._db.execute("UPDATE sources SET complete = 1 WHERE source_id = ?", (cursor.source_id,))

    # -- sending -------------------------------------------------------------------------------------------

    def pending(self, limit: int) -> list[Pending]:
        """The oldest unacknowledged tuples, lowest seq first."""
        with self._lock:
            rows = self._db.execute("SELECT seq, body, created_ns FROM outbox ORDER BY seq LIMIT ?",
                                    (limit,)).fetchall()
        return [Pending(int(s), str(b), int(c)) for s, b, c in rows]

    def acknowledge(self, seqs: Sequence[int]) -> None:
        """Forget tuples the CA acknowledged (202): only now do they leave the disk."""
        with self._lock:
            self._db.execute("BEGIN IMMEDIATE")
            try:
                self._db.executemany("DELETE FROM outbox WHERE seq = ?", [(s,) for s in seqs])
                self._db.execute("COMMIT")
            except BaseException:
                self._db.execute("ROLLBACK")
                raise

    def count(self) -> int:
        with self._lock:
            row = self._db.execute("SELECT count(*) FROM outbox").fetchone()
        return int(row[0])

    def seq_range(self) -> tuple[int, int] | None:
        with self._lock:
            row = self._db.execute("SELECT min(seq), max(seq) FROM outbox").fetchone()
        return None if row[0] is None else (int(row[0]), int(row[1]))
