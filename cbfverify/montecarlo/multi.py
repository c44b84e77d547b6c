r"""The closed loop with several obstacles: rows, simulation, attribution of every collision, the study.

``cbfverify montecarlo --scene FILE.json`` / ``--random-obstacles K``. The trials are those of
Section V-C (:mod:`cbfverify.montecarlo.field`: starts and goals outside every obstacle), the
controller of each *row* maps the sample to a command held for one step, as in
:mod:`cbfverify.montecarlo.simulate`:

* ``nominal``: the saturated PD command (13), no CBF;
* ``sequential``: :func:`cbfverify.multi.sequential_filter`, the single-obstacle projection applied
  once per obstacle in turn (the naive port of the closed form);
* ``exact``: :func:`cbfverify.multi.multi_filter`, the exact minimiser over every obstacle's ECBF
  half-plane (11)-(12), without the norm bound;
* ``exact-norm``: the same with the norm bound :math:`\|u\| \le U_{\max}` (the joint problem (17)
  for K obstacles).

Where a row's problem is empty (an *infeasibility event*), the row applies a documented fallback:
``exact`` applies :math:`\tilde u` (what the single-obstacle filter does when its safeguard drops
the constraint), ``exact-norm`` the half-plane solution saturated to :math:`U_{\max}` if the
half-planes alone are feasible, else :math:`\tilde u`. For ``sequential`` the event is the
emptiness of the half-plane problem it approximates.

With ``--sampled-data`` (:func:`sampled_data_field_row`) a fifth row, ``sampled-data``, runs
:func:`cbfverify.sampled_data.multi_sampled_data_filter` (every obstacle's one-step certificate at
once, Theorem M there) at the protocol's dt; its infeasibility event is the emptiness of the
tightened joint problem (:func:`cbfverify.sampled_data.multi_sampled_data_feasible`), where the
filter's documented best-effort output is applied.

Per trial and row: collision (``min_k h_k < 0`` at a sample, or between samples with
``collision="intersample"``, by :func:`cbfverify.intersample.min_h` per obstacle), the obstacle hit
first, the minimum of :math:`\min_k h_k`, a *stall* (no collision, and the robot ends the horizon
farther than :data:`GOAL_TOL` from its goal: stopped short, or still wandering), the steps with an
infeasibility event, and the steps where the applied command violates a guarded half-plane
:math:`A_k u \ge b_k` (what the sequential composition can do).

Every collision of the CBF rows is attributed (:func:`attribute_field`) to the first cause of
:data:`FIELD_CAUSES` that applies, following the hypotheses of the several-obstacle theorem
(``proofs/multi.py``: forward invariance of :math:`\bigcap_k S_{2,k}` in continuous time while the
half-plane problem stays feasible and the constraints are met).

:func:`run_field_montecarlo` (``cbfverify montecarlo --scene``) runs the study as fixed-size chunks
(:mod:`cbfverify.chunks`): one chunk group per row, chunks of
:data:`~cbfverify.montecarlo.field.FIELD_CHUNK` trials; chunk ``b`` of every row draws trial block
``b`` itself (:func:`~cbfverify.montecarlo.field.draw_field_block`), simulates the row on it and
attributes the row's collisions in it. The results are reduced in chunk order, so the report is
the same in process, on ``dask-local`` and on a cluster, and a ``--checkpoint`` resumes it.
"""

from __future__ import annotations

import functools
import time
from collections.abc import Callable, Iterable, Sequence
from dataclasses import dataclass, field
from typing import Any

import numpy as np
from numpy.typing import NDArray

from cbfverify.chunks import Chunk, Executor, callable_key, plan_groups, run_chunks
from cbfverify.claims import jsonable
from cbfverify.errors import InvalidArgument
from cbfverify.filters import saturate
from cbfverify.montecarlo.field import FIELD_CHUNK, check_field_trials, draw_field_block, field_h
from cbfverify.montecarlo.limits import check_field_protocol
from cbfverify.montecarlo.protocol import Protocol, TrialSet
from cbfverify.montecarlo.simulate import integrate_step, row_output
from cbfverify.montecarlo.statistics import wilson_interval
from cbfverify.multi import multi_constraints, multi_feasible, multi_filter, sequential_filter
from cbfverify.nominal import nominal_pd
from cbfverify.output import counted
from cbfverify.params import FilterParams
from cbfverify.progress import Progress
from cbfverify.rounding import UNIT_ROUNDOFF
from cbfverify.scene import Scene

__all__ = [
    "FIELD_CAUSES",
    "FieldAttribution",
    "FieldExperiment",
    "FieldRow",
    "FieldRowResult",
    "FieldTrajectory",
    "GOAL_TOL",
    "V_FLOOR",
    "attribute_field",
    "default_field_rows",
    "sampled_data_field_row",
    "field_json",
    "field_summary_text",
    "field_trajectory",
    "run_field_montecarlo",
    "run_field_rows",
    "run_field_study",
    "write_field_csv",
]

