"""The KKT derivation of Section III: eqs. (15), (19)-(26), and a casadi/qpOASES cross-check.

Run ``.venv/bin/python -m cbfverify.proofs.kkt`` to print the claim rows.

* ``eq-15``: (14) is *the* minimiser of (15) (= (19)) for ``A != 0``: feasible (``eq-14``) and
  ``||u - u~||^2 - ||u* - u~||^2 = ||u - u*||^2 + 2 k (A u - b)`` with ``k >= 0`` in both cases,
  so every feasible ``u`` is no better, with equality only at ``u = u*``.
* ``eq-20``: (20) is the Lagrangian of (19) for the constraint written ``g = b - A u <= 0``,
  with ``mu >= 0`` (so that ``L <= f`` on the feasible set: the sign convention).
* ``eq-21``: sympy's gradient of (20) is (21).
* ``eq-22`` .. ``eq-24``: (21)-(24) are the KKT system of (19) (dual feasibility, complementary
  slackness, primal feasibility for ``g <= 0``); both cases of the complementary slackness
  argument of the text are checked (inactive: ``mu = 0`` is the only KKT multiplier;
  active: ``mu > 0`` and ``A u = b``).
* ``eq-25``: sympy solves ``A (u~ + mu A^T) = b`` for ``mu``; equal to (25) and to
  :func:`cbfverify.formulas.projection_multiplier` run on symbols.
* ``eq-26``: the combination satisfies (21)-(24) in both cases and equals (14); the
  implementation's ``projection_step`` equals it at exact rational points.
* ``eq-26-sanity``: for ``A = [1, 0]``, (26) reduces to ``u_x* = max(u~_x, b)``, ``u_y* = u~_y``.
* ``casadi-qp15`` (toolkit): (15) built in casadi and solved by qpOASES on random instances
  agrees with the closed form.
"""

from __future__ import annotations

from collections.abc import Callable
from fractions import Fraction
from typing import Any

import casadi as ca
import numpy as np
import sympy as sp
from cbfverify.proofs._common import SYM, dyadic, is_identity, print_rows, quiet_stdout
from cbfverify.proofs.filter import _decide_max, _projection_cases, paper_projection

from cbfverify import formulas
from cbfverify.claims import Claim
from cbfverify.errors import SolverError
from cbfverify.verify import CheckContext, register_check

__all__ = [
    "kkt_claims",
    "paper_lagrangian",
    "prove_eq15",
    "prove_eq20",
    "prove_eq21",
    "prove_eq22_24",
    "prove_eq25",
    "prove_eq26",
    "prove_eq26_sanity",
    "qp15_crosscheck",
]

Vec = tuple[Any, Any]

# The KKT symbols: A = (a_x, a_y) with ||A||^2 > 0, u~ = (u_x, u_y), a free u = (w_x, w_y), mu.
_AX, _AY = sp.symbols("a_x a_y", real=True)
_B = sp.Symbol("b", real=True)
_WX, _WY = sp.symbols("w_x w_y", real=True)
_MU = sp.Symbol("mu", real=True)


def paper_lagrangian(wx: Any, wy: Any, mu: Any, ax: Any, ay: Any, b: Any, ux: Any, uy: Any) -> Any:
    """Eq. (20) as printed: ``1/2 ||u - u~||^2 + mu (b - A u)``."""
    return sp.Rational(1, 2) * ((wx - ux) ** 2 + (wy - uy) ** 2) + mu * (b - (ax * wx + ay * wy))


def _objective(wx: Any, wy: Any, ux: Any, uy: Any) -> Any:
    return sp.Rational(1, 2) * ((wx - ux) ** 2 + (wy - uy) ** 2)


