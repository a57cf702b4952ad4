"""create_app(): the lifespan builds the engines, the key store and (with the ledger) the policy worker."""

from __future__ import annotations

import logging
from collections.abc import AsyncIterator
from contextlib import asynccontextmanager
from typing import Any

from fastapi import Depends, FastAPI
from starlette.types import ASGIApp, Message, Receive, Scope, Send

import app as app_pkg
from app import docs_ui, startup
from app.accesslog import AccessLog
from app.api import errors as api_errors
from app.api.errors import error_response
from app.api.routes import (
    admissions,
    certificates,
    evidence,
    health,
    ledger,
    public,
    status,
    tokens,
)
from app.api.strict_query import reject_unknown_query
from app.certificates.service import Lifecycle
from app.clock import SYSTEM, Clock
from app.config import Settings, get_settings
from app.db import API_LOCK_WAIT_S, make_engine
from app.gate import parallel as gate_parallel
from app.gate import smt
from app.highwater import HighWaterKeeper
from app.http_limits import EarlyAuth
from app.ledger.core import Ledger
from app.metrics import Metrics
from app.policy.worker import PolicyWorker

log = logging.getLogger("veriros")


class BodyLimit:
    """Refuse bodies over `limit` bytes with 413 before anything parses them (declared or streamed length)."""

    def __init__(self, app: ASGIApp, limit: int) -> None:
        self.app = app
        self.limit = limit

    async def __call__(self, scope: Scope, receive: Receive, send: Send) -> None:
        if scope["type"] != "http":
            await self.app(scope, receive, send)
            return
        declared = dict(scope.get("headers", [])).get(b"content-length")
        if declared is not None:
            try:
                too_big = int(declared) > self.limit
            except ValueError:
                too_big = False
            if too_big:
                await self._refuse(scope, receive, send)
                return
        seen = 0

        async def limited() -> Message:
            nonlocal seen
            msg = await receive()
            if msg["type"] == "http.request":
                seen += len(msg.get("body", b""))
                if seen > self.limit:
                    raise _TooLarge()
            return msg

        try:
            await self.app(scope, limited, send)
        except _TooLarge:
            await self._refuse(scope, receive, send)

    async def _refuse(self, scope: Scope, receive: Receive, send: Send) -> None:
        resp = error_response(413, "payload_too_large", f"request body is larger than {self.limit} bytes",
                              field="body")
        await resp(scope, receive, send)


class _TooLarge(Exception):
    pass


def create_app(settings: Settings | None = None, *, run_worker: bool = True, clock: Clock = SYSTEM,
               accept_rollback: bool = False) -> FastAPI:
    """The ASGI app; the lifespan builds the engines, key store, ledger, lifecycle and (optionally) the worker."""
    settings = settings or get_settings()
    metrics = Metrics()

    @asynccontextmanager
    async def lifespan(app: FastAPI) -> AsyncIterator[None]:
        # Data directory modes, migrations, pinned keys, high-water mark (refusals name the fix).
        prepared = startup.prepare(settings, accept_rollback=accept_rollback)
        app.state.engine = make_engine(settings.database_url, begin="IMMEDIATE", lock_wait_s=API_LOCK_WAIT_S)
        app.state.read_engine = make_engine(settings.database_url, begin="DEFERRED")
        metrics.attach_database(app.state.read_engine)
        keystore = prepared.keystore
        app.state.keystore = keystore
        smt.warm_up()
        gate_parallel.start(settings.gate_workers)  # Z3 worker processes, spawned in the background
        extras: list[Any] = [HighWaterKeeper(settings.data_dir, keystore, app.state.read_engine).start()]
        app.state.ledger = Ledger(app.state.engine, app.state.read_engine, clock=clock)
        extras.append(app.state.ledger)
        from app.transparency.service import TransparencyLog  # the Merkle log: key, checkpointer, witnesses

        app.state.tlog = TransparencyLog.from_settings(settings, app.state.engine, app.state.read_engine,
                                                       metrics.registry).start(app.state.ledger.on_append)
        extras.append(app.state.tlog)
        app.state.ready_checks = [*getattr(app.state, "ready_checks", []), *app.state.tlog.ready_checks()]
        app.state.lifecycle = Lifecycle(app.state.engine, app.state.read_engine, keystore, app.state.ledger,
                                        settings, clock=clock, log_proofs=app.state.tlog.proofs)
        if run_worker:  # the policy worker (a lease keeps one active per database)
            app.state.worker = PolicyWorker(app.state.engine, app.state.read_engine, poll_s=settings.worker_poll_s,
                                            listeners=app.state.ledger.listeners, clock=clock,
                                            facts=app.state.ledger.cert_facts).start()
            extras.append(app.state.worker)
        try:
            yield
        finally:
            for x in reversed(extras):
                x.stop()
            app.state.engine.dispose()
            app.state.read_engine.dispose()

    app = FastAPI(title="VeriROS CA", version=app_pkg.__version__, lifespan=lifespan,
                  docs_url=None, redoc_url=None, dependencies=[Depends(reject_unknown_query)],
                  description="Admission certificates for ROS 2 waypoint missions: exact EDF/PDC feasibility "
                              "confirmed by Z3, signed certificates, evidence ledger and revocation.")
    app.state.settings = settings
    app.state.metrics = metrics
    api_errors.install(app)
    for r in (admissions.router, certificates.router, public.router, evidence.router, status.router,
              ledger.router, tokens.router, health.router):
        app.include_router(r)
    from app.api.routes import log as log_routes  # transparency log read API (public)

    app.include_router(log_routes.router)
    from app.ui.routes import install as install_dashboard  # the dashboard at /ui/ (SPEC §15)
    install_dashboard(app)
    docs_ui.install(app)
    app.add_middleware(EarlyAuth)  # inside AccessLog, so a client leaving mid-body counts as 499
    app.add_middleware(AccessLog, metrics=metrics, fastapi_app=app, enabled=settings.access_log)
    app.add_middleware(BodyLimit, limit=settings.max_body_bytes)
    return app
