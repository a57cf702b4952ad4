"""`veriros db copy`: move a CA's database from its SQLite data directory to PostgreSQL (SPEC §16).

The target must be empty (a fresh database, or one that only `veriros migrate` has touched); it is migrated
to head first, so both sides have the schema this version uses. Every table is copied row by row in
primary-key order (the ledger in seq order, so the target's insert trigger sees each entry extend the chain)
inside ONE transaction on the target: a failure leaves it as empty as it was, and the copy can be re-run.
Then the copy is checked the way `veriros ledger verify` checks a database (the whole chain recomputed),
and its head and row counts are compared with the source's.

Stop the server before copying: the copy is a consistent snapshot of the source, so anything a running
server appends after the snapshot would stay behind in SQLite.
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import tempfile
from datetime import datetime, timezone
from pathlib import Path
from typing import Any

from app.commands.common import EXIT_OK, EXIT_VERIFY_FAILED, CommandError

DB_FILE = "veriros.db"
CHUNK = 1000  # rows per INSERT batch: bounded memory for a ledger of millions of entries
SKIP_TABLES = {"alembic_version"}


def _shown(url: str) -> str:
    """The URL as it may be printed: never the password."""
    from sqlalchemy.engine import make_url

    return make_url(url).render_as_string(hide_password=True)


def _source_url(args: argparse.Namespace) -> str:
    """The data directory's own SQLite file; VERIROS_DB_URL is ignored here (it may already name the target)."""
    data_dir = Path(args.data_dir or os.environ.get("VERIROS_DATA_DIR") or "veriros-data")
    db = data_dir / DB_FILE
    if not db.is_file():
        raise CommandError(f"no database in {data_dir.resolve()}: is --data-dir (or $VERIROS_DATA_DIR) the "
                           "directory `veriros serve` uses?")
    return f"sqlite:///{db.resolve()}"


def _check_target_url(source: str, target: str) -> None:
    from sqlalchemy.engine import make_url
    from sqlalchemy.exc import ArgumentError

    try:
        u = make_url(target)  # ValueError for a malformed port
    except (ArgumentError, ValueError):
        # Not echoed: a malformed URL may still hold a password.
        raise CommandError("--to-db-url is not a database URL (postgresql+psycopg://USER@HOST/DB)", 2) from None
    if u.drivername.startswith("sqlite"):
        if not u.database or u.database == ":memory:":
            raise CommandError("--to-db-url: an in-memory database would vanish with this command", 2)
        if Path(u.database).resolve() == Path(make_url(source).database or "").resolve():
            raise CommandError("--to-db-url names the source database itself", 2)
    elif not u.drivername.startswith("postgresql"):
        raise CommandError(f"--to-db-url: unsupported database {u.drivername!r}; give postgresql+psycopg://...", 2)


def _connect_error(url: str, exc: Exception) -> CommandError:
    first = str(getattr(exc, "orig", exc)).strip().splitlines()
    return CommandError(f"cannot use {_shown(url)}: {first[0] if first else type(exc).__name__}")


def _counts(conn: Any, names: list[str]) -> dict[str, int]:
    from sqlalchemy import column, func, select, table

    return {n: int(conn.execute(select(func.count()).select_from(table(n, column("x")))).scalar_one())
            for n in names}


def _seed_counts() -> dict[str, int]:
    """Rows a freshly migrated database holds (the migrations seed some, e.g. the worker's cursor row)."""
    from sqlalchemy import create_engine, inspect

    from app.db import upgrade

    with tempfile.TemporaryDirectory(prefix="veriros-dbcopy-") as tmp:
        url = f"sqlite:///{Path(tmp) / 'fresh.db'}"
        upgrade(url)
        engine = create_engine(url)
        try:
            with engine.connect() as conn:
                names = [n for n in inspect(conn).get_table_names() if n not in SKIP_TABLES]
                return _counts(conn, names)
        finally:
            engine.dispose()


