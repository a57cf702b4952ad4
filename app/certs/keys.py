"""The CA's Ed25519 signing keys on disk, their rotation, and the public JWKS (SPEC §5).

Layout under ``<data_dir>/keys/`` (directory mode 0700):

* ``<kid>.pem``: one PKCS#8 PEM private key per key ever created, mode 0600, written to a temporary file
  opened with ``os.open(..., 0o600)`` and renamed into place, so no reader ever sees a partial or
  world-readable key;
* ``CURRENT``: the kid that signs new tokens (replaced atomically on rotation);
* ``.lock``: serialises `ensure` and `rotate` across processes (server, worker, CLI).

The kid is the RFC 7638 JWK thumbprint (SHA-256, base64url) of the public key. Old keys are never removed,
so the JWKS keeps verifying every certificate issued before a rotation. Private key material never appears
in a log line, an exception message or a repr.
"""

from __future__ import annotations

import base64
import fcntl
import hashlib
import os
import re
import secrets
import threading
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path
from typing import Any

from cryptography.hazmat.primitives.asymmetric.ed25519 import Ed25519PrivateKey, Ed25519PublicKey
from cryptography.hazmat.primitives.serialization import (
    Encoding,
    NoEncryption,
    PrivateFormat,
    load_pem_private_key,
)
from jwt.algorithms import OKPAlgorithm

from app.certs.canonical import canonical_json
from app.errors import VerirosError

KEY_SUFFIX = ".pem"
CURRENT_FILE = "CURRENT"
LOCK_FILE = ".lock"
_KID_RE = re.compile(r"^[A-Za-z0-9_-]{43}$")  # base64url of a SHA-256 digest, no padding


class KeyStoreError(VerirosError):
    """The key directory is missing, unreadable or inconsistent (never carries key material)."""

    code = "key_store_error"


def public_jwk(public_key: Ed25519PublicKey) -> dict[str, str]:
    """RFC 7517 public JWK of an Ed25519 key, with its RFC 7638 thumbprint as kid."""
    jwk: dict[str, Any] = OKPAlgorithm.to_jwk(public_key, as_dict=True)
    base = {"kty": "OKP", "crv": "Ed25519", "x": str(jwk["x"])}
    return {**base, "kid": jwk_thumbprint(base), "alg": "EdDSA", "use": "sig"}


def jwk_thumbprint(jwk: dict[str, Any]) -> str:
    """RFC 7638 thumbprint: base64url (no padding) SHA-256 of the required OKP members, sorted, no spaces."""
    required = {"crv": jwk["crv"], "kty": jwk["kty"], "x": jwk["x"]}
    digest = hashlib.sha256(canonical_json(required)).digest()
    return base64.urlsafe_b64encode(digest).rstrip(b"=").decode("ascii")


