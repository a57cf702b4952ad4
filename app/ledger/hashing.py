"""The ledger's hash chain (SPEC §6): RFC 8785 bytes of each entry, chained with SHA-256.

An entry is ``{"seq", "kind", "certificate_id", "body", "recorded_at"}`` and

    hash_n = SHA-256(hash_{n-1} bytes || RFC 8785 bytes of entry n),  hash_0 = 32 zero bytes,

stored and shown as lowercase hex. `recorded_at` is RFC 3339 UTC with microseconds (``2025-12-13T20:00:00.123456Z``).

Numbers in hashed bodies (decided here, relied on by auditors): RFC 8785 writes every number as an IEEE
double, so a body never hands it a value a double would change.

* Values the service computes or parses as exact decimals (mission time `t`, `robustness`, thresholds,
  Wilson bounds, ...) are JSON **strings** in canonical decimal text (SPEC §1), as in `jobset_sha256`:
  ``"t": "12.5"``. `ledger_value` does this conversion for whole bodies.
* Counts and sequence numbers are JSON integers (always below 2^53; larger integers become strings).
* The free-form `diag` object of an evidence tuple keeps its numbers as JSON numbers when RFC 8785 reproduces
  them exactly (the decimal equals the shortest form of its double: ``0.42``, ``3``, ``1e-7``); any other number
  (too many digits, integers beyond 2^53) is stored as its canonical decimal string. `diag_value` does this.

So the stored body text is the RFC 8785 text of the body, an auditor who parses an entry with any JSON library
and re-serialises it with RFC 8785 gets the same bytes, and no stored number was silently rounded.
"""

from __future__ import annotations

import hashlib
import json
import math
from dataclasses import dataclass
from datetime import datetime, timezone
from decimal import Decimal
from typing import Any, Iterable, Iterator, Mapping

from app.certs.canonical import canonical_json, exact_text

GENESIS_HASH = bytes(32)
_INT_LIMIT = 2**53 - 1
_encode = json.JSONEncoder(ensure_ascii=False, sort_keys=True, separators=(",", ":"), allow_nan=False,
                           check_circular=False).encode
# RFC 8785 string escaping (what ensure_ascii=False writes), the C function behind json.dumps.
_encode_str = json.encoder.encode_basestring


class CanonicalError(ValueError):
    """A value cannot be written into a hashed ledger body (wrong type, lone surrogate, huge integer)."""


def _simple(obj: Any) -> bool:
    """True when json.dumps(sort_keys) already writes RFC 8785 bytes for `obj`; raise on values it cannot hold.

    That holds for None/bool/str/small int/list/dict with ASCII keys: Python's escaping of strings with
    ensure_ascii=False is RFC 8785's (short escapes for \\b \\t \\n \\f \\r, lowercase \\u00xx for other controls,
    everything else literal), and code-point order equals UTF-16 order for ASCII keys. Floats (ECMAScript number
    text) and non-ASCII keys (UTF-16 order) take the rfc8785 path.
    """
    stack = [obj]
    simple = True
    while stack:
        o = stack.pop()
        if o is None or isinstance(o, (bool, str)):
            continue
        if isinstance(o, int):
            if not -_INT_LIMIT <= o <= _INT_LIMIT:
                raise CanonicalError(f"integer {o} is outside RFC 8785's exact range; store it as a string")
        elif isinstance(o, float):
            simple = False
        elif isinstance(o, dict):
            for k in o:
                if not isinstance(k, str):
                    raise CanonicalError("object keys must be strings")
                if not k.isascii():
                    simple = False
            stack.extend(o.values())
        elif isinstance(o, (list, tuple)):
            stack.extend(o)
        elif isinstance(o, Decimal):
            raise CanonicalError("Decimal in a hashed body: convert it with ledger_value/diag_value first")
        else:
            raise CanonicalError(f"unsupported type in a hashed body: {type(o).__name__}")
    return simple


def canonical_body(body: Any) -> str:
    """The RFC 8785 text of `body` (a fast path equal to rfc8785's output, checked by property tests)."""
    if _simple(body):
        text = _encode(body)
    else:
        try:
            text = canonical_json(body).decode("utf-8")
        except (TypeError, ValueError, UnicodeError) as exc:  # e.g. a lone surrogate in a non-ASCII key
            raise CanonicalError(f"cannot be written as RFC 8785 JSON: {exc}") from None
    try:
        text.encode("utf-8")
    except UnicodeEncodeError as exc:
        raise CanonicalError("text contains a lone surrogate, which is not valid Unicode") from exc
    return text


