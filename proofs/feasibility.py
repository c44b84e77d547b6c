"""Feasibility: Theorem II.2, Remark II.3, Proposition II.4 / eq. (18), and the joint problem (17) by ipopt.

Run ``.venv/bin/python -m cbfverify.proofs.feasibility`` to print the claim rows.

* ``thm-II.2`` (see :data:`THM_II2_ID`; combined in the report with the 10^7-state sweep of the
  same id): for ``A != 0`` the filter (13)-(14) gives ``A u* >= b`` (``A u* - b`` is
  ``max(A u~ - b, 0)`` in sympy's case analysis, whatever ``u~``; the implementation satisfies it
  exactly at rational states).
* ``remark-II.3``: the theorem concerns only (10); at ``A = 0`` the code returns ``u~`` and the
  constraint reads ``0 >= b``; an empty half-space/ball intersection admits no bounded input.
* ``eq-18``: ``max_{||u|| <= U_max} A u = U_max ||A||`` (Lagrange's identity and the maximiser).
* ``prop-II.4`` (combined in the report with the sweep of the same id): the joint set of (17) is
  nonempty iff (18), both directions, and at ``A = 0`` (18) reads ``b <= 0``, exactly the
  condition for ``{u : 0 >= b}`` to be nonempty.
* ``impl-feasibility`` (toolkit): ``feasibility_margin`` on symbols is ``U_max ||A|| - b``;
  :func:`cbfverify.is_feasible` agrees with the exact decision, ``A = 0`` included.
* ``casadi-nlp17`` (toolkit): (17) with ``||u||^2 <= U_max^2`` built in casadi and solved by
  ipopt equals the exact 2-D geometric solution, equals (14) whenever (14)'s output lies in
  the ball, and ipopt's infeasibility verdicts agree with (18).
"""

from __future__ import annotations

import math
from collections.abc import Callable
from fractions import Fraction
from typing import Any

import casadi as ca
import numpy as np
import sympy as sp
from cbfverify.proofs._common import (
    SYM,
    approx,
    derive_model,
    frac_params,
    is_identity,
    print_rows,
    quiet_stdout,
    rational_state,
)
from cbfverify.proofs.filter import _projection_cases, paper_projection

from cbfverify import formulas
from cbfverify.claims import Claim
from cbfverify.errors import SolverError
from cbfverify.feasibility import is_feasible
from cbfverify.params import FilterParams
from cbfverify.verify import CheckContext, register_check

__all__ = [
    "PROP_II4_ID",
    "THM_II2_ID",
    "feasibility_claims",
    "impl_feasibility",
    "joint_qp_exact",
    "nlp17_crosscheck",
    "prove_eq18",
    "prove_prop_II4",
    "prove_remark_II3",
    "prove_thm_II2",
]

# Claim ids of the two rows that helper C's numerical sweeps (cbfverify/checks/sweeps.py) also
# report under the bare paper ids "thm-II.2" and "prop-II.4"; the report rejects duplicate ids,
# so the symbolic proofs carry a suffix. One place to change if the lead merges the rows.
THM_II2_ID = "thm-II.2"
PROP_II4_ID = "prop-II.4"

_AX, _AY = sp.symbols("a_x a_y", real=True)
_B = sp.Symbol("b", real=True)


