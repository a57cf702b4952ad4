"""The CA on PostgreSQL with real processes (SPEC §16): `veriros serve` as the documented role that may not
UPDATE or DELETE the ledger, two `veriros worker` processes sharing one database (one active, the other taking
over after a SIGKILL, no status change applied twice), and a 503, never a 500, while the write lock is held
elsewhere or the server drops every connection. Each test has its own database (tests/pg.py)."""

from __future__ import annotations

import itertools
import json
import os
import re
import shutil
import signal
import subprocess
import threading
import time
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import httpx
import psycopg
import pytest
from fastapi.testclient import TestClient
from sqlalchemy.engine import make_url

from app import jsonio
from app.db import PG_WRITE_LOCK
from tests import pg
from tests.e2e.conftest import VERIROS, Server
from tests.e2e.test_crash_ingest import BATCH, admit, batch, expected_transitions

DOCS = Path(__file__).resolve().parents[2] / "docs" / "postgresql.md"
_roles = itertools.count(1)


@pytest.fixture
def pg_url() -> Iterator[str]:
    with pg.test_database() as url:
        yield url


def connect(url: str) -> psycopg.Connection[Any]:
    """A plain autocommit psycopg connection for the URL (the test's own look at the database)."""
    u = make_url(url)
    return psycopg.connect(host=u.host, port=u.port or 5432, user=u.username, dbname=u.database, autocommit=True)


def role_setup_sql() -> str:
    """The role set-up block of docs/postgresql.md, exactly as documented."""
    text = DOCS.read_text(encoding="utf-8")
    m = re.search(r"<!-- role-setup:[^>]*-->\s*```sql\n(.*?)```", text, re.S)
    assert m, "docs/postgresql.md must hold the role set-up block"
    return m.group(1)


@pytest.fixture
def app_role(pg_url: str) -> Iterator[str]:
    """The documented service role (a name of this test's own: roles are shared by the whole server); its URL."""
    role = f"vt_{os.getpid()}_app{next(_roles)}"
    db = make_url(pg_url).database
    sql = role_setup_sql().replace("veriros_app", role).replace("DATABASE veriros", f'DATABASE "{db}"')
    with connect(pg_url) as conn:
        conn.execute(sql)
    try:
        yield make_url(pg_url).set(username=role).render_as_string(hide_password=False)
    finally:
        with connect(pg_url) as conn:
            conn.execute(f'SELECT pg_terminate_backend(pid) FROM pg_stat_activity WHERE usename = \'{role}\'')
            conn.execute(f'DROP OWNED BY "{role}"')
            conn.execute(f'DROP ROLE "{role}"')


def post(cl: httpx.Client, path: str, body: bytes) -> httpx.Response:
    return cl.post(path, content=body, headers={"Content-Type": "application/json"})


def wait_evaluated(anyone: httpx.Client, cert_id: str, seq: int, timeout: float = 60) -> dict[str, Any]:
    deadline = time.monotonic() + timeout
    while True:
        st: dict[str, Any] = anyone.get(f"/v1/certificates/{cert_id}/status").json()
        if st["evaluated_through"] >= seq:
            return st
        assert time.monotonic() < deadline, f"not evaluated through {seq}: {st}"
        time.sleep(0.05)


def assert_applied_once(auditor: httpx.Client, cert: dict[str, Any]) -> str:
    """The certificate's status entries are exactly the policy folded over its evidence, in ledger order."""
    evidence = [jsonio.loads(ln) for ln in auditor.get(f"/v1/certificates/{cert['id']}/evidence").text.splitlines()]
    entries = [json.loads(ln) for ln in
               auditor.get("/v1/ledger/entries", params={"from": 1, "limit": 100000}).text.splitlines()]
    final, want = expected_transitions(cert, evidence)
    got = [(e["body"]["cause"]["seq"], e["body"]["status"], e["body"]["reason"], e["body"]["property_id"])
           for e in entries if e["kind"] in ("status", "revocation") and e["certificate_id"] == cert["id"]]
    assert got == want, "status changes must be applied exactly once, in ledger order"
    return final


