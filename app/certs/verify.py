"""Offline verification of certificates, signed status responses, revocation lists and ledger heads (SPEC §5).

A certificate passes when its signature verifies against the JWKS, its claims are present and current, its
`bindings.jobset_sha256` is the hash of its own job list, and its schedule is a valid EDF-feasibility witness
for exactly that job list: every job gets exactly its WCET of processor time inside [release, deadline],
pieces never overlap, and the reported finish, slack and min_slack follow from the pieces. All of this is
exact decimal arithmetic (no floats), so a verifier needs nothing but the token and the public keys.
"""

from __future__ import annotations

import re
from collections.abc import Mapping, Sequence
from decimal import Decimal, Inexact, InvalidOperation, Rounded, localcontext
from itertools import pairwise
from typing import Any

from app.certs.canonical import exact_text, jobset_sha256
from app.certs.jws import (
    TYP_CERT,
    TYP_LEDGER_HEAD,
    TYP_REVOCATIONS,
    TYP_STATUS,
    VerifiedToken,
    format_time,
    normalize_typ,
    now_seconds,
    time_value,
    unverified_header,
    verify_token,
)
from app.errors import VerificationFailed
from app.gate.model import Job
from app.numbers import NumberError, json_number

CERT_FORMAT = "veriros.admission-certificate/v1"
_HEX64 = re.compile(r"^[0-9a-f]{64}$")
_PTA_HASH = re.compile(r"^sha256:[0-9a-f]{64}$")

_DOC_KIND = {TYP_STATUS: "status", TYP_REVOCATIONS: "revocations", TYP_LEDGER_HEAD: "ledger_head"}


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
    """A JSON number of a certificate (int or Decimal, never bool), finite and below 10^12 in magnitude.

    Precision needs no bound here: the checks run under a context that traps any rounding.
    """
    if type(value) is not int and type(value) is not Decimal:
        raise VerificationFailed(f"{where} must be a number, not {value!r}")
    try:
        return json_number(value, request=False)
    except NumberError:
        raise VerificationFailed(f"{where} = {value} is out of range") from None


def _t(d: Decimal) -> str:
    return exact_text(d)


# -- certificates ---------------------------------------------------------------------------------------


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


def parse_jobs(raw: list[Any]) -> list[Job]:
    """The job list of a certificate's schedulability property, checked (unique ids, numbers in range)."""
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
            raise VerificationFailed(
                f"job {ident!r}: needs release >= 0, wcet >= 0 and deadline >= release "
                f"(release {_t(r)}, wcet {_t(c)}, deadline {_t(d)})"
            )
        jobs.append(Job(ident, r, c, d))
    return jobs


def check_schedule(jobs: Sequence[Job], raw_jobs: list[Any], raw_schedule: list[Any]) -> list[Decimal]:
    """Check the pieces and the per-job finish/slack against the job list; return each job's slack."""
    index = {j.id: i for i, j in enumerate(jobs)}
    received = [Decimal(0)] * len(jobs)
    last_end: list[Decimal | None] = [None] * len(jobs)
    pieces: list[tuple[Decimal, Decimal, int, int]] = []  # (start, end, piece index, job index)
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
            raise VerificationFailed(f"{where} (job {ident!r}): start {_t(start)} is not before end {_t(end)}")
        if start < job.release or end > job.deadline:
            raise VerificationFailed(
                f"{where} (job {ident!r}, {_t(start)} to {_t(end)}) lies outside the job's window "
                f"[{_t(job.release)}, {_t(job.deadline)}]"
            )
        received[i] += end - start
        prev = last_end[i]
        last_end[i] = end if prev is None or end > prev else prev
        pieces.append((start, end, k, i))
    pieces.sort(key=lambda p: (p[0], p[1]))
    for (s0, e0, k0, i0), (s1, e1, k1, i1) in pairwise(pieces):
        if s1 < e0:
            raise VerificationFailed(
                f"schedule: pieces overlap: schedule[{k0}] (job {jobs[i0].id!r}, {_t(s0)} to {_t(e0)}) and "
                f"schedule[{k1}] (job {jobs[i1].id!r}, {_t(s1)} to {_t(e1)})"
            )
    slacks: list[Decimal] = []
    for i, job in enumerate(jobs):
        if received[i] != job.wcet:
            short = "short of" if received[i] < job.wcet else "more than"
            raise VerificationFailed(
                f"job {job.id!r} gets {_t(received[i])} of processor time, {short} its wcet {_t(job.wcet)}"
            )
        last = last_end[i]
        finish = job.release if last is None else last
        item = raw_jobs[i]
        reported_finish = _number(item.get("finish"), f"job {job.id!r}: finish")
        if reported_finish != finish:
            raise VerificationFailed(f"job {job.id!r}: finish {_t(reported_finish)} but its pieces end at {_t(finish)}")
        slack = job.deadline - finish
        reported_slack = _number(item.get("slack"), f"job {job.id!r}: slack")
        if reported_slack != slack:
            raise VerificationFailed(f"job {job.id!r}: slack {_t(reported_slack)} but deadline - finish is {_t(slack)}")
        slacks.append(slack)
    return slacks


def _check_timing(timing: Any, jobs: Sequence[Job], slacks: Sequence[Decimal]) -> None:
    """A `deadlines` property's min_slack must be the least slack of its jobs (SPEC §5)."""
    if timing is None:
        return
    if not isinstance(timing, list):
        raise VerificationFailed("claims: properties.timing is not a list")
    slack_of = {j.id: s for j, s in zip(jobs, slacks, strict=True)}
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
        expected = min(slack_of[x] for x in ids)
        got = _number(prop.get("min_slack"), f"timing property {pid!r}: min_slack")
        if got != expected:
            raise VerificationFailed(
                f"timing property {pid!r}: min_slack {_t(got)} but the least slack of its jobs is {_t(expected)}"
            )


