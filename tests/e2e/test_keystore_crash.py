"""SIGKILL of a key-store writer at every file-system step (first start and rotation): the next start
recovers or refuses with a clear message, and no temporary file holding key material is left behind.

Each run (a fork of one child, `tests/support/killpoints.py`) counts the calls that change the key directory
(open, write, fsync, rename, unlink, mkdir, chmod) and SIGKILLs itself just before call N, for every N up to
the number a full run makes.
"""

from __future__ import annotations

import base64
import json
import os
import shutil
import signal
import subprocess
from collections.abc import Iterator
from pathlib import Path

import httpx
import pytest

from app.certs.jws import TYP_LEDGER_HEAD, sign, verify_jws
from app.certs.keys import KeyStore
from tests.e2e.conftest import VERIROS, Server, free_port
from tests.support.killpoints import fork_each

CHILD = r"""
import os, signal
from pathlib import Path

from app.certs.keys import KeyStore

count = 0

def run(limit):
    def counted(fn):
        def wrapper(*a, **kw):
            global count
            count += 1
            if count > limit:
                os.kill(os.getpid(), signal.SIGKILL)
            return fn(*a, **kw)
        return wrapper

    data, what = Path(ARGS[0].format(limit)), ARGS[1]
    ks = KeyStore(data)
    if what == "rotate":
        ks.ensure()
    for name in ("open", "write", "fsync", "replace", "rename", "unlink", "mkdir", "chmod", "fchmod"):
        setattr(os, name, counted(getattr(os, name)))
    Path.unlink = counted(Path.unlink)
    Path.mkdir = counted(Path.mkdir)
    if what == "rotate":
        ks.rotate()
    else:
        ks.ensure()
    return count
"""


def stray_key_material(keys: Path) -> list[str]:
    """Files other than <kid>.pem that hold a private key."""
    return [p.name for p in keys.iterdir()
            if not p.name.endswith(".pem") and b"PRIVATE KEY" in p.read_bytes()] if keys.exists() else []


@pytest.mark.parametrize("what", ["first-start", "rotate"])
def test_a_kill_at_any_step_leaves_a_key_store_that_starts(tmp_path: Path, what: str) -> None:
    full = 10**9
    code, ran = fork_each(CHILD, [full], str(tmp_path / "kill{}"), what)[full]
    assert code == 0
    steps = int(ran)
    assert steps >= 8
    before: dict[int, str] = {}
    old_tokens: dict[int, str] = {}
    if what == "rotate":  # the key that signed before each rotation, made by an uninterrupted start
        for limit in range(steps):
            data = tmp_path / f"kill{limit}"
            before[limit] = KeyStore(data).ensure()
            old_tokens[limit] = sign({"seq": 1, "hash": "0" * 64}, typ=TYP_LEDGER_HEAD, keystore=KeyStore(data))
    runs = fork_each(CHILD, list(range(steps)), str(tmp_path / "kill{}"), what)
    for limit in range(steps):
        data = tmp_path / f"kill{limit}"
        assert runs[limit] == (-signal.SIGKILL, "-"), limit
        restarted = KeyStore(data)
        kid = restarted.ensure()  # recovers: never a refusal after a crash of our own writer
        assert stray_key_material(data / "keys") == [], f"killed at step {limit + 1} of {steps}"
        assert not [p for p in (data / "keys").iterdir() if p.name.endswith(".tmp")]
        jwks = restarted.jwks()
        assert kid in {k["kid"] for k in jwks["keys"]}
        if what == "rotate":
            assert before[limit] in {k["kid"] for k in jwks["keys"]}
            assert verify_jws(old_tokens[limit], jwks, typ=TYP_LEDGER_HEAD)["seq"] == 1
        token = sign({"seq": 2, "hash": "1" * 64}, typ=TYP_LEDGER_HEAD, keystore=restarted)
        assert verify_jws(token, jwks, typ=TYP_LEDGER_HEAD)["seq"] == 2
        # and the CLI's rotation works on it afterwards
        assert KeyStore(data).rotate() != kid


# ---------------------------------------------------------------------------------------------------- real serve

MISSION = {"robot_id": "amr-1", "jobs": [{"id": "leg-1", "release": 0, "wcet": 1, "deadline": 10}]}


@pytest.fixture
def server(tmp_path: Path) -> Iterator[Server]:
    """A server of this test's own: these tests swap, corrupt and delete its keys, or stop it."""
    srv = Server(tmp_path / "ca").start()
    try:
        yield srv
    finally:
        srv.stop()


