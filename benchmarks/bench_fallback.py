"""Speed of the certified fallback (issue 14) against the fixed 256-bit one it replaced.

The fallback runs only on states whose float64 intermediates leave the range, one state
at a time; its speed matters for the sweeps' huge and tiny strata. Both are measured in
the same process on the same states (the ratio is the robust figure on a shared
machine). The 256-bit baseline is the previous implementation: the formulas in mpmath
at 256 bits, rounded once (wrong under cancellation, which is why it was replaced).

Run: ``.venv/bin/python benchmarks/bench_fallback.py [--states N] [--json PATH]``
"""

from __future__ import annotations

import argparse
import json
import time
from collections.abc import Callable
from typing import Any

import mpmath
import numpy as np

from cbfverify import FilterParams, _fallback, formulas
from cbfverify.checks.reference import cancellation_states
from cbfverify.sampling import sample

BIG = float(np.finfo(np.float64).max)


def fixed_256_bit(p: Any, v: Any, u: Any, params: FilterParams) -> tuple[float, float]:
    """The previous fallback: the formulas at 256 bits in mpmath, rounded once, overflow clamped."""
    with mpmath.workprec(256):
        m = [mpmath.mpf(float(x)) for x in (p[0], p[1], v[0], v[1], u[0], u[1])]
        norm = mpmath.sqrt(m[4] ** 2 + m[5] ** 2)
        ox, oy = (mpmath.mpf(c) for c in params.obstacle_center)
        sx, sy = formulas.filter_components(*m, norm, mpmath.mpf(params.lam), mpmath.mpf(params.u_max), ox, oy,
                                            mpmath.mpf(params.obstacle_radius), mpmath.mpf(params.eps))
        return max(min(float(sx), BIG), -BIG), max(min(float(sy), BIG), -BIG)


def per_state_us(fn: Callable[..., Any], p: np.ndarray, v: np.ndarray, u: np.ndarray, prm: FilterParams) -> float:
    start = time.perf_counter()
    for i in range(p.shape[0]):
        fn(p[i], v[i], u[i], prm)
    return (time.perf_counter() - start) / p.shape[0] * 1e6


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--states", type=int, default=500)
    ap.add_argument("--json", default=None)
    args = ap.parse_args()
    prm = FilterParams()
    rng = np.random.default_rng(0)
    sets = {name: (b.p, b.v, b.u_nom) for name in ("huge", "tiny") for b in [sample(name, args.states, rng, prm)]}
    for fam, (p, v, u) in cancellation_states(rng, args.states, prm).items():
        sets[f"cancel:{fam}"] = (p, v, u)
    rows = []
    for name, (p, v, u) in sets.items():
        cert = per_state_us(_fallback.filter_state, p, v, u, prm)
        old = per_state_us(fixed_256_bit, p, v, u, prm)
        rows.append({"states": name, "certified_us": cert, "fixed_256_us": old, "ratio": cert / old})
        print(f"{name:22s} certified {cert:8.1f} us/state   256-bit {old:8.1f} us/state   ratio {cert / old:5.2f}")
    if args.json:
        with open(args.json, "w") as fh:
            json.dump({"n": args.states, "rows": rows}, fh, indent=2)


if __name__ == "__main__":
    main()
