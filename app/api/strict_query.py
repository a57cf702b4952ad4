"""Unknown query parameters are 422, not ignored (SPEC §14): `?robot=amr-07` must not list every certificate.

An app-wide dependency, so it runs before the route's own ones; on a route that needs a token the caller
is authenticated first, so a missing or unknown token is still 401 (SPEC §8) and the access log names the
caller of a 422.
"""

from __future__ import annotations

from dataclasses import dataclass

from fastapi import Request
from sqlmodel import Session
from starlette.concurrency import run_in_threadpool

from app.errors import InvalidInput


@dataclass(frozen=True)
class _RouteQuery:
    names: frozenset[str]
    needs_token: bool


_cache: dict[int, _RouteQuery] = {}


def _route_query(route: object) -> _RouteQuery:
    from app.api.deps import get_principal

    key = id(route)
    found = _cache.get(key)
    if found is None:
        names: set[str] = set()
        needs_token = False
        dependant = getattr(route, "dependant", None)
        stack = [dependant] if dependant is not None else []
        while stack:  # the route's own parameters and those of every dependency it uses
            d = stack.pop()
            names.update(p.alias for p in d.query_params)
            needs_token = needs_token or d.call is get_principal
            stack.extend(d.dependencies)
        found = _cache[key] = _RouteQuery(frozenset(names), needs_token)
    return found


async def reject_unknown_query(request: Request) -> None:
    """Refuse any query parameter the matched route does not declare (after authenticating, where needed).

    Async, so the usual request (no unknown parameter) is not handed to the thread pool and back: on the
    event-loop routes (signed status) that hop cost more than the route itself. Only a refusal that must
    authenticate first reads the database, and it does so in the thread pool.
    """
    # Only the JSON API under /v1: the dashboard's pages read their own query strings (filters, `next`).
    if not request.query_params or not request.url.path.startswith("/v1/"):
        return
    route = request.scope.get("route")
    if route is None:
        return
    rq = _route_query(route)
    unknown = sorted(set(request.query_params) - rq.names)
    if not unknown:
        return
    if rq.needs_token:
        from app.api.deps import bearer
        from app.auth import authenticate

        def principal() -> object:
            with Session(request.app.state.read_engine) as s:
                return authenticate(s, bearer(request))

        request.state.principal = await run_in_threadpool(principal)
    allowed = ", ".join(sorted(rq.names)) or "none"
    raise InvalidInput(f"unknown query parameter {unknown[0]!r} (allowed: {allowed})", field=unknown[0])
