"""Signed status, revocation list, revoke, recertify and the signed ledger head through the real app."""

from __future__ import annotations

from datetime import datetime, timedelta
from decimal import Decimal
from typing import Any

import pytest
from fastapi.testclient import TestClient

from app import jsonio
from app.certs.verify import verify_signed_document
from app.clock import OffsetClock

pytestmark = pytest.mark.both_databases

D = Decimal
JOBS = [{"id": "leg-1", "release": 0, "wcet": 1, "deadline": 10}]


def post(client: TestClient, path: str, body: Any, headers: dict[str, str]) -> Any:
    return client.post(path, content=jsonio.dumps(body), headers={**headers, "Content-Type": "application/json"})


def admit(client: TestClient, auth: Any, robot: str = "amr-1", **extra: Any) -> dict[str, Any]:
    r = post(client, "/v1/admissions", {"robot_id": robot, "jobs": JOBS, **extra}, auth("fleet"))
    assert r.status_code == 201, r.text
    cert: dict[str, Any] = jsonio.loads(r.content)["certificate"]
    return cert


def send(client: TestClient, cert: dict[str, Any], robot: dict[str, str], tuples: list[dict[str, Any]]) -> int:
    full = [{"pta_hash": cert["payload"]["pta"]["hash"], "config_sha256": cert["payload"]["bindings"]["config_sha256"],
             **t} for t in tuples]
    r = post(client, f"/v1/certificates/{cert['id']}/evidence", {"tuples": full}, robot)
    assert r.status_code == 202, r.text
    seq: int = r.json()["ledger_head"]["seq"]
    return seq


def status_after(client: TestClient, cert_id: str, seq: int, timeout: float = 10) -> dict[str, Any]:
    """The status once the app's worker has applied the ledger up to `seq` (it signals its progress)."""
    assert client.app.state.worker.wait_for(seq, timeout)  # type: ignore[attr-defined]
    st: dict[str, Any] = client.get(f"/v1/certificates/{cert_id}/status").json()
    assert st["evaluated_through"] >= seq, st
    return st


def leg(seq: int, robustness: str) -> dict[str, Any]:
    return {"seq": seq, "t": D(seq), "property_id": "leg_deadlines", "job_id": "leg-1", "robustness": D(robustness)}


def test_status_is_signed_with_the_same_fields(client: TestClient, auth: Any) -> None:
    cert = admit(client, auth)
    r = client.get(f"/v1/certificates/{cert['id']}/status")  # no token needed
    assert r.status_code == 200
    st = r.json()
    assert set(st) == {"certificate_id", "status", "reason", "property_id", "since", "evaluated_through",
                       "produced_at", "next_update", "log", "jws"}  # log: SPEC §13
    assert (st["certificate_id"], st["status"], st["reason"], st["property_id"]) == (cert["id"], "valid", None, None)
    produced = datetime.fromisoformat(st["produced_at"])
    assert datetime.fromisoformat(st["next_update"]) - produced == timedelta(seconds=60)
    jwks = client.get("/.well-known/jwks.json").json()
    summary = verify_signed_document(st["jws"], jwks)
    assert summary["kind"] == "status"
    assert summary["payload"] == {k: v for k, v in st.items() if k != "jws"}
    assert client.get("/v1/certificates/cert_nope/status").status_code == 404


def test_degrade_recover_and_revoke_through_evidence(client: TestClient, auth: Any) -> None:
    cert = admit(client, auth, policy={"k": 2, "delta_rev_s": 100})
    robot = auth("robot", "amr-1")
    st = status_after(client, cert["id"], send(client, cert, robot, [leg(1, "0")]))
    assert (st["status"], st["reason"], st["property_id"]) == ("degraded", "robustness", "leg_deadlines")
    degraded_since = st["since"]
    st = status_after(client, cert["id"], send(client, cert, robot, [leg(2, "5")]))
    assert st["status"] == "degraded" and st["since"] == degraded_since
    st = status_after(client, cert["id"], send(client, cert, robot, [leg(3, "5")]))
    assert st["status"] == "valid" and st["reason"] is None
    st = status_after(client, cert["id"], send(client, cert, robot, [leg(4, "0"), leg(5, "0")]))
    assert (st["status"], st["reason"]) == ("revoked", "robustness")
    revs = client.get("/v1/revocations").json()
    assert [r["certificate_id"] for r in revs["revocations"]] == [cert["id"]]


