"""create_app(): the lifespan builds the engines, the key store and (with the ledger) the policy worker."""

from __future__ import annotations

import logging
import time
from collections.abc import AsyncIterator
from contextlib import asynccontextmanager
from typing import Any

from fastapi import FastAPI
from starlette.types import ASGIApp, Message, Receive, Scope, Send

import app as app_pkg
from app import startup
from app.api import errors as api_errors
from app.api.errors import error_response
from app.api.routes import admissions, certificates, evidence, ledger, public, status
from app.certificates.service import Lifecycle
from app.clock import SYSTEM, Clock
from app.config import Settings, get_settings
from app.db import API_LOCK_WAIT_S, make_engine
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


class RequestMetrics:
    """Count and time requests by route template (not raw path, so ids do not explode the label set)."""

    def __init__(self, app: ASGIApp, metrics: Metrics) -> None:
        self.app = app
        self.metrics = metrics

    async def __call__(self, scope: Scope, receive: Receive, send: Send) -> None:
        if scope["type"] != "http":
            await self.app(scope, receive, send)
            return
        started = time.perf_counter()
        status = 500

        async def capture(msg: Message) -> None:
            nonlocal status
            if msg["type"] == "http.response.start":
                status = msg["status"]
            await send(msg)

        try:
            await self.app(scope, receive, capture)
        finally:
            route = scope.get("route")
            name = getattr(route, "path", "unmatched")
            self.metrics.requests.labels(scope["method"], name, str(status)).inc()
            self.metrics.latency.labels(scope["method"], name).observe(time.perf_counter() - started)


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
        keystore = prepared.keystore
        app.state.keystore = keystore
        smt.warm_up()
        extras: list[Any] = [HighWaterKeeper(settings.data_dir, keystore, app.state.read_engine).start()]
        app.state.ledger = Ledger(app.state.engine, app.state.read_engine, clock=clock)
        extras.append(app.state.ledger)
        app.state.lifecycle = Lifecycle(app.state.engine, app.state.read_engine, keystore, app.state.ledger,
                                        settings, clock=clock)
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
                  description="Admission certificates for ROS 2 waypoint missions: exact EDF/PDC feasibility "
                              "confirmed by Z3, signed certificates, evidence ledger and revocation.")
    app.state.settings = settings
    app.state.metrics = metrics
    api_errors.install(app)
    for r in (admissions.router, certificates.router, public.router, evidence.router, status.router,
              ledger.router):
        app.include_router(r)
    app.add_middleware(EarlyAuth)  # inside RequestMetrics, so a client leaving mid-body counts as 499
    app.add_middleware(RequestMetrics, metrics=metrics)
    app.add_middleware(BodyLimit, limit=settings.max_body_bytes)
    return app
