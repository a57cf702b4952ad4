"""Signed status, the signed revocation list, manual revocation and recertification (SPEC §7, §8)."""

from __future__ import annotations

from typing import Annotated, Any

from fastapi import APIRouter, Query, Request
from fastapi.exceptions import RequestValidationError
from pydantic import BaseModel, Field, ValidationError
from starlette.concurrency import run_in_threadpool
from starlette.responses import Response

from app import jsonio
from app.api.deps import (
    DecimalRoute,
    KeyStoreDep,
    LifecycleDep,
    PrincipalDep,
    ReadSessionDep,
    SettingsDep,
    UnsupportedMediaType,
)
from app.api.responses import JSONResponse
from app.api.routes.common import ERRORS, admission_response
from app.api.schemas import AdmittedResponse, ErrorResponse, LogProofOut, RejectedResponse
from app.auth import require
from app.certificates.schemas import RecertifyRequest
from app.certificates.service import Lifecycle
from app.errors import InvalidInput
from app.ledger.documents import revocation_document

router = APIRouter(route_class=DecimalRoute, tags=["status"])
MAX_SEQ = 2**63 - 1  # SQLite INTEGER range
NOT_FOUND: dict[int | str, dict[str, Any]] = {404: {"model": ErrorResponse, "description": "no such certificate"}}


class StatusOut(BaseModel):
    certificate_id: str
    status: str = Field(description="valid | degraded | revoked | expired")
    reason: str | None
    property_id: str | None
    since: str
    evaluated_through: int = Field(description="ledger seq up to which the policy has been applied")
    produced_at: str
    next_update: str
    log: LogProofOut | None = Field(description="inclusion proof of the entry behind the status (SPEC §13); null "
                                                "until a checkpoint covers it")
    jws: str = Field(description="compact JWS (typ veriros-status+jwt) over the other fields")


class RevocationOut(BaseModel):
    certificate_id: str
    reason: str | None
    revoked_at: str
    ledger_seq: int


class LedgerHeadOut(BaseModel):
    seq: int
    hash: str


class RevocationListOut(BaseModel):
    revocations: list[RevocationOut]
    next_since: int
    ledger_head: LedgerHeadOut = Field(description="the ledger head the list was cut at (a poller that saw a "
                                                    "later head is being shown an older ledger)")
    produced_at: str
    next_update: str
    jws: str


class RevokeIn(BaseModel):
    comment: str | None = Field(default=None, max_length=1000, description="recorded in the ledger entry")


@router.get("/v1/certificates/{cert_id}/status", response_model=StatusOut, responses={**NOT_FOUND, **ERRORS})
async def get_status(cert_id: str, request: Request) -> Response:
    """The certificate's signed status (OCSP-style); not to be trusted past `next_update`. No token needed.

    Served on the event loop from one long-lived read connection (see `app.ledger.status.StatusReader`).
    """
    lifecycle: Lifecycle = request.app.state.lifecycle
    return Response(lifecycle.signed_status_json(cert_id), media_type="application/json",
                    headers={"Cache-Control": "no-cache"})


@router.get("/v1/revocations", response_model=RevocationListOut, responses=ERRORS)
def get_revocations(session: ReadSessionDep, keystore: KeyStoreDep, settings: SettingsDep,
                    since: Annotated[int, Query(ge=0, le=MAX_SEQ, description="ledger seq; revocations after it")] = 0,
                    limit: Annotated[int, Query(ge=1, le=10000)] = 1000) -> Response:
    """Signed list of revocations after ledger seq `since`, oldest first; continue with `next_since`."""
    return JSONResponse(revocation_document(session.connection(), since, limit, keystore,
                                                    settings.status_ttl_s))


async def _optional_json(request: Request) -> Any:
    """An optional JSON body: None when empty (a bare POST), else parsed with exact decimals."""
    raw = await request.body()
    if not raw.strip():
        return None
    ctype = request.headers.get("content-type", "").split(";")[0].strip().lower()
    if ctype != "application/json" and not ctype.endswith("+json"):
        raise UnsupportedMediaType(f"Content-Type must be application/json (got {ctype or 'none'})")
    request.state.json_body = body = jsonio.loads(raw)
    return body


REVOKE_BODY = {"requestBody": {"required": False, "content": {"application/json": {
    "schema": RevokeIn.model_json_schema()}}}}
RECERTIFY_BODY = {"requestBody": {"required": False, "content": {"application/json": {
    "schema": RecertifyRequest.model_json_schema(ref_template="#/components/schemas/{model}")}}}}


@router.post("/v1/certificates/{cert_id}/revoke", response_model=StatusOut, openapi_extra=REVOKE_BODY,
             responses={**NOT_FOUND, **ERRORS})
async def post_revoke(cert_id: str, request: Request, principal: PrincipalDep, lifecycle: LifecycleDep) -> Response:
    """Revoke by hand (reason `manual`); a revoked certificate keeps its reason. Answers the signed status.

    The body is optional: nothing, `{}` or `{"comment": "..."}` (recorded in the ledger entry).
    """
    require(principal, "fleet")
    comment = _comment(await _optional_json(request))
    doc = await run_in_threadpool(lifecycle.revoke_and_sign, cert_id, comment, principal.actor())
    return JSONResponse(doc)


def _comment(body: Any) -> str | None:
    if body is None:
        return None
    if not isinstance(body, dict) or set(body) - {"comment"}:
        raise InvalidInput('body must be empty or {"comment": "..."}', field="body")
    c = body.get("comment")
    if c is not None and (not isinstance(c, str) or len(c) > 1000):
        raise InvalidInput("comment must be a string of at most 1000 characters", field="comment")
    if c is not None and not c.isascii():
        try:
            c.encode("utf-8")
        except UnicodeEncodeError:
            raise InvalidInput("comment holds a lone surrogate (not valid Unicode)", field="comment") from None
    return c


@router.post("/v1/certificates/{cert_id}/recertify", status_code=201, response_model=AdmittedResponse,
             openapi_extra=RECERTIFY_BODY,
             responses={200: {"model": RejectedResponse, "description": "Rejected: UNSAT core and repair hints"},
                        409: {"model": ErrorResponse, "description": "already superseded"}, **NOT_FOUND, **ERRORS})
async def post_recertify(cert_id: str, request: Request, principal: PrincipalDep,
                         lifecycle: LifecycleDep) -> Response:
    """Submit the old job set (empty body) or a new one to the gate; if admitted the new certificate
    `supersedes` the old one, which is revoked with reason `superseded` unless it was revoked already."""
    require(principal, "fleet")
    raw = await _optional_json(request)
    try:
        overrides = {} if raw is None else RecertifyRequest.model_validate(raw).model_dump(exclude_none=True)
    except ValidationError as exc:
        raise RequestValidationError(exc.errors()) from None
    outcome = await run_in_threadpool(lifecycle.recertify, cert_id, overrides, principal.actor())
    return admission_response(outcome)
