"""Storage faults: a read-only or full database gives 503 `storage_unavailable`, never a 500 or a broken ledger,
and the service recovers by itself once the fault is gone.

Three ways to make the fault, all real SQLite errors on the app's own engines:

* read-only: a second app opened on the same database through a `mode=ro` URI (SQLITE_READONLY), and the
  running app's connections switched to `PRAGMA query_only` and back (the fault appears and goes away live);
* full disk, portable: `PRAGMA max_page_count` pinned to the current size (SQLITE_FULL);
* full disk, real: the data directory on a small tmpfs filled to the last byte (ENOSPC). This needs root and
  `mount`; without them it is skipped with the reason.
"""

from __future__ import annotations

import json
import os
import shutil
import subprocess
import sys
from collections.abc import Callable, Iterator
from contextlib import contextmanager
from pathlib import Path
from typing import Any

import pytest
from fastapi.testclient import TestClient
from sqlalchemy import event
from sqlalchemy.engine import Engine
from sqlmodel import Session

from app.auth import create_token
from app.config import Settings
from app.main import create_app
from tests.conftest import CASES
from tests.security.support import admit, error_shape_ok, leg_tuple, post_json

ROBOT = CASES["A"]["request"]["robot_id"]
VERIROS = str(Path(sys.executable).with_name("veriros"))


class Ledger:
    """Everything the service answered 2xx for, to check later that it is all still there."""

    def __init__(self) -> None:
        self.certs: list[str] = []
        self.tuples: dict[str, set[int]] = {}

    def admitted(self, cert_id: str) -> None:
        self.certs.append(cert_id)

    def accepted(self, cert_id: str, seqs: list[int]) -> None:
        self.tuples.setdefault(cert_id, set()).update(seqs)


def storage_503(r: Any) -> None:
    assert r.status_code == 503, (r.status_code, r.text[:300])
    assert error_shape_ok(r)
    err = r.json()["error"]
    assert err["code"] == "storage_unavailable"
    assert "storage unavailable" in err["message"]


def check_durable(client: TestClient, fleet: dict[str, str], auditor: dict[str, str], seen: Ledger) -> None:
    """Every 201 is a certificate, every 202'd seq is in its evidence stream, and the chain verifies."""
    for cid in seen.certs:
        assert client.get(f"/v1/certificates/{cid}", headers=fleet).status_code == 200, cid
    for cid, seqs in seen.tuples.items():
        lines = client.get(f"/v1/certificates/{cid}/evidence", headers=auditor).text.splitlines()
        stored = {json.loads(line)["seq"] for line in lines}
        assert seqs <= stored, f"acknowledged tuples lost: {sorted(seqs - stored)[:10]}"
    v = client.get("/v1/ledger/verify", headers=auditor).json()
    assert v["ok"] is True and v["first_bad_seq"] is None, v


def wait_evaluated(client: TestClient, cert_id: str, seq: int, timeout: float = 20) -> dict[str, Any]:
    """The status once the app's worker has applied the ledger up to `seq` (after any retried pass)."""
    assert client.app.state.worker.wait_for(seq, timeout)  # type: ignore[attr-defined]
    st: dict[str, Any] = client.get(f"/v1/certificates/{cert_id}/status").json()
    assert st.get("evaluated_through", -1) >= seq, st
    return st


@contextmanager
def pragma_on_every_connection(engine: Engine, sql: str) -> Iterator[None]:
    """Run `sql` on every (new) connection of `engine` while inside; pooled connections are recycled both ways."""
    def on_connect(dbapi_conn: Any, _record: Any) -> None:
        cur = dbapi_conn.cursor()
        cur.execute(sql)
        cur.close()

    event.listen(engine, "connect", on_connect)
    engine.dispose()
    try:
        yield
    finally:
        event.remove(engine, "connect", on_connect)
        engine.dispose()


