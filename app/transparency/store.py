"""The Merkle tree in the database: tile hashes kept incrementally as ledger entries are appended (SPEC §13).

Leaf i is ledger entry seq i + 1; its leaf data is the entry's RFC 8785 bytes (`app.ledger.hashing.entry_bytes`).
`append_entries` runs inside the ledger's append transaction, so the tree always covers exactly the committed
ledger: no gap to catch up after a crash, and a checkpoint can be signed over any committed size.

Storage is C2SP tlog-tiles (height 8): level-0 tiles hold leaf hashes, a level-L tile holds the roots of full
level-(L-1) tiles. Appending touches only the rightmost tile of each level (read, extend, write back), so the
cost per entry is one leaf hash plus, every 256 entries, one tile root; nothing is ever recomputed from scratch.
Node hashes between tile levels are rebuilt from one tile (at most 255 hashes), which keeps proofs to a few
tile reads at any size. Plain SQL through `app.db.run` (no SQLite-only syntax), so PostgreSQL shares it.
"""

from __future__ import annotations

import threading
import weakref
from collections import OrderedDict
from collections.abc import Iterator, Sequence
from typing import Any

from sqlalchemy import event
from sqlalchemy.engine import Connection

from app.db import run
from app.ledger.hashing import LedgerEntry, entry_bytes
from app.transparency import merkle
from app.transparency.merkle import ProofError
from app.transparency.tiles import HASH_SIZE, TILE_HEIGHT, TILE_WIDTH, TileRef, available, encode_bundle

FULL_TILE_BYTES = TILE_WIDTH * HASH_SIZE
_CATCH_UP_CHUNK = 5000

_SIZE = "SELECT idx, length(hashes) FROM tlog_tiles WHERE level = 0 ORDER BY idx DESC LIMIT 1"
_TILE = "SELECT hashes FROM tlog_tiles WHERE level = ? AND idx = ?"
_UPSERT = ("INSERT INTO tlog_tiles (level, idx, hashes) VALUES (?, ?, ?) "
           "ON CONFLICT (level, idx) DO UPDATE SET hashes = excluded.hashes")
_LEDGER_RANGE = ("SELECT seq, kind, certificate_id, body, recorded_at FROM ledger_entries "
                 "WHERE seq > ? AND seq <= ? ORDER BY seq")
_LEDGER_HEAD = "SELECT MAX(seq) FROM ledger_entries"
_ADMITTED = ("INSERT INTO tlog_certificate_entries (certificate_id, admission_seq, status_seq) VALUES (?, ?, ?) "
             "ON CONFLICT (certificate_id) DO UPDATE SET admission_seq = excluded.admission_seq, "
             "status_seq = excluded.status_seq")
_STATUS_SET = ("INSERT INTO tlog_certificate_entries (certificate_id, admission_seq, status_seq) VALUES (?, NULL, ?) "
               "ON CONFLICT (certificate_id) DO UPDATE SET status_seq = excluded.status_seq")
STATUS_KINDS = ("status", "revocation")


class TreeError(RuntimeError):
    """The stored tree and the ledger disagree (the tree is ahead of the ledger): an invariant broke."""


def tree_size(conn: Connection) -> int:
    """Number of leaves in the stored tree (read off the rightmost level-0 tile: no counter row to rewrite)."""
    row = run(conn, _SIZE).fetchone()
    return 0 if row is None else int(row[0]) * TILE_WIDTH + int(row[1]) // HASH_SIZE


def leaf_data(seq: int, kind: str, certificate_id: str | None, body_text: str, recorded_at: str) -> bytes:
    """The leaf data of ledger entry `seq` (leaf seq - 1): its RFC 8785 bytes, exactly what §6 chains."""
    return entry_bytes(seq, kind, certificate_id, body_text, recorded_at)


def right_edge(conn: Connection, size: int, head: str) -> Edge:
    """The right edge of the tree of `size` leaves, for an append after the ledger entry with chain hash `head`.

    All the reading an append needs, so its writes can follow without waiting on results (they go to the
    database in one batch, `app.db.pipelined`): the cached edge when this process made the last append,
    else one query; a tree behind the ledger (a database from before migration 0003) is caught up first.
    """
    edge = _EDGES.get(conn, size, head)
    if edge is None:
        edge = read_edge(conn, size)
    if edge is None:
        stored = tree_size(conn)
        if stored < size:
            stored = catch_up(conn, size)
        if stored != size:
            raise TreeError(f"the Merkle tree has {stored} leaves but the ledger appends entry {size + 1}")
        edge = load_edge(conn, size)
    return edge


