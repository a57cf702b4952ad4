"""Token management for the CLI and `/v1/tokens`: expiry, revoke by id or whole token, audit events (SPEC §14)."""

from __future__ import annotations

import re
from datetime import datetime, timedelta, timezone
from pathlib import Path
from typing import Any

from sqlmodel import Session

from app import audit
from app.auth import TOKEN_PREFIX, create_token, list_tokens, revoke_token
from app.errors import InvalidInput
from app.models import ApiToken

_DURATION = re.compile(r"^(\d+)([smhdw])$")
_UNIT_S = {"s": 1, "m": 60, "h": 3600, "d": 86400, "w": 7 * 86400}
MAX_DURATION_S = 10 * 365 * 86400


def parse_duration(text: str, field: str = "expires_in") -> timedelta:
    """`90s`, `15m`, `12h`, `30d`, `2w` (one unit; at most ten years) as a timedelta."""
    m = _DURATION.match(text.strip().lower()) if isinstance(text, str) else None
    if m is None:
        raise InvalidInput(f"{text!r} is not a duration like 90s, 15m, 12h, 30d or 2w", field=field)
    seconds = int(m.group(1)) * _UNIT_S[m.group(2)]
    if not 1 <= seconds <= MAX_DURATION_S:
        raise InvalidInput("a token lifetime must be between 1 second and 10 years", field=field)
    return timedelta(seconds=seconds)


def _time(t: datetime | None) -> str | None:
    if t is None:
        return None
    return (t if t.tzinfo else t.replace(tzinfo=timezone.utc)).strftime("%Y-%m-%dT%H:%M:%SZ")


def token_json(row: ApiToken, now: datetime | None = None) -> dict[str, Any]:
    """A token's public record (never its secret or digest) with its state: active, revoked or expired."""
    current = now or datetime.now(timezone.utc)
    exp = row.expires_at
    expired = exp is not None and (exp if exp.tzinfo else exp.replace(tzinfo=timezone.utc)) <= current
    state = "revoked" if row.revoked_at else "expired" if expired else "active"
    return {"id": row.id, "role": row.role, "robot_id": row.robot_id, "label": row.label,
            "created_at": _time(row.created_at), "expires_at": _time(exp), "revoked_at": _time(row.revoked_at),
            "state": state}


def create(session: Session, data_dir: Path, role: str, robot_id: str | None, label: str | None,
           expires_in: str | None, by: str) -> tuple[str, ApiToken]:
    """Create a token (optionally expiring) and record `token.created` in the audit log."""
    expires_at = None if expires_in is None else datetime.now(timezone.utc) + parse_duration(expires_in)
    if label is not None and len(label) > 200:
        raise InvalidInput("label must be at most 200 characters", field="label")
    token, row = create_token(session, role, robot_id, label, expires_at=expires_at)
    audit.record(data_dir, "token.created", token_id=row.id, role=row.role, robot_id=row.robot_id,
                 expires_at=_time(expires_at), by=by)
    return token, row


def token_id_of(id_or_token: str) -> str:
    """The id in `tk_...` or in a whole `vr_tk_....<secret>` token (the secret is dropped, never echoed)."""
    value = id_or_token.strip()
    if value.startswith(TOKEN_PREFIX) and "." in value:
        return value[len(TOKEN_PREFIX):].partition(".")[0]
    if value.startswith(TOKEN_PREFIX + "tk_"):
        return value[len(TOKEN_PREFIX):]
    if not re.fullmatch(r"tk_[0-9a-f]{1,64}", value):
        raise InvalidInput("expected a token id (tk_...) or a whole token (vr_tk_....)", field="token_id")
    return value


def revoke(session: Session, data_dir: Path, id_or_token: str, by: str) -> ApiToken:
    """Revoke by id or whole token; `token.revoked` goes to the audit log (only the first time)."""
    token_id = token_id_of(id_or_token)
    was_active = (row := session.get(ApiToken, token_id)) is not None and row.revoked_at is None
    row = revoke_token(session, token_id)
    if was_active:
        audit.record(data_dir, "token.revoked", token_id=row.id, role=row.role, robot_id=row.robot_id, by=by)
    return row


def listing(session: Session) -> list[dict[str, Any]]:
    """Every token's public record, oldest first."""
    now = datetime.now(timezone.utc)
    return [token_json(r, now) for r in list_tokens(session)]
