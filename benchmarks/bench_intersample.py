"""Throughput of min_h and enclose_min_h, one core, with numpy baselines measured in the same process.

Run:  .venv/bin/python benchmarks/bench_intersample.py [--states N] [--dt DT] [--repeat R]

Goals (issue 4): min_h >= 5e6 states/s and enclose_min_h >= 1e6 states/s on one core.
The machine is shared, so the ratios against the numpy baselines (timed in the same
process, interleaved) are the numbers to compare across runs; absolute rates move
with the load. numba runs single-threaded here (no prange), so "one core" holds.
"""

from __future__ import annotations

import argparse
import json
import time

import numpy as np

from cbfverify.intersample import enclose_min_h, min_h


def _numpy_endpoints(p: np.ndarray, v: np.ndarray, u: np.ndarray, dt: float) -> np.ndarray:
    # The simplest numpy baseline: h at the two samples only (what a sampled check sees).
    q1 = p + v * dt + 0.5 * u * dt * dt
    return np.minimum(np.einsum("ij,ij->i", p, p), np.einsum("ij,ij->i", q1, q1)) - 1.0


def _numpy_grid(p: np.ndarray, v: np.ndarray, u: np.ndarray, dt: float, k: int = 16) -> np.ndarray:
    # A numpy grid of k times: an approximate minimum (no guarantee), vectorised.
    out = np.full(p.shape[0], np.inf)
    for t in np.linspace(0.0, dt, k):
        q = p + v * t + 0.5 * u * t * t
        np.minimum(out, np.einsum("ij,ij->i", q, q) - 1.0, out=out)
    return out


def _best(fn, repeat: int) -> float:  # type: ignore[no-untyped-def]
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
    ap.add_argument("--repeat", type=int, default=5)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--json", default=None)
    args = ap.parse_args()
    rng = np.random.default_rng(args.seed)
    n, dt = args.states, args.dt
    # States of the paper's Monte Carlo scale: positions within 6 of the obstacle,
    # speeds up to 3, inputs up to 2 U_max.
    p = rng.uniform(-6, 6, (n, 2))
    v = rng.uniform(-3, 3, (n, 2))
    u = rng.uniform(-4, 4, (n, 2))
    min_h(p[:10], v[:10], u[:10], dt)  # compile / load the numba cache outside the timing
    enclose_min_h(p[:10], v[:10], u[:10], dt)
    res = {}
    for name, fn in [
        ("numpy_endpoints", lambda: _numpy_endpoints(p, v, u, dt)),
        ("numpy_grid16", lambda: _numpy_grid(p, v, u, dt)),
        ("min_h", lambda: min_h(p, v, u, dt)),
        ("enclose_min_h", lambda: enclose_min_h(p, v, u, dt)),
    ]:
        res[name] = n / _best(fn, args.repeat)
    out = {
        "states": n, "dt": dt,
        "states_per_s": res,
        "min_h_over_numpy_endpoints": res["min_h"] / res["numpy_endpoints"],
        "min_h_over_numpy_grid16": res["min_h"] / res["numpy_grid16"],
        "enclose_over_numpy_grid16": res["enclose_min_h"] / res["numpy_grid16"],
        "goals_met": {"min_h>=5e6": res["min_h"] >= 5e6, "enclose_min_h>=1e6": res["enclose_min_h"] >= 1e6},
    }
    for k, r in res.items():
        print(f"{k:18s} {r / 1e6:8.2f} M states/s")
    print(f"min_h / numpy endpoints      {out['min_h_over_numpy_endpoints']:.2f}x")
    print(f"min_h / numpy 16-point grid  {out['min_h_over_numpy_grid16']:.2f}x")
    print(f"enclose / numpy 16-point grid {out['enclose_over_numpy_grid16']:.2f}x")
    print(f"goals: {out['goals_met']}")
    if args.json:
        with open(args.json, "w") as f:
            json.dump(out, f, indent=2)


if __name__ == "__main__":
    main()
