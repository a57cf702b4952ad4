"""SQL for the ledger and the policy tables (plain driver SQL through `app.db.run`, for speed; SQLite and
PostgreSQL alike).

Appends (`append`) must run inside a write transaction that took the lock before reading the head: on the
project's write engine every transaction starts by taking it (BEGIN IMMEDIATE on SQLite, the advisory lock on
PostgreSQL; app/db.py), so two writers never read the same head and the chain cannot fork (the insert
trigger of migration 0002, on PostgreSQL its statement-level form of 0007, would refuse it anyway).
"""

from __future__ import annotations

from collections.abc import Callable, Iterator, Sequence
from typing import Any

from sqlalchemy.engine import Connection

from app.db import insert_rows, pipelined, run
from app.ledger.hashing import ChainVerifier, LedgerEntry, VerifyResult, seal
from app.ledger.models import LedgerHead, Revocation, StoredStatus
from app.transparency import store as tlog_store

GENESIS_HEX = "0" * 64
APPEND_ONLY_TRIGGERS = ("ledger_entries_no_update", "ledger_entries_no_delete", "evidence_index_no_update",
                        "evidence_index_no_delete", "ledger_entries_extend_chain")


def _rows(conn: Connection, sql: str, params: Any = ()) -> list[Any]:
    return list(run(conn, sql, params).fetchall())


# ---------------------------------------------------------------------------------------------------- chain


def head(conn: Connection) -> LedgerHead:
    """The last entry (seq 0 and 64 zeros when the ledger is empty)."""
    rows = _rows(conn, "SELECT seq, hash FROM ledger_entries ORDER BY seq DESC LIMIT 1")
    return LedgerHead(rows[0][0], rows[0][1]) if rows else LedgerHead(0, GENESIS_HEX)


def append(conn: Connection, items: Sequence[tuple[str, str | None, str]], recorded_at: str,
           then: Callable[[list[LedgerEntry]], None] | None = None) -> list[LedgerEntry]:
    """Chain and insert entries `(kind, certificate_id, body_text)` after the head; the caller holds the lock.

    Everything is read first (head, the tree's edge), then every write goes out as one batch (on PostgreSQL
    one round trip inside the write lock, `pipelined`): the entries, the tree's tiles, and whatever `then`
    writes for the new entries (it must only write)."""
    if not items:
        return []
    last = _rows(conn, "SELECT seq, hash, recorded_at FROM ledger_entries ORDER BY seq DESC LIMIT 1")
    prev_seq, prev_hash = (last[0][0], last[0][1]) if last else (0, GENESIS_HEX)
    head_hash = prev_hash
    if last and last[0][2] > recorded_at:
        # recorded_at never goes backwards along the chain (a clock stepped back, another process's clock):
        # the fixed-width RFC 3339 text compares in time order.
        recorded_at = last[0][2]
    entries: list[LedgerEntry] = []
    rows: list[tuple[int, str, str | None, str, str, str, str]] = []
    for kind, cid, body_text in items:
        e = seal(prev_hash if prev_seq else None, prev_seq + 1, kind, cid, body_text, recorded_at)
        rows.append((e.seq, kind, cid, body_text, recorded_at, prev_hash, e.hash))
        entries.append(e)
        prev_seq, prev_hash = e.seq, e.hash
    edge = tlog_store.right_edge(conn, entries[0].seq - 1, head_hash)
    with pipelined(conn):
        insert_rows(conn, "ledger_entries (seq, kind, certificate_id, body, recorded_at, prev_hash, hash)",
                    ("bigint", "text", "text", "text", "text", "text", "text"), rows)
        tlog_store.append_entries(conn, entries, head_hash, edge)  # the Merkle tree follows in the same transaction
        if then is not None:
            then(entries)
    return entries


def _entry(row: Any) -> LedgerEntry:
    return LedgerEntry(row[0], row[1], row[2], row[3], row[4], row[5])


def read_range(conn: Connection, from_seq: int, limit: int) -> list[LedgerEntry]:
    """Entries with seq >= from_seq, in order, at most `limit`."""
    return [_entry(r) for r in _rows(conn, "SELECT seq, kind, certificate_id, body, recorded_at, hash "
                                           "FROM ledger_entries WHERE seq >= ? ORDER BY seq LIMIT ?",
                                     (from_seq, limit))]


def iter_entries(conn: Connection, from_seq: int = 1, chunk: int = 5000) -> Iterator[LedgerEntry]:
    """Every entry from `from_seq` on, read in chunks (constant memory)."""
    nxt = from_seq
    while True:
        batch = read_range(conn, nxt, chunk)
        yield from batch
        if len(batch) < chunk:
            return
        nxt = batch[-1].seq + 1


