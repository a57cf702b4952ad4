"""`veriros serve`'s policy worker child, tied to the app's lifespan (the HTTP side of app/policy/supervisor.py).

Kept out of app/policy, which never imports the web framework.
"""

from __future__ import annotations

import asyncio
from collections.abc import AsyncIterator
from contextlib import asynccontextmanager
from typing import Any

from fastapi import FastAPI

from app.policy.supervisor import WorkerSupervisor


def attach(app: FastAPI, database_url: str, *, poll_s: float = 0.02) -> None:
    """Run the policy worker child for as long as `app`'s lifespan runs (inside it, after start-up)."""
    inner = app.router.lifespan_context

    @asynccontextmanager
    async def lifespan(a: FastAPI) -> AsyncIterator[Any]:
        async with inner(a) as state:
            sup = WorkerSupervisor(database_url, poll_s=poll_s).start()
            a.state.worker_process = sup
            unregister = a.state.ledger.listeners.add(sup.notify)
            try:
                yield state
            finally:
                unregister()
                await asyncio.to_thread(sup.stop)

    app.router.lifespan_context = lifespan
