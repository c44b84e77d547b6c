"""``cbfverify montecarlo``: the Monte Carlo experiment of Section V (Table II, Figures 1-3, attribution)."""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

from cbfverify import montecarlo as mc
from cbfverify.cli._common import add_params_options, finite_float, nonneg_int, params_from, positive_int
from cbfverify.cli._distributed import add_distributed_options, executor_from, report_reuse
from cbfverify.progress import Progress


def add_parser(sub: argparse._SubParsersAction) -> None:  # type: ignore[type-arg]
    p = sub.add_parser(
        "montecarlo",
        help="Monte Carlo reproduction of Table II with confidence intervals and failure attribution",
        description="Run the randomized experiment of Section V-C: the saturated PD controller and the "
        "saturate-then-project filter (and any further row) on the same trials, 95% Wilson intervals on the "
        "collision rates, the mean intervention, a primary cause for every filter collision, and Figures 1-3 "
        "of the showcase. Exit status 0 when Table II's rates (69.44%, 0.39%) are inside the intervals under "
        "the chosen reading, 1 when not, 2 on bad usage.",
    )
    d = mc.Protocol()
    p.add_argument("--trials", type=positive_int, default=mc.DEFAULT_TRIALS,
                   help=f"randomized trials (default {mc.DEFAULT_TRIALS:,})")
    p.add_argument("--seed", type=nonneg_int, default=0, help="seed of the trial draw (default 0)")
    p.add_argument("--json", metavar="PATH", help="write the JSON summary here")
    p.add_argument("--csv", metavar="PATH", help="write one row per trial here")
    p.add_argument("--figures", metavar="DIR", help="write Figures 1-3 (PNG, SVG, .npz) into DIR")
    p.add_argument("--integrator", choices=mc.INTEGRATORS, default=d.integrator,
                   help=f"integrator of (1) (default {d.integrator}, Section V-A)")
    p.add_argument("--goal", choices=sorted(mc.GOAL_READINGS), default=d.goal,
                   help=f"reading of 'p_g in [3, 7]' (default {d.goal}: gx in [3,7], gy in [-2,2])")
    p.add_argument("--collision", choices=mc.COLLISIONS, default=d.collision,
                   help=f"h < 0 at a sample or anywhere between samples (default {d.collision})")
    p.add_argument("--clip", action="store_true", help="apply u* clipped to U_max instead of u*")
    p.add_argument("--readings", choices=("none", "one", "full"), default="one",
                   help="also run the other readings: one at a time (default), every combination, or none")
    p.add_argument("--no-attribution", action="store_true", help="skip the per-trial failure attribution")
    p.add_argument("--sampled-data", action="store_true",
                   help="add the sampled-data-safe filter (cbfverify.sampled_data) as a further row")
    p.add_argument("--dt", type=finite_float, default=d.dt, help=f"time step [s] (default {d.dt})")
    p.add_argument("--horizon", type=finite_float, default=d.horizon, help=f"horizon [s] (default {d.horizon})")
    p.add_argument("--kp", type=finite_float, default=d.kp, help=f"PD gain kp (default {d.kp})")
    p.add_argument("--kd", type=finite_float, default=d.kd, help=f"PD gain kd (default {d.kd})")
    p.add_argument("--no-progress", action="store_true", help="no progress bar on stderr")
    add_params_options(p)
    add_distributed_options(p)
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    prot = mc.Protocol(params=params_from(args), kp=args.kp, kd=args.kd, dt=args.dt, horizon=args.horizon,
                       goal=args.goal, integrator=args.integrator, collision=args.collision, clip=args.clip)
    extra = []
    if args.sampled_data:
        row = mc.sampled_data_row(prot.dt)
        if row is None:
            print("cbfverify montecarlo: error: --sampled-data needs cbfverify.sampled_data", file=sys.stderr)
            return 2
        extra.append(row)
    progress = Progress(enabled=False if args.no_progress else None)
    with executor_from(args) as executor:
        exp, readings = mc.run_study(args.trials, args.seed, prot, readings=args.readings, extra_rows=extra,
                                     attribution=not args.no_attribution, progress=progress, executor=executor)
    refused = report_reuse(executor, "montecarlo")
    if refused is not None:
        return refused
    doc = mc.experiment_json(exp, readings)
    print(mc.summary_text(exp, readings))
    if args.json:
        Path(args.json).write_text(json.dumps(doc, indent=2, allow_nan=False, default=str) + "\n")
        print(f"JSON: {args.json}", file=sys.stderr)
    if args.csv:
        mc.write_csv(exp, args.csv)
        print(f"CSV: {args.csv}", file=sys.stderr)
    if args.figures:
        files = mc.plot_figures(mc.showcase(prot), args.figures)
        print(f"figures: {', '.join(str(f) for f in files)}", file=sys.stderr)
    return 0 if readings[0].verdicts()["table_II_inside"] else 1