#: A trial that does not collide but ends farther than this from its goal (m) has *stalled*
#: (deadlock: stopped short of the goal behind the obstacles, or no progress). 0.5 m: without
#: obstacles the saturated PD law (6) with Table I's gains ends the 20 s horizon at most 0.26 m
#: from the goal (2,000 trials of seed 0: median 0.045 m, 99th percentile 0.255 m; it is
#: underdamped, zeta = 0.25), so 0.5 m counts no unobstructed trial as stalled.
GOAL_TOL = 0.5

#: Causes of a collision of a CBF row, in precedence order (the first that applies is primary).
FIELD_CAUSES: dict[str, str] = {
    "outside-second-order-set": "z_k(0) = hdot_k(0) + lam h_k(0) < 0 for the obstacle k hit: the start is outside its "
    "second-order safe set, the hypothesis of its invariance (the theorem's, for that obstacle)",
    "safeguard": "||A_k||^2 < eps for the obstacle hit, at a sample before the collision: its constraint was dropped "
    "(16)",
    "infeasible": "the row's problem was empty at a sample before the collision (the half-planes, or with the norm "
    "bound the joint problem (17)): the row applied its fallback",
    "constraint-violated": "the applied command violated the hit obstacle's half-plane A_k u >= b_k at a sample "
    "before the collision (the sequential composition undoing an earlier projection, or clipping)",
    "norm-bound": "the reading clips u to U_max and clipping changed the command at a sample before the collision",
    "discretization": "every hypothesis held at every sample; the same trial collides under the exact zero-order "
    "hold: the sampled-data gap of Remark IV.2",
    "integrator": "every hypothesis held at every sample and the trial is safe under the exact zero-order hold: an "
    "artefact of the reading's integrator",
}

# Relative tolerance of the violation test A_k u - b_k < -tol: 2^20 u (~2.3e-10) times the
# residual's magnitude |b| + |A_x u_x| + |A_y u_y| + 1, far above the rounding of the float
# residual (a few u of the same magnitude, plus multi_filter's error estimate, at most 2^20 u S)
# and far below a violation that moves the trajectory.
_VIOL_REL = 2.0**20 * UNIT_ROUNDOFF

Obstacles = Sequence[Any]
FieldFilter = Callable[[NDArray[np.float64], NDArray[np.float64], NDArray[np.float64], Obstacles, FilterParams],
                       tuple[NDArray[np.float64], NDArray[np.bool_]]]


def _row_nominal(p: Any, v: Any, un: Any, obs: Obstacles, prm: FilterParams) -> tuple[Any, Any]:
    return saturate(un, prm.u_max), np.zeros(len(p), bool)


def _row_sequential(p: Any, v: Any, un: Any, obs: Obstacles, prm: FilterParams) -> tuple[Any, Any]:
    return sequential_filter(p, v, un, obs, prm), ~multi_feasible(p, v, obs, prm)


def _row_exact(p: Any, v: Any, un: Any, obs: Obstacles, prm: FilterParams) -> tuple[Any, Any]:
    r = multi_filter(p, v, un, obs, prm)
    # Fallback u~ where the half-planes are empty (as the safeguard (16) falls back to u~).
    return np.where(r.feasible[:, None], r.u, saturate(un, prm.u_max)), ~r.feasible


def _row_exact_norm(p: Any, v: Any, un: Any, obs: Obstacles, prm: FilterParams) -> tuple[Any, Any]:
    r = multi_filter(p, v, un, obs, prm, norm_bound=True)
    if r.feasible.all():
        return r.u, ~r.feasible
    half = multi_filter(p, v, un, obs, prm)
    fb = np.where(half.feasible[:, None], saturate(np.where(half.feasible[:, None], half.u, 0.0), prm.u_max),
                  saturate(un, prm.u_max))
    return np.where(r.feasible[:, None], r.u, fb), ~r.feasible


@dataclass(frozen=True, slots=True)
class FieldRow:
    """A row: a name and a controller ``(p, v, u_nom, obstacles, params) -> (u, infeasible)``, batched.

    ``attribute``: attribute this row's collisions (the CBF rows).
    """

    name: str
    fn: FieldFilter
    attribute: bool = True

    def __post_init__(self) -> None:
        if not self.name or not callable(self.fn):
            raise InvalidArgument(f"FieldRow needs a non-empty name and a callable, got {self.name!r}, {self.fn!r}")


def default_field_rows() -> tuple[FieldRow, ...]:
    """``nominal``, ``sequential``, ``exact``, ``exact-norm`` (module docstring)."""
    return (FieldRow("nominal", _row_nominal, attribute=False), FieldRow("sequential", _row_sequential),
            FieldRow("exact", _row_exact), FieldRow("exact-norm", _row_exact_norm))


def _row_sampled_data(p: Any, v: Any, un: Any, obs: Obstacles, prm: FilterParams, *, dt: float, method: str
                      ) -> tuple[Any, Any]:
    from cbfverify.sampled_data import multi_sampled_data_feasible, multi_sampled_data_filter

    u = multi_sampled_data_filter(p, v, un, obs, prm, dt=dt, method=method)
    return u, ~multi_sampled_data_feasible(p, v, obs, prm, dt=dt, method=method)


