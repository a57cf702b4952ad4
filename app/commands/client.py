"""Client commands over HTTP: admit, verify, cert ..., repair, revocations, remote ledger (SPEC §14).

Every command here takes --json and --out (see app/commands/common.py) and returns the exit codes of
`EXIT_CODES_HELP`. A revoked or expired certificate is never described with the words of a valid one.
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from decimal import Decimal, localcontext
from pathlib import Path
from typing import Any
from urllib.parse import quote

from app import jsonio
from app.commands.common import (
    EXIT_ERROR,
    EXIT_OK,
    EXIT_REJECTED,
    EXIT_REVOKED,
    EXIT_USAGE,
    EXIT_VERIFY_FAILED,
    CommandError,
    client_args,
    human,
    json_lines,
    machine,
    read_json_file,
    request,
    server_url,
    write_out,
)

# ---------------------------------------------------------------- admit and rejection text


def _hint_target(h: dict[str, Any]) -> str:
    return str(h.get("job_id") or ",".join(h.get("jobs") or []) or "all jobs")


def hint_text(n: int, h: dict[str, Any]) -> str:
    """One numbered hint line; the number is what `veriros repair --apply N` takes."""
    extra = f" factor {h['factor']}" if h.get("factor") is not None else ""
    new = f" (new value {h['new_value']})" if h.get("new_value") is not None else ""
    tag = " [paper heuristic]" if h.get("heuristic") == "paper" else ""
    return f"  #{n} {h['kind']} {_hint_target(h)}: delta {h['delta']}{extra}{new} -> min_slack " \
           f"{h['resulting_min_slack']}{tag}"


def fixes_window(h: dict[str, Any], window: dict[str, Any]) -> bool:
    """Whether a hint changes a job of this window (a whole-set hint changes every window)."""
    members = set(window.get("jobs") or [])
    if h.get("job_id") is not None:
        return h["job_id"] in members
    if h.get("jobs"):
        return bool(members & set(h["jobs"]))
    return True


def rejection_lines(body: dict[str, Any], hints_key: str = "repair_hints") -> list[str]:
    """Every violated window with its deficit and the numbers of the hints that change it."""
    hints = body.get(hints_key) or []
    lines = []
    core = body.get("unsat_core")
    if core:
        lines.append(f"  UNSAT core window [{core['t1']}, {core['t2']}]: demand {core['demand']} in "
                     f"{core['length']}, deficit {core['deficit']}")
    violations = body.get("violations") or []
    if violations:
        lines.append(f"{len(violations)} violated window(s):")
        for w in violations:
            fixers = [f"#{n}" for n, h in enumerate(hints, 1) if fixes_window(h, w)]
            fix = f"; fixed by {', '.join(fixers)}" if fixers else "; no single hint changes it"
            lines.append(f"  [{w['t1']}, {w['t2']}] jobs {', '.join(w['jobs'])}: demand {w['demand']} in "
                         f"{w['length']}, deficit {w['deficit']}{fix}")
    if hints:
        lines.append("repair hints (each re-checked feasible; apply one with `veriros repair MISSION.json "
                     "--apply N --out FIXED.json`):")
        lines.extend(hint_text(n, h) for n, h in enumerate(hints, 1))
    else:
        lines.append("no single-change repair hint")
    plan = body.get("plan")
    if plan:
        lines.append("plan (several changes): " + " then ".join(
            f"{h['kind']} {_hint_target(h)} +{h['delta']}" for h in plan))
    elif body.get("plan_reason"):
        lines.append(f"no plan: {body['plan_reason']}")
    return lines


def admission_lines(body: dict[str, Any]) -> list[str]:
    """Human text for an admission or recertification answer."""
    if body["decision"] != "admitted":
        core = body.get("unsat_core") or {}
        return [f"rejected: UNSAT core {', '.join(core.get('jobs') or [])}", *rejection_lines(body)]
    cert = body["certificate"]
    sched = cert["payload"]["properties"]["schedulability"]
    prov = cert["payload"]["provenance"]
    lines = [f"admitted: certificate {cert['id']}",
             f"  min_slack {sched['min_slack']}  cert_quality {prov['cert_quality']}  encoding {prov['encoding']}"]
    jobs = sched["jobs"]
    for j in jobs[:50]:
        lines.append(f"  {j['id']}: finish {j['finish']} slack {j['slack']} wcet_margin {j['wcet_margin']}")
    if len(jobs) > 50:
        lines.append(f"  ... and {len(jobs) - 50} more jobs (--json for all)")
    return lines


def _admission_result(args: argparse.Namespace, resp: Any) -> int:
    body = jsonio.loads(resp.content)
    for line in admission_lines(body):
        human(args, line)
    if getattr(args, "json", False):
        print(jsonio.dumps(body))
    if body["decision"] == "admitted":
        if args.out:
            write_out(args, args.out, body["certificate"]["jws"] + "\n")
        return EXIT_OK
    if args.out:
        print(f"veriros: rejected, so nothing was written to {args.out}", file=sys.stderr)
    return EXIT_REJECTED


def cmd_admit(args: argparse.Namespace) -> int:
    """POST the mission file as is; 0 admitted (JWS to --out), 3 rejected (every window and hint shown)."""
    read_json_file(args.mission)  # a local parse first: a typo'd file is named here, not as an HTTP 422
    headers = {"Content-Type": "application/json"}
    if args.idempotency_key:
        headers["Idempotency-Key"] = args.idempotency_key
    resp = request(args, "POST", "/v1/admissions", ok=(200, 201), content=Path(args.mission).read_bytes(),
                   headers=headers)
    return _admission_result(args, resp)


# ---------------------------------------------------------------- verify


def _token_of(path: str) -> str:
    try:
        text = Path(path).read_text().strip()
    except OSError as exc:
        raise CommandError(f"cannot read {path}: {exc.strerror}") from None
    except UnicodeDecodeError:
        raise CommandError(f"{path} is not text (a compact JWS or a JSON answer)") from None
    token: Any = text
    if text.startswith("{"):
        try:  # accept a whole JSON answer (certificate, status, revocation list) as well as a bare JWS
            doc = json.loads(text)
            token = doc.get("jws") or doc.get("certificate", {}).get("jws")
        except (ValueError, AttributeError):
            token = None
    if not isinstance(token, str) or not token:
        raise CommandError(f"{path} is JSON but holds no 'jws' (a certificate, status or revocation answer)")
    return token


def _jwks(args: argparse.Namespace) -> Any:
    if args.jwks:
        try:
            return json.loads(Path(args.jwks).read_text())
        except (OSError, ValueError) as exc:
            raise CommandError(f"cannot read the JWKS {args.jwks}: {exc}") from None
    resp = request(args, "GET", "/.well-known/jwks.json", with_token=False)
    try:
        return resp.json()
    except ValueError:
        raise CommandError(f"{server_url(args)} answered a JWKS that is not JSON") from None


def _unverified_claim(token: str, claim: str) -> Any:
    import base64

    try:
        seg = token.split(".")[1]
        payload = json.loads(base64.urlsafe_b64decode(seg + "=" * (-len(seg) % 4)))
        return payload.get(claim) if isinstance(payload, dict) else None
    except (IndexError, ValueError):
        return None


def _verify_token(token: str, jwks: Any) -> tuple[dict[str, Any], bool]:
    """(summary, expired): a token past its exp is re-checked as of its iat, so an expired but genuine one
    is told apart from a forged one (exit 5, not 4)."""
    from app.certs.verify import verify_any
    from app.errors import VerificationFailed

    try:
        return verify_any(token, jwks), False
    except VerificationFailed as first:
        exp, iat = _unverified_claim(token, "exp"), _unverified_claim(token, "iat")
        if not isinstance(exp, (int, float)) or exp > time.time() or not isinstance(iat, (int, float)):
            raise
        try:
            return verify_any(token, jwks, now=float(iat)), True
        except VerificationFailed:
            raise first from None


def cmd_verify(args: argparse.Namespace) -> int:
    """Offline check of a certificate, status, revocation list or ledger head; --check-status adds the
    certificate's signed, fresh status from the server. 0 valid, 4 invalid, 5 verified but revoked/expired."""
    from app.errors import VerificationFailed

    token = _token_of(args.file)
    jwks = _jwks(args)
    answer: dict[str, Any] = {"file": args.file}
    try:
        summary, expired = _verify_token(token, jwks)
    except VerificationFailed as exc:
        answer.update(result="invalid", reason=exc.message)
        human(args, f"INVALID: {exc.message}")
        machine(args, answer)
        return EXIT_VERIFY_FAILED
    from app.transparency.cli import verify_log_proof  # the transparency-log proof the document carries

    log_check = verify_log_proof(args, summary)
    if log_check.note:  # a remark beside the verdict, on stderr as `veriros log` puts its notes: stdout starts
        # with the verdict, whether or not the document happened to carry a log proof
        print(f"veriros: note: {log_check.note}", file=sys.stderr)
    if log_check.code == EXIT_VERIFY_FAILED:
        answer.update(result="invalid", reason=log_check.message)
        human(args, f"INVALID: {log_check.message}")
        machine(args, answer)
        return EXIT_VERIFY_FAILED
    if log_check.code:
        raise CommandError(log_check.message or "the log proof could not be checked", log_check.code)
    summary.pop("payload", None)
    answer["summary"] = summary
    if log_check.result is not None:
        answer["log"] = log_check.result
    kind = summary["kind"]
    if expired:
        answer["result"] = "expired"
        human(args, f"EXPIRED: {kind} signature verified, but it expired at exp {summary.get('exp')}")
        machine(args, answer)
        return EXIT_REVOKED
    result, words = "valid", f"VALID {kind}"
    if kind == "certificate":
        words = f"VALID certificate {summary['certificate_id']} (robot {summary['sub']}, min_slack " \
                f"{summary['min_slack']}, {summary['cert_quality']})"
    elif kind == "status":
        st = summary["status"]
        payload = _unverified_claim(token, "reason")
        if st in ("revoked", "expired"):
            result, words = st, f"{st.upper()}: signed status for {summary['certificate_id']} verified: it is " \
                                f"{st}{' (' + str(payload) + ')' if payload else ''}"
        else:
            result = st
            words = f"{'VALID' if st == 'valid' else st.upper()}: signed status for {summary['certificate_id']}" \
                    f" verified: {st}"
    # Naming a server means asking it too: `verify cert.jws --server URL` must not call a revoked one valid.
    if kind == "certificate" and (args.check_status or args.server):
        return _check_status(args, answer, summary, jwks, words)
    if kind == "certificate":
        words += "; status not checked (offline: add --check-status to ask the server)"
    answer["result"] = result
    human(args, words)
    machine(args, answer)
    return EXIT_REVOKED if result in ("revoked", "expired") else EXIT_OK


