"""Responses that keep decimals exact (canonical JSON numbers) and JSON-lines streams."""

from __future__ import annotations

from typing import Any

from starlette.responses import Response

from app import jsonio


class JSONResponse(Response):
    media_type = "application/json"

    def render(self, content: Any) -> bytes:
        return jsonio.dumps_bytes(content)


class NDJSONResponse(Response):
    media_type = "application/x-ndjson"

    def render(self, content: Any) -> bytes:
        return b"".join(jsonio.dumps_bytes(row) + b"\n" for row in content)
