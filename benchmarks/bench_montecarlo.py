"""Speed of the Monte Carlo experiment (issue 6): 10,000 trials x 2,000 steps, both rows.

Targets on a 2-core machine: <= 5 s for both controllers with the sampled collision check,
<= 20 s with the exact between-sample check of every step (``collision="intersample"``).

Run::

    .venv/bin/python benchmarks/bench_montecarlo.py [--trials 10000] [--repeat 3]

The machine is shared, so besides wall times the script reports ratios against a baseline
measured in the same process: the generic path (one numpy batch call of the filter per step,
vectorized across trials), timed on 200 steps and scaled to the horizon. ``kernel_sample_s`` times
``run_rows`` on one drawn trial set; ``chunked_sample_s`` the path ``cbfverify montecarlo`` runs
(``run_plan_rows``: the trial plan's chunks, each drawn from its own seed and reduced to a summary,
in process), and ``chunked_over_kernel`` the ratio of the two.
"""

from __future__ import annotations

import argparse
import json
import time

import numpy as np

from cbfverify import montecarlo as mc
from cbfverify import safety_filter

_CPU: dict[int, float] = {}


def _best(fn, repeat: int) -> float:  # type: ignore[no-untyped-def]
    """Best wall time of ``repeat`` runs; the CPU time of that run is kept in ``_CPU`` (contention shows
    as wall >> CPU on the shared machine)."""
    best = float("inf")
    for _ in range(repeat):
        t0, c0 = time.perf_counter(), time.process_time()
        fn()
        wall = time.perf_counter() - t0
        if wall < best:
            best, _CPU[id(fn)] = wall, time.process_time() - c0
    return best


def main() -> None:
    """Time the kernel (sampled and between-sample checks) and the generic baseline."""
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--trials", type=int, default=mc.DEFAULT_TRIALS)
    ap.add_argument("--repeat", type=int, default=3)
    ap.add_argument("--seed", type=int, default=0)
    args = ap.parse_args()
    base = mc.Protocol()
    trials = mc.draw_trials(args.trials, args.seed, base)
    mc.run_rows(trials.subset(np.arange(4)), base)  # compile / load the numba cache outside the timing
    out: dict[str, object] = {"trials": args.trials, "steps": base.n_steps}
    f_sample = lambda: mc.run_rows(trials, base)  # noqa: E731
    out["kernel_sample_s"] = _best(f_sample, args.repeat)
    out["kernel_sample_cpu_s"] = _CPU[id(f_sample)]
    # The path `cbfverify montecarlo` runs: the plan's chunks (each drawn from its own seed, then
    # reduced to a summary), in process. Its own trials (TrialPlan's draw), as many; the ratio to
    # the unchunked kernel above is the cost of the chunking, drawing and reduction.
    plan = mc.TrialPlan(args.trials, args.seed)
    f_plan = lambda: mc.run_plan_rows(plan, base)  # noqa: E731
    out["chunked_sample_s"] = _best(f_plan, args.repeat)
    out["chunked_sample_cpu_s"] = _CPU[id(f_plan)]
    out["chunked_over_kernel"] = out["chunked_sample_s"] / out["kernel_sample_s"]
    try:
        mc._min_h()
        between = base.replace(collision="intersample")
        mc.run_rows(trials.subset(np.arange(4)), between)
        f_between = lambda: mc.run_rows(trials, between)  # noqa: E731
        out["kernel_intersample_s"] = _best(f_between, args.repeat)
        out["kernel_intersample_cpu_s"] = _CPU[id(f_between)]
        # Without the kernel's rigorous prefilter: min_h on every arc. Timed on the real arcs of the
        # filter row's first 100 steps (64 MB of records) and scaled to 2 rows x 2,000 steps.
        prm = base.params
        st = np.hstack([trials.p0, trials.v0])
        acc = np.zeros((len(trials), 8))
        acc[:, 0], acc[:, 1] = np.inf, -1.0
        rec = np.empty((len(trials), 100, 8))
        mc._advance(st, trials.goal, 0, 100, 1, 0, False, base.dt, base.kp, base.kd, prm.lam, prm.u_max,
                    *prm.obstacle_center, prm.obstacle_radius, prm.eps, acc, rec, True, np.empty((0, 8)), False)
        arcs = rec.reshape(-1, 8)
        f_all = lambda: mc._min_h()(arcs[:, 0:2], arcs[:, 2:4], arcs[:, 4:6], base.dt, prm)  # noqa: E731
        naive = _best(f_all, 1) * (2 * base.n_steps / 100)
        out["min_h_every_arc_s"] = naive + float(out["kernel_sample_s"])  # type: ignore[arg-type]
    except Exception as err:  # helper B's module missing
        out["kernel_intersample_s"] = f"unavailable: {err}"
    short = base.replace(horizon=2.0)
    rows = [mc.Row("nominal", lambda p, v, u, prm: mc.saturated_pd(p, v, u, prm)),
            mc.Row("filter", lambda p, v, u, prm: safety_filter(p, v, u, prm))]
    gen = _best(lambda: mc.run_rows(trials, short, rows), 1) * (base.n_steps / short.n_steps)
    out["generic_baseline_s"] = gen
    out["speedup_kernel_vs_generic"] = gen / float(out["kernel_sample_s"])  # type: ignore[arg-type]
    if isinstance(out["kernel_intersample_s"], float):
        out["intersample_over_sample"] = out["kernel_intersample_s"] / out["kernel_sample_s"]  # type: ignore[operator]
    out["targets"] = {"sample_s": 5.0, "intersample_s": 20.0}
    print(json.dumps(out, indent=2))


if __name__ == "__main__":
    main()
