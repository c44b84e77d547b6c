"""Simulation of the rows: over a trial plan, over a trial set, and of one trial.

:func:`run_plan_rows` runs a :class:`TrialPlan` in chunks and reduces each row to a
:class:`RowSummary`; :func:`run_rows` gives the per-trial outcomes of an explicit trial set;
:func:`trajectory` one trial step by step.
"""

from __future__ import annotations

import dataclasses
import functools
import math
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np
from numpy.typing import NDArray

from cbfverify import _canary
from cbfverify.chunks import Chunk, Executor, callable_key, plan_groups, run_chunks
from cbfverify.errors import InvalidArgument
from cbfverify.filters import safety_filter, saturate
from cbfverify.interrupts import Interrupted
from cbfverify.model import barrier, barrier_rate
from cbfverify.montecarlo.kernels import (
    _A_ACTNOM,
    _A_ACTSAT,
    _A_FIRST,
    _A_MAXU,
    _A_MINH,
    _A_NACT,
    _A_NOM,
    _A_SAT,
    _INTEG,
    _NACC,
    _advance,
    _final_sample,
)
from cbfverify.montecarlo.limits import MAGNITUDE_LIMIT, check_finite_rows
from cbfverify.montecarlo.protocol import Protocol, TrialPlan, TrialSet
from cbfverify.montecarlo.rows import _MODES, Filter, Row, default_rows
from cbfverify.nominal import nominal_pd
from cbfverify.progress import Progress

__all__ = ["RowResult", "RowSummary", "Trajectory", "run_plan_rows", "run_rows", "trajectory"]


# Number of steps of the intersample check's record buffer: 64 steps x 10^4 trials x 8
# doubles = 41 MB, small enough for a shared 2-core machine, long enough that the per-chunk
# Python overhead (one min_h call) is amortized over 6.4e5 arcs.
_CHUNK = 64

# Trial-steps per call of the compiled kernel. Ctrl-C and SIGTERM reach Python only between
# two calls (numba code does not check for signals), so a call must be short: at ~30 ns per
# trial-step (the built-in rows on one core, 10^4 trials x 200 steps measured at 65 ms)
# 5e5 trial-steps are ~15 ms, ~50 ms on a loaded machine, well under the 0.2 s the stop may
# take; and long enough that the ~5 us of Python around a call is lost in it (< 0.1 %).
# Chunking cannot change a result: every trial is advanced by the same operations in the
# same order whatever the blocks (its state and accumulators are its own row of ``st`` and
# ``acc``), and the per-trial reductions across arcs are minima, which are exact in any order.
_CALL_BUDGET = 500_000


def _blocks(n: int, size: int) -> list[tuple[int, int]]:
    """``[(0, size), (size, 2 size), ..., (.., n)]``: the half-open blocks covering ``range(n)``."""
    return [(i, min(n, i + size)) for i in range(0, n, max(1, size))]


def _norm(a: NDArray[np.float64]) -> NDArray[np.float64]:
    # A command beyond ~1.3e154 overflows its square to inf, which is the norm's right reading
    # here: the trial is counted as having left float64 (RowResult.diverged) and the run refused
    # (limits.check_finite_rows), so numpy's warning would only come before that message.
    with np.errstate(over="ignore"):
        return np.sqrt(a[:, 0] * a[:, 0] + a[:, 1] * a[:, 1])


def integrate_step(st: NDArray[np.float64], p: NDArray[np.float64], v: NDArray[np.float64],
                   u: NDArray[np.float64], protocol: Protocol) -> None:
    """Advance ``st`` (``(n, 4)``: p, v) in place by one step of the protocol's integrator, ``u`` held.

    ``euler``: p += v dt, v += u dt; ``semi-implicit``: v first, then p with the new v;
    ``zoh``: the exact flow of (1) under the held ``u``. ``p``, ``v`` are the sample's copies.
    """
    dt = protocol.dt
    if protocol.integrator == "euler":
        st[:, 0:2] = p + v * dt
        st[:, 2:4] = v + u * dt
    elif protocol.integrator == "semi-implicit":
        st[:, 2:4] = v + u * dt
        st[:, 0:2] = p + st[:, 2:4] * dt
    else:
        st[:, 0:2] = p + v * dt + 0.5 * u * dt * dt
        st[:, 2:4] = v + u * dt


