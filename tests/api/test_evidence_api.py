"""POST/GET /v1/certificates/{id}/evidence through the real app (worker running) on a real SQLite file."""

from __future__ import annotations

import json
from decimal import Decimal
from typing import Any

import pytest
from fastapi.testclient import TestClient

from app import jsonio

pytestmark = pytest.mark.both_databases

D = Decimal


def post(client: TestClient, path: str, body: Any, headers: dict[str, str]) -> Any:
    return client.post(path, content=jsonio.dumps(body), headers={**headers, "Content-Type": "application/json"})


def admit(client: TestClient, auth: Any, robot: str = "amr-1", **extra: Any) -> dict[str, Any]:
    req = {"robot_id": robot, "jobs": [{"id": "leg-1", "release": 0, "wcet": 1, "deadline": 10},
                                       {"id": "leg-2", "release": 0, "wcet": 1, "deadline": 12}], **extra}
    r = post(client, "/v1/admissions", req, auth("fleet"))
    assert r.status_code == 201, r.text
    cert: dict[str, Any] = jsonio.loads(r.content)["certificate"]
    return cert


def tup(cert: dict[str, Any], seq: int, **kw: Any) -> dict[str, Any]:
    base = {"seq": seq, "t": D("1.5") + seq, "property_id": "leg_deadlines", "job_id": "leg-1",
            "robustness": D("2.5"), "pta_hash": cert["payload"]["pta"]["hash"],
            "config_sha256": cert["payload"]["bindings"]["config_sha256"], "diag": {}}
    base.update(kw)
    return base


def evidence(client: TestClient, cert: dict[str, Any], headers: dict[str, str]) -> list[dict[str, Any]]:
    r = client.get(f"/v1/certificates/{cert['id']}/evidence", headers=headers)
    assert r.status_code == 200, r.text
    assert r.headers["content-type"].startswith("application/x-ndjson")
    return [jsonio.loads(line) for line in r.text.splitlines()]


@pytest.fixture
def setup(client: TestClient, auth: Any) -> tuple[dict[str, Any], dict[str, str], dict[str, str]]:
    cert = admit(client, auth)
    return cert, auth("robot", "amr-1"), auth("auditor")


def test_accepted_is_202_with_the_ledger_head(client: TestClient, setup: Any) -> None:
    cert, robot, auditor = setup
    r = post(client, f"/v1/certificates/{cert['id']}/evidence", {"tuples": [tup(cert, 1), tup(cert, 2)]}, robot)
    assert r.status_code == 202, r.text
    body = r.json()
    assert body["accepted"] == 2 and body["duplicates"] == 0
    head = client.get("/v1/ledger/head", headers=auditor).json()
    assert body["ledger_head"]["seq"] <= head["seq"]
    assert len(body["ledger_head"]["hash"]) == 64


def test_retries_are_counted_not_stored(client: TestClient, setup: Any) -> None:
    cert, robot, auditor = setup
    path = f"/v1/certificates/{cert['id']}/evidence"
    first = post(client, path, {"tuples": [tup(cert, 1), tup(cert, 2)]}, robot).json()
    again = post(client, path, {"tuples": [tup(cert, 2), tup(cert, 3), tup(cert, 3)]}, robot)
    assert again.status_code == 202
    assert again.json()["accepted"] == 1 and again.json()["duplicates"] == 2
    # the same tuple written differently (2.50 vs 2.5, 3.5 vs 3.50) is the same content
    same = post(client, path, {"tuples": [tup(cert, 1, robustness=D("2.50"), t=D("2.50"))]}, robot).json()
    assert same == {"accepted": 0, "duplicates": 1, "ledger_head": same["ledger_head"]}
    assert same["ledger_head"]["seq"] >= first["ledger_head"]["seq"]
    got = evidence(client, cert, auditor)
    assert [e["seq"] for e in got] == [1, 2, 3]


