"""The operator's CLI against a real `veriros serve`: every client command, --json/--out, exit codes,
token files, init and the refusal of a data directory without a database."""

from __future__ import annotations

import json
import os
import subprocess
import time
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import pytest

from app.localserver import VERIROS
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


def write(path: Path, obj: Any) -> Path:
    path.write_text(json.dumps(obj))
    return path


@pytest.fixture
def fleet_file(server: Server, tmp_path: Path) -> Path:
    path = tmp_path / "fleet.token"
    out = server.cli("token", "create", "--role", "fleet", "--out", str(path), "--data-dir", str(server.data_dir))
    assert out.returncode == 0, out.stderr
    assert out.stdout == "" and oct(path.stat().st_mode & 0o777) == "0o600"
    return path


def test_version_and_exit_codes_in_help() -> None:
    out = subprocess.run([VERIROS, "--version"], capture_output=True, text=True)  # the installed console script
    assert out.returncode == 0 and out.stdout.startswith("veriros ")
    helped = run_cli("--help").stdout
    for line in ("3  rejected admission", "4  verification failed", "5  verified, but revoked or expired"):
        assert line in helped
    assert run_cli("cert", "frobnicate").returncode == 2


def test_admit_json_out_verify_check_status_revoke(server: Server, fleet_file: Path, tmp_path: Path) -> None:
    c = ["--server", server.url, "--token-file", str(fleet_file)]
    mission = write(tmp_path / "a.json", CASES["A"]["request"])
    out = server.cli("admit", str(mission), *c, "--json", "--out", str(tmp_path / "a.jws"))
    assert out.returncode == 0, out.stderr
    answer = json.loads(out.stdout)  # stdout is the machine answer alone
    cid = answer["certificate"]["id"]
    assert (tmp_path / "a.jws").read_text().strip() == answer["certificate"]["jws"]
    assert "admitted" in out.stderr

    with server.client() as anyone:
        (tmp_path / "jwks.json").write_text(anyone.get("/.well-known/jwks.json").text)
    ok = server.cli("verify", str(tmp_path / "a.jws"), "--check-status", "--server", server.url)
    assert ok.returncode == 0 and ok.stdout.startswith("VALID certificate"), ok.stdout + ok.stderr

    listed = server.cli("cert", "list", *c, "--json")
    assert listed.returncode == 0 and [x["id"] for x in json.loads(listed.stdout)["certificates"]] == [cid]
    shown = server.cli("cert", "show", cid, *c)
    assert shown.returncode == 0 and f"certificate {cid}: status valid" in shown.stdout
    assert server.cli("cert", "status", cid, "--server", server.url).returncode == 0

    rev = server.cli("cert", "revoke", cid, "--comment", "bay closed", *c, "--json", "--out", str(tmp_path / "st.json"))
    assert rev.returncode == 0 and json.loads(rev.stdout)["status"] == "revoked", rev.stderr
    assert json.loads((tmp_path / "st.json").read_text())["status"] == "revoked"

    bad = server.cli("verify", str(tmp_path / "a.jws"), "--check-status", "--server", server.url)
    assert bad.returncode == 5, bad.stdout + bad.stderr
    assert bad.stdout.startswith("REVOKED") and "VALID" not in bad.stdout.replace("INVALID", "")
    implied = server.cli("verify", str(tmp_path / "a.jws"), "--server", server.url)  # naming the server asks it
    assert implied.returncode == 5 and implied.stdout.startswith("REVOKED"), implied.stdout + implied.stderr
    offline = server.cli("verify", str(tmp_path / "a.jws"), "--jwks", str(tmp_path / "jwks.json"))
    assert offline.returncode == 0 and "status not checked" in offline.stdout, offline.stdout + offline.stderr
    as_json = server.cli("verify", str(tmp_path / "a.jws"), "--check-status", "--server", server.url, "--json")
    assert as_json.returncode == 5 and json.loads(as_json.stdout)["result"] == "revoked"
    # A signed revoked status on its own is verified, and still not called valid.
    status_doc = server.cli("verify", str(tmp_path / "st.json"), "--server", server.url)
    assert status_doc.returncode == 5 and status_doc.stdout.startswith("REVOKED"), status_doc.stdout
    assert server.cli("cert", "status", cid, "--server", server.url).returncode == 5
    # Once a checkpoint covers the revocation the status carries a log proof; unchecked without --log-key, and
    # said so on stderr: stdout still starts with the verdict.
    deadline = time.monotonic() + 30
    with server.client() as anyone:
        while (doc := anyone.get(f"/v1/certificates/{cid}/status").json())["log"] is None:
            assert time.monotonic() < deadline, "no checkpoint covered the revocation"
            time.sleep(0.05)
    (tmp_path / "proved.json").write_text(json.dumps(doc))
    proved = server.cli("verify", str(tmp_path / "proved.json"), "--server", server.url)
    assert proved.returncode == 5 and proved.stdout.startswith("REVOKED"), proved.stdout
    assert "note: the log proof was not checked; give --log-key" in proved.stderr

    revs = server.cli("revocations", "--server", server.url, "--json")
    assert [r["certificate_id"] for r in json.loads(revs.stdout)["revocations"]] == [cid]