def append_entries(conn: Connection, entries: Sequence[LedgerEntry], prev_hash: str,
                   edge: Edge | None = None) -> None:
    """Add just-inserted ledger entries to the tree, in the same transaction (the caller holds the write lock).

    `prev_hash` is the chain hash of the entry before the first (the head they extend): the edge cache is used
    only for the tree of exactly that head. With `edge` (from `right_edge`) this only writes.
    """
    if not entries:
        return
    first_index = entries[0].seq - 1
    if edge is None:
        edge = right_edge(conn, first_index, prev_hash)
    hashes = [merkle.leaf_hash(entry_bytes(e.seq, e.kind, e.certificate_id, e.body_text, e.recorded_at))
              for e in entries]
    append_leaf_hashes(conn, first_index, hashes, edge=edge, head=entries[-1].hash)
    note_certificate_entries(conn, [(e.seq, e.kind, e.certificate_id) for e in entries])


def note_certificate_entries(conn: Connection, entries: Sequence[tuple[int, str, str | None]]) -> None:
    """Remember each certificate's admission entry and the entry behind its current status (seq, kind, id)."""
    admitted = [(cid, seq, seq) for seq, kind, cid in entries if kind == "admission" and cid is not None]
    changed = [(cid, seq) for seq, kind, cid in entries if kind in STATUS_KINDS and cid is not None]
    if admitted:
        run(conn, _ADMITTED, admitted)
    if changed:
        run(conn, _STATUS_SET, changed)


def certificate_entries(conn: Connection, certificate_id: str) -> tuple[int | None, int] | None:
    """(admission seq, seq of the entry behind the current status) of a certificate, or None if unknown."""
    row = run(conn, "SELECT admission_seq, status_seq FROM tlog_certificate_entries WHERE certificate_id = ?",
               (certificate_id,)).fetchone()
    return None if row is None else (None if row[0] is None else int(row[0]), int(row[1]))


def catch_up(conn: Connection, upto: int | None = None) -> int:
    """Append ledger entries the tree does not cover yet (up to leaf count `upto`, default the whole ledger)."""
    size = tree_size(conn)
    if upto is None:
        upto = int(run(conn, _LEDGER_HEAD).scalar() or 0)
    while size < upto:
        stop = min(upto, size + _CATCH_UP_CHUNK)
        rows = run(conn, _LEDGER_RANGE, (size, stop)).fetchall()
        if len(rows) != stop - size or (rows and rows[0][0] != size + 1):
            raise TreeError(f"ledger entries {size + 1}..{stop} are not all present")
        append_leaf_hashes(conn, size, [merkle.leaf_hash(leaf_data(*r)) for r in rows])
        note_certificate_entries(conn, [(r[0], r[1], r[2]) for r in rows])
        size = stop
    return size


Edge = list[tuple[int, bytes]]  # per level from 0: (index of the rightmost tile, its hashes so far)


def load_edge(conn: Connection, size: int) -> Edge:
    """The right edge of a tree of `size` leaves, tile by tile (one query per level; `read_edge` is the one-query
    form an append uses)."""
    edge: Edge = []
    for level in range(0, 64):
        hashes_at_level = size >> (TILE_HEIGHT * level)
        if level and hashes_at_level == 0:
            break
        idx, width = divmod(hashes_at_level, TILE_WIDTH)
        data = b""
        if width:
            row = run(conn, _TILE, (level, idx)).fetchone()
            data = bytes(row[0]) if row is not None else b""
            if len(data) < width * HASH_SIZE:
                raise TreeError(f"tile {level}/{idx} holds {len(data) // HASH_SIZE} hashes, expected {width}")
            data = data[:width * HASH_SIZE]
        edge.append((idx, data))
    return edge


