"""CPU seconds of a server process (and of the processes it started), read from /proc.

On a shared, loaded machine requests per second and round trips swing with outside load; the CPU a server
spends per request or per admission is what the code costs, so the benchmarks print it beside them.
"""

from __future__ import annotations

import os
from pathlib import Path

_TICK = os.sysconf("SC_CLK_TCK")


def _stat(pid: int) -> list[str]:
    # fields after the command name, which may hold spaces and parentheses
    return Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()


def process_cpu(pid: int) -> float:
    """User + system CPU seconds of process `pid` so far."""
    f = _stat(pid)
    return (int(f[11]) + int(f[12])) / _TICK


def descendants_cpu(pid: int) -> float:
    """User + system CPU seconds so far of the live processes below `pid` (its children, theirs, ...)."""
    children: dict[int, list[int]] = {}
    for entry in os.listdir("/proc"):
        if entry.isdigit():
            try:
                children.setdefault(int(_stat(int(entry))[1]), []).append(int(entry))
            except (OSError, IndexError):
                pass  # gone meanwhile
    total, stack = 0.0, list(children.get(pid, []))
    while stack:
        p = stack.pop()
        try:
            total += process_cpu(p)
        except OSError:
            continue
        stack.extend(children.get(p, []))
    return total
