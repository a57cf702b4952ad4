"""`veriros witness serve|key` and `veriros log verify` (SPEC §13): the checking side of the transparency log.

`register(subparsers)` adds the commands to the `veriros` parser. The `log` group is shared with the
producer side's `veriros log key`: whoever registers first creates it, and `log_actions(subparsers)` hands
every caller the same group to add its actions to.
"""

from __future__ import annotations

import argparse
import os
import sys
import weakref
from dataclasses import dataclass
from pathlib import Path
from typing import Any

# Keyed by the subparsers object itself, weakly: an `id()` key outlives its parser, and a later parser
# allocated at the same address would be handed the old group (argparse then refuses the duplicate action).
_LOG_GROUPS: weakref.WeakKeyDictionary[Any, Any] = weakref.WeakKeyDictionary()


def log_actions(subparsers: Any) -> Any:
    """The `veriros log ACTION` subparsers, created on first use (one group per top-level parser)."""
    group = _LOG_GROUPS.get(subparsers)
    if group is None:
        parser = subparsers.add_parser("log", help="the transparency log: its key, and a monitor that audits it")
        group = parser.add_subparsers(dest="log_cmd", required=True, metavar="ACTION")
        _LOG_GROUPS[subparsers] = group
    return group


def _err(msg: str, code: int = 1) -> int:
    print(f"veriros: {msg}", file=sys.stderr)
    return code


def read_key_arg(value: str) -> str:
    """A verifier key given on the command line, or the path of a file holding one (`veriros log key > F`)."""
    if "+" not in value and Path(value).is_file():
        return Path(value).read_text(encoding="utf-8").strip()
    return value.strip()


# ---------------------------------------------------------------------------------------------------- witness


def cmd_witness_serve(args: argparse.Namespace) -> int:
    import logging

    from app.transparency.witness import WitnessError, parse_log_key, serve

    logging.basicConfig(level=logging.INFO, format="%(asctime)s %(levelname)s %(name)s: %(message)s")
    try:
        keys = [parse_log_key(read_key_arg(k)) for k in args.log_key]
        serve(Path(args.data_dir), args.port, keys, host=args.host, name=args.name, log_level=args.log_level)
    except WitnessError as exc:
        return _err(exc.message)
    except OSError as exc:
        return _err(f"cannot read a --log-key file: {exc.strerror}")
    return 0


def cmd_witness_key(args: argparse.Namespace) -> int:
    from app.transparency.witness import WitnessError, load_or_create_key

    try:
        signer = load_or_create_key(Path(args.data_dir), args.name)
    except WitnessError as exc:
        return _err(exc.message)
    print(signer.verifier.vkey)
    return 0


# ---------------------------------------------------------------------------------------------------- monitor


def _token(args: argparse.Namespace) -> str | None:
    if args.token_file:
        return Path(args.token_file).read_text(encoding="utf-8").strip() or None
    return args.token or os.environ.get("VERIROS_TOKEN") or None


def cmd_log_verify(args: argparse.Namespace) -> int:
    """Audit the log; exit 0 when everything holds, 4 naming the first bad entry, 1 when it could not run."""
    import json

    from app.transparency.monitor import (
        LogClient,
        Monitor,
        MonitorError,
        MonitorOptions,
        MonitorState,
        parse_log_key,
        parse_witness_key,
    )

    try:
        token = _token(args)
        options = MonitorOptions(
            log_key=parse_log_key(read_key_arg(args.log_key)) if args.log_key else None,
            witnesses=[parse_witness_key(read_key_arg(w)) for w in args.witness],
            min_witnesses=args.min_witnesses,
            from_checkpoint=Path(args.from_checkpoint).read_text(encoding="utf-8") if args.from_checkpoint else None,
            replay=not args.no_replay)
        if options.min_witnesses > len(options.witnesses):
            return _err(f"--min-witnesses {options.min_witnesses} needs at least that many --witness keys", 2)
        state_path = Path(args.state) if args.state else None
        state = MonitorState.load(state_path) if state_path else None
        client = LogClient(args.server, token=token)
        try:
            result, new_state = Monitor(client, options).run(state)
        finally:
            client.close()
        if new_state is not None and state_path is not None:
            new_state.save(state_path)
    except MonitorError as exc:
        return _err(exc.message)
    except OSError as exc:
        return _err(f"cannot read {exc.filename}: {exc.strerror}")
    for note in result.notes:
        print(f"veriros: note: {note}", file=sys.stderr)
    if args.json:
        print(json.dumps(result.to_dict()))
    elif result.ok:
        replay = result.replay
        policy = (f"; {replay['status_entries_confirmed']} status entries of {replay['certificates']} "
                  f"certificates re-derived from {replay['evidence']} evidence entries"
                  + (f" ({replay['pending_changes']} not yet written)" if replay["pending_changes"] else "")
                  if replay else "")
        grown = "" if result.previous_size is None else f", consistent with size {result.previous_size} seen before"
        print(f"OK: log {result.origin} size {result.size} root {result.root}{grown}; chain head "
              f"{result.chain_head}{policy}" + (f"; cosigned by {', '.join(result.witnesses)}"
                                                if result.witnesses else ""))
    else:
        where = f" at seq {result.first_bad_seq}" if result.first_bad_seq is not None else ""
        print(f"INCONSISTENT{where}: {result.problem}")
    return 0 if result.ok else 4


