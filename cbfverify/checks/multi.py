r"""Several obstacles and the joint problem, by the exact active-set argument (:mod:`cbfverify.multi`).

One registered check, ``multi``, returns four rows:

``multi-kkt`` (toolkit)
    On random scenes (K in {2, 3, 5} obstacles drawn per seed, states placed near the
    obstacles so that constraints bind, with and without the actuation disk), every
    feasible answer of :func:`cbfverify.multi.multi_filter` is certified by the KKT
    conditions *within rounding*: primal feasibility within a bound derived here from the
    data (:math:`\rho = 2^{22}u S`, :func:`data_scale`; never the solver's ``error_bound``);
    there exist multipliers :math:`\mu \ge 0` on the tight constraints with stationarity
    residual :math:`\|u - \tilde u - \sum \mu_j A_j^\top + \mu_d u\|` within its bound (the cone
    of the tight gradients is searched over subsets of at most two generators, which
    suffices in the plane by the conic Carathéodory theorem). Infeasible answers are compared
    with :func:`cbfverify.multi.multi_feasible` (``Solvers.feasible``; it shares the candidate
    code, so this is consistency, not independence) and, independently, a subsample by this
    module's own rational enumeration (half-planes) or one obstacle failing (18) exactly (disk).
    KKT within rounding cannot see errors the conditioning hides (near-parallel lines), so the
    row also compares with this module's exact rational QP on dyadic states and on
    near-parallel / near-concurrent scenes (:func:`degenerate_scene`), within :math:`2^{22}u S`;
    and a subsample with OSQP (eps 1e-10, polishing; a feasibility disagreement counts as one).
``multi-k1-equals-reference`` (toolkit)
    K = 1 without the disk equals :func:`cbfverify.safety_filter` (values equal; bit
    patterns up to the sign of zero) on every stratum of :func:`cbfverify.sampling.sample_all`;
    so does :func:`cbfverify.multi.sequential_filter`.
``multi-joint-equals-17`` (toolkit)
    K = 1 with the disk against the 256-bit exact solution of (17)
    (:func:`cbfverify.bench.joint_projection`), and infeasible exactly where
    :func:`cbfverify.is_feasible` says so.
``remark-II-multi`` (paper)
    Line 164: the naive composition (saturate, then project onto each half-plane in turn)
    is compared with the exact solution on two-obstacle states.
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from fractions import Fraction
from typing import Any

import mpmath
import numpy as np
from numpy.typing import NDArray

from cbfverify import bench, multi, stats
from cbfverify.claims import Claim, Verdict
from cbfverify.feasibility import is_feasible
from cbfverify.filters import safety_filter, saturate
from cbfverify.multi import MultiFilterResult, Obstacle
from cbfverify.params import FilterParams
from cbfverify.rounding import UNIT_ROUNDOFF, b_error_bound, gamma
from cbfverify.sampling import sample_all
from cbfverify.verify import CheckContext, register_check

__all__ = ["SQUEEZE", "Solvers", "data_scale", "kkt_certify", "multi_claims", "random_scene", "squeeze_claim"]

FloatArray = NDArray[np.float64]
_U = UNIT_ROUNDOFF
_GAMMA_B = gamma(12)  # rounding of b_j and of d = p - p_k (see cbfverify.multi)
# Tolerances of the certificates are derived here from the data, never from the solver's
# reported error_bound: cbfverify.multi keeps a float answer only where its (first-order)
# error estimate is at most 2^20 u S, S = |u~|_1 + |u|_1 + max_k B_k/||A_k|| [+ U_max] (the
# data's scale; B_k the magnitude sum of b_k, rounding.b_error_bound), and computes the rest
# exactly (rounded once). The certificate allows 2^22 u S (~4.7e-10 S): a factor 4 over that
# threshold for the first-order estimates (worst seen 2x, docs/multi_obstacle.md), and far below
# the errors of the bugs it must catch (answers off by ~3e-8 S or more; tests/test_multi.py).
_TOL_REL = 2.0**22
# OSQP (eps_abs = eps_rel = 1e-10, polished) vs the exact solution: polishing solves the
# active set's KKT system directly (~1e-12 here); without it the termination criterion
# bounds the residual by ~1e-10 * (1 + |q|) ~ 1e-9 for these states; 1e-6 leaves a factor > 100.
_OSQP_ABS = 1e-6

STATEMENT = ('"Extension to multiple obstacles would require either a QP solver or an active-set argument" '
             "(Section II-G, line 164): the closed-form projection (14) does not extend by composition")


@dataclass(frozen=True, slots=True)
class Solvers:
    """The functions under test (the library's by default; tests substitute broken ones)."""

    filter: Callable[..., MultiFilterResult] = multi.multi_filter
    feasible: Callable[..., Any] = multi.multi_feasible
    naive: Callable[..., Any] = multi.sequential_filter


# ---- scenes ---------------------------------------------------------------------------------


def random_scene(rng: np.random.Generator, k: int, n: int, params: FilterParams) -> tuple[
        list[Obstacle], FloatArray, FloatArray, FloatArray]:
    """``k`` obstacles in [-2, 2]^2 and ``n`` states near them: (obstacles, p, v, u_nom).

    Positions sit at distance ``r_k + U(-0.2, 0.8)`` from a random obstacle (inside and
    outside, where its half-plane binds), or, for a third of the states, near the midpoint
    of two obstacles (where two constraints bind together); speeds up to 2 and nominal
    commands up to 2 U_max (so that saturation acts on some). A quarter of the states
    approach an obstacle from afar, where the constraint sets become empty.
    """
    centres = rng.uniform(-2.0, 2.0, (k, 2))
    radii = rng.uniform(0.3, 1.0, k)
    obstacles = [Obstacle((float(c[0]), float(c[1])), float(r)) for c, r in zip(centres, radii, strict=True)]
    pick = rng.integers(0, k, n)
    th = rng.uniform(0.0, 2.0 * np.pi, n)
    dist = radii[pick] + rng.uniform(-0.2, 0.8, n)
    p = centres[pick] + dist[:, None] * np.stack([np.cos(th), np.sin(th)], axis=1)
    if k > 1:
        other = (pick + rng.integers(1, k, n)) % k
        mid = 0.5 * (centres[pick] + centres[other]) + rng.normal(0.0, 0.3, (n, 2))
        use_mid = rng.uniform(size=n) < 1.0 / 3.0
        p = np.where(use_mid[:, None], mid, p)
    v = rng.uniform(-2.0, 2.0, (n, 2))
    # A quarter approach their obstacle head-on from 1.5..5 away at a speed near lam |d|, where
    # b_k = lam^2 (|d|^2 + r^2) is largest (eq. (12) with d.v = -|d||v|): there b_k > U_max ||A_k||
    # and the set with the disk is empty (test (18)), and opposing half-planes can conflict.
    approach = rng.uniform(size=n) < 0.25
    far = radii[pick] + rng.uniform(1.5, 5.0, n)
    pa = centres[pick] + far[:, None] * np.stack([np.cos(th), np.sin(th)], axis=1)
    p = np.where(approach[:, None], pa, p)
    toward = (centres[pick] - p) * (params.lam * rng.uniform(0.6, 1.4, n))[:, None]
    v = np.where(approach[:, None], toward, v)
    u = rng.uniform(-2.0, 2.0, (n, 2)) * params.u_max
    return obstacles, p, v, u


# ---- KKT certification ---------------------------------------------------------------------


@dataclass(frozen=True, slots=True)
class KKTReport:
    """Counts of one certification run (``bound_fail``: feasible rows whose ``u`` is not finite)."""

    feasible: int
    certified: int
    primal_fail: int
    stationarity_fail: int
    bound_fail: int
    worst_primal: float
    worst_stationarity: float
    first_failure: int | None


def data_scale(ax: FloatArray, ay: FloatArray, bscale: FloatArray, g: NDArray[np.bool_], ut: FloatArray,
               u: FloatArray, u_max: float, norm_bound: bool) -> FloatArray:
    r"""The data's scale :math:`S = \|\tilde u\|_1 + \|u\|_1 + \max_{k \in G} B_k/\|A_k\| [+ U_{\max}]` per row."""
    na = np.sqrt(ax * ax + ay * ay)
    with np.errstate(divide="ignore", invalid="ignore"):
        beta = np.where(g, bscale / np.where(na > 0, na, 1.0), 0.0).max(axis=1, initial=0.0)
    return np.abs(ut).sum(axis=1) + np.abs(u).sum(axis=1) + beta + (u_max if norm_bound else 0.0)


def _bscale(p: FloatArray, v: FloatArray, obstacles: Sequence[Obstacle], lam: float) -> FloatArray:
    d = p[:, None, :] - np.array([o.center for o in obstacles])[None]
    radii = np.array([o.radius for o in obstacles])
    return np.asarray(b_error_bound(d[..., 0], d[..., 1], v[:, None, 0], v[:, None, 1], lam, radii[None]) / gamma(9))


def kkt_certify(p: FloatArray, v: FloatArray, u_nom: FloatArray, obstacles: Sequence[Obstacle],
                params: FilterParams, result: MultiFilterResult, *, norm_bound: bool) -> KKTReport:
    r"""Certify every feasible row of ``result`` by the KKT conditions (module docstring).

    Every tolerance comes from the data, not from ``result.error_bound``: with
    :math:`\rho = 2^{22}u\,S` (:func:`data_scale`; the accuracy :mod:`cbfverify.multi`
    guarantees for a float answer up to its first-order estimates, with a factor 4):

    * primal: :math:`b_j - A_j u \le \|A_j\|\rho + \gamma_{12}B_j + 8u(|A_{jx}u_x| + |A_{jy}u_y|)`,
      disk :math:`\|u\|^2 - U^2 \le 2U\rho + \rho^2 + 16u(\|u\|^2 + U^2)`;
    * tight set: constraints whose residual is within the same bound in absolute value;
    * stationarity: for the exact optimum the residual is 0; moving :math:`u` by :math:`\rho`
      moves it by :math:`\rho(1 + \mu_d)`, the float :math:`A_j` (one rounding in d) by
      :math:`2u\mu_j\|A_j\|`, and its evaluation by :math:`8u` times the sum of the magnitudes.

    This certifies that ``u`` is a KKT point *within rounding*; it cannot see an error that the
    problem's own conditioning hides (near-parallel lines), which the exact comparisons of the
    ``multi-kkt`` row cover.
    """
    ut = saturate(u_nom, params.u_max)
    A, b = multi.multi_constraints(p, v, obstacles, params)
    ax, ay = A[..., 0], A[..., 1]
    bscale = _bscale(p, v, obstacles, params.lam)
    g = ax * ax + ay * ay >= params.eps
    rows = np.flatnonzero(result.feasible)
    u = result.u[rows]
    ax, ay, b, bscale, g, ut = ax[rows], ay[rows], b[rows], bscale[rows], g[rows], ut[rows]
    bound_ok = np.asarray(np.isfinite(u).all(axis=1), dtype=np.bool_)
    u = np.where(bound_ok[:, None], u, 0.0)
    rho = _TOL_REL * _U * data_scale(ax, ay, bscale, g, ut, u, params.u_max, norm_bound)
    na = np.sqrt(ax * ax + ay * ay)
    res = b - (ax * u[:, None, 0] + ay * u[:, None, 1])
    err = na * rho[:, None] + _GAMMA_B * bscale + 8 * _U * (np.abs(ax * u[:, None, 0]) + np.abs(ay * u[:, None, 1]))
    res = np.where(g, res, -np.inf)
    primal = (res <= err).all(axis=1)
    worst_p = float(np.max(np.where(g, res / np.maximum(err, 1e-300), -np.inf), initial=-np.inf))
    n2 = (u * u).sum(axis=1)
    um2 = params.u_max ** 2
    if norm_bound:
        dres = n2 - um2
        derr = 2 * params.u_max * rho + rho * rho + 16 * _U * (n2 + um2)
        primal &= dres <= derr
        worst_p = max(worst_p, float(np.max(dres / derr, initial=-np.inf)))
        disk_tight = np.abs(dres) <= derr
    else:
        disk_tight = np.zeros(len(rows), bool)
    tight = np.abs(res) <= err
    # Generators of the cone: A_j for tight lines, -u for a tight disk (gradient of U^2 - ||u||^2 is -2u).
    gx = np.concatenate([np.where(tight, ax, 0.0), np.where(disk_tight, -u[:, 0], 0.0)[:, None]], axis=1)
    gy = np.concatenate([np.where(tight, ay, 0.0), np.where(disk_tight, -u[:, 1], 0.0)[:, None]], axis=1)
    on = np.concatenate([tight, disk_tight[:, None]], axis=1)
    ng = np.abs(gx) + np.abs(gy)
    r0x, r0y = u[:, 0] - ut[:, 0], u[:, 1] - ut[:, 1]
    base = 8 * _U * (np.abs(u).sum(axis=1) + np.abs(ut).sum(axis=1))
    # Empty cone: mu = 0.
    best = np.hypot(r0x, r0y) - (rho + base)
    m = gx.shape[1]
    with np.errstate(over="ignore", invalid="ignore", divide="ignore"):
        for i in range(m):
            gg = gx[:, i] ** 2 + gy[:, i] ** 2
            mu = (gx[:, i] * r0x + gy[:, i] * r0y) / np.where(gg > 0, gg, 1.0)
            ok = on[:, i] & (gg > 0) & (mu >= 0)
            resid = np.hypot(r0x - mu * gx[:, i], r0y - mu * gy[:, i])
            mud = mu if i == m - 1 else 0.0
            tol = rho * (1 + mud) + base + 10 * _U * mu * ng[:, i]
            best = np.where(ok, np.minimum(best, resid - tol), best)
        for i in range(m):
            for j in range(i + 1, m):
                det = gx[:, i] * gy[:, j] - gy[:, i] * gx[:, j]
                safe = np.where(det != 0, det, 1.0)
                mi = (r0x * gy[:, j] - r0y * gx[:, j]) / safe
                mj = (gx[:, i] * r0y - gy[:, i] * r0x) / safe
                ok = on[:, i] & on[:, j] & (det != 0) & (mi >= 0) & (mj >= 0)
                resid = np.hypot(r0x - mi * gx[:, i] - mj * gx[:, j], r0y - mi * gy[:, i] - mj * gy[:, j])
                mud = mj if j == m - 1 else 0.0
                tol = rho * (1 + mud) + base + 10 * _U * (mi * ng[:, i] + mj * ng[:, j])
                best = np.where(ok, np.minimum(best, resid - tol), best)
    station = best <= 0
    cert = primal & station & bound_ok
    bad = np.flatnonzero(~cert)
    return KKTReport(
        feasible=len(rows), certified=int(cert.sum()), primal_fail=int((~primal).sum()),
        stationarity_fail=int((~station).sum()), bound_fail=int((~bound_ok).sum()), worst_primal=worst_p,
        worst_stationarity=float(np.max(best, initial=-np.inf)),
        first_failure=int(rows[bad[0]]) if len(bad) else None)


# ---- exact references -------------------------------------------------------------------------


def _exact_rows(p: Sequence[float], v: Sequence[float], obstacles: Sequence[Obstacle], params: FilterParams,
                g: Sequence[bool]) -> list[tuple[Fraction, Fraction, Fraction]]:
    F = Fraction
    out = []
    for o, keep in zip(obstacles, g, strict=True):
        if not keep:
            continue
        dx, dy = F(p[0]) - F(o.center[0]), F(p[1]) - F(o.center[1])
        vx, vy = F(v[0]), F(v[1])
        # Written from eqs. (11)-(12) directly, not through cbfverify.formulas.
        b = -(2 * (vx * vx + vy * vy) + 4 * F(params.lam) * (dx * vx + dy * vy)
              + F(params.lam) ** 2 * (dx * dx + dy * dy - F(o.radius) ** 2))
        out.append((2 * dx, 2 * dy, b))
    return out


def exact_halfplane_qp(p: Sequence[float], v: Sequence[float], target: Sequence[float],
                       obstacles: Sequence[Obstacle], params: FilterParams,
                       g: Sequence[bool]) -> tuple[Fraction, Fraction] | None:
    """Exact rational projection of ``target`` (exact as given) onto the guarded half-planes; None if empty."""
    F = Fraction
    rows = _exact_rows(p, v, obstacles, params, g)
    tx, ty = F(target[0]), F(target[1])
    cands = [(tx, ty)]
    for ax, ay, b in rows:
        a2 = ax * ax + ay * ay
        mu = (b - ax * tx - ay * ty) / a2
        cands.append((tx + mu * ax, ty + mu * ay))
    for i in range(len(rows)):
        for j in range(i + 1, len(rows)):
            (a1, b1, c1), (a2_, b2, c2) = rows[i], rows[j]
            det = a1 * b2 - b1 * a2_
            if det != 0:
                cands.append(((c1 * b2 - c2 * b1) / det, (a1 * c2 - a2_ * c1) / det))
    feas = [c for c in cands if all(ax * c[0] + ay * c[1] >= b for ax, ay, b in rows)]
    if not feas:
        return None
    return min(feas, key=lambda c: (c[0] - tx) ** 2 + (c[1] - ty) ** 2)


def exact_feasible(p: Sequence[float], v: Sequence[float], obstacles: Sequence[Obstacle], params: FilterParams,
                   g: Sequence[bool]) -> bool:
    """Exact nonemptiness of the guarded half-planes (projection of 0 exists)."""
    return exact_halfplane_qp(p, v, (0.0, 0.0), obstacles, params, g) is not None


def _guard(p: FloatArray, v: FloatArray, obstacles: Sequence[Obstacle], params: FilterParams) -> NDArray[np.bool_]:
    A, _ = multi.multi_constraints(p, v, obstacles, params)
    return np.asarray(A[..., 0] * A[..., 0] + A[..., 1] * A[..., 1] >= params.eps)


def _osqp_halfplane(ut: FloatArray, A: FloatArray, b: FloatArray, g: NDArray[np.bool_]) -> tuple[FloatArray, str]:
    """OSQP on one state's half-plane QP at eps 1e-10 with polishing: (u, status)."""
    import osqp
    import scipy.sparse as sp

    a = A[g]
    if len(a) == 0:
        return ut.copy(), "trivial"
    solver = osqp.OSQP()
    solver.setup(sp.eye(2, format="csc"), -ut, sp.csc_matrix(a), b[g], np.full(len(a), np.inf), verbose=False,
                 eps_abs=1e-10, eps_rel=1e-10, polishing=True, max_iter=200_000)
    res = solver.solve(raise_error=False)
    return np.asarray(res.x, dtype=np.float64), str(res.info.status)


# ---- rows ---------------------------------------------------------------------------------------


def _kkt_claim(ctx: CheckContext, s: Solvers) -> Claim:
    rng = ctx.rng("multi-kkt")
    prm = ctx.params
    n_total = min(100_000, max(1_000, ctx.states // 20))
    scenes_per_k = 4
    details: dict[str, Any] = {"per_k": {}}
    totals = {"states": 0, "feasible": 0, "certified": 0, "infeasible": 0, "infeasible_certified": 0,
              "infeasible_rational": 0, "infeasible_rational_ok": 0, "infeasible_single_witness": 0,
              "feasibility_disagree": 0}
    fails: list[dict[str, Any]] = []
    osqp_rows: list[tuple[FloatArray, FloatArray, FloatArray, list[Obstacle], NDArray[np.bool_], FloatArray, bool]] = []
    ks = (2, 3, 5, 8)  # 8: the largest K documented; a solver broken only for large K must show here
    n_osqp = 40 if ctx.quick else 150  # per K: OSQP is ~1 ms per tight solve
    per_scene = max(1, n_total // (len(ks) * scenes_per_k * 2))
    with ctx.progress.stage("multi-kkt", total=len(ks) * scenes_per_k * 2 * per_scene, unit="state") as bar:
        for k in ks:
            for sc in range(scenes_per_k):
                obstacles, p, v, u = random_scene(rng, k, per_scene, prm)
                for norm_bound in (False, True):
                    r = s.filter(p, v, u, obstacles, prm, norm_bound=norm_bound)
                    rep = kkt_certify(p, v, u, obstacles, prm, r, norm_bound=norm_bound)
                    # The solver-side exact decision (s.feasible): a consistency check of the two
                    # functions, not an independent one (they share the candidate code); the
                    # independent evidence is the rational enumeration and test (18) below.
                    feas_exact = np.asarray(s.feasible(p, v, obstacles, prm, norm_bound=norm_bound))
                    infeasible = np.flatnonzero(~r.feasible)
                    disagree = np.flatnonzero(r.feasible != feas_exact)
                    totals["states"] += len(p)
                    totals["feasible"] += rep.feasible
                    totals["certified"] += rep.certified
                    totals["infeasible"] += len(infeasible)
                    totals["infeasible_certified"] += int((~feas_exact[infeasible]).sum())
                    totals["feasibility_disagree"] += len(disagree)
                    key = f"K={k},disk={norm_bound}"
                    per = details["per_k"].setdefault(key, {"states": 0, "feasible": 0, "certified": 0,
                                                            "infeasible": 0})
                    per["states"] += len(p)
                    per["feasible"] += rep.feasible
                    per["certified"] += rep.certified
                    per["infeasible"] += len(infeasible)
                    if norm_bound and len(infeasible):
                        # An independent rigorous witness where one exists: a single guarded obstacle
                        # failing test (18) exactly (cbfverify.is_feasible, rational arithmetic).
                        gm = _guard(p[infeasible], v[infeasible], obstacles, prm)
                        wit = np.zeros(len(infeasible), bool)
                        for j, o in enumerate(obstacles):
                            pj = dataclasses.replace(prm, obstacle_center=o.center, obstacle_radius=o.radius)
                            wit |= gm[:, j] & ~np.asarray(is_feasible(p[infeasible], v[infeasible], pj))
                        totals["infeasible_single_witness"] += int(wit.sum())
                    if not norm_bound and len(infeasible):
                        # Rational enumeration, independent of cbfverify.multi, on a few infeasible rows.
                        gm = _guard(p, v, obstacles, prm)
                        for i in infeasible[:16]:
                            totals["infeasible_rational"] += 1
                            totals["infeasible_rational_ok"] += int(not exact_feasible(p[i], v[i], obstacles, prm,
                                                                                       gm[i]))
                    if rep.certified < rep.feasible or len(disagree):
                        bad = rep.first_failure if rep.first_failure is not None else int(disagree[0])
                        if len(fails) < 3:
                            fails.append({"K": k, "norm_bound": norm_bound, "p": p[bad].tolist(),
                                          "v": v[bad].tolist(), "u_nom": u[bad].tolist(),
                                          "obstacles": [[*o.center, o.radius] for o in obstacles],
                                          "u": r.u[bad].tolist(), "feasible": bool(r.feasible[bad]),
                                          "primal_fail": rep.primal_fail, "stationarity_fail": rep.stationarity_fail,
                                          "bound_fail": rep.bound_fail})
                    if not norm_bound and sc == 0:
                        m = n_osqp
                        osqp_rows.append((p[:m], v[:m], u[:m], obstacles, _guard(p[:m], v[:m], obstacles, prm),
                                          r.u[:m], True))
                    bar.advance(len(p))
    # OSQP cross-check (half-planes; OSQP has no disk).
    osqp_stats = {"compared": 0, "agree": 0, "infeasible_agree": 0, "feasibility_disagree": 0, "not_solved": 0,
                  "max_abs_diff": 0.0}
    for p, v, u, obstacles, gm, got, _ in osqp_rows:
        A, b = multi.multi_constraints(p, v, obstacles, prm)
        ut = saturate(u, prm.u_max)
        for i in range(len(p)):
            with bench.quiet_c_stdout():  # OSQP's C code prints "Polishing not needed" regardless of verbose
                x, st = _osqp_halfplane(ut[i], A[i], b[i], gm[i])
            osqp_stats["compared"] += 1
            got_feasible = bool(np.isfinite(got[i]).all())
            if st in ("solved", "trivial") and got_feasible:
                dif = float(np.abs(x - got[i]).max())
                osqp_stats["max_abs_diff"] = max(osqp_stats["max_abs_diff"], dif)
                osqp_stats["agree"] += int(dif <= _OSQP_ABS)
            elif "infeasible" in st and not got_feasible:
                osqp_stats["infeasible_agree"] += 1
            elif st in ("solved", "trivial") or "infeasible" in st:
                # OSQP decided feasibility the other way: a disagreement, counted as one.
                osqp_stats["feasibility_disagree"] += 1
            else:
                osqp_stats["not_solved"] += 1
    osqp_bad = osqp_stats["compared"] - osqp_stats["agree"] - osqp_stats["infeasible_agree"] - osqp_stats["not_solved"]
    # Dyadic states: u~ = u_nom exactly (no saturation), everything rational: the exact QP.
    dy = _dyadic_check(rng, prm, s, 200 if ctx.quick else 1000)
    dg = _degenerate_check(rng, prm, s, 20 if ctx.quick else 150)
    ok = (totals["certified"] == totals["feasible"] and totals["infeasible_certified"] == totals["infeasible"]
          and totals["feasibility_disagree"] == 0 and totals["infeasible_rational_ok"] == totals["infeasible_rational"]
          and osqp_bad == 0 and dy["mismatch"] == 0 and dg["mismatch"] == 0)
    details.update(totals=totals, osqp=osqp_stats, osqp_disagree=osqp_bad, dyadic=dy, degenerate=dg, failures=fails,
                   tol_rel=_TOL_REL, osqp_abs_tol=_OSQP_ABS)
    ev = (f"{totals['certified']}/{totals['feasible']} feasible answers KKT-certified; "
          f"{totals['infeasible_certified']}/{totals['infeasible']} infeasible ones agree with multi_feasible "
          f"(same candidate code: consistency, not independent); independently, "
          f"{totals['infeasible_rational_ok']}/{totals['infeasible_rational']} half-plane ones by rational "
          f"enumeration, {totals['infeasible_single_witness']} disk ones by one obstacle failing (18) exactly; "
          f"OSQP agrees on {osqp_stats['agree'] + osqp_stats['infeasible_agree']}/{osqp_stats['compared']} "
          f"({osqp_stats['feasibility_disagree']} feasibility disagreements, {osqp_stats['not_solved']} not solved), "
          f"max |diff| {osqp_stats['max_abs_diff']:.1e}; exact rational QP within 2^22 u S: dyadic "
          f"{dy['agree']}/{dy['compared']}, near-parallel/near-concurrent {dg['agree']}/{dg['compared']}")
    return Claim(id="multi-kkt", kind="universal",
                 statement="multi_filter returns the minimiser of the K-obstacle QP (with and "
                 "without the disk ||u|| <= U_max) within 2^22 u S of the exact one, or reports infeasibility "
                 "exactly where the set is empty",
                 verdict="confirmed" if ok else "refuted",
                 method=f"KKT certificates on {totals['states']} states, K in {ks}, {scenes_per_k} scenes per K, "
                        "tolerances from the data (2^22 u S), not from the solver; OSQP; exact rational QP on "
                        "dyadic states and on near-parallel/near-concurrent scenes",
                 states_checked=totals["states"], evidence=ev, subject="toolkit", details=details,
                 counterexample=fails[0] if fails else None)


def _dyadic_check(rng: np.random.Generator, prm: FilterParams, s: Solvers, n: int) -> dict[str, Any]:
    out: dict[str, Any] = {"compared": 0, "agree": 0, "mismatch": 0, "max_over_bound": 0.0}
    for k in (2, 3):
        centres = rng.integers(-12, 13, (k, 2)) / 8.0
        radii = rng.integers(3, 8, k) / 8.0
        obstacles = [Obstacle((float(c[0]), float(c[1])), float(r)) for c, r in zip(centres, radii, strict=True)]
        p = rng.integers(-20, 21, (n, 2)) / 8.0
        v = rng.integers(-12, 13, (n, 2)) / 8.0
        # ||u_nom|| <= U_max: no saturation, so u~ is exactly the dyadic u_nom.
        u = np.clip(rng.integers(-16, 17, (n, 2)) / 16.0, -1, 1) * (prm.u_max / math.sqrt(2.0))
        u = np.trunc(u * 16) / 16  # toward 0: stays inside the disk
        r = s.filter(p, v, u, obstacles, prm)
        gm = _guard(p, v, obstacles, prm)
        tols = _exact_tolerance(p, v, u, obstacles, prm, r)
        for i in range(n):
            ex = exact_halfplane_qp(p[i], v[i], u[i], obstacles, prm, gm[i])
            out["compared"] += 1
            if ex is None:
                good = not bool(r.feasible[i])
            elif not r.feasible[i]:
                good = False
            else:
                with mpmath.workprec(200):
                    dev = max(abs(mpmath.mpf(float(r.u[i, j])) - mpmath.mpf(ex[j].numerator) / ex[j].denominator)
                              for j in range(2))
                tol = float(tols[i])
                good = bool(dev <= tol)
                out["max_over_bound"] = max(out["max_over_bound"], float(dev / tol) if tol > 0 else 0.0)
            out["agree"] += int(good)
            out["mismatch"] += int(not good)
            if not good and "first_mismatch" not in out:
                out["first_mismatch"] = {"p": p[i].tolist(), "v": v[i].tolist(), "u_nom": u[i].tolist(),
                                         "obstacles": [[*o.center, o.radius] for o in obstacles],
                                         "multi": r.u[i].tolist(),
                                         "exact": None if ex is None else [float(ex[0]), float(ex[1])]}
    return out


def _exact_tolerance(p: FloatArray, v: FloatArray, u_nom: FloatArray, obstacles: Sequence[Obstacle],
                     prm: FilterParams, r: MultiFilterResult, *, norm_bound: bool = False) -> FloatArray:
    """Per-row tolerance on ``|u - u*|_inf`` against an exact reference: 2^22 u S from the data (never error_bound)."""
    A, _ = multi.multi_constraints(p, v, obstacles, prm)
    ut = saturate(u_nom, prm.u_max)
    g = A[..., 0] ** 2 + A[..., 1] ** 2 >= prm.eps
    uu = np.where(np.isfinite(r.u), r.u, 0.0)
    return _TOL_REL * _U * data_scale(A[..., 0], A[..., 1], _bscale(p, v, obstacles, prm.lam), g, ut, uu, prm.u_max,
                                      norm_bound)


def degenerate_scene(rng: np.random.Generator, family: int, n: int) -> tuple[list[Obstacle], FloatArray]:
    """Robot at rest at the origin, 2-4 constraint lines nearly concurrent (0) or nearly parallel (1), targets.

    With p = v = 0, eq. (12) gives the line A = -2c, b = r^2 - |c|^2: an obstacle
    is placed per wanted line (direction, offset). The lines pass within 1e-17..1e-6 of a common
    point (or are within 1e-12..1e-4 rad of parallel), where a vertex is ill-conditioned and
    rounding can put a candidate on the wrong side of a crossing (the bug of wedge_outside).
    Targets are scattered around the common point at scales 1e-12..1.
    """
    q = rng.uniform(-1, 1, 2)
    k = int(rng.integers(2, 5))
    base = rng.uniform(0, 2 * np.pi)
    obstacles: list[Obstacle] = []
    while len(obstacles) < k:
        if family == 0:
            th = rng.uniform(0, 2 * np.pi)
            off = rng.normal() * 10.0 ** rng.uniform(-17, -6)
        else:
            th = base + rng.normal() * 10.0 ** rng.uniform(-12, -4) + (np.pi if rng.uniform() < 0.3 else 0.0)
            off = rng.normal() * 10.0 ** rng.uniform(-16, -8)
        nv = np.array([np.cos(th), np.sin(th)])
        scale = rng.uniform(0.5, 4.0)
        c = -scale * nv / 2
        r2 = float(nv @ q + off) * scale + float(c @ c)
        if r2 > 0:
            obstacles.append(Obstacle((float(c[0]), float(c[1])), math.sqrt(r2)))
    t = q + rng.normal(size=(n, 2)) * 10.0 ** rng.uniform(-12, 0, (n, 1))
    return obstacles, t


def _degenerate_check(rng: np.random.Generator, prm: FilterParams, s: Solvers, n_scenes: int) -> dict[str, Any]:
    """Exact rational QP (this module's own enumeration) vs the solver on :func:`degenerate_scene` families."""
    out: dict[str, Any] = {"compared": 0, "agree": 0, "mismatch": 0, "max_over_tol": 0.0}
    per = 20
    z = np.zeros((per, 2))
    for sc in range(n_scenes):
        obstacles, t = degenerate_scene(rng, sc % 2, per)
        r = s.filter(z, z, t, obstacles, prm)
        tols = _exact_tolerance(z, z, t, obstacles, prm, r)
        gm = _guard(z, z, obstacles, prm)
        ts = saturate(t, prm.u_max)
        for i in range(per):
            ex = exact_halfplane_qp(z[i], z[i], ts[i], obstacles, prm, gm[i])
            out["compared"] += 1
            if ex is None or not r.feasible[i]:
                good = (ex is None) == (not bool(r.feasible[i]))
            else:
                dev = max(abs(Fraction(float(r.u[i, j])) - ex[j]) for j in range(2))
                good = bool(dev <= Fraction(float(tols[i])))
                out["max_over_tol"] = max(out["max_over_tol"], float(dev) / float(tols[i]))
            out["agree"] += int(good)
            out["mismatch"] += int(not good)
            if not good and "first_mismatch" not in out:
                out["first_mismatch"] = {"p": [0.0, 0.0], "v": [0.0, 0.0], "u_nom": t[i].tolist(),
                                         "obstacles": [[*o.center, o.radius] for o in obstacles],
                                         "multi": r.u[i].tolist(),
                                         "exact": None if ex is None else [float(ex[0]), float(ex[1])]}
    return out


def _k1_claim(ctx: CheckContext, s: Solvers) -> Claim:
    prm = ctx.params
    rng = ctx.rng("multi-k1-equals-reference")
    n = 500 if ctx.quick else 5000
    obs = [Obstacle.from_params(prm)]
    counts: dict[str, dict[str, int]] = {}
    bad_state: dict[str, Any] | None = None
    with ctx.progress.stage("multi-k1", total=0, unit="stratum") as bar:
        for name, batch in sample_all(n, rng, prm).items():
            keep = multi.in_range(batch.p, batch.v, obs, prm)
            p, v, u = batch.p[keep], batch.v[keep], batch.u_nom[keep]
            c = {"states": len(batch), "out_of_range": int((~keep).sum()), "equal": 0, "seq_equal": 0,
                 "infeasible": 0}
            if len(p):
                ref = safety_filter(p, v, u, prm)
                r = s.filter(p, v, u, obs, prm)
                seq = np.asarray(s.naive(p, v, u, obs, prm))
                eq = (r.u == ref).all(axis=1) & r.feasible
                c["equal"] = int(eq.sum())
                c["seq_equal"] = int((seq == ref).all(axis=1).sum())
                c["infeasible"] = int((~r.feasible).sum())
                if bad_state is None and not eq.all():
                    i = int(np.flatnonzero(~eq)[0])
                    bad_state = {"stratum": name, "p": p[i].tolist(), "v": v[i].tolist(), "u_nom": u[i].tolist(),
                                 "multi": r.u[i].tolist(), "reference": ref[i].tolist()}
            counts[name] = c
            bar.advance()
    checked = sum(c["states"] - c["out_of_range"] for c in counts.values())
    equal = sum(c["equal"] for c in counts.values())
    seq_equal = sum(c["seq_equal"] for c in counts.values())
    skipped = sum(c["out_of_range"] for c in counts.values())
    ok = equal == checked and seq_equal == checked and checked > 0
    return Claim(id="multi-k1-equals-reference", kind="universal",
                 statement="With one obstacle and no disk, multi_filter and sequential_filter equal safety_filter "
                           "(eqs. (13), (16)) value for value",
                 verdict="confirmed" if ok else "refuted",
                 method=f"float equality on every stratum of sample_all ({n} per stratum)",
                 states_checked=checked,
                 evidence=(f"multi_filter equal on {equal}/{checked}, sequential_filter on {seq_equal}/{checked}; "
                           f"{skipped} states outside the accepted domain of cbfverify.multi (in_range) skipped"),
                 subject="toolkit", details={"strata": counts}, counterexample=bad_state)


def _joint_claim(ctx: CheckContext, s: Solvers) -> Claim:
    prm = ctx.params
    rng = ctx.rng("multi-joint-equals-17")
    n = 100 if ctx.quick else 1000
    obs = [Obstacle.from_params(prm)]
    batches = list(sample_all(n, rng, prm).values())
    # Plus states near the params' obstacle, where (17)'s chord case and (18)'s boundary live.
    (o1,), p2, v2, u2 = random_scene(rng, 1, 10 * n, prm)
    p2 = np.asarray(prm.obstacle_center) + (p2 - np.asarray(o1.center)) * (prm.obstacle_radius / o1.radius)
    p = np.concatenate([b.p for b in batches] + [p2])
    v = np.concatenate([b.v for b in batches] + [v2])
    u = np.concatenate([b.u_nom for b in batches] + [u2])
    keep = multi.in_range(p, v, obs, prm)
    p, v, u = p[keep], v[keep], u[keep]
    A, _ = multi.multi_constraints(p, v, obs, prm)
    guarded = (A[:, 0, 0] ** 2 + A[:, 0, 1] ** 2) >= prm.eps
    p, v, u = p[guarded], v[guarded], u[guarded]
    r = s.filter(p, v, u, obs, prm, norm_bound=True)
    jtol = _exact_tolerance(p, v, u, obs, prm, r, norm_bound=True)
    f18 = np.asarray(is_feasible(p, v, prm))
    ox, oy = prm.obstacle_center
    stats = {"states": len(p), "feasible": 0, "agree": 0, "feasibility_disagree": int((r.feasible != f18).sum()),
             "max_over_bound": 0.0, "skipped_out_of_range": int((~keep).sum()),
             "skipped_safeguard": int((~guarded).sum())}
    bad: dict[str, Any] | None = None
    with ctx.progress.stage("multi-joint-17", total=len(p), unit="state") as bar, mpmath.workprec(256):
        mp = mpmath.mpf
        lam, um, rr = mp(prm.lam), mp(prm.u_max), mp(prm.obstacle_radius)
        for i in range(len(p)):
            sol = bench.joint_projection(mp(float(p[i, 0])) - mp(ox), mp(float(p[i, 1])) - mp(oy), mp(float(v[i, 0])),
                                         mp(float(v[i, 1])), mp(float(u[i, 0])), mp(float(u[i, 1])), lam=lam,
                                         u_max=um, r=rr, sqrt=mpmath.sqrt)
            if sol is not None and r.feasible[i]:
                stats["feasible"] += 1
                dev = max(abs(mp(float(r.u[i, j])) - sol[j]) for j in range(2))
                # The 256-bit value is rounded by comparison at 2^-53 of its size; rho is the
                # filter's own first-order bound.
                tol = float(jtol[i])
                ratio = float(dev / tol)
                stats["max_over_bound"] = max(stats["max_over_bound"], ratio)
                if ratio <= 1:
                    stats["agree"] += 1
                elif bad is None:
                    bad = {"p": p[i].tolist(), "v": v[i].tolist(), "u_nom": u[i].tolist(), "multi": r.u[i].tolist(),
                           "exact_17": [float(sol[0]), float(sol[1])]}
            elif (sol is None) != (not r.feasible[i]) and bad is None:
                bad = {"p": p[i].tolist(), "v": v[i].tolist(), "u_nom": u[i].tolist(), "multi": r.u[i].tolist(),
                       "exact_17": None if sol is None else [float(sol[0]), float(sol[1])]}
            bar.advance()
    exact_feasible_count = int(f18.sum())
    ok = (stats["agree"] == stats["feasible"] == exact_feasible_count and stats["feasibility_disagree"] == 0
          and bad is None)
    return Claim(id="multi-joint-equals-17", kind="universal",
                 statement="With one obstacle and the disk, multi_filter solves the joint problem (17), and is "
                           "infeasible exactly where test (18) fails",
                 verdict="confirmed" if ok else "refuted",
                 method="256-bit cbfverify.bench.joint_projection and exact test (18) (cbfverify.is_feasible)",
                 states_checked=len(p),
                 evidence=(f"{stats['agree']}/{stats['feasible']} solutions within 2^22 u S of the 256-bit (17) (worst "
                           f"{stats['max_over_bound']:.2e} of it); feasibility differs from (18) on "
                           f"{stats['feasibility_disagree']}/{len(p)}; safeguard-fired states "
                           f"({stats['skipped_safeguard']}) excluded: (17) has no safeguard"),
                 subject="toolkit", details=stats, counterexample=bad)


def _violation_exact(ce: dict[str, Any]) -> bool:
    """Re-derive the counterexample: recompute the naive output and test the violated constraint exactly."""
    prm = FilterParams.from_dict(ce["params"])
    obstacles = [Obstacle((o[0], o[1]), o[2]) for o in ce["obstacles"]]
    u = np.asarray(multi.sequential_filter(np.array(ce["p"]), np.array(ce["v"]), np.array(ce["u_nom"]),
                                           obstacles, prm))
    if u.tolist() != ce["u_naive"]:
        return False
    # The witness is outside every obstacle, exactly (h_k > 0): a state inside one has collided.
    px, py = (Fraction(float(x)) for x in ce["p"])
    for o in obstacles:
        cx, cy = (Fraction(float(x)) for x in o.center)
        if (px - cx) ** 2 + (py - cy) ** 2 <= Fraction(float(o.radius)) ** 2:
            return False
    j = ce["violated_obstacle"]
    rows = _exact_rows(ce["p"], ce["v"], [obstacles[j]], prm, [True])
    ax, ay, b = rows[0]
    return bool(ax * Fraction(float(u[0])) + ay * Fraction(float(u[1])) < b)


def _remark_claim(ctx: CheckContext, s: Solvers, kkt_ok: bool) -> Claim:
    prm = ctx.params
    rng = ctx.rng("remark-II-multi")
    n_scenes = 10
    per = max(100, min(100_000, ctx.states // 20) // n_scenes)
    totals = {"states": 0, "inside_skipped": 0, "feasible": 0, "naive_violates": 0, "naive_feasible_suboptimal": 0,
              "naive_optimal": 0}
    worst: tuple[float, dict[str, Any]] | None = None
    with ctx.progress.stage("remark-II-multi", total=n_scenes * per, unit="state") as bar:
        for _ in range(n_scenes):
            obstacles, p, v, u = random_scene(rng, 2, per, prm)
            r = s.filter(p, v, u, obstacles, prm)
            naive = np.asarray(s.naive(p, v, u, obstacles, prm))
            A, b = multi.multi_constraints(p, v, obstacles, prm)
            g = _guard(p, v, obstacles, prm)
            d = p[:, None, :] - np.array([o.center for o in obstacles])[None]
            radii = np.array([o.radius for o in obstacles])
            bscale = (2 * (v[:, None, 0] ** 2 + v[:, None, 1] ** 2)
                      + 4 * prm.lam * (np.abs(d[..., 0] * v[:, None, 0]) + np.abs(d[..., 1] * v[:, None, 1]))
                      + prm.lam ** 2 * (d[..., 0] ** 2 + d[..., 1] ** 2 + radii[None] ** 2))
            res = b - np.einsum("nkj,nj->nk", A, naive)
            # A violation is counted only beyond the evaluation error of the residual at the
            # float point (b's rounding and three roundings of the dot product), so it is certain.
            err = _GAMMA_B * bscale + 8 * _U * np.abs(A * naive[:, None, :]).sum(axis=2)
            viol = g & (res > err)
            ut = saturate(u, prm.u_max)
            # Only states outside every obstacle (h_k > 0 with a relative margin far above rounding):
            # random_scene also draws positions inside one, where the robot has already collided, and
            # the worst violation was such a state (a review).
            outside = ((d ** 2).sum(axis=2) > radii[None] ** 2 * (1 + 1e-9)).all(axis=1)
            totals["inside_skipped"] += int((~outside).sum())
            feas = r.feasible & outside
            dist_opt = np.hypot(*(r.u - ut).T)
            dist_naive = np.hypot(*(naive - ut).T)
            # Suboptimal only beyond the data-derived accuracy of the exact solution (2^22 u S).
            tol = _exact_tolerance(p, v, u, obstacles, prm, r) + 8 * _U * (np.abs(ut).sum(axis=1)
                                                                           + np.abs(naive).sum(axis=1))
            vrow = viol.any(axis=1) & feas
            sub = feas & ~vrow & (dist_naive > dist_opt + tol)
            totals["states"] += len(p)
            totals["feasible"] += int(feas.sum())
            totals["naive_violates"] += int(vrow.sum())
            totals["naive_feasible_suboptimal"] += int(sub.sum())
            totals["naive_optimal"] += int((feas & ~vrow & ~sub).sum())
            if vrow.any():
                score = np.where(viol, res / np.maximum(np.abs(b), 1e-300), -np.inf).max(axis=1)
                i = int(np.argmax(np.where(vrow, score, -np.inf)))
                if worst is None or score[i] > worst[0]:
                    j = int(np.argmax(np.where(viol[i], res[i], -np.inf)))
                    worst = (float(score[i]), {
                        "p": p[i].tolist(), "v": v[i].tolist(), "u_nom": u[i].tolist(),
                        "obstacles": [[*o.center, o.radius] for o in obstacles], "params": prm.to_dict(),
                        "u_naive": naive[i].tolist(), "u_exact": r.u[i].tolist(), "violated_obstacle": j,
                        "residual_b_minus_Au": float(res[i, j])})
            bar.advance(len(p))
    f = max(totals["feasible"], 1)
    rates = {"violation_rate": totals["naive_violates"] / f, "suboptimal_rate": totals["naive_feasible_suboptimal"] / f}
    ce = worst[1] if worst else None
    # An existence claim of the paper's (chaining the closed form is not enough): a re-checked
    # witness reproduces it (docs/verdicts.md; it read "confirmed", the toolkit's word, with a
    # universal claim's statistics: a review).
    stat = stats.existence(totals["naive_violates"], totals["states"], rechecked=kkt_ok and ce is not None
                           and _violation_exact(ce), positive="reproduced",
                           what="witness", distribution=f"{n_scenes} random two-obstacle scenes (a witness: a "
                           "state outside both obstacles where the naive output violates a guarded constraint)")
    verdict: Verdict
    if stat.verdict == "reproduced":
        verdict = "reproduced"
        ev = (f"the naive composition violates an obstacle's ECBF constraint on {totals['naive_violates']}/"
              f"{totals['feasible']} feasible two-obstacle states outside both obstacles "
              f"({100 * rates['violation_rate']:.2f} %; {totals['inside_skipped']} drawn inside one skipped) and is "
              f"feasible but not optimal on {totals['naive_feasible_suboptimal']} "
              f"({100 * rates['suboptimal_rate']:.2f} %); this shows that the naive composition fails (not that no "
              f"other composition could work); the active-set solution passed the multi-kkt certificates "
              f"(on the multi-kkt states, not on these)")
    else:
        verdict = "inconclusive"
        ev = ("the naive composition never violated a constraint here" if totals["naive_violates"] == 0
              else "the active-set solution did not certify (multi-kkt), or the witness did not re-check exactly, "
              "so the comparison is not conclusive")
    return Claim(id="remark-II-multi", statement=STATEMENT, verdict=verdict,
                 method=f"sequential_filter vs multi_filter on {totals['states']} states of {n_scenes} random "
                        "two-obstacle scenes; violation beyond the residual's rounding bound",
                 states_checked=totals["states"], evidence=ev, counterexample=ce, statistics=stat.statement,
                 worst_margin=None if ce is None else -ce["residual_b_minus_Au"], subject="paper", kind="existence",
                 details={**totals, **rates},
                 recheck=(lambda c: c.counterexample is not None and _violation_exact(c.counterexample)))


#: Two obstacles 0.3 m apart (the squeeze) and a third behind them: the scene of the ``multi-squeeze``
#: map and of the closed-loop check of ``thm-multi`` (proofs/multi.py).
SQUEEZE: tuple[Obstacle, ...] = (Obstacle((0.0, 0.75), 0.6), Obstacle((0.0, -0.75), 0.6), Obstacle((1.6, 0.9), 0.5))
#: Speeds [m/s] of the map, heading +x (toward the squeeze), and its extent (xmin, xmax, ymin, ymax) [m].
SQUEEZE_SPEEDS: tuple[float, ...] = (1.0, 2.0, 3.0, 4.0, 5.0, 6.0)
SQUEEZE_EXTENT: tuple[float, float, float, float] = (-8.0, 2.0, -3.0, 3.0)


def _squeeze_witness_ok(w: dict[str, Any], params: FilterParams, obstacles: Sequence[Obstacle]) -> bool:
    """Independent recheck of a squeeze state.

    Each obstacle alone passes (18) by the reference's exact test (:func:`cbfverify.is_feasible`),
    and the joint problem (17) is empty by the exact decision of ``cbfverify.multi._feasible_exact``
    (rational vertices, 256-bit line-circle points).
    """
    p, v = np.asarray(w["p"]), np.asarray(w["v"])
    alone = all(bool(is_feasible(p, v, FilterParams(lam=params.lam, u_max=params.u_max, eps=params.eps,
                                                    obstacle_center=o.center, obstacle_radius=o.radius)))
                for o in obstacles)
    c = np.array([o.center for o in obstacles])
    r = np.array([o.radius for o in obstacles])
    g = 4.0 * ((p - c) ** 2).sum(axis=1) >= params.eps
    joint = multi._feasible_exact((float(p[0]), float(p[1])), (float(v[0]), float(v[1])), c, r, g, params, True)
    return alone and not joint


def squeeze_claim(ctx: CheckContext, obstacles: Sequence[Obstacle] = SQUEEZE) -> Claim:
    """``multi-squeeze``: a measured map of where the joint problem (17) becomes infeasible near two close obstacles.

    For each speed of :data:`SQUEEZE_SPEEDS` (heading toward the gap), the position map of
    :func:`cbfverify.field_maps.compute_field_map` counts the nodes where (17) is empty and the
    *squeeze* nodes, where it is empty although each obstacle alone passes Proposition II.4's test
    (18). Confirmed where a squeeze node exists and its witness passes the independent recheck.
    """
    from cbfverify.field_maps import FieldMapSpec, compute_field_map
    from cbfverify.scene import Scene

    prm = FilterParams(lam=ctx.params.lam, u_max=ctx.params.u_max, eps=ctx.params.eps)
    # 120 nodes a side under --quick: the squeeze band at 4 m/s is ~0.05 m wide, a few nodes.
    res = 120 if ctx.quick else 240
    scene = Scene(tuple(obstacles))
    per_speed: list[dict[str, Any]] = []
    witness: dict[str, Any] | None = None
    states = 0
    for s in SQUEEZE_SPEEDS:
        fmap = compute_field_map(scene, FieldMapSpec(extent=SQUEEZE_EXTENT, resolution=res, velocity=(s, 0.0),
                                                     params=prm))
        cnt = fmap.counts()
        states += cnt["outside"]
        joint = fmap.layers["joint_infeasible"]
        cols = np.flatnonzero(joint.any(axis=0))
        per_speed.append({"speed": s, **cnt, "joint_infeasible_fraction": cnt["joint_infeasible"] / cnt["outside"],
                          "nearest_infeasible_x": float(fmap.x[cols].max()) if cols.size else None})
        ex = fmap.example("squeeze")
        if ex is not None and witness is None:
            witness = {**ex, "speed": s}
    ok = witness is not None and _squeeze_witness_ok(witness, prm, obstacles)
    n_found = sum(d["squeeze"] for d in per_speed)
    stat = stats.existence(n_found, states, rechecked=ok, positive="confirmed", what="squeeze node",
                           distribution=f"{res}x{res} position grids at {len(SQUEEZE_SPEEDS)} speeds")
    table = "; ".join(f"{d['speed']:g} m/s: {100 * d['joint_infeasible_fraction']:.1f}% infeasible, "
                      f"{d['squeeze']} squeeze" for d in per_speed)
    if ok and witness is not None:
        ev = (f"position maps {res}x{res} heading into a 0.3 m gap: {table}. Witness p={witness['p']}, "
              f"v={witness['v']}: each obstacle alone passes (18) (is_feasible, exact), jointly (17) is empty "
              "(exact rational / 256-bit)")
    elif witness is not None:
        ev = f"a squeeze node was found ({witness}) but the independent exact recheck disagrees: {table}"
    else:
        ev = f"no squeeze node on these maps: {table}"
    verdict: Verdict = "confirmed" if stat.verdict == "confirmed" else "inconclusive"
    return Claim(id="multi-squeeze",
                 statement="with several obstacles the joint problem (17) can be empty where every obstacle's own "
                 "test (18) passes: obstacles together leave no admissible command, e.g. two close together "
                 "squeeze the robot (beyond Section II-G's 'would require either a QP solver or an active-set "
                 "argument': no command may exist at all)",
                 verdict=verdict, method="cbfverify.field_maps position maps (multi_feasible, exact) at 6 speeds; "
                 "witness rechecked by is_feasible and the exact joint decision", states_checked=states,
                 evidence=ev, subject="toolkit", kind="existence", statistics=stat.statement,
                 recheck=lambda c: c.details["witness"] is not None and _squeeze_witness_ok(c.details["witness"], prm,
                                                                                            obstacles),
                 details={"per_speed": per_speed, "witness": witness,
                                                         "scene": scene.to_dict(), "extent": SQUEEZE_EXTENT})


def multi_claims(ctx: CheckContext, solvers: Solvers | None = None) -> list[Claim]:
    """The five rows (pure function of ``ctx`` and the solvers under test)."""
    s = Solvers() if solvers is None else solvers
    kkt = _kkt_claim(ctx, s)
    return [kkt, _k1_claim(ctx, s), _joint_claim(ctx, s), _remark_claim(ctx, s, kkt.passed), squeeze_claim(ctx)]


@register_check("multi", order=650)
def multi_check(ctx: CheckContext) -> list[Claim]:
    """Several obstacles and the joint problem by the exact active-set argument (cbfverify.multi)."""
    return multi_claims(ctx)
