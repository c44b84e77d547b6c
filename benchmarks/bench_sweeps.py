"""Throughput of the verification sweeps (states/s), as ratios against baselines in the same process.

The machine is shared and noisy, so every speed is also given relative to a baseline measured
here, in this process:

* the compiled float64 classification of thm-II.2 (``classify_residual_fast``) against the plain
  extended-precision numpy classification (``classify_residual``) it refines;
* the compiled feasibility classification against the reference ``is_feasible`` on the same states;
* OSQP's block QP (one sparse problem for all states) per state;
* the whole default sweep (``sweep_claims``: thm-II.2 + prop-II.4 on the same states) and its
  peak resident memory.

Usage::

    .venv/bin/python benchmarks/bench_sweeps.py [--states 10000000] [--repeat 3]
"""

from __future__ import annotations

import argparse
import resource
import time
from collections.abc import Callable

import numpy as np

from cbfverify import FilterParams, is_feasible, safety_filter, sampling
from cbfverify.checks import sweeps
from cbfverify.verify import CheckContext

PRM = FilterParams()


def best(fn: Callable[[], object], repeat: int) -> float:
    ts = []
    for _ in range(repeat):
        t = time.perf_counter()
        fn()
        ts.append(time.perf_counter() - t)
    return min(ts)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--states", type=int, default=10_000_000, help="states of the full sweep (default 10^7)")
    ap.add_argument("--repeat", type=int, default=3)
    args = ap.parse_args()
    rng = np.random.default_rng(0)
    # a mixture of the ordinary strata (the extreme ones are capped in a sweep anyway)
    parts = [sampling.sample(s, 40_000, rng, PRM) for s in sampling.STRATA if s not in sweeps.EXTREME]
    p = np.vstack([b.p for b in parts])
    v = np.vstack([b.v for b in parts])
    u = np.vstack([b.u_nom for b in parts])
    n = len(p)
    out = safety_filter(p, v, u, PRM)
    sweeps.classify_residual_fast(p[:10], v[:10], u[:10], out[:10], PRM)  # compile / load the cache
    sweeps.classify_feasibility(p[:10], v[:10], PRM)
    rows = []
    t_ext = best(lambda: sweeps.classify_residual(p, v, u, out, PRM), args.repeat)
    t_fast = best(lambda: sweeps.classify_residual_fast(p, v, u, out, PRM), args.repeat)
    rows.append(("thm-II.2 classify, extended numpy (baseline)", n / t_ext, 1.0))
    rows.append(("thm-II.2 classify, compiled float64 + refinement", n / t_fast, t_ext / t_fast))
    t_ref = best(lambda: is_feasible(p, v, PRM), args.repeat)
    t_cls = best(lambda: sweeps.classify_feasibility(p, v, PRM), args.repeat)
    rows.append(("(18) reference is_feasible (baseline)", n / t_ref, 1.0))
    rows.append(("(18) independent classify_feasibility", n / t_cls, t_ref / t_cls))
    t_filt = best(lambda: safety_filter(p, v, u, PRM), args.repeat)
    rows.append(("safety_filter itself (for scale)", n / t_filt, t_ref / t_filt))
    m = 50_000
    t_osqp = best(lambda: sweeps.solver_feasibility(p[:m], v[:m], PRM), 1)
    rows.append(("OSQP certified min-norm decision (50k block QP)", m / t_osqp, t_ref * m / n / t_osqp))
    print(f"{'stage':52s} {'states/s':>14s} {'x baseline':>11s}")
    for name, rate, ratio in rows:
        print(f"{name:52s} {rate:14,.0f} {ratio:11.2f}")
    ctx = CheckContext(seed=0, states=args.states)
    t = time.perf_counter()
    claims = sweeps.sweep_claims(ctx)
    dt = time.perf_counter() - t
    rss = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024
    for c in claims:
        print(f"{c.id}: {c.verdict}, {c.states_checked:,} states")
    print(f"sweep_claims (thm-II.2 + prop-II.4 on {args.states:,} states): {dt:.1f} s, "
          f"{2 * args.states / dt:,.0f} state-checks/s, peak RSS {rss:.0f} MB")


if __name__ == "__main__":
    main()
