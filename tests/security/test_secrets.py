"""Secrets: tokens only as hashes, compared in constant time; the CA key 0600 and never in a log, answer or error."""

from __future__ import annotations

import base64
import hashlib
import hmac
import os
import sqlite3
import stat
from collections.abc import Callable
from pathlib import Path
from typing import Any

import pytest
from cryptography.hazmat.primitives.serialization import Encoding, NoEncryption, PrivateFormat, load_pem_private_key
from fastapi.testclient import TestClient
from sqlmodel import Session

from app import auth as auth_module
from app.auth import authenticate, create_token
from app.certs.keys import KeyStore, KeyStoreError
from app.errors import Unauthenticated
from tests.conftest import CASES
from tests.e2e.conftest import Server
from tests.security.support import admit, leg_tuple, post_json


def secret_of(token: str) -> str:
    return token.partition(".")[2]


def all_db_bytes(data_dir: Path) -> bytes:
    """The database file and its WAL/SHM side files, byte for byte (where a leaked secret would sit)."""
    out = b""
    for suffix in ("", "-wal", "-shm"):
        p = data_dir / f"veriros.db{suffix}"
        if p.exists():
            out += p.read_bytes()
    return out


# ---------------------------------------------------------------------------------------------------- tokens


def test_tokens_are_stored_only_as_sha256_of_the_secret(client: TestClient, make_token: Callable[..., str],
                                                        settings: Any) -> None:
    tokens = [make_token("admin"), make_token("fleet"), make_token("auditor"), make_token("robot", "amr-1")]
    con = sqlite3.connect(settings.data_dir / "veriros.db")
    try:
        rows = {r[0]: r[1] for r in con.execute("SELECT id, secret_sha256 FROM api_tokens")}
        cols = [r[1] for r in con.execute("PRAGMA table_info(api_tokens)")]
    finally:
        con.close()
    assert "secret" not in cols and "token" not in cols
    blob = all_db_bytes(settings.data_dir)
    for t in tokens:
        tid = t.split(".")[0].removeprefix("vr_")
        assert rows[tid] == hashlib.sha256(secret_of(t).encode()).hexdigest()
        assert secret_of(t).encode() not in blob, "a token secret is in the database files"
        assert t.encode() not in blob


def test_secrets_have_at_least_256_bits_and_never_repeat(client: TestClient, make_token: Callable[..., str]) -> None:
    secrets_ = [secret_of(make_token("fleet")) for _ in range(50)]
    assert len(set(secrets_)) == 50
    for s in secrets_:
        assert len(base64.urlsafe_b64decode(s + "=" * (-len(s) % 4))) >= 32


def test_every_check_goes_through_one_constant_time_compare(client: TestClient, make_token: Callable[..., str],
                                                            monkeypatch: pytest.MonkeyPatch) -> None:
    """Known id + right secret, known id + wrong secret, unknown id: each is exactly one hmac.compare_digest of
    two 64-hex digests, so the time taken does not depend on where the secrets differ or on which ids exist."""
    token = make_token("fleet")
    calls: list[tuple[int, int]] = []
    real = hmac.compare_digest

    def spy(a: Any, b: Any) -> bool:
        calls.append((len(a), len(b)))
        return real(a, b)

    monkeypatch.setattr(auth_module.hmac, "compare_digest", spy)
    tid = token.split(".")[0]
    with Session(client.app.state.engine) as s:  # type: ignore[attr-defined]
        assert authenticate(s, token).role == "fleet"
        with pytest.raises(Unauthenticated, match="unknown or revoked"):
            authenticate(s, tid + ".wrong-secret")
        with pytest.raises(Unauthenticated, match="unknown or revoked"):
            authenticate(s, "vr_tk_ffffffffffffffff." + secret_of(token))
    assert calls == [(64, 64), (64, 64), (64, 64)]


