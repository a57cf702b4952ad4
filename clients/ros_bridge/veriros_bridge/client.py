"""HTTP to the CA (httpx): fetch the certificate and the JWKS, post evidence batches, and classify failures.

Network errors, 5xx, 408 and 429 are *transient*: the caller retries with `Backoff` (exponential from
0.1 s, capped at 2 s, with a little jitter so a fleet does not retry in lockstep). Any other 4xx is final
(`ServerRefused`, with the CA's error code and message): a bad token, an unknown certificate or a tuple the
CA will never take does not get better by retrying.
"""

from __future__ import annotations

import json
import logging
import random
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from typing import Any, TypeVar

import httpx

from veriros_bridge.errors import GaveUp, ServerRefused

log = logging.getLogger("veriros.bridge")
T = TypeVar("T")
RETRYABLE_4XX = {408, 429}


class Transient(Exception):
    """A failure worth retrying (network error, 5xx, 408, 429)."""


def _error_text(resp: httpx.Response) -> str:
    try:
        err = resp.json()["error"]
        return f"HTTP {resp.status_code} {err['code']}: {err['message']}"
    except (ValueError, KeyError, TypeError):
        return f"HTTP {resp.status_code}: {resp.text[:300]}"


@dataclass
class Backoff:
    """Exponential backoff with a cap; `reset()` after a success."""

    initial: float = 0.1
    factor: float = 2.0
    cap: float = 2.0
    jitter: float = 0.1
    _next: float = field(default=0.0, init=False)

    def delay(self) -> float:
        base = self.initial if self._next == 0.0 else min(self.cap, self._next * self.factor)
        self._next = base
        return base * (1 + random.uniform(0, self.jitter))

    def reset(self) -> None:
        self._next = 0.0


class CAClient:
    """The few CA endpoints the bridge uses. `transport` lets tests use httpx.MockTransport."""

    def __init__(self, server: str, token: str | None, *, timeout: float = 10.0,
                 transport: httpx.BaseTransport | None = None) -> None:
        headers = {"Authorization": f"Bearer {token}"} if token else {}
        self.server = server
        self._http = httpx.Client(base_url=server, headers=headers, timeout=timeout, trust_env=False,
                                  transport=transport)

    def close(self) -> None:
        self._http.close()

    def _request(self, method: str, path: str, **kw: Any) -> httpx.Response:
        try:
            resp = self._http.request(method, path, **kw)
        except httpx.TransportError as exc:
            raise Transient(f"cannot reach {self.server}: {type(exc).__name__}: {exc}") from None
        if resp.status_code >= 500 or resp.status_code in RETRYABLE_4XX:
            raise Transient(f"{method} {path}: {_error_text(resp)}")
        if resp.status_code >= 400:
            raise ServerRefused(f"{method} {path}: {_error_text(resp)}", status_code=resp.status_code)
        return resp

    def get_certificate(self, cert_id: str) -> dict[str, Any]:
        """`GET /v1/certificates/{id}`: {"id", "jws", "payload", "status"} (only the JWS is trusted)."""
        body: dict[str, Any] = self._request("GET", f"/v1/certificates/{cert_id}").json()
        return body

    def get_jwks(self) -> dict[str, Any]:
        body: dict[str, Any] = self._request("GET", "/.well-known/jwks.json").json()
        return body

    def get_status(self, cert_id: str) -> dict[str, Any]:
        body: dict[str, Any] = self._request("GET", f"/v1/certificates/{cert_id}/status").json()
        return body

    def post_evidence(self, cert_id: str, bodies: Sequence[str]) -> dict[str, Any]:
        """`POST /v1/certificates/{id}/evidence` with spooled tuple texts, as they are; the 202 answer."""
        content = ('{"tuples":[' + ",".join(bodies) + "]}").encode("utf-8")
        resp = self._request("POST", f"/v1/certificates/{cert_id}/evidence", content=content,
                             headers={"Content-Type": "application/json"})
        if resp.status_code != 202:
            raise Transient(f"evidence answered HTTP {resp.status_code}, expected 202")
        answer: dict[str, Any] = json.loads(resp.content)
        return answer


def with_retries(call: Callable[[], T], what: str, *, backoff: Backoff, give_up_after: float | None,
                 since: float | None = None, should_stop: Callable[[], bool] | None = None,
                 sleep: Callable[[float], Any] = time.sleep) -> T:
    """Run `call` until it succeeds; Transient failures wait `backoff`, at most `give_up_after` s after `since`."""
    start = time.monotonic() if since is None else since
    logged = False
    while True:
        try:
            result = call()
        except Transient as exc:
            if give_up_after is not None and time.monotonic() - start >= give_up_after:
                raise GaveUp(f"{what}: gave up after {give_up_after:g} s: {exc}") from None
            if should_stop is not None and should_stop():
                raise GaveUp(f"{what}: stopped while retrying: {exc}") from None
            wait = backoff.delay()
            if not logged or wait >= backoff.cap:
                log.warning("%s failed (%s); retrying in %.2f s", what, exc, wait)
                logged = True
            sleep(wait)
            continue
        backoff.reset()
        return result