def verify(conn: Connection) -> VerifyResult:
    """Recompute the whole chain from the stored rows and name the first bad seq (SPEC §6)."""
    v = ChainVerifier()
    for e in iter_entries(conn):
        v.feed(e)
    return v.result()


def triggers(conn: Connection) -> list[str]:
    """Names of the triggers in the database (tests check the append-only ones exist)."""
    if conn.dialect.name == "postgresql":
        return [r[0] for r in _rows(conn, "SELECT DISTINCT tgname FROM pg_trigger WHERE NOT tgisinternal "
                                          "ORDER BY tgname")]
    return [r[0] for r in _rows(conn, "SELECT name FROM sqlite_master WHERE type = 'trigger' ORDER BY name")]


# ---------------------------------------------------------------------------------------------------- evidence


def existing_evidence_many(conn: Connection,
                           wanted: Sequence[tuple[str, Sequence[int]]]) -> dict[tuple[str, int], str]:
    """(certificate id, robot seq) -> stored body text, for the asked seqs that are already stored.

    On PostgreSQL one statement for all of them (a group commit asks for several batches while it holds the
    write lock): the pairs as two arrays joined to the primary key, each an index probe however much
    evidence the certificate has. SQLite answers each certificate's seqs with `existing_evidence`."""
    if conn.dialect.name != "postgresql":
        return {(cid, rseq): body for cid, seqs in wanted for rseq, body in existing_evidence(conn, cid, seqs).items()}
    cids = [cid for cid, seqs in wanted for _ in seqs]
    rseqs = [int(s) for _, seqs in wanted for s in seqs]
    if not rseqs:
        return {}
    rows = conn.exec_driver_sql(
        "SELECT e.certificate_id, e.robot_seq, l.body FROM unnest(%b::text[], %b::bigint[]) AS w(cid, rseq) "
        "JOIN evidence_index e ON e.certificate_id = w.cid AND e.robot_seq = w.rseq "
        "JOIN ledger_entries l ON l.seq = e.ledger_seq", (cids, rseqs)).fetchall()
    return {(r[0], int(r[1])): r[2] for r in rows}


def existing_evidence(conn: Connection, certificate_id: str, robot_seqs: Sequence[int]) -> dict[int, str]:
    """robot seq -> stored body text, for the given seqs that the certificate already has."""
    out: dict[int, str] = {}
    seqs = list(robot_seqs)
    for i in range(0, len(seqs), 900):
        part = seqs[i:i + 900]
        marks = ",".join("?" * len(part))
        for rseq, body in _rows(conn, "SELECT e.robot_seq, l.body FROM evidence_index e "
                                      "JOIN ledger_entries l ON l.seq = e.ledger_seq "
                                      f"WHERE e.certificate_id = ? AND e.robot_seq IN ({marks})",
                                (certificate_id, *part)):
            out[int(rseq)] = body
    return out


def insert_evidence_index(conn: Connection, rows: Sequence[tuple[str, int, int]]) -> None:
    """(certificate_id, robot_seq, ledger_seq) rows; the primary key refuses a second copy of a seq."""
    insert_rows(conn, "evidence_index (certificate_id, robot_seq, ledger_seq)", ("text", "bigint", "bigint"), rows)


def evidence_page(conn: Connection, certificate_id: str, after_ledger_seq: int,
                  limit: int) -> list[tuple[int, str, str]]:
    """(ledger_seq, body text, recorded_at) of the certificate's evidence after a ledger seq, in ledger order."""
    return [(r[0], r[1], r[2]) for r in _rows(
        conn, "SELECT l.seq, l.body, l.recorded_at FROM evidence_index e JOIN ledger_entries l "
              "ON l.seq = e.ledger_seq WHERE e.certificate_id = ? AND e.ledger_seq > ? "
              "ORDER BY e.ledger_seq LIMIT ?", (certificate_id, after_ledger_seq, limit))]


# ---------------------------------------------------------------------------------------------------- status


_STATUS_COLS = ("certificate_id, status, reason, property_id, since, since_seq, state, version, revoked_at, "
                "revoked_seq")


def _stored(r: Any) -> StoredStatus:
    return StoredStatus(r[0], r[1], r[2], r[3], r[4], int(r[5]), r[6], int(r[7]), r[8], r[9])


def insert_status(conn: Connection, s: StoredStatus, stale_at: str | None) -> None:
    run(conn,
        "INSERT INTO certificate_status (certificate_id, status, reason, property_id, since, since_seq, state, "
        "version, revoked_at, revoked_seq, stale_at) VALUES (?, ?, ?, ?, ?, ?, ?, ?, ?, ?, ?)",
        (s.certificate_id, s.status, s.reason, s.property_id, s.since, s.since_seq, s.state_json, s.version,
         s.revoked_at, s.revoked_seq, stale_at))


