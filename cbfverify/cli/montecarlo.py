"""``cbfverify montecarlo``: the Monte Carlo experiment of Section V (Table II, Figures 1-3, attribution)."""

from __future__ import annotations

import argparse
import json
import sys
import tempfile
from pathlib import Path

from cbfverify import montecarlo as mc
from cbfverify.cli._common import (
    ExitStatus,
    add_params_options,
    changed_options,
    finite_float,
    nonneg_int,
    params_from,
    path_text,
    positive_int,
    remember_defaults,
)
from cbfverify.cli._distributed import add_distributed_options, executor_from, report_reuse
from cbfverify.errors import InvalidArgument
from cbfverify.interrupts import Interrupted
from cbfverify.output import (
    atomic_path,
    check_distinct_files,
    check_output_dir,
    check_output_path,
    discard_empty_dir,
    write_text,
)
from cbfverify.progress import Progress


def _margins() -> tuple[str, ...]:
    from cbfverify.sampled_data import MARGINS

    return MARGINS


#: The files ``--figures DIR`` holds afterwards, by mode: Table II's Figures 1-3
#: (:func:`cbfverify.montecarlo.figures.plot_figures`) and the several-obstacle trajectories
#: (:func:`~cbfverify.montecarlo.figures.plot_field`). Known before the run, so that a --json or --csv
#: path among them is refused then (the figures are written last and would replace it);
#: tests/test_montecarlo.py checks them against the files the two functions write.
FIGURE_FILES: tuple[str, ...] = (*(f"fig{i}_{name}.{ext}" for i, name in ((1, "trajectories"), (2, "control_norms"),
                                                                        (3, "barrier")) for ext in ("png", "svg")),
                                 "fig1_3_showcase.npz")
FIELD_FIGURE_FILES: tuple[str, ...] = ("field_trajectories.png", "field_trajectories.svg", "field_trajectories.npz")

#: Options that mean something for Table II's single obstacle only: argparse dest -> option.
_TABLE_II_ONLY: dict[str, str] = {"readings": "--readings", "obstacle_center": "--obstacle-center",
                                  "obstacle_radius": "--obstacle-radius"}


