"""One experiment (every row over one trial set, with attribution) and the readings of the protocol."""

from __future__ import annotations

import dataclasses
import functools
import math
import time
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any

from cbfverify.chunks import Chunk, Executor, plan_groups, run_chunks
from cbfverify.errors import InvalidArgument
from cbfverify.interrupts import Interrupted
from cbfverify.montecarlo.attribution import CAUSES, Attribution, attribute
from cbfverify.montecarlo.protocol import COLLISIONS, GOAL_READINGS, INTEGRATORS, Protocol, TrialPlan, TrialSet
from cbfverify.montecarlo.rows import _MODES, Row, default_rows
from cbfverify.montecarlo.simulate import RowSummary, run_plan_rows
from cbfverify.montecarlo.statistics import INTERVENTION_READINGS, MeanSummary, RateSummary, mean_intervention, rate
from cbfverify.progress import Progress
from cbfverify.stats import CONFIDENCE, TestResult, compare_means, compare_proportions

__all__ = ["PAPER", "TABLE_II_CONFIDENCE", "Experiment", "ReadingResult", "protocol_variants", "run_experiment",
           "run_readings"]


#: Table II is one claim with two rates: each is compared at 97.5 %, so that the claim as a whole
#: is judged at a family-wise 95 % (Bonferroni; "reproduced" needs both compatible).
TABLE_II_CONFIDENCE = 1 - (1 - CONFIDENCE) / 2

#: The figures the paper reports (Table II, Section V-C), as what we compare against.
#: ``decimals`` is the precision of the printed number: a value printed as 1.21 stands
#: for [1.205, 1.215], so it is *compatible* with an interval that meets that range.
PAPER: dict[str, dict[str, Any]] = {
    "nominal_rate": {"value": 0.6944, "collisions": 6944, "trials": 10_000, "decimals": 4},
    "filter_rate": {"value": 0.0039, "collisions": 39, "trials": 10_000, "decimals": 4},
    "mean_intervention": {"value": 1.21, "decimals": 2},
}


@dataclass(frozen=True, slots=True)
class Experiment:
    """One protocol reading run over one trial plan with every row, plus the filter's attribution.

    ``trials`` is the :class:`TrialPlan` (the trials themselves are drawn inside the chunks and
    redrawn where needed, :meth:`TrialPlan.take`); ``results`` the rows' :class:`RowSummary`.

    ``interrupted``: the run was stopped (Ctrl-C, SIGTERM); ``results`` holds the rows that
    finished (each over every trial), ``attributions`` is empty unless the attribution finished,
    and the readings after the one in progress are missing.

    ``attributed``: the failure attribution ran to the end over every collision of the attributed
    row. ``False`` with ``attribution=False`` (``--no-attribution``), without a row to attribute,
    or when the run was interrupted before the attribution finished; then ``attributions`` is
    empty although collisions may have occurred, and :func:`experiment_json` writes
    ``"attribution": null`` instead of zero counts a reader would take for "no cause applied".
    """

    protocol: Protocol
    trials: TrialPlan
    results: dict[str, RowSummary]
    attributions: tuple[Attribution, ...]
    seconds: float
    interrupted: bool = False
    attributed: bool = True

    def rate(self, row: str) -> RateSummary:
        """:func:`rate` of row ``row``."""
        return rate(self.results[row])

    def intervention(self, reference: str = "nominal", steps: str = "all", row: str = "filter") -> MeanSummary:
        """:func:`mean_intervention` of row ``row``."""
        return mean_intervention(self.results[row], reference, steps, self.protocol.n_steps)

    def attribution_counts(self) -> dict[str, int]:
        """Primary-cause counts over every cause id (zeros included)."""
        counts = {c: 0 for c in CAUSES}
        for a in self.attributions:
            counts[a.primary] += 1
        return counts

    def applicable_counts(self) -> dict[str, int]:
        """How many collisions each cause applies to (a collision counts under each of its causes)."""
        counts = {c: 0 for c in CAUSES}
        for a in self.attributions:
            for c in a.causes:
                counts[c] += 1
        return counts