def read_edge(conn: Connection, size: int) -> Edge | None:
    """The right edge of the stored tree in ONE query, if the tree has exactly `size` leaves (else None).

    What an append needs after another process appended (its cached edge is then stale): the rightmost tile
    of each level, plus every level-0 tile from the one holding leaf `size` - 1 on, which shows the tree's
    real size (the same rule as `tree_size`: the rightmost level-0 tile). One round trip inside the write
    lock instead of a size query and one per level."""
    wanted: list[tuple[int, int, int]] = []  # level, index of its rightmost tile, hashes in it
    for level in range(0, 64):
        hashes_at_level = size >> (TILE_HEIGHT * level)
        if level and hashes_at_level == 0:
            break
        idx, width = divmod(hashes_at_level, TILE_WIDTH)
        wanted.append((level, idx, width))
    first0 = (size - 1) // TILE_WIDTH if size else 0
    upper = [(lv, i) for lv, i, width in wanted[1:] if width]
    where = " OR ".join(["(level = 0 AND idx >= ?)"] + ["(level = ? AND idx = ?)"] * len(upper))
    rows = run(conn, f"SELECT level, idx, hashes FROM tlog_tiles WHERE {where}",
               (first0, *(x for pair in upper for x in pair))).fetchall()
    tiles = {(int(r[0]), int(r[1])): bytes(r[2]) for r in rows}
    level0 = [i for lv, i in tiles if lv == 0]
    stored = max(level0) * TILE_WIDTH + len(tiles[(0, max(level0))]) // HASH_SIZE if level0 else 0
    if stored != size:
        return None
    edge: Edge = []
    for level, idx, width in wanted:
        data = tiles.get((level, idx), b"")[:width * HASH_SIZE] if width else b""
        if len(data) < width * HASH_SIZE:
            raise TreeError(f"tile {level}/{idx} holds {len(data) // HASH_SIZE} hashes, expected {width}")
        edge.append((idx, data))
    return edge


def append_leaf_hashes(conn: Connection, size: int, hashes: Sequence[bytes], *, edge: Edge | None = None,
                       head: str | None = None) -> int:
    """Extend a tree of `size` leaves by these leaf hashes: update the rightmost tile of each level; new size.

    `edge` is the rightmost tile of each level if the caller knows it (the per-process cache); else it is read.
    `head`, the chain hash of the last entry appended, lets the new edge be cached for the next append.
    """
    if not hashes:
        return size
    tiles = list(edge) if edge is not None else load_edge(conn, size)
    dirty: dict[tuple[int, int], bytes] = {}
    carry = b"".join(hashes)
    level = 0
    while carry:
        if level == len(tiles):
            tiles.append((0, b""))
        idx, data = tiles[level]
        data += carry
        carry = b""
        # Every full tile hands its root to the level above; what is left is the new rightmost tile.
        while len(data) >= FULL_TILE_BYTES:
            full, data = data[:FULL_TILE_BYTES], data[FULL_TILE_BYTES:]
            dirty[(level, idx)] = full
            idx += 1
            carry += merkle.hash_level([full[i:i + HASH_SIZE] for i in range(0, FULL_TILE_BYTES, HASH_SIZE)])
        if data:
            dirty[(level, idx)] = data
        tiles[level] = (idx, data)
        level += 1
    run(conn, _UPSERT, [(lv, i, b) for (lv, i), b in sorted(dirty.items())])
    new_size = size + len(hashes)
    if head is not None:
        _EDGES.stage(conn, new_size, head, tiles)
    return new_size


