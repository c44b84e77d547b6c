"""Speed of the reference filter (issue: foundation): batch ns/state and scalar-path latency.

Goals: batch ``safety_filter`` on 10^6 states <= 20 ns/state on one core; the scalar
fast path <= 1 us median per call. Figures are reported next to a plain numpy
array-of-structs implementation measured in the same process (the machine is shared
and noisy, so the ratio is the robust figure).

Run: ``.venv/bin/python benchmarks/bench_filter.py [--states N] [--repeat R] [--json PATH]``
"""

from __future__ import annotations

import argparse
import json
import platform
import statistics
import time

import numpy as np

import cbfverify as cv
from cbfverify.sampling import sample


def numpy_baseline(p: np.ndarray, v: np.ndarray, u: np.ndarray, prm: cv.FilterParams) -> np.ndarray:
    """The filter written the plain numpy way (array of structs), for the ratio."""
    n = np.linalg.norm(u, axis=1, keepdims=True)
    s = np.where(n > prm.u_max, prm.u_max / np.maximum(n, 1e-300), 1.0)
    ut = u * s
    d = p - np.asarray(prm.obstacle_center)
    a = 2 * d
    b = -(2 * (v * v).sum(1) + 4 * prm.lam * (d * v).sum(1) + prm.lam**2 * ((d * d).sum(1) - prm.obstacle_radius**2))
    a2 = (a * a).sum(1)
    mu = np.where(a2 >= prm.eps, np.maximum(0.0, (b - (a * ut).sum(1)) / np.where(a2 > 0, a2, 1.0)), 0.0)
    return ut + mu[:, None] * a


def best_of(fn, repeat: int) -> float:  # type: ignore[no-untyped-def]
    times = []
    for _ in range(repeat):
        t0 = time.perf_counter()
        fn()
        times.append(time.perf_counter() - t0)
    return min(times)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--states", type=int, default=1_000_000)
    ap.add_argument("--repeat", type=int, default=15)
    ap.add_argument("--calls", type=int, default=200_000)
    ap.add_argument("--json", metavar="PATH")
    args = ap.parse_args()
    prm = cv.FilterParams()
    b = sample("box", args.states, np.random.default_rng(0), prm)
    p, v, u = b.p, b.v, b.u_nom
    cv.safety_filter(p[:10], v[:10], u[:10], prm)  # compile (or load the cache) outside the timing
    t_ref = best_of(lambda: cv.safety_filter(p, v, u, prm), args.repeat)
    t_np = best_of(lambda: numpy_baseline(p, v, u, prm), max(3, args.repeat // 3))
    np.testing.assert_allclose(cv.safety_filter(p, v, u, prm), numpy_baseline(p, v, u, prm), rtol=1e-12, atol=1e-12)

    f = cv.scalar_filter(prm)
    xs = np.hstack([p, v, u])[: args.calls].tolist()
    per_call = []
    for _ in range(5):
        t0 = time.perf_counter_ns()
        for row in xs:
            f(*row)
        per_call.append((time.perf_counter_ns() - t0) / len(xs))
    # Python's own loop-and-unpack overhead, measured the same way, for reference.
    empty = []
    for _ in range(5):
        t0 = time.perf_counter_ns()
        for row in xs:
            (lambda *a: a)(*row)
        empty.append((time.perf_counter_ns() - t0) / len(xs))
    single = []
    row = xs[0]
    for _ in range(20_000):
        t0 = time.perf_counter_ns()
        f(*row)
        single.append(time.perf_counter_ns() - t0)
    result = {
        "states": args.states,
        "batch_ns_per_state": t_ref / args.states * 1e9,
        "numpy_baseline_ns_per_state": t_np / args.states * 1e9,
        "speedup_vs_numpy": t_np / t_ref,
        "scalar_mean_ns_per_call_in_loop": statistics.median(per_call),
        "python_loop_overhead_ns": statistics.median(empty),
        "scalar_median_ns_single_call": statistics.median(single),
        "scalar_p99_ns_single_call": float(np.percentile(single, 99)),
        "goals": {"batch_ns_per_state": 20.0, "scalar_median_ns": 1000.0},
        "machine": {"python": platform.python_version(), "processor": platform.processor() or platform.machine()},
    }
    for k, val in result.items():
        print(f"{k:36s} {val:.1f}" if isinstance(val, float) else f"{k:36s} {val}")
    if args.json:
        with open(args.json, "w") as fh:
            json.dump(result, fh, indent=2)


if __name__ == "__main__":
    main()
