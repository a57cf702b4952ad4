"""A real `veriros serve` process on 127.0.0.1 and a free port, on a temporary data directory."""

from __future__ import annotations

from collections.abc import Iterator

import pytest

from app.localserver import VERIROS, LocalServer, free_port

Server = LocalServer

__all__ = ["VERIROS", "Server", "free_port", "server"]


@pytest.fixture(scope="module")
def server(tmp_path_factory: pytest.TempPathFactory) -> Iterator[Server]:
    """One server per test module (starting one costs seconds); tests that kill or share a data directory
    between processes start their own `Server`."""
    srv = Server(tmp_path_factory.mktemp("ca")).start()
    try:
        yield srv
    finally:
        srv.stop()