def _refuse_non_empty(conn: Any, seeds: dict[str, int], target: str) -> None:
    from sqlalchemy import inspect

    present = [n for n in inspect(conn).get_table_names() if n not in SKIP_TABLES]
    foreign = sorted(n for n in present if n not in seeds)
    if foreign:
        raise CommandError(f"{_shown(target)} is not empty: it holds tables this CA does not use "
                           f"({', '.join(foreign[:5])}); copy into a new, empty database")
    full = {n: c for n, c in _counts(conn, present).items() if c > seeds.get(n, 0)}
    if full:
        listed = ", ".join(f"{n} ({c} rows)" for n, c in sorted(full.items()))
        raise CommandError(f"{_shown(target)} is not empty: {listed}; copy into a new, empty database "
                           "(nothing was changed)")


def _copy_tables(src: Any, dst: Any, seeds: dict[str, int]) -> dict[str, int]:
    """Copy every table of the source into the (migrated, empty) target, in one transaction of `dst`."""
    from sqlalchemy import DateTime, MetaData, insert, select

    smeta, dmeta = MetaData(), MetaData()
    smeta.reflect(bind=src)
    dmeta.reflect(bind=dst)
    copied: dict[str, int] = {}
    for table in dmeta.sorted_tables:  # parents before children, should foreign keys ever appear
        if table.name in SKIP_TABLES:
            continue
        source = smeta.tables.get(table.name)
        if source is None:
            raise CommandError(f"the source has no table {table.name}: both databases must be at head")
        missing = sorted(set(source.columns.keys()) - set(table.columns.keys()))
        if missing:
            raise CommandError(f"{table.name}: the target lacks column(s) {', '.join(missing)}: both databases "
                               "must be at head")
        if seeds.get(table.name):
            dst.execute(table.delete())  # the migration's seed row is replaced by the source's own
        keys = list(source.primary_key.columns) or list(source.columns)
        # SQLite keeps the CA's timestamps as naive UTC text; a TIMESTAMPTZ column must be told they are UTC
        # (else PostgreSQL reads them in the session's time zone).
        aware = [c.name for c in table.columns if isinstance(c.type, DateTime) and c.type.timezone]
        rows = src.execution_options(yield_per=CHUNK).execute(select(source).order_by(*keys))
        n = 0
        for part in rows.partitions(CHUNK):
            batch = [dict(r._mapping) for r in part]
            for row in batch:
                for name in aware:
                    v = row.get(name)
                    if isinstance(v, datetime) and v.tzinfo is None:
                        row[name] = v.replace(tzinfo=timezone.utc)
            dst.execute(insert(table), batch)
            n += len(batch)
        copied[table.name] = n
        if dst.dialect.name == "postgresql":
            _advance_sequences(dst, table)
    return copied


def _advance_sequences(conn: Any, table: Any) -> None:
    """Rows came with their own ids; a serial/identity column's sequence must continue after the largest."""
    from sqlalchemy import text

    for col in table.primary_key.columns:
        seq = conn.execute(text("SELECT pg_get_serial_sequence(:t, :c)"), {"t": table.name, "c": col.name}).scalar()
        if seq:
            conn.execute(text(f'SELECT setval(:s, COALESCE((SELECT MAX("{col.name}") FROM "{table.name}"), 0) + 1, '
                              "false)"), {"s": seq})


def copy_database(source: str, target: str) -> dict[str, Any]:
    """Migrate `target`, refuse it unless empty, copy `source` into it, verify; the report as a dict."""
    from sqlalchemy.exc import DBAPIError, OperationalError

    from app.db import make_engine, require_head, upgrade

    require_head(source)  # a copy at an older schema would be migrated twice over; `veriros migrate` first
    seeds = _seed_counts()
    try:
        # The CA's own write engine: its sessions' settings (UTC), and the write lock (PostgreSQL's advisory
        # lock, SQLite's BEGIN IMMEDIATE) held for the whole copy, so no server started meanwhile interleaves.
        dst_engine = make_engine(target)
    except ImportError as exc:
        raise CommandError(f"no driver for {_shown(target)} ({exc.name} is not installed)") from None
    try:
        try:
            with dst_engine.connect() as conn:
                _refuse_non_empty(conn, seeds, target)  # before migrating: never alter someone else's database
        except OperationalError as exc:
            raise _connect_error(target, exc) from None
        try:
            upgrade(target)
        except DBAPIError as exc:
            raise CommandError(f"migrating {_shown(target)} to head failed: "
                               f"{str(exc.orig).strip().splitlines()[0]}") from None
        src_engine = make_engine(source, begin="DEFERRED")
        try:
            with src_engine.connect() as src, dst_engine.begin() as dst:
                with src.begin():  # one read snapshot of the source for every table
                    _refuse_non_empty(dst, seeds, target)
                    copied = _copy_tables(src, dst, seeds)
                    # Checked before COMMIT, against the same source snapshot: a copy that does not verify is
                    # rolled back, so the target is never left holding a ledger known to be bad.
                    report = _check_copy(src, dst, copied, target)
                    if not report["ok"]:
                        raise _CopyRejected(report)
        except _CopyRejected as rejected:
            return rejected.report
        except DBAPIError as exc:
            raise CommandError(f"copy into {_shown(target)} failed and was rolled back (the target is as empty as "
                               f"before): {str(exc.orig).strip().splitlines()[0]}") from None
        finally:
            src_engine.dispose()
    finally:
        dst_engine.dispose()
    return report


