"""A transparency-log witness (C2SP tlog-witness, tlog-cosignature): `veriros witness serve`.

A witness keeps, per log origin, the latest checkpoint it cosigned, and cosigns a new one only when a
consistency proof shows that the new tree extends it. A log (or anyone holding a copy of the database) that
rewrites or rolls back history can then no longer get cosignatures, and robots that require K of them stop
accepting what it serves.

`POST /add-checkpoint` takes ``old <size>``, consistency proof lines (base64 hashes), a blank line and the
signed checkpoint, and answers the witness's `cosignature/v1` line. The checks, in the spec's order:
malformed request 400, unknown origin 404, no valid log signature 403, old size above the new size 400,
old size not the witness's own 409 (body: its size, `text/x.tlog.size`), a bad proof or a size-0 tree with
a wrong root 422. `GET /<sha256 hex of origin>/checkpoint` serves the latest cosigned checkpoint.

State lives in ``<data dir>/witness.db`` (SQLite, WAL, synchronous=FULL): the compare-and-update of a log's
size runs inside one BEGIN IMMEDIATE transaction and is durable before the answer is sent, so two racing
requests can never roll the witness back (the race the spec describes) and a crash loses no cosigned state.
Requests that a valid log signature makes attributable but that fail a consistency check are kept in a
`refusals` table: they are evidence of log misbehaviour.
"""

from __future__ import annotations

import base64
import binascii
import hashlib
import logging
import os
import re
import sqlite3
import threading
import time
from collections.abc import Callable, Iterable
from dataclasses import dataclass
from datetime import datetime, timezone
from pathlib import Path

from cryptography.hazmat.primitives.asymmetric.ed25519 import Ed25519PrivateKey
from cryptography.hazmat.primitives.serialization import Encoding, PublicFormat
from starlette.applications import Starlette
from starlette.concurrency import run_in_threadpool
from starlette.requests import Request
from starlette.responses import Response
from starlette.routing import Route

from app.errors import VerirosError
from app.transparency.checkpoint import Checkpoint
from app.transparency.note import (
    ALG_COSIGNATURE_V1,
    ALG_ED25519,
    InvalidSignature,
    Note,
    NoteError,
    Signature,
    Signer,
    UnverifiedNote,
    Verifier,
    create_key_file,
    open_note,
    parse_note,
)
from app.transparency.verify import EMPTY_ROOT, HASH_SIZE, ProofError, verify_consistency

log = logging.getLogger("veriros.witness")

KEY_FILE = "witness.key"
DB_FILE = "witness.db"
SIZE_CONTENT_TYPE = "text/x.tlog.size"
TEXT_CONTENT_TYPE = "text/plain; charset=utf-8"
MAX_PROOF_LINES = 63
MAX_BODY_BYTES = 1 << 20
MAX_REFUSALS_KEPT = 1000
_OLD_LINE = re.compile(r"old (0|[1-9][0-9]{0,18})")
_ORIGIN_HASH = re.compile(r"[0-9a-f]{64}")


class WitnessError(VerirosError):
    """The witness cannot start: its key file or state is unusable, or a log key is not a log key."""

    code = "witness_error"


# ---------------------------------------------------------------------------------------------------- keys


def default_name(public_key: bytes) -> str:
    """`veriros-witness/<first 16 hex of SHA-256(public key)>`: unique without any configuration."""
    return "veriros-witness/" + hashlib.sha256(public_key).hexdigest()[:16]


