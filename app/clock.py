"""One source of time for the lifecycle, the ledger and the worker, so tests can move time instead of sleeping.

`SYSTEM` is the real clock. A test builds a `ManualClock` (time stands still until advanced) or an
`OffsetClock` (real time that can jump ahead) and passes it where a `clock=` parameter is taken
(`create_app(clock=...)`, `Lifecycle`, `Ledger`, `PolicyWorker`), then advances it instead of sleeping.
"""

from __future__ import annotations

import threading
import time
from collections.abc import Callable
from datetime import datetime, timedelta, timezone
from typing import Protocol


class Clock(Protocol):
    """Wall-clock time (aware UTC) and a monotonic reading in seconds."""

    def now(self) -> datetime:
        """The current time, timezone-aware UTC."""
        ...

    def monotonic(self) -> float:
        """Seconds from an arbitrary origin that never goes backwards."""
        ...


class SystemClock:
    """The machine's clock."""

    def now(self) -> datetime:
        """`datetime.now(timezone.utc)`."""
        return datetime.now(timezone.utc)

    def monotonic(self) -> float:
        """`time.monotonic()`."""
        return time.monotonic()


class SteadyClock:
    """Wall-clock time that never goes backwards: a step of the system clock back is ignored, and time goes on
    at the monotonic clock's pace from the last reading; a step forward is followed.

    A clock stepped back 600 s would otherwise serve an expired certificate as `valid`, stop stale-evidence
    timers and write ledger times out of order. `floor(t)` (at start: the ledger's latest `recorded_at`)
    keeps a restarted process from reading earlier than its predecessor wrote.
    """

    def __init__(self, wall: Callable[[], float] = time.time, mono: Callable[[], float] = time.monotonic) -> None:
        self._wall = wall
        self._mono = mono
        self._lock = threading.Lock()
        self._anchor_wall = wall()
        self._anchor_mono = mono()

    def _steady(self) -> float:
        with self._lock:
            wall, mono = self._wall(), self._mono()
            steady = self._anchor_wall + (mono - self._anchor_mono)
            if wall > steady:  # the system clock is ahead (or was corrected forward): follow it
                self._anchor_wall, self._anchor_mono = wall, mono
                return wall
            return steady

    def now(self) -> datetime:
        """The current steady wall-clock time, timezone-aware UTC."""
        return datetime.fromtimestamp(self._steady(), timezone.utc)

    def timestamp(self) -> float:
        """`now()` as seconds since the epoch."""
        return self._steady()

    def monotonic(self) -> float:
        """`time.monotonic()` (or the injected monotonic source)."""
        return self._mono()

    def floor(self, at_least: datetime) -> None:
        """Never read earlier than `at_least` from now on."""
        ts = at_least.timestamp()
        with self._lock:
            mono = self._mono()
            if self._anchor_wall + (mono - self._anchor_mono) < ts:
                self._anchor_wall, self._anchor_mono = ts, mono


class ManualClock:
    """A clock that moves only when told to (tests): `advance(seconds)` moves both readings."""

    def __init__(self, start: datetime | None = None) -> None:
        self._now = start or datetime(2026, 1, 1, tzinfo=timezone.utc)
        self._mono = 0.0
        self._lock = threading.Lock()

    def now(self) -> datetime:
        """The clock's current time."""
        with self._lock:
            return self._now

    def monotonic(self) -> float:
        """Seconds advanced since the clock was made."""
        with self._lock:
            return self._mono

    def advance(self, seconds: float) -> None:
        """Move time forward by `seconds` (>= 0)."""
        if seconds < 0:
            raise ValueError("a clock does not go backwards")
        with self._lock:
            self._now += timedelta(seconds=seconds)
            self._mono += seconds


class OffsetClock:
    """The machine's clock plus an offset a test can grow: time flows as usual, `advance` jumps ahead."""

    def __init__(self) -> None:
        self._offset = 0.0
        self._lock = threading.Lock()

    def now(self) -> datetime:
        """The real time plus the offset."""
        with self._lock:
            offset = self._offset
        return datetime.now(timezone.utc) + timedelta(seconds=offset)

    def monotonic(self) -> float:
        """`time.monotonic()` plus the offset."""
        with self._lock:
            offset = self._offset
        return time.monotonic() + offset

    def advance(self, seconds: float) -> None:
        """Jump `seconds` (>= 0) ahead."""
        if seconds < 0:
            raise ValueError("a clock does not go backwards")
        with self._lock:
            self._offset += seconds


STEADY = SteadyClock()
# The default clock everywhere: steady wall-clock time (SystemClock reads the raw system clock).
SYSTEM: Clock = STEADY
