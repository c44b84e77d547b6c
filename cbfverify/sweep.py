r"""Parameter sweeps: which :math:`\lambda`, :math:`\Delta t`, :math:`U_{\max}`, radius and :math:`\epsilon` are safe.

``cbfverify sweep`` evaluates a grid over any of ``lam``, ``u_max``, ``dt``, ``obstacle_radius``
and ``eps`` (every combination of the listed values; the others stay at Table I). For each grid
point:

* **Monte Carlo** (Section V-C, :mod:`cbfverify.montecarlo`'s public API): the collision rate of
  the paper's filter (13)-(16) and of the sampled-data filter (:mod:`cbfverify.sampled_data`)
  on the same trials, each with its 95 % Wilson interval; a primary cause for the paper's filter's
  collisions (:func:`cbfverify.montecarlo.attribute`, at most :data:`MAX_ATTRIBUTED` per chunk of
  trials); for the sampled-data filter, whether its collisions start outside S2 (its theorem's
  hypothesis H1) or inside it.
* **States of the second-order safe set** :math:`S_2 = \{h \ge 0,\ \dot h + \lambda h \ge 0\}`
  (:func:`s2_states`; the corrected Theorem IV.1 keeps exactly these safe):
  the fraction where Proposition II.4's test (18) fails (:func:`cbfverify.is_feasible`, exact),
  the norm-exceedance rate :math:`\|u^*\| > U_{\max}` (Section II-F), and the worst intersample
  dip of :math:`h` over one hold period, certified by
  :func:`cbfverify.intersample.enclose_min_h` (a rigorous enclosure ``lo <= min h <= hi``).

Every measure is computed in chunks (:mod:`cbfverify.chunks`): trials and states are drawn per
chunk from seeds derived from (seed, measure, block index). The blocks are the same at every grid
point, so all points share their trial initial conditions (common random numbers: differences
between points are the parameters' effect, not sampling noise), and the table is identical
whatever runs the chunks.
"""

from __future__ import annotations

import csv
import functools
import itertools
import json
import math
import textwrap
from collections import Counter
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import NDArray

from cbfverify import montecarlo as mc
from cbfverify.chunks import Chunk, Executor, chunk_seed, plan_groups, run_chunks
from cbfverify.errors import InvalidArgument
from cbfverify.feasibility import is_feasible
from cbfverify.filters import safety_filter
from cbfverify.intersample import enclose_min_h
from cbfverify.montecarlo.limits import check_finite_rows, check_protocol
from cbfverify.nominal import nominal_pd
from cbfverify.output import atomic_path, check_output_dir, save_figure, save_npz, staged_dir, write_text
from cbfverify.params import FilterParams
from cbfverify.progress import Progress
from cbfverify.sampled_data import in_second_order_set
from cbfverify.verify import MAX_STATES

__all__ = [
    "EXCEED_REL",
    "MAX_ATTRIBUTED",
    "MAX_OBSTACLE_RADIUS",
    "MIN_OBSTACLE_RADIUS",
    "MAX_RUN_CHUNKS",
    "MEASURES",
    "OUTPUT_NAMES",
    "S2_DRAWS_PER_STATE",
    "SWEEP_PARAMETERS",
    "HORIZON",
    "TABLE_I",
    "Grid",
    "SweepResult",
    "check_settings",
    "plot_heatmaps",
    "run_sweep",
    "s2_states",
]

