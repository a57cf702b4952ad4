"""Random job sets for benchmarks: feasible by construction (each job's window holds its own EDF slot)."""

from __future__ import annotations

import random
from decimal import Decimal
from typing import Any


def feasible_jobs(n: int, seed: int = 1, load: float = 0.7) -> list[dict[str, Any]]:
    """n jobs laid out on a timeline with utilisation `load`, with releases and deadlines jittered outward."""
    rng = random.Random(seed)
    jobs = []
    t = Decimal(0)
    for i in range(n):
        c = Decimal(rng.randint(1, 400)) / 100
        gap = (c / Decimal(str(load)) - c).quantize(Decimal("0.01"))
        r = max(Decimal(0), t - Decimal(rng.randint(0, 300)) / 100)
        d = t + c + gap + Decimal(rng.randint(0, 300)) / 100
        jobs.append({"id": f"leg-{i}", "release": r, "wcet": c, "deadline": d})
        t += c + gap
    return jobs
