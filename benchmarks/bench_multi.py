"""Per-state cost of the several-obstacle filter (compiled kernel) against safety_filter, warm OSQP and DAQP.

A thin script over :func:`cbfverify.multi_bench.multi_bench` (the same numbers as
``cbfverify bench --obstacles K``): for each K, ``safety_filter`` (one obstacle, the
reference kernel), ``multi_filter`` with and without the norm bound (17), the numpy path it
replaced, OSQP warm-started and DAQP's reusable workspace, all in this process on the same
states, with the ratios of issue 18's goals. DAQP needs ``pip install -e '.[bench]'``. Usage::

    .venv/bin/python benchmarks/bench_multi.py [--k 1 2 4 8] [--n 100000] [--qp-states 300] [--repeat 5]
                                               [--json out.json]
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

from cbfverify import bench
from cbfverify.multi_bench import multi_bench, multi_bench_table


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--k", type=int, nargs="+", default=[1, 2, 4, 8])
    ap.add_argument("--n", type=int, default=100_000)
    ap.add_argument("--qp-states", type=int, default=300)
    ap.add_argument("--repeat", type=int, default=5)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--json", type=Path)
    args = ap.parse_args()
    rows = multi_bench(args.k, n=args.n, qp_states=args.qp_states, repeat=args.repeat, seed=args.seed,
                       announce=lambda s: print(s, file=sys.stderr, flush=True))
    print(multi_bench_table(rows))
    if args.json:
        out = {"rows": [r.to_dict() for r in rows], "machine": bench.machine_info()}
        args.json.write_text(json.dumps(out, indent=2, default=str))


if __name__ == "__main__":
    main()
