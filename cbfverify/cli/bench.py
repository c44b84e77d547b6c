"""``cbfverify bench``: the latency comparison of Fig. 4 (argument parsing only; see cbfverify.bench)."""

from __future__ import annotations

import argparse
import json
import os
import sys
from pathlib import Path

from cbfverify import bench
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
from cbfverify.errors import InvalidArgument
from cbfverify.interrupts import Interrupted
from cbfverify.output import (
    FIGURE_SUFFIXES,
    check_distinct_files,
    check_figure_path,
    check_output_dir,
    check_output_path,
    write_text,
)
from cbfverify.progress import Progress

#: --quick: 300 states / calls per method and 50 batches (well under the 60 s budget).
QUICK_CALLS, QUICK_BATCHES = 300, 50

#: Options of Fig. 4's comparison that --obstacles (a different comparison, its own random scenes)
#: would ignore: refused when given, rather than silently dropped.
_NOT_WITH_OBSTACLES = ("calls", "batches", "min_seconds", "methods", "sides", "figure", "obstacle_center",
                       "obstacle_radius")


def add_parser(sub: argparse._SubParsersAction) -> None:  # type: ignore[type-arg]
    ids = [m.id for m in bench.registered_methods()]
    p = sub.add_parser(
        "bench",
        help="time the closed-form filter against OSQP (Fig. 4), side by side in one run",
        description="Time every method in one process on the same states: mean/std/p50/p99/max latency, the ratio "
        "to closed-form-python and the error against the exact solution of (15) or (17). Methods: "
        + ", ".join(ids) + ". Exit status 0 after a run (a method that cannot run here, e.g. closed-form-c without a C "
        "compiler, is reported as skipped), 2 on bad usage or an unusable output path (checked before the run), "
        "3 when a solver fails, 130 when interrupted (Ctrl-C, SIGTERM during the timing: the methods that finished "
        "are written to --json, marked \"interrupted\": true; no figure).",
    )
    p.add_argument("--quick", action="store_true",
                   help=f"{QUICK_CALLS} calls and {QUICK_BATCHES} batches per method (the CI budget)")
    p.add_argument("--calls", type=positive_int, default=None,
                   help="states and timed calls per scalar method (default 1000, the paper's trials; at most "
                   f"{bench.MAX_CALLS:,})")
    p.add_argument("--batches", type=positive_int, default=None,
                   help=f"timed calls per batch method (default 200; at most {bench.MAX_BATCHES:,})")
    p.add_argument("--min-seconds", type=finite_float, default=None,
                   help="scalar methods repeat passes over the states for at least this long (default 1; 0.3 with "
                   "--quick), so that a cheap method's mean is not decided by one preempted call; but at most "
                   f"{bench.MAX_TIMED_CALLS:,} timed calls per method, at least one pass (every latency is kept)")
    p.add_argument("--seed", type=nonneg_int, default=0, help="seed of the states (default 0)")
    p.add_argument("--methods", nargs="+", metavar="ID", choices=ids,
                   help="methods to run, each once (default: all)")
    p.add_argument("--sides", type=positive_int, default=bench.DEFAULT_SIDES,
                   help=f"sides of the inscribed polygon replacing the disk of (17) in OSQP "
                   f"(default {bench.DEFAULT_SIDES}; 3 to {bench.MAX_SIDES:,})")
    p.add_argument("--json", metavar="PATH", type=path_text, help="write the results as JSON ('-': standard output)")
    p.add_argument("--figure", metavar="PATH", type=path_text,
                   help="write the latency histogram to PATH (.png, .svg or .pdf, in an existing folder; a "
                   "directory: PATH/latency.png, the directory created if missing), the raw latencies beside it "
                   "as .npz; each must differ from --json")
    p.add_argument("--no-progress", action="store_true", help="no progress bar on stderr")
    add_params_options(p)
    # Several obstacles (issue 18): a separate comparison, cbfverify.multi_bench.
    p.add_argument("--obstacles", type=positive_int, nargs="+", metavar="K", default=None,
                   help="instead of Fig. 4: time the several-obstacle filter multi_filter for each K (e.g. "
                   # 1000: multi_bench.MAX_OBSTACLES (not imported here: it costs every command ~0.2 s;
                   # tests/test_multi_kernel.py checks the two agree).
                   "--obstacles 1 8; each K once, at most 1000) against safety_filter, warm-started OSQP and DAQP "
                   "(the bench extra) on the same states, with the ratios of issue 18's goals; --quick, --seed, "
                   "--json, --lam, --u-max, --eps apply (the obstacles are random scenes; the other options are "
                   "refused)")
    p.set_defaults(func=run)
    remember_defaults(p, _NOT_WITH_OBSTACLES)


def _is_dir_form(text: str) -> bool:
    """Whether ``--figure TEXT`` names a directory: a trailing separator, an existing directory, or no suffix.

    A name without a suffix cannot be a figure file (.png, .svg, .pdf): ``--figure newdir`` was
    refused although ``--help`` says a directory is created if missing (a review). Not ``''``,
    which :class:`~pathlib.Path` reads as the current directory: it is refused as an empty path.
    """
    return bool(text) and (text.endswith(("/", os.sep)) or Path(text).is_dir() or Path(text).suffix == "")