def test_wrong_secret_and_unknown_id_get_the_same_answer(client: TestClient, make_token: Callable[..., str]) -> None:
    token = make_token("fleet")
    a = client.get("/v1/certificates", headers={"Authorization": f"Bearer {token.split('.')[0]}.nope"})
    b = client.get("/v1/certificates", headers={"Authorization": "Bearer vr_tk_ffffffffffffffff.nope"})
    assert a.status_code == b.status_code == 401
    assert a.json() == b.json()


def test_a_token_secret_never_reaches_a_response(client: TestClient, make_token: Callable[..., str]) -> None:
    token = make_token("admin")
    h = {"Authorization": f"Bearer {token}"}
    for path in ("/v1/certificates", "/metrics", "/openapi.json", "/v1/ledger/entries", "/v1/nothing"):
        assert secret_of(token) not in client.get(path, headers=h).text


def test_create_token_refuses_bad_roles_without_storing(client: TestClient) -> None:
    from app.errors import InvalidInput

    with Session(client.app.state.engine) as s:  # type: ignore[attr-defined]
        with pytest.raises(InvalidInput, match="role"):
            create_token(s, "root")
        with pytest.raises(InvalidInput, match="robot-id"):
            create_token(s, "robot")
        with pytest.raises(InvalidInput, match="only robot tokens"):
            create_token(s, "fleet", "amr-1")


# ---------------------------------------------------------------------------------------------------- key files


def key_forms(pem_path: Path) -> list[bytes]:
    """Every encoding of a private key that could plausibly leak: PEM body lines, raw bytes as hex/b64/b64url."""
    pem = pem_path.read_bytes()
    key = load_pem_private_key(pem, password=None)
    raw = key.private_bytes(Encoding.Raw, PrivateFormat.Raw, NoEncryption())
    der = key.private_bytes(Encoding.DER, PrivateFormat.PKCS8, NoEncryption())
    body_lines = [ln for ln in pem.splitlines() if ln and not ln.startswith(b"-----")]
    return [*body_lines, base64.b64encode(der), raw.hex().encode(), raw.hex().upper().encode(),
            base64.b64encode(raw).rstrip(b"="), base64.urlsafe_b64encode(raw).rstrip(b"="), raw]


def test_key_files_are_0600_in_a_0700_directory_even_with_a_loose_umask(tmp_path: Path) -> None:
    old = os.umask(0)
    try:
        ks = KeyStore(tmp_path / "data")
        ks.ensure()
        ks.rotate()
    finally:
        os.umask(old)
    keys_dir = tmp_path / "data" / "keys"
    assert stat.S_IMODE(keys_dir.stat().st_mode) == 0o700
    pems = list(keys_dir.glob("*.pem"))
    assert len(pems) == 2
    for p in pems:
        assert stat.S_IMODE(p.stat().st_mode) == 0o600, p
    assert not list(keys_dir.glob("*.tmp")), "a temporary key file was left behind"


def test_the_jwks_has_no_private_members(client: TestClient) -> None:
    for k in client.get("/.well-known/jwks.json").json()["keys"]:
        assert set(k) <= {"kty", "crv", "x", "kid", "alg", "use"}, k


def test_key_store_errors_and_repr_carry_no_key_material(tmp_path: Path) -> None:
    ks = KeyStore(tmp_path / "data")
    kid = ks.ensure()
    pem_path = tmp_path / "data" / "keys" / f"{kid}.pem"
    forms = key_forms(pem_path)
    assert all(f not in repr(ks).encode() for f in forms)
    # A damaged key file: the error names the file, not its bytes, and chains no exception that holds them.
    pem = pem_path.read_bytes()
    pem_path.write_bytes(pem[:40] + b"!!" + pem[42:])
    fresh = KeyStore(tmp_path / "data")
    with pytest.raises(KeyStoreError, match="not a readable PEM") as info:
        fresh.current()
    texts = [str(info.value), repr(info.value)]
    cause = info.value.__cause__
    assert cause is None and info.value.__suppress_context__
    for t in texts:
        assert all(f.decode("latin-1") not in t for f in forms if len(f) > 8)


# ---------------------------------------------------------------------------------------------------- a full run