def ledger_value(obj: Any) -> Any:
    """A copy of `obj` fit for a hashed body: Decimals and big integers as canonical decimal strings."""
    if isinstance(obj, Decimal):
        return exact_text(obj)
    if isinstance(obj, bool) or obj is None or isinstance(obj, str):
        return obj
    if isinstance(obj, int):
        return obj if -_INT_LIMIT <= obj <= _INT_LIMIT else str(obj)
    if isinstance(obj, Mapping):
        return {str(k): ledger_value(v) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return [ledger_value(v) for v in obj]
    if isinstance(obj, float):
        raise CanonicalError("float in a hashed body: parse numbers as Decimal")
    raise CanonicalError(f"unsupported type in a hashed body: {type(obj).__name__}")


def diag_value(obj: Any) -> Any:
    """A robot's free-form `diag`: numbers RFC 8785 keeps exactly stay numbers, others become decimal strings."""
    if isinstance(obj, Decimal):
        if not obj.is_finite() or not -330 <= obj.adjusted() <= 308:
            raise CanonicalError(f"diag number {obj} is out of range")
        if obj == obj.to_integral_value():
            i = int(obj)
            return i if -_INT_LIMIT <= i <= _INT_LIMIT else exact_text(obj)
        f = float(obj)
        return f if math.isfinite(f) and Decimal(repr(f)) == obj else exact_text(obj)
    if isinstance(obj, float):
        return diag_value(Decimal(repr(obj)))
    if isinstance(obj, bool) or obj is None or isinstance(obj, str):
        return obj
    if isinstance(obj, int):
        return obj if -_INT_LIMIT <= obj <= _INT_LIMIT else str(obj)
    if isinstance(obj, Mapping):
        return {str(k): diag_value(v) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return [diag_value(v) for v in obj]
    raise CanonicalError(f"unsupported type in diag: {type(obj).__name__}")


def format_recorded_at(when: datetime) -> str:
    """RFC 3339 UTC with microseconds and `Z`: the exact text that is hashed."""
    if when.tzinfo is None:
        when = when.replace(tzinfo=timezone.utc)
    return when.astimezone(timezone.utc).strftime("%Y-%m-%dT%H:%M:%S.%fZ")


def parse_recorded_at(text: str) -> datetime:
    """Inverse of `format_recorded_at` (an aware UTC datetime)."""
    return datetime.strptime(text, "%Y-%m-%dT%H:%M:%S.%fZ").replace(tzinfo=timezone.utc)


def entry_bytes(seq: int, kind: str, certificate_id: str | None, body_text: str, recorded_at: str) -> bytes:
    """RFC 8785 bytes of the entry, given its body already in RFC 8785 text (keys in sorted order)."""
    cid = "null" if certificate_id is None else _encode_str(certificate_id)
    return (f'{{"body":{body_text},"certificate_id":{cid},"kind":{_encode_str(kind)},'
            f'"recorded_at":{_encode_str(recorded_at)},"seq":{int(seq)}}}').encode("utf-8")


def chain_hash(prev_hash: bytes, data: bytes) -> bytes:
    """SHA-256(prev_hash || data)."""
    return hashlib.sha256(prev_hash + data).digest()


@dataclass(frozen=True, slots=True)
class LedgerEntry:
    """One ledger entry as stored: body as its RFC 8785 text, hash as lowercase hex."""

    seq: int
    kind: str
    certificate_id: str | None
    body_text: str
    recorded_at: str
    hash: str

    @property
    def body(self) -> Any:
        return json.loads(self.body_text)

    def to_json_line(self) -> str:
        """The entry as served to auditors (one JSON line, no newline): the hashed fields plus `hash`."""
        cid = "null" if self.certificate_id is None else _encode_str(self.certificate_id)
        return (f'{{"seq":{self.seq},"kind":{_encode_str(self.kind)},"certificate_id":{cid},'
                f'"body":{self.body_text},"recorded_at":{_encode_str(self.recorded_at)},"hash":"{self.hash}"}}')


def seal(prev_hash_hex: str | None, seq: int, kind: str, certificate_id: str | None, body_text: str,
         recorded_at: str) -> LedgerEntry:
    """The entry after `prev_hash_hex` (None before the first entry), with its hash computed."""
    prev = GENESIS_HASH if prev_hash_hex is None else bytes.fromhex(prev_hash_hex)
    h = chain_hash(prev, entry_bytes(seq, kind, certificate_id, body_text, recorded_at))
    return LedgerEntry(seq, kind, certificate_id, body_text, recorded_at, h.hex())


@dataclass(frozen=True, slots=True)
class VerifyResult:
    """`{"ok", "entries", "first_bad_seq"}` of SPEC §6."""

    ok: bool
    entries: int
    first_bad_seq: int | None

    def to_dict(self) -> dict[str, Any]:
        return {"ok": self.ok, "entries": self.entries, "first_bad_seq": self.first_bad_seq}


class ChainVerifier:
    """Recompute the chain entry by entry (so huge ledgers verify in constant memory).

    The first bad seq is the first entry whose stored hash differs from the recomputed one, or the first seq
    missing from 1, 2, 3, ... (a deleted row); after that the verifier stops judging.
    """

    def __init__(self) -> None:
        self._prev = GENESIS_HASH
        self._expect = 1
        self.entries = 0
        self.first_bad_seq: int | None = None

    def feed(self, entry: LedgerEntry) -> None:
        self.entries += 1
        if self.first_bad_seq is not None:
            return
        if entry.seq != self._expect:
            self.first_bad_seq = min(self._expect, entry.seq)
            return
        try:
            data = entry_bytes(entry.seq, entry.kind, entry.certificate_id, entry.body_text, entry.recorded_at)
        except UnicodeEncodeError:
            self.first_bad_seq = entry.seq
            return
        h = chain_hash(self._prev, data)
        if h.hex() != entry.hash:
            self.first_bad_seq = entry.seq
            return
        self._prev = h
        self._expect += 1

    def result(self) -> VerifyResult:
        return VerifyResult(self.first_bad_seq is None, self.entries, self.first_bad_seq)


def verify_entries(entries: Iterable[LedgerEntry]) -> VerifyResult:
    """Check a whole chain from seq 1."""
    v = ChainVerifier()
    for e in entries:
        v.feed(e)
    return v.result()


def iter_json_lines(entries: Iterable[LedgerEntry]) -> Iterator[bytes]:
    """Entries as `application/x-ndjson` lines."""
    for e in entries:
        yield (e.to_json_line() + "\n").encode("utf-8")
