"""Every endpoint x every kind of caller → the answer SPEC §8 names (401 no/unknown token, 403 wrong role)."""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any

import pytest
from fastapi.testclient import TestClient
from sqlmodel import Session

from app import jsonio
from app.auth import revoke_token
from tests.conftest import CASES
from tests.security.support import admit, error_shape_ok, leg_tuple, post_json, snapshot

OWN_ROBOT = CASES["A"]["request"]["robot_id"]
OTHER_ROBOT = "amr-someone-else"
ROLES = ("none", "unknown", "revoked", "admin", "fleet", "auditor", "robot_own", "robot_other")

# Who may call what (SPEC §8). "ok" is the endpoint's success status; everyone else gets 401 or 403.
ANYONE = frozenset(ROLES)
FLEET = frozenset({"admin", "fleet"})
FLEET_AUDITOR = frozenset({"admin", "fleet", "auditor"})
CERT_READERS = frozenset({"admin", "fleet", "auditor", "robot_own"})
AUDITOR = frozenset({"admin", "auditor"})
ITS_ROBOT = frozenset({"robot_own"})


@dataclass(frozen=True)
class Endpoint:
    method: str
    path: str                                   # "{id}" is replaced by a fresh certificate's id
    allowed: frozenset[str]
    ok: int
    body: Callable[[dict[str, Any]], Any] | None = None
    fresh_cert: bool = field(default=False)     # the call changes the certificate: give each caller its own

    @property
    def label(self) -> str:
        return f"{self.method} {self.path}"


ENDPOINTS = [
    Endpoint("POST", "/v1/admissions", FLEET, 201, lambda c: CASES["A"]["request"]),
    Endpoint("POST", "/v1/repairs", FLEET, 200, lambda c: {"jobs": CASES["B"]["request"]["jobs"]}),
    Endpoint("GET", "/v1/certificates", FLEET_AUDITOR, 200),
    Endpoint("GET", "/v1/certificates/{id}", CERT_READERS, 200),
    Endpoint("GET", "/v1/certificates/{id}/smt", FLEET_AUDITOR, 200),
    Endpoint("GET", "/v1/certificates/{id}/status", ANYONE, 200),
    Endpoint("GET", "/v1/revocations", ANYONE, 200),
    Endpoint("POST", "/v1/certificates/{id}/evidence", ITS_ROBOT, 202,
             lambda c: {"tuples": [leg_tuple(c, 1)]}, fresh_cert=True),
    Endpoint("GET", "/v1/certificates/{id}/evidence", FLEET_AUDITOR, 200),
    Endpoint("POST", "/v1/certificates/{id}/revoke", FLEET, 200, lambda c: {"comment": "auth matrix"},
             fresh_cert=True),
    Endpoint("POST", "/v1/certificates/{id}/recertify", FLEET, 201, lambda c: {}, fresh_cert=True),
    Endpoint("GET", "/v1/ledger/head", AUDITOR, 200),
    Endpoint("GET", "/v1/ledger/verify", AUDITOR, 200),
    Endpoint("GET", "/v1/ledger/entries", AUDITOR, 200),
    Endpoint("GET", "/.well-known/jwks.json", ANYONE, 200),
    Endpoint("GET", "/healthz", ANYONE, 200),
    Endpoint("GET", "/metrics", ANYONE, 200),
    Endpoint("GET", "/openapi.json", ANYONE, 200),
]


def expected(ep: Endpoint, role: str) -> int:
    if role in ep.allowed:
        return ep.ok
    return 401 if role in ("none", "unknown", "revoked") else 403


@pytest.fixture
def callers(client: TestClient, make_token: Callable[..., str]) -> dict[str, dict[str, str]]:
    """Request headers for every kind of caller, tokens made in the running app's database."""
    revoked = make_token("fleet")
    with Session(client.app.state.engine) as s:  # type: ignore[attr-defined]
        revoke_token(s, revoked.split(".")[0].removeprefix("vr_"))

    def bearer(token: str) -> dict[str, str]:
        return {"Authorization": f"Bearer {token}"}

    return {
        "none": {},
        "unknown": bearer("vr_tk_0123456789abcdef.not-a-real-secret"),
        "revoked": bearer(revoked),
        "admin": bearer(make_token("admin")),
        "fleet": bearer(make_token("fleet")),
        "auditor": bearer(make_token("auditor")),
        "robot_own": bearer(make_token("robot", OWN_ROBOT)),
        "robot_other": bearer(make_token("robot", OTHER_ROBOT)),
    }


