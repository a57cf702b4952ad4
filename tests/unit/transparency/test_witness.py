"""The witness (C2SP tlog-witness add-checkpoint, cosignature/v1): decisions, durable state, keys, HTTP."""

from __future__ import annotations

import base64
import hashlib
import stat
import threading
from pathlib import Path

import pytest
from starlette.testclient import TestClient

from app.transparency.checkpoint import Checkpoint, sign_checkpoint
from app.transparency.note import ALG_COSIGNATURE_V1, Signer, Verifier, add_signature_lines, open_note
from app.transparency.verify import EMPTY_ROOT
from app.transparency.witness import (
    SIZE_CONTENT_TYPE,
    Witness,
    WitnessError,
    WitnessStore,
    create_witness_app,
    load_or_create_key,
    parse_add_checkpoint,
    parse_log_key,
)
from tests.unit.transparency.naivetree import consistency, mth

ORIGIN = "veriros-ca/test"
NOW = 1_765_000_000


def entries(n: int, tag: str = "") -> list[bytes]:
    return [f'{{"seq":{i + 1}{tag}}}'.encode() for i in range(n)]


@pytest.fixture()
def log_key() -> Signer:
    return Signer.generate(ORIGIN)


@pytest.fixture()
def witness(tmp_path: Path, log_key: Signer) -> Witness:
    return Witness(WitnessStore(tmp_path / "witness.db"), load_or_create_key(tmp_path), [log_key.verifier])


def checkpoint(log_key: Signer, leaves: list[bytes]) -> str:
    return sign_checkpoint(Checkpoint(log_key.name, len(leaves), mth(leaves)), log_key)


def body(old: int, proof: list[bytes], note: str) -> bytes:
    return (f"old {old}\n" + "".join(base64.b64encode(h).decode() + "\n" for h in proof) + "\n" + note).encode()


def submit(w: Witness, log_key: Signer, old_leaves: list[bytes], new_leaves: list[bytes]) -> tuple[int, bytes]:
    proof = consistency(len(old_leaves), new_leaves)
    a = w.add_checkpoint(body(len(old_leaves), proof, checkpoint(log_key, new_leaves)))
    return a.status, a.body


# ------------------------------------------------------------------------------------------------ cosigning

def test_first_checkpoint_is_cosigned_with_a_timestamped_cosignature(tmp_path: Path, log_key: Signer) -> None:
    signer = load_or_create_key(tmp_path, clock=lambda: NOW)
    w = Witness(WitnessStore(tmp_path / "witness.db"), signer, [log_key.verifier])
    note = checkpoint(log_key, entries(5))
    a = w.add_checkpoint(body(0, [], note))
    assert a.status == 200
    assert a.body.decode().startswith("\u2014 " + signer.name + " ") and a.body.endswith(b"\n")
    cosigned = add_signature_lines(note, a.body.decode())
    opened = open_note(cosigned, [log_key.verifier, Verifier.parse(w.vkey)])
    assert {s.name for s in opened.verified} == {ORIGIN, signer.name}
    [cosig] = [s for s in opened.verified if s.name == signer.name]
    assert cosig.timestamp == NOW
    assert w.store.latest(ORIGIN) is not None and w.store.latest(ORIGIN).size == 5  # type: ignore[union-attr]


def test_a_consistent_larger_tree_is_cosigned(witness: Witness, log_key: Signer) -> None:
    assert submit(witness, log_key, [], entries(3))[0] == 200
    assert submit(witness, log_key, entries(3), entries(8))[0] == 200
    assert submit(witness, log_key, entries(8), entries(300))[0] == 200
    stored = witness.store.latest(ORIGIN)
    assert stored is not None and (stored.size, stored.root) == (300, mth(entries(300)))


def test_the_same_tree_again_is_cosigned_again(witness: Witness, log_key: Signer) -> None:
    assert submit(witness, log_key, [], entries(4))[0] == 200
    assert submit(witness, log_key, entries(4), entries(4))[0] == 200


def test_the_served_checkpoint_carries_the_log_signature_and_the_cosignature(witness: Witness, log_key: Signer) -> None:
    submit(witness, log_key, [], entries(7))
    a = witness.checkpoint(hashlib.sha256(ORIGIN.encode()).hexdigest())
    assert a.status == 200
    opened = open_note(a.body, [log_key.verifier, Verifier.parse(witness.vkey)])
    assert len(opened.verified) == 2 and not opened.unverified
    assert witness.checkpoint("0" * 64).status == 404
    assert witness.checkpoint("not-a-hash").status == 404


# ------------------------------------------------------------------------------------------------ refusals

def test_an_old_size_that_is_not_the_witnesses_own_is_409_with_its_size(witness: Witness, log_key: Signer) -> None:
    submit(witness, log_key, [], entries(10))
    a = witness.add_checkpoint(body(0, [], checkpoint(log_key, entries(12))))
    assert (a.status, a.body, a.content_type) == (409, b"10\n", SIZE_CONTENT_TYPE)
    a = witness.add_checkpoint(body(11, consistency(11, entries(12)), checkpoint(log_key, entries(12))))
    assert (a.status, a.body) == (409, b"10\n")


