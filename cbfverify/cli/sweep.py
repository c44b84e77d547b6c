"""``cbfverify sweep``: collision rates, feasibility, norm exceedance and intersample dip over a parameter grid."""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

from cbfverify import sweep
from cbfverify.cli._common import finite_float, nonneg_int, positive_int
from cbfverify.cli._distributed import add_distributed_options, executor_from, report_reuse
from cbfverify.errors import InvalidArgument
from cbfverify.progress import Progress


def add_parser(sub: argparse._SubParsersAction) -> None:  # type: ignore[type-arg]
    p = sub.add_parser(
        "sweep",
        help="sweep lam, u_max, dt, obstacle radius, eps: collision rates and safety measures per grid point",
        description="Evaluate every combination of the listed parameter values (the others stay at Table I): "
        "the Monte Carlo collision rate of the paper's filter and of the sampled-data filter with 95% Wilson "
        "intervals and failure causes, the fraction of the second-order safe set S2 where Proposition II.4's "
        "test (18) fails, the norm-exceedance rate, and the worst certified intersample dip. Writes one table "
        "(sweep.parquet, sweep.csv, sweep.json) and one heat map per measure into --out. Exit status 0 when "
        "written, 2 on bad usage.",
    )
    g = p.add_argument_group("the grid (lists of values; Table I when omitted)")
    for name, flag in (("lam", "--lam"), ("u_max", "--u-max"), ("dt", "--dt"),
                       ("obstacle_radius", "--obstacle-radius"), ("eps", "--eps")):
        g.add_argument(flag, dest=name, type=finite_float, nargs="+", default=[sweep.TABLE_I[name]],
                       metavar="X", help=f"values of {name} (default {sweep.TABLE_I[name]:g})")
    p.add_argument("--horizon", type=finite_float, default=sweep.HORIZON,
                   help=f"Monte Carlo horizon [s] of every grid point, not swept (default {sweep.HORIZON:g}); "
                   "every --dt must divide it")
    p.add_argument("--trials", type=positive_int, default=1000, help="Monte Carlo trials per grid point (default 1000)")
    p.add_argument("--states", type=positive_int, default=20_000,
                   help="S2 states per grid point for (18), the norm and the dip (default 20,000)")
    p.add_argument("--seed", type=nonneg_int, default=0, help="root seed (default 0)")
    p.add_argument("--out", metavar="DIR", required=True, help="directory for the table and the heat maps")
    p.add_argument("--no-sampled-data", action="store_true", help="skip the sampled-data filter's Monte Carlo row")
    p.add_argument("--no-progress", action="store_true", help="no progress bar on stderr")
    add_distributed_options(p)
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    try:
        import pyarrow  # noqa: F401  (checked before the work: the table is written as Parquet)
    except ImportError:
        raise InvalidArgument("cbfverify sweep writes Parquet with pyarrow, which is not installed: "
                              "pip install -e '.[dask]'") from None
    out = Path(args.out)
    try:  # the output directory is checked before the work, not after it
        out.mkdir(parents=True, exist_ok=True)
    except OSError as err:
        raise InvalidArgument(f"--out={args.out!r} cannot be used as a directory: {err}") from None
    grid = sweep.Grid(lam=args.lam, u_max=args.u_max, dt=args.dt, obstacle_radius=args.obstacle_radius, eps=args.eps,
                      horizon=args.horizon)
    n = len(grid.points())
    print(f"sweep: {n} grid point{'s' if n != 1 else ''} over {', '.join(grid.axes) or 'no parameter'}",
          file=sys.stderr)
    with executor_from(args) as executor:
        res = sweep.run_sweep(grid, trials=args.trials, states=args.states, seed=args.seed,
                              sampled_data=not args.no_sampled_data, executor=executor,
                              progress=Progress(enabled=False if args.no_progress else None))
    refused = report_reuse(executor, "sweep")
    if refused is not None:
        return refused
    files = res.write(out)
    cols = [c for c in (*grid.axes, "filter_rate", "sd_rate", "s2_infeasible_fraction", "norm_exceedance_rate",
                        "worst_dip_lo") if c in res.rows[0]]
    widths = [max(10, len(c)) for c in cols]
    print("  ".join(f"{c:>{w}s}" for c, w in zip(cols, widths, strict=True)))
    for r in res.rows:
        print("  ".join(f"{r[c]:{w}.4g}" for c, w in zip(cols, widths, strict=True)))
    print(f"table and figures: {', '.join(str(f) for f in files if f.suffix != '.svg')}", file=sys.stderr)
    return 0
