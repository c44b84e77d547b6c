"""The sweep: strata, batches, budget and progress, classification and counterexamples."""

from __future__ import annotations

import functools
import math
import os
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np
from numpy.typing import ArrayLike, NDArray

from cbfverify import sampling
from cbfverify.conformance.isolation import InProcessCaller, IsolatedCaller, make_caller
from cbfverify.conformance.reference import (
    CHECKS,
    Judgement,
    Problem,
    check_problem_params,
    extreme_mask,
    judge,
    reference,
)
from cbfverify.conformance.report import (
    NOISE_FACTOR,
    NOISE_RTOL,
    ConformanceReport,
    Counterexample,
    StratumResult,
)
from cbfverify.conformance.shrink import Shrinker
from cbfverify.conformance.tolerance import Tolerance
from cbfverify.errors import InvalidArgument, InvalidShape, InvalidType
from cbfverify.params import FilterParams, resolve_params
from cbfverify.progress import Progress

__all__ = [
    "DEFAULT_STATES",
    "MAX_STATES",
    "STATE_BYTES",
    "STRATA",
    "CLibrary",
    "assert_conforms",
    "check_filter",
    "check_states",
    "states_over_limit",
]

FloatArray = NDArray[np.float64]
Caller = InProcessCaller | IsolatedCaller

#: Default number of states of :func:`check_filter`, split evenly over the strata.
DEFAULT_STATES = 100_000
#: The most states of one :func:`check_filter` (and ``cbfverify check --states``): 100 x the default.
#: The sweep holds every state of every stratum with its reference at once, :data:`STATE_BYTES` each,
#: so ``states=10**12`` failed to allocate or was killed by the system; refused before any work instead.
MAX_STATES = 10_000_000
#: Peak memory per state of the sweep: 380 to 460 bytes measured (the growth of the peak resident
#: size from 20,000 to 200,000 and to 1,000,000 states, ``/usr/bin/time -f %M``, isolated and in process).
STATE_BYTES = 460
#: States per call of the implementation (fixed, so that the same seed gives the same batches).
DEFAULT_BATCH = 1024
#: Seconds the isolated implementation may take per batch before it counts as hung (``--timeout``).
DEFAULT_TIMEOUT = 60.0
#: Failing states re-run alone and in a reversed batch to detect batch- or history-dependence.
RERUN_STATES = 32
#: The minimum sample: fewer judged states, with none failing, give ``inconclusive``. When a budget
#: ends the sweep early, min(MIN_STATES, the states it could judge); after a full sweep,
#: min(MIN_STATES, half the states sampled): at parameters that put most states beyond the
#: reference's range (``--lam 1e-200``: lam^2 underflows), a "conforms" on the few judged states
#: was no evidence about the rest (a review: 156 of 2,000 judged, a wrong filter passed).
MIN_STATES = 1000

#: The sizes of the first calls of every stratum, before its states go in batches of
#: ``batch_size``: four states alone, then batches of 2 and 3. A control loop calls a batch
#: filter with one state; a filter wrong only for a small N (a shape bug, a special case for
#: ``len(p) == 1``) passed a sweep of large batches alone.
SMALL_CALLS: tuple[int, ...] = (1, 1, 1, 1, 2, 3)


#: Calls between :data:`SMALL_CALLS` and whole batches, so that the round robin over the strata
#: of a sweep cut short by ``budget`` has given every stratum about as many states.
RAMP_CALLS: tuple[int, ...] = (64, 256)


def _call_chunks(idx: NDArray[np.intp], batch_size: int) -> list[NDArray[np.intp]]:
    """``idx`` (a stratum's judged states, in order) cut into calls.

    :data:`SMALL_CALLS`, :data:`RAMP_CALLS`, then ``batch_size`` (each at most ``batch_size``).
    """
    out: list[NDArray[np.intp]] = []
    s = 0
    for size in (*SMALL_CALLS, *RAMP_CALLS):
        if s >= len(idx):
            break
        size = min(size, batch_size)
        out.append(idx[s:s + size])
        s += size
    out += [idx[t:t + batch_size] for t in range(s, len(idx), batch_size)]
    return out

#: The strata of the check: :data:`cbfverify.sampling.STRATA` plus two of judged extreme magnitudes
#: (``huge`` and ``tiny`` are mostly beyond the float64 range, so they judge few states).
STRATA: tuple[str, ...] = (*sampling.STRATA, "large-components", "small-components", "near-centre", "far")
STRATUM_DOCS: dict[str, str] = {
    **sampling.STRATUM_DOCS,
    "large-components": "box states with 1 to 6 components (of p - p_o, v, u_nom) of magnitude 1e100 to 1e150: "
                        "large but judged (intermediates stay below 1.8e308)",
    "small-components": "box states with 1 to 6 components of magnitude 1e-150 to 1e-100",
    "near-centre": "|p - p_o| log-uniform in [1e-19, 1e-6] at a uniform angle, v and u_nom from the box: "
                   "ordinary magnitudes deep inside the obstacle, between 'centre' (exactly 0) and 'box'",
    "far": "|p - p_o| log-uniform in [10, 1e12] obstacle radii at a uniform angle; half the states closing on the "
           "obstacle at lam |p - p_o| x [0.2, 2] (the constraint active far away), half with a speed log-uniform "
           "up to that; u_nom from the box: ordinary magnitudes beyond the box",
}

