"""Offline verification of certificates and signed status documents, on the robot (SPEC §5, §7).

A documented copy of the server's checks (`app/certs/jws.py` and `app/certs/verify.py`), written against
`cryptography` alone because the bridge is its own distribution and must not import the server or need
PyJWT, simplejson or rfc8785. It accepts exactly what the server's verifier accepts:

* compact JWS with `alg: EdDSA` (Ed25519), a `kid` found once in the JWKS as an OKP/Ed25519 signing key,
  the expected `typ` (compared case-insensitively, `application/` optional, RFC 7515 §4.1.9), no
  `crit`/`b64`; `exp` after now and `nbf` not after now; the payload parsed with numbers as `Decimal` and
  duplicate members refused;
* certificates: format, claims, `bindings.jobset_sha256` equal to the hash of the job list (RFC 8785 of
  `[{"deadline", "id", "release", "wcet"}]` with canonical decimal strings), the schedule an EDF witness
  for exactly those jobs (each job gets its WCET inside its window, no overlaps, finish/slack/min_slack as
  reported), each `deadlines` property's min_slack the least slack of its jobs; all exact;
* status documents: signature, typ `veriros-status+jwt`, `next_update` still in the future.

tests/bridge/test_shared_copies.py feeds the same genuine and tampered tokens to both verifiers and checks
they agree, so this copy cannot drift from the server unnoticed.
"""

from __future__ import annotations

import base64
import binascii
import hashlib
import json
import re
import time
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from datetime import datetime, timezone
from decimal import Decimal, Inexact, InvalidOperation, Rounded, localcontext
from typing import Any

from veriros_bridge.decimals import EXACT, canonical_text
from veriros_bridge.errors import VerificationFailed

ALG = "EdDSA"
TYP_CERT = "veriros-cert+jwt"
TYP_STATUS = "veriros-status+jwt"
CERT_FORMAT = "veriros.admission-certificate/v1"
_HEX64 = re.compile(r"^[0-9a-f]{64}$")
_PTA_HASH = re.compile(r"^sha256:[0-9a-f]{64}$")
_MAX_MAGNITUDE = Decimal(10) ** 12


@dataclass(frozen=True)
class Job:
    """One job of a certificate's job list (exact decimals)."""

    id: str
    release: Decimal
    wcet: Decimal
    deadline: Decimal


# -- compact JWS ------------------------------------------------------------------------------------------


def _b64(segment: str, what: str) -> bytes:
    try:
        return base64.urlsafe_b64decode(segment + "=" * (-len(segment) % 4))
    except (binascii.Error, ValueError):
        raise VerificationFailed(f"malformed token: {what} is not base64url") from None


def _refuse_constant(name: str) -> Any:
    raise ValueError(f"JSON constant {name} is not allowed")


def _no_duplicate_keys(pairs: list[tuple[str, Any]]) -> dict[str, Any]:
    obj: dict[str, Any] = {}
    for k, v in pairs:
        if k in obj:
            raise ValueError(f"duplicate member {k!r}")
        obj[k] = v
    return obj


def _json_object(data: bytes, what: str) -> dict[str, Any]:
    try:
        obj = json.loads(data, parse_float=Decimal, parse_constant=_refuse_constant,
                         object_pairs_hook=_no_duplicate_keys)
    except (ValueError, RecursionError, UnicodeDecodeError) as exc:
        raise VerificationFailed(f"malformed token: {what} is not valid JSON ({exc})") from None
    if not isinstance(obj, dict):
        raise VerificationFailed(f"malformed token: {what} is not a JSON object")
    return obj


def _normalize_typ(typ: str) -> str:
    return typ.lower().removeprefix("application/")


