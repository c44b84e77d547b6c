"""The results of a conformance check: counterexamples, per-stratum counts, the classified verdict."""

from __future__ import annotations

import json
import math
import os
from collections.abc import Callable, Iterable, Mapping
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from cbfverify.conformance.reference import CHECKS, Problem
from cbfverify.conformance.tolerance import Tolerance
from cbfverify.errors import InvalidArgument
from cbfverify.output import counted
from cbfverify.params import FilterParams

__all__ = ["ATOL_HINT_MAX", "CLASSES", "NOISE_FACTOR", "NOISE_RTOL", "ConformanceReport", "Counterexample",
           "NONDEGENERATE_PARAMS", "StratumResult", "parameter_coincidences"]

#: Parameters with none of :func:`parameter_coincidences`, which a passing report's note suggests
#: checking a port at too (``tests/test_conformance.py`` fails three planted port mistakes there
#: that pass at Table I).
NONDEGENERATE_PARAMS = FilterParams(lam=1.7, u_max=1.3, obstacle_center=(0.3, -0.8), obstacle_radius=0.6)


def parameter_coincidences(params: FilterParams, problem: Problem) -> tuple[str, ...]:
    r"""The coincidences of these parameters under which common porting mistakes cancel.

    At Table I (:math:`\lambda = 1`, :math:`r_o = 1`, :math:`p_o = 0`) a port that writes
    :math:`\lambda` for :math:`\lambda^2` in (12), :math:`r_o` for :math:`r_o^2`, or :math:`2p`
    for :math:`A = 2(p - p_o)` computes the paper's filter exactly, so it conforms there and is
    wrong at any other parameters (a review: each passed ``cbfverify check`` at the defaults).
    Listed: :math:`\lambda^2 = \lambda`, :math:`2\lambda` or :math:`4\lambda` (the coefficients of (12)
    are :math:`2, 4\lambda, \lambda^2`); :math:`U_{\max} = 1` (:math:`U = U^2`); and per obstacle
    :math:`r = 1` and a zero centre coordinate. Empty where none holds.
    """
    out = []
    lam = params.lam
    for k, name in ((1.0, "lam^2 = lam"), (2.0, "lam^2 = 2 lam"), (4.0, "lam^2 = 4 lam")):
        if lam == k:
            out.append(name)
    if params.u_max == 1.0:
        out.append("u_max^2 = u_max")
    obstacles = problem.obstacle_list(params)
    for i, ob in enumerate(obstacles):
        which = "" if len(obstacles) == 1 else f" (obstacle {i})"
        if ob.radius == 1.0:
            out.append(f"r_o^2 = r_o{which}")
        zero = [axis for axis, c in zip("xy", ob.center, strict=True) if c == 0.0]
        if len(zero) == 2:
            out.append(f"p_o = 0, so p - p_o = p{which}")
        elif zero:
            out.append(f"p_o,{zero[0]} = 0, so p_{zero[0]} - p_o,{zero[0]} = p_{zero[0]}{which}")
    return tuple(out)


def _options(prm: FilterParams) -> str:
    """``prm`` as the parameter options of ``cbfverify check`` (all but ``--eps``)."""
    return (f"--lam {prm.lam:g} --u-max {prm.u_max:g} --obstacle-radius {prm.obstacle_radius:g} "
            f"--obstacle-center {prm.obstacle_center[0]:g} {prm.obstacle_center[1]:g}")


#: Failure classes, in the order they take precedence as the report's ``classification``.
CLASSES: tuple[str, ...] = ("batch-dependent", "extreme-magnitude-only", "safeguard-only", "noise-level",
                            "systematic")
#: A failure is *noise-level* where its error is at most this many times the tolerance ...
NOISE_FACTOR = 10.0
#: ... or at most this relative error (the answer's scale s): a QP solver's typical stopping tolerance.
NOISE_RTOL = 1e-4
#: The largest error at an exact answer of 0 for which a counterexample suggests ``--atol``: below it
#: the error can be another order of operations' rounding of a cancellation (|u| up to ~1e6);
#: above it, a stated absolute tolerance would hide a real difference.
ATOL_HINT_MAX = 1e-9


