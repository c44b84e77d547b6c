r"""Per-state cost of the several-obstacle filter against ``safety_filter``, warm-started OSQP and DAQP.

Behind ``cbfverify bench --obstacles K`` and ``benchmarks/bench_multi.py``. For each K it times,
in one process and on the same states (:func:`cbfverify.checks.multi.random_scene`: near the
obstacles, where constraints bind):

* ``safety_filter``: the single-obstacle reference (numba kernel) with the first obstacle,
  batch call: the cost of one closed-form projection;
* ``multi_filter``: the compiled several-obstacle kernels, batch call, with and without the
  norm bound (17) (for K >= 2 the KKT-certified fast path of :mod:`cbfverify._multi_fast`, with
  the fraction of rows it sends to ``multi_rows``, and with the disk also
  :mod:`cbfverify._multi_disk`; the rows left go to :mod:`cbfverify._multi_kernels`); and the
  numpy path they replaced
  (``multi._multi_filter_numpy``) for the record;
* ``osqp-warm``: OSQP set up once and warm-started (``update`` of q, l and A, eps 1e-10,
  polishing), one solve per state;
* ``daqp``: DAQP's workspace (``daqp.Model``) set up once, ``update`` of f, A and the lower
  bounds, one solve per state (DAQP is a dual active-set solver, the natural QP baseline for a
  small dense problem; optional dependency, the ``bench`` extra).

The QP solvers are timed through their Python interfaces, one call per state, as a user of them
would call them on a stream of states; every state's arguments are built before the timed sweep
(vectorised), so that the sweep holds the solvers' ``update`` and ``solve`` and nothing of ours.
For context the rows also carry each solver's own time per state as it reports it
(``osqp_own_run_ns``: OSQP's ``info.run_time``; ``daqp_own_solve_ns``: DAQP's ``solve_time``),
the medians over the states: most of a per-state call is the interface, not the solve, and the
goals are stated against the per-state call.

Both QP solvers solve exactly the half-plane problem of :func:`cbfverify.multi.multi_filter`:
:math:`\min_u \tfrac12\|u\|^2 - \tilde u^\top u` s.t. :math:`A_k u \ge b_k` for the guarded
obstacles (a row with :math:`\|A_k\|^2 < \epsilon` gets the lower bound :math:`-\infty`), and
their answers are compared with ``multi_filter``'s on the feasible states (``*_max_dev``).

Every time is the best of ``repeat`` runs (the least noisy estimate on a shared machine); the
batch methods and the QP sweeps are timed interleaved, in the same rounds, so that a change of
machine load hits both sides of every ratio (the numpy path, kept for the record, is timed after).
The goals of issue 18 (K = 1 within 2x of ``safety_filter``, K = 8 within 15x, and at K = 8 at
least 100x faster per state than OSQP and DAQP) are reported as measured, met or not.
"""

from __future__ import annotations

import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from typing import Any

import numpy as np
import scipy.sparse as sp
from numpy.typing import NDArray

from cbfverify import bench, multi
from cbfverify.errors import InvalidArgument
from cbfverify.filters import safety_filter, saturate
from cbfverify.multi import Obstacle, multi_constraints, multi_filter
from cbfverify.params import FilterParams, resolve_params

__all__ = ["GOALS", "MAX_OBSTACLES", "PARTS", "MultiBenchRow", "daqp_available", "fast_path_parts",
           "fast_path_parts_table", "interleaved_best", "multi_bench", "multi_bench_table"]

FloatArray = NDArray[np.float64]

#: The goals of issue 18, item 1: (K, quantity, bound).
GOALS: tuple[tuple[int, str, float], ...] = (
    (1, "multi_over_safety_filter", 2.0),
    (8, "multi_over_safety_filter", 15.0),
    (8, "osqp_over_multi", 100.0),
    (8, "daqp_over_multi", 100.0),
)


#: The most obstacles :func:`multi_bench` takes (``bench --obstacles``): ``multi_rows`` allocates
#: every candidate of a state (~70 bytes each; K = 1000: 35 MB, 3 s for 2,000 states on the bench
#: machine; K = 100,000 ran out of memory after 43 s, an internal error before this limit).
MAX_OBSTACLES: int = 1000


