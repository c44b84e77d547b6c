"""Cost of a default `check_filter` run against one call of the filter, in the same process.

    .venv/bin/python analyses/conformance_speed.py

The filters are make_filter() (conforms) and make_filter(cross=3.0) (fails: classification,
re-runs and shrinking included) of tests/test_conformance.py, run in this process (isolate=False).
"""

from __future__ import annotations

import argparse
import sys
import time

import numpy as np

sys.path.insert(0, ".")
from cbfverify import sampling  # noqa: E402
from cbfverify.conformance import check_filter  # noqa: E402
from tests.test_conformance import make_filter  # noqa: E402


def main() -> None:
    argparse.ArgumentParser(description=__doc__.splitlines()[0]).parse_args()
    good, bad = make_filter(), make_filter(cross=3.0)
    check_filter(good, states=2000)  # compile and warm up
    sb = sampling.sample("box", 100_000, np.random.default_rng(0))
    t = time.perf_counter()
    good(sb.p, sb.v, sb.u_nom)
    one = time.perf_counter() - t
    t = time.perf_counter()
    check_filter(good)
    g = time.perf_counter() - t
    t = time.perf_counter()
    check_filter(bad)
    b = time.perf_counter() - t
    print(f"one call on 100,000 box states: {one:.3f} s; default check of the conforming filter: {g:.2f} s "
          f"({g / one:.0f}x); of the failing one: {b:.2f} s ({b / one:.0f}x)")


if __name__ == "__main__":
    main()
