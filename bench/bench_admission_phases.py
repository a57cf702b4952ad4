"""Where a large admission's time goes: each phase of `POST /v1/admissions` timed in one process.

Wall and CPU time of this process per phase (parse, validation, the gate, the payload, JSON, signing), with
Z3 in `VERIROS_GATE_WORKERS`-style worker processes (argument 2, default 2; 0 = in this process), so the
API-process CPU can be told apart from Z3's. Storing and HTTP are not included.

Usage: python bench/bench_admission_phases.py [n] [workers]   (default 100 000 jobs, 2 workers)
"""

from __future__ import annotations

import sys
import tempfile
import time
from collections.abc import Callable
from datetime import datetime, timezone
from pathlib import Path
from typing import TypeVar

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from app import jsonio  # noqa: E402
from app.certificates import payload  # noqa: E402
from app.certificates.schemas import AdmissionRequest  # noqa: E402
from app.certificates.service import evaluate  # noqa: E402
from app.certs import jws  # noqa: E402
from app.certs.keys import KeyStore  # noqa: E402
from app.gate import parallel, service  # noqa: E402
from bench.jobsets import feasible_jobs  # noqa: E402

T = TypeVar("T")


def phase(name: str, fn: Callable[[], T]) -> T:
    cpu, wall = time.process_time(), time.perf_counter()
    out = fn()
    print(f"{name:34s} wall {time.perf_counter() - wall:6.2f} s   CPU of this process {time.process_time() - cpu:6.2f} s",
          flush=True)
    return out


def main(n: int, workers: int) -> None:
    parallel.start(workers)
    time.sleep(5)  # let the workers spawn and load Z3, as they do at server start
    body = jsonio.dumps({"robot_id": "bench", "jobs": feasible_jobs(n)}).encode()
    obj = phase("parse JSON", lambda: jsonio.loads(body))
    req = phase("request validation (pydantic)", lambda: AdmissionRequest.model_validate(obj))
    decision, policy, props = phase("validation + gate (Z3 elsewhere)",
                                    lambda: evaluate(req, max_jobs=10**6, opts=service.GateOptions()))
    assert isinstance(decision, service.Admitted)
    print(f"  cert_quality {decision.cert_quality}; {decision.smt.reason}")
    props = payload.with_min_slack(props, decision.jobset, decision.analysis)
    doc = phase("certificate payload", lambda: payload.build_payload(
        req, decision, cert_id="cert_bench", ca_name="bench", now=datetime.now(timezone.utc), policy=policy,
        properties=props))
    text = phase("payload to JSON", lambda: jsonio.dumps(doc))
    keys = KeyStore(Path(tempfile.mkdtemp()))
    keys.ensure()
    token = phase("sign", lambda: jws.sign_encoded(text.encode(), typ="veriros-cert+jwt", keystore=keys))
    phase("response to JSON", lambda: jsonio.dumps_bytes({"certificate": {"jws": token,
                                                                           "payload": jsonio.RawJSON(text)}}))
    parallel.stop()


if __name__ == "__main__":
    numbers = [int(a) for a in sys.argv[1:] if a.isdigit()]  # `python -m bench NAME` passes NAME along
    main(numbers[0] if numbers else 100_000, numbers[1] if len(numbers) > 1 else 2)
