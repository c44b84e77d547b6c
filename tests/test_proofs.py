"""The proofs of proofs/: each runs, gives its verdict, and fails when fed a broken expression."""

from __future__ import annotations

import json
import subprocess
import sys
from fractions import Fraction

import numpy as np
import pytest
import sympy as sp
from cbfverify.proofs import cost, ecbf, feasibility, invariance, kkt, model
from cbfverify.proofs import filter as pfilter
from cbfverify.proofs._common import PAPER, SYM

from cbfverify import formulas
from cbfverify.claims import PASSING
from cbfverify.model import barrier
from cbfverify.params import FilterParams
from cbfverify.verify import CheckContext, registered_checks
from tests.tolerances import TOL

PRM = FilterParams()
S = SYM


def rng(seed: int = 1) -> np.random.Generator:
    return np.random.default_rng(seed)


# ---- registration and entry points --------------------------------------------------------------


def test_every_proof_module_is_registered_in_order():
    names = {s.name: s.order for s in registered_checks()}
    for n in ("model", "ecbf", "filter", "kkt", "feasibility", "invariance", "cost"):
        assert 100 <= names[f"proofs-{n}"] <= 199


def test_module_entry_point_prints_rows():
    out = subprocess.run([sys.executable, "-m", "cbfverify.proofs.cost"], capture_output=True, text=True, check=True,
                         cwd=str(__import__("pathlib").Path(__file__).resolve().parents[1]))
    assert "claim-bounded-flops" in out.stdout


# ---- model ----------------------------------------------------------------------------------------


def test_eq5_and_broken_barrier():
    assert model.prove_eq5().verdict == "proved"
    d2 = (S.px - S.ox) ** 2 + (S.py - S.oy) ** 2
    assert model.prove_eq5(d2 - 2 * S.r**2).verdict == "refuted"


def test_eq6_and_broken_pd():
    assert model.prove_eq6().verdict == "proved"

    def wrong_damping(px, py, vx, vy, gx, gy, kp, kd):
        return -kp * (px - gx) + kd * vx, -kp * (py - gy) + kd * vy

    assert model.prove_eq6(wrong_damping).verdict == "refuted"


def test_eq8_and_broken():
    assert model.prove_eq8().verdict == "proved"
    assert model.prove_eq8(2 * PAPER.hdot()).verdict == "refuted"


def test_eq9_and_broken():
    assert model.prove_eq9().verdict == "proved"
    broken = 2 * (S.vx**2 + S.vy**2) - 2 * (S.d.T * S.u)[0]  # sign of the u term flipped
    assert model.prove_eq9(broken).verdict == "refuted"


def test_casadi_ad_and_broken():
    assert model.casadi_derivatives(30, rng()).verdict == "confirmed"
    assert model.casadi_derivatives(30, rng(), hddot=PAPER.hddot() + S.vx**2).verdict == "refuted"


def test_impl_model_and_broken():
    assert model.impl_model(20, rng(), PRM).verdict == "confirmed"
    assert model.impl_model(20, rng(), PRM, h_impl=lambda p, prm: barrier(p, prm) + 1e-6).verdict == "refuted"


# ---- ecbf -----------------------------------------------------------------------------------------


def test_eq10_and_broken():
    assert ecbf.prove_eq10().verdict == "proved"
    assert ecbf.prove_eq10(PAPER.hddot() + S.ux**2).verdict == "refuted"


def test_eq11_and_broken():
    assert ecbf.prove_eq11().verdict == "proved"
    assert ecbf.prove_eq11(sp.Matrix([[S.px - S.ox, S.py - S.oy]])).verdict == "refuted"


def test_eq12_lambda_squared_sign_flipped_is_refuted():
    assert ecbf.prove_eq12().verdict == "proved"
    dv = (S.d.T * S.v)[0]
    dd = (S.d.T * S.d)[0]
    broken = -(2 * (S.vx**2 + S.vy**2) + 4 * S.lam * dv - S.lam**2 * (dd - S.r**2))
    assert ecbf.prove_eq12(broken).verdict == "refuted"
    assert ecbf.prove_eq12(-PAPER.b()).verdict == "refuted"  # the opposite sign convention


