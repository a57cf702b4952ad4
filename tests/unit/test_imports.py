"""The dependency rule, read from the source: api -> certificates -> {gate, certs, ledger, policy} -> {numbers,
errors}, and no import cycle anywhere in app/ (function-local imports included, so none can hide one)."""

from __future__ import annotations

import ast
from collections.abc import Iterator
from pathlib import Path

APP = Path(__file__).resolve().parents[2] / "app"

# Lower layers: none of them may reach up into the lifecycle, authentication or the HTTP layer.
CORE = ("app.gate", "app.certs", "app.policy", "app.ledger")
FORBIDDEN_FOR_CORE = ("app.api", "app.certificates", "app.auth", "app.main", "fastapi", "starlette")
FORBIDDEN_FOR_LIFECYCLE = ("app.api", "app.main", "fastapi", "starlette")
BASE = ("app.numbers", "app.errors", "app.clock")


def module_name(path: Path) -> str:
    parts = list(path.relative_to(APP.parent).with_suffix("").parts)
    if parts[-1] == "__init__":
        parts.pop()
    return ".".join(parts)


MODULES = {module_name(p): p for p in APP.rglob("*.py")}


def imports_of(path: Path) -> Iterator[str]:
    """Every module name `path` imports (top level or inside functions), resolved to app modules if it can."""
    tree = ast.parse(path.read_text(), filename=str(path))
    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            for alias in node.names:
                yield alias.name
        elif isinstance(node, ast.ImportFrom) and node.module is not None and node.level == 0:
            yield node.module
            for alias in node.names:
                sub = f"{node.module}.{alias.name}"
                if sub in MODULES:      # `from app.ledger import repository` depends on that module
                    yield sub


def within(name: str, prefixes: tuple[str, ...]) -> bool:
    return any(name == p or name.startswith(p + ".") for p in prefixes)


def graph() -> dict[str, set[str]]:
    return {m: {i for i in imports_of(p) if i in MODULES and i != m} for m, p in MODULES.items()}


def all_imports() -> dict[str, set[str]]:
    return {m: set(imports_of(p)) for m, p in MODULES.items()}


def test_the_parser_sees_the_layers() -> None:
    # guards the test itself: if the walk found nothing, every assertion below would pass vacuously
    g = graph()
    assert "app.certificates.service" in g and "app.ledger.core" in g["app.certificates.service"]
    assert "app.policy.rules" in g["app.ledger.facts"]


def test_core_packages_never_import_the_lifecycle_auth_or_http() -> None:
    bad = sorted((m, i) for m, deps in all_imports().items() if within(m, CORE)
                 for i in deps if within(i, FORBIDDEN_FOR_CORE))
    assert bad == []


def test_the_lifecycle_never_imports_http() -> None:
    bad = sorted((m, i) for m, deps in all_imports().items() if within(m, ("app.certificates",))
                 for i in deps if within(i, FORBIDDEN_FOR_LIFECYCLE))
    assert bad == []


def test_numbers_errors_and_clock_import_nothing_above_them() -> None:
    bad = sorted((m, i) for m, deps in graph().items() if within(m, BASE) for i in deps if not within(i, BASE))
    assert bad == []


def test_wire_schemas_are_imported_only_by_the_http_layer() -> None:
    users = sorted(m for m, deps in graph().items() if "app.api.schemas" in deps)
    assert users and all(within(m, ("app.api",)) for m in users), users


def test_no_import_cycles() -> None:
    g = graph()
    state: dict[str, int] = {}      # 1 = on the current path, 2 = finished
    cycles: list[list[str]] = []

    def visit(m: str, path: list[str]) -> None:
        state[m] = 1
        for n in sorted(g[m]):
            if state.get(n) == 1:
                cycles.append(path[path.index(n):] + [n] if n in path else [m, n])
            elif n not in state:
                visit(n, path + [n])
        state[m] = 2

    for m in sorted(g):
        if m not in state:
            visit(m, [m])
    assert cycles == []
