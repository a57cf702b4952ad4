"""Ledger services (SPEC §6-§7): admissions into the ledger, evidence ingestion, signed status and revocation
lists, manual revocation, recertification, the signed head and chain verification.

Transactions: every write runs on the write engine, whose transactions start with BEGIN IMMEDIATE, and takes
the lock only after all validation is done (validation needs only immutable certificate facts, cached per
process). Each service commits before it returns, so a 2xx answer means the rows are durable.
"""

from __future__ import annotations

import hashlib
import json
import sqlite3
import threading
import time
import uuid
import weakref
from collections import OrderedDict
from collections.abc import Callable, Iterator, Mapping
from dataclasses import dataclass, replace
from datetime import datetime, timedelta, timezone
from decimal import Context, Decimal
from typing import Any

from sqlalchemy.engine import Connection, Engine
from sqlmodel import Session

from app import jsonio
from app.certs import jws
from app.certs.jws import SigningKeySource
from app.errors import Conflict, Forbidden, InternalError, InvalidInput, NotFound, StorageUnavailable
from app.jsonio import MAX_DEPTH, depth_ok
from app.ledger import repository as repo
from app.ledger.hashing import (
    CanonicalError,
    VerifyResult,
    canonical_body,
    diag_value,
    format_recorded_at,
    ledger_value,
)
from app.ledger.models import IngestResult, LedgerHead, StatusView, StoredStatus, utc
from app.policy import rules
from app.policy.rules import CertificatePolicy, Transition

MAX_TUPLES = 1000
MAX_DIAG_CHARS = 65536
MAX_SEQ = 2**53 - 1
TUPLE_FIELDS = frozenset({"seq", "t", "property_id", "robustness", "counters", "pta_hash", "config_sha256", "diag",
                          "job_id"})
STATUS_CACHE_S = 1.0

KIND_ADMISSION = "admission"
KIND_EVIDENCE = "evidence"
KIND_STATUS = "status"
KIND_REVOCATION = "revocation"


def utcnow() -> datetime:
    return datetime.now(timezone.utc)


def _parse_db_time(v: Any) -> datetime:
    """A DateTime column as SQLite stores it (naive UTC text) or as SQLAlchemy returns it."""
    if isinstance(v, datetime):
        return utc(v)
    return utc(datetime.fromisoformat(str(v)))


# ---------------------------------------------------------------------------------------------------- certificates


@dataclass(frozen=True)
class CertMeta:
    """The immutable facts of a certificate that ingestion and the policy need (cached per process)."""

    id: str
    robot_id: str
    pta_hash: str
    config_sha256: str | None
    issued_at: datetime
    expires_at: datetime
    policy: CertificatePolicy
    kinds: Mapping[str, str]                 # property id -> deadlines | stl | probabilistic
    deadline_jobs: Mapping[str, frozenset[str]]


class _LRU:
    def __init__(self, size: int) -> None:
        self.size = size
        self._d: OrderedDict[Any, Any] = OrderedDict()
        self._lock = threading.Lock()

    def get(self, key: Any) -> Any:
        with self._lock:
            v = self._d.get(key)
            if v is not None:
                self._d.move_to_end(key)
            return v

    def put(self, key: Any, value: Any) -> None:
        with self._lock:
            self._d[key] = value
            self._d.move_to_end(key)
            while len(self._d) > self.size:
                self._d.popitem(last=False)


_META = _LRU(20000)


def meta_from_row(cert_id: str, robot_id: str, pta_hash: str, config_sha256: str | None, issued_at: Any,
                  expires_at: Any, payload_json: str) -> CertMeta:
    payload = jsonio.loads(payload_json)
    props = payload.get("properties") or {}
    kinds: dict[str, str] = {}
    jobs: dict[str, frozenset[str]] = {}
    for p in props.get("timing") or []:
        kinds[p["id"]] = p.get("kind", "deadlines")
        if kinds[p["id"]] == "deadlines":
            jobs[p["id"]] = frozenset(p.get("jobs") or [j["id"] for j in props["schedulability"]["jobs"]])
    for p in props.get("probabilistic") or []:
        kinds[p["id"]] = "probabilistic"
    return CertMeta(cert_id, robot_id, pta_hash, config_sha256, _parse_db_time(issued_at),
                    _parse_db_time(expires_at), CertificatePolicy.from_payload(payload), kinds, jobs)


def cert_meta(conn: Connection, cert_id: str) -> CertMeta:
    """The certificate's facts (cached: certificates never change after issuance), or NotFound."""
    key = (str(conn.engine.url), cert_id)
    m: CertMeta | None = _META.get(key)
    if m is not None:
        return m
    rows = conn.exec_driver_sql("SELECT id, robot_id, pta_hash, config_sha256, issued_at, expires_at, payload_json "
                                "FROM certificates WHERE id = ?", (cert_id,)).fetchall()
    if not rows:
        raise NotFound(f"no certificate {cert_id}", field="id")
    m = meta_from_row(*rows[0])
    _META.put(key, m)
    return m


