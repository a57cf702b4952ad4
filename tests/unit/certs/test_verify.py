"""app.certs: canonical hashes, key storage and rotation, JWS sign/verify, offline certificate checks."""

from __future__ import annotations

import base64
import copy
import hashlib
import hmac
import json
import os
import stat
import time
from decimal import Decimal
from pathlib import Path
from typing import Any

import jwt
import pytest
import rfc8785
from cryptography.hazmat.primitives.asymmetric.ed25519 import Ed25519PrivateKey
from hypothesis import given, settings
from hypothesis import strategies as st

from app.certs import (
    TYP_CERT,
    TYP_LEDGER_HEAD,
    TYP_REVOCATIONS,
    TYP_STATUS,
    KeyStore,
    KeyStoreError,
    canonical_json,
    derive_pta,
    jobset_document,
    jobset_sha256,
    payload_json,
    pta_hash,
    sign,
    verify_any,
    verify_certificate,
    verify_jws,
    verify_signed_document,
)
from app.certs.canonical import exact_text
from app.certs.keys import jwk_thumbprint
from app.errors import InvalidInput, VerificationFailed
from app.gate.model import JobSet

D = Decimal
NOW = 1765650000


def b64url(data: bytes) -> str:
    return base64.urlsafe_b64encode(data).rstrip(b"=").decode()


def b64url_decode(seg: str) -> bytes:
    return base64.urlsafe_b64decode(seg + "=" * (-len(seg) % 4))


@pytest.fixture
def store(tmp_path: Path) -> KeyStore:
    ks = KeyStore(tmp_path / "data")
    ks.ensure()
    return ks


# -- canonical JSON and hashes --------------------------------------------------------------------------


def test_jobset_sha256_equals_hand_computed_value() -> None:
    jobs = JobSet.from_tuples([("leg-1", "0", "1.50", "4"), ('leg-é"2', "4.0", "2", "0.0000001E+7")]).jobs
    # RFC 8785: members sorted by key, no whitespace, numbers as canonical decimal strings, request order kept.
    text = (
        '[{"deadline":"4","id":"leg-1","release":"0","wcet":"1.5"},'
        '{"deadline":"1","id":"leg-\u00e9\\"2","release":"4","wcet":"2"}]'
    )
    assert canonical_json(jobset_document(jobs)) == text.encode("utf-8")
    assert jobset_sha256(jobs) == hashlib.sha256(text.encode("utf-8")).hexdigest()


def test_jobset_hash_depends_on_order_and_exact_value() -> None:
    a = JobSet.from_tuples([("x", "0", "0.1", "1"), ("y", "0", "0.2", "1")]).jobs
    b = JobSet.from_tuples([("y", "0", "0.2", "1"), ("x", "0", "0.1", "1")]).jobs
    c = JobSet.from_tuples([("x", "0", "0.10000000000000001", "1"), ("y", "0", "0.2", "1")]).jobs
    assert len({jobset_sha256(a), jobset_sha256(b), jobset_sha256(c)}) == 3


_json_values = st.recursive(
    st.none()
    | st.booleans()
    | st.integers(-(2**53) + 1, 2**53 - 1)
    | st.text()
    | st.floats(allow_nan=False, allow_infinity=False),
    lambda inner: (
        st.lists(inner, max_size=4)
        | st.dictionaries(st.text(max_size=4) | st.sampled_from("abAB_~"), inner, max_size=4)
    ),
    max_leaves=20,
)


@settings(max_examples=300, deadline=None)
@given(_json_values)
def test_canonical_json_is_byte_identical_to_rfc8785(value: Any) -> None:
    assert canonical_json(value) == rfc8785.dumps(value)


def test_canonical_json_fast_path_escapes_like_rfc8785() -> None:
    doc = [{"id": 'a\u0000\u001f\u007f\b\f\n\r\t"\\/\u2028é😀', "n": 2**53 - 1, "t": True, "z": None}]
    assert canonical_json(doc) == rfc8785.dumps(doc)
    with pytest.raises(TypeError, match="exceeds safe integer"):
        canonical_json([2**53])
    with pytest.raises(TypeError, match="UTF-8"):
        canonical_json(["\ud800"])


def test_exact_text_never_rounds() -> None:
    value = D("6.8660717971410070867042665563E-28")
    assert exact_text(value) == "0.00000000000000000000000000068660717971410070867042665563"
    assert exact_text(D("-0.000")) == "0" and exact_text(D("1E+3")) == "1000" and exact_text(D("2.40")) == "2.4"


