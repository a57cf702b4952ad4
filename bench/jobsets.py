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


def one_busy_period(n: int, seed: int = 1) -> list[dict[str, Any]]:
    """n jobs back to back with no idle time at all (utilisation 1 until the last job ends): ONE busy period.

    Each job is released before the previous one's slot ends and its deadline lies past its own slot, so
    the processor never idles; the witness can still be cut between jobs that no preempted job spans.
    """
    rng = random.Random(seed)
    jobs = []
    t = Decimal(0)
    for i in range(n):
        c = Decimal(rng.randint(1, 400)) / 100
        r = max(Decimal(0), t - Decimal(rng.randint(0, 300)) / 100)
        d = t + c + Decimal(rng.randint(0, 300)) / 100
        jobs.append({"id": f"leg-{i}", "release": r, "wcet": c, "deadline": d})
        t += c
    return jobs


def common_deadline(n: int) -> list[dict[str, Any]]:
    """n jobs released together with one common deadline, the sum of their WCETs (min_slack 0): ONE busy
    period whose tightest window is the whole schedule (a mission with only an overall deadline)."""
    rng = random.Random(n)
    wcets = [Decimal(rng.randint(1, 400)) / 100 for _ in range(n)]
    deadline = sum(wcets, Decimal(0))
    return [{"id": f"leg-{i}", "release": Decimal(0), "wcet": c, "deadline": deadline} for i, c in enumerate(wcets)]


def unsplittable(n: int) -> list[dict[str, Any]]:
    """One long job preempted by n - 1 short ones from start to end: it is in progress the whole time, so
    the witness has no moment to cut at and stays one part."""
    jobs = [{"id": "long", "release": Decimal(0), "wcet": Decimal(n), "deadline": Decimal(10 * n)}]
    jobs += [{"id": f"leg-{i}", "release": Decimal(2 * i), "wcet": Decimal(1), "deadline": Decimal(2 * i + 1)}
             for i in range(1, n)]
    return jobs
