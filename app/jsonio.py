"""JSON with exact decimals: request bodies parse numbers as Decimal, responses write canonical decimals."""

from __future__ import annotations

import re
from decimal import Decimal
from typing import Any

import simplejson
from simplejson import RawJSON

from app.errors import InvalidInput
from app.numbers import canonical_text

MAX_DEPTH = 64


def _refuse_constant(name: str) -> Any:
    raise InvalidInput(f"JSON constant {name} is not allowed; numbers must be finite", field="body")


def depth_ok(obj: Any, limit: int = MAX_DEPTH) -> bool:
    """Whether a free-form value (a PTA, diagnostics) nests at most `limit` levels (checked where one is kept)."""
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
        obj = simplejson.loads(text, use_decimal=True, parse_constant=_refuse_constant, parse_int=_parse_int,
                               object_pairs_hook=_no_duplicates)
    except InvalidInput:
        raise
    except RecursionError as exc:
        raise InvalidInput("JSON nested too deeply", field="body") from exc
    except (ValueError, TypeError) as exc:
        raise InvalidInput(f"request body is not valid JSON: {exc}", field="body") from exc
    if _MAYBE_SURROGATE.search(text):
        _refuse_lone_surrogates(obj, "body")
    return obj


def _parse_int(digits: str) -> int | Decimal:
    # Python refuses int() of more than 4300 digits (a CPU guard); such a number is out of every range we
    # accept anyway, so keep it as a Decimal and let the field's own check name it.
    return int(digits) if len(digits) <= 1000 else Decimal(digits)


def _no_duplicates(pairs: list[tuple[str, Any]]) -> dict[str, Any]:
    """Refuse duplicate member names (RFC 7493): a proxy or auditor must not read a different request."""
    obj = dict(pairs)
    if len(obj) != len(pairs):
        seen: set[str] = set()
        for k, _ in pairs:
            if k in seen:
                raise InvalidInput(f"duplicate member name {k!r} in a JSON object", field="body")
            seen.add(k)
    return obj


_MAYBE_SURROGATE = re.compile(r"\\u[dD][89a-fA-F]")


def _refuse_lone_surrogates(obj: Any, where: str) -> None:
    """A `\\ud800` escape is valid JSON but not Unicode; nothing downstream (UTF-8, RFC 8785) can write it."""
    stack: list[tuple[Any, str]] = [(obj, where)]
    while stack:
        o, w = stack.pop()
        if isinstance(o, str):
            try:
                o.encode("utf-8")
            except UnicodeEncodeError:
                raise InvalidInput(f"{w}: string holds a lone UTF-16 surrogate", field=w) from None
        elif isinstance(o, dict):
            for k, v in o.items():
                stack.append((k, w))
                stack.append((v, f"{w}.{k}" if w != "body" else str(k)))
        elif isinstance(o, list):
            stack.extend((v, f"{w}[{i}]") for i, v in enumerate(o))


def _encode_default(o: Any) -> Any:
    if isinstance(o, Decimal):
        return RawJSON(canonical_text(o))
    raise TypeError(f"cannot write a value of type {type(o).__name__} as JSON")


def dumps(obj: Any) -> str:
    """Compact JSON text; Decimals as canonical JSON numbers (`2.4`, never `2.40` or `1E-7`); RawJSON verbatim."""
    return simplejson.dumps(obj, use_decimal=False, default=_encode_default, separators=(",", ":"),
                            ensure_ascii=False, allow_nan=False)


def dumps_bytes(obj: Any) -> bytes:
    return dumps(obj).encode("utf-8")
