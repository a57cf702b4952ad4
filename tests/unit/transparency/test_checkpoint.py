"""Checkpoints: the C2SP tlog-checkpoint body, parsing edge cases, signing by the origin's key."""

from __future__ import annotations

import base64
import hashlib

import pytest

from app.transparency.checkpoint import Checkpoint, CheckpointError, open_checkpoint, sign_checkpoint
from app.transparency.note import InvalidSignature, Signer, UnverifiedNote

SPEC_BODY = "example.com/behind-the-sofa\n20852163\nCsUYapGGPo4dkMgIAUqom/Xajj7h2fB2MPA3j2jxq2I=\n"


def test_the_spec_example_round_trips() -> None:
    cp = Checkpoint.parse(SPEC_BODY)
    assert cp.origin == "example.com/behind-the-sofa"
    assert cp.size == 20852163
    assert cp.root_hash == base64.b64decode("CsUYapGGPo4dkMgIAUqom/Xajj7h2fB2MPA3j2jxq2I=")
    assert cp.body == SPEC_BODY


def test_empty_tree_and_extension_lines() -> None:
    empty = Checkpoint("o", 0, hashlib.sha256(b"").digest())
    assert empty.body.split("\n")[1] == "0"
    assert Checkpoint.parse(empty.body) == empty
    ext = Checkpoint.parse(SPEC_BODY + "extra line\n")
    assert ext.extensions == ("extra line",)
    assert ext.body == SPEC_BODY + "extra line\n"


@pytest.mark.parametrize("text,match", [
    ("example.com/x\n012\nCsUYapGGPo4dkMgIAUqom/Xajj7h2fB2MPA3j2jxq2I=\n", "leading zeroes"),
    ("example.com/x\n-1\nCsUYapGGPo4dkMgIAUqom/Xajj7h2fB2MPA3j2jxq2I=\n", "decimal"),
    ("example.com/x\n1\nCsUYapGGPo4dkMgIAUqom/Xajj7h2fB2MPA3j2jxq2I=", "newline"),
    ("example.com/x\n1\n", "origin, a size and a root"),
    ("example.com/x\n1\nnot base64!\n", "base64"),
    ("example.com/x\n1\nAAAA\n", "32 bytes"),
    ("\n1\nCsUYapGGPo4dkMgIAUqom/Xajj7h2fB2MPA3j2jxq2I=\n", "origin"),
    (SPEC_BODY + "\n", "extension"),
    ("example.com/x\n99999999999999999999\nCsUYapGGPo4dkMgIAUqom/Xajj7h2fB2MPA3j2jxq2I=\n", "size"),
])
def test_malformed_bodies_are_refused(text: str, match: str) -> None:
    with pytest.raises(CheckpointError, match=match):
        Checkpoint.parse(text)


def test_sign_and_open_with_the_log_key() -> None:
    log = Signer.generate("veriros-ca/0123456789abcdef")
    cp = Checkpoint(log.name, 5, bytes(range(32)))
    note = sign_checkpoint(cp, log)
    got, opened = open_checkpoint(note, log.verifier)
    assert got == cp
    assert opened.verified_by(log.verifier)


def test_the_key_name_must_be_the_origin() -> None:
    log = Signer.generate("veriros-ca/a")
    with pytest.raises(CheckpointError, match="origin"):
        sign_checkpoint(Checkpoint("veriros-ca/b", 1, bytes(32)), log)


def test_another_logs_checkpoint_or_an_altered_size_is_refused() -> None:
    log, other = Signer.generate("log.example/a"), Signer.generate("log.example/a")
    note = sign_checkpoint(Checkpoint(log.name, 3, bytes(32)), log)
    with pytest.raises(UnverifiedNote):
        open_checkpoint(note, other.verifier)
    with pytest.raises(InvalidSignature):
        open_checkpoint(note.replace("\n3\n", "\n4\n"), log.verifier)
