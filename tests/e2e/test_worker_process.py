"""`veriros serve` runs the policy worker in a child process it supervises (app/policy/supervisor.py): the child
starts with serve, its log reaches serve's, a SIGKILLed child is restarted and loses or duplicates nothing,
and no child outlives serve however serve ends. `--no-worker` starts none."""

from __future__ import annotations

import json
import os
import signal
import time
from collections.abc import Callable
from pathlib import Path

import pytest

from app import jsonio
from tests.e2e.conftest import Server
from tests.e2e.test_crash_ingest import BATCH, admit, batch, expected_transitions

CHILD_MARK = "app.policy.supervisor"


def worker_children(parent: int) -> list[int]:
    """Pids of the live worker children of `parent` (from /proc: the command line and the parent pid)."""
    out = []
    for d in Path("/proc").iterdir():
        if not d.name.isdigit():
            continue
        try:
            cmd = (d / "cmdline").read_bytes().split(b"\0")
            stat = (d / "stat").read_text()
        except OSError:
            continue
        ppid = int(stat.rsplit(")", 1)[1].split()[1])
        state = stat.rsplit(")", 1)[1].split()[0]
        if ppid == parent and state != "Z" and any(CHILD_MARK.encode() == c for c in cmd):
            out.append(int(d.name))
    return out


def alive(pid: int) -> bool:
    try:
        state = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()[0]
    except OSError:
        return False
    return state != "Z"


def wait_until(cond: Callable[[], bool], timeout: float, what: str) -> None:
    deadline = time.monotonic() + timeout
    while not cond():
        assert time.monotonic() < deadline, what
        time.sleep(0.05)


def serve_pid(srv: Server) -> int:
    assert srv.proc is not None
    return srv.proc.pid


def test_serve_starts_the_worker_child_and_relays_its_log(tmp_path: Path) -> None:
    srv = Server(tmp_path / "ca").start()
    try:
        wait_until(lambda: len(worker_children(serve_pid(srv))) == 1, 30, "serve should start one worker child")
        child = worker_children(serve_pid(srv))[0]
        wait_until(lambda: f"[worker {child}] veriros.worker: policy worker" in srv.log_path.read_text(), 30,
                   "the child's own log lines should reach serve's log")
    finally:
        srv.stop()
    assert not alive(child), "the worker child must stop with serve (SIGTERM)"
    log = srv.log_path.read_text()
    assert f"the policy worker process (pid {child}) stopped" in log
    assert "Traceback" not in log


def test_no_worker_starts_no_child(tmp_path: Path) -> None:
    srv = Server(tmp_path / "ca").start("--no-worker")
    try:
        with srv.client() as c:
            assert c.get("/healthz").status_code == 200
        assert worker_children(serve_pid(srv)) == []
    finally:
        srv.stop()
    assert "policy worker process" not in srv.log_path.read_text()


@pytest.mark.parametrize("sig", [signal.SIGINT, signal.SIGKILL])
def test_no_orphan_when_serve_ends(tmp_path: Path, sig: signal.Signals) -> None:
    srv = Server(tmp_path / "ca").start()
    wait_until(lambda: len(worker_children(serve_pid(srv))) == 1, 30, "serve should start one worker child")
    child = worker_children(serve_pid(srv))[0]
    assert srv.proc is not None
    srv.proc.send_signal(sig)
    try:
        srv.proc.wait(timeout=30)
        # SIGKILL leaves the child to notice the closed lifeline by itself; either way it must go.
        wait_until(lambda: not alive(child), 30, f"the worker child outlived serve ({sig.name})")
    finally:
        srv.stop()
        if alive(child):
            os.kill(child, signal.SIGKILL)


@pytest.mark.slow
def test_sigkilled_child_is_restarted_and_loses_or_duplicates_nothing(tmp_path: Path) -> None:
    srv = Server(tmp_path / "ca").start()
    try:
        fleet = srv.client(srv.token("fleet"))
        certs = [admit(fleet, f"r{i}", policy={"k": 3, "delta_rev_s": 10**6}) for i in range(2)]
        certs.append(admit(fleet, "r2", properties={"probabilistic": [{"id": "perception_fail", "bound": 0.2}]}))
        tokens = [srv.token("robot", f"r{i}") for i in range(len(certs))]
        clients = [srv.client(t) for t in tokens]
        n_batches = 60

        def post(b: int) -> None:
            for i, cert in enumerate(certs):
                r = clients[i].post(f"/v1/certificates/{cert['id']}/evidence", content=batch(cert, b),
                                    headers={"Content-Type": "application/json"})
                assert r.status_code == 202, r.text

        wait_until(lambda: len(worker_children(serve_pid(srv))) == 1, 30, "serve should start one worker child")
        first = worker_children(serve_pid(srv))[0]
        for b in range(n_batches // 2):
            post(b)
        os.kill(first, signal.SIGKILL)  # mid-stream: the worker may be inside a pass
        for b in range(n_batches // 2, n_batches):
            post(b)
        wait_until(lambda: (worker_children(serve_pid(srv)) or [first])[0] != first, 30,
                   "serve should restart the killed worker child")
        assert not alive(first)

        auditor = srv.client(srv.token("auditor"))
        anyone = srv.client()
        head = auditor.get("/v1/ledger/head").json()["seq"]
        # The dead child's lease must lapse before the new one works (at most the lease, 10 s).
        wait_until(lambda: anyone.get(f"/v1/certificates/{certs[0]['id']}/status").json()["evaluated_through"]
                   >= head, 60, "the restarted worker did not catch up")
        entries = [json.loads(line) for line in
                   auditor.get("/v1/ledger/entries", params={"from": 1, "limit": 100000}).text.splitlines()]
        for cert in certs:
            evidence = [jsonio.loads(line) for line in
                        auditor.get(f"/v1/certificates/{cert['id']}/evidence").text.splitlines()]
            assert len(evidence) == n_batches * BATCH
            final, want = expected_transitions(cert, evidence)
            assert want, "the evidence should make the policy change this certificate's status"
            got = [(e["body"]["cause"]["seq"], e["body"]["status"], e["body"]["reason"], e["body"]["property_id"])
                   for e in entries if e["kind"] in ("status", "revocation") and e["certificate_id"] == cert["id"]]
            assert got == want, "status changes must be applied exactly once, in ledger order"
            assert anyone.get(f"/v1/certificates/{cert['id']}/status").json()["status"] == final
        assert "exited with signal SIGKILL; restarting" in srv.log_path.read_text()
        for c in (fleet, auditor, anyone, *clients):
            c.close()
    finally:
        srv.stop()