def test_serve_runs_as_the_documented_role_which_cannot_update_or_delete_the_ledger(
        tmp_path: Path, pg_url: str, app_role: str) -> None:
    srv = Server(tmp_path / "ca", env={"VERIROS_DB_URL": app_role}).start()
    try:
        with srv.client(srv.token("fleet")) as fleet, srv.client(srv.token("robot", "r1")) as robot, \
                srv.client(srv.token("auditor")) as auditor, srv.client() as anyone:
            cert = admit(fleet, "r1", policy={"k": 3, "delta_rev_s": 10**6})
            for b in range(3):
                r = post(robot, f"/v1/certificates/{cert['id']}/evidence", batch(cert, b))
                assert r.status_code == 202, r.text
            again = post(robot, f"/v1/certificates/{cert['id']}/evidence", batch(cert, 1))
            assert again.status_code == 202 and again.json()["accepted"] == 0
            assert again.json()["duplicates"] == BATCH
            wait_evaluated(anyone, cert["id"], again.json()["ledger_head"]["seq"])
            assert anyone.get(f"/v1/certificates/{cert['id']}/status").json()["status"] == assert_applied_once(
                auditor, cert)
            assert fleet.post(f"/v1/certificates/{cert['id']}/revoke").status_code == 200
            revoked = anyone.get("/v1/revocations", params={"since": 0}).json()["revocations"]
            assert [r["certificate_id"] for r in revoked] == [cert["id"]]
            assert anyone.get("/readyz").status_code == 200
            assert auditor.get("/v1/ledger/verify").json()["ok"] is True
        verify = srv.cli("ledger", "verify", "--data-dir", str(srv.data_dir), "--db-url", app_role)
        assert verify.returncode == 0, verify.stdout + verify.stderr
        assert json.loads(verify.stdout)["ok"] is True
    finally:
        srv.stop()
    assert "Traceback" not in srv.log_path.read_text()

    with connect(app_role) as conn:
        for stmt in ("UPDATE ledger_entries SET body = '{}' WHERE seq = 2", "DELETE FROM ledger_entries",
                     "DELETE FROM evidence_index", "UPDATE evidence_index SET ledger_seq = 1",
                     "TRUNCATE ledger_entries", "DELETE FROM tlog_checkpoints",
                     "DROP TRIGGER ledger_entries_no_update ON ledger_entries"):
            with pytest.raises(psycopg.errors.InsufficientPrivilege):
                conn.execute(stmt)
    with connect(pg_url) as owner:  # the owner is stopped by the triggers instead
        with pytest.raises(psycopg.errors.RaiseException, match="append-only: UPDATE refused"):
            owner.execute("UPDATE ledger_entries SET body = '{}' WHERE seq = 2")
        with pytest.raises(psycopg.errors.RaiseException, match="append-only: DELETE refused"):
            owner.execute("DELETE FROM evidence_index")
        # Past the head: the chain trigger; a seq already stored: the primary key (the trigger runs after the
        # statement's rows, migration 0007).
        with pytest.raises(psycopg.errors.RaiseException, match="must extend the chain head"):
            owner.execute("INSERT INTO ledger_entries (seq, kind, body, recorded_at, prev_hash, hash) "
                          "SELECT MAX(seq) + 2, 'evidence', '{}', 'x', 'x', 'x' FROM ledger_entries")
        with pytest.raises(psycopg.errors.UniqueViolation):
            owner.execute("INSERT INTO ledger_entries (seq, kind, body, recorded_at, prev_hash, hash) "
                          "VALUES (1, 'evidence', '{}', 'x', 'x', 'x')")


def lease_holder_pid(url: str) -> int | None:
    with connect(url) as conn:
        row = conn.execute("SELECT holder, lease_until FROM policy_worker WHERE id = 1").fetchone()
    return int(row[0].split(":")[1]) if row and row[0] else None


def test_two_workers_share_one_database_one_active_and_a_sigkill_loses_and_duplicates_nothing(
        tmp_path: Path, pg_url: str) -> None:
    srv = Server(tmp_path / "ca", env={"VERIROS_DB_URL": pg_url}).start("--no-worker")
    workers: list[subprocess.Popen[bytes]] = []
    try:
        for i in range(2):
            logf = open(tmp_path / f"worker{i}.log", "wb")
            workers.append(subprocess.Popen([VERIROS, "worker", "--data-dir", str(tmp_path / f"w{i}"),
                                             "--db-url", pg_url], stdout=logf, stderr=subprocess.STDOUT))
            logf.close()
        with srv.client(srv.token("fleet")) as fleet, srv.client(srv.token("auditor")) as auditor, \
                srv.client() as anyone:
            certs = [admit(fleet, f"r{i}", policy={"k": 3, "delta_rev_s": 10**6}) for i in range(2)]
            robots = [srv.client(srv.token("robot", f"r{i}")) for i in range(2)]

            def send(batches: range) -> int:
                head = 0
                for b in batches:
                    for cert, robot in zip(certs, robots):
                        r = post(robot, f"/v1/certificates/{cert['id']}/evidence", batch(cert, b))
                        assert r.status_code == 202, r.text
                        head = max(head, r.json()["ledger_head"]["seq"])
                return head

            wait_evaluated(anyone, certs[0]["id"], send(range(0, 4)))
            active = lease_holder_pid(pg_url)
            pids = [w.pid for w in workers]
            assert active in pids, f"the lease holder {active} should be one of the workers {pids}"
            standby = next(w for w in workers if w.pid != active)
            assert standby.poll() is None, "the standby worker waits, it does not exit"
            time.sleep(1)  # the standby keeps polling the lease and leaves it alone
            assert lease_holder_pid(pg_url) == active

            killed = next(w for w in workers if w.pid == active)
            killed.send_signal(signal.SIGKILL)
            killed.wait(30)
            head = send(range(4, 10))
            wait_evaluated(anyone, certs[1]["id"], head)
            assert lease_holder_pid(pg_url) == standby.pid, "the standby should have taken the lease over"
            for cert in certs:
                assert anyone.get(f"/v1/certificates/{cert['id']}/status").json()["status"] == assert_applied_once(
                    auditor, cert)
            assert auditor.get("/v1/ledger/verify").json()["ok"] is True
            for robot in robots:
                robot.close()
    finally:
        for w in workers:
            if w.poll() is None:
                w.terminate()
                try:
                    w.wait(15)
                except subprocess.TimeoutExpired:
                    w.kill()
                    w.wait()
        srv.stop()


