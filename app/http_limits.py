"""Limits on what one HTTP connection or request may cost before anyone authenticates.

Uvicorn (0.57, httptools parser) has no cap on a request line or header block, no timeout before the first
byte or for a half-sent head or body, and no cap on open connections: a 64 MiB URL cost ~10 s of CPU on
the event loop (the URL and header buffers grow by concatenation), and thousands of idle sockets exhausted
the file descriptors with nothing logged. `LimitedHttpTools` adds, per connection:

* a head cap (`max_head_bytes`, default 64 KiB for request line plus headers): 414 (no header yet) or 431,
  checked after every chunk, so at most one socket read (≤ 256 KiB) is parsed past the limit;
* a head timeout (`head_timeout_s`, default 10 s) from the connection (or the first byte of a keep-alive
  request) to the end of the headers: an idle socket is closed, a half-sent head gets 408;
* a body idle timeout (`body_idle_timeout_s`, default 30 s without a byte while a body is incomplete);
* a connection cap (`max_connections`, default 1000, never above the descriptor limit minus a reserve):
  connections over it get 503 with `Retry-After` and are closed at once.

Every limit that bites is logged (at most once per 10 s per kind, with the count since the last line).

`EarlyAuth` (ASGI) answers 401 to a request whose body is large (or chunked) and whose bearer token is
unknown, before a byte of the body is read; `ClientDisconnect` (a client leaving mid-body) is logged at
debug level and counted as status 499 instead of reaching the generic 500 handler.
"""

from __future__ import annotations

import asyncio
import logging
import resource
import threading
import time
from dataclasses import dataclass
from typing import Any, ClassVar

from starlette.concurrency import run_in_threadpool
from starlette.requests import ClientDisconnect
from starlette.types import ASGIApp, Message, Receive, Scope, Send

log = logging.getLogger("veriros.limits")

EARLY_AUTH_BODY_BYTES = 64 * 1024  # smaller bodies are parsed (fast) and authenticated by the route
FD_RESERVE = 64  # descriptors kept for the database, the log, the key files


@dataclass(frozen=True)
class Limits:
    """Per-connection limits of `veriros serve` (see the module docstring)."""

    max_head_bytes: int = 64 * 1024
    head_timeout_s: float = 10.0
    body_idle_timeout_s: float = 30.0
    max_connections: int = 1000
    keep_alive_s: int = 5

    def effective_max_connections(self) -> int:
        """`max_connections`, lowered to fit the process's descriptor limit."""
        soft, _hard = resource.getrlimit(resource.RLIMIT_NOFILE)
        if soft == resource.RLIM_INFINITY:
            return self.max_connections
        return max(8, min(self.max_connections, soft - FD_RESERVE))


class LimitLog:
    """Rate-limited warnings: the first bite of a kind is logged at once, then at most every `every_s`."""

    def __init__(self, every_s: float = 10.0) -> None:
        self.every_s = every_s
        self._last: dict[str, float] = {}
        self._count: dict[str, int] = {}
        self._lock = threading.Lock()

    def bite(self, kind: str, detail: str) -> None:
        now = time.monotonic()
        with self._lock:
            self._count[kind] = self._count.get(kind, 0) + 1
            last = self._last.get(kind)
            if last is not None and now - last < self.every_s:
                return
            n = self._count.pop(kind)
            self._last[kind] = now
        log.warning("limit %s: %s (%d time%s since the last report)", kind, detail, n, "" if n == 1 else "s")

    def total(self, kind: str) -> int:
        """Bites of `kind` not yet reported (tests)."""
        with self._lock:
            return self._count.get(kind, 0)


LIMIT_LOG = LimitLog()

_REASONS = {408: b"Request Timeout", 414: b"URI Too Long", 431: b"Request Header Fields Too Large",
            503: b"Service Unavailable"}


def _plain_response(status: int, message: str, extra: bytes = b"") -> bytes:
    body = message.encode("ascii")
    return (b"HTTP/1.1 %d %s\r\ncontent-type: text/plain; charset=utf-8\r\ncontent-length: %d\r\n"
            b"connection: close\r\n%s\r\n%s" % (status, _REASONS[status], len(body), extra, body))


