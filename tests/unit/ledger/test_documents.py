"""Signed revocation lists name the ledger head they were cut at, inside the signature, so a poller that has
seen a later head can tell it is being shown an older ledger (a restored database)."""

from __future__ import annotations

import json
from collections.abc import Iterator
from pathlib import Path

import pytest
from fastapi.testclient import TestClient
from sqlmodel import Session

from app.auth import create_token
from app.certs.jws import TYP_REVOCATIONS, verify_jws
from app.config import Settings
from app.main import create_app


@pytest.fixture
def client(tmp_path: Path) -> Iterator[TestClient]:
    with TestClient(create_app(Settings(data_dir=tmp_path / "data"), run_worker=False),
                    base_url="http://127.0.0.1") as c:
        yield c


def test_the_revocation_list_signs_the_ledger_head_it_was_cut_at(client: TestClient) -> None:
    with Session(client.app.state.engine) as s:  # type: ignore[attr-defined]
        fleet = {"Authorization": f"Bearer {create_token(s, 'fleet')[0]}", "Content-Type": "application/json"}
        auditor = {"Authorization": f"Bearer {create_token(s, 'auditor')[0]}"}
    mission = {"robot_id": "r1", "jobs": [{"id": "a", "release": 0, "wcet": 1, "deadline": 3}]}
    cert = client.post("/v1/admissions", content=json.dumps(mission), headers=fleet).json()["certificate"]
    client.post(f"/v1/certificates/{cert['id']}/revoke", content="{}", headers=fleet)
    head = client.get("/v1/ledger/head", headers=auditor).json()
    doc = client.get("/v1/revocations", params={"since": 500}).json()
    assert doc["revocations"] == [] and doc["ledger_head"] == {"seq": head["seq"], "hash": head["hash"]}
    jwks = client.get("/.well-known/jwks.json").json()
    signed = verify_jws(doc["jws"], jwks, typ=TYP_REVOCATIONS)
    assert signed["ledger_head"] == doc["ledger_head"] and signed["ledger_head"]["seq"] < 500
