"""Who holds the policy worker's lease, and whether that process is still alive.

The lease row stores the holder's identity and an expiry on the holder's wall clock. Two things made a dead
holder block its successors: the expiry is wall-clock time (a clock stepped back by 600 s made a dead
holder's lease look valid for 600 s more), and a crashed worker's own replacement on the same host waited
out the whole lease. So a worker may also take a lease over when

* the holder is a process on this host (same hostname, boot id and pid namespace) that no longer exists, or
  whose pid now belongs to a process started at another time (pid reuse); or
* the holder has not renewed it (the row did not change) for a whole lease period, measured on the
  candidate's own monotonic clock, whatever the wall clocks say.

Taking over is safe even if a holder was only slow: each worker's write transaction re-checks that it still
holds the lease (the fence), so a stale holder can never commit a pass.
"""

from __future__ import annotations

import os
import socket
import uuid
from dataclasses import dataclass
from pathlib import Path

from sqlalchemy.engine import Connection

from app.db import run


def _read(path: str) -> str | None:
    try:
        return Path(path).read_text().strip()
    except OSError:
        return None


def boot_id() -> str:
    """This boot of the host (Linux), or "-" when unknown."""
    return _read("/proc/sys/kernel/random/boot_id") or "-"


def pid_namespace() -> str:
    """This process's pid namespace (so two containers with one hostname do not judge each other's pids)."""
    try:
        return os.readlink("/proc/self/ns/pid").removeprefix("pid:").strip("[]")
    except OSError:
        return "-"


def start_time(pid: int) -> str | None:
    """The process's start time in clock ticks since boot (/proc/PID/stat field 22), None if it is gone."""
    stat = _read(f"/proc/{pid}/stat")
    if stat is None:
        return None
    fields = stat.rsplit(")", 1)[-1].split()  # the command name may hold spaces and parentheses
    return fields[19] if len(fields) > 19 else None


@dataclass(frozen=True)
class Holder:
    """A lease holder's identity: `host:pid:nonce:boot:pidns:start`."""

    host: str
    pid: int
    nonce: str
    boot: str
    pidns: str
    start: str

    def __str__(self) -> str:
        return f"{self.host}:{self.pid}:{self.nonce}:{self.boot}:{self.pidns}:{self.start}"

    @classmethod
    def parse(cls, text: str | None) -> Holder | None:
        """The identity in a lease row, or None for a holder written by an older version (or garbage)."""
        parts = (text or "").split(":")
        if len(parts) != 6 or not parts[1].isdigit():
            return None
        return cls(parts[0], int(parts[1]), parts[2], parts[3], parts[4], parts[5])


def this_process() -> Holder:
    """A fresh identity for a worker in this process."""
    pid = os.getpid()
    return Holder(socket.gethostname(), pid, uuid.uuid4().hex[:8], boot_id(), pid_namespace(),
                  start_time(pid) or "-")


def holder_is_dead(text: str | None) -> bool:
    """True only when the holder is provably a process of this host and boot that has exited."""
    h = Holder.parse(text)
    if h is None or "-" in (h.boot, h.pidns, h.start):
        return False
    if h.host != socket.gethostname() or h.boot != boot_id() or h.pidns != pid_namespace():
        return False
    return start_time(h.pid) != h.start


def lease_row(conn: Connection) -> tuple[str | None, float, str | None]:
    """(holder, lease_until, heartbeat_at) of the single lease row."""
    r = run(conn, "SELECT holder, lease_until, heartbeat_at FROM policy_worker WHERE id = 1").fetchone()
    assert r is not None, "migration 0002 seeds the lease row"
    return r[0], float(r[1]), r[2]


def take_over(conn: Connection, holder: str, previous: tuple[str | None, float, str | None], until: float,
              heartbeat: str) -> bool:
    """Replace `previous` (exactly as read) with `holder`; False if the row changed meanwhile."""
    cur = run(conn,
        "UPDATE policy_worker SET holder = ?, lease_until = ?, heartbeat_at = ? "
        "WHERE id = 1 AND holder IS NOT DISTINCT FROM ? AND lease_until = ? AND heartbeat_at IS NOT DISTINCT FROM ?",
        (holder, until, heartbeat, previous[0], previous[1], previous[2]))
    return bool(cur.rowcount == 1)