#: The parameters a sweep can vary, in the order of the table's columns and of the grid.
SWEEP_PARAMETERS: tuple[str, ...] = ("lam", "u_max", "dt", "obstacle_radius", "eps")
#: The paper's Table I point (dt from Section V-A), marked on every heat map.
TABLE_I: dict[str, float] = {"lam": 1.0, "u_max": 2.0, "dt": 0.01, "obstacle_radius": 1.0, "eps": 1e-10}
#: The Monte Carlo horizon [s] of a grid unless given (Section V: 20 s).
HORIZON = 20.0
#: Trials per chunk: a few seconds of the sampled-data filter's per-step Python loop.
TRIAL_CHUNK = 250
# How a trial block is drawn, in the checkpoint key (a checkpoint of another draw is refused): from the
# block's whole seed sequence; the first draw seeded draw_trials with one 32-bit word of it.
_TRIAL_DRAW = "draw_trials(chunk_seed sequence)/2"
#: S2 states per chunk (the enclosure is ~10^6 states/s; 20,000 keeps a chunk well under a second).
STATE_CHUNK = 20_000
#: Collisions of the paper's filter attributed per chunk of trials (each costs a continuous-time
#: solve_ivp run of the trial): enough for the cause shares, bounded where the rate is high.
MAX_ATTRIBUTED = 10
#: ``||u*|| > U_max (1 + 2^-40)`` counts as a norm exceedance: 2^-40 ~ 9e-13 is far above the float64
#: rounding of the saturation (gamma_5 ~ 5.6e-16 relative, cbfverify.rounding.saturation_error_bound),
#: so rounding never counts, and far below any excess that matters to an actuator.
EXCEED_REL = 2.0**-40
#: The region of state space whose S2 states are sampled (see :func:`s2_states`): positions in
#: [-8, 8]^2 m around the obstacle centre (the Monte Carlo starts and goals lie within 7.3 m of it),
#: velocities in [-3, 3]^2 m/s.
POSITION_HALF_WIDTH = 8.0
VELOCITY_HALF_WIDTH = 3.0
#: The largest obstacle radius [m] of a grid: :data:`POSITION_HALF_WIDTH`, the obstacle inside the position
#: box. Then at least 1 - pi/4 ~ 21 % of the box lies outside the obstacle and, the velocities being drawn
#: symmetrically, at least half of those positions also have hdot + lam h >= 0: at least ~10 % of the uniform
#: draws of :func:`s2_states` are in S2. Beyond it the share falls to 0 at sqrt(2) * 8 ~ 11.3 m (the obstacle
#: covers the box), and the sampling of S2 would take ever longer, then forever.
MAX_OBSTACLE_RADIUS = POSITION_HALF_WIDTH
#: The smallest obstacle radius [m] of a grid. :func:`s2_states`' grazing draws put h = r^2 10^-12..10^-2
#: and divide by |d| = sqrt(r^2 + h): below ~2.2e-162 r * r underflows to 0 and the draws were 0 / 0
#: (NaN velocities, refused mid-run as "v contains NaN"), and below ~1.5e-148 r^2 10^-12 is subnormal,
#: so the grazing states lose their h. At 1e-145 the least h, 1e-302, is a normal float64 with room.
MIN_OBSTACLE_RADIUS = 1e-145
#: Draws :func:`s2_states` makes per requested state (of at least 64 states) before it gives up: ten times
#: the ~10 draws per state that the smallest share allowed by :data:`MAX_OBSTACLE_RADIUS` needs, so that
#: a grid's sampling never fails by chance, and no input can keep the sampling running.
S2_DRAWS_PER_STATE = 100

#: Heat-mapped measures: column -> label.
MEASURES: dict[str, str] = {
    "filter_rate": "collision rate, paper's filter",
    "sd_rate": "collision rate, sampled-data filter",
    "s2_infeasible_fraction": "fraction of S2 where (18) fails",
    "norm_exceedance_rate": "||u*|| > U_max rate on S2",
    "worst_dip_lo": "worst certified intersample min h (lower bound)",
}
#: Every file name a sweep writes into ``--out`` (in some run): after a run, those of them it did
#: not write (the sampled-data heat map of a run with ``--no-sampled-data``) are removed, so that
#: ``--out`` holds one run's outputs; no other file there is touched.
OUTPUT_NAMES: tuple[str, ...] = ("sweep.parquet", "sweep.csv", "sweep.json", "heatmaps.npz",
                                 *(f"heatmap_{m}.{ext}" for m in MEASURES for ext in ("png", "svg")))
#: Most chunks (of :data:`TRIAL_CHUNK` trials or :data:`STATE_CHUNK` states) one run plans, over all its
#: grid points. The plan and the chunks' results are held in the client (~1-2 kB a chunk), and
#: 200,000 chunks are about a week of one core (a trial chunk takes a few seconds): the bound keeps a
#: typo such as ``--trials 1e9`` over four points (16 million chunks, GBs of plan) a usage error.
MAX_RUN_CHUNKS = 200_000


def _values(name: str, value: Any) -> tuple[float, ...]:
    try:
        vals = tuple(float(x) for x in value)
    except (TypeError, ValueError):
        raise InvalidArgument(f"{name}={value!r} must be a list of numbers") from None
    if not vals:
        raise InvalidArgument(f"{name}={value!r} must list at least one value")
    if not all(math.isfinite(x) and x > 0 for x in vals):
        raise InvalidArgument(f"{name}={value!r}: every value must be a positive finite number")
    if len(set(vals)) != len(vals):
        raise InvalidArgument(f"{name}={value!r} lists a value twice")
    return vals


