"""Real processes: `veriros witness serve` refusing a CA whose database was replaced by an older copy, and
refusing a forked tree (a cloned CA growing its own history). The CA keeps issuing either way."""

from __future__ import annotations

import hashlib
import json
import shutil
import sqlite3
import subprocess
import time
from collections.abc import Iterator
from contextlib import closing
from pathlib import Path
from typing import Any

import httpx
import pytest

from app.transparency.checkpoint import open_checkpoint
from app.transparency.note import Verifier
from tests.e2e.conftest import VERIROS, Server, free_port
from tests.support.cli import run_cli


class WitnessProcess:
    """One `veriros witness serve` on 127.0.0.1 for one log key."""

    def __init__(self, data_dir: Path, log_key: str) -> None:
        self.data_dir = data_dir
        out = run_cli("witness", "key", "--data-dir", str(data_dir))
        assert out.returncode == 0, out.stderr
        self.vkey = out.stdout.strip()
        self.port = free_port()
        self.url = f"http://127.0.0.1:{self.port}"
        log = open(data_dir / "witness.log", "ab")
        self.proc = subprocess.Popen([VERIROS, "witness", "serve", "--data-dir", str(data_dir), "--port",
                                      str(self.port), "--log-key", log_key], stdout=log, stderr=subprocess.STDOUT)
        log.close()
        deadline = time.monotonic() + 30
        while True:
            assert self.proc.poll() is None, (data_dir / "witness.log").read_text()
            try:
                if httpx.get(self.url + "/healthz", timeout=1, trust_env=False).status_code == 200:
                    break
            except httpx.HTTPError:
                pass
            assert time.monotonic() < deadline, "the witness did not start"
            time.sleep(0.1)

    def size(self, origin: str) -> int:
        r = httpx.get(f"{self.url}/{hashlib.sha256(origin.encode()).hexdigest()}/checkpoint", trust_env=False)
        assert r.status_code == 200, r.text
        return int(r.text.split("\n")[1])

    def refusals(self) -> list[tuple[int, str]]:
        with closing(sqlite3.connect(self.data_dir / "witness.db")) as c:
            return [(int(s), str(r)) for s, r in c.execute("SELECT status, reason FROM refusals ORDER BY id")]

    def stop(self) -> None:
        if self.proc.poll() is None:
            self.proc.terminate()
            self.proc.wait(timeout=15)


def prepare_ca(data_dir: Path) -> str:
    """A CA data directory with its database and log key; returns the log's verifier key."""
    assert run_cli("init", "--data-dir", str(data_dir)).returncode == 0
    out = run_cli("log", "key", "--data-dir", str(data_dir))
    assert out.returncode == 0, out.stderr
    return out.stdout.strip()


def start_ca(data_dir: Path, witness: WitnessProcess, *extra: str) -> Server:
    return Server(data_dir, env={"VERIROS_WITNESSES": f"{witness.url} {witness.vkey}",
                                 "VERIROS_CHECKPOINT_INTERVAL_MS": "50"}).start(*extra)


def admit(srv: Server, n: int = 1) -> int:
    """`n` admissions (one ledger entry each); returns the ledger size after them."""
    before = head(srv)
    with srv.client(srv.cli_token("fleet")) as c:
        for _ in range(n):
            r = c.post("/v1/admissions", content=json.dumps({"robot_id": "amr-1", "jobs": [
                {"id": "leg-1", "release": 0, "wcet": 1, "deadline": 10}]}), headers={"Content-Type": "application/json"})
            assert r.status_code == 201, r.text
    return wait_for("the admissions in the ledger", lambda: (h := head(srv)) >= before + n and h)


def head(srv: Server) -> int:
    with closing(sqlite3.connect(srv.data_dir / "veriros.db")) as c:
        return int(c.execute("SELECT COALESCE(MAX(seq), 0) FROM ledger_entries").fetchone()[0])


def served(srv: Server, log_key: str, witness: WitnessProcess) -> tuple[int, bool]:
    """(size, cosigned by the witness?) of the checkpoint the CA serves."""
    note = httpx.get(srv.url + "/v1/log/checkpoint", trust_env=False).text
    cp, opened = open_checkpoint(note, Verifier.parse(log_key), [Verifier.parse(witness.vkey)])
    return cp.size, opened.verified_by(Verifier.parse(witness.vkey))


def wait_for(what: str, check: Any, timeout: float = 60, show: Any = None) -> Any:
    deadline = time.monotonic() + timeout
    while True:
        got = check()
        if got:
            return got
        assert time.monotonic() < deadline, f"timed out waiting for {what}" + (f"; last seen {show()}" if show else "")
        time.sleep(0.05)


