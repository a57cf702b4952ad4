"""The certificate payload written from pre-formatted text (app/certificates/texts.py) is byte for byte the
payload of the dict forms it replaced: the schedulability dict encoded by app/jsonio.py, and the job-set and
derived-PTA hashes of app/certs/canonical.py. Checked on random job sets (every scale from integers to 8
decimal places) and on edge ones (odd ids, zero WCETs, exponent and trailing-zero input, values near 10^12).
"""

from __future__ import annotations

import random
from datetime import datetime, timezone
from decimal import Decimal
from typing import Any

import pytest
from simplejson import RawJSON

from app import jsonio
from app.certificates import payload, texts
from app.certificates.schemas import AdmissionRequest
from app.certificates.service import evaluate
from app.certs import canonical
from app.gate import pdc
from app.gate.model import JobSet
from app.gate.service import Admitted, GateOptions
from app.numbers import scaled_text

NOW = datetime(2026, 12, 16, 12, 0, tzinfo=timezone.utc)


def reference_schedulability(js: JobSet, a: pdc.Analysis) -> dict[str, Any]:
    """The schedulability property as a dict (SPEC §5), numbers in canonical text: the form before texts.py."""
    ids, p = js.ids, js.places

    def num(v: int) -> RawJSON:
        return RawJSON(scaled_text(v, p))

    return {
        "feasible": True,
        "min_slack": num(a.min_slack),
        "jobs": [{"id": ids[i], "release": num(js.r[i]), "wcet": num(js.c[i]), "deadline": num(js.d[i]),
                  "finish": num(a.finish[i]), "slack": num(a.slack[i]), "wcet_margin": num(a.wcet_margin[i])}
                 for i in range(len(ids))],
        "schedule": [{"job": ids[x.job], "start": num(x.start), "end": num(x.end)} for x in a.schedule],
    }


def payload_bytes(body: dict[str, Any]) -> tuple[bytes, bytes]:
    """(the payload as built now, the payload of the reference dict forms) for one admission request."""
    req = AdmissionRequest.model_validate(jsonio.loads(jsonio.dumps(body)))
    decision, policy, props = evaluate(req, max_jobs=10**6, opts=GateOptions())
    assert isinstance(decision, Admitted)
    props = payload.with_min_slack(props, decision.jobset, decision.analysis)
    built = payload.build_payload(req, decision, cert_id="cert_x", ca_name="ca", now=NOW, policy=policy,
                                  properties=props)
    js = decision.jobset
    ref = dict(built)
    ref["properties"] = {**built["properties"], "schedulability": reference_schedulability(js, decision.analysis)}
    ref["bindings"] = {**built["bindings"], "jobset_sha256": canonical.jobset_sha256(js.jobs)}
    if req.pta is None:
        ref["pta"] = {"hash": canonical.pta_hash(canonical.derive_pta(js.jobs, props))}
    return jsonio.dumps_bytes(built), jsonio.dumps_bytes(ref)


def random_jobs(rng: random.Random, n: int, places: int) -> list[dict[str, Any]]:
    """A feasible set laid out on a timeline (each job's window holds its own slot), `places` decimals."""
    q = Decimal(1).scaleb(-places)
    jobs = []
    t = Decimal(0)
    for i in range(n):
        c = Decimal(rng.randint(0, 4000)) * q if rng.random() > 0.1 else Decimal(0)
        r = max(Decimal(0), t - Decimal(rng.randint(0, 3000)) * q)
        d = t + c + Decimal(rng.randint(0, 3000)) * q
        jobs.append({"id": f"j{i}-{rng.randint(0, 10**6)}", "release": r, "wcet": c, "deadline": d})
        t += c + Decimal(rng.randint(0, 2)) * q
    return jobs


@pytest.mark.parametrize("places", [0, 1, 2, 3, 4, 5, 8])
@pytest.mark.parametrize("seed", [1, 2, 3])
def test_random_sets_same_payload_bytes(places: int, seed: int) -> None:
    rng = random.Random(seed * 100 + places)
    new, ref = payload_bytes({"robot_id": "amr-1", "jobs": random_jobs(rng, rng.randint(1, 60), places)})
    assert new == ref


ODD_IDS = ['a"b', "back\\slash", "tab\there", "nl\nx", "\x00\x01\x1f", "\x7f", "é ü", "\u2028\u2029",
           "\U0001F600 emoji", "</script>", "a" * 128]


def test_edge_ids_and_numbers_same_payload_bytes() -> None:
    jobs = [{"id": job_id, "release": Decimal(2 * k), "wcet": Decimal("1.000"), "deadline": Decimal(2 * k + 1)}
            for k, job_id in enumerate(ODD_IDS)]
    base = 2 * len(ODD_IDS)
    jobs += [
        {"id": "zero-wcet", "release": Decimal(base), "wcet": Decimal(0), "deadline": Decimal(base)},
        {"id": "exp", "release": Decimal("1E+2"), "wcet": Decimal("0.5E1"), "deadline": Decimal("1.2E+2")},
        {"id": "neg-zero", "release": Decimal("-0"), "wcet": Decimal("-0.0"), "deadline": Decimal("0.00")},
        {"id": "tiny", "release": Decimal("130"), "wcet": Decimal("0.0000001"), "deadline": Decimal("130.00000010")},
        {"id": "big", "release": Decimal("999999999990"), "wcet": Decimal("9.123456789"),
         "deadline": Decimal("999999999999.999999")},
        {"id": "int", "release": 200, "wcet": 3, "deadline": 250},
    ]
    props = {"timing": [{"id": "all"}, {"id": "some", "jobs": ["exp", 'a"b']}],
             "probabilistic": [{"id": "p\u00e9", "bound": Decimal("0.05")}]}
    new, ref = payload_bytes({"robot_id": "amr-1", "jobs": jobs, "properties": props})
    assert new == ref


@pytest.mark.parametrize("jobs", [
    [{"id": "only", "release": 0, "wcet": 0, "deadline": 0}],                      # no schedule piece at all
    [{"id": "one", "release": Decimal("0.5"), "wcet": Decimal("0.25"), "deadline": 1}],
    [{"id": "x", "release": 0, "wcet": 1, "deadline": 5}, {"id": "y", "release": 0, "wcet": 0, "deadline": 0}],
])
def test_tiny_sets_same_payload_bytes(jobs: list[dict[str, Any]]) -> None:
    new, ref = payload_bytes({"robot_id": "amr-1", "jobs": jobs})
    assert new == ref


def test_supplied_pta_hash_unchanged() -> None:
    body = {"robot_id": "amr-1", "jobs": [{"id": "a", "release": 0, "wcet": 1, "deadline": 2}],
            "pta": {"format": "mine", "n": Decimal("2.5"), "s": "é"}}
    new, ref = payload_bytes(body)
    assert new == ref
    assert jsonio.loads(new)["pta"]["hash"] == canonical.pta_hash(jsonio.loads(jsonio.dumps(body["pta"])))


def test_scaled_texts_match_scaled_text() -> None:
    rng = random.Random(7)
    values = [0, 1, -1, 9, 10, 99, 100, 10**12, -10**12 + 1] + [rng.randint(-10**9, 10**9) for _ in range(3000)]
    for places in range(0, 10):
        assert texts.scaled_texts(values, places) == [scaled_text(v, places) for v in values]