def test_a_seq_reused_with_other_content_is_409_and_nothing_of_the_batch_is_stored(client: TestClient,
                                                                                     setup: Any) -> None:
    cert, robot, auditor = setup
    path = f"/v1/certificates/{cert['id']}/evidence"
    assert post(client, path, {"tuples": [tup(cert, 1)]}, robot).status_code == 202
    r = post(client, path, {"tuples": [tup(cert, 5), tup(cert, 1, robustness=D("9"))]}, robot)
    assert r.status_code == 409, r.text
    assert r.json()["error"]["code"] == "conflict" and "seq 1" in r.json()["error"]["message"]
    r = post(client, path, {"tuples": [tup(cert, 6), tup(cert, 6, robustness=D("1"))]}, robot)
    assert r.status_code == 409
    assert [e["seq"] for e in evidence(client, cert, auditor)] == [1]


def test_a_foreign_pta_hash_is_409_and_nothing_is_stored(client: TestClient, setup: Any) -> None:
    cert, robot, auditor = setup
    r = post(client, f"/v1/certificates/{cert['id']}/evidence",
             {"tuples": [tup(cert, 1), tup(cert, 2, pta_hash="sha256:" + "0" * 64)]}, robot)
    assert r.status_code == 409
    assert r.json()["error"]["field"] == "tuples[1].pta_hash"
    assert evidence(client, cert, auditor) == []


@pytest.mark.parametrize("change,field", [
    ({"property_id": "unknown_prop"}, "tuples[0].property_id"),
    ({"robustness": "2.5"}, "tuples[0].robustness"),
    ({"seq": -3}, "tuples[0].seq"),
    ({"t": None}, "tuples[0].t"),
    ({"job_id": "leg-9"}, "tuples[0].job_id"),
    ({"counters": {"failures": 0, "trials": 1}}, "tuples[0].counters"),
    ({"surprise": True}, "tuples[0].surprise"),
])
def test_malformed_or_unknown_is_422_naming_the_field(client: TestClient, setup: Any, change: dict[str, Any],
                                                      field: str) -> None:
    cert, robot, auditor = setup
    r = post(client, f"/v1/certificates/{cert['id']}/evidence", {"tuples": [{**tup(cert, 1), **change}]}, robot)
    assert r.status_code == 422, r.text
    assert r.json()["error"]["field"] == field
    assert evidence(client, cert, auditor) == []


def test_batch_size_and_body_shape(client: TestClient, setup: Any) -> None:
    cert, robot, _ = setup
    path = f"/v1/certificates/{cert['id']}/evidence"
    assert post(client, path, {"tuples": []}, robot).status_code == 422
    assert post(client, path, {"tuples": [tup(cert, i) for i in range(1001)]}, robot).status_code == 422
    assert post(client, path, [tup(cert, 1)], robot).status_code == 422
    r = client.post(path, content=b"{not json", headers={**robot, "Content-Type": "application/json"})
    assert r.status_code == 422
    r = client.post(path, content=b'{"tuples": [{"seq": 1, "t": NaN}]}',
                    headers={**robot, "Content-Type": "application/json"})
    assert r.status_code == 422
    big = post(client, path, {"tuples": [tup(cert, i) for i in range(1000)]}, robot)
    assert big.status_code == 202 and big.json()["accepted"] == 1000


def test_only_the_certificates_robot_may_post(client: TestClient, auth: Any, setup: Any) -> None:
    cert, _, _ = setup
    path = f"/v1/certificates/{cert['id']}/evidence"
    body = {"tuples": [tup(cert, 1)]}
    assert post(client, path, body, auth("robot", "amr-2")).status_code == 403
    assert post(client, path, body, auth("fleet")).status_code == 403
    assert post(client, path, body, auth("admin")).status_code == 403
    assert post(client, path, body, {}).status_code == 401
    assert post(client, path, body, {"Authorization": "Bearer vr_tk_nope.x"}).status_code == 401
    assert post(client, "/v1/certificates/cert_missing/evidence", body, auth("robot", "amr-1")).status_code == 404


