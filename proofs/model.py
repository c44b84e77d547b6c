"""Model and barrier derivatives: eqs. (5), (8), (9), by sympy and by casadi's automatic differentiation.

Run ``.venv/bin/python -m cbfverify.proofs.model`` to print the claim rows.

* ``eq-5``: ``S = {h >= 0}`` is exactly the set of states outside the unsafe disk (3), and
  ``h`` is continuously differentiable (a polynomial).
* ``eq-6``: the implementation's PD law is (6), and ``(p_g, 0)`` is asymptotically stable
  for ``k_p, k_d > 0`` without constraints (characteristic polynomial, Routh-Hurwitz).
* ``eq-8``, ``eq-9``: ``hdot`` and ``hddot`` derived by Lie differentiation of (5) along (1)
  (:func:`cbfverify.proofs._common.derive_model`) equal the paper's (8) and (9); ``hdot`` is free of
  ``u`` and ``u`` enters ``hddot`` with coefficient ``2 (p - p_o)^T``: relative degree two
  wherever ``p != p_o``.
* ``casadi-ad`` (toolkit): casadi's AD (``jtimes`` and ``jacobian``) reproduces the sympy
  derivatives at random states within a stated rounding tolerance.
* ``impl-model`` (toolkit): :func:`cbfverify.barrier` and :func:`cbfverify.barrier_rate`
  evaluate the derived ``h`` and ``hdot`` within their rounding bounds.
"""

from __future__ import annotations

from collections.abc import Callable
from fractions import Fraction
from typing import Any

import casadi as ca
import numpy as np
import sympy as sp
from cbfverify.proofs._common import PAPER, SYM, derive_model, dyadic, is_identity, print_rows

from cbfverify import formulas
from cbfverify.claims import Claim
from cbfverify.model import barrier, barrier_rate
from cbfverify.params import FilterParams
from cbfverify.rounding import gamma
from cbfverify.verify import CheckContext, register_check

__all__ = ["casadi_derivatives", "impl_model", "model_claims", "prove_eq5", "prove_eq6", "prove_eq8", "prove_eq9"]


def prove_eq5(h: sp.Expr | None = None) -> Claim:
    """``{h < 0}`` is exactly the unsafe disk (3) and ``h`` is C^1.

    With ``n = ||p - p_o|| >= 0`` and ``r_o > 0``: ``h = n^2 - r_o^2 < 0`` iff ``n < r_o``,
    decided by sympy's univariate inequality solver on ``n >= 0``.
    """
    s = SYM
    h = PAPER.h() if h is None else h
    n = sp.Symbol("n", nonnegative=True)
    d2 = (s.px - s.ox) ** 2 + (s.py - s.oy) ** 2
    # h must be a function of n^2 = ||p - p_o||^2 alone: substitute and check that p drops out.
    hn = sp.expand(sp.expand(h).subs(s.px, s.ox + sp.sqrt(n**2 - (s.py - s.oy) ** 2)))
    depends_on_p = hn.free_symbols & {s.px, s.py}
    ok_form = not depends_on_p
    ok_set = False
    if ok_form:
        # Scale n = r_o w (r_o > 0 keeps the sign of h / r_o^2) so that the solver sees numbers;
        # it works over the reals and n is a norm, so intersect with [0, oo).
        w = sp.Symbol("w", real=True)
        hw = sp.expand(hn.subs(n, s.r * w) / s.r**2)
        if not (hw.free_symbols - {w}):
            neg = sp.solve_univariate_inequality(hw < 0, w, relational=False).intersect(sp.Interval(0, sp.oo))
            ok_set = neg == sp.Interval.Ropen(0, 1)
    ok_c1 = h.is_polynomial(s.px, s.py, s.vx, s.vy)
    ok = bool(ok_form and ok_set and ok_c1)
    return Claim(
        id="eq-5", kind="proof",
        statement="h(x) = ||p - p_o||^2 - r_o^2 is C^1 and {x : h(x) < 0} is exactly the unsafe set (3), "
        "so S = {h >= 0} (4) is the complement of the open disk", verdict="proved" if ok else "refuted",
        method="sympy: h as a function of n = ||p - p_o|| >= 0; solve_univariate_inequality(h < 0)",
        evidence="h = n^2 - r_o^2 < 0 iff 0 <= n < r_o; h is a polynomial, hence C^1" if ok else
        f"h < 0 is not the disk n < r_o (form ok: {ok_form}, set ok: {ok_set}, polynomial: {ok_c1})",
        details={"h": str(h), "||p-p_o||^2": str(d2)},
    )


