"""tlog-tiles paths and widths, with the examples of the C2SP spec."""

from __future__ import annotations

import pytest

from app.transparency.tiles import (
    TilePathError,
    TileRef,
    available,
    decode_bundle,
    encode_bundle,
    encode_index,
    parse_tile_path,
    tiles_for_size,
)


def test_index_encoding_matches_the_spec_example() -> None:
    assert encode_index(1234067) == "x001/x234/067"
    assert encode_index(0) == "000"
    assert encode_index(999) == "999"
    assert encode_index(1000) == "x001/000"
    assert TileRef(0, 1234).path == "tile/0/x001/234"
    assert TileRef(None, 5, 7).path == "tile/entries/005.p/7"
    assert TileRef(2, 0, 1).path == "tile/2/000.p/1"


@pytest.mark.parametrize("path,ref", [
    ("0/x001/234", TileRef(0, 1234)),
    ("1/x001/x234/067", TileRef(1, 1234067)),
    ("0/x001/234.p/5", TileRef(0, 1234, 5)),
    ("entries/000", TileRef(None, 0)),
    ("entries/007.p/255", TileRef(None, 7, 255)),
    ("63/000.p/1", TileRef(63, 0, 1)),
])
def test_paths_parse(path: str, ref: TileRef) -> None:
    assert parse_tile_path(path) == ref
    assert ref.path == "tile/" + path


@pytest.mark.parametrize("path,field", [
    ("00/000", "level"), ("64/000", "level"), ("x/000", "level"), ("0", "level"),
    ("0/1", "index"), ("0/0001", "index"), ("0/001/234", "index"), ("0/x000/234", "index"),
    ("0/x001", "index"), ("0/", "index"), ("0/000.p/0", "width"), ("0/000.p/256", "width"),
    ("0/000.p/07", "width"), ("0/000.p/", "width"), ("0/000.p", "index"),
    ("0/x999/x999/x999/x999/x999/x999/999", "index"),
])
def test_bad_paths_name_the_part(path: str, field: str) -> None:
    with pytest.raises(TilePathError) as err:
        parse_tile_path(path)
    assert err.value.field == field


def test_widths_follow_the_spec_example_of_70000_leaves() -> None:
    # "273 full level 0 tiles, one partial level 0 tile of width 112, one full level 1 tile,
    # one partial level 1 tile of width 17, and one partial level 2 tile of width 1"
    assert tiles_for_size(70000, 0) == (273, 112)
    assert tiles_for_size(70000, 1) == (1, 17)
    assert tiles_for_size(70000, 2) == (0, 1)
    assert tiles_for_size(70000, 3) == (0, 0)
    # "a tree of size 256 will be represented by a full level 0 tile and a partial level 1 tile of width 1"
    assert tiles_for_size(256, 0) == (1, 0)
    assert tiles_for_size(256, 1) == (0, 1)


def test_availability_is_bounded_by_the_tree() -> None:
    assert available(TileRef(0, 272), 70000)
    assert not available(TileRef(0, 273), 70000)
    assert available(TileRef(0, 273, 112), 70000)
    assert available(TileRef(0, 273, 100), 70000)
    assert not available(TileRef(0, 273, 113), 70000)
    assert available(TileRef(1, 1, 17), 70000)
    assert available(TileRef(None, 273, 112), 70000)
    assert not available(TileRef(2, 0, 2), 70000)


def test_entry_bundles_round_trip_and_refuse_oversized_entries() -> None:
    entries = [b"", b"a", bytes(300)]
    data = encode_bundle(entries)
    assert data[:5] == b"\x00\x00\x00\x01a"
    assert decode_bundle(data) == entries
    with pytest.raises(ValueError, match="truncated"):
        decode_bundle(data[:-1])
    with pytest.raises(ValueError, match="does not fit"):
        encode_bundle([bytes(65536)])