def test_canonical_json_refuses_decimals() -> None:
    with pytest.raises(TypeError, match="Decimal"):
        canonical_json({"a": [D("2.4")]})
    assert canonical_json({"b": 1, "a": [2.5, "x", None, True]}) == b'{"a":[2.5,"x",null,true],"b":1}'


def test_pta_hash_of_request_object_and_derived_pta() -> None:
    pta = {"format": "x", "n": D("2.50"), "m": 3}
    assert pta_hash(pta) == "sha256:" + hashlib.sha256(b'{"format":"x","m":3,"n":2.5}').hexdigest()
    with pytest.raises(InvalidInput, match="would be changed by RFC 8785"):
        pta_hash({"n": D("0.10000000000000000001")})

    jobs = JobSet.from_tuples([("leg-1", "0", "3.6", "6"), ("leg-2", "4", "2.0", "11")]).jobs
    props = {"timing": [{"id": "leg_deadlines"}], "probabilistic": [{"id": "perception_fail", "bound": D("0.05")}]}
    doc = derive_pta(jobs, props)
    assert doc == {
        "format": "veriros.pta/v1",
        "clocks": ["t"],
        "initial": "leg-1",
        "locations": [
            {"id": "leg-1", "release": "0", "wcet": "3.6", "deadline": "6"},
            {"id": "leg-2", "release": "4", "wcet": "2", "deadline": "11"},
        ],
        "edges": [{"from": "leg-1", "to": "leg-2", "event": "leg_done"}],
        "properties": ["leg_deadlines", "perception_fail"],
    }
    assert derive_pta(jobs, None)["properties"] == ["leg_deadlines"]
    assert pta_hash(doc) == "sha256:" + hashlib.sha256(canonical_json(doc)).hexdigest()
    assert pta_hash(derive_pta(jobs, props)) == pta_hash(doc)


# -- keys -----------------------------------------------------------------------------------------------


def test_key_files_modes_and_jwks_has_only_public_members(store: KeyStore) -> None:
    kid, _ = store.current()
    keys_dir = store.data_dir / "keys"
    assert stat.S_IMODE(os.stat(keys_dir).st_mode) == 0o700
    key_file = keys_dir / f"{kid}.pem"
    assert stat.S_IMODE(os.stat(key_file).st_mode) == 0o600
    jwks = store.jwks()
    assert [k["kid"] for k in jwks["keys"]] == [kid]
    (jwk,) = jwks["keys"]
    assert set(jwk) == {"kty", "crv", "x", "kid", "alg", "use"}
    assert "d" not in jwk
    assert (jwk["kty"], jwk["crv"], jwk["alg"], jwk["use"]) == ("OKP", "Ed25519", "EdDSA", "sig")
    assert jwk_thumbprint(jwk) == kid
    pem = key_file.read_text()
    body = "".join(pem.splitlines()[1:-1])
    assert body not in repr(store) and body not in json.dumps(jwks)


def test_key_dir_is_tightened_even_with_a_loose_umask(tmp_path: Path) -> None:
    old = os.umask(0)
    try:
        ks = KeyStore(tmp_path)
        kid = ks.ensure()
    finally:
        os.umask(old)
    assert stat.S_IMODE(os.stat(tmp_path / "keys").st_mode) == 0o700
    assert stat.S_IMODE(os.stat(tmp_path / "keys" / f"{kid}.pem").st_mode) == 0o600


def test_rfc8037_thumbprint_example() -> None:
    # RFC 8037 Appendix A.3: the RFC 7638 thumbprint of the example Ed25519 key.
    jwk = {"kty": "OKP", "crv": "Ed25519", "x": "11qYAYKxCrfVS_7TyWQHOg7hcvPapiMlrwIaaPcHURo"}
    assert jwk_thumbprint(jwk) == "kPrK_qmxVWaYVA9wwBF6Iuo3vVzz7TxHCTwXBygrS4k"


def test_ensure_is_idempotent_and_survives_a_new_process_view(store: KeyStore) -> None:
    kid = store.current()[0]
    assert store.ensure() == kid
    again = KeyStore(store.data_dir)
    assert again.ensure() == kid
    assert again.jwks() == store.jwks()


def test_rotate_keeps_old_tokens_verifying_and_new_tokens_use_new_kid(store: KeyStore) -> None:
    old_kid = store.current()[0]
    old_token = sign({"seq": 1, "hash": "0" * 64}, typ=TYP_LEDGER_HEAD, keystore=store)
    new_kid = store.rotate()
    assert new_kid != old_kid and store.current()[0] == new_kid
    jwks = store.jwks()
    assert [k["kid"] for k in jwks["keys"]] == [new_kid, old_kid]
    assert verify_jws(old_token, jwks, typ=TYP_LEDGER_HEAD)["seq"] == 1
    new_token = sign({"seq": 2, "hash": "1" * 64}, typ=TYP_LEDGER_HEAD, keystore=store)
    assert jwt.get_unverified_header(new_token)["kid"] == new_kid
    assert verify_jws(new_token, jwks, typ=TYP_LEDGER_HEAD)["seq"] == 2
    # Another KeyStore over the same directory (e.g. the server after `veriros keys rotate`) agrees.
    assert KeyStore(store.data_dir).current()[0] == new_kid


