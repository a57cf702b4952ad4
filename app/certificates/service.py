"""The certificate lifecycle (SPEC §3-§5, §7, §8): admit, recertify, revoke, list and show.

Built once per app (in the lifespan) from the engines, the key store, the ledger and the settings it needs;
every method opens and commits its own transactions, so a returned outcome means the rows are durable.
Outcomes are plain values; app/api/ turns them into HTTP answers.
"""

from __future__ import annotations

import hashlib
import secrets
from collections.abc import Callable, Mapping
from dataclasses import dataclass
from datetime import timedelta, timezone
from decimal import Decimal
from typing import Any

from pydantic import ValidationError
from sqlalchemy.engine import Engine
from sqlalchemy.exc import IntegrityError
from sqlmodel import Session

from app import jsonio
from app.certificates import payload as docs
from app.certificates import repository as repo
from app.certificates.schemas import AdmissionRequest
from app.certs import canonical, jws
from app.certs.jws import SigningKeySource
from app.clock import SYSTEM, Clock
from app.config import Settings
from app.errors import Conflict, InvalidInput, NotFound
from app.gate.model import Job, JobSet
from app.gate.service import Admitted, GateOptions, Rejected, decide
from app.ledger.core import Ledger
from app.ledger.documents import StatusDocuments
from app.ledger.models import StatusView
from app.ledger.status import read_status
from app.ledger.transitions import record_admission, revoke_certificate
from app.models import Certificate
from app.policy import rules

ADMITTED = "admitted"
REJECTED = "rejected"


@dataclass(frozen=True)
class AdmissionOutcome:
    """What an admission or recertification decided: the answer document and, if admitted, the new id."""

    decision: str                       # admitted | rejected
    document: dict[str, Any]
    certificate_id: str | None = None


def new_certificate_id() -> str:
    """A fresh, unguessable certificate id."""
    return "cert_" + secrets.token_hex(12)


def evaluate(req: AdmissionRequest, *, max_jobs: int,
             opts: GateOptions) -> tuple[Admitted | Rejected, dict[str, Any], dict[str, list[dict[str, Any]]]]:
    """Validate and decide, without touching storage (so a bad request stores nothing)."""
    js: JobSet = docs.validate_jobs(req.jobs, max_jobs)
    policy = rules.resolve_policy(req.policy.model_dump(exclude_none=True), "policy")
    properties = docs.resolve_properties(req.properties, js, policy)   # validated before spending solver time
    return decide(js, opts), policy, properties


def recertify_request(old_payload: Mapping[str, Any], overrides: Mapping[str, Any]) -> dict[str, Any]:
    """An admission request for a new certificate: the old certificate's mission with `overrides` applied.

    Timing properties go back to their requested form (a `deadlines` property's min_slack is recomputed by the
    gate, and one that covered every leg covers every leg of the new job set); a property's `alpha`/`gamma`/`min_trials` are kept only where they differ from the old policy's.
    The old PTA is not stored (only its hash): pass `pta` again if the mission used its own.
    """
    policy = dict(old_payload.get("policy") or {})
    props = old_payload.get("properties") or {}
    all_jobs = [j["id"] for j in props["schedulability"]["jobs"]]
    timing = []
    for p in props.get("timing") or []:
        q = {k: v for k, v in p.items() if k not in ("min_slack", "alpha")}
        if q.get("jobs") == all_jobs:
            del q["jobs"]  # it covered every leg (the default): keep covering every leg of the new job set
        if p.get("kind") == "stl":
            q["min_slack"] = p.get("min_slack")
        if "alpha" in p and p["alpha"] != policy.get("alpha"):
            q["alpha"] = p["alpha"]
        timing.append(q)
    probabilistic = []
    for p in props.get("probabilistic") or []:
        q = {"id": p["id"], "bound": p["bound"]}
        if p.get("gamma") is not None and p.get("gamma") != policy.get("gamma"):
            q["gamma"] = p["gamma"]
        if p.get("min_trials") is not None and p.get("min_trials") != policy.get("min_trials"):
            q["min_trials"] = p["min_trials"]
        probabilistic.append(q)
    bindings = old_payload.get("bindings") or {}
    validity = int(old_payload["exp"]) - int(old_payload["iat"])
    req: dict[str, Any] = {
        "mission_id": old_payload.get("mission_id"), "robot_id": old_payload["sub"],
        "jobs": [{"id": j["id"], "release": j["release"], "wcet": j["wcet"], "deadline": j["deadline"]}
                 for j in old_payload["properties"]["schedulability"]["jobs"]],
        "properties": {"timing": timing, "probabilistic": probabilistic},
        "bindings": {"config_sha256": bindings.get("config_sha256"), "event_map": bindings.get("event_map") or {}},
        "wcet_method": (old_payload.get("provenance") or {}).get("wcet_method", "measured"),
        "policy": {k: v for k, v in policy.items() if v is not None},
        "validity_s": max(1, validity),
    }
    for k, v in overrides.items():
        if v is None:
            continue
        if k in ("policy", "bindings") and isinstance(v, Mapping):
            # merged field by field over the old certificate's, as an admission merges over the defaults
            req[k] = {**req[k], **{kk: vv for kk, vv in v.items() if vv is not None}}
        else:
            req[k] = v
    return req




