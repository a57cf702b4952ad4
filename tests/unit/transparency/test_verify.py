"""RFC 9162 proof verification: the RFC 6962 reference vectors, corrupted proofs, and properties checked
against a naive tree written from the RFC's recursive definitions (MTH, PATH, SUBPROOF)."""

from __future__ import annotations

import hashlib

import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from app.transparency.verify import (
    EMPTY_ROOT,
    CompactRange,
    ProofError,
    leaf_hash,
    node_hash,
    root_from_inclusion,
    verify_consistency,
    verify_inclusion,
)
from tests.unit.transparency.naivetree import mth, path, subproof

# The RFC 6962 reference leaves and tree heads used across Certificate Transparency implementations.
LEAVES = [bytes.fromhex(h) for h in ("", "00", "10", "2021", "3031", "40414243", "5051525354555657",
                                     "606162636465666768696a6b6c6d6e6f")]
ROOTS = [bytes.fromhex(h) for h in (
    "6e340b9cffb37a989ca544e6bb780a2c78901d3fb33738768511a30617afa01d",
    "fac54203e7cc696cf0dfcb42c92a1d9dbaf70ad9e621f4bd8d98662f00e3c125",
    "aeb6bcfe274b70a14fb067a5e5578264db0fa9b51af5e0ba159158f329e06e77",
    "d37ee418976dd95753c1c73862b9398fa2a2cf9b4ff0fdfe8b30cd95209614b7",
    "4e3bbb1f7b478dcfe71fb631631519a3bca12c9aefca1612bfce4c13a86264d4",
    "76e67dadbcdf1e10e1b74ddc608abd2f98dfb16fbce75277b5232a127f2087ef",
    "ddb89be403809e325750d3d263cd78929c2942b7942a34b77e122c9594a74c8c",
    "5dc9da79a70659a9ad559cb701ded9a2ab9d823aad2f4960cfe370eff4604328")]


def h(text: str) -> bytes:
    return bytes.fromhex(text)


# (index from 0, size, proof) and (size1, size2, proof): the published vectors for the tree above.
INCLUSION = [
    (0, 8, [h("96a296d224f285c67bee93c30f8a309157f0daa35dc5b87e410b78630a09cfc7"),
            h("5f083f0a1a33ca076a95279832580db3e0ef4584bdff1f54c8a360f50de3031e"),
            h("6b47aaf29ee3c2af9af889bc1fb9254dabd31177f16232dd6aab035ca39bf6e4")]),
    (5, 8, [h("bc1a0643b12e4d2d7c77918f44e0f4f79a838b6cf9ec5b5c283e1f4d88599e6b"),
            h("ca854ea128ed050b41b35ffc1b87b8eb2bde461e9e3b5596ece6b9d5975a0ae0"),
            h("d37ee418976dd95753c1c73862b9398fa2a2cf9b4ff0fdfe8b30cd95209614b7")]),
    (2, 3, [h("fac54203e7cc696cf0dfcb42c92a1d9dbaf70ad9e621f4bd8d98662f00e3c125")]),
    (1, 5, [h("6e340b9cffb37a989ca544e6bb780a2c78901d3fb33738768511a30617afa01d"),
            h("5f083f0a1a33ca076a95279832580db3e0ef4584bdff1f54c8a360f50de3031e"),
            h("bc1a0643b12e4d2d7c77918f44e0f4f79a838b6cf9ec5b5c283e1f4d88599e6b")]),
    (0, 1, []),
]
CONSISTENCY = [
    (1, 8, [h("96a296d224f285c67bee93c30f8a309157f0daa35dc5b87e410b78630a09cfc7"),
            h("5f083f0a1a33ca076a95279832580db3e0ef4584bdff1f54c8a360f50de3031e"),
            h("6b47aaf29ee3c2af9af889bc1fb9254dabd31177f16232dd6aab035ca39bf6e4")]),
    (6, 8, [h("0ebc5d3437fbe2db158b9f126a1d118e308181031d0a949f8dededebc558ef6a"),
            h("ca854ea128ed050b41b35ffc1b87b8eb2bde461e9e3b5596ece6b9d5975a0ae0"),
            h("d37ee418976dd95753c1c73862b9398fa2a2cf9b4ff0fdfe8b30cd95209614b7")]),
    (2, 5, [h("5f083f0a1a33ca076a95279832580db3e0ef4584bdff1f54c8a360f50de3031e"),
            h("bc1a0643b12e4d2d7c77918f44e0f4f79a838b6cf9ec5b5c283e1f4d88599e6b")]),
    (6, 7, [h("0ebc5d3437fbe2db158b9f126a1d118e308181031d0a949f8dededebc558ef6a"),
            h("b08693ec2e721597130641e8211e7eedccb4c26413963eee6c1e2ed16ffb1a5f"),
            h("d37ee418976dd95753c1c73862b9398fa2a2cf9b4ff0fdfe8b30cd95209614b7")]),
    (3, 8, [h("0298d122906dcfc10892cb53a73992fc5b9f493ea4c9badb27b791b4127a7fe7"),
            h("07506a85fd9dd2f120eb694f86011e5bb4662e5c415a62917033d4a9624487e7"),
            h("fac54203e7cc696cf0dfcb42c92a1d9dbaf70ad9e621f4bd8d98662f00e3c125"),
            h("6b47aaf29ee3c2af9af889bc1fb9254dabd31177f16232dd6aab035ca39bf6e4")]),
]
SOME_HASH = h("abacaba000000000000000000000000000000000000000000060061e00123456")


