"""Evidence ingestion, evidence -> status latency and status queries (SPEC §10), each next to a baseline.

* ingestion: batches of 100 tuples, durable (WAL, synchronous=FULL, 202 only after COMMIT), over HTTP to a real
  `veriros serve` (which runs the policy worker in its child process) from several robots at once, then
  `serve --no-worker` (the API alone), and in-process through the ledger (no HTTP). Baselines: a bare SQLite
  loop inserting rows of the same size in transactions of 100 on the same disk, same run, plain and chained
  (each row hashing the previous one, SPEC §17).
* evidence -> status: background robots keep the ledger busy at a fixed tuples/s rate while a probe robot
  posts tuples that flip its certificate valid <-> degraded; latency = from the 202 to the first status
  answer that shows the change (polled every 2 ms), and the server-side gap between the evidence entry and the
  status entry it caused (recorded_at in the ledger).
* status queries: GET /v1/certificates/{id}/status (signed) from several client threads; baseline /healthz.

Usage: python -m bench bench_ingest   (or python bench/bench_ingest.py [--quick])
"""

from __future__ import annotations

import hashlib
import json
import os
import socket
import sqlite3
import sys
import tempfile
import threading
import time
from datetime import datetime
from pathlib import Path
from typing import Any

import httpx

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

from app import jsonio  # noqa: E402
from tests.e2e.conftest import Server  # noqa: E402

QUICK = "--quick" in sys.argv
BATCH = 100


def mission(robot: str, prob: bool = False) -> dict[str, Any]:
    req: dict[str, Any] = {"robot_id": robot, "mission_id": f"bench-{robot}",
                           "jobs": [{"id": "leg-1", "release": 0, "wcet": 1, "deadline": 10}],
                           "bindings": {"config_sha256": "c" * 64}, "policy": {"k": 3, "delta_rev_s": 1000}}
    if prob:
        req["properties"] = {"probabilistic": [{"id": "perception_fail", "bound": 0.05}]}
    return req


def admit(fleet: httpx.Client, req: dict[str, Any]) -> dict[str, Any]:
    r = fleet.post("/v1/admissions", content=jsonio.dumps(req), headers={"Content-Type": "application/json"})
    assert r.status_code == 201, r.text[:300]
    cert: dict[str, Any] = jsonio.loads(r.content)["certificate"]
    return cert


def timing_tuple(cert: dict[str, Any], seq: int, robustness: float) -> dict[str, Any]:
    return {"seq": seq, "t": round(seq * 0.01, 2), "property_id": "leg_deadlines", "job_id": "leg-1",
            "robustness": robustness, "pta_hash": cert["payload"]["pta"]["hash"], "config_sha256": "c" * 64,
            "diag": {}}


def body(tuples: list[dict[str, Any]]) -> bytes:
    return json.dumps({"tuples": tuples}).encode()


def pct(xs: list[float], p: float) -> float:
    xs = sorted(xs)
    return xs[min(len(xs) - 1, int(round(p / 100 * (len(xs) - 1))))]


# ---------------------------------------------------------------------------------------------------- client


class RawHTTP:
    """A minimal keep-alive HTTP/1.1 client (pre-encoded requests), so the load generator is not what we measure."""

    def __init__(self, port: int) -> None:
        self.sock = socket.create_connection(("127.0.0.1", port))
        self.sock.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
        self.buf = b""

    @staticmethod
    def request(method: str, path: str, body: bytes = b"", token: str | None = None) -> bytes:
        head = f"{method} {path} HTTP/1.1\r\nHost: 127.0.0.1\r\n"
        if token:
            head += f"Authorization: Bearer {token}\r\n"
        if body:
            head += f"Content-Type: application/json\r\nContent-Length: {len(body)}\r\n"
        return (head + "\r\n").encode() + body

    def send(self, raw: bytes) -> tuple[int, bytes]:
        self.sock.sendall(raw)
        while True:
            i = self.buf.find(b"\r\n\r\n")
            if i >= 0:
                break
            self.buf += self.sock.recv(65536)
        head = self.buf[:i].decode("latin-1")
        length = 0
        for line in head.split("\r\n")[1:]:
            k, _, v = line.partition(":")
            if k.strip().lower() == "content-length":
                length = int(v)
        end = i + 4 + length
        while len(self.buf) < end:
            self.buf += self.sock.recv(65536)
        body, self.buf = self.buf[i + 4:end], self.buf[end:]
        return int(head.split(" ", 2)[1]), body

    def close(self) -> None:
        self.sock.close()


# ---------------------------------------------------------------------------------------------------- baseline