@dataclass(frozen=True, slots=True)
class Grid:
    """The grid: every combination of the listed values (a parameter not listed stays at Table I).

    Parameters
    ----------
    lam, u_max, dt, obstacle_radius, eps
        Values of each parameter (positive, finite, distinct); ``horizon / dt`` must be whole and at
        most :data:`cbfverify.montecarlo.protocol.MAX_STEPS`; every ``obstacle_radius`` at least
        :data:`MIN_OBSTACLE_RADIUS` = 1e-145 m (the grazing draws' h = r^2 10^-12 a normal float64) and at most
        :data:`MAX_OBSTACLE_RADIUS` = :data:`POSITION_HALF_WIDTH` = 8 m (the obstacle inside the position
        box whose S2 states are sampled, so that at least 1 - pi/4 ~ 21 % of the box is outside it); every
        point within the range of the closed-loop simulation with the failure attribution, as
        ``montecarlo`` checks it (:func:`cbfverify.montecarlo.limits.check_protocol`: ``lam`` within the
        attribution's budget at this ``horizon``, the first step's magnitudes below ``MAGNITUDE_LIMIT``).
    horizon
        The Monte Carlo horizon [s] of every grid point (one value, not swept; 20 s, Section V).
    """

    lam: tuple[float, ...] = (TABLE_I["lam"],)
    u_max: tuple[float, ...] = (TABLE_I["u_max"],)
    dt: tuple[float, ...] = (TABLE_I["dt"],)
    obstacle_radius: tuple[float, ...] = (TABLE_I["obstacle_radius"],)
    eps: tuple[float, ...] = (TABLE_I["eps"],)
    horizon: float = HORIZON

    def __post_init__(self) -> None:
        for name in SWEEP_PARAMETERS:
            object.__setattr__(self, name, _values(name, getattr(self, name)))
        too_small = [r for r in self.obstacle_radius if r < MIN_OBSTACLE_RADIUS]
        if too_small:
            raise InvalidArgument(
                f"obstacle_radius={too_small[0]!r} (--obstacle-radius) must be at least {MIN_OBSTACLE_RADIUS:g} m: "
                "the grazing S2 states are drawn at h = r^2 10^-12..10^-2, which below it underflows float64 "
                "(subnormal, then 0)")
        too_big = [r for r in self.obstacle_radius if r > MAX_OBSTACLE_RADIUS]
        if too_big:
            raise InvalidArgument(
                f"obstacle_radius={too_big[0]!r} must be at most {MAX_OBSTACLE_RADIUS:g} m, the half-width of the "
                f"position box [-{POSITION_HALF_WIDTH:g}, {POSITION_HALF_WIDTH:g}]^2 whose S2 states are sampled (a "
                "larger obstacle leaves less than 1 - pi/4 ~ 21% of the box outside it)")
        h = self.horizon
        if isinstance(h, bool) or not isinstance(h, (int, float)) or not (math.isfinite(h) and h > 0):
            raise InvalidArgument(f"horizon={h!r} must be one positive finite number [s] (it is not swept)")
        object.__setattr__(self, "horizon", float(h))
        for pt in self.points():
            # Validates every point (FilterParams, whole number of steps), and the simulation's range as
            # montecarlo checks it: every trial chunk attributes its collisions (mc.attribute, a
            # continuous-time solve_ivp run), which at lam = 1e20 failed mid-run with SolverError (exit 3)
            # instead of being refused with the grid, before --out is created.
            check_protocol(self.protocol(pt), attribution=True, remedy=(
                "cbfverify sweep attributes the paper's filter's collisions at every grid point: give smaller "
                "lam values (--lam) or a shorter horizon (--horizon)"))

    @property
    def axes(self) -> tuple[str, ...]:
        """The swept parameters (more than one value), in :data:`SWEEP_PARAMETERS` order."""
        return tuple(n for n in SWEEP_PARAMETERS if len(getattr(self, n)) > 1)

    def points(self) -> list[dict[str, float]]:
        """Every grid point, the last parameter varying fastest."""
        return [dict(zip(SWEEP_PARAMETERS, combo, strict=True))
                for combo in itertools.product(*(getattr(self, n) for n in SWEEP_PARAMETERS))]

    def protocol(self, point: Mapping[str, float]) -> mc.Protocol:
        """The Monte Carlo protocol (Section V, Table I) at ``point``, over the grid's horizon."""
        prm = FilterParams(lam=point["lam"], u_max=point["u_max"], obstacle_radius=point["obstacle_radius"],
                           eps=point["eps"])
        return mc.Protocol(params=prm, dt=point["dt"], horizon=self.horizon)

    def to_dict(self) -> dict[str, Any]:
        """``{parameter: [values]}`` and ``horizon`` (one number)."""
        return {**{n: list(getattr(self, n)) for n in SWEEP_PARAMETERS}, "horizon": self.horizon}


# ---- S2 states ----------------------------------------------------------------------------------

def _unit(rng: np.random.Generator, n: int) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
    t = rng.uniform(0, 2 * np.pi, n)
    nrm = np.stack([np.cos(t), np.sin(t)], axis=1)
    return nrm, np.stack([-nrm[:, 1], nrm[:, 0]], axis=1)


def _draw_uniform(rng: np.random.Generator, n: int, prm: FilterParams, goal_box: Any) -> tuple[Any, Any, Any]:
    o = np.asarray(prm.obstacle_center)
    p = o + rng.uniform(-POSITION_HALF_WIDTH, POSITION_HALF_WIDTH, (n, 2))
    v = rng.uniform(-VELOCITY_HALF_WIDTH, VELOCITY_HALF_WIDTH, (n, 2))
    (gx0, gx1), (gy0, gy1) = goal_box
    goal = np.stack([rng.uniform(gx0, gx1, n), rng.uniform(gy0, gy1, n)], axis=1)
    return p, v, nominal_pd(p, v, goal)


