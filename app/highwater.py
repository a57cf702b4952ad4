"""A signed ledger high-water mark outside the database: refuse to start on a database that went back.

A database restored from an older copy verifies on its own (its chain is intact, just shorter), so nothing
inside it can tell. Until transparency-log witnesses (SPEC §13) hold checkpoints elsewhere, the CA keeps
``<data_dir>/highwater.jws``: a JWS (typ `veriros-highwater+jwt`, signed with the CA key) of the highest
ledger head `{"seq", "hash"}` it has seen, rewritten (atomically, 0600) as the ledger grows. At start the
database must reach that seq with that hash at it; otherwise the CA refuses to start and names both heads,
unless the operator says the restore is deliberate (`veriros serve --accept-rollback`), which re-bases
the mark on the database and logs it.

The mark only grows: several processes on one data directory update it under a file lock and never write
a smaller seq. It trails the ledger by at most `HighWaterKeeper.every_s` (a kill loses that much).
"""

from __future__ import annotations

import fcntl
import logging
import os
import secrets
import threading
import time
from dataclasses import dataclass
from pathlib import Path

from sqlalchemy.engine import Connection, Engine

from app.certs import jws
from app.certs.keys import KeyStore
from app.db import run
from app.errors import StorageUnavailable, VerificationFailed

log = logging.getLogger("veriros.highwater")

FILE = "highwater.jws"
LOCK = ".highwater.lock"


class RollbackDetected(StorageUnavailable):
    """The database's ledger is behind (or off) the signed high-water mark (a start-up refusal; 503 if ever served)."""

    code = "rollback_detected"


@dataclass(frozen=True)
class Mark:
    """A ledger head: seq and hex hash (seq 0 for an empty ledger)."""

    seq: int
    hash: str


def ledger_head(conn: Connection) -> Mark:
    """The database's last ledger entry."""
    row = run(conn, "SELECT seq, hash FROM ledger_entries ORDER BY seq DESC LIMIT 1").fetchone()
    return Mark(int(row[0]), str(row[1])) if row else Mark(0, "0" * 64)


def hash_at(conn: Connection, seq: int) -> str | None:
    """The hash of ledger entry `seq`, or None when the ledger does not reach it."""
    row = run(conn, "SELECT hash FROM ledger_entries WHERE seq = ?", (seq,)).fetchone()
    return None if row is None else str(row[0])


def read(data_dir: Path, keystore: KeyStore) -> Mark | None:
    """The mark on disk, signature checked against the CA's pinned keys (None when there is none)."""
    path = Path(data_dir) / FILE
    try:
        token = path.read_text(encoding="ascii").strip()
    except FileNotFoundError:
        return None
    except (OSError, UnicodeDecodeError) as exc:
        raise RollbackDetected(f"cannot read the high-water mark {path}: {exc}") from None
    try:
        payload = jws.verify_jws(token, keystore.jwks(), typ=jws.TYP_HIGHWATER)
        return Mark(int(payload["seq"]), str(payload["hash"]))
    except (VerificationFailed, KeyError, TypeError, ValueError) as exc:
        msg = exc.message if isinstance(exc, VerificationFailed) else "malformed payload"
        raise RollbackDetected(f"the high-water mark {path} does not verify with the CA's keys ({msg}); "
                               "it was changed or the keys were replaced. If you know why, start with "
                               "--accept-rollback to re-base it on the database") from None


def write(data_dir: Path, keystore: KeyStore, mark: Mark) -> bool:
    """Raise the mark to `mark` (never lower it); True when the file changed. Atomic, 0600, fsynced."""
    data_dir = Path(data_dir)
    fd = os.open(data_dir / LOCK, os.O_RDWR | os.O_CREAT, 0o600)
    try:
        fcntl.flock(fd, fcntl.LOCK_EX)
        try:
            old = read(data_dir, keystore)
        except RollbackDetected:
            old = None  # only reached after a deliberate re-base, which overwrites it
        if old is not None and old.seq >= mark.seq:
            return False
        _write_unlocked(data_dir, keystore, mark)
        return True
    finally:
        os.close(fd)


def _write_unlocked(data_dir: Path, keystore: KeyStore, mark: Mark) -> None:
    token = jws.sign({"seq": mark.seq, "hash": mark.hash, "written_at": int(time.time())},
                     typ=jws.TYP_HIGHWATER, keystore=keystore)
    tmp = data_dir / f".{FILE}.{secrets.token_hex(4)}.tmp"
    fd = os.open(tmp, os.O_WRONLY | os.O_CREAT | os.O_EXCL | os.O_NOFOLLOW, 0o600)
    try:
        os.write(fd, (token + "\n").encode("ascii"))
        os.fsync(fd)
    finally:
        os.close(fd)
    os.replace(tmp, data_dir / FILE)
    dfd = os.open(data_dir, os.O_RDONLY)
    try:
        os.fsync(dfd)
    finally:
        os.close(dfd)


