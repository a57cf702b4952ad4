"""`veriros db copy`: a used CA's SQLite database copied into an empty database, verified, and served from there;
refusals (non-empty target, no source, bad URL) leave the target as it was."""

from __future__ import annotations

import json
import shutil
import subprocess
import time
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import pytest

from tests import pg
from tests.e2e.conftest import VERIROS, Server
from tests.security.support import post_json
from tests.soak.fleet import mission, robot_tokens, script


@pytest.fixture(scope="module")
def used_ca(tmp_path_factory: pytest.TempPathFactory) -> Iterator[dict[str, Any]]:
    """A CA that has admitted missions, taken evidence and had the worker change statuses; then stopped."""
    srv = Server(tmp_path_factory.mktemp("used") / "ca").start()
    try:
        fleet, auditor = srv.token("fleet"), srv.token("auditor")
        certs = []
        with srv.client(fleet) as c:
            for i in (0, 2, 4):  # never failing, a run of k failures (revoked), every 4th failing
                r = post_json(c, "/v1/admissions", mission(i))
                assert r.status_code == 201, r.text
                certs.append((i, r.json()["certificate"]))
        tokens = robot_tokens(srv, [f"soak-r{i}" for i, _ in certs])
        for i, cert in certs:
            with srv.client(tokens[f"soak-r{i}"]) as c:
                r = post_json(c, f"/v1/certificates/{cert['id']}/evidence", {"tuples": script(i, cert, 60)})
                assert r.status_code == 202, r.text
        with srv.client(auditor) as c:
            deadline = time.monotonic() + 60
            while True:  # until the worker has evaluated everything, its own status entries included
                head = c.get("/v1/ledger/head").json()["seq"]
                sts = {cert["id"]: c.get(f"/v1/certificates/{cert['id']}/status").json() for _, cert in certs}
                if all(s["evaluated_through"] >= head for s in sts.values()) and \
                        c.get("/v1/ledger/head").json()["seq"] == head:
                    break
                assert time.monotonic() < deadline, "the worker did not catch up"
                time.sleep(0.2)
        yield {"srv": srv, "auditor": auditor, "head": head,
               "statuses": {cid: (s["status"], s["reason"]) for cid, s in sts.items()}}
    finally:
        srv.stop()


def copy(srv: Server, target: str, *extra: str) -> Any:
    return srv.cli("db", "copy", "--data-dir", str(srv.data_dir), "--to-db-url", target, *extra)


def check_copy_serves(used: dict[str, Any], target: str, tmp_path: Path) -> None:
    """Copy, then `ledger verify` and a server on the copy (same keys) answer as the original did."""
    srv: Server = used["srv"]
    # A session time zone far from UTC: SQLite's naive UTC timestamps must not be read as local time.
    out = subprocess.run([VERIROS, "db", "copy", "--data-dir", str(srv.data_dir), "--to-db-url", target, "--json"],
                         capture_output=True, text=True, timeout=300, env={**srv.env, "PGTZ": "Pacific/Auckland"})
    assert out.returncode == 0, out.stderr
    report = json.loads(out.stdout)
    assert report["ok"] is True and report["ledger"]["head_seq"] == used["head"]
    assert report["tables"]["ledger_entries"] == used["head"] and report["tables"]["certificates"] == 3
    assert "ledger verified on the copy" in out.stderr and "password" not in out.stderr

    # The copy is served with the data directory's keys and high-water mark: a copy of it, as the module's
    # other tests copy the same source again (and the mark grows with what the copy appends).
    data_dir = tmp_path / "served"
    shutil.copytree(srv.data_dir, data_dir, ignore=shutil.ignore_patterns("veriros.db*", "*.log"))
    copied = Server(data_dir, env={"VERIROS_DB_URL": target})
    verify = copied.cli("ledger", "verify", "--data-dir", str(data_dir))
    tokens = [json.loads(x.cli("token", "list", "--json", "--data-dir", str(d)).stdout)
              for x, d in ((srv, srv.data_dir), (copied, data_dir))]
    assert tokens[0] == tokens[1] and tokens[0]["tokens"], "tokens (and their timestamps) differ on the copy"
    assert verify.returncode == 0 and json.loads(verify.stdout)["entries"] == used["head"], verify.stderr
    copied.start()
    try:
        with copied.client(used["auditor"]) as c:  # tokens came along
            assert c.get("/v1/ledger/head").json()["seq"] == used["head"]
            got = {cid: c.get(f"/v1/certificates/{cid}/status").json() for cid in used["statuses"]}
            assert {cid: (s["status"], s["reason"]) for cid, s in got.items()} == used["statuses"]
            assert c.get("/v1/ledger/verify").json()["ok"] is True
        with copied.client(copied.cli_token("fleet")) as c:  # it keeps appending after the copied head
            assert post_json(c, "/v1/admissions", mission(9)).status_code == 201
        with copied.client(used["auditor"]) as c:
            assert c.get("/v1/ledger/head").json()["seq"] == used["head"] + 1
    finally:
        copied.stop()

    again = copy(srv, target)
    assert again.returncode == 1 and "is not empty" in again.stderr, again.stderr
    assert "ledger_entries" in again.stderr and "Traceback" not in again.stderr


