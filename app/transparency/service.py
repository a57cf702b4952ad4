"""The transparency log of one CA process: its key, checkpointer and witness client, and the read API answers.

Routes (app/api/routes/log.py) call these functions and only map results to HTTP. Everything served is
bounded by the latest *published* checkpoint: tiles, bundles and proofs exist only for trees a signed
checkpoint commits to, so a client never sees a tree size the log has not signed.
"""

from __future__ import annotations

import base64
import json
import threading
from collections import OrderedDict
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

from sqlalchemy import text
from sqlalchemy.engine import Connection, Engine

from app.errors import InvalidInput, NotFound
from app.transparency import checkpoints, store
from app.transparency.checkpoints import Checkpointer, StoredCheckpoint
from app.transparency.logkey import load_or_create
from app.transparency.merkle import ProofError
from app.transparency.note import Signer
from app.transparency.tiles import TilePathError, parse_tile_path

MAX_QUERY_INT = 2**63 - 1
_ENTRY = text("SELECT seq, kind, certificate_id, body, recorded_at FROM ledger_entries WHERE seq = :seq")


@dataclass(frozen=True, slots=True)
class ReadyCheck:
    """A named readiness check with its figures (the shape `/readyz` collects from `app.state.ready_checks`)."""

    name: str
    ok: bool
    detail: dict[str, Any]

    def to_dict(self) -> dict[str, Any]:
        return {"ok": self.ok, **self.detail}


@dataclass(frozen=True, slots=True)
class TileAnswer:
    """Bytes of a tile or entry bundle and whether it is full (immutable, cacheable for a year)."""

    data: bytes
    full: bool


class TransparencyLog:
    """The log of one CA process: signer, checkpointer thread and (if configured) the witness client."""

    def __init__(self, engine: Engine, read_engine: Engine, signer: Signer, *, interval_ms: int = 500,
                 witnesses: str = "", metrics_registry: Any | None = None) -> None:
        from app.transparency.submit import WitnessSubmitter, parse_witnesses

        self.engine = engine
        self.read_engine = read_engine
        self.signer = signer
        configs = parse_witnesses(witnesses)
        self.submitter = WitnessSubmitter(configs, registry=metrics_registry) if configs else None
        self.checkpointer = Checkpointer(engine, read_engine, signer, interval_ms=interval_ms,
                                         submitter=self.submitter)
        self.proofs = ProofReader(read_engine)
        self._unlisten: Any = None
        if metrics_registry is not None:
            self._register_metrics(metrics_registry)

    def _register_metrics(self, registry: Any) -> None:
        from prometheus_client import Gauge

        size = Gauge("veriros_log_checkpoint_size", "Tree size of the latest published checkpoint", registry=registry)
        age = Gauge("veriros_log_checkpoint_age_seconds", "Age of the latest published checkpoint", registry=registry)
        tree = Gauge("veriros_log_tree_size", "Leaves in the Merkle tree (ledger entries)", registry=registry)
        size.set_function(lambda: float(self._latest_figures()[1]))
        age.set_function(lambda: float(self._latest_figures()[2]))
        tree.set_function(lambda: float(self._latest_figures()[0]))

    def _latest_figures(self) -> tuple[int, int, float]:
        """(tree size, checkpoint size, checkpoint age in seconds); -1 for a missing checkpoint."""
        with self.read_engine.connect() as conn:
            size = store.tree_size(conn)
            last = checkpoints.latest(conn)
        if last is None:
            return size, -1, -1.0
        return size, last.size, max(0.0, self.checkpointer.clock() - last.created_ms / 1000)

    @classmethod
    def from_settings(cls, settings: Any, engine: Engine, read_engine: Engine,
                      metrics_registry: Any | None = None) -> TransparencyLog:
        """The log for a data directory and its settings (key created on first use)."""
        store.watch_engine(engine)  # before any request thread uses the engine
        return cls(engine, read_engine, load_or_create(settings.data_dir, settings.log_origin),
                   interval_ms=settings.checkpoint_interval_ms, witnesses=settings.witnesses,
                   metrics_registry=metrics_registry)

    def start(self, on_append: Callable[[Callable[[], None]], Callable[[], None]] | None = None) -> TransparencyLog:
        """Catch the tree up with the ledger (databases from before the tree), then start checkpointing.

        `on_append` registers a wake-up after each committed append (`Ledger.on_append`), so a checkpoint
        follows new entries as soon as the interval allows; without it the checkpointer polls every interval.
        """
        with self.engine.connect() as conn, conn.begin():
            store.catch_up(conn)
        if on_append is not None:
            self._unlisten = on_append(self.checkpointer.wake)
        self.checkpointer.start()
        return self

    def stop(self) -> None:
        if self._unlisten is not None:
            self._unlisten()
            self._unlisten = None
        self.checkpointer.stop()
        self.proofs.stop()
        if self.submitter is not None:
            self.submitter.close()

    @property
    def verifier_key(self) -> str:
        """The log's verifier key, `<origin>+<key id>+<base64(0x01 || key)>`."""
        return self.signer.verifier.vkey

    def ready_checks(self) -> list[Callable[[Any], Any]]:
        """Readiness checks for `/readyz` (SPEC §14): the checkpoint keeps up, no witness refused the last one."""
        return [self.checkpoint_check, self.witness_check]

    def checkpoint_check(self, state: Any = None) -> ReadyCheck:
        """Fails when the log found its tree smaller than a checkpoint it signed, or when new entries have
        waited for a checkpoint much longer than the interval (the checkpointer is stuck)."""
        size, cp_size, age = self._latest_figures()
        stale_after = max(5.0, 20 * self.checkpointer.interval_ms / 1000)
        problem = self.checkpointer.problem
        ok = problem is None and cp_size >= 0 and (cp_size == size or age <= stale_after)
        return ReadyCheck("transparency_checkpoint", ok, {"tree_size": size, "checkpoint_size": cp_size,
                                                           "checkpoint_age_s": round(age, 3), "problem": problem})

    def witness_check(self, state: Any = None) -> ReadyCheck:
        """Fails while a configured witness's last answer was a refusal or an error (counted in /metrics)."""
        witnesses = [] if self.submitter is None else self.submitter.status()
        ok = all(w["last_problem"] is None for w in witnesses)
        return ReadyCheck("transparency_witnesses", ok, {
            "witness_refusals": 0 if self.submitter is None else self.submitter.refusals_total,
            "witnesses": witnesses})