def sampled_data_field_row(dt: float, method: str = "one-step") -> FieldRow:
    """The ``sampled-data`` row: the several-obstacle sampled-data filter at sample period ``dt``.

    ``method``: the margin method of :func:`cbfverify.sampled_data.multi_sampled_data_filter`
    (:data:`cbfverify.sampled_data.MARGINS`, default ``"one-step"``); an unknown one raises
    :class:`cbfverify.errors.InvalidArgument` here, before any trial runs.
    """
    from cbfverify.sampled_data import check_method

    # a partial of a module function (not a closure): it names dt and method in a checkpoint's key
    return FieldRow("sampled-data", functools.partial(_row_sampled_data, dt=dt, method=check_method(method)))


def _violations(p: Any, v: Any, u: Any, obs: Obstacles, prm: FilterParams) -> NDArray[np.bool_]:
    """``(n, K)``: the applied ``u`` violates guarded half-plane k beyond rounding (see _VIOL_REL)."""
    a, b = multi_constraints(p, v, obs, prm)
    ax, ay = a[..., 0], a[..., 1]
    g = ax * ax + ay * ay >= prm.eps
    res = ax * u[:, 0:1] + ay * u[:, 1:2] - b
    mag = np.abs(b) + np.abs(ax * u[:, 0:1]) + np.abs(ay * u[:, 1:2]) + 1.0
    return np.asarray(g & (res < -_VIOL_REL * mag), dtype=np.bool_)


def _min_h_between(p: Any, v: Any, u: Any, dt: float, obs: Obstacles, prm: FilterParams) -> NDArray[np.float64]:
    """``(n, K)`` exact minimum of h_k on each arc (cbfverify.intersample.min_h, one obstacle at a time)."""
    from cbfverify.montecarlo.simulate import _min_h

    mh = _min_h()
    out = np.empty((len(p), len(obs)))
    for k, o in enumerate(obs):
        pk = FilterParams(lam=prm.lam, u_max=prm.u_max, eps=prm.eps, obstacle_center=o.center,
                          obstacle_radius=o.radius)
        out[:, k] = np.asarray(mh(p, v, u, dt, pk)[0], dtype=np.float64).reshape(-1)
    return out


@dataclass(frozen=True, slots=True)
class _StepOut:
    u: NDArray[np.float64]
    u_nom: NDArray[np.float64]
    u_pre_clip: NDArray[np.float64]
    infeasible: NDArray[np.bool_]
    violated: NDArray[np.bool_]
    h: NDArray[np.float64]
    h_between: NDArray[np.float64] | None


#: Velocity components of smaller magnitude reach the filters as 0 (:func:`_step`): the lower edge
#: of :func:`cbfverify.multi.in_range`'s domain (``tests/test_montecarlo_field.py`` checks the two agree).
V_FLOOR: float = 1e-60


def _step(st: NDArray[np.float64], goal: NDArray[np.float64], row: FieldRow, protocol: Protocol,
          scene: Scene, step: int = 0) -> _StepOut:
    """One step of every trial (command from the sample, held for one step); ``st`` updated in place."""
    prm = protocol.params
    obs = scene.obstacles
    p = st[:, 0:2].copy()
    v = st[:, 2:4].copy()
    h = field_h(p, scene)
    un = nominal_pd(p, v, goal, protocol.kp, protocol.kd)
    # The filters see a velocity component below V_FLOOR as 0: a parked robot's velocity decays
    # geometrically, and after several hundred seconds (--horizon 1500) left cbfverify.multi's
    # domain, which ended the study with an error about one state. The change of the data is far
    # below every rounding of the command; the integrator keeps the true state.
    vf = np.where(np.abs(v) < V_FLOOR, 0.0, v)
    u0, infeasible = row.fn(p, vf, un, obs, prm)
    u0 = row_output(u0, p.shape[0], row.name, step)
    u = saturate(u0, prm.u_max) if protocol.clip else u0
    viol = _violations(p, vf, u, obs, prm)
    hb = _min_h_between(p, v, u, protocol.dt, obs, prm) if protocol.collision == "intersample" else None
    integrate_step(st, p, v, u, protocol)
    return _StepOut(u, un, u0, np.asarray(infeasible, dtype=np.bool_), viol, h, hb)


@dataclass(frozen=True, slots=True)
class FieldRowResult:
    """Per-trial outcome of one row over the trials (module docstring).

    ``first_step`` is -1 and ``hit`` is -1 where the trial did not collide; ``hit`` is the
    obstacle with the smallest h at the first collision.
    """

    name: str
    collided: NDArray[np.bool_]
    first_step: NDArray[np.int64]
    hit: NDArray[np.int64]
    min_h: NDArray[np.float64]
    stalled: NDArray[np.bool_]
    final_distance: NDArray[np.float64]
    infeasible_steps: NDArray[np.int64]
    violated_steps: NDArray[np.int64]
    n_obstacles: int = 0
    seconds: float = 0.0
    #: The row's function (:func:`cbfverify.chunks.callable_key`: a partial with its arguments).
    function: str = ""

    def __len__(self) -> int:
        return int(self.collided.shape[0])

    def summary(self) -> dict[str, Any]:
        """Rates with 95% Wilson intervals: collisions, stalls, trials with an infeasibility event or a violation."""
        n = len(self)

        def r(mask: NDArray[np.bool_]) -> dict[str, Any]:
            k = int(np.count_nonzero(mask))
            return {"count": k, "rate": k / n, "ci95": list(wilson_interval(k, n))}

        return {"trials": n, "collisions": r(self.collided), "stalls": r(self.stalled),
                "infeasible_trials": r(self.infeasible_steps > 0), "infeasible_steps": int(self.infeasible_steps.sum()),
                "violation_trials": r(self.violated_steps > 0), "violated_steps": int(self.violated_steps.sum()),
                "hits_per_obstacle": np.bincount(self.hit[self.hit >= 0], minlength=self.n_obstacles).tolist()}