def test_a_read_only_database_answers_503_and_keeps_serving_reads(client: TestClient, auth: Callable[..., Any],
                                                                  settings: Settings, tmp_path: Path) -> None:
    fleet, auditor, robot = auth("fleet"), auth("auditor"), auth("robot", ROBOT)
    cert = admit(client, fleet, CASES["A"]["request"])
    assert post_json(client, f"/v1/certificates/{cert['id']}/evidence", {"tuples": [leg_tuple(cert, 1)]},
                     robot).status_code == 202
    db = (settings.data_dir / "veriros.db").resolve()
    ro = Settings(data_dir=settings.data_dir, db_url=f"sqlite:///file:{db}?mode=ro&uri=true")
    with TestClient(create_app(ro, run_worker=False), base_url="http://127.0.0.1",
                    raise_server_exceptions=False) as c:
        storage_503(post_json(c, "/v1/admissions", CASES["A"]["request"], fleet))
        storage_503(post_json(c, f"/v1/certificates/{cert['id']}/evidence", {"tuples": [leg_tuple(cert, 2)]},
                              robot))
        storage_503(post_json(c, f"/v1/certificates/{cert['id']}/revoke", {}, fleet))
        assert "readonly" in post_json(c, "/v1/admissions", CASES["A"]["request"], fleet).json()["error"]["message"]
        # reads still work: certificates, status, the ledger
        assert c.get(f"/v1/certificates/{cert['id']}", headers=fleet).status_code == 200
        assert c.get(f"/v1/certificates/{cert['id']}/status").json()["status"] == "valid"
        assert c.get("/v1/ledger/verify", headers=auditor).json()["ok"] is True
    seen = Ledger()
    seen.admitted(cert["id"])
    seen.accepted(cert["id"], [1])
    check_durable(client, fleet, auditor, seen)


def test_a_database_that_turns_read_only_while_serving_recovers_when_it_turns_back(
        client: TestClient, auth: Callable[..., Any]) -> None:
    fleet, auditor, robot = auth("fleet"), auth("auditor"), auth("robot", ROBOT)
    api = TestClient(client.app, base_url="http://127.0.0.1", raise_server_exceptions=False)
    cert = admit(api, fleet, CASES["A"]["request"])
    seen = Ledger()
    seen.admitted(cert["id"])
    engine: Engine = client.app.state.engine  # type: ignore[attr-defined]
    with pragma_on_every_connection(engine, "PRAGMA query_only = ON"):
        for i in range(3):
            storage_503(post_json(api, "/v1/admissions", CASES["A"]["request"], fleet))
            storage_503(post_json(api, f"/v1/certificates/{cert['id']}/evidence",
                                  {"tuples": [leg_tuple(cert, 10 + i)]}, robot))
        assert api.get(f"/v1/certificates/{cert['id']}/status").status_code == 200
    # the fault is gone: the same requests now succeed, and the worker catches up
    seen.admitted(admit(api, fleet, CASES["A"]["request"])["id"])
    r = post_json(api, f"/v1/certificates/{cert['id']}/evidence", {"tuples": [leg_tuple(cert, 10)]}, robot)
    assert r.status_code == 202, r.text
    seen.accepted(cert["id"], [10])
    wait_evaluated(api, cert["id"], r.json()["ledger_head"]["seq"])
    check_durable(api, fleet, auditor, seen)


def test_a_full_database_answers_503_and_recovers_when_space_returns(client: TestClient,
                                                                     auth: Callable[..., Any]) -> None:
    """SQLITE_FULL via `max_page_count`: works anywhere, no privileges needed."""
    fleet, auditor, robot = auth("fleet"), auth("auditor"), auth("robot", ROBOT)
    api = TestClient(client.app, base_url="http://127.0.0.1", raise_server_exceptions=False)
    engine: Engine = client.app.state.engine  # type: ignore[attr-defined]
    cert = admit(api, fleet, CASES["A"]["request"])
    seen = Ledger()
    seen.admitted(cert["id"])
    with engine.connect() as conn:
        pages = conn.exec_driver_sql("PRAGMA page_count").scalar()
    full = 0
    with pragma_on_every_connection(engine, f"PRAGMA max_page_count = {pages}"):
        seq = 100
        for _ in range(60):
            r = post_json(api, "/v1/admissions", CASES["A"]["request"], fleet)
            if r.status_code == 201:
                seen.admitted(r.json()["certificate"]["id"])
            else:
                storage_503(r)
                assert "full" in r.json()["error"]["message"]
                full += 1
            batch = [leg_tuple(cert, seq + k, diag={"pad": "x" * 2000}) for k in range(20)]
            r = post_json(api, f"/v1/certificates/{cert['id']}/evidence", {"tuples": batch}, robot)
            if r.status_code == 202:
                seen.accepted(cert["id"], [t["seq"] for t in batch])
            else:
                storage_503(r)
                full += 1
            seq += 20
        assert full > 0, "the database never filled up; the test proved nothing"
        assert api.get(f"/v1/certificates/{cert['id']}/status").status_code == 200
    check_durable(api, fleet, auditor, seen)
    r = post_json(api, f"/v1/certificates/{cert['id']}/evidence", {"tuples": [leg_tuple(cert, 1)]}, robot)
    assert r.status_code == 202, r.text
    seen.admitted(admit(api, fleet, CASES["A"]["request"])["id"])
    wait_evaluated(api, cert["id"], r.json()["ledger_head"]["seq"])
    check_durable(api, fleet, auditor, seen)


