"""Re-derive every status decision of the log from its evidence (SPEC §13 monitor, §7 rules).

`PolicyReplay.feed` takes the ledger entries in log order. Admissions start a certificate from its signed
payload (the log binds it by `jws_sha256`); evidence is folded with the same pure rules the worker runs
(app/policy/rules.py), and each status-change entry must be exactly the transition the rules produce:

* `cause.kind == "evidence"`: the next transition the replay expects for that certificate, caused by that
  evidence seq, with the identical RFC 8785 body. A status entry nobody caused, one that differs, or one that
  skips an expected change is bad.
* `cause.kind == "timer"` (stale evidence): `check_stale` at the entry's `recorded_at` must produce it.
* `cause.kind == "manual"` / `"recertify"`: a revocation by hand, or by a successor certificate whose
  admission (with `supersedes`) precedes it. Expected evidence changes that were still unwritten are dropped:
  the worker recomputes them on the revoked state, which yields none.

At the end, an expected change caused by evidence older than the newest evidence the worker has already
answered is missing (the worker writes a batch's changes in one transaction); newer ones are reported as
pending (the worker may simply not have caught up yet).
"""

from __future__ import annotations

import hashlib
import json
from collections import deque
from collections.abc import Callable
from dataclasses import dataclass, field, replace
from decimal import Decimal
from typing import Any

from app.errors import VerificationFailed
from app.ledger.hashing import CanonicalError, canonical_body, ledger_value, parse_recorded_at
from app.policy import rules
from app.policy.rules import CertificatePolicy, CertState, Observation, Transition

KIND_ADMISSION = "admission"
KIND_EVIDENCE = "evidence"
KIND_STATUS = "status"
KIND_REVOCATION = "revocation"

# A certificate's JWS for its id (or VerificationFailed). The monitor fetches and verifies it.
CertificateSource = Callable[[str], Any]


class BadEntry(VerificationFailed):
    """A log entry is not what the rules (or the log's own history) say it must be."""

    def __init__(self, seq: int, message: str) -> None:
        super().__init__(f"seq {seq}: {message}")
        self.seq = seq
        self.detail = message


@dataclass
class _Cert:
    policy: CertificatePolicy
    state: CertState
    timed: bool
    expected: deque[tuple[int, Transition]] = field(default_factory=deque)
    successor_admitted: set[str] = field(default_factory=set)
    # (status, reason, property_id) after the last status entry written: what the CA's stored status says,
    # which a revocation by hand starts from even while evidence changes are still unwritten.
    recorded: tuple[str, str | None, str | None] = (rules.VALID, None, None)


@dataclass
class ReplaySummary:
    """What the replay covered: certificates, evidence folded, status entries confirmed, changes still due."""

    certificates: int = 0
    evidence: int = 0
    confirmed: int = 0
    pending: list[int] = field(default_factory=list)  # evidence seqs whose status change is not yet written

    def to_dict(self) -> dict[str, Any]:
        return {"certificates": self.certificates, "evidence": self.evidence, "status_entries_confirmed":
                self.confirmed, "pending_changes": len(self.pending),
                "pending_caused_by": self.pending[:20]}


_NO_ACTOR = object()


def _body_of(tr: Transition, actor: Any = _NO_ACTOR) -> str:
    """The entry the rules produce for `tr`; with `actor` (SPEC §14: who asked, null for the worker) as entries
    written since the audit trail carry it, without it as older entries were written."""
    body = tr.body() if actor is _NO_ACTOR else {**tr.body(), "actor": actor}
    return canonical_body(ledger_value(body))


