"""The policy rules of SPEC §7: outcomes, Wilson intervals, hysteresis, recovery, binding, staleness, expiry."""

from __future__ import annotations

import json
import math
from datetime import datetime, timedelta, timezone
from decimal import Decimal, localcontext
from statistics import NormalDist
from typing import Any

import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from app.errors import InvalidInput
from app.policy import rules
from app.policy.rules import (
    DEGRADED,
    REVOKED,
    VALID,
    CertificatePolicy,
    CertState,
    Observation,
    Outcome,
    PolicyError,
    check_stale,
    default_min_trials,
    effective_status,
    fold,
    initial_state,
    observe,
    probabilistic_outcome,
    probabilistic_rule,
    resolve_policy,
    revoke,
    state_from_json,
    state_to_json,
    timing_outcome,
    timing_rule,
    wilson_interval,
    wilson_z,
    wilson_z2,
)
from tests.support import CASES

D = Decimal
FIXTURES = CASES
T0 = datetime(2025, 12, 13, 12, 0, 0, tzinfo=timezone.utc)


def payload(timing: list[dict[str, Any]] | None = None, probabilistic: list[dict[str, Any]] | None = None,
            policy: dict[str, Any] | None = None, config: str | None = None) -> dict[str, Any]:
    return {"properties": {"timing": timing or [], "probabilistic": probabilistic or []},
            "policy": policy or {}, "bindings": {"config_sha256": config}}


def tobs(seq: int, rob: str, t: str | None = None, pid: str = "leg_deadlines", cfg: str | None = None) -> Observation:
    return Observation(seq, pid, D(t if t is not None else str(seq)), robustness=D(rob), config_sha256=cfg)


def pobs(seq: int, failures: int, trials: int, pid: str = "perception_fail", t: str | None = None,
         cfg: str | None = None) -> Observation:
    return Observation(seq, pid, D(t if t is not None else str(seq)), failures=failures, trials=trials,
                       config_sha256=cfg)


def statuses(policy: CertificatePolicy, observations: list[Observation]) -> list[str]:
    state = initial_state(T0)
    out = []
    for o in observations:
        state, _ = observe(policy, state, o)
        out.append(state.status)
    return out


# ---------------------------------------------------------------------------------------------------- Wilson


def test_z_for_gamma_005_is_1_959964() -> None:
    assert abs(wilson_z(D("0.05")) - D("1.959963984540054235524594430520551528")) < D("1e-35")
    assert round(float(wilson_z(D("0.05"))), 6) == 1.959964


@pytest.mark.parametrize("gamma", ["0.5", "0.2", "0.1", "0.05", "0.01", "0.001", "0.000001"])
def test_z_matches_the_normal_quantile(gamma: str) -> None:
    expected = -NormalDist().inv_cdf(float(gamma) / 2)
    assert math.isclose(float(wilson_z(D(gamma))), expected, rel_tol=1e-13)


def test_z2_is_self_consistent_to_many_digits() -> None:
    # Φ(z) = 1 - γ/2  <=>  erfc(z/√2) = γ; check with an independent float erfc at the float nearest z.
    z = float(wilson_z(D("0.05")))
    assert math.isclose(math.erfc(z / math.sqrt(2)), 0.05, rel_tol=1e-14)


def test_default_min_trials_is_73_for_bound_and_gamma_005() -> None:
    assert default_min_trials(D("0.05"), D("0.05")) == 73


@pytest.mark.parametrize("bound,gamma", [("0.05", "0.05"), ("0.01", "0.05"), ("0.1", "0.01"), ("0.3", "0.2")])
def test_min_trials_is_least_n_where_zero_failures_pass(bound: str, gamma: str) -> None:
    rule = probabilistic_rule("q", D(bound), D(gamma))
    n = rule.min_trials
    assert n == math.ceil(float(wilson_z(D(gamma))) ** 2 * (1 - float(bound)) / float(bound))
    assert probabilistic_outcome(rule, 0, n) is Outcome.PASS
    assert probabilistic_outcome(rule, 0, n - 1) is not Outcome.PASS


def _wilson_reference(s: int, n: int, gamma: str) -> tuple[Decimal, Decimal]:
    with localcontext() as ctx:
        ctx.prec = 60
        z = D(repr(-NormalDist().inv_cdf(float(gamma) / 2)))
        z2 = z * z
        center = (D(s) + z2 / 2) / (n + z2)
        half = z / (n + z2) * (D(s) * (n - s) / n + z2 / 4).sqrt()
        return center - half, center + half


