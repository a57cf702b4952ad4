"""Merkle hashing and proofs against RFC 6962 test vectors and a direct transcription of RFC 9162 §2.1."""

from __future__ import annotations

import base64
import hashlib

import pytest

from app.transparency.merkle import (
    EMPTY_ROOT,
    MemoryTree,
    ProofError,
    consistency_proof,
    hash_level,
    inclusion_proof,
    leaf_hash,
    node_hash,
    root,
)

# The Certificate Transparency reference leaves and the roots of each prefix (transparency-dev/merkle testonly).
LEAVES = [bytes.fromhex(x) for x in ("", "00", "10", "2021", "3031", "40414243", "5051525354555657",
                                     "606162636465666768696a6b6c6d6e6f")]
ROOTS = ["6e340b9cffb37a989ca544e6bb780a2c78901d3fb33738768511a30617afa01d",
         "fac54203e7cc696cf0dfcb42c92a1d9dbaf70ad9e621f4bd8d98662f00e3c125",
         "aeb6bcfe274b70a14fb067a5e5578264db0fa9b51af5e0ba159158f329e06e77",
         "d37ee418976dd95753c1c73862b9398fa2a2cf9b4ff0fdfe8b30cd95209614b7",
         "4e3bbb1f7b478dcfe71fb631631519a3bca12c9aefca1612bfce4c13a86264d4",
         "76e67dadbcdf1e10e1b74ddc608abd2f98dfb16fbce75277b5232a127f2087ef",
         "ddb89be403809e325750d3d263cd78929c2942b7942a34b77e122c9594a74c8c",
         "5dc9da79a70659a9ad559cb701ded9a2ab9d823aad2f4960cfe370eff4604328"]
INCLUSION = {  # (index, size) -> path, from transparency-dev/merkle proof/verify_test.go (0-based index)
    (0, 8): ["96a296d224f285c67bee93c30f8a309157f0daa35dc5b87e410b78630a09cfc7",
             "5f083f0a1a33ca076a95279832580db3e0ef4584bdff1f54c8a360f50de3031e",
             "6b47aaf29ee3c2af9af889bc1fb9254dabd31177f16232dd6aab035ca39bf6e4"],
    (5, 8): ["bc1a0643b12e4d2d7c77918f44e0f4f79a838b6cf9ec5b5c283e1f4d88599e6b",
             "ca854ea128ed050b41b35ffc1b87b8eb2bde461e9e3b5596ece6b9d5975a0ae0",
             "d37ee418976dd95753c1c73862b9398fa2a2cf9b4ff0fdfe8b30cd95209614b7"],
    (2, 3): ["fac54203e7cc696cf0dfcb42c92a1d9dbaf70ad9e621f4bd8d98662f00e3c125"],
    (1, 5): ["6e340b9cffb37a989ca544e6bb780a2c78901d3fb33738768511a30617afa01d",
             "5f083f0a1a33ca076a95279832580db3e0ef4584bdff1f54c8a360f50de3031e",
             "bc1a0643b12e4d2d7c77918f44e0f4f79a838b6cf9ec5b5c283e1f4d88599e6b"],
}
# compact/range_test.go TestGetRootHashGolden: leaf i's data is i as 2 little-endian bytes.
GOLDEN = {10: "VjWMPSYNtCuCNlF/RLnQy6HcwSk6CIipfxm+hettA+4=", 15: "j4SulYmocFuxdeyp12xXCIgK6PekBcxzAIj4zbQzNEI=",
          16: "c+4Uc6BCMOZf/v3NZK1kqTUJe+bBoFtOhP+P3SayKRE=", 100: "dUh9hYH88p0CMoHkdr1wC2szbhcLAXOejWpINIooKUY=",
          255: "SmdsuKUqiod3RX2jyF2M6JnbdE4QuTwwipfAowI4/i0=", 256: "qFI0t/tZ1MdOYgyPpPzHFiZVw86koScXy9q3FU5casA=",
          1000: "RXrgb8xHd55Y48FbfotJwCbV82Kx22LZfEbmBGAvwlQ=", 4095: "cWRFdQhPcjn9WyBXE/r1f04ejxIm5lvg40DEpRBVS0w=",
          4096: "6uU/phfHg1n/GksYT6TO9aN8EauMCCJRl3dIK0HDs2M=", 10000: "VZcav65F9haHVRk3wre2axFoBXRNeUh/1d9d5FQfxIg="}


# ---- RFC 9162 §2.1, transcribed literally (lists of data, recursion) -------------------------------------------

def _k(n: int) -> int:
    k = 1
    while k * 2 < n:
        k *= 2
    return k


