"""Tampering, end to end with the CLI a user would type: edited ledger rows are found by `veriros ledger verify`,
changed certificates and status answers fail `veriros verify`, old certificates survive `veriros keys rotate`.
"""

from __future__ import annotations

import base64
import json
import sqlite3
from pathlib import Path
from typing import Any

import pytest

from app.ledger.hashing import seal
from tests.conftest import CASES
from tests.e2e.conftest import Server
from tests.security.support import admit, leg_tuple, post_json

ROBOT = CASES["A"]["request"]["robot_id"]


def b64d(s: str) -> bytes:
    return base64.urlsafe_b64decode(s + "=" * (-len(s) % 4))


def b64e(b: bytes) -> str:
    return base64.urlsafe_b64encode(b).rstrip(b"=").decode()


def with_payload(jws: str, change: Any) -> str:
    """The same header and signature over a payload changed by `change(dict) -> None`."""
    head, body, sig = jws.split(".")
    payload = json.loads(b64d(body))
    change(payload)
    return ".".join([head, b64e(json.dumps(payload, separators=(",", ":")).encode()), sig])


@pytest.fixture(scope="module")
def ca(tmp_path_factory: pytest.TempPathFactory) -> Any:
    """One real server for the module: a certificate with evidence, its signed status, the JWKS."""
    root = tmp_path_factory.mktemp("tamper")
    srv = Server(root / "ca").start()
    try:
        fleet, robot, auditor = srv.token("fleet"), srv.token("robot", ROBOT), srv.token("auditor")
        with srv.client(fleet) as f, srv.client(robot) as rb, srv.client(auditor) as a:
            cert = admit(f, {}, CASES["A"]["request"])
            r = post_json(rb, f"/v1/certificates/{cert['id']}/evidence",
                          {"tuples": [leg_tuple(cert, 1), leg_tuple(cert, 2, job_id="leg-2")]})
            assert r.status_code == 202, r.text
            status = f.get(f"/v1/certificates/{cert['id']}/status").json()
            head = a.get("/v1/ledger/head").json()
            jwks = f.get("/.well-known/jwks.json").text
        (root / "jwks.json").write_text(jwks)
        yield {"srv": srv, "root": root, "cert": cert, "status": status, "head": head, "auditor": auditor,
               "jwks": root / "jwks.json"}
    finally:
        srv.stop()


def verify(ca: Any, name: str, text: str) -> tuple[int, str]:
    path = ca["root"] / name
    path.write_text(text)
    out = ca["srv"].cli("verify", str(path), "--jwks", str(ca["jwks"]))
    return out.returncode, out.stdout + out.stderr


def test_untouched_documents_verify(ca: Any) -> None:
    assert verify(ca, "cert.jws", ca["cert"]["jws"])[0] == 0
    assert verify(ca, "status.json", json.dumps(ca["status"]))[0] == 0
    assert verify(ca, "head.jws", ca["head"]["jws"])[0] == 0


@pytest.mark.parametrize("what,change", [
    ("min_slack", lambda p: p["properties"]["schedulability"].__setitem__("min_slack", 9.9)),
    ("robot", lambda p: p.__setitem__("sub", "amr-evil")),
    ("expiry", lambda p: p.__setitem__("exp", p["exp"] + 10 * 365 * 86400)),
    ("quality", lambda p: p["provenance"].__setitem__("cert_quality", "best_effort")),
    ("wcet", lambda p: p["properties"]["schedulability"]["jobs"][0].__setitem__("wcet", 0.1)),
])
def test_a_changed_certificate_fails_verify(ca: Any, what: str, change: Any) -> None:
    rc, out = verify(ca, f"forged-{what}.jws", with_payload(ca["cert"]["jws"], change))
    assert rc != 0 and "INVALID" in out, out


def test_a_changed_signature_or_header_fails_verify(ca: Any) -> None:
    head, body, sig = ca["cert"]["jws"].split(".")
    raw = bytearray(b64d(sig))
    raw[0] ^= 1
    assert verify(ca, "sig.jws", ".".join([head, body, b64e(bytes(raw))]))[0] != 0
    none_head = b64e(json.dumps({"alg": "none", "typ": "veriros-cert+jwt"}).encode())
    assert verify(ca, "none.jws", ".".join([none_head, body, ""]))[0] != 0
    hs_head = b64e(json.dumps({**json.loads(b64d(head)), "alg": "HS256"}).encode())
    assert verify(ca, "hs.jws", ".".join([hs_head, body, sig]))[0] != 0


@pytest.mark.parametrize("field,value", [("status", "degraded"), ("status", "revoked"), ("evaluated_through", 10**6),
                                         ("next_update", "2999-01-01T00:00:00.000000Z")])
def test_a_changed_status_answer_fails_verify(ca: Any, field: str, value: Any) -> None:
    rc, out = verify(ca, f"status-{field}.jws", with_payload(ca["status"]["jws"],
                                                             lambda p: p.__setitem__(field, value)))
    assert rc != 0 and "INVALID" in out, out


