"""Merkle proof verification (RFC 9162 §2.1.3.2 and §2.1.4.2), independent of the code that makes the proofs.

The log's own tree (the producer side) and this module are written separately on purpose: a client, a
witness or a monitor that checks a proof with the producer's own arithmetic would share its bugs. Everything
here is pure (bytes in, bytes or an exception out) and follows the RFC's verification algorithms step by step.

Hashing is RFC 6962 / RFC 9162 §2.1 with SHA-256: a leaf hashes as ``SHA-256(0x00 || data)``, an interior
node as ``SHA-256(0x01 || left || right)``, the empty tree as ``SHA-256("")``.

`CompactRange` builds the root of a growing tree from its leaf hashes in O(log n) memory, and reports every
perfect subtree as it completes, which is how the monitor recomputes the tlog-tiles hashes it reads.
"""

from __future__ import annotations

import hashlib
from collections.abc import Callable, Sequence

from app.errors import VerificationFailed

HASH_SIZE = 32
EMPTY_ROOT = hashlib.sha256(b"").digest()
_LEAF = b"\x00"
_NODE = b"\x01"


class ProofError(VerificationFailed):
    """A Merkle inclusion or consistency proof does not verify (or is malformed)."""


def leaf_hash(data: bytes) -> bytes:
    """The RFC 6962 hash of one leaf's data."""
    return hashlib.sha256(_LEAF + data).digest()


def node_hash(left: bytes, right: bytes) -> bytes:
    """The RFC 6962 hash of an interior node from its two children."""
    return hashlib.sha256(_NODE + left + right).digest()


def _check_hashes(proof: Sequence[bytes], what: str) -> None:
    for i, h in enumerate(proof):
        if not isinstance(h, (bytes, bytearray)) or len(h) != HASH_SIZE:
            raise ProofError(f"{what}: element {i} is not a {HASH_SIZE}-byte hash")


def _check_size(value: int, name: str) -> None:
    if isinstance(value, bool) or not isinstance(value, int) or value < 0:
        raise ProofError(f"{name} must be a non-negative integer")


def root_from_inclusion(index: int, size: int, leaf: bytes, proof: Sequence[bytes]) -> bytes:
    """The root that `proof` implies for the leaf hash `leaf` at `index` in a tree of `size` (RFC 9162 §2.1.3.2).

    Raises ProofError when the proof has the wrong shape for (index, size): too short, too long, or for a
    leaf outside the tree.
    """
    _check_size(index, "index")
    _check_size(size, "size")
    if index >= size:
        raise ProofError(f"leaf index {index} is outside a tree of size {size}")
    if len(leaf) != HASH_SIZE:
        raise ProofError(f"the leaf hash must be {HASH_SIZE} bytes")
    _check_hashes(proof, "inclusion proof")
    fn, sn = index, size - 1
    r = bytes(leaf)
    for p in proof:
        if sn == 0:
            raise ProofError("inclusion proof is longer than the path to the root")
        if fn & 1 or fn == sn:
            r = node_hash(p, r)
            if not fn & 1:
                # A right-most node with no right sibling: skip the levels where it is promoted unchanged.
                while fn and not fn & 1:
                    fn >>= 1
                    sn >>= 1
        else:
            r = node_hash(r, p)
        fn >>= 1
        sn >>= 1
    if sn != 0:
        raise ProofError("inclusion proof is shorter than the path to the root")
    return r


def verify_inclusion(index: int, size: int, leaf: bytes, proof: Sequence[bytes], root: bytes) -> None:
    """Check that the leaf hash `leaf` is leaf `index` of the tree of `size` with `root`; raise ProofError if not."""
    if root_from_inclusion(index, size, leaf, proof) != root:
        raise ProofError(f"inclusion proof of leaf {index} does not lead to the root of the tree of size {size}")