def _run_field_row(trials: TrialSet, protocol: Protocol, scene: Scene, row: FieldRow, bar: Any = None
                   ) -> FieldRowResult:
    t0 = time.perf_counter()
    n = len(trials)
    st = np.hstack([trials.p0, trials.v0])
    goal = trials.goal
    min_h = np.full(n, np.inf)
    first = np.full(n, -1, dtype=np.int64)
    hit = np.full(n, -1, dtype=np.int64)
    n_inf = np.zeros(n, dtype=np.int64)
    n_viol = np.zeros(n, dtype=np.int64)
    steps = protocol.n_steps
    between = protocol.collision == "intersample"
    for s in range(steps):
        out = _step(st, goal, row, protocol, scene, s)
        # The sample's h, and (intersample) the arc's minimum, which includes the sample.
        hk = out.h_between if between and out.h_between is not None else out.h
        hk = np.minimum(hk, out.h)
        hmin = hk.min(axis=1)
        np.minimum(min_h, hmin, out=min_h)
        new = (hmin < 0.0) & (first < 0)
        first[new] = s
        hit[new] = np.argmin(hk[new], axis=1)
        n_inf += out.infeasible
        n_viol += out.violated.any(axis=1)
        if bar is not None:
            bar.advance(n)
    hT = field_h(st[:, 0:2], scene)
    hTm = hT.min(axis=1)
    np.minimum(min_h, hTm, out=min_h)
    new = (hTm < 0.0) & (first < 0)
    # The last sample x(T): under "sample" it is sample number `steps`; under "intersample" it is
    # the right end of the last arc, already inside that arc's minimum.
    first[new] = steps if not between else steps - 1
    hit[new] = np.argmin(hT[new], axis=1)
    collided = first >= 0
    dist = np.hypot(st[:, 0] - goal[:, 0], st[:, 1] - goal[:, 1])
    return FieldRowResult(row.name, collided, first, hit, min_h, (~collided) & (dist > GOAL_TOL), dist, n_inf, n_viol,
                          len(scene), time.perf_counter() - t0, function=callable_key(row.fn))


def run_field_rows(trials: TrialSet, protocol: Protocol, scene: Scene, rows: Sequence[FieldRow] | None = None, *,
                   progress: Progress | None = None) -> dict[str, FieldRowResult]:
    """Simulate every row on every trial of the field (module docstring); row name -> result.

    Raises
    ------
    InvalidArgument
        A trial that starts or ends inside an obstacle (:func:`~cbfverify.montecarlo.field.check_field_trials`),
        or duplicate row names.
    """
    check_field_trials(trials, scene)
    rows = default_field_rows() if rows is None else tuple(rows)
    names = [r.name for r in rows]
    if len(set(names)) != len(names):
        raise InvalidArgument(f"row names must be distinct, got {names}")
    progress = Progress(enabled=False) if progress is None else progress
    out: dict[str, FieldRowResult] = {}
    for row in rows:
        with progress.stage(f"{row.name} ({counted(len(scene), 'obstacle')}, {protocol.label()})",
                            total=len(trials) * protocol.n_steps, unit="step") as bar:
            out[row.name] = _run_field_row(trials, protocol, scene, row, bar)
    return out


@dataclass(frozen=True, slots=True)
class FieldTrajectory:
    """One trial of one row, step by step.

    Samples ``p``, ``v`` (n+1, 2), ``h`` (n+1, K); per step ``u``, ``u_nom``, ``u_pre_clip``
    (n, 2), ``infeasible`` (n,), ``violated`` (n, K).
    """

    t: NDArray[np.float64]
    p: NDArray[np.float64]
    v: NDArray[np.float64]
    h: NDArray[np.float64]
    u: NDArray[np.float64]
    u_nom: NDArray[np.float64]
    u_pre_clip: NDArray[np.float64]
    infeasible: NDArray[np.bool_]
    violated: NDArray[np.bool_]