def test_impl_ecbf_and_broken():
    assert ecbf.impl_ecbf().verdict == "proved"

    def bad(dx, dy, vx, vy, lam, r):
        ax, ay, b = formulas.ecbf_coefficients(dx, dy, vx, vy, lam, r)
        return ax, ay, b + lam * lam * r * r * 2  # r^2 term with the wrong sign

    c = ecbf.impl_ecbf(bad)
    assert c.verdict == "refuted" and c.subject == "toolkit"


# ---- filter ---------------------------------------------------------------------------------------


def test_eq13_and_saturation_that_does_not_scale():
    assert pfilter.prove_eq13().verdict == "proved"
    assert pfilter.prove_eq13(lambda ux, uy, n, U: (ux, uy)).verdict == "refuted"


def test_eq14_and_projection_without_max():
    assert pfilter.prove_eq14().verdict == "proved"

    def no_max(ax, ay, b, ux, uy):
        mu = (b - (ax * ux + ay * uy)) / (ax**2 + ay**2)
        return ux + mu * ax, uy + mu * ay

    assert pfilter.prove_eq14(no_max).verdict == "refuted"


def test_eq16_and_broken():
    c = pfilter.prove_eq16(PRM)
    assert c.verdict == "proved" and c.details["does_not_guarantee"]["A_u_minus_b"] < 0

    def no_safeguard(*a):
        return formulas.filter_components(*a[:-1], Fraction(0))  # eps = 0: always projects

    assert pfilter.prove_eq16(PRM, filter_components=no_safeguard).verdict == "refuted"
    big_eps = FilterParams(eps=5.0)  # eps > 4 r_o^2: fires inside S
    assert pfilter.prove_eq16(big_eps).verdict == "refuted"


def test_remark_II1_refuted_with_recheck_and_broken():
    c = pfilter.prove_remark_II1(PRM)
    assert c.verdict == "refuted" and c.recheck_ok() is True
    assert c.counterexample["area_in_p_plane"] > 0
    assert pfilter.prove_remark_II1(PRM, safeguard_condition=lambda a2, eps: a2 < 0).verdict != "refuted"


def test_remark_II1_corrected_and_broken():
    assert pfilter.prove_remark_II1_corrected(PRM).verdict == "proved"
    assert pfilter.prove_remark_II1_corrected(FilterParams(eps=5.0)).verdict == "refuted"


def test_impl_filter_and_broken():
    assert pfilter.impl_filter(40, rng(), PRM, n_sqrt=2).verdict == "confirmed"
    c = pfilter.impl_filter(40, rng(), PRM, n_sqrt=0, saturate=lambda ux, uy, n, U: (ux, uy))
    assert c.verdict == "refuted" and c.subject == "toolkit"

    def proj_no_max(ax, ay, b, ux, uy, eps):
        mu = (b - (ax * ux + ay * uy)) / (ax * ax + ay * ay)
        return ux + mu * ax, uy + mu * ay

    assert pfilter.impl_filter(40, rng(), PRM, n_sqrt=0, projection=proj_no_max).verdict == "refuted"

    # A review: the safeguard's >= turned into > passed every row (no state had ||A||^2 = eps).
    def strict_safeguard(ax, ay, b, ux, uy, eps):
        a2 = ax * ax + ay * ay
        mu = max(0, (b - (ax * ux + ay * uy)) / a2) if a2 > eps else 0
        return ux + mu * ax, uy + mu * ay

    good = pfilter.impl_filter(40, rng(), PRM, n_sqrt=0)
    assert good.verdict == "confirmed" and good.details["boundary_states"] >= 2, good.evidence
    c = pfilter.impl_filter(40, rng(), PRM, n_sqrt=0, projection=strict_safeguard)
    assert c.verdict == "refuted" and "eps" in c.counterexample


