"""Every operation once against a real `veriros serve`: one JSON access-log line each (route template,
status, token id, certificate id; never a secret or a body), and who did what in the audit log."""

from __future__ import annotations

import json
import sqlite3
import time
from collections.abc import Iterator
from contextlib import closing
from pathlib import Path
from typing import Any

import pytest

from app import audit
from tests.e2e.conftest import Server
from tests.support import CASES


@pytest.fixture
def server(tmp_path: Path) -> Iterator[Server]:
    """A fresh server per test: these tests count certificates, ledger entries and log lines from zero."""
    srv = Server(tmp_path / "ca").start()
    try:
        wait_for_worker_lease(srv)
        yield srv
    finally:
        srv.stop()


def wait_for_worker_lease(srv: Server) -> None:
    """Until the server's worker child holds its lease, so /readyz is ready: `veriros serve` answers before
    the child has started. Read from the database, since a probe over HTTP would be an access line itself."""
    deadline = time.monotonic() + 60
    while True:
        with closing(sqlite3.connect(f"file:{srv.data_dir / 'veriros.db'}?mode=ro", uri=True)) as c:
            holder, until = c.execute("SELECT holder, lease_until FROM policy_worker WHERE id = 1").fetchone()
        if holder is not None and until >= time.time():
            return
        assert time.monotonic() < deadline, "the worker did not take its lease"
        time.sleep(0.05)


def token_id(token: str) -> str:
    return token.split(".")[0].removeprefix("vr_")


def access_lines(srv: Server) -> list[dict[str, Any]]:
    out = []
    for line in srv.log_path.read_text().splitlines():
        if line.startswith("{"):
            rec = json.loads(line)  # the whole line is JSON, nothing around it
            if "route" in rec:
                out.append(rec)
    return out


