"""FastAPI dependencies: sessions, the caller's principal, settings and the key store."""

from __future__ import annotations

from collections.abc import Callable, Coroutine, Iterator
from typing import Annotated, Any

from fastapi import Depends, Request
from fastapi.routing import APIRoute
from sqlmodel import Session
from starlette.concurrency import run_in_threadpool
from starlette.responses import Response

from app import jsonio
from app.api.errors import UnsupportedMediaType, domain_error_response
from app.auth import Principal, authenticate
from app.certificates.service import Lifecycle
from app.certs.keys import KeyStore
from app.config import Settings
from app.errors import InvalidInput, Unauthenticated, VerirosError
from app.ledger.core import Ledger


class DecimalRequest(Request):
    """A request whose JSON body parses numbers as Decimal (SPEC §1) and refuses non-JSON content types."""

    async def json(self) -> Any:
        if not hasattr(self, "_json"):
            ctype = self.headers.get("content-type", "").split(";")[0].strip().lower()
            if ctype != "application/json" and not ctype.endswith("+json"):
                raise UnsupportedMediaType(f"Content-Type must be application/json (got {ctype or 'none'})")
            raw = await self.body()
            self.state.raw_body = raw
            # A large body is parsed on a worker thread: the event loop keeps serving others meanwhile.
            self._json = jsonio.loads(raw) if len(raw) <= 65536 else await run_in_threadpool(jsonio.loads, raw)
            self.state.json_body = self._json
        return self._json


class DecimalRoute(APIRoute):
    def get_route_handler(self) -> Callable[[Request], Coroutine[Any, Any, Response]]:
        handler = super().get_route_handler()
        takes_body = self.body_field is not None

        async def route(request: Request) -> Response:
            req = DecimalRequest(request.scope, request.receive)
            if takes_body and not req.headers.get("authorization"):
                # Every body-taking route needs a token: an anonymous caller gets 401 before any parsing.
                return domain_error_response(Unauthenticated("missing bearer token"))
            if takes_body and await req.body():
                # Parse here, so a bad body is our own 4xx (FastAPI would turn any parse error into a bare 400).
                try:
                    await req.json()
                except VerirosError as exc:
                    # A bad body from an unknown caller is still 401 (SPEC §8). The token is looked up only on
                    # this failure path; a good body is authenticated by the route (in the same worker-thread
                    # hop as its work, which matters on the evidence hot path).
                    try:
                        with Session(request.app.state.read_engine) as s:
                            authenticate(s, bearer(req))
                    except VerirosError as auth_exc:
                        return domain_error_response(auth_exc)
                    return domain_error_response(exc)
            return await handler(req)

        return route


def get_settings_dep(request: Request) -> Settings:
    settings: Settings = request.app.state.settings
    return settings


def get_keystore(request: Request) -> KeyStore:
    ks: KeyStore = request.app.state.keystore
    return ks


def get_lifecycle(request: Request) -> Lifecycle:
    lifecycle: Lifecycle = request.app.state.lifecycle
    return lifecycle


def get_ledger(request: Request) -> Ledger:
    ledger: Ledger = request.app.state.ledger
    return ledger


def get_session(request: Request) -> Iterator[Session]:
    """A session on the write engine (transactions start with BEGIN IMMEDIATE)."""
    with Session(request.app.state.engine, expire_on_commit=False) as s:
        yield s


def get_read_session(request: Request) -> Iterator[Session]:
    """A session on the read engine (BEGIN DEFERRED; never waits for writers in WAL mode)."""
    with Session(request.app.state.read_engine, expire_on_commit=False) as s:
        yield s


def bearer(request: Request) -> str | None:
    header = request.headers.get("authorization")
    if not header:
        return None
    scheme, _, value = header.partition(" ")
    if scheme.lower() != "bearer" or not value.strip():
        raise Unauthenticated("Authorization must be 'Bearer <token>'")
    return value.strip()


def get_principal(request: Request, session: Annotated[Session, Depends(get_read_session)]) -> Principal:
    principal = authenticate(session, bearer(request))
    request.state.principal = principal  # the access log names the caller's token id
    return principal


SessionDep = Annotated[Session, Depends(get_session)]
ReadSessionDep = Annotated[Session, Depends(get_read_session)]
PrincipalDep = Annotated[Principal, Depends(get_principal)]
SettingsDep = Annotated[Settings, Depends(get_settings_dep)]
KeyStoreDep = Annotated[KeyStore, Depends(get_keystore)]
LifecycleDep = Annotated[Lifecycle, Depends(get_lifecycle)]
LedgerDep = Annotated[Ledger, Depends(get_ledger)]

__all__ = ["DecimalRoute", "InvalidInput", "SessionDep", "ReadSessionDep", "PrincipalDep", "SettingsDep",
           "KeyStoreDep", "LifecycleDep", "LedgerDep", "UnsupportedMediaType"]
