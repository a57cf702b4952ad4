"""Signed notes against the reference vectors of Go's golang.org/x/mod/sumdb/note (the C2SP signed-note origin)."""

from __future__ import annotations

import pytest

from app.transparency.note import (
    ALG_COSIGNATURE_V1,
    ALG_ED25519,
    InvalidSignature,
    MalformedNote,
    NoteError,
    Signer,
    UnverifiedNote,
    Verifier,
    add_signature_lines,
    cosignature_message,
    key_id,
    open_note,
    parse_note,
    sign_note,
)

VKEY = "PeterNeumann+c74f20a3+ARpc2QcUPDhMQegwxbzhKqiBfsVkmqq/LDE4izWy10TW"
SKEY = "PRIVATE+KEY+PeterNeumann+c74f20a3+AYEKFALVFGyNhPJEMzD1QIDr+Y7hfZx09iUvxdXHKDFz"
ENOCH_VKEY = "EnochRoot+af0cfe78+ATtqJ7zOtqQtYqOo0CpvDXNlMhV3HeJDpjrASKGLWdop"
TEXT = "If you think cryptography is the answer to your problem,\nthen you don't know what your problem is.\n"
PETER_SIG = ("\u2014 PeterNeumann x08go/ZJkuBS9UG/SffcvIAQxVBtiFupLLr8pAcElZInNIuGUgYN1FFYC2pZSNXgKvqfqdngotpRZb6"
             "KE6RyyBwJnAM=\n")
ENOCH_SIG = ("\u2014 EnochRoot rwz+eBzmZa0SO3NbfRGzPCpDckykFXSdeX+MNtCOXm2/5n2tiOHp+vAF1aGrQ5ovTG01oOTGwnWLox33WWd1"
             "RvMc+QQ=\n")


def test_reference_keys_parse_and_round_trip() -> None:
    v = Verifier.parse(VKEY)
    assert (v.name, v.key_id, v.alg) == ("PeterNeumann", 0xC74F20A3, ALG_ED25519)
    assert v.vkey == VKEY
    s = Signer.parse(SKEY)
    assert s.verifier == v
    assert s.skey == SKEY
    assert key_id(v.name, ALG_ED25519, v.public_key) == 0xC74F20A3


def test_signing_reproduces_the_reference_note_byte_for_byte() -> None:
    assert sign_note(TEXT, Signer.parse(SKEY)) == TEXT + "\n" + PETER_SIG


def test_open_verifies_known_keys_and_sets_aside_unknown_ones() -> None:
    peter, enoch = Verifier.parse(VKEY), Verifier.parse(ENOCH_VKEY)
    opened = open_note(TEXT + "\n" + PETER_SIG + ENOCH_SIG, [peter])
    assert opened.text == TEXT
    assert [s.name for s in opened.verified] == ["PeterNeumann"]
    assert [s.name for s in opened.unverified] == ["EnochRoot"]
    both = open_note(TEXT + "\n" + PETER_SIG + ENOCH_SIG, [peter, enoch])
    assert [s.name for s in both.verified] == ["PeterNeumann", "EnochRoot"]
    assert both.verified_by(enoch)


def test_a_note_without_a_known_signature_is_unverified() -> None:
    with pytest.raises(UnverifiedNote, match="no verifiable signatures"):
        open_note(TEXT + "\n" + PETER_SIG + ENOCH_SIG, [])


def test_a_bad_signature_by_a_known_key_rejects_the_whole_note() -> None:
    bad = PETER_SIG[:60] + "ABCD" + PETER_SIG[60:]
    with pytest.raises(InvalidSignature, match="PeterNeumann\\+c74f20a3"):
        open_note(TEXT + "\n" + bad, [Verifier.parse(VKEY)])
    altered = TEXT.replace("answer", "Answer")
    with pytest.raises(InvalidSignature):
        open_note(altered + "\n" + PETER_SIG, [Verifier.parse(VKEY)])


def test_same_name_other_key_id_is_ignored_not_trusted() -> None:
    # A signature line with the right name but another key id belongs to an unknown key.
    other = Signer.generate("PeterNeumann")
    note = sign_note(TEXT, other)
    with pytest.raises(UnverifiedNote):
        open_note(note, [Verifier.parse(VKEY)])