def load_or_create_key(data_dir: Path, name: str | None = None, *,
                       clock: Callable[[], float] = time.time) -> Signer:
    """The witness's cosigning key from ``<data_dir>/witness.key`` (0600), created on first use.

    `name` only applies when the key is created; an existing key keeps its name (its key id depends on it),
    and asking for a different one is an error rather than a silent new identity. `clock` dates the
    cosignatures (a seam for tests).
    """
    data_dir = Path(data_dir)
    path = data_dir / KEY_FILE
    try:
        data_dir.mkdir(mode=0o700, parents=True, exist_ok=True)
    except OSError as exc:
        raise WitnessError(f"cannot create the witness data directory {data_dir}: {exc.strerror}") from None
    if not path.exists():
        key = Ed25519PrivateKey.generate()
        public = key.public_key().public_bytes(Encoding.Raw, PublicFormat.Raw)
        signer = Signer(name or default_name(public), key, ALG_COSIGNATURE_V1)
        _write_new_key(path, signer.skey)
    try:
        text = path.read_text(encoding="ascii").strip()
    except (OSError, UnicodeDecodeError) as exc:
        raise WitnessError(f"cannot read the witness key {path}: {exc}") from None
    try:
        signer = Signer.parse(text, clock=clock)
    except NoteError:
        raise WitnessError(f"{path} does not hold a witness signer key") from None
    finally:
        del text
    if signer.verifier.alg != ALG_COSIGNATURE_V1:
        raise WitnessError(f"{path} holds a note key, not a cosignature/v1 witness key")
    if name is not None and name != signer.name:
        raise WitnessError(f"the witness key in {path} is named {signer.name!r}, not {name!r}")
    return signer


def _write_new_key(path: Path, skey: str) -> None:
    try:
        create_key_file(path, skey)
    except OSError as exc:
        raise WitnessError(f"cannot write the witness key {path}: {exc.strerror}") from None


def parse_log_key(text: str) -> Verifier:
    """A log's verifier key (type 0x01, as `GET /v1/log/key` serves it), or WitnessError."""
    try:
        v = Verifier.parse(text.strip())
    except NoteError as exc:
        raise WitnessError(f"log key {text.strip()!r}: {exc}") from None
    if v.alg != ALG_ED25519:
        raise WitnessError(f"log key {v.name}: a log signs checkpoints with an Ed25519 note key (type 0x01)")
    return v


# ---------------------------------------------------------------------------------------------------- state


@dataclass(frozen=True, slots=True)
class Stored:
    """A log's latest cosigned checkpoint as the witness keeps it."""

    size: int
    root: bytes
    note: str


