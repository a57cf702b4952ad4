"""SQLite with one API process vs PostgreSQL with one, two and four, side by side in ONE run (SPEC §16-§17).

Topology per configuration: N `veriros serve --no-worker` processes and one `veriros worker` on one
database; the load generator (this process, threads with keep-alive connections, see bench_ingest.RawHTTP)
spreads its connections round-robin over the N API processes. The PostgreSQL side runs four API processes
from the start and loads only the first N, so every configuration sees the same database (idle API
processes cost nothing); configurations are measured in rounds, in alternating order (1, 2, 4, then
4, 2, 1, ...), so that the growing ledger and the outside load fall on all of them alike, and each row is
the median over its rounds.

* ingestion: ROBOTS connections, each posting batches of 100 timing tuples to its own certificate (durable:
  202 after COMMIT, fsync on both databases);
* signed status: GET /v1/certificates/{id}/status from the same number of connections, for a fixed time.

CPU: for each measurement the delta of utime+stime from /proc of the API processes, the worker, the database
server (every process of the private PostgreSQL cluster: postmaster, backends, WAL writer, checkpointer;
nothing to count for SQLite, which runs inside the API and worker processes) and the load generator itself.

PostgreSQL is a private cluster (initdb + pg_ctl as the `postgres` OS user on a free 127.0.0.1 port, fsync
on, default settings), so that other users of a shared server neither load it nor show up in its CPU.

Usage: .venv/bin/python -m bench bench_pg   (or .venv/bin/python bench/bench_pg.py [--quick] [--rounds N])
"""

from __future__ import annotations

import hashlib
import json
import os
import statistics
import sys
import tempfile
import threading
import time
from pathlib import Path
from typing import Any

import httpx

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

from bench.bench_ingest import (  # noqa: E402
    BATCH,
    RawHTTP,
    admit,
    bare_sqlite,
    body,
    mission,
    query_rate,
    send_all,
    timing_tuple,
)
from tests.soak.cluster import Cluster  # noqa: E402
from tests.soak.pg import PrivatePostgres  # noqa: E402

QUICK = "--quick" in sys.argv
ROUNDS = int(sys.argv[sys.argv.index("--rounds") + 1]) if "--rounds" in sys.argv else (1 if QUICK else 3)
ROBOTS = 8                                   # concurrent connections, the same for every configuration
BATCHES = 8 if QUICK else 25                 # per robot per measurement: 100 tuples each
STATUS_S = 2.0 if QUICK else 5.0
BARE_BATCHES = 20 if QUICK else 60
PG_APIS = (1, 2, 4)
TICK = os.sysconf("SC_CLK_TCK")


# ---------------------------------------------------------------------------------------------------- CPU


def _proc_table() -> dict[int, tuple[int, float]]:
    """pid -> (ppid, utime+stime seconds) of every process now."""
    out: dict[int, tuple[int, float]] = {}
    for d in os.listdir("/proc"):
        if not d.isdigit():
            continue
        try:
            with open(f"/proc/{d}/stat") as f:
                fields = f.read().rsplit(")", 1)[1].split()
        except OSError:
            continue  # gone meanwhile
        out[int(d)] = (int(fields[1]), (int(fields[11]) + int(fields[12])) / TICK)
    return out


def _tree(table: dict[int, tuple[int, float]], roots: set[int]) -> float:
    """CPU seconds of `roots` and all their descendants alive now."""
    total = 0.0
    for pid, (_ppid, cpu) in table.items():
        p, seen = pid, 0
        while p and p not in roots and seen < 64:
            p, seen = table.get(p, (0, 0.0))[0], seen + 1
        if p in roots:
            total += cpu
    return total


class CpuMeter:
    """utime+stime of named process groups, sampled before and after a measurement."""

    def __init__(self, groups: dict[str, Any]) -> None:
        self.groups = groups  # name -> callable returning the group's root pids now

    def sample(self) -> dict[str, float]:
        table = _proc_table()
        out = {name: _tree(table, set(roots())) for name, roots in self.groups.items()}
        out["load generator"] = table.get(os.getpid(), (0, 0.0))[1]
        return out


def delta(before: dict[str, float], after: dict[str, float]) -> dict[str, float]:
    # A process restarted in between would make its group's figure drop; none is restarted here.
    return {k: max(0.0, after[k] - before[k]) for k in before}


# ---------------------------------------------------------------------------------------------------- baselines


