"""`veriros log key`: print the transparency log's verifier key (SPEC §13), as `GET /v1/log/key` serves it."""

from __future__ import annotations

import argparse
import os
import sys
from pathlib import Path
from typing import Any


def cmd_log_key(args: argparse.Namespace) -> int:
    """Print `<origin>+<key id>+<base64(0x01 || key)>`; create the key only where a CA already keeps its data."""
    from app.config import Settings
    from app.transparency.logkey import LogKeyError, key_path, load_or_create

    settings = Settings(data_dir=Path(args.data_dir)) if args.data_dir else Settings()
    data_dir = settings.data_dir
    if not key_path(data_dir).exists() and not (data_dir / "veriros.db").exists() and settings.db_url is None:
        # A mistyped --data-dir must not mint a new log identity that looks like the CA's.
        print(f"veriros: no CA data in {data_dir.resolve()}: is --data-dir (or $VERIROS_DATA_DIR) the directory "
              "`veriros serve` uses?", file=sys.stderr)
        return 1
    try:
        signer = load_or_create(data_dir, settings.log_origin)
    except LogKeyError as exc:
        print(f"veriros: {exc.message}", file=sys.stderr)
        return 1
    print(signer.verifier.vkey)
    return 0


def register(subparsers: Any) -> None:
    """Add `log key` to the shared `veriros log` group."""
    from app.transparency.cli import log_actions

    p = log_actions(subparsers).add_parser("key", help="print the transparency log's verifier key")
    p.add_argument("--data-dir", default=os.environ.get("VERIROS_DATA_DIR"),
                   help="data directory (default: $VERIROS_DATA_DIR, else ./veriros-data)")
    p.set_defaults(func=cmd_log_key)