def test_current_before_ensure_and_corrupt_key_fail_without_key_material(tmp_path: Path) -> None:
    ks = KeyStore(tmp_path)
    with pytest.raises(KeyStoreError, match="ensure"):
        ks.current()
    kid = ks.ensure()
    path = tmp_path / "keys" / f"{kid}.pem"
    secret = path.read_text()
    path.write_text(secret.replace("MC4CAQAw", "MC4CAQBB"))
    with pytest.raises(KeyStoreError, match="not a readable PEM private key") as info:
        KeyStore(tmp_path).current()
    body = "".join(secret.splitlines()[1:-1])
    assert body[8:] not in str(info.value) and info.value.__cause__ is None and info.value.__suppress_context__


def test_current_file_must_name_a_kid(store: KeyStore) -> None:
    (store.data_dir / "keys" / "CURRENT").write_text("../../etc/passwd\n")
    with pytest.raises(KeyStoreError, match="does not name a key"):
        store.current()


# -- JWS ------------------------------------------------------------------------------------------------


def test_sign_verify_round_trip_header_and_payload(store: KeyStore) -> None:
    payload = {"certificate_id": "c-1", "status": "valid", "next_update": NOW + 60, "x": D("2.4")}
    token = sign(payload, typ=TYP_STATUS, keystore=store)
    header = jwt.get_unverified_header(token)
    assert header == {"alg": "EdDSA", "kid": store.current()[0], "typ": TYP_STATUS}
    assert verify_jws(token, store.jwks(), typ=TYP_STATUS, now=NOW) == payload
    # Any JOSE library verifies it with the published JWK.
    key = jwt.PyJWK(store.jwks()["keys"][0]).key
    raw = jwt.api_jws.decode(token, key, algorithms=["EdDSA"])
    assert raw == b'{"certificate_id":"c-1","status":"valid","next_update":1765650060,"x":2.4}'


@pytest.mark.parametrize(
    "text", ["0.1", "2.4", "123456789012.345678", "0.000000000000000001", "999999999999.999999", "3", "-7.25"]
)
def test_exact_numbers_round_trip(store: KeyStore, text: str) -> None:
    token = sign({"v": D(text), "list": [D(text)]}, typ=TYP_STATUS, keystore=store)
    assert b64url_decode(token.split(".")[1]) == f'{{"v":{text},"list":[{text}]}}'.encode()
    got = verify_jws(token, store.jwks(), typ=TYP_STATUS)
    assert got["v"] == D(text) and str(got["v"]) == str(D(text))
    assert got["list"] == [D(text)]


@settings(max_examples=200, deadline=None)
@given(st.decimals(allow_nan=False, allow_infinity=False, min_value=D("-1e12"), max_value=D("1e12"), places=None))
def test_any_decimal_round_trips_exactly(store_for_hypothesis: KeyStore, value: Decimal) -> None:
    data = payload_json({"v": value})
    assert b"E" not in data and b"e" not in data.replace(b'"v"', b"")
    token = sign({"v": value}, typ=TYP_STATUS, keystore=store_for_hypothesis)
    assert verify_jws(token, store_for_hypothesis.jwks(), typ=TYP_STATUS)["v"] == value


@pytest.fixture(scope="module")
def store_for_hypothesis(tmp_path_factory: pytest.TempPathFactory) -> KeyStore:
    ks = KeyStore(tmp_path_factory.mktemp("hyp"))
    ks.ensure()
    return ks


def test_payload_json_canonical_decimal_text() -> None:
    data = payload_json({"a": D("2.40"), "b": D("1E-7"), "c": D("-0.00"), "d": D("1E+3"), "f": 3.1})
    assert data == b'{"a":2.4,"b":0.0000001,"c":0,"d":1000,"f":3.1}'
    with pytest.raises(ValueError, match="non-finite"):
        payload_json({"a": D("NaN")})
    with pytest.raises(ValueError):
        payload_json({"a": float("inf")})


def test_unknown_typ_is_refused_when_signing(store: KeyStore) -> None:
    with pytest.raises(ValueError, match="unknown token typ"):
        sign({}, typ="JWT", keystore=store)


