"""A manual revocation (or a recertification) never overtakes evidence already in the ledger: the worker's
backlog for the certificate is folded in first, so the status follows the ledger in order."""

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
from app.policy.worker import PolicyWorker

MISSION = {"robot_id": "r1", "jobs": [{"id": "leg-1", "release": 0, "wcet": 1, "deadline": 10}],
           "policy": {"k": 3}}


@pytest.fixture
def no_worker(tmp_path: Path) -> Iterator[TestClient]:
    with TestClient(create_app(Settings(data_dir=tmp_path / "data"), run_worker=False),
                    base_url="http://127.0.0.1") as c:
        yield c


def token(client: TestClient, role: str, robot_id: str | None = None) -> dict[str, str]:
    with Session(client.app.state.engine) as s:  # type: ignore[attr-defined]
        return {"Authorization": f"Bearer {create_token(s, role, robot_id)[0]}", "Content-Type": "application/json"}


def entries(client: TestClient, auditor: dict[str, str]) -> list[dict[str, Any]]:
    r = client.get("/v1/ledger/entries", params={"from": 1, "limit": 1000}, headers=auditor)
    out = [json.loads(line) for line in r.text.splitlines()]
    for e in out:
        if isinstance(e["body"], str):
            e["body"] = json.loads(e["body"])
    return out


def failing(cert: dict[str, Any], seq: int) -> dict[str, Any]:
    return {"seq": seq, "t": seq, "property_id": "leg_deadlines", "job_id": "leg-1", "robustness": 0,
            "pta_hash": cert["payload"]["pta"]["hash"]}


@pytest.mark.parametrize("action", ["revoke", "recertify"])
def test_evidence_behind_the_worker_is_applied_before_a_manual_revocation(no_worker: TestClient,
                                                                          action: str) -> None:
    c = no_worker
    fleet, auditor, robot = token(c, "fleet"), token(c, "auditor"), token(c, "robot", "r1")
    cert = c.post("/v1/admissions", content=json.dumps(MISSION), headers=fleet).json()["certificate"]
    r = c.post(f"/v1/certificates/{cert['id']}/evidence", headers=robot,
               content=json.dumps({"tuples": [failing(cert, s) for s in (1, 2, 3)]}))
    assert r.status_code == 202 and r.json()["ledger_head"]["seq"] == 4
    if action == "revoke":
        r = c.post(f"/v1/certificates/{cert['id']}/revoke", headers=fleet, content=json.dumps({"comment": "x"}))
    else:
        r = c.post(f"/v1/certificates/{cert['id']}/recertify", headers=fleet, content="{}")
    assert r.status_code in (200, 201), r.text
    status = c.get(f"/v1/certificates/{cert['id']}/status").json()
    assert (status["status"], status["reason"]) == ("revoked", "robustness")  # what seqs 2-4 require
    changes = [(e["seq"], e["kind"], e["body"].get("status"), e["body"].get("reason"), e["body"].get("cause"))
               for e in entries(c, auditor) if e["certificate_id"] == cert["id"] and e["kind"] != "evidence"]
    assert [c[1:] for c in changes[1:]] == [("status", "degraded", "robustness", {"kind": "evidence", "seq": 2}),
                                            ("revocation", "revoked", "robustness", {"kind": "evidence", "seq": 4})]
    assert 4 < changes[1][0] < changes[2][0]  # written after the evidence, in the evidence's order
    # The worker then applies nothing of it twice: no further change for this certificate.
    worker = PolicyWorker(c.app.state.engine, c.app.state.read_engine)  # type: ignore[attr-defined]
    worker.drain()
    after = [e for e in entries(c, auditor) if e["certificate_id"] == cert["id"] and e["kind"] != "evidence"]
    assert [e["seq"] for e in after] == [e[0] for e in changes]
    status = c.get(f"/v1/certificates/{cert['id']}/status").json()
    assert (status["status"], status["reason"]) == ("revoked", "robustness")
    assert status["evaluated_through"] >= 6


def test_a_revocation_after_evidence_that_does_not_revoke_is_manual_and_comes_after_it(no_worker: TestClient) -> None:
    c = no_worker
    fleet, auditor, robot = token(c, "fleet"), token(c, "auditor"), token(c, "robot", "r1")
    cert = c.post("/v1/admissions", content=json.dumps(MISSION), headers=fleet).json()["certificate"]
    c.post(f"/v1/certificates/{cert['id']}/evidence", headers=robot, content=json.dumps({"tuples": [failing(cert, 1)]}))
    c.post(f"/v1/certificates/{cert['id']}/revoke", headers=fleet, content="{}")
    kinds = [(e["kind"], e["body"].get("status"), e["body"].get("reason"))
             for e in entries(c, auditor) if e["certificate_id"] == cert["id"]]
    assert kinds[1:] == [("evidence", None, None), ("status", "degraded", "robustness"),
                         ("revocation", "revoked", "manual")]
    PolicyWorker(c.app.state.engine, c.app.state.read_engine).drain()  # type: ignore[attr-defined]
    assert len([e for e in entries(c, auditor) if e["certificate_id"] == cert["id"]]) == len(kinds)