def test_a_certificate_signed_by_another_ca_fails_verify(ca: Any, tmp_path: Path) -> None:
    other = Server(tmp_path / "other").start()
    try:
        with other.client(other.token("fleet")) as f:
            foreign = admit(f, {}, CASES["A"]["request"])
    finally:
        other.stop()
    rc, out = verify(ca, "foreign.jws", foreign["jws"])
    assert rc != 0 and "INVALID" in out


def test_an_edited_ledger_row_is_found_by_ledger_verify(ca: Any, tmp_path: Path) -> None:
    """Copy the database (the server keeps running on the original), edit one evidence row behind the triggers'
    back, and let the CLI recompute the chain."""
    data = tmp_path / "copy"
    data.mkdir()
    src = sqlite3.connect(ca["srv"].data_dir / "veriros.db")
    dst = sqlite3.connect(data / "veriros.db")
    src.backup(dst)
    src.close()
    row = dst.execute("SELECT seq, body FROM ledger_entries WHERE kind = 'evidence' ORDER BY seq LIMIT 1").fetchone()
    seq, body = row
    dst.execute("DROP TRIGGER ledger_entries_no_update")
    dst.execute("UPDATE ledger_entries SET body = ? WHERE seq = ?", (body.replace('"2.5"', '"9.5"'), seq))
    dst.commit()
    dst.close()
    out = ca["srv"].cli("ledger", "verify", "--data-dir", str(data))
    assert out.returncode == 4, out.stdout + out.stderr
    assert json.loads(out.stdout.strip().splitlines()[-1]) == {"ok": False, "entries": out_entries(out),
                                                               "first_bad_seq": seq}
    assert f"seq {seq}" in out.stderr


def out_entries(out: Any) -> int:
    n: int = json.loads(out.stdout.strip().splitlines()[-1])["entries"]
    return n


def test_a_rewritten_chain_verifies_alone_but_not_against_a_signed_head(ca: Any, tmp_path: Path) -> None:
    """Someone who can write the database may rewrite a row and rehash every later one; the chain then checks
    out on its own. What catches it is the signed head an auditor kept: its hash is no longer in the ledger."""
    data = tmp_path / "rewritten"
    data.mkdir()
    src = sqlite3.connect(ca["srv"].data_dir / "veriros.db")
    db = sqlite3.connect(data / "veriros.db")
    src.backup(db)
    src.close()
    for trig in ("ledger_entries_no_update", "ledger_entries_extend_chain"):
        db.execute(f"DROP TRIGGER {trig}")
    rows = db.execute("SELECT seq, kind, certificate_id, body, recorded_at FROM ledger_entries ORDER BY seq").fetchall()
    first_ev = next(r[0] for r in rows if r[1] == "evidence")
    prev: str | None = None
    for seq, kind, cid, body, at in rows:
        if seq == first_ev:
            body = body.replace('"2.5"', '"9.5"')
        e = seal(prev, seq, kind, cid, body, at)
        db.execute("UPDATE ledger_entries SET body = ?, prev_hash = ?, hash = ? WHERE seq = ?",
                   (body, prev or "0" * 64, e.hash, seq))
        prev = e.hash
    db.commit()
    hashes = {h for (h,) in db.execute("SELECT hash FROM ledger_entries")}
    db.close()
    out = ca["srv"].cli("ledger", "verify", "--data-dir", str(data))
    assert out.returncode == 0, "a consistently rehashed chain verifies on its own (documented limitation)"
    kept = ca["head"]
    assert kept["hash"] not in hashes, "the auditor's signed head no longer matches: the rewrite is detected"
    assert verify(ca, "kept-head.jws", kept["jws"])[0] == 0, "and the kept head is the CA's own signature"


def test_old_certificates_verify_after_rotation_and_only_with_the_old_key(ca: Any) -> None:
    srv = ca["srv"]
    assert srv.cli("keys", "rotate", "--now", "--data-dir", str(srv.data_dir)).returncode == 0
    with srv.client(srv.token("fleet")) as f:
        new = admit(f, {}, CASES["A"]["request"])
        jwks = f.get("/.well-known/jwks.json").json()
    old_kid = json.loads(b64d(ca["cert"]["jws"].split(".")[0]))["kid"]
    new_kid = json.loads(b64d(new["jws"].split(".")[0]))["kid"]
    assert old_kid != new_kid and {k["kid"] for k in jwks["keys"]} >= {old_kid, new_kid}
    full = ca["root"] / "jwks-rotated.json"
    full.write_text(json.dumps(jwks))
    for name, jws in (("old.jws", ca["cert"]["jws"]), ("new.jws", new["jws"])):
        (ca["root"] / name).write_text(jws)
        out = srv.cli("verify", str(ca["root"] / name), "--jwks", str(full))
        assert out.returncode == 0, out.stdout + out.stderr
    only_new = ca["root"] / "jwks-new-only.json"
    only_new.write_text(json.dumps({"keys": [k for k in jwks["keys"] if k["kid"] == new_kid]}))
    out = srv.cli("verify", str(ca["root"] / "old.jws"), "--jwks", str(only_new))
    assert out.returncode != 0, "without the old public key the old certificate must not verify"
