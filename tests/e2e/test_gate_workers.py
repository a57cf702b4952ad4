"""`veriros serve` starts its Z3 worker processes, uses them for a large admission, and never orphans them."""

from __future__ import annotations

import json
import time
from pathlib import Path

import pytest

from app.gate import witness
from app.localserver import LocalServer


def children(pid: int) -> set[int]:
    out = set()
    for entry in Path("/proc").iterdir():
        if entry.name.isdigit():
            try:
                stat = (entry / "stat").read_text()
            except OSError:
                continue
            if int(stat.rsplit(")", 1)[1].split()[1]) == pid:
                out.add(int(entry.name))
    return out


def alive(pid: int) -> bool:
    try:
        state = (Path("/proc") / str(pid) / "stat").read_text().rsplit(")", 1)[1].split()[0]
    except OSError:
        return False
    return state != "Z"


def wait_for(cond, timeout_s: float = 20.0) -> bool:  # type: ignore[no-untyped-def]
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        if cond():
            return True
        time.sleep(0.1)
    return cond()


@pytest.mark.slow
def test_worker_processes_check_a_large_admission_and_die_with_the_server(tmp_path: Path) -> None:
    srv = LocalServer(tmp_path / "ca", env={"VERIROS_GATE_WORKERS": "2"}).start("--no-worker")
    try:
        assert srv.proc is not None
        # two spawned workers (plus multiprocessing's resource tracker)
        assert wait_for(lambda: len(children(srv.proc.pid)) >= 3)  # type: ignore[union-attr]
        workers = children(srv.proc.pid)
        n = witness.SPLIT_MIN_JOBS + 1000
        jobs = [{"id": f"leg-{i}", "release": 3 * (i // 2), "wcet": 1, "deadline": 3 * (i // 2) + 4}
                for i in range(n)]
        with srv.client(srv.token("fleet")) as c:
            r = c.post("/v1/admissions", content=json.dumps({"robot_id": "r1", "jobs": jobs}),
                       headers={"Content-Type": "application/json"})
        assert r.status_code == 201, r.text[:300]
        prov = r.json()["certificate"]["payload"]["provenance"]
        assert prov["cert_quality"] == "exact" and len(prov["smt_parts"]) >= 2
        srv.kill()  # SIGKILL: no atexit, no shutdown; the workers notice on their own
        assert wait_for(lambda: not any(alive(p) for p in workers)), [p for p in workers if alive(p)]
    finally:
        srv.stop()
