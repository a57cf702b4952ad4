"""The certificate's content (SPEC §3-§5): request checks beyond the schema, the signed payload, and the
rejection document. No storage and no HTTP here: `service.py` stores, app/api/ answers.
"""

from __future__ import annotations

from datetime import datetime, timezone
from decimal import Decimal
from typing import Any, Sequence

from simplejson import RawJSON

import app as app_pkg
from app.certificates import texts
from app.certificates.schemas import AdmissionRequest, JobIn, PropertiesIn
from app.certs import canonical
from app.certs.verify import CERT_FORMAT
from app.errors import InvalidInput
from app.gate import pdc
from app.gate.model import Job, JobSet
from app.gate.repair import Hint, RepairResult
from app.gate.service import Admitted, Rejected
from app.models import Certificate
from app.policy.rules import MIN_GAMMA
from app.stl import check_stl

# ---------------------------------------------------------------- validation

def _job_field(i: int, job: JobIn, name: str) -> str:
    return f"jobs[{i}].{name}"


def validate_jobs(jobs: Sequence[JobIn], max_jobs: int) -> JobSet:
    """SPEC §1's input rules beyond the schema; the message names the job and the field."""
    if len(jobs) > max_jobs:
        raise InvalidInput(f"a mission has at most {max_jobs} jobs (got {len(jobs)})", field="jobs")
    for i, j in enumerate(jobs):
        if j.release < 0:
            raise InvalidInput(f"job {j.id!r}: release must be >= 0 (got {j.release})",
                               field=_job_field(i, j, "release"))
        if j.wcet < 0:
            raise InvalidInput(f"job {j.id!r}: wcet must be >= 0 (got {j.wcet})", field=_job_field(i, j, "wcet"))
        if j.deadline < j.release:
            raise InvalidInput(f"job {j.id!r}: deadline must be >= release ({j.deadline} < {j.release})",
                               field=_job_field(i, j, "deadline"))
    return JobSet.of(Job(j.id, j.release, j.wcet, j.deadline) for j in jobs)


def _fraction_field(value: Decimal | None, field: str, *, low_open: bool = True, high: Decimal = Decimal(1),
                    high_open: bool = True) -> None:
    if value is None:
        return
    if (value <= 0 if low_open else value < 0) or (value >= high if high_open else value > high):
        lo = "(0" if low_open else "[0"
        hi = f"{high})" if high_open else f"{high}]"
        raise InvalidInput(f"{field} must be in {lo}, {hi} (got {value})", field=field)


def _min_gamma(value: Decimal | None, field: str) -> None:
    if value is not None and value < MIN_GAMMA:
        raise InvalidInput(f"{field} must be at least {MIN_GAMMA} (got {value})", field=field)


def _claim_id(seen: set[str], prop_id: str, where: str) -> None:
    if prop_id in seen:
        raise InvalidInput(f"duplicate property id {prop_id!r}", field=f"{where}.id")
    seen.add(prop_id)


