"""GET /readyz: named readiness checks, 200 when all pass, 503 naming the failing ones (SPEC §14)."""

from __future__ import annotations

from fastapi import APIRouter, Request
from starlette.concurrency import run_in_threadpool
from starlette.responses import Response

from app.api.responses import JSONResponse
from app.readiness import run_checks

router = APIRouter(tags=["public"])


@router.get("/readyz", responses={503: {"description": "not ready: `failing` names the checks that failed"}})
async def readyz(request: Request) -> Response:
    """Readiness for load balancers and orchestrators; `/healthz` stays plain liveness."""
    ready, body = await run_in_threadpool(run_checks, request.app.state)
    metrics = getattr(request.app.state, "metrics", None)
    if metrics is not None and hasattr(metrics, "observe_readiness"):
        metrics.observe_readiness(body)
    return JSONResponse(body, status_code=200 if ready else 503, headers={"Cache-Control": "no-store"})