def _public_key(kid: str, jwks: Any) -> Any:
    from cryptography.hazmat.primitives.asymmetric.ed25519 import Ed25519PublicKey

    if not isinstance(jwks, Mapping) or not isinstance(jwks.get("keys"), list):
        raise VerificationFailed('JWKS is malformed: expected {"keys": [...]}')
    matches = [k for k in jwks["keys"] if isinstance(k, Mapping) and k.get("kid") == kid]
    if not matches:
        known = [str(k.get("kid")) for k in jwks["keys"] if isinstance(k, Mapping)]
        raise VerificationFailed(f"unknown kid {kid!r}: not in the JWKS (it holds {known})")
    if len({(k.get("kty"), k.get("crv"), k.get("x")) for k in matches}) > 1:
        raise VerificationFailed(f"JWKS lists kid {kid!r} for different keys")
    jwk = matches[0]
    if jwk.get("kty") != "OKP" or jwk.get("crv") != "Ed25519" or not isinstance(jwk.get("x"), str):
        raise VerificationFailed(f"JWKS key {kid!r} is not an Ed25519 (OKP) public key")
    if jwk.get("alg", ALG) != ALG or jwk.get("use", "sig") != "sig":
        raise VerificationFailed(f"JWKS key {kid!r} is not an EdDSA signing key")
    raw = _b64(jwk["x"], f"JWKS key {kid!r}")
    if len(raw) != 32:
        raise VerificationFailed(f"JWKS key {kid!r} is invalid: an Ed25519 key is 32 bytes")
    return Ed25519PublicKey.from_public_bytes(raw)


def time_value(value: Any, name: str) -> Decimal:
    """A NumericDate (JSON number) or an RFC 3339 string with a zone, as seconds since the epoch."""
    if isinstance(value, bool) or value is None:
        raise VerificationFailed(f"{name} must be a time, not {value!r}")
    if isinstance(value, (int, Decimal)):
        d = Decimal(value)
        if not d.is_finite():
            raise VerificationFailed(f"{name} is not finite")
        return d
    if isinstance(value, str):
        try:
            dt = datetime.fromisoformat(value.replace("Z", "+00:00") if value.endswith("Z") else value)
        except ValueError:
            raise VerificationFailed(f"{name} {value!r} is not an RFC 3339 time") from None
        if dt.tzinfo is None:
            raise VerificationFailed(f"{name} {value!r} has no time zone")
        return Decimal(str(dt.timestamp()))
    raise VerificationFailed(f"{name} must be a NumericDate or an RFC 3339 time")


def format_time(value: Decimal | float) -> str:
    """Seconds since the epoch as RFC 3339 UTC, for messages."""
    try:
        return datetime.fromtimestamp(float(value), timezone.utc).isoformat().replace("+00:00", "Z")
    except (OverflowError, OSError, ValueError):
        return str(value)


def _now(now: float | None) -> Decimal:
    return Decimal(str(time.time() if now is None else now))


def verify_token(token: str, jwks: Any, *, typ: str, now: float | None = None) -> tuple[str, dict[str, Any]]:
    """Check a compact JWS (see the module docstring); return (kid, payload). Raises VerificationFailed."""
    from cryptography.exceptions import InvalidSignature

    if not isinstance(token, str):
        raise VerificationFailed("malformed token: expected a compact JWS string")
    parts = token.strip().split(".")
    if len(parts) != 3:
        raise VerificationFailed(f"malformed token: a compact JWS has 3 segments, this one has {len(parts)}")
    header = _json_object(_b64(parts[0], "header"), "header")
    alg = header.get("alg")
    if alg != ALG:
        raise VerificationFailed(f"alg {alg!r} is not accepted: VeriROS tokens are signed with {ALG} (Ed25519)")
    if "crit" in header or "b64" in header:
        raise VerificationFailed("unsupported JOSE header: crit/b64 extensions are not accepted")
    got_typ = header.get("typ")
    if not isinstance(got_typ, str):
        raise VerificationFailed("header has no typ")
    if _normalize_typ(got_typ) != _normalize_typ(typ):
        raise VerificationFailed(f"wrong typ {got_typ!r}: expected {typ!r}")
    kid = header.get("kid")
    if not isinstance(kid, str) or not kid:
        raise VerificationFailed("header has no kid")
    key = _public_key(kid, jwks)
    try:
        key.verify(_b64(parts[2], "signature"), f"{parts[0]}.{parts[1]}".encode("ascii"))
    except (InvalidSignature, UnicodeEncodeError):
        raise VerificationFailed(f"bad signature: the token does not verify with key {kid!r}") from None
    payload = _json_object(_b64(parts[1], "payload"), "payload")
    current = _now(now)
    if "exp" in payload:
        exp = time_value(payload["exp"], "exp")
        if exp <= current:
            raise VerificationFailed(f"expired: exp {format_time(exp)} is not after now {format_time(current)}")
    if "nbf" in payload:
        nbf = time_value(payload["nbf"], "nbf")
        if nbf > current:
            raise VerificationFailed(f"not yet valid: nbf {format_time(nbf)} is after now {format_time(current)}")
    return kid, payload