def run_experiment(trials: TrialPlan | TrialSet, protocol: Protocol | None = None, rows: Sequence[Row] | None = None,
                   *, attribution: bool = True, progress: Progress | None = None,
                   executor: Executor | None = None, per_trial: bool = False) -> Experiment:
    """Run every row on the trials and attribute the collisions of the rows marked ``attribute``.

    ``trials``: a :class:`TrialPlan` (drawn chunk by chunk) or an explicit :class:`TrialSet`
    (:meth:`TrialPlan.of`). ``per_trial``: keep every trial's outcome (for :func:`write_csv`).
    Rows and attribution run in chunks on ``executor`` (default: in process).

    Raises
    ------
    cbfverify.interrupts.Interrupted
        On Ctrl-C or SIGTERM; ``partial`` is the :class:`Experiment` with the rows that
        finished and ``interrupted=True`` (no attribution unless it finished).
    """
    protocol = Protocol() if protocol is None else protocol
    plan = TrialPlan.of(trials) if isinstance(trials, TrialSet) else trials
    t0 = time.perf_counter()
    rows = default_rows() if rows is None else tuple(rows)
    to_attribute = [r for r in rows if r.attribute and _MODES.get(r.fn) == 1]
    try:
        results = run_plan_rows(plan, protocol, rows, progress=progress, executor=executor,
                                keep=[r.name for r in to_attribute], per_trial=per_trial)
    except Interrupted as stop:
        exp = Experiment(protocol, plan, stop.partial, (), time.perf_counter() - t0, interrupted=True,
                         attributed=False)
        raise Interrupted(exp, str(stop)) from None
    atts: list[Attribution] = []
    try:
        if attribution:
            for row in to_attribute:
                hit = results[row.name].collided_trials
                assert hit is not None  # kept: the row is in ``to_attribute``
                atts += _attribute_chunked(plan, protocol, hit, executor, progress)
    except KeyboardInterrupt:
        # Every row finished; a partial attribution would undercount some causes: none is kept.
        exp = Experiment(protocol, plan, results, (), time.perf_counter() - t0, interrupted=True, attributed=False)
        raise Interrupted(exp, "interrupted during the attribution") from None
    # Without a row to attribute nothing was attributed either: zero counts would read as "no cause".
    return Experiment(protocol, plan, results, tuple(atts), time.perf_counter() - t0,
                      attributed=attribution and bool(to_attribute))


#: Collisions attributed per chunk (each a continuous-time solve_ivp run and a zero-order-hold rerun).
ATTRIBUTION_CHUNK = 8


def _attribution_chunk(chunk: Chunk, *, plan: TrialPlan, protocol: Protocol, hit: tuple[int, ...]) -> dict[str, Any]:
    # runs on a worker: redraw the chunk's collided trials from their own chunks' seeds
    ids = hit[chunk.start:chunk.start + chunk.size]
    out = attribute(plan.take(ids, protocol), protocol, range(len(ids)), ids=ids)
    return {"attributions": [{"trial": a.trial, "primary": a.primary, "causes": list(a.causes), "facts": a.facts}
                             for a in out]}


def _attribute_chunked(plan: TrialPlan, protocol: Protocol, hit: Any, executor: Executor | None,
                       progress: Progress | None) -> list[Attribution]:
    """:func:`attribute` on the trials ``hit`` in chunks of :data:`ATTRIBUTION_CHUNK` collisions, in order."""
    idx = tuple(int(i) for i in hit)
    chunks = plan_groups(f"attribution-{protocol.label()}", {"": len(idx)}, ATTRIBUTION_CHUNK, plan.seed)
    run = run_chunks(functools.partial(_attribution_chunk, plan=plan, protocol=protocol, hit=idx), chunks,
                     executor=executor, key={"protocol": protocol.to_dict(), "collided": list(idx),
                                             "trials": plan.to_key()},
                     progress=progress, label="attribution")
    return [Attribution(d["trial"], d["primary"], tuple(d["causes"]), d["facts"])
            for r in run.results for d in r["attributions"]]