def _check_status(args: argparse.Namespace, answer: dict[str, Any], summary: dict[str, Any], jwks: Any,
                  cert_words: str) -> int:
    from app.certs.verify import verify_signed_document
    from app.errors import VerificationFailed

    cert_id = summary["certificate_id"]
    resp = request(args, "GET", f"/v1/certificates/{quote(cert_id, safe='')}/status", with_token=False)
    try:
        doc = resp.json()
        status_summary = verify_signed_document(doc["jws"], jwks)
    except (ValueError, KeyError, TypeError):
        raise CommandError(f"{server_url(args)} answered a status without a 'jws'") from None
    except VerificationFailed as exc:
        answer.update(result="invalid", reason=f"status: {exc.message}")
        human(args, f"INVALID: the certificate verified, but its status did not: {exc.message}")
        machine(args, answer)
        return EXIT_VERIFY_FAILED
    if status_summary.get("kind") != "status" or status_summary.get("certificate_id") != cert_id:
        answer.update(result="invalid", reason="status is not about this certificate")
        human(args, f"INVALID: the server's signed status names {status_summary.get('certificate_id')!r}, "
                    f"not {cert_id!r}")
        machine(args, answer)
        return EXIT_VERIFY_FAILED
    payload = status_summary.pop("payload", {})
    st = status_summary["status"]
    answer["status"] = {k: payload.get(k) for k in ("status", "reason", "property_id", "since", "next_update")}
    answer["result"] = st
    if st in ("revoked", "expired"):
        reason = f" (reason {payload.get('reason')}, since {payload.get('since')})" if payload.get("reason") else ""
        human(args, f"{st.upper()}: certificate {cert_id}: signature verified, but its signed status is "
                    f"{st}{reason}")
        machine(args, answer)
        return EXIT_REVOKED
    if st == "degraded":
        human(args, f"DEGRADED: certificate {cert_id}: signature and schedule verified; its signed status is "
                    f"degraded (property {payload.get('property_id')}, reason {payload.get('reason')})")
    else:
        human(args, f"{cert_words}; signed status valid until {payload.get('next_update')}")
    machine(args, answer)
    return EXIT_OK