def test_every_operation_once_leaves_one_access_line_and_an_audit_trail(server: Server, tmp_path: Path) -> None:
    # Made the operator's way (`veriros token create`), so each is an audit event too.
    admin, fleet, auditor = server.cli_token("admin"), server.cli_token("fleet"), server.cli_token("auditor")
    robot = server.cli_token("robot", "amr-a")
    secrets = [t.split(".")[1] for t in (admin, fleet, auditor, robot)]
    done: list[tuple[str, str, int, str | None, str | None]] = []  # method, route, status, token id, cert id

    def call(token: str | None, method: str, path: str, route: str, status: int, cert: str | None = None,
             **kw: Any) -> Any:
        with server.client(token) as c:
            r = c.request(method, path, **kw)
        assert r.status_code == status, (method, path, r.text)
        done.append((method, route, status, token_id(token) if token else None, cert))
        return r

    a = call(fleet, "POST", "/v1/admissions", "/v1/admissions", 201, json=CASES["A"]["request"]).json()
    cid = a["certificate"]["id"]
    call(fleet, "POST", "/v1/admissions", "/v1/admissions", 200, json=CASES["B"]["request"])
    call(fleet, "POST", "/v1/repairs", "/v1/repairs", 200, json=CASES["B"]["request"])
    call(auditor, "GET", "/v1/certificates", "/v1/certificates", 200)
    call(auditor, "GET", f"/v1/certificates/{cid}", "/v1/certificates/{cert_id}", 200, cid)
    call(auditor, "GET", f"/v1/certificates/{cid}/smt", "/v1/certificates/{cert_id}/smt", 200, cid)
    call(None, "GET", f"/v1/certificates/{cid}/status", "/v1/certificates/{cert_id}/status", 200, cid)
    job = a["certificate"]["payload"]["properties"]["schedulability"]["jobs"][0]["id"]
    tup = {"seq": 1, "t": 1, "property_id": "leg_deadlines", "job_id": job, "robustness": 1000,
           "pta_hash": a["certificate"]["payload"]["pta"]["hash"],
           "config_sha256": a["certificate"]["payload"]["bindings"]["config_sha256"]}
    call(robot, "POST", f"/v1/certificates/{cid}/evidence", "/v1/certificates/{cert_id}/evidence", 202, cid,
         json={"tuples": [tup]})
    call(auditor, "GET", f"/v1/certificates/{cid}/evidence", "/v1/certificates/{cert_id}/evidence", 200, cid)
    new = call(fleet, "POST", f"/v1/certificates/{cid}/recertify", "/v1/certificates/{cert_id}/recertify", 201,
               cid).json()["certificate"]["id"]
    call(fleet, "POST", f"/v1/certificates/{new}/revoke", "/v1/certificates/{cert_id}/revoke", 200, new,
         json={"comment": "end of shift"})
    call(None, "GET", "/v1/revocations", "/v1/revocations", 200)
    for p in ("head", "verify", "entries"):
        call(auditor, "GET", f"/v1/ledger/{p}", f"/v1/ledger/{p}", 200)
    made = call(admin, "POST", "/v1/tokens", "/v1/tokens", 201, json={"role": "auditor"}).json()
    secrets.append(made["token"].split(".")[1])
    call(admin, "GET", "/v1/tokens", "/v1/tokens", 200)
    call(admin, "DELETE", f"/v1/tokens/{made['id']}", "/v1/tokens/{token_id}", 200)
    for p in ("/.well-known/jwks.json", "/healthz", "/readyz", "/metrics", "/docs", "/openapi.json"):
        call(None, "GET", p, p, 200)
    call(None, "GET", "/no/such/path", "unmatched", 404)
    call(fleet, "GET", "/v1/certificates?robot=amr-a", "/v1/certificates", 422)

    listed = call(auditor, "GET", "/v1/ledger/entries", "/v1/ledger/entries", 200, params={"from": 1})
    ledger = [json.loads(x) for x in listed.text.splitlines()]
    server.stop()  # flush: every line is written before the process exits
    lines = access_lines(server)
    ours = [ln for ln in lines if ln["route"] != "/healthz" or ln["token_id"] is not None]
    # The server's own start-up probes hit /healthz anonymously; drop exactly those before comparing.
    probes = len(lines) - len(ours)
    got = [(ln["method"], ln["route"], ln["status"], ln["token_id"], ln["certificate_id"]) for ln in ours]
    expected = [d for d in done if not (d[1] == "/healthz" and d[3] is None)]
    assert got == expected
    assert probes >= 1 and all(set(ln) == {"time", "method", "route", "status", "duration_ms", "token_id",
                                           "role", "certificate_id"} for ln in lines)
    log_text = server.log_path.read_text()
    for s in secrets:
        assert s not in log_text
    assert "end of shift" not in log_text and "amr-a" not in "".join(json.dumps(ln) for ln in lines)

    def actor(token: str, role: str, robot_id: str | None = None) -> dict[str, Any]:
        return {"token_id": token_id(token), "role": role, "robot_id": robot_id}

    # The policy worker may add its own status entries meanwhile; those say actor null.
    assert all(e["kind"] in ("status", "revocation") for e in ledger if e["body"]["actor"] is None)
    assert [(e["kind"], e["certificate_id"], e["body"]["actor"]) for e in ledger if e["body"]["actor"]] == [
        ("admission", cid, actor(fleet, "fleet")),
        ("evidence", cid, actor(robot, "robot", "amr-a")),
        ("admission", new, actor(fleet, "fleet")),
        ("revocation", cid, actor(fleet, "fleet")),    # superseded by the recertification
        ("revocation", new, actor(fleet, "fleet")),    # the manual revocation
    ]

    events = audit.read(server.data_dir)
    assert [(e["event"], e["by"]) for e in events if e["token_id"] == made["id"]] == [
        ("token.created", token_id(admin)), ("token.revoked", token_id(admin))]
    assert [e["event"] for e in events].count("token.created") == 5
    assert all(s not in json.dumps(events) for s in secrets)
