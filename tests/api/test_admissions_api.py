"""Admissions, repairs and certificate reads through the real app on a real SQLite file."""

from __future__ import annotations

import copy
import json
from decimal import Decimal
from typing import Any

import pytest
from fastapi.testclient import TestClient

from app import jsonio
from app.certs.verify import verify_certificate


def post(client: TestClient, path: str, body: Any, headers: dict[str, str]) -> Any:
    return client.post(path, content=json.dumps(body), headers={**headers, "Content-Type": "application/json"})


def dec(x: Any) -> Decimal:
    return Decimal(str(x))


def count_certs(client: TestClient, headers: dict[str, str]) -> int:
    return len(client.get("/v1/certificates?limit=500", headers=headers).json()["certificates"])


@pytest.mark.both_databases
def test_case_a_is_admitted_with_the_papers_numbers(client: TestClient, auth: Any, cases: Any) -> None:
    fleet = auth("fleet")
    r = post(client, "/v1/admissions", cases["A"]["request"], fleet)
    assert r.status_code == 201, r.text
    body = jsonio.loads(r.content)
    cert = body["certificate"]
    assert r.headers["location"] == f"/v1/certificates/{cert['id']}"
    sched = cert["payload"]["properties"]["schedulability"]
    assert sched["min_slack"] == Decimal("2.4")
    assert {j["id"]: j["wcet_margin"] for j in sched["jobs"]} == {"leg-1": Decimal("2.4"), "leg-2": 5, "leg-3": 3}
    assert {j["id"]: j["finish"] for j in sched["jobs"]} == {"leg-1": Decimal("3.6"), "leg-2": 6, "leg-3": 11}
    assert b'"min_slack":2.4' in r.content          # exact decimal text on the wire
    prov = cert["payload"]["provenance"]
    assert prov["cert_quality"] == "exact" and prov["wcet_method"] == "measured"
    assert cert["payload"]["properties"]["timing"][0]["min_slack"] == Decimal("2.4")
    jwks = client.get("/.well-known/jwks.json").json()
    summary = verify_certificate(cert["jws"], jwks)
    assert summary
    smt = client.get(f"/v1/certificates/{cert['id']}/smt", headers=fleet)
    assert smt.status_code == 200 and smt.headers["content-type"].startswith("text/plain")
    import hashlib
    assert hashlib.sha256(smt.content).hexdigest() == prov["smt_sha256"]


def test_exact_decimals_point_one_plus_point_two(client: TestClient, auth: Any) -> None:
    req = {"robot_id": "r1", "jobs": [{"id": "a", "release": 0, "wcet": 0.1, "deadline": 0.3},
                                      {"id": "b", "release": 0, "wcet": 0.2, "deadline": 0.3}]}
    r = post(client, "/v1/admissions", req, auth("fleet"))
    assert r.status_code == 201, r.text
    assert jsonio.loads(r.content)["certificate"]["payload"]["properties"]["schedulability"]["min_slack"] == 0


def test_case_b_is_rejected_with_core_and_verified_hints(client: TestClient, auth: Any, cases: Any) -> None:
    fleet = auth("fleet")
    r = post(client, "/v1/admissions", cases["B"]["request"], fleet)
    assert r.status_code == 200, r.text
    body = jsonio.loads(r.content)
    assert body["decision"] == "rejected"
    core = body["unsat_core"]
    assert sorted(core["jobs"]) == ["leg-1", "leg-2", "leg-3", "leg-4"]
    assert (core["t1"], core["t2"], core["demand"], core["length"], core["deficit"]) == (0, 10, Decimal("12.4"),
                                                                                        10, Decimal("2.4"))
    hints = body["repair_hints"]
    assert hints and all(h["verified"] is True for h in hints)
    assert any(h["kind"] == "extend_deadline" and h["job_id"] == "leg-4" and h["delta"] == Decimal("2.4")
               and h["resulting_min_slack"] == 0 for h in hints)
    assert any(h.get("heuristic") == "paper" for h in hints)
    assert "(check-sat)" in body["smt2"]
    assert count_certs(client, fleet) == 0