def prove_eq15(projection: Callable[..., Vec] = paper_projection) -> Claim:
    """(15): the projection is the unique argmin of ``1/2||u - u~||^2`` over ``A u >= b`` (``A != 0``).

    With ``D(u) = ||u - u~||^2 - ||u* - u~||^2`` for an arbitrary ``u = (w_x, w_y)``, sympy
    checks ``D - ||u - u*||^2 - 2 (u - u*).(u* - u~) == 0`` and that ``(u - u*).(u* - u~)``
    equals ``k (A u - b)`` with ``k`` free of ``u`` and ``k >= 0`` in each case of the ``max``.
    Then ``D >= ||u - u*||^2 >= 0`` for every feasible ``u``, with equality iff ``u = u*``;
    with ``u*`` feasible (``eq-14``) it is the unique minimiser.
    """
    cases = _projection_cases(projection)
    sy = cases["symbols"]
    ax, ay, positive = sy["ax"], sy["ay"], sy["positive"]
    ux, uy = SYM.ux, SYM.uy
    rows: dict[str, Any] = {}
    ok = True
    for name in ("inactive", "active"):
        cs = cases[name]
        sx, sy_ = cs["u_star"]
        b = cs["b"]
        feasible = cs["residual"] == 0 or bool(cs["residual"].is_nonnegative)
        D = (_WX - ux) ** 2 + (_WY - uy) ** 2 - ((sx - ux) ** 2 + (sy_ - uy) ** 2)
        inner = (_WX - sx) * (sx - ux) + (_WY - sy_) * (sy_ - uy)
        decomposed = is_identity(D, (_WX - sx) ** 2 + (_WY - sy_) ** 2 + 2 * inner)
        slack = ax * _WX + ay * _WY - b
        k = sp.simplify(sp.cancel(sp.expand(inner).subs(positive) / sp.expand(slack).subs(positive)))
        k_ok = not (k.free_symbols & {_WX, _WY}) and (k == 0 or bool(k.is_nonnegative))
        rows[name] = {"k": str(k), "decomposition": decomposed, "u_star_feasible": feasible}
        ok = ok and bool(feasible and decomposed and k_ok)
    return Claim(
        id="eq-15", kind="proof",
        statement="for A(x) != 0, (14) is the exact solution of argmin 1/2||u - u~||^2 s.t. A u >= b (15) "
        "(= (19)): the ECBF condition with minimal Euclidean deviation from u~",
        verdict="proved" if ok else "refuted",
        method="sympy: ||u - u~||^2 - ||u* - u~||^2 = ||u - u*||^2 + 2 k (A u - b), k >= 0 in both cases of the max",
        evidence=f"k = {rows['inactive']['k']} (inactive), {rows['active']['k']} (active), both >= 0 and free of u: "
        "every feasible u has cost >= that of u*, equality only at u = u*; unique since the cost is strictly convex"
        if ok else
        f"the optimality certificate fails: {rows}",
        counterexample=None if ok else rows, details=rows,
    )


def prove_eq20(lagrangian: Callable[..., Any] = paper_lagrangian) -> Claim:
    """(20): the Lagrangian of (19) for ``g(u) = b - A u <= 0`` (the form ``A u >= b``), ``mu >= 0``.

    Checks ``L == f + mu g`` identically, and the sign convention: ``f - L = mu (A u - b) >= 0``
    for ``mu >= 0`` on the feasible set (weak duality: ``L`` underestimates ``f`` there).
    """
    ux, uy = SYM.ux, SYM.uy
    L = lagrangian(_WX, _WY, _MU, _AX, _AY, _B, ux, uy)
    f = _objective(_WX, _WY, ux, uy)
    g = _B - (_AX * _WX + _AY * _WY)  # g <= 0  <=>  A u >= b
    standard = is_identity(L, f + _MU * g)
    m0 = sp.Symbol("m", nonnegative=True)
    t0 = sp.Symbol("t", nonnegative=True)  # t = A u - b >= 0 on the feasible set
    gap = sp.expand((f - L).subs(_MU, m0))
    gap_t = sp.simplify(gap.subs(_B, _AX * _WX + _AY * _WY - t0))
    underestimates = gap_t == 0 or bool(gap_t.is_nonnegative)
    ok = bool(standard and underestimates)
    return Claim(
        id="eq-20", kind="proof",
        statement="L(u, mu) = 1/2||u - u~||^2 + mu (b - A u) (20) is the Lagrangian of (19), mu >= 0",
        verdict="proved" if ok else "refuted",
        method="sympy: L - (f + mu g) with g = b - A u <= 0; sign of f - L for mu >= 0, A u >= b",
        evidence=f"L == f + mu (b - A u) identically; f - L = {gap_t} >= 0 for mu >= 0 on A u >= b (t = A u - b)"
        if ok else f"L is not f + mu g for g = b - A u (standard form: {standard}; f - L when feasible = {gap_t})",
        counterexample=None if ok else {"L": str(L), "f - L (t = A u - b)": str(gap_t)},
    )


