"""Admission latency (SPEC §10, §17) over HTTP against a real `veriros serve --no-worker` on 127.0.0.1.

Rows: 10 jobs (p50, Z3 included), 1 000 jobs, and 100 000 jobs in four shapes (bench/jobsets.py):
many busy periods, ONE busy period (never idle), one busy period whose tightest window is the whole
schedule (one common deadline), and an unsplittable set (one job preempted from start to end, so the
witness stays one part). Each shape runs twice in the same run: with the Z3 worker
processes (`VERIROS_GATE_WORKERS=2`, the default) and, as the baseline, with the parts checked one after
the other inside the API process (`VERIROS_GATE_WORKERS=0`). The direct algorithm alone (pdc.analyse in
this process) is printed beside each shape as a second baseline.

Each large admission also prints the CPU the server spent on it: the API process, and its Z3 worker
processes (read from /proc), which hold up better than round trips on a loaded machine.

Usage: python bench/bench_admission.py [--quick] [--one-shape]   (--quick: 10 000 instead of 100 000 jobs;
--one-shape: many busy periods only), or python -m bench bench_admission
"""

from __future__ import annotations

import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

import statistics  # noqa: E402
import tempfile  # noqa: E402
import time  # noqa: E402
from collections.abc import Callable  # noqa: E402
from typing import Any  # noqa: E402

import httpx  # noqa: E402

from app import jsonio  # noqa: E402
from app.gate import pdc  # noqa: E402
from app.gate.model import Job, JobSet  # noqa: E402
from app.localserver import LocalServer as Server  # noqa: E402
from bench.jobsets import common_deadline, feasible_jobs, one_busy_period, unsplittable  # noqa: E402
from bench.proc_cpu import descendants_cpu, process_cpu  # noqa: E402

QUICK = "--quick" in sys.argv
BIG = 10_000 if QUICK else 100_000
SHAPES: list[tuple[str, Callable[[int], list[dict[str, Any]]]]] = [
    ("many busy periods", feasible_jobs), ("one busy period", one_busy_period),
    ("one busy period, common deadline", common_deadline), ("unsplittable", unsplittable)]


def admit(client, jobs) -> tuple[float, dict]:  # type: ignore[no-untyped-def]
    body = jsonio.dumps({"robot_id": "bench", "jobs": jobs}).encode()
    t0 = time.perf_counter()
    r = client.post("/v1/admissions", content=body, headers={"Content-Type": "application/json"})
    dt = time.perf_counter() - t0
    assert r.status_code == 201, r.text[:300]
    return dt, jsonio.loads(r.content)


def describe(dt: float, body: dict) -> str:
    prov = body["certificate"]["payload"]["provenance"]
    out = (f"{dt:.2f} s round trip, gate {float(prov['check_ms']) / 1000:.2f} s, {prov['cert_quality']},"
           f" {len(prov['smt_parts'])} part(s)")
    if prov.get("best_effort_reason"):
        out += f" ({prov['best_effort_reason'][:90]})"
    return out


def direct_alone(jobs: list[dict[str, Any]]) -> float:
    js = JobSet.of(Job(j["id"], j["release"], j["wcet"], j["deadline"]) for j in jobs)
    t0 = time.perf_counter()
    pdc.analyse(js)
    return time.perf_counter() - t0


def run(workers: int, sets: dict[str, list[dict[str, Any]]]) -> None:
    print(f"-- VERIROS_GATE_WORKERS={workers}" + ("" if workers else " (baseline: parts checked in the API process)"))
    with tempfile.TemporaryDirectory() as tmp:
        srv = Server(Path(tmp) / "ca", env={"VERIROS_GATE_WORKERS": str(workers),
                                            "VERIROS_MAX_BODY_BYTES": str(64 * 1024 * 1024)}).start("--no-worker")
        try:
            time.sleep(3)  # the worker processes are spawned and warmed in the background
            headers = {"Authorization": f"Bearer {srv.token('fleet')}"}
            # a loaded shared machine can take minutes over the in-process baseline
            with httpx.Client(base_url=srv.url, headers=headers, timeout=900, trust_env=False) as c:
                jobs10 = feasible_jobs(10)
                for _ in range(5):
                    admit(c, jobs10)
                times = sorted(admit(c, jobs10)[0] for _ in range(100))
                print(f"10 jobs: p50 {statistics.median(times) * 1000:.1f} ms, p90 {times[89] * 1000:.1f} ms"
                      " (target p50 <= 15 ms)")
                dt, body = admit(c, feasible_jobs(1000))
                print(f"1 000 jobs: {describe(dt, body)} (target <= 1 s, exact)")
                assert srv.proc is not None
                pid = srv.proc.pid
                for name, jobs in sets.items():
                    api, z3 = process_cpu(pid), descendants_cpu(pid)
                    dt, body = admit(c, jobs)
                    api, z3 = process_cpu(pid) - api, descendants_cpu(pid) - z3
                    print(f"{len(jobs)} jobs, {name}: {describe(dt, body)}; CPU: API process {api:.2f} s, Z3 worker"
                          f" processes {z3:.2f} s (target <= 5 s, exact)", flush=True)
        finally:
            srv.stop()


def main() -> None:
    sets = {name: make(BIG) for name, make in SHAPES}
    if "--one-shape" in sys.argv:  # the first shape only (many busy periods): a quicker before/after
        sets = dict(list(sets.items())[:1])
    for name, jobs in sets.items():
        print(f"direct algorithm alone (pdc.analyse), {len(jobs)} jobs, {name}: {direct_alone(jobs):.2f} s")
    run(2, sets)
    run(0, sets)


if __name__ == "__main__":
    main()