def row_output(u: object, n: int, name: str, k: int) -> NDArray[np.float64]:
    """A row's command for the ``n`` trials at step ``k`` as ``(n, 2)`` float64, or an error naming the row.

    A non-finite command would carry NaN into the state, where ``h < 0`` is False: the trial
    would silently never collide. A wrong shape would be broadcast or fail inside numpy.
    """
    try:
        a = np.asarray(u, dtype=np.float64)
    except (TypeError, ValueError) as err:
        raise InvalidArgument(f"row {name!r}: its filter returned {type(u).__name__} at step {k}, not a float "
                              f"array of shape ({n}, 2): {err}") from None
    if a.shape != (n, 2):
        raise InvalidArgument(f"row {name!r}: its filter returned shape {a.shape} at step {k} for {n} trials; "
                              f"expected ({n}, 2)")
    bad = ~np.isfinite(a).all(axis=1)
    if bad.any():
        i = int(np.flatnonzero(bad)[0])
        raise InvalidArgument(f"row {name!r}: its filter returned a non-finite command {a[i].tolist()} at step {k} "
                              f"(trial {i} of the call, {int(bad.sum())} such trials): a NaN state would never "
                              "count as a collision")
    return a


def _generic_step(st: NDArray[np.float64], goal: NDArray[np.float64], k: int, fn: Filter, protocol: Protocol,
                  acc: NDArray[np.float64], name: str = "row") -> NDArray[np.float64]:
    """One step of every trial for any row ``fn``; the numpy twin of :func:`_advance`. Returns the record."""
    prm = protocol.params
    ox, oy = prm.obstacle_center
    r = prm.obstacle_radius
    p = st[:, 0:2]
    v = st[:, 2:4]
    dx = p[:, 0] - ox
    dy = p[:, 1] - oy
    with np.errstate(over="ignore", invalid="ignore"):  # a position beyond float64: as in _norm
        h = dx * dx + dy * dy - r * r
    np.minimum(acc[:, 0], h, out=acc[:, 0])
    acc[(h < 0.0) & (acc[:, 1] < 0.0), 1] = k
    un = nominal_pd(p, v, goal, protocol.kp, protocol.kd)
    us = saturate(un, prm.u_max)
    u = row_output(fn(p, v, un, prm), p.shape[0], name, k)
    if protocol.clip:
        u = saturate(u, prm.u_max)
    dn = _norm(u - un)
    ds = _norm(u - us)
    acc[:, 2] += dn
    acc[:, 3] += ds
    act = ds > 0.0
    acc[act, 4] += 1.0
    acc[act, 5] += dn[act]
    acc[act, 6] += ds[act]
    np.maximum(acc[:, 7], _norm(u), out=acc[:, 7])
    rec = np.hstack([st, u, un])
    integrate_step(st, p, v, u, protocol)
    return rec


