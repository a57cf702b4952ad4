"""Canonical JSON (RFC 8785) and the hashes a certificate binds (SPEC §5).

RFC 8785 writes every JSON number as an IEEE double, which would blur exact decimals, so values that must
stay exact (release, WCET, deadline) are hashed as JSON *strings* in canonical decimal text (SPEC §1).
`canonical_json` therefore refuses `Decimal` outright instead of silently rounding it through a float.

Job-set document (hashed into `bindings.jobset_sha256`), in request order::

    [{"id": "leg-1", "release": "0", "wcet": "1.5", "deadline": "4"}, ...]

`jobset_sha256` is the lowercase hex SHA-256 of the RFC 8785 bytes of that list, e.g. for the one job above
the bytes are ``[{"deadline":"4","id":"leg-1","release":"0","wcet":"1.5"}]``.

Derived PTA (used for `pta.hash` when a request gives no `pta`), format ``veriros.pta/v1``::

    {
      "format": "veriros.pta/v1",
      "clocks": ["t"],
      "initial": "<id of the first leg>",
      "locations": [{"id": "<job id>", "release": "<r>", "wcet": "<C>", "deadline": "<d>"}, ...],
      "edges": [{"from": "<job id of leg i>", "to": "<job id of leg i+1>", "event": "leg_done"}, ...],
      "properties": ["<property id>", ...]
    }

Meaning: one location per leg, in request order; `t` is mission time (seconds since mission start);
location i may be entered once `t >= release_i`, is occupied for at most `wcet_i` of processor time and must
be left (the leg completes, event `leg_done`) by `t <= deadline_i`; an edge goes from each leg to the next
(n - 1 edges; none for a single leg). Numbers are canonical decimal strings, as in the job-set document.
`properties` lists the ids of the request's timing properties, then of its probabilistic ones, each in
request order (the default `{"timing": [{"id": "leg_deadlines"}]}` when `properties` is None). The PTA's hash
is ``"sha256:" + hex(SHA-256(RFC 8785 bytes))``, like a PTA given in the request.
"""

from __future__ import annotations

import hashlib
import json
from collections.abc import Mapping, Sequence
from decimal import Context, Decimal, localcontext
from itertools import pairwise
from typing import Any

import rfc8785

from app.errors import InvalidInput
from app.gate.model import Job
from app.numbers import canonical_text

PTA_FORMAT = "veriros.pta/v1"
# canonical_text normalizes under the current context, which rounds past 28 digits by default; this one never
# rounds a finite Decimal of sane size.
_WIDE = Context(prec=100000)
DEFAULT_PROPERTIES: dict[str, list[dict[str, str]]] = {"timing": [{"id": "leg_deadlines"}]}
_INT_LIMIT = 2**53 - 1  # RFC 8785 refuses integers a double cannot hold


def _plain(obj: Any) -> bool:
    """True when `obj` holds only str, None, bool, ints within ±(2**53 - 1), lists and dicts with ASCII keys.

    For such values (no floats, the one place where RFC 8785's ECMAScript number format differs from
    Python's) stdlib JSON with sorted keys, compact separators and ensure_ascii=False writes exactly the
    RFC 8785 bytes: the same string escapes (quote, backslash, the short forms for b f n r t, a lowercase
    u00xx escape for other control characters, everything else literal UTF-8), and ASCII keys sort the same
    by code point as by UTF-16 code unit. Tested against rfc8785.
    """
    stack = [obj]
    while stack:
        o = stack.pop()
        t = type(o)
        if t is str or o is None or t is bool:
            continue
        if t is dict:
            for k in o:
                if type(k) is not str or not k.isascii():
                    return False
            stack.extend(o.values())
        elif t is list or t is tuple:
            stack.extend(o)
        elif t is int:
            if not -_INT_LIMIT <= o <= _INT_LIMIT:
                return False
        else:
            return False
    return True


def canonical_json(obj: Any) -> bytes:
    """RFC 8785 bytes of `obj` (dicts, lists, str, int, float, bool, None).

    A `Decimal` anywhere is a TypeError: exact values must be written as canonical decimal strings first
    (see `jobset_document`, `decimals_as_text`), never rounded through a double. Values without floats go
    through the C JSON encoder, which writes the same bytes as rfc8785 about 15 times faster (100 000-job
    job sets); anything else goes through rfc8785 itself.
    """
    return _canonical(obj, _plain(obj))


def _canonical(obj: Any, plain: bool) -> bytes:
    if plain:
        try:
            return json.dumps(
                obj, sort_keys=True, separators=(",", ":"), ensure_ascii=False, check_circular=False
            ).encode("utf-8")
        except UnicodeEncodeError:
            pass  # a lone surrogate: let rfc8785 refuse it with its own message
    try:
        return rfc8785.dumps(obj)
    except rfc8785.CanonicalizationError as exc:
        if _contains_decimal(obj):
            raise TypeError(
                "canonical_json: Decimal values must be converted to canonical decimal strings "
                "(decimals_as_text) before RFC 8785 canonicalization"
            ) from None
        raise TypeError(f"canonical_json: {exc}") from None


