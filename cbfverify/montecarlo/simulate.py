"""Simulation of the rows over a trial set (:func:`run_rows`) and of one trial (:func:`trajectory`)."""

from __future__ import annotations

import functools
import hashlib
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np
from numpy.typing import NDArray

from cbfverify import _canary
from cbfverify.chunks import Chunk, Executor, plan_groups, run_chunks
from cbfverify.errors import InvalidArgument
from cbfverify.filters import safety_filter, saturate
from cbfverify.interrupts import Interrupted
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
from cbfverify.montecarlo.protocol import Protocol, TrialSet
from cbfverify.montecarlo.rows import _MODES, Filter, Row, default_rows
from cbfverify.nominal import nominal_pd
from cbfverify.progress import Progress

__all__ = ["RowResult", "Trajectory", "run_rows", "trajectory"]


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


def _generic_step(st: NDArray[np.float64], goal: NDArray[np.float64], k: int, fn: Filter, protocol: Protocol,
                  acc: NDArray[np.float64]) -> NDArray[np.float64]:
    """One step of every trial for any row ``fn``; the numpy twin of :func:`_advance`. Returns the record."""
    prm = protocol.params
    ox, oy = prm.obstacle_center
    r = prm.obstacle_radius
    p = st[:, 0:2]
    v = st[:, 2:4]
    dx = p[:, 0] - ox
    dy = p[:, 1] - oy
    h = dx * dx + dy * dy - r * r
    np.minimum(acc[:, 0], h, out=acc[:, 0])
    acc[(h < 0.0) & (acc[:, 1] < 0.0), 1] = k
    un = nominal_pd(p, v, goal, protocol.kp, protocol.kd)
    us = saturate(un, prm.u_max)
    u = np.asarray(fn(p, v, un, prm), dtype=np.float64).reshape(-1, 2)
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
        recs = [_generic_step(st, goal, k, row.fn, protocol, acc) for k in range(k0, k1)]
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
             progress: Progress | None = None, executor: Executor | None = None) -> dict[str, RowResult]:
    """Simulate every row on every trial (Section V-C).

    Parameters
    ----------
    trials
        Initial conditions (:func:`draw_trials`).
    protocol
        The reading of the protocol.
    rows
        Controllers; :func:`default_rows` when omitted.
    progress
        Progress reporter (one bar per row, in trial-steps; in chunks with an ``executor``).
    executor
        Run each row in chunks of :data:`TRIAL_CHUNK` trials on this :mod:`cbfverify.chunks` executor
        (in process or on Dask, checkpointed if it has a checkpoint). Every trial is simulated on
        its own, so the chunked rows are bit for bit those of the single call.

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
    rows = default_rows() if rows is None else tuple(rows)
    names = [r.name for r in rows]
    if len(set(names)) != len(names):
        raise InvalidArgument(f"row names must be distinct, got {names}")
    progress = Progress(enabled=False) if progress is None else progress
    out: dict[str, RowResult] = {}
    for row in rows:
        try:
            if executor is not None:
                out[row.name] = _run_row_chunked(trials, protocol, row, executor, progress)
                continue
            with progress.stage(f"{row.name} ({protocol.label()})", total=len(trials) * protocol.n_steps,
                                unit="step") as bar:
                out[row.name] = _run_row(trials, protocol, row, bar)
        except KeyboardInterrupt:
            # The row in progress is dropped: a rate over part of the trials would not be paired
            # with the other rows' (Table II compares the rows on the same trials). With a
            # checkpointing executor its finished chunks are kept there, for a resumed run.
            raise Interrupted(dict(out), f"interrupted after {len(out)} of {len(rows)} rows") from None
    return out


#: Trials per chunk of a chunked row (:func:`run_rows` with an executor): ~0.1-1 s of simulation.
TRIAL_CHUNK = 500
_ROW_FIELDS = ("collided", "first_step", "min_h", "min_h_sampled", "int_nominal", "int_saturated", "active_steps",
               "active_nominal", "active_saturated", "max_norm")


def _row_chunk(chunk: Chunk, *, trials: TrialSet, protocol: Protocol, row: Row) -> dict[str, Any]:
    # runs on a worker: the chunk's trials are a contiguous index range of the whole set
    part = _run_row(trials.subset(np.arange(chunk.start, chunk.start + chunk.size)), protocol, row)
    return {f: getattr(part, f) for f in _ROW_FIELDS}


def _run_row_chunked(trials: TrialSet, protocol: Protocol, row: Row, executor: Executor,
                     progress: Progress) -> RowResult:
    t0 = time.perf_counter()
    # The trials are drawn from the root seed (draw_trials) as in a single run, so a chunked run
    # reproduces the documented numbers; chunks only split the trial range and draw nothing.
    plan = plan_groups(f"montecarlo-{row.name}-{protocol.label()}", {"": len(trials)}, TRIAL_CHUNK,
                       trials.seed or 0)
    digest = hashlib.sha256(b"".join(np.ascontiguousarray(a).tobytes()
                                     for a in (trials.p0, trials.v0, trials.goal))).hexdigest()
    fn_name = f"{getattr(row.fn, '__module__', '?')}.{getattr(row.fn, '__qualname__', repr(row.fn))}"
    key = {"protocol": protocol.to_dict(), "trials_sha256": digest, "row": row.name, "fn": fn_name}
    run = run_chunks(functools.partial(_row_chunk, trials=trials, protocol=protocol, row=row), plan,
                     executor=executor, key=key, progress=progress, label=f"{row.name} ({protocol.label()})")
    cat = {f: np.concatenate([r[f] for r in run.results]) for f in _ROW_FIELDS}
    return RowResult(name=row.name, **cat, seconds=time.perf_counter() - t0)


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