def verify_consistency(old_size: int, new_size: int, old_root: bytes, new_root: bytes,
                       proof: Sequence[bytes]) -> None:
    """Check that the tree (`old_size`, `old_root`) is a prefix of (`new_size`, `new_root`) (RFC 9162 §2.1.4.2).

    The trivial cases follow C2SP tlog-witness: from the empty tree every tree is consistent and the proof
    must be empty; equal sizes need equal roots and an empty proof; a smaller new tree never is.
    """
    _check_size(old_size, "old size")
    _check_size(new_size, "new size")
    _check_hashes(proof, "consistency proof")
    if len(old_root) != HASH_SIZE or len(new_root) != HASH_SIZE:
        raise ProofError(f"roots must be {HASH_SIZE} bytes")
    if old_size > new_size:
        raise ProofError(f"tree size went down from {old_size} to {new_size}")
    if old_size == 0:
        if proof:
            raise ProofError("a consistency proof from the empty tree must be empty")
        return
    if old_size == new_size:
        if proof:
            raise ProofError("a consistency proof between equal sizes must be empty")
        if old_root != new_root:
            raise ProofError(f"two different roots for the same tree size {old_size}")
        return
    if not proof:
        raise ProofError(f"empty consistency proof from size {old_size} to {new_size}")
    path = list(proof)
    if old_size & (old_size - 1) == 0:
        # The old tree is a perfect subtree: its root is the first node of the path, implied, not sent.
        path.insert(0, old_root)
    fn, sn = old_size - 1, new_size - 1
    while fn & 1:
        fn >>= 1
        sn >>= 1
    fr = sr = path[0]
    for c in path[1:]:
        if sn == 0:
            raise ProofError("consistency proof is longer than needed")
        if fn & 1 or fn == sn:
            fr = node_hash(c, fr)
            sr = node_hash(c, sr)
            if not fn & 1:
                while fn and not fn & 1:
                    fn >>= 1
                    sn >>= 1
        else:
            sr = node_hash(sr, c)
        fn >>= 1
        sn >>= 1
    if sn != 0:
        raise ProofError("consistency proof is shorter than needed")
    if fr != old_root:
        raise ProofError(f"consistency proof does not lead to the root of the old tree (size {old_size})")
    if sr != new_root:
        raise ProofError(f"consistency proof does not lead to the root of the new tree (size {new_size})")


class CompactRange:
    """The root of a tree grown leaf by leaf, kept as the roots of its perfect subtrees (O(log n) hashes).

    `on_subtree(height, index, hash)` (optional) is called whenever a perfect subtree of 2**height leaves
    completes; `index` counts the subtrees of that height from 0. Leaves themselves are height 0.
    """

    __slots__ = ("_stack", "size", "_on_subtree")

    def __init__(self, on_subtree: Callable[[int, int, bytes], None] | None = None) -> None:
        self._stack: list[tuple[int, bytes]] = []  # (height, hash), heights strictly decreasing
        self.size = 0
        self._on_subtree = on_subtree

    def append(self, leaf: bytes) -> None:
        """Add the next leaf hash (not the leaf data: hash it with `leaf_hash` first)."""
        if len(leaf) != HASH_SIZE:
            raise ValueError(f"a leaf hash is {HASH_SIZE} bytes")
        stack, cb = self._stack, self._on_subtree
        index = self.size
        self.size += 1
        height, h = 0, leaf
        if cb is not None:
            cb(0, index, h)
        while stack and stack[-1][0] == height:
            h = node_hash(stack.pop()[1], h)
            height += 1
            index >>= 1
            if cb is not None:
                cb(height, index, h)
        stack.append((height, h))

    def root(self) -> bytes:
        """The RFC 6962 root of the leaves appended so far (`EMPTY_ROOT` for none)."""
        if not self._stack:
            return EMPTY_ROOT
        h = self._stack[-1][1]
        for _, left in reversed(self._stack[:-1]):
            h = node_hash(left, h)
        return h
