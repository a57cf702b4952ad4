"""POST /v1/admissions and POST /v1/repairs (SPEC §3, §4, §8)."""

from __future__ import annotations

from typing import Annotated

from fastapi import APIRouter, Header, Request
from starlette.responses import Response

from app import admission
from app.api.deps import DecimalRoute, KeyStoreDep, PrincipalDep, SessionDep, SettingsDep
from app.api.responses import JSONResponse
from app.api.routes.common import ERRORS, gate_options
from app.api.schemas import AdmissionRequest, AdmittedResponse, RejectedResponse, RepairRequest, RepairResponse
from app.auth import require
from app.repairs import repair_answer

router = APIRouter(route_class=DecimalRoute, tags=["admissions"])


@router.post("/v1/admissions", status_code=201, response_model=AdmittedResponse,
             responses={200: {"model": RejectedResponse, "description": "Rejected: UNSAT core and repair hints"},
                        **ERRORS})
def post_admission(body: AdmissionRequest, request: Request, session: SessionDep, principal: PrincipalDep,
                   settings: SettingsDep, keystore: KeyStoreDep,
                   idempotency_key: Annotated[str | None, Header()] = None) -> Response:
    """Decide a mission's EDF feasibility; issue a signed certificate (201) or explain the rejection (200)."""
    require(principal, "fleet")
    answer = admission.admit(session, keystore, body, max_jobs=settings.max_jobs, opts=gate_options(settings),
                             ca_name=settings.ca_name,
                             idempotency_key=None if idempotency_key is None else f"{principal.token_id}:{idempotency_key}",
                             raw_body=getattr(request.state, "raw_body", b""))
    headers = {"Location": answer.location} if answer.location else None
    return JSONResponse(answer.body, status_code=answer.status_code, headers=headers)


@router.post("/v1/repairs", response_model=RepairResponse, responses=ERRORS)
def post_repairs(body: RepairRequest, principal: PrincipalDep, settings: SettingsDep) -> Response:
    """Verified, minimal single-change repairs for an infeasible job set (and a plan when none suffices)."""
    require(principal, "fleet")
    return JSONResponse(repair_answer(body, settings))