# ---- kkt -----------------------------------------------------------------------------------------


def _no_max(ax, ay, b, ux, uy):
    mu = (b - (ax * ux + ay * uy)) / (ax**2 + ay**2)
    return ux + mu * ax, uy + mu * ay


def _min_instead_of_max(ax, ay, b, ux, uy):
    mu = sp.Min(0, (b - (ax * ux + ay * uy)) / (ax**2 + ay**2))
    return ux + mu * ax, uy + mu * ay


def test_eq15_and_projection_without_max():
    assert kkt.prove_eq15().verdict == "proved"
    assert kkt.prove_eq15(_no_max).verdict == "refuted"


def test_eq20_21_and_wrong_lagrangian_sign():
    assert kkt.prove_eq20().verdict == "proved"
    assert kkt.prove_eq21().verdict == "proved"

    def wrong(wx, wy, mu, ax, ay, b, ux, uy):
        return sp.Rational(1, 2) * ((wx - ux) ** 2 + (wy - uy) ** 2) + mu * ((ax * wx + ay * wy) - b)

    assert kkt.prove_eq20(wrong).verdict == "refuted"
    assert kkt.prove_eq21(wrong).verdict == "refuted"


def test_eq22_24_and_broken():
    assert [c.verdict for c in kkt.prove_eq22_24()] == ["proved"] * 3
    broken = kkt.prove_eq22_24(_min_instead_of_max)
    assert any(c.verdict == "refuted" for c in broken)
    assert any(c.verdict == "refuted" for c in kkt.prove_eq22_24(_no_max))  # slackness fails when inactive


def test_eq25_and_broken():
    assert kkt.prove_eq25().verdict == "proved"
    assert kkt.prove_eq25(lambda ax, ay, b, ux, uy: (b - (ax * ux + ay * uy)) / (ax + ay)).verdict == "refuted"


def test_eq26_and_broken():
    assert kkt.prove_eq26(30, rng()).verdict == "proved"

    def step_no_max(ax, ay, b, ux, uy, eps):
        mu = (b - (ax * ux + ay * uy)) / (ax * ax + ay * ay)
        return ux + mu * ax, uy + mu * ay

    assert kkt.prove_eq26(30, rng(), projection_step=step_no_max).verdict == "refuted"


def test_eq26_sanity_and_broken():
    assert kkt.prove_eq26_sanity().verdict == "proved"
    assert kkt.prove_eq26_sanity(_no_max).verdict == "refuted"


def test_qp15_crosscheck_and_broken():
    assert kkt.qp15_crosscheck(20, rng()).verdict == "confirmed"
    c = kkt.qp15_crosscheck(20, rng(), closed_form=lambda ax, ay, b, ux, uy, eps: (ux, uy))
    assert c.verdict == "refuted"


# ---- feasibility ------------------------------------------------------------------------------------


def test_thm_II2_and_broken():
    assert feasibility.prove_thm_II2(40, rng(), PRM).verdict == "proved"
    assert feasibility.prove_thm_II2(40, rng(), PRM, projection=_min_instead_of_max).verdict == "refuted"

    def bad_filter(*a):
        return formulas.saturate_components(a[4], a[5], a[6], a[8])  # no projection at all

    assert feasibility.prove_thm_II2(40, rng(), PRM, filter_components=bad_filter).verdict == "refuted"


def test_eq18_and_broken():
    assert feasibility.prove_eq18().verdict == "proved"
    assert feasibility.prove_eq18(lambda ax, ay, u: u * (ax**2 + ay**2)).verdict == "refuted"


