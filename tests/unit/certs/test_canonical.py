"""RFC 8785 canonical JSON, exact number text, and the job-set and PTA hashes (app/certs/canonical.py)."""

from __future__ import annotations

import hashlib
from decimal import Decimal
from typing import Any

import pytest
import rfc8785
from hypothesis import given, settings
from hypothesis import strategies as st

from app.certs import (
    canonical_json,
    derive_pta,
    jobset_document,
    jobset_sha256,
    pta_hash,
)
from app.certs.canonical import exact_text
from app.errors import InvalidInput
from app.gate.model import JobSet

D = Decimal
NOW = 1765650000




# -- canonical JSON and hashes --------------------------------------------------------------------------


def test_jobset_sha256_equals_hand_computed_value() -> None:
    jobs = JobSet.from_tuples([("leg-1", "0", "1.50", "4"), ('leg-é"2', "4.0", "2", "0.0000001E+7")]).jobs
    # RFC 8785: members sorted by key, no whitespace, numbers as canonical decimal strings, request order kept.
    text = (
        '[{"deadline":"4","id":"leg-1","release":"0","wcet":"1.5"},'
        '{"deadline":"1","id":"leg-\u00e9\\"2","release":"4","wcet":"2"}]'
    )
    assert canonical_json(jobset_document(jobs)) == text.encode("utf-8")
    assert jobset_sha256(jobs) == hashlib.sha256(text.encode("utf-8")).hexdigest()


def test_jobset_hash_depends_on_order_and_exact_value() -> None:
    a = JobSet.from_tuples([("x", "0", "0.1", "1"), ("y", "0", "0.2", "1")]).jobs
    b = JobSet.from_tuples([("y", "0", "0.2", "1"), ("x", "0", "0.1", "1")]).jobs
    c = JobSet.from_tuples([("x", "0", "0.10000000000000001", "1"), ("y", "0", "0.2", "1")]).jobs
    assert len({jobset_sha256(a), jobset_sha256(b), jobset_sha256(c)}) == 3


_json_values = st.recursive(
    st.none()
    | st.booleans()
    | st.integers(-(2**53) + 1, 2**53 - 1)
    | st.text()
    | st.floats(allow_nan=False, allow_infinity=False),
    lambda inner: (
        st.lists(inner, max_size=4)
        | st.dictionaries(st.text(max_size=4) | st.sampled_from("abAB_~"), inner, max_size=4)
    ),
    max_leaves=20,
)


@settings(max_examples=300, deadline=None)
@given(_json_values)
def test_canonical_json_is_byte_identical_to_rfc8785(value: Any) -> None:
    assert canonical_json(value) == rfc8785.dumps(value)


def test_canonical_json_fast_path_escapes_like_rfc8785() -> None:
    doc = [{"id": 'a\u0000\u001f\u007f\b\f\n\r\t"\\/\u2028é😀', "n": 2**53 - 1, "t": True, "z": None}]
    assert canonical_json(doc) == rfc8785.dumps(doc)
    with pytest.raises(TypeError, match="exceeds safe integer"):
        canonical_json([2**53])
    with pytest.raises(TypeError, match="UTF-8"):
        canonical_json(["\ud800"])


def test_exact_text_never_rounds() -> None:
    value = D("6.8660717971410070867042665563E-28")
    assert exact_text(value) == "0.00000000000000000000000000068660717971410070867042665563"
    assert exact_text(D("-0.000")) == "0" and exact_text(D("1E+3")) == "1000" and exact_text(D("2.40")) == "2.4"


def test_canonical_json_refuses_decimals() -> None:
    with pytest.raises(TypeError, match="Decimal"):
        canonical_json({"a": [D("2.4")]})
    assert canonical_json({"b": 1, "a": [2.5, "x", None, True]}) == b'{"a":[2.5,"x",null,true],"b":1}'


def test_pta_hash_of_request_object_and_derived_pta() -> None:
    pta = {"format": "x", "n": D("2.50"), "m": 3}
    assert pta_hash(pta) == "sha256:" + hashlib.sha256(b'{"format":"x","m":3,"n":2.5}').hexdigest()
    with pytest.raises(InvalidInput, match="would be changed by RFC 8785"):
        pta_hash({"n": D("0.10000000000000000001")})

    jobs = JobSet.from_tuples([("leg-1", "0", "3.6", "6"), ("leg-2", "4", "2.0", "11")]).jobs
    props = {"timing": [{"id": "leg_deadlines"}], "probabilistic": [{"id": "perception_fail", "bound": D("0.05")}]}
    doc = derive_pta(jobs, props)
    assert doc == {
        "format": "veriros.pta/v1",
        "clocks": ["t"],
        "initial": "leg-1",
        "locations": [
            {"id": "leg-1", "release": "0", "wcet": "3.6", "deadline": "6"},
            {"id": "leg-2", "release": "4", "wcet": "2", "deadline": "11"},
        ],
        "edges": [{"from": "leg-1", "to": "leg-2", "event": "leg_done"}],
        "properties": ["leg_deadlines", "perception_fail"],
    }
    assert derive_pta(jobs, None)["properties"] == ["leg_deadlines"]
    assert pta_hash(doc) == "sha256:" + hashlib.sha256(canonical_json(doc)).hexdigest()
    assert pta_hash(derive_pta(jobs, props)) == pta_hash(doc)
