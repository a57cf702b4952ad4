"""Frozen values the gate works on.

A `JobSet` holds the request's jobs as exact Decimals and, for computation, as integers scaled by one
common power of ten (`scale`), so every sum and comparison in the gate is exact integer arithmetic.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from decimal import Decimal
from typing import Iterable, Sequence

from app.numbers import EXACT, decimals_of, from_scaled, to_scaled


def _places(v: Decimal) -> int:
    """Digits after the point as written (trailing zeros included: a finer scale is harmless, and str() is fast)."""
    text = str(v)
    if "E" in text or "e" in text:
        return decimals_of(v)
    point = text.find(".")
    return 0 if point < 0 else len(text) - point - 1


def _scale(v: Decimal, places: int) -> int:
    # scaleb only moves the exponent; the exact context keeps any coefficient unrounded.
    return int(v.scaleb(places, EXACT))


@dataclass(frozen=True, slots=True)
class Job:
    id: str
    release: Decimal
    wcet: Decimal
    deadline: Decimal


@dataclass(frozen=True)
class JobSet:
    """Jobs in request order plus their scaled-integer form.

    `r[i]`, `c[i]`, `d[i]` are release, WCET and deadline of job i times `scale = 10**places`, with
    `places` the most decimal places any value of the set has, so all three are exact integers.
    """

    jobs: tuple[Job, ...]
    places: int
    r: tuple[int, ...] = field(repr=False)
    c: tuple[int, ...] = field(repr=False)
    d: tuple[int, ...] = field(repr=False)

    @classmethod
    def of(cls, jobs: Iterable[Job]) -> "JobSet":
        jobs = tuple(jobs)
        places = 0
        for j in jobs:
            for v in (j.release, j.wcet, j.deadline):
                p = _places(v)
                if p > places:
                    places = p
        return cls(
            jobs=jobs,
            places=places,
            r=tuple(_scale(j.release, places) for j in jobs),
            c=tuple(_scale(j.wcet, places) for j in jobs),
            d=tuple(_scale(j.deadline, places) for j in jobs),
        )

    @classmethod
    def from_tuples(cls, rows: Sequence[tuple[str, object, object, object]]) -> "JobSet":
        """Convenience for tests: (id, release, wcet, deadline) with numbers as str/int/Decimal."""
        return cls.of(Job(i, Decimal(str(r)), Decimal(str(c)), Decimal(str(d))) for i, r, c, d in rows)

    def __len__(self) -> int:
        return len(self.jobs)

    @property
    def scale(self) -> int:
        scale: int = 10**self.places
        return scale

    def to_int(self, d: Decimal) -> int:
        """A Decimal with at most `places` decimals in this set's scaled-integer units."""
        return to_scaled(d, self.places)

    @property
    def ids(self) -> tuple[str, ...]:
        return tuple(j.id for j in self.jobs)

    def dec(self, v: int) -> Decimal:
        """A scaled integer back as an exact Decimal (scale is a power of ten, so this is exact)."""
        return from_scaled(v, self.places)

    def replace_job(self, index: int, *, release: Decimal | None = None, wcet: Decimal | None = None,
                    deadline: Decimal | None = None) -> "JobSet":
        j = self.jobs[index]
        new = Job(j.id,
                  j.release if release is None else release,
                  j.wcet if wcet is None else wcet,
                  j.deadline if deadline is None else deadline)
        return JobSet.of(self.jobs[:index] + (new,) + self.jobs[index + 1:])

    def subset(self, indices: Iterable[int]) -> "JobSet":
        """The jobs at `indices`, in request order (scale kept, so values stay comparable)."""
        idx = sorted(set(indices))
        return JobSet(jobs=tuple(self.jobs[i] for i in idx), places=self.places,
                      r=tuple(self.r[i] for i in idx), c=tuple(self.c[i] for i in idx),
                      d=tuple(self.d[i] for i in idx))