def test_prop_II4_and_broken():
    assert feasibility.prove_prop_II4(80, rng(), PRM).verdict == "proved"
    assert feasibility.prove_prop_II4(80, rng(), PRM, condition=lambda b, na, u: b <= 2 * u * na).verdict == "refuted"
    assert feasibility.prove_prop_II4(80, rng(), PRM, condition=lambda b, na, u: b < u * na).verdict == "refuted"
    # Off by a little (a review: both passed the 1/16 grid and the row said proved).
    for slightly in (lambda b, na, u: b <= u * na + Fraction(1, 100),
                     lambda b, na, u: b <= u * na * (1 + Fraction(1, 1000)),
                     lambda b, na, u: b <= u * na - Fraction(1, 10**12)):
        assert feasibility.prove_prop_II4(200, np.random.default_rng(0), PRM, condition=slightly).verdict == "refuted"


def test_remark_II3_and_broken():
    assert feasibility.prove_remark_II3(PRM).verdict == "proved"
    zero = lambda *a: (Fraction(0), Fraction(0))  # noqa: E731
    assert feasibility.prove_remark_II3(PRM, filter_components=zero).verdict == "refuted"


def test_impl_feasibility_and_broken():
    assert feasibility.impl_feasibility(40, rng(), PRM).verdict == "confirmed"
    always = lambda p, v, prm: np.ones(len(p), bool)  # noqa: E731
    assert feasibility.impl_feasibility(40, rng(), PRM, feasible=always).verdict == "refuted"


def test_nlp17_crosscheck_and_broken():
    assert feasibility.nlp17_crosscheck(15, rng()).verdict == "confirmed"
    assert feasibility.nlp17_crosscheck(15, rng(), exact=lambda a, b, ut, u: ut.copy()).verdict == "refuted"


def test_joint_qp_exact_against_brute_force():
    r = rng(3)
    for _ in range(20):
        a = r.normal(size=2) * 3
        ut = r.uniform(-1, 1, size=2)
        b = float(r.uniform(-5, 5))
        sol = feasibility.joint_qp_exact(a, b, ut, 2.0)
        th = np.linspace(0, 2 * np.pi, 721)
        rad = np.linspace(0, 2.0, 401)
        P = (rad[:, None, None] * np.stack([np.cos(th), np.sin(th)], -1)[None]).reshape(-1, 2)
        feas = P[P @ a >= b]
        if sol is None:
            assert len(feas) == 0 or b > 2.0 * np.linalg.norm(a) - 1e-2
            continue
        best = feas[np.argmin(((feas - ut) ** 2).sum(1))] if len(feas) else sol
        tol = TOL["proofs_joint_vs_grid_abs"]
        assert np.sum((sol - ut) ** 2) <= np.sum((best - ut) ** 2) + tol  # no grid point beats it
        assert sol @ a >= b - tol and sol @ sol <= 4.0 + tol


# ---- invariance ------------------------------------------------------------------------------------


def test_thm_IV1_refuted_with_confirmed_counterexample():
    thm, rem = invariance.prove_thm_IV1(PRM)
    assert thm.verdict == "refuted" and rem.verdict == "refuted"
    cex = thm.counterexample
    assert set(cex) >= {"p", "v", "u_nom", "params", "horizon"}
    assert cex["u_nom"]["kind"] in ("pd", "constant")
    assert FilterParams.from_dict(cex["params"]) == PRM
    assert cex["evidence"]["min_h"] < -invariance.H_CROSS and cex["evidence"]["z0"] < 0
    assert cex["evidence"]["min_dist_to_center"] > 0.5
    assert thm.recheck_ok() is True


def test_counterexample_that_does_not_cross_is_not_accepted():
    start_in_s2 = {"p": [-3.0, 0.5], "v": [0.0, 0.0], "u_nom": {"kind": "pd", "goal": [5.0, 0.0], "kp": 1.0, "kd": 0.5},
                   "params": PRM.to_dict(), "horizon": 4.0}
    ok, tr = invariance.refutes(start_in_s2)
    assert not ok and tr.min_h > 0
    thm, _ = invariance.prove_thm_IV1(PRM, cex=start_in_s2)
    assert thm.verdict == "inconclusive"
    unsafe_start = {**start_in_s2, "p": [-0.9, 0.1]}  # violates (iii)
    assert not invariance.refutes(unsafe_start)[0]