def prove_eq21(lagrangian: Callable[..., Any] = paper_lagrangian) -> Claim:
    """(21): ``dL/du = (u - u~) - mu A^T``, sympy's gradient of (20)."""
    ux, uy = SYM.ux, SYM.uy
    L = lagrangian(_WX, _WY, _MU, _AX, _AY, _B, ux, uy)
    grad = [sp.diff(L, _WX), sp.diff(L, _WY)]
    stated = [(_WX - ux) - _MU * _AX, (_WY - uy) - _MU * _AY]
    ok = all(is_identity(g, st) for g, st in zip(grad, stated, strict=True))
    sol = sp.solve(grad, [_WX, _WY], dict=True)
    return Claim(
        id="eq-21", kind="proof", statement="dL/du = (u - u~) - mu A^T = 0 (21), hence u = u~ + mu A^T",
        verdict="proved" if ok else "refuted", method="sympy: gradient of (20), solved for u",
        evidence=f"grad L = {grad}, equal to (21); solving gives u = {sol[0] if sol else '?'}" if ok else
        f"grad L = {grad} differs from (21) {stated}",
        counterexample=None if ok else {"gradient": [str(g) for g in grad], "stated": [str(s) for s in stated]},
    )


def prove_eq22_24(projection: Callable[..., Vec] = paper_projection) -> list[Claim]:
    """(22)-(24) and both cases of the complementary-slackness argument.

    For ``min f s.t. g <= 0`` (``g = b - A u``, affine, ``f`` strictly convex) the KKT
    conditions ``grad f + mu grad g = 0, mu >= 0, mu g = 0, g <= 0`` are necessary and
    sufficient (affine constraint: no constraint qualification needed). sympy checks that
    (22)-(24) are exactly the last three (in the paper's sign convention), and that the
    closed form with ``mu = max(0, (b - A u~)/||A||^2)`` satisfies all four in both cases:
    inactive (``b - A u~ = -s <= 0``): ``mu = 0``, and no ``mu > 0`` is a KKT multiplier
    (it would force ``mu = -s/||A||^2 <= 0``); active (``= s > 0``): ``mu = 0`` would violate
    (24), so ``mu > 0`` and (23) forces ``A u = b``.
    """
    cases = _projection_cases(projection)
    sy = cases["symbols"]
    ax, ay, a2, positive = sy["ax"], sy["ay"], sy["a2"], sy["positive"]
    ux, uy = SYM.ux, SYM.uy
    results: dict[str, dict[str, bool]] = {}
    for name in ("inactive", "active"):
        cs = cases[name]
        sx, sy_ = cs["u_star"]
        b = cs["b"]
        # The multiplier implied by (21): u* - u~ = mu A^T, recovered from the deviation.
        dev = [sp.expand(sx - ux).subs(positive), sp.expand(sy_ - uy).subs(positive)]
        mu = sp.simplify((dev[0] * ax + dev[1] * ay).subs(positive) / a2)
        stationary = all(sp.simplify(dev[k] - mu * (ax, ay)[k]) == 0 for k in range(2))
        dual = mu == 0 or bool(mu.is_nonnegative)
        g = sp.simplify(sp.expand(b - (ax * sx + ay * sy_)).subs(positive))
        slack = sp.simplify(mu * g) == 0
        primal = g == 0 or bool(g.is_nonpositive)
        # The text's case argument: the alternative multiplier is not a KKT point.
        c = cs["c"]  # b - A u~ in this case: -s <= 0 or s > 0
        if name == "inactive":
            # mu > 0 would need A u = b, i.e. mu = (b - A u~)/||A||^2 = c/a2 <= 0: contradiction.
            alternative_excluded = bool((c / a2).is_nonpositive)
        else:
            # mu = 0 would give u = u~, and then g = b - A u~ = c > 0 violates (24).
            alternative_excluded = bool(c.is_positive)
        results[name] = {"stationarity (21)": stationary, "dual (22)": dual, "slackness (23)": slack,
                         "primal (24)": primal, "case argument": alternative_excluded}
    # (22)-(24) are the standard KKT conditions for g = b - A u <= 0: compare the printed forms.
    g_sym = _B - (_AX * _WX + _AY * _WY)
    printed = {"(23)": _MU * (_B - (_AX * _WX + _AY * _WY)), "(24)": (_AX * _WX + _AY * _WY) - _B}
    standard_23 = is_identity(printed["(23)"], _MU * g_sym)
    standard_24 = is_identity(printed["(24)"], -g_sym)  # A u >= b  <=>  -g >= 0
    claims = []
    for cid, key, std, text in (
        ("eq-22", "dual (22)", True, "mu >= 0 (22): dual feasibility"),
        ("eq-23", "slackness (23)", standard_23, "mu (b - A u) = 0 (23): complementary slackness, both cases "
         "(inactive A u~ >= b: mu = 0, u* = u~; active A u~ < b: mu > 0 and A u = b)"),
        ("eq-24", "primal (24)", standard_24, "A u >= b (24): primal feasibility"),
    ):
        per_case = {n: results[n][key] and (key != "slackness (23)" or results[n]["case argument"]) for n in results}
        stationary = all(results[n]["stationarity (21)"] for n in results)
        ok = bool(std and stationary and all(per_case.values()))
        claims.append(Claim(
            id=cid, kind="proof",
            statement=text + "; (21)-(24) are the KKT conditions of (19) and the closed form satisfies them",
            verdict="proved" if ok else "refuted",
            method="sympy: KKT system of min f s.t. g = b - A u <= 0; the closed form in both cases of the max",
            evidence="holds for the closed form in both cases (inactive: b - A u~ = -s <= 0, mu = 0 the only "
            "multiplier; active: b - A u~ = s > 0, mu = s/||A||^2 > 0, A u* = b)" if ok else f"fails: {results}",
            counterexample=None if ok else {"cases": results}, details={"cases": results},
        ))
    return claims


