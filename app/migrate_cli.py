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

    settings = load_settings(**settings_overrides(args))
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


def db_url_arg(p: argparse.ArgumentParser) -> None:
    """`--db-url`: the database to use instead of the data directory's SQLite file ($VERIROS_DB_URL)."""
    p.add_argument("--db-url", default=None, metavar="URL",
                   help="SQLAlchemy database URL, e.g. postgresql+psycopg://user@host/db (default: $VERIROS_DB_URL, "
                        "else <data-dir>/veriros.db)")


def settings_overrides(args: argparse.Namespace) -> dict[str, Any]:
    """The settings a command's --data-dir and --db-url name (the environment supplies the rest)."""
    out: dict[str, Any] = {}
    if getattr(args, "data_dir", None):
        out["data_dir"] = Path(args.data_dir)
    if getattr(args, "db_url", None):
        out["db_url"] = args.db_url
    return out


def register(sub: Any) -> None:
    """Add `migrate` to the `veriros` subcommands."""
    p = sub.add_parser("migrate", help="apply schema migrations to the data directory's database (serve does too)")
    p.add_argument("--data-dir", default=os.environ.get("VERIROS_DATA_DIR"), help="data directory (default: $VERIROS_DATA_DIR, else ./veriros-data)")
    db_url_arg(p)
    p.set_defaults(func=cmd_migrate)
