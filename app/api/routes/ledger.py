"""The ledger for auditors: signed head, chain verification, entries as JSON lines (SPEC §6)."""

from __future__ import annotations

from typing import Annotated

from fastapi import APIRouter, Query, Request
from pydantic import BaseModel
from starlette.responses import Response, StreamingResponse

from app.api.deps import DecimalRoute, KeyStoreDep, PrincipalDep, ReadSessionDep
from app.api.responses import JSONResponse
from app.api.routes.common import ERRORS
from app.auth import require
from app.ledger.documents import entry_lines, head_document, verify_ledger

router = APIRouter(route_class=DecimalRoute, tags=["ledger"])


class LedgerHeadSigned(BaseModel):
    seq: int
    hash: str
    produced_at: str
    jws: str


class LedgerVerifyOut(BaseModel):
    ok: bool
    entries: int
    first_bad_seq: int | None


@router.get("/v1/ledger/head", response_model=LedgerHeadSigned, responses=ERRORS)
def get_head(session: ReadSessionDep, principal: PrincipalDep, keystore: KeyStoreDep) -> Response:
    """The last entry's seq and hash, signed (typ veriros-ledger-head+jwt)."""
    require(principal, "auditor")
    return JSONResponse(head_document(session.connection(), keystore))


@router.get("/v1/ledger/verify", response_model=LedgerVerifyOut, responses=ERRORS)
def get_verify(session: ReadSessionDep, principal: PrincipalDep) -> Response:
    """Recompute the whole chain from the stored rows; `first_bad_seq` names the first entry that fails."""
    require(principal, "auditor")
    return JSONResponse(verify_ledger(session.connection()).to_dict())


@router.get("/v1/ledger/entries", response_class=StreamingResponse,
            responses={200: {"content": {"application/x-ndjson": {}}}, **ERRORS})
def get_entries(request: Request, principal: PrincipalDep,
                from_seq: Annotated[int, Query(alias="from", ge=1, le=2**63 - 1)] = 1,
                limit: Annotated[int, Query(ge=1, le=100000)] = 1000) -> Response:
    """Entries with their hashes, one JSON line each, from seq `from`: an auditor re-checks the chain."""
    require(principal, "auditor")
    return StreamingResponse(entry_lines(request.app.state.read_engine, from_seq, limit),
                             media_type="application/x-ndjson")
