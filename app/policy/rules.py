"""The policy rules of SPEC §7 as pure functions: evidence observations -> outcomes -> certificate status.

Nothing here touches the database or the clock: the worker (app/policy/worker.py) folds `observe` over a
certificate's evidence in ledger order, starting from `initial_state`, and writes every `Transition` it returns
as a ledger entry. `CertState` round-trips through JSON (`state_to_json` / `state_from_json`), so the fold can be
resumed after a crash from the worker's durable state and gives exactly what an uninterrupted run gives.

Exactness:

* Counts are ints; times, robustness values and thresholds are Decimals computed in a context wide enough that
  no operation rounds (`alpha * min_slack`, `t - t_first`), so `robustness >= alpha * min_slack` is exact.
* Wilson score bounds are irrational, but each comparison with `bound` reduces (squaring once, with the sign
  checked first) to an inequality between integers that involves z only through z^2. z^2 = Φ⁻¹(1 - γ/2)^2 is
  computed once per γ with 60+ significant digits (erf series + Newton in `decimal`) and rounded to
  `Z2_DIGITS` significant digits; every decision is then exact for that z^2. It can differ from the decision
  for the true irrational z^2 only when a Wilson bound lies within about 1e-38 (relative) of `bound`, which
  no count below 10^15 trials reaches for bounds and confidences given with at most 18 digits.

Semantics chosen where SPEC §7 leaves room (documented for the project docs):

* A probabilistic property with no trials yet (n = 0) is `inconclusive` and ok (there is no estimate).
* `conservative` mode is `inconclusive` whenever n < min_trials, even if the upper bound is already <= bound.
* When the certificate binds `config_sha256`, a tuple without one is a mismatch, like a different one.
* A timing tuple without `robustness` (ingestion refuses those) counts as `fail`.
* Staleness (`stale_after_s`) only degrades a `valid` certificate; it then acts like a property whose
  latest observation was not ok: it recovers after k consecutive ok observations of any property.
* While `degraded`, `reason`/`property_id` name a property that still blocks recovery: the one that degraded
  the certificate while it stays pending, else the pending property observed last, else the first pending one
  in certificate order, else `stale_evidence`. A change of reason is a transition too (status unchanged).
* `expired` is computed at query time (`effective_status`); a revoked certificate stays `revoked` after `exp`.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field, replace
from datetime import datetime, timedelta
from decimal import Context, Decimal, localcontext
from enum import Enum
from fractions import Fraction
from functools import lru_cache
from statistics import NormalDist
from typing import Any, Iterable, Mapping, Sequence

from app.errors import InvalidInput
from app.numbers import NumberError, to_decimal
from app.numbers import canonical_text as _canonical_text

VALID = "valid"
DEGRADED = "degraded"
REVOKED = "revoked"
EXPIRED = "expired"

TIMING_REASON = "robustness"
PROBABILISTIC_REASON = "probabilistic"
BINDING_REASON = "binding_mismatch"
MANUAL_REASON = "manual"
SUPERSEDED_REASON = "superseded"
STALE_REASON = "stale_evidence"
EXPIRED_REASON = "expired"

PROB_TESTS = ("significant", "conservative")
DEFAULT_POLICY: Mapping[str, Any] = {
    "alpha": Decimal("0.5"), "k": 3, "delta_rev_s": Decimal("5.0"), "gamma": Decimal("0.05"),
    "prob_test": "significant", "min_trials": None, "stale_after_s": None,
}

Z2_DIGITS = 40
# Confidence 1 - 1e-12 is far beyond any use; below it z costs ever more digits to compute (and floats underflow).
MIN_GAMMA = Decimal("1e-12")
# A policy period longer than any certificate's validity (at most ten years) could never elapse.
MAX_VALIDITY_S = 10 * 365 * 86400
MAX_PERIOD_S = MAX_VALIDITY_S
# Wide enough that adding, subtracting or multiplying two SPEC §1 decimals (<= 18 digits, < 1e12) never rounds.
_EXACT = Context(prec=400)


def _text(d: Decimal) -> str:
    """Canonical decimal text without the default context's 28-digit rounding."""
    with localcontext(_EXACT):
        return _canonical_text(d)


class Outcome(str, Enum):
    """The outcome of one observation (SPEC §7)."""

    PASS = "pass"
    FAIL = "fail"
    INCONCLUSIVE = "inconclusive"