#: Range of |p - p_o| in the far stratum, in obstacle radii (decades). The box reaches 6 (its
#: half-width); a filter that skips the obstacle beyond a cut-off distance (a common shortcut)
#: is wrong wherever a robot closes fast enough, at every distance, and is found here: up to
#: 1e12 radii (a review: with 1e6 a cut-off at 1e7 radii conformed, and beyond 1e100 only
#: large-components found it, classified extreme-magnitude-only). Not further: there b ~
#: lam^2 |p - p_o|^2 reaches 1e24 at Table I, and beyond ~1e30 QP solvers read a bound as
#: infinite (DAQP's "no bound" is 1e30: at 1e15 radii its recipe returned "no solution").
FAR_DECADES: tuple[float, float] = (1.0, 12.0)

#: Range of |p - p_o| in the near-centre stratum (decades). Below ~1e-5 the safeguard (16) drops the
#: constraint for eps = 1e-10 and |v| ~ 1, above it the box covers; a soft or relative safeguard
#: (a slack term, ``|A| < tol * |b|``) acts in between, where no other stratum samples.
NEAR_CENTRE_DECADES: tuple[float, float] = (-19.0, -6.0)


@dataclass(frozen=True, slots=True)
class CLibrary:
    """A C implementation to check: ``path`` of the shared library, ``symbol`` of the function.

    The signature is :data:`cbfverify.conformance.C_SIGNATURE`; the check passes its ``params``.
    """

    path: str
    symbol: str

    def __post_init__(self) -> None:
        object.__setattr__(self, "path", os.fspath(self.path))
        if not isinstance(self.symbol, str) or not self.symbol:
            raise InvalidArgument(f"symbol={self.symbol!r} must be a non-empty string")


#: The largest magnitude the ``far`` stratum draws (a cap only under huge parameters).
_FAR_CAP = 1e300


def _sample(name: str, n: int, rng: np.random.Generator, prm: FilterParams) -> tuple[FloatArray, ...]:
    if name in sampling.STRATA:
        sb = sampling.sample(name, n, rng, prm)
        return sb.p, sb.v, sb.u_nom
    if name == "far":
        # Under huge parameters (--lam 1e300, --obstacle-radius 1e300) these products overflow: each
        # magnitude is capped at _FAR_CAP (such states are extreme, sampled and judged or reported as
        # beyond the reference's range); a review saw numpy's OverflowError for log10(inf), exit 3.
        # The caps change no finite value, so ordinary parameters draw the same states as before.
        with np.errstate(over="ignore"):
            rho = np.minimum(prm.obstacle_radius * 10.0 ** rng.uniform(*FAR_DECADES, n), _FAR_CAP)
            th = rng.uniform(0.0, 2 * np.pi, n)
            out = np.stack([np.cos(th), np.sin(th)], axis=1)  # unit vector from the obstacle to the robot
            d = rho[:, None] * out
            # Closing: speed lam |d| x [0.2, 2] towards the obstacle, within 0.5 rad of head-on (b > 0
            # there, so the projection acts); the other half: any direction, speed log-uniform in
            # [1e-3, lam |d|].
            closing = rng.random(n) < 0.5
            top = np.minimum(prm.lam * rho, _FAR_CAP)
            speed = np.where(closing, np.minimum(top * rng.uniform(0.2, 2.0, n), _FAR_CAP),
                             10.0 ** rng.uniform(-3.0, np.log10(np.maximum(top, 1e-3)), n))
            ang = np.where(closing, th + np.pi + rng.uniform(-0.5, 0.5, n), rng.uniform(0.0, 2 * np.pi, n))
            v = speed[:, None] * np.stack([np.cos(ang), np.sin(ang)], axis=1)
            p = np.clip(d + np.asarray(prm.obstacle_center), -_FAR_CAP, _FAR_CAP)
        return (np.ascontiguousarray(p), np.ascontiguousarray(v), np.ascontiguousarray(rng.uniform(-6, 6, (n, 2))))
    if name == "near-centre":
        rho = 10.0 ** rng.uniform(*NEAR_CENTRE_DECADES, n)
        th = rng.uniform(0.0, 2 * np.pi, n)
        d = np.stack([rho * np.cos(th), rho * np.sin(th)], axis=1)
        p = d + np.asarray(prm.obstacle_center)
        return (np.ascontiguousarray(p), np.ascontiguousarray(rng.uniform(-3, 3, (n, 2))),
                np.ascontiguousarray(rng.uniform(-6, 6, (n, 2))))
    lo, hi = (100.0, 150.0) if name == "large-components" else (-150.0, -100.0)
    base = np.hstack([rng.uniform(-6, 6, (n, 2)), rng.uniform(-3, 3, (n, 2)), rng.uniform(-6, 6, (n, 2))])
    mask = rng.random((n, 6)) < 0.3
    mask[np.arange(n), rng.integers(0, 6, n)] = True  # at least one extreme component per state
    ext = np.where(rng.random((n, 6)) < 0.5, -1.0, 1.0) * 10.0 ** rng.uniform(lo, hi, (n, 6))
    z = np.where(mask, ext, base)
    p = z[:, 0:2] + np.asarray(prm.obstacle_center)
    return np.ascontiguousarray(p), np.ascontiguousarray(z[:, 2:4]), np.ascontiguousarray(z[:, 4:6])


