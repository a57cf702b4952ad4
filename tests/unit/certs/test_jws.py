"""The key store that signs (files, modes, rotation, JWKS) and the JWS tokens it signs (app/certs/jws.py)."""

from __future__ import annotations

import hashlib
import hmac
import json
import os
import stat
from decimal import Decimal
from pathlib import Path

import jwt
import pytest
from cryptography.hazmat.primitives.asymmetric.ed25519 import Ed25519PrivateKey
from hypothesis import given, settings
from hypothesis import strategies as st

from app.certs import (
    TYP_CERT,
    TYP_LEDGER_HEAD,
    TYP_STATUS,
    KeyStore,
    KeyStoreError,
    payload_json,
    sign,
    verify_jws,
)
from app.certs.keys import jwk_thumbprint
from app.errors import VerificationFailed
from tests.support.b64 import b64url, b64url_decode

D = Decimal
NOW = 1765650000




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
