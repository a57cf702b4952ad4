"""The tree in the database: follows every ledger append, tiles as tlog-tiles lays them out, proofs from tiles."""

from __future__ import annotations

from collections.abc import Iterator

import pytest
from sqlalchemy.engine import Engine
from sqlalchemy.exc import DBAPIError, IntegrityError

from app.config import Settings
from app.db import make_engine, upgrade
from app.ledger import repository
from app.ledger.hashing import canonical_body
from app.transparency import merkle, store
from app.transparency.merkle import MemoryTree, ProofError
from app.transparency.tiles import TileRef, decode_bundle

pytestmark = pytest.mark.both_databases


@pytest.fixture
def engine(settings: Settings) -> Iterator[Engine]:
    """The test's database at head (SQLite, or PostgreSQL for the second run)."""
    upgrade(settings.database_url)
    e = make_engine(settings.database_url)
    yield e
    e.dispose()


def _append(engine: Engine, n: int, start: int = 0) -> None:
    with engine.begin() as conn:
        repository.append(conn, [("evidence", "c-1", canonical_body({"i": start + i})) for i in range(n)],
                          "2026-12-16T12:00:00.000000Z")


def _memory(engine: Engine) -> MemoryTree:
    t = MemoryTree()
    with engine.connect() as conn:
        for e in repository.iter_entries(conn):
            t.append(store.leaf_data(e.seq, e.kind, e.certificate_id, e.body_text, e.recorded_at))
    return t


def test_every_append_extends_the_tree_in_the_same_transaction(engine: Engine) -> None:
    for batch in (1, 2, 300, 1, 254, 600):
        _append(engine, batch)
    mem = _memory(engine)
    with engine.connect() as conn:
        assert store.tree_size(conn) == len(mem.leaves) == 1158
        for size in (1, 2, 255, 256, 257, 511, 512, 1000, 1158):
            assert store.root_hash(conn, size) == merkle.root(mem, size)


def test_a_rolled_back_append_leaves_no_leaf(engine: Engine) -> None:
    _append(engine, 3)
    with pytest.raises(RuntimeError, match="boom"):
        with engine.begin() as conn:
            repository.append(conn, [("evidence", "c-1", "{}")], "2026-12-16T12:00:00.000000Z")
            raise RuntimeError("boom")
    with engine.connect() as conn:
        assert store.tree_size(conn) == 3


def test_tiles_are_laid_out_as_tlog_tiles_says(engine: Engine) -> None:
    _append(engine, 256 * 256 + 300)
    with engine.connect() as conn:
        tiles = store.stored_tiles(conn)
    level0 = [t for t in tiles if t[0] == 0]
    assert len(level0) == 258 and level0[-1] == (0, 257, 44) and all(w == 256 for _, _, w in level0[:-1])
    assert [t for t in tiles if t[0] == 1] == [(1, 0, 256), (1, 1, 1)]
    assert [t for t in tiles if t[0] == 2] == [(2, 0, 1)]


def test_a_level_1_hash_is_the_root_of_a_full_level_0_tile(engine: Engine) -> None:
    _append(engine, 600)
    mem = _memory(engine)
    with engine.connect() as conn:
        src = store.TileSource(conn)
        t1 = src.tile(1, 0)
        t0 = src.tile(0, 1)
    assert len(t1) == 2 * 32
    assert t1[32:64] == merkle.hash_level([t0[i:i + 32] for i in range(0, 8192, 32)]) == mem.node(8, 1)


