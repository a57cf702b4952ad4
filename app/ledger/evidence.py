"""Evidence (SPEC §6): validate posted tuples into their ledger bodies, and read them back as posted.

Validation needs only the certificate's immutable facts (app/ledger/facts.py), so it runs before any lock.
"""

from __future__ import annotations

import json
from collections.abc import Iterator, Mapping
from dataclasses import dataclass
from decimal import Decimal
from typing import Any

from sqlalchemy.engine import Engine

from app import jsonio
from app.errors import Conflict, Forbidden, InvalidInput
from app.jsonio import MAX_DEPTH, depth_ok
from app.ledger import repository as repo
from app.ledger.facts import CertMeta
from app.ledger.hashing import CanonicalError, canonical_body, diag_value
from app.numbers import NumberError, json_number_text

MAX_TUPLES = 1000
MAX_DIAG_CHARS = 65536
# A transparency-log entry bundle prefixes each entry with a uint16 length (C2SP tlog-tiles), so a whole entry
# (this body plus at most ~300 bytes of seq, kind, certificate id and time around it) must stay under 64 KiB.
MAX_BODY_BYTES = 65535 - 512
MAX_SEQ = 2**53 - 1
TUPLE_FIELDS = frozenset({"seq", "t", "property_id", "robustness", "counters", "pta_hash", "config_sha256", "diag",
                          "job_id", "certificate_id"})


@dataclass(frozen=True, slots=True)
class PreparedTuple:
    """A validated tuple: the robot's seq and the RFC 8785 text of its ledger body."""

    robot_seq: int
    body_text: str


_json_str = json.encoder.encode_basestring  # RFC 8785's string escaping (ensure_ascii=False), C-accelerated


def _bad(where: str, name: str, msg: str) -> InvalidInput:
    return InvalidInput(f"{where}.{name} {msg}", field=f"{where}.{name}")


def _exact(v: Any, where: str, name: str) -> tuple[Decimal | int, str]:
    """A JSON number within SPEC §1's limits (app/numbers.py, as for requests), and its canonical text."""
    try:
        return json_number_text(v)
    except NumberError as exc:
        raise _bad(where, name, str(exc)) from None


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
    # Binding to the certificate: the PTA hash alone is shared by a recertified successor with the same job
    # set, so a batch captured for the predecessor would be accepted by it. A tuple may name its certificate
    # (409 when it names another); tuples for a successor must.
    cid = tup.get("certificate_id")
    if cid is not None:
        if type(cid) is not str:
            raise _bad(where, "certificate_id", "must be a string")
        if cid != meta.id:
            raise Conflict(f"{where}.certificate_id {cid[:80]!r} is not this certificate; nothing stored",
                           field=f"{where}.certificate_id")
        parts.append('"certificate_id":' + _json_str(cid))
    elif meta.supersedes is not None:
        raise InvalidInput(f"{where}.certificate_id: field required for a certificate that supersedes another "
                           f"({meta.supersedes}): it binds the tuple to this certificate", field=f"{where}.certificate_id")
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
        size = len(text.encode("utf-8"))
    except UnicodeEncodeError:
        raise InvalidInput(f"{where} holds a lone surrogate (not valid Unicode)", field=where) from None
    if size > MAX_BODY_BYTES:
        raise InvalidInput(f"{where} is {size} bytes as stored, more than {MAX_BODY_BYTES} (a log entry is at most "
                           "64 KiB)", field=f"{where}.diag")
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


_ACTOR_PREFIX = '{"actor":'
_actor_decoder = json.JSONDecoder()
assert min(TUPLE_FIELDS) > "actor", "with_actor puts the actor first: it must sort before every tuple field"


def with_actor(body_text: str, actor: Mapping[str, Any] | None) -> str:
    """The stored body: the tuple's RFC 8785 text with `actor` added. "actor" sorts before every tuple field,
    so it goes first and the text stays canonical without re-encoding the tuple (the hot path)."""
    return _ACTOR_PREFIX + ("null" if actor is None else canonical_body(dict(actor))) + "," + body_text[1:]


def without_actor(stored_text: str) -> str:
    """The tuple's own text from a stored body (what a retry is compared with)."""
    if not stored_text.startswith(_ACTOR_PREFIX):
        return stored_text  # stored before entries carried an actor
    _, end = _actor_decoder.raw_decode(stored_text, len(_ACTOR_PREFIX))
    return "{" + stored_text[end + 1:]


def evidence_line(body_text: str, ledger_seq: int, recorded_at: str) -> str:
    """A stored evidence body back in its posted form (`t` and `robustness` as exact JSON numbers; the poster
    is in the ledger entry, not in the tuple)."""
    d = json.loads(body_text)
    d.pop("actor", None)
    d["t"] = Decimal(d["t"])
    if "robustness" in d:
        d["robustness"] = Decimal(d["robustness"])
    d["ledger_seq"] = ledger_seq
    d["received_at"] = recorded_at
    return jsonio.dumps(d)
