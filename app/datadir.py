"""The data directory's permissions: 0700 and 0600 whatever the umask; refuse one others may write.

Anyone who can write the data directory can swap the keys directory or the database under the CA, and
anyone who can read it can read the ledger and the token hashes. So the directory is created 0700, the
SQLite database file is created 0600 *before* SQLite opens it (SQLite gives its -wal and -shm files the
database file's mode), looser read bits on an existing directory or database are tightened (with a
warning), and a directory writable by group or others, or owned by another user, is refused.
"""

from __future__ import annotations

import logging
import os
import stat
from pathlib import Path

from sqlalchemy.engine import make_url

from app.errors import StorageUnavailable

log = logging.getLogger("veriros.datadir")

DB_SUFFIXES = ("", "-wal", "-shm", "-journal")


class UnsafeDataDir(StorageUnavailable):
    """The data directory or a file in it is open to other users, or not ours."""

    code = "unsafe_data_dir"


def sqlite_path(url: str) -> Path | None:
    """The file of a SQLite URL (None for another database or an in-memory one)."""
    u = make_url(url)
    if not u.drivername.startswith("sqlite") or not u.database or u.database == ":memory:":
        return None
    return Path(u.database)


def _check_dir(path: Path) -> None:
    st = os.stat(path)
    if st.st_uid != os.geteuid():
        raise UnsafeDataDir(f"{path} belongs to uid {st.st_uid}, not to the user running the CA "
                            f"(uid {os.geteuid()}): run the CA as its owner or `chown` it")
    if stat.S_IMODE(st.st_mode) & 0o022:
        raise UnsafeDataDir(f"{path} is writable by group or others (mode {stat.S_IMODE(st.st_mode):o}): another "
                            f"local user could replace its keys or database. Check nothing was changed, then "
                            f"`chmod 700 {path}`")
    if stat.S_IMODE(st.st_mode) != 0o700:
        log.warning("%s was mode %o; tightened to 0700", path, stat.S_IMODE(st.st_mode))
        os.chmod(path, 0o700)


def prepare(data_dir: Path, database_url: str | None = None) -> None:
    """Create or check the data directory and the database files' modes (see the module docstring)."""
    data_dir = Path(data_dir)
    if not data_dir.exists():
        data_dir.mkdir(mode=0o700, parents=True)
        os.chmod(data_dir, 0o700)  # mkdir honours the umask
    _check_dir(data_dir)
    keys = data_dir / "keys"
    if keys.exists():
        _check_dir(keys)
    db = sqlite_path(database_url) if database_url else None
    if db is None:
        return
    if not db.exists():
        db.parent.mkdir(mode=0o700, parents=True, exist_ok=True)
        fd = os.open(db, os.O_WRONLY | os.O_CREAT | os.O_EXCL | os.O_NOFOLLOW, 0o600)
        os.fchmod(fd, 0o600)
        os.close(fd)
    for suffix in DB_SUFFIXES:
        f = Path(f"{db}{suffix}")
        try:
            st = os.stat(f)
        except FileNotFoundError:
            continue
        if stat.S_IMODE(st.st_mode) & 0o077:
            log.warning("%s was mode %o; tightened to 0600", f, stat.S_IMODE(st.st_mode))
            os.chmod(f, 0o600)