def prove_eq6(nominal: Callable[..., Any] = formulas.nominal_pd_components) -> Claim:
    """(6): the PD law, and the stability of ``(p_g, 0)`` without constraints.

    The implementation (``nominal``, :func:`cbfverify.formulas.nominal_pd_components` by
    default) is run on symbols and must equal ``-k_p (p - p_g) - k_d v``. The closed loop
    ``(1) + (6)`` in the error ``e = [p - p_g; v]`` is linear, ``edot = M e``; sympy's
    characteristic polynomial of ``M`` is ``(s^2 + k_d s + k_p)^2``, whose roots have negative
    real parts iff ``k_p, k_d > 0`` (Routh-Hurwitz for degree two: positive coefficients), so
    the equilibrium is (globally, exponentially) asymptotically stable.
    """
    s = SYM
    gx, gy = sp.symbols("g_x g_y", real=True)
    kp, kd = sp.symbols("k_p k_d", positive=True)
    ux, uy = nominal(s.px, s.py, s.vx, s.vy, gx, gy, kp, kd)
    stated = (-kp * (s.px - gx) - kd * s.vx, -kp * (s.py - gy) - kd * s.vy)
    same = is_identity(ux, stated[0]) and is_identity(uy, stated[1])
    e = sp.Matrix([s.px - gx, s.py - gy, s.vx, s.vy])
    edot = sp.Matrix([s.vx, s.vy, ux, uy])  # (1) with u = u_nom
    M = edot.jacobian(s.x)
    linear = bool(sp.expand(edot - M * e).is_zero_matrix) if same else False
    lam_s = sp.Symbol("s")
    char = sp.factor(M.charpoly(lam_s).as_expr())
    hurwitz = is_identity(char, (lam_s**2 + kd * lam_s + kp) ** 2)
    ok = bool(same and linear and hurwitz)
    return Claim(
        id="eq-6", kind="proof",
        statement="u_nom = -k_p (p - p_g) - k_d v (6); with k_p, k_d > 0 it makes (p_g, 0) asymptotically "
        "stable in the unconstrained setting", verdict="proved" if ok else "refuted",
        method="nominal_pd_components on sympy symbols; characteristic polynomial of the linear closed loop",
        evidence=f"implementation equals (6); closed loop linear in the error with characteristic polynomial {char}: "
        "Hurwitz for k_p, k_d > 0" if ok else
        f"implementation equals (6): {same}; characteristic polynomial {char}",
    )


def prove_eq8(hdot_paper: sp.Expr | None = None) -> Claim:
    """(8): ``hdot = 2 (p - p_o)^T v``, derived as the Lie derivative of (5) along (1)."""
    m = derive_model()
    s = SYM
    paper = PAPER.hdot() if hdot_paper is None else hdot_paper
    free_of_u = not (m.hdot.free_symbols & {s.ux, s.uy})
    same = is_identity(m.hdot, paper)
    ok = free_of_u and same
    return Claim(
        id="eq-8", kind="proof", statement="hdot(x) = 2 (p - p_o)^T v (8)", verdict="proved" if ok else "refuted",
        method="sympy: hdot = grad(h) . f(x, u) with f = [v; u] from (1), h from (5); compared with (8)",
        evidence=f"derived hdot = {m.hdot}; equal to (8) identically; free of u" if ok else
        f"derived hdot = {m.hdot} differs from the stated {sp.expand(paper)} (free of u: {free_of_u})",
        counterexample=None if ok else {"derived": str(m.hdot), "stated": str(paper)},
        details={"derived": str(m.hdot), "stated": str(paper)},
    )


