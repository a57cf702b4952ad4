"""Many robots posting at once to two `veriros serve` processes that share one database (one runs the
worker): no lost or duplicated tuple, one unbroken chain, every status evaluated."""

from __future__ import annotations

import json
import random
import sqlite3
import threading
import time
from pathlib import Path
from typing import Any

import pytest

from app import jsonio
from tests.e2e.conftest import Server

ROBOTS = 12
BATCHES = 15
BATCH = 20


@pytest.mark.slow
def test_many_robots_two_processes_one_chain(tmp_path: Path) -> None:
    a = Server(tmp_path / "ca").start()
    b = Server(tmp_path / "ca").start("--no-worker")  # same data directory, same SQLite file
    try:
        fleet = a.client(a.token("fleet"))
        certs = []
        for i in range(ROBOTS):
            req = {"robot_id": f"r{i}", "jobs": [{"id": "leg-1", "release": 0, "wcet": 1, "deadline": 10}],
                   "policy": {"k": 2, "delta_rev_s": 10**6}}
            r = fleet.post("/v1/admissions", content=jsonio.dumps(req), headers={"Content-Type": "application/json"})
            assert r.status_code == 201, r.text
            certs.append(jsonio.loads(r.content)["certificate"])
        tokens = [a.token("robot", f"r{i}") for i in range(ROBOTS)]
        totals = {"accepted": 0, "duplicates": 0}
        lock = threading.Lock()
        errors: list[str] = []
        start = threading.Barrier(ROBOTS)

        def robot(i: int) -> None:
            rng = random.Random(i)
            pta = certs[i]["payload"]["pta"]["hash"]
            clients = [srv.client(tokens[i]) for srv in (a, b)]
            start.wait()
            try:
                for n in range(BATCHES):
                    tuples = [{"seq": n * BATCH + j, "t": n + j / 100, "property_id": "leg_deadlines",
                               "job_id": "leg-1", "robustness": 0 if (n + j) % 5 == 0 else 6, "pta_hash": pta}
                              for j in range(BATCH)]
                    sends = 2 if rng.random() < 0.3 else 1  # a retried request, maybe to the other process
                    for _ in range(sends):
                        r = rng.choice(clients).post(f"/v1/certificates/{certs[i]['id']}/evidence",
                                                     content=json.dumps({"tuples": tuples}).encode(),
                                                     headers={"Content-Type": "application/json"})
                        if r.status_code != 202:
                            errors.append(r.text)
                            return
                        with lock:
                            totals["accepted"] += r.json()["accepted"]
                            totals["duplicates"] += r.json()["duplicates"]
            finally:
                for c in clients:
                    c.close()

        threads = [threading.Thread(target=robot, args=(i,)) for i in range(ROBOTS)]
        for t in threads:
            t.start()
        for t in threads:
            t.join()
        assert not errors, errors[:3]
        assert totals["accepted"] == ROBOTS * BATCHES * BATCH
        assert totals["duplicates"] > 0

        auditor = b.client(a.token("auditor"))
        v = auditor.get("/v1/ledger/verify").json()
        assert v["ok"] is True and v["first_bad_seq"] is None
        entries = [json.loads(line) for line in
                   auditor.get("/v1/ledger/entries", params={"limit": 100000}).text.splitlines()]
        assert [e["seq"] for e in entries] == list(range(1, len(entries) + 1))
        stored: dict[str, list[int]] = {}
        for e in entries:
            if e["kind"] == "evidence":
                stored.setdefault(e["certificate_id"], []).append(e["body"]["seq"])
        for c in certs:
            assert sorted(stored[c["id"]]) == list(range(BATCHES * BATCH)), "lost or duplicated tuples"
            lines = auditor.get(f"/v1/certificates/{c['id']}/evidence").text.splitlines()
            assert len(lines) == BATCHES * BATCH
        head = auditor.get("/v1/ledger/head").json()["seq"]
        deadline = time.monotonic() + 30
        with b.client() as anyone:  # the status is served by the process without a worker, too
            for c in certs:
                while True:
                    st = anyone.get(f"/v1/certificates/{c['id']}/status").json()
                    if st["evaluated_through"] >= head:
                        break
                    assert time.monotonic() < deadline, st
                    time.sleep(0.05)
                assert st["status"] in ("valid", "degraded")
        auditor.close()
        fleet.close()
    finally:
        b.stop()
        a.stop()
    out = a.cli("ledger", "verify", "--data-dir", str(a.data_dir))
    assert out.returncode == 0 and json.loads(out.stdout)["ok"] is True


def test_a_standalone_worker_serves_an_api_process_without_one(tmp_path: Path) -> None:
    import signal
    import subprocess
    import sys

    srv = Server(tmp_path / "ca").start("--no-worker")
    veriros = str(Path(sys.executable).with_name("veriros"))

    def worker() -> subprocess.Popen[bytes]:
        return subprocess.Popen([veriros, "worker", "--data-dir", str(srv.data_dir)], stdout=subprocess.DEVNULL,
                                stderr=subprocess.DEVNULL)

    def evaluated(cert_id: str, seq: int, client: Any) -> dict[str, Any]:
        deadline = time.monotonic() + 20
        while True:
            st: dict[str, Any] = client.get(f"/v1/certificates/{cert_id}/status").json()
            if st["evaluated_through"] >= seq:
                return st
            assert time.monotonic() < deadline, st
            time.sleep(0.05)

    try:
        fleet = srv.client(srv.token("fleet"))
        req = {"robot_id": "r1", "jobs": [{"id": "leg-1", "release": 0, "wcet": 1, "deadline": 10}],
               "policy": {"k": 2}}
        cert = jsonio.loads(fleet.post("/v1/admissions", content=jsonio.dumps(req),
                                       headers={"Content-Type": "application/json"}).content)["certificate"]
        robot = srv.client(srv.token("robot", "r1"))
        pta = cert["payload"]["pta"]["hash"]

        def send(seq: int, rob: int) -> int:
            t = {"seq": seq, "t": seq, "property_id": "leg_deadlines", "job_id": "leg-1", "robustness": rob,
                 "pta_hash": pta}
            r = robot.post(f"/v1/certificates/{cert['id']}/evidence", content=json.dumps({"tuples": [t]}),
                           headers={"Content-Type": "application/json"})
            assert r.status_code == 202
            head: int = r.json()["ledger_head"]["seq"]
            return head

        anyone = srv.client()
        head = send(1, 0)
        assert anyone.get(f"/v1/certificates/{cert['id']}/status").json()["evaluated_through"] < head  # no worker
        with sqlite3.connect(srv.data_dir / "veriros.db") as raw:   # ... and none ever took the lease
            assert raw.execute("SELECT cursor, holder FROM policy_worker").fetchone() == (0, None)
        w1 = worker()
        assert evaluated(cert["id"], head, anyone)["status"] == "degraded"
        second = worker()  # waits: the first holds the lease
        w1.send_signal(signal.SIGTERM)  # a clean stop releases the lease at once
        assert w1.wait(timeout=30) == 0
        head = send(2, 0)
        st = evaluated(cert["id"], head, anyone)
        assert (st["status"], st["reason"]) == ("revoked", "robustness")
        second.send_signal(signal.SIGTERM)
        assert second.wait(timeout=30) == 0
        for c in (fleet, robot, anyone):
            c.close()
    finally:
        srv.stop()
