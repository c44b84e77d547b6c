"""``cbfverify intersample``: the minimum of h between two samples for one state and held input."""

from __future__ import annotations

import argparse
import json
import sys

from cbfverify.claims import jsonable
from cbfverify.cli._common import ExitStatus, add_params_options, finite_float, params_from, path_text
from cbfverify.intersample import intersample_report
from cbfverify.output import check_output_path, write_text


def add_parser(sub: argparse._SubParsersAction) -> None:  # type: ignore[type-arg]
    p = sub.add_parser(
        "intersample",
        help="exact, rigorous and integrated minimum of h over one zero-order-hold period",
        description="For the state (p, v) and the input u held for dt, print the exact minimum of "
        "h(tau) = ||p + v tau + u tau^2/2 - p_o||^2 - r_o^2 over tau in [0, dt] and where it occurs (min_h), "
        "a rigorous enclosure of it (enclose_min_h), and the value of an adaptive integration (solve_ivp). "
        "Exit status 0 when the three agree (the enclosure contains the other two within the integrator's "
        "tolerance), 1 otherwise, 2 on bad usage or an unusable output path.",
    )
    p.add_argument("--p", type=finite_float, nargs=2, required=True, metavar=("PX", "PY"), help="position")
    p.add_argument("--v", type=finite_float, nargs=2, required=True, metavar=("VX", "VY"), help="velocity")
    p.add_argument("--u", type=finite_float, nargs=2, required=True, metavar=("UX", "UY"), help="held input")
    p.add_argument("--dt", type=finite_float, required=True, help="sample period (> 0)")
    p.add_argument("--json", metavar="PATH", type=path_text,
                   help="write the results as JSON here ('-': standard output)")
    add_params_options(p)
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    json_path = check_output_path(args.json, "--json") if args.json else None
    rep = intersample_report(args.p, args.v, args.u, args.dt, params_from(args))
    # Non-finite floats as their repr ("-inf"): JSON has no infinity, and a strict parser refuses it.
    text = json.dumps(jsonable(rep), indent=2, allow_nan=False) + "\n"
    if json_path is not None:
        write_text(json_path, text, option="--json")
        print(f"JSON: {json_path}", file=sys.stderr)
    out = sys.stderr if args.json == "-" else sys.stdout
    print(f"exact minimum   h_min = {rep['h_min']!r} at tau = {rep['tau']!r}", file=out)
    print(f"enclosure       [{rep['lo']!r}, {rep['hi']!r}]  (width {rep['hi'] - rep['lo']:.3g})", file=out)
    if rep["h_integrated"] is None:
        print("adaptive (DOP853)  not run: the state is beyond the integrator's domain (a magnitude above 2**500)",
              file=out)
    else:
        print(f"adaptive (DOP853, rtol=atol=1e-12)  h_min = {rep['h_integrated']!r} at tau = "
              f"{rep['tau_integrated']!r}", file=out)
    print(f"between samples: {rep['verdict']}", file=out)
    if args.json == "-":
        write_text("-", text)
    return ExitStatus.OK if rep["consistent"] else ExitStatus.FAILED