def test_copy_into_an_empty_sqlite_file_verifies_and_serves(used_ca: dict[str, Any], tmp_path: Path) -> None:
    check_copy_serves(used_ca, f"sqlite:///{tmp_path / 'copy.db'}", tmp_path)


def test_copy_into_a_migrated_empty_postgresql_database(used_ca: dict[str, Any], tmp_path: Path) -> None:
    with pg.test_database() as url:  # at head, holding only what the migrations seed
        check_copy_serves(used_ca, url, tmp_path)


def admin_sql(database: str, sql: str) -> None:
    import psycopg

    with psycopg.connect(pg.url_for(database).replace("+psycopg", ""), autocommit=True) as conn:
        conn.execute(sql)  # type: ignore[arg-type]


def test_copy_into_a_new_postgresql_database_migrates_it(used_ca: dict[str, Any], tmp_path: Path) -> None:
    with pg.test_database() as url:
        name = url.rsplit("/", 1)[1] + "_new"
        admin_sql("postgres", f'CREATE DATABASE "{name}"')  # no schema at all
        try:
            admin_sql(name, "CREATE TABLE orders (id int)")
            out = copy(used_ca["srv"], pg.url_for(name))
            assert out.returncode == 1 and "tables this CA does not use (orders)" in out.stderr, out.stderr
            admin_sql(name, "DROP TABLE orders")
            check_copy_serves(used_ca, pg.url_for(name), tmp_path)
        finally:
            admin_sql("postgres", f'DROP DATABASE IF EXISTS "{name}" WITH (FORCE)')


def test_refusals_are_one_line_with_exit_codes(used_ca: dict[str, Any], tmp_path: Path) -> None:
    srv: Server = used_ca["srv"]
    cases = [
        (copy(srv, f"sqlite:///{srv.data_dir / 'veriros.db'}"), 2, "names the source database itself"),
        (copy(srv, "mysql://root@127.0.0.1/x"), 2, "unsupported database 'mysql'"),
        (copy(srv, "not a url"), 2, "is not a database URL"),
        (copy(srv, "veriros:s3cret@db/x"), 2, "is not a database URL"),
        (copy(srv, "postgresql+psycopg://veriros:s3cret@db:54x/x"), 2, "is not a database URL"),
        (srv.cli("db", "copy", "--data-dir", str(tmp_path / "nowhere"), "--to-db-url", f"sqlite:///{tmp_path}/x.db"),
         1, "no database in"),
    ]
    for out, code, text in cases:
        assert (out.returncode, out.stderr.count("\n")) == (code, 1) and text in out.stderr, out.stderr
        assert "s3cret" not in out.stderr
    assert not (tmp_path / "x.db").exists()


def test_a_source_whose_chain_is_broken_fails_the_check_and_nothing_is_kept(used_ca: dict[str, Any],
                                                                      tmp_path: Path) -> None:
    """The copy is checked, not trusted: an entry rewritten in the source (its stored hash no longer covers its
    body, the links intact, so the insert trigger lets it through) makes the command exit 4 naming the seq."""
    import sqlite3

    src = tmp_path / "tampered"
    shutil.copytree(used_ca["srv"].data_dir, src, ignore=shutil.ignore_patterns("*.log"))
    db = sqlite3.connect(src / "veriros.db")
    db.execute("DROP TRIGGER ledger_entries_no_update")
    db.execute("UPDATE ledger_entries SET body = replace(body, '\"seq\":', '\"seq\": ') WHERE seq = 7")
    db.commit()
    db.close()
    out = subprocess.run([VERIROS, "db", "copy", "--data-dir", str(src), "--to-db-url",
                          f"sqlite:///{tmp_path / 'copy.db'}", "--json"], capture_output=True, text=True, timeout=300)
    assert out.returncode == 4, out.stderr
    assert json.loads(out.stdout)["ledger"]["verify"]["first_bad_seq"] == 7
    assert "check FAILED: ledger chain broken at seq 7" in out.stderr and "rolled back" in out.stderr
    kept = sqlite3.connect(tmp_path / "copy.db")  # nothing of the bad copy was committed
    assert kept.execute("SELECT COUNT(*) FROM ledger_entries").fetchone() == (0,)
    kept.close()