@settings(max_examples=400, deadline=None)
@given(n=st.integers(1, 5000), frac=st.floats(0, 1), bound=st.sampled_from(["0.05", "0.01", "0.2", "0.5"]),
       gamma=st.sampled_from(["0.05", "0.01", "0.1"]))
def test_exact_wilson_comparisons_agree_with_a_direct_computation(n: int, frac: float, bound: str,
                                                                  gamma: str) -> None:
    s = min(n, int(frac * n))
    lo, hi = _wilson_reference(s, n, gamma)
    b = D(bound)
    if min(abs(lo - b), abs(hi - b)) < D("1e-12"):
        return  # the float z of the reference is not precise enough to judge this one
    rule = probabilistic_rule("q", b, D(gamma))
    outcome = probabilistic_outcome(rule, s, n)
    expected = Outcome.FAIL if lo > b else Outcome.PASS if hi <= b else Outcome.INCONCLUSIVE
    assert outcome is expected
    shown_lo, shown_hi = wilson_interval(s, n, D(gamma))
    assert abs(shown_lo - max(lo, D(0))) < D("1e-11") and abs(shown_hi - min(hi, D(1))) < D("1e-11")


def test_conservative_mode_is_inconclusive_below_min_trials_then_the_papers_predicate() -> None:
    rule = probabilistic_rule("q", D("0.05"), D("0.05"), "conservative")
    assert rule.min_trials == 73
    assert probabilistic_outcome(rule, 0, 1) is Outcome.INCONCLUSIVE
    assert probabilistic_outcome(rule, 0, 72) is Outcome.INCONCLUSIVE
    assert probabilistic_outcome(rule, 0, 73) is Outcome.PASS
    assert probabilistic_outcome(rule, 1, 73) is Outcome.FAIL  # upper bound > 0.05 from n >= min_trials
    explicit = probabilistic_rule("q", D("0.05"), D("0.05"), "conservative", min_trials=200)
    assert probabilistic_outcome(explicit, 0, 150) is Outcome.INCONCLUSIVE
    assert probabilistic_outcome(explicit, 0, 200) is Outcome.PASS


def test_significant_mode_needs_the_lower_bound_above_the_bound_to_fail() -> None:
    rule = probabilistic_rule("q", D("0.05"), D("0.05"))
    assert probabilistic_outcome(rule, 0, 1) is Outcome.INCONCLUSIVE  # upper ~0.79 but nothing significant
    assert probabilistic_outcome(rule, 0, 73) is Outcome.PASS
    assert probabilistic_outcome(rule, 20, 250) is Outcome.FAIL
    assert probabilistic_outcome(rule, 16, 200) is Outcome.INCONCLUSIVE
    assert probabilistic_outcome(rule, 0, 0) is Outcome.INCONCLUSIVE


def test_one_failure_in_one_trial_is_significant_only_when_the_lower_bound_clears() -> None:
    # s = n = 1: lower bound = 1/(1+z²) ≈ 0.2066 > 0.05, so one failure in one trial *is* significant.
    lo, _ = wilson_interval(1, 1, D("0.05"))
    assert D("0.2065") < lo < D("0.2067")
    rule = probabilistic_rule("q", D("0.05"), D("0.05"))
    assert probabilistic_outcome(rule, 1, 1) is Outcome.FAIL


# ---------------------------------------------------------------------------------------------------- timing


def test_timing_threshold_is_exact_alpha_times_min_slack() -> None:
    rule = timing_rule("p", "deadlines", D("2.4"), D("0.5"))
    assert rule.threshold == D("1.2")
    assert timing_outcome(rule, D("1.2")) is Outcome.PASS
    assert timing_outcome(rule, D("1.19999999999999999")) is Outcome.FAIL
    wide = timing_rule("p", "deadlines", D("123456789012.345678"), D("0.123456789012345678"))
    with localcontext() as ctx:  # the default 28-digit context would round this product
        ctx.prec = 100
        exact = D("123456789012.345678") * D("0.123456789012345678")
        just_below = exact - D("1e-30")
    assert wide.threshold == exact
    assert timing_outcome(wide, exact) is Outcome.PASS
    assert timing_outcome(wide, just_below) is Outcome.FAIL