def bare_pg(url: str, batches: int, connections: int = 1) -> float:
    """Tuples/s of a bare chained-insert loop on PostgreSQL, SPEC §17's baseline shape: per batch take the
    advisory lock, read the head, insert 100 rows each hashing the previous one, COMMIT (fsync); `connections`
    loops at once contend for the lock as API processes do."""
    import psycopg

    conninfo = url.replace("postgresql+psycopg://", "postgresql://", 1)
    with psycopg.connect(conninfo, autocommit=True) as c:
        c.execute("CREATE TABLE IF NOT EXISTS bare (seq BIGINT PRIMARY KEY, kind TEXT, cid TEXT, body TEXT, "
                  "rec TEXT, prev TEXT, h TEXT)")
    row_body = json.dumps(timing_tuple({"payload": {"pta": {"hash": "sha256:" + "a" * 64}}}, 17, 1.9),
                          sort_keys=True, separators=(",", ":"))

    def loop() -> None:
        with psycopg.connect(conninfo) as c:
            for _ in range(batches):
                with c.transaction():
                    c.execute("SELECT pg_advisory_xact_lock(1)")
                    last = c.execute("SELECT seq, h FROM bare ORDER BY seq DESC LIMIT 1").fetchone()
                    seq, prev = last if last else (0, "0" * 64)
                    rows = []
                    for _ in range(BATCH):
                        seq += 1
                        h = hashlib.sha256(f"{prev}|{seq}|evidence|{row_body}".encode()).hexdigest()
                        rows.append((seq, "evidence", "cert_" + "0" * 24, row_body, "2025-01-01T00:00:00Z", prev, h))
                        prev = h
                    with c.cursor() as cur:
                        cur.executemany("INSERT INTO bare VALUES (%s, %s, %s, %s, %s, %s, %s)", rows)

    threads = [threading.Thread(target=loop) for _ in range(connections)]
    t0 = time.perf_counter()
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    return connections * batches * BATCH / (time.perf_counter() - t0)


# ---------------------------------------------------------------------------------------------------- load


def ingest(cluster: Cluster, n_apis: int, certs: list[dict[str, Any]], tokens: list[str],
           first_seq: int) -> float:
    """Tuples/s with ROBOTS connections over the first `n_apis` API processes, BATCHES batches each."""
    reqs = [[RawHTTP.request("POST", f"/v1/certificates/{c['id']}/evidence",
                             body([timing_tuple(c, first_seq + b * BATCH + j, 5) for j in range(BATCH)]), tokens[i])
             for b in range(BATCHES)] for i, c in enumerate(certs)]
    return ROBOTS * BATCHES * BATCH / send_all([s.port for s in cluster.apis[:n_apis]], reqs)[0]


def status_rate(cluster: Cluster, n_apis: int, paths: list[str]) -> float:
    ports = [s.port for s in cluster.apis[:n_apis]]
    return query_rate(cluster.apis[0], paths, ROBOTS, STATUS_S, ports=ports)


def wait_worker(cluster: Cluster, auditor: str, cert_ids: list[str], timeout: float = 300) -> None:
    """Let the worker finish the previous measurement's evidence, so it does not spill into the next one."""
    with httpx.Client(base_url=cluster.apis[0].url, headers={"Authorization": f"Bearer {auditor}"}, timeout=60,
                      trust_env=False) as c:
        head = c.get("/v1/ledger/head").json()["seq"]
        deadline = time.monotonic() + timeout
        while min(c.get(f"/v1/certificates/{cid}/status").json()["evaluated_through"] for cid in cert_ids) < head:
            assert time.monotonic() < deadline, "the worker did not catch up"
            time.sleep(0.2)


class LockSampler:
    """Samples the write lock (the advisory lock every write transaction takes) every 10 ms while running:
    the share of samples in which it is held, and how many transactions wait for it on average."""

    QUERY = ("SELECT count(*) FILTER (WHERE granted), count(*) FILTER (WHERE NOT granted) FROM pg_locks "
             "WHERE locktype = 'advisory' AND database = (SELECT oid FROM pg_database "
             "WHERE datname = current_database())")

    def __init__(self, url: str | None) -> None:
        self.url = url
        self.samples: list[tuple[int, int]] = []
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None

    def __enter__(self) -> "LockSampler":
        if self.url:
            self._thread = threading.Thread(target=self._run)
            self._thread.start()
        return self

    def _run(self) -> None:
        import psycopg

        with psycopg.connect(self.url.replace("postgresql+psycopg://", "postgresql://", 1),  # type: ignore[union-attr]
                             autocommit=True) as c:
            while not self._stop.wait(0.01):
                held, waiting = c.execute(self.QUERY).fetchone()  # type: ignore[misc]
                self.samples.append((int(held), int(waiting)))

    def __exit__(self, *_exc: Any) -> None:
        self._stop.set()
        if self._thread:
            self._thread.join()

    def figures(self) -> dict[str, float]:
        n = max(1, len(self.samples))
        return {"held": sum(1 for h, _ in self.samples if h) / n, "waiting": sum(w for _, w in self.samples) / n}