@dataclass(frozen=True, slots=True)
class RowResult:
    r"""Per-trial outcome of one row over a :class:`TrialSet`.

    Attributes
    ----------
    collided
        Whether the trial collided under the protocol's ``collision`` reading.
    first_step
        Index k of the first sample (``sample``) or arc ``[t_k, t_k + dt]`` (``intersample``)
        with h < 0; -1 where the trial did not collide.
    min_h
        Minimum of h over the samples (``sample``) or over the arcs (``intersample``).
    min_h_sampled
        Minimum of h over the samples only.
    int_nominal, int_saturated
        Per-trial mean over all steps of :math:`\|u - u_{nom}\|` and :math:`\|u - \tilde u\|`.
    active_steps, active_nominal, active_saturated
        Number of steps with :math:`u \ne \tilde u`, and the two sums over those steps.
    max_norm
        Largest :math:`\|u\|` applied.
    """

    name: str
    collided: NDArray[np.bool_]
    first_step: NDArray[np.int64]
    min_h: NDArray[np.float64]
    min_h_sampled: NDArray[np.float64]
    int_nominal: NDArray[np.float64]
    int_saturated: NDArray[np.float64]
    active_steps: NDArray[np.int64]
    active_nominal: NDArray[np.float64]
    active_saturated: NDArray[np.float64]
    max_norm: NDArray[np.float64]
    seconds: float = 0.0

    def __len__(self) -> int:
        return int(self.collided.shape[0])

    @property
    def diverged(self) -> int:
        """Trials whose closed loop left float64.

        A mean intervention, active sum or the largest norm above ``limits.MAGNITUDE_LIMIT``, or
        NaN (:func:`cbfverify.montecarlo.limits.check_finite_rows`); :class:`RowSummary` adds the
        chunks' counts.
        """
        fields = np.column_stack([np.asarray(getattr(self, f), dtype=np.float64) for f in (*MOMENT_FIELDS, "max_norm")])
        # "not <=": NaN counts too.
        return int(np.count_nonzero(~(np.abs(fields) <= MAGNITUDE_LIMIT).all(axis=1)))


