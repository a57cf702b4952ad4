"""POST/GET/DELETE /v1/tokens (admin only), token expiry and the audit log of token events."""

from __future__ import annotations

from collections.abc import Callable
from datetime import datetime, timedelta, timezone
from typing import Any

import pytest
from fastapi.testclient import TestClient
from sqlmodel import Session

from app import audit
from app.auth import create_token
from app.config import Settings

pytestmark = pytest.mark.both_databases


def test_admin_creates_lists_and_revokes_a_token_over_http(client: TestClient, auth: Any,
                                                           settings: Settings) -> None:
    admin = auth("admin")
    r = client.post("/v1/tokens", json={"role": "robot", "robot_id": "amr-7", "label": "bay 3", "expires_in": "2h"},
                    headers=admin)
    assert r.status_code == 201, r.text
    made = r.json()
    assert made["role"] == "robot" and made["robot_id"] == "amr-7" and made["state"] == "active"
    assert made["expires_at"] is not None and r.headers["cache-control"] == "no-store"
    secret = made["token"]
    assert client.get("/v1/certificates/none", headers={"Authorization": f"Bearer {secret}"}).status_code == 404

    listed = client.get("/v1/tokens", headers=admin)
    assert listed.status_code == 200
    assert made["id"] in {t["id"] for t in listed.json()["tokens"]}
    assert secret.split(".")[1] not in listed.text and "secret" not in listed.text

    gone = client.delete(f"/v1/tokens/{made['id']}", headers=admin)
    assert gone.status_code == 200 and gone.json()["state"] == "revoked"
    assert client.get("/v1/certificates/none", headers={"Authorization": f"Bearer {secret}"}).status_code == 401

    events = [(e["event"], e["token_id"]) for e in audit.read(settings.data_dir)]
    assert ("token.created", made["id"]) in events and ("token.revoked", made["id"]) in events
    assert all(secret.split(".")[1] not in str(e) for e in audit.read(settings.data_dir))


def test_only_admin_manages_tokens(client: TestClient, auth: Any) -> None:
    for role in ("fleet", "auditor"):
        h = auth(role)
        assert client.get("/v1/tokens", headers=h).status_code == 403
        assert client.post("/v1/tokens", json={"role": "admin"}, headers=h).status_code == 403
    assert client.get("/v1/tokens").status_code == 401


def test_bad_token_requests_name_the_field(client: TestClient, auth: Any) -> None:
    admin = auth("admin")
    for body, field in (({"role": "root"}, "role"), ({"role": "robot"}, "robot_id"),
                        ({"role": "fleet", "expires_in": "soon"}, "expires_in"),
                        ({"role": "fleet", "expires_in": "0s"}, "expires_in"),
                        ({"role": "fleet", "colour": "red"}, "colour")):
        r = client.post("/v1/tokens", json=body, headers=admin)
        assert r.status_code == 422, (body, r.text)
        assert r.json()["error"]["field"] == field, r.text
    assert client.delete("/v1/tokens/tk_0000000000000000", headers=admin).status_code == 404
    whole = client.post("/v1/tokens", json={"role": "fleet"}, headers=admin).json()["token"]
    r = client.delete(f"/v1/tokens/{whole}", headers=admin)
    assert r.status_code == 422 and whole.split(".")[1] not in r.text


def test_an_expired_token_is_401(client: TestClient, make_token: Callable[..., str]) -> None:
    with Session(client.app.state.engine) as s:  # type: ignore[attr-defined]
        past, _ = create_token(s, "auditor", expires_at=datetime.now(timezone.utc) - timedelta(seconds=1))
        future, _ = create_token(s, "auditor", expires_at=datetime.now(timezone.utc) + timedelta(hours=1))
    r = client.get("/v1/certificates", headers={"Authorization": f"Bearer {past}"})
    assert r.status_code == 401 and "expired" in r.json()["error"]["message"]
    assert client.get("/v1/certificates", headers={"Authorization": f"Bearer {future}"}).status_code == 200


def test_an_unwritable_audit_log_is_503_not_500(client: TestClient, auth: Any, settings: Settings) -> None:
    admin = auth("admin")
    path = settings.data_dir / audit.AUDIT_FILE
    path.unlink(missing_ok=True)
    path.mkdir()  # cannot be opened for appending, whoever runs the tests
    r = client.post("/v1/tokens", json={"role": "fleet"}, headers=admin)
    assert r.status_code == 503 and "audit log" in r.json()["error"]["message"], r.text
