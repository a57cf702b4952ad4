"""Availability limits against a real `veriros serve` on 127.0.0.1: huge or half-sent heads, idle sockets,
too many connections, large bodies behind an unknown token, clients that leave mid-body, and another process
stuck while holding the database's write lock. Every loop is bounded."""

from __future__ import annotations

import json
import os
import signal
import socket
import subprocess
import sys
import threading
import time
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import httpx
import pytest

from tests.e2e.conftest import Server

MISSION = {"robot_id": "amr-1", "jobs": [{"id": "leg-1", "release": 0, "wcet": 1, "deadline": 10}]}


@pytest.fixture(scope="module")
def limited(tmp_path_factory: pytest.TempPathFactory) -> Iterator[Server]:
    """One limited server for the module: the tests close their connections, and each reads only the log
    lines written since it began (`log_since`), so a line one test caused never satisfies another's check."""
    srv = Server(tmp_path_factory.mktemp("limited") / "ca").start("--head-timeout-s", "1", "--max-connections", "40")
    try:
        yield srv
    finally:
        srv.stop()


def log_since(srv: Server, start: int) -> str:
    with open(srv.log_path, "rb") as f:
        f.seek(start)
        return f.read().decode("utf-8", "replace")


def connect(srv: Server) -> socket.socket:
    s = socket.create_connection(("127.0.0.1", srv.port), timeout=10)
    return s


def read_all(s: socket.socket, limit_s: float = 10) -> bytes:
    """Read until the server closes (bounded by `limit_s`)."""
    s.settimeout(limit_s)
    out = b""
    deadline = time.monotonic() + limit_s
    while time.monotonic() < deadline:
        try:
            chunk = s.recv(65536)
        except (TimeoutError, ConnectionResetError):
            break
        if not chunk:
            break
        out += chunk
    return out


def health_latency(srv: Server) -> float:
    started = time.monotonic()
    r = httpx.get(srv.url + "/healthz", timeout=30, trust_env=False)
    assert r.status_code == 200
    return time.monotonic() - started


def test_an_endless_url_or_header_is_cut_off_without_stalling_others(limited: Server) -> None:
    log_start = limited.log_path.stat().st_size
    for head, status in ((b"GET /" + b"a" * 2_000_000, b"414"),
                         (b"GET / HTTP/1.1\r\nHost: x\r\nX-Big: " + b"b" * 2_000_000, b"431")):
        s = connect(limited)
        started = time.monotonic()
        try:
            s.sendall(head)
        except (BrokenPipeError, ConnectionResetError):
            pass  # the server may close before all of it is sent
        answer = read_all(s)
        s.close()
        assert answer.startswith(b"HTTP/1.1 " + status), answer[:200]
        took = time.monotonic() - started
        print(f"\n{status.decode()} after {took * 1000:.0f} ms; /healthz {health_latency(limited) * 1000:.0f} ms")
        assert took < 5
        assert health_latency(limited) < 2
    assert "limit head_size" in log_since(limited, log_start)


def test_idle_and_half_sent_connections_are_closed_after_the_head_timeout(limited: Server) -> None:
    log_start = limited.log_path.stat().st_size
    idle, half = connect(limited), connect(limited)
    half.sendall(b"GET /healthz HTTP/1.1\r\nHost: x\r\n")
    started = time.monotonic()
    assert read_all(idle) == b""
    assert read_all(half).startswith(b"HTTP/1.1 408")
    assert time.monotonic() - started < 5
    idle.close()
    half.close()
    log = log_since(limited, log_start)
    assert "limit idle_timeout" in log and "limit head_timeout" in log


def test_a_half_sent_body_is_closed_after_the_body_idle_timeout_without_a_500(tmp_path: Path) -> None:
    srv = Server(tmp_path / "ca").start()
    try:
        fleet = srv.token("fleet")
        s = connect(srv)
        s.sendall(b"POST /v1/admissions HTTP/1.1\r\nHost: x\r\nContent-Type: application/json\r\n"
                  b"Authorization: Bearer " + fleet.encode() + b"\r\nContent-Length: 1000\r\n\r\n{\"robot_id\"")
        s.close()  # the client leaves mid-body
        deadline = time.monotonic() + 10
        metrics = ""
        while time.monotonic() < deadline:
            metrics = httpx.get(srv.url + "/metrics", trust_env=False).text
            if 'status="499"' in metrics:
                break
            time.sleep(0.1)
        assert 'status="499"' in metrics
        assert 'status="500"' not in metrics
        log = srv.log_path.read_text()
        assert "unexpected error" not in log and "Traceback" not in log
    finally:
        srv.stop()