def bare_sqlite(path: Path, batches: int, *, chained: bool = False) -> float:
    """Tuples/s of a bare loop: BEGIN IMMEDIATE, executemany 100 rows like ledger rows, COMMIT (fsync).

    `chained` is SPEC §17's baseline: each row carries the SHA-256 of the previous row's hash and its own body,
    and each batch reads the head first, as the ledger does; without it the hashes are constants.
    """
    c = sqlite3.connect(path, isolation_level=None)
    c.execute("PRAGMA journal_mode=WAL")
    c.execute("PRAGMA synchronous=FULL")
    c.execute("CREATE TABLE t (seq INTEGER PRIMARY KEY, kind TEXT, cid TEXT, body TEXT, rec TEXT, prev TEXT, h TEXT)")
    row_body = json.dumps(timing_tuple({"payload": {"pta": {"hash": "sha256:" + "a" * 64}}}, 17, 1.9),
                          sort_keys=True, separators=(",", ":"))
    seq = 0
    prev = "0" * 64
    t0 = time.perf_counter()
    for _ in range(batches):
        c.execute("BEGIN IMMEDIATE")
        if chained:
            last = c.execute("SELECT seq, h FROM t ORDER BY seq DESC LIMIT 1").fetchone()
            seq, prev = last if last else (0, "0" * 64)
        rows = []
        for _ in range(BATCH):
            seq += 1
            if chained:
                h = hashlib.sha256(f"{prev}|{seq}|evidence|{row_body}".encode()).hexdigest()
                rows.append((seq, "evidence", "cert_" + "0" * 24, row_body, "2025-01-01T00:00:00.000000Z", prev, h))
                prev = h
            else:
                rows.append((seq, "evidence", "cert_" + "0" * 24, row_body, "2025-01-01T00:00:00.000000Z",
                             "f" * 64, "e" * 64))
        c.executemany("INSERT INTO t VALUES (?,?,?,?,?,?,?)", rows)
        c.execute("COMMIT")
    dt = time.perf_counter() - t0
    c.close()
    return batches * BATCH / dt


# ---------------------------------------------------------------------------------------------------- ingestion


def http_ingest(srv: Server, fleet: httpx.Client, robots: int, batches_each: int) -> tuple[float, list[float]]:
    """Tuples/s over HTTP with `robots` concurrent posters, each its own certificate; and request latencies."""
    certs = [admit(fleet, mission(f"ing-{i}")) for i in range(robots)]
    tokens = [srv.token("robot", f"ing-{i}") for i in range(robots)]
    reqs = [[RawHTTP.request("POST", f"/v1/certificates/{c['id']}/evidence",
                             body([timing_tuple(c, b * BATCH + j, 5) for j in range(BATCH)]), tokens[i])
             for b in range(batches_each)] for i, c in enumerate(certs)]
    dt, lat = send_all([srv.port], reqs)
    return robots * batches_each * BATCH / dt, lat


def service_ingest(tmp: Path, batches: int) -> float:
    """Tuples/s through the ledger (validation, hashing, storage, commit) without HTTP."""
    from app.certificates.schemas import AdmissionRequest
    from app.certificates.service import Lifecycle
    from app.certs.keys import KeyStore
    from app.config import Settings
    from app.db import make_engine, upgrade
    from app.ledger.core import Ledger

    settings = Settings(data_dir=tmp)
    tmp.mkdir(parents=True, exist_ok=True)
    upgrade(settings.database_url)
    w, r = make_engine(settings.database_url), make_engine(settings.database_url, begin="DEFERRED")
    ks = KeyStore(tmp)
    ks.ensure()
    ledger = Ledger(w, r)
    out = Lifecycle(w, r, ks, ledger, settings).admit(AdmissionRequest.model_validate(mission("svc")))
    cert = jsonio.loads(jsonio.dumps(out.document))["certificate"]
    payloads = [jsonio.loads(body([timing_tuple(cert, b * BATCH + j, 5) for j in range(BATCH)]))
                for b in range(batches)]
    t0 = time.perf_counter()
    for p in payloads:
        ledger.post_evidence(cert["id"], "robot", "svc", p)
    dt = time.perf_counter() - t0
    w.dispose()
    r.dispose()
    return batches * BATCH / dt


# ---------------------------------------------------------------------------------------------------- latency


