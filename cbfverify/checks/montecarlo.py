"""Claim rows of Section V: Table II, the mean intervention 1.21, the failure attribution, Figures 1-3.

Rows (subject ``paper`` unless noted):

* ``table-II``: 69.44% (saturated PD) and 0.39% (saturate + CBF) of the paper's 10,000 trials
  against our rates under the default reading, each as a two-sample comparison (Newcombe's
  interval for the difference, Bonferroni over the two rates); every reading's result in ``details``.
* ``intervention-1.21``: the mean intervention 1.21 against ours, two-sample (Welch).
* ``sec-V-C-attribution``: the residual collisions are "consistent with the discretization gap
  of Remark IV.2 together with configurations failing the feasibility test of Proposition II.4".
* ``fig-1``, ``fig-2``, ``fig-3``: the showcase statements of Section V-B.
* ``mc-kernel`` (toolkit): the compiled kernel equals the generic path bit for bit.
* ``mc-attribution`` (toolkit): every attribution re-derives from its evidence.

The trials are the :class:`~cbfverify.montecarlo.TrialPlan` ``(n, ctx.seed)``, drawn chunk by chunk
from each chunk's own seed, so ``cbfverify montecarlo --seed S`` reproduces the rows of
``cbfverify verify --seed S``, on every scheduler.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from typing import Any

import numpy as np

from cbfverify import montecarlo as mc
from cbfverify import stats
from cbfverify.claims import Claim, Verdict
from cbfverify.params import is_table_i
from cbfverify.rounding import gamma
from cbfverify.verify import CheckContext, register_check

__all__ = ["attribution_claim", "figure_claims", "intervention_claim", "kernel_claim", "table_claim"]


#: Trials of the sampled-data row (issue 4's filter) in ``cbfverify verify``: it runs the generic
#: path, ~3 s per 2,000 trials x 2,000 steps here; the CLI's ``--sampled-data`` runs every trial.
_SAMPLED_DATA_TRIALS = 2_000
_SAMPLED_DATA_TRIALS_QUICK = 500


def _intersample_available() -> bool:
    try:
        mc._min_h()
    except Exception:
        return False
    return True


def _pct(x: float) -> str:
    return f"{100 * x:.2f}%"


def table_claim(readings: Sequence[mc.ReadingResult], *, quick: bool,
                extra_rows: dict[str, Any] | None = None) -> Claim:
    """``table-II`` from the readings; the first reading is the default one and decides the verdict.

    Each rate is compared with the paper's as two estimates (``ReadingResult.rate_tests``:
    Newcombe's interval for the difference, at 97.5 % each, Bonferroni over the two rates: the
    claim at 95 %): reproduced when both differences are compatible with 0.
    """
    base = readings[0]
    tests = base.rate_tests()
    nom, fil = base.rates["nominal"], base.rates["filter"]
    ok = all(t.verdict == "reproduced" for t in tests.values())
    per_reading = [{k: t.verdict for k, t in r.rate_tests().items()} for r in readings]
    n_ok = sum(all(v == "reproduced" for v in x.values()) for x in per_reading)

    def diff(t: stats.TestResult) -> str:
        assert t.interval is not None
        return f"difference {100 * t.estimate:+.2f} [{100 * t.interval.low:+.2f}, {100 * t.interval.high:+.2f}] points"

    ev = (f"default reading {base.protocol.label()}: saturated PD {nom.collisions}/{nom.trials} = {_pct(nom.rate)} vs "
          f"6944/10000, {diff(tests['nominal'])}; filter {fil.collisions}/{fil.trials} = {_pct(fil.rate)} vs 39/10000, "
          f"{diff(tests['filter'])}; {n_ok}/{len(readings)} readings compatible")
    for name, x in (extra_rows or {}).items():
        if "collisions" in x:
            ev += f"; further row {name}: {x['collisions']}/{x['trials']} = {_pct(x['rate'])}"
    if quick:
        ev += f" (--quick: {nom.trials:,} trials, not 10,000)"
    statistics = ("Bonferroni over 2 rates (family-wise 95%): " + "; ".join(t.statement for t in tests.values()))
    readings_json = []
    for r, v in zip(readings, per_reading, strict=True):
        d = r.to_dict()
        d["two_sample"] = v
        readings_json.append(d)
    verdict: Verdict = "reproduced" if ok else "not-reproduced"
    if base.protocol.unlike_the_paper() is not None:
        # The paper's counts are Table I's: another setting is measured, not compared (a review:
        # not-reproduced at lam = 2, r = 0.5, and with an obstacle 1e5 m away, 0 PD collisions).
        # The same rule as cbfverify montecarlo's table-II line (Protocol.unlike_the_paper).
        verdict = "inconclusive"
        ev = "not judged: the parameters are not Table I's, the paper's counts are; measured: " + ev
    return Claim(
        id="table-II", kind="reproduction",
        statement="Table II: over 10,000 randomized trials the saturated PD controller collides in 69.44% of trials "
        "and the saturate-then-project filter in 0.39%",
        verdict=verdict,
        method=f"Monte Carlo, {nom.trials:,} trials x {base.protocol.n_steps} steps per reading; each rate against "
        "the paper's count of 10,000 as two binomial estimates (Newcombe score interval of the difference, 97.5% "
        "each: family-wise 95%)",
        states_checked=nom.trials * base.protocol.n_steps * len(readings) * 2,
        evidence=ev, statistics=statistics,
        details={"default_reading": base.protocol.label(), "quick": quick, "readings": readings_json,
                 "extra_rows": extra_rows or {}, "test": {k: t.to_dict() for k, t in tests.items()},
                 "confidence_per_rate": mc.experiment.TABLE_II_CONFIDENCE},
    )


def intervention_claim(readings: Sequence[mc.ReadingResult], *, quick: bool) -> Claim:
    """``intervention-1.21``: default reading ``||u* - u_nom||`` over all steps of successful trials.

    Welch's interval for our mean minus the paper's (``ReadingResult.mean_tests``): the paper's
    figure is an estimate too, from its 9,961 successful trials.
    """
    base = readings[0]
    m = next(x for x in base.interventions if x.reading == "nominal/all")
    test = base.mean_tests()["nominal/all"]
    ok = test is not None and test.verdict == "reproduced"
    table: dict[str, dict[str, Any]] = {}
    for r in readings:
        row: dict[str, Any] = {}
        tests = r.mean_tests()
        for x in r.interventions:
            t = tests[x.reading]
            row[x.reading] = {"mean": x.mean, "ci95": list(x.ci95),
                              "compatible": None if t is None else t.verdict == "reproduced"}
        table[r.protocol.label()] = row
    n_ok = sum(bool(v["compatible"]) for t in table.values() for v in t.values())
    ev = (f"default reading ||u* - u_nom|| over every step of the successful trials: {m.mean:.4f} "
          f"[{m.ci95[0]:.4f}, {m.ci95[1]:.4f}] vs 1.21 (= [1.205, 1.215]); "
          + ("" if test is None or test.interval is None else
             f"difference {test.estimate:+.4f}, Welch [{test.interval.low:+.4f}, {test.interval.high:+.4f}]; ")
          + ", ".join(f"{x.reading} {x.mean:.3f}" if math.isfinite(x.mean) else f"{x.reading} n/a (no step)"
                      for x in base.interventions)
          + f"; {n_ok}/{sum(len(t) for t in table.values())} (reading, definition) pairs compatible")
    if quick:
        ev += f" (--quick: {m.trials:,} successful trials)"
    verdict: Verdict = "reproduced" if ok else "not-reproduced"
    if base.protocol.unlike_the_paper() is not None:  # the paper's 1.21 is Table I's (table_claim)
        verdict = "inconclusive"
        ev = "not judged: the parameters are not Table I's, the paper's 1.21 is; measured: " + ev
    return Claim(
        id="intervention-1.21", kind="reproduction",
        statement="Section V-C: across all successful trials the mean intervention magnitude was 1.21",
        verdict=verdict,
        method="mean over successful filter trials of the per-trial mean ||u* - u_nom||, against the paper's 1.21 "
        "from its 9,961 successful trials (Welch; the paper's SD assumed equal to ours; 1.21 = [1.205, 1.215])",
        states_checked=m.steps,
        evidence=ev, statistics="" if test is None else test.statement,
        details={"default_definition": "nominal/all", "readings": table,
                 "test": None if test is None else test.to_dict()},
    )


def attribution_claim(exp: mc.Experiment, *, quick: bool) -> list[Claim]:
    """``sec-V-C-attribution`` (paper) and ``mc-attribution`` (toolkit) from the default experiment."""
    counts = exp.attribution_counts()
    allc = exp.applicable_counts()
    n = len(exp.attributions)
    paper_causes = counts["discretization"] + counts["infeasible"]
    others = {k: v for k, v in counts.items() if v and k not in ("discretization", "infeasible")}
    ok = n == paper_causes
    cex = None
    # A universal claim over the collisions ("every residual collision is one of the two causes"):
    # one collision with another primary cause refutes it; none at all leaves nothing to attribute.
    bound = stats.violation_bound(max(n, 1), n - paper_causes, distribution="the filter's collisions of this run",
                                  what="other_cause")
    verdict_att = "inconclusive" if n == 0 else ("confirmed" if ok else "refuted")
    if not ok:
        a = next(a for a in exp.attributions if a.primary not in ("discretization", "infeasible"))
        cex = {"trial": a.trial, "primary": a.primary, "causes": list(a.causes), **a.facts}
    examples: dict[str, list[dict[str, Any]]] = {}
    for a in exp.attributions:
        lst = examples.setdefault(a.primary, [])
        if len(lst) < 3:
            lst.append({"trial": a.trial, "causes": list(a.causes), **a.facts})
    # How the collisions split over starts inside / outside the second-order safe set S2 (counted in the chunks).
    fres = exp.results["filter"]
    s2 = {"starts_outside_S2": fres.starts_outside_s2, "collisions_outside_S2": fres.collisions_outside_s2,
          "collisions_inside_S2": fres.collisions_inside_s2}
    nz = ", ".join(f"{k} {v}" for k, v in counts.items() if v) or "none"
    ev = (f"{n} filter collisions; primary causes: {nz}; discretization applies to {allc['discretization']}, "
          f"infeasible to {allc['infeasible']}; {s2['starts_outside_S2']} starts outside S2, "
          f"{s2['collisions_inside_S2']} collisions from inside S2")
    if quick:
        ev += f" (--quick: {len(exp.trials):,} trials)"
    paper = Claim(
        id="sec-V-C-attribution",
        statement="Section V-C / contribution 5: the filter's residual collisions are consistent with the "
        "discretization gap of Remark IV.2 together with configurations failing the feasibility test of "
        "Proposition II.4",
        verdict=verdict_att,  # type: ignore[arg-type]
        kind="universal", statistics="no filter collision to attribute" if n == 0 else bound.statement,
        method="per-trial attribution: continuous-time rerun (solve_ivp DOP853, rtol 1e-10, event h = 0), exact "
        "zero-order-hold rerun, test (18) by is_feasible at every sample before the collision, S2 at t = 0",
        states_checked=n,
        evidence=ev,
        counterexample=cex,
        details={"primary": counts, "applicable": allc, "causes": mc.CAUSES, "examples": examples, **s2,
                 "other_primary": others, "protocol": exp.protocol.label()},
    )
    bad = [a.trial for a in exp.attributions if not a.recheck(exp.protocol)]
    first = fres.first_steps()
    mismatch = [a.trial for a in exp.attributions if a.facts["first_step"] != first.get(a.trial)]
    collided = fres.collisions
    tk_ok = not bad and not mismatch and n == collided and sum(counts.values()) == n
    toolkit = Claim(
        id="mc-attribution", kind="universal",
        statement="every filter collision gets exactly one primary cause, re-derivable from its recorded evidence, "
        "and the step-by-step rerun finds the collision at the same step as the batch kernel",
        verdict="confirmed" if tk_ok else "refuted",
        method="Attribution.recheck on every collision; rerun first step vs kernel first step",
        states_checked=n, subject="toolkit",
        evidence=(f"{n} of {collided} collisions attributed, {len(bad)} recheck failures, "
                  f"{len(mismatch)} step mismatches"),
        counterexample=None if tk_ok else {"recheck_failed": bad[:5], "step_mismatch": mismatch[:5]},
    )
    # Remark IV.2's own attribution claim, decided by the same per-trial causes; the
    # report combines it with the proofs' row of this id (which proves the mechanism
    # and leaves the attribution to this experiment).
    # "Primary source" read as: the discretization gap is the primary cause of more than half of
    # the collisions. Decided on the exact 95% (Clopper-Pearson) interval of its share: confirmed
    # above 1/2, refuted below, inconclusive when the interval holds 1/2 or there is no collision.
    disc = counts["discretization"]
    share: stats.Interval | None = None
    cex_42 = None
    if n == 0:
        verdict_42 = "inconclusive"
        stat_42 = "no filter collision: the share of the discretization gap is undefined"
    else:
        from scipy.stats import binomtest

        ci = binomtest(disc, n).proportion_ci(confidence_level=stats.CONFIDENCE, method="exact")
        share = stats.Interval(float(ci.low), float(ci.high), stats.CONFIDENCE)
        verdict_42 = "confirmed" if share.low > 0.5 else ("refuted" if share.high < 0.5 else "inconclusive")
        stat_42 = (f"share of discretization among {n} collisions {disc}/{n} = {disc / n:.2f}, exact 95% interval "
                   f"[{share.low:.2f}, {share.high:.2f}] (Clopper-Pearson); primary = more than half: "
                   + {"confirmed": "above 1/2", "refuted": "below 1/2", "inconclusive": "holds 1/2"}[verdict_42])
        if verdict_42 == "refuted":
            a42 = next(a for a in exp.attributions if a.primary != "discretization")
            cex_42 = {"trial": a42.trial, "primary": a42.primary, "causes": list(a42.causes), **a42.facts}
    remark = Claim(
        id="remark-IV.2",
        statement="Remark IV.2: the discretization gap, rather than a failure of the closed-form projection, is the "
        "primary source of the residual collision rate reported in Section V",
        verdict=verdict_42,  # type: ignore[arg-type]
        method="Monte Carlo per-trial attribution (the primary cause of each filter collision); 'primary source' "
        "read as the cause of more than half of them",
        kind="reproduction", statistics=stat_42,
        states_checked=n,
        evidence=(f"discretization is the primary cause of {disc} of {n} filter collisions; most frequent: "
                  + (max(counts, key=lambda k: counts[k]) if n else "none")
                  + (f" (--quick: {len(exp.trials):,} trials)" if quick else "")),
        counterexample=cex_42,
        details={"primary": counts, "protocol": exp.protocol.label(), "discretization_share_ci95":
                 None if share is None else [share.low, share.high]},
    )
    return [paper, toolkit, remark]


def kernel_claim(trials: mc.TrialSet, protocols: Sequence[mc.Protocol], rows: Sequence[mc.Row] | None = None) -> Claim:
    """``mc-kernel``: the compiled kernel against the generic per-step path, bit for bit.

    ``rows`` defaults to the paper's two; the generic path runs each row's function wrapped
    in a lambda (so the kernel does not recognise it).
    """
    rows = mc.default_rows() if rows is None else tuple(rows)
    fields = ("collided", "first_step", "min_h", "min_h_sampled", "int_nominal", "int_saturated", "active_steps",
              "active_nominal", "active_saturated", "max_norm")
    diffs: list[dict[str, Any]] = []
    for prot in protocols:
        fast = mc.run_rows(trials, prot, rows)
        slow = mc.run_rows(trials, prot, [mc.Row(r.name, _wrap(r.fn)) for r in rows])
        for r in rows:
            for f in fields:
                a, b = getattr(fast[r.name], f), getattr(slow[r.name], f)
                if a.tobytes() != b.tobytes():
                    i = int(np.flatnonzero(a != b)[0]) if a.shape == b.shape and (a != b).any() else 0
                    diffs.append({"protocol": prot.label(), "row": r.name, "field": f, "trial": i,
                                  "kernel": a[i].item(), "generic": b[i].item()})
    ok = not diffs
    n = len(trials) * len(protocols) * len(rows)
    return Claim(
        id="mc-kernel", kind="universal",
        statement="the numba Monte Carlo kernel (compiled formulas of cbfverify._kernels) and the generic path "
        "(safety_filter / saturate called on batches, one call per step) give identical results bit for bit",
        verdict="confirmed" if ok else "refuted",
        method=f"{len(trials)} trials x {_horizons(protocols)} x {len(protocols)} protocol readings, "
        "every per-trial field",
        states_checked=n * protocols[0].n_steps if protocols else 0, subject="toolkit",
        evidence="bitwise equal on every field" if ok else f"{len(diffs)} differing fields",
        counterexample=diffs[0] if diffs else None,
        details={"protocols": [p.label() for p in protocols], "differences": diffs[:10]},
    )


def _horizons(protocols: Sequence[mc.Protocol]) -> str:
    """The horizon(s) the readings ran, e.g. ``3 s horizon (300 steps)``: the check shortens Table I's 20 s."""
    spans = sorted({(p.horizon, p.n_steps) for p in protocols})
    return " / ".join(f"{h:g} s horizon ({n:,} steps)" for h, n in spans) or "no horizon"