def _tamper_payload(token: str) -> str:
    h, p, s = token.split(".")
    raw = bytearray(b64url_decode(p))
    i = raw.index(b"valid")
    raw[i] = ord("V")
    return f"{h}.{b64url(bytes(raw))}.{s}"


def test_tampered_payload_fails(store: KeyStore) -> None:
    token = sign({"status": "valid", "certificate_id": "c", "next_update": NOW + 60}, typ=TYP_STATUS, keystore=store)
    with pytest.raises(VerificationFailed, match="bad signature"):
        verify_jws(_tamper_payload(token), store.jwks(), typ=TYP_STATUS)
    # flipping one base64 character in the middle of the payload segment also breaks the signature
    h, p, s = token.split(".")
    mid = len(p) // 2
    flipped = p[:mid] + ("A" if p[mid] != "A" else "B") + p[mid + 1 :]
    with pytest.raises(VerificationFailed, match="bad signature"):
        verify_jws(f"{h}.{flipped}.{s}", store.jwks(), typ=TYP_STATUS)


def test_swapped_signature_fails(store: KeyStore) -> None:
    a = sign({"seq": 1, "hash": "a" * 64}, typ=TYP_LEDGER_HEAD, keystore=store)
    b = sign({"seq": 2, "hash": "b" * 64}, typ=TYP_LEDGER_HEAD, keystore=store)
    swapped = ".".join(a.split(".")[:2] + b.split(".")[2:])
    with pytest.raises(VerificationFailed, match="bad signature"):
        verify_jws(swapped, store.jwks(), typ=TYP_LEDGER_HEAD)


def test_token_signed_by_another_key_with_our_kid_fails(store: KeyStore) -> None:
    kid = store.current()[0]
    forged = jwt.api_jws.encode(
        b'{"seq":1}', Ed25519PrivateKey.generate(), algorithm="EdDSA", headers={"kid": kid, "typ": TYP_LEDGER_HEAD}
    )
    with pytest.raises(VerificationFailed, match=f"bad signature: the token does not verify with key '{kid}'"):
        verify_jws(forged, store.jwks(), typ=TYP_LEDGER_HEAD)


def test_unknown_kid_fails(store: KeyStore, tmp_path: Path) -> None:
    other = KeyStore(tmp_path / "other")
    other_kid = other.ensure()
    token = sign({"seq": 1}, typ=TYP_LEDGER_HEAD, keystore=other)
    with pytest.raises(VerificationFailed, match=f"unknown kid '{other_kid}'"):
        verify_jws(token, store.jwks(), typ=TYP_LEDGER_HEAD)
    no_kid = jwt.api_jws.encode(b"{}", other.current()[1], algorithm="EdDSA", headers={"typ": TYP_LEDGER_HEAD})
    with pytest.raises(VerificationFailed, match="no kid"):
        verify_jws(no_kid, other.jwks(), typ=TYP_LEDGER_HEAD)


def test_alg_none_fails(store: KeyStore) -> None:
    kid = store.current()[0]
    header = b64url(json.dumps({"alg": "none", "kid": kid, "typ": TYP_STATUS}).encode())
    body = b64url(b'{"status":"valid","next_update":99999999999}')
    for token in (f"{header}.{body}.", f"{header}.{body}.{b64url(b'x' * 64)}"):
        with pytest.raises(VerificationFailed, match="alg 'none' is not accepted"):
            verify_jws(token, store.jwks(), typ=TYP_STATUS)


def test_hs256_with_public_key_as_secret_fails(store: KeyStore) -> None:
    jwk = store.jwks()["keys"][0]
    header = b64url(json.dumps({"alg": "HS256", "kid": jwk["kid"], "typ": TYP_STATUS}).encode())
    body = b64url(b'{"status":"valid"}')
    # Built by hand: PyJWT itself refuses to use a key that looks like a JWK as an HMAC secret.
    for secret in (jwk["x"].encode(), b64url_decode(jwk["x"]), json.dumps(jwk).encode()):
        mac = hmac.new(secret, f"{header}.{body}".encode(), hashlib.sha256).digest()
        token = f"{header}.{body}.{b64url(mac)}"
        with pytest.raises(VerificationFailed, match="alg 'HS256' is not accepted"):
            verify_jws(token, store.jwks(), typ=TYP_STATUS)