def cert_meta_of(engine: Engine, cert_id: str) -> CertMeta:
    """`cert_meta` that opens a read connection only on a cache miss."""
    m: CertMeta | None = _META.get((str(engine.url), cert_id))
    if m is not None:
        return m
    with engine.connect() as conn:
        return cert_meta(conn, cert_id)


def cert_metas(conn: Connection, cert_ids: set[str]) -> dict[str, CertMeta]:
    return {cid: cert_meta(conn, cid) for cid in cert_ids}


# ---------------------------------------------------------------------------------------------------- admission


def _stale_at(policy: CertificatePolicy, state: rules.CertState) -> str | None:
    due = rules.stale_deadline(policy, state)
    return None if due is None else format_recorded_at(due)


def state_text(state: rules.CertState) -> str:
    return json.dumps(rules.state_to_json(state), separators=(",", ":"), sort_keys=True)


def record_admission(session: Session, row: Any, payload: Mapping[str, Any]) -> None:
    """Inside the issuing transaction: the `admission` ledger entry and the certificate's initial status."""
    conn = session.connection()
    issued = utc(row.issued_at)
    body = ledger_value({
        "robot_id": row.robot_id, "mission_id": row.mission_id, "pta_hash": row.pta_hash,
        "jobset_sha256": row.jobset_sha256, "config_sha256": row.config_sha256, "cert_quality": row.cert_quality,
        "issued_at": format_recorded_at(issued), "expires_at": format_recorded_at(utc(row.expires_at)),
        "jws_sha256": hashlib.sha256(row.jws.encode("ascii")).hexdigest(), "supersedes": row.supersedes,
    })
    recorded_at = format_recorded_at(utcnow())
    [entry] = repo.append(conn, [(KIND_ADMISSION, row.id, canonical_body(body))], recorded_at)
    policy = CertificatePolicy.from_payload(payload)
    state = rules.initial_state(issued)
    repo.insert_status(conn, StoredStatus(row.id, rules.VALID, None, None, recorded_at, entry.seq, state_text(state),
                                          0), _stale_at(policy, state))


# ---------------------------------------------------------------------------------------------------- evidence


@dataclass(frozen=True, slots=True)
class PreparedTuple:
    """A validated tuple: the robot's seq and the RFC 8785 text of its ledger body."""

    robot_seq: int
    body_text: str


_WIDE = Context(prec=400)
_MAX_MAGNITUDE = Decimal(10) ** 12
_INT_MAGNITUDE = 10**12
_json_str = json.encoder.encode_basestring  # RFC 8785's string escaping (ensure_ascii=False), C-accelerated


def _bad(where: str, name: str, msg: str) -> InvalidInput:
    return InvalidInput(f"{where}.{name} {msg}", field=f"{where}.{name}")


def _exact(v: Any, where: str, name: str) -> tuple[Decimal | int, str]:
    """A JSON number within SPEC §1's limits, and its canonical decimal text (never through a float)."""
    if type(v) is int:
        if -_INT_MAGNITUDE < v < _INT_MAGNITUDE:
            return v, str(v)
        raise _bad(where, name, "must be below 10^12 in magnitude")
    if not isinstance(v, Decimal) or isinstance(v, bool):
        raise _bad(where, name, "must be a JSON number")
    if not v.is_finite():
        raise _bad(where, name, "must be finite")
    n = v.normalize(_WIDE)
    if abs(n) >= _MAX_MAGNITUDE:
        raise _bad(where, name, "must be below 10^12 in magnitude")
    if len(n.as_tuple().digits) > 18:
        raise _bad(where, name, "has more than 18 significant digits")
    text = format(n, "f")
    return n, "0" if text == "-0" else text


def _text_field(v: Any, where: str, name: str, max_len: int = 128) -> str:
    if type(v) is not str or not v or len(v) > max_len:
        raise _bad(where, name, f"must be a non-empty string of at most {max_len} characters")
    return v


def _count(v: Any, where: str, name: str) -> int:
    if type(v) is int:
        return v
    if isinstance(v, Decimal) and v.is_finite() and v == v.to_integral_value() and not isinstance(v, bool):
        return int(v)
    raise _bad(where, name, "must be an integer")