def _wrap(fn: Any) -> Any:
    def row(p: Any, v: Any, u: Any, params: Any) -> Any:
        return fn(p, v, u, params)

    return row


def figure_claims(sc: mc.Showcase) -> list[Claim]:
    """``fig-1``, ``fig-2``, ``fig-3`` from the showcase trajectory."""
    prm = sc.protocol.params
    nom, fil = sc.nominal, sc.filtered
    ox, r = prm.obstacle_center[0], prm.obstacle_radius
    between = sc.filtered_between_min_h
    fil_min = float(fil.h.min()) if between is None else min(float(fil.h.min()), between)
    how = "samples and the exact between-sample minimum (min_h)" if between is not None else "samples only"
    label = sc.protocol.label()
    nom_hit = float(nom.h.min()) < 0.0
    passes = bool(fil.p[0, 0] < ox - r and fil.p[:, 0].max() > ox + r)
    goal = np.asarray(mc.SHOWCASE["goal"])
    final = float(np.hypot(*(fil.p[-1] - goal)))
    ok1 = nom_hit and fil_min >= 0.0 and passes
    # Fig. 1's scene is Table I's: under other parameters the PD run may miss the obstacle, which
    # refutes nothing the paper says (a review: fig-1 and fig-3 read refuted at lam = 2, r = 0.5).
    # The filter's part still decides: unsafe is refuted at any parameters.
    elsewhere = not is_table_i(prm) and not nom_hit and fil_min >= 0.0  # only the PD part fails, off Table I
    v1: Verdict = "confirmed" if ok1 else ("inconclusive" if elsewhere else "refuted")
    note = " (parameters not Table I's: the PD run is not Fig. 1's scene, only the filter's part is judged)" \
        if elsewhere else ""
    c1 = Claim(
        id="fig-1", kind="universal",
        statement="Fig. 1 (start [-4, 0.5], goal [5, 0]): the saturated PD controller crashes through the obstacle; "
        "the saturate-then-project filter safely arcs around it",
        verdict=v1,
        method=f"simulation of the showcase ({label}); h checked at the {how}",
        states_checked=2 * (sc.protocol.n_steps + 1),
        evidence=(f"PD min h = {nom.h.min():.4f} ({'collides' if nom_hit else 'no collision'}); filter min h = "
                  f"{fil_min:.4f}, passes x = {ox + r:g}: {passes}, ends {final:.3f} m from the goal{note}"),
        worst_margin=fil_min,
    )
    n = lambda a: np.hypot(a[:, 0], a[:, 1])  # noqa: E731
    max_nom, max_sat, max_u = float(n(fil.u_nom).max()), float(n(fil.u_sat).max()), float(n(fil.u).max())
    # gamma_7 relative: the saturated command's norm exceeds U_max by at most gamma_5 (cbfverify.rounding.
    # saturation_error_bound) and its float64 norm adds gamma_2 (tests/tolerances.py "saturate_norm_rel").
    bound = prm.u_max * (1.0 + gamma(7))
    ok2 = max_nom > prm.u_max and max_sat <= bound and max_u <= bound
    c2 = Claim(
        id="fig-2", kind="universal",
        statement="Fig. 2: the nominal PD command exceeds U_max = 2; the saturated and the final safe command remain "
        "within the bound for this trajectory",
        verdict="confirmed" if ok2 else "refuted",
        method=f"norms along the filtered showcase trajectory ({label}); bound U_max (1 + gamma_7) for rounding",
        states_checked=sc.protocol.n_steps,
        evidence=(f"max ||u_nom|| = {max_nom:.4f}, max ||u_sat|| = {max_sat!r}, max ||u*|| = {max_u!r} "
                  f"(U_max = {prm.u_max:g}, rounding bound {bound!r})"),
        worst_margin=bound - max(max_sat, max_u),
        details={"max_nominal": max_nom, "max_saturated": max_sat, "max_filtered": max_u,
                 "active_steps": int(np.count_nonzero(n(fil.u - fil.u_sat) > 0))},
    )
    ok3 = nom_hit and fil_min >= 0.0
    v3: Verdict = "confirmed" if ok3 else ("inconclusive" if elsewhere else "refuted")
    c3 = Claim(
        id="fig-3", kind="universal",
        statement="Fig. 3: the unfiltered trajectory violates h(t) >= 0; the filter maintains h(t) >= 0 for all time",
        verdict=v3,
        method=f"h along the showcase ({label}) at the {how}",
        states_checked=2 * (sc.protocol.n_steps + 1),
        evidence=f"PD min h = {nom.h.min():.4f}; filter min h = {fil_min:.6f} ({how}){note}",
        worst_margin=fil_min,
        details={"filter_min_h_samples": float(fil.h.min()), "filter_min_h_between": between,
                 "nominal_min_h_between": sc.nominal_between_min_h},
    )
    return [c1, c2, c3]