def test_wrong_typ_fails(store: KeyStore) -> None:
    token = sign({"seq": 1}, typ=TYP_LEDGER_HEAD, keystore=store)
    with pytest.raises(VerificationFailed, match="wrong typ 'veriros-ledger-head\\+jwt': expected 'veriros-cert"):
        verify_jws(token, store.jwks(), typ=TYP_CERT)
    kid, key = store.current()
    plain = jwt.api_jws.encode(b"{}", key, algorithm="EdDSA", headers={"kid": kid})  # PyJWT's default typ JWT
    with pytest.raises(VerificationFailed, match="wrong typ 'JWT'"):
        verify_jws(plain, store.jwks(), typ=None)


@pytest.mark.parametrize(
    "token, message",
    [
        ("", "malformed"),
        ("abc", "malformed"),
        ("a.b", "malformed"),
        ("!!!.e30.e30", "malformed"),
        (b64url(b"[1]") + ".e30.", "malformed"),
    ],
)
def test_malformed_tokens_fail(store: KeyStore, token: str, message: str) -> None:
    with pytest.raises(VerificationFailed, match=message):
        verify_jws(token, store.jwks(), typ=None)


def test_malformed_payload_and_duplicate_members_fail(store: KeyStore) -> None:
    kid, key = store.current()
    for body, message in [
        (b"[1]", "not a JSON object"),
        (b'{"a":1,"a":2}', "duplicate member 'a'"),
        (b'{"a":NaN}', "not valid JSON"),
        (b"{nope", "not valid JSON"),
    ]:
        token = jwt.api_jws.encode(body, key, algorithm="EdDSA", headers={"kid": kid, "typ": TYP_STATUS})
        with pytest.raises(VerificationFailed, match=message):
            verify_jws(token, store.jwks(), typ=TYP_STATUS)


def test_crit_header_and_bad_jwks_fail(store: KeyStore) -> None:
    kid, key = store.current()
    token = jwt.api_jws.encode(
        b"{}", key, algorithm="EdDSA", headers={"kid": kid, "typ": TYP_STATUS, "crit": ["exp"], "exp": 1}
    )
    with pytest.raises(VerificationFailed, match="malformed token: Unsupported critical extension"):
        verify_jws(token, store.jwks(), typ=TYP_STATUS)
    good = sign({}, typ=TYP_STATUS, keystore=store)
    with pytest.raises(VerificationFailed, match="JWKS is malformed"):
        verify_jws(good, {"kty": "OKP"}, typ=TYP_STATUS)
    wrong_curve = {"keys": [{**store.jwks()["keys"][0], "crv": "Ed448"}]}
    with pytest.raises(VerificationFailed, match="not an Ed25519"):
        verify_jws(good, wrong_curve, typ=TYP_STATUS)


def test_expired_and_not_yet_valid_fail(store: KeyStore) -> None:
    token = sign({"exp": NOW}, typ=TYP_STATUS, keystore=store)
    assert verify_jws(token, store.jwks(), typ=TYP_STATUS, now=NOW - 1) == {"exp": NOW}
    with pytest.raises(VerificationFailed, match="expired: exp 2025-12-13T18:20:00Z is not after now"):
        verify_jws(token, store.jwks(), typ=TYP_STATUS, now=NOW)
    with pytest.raises(VerificationFailed, match="expired"):
        verify_jws(token, store.jwks(), typ=TYP_STATUS)  # real clock: long past
    later = sign({"nbf": NOW}, typ=TYP_STATUS, keystore=store)
    with pytest.raises(VerificationFailed, match="not yet valid"):
        verify_jws(later, store.jwks(), typ=TYP_STATUS, now=NOW - 1)


# -- certificates ---------------------------------------------------------------------------------------

CASE_A_JOBS = [("leg-1", "0", "3.6", "6"), ("leg-2", "4", "2.0", "11"), ("leg-3", "8", "3.0", "14")]