def prepare_tuple(meta: CertMeta, tup: Any, where: str) -> PreparedTuple:
    """Validate one posted tuple against the certificate (422; 409 for a foreign PTA) and write its ledger body.

    The body is the tuple as posted with `t` and `robustness` as canonical decimal strings (app/ledger/hashing.py)
    and `diag` as `diag_value` keeps it; its RFC 8785 text is assembled here directly, in sorted key order
    (tests check it equals `canonical_body` of the same document).
    """
    if type(tup) is not dict:
        raise InvalidInput(f"{where} must be an object", field=where)
    if not tup.keys() <= TUPLE_FIELDS:
        name = sorted(set(tup) - TUPLE_FIELDS)[0]
        raise InvalidInput(f"{where}.{name}: unknown field", field=f"{where}.{name}")
    for name in ("seq", "t", "property_id", "pta_hash"):
        if name not in tup:
            raise InvalidInput(f"{where}.{name}: field required", field=f"{where}.{name}")
    seq = tup["seq"]
    if type(seq) is not int:
        raise _bad(where, "seq", "must be an integer")
    if not 0 <= seq <= MAX_SEQ:
        raise _bad(where, "seq", f"must be in [0, {MAX_SEQ}]")
    t, t_text = _exact(tup["t"], where, "t")
    if t < 0:
        raise _bad(where, "t", "must be >= 0 (mission time)")
    pid = _text_field(tup["property_id"], where, "property_id")
    kind = meta.kinds.get(pid)
    if kind is None:
        raise InvalidInput(f"{where}.property_id: the certificate lists no property {pid!r}",
                           field=f"{where}.property_id")
    pta = tup["pta_hash"]
    if type(pta) is not str:
        raise _bad(where, "pta_hash", "must be a string")
    if pta != meta.pta_hash:
        raise Conflict(f"{where}.pta_hash {pta[:80]!r} is not the certificate's PTA hash; nothing stored",
                       field=f"{where}.pta_hash")
    parts: list[str] = []
    if "config_sha256" in tup:
        cfg = tup["config_sha256"]
        parts.append('"config_sha256":' + ("null" if cfg is None else _json_str(_text_field(cfg, where,
                                                                                            "config_sha256"))))
    job_id = tup.get("job_id")
    rob_text: str | None = None
    if kind == "probabilistic":
        if "robustness" in tup:
            raise _bad(where, "robustness", f"is not for probabilistic property {pid!r}; send counters")
        c = tup.get("counters")
        if type(c) is not dict or c.keys() != {"failures", "trials"}:
            raise InvalidInput(f'{where}.counters must be {{"failures": int, "trials": int}} for {pid!r}',
                               field=f"{where}.counters")
        f, n = _count(c["failures"], where, "counters.failures"), _count(c["trials"], where, "counters.trials")
        if not 0 <= f <= n <= MAX_SEQ:
            raise InvalidInput(f"{where}.counters must satisfy 0 <= failures <= trials < 2^53",
                               field=f"{where}.counters")
        parts.append(f'"counters":{{"failures":{f},"trials":{n}}}')
    else:
        if "counters" in tup:
            raise _bad(where, "counters", f"is not for timing property {pid!r}; send robustness")
        if "robustness" not in tup:
            raise InvalidInput(f"{where}.robustness: field required for timing property {pid!r}",
                               field=f"{where}.robustness")
        rob_text = _exact(tup["robustness"], where, "robustness")[1]
        if kind == "deadlines":
            if job_id is None:
                raise InvalidInput(f"{where}.job_id: field required for deadlines property {pid!r}",
                                   field=f"{where}.job_id")
            if _text_field(job_id, where, "job_id") not in meta.deadline_jobs.get(pid, ()):
                raise InvalidInput(f"{where}.job_id: {job_id!r} is not a leg of {pid!r}", field=f"{where}.job_id")
    if "diag" in tup:
        diag = tup["diag"]
        if type(diag) is not dict:
            raise _bad(where, "diag", "must be an object")
        if not depth_ok(diag):
            raise _bad(where, "diag", f"nests deeper than {MAX_DEPTH} levels")
        try:
            parts.append('"diag":' + (canonical_body(diag_value(diag)) if diag else "{}"))
        except CanonicalError as exc:
            raise _bad(where, "diag", str(exc)) from None
    if job_id is not None:
        parts.append('"job_id":' + _json_str(_text_field(job_id, where, "job_id")))
    parts.append('"property_id":' + _json_str(pid))
    parts.append('"pta_hash":' + _json_str(pta))
    if rob_text is not None:
        parts.append('"robustness":"' + rob_text + '"')
    parts.append(f'"seq":{seq}')
    parts.append('"t":"' + t_text + '"')
    text = "{" + ",".join(parts) + "}"
    if len(text) > MAX_DIAG_CHARS:
        raise InvalidInput(f"{where} is larger than {MAX_DIAG_CHARS} characters", field=f"{where}.diag")
    try:
        text.encode("utf-8")
    except UnicodeEncodeError:
        raise InvalidInput(f"{where} holds a lone surrogate (not valid Unicode)", field=where) from None
    return PreparedTuple(seq, text)