# ---------------------------------------------------------------- cert list|show|status|revoke|recertify


def _cert_path(cert_id: str, tail: str = "") -> str:
    return f"/v1/certificates/{quote(cert_id, safe='')}{tail}"


def cmd_cert_list(args: argparse.Namespace) -> int:
    """List certificates (every page unless --limit), filtered by robot, mission or status."""
    params: dict[str, Any] = {}
    for name in ("robot_id", "mission_id", "status"):
        if getattr(args, name):
            params[name] = getattr(args, name)
    wanted = args.limit
    rows: list[dict[str, Any]] = []
    cursor: str | None = None
    while True:
        page_params = {**params, "limit": min(500, wanted - len(rows)) if wanted else 500}
        if cursor:
            page_params["cursor"] = cursor
        body = jsonio.loads(request(args, "GET", "/v1/certificates", params=page_params).content)
        rows.extend(body["certificates"])
        cursor = body.get("next_cursor")
        if not cursor or (wanted and len(rows) >= wanted):
            break
    human(args, f"{'ID':<30} {'STATUS':<9} {'ROBOT':<16} {'MISSION':<20} EXPIRES")
    for c in rows:
        p = c["payload"]
        human(args, f"{c['id']:<30} {str(c.get('status')):<9} {p.get('sub', ''):<16} "
                    f"{str(p.get('mission_id') or '-'):<20} {_when(p.get('exp'))}")
    human(args, f"{len(rows)} certificate(s)")
    machine(args, {"certificates": [{k: c.get(k) for k in ("id", "status", "payload", "jws")} for c in rows]})
    return EXIT_OK