def prove_thm_II2(n: int, rng: np.random.Generator, params: FilterParams, *,
                  projection: Callable[..., Any] = paper_projection,
                  filter_components: Callable[..., Any] = formulas.filter_components) -> Claim:
    """Theorem II.2: for ``A(x) != 0``, (13)-(14) give ``A u* >= b``, for every input ``u~`` (saturated or not).

    Symbolic: ``A u* - b`` in both cases of the ``max`` is ``s >= 0`` / ``0`` (the proof
    does not use ``||u~|| <= U_max``). Exact: ``filter_components`` at ``n`` rational states
    (with ``||A||^2 >= eps``, where (16) is (14)) satisfies ``A u* >= b`` exactly.
    """
    cases = _projection_cases(projection)
    symbolic = all(cases[k]["residual"] == 0 or bool(cases[k]["residual"].is_nonnegative)
                   for k in ("inactive", "active"))
    q = frac_params(params)
    bad: list[dict[str, Any]] = []
    checked = 0
    worst = None
    for _ in range(n):
        st = rational_state(rng, params)
        (px, py), (vx, vy), (ux, uy) = st["p"], st["v"], st["u"]
        dx, dy = px - q["ox"], py - q["oy"]
        ax, ay, b = formulas.ecbf_coefficients(dx, dy, vx, vy, q["lam"], q["r"])
        if ax * ax + ay * ay < q["eps"]:  # outside the theorem's hypothesis as implemented
            continue
        out = filter_components(px, py, vx, vy, ux, uy, st["norm_u"], q["lam"], q["u_max"], q["ox"], q["oy"], q["r"],
                                q["eps"])
        res = ax * out[0] + ay * out[1] - b
        checked += 1
        worst = res if worst is None or res < worst else worst
        if res < 0 and len(bad) < 3:
            bad.append({"p": [float(px), float(py)], "v": [float(vx), float(vy)], "u_nom": [float(ux), float(uy)],
                        "A_u_minus_b": float(res), "params": params.to_dict()})
    ok = bool(symbolic and not bad)
    return Claim(
        id=THM_II2_ID, kind="proof",
        statement="for any x with A(x) != 0 for which (14) is well defined, the filter (13)-(14) yields "
        "u* with A(x) u* >= b(x)", verdict="proved" if ok else "refuted", states_checked=checked,
        method="sympy case analysis of A u* - b; exact rational evaluation of filter_components",
        evidence=f"A u* - b = s >= 0 (u~ safe) or 0 (active) for every u~; exactly >= 0 at {checked:,} rational states"
        if ok else f"symbolic: {symbolic}; exact violations: {len(bad)}",
        counterexample=bad[0] if bad else None, worst_margin=None if worst is None else float(worst),
    )


def prove_eq18(stated_max: Callable[[Any, Any, Any], Any] | None = None) -> Claim:
    """(18) from ``max_{||u|| <= U} A u = U ||A||``.

    Upper bound by Lagrange's identity ``||A||^2 ||u||^2 - (A u)^2 = (a_x u_y - a_y u_x)^2``
    (sympy), so ``A u <= ||A|| ||u|| <= U ||A||``; attained at ``u_0 = U A^T / ||A||``
    (``||u_0|| = U``, ``A u_0 = U ||A||``). ``stated_max(a_x, a_y, U)`` is the maximum under
    test (the paper's ``U ||A||`` by default); it must equal the derived one.
    """
    s = SYM
    U = s.umax
    na = sp.sqrt(_AX**2 + _AY**2)
    lagrange = is_identity((_AX**2 + _AY**2) * (s.ux**2 + s.uy**2) - (_AX * s.ux + _AY * s.uy) ** 2,
                           (_AX * s.uy - _AY * s.ux) ** 2)
    u0 = (U * _AX / na, U * _AY / na)
    attained = is_identity(sp.simplify(_AX * u0[0] + _AY * u0[1]), U * na)
    in_ball = is_identity(sp.simplify(u0[0] ** 2 + u0[1] ** 2), U**2)
    stated = (lambda ax, ay, u: u * sp.sqrt(ax**2 + ay**2)) if stated_max is None else stated_max
    matches = is_identity(stated(_AX, _AY, U), U * na)
    ok = bool(lagrange and attained and in_ball and matches)
    return Claim(
        id="eq-18", kind="proof", statement="the half-space meets the ball iff b(x) <= U_max ||A(x)||_2 (18): "
        "max_{||u|| <= U_max} A u = U_max ||A||, attained at U_max A^T/||A||",
        verdict="proved" if ok else "refuted", method="sympy: Lagrange's identity (Cauchy-Schwarz), the maximiser",
        evidence="||A||^2||u||^2 - (A u)^2 = (a_x u_y - a_y u_x)^2 >= 0, so A u <= U_max ||A|| on the ball, with "
        "equality at u_0 = U_max A^T/||A|| (||u_0|| = U_max)" if ok else
        f"Lagrange identity: {lagrange}; attained: {attained}; u_0 in ball: {in_ball}; stated max equals it: {matches}",
        counterexample=None if ok else {"stated_max": str(stated(_AX, _AY, U))},
    )


