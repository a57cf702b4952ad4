"""A real `veriros serve` process on 127.0.0.1 and a free port, on a temporary data directory."""

from __future__ import annotations

from collections.abc import Iterator
from pathlib import Path

import pytest

from app.localserver import VERIROS, LocalServer, free_port

Server = LocalServer

__all__ = ["VERIROS", "Server", "free_port", "server"]


@pytest.fixture
def server(tmp_path: Path) -> Iterator[Server]:
    srv = Server(tmp_path / "ca").start()
    try:
        yield srv
    finally:
        srv.stop()
