"""Wire models (SPEC §8): the documented answers. Requests are the lifecycle's own (app/certificates/schemas.py)."""

from __future__ import annotations

from typing import Any, Literal

from pydantic import BaseModel, Field

# ---- responses (documentation models; routes write JSON themselves so numbers stay exact) ----

class ErrorBody(BaseModel):
    code: str
    message: str
    field: str | None = None
    error_id: str | None = None


class ErrorResponse(BaseModel):
    error: ErrorBody


class WindowOut(BaseModel):
    jobs: list[str]
    t1: float
    t2: float
    demand: float
    length: float
    deficit: float


class ViolationOut(WindowOut):
    jobs: list[str] = Field(description="the window's jobs in request order, at most 1 000 (SPEC §17)")
    jobs_total: int = Field(description="how many jobs the window holds")
    jobs_truncated: bool = Field(description="true when `jobs` lists only the first 1 000 of them")


class HintOut(BaseModel):
    kind: Literal["extend_deadline", "reduce_wcet", "advance_release", "extend_all_deadlines", "scale_wcets"]
    job_id: str | None = None
    jobs: list[str] | None = None
    delta: float
    factor: float | None = None
    new_value: float | None = None
    verified: bool
    resulting_min_slack: float
    heuristic: str | None = None


class LogProofOut(BaseModel):
    """Inclusion of one ledger entry in a signed transparency-log checkpoint (SPEC §13)."""

    checkpoint: str = Field(description="C2SP signed note: the checkpoint with the log's signature and cosignatures")
    entry_seq: int = Field(description="ledger seq of the entry (leaf index entry_seq - 1)")
    inclusion: list[str] = Field(description="RFC 9162 inclusion proof, base64 hashes from leaf to root")
    entry: str = Field(description="the entry's RFC 8785 text: the leaf data the proof is for")


class CertificateOut(BaseModel):
    id: str
    jws: str
    payload: dict[str, Any]
    status: str | None = None
    log: LogProofOut | None = Field(default=None, description="the admission entry's inclusion proof (null until "
                                                               "a checkpoint covers it)")


class AdmittedResponse(BaseModel):
    decision: Literal["admitted"]
    certificate: CertificateOut


class RejectedResponse(BaseModel):
    decision: Literal["rejected"]
    unsat_core: WindowOut
    violations: list[ViolationOut]
    repair_hints: list[HintOut]
    plan: list[HintOut] | None = None
    plan_reason: str | None = None
    smt2: str
    provenance: dict[str, Any]


class RepairResponse(BaseModel):
    feasible: bool
    hints: list[HintOut]
    plan: list[HintOut] | None = None
    plan_reason: str | None = None


class CertificateListResponse(BaseModel):
    certificates: list[CertificateOut]
    next_cursor: str | None = None


class HealthResponse(BaseModel):
    status: str
    version: str


class Jwk(BaseModel):
    kty: Literal["OKP"]
    crv: Literal["Ed25519"]
    x: str
    kid: str
    alg: Literal["EdDSA"]
    use: Literal["sig"]


class JwksResponse(BaseModel):
    keys: list[Jwk]
