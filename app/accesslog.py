"""One JSON access-log line per request, and the request metrics (SPEC §14).

A line holds time, method, route template, status, duration, the authenticated token id and the
certificate id from the path; never a query string, a header value, a secret or a body. Written to the
`veriros.access` logger (stderr under `veriros serve`), so any log shipper can collect it.
"""

from __future__ import annotations

import json
import logging
import time
from datetime import datetime, timezone
from typing import Any

from starlette.routing import Match
from starlette.types import ASGIApp, Message, Receive, Scope, Send

from app.metrics import Metrics

log = logging.getLogger("veriros.access")
UNMATCHED = "unmatched"
# Answers small enough to read for the domain counters (admissions and evidence), by route template.
_ADMISSION_ROUTES = {"/v1/admissions", "/v1/certificates/{cert_id}/recertify"}
_EVIDENCE_ROUTE = "/v1/certificates/{cert_id}/evidence"


def route_template(app: Any, scope: Scope) -> str:
    """The matched route's path template (`/v1/certificates/{cert_id}`), also for plain Starlette routes such
    as `/docs`; `unmatched` for anything else, so raw paths never become label values."""
    route = scope.get("route")
    if route is not None and getattr(route, "path", None):
        return str(route.path)
    router = getattr(app, "router", None)
    for r in getattr(router, "routes", ()):
        try:
            match, _ = r.matches({**scope, "type": "http"})
        except Exception:  # noqa: BLE001 - a route that cannot match this scope just does not match
            continue
        if match == Match.FULL and getattr(r, "path", None):
            return str(r.path)
    return UNMATCHED


class AccessLog:
    """ASGI middleware: time the request, then write the access line and count it."""

    def __init__(self, app: ASGIApp, metrics: Metrics, fastapi_app: Any, enabled: bool = True) -> None:
        self.app = app
        self.metrics = metrics
        self.fastapi_app = fastapi_app
        self.enabled = enabled

    async def __call__(self, scope: Scope, receive: Receive, send: Send) -> None:
        if scope["type"] != "http":
            await self.app(scope, receive, send)
            return
        started = time.perf_counter()
        status = 500
        body_parts: list[bytes] = []
        watch_body = False

        async def capture(msg: Message) -> None:
            nonlocal status, watch_body
            if msg["type"] == "http.response.start":
                status = msg["status"]
                watch_body = scope.get("method") == "POST" and status in (200, 201, 202)
            elif msg["type"] == "http.response.body" and watch_body and sum(map(len, body_parts)) < 65536:
                body_parts.append(msg.get("body", b""))
            await send(msg)

        try:
            await self.app(scope, receive, capture)
        finally:
            duration = time.perf_counter() - started
            route = route_template(self.fastapi_app, scope)
            method = scope.get("method", "")
            self.metrics.requests.labels(method, route, str(status)).inc()
            self.metrics.latency.labels(method, route).observe(duration)
            if method == "POST":
                self._domain(route, status, b"".join(body_parts))
            if self.enabled:
                log.info(self.line(scope, method, route, status, duration))

    def _domain(self, route: str, status: int, body: bytes) -> None:
        if route in _ADMISSION_ROUTES and status in (200, 201):
            self.metrics.admissions.labels("admitted" if status == 201 else "rejected").inc()
        elif route == _EVIDENCE_ROUTE:
            if status == 409:
                self.metrics.evidence_conflicts.inc()
            elif status == 202:
                try:
                    answer = json.loads(body)
                    self.metrics.evidence_tuples.labels("accepted").inc(int(answer["accepted"]))
                    self.metrics.evidence_tuples.labels("duplicate").inc(int(answer["duplicates"]))
                except (ValueError, KeyError, TypeError):
                    pass

    @staticmethod
    def line(scope: Scope, method: str, route: str, status: int, duration: float) -> str:
        """The JSON access line; the token id is the authenticated principal's, else null."""
        state = scope.get("state") or {}
        principal = state.get("principal") if isinstance(state, dict) else None
        token_id = getattr(principal, "token_id", None)
        if token_id is None and route == _EVIDENCE_ROUTE and status not in (401, 413, 415):
            # The evidence hot path authenticates inside its service call; a 2xx/403/404/409/422 there
            # means the bearer's token was authenticated, so its public id part is the caller.
            token_id = _bearer_token_id(scope)
        params = scope.get("path_params") or {}
        cert_id = params.get("cert_id") if isinstance(params, dict) else None
        return json.dumps({
            "time": datetime.now(timezone.utc).strftime("%Y-%m-%dT%H:%M:%S.%fZ"),
            "method": method, "route": route, "status": status, "duration_ms": round(duration * 1000, 3),
            "token_id": token_id, "role": getattr(principal, "role", None),
            "certificate_id": cert_id if isinstance(cert_id, str) and len(cert_id) <= 128 else None,
        }, separators=(",", ":"))


def _bearer_token_id(scope: Scope) -> str | None:
    """The public id part of a `vr_tk_....secret` bearer token (the secret is never looked at)."""
    for name, value in scope.get("headers") or ():
        if name == b"authorization":
            text = value.decode("latin-1")
            scheme, _, token = text.partition(" ")
            token = token.strip()
            if scheme.lower() == "bearer" and token.startswith("vr_tk_") and "." in token:
                tid = token[3:].partition(".")[0]
                return tid if len(tid) <= 40 and tid.replace("_", "").isalnum() else None
    return None