def daqp_available() -> bool:
    """Whether the optional DAQP solver is installed (``pip install 'cbfverify[bench]'``)."""
    try:
        import daqp  # noqa: F401
    except ImportError:
        return False
    return True


@dataclass(frozen=True, slots=True)
class MultiBenchRow:
    """One K: per-state times in ns and the ratios of issue 18's goals."""

    k: int
    n: int
    qp_states: int
    safety_filter_ns: float
    multi_ns: float
    multi_disk_ns: float
    multi_numpy_ns: float
    osqp_ns: float
    daqp_ns: float | None
    osqp_max_dev: float | None
    daqp_max_dev: float | None
    extra: dict[str, Any] = field(default_factory=dict)

    @property
    def ratios(self) -> dict[str, float | None]:
        """The ratios: ``multi_over_safety_filter`` (and ``_disk_``), ``numpy_over_multi``, ``osqp/daqp_over_multi``."""
        return {
            "multi_over_safety_filter": self.multi_ns / self.safety_filter_ns,
            "multi_disk_over_safety_filter": self.multi_disk_ns / self.safety_filter_ns,
            "numpy_over_multi": self.multi_numpy_ns / self.multi_ns,
            "osqp_over_multi": self.osqp_ns / self.multi_ns,
            "daqp_over_multi": None if self.daqp_ns is None else self.daqp_ns / self.multi_ns,
        }

    def goals(self) -> list[dict[str, Any]]:
        """The goals of :data:`GOALS` that concern this K, each with the measured ratio and whether it is met."""
        out = []
        rat = self.ratios
        for k, name, bound in GOALS:
            if k != self.k:
                continue
            val = rat[name]
            within = name.endswith("over_safety_filter")
            met = None if val is None else (val <= bound if within else val >= bound)
            out.append({"K": k, "ratio": name, "goal": ("<= " if within else ">= ") + f"{bound:g}", "measured": val,
                        "met": met})
        return out

    def to_dict(self) -> dict[str, Any]:
        """JSON-ready dictionary."""
        return {"K": self.k, "n": self.n, "qp_states": self.qp_states, "safety_filter_ns": self.safety_filter_ns,
                "multi_ns": self.multi_ns, "multi_disk_ns": self.multi_disk_ns, "multi_numpy_ns": self.multi_numpy_ns,
                "osqp_warm_ns": self.osqp_ns, "daqp_ns": self.daqp_ns, "osqp_max_dev": self.osqp_max_dev,
                "daqp_max_dev": self.daqp_max_dev, "ratios": self.ratios, "goals": self.goals(), **self.extra}


def interleaved_best(fns: Sequence[Callable[[], Any]], repeat: int) -> list[float]:
    """Best wall time (s) of each function over ``repeat`` rounds, the functions run in turn in each round."""
    for fn in fns:
        fn()  # warm-up: compilation, caches
    best = [float("inf")] * len(fns)
    for _ in range(repeat):
        for j, fn in enumerate(fns):
            t0 = time.perf_counter_ns()
            fn()
            best[j] = min(best[j], (time.perf_counter_ns() - t0) * 1e-9)
    return best


def _qp_data(p: FloatArray, v: FloatArray, u: FloatArray, obstacles: Sequence[Obstacle],
             prm: FilterParams) -> tuple[FloatArray, FloatArray, FloatArray]:
    """``A`` (n, K, 2), lower bounds ``b`` with -inf for unguarded rows (16), targets ``u~`` (n, 2)."""
    a, b = multi_constraints(p, v, obstacles, prm)
    g = (a[..., 0] * a[..., 0] + a[..., 1] * a[..., 1]) >= prm.eps
    return a, np.where(g, b, -np.inf), saturate(u, prm.u_max)


