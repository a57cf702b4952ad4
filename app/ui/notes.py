"""Reading a checkpoint for the log page: the C2SP signed-note text split into its body and signature lines.

Only for display: nothing here verifies a signature (the CA signs, witnesses cosign, `veriros log verify`
and `veriros verify --witness` check). A signature line is `— <name> <base64(key id || signature)>`; a 64-byte
Ed25519 signature is the log's own (or any plain note signer's), and 8 bytes of timestamp before the 64-byte
signature make it a C2SP `cosignature/v1`, whose timestamp says when the witness saw this tree.
"""

from __future__ import annotations

import base64
import binascii
from dataclasses import dataclass
from datetime import datetime, timezone

SIG_PREFIX = "\u2014 "
ED25519_LEN = 4 + 64
COSIGNATURE_LEN = 4 + 8 + 64


@dataclass(frozen=True)
class NoteSignature:
    """One signature line: who signed, its key id, and for a cosignature when (Unix seconds)."""

    name: str
    key_id: str
    kind: str                     # "ed25519" | "cosignature/v1" | "unknown"
    timestamp: int | None = None

    def age_s(self, now: datetime) -> int | None:
        """Seconds between the cosignature's timestamp and `now` (None for plain signatures)."""
        if self.timestamp is None:
            return None
        return int(now.astimezone(timezone.utc).timestamp()) - self.timestamp


@dataclass(frozen=True)
class CheckpointView:
    """A checkpoint note as the log page shows it."""

    origin: str
    size: int
    root: str
    extensions: tuple[str, ...]
    signatures: tuple[NoteSignature, ...]

    @property
    def cosignatures(self) -> tuple[NoteSignature, ...]:
        return tuple(s for s in self.signatures if s.kind == "cosignature/v1")


class NoteFormatError(ValueError):
    """The text is not a checkpoint note."""


def parse_checkpoint(text: str) -> CheckpointView:
    """Split a checkpoint note (`<origin>\\n<size>\\n<root>\\n[extensions]\\n\\n— sig...`) for display."""
    body, sep, sigs = text.partition("\n\n")
    if not sep:
        raise NoteFormatError("a signed note has a blank line between its text and its signatures")
    lines = body.split("\n")
    if len(lines) < 3 or not lines[1].isdigit():
        raise NoteFormatError("a checkpoint's text is <origin>, <size>, <root hash> on three lines")
    signatures = []
    for line in sigs.split("\n"):
        if not line:
            continue
        if not line.startswith(SIG_PREFIX):
            raise NoteFormatError("a signature line starts with an em dash and a space")
        name, _, blob = line[len(SIG_PREFIX):].rpartition(" ")
        try:
            raw = base64.b64decode(blob, validate=True)
        except (binascii.Error, ValueError):
            raise NoteFormatError(f"the signature of {name!r} is not base64") from None
        if len(raw) < 4:
            raise NoteFormatError(f"the signature of {name!r} is too short")
        key_id = raw[:4].hex()
        if len(raw) == COSIGNATURE_LEN:
            signatures.append(NoteSignature(name, key_id, "cosignature/v1", int.from_bytes(raw[4:12], "big")))
        elif len(raw) == ED25519_LEN:
            signatures.append(NoteSignature(name, key_id, "ed25519"))
        else:
            signatures.append(NoteSignature(name, key_id, "unknown"))
    return CheckpointView(lines[0], int(lines[1]), lines[2], tuple(x for x in lines[3:] if x), tuple(signatures))