class Setup:
    """One database with its API processes and worker, the certificates and tokens the load uses."""

    def __init__(self, name: str, data_dir: Path, db_url: str | None, apis: int, server_pids: Any) -> None:
        self.name = name
        self.db_url = db_url
        self.cluster = Cluster(data_dir, db_url, apis=apis, workers=1).start()
        try:
            self._prepare(server_pids)
        except BaseException:
            self.cluster.stop()
            raise

    def _prepare(self, server_pids: Any) -> None:
        self.meter = CpuMeter({
            "API processes": lambda: [s.proc.pid for s in self.cluster.apis if s.proc],
            "worker": lambda: [w.proc.pid for w in self.cluster.workers if w.proc],
            "database server": server_pids,
        })
        fleet = self.cluster.token("fleet")
        self.auditor = self.cluster.token("auditor")
        with httpx.Client(base_url=self.cluster.apis[0].url, headers={"Authorization": f"Bearer {fleet}"},
                          timeout=120, trust_env=False) as c:
            self.certs = [admit(c, mission(f"pg-{i}")) for i in range(ROBOTS)]
            self.queried = [admit(c, mission(f"q-{i}")) for i in range(20)]
        self.tokens = [self.cluster.token("robot", f"pg-{i}") for i in range(ROBOTS)]
        self.paths = [f"/v1/certificates/{c['id']}/status" for c in self.queried]
        self.next_seq = 1
        self.results: dict[int, dict[str, list[Any]]] = {}

    def measure(self, n_apis: int) -> None:
        wait_worker(self.cluster, self.auditor, [c["id"] for c in self.certs])
        r = self.results.setdefault(n_apis, {"ingest": [], "ingest_cpu": [], "status": [], "status_cpu": [],
                                             "lock": []})
        first = self.ledger_sql("SELECT COALESCE(MAX(seq), 0) FROM ledger_entries") + 1
        before, t0 = self.meter.sample(), time.perf_counter()
        with LockSampler(self.db_url) as lock:
            r["ingest"].append(ingest(self.cluster, n_apis, self.certs, self.tokens, self.next_seq))
        wall = time.perf_counter() - t0
        r["lock"].append(lock.figures())
        # One write transaction stamps all its entries with one recorded_at: distinct stamps = group commits.
        commits = self.ledger_sql("SELECT COUNT(DISTINCT recorded_at) FROM ledger_entries "
                                  f"WHERE kind = 'evidence' AND seq >= {first}")
        r.setdefault("per_commit", []).append(ROBOTS * BATCHES / max(1, commits))
        self.next_seq += BATCHES * BATCH
        r["ingest_cpu"].append({k: v / wall for k, v in delta(before, self.meter.sample()).items()})
        wait_worker(self.cluster, self.auditor, [c["id"] for c in self.certs])
        before, t0 = self.meter.sample(), time.perf_counter()
        r["status"].append(status_rate(self.cluster, n_apis, self.paths))
        wall = time.perf_counter() - t0
        r["status_cpu"].append({k: v / wall for k, v in delta(before, self.meter.sample()).items()})

    def ledger_sql(self, query: str) -> int:
        from sqlalchemy import create_engine, text

        engine = create_engine(self.cluster.settings().database_url)
        try:
            with engine.connect() as c:
                return int(c.execute(text(query)).scalar_one())
        finally:
            engine.dispose()

    def stop(self) -> None:
        self.cluster.stop()


def cores_busy(samples: list[dict[str, float]]) -> dict[str, float]:
    """Median CPU per group over the samples, in cores (CPU seconds per second of wall time)."""
    return {k: statistics.median(s[k] for s in samples) for k in samples[0]}


def cpu_text(c: dict[str, float]) -> str:
    parts = [f"{k} {v:.2f}" for k, v in c.items() if k != "database server" or v > 0]
    return ", ".join(parts) + f"; total {sum(c.values()):.2f} of {os.cpu_count()}"