def prove_eq25(multiplier: Callable[..., Any] = formulas.projection_multiplier, stated: sp.Expr | None = None) -> Claim:
    """(25): ``A (u~ + mu A^T) = b`` gives ``mu = (b - A u~)/||A||^2``.

    sympy solves the equation for ``mu``; the result is compared with the printed (25)
    (or ``stated``) and with ``multiplier`` (the implementation's ``projection_multiplier``)
    executed on symbols.
    """
    ux, uy = SYM.ux, SYM.uy
    sol = sp.solve(sp.Eq(_AX * (ux + _MU * _AX) + _AY * (uy + _MU * _AY), _B), _MU)
    printed = (_B - (_AX * ux + _AY * uy)) / (_AX**2 + _AY**2) if stated is None else stated
    impl = multiplier(_AX, _AY, _B, ux, uy)
    ok = len(sol) == 1 and is_identity(sol[0], printed) and is_identity(sol[0], impl)
    return Claim(
        id="eq-25", kind="proof", statement="A(u~ + mu A^T) = b  =>  mu = (b - A u~)/||A||_2^2 (25)",
        verdict="proved" if ok else "refuted",
        method="sympy.solve for mu; compared with (25) and with formulas.projection_multiplier run on symbols",
        evidence=f"unique solution mu = {sol[0] if sol else '?'}, equal to (25) and to projection_multiplier(symbols)"
        if ok else f"solve gives {sol}; (25) = {printed}; implementation = {impl}",
        counterexample=None if ok else {"solve": [str(s) for s in sol], "stated": str(printed), "impl": str(impl)},
    )