def case_a_payload() -> dict[str, Any]:
    """The paper's case A as SPEC §5 lays out a certificate, built by hand (EDF: 0-3.6, 4-6, 8-11)."""
    jobs = JobSet.from_tuples(CASE_A_JOBS).jobs
    return {
        "iss": "veriros-ca-test",
        "sub": "amr-a",
        "jti": "cert-a",
        "iat": NOW,
        "exp": NOW + 86400,
        "format": "veriros.admission-certificate/v1",
        "mission_id": "case-a",
        "pta": {"hash": pta_hash(derive_pta(jobs, None))},
        "properties": {
            "schedulability": {
                "feasible": True,
                "min_slack": D("2.4"),
                "jobs": [
                    {
                        "id": "leg-1",
                        "release": 0,
                        "wcet": D("3.6"),
                        "deadline": 6,
                        "finish": D("3.6"),
                        "slack": D("2.4"),
                        "wcet_margin": D("2.4"),
                    },
                    {
                        "id": "leg-2",
                        "release": 4,
                        "wcet": D("2.0"),
                        "deadline": 11,
                        "finish": 6,
                        "slack": 5,
                        "wcet_margin": 5,
                    },
                    {
                        "id": "leg-3",
                        "release": 8,
                        "wcet": 3,
                        "deadline": 14,
                        "finish": 11,
                        "slack": 3,
                        "wcet_margin": 3,
                    },
                ],
                "schedule": [
                    {"job": "leg-1", "start": 0, "end": D("3.6")},
                    {"job": "leg-2", "start": 4, "end": 6},
                    {"job": "leg-3", "start": 8, "end": 11},
                ],
            },
            "timing": [
                {
                    "id": "leg_deadlines",
                    "kind": "deadlines",
                    "jobs": ["leg-1", "leg-2", "leg-3"],
                    "min_slack": D("2.4"),
                    "alpha": D("0.5"),
                }
            ],
            "probabilistic": [],
        },
        "bindings": {"config_sha256": "a1" * 32, "jobset_sha256": jobset_sha256(jobs), "event_map": {}},
        "policy": {"alpha": D("0.5"), "k": 3, "delta_rev_s": D("5.0"), "gamma": D("0.05"), "prob_test": "significant"},
        "provenance": {
            "tool": "veriros",
            "version": "0.1.0",
            "solver": "z3 4.13",
            "encoding": "witness",
            "smt_sha256": "0" * 64,
            "cert_quality": "exact",
            "wcet_method": "measured",
            "check_ms": 3.1,
        },
    }


def test_case_a_certificate_verifies(store: KeyStore) -> None:
    token = sign(case_a_payload(), typ=TYP_CERT, keystore=store)
    summary = verify_certificate(token, store.jwks(), now=NOW + 10)
    assert summary["ok"] is True and summary["kind"] == "certificate"
    assert (summary["certificate_id"], summary["sub"], summary["jobs"], summary["pieces"]) == ("cert-a", "amr-a", 3, 3)
    assert summary["min_slack"] == D("2.4") and summary["cert_quality"] == "exact"
    assert summary["kid"] == store.current()[0]
    assert verify_any(token, store.jwks(), now=NOW + 10)["certificate_id"] == "cert-a"
    with pytest.raises(VerificationFailed, match="expired"):
        verify_certificate(token, store.jwks(), now=NOW + 86400)


def test_preempted_schedule_verifies(store: KeyStore) -> None:
    # b (deadline 3) preempts a (deadline 10) at 1; zero-wcet c finishes at its release with no piece.
    jobs = JobSet.from_tuples([("a", "0", "2", "10"), ("b", "1", "1", "3"), ("c", "5", "0", "5")]).jobs
    p = case_a_payload()
    s = p["properties"]["schedulability"]
    s["jobs"] = [
        {"id": "a", "release": 0, "wcet": 2, "deadline": 10, "finish": 3, "slack": 7},
        {"id": "b", "release": 1, "wcet": 1, "deadline": 3, "finish": 2, "slack": 1},
        {"id": "c", "release": 5, "wcet": 0, "deadline": 5, "finish": 5, "slack": 0},
    ]
    s["schedule"] = [
        {"job": "a", "start": 0, "end": 1},
        {"job": "b", "start": 1, "end": 2},
        {"job": "a", "start": 2, "end": 3},
    ]
    s["min_slack"] = 0
    p["properties"]["timing"] = [
        {"id": "leg_deadlines", "kind": "deadlines", "min_slack": 0},
        {"id": "ab", "kind": "deadlines", "jobs": ["a", "b"], "min_slack": 1},
        {"id": "speed", "kind": "stl", "stl": "always(speed <= 1.5)", "min_slack": D("0.2")},
    ]
    p["bindings"]["jobset_sha256"] = jobset_sha256(jobs)
    summary = verify_certificate(sign(p, typ=TYP_CERT, keystore=store), store.jwks(), now=NOW)
    assert summary["min_slack"] == 0 and summary["pieces"] == 3


def _mutated(path: list[Any], value: Any) -> dict[str, Any]:
    p = case_a_payload()
    target: Any = p
    for key in path[:-1]:
        target = target[key]
    if value is _DELETE:
        del target[path[-1]]
    else:
        target[path[-1]] = value
    return p


_DELETE = object()
_S = ["properties", "schedulability"]


