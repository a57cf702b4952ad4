"""Checkpoint notes split for the log page: the log's signature and witness cosignatures with their ages."""

from __future__ import annotations

import base64
from datetime import datetime, timezone

import pytest

from app.ui.notes import NoteFormatError, parse_checkpoint


def line(name: str, raw: bytes) -> str:
    return f"\u2014 {name} {base64.b64encode(raw).decode()}\n"


NOTE = ("veriros-ca/0123456789abcdef\n42\nq2Zqm8dR1hoP4Vb3xQXgR0Nq3Smj2H5ZrsYgVw9U+yU=\n\n"
        + line("veriros-ca/0123456789abcdef", b"\x01\x02\x03\x04" + b"s" * 64)
        + line("witness.example", b"\xaa\xbb\xcc\xdd" + (1_800_000_000).to_bytes(8, "big") + b"c" * 64))


def test_parse_checkpoint_with_a_cosignature() -> None:
    cp = parse_checkpoint(NOTE)
    assert (cp.origin, cp.size) == ("veriros-ca/0123456789abcdef", 42)
    assert [(s.name, s.kind, s.key_id) for s in cp.signatures] == [
        ("veriros-ca/0123456789abcdef", "ed25519", "01020304"), ("witness.example", "cosignature/v1", "aabbccdd")]
    [w] = cp.cosignatures
    assert w.age_s(datetime.fromtimestamp(1_800_000_090, timezone.utc)) == 90
    assert cp.signatures[0].age_s(datetime.now(timezone.utc)) is None


@pytest.mark.parametrize("text,match", [("no blank line", "blank line"), ("o\nx\nroot\n\n", "three lines"),
                                        ("o\n1\nr\n\n- name AAAA\n", "em dash"),
                                        ("o\n1\nr\n\n\u2014 name !!!\n", "base64")])
def test_malformed_notes(text: str, match: str) -> None:
    with pytest.raises(NoteFormatError, match=match):
        parse_checkpoint(text)