def prove_eq26(n: int, rng: np.random.Generator, *, combined: Callable[..., Vec] = paper_projection,
               projection_step: Callable[..., Vec] = formulas.projection_step) -> Claim:
    """(26): the combined closed form solves the KKT system in both cases, matches (14), and the code.

    The symbolic part reuses the case analysis of :func:`prove_eq22_24` on ``combined``; the
    comparison with (14) is an identity of the two printed formulas; then
    ``projection_step`` (eps below every ``||A||^2`` drawn) is run on ``n`` exact rational
    instances, half with the constraint active, and must equal (26) exactly.
    """
    kkt_ok = all(c.passed for c in prove_eq22_24(combined))
    same_as_14 = all(is_identity(a, b) for a, b in zip(combined(_AX, _AY, _B, SYM.ux, SYM.uy),
                                                       paper_projection(_AX, _AY, _B, SYM.ux, SYM.uy), strict=True))
    bad: list[dict[str, Any]] = []
    active = 0
    eps = Fraction(1, 2**40)
    for _ in range(n):
        ax, ay = dyadic(rng, -4, 4), dyadic(rng, -4, 4)
        if ax * ax + ay * ay < eps:
            ax = Fraction(1)
        ux, uy = dyadic(rng, -2, 2), dyadic(rng, -2, 2)
        b = dyadic(rng, -8, 8)
        active += int(ax * ux + ay * uy < b)
        R = sp.Rational
        want = combined(*(R(z.numerator, z.denominator) for z in (ax, ay, b, ux, uy)))
        got = projection_step(ax, ay, b, ux, uy, eps)
        differs = any(sp.simplify(w - R(g.numerator, g.denominator)) != 0 for w, g in zip(want, got, strict=True))
        if differs and len(bad) < 3:
            bad.append({"A": [float(ax), float(ay)], "b": float(b), "u_tilde": [float(ux), float(uy)],
                        "expected": [float(w) for w in want], "got": [float(g) for g in got]})
    ok = bool(kkt_ok and same_as_14 and not bad)
    return Claim(
        id="eq-26", kind="proof",
        statement="u* = u~ + max(0, (b - A u~)/||A||^2) A^T (26) combines both cases and matches (14)",
        verdict="proved" if ok else "refuted", states_checked=n,
        method="sympy KKT case analysis of (26); identity with (14); projection_step on exact rationals",
        evidence=f"(26) satisfies (21)-(24) in both cases, equals (14), and projection_step equals it exactly on {n:,} "
        f"rational instances ({active} active)" if ok else
        f"KKT in both cases: {kkt_ok}; equal to (14): {same_as_14}; implementation mismatches: {len(bad)}",
        counterexample=bad[0] if bad else None,
    )


def prove_eq26_sanity(combined: Callable[..., Vec] = paper_projection) -> Claim:
    """The sanity check of Section III: ``A = [1, 0]`` gives ``u_x* = max(u~_x, b)``, ``u_y* = u~_y``."""
    ux, uy = SYM.ux, SYM.uy
    sx, sy = combined(sp.Integer(1), sp.Integer(0), _B, ux, uy)
    # Both cases of max(u~_x, b): b = u~_x - s (s >= 0) and b = u~_x + s (s > 0).
    s0, s1 = sp.Symbol("s", nonnegative=True), sp.Symbol("s", positive=True)
    ok = True
    for sub, want in (({_B: ux - s0}, ux), ({_B: ux + s1}, ux + s1)):
        gx = sp.simplify(_decide_max(sp.sympify(sx).subs(sub), {}))
        gy = sp.simplify(sp.sympify(sy).subs(sub))
        ok = ok and is_identity(gx, want) and is_identity(gy, uy)
    return Claim(
        id="eq-26-sanity", kind="proof",
        statement="for A = [1, 0], (26) reduces to u_x* = max(u~_x, b) (and u_y* = u~_y)",
        verdict="proved" if ok else "refuted", method="sympy: (26) at A = [1, 0], both cases of the max",
        evidence="u_x* = u~_x when b <= u~_x, = b when b > u~_x, i.e. max(u~_x, b); u_y* = u~_y" if ok else
        f"(26) at A = [1, 0] gives ({sx}, {sy})",
        counterexample=None if ok else {"u_star": [str(sx), str(sy)]},
    )