@pytest.mark.parametrize("ep", ENDPOINTS, ids=lambda e: e.label)
def test_every_role_gets_the_answer_spec_names(client: TestClient, callers: dict[str, dict[str, str]],
                                               ep: Endpoint) -> None:
    shared = admit(client, callers["fleet"], CASES["A"]["request"])
    got: dict[str, int] = {}
    bad_shape: list[str] = []
    for role in ROLES:
        cert = admit(client, callers["fleet"], CASES["A"]["request"]) if ep.fresh_cert else shared
        path = ep.path.replace("{id}", cert["id"])
        kwargs: dict[str, Any] = {"headers": dict(callers[role])}
        if ep.body is not None:
            kwargs["content"] = jsonio.dumps(ep.body(cert)).encode()
            kwargs["headers"]["Content-Type"] = "application/json"
        r = client.request(ep.method, path, **kwargs)
        got[role] = r.status_code
        if r.status_code >= 400 and not error_shape_ok(r):
            bad_shape.append(f"{role}: {r.text[:200]}")
        if r.status_code == 401:
            assert r.json()["error"]["code"] == "unauthenticated", r.text
        if r.status_code == 403:
            assert r.json()["error"]["code"] == "forbidden", r.text
    want = {role: expected(ep, role) for role in ROLES}
    assert got == want, f"{ep.label}: got {got}"
    assert not bad_shape, bad_shape


def test_a_refused_caller_changes_nothing(client: TestClient, callers: dict[str, dict[str, str]],
                                          settings: Any) -> None:
    """403/401 on writes are decided before anything is stored: ledger, certificates and statuses unchanged."""
    cert = admit(client, callers["fleet"], CASES["A"]["request"])
    before = snapshot(settings.data_dir)
    for role in ("none", "unknown", "revoked", "auditor", "robot_own", "robot_other"):
        assert post_json(client, "/v1/admissions", CASES["A"]["request"], callers[role]).status_code in (401, 403)
        assert post_json(client, f"/v1/certificates/{cert['id']}/revoke", {}, callers[role]).status_code in (401, 403)
        assert post_json(client, f"/v1/certificates/{cert['id']}/recertify", {},
                         callers[role]).status_code in (401, 403)
    for role in ("none", "unknown", "revoked", "admin", "fleet", "auditor", "robot_other"):
        r = post_json(client, f"/v1/certificates/{cert['id']}/evidence", {"tuples": [leg_tuple(cert, 1)]},
                      callers[role])
        assert r.status_code in (401, 403), (role, r.text)
    assert snapshot(settings.data_dir) == before
    assert client.get(f"/v1/certificates/{cert['id']}/status").json()["status"] == "valid"


@pytest.mark.both_databases
def test_a_robot_cannot_see_another_robots_certificate_in_any_form(client: TestClient,
                                                                   callers: dict[str, dict[str, str]]) -> None:
    """The other robot learns nothing beyond 403: no payload, no JWS, no evidence in the error body."""
    cert = admit(client, callers["fleet"], CASES["A"]["request"])
    for path in (f"/v1/certificates/{cert['id']}", f"/v1/certificates/{cert['id']}/smt",
                 f"/v1/certificates/{cert['id']}/evidence", "/v1/certificates", "/v1/ledger/entries"):
        r = client.get(path, headers=callers["robot_other"])
        assert r.status_code == 403, (path, r.text)
        assert cert["jws"] not in r.text and cert["payload"]["pta"]["hash"] not in r.text


@pytest.mark.parametrize("header", ["Basic Zm9vOmJhcg==", "Bearer", "Bearer ", "bearer  ", "Token abc",
                                    "Bearer vr_", "Bearer vr_.", "Bearer vr_tk_x.", "Bearer " + "x" * 20000])
def test_malformed_authorization_headers_are_401(client: TestClient, header: str) -> None:
    r = client.get("/v1/certificates", headers={"Authorization": header})
    assert r.status_code == 401, r.text
    assert error_shape_ok(r) and r.json()["error"]["code"] == "unauthenticated"


def test_a_token_of_one_database_is_unknown_to_another(client: TestClient, callers: dict[str, dict[str, str]],
                                                       tmp_path: Any) -> None:
    """Tokens live in the CA's own database; a token minted by another CA instance is just unknown."""
    from app.config import Settings
    from app.main import create_app

    other = create_app(Settings(data_dir=tmp_path / "other-ca"))
    with TestClient(other, base_url="http://127.0.0.1") as c2:
        assert c2.get("/v1/certificates", headers=callers["admin"]).status_code == 401


@pytest.mark.parametrize("path", ["/v1/admissions", "/v1/repairs"])
def test_no_token_is_401_even_with_a_malformed_body(client: TestClient, path: str) -> None:
    r = client.post(path, content=b"{", headers={"Content-Type": "application/json"})
    assert r.status_code == 401, r.text