def protocol_class(limits: Limits) -> type[asyncio.Protocol]:
    """An httptools protocol class for uvicorn's `http=` option that enforces `limits`."""
    from uvicorn.protocols.http.httptools_impl import HttpToolsProtocol

    max_connections = limits.effective_max_connections()

    class LimitedHttpTools(HttpToolsProtocol):
        """uvicorn's httptools protocol with head/body timeouts, a head cap and a connection cap."""

        limits_: ClassVar[Limits] = limits

        def __init__(self, *args: Any, **kwargs: Any) -> None:
            super().__init__(*args, **kwargs)
            self._in_head = True
            self._head_bytes = 0
            self._timer: asyncio.TimerHandle | None = None

        # -- timers ---------------------------------------------------------------------------------

        def _arm(self, delay: float, what: str) -> None:
            self._disarm()
            self._timer = self.loop.call_later(delay, self._expired, what)

        def _disarm(self) -> None:
            if self._timer is not None:
                self._timer.cancel()
                self._timer = None

        def _expired(self, what: str) -> None:
            self._timer = None
            if self.transport is None or self.transport.is_closing():
                return
            if what == "head":
                if self.cycle is not None and not self.cycle.response_complete:
                    return  # a pipelined head behind a request still being answered
                if self._head_bytes:
                    LIMIT_LOG.bite("head_timeout", f"{self._client()} sent {self._head_bytes} bytes of a request "
                                   f"head in {self.limits_.head_timeout_s:g} s; 408")
                    self.transport.write(_plain_response(408, "request head not received in time"))
                else:
                    LIMIT_LOG.bite("idle_timeout", f"{self._client()} sent nothing for "
                                   f"{self.limits_.head_timeout_s:g} s; closed")
            else:
                LIMIT_LOG.bite("body_timeout", f"{self._client()} sent no body bytes for "
                               f"{self.limits_.body_idle_timeout_s:g} s; closed")
            self.transport.close()

        def _client(self) -> str:
            return "%s:%d" % self.client if self.client else "a client"

        # -- protocol -------------------------------------------------------------------------------

        def connection_made(self, transport: asyncio.Transport) -> None:  # type: ignore[override]
            super().connection_made(transport)
            if len(self.connections) > max_connections:
                LIMIT_LOG.bite("connections", f"{len(self.connections) - 1} connections open (max "
                               f"{max_connections}); new connection from {self._client()} refused with 503")
                transport.write(_plain_response(503, "too many connections", b"retry-after: 1\r\n"))
                transport.close()
                return
            self._arm(self.limits_.head_timeout_s, "head")

        def connection_lost(self, exc: Exception | None) -> None:
            self._disarm()
            super().connection_lost(exc)

        def data_received(self, data: bytes) -> None:
            if self._in_head:
                self._head_bytes += len(data)
            elif self.cycle is not None and self.cycle.more_body:
                self._arm(self.limits_.body_idle_timeout_s, "body")
            super().data_received(data)
            if self._in_head and self._head_bytes > self.limits_.max_head_bytes and not self.transport.is_closing():
                status = 431 if self.headers else 414
                LIMIT_LOG.bite("head_size", f"{self._client()} sent a request head over "
                               f"{self.limits_.max_head_bytes} bytes; {status}")
                self.transport.write(_plain_response(status, f"request line and headers are limited to "
                                                             f"{self.limits_.max_head_bytes} bytes"))
                self.transport.close()

        def on_message_begin(self) -> None:
            super().on_message_begin()
            if self._timer is None:  # the first byte of a keep-alive request: its head has a deadline too
                self._arm(self.limits_.head_timeout_s, "head")

        def on_headers_complete(self) -> None:
            self._in_head = False
            self._head_bytes = 0
            self._arm(self.limits_.body_idle_timeout_s, "body")
            super().on_headers_complete()

        def on_message_complete(self) -> None:
            super().on_message_complete()
            self._disarm()
            self._in_head = True
            self._head_bytes = 0

    return LimitedHttpTools


def uvicorn_options(limits: Limits) -> dict[str, Any]:
    """Keyword arguments for `uvicorn.run` that apply `limits` (h11 with its own head cap without httptools)."""
    opts: dict[str, Any] = {"limit_concurrency": limits.effective_max_connections(),
                            "timeout_keep_alive": limits.keep_alive_s,
                            "h11_max_incomplete_event_size": limits.max_head_bytes}
    try:
        import httptools  # noqa: F401
    except ImportError:  # pragma: no cover - uvicorn[standard] installs it
        opts["http"] = "h11"
        log.warning("httptools is not installed: head cap via h11, no head or body timeouts")
    else:
        opts["http"] = protocol_class(limits)
    return opts


class EarlyAuth:
    """401 before reading a large body when the bearer token is unknown; a vanished client is not a 500."""

    def __init__(self, app: ASGIApp, body_bytes: int = EARLY_AUTH_BODY_BYTES) -> None:
        self.app = app
        self.body_bytes = body_bytes

    async def __call__(self, scope: Scope, receive: Receive, send: Send) -> None:
        if scope["type"] != "http":
            await self.app(scope, receive, send)
            return
        headers = dict(scope.get("headers", []))
        auth = headers.get(b"authorization")
        if auth is not None and self._large_body(headers):
            refusal = await run_in_threadpool(self._refusal, scope, auth)
            if refusal is not None:
                await refusal(scope, receive, send)
                return
        started = False

        async def tracking(msg: Message) -> None:
            nonlocal started
            if msg["type"] == "http.response.start":
                started = True
            await send(msg)

        try:
            await self.app(scope, receive, tracking)
        except ClientDisconnect:
            log.debug("client %s left during %s %s", scope.get("client"), scope["method"], scope["path"])
            if not started:  # 499 (client closed request) for the metrics; the server drops it
                await send({"type": "http.response.start", "status": 499, "headers": []})
                await send({"type": "http.response.body", "body": b""})

    def _large_body(self, headers: dict[bytes, bytes]) -> bool:
        if b"chunked" in headers.get(b"transfer-encoding", b"").lower():
            return True
        try:
            return int(headers.get(b"content-length", b"0")) > self.body_bytes
        except ValueError:
            return False

    @staticmethod
    def _refusal(scope: Scope, auth: bytes) -> Any:
        from sqlmodel import Session

        from app.api.errors import domain_error_response
        from app.auth import authenticate
        from app.errors import Unauthenticated, VerirosError

        scheme, _, value = auth.decode("latin-1").partition(" ")
        try:
            if scheme.lower() != "bearer" or not value.strip():
                raise Unauthenticated("Authorization must be 'Bearer <token>'")
            with Session(scope["app"].state.read_engine) as s:
                authenticate(s, value.strip())
        except VerirosError as exc:
            resp = domain_error_response(exc)
            resp.headers["connection"] = "close"  # do not read (or wait for) the rest of the body
            return resp
        return None