def test_repairs_endpoint(client: TestClient, auth: Any, cases: Any) -> None:
    r = post(client, "/v1/repairs", {"jobs": cases["B"]["request"]["jobs"]}, auth("fleet"))
    assert r.status_code == 200, r.text
    body = jsonio.loads(r.content)
    assert body["feasible"] is False and body["hints"]
    r = post(client, "/v1/repairs", {"jobs": cases["A"]["request"]["jobs"]}, auth("fleet"))
    assert jsonio.loads(r.content)["feasible"] is True


BAD_INPUTS = [
    (lambda r: r["jobs"][1].update(wcet=-1), "jobs[1].wcet", "leg-2"),
    (lambda r: r["jobs"][0].update(deadline=-1), "jobs[0].deadline", "leg-1"),
    (lambda r: r["jobs"][2].update(release=-0.5), "jobs[2].release", "leg-3"),
    (lambda r: r["jobs"][0].update(wcet="3.6"), "jobs[0].wcet", "leg-1"),
    (lambda r: r["jobs"][0].update(wcet=True), "jobs[0].wcet", "leg-1"),
    (lambda r: r["jobs"][0].update(wcet=1e13), "jobs[0].wcet", "leg-1"),
    (lambda r: r["jobs"][0].update(id=""), "jobs[0].id", None),
    (lambda r: r["jobs"][1].update(id="leg-1"), "jobs", None),
    (lambda r: r["jobs"][0].pop("deadline"), "jobs[0].deadline", "leg-1"),
    (lambda r: r.pop("robot_id"), "robot_id", None),
    (lambda r: r.update(jobs=[]), "jobs", None),
    (lambda r: r.update(surprise=1), "surprise", None),
    (lambda r: r["properties"]["timing"][0].update(jobs=["nope"]), "properties.timing[0].jobs[0]", None),
    (lambda r: r.update(policy={"alpha": 0}), "policy.alpha", None),
    (lambda r: r.update(policy={"k": 0}), "policy.k", None),
    (lambda r: r["bindings"].update(config_sha256="xyz"), "bindings.config_sha256", None),
]


@pytest.mark.parametrize("mutate,field,job", BAD_INPUTS)
def test_bad_input_is_422_naming_the_field_and_stores_nothing(client: TestClient, auth: Any, cases: Any,
                                                              mutate: Any, field: str, job: str | None) -> None:
    fleet = auth("fleet")
    req = copy.deepcopy(cases["A"]["request"])
    mutate(req)
    r = post(client, "/v1/admissions", req, fleet)
    assert r.status_code == 422, r.text
    err = r.json()["error"]
    assert err["code"] == "invalid_input"
    assert err["field"] == field
    assert field in err["message"] or field.split(".")[-1] in err["message"]
    if job:
        assert job in err["message"]
    assert "Traceback" not in r.text
    assert count_certs(client, fleet) == 0


def test_malformed_bodies_are_4xx(client: TestClient, auth: Any) -> None:
    fleet = auth("fleet")
    for raw, ctype, status in [
        (b"{not json", "application/json", 422),
        (b'{"robot_id": "r", "jobs": [{"id": "a", "release": NaN, "wcet": 1, "deadline": 2}]}', "application/json", 422),
        (b'{"robot_id": "r", "jobs": [{"id": "a", "release": 0, "wcet": 1e999, "deadline": 2}]}', "application/json", 422),
        (b'{"robot_id": "r", "jobs": [{"id": "a", "release": 0, "wcet": 1.23456789012345678901, "deadline": 2}]}',
         "application/json", 422),
        (b"\xff\xfe", "application/json", 422),
        (b"[" * 5000 + b"]" * 5000, "application/json", 422),
        (b"[]", "application/json", 422),
        (b"robot_id=r", "application/x-www-form-urlencoded", 415),
        (b'{"robot_id": "r"}', "text/plain", 415),
    ]:
        r = client.post("/v1/admissions", content=raw, headers={**fleet, "Content-Type": ctype})
        assert r.status_code == status, (raw[:40], r.status_code, r.text[:200])
        assert set(r.json()["error"]) >= {"code", "message"}


def test_body_over_the_limit_is_413(client: TestClient, auth: Any, settings: Any) -> None:
    big = b'{"robot_id": "r", "jobs": [' + b" " * (settings.max_body_bytes + 10) + b"]}"
    r = client.post("/v1/admissions", content=big, headers={**auth("fleet"), "Content-Type": "application/json"})
    assert r.status_code == 413
    assert r.json()["error"]["code"] == "payload_too_large"


