"""The CA's Ed25519 signing keys on disk, their rotation, and the public JWKS (SPEC §5).

Layout under ``<data_dir>/keys/`` (directory mode 0700, refused when group or others may write it):

* ``<kid>.pem``: one PKCS#8 PEM private key per key ever created, mode 0600, written to a temporary file
  opened ``O_CREAT | O_EXCL`` 0600, fsynced and renamed into place, so no reader ever sees a partial or
  world-readable key. A temporary file left by a crash is removed by the next `ensure` or rotation (under
  the lock, so never one being written);
* ``CURRENT``: the kid that signs new tokens (replaced atomically);
* ``NEXT``: ``<kid> <unix time>``, a key already published in the JWKS that starts signing at that time
  (`schedule_rotation`), so verifiers holding a cached JWKS (max-age `JWKS_MAX_AGE_S`) know it first;
* ``.lock``: serialises `ensure` and rotations across processes (server, worker, CLI).

The kid is the RFC 7638 JWK thumbprint (SHA-256, base64url) of the public key. Old keys are never removed,
so the JWKS keeps verifying every certificate issued before a rotation.

**Pinning.** `ensure` loads every key into memory. From then on the store checks the directory on every
signature: a pinned key file that vanishes or changes, a replaced keys directory, a corrupt ``CURRENT`` or
one naming a key that is not a properly protected file of ours are an *alarm*: `current()` raises
`KeyStoreError` (HTTP 503, message without absolute paths), `problem()` says why (health reports it), and
the JWKS keeps serving the pinned public keys, never a newcomer. Keys added by a rotation are adopted only
when they are 0600 files owned by this user in the same directory.

Private key material never appears in a log line, an exception message or a repr.
"""

from __future__ import annotations

import base64
import fcntl
import hashlib
import logging
import os
import re
import secrets
import stat
import threading
import time
from collections.abc import Callable, Iterator
from contextlib import contextmanager
from dataclasses import dataclass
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
from app.errors import StorageUnavailable

KEY_SUFFIX = ".pem"
CURRENT_FILE = "CURRENT"
NEXT_FILE = "NEXT"
LOCK_FILE = ".lock"
TMP_SUFFIX = ".tmp"
# The JWKS answer's Cache-Control max-age: a new key is published at least this long before it signs.
JWKS_MAX_AGE_S = 300
_KID_RE = re.compile(r"^[A-Za-z0-9_-]{43}$")  # base64url of a SHA-256 digest, no padding

log = logging.getLogger("veriros.keys")
_ABS_PATH = re.compile(r"(?<![\w.])/[^\s:;,'\"()]+")  # an absolute path inside a message


class KeyStoreError(StorageUnavailable):
    """The key directory is missing, unreadable, inconsistent or changed under us (HTTP 503).

    `message` names files relative to the data directory (it may reach anonymous callers); `detail` adds the
    absolute path and the fix, for the server log and the CLI. Neither ever carries key material.
    """

    code = "key_store_error"

    def __init__(self, message: str, *, detail: str | None = None) -> None:
        super().__init__(_ABS_PATH.sub("<path>", message))
        self.detail = detail or message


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


def loosely_writable(mode: int) -> bool:
    """True when group or others may write (the permission bits of an `os.stat` mode)."""
    return bool(stat.S_IMODE(mode) & 0o022)


@dataclass(frozen=True)
class _Pinned:
    private: Ed25519PrivateKey
    jwk: dict[str, str]
    digest: bytes  # SHA-256 of the file's bytes when pinned
    ident: tuple[int, int, int, int]  # (dev, ino, size, mtime_ns): a cheap "unchanged" test

    def __repr__(self) -> str:
        return f"_Pinned(kid={self.jwk['kid']!r})"


@dataclass(frozen=True)
class Rotation:
    """What `schedule_rotation` did: the new kid and when it starts signing (unix seconds)."""

    kid: str
    signs_from: float