def data(n: int) -> list[bytes]:
    return [f"entry {i}".encode() for i in range(n)]


# ---------------------------------------------------------------------------------------- reference vectors

@pytest.mark.parametrize("n", range(1, 9))
def test_compact_range_gives_the_reference_roots(n: int) -> None:
    c = CompactRange()
    for x in LEAVES[:n]:
        c.append(leaf_hash(x))
    assert c.root() == ROOTS[n - 1] == mth(LEAVES[:n])


def test_empty_tree_root_is_the_hash_of_nothing() -> None:
    assert CompactRange().root() == EMPTY_ROOT == hashlib.sha256(b"").digest()


@pytest.mark.parametrize(("index", "size", "proof"), INCLUSION)
def test_reference_inclusion_proofs_verify(index: int, size: int, proof: list[bytes]) -> None:
    leaf = leaf_hash(LEAVES[index])
    assert root_from_inclusion(index, size, leaf, proof) == ROOTS[size - 1]
    verify_inclusion(index, size, leaf, proof, ROOTS[size - 1])
    assert proof == path(index, LEAVES[:size])


def inclusion_probes(index: int, size: int, leaf: bytes, proof: list[bytes],
                     root: bytes) -> list[tuple[str, int, int, bytes, list[bytes], bytes]]:
    probes = [
        ("index - 1", index - 1, size, leaf, proof, root), ("index + 1", index + 1, size, leaf, proof, root),
        ("index ^ 2", index ^ 2, size, leaf, proof, root), ("size * 2", index, size * 2, leaf, proof, root),
        ("size // 2", index, size // 2, leaf, proof, root), ("wrong leaf", index, size, SOME_HASH, proof, root),
        ("empty root", index, size, leaf, proof, EMPTY_ROOT), ("other root", index, size, leaf, proof, SOME_HASH),
        ("trailing root", index, size, leaf, [*proof, root], root),
        ("preceding root", index, size, leaf, [root, *proof], root),
    ]
    for i in range(len(proof)):
        bad = list(proof)
        bad[i] = bytes([bad[i][0] ^ 8]) + bad[i][1:]
        probes.append((f"bit flip in proof[{i}]", index, size, leaf, bad, root))
    if proof:
        probes.append(("last element removed", index, size, leaf, proof[:-1], root))
    if len(proof) > 1:
        probes.append(("element inserted", index, size, leaf, [proof[0], SOME_HASH, *proof[1:]], root))
    return [p for p in probes if p[1] >= 0]


@pytest.mark.parametrize(("index", "size", "proof"), INCLUSION)
def test_corrupted_inclusion_proofs_fail(index: int, size: int, proof: list[bytes]) -> None:
    for desc, i, n, leaf, p, root in inclusion_probes(index, size, leaf_hash(LEAVES[index]), proof, ROOTS[size - 1]):
        with pytest.raises(ProofError):
            verify_inclusion(i, n, leaf, p, root)
            pytest.fail(f"verified despite: {desc}")


@pytest.mark.parametrize(("size1", "size2", "proof"), CONSISTENCY)
def test_reference_consistency_proofs_verify(size1: int, size2: int, proof: list[bytes]) -> None:
    verify_consistency(size1, size2, ROOTS[size1 - 1], ROOTS[size2 - 1], proof)
    assert proof == subproof(size1, LEAVES[:size2], True)


@pytest.mark.parametrize(("size1", "size2", "proof"), CONSISTENCY)
def test_corrupted_consistency_proofs_fail(size1: int, size2: int, proof: list[bytes]) -> None:
    r1, r2 = ROOTS[size1 - 1], ROOTS[size2 - 1]
    probes = [
        ("size1 - 1", size1 - 1, size2, r1, r2, proof), ("size1 + 1", size1 + 1, size2, r1, r2, proof),
        ("size1 ^ 2", size1 ^ 2, size2, r1, r2, proof), ("size2 * 2", size1, size2 * 2, r1, r2, proof),
        ("size2 // 2", size1, size2 // 2, r1, r2, proof), ("wrong root1", size1, size2, SOME_HASH, r2, proof),
        ("wrong root2", size1, size2, r1, SOME_HASH, proof), ("swapped roots", size1, size2, r2, r1, proof),
        ("empty proof", size1, size2, r1, r2, []), ("trailing root1", size1, size2, r1, r2, [*proof, r1]),
        ("trailing root2", size1, size2, r1, r2, [*proof, r2]), ("preceding root1", size1, size2, r1, r2, [r1, *proof]),
        ("preceding root2", size1, size2, r1, r2, [r2, *proof]),
        ("preceding proof[0]", size1, size2, r1, r2, [proof[0], *proof]),
        ("truncated", size1, size2, r1, r2, proof[:-1]),
    ]
    for i in range(len(proof)):
        bad = list(proof)
        bad[i] = bytes([bad[i][0] ^ 16]) + bad[i][1:]
        probes.append((f"bit flip in proof[{i}]", size1, size2, r1, r2, bad))
    for desc, s1, s2, a, b, p in probes:
        with pytest.raises(ProofError):
            verify_consistency(s1, s2, a, b, p)
            pytest.fail(f"verified despite: {desc}")


# ---------------------------------------------------------------------------------------- trivial cases

def test_consistency_from_the_empty_tree_needs_an_empty_proof() -> None:
    verify_consistency(0, 5, EMPTY_ROOT, ROOTS[4], [])
    with pytest.raises(ProofError, match="empty tree must be empty"):
        verify_consistency(0, 5, EMPTY_ROOT, ROOTS[4], [ROOTS[0]])


def test_equal_sizes_need_equal_roots() -> None:
    verify_consistency(4, 4, ROOTS[3], ROOTS[3], [])
    with pytest.raises(ProofError, match="two different roots"):
        verify_consistency(4, 4, ROOTS[3], ROOTS[2], [])
    with pytest.raises(ProofError, match="must be empty"):
        verify_consistency(4, 4, ROOTS[3], ROOTS[3], [ROOTS[0]])


def test_a_smaller_tree_is_never_consistent() -> None:
    with pytest.raises(ProofError, match="went down from 5 to 4"):
        verify_consistency(5, 4, ROOTS[4], ROOTS[3], [])


@pytest.mark.parametrize(("index", "size"), [(0, 0), (1, 1), (3, 2), (-1, 4)])
def test_inclusion_outside_the_tree_fails(index: int, size: int) -> None:
    with pytest.raises(ProofError):
        root_from_inclusion(index, size, leaf_hash(b"x"), [])


def test_malformed_hashes_are_refused() -> None:
    with pytest.raises(ProofError, match="element 0 is not a 32-byte hash"):
        verify_inclusion(0, 2, leaf_hash(b""), [b"short"], ROOTS[1])
    with pytest.raises(ProofError, match="the leaf hash must be 32 bytes"):
        verify_inclusion(0, 1, b"", [], ROOTS[0])
    with pytest.raises(ProofError, match="roots must be 32 bytes"):
        verify_consistency(1, 2, b"", ROOTS[1], [leaf_hash(b"\x00")])


def test_single_leaf_tree_proof_is_empty_and_root_is_the_leaf() -> None:
    leaf = leaf_hash(b"data")
    verify_inclusion(0, 1, leaf, [], leaf)
    with pytest.raises(ProofError):
        verify_inclusion(0, 1, leaf, [], EMPTY_ROOT)


# ---------------------------------------------------------------------------------------- properties

@settings(max_examples=300, deadline=None)
@given(st.integers(min_value=1, max_value=300).flatmap(lambda n: st.tuples(st.just(n), st.integers(0, n - 1))))
def test_every_naive_path_verifies_and_a_changed_leaf_does_not(nm: tuple[int, int]) -> None:
    n, m = nm
    d = data(n)
    root = mth(d)
    proof = path(m, d)
    verify_inclusion(m, n, leaf_hash(d[m]), proof, root)
    with pytest.raises(ProofError):
        verify_inclusion(m, n, leaf_hash(d[m] + b"!"), proof, root)
    if n > 1:
        with pytest.raises(ProofError):
            verify_inclusion((m + 1) % n, n, leaf_hash(d[m]), proof, root)


@settings(max_examples=300, deadline=None)
@given(st.integers(min_value=2, max_value=300).flatmap(
    lambda n: st.tuples(st.integers(1, n - 1), st.just(n), st.integers(0, n - 1))))
def test_every_naive_consistency_proof_verifies_and_a_fork_does_not(args: tuple[int, int, int]) -> None:
    m, n, changed = args
    d = data(n)
    proof = subproof(m, d, True)
    verify_consistency(m, n, mth(d[:m]), mth(d), proof)
    # One leaf rewritten in the new tree: the proof of the honest tree no longer leads to its root, and
    # when the rewritten leaf lies inside the old tree (a fork) no proof made from the new tree verifies.
    forked = list(d)
    forked[changed] = b"rewritten"
    with pytest.raises(ProofError):
        verify_consistency(m, n, mth(d[:m]), mth(forked), proof)
    if changed < m:
        with pytest.raises(ProofError):
            verify_consistency(m, n, mth(d[:m]), mth(forked), subproof(m, forked, True))
    else:
        verify_consistency(m, n, mth(d[:m]), mth(forked), subproof(m, forked, True))


@settings(max_examples=100, deadline=None)
@given(st.integers(min_value=0, max_value=1100))
def test_compact_range_matches_the_naive_root_and_reports_perfect_subtrees(n: int) -> None:
    d = data(n)
    seen: dict[tuple[int, int], bytes] = {}
    c = CompactRange(lambda height, index, digest: seen.__setitem__((height, index), digest))
    for x in d:
        c.append(leaf_hash(x))
    assert c.size == n
    assert c.root() == mth(d)
    for (height, index), digest in seen.items():
        width = 1 << height
        assert digest == mth(d[index * width:(index + 1) * width])
    assert len(seen) == sum(n >> k for k in range(n.bit_length() + 1))


def test_node_hash_is_rfc6962() -> None:
    a, b = leaf_hash(b"a"), leaf_hash(b"b")
    assert node_hash(a, b) == hashlib.sha256(b"\x01" + a + b).digest() == mth([b"a", b"b"])