def _when(epoch: Any) -> str:
    if isinstance(epoch, (int, float, Decimal)) and not isinstance(epoch, bool):
        return time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime(float(epoch)))
    return str(epoch)


def cmd_cert_show(args: argparse.Namespace) -> int:
    """One certificate with its current status."""
    body = jsonio.loads(request(args, "GET", _cert_path(args.cert_id)).content)
    p = body["payload"]
    sched = p["properties"]["schedulability"]
    human(args, f"certificate {body['id']}: status {body.get('status')}")
    human(args, f"  robot {p.get('sub')}  mission {p.get('mission_id')}  jobs {len(sched['jobs'])}  "
                f"min_slack {sched['min_slack']}")
    human(args, f"  issued {_when(p.get('iat'))}  expires {_when(p.get('exp'))}  pta {p.get('pta', {}).get('hash')}")
    if p.get("supersedes"):
        human(args, f"  supersedes {p['supersedes']}")
    machine(args, body)
    return EXIT_OK


def _status_exit(args: argparse.Namespace, doc: dict[str, Any]) -> int:
    st = doc["status"]
    reason = f" (reason {doc['reason']}" + (f", property {doc['property_id']}" if doc.get("property_id") else "") \
        + ")" if doc.get("reason") else ""
    human(args, f"certificate {doc['certificate_id']}: {st.upper()}{reason} since {doc['since']}; "
                f"next update {doc['next_update']}")
    machine(args, doc)
    return EXIT_REVOKED if st in ("revoked", "expired") else EXIT_OK


def cmd_cert_status(args: argparse.Namespace) -> int:
    """The signed status as the server answers it (use `verify --check-status` to check its signature)."""
    doc = jsonio.loads(request(args, "GET", _cert_path(args.cert_id, "/status"), with_token=False).content)
    return _status_exit(args, doc)


def cmd_cert_revoke(args: argparse.Namespace) -> int:
    """Revoke by hand; answers the new signed status (exit 0: the revocation is what was asked)."""
    body = {"comment": args.comment} if args.comment else None
    resp = request(args, "POST", _cert_path(args.cert_id, "/revoke"),
                   content=b"" if body is None else jsonio.dumps_bytes(body),
                   headers={"Content-Type": "application/json"})
    doc = jsonio.loads(resp.content)
    human(args, f"revoked certificate {doc['certificate_id']} (status {doc['status']}, reason {doc['reason']})")
    machine(args, doc)
    return EXIT_OK


