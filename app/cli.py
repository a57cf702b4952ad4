"""The `veriros` command: serve, worker, admit, verify, ledger, keys, token, demo, and the operator commands.

Every subcommand takes --data-dir DIR (default: $VERIROS_DATA_DIR, else ./veriros-data). Client commands
talk HTTP to --server URL (default http://127.0.0.1:8080) with --token-file FILE, $VERIROS_TOKEN_FILE,
--token or $VERIROS_TOKEN; each takes --json and --out (app/commands/common.py). Exit codes: see
`EXIT_CODES_HELP` (also printed by `veriros --help`).
"""

from __future__ import annotations

import argparse
import json
import os
import sys
from collections.abc import Callable
from pathlib import Path
from typing import Any

import app as app_pkg
from app import migrate_cli
from app.commands import client, setup
from app.commands.common import (
    DEFAULT_SERVER,
    EXIT_CODES_HELP,
    EXIT_VERIFY_FAILED,
    CommandError,
    client_args,
)
from app.errors import SchemaNotAtHead

Handler = Callable[[argparse.Namespace], int]
__all__ = ["DEFAULT_SERVER", "build_parser", "main"]


def _settings(args: argparse.Namespace) -> Any:
    from app.config import load_settings

    return load_settings(**migrate_cli.settings_overrides(args))


def _data_dir_arg(p: argparse.ArgumentParser) -> None:
    p.add_argument("--data-dir", default=os.environ.get("VERIROS_DATA_DIR"),
                   help="data directory (default: $VERIROS_DATA_DIR, else ./veriros-data)")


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
    if bool(args.tls_cert) != bool(args.tls_key):
        return _err("--tls-cert and --tls-key go together")
    for flag, path in (("--tls-cert", args.tls_cert), ("--tls-key", args.tls_key)):
        if path and not Path(path).is_file():
            return _err(f"{flag} {path}: no such file")
    logging.basicConfig(level=logging.INFO, format="%(asctime)s %(levelname)s %(name)s: %(message)s")
    access = logging.getLogger("veriros.access")  # bare JSON lines, so a log shipper parses them as they are
    handler = logging.StreamHandler(sys.stderr)
    handler.setFormatter(logging.Formatter("%(message)s"))
    access.addHandler(handler)
    access.propagate = False
    try:  # refusals (unsafe modes, keys, rollback) as one line before uvicorn, not a lifespan traceback
        startup.prepare(settings, accept_rollback=args.accept_rollback)
    except VerirosError as exc:
        return _err(f"refusing to start: {getattr(exc, 'detail', exc.message)}")
    app = create_app(settings, run_worker=False, accept_rollback=args.accept_rollback)
    if not args.no_worker:  # the worker runs in a supervised child process, out of the API's GIL
        from app.worker_process import attach

        attach(app, settings.database_url, poll_s=settings.worker_poll_s)
    limits = http_limits.Limits(max_connections=args.max_connections, head_timeout_s=args.head_timeout_s)
    # uvicorn's own access log is off: the app writes one JSON line per request (app/accesslog.py) instead.
    uvicorn.run(app, host=args.host, port=args.port, log_level=args.log_level, access_log=False,
                ssl_certfile=args.tls_cert, ssl_keyfile=args.tls_key, **http_limits.uvicorn_options(limits))
    return 0


# ---------------------------------------------------------------- tokens and keys

def cmd_token_create(args: argparse.Namespace) -> int:
    from sqlmodel import Session

    from app import tokens
    from app.errors import VerirosError

    engine = _open_db(args, create=False)
    try:
        with Session(engine) as s:
            token, row = tokens.create(s, _settings(args).data_dir, args.role, args.robot_id, args.label,
                                       args.expires_in, by="cli")
    except VerirosError as exc:
        return _err(exc.message)
    expiry = f", expires {tokens.token_json(row)['expires_at']}" if row.expires_at else ""
    print(f"created token {row.id} (role {row.role}{', robot ' + row.robot_id if row.robot_id else ''}{expiry});"
          " it is shown once:", file=sys.stderr)
    if args.out:
        # Written 0600 before the secret goes in: a token file others can read is refused by the clients.
        fd = os.open(args.out, os.O_WRONLY | os.O_CREAT | os.O_TRUNC, 0o600)
        with os.fdopen(fd, "w") as f:
            f.write(token + "\n")
        print(f"wrote {args.out} (mode 600); use it with --token-file {args.out}", file=sys.stderr)
        return 0
    print(token)
    return 0


