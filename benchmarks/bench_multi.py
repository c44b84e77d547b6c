"""Per-state cost of :func:`cbfverify.multi.multi_filter` for K = 1, 2, 4, 8, against two baselines.

* ``safety_filter``: the single-obstacle reference (numba kernel) on the same 10^5 states,
  in the same process: the ratio ``multi_filter(K) / safety_filter`` is what one pays for
  the exact K-obstacle active-set solution (vectorised numpy, O(K^2) candidates per state).
* ``osqp-warm``: OSQP set up once per K and warm-started (update q, l, A; eps 1e-10,
  polishing) on a few hundred states, one solve per state: the per-state cost of the
  QP-solver route the paper's line 164 mentions. Reported as ``osqp / multi_filter``.

Times are the best of ``--repeat`` runs (the least noisy estimate on a shared machine).
States come from :func:`cbfverify.checks.multi.random_scene` (near the obstacles, so that
constraints bind). Usage::

    .venv/bin/python benchmarks/bench_multi.py [--n 100000] [--osqp-states 300] [--repeat 5] [--json out.json]
"""

from __future__ import annotations

import argparse
import json
import time
from pathlib import Path
from typing import Any

import numpy as np
import scipy.sparse as sp

from cbfverify import bench, safety_filter, saturate
from cbfverify.checks.multi import random_scene
from cbfverify.multi import Obstacle, multi_constraints, multi_filter
from cbfverify.params import FilterParams


def best_ns(fn: Any, n: int, repeat: int) -> float:
    """Best of ``repeat`` timed calls of ``fn``, per state, in ns (after one warm-up call)."""
    fn()
    best = float("inf")
    for _ in range(repeat):
        t0 = time.perf_counter_ns()
        fn()
        best = min(best, time.perf_counter_ns() - t0)
    return best / n


def osqp_ns(p: np.ndarray, v: np.ndarray, u: np.ndarray, obstacles: list[Obstacle], prm: FilterParams,
            repeat: int) -> float:
    """Warm-started OSQP, one solve per state, ns per state (best of ``repeat`` sweeps)."""
    import osqp

    A, b = multi_constraints(p, v, obstacles, prm)
    ut = saturate(u, prm.u_max)
    k = len(obstacles)
    solver = osqp.OSQP()
    with bench.quiet_c_stdout():
        solver.setup(sp.eye(2, format="csc"), -ut[0], sp.csc_matrix(np.ones((k, 2))), b[0], np.full(k, np.inf),
                     verbose=False, eps_abs=1e-10, eps_rel=1e-10, polishing=True, warm_starting=True)
        best = float("inf")
        for _ in range(repeat):
            t0 = time.perf_counter_ns()
            for i in range(len(p)):
                # CSC data of the dense K x 2 matrix: column 0 then column 1.
                solver.update(q=-ut[i], l=b[i], Ax=np.concatenate([A[i, :, 0], A[i, :, 1]]))
                solver.solve(raise_error=False)
            best = min(best, time.perf_counter_ns() - t0)
    return best / len(p)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--n", type=int, default=100_000)
    ap.add_argument("--osqp-states", type=int, default=300)
    ap.add_argument("--repeat", type=int, default=5)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--json", type=Path)
    args = ap.parse_args()
    prm = FilterParams()
    rows: list[dict[str, Any]] = []
    for k in (1, 2, 4, 8):
        rng = np.random.default_rng([args.seed, k])
        obstacles, p, v, u = random_scene(rng, k, args.n, prm)
        one = FilterParams(obstacle_center=obstacles[0].center, obstacle_radius=obstacles[0].radius)
        ref = best_ns(lambda: safety_filter(p, v, u, one), args.n, args.repeat)  # noqa: B023
        half = best_ns(lambda: multi_filter(p, v, u, obstacles, prm), args.n, args.repeat)  # noqa: B023
        disk = best_ns(lambda: multi_filter(p, v, u, obstacles, prm, norm_bound=True), args.n,  # noqa: B023
                       args.repeat)
        m = args.osqp_states
        qp = osqp_ns(p[:m], v[:m], u[:m], obstacles, prm, max(1, args.repeat // 2))
        row = {"K": k, "multi_ns": half, "multi_disk_ns": disk, "safety_filter_ns": ref,
               "multi_over_safety_filter": half / ref, "multi_disk_over_safety_filter": disk / ref,
               "osqp_warm_ns": qp, "osqp_over_multi": qp / half}
        rows.append(row)
        print(f"K={k}: multi_filter {half:8.1f} ns/state ({half / ref:6.1f}x safety_filter {ref:.1f} ns), "
              f"with disk {disk:8.1f} ns ({disk / ref:6.1f}x); OSQP warm {qp / 1e3:8.1f} us/state "
              f"= {qp / half:7.0f}x multi_filter")
    out = {"rows": rows, "n": args.n, "osqp_states": args.osqp_states, "repeat": args.repeat,
           "machine": bench.machine_info()}
    if args.json:
        args.json.write_text(json.dumps(out, indent=2, default=str))


if __name__ == "__main__":
    main()
