"""C2SP signed notes (c2sp.org/signed-note) with Ed25519 keys, and Ed25519 cosignatures (c2sp.org/tlog-cosignature).

A note is UTF-8 text ending in a newline, a blank line, then one or more signature lines
``— <key name> base64(4-byte key id || signature)``. Keys are written the way Go's
golang.org/x/mod/sumdb/note writes them, so keys made here work with the standard tools and back:

* verifier key: ``<name>+<8 hex key id>+<base64(type byte || 32-byte public key)>``
* signer key:   ``PRIVATE+KEY+<name>+<8 hex key id>+<base64(type byte || 32-byte seed)>``

with ``key id = SHA-256(name || 0x0A || type byte || public key)[:4]``. Type 0x01 signs the note text
itself (the log's checkpoints); type 0x04 is a witness cosignature (`cosignature/v1`): an 8-byte
big-endian timestamp followed by an Ed25519 signature over ``"cosignature/v1\\ntime <T>\\n" || text``.

Pure functions and frozen values only (no database, no web framework): the CA, the witness and the
offline verifier all import this module.
"""

from __future__ import annotations

import base64
import binascii
import hashlib
import os
import re
import secrets
import time
from collections.abc import Callable, Iterable
from dataclasses import dataclass
from pathlib import Path

from cryptography.exceptions import InvalidSignature as _CryptoInvalidSignature
from cryptography.hazmat.primitives.asymmetric.ed25519 import Ed25519PrivateKey, Ed25519PublicKey
from cryptography.hazmat.primitives.serialization import Encoding, NoEncryption, PrivateFormat, PublicFormat

ALG_ED25519 = 0x01
ALG_COSIGNATURE_V1 = 0x04
SUPPORTED_ALGS = (ALG_ED25519, ALG_COSIGNATURE_V1)
SIG_PREFIX = "\u2014 "  # em dash, space
MAX_SIGNATURES = 100  # the spec asks for at least 16; Go's reference accepts up to 100
MAX_TIMESTAMP = 2**63 - 1
COSIGNATURE_HEADER = "cosignature/v1"
_HEX8 = re.compile(r"[0-9a-f]{8}")
_PRIVATE_PREFIX = "PRIVATE+KEY+"


class NoteError(ValueError):
    """A note, key or signature is malformed or does not verify (the base of this module's errors)."""


class MalformedNote(NoteError):
    """The bytes are not a well-formed signed note or key."""


class UnverifiedNote(NoteError):
    """No signature by a known key is on the note (its text must then be ignored)."""


class InvalidSignature(NoteError):
    """A signature whose key name and id match a known key does not verify: the whole note is rejected."""


def key_id(name: str, alg: int, public_key: bytes) -> int:
    """The note key id: the first 4 bytes, big-endian, of SHA-256(name || 0x0A || alg || public key)."""
    digest = hashlib.sha256(name.encode("utf-8") + b"\n" + bytes([alg]) + public_key).digest()
    return int.from_bytes(digest[:4], "big")


def valid_name(name: str) -> bool:
    """Key names are non-empty and hold neither Unicode spaces nor '+' (nor control characters)."""
    return bool(name) and "+" not in name and not any(c.isspace() or ord(c) < 0x20 for c in name)


def _b64decode(text: str) -> bytes:
    """Strict standard base64 (RFC 4648 §4): right alphabet, right padding, no whitespace."""
    try:
        raw = base64.b64decode(text.encode("ascii"), validate=True)
    except (binascii.Error, UnicodeEncodeError, ValueError):
        raise MalformedNote("not valid base64") from None
    if base64.b64encode(raw).decode("ascii") != text:
        raise MalformedNote("not canonical base64")
    return raw


def _b64(raw: bytes) -> str:
    return base64.b64encode(raw).decode("ascii")


def cosignature_message(timestamp: int, text: str | bytes) -> bytes:
    """What an Ed25519 `cosignature/v1` signs: header line, time line, then the whole note text."""
    body = text.encode("utf-8") if isinstance(text, str) else text
    return f"{COSIGNATURE_HEADER}\ntime {timestamp}\n".encode("ascii") + body


