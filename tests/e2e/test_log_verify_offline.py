"""Real processes: `veriros verify` checks the log proof of a live CA's signed status and certificate offline,
with a real witness's cosignature, and refuses (exit 4) a status whose proof was altered, even one the CA
itself re-signed."""

from __future__ import annotations

import base64
import json
import time
from decimal import Decimal
from pathlib import Path
from typing import Any

import httpx
import pytest

from app import jsonio
from app.certs import jws
from app.certs.keys import KeyStore
from app.transparency.checkpoint import open_checkpoint
from app.transparency.note import Verifier
from app.transparency.witness import load_or_create_key
from tests.e2e.conftest import Server
from tests.e2e.test_witness_e2e import WitnessProcess, prepare_ca, start_ca


def _degraded_status(srv: Server, log_key: str, witness: WitnessProcess) -> tuple[dict[str, Any], dict[str, Any]]:
    """Admit, post a failing tuple, and wait for a status document whose log proof is cosigned."""
    with srv.client(srv.token("fleet")) as fleet:
        r = fleet.post("/v1/admissions", content=jsonio.dumps({"robot_id": "amr-1", "jobs": [
            {"id": "leg-1", "release": 0, "wcet": 1, "deadline": 10}]}), headers={"Content-Type": "application/json"})
        assert r.status_code == 201, r.text
        cert = jsonio.loads(r.content)["certificate"]
    with srv.client(srv.token("robot", "amr-1")) as robot:
        r = robot.post(f"/v1/certificates/{cert['id']}/evidence", content=jsonio.dumps({"tuples": [
            {"seq": 1, "t": Decimal(1), "property_id": "leg_deadlines", "job_id": "leg-1", "robustness": Decimal(0),
             "pta_hash": cert["payload"]["pta"]["hash"]}]}), headers={"Content-Type": "application/json"})
        assert r.status_code == 202, r.text
        deadline = time.monotonic() + 60
        while True:
            st = robot.get(f"/v1/certificates/{cert['id']}/status").json()
            log = st.get("log")
            if st["status"] == "degraded" and log:
                _, opened = open_checkpoint(log["checkpoint"], Verifier.parse(log_key))
                if any(s.name == witness.vkey.split("+")[0] for s in opened.unverified):
                    return st, cert
            assert time.monotonic() < deadline, st
            time.sleep(0.05)


def _verify(srv: Server, path: Path, *args: str) -> tuple[int, str]:
    out = srv.cli("verify", str(path), "--jwks", str(path.parent / "jwks.json"), *args)
    assert "Traceback" not in out.stderr
    return out.returncode, out.stdout + out.stderr


def _resign(srv: Server, payload: dict[str, Any]) -> dict[str, Any]:
    """What a CA could sign with its own key: a status whose log proof is not the real one."""
    token = jws.sign(payload, typ=jws.TYP_STATUS, keystore=KeyStore(srv.data_dir))
    return {**payload, "jws": token}


@pytest.fixture
def ca_with_witness(tmp_path: Path) -> Any:
    log_key = prepare_ca(tmp_path / "ca")
    witness = WitnessProcess(tmp_path / "witness", log_key)
    srv = start_ca(tmp_path / "ca", witness)
    try:
        yield srv, log_key, witness
    finally:
        srv.stop()
        witness.stop()


def test_status_log_proofs_are_checked_offline(ca_with_witness: Any, tmp_path: Path) -> None:
    srv, log_key, witness = ca_with_witness
    status, cert = _degraded_status(srv, log_key, witness)
    (tmp_path / "jwks.json").write_text(httpx.get(srv.url + "/.well-known/jwks.json", trust_env=False).text)
    (tmp_path / "log.vkey").write_text(log_key + "\n")
    keys = ["--log-key", str(tmp_path / "log.vkey"), "--witness", witness.vkey]
    good = tmp_path / "status.json"
    good.write_text(json.dumps(status))

    checked = srv.cli("verify", str(good), "--jwks", str(tmp_path / "jwks.json"), *keys, "--min-witnesses", "1",
                      "--json")
    assert checked.returncode == 0, checked.stdout + checked.stderr
    answer_json = json.loads(checked.stdout)  # the status is degraded: verified, and said so
    assert answer_json["result"] == "degraded"
    assert answer_json["log"]["witnesses"] == [witness.vkey.split("+")[0]]

    other = load_or_create_key(tmp_path / "other-witness").verifier.vkey
    code, out = _verify(srv, good, *keys, "--witness", other, "--min-witnesses", "2")
    assert code == 4 and "fewer than --min-witnesses 2" in out

    # The proof beside the signature altered: refused.
    altered = json.loads(json.dumps(status))
    first = bytearray(base64.b64decode(altered["log"]["inclusion"][0])) if altered["log"]["inclusion"] else None
    if first is None:
        altered["log"]["inclusion"] = [base64.b64encode(bytes(32)).decode()]
    else:
        first[0] ^= 1
        altered["log"]["inclusion"][0] = base64.b64encode(bytes(first)).decode()
    (tmp_path / "altered.json").write_text(json.dumps(altered))
    code, out = _verify(srv, tmp_path / "altered.json", *keys)
    assert code == 4 and "differs from the one inside the signed document" in out

    # The same alteration signed by the CA itself: the signature holds, the inclusion proof does not.
    payload = {k: v for k, v in altered.items() if k != "jws"}
    (tmp_path / "resigned.json").write_text(json.dumps(_resign(srv, payload)))
    code, out = _verify(srv, tmp_path / "resigned.json", *keys)
    assert code == 4 and "log inclusion proof" in out

    # A genuine proof, but of the admission, under a status that says degraded.
    with srv.client(srv.token("auditor")) as a:
        answer = a.get(f"/v1/certificates/{cert['id']}").json()
    assert answer["log"]["entry_seq"] < status["log"]["entry_seq"]
    swapped = {**payload, "log": answer["log"]}
    (tmp_path / "swapped.json").write_text(json.dumps(_resign(srv, swapped)))
    code, out = _verify(srv, tmp_path / "swapped.json", *keys)
    assert code == 4 and "its log entry is the admission" in out

    # The certificate answer itself verifies against its admission entry.
    (tmp_path / "cert.json").write_text(json.dumps(answer))
    code, out = _verify(srv, tmp_path / "cert.json", "--log-key", log_key)
    assert code == 0 and out.startswith("VALID certificate"), out

    # Without --log-key nothing is claimed about the log; with it, a document without a proof fails.
    code, out = _verify(srv, good)
    assert code == 0 and "not checked" in out
    bare = _resign(srv, {**payload, "log": None})
    (tmp_path / "bare.json").write_text(json.dumps(bare))
    code, out = _verify(srv, tmp_path / "bare.json", *keys)
    assert code == 4 and "carries no log proof" in out