class WitnessStore:
    """The witness's durable state: one row per origin, plus the refusals it could attribute to a log."""

    def __init__(self, path: Path) -> None:
        self.path = Path(path)
        self._conn = sqlite3.connect(self.path, timeout=30, isolation_level=None, check_same_thread=False)
        self._lock = threading.Lock()
        with self._lock:
            c = self._conn
            c.execute("PRAGMA journal_mode=WAL")
            c.execute("PRAGMA synchronous=FULL")
            c.execute("CREATE TABLE IF NOT EXISTS checkpoints (origin TEXT PRIMARY KEY, size INTEGER NOT NULL, "
                      "root BLOB NOT NULL, note TEXT NOT NULL, updated_at TEXT NOT NULL)")
            c.execute("CREATE TABLE IF NOT EXISTS refusals (id INTEGER PRIMARY KEY, origin TEXT NOT NULL, "
                      "received_at TEXT NOT NULL, status INTEGER NOT NULL, reason TEXT NOT NULL, "
                      "request TEXT NOT NULL)")
        try:
            os.chmod(self.path, 0o600)
        except OSError:
            pass

    def close(self) -> None:
        with self._lock:
            self._conn.close()

    def latest(self, origin: str) -> Stored | None:
        with self._lock:
            row = self._conn.execute("SELECT size, root, note FROM checkpoints WHERE origin = ?",
                                     (origin,)).fetchone()
        return None if row is None else Stored(int(row[0]), bytes(row[1]), str(row[2]))

    def origins(self) -> list[str]:
        with self._lock:
            return [r[0] for r in self._conn.execute("SELECT origin FROM checkpoints ORDER BY origin")]

    def refusals(self, origin: str) -> list[tuple[int, str]]:
        """(HTTP status, reason) of the refused, validly signed requests kept for `origin`, oldest first."""
        with self._lock:
            return [(int(r[0]), str(r[1])) for r in self._conn.execute(
                "SELECT status, reason FROM refusals WHERE origin = ? ORDER BY id", (origin,))]

    def update(self, origin: str, decide: Callable[[Stored | None], tuple[Stored | None, bytes]]) -> bytes:
        """Run `decide(current)` and store what it returns, atomically (BEGIN IMMEDIATE, across processes).

        `decide` answers (new state or None to keep the current one, result); if it raises, nothing changes.
        """
        with self._lock:
            c = self._conn
            c.execute("BEGIN IMMEDIATE")
            try:
                row = c.execute("SELECT size, root, note FROM checkpoints WHERE origin = ?", (origin,)).fetchone()
                current = None if row is None else Stored(int(row[0]), bytes(row[1]), str(row[2]))
                new, result = decide(current)
                if new is not None:
                    c.execute("INSERT INTO checkpoints (origin, size, root, note, updated_at) VALUES (?, ?, ?, ?, ?) "
                              "ON CONFLICT(origin) DO UPDATE SET size = excluded.size, root = excluded.root, "
                              "note = excluded.note, updated_at = excluded.updated_at",
                              (origin, new.size, new.root, new.note, _now_text()))
                c.execute("COMMIT")
            except BaseException:
                c.execute("ROLLBACK")
                raise
        return result

    def record_refusal(self, origin: str, status: int, reason: str, request: bytes) -> None:
        with self._lock:
            c = self._conn
            c.execute("BEGIN IMMEDIATE")
            try:
                c.execute("INSERT INTO refusals (origin, received_at, status, reason, request) VALUES (?, ?, ?, ?, ?)",
                          (origin, _now_text(), status, reason, request.decode("utf-8", "replace")))
                c.execute("DELETE FROM refusals WHERE origin = ? AND id <= (SELECT id FROM refusals WHERE origin = ? "
                          "ORDER BY id DESC LIMIT 1 OFFSET ?)", (origin, origin, MAX_REFUSALS_KEPT))
                c.execute("COMMIT")
            except BaseException:
                c.execute("ROLLBACK")
                raise


def _now_text() -> str:
    return datetime.now(timezone.utc).strftime("%Y-%m-%dT%H:%M:%S.%fZ")


# ---------------------------------------------------------------------------------------------------- protocol


@dataclass(frozen=True, slots=True)
class Answer:
    """An HTTP answer of the witness: status, body and content type."""

    status: int
    body: bytes
    content_type: str = TEXT_CONTENT_TYPE

    @classmethod
    def text(cls, status: int, message: str) -> Answer:
        return cls(status, (message + "\n").encode("utf-8"))


class _Refuse(Exception):
    def __init__(self, answer: Answer) -> None:
        super().__init__(answer.body.decode("utf-8", "replace"))
        self.answer = answer


@dataclass(frozen=True, slots=True)
class AddCheckpointRequest:
    """A parsed `add-checkpoint` body (syntax only; nothing verified)."""

    old_size: int
    proof: tuple[bytes, ...]
    note_text: str


