"""Endpoints anyone may call: JWKS, health, Prometheus metrics."""

from __future__ import annotations

from fastapi import APIRouter, Request
from prometheus_client import CONTENT_TYPE_LATEST, generate_latest
from starlette.responses import Response

import app as app_pkg
from app.api.deps import KeyStoreDep
from app.api.errors import error_response
from app.api.responses import JSONResponse
from app.api.schemas import HealthResponse, JwksResponse
from app.certs.keys import JWKS_MAX_AGE_S
from app.db import run

router = APIRouter(tags=["public"])


@router.get("/.well-known/jwks.json", response_model=JwksResponse)
def jwks(keystore: KeyStoreDep) -> Response:
    """Every public key the CA has signed with (RFC 7517); old keys stay so old certificates verify."""
    return JSONResponse(keystore.jwks(), headers={"Cache-Control": f"max-age={JWKS_MAX_AGE_S}"})


@router.get("/healthz", response_model=HealthResponse)
async def healthz(request: Request, keystore: KeyStoreDep) -> Response:
    # On the event loop, not the thread pool: a writer stuck elsewhere may tie up every worker thread for a
    # few seconds, and liveness must still answer. A WAL read never waits for the write lock.
    with request.app.state.read_engine.connect() as conn:
        run(conn, "SELECT 1")
    problem = keystore.problem()  # a key changed or vanished under the running CA: not healthy
    if problem is not None:
        return error_response(503, "key_store_error", f"signing key store alarm: {problem}",
                              headers={"Retry-After": "5"})
    return JSONResponse({"status": "ok", "version": app_pkg.__version__})


@router.get("/metrics", response_class=Response, responses={200: {"content": {"text/plain": {}}}})
def metrics(request: Request) -> Response:
    """Prometheus text exposition of this process's counters and histograms."""
    return Response(generate_latest(request.app.state.metrics.registry), media_type=CONTENT_TYPE_LATEST)
