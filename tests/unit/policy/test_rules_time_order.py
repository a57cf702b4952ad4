"""`t` going backwards cannot hide a failing run from delta_rev_s: a run spans its largest minus its smallest
`t`, whatever order the robot sends them in (and states stored before this rule read back unchanged)."""

from __future__ import annotations

import itertools
import json
from decimal import Decimal as D
from typing import Any

from app.policy import rules
from app.policy.rules import CertificatePolicy, Observation

POLICY = CertificatePolicy.from_payload({
    "properties": {"timing": [{"id": "leg_deadlines", "kind": "deadlines", "min_slack": D("2.4")}],
                   "probabilistic": []},
    "policy": {"k": 10, "delta_rev_s": D("5.0")}, "bindings": {"config_sha256": None}})


def fold(ts: list[str], robustness: str = "0") -> list[tuple[str, Any]]:
    state = rules.initial_state()
    out = []
    for seq, t in enumerate(ts, start=1):
        state, tr = rules.observe(POLICY, state, Observation(seq, "leg_deadlines", D(t), robustness=D(robustness)))
        out.append((state.status, None if tr is None else tr.reason))
        state = rules.state_from_json(json.loads(json.dumps(rules.state_to_json(state))))  # as the worker stores
    return out


def test_the_findings_backwards_run_revokes_like_the_same_run_in_order() -> None:
    backwards = fold(["1000", "500", "0", "900"])
    in_order = fold(["0", "500", "900", "1000"])
    assert backwards[1] == ("revoked", "robustness") == in_order[1]
    assert [s for s, _ in backwards] == [s for s, _ in in_order]


def test_any_order_of_a_run_spanning_delta_rev_s_revokes_when_the_span_is_reached() -> None:
    ts = ["10", "12", "14.9", "15"]  # spans 5.0 only with both 10 and 15
    for perm in itertools.permutations(ts):
        got = [s for s, _ in fold(list(perm))]
        seen: list[D] = []
        want = []
        for t in perm:
            seen.append(D(t))
            want.append("revoked" if max(seen) - min(seen) >= D("5.0") or "revoked" in want else "degraded")
        assert got == want, perm


def test_a_short_run_with_t_repeating_or_going_back_a_little_stays_degraded() -> None:
    assert [s for s, _ in fold(["10", "9", "10", "12"])] == ["degraded"] * 4


def test_a_state_stored_before_the_rule_reads_back_as_a_run_starting_and_ending_at_its_start() -> None:
    state = rules.initial_state()
    state, _ = rules.observe(POLICY, state, Observation(1, "leg_deadlines", D("10"), robustness=D("0")))
    doc = rules.state_to_json(state)
    for p in doc["properties"].values():
        del p["fail_run_max_t"]
    old = rules.state_from_json(doc)
    assert old.prop("leg_deadlines").fail_run_max_t is None
    state, tr = rules.observe(POLICY, old, Observation(2, "leg_deadlines", D("4"), robustness=D("0")))
    assert state.status == "revoked" and tr is not None  # span 10 - 4 = 6 >= 5