def add_parser(sub: argparse._SubParsersAction) -> None:  # type: ignore[type-arg]
    p = sub.add_parser(
        "montecarlo",
        help="Monte Carlo reproduction of Table II with confidence intervals and failure attribution",
        description="Run the randomized experiment of Section V-C: the saturated PD controller and the "
        "saturate-then-project filter (and any further row) on the same trials, 95% Wilson intervals on the "
        "collision rates, the mean intervention, a primary cause for every filter collision, and Figures 1-3 "
        "of the showcase. Exit status 0 when Table II's rates (69.44%, 0.39%) are compatible with ours under the "
        "chosen reading (Newcombe's interval for the difference against the paper's 10,000 trials, "
        "docs/montecarlo.md; not merely inside our 95% interval, which narrows as the trials grow), 1 when not "
        "(0, 'not judged', off the paper's setting: other parameters, gains, dt, horizon or boxes), 2 on bad "
        "usage or an unusable output path (checked before the run), "
        "130 when interrupted (Ctrl-C, SIGTERM: the rows and readings that finished are written to --json and "
        "--csv, marked \"interrupted\": true and by an interrupted column; no figures; with --scene or "
        "--random-obstacles nothing is written and previous files stay, docs/interrupts.md).",
    )
    d = mc.Protocol()
    p.add_argument("--trials", type=positive_int, default=mc.DEFAULT_TRIALS,
                   help=f"randomized trials (default {mc.DEFAULT_TRIALS:,})")
    p.add_argument("--seed", type=nonneg_int, default=0, help="seed of the trial draw (default 0)")
    p.add_argument("--json", metavar="PATH", type=path_text, help="write the JSON summary here ('-': standard output)")
    p.add_argument("--csv", metavar="PATH", type=path_text, help="write one row per trial here ('-': standard output)")
    p.add_argument("--figures", metavar="DIR", type=path_text,
                   help="write Figures 1-3 (PNG, SVG, .npz: " + ", ".join(FIGURE_FILES) + "; with --scene or "
                   "--random-obstacles " + ", ".join(FIELD_FIGURE_FILES) + ") into DIR (created if missing); "
                   "--json and --csv must be other files")
    p.add_argument("--integrator", choices=mc.INTEGRATORS, default=d.integrator,
                   help=f"integrator of (1) (default {d.integrator}, Section V-A)")
    p.add_argument("--goal", choices=sorted(mc.GOAL_READINGS), default=d.goal,
                   help=f"reading of 'p_g in [3, 7]' (default {d.goal}: gx in [3,7], gy in [-2,2])")
    p.add_argument("--collision", choices=mc.COLLISIONS, default=d.collision,
                   help=f"h < 0 at a sample or anywhere between samples (default {d.collision})")
    p.add_argument("--clip", action="store_true", help="apply u* clipped to U_max instead of u*")
    p.add_argument("--readings", choices=("none", "one", "full"), default="one",
                   help="also run the other readings: one at a time (default), every combination, or none "
                   "(Table II only: refused with --scene / --random-obstacles)")
    p.add_argument("--no-attribution", action="store_true", help="skip the per-trial failure attribution")
    p.add_argument("--sampled-data", action="store_true",
                   help="add the sampled-data-safe filter (cbfverify.sampled_data) as a further row")
    margins = _margins()
    p.add_argument("--sampled-data-method", metavar="METHOD", choices=margins,
                   help="its margin method (with --sampled-data): one of " + ", ".join(margins)
                   + " (default exact for Table II's obstacle, one-step with --scene / --random-obstacles)")
    p.add_argument("--dt", type=finite_float, default=d.dt, help=f"time step [s] (default {d.dt})")
    p.add_argument("--horizon", type=finite_float, default=d.horizon, help=f"horizon [s] (default {d.horizon})")
    p.add_argument("--kp", type=finite_float, default=d.kp, help=f"PD gain kp (default {d.kp})")
    p.add_argument("--kd", type=finite_float, default=d.kd, help=f"PD gain kd (default {d.kd})")
    p.add_argument("--no-progress", action="store_true", help="no progress bar on stderr")
    add_params_options(p)
    # Several obstacles (issue 18): the closed loop over a scene, cbfverify.montecarlo.multi.
    field = p.add_mutually_exclusive_group()
    field.add_argument("--scene", metavar="FILE.json", type=path_text,
                       help="run the several-obstacle closed loop over this scene ({\"obstacles\": [{\"center\": "
                       "[x, y], \"radius\": r}, ...]}, docs/schema/scene.schema.json) instead of Table II: rows "
                       "nominal, sequential, exact, exact-norm (and sampled-data with --sampled-data); collision "
                       "and stall rates, infeasibility events, "
                       "the cause of every collision; --figures draws the trajectories over the field; runs in "
                       "chunks, so --scheduler, --workers and --checkpoint apply; --readings, --obstacle-center "
                       "and --obstacle-radius do not (refused). Exit 0 after a run, 2 on bad input (e.g. a "
                       "scene covering the start box), 130 when interrupted, with nothing written")
    field.add_argument("--random-obstacles", type=positive_int, metavar="K",
                       help="as --scene, over K non-overlapping random obstacles drawn with --seed")
    add_distributed_options(p)
    p.set_defaults(func=run)
    # run() refuses another value of the Table II-only options with a field (the several-obstacle
    # study would ignore it silently).
    remember_defaults(p, tuple(_TABLE_II_ONLY))


def _check_field_options(args: argparse.Namespace) -> None:
    """Refuse, before any work, the options a ``--scene`` / ``--random-obstacles`` run would ignore.

    Only a value other than the parser's default is detectable (and matters): the study over a
    scene runs the one reading given by --integrator, --goal, --collision, --clip, and takes its
    obstacles from the scene.

    Raises
    ------
    InvalidArgument
        ``--readings``, ``--obstacle-center`` or ``--obstacle-radius`` given another value.
    """
    given: list[str] = []
    for dest in changed_options(args, tuple(_TABLE_II_ONLY)):
        value = getattr(args, dest)
        shown = " ".join(f"{x:g}" for x in value) if isinstance(value, list) else (
            f"{value:g}" if isinstance(value, float) else str(value))
        given.append(f"{_TABLE_II_ONLY[dest]} {shown}")
    if given:
        field = "--scene" if args.scene else "--random-obstacles"
        raise InvalidArgument(f"{', '.join(given)}: not used with {field} (the several-obstacle study runs one "
                              "reading, the one of --integrator/--goal/--collision/--clip, and takes its obstacles "
                              "from the scene or the random field); drop "
                              + ("it" if len(given) == 1 else "them"))


