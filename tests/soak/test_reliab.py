"""Soak runs of issue 15: two API processes sharing one database while its worker is SIGKILLed again and
again, and robots posting while hostile clients hold idle, half-sent and oversized connections."""

from __future__ import annotations

import random
import signal
import socket
import subprocess
import threading
import time
from pathlib import Path
from typing import Any

import httpx

from tests.e2e.conftest import VERIROS, Server
from tests.soak.conftest import env_float, env_int
from tests.soak.fleet import (
    Acks,
    admit_scripted,
    evidence_seqs,
    ledger_ok,
    post_until_acked,
    robot_tokens,
    script,
    summary_ms,
    transitions_by_mission,
    wait_caught_up,
)

KILLS = env_int("VERIROS_SOAK_KILLS", 3)
MISSIONS = env_int("VERIROS_SOAK_MISSIONS", 10)
TUPLES = env_int("VERIROS_SOAK_TUPLES", 300)
SECONDS = env_float("VERIROS_SOAK_SECONDS", 60)
BATCH = 10


def send_scripts(servers: list[Server], certs: dict[int, dict[str, Any]], robots: dict[int, str],
                 acks: Acks) -> None:
    """One thread per robot sends its whole script in batches, batch k to servers[k % len(servers)]."""
    deadline = time.monotonic() + 600

    def robot(i: int) -> None:
        tuples = script(i, certs[i], TUPLES)
        cid = certs[i]["id"]
        for n, k in enumerate(range(0, len(tuples), BATCH)):
            batch = tuples[k:k + BATCH]
            srv = servers[(n + i) % len(servers)]
            started = time.monotonic()
            r = post_until_acked(srv, robots[i], f"/v1/certificates/{cid}/evidence", {"tuples": batch}, 202, acks,
                                 deadline)
            acks.note("evidence", time.monotonic() - started)
            if r is not None and r.status_code == 202:
                with acks.lock:
                    acks.tuples.setdefault(cid, set()).update(t["seq"] for t in batch)

    threads = [threading.Thread(target=robot, args=(i,)) for i in certs]
    for t in threads:
        t.start()
    for t in threads:
        t.join(600)


def outcome(srv: Server, auditor: str, certs: dict[int, dict[str, Any]]) -> tuple[dict[str, Any], dict[str, Any]]:
    mission_of = {c["id"]: f"soak-{i}" for i, c in certs.items()}
    statuses = wait_caught_up(srv, auditor, list(mission_of), timeout=120)
    final = {mission_of[cid]: (s["status"], s["reason"], s["property_id"]) for cid, s in statuses.items()}
    return final, transitions_by_mission(srv, auditor, mission_of)


def test_two_api_processes_and_a_worker_killed_again_and_again_give_the_uninterrupted_statuses(
        tmp_path: Path, soak_report: Any) -> None:
    reference = Server(tmp_path / "reference").start()
    try:
        fleet, auditor = reference.token("fleet"), reference.token("auditor")
        certs = admit_scripted(reference, fleet, MISSIONS)
        tokens = robot_tokens(reference, [f"soak-r{i}" for i in certs])
        send_scripts([reference], certs, {i: tokens[f"soak-r{i}"] for i in certs}, Acks())
        want_final, want_transitions = outcome(reference, auditor, certs)
    finally:
        reference.stop()

    a = Server(tmp_path / "ca").start("--no-worker")
    b = Server(tmp_path / "ca").start("--no-worker")
    workers: list[subprocess.Popen[bytes]] = []
    stop = threading.Event()
    kills: list[float] = []

    def start_worker() -> subprocess.Popen[bytes]:
        p = subprocess.Popen([VERIROS, "worker", "--data-dir", str(a.data_dir)], stdout=subprocess.DEVNULL,
                             stderr=subprocess.DEVNULL)
        workers.append(p)
        return p

    def killer() -> None:
        rng = random.Random(11)
        current = start_worker()
        while not stop.is_set():
            if stop.wait(rng.uniform(0.5, 2.0)):
                break
            current.send_signal(signal.SIGKILL)
            current.wait(30)
            kills.append(time.monotonic())
            current = start_worker()

    try:
        fleet, auditor = a.token("fleet"), a.token("auditor")
        certs = admit_scripted(a, fleet, MISSIONS)
        tokens = robot_tokens(a, [f"soak-r{i}" for i in certs])
        acks = Acks()
        k = threading.Thread(target=killer)
        k.start()
        send_scripts([a, b], certs, {i: tokens[f"soak-r{i}"] for i in certs}, acks)
        while len(kills) < KILLS:  # at least KILLS kills, also when the robots finished quickly
            time.sleep(0.1)
        stop.set()
        k.join(60)
        assert not acks.errors, acks.errors[:5]
        got_final, got_transitions = outcome(b, auditor, certs)
        assert got_final == want_final
        assert got_transitions == want_transitions, "status changes differ from the uninterrupted run"
        for cid, seqs in acks.tuples.items():
            stored = evidence_seqs(a, auditor, cid)
            assert len(stored) == len(set(stored)) and seqs <= set(stored)
        v = ledger_ok(b, auditor)
        assert v["ok"] is True, v
        soak_report["two_api_worker_kills"] = {
            "api_processes": 2, "worker_kills": len(kills), "missions": MISSIONS, "tuples": MISSIONS * TUPLES,
            "client_retries": acks.retries, "status_changes": sum(len(t) for t in got_transitions.values()),
            "ledger_entries": v["entries"], "evidence": summary_ms(acks.latencies.get("evidence", [])),
        }
    finally:
        stop.set()
        for p in workers:
            if p.poll() is None:
                p.send_signal(signal.SIGTERM)
                p.wait(30)
        b.stop()
        a.stop()