def _osqp_solve_all(a: FloatArray, lo: FloatArray, ut: FloatArray
                    ) -> tuple[FloatArray, FloatArray, Callable[[], None]]:
    """A warm-started OSQP solver over the states: (solutions, OSQP's own run times in s, one sweep).

    Each state's arguments (q, l and the CSC data of A, column 0 then column 1) are built before
    the sweep, in one vectorised pass: the sweep times OSQP's ``update`` and ``solve``, not our
    array building (one np.concatenate and one np.maximum per state, inside the sweep before).
    """
    import osqp

    n, k = lo.shape
    out = np.full((n, 2), np.nan)
    run = np.full(n, np.nan)
    qs = np.ascontiguousarray(-ut)
    ls = np.ascontiguousarray(np.maximum(lo, -1e30))
    axs = np.ascontiguousarray(np.concatenate([a[:, :, 0], a[:, :, 1]], axis=1))
    solver = osqp.OSQP()
    with bench.quiet_c_stdout():
        solver.setup(sp.eye(2, format="csc"), qs[0], sp.csc_matrix(np.ones((k, 2))), ls[0], np.full(k, np.inf),
                     verbose=False, eps_abs=1e-10, eps_rel=1e-10, polishing=True, warm_starting=True)

    def sweep() -> None:
        with bench.quiet_c_stdout():
            for i in range(n):
                solver.update(q=qs[i], l=ls[i], Ax=axs[i])
                res = solver.solve(raise_error=False)
                out[i] = res.x if res.x is not None else np.nan
                run[i] = res.info.run_time

    return out, run, sweep


def _daqp_solve_all(a: FloatArray, lo: FloatArray, ut: FloatArray
                    ) -> tuple[FloatArray, FloatArray, Callable[[], None]]:
    """DAQP's reusable workspace over the states: (solutions, DAQP's own solve times in s, one sweep).

    Each state's arguments (f, A, the lower bounds with DAQP's 1e30 for "no bound") are built
    before the sweep: the sweep times DAQP's ``update`` and ``solve`` through its Python
    interface, not our array building (inside the sweep it had made DAQP look ~1.4x slower).
    """
    import daqp

    n, k = lo.shape
    out = np.full((n, 2), np.nan)
    core = np.full(n, np.nan)
    fs = np.ascontiguousarray(-ut)
    As = np.ascontiguousarray(a)
    ls = np.ascontiguousarray(np.maximum(lo, -1e30))
    fs_i, as_i, ls_i = list(fs), list(As), list(ls)  # C-contiguous rows, indexed once here
    model = daqp.Model()
    up = np.full(k, 1e30)  # DAQP's "no upper bound"
    model.setup(np.eye(2), fs_i[0].copy(), as_i[0].copy(), up, ls_i[0].copy())

    def sweep() -> None:
        for i in range(n):
            model.update(f=fs_i[i], A=as_i[i], blower=ls_i[i])
            x, _f, flag, info = model.solve()
            out[i] = x if flag == 1 else np.nan
            core[i] = info["solve_time"]

    return out, core, sweep


def _max_dev(x: FloatArray, ref: multi.MultiFilterResult) -> float | None:
    """Max ``|x - u|`` over the states ``multi_filter`` finds feasible and the solver answered; None if none."""
    ok = ref.feasible & np.isfinite(x).all(axis=1)
    return float(np.max(np.abs(x[ok] - ref.u[ok]))) if ok.any() else None


