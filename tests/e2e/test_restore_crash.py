"""Restores and local users: a database older than the signed high-water mark refuses to start (unless the
restore is declared), and the data directory is 0700 with 0600 files whatever the umask."""

from __future__ import annotations

import json
import os
import shutil
import stat
import subprocess
from pathlib import Path

import httpx

from tests.e2e.conftest import VERIROS, Server, free_port

MISSION = {"robot_id": "amr-1", "jobs": [{"id": "leg-1", "release": 0, "wcet": 1, "deadline": 10}]}
DB_FILES = ("veriros.db", "veriros.db-wal", "veriros.db-shm")


def admit(client: httpx.Client) -> dict[str, object]:
    r = client.post("/v1/admissions", content=json.dumps(MISSION), headers={"Content-Type": "application/json"})
    assert r.status_code == 201, r.text
    cert: dict[str, object] = r.json()["certificate"]
    return cert


def serve_once(data: Path, *extra: str) -> subprocess.CompletedProcess[str]:
    """A `veriros serve` expected to refuse at start (bounded by the timeout if it does not)."""
    return subprocess.run([VERIROS, "serve", "--port", str(free_port()), "--data-dir", str(data), *extra],
                          capture_output=True, text=True, timeout=60)


def test_a_database_restored_from_an_older_copy_refuses_to_start(tmp_path: Path) -> None:
    srv = Server(tmp_path / "ca").start()
    try:
        fleet = srv.token("fleet")
        with srv.client(fleet) as f:
            admit(f)
        srv.stop()
        old = tmp_path / "old-copy"
        old.mkdir()
        for name in DB_FILES:
            if (srv.data_dir / name).exists():
                shutil.copy2(srv.data_dir / name, old / name)
        srv.start()
        with srv.client(fleet) as f, srv.client() as anon:
            cert = admit(f)
            assert f.post(f"/v1/certificates/{cert['id']}/revoke", json={"comment": "x"}).status_code == 200
            head_before = anon.get("/v1/revocations").json()
        srv.stop()
        for name in DB_FILES:
            (srv.data_dir / name).unlink(missing_ok=True)
            if (old / name).exists():
                shutil.copy2(old / name, srv.data_dir / name)
        out = serve_once(srv.data_dir)
        assert out.returncode == 1, out.stderr[-2000:]
        assert "behind the signed high-water mark" in out.stderr and "--accept-rollback" in out.stderr
        assert "Traceback" not in out.stderr
        srv.start("--accept-rollback")  # a deliberate restore: starts, and says so in its log
        with srv.client() as anon:
            assert anon.get("/healthz").status_code == 200
            assert anon.get("/v1/revocations").json()["revocations"] != head_before["revocations"]
        assert "accepting a rollback" in srv.log_path.read_text()
        srv.stop()
        srv.start()  # the mark was re-based: an ordinary start works again
    finally:
        srv.stop()


def test_a_rewritten_high_water_mark_refuses_to_start(tmp_path: Path) -> None:
    srv = Server(tmp_path / "ca").start()
    srv.stop()
    mark = srv.data_dir / "highwater.jws"
    head, body, sig = mark.read_text().strip().split(".")
    mark.write_text(".".join([head, body, sig[:-4] + ("AAAA" if sig[-4:] != "AAAA" else "BBBB")]) + "\n")
    out = serve_once(srv.data_dir)
    assert out.returncode == 1 and "does not verify" in out.stderr, out.stderr[-2000:]


def test_modes_are_0700_and_0600_even_under_umask_000(tmp_path: Path) -> None:
    old = os.umask(0)
    try:
        srv = Server(tmp_path / "fresh" / "ca")
        srv.data_dir.parent.mkdir()
        srv.start()
        srv.token("fleet")
    finally:
        os.umask(old)
    try:
        mode = lambda p: stat.S_IMODE(p.stat().st_mode)  # noqa: E731
        assert mode(srv.data_dir) == 0o700 and mode(srv.data_dir / "keys") == 0o700
        for name in (*DB_FILES, "highwater.jws"):
            assert mode(srv.data_dir / name) == 0o600, name
        for pem in (srv.data_dir / "keys").glob("*.pem"):
            assert mode(pem) == 0o600
    finally:
        srv.stop()


def test_a_data_or_keys_directory_writable_by_others_is_refused(tmp_path: Path) -> None:
    srv = Server(tmp_path / "ca").start()
    srv.stop()
    os.chmod(srv.data_dir, 0o777)
    out = serve_once(srv.data_dir)
    assert out.returncode == 1 and "writable by group or others" in out.stderr, out.stderr[-2000:]
    os.chmod(srv.data_dir, 0o700)
    os.chmod(srv.data_dir / "keys", 0o770)
    out = serve_once(srv.data_dir)
    assert out.returncode == 1 and "writable by group or others" in out.stderr, out.stderr[-2000:]
    os.chmod(srv.data_dir / "keys", 0o700)
    os.chmod(srv.data_dir, 0o755)  # only readable by others: tightened, with a warning
    srv.start()
    srv.stop()
    assert stat.S_IMODE(srv.data_dir.stat().st_mode) == 0o700