def protocol_variants(base: Protocol | None = None, *, full: bool = False,
                      intersample: bool = True) -> list[Protocol]:
    """The readings to compare: ``base`` first, then each open choice changed one at a time.

    ``full=True``: every combination (goal x integrator x collision x clip: 36 readings).
    ``intersample=False`` leaves out the readings that need ``cbfverify.intersample``.
    """
    base = Protocol() if base is None else base
    collisions = COLLISIONS if intersample else ("sample",)
    if full:
        out = [base.replace(goal=g, integrator=i, collision=c, clip=k)
               for g in GOAL_READINGS for i in INTEGRATORS for c in collisions for k in (False, True)]
        out.sort(key=lambda p: p != base)
        return out
    out = [base]
    out += [base.replace(goal=g) for g in GOAL_READINGS if g != base.goal]
    out += [base.replace(integrator=i) for i in INTEGRATORS if i != base.integrator]
    out += [base.replace(collision=c) for c in collisions if c != base.collision]
    out += [base.replace(clip=not base.clip)]
    return out


@dataclass(frozen=True, slots=True)
class ReadingResult:
    """Table II and the mean intervention under one reading, compared with the paper."""

    protocol: Protocol
    rates: dict[str, RateSummary]
    interventions: tuple[MeanSummary, ...]

    def rate_tests(self) -> dict[str, TestResult]:
        """Each Table II rate against the paper's count of 10,000 trials, as two estimates.

        Newcombe's interval for the difference (:func:`cbfverify.stats.compare_proportions`)
        at :data:`TABLE_II_CONFIDENCE` = 97.5 % per rate: Bonferroni over the two rates, so
        Table II as a whole is judged at a family-wise 95 %.
        """
        out = {}
        for row, key in (("nominal", "nominal_rate"), ("filter", "filter_rate")):
            r, ref = self.rates[row], PAPER[key]
            out[row] = compare_proportions(r.collisions, r.trials, int(ref["collisions"]), int(ref["trials"]),
                                           confidence=TABLE_II_CONFIDENCE, label=f"{row} rate")
        return out

    def mean_tests(self) -> dict[str, TestResult | None]:
        """Each mean-intervention reading against the paper's 1.21 (Welch; ``None`` where undefined).

        The paper reports neither a standard deviation nor a count: its standard deviation is
        assumed equal to ours, its count is its successful trials (10,000 - 39 = 9,961), and the
        printed 1.21 stands for [1.205, 1.215] (:func:`cbfverify.stats.compare_means`).
        """
        pi, pf = PAPER["mean_intervention"], PAPER["filter_rate"]
        n_paper = int(pf["trials"]) - int(pf["collisions"])
        out: dict[str, TestResult | None] = {}
        for m in self.interventions:
            if m.trials < 2 or m.sd is None or not (math.isfinite(m.mean) and math.isfinite(m.sd)):
                out[m.reading] = None
                continue
            out[m.reading] = compare_means(m.mean, m.sd, m.trials, float(pi["value"]), n_paper,
                                           ref_decimals=int(pi["decimals"]),
                                           label=f"mean intervention ({m.reading})")
        return out

    def verdicts(self) -> dict[str, Any]:
        """How each paper figure compares with this reading.

        ``*_inside``: the paper's figure meets *our* 95% interval (as if it had no error; kept
        for comparison). ``*_compatible``: the two-sample comparisons of :meth:`rate_tests` and
        :meth:`mean_tests`, which decide the verdicts (``table_II_compatible``).
        """
        nom, fil = self.rates["nominal"], self.rates["filter"]
        pn, pf, pi = PAPER["nominal_rate"], PAPER["filter_rate"], PAPER["mean_intervention"]
        out: dict[str, Any] = {
            "nominal_rate_inside": nom.contains(pn["value"], pn["decimals"]),
            "filter_rate_inside": fil.contains(pf["value"], pf["decimals"]),
            "intervention_inside": {m.reading: m.contains(pi["value"], pi["decimals"]) for m in self.interventions},
        }
        out["table_II_inside"] = out["nominal_rate_inside"] and out["filter_rate_inside"]
        rt = self.rate_tests()
        out["nominal_rate_compatible"] = rt["nominal"].verdict == "reproduced"
        out["filter_rate_compatible"] = rt["filter"].verdict == "reproduced"
        out["table_II_compatible"] = out["nominal_rate_compatible"] and out["filter_rate_compatible"]
        out["intervention_compatible"] = {k: None if t is None else t.verdict == "reproduced"
                                          for k, t in self.mean_tests().items()}
        # Off the paper's setting nothing is compared: null, with the reason (a review: montecarlo
        # printed "table-II no" and exited 1 at lam = 2, where verify says "not judged").
        unlike = self.protocol.unlike_the_paper()
        out["not_judged"] = unlike
        if unlike is not None:
            for key in ("nominal_rate_compatible", "filter_rate_compatible", "table_II_compatible"):
                out[key] = None
            out["intervention_compatible"] = dict.fromkeys(out["intervention_compatible"])
        return out

    def to_dict(self) -> dict[str, Any]:
        """JSON-ready dictionary (an element of the JSON ``"readings"`` list)."""
        p = self.protocol
        return {
            "label": p.label(), "goal": p.goal, "goal_box": [list(x) for x in p.goal_box],
            "integrator": p.integrator, "collision": p.collision, "clip": p.clip,
            "rates": {k: v.to_dict() for k, v in self.rates.items()},
            "interventions": [m.to_dict() for m in self.interventions],
            **self.verdicts(),
        }