def fd_count(pid: int) -> int:
    return len(list(Path(f"/proc/{pid}/fd").iterdir()))


def test_robots_keep_working_while_slow_and_hostile_clients_push_every_limit(tmp_path: Path,
                                                                             soak_report: Any) -> None:
    max_connections = 300
    srv = Server(tmp_path / "ca").start("--max-connections", str(max_connections), "--head-timeout-s", "2")
    stop = threading.Event()
    hostile_opened = [0]
    fds: list[int] = []
    health: list[float] = []

    def idle_and_slow(kind: str) -> None:
        """Keep opening connections that send nothing, or one header byte a second, or a huge URL."""
        held: list[socket.socket] = []
        while not stop.is_set():
            try:
                s = socket.create_connection(("127.0.0.1", srv.port), timeout=5)
                hostile_opened[0] += 1
                if kind == "slowloris":
                    s.sendall(b"GET /healthz HTTP/1.1\r\nHost: x\r\nX-A: ")
                elif kind == "big-url":
                    s.sendall(b"GET /" + b"a" * 300_000)
                elif kind == "unknown-token-body":
                    s.sendall(b"POST /v1/admissions HTTP/1.1\r\nHost: x\r\nAuthorization: Bearer x\r\n"
                              b"Content-Type: application/json\r\nContent-Length: 7800000\r\n\r\n")
                held.append(s)
            except OSError:
                pass
            for s in held[:]:
                try:
                    if kind == "slowloris":
                        s.send(b"a")
                except OSError:
                    held.remove(s)
                    s.close()
            if len(held) > 150:
                old = held.pop(0)
                old.close()
            stop.wait(0.02)
        for s in held:
            s.close()

    def monitor() -> None:
        assert srv.proc is not None
        while not stop.wait(0.5):
            fds.append(fd_count(srv.proc.pid))
            started = time.monotonic()
            try:
                ok = httpx.get(srv.url + "/healthz", timeout=30, trust_env=False).status_code == 200
            except httpx.HTTPError:
                ok = False
            health.append(time.monotonic() - started if ok else float("inf"))

    try:
        fleet = srv.token("fleet")
        certs = admit_scripted(srv, fleet, MISSIONS)
        tokens = robot_tokens(srv, [f"soak-r{i}" for i in certs])
        robots = {i: tokens[f"soak-r{i}"] for i in certs}
        seq = {i: 1 for i in certs}
        baseline = Acks()  # the same robots first without hostile clients, for a ratio from the same run
        deadline = time.monotonic() + max(5.0, SECONDS / 4)
        while time.monotonic() < deadline:
            send_round(srv, certs, robots, seq, baseline)
        hostile = [threading.Thread(target=idle_and_slow, args=(k,))
                   for k in ("idle", "idle", "slowloris", "big-url", "unknown-token-body")]
        mon = threading.Thread(target=monitor)
        for t in (*hostile, mon):
            t.start()
        acks = Acks()
        deadline = time.monotonic() + max(10.0, SECONDS / 2)
        while time.monotonic() < deadline:  # robots post rounds of batches until the time is up
            send_round(srv, certs, robots, seq, acks)
        stop.set()
        for t in (*hostile, mon):
            t.join(60)
        assert not acks.errors and not baseline.errors, (acks.errors + baseline.errors)[:5]
        assert max(fds) < max_connections + 200, max(fds)
        finite = [h for h in health if h != float("inf")]
        assert len(finite) >= len(health) * 0.9, "health failed more than rarely"
        log = srv.log_path.read_text()
        bites = {k: log.count(f"limit {k}") for k in ("head_size", "head_timeout", "idle_timeout", "connections")}
        assert bites["head_size"] and (bites["head_timeout"] or bites["idle_timeout"])
        assert "unexpected error" not in log
        soak_report["slow_clients"] = {
            "hostile_connections_opened": hostile_opened[0], "max_server_fds": max(fds),
            "tuples_accepted": sum(len(v) for v in acks.tuples.values()), "robot_retries": acks.retries,
            "evidence": summary_ms(acks.latencies.get("evidence", [])), "healthz": summary_ms(finite),
            "evidence_without_hostile_clients": summary_ms(baseline.latencies.get("evidence", [])),
            "limit_log_lines": bites,
        }
    finally:
        stop.set()
        srv.stop()


