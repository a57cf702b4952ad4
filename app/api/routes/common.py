"""Shared route bits: the documented error answers and admission outcomes → HTTP."""

from __future__ import annotations

from typing import Any

from starlette.responses import Response

from app.api.responses import JSONResponse
from app.api.schemas import ErrorResponse
from app.certificates.service import ADMITTED, AdmissionOutcome

ERRORS: dict[int | str, dict[str, Any]] = {
    401: {"model": ErrorResponse, "description": "missing or unknown token"},
    403: {"model": ErrorResponse, "description": "wrong role"},
    413: {"model": ErrorResponse, "description": "body too large"},
    415: {"model": ErrorResponse, "description": "not JSON"},
    422: {"model": ErrorResponse, "description": "invalid input (the message names the field)"},
    503: {"model": ErrorResponse, "description": "storage unavailable"},
}


NOT_FOUND: dict[int | str, dict[str, Any]] = {404: {"model": ErrorResponse, "description": "no such resource"}}


def admission_response(outcome: AdmissionOutcome) -> Response:
    """An admission or recertification outcome as HTTP: 201 with Location when admitted, else 200 (SPEC §8)."""
    if outcome.decision == ADMITTED and outcome.certificate_id is not None:
        return JSONResponse(outcome.document, status_code=201,
                            headers={"Location": f"/v1/certificates/{outcome.certificate_id}"})
    return JSONResponse(outcome.document, status_code=200)