def admit(client: httpx.Client) -> httpx.Response:
    return client.post("/v1/admissions", content=json.dumps(MISSION), headers={"Content-Type": "application/json"})


def test_a_keys_directory_swapped_under_a_running_ca_is_an_alarm_not_a_new_trust_root(server: Server,
                                                                                     tmp_path: Path) -> None:
    fleet = server.token("fleet")
    with server.client(fleet) as f, server.client() as anon:
        cert = admit(f).json()["certificate"]
        before = anon.get("/.well-known/jwks.json").json()
        evil = KeyStore(tmp_path / "attacker")
        evil.ensure()
        keys = server.data_dir / "keys"
        keys.rename(server.data_dir / "keys.moved")  # the finding's `mv keys keys.moved; mkdir keys; cp ...`
        shutil.copytree(evil.keys_dir, keys)
        os.chmod(keys, 0o700)
        r = admit(f)
        assert r.status_code == 503 and r.json()["error"]["code"] == "key_store_error", r.text
        assert str(server.data_dir) not in r.text and "Retry-After" in r.headers
        for path in (f"/v1/certificates/{cert['id']}/status", "/v1/revocations"):
            bad = anon.get(path)
            assert bad.status_code == 503 and str(server.data_dir) not in bad.text, (path, bad.text)
        health = anon.get("/healthz")
        assert health.status_code == 503 and "replaced" in health.json()["error"]["message"]
        assert anon.get("/.well-known/jwks.json").json() == before  # never the attacker's key
        # The operator puts the directory back: the CA heals without a restart.
        shutil.rmtree(keys)
        (server.data_dir / "keys.moved").rename(keys)
        assert anon.get("/healthz").status_code == 200
        assert admit(f).status_code == 201
    assert "signing key store alarm" in server.log_path.read_text()


def test_corrupt_current_is_503_without_paths_and_deleted_keys_refuse_a_restart(server: Server) -> None:
    fleet = server.token("fleet")
    with server.client(fleet) as f, server.client() as anon:
        cert = admit(f).json()["certificate"]
        current = server.data_dir / "keys" / "CURRENT"
        good = current.read_text()
        current.write_text("not a kid\n")
        r = anon.get(f"/v1/certificates/{cert['id']}/status")
        assert r.status_code == 503 and "/" + server.data_dir.name not in r.text, r.text
        assert anon.get("/healthz").status_code == 503
        assert len(anon.get("/.well-known/jwks.json").json()["keys"]) == 1
        current.write_text(good)
        assert anon.get(f"/v1/certificates/{cert['id']}/status").status_code == 200
    server.stop()
    shutil.rmtree(server.data_dir / "keys")
    out = subprocess.run([VERIROS, "serve", "--port", str(free_port()), "--data-dir", str(server.data_dir)],
                         capture_output=True, text=True, timeout=60)
    assert out.returncode == 1, out.stderr
    assert "refusing to start" in out.stderr and "already holds certificates" in out.stderr
    assert "Traceback" not in out.stderr
    assert not (server.data_dir / "keys").exists() or not list((server.data_dir / "keys").glob("*.pem"))


def test_keys_rotate_cli_schedules_by_default_and_now_signs_at_once(server: Server) -> None:
    fleet = server.token("fleet")
    with server.client(fleet) as f, server.client() as anon:
        kid0 = anon.get("/.well-known/jwks.json").json()["keys"][0]["kid"]
        out = server.cli("keys", "rotate", "--data-dir", str(server.data_dir))
        assert out.returncode == 0 and "signs from" in out.stdout, out.stderr
        kids = {k["kid"] for k in anon.get("/.well-known/jwks.json").json()["keys"]}
        assert len(kids) == 2 and kid0 in kids  # published now ...
        assert header_kid(admit(f).json()["certificate"]["jws"]) == kid0  # ... but not signing yet
        again = server.cli("keys", "rotate", "--data-dir", str(server.data_dir))
        assert again.returncode == 1 and "already scheduled" in again.stderr and "Traceback" not in again.stderr
        now = server.cli("keys", "rotate", "--now", "--data-dir", str(server.data_dir))
        assert now.returncode == 0, now.stderr
        new = header_kid(admit(f).json()["certificate"]["jws"])
        assert new not in (kid0,) and new in {k["kid"] for k in anon.get("/.well-known/jwks.json").json()["keys"]}


def header_kid(token: str) -> str:
    head = token.split(".")[0]
    kid: str = json.loads(base64.urlsafe_b64decode(head + "=" * (-len(head) % 4)))["kid"]
    return kid
