"""`veriros witness serve|key` and `veriros log verify` (SPEC §13): the checking side of the transparency log.

`register(subparsers)` adds the commands to the `veriros` parser. The `log` group is shared with the
producer side's `veriros log key`: whoever registers first creates it, and `log_actions(subparsers)` hands
every caller the same group to add its actions to.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path
from typing import Any

_LOG_GROUPS: dict[int, Any] = {}


def log_actions(subparsers: Any) -> Any:
    """The `veriros log ACTION` subparsers, created on first use (one group per top-level parser)."""
    group = _LOG_GROUPS.get(id(subparsers))
    if group is None:
        parser = subparsers.add_parser("log", help="the transparency log: its key, and a monitor that audits it")
        group = parser.add_subparsers(dest="log_cmd", required=True, metavar="ACTION")
        _LOG_GROUPS[id(subparsers)] = group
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

    log_actions(subparsers)