def pta_was_supplied(old_payload: Mapping[str, Any]) -> bool:
    """Whether a certificate's PTA came with its request: its hash is not the one derived from its own jobs
    and properties (the PTA itself is not stored, only its hash)."""
    props = old_payload.get("properties") or {}
    jobs = [Job(j["id"], Decimal(str(j["release"])), Decimal(str(j["wcet"])), Decimal(str(j["deadline"])))
            for j in props["schedulability"]["jobs"]]
    derived = canonical.pta_hash(canonical.derive_pta(jobs, {"timing": props.get("timing") or [],
                                                             "probabilistic": props.get("probabilistic") or []}))
    return bool(derived != old_payload["pta"]["hash"])


def pta_overrides(old_payload: Mapping[str, Any], overrides: Mapping[str, Any]) -> dict[str, Any]:
    """SPEC §14 "No silent changes": recertifying a certificate issued with a request-supplied PTA needs a PTA
    again or `"pta": "derived"`; `"derived"` asks for the derived one whatever the old certificate had."""
    out = dict(overrides)
    pta = out.get("pta")
    if pta == "derived":
        out.pop("pta")
        return out
    if pta is None and pta_was_supplied(old_payload):
        raise InvalidInput('the certificate was issued with a request-supplied PTA: send it again as "pta", '
                           'or "pta": "derived" to have the CA derive one from the jobs', field="pta")
    return out


