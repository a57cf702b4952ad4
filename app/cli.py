"""The `veriros` command: serve, worker, admit, verify, ledger, keys, token, demo (SPEC §9).

Every subcommand takes --data-dir DIR (default: $VERIROS_DATA_DIR, else ./veriros-data). Client commands
talk HTTP to --server URL (default http://127.0.0.1:8080) with --token or $VERIROS_TOKEN.
Exit codes: 0 success (admit: admitted; verify: valid), 1 error or failed verification, 2 usage,
3 `admit` answered "rejected".
"""

from __future__ import annotations

import argparse
import json
import os
import sys
from collections.abc import Callable
from pathlib import Path
from typing import Any

from app import jsonio, migrate_cli
from app.errors import SchemaNotAtHead

DEFAULT_SERVER = "http://127.0.0.1:8080"
Handler = Callable[[argparse.Namespace], int]


def _settings(args: argparse.Namespace) -> Any:
    from app.config import Settings

    return Settings(data_dir=Path(args.data_dir)) if args.data_dir else Settings()


def _data_dir_arg(p: argparse.ArgumentParser) -> None:
    p.add_argument("--data-dir", default=os.environ.get("VERIROS_DATA_DIR"),
                   help="data directory (default: $VERIROS_DATA_DIR, else ./veriros-data)")


def _client_args(p: argparse.ArgumentParser) -> None:
    p.add_argument("--server", default=os.environ.get("VERIROS_SERVER", DEFAULT_SERVER),
                   help=f"CA base URL (default: $VERIROS_SERVER, else {DEFAULT_SERVER})")
    p.add_argument("--token", default=os.environ.get("VERIROS_TOKEN"), help="bearer token (or $VERIROS_TOKEN)")


def _err(msg: str) -> int:
    print(f"veriros: {msg}", file=sys.stderr)
    return 1


class NoDatabase(Exception):
    pass


def _open_db(args: argparse.Namespace, *, create: bool = True) -> Any:
    """The data directory's database, migrated. Commands that only read refuse a directory without one (a
    mistyped --data-dir would otherwise look like an empty, healthy CA); others say when they made one."""
    from app.db import make_engine, require_head, upgrade

    settings = _settings(args)
    db = settings.data_dir / "veriros.db"
    if settings.db_url is None and not db.exists():
        if not create:
            raise NoDatabase(f"no database in {settings.data_dir.resolve()}: is --data-dir (or "
                             "$VERIROS_DATA_DIR) the directory `veriros serve` uses?")
        print(f"veriros: note: created a new database in {settings.data_dir.resolve()}", file=sys.stderr)
    from app import datadir

    datadir.prepare(settings.data_dir, settings.database_url)  # 0700/0600 whatever the umask
    (upgrade if create else require_head)(settings.database_url)  # read-side commands never migrate
    return make_engine(settings.database_url)


# ---------------------------------------------------------------- serve

def cmd_serve(args: argparse.Namespace) -> int:
    import logging

    import uvicorn

    from app import http_limits, startup
    from app.errors import VerirosError
    from app.main import create_app

    settings = _settings(args)
    logging.basicConfig(level=logging.INFO, format="%(asctime)s %(levelname)s %(name)s: %(message)s")
    try:  # refusals (unsafe modes, keys, rollback) as one line before uvicorn, not a lifespan traceback
        startup.prepare(settings, accept_rollback=args.accept_rollback)
    except VerirosError as exc:
        return _err(f"refusing to start: {getattr(exc, 'detail', exc.message)}")
    app = create_app(settings, run_worker=not args.no_worker, accept_rollback=args.accept_rollback)
    limits = http_limits.Limits(max_connections=args.max_connections, head_timeout_s=args.head_timeout_s)
    uvicorn.run(app, host=args.host, port=args.port, log_level=args.log_level, access_log=False,
                **http_limits.uvicorn_options(limits))
    return 0


# ---------------------------------------------------------------- tokens and keys

def cmd_token_create(args: argparse.Namespace) -> int:
    from sqlmodel import Session

    from app.auth import create_token
    from app.errors import VerirosError

    engine = _open_db(args)
    try:
        with Session(engine) as s:
            token, row = create_token(s, args.role, args.robot_id, args.label)
    except VerirosError as exc:
        return _err(exc.message)
    print(f"created token {row.id} (role {row.role}{', robot ' + row.robot_id if row.robot_id else ''});"
          " it is shown once:", file=sys.stderr)
    print(token)
    return 0