def prepare_evidence(meta: CertMeta, body: Any) -> list[PreparedTuple]:
    """Validate a whole `{"tuples": [...]}` request; the first problem raises (nothing is stored)."""
    if not isinstance(body, dict):
        raise InvalidInput("body must be an object {\"tuples\": [...]}", field="body")
    extra = set(body) - {"tuples"}
    if extra:
        name = sorted(extra)[0]
        raise InvalidInput(f"{name}: unknown field", field=name)
    tuples = body.get("tuples")
    if not isinstance(tuples, list):
        raise InvalidInput("tuples: field required (a list of 1 to 1000 tuples)", field="tuples")
    if not 1 <= len(tuples) <= MAX_TUPLES:
        raise InvalidInput(f"tuples must hold 1 to {MAX_TUPLES} tuples (got {len(tuples)})", field="tuples")
    return [prepare_tuple(meta, t, f"tuples[{i}]") for i, t in enumerate(tuples)]


def authorize_robot(meta: CertMeta, role: str, robot_id: str | None) -> None:
    """Only the certificate's own robot posts its evidence (SPEC §8)."""
    if role != "robot":
        raise Forbidden("only the certificate's robot may post evidence")
    if robot_id != meta.robot_id:
        raise Forbidden("this certificate belongs to another robot")


_listeners: list[Callable[[], None]] = []


def on_ledger_append(fn: Callable[[], None]) -> Callable[[], None]:
    """Register an in-process wake-up (the worker's), called after each committed append; returns an unregister."""
    _listeners.append(fn)

    def unregister() -> None:
        if fn in _listeners:
            _listeners.remove(fn)
    return unregister


def _appended() -> None:
    for fn in list(_listeners):
        fn()


def post_evidence(engine: Engine, read_engine: Engine, cert_id: str, role: str, robot_id: str | None,
                  body: Any) -> IngestResult:
    """POST /v1/certificates/{id}/evidence: authorize, validate (nothing locked yet), then store and commit."""
    meta = cert_meta_of(read_engine, cert_id)
    authorize_robot(meta, role, robot_id)
    prepared = prepare_evidence(meta, body)
    return ingest(engine, meta, prepared)


def post_evidence_as(app_state: Any, token: str | None, cert_id: str, body: Any) -> IngestResult:
    """`post_evidence` for a bearer token (app.auth.authenticate: unknown or revoked tokens are refused)."""
    from app.auth import authenticate

    with Session(app_state.read_engine) as s:
        principal = authenticate(s, token)
    return post_evidence(app_state.engine, app_state.read_engine, cert_id, principal.role, principal.robot_id, body)


def _store_batch(conn: Connection, meta: CertMeta, prepared: list[PreparedTuple], recorded_at: str) -> IngestResult:
    """Inside the write transaction: drop retries, refuse reused seqs (before writing anything), append, index."""
    existing = repo.existing_evidence(conn, meta.id, [p.robot_seq for p in prepared])
    seen: dict[int, str] = {}
    new: list[PreparedTuple] = []
    duplicates = 0
    for i, p in enumerate(prepared):
        before = seen.get(p.robot_seq, existing.get(p.robot_seq))
        if before is not None:
            if before != p.body_text:
                raise Conflict(f"tuples[{i}].seq {p.robot_seq} is already taken by a tuple with different "
                               "content; nothing stored", field=f"tuples[{i}].seq")
            duplicates += 1
            continue
        seen[p.robot_seq] = p.body_text
        new.append(p)
    entries = repo.append(conn, [(KIND_EVIDENCE, meta.id, p.body_text) for p in new], recorded_at)
    repo.insert_evidence_index(conn, [(meta.id, p.robot_seq, e.seq) for p, e in zip(new, entries)])
    h = LedgerHead(entries[-1].seq, entries[-1].hash) if entries else repo.head(conn)
    return IngestResult(len(new), duplicates, h)


@dataclass(eq=False)
class _Job:
    meta: CertMeta
    prepared: list[PreparedTuple]
    result: IngestResult | None = None
    error: BaseException | None = None
    done: bool = False