def resolve_properties(props: PropertiesIn | None, js: JobSet,
                       policy: dict[str, Any]) -> dict[str, list[dict[str, Any]]]:
    """The certificate's timing and probabilistic properties, validated, with alpha/gamma resolved (SPEC §5).

    Runs once per admission, before the gate; `with_min_slack` then fills the deadlines properties' margins.
    """
    if props is None:
        props = PropertiesIn.model_validate({"timing": [{"id": "leg_deadlines"}]})
    index = {job.id: i for i, job in enumerate(js.jobs)}
    seen: set[str] = set()
    timing: list[dict[str, Any]] = []
    for n, t in enumerate(props.timing):
        where = f"properties.timing[{n}]"
        _claim_id(seen, t.id, where)
        _fraction_field(t.alpha, f"{where}.alpha", high_open=False)
        alpha = t.alpha if t.alpha is not None else policy["alpha"]
        if t.kind == "deadlines":
            for name in ("stl", "signals", "min_slack"):
                if getattr(t, name) is not None:
                    raise InvalidInput(f"{name} is only for kind 'stl'", field=f"{where}.{name}")
            ids = t.jobs if t.jobs is not None else [j.id for j in js.jobs]
            if not ids:
                raise InvalidInput("a deadlines property needs at least one job", field=f"{where}.jobs")
            for k, jid in enumerate(ids):
                if jid not in index:
                    raise InvalidInput(f"unknown job id {jid!r}", field=f"{where}.jobs[{k}]")
            timing.append({"id": t.id, "kind": "deadlines", "jobs": list(ids), "alpha": alpha})
        else:
            if not t.stl:
                raise InvalidInput("an stl property needs its formula", field=f"{where}.stl")
            if not t.signals:
                raise InvalidInput("an stl property needs its signals", field=f"{where}.signals")
            if t.min_slack is None:
                raise InvalidInput("an stl property needs its declared min_slack", field=f"{where}.min_slack")
            if t.jobs is not None:
                raise InvalidInput("jobs is only for kind 'deadlines'", field=f"{where}.jobs")
            check_stl(t.stl, t.signals, where)
            timing.append({"id": t.id, "kind": "stl", "stl": t.stl, "signals": dict(t.signals),
                           "min_slack": t.min_slack, "alpha": alpha})
    probabilistic: list[dict[str, Any]] = []
    for n, q in enumerate(props.probabilistic):
        where = f"properties.probabilistic[{n}]"
        _claim_id(seen, q.id, where)
        _fraction_field(q.bound, f"{where}.bound")
        _fraction_field(q.gamma, f"{where}.gamma")
        _min_gamma(q.gamma, f"{where}.gamma")
        probabilistic.append({"id": q.id, "bound": q.bound,
                              "gamma": q.gamma if q.gamma is not None else policy["gamma"],
                              "min_trials": q.min_trials if q.min_trials is not None else policy["min_trials"]})
    return {"timing": timing, "probabilistic": probabilistic}


def with_min_slack(properties: dict[str, list[dict[str, Any]]], js: JobSet,
                   analysis: pdc.Analysis) -> dict[str, list[dict[str, Any]]]:
    """The properties with each deadlines property's min_slack: the least EDF slack of its jobs (SPEC §5)."""
    index = {job.id: i for i, job in enumerate(js.jobs)}
    timing = [dict(p, min_slack=js.dec(min(analysis.slack[index[jid]] for jid in p["jobs"])))
              if p["kind"] == "deadlines" else p for p in properties["timing"]]
    return {"timing": timing, "probabilistic": properties["probabilistic"]}


# ---------------------------------------------------------------- documents

def window_json(js: JobSet, w: pdc.Window) -> dict[str, Any]:
    return {"jobs": [js.jobs[i].id for i in w.jobs], "t1": js.dec(w.t1), "t2": js.dec(w.t2),
            "demand": js.dec(w.demand), "length": js.dec(w.t2 - w.t1), "deficit": js.dec(w.demand - (w.t2 - w.t1))}


def violation_json(js: JobSet, w: pdc.Window) -> dict[str, Any]:
    """A violated window on the wire: at most pdc.MAX_LISTED_JOBS ids, with the total (SPEC §17)."""
    listed, total, truncated = w.listed_jobs()
    ids = js.ids
    return {"jobs": [ids[i] for i in listed], "jobs_total": total, "jobs_truncated": truncated,
            "t1": js.dec(w.t1), "t2": js.dec(w.t2), "demand": js.dec(w.demand), "length": js.dec(w.t2 - w.t1),
            "deficit": js.dec(w.demand - (w.t2 - w.t1))}


def hint_json(h: Hint) -> dict[str, Any]:
    out: dict[str, Any] = {"kind": h.kind}
    if h.job_id is not None:
        out["job_id"] = h.job_id
    if h.jobs is not None:
        out["jobs"] = list(h.jobs)
    out["delta"] = h.delta
    if h.factor is not None:
        out["factor"] = h.factor
    if h.new_value is not None:
        out["new_value"] = h.new_value
    out.update({"verified": h.verified, "resulting_min_slack": h.resulting_min_slack, "heuristic": h.heuristic})
    return out


