"""C2SP tlog-tiles layout (c2sp.org/tlog-tiles): tile coordinates, paths and entry bundles. Pure functions.

Tile height is 8: the tile at level L, index N holds up to 256 hashes of tree level 8L, namely the hashes
of the perfect subtrees ``MTH(D[(N*256 + i) * 256**L : (N*256 + i + 1) * 256**L])``. A tree of size s has, at
level L, ``s // 256**(L+1)`` full tiles and a partial one of width ``(s // 256**L) % 256`` when that is not 0.
Paths: ``tile/<L>/<N>[.p/<W>]`` and ``tile/entries/<N>[.p/<W>]`` with N written in 3-digit groups, all
but the last prefixed ``x`` (1234067 -> ``x001/x234/067``).
"""

from __future__ import annotations

import re
from dataclasses import dataclass

TILE_HEIGHT = 8
TILE_WIDTH = 1 << TILE_HEIGHT  # 256 hashes
HASH_SIZE = 32
MAX_LEVEL = 63
MAX_ENTRY_BYTES = 0xFFFF  # an entry bundle prefixes each entry with a big-endian uint16 length
MAX_INDEX = 2**63 - 1

_LEVEL = re.compile(r"0|[1-9][0-9]?")
_WIDTH = re.compile(r"[1-9][0-9]{0,2}")
_GROUP = re.compile(r"[0-9]{3}")


class TilePathError(ValueError):
    """A tile path that tlog-tiles does not allow; `field` names the offending part (level, index, width)."""

    def __init__(self, message: str, field: str) -> None:
        super().__init__(message)
        self.field = field


@dataclass(frozen=True, slots=True)
class TileRef:
    """A tile or entry bundle: level (None for an entry bundle), index, width (256 for a full tile)."""

    level: int | None
    index: int
    width: int = TILE_WIDTH

    @property
    def full(self) -> bool:
        return self.width == TILE_WIDTH

    @property
    def path(self) -> str:
        """The path under the log prefix, e.g. ``tile/0/x001/234`` or ``tile/entries/000.p/7``."""
        head = "entries" if self.level is None else str(self.level)
        tail = "" if self.full else f".p/{self.width}"
        return f"tile/{head}/{encode_index(self.index)}{tail}"

    def first_leaf(self) -> int:
        """Index of the first leaf this tile (or bundle) covers."""
        return self.index << (TILE_HEIGHT * ((self.level or 0) + 1))


def encode_index(n: int) -> str:
    """N as tlog-tiles path elements: zero-padded 3-digit groups, all but the last prefixed with 'x'."""
    if not 0 <= n <= MAX_INDEX:
        raise ValueError("tile index out of range")
    groups = [f"{n % 1000:03d}"]
    n //= 1000
    while n:
        groups.append(f"x{n % 1000:03d}")
        n //= 1000
    return "/".join(reversed(groups))


def decode_index(parts: list[str]) -> int:
    """Inverse of `encode_index` over already-split path elements; refuses non-canonical spellings."""
    if not parts:
        raise TilePathError("the tile index is missing", "index")
    n = 0
    for i, p in enumerate(parts):
        last = i == len(parts) - 1
        digits = p if last else p[1:]
        if (not last and not p.startswith("x")) or not _GROUP.fullmatch(digits):
            raise TilePathError(f"tile index element {p!r}: 3 digits, all but the last prefixed with 'x'", "index")
        n = n * 1000 + int(digits)
    if len(parts) > 1 and parts[0] == "x000":
        raise TilePathError("the tile index has a leading zero group", "index")
    if n > MAX_INDEX:
        raise TilePathError("the tile index is out of range", "index")
    return n


def parse_tile_path(path: str) -> TileRef:
    """Parse ``<L>/<N>[.p/<W>]`` or ``entries/<N>[.p/<W>]`` (the part after ``tile/``)."""
    parts = path.split("/")
    if len(parts) < 2:
        raise TilePathError("a tile path is <level>/<index>[.p/<width>]", "level")
    head, rest = parts[0], parts[1:]
    if head == "entries":
        level: int | None = None
    elif _LEVEL.fullmatch(head) and int(head) <= MAX_LEVEL:
        level = int(head)
    else:
        raise TilePathError(f"tile level {head[:20]!r} must be 'entries' or 0..63 without leading zeroes", "level")
    width = TILE_WIDTH
    if len(rest) >= 2 and rest[-2].endswith(".p"):
        w = rest[-1]
        if not _WIDTH.fullmatch(w) or not 1 <= int(w) < TILE_WIDTH:
            raise TilePathError(f"partial tile width {w[:20]!r} must be 1..255 without leading zeroes", "width")
        width = int(w)
        rest = rest[:-2] + [rest[-2][:-2]]
    return TileRef(level, decode_index(rest), width)


def tiles_for_size(size: int, level: int) -> tuple[int, int]:
    """(number of full tiles, width of the partial tile or 0) at `level` for a tree of `size` leaves."""
    hashes_at_level = size >> (TILE_HEIGHT * level)
    return hashes_at_level // TILE_WIDTH, hashes_at_level % TILE_WIDTH


def available(ref: TileRef, size: int) -> bool:
    """Whether the tile (or bundle) exists in the tree of `size` leaves: wholly inside the published tree."""
    hashes_at_level = size >> (TILE_HEIGHT * (ref.level or 0))
    return ref.index * TILE_WIDTH + ref.width <= hashes_at_level


def encode_bundle(entries: list[bytes]) -> bytes:
    """An entry bundle: each entry as a big-endian uint16 length and its bytes."""
    out = bytearray()
    for e in entries:
        if len(e) > MAX_ENTRY_BYTES:
            raise ValueError(f"an entry of {len(e)} bytes does not fit an entry bundle (at most {MAX_ENTRY_BYTES})")
        out += len(e).to_bytes(2, "big")
        out += e
    return bytes(out)


def decode_bundle(data: bytes) -> list[bytes]:
    """Split an entry bundle back into entries; raises ValueError on a truncated bundle."""
    out: list[bytes] = []
    i = 0
    while i < len(data):
        if i + 2 > len(data):
            raise ValueError("truncated entry bundle (length prefix)")
        n = int.from_bytes(data[i:i + 2], "big")
        if i + 2 + n > len(data):
            raise ValueError("truncated entry bundle (entry)")
        out.append(data[i + 2:i + 2 + n])
        i += 2 + n
    return out