def cmd_cert_recertify(args: argparse.Namespace) -> int:
    """Recertify with the old job set, or a new mission file; --pta FILE or --pta derived (SPEC §14)."""
    body: dict[str, Any] = {}
    if args.mission:
        mission = read_json_file(args.mission)
        if not isinstance(mission, dict):
            raise CommandError(f"{args.mission}: must hold a JSON object")
        body = {k: v for k, v in mission.items() if k != "robot_id"}
    if args.pta:
        body["pta"] = "derived" if args.pta == "derived" else read_json_file(args.pta, "PTA")
    resp = request(args, "POST", _cert_path(args.cert_id, "/recertify"), ok=(200, 201),
                   content=jsonio.dumps_bytes(body) if body else b"",
                   headers={"Content-Type": "application/json"})
    return _admission_result(args, resp)


# ---------------------------------------------------------------- repair


def apply_hint(mission: dict[str, Any], hint: dict[str, Any]) -> dict[str, Any]:
    """The mission with one repair hint applied, in exact decimals (what the gate re-checked)."""
    jobs = mission.get("jobs")
    if not isinstance(jobs, list):
        raise CommandError("the mission has no jobs list")
    fixed = dict(mission)
    fixed["jobs"] = [dict(j) for j in jobs]
    kind, delta = hint["kind"], Decimal(str(hint["delta"]))
    with localcontext() as ctx:
        ctx.prec = 400  # exact for any value the API accepts

        def num(v: Any) -> Decimal:
            return v if isinstance(v, Decimal) else Decimal(str(v))

        def one(job_id: str) -> dict[str, Any]:
            for j in fixed["jobs"]:
                if j.get("id") == job_id:
                    return j  # type: ignore[no-any-return]
            raise CommandError(f"hint names job {job_id!r}, which is not in the mission")

        if kind == "extend_deadline":
            j = one(hint["job_id"])
            j["deadline"] = num(j["deadline"]) + delta
        elif kind == "reduce_wcet":
            j = one(hint["job_id"])
            j["wcet"] = num(j["wcet"]) - delta
        elif kind == "advance_release":
            j = one(hint["job_id"])
            j["release"] = num(j["release"]) - delta
        elif kind == "extend_all_deadlines":
            for j in fixed["jobs"]:
                j["deadline"] = num(j["deadline"]) + delta
        elif kind == "scale_wcets":
            factor = Decimal(str(hint["factor"]))
            for job_id in hint.get("jobs") or []:
                j = one(job_id)
                j["wcet"] = num(j["wcet"]) * factor
        else:
            raise CommandError(f"unknown repair kind {kind!r}")
        for j in fixed["jobs"]:
            for key in ("release", "wcet", "deadline"):
                if isinstance(j.get(key), Decimal):
                    j[key] = j[key].normalize() if j[key] != j[key].to_integral() else j[key].quantize(Decimal(1))
    return fixed


