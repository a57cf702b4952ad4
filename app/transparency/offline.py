"""Offline check of the `log` proof a signed status document or certificate answer carries (SPEC §13).

``"log": {"checkpoint": <signed note with cosignatures>, "entry_seq": S, "inclusion": [base64...],
"entry": <the entry's RFC 8785 text>}`` proves that the ledger entry behind the document is leaf S - 1 of a
tree the log signed, and, with witness keys, that independent witnesses saw that tree. The check needs
nothing but the document and the keys:

1. the checkpoint verifies with the log key (and K of the given witness keys cosigned it);
2. `entry` is a well-formed ledger entry with that seq, in the exact bytes the log hashes;
3. the inclusion proof leads from its leaf hash to the checkpoint's root (RFC 9162, app/transparency/verify.py);
4. the entry is the one behind the document: the same certificate, and the status change it records is the
   status the document reports (or, while nothing changed it, the certificate's admission entry; for a
   certificate answer, the admission whose `jws_sha256` is that certificate's).
"""

from __future__ import annotations

import base64
import binascii
import hashlib
import json
from collections.abc import Mapping, Sequence
from typing import Any

from app.errors import VerificationFailed
from app.transparency.checkpoint import open_checkpoint
from app.transparency.monitor import parse_leaf
from app.transparency.note import NoteError, Verifier
from app.transparency.replay import BadEntry
from app.transparency.verify import ProofError, leaf_hash, verify_inclusion

EXPIRED = "expired"
REVOKED = "revoked"


def _field(log: Mapping[str, Any], name: str, kind: type | tuple[type, ...]) -> Any:
    value = log.get(name)
    if not isinstance(value, kind) or isinstance(value, bool):
        raise VerificationFailed(f"log.{name} is missing or has the wrong type")
    return value


def check_log(log: Any, log_key: Verifier, *, witnesses: Sequence[Verifier] = (), min_witnesses: int = 0,
              certificate_id: str | None = None, status: Mapping[str, Any] | None = None,
              certificate_jws: str | None = None) -> dict[str, Any]:
    """Verify a `log` object; raise VerificationFailed naming what failed, else return a summary.

    Give `status` (the document's status, reason, property_id) for a status document, or `certificate_jws`
    for a certificate answer; `certificate_id` in both cases.
    """
    if not isinstance(log, Mapping):
        raise VerificationFailed("log is not an object with checkpoint, entry_seq, inclusion and entry")
    note = _field(log, "checkpoint", str)
    seq = _field(log, "entry_seq", int)
    raw_proof = _field(log, "inclusion", list)
    entry_text = log.get("entry")
    if not isinstance(entry_text, str):
        raise VerificationFailed("log.entry (the ledger entry's RFC 8785 text) is missing: without it there is "
                                 "no leaf to check the inclusion proof of")
    try:
        cp, opened = open_checkpoint(note, log_key, witnesses)
    except NoteError as exc:
        raise VerificationFailed(f"log checkpoint: {exc} (log key {log_key.name})") from None
    cosigned = sorted({w.name for w in witnesses if opened.verified_by(w)})
    if len(cosigned) < min_witnesses:
        raise VerificationFailed(f"log checkpoint: {len(cosigned)} valid cosignature(s) of the given witnesses, "
                                 f"fewer than --min-witnesses {min_witnesses}")
    if not 1 <= seq <= cp.size:
        raise VerificationFailed(f"log.entry_seq {seq} is not in the checkpoint's tree of size {cp.size}")
    try:
        proof = [base64.b64decode(h, validate=True) for h in raw_proof]
    except (binascii.Error, ValueError, TypeError):
        raise VerificationFailed("log.inclusion holds something that is not base64") from None
    data = entry_text.encode("utf-8")
    try:
        entry = parse_leaf(data, seq)
    except BadEntry as exc:
        raise VerificationFailed(f"log.entry: {exc.detail}") from None
    try:
        verify_inclusion(seq - 1, cp.size, leaf_hash(data), proof, cp.root_hash)
    except ProofError as exc:
        raise VerificationFailed(f"log inclusion proof: {exc.message}") from None
    if certificate_id is not None and entry.certificate_id != certificate_id:
        raise VerificationFailed(f"log.entry is about {entry.certificate_id}, not {certificate_id}")
    body = json.loads(entry.body_text)
    if status is not None:
        _matches_status(entry.kind, body, status)
    if certificate_jws is not None:
        if entry.kind != "admission":
            raise VerificationFailed(f"log.entry is a {entry.kind} entry, not the certificate's admission")
        if body.get("jws_sha256") != hashlib.sha256(certificate_jws.strip().encode("ascii")).hexdigest():
            raise VerificationFailed("log.entry admits another certificate (jws_sha256 differs)")
    return {"origin": cp.origin, "size": cp.size, "entry_seq": seq, "entry_kind": entry.kind,
            "witnesses": cosigned, "checks": ["log_signature", "inclusion", "entry"] +
            (["witnesses"] if witnesses else [])}


def _matches_status(kind: str, body: Mapping[str, Any], status: Mapping[str, Any]) -> None:
    """The entry must be what set the reported status (expiry is computed at query time, never logged)."""
    reported = status.get("status")
    if kind == "admission":
        if reported not in ("valid", EXPIRED):
            raise VerificationFailed(f"the status is {reported!r}, but its log entry is the admission "
                                     "(a certificate nothing changed is valid)")
        return
    if kind not in ("status", "revocation"):
        raise VerificationFailed(f"log.entry is a {kind} entry, not a status change or the admission")
    logged = body.get("status")
    if reported == EXPIRED:
        if logged == REVOKED:
            raise VerificationFailed("the status says expired, but its log entry revoked the certificate")
        return
    for name in ("status", "reason", "property_id"):
        if body.get(name) != status.get(name):
            raise VerificationFailed(f"the status document's {name} is {status.get(name)!r}, but the log entry "
                                     f"behind it records {body.get(name)!r}")
