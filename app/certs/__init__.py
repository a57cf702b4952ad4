"""Certificates: canonical JSON and hashes, Ed25519 keys and JWKS, JWS signing, offline verification.

Pure code over files and values: no FastAPI, no database. See SPEC §5 (certificates), §6 (signed ledger
head), §7 (signed status and revocation lists).
"""

from app.certs.canonical import (
    canonical_json,
    decimals_as_text,
    derive_pta,
    jobset_document,
    jobset_sha256,
    pta_hash,
    sha256_hex,
)
from app.certs.jws import (
    TYP_CERT,
    TYP_LEDGER_HEAD,
    TYP_REVOCATIONS,
    TYP_STATUS,
    TYPS,
    payload_json,
    sign,
    verify_jws,
)
from app.certs.keys import KeyStore, KeyStoreError
from app.certs.verify import CERT_FORMAT, verify_any, verify_certificate, verify_signed_document

__all__ = [
    "CERT_FORMAT",
    "TYPS",
    "TYP_CERT",
    "TYP_LEDGER_HEAD",
    "TYP_REVOCATIONS",
    "TYP_STATUS",
    "KeyStore",
    "KeyStoreError",
    "canonical_json",
    "decimals_as_text",
    "derive_pta",
    "jobset_document",
    "jobset_sha256",
    "payload_json",
    "pta_hash",
    "sha256_hex",
    "sign",
    "verify_any",
    "verify_certificate",
    "verify_jws",
    "verify_signed_document",
]