class PolicyReplay:
    """Feed entries in order; `BadEntry` names the first one the rules disagree with."""

    def __init__(self, certificate_payload: Callable[[str, str], Any]) -> None:
        """`certificate_payload(certificate_id, jws_sha256)` returns the verified payload of that certificate."""
        self._payload = certificate_payload
        self._certs: dict[str, _Cert] = {}
        self._last_answered = 0  # highest evidence seq a worker-written entry has answered
        self.summary = ReplaySummary()

    def feed(self, seq: int, kind: str, certificate_id: str | None, body_text: str, recorded_at: str,
             body: Any = None) -> None:
        """Check one entry against the replayed state (raises BadEntry); `body` is `body_text` parsed, if the
        caller has it already."""
        if kind == KIND_EVIDENCE:
            self._evidence(seq, certificate_id, json.loads(body_text) if body is None else body, recorded_at)
        elif kind == KIND_ADMISSION:
            self._admission(seq, certificate_id, body_text)
        elif kind in (KIND_STATUS, KIND_REVOCATION):
            self._status(seq, kind, certificate_id, body_text, recorded_at)
        else:
            raise BadEntry(seq, f"unknown entry kind {kind!r}")

    def finish(self) -> ReplaySummary:
        """After the last entry: a change the worker must already have written but did not is a BadEntry."""
        pending: list[int] = []
        for cert in self._certs.values():
            pending.extend(cause for cause, _ in cert.expected)
        pending.sort()
        if pending and pending[0] < self._last_answered:
            raise BadEntry(pending[0], "the status change this evidence causes under the policy rules is missing "
                           f"from the log (the worker has answered evidence up to seq {self._last_answered})")
        self.summary.pending = pending
        self.summary.certificates = len(self._certs)
        return self.summary

    # ------------------------------------------------------------------------------------------------ kinds

    def _admission(self, seq: int, cid: str | None, body_text: str) -> None:
        if cid is None:
            raise BadEntry(seq, "an admission entry without a certificate id")
        if cid in self._certs:
            raise BadEntry(seq, f"certificate {cid} is admitted a second time")
        body = json.loads(body_text)
        jws_sha256 = body.get("jws_sha256")
        if not isinstance(jws_sha256, str):
            raise BadEntry(seq, "the admission entry has no jws_sha256")
        try:
            payload = self._payload(cid, jws_sha256)
            policy = CertificatePolicy.from_payload(payload)
            issued_at = parse_recorded_at(body["issued_at"])
        except BadEntry:
            raise
        except VerificationFailed as exc:
            raise BadEntry(seq, f"certificate {cid}: {exc.message}") from None
        except (KeyError, ValueError, TypeError) as exc:
            raise BadEntry(seq, f"certificate {cid}: its policy cannot be read ({exc})") from None
        self._certs[cid] = _Cert(policy, rules.initial_state(issued_at), policy.stale_after_s is not None)
        supersedes = body.get("supersedes")
        if supersedes is not None:
            old = self._certs.get(supersedes)
            if old is None:
                raise BadEntry(seq, f"certificate {cid} supersedes {supersedes}, which the log never admitted")
            old.successor_admitted.add(cid)

    def _evidence(self, seq: int, cid: str | None, body: Any, recorded_at: str) -> None:
        cert = self._certs.get(cid) if cid is not None else None
        if cert is None:
            raise BadEntry(seq, f"evidence for {cid!r}, a certificate the log never admitted")
        try:
            obs = observation(seq, body, recorded_at, with_time=cert.timed)
        except (KeyError, ValueError, TypeError, ArithmeticError) as exc:
            raise BadEntry(seq, f"evidence the policy cannot read ({type(exc).__name__}: {exc})") from None
        cert.state, tr = rules.observe(cert.policy, cert.state, obs)
        self.summary.evidence += 1
        if tr is not None:
            cert.expected.append((seq, tr))

    def _status(self, seq: int, kind: str, cid: str | None, body_text: str, recorded_at: str) -> None:
        cert = self._certs.get(cid) if cid is not None else None
        if cert is None:
            raise BadEntry(seq, f"a {kind} entry for {cid!r}, a certificate the log never admitted")
        body = json.loads(body_text)
        cause = body.get("cause") if isinstance(body, dict) else None
        if not isinstance(cause, dict):
            raise BadEntry(seq, f"a {kind} entry without a cause")
        cause_kind = cause.get("kind")
        if cause_kind == "evidence":
            tr = self._evidence_change(seq, kind, cert, body_text, cause)
        elif cause_kind == "timer":
            if cert.expected:
                raise BadEntry(seq, f"a stale-evidence change while the change caused by seq {cert.expected[0][0]} "
                               "is still unwritten")
            cert.state, tr_ = rules.check_stale(cert.policy, cert.state, parse_recorded_at(recorded_at))
            tr = self._expect_same(seq, kind, tr_, body_text, "the stale-evidence timer", by_request=False)
        elif cause_kind in ("manual", "recertify"):
            detail = body.get("detail") or {}
            if not isinstance(detail, dict):
                raise BadEntry(seq, f"a {cause_kind} revocation whose detail is not an object")
            if cause_kind == "recertify" and detail.get("superseded_by") not in cert.successor_admitted:
                raise BadEntry(seq, f"revoked as superseded by {detail.get('superseded_by')!r}, whose admission "
                               f"(superseding {cid}) is not in the log before it")
            reason = rules.SUPERSEDED_REASON if cause_kind == "recertify" else rules.MANUAL_REASON
            status, why, pid = cert.recorded
            stored = replace(cert.state, status=status, reason=why, property_id=pid)
            cert.state, tr_ = rules.revoke(stored, reason, cause, detail)
            tr = self._expect_same(seq, kind, tr_, body_text, f"a {cause_kind} revocation", by_request=True)
            cert.expected.clear()  # recomputed on the revoked state by the worker: no further changes
        else:
            raise BadEntry(seq, f"a {kind} entry with an unknown cause {cause!r}")
        cert.recorded = (tr.status, tr.reason, tr.property_id)
        self.summary.confirmed += 1

    def _evidence_change(self, seq: int, kind: str, cert: _Cert, body_text: str,
                         cause: dict[str, Any]) -> Transition:
        caused_by = cause.get("seq")
        if not cert.expected:
            raise BadEntry(seq, f"a status change caused by evidence seq {caused_by}, but under the policy rules "
                           "that evidence changes nothing")
        want_seq, tr = cert.expected[0]
        if caused_by != want_seq:
            if isinstance(caused_by, int) and caused_by > want_seq:
                raise BadEntry(seq, f"the status change caused by evidence seq {want_seq} is missing; this entry "
                               f"answers seq {caused_by} instead")
            raise BadEntry(seq, f"a status change caused by evidence seq {caused_by}, but the rules produce none "
                           f"there (the next one is caused by seq {want_seq})")
        self._expect_same(seq, kind, tr, body_text, f"evidence seq {want_seq}", by_request=False)
        cert.expected.popleft()
        self._last_answered = max(self._last_answered, want_seq)
        return tr

    @staticmethod
    def _expect_same(seq: int, kind: str, tr: Transition | None, body_text: str, what: str, *,
                     by_request: bool) -> Transition:
        if tr is None:
            raise BadEntry(seq, f"{what} changes nothing under the policy rules, yet the log records a change")
        recorded = json.loads(body_text)
        actor: Any = _NO_ACTOR
        if "actor" in recorded:
            # Who asked is not the rules' to derive: a request's caller is taken as recorded (an object, or null
            # for the worker's own changes); a change the rules make by themselves must name nobody.
            actor = recorded["actor"] if by_request else None
            if by_request and actor is not None and not isinstance(actor, dict):
                raise BadEntry(seq, f"{what} whose actor is neither an object nor null")
        try:
            want = _body_of(tr, actor)
        except CanonicalError as exc:  # pragma: no cover - the rules only produce canonical values
            raise BadEntry(seq, f"the expected change cannot be written canonically: {exc}") from None
        want_kind = KIND_REVOCATION if tr.status == rules.REVOKED else KIND_STATUS
        if kind != want_kind:
            raise BadEntry(seq, f"a {kind} entry where the rules produce a {want_kind} entry for {what}")
        if body_text != want:
            raise BadEntry(seq, f"the recorded change differs from what the policy rules produce for {what}: "
                           f"recorded {_short(body_text)}, expected {_short(want)}")
        return tr


def observation(seq: int, body: Any, recorded_at: str, *, with_time: bool) -> Observation:
    """An evidence entry as the policy sees it: the worker's reading (app/policy/worker.py `observation`) of an
    already parsed body; a unit test holds the two equal over real entries."""
    c = body.get("counters") or {}
    rob = body.get("robustness")
    return Observation(
        ledger_seq=seq, property_id=body["property_id"], t=Decimal(body["t"]),
        robustness=None if rob is None else Decimal(rob), failures=int(c.get("failures", 0)),
        trials=int(c.get("trials", 0)), config_sha256=body.get("config_sha256"),
        recorded_at=parse_recorded_at(recorded_at) if with_time else None)


def _short(text: str, limit: int = 300) -> str:
    return text if len(text) <= limit else text[:limit] + "..."


def jws_sha256(jws: str) -> str:
    """The hash an admission entry binds a certificate by (SHA-256 of the compact JWS, lowercase hex)."""
    return hashlib.sha256(jws.encode("ascii")).hexdigest()
