"""``cbfverify certify-log FILE``: certify every sampling interval of a recorded trajectory."""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

from cbfverify.certify_log import COLUMNS, certify_log, plot_certificate, read_log
from cbfverify.claims import jsonable
from cbfverify.cli._common import ExitStatus, add_params_options, nonneg_int, params_from, path_text
from cbfverify.output import check_distinct_files, check_figure_path, check_output_path, counted, write_text


def add_parser(sub: argparse._SubParsersAction) -> None:  # type: ignore[type-arg]
    p = sub.add_parser(
        "certify-log",
        help="certify h >= 0 on every sampling interval of a recorded trajectory (CSV or Parquet)",
        description="Read a log with the columns " + ", ".join(COLUMNS) + " (one row per sample: time, state, and "
        "the input held until the next sample; CSV with a header line, or Parquet with pyarrow installed) and "
        "certify every interval [t_i, t_i+1] under the zero-order hold with a rigorous enclosure of the minimum "
        "of h (cbfverify.intersample.enclose_min_h). Prints the certified minimum of h, the intervals where h may "
        "dip below zero and whether each sample is in the second-order safe set. Exit status 0 when every "
        "interval is certified safe, 1 when some interval is not, 2 on bad input.",
    )
    p.add_argument("file", metavar="FILE", type=path_text, help="the log (.csv, or .parquet/.pq)")
    p.add_argument("--json", metavar="PATH", type=path_text,
                   help="write {intervals: [...], unsafe: [...]} as JSON here ('-': standard output)")
    p.add_argument("--plot", metavar="PATH", type=path_text,
                   help="write a plot of h(t) with the certified band here (PNG/SVG/PDF)")
    p.add_argument("--max-listed", type=nonneg_int, default=20, metavar="N",
                   help="list at most N uncertified intervals on the terminal (default 20; all go to --json)")
    add_params_options(p)
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    # Output paths are checked before any work (cbfverify.output), the input is read next.
    json_path = check_output_path(args.json, "--json") if args.json else None
    plot_path = check_figure_path(args.plot, "--plot") if args.plot else None
    check_distinct_files({"--json": json_path, "--plot": plot_path}, {"FILE": Path(args.file)})
    params = params_from(args)
    log = read_log(args.file)
    cert = certify_log(log, params)
    out = sys.stderr if args.json == "-" else sys.stdout
    n = len(cert.lo)
    bad = cert.unsafe
    outside = int((~cert.in_s2).sum())
    print(f"{args.file}: {counted(n, 'interval')}, t in [{float(cert.t0[0])!r}, {float(cert.t1[-1])!r}]", file=out)
    print(f"certified minimum of h: {cert.min_h_lo!r} (enclosures: smallest lower bound)", file=out)
    print(f"intervals starting outside the second-order safe set S2: {outside} of {n}", file=out)
    if bad:
        print(f"NOT certified safe: {len(bad)} interval(s) whose enclosure of min h reaches below 0:", file=out)
        for i in bad[: max(args.max_listed, 0)]:
            sure = "dips below 0 (certain)" if cert.hi[i] < 0 else "may dip below 0"
            print(f"  interval {i}: t in [{float(cert.t0[i])!r}, {float(cert.t1[i])!r}], "
                  f"min h in [{float(cert.lo[i])!r}, {float(cert.hi[i])!r}]"
                  f" -- {sure}{'' if cert.in_s2[i] else '; sample outside S2'}", file=out)
        if len(bad) > args.max_listed:
            print(f"  ... and {len(bad) - args.max_listed} more", file=out)
    else:
        print("every interval certified safe: h >= 0 between all samples", file=out)
    if args.json:
        # Non-finite bounds as their repr ("-inf"): JSON has no infinity (a strict parser refuses it).
        write_text(json_path if json_path is not None else "-",
                   json.dumps(jsonable(cert.to_dict()), indent=1, allow_nan=False) + "\n", option="--json")
        if json_path is not None:
            print(f"JSON: {json_path}", file=sys.stderr)
    if plot_path is not None:
        plot_certificate(cert, log, params, plot_path)
        print(f"plot: {plot_path}", file=sys.stderr)
    return ExitStatus.FAILED if bad else ExitStatus.OK