def _check_int(name: str, value: object, lo: int) -> int:
    if isinstance(value, bool) or not isinstance(value, (int, np.integer)) or value < lo:
        raise InvalidArgument(f"{name}={value!r} must be an integer >= {lo}")
    return int(value)


def states_over_limit(states: int) -> str | None:
    """Why ``states`` are too many for one check (above :data:`MAX_STATES`, with the memory they would take).

    ``None`` when they are not. The message follows the name of the argument or option
    (``"states="`` in :func:`check_filter`, ``"--states "`` in ``cbfverify check``).
    """
    if states <= MAX_STATES:
        return None
    return (f"{states:,} is above MAX_STATES = {MAX_STATES:,}: the sweep holds every state and its reference at "
            f"once, about {STATE_BYTES} bytes each: {states * STATE_BYTES / 1e9:.3g} GB of memory")


def _check_seconds(name: str, value: object) -> float | None:
    if value is None:
        return None
    if isinstance(value, bool) or not isinstance(value, (int, float, np.integer, np.floating)):
        raise InvalidArgument(f"{name}={value!r} must be a positive number of seconds")
    x = float(value)
    if not (x > 0 and math.isfinite(x)):
        raise InvalidArgument(f"{name}={value!r} must be a positive finite number of seconds")
    return x


def _tolerance(tolerance: Tolerance | None, rtol: float | None, atol: float | None) -> Tolerance:
    if tolerance is not None:
        if not isinstance(tolerance, Tolerance):
            raise InvalidType(f"tolerance={tolerance!r} must be a cbfverify.conformance.Tolerance")
        if rtol is not None or atol is not None:
            raise InvalidArgument("give either tolerance=Tolerance(...) or rtol/atol, not both")
        return tolerance
    return Tolerance(rtol=0.0 if rtol is None else rtol, atol=0.0 if atol is None else atol)


class _Session:
    """One check: the caller, the problem and the single-state judge used by re-runs and shrinking."""

    def __init__(self, caller: Caller, problem: Problem, prm: FilterParams, tol: Tolerance) -> None:
        self.caller = caller
        self.problem = problem
        self.prm = prm
        self.tol = tol
        obs = problem.obstacle_list(prm)
        self.centres = [o.center for o in obs]
        self.extra: tuple[Any, ...] = ()
        if problem.scene:
            self.extra = (np.array(self.centres, dtype=np.float64), np.array([o.radius for o in obs]))

    def judge_states(self, p: FloatArray, v: FloatArray, u: FloatArray) -> tuple[Judgement, FloatArray,
                                                                                   list[str | None]]:
        ref = reference(self.problem, p, v, u, self.prm)
        n = p.shape[0]
        got = np.full((n, 2), np.nan)
        raised: list[str | None] = [None] * n
        idx = np.flatnonzero(ref.judged)
        if len(idx):
            g, r = self.caller(np.ascontiguousarray(p[idx]), np.ascontiguousarray(v[idx]),
                               np.ascontiguousarray(u[idx]), self.extra)
            got[idx] = g
            for k, i in enumerate(idx):
                raised[i] = r[k]
        return judge(ref, got, self.tol, np.ones(n, bool)), got, raised

    def fails(self, st: Sequence[float], *, beyond_noise: bool = False) -> bool:
        """Whether state ``st`` fails alone; with ``beyond_noise``, by more than noise (NOISE_FACTOR, NOISE_RTOL)."""
        a = np.asarray(st, dtype=np.float64).reshape(1, 6)
        j, _, _ = self.judge_states(a[:, 0:2].copy(), a[:, 2:4].copy(), a[:, 4:6].copy())
        if beyond_noise:
            return bool(j.judged[0] and j.ratio[0] > NOISE_FACTOR and not j.rel_error[0] <= NOISE_RTOL)
        return bool(j.judged[0] and j.ratio[0] > 1.0)

    def counterexample(self, st: Sequence[float], stratum: str, *, alone: bool = True,
                       batch: tuple[FloatArray, FloatArray, list[str | None], Judgement, int] | None = None
                       ) -> Counterexample:
        a = np.asarray(st, dtype=np.float64).reshape(1, 6)
        sp, sv, su = a[:, 0:2].copy(), a[:, 2:4].copy(), a[:, 4:6].copy()
        if batch is None:
            j, got, raised = self.judge_states(sp, sv, su)
            i = 0
        else:
            _, got, raised, j, i = batch
        return Counterexample(
            p=sp[0], v=sv[0], u_nom=su[0], expected=j.expected[i], got=got[i], error=float(j.error[i]),
            tolerance=float(j.tol[i]), error_over_tolerance=float(j.ratio[i]),
            failed_checks=tuple(c for c in CHECKS if j.ratios[c][i] > 1.0) or ("reference",), stratum=stratum,
            raised=raised[i], alternative=None if np.isnan(j.alternative[i, 0]) else j.alternative[i],
            rel_error=float(j.rel_error[i]), reproduces_alone=alone,
            extreme=bool(extreme_mask(sp, sv, su, self.centres)[0]))


