"""``cbfverify check``: check a user's implementation of the filter against the reference."""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

from cbfverify import conformance
from cbfverify.cli._common import (
    ExitStatus,
    add_params_options,
    finite_float,
    nonneg_int,
    params_from,
    path_text,
    positive_int,
    refuse_changed,
    refuse_repeated,
    remember_defaults,
)
from cbfverify.errors import CBFVerifyError, FilterUnderTestError, VerificationError
from cbfverify.output import check_distinct_files, check_output_path, write_text

#: The single obstacle's options, which --scene replaces (refused there when changed).
_NOT_WITH_SCENE = ("obstacle_center", "obstacle_radius")

#: The longest ``--timeout`` (seconds): a week. The isolated filter's answer is awaited with it,
#: and the system's wait overflows far above it (``--timeout 1e300`` was an internal error).
MAX_TIMEOUT = 7 * 24 * 3600.0

# The shared exit statuses (cbfverify.cli._common.ExitStatus); UNDER_TEST is check's own.
_OK, _FAILED, _USAGE = ExitStatus.OK, ExitStatus.FAILED, ExitStatus.USAGE
_UNDER_TEST, _INTERRUPTED = ExitStatus.UNDER_TEST, ExitStatus.INTERRUPTED


class _Usage(Exception):
    """Bad usage: one line for stderr, exit status 2."""


def _positive_float(text: str) -> float:
    x = finite_float(text)
    if x <= 0:
        raise argparse.ArgumentTypeError(f"{text!r} must be > 0")
    return x


def _nonneg_float(text: str) -> float:
    x = finite_float(text)
    if x < 0:
        raise argparse.ArgumentTypeError(f"{text!r} must be >= 0")
    return x


