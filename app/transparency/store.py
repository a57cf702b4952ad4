"""The Merkle tree in the database: tile hashes kept incrementally as ledger entries are appended (SPEC §13).

Leaf i is ledger entry seq i + 1; its leaf data is the entry's RFC 8785 bytes (`app.ledger.hashing.entry_bytes`).
`append_entries` runs inside the ledger's append transaction, so the tree always covers exactly the committed
ledger: no gap to catch up after a crash, and a checkpoint can be signed over any committed size.

Storage is C2SP tlog-tiles (height 8): level-0 tiles hold leaf hashes, a level-L tile holds the roots of full
level-(L-1) tiles. Appending touches only the rightmost tile of each level (read, extend, write back), so the
cost per entry is one leaf hash plus, every 256 entries, one tile root; nothing is ever recomputed from scratch.
Node hashes between tile levels are rebuilt from one tile (at most 255 hashes), which keeps proofs to a few
tile reads at any size. SQLAlchemy Core `text()` with named parameters only, so PostgreSQL can share it.
"""

from __future__ import annotations

import threading
from collections import OrderedDict
from collections.abc import Iterator, Sequence
from typing import Any

from sqlalchemy import text
from sqlalchemy.engine import Connection

from app.ledger.hashing import LedgerEntry, entry_bytes
from app.transparency import merkle
from app.transparency.merkle import ProofError
from app.transparency.tiles import HASH_SIZE, TILE_HEIGHT, TILE_WIDTH, TileRef, available, encode_bundle

FULL_TILE_BYTES = TILE_WIDTH * HASH_SIZE
_CATCH_UP_CHUNK = 5000

_SIZE = text("SELECT size FROM tlog_state WHERE id = 1")
_SET_SIZE = text("UPDATE tlog_state SET size = :size WHERE id = 1")
_TILE = text("SELECT hashes FROM tlog_tiles WHERE level = :level AND idx = :idx")
_UPSERT = text("INSERT INTO tlog_tiles (level, idx, hashes) VALUES (:level, :idx, :hashes) "
               "ON CONFLICT (level, idx) DO UPDATE SET hashes = excluded.hashes")
_LEDGER_RANGE = text("SELECT seq, kind, certificate_id, body, recorded_at FROM ledger_entries "
                     "WHERE seq > :after AND seq <= :upto ORDER BY seq")
_LEDGER_HEAD = text("SELECT MAX(seq) FROM ledger_entries")


class TreeError(RuntimeError):
    """The stored tree and the ledger disagree (the tree is ahead of the ledger): an invariant broke."""


def tree_size(conn: Connection) -> int:
    """Number of leaves in the stored tree."""
    return int(conn.execute(_SIZE).scalar_one())


def leaf_data(seq: int, kind: str, certificate_id: str | None, body_text: str, recorded_at: str) -> bytes:
    """The leaf data of ledger entry `seq` (leaf seq - 1): its RFC 8785 bytes, exactly what §6 chains."""
    return entry_bytes(seq, kind, certificate_id, body_text, recorded_at)


def append_entries(conn: Connection, entries: Sequence[LedgerEntry]) -> None:
    """Add just-inserted ledger entries to the tree, in the same transaction (the caller holds the write lock).

    A tree behind the ledger (a database from before migration 0003) is caught up first.
    """
    if not entries:
        return
    first_index = entries[0].seq - 1
    size = tree_size(conn)
    if size < first_index:
        size = catch_up(conn, first_index)
    if size != first_index:
        raise TreeError(f"the Merkle tree has {size} leaves but the ledger appends entry {entries[0].seq}")
    hashes = [merkle.leaf_hash(entry_bytes(e.seq, e.kind, e.certificate_id, e.body_text, e.recorded_at))
              for e in entries]
    append_leaf_hashes(conn, size, hashes)


def catch_up(conn: Connection, upto: int | None = None) -> int:
    """Append ledger entries the tree does not cover yet (up to leaf count `upto`, default the whole ledger)."""
    size = tree_size(conn)
    if upto is None:
        upto = int(conn.execute(_LEDGER_HEAD).scalar() or 0)
    while size < upto:
        stop = min(upto, size + _CATCH_UP_CHUNK)
        rows = conn.execute(_LEDGER_RANGE, {"after": size, "upto": stop}).fetchall()
        if len(rows) != stop - size or (rows and rows[0][0] != size + 1):
            raise TreeError(f"ledger entries {size + 1}..{stop} are not all present")
        append_leaf_hashes(conn, size, [merkle.leaf_hash(leaf_data(*r)) for r in rows])
        size = stop
    return size