def test_a_rollback_to_a_smaller_tree_is_never_cosigned(witness: Witness, log_key: Signer) -> None:
    submit(witness, log_key, [], entries(10))
    # The CA restored from an older copy: it knows only 6 entries. Whatever old size it claims, no cosignature.
    assert witness.add_checkpoint(body(0, [], checkpoint(log_key, entries(6)))).status == 409
    assert witness.add_checkpoint(body(10, [], checkpoint(log_key, entries(6)))).status == 400
    assert witness.add_checkpoint(body(6, [], checkpoint(log_key, entries(6)))).status == 409
    assert witness.store.latest(ORIGIN).size == 10  # type: ignore[union-attr]


def test_a_forked_tree_is_refused_with_422_and_kept_as_evidence(witness: Witness, log_key: Signer) -> None:
    submit(witness, log_key, [], entries(10))
    forked = entries(10)
    forked[3] = b'{"seq":4,"rewritten":true}'
    forked += entries(16)[10:]
    status, text = submit(witness, log_key, forked[:10], forked)  # the fork's own, internally valid proof
    assert status == 422 and b"consistency proof" in text
    # Same size, other root: also a fork.
    assert submit(witness, log_key, entries(10), forked[:10])[0] == 422
    stored = witness.store.latest(ORIGIN)
    assert stored is not None and (stored.size, stored.root) == (10, mth(entries(10)))
    assert [s for s, _ in witness.store.refusals(ORIGIN)] == [422, 422]


def test_a_tampered_proof_is_422(witness: Witness, log_key: Signer) -> None:
    submit(witness, log_key, [], entries(5))
    proof = consistency(5, entries(9))
    proof[1] = bytes(32)
    assert witness.add_checkpoint(body(5, proof, checkpoint(log_key, entries(9)))).status == 422
    assert witness.add_checkpoint(body(5, [], checkpoint(log_key, entries(9)))).status == 422


def test_proof_lines_with_old_size_zero_are_422(witness: Witness, log_key: Signer) -> None:
    assert witness.add_checkpoint(body(0, [bytes(32)], checkpoint(log_key, entries(3)))).status == 422


def test_an_empty_tree_must_have_the_empty_root(witness: Witness, log_key: Signer) -> None:
    bad = sign_checkpoint(Checkpoint(ORIGIN, 0, bytes(32)), log_key)
    assert witness.add_checkpoint(body(0, [], bad)).status == 422
    good = sign_checkpoint(Checkpoint(ORIGIN, 0, EMPTY_ROOT), log_key)
    assert witness.add_checkpoint(body(0, [], good)).status == 200


def test_unknown_origin_is_404(witness: Witness) -> None:
    other = Signer.generate("someone-else/log")
    assert witness.add_checkpoint(body(0, [], checkpoint(other, entries(2)))).status == 404


def test_a_checkpoint_not_signed_by_the_log_key_is_403(witness: Witness, log_key: Signer) -> None:
    impostor = Signer.generate(ORIGIN)  # same name, other key: an unknown key, so no trusted signature
    assert witness.add_checkpoint(body(0, [], checkpoint(impostor, entries(2)))).status == 403
    note = checkpoint(log_key, entries(2))
    text, sig = note.rsplit(" ", 1)
    raw = bytearray(base64.b64decode(sig))
    raw[-1] ^= 1
    assert witness.add_checkpoint(body(0, [], text + " " + base64.b64encode(bytes(raw)).decode() + "\n")).status == 403
    assert witness.store.latest(ORIGIN) is None


@pytest.mark.parametrize(("raw", "names"), [
    (b"", "old size line"), (b"old 01\n\n", "old size line"), (b"old -1\n\n", "old size line"),
    (b"new 1\n\n", "old size line"), (b"old 1\nnot base64!\n\n", "line 1 is not base64"),
    (b"old 1\nAAAA\n\n", "32-byte hash"), (b"old 0\n", "blank line"), (b"old 0\n\n", "checkpoint"),
    (b"old 0\n\nnot a note\n", "checkpoint"), (b"\xff\xfe", "UTF-8"),
    (b"old 1\n" + b"".join(base64.b64encode(bytes(32)) + b"\n" for _ in range(64)) + b"\n", "more than 63"),
])
def test_malformed_requests_are_400_naming_the_part(witness: Witness, raw: bytes, names: str) -> None:
    a = witness.add_checkpoint(raw)
    assert a.status == 400
    assert names in a.body.decode()


def test_old_size_above_the_checkpoint_is_400(witness: Witness, log_key: Signer) -> None:
    assert witness.add_checkpoint(body(9, [], checkpoint(log_key, entries(3)))).status == 400