class GroupCommitter:
    """Group commit: concurrent batches share one write transaction and one fsync.

    Leader/follower: a request whose batch arrives while a commit is running waits; when that commit ends, the
    first waiter leads the next transaction with every batch queued meanwhile. Each batch is checked (retries,
    reused seqs) before any of its rows are written, so a conflict in one batch refuses that batch only; a
    failed commit fails every batch of the group, and none of them was answered before it.
    """

    MAX_GROUP = 64

    def __init__(self, engine: Engine) -> None:
        self.engine = engine
        self._cond = threading.Condition()
        self._pending: list[_Job] = []
        self._leading = False
        self.commits = 0
        self.batches = 0

    def submit(self, meta: CertMeta, prepared: list[PreparedTuple]) -> IngestResult:
        job = _Job(meta, prepared)
        with self._cond:
            self._pending.append(job)
            while self._leading and not job.done:
                self._cond.wait()
            lead = not job.done
            if lead:
                self._leading = True
                group, self._pending = self._pending[:self.MAX_GROUP], self._pending[self.MAX_GROUP:]
        if lead:
            try:
                self._run(group)
            finally:
                with self._cond:
                    self._leading = False
                    for j in group:
                        j.done = True
                    self._cond.notify_all()
        if job.error is not None:
            raise job.error
        assert job.result is not None
        return job.result

    def _run(self, group: list[_Job]) -> None:
        try:
            with self.engine.connect() as conn:
                with conn.begin():  # BEGIN IMMEDIATE: the head is read under the lock
                    recorded_at = format_recorded_at(utcnow())
                    for job in group:
                        try:
                            job.result = _store_batch(conn, job.meta, job.prepared, recorded_at)
                        except Conflict as exc:
                            job.error = exc
        except BaseException as exc:  # noqa: BLE001 - every batch of the group learns the commit failed
            for job in group:
                job.result = None
                job.error = job.error if isinstance(job.error, Conflict) else _shared_error(exc)
            return
        self.commits += 1
        self.batches += len(group)
        if any(j.result is not None and j.result.accepted for j in group):
            _appended()


def _shared_error(exc: BaseException) -> BaseException:
    """A fresh exception per waiting request (one instance must not be raised in several threads)."""
    from sqlalchemy.exc import OperationalError

    if isinstance(exc, (OperationalError, sqlite3.OperationalError)):
        orig = getattr(exc, "orig", exc)
        return StorageUnavailable(f"storage unavailable: {orig}")
    return InternalError(f"evidence commit failed: {type(exc).__name__}", error_id=uuid.uuid4().hex)


_COMMITTERS: "weakref.WeakKeyDictionary[Engine, GroupCommitter]" = weakref.WeakKeyDictionary()
_COMMITTERS_LOCK = threading.Lock()


def committer(engine: Engine) -> GroupCommitter:
    with _COMMITTERS_LOCK:
        c = _COMMITTERS.get(engine)
        if c is None:
            c = _COMMITTERS[engine] = GroupCommitter(engine)
        return c


def ingest(engine: Engine, meta: CertMeta, prepared: list[PreparedTuple]) -> IngestResult:
    """Store a validated batch durably (group commit); retries are counted, not stored.

    A seq already stored (or repeated in the batch) with different content is a conflict: 409, nothing stored.
    """
    return committer(engine).submit(meta, prepared)


def evidence_lines(engine: Engine, cert_id: str, page: int = 2000) -> Iterator[bytes]:
    """The certificate's evidence as JSON lines in ledger order: each tuple as posted + ledger_seq, received_at."""
    after = 0
    with engine.connect() as conn:
        while True:
            rows = repo.evidence_page(conn, cert_id, after, page)
            conn.rollback()  # release the read snapshot between pages
            for seq, body_text, recorded_at in rows:
                yield (evidence_line(body_text, seq, recorded_at) + "\n").encode("utf-8")
            if len(rows) < page:
                return
            after = rows[-1][0]


def evidence_line(body_text: str, ledger_seq: int, recorded_at: str) -> str:
    """A stored evidence body back in its posted form: `t` and `robustness` as exact JSON numbers."""
    d = json.loads(body_text)
    d["t"] = Decimal(d["t"])
    if "robustness" in d:
        d["robustness"] = Decimal(d["robustness"])
    d["ledger_seq"] = ledger_seq
    d["received_at"] = recorded_at
    return jsonio.dumps(d)


# ---------------------------------------------------------------------------------------------------- status


def _since_for(stored_since: str, status: str, expires_at: datetime) -> str:
    return format_recorded_at(expires_at) if status == rules.EXPIRED else stored_since


def read_status(conn: Connection, cert_id: str, now: datetime | None = None) -> StatusView:
    """The certificate's status as of now (expiry computed here, SPEC §7), or NotFound."""
    now = now or utcnow()
    r = repo.status_for_query(conn, cert_id)
    if r is None:  # issued before the ledger existed (or NotFound): valid since issuance until evidence says more
        meta = cert_meta(conn, cert_id)
        r = (rules.VALID, None, None, format_recorded_at(meta.issued_at), meta.expires_at,
             repo.worker_cursor(conn)[0])
    status, reason, pid, since, expires_at, cursor = r
    exp = _parse_db_time(expires_at)
    st, rs, p = rules.effective_status(status, reason, pid, exp, now)
    return StatusView(cert_id, st, rs, p, _since_for(since, st, exp), int(cursor))


