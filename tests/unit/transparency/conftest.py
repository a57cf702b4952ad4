"""A real CA, run once per module: admissions, evidence, the worker's changes, a revocation, a recertification."""

from __future__ import annotations

import json
from collections.abc import Iterator
from decimal import Decimal
from typing import Any

import httpx
import pytest
from fastapi.testclient import TestClient
from sqlmodel import Session

from app import jsonio
from app.auth import create_token
from app.config import Settings
from app.main import create_app
from tests.unit.transparency.staticlog import CA, leaves_from_ndjson

JOBS = [{"id": "leg-1", "release": 0, "wcet": 1, "deadline": 10}]


def _post(c: TestClient, path: str, body: Any, token: str) -> httpx.Response:
    return c.post(path, content=jsonio.dumps(body), headers={"Authorization": f"Bearer {token}",
                                                             "Content-Type": "application/json"})


def _leg(cert: dict[str, Any], seq: int, robustness: str) -> dict[str, Any]:
    return {"seq": seq, "t": Decimal(seq), "property_id": "leg_deadlines", "job_id": "leg-1",
            "robustness": Decimal(robustness), "pta_hash": cert["payload"]["pta"]["hash"],
            "config_sha256": cert["payload"]["bindings"]["config_sha256"]}


def _wait(c: TestClient, cert_id: str, seq: int) -> None:
    assert c.app.state.worker.wait_for(seq), "the worker did not catch up"  # type: ignore[attr-defined]


@pytest.fixture(scope="module")
def ca(tmp_path_factory: pytest.TempPathFactory) -> Iterator[CA]:
    app = create_app(Settings(data_dir=tmp_path_factory.mktemp("ca")))
    with TestClient(app, base_url="http://127.0.0.1") as c:
        with Session(app.state.engine) as s:
            fleet, _ = create_token(s, "fleet", None)
            auditor, _ = create_token(s, "auditor", None)
            robot, _ = create_token(s, "robot", "amr-1")
        certs = []
        for _ in range(3):
            r = _post(c, "/v1/admissions", {"robot_id": "amr-1", "jobs": JOBS, "policy": {"k": 2, "delta_rev_s": 100}},
                      fleet)
            assert r.status_code == 201, r.text
            certs.append(jsonio.loads(r.content)["certificate"])
        one, two, three = certs
        # one: degraded, recovered, revoked by evidence, then more evidence that changes nothing.
        for batch in ([("1", "0")], [("2", "5")], [("3", "5")], [("4", "0"), ("5", "0")], [("6", "5")]):
            r = _post(c, f"/v1/certificates/{one['id']}/evidence",
                      {"tuples": [_leg(one, int(s), rob) for s, rob in batch]}, robot)
            assert r.status_code == 202, r.text
            _wait(c, one["id"], r.json()["ledger_head"]["seq"])
        # two: degraded by evidence, then revoked by hand; three: recertified.
        r = _post(c, f"/v1/certificates/{two['id']}/evidence", {"tuples": [_leg(two, 1, "0")]}, robot)
        _wait(c, two["id"], r.json()["ledger_head"]["seq"])
        assert _post(c, f"/v1/certificates/{two['id']}/revoke", {"comment": "dropped"}, fleet).status_code == 200
        assert _post(c, f"/v1/certificates/{three['id']}/recertify", {}, fleet).status_code == 201
        text = c.get("/v1/ledger/entries", params={"limit": 1000},
                     headers={"Authorization": f"Bearer {auditor}"}).text
        yield CA(c, auditor, leaves_from_ndjson(text), [json.loads(x) for x in text.splitlines()])