# -- certificates -----------------------------------------------------------------------------------------


def _exact_text(d: Decimal) -> str:
    with localcontext(EXACT):
        return canonical_text(d)


def jobset_sha256(jobs: Sequence[Job]) -> str:
    """Hex SHA-256 of the RFC 8785 bytes of the job-set document (SPEC §5).

    The document holds only ASCII keys and strings, for which sorted-key compact JSON with literal UTF-8 is
    exactly RFC 8785 (no numbers, the only place the two differ).
    """
    doc = [{"deadline": _exact_text(j.deadline), "id": j.id, "release": _exact_text(j.release),
            "wcet": _exact_text(j.wcet)} for j in jobs]
    data = json.dumps(doc, sort_keys=True, separators=(",", ":"), ensure_ascii=False).encode("utf-8")
    return hashlib.sha256(data).hexdigest()


def _obj(parent: Mapping[str, Any], key: str, where: str) -> Mapping[str, Any]:
    value = parent.get(key)
    if not isinstance(value, Mapping):
        raise VerificationFailed(f"claims: {where}{key} is missing or not an object")
    return value


def _list(parent: Mapping[str, Any], key: str, where: str) -> list[Any]:
    value = parent.get(key)
    if not isinstance(value, list):
        raise VerificationFailed(f"claims: {where}{key} is missing or not a list")
    return value


def _text(parent: Mapping[str, Any], key: str, where: str = "") -> str:
    value = parent.get(key)
    if not isinstance(value, str) or not value:
        raise VerificationFailed(f"claims: {where}{key} is missing or not a non-empty string")
    return value


def _number(value: Any, where: str) -> Decimal:
    if type(value) is Decimal:
        d = value
    elif type(value) is int:
        d = Decimal(value)
    else:
        raise VerificationFailed(f"{where} must be a number, not {value!r}")
    if not d.is_finite() or not -_MAX_MAGNITUDE < d < _MAX_MAGNITUDE:
        raise VerificationFailed(f"{where} = {value} is out of range")
    return d


def _check_claims(p: Mapping[str, Any]) -> None:
    if p.get("format") != CERT_FORMAT:
        raise VerificationFailed(f"claims: format is {p.get('format')!r}, expected {CERT_FORMAT!r}")
    for claim in ("iss", "sub", "jti"):
        _text(p, claim)
    for claim in ("iat", "exp"):
        if claim not in p:
            raise VerificationFailed(f"claims: {claim} is missing")
    iat, exp = time_value(p["iat"], "iat"), time_value(p["exp"], "exp")
    if iat > exp:
        raise VerificationFailed(f"claims: iat {format_time(iat)} is after exp {format_time(exp)}")
    pta = _obj(p, "pta", "")
    if not isinstance(pta.get("hash"), str) or not _PTA_HASH.match(pta["hash"]):
        raise VerificationFailed('claims: pta.hash must be "sha256:" and 64 lowercase hex digits')


