"""JSON with exact decimals: request bodies parse numbers as Decimal, responses write canonical decimals."""

from __future__ import annotations

from decimal import Decimal
from typing import Any

import simplejson

from app.errors import InvalidInput
from app.numbers import JsonDecimal

MAX_DEPTH = 64


def _refuse_constant(name: str) -> Any:
    raise InvalidInput(f"JSON constant {name} is not allowed; numbers must be finite", field="body")


def _depth_ok(obj: Any, limit: int) -> bool:
    stack = [(obj, 1)]
    while stack:
        o, d = stack.pop()
        if d > limit:
            return False
        if isinstance(o, dict):
            stack.extend((v, d + 1) for v in o.values())
        elif isinstance(o, list):
            stack.extend((v, d + 1) for v in o)
    return True


def loads(data: bytes | str) -> Any:
    """Parse a request body. Floats become Decimal; NaN/Infinity, bad UTF-8, too-deep nesting are InvalidInput."""
    if isinstance(data, bytes):
        try:
            text = data.decode("utf-8")
        except UnicodeDecodeError as exc:
            raise InvalidInput("request body is not valid UTF-8", field="body") from exc
    else:
        text = data
    try:
        obj = simplejson.loads(text, use_decimal=True, parse_constant=_refuse_constant)
    except InvalidInput:
        raise
    except RecursionError as exc:
        raise InvalidInput(f"JSON nested deeper than {MAX_DEPTH} levels", field="body") from exc
    except (ValueError, TypeError) as exc:
        raise InvalidInput(f"request body is not valid JSON: {exc}", field="body") from exc
    if not _depth_ok(obj, MAX_DEPTH):
        raise InvalidInput(f"JSON nested deeper than {MAX_DEPTH} levels", field="body")
    return obj


def canonicalize_numbers(obj: Any) -> Any:
    """Every Decimal (at any depth) as JsonDecimal, so it is written in canonical decimal text."""
    if isinstance(obj, Decimal):
        return obj if isinstance(obj, JsonDecimal) else JsonDecimal(obj)
    if isinstance(obj, dict):
        return {k: canonicalize_numbers(v) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return [canonicalize_numbers(v) for v in obj]
    return obj


def dumps(obj: Any) -> str:
    """Compact JSON text; Decimals as canonical JSON numbers."""
    return simplejson.dumps(canonicalize_numbers(obj), use_decimal=True, separators=(",", ":"), ensure_ascii=False)


def dumps_bytes(obj: Any) -> bytes:
    return dumps(obj).encode("utf-8")