def test_too_many_jobs(client: TestClient, auth: Any, settings: Any) -> None:
    settings.max_jobs = 2
    r = post(client, "/v1/admissions", {"robot_id": "r", "jobs": [
        {"id": str(i), "release": 0, "wcet": 0, "deadline": 1} for i in range(3)]}, auth("fleet"))
    assert r.status_code == 422 and r.json()["error"]["field"] == "jobs"


def test_auth_roles(client: TestClient, auth: Any, cases: Any) -> None:
    req = cases["A"]["request"]
    assert post(client, "/v1/admissions", req, {}).status_code == 401
    assert post(client, "/v1/admissions", req, {"Authorization": "Bearer vr_tk_nope.secret"}).status_code == 401
    assert post(client, "/v1/admissions", req, {"Authorization": "Basic abc"}).status_code == 401
    assert post(client, "/v1/admissions", req, auth("auditor")).status_code == 403
    assert post(client, "/v1/admissions", req, auth("robot", "amr-a")).status_code == 403
    r = post(client, "/v1/admissions", req, auth("admin"))
    assert r.status_code == 201
    cid = r.json()["certificate"]["id"]
    assert client.get(f"/v1/certificates/{cid}", headers=auth("robot", "amr-a")).status_code == 200
    assert client.get(f"/v1/certificates/{cid}", headers=auth("robot", "other")).status_code == 403
    assert client.get(f"/v1/certificates/{cid}/smt", headers=auth("robot", "amr-a")).status_code == 403
    assert client.get(f"/v1/certificates/{cid}", headers=auth("auditor")).status_code == 200
    assert client.get("/v1/certificates", headers=auth("robot", "amr-a")).status_code == 403
    assert client.get("/v1/certificates/nope", headers=auth("fleet")).status_code == 404


@pytest.mark.both_databases
def test_idempotency_key_returns_the_first_answer(client: TestClient, auth: Any, cases: Any) -> None:
    fleet = auth("fleet")
    h = {**fleet, "Idempotency-Key": "mission-42"}
    a = post(client, "/v1/admissions", cases["A"]["request"], h)
    b = post(client, "/v1/admissions", cases["A"]["request"], h)
    assert a.status_code == b.status_code == 201
    assert a.json()["certificate"]["id"] == b.json()["certificate"]["id"]
    assert count_certs(client, fleet) == 1
    other = copy.deepcopy(cases["A"]["request"])
    other["mission_id"] = "different"
    c = post(client, "/v1/admissions", other, h)
    assert c.status_code == 422 and c.json()["error"]["field"] == "Idempotency-Key"


@pytest.mark.both_databases
def test_list_filters_and_pagination(client: TestClient, auth: Any, cases: Any) -> None:
    fleet = auth("fleet")
    ids = []
    for i in range(5):
        req = dict(cases["A"]["request"], robot_id=f"r{i % 2}", mission_id=f"m{i}")
        ids.append(post(client, "/v1/admissions", req, fleet).json()["certificate"]["id"])
    seen: list[str] = []
    cursor = None
    while True:
        q = "/v1/certificates?limit=2" + (f"&cursor={cursor}" if cursor else "")
        page = client.get(q, headers=fleet).json()
        seen += [c["id"] for c in page["certificates"]]
        cursor = page["next_cursor"]
        if not cursor:
            break
    assert seen == ids
    r0 = client.get("/v1/certificates?robot_id=r0", headers=fleet).json()["certificates"]
    assert [c["id"] for c in r0] == [ids[0], ids[2], ids[4]]
    m3 = client.get("/v1/certificates?mission_id=m3", headers=auth("auditor")).json()["certificates"]
    assert [c["id"] for c in m3] == [ids[3]] and m3[0]["status"] == "valid"
    assert client.get("/v1/certificates?status=bogus", headers=fleet).status_code == 422
    assert client.get("/v1/certificates?limit=0", headers=fleet).status_code == 422


