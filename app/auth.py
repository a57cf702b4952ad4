"""Bearer tokens with one role each (SPEC §8). Only a SHA-256 of each secret is stored; compared in constant time."""

from __future__ import annotations

import hashlib
import hmac
import secrets
from dataclasses import dataclass
from datetime import datetime, timezone

from sqlmodel import Session, select

from app import robot_ids
from app.errors import Forbidden, InvalidInput, NotFound, Unauthenticated
from app.models import ApiToken

ROLES = ("admin", "fleet", "auditor", "robot")
TOKEN_PREFIX = "vr_"


@dataclass(frozen=True)
class Principal:
    token_id: str
    role: str
    robot_id: str | None = None

    def actor(self) -> dict[str, str | None]:
        """Who did it, for the ledger entries a request causes (SPEC §14)."""
        return {"token_id": self.token_id, "role": self.role, "robot_id": self.robot_id}

    def has(self, *roles: str) -> bool:
        """admin may do everything fleet and auditor may (SPEC §8); robot rights are checked per certificate."""
        return self.role in roles or (self.role == "admin" and bool({"fleet", "auditor", "admin"} & set(roles)))


def _digest(secret: str) -> str:
    return hashlib.sha256(secret.encode("utf-8")).hexdigest()


def utcnow() -> datetime:
    return datetime.now(timezone.utc)


def create_token(session: Session, role: str, robot_id: str | None = None, label: str | None = None,
                 expires_at: datetime | None = None) -> tuple[str, ApiToken]:
    """Create a token; the returned string is the only time the secret exists outside the client."""
    if role not in ROLES:
        raise InvalidInput(f"role must be one of {', '.join(ROLES)}", field="role")
    if role == "robot" and not robot_id:
        raise InvalidInput("a robot token needs --robot-id", field="robot_id")
    if role != "robot" and robot_id:
        raise InvalidInput("only robot tokens are bound to a robot_id", field="robot_id")
    if robot_id is not None:
        robot_ids.check(robot_id)
    token_id = "tk_" + secrets.token_hex(8)
    secret = secrets.token_urlsafe(32)
    row = ApiToken(id=token_id, secret_sha256=_digest(secret), role=role, robot_id=robot_id, label=label,
                   created_at=utcnow(), expires_at=expires_at)
    session.add(row)
    session.commit()
    session.refresh(row)
    return f"{TOKEN_PREFIX}{token_id}.{secret}", row


def authenticate(session: Session, token: str | None) -> Principal:
    """The principal of a bearer token, or Unauthenticated (missing, malformed, unknown or revoked)."""
    if not token:
        raise Unauthenticated("missing bearer token")
    if not token.startswith(TOKEN_PREFIX) or "." not in token:
        raise Unauthenticated("unknown token")
    token_id, _, secret = token[len(TOKEN_PREFIX):].partition(".")
    row = session.get(ApiToken, token_id)
    # Compare against a dummy digest when the id is unknown so timing does not reveal which ids exist.
    stored = row.secret_sha256 if row is not None else "0" * 64
    ok = hmac.compare_digest(stored, _digest(secret))
    if row is None or not ok or row.revoked_at is not None:
        raise Unauthenticated("unknown or revoked token")
    if row.expires_at is not None and _as_utc(row.expires_at) <= utcnow():
        raise Unauthenticated("token expired")
    return Principal(token_id=row.id, role=row.role, robot_id=row.robot_id)


def _as_utc(t: datetime) -> datetime:
    # SQLite hands datetimes back naive; they were written in UTC.
    return t if t.tzinfo is not None else t.replace(tzinfo=timezone.utc)


def require(principal: Principal, *roles: str) -> None:
    if not principal.has(*roles):
        raise Forbidden(f"role '{principal.role}' may not do this (needs {' or '.join(roles)})")


def list_tokens(session: Session) -> list[ApiToken]:
    q = select(ApiToken).order_by(ApiToken.created_at)  # type: ignore[arg-type]
    return list(session.exec(q))


def revoke_token(session: Session, token_id: str) -> ApiToken:
    row = session.get(ApiToken, token_id)
    if row is None:
        raise NotFound(f"no token {token_id}", field="token_id")
    if row.revoked_at is None:
        row.revoked_at = utcnow()
        session.add(row)
        session.commit()
        session.refresh(row)
    return row
