"""Helpers of the dashboard's browser tests."""

from __future__ import annotations

from sqlmodel import Session

from app.auth import create_token
from app.db import make_engine
from app.localserver import LocalServer


def token_for(srv: LocalServer, role: str, robot_id: str | None = None) -> str:
    """A token in the server's database, created in-process (a `veriros token create` costs a second each)."""
    engine = make_engine(f"sqlite:///{(srv.data_dir / 'veriros.db').resolve()}")
    try:
        with Session(engine) as s:
            token, _ = create_token(s, role, robot_id)
    finally:
        engine.dispose()
    return token
