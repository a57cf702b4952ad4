"""The bridge's documented copies of server code agree with the server (exact decimals, offline verification).

veriros_bridge must not import `app`; it carries its own `decimals` and `verify`. These tests feed both sides
the same values and the same genuine and tampered tokens, so the copies cannot drift apart unnoticed.
"""

from __future__ import annotations

import base64
import json
from collections.abc import Callable
from decimal import Decimal
from typing import Any

import pytest
from fastapi.testclient import TestClient
from hypothesis import given
from hypothesis import strategies as st
from veriros_bridge.decimals import canonical_text, scaled_text
from veriros_bridge.errors import VerificationFailed
from veriros_bridge.verify import verify_certificate, verify_status

from app.certs.verify import verify_certificate as server_verify_certificate
from app.certs.verify import verify_signed_document as server_verify_document
from app.errors import VerificationFailed as ServerVerificationFailed
from app.numbers import canonical_text as server_canonical_text
from app.numbers import scaled_text as server_scaled_text


@given(st.decimals(allow_nan=False, allow_infinity=False, places=None, min_value=-10**15, max_value=10**15))
def test_canonical_text_is_the_servers(d: Decimal) -> None:
    assert canonical_text(d) == server_canonical_text(d)


@given(st.integers(min_value=-10**30, max_value=10**30), st.integers(min_value=0, max_value=12))
def test_scaled_text_is_the_servers(v: int, places: int) -> None:
    assert scaled_text(v, places) == server_scaled_text(v, places)


def _b64(data: bytes) -> str:
    return base64.urlsafe_b64encode(data).rstrip(b"=").decode()


def _unb64(seg: str) -> bytes:
    return base64.urlsafe_b64decode(seg + "=" * (-len(seg) % 4))


def _retouch(token: str, edit: Callable[[dict[str, Any]], None], *, part: int = 1) -> str:
    """The token with its header (part 0) or payload (part 1) edited and the old signature kept."""
    segs = token.split(".")
    doc = json.loads(_unb64(segs[part]), parse_float=Decimal)
    edit(doc)
    segs[part] = _b64(json.dumps(doc, default=str, separators=(",", ":")).encode())
    return ".".join(segs)


def _server_ok(token: str, jwks: Any, doc: bool = False) -> bool:
    try:
        (server_verify_document if doc else server_verify_certificate)(token, jwks)
    except ServerVerificationFailed:
        return False
    return True


def _bridge_ok(token: str, jwks: Any, cert_id: str | None = None) -> bool:
    try:
        if cert_id is None:
            verify_certificate(token, jwks)
        else:
            verify_status(token, jwks, certificate_id=cert_id)
    except VerificationFailed:
        return False
    return True


@pytest.fixture
def issued(client: TestClient, auth: Callable[..., dict[str, str]], cases: dict[str, Any]) -> dict[str, Any]:
    req = {**cases["A"]["request"], "properties": {"timing": [{"id": "leg_deadlines"}]}}
    r = client.post("/v1/admissions", json=req, headers=auth("fleet"))
    assert r.status_code == 201, r.text
    cert = r.json()["certificate"]
    jwks = client.get("/.well-known/jwks.json").json()
    status = client.get(f"/v1/certificates/{cert['id']}/status").json()
    return {"jws": cert["jws"], "id": cert["id"], "jwks": jwks, "status": status["jws"]}


def test_both_verifiers_accept_a_genuine_certificate_and_status(issued: dict[str, Any]) -> None:
    ours = verify_certificate(issued["jws"], issued["jwks"])
    theirs = server_verify_certificate(issued["jws"], issued["jwks"])
    assert ours["payload"] == theirs["payload"] and ours["certificate_id"] == issued["id"]
    assert verify_status(issued["status"], issued["jwks"], certificate_id=issued["id"])["status"] == "valid"
    assert _server_ok(issued["status"], issued["jwks"], doc=True)


TAMPERINGS: dict[str, Callable[[dict[str, Any]], None]] = {
    "wcet": lambda p: p["properties"]["schedulability"]["jobs"][0].__setitem__("wcet", Decimal("3.5")),
    "jobset hash": lambda p: p["bindings"].__setitem__("jobset_sha256", "0" * 64),
    "subject": lambda p: p.__setitem__("sub", "another-robot"),
    "expired": lambda p: p.__setitem__("exp", 1),
}


@pytest.mark.parametrize("what", sorted(TAMPERINGS))
def test_both_verifiers_refuse_the_same_tampered_payloads(issued: dict[str, Any], what: str) -> None:
    token = _retouch(issued["jws"], TAMPERINGS[what])
    assert _server_ok(token, issued["jwks"]) is False
    assert _bridge_ok(token, issued["jwks"]) is False


@pytest.mark.parametrize("header", [{"alg": "none"}, {"alg": "HS256"}, {"kid": "other"}, {"typ": "JWT"},
                                    {"crit": ["b64"]}])
def test_both_verifiers_refuse_the_same_headers(issued: dict[str, Any], header: dict[str, Any]) -> None:
    token = _retouch(issued["jws"], lambda h: h.update(header), part=0)
    assert _server_ok(token, issued["jwks"]) is False
    assert _bridge_ok(token, issued["jwks"]) is False


def test_a_status_for_another_certificate_or_as_a_certificate_is_refused(issued: dict[str, Any]) -> None:
    with pytest.raises(VerificationFailed, match="signed for"):
        verify_status(issued["status"], issued["jwks"], certificate_id="cert_other")
    with pytest.raises(VerificationFailed, match="wrong typ"):
        verify_status(issued["jws"], issued["jwks"], certificate_id=issued["id"])
    stale = _retouch(issued["status"], lambda p: p.__setitem__("next_update", "2020-01-01T00:00:00Z"))
    assert _bridge_ok(stale, issued["jwks"], issued["id"]) is False  # the signature no longer matches either
