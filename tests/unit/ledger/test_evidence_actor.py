"""Evidence bodies with the poster as `actor`: still RFC 8785 text, and the tuple's own text recoverable."""

from __future__ import annotations

import json

import pytest

from app.ledger.evidence import with_actor, without_actor
from app.ledger.hashing import canonical_body

TUPLE = canonical_body({"seq": 3, "t": "1.5", "property_id": "p", "job_id": "leg-}1", "robustness": "-0.25",
                        "pta_hash": "sha256:" + "0" * 64, "diag": {"a": "b"}})


@pytest.mark.parametrize("actor", [{"token_id": "tk_1", "role": "robot", "robot_id": 'amr-"}7'}, None])
def test_with_actor_is_canonical_and_reversible(actor: dict[str, str] | None) -> None:
    stored = with_actor(TUPLE, actor)
    doc = json.loads(stored)
    assert doc["actor"] == actor
    assert stored == canonical_body(doc)  # the spliced text is what RFC 8785 would write
    assert without_actor(stored) == TUPLE
    assert without_actor(TUPLE) == TUPLE  # bodies stored before actors existed