def test_paper_case_c(client: TestClient, auth: Any, cases: Any) -> None:
    c = cases["C"]
    r = post(client, "/v1/admissions", c["request"], auth("fleet"))
    cert = jsonio.loads(r.content)["certificate"]
    robot = auth("robot", c["request"]["robot_id"])
    ev = c["evidence"]
    got = {}
    for i in range(1, ev["tuples"] + 1):
        seq = send(client, cert, robot, [{"seq": i, "t": D(i), "property_id": ev["property_id"],
                                          "counters": ev["counters_per_tuple"]}])
        got[str(i)] = status_after(client, cert["id"], seq)["status"]
    for k, want in ev["expect_status_after_tuple"].items():
        assert got[k] == want
    final = client.get(f"/v1/certificates/{cert['id']}/status").json()
    assert (final["status"], final["reason"]) == (ev["final_status"], ev["reason"])


def test_binding_mismatch_revokes_at_once(client: TestClient, auth: Any) -> None:
    cert = admit(client, auth, bindings={"config_sha256": "a" * 64})
    seq = send(client, cert, auth("robot", "amr-1"), [{**leg(1, "5"), "config_sha256": "b" * 64}])
    st = status_after(client, cert["id"], seq)
    assert (st["status"], st["reason"], st["property_id"]) == ("revoked", "binding_mismatch", None)


def test_manual_revoke_and_the_signed_revocation_list(client: TestClient, auth: Any) -> None:
    a, b = admit(client, auth, robot="r-a"), admit(client, auth, robot="r-b")
    fleet = auth("fleet")
    assert post(client, f"/v1/certificates/{a['id']}/revoke", {}, auth("auditor")).status_code == 403
    assert post(client, f"/v1/certificates/{a['id']}/revoke", {}, auth("robot", "r-a")).status_code == 403
    assert post(client, f"/v1/certificates/{a['id']}/revoke", {}, {}).status_code == 401
    assert post(client, "/v1/certificates/cert_nope/revoke", {}, fleet).status_code == 404
    assert post(client, f"/v1/certificates/{a['id']}/revoke", {"why": 1}, fleet).status_code == 422
    r = post(client, f"/v1/certificates/{a['id']}/revoke", {"comment": "lost at sea"}, fleet)
    assert r.status_code == 200, r.text
    assert (r.json()["status"], r.json()["reason"]) == ("revoked", "manual")
    again = client.post(f"/v1/certificates/{a['id']}/revoke", headers=fleet)  # no body at all is fine too
    assert again.status_code == 200 and again.json()["reason"] == "manual"
    post(client, f"/v1/certificates/{b['id']}/revoke", {}, fleet)
    lst = client.get("/v1/revocations").json()
    assert [(x["certificate_id"], x["reason"]) for x in lst["revocations"]] == [(a["id"], "manual"),
                                                                              (b["id"], "manual")]
    assert lst["revocations"][0]["ledger_seq"] < lst["revocations"][1]["ledger_seq"] == lst["next_since"]
    jwks = client.get("/.well-known/jwks.json").json()
    summary = verify_signed_document(lst["jws"], jwks)
    assert summary["kind"] == "revocations" and summary["revocations"] == 2
    page = client.get("/v1/revocations", params={"since": lst["revocations"][0]["ledger_seq"], "limit": 5}).json()
    assert [x["certificate_id"] for x in page["revocations"]] == [b["id"]]
    assert client.get("/v1/revocations", params={"since": lst["next_since"]}).json()["revocations"] == []
    one = client.get("/v1/revocations", params={"limit": 1}).json()
    assert len(one["revocations"]) == 1 and one["next_since"] == lst["revocations"][0]["ledger_seq"]
    listed = client.get("/v1/certificates", params={"status": "revoked"}, headers=fleet).json()["certificates"]
    assert {c["id"] for c in listed} == {a["id"], b["id"]}


