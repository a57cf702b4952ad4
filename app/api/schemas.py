"""Wire models (SPEC §8). Numbers are exact Decimals: bodies are parsed with Decimal floats (app/jsonio.py)."""

from __future__ import annotations

from decimal import Decimal
from typing import Annotated, Any, Literal

from pydantic import BaseModel, BeforeValidator, ConfigDict, Field, WithJsonSchema, field_validator

from app import robot_ids
from app.jsonio import MAX_DEPTH, depth_ok
from app.numbers import NumberError, to_decimal


def _exact(v: Any) -> Decimal:
    if isinstance(v, str):
        raise ValueError("must be a JSON number, not a string")
    try:
        return to_decimal(v)
    except NumberError as exc:
        raise ValueError(str(exc)) from None


Num = Annotated[Decimal, BeforeValidator(_exact), WithJsonSchema({"type": "number"})]
Hex64 = Annotated[str, Field(pattern=r"^[0-9a-f]{64}$")]


class Strict(BaseModel):
    model_config = ConfigDict(extra="forbid")


class JobIn(Strict):
    id: str = Field(min_length=1, max_length=128)
    release: Num
    wcet: Num
    deadline: Num


class TimingPropertyIn(Strict):
    id: str = Field(min_length=1, max_length=128)
    kind: Literal["deadlines", "stl"] = "deadlines"
    jobs: list[str] | None = Field(default=None, description="deadlines: the legs it covers (default: all jobs)")
    stl: str | None = Field(default=None, max_length=4096, description="stl: formula in RTAMT syntax")
    signals: dict[str, str] | None = Field(default=None, description="stl: signal name -> 'topic:field.path'")
    min_slack: Num | None = Field(default=None, description="stl: the declared robustness margin")
    alpha: Num | None = None


class ProbabilisticPropertyIn(Strict):
    id: str = Field(min_length=1, max_length=128)
    bound: Num
    gamma: Num | None = None
    min_trials: int | None = Field(default=None, ge=1)


class PropertiesIn(Strict):
    timing: list[TimingPropertyIn] = Field(default_factory=list)
    probabilistic: list[ProbabilisticPropertyIn] = Field(default_factory=list)


class BindingsIn(Strict):
    config_sha256: Hex64 | None = None
    event_map: dict[str, str] = Field(default_factory=dict)


class PolicyIn(Strict):
    alpha: Num | None = None
    k: int | None = Field(default=None, ge=1, le=1_000_000)
    delta_rev_s: Num | None = None
    gamma: Num | None = None
    prob_test: Literal["significant", "conservative"] | None = None
    min_trials: int | None = Field(default=None, ge=1)
    stale_after_s: Num | None = None


class AdmissionRequest(Strict):
    mission_id: str | None = Field(default=None, max_length=256)
    robot_id: str = Field(min_length=1, max_length=128)
    jobs: list[JobIn] = Field(min_length=1)
    properties: PropertiesIn | None = None
    bindings: BindingsIn = Field(default_factory=BindingsIn)
    pta: dict[str, Any] | None = None
    wcet_method: Literal["measured", "static", "hybrid"] = "measured"
    policy: PolicyIn = Field(default_factory=PolicyIn)
    validity_s: int = Field(default=86400, ge=1, le=10 * 365 * 86400)

    _robot_id_readable = field_validator("robot_id")(robot_ids.pydantic_check)

    @field_validator("pta")
    @classmethod
    def _pta_depth(cls, pta: dict[str, Any] | None) -> dict[str, Any] | None:
        if pta is not None and not depth_ok(pta):
            raise ValueError(f"nests deeper than {MAX_DEPTH} levels")
        return pta

    @field_validator("jobs")
    @classmethod
    def _unique_ids(cls, jobs: list[JobIn]) -> list[JobIn]:
        seen: set[str] = set()
        for j in jobs:
            if j.id in seen:
                raise ValueError(f"duplicate job id {j.id!r}")
            seen.add(j.id)
        return jobs


class RepairRequest(Strict):
    jobs: list[JobIn] = Field(min_length=1)
    max_hints: int | None = Field(default=None, ge=1, le=1000)


class RecertifyRequest(Strict):
    jobs: list[JobIn] | None = Field(default=None, description="new job set (default: the old certificate's)")
    mission_id: str | None = None
    properties: PropertiesIn | None = None
    bindings: BindingsIn | None = None
    pta: dict[str, Any] | None = None
    wcet_method: Literal["measured", "static", "hybrid"] | None = None
    policy: PolicyIn | None = None
    validity_s: int | None = Field(default=None, ge=1, le=10 * 365 * 86400)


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


class CertificateOut(BaseModel):
    id: str
    jws: str
    payload: dict[str, Any]
    status: str | None = None


class AdmittedResponse(BaseModel):
    decision: Literal["admitted"]
    certificate: CertificateOut


class RejectedResponse(BaseModel):
    decision: Literal["rejected"]
    unsat_core: WindowOut
    violations: list[WindowOut]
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