def _exact_nonempty(ax: Fraction, ay: Fraction, b: Fraction, u_max: Fraction) -> bool:
    """The joint set's nonemptiness decided from the derived maximum (Lagrange identity): ``b <= U ||A||``, squared."""
    return b <= 0 or b * b <= u_max * u_max * (ax * ax + ay * ay)


def prove_prop_II4(n: int, rng: np.random.Generator, params: FilterParams, *,
                   condition: Callable[[Any, Any, Any], bool] | None = None) -> Claim:
    """Proposition II.4, both directions, and the case ``A = 0``.

    (<=) if ``b <= U ||A||`` then ``u_0 = U A^T/||A||`` is in both sets (``eq-18``);
    (=>) if ``u`` is in both then ``b <= A u <= U ||A||``. At ``A = 0`` the joint set is
    the ball if ``b <= 0`` and empty otherwise, and (18) reads ``b <= 0``: the test is
    exact there too. ``condition(b, ||A||, U)`` is the test under test (default (18)); it is
    compared with the derived criterion at ``n`` exact states with rational ``||A||``
    (Pythagorean offsets), both signs of ``b``, and at ``A = 0`` with ``b`` of either sign.
    """
    cond = condition or (lambda b, na, u: b <= u * na)
    lemma = prove_eq18().passed
    q = frac_params(params)
    mismatches: list[dict[str, Any]] = []
    from cbfverify.proofs._common import pythagorean_vector

    states: list[tuple[Fraction, Fraction, Fraction, Fraction]] = []  # (A_x, A_y, b, ||A||)
    for i in range(n):
        na = Fraction(int(rng.integers(0, 33)), 8) if i % 8 else Fraction(0)
        ax, ay = pythagorean_vector(rng, na) if na else (Fraction(0), Fraction(0))
        # b near the threshold U ||A|| on both sides, far from it, and (one in four) exactly on it.
        states.append((ax, ay, q["u_max"] * na + (Fraction(0) if i % 4 == 1 else
                                                  Fraction(int(rng.integers(-40, 41)), 16)), na))
    # At the threshold from both sides, exactly: b = U ||A|| (1 +- 2^-k) and U ||A|| +- 2^-k, k up
    # to 200, at several scales of ||A||. A test off by a little (b <= U ||A|| + 1/100, or a
    # factor 1 + 1e-3) passed the grid above, 1/16 apart (a review).
    for na in (Fraction(1, 3), Fraction(1), Fraction(5, 2), Fraction(1000), Fraction(1, 1000)):
        thr = q["u_max"] * na
        for k in (1, 2, 4, 8, 16, 30, 53, 60, 100, 200):
            d = Fraction(1, 2**k)
            states += [(na, Fraction(0), b, na) for b in (thr * (1 + d), thr * (1 - d), thr + d, thr - d)]
    for ax, ay, b, na in states:
        truth = _exact_nonempty(ax, ay, b, q["u_max"])
        got = bool(cond(b, na, q["u_max"]))
        if got != truth and len(mismatches) < 3:
            # b as a float where that is exact, else as the fraction (2^-200 off the threshold)
            mismatches.append({"A": [float(ax), float(ay)], "b": float(b) if Fraction(float(b)) == b else str(b),
                               "condition": got, "nonempty": truth})
    # A = 0: b = lam^2 r_o^2 - 2||v||^2 at p = p_o (sympy), so both signs occur.
    m = derive_model()
    s = SYM
    b0 = sp.expand(m.b.subs({s.px: s.ox, s.py: s.oy}))
    b0_ok = is_identity(b0, s.lam**2 * s.r**2 - 2 * (s.vx**2 + s.vy**2))
    checked = len(states)
    a0_ok = bool(cond(Fraction(-1), Fraction(0), q["u_max"])) and not bool(cond(Fraction(1), Fraction(0), q["u_max"]))
    ok = bool(lemma and not mismatches and b0_ok and a0_ok)
    return Claim(
        id=PROP_II4_ID, kind="proof",
        statement="for A(x) != 0, the joint feasible set of (17) is nonempty iff b(x) <= U_max ||A(x)|| "
        "(18); (at A = 0, (18) reads b <= 0: exactly when {u : 0 >= b} is nonempty)",
        verdict="proved" if ok else "refuted", states_checked=checked,
        method="(<=) witness U_max A^T/||A||; (=>) Cauchy-Schwarz via Lagrange's identity (eq-18); exact check of the "
        "test at rational states, at b = U_max ||A|| (1 +- 2^-k) and U_max ||A|| +- 2^-k (k <= 200), and at A = 0",
        evidence=f"both directions from eq-18; the test agrees with the derived criterion at {checked:,} exact states; "
        f"at A = 0, b = lam^2 r_o^2 - 2||v||^2 takes both signs and (18) = [b <= 0] is exact" if ok else
        f"lemma: {lemma}; A = 0: {a0_ok}; mismatches: {mismatches}",
        counterexample=mismatches[0] if mismatches else None,
    )