class PolicyError(InvalidInput):
    """A policy or property parameter is out of range (HTTP 422 at admission)."""


# --------------------------------------------------------------------------------------------------------------
# z^2 = Φ⁻¹(1 - γ/2)^2 to many digits, with decimal arithmetic only.


def _pi(prec: int) -> Decimal:
    """π to `prec` digits by Machin's formula π = 16·arccot 5 - 4·arccot 239, in scaled integers."""
    unity: int = 10 ** (prec + 10)

    def arccot(x: int) -> int:
        total = term = unity // x
        x2, n, sign = x * x, 3, -1
        while term:
            term //= x2
            total += sign * (term // n)
            sign, n = -sign, n + 2
        return total

    with localcontext() as ctx:
        ctx.prec = prec
        return Decimal(4 * (4 * arccot(5) - arccot(239))) / Decimal(unity)


def _erf(y: Decimal, two_over_sqrt_pi: Decimal) -> Decimal:
    """erf(y) for y >= 0 by the all-positive series (2/√π)·e^{-y²}·Σ 2^n y^{2n+1}/(2n+1)!! (no cancellation)."""
    y2 = y * y
    term = total = y
    n = 0
    with localcontext() as ctx:
        eps = Decimal(1).scaleb(-(ctx.prec + 2))
    while term > total * eps:
        n += 1
        term = term * 2 * y2 / (2 * n + 1)
        total += term
    return two_over_sqrt_pi * (-y2).exp() * total


@lru_cache(maxsize=64)
def wilson_z2(gamma: Decimal) -> Fraction:
    """z² with z = Φ⁻¹(1 - γ/2), rounded to `Z2_DIGITS` significant digits, as an exact Fraction."""
    if not (MIN_GAMMA <= gamma < 1):
        raise PolicyError(f"gamma must be in [{MIN_GAMMA}, 1)", field="gamma")
    prec = 60 + 2 * max(0, -gamma.adjusted())
    with localcontext() as ctx:
        ctx.prec = prec
        sqrt_pi = _pi(prec + 5).sqrt()
        two_over_sqrt_pi = 2 / sqrt_pi
        target = 1 - gamma  # erf(z/√2) = 1 - γ  <=>  Φ(z) = 1 - γ/2
        z0 = -NormalDist().inv_cdf(float(gamma) / 2)
        y = Decimal(repr(z0)) / Decimal(2).sqrt()
        tol = Decimal(10) ** -(prec - 8)
        for _ in range(200):
            step = (_erf(y, two_over_sqrt_pi) - target) / (two_over_sqrt_pi * (-(y * y)).exp())
            y -= step
            if abs(step) <= tol * y:
                break
        w = 2 * y * y
    return Fraction(Context(prec=Z2_DIGITS).plus(w))


def wilson_z(gamma: Decimal) -> Decimal:
    """z = Φ⁻¹(1 - γ/2) (1.959964 for γ = 0.05), for display; decisions use `wilson_z2`."""
    w = wilson_z2(gamma)
    with localcontext() as ctx:
        ctx.prec = Z2_DIGITS
        return (Decimal(w.numerator) / Decimal(w.denominator)).sqrt()


def default_min_trials(bound: Decimal, gamma: Decimal) -> int:
    """The least n at which zero failures pass: ceil(z²(1 - bound)/bound) (73 for bound 0.05, γ 0.05)."""
    b = Fraction(bound)
    return math.ceil(wilson_z2(gamma) * (1 - b) / b)


def wilson_interval(failures: int, trials: int, gamma: Decimal) -> tuple[Decimal, Decimal]:
    """The Wilson score interval at 1 - γ, rounded to 12 decimals: for reports only, never for decisions."""
    if trials <= 0:
        return Decimal(0), Decimal(1)
    w = wilson_z2(gamma)
    with localcontext() as ctx:
        ctx.prec = 50
        z2 = Decimal(w.numerator) / Decimal(w.denominator)
        s, n = Decimal(failures), Decimal(trials)
        center = s + z2 / 2
        half = (z2 * (s * (n - s) / n + z2 / 4)).sqrt()
        lo, hi = (center - half) / (n + z2), (center + half) / (n + z2)
        q = Decimal("1e-12")
        return max(lo, Decimal(0)).quantize(q), min(hi, Decimal(1)).quantize(q)


# --------------------------------------------------------------------------------------------------------------
# Certificate policy (from the signed payload).


@dataclass(frozen=True, slots=True)
class TimingRule:
    """A timing property: an observation passes when `robustness >= threshold = alpha * min_slack`."""

    id: str
    kind: str
    min_slack: Decimal
    alpha: Decimal
    threshold: Decimal


@dataclass(frozen=True, slots=True)
class ProbabilisticRule:
    """A probabilistic property: accumulated s failures in n trials tested against `bound` (Wilson at 1-γ)."""

    id: str
    bound: Decimal
    gamma: Decimal
    prob_test: str
    min_trials: int
    # bound = bn/bd and z² = wn/wd, for the integer form of the Wilson comparisons.
    _bn: int = field(repr=False)
    _bd: int = field(repr=False)
    _wn: int = field(repr=False)
    _wd: int = field(repr=False)


Rule = TimingRule | ProbabilisticRule


@dataclass(frozen=True)
class CertificatePolicy:
    """What the policy needs to know about one certificate: thresholds, hysteresis and the binding."""

    k: int
    delta_rev_s: Decimal
    stale_after_s: Decimal | None
    config_sha256: str | None
    rules: tuple[Rule, ...]
    _index: Mapping[str, int] = field(repr=False, compare=False, hash=False, default_factory=dict)

    def __post_init__(self) -> None:
        object.__setattr__(self, "_index", {r.id: i for i, r in enumerate(self.rules)})

    def rule(self, property_id: str) -> Rule | None:
        i = self._index.get(property_id)
        return None if i is None else self.rules[i]

    def order(self, property_id: str) -> int:
        return self._index.get(property_id, len(self.rules))

    @property
    def property_ids(self) -> tuple[str, ...]:
        return tuple(r.id for r in self.rules)

    @classmethod
    def from_payload(cls, payload: Mapping[str, Any]) -> "CertificatePolicy":
        """Build from a certificate payload (SPEC §5): `policy`, `properties`, `bindings.config_sha256`."""
        policy = resolve_policy(payload.get("policy") or {})
        props = payload.get("properties") or {}
        rules: list[Rule] = []
        for p in props.get("timing") or []:
            alpha = _dec(p.get("alpha", policy["alpha"]), "alpha")
            _check_alpha(alpha)
            if p.get("min_slack") is None:
                raise PolicyError(f"timing property {p.get('id')!r} has no resolved min_slack", field="min_slack")
            rules.append(timing_rule(str(p["id"]), str(p.get("kind", "deadlines")),
                                     _dec(p["min_slack"], "min_slack"), alpha))
        for p in props.get("probabilistic") or []:
            gamma = _dec(p.get("gamma", policy["gamma"]), "gamma")
            mt = p.get("min_trials", policy["min_trials"])
            rules.append(probabilistic_rule(str(p["id"]), _dec(p["bound"], "bound"), gamma,
                                            str(p.get("prob_test", policy["prob_test"])),
                                            None if mt is None else int(mt)))
        ids = [r.id for r in rules]
        if len(set(ids)) != len(ids):
            raise PolicyError("property ids must be unique across timing and probabilistic", field="properties")
        bindings = payload.get("bindings") or {}
        return cls(k=policy["k"], delta_rev_s=policy["delta_rev_s"], stale_after_s=policy["stale_after_s"],
                   config_sha256=bindings.get("config_sha256"), rules=tuple(rules))


def _dec(v: Any, name: str) -> Decimal:
    """A number of a certificate payload. The payload is the CA's own, so derived values (a min_slack of more
    than 18 digits, say) are taken exactly as signed; only the SPEC §1 input limits are not re-applied."""
    if isinstance(v, Decimal) and v.is_finite():
        return v
    if isinstance(v, int) and not isinstance(v, bool):
        return Decimal(v)
    try:
        return to_decimal(v)
    except NumberError as exc:
        raise PolicyError(f"{name} {exc}", field=name) from exc


def _check_alpha(alpha: Decimal) -> None:
    if not (0 < alpha <= 1):
        raise PolicyError("alpha must be in (0, 1]", field="alpha")


def resolve_policy(given: Mapping[str, Any], where: str = "") -> dict[str, Any]:
    """SPEC §8's defaults merged field by field under `given`, validated; numbers as Decimal/int.

    The one resolver: admissions (with `where="policy"`, so errors name `policy.<field>`) and the worker's
    reading of a signed payload apply the same rules, so a certificate is judged by the policy it was issued with.
    """
    def name(f: str) -> str:
        return f"{where}.{f}" if where else f

    def bad(f: str, msg: str) -> PolicyError:
        return PolicyError(f"{name(f)} {msg}", field=name(f))

    unknown = set(given) - set(DEFAULT_POLICY)
    if unknown:
        raise PolicyError(f"unknown policy field(s): {', '.join(sorted(unknown))}", field=where or "policy")
    merged = {**DEFAULT_POLICY, **{k: v for k, v in given.items() if v is not None or k in
                                   ("min_trials", "stale_after_s")}}
    out: dict[str, Any] = {}
    out["alpha"] = _dec(merged["alpha"], name("alpha"))
    if not 0 < out["alpha"] <= 1:
        raise bad("alpha", f"must be in (0, 1] (got {out['alpha']})")
    k = merged["k"]
    if isinstance(k, bool) or not isinstance(k, (int, Decimal)) or int(k) != k or int(k) < 1:
        raise bad("k", "must be an integer >= 1")
    out["k"] = int(k)
    out["delta_rev_s"] = _dec(merged["delta_rev_s"], name("delta_rev_s"))
    if out["delta_rev_s"] <= 0:
        raise bad("delta_rev_s", "must be > 0")
    if out["delta_rev_s"] > MAX_PERIOD_S:
        raise bad("delta_rev_s", f"must be at most {MAX_PERIOD_S}")
    out["gamma"] = _dec(merged["gamma"], name("gamma"))
    if not 0 < out["gamma"] < 1:
        raise bad("gamma", f"must be in (0, 1) (got {out['gamma']})")
    if out["gamma"] < MIN_GAMMA:
        raise bad("gamma", f"must be at least {MIN_GAMMA} (got {out['gamma']})")
    if merged["prob_test"] not in PROB_TESTS:
        raise bad("prob_test", "must be 'significant' or 'conservative'")
    out["prob_test"] = merged["prob_test"]
    mt = merged["min_trials"]
    if mt is not None and (isinstance(mt, bool) or not isinstance(mt, (int, Decimal)) or int(mt) != mt
                           or int(mt) < 1):
        raise bad("min_trials", "must be null or an integer >= 1")
    out["min_trials"] = None if mt is None else int(mt)
    sa = merged["stale_after_s"]
    out["stale_after_s"] = None if sa is None else _dec(sa, name("stale_after_s"))
    if out["stale_after_s"] is not None and not 0 < out["stale_after_s"] <= MAX_PERIOD_S:
        raise bad("stale_after_s", f"must be in (0, {MAX_PERIOD_S}]")
    return out


def timing_rule(property_id: str, kind: str, min_slack: Decimal, alpha: Decimal) -> TimingRule:
    """A timing rule with its exact threshold alpha * min_slack."""
    return TimingRule(property_id, kind, min_slack, alpha, _EXACT.multiply(alpha, min_slack))


def probabilistic_rule(property_id: str, bound: Decimal, gamma: Decimal, prob_test: str = "significant",
                       min_trials: int | None = None) -> ProbabilisticRule:
    """A probabilistic rule; `min_trials` None means `default_min_trials(bound, gamma)`."""
    if not (0 < bound < 1):
        raise PolicyError(f"bound of {property_id!r} must be in (0, 1)", field="bound")
    if not (MIN_GAMMA <= gamma < 1):
        raise PolicyError(f"gamma of {property_id!r} must be in [{MIN_GAMMA}, 1)", field="gamma")
    if prob_test not in PROB_TESTS:
        raise PolicyError("prob_test must be 'significant' or 'conservative'", field="prob_test")
    if min_trials is not None and min_trials < 1:
        raise PolicyError("min_trials must be >= 1", field="min_trials")
    b, w = Fraction(bound), wilson_z2(gamma)
    return ProbabilisticRule(property_id, bound, gamma, prob_test,
                             default_min_trials(bound, gamma) if min_trials is None else min_trials,
                             b.numerator, b.denominator, w.numerator, w.denominator)


# --------------------------------------------------------------------------------------------------------------
# Outcomes of single observations.


def timing_outcome(rule: TimingRule, robustness: Decimal | None) -> Outcome:
    """`pass` when robustness >= alpha * min_slack (exact), else `fail`."""
    if robustness is None:
        return Outcome.FAIL
    return Outcome.PASS if robustness >= rule.threshold else Outcome.FAIL


def _wilson_sides(rule: ProbabilisticRule, s: int, n: int) -> tuple[bool, bool]:
    """(upper <= bound, lower > bound), exactly for the rounded z², in integers.

    With b = bn/bd and w = z² = wn/wd: upper <= b  <=>  z·√Q <= R  and  lower > b  <=>  z·√Q < -R, where
    Q = s(n-s)/n + w/4 and R = b(n+w) - s - w/2. Scaled to integers, R has the sign of
    Rn = 2·bn·(n·wd + wn) - 2·bd·wd·s - bd·wn and (squaring both non-negative sides) w·Q vs R² becomes
    X = bd²·wn·(4·wd·s·(n-s) + n·wn) vs Y = n·Rn².
    """
    bn, bd, wn, wd = rule._bn, rule._bd, rule._wn, rule._wd
    rn = 2 * bn * (n * wd + wn) - 2 * bd * wd * s - bd * wn
    x = bd * bd * wn * (4 * wd * s * (n - s) + n * wn)
    y = n * rn * rn
    return (rn >= 0 and x <= y), (rn < 0 and x < y)


def probabilistic_outcome(rule: ProbabilisticRule, failures: int, trials: int) -> Outcome:
    """The outcome for s failures in n trials (accumulated) under the rule's `prob_test` (SPEC §7 table)."""
    if trials <= 0:
        return Outcome.INCONCLUSIVE
    upper_ok, lower_above = _wilson_sides(rule, failures, trials)
    if rule.prob_test == "significant":
        if lower_above:
            return Outcome.FAIL
        return Outcome.PASS if upper_ok else Outcome.INCONCLUSIVE
    if trials < rule.min_trials:
        return Outcome.INCONCLUSIVE
    return Outcome.PASS if upper_ok else Outcome.FAIL


def point_estimate_within(rule: ProbabilisticRule, failures: int, trials: int) -> bool:
    """s/n <= bound, exactly (true when n = 0: no estimate, nothing against the bound)."""
    return trials <= 0 or failures * rule._bd <= rule._bn * trials


# --------------------------------------------------------------------------------------------------------------
# State and transitions.


@dataclass(frozen=True, slots=True)
class Observation:
    """One evidence tuple as the policy sees it, in ledger order."""

    ledger_seq: int
    property_id: str
    t: Decimal
    robustness: Decimal | None = None
    failures: int = 0
    trials: int = 0
    config_sha256: str | None = None
    recorded_at: datetime | None = None


@dataclass(frozen=True, slots=True)
class PropertyState:
    """Per-property memory: accumulated counters, the failing run and recovery progress."""

    failures: int = 0
    trials: int = 0
    observations: int = 0
    last_outcome: Outcome | None = None
    last_ok: bool = True
    fail_run: int = 0
    fail_run_start_t: Decimal | None = None  # the smallest `t` of the failing run
    pending: bool = False  # its latest not-ok observation has not yet been followed by k consecutive ok ones
    ok_streak: int = 0
    # The largest `t` of the failing run (None: equal to fail_run_start_t). A run spans max t - min t, so a
    # robot sending `t` backwards (1000, 500, 0, 900) cannot keep a long failing run under delta_rev_s.
    fail_run_max_t: Decimal | None = None


@dataclass(frozen=True)
class CertState:
    """A certificate's policy state; what the worker folds observations into and stores between batches."""

    status: str = VALID
    reason: str | None = None
    property_id: str | None = None
    properties: tuple[tuple[str, PropertyState], ...] = ()
    stale: bool = False
    stale_ok_streak: int = 0
    last_evidence_at: datetime | None = None
    observations: int = 0
    # Ledger seq up to which this certificate's evidence is already folded in, ahead of the worker's cursor
    # (a manual revocation folds pending evidence first, so statuses follow ledger order); the worker skips it.
    applied_through: int = 0

    def prop(self, property_id: str) -> PropertyState:
        for pid, ps in self.properties:
            if pid == property_id:
                return ps
        return PropertyState()

    def with_prop(self, property_id: str, ps: PropertyState) -> "CertState":
        return replace(self, properties=_with_prop(self.properties, property_id, ps))


@dataclass(frozen=True)
class Transition:
    """A status change to be written to the ledger: new status, why, and what caused it (SPEC §7)."""

    status: str
    reason: str | None
    property_id: str | None
    previous: str
    cause: Mapping[str, Any]
    detail: Mapping[str, Any] = field(default_factory=dict)

    def body(self) -> dict[str, Any]:
        """The ledger body of the status change (numbers already strings or small ints)."""
        return {"status": self.status, "reason": self.reason, "property_id": self.property_id,
                "previous": self.previous, "cause": dict(self.cause), "detail": dict(self.detail)}


def initial_state(issued_at: datetime | None = None) -> CertState:
    """A freshly admitted certificate: `valid`, no evidence; staleness is measured from issuance."""
    return CertState(last_evidence_at=issued_at)


def _reason_for(rule: Rule | None) -> str:
    return PROBABILISTIC_REASON if isinstance(rule, ProbabilisticRule) else TIMING_REASON


def _change(old: CertState, new: CertState, cause: Mapping[str, Any],
            detail: Mapping[str, Any]) -> tuple[CertState, Transition | None]:
    if (old.status, old.reason, old.property_id) == (new.status, new.reason, new.property_id):
        return new, None
    return new, Transition(new.status, new.reason, new.property_id, old.status, cause, detail)


def observe(policy: CertificatePolicy, state: CertState, obs: Observation) -> tuple[CertState, Transition | None]:
    """Apply one observation; return the new state and the status change it causes, if any.

    Written for the worker's hot loop: each value is computed once and each state object built once.
    """
    last_ev = obs.recorded_at or state.last_evidence_at
    n_obs = state.observations + 1
    if state.status == REVOKED:
        return replace(state, observations=n_obs, last_evidence_at=last_ev), None  # final; audit data only
    cause = {"kind": "evidence", "seq": obs.ledger_seq}
    if policy.config_sha256 is not None and obs.config_sha256 != policy.config_sha256:
        revoked = CertState(REVOKED, BINDING_REASON, None, state.properties, state.stale, state.stale_ok_streak,
                            last_ev, n_obs, state.applied_through)
        return _change(state, revoked, cause, {"property_id": obs.property_id, "config_sha256": obs.config_sha256,
                                               "expected": policy.config_sha256})
    rule = policy.rule(obs.property_id)
    if rule is None:  # ingestion refuses unknown properties; never let one change a status
        return replace(state, observations=n_obs, last_evidence_at=last_ev), None
    ps = state.prop(obs.property_id)
    s, n = ps.failures, ps.trials
    if isinstance(rule, TimingRule):
        outcome = timing_outcome(rule, obs.robustness)
        ok = outcome is Outcome.PASS
    else:
        s, n = s + obs.failures, n + obs.trials
        outcome = probabilistic_outcome(rule, s, n)
        ok = outcome is Outcome.PASS or (outcome is Outcome.INCONCLUSIVE and point_estimate_within(rule, s, n))
    fail_max: Decimal | None
    if outcome is Outcome.FAIL:
        if ps.last_outcome is Outcome.FAIL and ps.fail_run_start_t is not None:
            prev_max = ps.fail_run_start_t if ps.fail_run_max_t is None else ps.fail_run_max_t
            fail_run = ps.fail_run + 1
            fail_start, fail_max = min(ps.fail_run_start_t, obs.t), max(prev_max, obs.t)
        else:
            fail_run, fail_start, fail_max = 1, obs.t, obs.t
    else:
        fail_run, fail_start, fail_max = 0, None, None
    pending, ok_streak = ps.pending, ps.ok_streak
    if not ok:
        pending, ok_streak = True, 0
    elif pending:
        ok_streak += 1
        if ok_streak >= policy.k:
            pending, ok_streak = False, 0
    new_ps = PropertyState(s, n, ps.observations + 1, outcome, ok, fail_run, fail_start, pending, ok_streak,
                           fail_max)
    props = _with_prop(state.properties, obs.property_id, new_ps)
    stale, stale_streak = state.stale, state.stale_ok_streak
    if stale:
        stale_streak = stale_streak + 1 if ok else 0
        if stale_streak >= policy.k:
            stale, stale_streak = False, 0
    reason: str | None
    pid: str | None
    if fail_start is not None and fail_max is not None and (
            fail_run >= policy.k or _EXACT.subtract(fail_max, fail_start) >= policy.delta_rev_s):
        status, reason, pid = REVOKED, _reason_for(rule), rule.id
    else:
        status, reason, pid = _settle(policy, state.status, state.property_id, props, stale, obs.property_id)
    new = CertState(status, reason, pid, props, stale, stale_streak, last_ev, n_obs, state.applied_through)
    if (state.status, state.reason, state.property_id) == (status, reason, pid):
        return new, None
    return _change(state, new, cause, _observation_detail(rule, obs, outcome, new_ps))


def _with_prop(props: tuple[tuple[str, PropertyState], ...], pid: str,
               ps: PropertyState) -> tuple[tuple[str, PropertyState], ...]:
    """`props` (sorted by id) with `pid` set to `ps`."""
    for i, (k, _) in enumerate(props):
        if k == pid:
            return props[:i] + ((pid, ps),) + props[i + 1:]
    return tuple(sorted(props + ((pid, ps),)))


def _observation_detail(rule: Rule, obs: Observation, outcome: Outcome, ps: PropertyState) -> dict[str, Any]:
    """What the causing observation showed, for the status-change ledger entry (computed only on changes)."""
    detail: dict[str, Any] = {"outcome": outcome.value, "t": _text(obs.t), "fail_run": ps.fail_run}
    if isinstance(rule, TimingRule):
        detail["robustness"] = None if obs.robustness is None else _text(obs.robustness)
        detail["threshold"] = _text(rule.threshold)
    else:
        lo, hi = wilson_interval(ps.failures, ps.trials, rule.gamma)
        detail.update({"failures": ps.failures, "trials": ps.trials, "bound": _text(rule.bound),
                       "wilson_lower": _text(lo), "wilson_upper": _text(hi)})
    if ps.fail_run_start_t is not None:
        detail["fail_run_start_t"] = _text(ps.fail_run_start_t)
    return detail


def _settle(policy: CertificatePolicy, status: str, current_pid: str | None,
            props: tuple[tuple[str, PropertyState], ...], stale: bool,
            observed: str | None) -> tuple[str, str | None, str | None]:
    """(status, reason, property_id): valid/degraded from the pending properties and staleness, reason stable."""
    pending = [pid for pid, ps in props if ps.pending and policy.rule(pid) is not None]
    if not pending and not stale:
        return VALID, None, None
    if status == DEGRADED and current_pid in pending:
        return DEGRADED, _reason_for(policy.rule(current_pid)), current_pid
    if observed in pending:
        pid: str | None = observed
    elif pending:
        pid = min(pending, key=policy.order)
    else:
        pid = None
    if pid is None:
        return DEGRADED, STALE_REASON, None
    return DEGRADED, _reason_for(policy.rule(pid)), pid


def fold(policy: CertificatePolicy, state: CertState,
         observations: Iterable[Observation]) -> tuple[CertState, list[tuple[Observation, Transition]]]:
    """`observe` over observations in ledger order; the transitions with the observation that caused each."""
    out: list[tuple[Observation, Transition]] = []
    for obs in observations:
        state, tr = observe(policy, state, obs)
        if tr is not None:
            out.append((obs, tr))
    return state, out


def check_stale(policy: CertificatePolicy, state: CertState, now: datetime) -> tuple[CertState, Transition | None]:
    """Degrade a `valid` certificate with no evidence for `stale_after_s` of wall clock (cause `timer`)."""
    if policy.stale_after_s is None or state.status != VALID or state.last_evidence_at is None:
        return state, None
    idle = Decimal(str((now - state.last_evidence_at).total_seconds()))
    if idle < policy.stale_after_s:
        return state, None
    new = replace(state, status=DEGRADED, reason=STALE_REASON, property_id=None, stale=True, stale_ok_streak=0)
    return _change(state, new, {"kind": "timer"}, {"idle_s": _text(idle),
                                                   "stale_after_s": _text(policy.stale_after_s)})


def stale_deadline(policy: CertificatePolicy, state: CertState) -> datetime | None:
    """When `check_stale` would next degrade this certificate (None if it never will as things stand)."""
    if policy.stale_after_s is None or state.status != VALID or state.last_evidence_at is None:
        return None
    return state.last_evidence_at + timedelta(seconds=float(policy.stale_after_s))


def revoke(state: CertState, reason: str, cause: Mapping[str, Any],
           detail: Mapping[str, Any] | None = None) -> tuple[CertState, Transition | None]:
    """Revoke by hand or by supersession; a revoked certificate keeps its first reason (no transition)."""
    if state.status == REVOKED:
        return state, None
    new = replace(state, status=REVOKED, reason=reason, property_id=None)
    return _change(state, new, cause, detail or {})


def effective_status(status: str, reason: str | None, property_id: str | None, expires_at: datetime,
                     now: datetime) -> tuple[str, str | None, str | None]:
    """The status a query reports: `expired` once `exp` has passed, unless the certificate is revoked."""
    if status != REVOKED and now >= expires_at:
        return EXPIRED, EXPIRED_REASON, None
    return status, reason, property_id


# --------------------------------------------------------------------------------------------------------------
# JSON form of the state (the worker's durable memory).


def _dt_text(d: datetime | None) -> str | None:
    return None if d is None else d.isoformat()


def _dt_parse(s: str | None) -> datetime | None:
    return None if s is None else datetime.fromisoformat(s)


def state_to_json(state: CertState) -> dict[str, Any]:
    """A JSON-ready dict (Decimals as canonical decimal strings) that `state_from_json` reads back exactly."""
    return {
        "status": state.status, "reason": state.reason, "property_id": state.property_id,
        "stale": state.stale, "stale_ok_streak": state.stale_ok_streak,
        "last_evidence_at": _dt_text(state.last_evidence_at), "observations": state.observations,
        "applied_through": state.applied_through,
        "properties": {pid: {
            "failures": ps.failures, "trials": ps.trials, "observations": ps.observations,
            "last_outcome": None if ps.last_outcome is None else ps.last_outcome.value, "last_ok": ps.last_ok,
            "fail_run": ps.fail_run,
            "fail_run_start_t": None if ps.fail_run_start_t is None else _text(ps.fail_run_start_t),
            "pending": ps.pending, "ok_streak": ps.ok_streak,
            "fail_run_max_t": None if ps.fail_run_max_t is None else _text(ps.fail_run_max_t)}
            for pid, ps in state.properties},
    }


def state_from_json(d: Mapping[str, Any]) -> CertState:
    """Inverse of `state_to_json`."""
    props: list[tuple[str, PropertyState]] = []
    for pid, p in sorted((d.get("properties") or {}).items()):
        props.append((pid, PropertyState(
            failures=int(p["failures"]), trials=int(p["trials"]), observations=int(p["observations"]),
            last_outcome=None if p["last_outcome"] is None else Outcome(p["last_outcome"]),
            last_ok=bool(p["last_ok"]), fail_run=int(p["fail_run"]),
            fail_run_start_t=None if p["fail_run_start_t"] is None else Decimal(p["fail_run_start_t"]),
            pending=bool(p["pending"]), ok_streak=int(p["ok_streak"]),
            fail_run_max_t=None if p.get("fail_run_max_t") is None else Decimal(p["fail_run_max_t"]))))
    return CertState(status=d["status"], reason=d.get("reason"), property_id=d.get("property_id"),
                     properties=tuple(props), stale=bool(d.get("stale", False)),
                     stale_ok_streak=int(d.get("stale_ok_streak", 0)),
                     last_evidence_at=_dt_parse(d.get("last_evidence_at")),
                     observations=int(d.get("observations", 0)),
                     applied_through=int(d.get("applied_through", 0)))


def observation_counts_ok(failures: Any, trials: Any) -> tuple[int, int]:
    """Validate a tuple's counters (increments since the previous tuple): ints, 0 <= failures <= trials."""
    for name, v in (("failures", failures), ("trials", trials)):
        if isinstance(v, bool) or not isinstance(v, (int, Decimal)) or int(v) != v:
            raise InvalidInput(f"counters.{name} must be an integer", field=f"counters.{name}")
    f, n = int(failures), int(trials)
    if f < 0 or n < 0 or f > n:
        raise InvalidInput("counters must satisfy 0 <= failures <= trials", field="counters")
    if n >= 2**53:
        raise InvalidInput("counters.trials must be below 2^53", field="counters.trials")
    return f, n


__all__: Sequence[str] = (
    "VALID", "DEGRADED", "REVOKED", "EXPIRED", "Outcome", "PolicyError", "TimingRule", "ProbabilisticRule",
    "CertificatePolicy", "Observation", "PropertyState", "CertState", "Transition", "wilson_z2", "wilson_z",
    "default_min_trials", "wilson_interval", "resolve_policy", "timing_rule", "probabilistic_rule",
    "timing_outcome", "probabilistic_outcome", "point_estimate_within", "initial_state", "observe", "fold",
    "check_stale", "stale_deadline", "revoke", "effective_status", "state_to_json", "state_from_json",
    "observation_counts_ok",
)