def test_duplicate_signature_lines_count_once() -> None:
    opened = open_note(TEXT + "\n" + PETER_SIG + PETER_SIG, [Verifier.parse(VKEY)])
    assert len(opened.verified) == 1


@pytest.mark.parametrize("message", [
    TEXT,
    TEXT + "\n",
    TEXT + "\n" + PETER_SIG[:-1],
    "\x01" + TEXT + "\n" + PETER_SIG,
    TEXT + "\n" + "\u2014 Bad Name x08go/ZJkuBS9UG/SffcvIAQxVBtiFupLLr8pAcElZInNIuGUgYN1FFYC2pZSNXgKvqfqdngotpRZb6KE6R"
                  "yyBwJnAM=\n",
    TEXT + "\n" + PETER_SIG + "Unexpected line.\n",
    TEXT + "\n" + "\u2014 PeterNeumann AAAA\n",
    TEXT + "\n" + PETER_SIG * 101,
])
def test_malformed_notes_are_refused(message: str) -> None:
    with pytest.raises(MalformedNote):
        open_note(message, [Verifier.parse(VKEY)])


def test_invalid_utf8_is_refused() -> None:
    with pytest.raises(MalformedNote, match="UTF-8"):
        parse_note(b"\xff" + (TEXT + "\n" + PETER_SIG).encode())


def test_every_mangling_of_the_verifier_key_is_refused() -> None:
    for i in range(len(VKEY)):
        mangled = VKEY[:i] + chr(ord(VKEY[i]) + 1) + VKEY[i + 1:]
        with pytest.raises(MalformedNote):
            Verifier.parse(mangled)
    for cut in (VKEY[:-1], VKEY[1:], VKEY + "+", "PeterNeumann+c74f20a3"):
        with pytest.raises(MalformedNote):
            Verifier.parse(cut)


def test_every_mangling_of_the_signer_key_is_refused() -> None:
    for i in range(len(SKEY)):
        mangled = SKEY[:i] + chr(ord(SKEY[i]) + 1) + SKEY[i + 1:]
        with pytest.raises(NoteError):
            Signer.parse(mangled)


def test_signer_repr_hides_the_private_key() -> None:
    s = Signer.parse(SKEY)
    assert "AYEKFALV" not in repr(s)
    assert VKEY in repr(s)


def test_text_must_end_in_a_newline_and_hold_no_controls() -> None:
    s = Signer.parse(SKEY)
    with pytest.raises(MalformedNote, match="newline"):
        sign_note("abc", s)
    with pytest.raises(MalformedNote, match="control"):
        sign_note("a\tb\n", s)


def test_cosignature_v1_signs_header_time_and_text() -> None:
    witness = Signer.generate("witness.example/w1", ALG_COSIGNATURE_V1)
    witness_at = Signer.parse(witness.skey, clock=lambda: 1679315147)
    body = "example.com/behind-the-sofa\n20852163\nCsUYapGGPo4dkMgIAUqom/Xajj7h2fB2MPA3j2jxq2I=\n"
    note = sign_note(body, witness_at)
    [sig] = parse_note(note).signatures
    assert sig.timestamp == 1679315147
    assert cosignature_message(1679315147, body) == (
        b"cosignature/v1\ntime 1679315147\n" + body.encode())
    opened = open_note(note, [witness.verifier])
    assert opened.verified_by(witness.verifier)
    # The same key as a plain note key has another key id: it does not vouch for the cosignature.
    plain = Verifier.from_public_key(witness.name, witness.verifier.public_key, ALG_ED25519)
    assert plain.key_id != witness.key_id
    with pytest.raises(UnverifiedNote):
        open_note(note, [plain])


def test_add_signature_lines_merges_and_refuses_garbage() -> None:
    log = Signer.parse(SKEY)
    witness = Signer.generate("witness.example/w1", ALG_COSIGNATURE_V1)
    note = sign_note(TEXT, log)
    cosig = parse_note(sign_note(TEXT, witness)).signatures[0].line
    merged = add_signature_lines(note, cosig)
    opened = open_note(merged, [log.verifier, witness.verifier])
    assert len(opened.verified) == 2
    assert add_signature_lines(merged, cosig) == merged
    with pytest.raises(MalformedNote):
        add_signature_lines(note, "not a signature\n")