def test_proofs_from_tiles_equal_proofs_from_memory(engine: Engine) -> None:
    _append(engine, 1500)
    mem = _memory(engine)
    with engine.connect() as conn:
        for size in (1, 7, 256, 257, 1024, 1500):
            for index in {0, size // 3, size - 1}:
                assert store.inclusion_proof(conn, index, size) == merkle.inclusion_proof(mem, index, size)
        for old, new in ((1, 1500), (256, 257), (300, 1300), (1499, 1500), (1500, 1500)):
            assert store.consistency_proof(conn, old, new) == merkle.consistency_proof(mem, old, new)


def test_a_proof_beyond_the_stored_tree_is_refused(engine: Engine) -> None:
    _append(engine, 5)
    with engine.connect() as conn, pytest.raises(ProofError, match="beyond"):
        store.inclusion_proof(conn, 0, 6)


def test_tiles_and_bundles_are_served_only_inside_the_published_tree(engine: Engine) -> None:
    _append(engine, 300)
    mem = _memory(engine)
    with engine.connect() as conn:
        full = store.read_tile(conn, TileRef(0, 0), 300)
        assert full == b"".join(mem.leaves[:256])
        assert store.read_tile(conn, TileRef(0, 1, 44), 300) == b"".join(mem.leaves[256:300])
        assert store.read_tile(conn, TileRef(0, 1, 10), 300) == b"".join(mem.leaves[256:266])
        assert store.read_tile(conn, TileRef(0, 1, 44), 299) is None  # not published yet
        assert store.read_tile(conn, TileRef(0, 1), 300) is None
        assert store.read_tile(conn, TileRef(1, 0, 1), 300) == mem.node(8, 0)
        bundle = store.read_bundle(conn, TileRef(None, 1, 44), 300)
        assert bundle is not None
        assert [merkle.leaf_hash(e) for e in decode_bundle(bundle)] == mem.leaves[256:300]
        assert store.read_bundle(conn, TileRef(None, 2, 1), 300) is None


def test_the_database_refuses_rewriting_tiles(engine: Engine) -> None:
    _append(engine, 260)
    zeros = "zeroblob({})" if engine.dialect.name == "sqlite" else "decode(repeat('00', {}), 'hex')"
    for stmt, refusal in ((f"UPDATE tlog_tiles SET hashes = {zeros.format(8192)} WHERE level = 0 AND idx = 0",
                           "may only grow"),
                          (f"UPDATE tlog_tiles SET hashes = {zeros.format(160)} WHERE level = 0 AND idx = 1",
                           "may only grow"),
                          ("DELETE FROM tlog_tiles", "append-only"),
                          ("UPDATE tlog_tiles SET hashes = substr(hashes, 1, 32) WHERE level = 0 AND idx = 1",
                           "may only grow")):
        with pytest.raises(DBAPIError, match=refusal), engine.begin() as conn:
            conn.exec_driver_sql(stmt)


def test_a_ledger_from_before_the_tree_is_caught_up(engine: Engine) -> None:
    _append(engine, 10)
    store.clear_caches()
    # Simulate a database whose entries were appended before migration 0003 (tree empty, ledger not).
    with engine.begin() as conn:
        pg = conn.dialect.name == "postgresql"
        conn.exec_driver_sql("DROP TRIGGER tlog_tiles_guard ON tlog_tiles" if pg
                             else "DROP TRIGGER tlog_tiles_no_delete")
        conn.exec_driver_sql("DELETE FROM tlog_tiles")
    _append(engine, 5, start=10)
    mem = _memory(engine)
    with engine.connect() as conn:
        assert store.tree_size(conn) == 15
        assert store.root_hash(conn, 15) == merkle.root(mem, 15)


def test_a_tree_ahead_of_the_ledger_is_an_error(engine: Engine) -> None:
    _append(engine, 2)
    with engine.begin() as conn, pytest.raises((store.TreeError, IntegrityError)):
        store.append_leaf_hashes(conn, 2, [bytes(32)])
        repository.append(conn, [("evidence", "c-1", "{}")], "2026-12-16T12:00:00.000000Z")


def test_an_append_by_another_engine_is_seen_by_the_next_append(engine: Engine) -> None:
    # Two processes on one database: each append must build on the other's tiles, not on a remembered edge.
    other = make_engine(engine.url.render_as_string(hide_password=False))
    _append(engine, 100)
    _append(other, 200, start=100)
    other.dispose()
    _append(engine, 50, start=300)
    mem = _memory(engine)
    with engine.connect() as conn:
        assert store.root_hash(conn, 350) == merkle.root(mem, 350)


def test_a_rolled_back_append_does_not_poison_the_next_one(engine: Engine) -> None:
    _append(engine, 10)
    with pytest.raises(RuntimeError, match="boom"):
        with engine.begin() as conn:
            repository.append(conn, [("evidence", "c-1", canonical_body({"x": 1}))], "2026-12-16T12:00:00.000000Z")
            raise RuntimeError("boom")
    _append(engine, 1, start=99)  # same seq, other content
    mem = _memory(engine)
    with engine.connect() as conn:
        assert store.root_hash(conn, 11) == merkle.root(mem, 11)


def test_the_edge_read_in_one_query_is_the_edge_read_tile_by_tile(engine: Engine) -> None:
    total = 0
    for n in (1, 254, 1, 1, 255, 256, 513, 3):
        _append(engine, n, start=total)
        total += n
        with engine.connect() as conn:
            assert store.tree_size(conn) == total
            assert store.read_edge(conn, total) == store.load_edge(conn, total)
            # a size the tree does not have (behind or ahead of the ledger) is not answered from the edge
            assert store.read_edge(conn, total - 1) is None
            assert store.read_edge(conn, total + 1) is None


def test_appends_alternating_with_another_process_keep_the_roots_of_a_fresh_tree(engine: Engine) -> None:
    # The cached edge of this "process" is stale after every append of the other one, which must be noticed
    # and the edge re-read (one query), crossing tile boundaries at levels 0 and 1.
    store.watch_engine(engine)
    other = make_engine(engine.url.render_as_string(hide_password=False))
    total = 0
    try:
        for i, n in enumerate((5, 251, 1, 300, 255, 256, 2, 1, 1)):
            _append(engine if i % 2 == 0 else other, n, start=total)
            total += n
            _append(engine, 1, start=10_000 + i)  # the watched engine now has a valid cached edge again
            total += 1
    finally:
        other.dispose()
    mem = _memory(engine)
    with engine.connect() as conn:
        assert store.tree_size(conn) == total
        for size in range(1, total + 1, 7):
            assert store.root_hash(conn, size) == merkle.root(mem, size)
        assert store.root_hash(conn, total) == merkle.root(mem, total)
