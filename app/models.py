"""Tables of the CA itself: API tokens, certificates and idempotency records.

The schema comes from migrations/ only; these declarations match it column for column (types included), which
tests/unit/test_db.py checks with Alembic's autogenerate comparison.
"""

from __future__ import annotations

from datetime import datetime

from sqlalchemy import Index, Text
from sqlmodel import Field, SQLModel


class ApiToken(SQLModel, table=True):
    __tablename__ = "api_tokens"

    id: str = Field(primary_key=True)                 # public part of the token, e.g. "tk_ab12..."
    secret_sha256: str                                # hex SHA-256 of the secret part; the secret is never stored
    role: str                                         # admin | fleet | auditor | robot
    robot_id: str | None = None                       # robot tokens only
    label: str | None = None
    created_at: datetime
    revoked_at: datetime | None = None
    expires_at: datetime | None = None                # None: never expires


class Certificate(SQLModel, table=True):
    __tablename__ = "certificates"
    __table_args__ = (Index("ix_certificates_issued_at", "issued_at", "id", "expires_at"),)  # migration 0006

    id: str = Field(primary_key=True)
    robot_id: str = Field(index=True)
    mission_id: str | None = Field(default=None, index=True)
    jws: str = Field(sa_type=Text)
    payload_json: str = Field(sa_type=Text)           # the signed payload, canonical numbers preserved
    pta_hash: str
    config_sha256: str | None = None
    jobset_sha256: str
    cert_quality: str
    smt_script: str = Field(sa_type=Text)
    issued_at: datetime
    expires_at: datetime
    supersedes: str | None = None
    superseded_by: str | None = None


class IdempotencyRecord(SQLModel, table=True):
    __tablename__ = "idempotency_records"

    key: str = Field(primary_key=True)                # "<token id>:<Idempotency-Key header>"
    request_sha256: str
    status_code: int
    response_body: str = Field(sa_type=Text)
    location: str | None = None
    created_at: datetime


from app.transparency import models as _transparency_tables  # noqa: E402,F401  (registered with the CA's own)
