"""A `veriros worker` killed with SIGKILL holds a 10 s lease; its replacement on the same host takes over at
once (the holder is a dead process), so evidence is evaluated promptly instead of after a lease period."""

from __future__ import annotations

import json
import signal
import subprocess
import time
from pathlib import Path
from typing import Any

from tests.e2e.conftest import VERIROS, Server


def test_a_killed_worker_is_replaced_without_waiting_out_its_lease(tmp_path: Path) -> None:
    srv = Server(tmp_path / "ca").start("--no-worker")
    procs: list[subprocess.Popen[bytes]] = []

    def worker(name: str) -> subprocess.Popen[bytes]:
        with open(tmp_path / f"{name}.log", "wb") as log:
            p = subprocess.Popen([VERIROS, "worker", "--data-dir", str(srv.data_dir)], stdout=log,
                                 stderr=subprocess.STDOUT)
        procs.append(p)
        return p

    try:
        with srv.client(srv.token("fleet")) as fleet, srv.client(srv.token("robot", "r1")) as robot, \
                srv.client() as anyone:
            req = {"robot_id": "r1", "jobs": [{"id": "leg-1", "release": 0, "wcet": 1, "deadline": 10}]}
            cert = fleet.post("/v1/admissions", content=json.dumps(req),
                              headers={"Content-Type": "application/json"}).json()["certificate"]

            def send(seq: int) -> int:
                t = {"seq": seq, "t": seq, "property_id": "leg_deadlines", "job_id": "leg-1", "robustness": 0,
                     "pta_hash": cert["payload"]["pta"]["hash"]}
                r = robot.post(f"/v1/certificates/{cert['id']}/evidence", content=json.dumps({"tuples": [t]}),
                               headers={"Content-Type": "application/json"})
                assert r.status_code == 202, r.text
                head: int = r.json()["ledger_head"]["seq"]
                return head

            def evaluated_after(seq: int) -> tuple[float, dict[str, Any]]:
                started = time.monotonic()
                while True:
                    st: dict[str, Any] = anyone.get(f"/v1/certificates/{cert['id']}/status").json()
                    if st["evaluated_through"] >= seq:
                        return time.monotonic() - started, st
                    assert time.monotonic() - started < 30, st
                    time.sleep(0.05)

            first = worker("first")
            evaluated_after(send(1))  # the first worker holds the lease now
            first.send_signal(signal.SIGKILL)
            first.wait(30)
            head = send(2)
            worker("replacement")  # the old lease still has 6.7-10 s to run (renewed every 3.3 s)
            _, st = evaluated_after(head)
            assert st["status"] == "degraded"
            # How it took over, not how long it took (its start-up alone can outlast the lease on a loaded
            # machine): a holder judged dead is replaced at once; otherwise it waits a whole lease period.
            log = (tmp_path / "replacement.log").read_text()
            assert "is a dead process on this host; taking over" in log, log
            assert "has not renewed" not in log, log
    finally:
        for p in procs:
            if p.poll() is None:
                p.send_signal(signal.SIGTERM)
                p.wait(30)
        srv.stop()