@register_check("montecarlo", order=400)
def check_montecarlo(ctx: CheckContext) -> list[Claim]:
    """Section V-C Monte Carlo: Table II, the mean intervention, the failure attribution."""
    n = mc.QUICK_TRIALS if ctx.quick else mc.DEFAULT_TRIALS
    base = mc.Protocol(params=ctx.params)
    variants = mc.protocol_variants(base, intersample=_intersample_available())
    plan = mc.TrialPlan(n, ctx.seed)
    exp, readings = mc.run_readings(plan, variants, progress=ctx.progress, executor=ctx.executor)
    extra: dict[str, Any] = {}
    row = mc.sampled_data_row(base.dt)
    if row is not None:
        # The sampled-data filter runs the generic path (one batch call per step, ~1.6 ms per
        # step for 2,000 trials): on a subset, so that the checks stay within their time budget.
        # The first m trials of the plan: a plan of m trials with the same seed and chunk size.
        m = _SAMPLED_DATA_TRIALS_QUICK if ctx.quick else _SAMPLED_DATA_TRIALS
        try:
            res = mc.run_plan_rows(mc.TrialPlan(min(m, n), ctx.seed, plan.chunk), base, [row], progress=ctx.progress,
                                   executor=ctx.executor)[row.name]
            extra[row.name] = {
                **mc.rate(res).to_dict(), "seconds": res.seconds,
                "collisions_from_S2_starts": res.collisions_inside_s2,
                "collisions_from_outside_S2": res.collisions_outside_s2,
                "mean_intervention": mc.mean_intervention(res, "nominal", "all", base.n_steps).to_dict(),
            }
        except Exception as err:  # a further row must not sink the paper's rows
            extra[row.name] = {"error": f"{type(err).__name__}: {err}"}
    claims = [table_claim(readings, quick=ctx.quick, extra_rows=extra), intervention_claim(readings, quick=ctx.quick)]
    claims += attribution_claim(exp, quick=ctx.quick)
    # Kernel self-check on a few trials and a shortened horizon (the generic path costs ~0.3 ms
    # per step): every integrator, clipped, and the between-sample reading. 3 s (6 s) covers the
    # approach to the obstacle, where the projection is active, for starts in the Table I box.
    short = base.replace(horizon=3.0 if ctx.quick else 6.0)
    sub = plan.take(range(16 if ctx.quick else 32), base)
    prots = [short.replace(integrator=i) for i in mc.INTEGRATORS] + [short.replace(clip=True)]
    if _intersample_available():
        prots.append(short.replace(collision="intersample"))
    claims.append(kernel_claim(sub, prots))
    return claims


@register_check("montecarlo-figures", order=410)
def check_figures(ctx: CheckContext) -> list[Claim]:
    """Section V-B showcase statements (Figures 1-3)."""
    return figure_claims(mc.showcase(mc.Protocol(params=ctx.params)))