def _write_csv(exp: mc.Experiment, path: Path | None) -> None:
    """The per-trial CSV, atomically; ``None``: to standard output."""
    if path is not None:
        with atomic_path(path, option="--csv") as tmp:
            mc.write_csv(exp, tmp)
        return
    with tempfile.TemporaryDirectory() as d:
        tmp = Path(d) / "trials.csv"
        mc.write_csv(exp, tmp)
        write_text("-", tmp.read_text())


def _figure_outputs(args: argparse.Namespace) -> dict[str, Path]:
    """The paths ``--figures DIR`` writes in the run's mode, and ``DIR`` itself, by a label for messages."""
    if not args.figures:  # none, or '' (refused by check_output_dir)
        return {}
    folder = Path(args.figures)
    names = FIELD_FIGURE_FILES if args.scene or args.random_obstacles else FIGURE_FILES
    return {"--figures": folder, **{f"--figures ({name})": folder / name for name in names}}


def run(args: argparse.Namespace) -> int:
    # Every output path is checked before the (possibly long) run.
    if args.json == "-" and args.csv == "-":
        raise InvalidArgument("--json - and --csv - cannot both write to standard output")
    if args.scene or args.random_obstacles:
        _check_field_options(args)
    # (`is not None`: an empty path is refused, not taken for "no file".)
    json_path = check_output_path(args.json, "--json") if args.json is not None else None
    csv_path = check_output_path(args.csv, "--csv") if args.csv is not None else None
    # No two outputs may be one file: the CSV is written after the JSON and the figures after both,
    # each would replace the earlier without a word; nor the --scene file, which they would overwrite.
    # Before the --figures directory is created, which a refused run must not leave behind.
    check_distinct_files({"--json": json_path, "--csv": csv_path, **_figure_outputs(args)},
                         {"--scene": Path(args.scene)} if args.scene else None)
    existed = args.figures is None or Path(args.figures).exists()
    fig_dir = check_output_dir(args.figures, "--figures") if args.figures is not None else None
    status = None
    try:
        status = _run_checked(args, json_path, csv_path, fig_dir)
        return status
    finally:
        if status != ExitStatus.OK:
            # A refused or failed run leaves no empty --figures directory of its own behind.
            discard_empty_dir(fig_dir, existed)


def _run_checked(args: argparse.Namespace, json_path: Path | None, csv_path: Path | None,
                 fig_dir: Path | None) -> int:
    """The work of :func:`run` once every output path is checked; its exit status."""
    prot = mc.Protocol(params=params_from(args), kp=args.kp, kd=args.kd, dt=args.dt, horizon=args.horizon,
                       goal=args.goal, integrator=args.integrator, collision=args.collision, clip=args.clip)
    if args.sampled_data_method is not None and not args.sampled_data:
        raise InvalidArgument("--sampled-data-method needs --sampled-data (the row it chooses the margin of)")
    if args.scene or args.random_obstacles:
        return _run_field(args, prot, json_path, csv_path, fig_dir)
    extra = []
    if args.sampled_data:
        row = mc.sampled_data_row(prot.dt, args.sampled_data_method or "exact")
        if row is None:
            print("cbfverify montecarlo: error: --sampled-data needs cbfverify.sampled_data", file=sys.stderr)
            return ExitStatus.USAGE
        extra.append(row)
    progress = Progress(enabled=False if args.no_progress else None)
    with executor_from(args) as executor:
        try:
            exp, readings = mc.run_study(args.trials, args.seed, prot, readings=args.readings, extra_rows=extra,
                                         attribution=not args.no_attribution, progress=progress, executor=executor,
                                         per_trial=bool(args.csv))
        except Interrupted as stop:  # Ctrl-C, SIGTERM: what finished, marked interrupted, written below
            exp, readings = stop.partial
    refused = report_reuse(executor, "montecarlo")
    if refused is not None and not exp.interrupted:
        return refused
    doc = mc.experiment_json(exp, readings)
    text = json.dumps(doc, indent=2, allow_nan=False, default=str) + "\n"
    if exp.interrupted:
        return _interrupted(args, exp, readings, text, json_path, csv_path)
    # Files first: a reader that closes the pipe early (`| head`) must not cost them.
    if json_path is not None:
        write_text(json_path, text, option="--json")
        print(f"JSON: {json_path}", file=sys.stderr)
    if args.csv:
        _write_csv(exp, csv_path)
        if csv_path is not None:
            print(f"CSV: {csv_path}", file=sys.stderr)
    if fig_dir is not None:
        files = mc.plot_figures(mc.showcase(prot), fig_dir)
        print(f"figures: {', '.join(str(f) for f in files)}", file=sys.stderr)
    if args.json == "-":
        write_text("-", text)
    summary = mc.summary_text(exp, readings)
    # With a document on stdout the summary goes to stderr, so that stdout stays one document.
    print(summary, file=sys.stderr if "-" in (args.json, args.csv) else sys.stdout)
    # Off the paper's setting (table_II_compatible None: not judged) nothing was compared: 0.
    judged = readings[0].verdicts()["table_II_compatible"]
    return ExitStatus.FAILED if judged is False else ExitStatus.OK