def test_recertify_supersedes_and_revokes_the_old_certificate(client: TestClient, auth: Any) -> None:
    old = admit(client, auth, policy={"k": 4}, properties={"timing": [{"id": "leg_deadlines", "alpha": D("0.25")}]})
    fleet = auth("fleet")
    assert post(client, f"/v1/certificates/{old['id']}/recertify", {}, auth("auditor")).status_code == 403
    r = post(client, f"/v1/certificates/{old['id']}/recertify",
             {"jobs": [{"id": "leg-1", "release": 0, "wcet": 2, "deadline": 10}]}, fleet)
    assert r.status_code == 201, r.text
    new = jsonio.loads(r.content)["certificate"]
    assert r.headers["location"] == f"/v1/certificates/{new['id']}"
    p = new["payload"]
    assert p["supersedes"] == old["id"] and p["policy"]["k"] == 4 and p["sub"] == "amr-1"
    assert p["properties"]["timing"][0]["alpha"] == D("0.25")
    assert p["properties"]["schedulability"]["jobs"][0]["wcet"] == 2
    st = client.get(f"/v1/certificates/{old['id']}/status").json()
    assert (st["status"], st["reason"]) == ("revoked", "superseded")
    assert client.get(f"/v1/certificates/{new['id']}/status").json()["status"] == "valid"
    again = post(client, f"/v1/certificates/{old['id']}/recertify", {}, fleet)
    assert again.status_code == 409 and new["id"] in again.json()["error"]["message"]


def test_recertify_a_revoked_certificate_keeps_its_reason(client: TestClient, auth: Any) -> None:
    old = admit(client, auth)
    fleet = auth("fleet")
    post(client, f"/v1/certificates/{old['id']}/revoke", {}, fleet)
    r = client.post(f"/v1/certificates/{old['id']}/recertify", headers=fleet)  # the old job set again
    assert r.status_code == 201, r.text
    st = client.get(f"/v1/certificates/{old['id']}/status").json()
    assert (st["status"], st["reason"]) == ("revoked", "manual")


def test_recertify_rejected_leaves_the_old_certificate_alone(client: TestClient, auth: Any) -> None:
    old = admit(client, auth)
    r = post(client, f"/v1/certificates/{old['id']}/recertify",
             {"jobs": [{"id": "a", "release": 0, "wcet": 5, "deadline": 4}]}, auth("fleet"))
    assert r.status_code == 200 and r.json()["decision"] == "rejected"
    assert client.get(f"/v1/certificates/{old['id']}/status").json()["status"] == "valid"
    bad = post(client, f"/v1/certificates/{old['id']}/recertify", {"jobs": []}, auth("fleet"))
    assert bad.status_code == 422


def test_expired_is_computed_when_queried(client: TestClient, auth: Any, clock: OffsetClock) -> None:
    cert = admit(client, auth, validity_s=1)
    assert client.get(f"/v1/certificates/{cert['id']}/status").json()["status"] == "valid"
    clock.advance(1.2)
    st = client.get(f"/v1/certificates/{cert['id']}/status").json()
    assert (st["status"], st["reason"]) == ("expired", "expired")
    exp = datetime.fromisoformat(st["since"])
    assert int(exp.timestamp()) == cert["payload"]["exp"]


def test_signed_ledger_head(client: TestClient, auth: Any) -> None:
    admit(client, auth)
    auditor = auth("auditor")
    r = client.get("/v1/ledger/head", headers=auditor)
    assert r.status_code == 200
    head = r.json()
    assert head["seq"] >= 1 and len(head["hash"]) == 64
    summary = verify_signed_document(head["jws"], client.get("/.well-known/jwks.json").json())
    assert (summary["kind"], summary["seq"], summary["hash"]) == ("ledger_head", head["seq"], head["hash"])
    assert client.get("/v1/ledger/head", headers=auth("fleet")).status_code == 403
    assert client.get("/v1/ledger/head", headers=auth("admin")).status_code == 200
    assert client.get("/v1/ledger/verify", headers=auditor).json()["ok"] is True
