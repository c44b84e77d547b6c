"""What `cbfverify check` finds on each qpsolvers filter of analyses/conformance_filters.py.

    .venv/bin/python analyses/conformance_recipes.py [--states N] [--seed S] [--only MODULE]

The cbfpy and cbfjax rows (analyses/conformance_cbfpy.py, analyses/conformance_cbfjax.py) are added
where those libraries are installed; ``--only conformance_cbfjax`` runs one module's rows.

Prints a Markdown table (the one in docs/conformance.md): verdict, classification, states judged
and failing, worst absolute and relative errors, seconds. Each row is one `check_filter` run with the
filter isolated in a child process, as `cbfverify check` runs it; nothing is copied in.
"""

from __future__ import annotations

import argparse
import importlib.util
import sys
import time

from cbfverify import FilterParams
from cbfverify.conformance import Problem, Tolerance, check_filter

sys.path.insert(0, ".")
from analyses.conformance_filters import RECIPES  # noqa: E402

#: cbfpy recipes (analyses/conformance_cbfpy.py), run only where cbfpy is installed.
CBFPY = {
    "cbfpy_hard box qp @1e-6": ("cbfpy_hard", {"solver_tolerance": 1e-6, "input_box": (2.0, 2.0), "qp": True},
                                "--problem qp --input-box 2 2 --solver-tolerance 1e-6"),
    "cbfpy_default box qp @1e-3": ("cbfpy_default", {"solver_tolerance": 1e-3, "input_box": (2.0, 2.0), "qp": True},
                                   "--problem qp --input-box 2 2 --solver-tolerance 1e-3"),
}

#: cbfjax recipes (analyses/conformance_cbfjax.py), run only where cbfjax is installed. cbfjax's
#: closed-form filter has no input limit: ``u_max = 1e150`` (the largest decade whose square the
#: reference can form) makes the paper's saturation irrelevant at ordinary magnitudes; the default
#: problem is listed too, as the first thing a user would run.
CBFJAX = {
    "cbfjax_cf qp u_max 1e150": ("cbfjax_cf", {"qp": True, "u_max": 1e150}, "--problem qp --u-max 1e150"),
    "cbfjax_cf paper": ("cbfjax_cf", {}, ""),
    "cbfjax_qp_box box qp @1e-5": ("cbfjax_qp_box", {"solver_tolerance": 1e-5, "input_box": (2.0, 2.0), "qp": True},
                                   "--problem qp --input-box 2 2 --solver-tolerance 1e-5"),
    "cbfjax_qp_box box qp @1e-2": ("cbfjax_qp_box", {"solver_tolerance": 1e-2, "input_box": (2.0, 2.0), "qp": True},
                                   "--problem qp --input-box 2 2 --solver-tolerance 1e-2"),
    "cbfjax_qp_box_slacked box qp @1e-5": ("cbfjax_qp_box_slacked",
                                           {"solver_tolerance": 1e-5, "input_box": (2.0, 2.0), "qp": True},
                                           "--problem qp --input-box 2 2 --solver-tolerance 1e-5"),
}


def run(states: int, seed: int, only: str | None = None) -> list[dict[str, object]]:
    rows = []
    recipes = {k: ("analyses.conformance_filters", *v) for k, v in RECIPES.items()}
    if importlib.util.find_spec("cbfpy") is not None:
        recipes.update({k: ("analyses.conformance_cbfpy", *v) for k, v in CBFPY.items()})
    if importlib.util.find_spec("cbfjax") is not None:
        recipes.update({k: ("analyses.conformance_cbfjax", *v) for k, v in CBFJAX.items()})
    if only is not None:
        recipes = {k: v for k, v in recipes.items() if v[0].split(".")[-1] == only}
    for label, (module, name, opts, flags) in recipes.items():
        tol = Tolerance.solver(float(opts["solver_tolerance"])) if "solver_tolerance" in opts else Tolerance()
        box = opts.get("input_box")
        qp = "qp" if opts.get("qp") else None
        problem = Problem(qp or "joint", input_box=box) if box else Problem(qp or "paper")
        prm = FilterParams(u_max=float(opts["u_max"])) if "u_max" in opts else None  # type: ignore[arg-type]
        t = time.perf_counter()
        rep = check_filter(f"{module}:{name}", prm, states=states, seed=seed, tolerance=tol,
                           problem=problem, isolate=True, timeout=600)
        rows.append({"label": label, "flags": flags, "name": f"{module.split('.')[-1]}:{name}", "verdict": rep.verdict,
                     "classification": rep.classification or "", "judged": rep.states_checked,
                     "failing": rep.failures, "abs": rep.worst_abs_error, "rel": rep.worst_rel_error,
                     "ordinary": rep.failure_classes.get("ordinary", 0),
                     "extreme": rep.failure_classes.get("extreme", 0),
                     "where": ", ".join(f"{s.stratum} {s.failures}" for s in sorted(
                         rep.per_stratum, key=lambda s: -s.failures)[:3] if s.failures),
                     "flush_to_zero": rep.flush_to_zero, "seconds": time.perf_counter() - t})
    return rows


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--states", type=int, default=20_000)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--only", default=None, help="run only this module's rows (e.g. conformance_cbfjax)")
    args = ap.parse_args()
    if importlib.util.find_spec("qpsolvers") is None:
        sys.exit("qpsolvers is not installed: pip install -e '.[test]'")
    rows = run(args.states, args.seed, args.only)
    print(f"`cbfverify check analyses.MODULE:NAME --states {args.states} --seed {args.seed} FLAGS`\n")
    print("| NAME | FLAGS | verdict | classification | judged | failing (ordinary / extreme) | most failures in | s |")
    print("|---|---|---|---|---:|---:|---|---:|")
    for r in rows:
        print(f"| `{r['name']}` | `{r['flags']}` | {r['verdict']} | {r['classification']} | {r['judged']:,} | "
              f"{r['failing']:,} ({r['ordinary']:,} / {r['extreme']:,}) | {r['where']} | {r['seconds']:.0f} |")
    ftz = [r["name"] for r in rows if r["flush_to_zero"]]
    print(f"\nflush-to-zero detected after a call in: {', '.join(ftz) if ftz else 'none'}")


if __name__ == "__main__":
    main()
