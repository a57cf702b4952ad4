"""The bridge's streaming STL monitor against RTAMT's online monitor (SPEC §10: >= 100x at a 1 000-sample window).

Same process, same formulas, same samples: RTAMT 0.4's discrete-time online interpreter on its pastified
formula (O(window) per sample) next to `veriros_bridge.monitor.StreamingMonitor` (monotonic deques, O(1)
amortized). Every output of both is compared (they must be identical floats) and, once per formula, against
RTAMT's offline evaluation delayed by the horizon. Reported: samples/s of each and the ratio.

Usage: python -m bench bench_stl   (or python bench/bench_stl.py [--quick])
"""

from __future__ import annotations

import json
import random
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

from veriros_bridge.monitor import RTAMT, STREAMING, compile_monitor, rtamt_offline

QUICK = "--quick" in sys.argv
S = 1_000_000_000


def throughput(formula: str, engine: str, xs: list[float], ys: list[float]) -> tuple[float, list[float]]:
    m = compile_monitor(formula, ("x", "y"), 1, engine=engine)
    update = m.update
    out: list[float] = []
    append = out.append
    t0 = time.perf_counter()
    for k in range(len(xs)):
        append(update(k * S, (xs[k], ys[k])))
    return len(xs) / (time.perf_counter() - t0), out


def main() -> None:
    rng = random.Random(2024)
    windows = [10, 100, 1000]
    rows = []
    for w in windows:
        for template in ("always[0:{w}](x <= 2)", "eventually[0:{w}](x >= 2.9)", "historically[0:{w}](x > -2.9)",
                         "always[0:{w}]((x <= 2.5) and not(y > 2.9))"):
            formula = template.format(w=w)
            n_rtamt = max(2 * w, 3000 if QUICK else 6000)
            n_fast = 200_000 if not QUICK else 50_000
            xs = [rng.uniform(-3, 3) for _ in range(n_fast)]
            ys = [rng.uniform(-3, 3) for _ in range(n_fast)]
            slow_rate, slow = throughput(formula, RTAMT, xs[:n_rtamt], ys[:n_rtamt])
            fast_rate, fast = throughput(formula, STREAMING, xs, ys)
            identical = fast[:n_rtamt] == slow
            m = compile_monitor(formula, ("x", "y"), 1)
            h = m.delay
            n_off = min(n_rtamt, 4000)
            ref = rtamt_offline(formula, ("x", "y"), 1, [k * S for k in range(n_off)],
                                {"x": xs[:n_off], "y": ys[:n_off]})
            matches_offline = fast[h:n_off] == ref[:n_off - h]
            rows.append({"formula": formula, "window": w + 1, "rtamt_samples_per_s": round(slow_rate),
                         "streaming_samples_per_s": round(fast_rate), "ratio": round(fast_rate / slow_rate, 1),
                         "identical_to_rtamt_online": identical, "identical_to_rtamt_offline": matches_offline,
                         "compared_samples": n_rtamt})
    width = max(len(r["formula"]) for r in rows)
    print(f"{'formula':<{width}}  {'RTAMT/s':>9}  {'streaming/s':>11}  {'ratio':>7}  same")
    for r in rows:
        same = "yes" if r["identical_to_rtamt_online"] and r["identical_to_rtamt_offline"] else "NO"
        print(f"{r['formula']:<{width}}  {r['rtamt_samples_per_s']:>9}  {r['streaming_samples_per_s']:>11}  "
              f"{r['ratio']:>6}x  {same}")
    at_1000 = [r for r in rows if r["window"] == 1001]
    verdict = all(r["ratio"] >= 100 and r["identical_to_rtamt_online"] for r in at_1000)
    print(f"target (1 000-sample window, >= 100x, same values): {'met' if verdict else 'NOT met'}; "
          f"least ratio {min(r['ratio'] for r in at_1000)}x")
    print(json.dumps({"bench": "stl", "rows": rows, "target_met": verdict}))


if __name__ == "__main__":
    main()