# 1e-8 relative: qpOASES solves this 2-variable QP by an active-set step with a dense KKT
# factorisation; its error is a few ulps times cond(KKT) <= ~(||A||^2 + 1)/min(||A||^2, 1),
# which for ||A|| in [0.2, 8] (drawn below) is < 1e3, i.e. < 1e-12 relative; 1e-8 leaves room
# for qpOASES' own termination tolerances (which are ~1e-10 in its default options).
_QP_RTOL = 1e-8


def qp15_crosscheck(n: int, rng: np.random.Generator, *,
                    closed_form: Callable[..., Vec] = formulas.projection_step) -> Claim:
    """(15) in casadi, solved by qpOASES (``ca.qpsol``) on ``n`` random instances, vs the closed form."""
    w = ca.SX.sym("w", 2)
    q = ca.SX.sym("q", 5)  # a_x, a_y, b, u~_x, u~_y
    prob = {"x": w, "p": q, "f": 0.5 * ca.sumsqr(w - q[3:5]), "g": q[0] * w[0] + q[1] * w[1] - q[2]}
    try:
        with quiet_stdout():
            solver = ca.qpsol("qp15", "qpoases", prob, {"printLevel": "none", "error_on_fail": False})
    except RuntimeError as err:
        raise SolverError(f"casadi could not build the qpOASES solver for (15): {err}") from err
    worst = 0.0
    worst_case: dict[str, Any] | None = None
    failures = 0
    active = 0
    for _ in range(n):
        ang = rng.uniform(0, 2 * np.pi)
        na = rng.uniform(0.2, 8.0)
        a = (na * np.cos(ang), na * np.sin(ang))
        ut = rng.uniform(-2.0, 2.0, size=2)
        b = float(rng.uniform(-20.0, 20.0))
        try:
            with quiet_stdout():
                sol = solver(p=[a[0], a[1], b, ut[0], ut[1]], lbg=0.0, ubg=ca.inf)
        except RuntimeError as err:
            raise SolverError(f"qpOASES failed on (15) with A={a}, b={b}, u~={ut.tolist()}: {err}") from err
        if not solver.stats().get("success", False):
            failures += 1
            continue
        got = np.asarray(sol["x"]).ravel()
        want = np.asarray(closed_form(a[0], a[1], b, float(ut[0]), float(ut[1]), 1e-10))
        active += int(a[0] * ut[0] + a[1] * ut[1] < b)
        rel = float(np.max(np.abs(got - want)) / (_QP_RTOL * (1.0 + np.max(np.abs(want)))))
        if rel > worst:
            worst, worst_case = rel, {"A": list(a), "b": b, "u_tilde": ut.tolist(), "qpoases": got.tolist(),
                                      "closed_form": want.tolist()}
    ok = worst <= 1.0 and failures == 0
    return Claim(
        id="casadi-qp15", kind="universal",
        statement="(15) built in casadi and solved by qpOASES equals the closed form (14)",
        verdict="confirmed" if ok else "refuted", subject="toolkit", states_checked=n - failures,
        method="casadi qpsol('qpoases') on random (A, b, u~), seeded", worst_margin=1.0 - worst,
        evidence=f"worst |qpOASES - closed form| = {worst:.3g} x tolerance 1e-8 (1 + |u*|) on {n - failures:,} "
        f"instances ({active} active), {failures} solver failures",
        counterexample=None if ok else worst_case, details={"solver_failures": failures, "active": active},
    )


def kkt_claims(ctx: CheckContext) -> list[Claim]:
    """Every claim row of this module."""
    n = 100 if ctx.quick else 1000
    return [prove_eq15(), prove_eq20(), prove_eq21(), *prove_eq22_24(), prove_eq25(),
            prove_eq26(n, ctx.rng("eq-26")), prove_eq26_sanity(), qp15_crosscheck(n, ctx.rng("casadi-qp15"))]


@register_check("proofs-kkt", order=130)
def check_kkt(ctx: CheckContext) -> list[Claim]:
    """The KKT derivation (15), (19)-(26) and a qpOASES cross-check."""
    return kkt_claims(ctx)


if __name__ == "__main__":
    print_rows(kkt_claims(CheckContext(quick=True)))