def cmd_token_list(args: argparse.Namespace) -> int:
    from sqlmodel import Session

    from app import tokens

    with Session(_open_db(args, create=False)) as s:
        rows = tokens.listing(s)
    if args.json:
        print(json.dumps({"tokens": rows}))
        return 0
    print("ID\tROLE\tROBOT\tCREATED\tEXPIRES\tSTATE\tLABEL")
    for t in rows:
        state = f"revoked {t['revoked_at']}" if t["revoked_at"] else t["state"]
        print(f"{t['id']}\t{t['role']}\t{t['robot_id'] or '-'}\t{t['created_at']}\t{t['expires_at'] or 'never'}"
              f"\t{state}\t{t['label'] or ''}")
    return 0


def cmd_token_revoke(args: argparse.Namespace) -> int:
    from sqlmodel import Session

    from app import tokens
    from app.errors import VerirosError

    try:
        with Session(_open_db(args, create=False)) as s:
            row = tokens.revoke(s, _settings(args).data_dir, args.token_id, by="cli")
    except VerirosError as exc:
        return _err(exc.message)
    print(f"revoked {row.id}")
    return 0


def cmd_keys_rotate(args: argparse.Namespace) -> int:
    from app import startup
    from app.certs.keys import JWKS_MAX_AGE_S, KeyStore
    from app.errors import VerirosError

    try:
        engine = _open_db(args, create=False)  # a mistyped --data-dir must not become a new CA with fresh keys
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
            when = f"{r.signs_from:.0f}"
            print(f"new signing key {r.kid}, published in the JWKS now; it signs from unix time {when} "
                  f"(in {JWKS_MAX_AGE_S} s, the JWKS cache lifetime); `keys rotate --now` for emergencies")
    except NoDatabase as exc:
        return _err(str(exc))
    except VerirosError as exc:
        return _err(getattr(exc, "detail", exc.message))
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
    """Recompute the hash chain; print {"ok", "entries", "first_bad_seq"}; exit 4 naming the first bad seq.

    With --server it asks that server to check its own chain instead (`GET /v1/ledger/verify`)."""
    if args.server:
        return client.cmd_ledger_verify_remote(args)
    from app.db import make_engine
    from app.ledger import repository

    _open_db(args, create=False).dispose()
    engine = make_engine(_settings(args).database_url, begin="DEFERRED")  # a read snapshot: never blocks writers
    with engine.connect() as conn:
        result = repository.verify(conn)
    print(json.dumps(result.to_dict()))
    if not result.ok:
        print(f"veriros: ledger chain broken at seq {result.first_bad_seq}", file=sys.stderr)
        return EXIT_VERIFY_FAILED
    return 0


# ---------------------------------------------------------------- demo

def cmd_demo(args: argparse.Namespace) -> int:
    from app.demo import run_demo

    return run_demo(keep=args.keep, data_dir=Path(args.data_dir) if args.data_dir else None)


# ---------------------------------------------------------------- parser

