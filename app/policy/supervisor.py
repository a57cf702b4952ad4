"""The policy worker as a child process of `veriros serve`, supervised and restarted (SPEC §7, §17).

The worker folds every evidence entry through the policy; inside the API process it competes with request
handling for the GIL and ingestion drops. So `serve` runs it in a child process (`python -m
app.policy.supervisor`) and supervises it:

- Lifeline: the child's stdin is the read end of a pipe whose write end only the parent holds. When the parent
  goes away for any reason (clean stop, SIGTERM, SIGKILL, a crash), the kernel closes that end, the child reads
  EOF, finishes its pass, releases the lease and exits. No orphan outlives `serve`.
- Restart: a child that exits while serve runs is started again after a backoff (0.5 s doubling to 30 s, reset
  once a child has run for a minute). Exactly-once application is the worker's own property (one write
  transaction per pass, the durable cursor, the lease), so a child killed mid-pass loses and duplicates nothing.
- Logs: the child's stderr is a pipe the parent reads line by line into its own `veriros.worker` logger, so
  the worker's lines land wherever serve's log goes.
- Freshness: after each committed append the API writes one byte into the lifeline (non-blocking; a full pipe
  already means "wake up"), which wakes the child at once; without it the child still polls the ledger head
  every `worker_poll_s` (20 ms by default). The API reads each status from the database, so a status the
  child commits is visible to the next request.
- Lifespan: `app.worker_process.attach` starts the child after the app's own start-up (which migrates the database) and stops it
  in the app's shutdown, before uvicorn re-raises SIGTERM/SIGINT and the process ends.
- Own session: the child does not get the terminal's Ctrl-C; serve stops it through the lifeline, so a child
  never exits (and gets restarted) in the moment before serve itself shuts down.
"""

from __future__ import annotations

import argparse
import logging
import os
import signal
import subprocess
import sys
import threading
import time
from collections.abc import Callable
from typing import IO, Any

log = logging.getLogger("veriros.worker")

BACKOFF_START_S = 0.5
BACKOFF_MAX_S = 30.0
HEALTHY_AFTER_S = 60.0
LEVELS = {"DEBUG": logging.DEBUG, "INFO": logging.INFO, "WARNING": logging.WARNING, "ERROR": logging.ERROR,
          "CRITICAL": logging.CRITICAL}


class WorkerSupervisor:
    """Start the worker child, restart it with backoff when it exits, stop it (and wait) on `stop`."""

    def __init__(self, database_url: str, *, poll_s: float = 0.02, python: str = sys.executable,
                 monotonic: Callable[[], float] = time.monotonic) -> None:
        self.argv = [python, "-m", "app.policy.supervisor", "--database-url", database_url, "--poll-s", str(poll_s)]
        self.monotonic = monotonic
        self.proc: subprocess.Popen[bytes] | None = None
        self.starts = 0
        self._stopping = threading.Event()
        self._lock = threading.Lock()
        self._thread: threading.Thread | None = None

    def start(self) -> "WorkerSupervisor":
        """Start the first child and the thread that restarts it."""
        self._spawn()
        self._thread = threading.Thread(target=self._supervise, name="veriros-worker-supervisor", daemon=True)
        self._thread.start()
        return self

    @property
    def pid(self) -> int | None:
        """The current child's pid (None before start or after stop)."""
        p = self.proc
        return p.pid if p is not None and p.poll() is None else None

    def notify(self) -> None:
        """Wake the child now (an append committed); never blocks, never fails."""
        # Under the lock: the descriptor must not be closed (and its number reused) between fileno and write.
        with self._lock:
            proc = self.proc
            if proc is None or proc.stdin is None or proc.stdin.closed:
                return
            try:
                os.write(proc.stdin.fileno(), b"\0")
            except OSError:  # a full pipe (the child is awake anyway) or a dead child
                pass

    def _spawn(self) -> None:
        with self._lock:
            if self._stopping.is_set():
                return
            # close_fds (the default) keeps serve's listening socket and database files out of the child.
            proc = subprocess.Popen(self.argv, stdin=subprocess.PIPE, stdout=subprocess.DEVNULL,
                                    stderr=subprocess.PIPE, start_new_session=True)
            assert proc.stdin is not None
            os.set_blocking(proc.stdin.fileno(), False)
            self.proc = proc
            self.starts += 1
        assert proc.stderr is not None
        threading.Thread(target=_relay, args=(proc.stderr, proc.pid), name="veriros-worker-log",
                         daemon=True).start()
        log.info("started the policy worker process (pid %d)", proc.pid)

    def _supervise(self) -> None:
        backoff = BACKOFF_START_S
        while not self._stopping.is_set():
            proc = self.proc
            assert proc is not None
            started = self.monotonic()
            code = proc.wait()
            if self._stopping.is_set():
                return
            with self._lock:  # the dead child's lifeline: close it, or every restart leaks a descriptor
                if proc.stdin is not None:
                    proc.stdin.close()
            if self.monotonic() - started >= HEALTHY_AFTER_S:
                backoff = BACKOFF_START_S
            log.warning("the policy worker process (pid %d) exited with %s; restarting in %.1f s", proc.pid,
                        _describe(code), backoff)
            if self._stopping.wait(backoff):
                return
            backoff = min(BACKOFF_MAX_S, backoff * 2)
            try:
                self._spawn()
            except OSError:
                log.exception("could not start the policy worker process; retrying")
                if self._stopping.wait(backoff):
                    return

    def stop(self, timeout: float = 15.0) -> None:
        """Close the lifeline (the child finishes its pass and releases the lease), wait, then kill if needed."""
        with self._lock:
            self._stopping.set()
            proc = self.proc
            if proc is not None and proc.stdin is not None:
                try:
                    proc.stdin.close()
                except OSError:
                    pass
        if proc is not None:
            try:
                proc.wait(timeout)
            except subprocess.TimeoutExpired:
                log.warning("the policy worker process (pid %d) did not stop in %.0f s; killing it", proc.pid,
                            timeout)
                proc.kill()
                proc.wait()
            log.info("the policy worker process (pid %d) stopped", proc.pid)
        if self._thread is not None:
            self._thread.join(timeout)
        self.proc = None