def ref_mth(d: list[bytes]) -> bytes:
    if not d:
        return hashlib.sha256(b"").digest()
    if len(d) == 1:
        return hashlib.sha256(b"\x00" + d[0]).digest()
    k = _k(len(d))
    return hashlib.sha256(b"\x01" + ref_mth(d[:k]) + ref_mth(d[k:])).digest()


def ref_path(m: int, d: list[bytes]) -> list[bytes]:
    if len(d) <= 1:
        return []
    k = _k(len(d))
    if m < k:
        return ref_path(m, d[:k]) + [ref_mth(d[k:])]
    return ref_path(m - k, d[k:]) + [ref_mth(d[:k])]


def ref_subproof(m: int, d: list[bytes], b: bool) -> list[bytes]:
    if m == len(d):
        return [] if b else [ref_mth(d)]
    k = _k(len(d))
    if m <= k:
        return ref_subproof(m, d[:k], b) + [ref_mth(d[k:])]
    return ref_subproof(m - k, d[k:], False) + [ref_mth(d[:k])]


def tree_of(data: list[bytes]) -> MemoryTree:
    t = MemoryTree()
    for x in data:
        t.append(x)
    return t


def test_hashes_match_the_rfc6962_vectors() -> None:
    assert EMPTY_ROOT.hex() == "e3b0c44298fc1c149afbf4c8996fb92427ae41e4649b934ca495991b7852b855"
    assert leaf_hash(b"L123456").hex() == "395aa064aa4c29f7010acfe3f25db9485bbd4b91897b6ad7ad547639252b4d56"
    assert node_hash(b"N123", b"N456").hex() == "aa217fe888e47007fa15edab33c2b492a722cb106c64667fc2b044444de66bbb"


def test_roots_of_the_reference_leaves() -> None:
    t = tree_of(LEAVES)
    assert root(t, 0) == EMPTY_ROOT
    for size, want in enumerate(ROOTS, start=1):
        assert root(t, size).hex() == want
        assert ref_mth(LEAVES[:size]).hex() == want


@pytest.mark.parametrize("size", sorted(GOLDEN))
def test_roots_across_tile_boundaries_match_the_golden_values(size: int) -> None:
    t = tree_of([i.to_bytes(2, "little") for i in range(size)])
    assert base64.b64encode(root(t, size)).decode() == GOLDEN[size]
    assert hash_level(t.leaves) == root(t, size)


def test_inclusion_proofs_match_the_published_paths() -> None:
    t = tree_of(LEAVES)
    for (index, size), want in INCLUSION.items():
        assert [h.hex() for h in inclusion_proof(t, index, size)] == want


def test_consistency_proofs_match_the_published_ones() -> None:
    t = tree_of(LEAVES)
    assert [h.hex() for h in consistency_proof(t, 1, 8)] == INCLUSION[(0, 8)]
    assert [h.hex() for h in consistency_proof(t, 6, 8)] == [
        "0ebc5d3437fbe2db158b9f126a1d118e308181031d0a949f8dededebc558ef6a",
        "ca854ea128ed050b41b35ffc1b87b8eb2bde461e9e3b5596ece6b9d5975a0ae0",
        "d37ee418976dd95753c1c73862b9398fa2a2cf9b4ff0fdfe8b30cd95209614b7"]
    assert [h.hex() for h in consistency_proof(t, 2, 5)] == [
        "5f083f0a1a33ca076a95279832580db3e0ef4584bdff1f54c8a360f50de3031e",
        "bc1a0643b12e4d2d7c77918f44e0f4f79a838b6cf9ec5b5c283e1f4d88599e6b"]


def test_every_proof_up_to_70_leaves_equals_the_rfc_definition() -> None:
    data = [f"entry-{i}".encode() for i in range(70)]
    t = tree_of(data)
    for n in range(1, 71):
        for m in range(n):
            assert inclusion_proof(t, m, n) == ref_path(m, data[:n])
        for m in range(1, n):
            assert consistency_proof(t, m, n) == ref_subproof(m, data[:n], True)
        assert consistency_proof(t, n, n) == []
        assert consistency_proof(t, 0, n) == []


@pytest.mark.parametrize("index,size", [(0, 0), (3, 3), (-1, 4)])
def test_inclusion_outside_the_tree_is_refused(index: int, size: int) -> None:
    with pytest.raises(ProofError, match="not in a tree"):
        inclusion_proof(tree_of(LEAVES), index, size)


def test_consistency_with_sizes_out_of_order_is_refused() -> None:
    with pytest.raises(ProofError, match="0 <= from <= to"):
        consistency_proof(tree_of(LEAVES), 5, 3)


def test_a_node_beyond_the_tree_is_refused() -> None:
    with pytest.raises(ProofError, match="beyond"):
        tree_of(LEAVES).node(3, 1)
