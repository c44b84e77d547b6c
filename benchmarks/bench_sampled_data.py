"""Throughput of every sampled-data margin and filter, batched, with safety_filter timed in the same process.

Run:  .venv/bin/python benchmarks/bench_sampled_data.py [--states N] [--dt DT] [--repeat R] [--json PATH]

Goals (issue 17, item 6): every margin (``sampled_data_margin``) at >= 1e6 states/s
batched; the exact one-step filter (``sampled_data_filter(method="one-step")``) at
>= 1e5 states/s. The machine is shared, so the ratio against ``safety_filter`` (the
paper's filter, compiled, timed in the same process, interleaved) is the number to
compare across runs; absolute rates move with the load.
"""

from __future__ import annotations

import argparse
import json
import time
from collections.abc import Callable

import numpy as np

from cbfverify import FilterParams, safety_filter
from cbfverify.checks.intersample import _s2_mixture
from cbfverify.checks.sampled_data import comparison_domain
from cbfverify.sampled_data import MARGINS, sampled_data_filter, sampled_data_margin


def _best(fn: Callable[[], object], repeat: int) -> float:
    best = np.inf
    for _ in range(repeat):
        t0 = time.perf_counter()
        fn()
        best = min(best, time.perf_counter() - t0)
    return float(best)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--states", type=int, default=1_000_000)
    ap.add_argument("--dt", type=float, default=0.01)
    ap.add_argument("--repeat", type=int, default=3)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--json", default=None)
    args = ap.parse_args()
    prm = FilterParams()
    n, dt = args.states, args.dt
    # The comparison states of cbfverify verify's sd-* rows: half grazing S2 states, half an annulus.
    p, v, un = _s2_mixture(np.random.default_rng(args.seed), n, prm)
    dom = comparison_domain()
    # Warm-up: numba kernels of safety_filter, caches of numpy.
    safety_filter(p[:1000], v[:1000], un[:1000], prm)
    rows: dict[str, dict[str, float]] = {}
    base = _best(lambda: safety_filter(p, v, un, prm), args.repeat)
    rows["safety_filter (baseline)"] = {"seconds": base, "states_per_s": n / base, "x_baseline": 1.0}
    for m in MARGINS:
        tm = _best(lambda m=m: sampled_data_margin(p, v, prm, dt=dt, method=m, domain=dom), args.repeat)
        tf = _best(lambda m=m: sampled_data_filter(p, v, un, prm, dt=dt, method=m, domain=dom), args.repeat)
        rows[f"margin {m}"] = {"seconds": tm, "states_per_s": n / tm, "x_baseline": tm / base}
        rows[f"filter {m}"] = {"seconds": tf, "states_per_s": n / tf, "x_baseline": tf / base}
    width = max(len(k) for k in rows)
    print(f"{n:,} states, dt = {dt:g}, best of {args.repeat} (one process, one core)")
    print(f"{'':{width}}  {'states/s':>12}  {'x safety_filter time':>21}")
    for k, r in rows.items():
        print(f"{k:{width}}  {r['states_per_s']:12.3g}  {r['x_baseline']:21.2f}")
    margins_ok = all(r["states_per_s"] >= 1e6 for k, r in rows.items() if k.startswith("margin "))
    one = rows["filter one-step"]["states_per_s"]
    print(f"goal: every margin >= 1e6 states/s: {'met' if margins_ok else 'NOT met'}; "
          f"one-step filter >= 1e5 states/s: {'met' if one >= 1e5 else 'NOT met'} ({one:.3g})")
    if args.json:
        with open(args.json, "w") as fh:
            json.dump({"states": n, "dt": dt, "rows": rows}, fh, indent=1)


if __name__ == "__main__":
    main()
