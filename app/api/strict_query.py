"""Unknown query parameters are 422, not ignored (SPEC §14): `?robot=amr-07` must not list every certificate."""

from __future__ import annotations

from fastapi import Request

from app.errors import InvalidInput

_known_cache: dict[int, frozenset[str]] = {}


def _known(route: object) -> frozenset[str]:
    key = id(route)
    names = _known_cache.get(key)
    if names is None:
        dependant = getattr(route, "dependant", None)
        if dependant is None:
            names = frozenset()
        else:
            found: set[str] = set()
            stack = [dependant]
            while stack:  # the route's own parameters and those of every dependency it uses
                d = stack.pop()
                found.update(p.alias for p in d.query_params)
                stack.extend(d.dependencies)
            names = frozenset(found)
        _known_cache[key] = names
    return names


def reject_unknown_query(request: Request) -> None:
    """An app-wide dependency: refuse any query parameter the matched route does not declare."""
    if not request.query_params:
        return
    route = request.scope.get("route")
    if route is None:
        return
    known = _known(route)
    unknown = sorted(set(request.query_params) - known)
    if unknown:
        allowed = ", ".join(sorted(known)) or "none"
        raise InvalidInput(f"unknown query parameter {unknown[0]!r} (allowed: {allowed})", field=unknown[0])