def _quantiles(x: FloatArray) -> dict[str, float]:
    if not len(x):
        return {}
    q = np.quantile(x, [0.5, 0.99], method="higher")
    return {"p50": float(q[0]), "p99": float(q[1]), "max": float(np.max(x))}


def _run(session: _Session, batches: Sequence[tuple[str, FloatArray, FloatArray, FloatArray]], seed: int,
         shrink: bool, t0: float, *, budget: float | None, batch_size: int, progress: bool | None,
         min_states: int | None) -> ConformanceReport:
    prm, problem = session.prm, session.problem
    refs = [reference(problem, p, v, u, prm) for _, p, v, u in batches]
    gots = [np.full((p.shape[0], 2), np.nan) for _, p, _, _ in batches]
    raiseds: list[list[str | None]] = [[None] * p.shape[0] for _, p, _, _ in batches]
    runs = [np.zeros(p.shape[0], bool) for _, p, _, _ in batches]
    chunks = [_call_chunks(np.flatnonzero(r.judged), batch_size) for r in refs]
    # Round robin over the strata, the calls of each growing (_call_chunks): a sweep cut short by
    # the budget has covered every stratum about alike (with whole batches right after the small
    # calls, a short budget gave the first three of 16 strata 1,033 states and the others 9 each,
    # with a slow filter: a review).
    order = []
    for m in range(max((len(c) for c in chunks), default=0)):
        order += [(k, c[m]) for k, c in enumerate(chunks) if m < len(c)]
    total = sum(len(c) for _, c in order)
    exhausted = False
    # The budget counts from the first call of the sweep: the child's start-up and the reference's
    # own work before it are not the filter's time.
    t_sweep = time.perf_counter()
    with Progress(enabled=progress).stage("cbfverify check", total=total, unit="state") as bar:
        for k, idx in order:
            if budget is not None and time.perf_counter() - t_sweep > budget:
                exhausted = True
                break
            _, p, v, u = batches[k]
            g, r = session.caller(np.ascontiguousarray(p[idx]), np.ascontiguousarray(v[idx]),
                                  np.ascontiguousarray(u[idx]), session.extra)
            gots[k][idx] = g
            for m, i in enumerate(idx):
                raiseds[k][i] = r[m]
            runs[k][idx] = True
            bar.advance(len(idx))
    per: list[StratumResult] = []
    counts = dict.fromkeys(CHECKS, 0)
    worst = worst_abs = worst_rel = 0.0
    fails: list[tuple[int, int]] = []  # (stratum index, state index)
    judgements = []
    for k, (name, p, _, _) in enumerate(batches):
        ref = refs[k]
        j = judge(ref, gots[k], session.tol, runs[k])
        judgements.append(j)
        fail = j.judged & (j.ratio > 1.0)
        for c in CHECKS:
            counts[c] += int(np.count_nonzero(j.judged & (j.ratios[c] > 1.0)))
        nj = int(np.count_nonzero(j.judged))
        w = float(j.ratio.max()) if len(j.ratio) else 0.0
        worst = max(worst, w)
        if nj:
            worst_abs = max(worst_abs, float(np.max(j.error[j.judged])))
            worst_rel = max(worst_rel, float(np.max(j.rel_error[j.judged])))
        fails += [(k, int(i)) for i in np.flatnonzero(fail)]
        per.append(StratumResult(
            name, p.shape[0], nj, int(np.count_nonzero(ref.beyond)), int(np.count_nonzero(fail)), w,
            infeasible=int(np.count_nonzero(ref.infeasible)), not_run=int(np.count_nonzero(ref.judged & ~runs[k])),
            abs_error=_quantiles(j.error[j.judged]), rel_error=_quantiles(j.rel_error[j.judged])))
    judged_total = sum(s.judged for s in per)
    planned = sum(p.shape[0] for _, p, _, _ in batches)
    n_fail = len(fails)
    classes: dict[str, int] = {}
    classification = None
    cex = ext_cex = None
    inconclusive = False
    need = 0
    ord_worst = (0.0, 0.0)
    if n_fail:
        classification, classes, cex, ext_cex, ord_worst = _classify(session, batches, judgements, gots, raiseds,
                                                                     refs, fails, seed, shrink)
    else:
        # A sweep with nothing judged is no evidence, for check_filter and check_states alike (a
        # report that "conforms" on zero judged states would pass a NaN filter on states beyond
        # the reference's range); assert_conforms rejects such an example inside hypothesis.
        if exhausted:
            need = min(MIN_STATES, total) if min_states is None else min_states
        else:
            need = min(MIN_STATES, -(-planned // 2)) if min_states is None else min_states
        need = max(need, 1)
        inconclusive = judged_total < need
    return ConformanceReport(
        passed=n_fail == 0 and not inconclusive, params=prm, seed=seed, states_checked=judged_total,
        per_stratum=tuple(per), failures=n_fail, failures_by_check=counts, worst_error=worst,
        worst_abs_error=worst_abs, counterexample=cex, worst_rel_error=worst_rel, tolerance=session.tol,
        problem=problem, classification=classification, failure_classes=classes, extreme_counterexample=ext_cex,
        inconclusive=inconclusive, budget_exhausted=exhausted, states_planned=planned, min_states=need,
        ordinary_worst_error=ord_worst[0], ordinary_worst_rel_error=ord_worst[1],
        isolated=session.caller.isolated, flush_to_zero=session.caller.flush_to_zero,
        narrow_output=getattr(session.caller, "narrow_output", None),
        mutates_inputs=tuple(getattr(session.caller, "mutates_inputs", ())), seconds=time.perf_counter() - t0)


def _classify(session: _Session, batches: Sequence[tuple[str, FloatArray, FloatArray, FloatArray]],
              judgements: list[Judgement], gots: list[FloatArray], raiseds: list[list[str | None]],
              refs: list[Any], fails: list[tuple[int, int]], seed: int,
              shrink: bool) -> tuple[str, dict[str, int], Counterexample, Counterexample | None, tuple[float, float]]:
    """Failure classes (report.CLASSES), the re-runs alone and reordered, the counterexamples, the worst ordinary.

    The last: the worst error / tolerance and relative error over the ordinary failures (0, 0 if
    there are none).
    """
    fk = np.array([k for k, _ in fails])
    fi = np.array([i for _, i in fails])
    p = np.vstack([batches[k][1][i] for k, i in fails])
    v = np.vstack([batches[k][2][i] for k, i in fails])
    u = np.vstack([batches[k][3][i] for k, i in fails])
    ratio = np.array([judgements[k].ratio[i] for k, i in fails])
    rel = np.array([judgements[k].rel_error[i] for k, i in fails])
    extreme = extreme_mask(p, v, u, session.centres)
    guard = np.array([bool(refs[k].safeguard[i]) for k, i in fails])
    noise = (ratio <= NOISE_FACTOR) | (rel <= NOISE_RTOL)
    # Magnitude of each failing state; ordinary states first, the smallest first (stable: state order).
    mag = np.max(np.abs(np.hstack([p, v, u])), axis=1)
    rank = np.lexsort((mag, extreme))
    pick = rank[:RERUN_STATES]
    alone_fail = np.zeros(len(pick), bool)
    for m, r in enumerate(pick):
        alone_fail[m] = session.fails([*p[r], *v[r], *u[r]])
    rev = pick[::-1]
    jr, _, _ = session.judge_states(p[rev].copy(), v[rev].copy(), u[rev].copy())
    reord_fail = (jr.judged & (jr.ratio > 1.0))[::-1]
    classes = {"extreme": int(extreme.sum()), "ordinary": int((~extreme).sum()), "safeguard": int(guard.sum()),
               "noise": int(noise.sum()), "rerun": len(pick), "pass_alone": int((~alone_fail).sum()),
               "pass_reordered": int((~reord_fail).sum())}
    if session.problem.name == "joint" and session.problem.input_box is None:
        # The joint problem (17) has the disk ||u|| <= U_max: failing outputs outside it (beyond the
        # tolerance's rtol, and 2^-40 relative for rounding) point at a box or polygon in its place,
        # the usual way a QP solver is given the norm bound (a review: only "a wrong formula").
        got = np.vstack([gots[k][i] for k, i in fails])
        with np.errstate(over="ignore", invalid="ignore"):
            norm = np.hypot(got[:, 0], got[:, 1])
        lim = session.prm.u_max * (1.0 + max(session.tol.rtol, 2.0**-40))
        classes["norm_exceeded"] = int(np.count_nonzero(norm > lim))
    # Ordinary failures decide the class; extreme ones are reported beside it (failure_classes["extreme"]).
    ordn = ~extreme
    if classes["pass_alone"] or classes["pass_reordered"]:
        classification = "batch-dependent"
    elif extreme.all():
        classification = "extreme-magnitude-only"
    elif guard[ordn].all():
        classification = "safeguard-only"
    elif noise[ordn].all():
        classification = "noise-level"
    else:
        classification = "systematic"

    def is_extreme(st: Sequence[float]) -> bool:
        a = np.asarray(st, dtype=np.float64).reshape(1, 6)
        return bool(extreme_mask(a[:, 0:2], a[:, 2:4], a[:, 4:6], session.centres)[0])

    def shrunk(r: int, *, beyond_noise: bool = False) -> Counterexample:
        st = [*p[r], *v[r], *u[r]]
        name = batches[fk[r]][0]
        if shrink:
            anchor = (*session.centres[0], 0.0, 0.0, 0.0, 0.0)
            # An extreme counterexample stays extreme while it shrinks (else it would duplicate the
            # ordinary one); a systematic one stays beyond noise (else it shrank to a noise failure).
            keep = bool(extreme[r])
            fails = functools.partial(session.fails, beyond_noise=beyond_noise)
            pred = (lambda s_: fails(s_) and is_extreme(s_)) if keep else fails
            st = Shrinker(pred, anchor).shrink(st, seed)
            if not pred(st):  # a deterministic filter cannot get here: every accepted step re-checked it
                st = [*p[r], *v[r], *u[r]]
        c = session.counterexample(st, name)
        if c.error_over_tolerance <= 1.0:
            # The state passed when called once more for the report (a filter whose output is not a
            # function of its input): show it as it failed in its batch, unshrunk, not a passing "counterexample".
            k, i = int(fk[r]), int(fi[r])
            c = session.counterexample([*p[r], *v[r], *u[r]], name, alone=False,
                                       batch=(p, gots[k], raiseds[k], judgements[k], i))
        return c

    reproducible = [int(r) for m, r in enumerate(pick) if alone_fail[m]]
    ordinary = [r for r in reproducible if not extreme[r]]
    extremes = [r for r in reproducible if extreme[r]]
    if classification == "systematic":
        # The counterexample shows what made the run systematic: an ordinary failure beyond noise and
        # off the safeguard, not the smallest failing state whatever its kind (a review: a solver's
        # NaNs were "systematic" while the state shown was a 1.8x-tolerance noise failure, which
        # suggested loosening the tolerance). Beyond the re-run sample, the first few candidates.
        strong = [r for r in ordinary if not (noise[r] or guard[r])]
        if not strong:
            for r in (int(x) for x in rank[len(pick):len(pick) + RERUN_STATES]):
                if not (extreme[r] or noise[r] or guard[r]) and session.fails([*p[r], *v[r], *u[r]]):
                    strong = [r]
                    break
        ordinary = strong + [r for r in ordinary if r not in strong]
    first_strong = classification == "systematic" and bool(ordinary) and not (noise[ordinary[0]] or guard[ordinary[0]])
    if ordinary:
        cex = shrunk(ordinary[0], beyond_noise=first_strong)
        ext = shrunk(extremes[0]) if extremes else None
        if ext is None and extreme.any():
            # Extreme failures beyond the re-run sample: take the smallest of them.
            ext_idx = [int(r) for r in rank if extreme[r]]
            if ext_idx and session.fails([*p[ext_idx[0]], *v[ext_idx[0]], *u[ext_idx[0]]]):
                ext = shrunk(ext_idx[0])
    elif extremes:
        cex, ext = shrunk(extremes[0]), None
    else:
        # Nothing fails alone: report the state as it failed in its batch, unshrunk, and say so.
        r = int(pick[0])
        k, i = int(fk[r]), int(fi[r])
        cex = session.counterexample([*p[r], *v[r], *u[r]], batches[k][0], alone=False,
                                     batch=(p, gots[k], raiseds[k], judgements[k], i))
        ext = None
    ordn_worst = ((float(np.max(ratio[ordn])), float(np.max(rel[ordn]))) if ordn.any() else (0.0, 0.0))
    return classification, classes, cex, ext, ordn_worst


def _states_of(problem: Problem, names: Sequence[str], n_total: int, seed: int,
               prm: FilterParams) -> list[tuple[str, FloatArray, FloatArray, FloatArray]]:
    rng = np.random.default_rng([seed, 0x9C0F])  # 0x9C0F: this module's own stream, whatever else uses seed
    share, extra = divmod(n_total, len(names))
    obs = problem.obstacle_list(prm)
    batches = []
    for k, name in enumerate(names):
        n = share + (1 if k < extra else 0)
        parts = []
        # A scene: every stratum is sampled around each obstacle in turn (its rare regions are per obstacle).
        sub, rem = divmod(n, len(obs))
        for m, o in enumerate(obs):
            po = FilterParams(lam=prm.lam, u_max=prm.u_max, obstacle_center=o.center, obstacle_radius=o.radius,
                              eps=prm.eps)
            parts.append(_sample(name, sub + (1 if m < rem else 0), rng, po))
        ps, vs, us = (np.ascontiguousarray(np.vstack([q[j] for q in parts])) for j in range(3))
        batches.append((name, ps, vs, us))
    return batches


def _session(fn: Any, prm: FilterParams, *, scalar: bool, isolate: bool, timeout: float, problem: Problem,
             tol: Tolerance) -> _Session:
    if problem.scene and scalar:
        raise InvalidArgument("scalar=True is not available with a scene: the filter takes fn(p, v, u_nom, centers, "
                              "radii) on arrays")
    if isinstance(fn, CLibrary):
        if scalar:
            raise InvalidArgument("scalar applies to Python functions, not to a C library")
        caller = make_caller(None, scalar=False, isolate=isolate, timeout=timeout, c_library=(fn.path, fn.symbol, prm))
    else:
        caller = make_caller(fn, scalar=bool(scalar), isolate=isolate, timeout=timeout)
    return _Session(caller, problem, prm, tol)


def check_filter(
    fn: Callable[..., Any] | str | CLibrary,
    params: FilterParams | None = None,
    *,
    states: int = DEFAULT_STATES,
    seed: int = 0,
    scalar: bool = False,
    strata: Sequence[str] | None = None,
    shrink: bool = True,
    rtol: float | None = None,
    atol: float | None = None,
    tolerance: Tolerance | None = None,
    problem: Problem | None = None,
    isolate: bool = False,
    timeout: float = DEFAULT_TIMEOUT,
    budget: float | None = None,
    min_states: int | None = None,
    batch_size: int = DEFAULT_BATCH,
    progress: bool | None = False,
) -> ConformanceReport:
    """Check an implementation of the filter against the exact reference of ``problem``.

    Parameters
    ----------
    fn
        The implementation: a callable ``fn(p, v, u_nom) -> u`` on float64 arrays of shape
        ``(N, 2)`` (with a scene: ``fn(p, v, u_nom, centers, radii)``, ``centers (K, 2)``,
        ``radii (K,)``); with ``scalar=True``, ``fn(px, py, vx, vy, ux, uy) -> (ux, uy)``. Or
        ``"MODULE:FUNCTION"`` (imported; the way to isolate a closure-free function), or a
        :class:`CLibrary`. Its parameters are its own business: bind them with a closure.
    params
        The parameters ``fn`` implements; Table I when omitted.
    states
        Total number of states, split evenly over the strata (:data:`STRATA`); at most
        :data:`MAX_STATES`.
    seed
        Seed of the sweep and of the shrinking; the same seed gives the same report.
    scalar
        ``fn`` is a scalar function of six floats.
    strata
        Names from :data:`STRATA` (default: all).
    shrink
        Shrink the counterexample (default ``True``).
    rtol, atol, tolerance
        The stated tolerance (:class:`Tolerance`; ``rtol``/``atol`` build one); default: the strict model.
    problem
        The reference :class:`Problem` (default: the paper's filter).
    isolate
        Run ``fn`` in a spawned child process (``cbfverify check`` always does): a ``SystemExit``,
        ``os._exit``, crash or hang there raises :class:`~cbfverify.errors.FilterUnderTestError`.
    timeout
        Seconds per batch for the isolated ``fn``.
    budget
        Stop after this many seconds with a partial report (``inconclusive`` if fewer than
        ``min_states`` states were judged and none failed).
    min_states
        The minimum sample: fewer judged states, with none failing, make the report
        ``inconclusive`` (default :data:`MIN_STATES` = 1000, capped at the states a budget could
        judge, or, after a full sweep, at half the states sampled; states beyond the reference's
        range or where its problem is empty are not judged).
    batch_size
        States per call of ``fn``.
    progress
        Progress bar on stderr (``None``: if stderr is a terminal).

    Returns
    -------
    ConformanceReport
        ``passed`` is ``True`` when every judged state is within the tolerance model. Otherwise
        ``classification`` says what the failures look like and ``counterexample`` is the
        smallest-magnitude ordinary failing state, shrunk: :func:`hypothesis.find` (seeded, no
        database) searches and shrinks over a grid of simpler values around it (per coordinate: 0,
        the obstacle's coordinate, the value rounded to 1, 2, ... significant digits), then a greedy
        pass makes it locally minimal. The shrunk state is re-judged.

    Raises
    ------
    InvalidType
        If ``fn`` is not callable.
    InvalidArgument
        Invalid options (``states`` above :data:`MAX_STATES`: the message says how much
        memory they would take), or ``fn`` raises on a probe batch of ordinary states (a wrong signature).
    InvalidShape
        If ``fn`` returns something other than an ``(N, 2)`` array (or a pair).
    FilterUnderTestError
        The isolated ``fn`` terminated its process, crashed or timed out.
    VerificationError
        Not isolated, and the process flushes subnormals to zero after calling ``fn``.
    """
    t0 = time.perf_counter()
    prm = resolve_params(params)
    if not isinstance(prm, FilterParams):
        raise InvalidType(f"params={params!r} must be a FilterParams")
    prob = Problem() if problem is None else problem
    check_problem_params(prob, prm)
    tol = _tolerance(tolerance, rtol, atol)
    n_total = _check_int("states", states, 1)
    too_many = states_over_limit(n_total)
    if too_many:
        raise InvalidArgument(f"states={too_many}")
    seed = _check_int("seed", seed, 0)
    batch_size = _check_int("batch_size", batch_size, 1)
    if min_states is not None:
        min_states = _check_int("min_states", min_states, 1)
    budget = _check_seconds("budget", budget)
    timeout_s = _check_seconds("timeout", timeout)
    names = tuple(STRATA if strata is None else strata)
    unknown = [s for s in names if s not in STRATA]
    if unknown or not names:
        raise InvalidArgument(f"strata={strata!r}: each must be one of {STRATA}")
    batches = _states_of(prob, names, n_total, seed, prm)
    session = _session(fn, prm, scalar=scalar, isolate=isolate, timeout=timeout_s or DEFAULT_TIMEOUT, problem=prob,
                       tol=tol)
    try:
        # Ordinary states around the first obstacle of the problem (a scene's, not the parameters'
        # one, which a scene does not use: a scene far from the origin would otherwise put the probe
        # outside the filter's domain and blame the signature).
        o0 = prob.obstacle_list(prm)[0]
        pp = FilterParams(lam=prm.lam, u_max=prm.u_max, obstacle_center=o0.center, obstacle_radius=o0.radius,
                          eps=prm.eps)
        probe = sampling.sample("box", 4, np.random.default_rng([seed, 1]), pp)
        session.caller.probe(probe.p, probe.v, probe.u_nom, session.extra)
        return _run(session, batches, seed, shrink, t0, budget=budget, batch_size=batch_size, progress=progress,
                    min_states=min_states)
    finally:
        session.caller.close()


def _states_array(name: str, x: ArrayLike) -> FloatArray:
    a = np.asarray(x)
    if a.dtype.kind == "c":
        raise InvalidType(f"{name} has complex dtype {a.dtype}: states are real")
    if a.dtype.kind not in "fiu":
        raise InvalidType(f"{name} has dtype {a.dtype}: states must be real numbers")
    if a.ndim == 1 and a.shape[0] == 2:
        a = a.reshape(1, 2)
    if a.ndim != 2 or a.shape[1] != 2:
        raise InvalidShape(f"{name} has shape {a.shape}: expected (N, 2) (or (2,) for one state)")
    if a.shape[0] == 0:
        raise InvalidArgument(f"{name} has zero states: nothing to check (zero states is not a pass)")
    a = np.ascontiguousarray(a, dtype=np.float64)
    if not np.isfinite(a).all():
        raise InvalidArgument(f"{name} contains NaN or infinite values")
    return a


def check_states(
    fn: Callable[..., Any] | str | CLibrary,
    p: ArrayLike,
    v: ArrayLike,
    u_nom: ArrayLike,
    params: FilterParams | None = None,
    *,
    scalar: bool = False,
    shrink: bool = True,
    seed: int = 0,
    rtol: float | None = None,
    atol: float | None = None,
    tolerance: Tolerance | None = None,
    problem: Problem | None = None,
    isolate: bool = False,
    timeout: float = DEFAULT_TIMEOUT,
) -> ConformanceReport:
    """Judge ``fn`` on given states (shape ``(N, 2)`` each, ``N >= 1``) by the same tolerance model.

    For a user's own test suite, e.g. with the strategies of :mod:`cbfverify.strategies`.
    The report has a single stratum, ``"given"``.

    Raises
    ------
    InvalidShape
        An array is not ``(N, 2)`` (odd length, wrong axis) or the shapes differ.
    InvalidArgument
        Zero states, NaN or infinite values, or invalid options.
    InvalidType
        Complex or non-numeric arrays.
    """
    t0 = time.perf_counter()
    prm = resolve_params(params)
    if not isinstance(prm, FilterParams):
        raise InvalidType(f"params={params!r} must be a FilterParams")
    prob = Problem() if problem is None else problem
    check_problem_params(prob, prm)
    arrs = [_states_array(name, x) for name, x in (("p", p), ("v", v), ("u_nom", u_nom))]
    if not (arrs[0].shape == arrs[1].shape == arrs[2].shape):
        raise InvalidShape(f"p, v, u_nom must have the same shape, got {[a.shape for a in arrs]}")
    session = _session(fn, prm, scalar=scalar, isolate=isolate, timeout=_check_seconds("timeout", timeout)
                       or DEFAULT_TIMEOUT, problem=prob, tol=_tolerance(tolerance, rtol, atol))
    try:
        return _run(session, [("given", arrs[0], arrs[1], arrs[2])], _check_int("seed", seed, 0), shrink, t0,
                    budget=None, batch_size=max(1, arrs[0].shape[0]), progress=False, min_states=1)
    finally:
        session.caller.close()


def assert_conforms(
    fn: Callable[..., Any], p: ArrayLike, v: ArrayLike, u_nom: ArrayLike, params: FilterParams | None = None,
    *, scalar: bool = False, rtol: float | None = None, atol: float | None = None, problem: Problem | None = None,
) -> None:
    """Raise ``AssertionError`` (with the counterexample) unless ``fn`` conforms on these states.

    Meant for ``@given(cbfverify.strategies.states())`` tests; no shrinking here,
    hypothesis shrinks the state itself. Where none of the states can be judged (every one
    beyond the reference's range, or its problem empty), there is no evidence either way: inside
    a hypothesis test the example is rejected (as ``hypothesis.assume(False)`` would: hypothesis
    draws another, and reports the test unsatisfiable if too few can be judged); outside one,
    ``AssertionError`` says so.
    """
    rep = check_states(fn, p, v, u_nom, params, scalar=scalar, shrink=False, rtol=rtol, atol=atol, problem=problem)
    if rep.inconclusive and not rep.failures:
        import hypothesis

        if hypothesis.currently_in_test_context():
            hypothesis.reject()
    if not rep.passed:
        raise AssertionError(rep.summary())