def _parse_jobs(raw: list[Any]) -> list[Job]:
    jobs: list[Job] = []
    seen: set[str] = set()
    if not raw:
        raise VerificationFailed("schedulability.jobs is empty")
    for i, item in enumerate(raw):
        if not isinstance(item, Mapping):
            raise VerificationFailed(f"schedulability.jobs[{i}] is not an object")
        ident = item.get("id")
        if not isinstance(ident, str) or not ident:
            raise VerificationFailed(f"schedulability.jobs[{i}].id is missing or not a non-empty string")
        if ident in seen:
            raise VerificationFailed(f"schedulability.jobs: job id {ident!r} appears twice")
        seen.add(ident)
        r = _number(item.get("release"), f"job {ident!r}: release")
        c = _number(item.get("wcet"), f"job {ident!r}: wcet")
        d = _number(item.get("deadline"), f"job {ident!r}: deadline")
        if r < 0 or c < 0 or d < r:
            raise VerificationFailed(f"job {ident!r}: needs release >= 0, wcet >= 0 and deadline >= release "
                                     f"(release {_exact_text(r)}, wcet {_exact_text(c)}, deadline {_exact_text(d)})")
        jobs.append(Job(ident, r, c, d))
    return jobs


def _check_schedule(jobs: Sequence[Job], raw_jobs: list[Any], raw_schedule: list[Any]) -> list[Decimal]:
    index = {j.id: i for i, j in enumerate(jobs)}
    received = [Decimal(0)] * len(jobs)
    last_end: list[Decimal | None] = [None] * len(jobs)
    pieces: list[tuple[Decimal, Decimal, int, int]] = []
    for k, piece in enumerate(raw_schedule):
        where = f"schedule[{k}]"
        if not isinstance(piece, Mapping):
            raise VerificationFailed(f"{where} is not an object")
        ident = piece.get("job")
        if not isinstance(ident, str) or ident not in index:
            raise VerificationFailed(f"{where} names unknown job {ident!r}")
        i = index[ident]
        job = jobs[i]
        start = _number(piece.get("start"), f"{where}.start")
        end = _number(piece.get("end"), f"{where}.end")
        if not start < end:
            raise VerificationFailed(f"{where} (job {ident!r}): start {_exact_text(start)} is not before end "
                                     f"{_exact_text(end)}")
        if start < job.release or end > job.deadline:
            raise VerificationFailed(f"{where} (job {ident!r}) lies outside the job's window")
        received[i] += end - start
        prev = last_end[i]
        last_end[i] = end if prev is None or end > prev else prev
        pieces.append((start, end, k, i))
    pieces.sort(key=lambda p: (p[0], p[1]))
    for (_, e0, k0, _), (s1, _, k1, _) in zip(pieces, pieces[1:]):
        if s1 < e0:
            raise VerificationFailed(f"schedule: pieces overlap: schedule[{k0}] and schedule[{k1}]")
    slacks: list[Decimal] = []
    for i, job in enumerate(jobs):
        if received[i] != job.wcet:
            raise VerificationFailed(f"job {job.id!r} gets {_exact_text(received[i])} of processor time, not its "
                                     f"wcet {_exact_text(job.wcet)}")
        last = last_end[i]
        finish = job.release if last is None else last
        if _number(raw_jobs[i].get("finish"), f"job {job.id!r}: finish") != finish:
            raise VerificationFailed(f"job {job.id!r}: finish does not match its pieces")
        slack = job.deadline - finish
        if _number(raw_jobs[i].get("slack"), f"job {job.id!r}: slack") != slack:
            raise VerificationFailed(f"job {job.id!r}: slack is not deadline - finish")
        slacks.append(slack)
    return slacks