def _ratio(r: float, width: int = 0) -> str:
    """An error / tolerance ratio for a terminal, the same in the headline, the table and the counterexample.

    A ratio beyond 1e300 is an overflowed quotient (an answer of exactly 0 has a tolerance of
    ~1e-323): its digits mean nothing.
    """
    if r < 1e300 or math.isnan(r):
        return f"{r:{width}.3g}"
    return f"{'>1e300':>{width}s}" if width else "more than 1e300"


def _pair(x: Iterable[Any]) -> tuple[float, float]:
    a, b = (float(z) for z in x)
    return (a, b)


def _num(x: float) -> float | str:
    # JSON has no NaN/inf; write them as strings so the file stays valid and the value visible.
    return x if math.isfinite(x) else repr(x)


@dataclass(frozen=True, slots=True)
class Counterexample:
    r"""One state on which the implementation does not conform.

    Parameters
    ----------
    p, v, u_nom
        The state and the nominal command.
    expected
        The reference's output. Inside the safeguard band, where both branches of (16) are
        accepted, the candidate nearer to ``got`` in units of its tolerance; the other is ``alternative``.
    got
        The implementation's output (NaN where it raised or returned non-float values; see ``raised``).
    error
        Euclidean distance between ``got`` and ``expected``.
    tolerance
        The tolerance :math:`\tau` of the model at this state.
    error_over_tolerance
        The worst ratio over the failed checks (> 1).
    failed_checks
        Names from :data:`CHECKS`.
    stratum
        The stratum in which the failure was found (the state itself is the shrunk one).
    raised
        The exception the implementation raised on this state (or its bad output), if any.
    alternative
        Inside the safeguard band, the other accepted output; ``None`` elsewhere.
    rel_error
        ``error / s``, the answer's scale (:mod:`cbfverify.conformance.tolerance`).
    reproduces_alone
        Whether the state fails when the implementation is called on it alone. ``False`` for a
        batch-dependent failure: the state is then the one found in the batch, not shrunk.
    extreme
        Whether the state has a component of extreme magnitude (:data:`~cbfverify.conformance.reference.EXTREME_HI`).
    """

    p: tuple[float, float]
    v: tuple[float, float]
    u_nom: tuple[float, float]
    expected: tuple[float, float]
    got: tuple[float, float]
    error: float
    tolerance: float
    error_over_tolerance: float
    failed_checks: tuple[str, ...]
    stratum: str
    raised: str | None = None
    alternative: tuple[float, float] | None = None
    rel_error: float = math.nan
    reproduces_alone: bool = True
    extreme: bool = False

    def __post_init__(self) -> None:
        for name in ("p", "v", "u_nom", "expected", "got"):
            object.__setattr__(self, name, _pair(getattr(self, name)))
        if self.alternative is not None:
            object.__setattr__(self, "alternative", _pair(self.alternative))
        bad = set(self.failed_checks) - set(CHECKS)
        if bad:
            raise InvalidArgument(f"failed_checks={self.failed_checks!r}: unknown {sorted(bad)!r}")

    def to_dict(self) -> dict[str, Any]:
        """JSON-ready form (the ``"counterexample"`` of :meth:`ConformanceReport.to_dict`)."""
        return {
            "p": list(self.p), "v": list(self.v), "u_nom": list(self.u_nom),
            "expected": [_num(x) for x in self.expected], "got": [_num(x) for x in self.got],
            "error": _num(self.error), "tolerance": _num(self.tolerance),
            "error_over_tolerance": _num(self.error_over_tolerance), "rel_error": _num(self.rel_error),
            "failed_checks": list(self.failed_checks), "stratum": self.stratum, "raised": self.raised,
            "alternative": None if self.alternative is None else list(self.alternative),
            "reproduces_alone": self.reproduces_alone, "extreme": self.extreme,
        }

    def lines(self, title: str) -> list[str]:
        """The counterexample for a terminal."""
        ratio = _ratio(self.error_over_tolerance)
        out = [f"  {title} (found in stratum {self.stratum!r}; fails {', '.join(self.failed_checks)}"
               + ("" if self.reproduces_alone else "; DOES NOT REPRODUCE ON THE STATE ALONE, shown as found "
                  "in its batch") + "):",
               f"    p={list(self.p)!r} v={list(self.v)!r} u_nom={list(self.u_nom)!r}",
               f"    expected={list(self.expected)!r}" + ("" if self.alternative is None else
               f"  (or {list(self.alternative)!r}: both branches of (16) accepted at the threshold)"),
               f"    got     ={list(self.got)!r}" + (f"  ({self.raised})" if self.raised else ""),
               f"    error {self.error:.3g} (relative {self.rel_error:.3g}) = {ratio} x tolerance {self.tolerance:.3g}"]
        finite = all(math.isfinite(x) for x in self.got)
        if not finite:
            out.append("    (the output is not finite: no tolerance covers it)")
        elif self.expected == (0.0, 0.0) and self.tolerance < 1e-300 and self.error <= ATOL_HINT_MAX:
            # Only for an error that could be rounding elsewhere in a port: an error of O(1) at an
            # exact 0 is a bug, and the hint would invite hiding it under --atol.
            out.append("    (the exact answer is 0: the strict tolerance there is 2 ulp of 0; "
                       "a stated --atol covers it)")
        return out


