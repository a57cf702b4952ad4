"""Transparency log benchmarks (SPEC §17), each next to its baseline from the same run.

* ingestion with the Merkle tree and checkpoints vs the same run without them: batches of 100 tuples, durable,
  (a) in-process through the ledger service and (b) over HTTP to a real `veriros serve` from 8 robots. "Without"
  replaces the tree append with a no-op and starts no checkpointer (a benchmark-only patch, never a setting).
  Runs alternate (with, without, with, without, ...) so drift on this shared machine hits both sides alike.
* inclusion proof at 10 000 000 entries, server time: a tree of 10^7 leaves built through the tile store itself,
  proofs timed inside the process (cold: tile cache emptied first; warm: tiles cached), baseline the same
  proof in a tree of 1 000 leaves.
* evidence -> status visible *with proofs*: as bench_ingest's latency probe at 5 000 tuples/s, but a change
  counts only when the signed status document shows it with a `log` proof (a checkpoint covering the entry);
  run at the default checkpoint interval (500 ms) and at 100 ms.

Usage: .venv/bin/python bench/bench_tlog.py [--quick] [--only ingest|proof|latency]
"""

from __future__ import annotations

import hashlib
import os
import random
import statistics
import sys
import tempfile
import threading
import time
from pathlib import Path
from typing import Any

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

from bench.bench_ingest import (  # noqa: E402
    BATCH,
    RawHTTP,
    admit,
    body,
    mission,
    pct,
    send_all,
    timing_tuple,
)
from tests.e2e.conftest import Server  # noqa: E402

QUICK = "--quick" in sys.argv
ONLY = sys.argv[sys.argv.index("--only") + 1] if "--only" in sys.argv else None

# Started instead of `veriros serve` for the "without" side: the same server with the tree append a no-op.
NO_TREE_SERVE = """
import sys
import app.transparency.store as store
import app.transparency.service as service
store.append_entries = lambda conn, entries, prev_hash: None
service.TransparencyLog.start = lambda self, *args: self
from app.cli import main
sys.exit(main(sys.argv[1:]))
"""


# ---------------------------------------------------------------------------------------------------- ingestion


def service_ingest(tmp: Path, batches: int, with_tree: bool) -> float:
    """Tuples/s through the ledger in-process (validation, hashing, storage, commit), tree on or off."""
    from app import jsonio
    from app.certificates.schemas import AdmissionRequest
    from app.certificates.service import Lifecycle
    from app.certs.keys import KeyStore
    from app.config import Settings
    from app.db import make_engine, upgrade
    from app.ledger.core import Ledger
    from app.transparency import store
    from app.transparency.service import TransparencyLog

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
    real_append = store.append_entries
    tlog = None
    if with_tree:
        tlog = TransparencyLog.from_settings(settings, w, r).start(ledger.on_append)
    else:
        store.append_entries = lambda conn, entries, prev_hash: None  # type: ignore[assignment]
    try:
        t0 = time.perf_counter()
        for p in payloads:
            ledger.post_evidence(cert["id"], "robot", "svc", p)
        dt = time.perf_counter() - t0
    finally:
        store.append_entries = real_append  # type: ignore[assignment]
        if tlog is not None:
            tlog.stop()
        w.dispose()
        r.dispose()
    return batches * BATCH / dt


def http_ingest_rate(srv: Server, robots: int, batches_each: int) -> float:
    with srv.client(srv.token("fleet")) as fleet:
        certs = [admit(fleet, mission(f"ing-{i}")) for i in range(robots)]
    tokens = [srv.token("robot", f"ing-{i}") for i in range(robots)]
    reqs = [[RawHTTP.request("POST", f"/v1/certificates/{c['id']}/evidence",
                             body([timing_tuple(c, b * BATCH + j, 5) for j in range(BATCH)]), tokens[i])
             for b in range(batches_each)] for i, c in enumerate(certs)]
    return robots * batches_each * BATCH / send_all([srv.port], reqs)[0]