def load_statuses(conn: Connection, certificate_ids: Sequence[str]) -> dict[str, StoredStatus]:
    out: dict[str, StoredStatus] = {}
    ids = list(certificate_ids)
    for i in range(0, len(ids), 900):
        part = ids[i:i + 900]
        marks = ",".join("?" * len(part))
        for r in _rows(conn, f"SELECT {_STATUS_COLS} FROM certificate_status WHERE certificate_id IN ({marks})",
                       tuple(part)):
            out[r[0]] = _stored(r)
    return out


def load_status(conn: Connection, certificate_id: str) -> StoredStatus | None:
    return load_statuses(conn, [certificate_id]).get(certificate_id)


def update_statuses(conn: Connection, updates: Sequence[tuple[StoredStatus, int, str | None]]) -> bool:
    """Write (new row, version it was read at, stale_at); False if any row changed meanwhile (nothing is lost:
    the caller rolls back and recomputes)."""
    for s, expected, stale_at in updates:
        cur = run(conn,
            "UPDATE certificate_status SET status = ?, reason = ?, property_id = ?, since = ?, since_seq = ?, "
            "state = ?, version = ?, revoked_at = ?, revoked_seq = ?, stale_at = ? "
            "WHERE certificate_id = ? AND version = ?",
            (s.status, s.reason, s.property_id, s.since, s.since_seq, s.state_json, s.version, s.revoked_at,
             s.revoked_seq, stale_at, s.certificate_id, expected))
        if cur.rowcount != 1:
            return False
    return True


STATUS_QUERY = ("SELECT s.status, s.reason, s.property_id, s.since, c.expires_at, w.cursor "
                "FROM certificate_status s JOIN certificates c ON c.id = s.certificate_id "
                "JOIN policy_worker w ON w.id = 1 WHERE s.certificate_id = ?")


def status_for_query(conn: Connection, certificate_id: str) -> tuple[Any, ...] | None:
    """(status, reason, property_id, since, expires_at, evaluated_through) in one read, or None."""
    rows = _rows(conn, STATUS_QUERY, (certificate_id,))
    return tuple(rows[0]) if rows else None


def revocations(conn: Connection, since: int, limit: int) -> list[Revocation]:
    """Revoked certificates whose revocation entry is after ledger seq `since`, oldest first."""
    return [Revocation(r[0], r[1], r[2], int(r[3])) for r in _rows(
        conn, "SELECT certificate_id, reason, revoked_at, revoked_seq FROM certificate_status "
              "WHERE revoked_seq > ? ORDER BY revoked_seq LIMIT ?", (since, limit))]


def due_stale(conn: Connection, now_text: str, limit: int) -> list[StoredStatus]:
    """Certificates whose stale timer (stale_at) is due."""
    return [_stored(r) for r in _rows(
        conn, f"SELECT {_STATUS_COLS} FROM certificate_status WHERE stale_at IS NOT NULL AND stale_at <= ? "
              "ORDER BY stale_at LIMIT ?", (now_text, limit))]


def with_evidence_after(conn: Connection, seq: int, certificate_ids: list[str]) -> set[str]:
    """Which of these certificates have evidence entries after `seq` (not yet applied by the worker)."""
    if not certificate_ids:
        return set()
    marks = ",".join("?" * len(certificate_ids))
    return {r[0] for r in _rows(
        conn, f"SELECT DISTINCT certificate_id FROM ledger_entries WHERE seq > ? AND kind = 'evidence' "
              f"AND certificate_id IN ({marks})", (seq, *certificate_ids))}


# ---------------------------------------------------------------------------------------------------- worker


def worker_cursor(conn: Connection) -> tuple[int, str | None, float]:
    """(cursor, lease holder, lease_until)."""
    r = _rows(conn, "SELECT cursor, holder, lease_until FROM policy_worker WHERE id = 1")[0]
    return int(r[0]), r[1], float(r[2])


def try_lease(conn: Connection, holder: str, now: float, until: float, heartbeat: str) -> bool:
    """Take or renew the single worker lease; True if `holder` holds it afterwards."""
    cur = run(conn,
        "UPDATE policy_worker SET holder = ?, lease_until = ?, heartbeat_at = ? "
        "WHERE id = 1 AND (holder IS NULL OR holder = ? OR lease_until < ?)", (holder, until, heartbeat, holder, now))
    return bool(cur.rowcount == 1)


def release_lease(conn: Connection, holder: str) -> None:
    run(conn, "UPDATE policy_worker SET holder = NULL, lease_until = 0 WHERE id = 1 AND holder = ?",
                         (holder,))


def set_cursor(conn: Connection, cursor: int) -> None:
    run(conn, "UPDATE policy_worker SET cursor = ? WHERE id = 1", (cursor,))
