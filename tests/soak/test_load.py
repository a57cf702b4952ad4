"""Bounded load on 127.0.0.1: simulated robots post evidence batches while fleet clients admit missions and
poll status. No errors, no lost tuples, one unbroken chain; p50/p99 latencies reported per operation.

Sizes: VERIROS_SOAK_SECONDS (default 60), VERIROS_SOAK_ROBOTS (50), VERIROS_SOAK_FLEET (4 admitting clients),
VERIROS_SOAK_POLLERS (4 status pollers), VERIROS_SOAK_BATCH (20 tuples a request),
VERIROS_SOAK_INTERVAL_S (0.2 s between one robot's batches).
"""

from __future__ import annotations

import random
import threading
import time
from pathlib import Path
from typing import Any

import httpx

from app import jsonio
from tests.e2e.conftest import Server
from tests.soak.conftest import env_float, env_int
from tests.soak.fleet import (
    Acks,
    evidence_seqs,
    ledger_ok,
    mission,
    robot_tokens,
    script,
    summary_ms,
    wait_caught_up,
)

SECONDS = env_float("VERIROS_SOAK_SECONDS", 60)
ROBOTS = env_int("VERIROS_SOAK_ROBOTS", 50)
FLEET = env_int("VERIROS_SOAK_FLEET", 4)
POLLERS = env_int("VERIROS_SOAK_POLLERS", 4)
BATCH = env_int("VERIROS_SOAK_BATCH", 20)
INTERVAL = env_float("VERIROS_SOAK_INTERVAL_S", 0.2)


def timed(acks: Acks, kind: str, c: httpx.Client, method: str, path: str, ok: int, **kw: Any) -> httpx.Response | None:
    started = time.perf_counter()
    try:
        r = c.request(method, path, **kw)
    except httpx.HTTPError as exc:
        with acks.lock:
            acks.errors.append(f"{kind}: {type(exc).__name__}: {exc}")
        return None
    acks.note(kind, time.perf_counter() - started)
    if r.status_code != ok:
        with acks.lock:
            acks.errors.append(f"{kind}: {r.status_code} {r.text[:200]}")
    return r


def test_bounded_load_no_errors_no_lost_tuples_one_chain(tmp_path: Path, soak_report: Any) -> None:
    srv = Server(tmp_path / "ca").start()
    try:
        fleet, auditor = srv.token("fleet"), srv.token("auditor")
        certs: dict[int, dict[str, Any]] = {}
        with srv.client(fleet) as c:
            for i in range(ROBOTS):
                r = c.post("/v1/admissions", content=jsonio.dumps(mission(i, probabilistic=i % 2 == 1)).encode(),
                           headers={"Content-Type": "application/json"})
                assert r.status_code == 201, r.text
                certs[i] = r.json()["certificate"]
        by_robot = robot_tokens(srv, [f"soak-r{i}" for i in certs])
        tokens = {i: by_robot[f"soak-r{i}"] for i in certs}
        acks = Acks()
        stop = threading.Event()

        def robot(i: int) -> None:
            cid = certs[i]["id"]
            seq = 0
            rng = random.Random(i)
            time.sleep(rng.uniform(0, INTERVAL))
            with srv.client(tokens[i]) as c:
                while not stop.is_set():
                    batch = script(i, certs[i], BATCH, first=seq + 1)
                    r = timed(acks, "evidence", c, "POST", f"/v1/certificates/{cid}/evidence", 202,
                              content=jsonio.dumps({"tuples": batch}).encode(),
                              headers={"Content-Type": "application/json"})
                    if r is not None and r.status_code == 202:
                        with acks.lock:
                            acks.tuples.setdefault(cid, set()).update(t["seq"] for t in batch)
                    seq += BATCH
                    stop.wait(INTERVAL)

        admitted: list[str] = []

        def admitter(w: int) -> None:
            n = 0
            with srv.client(fleet) as c:
                while not stop.is_set():
                    r = timed(acks, "admission", c, "POST", "/v1/admissions", 201,
                              content=jsonio.dumps(mission(100000 + w * 100000 + n)).encode(),
                              headers={"Content-Type": "application/json"})
                    if r is not None and r.status_code == 201:
                        with acks.lock:
                            admitted.append(r.json()["certificate"]["id"])
                    n += 1
                    stop.wait(0.05)

        def poller(w: int) -> None:
            rng = random.Random(1000 + w)
            ids = [c["id"] for c in certs.values()]
            with srv.client() as c:
                while not stop.is_set():
                    timed(acks, "status", c, "GET", f"/v1/certificates/{rng.choice(ids)}/status", 200)
                    stop.wait(0.005)

        threads = ([threading.Thread(target=robot, args=(i,)) for i in certs]
                   + [threading.Thread(target=admitter, args=(w,)) for w in range(FLEET)]
                   + [threading.Thread(target=poller, args=(w,)) for w in range(POLLERS)])
        started = time.monotonic()
        for t in threads:
            t.start()
        time.sleep(SECONDS)
        stop.set()
        for t in threads:
            t.join(120)
        elapsed = time.monotonic() - started
        assert not acks.errors, f"{len(acks.errors)} errors, first: {acks.errors[:5]}"

        caught_up_from = time.monotonic()
        wait_caught_up(srv, auditor, [c["id"] for c in certs.values()], timeout=120)
        lag = time.monotonic() - caught_up_from
        lost = 0
        for cid, seqs in acks.tuples.items():
            stored = evidence_seqs(srv, auditor, cid)
            assert len(stored) == len(set(stored)), "a tuple stored twice"
            lost += len(seqs - set(stored))
        assert lost == 0, f"{lost} acknowledged tuples are not in the ledger"
        with srv.client(fleet) as c:
            for cid in admitted[:: max(1, len(admitted) // 50)]:
                assert c.get(f"/v1/certificates/{cid}").status_code == 200
        v = ledger_ok(srv, auditor)
        assert v["ok"] is True and v["first_bad_seq"] is None, v
        accepted = sum(len(s) for s in acks.tuples.values())
        soak_report["load"] = {
            "seconds": round(elapsed, 1), "robots": ROBOTS, "fleet_clients": FLEET, "status_pollers": POLLERS,
            "batch": BATCH, "tuples_accepted": accepted, "tuples_per_s": round(accepted / elapsed, 1),
            "admissions": len(admitted), "ledger_entries": v["entries"], "errors": 0, "lost_tuples": 0,
            "worker_catch_up_after_load_s": round(lag, 2),
            "latency": {k: summary_ms(vals) for k, vals in sorted(acks.latencies.items())},
        }
        print("\nload:", soak_report["load"])
    finally:
        srv.stop()