def cmd_token_list(args: argparse.Namespace) -> int:
    from sqlmodel import Session

    from app.auth import list_tokens

    with Session(_open_db(args, create=False)) as s:
        for t in list_tokens(s):
            state = f"revoked {t.revoked_at:%Y-%m-%dT%H:%M:%SZ}" if t.revoked_at else "active"
            print(f"{t.id}\t{t.role}\t{t.robot_id or '-'}\t{t.created_at:%Y-%m-%dT%H:%M:%SZ}\t{state}\t{t.label or ''}")
    return 0


def cmd_token_revoke(args: argparse.Namespace) -> int:
    from sqlmodel import Session

    from app.auth import revoke_token
    from app.errors import VerirosError

    try:
        with Session(_open_db(args, create=False)) as s:
            row = revoke_token(s, args.token_id)
    except VerirosError as exc:
        return _err(exc.message)
    print(f"revoked {row.id}")
    return 0


def cmd_keys_rotate(args: argparse.Namespace) -> int:
    from app import startup
    from app.certs.keys import JWKS_MAX_AGE_S, KeyStore
    from app.errors import VerirosError

    try:
        engine = _open_db(args, create=False)
        ks = KeyStore(_settings(args).data_dir)
        ks.ensure(create=not startup.holds_certificates(engine))
        engine.dispose()
        if args.now:
            kid = ks.rotate()
            print(f"new signing key {kid}, signing now; the JWKS keeps {len(ks.jwks()['keys'])} public keys. "
                  f"Verifiers holding a JWKS fetched in the last {JWKS_MAX_AGE_S} s reject what it signs until "
                  "they refetch")
        else:
            r = ks.schedule_rotation(JWKS_MAX_AGE_S)
            when = jsonio.dumps(r.signs_from)
            print(f"new signing key {r.kid}, published in the JWKS now; it signs from unix time {when} "
                  f"(in {JWKS_MAX_AGE_S} s, the JWKS cache lifetime); `keys rotate --now` for emergencies")
    except NoDatabase as exc:
        return _err(str(exc))
    except VerirosError as exc:
        return _err(getattr(exc, "detail", exc.message))
    return 0


# ---------------------------------------------------------------- client commands

def _http(args: argparse.Namespace) -> Any:
    import httpx

    headers = {"Authorization": f"Bearer {args.token}"} if args.token else {}
    return httpx.Client(base_url=args.server, headers=headers, timeout=120, trust_env=False)


def _error_text(resp: Any) -> str:
    try:
        e = resp.json()["error"]
        return f"HTTP {resp.status_code} {e['code']}: {e['message']}"
    except (ValueError, KeyError, TypeError):
        return f"HTTP {resp.status_code}: {resp.text[:300]}"


def cmd_admit(args: argparse.Namespace) -> int:
    import httpx

    from app.errors import VerirosError

    try:
        raw = Path(args.mission).read_bytes()
        jsonio.loads(raw)
    except OSError as exc:
        return _err(f"cannot read {args.mission}: {exc.strerror}")
    except VerirosError as exc:
        hint = " (a waypoint list? `veriros extract` turns it into an admission request)" \
            if args.mission.endswith((".yaml", ".yml")) else ""
        return _err(f"{args.mission}: {exc.message}{hint}")
    try:
        with _http(args) as c:
            resp = c.post("/v1/admissions", content=raw, headers={"Content-Type": "application/json"})
    except httpx.HTTPError as exc:
        return _err(f"cannot reach {args.server}: {exc}")
    if resp.status_code not in (200, 201):
        return _err(_error_text(resp))
    body = jsonio.loads(resp.content)
    if args.json:
        print(jsonio.dumps(body))
        return 0 if body["decision"] == "admitted" else 3
    if body["decision"] == "admitted":
        cert = body["certificate"]
        sched = cert["payload"]["properties"]["schedulability"]
        prov = cert["payload"]["provenance"]
        print(f"admitted: certificate {cert['id']}")
        print(f"  min_slack {sched['min_slack']}  cert_quality {prov['cert_quality']}  encoding {prov['encoding']}")
        for j in sched["jobs"]:
            print(f"  {j['id']}: finish {j['finish']} slack {j['slack']} wcet_margin {j['wcet_margin']}")
        if args.out:
            Path(args.out).write_text(cert["jws"] + "\n")
            print(f"  JWS written to {args.out}")
        return 0
    core = body["unsat_core"]
    print(f"rejected: UNSAT core {', '.join(core['jobs'])}")
    print(f"  window [{core['t1']}, {core['t2']}]: demand {core['demand']} in {core['length']}, "
          f"deficit {core['deficit']}")
    print(f"  {len(body['violations'])} violated window(s); repair hints (each re-checked feasible):")
    for h in body["repair_hints"]:
        target = h.get("job_id") or ",".join(h.get("jobs") or []) or "all jobs"
        extra = f" factor {h['factor']}" if h.get("factor") is not None else ""
        tag = " [paper heuristic]" if h.get("heuristic") == "paper" else ""
        print(f"    {h['kind']} {target}: delta {h['delta']}{extra} -> min_slack {h['resulting_min_slack']}{tag}")
    if body.get("plan"):
        print("  plan: " + " then ".join(f"{h['kind']} {h.get('job_id', '')} +{h['delta']}" for h in body["plan"]))
    return 3