@pytest.mark.parametrize(
    "path, value, message",
    [
        # the schedule is wrong
        ([*_S, "schedule", 1], {"job": "leg-2", "start": D("3.5"), "end": D("5.5")}, "outside the job's window"),
        ([*_S, "schedule", 0], {"job": "leg-1", "start": 0, "end": D("4.5")}, "pieces overlap"),
        ([*_S, "schedule", 0], {"job": "leg-1", "start": 0, "end": D("3.5")}, "short of its wcet 3.6"),
        ([*_S, "schedule", 2], {"job": "leg-3", "start": 8, "end": D("13.5")}, "more than its wcet 3"),
        ([*_S, "schedule", 2], {"job": "leg-3", "start": 12, "end": 15}, "outside the job's window"),
        ([*_S, "schedule", 2], {"job": "leg-9", "start": 8, "end": 11}, "unknown job 'leg-9'"),
        ([*_S, "schedule", 2], {"job": "leg-3", "start": 11, "end": 8}, "start 11 is not before end 8"),
        ([*_S, "schedule", 2], {"job": "leg-3", "start": "8", "end": 11}, "must be a number"),
        ([*_S, "schedule", 2], _DELETE, "gets 0 of processor time, short of its wcet 3"),
        # reported per-job results disagree with the pieces
        ([*_S, "jobs", 0, "finish"], D("3.7"), "finish 3.7 but its pieces end at 3.6"),
        ([*_S, "jobs", 1, "slack"], D("4.9"), "slack 4.9 but deadline - finish is 5"),
        ([*_S, "min_slack"], 3, "min_slack 3 but the least job slack is 2.4"),
        (["properties", "timing", 0, "min_slack"], 3, "timing property 'leg_deadlines': min_slack 3"),
        ([*_S, "feasible"], False, "feasible is not true"),
        # the job list no longer matches its binding
        ([*_S, "jobs", 2, "wcet"], D("3.01"), "jobset_sha256 mismatch"),
        (["bindings", "jobset_sha256"], "f" * 64, "jobset_sha256 mismatch"),
        (["bindings", "jobset_sha256"], "F" * 64, "64 lowercase hex"),
        # claims
        (["format"], "veriros.admission-certificate/v2", "format"),
        (["jti"], _DELETE, "jti is missing"),
        (["iss"], "", "iss is missing"),
        (["exp"], _DELETE, "exp is missing"),
        (["iat"], NOW + 10**6, "iat .* is after exp"),
        (["pta", "hash"], "md5:abc", "pta.hash"),
    ],
)
def test_wrong_certificates_fail(store: KeyStore, path: list[Any], value: Any, message: str) -> None:
    token = sign(_mutated(path, value), typ=TYP_CERT, keystore=store)
    with pytest.raises(VerificationFailed, match=message):
        verify_certificate(token, store.jwks(), now=NOW + 10)


def test_certificate_checks_need_the_cert_typ(store: KeyStore) -> None:
    token = sign(case_a_payload(), typ=TYP_STATUS, keystore=store)
    with pytest.raises(VerificationFailed, match="wrong typ"):
        verify_certificate(token, store.jwks(), now=NOW)


def test_exact_boundaries_in_the_schedule(store: KeyStore) -> None:
    # 0.1 + 0.2 fills a window of length 0.3 exactly: pieces touch, nothing overlaps, slack 0.
    jobs = JobSet.from_tuples([("x", "0", "0.1", "0.3"), ("y", "0", "0.2", "0.3")]).jobs
    p = case_a_payload()
    s = p["properties"]["schedulability"]
    s["jobs"] = [
        {"id": "x", "release": 0, "wcet": D("0.1"), "deadline": D("0.3"), "finish": D("0.1"), "slack": D("0.2")},
        {"id": "y", "release": 0, "wcet": D("0.2"), "deadline": D("0.3"), "finish": D("0.3"), "slack": 0},
    ]
    s["schedule"] = [{"job": "x", "start": 0, "end": D("0.1")}, {"job": "y", "start": D("0.1"), "end": D("0.3")}]
    s["min_slack"] = 0
    p["properties"]["timing"] = [{"id": "leg_deadlines", "kind": "deadlines", "min_slack": 0}]
    p["bindings"]["jobset_sha256"] = jobset_sha256(jobs)
    assert verify_certificate(sign(p, typ=TYP_CERT, keystore=store), store.jwks(), now=NOW)["min_slack"] == 0
    bad = copy.deepcopy(p)
    bad["properties"]["schedulability"]["schedule"][1]["start"] = D("0.09999999999999999999")
    bad["properties"]["schedulability"]["schedule"][1]["end"] = D("0.29999999999999999999")
    with pytest.raises(VerificationFailed, match="pieces overlap"):
        verify_certificate(sign(bad, typ=TYP_CERT, keystore=store), store.jwks(), now=NOW)


