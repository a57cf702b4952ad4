"""One source of time for the lifecycle, the ledger and the worker, so tests can move time instead of sleeping.

`SYSTEM` is the real clock. A test builds a `ManualClock` (time stands still until advanced) or an
`OffsetClock` (real time that can jump ahead) and passes it where a `clock=` parameter is taken
(`create_app(clock=...)`, `Lifecycle`, `Ledger`, `PolicyWorker`), then advances it instead of sleeping.
"""

from __future__ import annotations

import threading
import time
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


SYSTEM: Clock = SystemClock()