class KeyStore:
    """Ed25519 keys under ``<data_dir>/keys/``: create, rotate, sign with the current one, publish all."""

    def __init__(self, data_dir: Path, *, clock: Callable[[], float] = time.time) -> None:
        self.data_dir = Path(data_dir)
        self.keys_dir = self.data_dir / "keys"
        self.clock = clock
        self._pinned: dict[str, _Pinned] = {}
        self._dir_ident: tuple[int, int] | None = None
        self._current: str | None = None
        self._next: tuple[str, float] | None = None
        self._problem: str | None = None
        self._mutex = threading.Lock()

    def __repr__(self) -> str:
        return f"KeyStore({str(self.keys_dir)!r})"

    # -- public API -----------------------------------------------------------------------------------

    def ensure(self, *, create: bool = True) -> str:
        """Check the key directory, recover from an interrupted first start, pin every key; the current kid.

        `create=False` refuses to make a first key (the database already holds certificates: a new key
        would silently become a new trust root while the old certificates stop verifying).
        """
        with self._locked():
            self._check_dir_mode()
            self._sweep_temporaries()
            kid = self._read_current()
            if kid is None:
                kid = self._first_key(create)
            self._promote_due_next()
            with self._mutex:
                self._pinned.clear()
                for k in self._kids_on_disk():
                    self._pin(k, strict=True)
                if kid not in self._pinned:
                    raise self._error(f"keys/{CURRENT_FILE} names {kid}, which has no key file",
                                      "restore that key file from a backup, or write the kid of an existing key "
                                      f"into {self.keys_dir / CURRENT_FILE}")
                st = os.stat(self.keys_dir)
                self._dir_ident = (st.st_dev, st.st_ino)
            self._refresh()
            if self._problem is not None:
                raise self._error(self._problem, "fix the key directory, then start again")
            assert self._current is not None
            return self._current

    def rotate(self) -> str:
        """Add a new key and make it sign at once (`keys rotate --now`); old keys stay in the JWKS."""
        with self._locked():
            self._check_dir_mode()
            self._sweep_temporaries()
            kid = self._create_key()
            self._write_file(CURRENT_FILE, kid + "\n")
            (self.keys_dir / NEXT_FILE).unlink(missing_ok=True)
            self._fsync_dir()
        self._refresh()
        return kid

    def schedule_rotation(self, publish_s: float = JWKS_MAX_AGE_S) -> Rotation:
        """Add a new key, published in the JWKS at once, that starts signing `publish_s` seconds from now.

        A verifier that fetched the JWKS just before the rotation keeps it up to max-age seconds; a token
        signed by the new key earlier would fail for it. Refused while another scheduled key is not due yet.
        """
        with self._locked():
            self._check_dir_mode()
            self._sweep_temporaries()
            self._promote_due_next()
            pending = self._read_next()
            if pending is not None:
                raise self._error(f"a rotation is already scheduled: key {pending[0]} signs from "
                                  f"{_iso(pending[1])}", "wait for it, or use `veriros keys rotate --now`")
            kid = self._create_key()
            signs_from = self.clock() + publish_s
            self._write_file(NEXT_FILE, f"{kid} {signs_from:.3f}\n")
            self._fsync_dir()
        self._refresh()
        return Rotation(kid, signs_from)

    def current(self) -> tuple[str, Ed25519PrivateKey]:
        """The kid and private key that sign new tokens, after checking the directory still holds them."""
        if self._dir_ident is None:
            if self._read_current() is None:
                raise KeyStoreError("no signing key yet: call KeyStore.ensure() first", detail=f"no signing key in {self.keys_dir}; "
                                    "call KeyStore.ensure() first")
            self.ensure(create=False)
        self._refresh()
        with self._mutex:
            if self._problem is not None or self._current is None:
                raise KeyStoreError(f"signing key store alarm: {self._problem}",
                                    detail=f"{self._problem} (in {self.keys_dir})")
            return self._current, self._pinned[self._current].private

    def problem(self) -> str | None:
        """Why signing is refused right now (a changed, vanished or corrupt key file), or None when healthy."""
        if self._dir_ident is None:
            return "signing keys not loaded"
        self._refresh()
        return self._problem

    def kids(self) -> list[str]:
        """Every pinned kid, the current one first, then the others sorted."""
        with self._mutex:
            return self._kids_unlocked()

    def _kids_unlocked(self) -> list[str]:
        current = self._current
        rest = sorted(k for k in self._pinned if k != current)
        return ([current] if current in self._pinned else []) + rest

    def jwks(self) -> dict[str, list[dict[str, str]]]:
        """RFC 7517 JWK Set of ALL pinned public keys (current first), so old certificates keep verifying.

        Served from memory: a key store in alarm still publishes what it had, never what replaced it.
        """
        if self._dir_ident is None and self._read_current() is not None:
            self.ensure(create=False)
        self._refresh()
        with self._mutex:
            return {"keys": [dict(self._pinned[k].jwk) for k in self._kids_unlocked()]}

    def signs_from(self) -> tuple[str, float] | None:
        """The scheduled key and its start time, while one is pending."""
        return self._read_next()

    # -- checks ---------------------------------------------------------------------------------------

    def _refresh(self) -> None:
        """Re-check the directory against the pinned set; record (and log once) any alarm."""
        problem: str | None = None
        current = self._current
        nxt: tuple[str, float] | None = None
        try:
            st = os.stat(self.keys_dir)
            if self._dir_ident is not None and (st.st_dev, st.st_ino) != self._dir_ident:
                problem = "the keys directory was replaced while the CA runs"
            elif loosely_writable(st.st_mode):
                problem = "the keys directory is writable by group or others"
            else:
                with self._mutex:
                    problem = self._check_pinned()
                if problem is None:
                    current = self._read_current()
                    nxt = self._read_next()
                    if current is None:
                        problem = f"keys/{CURRENT_FILE} is missing"
                    else:
                        problem = self._adopt(current) or (self._adopt(nxt[0]) if nxt else None)
                        if problem is None and nxt is not None and self.clock() >= nxt[1]:
                            current = nxt[0]
        except FileNotFoundError:
            problem = "the keys directory is missing"
        except KeyStoreError as exc:
            problem = exc.message
        except OSError as exc:
            problem = f"the keys directory cannot be read ({exc.strerror})"
        with self._mutex:
            if problem != self._problem:
                if problem is None:
                    log.warning("signing key store healthy again (%s)", self.keys_dir)
                else:
                    log.error("signing key store alarm: %s (%s); signing is refused until it is fixed",
                              problem, self.keys_dir)
            self._problem = problem
            if problem is None:
                self._current, self._next = current, nxt

    def _check_pinned(self) -> str | None:
        for kid, p in self._pinned.items():
            path = self.keys_dir / f"{kid}{KEY_SUFFIX}"
            try:
                st = os.stat(path)
            except FileNotFoundError:
                return f"key {kid} vanished"
            if (st.st_dev, st.st_ino, st.st_size, st.st_mtime_ns) != p.ident:
                try:
                    data = path.read_bytes()
                except OSError:
                    return f"key {kid} is no longer readable"
                if hashlib.sha256(data).digest() != p.digest:
                    return f"key {kid} changed"
                del data
        return None

    def _adopt(self, kid: str) -> str | None:
        """Pin a key named by CURRENT/NEXT that is not pinned yet (a rotation by another process)."""
        with self._mutex:
            if kid in self._pinned:
                return None
            if self._dir_ident is None:
                return f"key {kid} is not loaded"
            try:
                self._pin(kid, strict=False)
            except KeyStoreError as exc:
                return exc.message
        log.info("adopted signing key %s (a rotation by another process)", kid)
        return None

    def _pin(self, kid: str, *, strict: bool) -> None:
        """Load and pin one key file. `strict=False` (a newcomer) also requires a 0600 file of this user."""
        path = self.keys_dir / f"{kid}{KEY_SUFFIX}"
        rel = f"keys/{kid}{KEY_SUFFIX}"
        try:
            fd = os.open(path, os.O_RDONLY | os.O_NOFOLLOW)
        except FileNotFoundError:
            raise self._error(f"{rel} does not exist", f"restore {path} from a backup") from None
        except OSError as exc:
            raise self._error(f"cannot read key file {rel}: {exc.strerror}", f"check {path}") from None
        try:
            st = os.fstat(fd)
            if not strict and (st.st_uid != os.geteuid() or stat.S_IMODE(st.st_mode) & 0o077):
                raise self._error(f"{rel} is not a 0600 file owned by the CA's user",
                                  f"only `veriros keys rotate` should add keys to {self.keys_dir}")
            chunks = []
            while chunk := os.read(fd, 65536):
                chunks.append(chunk)
            data = b"".join(chunks)
        finally:
            os.close(fd)
        try:
            key = load_pem_private_key(data, password=None)
        except (ValueError, TypeError):
            # `from None`: the underlying error must not drag the file's bytes into a traceback.
            raise self._error(f"key file {rel} is not a readable PEM private key",
                              f"restore {path} from a backup") from None
        digest = hashlib.sha256(data).digest()
        del data, chunks
        if not isinstance(key, Ed25519PrivateKey):
            raise self._error(f"key file {rel} does not hold an Ed25519 key", f"restore {path} from a backup")
        jwk = public_jwk(key.public_key())
        if jwk["kid"] != kid:
            raise self._error(f"key file {rel} holds a key whose thumbprint is not its name",
                              f"restore {path} from a backup")
        self._pinned[kid] = _Pinned(key, jwk, digest, (st.st_dev, st.st_ino, st.st_size, st.st_mtime_ns))

    def _check_dir_mode(self) -> None:
        self._make_dir()
        st = os.stat(self.keys_dir)
        if loosely_writable(st.st_mode):
            raise self._error("the keys directory is writable by group or others",
                              f"anyone who can write {self.keys_dir} can plant a signing key: check it was not "
                              f"tampered with, then `chmod 700 {self.keys_dir}`")
        if st.st_uid != os.geteuid():
            raise self._error("the keys directory belongs to another user",
                              f"{self.keys_dir} must belong to the user that runs the CA")
        if stat.S_IMODE(st.st_mode) != 0o700:
            os.chmod(self.keys_dir, 0o700)  # readable by others: tighten (nothing could be planted)

    def _error(self, message: str, fix: str) -> KeyStoreError:
        return KeyStoreError(message, detail=f"{message} ({self.keys_dir}): {fix}")

    # -- files ----------------------------------------------------------------------------------------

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
            self.data_dir.mkdir(mode=0o700, parents=True, exist_ok=True)
            if not self.keys_dir.exists():
                self.keys_dir.mkdir(mode=0o700)
                os.chmod(self.keys_dir, 0o700)  # mkdir honours the umask
        except FileExistsError:
            pass
        except OSError as exc:
            raise self._error(f"cannot create the keys directory: {exc.strerror}", "check the data directory") \
                from None

    def _sweep_temporaries(self) -> None:
        """Remove temporary files a killed writer left (under the lock: no writer is active)."""
        for name in os.listdir(self.keys_dir):
            if name.startswith(".") and name.endswith(TMP_SUFFIX):
                (self.keys_dir / name).unlink(missing_ok=True)
                log.warning("removed %s, left by an interrupted key write", name)

    def _first_key(self, create: bool) -> str:
        """No CURRENT: adopt the single key an interrupted first start made, or make the first key."""
        existing = self._kids_on_disk()
        if len(existing) == 1:
            # CURRENT is written only after the first key and never removed, and rotations replace it
            # atomically: one key without CURRENT is a first start killed in between. That key signed nothing.
            log.warning("keys/%s was missing next to a single key: a first start was interrupted; "
                        "making %s current", CURRENT_FILE, existing[0])
            self._write_file(CURRENT_FILE, existing[0] + "\n")
            self._fsync_dir()
            return existing[0]
        if existing:
            raise self._error(f"the keys directory holds {len(existing)} keys but no {CURRENT_FILE} file",
                              f"write the kid that should sign (one of {', '.join(sorted(existing))}) into "
                              f"{self.keys_dir / CURRENT_FILE}")
        if not create:
            raise self._error("no signing key, but the database already holds certificates",
                              "a new key would not verify them: restore the keys directory from a backup "
                              "(see docs/security.md, 'Keys')")
        kid = self._create_key()
        self._write_file(CURRENT_FILE, kid + "\n")
        self._fsync_dir()
        return kid

    def _promote_due_next(self) -> None:
        nxt = self._read_next()
        if nxt is not None and self.clock() >= nxt[1] and (self.keys_dir / f"{nxt[0]}{KEY_SUFFIX}").exists():
            self._write_file(CURRENT_FILE, nxt[0] + "\n")
            (self.keys_dir / NEXT_FILE).unlink(missing_ok=True)
            self._fsync_dir()

    def _kids_on_disk(self) -> list[str]:
        try:
            names = os.listdir(self.keys_dir)
        except FileNotFoundError:
            return []
        except OSError as exc:
            raise self._error(f"cannot list the keys directory: {exc.strerror}", "check its permissions") from None
        kids = (n[: -len(KEY_SUFFIX)] for n in names if n.endswith(KEY_SUFFIX))
        return [k for k in kids if _KID_RE.match(k)]

    def _read_small(self, name: str) -> str | None:
        try:
            with open(self.keys_dir / name, "rb") as f:
                data = f.read(256)
        except FileNotFoundError:
            return None
        except OSError as exc:
            raise self._error(f"cannot read keys/{name}: {exc.strerror}", "check its permissions") from None
        try:
            return data.decode("ascii").strip()
        except UnicodeDecodeError:
            raise self._error(f"keys/{name} does not name a key (expected an RFC 7638 kid)",
                              f"write the kid that should sign into {self.keys_dir / name}") from None

    def _read_current(self) -> str | None:
        kid = self._read_small(CURRENT_FILE)
        if not kid:
            return None
        if not _KID_RE.match(kid):
            raise self._error(f"keys/{CURRENT_FILE} does not name a key (expected an RFC 7638 kid)",
                              f"write the kid that should sign into {self.keys_dir / CURRENT_FILE}")
        return kid

    def _read_next(self) -> tuple[str, float] | None:
        text = self._read_small(NEXT_FILE)
        if not text:
            return None
        kid, _, when = text.partition(" ")
        try:
            at = float(when)
        except ValueError:
            at = float("nan")
        if not _KID_RE.match(kid) or at != at:
            raise self._error(f"keys/{NEXT_FILE} is not '<kid> <unix time>'",
                              f"remove {self.keys_dir / NEXT_FILE} and rotate again")
        return kid, at

    def _create_key(self) -> str:
        key = Ed25519PrivateKey.generate()
        jwk = public_jwk(key.public_key())
        kid = jwk["kid"]
        pem = key.private_bytes(Encoding.PEM, PrivateFormat.PKCS8, NoEncryption())
        try:
            self._write_file(f"{kid}{KEY_SUFFIX}", pem, exclusive_final=True)
            self._fsync_dir()
        finally:
            del pem
        return kid

    def _write_file(self, name: str, content: str | bytes, *, exclusive_final: bool = False) -> None:
        """Write via an O_EXCL 0600 temporary file, fsync, rename (atomic); the temporary never outlives a
        failure here, and one a kill left is swept by the next locked operation."""
        data = content.encode("ascii") if isinstance(content, str) else content
        final = self.keys_dir / name
        tmp = self.keys_dir / f".{name}.{secrets.token_hex(4)}{TMP_SUFFIX}"
        try:
            if exclusive_final and final.exists():
                raise FileExistsError(17, "File exists")
            fd = os.open(tmp, os.O_WRONLY | os.O_CREAT | os.O_EXCL | os.O_NOFOLLOW, 0o600)
            try:
                os.fchmod(fd, 0o600)
                os.write(fd, data)
                os.fsync(fd)
            finally:
                os.close(fd)
            os.replace(tmp, final)
        except OSError as exc:
            tmp.unlink(missing_ok=True)
            raise self._error(f"cannot write keys/{name}: {exc.strerror}", "check the disk and permissions") \
                from None
        finally:
            del data

    def _fsync_dir(self) -> None:
        fd = os.open(self.keys_dir, os.O_RDONLY)
        try:
            os.fsync(fd)
        finally:
            os.close(fd)


def _iso(ts: float) -> str:
    return time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime(ts))
