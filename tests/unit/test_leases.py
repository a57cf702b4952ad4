"""Worker lease holders: a dead process on this host is recognised (pid gone or reused), a lease nobody
renews is taken over after one lease period on the candidate's monotonic clock, whatever the wall clock."""

from __future__ import annotations

import os
import socket
import subprocess
import sys
from dataclasses import replace
from datetime import datetime, timedelta, timezone
from pathlib import Path

from app import leases
from app.db import make_engine, upgrade
from app.policy.worker import PolicyWorker


class Mono:
    """A worker clock: wall time `offset_s` from the real one, and a monotonic reading moved by hand."""

    def __init__(self, offset_s: float = 0.0) -> None:
        self.t = 1000.0
        self.offset_s = offset_s

    def now(self) -> datetime:
        return datetime.now(timezone.utc) + timedelta(seconds=self.offset_s)

    def monotonic(self) -> float:
        return self.t


def test_this_process_is_alive_and_an_exited_child_is_dead() -> None:
    me = leases.this_process()
    assert leases.Holder.parse(str(me)) == me
    assert not leases.holder_is_dead(str(me))
    child = subprocess.Popen([sys.executable, "-c", "pass"])
    # The identity the child would have written, taken while it runs.
    start = None
    while start is None and child.poll() is None:
        start = leases.start_time(child.pid)
    child.wait(30)
    ghost = replace(me, pid=child.pid, start=start or "1")
    assert leases.holder_is_dead(str(ghost))


def test_a_reused_pid_is_dead_but_other_hosts_boots_and_old_formats_are_not_judged() -> None:
    me = leases.this_process()
    assert leases.holder_is_dead(str(replace(me, start="1")))  # same pid, another process's start time
    assert not leases.holder_is_dead(str(replace(me, pid=2**22 + 7, host=socket.gethostname() + "-other")))
    assert not leases.holder_is_dead(str(replace(me, pid=2**22 + 7, boot="another-boot")))
    assert not leases.holder_is_dead(str(replace(me, pid=2**22 + 7, pidns="1")))
    assert not leases.holder_is_dead(f"{socket.gethostname()}:{2**22 + 7}:abcd1234")  # older holder format
    assert not leases.holder_is_dead(None)


def engines(tmp_path: Path) -> tuple[object, object]:
    url = f"sqlite:///{tmp_path / 'veriros.db'}"
    upgrade(url)
    return make_engine(url), make_engine(url, begin="DEFERRED")


def test_a_standby_takes_over_after_a_wall_clock_step_back_within_one_lease_period(tmp_path: Path) -> None:
    engine, read = engines(tmp_path)
    holder_mono = Mono()
    holder = PolicyWorker(engine, read, lease_s=10, clock=holder_mono)  # type: ignore[arg-type]
    assert holder.ensure_lease()
    # The holder stops renewing (hung or on a host that died); the standby's wall clock is 600 s behind.
    mono = Mono(offset_s=-600)
    standby = PolicyWorker(engine, read, lease_s=10, clock=mono,  # type: ignore[arg-type]
                           holder="other-host:1:standby")
    assert not standby.ensure_lease()
    mono.t += 9.5
    assert not standby.ensure_lease()  # not a whole lease period yet
    mono.t += 0.5
    assert standby.ensure_lease() and standby.has_lease()
    # The old holder is fenced: its belief is on its own monotonic clock; when that clock says renew (a third
    # of the lease gone), the renewal is refused and it no longer believes it holds the lease.
    holder_mono.t += 4
    assert not holder.ensure_lease() and not holder.has_lease()


def test_a_renewing_holder_is_never_taken_over(tmp_path: Path) -> None:
    engine, read = engines(tmp_path)
    mono_a, mono_b = Mono(), Mono()
    a = PolicyWorker(engine, read, lease_s=9, clock=mono_a)  # type: ignore[arg-type]
    b = PolicyWorker(engine, read, lease_s=9, clock=mono_b, holder="other-host:1:b")  # type: ignore[arg-type]
    assert a.ensure_lease()
    for _ in range(10):
        mono_a.t += 3
        mono_b.t += 3
        assert a.ensure_lease()  # renews every third of the lease
        assert not b.ensure_lease()


KILLED_HOLDER = r"""
import os, signal, sys
from app.db import make_engine
from app.policy.worker import PolicyWorker
url = sys.argv[1]
w = PolicyWorker(make_engine(url), make_engine(url, begin="DEFERRED"), lease_s=3600)
assert w.ensure_lease()
print(w.holder, flush=True)
os.kill(os.getpid(), signal.SIGKILL)
"""


def test_a_killed_holder_on_this_host_is_replaced_at_once_despite_an_hour_of_lease(tmp_path: Path) -> None:
    engine, read = engines(tmp_path)
    url = f"sqlite:///{tmp_path / 'veriros.db'}"
    out = subprocess.run([sys.executable, "-c", KILLED_HOLDER, url], capture_output=True, text=True, timeout=60,
                         env={**os.environ})
    dead = out.stdout.strip()
    assert out.returncode < 0 and leases.Holder.parse(dead) is not None, out.stderr
    with engine.connect() as conn:  # type: ignore[attr-defined]
        assert leases.lease_row(conn)[0] == dead
    replacement = PolicyWorker(engine, read)  # type: ignore[arg-type]
    assert replacement.ensure_lease()
    with engine.connect() as conn:  # type: ignore[attr-defined]
        assert leases.lease_row(conn)[0] == replacement.holder