def start_server(data_dir: Path, with_tree: bool) -> Server:
    if with_tree:
        return Server(data_dir).start()
    srv = Server(data_dir)
    script = data_dir.parent / f"{data_dir.name}-serve-without-tree.py"
    script.write_text(NO_TREE_SERVE)
    import app.localserver as ls

    real = ls.VERIROS
    # LocalServer runs [VERIROS, "serve", ...]: point it at a Python that runs the patched CLI instead.
    wrapper = data_dir.parent / f"{data_dir.name}-veriros"
    wrapper.write_text(f"#!/bin/sh\nexec {sys.executable} {script} \"$@\"\n")
    wrapper.chmod(0o755)
    ls.VERIROS = str(wrapper)
    try:
        return srv.start()
    finally:
        ls.VERIROS = real


def bench_ingest(tmp: Path, rows: list[tuple[str, str, str, str]]) -> None:
    rounds = 2 if QUICK else 4
    svc: dict[bool, list[float]] = {True: [], False: []}
    for i in range(rounds):
        for with_tree in (True, False) if i % 2 == 0 else (False, True):
            svc[with_tree].append(service_ingest(tmp / f"svc-{i}-{with_tree}", 60 if QUICK else 300, with_tree))
    a, b = statistics.median(svc[True]), statistics.median(svc[False])
    rows.append(("ledger service ingest, no HTTP, without tree (baseline)", f"{b:,.0f} tuples/s",
                 "median of " + ", ".join(f"{x:,.0f}" for x in svc[False]), ""))
    rows.append(("ledger service ingest, no HTTP, with tree + checkpoints", f"{a:,.0f} tuples/s",
                 f"{a / b:.2f}x baseline (runs " + ", ".join(f"{x:,.0f}" for x in svc[True]) + ")", ">= 0.9x"))
    http: dict[bool, list[float]] = {True: [], False: []}
    for i in range(rounds):
        for with_tree in (True, False) if i % 2 == 0 else (False, True):
            srv = start_server(tmp / f"http-{i}-{with_tree}", with_tree)
            try:
                http[with_tree].append(http_ingest_rate(srv, 8, 15 if QUICK else 50))
            finally:
                srv.stop()
    a, b = statistics.median(http[True]), statistics.median(http[False])
    rows.append(("HTTP ingest, 8 robots, without tree (baseline)", f"{b:,.0f} tuples/s",
                 "median of " + ", ".join(f"{x:,.0f}" for x in http[False]), ""))
    rows.append(("HTTP ingest, 8 robots, with tree + checkpoints", f"{a:,.0f} tuples/s",
                 f"{a / b:.2f}x baseline (runs " + ", ".join(f"{x:,.0f}" for x in http[True]) + ")", ">= 0.9x"))


# ---------------------------------------------------------------------------------------------------- proofs


def build_tree(path: Path, size: int) -> Any:
    """A database whose tree has `size` synthetic leaves, appended through the tile store in chunks."""
    from app.db import make_engine, upgrade
    from app.transparency import store

    url = f"sqlite:///{path}"
    upgrade(url)
    engine = make_engine(url)
    chunk = 65536
    done = 0
    while done < size:
        n = min(chunk, size - done)
        hashes = [hashlib.sha256(i.to_bytes(8, "big")).digest() for i in range(done, done + n)]
        with engine.begin() as conn:
            store.append_leaf_hashes(conn, done, hashes)
        done += n
    return engine


def time_proofs(engine: Any, size: int, n: int, cold: bool) -> list[float]:
    from app.transparency import store

    rng = random.Random(7)
    out = []
    with engine.connect() as conn:
        for _ in range(n):
            if cold:
                store.clear_caches()  # measure reads from the database, not memory
            idx = rng.randrange(size)
            t0 = time.perf_counter()
            proof = store.inclusion_proof(conn, idx, size)
            out.append(time.perf_counter() - t0)
            assert len(proof) >= 1
    return out


