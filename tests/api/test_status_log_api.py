"""Status documents and certificates carry the log proof of the entry behind them (SPEC §13), checked here with
the independently written verifier (app.transparency.verify) against the checkpoint the log signed."""

from __future__ import annotations

import base64
import json
from collections.abc import Iterator
from typing import Any

import jwt
import pytest
from fastapi.testclient import TestClient

from app import jsonio
from app.config import Settings
from app.main import create_app
from app.transparency import verify
from app.transparency.checkpoint import open_checkpoint
from app.transparency.note import Verifier
from app.transparency.verify import ProofError

pytestmark = pytest.mark.both_databases

JOBS = [{"id": "leg-1", "release": 0, "wcet": 1, "deadline": 10}]


@pytest.fixture
def slow_log_client(settings: Settings, client: TestClient) -> Iterator[TestClient]:
    """An app whose checkpointer publishes only when the test says so (after the start-up checkpoint).

    Its checkpointer thread, which would publish a decision within PROMPT_MS, is stopped, and so is that of
    `client`'s app on the same database (the `auth` fixture makes tokens through it)."""
    client.app.state.tlog.checkpointer.stop()  # type: ignore[attr-defined]
    app = create_app(settings.model_copy(update={"checkpoint_interval_ms": 3_600_000}))
    with TestClient(app, base_url="http://127.0.0.1") as c:
        c.app.state.tlog.checkpointer.stop()  # type: ignore[attr-defined]
        yield c


def _publish(client: TestClient) -> None:
    client.app.state.tlog.checkpointer.publish_if_due(force=True)  # type: ignore[attr-defined]


def _post(client: TestClient, path: str, body: Any, headers: dict[str, str]) -> Any:
    return client.post(path, content=jsonio.dumps(body), headers={**headers, "Content-Type": "application/json"})


def _admit(client: TestClient, auth: Any) -> dict[str, Any]:
    r = _post(client, "/v1/admissions", {"robot_id": "amr-1", "jobs": JOBS}, auth("fleet"))
    assert r.status_code == 201, r.text
    cert: dict[str, Any] = jsonio.loads(r.content)["certificate"]
    return cert


def check_log(client: TestClient, log: dict[str, Any]) -> dict[str, Any]:
    """Verify a `log` object as a robot would; return the entry it proves."""
    key = Verifier.parse(client.get("/v1/log/key").text.strip())
    cp, _ = open_checkpoint(log["checkpoint"], key)
    leaf = verify.leaf_hash(log["entry"].encode("utf-8"))
    verify.verify_inclusion(log["entry_seq"] - 1, cp.size, leaf, [base64.b64decode(h) for h in log["inclusion"]],
                            cp.root_hash)
    entry: dict[str, Any] = json.loads(log["entry"])
    assert entry["seq"] == log["entry_seq"]
    return entry


def test_the_status_proves_the_admission_entry_once_a_checkpoint_covers_it(slow_log_client: TestClient,
                                                                          auth: Any) -> None:
    client = slow_log_client
    cert = _admit(client, auth)
    before = client.get(f"/v1/certificates/{cert['id']}/status").json()
    assert before["status"] == "valid" and before["log"] is None  # not in a checkpoint yet
    _publish(client)
    doc = client.get(f"/v1/certificates/{cert['id']}/status").json()
    entry = check_log(client, doc["log"])
    assert (entry["kind"], entry["certificate_id"]) == ("admission", cert["id"])
    # The proof is inside the signed payload: the CA vouches for which entry stands behind the status.
    payload = jwt.decode(doc["jws"], options={"verify_signature": False})
    assert payload["log"] == doc["log"]


def test_a_revocation_is_proved_by_the_revocation_entry(slow_log_client: TestClient, auth: Any) -> None:
    client = slow_log_client
    cert = _admit(client, auth)
    r = _post(client, f"/v1/certificates/{cert['id']}/revoke", {"comment": "lost"}, auth("fleet"))
    assert r.status_code == 200, r.text
    _publish(client)
    doc = client.get(f"/v1/certificates/{cert['id']}/status").json()
    assert doc["status"] == "revoked"
    entry = check_log(client, doc["log"])
    assert entry["kind"] == "revocation" and entry["body"]["status"] == "revoked"
    assert entry["certificate_id"] == cert["id"]


def test_the_certificate_carries_the_proof_of_its_admission(slow_log_client: TestClient, auth: Any) -> None:
    client = slow_log_client
    cert = _admit(client, auth)
    r = _post(client, f"/v1/certificates/{cert['id']}/revoke", {}, auth("fleet"))
    assert r.status_code == 200
    _publish(client)
    got = client.get(f"/v1/certificates/{cert['id']}", headers=auth("auditor")).json()
    entry = check_log(client, got["log"])
    assert (entry["kind"], entry["certificate_id"]) == ("admission", cert["id"])


def test_an_altered_proof_or_entry_does_not_verify(slow_log_client: TestClient, auth: Any) -> None:
    client = slow_log_client
    cert = _admit(client, auth)
    _admit(client, auth)  # a second leaf, so the proof is not empty
    _publish(client)
    log = client.get(f"/v1/certificates/{cert['id']}/status").json()["log"]
    assert log["inclusion"]
    bad = dict(log, inclusion=[base64.b64encode(bytes(32)).decode()] + log["inclusion"][1:])
    with pytest.raises(ProofError):
        check_log(client, bad)
    with pytest.raises(ProofError):
        check_log(client, dict(log, entry=log["entry"].replace('"admission"', '"status"')))