@pytest.mark.parametrize("db_backend", ["postgresql"], indirect=True)
def test_a_held_write_lock_and_dropped_connections_answer_503_never_500(
        client: TestClient, auth: Any, settings: Any) -> None:
    fleet, robot = auth("fleet"), auth("robot", "r1")
    r = client.post("/v1/admissions", content=json.dumps(
        {"robot_id": "r1", "jobs": [{"id": "leg-1", "release": 0, "wcet": 1, "deadline": 10}]}),
        headers={**fleet, "Content-Type": "application/json"})
    assert r.status_code == 201, r.text
    cert = r.json()["certificate"]
    url = f"/v1/certificates/{cert['id']}/evidence"
    headers = {**robot, "Content-Type": "application/json"}

    holder = connect(settings.database_url)  # another process's writer, stuck inside its transaction
    try:
        holder.execute("SELECT pg_advisory_lock(%s)", (PG_WRITE_LOCK,))
        r = client.post(url, content=batch(cert, 0), headers=headers)
        assert r.status_code == 503, r.text
        assert r.json()["error"]["code"] == "storage_unavailable"
        assert r.headers["Retry-After"]
    finally:
        holder.close()
    r = client.post(url, content=batch(cert, 0), headers=headers)
    assert r.status_code == 202, r.text

    # The server drops every connection (a restart, a failover): answers are 503 or fine, and the pools recover.
    with connect(settings.database_url) as admin:
        admin.execute("SELECT pg_terminate_backend(pid) FROM pg_stat_activity "
                      "WHERE datname = current_database() AND pid <> pg_backend_pid()")
    seen = []
    for b in range(1, 6):
        for resp in (client.post(url, content=batch(cert, b), headers=headers),
                     client.get(f"/v1/certificates/{cert['id']}/status"), client.get("/readyz")):
            assert resp.status_code in (200, 202, 503), resp.text
            if resp.status_code == 503 and resp.request.url.path != "/readyz":
                assert resp.headers["Retry-After"]
            seen.append(resp.status_code)
    assert seen[-3:] == [202, 200, 200], f"the pools should have recovered: {seen}"


def test_concurrent_appends_from_two_processes_never_fork_the_chain(tmp_path: Path, pg_url: str) -> None:
    """Two API processes on one database, robots posting to both at once: one unbroken chain, every 202
    stored once, and a tuple retried against the other process is a duplicate there."""
    a = Server(tmp_path / "a", env={"VERIROS_DB_URL": pg_url}).start("--no-worker")
    b = Server(tmp_path / "b", env={"VERIROS_DB_URL": pg_url})
    try:
        # Both processes sign with the same CA key (docs/postgresql.md): b gets a's key store.
        b.data_dir.mkdir(mode=0o700)
        shutil.copytree(a.data_dir / "keys", b.data_dir / "keys")
        b.start("--no-worker")
        fleet = a.client(a.token("fleet"))
        certs = [admit(fleet, f"r{i}") for i in range(4)]
        tokens = [a.token("robot", f"r{i}") for i in range(4)]
        errors: list[str] = []

        def robot(i: int) -> None:
            with a.client(tokens[i]) as ca, b.client(tokens[i]) as cb:
                for n in range(6):
                    for cl in (ca, cb) if n % 2 else (cb, ca):  # the same batch to both: the second is a retry
                        r = post(cl, f"/v1/certificates/{certs[i]['id']}/evidence", batch(certs[i], n))
                        if r.status_code != 202:
                            errors.append(r.text)

        threads = [threading.Thread(target=robot, args=(i,)) for i in range(4)]
        for t in threads:
            t.start()
        for t in threads:
            t.join(120)
        assert errors == []
        with a.client(a.token("auditor")) as auditor:
            assert auditor.get("/v1/ledger/verify").json() == {"ok": True, "entries": 4 + 4 * 6 * BATCH,
                                                               "first_bad_seq": None}
            for cert in certs:
                lines = auditor.get(f"/v1/certificates/{cert['id']}/evidence").text.splitlines()
                assert sorted(json.loads(ln)["seq"] for ln in lines) == list(range(6 * BATCH))
        fleet.close()
    finally:
        a.stop()
        b.stop()
