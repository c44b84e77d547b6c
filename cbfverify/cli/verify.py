"""``cbfverify verify``: run the verification suite."""

from __future__ import annotations

import argparse
import sys

from cbfverify import verify
from cbfverify.cli._common import add_params_options, nonneg_int, params_from, positive_int
from cbfverify.cli._distributed import add_distributed_options, executor_from, report_reuse
from cbfverify.progress import Progress


def add_parser(sub: argparse._SubParsersAction) -> None:  # type: ignore[type-arg]
    p = sub.add_parser(
        "verify",
        help="run every check and print one verdict per claim",
        description="Run the verification suite: one verdict per claim of the paper, plus the toolkit's "
        "self-checks. Exit status 0 when every self-check of the toolkit passed (verdicts on the paper's "
        "claims are findings, whatever they are); 1 when a self-check failed or a check crashed, or, with "
        "--fail-on-refuted, when a claim of the paper is refuted or not reproduced; 2 on bad usage.",
    )
    p.add_argument("--seed", type=nonneg_int, default=0, help="root seed of every random draw (default 0)")
    p.add_argument("--states", type=positive_int, default=None,
                   help=f"states per large sweep (default {verify.DEFAULT_STATES:,}; "
                   f"{verify.QUICK_STATES:,} with --quick)")
    p.add_argument("--quick", action="store_true", help="the CI budget: every proof, smaller sweeps")
    p.add_argument("--json", metavar="PATH", help="write the JSON report here")
    p.add_argument("--markdown", metavar="PATH", help="write the Markdown report here")
    p.add_argument("--check", action="append", metavar="NAME", help="run only this check (repeatable)")
    p.add_argument("--list", action="store_true", help="list the registered checks and exit")
    p.add_argument("--no-progress", action="store_true", help="no progress bar on stderr")
    p.add_argument("--fail-on-refuted", action="store_true",
                   help="exit 1 when a claim of the paper is refuted or not reproduced")
    add_params_options(p)
    add_distributed_options(p)
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    if args.list:
        for spec in verify.registered_checks():
            print(f"{spec.name:24s} {spec.description}")
        return 0
    states = args.states or (verify.QUICK_STATES if args.quick else verify.DEFAULT_STATES)
    params = params_from(args)
    with executor_from(args) as executor:
        ctx = verify.CheckContext(seed=args.seed, states=states, quick=args.quick, params=params,
                                  progress=Progress(enabled=False if args.no_progress else None), executor=executor)
        report = verify.run(ctx, select=args.check)
    refused = report_reuse(executor, "verify")
    print(report.table())
    if args.json:
        report.write_json(args.json)
        print(f"JSON report: {args.json}", file=sys.stderr)
    if args.markdown:
        report.write_markdown(args.markdown)
        print(f"Markdown report: {args.markdown}", file=sys.stderr)
    if refused is not None:
        return refused
    if not report.toolkit_ok:
        return 1
    if args.fail_on_refuted and any(c.verdict in ("refuted", "not-reproduced") for c in report.claims
                                    if c.subject == "paper"):
        return 1
    return 0
