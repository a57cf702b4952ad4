"""SIGKILL a real `veriros serve` while robots post evidence: every tuple answered 202 survives, the chain
verifies, retries are absorbed, and the statuses (and their ledger entries) are exactly those of one
uninterrupted pass of the policy over the ledger."""

from __future__ import annotations

import json
import threading
import time
from decimal import Decimal
from pathlib import Path
from typing import Any

import httpx
import pytest

from app import jsonio
from app.policy import rules
from tests.e2e.conftest import Server

D = Decimal
BATCH = 40


def admit(fleet: httpx.Client, robot: str, **extra: Any) -> dict[str, Any]:
    req = {"robot_id": robot, "jobs": [{"id": "leg-1", "release": 0, "wcet": 1, "deadline": 10}],
           "bindings": {"config_sha256": "c" * 64}, **extra}
    r = fleet.post("/v1/admissions", content=jsonio.dumps(req), headers={"Content-Type": "application/json"})
    assert r.status_code == 201, r.text
    cert: dict[str, Any] = jsonio.loads(r.content)["certificate"]
    return cert


def batch(cert: dict[str, Any], b: int) -> bytes:
    pta = cert["payload"]["pta"]["hash"]
    tuples = []
    for j in range(BATCH):
        seq = b * BATCH + j
        t: dict[str, Any] = {"seq": seq, "t": seq / 10, "pta_hash": pta, "config_sha256": "c" * 64}
        if cert["payload"]["properties"]["probabilistic"]:
            t.update(property_id="perception_fail", counters={"failures": 1 if seq % 9 == 0 else 0, "trials": 4})
        else:  # fails in short runs: degraded, valid again, and now and then k in a row
            t.update(property_id="leg_deadlines", job_id="leg-1", robustness=0 if seq % 11 in (0, 1) else 5)
        tuples.append(t)
    return json.dumps({"tuples": tuples}).encode()


def expected_transitions(cert: dict[str, Any], evidence: list[dict[str, Any]]) -> tuple[str, list[tuple[Any, ...]]]:
    """Fold the policy over the certificate's evidence in ledger order, independently of the server."""
    policy = rules.CertificatePolicy.from_payload(cert["payload"])
    state = rules.initial_state()
    out = []
    for e in evidence:
        c = e.get("counters") or {}
        obs = rules.Observation(e["ledger_seq"], e["property_id"], D(str(e["t"])),
                                robustness=None if "robustness" not in e else D(str(e["robustness"])),
                                failures=c.get("failures", 0), trials=c.get("trials", 0),
                                config_sha256=e.get("config_sha256"))
        state, tr = rules.observe(policy, state, obs)
        if tr is not None:
            out.append((obs.ledger_seq, tr.status, tr.reason, tr.property_id))
    return state.status, out


@pytest.mark.slow
def test_sigkill_during_ingestion(tmp_path: Path) -> None:
    srv = Server(tmp_path / "ca").start()
    fleet = srv.client(srv.token("fleet"))
    certs = [admit(fleet, f"r{i}", policy={"k": 3, "delta_rev_s": 10**6}) for i in range(3)]
    certs.append(admit(fleet, "r3", properties={"probabilistic": [{"id": "perception_fail", "bound": 0.2}]}))
    tokens = [srv.token("robot", f"r{i}") for i in range(4)]
    n_batches = 400
    acked: list[set[int]] = [set() for _ in certs]
    stop = threading.Event()

    def robot(i: int) -> None:
        with srv.client(tokens[i]) as cl:
            for b in range(n_batches):
                if stop.is_set():
                    return
                try:
                    r = cl.post(f"/v1/certificates/{certs[i]['id']}/evidence", content=batch(certs[i], b),
                                headers={"Content-Type": "application/json"})
                except httpx.HTTPError:
                    return  # the server died under us: this batch was not acknowledged
                assert r.status_code == 202, r.text
                acked[i].update(range(b * BATCH, (b + 1) * BATCH))
                if sum(map(len, acked)) >= 4000:
                    enough.set()

    enough = threading.Event()
    threads = [threading.Thread(target=robot, args=(i,)) for i in range(4)]
    for t in threads:
        t.start()
    enough.wait(timeout=20)   # the robots signal once 4000 tuples are acknowledged
    srv.kill()  # SIGKILL: no shutdown, no flush, the worker dies mid-pass too
    stop.set()
    for t in threads:
        t.join(timeout=60)
    assert sum(map(len, acked)) >= 4000, "the robots should have had tuples acknowledged before the kill"
    fleet.close()

    verify = srv.cli("ledger", "verify", "--data-dir", str(srv.data_dir))
    assert verify.returncode == 0, verify.stdout + verify.stderr
    srv.start()
    auditor = srv.client(srv.token("auditor"))
    for i, cert in enumerate(certs):
        lines = auditor.get(f"/v1/certificates/{cert['id']}/evidence").text.splitlines()
        seqs = [json.loads(line)["seq"] for line in lines]
        assert len(seqs) == len(set(seqs)), "a tuple was stored twice"
        assert acked[i] <= set(seqs), f"lost {len(acked[i] - set(seqs))} acknowledged tuples"

    # The robots' bridges resend everything they are unsure of: duplicates are absorbed, nothing is lost.
    for i, cert in enumerate(certs):
        with srv.client(tokens[i]) as cl:
            last = max(acked[i]) // BATCH + 3
            for b in range(min(n_batches, last)):
                r = cl.post(f"/v1/certificates/{cert['id']}/evidence", content=batch(cert, b),
                            headers={"Content-Type": "application/json"})
                assert r.status_code == 202, r.text
    head = auditor.get("/v1/ledger/head").json()["seq"]
    anyone = srv.client()
    deadline = time.monotonic() + 30
    while anyone.get(f"/v1/certificates/{certs[0]['id']}/status").json()["evaluated_through"] < head:
        assert time.monotonic() < deadline, "the restarted worker did not catch up"
        time.sleep(0.05)

    entries = [json.loads(line) for line in
               auditor.get("/v1/ledger/entries", params={"from": 1, "limit": 100000}).text.splitlines()]
    for i, cert in enumerate(certs):
        evidence = [jsonio.loads(line) for line in
                    auditor.get(f"/v1/certificates/{cert['id']}/evidence").text.splitlines()]
        assert sorted(e["seq"] for e in evidence) == list(range(min(n_batches, max(acked[i]) // BATCH + 3) * BATCH))
        final, want = expected_transitions(cert, evidence)
        got = [(e["body"]["cause"]["seq"], e["body"]["status"], e["body"]["reason"], e["body"]["property_id"])
               for e in entries if e["kind"] in ("status", "revocation") and e["certificate_id"] == cert["id"]]
        assert got == want, "status changes must be applied exactly once, in ledger order"
        assert anyone.get(f"/v1/certificates/{cert['id']}/status").json()["status"] == final
    assert auditor.get("/v1/ledger/verify").json()["ok"] is True
    auditor.close()
    anyone.close()
    srv.stop()
