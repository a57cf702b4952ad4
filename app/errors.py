"""Domain errors. One base class with a stable `code`; mapped to HTTP in app/api/errors.py only."""

from __future__ import annotations


class VerirosError(Exception):
    """Base of every error the service reports to a client."""

    code = "error"

    def __init__(self, message: str, *, field: str | None = None) -> None:
        super().__init__(message)
        self.message = message
        self.field = field


class InvalidInput(VerirosError):
    """A request value is malformed or out of range (HTTP 422)."""

    code = "invalid_input"


class NotFound(VerirosError):
    code = "not_found"


class Conflict(VerirosError):
    code = "conflict"


class Unauthenticated(VerirosError):
    code = "unauthenticated"


class Forbidden(VerirosError):
    code = "forbidden"


class StorageUnavailable(VerirosError):
    """The database cannot be written (disk full, read-only): HTTP 503."""

    code = "storage_unavailable"


class InternalError(VerirosError):
    """An invariant broke (e.g. Z3 and the direct algorithm disagree): HTTP 500 with an error id."""

    code = "internal_error"

    def __init__(self, message: str, *, error_id: str) -> None:
        super().__init__(message)
        self.error_id = error_id


class VerificationFailed(VerirosError):
    """An offline check of a certificate, status or revocation list failed."""

    code = "verification_failed"


class SchemaNotAtHead(VerirosError):
    """The database's schema is not the one this version of veriros uses (older: run `veriros migrate`)."""

    code = "schema_not_at_head"
