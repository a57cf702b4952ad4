"""The robot's view of the certificate status: fetched, verified offline, kept until next_update, else ERROR."""

from __future__ import annotations

import base64
import json
from datetime import datetime, timezone
from typing import Any

import httpx
from cryptography.hazmat.primitives.asymmetric.ed25519 import Ed25519PrivateKey
from cryptography.hazmat.primitives.serialization import Encoding, PublicFormat
from veriros_bridge.client import CAClient
from veriros_bridge.status import ERROR, OK, UNVERIFIED, WARN, StatusTracker

KEY = Ed25519PrivateKey.generate()
OTHER = Ed25519PrivateKey.generate()
T0 = 1_800_000_000.0


def b64(data: bytes) -> str:
    return base64.urlsafe_b64encode(data).rstrip(b"=").decode()


def jwks() -> dict[str, Any]:
    x = KEY.public_key().public_bytes(Encoding.Raw, PublicFormat.Raw)
    return {"keys": [{"kty": "OKP", "crv": "Ed25519", "x": b64(x), "kid": "k1", "alg": "EdDSA", "use": "sig"}]}


def rfc3339(t: float) -> str:
    return datetime.fromtimestamp(t, timezone.utc).isoformat().replace("+00:00", "Z")


def signed_status(status: str, reason: str | None, *, next_update: float, key: Ed25519PrivateKey = KEY,
                  cert_id: str = "cert_a", through: int = 7) -> dict[str, Any]:
    fields = {"certificate_id": cert_id, "status": status, "reason": reason, "property_id": None,
              "since": rfc3339(T0 - 10), "evaluated_through": through, "produced_at": rfc3339(T0),
              "next_update": rfc3339(next_update)}
    head = b64(json.dumps({"alg": "EdDSA", "kid": "k1", "typ": "veriros-status+jwt"}).encode())
    body = b64(json.dumps(fields).encode())
    sig = b64(key.sign(f"{head}.{body}".encode()))
    return {**fields, "jws": f"{head}.{body}.{sig}"}


class FakeCA:
    """Answers GET .../status with whatever `answer` holds (a document, an HTTP status, or a dropped line)."""

    def __init__(self) -> None:
        self.answer: Any = None

    def __call__(self, request: httpx.Request) -> httpx.Response:
        if isinstance(self.answer, int):
            return httpx.Response(self.answer, json={"error": {"code": "x", "message": "down"}})
        if self.answer is None:
            raise httpx.ConnectError("refused", request=request)
        return httpx.Response(200, json=self.answer)


def tracker(ca: FakeCA, clock: list[float]) -> StatusTracker:
    client = CAClient("http://ca.test", "tok", transport=httpx.MockTransport(ca))
    return StatusTracker(client, "cert_a", jwks(), clock=lambda: clock[0])


def test_levels_follow_the_verified_status_and_the_key_values_are_spec_ordered() -> None:
    ca, clock = FakeCA(), [T0]
    t = tracker(ca, clock)
    ca.answer = signed_status("valid", None, next_update=T0 + 60)
    st = t.poll()
    assert (st.level, st.message, st.verified) == (OK, "valid", True)
    assert [k for k, _ in st.key_values()] == ["certificate_id", "status", "reason", "property_id", "since",
                                               "evaluated_through"]
    assert dict(st.key_values())["reason"] == "" and dict(st.key_values())["evaluated_through"] == "7"
    ca.answer = signed_status("degraded", "robustness", next_update=T0 + 60)
    assert (t.poll().level, t.current().message) == (WARN, "robustness")
    ca.answer = signed_status("revoked", "superseded", next_update=T0 + 60)
    assert t.poll().level == ERROR


def test_the_last_verified_status_holds_until_next_update_then_error_status_unverified() -> None:
    ca, clock = FakeCA(), [T0]
    t = tracker(ca, clock)
    ca.answer = signed_status("valid", None, next_update=T0 + 30)
    assert t.poll().level == OK
    ca.answer = None  # the CA is gone
    clock[0] = T0 + 29
    assert t.poll().level == OK  # still within next_update: the signed answer is still good
    clock[0] = T0 + 31
    st = t.poll()
    assert (st.level, st.reason, st.verified) == (ERROR, UNVERIFIED, False) and "expired" in (st.detail or "")
    ca.answer = 503
    assert t.poll().reason == UNVERIFIED


def test_a_forged_stale_or_foreign_status_is_not_believed() -> None:
    ca, clock = FakeCA(), [T0]
    t = tracker(ca, clock)
    ca.answer = signed_status("valid", None, next_update=T0 + 60, key=OTHER)
    st = t.poll()
    assert st.reason == UNVERIFIED and "bad signature" in (st.detail or "")
    ca.answer = signed_status("valid", None, next_update=T0 - 1)
    assert "stale" in (t.poll().detail or "")
    ca.answer = signed_status("valid", None, next_update=T0 + 60, cert_id="cert_b")
    assert "signed for 'cert_b'" in (t.poll().detail or "")


def test_wait_evaluated_returns_once_the_ca_has_seen_the_last_tuple() -> None:
    ca, clock = FakeCA(), [T0]
    t = tracker(ca, clock)
    answers = iter([signed_status("valid", None, next_update=T0 + 60, through=5),
                    signed_status("revoked", "robustness", next_update=T0 + 60, through=9)])

    def sleep(_s: float) -> None:
        ca.answer = next(answers)

    ca.answer = signed_status("valid", None, next_update=T0 + 60, through=3)
    st = t.wait_evaluated(9, timeout=30, sleep=sleep)
    assert (st.status, st.evaluated_through) == ("revoked", 9)
