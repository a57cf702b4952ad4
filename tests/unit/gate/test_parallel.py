"""Witness parts checked by worker processes (app/gate/parallel.py), and the in-process fallback."""

from __future__ import annotations

import os
import signal
from collections.abc import Iterator
from pathlib import Path

import pytest

from app.gate import parallel, pdc, witness
from app.gate.model import JobSet

TIMEOUT_MS = 20_000


def big_set(n: int) -> JobSet:
    """n unit jobs, two per 3 time units: many short busy periods."""
    return JobSet.from_tuples([(f"j{i}", 3 * (i // 2), 1, 3 * (i // 2) + 4) for i in range(n)])


@pytest.fixture
def pool() -> Iterator[None]:
    parallel.stop()
    parallel.start(2)
    yield
    parallel.stop()


@pytest.mark.slow
def test_parts_are_checked_in_worker_processes(pool: None) -> None:
    js = big_set(parallel.POOL_MIN_JOBS + 2000)
    a = pdc.analyse(js)
    plan = witness.plan_of(js, a)
    assert len(plan.parts) >= 3
    assert parallel.workers() == 2
    results = parallel.submit(plan.parts, TIMEOUT_MS).results()
    assert [r.answer for r in results] == ["sat"] * len(plan.parts)
    # the same text as written in this process: what the pool checked is what is stored
    assert [r.script for r in results] == [witness.part_script(p) for p in plan.parts]


def test_without_a_pool_parts_are_checked_here() -> None:
    parallel.stop()
    assert parallel.workers() == 0
    js = big_set(parallel.POOL_MIN_JOBS + 10)
    plan = witness.plan_of(js, pdc.analyse(js))
    results = parallel.submit(plan.parts, TIMEOUT_MS).results()
    assert [r.answer for r in results] == ["sat"] * len(plan.parts)


def test_starting_twice_or_with_no_workers_is_harmless() -> None:
    parallel.stop()
    parallel.start(0)
    assert parallel.workers() == 0
    parallel.start(1)
    parallel.start(3)
    assert parallel.workers() == 1
    parallel.stop()
    parallel.stop()
    assert parallel.workers() == 0


def pool_processes() -> list[int]:
    """This process's children that are spawned multiprocessing workers."""
    me = os.getpid()
    out = []
    for entry in Path("/proc").iterdir():
        if not entry.name.isdigit():
            continue
        try:
            ppid = int((entry / "stat").read_text().rsplit(")", 1)[1].split()[1])
            cmd = (entry / "cmdline").read_bytes()
        except OSError:
            continue
        if ppid == me and b"spawn_main" in cmd:
            out.append(int(entry.name))
    return out


@pytest.mark.slow
def test_a_dead_worker_is_replaced_and_the_parts_still_checked(pool: None) -> None:
    js = big_set(parallel.POOL_MIN_JOBS + 2000)
    plan = witness.plan_of(js, pdc.analyse(js))
    assert [r.answer for r in parallel.submit(plan.parts, TIMEOUT_MS).results()] == ["sat"] * len(plan.parts)
    victims = pool_processes()
    assert len(victims) == 2
    os.kill(victims[0], signal.SIGKILL)
    results = parallel.submit(plan.parts, TIMEOUT_MS).results()
    assert [r.answer for r in results] == ["sat"] * len(plan.parts)
    assert parallel.workers() == 2
    assert [r.answer for r in parallel.submit(plan.parts, TIMEOUT_MS).results()] == ["sat"] * len(plan.parts)