def current_status(conn: Connection, cert_id: str, expires_at: datetime, now: datetime | None = None) -> str:
    """Just the status word, for certificate listings (expired applied)."""
    now = utc(now) if now is not None else utcnow()
    r = repo.status_for_query(conn, cert_id)
    if r is None:
        return rules.EXPIRED if now >= utc(expires_at) else rules.VALID
    return rules.effective_status(r[0], r[1], r[2], utc(expires_at), now)[0]


class StatusReader:
    """One long-lived read connection for status queries: no session, no pool checkout, no thread hop.

    Status reads are single indexed SELECTs in WAL mode (readers never wait for writers), cheap enough to run
    on the event loop; this is what lets the status endpoint serve thousands of requests a second.
    """

    def __init__(self, read_engine: Engine) -> None:
        self.engine = read_engine
        self._lock = threading.Lock()
        self._raw: Any = None

    def view(self, cert_id: str, now: datetime | None = None) -> StatusView:
        with self._lock:
            if self._raw is None:
                self._raw = self.engine.raw_connection()
            cur = self._raw.cursor()
            try:
                cur.execute(repo.STATUS_QUERY, (cert_id,))
                rows = cur.fetchall()
            finally:
                cur.close()
        if not rows:
            with self.engine.connect() as conn:
                return read_status(conn, cert_id, now)  # NotFound, or the slow path's answer
        status, reason, pid, since, expires_at, cursor = rows[0]
        exp = _parse_db_time(expires_at)
        st, rs, p = rules.effective_status(status, reason, pid, exp, now or utcnow())
        return StatusView(cert_id, st, rs, p, _since_for(since, st, exp), int(cursor))

    def stop(self) -> None:
        with self._lock:
            if self._raw is not None:
                self._raw.close()
                self._raw = None


_STATUS_DOCS = _LRU(20000)


def status_document(view: StatusView, keystore: SigningKeySource, ttl_s: int,
                    now: datetime | None = None) -> dict[str, Any]:
    """The signed OCSP-style status (SPEC §7): the fields plus `jws` over exactly those fields.

    A signed answer for the same view is reused for up to STATUS_CACHE_S seconds (OCSP responders pre-produce
    the same way); `produced_at`/`next_update` always describe the signed copy.
    """
    mono = time.monotonic()
    cached = _STATUS_DOCS.get((id(keystore), view))
    if cached is not None and mono - cached[0] < STATUS_CACHE_S:
        doc: dict[str, Any] = cached[1]
        return doc
    now = now or utcnow()
    fields: dict[str, Any] = {
        "certificate_id": view.certificate_id, "status": view.status, "reason": view.reason,
        "property_id": view.property_id, "since": view.since, "evaluated_through": view.evaluated_through,
        "produced_at": format_recorded_at(now), "next_update": format_recorded_at(now + timedelta(seconds=ttl_s)),
    }
    doc = {**fields, "jws": jws.sign(fields, typ=jws.TYP_STATUS, keystore=keystore)}
    _STATUS_DOCS.put((id(keystore), view), (mono, doc))
    return doc


def status_answer(app_state: Any, cert_id: str) -> dict[str, Any]:
    """GET .../status for an app: its StatusReader (created on first use), key store and status TTL."""
    reader = getattr(app_state, "status_reader", None)
    if reader is None:
        reader = app_state.status_reader = StatusReader(app_state.read_engine)
    return status_document(reader.view(cert_id), app_state.keystore, app_state.settings.status_ttl_s)


def revocation_document(conn: Connection, since: int, limit: int, keystore: SigningKeySource, ttl_s: int,
                        now: datetime | None = None) -> dict[str, Any]:
    """Signed list of revocations after ledger seq `since`, oldest first; `next_since` continues it."""
    now = now or utcnow()
    revs = repo.revocations(conn, since, limit)
    fields: dict[str, Any] = {
        "revocations": [{"certificate_id": r.certificate_id, "reason": r.reason, "revoked_at": r.revoked_at,
                         "ledger_seq": r.ledger_seq} for r in revs],
        "next_since": revs[-1].ledger_seq if revs else since,
        "produced_at": format_recorded_at(now), "next_update": format_recorded_at(now + timedelta(seconds=ttl_s)),
    }
    return {**fields, "jws": jws.sign(fields, typ=jws.TYP_REVOCATIONS, keystore=keystore)}