def cmd_repair(args: argparse.Namespace) -> int:
    """Verified repair hints for a mission (the same file `admit` takes); --apply N writes the fixed mission."""
    mission = read_json_file(args.mission)
    if not isinstance(mission, dict):
        raise CommandError(f"{args.mission}: must hold a JSON object (an admission request)")
    if args.apply is not None and not args.out:
        raise CommandError("--apply N needs --out FIXED.json (where to write the fixed mission)", EXIT_USAGE)
    body = dict(mission)
    if args.max_hints:
        body["max_hints"] = args.max_hints
    answer = jsonio.loads(request(args, "POST", "/v1/repairs", content=jsonio.dumps_bytes(body),
                                  headers={"Content-Type": "application/json"}).content)
    if answer["feasible"]:
        human(args, f"{args.mission}: feasible as it is; nothing to repair")
        if args.apply is not None:
            raise CommandError("the mission is already feasible: there is no hint to apply")
        if getattr(args, "json", False):
            print(jsonio.dumps(answer))
        if args.out:
            write_out(args, args.out, jsonio.dumps(answer) + "\n")
        return EXIT_OK
    if args.apply is None:
        human(args, f"{args.mission}: not EDF-feasible")
        for line in rejection_lines(answer, "hints"):
            human(args, line)
        if getattr(args, "json", False):
            print(jsonio.dumps(answer))
        if args.out:
            write_out(args, args.out, jsonio.dumps(answer) + "\n")
        return EXIT_REJECTED
    hints = answer["hints"]
    if not 1 <= args.apply <= len(hints):
        raise CommandError(f"--apply {args.apply}: there are {len(hints)} hint(s), numbered 1 to {len(hints)}")
    hint = hints[args.apply - 1]
    fixed = apply_hint(mission, hint)
    # Ask the CA again rather than trusting our own arithmetic: the file written must be feasible.
    check = dict(fixed)
    check.pop("max_hints", None)
    again = jsonio.loads(request(args, "POST", "/v1/repairs", content=jsonio.dumps_bytes(check),
                                 headers={"Content-Type": "application/json"}).content)
    if not again["feasible"]:
        raise CommandError(f"hint #{args.apply} applied, but the CA still finds the mission infeasible; "
                           "nothing written")
    write_out(args, args.out, json.dumps(json.loads(jsonio.dumps(fixed)), indent=2) + "\n")
    human(args, f"applied {hint_text(args.apply, hint).strip()}; the CA re-checked {args.out}: feasible")
    if getattr(args, "json", False):
        print(jsonio.dumps({"applied": hint, "feasible": True, "mission": fixed}))
    return EXIT_OK


# ---------------------------------------------------------------- revocations and the remote ledger


def cmd_revocations(args: argparse.Namespace) -> int:
    """The signed revocation list (after ledger seq --since)."""
    doc = jsonio.loads(request(args, "GET", "/v1/revocations", with_token=False,
                               params={"since": args.since, "limit": args.limit}).content)
    human(args, f"{len(doc['revocations'])} revocation(s) after seq {args.since}; next since {doc['next_since']}; "
                f"next update {doc['next_update']}")
    for r in doc["revocations"]:
        human(args, f"  {r['certificate_id']}  {r['reason']}  {r['revoked_at']}  seq {r['ledger_seq']}")
    machine(args, doc)
    return EXIT_OK


def cmd_ledger_head(args: argparse.Namespace) -> int:
    """The server's signed ledger head."""
    doc = jsonio.loads(request(args, "GET", "/v1/ledger/head").content)
    human(args, f"ledger head: seq {doc['seq']} hash {doc['hash']} (produced {doc['produced_at']})")
    machine(args, doc)
    return EXIT_OK


def cmd_ledger_entries(args: argparse.Namespace) -> int:
    """Ledger entries as JSON lines (one per line on stdout, always: it is already a machine format)."""
    resp = request(args, "GET", "/v1/ledger/entries", params={"from": args.from_seq, "limit": args.limit})
    entries = json_lines(resp.text)
    for e in entries:
        print(jsonio.dumps(e))
    print(f"{len(entries)} entr{'y' if len(entries) == 1 else 'ies'} from seq {args.from_seq}", file=sys.stderr)
    if args.out:
        write_out(args, args.out, "".join(jsonio.dumps(e) + "\n" for e in entries))
    return EXIT_OK


def cmd_ledger_verify_remote(args: argparse.Namespace) -> int:
    """The server's own chain check (GET /v1/ledger/verify); 4 when it reports a broken chain."""
    doc = jsonio.loads(request(args, "GET", "/v1/ledger/verify").content)
    if doc["ok"]:
        human(args, f"ledger chain ok: {doc['entries']} entries")
    else:
        human(args, f"ledger chain BROKEN at seq {doc['first_bad_seq']} ({doc['entries']} entries)")
    machine(args, doc)
    return EXIT_OK if doc["ok"] else EXIT_VERIFY_FAILED


# ---------------------------------------------------------------- parser


