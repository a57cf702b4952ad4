"""Compact JWS (RFC 7515) signing and verification with EdDSA (Ed25519), via PyJWT (SPEC §5, §6, §7).

The payload is serialised here rather than by PyJWT so that exact decimals survive: every `Decimal` is
written as a bare JSON number in canonical decimal text (`2.4`, `123456789012.345678`, `0.0000001`), never
through a float, and on verification numbers are parsed back as `Decimal`. Verification accepts only
``alg: EdDSA`` with a `kid` found in the given JWKS and the expected `typ`, so `none`, HS256-with-the-public-
key and foreign-key tokens all fail before any claim is read.
"""

from __future__ import annotations

import json
import time
from collections.abc import Mapping
from dataclasses import dataclass
from datetime import UTC, datetime
from decimal import Decimal
from typing import Any, Protocol

import jwt
import simplejson
from cryptography.hazmat.primitives.asymmetric.ed25519 import Ed25519PrivateKey, Ed25519PublicKey
from jwt.algorithms import OKPAlgorithm
from jwt.api_jws import PyJWS

from app.certs.canonical import exact_text
from app.errors import VerificationFailed

ALG = "EdDSA"
TYP_CERT = "veriros-cert+jwt"
TYP_STATUS = "veriros-status+jwt"
TYP_REVOCATIONS = "veriros-revocations+jwt"
TYP_LEDGER_HEAD = "veriros-ledger-head+jwt"
# The CA's own record of its highest ledger head (app/highwater.py); never handed to clients.
TYP_HIGHWATER = "veriros-highwater+jwt"
TYPS = frozenset({TYP_CERT, TYP_STATUS, TYP_REVOCATIONS, TYP_LEDGER_HEAD})
_SIGNABLE = TYPS | {TYP_HIGHWATER}

_JWS = PyJWS(algorithms=[ALG])


class SigningKeySource(Protocol):
    """Anything that yields the current (kid, Ed25519 private key), e.g. `KeyStore`."""

    def current(self) -> tuple[str, Ed25519PrivateKey]: ...


@dataclass(frozen=True)
class VerifiedToken:
    """A token whose signature, header and time claims checked out."""

    header: dict[str, Any]
    payload: dict[str, Any]
    kid: str
    typ: str


# -- payload JSON ---------------------------------------------------------------------------------------


def _json_default(o: Any) -> Any:
    if isinstance(o, Decimal):
        if not o.is_finite():
            raise ValueError(f"cannot sign a non-finite number ({o})")
        return simplejson.RawJSON(exact_text(o))
    raise TypeError(f"cannot sign a value of type {type(o).__name__}")


def payload_json(payload: Mapping[str, Any]) -> bytes:
    """Compact UTF-8 JSON of a payload: Decimals as canonical JSON numbers, NaN/Infinity refused."""
    text: str = simplejson.dumps(
        payload,
        use_decimal=False,  # so every Decimal reaches _json_default (simplejson would write str(d): `1E-7`)
        default=_json_default,
        separators=(",", ":"),
        ensure_ascii=False,
        allow_nan=False,
    )
    return text.encode("utf-8")


def _refuse_constant(name: str) -> Any:
    raise ValueError(f"JSON constant {name} is not allowed")


def _no_duplicate_keys(pairs: list[tuple[str, Any]]) -> dict[str, Any]:
    obj: dict[str, Any] = {}
    for k, v in pairs:
        if k in obj:
            raise ValueError(f"duplicate member {k!r}")
        obj[k] = v
    return obj


def parse_payload(data: bytes) -> dict[str, Any]:
    """Parse payload JSON with numbers as Decimal (integers as int); duplicate members are malformed."""
    try:
        obj = json.loads(
            data,
            parse_float=Decimal,
            parse_constant=_refuse_constant,
            object_pairs_hook=_no_duplicate_keys,
        )
    except (ValueError, RecursionError) as exc:
        raise VerificationFailed(f"malformed token: payload is not valid JSON ({exc})") from None
    if not isinstance(obj, dict):
        raise VerificationFailed("malformed token: payload is not a JSON object")
    return obj