def add_parser(sub: argparse._SubParsersAction) -> None:  # type: ignore[type-arg]
    p = sub.add_parser(
        "check",
        help="check your own implementation of the filter against the certified reference",
        description="Check an implementation of the saturate-then-project filter, eqs. (13) and (16) (or of the "
        "QP (15), the joint problem (17), a box-limited CBF-QP, or a several-obstacle filter) against the exact "
        "reference on every stratum of states, classify any failures and print a shrunk counterexample. TARGET "
        "is MODULE:FUNCTION with FUNCTION(p, v, u_nom) -> u on float arrays of shape (N, 2) (with --scene: "
        "FUNCTION(p, v, u_nom, centers, radii); with --scalar: FUNCTION(px, py, vx, vy, ux, uy) -> (ux, uy)); the "
        "module is imported from the Python path, the current directory included. Or check a C function with "
        "--c-library PATH --symbol NAME of signature " + conformance.C_SIGNATURE + ", params = "
        "{lam, u_max, ox, oy, r, eps}. The function runs in a child process. Exit status 0 when it conforms, "
        "1 when it does not (or the budget ended before the minimum sample: inconclusive), 2 on bad usage, "
        "3 on an internal error, 4 when the filter under test terminated its process, crashed or timed out.",
    )
    p.add_argument("target", nargs="?", metavar="MODULE:FUNCTION", help="the Python implementation to check")
    p.add_argument("--c-library", metavar="PATH", type=path_text, help="shared library holding a C implementation")
    p.add_argument("--symbol", metavar="NAME", help="name of the C function in --c-library")
    p.add_argument("--scalar", action="store_true", help="FUNCTION takes six floats and returns a pair")
    p.add_argument("--states", type=positive_int, default=conformance.DEFAULT_STATES,
                   help=f"states, split evenly over the strata (default {conformance.DEFAULT_STATES:,}; at most "
                   f"{conformance.MAX_STATES:,}, about {conformance.MAX_STATES * conformance.STATE_BYTES / 1e9:.2g} GB "
                   "of memory)")
    p.add_argument("--seed", type=nonneg_int, default=0, help="seed of the sweep and the shrinking (default 0)")
    p.add_argument("--stratum", action="append", choices=conformance.STRATA, metavar="NAME",
                   help="check only this stratum (repeatable, each stratum once; default all: "
                   + ", ".join(conformance.STRATA) + ")")
    p.add_argument("--json", metavar="PATH", type=path_text,
                   help="write the JSON report here ('-': standard output; not the --scene or --c-library file)")
    t = p.add_argument_group("tolerance: |got - expected| <= K B + 2 ulp + atol + rtol s, s = max(|u_ref|, "
                             "|u_target|) (default: the strict model, atol = rtol = 0)")
    t.add_argument("--rtol", type=_nonneg_float, help="relative tolerance on the answer's scale s")
    t.add_argument("--atol", type=_nonneg_float, help="absolute tolerance")
    t.add_argument("--solver-tolerance", type=_nonneg_float, metavar="T",
                   help="preset for a QP solver stopped at tolerance T: rtol = atol = T (e.g. 1e-6 for DAQP "
                        "and OSQP at eps_abs = eps_rel = 1e-9 with polishing; 1e-4 for Clarabel and 1e-3 for OSQP "
                        "at their defaults)")
    r = p.add_argument_group("reference problem")
    r.add_argument("--problem", choices=conformance.PROBLEMS, default=None,
                   help="paper: saturate then project with the safeguard (16) (default); qp: the exact QP (15) "
                        "without the safeguard; joint: the joint problem (17)")
    r.add_argument("--input-box", type=_positive_float, nargs=2, metavar=("UX", "UY"),
                   help="box input limits |ux| <= UX, |uy| <= UY instead of the disk: min |u - u_nom|^2 over the "
                        "ECBF half-planes and the box (implies --problem joint; --problem qp drops the safeguard)")
    r.add_argument("--scene", metavar="FILE.json", type=path_text,
                   help="several obstacles (docs/schema/scene.schema.json); FUNCTION(p, v, u_nom, centers, radii)")
    x = p.add_argument_group("isolation, budget, progress")
    x.add_argument("--timeout", type=_positive_float, default=60.0,
                   help=f"seconds the filter may take per batch before it counts as hung (default 60; at most "
                   f"{MAX_TIMEOUT:,.0f}, a week)")
    x.add_argument("--budget", type=_positive_float, metavar="SECONDS",
                   help="stop after SECONDS with a partial report (inconclusive before the minimum sample)")
    x.add_argument("--min-states", type=positive_int, metavar="N",
                   help="minimum judged states, else inconclusive where nothing failed (default min(1000, half "
                   "the states sampled); under --budget min(1000, the states it could judge))")
    x.add_argument("--batch-size", type=positive_int, default=1024, help="states per call (default 1024)")
    x.add_argument("--in-process", action="store_true",
                   help="run the filter in this process (no isolation, no timeout; for debugging)")
    x.add_argument("--no-progress", action="store_true", help="no progress bar")
    add_params_options(p)
    p.set_defaults(func=run)
    remember_defaults(p, (*_NOT_WITH_SCENE, "timeout"))


def _problem(args: argparse.Namespace) -> conformance.Problem:
    obstacles = None
    if args.scene:
        # The scene file gives the obstacles; the single-obstacle options would be silently ignored.
        refuse_changed(args, _NOT_WITH_SCENE, "--scene gives the obstacles, not the single obstacle's options",
                       error=_Usage)
        from cbfverify.scene import load_scene

        obstacles = load_scene(args.scene).obstacles
    name = args.problem
    if args.input_box is not None:
        if name == "paper":
            raise _Usage("--input-box replaces the disk of the joint problem: use --problem joint (default with "
                         "--input-box) or --problem qp, not --problem paper")
        name = name or "joint"
    return conformance.Problem(name=name or "paper", input_box=None if args.input_box is None else
                               tuple(args.input_box), obstacles=obstacles)


def _tolerance(args: argparse.Namespace) -> conformance.Tolerance:
    if args.solver_tolerance is not None:
        if args.rtol is not None or args.atol is not None:
            raise _Usage("--solver-tolerance sets rtol and atol: give it or --rtol/--atol, not both")
        return conformance.Tolerance.solver(args.solver_tolerance)
    return conformance.Tolerance(rtol=args.rtol or 0.0, atol=args.atol or 0.0)