def _run_row(trials: TrialSet, protocol: Protocol, row: Row, bar: Any = None) -> RowResult:
    t0 = time.perf_counter()
    n = len(trials)
    prm = protocol.params
    ox, oy = prm.obstacle_center
    st = np.ascontiguousarray(np.hstack([trials.p0, trials.v0]))
    goal = np.ascontiguousarray(trials.goal)
    acc = np.zeros((n, _NACC))
    acc[:, _A_MINH] = np.inf
    acc[:, _A_FIRST] = -1.0
    between = protocol.collision == "intersample"
    arc_min = np.full(n, np.inf)
    arc_first = np.full(n, -1, dtype=np.int64)
    min_h = _min_h() if between else None
    mode = _MODES.get(row.fn)
    steps = protocol.n_steps
    chunk = _CHUNK if between else max(1, min(steps, 200, _CALL_BUDGET // max(n, 1)))
    # Trials per kernel call: all of them when a chunk of steps fits the budget, else blocks.
    block = max(1, min(n, _CALL_BUDGET // chunk))
    cand = np.empty((min(n, block) * chunk, 8)) if (between and mode is not None) else np.empty((0, 8))
    no_rec = np.empty((0, 0, 8))
    _canary.ensure("montecarlo")

    def take_arcs(arcs: NDArray[np.float64], offset: int) -> None:
        # Fold the exact between-sample minima of ``arcs`` (trial numbers from ``offset``) into the trials'.
        if min_h is None or not len(arcs):
            return
        hm, _tau = min_h(arcs[:, 2:4], arcs[:, 4:6], arcs[:, 6:8], protocol.dt, prm)
        hm = np.asarray(hm, dtype=np.float64).reshape(-1)
        ii = arcs[:, 0].astype(np.int64) + offset
        np.minimum.at(arc_min, ii, hm)
        neg = hm < 0.0
        kneg = arcs[neg, 1].astype(np.int64)
        # First negative arc per trial: the chunks of steps come in step order, so the first
        # chunk with a negative arc of a trial sets it; within a chunk, the least step wins.
        big = np.iinfo(np.int64).max
        tmp = np.full(n, big, dtype=np.int64)
        np.minimum.at(tmp, ii[neg], kneg)
        fresh = (tmp < big) & (arc_first < 0)
        arc_first[fresh] = tmp[fresh]

    for k0 in range(0, steps, chunk):
        k1 = min(steps, k0 + chunk)
        if mode is not None:
            for i0, i1 in _blocks(n, block):
                # Row slices of C-contiguous arrays are C-contiguous views: updated in place, no recompilation.
                nc = _advance(st[i0:i1], goal[i0:i1], k0, k1, mode, _INTEG[protocol.integrator], protocol.clip,
                              protocol.dt, protocol.kp, protocol.kd, prm.lam, prm.u_max, ox, oy,
                              prm.obstacle_radius, prm.eps, acc[i0:i1], no_rec, False, cand, between)
                if between:  # the kernel numbers the trials of its block from 0
                    take_arcs(cand[:nc], i0)
                if bar is not None:
                    bar.advance((i1 - i0) * (k1 - k0))
            continue
        recs = [_generic_step(st, goal, k, row.fn, protocol, acc, row.name) for k in range(k0, k1)]
        if between:
            rec = np.stack(recs, axis=1).reshape(-1, 8)
            ii = np.repeat(np.arange(n), k1 - k0)
            kk = np.tile(np.arange(k0, k1), n)
            take_arcs(np.column_stack([ii, kk, rec[:, 0:6]]), 0)
        if bar is not None:
            bar.advance(n * (k1 - k0))
    _final_sample(st, acc, steps, ox, oy, prm.obstacle_radius)
    first_sample = acc[:, _A_FIRST].astype(np.int64)
    if between:
        # The arcs include their left ends (the samples); the final sample x(T) is the right
        # end of the last arc. An arc k ending inside the obstacle dips below 0 on [t_k, t_k+dt].
        first = np.where(arc_first >= 0, arc_first, np.where(first_sample >= 0, first_sample - 1, -1))
        mh = np.minimum(arc_min, acc[:, _A_MINH])
    else:
        first = first_sample
        mh = acc[:, _A_MINH].copy()
    return RowResult(
        name=row.name, collided=first >= 0, first_step=first, min_h=mh, min_h_sampled=acc[:, _A_MINH].copy(),
        int_nominal=acc[:, _A_NOM] / steps, int_saturated=acc[:, _A_SAT] / steps,
        active_steps=acc[:, _A_NACT].astype(np.int64), active_nominal=acc[:, _A_ACTNOM].copy(),
        active_saturated=acc[:, _A_ACTSAT].copy(), max_norm=acc[:, _A_MAXU].copy(),
        seconds=time.perf_counter() - t0,
    )


def run_rows(trials: TrialSet, protocol: Protocol, rows: Sequence[Row] | None = None, *,
             progress: Progress | None = None) -> dict[str, RowResult]:
    """Simulate every row on every trial of an explicit trial set, in this process (Section V-C).

    The per-trial outcomes of a small set (tests, the kernel self-check, the sweep's chunks); the
    study itself runs :func:`run_plan_rows`, which never holds every trial.

    Parameters
    ----------
    trials
        Initial conditions (:func:`draw_trials`, :meth:`TrialPlan.block`).
    protocol
        The reading of the protocol.
    rows
        Controllers; :func:`default_rows` when omitted.
    progress
        Progress reporter (one bar per row, in trial-steps).

    Returns
    -------
    dict
        Row name -> :class:`RowResult`.

    Raises
    ------
    cbfverify.interrupts.Interrupted
        On Ctrl-C or SIGTERM (a ``KeyboardInterrupt``), ``partial`` the dict of the rows that
        finished (each over every trial; the row in progress is dropped); the
        compiled kernel is called in blocks of ``_CALL_BUDGET`` trial-steps so that the
        signal is seen within milliseconds.
    """
    rows = _distinct(rows)
    progress = Progress(enabled=False) if progress is None else progress
    out: dict[str, RowResult] = {}
    for row in rows:
        try:
            with progress.stage(f"{row.name} ({protocol.label()})", total=len(trials) * protocol.n_steps,
                                unit="step") as bar:
                out[row.name] = _run_row(trials, protocol, row, bar)
        except KeyboardInterrupt:
            # The row in progress is dropped: a rate over part of the trials would not be paired
            # with the other rows' (Table II compares the rows on the same trials).
            raise Interrupted(dict(out), f"interrupted after {len(out)} of {len(rows)} rows") from None
    return out


def _distinct(rows: Sequence[Row] | None) -> tuple[Row, ...]:
    rows = default_rows() if rows is None else tuple(rows)
    names = [r.name for r in rows]
    if len(set(names)) != len(names):
        raise InvalidArgument(f"row names must be distinct, got {names}")
    return rows


_ROW_FIELDS = ("collided", "first_step", "min_h", "min_h_sampled", "int_nominal", "int_saturated", "active_steps",
               "active_nominal", "active_saturated", "max_norm")
#: The per-trial quantities whose moments a :class:`RowSummary` keeps, over the successful trials:
#: the two per-trial mean interventions, the two sums over active steps, and the active-step count.
MOMENT_FIELDS = ("int_nominal", "int_saturated", "active_nominal", "active_saturated", "active_steps")
#: Version of a chunk result of :func:`run_plan_rows` (part of its checkpoint key).
_SUMMARY_LAYOUT = 2  # 2: "diverged"


def _moments(x: NDArray[np.float64]) -> tuple[int, NDArray[np.float64], NDArray[np.float64]]:
    """``(count, mean, centred cross-product matrix)`` of the rows of ``x`` (``(m, k)``)."""
    m = int(x.shape[0])
    if m == 0:
        return 0, np.zeros(x.shape[1]), np.zeros((x.shape[1], x.shape[1]))
    mean = x.mean(axis=0)
    d = x - mean
    return m, mean, d.T @ d


def _merge(a: tuple[int, NDArray[np.float64], NDArray[np.float64]],
           b: tuple[int, NDArray[np.float64], NDArray[np.float64]]
           ) -> tuple[int, NDArray[np.float64], NDArray[np.float64]]:
    """Two ``_moments`` of disjoint sets combined.

    Chan, Golub and LeVeque's pairwise update: no cancellation of large sums, so the standard
    deviations of 10^9 trials keep their digits.
    """
    na, ma, ca = a
    nb, mb, cb = b
    if nb == 0:
        return a
    if na == 0:
        return b
    n = na + nb
    d = mb - ma
    return n, ma + d * (nb / n), ca + cb + np.outer(d, d) * (na * nb / n)


@dataclass(frozen=True, slots=True)
class RowSummary:
    r"""One row over a whole :class:`TrialPlan`, reduced chunk by chunk to what the reports use.

    Everything Table II, the mean intervention, the attribution and the claims need, in memory
    independent of the number of trials except ``collided_trials`` (the collisions of a row whose
    collisions are attributed, a few per thousand for the paper's filter) and the optional
    per-trial columns of the CSV.

    Attributes
    ----------
    trials, collisions
        Trials run and trials that collided (the protocol's ``collision`` reading).
    successes, mean, comoment
        Over the successful (non-colliding) trials: their count, the mean of each of
        :data:`MOMENT_FIELDS` and the centred cross-product matrix (sums of products of the
        deviations), merged over chunks in chunk order (:func:`_merge`).
    active_steps_total
        Active steps summed over the successful trials (an exact integer).
    min_h, max_norm
        Least h and largest applied ``||u||`` over every trial.
    starts_outside_s2, collisions_outside_s2
        Trials whose start has z(0) < 0 (outside the second-order safe set S2), and those of them that collided.
    collided_trials, collided_first_step
        Trial numbers and first collision steps of the collisions (``None`` unless kept).
    collided, min_h_trials
        Per-trial collision flags and least h (``None`` unless ``per_trial``; the CSV needs them).
    """

    name: str
    trials: int
    collisions: int
    successes: int
    mean: NDArray[np.float64]
    comoment: NDArray[np.float64]
    active_steps_total: int
    min_h: float
    max_norm: float
    starts_outside_s2: int
    collisions_outside_s2: int
    collided_trials: NDArray[np.int64] | None = None
    collided_first_step: NDArray[np.int64] | None = None
    collided: NDArray[np.bool_] | None = None
    min_h_trials: NDArray[np.float64] | None = None
    seconds: float = 0.0
    #: The row's function (:func:`cbfverify.chunks.callable_key`: a partial with its arguments).
    function: str = ""
    #: Trials whose closed loop left the float64 range (a norm or intervention above
    #: ``limits.MAGNITUDE_LIMIT`` or not finite); see
    #: :func:`cbfverify.montecarlo.limits.check_finite_rows`.
    diverged: int = 0

    def __post_init__(self) -> None:
        k = len(MOMENT_FIELDS)
        if not 0 <= self.collisions <= self.trials or self.successes != self.trials - self.collisions:
            raise InvalidArgument(f"RowSummary: need 0 <= collisions <= trials and successes = trials - collisions, "
                                  f"got {self.collisions}, {self.trials}, {self.successes}")
        if np.shape(self.mean) != (k,) or np.shape(self.comoment) != (k, k):
            raise InvalidArgument(f"RowSummary: mean must be ({k},) and comoment ({k}, {k})")

    def __len__(self) -> int:
        return self.trials

    @property
    def collisions_inside_s2(self) -> int:
        """Collisions from starts inside S2 (z(0) >= 0)."""
        return self.collisions - self.collisions_outside_s2

    def first_steps(self) -> dict[int, int]:
        """Trial number -> first collision step, of the kept collisions."""
        if self.collided_trials is None or self.collided_first_step is None:
            raise InvalidArgument(f"row {self.name!r} did not keep its collisions")
        return dict(zip(self.collided_trials.tolist(), self.collided_first_step.tolist(), strict=True))

    @classmethod
    def of(cls, result: RowResult, trials: TrialSet | None = None, protocol: Protocol | None = None, *,
           keep: bool = True, per_trial: bool = False) -> RowSummary:
        """The summary of a :class:`RowResult` (one chunk); S2 counts need ``trials`` and ``protocol``."""
        return cls.merge(result.name, [_summary_chunk(result, trials, protocol, 0, keep, per_trial)],
                         result.seconds)

    @classmethod
    def merge(cls, name: str, parts: Sequence[dict[str, Any]], seconds: float = 0.0) -> RowSummary:
        """The summary of a row from its chunk results (:func:`_summary_chunk`), in chunk order."""
        k = len(MOMENT_FIELDS)
        mom: tuple[int, NDArray[np.float64], NDArray[np.float64]] = (0, np.zeros(k), np.zeros((k, k)))
        for p in parts:
            mom = _merge(mom, (int(p["successes"]), np.asarray(p["mean"], dtype=np.float64),
                               np.asarray(p["comoment"], dtype=np.float64)))

        def cat(key: str, dtype: Any) -> Any:
            if not parts or any(p.get(key) is None for p in parts):
                return None
            return np.concatenate([np.asarray(p[key], dtype=dtype).reshape(-1) for p in parts])

        return cls(
            name=name, trials=sum(int(p["trials"]) for p in parts), collisions=sum(int(p["collisions"]) for p in parts),
            successes=mom[0], mean=mom[1], comoment=mom[2],
            active_steps_total=sum(int(p["active_steps_total"]) for p in parts),
            min_h=min((float(p["min_h"]) for p in parts), default=math.inf),
            max_norm=max((float(p["max_norm"]) for p in parts), default=0.0),
            starts_outside_s2=sum(int(p["starts_outside_s2"]) for p in parts),
            collisions_outside_s2=sum(int(p["collisions_outside_s2"]) for p in parts),
            collided_trials=cat("collided_trials", np.int64), collided_first_step=cat("collided_first_step", np.int64),
            collided=cat("collided", np.bool_), min_h_trials=cat("min_h_trials", np.float64), seconds=seconds,
            diverged=sum(int(p.get("diverged", 0)) for p in parts),
        )


def _summary_chunk(res: RowResult, trials: TrialSet | None, protocol: Protocol | None, offset: int, keep: bool,
                   per_trial: bool) -> dict[str, Any]:
    """What a chunk sends back: counts, moments, and the collisions (``keep``) or every trial (``per_trial``)."""
    ok = ~res.collided
    x = np.column_stack([np.asarray(getattr(res, f), dtype=np.float64)[ok] for f in MOMENT_FIELDS])
    diverged = res.diverged
    # A trial that left float64 makes the moments inf - inf; it is counted (diverged) and the run
    # refused (limits.check_finite_rows), so numpy's RuntimeWarning would only repeat it.
    with np.errstate(all="ignore"):
        m, mean, com = _moments(x)
    if trials is not None and protocol is not None:
        prm = protocol.params
        outside = (barrier_rate(trials.p0, trials.v0, prm) + prm.lam * barrier(trials.p0, prm)) < 0.0
    else:
        outside = np.zeros(len(res), dtype=bool)
    hit = np.flatnonzero(res.collided)
    return {
        "trials": len(res), "collisions": int(hit.size), "successes": m, "mean": mean, "comoment": com,
        "active_steps_total": int(res.active_steps[ok].sum()),
        "min_h": float(res.min_h.min()) if len(res) else math.inf,
        "max_norm": float(res.max_norm.max()) if len(res) else 0.0,
        "starts_outside_s2": int(np.count_nonzero(outside)),
        "collisions_outside_s2": int(np.count_nonzero(outside & res.collided)),
        "collided_trials": (hit + offset).astype(np.int64) if keep else None,
        "collided_first_step": res.first_step[hit].astype(np.int64) if keep else None,
        "collided": res.collided.copy() if per_trial else None,
        "min_h_trials": res.min_h.copy() if per_trial else None,
        "diverged": diverged,
    }


def _plan_chunk(chunk: Chunk, *, plan: TrialPlan, protocol: Protocol, row: Row, keep: bool,
                per_trial: bool) -> dict[str, Any]:
    # runs on a worker: the chunk draws its own trials from its own seed (TrialPlan.block)
    trials = plan.block(chunk.index, protocol)
    return _summary_chunk(_run_row(trials, protocol, row), trials, protocol, chunk.start, keep, per_trial)


def run_plan_rows(plan: TrialPlan, protocol: Protocol, rows: Sequence[Row] | None = None, *,
                  progress: Progress | None = None, executor: Executor | None = None,
                  keep: Sequence[str] | None = None, per_trial: bool = False) -> dict[str, RowSummary]:
    """Simulate every row on every trial of ``plan``, chunk by chunk, and reduce each row to a :class:`RowSummary`.

    Each chunk of ``plan.chunk`` trials is one task of :func:`cbfverify.chunks.run_chunks`: it draws
    its trials from its own seed (:meth:`TrialPlan.block`), simulates them, and returns a few
    hundred bytes (counts, moments, the kept collisions). The client never holds every trial; the
    results are reduced in chunk order, so the summary is the same on every executor.

    Parameters
    ----------
    plan
        The trials.
    protocol
        The reading of the protocol (the goal box of the draw, the simulation).
    rows
        Controllers; :func:`default_rows` when omitted.
    progress
        Progress reporter (one bar per row, in chunks).
    executor
        Where the chunks run (default: in process), checkpointed if it has a checkpoint.
    keep
        Rows whose collisions (trial numbers, first steps) are kept; default the rows marked ``attribute``.
    per_trial
        Also keep every trial's collision flag and least h (what the per-trial CSV needs; memory O(trials)).

    Raises
    ------
    cbfverify.interrupts.Interrupted
        On Ctrl-C or SIGTERM, ``partial`` the dict of the rows that finished; with a
        checkpointing executor the finished chunks of the row in progress are kept there.
    """
    rows = _distinct(rows)
    progress = Progress(enabled=False) if progress is None else progress
    kept = {r.name for r in rows if r.attribute} if keep is None else set(keep)
    out: dict[str, RowSummary] = {}
    for row in rows:
        t0 = time.perf_counter()
        label = f"{row.name} ({protocol.label()})"
        chunks = plan_groups(f"montecarlo-{row.name}-{protocol.label()}" + ("+trials" if per_trial else ""),
                             {"": plan.n}, plan.chunk, plan.seed)
        # the row's function with a partial's arguments (callable_key): a checkpoint of the same
        # row name with another sample period or margin method is refused
        fn_key = callable_key(row.fn)
        key = {"protocol": protocol.to_dict(), "trials": plan.to_key(), "row": row.name, "fn": fn_key,
               "layout": _SUMMARY_LAYOUT, "keep": row.name in kept, "per_trial": per_trial}
        fn = functools.partial(_plan_chunk, plan=plan, protocol=protocol, row=row, keep=row.name in kept,
                               per_trial=per_trial)
        try:
            run = run_chunks(fn, chunks, executor=executor, key=key, progress=progress, label=label)
        except KeyboardInterrupt:
            raise Interrupted(dict(out), f"interrupted after {len(out)} of {len(rows)} rows") from None
        out[row.name] = dataclasses.replace(RowSummary.merge(row.name, run.results, time.perf_counter() - t0),
                                            function=fn_key)
        # Before another row or the attribution runs on a closed loop that left float64.
        check_finite_rows({row.name: out[row.name]}, protocol)
    return out


@dataclass(frozen=True, slots=True)
class Trajectory:
    """One trial, step by step.

    ``t``, ``h`` (n+1,) and ``p``, ``v`` (n+1, 2) at the samples; the commands of each step
    ``u`` (applied), ``u_nom``, ``u_sat`` (n, 2).
    """

    t: NDArray[np.float64]
    p: NDArray[np.float64]
    v: NDArray[np.float64]
    u: NDArray[np.float64]
    u_nom: NDArray[np.float64]
    u_sat: NDArray[np.float64]
    h: NDArray[np.float64]


def trajectory(p0: Any, v0: Any, goal: Any, protocol: Protocol, fn: Filter = safety_filter) -> Trajectory:
    """Simulate one trial of row ``fn`` and return the whole trajectory (same arithmetic as :func:`run_rows`)."""
    trials = TrialSet(np.array([p0], dtype=np.float64), np.array([v0], dtype=np.float64),
                      np.array([goal], dtype=np.float64))
    prm = protocol.params
    ox, oy = prm.obstacle_center
    n = protocol.n_steps
    st = np.hstack([trials.p0, trials.v0])
    acc = np.zeros((1, _NACC))
    acc[:, 0] = np.inf
    acc[:, 1] = -1.0
    mode = _MODES.get(fn)
    _canary.ensure("montecarlo")
    if mode is not None:
        rec3 = np.empty((1, n, 8))
        _advance(st, trials.goal, 0, n, mode, _INTEG[protocol.integrator], protocol.clip, protocol.dt, protocol.kp,
                 protocol.kd, prm.lam, prm.u_max, ox, oy, prm.obstacle_radius, prm.eps, acc, rec3, True,
                 np.empty((0, 8)), False)
        rec = rec3[0]
    else:
        rec = np.vstack([_generic_step(st, trials.goal, k, fn, protocol, acc) for k in range(n)])
    p = np.vstack([rec[:, 0:2], st[:, 0:2]])
    v = np.vstack([rec[:, 2:4], st[:, 2:4]])
    d = p - np.asarray(prm.obstacle_center)
    h = d[:, 0] * d[:, 0] + d[:, 1] * d[:, 1] - prm.obstacle_radius ** 2
    return Trajectory(t=np.arange(n + 1, dtype=np.float64) * protocol.dt, p=p, v=v, u=rec[:, 4:6].copy(),
                      u_nom=rec[:, 6:8].copy(), u_sat=saturate(rec[:, 6:8], prm.u_max), h=h)


def _min_h() -> Callable[..., tuple[NDArray[np.float64], NDArray[np.float64]]]:
    """``cbfverify.intersample.min_h`` (helper B's exact between-sample minimum)."""
    try:
        from cbfverify.intersample import min_h  # type: ignore[import-not-found,unused-ignore]
    except ImportError as err:
        raise InvalidArgument("collision='intersample' needs cbfverify.intersample.min_h, "
                              "which is not installed") from err
    return min_h  # type: ignore[no-any-return]
