"""Shared fixtures: a real app on a real database (migrations applied as in production), tokens, cases.

Each test gets its own database, copied from one migrated template (migrating per test cost more than most
tests), and its own clock: time moves only when a test advances it. Tests of storage semantics (modules marked
`both_databases`) run twice, on SQLite and on PostgreSQL (`tests/pg.py`: one template database per pytest
process, `CREATE DATABASE ... TEMPLATE` per test); without a reachable server the PostgreSQL runs skip.
"""

from __future__ import annotations

import os
import shutil
from collections.abc import Callable, Iterator
from pathlib import Path
from typing import Any

import pytest
from fastapi.testclient import TestClient
from hypothesis import settings as hypothesis_settings
from sqlmodel import Session

from app.auth import create_token
from app.clock import OffsetClock
from app.config import Settings
from app.db import upgrade
from app.main import create_app
from tests import pg
from tests.support import CASES

# Hypothesis: `ci`, the default (`make test`, .ci/run), is derandomized: the same examples every run, so a red
# run is reproducible and a green one stays green. `HYPOTHESIS_PROFILE=dev` explores new examples.
hypothesis_settings.register_profile("ci", derandomize=True, database=None, deadline=None, print_blob=True)
hypothesis_settings.register_profile("dev", deadline=None)
hypothesis_settings.load_profile(os.environ.get("HYPOTHESIS_PROFILE", "ci"))


@pytest.fixture(scope="session")
def migrated_template(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """A database at head, made once per run; tests start from a copy."""
    db = tmp_path_factory.mktemp("template") / "veriros.db"
    upgrade(f"sqlite:///{db}")
    return db


(pytest_configure, pytest_generate_tests, pytest_collection_modifyitems, pytest_sessionstart, pytest_sessionfinish,
 pytest_terminal_summary) = (pg.pytest_configure, pg.pytest_generate_tests, pg.pytest_collection_modifyitems,
                             pg.pytest_sessionstart, pg.pytest_sessionfinish, pg.pytest_terminal_summary)


@pytest.fixture
def db_backend(request: pytest.FixtureRequest) -> str:
    """"sqlite", or "postgresql" for the second run of a `both_databases` test (see tests/pg.py)."""
    return str(getattr(request, "param", "sqlite"))


@pytest.fixture
def settings(tmp_path: Path, migrated_template: Path, db_backend: str) -> Iterator[Settings]:
    data = tmp_path / "data"
    data.mkdir()
    if db_backend == "postgresql":
        with pg.test_database() as url:
            yield Settings(data_dir=data, db_url=url)
        return
    shutil.copyfile(migrated_template, data / "veriros.db")
    yield Settings(data_dir=data)


@pytest.fixture
def clock() -> OffsetClock:
    """The app's clock: real time (so certificates verify offline and keep their issue order) that a test
    moves ahead with `clock.advance(seconds)` instead of sleeping."""
    return OffsetClock()


@pytest.fixture
def client(settings: Settings, clock: OffsetClock) -> Iterator[TestClient]:
    app = create_app(settings, clock=clock)
    with TestClient(app, base_url="http://127.0.0.1") as c:
        yield c


@pytest.fixture
def make_token(client: TestClient) -> Callable[..., str]:
    def make(role: str, robot_id: str | None = None) -> str:
        with Session(client.app.state.engine) as s:  # type: ignore[attr-defined]
            token, _ = create_token(s, role, robot_id)
        return token
    return make


@pytest.fixture
def auth(make_token: Callable[..., str]) -> Callable[..., dict[str, str]]:
    def headers(role: str, robot_id: str | None = None) -> dict[str, str]:
        return {"Authorization": f"Bearer {make_token(role, robot_id)}"}
    return headers


@pytest.fixture
def cases() -> dict[str, Any]:
    return CASES
