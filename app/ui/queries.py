"""What the dashboard reads and does, over the domain's own services (no SQL in the routes).

Reads go through the ledger/admission services where one exists; the few queries the dashboard needs and the
API has no use for (a page of certificates with their status and a total, a certificate's own non-evidence
ledger entries, a batch of statuses for live updates) live here, as plain SQL on a read connection, in the
style of app/ledger/repository.py.
"""

from __future__ import annotations

import importlib
import json
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass, field
from datetime import datetime, timezone
from decimal import Decimal
from typing import Any

from pydantic import ValidationError
from sqlalchemy.engine import Connection
from sqlmodel import Session

from app import jsonio
from app.certificates import repository as certificates
from app.certificates.payload import rejection_json
from app.certificates.schemas import AdmissionRequest
from app.certificates.service import AdmissionOutcome, Lifecycle, evaluate
from app.db import json_field, run, run_named
from app.errors import InvalidInput, NotFound
from app.gate import repair
from app.gate.model import Job, JobSet
from app.gate.service import Admitted, GateOptions, Rejected
from app.ledger import repository as repo
from app.ledger.documents import verify_ledger
from app.ledger.hashing import format_recorded_at
from app.ledger.models import StatusView
from app.ledger.status import read_status
from app.policy import rules
from app.ui import charts
from app.ui.notes import CheckpointView, NoteFormatError, parse_checkpoint

STATUSES = ("valid", "degraded", "revoked", "expired")
EVIDENCE_POINTS_MAX = 2000     # per property and chart; more are bucketed (lowest and highest per bucket)
WILSON_STEPS_MAX = 400         # Wilson intervals computed per chart (a 50-digit sqrt each)
CRITICAL_WINDOWS_MAX_JOBS = 5000  # row minima for every release are drawn up to this many jobs
DEMAND_DOTS_MAX = 2000         # dots on the demand chart
STAIRCASE_STEPS_MAX = 2000     # steps of the tightest row's staircase


def _db_time(now: datetime) -> str:
    """`now` as SQLAlchemy stores DateTime columns in SQLite (naive UTC text), for comparisons in SQL."""
    return now.astimezone(timezone.utc).replace(tzinfo=None).strftime("%Y-%m-%d %H:%M:%S.%f")


def _utcnow() -> datetime:
    return datetime.now(timezone.utc)


# ------------------------------------------------------------------------------------------------ listing


@dataclass(frozen=True)
class CertRow:
    """One row of the certificates table."""

    id: str
    robot_id: str
    mission_id: str | None
    status: str
    reason: str | None
    property_id: str | None
    since: str | None
    issued_at: str
    min_slack: str | None
    cert_quality: str