def _draw_grazing(rng: np.random.Generator, n: int, prm: FilterParams) -> tuple[Any, Any, Any]:
    # just outside the obstacle (h = 1e-12..1e-2 r^2), moving along it, hdot + lam h in [0, lam h]:
    # where the intersample gap opens (Remark IV.2); commands mostly saturated
    o = np.asarray(prm.obstacle_center)
    r, lam = prm.obstacle_radius, prm.lam
    nrm, tan = _unit(rng, n)
    h0 = r * r * 10.0 ** rng.uniform(-12, -2, n)
    nd = np.sqrt(r * r + h0)
    hdot = lam * h0 * (rng.uniform(0, 1, n) - 1.0)
    speed = rng.uniform(0.2, VELOCITY_HALF_WIDTH, n) * rng.choice([-1.0, 1.0], n)
    v = (hdot / (2 * nd))[:, None] * nrm + speed[:, None] * tan
    u = rng.uniform(-3, 3, (n, 2)) * prm.u_max
    return o + nd[:, None] * nrm, v, u


def s2_states(rng: np.random.Generator, n: int, params: FilterParams, *, grazing: bool = False,
              goal_box: Any = ((3.0, 7.0), (-2.0, 2.0))) -> tuple[NDArray[np.float64], ...]:
    r"""``n`` states of :math:`S_2`, each with a nominal command: ``(p, v, u_nom)``.

    ``grazing=False``: uniform on :math:`S_2 \cap B`, :math:`B` = positions within
    :data:`POSITION_HALF_WIDTH` of the obstacle centre (per axis) and velocities in
    :math:`[-3, 3]^2` m/s (rejection sampling; membership decided exactly by
    :func:`cbfverify.sampled_data.in_second_order_set`); the command is the PD law (6) towards a
    goal uniform in ``goal_box`` (the Monte Carlo goals). ``grazing=True``: states of :math:`S_2`
    within :math:`10^{-12}..10^{-2} r^2` of the obstacle, moving along it, commands uniform in
    :math:`[-3U_{\max}, 3U_{\max}]^2` (the states where the intersample dip is largest).

    Raises
    ------
    InvalidArgument
        ``n`` is not a non-negative integer, or fewer than ``n`` states of :math:`S_2` were found in
        :data:`S2_DRAWS_PER_STATE` draws per state (at least 64 states' worth): :math:`S_2 \cap B`
        is (nearly) empty, e.g. an obstacle radius above :data:`MAX_OBSTACLE_RADIUS`.
    """
    if isinstance(n, bool) or not isinstance(n, (int, np.integer)) or n < 0:
        raise InvalidArgument(f"n={n!r} must be a non-negative integer")
    n = int(n)
    # A bounded number of draws: where S2 misses the box (an obstacle covering the box) rejection
    # sampling would never end; the bound is far above what any grid's radius needs.
    budget = S2_DRAWS_PER_STATE * max(n, 64)
    ps, vs, us, have, drawn = [], [], [], 0, 0
    while have < n:
        if drawn >= budget:
            raise InvalidArgument(
                f"s2_states: only {have} of n={n} states of S2 in {drawn} {'grazing' if grazing else 'uniform'} draws "
                f"(obstacle_radius={params.obstacle_radius!r}, lam={params.lam!r}, positions within "
                f"{POSITION_HALF_WIDTH:g} m of the centre): too few draws are in S2; obstacle_radius <= "
                f"{MAX_OBSTACLE_RADIUS:g} leaves enough of the box")
        m = max(64, 2 * (n - have))
        p, v, u = _draw_grazing(rng, m, params) if grazing else _draw_uniform(rng, m, params, goal_box)
        keep = in_second_order_set(p, v, params, exact=True)
        ps.append(p[keep])
        vs.append(v[keep])
        us.append(u[keep])
        have += int(keep.sum())
        drawn += m
    if not ps:  # n == 0 (a chunk of one state has no uniform half): empty (0, 2) arrays
        return tuple(np.empty((0, 2)) for _ in range(3))
    return tuple(np.concatenate(a)[:n] for a in (ps, vs, us))


# ---- chunk functions (run on the workers) -------------------------------------------------------

def _block_trials(seed: int, block: int, size: int, protocol: mc.Protocol) -> mc.TrialSet:
    """The trials of block ``block`` (of :data:`TRIAL_CHUNK`) of root ``seed`` under ``protocol``: ``size`` of them.

    ``mc.draw_trials(size, ...)`` of the block's sequence: a block of ``size`` trials, not the first
    ``size`` of the full block's :data:`TRIAL_CHUNK` (``_uniform`` draws the x coordinates of all
    trials, then the y coordinates, so a shorter draw is not a prefix of a longer one): a run of 300
    trials is not the first 300 of a run of 500. Within one run every grid point is cut into chunks
    of the same sizes, so every point sees the same trials.

    Drawn from the block's whole seed sequence ``chunk_seed(seed, "sweep/trials", block)``: one 32-bit
    word of it as an integer seed made blocks 115,804 and 118,488 of seed 0 the same trials.
    """
    return mc.draw_trials(size, chunk_seed(seed, "sweep/trials", block), protocol)