def build_parser() -> argparse.ArgumentParser:
    ap = argparse.ArgumentParser(prog="veriros", description="VeriROS CA: admission certificates for ROS 2 missions",
                                 epilog=EXIT_CODES_HELP, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--version", action="version", version=f"veriros {app_pkg.__version__}")
    sub = ap.add_subparsers(dest="command", required=True, metavar="COMMAND")

    p = sub.add_parser("serve", help="run the HTTP service (applies migrations, creates the key on first start)")
    _data_dir_arg(p)
    p.add_argument("--host", default="127.0.0.1", help="address to bind (default 127.0.0.1)")
    p.add_argument("--port", type=int, default=8080, help="port (default 8080)")
    p.add_argument("--no-worker", action="store_true", help="do not start the policy worker process")
    p.add_argument("--log-level", default="info", choices=["critical", "error", "warning", "info", "debug"])
    p.add_argument("--tls-cert", help="PEM certificate (chain) to serve HTTPS directly")
    p.add_argument("--tls-key", help="PEM private key for --tls-cert")
    p.add_argument("--max-connections", type=int, default=1000,
                   help="open connections beyond this get 503 and are closed (default 1000)")
    p.add_argument("--head-timeout-s", type=float, default=10.0,
                   help="seconds a connection may take to send a request's headers (default 10)")
    p.add_argument("--accept-rollback", action="store_true",
                   help="start although the database is behind the signed high-water mark (a deliberate "
                        "restore of an older copy); the mark is re-based on the database")
    p.set_defaults(func=cmd_serve)

    client.register(sub)  # admit, verify, cert, repair, revocations
    setup.register(sub)  # init, backup, restore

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
    p.add_argument("--expires-in", metavar="DURATION", help="lifetime like 90s, 15m, 12h, 30d, 2w (default: never)")
    p.add_argument("--out", help="write the token to this file (mode 600) instead of stdout, for --token-file")
    _data_dir_arg(p)
    p.set_defaults(func=cmd_token_create)
    p = tok.add_parser("list", help="list tokens (ids and roles; secrets are never stored)")
    p.add_argument("--json", action="store_true", help="print {\"tokens\": [...]} as JSON")
    _data_dir_arg(p)
    p.set_defaults(func=cmd_token_list)
    p = tok.add_parser("revoke", help="revoke a token by id or whole token; refused at once")
    p.add_argument("token_id", metavar="ID_OR_TOKEN", help="tk_... id, or the whole token (never printed back)")
    _data_dir_arg(p)
    p.set_defaults(func=cmd_token_revoke)

    p = sub.add_parser("worker", help="run the policy worker alone (one is active per database)")  # issue 3
    _data_dir_arg(p)
    migrate_cli.db_url_arg(p)
    p.set_defaults(func=cmd_worker)
    led = sub.add_parser("ledger", help="the evidence ledger").add_subparsers(dest="ledger_cmd", required=True,
                                                                            metavar="ACTION")
    p = led.add_parser("verify", help="recompute the hash chain (local --data-dir, or --server URL); exit 4 if broken")
    _data_dir_arg(p)
    migrate_cli.db_url_arg(p)
    client_args(p, data_dir=False)
    p.set_defaults(func=cmd_ledger_verify)
    client.register_ledger(led)  # remote ledger head / entries

    p = sub.add_parser("extract", help="derive an admission request from a Nav2 waypoint list and robot limits")
    from app import extract as _extract  # issue 4; the module imports yaml/rosbags only when it runs

    _extract.add_arguments(p)
    _data_dir_arg(p)
    p.set_defaults(func=_extract.cmd_extract)

    from app.transparency.cli import register as register_transparency  # witness serve|key, log verify
    register_transparency(sub)
    from app.transparency.logcli import register as register_log_key  # log key
    register_log_key(sub)

    p = sub.add_parser("demo", help="run the paper's cases A, B, C end to end on a temporary service")
    p.add_argument("--keep", action="store_true", help="keep the temporary data directory")
    p.add_argument("--data-dir", default=None,
                   help="run on this (new or empty) data directory and keep it, instead of a temporary one")
    p.set_defaults(func=cmd_demo)
    migrate_cli.register(sub)
    return ap


def main(argv: list[str] | None = None) -> int:
    from sqlalchemy.exc import OperationalError

    from app.datadir import UnsafeDataDir

    args = build_parser().parse_args(argv)
    handler: Handler = args.func
    from app.config import SettingsError

    try:
        return handler(args)
    except NoDatabase as exc:
        return _err(str(exc))
    except SettingsError as exc:
        return _err(str(exc))
    except CommandError as exc:
        return client.exit_for_error(exc)
    except SchemaNotAtHead as exc:
        return _err(exc.message)
    except UnsafeDataDir as exc:
        return _err(exc.message)
    except OperationalError as exc:  # the database cannot be opened (server down, wrong URL, no such database)
        return _err(f"cannot use the database: {str(exc.orig).strip().splitlines()[0]}")
    except KeyboardInterrupt:
        return 130
    except BrokenPipeError:
        # `veriros admit ... | head -1`: the reader left; the command itself already succeeded.
        os.dup2(os.open(os.devnull, os.O_WRONLY), sys.stdout.fileno())
        return 0


if __name__ == "__main__":
    sys.exit(main())
