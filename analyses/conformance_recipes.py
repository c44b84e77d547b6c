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


def run(states: int, seed: int) -> list[dict[str, object]]:
    rows = []
    for label, (name, opts, flags) in RECIPES.items():
        tol = Tolerance.solver(float(opts["solver_tolerance"])) if "solver_tolerance" in opts else Tolerance()
        box = opts.get("input_box")
        problem = Problem("joint", input_box=box) if box else Problem()
        t = time.perf_counter()
        rep = check_filter(f"analyses.conformance_filters:{name}", states=states, seed=seed, tolerance=tol,
                           problem=problem, isolate=True, timeout=600)
        rows.append({"label": label, "flags": flags, "name": name, "verdict": rep.verdict,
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
    print(f"`cbfverify check analyses.conformance_filters:NAME --states {args.states} --seed {args.seed} FLAGS`\n")
    print("| NAME | FLAGS | verdict | classification | judged | failing (ordinary / extreme) | most failures in | s |")
    print("|---|---|---|---|---:|---:|---|---:|")
    for r in rows:
        print(f"| `{r['name']}` | `{r['flags']}` | {r['verdict']} | {r['classification']} | {r['judged']:,} | "
              f"{r['failing']:,} ({r['ordinary']:,} / {r['extreme']:,}) | {r['where']} | {r['seconds']:.0f} |")


if __name__ == "__main__":
    main()
