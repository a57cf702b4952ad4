"""Shared fixtures: a real app on a real SQLite file (migrations applied as in production), tokens, cases."""

from __future__ import annotations

import json
from collections.abc import Callable, Iterator
from pathlib import Path
from typing import Any

import pytest
from fastapi.testclient import TestClient
from sqlmodel import Session

from app.auth import create_token
from app.config import Settings
from app.main import create_app

CASES: dict[str, Any] = json.loads((Path(__file__).resolve().parent.parent / "app" / "paper_cases.json")
                                   .read_text())["cases"]


@pytest.fixture
def settings(tmp_path: Path) -> Settings:
    return Settings(data_dir=tmp_path / "data")


@pytest.fixture
def client(settings: Settings) -> Iterator[TestClient]:
    app = create_app(settings)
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