@dataclass(frozen=True, slots=True)
class StratumResult:
    """Counts and the error distribution for one stratum.

    Parameters
    ----------
    stratum
        Stratum name.
    states
        States sampled.
    judged
        States judged (run and within the reference's range and feasible set).
    beyond_range
        States whose exact intermediates leave the reference's range (not judged).
    failures
        Judged states failing at least one check.
    worst_error
        Largest error / tolerance over the judged states (<= 1 conforms).
    infeasible
        States where the reference problem is empty (not judged).
    not_run
        States not run because the budget ended.
    abs_error, rel_error
        Quantiles ``{"p50", "p99", "max"}`` of the absolute and relative errors over the judged states.
    """

    stratum: str
    states: int
    judged: int
    beyond_range: int
    failures: int
    worst_error: float
    infeasible: int = 0
    not_run: int = 0
    abs_error: Mapping[str, float] = field(default_factory=dict, hash=False)
    rel_error: Mapping[str, float] = field(default_factory=dict, hash=False)

    def to_dict(self) -> dict[str, Any]:
        """JSON-ready form."""
        return {"states": self.states, "judged": self.judged, "beyond_range": self.beyond_range,
                "infeasible": self.infeasible, "not_run": self.not_run, "failures": self.failures,
                "worst_error": _num(self.worst_error),
                "abs_error": {k: _num(x) for k, x in self.abs_error.items()},
                "rel_error": {k: _num(x) for k, x in self.rel_error.items()}}


