"""Speed of the feasibility maps: every layer on a 1000 x 1000 grid (goal: <= 10 s on 2 cores).

Run: ``.venv/bin/python benchmarks/bench_maps.py [--resolution N] [--repeat R] [--render]``

Layers and figures are timed separately. The machine is shared, so besides the
wall-clock times the script reports each map's time as a ratio to a baseline
measured in the same process: one batch call of :func:`cbfverify.safety_filter`
on the same number of states (the elementary vectorised operation of the toolkit).
"""

from __future__ import annotations

import argparse
import statistics
import tempfile
import time
from pathlib import Path

import numpy as np

from cbfverify import FilterParams, nominal_pd, safety_filter
from cbfverify.intersample import min_h
from cbfverify.maps import LAYERS, MapSpec, compute_map, render_map, slice_states

SPECS = {
    "position": dict(velocity=(4.0, 0.0), extent=(-9.0, 3.0, -5.0, 5.0)),
    "radial": dict(tangential_speed=0.5, extent=(0.0, 8.0, -2.0, 6.0)),
    "heading": dict(position=(-3.0, 0.5), extent=(0.0, 6.0, -180.0, 180.0)),
}


def _best(fn, repeat: int) -> tuple[float, float]:  # type: ignore[no-untyped-def]
    times = []
    for _ in range(repeat):
        t0 = time.perf_counter()
        fn()
        times.append(time.perf_counter() - t0)
    return min(times), statistics.median(times)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--resolution", type=int, default=1000)
    ap.add_argument("--repeat", type=int, default=3)
    ap.add_argument("--render", action="store_true", help="also time the PNG and SVG figures")
    args = ap.parse_args()
    n = args.resolution
    prm = FilterParams()
    # Warm-up: numba kernels load from the cache (or compile) on first call.
    for sl, kw in SPECS.items():
        compute_map(MapSpec(slice=sl, resolution=8, **kw))  # type: ignore[arg-type]

    spec0 = MapSpec(slice="position", resolution=n, **SPECS["position"])  # type: ignore[arg-type]
    p3, v3 = slice_states(spec0)
    p = p3.reshape(-1, 2)
    v = np.ascontiguousarray(v3).reshape(-1, 2)
    u_nom = nominal_pd(p, v, np.array(spec0.goal))
    base, _ = _best(lambda: safety_filter(p, v, u_nom, prm), args.repeat)
    u = safety_filter(p, v, u_nom, prm)
    t_minh, _ = _best(lambda: min_h(p, v, u, spec0.dt, prm), args.repeat)
    print(f"grid {n} x {n} = {n * n:,} states; baseline safety_filter batch: {base:.3f} s "
          f"({base / (n * n) * 1e9:.1f} ns/state); min_h alone: {t_minh:.3f} s ({t_minh / base:.1f}x baseline)")
    for sl, kw in SPECS.items():
        spec = MapSpec(slice=sl, resolution=n, **kw)  # type: ignore[arg-type]
        best, med = _best(lambda spec=spec: compute_map(spec), args.repeat)
        verdict = "OK" if best <= 10.0 else "OVER BUDGET"
        print(f"{sl:9s} all {len(LAYERS)} layers: best {best:.2f} s, median {med:.2f} s "
              f"({best / base:.1f}x baseline)  [budget 10 s: {verdict}]")
        if args.render:
            fmap = compute_map(spec)
            with tempfile.TemporaryDirectory() as tmp:
                for fmt in ("png", "svg"):
                    t0 = time.perf_counter()
                    render_map(fmap, Path(tmp) / f"map_{sl}", formats=(fmt,))
                    print(f"{'':9s} render {fmt}: {time.perf_counter() - t0:.2f} s")


if __name__ == "__main__":
    main()
