"""Regenerate Figures 1-3 of the paper (the showcase trajectory of Section V-B) into docs/img/.

Usage::

    .venv/bin/python analyses/figures_1_3.py [--out docs/img] [--integrator euler|semi-implicit|zoh]

A thin script: the simulation and the plotting are :func:`cbfverify.montecarlo.showcase`
and :func:`cbfverify.montecarlo.plot_figures`, which writes byte-reproducible files, so that
rerunning it leaves the tracked ``docs/img`` unchanged.
"""

from __future__ import annotations

import argparse
from pathlib import Path

from cbfverify import montecarlo as mc


def main() -> None:
    """Parse the options, simulate the showcase, write the figures."""
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--out", default=str(Path(__file__).resolve().parents[1] / "docs" / "img"))
    ap.add_argument("--integrator", choices=mc.INTEGRATORS, default="euler")
    args = ap.parse_args()
    for path in mc.plot_figures(mc.showcase(mc.Protocol(integrator=args.integrator)), args.out):
        print(path)


if __name__ == "__main__":
    main()