def test_evidence_stream_is_the_tuples_as_posted_in_ledger_order(client: TestClient, auth: Any, setup: Any) -> None:
    cert, robot, auditor = setup
    path = f"/v1/certificates/{cert['id']}/evidence"
    t1 = tup(cert, 7, t=D("123456789012.345678"), robustness=D("-0.0000001"), diag={"cpu": D("0.42"), "n": [1, "x"]})
    t2 = tup(cert, 3, job_id="leg-2")
    assert post(client, path, {"tuples": [t1]}, robot).status_code == 202
    res = post(client, path, {"tuples": [t2]}, robot).json()
    lines = client.get(path, headers=auditor).text.splitlines()
    assert '"t":123456789012.345678' in lines[0] and '"robustness":-0.0000001' in lines[0]
    got = [jsonio.loads(line) for line in lines]
    assert [g["seq"] for g in got] == [7, 3]  # ledger order, not robot seq order
    first = {k: v for k, v in got[0].items() if k not in ("ledger_seq", "received_at")}
    assert first == {**t1, "diag": {"cpu": D("0.42"), "n": [1, "x"]}}
    assert got[1]["ledger_seq"] == res["ledger_head"]["seq"] and got[0]["ledger_seq"] < got[1]["ledger_seq"]
    assert got[0]["received_at"].endswith("Z")
    assert client.get(path, headers=auth("fleet")).status_code == 200
    assert client.get(path, headers=robot).status_code == 403
    assert client.get("/v1/certificates/cert_missing/evidence", headers=auditor).status_code == 404


def test_probabilistic_tuples_need_counters(client: TestClient, auth: Any) -> None:
    cert = admit(client, auth, robot="amr-9",
                 properties={"probabilistic": [{"id": "perception_fail", "bound": D("0.05")}]})
    robot = auth("robot", "amr-9")
    path = f"/v1/certificates/{cert['id']}/evidence"
    base = tup(cert, 1, property_id="perception_fail")
    del base["robustness"], base["job_id"]
    assert post(client, path, {"tuples": [base]}, robot).status_code == 422
    ok = post(client, path, {"tuples": [{**base, "counters": {"failures": 1, "trials": 3}}]}, robot)
    assert ok.status_code == 202, ok.text
    bad = post(client, path, {"tuples": [{**base, "seq": 2, "counters": {"failures": 4, "trials": 3}}]}, robot)
    assert bad.status_code == 422


def test_ledger_entries_let_an_auditor_recheck_the_chain(client: TestClient, setup: Any) -> None:
    import hashlib

    import rfc8785

    cert, robot, auditor = setup
    post(client, f"/v1/certificates/{cert['id']}/evidence",
         {"tuples": [tup(cert, 1, diag={"x": D("0.1"), "é": "✓"}), tup(cert, 2)]}, robot)
    r = client.get("/v1/ledger/entries", params={"from": 1, "limit": 1000}, headers=auditor)
    assert r.status_code == 200 and r.headers["content-type"].startswith("application/x-ndjson")
    prev = bytes(32)
    entries = [json.loads(line) for line in r.text.splitlines()]
    assert entries[0]["kind"] == "admission" and entries[0]["seq"] == 1
    for e in entries:
        doc = {k: e[k] for k in ("seq", "kind", "certificate_id", "body", "recorded_at")}
        h = hashlib.sha256(prev + rfc8785.dumps(doc)).digest()
        assert h.hex() == e["hash"], e["seq"]
        prev = h
    page = client.get("/v1/ledger/entries", params={"from": 2, "limit": 1}, headers=auditor).text.splitlines()
    assert len(page) == 1 and json.loads(page[0])["seq"] == 2
    assert client.get("/v1/ledger/entries", headers=robot).status_code == 403
    v = client.get("/v1/ledger/verify", headers=auditor).json()
    assert v["ok"] is True and v["first_bad_seq"] is None and v["entries"] >= len(entries)
