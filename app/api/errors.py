"""The one place where domain errors become HTTP answers. Every error body is {"error": {"code", "message"}}."""

from __future__ import annotations

import logging
import uuid
from typing import Any

from fastapi import FastAPI, Request
from fastapi.exceptions import RequestValidationError
from sqlalchemy.exc import SQLAlchemyError
from starlette.exceptions import HTTPException as StarletteHTTPException
from starlette.responses import Response

from app import errors
from app.api.responses import JSONResponse
from app.certs.keys import KeyStoreError
from app.db import storage_unavailable
from app.extract import ExtractError
from app.transparency.logkey import LogKeyError
from app.transparency.monitor import MonitorError
from app.transparency.witness import WitnessError

log = logging.getLogger("veriros.api")

class UnsupportedMediaType(errors.VerirosError):
    """A body that is not JSON (HTTP 415)."""

    code = "unsupported_media_type"


STATUS: dict[type[errors.VerirosError], int] = {
    errors.InvalidInput: 422,
    errors.NotFound: 404,
    errors.Conflict: 409,
    errors.Unauthenticated: 401,
    errors.Forbidden: 403,
    errors.StorageUnavailable: 503,
    errors.InternalError: 500,
    errors.VerificationFailed: 422,
    errors.SchemaNotAtHead: 503,            # a server on a database it cannot use is unavailable, not broken
    UnsupportedMediaType: 415,
    ExtractError: 422,
    # Signing keys unavailable or changed under the CA (SPEC's "storage unavailable"); the message never
    # carries an absolute path (KeyStoreError scrubs them; the full detail goes to the server log).
    KeyStoreError: 503,
    # The other key files' messages name server paths: a client learns only that it broke (error id, log).
    LogKeyError: 500,                       # the same for the transparency log's key file
    WitnessError: 500,                      # and for a witness's (raised by `veriros witness`, never by a route)
    MonitorError: 500,                      # `veriros log verify` only, never a route
}


def error_response(status: int, code: str, message: str, *, field: str | None = None,
                   error_id: str | None = None, headers: dict[str, str] | None = None) -> Response:
    body: dict[str, Any] = {"code": code, "message": message}
    if field is not None:
        body["field"] = field
    if error_id is not None:
        body["error_id"] = error_id
    return JSONResponse({"error": body}, status_code=status, headers=headers)


def _status_for(exc: errors.VerirosError) -> int | None:
    for cls in type(exc).__mro__:
        if cls in STATUS:
            return STATUS[cls]
    return None


def _loc_text(loc: tuple[Any, ...] | list[Any]) -> str:
    parts: list[str] = []
    for p in loc:
        if isinstance(p, int):
            parts.append(f"[{p}]")
        else:
            parts.append(("." if parts else "") + str(p))
    return "".join(parts)


def validation_message(exc: RequestValidationError, body: Any) -> tuple[str, str]:
    """(field, message) for the first validation error, naming the job id where the field is a job's."""
    err = exc.errors()[0]
    loc = [p for p in err.get("loc", ()) if p != "body"]
    field = _loc_text(loc) or "body"
    msg = str(err.get("msg", "invalid value")).removeprefix("Value error, ")
    if len(loc) >= 2 and loc[0] == "jobs" and isinstance(loc[1], int) and isinstance(body, dict):
        jobs = body.get("jobs")
        if isinstance(jobs, list) and loc[1] < len(jobs) and isinstance(jobs[loc[1]], dict):
            jid = jobs[loc[1]].get("id")
            if isinstance(jid, str):
                return field, f"{field}: job {jid!r}: {msg}"
    if err.get("type") == "missing":
        return field, f"{field}: field required"
    if err.get("type") == "extra_forbidden":
        return field, f"{field}: unknown field"
    return field, f"{field}: {msg}"


def domain_error_response(exc: errors.VerirosError) -> Response:
    """The HTTP answer for a domain error; 500 `internal_error` with an error id (never the message) when the
    error is unmapped or internal, so no server detail such as a file path reaches a client."""
    status = _status_for(exc)
    if status is None or (status == 500 and not isinstance(exc, errors.InternalError)):
        error_id = getattr(exc, "error_id", None) or uuid.uuid4().hex
        log.error("internal error %s (error id %s): %s", type(exc).__name__, error_id, exc.message)
        return error_response(500, "internal_error", "internal error; see the server log", error_id=error_id)
    error_id = getattr(exc, "error_id", None)
    message = exc.message
    if exc.field and exc.field not in message:
        message = f"{exc.field}: {message}"
    headers = {"Retry-After": "5"} if status == 503 else None
    return error_response(status, exc.code, message, field=exc.field, error_id=error_id, headers=headers)


def install(app: FastAPI) -> None:
    @app.exception_handler(errors.VerirosError)
    async def _domain(_req: Request, exc: errors.VerirosError) -> Response:
        return domain_error_response(exc)

    @app.exception_handler(RequestValidationError)
    async def _validation(req: Request, exc: RequestValidationError) -> Response:
        body = getattr(req.state, "json_body", None)
        field, message = validation_message(exc, body)
        return error_response(422, "invalid_input", message, field=field)

    @app.exception_handler(StarletteHTTPException)
    async def _http(_req: Request, exc: StarletteHTTPException) -> Response:
        code = {404: "not_found", 405: "method_not_allowed", 413: "payload_too_large",
                415: "unsupported_media_type"}.get(exc.status_code, "http_error")
        return error_response(exc.status_code, code, str(exc.detail), headers=getattr(exc, "headers", None))

    @app.exception_handler(SQLAlchemyError)
    async def _storage(_req: Request, exc: SQLAlchemyError) -> Response:
        # Disk full, read-only database, lock timeout, lost connection, no pooled connection: the data already
        # stored is intact; say so, not 500. Any other database error is a bug (500 with an error id).
        unavailable = storage_unavailable(exc)
        if unavailable is None:
            return _internal(exc)
        log.error("%s", unavailable.message)
        return error_response(503, "storage_unavailable", unavailable.message, headers={"Retry-After": "5"})

    @app.exception_handler(Exception)
    async def _unexpected(_req: Request, exc: Exception) -> Response:
        return _internal(exc)


def _internal(exc: BaseException) -> Response:
    error_id = uuid.uuid4().hex
    log.error("unexpected error (error id %s)", error_id, exc_info=exc)
    return error_response(500, "internal_error", "internal error; see the server log", error_id=error_id)
