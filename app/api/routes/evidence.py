"""Evidence in and out: POST (the certificate's robot, 202 after commit) and GET as JSON lines (SPEC §6)."""

from __future__ import annotations

from typing import Annotated, Any

from fastapi import APIRouter, Body, Request
from pydantic import BaseModel, Field
from sqlmodel import Session
from starlette.concurrency import run_in_threadpool
from starlette.responses import Response, StreamingResponse

from app.api.deps import DecimalRoute, LedgerDep, PrincipalDep, bearer
from app.api.responses import JSONResponse
from app.api.routes.common import ERRORS, NOT_FOUND
from app.api.schemas import ErrorResponse
from app.auth import authenticate, require
from app.ledger.core import Ledger
from app.ledger.evidence import evidence_lines
from app.ledger.models import IngestResult

router = APIRouter(route_class=DecimalRoute, tags=["evidence"])


class CountersIn(BaseModel):
    failures: int = Field(ge=0)
    trials: int = Field(ge=0)


class EvidenceTupleIn(BaseModel):
    """Documentation of one tuple; the service validates bodies itself so numbers stay exact."""

    seq: int = Field(ge=0, description="the robot's own sequence number for this certificate")
    t: float = Field(ge=0, description="mission time in seconds")
    property_id: str
    robustness: float | None = Field(default=None, description="timing properties")
    counters: CountersIn | None = Field(default=None, description="probabilistic properties: increments")
    job_id: str | None = Field(default=None, description="deadlines properties: the leg this completes")
    pta_hash: str
    config_sha256: str | None = None
    diag: dict[str, Any] | None = None


class EvidenceIn(BaseModel):
    tuples: list[EvidenceTupleIn] = Field(min_length=1, max_length=1000)


class LedgerHeadOut(BaseModel):
    seq: int
    hash: str


class EvidenceAccepted(BaseModel):
    accepted: int
    duplicates: int
    ledger_head: LedgerHeadOut


@router.post("/v1/certificates/{cert_id}/evidence", status_code=202, response_model=EvidenceAccepted,
             openapi_extra={"requestBody": {"required": True, "content": {"application/json": {
                 "schema": EvidenceIn.model_json_schema(ref_template="#/components/schemas/{model}")}}}},
             responses={404: {"model": ErrorResponse, "description": "no such certificate"},
                        409: {"model": ErrorResponse, "description": "foreign pta_hash, or a seq reused with "
                                                                     "different content; nothing stored"},
                        **ERRORS})
async def post_evidence(cert_id: str, body: Annotated[Any, Body(include_in_schema=False)],
                        request: Request) -> Response:
    """Append 1 to 1000 evidence tuples; answered only once they are durable. Retried seqs are duplicates.

    The hot path of the API: authentication, validation and the (group) commit run in ONE worker-thread hop
    instead of one per dependency, which is most of what a request costs besides the work itself.
    """
    token = bearer(request)
    result = await run_in_threadpool(_post_as, request.app.state.ledger, token, cert_id, body)
    return JSONResponse(result.to_dict(), status_code=202)


def _post_as(ledger: Ledger, token: str | None, cert_id: str, body: Any) -> IngestResult:
    """Authenticate the bearer token (unknown or revoked tokens are refused), then post the evidence."""
    with Session(ledger.read_engine) as s:
        principal = authenticate(s, token)
    return ledger.post_evidence(cert_id, principal.role, principal.robot_id, body, actor=principal.actor())


@router.get("/v1/certificates/{cert_id}/evidence", response_class=StreamingResponse,
            responses={200: {"content": {"application/x-ndjson": {}}}, **NOT_FOUND, **ERRORS})
def get_evidence(cert_id: str, ledger: LedgerDep, principal: PrincipalDep) -> Response:
    """The certificate's evidence in ledger order, one JSON line per tuple (+ ledger_seq, received_at)."""
    require(principal, "fleet", "auditor")
    ledger.facts(cert_id)  # NotFound before the stream starts
    return StreamingResponse(evidence_lines(ledger.read_engine, cert_id),
                             media_type="application/x-ndjson")