def register(sub: Any) -> None:
    """admit, verify, cert, repair, revocations (the remote `ledger` actions: `register_ledger`)."""
    p = sub.add_parser("admit", help="submit a mission (admission request JSON) to the CA")
    p.add_argument("mission", help="admission request JSON file")
    client_args(p, out_help="write the certificate's compact JWS to this file (when admitted)")
    p.add_argument("--idempotency-key", help="a retried admission with the same key returns the first answer")
    p.set_defaults(func=cmd_admit)

    p = sub.add_parser("verify", help="check a certificate, signed status, revocation list or ledger head")
    p.add_argument("file", help="file holding the compact JWS (or a JSON answer with a 'jws' field)")
    p.add_argument("--jwks", help="JWKS file (else fetched from --server)")
    p.add_argument("--check-status", action="store_true",
                   help="also fetch and verify the certificate's signed status (exit 5 when revoked or expired); "
                        "implied by --server")
    client_args(p, token=False)
    from app.transparency.cli import add_verify_arguments  # --log-key, --witness, --min-witnesses

    add_verify_arguments(p)
    p.set_defaults(func=cmd_verify)

    cert = sub.add_parser("cert", help="certificates: list, show, status, revoke, recertify")
    csub = cert.add_subparsers(dest="cert_cmd", required=True, metavar="ACTION")
    p = csub.add_parser("list", help="list certificates (filters: --robot-id, --mission-id, --status)")
    p.add_argument("--robot-id")
    p.add_argument("--mission-id")
    p.add_argument("--status", choices=["valid", "degraded", "revoked", "expired"])
    p.add_argument("--limit", type=int, default=0, help="at most this many (default: all)")
    client_args(p)
    p.set_defaults(func=cmd_cert_list)
    p = csub.add_parser("show", help="one certificate and its status")
    p.add_argument("cert_id")
    client_args(p)
    p.set_defaults(func=cmd_cert_show)
    p = csub.add_parser("status", help="the certificate's status as served (exit 5 when revoked or expired)")
    p.add_argument("cert_id")
    client_args(p, token=False)
    p.set_defaults(func=cmd_cert_status)
    p = csub.add_parser("revoke", help="revoke a certificate by hand (reason manual)")
    p.add_argument("cert_id")
    p.add_argument("--comment", help="recorded in the ledger entry")
    client_args(p)
    p.set_defaults(func=cmd_cert_revoke)
    p = csub.add_parser("recertify", help="re-admit a certificate's job set (or a new mission) and supersede it")
    p.add_argument("cert_id")
    p.add_argument("--mission", help="admission request JSON with the new jobs/properties (default: the old ones)")
    p.add_argument("--pta", help="PTA JSON file, or the word 'derived' (needed when the old one was supplied)")
    client_args(p, out_help="write the new certificate's compact JWS to this file (when admitted)")
    p.set_defaults(func=cmd_cert_recertify)

    p = sub.add_parser("repair", help="verified repair hints for a mission; --apply N --out FIXED.json")
    p.add_argument("mission", help="admission request JSON (the file `admit` takes)")
    p.add_argument("--apply", type=int, metavar="N", help="apply hint N (as numbered in the output)")
    p.add_argument("--max-hints", type=int, help="at most this many hints")
    client_args(p, out_help="with --apply: write the fixed mission here; else the JSON answer")
    p.set_defaults(func=cmd_repair)

    p = sub.add_parser("revocations", help="the signed revocation list")
    p.add_argument("--since", type=int, default=0, help="ledger seq; revocations after it")
    p.add_argument("--limit", type=int, default=1000)
    client_args(p, token=False)
    p.set_defaults(func=cmd_revocations)


def register_ledger(led: Any) -> None:
    """`ledger head` and `ledger entries` (remote; `ledger verify` picks local or remote by --server)."""
    p = led.add_parser("head", help="the server's signed ledger head")
    client_args(p)
    p.set_defaults(func=cmd_ledger_head)
    p = led.add_parser("entries", help="ledger entries as JSON lines")
    p.add_argument("--from", dest="from_seq", type=int, default=1, help="first seq (default 1)")
    p.add_argument("--limit", type=int, default=1000)
    client_args(p)
    p.set_defaults(func=cmd_ledger_entries)


def exit_for_error(exc: CommandError) -> int:
    print(f"veriros: {exc.message}", file=sys.stderr)
    return exc.exit_code if exc.exit_code in (EXIT_ERROR, EXIT_USAGE, EXIT_VERIFY_FAILED) else EXIT_ERROR
