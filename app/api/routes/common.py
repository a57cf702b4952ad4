"""Shared route bits: the documented error answers and settings → gate options."""

from __future__ import annotations

from typing import Any

from app.api.schemas import ErrorResponse
from app.config import Settings
from app.gate.service import GateOptions

ERRORS: dict[int | str, dict[str, Any]] = {
    401: {"model": ErrorResponse, "description": "missing or unknown token"},
    403: {"model": ErrorResponse, "description": "wrong role"},
    413: {"model": ErrorResponse, "description": "body too large"},
    415: {"model": ErrorResponse, "description": "not JSON"},
    422: {"model": ErrorResponse, "description": "invalid input (the message names the field)"},
    503: {"model": ErrorResponse, "description": "storage unavailable"},
}


NOT_FOUND: dict[int | str, dict[str, Any]] = {404: {"model": ErrorResponse, "description": "no such resource"}}


def gate_options(settings: Settings) -> GateOptions:
    return GateOptions(timeout_ms=settings.smt_timeout_ms, seed=settings.smt_seed, max_hints=settings.max_hints,
                       repair_iterations=settings.repair_iterations)
