"""The bridge's errors: one base under app.errors.VerirosError, so callers catch one family."""

from __future__ import annotations

from app.errors import VerirosError


class BridgeError(VerirosError):
    """Something the bridge cannot work with: a bad certificate, event map, formula, recording or spool."""

    code = "bridge_error"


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