def test_counterexample_must_return_to_s2_for_hypothesis_ii_on_all_time():
    # On the x axis the robot is held at the boundary from inside (h -> 0-): hypothesis (ii)
    # cannot be certified beyond the horizon, so the candidate is not accepted.
    on_axis = {"p": [-1.05, 0.0], "v": [0.2, 0.0], "u_nom": {"kind": "pd", "goal": [5.0, 0.0], "kp": 1.0, "kd": 0.5},
               "params": PRM.to_dict(), "horizon": 10.0}
    ok, tr = invariance.refutes(on_axis)
    assert not ok and tr.min_h < -invariance.H_CROSS and tr.h_end < invariance.H_CROSS


def test_constant_nominal_counterexample_format():
    cex = {"p": [-1.05, 0.1], "v": [0.3, 0.0], "u_nom": {"kind": "constant", "u": [2.0, 0.0]},
           "params": PRM.to_dict(), "horizon": 2.0}
    ok, tr = invariance.refutes(cex)
    # -h0/z0 while the constraint is active (it is, up to the crossing): h = e^{-t}(h0 + z0 t).
    assert tr.active_until_cross and tr.t_cross == pytest.approx(0.1125 / 0.5175, abs=TOL["proofs_cross_time_abs"])
    assert tr.min_h < -invariance.H_CROSS


def test_thm_IV1_corrected_and_broken():
    corr, rem = invariance.prove_thm_IV1_corrected(2, rng(), PRM)
    assert corr.verdict == "proved" and rem.verdict == "proved"
    bad, _ = invariance.prove_thm_IV1_corrected(0, rng(), PRM, ecbf_identity=(S.d.T * S.u)[0])
    assert bad.verdict == "refuted"
    # Without the projection (saturated PD only) trajectories from S2 hit the obstacle.
    from cbfverify.filters import saturate

    def no_cbf(px, py, vx, vy, ux, uy):
        s = saturate(np.array([ux, uy]), PRM.u_max)
        return float(s[0]), float(s[1])

    bad2, _ = invariance.prove_thm_IV1_corrected(2, rng(), PRM, filt=no_cbf)
    assert bad2.verdict == "inconclusive" and bad2.counterexample["min_h"] < -invariance.H_CROSS


def test_remark_IV2_sampled_and_broken():
    c = invariance.prove_remark_IV2_sampled(PRM)
    assert c.verdict == "proved" and c.details["u_star_in_ball"] and c.details["joint_qp_same"]
    w = invariance._intersample_witness(PRM)
    assert invariance.prove_remark_IV2_sampled(PRM, witness={**w, "uy": -w["uy"]}).verdict == "refuted"


def test_remark_IV2_is_inconclusive():
    s = invariance.prove_remark_IV2_sampled(PRM)
    thm, _ = invariance.prove_thm_IV1(PRM)
    assert invariance.prove_remark_IV2(s, thm).verdict == "inconclusive"


# ---- cost ---------------------------------------------------------------------------------------------


def test_bounded_flops_refuted_and_branch_free_passes():
    c = cost.prove_bounded(PRM)
    assert c.verdict == "refuted"
    a, b = c.counterexample["state_a"], c.counterexample["state_b"]
    assert a["operations"] != b["operations"] and c.recheck_ok() is True

    def branch_free(px, py, vx, vy, ux, uy, q):
        return ux * 1 + px * 0, uy * 1 + py * 0

    assert cost.prove_bounded(PRM, filt=branch_free).verdict == "proved"


def test_bounded_flops_corrected_and_data_dependent_loop():
    assert cost.prove_bounded_corrected(PRM).verdict == "proved"

    def newton_norm(px, py, vx, vy, ux, uy, q):
        n2 = ux * ux + uy * uy
        g = n2 + 1
        while (g * g - n2) > Fraction(1, 10**6):  # iterations depend on the data
            g = (g + n2 / g) / 2
        return ux, uy

    assert cost.prove_bounded_corrected(PRM, filt=newton_norm).verdict == "refuted"


