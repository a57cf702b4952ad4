"""`config_sha256`: one hash over a robot's launch and parameter files, independent of their order (SPEC §9).

Definition (format `veriros-config/v1`):

1. Every argument that is a file contributes one entry named by its base name; every argument that is a
   directory contributes every regular file below it, named by its path relative to the directory's
   parent, with `/` separators (`config/nav2_params.yaml`). Hidden files and directories (names starting
   with `.`) are skipped.
2. Each entry is the line `<lowercase hex SHA-256 of the file's bytes>  <name>\n` (two spaces). Bytes are
   hashed as they are: no newline or encoding normalisation, so any edit changes the hash.
3. The lines are sorted (byte order of their UTF-8 encoding) and joined after the header line
   `veriros-config/v1\n`; `config_sha256` is the lowercase hex SHA-256 of that text.

Sorting makes the hash independent of the order the files are given in; including the names makes it
notice a parameter file swapped between two nodes; using base names (not absolute paths) makes it the same
on the fleet manager's machine and on the robot. The same name twice with different content is refused,
and the same file given twice counts once.
"""

from __future__ import annotations

import hashlib
from collections.abc import Iterable
from pathlib import Path

from veriros_bridge.errors import BridgeError

HEADER = "veriros-config/v1\n"


def _file_hash(path: Path) -> str:
    h = hashlib.sha256()
    try:
        with open(path, "rb") as f:
            for chunk in iter(lambda: f.read(1 << 20), b""):
                h.update(chunk)
    except OSError as exc:
        raise BridgeError(f"cannot read {path}: {exc.strerror}") from None
    return h.hexdigest()


def entries(paths: Iterable[Path | str]) -> list[tuple[str, str]]:
    """The sorted (name, sha256) entries of the given files and directories."""
    found: dict[str, str] = {}
    any_path = False
    for raw in paths:
        any_path = True
        p = Path(raw)
        if p.is_dir():
            items = [(f, f.relative_to(p.parent).as_posix()) for f in sorted(p.rglob("*"))
                     if f.is_file() and not any(part.startswith(".") for part in f.relative_to(p).parts)]
        elif p.is_file():
            items = [(p, p.name)]
        else:
            raise BridgeError(f"{p} is not a file or directory")
        for f, name in items:
            digest = _file_hash(f)
            if found.get(name, digest) != digest:
                raise BridgeError(f"two different files are both named {name!r}; hash them from their parent "
                                  "directory instead, so their names differ")
            found[name] = digest
    if not any_path:
        raise BridgeError("config-hash needs at least one file")
    if not found:
        raise BridgeError("the given directories hold no files")
    return sorted(found.items(), key=lambda e: f"{e[1]}  {e[0]}\n".encode())


def manifest(paths: Iterable[Path | str]) -> str:
    """The text whose SHA-256 is `config_sha256` (header + sorted entry lines)."""
    return HEADER + "".join(f"{digest}  {name}\n" for name, digest in entries(paths))


def config_sha256(paths: Iterable[Path | str]) -> str:
    """The order-independent hash of a robot's launch and parameter files (see the module docstring)."""
    return hashlib.sha256(manifest(paths).encode("utf-8")).hexdigest()