def test_paper_case_a_stays_valid() -> None:
    case = FIXTURES["A"]
    policy = CertificatePolicy.from_payload(payload(
        timing=[{"id": "leg_deadlines", "kind": "deadlines", "min_slack": D("2.4")}],
        config=case["request"]["bindings"]["config_sha256"]))
    cfg = case["request"]["bindings"]["config_sha256"]
    obs = [Observation(i, "leg_deadlines", D(str(t["t"])), robustness=D(str(t["robustness"])), config_sha256=cfg)
           for i, t in enumerate(case["evidence"]["tuples"], start=1)]
    state, transitions = fold(policy, initial_state(T0), obs)
    assert state.status == VALID and transitions == []
    assert case["evidence"]["final_status"] == "valid"


def test_paper_case_c_degrades_at_1_and_revokes_at_7() -> None:
    case = FIXTURES["C"]
    cfg = case["request"]["bindings"]["config_sha256"]
    policy = CertificatePolicy.from_payload(payload(
        probabilistic=case["request"]["properties"]["probabilistic"], policy=case["request"]["policy"],
        config=cfg))
    ev = case["evidence"]
    c = ev["counters_per_tuple"]
    rule = policy.rule("perception_fail")
    assert isinstance(rule, rules.ProbabilisticRule)
    outcomes = [probabilistic_outcome(rule, c["failures"] * i, c["trials"] * i) for i in range(1, 8)]
    assert outcomes == [Outcome.INCONCLUSIVE] * 4 + [Outcome.FAIL] * 3
    obs = [pobs(i, c["failures"], c["trials"], t=f"{i}.0", cfg=cfg) for i in range(1, ev["tuples"] + 1)]
    got = statuses(policy, obs)
    for after, want in ev["expect_status_after_tuple"].items():
        assert got[int(after) - 1] == want
    assert got[:6] == [DEGRADED] * 6 and got[6:] == [REVOKED] * (ev["tuples"] - 6)
    state, transitions = fold(policy, initial_state(T0), obs)
    assert [(o.ledger_seq, t.status, t.reason, t.property_id) for o, t in transitions] == [
        (1, DEGRADED, "probabilistic", "perception_fail"), (7, REVOKED, "probabilistic", "perception_fail")]
    assert transitions[1][1].cause == {"kind": "evidence", "seq": 7}
    assert transitions[1][1].detail["failures"] == 28 and transitions[1][1].detail["trials"] == 350
    assert state.reason == ev["reason"]


def test_startup_zero_failures_in_one_trial_is_not_a_degradation_or_revocation() -> None:
    for mode in ("significant", "conservative"):
        policy = CertificatePolicy.from_payload(payload(
            probabilistic=[{"id": "perception_fail", "bound": D("0.05")}], policy={"prob_test": mode, "k": 1}))
        assert statuses(policy, [pobs(1, 0, 1)]) == [VALID]


def test_conservative_mode_revokes_at_startup_failures_only_after_min_trials() -> None:
    policy = CertificatePolicy.from_payload(payload(
        probabilistic=[{"id": "q", "bound": D("0.05")}], policy={"prob_test": "conservative", "k": 2}))
    # 1 failure per 10 trials: inconclusive (and not ok: 0.1 > 0.05) until n >= 73, then fail.
    got = statuses(policy, [pobs(i, 1, 10, pid="q") for i in range(1, 10)])
    assert got[:7] == [DEGRADED] * 7  # n = 10..70 inconclusive, point estimate above bound
    assert got[7] == DEGRADED  # n = 80: first fail
    assert got[8] == REVOKED  # n = 90: second fail, k = 2


# ---------------------------------------------------------------------------------------------------- hysteresis


def timing_policy(k: int = 3, delta: str = "5.0", alpha: str = "0.5", config: str | None = None,
                  **extra: Any) -> CertificatePolicy:
    return CertificatePolicy.from_payload(payload(
        timing=[{"id": "leg_deadlines", "kind": "deadlines", "min_slack": D("2.4")}],
        policy={"k": k, "delta_rev_s": D(delta), "alpha": D(alpha), **extra}, config=config))


def test_k_consecutive_fails_revoke_and_a_pass_breaks_the_run() -> None:
    p = timing_policy(k=3, delta="100")
    assert statuses(p, [tobs(1, "0"), tobs(2, "0"), tobs(3, "0")]) == [DEGRADED, DEGRADED, REVOKED]
    assert statuses(p, [tobs(1, "0"), tobs(2, "0"), tobs(3, "2"), tobs(4, "0"), tobs(5, "0")]) == [DEGRADED] * 5
    assert statuses(p, [tobs(1, "0"), tobs(2, "0"), tobs(3, "2"), tobs(4, "0"), tobs(5, "0"),
                        tobs(6, "0")])[-1] == REVOKED