@dataclass(frozen=True, slots=True)
class Verifier:
    """A note verifier key: name, key id, algorithm byte and the 32-byte Ed25519 public key."""

    name: str
    key_id: int
    alg: int
    public_key: bytes

    @classmethod
    def from_public_key(cls, name: str, public_key: bytes, alg: int = ALG_ED25519) -> Verifier:
        """The verifier for an Ed25519 public key under `name` (key id computed)."""
        if not valid_name(name):
            raise MalformedNote(f"invalid key name {name!r}")
        if alg not in SUPPORTED_ALGS or len(public_key) != 32:
            raise MalformedNote("only Ed25519 (type 0x01) and cosignature/v1 (type 0x04) keys of 32 bytes")
        return cls(name, key_id(name, alg, public_key), alg, bytes(public_key))

    @classmethod
    def parse(cls, vkey: str) -> Verifier:
        """Parse ``<name>+<8 hex key id>+<base64(type || key)>``; the key id must match the key."""
        parts = vkey.split("+", 2)
        if len(parts) != 3:
            raise MalformedNote("a verifier key is <name>+<key id>+<key data>")
        name, hex_id, data = parts
        if not valid_name(name):
            raise MalformedNote(f"invalid key name {name!r}")
        if not _HEX8.fullmatch(hex_id):
            raise MalformedNote("the key id must be 8 lowercase hex digits")
        raw = _b64decode(data)
        if len(raw) != 33 or raw[0] not in SUPPORTED_ALGS:
            raise MalformedNote("key data must be a type byte (0x01 or 0x04) and a 32-byte Ed25519 key")
        v = cls.from_public_key(name, raw[1:], raw[0])
        if v.key_id != int(hex_id, 16):
            raise MalformedNote("the key id does not match the key")
        return v

    def __str__(self) -> str:
        return self.vkey

    @property
    def vkey(self) -> str:
        """The verifier key string (what `GET /v1/log/key` serves)."""
        return f"{self.name}+{self.key_id:08x}+{_b64(bytes([self.alg]) + self.public_key)}"

    def verify(self, text: bytes, signature: bytes) -> bool:
        """True if `signature` (without the 4-byte key id) is this key's over the note text `text`."""
        if self.alg == ALG_COSIGNATURE_V1:
            if len(signature) != 72:
                return False
            ts = int.from_bytes(signature[:8], "big")
            if ts > MAX_TIMESTAMP:
                return False
            message, sig = cosignature_message(ts, text), signature[8:]
        else:
            if len(signature) != 64:
                return False
            message, sig = text, signature
        try:
            Ed25519PublicKey.from_public_bytes(self.public_key).verify(sig, message)
        except _CryptoInvalidSignature:
            return False
        return True