class Lifecycle:
    """The certificate lifecycle for one database and one signing key store."""

    def __init__(self, engine: Engine, read_engine: Engine, keystore: SigningKeySource, ledger: Ledger,
                 settings: Settings, *, clock: Clock = SYSTEM, log_proofs: Any | None = None) -> None:
        self.engine = engine
        self.read_engine = read_engine
        self.keystore = keystore
        self.ledger = ledger
        self.settings = settings        # read at each call: limits and names follow the live settings
        self.clock = clock
        self.status_documents = StatusDocuments(keystore, settings.status_ttl_s, clock)
        self.log_proofs = log_proofs    # app.transparency.service.ProofReader: `log` proofs (SPEC §13)

    @property
    def gate(self) -> GateOptions:
        """The gate's options from the settings."""
        s = self.settings
        return GateOptions(timeout_ms=s.smt_timeout_ms, seed=s.smt_seed, max_hints=s.max_hints,
                           repair_iterations=s.repair_iterations)

    # ------------------------------------------------------------------------------------------------ issuance

    def _issue(self, session: Session, req: AdmissionRequest, decision: Admitted, policy: dict[str, Any],
               properties: dict[str, list[dict[str, Any]]], supersedes: str | None = None
               ) -> tuple[Certificate, dict[str, Any]]:
        """Sign and stage a certificate row in `session` (the caller commits)."""
        now = self.clock.now()              # stored with microseconds: it orders the certificate list
        cert_id = new_certificate_id()
        properties = docs.with_min_slack(properties, decision.jobset, decision.analysis)
        payload = docs.build_payload(req, decision, cert_id=cert_id, ca_name=self.settings.ca_name, now=now, policy=policy,
                                     properties=properties, supersedes=supersedes)
        payload_text = jsonio.dumps(payload)          # encoded once: signed, stored and answered as these bytes
        token = jws.sign_encoded(payload_text.encode("utf-8"), typ=jws.TYP_CERT, keystore=self.keystore)
        issued = now.astimezone(timezone.utc)
        row = Certificate(id=cert_id, robot_id=req.robot_id, mission_id=req.mission_id, jws=token,
                          payload_json=payload_text, pta_hash=payload["pta"]["hash"],
                          config_sha256=req.bindings.config_sha256,
                          jobset_sha256=payload["bindings"]["jobset_sha256"],
                          cert_quality=decision.cert_quality, smt_script=decision.smt.script, issued_at=issued,
                          expires_at=issued + timedelta(seconds=req.validity_s), supersedes=supersedes)
        session.add(row)
        return row, payload

    def admit(self, req: AdmissionRequest, *, idempotency_key: str | None = None,
              raw_body: bytes = b"", actor: Mapping[str, Any] | None = None) -> AdmissionOutcome:
        """Decide a mission; issue a signed certificate or explain the rejection (SPEC §8).

        With an `idempotency_key` the first answer is kept and answered again for the same body; a different
        body under the same key is refused.
        """
        request_sha256 = hashlib.sha256(raw_body).hexdigest()
        if idempotency_key is not None:
            if not 1 <= len(idempotency_key) <= 255:
                raise InvalidInput("Idempotency-Key must be 1 to 255 characters", field="Idempotency-Key")
            with Session(self.read_engine) as rs:
                replay = self._replay(rs, idempotency_key, request_sha256)
            if replay is not None:
                return replay
        decision, policy, properties = evaluate(req, max_jobs=self.settings.max_jobs, opts=self.gate)
        with Session(self.engine, expire_on_commit=False) as session:
            if isinstance(decision, Rejected):
                outcome = AdmissionOutcome(REJECTED, docs.rejection_json(decision))
            else:
                row, payload = self._issue(session, req, decision, policy, properties)
                outcome = AdmissionOutcome(ADMITTED, {"decision": ADMITTED,
                                                      "certificate": docs.certificate_document(row)}, row.id)
                record_admission(session.connection(), row, payload, self.clock.now(), actor)
            if idempotency_key is not None:
                repo.keep_answer(session, idempotency_key, request_sha256, outcome.decision,
                                 jsonio.dumps(outcome.document), outcome.certificate_id, self.clock.now())
            elif isinstance(decision, Rejected):
                return outcome      # nothing to store
            try:
                session.commit()
            except IntegrityError:
                # A concurrent request with the same Idempotency-Key won the race: answer what it answered.
                session.rollback()
                replay = self._replay(session, idempotency_key, request_sha256) if idempotency_key else None
                if replay is None:
                    raise
                return replay
        if outcome.decision == ADMITTED:
            self.ledger.appended()
        return outcome

    @staticmethod
    def _replay(session: Session, key: str, request_sha256: str) -> AdmissionOutcome | None:
        kept = repo.stored_answer(session, key)
        if kept is None:
            return None
        if kept.request_sha256 != request_sha256:
            raise InvalidInput("Idempotency-Key was already used with a different request body",
                               field="Idempotency-Key")
        return AdmissionOutcome(kept.decision, dict(kept.document), kept.certificate_id)

    def recertify(self, cert_id: str, overrides: Mapping[str, Any],
                  actor: Mapping[str, Any] | None = None) -> AdmissionOutcome:
        """Run the gate on the old mission (with overrides); if admitted, issue a certificate that `supersedes`
        the old one, mark the old one `superseded_by` and revoke it (reason `superseded`) unless it is revoked
        already. A certificate that was already superseded is a conflict: recertify its successor instead.
        """
        with Session(self.read_engine) as rs:
            old = repo.get(rs, cert_id)
        if old.superseded_by is not None:
            raise Conflict(f"certificate {cert_id} is already superseded by {old.superseded_by}; recertify that one",
                           field="id")
        old_payload = jsonio.loads(old.payload_json)
        overrides = pta_overrides(old_payload, overrides)
        try:
            req = AdmissionRequest.model_validate(recertify_request(old_payload, overrides))
        except ValidationError as exc:
            err = exc.errors()[0]
            where = ".".join(str(p) for p in err.get("loc", ())) or "body"
            raise InvalidInput(f"{where}: {err.get('msg', 'invalid value')}", field=where) from None
        decision, policy, properties = evaluate(req, max_jobs=self.settings.max_jobs, opts=self.gate)
        if isinstance(decision, Rejected):
            return AdmissionOutcome(REJECTED, docs.rejection_json(decision))
        with Session(self.engine, expire_on_commit=False) as session:
            # Build and sign before taking the write lock (large certificates take seconds).
            row, payload = self._issue(session, req, decision, policy, properties, supersedes=cert_id)
            try:
                conn = session.connection()  # take the write lock before re-reading the old certificate
                current = session.get(Certificate, cert_id)
                if current is None:
                    raise NotFound(f"no certificate {cert_id}", field="id")
                if current.superseded_by is not None:
                    raise Conflict(f"certificate {cert_id} is already superseded by {current.superseded_by}",
                                   field="id")
                record_admission(conn, row, payload, self.clock.now(), actor)
                current.superseded_by = row.id
                session.add(current)
                revoke_certificate(conn, cert_id, self.clock.now(), reason=rules.SUPERSEDED_REASON,
                                   cause={"kind": "recertify"}, detail={"superseded_by": row.id}, actor=actor)
                session.commit()
            except BaseException:
                session.rollback()
                raise
        self.ledger.appended()
        return AdmissionOutcome(ADMITTED, {"decision": ADMITTED, "certificate": docs.certificate_document(row)},
                                row.id)

    # ------------------------------------------------------------------------------------------------ revocation

    def revoke(self, cert_id: str, comment: str | None = None, actor: Mapping[str, Any] | None = None) -> bool:
        """Revoke by hand (reason `manual`); False if it was revoked already (it keeps its first reason)."""
        with Session(self.engine) as session:
            changed = revoke_certificate(session.connection(), cert_id, self.clock.now(),
                                         reason=rules.MANUAL_REASON, cause={"kind": "manual"},
                                         detail={"comment": comment} if comment else None, actor=actor)
            session.commit()
        if changed:
            self.ledger.appended()
        return changed

    def revoke_and_sign(self, cert_id: str, comment: str | None = None,
                        actor: Mapping[str, Any] | None = None) -> dict[str, Any]:
        """`revoke`, then the certificate's signed status as read after the commit."""
        self.revoke(cert_id, comment, actor)
        with self.read_engine.connect() as conn:
            view = read_status(conn, cert_id, self.clock.now())
        return self._signed(view, lambda: self._view_after_commit(cert_id))

    # ------------------------------------------------------------------------------------------------ reads

    def get(self, cert_id: str) -> Certificate:
        """The certificate row, or NotFound."""
        with Session(self.read_engine) as rs:
            return repo.get(rs, cert_id)

    def status(self, cert_id: str) -> StatusView:
        """The certificate's status now (expiry applied), or NotFound."""
        return self.ledger.status(cert_id)

    def signed_status(self, cert_id: str) -> dict[str, Any]:
        """The certificate's signed status document (SPEC §7), with the log proof of its entry (§13)."""
        return self._signed(self.ledger.status(cert_id), lambda: self.ledger.status(cert_id))

    def signed_status_json(self, cert_id: str) -> bytes:
        """`signed_status` as JSON bytes (encoded once per signed document)."""
        return self.status_documents.encoded(self.signed_status(cert_id))

    def _view_after_commit(self, cert_id: str) -> StatusView:
        with self.read_engine.connect() as conn:
            return read_status(conn, cert_id, self.clock.now())

    def _signed(self, view: StatusView, reread: Callable[[], StatusView]) -> dict[str, Any]:
        """Sign `view` with the proof of the entry behind it; if the status changed between the two reads,
        read both once more (and sign without a proof if it changed again: the next request gets one)."""
        if self.log_proofs is None:
            return self.status_documents.document(view)
        recent = self.status_documents.recent_with_proof(view)
        if recent is not None:
            return recent
        for attempt in range(2):
            consistent, log = self.log_proofs.status_log(view.certificate_id, view.status, view.reason,
                                                         view.property_id)
            if consistent:
                return self.status_documents.document(view, log)
            if attempt == 0:
                view = reread()
        return self.status_documents.document(view)

    def admission_log(self, cert_id: str) -> dict[str, Any] | None:
        """The log proof of the certificate's admission entry, or None (no log, or not yet checkpointed)."""
        return None if self.log_proofs is None else self.log_proofs.admission_log(cert_id)

    def list(self, *, robot_id: str | None = None, mission_id: str | None = None, status: str | None = None,
             limit: int = 50, cursor: str | None = None) -> tuple[list[tuple[Certificate, str]], str | None]:
        """A page of certificates in issue order with their status, and the cursor of the next page."""
        with Session(self.read_engine) as rs:
            return repo.list_page(rs, robot_id=robot_id, mission_id=mission_id, status=status, limit=limit,
                                  cursor=cursor, now=self.clock.now())