# ---------------------------------------------------------------------------------------------------- tmpfs


def _can_mount() -> str | None:
    """None when a tmpfs can be mounted here, else the reason it cannot."""
    if os.geteuid() != 0:
        return "needs root to mount a small tmpfs"
    if shutil.which("mount") is None or shutil.which("umount") is None:
        return "mount/umount not installed"
    return None


@pytest.fixture
def tiny_fs(tmp_path: Path) -> Iterator[Path]:
    reason = _can_mount()
    if reason:
        pytest.skip(reason)
    mnt = tmp_path / "tiny"
    mnt.mkdir()
    r = subprocess.run(["mount", "-t", "tmpfs", "-o", "size=24m,mode=0700", "tmpfs", str(mnt)],
                       capture_output=True, text=True)
    if r.returncode != 0:
        pytest.skip(f"cannot mount a tmpfs here: {r.stderr.strip()}")
    try:
        yield mnt
    finally:
        subprocess.run(["umount", "-l", str(mnt)], capture_output=True)


def fill(path: Path) -> Path:
    """Write a filler file until the filesystem has no byte left (1 MiB steps, then 4 KiB, then single bytes)."""
    filler = path / "filler"
    fd = os.open(filler, os.O_WRONLY | os.O_CREAT | os.O_TRUNC, 0o600)
    try:
        for step in (1 << 20, 4096, 1):
            block = b"\0" * step
            while True:
                try:
                    if os.write(fd, block) < step:
                        break
                except OSError:
                    break
    finally:
        os.close(fd)
    return filler


def test_a_real_full_disk_answers_503_and_recovers_when_space_returns(tiny_fs: Path) -> None:
    settings = Settings(data_dir=tiny_fs / "data")
    app = create_app(settings)
    with TestClient(app, base_url="http://127.0.0.1") as boot:
        api = TestClient(boot.app, base_url="http://127.0.0.1", raise_server_exceptions=False)
        with Session(app.state.engine) as s:
            fleet = {"Authorization": f"Bearer {create_token(s, 'fleet')[0]}"}
            auditor = {"Authorization": f"Bearer {create_token(s, 'auditor')[0]}"}
            robot = {"Authorization": f"Bearer {create_token(s, 'robot', ROBOT)[0]}"}
        cert = admit(api, fleet, CASES["A"]["request"])
        seen = Ledger()
        seen.admitted(cert["id"])
        filler = fill(tiny_fs)
        full, seq = 0, 1000
        for _ in range(200):
            r = post_json(api, "/v1/admissions", CASES["A"]["request"], fleet)
            if r.status_code == 201:
                seen.admitted(r.json()["certificate"]["id"])
            else:
                storage_503(r)
                full += 1
            batch = [leg_tuple(cert, seq + k, diag={"pad": "y" * 3000}) for k in range(50)]
            r = post_json(api, f"/v1/certificates/{cert['id']}/evidence", {"tuples": batch}, robot)
            if r.status_code == 202:
                seen.accepted(cert["id"], [t["seq"] for t in batch])
            else:
                storage_503(r)
                assert "full" in r.json()["error"]["message"], r.text
                full += 1
            seq += 50
            if full >= 6:
                break
        assert full >= 6, "the disk never filled up; the test proved nothing"
        assert api.get(f"/v1/certificates/{cert['id']}/status").status_code == 200
        assert api.get("/healthz").status_code == 200
        filler.unlink()  # space returns; the worker retries its failed pass by itself (wait_evaluated below)
        r = post_json(api, f"/v1/certificates/{cert['id']}/evidence", {"tuples": [leg_tuple(cert, 1)]}, robot)
        assert r.status_code == 202, r.text
        seen.admitted(admit(api, fleet, CASES["A"]["request"])["id"])
        wait_evaluated(api, cert["id"], r.json()["ledger_head"]["seq"])
        check_durable(api, fleet, auditor, seen)
    out = subprocess.run([VERIROS, "ledger", "verify", "--data-dir", str(settings.data_dir)], capture_output=True,
                         text=True, timeout=120)
    assert out.returncode == 0 and '"ok": true' in out.stdout, out.stdout + out.stderr