def test_parse_keeps_the_checkpoint_text_whole() -> None:
    req = parse_add_checkpoint(b"old 2\n" + base64.b64encode(bytes(32)) + b"\n\norigin\n3\nroot\n\n\xe2\x80\x94 x y\n")
    assert (req.old_size, req.proof, req.note_text) == (2, (bytes(32),), "origin\n3\nroot\n\n\u2014 x y\n")


# ------------------------------------------------------------------------------------------------ durability

def test_state_survives_a_restart(tmp_path: Path, log_key: Signer) -> None:
    w1 = Witness(WitnessStore(tmp_path / "witness.db"), load_or_create_key(tmp_path), [log_key.verifier])
    assert submit(w1, log_key, [], entries(20))[0] == 200
    w1.store.close()
    w2 = Witness(WitnessStore(tmp_path / "witness.db"), load_or_create_key(tmp_path), [log_key.verifier])
    assert w2.vkey == w1.vkey
    assert w2.add_checkpoint(body(0, [], checkpoint(log_key, entries(21)))).body == b"20\n"
    assert submit(w2, log_key, entries(20), entries(21))[0] == 200


def test_racing_submissions_never_roll_the_witness_back(tmp_path: Path, log_key: Signer) -> None:
    w = Witness(WitnessStore(tmp_path / "witness.db"), load_or_create_key(tmp_path), [log_key.verifier])
    submit(w, log_key, [], entries(8))
    results: list[int] = []
    sizes = [9, 10, 11, 12, 13, 14, 15, 16]

    def go(n: int) -> None:
        results.append(submit(w, log_key, entries(8), entries(n))[0])

    threads = [threading.Thread(target=go, args=(n,)) for n in sizes]
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    assert sorted(results) == [200] + [409] * 7  # all claimed old size 8: exactly one wins
    assert w.store.latest(ORIGIN).size in sizes  # type: ignore[union-attr]


# ------------------------------------------------------------------------------------------------ keys

def test_the_key_is_created_once_private_and_named(tmp_path: Path) -> None:
    s1 = load_or_create_key(tmp_path / "w")
    mode = stat.S_IMODE((tmp_path / "w" / "witness.key").stat().st_mode)
    assert mode == 0o600
    s2 = load_or_create_key(tmp_path / "w")
    assert s1.verifier == s2.verifier
    assert s1.verifier.alg == ALG_COSIGNATURE_V1 and s1.name.startswith("veriros-witness/")
    v = Verifier.parse(s1.verifier.vkey)
    assert base64.b64decode(v.vkey.split("+", 2)[2])[0] == 0x04
    with pytest.raises(WitnessError, match="is named"):
        load_or_create_key(tmp_path / "w", "other.example/w1")
    assert load_or_create_key(tmp_path / "n", "witness.example/w1").name == "witness.example/w1"


def test_a_corrupt_key_file_is_an_error_without_its_contents(tmp_path: Path) -> None:
    (tmp_path / "witness.key").write_text("PRIVATE+KEY+secret-material\n")
    with pytest.raises(WitnessError, match="does not hold a witness signer key") as info:
        load_or_create_key(tmp_path)
    assert "secret-material" not in str(info.value)


def test_log_keys_must_be_note_keys() -> None:
    log_key = Signer.generate(ORIGIN)
    assert parse_log_key(log_key.verifier.vkey + "\n") == log_key.verifier
    with pytest.raises(WitnessError, match="type 0x01"):
        parse_log_key(Signer.generate("w", ALG_COSIGNATURE_V1).verifier.vkey)
    with pytest.raises(WitnessError, match="log key"):
        parse_log_key("garbage")


# ------------------------------------------------------------------------------------------------ HTTP

def test_http_interface(witness: Witness, log_key: Signer) -> None:
    with TestClient(create_witness_app(witness)) as client:
        r = client.post("/add-checkpoint", content=body(0, [], checkpoint(log_key, entries(4))))
        assert r.status_code == 200 and r.text.startswith("\u2014 ")
        r = client.post("/add-checkpoint", content=body(0, [], checkpoint(log_key, entries(5))))
        assert (r.status_code, r.text, r.headers["content-type"]) == (409, "4\n", SIZE_CONTENT_TYPE)
        r = client.post("/add-checkpoint", content=b"old x\n")
        assert r.status_code == 400 and "old size line" in r.text and "Traceback" not in r.text
        assert client.post("/add-checkpoint", content=b"x" * (1 << 20 + 1)).status_code == 413
        assert client.get("/add-checkpoint").status_code == 405
        r = client.get(f"/{hashlib.sha256(ORIGIN.encode()).hexdigest()}/checkpoint")
        assert r.status_code == 200 and r.text.startswith(ORIGIN + "\n4\n")
        assert client.get("/key").text.strip() == witness.vkey
        assert client.get("/healthz").status_code == 200