def test_a_failing_run_spanning_delta_rev_s_revokes_before_k() -> None:
    p = timing_policy(k=10, delta="5.0")
    got = statuses(p, [tobs(1, "0", t="10"), tobs(2, "0", t="14.9"), tobs(3, "0", t="15")])
    assert got == [DEGRADED, DEGRADED, REVOKED]
    with pytest.raises(PolicyError, match="delta_rev_s"):  # admissions never issue a zero span (one resolver)
        timing_policy(k=10, delta="0")


def test_recovery_after_k_consecutive_ok_observations() -> None:
    p = timing_policy(k=3, delta="100")
    got = statuses(p, [tobs(1, "0"), tobs(2, "2"), tobs(3, "2"), tobs(4, "2"), tobs(5, "2")])
    assert got == [DEGRADED, DEGRADED, DEGRADED, VALID, VALID]
    # a not-ok observation during recovery starts the count again
    got = statuses(p, [tobs(1, "0"), tobs(2, "2"), tobs(3, "2"), tobs(4, "0"), tobs(5, "2"), tobs(6, "2"),
                       tobs(7, "2")])
    assert got == [DEGRADED] * 6 + [VALID]


def test_inconclusive_with_point_estimate_within_bound_is_ok() -> None:
    p = CertificatePolicy.from_payload(payload(probabilistic=[{"id": "q", "bound": D("0.05")}], policy={"k": 2}))
    assert statuses(p, [pobs(1, 1, 30, pid="q")]) == [VALID]  # 0.033 <= 0.05, inconclusive: ok
    assert statuses(p, [pobs(1, 2, 30, pid="q")]) == [DEGRADED]  # 0.067 > 0.05


def test_reason_names_a_property_that_still_blocks_recovery() -> None:
    p = CertificatePolicy.from_payload(payload(
        timing=[{"id": "a", "min_slack": D("1")}, {"id": "b", "min_slack": D("1")}], policy={"k": 2,
                                                                                              "delta_rev_s": 99}))
    st0 = initial_state(T0)
    st1, tr1 = observe(p, st0, tobs(1, "0", pid="a"))
    assert tr1 is not None and (st1.status, st1.property_id, st1.reason) == (DEGRADED, "a", "robustness")
    st2, tr2 = observe(p, st1, tobs(2, "0", pid="b"))
    assert tr2 is None and st2.property_id == "a"  # a still pending: reason stays
    st3, _ = observe(p, st2, tobs(3, "1", pid="a"))
    st4, tr4 = observe(p, st3, tobs(4, "1", pid="a"))
    assert tr4 is not None and (st4.status, st4.property_id) == (DEGRADED, "b")  # a recovered, b pending
    st5, _ = observe(p, st4, tobs(5, "1", pid="b"))
    st6, tr6 = observe(p, st5, tobs(6, "1", pid="b"))
    assert tr6 is not None and (st6.status, st6.reason, st6.property_id) == (VALID, None, None)
    assert tr6.previous == DEGRADED


# ---------------------------------------------------------------------------------------------------- binding


def test_binding_mismatch_revokes_at_once() -> None:
    p = timing_policy(config="c" * 64)
    st1, tr = observe(p, initial_state(T0), tobs(1, "2", cfg="d" * 64))
    assert tr is not None and (st1.status, st1.reason, st1.property_id) == (REVOKED, "binding_mismatch", None)
    assert tr.detail["expected"] == "c" * 64
    assert statuses(p, [tobs(1, "2", cfg=None)]) == [REVOKED]  # no hash at all is a mismatch too
    assert statuses(p, [tobs(1, "2", cfg="c" * 64)]) == [VALID]


def test_certificate_without_binding_checks_none() -> None:
    assert statuses(timing_policy(config=None), [tobs(1, "2", cfg="anything"), tobs(2, "2")]) == [VALID, VALID]


def test_revoked_is_final() -> None:
    p = timing_policy(k=1)
    state, transitions = fold(p, initial_state(T0), [tobs(1, "0"), tobs(2, "2"), tobs(3, "2"), tobs(4, "2")])
    assert state.status == REVOKED and len(transitions) == 1 and state.observations == 4
    again, tr = revoke(state, "manual", {"kind": "manual"})
    assert tr is None and again.reason == "robustness"
    manual, tr2 = revoke(initial_state(T0), "manual", {"kind": "manual"})
    assert tr2 is not None and (manual.status, manual.reason) == (REVOKED, "manual") and tr2.previous == VALID


