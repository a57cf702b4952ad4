"""The large parts of a certificate written straight as JSON text (SPEC §1, §5), once per admission.

A 100 000-job payload holds about 800 000 numbers and three copies of the job list (the schedulability
property, the job-set document hashed into `jobset_sha256`, and the derived PTA hashed into `pta.hash`).
Building them as dicts of small objects and encoding those cost seconds, most of it Python's cyclic garbage
collector walking millions of fresh containers. Here each number and id is formatted once, and the three
documents are joined from those strings: the same bytes, byte for byte, as the dict forms they replace
(`app.certs.canonical.jobset_document` / `derive_pta` and the JSON encoders of app/jsonio.py), which the
tests check on random and edge job sets.
"""

from __future__ import annotations

import hashlib
import json
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from typing import Any

import simplejson.encoder

from app.certs.canonical import PTA_FORMAT, _property_ids
from app.gate import pdc
from app.gate.model import JobSet
from app.numbers import scaled_text

# The string escapes each encoder applies (both: quote, backslash, control characters; nothing else with
# ensure_ascii=False). Payloads go through simplejson, RFC 8785 documents through the stdlib encoder.
_payload_string = simplejson.encoder.encode_basestring
_canonical_string = json.encoder.encode_basestring

# Up to this many decimal places the fractional digits are looked up, not formatted (10**4 short strings).
_TABLE_PLACES = 4
_tables: dict[int, tuple[str, ...]] = {}


def _fraction_table(places: int) -> tuple[str, ...]:
    """`table[k]` = the canonical text after the integer part of a value whose scaled remainder is k."""
    table = _tables.get(places)
    if table is None:
        table = tuple(("." + f"{k:0{places}d}".rstrip("0")) if k else "" for k in range(10**places))
        _tables[places] = table
    return table


def scaled_texts(values: Sequence[int], places: int) -> list[str]:
    """`[scaled_text(v, places) for v in values]` (canonical decimal text of v / 10**places), faster."""
    if places == 0:
        return [str(v) for v in values]
    if places > _TABLE_PLACES:
        return [scaled_text(v, places) for v in values]
    table = _fraction_table(places)
    scale = 10**places
    return [f"{v // scale}{table[v % scale]}" if v >= 0 else scaled_text(v, places) for v in values]


@dataclass(frozen=True)
class JobTexts:
    """Each job's id as a JSON string (as each encoder writes it) and its numbers in canonical text."""

    ids_payload: list[str]
    ids_canonical: list[str]
    release: list[str]
    wcet: list[str]
    deadline: list[str]

    @classmethod
    def of(cls, js: JobSet) -> "JobTexts":
        ids = js.ids
        p = js.places
        return cls(ids_payload=[_payload_string(i) for i in ids], ids_canonical=[_canonical_string(i) for i in ids],
                   release=scaled_texts(js.r, p), wcet=scaled_texts(js.c, p), deadline=scaled_texts(js.d, p))


def schedulability_text(js: JobSet, a: pdc.Analysis, t: JobTexts) -> str:
    """The schedulability property (SPEC §5) as compact JSON, the bytes `jsonio.dumps` writes for its dict."""
    p = js.places
    ids = t.ids_payload
    jobs = ",".join([
        f'{{"id":{i},"release":{r},"wcet":{c},"deadline":{d},"finish":{f},"slack":{s},"wcet_margin":{m}}}'
        for i, r, c, d, f, s, m in zip(ids, t.release, t.wcet, t.deadline, scaled_texts(a.finish, p),
                                       scaled_texts(a.slack, p), scaled_texts(a.wcet_margin, p))])
    sched = a.schedule
    starts = scaled_texts([x.start for x in sched], p)
    ends = scaled_texts([x.end for x in sched], p)
    pieces = ",".join([f'{{"job":{ids[x.job]},"start":{s},"end":{e}}}' for x, s, e in zip(sched, starts, ends)])
    return (f'{{"feasible":true,"min_slack":{scaled_text(a.min_slack, p)},"jobs":[{jobs}],'
            f'"schedule":[{pieces}]}}')


def jobset_canonical(t: JobTexts) -> str:
    """RFC 8785 text of `canonical.jobset_document` (keys sorted: deadline, id, release, wcet)."""
    return "[" + ",".join([f'{{"deadline":"{d}","id":{i},"release":"{r}","wcet":"{c}"}}'
                           for i, r, c, d in zip(t.ids_canonical, t.release, t.wcet, t.deadline)]) + "]"


def derived_pta_canonical(t: JobTexts, jobset: str, properties: Mapping[str, Any] | None) -> str:
    """RFC 8785 text of `canonical.derive_pta` for the same jobs, reusing the job-set text (its `locations`)."""
    ids = t.ids_canonical
    edges = ",".join([f'{{"event":"leg_done","from":{a},"to":{b}}}' for a, b in zip(ids, ids[1:])])
    props = ",".join(_canonical_string(x) for x in _property_ids(properties))
    initial = ids[0] if ids else "null"
    return (f'{{"clocks":["t"],"edges":[{edges}],"format":{_canonical_string(PTA_FORMAT)},"initial":{initial},'
            f'"locations":{jobset},"properties":[{props}]}}')


def sha256_hex(text: str) -> str:
    return hashlib.sha256(text.encode("utf-8")).hexdigest()