class _EdgeCache:
    """The rightmost tile of each level, per database, as of the last *committed* append of this process.

    It spares each append the reads of those tiles. It is staged in the transaction and published only when
    that transaction commits (SQLAlchemy's commit event), so a rolled-back append never leaves a wrong edge;
    it is used only when the ledger's head before an append is the entry it was cached for (size and chain hash),
    so appends by other processes make it miss rather than lie — even after a commit that failed once SQLAlchemy's
    commit event had fired (the event comes before the database's COMMIT): other processes' entries at those
    seqs have other chain hashes.
    """

    def __init__(self) -> None:
        self._d: dict[str, tuple[int, str, Edge]] = {}
        self._lock = threading.Lock()
        self._engines: weakref.WeakSet[Any] = weakref.WeakSet()

    def get(self, conn: Connection, size: int, head: str) -> Edge | None:
        with self._lock:
            got = self._d.get(str(conn.engine.url))
        return got[2] if got is not None and got[0] == size and got[1] == head else None

    def watch(self, engine: Any) -> None:
        """Follow `engine`'s transactions, before it is shared between threads: SQLAlchemy's listener lists
        must not change while another thread begins a transaction on the engine (that raised "deque mutated
        during iteration" in an admission when the listeners were added at the first append under load)."""
        with self._lock:
            if engine not in self._engines:
                self._engines.add(engine)
                event.listen(engine, "begin", self._begun)
                event.listen(engine, "commit", self._committed)
                event.listen(engine, "rollback", self._rolled_back)

    def stage(self, conn: Connection, size: int, head: str, edge: Edge) -> None:
        with self._lock:
            watched = conn.engine in self._engines
        if watched:  # an engine nobody watches just goes without the cache (its appends read the edge tiles)
            conn.info["tlog_edge"] = (size, head, edge)

    def _begun(self, conn: Connection) -> None:
        conn.info.pop("tlog_edge", None)  # nothing staged by an earlier, abandoned transaction survives

    def _committed(self, conn: Connection) -> None:
        staged = conn.info.pop("tlog_edge", None)
        if staged is not None:
            with self._lock:
                self._d[str(conn.engine.url)] = staged

    def _rolled_back(self, conn: Connection) -> None:
        conn.info.pop("tlog_edge", None)
        with self._lock:
            self._d.pop(str(conn.engine.url), None)

    def clear(self) -> None:
        with self._lock:
            self._d.clear()


_EDGES = _EdgeCache()


def watch_engine(engine: Any) -> None:
    """Let appends on `engine` remember the tree's right edge between transactions (call at start-up)."""
    _EDGES.watch(engine)


def clear_caches() -> None:
    """Forget every remembered tile and edge (after the database was changed behind this process's back)."""
    _EDGES.clear()
    _FULL_TILES.clear()


class _TileCache:
    """Full tiles never change: keep recently used ones in memory, per database, with the hash levels between
    tile levels (levels[r] = the tile's subtree hashes r levels up; levels[0] is the tile itself)."""

    def __init__(self, size: int = 4096) -> None:
        self.size = size
        self._d: OrderedDict[tuple[str, int, int], list[bytes]] = OrderedDict()
        self._lock = threading.Lock()

    def get(self, key: tuple[str, int, int]) -> list[bytes] | None:
        with self._lock:
            v = self._d.get(key)
            if v is not None:
                self._d.move_to_end(key)
            return v

    def clear(self) -> None:
        with self._lock:
            self._d.clear()

    def put(self, key: tuple[str, int, int], value: list[bytes]) -> None:
        with self._lock:
            self._d[key] = value
            self._d.move_to_end(key)
            while len(self._d) > self.size:
                self._d.popitem(last=False)


_FULL_TILES = _TileCache()


def tile_levels(data: bytes) -> list[bytes]:
    """All hash levels of a full tile: 256, 128, ..., 1 hashes (255 node hashes, computed once per tile)."""
    levels = [data]
    cur = data
    while len(cur) > HASH_SIZE:
        cur = b"".join(merkle.node_hash(cur[i:i + HASH_SIZE], cur[i + HASH_SIZE:i + 2 * HASH_SIZE])
                       for i in range(0, len(cur), 2 * HASH_SIZE))
        levels.append(cur)
    return levels