def head_document(conn: Connection, keystore: SigningKeySource, now: datetime | None = None) -> dict[str, Any]:
    """The signed ledger head `{"seq", "hash", "produced_at"}`."""
    h = repo.head(conn)
    fields: dict[str, Any] = {"seq": h.seq, "hash": h.hash, "produced_at": format_recorded_at(now or utcnow())}
    return {**fields, "jws": jws.sign(fields, typ=jws.TYP_LEDGER_HEAD, keystore=keystore)}


def verify_ledger(conn: Connection) -> VerifyResult:
    return repo.verify(conn)


# ---------------------------------------------------------------------------------------------------- transitions


def transition_kind(tr: Transition) -> str:
    return KIND_REVOCATION if tr.status == rules.REVOKED else KIND_STATUS


def apply_transitions(conn: Connection, old: StoredStatus, policy: CertificatePolicy, state: rules.CertState,
                      transitions: list[Transition], recorded_at: str) -> tuple[StoredStatus, str | None]:
    """Append the transitions' ledger entries and return the row to store (caller holds the lock)."""
    entries = repo.append(conn, [(transition_kind(tr), old.certificate_id, canonical_body(ledger_value(tr.body())))
                                 for tr in transitions], recorded_at)
    row = replace(old, state_json=state_text(state), version=old.version + 1)
    status = old.status
    for tr, e in zip(transitions, entries):
        if tr.status != status:
            row = replace(row, since=e.recorded_at, since_seq=e.seq)
            status = tr.status
        row = replace(row, status=tr.status, reason=tr.reason, property_id=tr.property_id)
        if tr.status == rules.REVOKED and row.revoked_seq is None:
            row = replace(row, revoked_at=e.recorded_at, revoked_seq=e.seq)
    return row, _stale_at(policy, state)


def revoke_certificate(session: Session, cert_id: str, *, reason: str = rules.MANUAL_REASON,
                       cause: Mapping[str, Any] | None = None, detail: Mapping[str, Any] | None = None,
                       commit: bool = True) -> bool:
    """Revoke (manual, or superseded by recertify): a ledger entry and the new status, in this transaction.

    Returns False when the certificate was already revoked (it keeps its first reason; nothing is written).
    """
    conn = session.connection()
    stored = repo.load_status(conn, cert_id)
    if stored is None:
        cert_meta(conn, cert_id)
        raise NotFound(f"certificate {cert_id} has no status", field="id")
    meta = cert_meta(conn, cert_id)
    state = rules.state_from_json(json.loads(stored.state_json))
    new_state, tr = rules.revoke(state, reason, cause or {"kind": "manual"}, detail)
    if tr is None:
        if commit:
            session.commit()
        return False
    row, stale_at = apply_transitions(conn, stored, meta.policy, new_state, [tr], format_recorded_at(utcnow()))
    if not repo.update_statuses(conn, [(row, stored.version, stale_at)]):
        raise Conflict("the certificate's status changed concurrently; retry", field="id")
    if commit:
        session.commit()
        _appended()
    return True


# ---------------------------------------------------------------------------------------------------- recertify


def recertify_request(old_payload: Mapping[str, Any], overrides: Mapping[str, Any]) -> dict[str, Any]:
    """An admission request for a new certificate: the old certificate's mission with `overrides` applied.

    Timing properties go back to their requested form (a `deadlines` property's min_slack is recomputed by the
    gate, and one that covered every leg covers every leg of the new job set); a property's `alpha`/`gamma`/`min_trials` are kept only where they differ from the old policy's.
    The old PTA is not stored (only its hash): pass `pta` again if the mission used its own.
    """
    policy = dict(old_payload.get("policy") or {})
    props = old_payload.get("properties") or {}
    all_jobs = [j["id"] for j in props["schedulability"]["jobs"]]
    timing = []
    for p in props.get("timing") or []:
        q = {k: v for k, v in p.items() if k not in ("min_slack", "alpha")}
        if q.get("jobs") == all_jobs:
            del q["jobs"]  # it covered every leg (the default): keep covering every leg of the new job set
        if p.get("kind") == "stl":
            q["min_slack"] = p.get("min_slack")
        if "alpha" in p and p["alpha"] != policy.get("alpha"):
            q["alpha"] = p["alpha"]
        timing.append(q)
    probabilistic = []
    for p in props.get("probabilistic") or []:
        q = {"id": p["id"], "bound": p["bound"]}
        if p.get("gamma") is not None and p.get("gamma") != policy.get("gamma"):
            q["gamma"] = p["gamma"]
        if p.get("min_trials") is not None and p.get("min_trials") != policy.get("min_trials"):
            q["min_trials"] = p["min_trials"]
        probabilistic.append(q)
    bindings = old_payload.get("bindings") or {}
    validity = int(old_payload["exp"]) - int(old_payload["iat"])
    req: dict[str, Any] = {
        "mission_id": old_payload.get("mission_id"), "robot_id": old_payload["sub"],
        "jobs": [{"id": j["id"], "release": j["release"], "wcet": j["wcet"], "deadline": j["deadline"]}
                 for j in old_payload["properties"]["schedulability"]["jobs"]],
        "properties": {"timing": timing, "probabilistic": probabilistic},
        "bindings": {"config_sha256": bindings.get("config_sha256"), "event_map": bindings.get("event_map") or {}},
        "wcet_method": (old_payload.get("provenance") or {}).get("wcet_method", "measured"),
        "policy": {k: v for k, v in policy.items() if v is not None},
        "validity_s": max(1, validity),
    }
    for k, v in overrides.items():
        if v is None:
            continue
        if k in ("policy", "bindings") and isinstance(v, Mapping):
            # merged field by field over the old certificate's, as an admission merges over the defaults
            req[k] = {**req[k], **{kk: vv for kk, vv in v.items() if vv is not None}}
        else:
            req[k] = v
    return req