# ---------------------------------------------------------------------------------------------------- verify


def add_verify_arguments(p: argparse.ArgumentParser) -> None:
    """`veriros verify` options for the transparency-log proof a status document or certificate carries."""
    p.add_argument("--log-key", metavar="VKEY", help="check the document's log proof against this log key "
                   "(`veriros log key`, GET /v1/log/key), or a file holding it")
    p.add_argument("--witness", action="append", default=[], metavar="VKEY",
                   help="a witness's verifier key (or a file) whose cosignature counts; repeatable")
    p.add_argument("--min-witnesses", type=int, default=0, metavar="K",
                   help="require cosignatures from at least K of the --witness keys (default 0)")


@dataclass(frozen=True)
class LogProofCheck:
    """The outcome of checking a document's log proof: exit code (0, 2 usage, 1 error, 4 failed), what to tell
    the user (None when there is nothing to say), and the check's summary when it passed."""

    code: int
    message: str | None = None
    result: dict[str, Any] | None = None
    note: str | None = None


def verify_log_proof(args: argparse.Namespace, summary: dict[str, Any], text: str | None = None) -> LogProofCheck:
    """The `log` proof of the document `veriros verify` just checked (`summary` with its `payload`), under
    `--log-key`, `--witness`, `--min-witnesses`. `text` is the file's content (read from `args.file` if None).
    Prints nothing, so any front end can report it its own way."""
    import json

    from app.errors import VerificationFailed
    from app.transparency.monitor import MonitorError, parse_log_key, parse_witness_key
    from app.transparency.offline import check_log

    if text is None:
        try:
            text = Path(args.file).read_text(encoding="utf-8")
        except (OSError, UnicodeDecodeError) as exc:
            return LogProofCheck(1, f"cannot read {args.file}: {exc}")
    doc: Any = None
    if text.lstrip().startswith("{"):
        try:
            doc = json.loads(text)
        except ValueError:
            doc = None
    raw_payload = summary.get("payload")
    payload: dict[str, Any] = raw_payload if isinstance(raw_payload, dict) else {}
    outer = None
    if isinstance(doc, dict):
        outer = doc.get("log")
        if outer is None and isinstance(doc.get("certificate"), dict):
            outer = doc["certificate"].get("log")
    log = payload.get("log")
    if log is not None and outer is not None and outer != log:
        # Readers look at the JSON beside the signature: a copy that differs from the signed one is a forgery.
        return LogProofCheck(4, f"the log proof in {args.file} differs from the one inside the signed document")
    if log is None:
        log = outer
    if not args.log_key:
        if args.witness or args.min_witnesses:
            return LogProofCheck(2, "--witness and --min-witnesses need --log-key")
        return LogProofCheck(0, note="the log proof was not checked; give --log-key" if log is not None else None)
    if args.min_witnesses > len(args.witness):
        return LogProofCheck(2, f"--min-witnesses {args.min_witnesses} needs at least that many --witness keys")
    try:
        log_key = parse_log_key(read_key_arg(args.log_key))
        witnesses = [parse_witness_key(read_key_arg(w)) for w in args.witness]
    except MonitorError as exc:
        return LogProofCheck(1, exc.message)
    except OSError as exc:
        return LogProofCheck(1, f"cannot read {exc.filename}: {exc.strerror}")
    kind = summary.get("kind")
    if kind not in ("status", "certificate"):
        return LogProofCheck(2, f"a {kind} carries no log proof; --log-key applies to status documents and "
                                "certificates")
    if log is None:
        return LogProofCheck(4, f"{args.file} carries no log proof (--log-key was given)")
    try:
        if kind == "status":
            result = check_log(log, log_key, witnesses=witnesses, min_witnesses=args.min_witnesses,
                               certificate_id=payload.get("certificate_id"), status=payload)
        else:
            jws = None
            if isinstance(doc, dict):
                jws = doc.get("jws") or (doc.get("certificate") or {}).get("jws")
            result = check_log(log, log_key, witnesses=witnesses, min_witnesses=args.min_witnesses,
                               certificate_id=summary.get("certificate_id"), certificate_jws=jws)
    except VerificationFailed as exc:
        return LogProofCheck(4, exc.message)
    return LogProofCheck(0, result=result)