def multi_bench(ks: Sequence[int] = (1, 8), *, n: int = 100_000, qp_states: int = 300, repeat: int = 5,
                seed: int = 0, params: FilterParams | None = None, announce: Callable[[str], None] | None = None
                ) -> list[MultiBenchRow]:
    """Time ``multi_filter`` for each K against ``safety_filter``, warm OSQP and DAQP (module docstring).

    Parameters
    ----------
    ks
        Obstacle counts (each >= 1).
    n
        States of the batch methods (``safety_filter``, ``multi_filter``).
    qp_states
        States solved one by one by the QP solvers (the first ``qp_states`` of the batch).
    repeat
        Rounds; each time is the best round.
    seed
        Seed of the scene and the states (``default_rng([seed, K])``).
    params
        ``lam``, ``u_max``, ``eps``; ``lam`` and ``u_max`` in [1e-60, 1e60], the domain of
        :mod:`cbfverify.multi` (:func:`cbfverify.multi.in_range`), else ``InvalidParameter``.
    announce
        Called with a line of text before each K (progress on stderr).
    """
    prm = resolve_params(params)
    # Outside multi's parameter domain every state of the batch is outside in_range, and the timing
    # failed on its first state, with advice for library callers (filter with in_range) that a user
    # of bench --obstacles cannot follow: the parameter, its option and the range, before any work.
    multi._check_params_domain(prm, see="docs/benchmark.md")
    for name, val, lo in (("n", n, 1), ("qp_states", qp_states, 1), ("repeat", repeat, 1)):
        if isinstance(val, bool) or not isinstance(val, int) or val < lo:
            raise InvalidArgument(f"{name}={val!r} must be an integer >= {lo}")
    for k in ks:  # every K checked before any work
        if isinstance(k, bool) or not isinstance(k, int) or k < 1:
            raise InvalidArgument(f"obstacles={k!r} must be an integer >= 1")
        if k > MAX_OBSTACLES:
            gb = 70 * (1 + k + k * (k - 1) // 2) / 1e9
            raise InvalidArgument(
                f"obstacles={k:,} is more than {MAX_OBSTACLES:,}: the general kernel the benchmark runs holds a "
                f"state's 1 + K + K(K-1)/2 candidates at once (~70 bytes each: {gb:.3g} GB here) and tests each "
                "against all K lines")
    from cbfverify.checks.multi import random_scene  # checks import heavier machinery; only here

    rows = []
    for k in ks:
        if announce is not None:
            announce(f"bench --obstacles {k}: {n:,} states (batch), {qp_states:,} states (OSQP, DAQP)")
        obstacles, p, v, u = random_scene(np.random.default_rng([seed, k]), k, n, prm)
        one = FilterParams(lam=prm.lam, u_max=prm.u_max, eps=prm.eps, obstacle_center=obstacles[0].center,
                           obstacle_radius=obstacles[0].radius)
        m = min(qp_states, n)
        ref = multi_filter(p[:m], v[:m], u[:m], obstacles, prm)
        a, lo_b, ut = _qp_data(p[:m], v[:m], u[:m], obstacles, prm)
        x_osqp, run_osqp, sweep_osqp = _osqp_solve_all(a, lo_b, ut)
        fns = [
            lambda: safety_filter(p, v, u, one),  # noqa: B023
            lambda: multi_filter(p, v, u, obstacles, prm),  # noqa: B023
            lambda: multi_filter(p, v, u, obstacles, prm, norm_bound=True),  # noqa: B023
            sweep_osqp,
        ]
        x_daqp = core_daqp = None
        if daqp_available():
            x_daqp, core_daqp, sweep_daqp = _daqp_solve_all(a, lo_b, ut)
            fns.append(sweep_daqp)
        # Every method in the same rounds: the machine's speed drifts (1.7x within half an hour on
        # the bench machine), and a ratio of two times from different rounds carried the drift.
        t_sf, t_m, t_md, *times = interleaved_best(fns, repeat)
        m_np = min(n, 20_000)  # the old numpy path is slow: a slice suffices for its per-state cost
        (t_np,) = interleaved_best([lambda: multi._multi_filter_numpy(  # noqa: B023
            p[:m_np], v[:m_np], u[:m_np], obstacles, prm)], max(1, repeat // 2))  # noqa: B023
        rows.append(MultiBenchRow(
            k=k, n=n, qp_states=m, safety_filter_ns=t_sf / n * 1e9, multi_ns=t_m / n * 1e9,
            multi_disk_ns=t_md / n * 1e9, multi_numpy_ns=t_np / m_np * 1e9, osqp_ns=times[0] / m * 1e9,
            daqp_ns=None if x_daqp is None else times[1] / m * 1e9, osqp_max_dev=_max_dev(x_osqp, ref),
            daqp_max_dev=None if x_daqp is None else _max_dev(x_daqp, ref),
            extra={"feasible_fraction": float(ref.feasible.mean()), "seed": seed,
                   "fast_fallback_fraction": _fallback(p, v, u, obstacles, prm),
                   # The solvers' own times (median over the states of the last sweep): context
                   # for the per-state times above, which are the Python interfaces' (no goal).
                   "osqp_own_run_ns": float(np.median(run_osqp)) * 1e9,
                   "daqp_own_solve_ns": None if core_daqp is None else float(np.median(core_daqp)) * 1e9},
        ))
    return rows


def _fallback(p: FloatArray, v: FloatArray, u: FloatArray, obstacles: Sequence[Obstacle],
              prm: FilterParams) -> float | None:
    """Fraction of the batch the certified fast path of K >= 2 (no disk) sends to ``multi_rows``; None below K = 2."""
    from cbfverify import _multi_fast

    centres, radii = multi._dedupe(*multi._check_obstacles(obstacles))[:2]
    if len(radii) < 2:
        return None
    return _multi_fast.fallback_fraction(p, v, u, centres, radii, prm.lam, prm.u_max, prm.eps)


#: The parts of the K >= 2 fast path, in order (:func:`fast_path_parts`): the first stage
#: (:mod:`cbfverify._multi_quick`) at its depths 0-3, then ``fast_rows`` on the rows it leaves.
PARTS: tuple[str, ...] = ("first stage: block phase (residuals at t and w_{j*})", "first stage: certificates 1 and 2",
                          "first stage: the first vertex step",
                          "first stage: the first dual step (and certificate 4)",
                          "fast_rows on the rows left (its search), then certificate 4 over every triple")


def fast_path_parts(k: int = 8, *, n: int = 50_000, repeat: int = 5, seed: int = 0,
                    params: FilterParams | None = None) -> dict[str, Any]:
    """Where the K >= 2 fast path's time goes: the first stage at each depth, the whole, ``multi_filter``; one process.

    The states of :func:`multi_bench` for this K (the same seed). The first stage
    (:func:`cbfverify._multi_quick.quick_rows`) is timed at its depths (0: the block phase
    alone, every row flagged; 1: with certificates 1 and 2; 2: with the first vertex step; 3: with
    the first dual step and certificate 4), then
    the whole fast path (:func:`cbfverify.multi._fast_rows`: the first stage, then
    :func:`cbfverify._multi_fast.fast_rows` on the rows it flags), interleaved with
    ``multi_filter`` (the kernels and the Python, saturation and fallback around them) and with
    ``fast_rows`` alone on every row (``fast_rows_alone_ns``: the fast path without the first
    stage, the baseline of its gain), best of ``repeat`` rounds. The difference of two entries
    is the cost of the part the later one adds (:data:`PARTS`), per state of the batch;
    ``flagged_fraction`` is the fraction of rows an entry leaves (to ``fast_rows``, for the first
    four; to ``multi_rows``, for the last).
    """
    from cbfverify.checks.multi import random_scene

    prm = resolve_params(params)
    for name, val, lo in (("k", k, 2), ("n", n, 1), ("repeat", repeat, 1)):
        if isinstance(val, bool) or not isinstance(val, int) or val < lo:
            raise InvalidArgument(f"{name}={val!r} must be an integer >= {lo}")
    obstacles, p, v, u = random_scene(np.random.default_rng([seed, k]), k, n, prm)
    centres, radii = multi._dedupe(*multi._check_obstacles(obstacles))[:2]
    pf, vf = np.ascontiguousarray(p), np.ascontiguousarray(v)
    tf = np.ascontiguousarray(saturate(u, prm.u_max))
    kk = len(radii)
    out = (np.empty((n, 2)), np.empty(n), np.empty((n, kk), bool), np.empty(n, bool))
    flagged: dict[int, int] = {}
    full = len(PARTS) - 1

    def at(depth: int) -> Callable[[], None]:
        def run() -> None:
            if depth == full:
                flagged[depth] = multi._fast_rows(pf, vf, tf, centres, radii, prm, *out, quick=True)
            else:
                flagged[depth] = multi._quick_rows(pf, vf, tf, centres, radii, prm, *out, depth=depth)
        return run

    def alone() -> None:
        multi._fast_rows(pf, vf, tf, centres, radii, prm, *out, quick=False)

    depths = range(len(PARTS))
    times = interleaved_best([*(at(d) for d in depths), alone, lambda: multi_filter(p, v, u, obstacles, prm)],
                             repeat)
    return {"K": k, "n": n, "seed": seed, "repeat": repeat, "multi_filter_ns": times[-1] / n * 1e9,
            "fast_rows_alone_ns": times[-2] / n * 1e9,
            "depths": [{"depth": d, "part": PARTS[d], "ns": times[d] / n * 1e9, "flagged_fraction": flagged[d] / n}
                       for d in depths]}


def fast_path_parts_table(parts: dict[str, Any]) -> str:
    """Text table of :func:`fast_path_parts`: each entry's time, the part it adds, the rows it leaves."""
    lines = [f"K = {parts['K']}, {parts['n']:,} states (seed {parts['seed']}), best of {parts['repeat']}; ns per "
             "state of the batch",
             f"{'depth':>5s} {'kernels':>10s} {'part adds':>10s} {'rows left':>10s}  part"]
    prev = 0.0
    for r in parts["depths"]:
        lines.append(f"{r['depth']:5d} {r['ns']:10.1f} {r['ns'] - prev:10.1f} {100 * r['flagged_fraction']:9.2f}%  "
                     f"{r['part']}")
        prev = r["ns"]
    lines.append(f"multi_filter {parts['multi_filter_ns']:.1f} (the whole fast path plus "
                 f"{parts['multi_filter_ns'] - prev:.1f}: Python, saturation, the fallback rows)")
    alone = parts["fast_rows_alone_ns"]
    lines.append(f"fast_rows alone on every row (no first stage) {alone:.1f}: the fast path takes "
                 f"{prev / alone:.2f}x its time")
    return "\n".join(lines)


def _dev(dev: float | None) -> str:
    """A ``*_max_dev`` for the table: ``n/a`` where no state was feasible."""
    return "n/a (no feasible state)" if dev is None else f"{dev:.1e}"


def multi_bench_table(rows: Sequence[MultiBenchRow]) -> str:
    """Side-by-side text table of :func:`multi_bench` and the goals (met / not met)."""
    lines = [f"{'K':>2s} {'safety_filter':>14s} {'multi_filter':>13s} {'+ disk (17)':>12s} {'numpy path':>11s} "
             f"{'OSQP warm':>11s} {'DAQP':>11s}   (ns per state)"]
    for r in rows:
        daqp = "n/a" if r.daqp_ns is None else f"{r.daqp_ns:11.0f}"
        lines.append(f"{r.k:2d} {r.safety_filter_ns:14.1f} {r.multi_ns:13.1f} {r.multi_disk_ns:12.1f} "
                     f"{r.multi_numpy_ns:11.1f} {r.osqp_ns:11.0f} {daqp:>11s}")
    lines.append("ratios:")
    for r in rows:
        rat = r.ratios
        d = "n/a" if rat["daqp_over_multi"] is None else f"{rat['daqp_over_multi']:.0f}x"
        lines.append(f"  K={r.k}: multi_filter = {rat['multi_over_safety_filter']:.1f}x safety_filter "
                     f"(with disk {rat['multi_disk_over_safety_filter']:.1f}x); {rat['numpy_over_multi']:.1f}x faster "
                     f"than the numpy path; OSQP warm = {rat['osqp_over_multi']:.0f}x, DAQP = {d} multi_filter; "
                     f"max |u - u_QP|: OSQP {_dev(r.osqp_max_dev)}"
                     + ("" if r.daqp_ns is None else f", DAQP {_dev(r.daqp_max_dev)}")
                     + ("" if r.extra.get("fast_fallback_fraction") is None else
                        f"; fast path fell back on {100 * r.extra['fast_fallback_fraction']:.2f} % of rows"))
        own = [f"OSQP run_time {r.extra['osqp_own_run_ns']:.0f}"] if "osqp_own_run_ns" in r.extra else []
        if r.extra.get("daqp_own_solve_ns") is not None:
            own.append(f"DAQP solve_time {r.extra['daqp_own_solve_ns']:.0f}")
        if own:
            lines.append(f"    the solvers' own times (median ns per state; context, no goal): {', '.join(own)}")
    goals = [g for r in rows for g in r.goals()]
    if goals:
        lines.append("goals (issue 18):")
        for g in goals:
            val = "n/a" if g["measured"] is None else f"{g['measured']:.2f}"
            met = "n/a" if g["met"] is None else ("met" if g["met"] else "NOT met")
            lines.append(f"  K={g['K']}: {g['ratio']} {g['goal']}: measured {val}  {met}")
    return "\n".join(lines)