class Signer:
    """A note signer: an Ed25519 private key under a name; type 0x01 (note) or 0x04 (cosignature/v1).

    The private key never appears in a repr; `skey` is written only to the key file.
    """

    def __init__(self, name: str, private_key: Ed25519PrivateKey, alg: int = ALG_ED25519, *,
                 clock: Callable[[], float] = time.time) -> None:
        public = private_key.public_key().public_bytes(Encoding.Raw, PublicFormat.Raw)
        self.verifier = Verifier.from_public_key(name, public, alg)
        self._key = private_key
        self._clock = clock

    @classmethod
    def generate(cls, name: str, alg: int = ALG_ED25519) -> Signer:
        """A fresh random key."""
        return cls(name, Ed25519PrivateKey.generate(), alg)

    @classmethod
    def parse(cls, skey: str, *, clock: Callable[[], float] = time.time) -> Signer:
        """Parse ``PRIVATE+KEY+<name>+<8 hex key id>+<base64(type || 32-byte seed)>`` (key id checked)."""
        if not skey.startswith(_PRIVATE_PREFIX):
            raise MalformedNote("a signer key starts with PRIVATE+KEY+")
        parts = skey[len(_PRIVATE_PREFIX):].split("+", 2)
        if len(parts) != 3:
            raise MalformedNote("a signer key is PRIVATE+KEY+<name>+<key id>+<key data>")
        name, hex_id, data = parts
        if not valid_name(name) or not _HEX8.fullmatch(hex_id):
            raise MalformedNote("invalid key name or key id in signer key")
        raw = _b64decode(data)
        if len(raw) != 33 or raw[0] not in SUPPORTED_ALGS:
            raise MalformedNote("signer key data must be a type byte and a 32-byte Ed25519 seed")
        s = cls(name, Ed25519PrivateKey.from_private_bytes(raw[1:]), raw[0], clock=clock)
        if s.key_id != int(hex_id, 16):
            raise MalformedNote("the key id does not match the key")
        return s

    def __repr__(self) -> str:
        return f"Signer({self.verifier.vkey!r})"

    @property
    def name(self) -> str:
        return self.verifier.name

    @property
    def key_id(self) -> int:
        return self.verifier.key_id

    @property
    def skey(self) -> str:
        """The signer key string (secret: store it 0600, never log it)."""
        seed = self._key.private_bytes(Encoding.Raw, PrivateFormat.Raw, NoEncryption())
        return f"{_PRIVATE_PREFIX}{self.name}+{self.key_id:08x}+{_b64(bytes([self.verifier.alg]) + seed)}"

    def sign(self, text: bytes) -> bytes:
        """The signature over the note text (for cosignatures: the 8-byte timestamp, then the signature)."""
        if self.verifier.alg == ALG_COSIGNATURE_V1:
            ts = int(self._clock())
            if not 0 <= ts <= MAX_TIMESTAMP:
                raise NoteError("clock out of range for a cosignature timestamp")
            return ts.to_bytes(8, "big") + self._key.sign(cosignature_message(ts, text))
        return self._key.sign(text)


@dataclass(frozen=True, slots=True)
class Signature:
    """One signature line: key name, key id and the signature bytes after the key id."""

    name: str
    key_id: int
    signature: bytes

    @property
    def line(self) -> str:
        """``— <name> <base64(key id || signature)>`` and a newline."""
        return f"{SIG_PREFIX}{self.name} {_b64(self.key_id.to_bytes(4, 'big') + self.signature)}\n"

    @property
    def timestamp(self) -> int | None:
        """The cosignature time, if this is a cosignature/v1 signature (72 bytes), else None."""
        return int.from_bytes(self.signature[:8], "big") if len(self.signature) == 72 else None


@dataclass(frozen=True, slots=True)
class Note:
    """A note's text (with its final newline) and its signature lines, as parsed (nothing verified yet)."""

    text: str
    signatures: tuple[Signature, ...]

    def format(self) -> str:
        """The note as bytes on the wire: text, blank line, signature lines."""
        return self.text + "\n" + "".join(s.line for s in self.signatures)


@dataclass(frozen=True, slots=True)
class OpenedNote:
    """A note whose signatures were checked: those by known keys (all valid) and those by unknown keys."""

    text: str
    verified: tuple[Signature, ...]
    unverified: tuple[Signature, ...]

    def verified_by(self, verifier: Verifier) -> bool:
        return any(s.name == verifier.name and s.key_id == verifier.key_id for s in self.verified)


def _check_text(text: str) -> None:
    if not text.endswith("\n"):
        raise MalformedNote("note text must end in a newline")
    if any(ord(c) < 0x20 and c != "\n" for c in text):
        raise MalformedNote("note text holds a control character")
    try:
        text.encode("utf-8")
    except UnicodeEncodeError:
        raise MalformedNote("note text is not valid UTF-8") from None


def _parse_signature_line(line: str) -> Signature:
    if not line.startswith(SIG_PREFIX):
        raise MalformedNote("a signature line starts with an em dash and a space")
    name, sep, b64 = line[len(SIG_PREFIX):].partition(" ")
    if not sep or not valid_name(name):
        raise MalformedNote("a signature line is '— <name> <base64>'")
    raw = _b64decode(b64)
    if len(raw) < 5:
        raise MalformedNote("a signature is a 4-byte key id and at least one byte")
    return Signature(name, int.from_bytes(raw[:4], "big"), raw[4:])