def parse_add_checkpoint(body: bytes) -> AddCheckpointRequest:
    """Split an `add-checkpoint` body into old size, proof hashes and the checkpoint note; ValueError names the
    part that is malformed."""
    try:
        text = body.decode("utf-8")
    except UnicodeDecodeError:
        raise ValueError("the request body is not UTF-8") from None
    first, sep, rest = text.partition("\n")
    if not sep:
        raise ValueError("old size line: missing (the body starts with 'old <size>' and a newline)")
    m = _OLD_LINE.fullmatch(first)
    if m is None:
        raise ValueError("old size line: must be 'old <decimal size without leading zeroes>'")
    proof: list[bytes] = []
    while True:
        line, sep, rest = rest.partition("\n")
        if not sep:
            raise ValueError("consistency proof: the blank line before the checkpoint is missing")
        if line == "":
            break
        if len(proof) == MAX_PROOF_LINES:
            raise ValueError(f"consistency proof: more than {MAX_PROOF_LINES} lines")
        try:
            h = base64.b64decode(line.encode("ascii"), validate=True)
        except (binascii.Error, UnicodeEncodeError, ValueError):
            raise ValueError(f"consistency proof: line {len(proof) + 1} is not base64") from None
        if len(h) != HASH_SIZE:
            raise ValueError(f"consistency proof: line {len(proof) + 1} is not a {HASH_SIZE}-byte hash")
        proof.append(h)
    if not rest:
        raise ValueError("checkpoint: missing after the blank line")
    return AddCheckpointRequest(int(m.group(1)), tuple(proof), rest)


class Witness:
    """The witness's decisions, independent of HTTP: `add_checkpoint(body)` and `checkpoint(origin hash)`."""

    def __init__(self, store: WitnessStore, signer: Signer, log_keys: Iterable[Verifier]) -> None:
        if signer.verifier.alg != ALG_COSIGNATURE_V1:
            raise WitnessError("a witness cosigns with a cosignature/v1 key (type 0x04)")
        self.store = store
        self.signer = signer
        self.logs: dict[str, list[Verifier]] = {}
        for k in log_keys:
            if k.alg != ALG_ED25519:
                raise WitnessError(f"log key {k.name}: not an Ed25519 note key")
            self.logs.setdefault(k.name, []).append(k)
        self.refused = 0

    @property
    def vkey(self) -> str:
        """The witness's verifier key (`veriros witness key` prints it)."""
        return self.signer.verifier.vkey

    def add_checkpoint(self, body: bytes) -> Answer:
        """Handle one `add-checkpoint` request body; never raises for bad input."""
        try:
            return self._add(body)
        except _Refuse as r:
            self.refused += 1
            return r.answer

    def _add(self, body: bytes) -> Answer:
        try:
            req = parse_add_checkpoint(body)
        except ValueError as exc:
            raise _Refuse(Answer.text(400, str(exc))) from None
        try:
            note = parse_note(req.note_text)
            cp = Checkpoint.parse(note.text)
        except NoteError as exc:
            raise _Refuse(Answer.text(400, f"checkpoint: {exc}")) from None
        keys = self.logs.get(cp.origin)
        if keys is None:
            raise _Refuse(Answer.text(404, f"checkpoint: unknown log origin {cp.origin!r}"))
        try:
            opened = open_note(note, keys)
        except InvalidSignature as exc:
            raise _Refuse(Answer.text(403, f"checkpoint: {exc}")) from None
        except UnverifiedNote:
            raise _Refuse(Answer.text(403, f"checkpoint: not signed by the key of log {cp.origin!r}")) from None
        except NoteError as exc:
            raise _Refuse(Answer.text(403, f"checkpoint: {exc}")) from None
        # From here on the request is the log's own (validly signed): refusals are kept as evidence.
        try:
            return self._consistent(req, cp, opened.text, opened.verified)
        except _Refuse as r:
            if r.answer.status == 422:
                self.store.record_refusal(cp.origin, r.answer.status, r.answer.body.decode().strip(), body)
                log.warning("refused a checkpoint of %s at size %d: %s", cp.origin, cp.size,
                            r.answer.body.decode().strip())
            raise

    def _consistent(self, req: AddCheckpointRequest, cp: Checkpoint, text: str,
                    log_signatures: tuple[Signature, ...]) -> Answer:
        if req.old_size > cp.size:
            raise _Refuse(Answer.text(400, f"old size {req.old_size} is above the checkpoint size {cp.size}"))
        if cp.size == 0 and cp.root_hash != EMPTY_ROOT:
            raise _Refuse(Answer.text(422, "checkpoint: a tree of size 0 must have the empty tree's root"))
        if req.old_size == 0 and req.proof:
            raise _Refuse(Answer.text(422, "consistency proof: must be empty when the old size is 0"))

        def decide(current: Stored | None) -> tuple[Stored | None, bytes]:
            known = 0 if current is None else current.size
            if req.old_size != known:
                raise _Refuse(Answer(409, f"{known}\n".encode("ascii"), SIZE_CONTENT_TYPE))
            if current is not None:
                try:
                    verify_consistency(current.size, cp.size, current.root, cp.root_hash, req.proof)
                except ProofError as exc:
                    raise _Refuse(Answer.text(422, f"consistency proof: {exc.message}")) from None
            cosig = Signature(self.signer.name, self.signer.key_id, self.signer.sign(text.encode("utf-8")))
            # Served to monitors: the log's signatures this witness verified and its own, nothing unverified.
            served = Note(text, (*log_signatures, cosig)).format()
            return Stored(cp.size, cp.root_hash, served), cosig.line.encode("utf-8")

        return Answer(200, self.store.update(cp.origin, decide))

    def checkpoint(self, origin_hash: str) -> Answer:
        """`GET /<origin hash>/checkpoint`: the latest checkpoint cosigned for that log, with both signatures."""
        if not _ORIGIN_HASH.fullmatch(origin_hash):
            return Answer.text(404, "origin hash: 64 lowercase hex digits of SHA-256(origin)")
        for origin in self.logs:
            if hashlib.sha256(origin.encode("utf-8")).hexdigest() == origin_hash:
                stored = self.store.latest(origin)
                if stored is not None:
                    return Answer(200, stored.note.encode("utf-8"))
        return Answer.text(404, "no checkpoint cosigned for that log")