# ---- the whole module set under verify --------------------------------------------------------------


def test_module_claims_toolkit_rows_pass_and_ids_present():
    ctx = CheckContext(quick=True)
    rows = [*model.model_claims(ctx), *ecbf.ecbf_claims(ctx), *cost.cost_claims(ctx)]
    assert all(c.verdict in PASSING for c in rows if c.subject == "toolkit")
    ids = {c.id for c in rows}
    assert {"eq-8", "eq-9", "eq-10", "eq-11", "eq-12", "claim-bounded-flops"} <= ids


def test_rows_are_json_ready_and_deterministic():
    import json

    ctx = CheckContext(quick=True, seed=7)
    a = [c.to_dict() for c in feasibility.feasibility_claims(ctx)]
    b = [c.to_dict() for c in feasibility.feasibility_claims(ctx)]
    for row in a + b:
        row.pop("seconds")
    assert a == b
    json.dumps(a, allow_nan=False)
    json.dumps([c.to_dict() for c in invariance.prove_thm_IV1(PRM)], allow_nan=False)


@pytest.mark.slow
def test_default_budget_invariance_rows_with_radau():
    rows = {c.id: c for c in invariance.invariance_claims(CheckContext(quick=False))}
    thm = rows["thm-IV.1"]
    assert thm.verdict == "refuted" and thm.counterexample["evidence"]["radau_1e-10"]["agrees"]
    assert rows["thm-IV.1-corrected"].verdict == "proved" and rows["thm-IV.1-corrected"].states_checked == 20


@pytest.mark.slow
def test_verify_run_reports_every_proof_row():
    from cbfverify import verify

    names = [s.name for s in registered_checks() if s.name.startswith("proofs-")]
    report = verify.run(CheckContext(quick=True), select=names)
    assert not report.errors and report.toolkit_ok
    ids = {c.id for c in report.claims}
    expected = {"eq-8", "eq-9", "eq-10", "eq-11", "eq-12", "eq-13", "eq-14", "eq-15", "eq-16", "remark-II.1",
                "remark-II.1-corrected", "eq-18", feasibility.PROP_II4_ID, feasibility.THM_II2_ID, "remark-II.3",
                "remark-II.5", "remark-II.5-corrected", "thm-IV.1", "thm-IV.1-corrected", "remark-IV.2",
                "remark-IV.2-sampled", "claim-bounded-flops", "claim-bounded-flops-corrected",
                *(f"eq-{k}" for k in range(20, 27))}
    assert expected <= ids


def test_evidence_beyond_the_float_range_is_printed_not_raised() -> None:
    # lam = 1e300 makes b ~ lam^2 r^2 an exact rational beyond float64: float(b) raised OverflowError.
    from cbfverify.proofs._common import approx

    from cbfverify.params import FilterParams

    claim = feasibility.prove_remark_II3(FilterParams(lam=1e300))
    assert claim.verdict == "proved" and "b = 1e+600 > 0" in claim.evidence
    assert approx(Fraction(10**400, 3)) == "3.33333e+399" and approx(Fraction(1, 3), ".3g") == "0.333"
    assert approx(sp.Rational(-(10**400), 7)) == "-1.42857e+399" and approx(2.5) == "2.5"


@pytest.mark.parametrize("lam", [1e150, 1e308])
def test_eq16s_witness_is_built_at_extreme_lam(lam: float) -> None:
    # A review: --lam 1e308 ended proofs-filter with "OverflowError: integer division result too large
    # for a float" (float(target / 2) in safeguard_witness); with a float or a 15-digit v_y the
    # admissible interval (1e-621 of b's terms wide) is missed and eq-16 would read refuted.
    from cbfverify.proofs.filter import prove_eq16, safeguard_witness

    from cbfverify.params import FilterParams

    prm = FilterParams(lam=lam)
    w = safeguard_witness(prm)
    assert 0 < w["b"] and w["b"] ** 2 <= Fraction(prm.u_max) ** 2 * w["a2"]
    row = prove_eq16(prm)
    assert row.verdict == "proved", row.evidence
    json.dumps(row.details, allow_nan=False)  # b ~ 1e616 is written as text, not inf


