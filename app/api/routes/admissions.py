"""POST /v1/admissions and POST /v1/repairs (SPEC §3, §4, §8)."""

from __future__ import annotations

from typing import Annotated

from fastapi import APIRouter, Header, Request
from starlette.responses import Response

from app.api.deps import DecimalRoute, LifecycleDep, PrincipalDep, SettingsDep
from app.api.responses import JSONResponse
from app.api.routes.common import ERRORS, admission_response
from app.api.schemas import AdmittedResponse, RejectedResponse, RepairResponse
from app.auth import require
from app.certificates.payload import repairs_json
from app.certificates.schemas import AdmissionRequest, RepairRequest
from app.repairs import repair_hints

router = APIRouter(route_class=DecimalRoute, tags=["admissions"])


@router.post("/v1/admissions", status_code=201, response_model=AdmittedResponse,
             responses={200: {"model": RejectedResponse, "description": "Rejected: UNSAT core and repair hints"},
                        **ERRORS})
def post_admission(body: AdmissionRequest, request: Request, principal: PrincipalDep, lifecycle: LifecycleDep,
                   idempotency_key: Annotated[str | None, Header()] = None) -> Response:
    """Decide a mission's EDF feasibility; issue a signed certificate (201) or explain the rejection (200)."""
    require(principal, "fleet")
    key = None if idempotency_key is None else f"{principal.token_id}:{idempotency_key}"
    outcome = lifecycle.admit(body, idempotency_key=key, raw_body=getattr(request.state, "raw_body", b""),
                              actor=principal.actor())
    return admission_response(outcome)


@router.post("/v1/repairs", response_model=RepairResponse, responses=ERRORS)
def post_repairs(body: RepairRequest, principal: PrincipalDep, settings: SettingsDep) -> Response:
    """Verified, minimal single-change repairs for an infeasible job set (and a plan when none suffices)."""
    require(principal, "fleet")
    return JSONResponse(repairs_json(repair_hints(body, settings)))
