"""Set-up and data-directory commands: `veriros init`, `veriros backup`, `veriros restore` (SPEC §14).

A backup is a gzipped tar: `veriros.db` (a consistent online copy taken with SQLite's backup API, so a
running server keeps writing while it is made), every other file of the data directory (signing keys,
audit log, ...) and `MANIFEST.json` with each file's SHA-256. `restore` checks the manifest before it
writes anything and only into a directory that holds no database yet.
"""

from __future__ import annotations

import argparse
import hashlib
import io
import json
import os
import sqlite3
import sys
import tarfile
import tempfile
import time
from pathlib import Path
from typing import Any

import app as app_pkg
from app.commands.common import EXIT_OK, CommandError

DB_FILE = "veriros.db"
MANIFEST = "MANIFEST.json"
FORMAT = "veriros-backup/v1"
# Not copied: SQLite's own side files (the backup API copy replaces them), lock files and process logs.
SKIP_NAMES = {DB_FILE, DB_FILE + "-wal", DB_FILE + "-shm", DB_FILE + "-journal", ".lock", "serve.log"}


def _data_dir(args: argparse.Namespace) -> Path:
    from app.config import load_settings

    settings = load_settings(data_dir=Path(args.data_dir)) if args.data_dir else load_settings()
    if settings.db_url is not None and not settings.db_url.startswith("sqlite"):
        raise CommandError("backup/restore handle the embedded SQLite database only; back up "
                           f"{settings.db_url.split('://')[0]} with its own tools")
    return Path(settings.data_dir)


def cmd_init(args: argparse.Namespace) -> int:
    """Create a new CA: data directory (0700), database at the code's migrations, first signing key."""
    from app.certs.keys import KeyStore
    from app.config import load_settings
    from app.db import upgrade

    data_dir = _data_dir(args)
    settings = load_settings(data_dir=data_dir)
    if (data_dir / DB_FILE).exists():
        raise CommandError(f"{data_dir.resolve()} already holds a CA ({DB_FILE}); nothing changed")
    data_dir.mkdir(parents=True, exist_ok=True, mode=0o700)
    os.chmod(data_dir, 0o700)
    upgrade(settings.database_url)
    ks = KeyStore(data_dir)
    ks.ensure()
    kids = [k["kid"] for k in ks.jwks()["keys"]]
    print(f"initialised a new CA in {data_dir.resolve()}: database {DB_FILE}, signing key {kids[-1]}")
    print("next: `veriros token create --role admin --data-dir ...` and `veriros serve --data-dir ...`",
          file=sys.stderr)
    return EXIT_OK


def _sha256(path: Path) -> str:
    h = hashlib.sha256()
    with open(path, "rb") as f:
        for chunk in iter(lambda: f.read(1 << 20), b""):
            h.update(chunk)
    return h.hexdigest()


def _other_files(data_dir: Path) -> list[Path]:
    out = []
    for p in sorted(data_dir.rglob("*")):
        if p.is_file() and not p.is_symlink() and p.name not in SKIP_NAMES and not p.name.endswith(".tmp"):
            out.append(p)
    return out


def snapshot_database(db: Path, dest: Path) -> None:
    """A consistent copy of a live SQLite database (WAL included) via the backup API."""
    src = sqlite3.connect(f"file:{db}?mode=ro", uri=True, timeout=30)
    try:
        dst = sqlite3.connect(dest)
        try:
            src.backup(dst, pages=1024)
            dst.execute("PRAGMA journal_mode=DELETE")  # one self-contained file, no -wal beside it
        finally:
            dst.close()
    finally:
        src.close()


def cmd_backup(args: argparse.Namespace) -> int:
    """Write a backup of the data directory (online: the server may keep running)."""
    data_dir = _data_dir(args)
    db = data_dir / DB_FILE
    if not db.exists():
        raise CommandError(f"no database in {data_dir.resolve()}: is --data-dir (or $VERIROS_DATA_DIR) "
                           "the directory `veriros serve` uses?")
    out = Path(args.out)
    with tempfile.TemporaryDirectory(prefix="veriros-backup-") as tmp:
        copy = Path(tmp) / DB_FILE
        snapshot_database(db, copy)
        # Files after the database: a key created between the two steps is then included, and nothing in
        # the copied database can name a key the backup lacks (keys are never removed).
        files = {DB_FILE: copy, **{str(p.relative_to(data_dir)): p for p in _other_files(data_dir)}}
        manifest = {"format": FORMAT, "version": app_pkg.__version__,
                    "created_at": time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime()),
                    "files": {name: {"sha256": _sha256(p), "size": p.stat().st_size} for name, p in files.items()}}
        partial = out.with_name(out.name + ".partial")
        try:
            with tarfile.open(partial, "w:gz") as tar:
                data = json.dumps(manifest, indent=2, sort_keys=True).encode()
                info = tarfile.TarInfo(MANIFEST)
                info.size, info.mtime, info.mode = len(data), int(time.time()), 0o600
                tar.addfile(info, io.BytesIO(data))
                for name, p in files.items():
                    tar.add(p, arcname=name, recursive=False)
            os.chmod(partial, 0o600)  # it holds the private signing keys
            os.replace(partial, out)
        except OSError as exc:
            partial.unlink(missing_ok=True)
            raise CommandError(f"cannot write {out}: {exc.strerror}") from None
    print(f"backup of {data_dir.resolve()} written to {out} ({len(files)} files, mode 600: it holds the "
          "signing keys)")
    return EXIT_OK


