r"""Several obstacles: forward invariance of the intersection of the second-order safe sets.

Run ``.venv/bin/python -m cbfverify.proofs.multi`` to print the claim row.

**Theorem (``thm-multi``).** Let obstacles :math:`k = 1..K` have barriers
:math:`h_k = \|p - c_k\|^2 - r_k^2` (eq. (5) for each), :math:`z_k = \dot h_k + \lambda h_k`, and
:math:`S_{2,k} = \{h_k \ge 0,\ z_k \ge 0\}`. Along a solution of (1) on :math:`[0, T)` whose input
satisfies every ECBF constraint, :math:`A_k(x(t)) u(t) \ge b_k(x(t))` for all k (possible exactly
while the *joint problem* is feasible: the half-planes (11)-(12) of all obstacles, with the
norm bound :math:`\|u\| \le U_{\max}` for (17), have a common point), and with
:math:`x(0) \in \bigcap_k S_{2,k}`, we have :math:`h_k(x(t)) \ge 0` for every k and
:math:`t \in [0, T)`: :math:`\bigcap_k S_{2,k}` is forward invariant while the joint problem stays
feasible. (:func:`cbfverify.multi.multi_filter` returns such an input wherever it exists: its
output meets every constraint, the ``multi-kkt`` row.)

**Proof.** For each k separately, the Lie derivative of :math:`z_k` along (1) is
:math:`\dot z_k + \lambda z_k = \ddot h_k + 2\lambda \dot h_k + \lambda^2 h_k = A_k u - b_k`
(sympy identity, with the toolkit's own :func:`cbfverify.formulas.ecbf_coefficients` for
:math:`A_k, b_k`; the identity of obstacle k involves no other obstacle's data). With
:math:`A_k u - b_k \ge 0` the comparison lemma (:func:`cbfverify.proofs.invariance.prove_comparison_lemma`:
:math:`(e^{\lambda t} y)' = e^{\lambda t}(y' + \lambda y)`) gives :math:`z_k(t) \ge e^{-\lambda t} z_k(0)
\ge 0`, and applied to :math:`h_k` (with :math:`\dot h_k + \lambda h_k = z_k \ge 0`),
:math:`h_k(t) \ge e^{-\lambda t} h_k(0) \ge 0`. The K arguments are independent; what couples
the obstacles is only the existence, at every instant, of one input meeting all K constraints,
which is the feasibility hypothesis. (Then also :math:`\|p - c_k\| \ge r_k > 0`, so
:math:`\|A_k\|^2 = 4\|p - c_k\|^2 \ge 4 r_k^2`: the safeguard (16) does not fire where
:math:`4 r_k^2 \ge \epsilon`.)

**Closed-loop check.** Trajectories of the continuous-time closed loop under the joint filter
(:func:`cbfverify.multi.multi_filter`, ``norm_bound=True``: the joint problem (17) for K
obstacles) from states in :math:`\bigcap_k S_{2,k}` heading into the gap between two close
obstacles (where the joint problem becomes infeasible), integrated by DOP853. On the part of each
trajectory before the joint problem first becomes infeasible (decided exactly by
:func:`cbfverify.multi.multi_feasible` on a 4001-point grid of the dense output), every
:math:`h_k` must stay :math:`\ge -10^{-7}` (integration error, as in ``thm-IV.1-corrected``).
Where the problem does become infeasible the fallback of the ``exact-norm`` Monte Carlo row
applies, and the theorem says nothing; the row reports how often that happened.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Sequence
from typing import Any

import numpy as np
import sympy as sp
from cbfverify.proofs._common import SYM, is_identity, print_rows
from cbfverify.proofs.invariance import prove_comparison_lemma
from scipy.integrate import solve_ivp

from cbfverify import formulas
from cbfverify.checks.multi import SQUEEZE
from cbfverify.claims import Claim, Verdict
from cbfverify.errors import SolverError
from cbfverify.filters import saturate
from cbfverify.multi import Obstacle, multi_feasible, multi_filter
from cbfverify.params import FilterParams
from cbfverify.verify import CheckContext, register_check

__all__ = [
    "SQUEEZE",
    "closed_loop_multi",
    "joint_filter",
    "multi_claims",
    "prove_multi_identity",
    "prove_thm_multi",
    "squeeze_states",
]

#: h_k may go this far below 0 on the feasible part before it counts (integration error at
#: rtol = atol = 1e-10 over 6 s is ~1e-9; the same margin as thm-IV.1-corrected's).
H_TOL = 1e-7
#: Integration tolerances (rtol = atol) and grid of the dense output.
TOL, GRID = 1e-10, 4001

Ecbf = Callable[..., tuple[Any, Any, Any]]
JointFilter = Callable[[np.ndarray, np.ndarray, np.ndarray], np.ndarray]


def prove_multi_identity(k: int = 3, *, ecbf: Ecbf = formulas.ecbf_coefficients) -> dict[str, Any]:
    r"""For each of ``k`` symbolic obstacles: :math:`\dot z_k + \lambda z_k \equiv A_k u - b_k`, and no coupling.

    ``ecbf`` (the function under test) gives :math:`A_k, b_k` from the offset
    :math:`p - c_k`, the velocity, :math:`\lambda` and :math:`r_k`; the left side is derived by Lie
    differentiation of :math:`h_k` along (1). ``coupled`` lists obstacles whose right side (the
    output of ``ecbf``) mentions another obstacle's centre or radius (it must be empty), even in a
    term that cancels exactly: evaluated in floats it does not, and obstacle k's constraint would
    then depend on another obstacle's data.
    """
    s = SYM
    f = sp.Matrix([s.vx, s.vy, s.ux, s.uy])  # (1)
    x = s.x
    syms = [sp.symbols(f"c_{j}x c_{j}y r_{j}", real=True) for j in range(k)]
    ok, coupled = [], []
    for j, (cx, cy, r) in enumerate(syms):
        dx, dy = s.px - cx, s.py - cy
        h = sp.expand(dx**2 + dy**2 - r**2)
        hdot = sp.expand((sp.Matrix([h]).jacobian(x) * f)[0])
        z = hdot + s.lam * h
        zdot = sp.expand((sp.Matrix([z]).jacobian(x) * f)[0])
        ax, ay, b = ecbf(dx, dy, s.vx, s.vy, s.lam, r)
        lhs = zdot + s.lam * z
        rhs = ax * s.ux + ay * s.uy - b
        ok.append(bool(is_identity(lhs, rhs)))
        others = {q for i, t in enumerate(syms) if i != j for q in t}
        # The right side (the function under test) is what can read another obstacle's data: the
        # left side is derived from h_j alone, so testing it (as before) could never find coupling.
        if sp.sympify(rhs).free_symbols & others:
            coupled.append(j)
    return {"per_obstacle": ok, "coupled": coupled, "k": k}


def joint_filter(obstacles: Sequence[Obstacle], params: FilterParams) -> JointFilter:
    r"""The continuous-time controller: the joint problem (17) over every obstacle, its fallback where it is empty.

    Returns ``f(p, v, u_nom) -> u`` on one state (the ``exact-norm`` row of
    :mod:`cbfverify.montecarlo.multi`: where (17) is empty, the half-plane solution saturated, else
    :math:`\tilde u`).
    """

    def f(p: np.ndarray, v: np.ndarray, un: np.ndarray) -> np.ndarray:
        r = multi_filter(p, v, un, obstacles, params, norm_bound=True)
        if bool(r.feasible):
            return np.asarray(r.u)
        half = multi_filter(p, v, un, obstacles, params)
        return saturate(np.asarray(half.u) if bool(half.feasible) else np.asarray(un), params.u_max)

    return f


def squeeze_states(n: int, rng: np.random.Generator, obstacles: Sequence[Obstacle], params: FilterParams
                   ) -> list[dict[str, Any]]:
    """``n`` states in every :math:`S_{2,k}`, half on an obstacle's boundary, left of the squeeze, goals behind it."""
    out: list[dict[str, Any]] = []
    c = np.array([o.center for o in obstacles])
    r = np.array([o.radius for o in obstacles])
    while len(out) < n:
        if len(out) % 2 == 0:
            # Half the states start on an obstacle's boundary h_k = 0 (where the bound is tightest),
            # on its side facing the start, with z_k = 2 d.v >= 0 (tangential or leaving).
            j = int(rng.integers(0, len(obstacles)))
            ang = rng.uniform(0.5 * np.pi, 1.5 * np.pi)
            e = np.array([np.cos(ang), np.sin(ang)])
            p = c[j] + r[j] * e
            v = rng.uniform(-2.0, 2.0, 2)
            v = v - min(0.0, float(v @ e)) * e  # remove an inward radial component
        else:
            p = np.array([rng.uniform(-3.0, -0.8), rng.uniform(-1.2, 1.2)])
            v = np.array([rng.uniform(0.5, 3.0), rng.uniform(-0.6, 0.6)])
        d = p - c
        h = (d * d).sum(axis=1) - r * r
        z = 2 * (d @ v) + params.lam * h
        # h_k >= 0 up to the rounding of a boundary point (|h| <= 1e-15): the start is in every S2_k.
        if (h >= -1e-15).all() and (z >= 0).all():
            # Goals behind the obstacles as often as behind the gap: the nominal drives into them.
            out.append({"p": p.tolist(), "v": v.tolist(), "goal": [3.0, float(rng.uniform(-1.0, 1.0))]})
    return out