def repairs_json(r: RepairResult) -> dict[str, Any]:
    return {"feasible": r.feasible, "hints": [hint_json(h) for h in r.hints],
            "plan": None if r.plan is None else [hint_json(h) for h in r.plan], "plan_reason": r.plan_reason}


def rejection_json(d: Rejected) -> dict[str, Any]:
    js = d.jobset
    body: dict[str, Any] = {
        "decision": "rejected",
        "unsat_core": window_json(js, d.core),
        "violations": [violation_json(js, w) for w in d.analysis.violations],
        "repair_hints": [hint_json(h) for h in d.repairs.hints],
        "plan": None if d.repairs.plan is None else [hint_json(h) for h in d.repairs.plan],
        "plan_reason": d.repairs.plan_reason,
        "smt2": d.smt.script,
        "provenance": {"tool": "veriros", "version": app_pkg.__version__, "solver": d.smt.solver,
                       "encoding": d.smt.encoding, "smt_sha256": d.smt.sha256, "smt_answer": d.smt.answer,
                       "decided_by": d.decided_by, "check_ms": round(Decimal(d.check_ms), 3)},
    }
    return body


# ---------------------------------------------------------------- the signed payload

def build_payload(req: AdmissionRequest, decision: Admitted, *, cert_id: str, ca_name: str, now: datetime,
                  policy: dict[str, Any], properties: dict[str, list[dict[str, Any]]],
                  supersedes: str | None = None) -> dict[str, Any]:
    js = decision.jobset
    iat = int(now.replace(tzinfo=timezone.utc).timestamp())
    # ids and numbers formatted once for the three documents that list every job (app/certificates/texts.py)
    job_texts = texts.JobTexts.of(js)
    jobset = texts.jobset_canonical(job_texts)
    pta_hash = (canonical.pta_hash(req.pta) if req.pta is not None else
                "sha256:" + texts.sha256_hex(texts.derived_pta_canonical(job_texts, jobset, properties)))
    payload: dict[str, Any] = {
        "iss": ca_name, "sub": req.robot_id, "jti": cert_id, "iat": iat, "exp": iat + req.validity_s,
        "format": CERT_FORMAT,
        "mission_id": req.mission_id,
        "pta": {"hash": pta_hash},
        "properties": {"schedulability": RawJSON(texts.schedulability_text(js, decision.analysis, job_texts)),
                       **properties},
        "bindings": {"config_sha256": req.bindings.config_sha256, "jobset_sha256": texts.sha256_hex(jobset),
                     "event_map": dict(req.bindings.event_map)},
        "policy": policy,
        "provenance": {"tool": "veriros", "version": app_pkg.__version__, "solver": decision.smt.solver,
                       "encoding": decision.smt.encoding, "smt_sha256": decision.smt.sha256,
                       "cert_quality": decision.cert_quality, "wcet_method": req.wcet_method,
                       "check_ms": round(Decimal(decision.check_ms), 3),
                       **smt_provenance(decision)},
    }
    if supersedes is not None:
        payload["supersedes"] = supersedes
    return payload


def smt_provenance(decision: Admitted) -> dict[str, Any]:
    """The witness parts Z3 checked (byte ranges and hashes in the stored script), and why not `exact`."""
    out: dict[str, Any] = {"smt_parts": [dict(part) for part in decision.smt.parts]}
    if decision.cert_quality != "exact":
        out["best_effort_reason"] = decision.smt.reason
    return out


def certificate_document(row: Certificate, status: str | None = None) -> dict[str, Any]:
    """A certificate as answered (SPEC §8): id, token and the signed payload as stored, optionally its status."""
    out: dict[str, Any] = {"id": row.id, "jws": row.jws, "payload": RawJSON(row.payload_json)}
    if status is not None:
        out["status"] = status
    return out