def cmd_verify(args: argparse.Namespace) -> int:
    import httpx

    from app.certs.verify import verify_any
    from app.errors import VerificationFailed

    try:
        text = Path(args.file).read_text().strip()
    except OSError as exc:
        return _err(f"cannot read {args.file}: {exc.strerror}")
    token: str | None = text
    if text.startswith("{"):
        try:  # accept a whole JSON answer (certificate, status, revocation list) as well as a bare JWS
            doc = json.loads(text)
            token = doc.get("jws") or doc.get("certificate", {}).get("jws")
        except (ValueError, AttributeError):
            token = None
    if not isinstance(token, str) or not token:
        return _err(f"{args.file} is JSON but holds no 'jws' (a certificate, status or revocation answer)")
    try:
        if args.jwks:
            jwks = json.loads(Path(args.jwks).read_text())
        else:
            with _http(args) as c:
                resp = c.get("/.well-known/jwks.json")
            if resp.status_code != 200:
                return _err(f"cannot fetch the JWKS: {_error_text(resp)}")
            jwks = resp.json()
    except (OSError, ValueError) as exc:
        return _err(f"cannot read the JWKS: {exc}")
    except httpx.HTTPError as exc:
        return _err(f"cannot reach {args.server}: {exc}")
    try:
        summary = verify_any(token, jwks)
    except VerificationFailed as exc:
        print(f"INVALID: {exc.message}")
        return 1
    print("VALID: " + jsonio.dumps(summary))
    return 0


# ---------------------------------------------------------------- ledger and worker (issue 3)

def cmd_worker(args: argparse.Namespace) -> int:
    """Run the policy worker alone (a lease in the database keeps one active; others wait)."""
    import logging
    import signal

    from app.db import make_engine
    from app.policy.worker import PolicyWorker

    logging.basicConfig(level=logging.INFO, format="%(asctime)s %(levelname)s %(name)s: %(message)s")
    settings = _settings(args)
    engine = _open_db(args, create=False)
    worker = PolicyWorker(engine, make_engine(settings.database_url, begin="DEFERRED"), poll_s=settings.worker_poll_s)

    def _stop(_sig: int, _frame: Any) -> None:
        worker.request_stop()

    signal.signal(signal.SIGTERM, _stop)
    signal.signal(signal.SIGINT, _stop)
    worker.run_forever()
    worker.stop()
    return 0


def cmd_ledger_verify(args: argparse.Namespace) -> int:
    """Recompute the hash chain; print {"ok", "entries", "first_bad_seq"}; exit 1 naming the first bad seq."""
    from app.db import make_engine
    from app.ledger import repository

    _open_db(args, create=False).dispose()
    engine = make_engine(_settings(args).database_url, begin="DEFERRED")  # a read snapshot: never blocks writers
    with engine.connect() as conn:
        result = repository.verify(conn)
    print(json.dumps(result.to_dict()))
    if not result.ok:
        print(f"veriros: ledger chain broken at seq {result.first_bad_seq}", file=sys.stderr)
        return 1
    return 0


# ---------------------------------------------------------------- demo

def cmd_demo(args: argparse.Namespace) -> int:
    from app.demo import run_demo

    return run_demo(keep=args.keep, data_dir=Path(args.data_dir) if args.data_dir else None)


# ---------------------------------------------------------------- parser