def prove_eq9(hddot_paper: sp.Expr | None = None) -> Claim:
    """(9): ``hddot = 2||v||^2 + 2 (p - p_o)^T u``; also the relative degree two of ``h``."""
    m = derive_model()
    s = SYM
    paper = PAPER.hddot() if hddot_paper is None else hddot_paper
    same = is_identity(m.hddot, paper)
    # Relative degree: d(hdot)/du = 0 everywhere; d(hddot)/du = 2 (p - p_o)^T, zero only at p = p_o.
    g1 = sp.Matrix([m.hdot]).jacobian(s.u)
    g2 = sp.Matrix([m.hddot]).jacobian(s.u)
    rel2 = g1.is_zero_matrix and is_identity(g2[0], 2 * (s.px - s.ox)) and is_identity(g2[1], 2 * (s.py - s.oy))
    ok = bool(same and rel2)
    return Claim(
        id="eq-9", kind="proof",
        statement="hddot(x, u) = 2||v||^2 + 2 (p - p_o)^T u (9); h has relative degree two w.r.t. (1)",
        verdict="proved" if ok else "refuted",
        method="sympy: hddot = grad(hdot) . f(x, u); d(hdot)/du and d(hddot)/du",
        evidence=(f"derived hddot = {m.hddot}, equal to (9); d(hdot)/du = 0, d(hddot)/du = 2(p - p_o)^T: relative "
                  "degree two wherever p != p_o (undefined at p = p_o, where A = 0)") if ok else
        f"derived hddot = {m.hddot} vs stated {sp.expand(paper)}; relative degree two: {rel2}",
        counterexample=None if ok else {"derived": str(m.hddot), "stated": str(paper)},
        details={"derived": str(m.hddot), "d_hddot_du": str(list(g2))},
    )


def _abs_poly(expr: sp.Expr, args: tuple[sp.Symbol, ...]) -> Callable[..., Any]:
    """``sum |term|`` of the expanded polynomial: the scale of its rounding error."""
    terms = sp.Add.make_args(sp.expand(expr))
    return sp.lambdify(args, sum(sp.Abs(t) for t in terms), "numpy")


def casadi_derivatives(n: int, rng: np.random.Generator, *, hdot: sp.Expr | None = None,
                       hddot: sp.Expr | None = None) -> Claim:
    """Casadi AD of (5) along (1) against the sympy derivatives (or the ones given) at ``n`` random states.

    Two casadi forms are checked: ``jtimes`` (forward-mode directional derivative) and
    ``jacobian(...) @ f``. Tolerance: each side evaluates the same polynomial in float64 with
    at most 16 roundings on any term's path (<= 6 monomials summed, degree <= 2 products,
    differences p - p_o), so the two differ by at most ``2 gamma_16 sum|terms|``.
    """
    m = derive_model()
    s = SYM
    hdot = m.hdot if hdot is None else hdot
    hddot = m.hddot if hddot is None else hddot
    x = ca.SX.sym("x", 4)
    u = ca.SX.sym("u", 2)
    q = ca.SX.sym("q", 3)  # o_x, o_y, r_o
    f = ca.vertcat(x[2], x[3], u[0], u[1])  # (1)
    h = (x[0] - q[0]) ** 2 + (x[1] - q[1]) ** 2 - q[2] ** 2  # (5)
    hd_j = ca.jtimes(h, x, f)
    hdd_j = ca.jtimes(hd_j, x, f)
    hd_J = ca.mtimes(ca.jacobian(h, x), f)
    hdd_J = ca.mtimes(ca.jacobian(hd_J, x), f)
    fun = ca.Function("ad", [x, u, q], [hd_j, hdd_j, hd_J, hdd_J])
    args = (s.px, s.py, s.vx, s.vy, s.ux, s.uy, s.ox, s.oy, s.r)
    f_hd = sp.lambdify(args, hdot, "numpy")
    f_hdd = sp.lambdify(args, hddot, "numpy")
    sc_hd = _abs_poly(hdot, args)
    sc_hdd = _abs_poly(hddot, args)
    tol = 2 * gamma(16)
    pts = rng.uniform(-5.0, 5.0, size=(n, 9))
    pts[:, 8] = rng.uniform(0.1, 3.0, size=n)  # r_o > 0
    worst = 0.0
    worst_pt: list[float] | None = None
    for row in pts:
        out = [float(o) for o in fun(row[:4], row[4:6], row[6:9])]
        ref = (f_hd(*row), f_hdd(*row))
        scale = (sc_hd(*row), sc_hdd(*row))
        for k, val in enumerate(out):
            err = abs(val - ref[k % 2]) / (tol * scale[k % 2] + 1e-300)
            if err > worst:
                worst, worst_pt = err, row.tolist()
    ok = worst <= 1.0
    return Claim(
        id="casadi-ad", kind="universal",
        statement="casadi AD (jtimes, jacobian) of h (5) along (1) reproduces the sympy hdot, hddot",
        verdict="confirmed" if ok else "refuted", method="casadi SX jtimes / jacobian vs sympy lambdify, float64",
        states_checked=n, subject="toolkit", worst_margin=1.0 - worst,
        evidence=f"worst |AD - sympy| = {worst:.3g} x tolerance 2 gamma_16 sum|terms| over {n:,} random states",
        counterexample=None if ok else {"point (p, v, u, o, r)": worst_pt, "error_over_tol": worst},
        details={"tolerance": "2 gamma_16 sum|terms|", "worst_error_over_tol": worst},
    )