def parse_note(message: str | bytes) -> Note:
    """Split a signed note into its text and signature lines (syntax only; see `open_note`)."""
    if isinstance(message, bytes):
        try:
            message = message.decode("utf-8")
        except UnicodeDecodeError:
            raise MalformedNote("a note must be valid UTF-8") from None
    if any(ord(c) < 0x20 and c != "\n" for c in message):
        raise MalformedNote("a note must not hold control characters other than newline")
    split = message.rfind("\n\n")
    if split < 0:
        raise MalformedNote("no blank line separates the text from the signatures")
    text, sig_block = message[:split + 1], message[split + 2:]
    _check_text(text)
    if not sig_block or not sig_block.endswith("\n"):
        raise MalformedNote("a note needs at least one signature line, each ending in a newline")
    lines = sig_block[:-1].split("\n")
    if len(lines) > MAX_SIGNATURES:
        raise MalformedNote(f"more than {MAX_SIGNATURES} signatures")
    return Note(text, tuple(_parse_signature_line(line) for line in lines))


def sign_note(text: str, *signers: Signer) -> str:
    """The note `text` signed by each signer (at least one)."""
    _check_text(text)
    if not signers:
        raise NoteError("sign_note needs at least one signer")
    data = text.encode("utf-8")
    sigs = tuple(Signature(s.name, s.key_id, s.sign(data)) for s in signers)
    return Note(text, sigs).format()


def open_note(message: str | bytes | Note, verifiers: Iterable[Verifier]) -> OpenedNote:
    """Parse and verify: every signature by a known key (same name and key id) must verify, at least one must.

    Signatures by unknown keys are kept aside, never trusted. A duplicate of a signature line counts once.
    Raises MalformedNote, InvalidSignature or UnverifiedNote.
    """
    note = message if isinstance(message, Note) else parse_note(message)
    known: dict[tuple[str, int], Verifier] = {}
    ambiguous: set[tuple[str, int]] = set()
    for v in verifiers:
        k = (v.name, v.key_id)
        if k in known and known[k] != v:
            ambiguous.add(k)
        known[k] = v
    data = note.text.encode("utf-8")
    verified: list[Signature] = []
    unverified: list[Signature] = []
    for s in note.signatures:
        k = (s.name, s.key_id)
        key = known.get(k)
        if key is None:
            if s not in unverified:
                unverified.append(s)
            continue
        if k in ambiguous:
            raise NoteError(f"ambiguous key {s.name}+{s.key_id:08x}")
        if not key.verify(data, s.signature):
            raise InvalidSignature(f"invalid signature for key {s.name}+{s.key_id:08x}")
        if s not in verified:
            verified.append(s)
    if not verified:
        raise UnverifiedNote("note has no verifiable signatures")
    return OpenedNote(note.text, tuple(verified), tuple(unverified))


def add_signature_lines(note_text: str, lines: str) -> str:
    """A signed note with further signature lines appended (e.g. a witness's cosignatures).

    The lines are parsed first, so malformed witness answers are refused rather than published.
    """
    base = parse_note(note_text)
    extra = parse_note(base.text + "\n" + lines).signatures
    merged = list(base.signatures)
    for s in extra:
        if s not in merged:
            merged.append(s)
    return Note(base.text, tuple(merged)).format()


def create_key_file(path: Path, skey: str) -> None:
    """Write a signer key file once: 0600, fsynced with its directory, atomically; never replaces an existing
    file (a concurrent creator's key wins and this one is dropped). Raises OSError."""
    tmp = path.with_name(f".{path.name}.{secrets.token_hex(4)}.tmp")
    try:
        fd = os.open(tmp, os.O_WRONLY | os.O_CREAT | os.O_EXCL, 0o600)
        try:
            os.fchmod(fd, 0o600)
            os.write(fd, (skey + "\n").encode("ascii"))
            os.fsync(fd)
        finally:
            os.close(fd)
        try:
            os.link(tmp, path)  # atomic, and refuses to replace an existing key
        except FileExistsError:
            pass
        dfd = os.open(path.parent, os.O_RDONLY)
        try:
            os.fsync(dfd)
        finally:
            os.close(dfd)
    finally:
        tmp.unlink(missing_ok=True)