def prove_remark_II3(params: FilterParams, *, filter_components: Callable[..., Any] = formulas.filter_components,
                     ) -> Claim:
    """Remark II.3: scope of Theorem II.2, the singular case, infeasible states.

    (a) Theorem II.2 concerns only (10) (its proof never uses the bound, see ``thm-II.2``).
    (b) At ``A = 0`` the implemented safeguard returns ``u~``: checked exactly at
    ``p = p_o``; there (10) reads ``0 >= b`` with ``b = lam^2 r_o^2 - 2||v||^2``, so for
    ``||v|| < lam r_o / sqrt 2`` *no* input satisfies (7) there. (c) if the half-space misses
    the ball no ``u`` with ``||u|| <= U_max`` satisfies (10): the (=>) direction of
    Proposition II.4 (also at ``A = 0``).
    """
    q = frac_params(params)
    px, py = q["ox"], q["oy"]
    vx, vy = Fraction(1, 4), Fraction(0)
    ux, uy = Fraction(3), Fraction(4)  # ||u|| = 5: saturated to (3, 4) U/5
    out = filter_components(px, py, vx, vy, ux, uy, Fraction(5), q["lam"], q["u_max"], q["ox"], q["oy"], q["r"],
                            q["eps"])
    sat = formulas.saturate_components(ux, uy, Fraction(5), q["u_max"])
    returns_sat = tuple(out) == tuple(sat)
    _, _, b = formulas.ecbf_coefficients(Fraction(0), Fraction(0), vx, vy, q["lam"], q["r"])
    no_input = b > 0  # 0 * u >= b is false for every u
    ok = bool(returns_sat and no_input and prove_prop_II4(40, np.random.default_rng(0), params).passed)
    return Claim(
        id="remark-II.3", kind="proof",
        statement="Theorem II.2 concerns only the ECBF constraint; A(x) = 0 is handled by the "
        "safeguard; a state whose half-space misses the actuation ball is infeasible for any bounded-input controller",
        verdict="proved" if ok else "refuted", states_checked=1,
        method="exact evaluation of filter_components at p = p_o; b at A = 0 (sympy); Proposition II.4 (=>)",
        evidence=f"at p = p_o the filter returns u~ exactly; there b = {approx(b)} > 0, so no input satisfies (10) "
        "(the safeguard 'handles' A = 0 by returning u~, it cannot satisfy (7)); (=>) of prop-II.4 gives (c)" if ok
        else f"returns u~ at A = 0: {returns_sat}; b > 0 at the slow state: {no_input}",
    )


def impl_feasibility(n: int, rng: np.random.Generator, params: FilterParams, *,
                     margin: Callable[..., Any] = formulas.feasibility_margin,
                     feasible: Callable[..., Any] = is_feasible) -> Claim:
    """``feasibility_margin`` on symbols, and ``is_feasible`` against the exact decision (``A = 0`` included)."""
    na = sp.Symbol("n_A", nonnegative=True)
    sym_ok = is_identity(margin(na, _B, SYM.umax), SYM.umax * na - _B)
    q = frac_params(params)
    P = np.empty((n, 2))
    V = np.empty((n, 2))
    for i in range(n):
        st = rational_state(rng, params, speed=2.0, reach=2.0)
        P[i] = [float(c) for c in st["p"]]
        V[i] = [float(c) for c in st["v"]]
        if i % 10 == 0:
            P[i] = params.obstacle_center  # A = 0
    got = np.asarray(feasible(P, V, params))
    bad: list[dict[str, Any]] = []
    for i in range(n):
        dx, dy = Fraction(P[i, 0]) - q["ox"], Fraction(P[i, 1]) - q["oy"]
        ax, ay, b = formulas.ecbf_coefficients(dx, dy, Fraction(V[i, 0]), Fraction(V[i, 1]), q["lam"], q["r"])
        if bool(got[i]) != _exact_nonempty(ax, ay, b, q["u_max"]) and len(bad) < 3:
            bad.append({"p": P[i].tolist(), "v": V[i].tolist(), "got": bool(got[i])})
    ok = sym_ok and not bad
    return Claim(
        id="impl-feasibility", kind="universal",
        statement="formulas.feasibility_margin is U_max ||A|| - b and is_feasible decides (18) "
        "exactly (A = 0 included)", verdict="confirmed" if ok else "refuted", subject="toolkit", states_checked=n,
        method="implementation on sympy symbols; is_feasible vs exact rational decision",
        evidence=f"margin identical to U_max ||A|| - b; is_feasible exact on {n:,} states ({n // 10 + 1} at A = 0)"
        if ok else f"symbolic margin ok: {sym_ok}; {len(bad)}+ disagreements",
        counterexample=bad[0] if bad else None,
    )