def bench_proof(tmp: Path, rows: list[tuple[str, str, str, str]]) -> None:
    big = 1_000_000 if QUICK else 10_000_000
    t0 = time.perf_counter()
    engine = build_tree(tmp / "big.db", big)
    build_s = time.perf_counter() - t0
    small = build_tree(tmp / "small.db", 1000)
    n = 200 if QUICK else 1000
    base_cold = time_proofs(small, 1000, n, cold=True)
    cold = time_proofs(engine, big, n, cold=True)
    warm = time_proofs(engine, big, n, cold=False)
    rows.append(("inclusion proof at 1 000 entries, cold tile cache (baseline)",
                 f"p50 {pct(base_cold, 50) * 1e3:.3f} ms", f"p99 {pct(base_cold, 99) * 1e3:.3f} ms", ""))
    rows.append((f"inclusion proof at {big:,} entries, cold tile cache", f"p50 {pct(cold, 50) * 1e3:.3f} ms",
                 f"p99 {pct(cold, 99) * 1e3:.3f} ms ({pct(cold, 50) / pct(base_cold, 50):.1f}x baseline)",
                 "<= 1 ms"))
    rows.append((f"inclusion proof at {big:,} entries, warm tile cache", f"p50 {pct(warm, 50) * 1e3:.3f} ms",
                 f"p99 {pct(warm, 99) * 1e3:.3f} ms", "<= 1 ms"))
    rows.append((f"  building the {big:,}-leaf tree through the tile store", f"{build_s:.1f} s",
                 f"{big / build_s:,.0f} leaves/s", ""))
    engine.dispose()
    small.dispose()


# ---------------------------------------------------------------------------------------------------- latency


def latency_with_proofs(srv: Server, rate: int, seconds: float, probes: int, *, need_proof: bool = True
                        ) -> dict[str, float]:
    """evidence -> signed status showing the change *with* a log proof of the entry that made it (or, for the
    baseline, `need_proof=False`: showing the change, proof or not)."""
    n_bg = 4
    with srv.client(srv.token("fleet")) as fleet:
        bg = [admit(fleet, mission(f"bg-{i}")) for i in range(n_bg)]
        probe = admit(fleet, mission("probe"))
    bg_tok = [srv.token("robot", f"bg-{i}") for i in range(n_bg)]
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
    pattern = [0, 5, 5, 5]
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
                        proof = st.get("log")
                        proven = proof is not None and proof["entry_seq"] > head
                        if st["evaluated_through"] >= head and st["status"] == want[k] and (proven or not need_proof):
                            visible.append(time.perf_counter() - t_ack)
                            break
                        time.sleep(0.002)
        elapsed = time.perf_counter() - t_start
    stop.set()
    for t in threads:
        t.join(timeout=30)
    return {"rate": sum(sent) / (elapsed + 1.0), "n": len(visible), "p50": pct(visible, 50),
            "p99": pct(visible, 99), "max": max(visible)}


def bench_latency(tmp: Path, rows: list[tuple[str, str, str, str]]) -> None:
    """With proofs at the default interval, and the baseline from the same server: the change visible at all."""
    srv = Server(tmp / "lat", env={"VERIROS_CHECKPOINT_INTERVAL_MS": "500"}).start()
    try:
        for need_proof in (False, True, False, True):  # interleaved: the machine's load moves
            lt = latency_with_proofs(srv, 5000, 10 if QUICK else 30, 40 if QUICK else 150, need_proof=need_proof)
            what = "with proofs (default interval 500 ms)" if need_proof else "baseline: the change, proof or not"
            rows.append((f"evidence -> status visible, {what}, {lt['rate']:,.0f} tuples/s ({lt['n']} changes)",
                         f"p99 {lt['p99'] * 1000:.0f} ms", f"p50 {lt['p50'] * 1000:.0f} ms, max {lt['max'] * 1000:.0f} ms",
                         "p99 <= 250 ms" if need_proof else "baseline"))
    finally:
        srv.stop()


def main() -> None:
    rows: list[tuple[str, str, str, str]] = []
    with tempfile.TemporaryDirectory(prefix="veriros-bench-tlog-") as tmp_s:
        tmp = Path(tmp_s)
        if ONLY in (None, "ingest"):
            bench_ingest(tmp, rows)
        if ONLY in (None, "proof"):
            bench_proof(tmp, rows)
        if ONLY in (None, "latency"):
            bench_latency(tmp, rows)
    width = max(len(r[0]) for r in rows)
    print(f"transparency log benchmarks ({os.cpu_count()} CPUs)")
    for r in rows:
        print(f"  {r[0]:<{width}}  {r[1]:>18}  {r[2]:<40} {r[3]}")


if __name__ == "__main__":
    main()