def field_trajectory(p0: Any, v0: Any, goal: Any, protocol: Protocol, scene: Scene, row: FieldRow
                     ) -> FieldTrajectory:
    """Simulate one trial of ``row`` and return its trajectory (the arithmetic of :func:`run_field_rows`)."""
    st = np.array([[*np.asarray(p0, float), *np.asarray(v0, float)]])
    g = np.asarray(goal, dtype=np.float64).reshape(1, 2)
    ps, vs, hs, us, uns, ups, inf, vio = [], [], [], [], [], [], [], []
    for s in range(protocol.n_steps):
        ps.append(st[0, 0:2].copy())
        vs.append(st[0, 2:4].copy())
        out = _step(st, g, row, protocol, scene, s)
        hs.append(out.h[0])
        us.append(out.u[0])
        uns.append(out.u_nom[0])
        ups.append(out.u_pre_clip[0])
        inf.append(out.infeasible[0])
        vio.append(out.violated[0])
    ps.append(st[0, 0:2].copy())
    vs.append(st[0, 2:4].copy())
    hs.append(field_h(st[:, 0:2], scene)[0])
    n = protocol.n_steps
    return FieldTrajectory(np.arange(n + 1, dtype=np.float64) * protocol.dt, np.array(ps), np.array(vs), np.array(hs),
                           np.array(us), np.array(uns), np.array(ups), np.array(inf, dtype=bool),
                           np.array(vio, dtype=bool))


def _batch_trajectories(trials: TrialSet, protocol: Protocol, scene: Scene, row: FieldRow) -> NDArray[np.float64]:
    """Positions of every trial at every sample, ``(n, steps + 1, 2)`` (for the figure)."""
    st = np.hstack([trials.p0, trials.v0])
    out = np.empty((len(trials), protocol.n_steps + 1, 2))
    for s in range(protocol.n_steps):
        out[:, s] = st[:, 0:2]
        _step(st, trials.goal, row, protocol, scene, s)
    out[:, -1] = st[:, 0:2]
    return out


@dataclass(frozen=True, slots=True)
class FieldAttribution:
    """Why one trial of a CBF row collided: primary cause, every applicable cause, the evidence."""

    trial: int
    row: str
    primary: str
    causes: tuple[str, ...]
    facts: dict[str, Any]

    def recheck(self, protocol: Protocol) -> bool:
        """Re-derive ``primary`` and ``causes`` from ``facts``."""
        return _classify_field(self.facts, protocol) == (self.primary, self.causes)


def _classify_field(facts: dict[str, Any], protocol: Protocol) -> tuple[str, tuple[str, ...]]:
    hyp_ok = not any(facts[c] for c in ("z0_negative", "safeguard_steps", "infeasible_steps",
                                        "violated_steps")) and not (protocol.clip and facts["clipped_steps"])
    applies = {
        "outside-second-order-set": facts["z0_negative"],
        "safeguard": facts["safeguard_steps"] > 0,
        "infeasible": facts["infeasible_steps"] > 0,
        "constraint-violated": facts["violated_steps"] > 0,
        "norm-bound": protocol.clip and facts["clipped_steps"] > 0,
        "discretization": hyp_ok and facts["zoh_collided"],
        "integrator": hyp_ok and not facts["zoh_collided"],
    }
    causes = tuple(c for c in FIELD_CAUSES if applies[c])
    return causes[0], causes


def _first_inside(tr: FieldTrajectory, protocol: Protocol, scene: Scene) -> tuple[int, int]:
    """(first step k whose sample, or with ``intersample`` whose arc, has some h_k < 0; the obstacle).

    ``k = n_steps`` (and the obstacle of the smallest h over the run) when there is none before the
    last sample.
    """
    h = tr.h[:-1]
    if protocol.collision == "intersample":
        h = np.minimum(h, _min_h_between(tr.p[:-1], tr.v[:-1], tr.u, protocol.dt, scene.obstacles, protocol.params))
    neg = np.flatnonzero(h.min(axis=1) < 0.0)
    if neg.size:
        k = int(neg[0])
        return k, int(np.argmin(h[k]))
    return protocol.n_steps, int(np.argmin(tr.h.min(axis=0)))


