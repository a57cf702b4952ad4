"""The transparency log's read API (SPEC §13, C2SP tlog-tiles) under /v1/log/: public, no token."""

from __future__ import annotations

from fastapi import APIRouter, Query, Request
from starlette.responses import Response

from app.api.responses import JSONResponse
from app.api.schemas import ErrorResponse
from app.transparency import service

router = APIRouter(prefix="/v1/log", tags=["transparency log"])

IMMUTABLE = "public, max-age=31536000, immutable"
# A partial tile never changes either, but it is superseded by the full one: keep it briefly.
PARTIAL = "public, max-age=60"
MUTABLE = "no-cache"
TEXT = "text/plain; charset=utf-8"
OCTETS = "application/octet-stream"
ERR_404 = {"model": ErrorResponse, "description": "not in the published tree, or no checkpoint yet"}
ERR_422 = {"model": ErrorResponse, "description": "malformed path or parameter (the answer names it)"}


@router.get("/checkpoint", response_class=Response, responses={200: {"content": {TEXT: {}}}, 404: ERR_404})
def get_checkpoint(request: Request) -> Response:
    """The latest signed checkpoint (C2SP tlog-checkpoint) with the witness cosignatures obtained."""
    with request.app.state.read_engine.connect() as conn:
        cp = service.published(conn)
    return Response(cp.note, media_type=TEXT, headers={"Cache-Control": MUTABLE})


@router.get("/key", response_class=Response, responses={200: {"content": {TEXT: {}}}})
def get_key(request: Request) -> Response:
    """The log's note verifier key: `<origin>+<key id>+<base64(0x01 || Ed25519 public key)>`."""
    return Response(request.app.state.tlog.verifier_key + "\n", media_type=TEXT,
                    headers={"Cache-Control": "public, max-age=300"})


@router.get("/tile/{path:path}", response_class=Response,
            responses={200: {"content": {OCTETS: {}}}, 404: ERR_404, 422: ERR_422})
def get_tile(request: Request, path: str) -> Response:
    """A hash tile `tile/<L>/<N>[.p/<W>]` or an entry bundle `tile/entries/<N>[.p/<W>]`."""
    with request.app.state.read_engine.connect() as conn:
        answer = service.tile(conn, path)
    return Response(answer.data, media_type=OCTETS,
                    headers={"Cache-Control": IMMUTABLE if answer.full else PARTIAL})


@router.get("/proof/inclusion", responses={404: ERR_404, 422: ERR_422})
def get_inclusion(request: Request, index: str | None = Query(None), size: str | None = Query(None)) -> Response:
    """`{"index", "size", "hashes": [base64...]}`: RFC 9162 inclusion proof of leaf `index` (ledger seq index+1)."""
    with request.app.state.read_engine.connect() as conn:
        return JSONResponse(service.inclusion(conn, index, size), headers={"Cache-Control": IMMUTABLE})


@router.get("/proof/consistency", responses={404: ERR_404, 422: ERR_422})
def get_consistency(request: Request, from_: str | None = Query(None, alias="from"),
                    to: str | None = Query(None)) -> Response:
    """`{"from", "to", "hashes": [base64...]}`: RFC 9162 consistency proof between two tree sizes."""
    with request.app.state.read_engine.connect() as conn:
        return JSONResponse(service.consistency(conn, from_, to), headers={"Cache-Control": IMMUTABLE})
