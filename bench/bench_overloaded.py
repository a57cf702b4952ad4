"""A heavily overloaded 100 000-job rejection (SPEC §17): its size with violations capped at 1 000 ids each,
against the same rejection with every id listed (the previous wire form), built in this process.

Usage: python bench/bench_overloaded.py [n]   (default 100 000)
"""

from __future__ import annotations

import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from app import jsonio  # noqa: E402
from app.certificates.payload import rejection_json, window_json  # noqa: E402
from app.gate import service  # noqa: E402
from app.gate.model import JobSet  # noqa: E402


def overloaded(n: int) -> JobSet:
    """n unit jobs released at 0 with deadlines spread over [1, n/2]: every window [0, t2] is violated."""
    return JobSet.from_tuples([(f"leg-{i}", 0, 1, 1 + (i * 7919) % (n // 2)) for i in range(n)])


def main(n: int) -> None:
    js = overloaded(n)
    t0 = time.perf_counter()
    d = service.decide(js, service.GateOptions(max_hints=5, repair_iterations=1))
    decide_s = time.perf_counter() - t0
    assert isinstance(d, service.Rejected)
    t0 = time.perf_counter()
    capped = jsonio.dumps(rejection_json(d)).encode()
    capped_s = time.perf_counter() - t0
    body = rejection_json(d)
    body["violations"] = [window_json(js, w) for w in d.analysis.violations]
    t0 = time.perf_counter()
    full = jsonio.dumps(body).encode()
    full_s = time.perf_counter() - t0
    v = d.analysis.violations
    print(f"{n} jobs overloaded: decided in {decide_s:.2f} s; {len(v)} violations holding "
          f"{min(len(w.jobs) for w in v)}-{max(len(w.jobs) for w in v)} jobs; core {len(d.core.jobs)} jobs")
    print(f"rejection with violations capped at 1 000 ids: {len(capped) / 1e6:.1f} MB (written in {capped_s:.2f} s)")
    print(f"baseline, every id listed: {len(full) / 1e6:.1f} MB (written in {full_s:.2f} s);"
          f" {len(full) / len(capped):.1f}x larger")


if __name__ == "__main__":
    numbers = [int(a) for a in sys.argv[1:] if a.isdigit()]  # `python -m bench NAME` passes NAME along
    main(numbers[0] if numbers else 100_000)
