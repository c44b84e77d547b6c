"""Where the several-obstacle fast path's time goes: its first stage at each depth, the rest, ``multi_filter``.

A thin script over :func:`cbfverify.multi_bench.fast_path_parts` (the states of
``benchmarks/bench_multi.py`` for the same K and seed): the first stage
(``cbfverify._multi_quick``) timed with its block phase alone, then with certificates 1 and 2
and the first vertex step, then the whole fast path (``fast_rows`` on the rows the first stage
leaves), ``multi_filter``, and ``fast_rows`` alone on every row (the baseline), interleaved in
one process, each part's cost the difference of two entries. Usage::

    .venv/bin/python benchmarks/bench_multi_parts.py [--k 8] [--n 50000] [--repeat 7] [--json out.json]
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

from cbfverify import bench
from cbfverify.multi_bench import fast_path_parts, fast_path_parts_table


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--k", type=int, default=8)
    ap.add_argument("--n", type=int, default=50_000)
    ap.add_argument("--repeat", type=int, default=7)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--json", type=Path)
    args = ap.parse_args()
    parts = fast_path_parts(args.k, n=args.n, repeat=args.repeat, seed=args.seed)
    print(fast_path_parts_table(parts))
    if args.json:
        args.json.write_text(json.dumps({**parts, "machine": bench.machine_info()}, indent=2, default=str))


if __name__ == "__main__":
    main()