def _check_timing(timing: Any, jobs: Sequence[Job], slacks: Sequence[Decimal]) -> None:
    if timing is None:
        return
    if not isinstance(timing, list):
        raise VerificationFailed("claims: properties.timing is not a list")
    slack_of = {j.id: s for j, s in zip(jobs, slacks)}
    for n, prop in enumerate(timing):
        if not isinstance(prop, Mapping):
            raise VerificationFailed(f"properties.timing[{n}] is not an object")
        if prop.get("kind", "deadlines") != "deadlines":
            continue
        pid = prop.get("id")
        ids = prop.get("jobs")
        if ids is None:
            ids = list(slack_of)
        if not isinstance(ids, list) or not ids:
            raise VerificationFailed(f"timing property {pid!r}: jobs must be a non-empty list of job ids")
        unknown = [x for x in ids if not isinstance(x, str) or x not in slack_of]
        if unknown:
            raise VerificationFailed(f"timing property {pid!r} names unknown jobs {unknown}")
        if _number(prop.get("min_slack"), f"timing property {pid!r}: min_slack") != min(slack_of[x] for x in ids):
            raise VerificationFailed(f"timing property {pid!r}: min_slack is not the least slack of its jobs")


def verify_certificate(token: str, jwks: Any, *, now: float | None = None) -> dict[str, Any]:
    """Verify an admission certificate offline; return {"kid", "certificate_id", "payload"}."""
    kid, p = verify_token(token, jwks, typ=TYP_CERT, now=now)
    _check_claims(p)
    properties = _obj(p, "properties", "")
    sched = _obj(properties, "schedulability", "properties.")
    if sched.get("feasible") is not True:
        raise VerificationFailed("claims: properties.schedulability.feasible is not true")
    raw_jobs = _list(sched, "jobs", "properties.schedulability.")
    raw_schedule = _list(sched, "schedule", "properties.schedulability.")
    claimed = _obj(p, "bindings", "").get("jobset_sha256")
    if not isinstance(claimed, str) or not _HEX64.match(claimed):
        raise VerificationFailed("claims: bindings.jobset_sha256 must be 64 lowercase hex digits")
    with localcontext() as ctx:
        ctx.prec = 400
        ctx.traps[Inexact] = True
        ctx.traps[Rounded] = True
        try:
            jobs = _parse_jobs(raw_jobs)
            actual = jobset_sha256(jobs)
            if actual != claimed:
                raise VerificationFailed(f"jobset_sha256 mismatch: bindings say {claimed}, the job list hashes "
                                         f"to {actual}")
            slacks = _check_schedule(jobs, raw_jobs, raw_schedule)
            if _number(sched.get("min_slack"), "schedulability.min_slack") != min(slacks):
                raise VerificationFailed("min_slack is not the least job slack")
            _check_timing(properties.get("timing"), jobs, slacks)
        except (Inexact, Rounded, InvalidOperation):
            raise VerificationFailed("certificate arithmetic could not be done exactly") from None
    return {"kid": kid, "certificate_id": p["jti"], "payload": p}


# -- signed status ----------------------------------------------------------------------------------------


def verify_status(token: str, jwks: Any, *, certificate_id: str, now: float | None = None) -> dict[str, Any]:
    """Verify a signed status (typ veriros-status+jwt) for `certificate_id`, fresh until `next_update`.

    Returns the signed fields. A status signed for another certificate, or past its next_update, fails.
    """
    _, p = verify_token(token, jwks, typ=TYP_STATUS, now=now)
    if "next_update" not in p:
        raise VerificationFailed("status: next_update is missing")
    next_update = time_value(p["next_update"], "next_update")
    current = _now(now)
    if next_update <= current:
        raise VerificationFailed(f"status is stale: next_update {format_time(next_update)} has passed "
                                 f"(now {format_time(current)})")
    if _text(p, "certificate_id", "status.") != certificate_id:
        raise VerificationFailed(f"status is signed for {p['certificate_id']!r}, not {certificate_id!r}")
    _text(p, "status", "status.")
    return p
