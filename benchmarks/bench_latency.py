"""Per-state cost of the generated C filter on batches, against the numba kernel in the same process.

The issue's speed goal for the casadi-generated C: <= 10 ns per state on batches.
Measured here for batch sizes 10^3 .. 10^6 as the best of ``--repeat`` runs (the
minimum is the least noisy estimate on a shared machine), for

* ``c-raw``: ``CFilter.raw`` on prepared arrays (the C loop alone, called from numba),
  with the default loop variant (the fastest this CPU runs);
* ``c-raw[<variant>]``: the same for each loop variant this CPU runs (``codegen.VARIANTS``);
* ``c``: ``CFilter.__call__`` (validation, broadcasting, fallback check: the public path);
* ``numba-raw``: ``cbfverify._kernels.filter_batch`` (the reference kernel alone);
* ``numpy``: ``cbfverify.safety_filter`` (the reference's public path).

Usage::

    .venv/bin/python benchmarks/bench_latency.py [--repeat 15] [--json out.json]
"""

from __future__ import annotations

import argparse
import json
import subprocess
import tempfile
import time
from pathlib import Path

import numpy as np

from cbfverify import _kernels, codegen, safety_filter
from cbfverify.bench import machine_info
from cbfverify.params import FilterParams

GOAL_NS = 10.0


def best_ns(fn, n: int, repeat: int) -> float:
    fn()  # warm-up (page faults, caches)
    best = float("inf")
    for _ in range(repeat):
        t0 = time.perf_counter_ns()
        fn()
        best = min(best, time.perf_counter_ns() - t0)
    return best / n


def measure(cf, variants: dict, prm: FilterParams, rng: np.random.Generator, n: int, repeat: int) -> dict:
    # Box states as in cbfverify.sampling's "box" stratum: the branches are data dependent.
    p = rng.uniform(-6, 6, (n, 2))
    v = rng.uniform(-3, 3, (n, 2))
    u = rng.uniform(-6, 6, (n, 2))
    out = np.empty_like(p)
    flags = np.empty(n, dtype=np.bool_)
    ox, oy = prm.obstacle_center
    r = {
        "n": n,
        "c-raw": best_ns(lambda: cf.raw(p, v, u, out, flags), n, repeat),
        "c": best_ns(lambda: cf(p, v, u), n, repeat),
        "numba-raw": best_ns(lambda: _kernels.filter_batch(p, v, u, out, flags, prm.lam, prm.u_max, ox, oy,
                                                            prm.obstacle_radius, prm.eps), n, repeat),
        "numpy": best_ns(lambda: safety_filter(p, v, u, prm), n, repeat),
    }
    for name, vf in variants.items():
        r[f"c-raw[{name}]"] = best_ns(lambda vf=vf: vf.raw(p, v, u, out, flags), n, repeat)
    r["c-raw/numba-raw"] = r["c-raw"] / r["numba-raw"]
    return r


def vectorized_loops(prm: FilterParams) -> int | None:
    """Loops GCC reports vectorised in the generated source (``-fopt-info-vec-optimized``); None if not GCC.

    The speed of the C filter rests on the batch loop being vectorised (docs/benchmark.md);
    another compiler, or other flags, may silently leave it scalar.
    """
    cc = codegen.find_compiler()
    if cc is None:
        return None
    with tempfile.TemporaryDirectory() as tmp:
        src = Path(tmp) / "filter.c"
        src.write_text(codegen.c_source(prm))
        res = subprocess.run([cc, *codegen.CFLAGS, "-fopt-info-vec-optimized", "-o", str(Path(tmp) / "f.so"),
                              str(src), "-lm"], capture_output=True, text=True, check=False)
    if res.returncode != 0:  # not GCC: no -fopt-info
        return None
    return sum("loop vectorized" in line for line in res.stderr.splitlines())


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--repeat", type=int, default=15)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--json", metavar="PATH")
    args = ap.parse_args()
    prm = FilterParams()
    cf = codegen.c_filter(prm)
    variants = {name: codegen.c_filter(prm, variant=name) for name in cf.runnable}
    print(f"C loop variants this CPU runs: {', '.join(cf.runnable)}; default {cf.variant}")
    rng = np.random.default_rng(args.seed)
    rows = []
    for n in (1_000, 10_000, 100_000, 1_000_000):
        r = measure(cf, variants, prm, rng, n, args.repeat)
        rows.append(r)
        per_variant = "  ".join(f"{k} {r[f'c-raw[{k}]']:.1f} ({r[f'c-raw[{k}]'] / r['numba-raw']:.2f}x)"
                                for k in variants)
        print(f"n={n:>9,}  c-raw {r['c-raw']:6.1f} ns  c {r['c']:6.1f} ns  numba-raw {r['numba-raw']:6.1f} ns  "
              f"numpy {r['numpy']:6.1f} ns  (c-raw/numba-raw {r['c-raw/numba-raw']:.2f})\n"
              f"             per variant, ns (x numba-raw): {per_variant}")
    nvec = vectorized_loops(prm)
    if nvec is not None:
        print(f"loops GCC reports vectorised in the generated source: {nvec}")
    big = rows[-1]["c-raw"]
    verdict = "met" if big <= GOAL_NS else "NOT met"
    print(f"goal <= {GOAL_NS:g} ns/state for the generated C on batches: {verdict} ({big:.1f} ns at n=10^6)")
    if args.json:
        with open(args.json, "w") as fh:
            json.dump({"rows": rows, "goal_ns": GOAL_NS, "goal_met": big <= GOAL_NS, "machine": machine_info(),
                       "cflags": list(codegen.CFLAGS), "vectorized_loops": nvec,
                       "default_variant": cf.variant, "variants": list(cf.runnable)}, fh, indent=2)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
