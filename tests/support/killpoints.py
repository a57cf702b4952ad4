"""Runs of one piece of code, each SIGKILLed at a different step, from one child that imports the app once.

Crash tests kill a writer just before its Nth file-system call or SQL statement, for every N. Starting a
Python that imports the app for each N was most of their time; instead one child imports it, then forks a
grandchild per N (the child runs no threads, so a fork is safe) and reports how each one ended.
"""

from __future__ import annotations

import json
import subprocess
import sys

_FORK_EACH = r"""
import json, os, sys

ARGS = json.loads(sys.argv[1])

def _fork_each(run):
    for arg in sys.argv[2:]:
        limit = int(arg)
        read, write = os.pipe()
        pid = os.fork()
        if pid == 0:
            os.close(read)
            os.write(write, str(run(limit)).encode())
            os._exit(0)
        os.close(write)
        with os.fdopen(read) as r:
            result = r.read() or "-"
        _, status = os.waitpid(pid, 0)
        print(limit, os.waitstatus_to_exitcode(status), result, flush=True)
"""


def fork_each(script: str, limits: list[int], *args: str) -> dict[int, tuple[int, str]]:
    """Run `script` (which defines `run(limit) -> result`, with `ARGS` = `args`) once per limit, each in a
    fresh fork: {limit: (exit code, printed result, "-" when it was killed before returning)}."""
    code = _FORK_EACH + script + "\n_fork_each(run)\n"
    out = subprocess.run([sys.executable, "-c", code, json.dumps(list(args)), *map(str, limits)],
                         capture_output=True, text=True, timeout=600)
    assert out.returncode == 0, out.stderr[-2000:]
    runs = {}
    for line in out.stdout.splitlines():
        limit, status, result = line.split(" ", 2)
        runs[int(limit)] = (int(status), result)
    assert sorted(runs) == sorted(limits), out.stderr[-2000:]
    return runs
