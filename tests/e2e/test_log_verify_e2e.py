"""Real processes: `veriros log verify` audits a running CA, then finds an entry rewritten in its database (even
one re-hashed into a consistent §6 chain, which `ledger verify` alone cannot see) at its seq."""

from __future__ import annotations

import hashlib
import json
import sqlite3
import time
from collections.abc import Iterator
from decimal import Decimal
from pathlib import Path
from typing import Any

import pytest

from app import jsonio
from app.ledger.hashing import GENESIS_HASH, canonical_body, chain_hash, entry_bytes
from tests.e2e.conftest import Server


@pytest.fixture
def own_server(tmp_path: Path) -> Iterator[Server]:
    """A server of this test's own: the first test rewrites its database."""
    srv = Server(tmp_path / "ca").start()
    try:
        yield srv
    finally:
        srv.stop()

JOBS = [{"id": "leg-1", "release": 0, "wcet": 1, "deadline": 10}]


def _populate(srv: Server) -> tuple[str, int]:
    """Two certificates with evidence that degrades, recovers and revokes; returns an auditor token, head seq."""
    fleet, auditor = srv.token("fleet"), srv.token("auditor")
    robot = srv.token("robot", "amr-1")
    with srv.client(fleet) as f, srv.client(robot) as r:
        for _ in range(2):
            resp = f.post("/v1/admissions", content=jsonio.dumps({"robot_id": "amr-1", "jobs": JOBS,
                                                                  "policy": {"k": 2, "delta_rev_s": 100}}),
                          headers={"Content-Type": "application/json"})
            assert resp.status_code == 201, resp.text
            cert = jsonio.loads(resp.content)["certificate"]
            tuples = [{"seq": i + 1, "t": Decimal(i + 1), "property_id": "leg_deadlines", "job_id": "leg-1",
                       "robustness": Decimal(rob), "pta_hash": cert["payload"]["pta"]["hash"]}
                      for i, rob in enumerate(["0", "5", "5", "0", "0"])]
            for t in tuples:
                resp = r.post(f"/v1/certificates/{cert['id']}/evidence", content=jsonio.dumps({"tuples": [t]}),
                              headers={"Content-Type": "application/json"})
                assert resp.status_code == 202, resp.text
                seq = resp.json()["ledger_head"]["seq"]
                deadline = time.monotonic() + 30
                while r.get(f"/v1/certificates/{cert['id']}/status").json()["evaluated_through"] < seq:
                    assert time.monotonic() < deadline
                    time.sleep(0.02)
    with srv.client(auditor) as a:
        deadline = time.monotonic() + 30
        while True:  # the latest entries are in a published checkpoint
            head = a.get("/v1/ledger/head").json()["seq"]
            if int(a.get("/v1/log/checkpoint").text.split("\n")[1]) >= head:
                return auditor, head
            assert time.monotonic() < deadline
            time.sleep(0.05)


def _verify(srv: Server, *args: str) -> tuple[int, dict[str, Any], str]:
    out = srv.cli("log", "verify", "--server", srv.url, "--json", *args)
    return out.returncode, json.loads(out.stdout) if out.stdout.strip() else {}, out.stderr


def _rewrite(db: Path, seq: int, change: dict[str, Any]) -> None:
    """What an operator with write access could do: change one entry and re-hash the chain after it."""
    with sqlite3.connect(db) as c:
        c.execute("DROP TRIGGER ledger_entries_no_update")
        rows = c.execute("SELECT seq, kind, certificate_id, body, recorded_at, hash FROM ledger_entries "
                         "ORDER BY seq").fetchall()
        prev = GENESIS_HASH
        for s, kind, cid, body, recorded_at, _ in rows:
            if s == seq:
                body = canonical_body({**json.loads(body), **change})
            h = chain_hash(prev, entry_bytes(s, kind, cid, body, recorded_at))
            if s >= seq:
                c.execute("UPDATE ledger_entries SET body = ?, prev_hash = ?, hash = ? WHERE seq = ?",
                          (body, prev.hex(), h.hex(), s))
            prev = h


def test_log_verify_audits_a_real_ca_and_finds_a_rewritten_entry_at_its_seq(own_server: Server,
                                                                           tmp_path: Path) -> None:
    server = own_server
    auditor, head = _populate(server)
    state = tmp_path / "monitor.json"
    code, result, err = _verify(server, "--token", auditor, "--state", str(state))
    assert code == 0, (result, err)
    assert result["ok"] and result["size"] >= head
    assert result["replay"]["status_entries_confirmed"] >= 6 and result["replay"]["certificates"] == 2
    assert "first use" in err  # no --log-key: the served key was trusted and is now pinned in the state file
    pinned = json.loads(state.read_text())["log_key"]
    assert pinned == server.cli("log", "key", "--data-dir", str(server.data_dir)).stdout.strip()

    text = server.cli("log", "verify", "--server", server.url, "--token", auditor, "--state", str(state)).stdout
    assert text.startswith("OK: log ") and "status entries" in text

    with server.client(auditor) as a:
        entries = [json.loads(x) for x in a.get("/v1/ledger/entries", params={"limit": 1000}).text.splitlines()]
    target = next(e["seq"] for e in entries if e["kind"] == "evidence" and e["body"]["robustness"] == "0")
    server.stop()
    _rewrite(server.data_dir / "veriros.db", target, {"robustness": "9"})
    server.start("--accept-rollback")  # past the CA's own high-water refusal, as whoever rewrote it would
    chain = server.cli("ledger", "verify", "--data-dir", str(server.data_dir))
    assert chain.returncode == 0  # the re-hashed chain is self-consistent: the chain alone does not see it

    code, result, _ = _verify(server, "--token", auditor, "--state", str(state))
    assert code == 4
    assert (result["ok"], result["first_bad_seq"]) == (False, target)
    out = server.cli("log", "verify", "--server", server.url, "--no-replay")
    assert out.returncode == 4 and out.stdout.startswith(f"INCONSISTENT at seq {target}: ")
    assert hashlib.sha256(state.read_bytes()).hexdigest()  # the state file is kept for the next run


def test_log_verify_without_a_token_asks_for_one_or_no_replay(own_server: Server) -> None:
    server = own_server
    _populate(server)
    out = server.cli("log", "verify", "--server", server.url)
    assert out.returncode == 1 and "auditor token" in out.stderr and "Traceback" not in out.stderr
    out = server.cli("log", "verify", "--server", server.url, "--no-replay")
    assert out.returncode == 0, out.stdout + out.stderr


def test_log_verify_of_an_unreachable_server_is_exit_1(tmp_path: Path) -> None:
    srv = Server(tmp_path / "none")
    out = srv.cli("log", "verify", "--server", "http://127.0.0.1:9", "--no-replay")
    assert out.returncode == 1 and "cannot reach" in out.stderr and "Traceback" not in out.stderr