# -- signing --------------------------------------------------------------------------------------------


def sign(payload: Mapping[str, Any], *, typ: str, keystore: SigningKeySource) -> str:
    """Compact JWS of `payload` with header {alg: EdDSA, kid, typ}, signed by the keystore's current key."""
    if typ not in _SIGNABLE:
        raise ValueError(f"unknown token typ {typ!r}; expected one of {sorted(TYPS)}")
    return sign_encoded(payload_json(payload), typ=typ, keystore=keystore)


def sign_encoded(data: bytes, *, typ: str, keystore: SigningKeySource) -> str:
    """Compact JWS over payload bytes the caller already encoded (so a large payload is encoded only once)."""
    if typ not in _SIGNABLE:
        raise ValueError(f"unknown token typ {typ!r}; expected one of {sorted(TYPS)}")
    kid, key = keystore.current()
    return _JWS.encode(data, key, algorithm=ALG, headers={"kid": kid, "typ": typ})


# -- verification ---------------------------------------------------------------------------------------


def normalize_typ(typ: str) -> str:
    """typ in comparable form."""
    # RFC 7515 §4.1.9: typ compares case-insensitively and "application/" may be omitted.
    return typ.lower().removeprefix("application/")


def unverified_header(token: str) -> dict[str, Any]:
    """The token's JOSE header before any check (only for dispatching; trust nothing in it).

    Only the header segment is handed to PyJWT, so a multi-megabyte certificate is not scanned twice.
    """
    if not isinstance(token, str):
        raise VerificationFailed("malformed token: expected a compact JWS string")
    parts = token.strip().split(".")
    if len(parts) != 3:
        raise VerificationFailed(f"malformed token: a compact JWS has 3 segments, this one has {len(parts)}")
    try:
        header = _JWS.get_unverified_header(f"{parts[0]}..")
    except jwt.PyJWTError as exc:
        raise VerificationFailed(f"malformed token: {exc}") from None
    return header


def _public_key_for(kid: str, jwks: Any) -> Ed25519PublicKey:
    if not isinstance(jwks, Mapping) or not isinstance(jwks.get("keys"), list):
        raise VerificationFailed('JWKS is malformed: expected {"keys": [...]}')
    matches = [k for k in jwks["keys"] if isinstance(k, Mapping) and k.get("kid") == kid]
    if not matches:
        known = [str(k.get("kid")) for k in jwks["keys"] if isinstance(k, Mapping)]
        raise VerificationFailed(f"unknown kid {kid!r}: not in the JWKS (it holds {known})")
    if len({(k.get("kty"), k.get("crv"), k.get("x")) for k in matches}) > 1:
        raise VerificationFailed(f"JWKS lists kid {kid!r} for different keys")
    jwk = matches[0]
    if jwk.get("kty") != "OKP" or jwk.get("crv") != "Ed25519" or not isinstance(jwk.get("x"), str):
        raise VerificationFailed(f"JWKS key {kid!r} is not an Ed25519 (OKP) public key")
    if jwk.get("alg", ALG) != ALG or jwk.get("use", "sig") != "sig":
        raise VerificationFailed(f"JWKS key {kid!r} is not an EdDSA signing key")
    try:
        key = OKPAlgorithm.from_jwk({"kty": "OKP", "crv": "Ed25519", "x": jwk["x"]})  # never a private "d"
    except (jwt.PyJWTError, ValueError) as exc:
        raise VerificationFailed(f"JWKS key {kid!r} is invalid: {exc}") from None
    assert isinstance(key, Ed25519PublicKey)
    return key


def format_time(value: Decimal | float) -> str:
    """Seconds since the epoch as RFC 3339 UTC, for messages."""
    try:
        return datetime.fromtimestamp(float(value), UTC).isoformat().replace("+00:00", "Z")
    except (OverflowError, OSError, ValueError):
        return str(value)