@dataclass(frozen=True, slots=True)
class ConformanceReport:
    """The verdict of :func:`~cbfverify.conformance.check_filter` with its evidence.

    Parameters
    ----------
    passed
        ``True`` when no judged state fails any check and the sample is complete enough
        (not ``inconclusive``).
    params
        The parameters the implementation was checked against.
    seed
        Seed of the sweep (the same seed gives the same report, timings aside).
    states_checked
        Judged states, all strata.
    per_stratum
        One :class:`StratumResult` per stratum.
    failures
        Judged states failing at least one check.
    failures_by_check
        Failing states per check name of :data:`CHECKS`.
    worst_error
        Largest ``error / tolerance`` over every judged state and check (<= 1 conforms).
    worst_abs_error
        Largest Euclidean distance to the reference over the judged states.
    counterexample
        The shrunk counterexample where there are failures: from ordinary magnitudes if any
        failure is ordinary (the smallest-magnitude failing state, shrunk), else the extreme one.
    worst_rel_error
        Largest relative error (error / the answer's scale s).
    ordinary_worst_error, ordinary_worst_rel_error
        The same two over the failing states of ordinary magnitude only (0 where none fails): the
        figures the classification quotes, which extreme failures (a float32 overflow, say) would
        otherwise dominate.
    tolerance
        The :class:`~cbfverify.conformance.Tolerance` used.
    problem
        The reference :class:`~cbfverify.conformance.Problem`.
    classification
        ``None`` when there are no failures, else one of :data:`CLASSES`.
    failure_classes
        Counts: ``extreme`` (failing states of extreme magnitude), ``ordinary``, ``safeguard``
        (the safeguard acts), ``noise`` (within :data:`NOISE_FACTOR` x tolerance or :data:`NOISE_RTOL`
        relative), ``rerun`` (failing states re-run), ``pass_alone`` and ``pass_reordered`` (of those,
        passing alone / in a reversed batch).
    extreme_counterexample
        A shrunk counterexample of extreme magnitude, when there are extreme failures besides ordinary ones.
    inconclusive
        Nothing failed, but too few states were judged to conclude: fewer than ``min_states``
        (the budget ended before the minimum sample, or the parameters put most states beyond the
        reference's range or where its problem is empty).
    min_states
        The minimum sample the verdict required where nothing failed (0 where states failed:
        a failure needs no minimum); ``cbfverify.conformance.check_filter``'s ``min_states``.
    budget_exhausted
        The budget (``budget`` seconds) ended the sweep before every state was run.
    states_planned
        States drawn (all strata).
    isolated, flush_to_zero
        Whether the filter ran in a child process, and whether its process was found flushing
        subnormals to zero after being called.
    narrow_output
        The dtype of the filter's output where narrower than float64 (``"float32"``), else None.
    mutates_inputs
        The arguments the filter writes into (``("p",)``): the check passes copies, so the verdict
        is about the outputs alone; a caller's state would be changed.
    seconds
        Wall time (excluded from determinism).
    """

    passed: bool
    params: FilterParams
    seed: int
    states_checked: int
    per_stratum: tuple[StratumResult, ...]
    failures: int
    failures_by_check: dict[str, int] = field(hash=False)
    worst_error: float
    worst_abs_error: float
    counterexample: Counterexample | None
    worst_rel_error: float = 0.0
    tolerance: Tolerance = field(default_factory=Tolerance)
    problem: Problem = field(default_factory=Problem)
    classification: str | None = None
    failure_classes: Mapping[str, int] = field(default_factory=dict, hash=False)
    extreme_counterexample: Counterexample | None = None
    inconclusive: bool = False
    budget_exhausted: bool = False
    states_planned: int = 0
    min_states: int = 0
    ordinary_worst_error: float = 0.0
    ordinary_worst_rel_error: float = 0.0
    isolated: bool = False
    flush_to_zero: bool = False
    narrow_output: str | None = None
    mutates_inputs: tuple[str, ...] = ()
    seconds: float = field(default=0.0, compare=False)

    def __post_init__(self) -> None:
        if self.passed and (self.failures or self.inconclusive):
            raise InvalidArgument(f"passed={self.passed!r} contradicts failures={self.failures!r} / "
                                  f"inconclusive={self.inconclusive!r}")
        if not self.passed and not self.failures and not self.inconclusive:
            raise InvalidArgument("a report without failures that is not inconclusive must pass")
        if self.failures and self.counterexample is None:
            raise InvalidArgument("a failed report must carry a counterexample")
        if self.classification is not None and self.classification not in CLASSES:
            raise InvalidArgument(f"classification={self.classification!r} must be one of {CLASSES}")

    @property
    def verdict(self) -> str:
        """``"conforms"``, ``"does not conform"`` or ``"inconclusive"``."""
        if self.failures:
            return "does not conform"
        return "inconclusive" if self.inconclusive else "conforms"

    @property
    def coincidences(self) -> tuple[str, ...]:
        """:func:`parameter_coincidences` of the report's parameters and problem."""
        return parameter_coincidences(self.params, self.problem)

    @property
    def beyond_range(self) -> int:
        """States sampled but not judged (intermediates beyond the reference's range)."""
        return sum(s.beyond_range for s in self.per_stratum)

    @property
    def tolerance_factor(self) -> float:
        """:math:`K` of the strict model (kept for the first release's API)."""
        return self.tolerance.factor

    @property
    def tolerance_ulps(self) -> float:
        """Ulps of the strict model (kept for the first release's API)."""
        return self.tolerance.ulps

    def recheck(self, fn: Callable[..., Any], *, scalar: bool = False) -> bool:
        """Re-run ``fn`` on the counterexample; ``True`` if it still fails (``False`` if there is none)."""
        from cbfverify.conformance.sweep import check_states

        if self.counterexample is None:
            return False
        c = self.counterexample
        rep = check_states(fn, [c.p], [c.v], [c.u_nom], self.params, scalar=scalar, shrink=False,
                           tolerance=self.tolerance, problem=self.problem)
        return not rep.passed

    def explanation(self) -> str:
        """One line saying what the failures look like (the exit message of ``cbfverify check``)."""
        fc = self.failure_classes
        if self.classification is None:
            if self.inconclusive and not self.budget_exhausted:
                infeasible = sum(s.infeasible for s in self.per_stratum)
                why = (f"{self.beyond_range:,} beyond the reference's range, {infeasible:,} where its problem "
                       "is empty")
                if not self.states_checked:
                    return (f"inconclusive: none of the {self.states_planned:,} states could be judged ({why}): "
                            "no evidence either way")
                return (f"inconclusive: only {self.states_checked:,} of the {self.states_planned:,} states could be "
                        f"judged ({why}), fewer than the minimum sample of {self.min_states:,}: nothing failed, "
                        "but these parameters leave most of the sweep unjudged (--min-states sets the minimum)")
            if self.inconclusive:
                return (f"inconclusive: the budget ended after {self.states_checked:,} judged states, before the "
                        "minimum sample; nothing failed so far")
            return ""
        text = {
            "batch-dependent": f"batch-dependent: of {counted(fc.get('rerun', 0), 'failing state')} re-run, "
                               f"{fc.get('pass_alone', 0)} pass when called alone and {fc.get('pass_reordered', 0)} "
                               "pass in a reversed batch: the output depends on the other states of the call or on "
                               "earlier calls (a stale cache or constraint matrix, a wrong batch shape); the re-runs "
                               "are calls in the same process, after the others: where the output depends on earlier "
                               "calls, the counterexample may not reproduce in a fresh process",
            "extreme-magnitude-only": "extreme-magnitude-only: every failing state has a component of magnitude "
                                      "outside [1e-20, 1e20]; none of the states sampled at ordinary magnitudes fails "
                                      "(evidence, not a proof: a region no stratum samples can still hide a bug)",
            "safeguard-only": "safeguard-only: every failure at ordinary magnitudes is where the safeguard (16) "
                              "acts (||A||^2 < eps or at its threshold): the safeguard is missing or different",
            "noise-level": f"noise-level: every failure at ordinary magnitudes is within {NOISE_FACTOR:g}x the "
                           f"tolerance or "
                           f"{NOISE_RTOL:g} relative (worst relative error {self.ordinary_worst_rel_error:.3g}); "
                           + (f"the filter returns {self.narrow_output} (relative precision "
                              f"{float(np.finfo(self.narrow_output).eps) / 2:.2g}): its own rounding is at this "
                              "level; compute and return float64" if self.narrow_output else
                              "a QP solver's stopping tolerance? state it with --rtol/--atol or --solver-tolerance"
                              if self.tolerance.strict else
                              f"beyond the stated tolerance (rtol {self.tolerance.rtol:g}, atol "
                              f"{self.tolerance.atol:g}): a solver stopping looser than stated?"),
            "systematic": f"systematic: {counted(fc.get('ordinary', 0), 'failure')} at ordinary magnitudes, "
                          f"beyond noise (worst {_ratio(self.ordinary_worst_error)} x tolerance, relative error "
                          f"{self.ordinary_worst_rel_error:.3g}): "
                          "a wrong formula or branch, or a solver far outside the stated tolerance",
        }[self.classification]
        if self.classification in ("safeguard-only", "noise-level", "systematic") and fc.get("extreme", 0):
            text += (f"; besides, {counted(fc['extreme'], 'failure')} at extreme magnitudes (a component outside "
                     "[1e-20, 1e20]), reported separately")
        if fc.get("norm_exceeded", 0):
            text += (f"; {fc['norm_exceeded']:,} of the failing outputs lie outside the disk ||u|| <= U_max of "
                     "(17): a box or polygon in place of the norm bound?")
        return text

    def to_dict(self) -> dict[str, Any]:
        """JSON-ready form; the schema of ``cbfverify check --json`` (docs/conformance.md)."""
        return {
            "verdict": self.verdict,
            "passed": self.passed,
            "classification": self.classification,
            "explanation": self.explanation(),
            "states_checked": self.states_checked,
            "states_planned": self.states_planned,
            "min_states": self.min_states,
            "worst_error": _num(self.worst_error),
            "worst_abs_error": _num(self.worst_abs_error),
            "worst_rel_error": _num(self.worst_rel_error),
            "ordinary_worst_error": _num(self.ordinary_worst_error),
            "ordinary_worst_rel_error": _num(self.ordinary_worst_rel_error),
            "failures": self.failures,
            "failures_by_check": dict(self.failures_by_check),
            "failure_classes": dict(self.failure_classes),
            "beyond_range": self.beyond_range,
            "per_stratum": {s.stratum: s.to_dict() for s in self.per_stratum},
            "counterexample": None if self.counterexample is None else self.counterexample.to_dict(),
            "extreme_counterexample": (None if self.extreme_counterexample is None else
                                       self.extreme_counterexample.to_dict()),
            "params": self.params.to_dict(),
            "parameter_coincidences": list(self.coincidences),
            "problem": self.problem.to_dict(),
            "seed": self.seed,
            "tolerance": self.tolerance.to_dict(),
            "inconclusive": self.inconclusive,
            "budget_exhausted": self.budget_exhausted,
            "isolated": self.isolated,
            "flush_to_zero": self.flush_to_zero,
            "narrow_output": self.narrow_output,
            "mutates_inputs": list(self.mutates_inputs),
            "seconds": self.seconds,
        }

    def json_text(self) -> str:
        """The JSON report (:meth:`to_dict`) as text, as ``--json`` writes it."""
        return json.dumps(self.to_dict(), indent=2) + "\n"

    def write_json(self, path: str | os.PathLike[str]) -> None:
        """Write :meth:`to_dict` to ``path`` atomically (``"-"``: standard output); see :mod:`cbfverify.output`."""
        from cbfverify.output import write_text

        write_text(path, self.json_text(), option="--json")

    def summary(self) -> str:
        """A few lines for a terminal."""
        verdict = {"conforms": "CONFORMS", "does not conform": "DOES NOT CONFORM",
                   "inconclusive": "INCONCLUSIVE"}[self.verdict]
        lines = [f"{verdict}: {counted(self.states_checked, 'state')} judged, {self.failures:,} failing, "
                 f"worst error {_ratio(self.worst_error)} x tolerance; "
                 f"worst absolute error {self.worst_abs_error:.3g}, "
                 f"worst relative error {self.worst_rel_error:.3g}"
                 + (f" (PARTIAL: the budget ended the sweep with {sum(s.not_run for s in self.per_stratum):,} of "
                    f"the {self.states_planned:,} sampled states not run)" if self.budget_exhausted else ""),
                 f"  reference: {self.problem.describe()}",
                 f"  tolerance: {self.tolerance.describe()}"]
        if self.mutates_inputs:
            lines.append(f"  WARNING: the filter changes its argument(s) {', '.join(self.mutates_inputs)} in place: "
                         "the check passed copies (its verdict is about the outputs), but a caller's state "
                         "would change")
        if self.narrow_output:
            lines.append(f"  note: the filter returns {self.narrow_output} arrays (compared as float64): its answers "
                         "carry that precision's rounding")
        if self.passed and self.coincidences:
            # A pass here does not cover a port's use at other parameters (parameter_coincidences).
            prm = NONDEGENERATE_PARAMS
            other = (_options(prm) if self.problem.obstacles is None else
                     # --scene refuses --obstacle-center / --obstacle-radius: the scene file gives them.
                     f"--lam {prm.lam:g} --u-max {prm.u_max:g} with a scene whose radii are not 1 and whose "
                     "centres have no zero coordinate")
            lines.append(f"  note: at these parameters {'; '.join(self.coincidences)}: a port that confuses these "
                         "terms (lam for lam^2, r_o for r_o^2, p for p - p_o) computes the same filter here; if it "
                         "will run at other parameters, build it with them (the filter keeps its own lam and u_max) "
                         f"and check it there too, e.g. {other} (docs/conformance.md)")
        if self.flush_to_zero:
            lines.append("  note: the filter's process flushes subnormals to zero (FTZ/DAZ), detected after calling "
                         "it: its outputs on subnormal inputs are those of FTZ arithmetic")
        # "states": sampled; a partial sweep adds how many of them the budget left unrun.
        part = self.budget_exhausted
        lines.append(f"  {'stratum':22s} {'states':>8s} " + (f"{'not run':>8s} " if part else "")
                     + f"{'judged':>8s} {'failing':>8s} {'worst/tol':>10s} "
                     f"{'abs p50':>9s} {'abs p99':>9s} {'abs max':>9s} {'rel p99':>9s} {'rel max':>9s}")
        for s in self.per_stratum:
            q = [s.abs_error.get(k, 0.0) for k in ("p50", "p99", "max")] + [s.rel_error.get(k, 0.0)
                                                                           for k in ("p99", "max")]
            lines.append(f"  {s.stratum:22s} {s.states:8d} " + (f"{s.not_run:8d} " if part else "")
                         + f"{s.judged:8d} {s.failures:8d} {_ratio(s.worst_error, 10)} "
                         + " ".join(f"{x:9.2g}" for x in q))
        if self.beyond_range:
            lines.append(f"  ({self.beyond_range:,} states beyond the reference's range were sampled, not judged)")
        infeasible = sum(s.infeasible for s in self.per_stratum)
        if infeasible:
            lines.append(f"  ({infeasible:,} states where the reference problem is empty were sampled, not judged)")
        if self.failures:
            lines.append(f"  failing checks: {', '.join(f'{k}={n}' for k, n in self.failures_by_check.items() if n)}")
            lines.append(f"  classification: {self.explanation()}")
        elif self.inconclusive:
            lines.append(f"  {self.explanation()}")
        c = self.counterexample
        if c is not None:
            title = ("minimal counterexample" if c.reproduces_alone else "counterexample") + (
                " (extreme magnitude: no ordinary state fails)" if c.extreme else "")
            lines += c.lines(title)
        if self.extreme_counterexample is not None:
            lines += self.extreme_counterexample.lines("extreme-magnitude counterexample, reported separately")
        return "\n".join(lines)