# ---------------------------------------------------------------------------------------------------- time


def test_stale_evidence_degrades_a_valid_certificate_and_k_ok_observations_recover_it() -> None:
    p = timing_policy(k=2, stale_after_s=D("30"))
    st0 = initial_state(T0)
    assert check_stale(p, st0, T0 + timedelta(seconds=29))[1] is None
    st1, tr = check_stale(p, st0, T0 + timedelta(seconds=30))
    assert tr is not None and tr.cause == {"kind": "timer"}
    assert (st1.status, st1.reason) == (DEGRADED, "stale_evidence")
    assert check_stale(p, st1, T0 + timedelta(seconds=99))[1] is None  # already degraded
    at = T0 + timedelta(seconds=40)
    st2, tr2 = observe(p, st1, Observation(1, "leg_deadlines", D(1), robustness=D(2), recorded_at=at))
    assert tr2 is None and st2.status == DEGRADED and st2.last_evidence_at == at
    st3, tr3 = observe(p, st2, Observation(2, "leg_deadlines", D(2), robustness=D(2), recorded_at=at))
    assert tr3 is not None and st3.status == VALID
    assert check_stale(p, st3, at + timedelta(seconds=29))[1] is None


def test_stale_then_failing_evidence_names_the_property() -> None:
    p = timing_policy(k=2, stale_after_s=D("1"), delta="99")
    st1, _ = check_stale(p, initial_state(T0), T0 + timedelta(seconds=5))
    st2, tr = observe(p, st1, tobs(1, "0"))
    assert tr is not None and (st2.reason, st2.property_id) == ("robustness", "leg_deadlines")


def test_no_staleness_without_stale_after_s() -> None:
    assert check_stale(timing_policy(), initial_state(T0), T0 + timedelta(days=9))[1] is None


def test_expiry_is_computed_when_queried() -> None:
    exp = T0 + timedelta(hours=1)
    assert effective_status(VALID, None, None, exp, exp - timedelta(seconds=1)) == (VALID, None, None)
    assert effective_status(DEGRADED, "robustness", "p", exp, exp) == ("expired", "expired", None)
    assert effective_status(REVOKED, "manual", None, exp, exp + timedelta(days=1)) == (REVOKED, "manual", None)


# ---------------------------------------------------------------------------------------------------- durability


observation_lists = st.lists(
    st.one_of(
        st.builds(lambda r, t, c: ("t", r, t, c), st.sampled_from(["0", "1.2", "1.19", "3"]),
                  st.integers(0, 30), st.sampled_from(["c" * 64, "c" * 64, "c" * 64, "x"])),
        st.builds(lambda f, n, t: ("p", f, n, t), st.integers(0, 5), st.integers(5, 60), st.integers(0, 30)),
    ),
    max_size=40,
)


def _to_obs(items: list[tuple[Any, ...]]) -> list[Observation]:
    out = []
    for i, it in enumerate(items, start=1):
        if it[0] == "t":
            out.append(Observation(i, "leg_deadlines", D(it[2]), robustness=D(it[1]), config_sha256=it[3],
                                   recorded_at=T0 + timedelta(seconds=i)))
        else:
            f, n = min(it[1], it[2]), it[2]
            out.append(Observation(i, "perception_fail", D(it[3]), failures=f, trials=n, config_sha256="c" * 64,
                                   recorded_at=T0 + timedelta(seconds=i)))
    return out


MIXED = CertificatePolicy.from_payload(payload(
    timing=[{"id": "leg_deadlines", "min_slack": D("2.4")}],
    probabilistic=[{"id": "perception_fail", "bound": D("0.1"), "gamma": D("0.05")}],
    policy={"k": 3, "delta_rev_s": D("20")}, config="c" * 64))


@settings(max_examples=200, deadline=None)
@given(items=observation_lists, cut=st.integers(0, 40))
def test_resuming_from_json_state_equals_an_uninterrupted_fold(items: list[tuple[Any, ...]], cut: int) -> None:
    obs = _to_obs(items)
    whole, whole_tr = fold(MIXED, initial_state(T0), obs)
    first, tr1 = fold(MIXED, initial_state(T0), obs[:cut])
    restored = state_from_json(json.loads(json.dumps(state_to_json(first))))
    assert restored == first
    second, tr2 = fold(MIXED, restored, obs[cut:])
    assert second == whole
    assert [(o.ledger_seq, t) for o, t in tr1 + tr2] == [(o.ledger_seq, t) for o, t in whole_tr]


