"""`serve --tls-cert/--tls-key` with a real TLS client, and the restore drill: back up under load, restore
into a new directory, `ledger verify` clean, the same statuses and a ledger that is a prefix of the live one."""

from __future__ import annotations

import datetime as dt
import ipaddress
import json
import ssl
import subprocess
import threading
import time
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import httpx
import pytest
from cryptography import x509
from cryptography.hazmat.primitives import hashes, serialization
from cryptography.hazmat.primitives.asymmetric import ec
from cryptography.x509.oid import NameOID

from app.localserver import VERIROS, free_port
from tests.e2e.conftest import Server
from tests.support import CASES
from tests.support.cli import run_cli


@pytest.fixture
def server(tmp_path: Path) -> Iterator[Server]:
    """A fresh server per test: these tests count certificates, ledger entries and log lines from zero."""
    srv = Server(tmp_path / "ca").start()
    try:
        yield srv
    finally:
        srv.stop()


def self_signed(tmp: Path) -> tuple[Path, Path]:
    key = ec.generate_private_key(ec.SECP256R1())
    name = x509.Name([x509.NameAttribute(NameOID.COMMON_NAME, "veriros test")])
    now = dt.datetime.now(dt.timezone.utc)
    cert = (x509.CertificateBuilder().subject_name(name).issuer_name(name).public_key(key.public_key())
            .serial_number(x509.random_serial_number()).not_valid_before(now - dt.timedelta(minutes=5))
            .not_valid_after(now + dt.timedelta(days=1))
            .add_extension(x509.SubjectAlternativeName([x509.IPAddress(ipaddress.ip_address("127.0.0.1"))]),
                           critical=False)
            .add_extension(x509.BasicConstraints(ca=True, path_length=None), critical=True)
            .sign(key, hashes.SHA256()))
    cert_path, key_path = tmp / "tls.crt", tmp / "tls.key"
    cert_path.write_bytes(cert.public_bytes(serialization.Encoding.PEM))
    key_path.write_bytes(key.private_bytes(serialization.Encoding.PEM, serialization.PrivateFormat.PKCS8,
                                           serialization.NoEncryption()))
    key_path.chmod(0o600)
    return cert_path, key_path


def test_serve_over_tls_with_a_real_tls_client(tmp_path: Path) -> None:
    cert, key = self_signed(tmp_path)
    data = tmp_path / "ca"
    assert run_cli("init", "--data-dir", str(data)).returncode == 0
    port = free_port()
    log = open(tmp_path / "serve.log", "wb")
    proc = subprocess.Popen([VERIROS, "serve", "--data-dir", str(data), "--port", str(port),
                             "--tls-cert", str(cert), "--tls-key", str(key)], stdout=log, stderr=subprocess.STDOUT)
    log.close()
    url = f"https://127.0.0.1:{port}"
    ctx = ssl.create_default_context(cafile=str(cert))
    try:
        deadline = time.monotonic() + 30
        while True:
            try:
                r = httpx.get(url + "/healthz", verify=ctx, timeout=2, trust_env=False)
                break
            except httpx.HTTPError:
                assert proc.poll() is None and time.monotonic() < deadline, (tmp_path / "serve.log").read_text()
                time.sleep(0.2)
        assert r.status_code == 200 and r.http_version == "HTTP/1.1"
        with httpx.Client(verify=ctx, trust_env=False) as c:  # the certificate is checked, not skipped
            assert c.get(url + "/.well-known/jwks.json").status_code == 200
        try:
            httpx.get(url + "/healthz", timeout=5, trust_env=False)  # default trust store: refused
            raise AssertionError("an untrusted self-signed certificate was accepted")
        except httpx.ConnectError as exc:
            assert "CERTIFICATE_VERIFY_FAILED" in str(exc)
        plain = run_cli("revocations", "--server", url, "--cacert", str(cert), "--json")
        assert plain.returncode == 0 and json.loads(plain.stdout)["revocations"] == [], plain.stderr
    finally:
        proc.terminate()
        proc.wait(timeout=15)


def test_tls_flags_are_checked(tmp_path: Path) -> None:
    out = subprocess.run([VERIROS, "serve", "--data-dir", str(tmp_path), "--tls-cert", str(tmp_path / "x.crt")],
                         capture_output=True, text=True, timeout=60)
    assert out.returncode == 1 and "go together" in out.stderr


