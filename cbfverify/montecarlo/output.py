"""The outputs of ``cbfverify montecarlo``: the JSON document, the per-trial CSV and the text summary."""

from __future__ import annotations

import csv
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np

from cbfverify.claims import jsonable
from cbfverify.errors import InvalidArgument
from cbfverify.montecarlo.attribution import CAUSES
from cbfverify.montecarlo.experiment import PAPER, Experiment, ReadingResult
from cbfverify.montecarlo.statistics import INTERVENTION_READINGS, rate

__all__ = ["experiment_json", "summary_text", "write_csv"]


def experiment_json(exp: Experiment, readings: Sequence[ReadingResult] = (), *, examples: int = 5) -> dict[str, Any]:
    """The JSON document of ``cbfverify montecarlo --json``.

    ``{"protocol", "rates": {row: {"collisions", "rate", "ci95"}}, "attribution": {cause: count},
    "mean_intervention", "readings": [...]}`` plus ``trials``, ``seed``, ``causes`` (the cause
    list with descriptions, in precedence order), ``attribution_all`` (counts of every
    applicable cause), ``attribution_examples``, ``interventions`` (every reading), ``trial_chunk``,
    ``functions`` (row -> what it ran, :func:`cbfverify.chunks.callable_key`), ``max_norm`` (row
    -> largest ``||u||`` applied), ``starts_outside_S2`` and
    ``collisions_outside_S2`` (row -> collisions from those starts).

    ``"interrupted"``: ``true`` when the run was stopped (Ctrl-C, SIGTERM); then ``rates`` holds
    the rows that finished (each over every trial), ``readings`` the readings that finished,
    ``finished`` says which, and the mean intervention is ``null`` without the filter row.

    ``attribution``, ``attribution_all`` and ``attribution_examples`` are ``null`` when the
    attribution did not run (``exp.attributed`` false: ``--no-attribution``, or interrupted before
    it finished), so that a skipped attribution is not read as "no cause applied".
    """
    have_filter = "filter" in exp.results
    mi = exp.intervention("nominal", "all") if have_filter else None
    by_cause: dict[str, list[dict[str, Any]]] = {}
    for a in exp.attributions:
        lst = by_cause.setdefault(a.primary, [])
        if len(lst) < examples:
            lst.append({"trial": a.trial, "causes": list(a.causes), **a.facts})
    return jsonable({
        "protocol": exp.protocol.to_dict(),
        "trials": len(exp.trials),
        "seed": exp.trials.seed,
        "trial_chunk": exp.trials.chunk,
        "rates": {k: rate(v).to_dict() for k, v in exp.results.items()},
        # what each row ran (a partial with its arguments: the sampled-data row's dt and method)
        "functions": {k: v.function for k, v in exp.results.items()},
        # the largest ||u|| each row applied, and the starts outside S2 (counted in the chunks)
        "max_norm": {k: v.max_norm for k, v in exp.results.items()},
        "starts_outside_S2": next((v.starts_outside_s2 for v in exp.results.values()), None),
        "collisions_outside_S2": {k: v.collisions_outside_s2 for k, v in exp.results.items()},
        # null, not zero counts, when the attribution did not run (the collisions have no cause then)
        "attribution": exp.attribution_counts() if exp.attributed else None,
        "attribution_all": exp.applicable_counts() if exp.attributed else None,
        "causes": [{"id": c, "description": d} for c, d in CAUSES.items()],
        "attribution_examples": by_cause if exp.attributed else None,
        # undefined statistics (one successful trial: no interval) are null, as in "interventions"
        "mean_intervention": mi.to_dict()["mean"] if mi is not None else None,
        "mean_intervention_ci95": mi.to_dict()["ci95"] if mi is not None else None,
        "mean_intervention_reading": "||u - u_nom|| over every step of every successful filter trial",
        "interventions": [exp.intervention(r, s).to_dict() for r, s in INTERVENTION_READINGS] if have_filter else [],
        "paper": PAPER,
        "readings": [r.to_dict() for r in readings],
        "seconds": exp.seconds,
        "interrupted": exp.interrupted,
        **({"finished": {"rows": list(exp.results), "readings": [r.protocol.label() for r in readings]}}
           if exp.interrupted else {}),
    })


