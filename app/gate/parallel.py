"""Worker processes that check witness parts (app/gate/witness.py) next to the API process.

Z3 holds a core for seconds on a 100 000-job witness; in worker processes it runs beside the direct
algorithm and the certificate's assembly instead of after them, and parts run on both cores. The pool is
bounded (`VERIROS_GATE_WORKERS`, default 2) and started with the service: its processes are spawned and
load Z3 on a background thread, off the request path. One pool per process, shut down at exit.

Without a running pool (unit tests, the CLI's in-process use, `VERIROS_GATE_WORKERS=0`) the parts are
checked in the calling process, one after the other, each still in a fresh Z3 context.
"""

from __future__ import annotations

import atexit
import logging
import multiprocessing
import os
import threading
import time
from collections.abc import Sequence
from concurrent.futures import Future, ProcessPoolExecutor
from concurrent.futures.process import BrokenProcessPool

from app.gate import smt
from app.gate.witness import PartResult, PartSpec, check_part, part_script

log = logging.getLogger("veriros.gate")

# Past this many jobs a check goes to the pool; below it the round trip to a process costs more than it saves.
POOL_MIN_JOBS = 4000
# Extra time a part may take beyond its Z3 deadline (writing its text, the round trip to the process).
_GRACE_S = 30.0
_PARENT_POLL_S = 0.5

_lock = threading.Lock()
_pool: ProcessPoolExecutor | None = None
_workers = 0


def _follow_parent(parent: int) -> None:
    """In a worker: exit once the API process is gone (a SIGKILLed server must not leave Z3 processes)."""

    def watch() -> None:
        while os.getppid() == parent:
            time.sleep(_PARENT_POLL_S)
        os._exit(0)

    threading.Thread(target=watch, name="gate-parent-watch", daemon=True).start()


def _warm() -> int:
    """Load Z3's solvers in a worker (the first check in a process is slower)."""
    smt.warm_up()
    return 0


def start(workers: int) -> None:
    """Start the bounded pool (idempotent); its processes are spawned and warmed on a background thread."""
    global _pool, _workers
    if workers < 1:
        return
    with _lock:
        if _pool is not None:
            return
        # spawn, not fork: the API process runs threads (the server, the policy worker), and a forked
        # child would inherit their locks mid-use
        _pool = ProcessPoolExecutor(max_workers=workers, mp_context=multiprocessing.get_context("spawn"),
                                    initializer=_follow_parent, initargs=(os.getpid(),))
        _workers = workers
        pool = _pool

    def warm() -> None:
        try:
            for f in [pool.submit(_warm) for _ in range(workers)]:
                f.result()
        except Exception:  # a pool that cannot start is reported, and checks run in-process instead
            log.exception("gate worker processes failed to start; witness parts are checked in-process")
            stop()

    threading.Thread(target=warm, name="gate-pool-warm", daemon=True).start()


def stop() -> None:
    """Shut the pool down and wait for its processes."""
    global _pool, _workers
    with _lock:
        pool, _pool, _workers = _pool, None, 0
    if pool is not None:
        pool.shutdown(wait=True, cancel_futures=True)


atexit.register(stop)


def _restart() -> None:
    """Replace a broken pool by a fresh one of the same size (this request's parts are checked in-process)."""
    size = _workers
    stop()
    start(size)


def workers() -> int:
    """How many worker processes the running pool has (0: none, parts are checked in-process)."""
    return _workers


class Pending:
    """Parts handed to the pool (or kept for an in-process check); `results()` waits for them in order."""

    def __init__(self, specs: Sequence[PartSpec], timeout_ms: int, futures: list[Future[PartResult]] | None):
        self._specs = tuple(specs)
        self._timeout_ms = timeout_ms
        self._futures = futures

    def results(self) -> list[PartResult]:
        """Every part's result, in part order; a part that could not be checked in time answers `unknown`."""
        if self._futures is None:
            return [check_part(s, self._timeout_ms) for s in self._specs]
        out: list[PartResult] = []
        wait_s = self._timeout_ms / 1000.0 + _GRACE_S
        for spec, fut in zip(self._specs, self._futures):
            try:
                out.append(fut.result(timeout=wait_s))
            except BrokenProcessPool:
                log.error("a gate worker process died; checking part %d in-process", spec.index + 1)
                _restart()
                out.append(check_part(spec, self._timeout_ms))
            except TimeoutError:
                # Z3 bounds itself, so this is a stalled process: the part stays unchecked (unknown), and
                # its text is still written here so the stored script is whole
                fut.cancel()
                out.append(PartResult(spec.index, len(spec.jobs), part_script(spec), "unknown", wait_s * 1000.0))
        return out


def submit(specs: Sequence[PartSpec], timeout_ms: int) -> Pending:
    """Start checking `specs` now in the pool when one runs and the set is large, else check them later."""
    total = sum(len(s.jobs) for s in specs)
    with _lock:
        pool = _pool
    if pool is None or total < POOL_MIN_JOBS:
        return Pending(specs, timeout_ms, None)
    try:
        futures = [pool.submit(check_part, s, timeout_ms) for s in specs]
    except (BrokenProcessPool, RuntimeError):
        _restart()
        return Pending(specs, timeout_ms, None)
    return Pending(specs, timeout_ms, futures)
