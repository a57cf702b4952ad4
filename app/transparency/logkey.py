"""The log's own Ed25519 key (SPEC §13): ``<data_dir>/log.key``, mode 0600, separate from the certificate keys.

The file holds the signed-note signer key (``PRIVATE+KEY+<origin>+<key id>+<base64>``). The key name is the
checkpoint origin: ``VERIROS_LOG_ORIGIN`` when the key is created, else ``veriros-ca/<first 16 hex of
SHA-256(public key)>``. An existing key keeps its name (the key id, and every witness's trust, depend on it);
configuring another origin for it is refused rather than silently starting a new log identity.
"""

from __future__ import annotations

import hashlib
from pathlib import Path

from cryptography.hazmat.primitives.asymmetric.ed25519 import Ed25519PrivateKey
from cryptography.hazmat.primitives.serialization import Encoding, PublicFormat

from app.errors import VerirosError
from app.transparency.note import ALG_ED25519, NoteError, Signer, create_key_file, valid_name

KEY_FILE = "log.key"


class LogKeyError(VerirosError):
    """The log key cannot be created or read, or does not match the configured origin (never holds key bytes)."""

    code = "log_key_error"


def default_origin(public_key: bytes) -> str:
    """``veriros-ca/<first 16 hex of SHA-256(public key)>``."""
    return "veriros-ca/" + hashlib.sha256(public_key).hexdigest()[:16]


def key_path(data_dir: Path) -> Path:
    return Path(data_dir) / KEY_FILE


def load_or_create(data_dir: Path, origin: str | None = None) -> Signer:
    """The log signer from the data directory, created on first use (0600, written atomically)."""
    data_dir = Path(data_dir)
    path = key_path(data_dir)
    if origin is not None and not valid_name(origin):
        raise LogKeyError(f"VERIROS_LOG_ORIGIN {origin!r} must be non-empty without spaces or '+'",
                          field="log_origin")
    if not path.exists():
        try:
            data_dir.mkdir(parents=True, exist_ok=True)
        except OSError as exc:
            raise LogKeyError(f"cannot create the data directory {data_dir}: {exc.strerror}") from None
        key = Ed25519PrivateKey.generate()
        public = key.public_key().public_bytes(Encoding.Raw, PublicFormat.Raw)
        _write_new(path, Signer(origin or default_origin(public), key, ALG_ED25519).skey)
    try:
        text = path.read_text(encoding="ascii").strip()
    except (OSError, UnicodeDecodeError) as exc:
        raise LogKeyError(f"cannot read the log key {path}: {type(exc).__name__}") from None
    try:
        signer = Signer.parse(text)
    except NoteError:
        raise LogKeyError(f"{path} does not hold a signed-note signer key") from None
    finally:
        del text
    if signer.verifier.alg != ALG_ED25519:
        raise LogKeyError(f"{path} holds a key of type {signer.verifier.alg:#04x}, not an Ed25519 note key")
    if origin is not None and origin != signer.name:
        raise LogKeyError(f"the log key in {path} is for origin {signer.name!r}, not VERIROS_LOG_ORIGIN "
                          f"{origin!r}; a log keeps its origin (move the key away to start a new log)",
                          field="log_origin")
    return signer


def _write_new(path: Path, skey: str) -> None:
    try:
        create_key_file(path, skey)
    except OSError as exc:
        raise LogKeyError(f"cannot write the log key {path}: {exc.strerror}") from None
