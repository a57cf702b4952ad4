"""RFC 6962 / RFC 9162 §2.1 Merkle tree hashing, root of a range, inclusion and consistency proofs.

Hashes: leaf ``SHA-256(0x00 || data)``, node ``SHA-256(0x01 || left || right)``, empty tree ``SHA-256()``.
The proof algorithms follow the RFC's recursive definitions (PATH, SUBPROOF) over *ranges* of leaves,
asking a `NodeSource` only for perfect, aligned subtrees: node ``(level, index)`` is the hash of leaves
``[index * 2**level, (index + 1) * 2**level)``. Every range the recursion meets is either such a subtree or
a right edge that splits into O(log n) of them, so a proof costs O(log n) node reads whatever the size.
The storage behind the nodes (tiles in the database, or a list in memory) is not this module's business.
"""

from __future__ import annotations

import hashlib
from collections.abc import Sequence
from typing import Protocol

EMPTY_ROOT = hashlib.sha256(b"").digest()
_sha256 = hashlib.sha256


class ProofError(ValueError):
    """A proof was asked for impossible coordinates (index outside the tree, sizes out of order)."""


def leaf_hash(data: bytes) -> bytes:
    """RFC 6962 leaf hash: SHA-256(0x00 || data)."""
    return _sha256(b"\x00" + data).digest()


def node_hash(left: bytes, right: bytes) -> bytes:
    """RFC 6962 interior node hash: SHA-256(0x01 || left || right)."""
    return _sha256(b"\x01" + left + right).digest()


def split_point(n: int) -> int:
    """The largest power of two strictly smaller than n (n >= 2): where RFC 6962 splits a tree of n leaves."""
    return 1 << ((n - 1).bit_length() - 1)


def hash_level(hashes: Sequence[bytes]) -> bytes:
    """The RFC 6962 tree hash over already-hashed nodes of one level (e.g. a tile's 256 hashes)."""
    if not hashes:
        return EMPTY_ROOT
    level = list(hashes)
    # Pairing left to right and carrying an odd last node up unchanged is exactly RFC 6962's
    # split at the largest power of two, for any count.
    while len(level) > 1:
        nxt = [_sha256(b"\x01" + level[i] + level[i + 1]).digest() for i in range(0, len(level) - 1, 2)]
        if len(level) % 2:
            nxt.append(level[-1])
        level = nxt
    return level[0]


class NodeSource(Protocol):
    """Hashes of perfect subtrees: `node(level, index)` covers leaves [index << level, (index + 1) << level)."""

    def node(self, level: int, index: int) -> bytes: ...


def range_hash(src: NodeSource, start: int, end: int) -> bytes:
    """MTH(D[start:end]) for a range whose start is aligned to the largest power of two not above its size
    (every range RFC 6962's recursion produces is)."""
    n = end - start
    if n <= 0:
        raise ProofError("empty range")
    if n & (n - 1) == 0:
        level = n.bit_length() - 1
        if start % n:
            raise ProofError(f"range [{start}, {end}) is not aligned")
        return src.node(level, start >> level)
    k = split_point(n)
    return node_hash(range_hash(src, start, start + k), range_hash(src, start + k, end))


def root(src: NodeSource, size: int) -> bytes:
    """The root hash of the tree of the first `size` leaves."""
    if size < 0:
        raise ProofError("size must be >= 0")
    return EMPTY_ROOT if size == 0 else range_hash(src, 0, size)


def inclusion_proof(src: NodeSource, index: int, size: int) -> list[bytes]:
    """RFC 9162 §2.1.3.1 inclusion proof of leaf `index` in the tree of `size` leaves (leaf to root order)."""
    if not 0 <= index < size:
        raise ProofError(f"leaf index {index} is not in a tree of size {size}")
    proof: list[bytes] = []
    start, end = 0, size
    # PATH(m, D[start:end]) from the top down; the sibling found at each step goes in front of the deeper ones.
    while end - start > 1:
        k = split_point(end - start)
        if index < start + k:
            proof.append(range_hash(src, start + k, end))
            end = start + k
        else:
            proof.append(range_hash(src, start, start + k))
            start = start + k
    proof.reverse()
    return proof


def consistency_proof(src: NodeSource, old_size: int, new_size: int) -> list[bytes]:
    """RFC 9162 §2.1.4.1 consistency proof from the tree of `old_size` leaves to that of `new_size`.

    Empty when old_size is 0 or equals new_size (as tlog-witness expects).
    """
    if not 0 <= old_size <= new_size:
        raise ProofError(f"cannot prove {old_size} -> {new_size}: sizes must satisfy 0 <= from <= to")
    if old_size == 0 or old_size == new_size:
        return []
    proof: list[bytes] = []
    m, start, end, complete = old_size, 0, new_size, True
    # SUBPROOF(m, D[start:end], b) unrolled: each step adds one hash after the deeper part.
    while True:
        n = end - start
        if m == n:
            if not complete:
                proof.append(range_hash(src, start, end))
            break
        k = split_point(n)
        if m <= k:
            proof.append(range_hash(src, start + k, end))
            end = start + k
        else:
            proof.append(range_hash(src, start, start + k))
            start, m, complete = start + k, m - k, False
    proof.reverse()
    return proof


class MemoryTree:
    """A tree held as a list of leaf hashes (tests, small tools); node hashes are computed, not stored."""

    def __init__(self, leaf_hashes: Sequence[bytes] = ()) -> None:
        self.leaves: list[bytes] = list(leaf_hashes)

    def append(self, data: bytes) -> None:
        self.leaves.append(leaf_hash(data))

    def node(self, level: int, index: int) -> bytes:
        lo, hi = index << level, (index + 1) << level
        if hi > len(self.leaves):
            raise ProofError(f"node ({level}, {index}) is beyond the tree")
        return hash_level(self.leaves[lo:hi])
