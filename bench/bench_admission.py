"""Admission latency (SPEC §10): 10 jobs over HTTP (p50, Z3 included), 1 000 jobs `exact`, 100 000 jobs.

Runs a real `veriros serve` on 127.0.0.1 and posts admissions with httpx. Usage: python -m bench bench_admission
"""

from __future__ import annotations

import statistics
import tempfile
import time
from pathlib import Path

from app import jsonio
from app.localserver import LocalServer as Server
from bench.jobsets import feasible_jobs


def admit(client, jobs) -> tuple[float, dict]:  # type: ignore[no-untyped-def]
    body = jsonio.dumps({"robot_id": "bench", "jobs": jobs}).encode()
    t0 = time.perf_counter()
    r = client.post("/v1/admissions", content=body, headers={"Content-Type": "application/json"})
    dt = time.perf_counter() - t0
    assert r.status_code == 201, r.text[:300]
    return dt, jsonio.loads(r.content)


def main() -> None:
    with tempfile.TemporaryDirectory() as tmp:
        srv = Server(Path(tmp) / "ca").start("--no-worker")
        try:
            with srv.client(srv.token("fleet")) as c:
                jobs10 = feasible_jobs(10)
                for _ in range(5):
                    admit(c, jobs10)
                times = [admit(c, jobs10)[0] for _ in range(100)]
                times.sort()
                print(f"10 jobs over HTTP: p50 {statistics.median(times) * 1000:.1f} ms, "
                      f"p90 {times[89] * 1000:.1f} ms (target p50 <= 15 ms)")
                for n in (1000, 10_000, 100_000):
                    dt, body = admit(c, feasible_jobs(n))
                    prov = body["certificate"]["payload"]["provenance"]
                    print(f"{n} jobs over HTTP: {dt:.2f} s round trip, gate check {prov['check_ms']} ms, "
                          f"cert_quality {prov['cert_quality']}, encoding {prov['encoding']}")
        finally:
            srv.stop()


if __name__ == "__main__":
    main()