# ---------------------------------------------------------------------------------------------------- HTTP


def create_witness_app(witness: Witness) -> Starlette:
    """The witness as an ASGI app (Starlette): add-checkpoint, the monitoring checkpoint, a health check."""

    def respond(a: Answer) -> Response:
        # Set verbatim: Starlette would append a charset to text/x.tlog.size, which the spec names exactly.
        return Response(a.body, status_code=a.status, headers={"content-type": a.content_type})

    async def add_checkpoint(request: Request) -> Response:
        body = bytearray()
        async for chunk in request.stream():
            body += chunk
            if len(body) > MAX_BODY_BYTES:
                return respond(Answer.text(413, f"request body is larger than {MAX_BODY_BYTES} bytes"))
        return respond(await run_in_threadpool(witness.add_checkpoint, bytes(body)))

    async def checkpoint(request: Request) -> Response:
        return respond(await run_in_threadpool(witness.checkpoint, request.path_params["origin_hash"]))

    async def healthz(request: Request) -> Response:
        return respond(Answer.text(200, "ok"))

    async def key(request: Request) -> Response:
        return respond(Answer.text(200, witness.vkey))

    return Starlette(routes=[
        Route("/add-checkpoint", add_checkpoint, methods=["POST"]),
        Route("/{origin_hash}/checkpoint", checkpoint, methods=["GET"]),
        Route("/healthz", healthz, methods=["GET"]),
        Route("/key", key, methods=["GET"]),
    ])


def serve(data_dir: Path, port: int, log_keys: list[Verifier], *, host: str = "127.0.0.1",
          name: str | None = None, log_level: str = "info") -> None:
    """Run the witness with uvicorn until SIGINT/SIGTERM."""
    import uvicorn

    signer = load_or_create_key(data_dir, name)
    store = WitnessStore(Path(data_dir) / DB_FILE)
    witness = Witness(store, signer, log_keys)
    log.info("witness %s for %s listening on %s:%d", witness.vkey, ", ".join(sorted(witness.logs)), host, port)
    try:
        uvicorn.run(create_witness_app(witness), host=host, port=port, log_level=log_level, access_log=False)
    finally:
        store.close()
