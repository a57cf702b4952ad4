"""C2SP checkpoints (c2sp.org/tlog-checkpoint): the signed tree head of the transparency log.

The note text is ``<origin>\\n<tree size>\\n<base64 root hash>\\n`` and optional non-empty extension lines
(the CA writes none). The CA signs it with its log key, whose key name equals the origin (SPEC §13).
Pure values and functions, shared by the CA, the witness and the offline verifier.
"""

from __future__ import annotations

import base64
import binascii
import re
from collections.abc import Iterable
from dataclasses import dataclass

from app.transparency.note import MalformedNote, OpenedNote, Signer, Verifier, open_note, sign_note

MAX_TREE_SIZE = 2**63 - 1
_SIZE = re.compile(r"0|[1-9][0-9]{0,18}")


class CheckpointError(MalformedNote):
    """A note's text is not a well-formed checkpoint, or is not the expected log's."""


@dataclass(frozen=True, slots=True)
class Checkpoint:
    """A tree head: origin, size (number of leaves) and the RFC 6962 root hash (32 bytes)."""

    origin: str
    size: int
    root_hash: bytes
    extensions: tuple[str, ...] = ()

    def __post_init__(self) -> None:
        if not self.origin or any(ord(c) < 0x20 for c in self.origin):
            raise CheckpointError("the origin must be a non-empty line")
        if not 0 <= self.size <= MAX_TREE_SIZE:
            raise CheckpointError("the tree size is out of range")
        if len(self.root_hash) != 32:
            raise CheckpointError("the root hash must be 32 bytes (SHA-256)")
        if any(not e or any(ord(c) < 0x20 for c in e) for e in self.extensions):
            raise CheckpointError("extension lines must be non-empty single lines")

    @property
    def body(self) -> str:
        """The note text: origin, size and base64 root, each followed by a newline (then any extensions)."""
        lines = [self.origin, str(self.size), base64.b64encode(self.root_hash).decode("ascii"), *self.extensions]
        return "".join(line + "\n" for line in lines)

    @classmethod
    def parse(cls, text: str) -> Checkpoint:
        """Parse a checkpoint's note text (not the signatures: see `open_checkpoint`)."""
        if not text.endswith("\n"):
            raise CheckpointError("a checkpoint's text ends in a newline")
        lines = text[:-1].split("\n")
        if len(lines) < 3:
            raise CheckpointError("a checkpoint has an origin, a size and a root hash line")
        origin, size_text, root_text, *extensions = lines
        if not _SIZE.fullmatch(size_text):
            raise CheckpointError("the tree size must be a decimal without leading zeroes")
        try:
            root = base64.b64decode(root_text.encode("ascii"), validate=True)
        except (binascii.Error, UnicodeEncodeError, ValueError):
            raise CheckpointError("the root hash is not base64") from None
        if base64.b64encode(root).decode("ascii") != root_text:
            raise CheckpointError("the root hash is not canonical base64")
        return cls(origin, int(size_text), root, tuple(extensions))


def sign_checkpoint(checkpoint: Checkpoint, signer: Signer) -> str:
    """The checkpoint as a signed note; the signer's key name must be the origin."""
    if signer.name != checkpoint.origin:
        raise CheckpointError(f"the log key is named {signer.name!r}, not the origin {checkpoint.origin!r}")
    return sign_note(checkpoint.body, signer)


def open_checkpoint(message: str | bytes, log_key: Verifier,
                    extra_verifiers: Iterable[Verifier] = ()) -> tuple[Checkpoint, OpenedNote]:
    """Verify a signed checkpoint: the log key must have signed it and its name must be the origin.

    `extra_verifiers` (witness keys) are checked too when their signatures are present; see
    `OpenedNote.verified` for which ones were. Raises a NoteError subclass otherwise.
    """
    opened = open_note(message, [log_key, *extra_verifiers])
    if not opened.verified_by(log_key):
        raise CheckpointError(f"the checkpoint is not signed by the log key {log_key.name}")
    cp = Checkpoint.parse(opened.text)
    if cp.origin != log_key.name:
        raise CheckpointError(f"the checkpoint's origin {cp.origin!r} is not the log key's name {log_key.name!r}")
    return cp, opened