def closed_loop_multi(p: Sequence[float], v: Sequence[float], goal: Sequence[float], obstacles: Sequence[Obstacle],
                      params: FilterParams, horizon: float = 6.0, *, filt: JointFilter | None = None,
                      kp: float = 1.0, kd: float = 0.5) -> dict[str, Any]:
    """Integrate (1) under ``filt`` (default :func:`joint_filter`) applied continuously to the PD nominal (6).

    Returns the minimum of every :math:`h_k` on the grid points before the joint problem (17)
    first becomes infeasible, that time (``None`` if never), and the minimum after it.
    """
    f = joint_filter(obstacles, params) if filt is None else filt
    gx, gy = float(goal[0]), float(goal[1])
    c = np.array([o.center for o in obstacles])
    r = np.array([o.radius for o in obstacles])

    def rhs(_t: float, x: np.ndarray) -> list[float]:
        un = np.array(formulas.nominal_pd_components(x[0], x[1], x[2], x[3], gx, gy, kp, kd))
        u = f(x[0:2], x[2:4], un)
        return [float(x[2]), float(x[3]), float(u[0]), float(u[1])]

    x0 = [float(p[0]), float(p[1]), float(v[0]), float(v[1])]
    try:
        sol = solve_ivp(rhs, (0.0, horizon), x0, method="DOP853", rtol=TOL, atol=TOL, dense_output=True,
                        max_step=0.05)
    except (ValueError, RuntimeError) as err:
        raise SolverError(f"solve_ivp failed from p={p!r}, v={v!r}: {err}") from err
    if sol.status != 0:
        raise SolverError(f"solve_ivp did not reach the horizon from p={p!r}, v={v!r}: {sol.message}")
    tt = np.linspace(0.0, horizon, GRID)
    X = sol.sol(tt).T
    d = X[:, None, 0:2] - c[None]
    h = (d * d).sum(axis=2) - r * r
    feas = multi_feasible(X[:, 0:2], X[:, 2:4], obstacles, params, norm_bound=True)
    bad = np.flatnonzero(~feas)
    t_inf = float(tt[bad[0]]) if bad.size else None
    pre = h[: bad[0]] if bad.size else h
    post = h[bad[0]:] if bad.size else h[:0]
    return {"min_h_feasible": float(pre.min()) if pre.size else math.inf,
            "min_h_per_obstacle": pre.min(axis=0).tolist() if pre.size else [],
            "t_infeasible": t_inf, "min_h_after": float(post.min()) if post.size else None, "nfev": int(sol.nfev)}