@settings(max_examples=200, deadline=None)
@given(items=observation_lists)
def test_transitions_replay_to_the_final_status_and_revoked_is_absorbing(items: list[tuple[Any, ...]]) -> None:
    state, transitions = fold(MIXED, initial_state(T0), _to_obs(items))
    status = VALID
    for _, tr in transitions:
        assert tr.previous == status
        assert status != REVOKED
        status = tr.status
    assert status == state.status
    assert all(t.body()["cause"]["kind"] == "evidence" for _, t in transitions)


# ---------------------------------------------------------------------------------------------------- parsing


def test_policy_defaults_and_validation() -> None:
    d = resolve_policy({})
    assert d == {"alpha": D("0.5"), "k": 3, "delta_rev_s": D("5.0"), "gamma": D("0.05"), "prob_test": "significant",
                 "min_trials": None, "stale_after_s": None}
    assert resolve_policy({"k": 5, "alpha": None})["k"] == 5
    for bad, field in [({"k": 0}, "k"), ({"k": 1.5}, "k"), ({"alpha": 0}, "alpha"), ({"alpha": D("1.1")}, "alpha"),
                       ({"gamma": 1}, "gamma"), ({"prob_test": "bayes"}, "prob_test"),
                       ({"min_trials": 0}, "min_trials"), ({"stale_after_s": 0}, "stale_after_s"),
                       ({"delta_rev_s": -1}, "delta_rev_s"), ({"delta_rev_s": 0}, "delta_rev_s"),
                       ({"delta_rev_s": 10 * 365 * 86400 + 1}, "delta_rev_s"), ({"colour": 1}, "policy")]:
        with pytest.raises(PolicyError, match=field if field != "policy" else "unknown") as info:
            resolve_policy(bad)
        assert info.value.field == field and isinstance(info.value, InvalidInput)


def test_from_payload_resolves_per_property_overrides() -> None:
    p = CertificatePolicy.from_payload(payload(
        timing=[{"id": "a", "min_slack": D("2"), "alpha": D("0.25")}, {"id": "b", "min_slack": D("2")}],
        probabilistic=[{"id": "q", "bound": D("0.05"), "gamma": D("0.01")}],
        policy={"alpha": D("0.5"), "gamma": D("0.05")}))
    a, b, q = p.rule("a"), p.rule("b"), p.rule("q")
    assert isinstance(a, rules.TimingRule) and a.threshold == D("0.5")
    assert isinstance(b, rules.TimingRule) and b.threshold == D("1")
    assert isinstance(q, rules.ProbabilisticRule) and q.gamma == D("0.01") and q.min_trials == 127
    assert p.rule("nope") is None and p.property_ids == ("a", "b", "q")
    with pytest.raises(PolicyError, match="unique"):
        CertificatePolicy.from_payload(payload(timing=[{"id": "a", "min_slack": 1}],
                                               probabilistic=[{"id": "a", "bound": D("0.1")}]))


def test_unknown_property_changes_nothing() -> None:
    st1, tr = observe(timing_policy(), CertState(), tobs(1, "0", pid="other"))
    assert tr is None and st1.status == VALID and st1.observations == 1


def test_counter_validation() -> None:
    assert rules.observation_counts_ok(0, 0) == (0, 0)
    assert rules.observation_counts_ok(D(2), 5) == (2, 5)
    for f, n in [(3, 2), (-1, 2), (True, 2), (D("1.5"), 3)]:
        with pytest.raises(InvalidInput, match="counters"):
            rules.observation_counts_ok(f, n)


def test_z2_is_cached_and_rejects_bad_gamma() -> None:
    assert wilson_z2(D("0.05")) is wilson_z2(D("0.05"))
    with pytest.raises(PolicyError, match="gamma"):
        wilson_z2(D("1"))
    with pytest.raises(PolicyError, match="gamma"):
        wilson_z2(D("1e-600"))  # no float underflow, no minutes of digits: refused
    assert math.isclose(float(wilson_z(D("1e-12"))), -NormalDist().inv_cdf(0.5e-12), rel_tol=1e-12)