def main() -> None:
    why = PrivatePostgres.unavailable()
    if why:
        print(f"bench_pg skipped: {why}")
        return
    loads = [os.getloadavg()[0]]
    with tempfile.TemporaryDirectory(prefix="veriros-bench-pg-") as tmp_s:
        tmp = Path(tmp_s)
        pg = PrivatePostgres().init()
        setups: list[Setup] = []
        try:
            postmaster = lambda: [int((pg.data / "postmaster.pid").read_text().split()[0])]  # noqa: E731
            setups.append(Setup("SQLite", tmp / "sqlite", None, 1, lambda: []))
            setups.append(Setup("PostgreSQL", tmp / "pg", pg.database("veriros_bench"), max(PG_APIS), postmaster))
            sqlite, pgs = setups
            bare_url = pg.database("veriros_bare")
            bare: dict[str, list[float]] = {"sqlite": [], "pg1": [], "pg2": []}
            for rnd in range(ROUNDS):
                bare["sqlite"].append(bare_sqlite(tmp / f"bare-{rnd}.db", BARE_BATCHES, chained=True))
                bare["pg1"].append(bare_pg(bare_url, BARE_BATCHES))
                bare["pg2"].append(bare_pg(bare_url, BARE_BATCHES // 2, connections=2))
                order = PG_APIS if rnd % 2 == 0 else tuple(reversed(PG_APIS))
                sqlite.measure(1)
                for n in order:
                    pgs.measure(n)
                loads.append(os.getloadavg()[0])
                print(f"  round {rnd + 1}/{ROUNDS} done (load average {loads[-1]:.1f})", flush=True)
        finally:
            for s in setups:
                s.stop()
            pg.destroy()
    rows: list[tuple[str, str, str, str]] = []
    b_sqlite, b_pg1, b_pg2 = (statistics.median(bare[k]) for k in ("sqlite", "pg1", "pg2"))
    rows.append(("bare SQLite chained-insert loop, 100/txn, durable", f"{b_sqlite:,.0f} tuples/s", "baseline", ""))
    rows.append(("bare PostgreSQL chained-insert loop, 1 connection", f"{b_pg1:,.0f} tuples/s",
                 f"{b_pg1 / b_sqlite:.2f}x bare SQLite", ""))
    rows.append(("bare PostgreSQL chained-insert loop, 2 connections", f"{b_pg2:,.0f} tuples/s",
                 f"{b_pg2 / b_pg1:.2f}x 1 connection", "one advisory lock: appends serialised"))
    base = statistics.median(sqlite.results[1]["ingest"])
    base_q = statistics.median(sqlite.results[1]["status"])
    one = statistics.median(pgs.results[1]["ingest"])
    one_q = statistics.median(pgs.results[1]["status"])
    rows.append(("SQLite, 1 API process: ingestion", f"{base:,.0f} tuples/s", f"{base / b_sqlite:.2f}x bare SQLite",
                 cpu_text(cores_busy(sqlite.results[1]["ingest_cpu"]))))
    for n in PG_APIS:
        v = statistics.median(pgs.results[n]["ingest"])
        rows.append((f"PostgreSQL, {n} API process{'es' if n > 1 else ''}: ingestion", f"{v:,.0f} tuples/s",
                     f"{v / one:.2f}x PG-1, {v / base:.2f}x SQLite, {v / b_pg1:.2f}x bare PG", cpu_text(cores_busy(pgs.results[n]["ingest_cpu"]))))
    rows.append(("SQLite, 1 API process: signed status", f"{base_q:,.0f} req/s", "baseline",
                 cpu_text(cores_busy(sqlite.results[1]["status_cpu"]))))
    for n in PG_APIS:
        v = statistics.median(pgs.results[n]["status"])
        rows.append((f"PostgreSQL, {n} API process{'es' if n > 1 else ''}: signed status", f"{v:,.0f} req/s",
                     f"{v / one_q:.2f}x PG-1, {v / base_q:.2f}x SQLite",
                     cpu_text(cores_busy(pgs.results[n]["status_cpu"]))))
    two = statistics.median(pgs.results[2]["ingest"]) / one
    width = max(len(r[0]) for r in rows)
    print(f"SQLite vs PostgreSQL, {ROBOTS} connections, batches of {BATCH}, {ROUNDS} round(s), median per row; "
          f"{os.cpu_count()} CPUs, load average {min(loads):.1f}-{max(loads):.1f} during the run")
    print("  CPU in cores busy during the measurement: API processes, worker, database server, load generator")
    for r in rows:
        print(f"  {r[0]:<{width}}  {r[1]:>16}  {r[2]:<38} {r[3]}")
    print(f"  batches per write transaction (group commit), median: SQLite 1 API "
          f"{statistics.median(sqlite.results[1]['per_commit']):.1f}; PostgreSQL "
          + ", ".join(f"{n} API {statistics.median(pgs.results[n]['per_commit']):.1f}" for n in PG_APIS))
    for n in PG_APIS:
        locks = pgs.results[n]["lock"]
        print(f"  write lock during PostgreSQL ingestion, {n} API: held in "
              f"{statistics.median(x['held'] for x in locks):.0%} of 10 ms samples, "
              f"{statistics.median(x['waiting'] for x in locks):.1f} transactions waiting on average")
    for n in PG_APIS:
        print(f"  per round, PostgreSQL {n} API: ingestion "
              + ", ".join(f"{x:,.0f}" for x in pgs.results[n]["ingest"])
              + "; status " + ", ".join(f"{x:,.0f}" for x in pgs.results[n]["status"]))
    print(f"  goal: PostgreSQL 2 API processes >= 1.5x one for ingestion: {two:.2f}x, "
          f"{'met' if two >= 1.5 else 'NOT met'}")


if __name__ == "__main__":
    main()