def time_value(value: Any, name: str) -> Decimal:
    """A NumericDate (JSON number) or an RFC 3339 string with a zone, as seconds since the epoch."""
    if isinstance(value, bool) or value is None:
        raise VerificationFailed(f"{name} must be a time, not {value!r}")
    if isinstance(value, (int, Decimal)):
        d = Decimal(value)
        if not d.is_finite():
            raise VerificationFailed(f"{name} is not finite")
        return d
    if isinstance(value, str):
        try:
            dt = datetime.fromisoformat(value)
        except ValueError:
            raise VerificationFailed(f"{name} {value!r} is not an RFC 3339 time") from None
        if dt.tzinfo is None:
            raise VerificationFailed(f"{name} {value!r} has no time zone")
        return Decimal(str(dt.timestamp()))
    raise VerificationFailed(f"{name} must be a NumericDate or an RFC 3339 time")


def now_seconds(now: float | None = None) -> Decimal:
    """`now` (or the clock) as exact seconds since the epoch."""
    return Decimal(str(time.time() if now is None else now))


def verify_token(token: str, jwks: Any, *, typ: str | None, now: float | None = None) -> VerifiedToken:
    """Check a compact JWS against `jwks`: EdDSA only, known kid, expected typ, signature, exp/nbf.

    `typ=None` accepts any VeriROS typ. `now` (seconds since the epoch) is for tests and replays.
    Raises VerificationFailed naming what failed.
    """
    header = unverified_header(token)
    token = token.strip()
    alg = header.get("alg")
    if alg != ALG:
        raise VerificationFailed(f"alg {alg!r} is not accepted: VeriROS tokens are signed with {ALG} (Ed25519)")
    if "crit" in header or "b64" in header:
        raise VerificationFailed("unsupported JOSE header: crit/b64 extensions are not accepted")
    got_typ = header.get("typ")
    if not isinstance(got_typ, str):
        raise VerificationFailed("header has no typ")
    expected = TYPS if typ is None else {typ}
    matched = next((t for t in expected if normalize_typ(t) == normalize_typ(got_typ)), None)
    if matched is None:
        want = "one of " + ", ".join(sorted(expected)) if typ is None else repr(typ)
        raise VerificationFailed(f"wrong typ {got_typ!r}: expected {want}")
    kid = header.get("kid")
    if not isinstance(kid, str) or not kid:
        raise VerificationFailed("header has no kid")
    key = _public_key_for(kid, jwks)
    try:
        decoded = _JWS.decode_complete(token, key=key, algorithms=[ALG])
    except jwt.InvalidSignatureError:
        raise VerificationFailed(f"bad signature: the token does not verify with key {kid!r}") from None
    except jwt.InvalidAlgorithmError as exc:
        raise VerificationFailed(f"alg not accepted: {exc}") from None
    except jwt.PyJWTError as exc:
        raise VerificationFailed(f"malformed token: {exc}") from None
    if decoded["header"] != header:  # the header PyJWT verified is the one checked above
        raise VerificationFailed("malformed token: header changed between parse and verification")
    payload = parse_payload(decoded["payload"])
    current = now_seconds(now)
    if "exp" in payload:
        exp = time_value(payload["exp"], "exp")
        if exp <= current:
            raise VerificationFailed(f"expired: exp {format_time(exp)} is not after now {format_time(current)}")
    if "nbf" in payload:
        nbf = time_value(payload["nbf"], "nbf")
        if nbf > current:
            raise VerificationFailed(f"not yet valid: nbf {format_time(nbf)} is after now {format_time(current)}")
    return VerifiedToken(header=header, payload=payload, kid=kid, typ=matched)


def verify_jws(token: str, jwks: Any, *, typ: str | None, now: float | None = None) -> dict[str, Any]:
    """`verify_token`, returning only the payload (numbers as Decimal)."""
    return verify_token(token, jwks, typ=typ, now=now).payload
