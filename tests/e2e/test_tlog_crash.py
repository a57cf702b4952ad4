"""SIGKILL a real CA between appending entries and checkpointing them: no entry is lost from the tree, and every
checkpoint it ever published, before and after the crash, is one the witness (a real `veriros witness serve`)
accepts as consistent: the next checkpoint is cosigned."""

from __future__ import annotations

import hashlib
import json
import sqlite3
import subprocess
import threading
import time
from contextlib import closing
from pathlib import Path
from typing import Any

import httpx

from app import jsonio
from app.transparency import merkle
from app.transparency.checkpoint import Checkpoint, open_checkpoint
from app.transparency.note import Verifier, open_note
from app.transparency.tiles import decode_bundle, encode_index
from tests.e2e.conftest import VERIROS, Server, free_port
from tests.support.cli import run_cli

BATCH = 50


def _admit(fleet: httpx.Client, robot: str) -> dict[str, Any]:
    req = {"robot_id": robot, "jobs": [{"id": "leg-1", "release": 0, "wcet": 1, "deadline": 10}]}
    r = fleet.post("/v1/admissions", content=json.dumps(req), headers={"Content-Type": "application/json"})
    assert r.status_code == 201, r.text
    cert: dict[str, Any] = jsonio.loads(r.content)["certificate"]
    return cert


def _batch(cert: dict[str, Any], b: int) -> bytes:
    pta = cert["payload"]["pta"]["hash"]
    return json.dumps({"tuples": [{"seq": b * BATCH + j, "t": b + j / 100, "property_id": "leg_deadlines",
                                   "job_id": "leg-1", "robustness": 2, "pta_hash": pta}
                                  for j in range(BATCH)]}).encode()


def _wait_port(port: int, proc: subprocess.Popen[bytes]) -> None:
    deadline = time.monotonic() + 30
    while time.monotonic() < deadline:
        assert proc.poll() is None, "the witness exited"
        try:
            if httpx.get(f"http://127.0.0.1:{port}/healthz", timeout=1, trust_env=False).status_code == 200:
                return
        except httpx.HTTPError:
            time.sleep(0.1)
    raise AssertionError("the witness did not start")


def _db_state(db: Path) -> tuple[int, int, list[tuple[int, bytes]]]:
    with closing(sqlite3.connect(db)) as c:
        head = c.execute("SELECT COALESCE(MAX(seq), 0) FROM ledger_entries").fetchone()[0]
        idx, width = c.execute("SELECT idx, length(hashes) / 32 FROM tlog_tiles WHERE level = 0 "
                               "ORDER BY idx DESC LIMIT 1").fetchone()
        size = idx * 256 + width
        cps = c.execute("SELECT size, root_hash FROM tlog_checkpoints ORDER BY size").fetchall()
    return head, size, cps


def _tree_from_bundles(anyone: httpx.Client, size: int) -> merkle.MemoryTree:
    """Rebuild the tree from the public entry bundles alone."""
    t = merkle.MemoryTree()
    for n in range((size + 255) // 256):
        width = min(256, size - n * 256)
        path = encode_index(n) + ("" if width == 256 else f".p/{width}")
        r = anyone.get(f"/v1/log/tile/entries/{path}")
        assert r.status_code == 200, r.text
        for data in decode_bundle(r.content):
            t.append(data)
    return t


def test_sigkill_between_append_and_checkpoint(tmp_path: Path) -> None:
    ca_dir, w_dir = tmp_path / "ca", tmp_path / "witness"
    boot = Server(ca_dir)
    init = boot.cli("init", "--data-dir", str(ca_dir))  # keys and database, as an operator starts
    assert init.returncode == 0, init.stderr
    fleet_token = boot.token("fleet")
    log_key = boot.cli("log", "key", "--data-dir", str(ca_dir))
    assert log_key.returncode == 0, log_key.stderr
    vkey = log_key.stdout.strip()
    witness_key = run_cli("witness", "key", "--data-dir", str(w_dir)).stdout.strip()
    w_port = free_port()
    w_log = open(tmp_path / "witness.log", "ab")
    witness = subprocess.Popen([VERIROS, "witness", "serve", "--data-dir", str(w_dir), "--port", str(w_port),
                                "--log-key", vkey], stdout=w_log, stderr=subprocess.STDOUT)
    w_log.close()
    env = {"VERIROS_WITNESSES": f"http://127.0.0.1:{w_port} {witness_key}",
           "VERIROS_CHECKPOINT_INTERVAL_MS": "3000"}
    srv = Server(ca_dir, env=env)
    try:
        _wait_port(w_port, witness)
        srv.start()
        fleet = srv.client(fleet_token)
        cert = _admit(fleet, "r0")
        robot = srv.client(srv.token("robot", "r0"))
        acked: set[int] = set()

        def post() -> None:
            for b in range(10_000):
                try:
                    r = robot.post(f"/v1/certificates/{cert['id']}/evidence", content=_batch(cert, b),
                                   headers={"Content-Type": "application/json"})
                except httpx.HTTPError:
                    return
                if r.status_code != 202:
                    return
                acked.update(range(b * BATCH, (b + 1) * BATCH))

        t = threading.Thread(target=post)
        t.start()
        deadline = time.monotonic() + 20
        while len(acked) < 1500 and time.monotonic() < deadline:
            time.sleep(0.01)
        srv.kill()  # the 3 s interval has not passed since the first checkpoint: entries are not yet in one
        t.join(timeout=60)
        robot.close()
        fleet.close()

        head, size, cps = _db_state(ca_dir / "veriros.db")
        assert len(acked) >= 1500
        assert size == head, "every committed entry is in the tree"
        assert cps and cps[-1][0] < size, "the kill came between appending and checkpointing"

        srv.start()
        anyone = srv.client()
        v, wv = Verifier.parse(vkey), Verifier.parse(witness_key)
        deadline = time.monotonic() + 30
        while True:
            note = anyone.get("/v1/log/checkpoint").text
            cp, _ = open_checkpoint(note, v)
            if cp.size >= head:
                break
            assert time.monotonic() < deadline, "no checkpoint after the restart"
            time.sleep(0.1)
        opened = open_note(note, [v, wv])
        assert opened.verified_by(wv), "the witness cosigned the first checkpoint after the crash"
        origin_hash = hashlib.sha256(cp.origin.encode()).hexdigest()
        at_witness = httpx.get(f"http://127.0.0.1:{w_port}/{origin_hash}/checkpoint", trust_env=False).text
        assert Checkpoint.parse(open_note(at_witness, [v]).text).size == cp.size

        # The tree rebuilt from the public entry bundles has the checkpoint's root, and every checkpoint ever
        # stored (before the crash too) is a prefix of it: none is one a witness could refuse.
        tree = _tree_from_bundles(anyone, cp.size)
        assert merkle.root(tree, cp.size) == cp.root_hash
        for s, root in _db_state(ca_dir / "veriros.db")[2]:
            assert merkle.root(tree, s) == bytes(root)
        auditor = srv.client(srv.token("auditor"))
        seqs = {json.loads(line)["seq"] for line in
                auditor.get(f"/v1/certificates/{cert['id']}/evidence").text.splitlines()}
        assert acked <= seqs
        anyone.close()
        auditor.close()
    finally:
        srv.stop()
        witness.terminate()
        witness.wait(timeout=15)