def figure_files(text: str) -> dict[str, Path]:
    """Every path ``--figure TEXT`` writes or creates, by what it is, without checking or creating any.

    The figure, its raw latencies (``.npz`` beside it) and, for a directory, the directory:
    compared with ``--json`` before anything is checked or created (:func:`run`). None for ``''``,
    which :func:`figure_path` refuses.
    """
    if not text:
        return {}
    if _is_dir_form(text):
        folder = Path(text)
        return {"--figure": folder / "latency.png", "--figure's raw latencies": folder / "latency.npz",
                "--figure's folder": folder}
    p = Path(text)
    return {"--figure": p, "--figure's raw latencies": p.with_suffix(".npz")}


def figure_path(text: str) -> Path:
    """The file ``--figure TEXT`` names (a directory means ``TEXT/latency.png``), checked before the run.

    A file's folder must exist, as for every other file option (:func:`cbfverify.output.check_figure_path`);
    a directory is created if missing, as every directory option is.
    """
    if not text:
        raise InvalidArgument("--figure '': empty path")
    if _is_dir_form(text):
        return check_output_dir(Path(text), "--figure") / "latency.png"
    p = Path(text)
    if p.suffix.lower() not in FIGURE_SUFFIXES:
        raise InvalidArgument(f"--figure {text!r}: give a file ending in {', '.join(FIGURE_SUFFIXES)}, or a directory")
    checked = check_figure_path(p, "--figure")
    check_output_path(p.with_suffix(".npz"), "--figure (raw latencies)", stdout=False)
    return checked


def _config(args: argparse.Namespace) -> bench.BenchConfig:
    """The :class:`cbfverify.bench.BenchConfig` of Fig. 4's comparison (its sizes and methods validated)."""
    calls = args.calls or (QUICK_CALLS if args.quick else 1000)
    batches = args.batches or (QUICK_BATCHES if args.quick else 200)
    min_s = args.min_seconds if args.min_seconds is not None else (0.3 if args.quick else 1.0)
    return bench.BenchConfig(calls=calls, batches=batches, seed=args.seed,
                             methods=tuple(args.methods) if args.methods else None, params=params_from(args),
                             sides=args.sides, min_seconds=min_s)


def run(args: argparse.Namespace) -> int:
    if args.obstacles:
        refuse_changed(args, _NOT_WITH_OBSTACLES, "--obstacles times the several-obstacle filter on random scenes")
        refuse_repeated("--obstacles", args.obstacles)
    # The configuration first (a size above its limit, a method listed twice), before any output
    # path is checked or a --figure directory created.
    cfg = None if args.obstacles else _config(args)
    # Every output path is checked before the run, and no two outputs may be one file: the figure
    # is written after the JSON and would replace it without a word (and the .npz beside it too).
    # (`is not None`: an empty path is refused, not taken for "no file".)
    json_path = check_output_path(args.json, "--json") if args.json is not None else None
    if args.figure is not None:
        check_distinct_files({"--json": json_path, **figure_files(args.figure)})
    fig_path = figure_path(args.figure) if args.figure is not None else None
    if cfg is None:
        return _run_obstacles(args, json_path)
    try:
        result = bench.run_bench(cfg, progress=Progress(enabled=False if args.no_progress else None),
                                 announce=lambda text: print(text, file=sys.stderr, flush=True))
    except Interrupted as stop:
        result = stop.partial
    out = sys.stderr if args.json == "-" else sys.stdout
    text = json.dumps(result.to_dict(), indent=2, allow_nan=False) + "\n"
    if result.interrupted:
        # Ctrl-C or SIGTERM during the timing: the methods that finished, to --json (atomically); no figure.
        if args.json:
            write_text(json_path if json_path is not None else "-", text, option="--json")
        print(result.table(), file=out)
        done = [m.id for m in result.methods if m.skipped is None]
        print(f"cbfverify bench: interrupted; methods finished: {', '.join(done) or 'none'}"
              + (f"; written to {json_path or 'stdout'}" if args.json else ""), file=sys.stderr)
        return ExitStatus.INTERRUPTED
    if json_path is not None:
        write_text(json_path, text, option="--json")
        print(f"JSON: {json_path}", file=sys.stderr)
    if fig_path is not None:
        path = bench.plot_latency(result, fig_path, option="--figure")
        print(f"figure: {path} (raw latencies: {path.with_suffix('.npz')})", file=sys.stderr)
    print(result.table(), file=out)
    print(f"states: {result.states.get('halfspace_active_fraction', 0):.0%} with (15) active, "
          f"{result.states.get('norm_bound_active_fraction', 0):.0%} with the norm bound of (17) active; "
          f"{result.states.get('polygon')}; total {result.seconds:.1f} s", file=out)
    for m in result.methods:
        if m.skipped:
            print(f"note: {m.id} skipped: {m.skipped}", file=sys.stderr)
    if args.json == "-":
        write_text("-", text)
    return ExitStatus.OK


def _run_obstacles(args: argparse.Namespace, json_path: Path | None) -> int:
    from cbfverify.multi_bench import multi_bench, multi_bench_table

    n, qp, rep = (5_000, 100, 3) if args.quick else (50_000, 300, 5)
    rows = multi_bench(tuple(args.obstacles), n=n, qp_states=qp, repeat=rep, seed=args.seed, params=params_from(args),
                       announce=None if args.no_progress else lambda s: print(s, file=sys.stderr, flush=True))
    print(multi_bench_table(rows), file=sys.stderr if args.json == "-" else sys.stdout)
    if args.json:
        doc = {"rows": [r.to_dict() for r in rows], "machine": bench.machine_info()}
        write_text(json_path if json_path is not None else "-",
                   json.dumps(doc, indent=2, default=str, allow_nan=False) + "\n", option="--json")
        if json_path is not None:
            print(f"JSON: {json_path}", file=sys.stderr)
    return ExitStatus.OK
