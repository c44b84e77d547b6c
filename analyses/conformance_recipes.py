"""What `cbfverify check` finds on each qpsolvers filter of analyses/conformance_filters.py.

    .venv/bin/python analyses/conformance_recipes.py [--states N] [--seed S]

Prints a Markdown table (the one in docs/conformance.md): verdict, classification, states judged
and failing, worst absolute and relative errors, seconds. Each row is one `check_filter` run with the
filter isolated in a child process, as `cbfverify check` runs it; nothing is copied in.
"""

from __future__ import annotations

import argparse
import importlib.util
import sys
import time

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


def run(states: int, seed: int) -> list[dict[str, object]]:
    rows = []
    recipes = {k: ("analyses.conformance_filters", *v) for k, v in RECIPES.items()}
    if importlib.util.find_spec("cbfpy") is not None:
        recipes.update({k: ("analyses.conformance_cbfpy", *v) for k, v in CBFPY.items()})
    for label, (module, name, opts, flags) in recipes.items():
        tol = Tolerance.solver(float(opts["solver_tolerance"])) if "solver_tolerance" in opts else Tolerance()
        box = opts.get("input_box")
        problem = Problem("qp" if opts.get("qp") else "joint", input_box=box) if box else Problem()
        t = time.perf_counter()
        rep = check_filter(f"{module}:{name}", states=states, seed=seed, tolerance=tol,
                           problem=problem, isolate=True, timeout=600)
        rows.append({"label": label, "flags": flags, "name": f"{module.split('.')[-1]}:{name}", "verdict": rep.verdict,
                     "classification": rep.classification or "", "judged": rep.states_checked,
                     "failing": rep.failures, "abs": rep.worst_abs_error, "rel": rep.worst_rel_error,
                     "ordinary": rep.failure_classes.get("ordinary", 0),
                     "extreme": rep.failure_classes.get("extreme", 0),
                     "where": ", ".join(f"{s.stratum} {s.failures}" for s in sorted(
                         rep.per_stratum, key=lambda s: -s.failures)[:3] if s.failures),
                     "seconds": time.perf_counter() - t})
    return rows


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--states", type=int, default=20_000)
    ap.add_argument("--seed", type=int, default=0)
    args = ap.parse_args()
    if importlib.util.find_spec("qpsolvers") is None:
        sys.exit("qpsolvers is not installed: pip install -e '.[test]'")
    rows = run(args.states, args.seed)
    print(f"`cbfverify check analyses.MODULE:NAME --states {args.states} --seed {args.seed} FLAGS`\n")
    print("| NAME | FLAGS | verdict | classification | judged | failing (ordinary / extreme) | most failures in | s |")
    print("|---|---|---|---|---:|---:|---|---:|")
    for r in rows:
        print(f"| `{r['name']}` | `{r['flags']}` | {r['verdict']} | {r['classification']} | {r['judged']:,} | "
              f"{r['failing']:,} ({r['ordinary']:,} / {r['extreme']:,}) | {r['where']} | {r['seconds']:.0f} |")


if __name__ == "__main__":
    main()