@pytest.mark.parametrize("u_max", [1e-3, 2.0, 1e3])
def test_the_ipopt_crosscheck_of_17_holds_at_every_scale_of_u_max(u_max: float) -> None:
    # A review: at u_max = 1e-3 the casadi-nlp17 self-check was refuted (64x its tolerance) because
    # ipopt's tolerances are absolute: the instance is solved in units of U_max now.
    from cbfverify.proofs.feasibility import nlp17_crosscheck

    row = nlp17_crosscheck(60, np.random.default_rng(0), u_max)
    assert row.verdict == "confirmed", row.evidence


# ---- rounding depth ------------------------------------------------------------------------------


def test_rounded_tracer_counts_roundings_as_higham_does() -> None:
    from cbfverify.proofs.rounding import Rounded, trace

    d = trace(lambda p, o: p - o, 3, 1)
    assert (d.k, d.s, d.x) == (1, 2, 2)  # one rounding of an exact difference, relative to it
    sq = d * d + d * d
    assert (sq.k, sq.s) == (4, 8)
    assert (2 * sq).k == 4 and (3 * sq).k == 5 and (0.25 * sq).k == 4  # powers of two are exact
    canc = trace(lambda a, b, c: a * b - c, 3, 7, 5)
    assert (canc.k, canc.s, canc.x) == (2, 26, 16)
    assert trace(lambda a, b, c: a * b - c, 2, 3, 5).k == 1  # 2 * 3 is exact: one rounding, of 6 - 5
    with pytest.raises(ValueError, match="cancellation"):
        canc ** 0.5
    with pytest.raises(ValueError, match="cancellation"):
        Rounded(1) / canc
    assert (trace(lambda a: a * a, 3) ** 0.5).k == 2


def test_rounding_depth_and_broken_bounds() -> None:
    # A mutation review: b_error_bound with gamma_4 in place of gamma_9 passed every row.
    from cbfverify.proofs import rounding as prounding

    from cbfverify import rounding

    good = prounding.prove_rounding_depth(30, rng())
    assert good.verdict == "confirmed" and good.subject == "toolkit", good.evidence
    assert good.details["depth"] == {"b of (12): b_error_bound": 8, "A u - b of (10)-(12): residual_error_bound": 8,
                                     "U_max ||A|| - b of (18): residual_error_bound": 9}
    g4 = rounding.gamma(4)

    def b_gamma4(px, py, ox, oy, vx, vy, ux, uy, lam, r, u_max):
        return float(rounding.b_error_bound(px - ox, py - oy, vx, vy, lam, r)) / rounding.gamma(9) * g4

    def b_without_r2(px, py, ox, oy, vx, vy, ux, uy, lam, r, u_max):
        dx, dy = px - ox, py - oy
        return rounding.gamma(9) * (2 * (vx * vx + vy * vy) + 4 * lam * (abs(dx * vx) + abs(dy * vy))
                                    + lam * lam * (dx * dx + dy * dy))

    for broken in (b_gamma4, b_without_r2):
        bounds = (prounding.TracedBound("broken", prounding.BOUNDS[0].formula, broken),)
        c = prounding.prove_rounding_depth(30, rng(), bounds=bounds)
        assert c.verdict == "refuted" and c.counterexample["bound"] == "broken", broken.__name__


# ---- mutation-audit survivors of proofs/invariance.py (pi2-pi5) --------------------------------------