def _certificate_summary(vt: VerifiedToken) -> dict[str, Any]:
    p = vt.payload
    _check_claims(p)
    properties = _obj(p, "properties", "")
    sched = _obj(properties, "schedulability", "properties.")
    if sched.get("feasible") is not True:
        raise VerificationFailed("claims: properties.schedulability.feasible is not true")
    raw_jobs = _list(sched, "jobs", "properties.schedulability.")
    raw_schedule = _list(sched, "schedule", "properties.schedulability.")
    bindings = _obj(p, "bindings", "")
    claimed_hash = bindings.get("jobset_sha256")
    if not isinstance(claimed_hash, str) or not _HEX64.match(claimed_hash):
        raise VerificationFailed("claims: bindings.jobset_sha256 must be 64 lowercase hex digits")

    with localcontext() as ctx:
        # Real certificates need far fewer digits than this; the traps turn any rounding (absurdly fine
        # values) into an error instead of a silently wrong comparison.
        ctx.prec = 400
        ctx.traps[Inexact] = True
        ctx.traps[Rounded] = True
        try:
            jobs = parse_jobs(raw_jobs)
        except (Inexact, Rounded, InvalidOperation):
            raise VerificationFailed("job values could not be compared exactly") from None
        actual_hash = jobset_sha256(jobs)
        if actual_hash != claimed_hash:
            raise VerificationFailed(
                f"jobset_sha256 mismatch: bindings say {claimed_hash}, the job list hashes to {actual_hash}"
            )
        try:
            slacks = check_schedule(jobs, raw_jobs, raw_schedule)
        except (Inexact, Rounded, InvalidOperation):
            raise VerificationFailed("schedule arithmetic could not be done exactly") from None
        least = min(slacks)
        min_slack = _number(sched.get("min_slack"), "schedulability.min_slack")
        if min_slack != least:
            raise VerificationFailed(f"min_slack {_t(min_slack)} but the least job slack is {_t(least)}")
        _check_timing(properties.get("timing"), jobs, slacks)

    provenance = p.get("provenance")
    return {
        "ok": True,
        "kind": "certificate",
        "typ": vt.typ,
        "kid": vt.kid,
        "certificate_id": p["jti"],
        "iss": p["iss"],
        "sub": p["sub"],
        "mission_id": p.get("mission_id"),
        "iat": p["iat"],
        "exp": p["exp"],
        "cert_quality": provenance.get("cert_quality") if isinstance(provenance, Mapping) else None,
        "jobs": len(jobs),
        "pieces": len(raw_schedule),
        "min_slack": min_slack,
        "jobset_sha256": actual_hash,
        "pta_hash": p["pta"]["hash"],
        "checks": ["signature", "claims", "jobset_sha256", "schedule", "finish_slack", "min_slack"],
        "payload": p,
    }


def verify_certificate(token: str, jwks: Any, *, now: float | None = None) -> dict[str, Any]:
    """Verify an admission certificate offline; return a summary (with the payload). Raises VerificationFailed."""
    vt = verify_token(token, jwks, typ=TYP_CERT, now=now)
    return _certificate_summary(vt)


# -- status, revocation list, ledger head --------------------------------------------------------------


def verify_signed_document(token: str, jwks: Any, *, now: float | None = None) -> dict[str, Any]:
    """Verify a signed status, revocation list or ledger head: signature, typ and (status/list) next_update."""
    header = unverified_header(token)
    typ = header.get("typ")
    if isinstance(typ, str) and normalize_typ(typ) == normalize_typ(TYP_CERT):
        raise VerificationFailed("this token is a certificate, not a status, revocation list or ledger head")
    vt = verify_token(token, jwks, typ=None, now=now)
    p = vt.payload
    kind = _DOC_KIND[vt.typ]
    summary: dict[str, Any] = {"ok": True, "kind": kind, "typ": vt.typ, "kid": vt.kid}
    if kind in ("status", "revocations"):
        if "next_update" not in p:
            raise VerificationFailed(f"{kind}: next_update is missing")
        next_update = time_value(p["next_update"], "next_update")
        current = now_seconds(now)
        if next_update <= current:
            raise VerificationFailed(
                f"{kind} is stale: next_update {format_time(next_update)} has passed (now {format_time(current)})"
            )
        summary["next_update"] = p["next_update"]
    if kind == "status":
        summary["certificate_id"] = _text(p, "certificate_id", "status.")
        summary["status"] = _text(p, "status", "status.")
    elif kind == "revocations":
        revocations = _list(p, "revocations", "")
        summary["revocations"] = len(revocations)
    else:
        seq, digest = p.get("seq"), p.get("hash")
        if isinstance(seq, bool) or not isinstance(seq, int) or seq < 0:
            raise VerificationFailed("ledger head: seq is missing or not a non-negative integer")
        if not isinstance(digest, str) or not _HEX64.match(digest):
            raise VerificationFailed("ledger head: hash is missing or not 64 lowercase hex digits")
        summary["seq"], summary["hash"] = seq, digest
    summary["payload"] = p
    return summary


def verify_any(token: str, jwks: Any, *, now: float | None = None) -> dict[str, Any]:
    """Verify whatever VeriROS token this is, dispatching on its header typ."""
    typ = unverified_header(token).get("typ")
    if isinstance(typ, str) and normalize_typ(typ) == normalize_typ(TYP_CERT):
        return verify_certificate(token, jwks, now=now)
    return verify_signed_document(token, jwks, now=now)
