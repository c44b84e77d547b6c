"""Safety and invariance: Theorem IV.1, Remark II.5, Remark IV.2; the corrected statements.

Run ``.venv/bin/python -m cbfverify.proofs.invariance`` to print the claim rows.

The proof of Theorem IV.1 sets ``z = hdot + lam h`` and gets ``z(t) >= e^{-lam t} z(0)``;
its last step ("with ``h(0) >= 0`` this implies ``h(t) >= 0``") needs ``z(0) >= 0``, which is
not among the hypotheses. While the constraint is active (``A u* = b``) the closed loop obeys
``zdot + lam z = 0`` exactly, so ``h(t) = e^{-lam t} (h(0) + z(0) t)``, negative for
``t > -h(0)/z(0)`` when ``z(0) < 0``.

* ``thm-IV.1`` / ``remark-II.5``: refuted by a continuous-time closed-loop counterexample
  satisfying every hypothesis (filter (13)-(14) applied continuously via the reference filter
  on the current state, ``A != 0`` along the integrated trajectory with margin, ``h(0) >= 0``),
  integrated by DOP853 at ``rtol = atol = 1e-12`` with an event at ``h = 0`` and re-integrated
  at ``1e-13``.
* ``thm-IV.1-corrected`` / ``remark-II.5-corrected``: with ``hdot(0) + lam h(0) >= 0`` added
  (the initial state in the second-order safe set ``S2``), ``h(t) >= 0``: proved by the
  comparison lemma applied twice (sympy identities), confirmed by integrating trajectories
  started in ``S2``.
* ``remark-IV.2-sampled``: an exact state, in ``S2``, where ``A u* >= b`` holds at the sample
  but the zero-order-hold trajectory ``p + v t + u* t^2/2`` has ``h < 0`` inside the first
  step (exact minimisation of the quartic ``h`` over ``[0, dt]``).
* ``remark-IV.2``: the attribution "primary source of the residual collision rate" needs the
  Monte Carlo study: inconclusive here.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass
from fractions import Fraction
from typing import Any

import numpy as np
import sympy as sp
from cbfverify.proofs._common import SYM, approx, derive_model, frac_params, is_identity, print_rows
from cbfverify.proofs.feasibility import joint_qp_exact
from scipy.integrate import solve_ivp

from cbfverify import formulas
from cbfverify.claims import Claim, Verdict
from cbfverify.errors import InvalidArgument, SolverError
from cbfverify.filters import scalar_filter
from cbfverify.params import FilterParams
from cbfverify.verify import CheckContext, register_check

__all__ = [
    "Trajectory",
    "closed_loop",
    "find_counterexample",
    "invariance_claims",
    "prove_comparison_lemma",
    "prove_remark_IV2",
    "prove_remark_IV2_sampled",
    "prove_thm_IV1",
    "prove_thm_IV1_corrected",
    "refutes",
]

#: h must go at least this far below zero for a crossing to count (far above integration error ~1e-10).
H_CROSS = 1e-3
#: Margin on hypothesis (ii): min ||p - p_o|| along the trajectory must exceed this fraction of r_o
#: (and ||A||^2 must exceed 10 eps, so that the safeguard (16) never fires and the filter is (13)-(14)).
A_MARGIN = 1e-2
#: Integration tolerances (rtol = atol) of the counterexample and of its confirmation.
TOL_FIRST, TOL_CONFIRM = 1e-12, 1e-13
#: Crossing times / minima at the two tolerances must agree this well: the local error per unit
#: time at 1e-12 is ~1e-12; over a few seconds with a Lipschitz constant O(10), < 1e-8.
AGREE = 1e-7
#: Radau at 1e-10 against DOP853 at 1e-12: its global error is ~1e-9 here; 1e-6 is a wide margin.
AGREE_RADAU = 1e-6


def _nominal(spec: dict[str, Any]) -> Callable[[np.ndarray], tuple[float, float]]:
    """The nominal controller of a counterexample: ``pd`` (eq. (6)) or ``constant``."""
    if spec.get("kind") == "pd":
        gx, gy = (float(c) for c in spec["goal"])
        kp, kd = float(spec["kp"]), float(spec["kd"])
        return lambda x: formulas.nominal_pd_components(x[0], x[1], x[2], x[3], gx, gy, kp, kd)
    if spec.get("kind") == "constant":
        ux, uy = (float(c) for c in spec["u"])
        return lambda x: (ux, uy)
    raise InvalidArgument(f"u_nom={spec!r} must be {{'kind': 'pd', ...}} or {{'kind': 'constant', ...}}")


@dataclass(frozen=True)
class Trajectory:
    """One integrated closed-loop trajectory and the quantities the claims need."""

    t_cross: float | None  # first time h = 0 downwards (None: no crossing)
    min_h: float
    t_min_h: float
    min_dist: float  # min ||p - p_o||
    min_a2: float  # min ||A||^2
    min_residual: float  # min over the grid of A u* - b (theorem II.2 along the trajectory)
    active_until_cross: bool  # A u~ < b on the whole grid up to the crossing
    h_end: float  # h at the horizon
    z_end: float  # hdot + lam h at the horizon
    nfev: int

    def to_dict(self) -> dict[str, Any]:
        """JSON-ready evidence."""
        return {k: getattr(self, k) for k in self.__dataclass_fields__}


def closed_loop(p: Any, v: Any, u_nom: dict[str, Any], params: FilterParams, horizon: float, *,
                tol: float = TOL_FIRST, filt: Callable[..., tuple[float, float]] | None = None,
                grid: int = 20001, method: str = "DOP853") -> Trajectory:
    """Integrate (1) under ``u = filter(x, u_nom(x))`` applied continuously (DOP853 unless ``method`` says).

    ``filt`` is the filter under test, ``f(px, py, vx, vy, ux, uy) -> (ux, uy)``; by default
    the reference (:func:`cbfverify.scalar_filter`). The minima are taken on the dense
    output at ``grid`` points plus the event times.
    """
    f = scalar_filter(params) if filt is None else filt
    nom = _nominal(u_nom)
    ox, oy = params.obstacle_center
    r2 = params.obstacle_radius**2

    def rhs(t: float, x: np.ndarray) -> list[float]:
        un = nom(x)
        ux, uy = f(float(x[0]), float(x[1]), float(x[2]), float(x[3]), float(un[0]), float(un[1]))
        return [x[2], x[3], ux, uy]

    def h_event(t: float, x: np.ndarray) -> float:
        return (x[0] - ox) ** 2 + (x[1] - oy) ** 2 - r2

    h_event.direction = -1  # type: ignore[attr-defined]
    x0 = [float(p[0]), float(p[1]), float(v[0]), float(v[1])]
    try:
        sol = solve_ivp(rhs, (0.0, float(horizon)), x0, method=method, rtol=tol, atol=tol, events=h_event,
                        dense_output=True)
    except (ValueError, RuntimeError) as err:
        raise SolverError(f"solve_ivp failed from p={p!r}, v={v!r}: {err}") from err
    if sol.status != 0:
        raise SolverError(f"solve_ivp did not reach the horizon from p={p!r}, v={v!r}: {sol.message}")
    tev = sol.t_events[0]
    tt = np.union1d(np.linspace(0.0, float(horizon), grid), tev)
    X = sol.sol(tt)
    d2 = (X[0] - ox) ** 2 + (X[1] - oy) ** 2
    h = d2 - r2
    k = int(np.argmin(h))
    lam, r = params.lam, params.obstacle_radius
    res = np.empty(len(tt))
    act = np.empty(len(tt), dtype=bool)
    for i in range(len(tt)):
        x = X[:, i]
        dx, dy = x[0] - ox, x[1] - oy
        ax, ay, b = formulas.ecbf_coefficients(dx, dy, x[2], x[3], lam, r)
        un = nom(x)
        n = math.hypot(un[0], un[1])
        sx, sy = formulas.saturate_components(un[0], un[1], n, params.u_max)
        u = f(x[0], x[1], x[2], x[3], un[0], un[1])
        res[i] = ax * u[0] + ay * u[1] - b
        act[i] = ax * sx + ay * sy < b
    t_cross = float(tev[0]) if len(tev) else None
    xe = X[:, -1]
    h_end = float(h[-1])
    z_end = float(2 * ((xe[0] - ox) * xe[2] + (xe[1] - oy) * xe[3]) + lam * h_end)
    upto = tt <= (t_cross if t_cross is not None else -1.0)
    return Trajectory(
        t_cross=t_cross, min_h=float(h[k]), t_min_h=float(tt[k]), min_dist=float(np.sqrt(d2.min())),
        min_a2=float(4 * d2.min()), min_residual=float(res.min()),
        active_until_cross=bool(upto.any() and act[upto].all()), h_end=h_end, z_end=z_end, nfev=int(sol.nfev),
    )


def refutes(cex: dict[str, Any], *, tol: float = TOL_FIRST, filt: Callable[..., tuple[float, float]] | None = None,
            method: str = "DOP853") -> tuple[bool, Trajectory]:
    """Whether ``cex`` (report format) refutes Theorem IV.1: every hypothesis holds and ``h`` crosses clearly.

    Hypotheses checked: (iii) ``h(x(0)) >= 0`` exactly (rational arithmetic on the floats);
    (ii) on ``[0, horizon]``: ``min ||p - p_o|| > A_MARGIN r_o`` and ``min ||A||^2 > 10 eps``
    along the integrated trajectory (so (16) is (14) throughout); (ii) on ``[horizon, oo)``:
    the state at the horizon is in S2 with margin (``h, hdot + lam h > H_CROSS``), so by
    ``thm-IV.1-corrected`` ``h >= 0`` and hence ``||p - p_o|| >= r_o > 0`` forever after;
    (i) by construction (the filter is evaluated on the current state inside the right-hand
    side). Conclusion violated: ``min h < -H_CROSS``.
    """
    prm = FilterParams.from_dict(cex["params"])
    tr = closed_loop(cex["p"], cex["v"], cex["u_nom"], prm, cex["horizon"], tol=tol, filt=filt, method=method)
    ox, oy = (Fraction(c) for c in prm.obstacle_center)
    h0 = (Fraction(cex["p"][0]) - ox) ** 2 + (Fraction(cex["p"][1]) - oy) ** 2 - Fraction(prm.obstacle_radius) ** 2
    ok_iii = h0 >= 0
    ok_ii = (tr.min_dist > A_MARGIN * prm.obstacle_radius and tr.min_a2 > 10 * prm.eps
             and tr.h_end > H_CROSS and tr.z_end > H_CROSS)
    return bool(ok_iii and ok_ii and tr.min_h < -H_CROSS), tr


def _candidates(params: FilterParams) -> list[dict[str, Any]]:
    """Initial states tried, in order, scaled to the obstacle: just outside, moving inward with ``z(0) < 0``."""
    ox, oy = params.obstacle_center
    r = params.obstacle_radius
    out = []
    for (px, py), (vx, vy) in (((-1.05, 0.1), (0.3, 0.0)), ((-1.05, 0.0), (0.2, 0.0)), ((-1.1, 0.2), (0.8, 0.0)),
                               ((-1.02, 0.3), (0.6, -0.1)), ((-1.2, 0.1), (1.5, 0.0))):
        out.append({
            "p": [ox + r * px, oy + r * py], "v": [r * params.lam * vx, r * params.lam * vy],
            "u_nom": {"kind": "pd", "goal": [ox + 5.0 * r, oy], "kp": 1.0, "kd": 0.5},
            "params": params.to_dict(), "horizon": 10.0,
        })
    return out


def find_counterexample(params: FilterParams) -> tuple[dict[str, Any], Trajectory] | None:
    """The first candidate that refutes Theorem IV.1 for ``params`` (``None`` if none does)."""
    for cex in _candidates(params):
        ok, tr = refutes(cex)
        if ok:
            return cex, tr
    return None


def _recheck(claim: Claim) -> bool:
    """Re-integrate the stored counterexample and report whether it still refutes."""
    return refutes(claim.counterexample or {})[0]


def _z0(cex: dict[str, Any]) -> tuple[float, float, float]:
    prm = FilterParams.from_dict(cex["params"])
    d = np.asarray(cex["p"], float) - np.asarray(prm.obstacle_center)
    v = np.asarray(cex["v"], float)
    h0 = float(d @ d - prm.obstacle_radius**2)
    hd0 = float(2 * d @ v)
    return h0, hd0, hd0 + prm.lam * h0


def prove_thm_IV1(params: FilterParams, *, cex: dict[str, Any] | None = None,
                  filt: Callable[..., tuple[float, float]] | None = None, radau: bool = False) -> list[Claim]:
    """Theorem IV.1 and Remark II.5 as stated: refuted by an integrated counterexample (if one is confirmed).

    ``cex`` is the counterexample under test (found by :func:`find_counterexample` by default);
    ``filt`` the filter applied (reference by default). Confirmation: the crossing is clear
    (``min h < -1e-3``), hypotheses (ii)-(iii) hold with margin, and re-integration at
    ``1e-13`` agrees on the crossing time and minimum within ``AGREE``; the crossing time is
    also compared with the analytic ``-h(0)/z(0)`` where the constraint was active throughout.
    With ``radau``, a third integration by an implicit method (Radau IIA, ``1e-10``) must agree
    within ``AGREE_RADAU``: the verdict then does not rest on one integrator.
    """
    found = find_counterexample(params) if cex is None else (cex, None)
    statement_thm = ("under (i) u = u* from (13)-(14) applied continuously, (ii) A(x(t)) != 0 for all t >= 0, "
                     "(iii) h(x(0)) >= 0, the safe set S = {h >= 0} is forward invariant")
    statement_rem = ("the ECBF condition A u >= b is sufficient for forward invariance of S = {h >= 0}, provided "
                     "h(x(0)) >= 0 and the control is applied continuously")
    if found is None:
        ev = "no candidate counterexample confirmed for these parameters; the proof's gap (z(0) >= 0 unused) remains"
        return [Claim(id="thm-IV.1", kind="universal",
                      statement=statement_thm, verdict="inconclusive", method="closed-loop search",
                      evidence=ev),
                Claim(id="remark-II.5", kind="universal",
                      statement=statement_rem, verdict="inconclusive", method="closed-loop search",
                      evidence=ev)]
    c = found[0]
    ok1, tr1 = refutes(c, tol=TOL_FIRST, filt=filt)
    ok2, tr2 = refutes(c, tol=TOL_CONFIRM, filt=filt)
    agree = (tr1.t_cross is not None and tr2.t_cross is not None and abs(tr1.t_cross - tr2.t_cross) <= AGREE
             and abs(tr1.min_h - tr2.min_h) <= AGREE)
    radau_info: dict[str, Any] | None = None
    if radau:
        ok3, tr3 = refutes(c, tol=1e-10, filt=filt, method="Radau")
        agree3 = (tr3.t_cross is not None and abs(tr3.t_cross - (tr1.t_cross or 0.0)) <= AGREE_RADAU
                  and abs(tr3.min_h - tr1.min_h) <= AGREE_RADAU)
        radau_info = {"refutes": ok3, "t_cross": tr3.t_cross, "min_h": tr3.min_h, "agrees": agree3}
        agree = agree and ok3 and agree3
    h0, hd0, z0 = _z0(c)
    predicted = -h0 / z0 if z0 < 0 else None
    confirmed = bool(ok1 and ok2 and agree)
    cex_out = {**c, "evidence": {"t_cross": tr1.t_cross, "min_h": tr1.min_h, "t_min_h": tr1.t_min_h,
                                 "min_dist_to_center": tr1.min_dist, "min_A_norm2": tr1.min_a2,
                                 "h0": h0, "hdot0": hd0, "z0": z0, "t_cross_analytic_if_active": predicted,
                                 "active_until_cross": tr1.active_until_cross,
                                 "min_A_u_minus_b": tr1.min_residual,
                                 "t_cross_at_1e-13": tr2.t_cross, "min_h_at_1e-13": tr2.min_h,
                                 "h_end": tr1.h_end, "z_end": tr1.z_end, "radau_1e-10": radau_info}}
    method = ("scipy solve_ivp DOP853 rtol=atol=1e-12, event h = 0, reference filter in the right-hand side; "
              "re-integrated at 1e-13" + (" and by Radau at 1e-10" if radau else ""))
    if not confirmed:
        ev = f"candidate not confirmed (1e-12: {ok1}, 1e-13: {ok2}, agree: {agree})"
        return [Claim(id="thm-IV.1", kind="universal",
                      statement=statement_thm, verdict="inconclusive", method=method, evidence=ev,
                      details={"candidate": cex_out}),
                Claim(id="remark-II.5", kind="universal",
                      statement=statement_rem, verdict="inconclusive", method=method, evidence=ev)]
    ev = (f"from p = {c['p']}, v = {c['v']} (h(0) = {h0:.4g} >= 0, z(0) = hdot + lam h = {z0:.4g} < 0), PD to "
          f"{c['u_nom']['goal']}: h = 0 at t = {tr1.t_cross:.6f} s (analytic -h0/z0 = "
          f"{predicted if predicted is None else round(predicted, 6)}), min h = {tr1.min_h:.4g}, "
          f"min ||p - p_o|| = {tr1.min_dist:.3g} > 0, back in S2 at t = {c['horizon']:g} s (so A != 0 for all t); the "
          "proof's last step needs z(0) >= 0")
    return [
        Claim(id="thm-IV.1", kind="universal",
              statement=statement_thm, verdict="refuted", method=method, states_checked=1,
              evidence=ev, counterexample=cex_out, worst_margin=tr1.min_h, recheck=_recheck),
        Claim(id="remark-II.5", kind="universal",
              statement=statement_rem, verdict="refuted", method=method, states_checked=1,
              evidence=f"same counterexample: A u* >= b holds along it (min A u* - b = {tr1.min_residual:.3g}, "
              f"rounding level) and h(0) >= 0, yet min h = {tr1.min_h:.4g}", counterexample=cex_out,
              worst_margin=tr1.min_h, recheck=_recheck),
    ]


def prove_comparison_lemma(ecbf_identity: sp.Expr | None = None) -> dict[str, Any]:
    """The symbolic core of the corrected theorem.

    1. ``z = hdot + lam h`` (derived); its Lie derivative along (1) satisfies
       ``zdot + lam z == hddot + 2 lam hdot + lam^2 h == A u - b`` (``ecbf_identity`` is the
       right side under test).
    2. For any differentiable ``y`` and ``w = y' + lam y``: ``(e^{lam t} y)' = e^{lam t} w``, so
       ``w >= 0`` gives ``e^{lam t} y(t) >= y(0)``: ``y(t) >= e^{-lam t} y(0)``.
    3. Applied to ``y = z`` (``w = A u - b >= 0``) and then to ``y = h`` (``w = z >= 0``).
    4. Sharpness: with ``w = 0`` (constraint active), dsolve gives
       ``h(t) = e^{-lam t} (h(0) + z(0) t)``: negative for ``t > -h(0)/z(0)`` when ``z(0) < 0``.
    """
    m = derive_model()
    s = SYM
    z = m.hdot + s.lam * m.h
    zdot = sp.expand((sp.Matrix([z]).jacobian(s.x) * m.f)[0])
    rhs = (m.A * s.u)[0] - m.b if ecbf_identity is None else ecbf_identity
    step1 = is_identity(zdot + s.lam * z, rhs) and is_identity(rhs, m.ecbf)
    t = sp.Symbol("t", real=True)
    y = sp.Function("y")
    step2 = is_identity(sp.diff(sp.exp(s.lam * t) * y(t), t), sp.exp(s.lam * t) * (y(t).diff(t) + s.lam * y(t)))
    h0, z0 = sp.symbols("h_0 z_0", real=True)
    hf, zf = sp.Function("h"), sp.Function("z")
    zs = sp.dsolve(sp.Eq(zf(t).diff(t) + s.lam * zf(t), 0), zf(t), ics={zf(0): z0}).rhs
    hs = sp.dsolve(sp.Eq(hf(t).diff(t) + s.lam * hf(t), zs), hf(t), ics={hf(0): h0}).rhs
    sharp = is_identity(hs, sp.exp(-s.lam * t) * (h0 + z0 * t))
    return {"step1": step1, "step2": step2, "sharp": sharp, "zdot_plus_lam_z": str(sp.factor(zdot + s.lam * z)),
            "h_active": str(hs)}


def _s2_states(n: int, rng: np.random.Generator, params: FilterParams) -> list[dict[str, Any]]:
    """``n`` initial states in S2 (h >= 0, hdot + lam h >= 0), near the obstacle, with PD nominals."""
    ox, oy = params.obstacle_center
    r, lam = params.obstacle_radius, params.lam
    out: list[dict[str, Any]] = []
    while len(out) < n:
        ang = rng.uniform(0, 2 * np.pi)
        # Half the states start on the boundary h = 0, where the bound is tightest.
        rad = r if len(out) % 2 == 0 else r * (1.0 + rng.uniform(0.0, 0.3))
        d = np.array([rad * np.cos(ang), rad * np.sin(ang)])
        v = rng.uniform(-2.0, 2.0, size=2)
        h = d @ d - r * r
        if 2 * d @ v + lam * h < 0:
            continue
        goal = -d / np.linalg.norm(d) * r * rng.uniform(2.0, 5.0) + np.array([ox, oy])  # behind the obstacle
        out.append({"p": [ox + d[0], oy + d[1]], "v": v.tolist(),
                    "u_nom": {"kind": "pd", "goal": goal.tolist(), "kp": 1.0, "kd": 0.5},
                    "params": params.to_dict(), "horizon": 6.0})
    return out


# Trajectories from S2 may touch h = 0 (the constraint can hold h at the boundary): a
# genuine violation must exceed integration error, bounded by ~1e-9 at rtol = atol = 1e-10
# over 6 s; 1e-7 is two orders above that and four below the counterexample's dip.
_S2_TOL = 1e-7


def prove_thm_IV1_corrected(n: int, rng: np.random.Generator, params: FilterParams, *,
                            ecbf_identity: sp.Expr | None = None, filt: Callable[..., tuple[float, float]] | None = None
                            ) -> list[Claim]:
    """``thm-IV.1-corrected`` and ``remark-II.5-corrected``: symbolic proof, plus ``n`` trajectories from S2."""
    lemma = prove_comparison_lemma(ecbf_identity)
    symbolic = bool(lemma["step1"] and lemma["step2"] and lemma["sharp"])
    worst = math.inf
    worst_state: dict[str, Any] | None = None
    nfev = 0
    for st in _s2_states(n, rng, params):
        tr = closed_loop(st["p"], st["v"], st["u_nom"], params, st["horizon"], tol=1e-10, filt=filt, grid=4001)
        nfev += tr.nfev
        if tr.min_h < worst:
            worst, worst_state = tr.min_h, {**st, "min_h": tr.min_h, "t_min_h": tr.t_min_h}
    numeric = worst >= -_S2_TOL
    ok = symbolic and numeric
    proof = ("z = hdot + lam h has zdot + lam z = A u - b >= 0 (sympy identity; Theorem II.2); (e^{lam t} y)' = "
             "e^{lam t}(y' + lam y) gives z(t) >= e^{-lam t} z(0) >= 0, then h(t) >= e^{-lam t} h(0) >= 0; sharp: "
             "with A u = b, h(t) = e^{-lam t}(h(0) + z(0) t)")
    if ok:
        ev = f"{proof}. Numerically: {n} trajectories from S2 (DOP853 1e-10), min h = {worst:.3g} >= -{_S2_TOL:g}"
    elif symbolic:
        # The mathematics holds; the integrated closed loop contradicts it: the filter integrated
        # is not the one proved about (or the integration failed). Not a finding about the paper.
        ev = (f"symbolic proof holds, but a trajectory from S2 under the integrated filter reaches min h = "
              f"{worst:.3g} < -{_S2_TOL:g}: the filter does not satisfy the theorem's hypothesis (i)")
    else:
        ev = f"symbolic steps fail: {lemma}; numeric min h from S2 = {worst:.3g}"
    corr = ("under (i), (ii) and (iii) of Theorem IV.1 and additionally (iv) hdot(x(0)) + lam h(x(0)) >= 0 (x(0) in "
            "the second-order safe set S2), h(x(t)) >= 0 for all t >= 0 (S2 is forward invariant; (ii) then holds "
            "automatically since ||p - p_o|| >= r_o > 0)")
    corr_rem = ("a continuously applied input with A u >= b renders S2 = {h >= 0, hdot + lam h >= 0} forward "
                "invariant; h(x(0)) >= 0 alone is not enough")
    details = {"lemma": lemma, "worst_trajectory": worst_state, "nfev": nfev}
    verdict: Verdict = "proved" if ok else ("inconclusive" if symbolic else "refuted")
    method = "sympy: Lie derivative of z, comparison lemma identities, dsolve; DOP853 trajectories from S2"
    return [Claim(id="thm-IV.1-corrected", kind="proof",
                  statement=corr, verdict=verdict, method=method, states_checked=n,
                  evidence=ev, worst_margin=worst, details=details,
                  counterexample=None if ok else worst_state),
            Claim(id="remark-II.5-corrected", kind="proof",
                  statement=corr_rem, verdict=verdict, method=method, states_checked=n,
                  evidence="the proof of thm-IV.1-corrected uses only A u >= b along the trajectory" if ok else ev,
                  worst_margin=worst)]


def _intersample_witness(params: FilterParams) -> dict[str, Fraction]:
    """An exact state in S2 on the boundary with tangential velocity and the constraint active.

    ``p - p_o = (-r_o, 0)``, ``v = (0, w)``: ``h = hdot = 0``. ``u = (w^2/r_o, -U_max/2)``
    gives ``(p - p_o)^T u = -||v||^2``, i.e. ``A u = b`` (continuous time: ``hddot = 0``), and
    ``v^T u < 0``: under the hold ``h(t) = t^3 (v^T u + ||u||^2 t / 4)`` dips below zero.
    """
    q = frac_params(params)
    w = Fraction(1)
    while w * w > q["u_max"] * q["r"] / 2:
        w /= 2
    return {"px": q["ox"] - q["r"], "py": q["oy"], "vx": Fraction(0), "vy": w,
            "ux": w * w / q["r"], "uy": -q["u_max"] / 2}


def _zoh_min(d: tuple[Any, Any], v: tuple[Any, Any], u: tuple[Any, Any], r: Any, dt: Any) -> tuple[Any, Any, Any]:
    """Exact minimum of ``h(p + v t + u t^2/2)`` over ``[0, dt]``: critical points are exact real roots."""
    t = sp.Symbol("t", real=True)
    px = d[0] + v[0] * t + u[0] * t**2 / 2
    py = d[1] + v[1] * t + u[1] * t**2 / 2
    h = sp.expand(px**2 + py**2 - r**2)
    poly = sp.Poly(h, t)
    cands = [sp.Integer(0), dt] + [c for c in sp.real_roots(poly.diff(t)) if 0 <= c <= dt]
    vals = [(poly.eval(c), c) for c in cands]
    hmin, tmin = min(vals, key=lambda p: sp.N(p[0], 50))
    return hmin, tmin, h


def prove_remark_IV2_sampled(params: FilterParams, dt: Fraction = Fraction(1, 100), *,
                             filter_components: Callable[..., Any] = formulas.filter_components,
                             witness: dict[str, Fraction] | None = None) -> Claim:
    """Remark IV.2's sampled-data statement, by an exact witness.

    At the witness (:func:`_intersample_witness`, in S2) the filter (run exactly) returns
    ``u*`` with ``A u* >= b``; the held input gives the quartic ``h(t)``, minimised exactly
    over ``[0, dt]`` (real roots of ``h'``, sympy): the minimum is negative. At this state the
    QP (15) has the same solution (eq-15), and so has the joint problem (17) since
    ``||u*|| <= U_max``: a QP filter at the same rate dips identically.
    """
    q = frac_params(params)
    wv = _intersample_witness(params) if witness is None else witness
    dx, dy = wv["px"] - q["ox"], wv["py"] - q["oy"]
    n2 = wv["ux"] ** 2 + wv["uy"] ** 2
    norm = sp.sqrt(sp.Rational(n2.numerator, n2.denominator))
    out = filter_components(wv["px"], wv["py"], wv["vx"], wv["vy"], wv["ux"], wv["uy"], norm, q["lam"], q["u_max"],
                            q["ox"], q["oy"], q["r"], q["eps"])
    us = tuple(sp.nsimplify(c) for c in out)
    ax, ay, b = formulas.ecbf_coefficients(dx, dy, wv["vx"], wv["vy"], q["lam"], q["r"])
    holds = bool(sp.Rational(ax) * us[0] + sp.Rational(ay) * us[1] - sp.Rational(b) >= 0)
    h0 = dx * dx + dy * dy - q["r"] ** 2
    z0 = 2 * (dx * wv["vx"] + dy * wv["vy"]) + q["lam"] * h0
    R = sp.Rational
    hmin, tmin, hpoly = _zoh_min((R(dx), R(dy)), (R(wv["vx"]), R(wv["vy"])), us, R(q["r"]), R(dt))
    dips = bool(hmin < 0)
    in_ball = bool(us[0] ** 2 + us[1] ** 2 <= R(q["u_max"]) ** 2)
    j = joint_qp_exact(np.array([float(ax), float(ay)]), float(b),
                       np.array([float(us[0]), float(us[1])]), params.u_max)
    qp_same = j is not None and bool(np.allclose(j, [float(us[0]), float(us[1])], rtol=0, atol=1e-15))
    ok = bool(holds and dips and h0 >= 0 and z0 >= 0)
    return Claim(
        id="remark-IV.2-sampled", kind="existence",
        statement="under a zero-order hold h can dip below zero between samples although "
        "A(x) u* >= b(x) held at the preceding sample", verdict="proved" if ok else "refuted", states_checked=1,
        method="exact: filter_components on rationals; the ZOH quartic h(t) minimised over [0, dt] via exact real "
        "roots of h'(t) (sympy)",
        evidence=f"at p - p_o = ({approx(dx)}, {approx(dy)}), v = ({approx(wv['vx'])}, {approx(wv['vy'])}) (h = 0, "
        f"hdot + lam h = 0: in S2), u* = ({approx(us[0])}, {approx(us[1])}) with A u* = b; min over "
        f"[0, {approx(dt)}]"
        f" of h = {approx(sp.N(hmin, 30), '.6g')} < 0 at t = {approx(sp.N(tmin, 30), '.4g')}; "
        "(15) and (17) give the same u*"
        if ok else f"A u* >= b: {holds}; dips: {dips}; h0 >= 0: {h0 >= 0}",
        counterexample=None if ok else {"h_min": str(hmin)},
        details={"h_of_t": str(hpoly), "h_min_exact": str(hmin), "t_min": str(tmin), "u_star_in_ball": in_ball,
                 "joint_qp_same": qp_same, "dt": float(dt),
                 "state": {"p": [float(wv["px"]), float(wv["py"])], "v": [float(wv["vx"]), float(wv["vy"])],
                           "u_nom": [float(wv["ux"]), float(wv["uy"])], "params": params.to_dict()}},
    )


def prove_remark_IV2(sampled: Claim, thm: Claim) -> Claim:
    """Remark IV.2 as a whole: the attribution to the discretization gap is not decidable here."""
    return Claim(
        id="remark-IV.2", kind="reproduction",
        statement="the discretization gap (h dipping between samples although A u* >= b held at "
        "the samples), not a failure of the projection, is the primary source of the residual collision rate of "
        "Section V; shared with QP-based filters at the same rate",
        verdict="inconclusive", method="decomposed: remark-IV.2-sampled (proved here); the attribution needs the "
        "per-trial Monte Carlo classification (not done by the paper; check montecarlo decides it)",
        evidence=f"the sampled-data mechanism is {sampled.verdict} (remark-IV.2-sampled); 'primary source' is an "
        f"empirical attribution this module cannot decide; note thm-IV.1 is {thm.verdict}: a continuous-time failure "
        "from states with hdot + lam h < 0 exists too, a third cause the remark does not list",
        details={"sub_rows": ["remark-IV.2-sampled"], "related": ["thm-IV.1", "thm-IV.1-corrected"],
                 # The attribution part of this row is the Monte Carlo check's (same id, combined).
                 "needs": ["montecarlo"]},
    )


def invariance_claims(ctx: CheckContext) -> list[Claim]:
    """Every claim row of this module."""
    thm = prove_thm_IV1(ctx.params, radau=not ctx.quick)
    corr = prove_thm_IV1_corrected(4 if ctx.quick else 20, ctx.rng("thm-IV.1-corrected"), ctx.params)
    sampled = prove_remark_IV2_sampled(ctx.params)
    return [*thm, *corr, sampled, prove_remark_IV2(sampled, thm[0])]


@register_check("proofs-invariance", order=150, needs=("montecarlo",))
def check_invariance(ctx: CheckContext) -> list[Claim]:
    """Theorem IV.1, Remarks II.5 and IV.2, and the corrected statements."""
    return invariance_claims(ctx)


if __name__ == "__main__":
    print_rows(invariance_claims(CheckContext(quick=True)))