def test_thm_IV1_corrected_rejects_a_small_violation():
    """pi2 (the corrected theorem's tolerance 1e-7 -> 1e-2): a filter that lets h sink to ~-2e-3.

    The filter is the reference for an obstacle shrunk by 1e-3 (lam = 3), fed a nominal pressing
    straight at the centre, so its constraint is active throughout: h_shrunk(t) = e^{-3t}(h_s0 +
    z_s0 t) -> 0 and the true h -> (1 - 1e-3)^2 - 1 ~ -2e-3 by t = 6: far above integration error
    (1e-9), far below 1e-2. The row must not prove the theorem for it.
    """
    import math

    from cbfverify.filters import scalar_filter

    prm = FilterParams(lam=3.0)
    delta = 1e-3
    shrunk = scalar_filter(FilterParams(lam=3.0, obstacle_radius=1.0 - delta))

    def pressing(px, py, vx, vy, ux, uy):
        n = math.hypot(px, py)
        return shrunk(px, py, vx, vy, -5.0 * px / n, -5.0 * py / n)

    corr, _ = invariance.prove_thm_IV1_corrected(2, rng(), prm, filt=pressing)
    assert (1.0 - delta) ** 2 - 1.0 <= corr.worst_margin < -1e-4
    assert corr.verdict == "inconclusive" and corr.counterexample is not None


def test_comparison_lemma_step1_checks_the_models_eq7(monkeypatch):
    """pi3 (``step1`` drops ``rhs == m.ecbf``): a model whose (7) disagrees with its own A u - b.

    With the real model the clause is implied by the other (zdot + lam z is (7) by construction), so
    only a model whose ``ecbf`` is not the A u - b derived alongside it separates the two: step1
    must fail, the corrected theorem must not be proved.
    """
    import dataclasses

    real = invariance.derive_model
    monkeypatch.setattr(invariance, "derive_model", lambda: dataclasses.replace(real(), ecbf=real().ecbf + S.lam))
    lemma = invariance.prove_comparison_lemma()
    assert not lemma["step1"] and lemma["step2"] and lemma["sharp"]
    monkeypatch.setattr(invariance, "derive_model", real)
    assert invariance.prove_comparison_lemma()["step1"]


def test_remark_IV2_sampled_needs_the_witness_in_S2():
    """pi4 (remark IV.2's ``ok`` drops ``z0 >= 0``): a witness on the boundary moving inward.

    At p - p_o = (-r, 0) with v = (1/8, w): h0 = 0, z0 = -r/4 < 0 (outside S2), A u* >= b holds and h
    dips (it would in continuous time too): it does not show a *sampling* effect, so it must be refuted.
    """
    w = invariance._intersample_witness(PRM)
    c = invariance.prove_remark_IV2_sampled(PRM, witness={**w, "vx": Fraction(1, 8)})
    assert c.verdict == "refuted" and "A u* >= b: True; dips: True; h0 >= 0: True" in c.evidence


def test_counterexample_must_end_in_S2_with_a_margin_on_z():
    """pi5 (``refutes`` drops ``z_end > H_CROSS``): a crossing whose end state has h_end > H_CROSS >= z_end.

    lam = 0.25, PD (kp = kd = 4) to a goal just outside the obstacle (h = 3e-3): the robot crosses
    (min h ~ -0.1), comes out and creeps back to the goal; at t = 20 h_end ~ 1e-2 but
    z_end = hdot + lam h ~ 5.6e-4 <= H_CROSS: hypothesis (ii) beyond the horizon is not certified
    with margin, so the candidate must not be accepted.
    """
    cex = {"p": [-1.05, 0.1], "v": [0.5, 0.0], "u_nom": {"kind": "pd", "goal": [-1.0015, 0.0], "kp": 4.0, "kd": 4.0},
           "params": FilterParams(lam=0.25).to_dict(), "horizon": 20.0}
    ok, tr = invariance.refutes(cex)
    assert tr.min_h < -invariance.H_CROSS and tr.h_end > invariance.H_CROSS >= tr.z_end > 0
    assert tr.min_dist > invariance.A_MARGIN and not ok