def build_parser() -> argparse.ArgumentParser:
    ap = argparse.ArgumentParser(prog="veriros", description="VeriROS CA: admission certificates for ROS 2 missions")
    sub = ap.add_subparsers(dest="command", required=True, metavar="COMMAND")

    p = sub.add_parser("serve", help="run the HTTP service (applies migrations, creates the key on first start)")
    _data_dir_arg(p)
    p.add_argument("--host", default="127.0.0.1", help="address to bind (default 127.0.0.1)")
    p.add_argument("--port", type=int, default=8080, help="port (default 8080)")
    p.add_argument("--no-worker", action="store_true", help="do not run the policy worker in this process")
    p.add_argument("--log-level", default="info", choices=["critical", "error", "warning", "info", "debug"])
    p.add_argument("--max-connections", type=int, default=1000,
                   help="open connections beyond this get 503 and are closed (default 1000)")
    p.add_argument("--head-timeout-s", type=float, default=10.0,
                   help="seconds a connection may take to send a request's headers (default 10)")
    p.add_argument("--accept-rollback", action="store_true",
                   help="start although the database is behind the signed high-water mark (a deliberate "
                        "restore of an older copy); the mark is re-based on the database")
    p.set_defaults(func=cmd_serve)

    p = sub.add_parser("admit", help="submit a mission (admission request JSON) to the CA")
    p.add_argument("mission", help="admission request JSON file")
    _client_args(p)
    _data_dir_arg(p)
    p.add_argument("--json", action="store_true", help="print the raw JSON answer")
    p.add_argument("--out", help="write the certificate's compact JWS to this file")
    p.set_defaults(func=cmd_admit)

    p = sub.add_parser("verify", help="check a certificate, signed status or revocation list offline")
    p.add_argument("file", help="file holding the compact JWS (or a JSON answer with a 'jws' field)")
    p.add_argument("--jwks", help="JWKS file (else fetched from --server)")
    _client_args(p)
    _data_dir_arg(p)
    p.set_defaults(func=cmd_verify)

    keys = sub.add_parser("keys", help="signing keys").add_subparsers(dest="keys_cmd", required=True, metavar="ACTION")
    p = keys.add_parser("rotate", help="add a new signing key, published now, signing after the JWKS cache "
                                       "lifetime; old public keys stay in the JWKS")
    p.add_argument("--now", action="store_true", help="sign with the new key at once (emergencies: verifiers "
                                                      "with a cached JWKS reject it until they refetch)")
    _data_dir_arg(p)
    p.set_defaults(func=cmd_keys_rotate)

    tok = sub.add_parser("token", help="API tokens").add_subparsers(dest="token_cmd", required=True, metavar="ACTION")
    p = tok.add_parser("create", help="create a token; printed once, alone on the last line")
    p.add_argument("--role", required=True, choices=["admin", "fleet", "auditor", "robot"])
    p.add_argument("--robot-id", help="the robot a robot token is bound to")
    p.add_argument("--label", help="a note for `token list`")
    _data_dir_arg(p)
    p.set_defaults(func=cmd_token_create)
    p = tok.add_parser("list", help="list tokens (ids and roles; secrets are never stored)")
    _data_dir_arg(p)
    p.set_defaults(func=cmd_token_list)
    p = tok.add_parser("revoke", help="revoke a token by id; refused at once")
    p.add_argument("token_id")
    _data_dir_arg(p)
    p.set_defaults(func=cmd_token_revoke)

    p = sub.add_parser("worker", help="run the policy worker alone (one is active per database)")  # issue 3
    _data_dir_arg(p)
    p.set_defaults(func=cmd_worker)
    led = sub.add_parser("ledger", help="the evidence ledger").add_subparsers(dest="ledger_cmd", required=True,
                                                                            metavar="ACTION")
    p = led.add_parser("verify", help="recompute the hash chain; non-zero exit names the first bad seq")
    _data_dir_arg(p)
    p.set_defaults(func=cmd_ledger_verify)

    p = sub.add_parser("extract", help="derive an admission request from a Nav2 waypoint list and robot limits")
    from app import extract as _extract  # issue 4; the module imports yaml/rosbags only when it runs

    _extract.add_arguments(p)
    _data_dir_arg(p)
    p.set_defaults(func=_extract.cmd_extract)

    p = sub.add_parser("demo", help="run the paper's cases A, B, C end to end on a temporary service")
    p.add_argument("--keep", action="store_true", help="keep the temporary data directory")
    p.add_argument("--data-dir", default=None,
                   help="run on this (new or empty) data directory and keep it, instead of a temporary one")
    p.set_defaults(func=cmd_demo)
    migrate_cli.register(sub)
    return ap


def main(argv: list[str] | None = None) -> int:
    from app.datadir import UnsafeDataDir

    args = build_parser().parse_args(argv)
    handler: Handler = args.func
    try:
        return handler(args)
    except NoDatabase as exc:
        return _err(str(exc))
    except SchemaNotAtHead as exc:
        return _err(exc.message)
    except UnsafeDataDir as exc:
        return _err(exc.message)
    except KeyboardInterrupt:
        return 130
    except BrokenPipeError:
        # `veriros admit ... | head -1`: the reader left; the command itself already succeeded.
        os.dup2(os.open(os.devnull, os.O_WRONLY), sys.stdout.fileno())
        return 0


if __name__ == "__main__":
    sys.exit(main())
