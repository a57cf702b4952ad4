"""`actor` on every request-caused ledger entry (null on the worker's), and the recertify PTA rule (SPEC §14)."""

from __future__ import annotations

from typing import Any

import pytest
from fastapi.testclient import TestClient

from app import jsonio

pytestmark = pytest.mark.both_databases

JOBS = [{"id": "leg-1", "release": 0, "wcet": 1, "deadline": 10}, {"id": "leg-2", "release": 0, "wcet": 1,
                                                                     "deadline": 12}]
PTA = {"format": "custom-pta", "locations": ["leg-1", "leg-2"], "note": "from the extractor"}


def post(client: TestClient, path: str, body: Any, headers: dict[str, str]) -> Any:
    return client.post(path, content=jsonio.dumps(body), headers={**headers, "Content-Type": "application/json"})


def entries(client: TestClient, auditor: dict[str, str]) -> list[dict[str, Any]]:
    r = client.get("/v1/ledger/entries", params={"from": 1, "limit": 1000}, headers=auditor)
    return [jsonio.loads(line) for line in r.text.splitlines()]


def who(headers: dict[str, str], role: str, robot_id: str | None = None) -> dict[str, Any]:
    token = headers["Authorization"].removeprefix("Bearer ")
    return {"token_id": token.split(".")[0].removeprefix("vr_"), "role": role, "robot_id": robot_id}


def test_every_request_caused_entry_names_its_actor_and_the_workers_name_none(client: TestClient, auth: Any) -> None:
    fleet, robot, robot2, auditor = auth("fleet"), auth("robot", "amr-1"), auth("robot", "amr-1"), auth("auditor")
    policy = {"k": 1, "delta_rev_s": 1000}
    a = jsonio.loads(post(client, "/v1/admissions", {"robot_id": "amr-1", "jobs": JOBS, "policy": policy},
                          fleet).content)["certificate"]
    b = jsonio.loads(post(client, "/v1/admissions", {"robot_id": "amr-1", "jobs": JOBS}, fleet).content)["certificate"]
    tup = {"seq": 1, "t": 1, "property_id": "leg_deadlines", "job_id": "leg-1", "robustness": -1,
           "pta_hash": a["payload"]["pta"]["hash"]}
    assert post(client, f"/v1/certificates/{a['id']}/evidence", {"tuples": [tup]}, robot).status_code == 202
    again = post(client, f"/v1/certificates/{a['id']}/evidence", {"tuples": [tup]}, robot2)  # another token
    assert again.status_code == 202 and again.json()["duplicates"] == 1, again.text
    client.app.state.worker.drain()  # type: ignore[attr-defined]
    assert post(client, f"/v1/certificates/{b['id']}/revoke", {"comment": "x"}, fleet).status_code == 200
    c = post(client, f"/v1/certificates/{b['id']}/recertify", {}, fleet)  # b is revoked already: kept as is
    assert c.status_code == 201, c.text
    c_id = jsonio.loads(c.content)["certificate"]["id"]
    assert post(client, f"/v1/certificates/{c_id}/recertify", {}, fleet).status_code == 201  # c is superseded

    got = [(e["kind"], e["body"].get("actor", "MISSING")) for e in entries(client, auditor)]
    f, r = who(fleet, "fleet"), who(robot, "robot", "amr-1")
    assert got[:3] == [("admission", f), ("admission", f), ("evidence", r)]
    worker = [x for x in got[3:] if x[0] in ("status", "revocation") and x[1] is None]
    assert worker, got  # the worker's own transition (k=1: one late leg) carries actor null
    assert got[-4:] == [("revocation", f), ("admission", f), ("admission", f), ("revocation", f)]
    assert all(actor != "MISSING" for _, actor in got)

    evidence = client.get(f"/v1/certificates/{a['id']}/evidence", headers=auditor).text
    assert "actor" not in evidence  # the tuple as posted; the poster is in the ledger entry


def test_recertify_needs_the_pta_again_when_the_old_one_was_supplied(client: TestClient, auth: Any) -> None:
    fleet = auth("fleet")
    own = jsonio.loads(post(client, "/v1/admissions", {"robot_id": "r", "jobs": JOBS, "pta": PTA},
                            fleet).content)["certificate"]
    derived = jsonio.loads(post(client, "/v1/admissions", {"robot_id": "r", "jobs": JOBS}, fleet).content)["certificate"]
    assert own["payload"]["pta"]["hash"] != derived["payload"]["pta"]["hash"]

    for body in (None, {}, {"validity_s": 3600}):
        r = client.post(f"/v1/certificates/{own['id']}/recertify", headers=fleet,
                        **({} if body is None else {"json": body}))
        assert r.status_code == 422 and r.json()["error"]["field"] == "pta", r.text
    again = post(client, f"/v1/certificates/{own['id']}/recertify", {"pta": PTA}, fleet)
    assert again.status_code == 201, again.text
    new = jsonio.loads(again.content)["certificate"]
    assert new["payload"]["pta"]["hash"] == own["payload"]["pta"]["hash"]
    said = post(client, f"/v1/certificates/{new['id']}/recertify", {"pta": "derived"}, fleet)
    assert said.status_code == 201, said.text
    assert jsonio.loads(said.content)["certificate"]["payload"]["pta"]["hash"] == derived["payload"]["pta"]["hash"]
    # A certificate whose PTA was derived recertifies with an empty body, as before.
    plain = client.post(f"/v1/certificates/{derived['id']}/recertify", headers=fleet)
    assert plain.status_code == 201, plain.text
    assert post(client, f"/v1/certificates/{own['id']}/recertify", {"pta": "derive"}, fleet).status_code == 422