def joint_qp_exact(a: np.ndarray, b: float, ut: np.ndarray, u_max: float) -> np.ndarray | None:
    """The exact solution of (17) for ``||u~|| <= U_max`` (2-D geometry), ``None`` if infeasible.

    If ``u~`` is feasible it is optimal. Otherwise the optimum lies on the line ``A u = b``
    (an optimum strictly inside the half-space would be a local, hence global, minimiser
    over the ball, i.e. ``u~`` itself, which is infeasible), on the chord cut by the ball:
    the chord point nearest the foot ``q`` of ``u~`` on the line.
    """
    na2 = float(a @ a)
    if a @ ut >= b:
        return ut.copy()
    q = ut + (b - a @ ut) / na2 * a
    if q @ q <= u_max * u_max:
        return q
    f0 = b / na2 * a  # the line's point nearest the origin
    half2 = u_max * u_max - f0 @ f0
    if half2 < 0:
        return None
    t = np.array([-a[1], a[0]]) / math.sqrt(na2)
    tau = float(np.clip((q - f0) @ t, -math.sqrt(half2), math.sqrt(half2)))
    return f0 + tau * t


# ipopt is run to tol 1e-12 on the KKT residual; at a nondegenerate solution of this
# strongly convex problem the distance to the optimum is of the order of the residual
# times cond(KKT) (< 1e3 for the ||A|| drawn), so 1e-6 (1 + |u|) leaves two orders of margin.
_NLP_RTOL = 1e-6
# Instances with |b - U_max ||A||| below this are not used to compare feasibility verdicts:
# ipopt's infeasibility detection is a numerical decision, unreliable at the threshold.
_NLP_FEAS_GAP = 1e-3