def _describe(code: int) -> str:
    return f"signal {signal.Signals(-code).name}" if code < 0 else f"code {code}"


def _relay(stream: IO[bytes], pid: int) -> None:
    """Copy the child's log lines into this process's logging, at the level the child gave them."""
    with stream:
        for raw in iter(stream.readline, b""):
            line = raw.decode("utf-8", "replace").rstrip()
            if not line:
                continue
            level, _, rest = line.partition(" ")
            if level in LEVELS:
                log.log(LEVELS[level], "[worker %d] %s", pid, rest)
            else:  # a traceback line or anything printed outside logging
                log.warning("[worker %d] %s", pid, line)


# ---------------------------------------------------------------------------------------------- the child

def child_main(argv: list[str] | None = None) -> int:
    """The worker child: run the policy worker until stdin (the lifeline) reaches EOF or a SIGTERM/SIGINT."""
    p = argparse.ArgumentParser(prog="python -m app.policy.supervisor")
    p.add_argument("--database-url", required=True)
    p.add_argument("--poll-s", type=float, default=0.02)
    args = p.parse_args(argv)
    logging.basicConfig(level=logging.INFO, format="%(levelname)s %(name)s: %(message)s", stream=sys.stderr)
    logging.getLogger("alembic").setLevel(logging.WARNING)

    from app.db import make_engine
    from app.policy.worker import PolicyWorker

    engine = make_engine(args.database_url, begin="IMMEDIATE")
    read_engine = make_engine(args.database_url, begin="DEFERRED")
    worker = PolicyWorker(engine, read_engine, poll_s=args.poll_s)

    def _stop(_sig: int, _frame: Any) -> None:
        worker.request_stop()

    signal.signal(signal.SIGTERM, _stop)
    signal.signal(signal.SIGINT, _stop)

    def _watch_parent() -> None:
        try:
            while os.read(sys.stdin.fileno(), 4096):
                worker.notify()
        except OSError:
            pass
        log.info("serve went away (lifeline closed); stopping")
        worker.request_stop()

    threading.Thread(target=_watch_parent, name="veriros-worker-lifeline", daemon=True).start()
    try:
        worker.run_forever()
    finally:
        worker.stop()
        engine.dispose()
        read_engine.dispose()
    return 0


if __name__ == "__main__":
    sys.exit(child_main())