def latency(srv: Server, fleet: httpx.Client, rate: int, seconds: float, probes: int) -> dict[str, float]:
    """evidence -> status visible, under `rate` tuples/s of background evidence."""
    n_bg = 4
    bg = [admit(fleet, mission(f"bg-{i}")) for i in range(n_bg)]
    bg_tok = [srv.token("robot", f"bg-{i}") for i in range(n_bg)]
    probe = admit(fleet, mission("probe"))
    probe_tok = srv.token("robot", "probe")
    stop = threading.Event()
    sent = [0] * n_bg

    def background(i: int) -> None:
        per_req_s = BATCH / (rate / n_bg)
        seq = 0
        with srv.client(bg_tok[i]) as cl:
            nxt = time.perf_counter()
            while not stop.is_set():
                b = body([timing_tuple(bg[i], seq + j, 5) for j in range(BATCH)])
                seq += BATCH
                r = cl.post(f"/v1/certificates/{bg[i]['id']}/evidence", content=b,
                            headers={"Content-Type": "application/json"})
                assert r.status_code == 202, r.text[:200]
                sent[i] += BATCH
                nxt += per_req_s
                time.sleep(max(0.0, nxt - time.perf_counter()))

    threads = [threading.Thread(target=background, args=(i,), daemon=True) for i in range(n_bg)]
    for t in threads:
        t.start()
    time.sleep(1.0)
    visible: list[float] = []
    pattern = [0, 5, 5, 5]  # fail -> degraded; three passes (k = 3) -> valid again
    want = {0: "degraded", 3: "valid"}
    t_start = time.perf_counter()
    seq = 0
    with srv.client(probe_tok) as rob, srv.client() as anon:
        while len(visible) < probes and time.perf_counter() - t_start < seconds:
            for k, rb in enumerate(pattern):
                seq += 1
                r = rob.post(f"/v1/certificates/{probe['id']}/evidence", content=body([timing_tuple(probe, seq, rb)]),
                             headers={"Content-Type": "application/json"})
                assert r.status_code == 202, r.text[:200]
                t_ack = time.perf_counter()
                head = r.json()["ledger_head"]["seq"]
                if k in want:
                    while True:
                        st = anon.get(f"/v1/certificates/{probe['id']}/status").json()
                        if st["evaluated_through"] >= head:
                            assert st["status"] == want[k], st
                            visible.append(time.perf_counter() - t_ack)
                            break
                        time.sleep(0.002)
        elapsed = time.perf_counter() - t_start
    stop.set()
    for t in threads:
        t.join(timeout=30)
    achieved = sum(sent) / (elapsed + 1.0)
    # Server-side: ledger recorded_at of each status entry minus that of the evidence entry that caused it.
    auditor = srv.client(srv.token("auditor"))
    gaps = []
    r = auditor.get("/v1/ledger/entries", params={"from": 1, "limit": 100000})
    entries = [json.loads(line) for line in r.text.splitlines()]
    at = {e["seq"]: e["recorded_at"] for e in entries}
    for e in entries:
        if e["kind"] in ("status", "revocation") and e["certificate_id"] == probe["id"]:
            src = at[e["body"]["cause"]["seq"]]
            gaps.append((datetime.fromisoformat(e["recorded_at"]) - datetime.fromisoformat(src)).total_seconds())
    auditor.close()
    return {"rate": achieved, "n": len(visible), "p50": pct(visible, 50), "p99": pct(visible, 99),
            "max": max(visible), "server_p50": pct(gaps, 50), "server_p99": pct(gaps, 99)}


# ---------------------------------------------------------------------------------------------------- queries


def query_rate(srv: Server, paths: list[str], threads: int, seconds: float, ports: list[int] | None = None) -> float:
    """GETs/s from `threads` keep-alive connections cycling through `paths`; connection i goes to
    ports[i % len(ports)] (default: the server's own port)."""
    ports = ports or [srv.port]
    count = [0] * threads
    stop = threading.Event()
    failures: list[str] = []

    def run(i: int) -> None:
        cl = RawHTTP(ports[i % len(ports)])
        reqs = [RawHTTP.request("GET", p) for p in paths]
        j = i
        while not stop.is_set():
            status, resp = cl.send(reqs[j % len(reqs)])
            if status != 200:
                failures.append(f"{status} {resp[:200]!r}")
                break
            count[i] += 1
            j += 1
        cl.close()

    ts = [threading.Thread(target=run, args=(i,)) for i in range(threads)]
    for t in ts:
        t.start()
    time.sleep(seconds)
    stop.set()
    for t in ts:
        t.join()
    assert not failures, failures[:3]
    return sum(count) / seconds


