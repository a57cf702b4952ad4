"""Certificate reads: list, one, and the SMT-LIB2 instance behind it (SPEC §8)."""

from __future__ import annotations

from typing import Annotated

from fastapi import APIRouter, Query
from starlette.responses import PlainTextResponse, Response

from app.api.deps import DecimalRoute, LifecycleDep, PrincipalDep
from app.api.responses import JSONResponse
from app.api.routes.common import ERRORS, NOT_FOUND
from app.api.schemas import CertificateListResponse, CertificateOut
from app.auth import require
from app.certificates.payload import certificate_document
from app.errors import Forbidden

router = APIRouter(route_class=DecimalRoute, tags=["certificates"])

StatusFilter = Annotated[str | None, Query(pattern="^(valid|degraded|revoked|expired)$")]


@router.get("/v1/certificates", response_model=CertificateListResponse, responses=ERRORS)
def list_certificates(lifecycle: LifecycleDep, principal: PrincipalDep,
                      robot_id: Annotated[str | None, Query(max_length=128)] = None,
                      mission_id: Annotated[str | None, Query(max_length=256)] = None,
                      status: StatusFilter = None,
                      limit: Annotated[int, Query(ge=1, le=500)] = 50,
                      cursor: Annotated[str | None, Query(max_length=64)] = None) -> Response:
    """Certificates in issue order, filtered; follow `next_cursor` for the next page."""
    require(principal, "fleet", "auditor")
    rows, next_cursor = lifecycle.list(robot_id=robot_id, mission_id=mission_id, status=status, limit=limit,
                                       cursor=cursor)
    return JSONResponse({"certificates": [certificate_document(r, st) for r, st in rows],
                         "next_cursor": next_cursor})


@router.get("/v1/certificates/{cert_id}", response_model=CertificateOut, responses={**NOT_FOUND, **ERRORS})
def get_certificate(cert_id: str, lifecycle: LifecycleDep, principal: PrincipalDep) -> Response:
    """One certificate with its current status (fleet, auditor, or the robot it names)."""
    row = lifecycle.get(cert_id)
    if principal.role == "robot":
        if principal.robot_id != row.robot_id:
            raise Forbidden("this certificate belongs to another robot")
    else:
        require(principal, "fleet", "auditor")
    doc = certificate_document(row, lifecycle.status(cert_id).status)
    doc["log"] = lifecycle.admission_log(cert_id)  # inclusion of the admission entry in a checkpoint (§13)
    return JSONResponse(doc)


@router.get("/v1/certificates/{cert_id}/smt", response_model=None,
            responses={200: {"description": "the SMT-LIB2 script",
                             "content": {"text/plain": {"schema": {"type": "string"}}}},
                       **NOT_FOUND, **ERRORS})
def get_smt(cert_id: str, lifecycle: LifecycleDep, principal: PrincipalDep) -> Response:
    """The exact SMT-LIB2 script Z3 answered for this certificate; its SHA-256 is in the provenance."""
    require(principal, "fleet", "auditor")
    row = lifecycle.get(cert_id)
    return PlainTextResponse(row.smt_script, media_type="text/plain; charset=utf-8")