def _reading(exp: Experiment) -> ReadingResult:
    return ReadingResult(exp.protocol, {k: rate(v) for k, v in exp.results.items()},
                         tuple(exp.intervention(r, s) for r, s in INTERVENTION_READINGS))


def run_readings(trials: TrialPlan | TrialSet, variants: Sequence[Protocol], *,
                 rows: Sequence[Row] | None = None, progress: Progress | None = None,
                 attribution_for_base: bool = True, executor: Executor | None = None, per_trial: bool = False
                 ) -> tuple[Experiment, list[ReadingResult]]:
    """Run every reading of ``variants``; the first is the base, whose experiment is returned in full.

    Every reading runs over the same :class:`TrialPlan`: readings with the same goal box see the
    same trials, readings that differ in the goal box the same starts and velocities.
    ``per_trial`` applies to the base experiment only (the CSV is the base's).

    Raises
    ------
    cbfverify.interrupts.Interrupted
        On Ctrl-C or SIGTERM, once the base experiment has started; ``partial`` is
        ``(base, readings)`` as returned, ``base.interrupted`` true, with the readings that
        finished (the base's own reading only when all its rows finished: a reading needs
        every row).
    """
    if not variants:
        raise InvalidArgument("variants must name at least one protocol")
    base_exp: Experiment | None = None
    readings: list[ReadingResult] = []
    for j, prot in enumerate(variants):
        used = tuple(rows if (j == 0 and rows is not None) else default_rows())
        try:
            exp = run_experiment(trials, prot, used, attribution=attribution_for_base and j == 0,
                                 progress=progress, executor=executor, per_trial=per_trial and j == 0)
            if j == 0:
                base_exp = exp
            readings.append(_reading(exp))
        except KeyboardInterrupt as stop:
            if j == 0 and isinstance(stop, Interrupted):
                base_exp = stop.partial
                if len(base_exp.results) == len(used):  # stopped in the attribution: the rows are complete
                    readings.append(_reading(base_exp))
            if base_exp is None:  # stopped before the first experiment started
                raise
            raise Interrupted((dataclasses.replace(base_exp, interrupted=True), readings),
                              f"interrupted after {len(readings)} of {len(variants)} readings") from None
    assert base_exp is not None
    return base_exp, readings