def check_verify_log(args: argparse.Namespace, text: str, summary: dict[str, Any]) -> int:
    """`verify_log_proof` for the plain-text `veriros verify`: prints INVALID or the error, adds `log` to the
    summary when the proof holds; returns the exit code."""
    check = verify_log_proof(args, summary, text)
    if check.note:
        print(f"veriros: note: {check.note}", file=sys.stderr)
    if check.code == 4:
        print(f"INVALID: {check.message}")
    elif check.code:
        return _err(check.message or "the log proof could not be checked", check.code)
    if check.result is not None:
        summary["log"] = check.result
    return check.code


# ---------------------------------------------------------------------------------------------------- register


def register(subparsers: Any) -> None:
    """Add `witness serve|key` and `log verify` to the `veriros` parser."""
    witness = subparsers.add_parser("witness", help="run a transparency-log witness (C2SP tlog-witness)")
    actions = witness.add_subparsers(dest="witness_cmd", required=True, metavar="ACTION")

    p = actions.add_parser("serve", help="cosign the checkpoints of the given logs while they stay consistent")
    p.add_argument("--data-dir", required=True, help="the witness's own directory (key and state)")
    p.add_argument("--port", type=int, required=True, help="port to listen on")
    p.add_argument("--host", default="127.0.0.1", help="address to bind (default 127.0.0.1)")
    p.add_argument("--log-key", action="append", required=True, metavar="VKEY",
                   help="a log's verifier key (`veriros log key`), or a file holding it; repeat for more logs")
    p.add_argument("--name", help="the witness key's name when the key is created (default veriros-witness/<id>)")
    p.add_argument("--log-level", default="info", choices=["critical", "error", "warning", "info", "debug"])
    p.set_defaults(func=cmd_witness_serve)

    p = actions.add_parser("key", help="print the witness's verifier key (created on first use)")
    p.add_argument("--data-dir", required=True, help="the witness's own directory")
    p.add_argument("--name", help="the key's name when it is created (default veriros-witness/<id>)")
    p.set_defaults(func=cmd_witness_key)

    p = log_actions(subparsers).add_parser(
        "verify", help="audit the log: signatures, root, tiles, chain, consistency, and every status decision",
        description="Read the log's checkpoint, hash tiles and entry bundles, recompute the Merkle root and the "
                    "ledger chain, check consistency with the checkpoint seen last (--state) and replay the "
                    "policy rules over the evidence. Exit 0 when all holds, 4 naming the first bad entry, "
                    "1 when the check could not run.")
    p.add_argument("--server", required=True, help="the CA's base URL")
    p.add_argument("--state", help="state file: pins the log key and remembers the last verified checkpoint")
    p.add_argument("--from-checkpoint", metavar="FILE", help="a checkpoint (signed note) the log must extend")
    p.add_argument("--log-key", metavar="VKEY", help="the log's verifier key, or a file holding it "
                   "(default: pinned in --state, else the key the server serves, trusted on first use)")
    p.add_argument("--witness", action="append", default=[], metavar="VKEY",
                   help="a witness's verifier key (or a file); repeatable")
    p.add_argument("--min-witnesses", type=int, default=0, metavar="K",
                   help="require cosignatures from at least K of the --witness keys (default 0)")
    p.add_argument("--token", help="an auditor token (or $VERIROS_TOKEN): certificates for the policy replay, "
                   "and the CA's stored chain to compare with")
    p.add_argument("--token-file", help="read the token from this file")
    p.add_argument("--no-replay", action="store_true", help="skip the policy replay (no token needed)")
    p.add_argument("--json", action="store_true", help="print the result as one JSON object")
    p.set_defaults(func=cmd_log_verify)