def _safe_name(name: str) -> bool:
    parts = Path(name).parts
    return bool(parts) and not Path(name).is_absolute() and ".." not in parts


def cmd_restore(args: argparse.Namespace) -> int:
    """Restore a backup into a data directory that has no database yet; every file is checked first."""
    data_dir = _data_dir(args)
    if (data_dir / DB_FILE).exists():
        raise CommandError(f"{data_dir.resolve()} already holds a database; restore into a new directory")
    try:
        tar = tarfile.open(args.backup, "r:gz")
    except (OSError, tarfile.TarError) as exc:
        raise CommandError(f"cannot read backup {args.backup}: {exc}") from None
    with tar:
        try:
            manifest: dict[str, Any] = json.load(tar.extractfile(MANIFEST))  # type: ignore[arg-type]
        except (KeyError, ValueError, TypeError):
            raise CommandError(f"{args.backup} is not a veriros backup (no readable {MANIFEST})") from None
        if manifest.get("format") != FORMAT or not isinstance(manifest.get("files"), dict):
            raise CommandError(f"{args.backup}: unknown backup format {manifest.get('format')!r}")
        files: dict[str, Any] = manifest["files"]
        if DB_FILE not in files or not all(_safe_name(n) for n in files):
            raise CommandError(f"{args.backup}: the manifest lists no database or an unsafe path")
        contents: dict[str, bytes] = {}
        for name, meta in files.items():
            try:
                member = tar.getmember(name)
                f = tar.extractfile(member) if member.isfile() else None
            except KeyError:
                f = None
            if f is None:
                raise CommandError(f"{args.backup}: {name} is listed in the manifest but missing")
            data = f.read()
            if hashlib.sha256(data).hexdigest() != meta.get("sha256"):
                raise CommandError(f"{args.backup}: {name} does not match its SHA-256 in the manifest")
            contents[name] = data
    data_dir.mkdir(parents=True, exist_ok=True, mode=0o700)
    os.chmod(data_dir, 0o700)
    # The database last: until it exists, the directory is not a CA and a retry may start over.
    for name in sorted(contents, key=lambda n: n == DB_FILE):
        target = data_dir / name
        target.parent.mkdir(parents=True, exist_ok=True, mode=0o700)
        private = name.startswith("keys/") or name in ("audit.jsonl", DB_FILE)
        fd = os.open(target.with_name(target.name + ".tmp"), os.O_WRONLY | os.O_CREAT | os.O_TRUNC,
                     0o600 if private else 0o644)
        with os.fdopen(fd, "wb") as out:
            out.write(contents[name])
            out.flush()
            os.fsync(out.fileno())
        os.replace(target.with_name(target.name + ".tmp"), target)
    if (data_dir / "keys").is_dir():
        os.chmod(data_dir / "keys", 0o700)
    print(f"restored {len(contents)} files from {args.backup} into {data_dir.resolve()} (backup of "
          f"{manifest.get('created_at')}, veriros {manifest.get('version')}); check it with "
          f"`veriros ledger verify --data-dir {args.data_dir or data_dir}`")
    return EXIT_OK


def register(sub: Any) -> None:
    """init, backup, restore, db copy."""
    from app.commands import dbcopy

    data_help = "data directory (default: $VERIROS_DATA_DIR, else ./veriros-data)"
    p = sub.add_parser("init", help="create a new CA: data directory, database and signing key")
    p.add_argument("--data-dir", default=os.environ.get("VERIROS_DATA_DIR"), help=data_help)
    p.set_defaults(func=cmd_init)
    p = sub.add_parser("backup", help="online, consistent backup of the data directory (keys included)")
    p.add_argument("--data-dir", default=os.environ.get("VERIROS_DATA_DIR"), help=data_help)
    p.add_argument("--out", required=True, help="backup file to write (.tar.gz)")
    p.set_defaults(func=cmd_backup)
    p = sub.add_parser("restore", help="restore a backup into a new data directory")
    p.add_argument("backup", help="a file written by `veriros backup`")
    p.add_argument("--data-dir", default=os.environ.get("VERIROS_DATA_DIR"), help=data_help)
    p.set_defaults(func=cmd_restore)
    dbcopy.register(sub)