def nlp17_crosscheck(n: int, rng: np.random.Generator, u_max: float = 2.0, *,
                     closed_form: Callable[..., Any] = formulas.projection_step,
                     exact: Callable[..., np.ndarray | None] = joint_qp_exact) -> Claim:
    """(17) in casadi, solved by ipopt, against ``exact`` and against (14) where (14)'s output is in the ball."""
    w = ca.SX.sym("w", 2)
    q = ca.SX.sym("q", 5)
    prob = {"x": w, "p": q, "f": 0.5 * ca.sumsqr(w - q[3:5]),
            "g": ca.vertcat(q[0] * w[0] + q[1] * w[1] - q[2], ca.sumsqr(w))}
    opts: dict[str, Any] = {"ipopt.print_level": 0, "print_time": False, "ipopt.sb": "yes", "ipopt.tol": 1e-12,
            "error_on_fail": False}
    try:
        with quiet_stdout():
            solver = ca.nlpsol("nlp17", "ipopt", prob, opts)
    except RuntimeError as err:
        raise SolverError(f"casadi could not build the ipopt solver for (17): {err}") from err
    worst = 0.0
    worst_case: dict[str, Any] | None = None
    compared = equal_14 = feas_agree = feas_compared = failures = 0
    for _ in range(n):
        ang = rng.uniform(0, 2 * np.pi)
        na = rng.uniform(0.5, 8.0)
        a = np.array([na * np.cos(ang), na * np.sin(ang)])
        ut = rng.uniform(-1.0, 1.0, size=2) * u_max
        if ut @ ut > u_max * u_max:
            ut = ut * (u_max / math.sqrt(ut @ ut))
        b = float(rng.uniform(-u_max * na, 1.3 * u_max * na))
        want = exact(a, b, ut, u_max)
        # ipopt solves the instance in units of U_max (w = u / U_max: the same problem, scaled so
        # that its tolerances mean the same at every U_max; at U_max = 1e-3 the unscaled one missed
        # the 1e-6 (1 + |u|) tolerance 64x, a review) and the answer is scaled back.
        try:
            with quiet_stdout():
                sol = solver(x0=(ut / u_max).tolist(), p=[a[0], a[1], b / u_max, ut[0] / u_max, ut[1] / u_max],
                             lbg=[0.0, -ca.inf], ubg=[ca.inf, 1.0])
        except RuntimeError as err:
            raise SolverError(f"ipopt failed on (17) with A={a.tolist()}, b={b}: {err}") from err
        status = solver.stats().get("return_status", "")
        success = bool(solver.stats().get("success", False))
        if abs(b - u_max * na) > _NLP_FEAS_GAP * (1 + abs(b)):
            feas_compared += 1
            feas_agree += int(success == (want is not None))
        if want is None or not success:
            if want is not None and not success:
                failures += 1
            continue
        got = np.asarray(sol["x"]).ravel() * u_max
        compared += 1
        # The tolerance in the same units: 1e-6 (1 + |u| / U_max) U_max.
        rel = float(np.max(np.abs(got - want)) / (_NLP_RTOL * (u_max + np.max(np.abs(want)))))
        cf = np.asarray(closed_form(a[0], a[1], b, ut[0], ut[1], 1e-10))
        if cf @ cf <= u_max * u_max:
            equal_14 += 1
            rel = max(rel, float(np.max(np.abs(got - cf)) / (_NLP_RTOL * (u_max + np.max(np.abs(cf))))))
        if rel > worst:
            worst, worst_case = rel, {"A": a.tolist(), "b": b, "u_tilde": ut.tolist(), "ipopt": got.tolist(),
                                      "exact": want.tolist(), "closed_form_14": cf.tolist(), "status": status}
    ok = worst <= 1.0 and feas_agree == feas_compared and failures == 0
    return Claim(
        id="casadi-nlp17", kind="universal",
        statement="(17) built in casadi and solved by ipopt equals the exact geometric solution, "
        "equals (14) whenever (14)'s output is in the ball, and is infeasible exactly when (18) fails",
        verdict="confirmed" if ok else "refuted", subject="toolkit", states_checked=compared,
        method="casadi nlpsol('ipopt'), ||u||^2 <= U_max^2, random seeded instances",
        worst_margin=1.0 - worst,
        evidence=f"worst error {worst:.3g} x tolerance 1e-6 (U_max + |u|) on {compared:,} feasible instances "
        f"({equal_14} with (14) in the ball); feasibility verdicts agree with (18) on {feas_agree}/{feas_compared}; "
        f"{failures} solver failures on feasible instances",
        counterexample=None if ok else worst_case,
        details={"compared": compared, "equal_to_14": equal_14, "feasibility_compared": feas_compared,
                 "feasibility_agree": feas_agree, "solver_failures": failures},
    )


def feasibility_claims(ctx: CheckContext) -> list[Claim]:
    """Every claim row of this module."""
    n = 200 if ctx.quick else 2000
    m = 60 if ctx.quick else 300
    return [prove_thm_II2(n, ctx.rng("thm-II.2"), ctx.params), prove_remark_II3(ctx.params), prove_eq18(),
            prove_prop_II4(n, ctx.rng("prop-II.4"), ctx.params), impl_feasibility(n, ctx.rng("impl-feas"), ctx.params),
            nlp17_crosscheck(m, ctx.rng("casadi-nlp17"), ctx.params.u_max)]


@register_check("proofs-feasibility", order=140)
def check_feasibility(ctx: CheckContext) -> list[Claim]:
    """Theorem II.2, Remark II.3, Proposition II.4 and (18); (17) by ipopt."""
    return feasibility_claims(ctx)


if __name__ == "__main__":
    print_rows(feasibility_claims(CheckContext(quick=True)))