def check(data_dir: Path, keystore: KeyStore, engine: Engine, *, accept_rollback: bool = False) -> Mark:
    """At start: the database must reach the mark with the same hash; returns the database's head.

    Raises RollbackDetected naming both heads. With `accept_rollback` the mark is re-based on the database
    instead (a deliberate restore) and a warning is logged.
    """
    data_dir = Path(data_dir)
    for name in os.listdir(data_dir):  # a temporary a kill left behind (never holds a secret)
        if name.startswith(f".{FILE}.") and name.endswith(".tmp"):
            (data_dir / name).unlink(missing_ok=True)
    with engine.connect() as conn:
        head = ledger_head(conn)
        try:
            mark = read(data_dir, keystore)
            problem = None
        except RollbackDetected as exc:
            mark, problem = None, exc.message
        if mark is not None and problem is None:
            at = hash_at(conn, mark.seq) if mark.seq else "0" * 64
            if at is None:
                problem = (f"the database is behind the signed high-water mark: its ledger ends at seq {head.seq}, "
                           f"but this CA had already written seq {mark.seq} (hash {mark.hash[:16]}…). It was "
                           "restored from an older copy or truncated: acknowledged evidence and revocations "
                           "would be lost. Restore the newest copy, or start with --accept-rollback if the "
                           "restore is deliberate")
            elif at != mark.hash:
                problem = (f"the database's ledger differs from the signed high-water mark at seq {mark.seq} "
                           f"(hash {at[:16]}… instead of {mark.hash[:16]}…): history was rewritten. Start with "
                           "--accept-rollback only if you know why")
    if problem is not None:
        if not accept_rollback:
            raise RollbackDetected(problem)
        log.warning("accepting a rollback (--accept-rollback): %s; the high-water mark is re-based on seq %d",
                    problem, head.seq)
        _write_locked_force(data_dir, keystore, head)
        return head
    if mark is None:
        if head.seq:
            log.warning("no high-water mark in %s yet; starting one at ledger seq %d", data_dir, head.seq)
        _write_locked_force(data_dir, keystore, head)
    elif head.seq > mark.seq:
        write(data_dir, keystore, head)
    return head


def _write_locked_force(data_dir: Path, keystore: KeyStore, mark: Mark) -> None:
    fd = os.open(data_dir / LOCK, os.O_RDWR | os.O_CREAT, 0o600)
    try:
        fcntl.flock(fd, fcntl.LOCK_EX)
        _write_unlocked(data_dir, keystore, mark)
    finally:
        os.close(fd)


class HighWaterKeeper:
    """Raise the mark to the ledger head every `every_s` seconds on a daemon thread, and once at stop."""

    def __init__(self, data_dir: Path, keystore: KeyStore, read_engine: Engine, *, every_s: float = 1.0) -> None:
        self.data_dir = Path(data_dir)
        self.keystore = keystore
        self.engine = read_engine
        self.every_s = every_s
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None
        self._last = -1

    def start(self) -> "HighWaterKeeper":
        self._thread = threading.Thread(target=self._loop, name="veriros-highwater", daemon=True)
        self._thread.start()
        return self

    def tick(self) -> bool:
        """Raise the mark if the ledger grew since the last tick; True when it was written."""
        with self.engine.connect() as conn:
            head = ledger_head(conn)
            conn.rollback()
        if head.seq <= self._last:
            return False
        wrote = write(self.data_dir, self.keystore, head)
        self._last = head.seq
        return wrote

    def _loop(self) -> None:
        failing = False
        while not self._stop.wait(self.every_s):
            try:
                self.tick()
            except Exception:  # noqa: BLE001 - e.g. the key store in alarm: retried next tick, health reports keys
                if not failing:  # once per outage, not once a second
                    log.warning("could not raise the high-water mark (retrying every %g s)", self.every_s,
                                exc_info=True)
                failing = True
            else:
                if failing:
                    log.warning("high-water mark raised again")
                failing = False

    def stop(self, timeout: float = 5.0) -> None:
        """Stop the thread and write the final head."""
        self._stop.set()
        if self._thread is not None:
            self._thread.join(timeout)
        try:
            self.tick()
        except Exception:  # noqa: BLE001 - shutting down
            log.warning("could not write the final high-water mark", exc_info=True)

