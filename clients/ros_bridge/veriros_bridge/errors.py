"""The bridge's errors: one base class with a stable `code`, so callers catch one family.

The bridge is its own distribution and does not import the server (`app`); `BridgeError` mirrors the shape
of the server's `VerirosError` (a `code` and a `message`) so messages read the same on both sides.
"""

from __future__ import annotations


class BridgeError(Exception):
    """Something the bridge cannot work with: a bad certificate, event map, formula, recording or spool."""

    code = "bridge_error"

    def __init__(self, message: str) -> None:
        super().__init__(message)
        self.message = message


class StlError(BridgeError):
    """An STL formula RTAMT cannot parse, or that cannot be monitored online (e.g. an unbounded `eventually`)."""

    code = "stl_error"


class SpoolError(BridgeError):
    """The local spool cannot be opened or is in use by another bridge."""

    code = "spool_error"


class ServerRefused(BridgeError):
    """The CA answered 4xx: retrying would not help (bad token, unknown certificate, conflicting tuple)."""

    code = "server_refused"

    def __init__(self, message: str, *, status_code: int) -> None:
        super().__init__(message)
        self.status_code = status_code


class GaveUp(BridgeError):
    """The CA stayed unreachable longer than --give-up-after; what is unsent stays in the spool."""

    code = "gave_up"


class VerificationFailed(BridgeError):
    """A certificate or signed status does not verify offline (signature, claims, schedule, freshness)."""

    code = "verification_failed"


class IncompleteReplay(BridgeError):
    """A recording yielded fewer messages on a mapped topic than its own index says it holds."""

    code = "incomplete_replay"
