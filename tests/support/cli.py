"""`veriros` commands run in this process: the `app.cli.main` the console script calls, without a second
interpreter that imports the app first (about a second of CPU per command, dozens of commands per run).

Tests of the console script itself (exit codes through `sys.exit`, settings refused before the app is
imported, `--version`) still run `veriros` as a process.
"""

from __future__ import annotations

import io
import os
import subprocess
from collections.abc import Mapping
from contextlib import redirect_stderr, redirect_stdout
from typing import Any
from unittest import mock

from sqlalchemy.engine import Engine

from app import db
from app.cli import main


def run_cli(*args: str, env: Mapping[str, str] | None = None) -> subprocess.CompletedProcess[str]:
    """`veriros ARGS` with `env` as the whole environment (default: this one), as a finished process."""
    out, err = io.StringIO(), io.StringIO()
    engines: list[Engine] = []
    make_engine = db.make_engine

    def recorded(*a: Any, **kw: Any) -> Engine:
        engine = make_engine(*a, **kw)
        engines.append(engine)
        return engine

    with mock.patch.dict(os.environ, dict(env) if env is not None else dict(os.environ), clear=True), \
            mock.patch.object(db, "make_engine", recorded), redirect_stdout(out), redirect_stderr(err):
        try:
            code = main(list(args))
        except SystemExit as exc:  # argparse: usage errors (2) and --help/--version (0)
            code = exc.code if isinstance(exc.code, int) else 0 if exc.code is None else 1
        finally:
            # A command's process exit closes its database connections. Here they would outlive it, and SQLite
            # shares one WAL index per file within a process: a later command on a database file replaced in
            # the meantime (a restored copy) would read and write through the stale one.
            for engine in engines:
                engine.dispose()
    return subprocess.CompletedProcess(["veriros", *args], code, out.getvalue(), err.getvalue())