@dataclass(frozen=True)
class CertPage:
    rows: list[CertRow]
    total: int
    page: int
    per_page: int

    @property
    def pages(self) -> int:
        return max(1, -(-self.total // self.per_page))


_EFFECTIVE = ("CASE WHEN COALESCE(s.status, 'valid') != 'revoked' AND c.expires_at <= :now THEN 'expired' "
              "ELSE COALESCE(s.status, 'valid') END")


def certificate_page(conn: Connection, *, robot_id: str | None, mission_id: str | None, status: str | None,
                     page: int, per_page: int, now: datetime | None = None) -> CertPage:
    """A page of certificates, newest first, with their status as a query reports it (expiry applied)."""
    now = now or _utcnow()
    where, params = ["1 = 1"], {"now": _db_time(now)}
    if robot_id:
        where.append("c.robot_id = :robot_id")
        params["robot_id"] = robot_id
    if mission_id:
        where.append("c.mission_id = :mission_id")
        params["mission_id"] = mission_id
    if status:
        if status not in STATUSES:
            raise InvalidInput(f"status must be one of {', '.join(STATUSES)}", field="status")
        where.append(f"{_EFFECTIVE} = :status")
        params["status"] = status
    cond = " AND ".join(where)
    base = f"FROM certificates c LEFT JOIN certificate_status s ON s.certificate_id = c.id WHERE {cond}"
    total = int(run_named(conn, f"SELECT COUNT(*) {base}", params).scalar_one())
    sql = (f"SELECT c.id, c.robot_id, c.mission_id, COALESCE(s.status, 'valid'), s.reason, s.property_id, s.since, "
           f"c.issued_at, c.expires_at, "
           f"{json_field(conn.dialect, 'c.payload_json', 'properties', 'schedulability', 'min_slack')}, "
           f"c.cert_quality {base} ORDER BY c.issued_at DESC, c.id DESC LIMIT :limit OFFSET :offset")
    params2 = {**params, "limit": per_page, "offset": (page - 1) * per_page}
    rows = []
    for r in run_named(conn, sql, params2).fetchall():
        exp = _parse_db(r[8])
        st, reason, pid = rules.effective_status(r[3], r[4], r[5], exp, now)
        since = format_recorded_at(exp) if st == rules.EXPIRED else r[6]
        rows.append(CertRow(r[0], r[1], r[2], st, reason, pid, since, _parse_db(r[7]).strftime("%Y-%m-%d %H:%M:%S"),
                            None if r[9] is None else str(r[9]), r[10]))
    return CertPage(rows, total, page, per_page)


def _parse_db(v: Any) -> datetime:
    if isinstance(v, datetime):
        return v.replace(tzinfo=timezone.utc) if v.tzinfo is None else v
    d = datetime.fromisoformat(str(v))
    return d.replace(tzinfo=timezone.utc) if d.tzinfo is None else d


def statuses(conn: Connection, cert_ids: Sequence[str], now: datetime | None = None) -> dict[str, dict[str, Any]]:
    """The current status of each given certificate (live updates of the table and the certificate page)."""
    now = now or _utcnow()
    out: dict[str, dict[str, Any]] = {}
    ids = list(dict.fromkeys(cert_ids))[:500]
    if not ids:
        return out
    marks = ",".join("?" * len(ids))
    for r in run(conn,
            "SELECT c.id, COALESCE(s.status, 'valid'), s.reason, s.property_id, s.since, c.expires_at "
            f"FROM certificates c LEFT JOIN certificate_status s ON s.certificate_id = c.id WHERE c.id IN ({marks})",
            tuple(ids)).fetchall():
        exp = _parse_db(r[5])
        st, reason, pid = rules.effective_status(r[1], r[2], r[3], exp, now)
        since = format_recorded_at(exp) if st == rules.EXPIRED else r[4]
        out[r[0]] = {"status": st, "reason": reason, "property_id": pid, "since": since}
    return out


# ------------------------------------------------------------------------------------------------ one certificate


@dataclass(frozen=True)
class HistoryEntry:
    """A ledger entry of the certificate other than evidence: its admission and every status change."""

    seq: int
    kind: str
    recorded_at: str
    hash: str
    status: str | None
    previous: str | None
    reason: str | None
    property_id: str | None
    cause: Mapping[str, Any] | None
    body: Mapping[str, Any]


@dataclass(frozen=True)
class TimingSeries:
    id: str
    kind: str
    threshold: Decimal
    min_slack: Decimal
    alpha: Decimal
    points: list[charts.Point]
    total: int
    fails: int


@dataclass(frozen=True)
class ProbSeries:
    id: str
    bound: Decimal
    gamma: Decimal
    steps: list[charts.WilsonStep]
    failures: int
    trials: int


@dataclass(frozen=True)
class CertificateView:
    """Everything the certificate page shows."""

    id: str
    robot_id: str
    mission_id: str | None
    payload: Mapping[str, Any]
    status: StatusView
    history: list[HistoryEntry]
    jobs: list[charts.GanttJob]
    pieces: list[charts.GanttPiece]
    tightest: charts.DemandWindow | None
    windows: list[charts.DemandWindow]
    timing: list[TimingSeries]
    probabilistic: list[ProbSeries]
    smt_head: str
    smt_lines: int
    superseded_by: str | None
    supersedes: str | None
    evidence_count: int = 0
    extras: dict[str, Any] = field(default_factory=dict)


def _dec(v: Any) -> Decimal:
    return v if isinstance(v, Decimal) else Decimal(str(v))


def gantt_inputs(sched: Mapping[str, Any]) -> tuple[list[charts.GanttJob], list[charts.GanttPiece]]:
    """The certificate's schedulability property as chart inputs (exact decimals from the signed payload)."""
    jobs = [charts.GanttJob(str(j["id"]), _dec(j["release"]), _dec(j["wcet"]), _dec(j["deadline"]),
                            _dec(j["finish"]) if "finish" in j else None) for j in sched.get("jobs") or []]
    pieces = [charts.GanttPiece(str(p["job"]), _dec(p["start"]), _dec(p["end"])) for p in sched.get("schedule") or []]
    return jobs, pieces


def tightest_window(windows: Sequence[charts.DemandWindow]) -> charts.DemandWindow | None:
    """The critical window of least slack (earliest t1 on ties): where the mission is tightest."""
    return min(windows, key=lambda w: (w.slack, w.t1, w.t2)) if windows else None


def witness_tightest(jobs: Sequence[charts.GanttJob], margins: Sequence[Decimal]) -> charts.DemandWindow | None:
    """The tightest window from the certificate's own wcet margins, in O(n log n) at any size.

    A window of least slack starts at the earliest release it holds, and that job's margin is min_slack
    (app/gate/pdc.py argues the same); so t1 is the least release among jobs whose margin is the least, and
    t2 the leftmost least-slack end of that row.
    """
    if not jobs or len(margins) != len(jobs):
        return None
    low = min(margins)
    t1 = min(j.release for j, m in zip(jobs, margins) if m == low)
    return charts.least_slack(charts.demand_curve(jobs, t1))


def demand_windows(jobs: Sequence[charts.GanttJob]) -> list[charts.DemandWindow]:
    """The row minima drawn on the demand chart: every row up to CRITICAL_WINDOWS_MAX_JOBS jobs, at most
    DEMAND_DOTS_MAX dots (those of least slack, the ones a reader looks for); none for larger missions."""
    if len(jobs) > CRITICAL_WINDOWS_MAX_JOBS:
        return []
    rows = charts.critical_windows(jobs)
    if len(rows) > DEMAND_DOTS_MAX:
        keep = set(map(id, sorted(rows, key=lambda w: (w.slack, w.t1))[:DEMAND_DOTS_MAX]))
        rows = [w for w in rows if id(w) in keep]
    return rows


# Served by the partial index of migration 0006 (the WHERE must keep `kind != 'evidence'` to use it).
HISTORY_QUERY = ("SELECT seq, kind, body, recorded_at, hash FROM ledger_entries "
                 "WHERE certificate_id = ? AND kind != 'evidence' ORDER BY seq")


def history(conn: Connection, cert_id: str) -> list[HistoryEntry]:
    """The certificate's admission, status and revocation entries in ledger order."""
    out = []
    for seq, kind, body, recorded_at, h in run(conn, HISTORY_QUERY, (cert_id,)).fetchall():
        b = json.loads(body)
        out.append(HistoryEntry(int(seq), kind, recorded_at, h, b.get("status", "valid" if kind == "admission"
                                                                       else None),
                                b.get("previous"), b.get("reason"), b.get("property_id"), b.get("cause"), b))
    return out


def _evidence_series(conn: Connection, cert_id: str, payload: Mapping[str, Any],
                     policy: rules.CertificatePolicy) -> tuple[list[TimingSeries], list[ProbSeries], int]:
    props = payload.get("properties") or {}
    raw_timing: dict[str, list[charts.Point]] = {p["id"]: [] for p in props.get("timing") or []}
    counts: dict[str, list[tuple[Decimal, int, int]]] = {p["id"]: [] for p in props.get("probabilistic") or []}
    acc: dict[str, tuple[int, int]] = {k: (0, 0) for k in counts}
    after, n = 0, 0
    while True:
        rows = repo.evidence_page(conn, cert_id, after, 5000)
        for _seq, body_text, _at in rows:
            b = json.loads(body_text)
            pid = b.get("property_id")
            n += 1
            if pid in raw_timing and "robustness" in b:
                raw_timing[pid].append(charts.Point(Decimal(b["t"]), Decimal(b["robustness"])))
            elif pid in counts and "counters" in b:
                f, t = acc[pid]
                f, t = f + int(b["counters"]["failures"]), t + int(b["counters"]["trials"])
                acc[pid] = (f, t)
                counts[pid].append((Decimal(b["t"]), f, t))
        if len(rows) < 5000:
            break
        after = rows[-1][0]
    timing = []
    for p in props.get("timing") or []:
        rule = policy.rule(p["id"])
        assert isinstance(rule, rules.TimingRule)
        pts = raw_timing[p["id"]]
        fails = sum(1 for x in pts if x.value < rule.threshold)
        timing.append(TimingSeries(p["id"], p.get("kind", "deadlines"), rule.threshold, rule.min_slack, rule.alpha,
                                   charts.downsample(pts, EVIDENCE_POINTS_MAX // 2), len(pts), fails))
    prob = []
    for p in props.get("probabilistic") or []:
        rule = policy.rule(p["id"])
        assert isinstance(rule, rules.ProbabilisticRule)
        seq = counts[p["id"]]
        stride = max(1, -(-len(seq) // WILSON_STEPS_MAX))
        chosen = seq[::stride] + ([seq[-1]] if seq and (len(seq) - 1) % stride else [])
        steps = []
        for at, fails_so_far, trials_so_far in chosen:
            lo, hi = rules.wilson_interval(fails_so_far, trials_so_far, rule.gamma)
            steps.append(charts.WilsonStep(at, fails_so_far, trials_so_far, lo, hi))
        total_f, total_n = acc[p["id"]]
        prob.append(ProbSeries(p["id"], rule.bound, rule.gamma, steps, total_f, total_n))
    return timing, prob, n


def certificate_view(session: Session, cert_id: str, now: datetime | None = None) -> CertificateView:
    """The certificate page's data: payload, status, history, chart inputs, evidence series, SMT head."""
    row = certificates.get(session, cert_id)
    # The CA's own signed payload: exact decimals, no need for the request parser's hostile-input checks.
    payload = json.loads(row.payload_json, parse_float=Decimal)
    conn = session.connection()
    status = read_status(conn, cert_id, now or _utcnow())
    sched = (payload.get("properties") or {}).get("schedulability") or {}
    jobs, pieces = gantt_inputs(sched)
    windows = demand_windows(jobs)
    tightest = witness_tightest(jobs, [_dec(j["wcet_margin"]) for j in sched.get("jobs") or [] if "wcet_margin" in j])
    policy = rules.CertificatePolicy.from_payload(payload)
    timing, prob, n = _evidence_series(conn, cert_id, payload, policy)
    smt_lines = row.smt_script.count("\n") + 1
    head = "\n".join(row.smt_script.split("\n", 200)[:200])
    return CertificateView(row.id, row.robot_id, row.mission_id, payload, status, history(conn, cert_id), jobs,
                           pieces, tightest, windows, timing, prob, head, smt_lines,
                           row.superseded_by, row.supersedes, n)


def smt_script(session: Session, cert_id: str) -> str:
    """The certificate's SMT-LIB2 instance, as `GET /v1/certificates/{id}/smt` serves it."""
    script: str = certificates.get(session, cert_id).smt_script
    return script


@dataclass(frozen=True)
class EntryView:
    seq: int
    kind: str
    certificate_id: str | None
    recorded_at: str
    hash: str
    prev_hash: str
    body_json: str


def ledger_entry(conn: Connection, seq: int) -> EntryView:
    """One ledger entry with its hashes (the certificate page links its history here)."""
    rows = run(conn, "SELECT seq, kind, certificate_id, body, recorded_at, hash, prev_hash "
                                "FROM ledger_entries WHERE seq = ?", (seq,)).fetchall()
    if not rows:
        raise NotFound(f"no ledger entry {seq}", field="seq")
    r = rows[0]
    pretty = json.dumps(json.loads(r[3]), indent=2, sort_keys=True, ensure_ascii=False)
    return EntryView(int(r[0]), r[1], r[2], r[4], r[5], r[6], pretty)


@dataclass(frozen=True)
class LedgerSummary:
    head_seq: int
    head_hash: str
    entries: int
    ok: bool
    first_bad_seq: int | None


def ledger_summary(conn: Connection) -> LedgerSummary:
    """The ledger head and a full chain re-check (the log page's verify result)."""
    h = repo.head(conn)
    v = verify_ledger(conn).to_dict()
    return LedgerSummary(h.seq, h.hash, int(v["entries"]), bool(v["ok"]), v["first_bad_seq"])


@dataclass(frozen=True)
class TransparencyView:
    """The transparency log as the log page shows it (SPEC §13): checkpoint, signatures, witnesses."""

    checkpoint: CheckpointView | None
    note: str | None
    created_at: str | None
    age_s: float | None
    tree_size: int | None
    problem: str | None
    witnesses: list[dict[str, Any]]
    verifier_key: str | None


def _latest_checkpoint(conn: Connection) -> Any:
    return importlib.import_module("app.transparency.checkpoints").latest(conn)


def transparency_view(conn: Connection, tlog: Any, now: datetime,
                      latest: Callable[[Connection], Any] = _latest_checkpoint) -> TransparencyView | None:
    """The log's latest checkpoint and witness states, or None on a server without a transparency log.

    The log (app/transparency, SPEC §13) is looked up at run time: the dashboard serves servers with and
    without it, and only reads what the log itself reports (its `latest` checkpoint, its readiness checks).
    """
    if tlog is None:
        return None
    cp = latest(conn)
    check = tlog.checkpoint_check().detail if hasattr(tlog, "checkpoint_check") else {}
    witness = tlog.witness_check().detail if hasattr(tlog, "witness_check") else {}
    view = None
    if cp is not None:
        try:
            view = parse_checkpoint(cp.note)
        except NoteFormatError:
            view = None
    created = None if cp is None else datetime.fromtimestamp(cp.created_ms / 1000, timezone.utc)
    return TransparencyView(view, None if cp is None else cp.note,
                            None if created is None else format_recorded_at(created),
                            None if created is None else max(0.0, (now - created).total_seconds()),
                            check.get("tree_size"), check.get("problem"), list(witness.get("witnesses") or []),
                            getattr(tlog, "verifier_key", None))


def published_size(conn: Connection, tlog: Any) -> int | None:
    """The size of the latest checkpoint (entries up to it have inclusion proofs), or None without a log."""
    if tlog is None:
        return None
    cp = _latest_checkpoint(conn)
    return None if cp is None else int(cp.size)


# ------------------------------------------------------------------------------------------------ missions


@dataclass(frozen=True)
class MissionCheck:
    """A pasted mission run through the gate without storing anything: the picture and the repairs."""

    text: str
    request: AdmissionRequest
    feasible: bool
    jobs: list[charts.GanttJob]
    pieces: list[charts.GanttPiece]
    violations: list[charts.DemandWindow]
    core: Mapping[str, Any] | None
    hints: list[dict[str, Any]]
    plan: list[dict[str, Any]] | None
    plan_reason: str | None
    min_slack: Decimal
    windows: list[charts.DemandWindow]
    tightest: charts.DemandWindow | None = None


def parse_mission(text: str) -> tuple[AdmissionRequest, Any]:
    """An admission request from pasted or uploaded JSON; errors name the field as the API's 422 does."""
    if not text.strip():
        raise InvalidInput("mission: paste or upload an admission request (JSON)", field="mission")
    try:
        body = jsonio.loads(text)
    except InvalidInput as exc:
        raise InvalidInput(f"mission is not valid JSON: {exc.message}", field="mission") from None
    except ValueError as exc:
        raise InvalidInput(f"mission is not valid JSON: {exc}", field="mission") from None
    if not isinstance(body, dict):
        raise InvalidInput("mission must be a JSON object (an admission request)", field="mission")
    try:
        return AdmissionRequest.model_validate(body), body
    except ValidationError as exc:
        from fastapi.exceptions import RequestValidationError

        from app.api.errors import validation_message

        where, message = validation_message(RequestValidationError(exc.errors()), body)
        raise InvalidInput(message, field=where) from None


def _decide(req: AdmissionRequest, max_jobs: int, opts: GateOptions) -> Admitted | Rejected:
    decision: Admitted | Rejected = evaluate(req, max_jobs=max_jobs, opts=opts)[0]
    return decision


def check_mission(text: str, *, max_jobs: int, opts: GateOptions) -> MissionCheck:
    """Validate the mission and decide it (Z3 included); nothing is stored."""
    req, _body = parse_mission(text)
    decision = _decide(req, max_jobs, opts)
    js, a = decision.jobset, decision.analysis
    jobs = [charts.GanttJob(j.id, j.release, j.wcet, j.deadline, js.dec(a.finish[i])) for i, j in enumerate(js.jobs)]
    pieces = [charts.GanttPiece(js.jobs[p.job].id, js.dec(p.start), js.dec(p.end)) for p in a.schedule]
    windows = demand_windows(jobs)
    if isinstance(decision, Rejected):
        body = rejection_json(decision)
        violations = [charts.DemandWindow(js.dec(w.t1), js.dec(w.t2), js.dec(w.demand)) for w in a.violations]
        return MissionCheck(text, req, False, jobs, pieces, violations, body["unsat_core"], body["repair_hints"],
                            body["plan"], body["plan_reason"], js.dec(a.min_slack), windows)
    tight = a.tightest
    return MissionCheck(text, req, True, jobs, pieces, [], None, [], None, None, js.dec(a.min_slack), windows,
                        charts.DemandWindow(js.dec(tight.t1), js.dec(tight.t2), js.dec(tight.demand)))


def apply_hint(text: str, index: int, *, max_jobs: int, opts: GateOptions) -> str:
    """The mission with repair hint `index` applied (hints recomputed from the mission, never taken from the
    form), as pretty JSON ready to be checked again or admitted."""
    req, body = parse_mission(text)
    decision = _decide(req, max_jobs, opts)
    if not isinstance(decision, Rejected):
        raise InvalidInput("the mission is already feasible: there is no hint to apply", field="hint")
    hints = decision.repairs.hints
    if not 0 <= index < len(hints):
        raise InvalidInput(f"hint must be between 0 and {len(hints) - 1}", field="hint")
    fixed: JobSet = repair.apply_hint(decision.jobset, hints[index])
    body = dict(body)
    body["jobs"] = [{"id": j.id, "release": j.release, "wcet": j.wcet, "deadline": j.deadline}
                    for j in _exact_jobs(fixed)]
    return pretty_json(body)


def _exact_jobs(js: JobSet) -> list[Job]:
    return [Job(j.id, js.dec(js.r[i]), js.dec(js.c[i]), js.dec(js.d[i])) for i, j in enumerate(js.jobs)]


def pretty_json(obj: Any) -> str:
    """JSON indented for a text area, numbers in canonical decimal text (exact, never through a float)."""
    return _pretty(obj, 0)


def _pretty(obj: Any, depth: int) -> str:
    pad, inner = "  " * depth, "  " * (depth + 1)
    if isinstance(obj, dict):
        if not obj:
            return "{}"
        items = [f"{inner}{json.dumps(str(k), ensure_ascii=False)}: {_pretty(v, depth + 1)}" for k, v in obj.items()]
        return "{\n" + ",\n".join(items) + "\n" + pad + "}"
    if isinstance(obj, list):
        if not obj:
            return "[]"
        if all(isinstance(v, dict) and all(not isinstance(x, (dict, list)) for x in v.values()) for v in obj):
            rows = [inner + "{" + ", ".join(f"{json.dumps(str(k), ensure_ascii=False)}: {_pretty(x, 0)}"
                                            for k, x in v.items()) + "}" for v in obj]
            return "[\n" + ",\n".join(rows) + "\n" + pad + "]"
        return "[\n" + ",\n".join(inner + _pretty(v, depth + 1) for v in obj) + "\n" + pad + "]"
    if isinstance(obj, Decimal):
        return charts.dec_text(obj)
    return jsonio.dumps(obj)


def admit_mission(lifecycle: Lifecycle, text: str) -> AdmissionOutcome:
    """Admit a pasted mission exactly as `POST /v1/admissions` does (a certificate, or the rejection)."""
    req, _body = parse_mission(text)
    return lifecycle.admit(req, raw_body=text.encode("utf-8"))


def revoke(lifecycle: Lifecycle, cert_id: str, comment: str | None) -> bool:
    """Revoke by hand (reason `manual`), as `POST .../revoke` does; False if it was revoked already."""
    return lifecycle.revoke(cert_id, comment)


def recertify(lifecycle: Lifecycle, cert_id: str) -> AdmissionOutcome:
    """Recertify with the old job set, as `POST .../recertify` with an empty body does."""
    return lifecycle.recertify(cert_id, {})