def _statuses(srv: Server, token: str) -> dict[str, str]:
    """Every certificate's status once the server's worker has applied the policy to the whole ledger: a
    restored copy starts with evidence its worker has not seen yet (the load's tuples revoke a certificate
    for its missing config binding), and comparing earlier compares how far two workers got."""
    with srv.client(token) as c:
        head = c.get("/v1/ledger/head").json()["seq"]
        ids = [x["id"] for x in c.get("/v1/certificates").json()["certificates"]]
        deadline = time.monotonic() + 60
        while True:
            docs = [c.get(f"/v1/certificates/{i}/status").json() for i in ids]
            if all(d["evaluated_through"] >= head for d in docs) or time.monotonic() > deadline:
                return {i: d["status"] for i, d in zip(ids, docs)}
            time.sleep(0.05)


def test_restore_drill_backup_under_load(server: Server, tmp_path: Path) -> None:
    fleet, auditor = server.token("fleet"), server.token("auditor")
    with server.client(fleet) as c:
        certs = [c.post("/v1/admissions", json={**CASES["A"]["request"], "robot_id": "amr-1"}).json()["certificate"]
                 for _ in range(2)]
        assert c.post(f"/v1/certificates/{certs[1]['id']}/revoke").status_code == 200
    robot = server.token("robot", "amr-1")
    stop = threading.Event()
    posted = [0]

    def load() -> None:
        cert = certs[0]
        job = cert["payload"]["properties"]["schedulability"]["jobs"][0]["id"]
        with server.client(robot) as c:
            while not stop.is_set():
                n = posted[0] + 1
                body = {"tuples": [{"seq": n, "t": n, "property_id": "leg_deadlines", "job_id": job,
                                    "robustness": 1, "pta_hash": cert["payload"]["pta"]["hash"]}]}
                assert c.post(f"/v1/certificates/{cert['id']}/evidence", json=body).status_code == 202
                posted[0] = n

    t = threading.Thread(target=load)
    t.start()
    try:
        while posted[0] < 20:
            time.sleep(0.05)
        backup = tmp_path / "ca.tar.gz"
        out = server.cli("backup", "--data-dir", str(server.data_dir), "--out", str(backup))
        assert out.returncode == 0, out.stderr
        at_backup = posted[0]
    finally:
        stop.set()
        t.join()
    assert posted[0] > 20 and oct(backup.stat().st_mode & 0o777) == "0o600"

    restored = tmp_path / "restored"
    out = server.cli("restore", str(backup), "--data-dir", str(restored))
    assert out.returncode == 0, out.stderr
    assert server.cli("restore", str(backup), "--data-dir", str(restored)).returncode == 1  # never over a CA
    check = server.cli("ledger", "verify", "--data-dir", str(restored))
    assert check.returncode == 0 and json.loads(check.stdout)["ok"] is True, check.stdout + check.stderr
    in_backup = json.loads(check.stdout)["entries"]
    assert {p.name for p in (restored / "keys").glob("*.pem")} == {p.name for p in (server.data_dir / "keys").glob("*.pem")}

    live_entries = _entries(server, auditor)
    srv2 = Server(restored).start()
    try:
        auditor2 = srv2.token("auditor")  # the restored token table works too: a new token on the copy
        # The backup is a consistent prefix of the live ledger, hash for hash. Past it the copy's worker appends
        # its own decisions on evidence the live worker had not processed at the backup.
        restored_entries = _entries(srv2, auditor2)
        assert 0 < in_backup <= min(len(restored_entries), len(live_entries))
        assert restored_entries[:in_backup] == live_entries[:in_backup]
        assert _statuses(srv2, auditor2) == _statuses(server, auditor)
        with srv2.client(fleet) as c:  # tokens from before the backup still authenticate on the copy
            assert c.get("/v1/certificates").status_code == 200
        assert len([e for e in restored_entries[:in_backup] if e["kind"] == "evidence"]) >= 1
        assert at_backup >= 20
        # The transparency log comes back under the same log key, and a monitor finds it whole: root, chain and
        # every status decision re-derived.
        log_key = server.cli("log", "key", "--data-dir", str(server.data_dir)).stdout.strip()
        assert srv2.cli("log", "key", "--data-dir", str(restored)).stdout.strip() == log_key
        monitor = srv2.cli("log", "verify", "--server", srv2.url, "--log-key", log_key, "--json",
                           "--token", auditor2, "--state", str(tmp_path / "monitor.json"))
        assert monitor.returncode == 0 and json.loads(monitor.stdout)["ok"] is True, monitor.stdout + monitor.stderr
    finally:
        srv2.stop()


def _entries(srv: Server, token: str) -> list[dict[str, Any]]:
    with srv.client(token) as c:
        r = c.get("/v1/ledger/entries", params={"from": 1, "limit": 100000})
    assert r.status_code == 200
    return [{k: e[k] for k in ("seq", "kind", "hash")} for e in map(json.loads, r.text.splitlines())]