def refusal_count(srv: Server) -> float:
    text = httpx.get(srv.url + "/metrics", trust_env=False).text
    return sum(float(line.rsplit(" ", 1)[1]) for line in text.splitlines()
               if line.startswith("veriros_witness_refusals_total{"))


def copy_db(src: Path, dst: Path) -> None:
    dst.mkdir(parents=True, exist_ok=True)
    for suffix in ("", "-wal", "-shm"):
        (dst / f"veriros.db{suffix}").unlink(missing_ok=True)
        if (src / f"veriros.db{suffix}").exists():
            shutil.copy2(src / f"veriros.db{suffix}", dst / f"veriros.db{suffix}")


@pytest.fixture
def setup(tmp_path: Path) -> Iterator[tuple[Path, str, WitnessProcess]]:
    ca_dir = tmp_path / "ca"
    log_key = prepare_ca(ca_dir)
    witness = WitnessProcess(tmp_path / "witness", log_key)
    try:
        yield ca_dir, log_key, witness
    finally:
        witness.stop()


def test_a_witness_refuses_the_ca_after_its_database_is_replaced_by_an_older_copy(
        setup: tuple[Path, str, WitnessProcess], tmp_path: Path) -> None:
    ca_dir, log_key, witness = setup
    origin = log_key.split("+")[0]
    srv = start_ca(ca_dir, witness)
    try:
        n1 = admit(srv)
        wait_for("the first cosigned checkpoint", lambda: served(srv, log_key, witness) == (n1, True))
    finally:
        srv.stop()
    copy_db(ca_dir, tmp_path / "backup")  # the operator's (or an attacker's) older copy
    srv = start_ca(ca_dir, witness)
    try:
        n2 = admit(srv, 3)
        wait_for("the later cosigned checkpoint", lambda: served(srv, log_key, witness) == (n2, True),
                 show=lambda: (n2, served(srv, log_key, witness), head(srv)))
    finally:
        srv.stop()
    assert witness.size(origin) == n2 > n1

    copy_db(tmp_path / "backup", ca_dir)  # roll the CA back
    # The CA's own high-water mark refuses this start; an operator (or an attacker holding the data directory)
    # overrides it, and the witness must still catch the rollback.
    srv = start_ca(ca_dir, witness, "--accept-rollback")
    try:
        assert head(srv) == n1
        n3 = admit(srv)  # the rolled-back CA still issues...
        assert n1 < n3 < n2
        wait_for("the refusal to be counted", lambda: refusal_count(srv) >= 1)
        size, cosigned = wait_for("the new checkpoint", lambda: (s := served(srv, log_key, witness))[0] == n3 and s)
        assert not cosigned  # ...but what it serves now carries no cosignature
    finally:
        srv.stop()
    assert witness.size(origin) == n2  # the witness never went back


def test_a_witness_refuses_a_forked_tree(setup: tuple[Path, str, WitnessProcess], tmp_path: Path) -> None:
    ca_dir, log_key, witness = setup
    origin = log_key.split("+")[0]
    srv = start_ca(ca_dir, witness)
    try:
        n1 = admit(srv)
        wait_for("the first cosigned checkpoint", lambda: served(srv, log_key, witness) == (n1, True))
    finally:
        srv.stop()
    clone = tmp_path / "clone"  # the same keys and history, then a history of its own
    shutil.copytree(ca_dir, clone, ignore=shutil.ignore_patterns("*.log"))
    srv = start_ca(ca_dir, witness)
    try:
        n2 = admit(srv)
        wait_for("the original's cosigned growth", lambda: served(srv, log_key, witness) == (n2, True),
                 show=lambda: (n2, served(srv, log_key, witness), head(srv)))
    finally:
        srv.stop()
    fork = start_ca(clone, witness)
    try:
        n3 = admit(fork, 3)  # larger than the original, so the witness must check a proof
        assert n3 > n2
        wait_for("the fork's refusal", lambda: any(s == 422 for s, _ in witness.refusals()))
        # each admission is a decision, checkpointed promptly: the fork may publish (refused) sizes on the way
        wait_for("the fork's uncosigned checkpoint of its whole tree",
                 lambda: served(fork, log_key, witness) == (n3, False), show=lambda: served(fork, log_key, witness))
        assert refusal_count(fork) >= 1
    finally:
        fork.stop()
    assert witness.size(origin) == n2
    [(status, reason)] = [r for r in witness.refusals() if r[0] == 422][:1]
    assert "consistency proof" in reason
