"""Tuples are bound to their certificate: a batch captured for a certificate is not accepted by its recertified
successor (same job set, so the same PTA hash); old clients' tuples without `certificate_id` still work for
certificates that supersede nothing."""

from __future__ import annotations

import json
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import pytest
from fastapi.testclient import TestClient
from sqlmodel import Session

from app.auth import create_token
from app.config import Settings
from app.main import create_app

MISSION = {"robot_id": "r1", "jobs": [{"id": "leg-1", "release": 0, "wcet": 1, "deadline": 10}]}


@pytest.fixture
def client(tmp_path: Path) -> Iterator[TestClient]:
    with TestClient(create_app(Settings(data_dir=tmp_path / "data"), run_worker=False),
                    base_url="http://127.0.0.1") as c:
        yield c


def token(client: TestClient, role: str, robot_id: str | None = None) -> dict[str, str]:
    with Session(client.app.state.engine) as s:  # type: ignore[attr-defined]
        return {"Authorization": f"Bearer {create_token(s, role, robot_id)[0]}", "Content-Type": "application/json"}


def tup(cert: dict[str, Any], seq: int, **extra: Any) -> dict[str, Any]:
    return {"seq": seq, "t": seq, "property_id": "leg_deadlines", "job_id": "leg-1", "robustness": 5,
            "pta_hash": cert["payload"]["pta"]["hash"], **extra}


def test_a_batch_for_the_predecessor_is_refused_by_the_recertified_successor(client: TestClient) -> None:
    fleet, robot = token(client, "fleet"), token(client, "robot", "r1")
    old = client.post("/v1/admissions", content=json.dumps(MISSION), headers=fleet).json()["certificate"]
    captured = {"tuples": [tup(old, 1), tup(old, 2)]}
    assert client.post(f"/v1/certificates/{old['id']}/evidence", content=json.dumps(captured),
                       headers=robot).status_code == 202
    new = client.post(f"/v1/certificates/{old['id']}/recertify", content="{}", headers=fleet).json()["certificate"]
    assert new["payload"]["pta"]["hash"] == old["payload"]["pta"]["hash"]  # the replay the finding used
    before = client.get(f"/v1/certificates/{new['id']}/evidence", headers=fleet).text
    r = client.post(f"/v1/certificates/{new['id']}/evidence", content=json.dumps(captured), headers=robot)
    assert r.status_code == 422 and r.json()["error"]["field"] == "tuples[0].certificate_id", r.text
    named_old = {"tuples": [tup(old, 1, certificate_id=old["id"])]}
    r = client.post(f"/v1/certificates/{new['id']}/evidence", content=json.dumps(named_old), headers=robot)
    assert r.status_code == 409 and r.json()["error"]["field"] == "tuples[0].certificate_id", r.text
    assert client.get(f"/v1/certificates/{new['id']}/evidence", headers=fleet).text == before  # nothing stored
    bound = {"tuples": [tup(new, 1, certificate_id=new["id"])]}
    r = client.post(f"/v1/certificates/{new['id']}/evidence", content=json.dumps(bound), headers=robot)
    assert r.status_code == 202, r.text
    line = json.loads(client.get(f"/v1/certificates/{new['id']}/evidence", headers=fleet).text.splitlines()[-1])
    assert line["certificate_id"] == new["id"]  # recorded as posted, so the ledger shows the binding


def test_certificate_id_is_optional_but_checked_for_a_first_certificate(client: TestClient) -> None:
    fleet, robot = token(client, "fleet"), token(client, "robot", "r1")
    cert = client.post("/v1/admissions", content=json.dumps(MISSION), headers=fleet).json()["certificate"]
    other = client.post("/v1/admissions", content=json.dumps(MISSION), headers=fleet).json()["certificate"]
    ok = client.post(f"/v1/certificates/{cert['id']}/evidence", content=json.dumps({"tuples": [tup(cert, 1)]}),
                     headers=robot)
    assert ok.status_code == 202
    wrong = {"tuples": [tup(cert, 2, certificate_id=other["id"])]}
    r = client.post(f"/v1/certificates/{cert['id']}/evidence", content=json.dumps(wrong), headers=robot)
    assert r.status_code == 409 and r.json()["error"]["field"] == "tuples[0].certificate_id"