def impl_model(n: int, rng: np.random.Generator, params: FilterParams, *,
               h_impl: Callable[..., Any] = barrier, hdot_impl: Callable[..., Any] = barrier_rate) -> Claim:
    """:func:`cbfverify.barrier` / :func:`cbfverify.barrier_rate` against the derived ``h``, ``hdot``.

    The derived expressions are evaluated exactly at dyadic states (Fractions). Bounds:
    ``h`` takes one rounding for ``p - p_o``, one per square, one per sum, one for
    ``r_o^2``: ``gamma_4 (||p - p_o||^2 + r_o^2)``; ``hdot`` one for ``p - p_o``, one per
    product, one for the sum (the factor 2 is exact): ``gamma_3 * 2 sum|d_i v_i|``.
    """
    m = derive_model()
    s = SYM
    ox, oy = (Fraction(c) for c in params.obstacle_center)
    r = Fraction(params.obstacle_radius)
    P = np.empty((n, 2))
    V = np.empty((n, 2))
    for i in range(n):
        P[i] = [float(ox + dyadic(rng, -4, 4)), float(oy + dyadic(rng, -4, 4))]
        V[i] = [float(dyadic(rng, -3, 3)), float(dyadic(rng, -3, 3))]
    h_f = h_impl(P, params)
    hd_f = hdot_impl(P, V, params)
    worst = 0.0
    worst_state: dict[str, Any] | None = None
    for i in range(n):
        px, py, vx, vy = (Fraction(float(z)) for z in (*P[i], *V[i]))
        sub = {s.px: px, s.py: py, s.vx: vx, s.vy: vy, s.ox: ox, s.oy: oy, s.r: r}
        h_ex = Fraction(str(m.h.subs(sub)))
        hd_ex = Fraction(str(m.hdot.subs(sub)))
        dx, dy = px - ox, py - oy
        b_h = gamma(4) * float(dx * dx + dy * dy + r * r)
        b_hd = gamma(3) * 2 * float(abs(dx * vx) + abs(dy * vy))
        e = max(abs(float(Fraction(float(h_f[i])) - h_ex)) / (b_h + 1e-300),
                abs(float(Fraction(float(hd_f[i])) - hd_ex)) / (b_hd + 1e-300))
        if e > worst:
            worst, worst_state = e, {"p": P[i].tolist(), "v": V[i].tolist(), "h": float(h_f[i]),
                                     "h_exact": float(h_ex), "hdot": float(hd_f[i]), "hdot_exact": float(hd_ex)}
    ok = worst <= 1.0
    return Claim(
        id="impl-model", kind="universal",
        statement="cbfverify.barrier and barrier_rate evaluate the derived h (5) and hdot (8)",
        verdict="confirmed" if ok else "refuted", method="exact rational evaluation of the sympy derivation",
        states_checked=n, subject="toolkit", worst_margin=1.0 - worst,
        evidence=f"worst error {worst:.3g} x rounding bound over {n:,} dyadic states",
        counterexample=None if ok else worst_state, details={"worst_error_over_bound": worst},
    )


def model_claims(ctx: CheckContext) -> list[Claim]:
    """Every claim row of this module."""
    n = 200 if ctx.quick else 2000
    return [prove_eq5(), prove_eq6(), prove_eq8(), prove_eq9(), casadi_derivatives(n, ctx.rng("casadi-ad")),
            impl_model(n // 2, ctx.rng("impl-model"), ctx.params)]


@register_check("proofs-model", order=100)
def check_model(ctx: CheckContext) -> list[Claim]:
    """Model and barrier derivatives (5), (8), (9): sympy and casadi AD."""
    return model_claims(ctx)


if __name__ == "__main__":
    print_rows(model_claims(CheckContext(quick=True)))
