"""End to end: `veriros serve` as a process, driven by the CLI a user would type."""

from __future__ import annotations

import base64
import json
import stat
from pathlib import Path
from typing import Any

from tests.conftest import CASES
from tests.e2e.conftest import Server


def write(path: Path, obj: Any) -> Path:
    path.write_text(json.dumps(obj))
    return path


def test_admit_verify_rotate_and_tamper(server: Server, tmp_path: Path) -> None:
    fleet = server.token("fleet")
    mission = write(tmp_path / "a.json", CASES["A"]["request"])
    out = server.cli("admit", str(mission), "--server", server.url, "--token", fleet, "--out", str(tmp_path / "a.jws"))
    assert out.returncode == 0, out.stderr
    assert "admitted: certificate cert_" in out.stdout and "min_slack 2.4" in out.stdout
    jwks_path = tmp_path / "jwks.json"
    with server.client() as c:
        jwks_path.write_text(c.get("/.well-known/jwks.json").text)

    ok = server.cli("verify", str(tmp_path / "a.jws"), "--jwks", str(jwks_path))
    assert ok.returncode == 0 and ok.stdout.startswith("VALID"), ok.stdout + ok.stderr
    ok = server.cli("verify", str(tmp_path / "a.jws"), "--server", server.url)
    assert ok.returncode == 0, ok.stdout + ok.stderr

    # Tamper with the payload: min_slack 2.4 -> 9.9, keep the signature.
    head, body, sig = (tmp_path / "a.jws").read_text().strip().split(".")
    payload = base64.urlsafe_b64decode(body + "=" * (-len(body) % 4)).replace(b'"min_slack":2.4', b'"min_slack":9.9')
    forged = ".".join([head, base64.urlsafe_b64encode(payload).rstrip(b"=").decode(), sig])
    (tmp_path / "forged.jws").write_text(forged)
    bad = server.cli("verify", str(tmp_path / "forged.jws"), "--jwks", str(jwks_path))
    assert bad.returncode != 0 and "INVALID" in bad.stdout and "signature" in bad.stdout.lower()

    # Rotation: a new kid signs new certificates; the old certificate still verifies.
    rot = server.cli("keys", "rotate", "--now", "--data-dir", str(server.data_dir))
    assert rot.returncode == 0, rot.stderr
    out2 = server.cli("admit", str(mission), "--server", server.url, "--token", fleet, "--out", str(tmp_path / "b.jws"))
    assert out2.returncode == 0
    kid_of = lambda p: json.loads(base64.urlsafe_b64decode(p.read_text().split(".")[0] + "=="))["kid"]  # noqa: E731
    assert kid_of(tmp_path / "a.jws") != kid_of(tmp_path / "b.jws")
    for name in ("a.jws", "b.jws"):
        assert server.cli("verify", str(tmp_path / name), "--server", server.url).returncode == 0

    keys = list((server.data_dir / "keys").glob("*.pem"))
    assert len(keys) == 2 and all(stat.S_IMODE(k.stat().st_mode) == 0o600 for k in keys)
    log = server.log_path.read_text()
    for k in keys:
        secret_body = "".join(k.read_text().splitlines()[1:-1])
        assert secret_body not in log


def test_admit_rejection_prints_core_and_hints(server: Server, tmp_path: Path) -> None:
    fleet = server.token("fleet")
    out = server.cli("admit", str(write(tmp_path / "b.json", CASES["B"]["request"])), "--server", server.url,
                     "--token", fleet)
    assert out.returncode == 3, out.stderr
    assert "rejected: UNSAT core leg-1, leg-2, leg-3, leg-4" in out.stdout
    assert "deficit 2.4" in out.stdout and "extend_deadline leg-4: delta 2.4" in out.stdout


def test_token_made_while_serving_works_at_once_and_revocation_is_immediate(server: Server, tmp_path: Path) -> None:
    token = server.cli_token("auditor")           # the one token made through the CLI
    with server.client(token) as c:
        assert c.get("/v1/certificates").status_code == 200
    tid = token.split(".")[0].removeprefix("vr_")
    listed = server.cli("token", "list", "--data-dir", str(server.data_dir))
    assert tid in listed.stdout and token.split(".")[1] not in listed.stdout
    assert server.cli("token", "revoke", tid, "--data-dir", str(server.data_dir)).returncode == 0
    with server.client(token) as c:
        assert c.get("/v1/certificates").status_code == 401


def test_cli_errors_are_clear(server: Server, tmp_path: Path) -> None:
    out = server.cli("admit", str(tmp_path / "missing.json"), "--server", server.url, "--token", "x")
    assert out.returncode == 1 and "cannot read" in out.stderr
    bad = tmp_path / "bad.json"
    bad.write_text('{"robot_id": "r", "jobs": [{"id": "a", "release": 0, "wcet": -1, "deadline": 1}]}')
    out = server.cli("admit", str(bad), "--server", server.url, "--token", server.token("fleet"))
    assert out.returncode == 1 and "jobs[0].wcet" in out.stderr and "Traceback" not in out.stderr
    out = server.cli("token", "create", "--role", "robot", "--data-dir", str(server.data_dir))
    assert out.returncode == 1 and "robot-id" in out.stderr


def test_read_only_commands_refuse_a_data_dir_without_a_database(server: Server, tmp_path: Path) -> None:
    for args in (["ledger", "verify"], ["token", "list"]):
        out = server.cli(*args, "--data-dir", str(tmp_path / "typo"))
        assert out.returncode == 1 and "no database in" in out.stderr, out.stderr
        assert not (tmp_path / "typo" / "veriros.db").exists()
    ok = server.cli("ledger", "verify", "--data-dir", str(server.data_dir))
    assert ok.returncode == 0 and '"ok": true' in ok.stdout


def test_verify_a_json_file_without_a_jws_and_admit_a_yaml_file(server: Server, tmp_path: Path) -> None:
    out = server.cli("verify", str(write(tmp_path / "m.json", CASES["A"]["request"])), "--jwks", "x")
    assert out.returncode == 1 and "holds no 'jws'" in out.stderr
    (tmp_path / "w.yaml").write_text("waypoints: []\n")
    out = server.cli("admit", str(tmp_path / "w.yaml"), "--server", server.url, "--token", "x")
    assert out.returncode == 1 and "veriros extract" in out.stderr and "Traceback" not in out.stderr
