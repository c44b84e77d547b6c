"""Cost of the kernel cache's per-process work: the content key and the canaries at first use.

Issue 20's budget: the canary costs under 50 ms per process. Measured here, in one
process, with every kernel already compiled and loaded (its compile or cache-load
time is paid by the first call with or without a canary, so it is not the
canary's cost):

* ``key``: :func:`cbfverify._cache.content_key` (reading and hashing every kernel source);
* ``layout``: the directory checks of :func:`cbfverify._cache.layout` (its first call, in a
  fresh process, also creates the directories);
* one row per canary: the batch kernels of ``_kernels``, the Table I scalar filter, every
  other entry point of :data:`cbfverify._canary.ENTRY_POINTS` (Monte Carlo, intersample,
  several-obstacle, conformance, sweeps) and, with a C compiler, the C library's
  self-check (``codegen._self_check``) on every loop;
* ``total``: the sum, against the 50 ms goal.

Each is the best of ``--repeat`` runs (the minimum is the least noisy estimate on a
shared machine); the canaries are reset between runs so that each run does the full check.

Usage::

    .venv/bin/python benchmarks/bench_canary.py [--repeat 20] [--json out.json]
"""

from __future__ import annotations

import argparse
import json
import time
from collections.abc import Callable

import cbfverify as cv
from cbfverify import _cache, _canary, codegen

GOAL_MS = 50.0


def best_ms(fn: Callable[[], object], repeat: int) -> float:
    best = float("inf")
    for _ in range(repeat):
        t0 = time.perf_counter()
        fn()
        best = min(best, time.perf_counter() - t0)
    return best * 1e3


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--repeat", type=int, default=20)
    ap.add_argument("--json", metavar="PATH")
    args = ap.parse_args()

    t0 = time.perf_counter()
    # The first canary of each new entry point in this process, timed once after its compiled
    # code alone was loaded (by calling the dispatcher): includes building its interpretation.
    first: dict[str, float] = {}
    for name in _canary.ENTRY_POINTS:
        kernel = _canary.entry_dispatcher(name)
        for call in _canary.ENTRY_POINTS[name][2]():
            kernel(*call)
        t1 = time.perf_counter()
        _canary.entry_problem(name)
        first[name] = (time.perf_counter() - t1) * 1e3
    _canary.run_all()  # compile or load every kernel once (not the canary's cost)
    warm = time.perf_counter() - t0
    rows: dict[str, float] = {
        "key": best_ms(_cache.content_key, args.repeat),
        "layout": best_ms(lambda: _cache._usable_key_dir(_cache.layout().root, _cache.layout().key)
                          if not _cache.layout().private else None, args.repeat),
    }
    for name in _canary.kernel_names():
        def one(name: str = name) -> None:
            _canary._reset_for_tests(name)
            _canary.kernel_first_use(name)
        rows[name] = best_ms(one, args.repeat)
    for name in _canary.ENTRY_POINTS:
        def entry(name: str = name) -> None:
            _canary._reset_for_tests(name)
            _canary.first_use(name, lambda: _canary.entry_problem(name), lambda: None)
        rows[name] = best_ms(entry, args.repeat)
    f = cv.scalar_filter()
    rows["scalar_filter"] = best_ms(lambda: _canary.scalar_problem(f, cv.FilterParams()), args.repeat)
    if codegen.find_compiler() is not None:
        cf = codegen.c_filter()
        dll = codegen._CALLERS[(str(cf.library), cf.variant)][0]
        rows["c_library (every loop)"] = best_ms(lambda: codegen._self_check(dll, cf.library, cf.params),
                                                 args.repeat)
    total = sum(rows.values())
    print(f"{'':28s} {'best':>8s}      first (new entry points)")
    for name, ms in rows.items():
        print(f"{name:28s} {ms:8.3f} ms" + (f"  {first[name]:8.3f} ms" if name in first else ""))
    # A process pays only for the families it uses; a `cbfverify verify` run pays them all.
    print(f"{'total':28s} {total:8.3f} ms   (goal < {GOAL_MS:.0f} ms per process: "
          f"{'met' if total < GOAL_MS else 'NOT met'}); first compile/load of every kernel: {warm:.2f} s")
    first_total = total - sum(rows[k] for k in first) + sum(first.values())
    print(f"{'total, first runs':28s} {first_total:8.3f} ms   (the new entry points at their first run)")
    if args.json:
        with open(args.json, "w") as fh:
            json.dump({"rows_ms": rows, "first_ms": first, "total_first_ms": first_total, "total_ms": total,
                       "goal_ms": GOAL_MS, "repeat": args.repeat, "warm_s": warm, "key": _cache.layout().key},
                      fh, indent=2)


if __name__ == "__main__":
    main()