def attribute_field(trials: TrialSet, protocol: Protocol, scene: Scene, row: FieldRow, indices: Iterable[int], *,
                    progress: Progress | None = None) -> list[FieldAttribution]:
    """Attribute each collision of ``row`` (the trials at ``indices``) to the first cause of :data:`FIELD_CAUSES`.

    Each trial is rerun step by step (:func:`field_trajectory`); before its first collision are
    counted the steps where the hit obstacle's safeguard fired, where the row's problem was
    empty, where the applied command violated the hit obstacle's half-plane, and where clipping
    changed the command; :math:`z_k(0)` is evaluated for every obstacle (``z0``; ``z0_negative`` is
    the hit obstacle's sign, the cause ``outside-second-order-set``); and the trial is rerun
    under the exact zero-order hold (``discretization`` vs ``integrator``).
    """
    prm = protocol.params
    progress = Progress(enabled=False) if progress is None else progress
    idx = [int(i) for i in indices]
    out: list[FieldAttribution] = []
    zoh = protocol.replace(integrator="zoh")
    c = np.array([o.center for o in scene.obstacles])
    r = np.array([o.radius for o in scene.obstacles])
    with progress.stage(f"attribution ({row.name})", total=len(idx), unit="trial") as bar:
        for i in idx:
            p0, v0, g = trials.p0[i], trials.v0[i], trials.goal[i]
            tr = field_trajectory(p0, v0, g, protocol, scene, row)
            k, hit = _first_inside(tr, protocol, scene)
            upto = k
            d0 = p0 - c
            z0 = 2 * (d0 @ v0) + prm.lam * ((d0 * d0).sum(axis=1) - r * r)  # hdot + lam h, eqs. (5), (8)
            dk = tr.p[:upto] - c[hit]
            a2 = 4.0 * (dk * dk).sum(axis=1)
            clipped = np.any(tr.u_pre_clip[:upto] != tr.u[:upto], axis=1) if protocol.clip else np.zeros(upto, bool)
            if protocol.integrator == "zoh":
                zoh_col = True
            else:
                tz = field_trajectory(p0, v0, g, zoh, scene, row)
                zoh_col = _first_inside(tz, zoh, scene)[0] < zoh.n_steps or bool(tz.h[-1].min() < 0.0)
            facts: dict[str, Any] = {
                "p0": p0.tolist(), "v0": v0.tolist(), "goal": g.tolist(), "first_sample_inside": k, "hit": hit,
                # The hit obstacle's alone: obstacle k's invariance argument uses no other obstacle's
                # data (as the safeguard and violation counts are the hit obstacle's); with any k,
                # a collision with an obstacle started inside its S2 was blamed on another's start.
                "z0": z0.tolist(), "z0_negative": bool(z0[hit] < 0),
                "safeguard_steps": int(np.count_nonzero(a2 < prm.eps)),
                "infeasible_steps": int(np.count_nonzero(tr.infeasible[:upto])),
                "violated_steps": int(np.count_nonzero(tr.violated[:upto, hit])),
                "clipped_steps": int(np.count_nonzero(clipped)), "zoh_collided": zoh_col,
            }
            primary, causes = _classify_field(facts, protocol)
            out.append(FieldAttribution(i, row.name, primary, causes, facts))
            bar.advance()
    return out


@dataclass(frozen=True, slots=True)
class FieldExperiment:
    """Every row over one trial set in one field, with the attribution of every collision of the CBF rows.

    ``rows``: the rows that were run, in the order of ``results`` (what :func:`plot_field
    <cbfverify.montecarlo.figures.plot_field>` re-simulates; empty for an experiment assembled by
    hand). ``attributed``: the attribution ran (``attribution=True`` and some row marked
    ``attribute``); when false, ``attributions`` is empty whatever collided, and
    :func:`field_json` writes ``"attribution": null``.
    """

    protocol: Protocol
    scene: Scene
    trials: TrialSet
    results: dict[str, FieldRowResult]
    attributions: tuple[FieldAttribution, ...]
    seconds: float
    source: str = ""
    extra: dict[str, Any] = field(default_factory=dict)
    rows: tuple[FieldRow, ...] = ()
    attributed: bool = True

    def attribution_counts(self, row: str) -> dict[str, int]:
        """Primary-cause counts of ``row`` over every cause (zeros included)."""
        counts = {c: 0 for c in FIELD_CAUSES}
        for a in self.attributions:
            if a.row == row:
                counts[a.primary] += 1
        return counts


def run_field_study(trials: TrialSet, protocol: Protocol, scene: Scene, *, rows: Sequence[FieldRow] | None = None,
                    attribution: bool = True, source: str = "", progress: Progress | None = None
                    ) -> FieldExperiment:
    """Run every row (:func:`run_field_rows`) and attribute every collision of the rows marked ``attribute``."""
    check_field_protocol(protocol, scene)
    t0 = time.perf_counter()
    rows = default_field_rows() if rows is None else tuple(rows)
    results = run_field_rows(trials, protocol, scene, rows, progress=progress)
    atts: list[FieldAttribution] = []
    if attribution:
        for row in rows:
            if row.attribute:
                atts += attribute_field(trials, protocol, scene, row, np.flatnonzero(results[row.name].collided),
                                        progress=progress)
    return FieldExperiment(protocol, scene, trials, results, tuple(atts), time.perf_counter() - t0, source,
                           rows=rows, attributed=attribution and any(r.attribute for r in rows))


#: Check id of the chunked several-obstacle study (its chunks' seeds, its checkpoint directory).
FIELD_CHECK_ID = "montecarlo-field"
#: How a chunk draws its trials; part of the checkpoint key, so that a checkpoint written when the
#: trials were drawn otherwise (all at once in the client, before the chunks) is refused.
_DRAW = "per-chunk blocks of draw_field_block, each from its block's whole SeedSequence"

_RESULT_ARRAYS = ("collided", "first_step", "hit", "min_h", "stalled", "final_distance", "infeasible_steps",
                  "violated_steps")