class KeyStore:
    """Ed25519 keys under ``<data_dir>/keys/``: create, rotate, sign with the current one, publish all."""

    def __init__(self, data_dir: Path) -> None:
        self.data_dir = Path(data_dir)
        self.keys_dir = self.data_dir / "keys"
        self._private: dict[str, Ed25519PrivateKey] = {}
        self._public: dict[str, dict[str, str]] = {}
        self._mutex = threading.Lock()

    def __repr__(self) -> str:
        return f"KeyStore({str(self.keys_dir)!r})"

    # -- public API -----------------------------------------------------------------------------------

    def ensure(self) -> str:
        """Create the key directory and the first key if absent; return the current kid."""
        with self._locked():
            kid = self._read_current()
            if kid is not None:
                self._load(kid)
                return kid
            existing = self._kids_on_disk()
            if existing:
                raise KeyStoreError(
                    f"{self.keys_dir} holds keys but no {CURRENT_FILE} file; "
                    "write the kid that should sign into it, or rotate"
                )
            kid = self._create_key()
            self._write_current(kid)
            return kid

    def rotate(self) -> str:
        """Add a new key and make it current; old keys stay in the JWKS. Returns the new kid."""
        with self._locked():
            kid = self._create_key()
            self._write_current(kid)
            return kid

    def current(self) -> tuple[str, Ed25519PrivateKey]:
        """The kid and private key that sign new tokens (re-read each call, so a CLI rotation takes effect)."""
        kid = self._read_current()
        if kid is None:
            raise KeyStoreError(f"no signing key in {self.keys_dir}; call KeyStore.ensure() first")
        return kid, self._load(kid)

    def kids(self) -> list[str]:
        """Every kid on disk, the current one first, then the others sorted."""
        current = self._read_current()
        rest = sorted(k for k in self._kids_on_disk() if k != current)
        return ([current] if current is not None else []) + rest

    def jwks(self) -> dict[str, list[dict[str, str]]]:
        """RFC 7517 JWK Set of ALL public keys (current first), so old certificates keep verifying."""
        keys = []
        for kid in self.kids():
            self._load(kid)
            keys.append(dict(self._public[kid]))
        return {"keys": keys}

    # -- internals ------------------------------------------------------------------------------------

    @contextmanager
    def _locked(self) -> Iterator[None]:
        self._make_dir()
        fd = os.open(self.keys_dir / LOCK_FILE, os.O_RDWR | os.O_CREAT, 0o600)
        try:
            fcntl.flock(fd, fcntl.LOCK_EX)
            yield
        finally:
            os.close(fd)  # closing releases the flock

    def _make_dir(self) -> None:
        try:
            self.keys_dir.mkdir(mode=0o700, parents=True, exist_ok=True)
            os.chmod(self.keys_dir, 0o700)  # mkdir honours the umask and leaves an existing dir as it is
        except OSError as exc:
            raise KeyStoreError(f"cannot create key directory {self.keys_dir}: {exc.strerror}") from None

    def _kids_on_disk(self) -> list[str]:
        try:
            names = os.listdir(self.keys_dir)
        except FileNotFoundError:
            return []
        except OSError as exc:
            raise KeyStoreError(f"cannot list {self.keys_dir}: {exc.strerror}") from None
        kids = (n[: -len(KEY_SUFFIX)] for n in names if n.endswith(KEY_SUFFIX))
        return [k for k in kids if _KID_RE.match(k)]

    def _read_current(self) -> str | None:
        try:
            kid = (self.keys_dir / CURRENT_FILE).read_text(encoding="ascii").strip()
        except FileNotFoundError:
            return None
        except (OSError, UnicodeDecodeError) as exc:
            raise KeyStoreError(f"cannot read {self.keys_dir / CURRENT_FILE}: {exc}") from None
        if not kid:
            return None
        if not _KID_RE.match(kid):
            raise KeyStoreError(f"{self.keys_dir / CURRENT_FILE} does not name a key (expected an RFC 7638 kid)")
        return kid

    def _load(self, kid: str) -> Ed25519PrivateKey:
        cached = self._private.get(kid)
        if cached is not None:
            return cached
        path = self.keys_dir / f"{kid}{KEY_SUFFIX}"
        try:
            data = path.read_bytes()
        except OSError as exc:
            raise KeyStoreError(f"cannot read key file {path}: {exc.strerror}") from None
        try:
            key = load_pem_private_key(data, password=None)
        except (ValueError, TypeError):
            # `from None`: the underlying error must not drag the file's bytes into a traceback.
            raise KeyStoreError(f"key file {path} is not a readable PEM private key") from None
        finally:
            del data
        if not isinstance(key, Ed25519PrivateKey):
            raise KeyStoreError(f"key file {path} does not hold an Ed25519 key")
        jwk = public_jwk(key.public_key())
        if jwk["kid"] != kid:
            raise KeyStoreError(f"key file {path} holds a key whose thumbprint is not its name")
        with self._mutex:
            self._private[kid] = key
            self._public[kid] = jwk
        return key

    def _create_key(self) -> str:
        key = Ed25519PrivateKey.generate()
        jwk = public_jwk(key.public_key())
        kid = jwk["kid"]
        pem = key.private_bytes(Encoding.PEM, PrivateFormat.PKCS8, NoEncryption())
        final = self.keys_dir / f"{kid}{KEY_SUFFIX}"
        tmp = self.keys_dir / f".{kid}.{secrets.token_hex(4)}.tmp"
        try:
            fd = os.open(tmp, os.O_WRONLY | os.O_CREAT | os.O_EXCL, 0o600)
            try:
                os.fchmod(fd, 0o600)
                os.write(fd, pem)
                os.fsync(fd)
            finally:
                os.close(fd)
            os.replace(tmp, final)
            self._fsync_dir()
        except OSError as exc:
            tmp.unlink(missing_ok=True)
            raise KeyStoreError(f"cannot write a new key into {self.keys_dir}: {exc.strerror}") from None
        finally:
            del pem
        with self._mutex:
            self._private[kid] = key
            self._public[kid] = jwk
        return kid

    def _write_current(self, kid: str) -> None:
        tmp = self.keys_dir / f".{CURRENT_FILE}.{secrets.token_hex(4)}.tmp"
        try:
            fd = os.open(tmp, os.O_WRONLY | os.O_CREAT | os.O_EXCL, 0o600)
            try:
                os.write(fd, (kid + "\n").encode("ascii"))
                os.fsync(fd)
            finally:
                os.close(fd)
            os.replace(tmp, self.keys_dir / CURRENT_FILE)
            self._fsync_dir()
        except OSError as exc:
            tmp.unlink(missing_ok=True)
            raise KeyStoreError(f"cannot update {self.keys_dir / CURRENT_FILE}: {exc.strerror}") from None

    def _fsync_dir(self) -> None:
        fd = os.open(self.keys_dir, os.O_RDONLY)
        try:
            os.fsync(fd)
        finally:
            os.close(fd)