def test_rejection_repair_apply_and_recertify(server: Server, fleet_file: Path, tmp_path: Path) -> None:
    c = ["--server", server.url, "--token-file", str(fleet_file)]
    mission = write(tmp_path / "b.json", CASES["B"]["request"])
    rej = server.cli("admit", str(mission), *c, "--out", str(tmp_path / "b.jws"))
    assert rej.returncode == 3 and not (tmp_path / "b.jws").exists()
    assert "deficit 2.4; fixed by #1" in rej.stdout and "#2 extend_deadline leg-4: delta 2.4" in rej.stdout

    hints = server.cli("repair", str(mission), *c, "--json")  # the admission file as is
    assert hints.returncode == 3, hints.stderr
    numbered = json.loads(hints.stdout)["hints"]
    n = next(i for i, h in enumerate(numbered, 1) if h["kind"] == "extend_deadline" and h["job_id"] == "leg-4")
    fixed = tmp_path / "fixed.json"
    applied = server.cli("repair", str(mission), "--apply", str(n), "--out", str(fixed), *c)
    assert applied.returncode == 0, applied.stderr
    assert next(j for j in json.loads(fixed.read_text())["jobs"] if j["id"] == "leg-4")["deadline"] == 12.4
    assert server.cli("repair", str(fixed), *c).returncode == 0
    assert server.cli("repair", str(mission), "--apply", "99", "--out", str(fixed), *c).returncode == 1

    out = server.cli("admit", str(fixed), *c, "--json")
    cid = json.loads(out.stdout)["certificate"]["id"]
    again = server.cli("cert", "recertify", cid, *c, "--json", "--out", str(tmp_path / "new.jws"))
    assert again.returncode == 0, again.stderr
    new = json.loads(again.stdout)["certificate"]
    assert new["payload"]["supersedes"] == cid and (tmp_path / "new.jws").read_text().strip() == new["jws"]


def test_remote_ledger_commands(server: Server, tmp_path: Path) -> None:
    auditor = tmp_path / "auditor.token"
    assert server.cli("token", "create", "--role", "auditor", "--out", str(auditor),
                      "--data-dir", str(server.data_dir)).returncode == 0
    fleet = server.token("fleet")
    assert server.cli("admit", str(write(tmp_path / "a.json", CASES["A"]["request"])), "--server", server.url,
                      "--token", fleet).returncode == 0
    env_run = {**os.environ, "VERIROS_TOKEN_FILE": str(auditor), "VERIROS_SERVER": server.url}
    head = run_cli("ledger", "head", "--json", env=env_run)
    assert head.returncode == 0 and json.loads(head.stdout)["seq"] == 1, head.stderr
    entries = run_cli("ledger", "entries", "--from", "1", env=env_run)
    assert entries.returncode == 0 and json.loads(entries.stdout.splitlines()[0])["kind"] == "admission"
    ver = run_cli("ledger", "verify", "--server", server.url, "--json", env=env_run)
    assert ver.returncode == 0 and json.loads(ver.stdout)["ok"] is True
    denied = server.cli("ledger", "head", "--server", server.url, "--token", fleet)
    assert denied.returncode == 1 and "403" in denied.stderr


def test_token_revoke_by_whole_token_never_prints_it(server: Server) -> None:
    token = server.token("auditor")
    out = server.cli("token", "revoke", token, "--data-dir", str(server.data_dir))
    assert out.returncode == 0 and token.split(".")[1] not in out.stdout + out.stderr
    with server.client(token) as c:
        assert c.get("/v1/certificates").status_code == 401
    listed = server.cli("token", "list", "--json", "--data-dir", str(server.data_dir))
    assert any(t["state"] == "revoked" for t in json.loads(listed.stdout)["tokens"])
    bad = server.cli("token", "revoke", "vr_garbage", "--data-dir", str(server.data_dir))
    assert bad.returncode == 1 and "vr_garbage" not in bad.stderr + bad.stdout


def test_expiring_token_from_the_cli(server: Server) -> None:
    out = server.cli("token", "create", "--role", "auditor", "--expires-in", "1h", "--data-dir", str(server.data_dir))
    assert out.returncode == 0 and "expires" in out.stderr
    assert server.cli("token", "create", "--role", "auditor", "--expires-in", "soon",
                      "--data-dir", str(server.data_dir)).returncode == 1


def test_init_and_commands_refuse_a_directory_without_a_database(tmp_path: Path) -> None:
    typo = tmp_path / "caa"
    for args in (["keys", "rotate"], ["token", "create", "--role", "fleet"], ["token", "list"],
                 ["ledger", "verify"], ["backup", "--out", str(tmp_path / "b.tgz")]):
        out = run_cli(*args, "--data-dir", str(typo))
        assert out.returncode == 1 and "no database in" in out.stderr and str(typo) in out.stderr, (args, out.stderr)
        assert not typo.exists(), args
    ca = tmp_path / "ca"
    init = run_cli("init", "--data-dir", str(ca))
    assert init.returncode == 0 and (ca / "veriros.db").exists() and list((ca / "keys").glob("*.pem"))
    assert run_cli("init", "--data-dir", str(ca)).returncode == 1
    assert run_cli("keys", "rotate", "--data-dir", str(ca)).returncode == 0


def test_bad_settings_stop_with_one_line(tmp_path: Path) -> None:
    for name, val, words in (("VERIROS_STATUS_TTL_S", "abc", "invalid setting VERIROS_STATUS_TTL_S='abc'"),
                             ("VERIROS_STATUS_TTL", "5", "unknown setting VERIROS_STATUS_TTL")):
        env = {**os.environ, name: val}
        out = subprocess.run([VERIROS, "serve", "--data-dir", str(tmp_path / "d"), "--port", "1"],
                             capture_output=True, text=True, env=env, timeout=60)
        assert out.returncode == 1 and out.stderr.startswith("veriros: " + words), out.stderr
        assert "Traceback" not in out.stderr and len(out.stderr.strip().splitlines()) == 1
