"""Signed status queries: on the event loop (what GET /v1/certificates/{id}/status does) vs in the thread pool.

One server process (the app of `veriros serve`, worker child included) with one extra bench-only route that
serves the same signed document through `run_in_threadpool`; both paths are measured in the same run, on
an idle disk and while `dd oflag=dsync` keeps the same disk busy with synchronous writes (a slow disk, as a
status reader sees it when the WAL or the page cache must wait for the device). Baseline: /healthz.

Usage: python bench/bench_status.py [--quick]
"""

from __future__ import annotations

import subprocess
import sys
import tempfile
import time
from pathlib import Path

from fastapi import Request
from starlette.concurrency import run_in_threadpool
from starlette.responses import Response

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

from app.localserver import LocalServer  # noqa: E402
from bench.bench_ingest import admit, mission, query_rate  # noqa: E402
from bench.proc_cpu import process_cpu  # noqa: E402

QUICK = "--quick" in sys.argv


def server_cpu(srv: LocalServer) -> float:
    """CPU seconds the server process has used so far (user + system)."""
    assert srv.proc is not None
    return process_cpu(srv.proc.pid)


def rate_and_cpu(srv: LocalServer, paths: list[str], seconds: float) -> tuple[float, float]:
    """(requests per second, server CPU microseconds per request): the second holds up on a loaded machine."""
    before = server_cpu(srv)
    rate = query_rate(srv, paths, 8, seconds)
    return rate, (server_cpu(srv) - before) / (rate * seconds) * 1e6
THREADPOOL_PATH = "/bench/status-threadpool/{cert_id}"


def serve(data_dir: str, port: int) -> None:
    """The bench server: `veriros serve`'s app plus the thread-pool variant of the status route."""
    import logging

    import uvicorn

    from app.api.responses import JSONResponse
    from app.config import Settings
    from app.main import create_app
    from app.worker_process import attach

    logging.basicConfig(level=logging.WARNING)
    settings = Settings(data_dir=Path(data_dir))
    app = create_app(settings, run_worker=False)
    attach(app, settings.database_url, poll_s=settings.worker_poll_s)

    @app.get(THREADPOOL_PATH)
    async def status_threadpool(cert_id: str, request: Request) -> Response:
        doc = await run_in_threadpool(request.app.state.lifecycle.signed_status, cert_id)
        return JSONResponse(doc, headers={"Cache-Control": "no-cache"})

    uvicorn.run(app, host="127.0.0.1", port=port, log_level="warning", access_log=False)


class BenchServer(LocalServer):
    """A LocalServer running `serve()` above instead of `veriros serve`."""

    def command(self, *extra: str) -> list[str]:
        return [sys.executable, __file__, "--serve", str(self.data_dir), str(self.port)]


def main() -> None:
    secs = 3 if QUICK else 6
    rows: list[tuple[str, str, str]] = []
    with tempfile.TemporaryDirectory(prefix="veriros-bench-status-") as tmp_s:
        tmp = Path(tmp_s)
        srv = BenchServer(tmp / "ca").start()
        try:
            with srv.client(srv.token("fleet")) as fleet:
                certs = [admit(fleet, mission(f"q-{i}")) for i in range(20)]
            loop_paths = [f"/v1/certificates/{c['id']}/status" for c in certs]
            pool_paths = [THREADPOOL_PATH.format(cert_id=c["id"]) for c in certs]
            for disk in ("idle disk", "disk busy (dd oflag=dsync)"):
                hog = None
                if disk != "idle disk":
                    hog = subprocess.Popen(["dd", "if=/dev/zero", f"of={tmp / 'hog'}", "bs=64k", "count=1000000",
                                            "oflag=dsync"], stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
                    time.sleep(1.0)
                try:
                    hz, hz_us = rate_and_cpu(srv, ["/healthz"], secs)
                    # Alternated, so that load from outside the bench falls on both paths alike.
                    on_loop = pool = loop_us = pool_us = 0.0
                    for _ in range(3):
                        rate, us = rate_and_cpu(srv, loop_paths, secs / 3)
                        on_loop, loop_us = on_loop + rate / 3, loop_us + us / 3
                        rate, us = rate_and_cpu(srv, pool_paths, secs / 3)
                        pool, pool_us = pool + rate / 3, pool_us + us / 3
                finally:
                    if hog is not None:
                        hog.kill()
                        hog.wait()
                rows.append((f"GET /healthz, 8 threads, {disk}", f"{hz:,.0f} req/s",
                             f"baseline; server CPU {hz_us:,.0f} us/req"))
                rows.append((f"signed status on the event loop, {disk}", f"{on_loop:,.0f} req/s",
                             f"{on_loop / hz:.2f}x /healthz; server CPU {loop_us:,.0f} us/req;"
                             " target >= 3,000 req/s"))
                rows.append((f"signed status in the thread pool, {disk}", f"{pool:,.0f} req/s",
                             f"{pool / hz:.2f}x /healthz; server CPU {pool_us:,.0f} us/req;"
                             f" event loop {on_loop / pool:.2f}x this"))
        finally:
            srv.stop()
    width = max(len(r[0]) for r in rows)
    print("signed status benchmarks")
    for r in rows:
        print(f"  {r[0]:<{width}}  {r[1]:>14}  {r[2]}")


if __name__ == "__main__":
    if len(sys.argv) == 4 and sys.argv[1] == "--serve":
        serve(sys.argv[2], int(sys.argv[3]))
    else:
        main()