# ---------------------------------------------------------------------------------------------------- read API


def published(conn: Connection) -> StoredCheckpoint:
    """The latest checkpoint, or NotFound before the first one is published."""
    cp = checkpoints.latest(conn)
    if cp is None:
        raise NotFound("the log has not published a checkpoint yet", field="checkpoint")
    return cp


def tile(conn: Connection, path: str) -> TileAnswer:
    """`GET /v1/log/tile/<path>`: a hash tile or entry bundle inside the published tree (422 / 404 otherwise)."""
    try:
        ref = parse_tile_path(path)
    except TilePathError as exc:
        raise InvalidInput(f"tile path: {exc}", field=exc.field) from None
    cp = published(conn)
    try:
        data = store.read_bundle(conn, ref, cp.size) if ref.level is None else store.read_tile(conn, ref, cp.size)
    except ValueError as exc:  # an entry too long for a bundle's uint16 length (refused at ingestion since)
        raise NotFound(f"tile/{path}: {exc}", field="index") from None
    if data is None:
        raise NotFound(f"tile/{path} is not in the published tree (size {cp.size})", field="index")
    return TileAnswer(data, ref.full)


def query_int(value: str | None, field: str) -> int:
    """A non-negative decimal query parameter (no sign, no leading '+', at most 2^63 - 1)."""
    if value is None:
        raise InvalidInput(f"{field}: query parameter required", field=field)
    if not value.isascii() or not value.isdigit() or len(value) > 19 or int(value) > MAX_QUERY_INT:
        raise InvalidInput(f"{field} must be a non-negative integer", field=field)
    return int(value)


def _b64(hashes: list[bytes]) -> list[str]:
    return [base64.b64encode(h).decode("ascii") for h in hashes]


def inclusion(conn: Connection, index_text: str | None, size_text: str | None) -> dict[str, Any]:
    """`GET /v1/log/proof/inclusion?index=I&size=N` (RFC 9162 §2.1.3) within the published tree."""
    index, size = query_int(index_text, "index"), query_int(size_text, "size")
    cp = published(conn)
    if not 1 <= size <= cp.size:
        raise InvalidInput(f"size must be between 1 and the latest checkpoint's size {cp.size}", field="size")
    if index >= size:
        raise InvalidInput(f"index must be below size ({size})", field="index")
    return {"index": index, "size": size, "hashes": _b64(store.inclusion_proof(conn, index, size))}


def consistency(conn: Connection, from_text: str | None, to_text: str | None) -> dict[str, Any]:
    """`GET /v1/log/proof/consistency?from=M&to=N` (RFC 9162 §2.1.4) within the published tree."""
    old, new = query_int(from_text, "from"), query_int(to_text, "to")
    cp = published(conn)
    if new > cp.size:
        raise InvalidInput(f"to must be at most the latest checkpoint's size {cp.size}", field="to")
    if old > new:
        raise InvalidInput("from must be at most to", field="from")
    return {"from": old, "to": new, "hashes": _b64(store.consistency_proof(conn, old, new))}