def _check_sizes(args: argparse.Namespace) -> None:
    """Refuse a size beyond its limit (:class:`_Usage`) or a stratum given twice, before any work.

    (An option that takes one value, given twice, is refused by :func:`cbfverify.cli._main` for every
    subcommand, before this.)
    """
    # The library's limit and message (conformance.MAX_STATES), before the paths and the target are checked.
    too_many = conformance.states_over_limit(args.states)
    if too_many:
        raise _Usage(f"--states {too_many}")
    if args.timeout > MAX_TIMEOUT:
        raise _Usage(f"--timeout {args.timeout:g} is above {MAX_TIMEOUT:,.0f} s (a week)")
    refuse_repeated("--stratum", args.stratum or ())
    # Options the run would ignore (a review: both were accepted silently).
    if args.in_process:
        refuse_changed(args, ("timeout",), "--in-process runs the filter without a timeout", error=_Usage)


def run(args: argparse.Namespace) -> int:
    try:
        _check_sizes(args)
        params = params_from(args)
        problem = _problem(args)
        tolerance = _tolerance(args)
        if args.c_library or args.symbol:
            if args.target:
                raise _Usage("give either MODULE:FUNCTION or --c-library/--symbol, not both")
            if not (args.c_library and args.symbol):
                raise _Usage("--c-library and --symbol go together")
            if args.scalar:
                raise _Usage("--scalar applies to Python functions, not to --c-library")
            if problem.scene:
                raise _Usage("--scene needs a Python FUNCTION(p, v, u_nom, centers, radii), not --c-library")
            fn: str | conformance.CLibrary = conformance.CLibrary(args.c_library, args.symbol)
        elif args.target:
            if args.scalar and problem.scene:  # the library's own message names its parameter, scalar=True
                raise _Usage("--scalar is not available with --scene: the filter takes FUNCTION(p, v, u_nom, "
                             "centers, radii) on arrays")
            if ":" not in args.target or args.target.startswith(":") or args.target.endswith(":"):
                raise _Usage(f"target {args.target!r} must have the form MODULE:FUNCTION, e.g. my_filters:safe_u")
            fn = args.target
        else:
            raise _Usage("nothing to check: give MODULE:FUNCTION or --c-library PATH --symbol NAME")
        # Checked before the sweep (missing folder, a directory, unwritable, the file of an input,
        # which it would overwrite): exit 2 at once. (`is not None`: '' is refused, not "no file".)
        json_path = check_output_path(args.json, "--json") if args.json is not None else None
        check_distinct_files({"--json": json_path},
                             {opt: Path(v) for opt, v in (("--scene", args.scene), ("--c-library", args.c_library))
                              if v})
        report = conformance.check_filter(
            fn, params, states=args.states, seed=args.seed, scalar=args.scalar, strata=args.stratum,
            tolerance=tolerance, problem=problem, isolate=not args.in_process, timeout=args.timeout,
            budget=args.budget, min_states=args.min_states, batch_size=args.batch_size,
            progress=False if args.no_progress else None)
    except KeyboardInterrupt:
        print("cbfverify check: interrupted", file=sys.stderr)
        return _INTERRUPTED
    except FilterUnderTestError as err:
        print(f"cbfverify check: {err}; no verdict (exit status {_UNDER_TEST})", file=sys.stderr)
        return _UNDER_TEST
    except (_Usage, CBFVerifyError) as err:
        if isinstance(err, VerificationError):
            print(f"cbfverify check: error: {err}", file=sys.stderr)
            return _FAILED
        if isinstance(err, CBFVerifyError) and not isinstance(err, (ValueError, TypeError)):
            raise
        print(f"cbfverify check: error: {err}", file=sys.stderr)
        return _USAGE
    # Anything else is a crash of the check itself, a bug in cbfverify: the CLI's one handler maps it
    # to one line and status 3 (the traceback with --debug), as for every command.
    # With the JSON report on stdout ('-') the summary goes to stderr, so that stdout stays one document.
    print(report.summary(), file=sys.stderr if args.json == "-" else sys.stdout)
    if args.json:
        try:
            write_text(json_path if json_path is not None else "-", report.json_text(), option="--json")
        except OSError as err:
            print(f"cbfverify check: error: cannot write --json {args.json!r}: {err}", file=sys.stderr)
            return _USAGE
        if json_path is not None:
            print(f"JSON report: {json_path}", file=sys.stderr)
    if report.failures:
        print(f"cbfverify check: does not conform ({report.explanation()})", file=sys.stderr)
        return _FAILED
    if report.inconclusive:
        print(f"cbfverify check: {report.explanation()}", file=sys.stderr)
        return _FAILED
    return _OK