def write_csv(exp: Experiment, path: str | Path) -> None:
    """One row per trial: initial condition, goal, collisions and min h of every row, the filter's cause.

    Needs the rows' per-trial outcomes (``run_study(..., per_trial=True)``, what ``cbfverify
    montecarlo --csv`` asks for); the initial conditions are redrawn chunk by chunk from the
    plan (:meth:`TrialPlan.block`), so only one chunk of them is in memory at a time.

    An interrupted run (``exp.interrupted``) has a last column ``interrupted``, 1 on every line,
    and the cells of the rows that did not finish empty: a CSV reader sees the mark on any line.
    """
    missing = [k for k, v in exp.results.items() if v.collided is None or v.min_h_trials is None]
    if missing:
        raise InvalidArgument(f"write_csv needs the per-trial outcomes of every row, missing for {missing}: run "
                              "the study with per_trial=True (cbfverify montecarlo --csv does)")
    causes = {a.trial: a for a in exp.attributions}
    names = list(exp.results)
    plan = exp.trials
    head = ["trial", "px0", "py0", "vx0", "vy0", "gx", "gy", "collided_nominal", "collided_filter",
            "min_h_filter", "cause", "causes"]
    extra = [n for n in names if n not in ("nominal", "filter")]
    head += ["min_h_nominal"] + [f"collided_{n}" for n in extra] + [f"min_h_{n}" for n in extra]
    if exp.interrupted:
        head.append("interrupted")

    def floats(x: Any) -> list[str]:
        # Column-wise (tolist gives Python floats): ~4x faster than per-cell numpy scalars, the same
        # text (repr, the shortest round-trip form), so that a large partial CSV is written quickly.
        return list(map(repr, np.asarray(x, dtype=np.float64).tolist()))

    with Path(path).open("w", newline="") as fh:
        w = csv.writer(fh)
        w.writerow(head)
        for b in range(plan.n_chunks):
            start, m = plan.bounds(b)
            t = plan.block(b, exp.protocol)
            sl = slice(start, start + m)
            blank = [""] * m

            def flags(name: str, sl: slice = sl, blank: list[str] = blank) -> list[Any]:
                res = exp.results.get(name)
                return blank if res is None or res.collided is None else res.collided[sl].astype(np.int64).tolist()

            def minh(name: str, sl: slice = sl, blank: list[str] = blank) -> list[str]:
                res = exp.results.get(name)
                return blank if res is None or res.min_h_trials is None else floats(res.min_h_trials[sl])

            ids = range(start, start + m)
            cols: list[list[Any]] = [list(ids), *(floats(c) for c in (*t.p0.T, *t.v0.T, *t.goal.T)),
                                     flags("nominal"), flags("filter"), minh("filter"),
                                     [causes[i].primary if i in causes else "" for i in ids],
                                     [";".join(causes[i].causes) if i in causes else "" for i in ids],
                                     minh("nominal")]
            cols += [flags(x) for x in extra] + [minh(x) for x in extra]
            if exp.interrupted:
                cols.append([1] * m)
            w.writerows(zip(*cols, strict=True))


def _verdict_word(compatible: bool | None) -> str:
    """``yes`` / ``no``, or ``undecided`` where the JSON has ``null`` (too few successful trials for the test).

    (Off the paper's setting every comparison is ``null`` and the line says "not judged" instead.)
    """
    return "undecided" if compatible is None else ("yes" if compatible else "no")


def summary_text(exp: Experiment, readings: Sequence[ReadingResult] = ()) -> str:
    """A plain-text summary: Table II with intervals, the mean intervention, causes, and every reading."""
    lines = [f"Monte Carlo, {len(exp.trials):,} trials, seed {exp.trials.seed}, reading {exp.protocol.label()}",
             f"{'row':16s} {'collisions':>10s} {'rate':>8s}  95% Wilson interval"]
    for name, res in exp.results.items():
        r = rate(res)
        lines.append(f"{name:16s} {r.collisions:10d} {100 * r.rate:7.2f}%  [{100 * r.ci95[0]:.2f}%, "
                     f"{100 * r.ci95[1]:.2f}%]")
    lines.append("paper (Table II): nominal 69.44%, filter 0.39% (of 10,000 trials)")
    if exp.interrupted:
        lines.append(f"INTERRUPTED: the rows that finished ({', '.join(exp.results) or 'none'}) and "
                     f"{len(readings)} reading(s)")
    if "filter" not in exp.results:
        return "\n".join(lines)
    if readings:
        # The verdict's test: each rate against the paper's as two estimates (readings[0] is exp's reading).
        for t in readings[0].rate_tests().values():
            lines.append("  " + t.statement)
    for ref, steps in INTERVENTION_READINGS:
        m = exp.intervention(ref, steps)
        lines.append(f"mean intervention {m.reading:18s} {m.text()}"
                     + ("   <- paper's definition (1.21)" if (ref, steps) == ("nominal", "all") else ""))
    mt = readings[0].mean_tests().get("nominal/all") if readings else None
    if mt is not None:
        lines.append("  " + mt.statement)
    if not exp.attributed:
        lines.append("failure attribution: not run"
                     + (" (attribution=False / --no-attribution, or interrupted before it finished)" if exp.interrupted
                        else " (attribution=False / --no-attribution)")
                     + f"; the filter's {exp.rate('filter').collisions} collision(s) have no cause assigned")
    elif exp.attributions:
        counts = {k: v for k, v in exp.attribution_counts().items() if v}
        lines.append("primary causes of the filter's collisions: " + ", ".join(f"{k} {v}" for k, v in counts.items()))
        allc = {k: v for k, v in exp.applicable_counts().items() if v}
        lines.append("causes that apply (a collision may have several): "
                     + ", ".join(f"{k} {v}" for k, v in allc.items()))
    if readings:
        lines.append("readings (Table II / 1.21 for nominal/all compatible with the paper, two-sample: Newcombe at "
                     "97.5% per rate, family-wise 95%; Welch at 95%):")
        for rd in readings:
            v = rd.verdicts()
            nom, fil = rd.rates["nominal"], rd.rates["filter"]
            judged = (f"table-II {_verdict_word(v['table_II_compatible']):3s} "
                      f"1.21 {_verdict_word(v['intervention_compatible']['nominal/all'])}"
                      if v["not_judged"] is None else f"table-II and 1.21 not judged ({v['not_judged']})")
            lines.append(f"  {rd.protocol.label():42s} nominal {100 * nom.rate:6.2f}% filter {100 * fil.rate:5.2f}% "
                         + judged)
    return "\n".join(lines)