# ---------------------------------------------------------------------------------------------------- proofs in documents


class _ProofCache:
    """Recent `log` objects by (database, entry seq, checkpoint size, checkpoint note length)."""

    def __init__(self, size: int = 20000) -> None:
        self.size = size
        self._d: OrderedDict[tuple[str, int, int, int], dict[str, Any]] = OrderedDict()
        self._lock = threading.Lock()

    def get(self, key: tuple[str, int, int, int]) -> dict[str, Any] | None:
        with self._lock:
            v = self._d.get(key)
            if v is not None:
                self._d.move_to_end(key)
            return v

    def put(self, key: tuple[str, int, int, int], value: dict[str, Any]) -> None:
        with self._lock:
            self._d[key] = value
            while len(self._d) > self.size:
                self._d.popitem(last=False)


_PROOFS = _ProofCache()


def entry_proof(conn: Connection, entry_seq: int) -> dict[str, Any] | None:
    """The `log` object of a status document or certificate: the latest checkpoint, the entry's inclusion in it.

    ``{"checkpoint": note with cosignatures, "entry_seq": S, "inclusion": [base64...], "entry": leaf text}``;
    `entry` is the entry's RFC 8785 text (the leaf data), so a verifier can hash it and check what it says.
    None while no published checkpoint covers the entry yet (at most one checkpoint interval).
    """
    cp = checkpoints.latest(conn)
    if cp is None or cp.size < entry_seq or entry_seq < 1:
        return None
    key = (str(conn.engine.url), entry_seq, cp.size, len(cp.note))
    got = _PROOFS.get(key)
    if got is not None:
        return got
    row = conn.execute(_ENTRY, {"seq": entry_seq}).fetchone()
    if row is None:
        return None
    try:
        path = store.inclusion_proof(conn, entry_seq - 1, cp.size)
    except ProofError:
        return None
    out = {"checkpoint": cp.note, "entry_seq": entry_seq, "inclusion": _b64(path),
           "entry": store.leaf_data(*row).decode("utf-8")}
    _PROOFS.put(key, out)
    return out


def entry_says(log: dict[str, Any]) -> tuple[str, str | None, str | None]:
    """The (status, reason, property_id) the entry in a `log` object sets: an admission sets `valid`."""
    entry = json.loads(log["entry"])
    if entry["kind"] == "admission":
        return ("valid", None, None)
    body = entry["body"]
    return (body["status"], body.get("reason"), body.get("property_id"))


class ProofReader:
    """`log` objects for status documents and certificates (SPEC §13), on one long-lived read connection.

    Like the status reader: single indexed SELECTs in WAL mode, no pool checkout; a proof is computed only the
    first time an (entry, checkpoint) pair is asked for, then cached.
    """

    def __init__(self, read_engine: Engine) -> None:
        self.engine = read_engine
        self._lock = threading.Lock()
        self._conn: Connection | None = None

    def _entries(self, certificate_id: str) -> tuple[int | None, int] | None:
        with self._lock:
            if self._conn is None:
                self._conn = self.engine.connect()
            try:
                got = store.certificate_entries(self._conn, certificate_id)
            finally:
                self._conn.rollback()  # end the read snapshot: the next call sees new commits
        return got

    def _log(self, entry_seq: int) -> dict[str, Any] | None:
        with self.engine.connect() as conn:
            return entry_proof(conn, entry_seq)

    def status_log(self, certificate_id: str, status: str, reason: str | None,
                   property_id: str | None) -> tuple[bool, dict[str, Any] | None]:
        """(consistent, log): the proof of the entry behind the certificate's current status.

        `consistent` is False when that entry does not set the given status (the status changed between the
        two reads: the caller reads both again); `log` is None while no checkpoint covers the entry yet.
        An `expired` status is computed from the certificate's expiry, so any entry is consistent with it.
        """
        seqs = self._entries(certificate_id)
        if seqs is None:
            return True, None
        log = self._log(seqs[1])
        if log is None:
            return True, None
        if status != "expired" and entry_says(log) != (status, reason, property_id):
            return False, None
        return True, log

    def admission_log(self, certificate_id: str) -> dict[str, Any] | None:
        """The proof of the certificate's admission entry (for `GET /v1/certificates/{id}`)."""
        seqs = self._entries(certificate_id)
        if seqs is None or seqs[0] is None:
            return None
        return self._log(seqs[0])

    def stop(self) -> None:
        with self._lock:
            if self._conn is not None:
                self._conn.close()
                self._conn = None