def recertify(read_session: Session, session: Session, keystore: Any, cert_id: str, overrides: Mapping[str, Any], *,
              max_jobs: int, opts: Any, ca_name: str) -> Any:
    """POST .../recertify: run the gate on the old mission (with overrides); if admitted, issue a certificate that
    `supersedes` the old one, mark the old one `superseded_by` and revoke it (reason `superseded`) unless it is
    revoked already. Answers like an admission (`app.admission.Answer`). A certificate that was already
    superseded is a conflict: recertify its successor instead.
    """
    from pydantic import ValidationError

    from app import admission
    from app.api.schemas import AdmissionRequest
    from app.gate.service import Rejected
    from app.models import Certificate

    old = admission.get_certificate(read_session, cert_id)
    if old.superseded_by is not None:
        raise Conflict(f"certificate {cert_id} is already superseded by {old.superseded_by}; recertify that one",
                       field="id")
    try:
        req = AdmissionRequest.model_validate(recertify_request(jsonio.loads(old.payload_json), overrides))
    except ValidationError as exc:
        err = exc.errors()[0]
        where = ".".join(str(p) for p in err.get("loc", ())) or "body"
        raise InvalidInput(f"{where}: {err.get('msg', 'invalid value')}", field=where) from None
    decision, policy, properties = admission.evaluate(req, max_jobs=max_jobs, opts=opts)
    if isinstance(decision, Rejected):
        return admission.Answer(200, admission.rejection_json(decision))
    # Build and sign before taking the write lock (large certificates take seconds); `issue` only stages the row.
    row, payload = admission.issue(session, keystore, req, decision, policy, properties, ca_name=ca_name,
                                   supersedes=cert_id)
    try:
        session.connection()  # take the write lock before re-reading the old certificate
        current = session.get(Certificate, cert_id)
        if current is None:
            raise NotFound(f"no certificate {cert_id}", field="id")
        if current.superseded_by is not None:
            raise Conflict(f"certificate {cert_id} is already superseded by {current.superseded_by}", field="id")
        record_admission(session, row, payload)
        current.superseded_by = row.id
        session.add(current)
        revoke_certificate(session, cert_id, reason=rules.SUPERSEDED_REASON, cause={"kind": "recertify"},
                           detail={"superseded_by": row.id}, commit=False)
        session.commit()
    except BaseException:
        session.rollback()
        raise
    _appended()
    return admission.admitted_answer(row)


def manual_revoke(read_session: Session, session: Session, cert_id: str, comment: str | None,
                  keystore: SigningKeySource, ttl_s: int) -> dict[str, Any]:
    """POST .../revoke: revoke with reason `manual` (no-op if already revoked); answer the signed status."""
    revoke_certificate(session, cert_id, reason=rules.MANUAL_REASON, cause={"kind": "manual"},
                       detail={"comment": comment} if comment else None)
    read_session.rollback()  # end the snapshot the request's authentication opened: read after our commit
    return status_document(read_status(read_session.connection(), cert_id), keystore, ttl_s)


def entry_lines(engine: Engine, from_seq: int, limit: int, page: int = 5000) -> Iterator[bytes]:
    """Ledger entries as JSON lines (the hashed fields plus `hash`), read in pages."""
    nxt, left = from_seq, limit
    with engine.connect() as conn:
        while left > 0:
            rows = repo.read_range(conn, nxt, min(page, left))
            conn.rollback()
            for e in rows:
                yield (e.to_json_line() + "\n").encode("utf-8")
            if len(rows) < min(page, left):
                return
            left -= len(rows)
            nxt = rows[-1].seq + 1