def _interrupted(args: argparse.Namespace, exp: mc.Experiment, readings: list[mc.ReadingResult], text: str,
                 json_path: Path | None, csv_path: Path | None) -> int:
    """Ctrl-C or SIGTERM: the finished rows to the requested outputs (atomically), one line, status 130.

    The figures are not drawn (the showcase is more simulation). A second signal while the
    files are written stops the writing: ``atomic_path`` leaves the previous files as they were.
    """
    if json_path is not None:
        write_text(json_path, text, option="--json")
    if csv_path is not None:
        _write_csv(exp, csv_path)
    written = [str(p) for p in (json_path, csv_path) if p is not None]
    if "-" in (args.json, args.csv):
        if args.json == "-":
            write_text("-", text)
        else:
            _write_csv(exp, None)
        written.append("stdout")
    else:
        print(mc.summary_text(exp, readings))
    rows = ", ".join(exp.results) or "none"
    print(f"cbfverify montecarlo: interrupted; rows finished: {rows}; readings finished: {len(readings)}"
          + (f"; written to {', '.join(written)}" if written else ""), file=sys.stderr)
    return ExitStatus.INTERRUPTED


def _run_field(args: argparse.Namespace, prot: mc.Protocol, json_path: Path | None, csv_path: Path | None,
               fig_dir: Path | None) -> int:
    from cbfverify.montecarlo import field, multi
    from cbfverify.montecarlo.figures import plot_field
    from cbfverify.scene import load_scene

    if args.scene:
        scene, source = load_scene(args.scene), f"scene {args.scene}"
    else:
        scene, source = field.random_field(args.random_obstacles, args.seed), \
            f"random field, K={args.random_obstacles}, seed {args.seed}"
    sd = (multi.sampled_data_field_row(prot.dt, args.sampled_data_method or "one-step"),) if args.sampled_data else ()
    rows = multi.default_field_rows() + sd
    with executor_from(args) as executor:
        # each chunk draws its own trials (montecarlo.field.draw_field_block) on whichever worker runs it
        exp = multi.run_field_montecarlo(args.trials, args.seed, prot, scene, rows=rows,
                                         attribution=not args.no_attribution, source=source,
                                         progress=Progress(enabled=False if args.no_progress else None),
                                         executor=executor)
    refused = report_reuse(executor, "montecarlo")
    if refused is not None:
        return refused
    if args.json:
        text = json.dumps(multi.field_json(exp), indent=2, allow_nan=False, default=str) + "\n"
        write_text(json_path if json_path is not None else "-", text, option="--json")
        if json_path is not None:
            print(f"JSON: {json_path}", file=sys.stderr)
    if args.csv:
        if csv_path is not None:
            with atomic_path(csv_path, option="--csv") as tmp:
                multi.write_field_csv(exp, tmp)
            print(f"CSV: {csv_path}", file=sys.stderr)
        else:
            with tempfile.TemporaryDirectory() as d:
                tmp = Path(d) / "trials.csv"
                multi.write_field_csv(exp, tmp)
                write_text("-", tmp.read_text())
    if fig_dir is not None:
        files = plot_field(exp, fig_dir)
        print(f"figures: {', '.join(str(f) for f in files)}", file=sys.stderr)
    print(multi.field_summary_text(exp), file=sys.stderr if "-" in (args.json, args.csv) else sys.stdout)
    return ExitStatus.OK