def test_connections_over_the_cap_get_503_and_are_logged(limited: Server) -> None:
    log_start = limited.log_path.stat().st_size
    held = [connect(limited) for _ in range(45)]
    try:
        refused = 0
        for s in held[-5:]:
            s.settimeout(5)
            try:
                refused += s.recv(200).startswith(b"HTTP/1.1 503")
            except TimeoutError:
                pass
        assert refused == 5
    finally:
        for s in held:
            s.close()
    assert "limit connections" in log_since(limited, log_start)
    deadline = time.monotonic() + 10
    while time.monotonic() < deadline:
        try:
            if httpx.get(limited.url + "/healthz", timeout=5, trust_env=False).status_code == 200:
                break
        except httpx.HTTPError:
            pass
    assert health_latency(limited) < 2


def test_a_large_body_behind_an_unknown_token_is_refused_before_it_is_sent(limited: Server) -> None:
    size = int(7.5 * 1024 * 1024)
    s = connect(limited)
    s.sendall(b"POST /v1/admissions HTTP/1.1\r\nHost: x\r\nContent-Type: application/json\r\n"
              b"Authorization: Bearer x\r\nContent-Length: " + str(size).encode() + b"\r\n\r\n")
    started = time.monotonic()
    answer = read_all(s, 5)  # not a byte of the body was sent: a 401 can only come from the header
    s.close()
    assert answer.startswith(b"HTTP/1.1 401"), answer[:300]
    assert b"connection: close" in answer.lower()
    assert time.monotonic() - started < 3


HEALTH_PROBE = r"""
import json, sys, time, httpx
out = []
for _ in range(10):
    started = time.monotonic()
    assert httpx.get(sys.argv[1] + "/healthz", timeout=60, trust_env=False).status_code == 200
    out.append(time.monotonic() - started)
    time.sleep(0.2)
print(json.dumps(out))
"""

HOLDER = r"""
import os, signal, sqlite3, sys
con = sqlite3.connect(sys.argv[1], isolation_level=None)
con.execute("BEGIN IMMEDIATE")
print("holding", flush=True)
os.kill(os.getpid(), signal.SIGSTOP)
"""


def test_a_process_stopped_holding_the_write_lock_gets_quick_503s_and_health_keeps_answering(
        tmp_path: Path) -> None:
    srv = Server(tmp_path / "ca").start()
    holder: subprocess.Popen[str] | None = None
    try:
        fleet = srv.token("fleet")
        holder = subprocess.Popen([sys.executable, "-c", HOLDER, str(srv.data_dir / "veriros.db")],
                                  stdout=subprocess.PIPE, text=True)
        assert holder.stdout is not None and holder.stdout.readline().strip() == "holding"
        results: list[tuple[int, float, Any]] = []

        def one() -> None:
            started = time.monotonic()
            with srv.client(fleet) as c:
                r = c.post("/v1/admissions", content=json.dumps(MISSION),
                           headers={"Content-Type": "application/json"})
            results.append((r.status_code, time.monotonic() - started, r.headers.get("retry-after")))

        threads = [threading.Thread(target=one) for _ in range(60)]
        for t in threads:
            t.start()
        # Measured from another process, so the 60 client threads here do not slow the measurement down.
        probe = subprocess.run([sys.executable, "-c", HEALTH_PROBE, srv.url], capture_output=True, text=True,
                               timeout=120)
        health = json.loads(probe.stdout)
        for t in threads:
            t.join(60)
        print(f"\nstopped writer: 60 admissions answered 503 in at most {max(d for _, d, _ in results):.2f} s, "
              f"/healthz at most {max(health) * 1000:.0f} ms")  # the figures quoted in docs/security.md
        # The first probe can queue behind the burst of 60 admissions being parsed on two cores (4.8 s once in a
        # clean CI run, every later probe ~30 ms); the stall itself, the lock waits that follow, must not hold
        # health up (it did for 38.6 s).
        assert health[0] < 10 and max(health[1:]) < 2, health
        assert len(results) == 60 and {code for code, _, _ in results} == {503}
        assert max(d for _, d, _ in results) < 15  # lock wait 5 s, plus queueing on a busy 2-core machine
        assert all(ra for _, _, ra in results)
        os.kill(holder.pid, signal.SIGKILL)
        holder.wait(10)
        with srv.client(fleet) as c:
            r = c.post("/v1/admissions", content=json.dumps(MISSION), headers={"Content-Type": "application/json"})
        assert r.status_code == 201
        log = srv.log_path.read_text()
        assert "database is locked" in log or "write lock held elsewhere" in log
    finally:
        if holder is not None:
            if holder.poll() is None:
                holder.kill()
                holder.wait(10)
            if holder.stdout is not None:
                holder.stdout.close()
        srv.stop()
