"""``cbfverify sweep``: collision rates, feasibility, norm exceedance and intersample dip over a parameter grid."""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

from cbfverify import sweep
from cbfverify.cli._common import finite_float, nonneg_int, path_text, whole_number
from cbfverify.cli._distributed import add_distributed_options, check_distributed_options, executor_from, report_reuse
from cbfverify.errors import InvalidArgument
from cbfverify.montecarlo.limits import attribution_horizon_limit, attribution_lam_limit
from cbfverify.montecarlo.protocol import MAX_STEPS, MAX_TRIALS
from cbfverify.output import check_output_dir, discard_empty_dir
from cbfverify.progress import Progress
from cbfverify.verify import MAX_STATES


def _at_least_two(text: str) -> int:
    """Argparse type: a whole number >= 2, :func:`cbfverify.sweep.run_sweep`'s bound on trials and states.

    Refused by argparse, before the work, rather than by ``run_sweep`` after the grid is set up.
    """
    return whole_number(text, 2)  # one message below the bound (positive_int's said ">= 1" for 0)


def add_parser(sub: argparse._SubParsersAction) -> None:  # type: ignore[type-arg]
    p = sub.add_parser(
        "sweep",
        help="sweep lam, u_max, dt, obstacle radius, eps: collision rates and safety measures per grid point",
        description="Evaluate every combination of the listed parameter values (the others stay at Table I): "
        "the Monte Carlo collision rate of the paper's filter and of the sampled-data filter with 95% Wilson "
        "intervals and failure causes, the fraction of the second-order safe set S2 where Proposition II.4's "
        "test (18) fails, the norm-exceedance rate, and the worst certified intersample dip. Writes one table "
        "(sweep.parquet, sweep.csv, sweep.json) and one heat map per measure into --out; the Parquet table needs "
        "pyarrow (pip install -e '.[parquet]', also in the dask extra), checked before any work. Exit status 0 when "
        "written, 2 on bad usage (a grid, --trials, --states or --out that cannot be used is refused before --out "
        "is created and the run starts), 3 on an internal error, 130 when interrupted (Ctrl-C, SIGTERM).",
    )
    g = p.add_argument_group("the grid (lists of values; Table I when omitted)")
    limits = {"lam": "; each within the failure attribution's budget, as montecarlo's (at most "
              f"{attribution_lam_limit(sweep.HORIZON):,.0f} at the default horizon, docs/montecarlo.md)",
              "dt": f"; horizon/dt whole, at most {MAX_STEPS:,} steps",
              "obstacle_radius": f"; each at least {sweep.MIN_OBSTACLE_RADIUS:g} m (below it the grazing states' h "
              f"underflows) and at most {sweep.MAX_OBSTACLE_RADIUS:g} m, the half-width of the sampled position box"}
    for name, flag in (("lam", "--lam"), ("u_max", "--u-max"), ("dt", "--dt"),
                       ("obstacle_radius", "--obstacle-radius"), ("eps", "--eps")):
        g.add_argument(flag, dest=name, type=finite_float, nargs="+", default=[sweep.TABLE_I[name]],
                       metavar="X", help=f"values of {name} (default {sweep.TABLE_I[name]:g}{limits.get(name, '')})")
    p.add_argument("--horizon", type=finite_float, default=sweep.HORIZON,
                   help=f"Monte Carlo horizon [s] of every grid point, not swept (default {sweep.HORIZON:g}); "
                   f"every --dt must divide it into at most {MAX_STEPS:,} steps, and with every --lam it must "
                   "stay within the failure attribution's budget, as montecarlo's (at lam 1, at most "
                   f"{attribution_horizon_limit(1.0):,.0f} s)")
    p.add_argument("--trials", type=_at_least_two, default=1000,
                   help=f"Monte Carlo trials per grid point, 2 to {MAX_TRIALS:,} (default 1000)")
    p.add_argument("--states", type=_at_least_two, default=20_000,
                   help=f"S2 states per grid point, 2 to {MAX_STATES:,} (default 20,000): in each block of "
                   f"{sweep.STATE_CHUNK:,}, half (rounded down) uniform on S2, which give the fraction where (18) "
                   "fails and the norm-exceedance rate; the rest grazing the obstacle; the worst dip is over both. "
                   f"The whole run is at most {sweep.MAX_RUN_CHUNKS:,} chunks: grid points x (trials/"
                   f"{sweep.TRIAL_CHUNK} + states/{sweep.STATE_CHUNK:,}), each rounded up")
    p.add_argument("--seed", type=nonneg_int, default=0, help="root seed (default 0)")
    p.add_argument("--out", metavar="DIR", type=path_text, required=True,
                   help="directory for the table and the heat maps")
    p.add_argument("--no-sampled-data", action="store_true", help="skip the sampled-data filter's Monte Carlo row")
    p.add_argument("--no-progress", action="store_true", help="no progress bar on stderr")
    add_distributed_options(p)
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    try:
        import pyarrow  # noqa: F401  (checked before the work: the table is written as Parquet)
    except ImportError:
        raise InvalidArgument("cbfverify sweep writes Parquet with pyarrow, which is not installed: "
                              "pip install -e '.[parquet]' (or '.[dask]', which includes it)") from None
    # Every usage error before the output directory is created: a refused grid leaves no empty directory.
    grid = sweep.Grid(lam=args.lam, u_max=args.u_max, dt=args.dt, obstacle_radius=args.obstacle_radius, eps=args.eps,
                      horizon=args.horizon)
    sweep.check_settings(trials=args.trials, states=args.states, seed=args.seed, grid=grid)
    check_distributed_options(args)
    # Then the directory, before the work, not after it (refuses '' and '-', probes that it is writable);
    # removed again if the run is refused or fails before it writes anything.
    existed = Path(args.out).exists()  # ('' and '-' are refused by check_output_dir)
    out = check_output_dir(args.out, "--out")
    status = None
    try:
        status = _sweep(args, grid, out)
        return status
    finally:
        if status != 0:
            discard_empty_dir(out, existed)


def _sweep(args: argparse.Namespace, grid: sweep.Grid, out: Path) -> int:
    """The work of :func:`run` once its options and ``--out`` are checked; its exit status."""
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
