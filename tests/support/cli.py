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
from unittest import mock

from app.cli import main


def run_cli(*args: str, env: Mapping[str, str] | None = None) -> subprocess.CompletedProcess[str]:
    """`veriros ARGS` with `env` as the whole environment (default: this one), as a finished process."""
    out, err = io.StringIO(), io.StringIO()
    with mock.patch.dict(os.environ, dict(env) if env is not None else dict(os.environ), clear=True), \
            redirect_stdout(out), redirect_stderr(err):
        try:
            code = main(list(args))
        except SystemExit as exc:  # argparse: usage errors (2) and --help/--version (0)
            code = exc.code if isinstance(exc.code, int) else 0 if exc.code is None else 1
    return subprocess.CompletedProcess(["veriros", *args], code, out.getvalue(), err.getvalue())
