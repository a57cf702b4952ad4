"""Token management over HTTP for `admin` (SPEC §14): POST/GET/DELETE /v1/tokens."""

from __future__ import annotations

from typing import Literal

from fastapi import APIRouter, Request
from pydantic import BaseModel, Field
from starlette.concurrency import run_in_threadpool
from starlette.responses import Response

from app import tokens
from app.api.deps import DecimalRoute, PrincipalDep, SessionDep, SettingsDep
from app.api.responses import JSONResponse
from app.api.routes.common import ERRORS, NOT_FOUND
from app.auth import require
from app.certificates.schemas import Strict
from app.errors import InvalidInput

router = APIRouter(route_class=DecimalRoute, tags=["tokens"])


class TokenCreateIn(Strict):
    role: Literal["admin", "fleet", "auditor", "robot"]
    robot_id: str | None = Field(default=None, min_length=1, max_length=128, description="robot tokens only")
    label: str | None = Field(default=None, max_length=200)
    expires_in: str | None = Field(default=None, max_length=32, description="90s, 15m, 12h, 30d, 2w; default never")


class TokenOut(BaseModel):
    id: str
    role: str
    robot_id: str | None
    label: str | None
    created_at: str
    expires_at: str | None
    revoked_at: str | None
    state: str = Field(description="active | revoked | expired")


class TokenCreatedOut(TokenOut):
    token: str = Field(description="the secret, shown once; only its hash is stored")


class TokenListOut(BaseModel):
    tokens: list[TokenOut]


@router.post("/v1/tokens", status_code=201, response_model=TokenCreatedOut, responses=ERRORS)
def create_token(body: TokenCreateIn, request: Request, session: SessionDep, principal: PrincipalDep,
                 settings: SettingsDep) -> Response:
    """Create a token; the answer holds the secret once (never logged)."""
    require(principal, "admin")
    secret, row = tokens.create(session, settings.data_dir, body.role, body.robot_id, body.label, body.expires_in,
                                by=principal.token_id)
    request.state.audit_token_id = row.id
    return JSONResponse({**tokens.token_json(row), "token": secret}, status_code=201,
                        headers={"Cache-Control": "no-store", "Location": f"/v1/tokens/{row.id}"})


@router.get("/v1/tokens", response_model=TokenListOut, responses=ERRORS)
def list_tokens(session: SessionDep, principal: PrincipalDep) -> Response:
    """Every token's id, role, robot, dates and state (no secrets: only their hashes exist)."""
    require(principal, "admin")
    return JSONResponse({"tokens": tokens.listing(session)})


@router.delete("/v1/tokens/{token_id}", response_model=TokenOut, responses={**NOT_FOUND, **ERRORS})
async def revoke_token(token_id: str, session: SessionDep, principal: PrincipalDep,
                       settings: SettingsDep) -> Response:
    """Revoke a token by id; it is refused at once. Revoking a revoked token answers it unchanged."""
    require(principal, "admin")
    if "." in token_id:
        raise InvalidInput("give the token id (tk_...), not the whole token: a secret in a URL ends up in logs",
                           field="token_id")
    row = await run_in_threadpool(tokens.revoke, session, settings.data_dir, token_id, principal.token_id)
    return JSONResponse(tokens.token_json(row))