class TileSource:
    """`merkle.NodeSource` over the stored tiles of one connection, for trees of at most `size` leaves."""

    def __init__(self, conn: Connection, size: int | None = None) -> None:
        self.conn = conn
        self.size = tree_size(conn) if size is None else size
        self._db = str(conn.engine.url)
        self._tiles: dict[tuple[int, int], bytes] = {}
        self._nodes: dict[tuple[int, int], bytes] = {}

    def tile(self, level: int, idx: int) -> bytes:
        """The stored hashes of tile (level, idx) (full, or the partial tile as far as it has grown)."""
        key = (level, idx)
        got = self._tiles.get(key)
        if got is not None:
            return got
        levels = _FULL_TILES.get((self._db, level, idx))
        if levels is not None:
            got = levels[0]
        else:
            row = run(self.conn, _TILE, (level, idx)).fetchone()
            got = bytes(row[0]) if row is not None else b""
        self._tiles[key] = got
        return got

    def _levels(self, level: int, idx: int) -> list[bytes]:
        levels = _FULL_TILES.get((self._db, level, idx))
        if levels is None:
            levels = tile_levels(self.tile(level, idx))
            _FULL_TILES.put((self._db, level, idx), levels)
        return levels

    def node(self, level: int, index: int) -> bytes:
        if (index + 1) << level > self.size:
            raise ProofError(f"node ({level}, {index}) is beyond the tree of size {self.size}")
        got = self._nodes.get((level, index))
        if got is not None:
            return got
        tile_level, r = divmod(level, TILE_HEIGHT)
        tile_idx, off = divmod(index << r, TILE_WIDTH)
        data = self.tile(tile_level, tile_idx)
        lo, hi = off * HASH_SIZE, (off + (1 << r)) * HASH_SIZE
        if len(data) < hi:
            raise TreeError(f"tile {tile_level}/{tile_idx} is missing hashes {off}..{off + (1 << r) - 1}")
        # The levels between two tile levels are rebuilt from the tile's hashes: for a full tile once, then
        # cached (it never changes); for the partial rightmost tile, just the subtree asked for.
        if r == 0:
            got = data[lo:hi]
        elif len(data) == FULL_TILE_BYTES:
            at = (off >> r) * HASH_SIZE
            got = self._levels(tile_level, tile_idx)[r][at:at + HASH_SIZE]
        else:
            got = merkle.hash_level([data[i:i + HASH_SIZE] for i in range(lo, hi, HASH_SIZE)])
        self._nodes[(level, index)] = got
        return got


def root_hash(conn: Connection, size: int) -> bytes:
    """The RFC 6962 root of the first `size` leaves, from the stored tiles."""
    return merkle.root(TileSource(conn, size), size)


def inclusion_proof(conn: Connection, index: int, size: int) -> list[bytes]:
    """Inclusion proof of leaf `index` in the tree of `size` leaves (size at most the stored tree)."""
    return merkle.inclusion_proof(_source(conn, size), index, size)


def consistency_proof(conn: Connection, old_size: int, new_size: int) -> list[bytes]:
    """Consistency proof between two sizes of the stored tree."""
    return merkle.consistency_proof(_source(conn, new_size), old_size, new_size)


def _source(conn: Connection, size: int) -> TileSource:
    stored = tree_size(conn)
    if size > stored:
        raise ProofError(f"size {size} is beyond the tree ({stored} leaves)")
    return TileSource(conn, size)


def read_tile(conn: Connection, ref: TileRef, published_size: int) -> bytes | None:
    """A hash tile's bytes as tlog-tiles serves them, or None if it is not inside the published tree."""
    if ref.level is None or not available(ref, published_size):
        return None
    data = TileSource(conn, published_size).tile(ref.level, ref.index)
    out = data[:ref.width * HASH_SIZE]
    return out if len(out) == ref.width * HASH_SIZE else None


def iter_leaf_data(conn: Connection, first_index: int, count: int) -> Iterator[bytes]:
    """Leaf data of leaves first_index .. first_index + count - 1, read from the ledger."""
    for r in run(conn, _LEDGER_RANGE, (first_index, first_index + count)):
        yield leaf_data(*r)


def read_bundle(conn: Connection, ref: TileRef, published_size: int) -> bytes | None:
    """An entry bundle (uint16 length + leaf data per entry), or None if not inside the published tree."""
    if ref.level is not None or not available(ref, published_size):
        return None
    entries = list(iter_leaf_data(conn, ref.first_leaf(), ref.width))
    if len(entries) != ref.width:
        return None
    return encode_bundle(entries)


def stored_tiles(conn: Connection) -> list[tuple[int, int, int]]:
    """(level, index, width) of every stored tile (tests and diagnostics)."""
    rows: Sequence[Any] = run(conn, "SELECT level, idx, length(hashes) FROM tlog_tiles ORDER BY level, idx").fetchall()
    return [(int(r[0]), int(r[1]), int(r[2]) // HASH_SIZE) for r in rows]