def test_health_metrics_openapi(client: TestClient, auth: Any, cases: Any) -> None:
    assert client.get("/healthz").json()["status"] == "ok"
    post(client, "/v1/admissions", cases["A"]["request"], auth("fleet"))
    m = client.get("/metrics")
    assert m.status_code == 200 and "veriros_http_requests_total" in m.text
    spec = client.get("/openapi.json").json()
    assert "/v1/admissions" in spec["paths"]
    assert "AdmissionRequest" in spec["components"]["schemas"]


STL = {"id": "speed_limit", "kind": "stl", "stl": "always(speed <= 1.5)",
       "signals": {"speed": "/odom:twist.twist.linear.x"}, "min_slack": 0.2}


def test_stl_property_is_carried_with_its_margin(client: TestClient, auth: Any, cases: Any) -> None:
    req = dict(cases["A"]["request"], properties={"timing": [{"id": "leg_deadlines"}, STL]})
    r = post(client, "/v1/admissions", req, auth("fleet"))
    assert r.status_code == 201, r.text
    timing = jsonio.loads(r.content)["certificate"]["payload"]["properties"]["timing"]
    assert timing[1] == {**STL, "min_slack": Decimal("0.2"), "alpha": Decimal("0.5")}


@pytest.mark.parametrize("change,field", [
    ({"stl": "always(speed <= "}, "properties.timing[0].stl"),
    ({"stl": "always(spd <= 1)"}, "properties.timing[0].stl"),
    ({"signals": {"speed": "odom twist"}}, "properties.timing[0].signals"),
    ({"min_slack": None}, "properties.timing[0].min_slack"),
])
def test_bad_stl_property_is_422(client: TestClient, auth: Any, cases: Any, change: Any, field: str) -> None:
    prop = {k: v for k, v in {**STL, **change}.items() if v is not None}
    req = dict(cases["A"]["request"], properties={"timing": [prop]})
    r = post(client, "/v1/admissions", req, auth("fleet"))
    assert r.status_code == 422, r.text
    assert r.json()["error"]["field"] == field


def test_tiny_gamma_is_refused_before_the_gate(client: TestClient, auth: Any, cases: Any) -> None:
    req = dict(cases["C"]["request"], policy={"gamma": 1e-15})
    r = post(client, "/v1/admissions", req, auth("fleet"))
    assert r.status_code == 422 and r.json()["error"]["field"] == "policy.gamma"


def test_empty_body_is_422_not_415(client: TestClient, auth: Any) -> None:
    r = client.post("/v1/admissions", headers=auth("fleet"))
    assert r.status_code == 422, r.text


def test_unknown_token_with_a_malformed_body_is_401(client: TestClient) -> None:
    for path in ("/v1/admissions", "/v1/repairs"):
        r = client.post(path, content=b"{bad", headers={"Authorization": "Bearer nope",
                                                         "Content-Type": "application/json"})
        assert r.status_code == 401, r.text


def test_huge_policy_periods_are_422_not_500(client: TestClient, auth: Any, cases: Any) -> None:
    for pol, field in (({"stale_after_s": 999999999999}, "policy.stale_after_s"),
                       ({"delta_rev_s": 999999999999}, "policy.delta_rev_s")):
        r = post(client, "/v1/admissions", dict(cases["A"]["request"], policy=pol), auth("fleet"))
        assert r.status_code == 422 and r.json()["error"]["field"] == field, r.text


@pytest.mark.both_databases
def test_recertify_merges_a_policy_override_over_the_old_policy(client: TestClient, auth: Any, cases: Any) -> None:
    fleet = auth("fleet")
    req = dict(cases["A"]["request"], policy={"alpha": 0.8, "k": 7})
    old = post(client, "/v1/admissions", req, fleet).json()["certificate"]["id"]
    r = post(client, f"/v1/certificates/{old}/recertify", {"policy": {"delta_rev_s": 9}}, fleet)
    assert r.status_code == 201, r.text
    new = jsonio.loads(r.content)["certificate"]["payload"]
    assert new["supersedes"] == old
    assert (new["policy"]["alpha"], new["policy"]["k"], new["policy"]["delta_rev_s"]) == (Decimal("0.8"), 7, 9)
    st = client.get(f"/v1/certificates/{old}/status").json()
    assert st["status"] == "revoked" and st["reason"] == "superseded"