def send_all(ports: list[int], reqs: list[list[bytes]], ok: int = 202) -> tuple[float, list[float]]:
    """Send each connection's pre-encoded requests in order, all connections at once (connection i to
    ports[i % len(ports)]); the seconds from the common start until the last answer, and each request's."""
    start = threading.Barrier(len(reqs) + 1)
    failures: list[str] = []
    lat: list[float] = []
    lock = threading.Lock()

    def run(i: int) -> None:
        cl = RawHTTP(ports[i % len(ports)])
        start.wait()
        mine = []
        for raw in reqs[i]:
            t0 = time.perf_counter()
            status, resp = cl.send(raw)
            mine.append(time.perf_counter() - t0)
            if status != ok:
                failures.append(f"{status} {resp[:200]!r}")
                break
        cl.close()
        with lock:
            lat.extend(mine)

    threads = [threading.Thread(target=run, args=(i,)) for i in range(len(reqs))]
    for t in threads:
        t.start()
    start.wait()
    t0 = time.perf_counter()
    for t in threads:
        t.join()
    dt = time.perf_counter() - t0
    assert not failures, failures[:3]
    return dt, lat


def main() -> None:
    rows: list[tuple[str, str, str, str]] = []
    with tempfile.TemporaryDirectory(prefix="veriros-bench-") as tmp_s:
        tmp = Path(tmp_s)
        base = bare_sqlite(tmp / "bare.db", 100 if QUICK else 400)
        rows.append(("bare SQLite insert loop, batches of 100, durable", f"{base:,.0f} tuples/s", "baseline", ""))
        chain = bare_sqlite(tmp / "chain.db", 100 if QUICK else 400, chained=True)
        rows.append(("bare SQLite chained-insert loop (SPEC 17 baseline)", f"{chain:,.0f} tuples/s", "baseline", ""))
        svc = service_ingest(tmp / "svc", 50 if QUICK else 300)
        rows.append(("ledger service ingest (no HTTP), batches of 100", f"{svc:,.0f} tuples/s",
                     f"{svc / base:.2f}x baseline", ""))
        srv = Server(tmp / "ca").start()
        try:
            with srv.client(srv.token("fleet")) as fleet:
                rate, lat = http_ingest(srv, fleet, robots=8, batches_each=15 if QUICK else 60)
                rows.append(("HTTP ingest, plain serve (worker child), 8 robots, 100/batch, durable",
                             f"{rate:,.0f} tuples/s", f"{rate / chain:.2f}x chained, {rate / base:.2f}x bare",
                             ">= 0.3x chained, >= 30,000 tuples/s"))
                rows.append(("  request latency (100 tuples)", f"p50 {pct(lat, 50) * 1000:.1f} ms",
                             f"p99 {pct(lat, 99) * 1000:.1f} ms", ""))
                lt = latency(srv, fleet, rate=5000, seconds=10 if QUICK else 30, probes=40 if QUICK else 200)
                rows.append((f"evidence -> status visible at {lt['rate']:,.0f} tuples/s ({lt['n']} changes)",
                             f"p99 {lt['p99'] * 1000:.0f} ms", f"p50 {lt['p50'] * 1000:.0f} ms, max "
                             f"{lt['max'] * 1000:.0f} ms", "p99 <= 250 ms"))
                rows.append(("  server side: evidence entry -> status entry", f"p99 {lt['server_p99'] * 1000:.0f} ms",
                             f"p50 {lt['server_p50'] * 1000:.0f} ms", ""))
                certs = [admit(fleet, mission(f"q-{i}")) for i in range(20)]
            split = Server(tmp / "split").start("--no-worker")
            try:  # the API alone, no policy worker anywhere: what the worker child costs the API
                with split.client(split.token("fleet")) as f2:
                    rate2, _ = http_ingest(split, f2, robots=8, batches_each=15 if QUICK else 60)
                    rows.append(("HTTP ingest, serve --no-worker (no policy at all)", f"{rate2:,.0f} tuples/s",
                                 f"{rate2 / chain:.2f}x chained; worker child {rate / rate2:.2f}x this", ""))
            finally:
                split.stop()
            paths = [f"/v1/certificates/{c['id']}/status" for c in certs]
            secs = 3 if QUICK else 8
            hz = query_rate(srv, ["/healthz"], 8, secs)
            qs = query_rate(srv, paths, 8, secs)
            rows.append(("GET /healthz, 8 client threads", f"{hz:,.0f} req/s", "baseline", ""))
            rows.append(("GET .../status (signed), 8 client threads", f"{qs:,.0f} req/s", f"{qs / hz:.2f}x /healthz",
                         ">= 3,000 req/s"))
        finally:
            srv.stop()
    width = max(len(r[0]) for r in rows)
    print(f"evidence ledger benchmarks ({os.cpu_count()} CPUs)")
    for r in rows:
        print(f"  {r[0]:<{width}}  {r[1]:>18}  {r[2]:<26} {r[3]}")


if __name__ == "__main__":
    main()