def _contains_decimal(obj: Any) -> bool:
    stack = [obj]
    while stack:
        o = stack.pop()
        if isinstance(o, Decimal):
            return True
        if isinstance(o, Mapping):
            stack.extend(o.values())
        elif isinstance(o, (list, tuple)):
            stack.extend(o)
    return False


def exact_text(d: Decimal) -> str:
    """`canonical_text(d)` without context rounding, whatever the number of significant digits.

    `str(d)` is already canonical unless it has an exponent, trailing fractional zeros or is -0, and it is
    several times faster than `canonical_text`, which matters for 100 000-job documents.
    """
    s = str(d)
    if "E" in s or "e" in s or (s[-1] == "0" and "." in s) or (s[0] == "-" and not d):
        with localcontext(_WIDE):
            return canonical_text(d)
    return s


def sha256_hex(data: bytes) -> str:
    """Lowercase hex SHA-256 of `data`."""
    return hashlib.sha256(data).hexdigest()


def decimals_as_text(obj: Any) -> Any:
    """A copy of `obj` with every Decimal replaced by its canonical decimal text (a JSON string)."""
    if isinstance(obj, Decimal):
        return exact_text(obj)
    if isinstance(obj, Mapping):
        return {k: decimals_as_text(v) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return [decimals_as_text(v) for v in obj]
    return obj


def jobset_document(jobs: Sequence[Job]) -> list[dict[str, str]]:
    """The list hashed into `bindings.jobset_sha256`: one object per job, request order, numbers as strings."""
    return [
        {"id": j.id, "release": exact_text(j.release), "wcet": exact_text(j.wcet), "deadline": exact_text(j.deadline)}
        for j in jobs
    ]


def jobset_sha256(jobs: Sequence[Job]) -> str:
    """Hex SHA-256 of the RFC 8785 JSON of `jobset_document(jobs)`; anyone can recompute it from the jobs."""
    return sha256_hex(canonical_json(jobset_document(jobs)))


def _as_double(obj: Any, path: str) -> Any:
    """Decimals as the double RFC 8785 would read from the same JSON text; refuse any it would change."""
    if isinstance(obj, Decimal):
        if not obj.is_finite():
            raise InvalidInput(f"pta: number at {path} is not finite", field="pta")
        f = float(obj)
        if Decimal(repr(f)) != obj:
            raise InvalidInput(
                f"pta: number {obj} at {path} would be changed by RFC 8785, which reads numbers as IEEE "
                "doubles; write it as a string",
                field="pta",
            )
        return f
    if type(obj) is int and not -_INT_LIMIT <= obj <= _INT_LIMIT:
        # rfc8785 refuses ints past 2**53 - 1 outright, yet RFC 8785 reads the JSON text `9007199254740992`
        # as a double like any number: hash it so when the double holds it exactly (as for `...0`), else refuse.
        if float(obj) != obj:
            raise InvalidInput(f"pta: integer {obj} at {path} would be changed by RFC 8785, which reads numbers "
                               "as IEEE doubles; write it as a string", field="pta")
        return float(obj)
    if isinstance(obj, Mapping):
        return {k: _as_double(v, f"{path}.{k}") for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return [_as_double(v, f"{path}[{i}]") for i, v in enumerate(obj)]
    return obj


def pta_hash(pta_obj: Any) -> str:
    """``"sha256:<hex>"`` of the RFC 8785 JSON of a PTA document (the request's own, or `derive_pta`'s).

    A request's PTA parsed with Decimal numbers is hashed as RFC 8785 reads the JSON text (numbers as
    doubles); a number that a double would not hold exactly is refused (InvalidInput) rather than blurred.
    """
    plain = _plain(pta_obj)
    doc = pta_obj if plain else _as_double(pta_obj, "pta")
    try:
        data = _canonical(doc, plain)
    except TypeError as exc:
        raise InvalidInput(f"pta cannot be canonicalized (RFC 8785): {exc}", field="pta") from None
    return "sha256:" + sha256_hex(data)


def _property_ids(properties: Mapping[str, Any] | None) -> list[str]:
    props = DEFAULT_PROPERTIES if properties is None else properties
    ids: list[str] = []
    for group in ("timing", "probabilistic"):
        for item in props.get(group) or ():
            ident = item.get("id") if isinstance(item, Mapping) else getattr(item, "id", item)
            if not isinstance(ident, str):
                raise InvalidInput(f"properties.{group}: every property needs a string id", field="properties")
            ids.append(ident)
    return ids


def derive_pta(jobs: Sequence[Job], properties: Mapping[str, Any] | None) -> dict[str, Any]:
    """The deterministic `veriros.pta/v1` document for a request without `pta` (shape in the module docstring).

    `properties` is the request's properties object (`{"timing": [...], "probabilistic": [...]}`, items
    mappings or objects with an `id`), or None for the default.
    """
    ids = [j.id for j in jobs]
    return {
        "format": PTA_FORMAT,
        "clocks": ["t"],
        "initial": ids[0] if ids else None,
        "locations": jobset_document(jobs),
        "edges": [{"from": a, "to": b, "event": "leg_done"} for a, b in pairwise(ids)],
        "properties": _property_ids(properties),
    }
