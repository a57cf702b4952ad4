"""`veriros migrate`: bring a data directory's database to the schema this version uses.

`veriros serve` migrates on start; the read-side commands (`ledger verify`, `token list`, `worker`) refuse a
database behind head and name this command instead of changing the schema themselves.
"""

from __future__ import annotations

import argparse
import os
import sys
from pathlib import Path
from typing import Any


def cmd_migrate(args: argparse.Namespace) -> int:
    """Apply every migration up to head; print the revision before and after."""
    from app.config import load_settings
    from app.db import current_revision, head_revision, upgrade

    settings = load_settings(data_dir=Path(args.data_dir)) if args.data_dir else load_settings()
    if settings.db_url is None and not (settings.data_dir / "veriros.db").exists():
        # SPEC §14: only init and serve create a CA; a mistyped --data-dir must not become one here.
        print(f"veriros: no database in {settings.data_dir.resolve()}: is --data-dir (or $VERIROS_DATA_DIR) the "
              "directory `veriros serve` uses? (`veriros init` creates a new CA)", file=sys.stderr)
        return 1
    before = current_revision(settings.database_url)
    upgrade(settings.database_url)
    after = head_revision()
    if before == after:
        print(f"database already at head ({after})")
    else:
        print(f"migrated the database from {before or 'empty'} to {after}")
    return 0


def register(sub: Any) -> None:
    """Add `migrate` to the `veriros` subcommands."""
    p = sub.add_parser("migrate", help="apply schema migrations to the data directory's database (serve does too)")
    p.add_argument("--data-dir", default=os.environ.get("VERIROS_DATA_DIR"), help="data directory (default: $VERIROS_DATA_DIR, else ./veriros-data)")
    p.set_defaults(func=cmd_migrate)
