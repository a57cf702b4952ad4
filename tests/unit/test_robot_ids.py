"""Robot ids that look alike to people are refused at admission and at token creation, naming the field."""

from __future__ import annotations

import json
import unicodedata
from collections.abc import Callable
from typing import Any

import pytest
from fastapi.testclient import TestClient
from sqlmodel import Session

from app import robot_ids
from app.auth import create_token
from app.errors import InvalidInput

LOOKALIKES = {
    "decomposed é (NFD)": unicodedata.normalize("NFD", "amr-é"),
    "zero-width space": "amr-1\u200b",
    "zero-width joiner": "amr\u200d-1",
    "right-to-left override": "amr-\u202e1",
    "left-to-right isolate": "\u2066amr-1",
    "byte-order mark": "\ufeffamr-1",
    "trailing space": "amr-1 ",
    "leading tab": "\tamr-1",
    "newline": "amr-1\nforged line",
    "NUL": "amr\x00-1",
    "no-break space": "amr\u00a01",
    "line separator": "amr\u20281",
}


@pytest.mark.parametrize("name", sorted(LOOKALIKES))
def test_lookalike_ids_are_refused(name: str) -> None:
    assert robot_ids.problem(LOOKALIKES[name]) is not None
    with pytest.raises(InvalidInput, match="robot_id") as info:
        robot_ids.check(LOOKALIKES[name])
    assert info.value.field == "robot_id"


@pytest.mark.parametrize("ok", ["amr-07", "amr é", "ロボット-1", "Ω-3", "a"])
def test_readable_ids_pass(ok: str) -> None:
    assert robot_ids.check(ok) == ok


def test_admission_refuses_them_with_422_naming_robot_id(client: TestClient,
                                                          auth: Callable[..., dict[str, str]]) -> None:
    fleet = auth("fleet")
    for value in LOOKALIKES.values():
        body: dict[str, Any] = {"robot_id": value, "jobs": [{"id": "a", "release": 0, "wcet": 1, "deadline": 3}]}
        r = client.post("/v1/admissions", content=json.dumps(body),
                        headers={**fleet, "Content-Type": "application/json"})
        assert r.status_code == 422, (value, r.text)
        assert r.json()["error"]["field"] == "robot_id"
    listed = client.get("/v1/certificates", headers=fleet).json()
    assert listed["certificates"] == []


def test_token_creation_refuses_them(client: TestClient) -> None:
    with Session(client.app.state.engine) as s:  # type: ignore[attr-defined]
        for value in LOOKALIKES.values():
            with pytest.raises(InvalidInput, match="robot_id"):
                create_token(s, "robot", value)
        create_token(s, "robot", "amr-07")