def test_no_private_key_or_token_secret_in_the_logs_or_answers_of_a_full_run(tmp_path: Path) -> None:
    """A real `veriros serve --log-level debug`: admissions, a rejection, evidence, status, revocation,
    recertification, ledger reads, every kind of error, a key rotation. Then grep the log and every answer."""
    srv = Server(tmp_path / "ca").start("--log-level", "debug")
    seen: list[bytes] = []
    tokens: list[str] = []
    try:
        fleet, auditor = srv.token("fleet"), srv.token("auditor")
        robot = srv.token("robot", CASES["A"]["request"]["robot_id"])
        tokens += [fleet, auditor, robot]

        def keep(r: Any) -> Any:
            seen.append(r.content + b"\n" + "\n".join(f"{k}: {v}" for k, v in r.headers.items()).encode())
            return r

        with srv.client(fleet) as f, srv.client(auditor) as a, srv.client(robot) as rb, srv.client() as anon:
            cert = admit(f, {}, CASES["A"]["request"])
            keep(post_json(f, "/v1/admissions", CASES["B"]["request"]))
            keep(post_json(f, "/v1/repairs", {"jobs": CASES["B"]["request"]["jobs"]}))
            keep(post_json(rb, f"/v1/certificates/{cert['id']}/evidence",
                           {"tuples": [leg_tuple(cert, 1), leg_tuple(cert, 2, job_id="leg-2")]}))
            for path in (f"/v1/certificates/{cert['id']}", f"/v1/certificates/{cert['id']}/smt",
                         f"/v1/certificates/{cert['id']}/evidence", "/v1/certificates", "/metrics", "/openapi.json",
                         "/.well-known/jwks.json"):
                keep(f.get(path))
            for path in ("/v1/ledger/head", "/v1/ledger/verify", "/v1/ledger/entries"):
                keep(a.get(path))
            keep(anon.get(f"/v1/certificates/{cert['id']}/status"))
            keep(anon.get("/v1/revocations"))
            # errors of every kind, including one that reaches the generic 500 handler with a traceback
            keep(anon.get("/v1/certificates"))
            keep(rb.get("/v1/certificates"))
            keep(f.get("/v1/certificates/cert_nope"))
            keep(f.post("/v1/admissions", content=b"{", headers={"Content-Type": "application/json"}))
            keep(f.post("/v1/admissions", content=b"x", headers={"Content-Type": "text/plain"}))
            keep(post_json(f, "/v1/admissions", {"robot_id": "r", "jobs": [{"id": "a", "release": 0,
                                                                               "wcet": -1, "deadline": 1}]}))
            keep(f.post("/v1/admissions", content=b'{"robot_id":"r","jobs":[{"id":"a","release":0,"wcet":1,'
                                                  b'"deadline":3}],"pta":{"\\ud800":1}}',
                        headers={"Content-Type": "application/json"}))
            rot = srv.cli("keys", "rotate", "--now", "--data-dir", str(srv.data_dir))
            assert rot.returncode == 0, rot.stderr
            cert2 = admit(f, {}, CASES["A"]["request"])
            keep(post_json(f, f"/v1/certificates/{cert['id']}/revoke", {"comment": "leak test"}))
            keep(post_json(f, f"/v1/certificates/{cert2['id']}/recertify", {}))
            seen.append(cert["jws"].encode() + cert2["jws"].encode())
    finally:
        srv.stop()
    log = srv.log_path.read_bytes()
    assert b"veriros" in log and len(log) > 200, "the run logged nothing; the grep would prove nothing"
    pems = sorted((srv.data_dir / "keys").glob("*.pem"))
    assert len(pems) == 2
    answers = b"\n".join(seen)
    for p in pems:
        for form in key_forms(p):
            assert form not in log, f"private key material of {p.name} is in the server log"
            assert form not in answers, f"private key material of {p.name} is in an HTTP answer"
    for t in tokens:
        assert secret_of(t).encode() not in log, "a token secret is in the server log"
        assert secret_of(t).encode() not in answers