def _trials_chunk(chunk: Chunk, *, protocols: tuple[mc.Protocol, ...], seed: int, sampled: bool) -> dict[str, Any]:
    prot = protocols[int(chunk.group)]
    # the same trials at every grid point: the seed names the block of trials, not the point
    trials = _block_trials(seed, chunk.start // TRIAL_CHUNK, chunk.size, prot)
    rows = [mc.Row("filter", safety_filter)]
    if sampled:
        row = mc.sampled_data_row(prot.dt)
        if row is None:
            raise InvalidArgument("the sampled-data row needs cbfverify.sampled_data")
        rows.append(row)
    res = mc.run_rows(trials, prot, rows)
    # A row whose loop left float64 has no meaningful rate or norms (montecarlo refuses it too).
    check_finite_rows({"filter": res["filter"]}, prot)
    if sampled:
        try:
            check_finite_rows({"sampled-data": res["sampled-data"]}, prot)
        except InvalidArgument as exc:
            raise InvalidArgument(f"{exc}; or sweep without that row (--no-sampled-data)") from None
    hit = np.flatnonzero(res["filter"].collided)
    attributed = mc.attribute(trials, prot, hit[:MAX_ATTRIBUTED])
    out: dict[str, Any] = {
        "trials": len(trials), "filter_collisions": len(hit), "filter_attributed": len(attributed),
        "filter_causes": dict(Counter(a.primary for a in attributed)),
        "filter_exceeding_trials": int(np.count_nonzero(res["filter"].max_norm > prot.params.u_max * (1 + EXCEED_REL))),
    }
    if sampled:
        sd = np.flatnonzero(res["sampled-data"].collided)
        z0 = mc.second_order_margin(trials.p0[sd], trials.v0[sd], prot.params) if len(sd) else np.empty(0)
        d = trials.p0[sd] - np.asarray(prot.params.obstacle_center)
        h0 = np.einsum("ij,ij->i", d, d) - prot.params.obstacle_radius ** 2
        start = np.where(h0 < 0, "unsafe-start", np.where(z0 < 0, "outside-second-order-set", "start-in-S2"))
        out["sd_collisions"] = len(sd)
        out["sd_start_causes"] = {str(k): int(c) for k, c in Counter(start.tolist()).items()}
    return out


def _states_chunk(chunk: Chunk, *, protocols: tuple[mc.Protocol, ...], seed: int) -> dict[str, Any]:
    prot = protocols[int(chunk.group)]
    prm, dt = prot.params, prot.dt
    rng = np.random.default_rng(chunk_seed(seed, "sweep/states", chunk.start // STATE_CHUNK))
    n_u = chunk.size // 2
    p, v, u_nom = s2_states(rng, n_u, prm, goal_box=prot.goal_box)
    feas = np.asarray(is_feasible(p, v, prm), dtype=bool)
    u = safety_filter(p, v, u_nom, prm)
    exceed = np.sqrt(np.einsum("ij,ij->i", u, u)) > prm.u_max * (1 + EXCEED_REL)
    pg, vg, ug = s2_states(rng, chunk.size - n_u, prm, grazing=True)
    P, V = np.concatenate([p, pg]), np.concatenate([v, vg])
    U = np.concatenate([u, safety_filter(pg, vg, ug, prm)])
    lo, hi = enclose_min_h(P, V, U, dt, prm)
    j = int(np.argmin(lo))
    return {"s2_states": n_u, "s2_infeasible": int(np.count_nonzero(~feas)), "s2_exceed": int(exceed.sum()),
            "dip_states": len(P), "dip_negative": int(np.count_nonzero(hi < 0)),
            "worst_dip_lo": float(lo[j]), "worst_dip_hi": float(hi[j]),
            "worst_dip_state": {"p": P[j].tolist(), "v": V[j].tolist(), "u": U[j].tolist()}}


# ---- the sweep ----------------------------------------------------------------------------------

@dataclass(frozen=True, slots=True)
class SweepResult:
    """One row per grid point (:attr:`rows`), plus the settings that produced it."""

    grid: Grid
    trials: int
    states: int
    seed: int
    sampled_data: bool
    rows: tuple[dict[str, Any], ...] = field(default=())

    def table_columns(self) -> list[str]:
        """The columns of the flat table (Parquet/CSV): scalars only, causes as ``cause:count`` text."""
        return list(self.rows[0]) if self.rows else []

    def to_dict(self) -> dict[str, Any]:
        """The JSON document: settings and rows."""
        return {"grid": self.grid.to_dict(), "trials": self.trials, "states": self.states, "seed": self.seed,
                "sampled_data": self.sampled_data, "rows": [dict(r) for r in self.rows]}

    def write(self, out: str | Path) -> list[Path]:
        """Write ``sweep.parquet``, ``sweep.csv``, ``sweep.json`` and the heat maps into ``out``."""
        import pyarrow as pa
        import pyarrow.parquet as pq

        d = check_output_dir(out, "--out")
        cols = self.table_columns()
        flat = [{k: _flat(r[k]) for k in cols} for r in self.rows]
        table = pa.Table.from_pylist(flat)
        table = table.replace_schema_metadata({"cbfverify": json.dumps({k: v for k, v in self.to_dict().items()
                                                                        if k != "rows"})})
        # All files into a staging directory, then put in place together (cbfverify.output.staged_dir): an
        # interrupt while the figures are drawn (1-2 s) leaves the previous run's files, not a mix of
        # two runs; and the names this run does not write (sd_rate's map without the sampled-data row)
        # are removed with the same step.
        with staged_dir(d, OUTPUT_NAMES, option="--out") as stage:
            files = [stage / "sweep.parquet", stage / "sweep.csv", stage / "sweep.json"]
            with atomic_path(files[0], option="--out") as tmp:
                pq.write_table(table, tmp)
            with atomic_path(files[1], option="--out") as tmp, tmp.open("w", newline="") as fh:
                w = csv.DictWriter(fh, fieldnames=cols)
                w.writeheader()
                w.writerows(flat)
            write_text(files[2], json.dumps(self.to_dict(), indent=1, default=str) + "\n", option="--out")
            files += plot_heatmaps(self, stage)
        return [d / f.name for f in files]


def _flat(x: Any) -> Any:
    if isinstance(x, dict):
        return "; ".join(f"{k}:{v}" for k, v in sorted(x.items(), key=lambda kv: (-kv[1], kv[0])))
    return x


def _chunk_count(grid: Grid, *, trials: int, states: int) -> int:
    """The chunks a run plans: ``ceil(trials / TRIAL_CHUNK) + ceil(states / STATE_CHUNK)`` per grid point."""
    return len(grid.points()) * (-(-trials // TRIAL_CHUNK) + -(-states // STATE_CHUNK))


def check_settings(*, trials: int, states: int, seed: int, grid: Grid | None = None) -> None:
    """Validate :func:`run_sweep`'s ``trials``, ``states`` and ``seed`` (before any work or output).

    With ``grid``, also the size of the whole run: at most :data:`MAX_RUN_CHUNKS` chunks over all its
    grid points (:func:`run_chunks_needed`).

    Raises
    ------
    InvalidArgument
        ``trials`` or ``states`` is not an integer >= 2 (``states`` is split into a uniform and a
        grazing half, and the uniform half must not be empty) or is above its bound per grid point
        (:data:`cbfverify.montecarlo.MAX_TRIALS`, :data:`cbfverify.verify.MAX_STATES`), ``seed`` is
        not a non-negative integer, or the run over ``grid`` would plan more than
        :data:`MAX_RUN_CHUNKS` chunks.
    """
    # States per grid point: the bound of verify's sweeps (about a day of the two-core machine).
    for name, val, most in (("trials", trials, mc.MAX_TRIALS), ("states", states, MAX_STATES)):
        if isinstance(val, bool) or not isinstance(val, int) or val < 2:
            raise InvalidArgument(f"{name}={val!r} must be an integer >= 2")
        if val > most:  # --trials 1e300 would plan 10^297 chunks
            raise InvalidArgument(f"{name}={val:,} is above {most:,} per grid point")
    if isinstance(seed, bool) or not isinstance(seed, int) or seed < 0:
        raise InvalidArgument(f"seed={seed!r} must be a non-negative integer")
    if grid is not None:
        # The cap is on the run, not the point: the plan (and every chunk's result) is held in the
        # client, so four points of 10^9 trials planned 16 million chunks and ran out of memory.
        n = len(grid.points())
        need = _chunk_count(grid, trials=trials, states=states)
        if need > MAX_RUN_CHUNKS:
            raise InvalidArgument(
                f"the run would take {need:,} chunks ({n:,} grid point{'s' if n != 1 else ''} x ({trials:,} trials "
                f"in chunks of {TRIAL_CHUNK:,} + {states:,} states in chunks of {STATE_CHUNK:,})), more than "
                f"MAX_RUN_CHUNKS = {MAX_RUN_CHUNKS:,} per run: give fewer grid points, --trials or --states")


def run_sweep(grid: Grid, *, trials: int = 1000, states: int = 20_000, seed: int = 0, sampled_data: bool = True,
              executor: Executor | None = None, progress: Progress | None = None) -> SweepResult:
    """Evaluate every grid point (see the module docstring); chunked on ``executor``.

    Parameters
    ----------
    grid
        The parameter grid.
    trials
        Monte Carlo trials per grid point (Section V-C uses 10^4).
    states
        S2 states per grid point: in each block of :data:`STATE_CHUNK`, half (rounded down) uniform on
        S2 (the fraction where (18) fails and the norm-exceedance rate are of these), the rest grazing;
        the dip is over all of them (see :func:`s2_states`).
    seed
        Root seed; the same seed gives the same table.
    sampled_data
        Also run the sampled-data filter on the trials.
    executor, progress
        Where the chunks run (and are checkpointed), and the progress bars.
    """
    check_settings(trials=trials, states=states, seed=seed, grid=grid)
    points = grid.points()
    protocols = tuple(grid.protocol(pt) for pt in points)
    key = {"grid": grid.to_dict(), "trials": trials, "states": states, "sampled_data": sampled_data,
           "trial_draw": _TRIAL_DRAW}
    mc_plan = plan_groups("sweep-montecarlo", {str(i): trials for i in range(len(points))}, TRIAL_CHUNK, seed)
    st_plan = plan_groups("sweep-states", {str(i): states for i in range(len(points))}, STATE_CHUNK, seed)
    mc_run = run_chunks(functools.partial(_trials_chunk, protocols=protocols, seed=seed, sampled=sampled_data),
                        mc_plan, executor=executor, key=key, progress=progress, label="sweep Monte Carlo")
    st_run = run_chunks(functools.partial(_states_chunk, protocols=protocols, seed=seed), st_plan,
                        executor=executor, key=key, progress=progress, label="sweep S2 states")
    rows = [_row(pt, [r for c, r in zip(mc_plan, mc_run.results, strict=True) if c.group == str(i)],
                 [r for c, r in zip(st_plan, st_run.results, strict=True) if c.group == str(i)], sampled_data,
                 grid.horizon)
            for i, pt in enumerate(points)]
    return SweepResult(grid, trials, states, seed, sampled_data, tuple(rows))


def _add(parts: Sequence[Mapping[str, Any]], key: str) -> int:
    return sum(int(p[key]) for p in parts)


def _counts(parts: Sequence[Mapping[str, Any]], key: str) -> dict[str, int]:
    total: Counter[str] = Counter()
    for p in parts:
        total.update(p[key])
    return dict(total)


def _row(point: Mapping[str, float], mcs: Sequence[Mapping[str, Any]], sts: Sequence[Mapping[str, Any]],
         sampled: bool, horizon: float) -> dict[str, Any]:
    n = _add(mcs, "trials")
    k = _add(mcs, "filter_collisions")
    lo, hi = mc.wilson_interval(k, n)
    row: dict[str, Any] = {**point, "table_I": horizon == HORIZON and all(point[p] == TABLE_I[p]
                                                                          for p in SWEEP_PARAMETERS),
                           "trials": n, "filter_collisions": k, "filter_rate": k / n, "filter_ci95_low": lo,
                           "filter_ci95_high": hi, "filter_attributed": _add(mcs, "filter_attributed"),
                           "filter_causes": _counts(mcs, "filter_causes"),
                           "filter_exceeding_trials": _add(mcs, "filter_exceeding_trials")}
    if sampled:
        ks = _add(mcs, "sd_collisions")
        slo, shi = mc.wilson_interval(ks, n)
        row.update({"sd_collisions": ks, "sd_rate": ks / n, "sd_ci95_low": slo, "sd_ci95_high": shi,
                    "sd_start_causes": _counts(mcs, "sd_start_causes")})
    m = _add(sts, "s2_states")
    worst = sts[0]
    for s in sts[1:]:
        if s["worst_dip_lo"] < worst["worst_dip_lo"]:  # strict: the first chunk wins a tie, as in any order
            worst = s
    row.update({"s2_states": m, "s2_infeasible_fraction": _add(sts, "s2_infeasible") / m,
                "norm_exceedance_rate": _add(sts, "s2_exceed") / m, "dip_states": _add(sts, "dip_states"),
                "dip_negative_states": _add(sts, "dip_negative"), "worst_dip_lo": worst["worst_dip_lo"],
                "worst_dip_hi": worst["worst_dip_hi"], "worst_dip_state": json.dumps(worst["worst_dip_state"])})
    return row


# ---- figures ------------------------------------------------------------------------------------

def plot_heatmaps(result: SweepResult, out: str | Path) -> list[Path]:
    """One heat map per measure (PNG + SVG, the arrays in ``heatmaps.npz``), Table I's point marked.

    x is the first swept parameter, y the second (one row if only one is swept); further swept
    parameters give one panel per combination of their values (the last varying fastest). The star
    marks the cell whose every parameter, swept and fixed, is Table I's, over Table I's horizon
    (:data:`HORIZON`, Section V's 20 s); a grid without that point, or over another horizon, has no
    star. ``heatmaps.npz`` holds each measure as a ``(panel, y, x)`` array, ``axis_<name>``
    for every swept parameter (its values in grid order) and ``panel_<name>`` for each panel
    parameter (its value in each panel).
    """
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    grid, rows = result.grid, result.rows
    axes = list(grid.axes) or ["lam"]
    xname = axes[0]
    yname = axes[1] if len(axes) > 1 else None
    rest = axes[2:]
    xs = getattr(grid, xname)
    ys = getattr(grid, yname) if yname else (None,)
    panels = list(itertools.product(*(getattr(grid, n) for n in rest))) or [()]
    fixed = {n: getattr(grid, n)[0] for n in SWEEP_PARAMETERS if n not in axes}
    d = Path(out)
    files: list[Path] = []
    # Every swept parameter's values (x, y and the panels'), and each panel's value of every panel
    # parameter: the npz read alone names every cell of (panel, y, x).
    arrays: dict[str, Any] = {f"axis_{n}": np.asarray(getattr(grid, n)) for n in axes}
    for k, n in enumerate(rest):
        arrays[f"panel_{n}"] = np.asarray([combo[k] for combo in panels])
    # Table I's cell: only where every parameter, swept or fixed, and the horizon are Table I's (no star
    # otherwise): the rates over a 0.1 s horizon are not Table I's experiment, whatever its parameters.
    star = None
    if grid.horizon == HORIZON and all(v == TABLE_I[n] for n, v in fixed.items()) and TABLE_I[xname] in xs \
            and (yname is None or TABLE_I[yname] in ys):
        star = (xs.index(TABLE_I[xname]), ys.index(TABLE_I[yname]) if yname else 0,
                tuple(TABLE_I[n] for n in rest))
    for measure, label in MEASURES.items():
        if rows and measure not in rows[0]:
            continue
        width = 1.6 + 1.3 * len(xs) * len(panels)
        # The title wrapped to the figure's width (constrained_layout does not wrap a suptitle: one line of
        # settings was clipped at both edges of a one-row figure): ~0.6 em a character at 9 pt.
        title = [label, *textwrap.wrap(f"{result.trials:,} trials, {result.states:,} S2 states per point, seed "
                                       f"{result.seed}; " + ", ".join(f"{n}={v:g}" for n, v in fixed.items()),
                                       width=max(30, int(width * 72 / (9 * 0.6))))]
        fig, axs = plt.subplots(1, len(panels), figsize=(width, 1.8 + 0.9 * len(ys) + 0.15 * (len(title) - 2)),
                                squeeze=False, constrained_layout=True)
        data = np.full((len(panels), len(ys), len(xs)), np.nan)
        for r in rows:
            pi = panels.index(tuple(r[n] for n in rest))
            yi = ys.index(r[yname]) if yname else 0
            data[pi, yi, xs.index(r[xname])] = r[measure]
        arrays[measure] = data
        finite = data[np.isfinite(data)]
        vmin, vmax = (float(finite.min()), float(finite.max())) if finite.size else (0.0, 1.0)
        for pi, combo in enumerate(panels):
            ax = axs[0, pi]
            im = ax.imshow(data[pi], origin="lower", aspect="auto", cmap="viridis", vmin=vmin,
                           vmax=vmax if vmax > vmin else vmin + 1e-300)
            for (yi, xi), val in np.ndenumerate(data[pi]):
                ax.text(xi, yi, f"{val:.3g}", ha="center", va="center", fontsize=7,
                        color="w" if val < (vmin + vmax) / 2 else "k")
            ax.set_xticks(range(len(xs)), [f"{x:g}" for x in xs])
            ax.set_xlabel(_axis_label(xname))
            if yname:
                ax.set_yticks(range(len(ys)), [f"{y:g}" for y in ys])
                ax.set_ylabel(_axis_label(yname))
            else:
                ax.set_yticks([])
            if star is not None and combo == star[2]:
                ax.plot(star[0], star[1], marker="*", ms=16, mfc="none", mec="red", mew=1.5, ls="none",
                        label="Table I (" + ", ".join(f"{n}={TABLE_I[n]:g}" for n in axes) + ")")
                ax.legend(loc="upper right", fontsize=7, framealpha=0.8)
            if rest:
                ax.set_title(", ".join(f"{n}={c:g}" for n, c in zip(rest, combo, strict=True)), fontsize=9)
        fig.colorbar(im, ax=list(axs[0]), label=label)
        fig.suptitle("\n".join(title), fontsize=9)
        for ext in ("png", "svg"):
            path = d / f"heatmap_{measure}.{ext}"
            save_figure(fig, path, option="--out", dpi=120)
            files.append(path)
        plt.close(fig)
    files.append(save_npz(d / "heatmaps.npz", arrays, option="--out"))
    return files


def _axis_label(name: str) -> str:
    return {"lam": "lambda [1/s]", "u_max": "U_max [m/s^2]", "dt": "dt [s]", "obstacle_radius": "obstacle radius [m]",
            "eps": "eps (safeguard threshold) [m^2]"}[name]