class _CopyRejected(Exception):
    """The copy did not verify: roll it back and report why."""

    def __init__(self, report: dict[str, Any]) -> None:
        super().__init__("copy rejected")
        self.report = report


def _check_copy(src: Any, dst: Any, copied: dict[str, int], target: str) -> dict[str, Any]:
    """The copy's whole chain recomputed, its head and every table's row count compared with the source's."""
    from app.ledger import repository

    got = repository.verify(dst).to_dict()
    want_head, got_head = repository.head(src), repository.head(dst)
    tables = list(copied)
    source_counts, copy_counts = _counts(src, tables), _counts(dst, tables)
    same = source_counts == copy_counts and (got_head.seq, got_head.hash) == (want_head.seq, want_head.hash)
    return {"ok": bool(got["ok"]) and same, "target": _shown(target), "tables": copy_counts,
            "source_tables": source_counts, "kept": bool(got["ok"]) and same,
            "ledger": {"entries": got["entries"], "head_seq": got_head.seq, "head_hash": got_head.hash,
                       "verify": got, "source_head_seq": want_head.seq, "same_head_as_source": same}}


def cmd_db_copy(args: argparse.Namespace) -> int:
    source = _source_url(args)
    _check_target_url(source, args.to_db_url)
    report = copy_database(source, args.to_db_url)
    if args.json:
        print(json.dumps(report, sort_keys=True))
    led = report["ledger"]
    out = sys.stderr if args.json else sys.stdout
    if not report["ok"]:
        why = (f"ledger chain broken at seq {led['verify']['first_bad_seq']}" if not led["verify"]["ok"]
               else "the copy's head or row counts differ from the source's")
        print(f"veriros: the copy into {report['target']} failed its check and was rolled back (the target is "
              f"as empty as before): check FAILED: {why}", file=sys.stderr)
        return EXIT_VERIFY_FAILED
    rows = sum(report["tables"].values())
    print(f"copied {rows} rows in {len(report['tables'])} tables into {report['target']}; ledger verified on the "
          f"copy: {led['entries']} entries, head seq {led['head_seq']} hash {led['head_hash'][:16]}... as in the "
          f"source. Serve it with VERIROS_DB_URL=<that URL> and the same --data-dir (its keys stay there)",
          file=out)
    return EXIT_OK


def register(sub: Any) -> None:
    """`veriros db copy`."""
    db = sub.add_parser("db", help="the database: copy a SQLite data directory to PostgreSQL").add_subparsers(
        dest="db_cmd", required=True, metavar="ACTION")
    p = db.add_parser("copy", help="copy the data directory's SQLite database into an empty PostgreSQL database "
                                   "(migrated first), then verify the copy's ledger")
    p.add_argument("--data-dir", default=os.environ.get("VERIROS_DATA_DIR"),
                   help="data directory whose veriros.db is copied (default: $VERIROS_DATA_DIR, else ./veriros-data)")
    p.add_argument("--to-db-url", required=True, metavar="URL",
                   help="the empty target, e.g. postgresql+psycopg://veriros@db.example/veriros")
    p.add_argument("--json", action="store_true", help="print the copy's report as JSON on stdout")
    p.set_defaults(func=cmd_db_copy)