def send_round(srv: Server, certs: dict[int, dict[str, Any]], robots: dict[int, str], seq: dict[int, int],
               acks: Acks) -> None:
    """Every robot posts its next batch (in parallel), like a fleet reporting once a cycle."""
    def one(i: int) -> None:
        batch = script(i, certs[i], BATCH, first=seq[i])
        started = time.monotonic()
        r = post_until_acked(srv, robots[i], f"/v1/certificates/{certs[i]['id']}/evidence", {"tuples": batch}, 202,
                             acks, time.monotonic() + 60)
        acks.note("evidence", time.monotonic() - started)
        if r is not None and r.status_code == 202:
            with acks.lock:
                acks.tuples.setdefault(certs[i]["id"], set()).update(t["seq"] for t in batch)
    threads = [threading.Thread(target=one, args=(i,)) for i in certs]
    for t in threads:
        t.start()
    for t in threads:
        t.join(120)
    for i in certs:
        seq[i] += BATCH


REVOKE_AFTER_BATCH = 12  # robots with i % 3 == 0 are revoked by hand after this batch of theirs


def run_with_manual_revokes(srv: Server, fleet: str, certs: dict[int, dict[str, Any]], robots: dict[int, str],
                            acks: Acks) -> None:
    """Robots send their scripts; right after batch REVOKE_AFTER_BATCH, every third mission is revoked by hand
    (from the robot's own thread, so the revocation's place among that robot's evidence is deterministic)."""
    deadline = time.monotonic() + 600

    def robot(i: int) -> None:
        tuples = script(i, certs[i], TUPLES)
        cid = certs[i]["id"]
        for n, k in enumerate(range(0, len(tuples), BATCH)):
            batch = tuples[k:k + BATCH]
            r = post_until_acked(srv, robots[i], f"/v1/certificates/{cid}/evidence", {"tuples": batch}, 202, acks,
                                 deadline)
            if r is not None and r.status_code == 202:
                with acks.lock:
                    acks.tuples.setdefault(cid, set()).update(t["seq"] for t in batch)
            if n == REVOKE_AFTER_BATCH and i % 3 == 0:
                post_until_acked(srv, fleet, f"/v1/certificates/{cid}/revoke", {"comment": "soak"}, 200, acks,
                                 deadline)

    threads = [threading.Thread(target=robot, args=(i,)) for i in certs]
    for t in threads:
        t.start()
    for t in threads:
        t.join(600)


def test_manual_revocations_while_the_worker_lags_keep_the_ledger_order(tmp_path: Path, soak_report: Any) -> None:
    reference = Server(tmp_path / "reference").start()
    try:
        fleet, auditor = reference.token("fleet"), reference.token("auditor")
        certs = admit_scripted(reference, fleet, MISSIONS)
        tokens = robot_tokens(reference, [f"soak-r{i}" for i in certs])
        run_with_manual_revokes(reference, fleet, certs, {i: tokens[f"soak-r{i}"] for i in certs}, Acks())
        want_final, want_transitions = outcome(reference, auditor, certs)
    finally:
        reference.stop()
    assert any(f[1] == "manual" for f in want_final.values())

    srv = Server(tmp_path / "ca").start("--no-worker")  # the worker lags: it is not running at all
    worker: subprocess.Popen[bytes] | None = None
    kills = 0
    try:
        fleet, auditor = srv.token("fleet"), srv.token("auditor")
        certs = admit_scripted(srv, fleet, MISSIONS)
        tokens = robot_tokens(srv, [f"soak-r{i}" for i in certs])
        acks = Acks()
        run_with_manual_revokes(srv, fleet, certs, {i: tokens[f"soak-r{i}"] for i in certs}, acks)
        assert not acks.errors, acks.errors[:5]
        with srv.client(auditor) as c:
            lag = c.get("/v1/ledger/head").json()["seq"]
        for _ in range(KILLS):  # then a worker catches up, killed a few times on the way
            worker = subprocess.Popen([VERIROS, "worker", "--data-dir", str(srv.data_dir)],
                                      stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
            time.sleep(random.Random(kills).uniform(1.0, 2.5))
            worker.send_signal(signal.SIGKILL)
            worker.wait(30)
            kills += 1
        worker = subprocess.Popen([VERIROS, "worker", "--data-dir", str(srv.data_dir)], stdout=subprocess.DEVNULL,
                                  stderr=subprocess.DEVNULL)
        got_final, got_transitions = outcome(srv, auditor, certs)
        assert got_final == want_final
        assert got_transitions == want_transitions, "status changes differ from the run with a live worker"
        v = ledger_ok(srv, auditor)
        assert v["ok"] is True, v
        soak_report["worker_lag_manual_revoke"] = {
            "missions": MISSIONS, "tuples": MISSIONS * TUPLES, "manual_revocations": sum(
                1 for f in got_final.values() if f[1] == "manual"),
            "entries_behind_the_worker": lag, "worker_kills": kills,
            "final": {f"{s}/{r}": sum(1 for f in got_final.values() if f[:2] == (s, r))
                      for s, r in {f[:2] for f in got_final.values()}},
            "status_changes": sum(len(t) for t in got_transitions.values()),
        }
    finally:
        if worker is not None and worker.poll() is None:
            worker.send_signal(signal.SIGTERM)
            worker.wait(30)
        srv.stop()
