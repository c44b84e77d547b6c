"""Throughput of the thm-II.2 sweep on Dask (LocalCluster, 1 and 2 workers) next to the in-process run.

All figures come from one process, one after the other, on the same states (the same seed and chunk
plan, so every backend computes exactly the same chunks):

* ``legacy loop``: the sweep as it ran before the chunk engine (one generator, ``_ThmSweep.update``
  on every batch in a plain loop): the baseline for "the in-process run is not slower than today's";
* ``in-process``: ``thm_ii2_claim`` through :func:`cbfverify.chunks.run_chunks` in this process;
* ``dask-local N``: the same on a ``LocalCluster`` of N single-threaded worker processes (started,
  then warmed up with a small sweep so that numba's compilation in each worker is not timed);
* the overhead per chunk: a chunk that does nothing, in process and on the cluster.

The hypothesis search (single-threaded, in the client) is switched off: it does not scale with
workers and would blur the sweep's throughput. Usage::

    .venv/bin/python benchmarks/bench_dask.py [--states 4000000] [--repeat 2]
"""

from __future__ import annotations

import argparse
import os
import time
from collections.abc import Callable

from cbfverify import chunks
from cbfverify.checks import sweeps
from cbfverify.sampling import STRATA
from cbfverify.verify import CheckContext


def best(fn: Callable[[], object], repeat: int) -> float:
    ts = []
    for _ in range(repeat):
        t = time.perf_counter()
        fn()
        ts.append(time.perf_counter() - t)
    return min(ts)


def legacy(ctx: CheckContext, n: int) -> None:
    # the pre-chunk-engine loop (sweeps._sweep before this change): one generator for the whole sweep
    acc = sweeps._ThmSweep(ctx.params, sweeps.safety_filter)
    for batch in sweeps._chunks(sweeps.allocate(n), ctx.rng("thm-II.2"), ctx.params):
        acc.update(batch)


def nothing(c: chunks.Chunk) -> dict:
    return {"i": c.index}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--states", type=int, default=4_000_000, help="states of the thm-II.2 sweep (default 4e6)")
    ap.add_argument("--repeat", type=int, default=2)
    ap.add_argument("--workers", type=int, nargs="+", default=[1, 2])
    args = ap.parse_args()
    n = args.states
    ctx = CheckContext(seed=0, states=n, quick=True)
    plan = chunks.plan_groups("thm-II.2", sweeps.allocate(n), sweeps.CHUNK, 0)
    print(f"thm-II.2 sweep of {n:,} states in {len(plan)} chunks of <= {sweeps.CHUNK:,} states "
          f"({len(STRATA)} strata); cores: {os.cpu_count()}; load average {os.getloadavg()[0]:.2f}")

    def sweep(c: CheckContext) -> None:
        sweeps.thm_ii2_claim(c, search_examples=0)

    sweep(CheckContext(seed=1, states=20_000, quick=True))  # compile in this process
    rows: list[tuple[str, float]] = []
    t_legacy = best(lambda: legacy(ctx, n), args.repeat)
    rows.append(("legacy loop (before the chunk engine)", t_legacy))
    t_in = best(lambda: sweep(ctx), args.repeat)
    rows.append(("in-process (chunk engine)", t_in))
    noop = chunks.plan("noop", 200, 1, 0)
    t_noop_in = best(lambda: chunks.run_chunks(nothing, noop), args.repeat) / len(noop)
    over: list[tuple[str, float]] = [("in-process", t_noop_in)]
    by_workers: dict[int, float] = {}
    for w in args.workers:
        with chunks.make_executor("dask-local", w) as ex:
            sweep(CheckContext(seed=1, states=20_000 * w, quick=True, executor=ex))  # compile in every worker
            t = best(lambda ex=ex: sweep(CheckContext(seed=0, states=n, quick=True, executor=ex)), args.repeat)
            by_workers[w] = t
            rows.append((f"dask-local, {w} worker{'s' if w > 1 else ''}", t))
            over.append((f"dask-local {w}", best(lambda ex=ex: chunks.run_chunks(nothing, noop, executor=ex),
                                                 args.repeat) / len(noop)))
    print(f"\n{'backend':40s} {'seconds':>8s} {'states/s':>12s} {'vs in-process':>14s}")
    for name, t in rows:
        print(f"{name:40s} {t:8.2f} {n / t:12.3g} {t_in / t:13.2f}x")
    print(f"\nin-process (chunk engine) / legacy loop time: {t_in / t_legacy:.3f}")
    if 1 in by_workers and 2 in by_workers:
        print(f"2 workers / 1 worker throughput: {by_workers[1] / by_workers[2]:.2f}x (goal >= 1.7x on 2 free cores)")
    print("\noverhead per chunk (a chunk that does nothing, 200 chunks):")
    for name, t in over:
        print(f"  {name:20s} {t * 1e3:8.3f} ms")


if __name__ == "__main__":
    main()
