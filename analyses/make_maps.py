"""Regenerate the standard feasibility maps of the README and docs/feasibility_maps.md.

Run from the repository root::

    .venv/bin/python analyses/make_maps.py [--out docs/img] [--resolution 600] [--npz DIR]

Writes ``map_position``, ``map_radial`` and ``map_heading`` (PNG and SVG) with the
paper's Table I parameters; every number in them is computed by
:mod:`cbfverify.maps`. No logic lives here: only the choice of slices. The figures
are byte-reproducible, so rerunning this leaves the tracked ``docs/img`` unchanged.
"""

from __future__ import annotations

import argparse
import time
from pathlib import Path

from cbfverify.maps import MapSpec, compute_map, render_map

#: The standard slices. v = (4, 0) m/s toward the obstacle is fast enough for every
#: phenomenon to appear at Table I's lambda = 1, U_max = 2: an infeasible region of
#: (18), PD commands pushed out of the ball, states outside S2.
STANDARD: dict[str, MapSpec] = {
    "map_position": MapSpec(slice="position", velocity=(4.0, 0.0), extent=(-9.0, 3.0, -5.0, 5.0)),
    "map_radial": MapSpec(slice="radial", tangential_speed=0.5, direction_deg=180.0, extent=(0.0, 8.0, -2.0, 6.0)),
    "map_heading": MapSpec(slice="heading", position=(-4.0, 0.5), extent=(0.0, 6.0, -180.0, 180.0)),
}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--out", type=Path, default=Path("docs/img"))
    ap.add_argument("--resolution", type=int, default=600)
    ap.add_argument("--npz", type=Path, default=None, help="also save the arrays (.npz) in this directory")
    args = ap.parse_args()
    args.out.mkdir(parents=True, exist_ok=True)
    for name, spec in STANDARD.items():
        spec = MapSpec(**{**{k: getattr(spec, k) for k in MapSpec.__dataclass_fields__},
                          "resolution": args.resolution})
        fmap = compute_map(spec)
        t0 = time.perf_counter()
        paths = render_map(fmap, args.out / name)
        if args.npz is not None:
            args.npz.mkdir(parents=True, exist_ok=True)
            paths.append(fmap.save_npz(args.npz / f"{name}.npz"))
        print(f"{name}: layers {fmap.seconds:.2f} s, figures {time.perf_counter() - t0:.2f} s -> "
              + ", ".join(str(p) for p in paths))


if __name__ == "__main__":
    main()
