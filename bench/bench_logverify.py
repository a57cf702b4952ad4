"""`veriros log verify` of a 1 000 000-entry log: root, tiles, chain and policy replay (SPEC §17: <= 60 s).

Set-up (not timed): a CA data directory filled in-process through the ledger service (the tree is kept in the
ledger's own transaction, as in production) with 10 certificates, batches of 1000 timing tuples in which every
250th fails (so the worker writes degrade/recover status changes), and the policy worker drained; then a real
`veriros serve` on it, which publishes the checkpoint.

Timed, in the same run, each as a separate `veriros log verify` process against that server:
* the full audit (`--token` auditor: tiles, root, chain compared with the CA's, policy replay);
* without the policy replay (`--no-replay`);
* baseline: a process fetching every entry bundle the same way (4 requests in flight) and doing nothing
  else: the HTTP floor any tlog-tiles monitor pays, so the ratio shows what the checks themselves cost.

Usage: .venv/bin/python bench/bench_logverify.py [--quick] [--size N] [--data DIR]
(--data keeps the built data directory in DIR and reuses it on the next run, to repeat the timings.)
"""

from __future__ import annotations

import json
import subprocess
import sys
import tempfile
import time
from pathlib import Path
from typing import Any

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

from tests.e2e.conftest import VERIROS, Server  # noqa: E402

QUICK = "--quick" in sys.argv
SIZE = int(sys.argv[sys.argv.index("--size") + 1]) if "--size" in sys.argv else (100_000 if QUICK else 1_000_000)
DATA = Path(sys.argv[sys.argv.index("--data") + 1]) if "--data" in sys.argv else None
CERTS = 10
BATCH = 1000

FETCH_ONLY = """
import sys, time
from app.transparency.monitor import LogClient, tile_path
server, size = sys.argv[1], int(sys.argv[2])
client = LogClient(server)
full, rest = divmod(size, 256)
jobs = [(tile_path("entries", n, None if n < full else rest),) for n in range(full + (1 if rest else 0))]
got = 0
for fetched in client.prefetch(jobs):
    got += sum(len(x or b"") for x in fetched)
client.close()
print(got)
"""


def build(data_dir: Path, size: int) -> None:
    """Fill a data directory with `size` ledger entries (admissions, evidence, the worker's status changes)."""
    from decimal import Decimal

    from app import jsonio
    from app.certificates.schemas import AdmissionRequest
    from app.certificates.service import Lifecycle
    from app.certs.keys import KeyStore
    from app.config import Settings
    from app.db import make_engine, upgrade
    from app.ledger.core import Ledger
    from app.ledger.repository import head
    from app.policy.worker import PolicyWorker

    settings = Settings(data_dir=data_dir)
    data_dir.mkdir(parents=True, exist_ok=True)
    upgrade(settings.database_url)
    w, r = make_engine(settings.database_url), make_engine(settings.database_url, begin="DEFERRED")
    ks = KeyStore(data_dir)
    ks.ensure()
    ledger = Ledger(w, r)
    lifecycle = Lifecycle(w, r, ks, ledger, settings)
    certs: list[dict[str, Any]] = []
    for i in range(CERTS):
        req = {"robot_id": f"amr-{i}", "mission_id": f"bench-{i}", "jobs": [
            {"id": "leg-1", "release": 0, "wcet": 1, "deadline": 10}], "policy": {"k": 3, "delta_rev_s": 10**6}}
        out = lifecycle.admit(AdmissionRequest.model_validate(req))
        certs.append(jsonio.loads(jsonio.dumps(out.document))["certificate"])
    worker = PolicyWorker(w, r)
    seqs = [0] * CERTS
    b = 0
    while True:
        with r.connect() as conn:
            n = head(conn).seq
        if n >= size:
            break
        worker.run_once()
        cert = certs[b % CERTS]
        i = b % CERTS
        tuples = []
        for _ in range(min(BATCH, size - n)):
            seqs[i] += 1
            rob = "0" if seqs[i] % 250 == 0 else "5"
            tuples.append({"seq": seqs[i], "t": Decimal(seqs[i]) / 100, "property_id": "leg_deadlines",
                           "job_id": "leg-1", "robustness": Decimal(rob), "pta_hash": cert["payload"]["pta"]["hash"]})
        ledger.post_evidence(cert["id"], "robot", f"amr-{i}", {"tuples": tuples})
        b += 1
    worker.drain(timeout=3600)
    worker.stop()
    w.dispose()
    r.dispose()


def timed(args: list[str]) -> tuple[float, subprocess.CompletedProcess[str]]:
    t0 = time.perf_counter()
    out = subprocess.run(args, capture_output=True, text=True, timeout=3600)
    return time.perf_counter() - t0, out


def main() -> None:
    with tempfile.TemporaryDirectory(prefix="bench-logverify-") as tmp:
        data = DATA or Path(tmp) / "ca"
        if not (data / "veriros.db").exists():
            t0 = time.perf_counter()
            build(data, SIZE)
            print(f"built {SIZE:,} entries in {time.perf_counter() - t0:.1f} s", flush=True)
        srv = Server(data).start()
        try:
            auditor = srv.token("auditor")
            deadline = time.monotonic() + 600
            with srv.client(auditor) as c:
                while True:
                    head = c.get("/v1/ledger/head").json()["seq"]
                    size = int(c.get("/v1/log/checkpoint").text.split("\n")[1])
                    if size >= head:
                        break
                    assert time.monotonic() < deadline, "no checkpoint covers the ledger"
                    time.sleep(0.2)
            base_s, base = timed([sys.executable, "-c", FETCH_ONLY, srv.url, str(size)])
            assert base.returncode == 0, base.stderr
            full_s, full = timed([VERIROS, "log", "verify", "--server", srv.url, "--token", auditor, "--json"])
            assert full.returncode == 0, full.stdout + full.stderr
            lean_s, lean = timed([VERIROS, "log", "verify", "--server", srv.url, "--no-replay", "--json"])
            assert lean.returncode == 0, lean.stdout + lean.stderr
        finally:
            srv.stop()
    result = json.loads(full.stdout)
    rows = [
        ("fetch every entry bundle, no checks (baseline)", f"{base_s:.1f} s", "", ""),
        ("`veriros log verify --no-replay` (signature, leaves, tiles, root, chain)", f"{lean_s:.1f} s",
         f"{lean_s / base_s:.2f}x baseline", ""),
        ("`veriros log verify` full (+ policy replay, chain vs CA)", f"{full_s:.1f} s",
         f"{full_s / base_s:.2f}x baseline; {result['replay']['status_entries_confirmed']:,} status entries "
         f"re-derived from {result['replay']['evidence']:,} evidence entries", "<= 60 s"),
    ]
    print(f"\n| log verify, {size:,} entries | time | vs baseline | target |")
    print("| --- | --- | --- | --- |")
    for r in rows:
        print("| " + " | ".join(r) + " |")


if __name__ == "__main__":
    main()