def test_absurdly_fine_schedule_values_fail_instead_of_rounding(store: KeyStore) -> None:
    p = case_a_payload()
    p["properties"]["schedulability"]["schedule"][0]["end"] = D("3.5" + "9" * 999)  # 3.6 - 1e-1000
    with pytest.raises(VerificationFailed, match="could not be done exactly"):
        verify_certificate(sign(p, typ=TYP_CERT, keystore=store), store.jwks(), now=NOW)


def test_large_certificate_verifies_quickly(store: KeyStore) -> None:
    n = 20000
    rows = [(f"leg-{i}", str(D(i) * 2), "1.000000001", str(D(i) * 2 + 3)) for i in range(n)]
    jobs = JobSet.from_tuples(rows).jobs
    p = case_a_payload()
    s = p["properties"]["schedulability"]
    s["jobs"] = [
        {
            "id": j.id,
            "release": j.release,
            "wcet": j.wcet,
            "deadline": j.deadline,
            "finish": j.release + j.wcet,
            "slack": j.deadline - j.release - j.wcet,
        }
        for j in jobs
    ]
    s["schedule"] = [{"job": j.id, "start": j.release, "end": j.release + j.wcet} for j in jobs]
    s["min_slack"] = D("1.999999999")
    p["properties"]["timing"] = [{"id": "leg_deadlines", "kind": "deadlines", "min_slack": D("1.999999999")}]
    p["bindings"]["jobset_sha256"] = jobset_sha256(jobs)
    t0 = time.perf_counter()
    token = sign(p, typ=TYP_CERT, keystore=store)
    summary = verify_certificate(token, store.jwks(), now=NOW)
    assert summary["jobs"] == n and time.perf_counter() - t0 < 20


# -- status, revocation list, ledger head ---------------------------------------------------------------


def test_signed_documents_verify_and_next_update_is_enforced(store: KeyStore) -> None:
    status = {
        "certificate_id": "cert-a",
        "status": "valid",
        "reason": None,
        "property_id": None,
        "since": "2025-12-13T18:20:00Z",
        "evaluated_through": 7,
        "produced_at": "2025-12-13T18:20:00Z",
        "next_update": "2025-12-13T18:21:00Z",
    }
    token = sign(status, typ=TYP_STATUS, keystore=store)
    got = verify_signed_document(token, store.jwks(), now=NOW + 59)
    assert (got["kind"], got["status"], got["certificate_id"]) == ("status", "valid", "cert-a")
    assert verify_any(token, store.jwks(), now=NOW + 59)["kind"] == "status"
    with pytest.raises(VerificationFailed, match="status is stale: next_update 2025-12-13T18:21:00Z has passed"):
        verify_signed_document(token, store.jwks(), now=NOW + 60)

    revocations = {
        "revocations": [
            {"certificate_id": "c", "reason": "manual", "revoked_at": "2025-12-13T18:00:00Z", "ledger_seq": 3}
        ],
        "next_since": 3,
        "produced_at": NOW,
        "next_update": NOW + 60,
    }
    token = sign(revocations, typ=TYP_REVOCATIONS, keystore=store)
    assert verify_signed_document(token, store.jwks(), now=NOW)["revocations"] == 1
    with pytest.raises(VerificationFailed, match="revocations is stale"):
        verify_any(token, store.jwks(), now=NOW + 61)
    missing = sign({"revocations": []}, typ=TYP_REVOCATIONS, keystore=store)
    with pytest.raises(VerificationFailed, match="next_update is missing"):
        verify_signed_document(missing, store.jwks(), now=NOW)

    head = sign({"seq": 12, "hash": "ab" * 32}, typ=TYP_LEDGER_HEAD, keystore=store)
    got = verify_any(head, store.jwks(), now=NOW)
    assert (got["kind"], got["seq"], got["hash"]) == ("ledger_head", 12, "ab" * 32)
    with pytest.raises(VerificationFailed, match="ledger head: hash"):
        verify_signed_document(sign({"seq": 1, "hash": "x"}, typ=TYP_LEDGER_HEAD, keystore=store), store.jwks())


def test_signed_document_rejects_certificates_and_naive_times(store: KeyStore) -> None:
    cert = sign(case_a_payload(), typ=TYP_CERT, keystore=store)
    with pytest.raises(VerificationFailed, match="is a certificate"):
        verify_signed_document(cert, store.jwks(), now=NOW)
    naive = sign(
        {"certificate_id": "c", "status": "valid", "next_update": "2025-12-13T18:21:00"}, typ=TYP_STATUS, keystore=store
    )
    with pytest.raises(VerificationFailed, match="no time zone"):
        verify_signed_document(naive, store.jwks(), now=NOW)