def prove_thm_multi(n: int, rng: np.random.Generator, params: FilterParams, *, ecbf: Ecbf = formulas.ecbf_coefficients,
                    filt: JointFilter | None = None, obstacles: Sequence[Obstacle] = SQUEEZE,
                    states: Sequence[dict[str, Any]] = ()) -> Claim:
    """The ``thm-multi`` row: symbolic proof (identity + comparison lemma) and closed-loop trajectories.

    The trajectories start from ``n`` states of :func:`squeeze_states` and from ``states`` (each
    ``{"p", "v", "goal"}``, which must lie in every :math:`S_{2,k}`).
    """
    ident = prove_multi_identity(ecbf=ecbf)
    lemma = prove_comparison_lemma()
    symbolic = all(ident["per_obstacle"]) and not ident["coupled"] and bool(lemma["step2"] and lemma["sharp"])
    worst, worst_state, n_inf, n_after_viol, nfev = math.inf, None, 0, 0, 0
    for st in [*squeeze_states(n, rng, obstacles, params), *states]:
        res = closed_loop_multi(st["p"], st["v"], st["goal"], obstacles, params, filt=filt)
        nfev += res["nfev"]
        if res["t_infeasible"] is not None:
            n_inf += 1
            if res["min_h_after"] is not None and res["min_h_after"] < 0:
                n_after_viol += 1
        if res["min_h_feasible"] < worst:
            worst, worst_state = res["min_h_feasible"], {**st, **res}
    numeric = worst >= -H_TOL
    ok = symbolic and numeric
    statement = ("for K circular obstacles, if x(0) lies in every second-order safe set S2_k = {h_k >= 0, hdot_k + "
                 "lam h_k >= 0} and the input meets every ECBF constraint A_k u >= b_k (possible exactly while the "
                 "joint problem, the K half-planes (11)-(12) [with ||u|| <= U_max, (17)], is feasible), then "
                 "h_k(x(t)) >= 0 for every k: the intersection of the S2_k is forward invariant in continuous time "
                 "while the joint problem stays feasible")
    proof = ("per obstacle: zdot_k + lam z_k == A_k u - b_k (sympy, formulas.ecbf_coefficients, no coupling between "
             "obstacles), comparison lemma twice: z_k(t) >= e^{-lam t} z_k(0) >= 0, h_k(t) >= e^{-lam t} h_k(0) >= 0")
    if ok:
        ev = (f"{proof}. Closed loop: {n} trajectories from the intersection into a 0.3 m squeeze under the joint "
              f"filter (17), DOP853 {TOL:g}: min h_k = {worst:.3g} >= -{H_TOL:g} while (17) is feasible; (17) became "
              f"infeasible on {n_inf} of them ({n_after_viol} then entered an obstacle under the fallback)")
    elif symbolic:
        ev = (f"symbolic proof holds, but a closed-loop trajectory reaches min h_k = {worst:.3g} < -{H_TOL:g} while "
              "the joint problem is feasible: the filter integrated does not meet every constraint")
    else:
        ev = f"symbolic steps fail: identity per obstacle {ident['per_obstacle']}, coupled {ident['coupled']}"
    verdict: Verdict = "proved" if ok else ("inconclusive" if symbolic else "refuted")
    # The toolkit's theorem (the paper leaves several obstacles to future work): subject toolkit.
    return Claim(id="thm-multi", statement=statement, verdict=verdict, kind="proof", subject="toolkit",
                 method="sympy: Lie derivative of z_k per obstacle, comparison lemma (cbfverify.proofs.invariance); "
                 "DOP853 closed loop under multi_filter(norm_bound=True), feasibility by multi_feasible",
                 states_checked=n + len(states), evidence=ev, worst_margin=worst,
                 details={"identity": ident, "lemma": {k: lemma[k] for k in ("step2", "sharp")},
                          "worst_trajectory": worst_state, "infeasible_trajectories": n_inf,
                          "entered_after_infeasible": n_after_viol, "nfev": nfev,
                          "scene": [{"center": list(o.center), "radius": o.radius} for o in obstacles]},
                 counterexample=None if ok else worst_state)


def multi_claims(ctx: CheckContext) -> list[Claim]:
    """Every claim row of this module."""
    return [prove_thm_multi(3 if ctx.quick else 12, ctx.rng("thm-multi"), ctx.params)]


@register_check("proofs-multi", order=160)
def check_multi(ctx: CheckContext) -> list[Claim]:
    """The several-obstacle invariance theorem (thm-multi)."""
    return multi_claims(ctx)


if __name__ == "__main__":
    print_rows(multi_claims(CheckContext(quick=True)))
