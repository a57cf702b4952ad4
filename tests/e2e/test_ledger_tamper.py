"""Tampering with a real service's ledger: the database refuses UPDATE and DELETE; a row edited after
dropping the triggers is named by `veriros ledger verify` (non-zero exit) and by GET /v1/ledger/verify."""

from __future__ import annotations

import json
import sqlite3
from pathlib import Path

import pytest

from app import jsonio
from tests.e2e.conftest import Server


def test_tampering_is_refused_or_found(server: Server) -> None:
    fleet = server.client(server.token("fleet"))
    req = {"robot_id": "r1", "jobs": [{"id": "leg-1", "release": 0, "wcet": 1, "deadline": 10}]}
    cert = jsonio.loads(fleet.post("/v1/admissions", content=jsonio.dumps(req),
                                   headers={"Content-Type": "application/json"}).content)["certificate"]
    robot = server.client(server.token("robot", "r1"))
    tuples = [{"seq": i, "t": i, "property_id": "leg_deadlines", "job_id": "leg-1", "robustness": 5,
               "pta_hash": cert["payload"]["pta"]["hash"]} for i in range(10)]
    r = robot.post(f"/v1/certificates/{cert['id']}/evidence", content=json.dumps({"tuples": tuples}),
                   headers={"Content-Type": "application/json"})
    assert r.status_code == 202
    target = r.json()["ledger_head"]["seq"] - 4
    db = Path(server.data_dir) / "veriros.db"

    raw = sqlite3.connect(db, timeout=30, isolation_level=None)  # autocommit: a refused statement holds no lock
    with pytest.raises(sqlite3.DatabaseError, match="append-only"):
        raw.execute("UPDATE ledger_entries SET body = replace(body, '\"5\"', '\"9\"') WHERE seq = ?", (target,))
    with pytest.raises(sqlite3.DatabaseError, match="append-only"):
        raw.execute("DELETE FROM ledger_entries WHERE seq = ?", (target,))
    ok = server.cli("ledger", "verify", "--data-dir", str(server.data_dir))
    assert ok.returncode == 0, ok.stderr

    raw.execute("DROP TRIGGER ledger_entries_no_update")
    raw.execute("UPDATE ledger_entries SET body = replace(body, '\"5\"', '\"9\"') WHERE seq = ?", (target,))
    raw.close()
    bad = server.cli("ledger", "verify", "--data-dir", str(server.data_dir))
    assert bad.returncode != 0
    assert json.loads(bad.stdout) == {"ok": False, "entries": json.loads(bad.stdout)["entries"],
                                      "first_bad_seq": target}
    assert f"seq {target}" in bad.stderr
    auditor = server.client(server.token("auditor"))
    v = auditor.get("/v1/ledger/verify").json()
    assert v["ok"] is False and v["first_bad_seq"] == target
    for c in (fleet, robot, auditor):
        c.close()