def append_leaf_hashes(conn: Connection, size: int, hashes: Sequence[bytes]) -> int:
    """Extend a tree of `size` leaves by these leaf hashes: update the rightmost tile of each level; new size."""
    if not hashes:
        return size
    bufs: list[tuple[int, bytearray]] = []  # per level: (tile index, hashes so far)
    for level in range(0, 64):
        hashes_at_level = size >> (TILE_HEIGHT * level)
        if level and hashes_at_level == 0:
            break
        idx, width = divmod(hashes_at_level, TILE_WIDTH)
        data = b""
        if width:
            row = conn.execute(_TILE, {"level": level, "idx": idx}).fetchone()
            data = bytes(row[0]) if row is not None else b""
            if len(data) < width * HASH_SIZE:
                raise TreeError(f"tile {level}/{idx} holds {len(data) // HASH_SIZE} hashes, expected {width}")
            data = data[:width * HASH_SIZE]
        bufs.append((idx, bytearray(data)))
    dirty: dict[tuple[int, int], bytes] = {}

    def push(level: int, h: bytes) -> None:
        while True:
            if level == len(bufs):
                bufs.append((0, bytearray()))
            idx, buf = bufs[level]
            buf += h
            if len(buf) < FULL_TILE_BYTES:
                return
            full = bytes(buf)
            dirty[(level, idx)] = full
            bufs[level] = (idx + 1, bytearray())
            h = merkle.hash_level([full[i:i + HASH_SIZE] for i in range(0, FULL_TILE_BYTES, HASH_SIZE)])
            level += 1

    for h in hashes:
        push(0, h)
    for level, (idx, buf) in enumerate(bufs):
        if buf:
            dirty[(level, idx)] = bytes(buf)
    conn.execute(_UPSERT, [{"level": lv, "idx": i, "hashes": b} for (lv, i), b in sorted(dirty.items())])
    new_size = size + len(hashes)
    conn.execute(_SET_SIZE, {"size": new_size})
    return new_size


class _TileCache:
    """Full tiles never change: keep recently used ones in memory, per database."""

    def __init__(self, size: int = 4096) -> None:
        self.size = size
        self._d: OrderedDict[tuple[str, int, int], bytes] = OrderedDict()
        self._lock = threading.Lock()

    def get(self, key: tuple[str, int, int]) -> bytes | None:
        with self._lock:
            v = self._d.get(key)
            if v is not None:
                self._d.move_to_end(key)
            return v

    def put(self, key: tuple[str, int, int], value: bytes) -> None:
        with self._lock:
            self._d[key] = value
            self._d.move_to_end(key)
            while len(self._d) > self.size:
                self._d.popitem(last=False)


_FULL_TILES = _TileCache()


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
        got = _FULL_TILES.get((self._db, level, idx))
        if got is None:
            row = self.conn.execute(_TILE, {"level": level, "idx": idx}).fetchone()
            got = bytes(row[0]) if row is not None else b""
            if len(got) == FULL_TILE_BYTES:
                _FULL_TILES.put((self._db, level, idx), got)
        self._tiles[key] = got
        return got

    def node(self, level: int, index: int) -> bytes:
        if (index + 1) << level > self.size:
            raise ProofError(f"node ({level}, {index}) is beyond the tree of size {self.size}")
        got = self._nodes.get((level, index))
        if got is not None:
            return got
        tile_level, r = divmod(level, TILE_HEIGHT)
        if r == 0:
            tile_idx, off = divmod(index, TILE_WIDTH)
            data = self.tile(tile_level, tile_idx)
            got = data[off * HASH_SIZE:(off + 1) * HASH_SIZE]
            if len(got) != HASH_SIZE:
                raise TreeError(f"tile {tile_level}/{tile_idx} is missing hash {off}")
        else:
            got = merkle.node_hash(self.node(level - 1, 2 * index), self.node(level - 1, 2 * index + 1))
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
    for r in conn.execute(_LEDGER_RANGE, {"after": first_index, "upto": first_index + count}):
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
    rows: Sequence[Any] = conn.execute(
        text("SELECT level, idx, length(hashes) FROM tlog_tiles ORDER BY level, idx")).fetchall()
    return [(int(r[0]), int(r[1]), int(r[2]) // HASH_SIZE) for r in rows]