def _field_chunk(chunk: Chunk, *, protocol: Protocol, scene: Scene, rows: tuple[FieldRow, ...],
                 attribution: bool, chunk_size: int) -> dict[str, Any]:
    """One chunk (runs on a worker): draw trial block ``start // chunk_size``, run one row, attribute its collisions."""
    row = next(r for r in rows if r.name == chunk.group)
    trials = draw_field_block(chunk.start // chunk_size, chunk.size, chunk.root_seed, protocol, scene)
    res = _run_field_row(trials, protocol, scene, row)
    atts: list[dict[str, Any]] = []
    if attribution and row.attribute:
        for a in attribute_field(trials, protocol, scene, row, np.flatnonzero(res.collided)):
            atts.append({"trial": chunk.start + a.trial, "primary": a.primary, "causes": list(a.causes),
                         "facts": a.facts})
    return {"p0": trials.p0, "v0": trials.v0, "goal": trials.goal, "seconds": res.seconds,
            **{k: getattr(res, k) for k in _RESULT_ARRAYS}, "attributions": atts}


def run_field_montecarlo(n_trials: int, seed: int, protocol: Protocol, scene: Scene, *,
                         rows: Sequence[FieldRow] | None = None, attribution: bool = True, source: str = "",
                         progress: Progress | None = None, executor: Executor | None = None,
                         chunk_size: int = FIELD_CHUNK) -> FieldExperiment:
    """The study of ``cbfverify montecarlo --scene``, in chunks: ``n_trials`` trials of root ``seed``, every row.

    Parameters
    ----------
    n_trials, seed
        The trials: blocks of :data:`~cbfverify.montecarlo.field.FIELD_CHUNK` drawn by
        :func:`~cbfverify.montecarlo.field.draw_field_block`, each inside its chunk (their
        concatenation is :func:`~cbfverify.montecarlo.field.draw_chunked_field_trials`).
    protocol, scene, rows, attribution, source
        As :func:`run_field_study`.
    progress
        One bar of chunks (done / total, rate, ETA) for every backend.
    executor
        Where the chunks run and are checkpointed (:func:`cbfverify.chunks.make_executor`;
        default in process). The result does not depend on it.
    chunk_size
        Trials per chunk and per block of draws (the trials a seed means depend on it; the
        command line uses :data:`~cbfverify.montecarlo.field.FIELD_CHUNK`).

    Returns
    -------
    FieldExperiment
        Equal, row for row and attribution for attribution, to :func:`run_field_study` on
        :func:`~cbfverify.montecarlo.field.draw_chunked_field_trials` (every trial is simulated on its
        own); ``seconds`` is this call's wall time.

    Raises
    ------
    InvalidArgument
        Bad ``n_trials`` or ``seed``, duplicate row names, or a scene that covers the boxes.
    cbfverify.errors.CheckpointError
        The checkpoint holds this study's chunks for another run (seed, scene, protocol, rows,
        trials, version, or the way trials were drawn).
    """
    for name, value, lo in (("n_trials", n_trials, 1), ("seed", seed, 0), ("chunk_size", chunk_size, 1)):
        if isinstance(value, bool) or not isinstance(value, int) or value < lo:
            raise InvalidArgument(f"{name}={value!r} must be an integer >= {lo}")
    check_field_protocol(protocol, scene)
    t0 = time.perf_counter()
    rows = default_field_rows() if rows is None else tuple(rows)
    names = [r.name for r in rows]
    if len(set(names)) != len(names) or not names:
        raise InvalidArgument(f"row names must be distinct and at least one, got {names}")
    chunks = plan_groups(FIELD_CHECK_ID, dict.fromkeys(names, n_trials), chunk_size, seed)
    run = run_chunks(functools.partial(_field_chunk, protocol=protocol, scene=scene, rows=rows,
                                       attribution=attribution, chunk_size=chunk_size), chunks,
                     executor=executor, progress=progress,
                     label=f"{counted(len(scene), 'obstacle')}, {counted(len(rows), 'row')} ({protocol.label()})",
                     key={"protocol": protocol.to_dict(), "scene": scene.to_dict(), "trials": n_trials,
                          "rows": [[r.name, callable_key(r.fn), r.attribute] for r in rows],
                          "attribution": attribution, "chunk": chunk_size, "draw": _DRAW})
    by_row: dict[str, list[dict[str, Any]]] = {n: [] for n in names}
    for c, r in zip(chunks, run.results, strict=True):
        by_row[c.group].append(r)
    first = by_row[names[0]]
    trials = TrialSet(np.vstack([r["p0"] for r in first]), np.vstack([r["v0"] for r in first]),
                      np.vstack([r["goal"] for r in first]), seed)
    results: dict[str, FieldRowResult] = {}
    atts: list[FieldAttribution] = []
    for row in rows:
        parts = by_row[row.name]
        arrays = {k: np.concatenate([np.asarray(r[k]) for r in parts]) for k in _RESULT_ARRAYS}
        results[row.name] = FieldRowResult(row.name, n_obstacles=len(scene),
                                           seconds=float(sum(r["seconds"] for r in parts)),
                                           function=callable_key(row.fn), **arrays)
    for row in rows:  # the order of run_field_study: row by row, each row's collisions in trial order
        atts += [FieldAttribution(int(a["trial"]), row.name, str(a["primary"]), tuple(a["causes"]), dict(a["facts"]))
                 for r in by_row[row.name] for a in r["attributions"]]
    return FieldExperiment(protocol, scene, trials, results, tuple(atts), time.perf_counter() - t0, source,
                           rows=rows, attributed=attribution and any(r.attribute for r in rows))


#: Keys of :meth:`Protocol.to_dict` that describe Table II's single obstacle: the scene replaces them,
#: so the several-obstacle document leaves them out rather than record an obstacle that was not there.
_SINGLE_OBSTACLE_KEYS = ("obstacle_center", "obstacle_radius")


def field_json(exp: FieldExperiment, *, examples: int = 5) -> dict[str, Any]:
    """The JSON document of ``cbfverify montecarlo --scene/--random-obstacles --json``.

    Parameters
    ----------
    exp
        The study (:func:`run_field_montecarlo` or :func:`run_field_study`).
    examples
        At most this many attributed collisions per ``row/cause`` in ``attribution_examples``.

    Returns
    -------
    dict
        ``scene``, ``scene_source``, ``protocol`` (:meth:`Protocol.to_dict` without
        ``obstacle_center`` and ``obstacle_radius``: the obstacles are the scene's), ``trials``,
        ``seed``, ``goal_tol``, ``rows`` (row -> :meth:`FieldRowResult.summary`), ``functions``,
        ``attribution`` (row -> primary cause -> count; ``null`` when the attribution did not run,
        ``exp.attributed`` false, e.g. ``--no-attribution``), ``causes``, ``attribution_examples``
        (``null`` likewise) and ``seconds``.
    """
    ex: dict[str, list[dict[str, Any]]] = {}
    for a in exp.attributions:
        lst = ex.setdefault(f"{a.row}/{a.primary}", [])
        if len(lst) < examples:
            lst.append({"trial": a.trial, "causes": list(a.causes), **a.facts})
    prot = {k: v for k, v in exp.protocol.to_dict().items() if k not in _SINGLE_OBSTACLE_KEYS}
    # null, not zero counts, when the attribution did not run: the collisions have no cause then
    att = ({r: exp.attribution_counts(r) for r in exp.results if any(a.row == r for a in exp.attributions)
            or r != "nominal"} if exp.attributed else None)
    return jsonable({
        "scene": exp.scene.to_dict(), "scene_source": exp.source, "protocol": prot,
        "trials": len(exp.trials), "seed": exp.trials.seed, "goal_tol": GOAL_TOL,
        "rows": {k: v.summary() for k, v in exp.results.items()},
        # what each row ran (a partial with its arguments: the sampled-data row's dt and method)
        "functions": {k: v.function for k, v in exp.results.items()},
        "attribution": att,
        "causes": [{"id": c, "description": d} for c, d in FIELD_CAUSES.items()],
        "attribution_examples": ex if exp.attributed else None, "seconds": exp.seconds,
    })


def field_summary_text(exp: FieldExperiment) -> str:
    """Plain-text table: per row collisions, stalls, infeasibility events, violations (95% Wilson), and causes."""
    lines = [f"Monte Carlo with {counted(len(exp.scene), 'obstacle')} ({exp.source or 'scene'}), "
             f"{counted(len(exp.trials), 'trial')}, "
             f"seed {exp.trials.seed}, reading {exp.protocol.label()}",
             f"{'row':12s} {'collisions':>22s} {'stalls':>22s} {'infeasible (trials)':>22s} "
             f"{'violations (trials)':>22s}   (95% Wilson intervals; stall: ends > {GOAL_TOL:g} m from the goal)"]

    def cell(d: dict[str, Any]) -> str:
        return f"{100 * d['rate']:6.2f}% [{100 * d['ci95'][0]:.1f}, {100 * d['ci95'][1]:.1f}]"

    for name, res in exp.results.items():
        s = res.summary()
        lines.append(f"{name:12s} {cell(s['collisions']):>22s} {cell(s['stalls']):>22s} "
                     f"{cell(s['infeasible_trials']):>22s} {cell(s['violation_trials']):>22s}")
    if not exp.attributed:
        lines.append("causes: not attributed (the attribution did not run: attribution=False / --no-attribution)")
    for name in exp.results:
        counts = {k: v for k, v in exp.attribution_counts(name).items() if v}
        if counts:
            lines.append(f"causes ({name}): " + ", ".join(f"{k} {v}" for k, v in counts.items()))
    return "\n".join(lines)


def write_field_csv(exp: FieldExperiment, path: Any) -> None:
    """One line per trial: initial condition, goal, and per row collided / hit / min h / stalled / events / cause."""
    import csv
    from pathlib import Path

    cause = {(a.row, a.trial): a.primary for a in exp.attributions}
    t = exp.trials
    names = list(exp.results)
    head = ["trial", "px0", "py0", "vx0", "vy0", "gx", "gy"]
    for nme in names:
        head += [f"{nme}_collided", f"{nme}_hit", f"{nme}_min_h", f"{nme}_stalled", f"{nme}_infeasible_steps",
                 f"{nme}_violated_steps", f"{nme}_cause"]
    with Path(path).open("w", newline="") as fh:
        w = csv.writer(fh)
        w.writerow(head)
        for i in range(len(t)):
            row: list[Any] = [i, *(repr(float(x)) for x in (*t.p0[i], *t.v0[i], *t.goal[i]))]
            for nme in names:
                r = exp.results[nme]
                row += [int(r.collided[i]), int(r.hit[i]), repr(float(r.min_h[i])), int(r.stalled[i]),
                        int(r.infeasible_steps[i]), int(r.violated_steps[i]), cause.get((nme, i), "")]
            w.writerow(row)
