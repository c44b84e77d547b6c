"""The certified fallback: correctly rounded exact values on states float64 cannot carry (issue 14, item 1).

Expected values come from the exact oracle of :mod:`cbfverify.checks.reference`
(integer rounding, isqrt brackets; no code shared with :mod:`cbfverify._fallback`)
and, for a sample, from sympy's exact expressions evaluated at 60 digits.
"""

from __future__ import annotations

import math
from fractions import Fraction

import mpmath
import numpy as np
import pytest
import sympy

import cbfverify as cv
from cbfverify import _fallback, _kernels, codegen, formulas
from cbfverify.checks.reference import (
    FALLBACK_PARAMS,
    cancellation_states,
    fallback_claims,
    oracle_ecbf,
    oracle_filter,
    oracle_round,
    oracle_saturate,
)
from cbfverify.verify import CheckContext

BIG = float(np.finfo(np.float64).max)
P = cv.FilterParams()
D = 2.0**664
ISSUE = ([D, -1.0], [-D / 2, D / 2], [0.0, 0.0])  # the issue's state: exact b = 2D = +3.06e200
PARAMS = [P, *FALLBACK_PARAMS, cv.FilterParams(lam=0.7, u_max=1.5, obstacle_center=(0.3, -0.2))]
IDS = ["table-I", "huge-bounds", "tiny-bounds", "other"]


def _flagged_filter(p: np.ndarray, v: np.ndarray, u: np.ndarray, prm: cv.FilterParams) -> np.ndarray:
    n = p.shape[0]
    flags, out = _kernels.flags_array(n), np.empty((n, 2))
    ox, oy = prm.obstacle_center
    _kernels.filter_batch(p, v, u, out, flags, prm.lam, prm.u_max, ox, oy, prm.obstacle_radius, prm.eps)
    return flags


def _residual_exact(p: list[float], v: list[float], u: np.ndarray, prm: cv.FilterParams) -> Fraction:
    """A u - b in exact arithmetic for the returned float command u."""
    F = Fraction
    ax, ay, b = formulas.ecbf_coefficients(F(p[0]) - F(prm.obstacle_center[0]), F(p[1]) - F(prm.obstacle_center[1]),
                                           F(v[0]), F(v[1]), F(prm.lam), F(prm.obstacle_radius))
    return ax * F(float(u[0])) + ay * F(float(u[1])) - b


# ---- the issue's state ----------------------------------------------------------------------


@pytest.mark.parametrize("prm", [P, cv.FilterParams(eps=1e300, u_max=1e300)], ids=["table-I", "eps-umax-1e300"])
def test_issue_state_is_projected_onto_the_exact_half_space(prm: cv.FilterParams) -> None:
    p, v, u = ISSUE
    out = cv.safety_filter(p, v, u, prm)
    assert out.tolist() == list(oracle_filter(tuple(p), tuple(v), tuple(u), prm))  # type: ignore[arg-type]
    assert out[0] == 1.0  # u* = b A / ||A||^2 = 2D (2D, -2) / (4D^2 + 4), to the nearest float
    a, b = cv.ecbf_constraint(p, v, prm)
    assert float(b) == 2 * D and a.tolist() == [2 * D, -2.0]
    # The old 256-bit fallback returned u* = 0 with A u* - b = -3e200; now the residual is
    # the rounding of u* only: |A u* - b| <= |A| . half an ulp of u*, far below b.
    res = _residual_exact(p, v, out, prm)
    assert abs(res) <= Fraction(2 * D) * Fraction(math.ulp(1.0)) and bool(cv.is_feasible(p, v, prm))
    assert cv.scalar_filter(prm)(*p, *v, *u) == tuple(out.tolist())


@pytest.mark.skipif(codegen.find_compiler() is None, reason="no C compiler")
def test_issue_state_through_the_generated_c(tmp_path, monkeypatch) -> None:  # type: ignore[no-untyped-def]
    monkeypatch.setenv("XDG_CACHE_HOME", str(tmp_path))
    p, v, u = ISSUE
    assert codegen.c_filter(P)(p, v, u).tolist() == cv.safety_filter(p, v, u, P).tolist()


# ---- classes of states built to cancel, against the oracle -----------------------------------


@pytest.mark.parametrize("prm", PARAMS, ids=IDS)
def test_fallback_equals_exact_oracle_on_cancelling_states(prm: cv.FilterParams) -> None:
    rng = np.random.default_rng(14)
    compared = 0
    for fam, (p, v, u) in cancellation_states(rng, 12, prm).items():
        flags = _flagged_filter(p, v, u, prm)
        out = cv.safety_filter(p, v, u, prm)
        a, b = cv.ecbf_constraint(p, v, prm)
        sat = cv.saturate(u, prm.u_max)
        for i in range(p.shape[0]):
            pi, vi, ui = tuple(p[i].tolist()), tuple(v[i].tolist()), tuple(u[i].tolist())
            # direct calls of the fallback: every state, flagged or not, is certified there
            assert list(_fallback.filter_state(p[i], v[i], u[i], prm)) == list(oracle_filter(pi, vi, ui, prm)), fam
            assert list(_fallback.ecbf_state(p[i], v[i], prm)) == list(oracle_ecbf(pi, vi, prm)), fam
            assert list(_fallback.saturate_state(u[i], prm.u_max)) == list(oracle_saturate(ui, prm.u_max)), fam
            if flags[i]:  # through the public functions: only flagged states take the fallback
                compared += 1
                assert out[i].tolist() == list(oracle_filter(pi, vi, ui, prm)), fam
            if _flag_ecbf(p[i], v[i], prm):
                assert [a[i, 0], a[i, 1], b[i]] == list(oracle_ecbf(pi, vi, prm)), fam
            if _flag_sat(u[i], prm.u_max):
                assert sat[i].tolist() == list(oracle_saturate(ui, prm.u_max)), fam
    assert compared > 0


def _flag_ecbf(p: np.ndarray, v: np.ndarray, prm: cv.FilterParams) -> bool:
    a, b, f = np.empty((1, 2)), np.empty(1), _kernels.flags_array(1)
    ox, oy = prm.obstacle_center
    _kernels.ecbf_batch(p[None], v[None], a, b, f, prm.lam, ox, oy, prm.obstacle_radius)
    return bool(f[0])


def _flag_sat(u: np.ndarray, u_max: float) -> bool:
    out, f = np.empty((1, 2)), _kernels.flags_array(1)
    _kernels.saturate_batch(u[None], out, f, u_max)
    return bool(f[0])


@pytest.mark.parametrize("k", list(range(512, 1021, 13)))
def test_power_of_two_family_projects_exactly(k: int) -> None:
    big = 2.0**k
    p, v = [big, -1.0], [-big / 2, big / 2]
    for u in ([0.0, 0.0], [1.0, -1.5], [-3e300, 2e300]):
        out = cv.safety_filter(p, v, u, P)
        assert out.tolist() == list(oracle_filter(tuple(p), tuple(v), tuple(u), P))  # type: ignore[arg-type]
        assert float(cv.ecbf_constraint(p, v, P)[1]) == 2 * big  # b = 2D exactly


def _sympy_filter(p: tuple[float, float], v: tuple[float, float], u: tuple[float, float], prm: cv.FilterParams
                  ) -> tuple[float, float]:
    """The filter as one sympy expression per component (exact sqrt), evaluated at 60 digits."""
    R = sympy.Rational
    dx, dy = R(Fraction(p[0]) - Fraction(prm.obstacle_center[0])), R(Fraction(p[1]) - Fraction(prm.obstacle_center[1]))
    vx, vy, ux, uy = (R(Fraction(x)) for x in (*v, *u))
    lam, um, r, eps = (R(Fraction(x)) for x in (prm.lam, prm.u_max, prm.obstacle_radius, prm.eps))
    ax, ay = 2 * dx, 2 * dy
    b = -(2 * (vx**2 + vy**2) + 4 * lam * (dx * vx + dy * vy) + lam**2 * (dx**2 + dy**2 - r**2))
    nrm = sympy.sqrt(ux**2 + uy**2)
    k = um / nrm if ux**2 + uy**2 > um**2 else sympy.Integer(1)
    tx, ty = ux * k, uy * k
    a2 = ax**2 + ay**2
    out = [tx, ty]
    if oracle_round(Fraction(int(a2.p), int(a2.q))) >= prm.eps:
        m = b - (ax * tx + ay * ty)
        if sympy.N(m, 60) > 0:
            out = [tx + m / a2 * ax, ty + m / a2 * ay]
    res = []
    for e in out:
        with mpmath.workdps(60):
            res.append(0.0 if e.is_zero else float(mpmath.mpf(sympy.N(e, 60))))
    return res[0], res[1]


def test_oracle_agrees_with_sympy_on_a_sample() -> None:
    # The oracle of checks/reference.py is itself checked against a third evaluation.
    rng = np.random.default_rng(3)
    for fam, (p, v, u) in cancellation_states(rng, 3, P).items():
        for i in range(p.shape[0]):
            s = (tuple(p[i].tolist()), tuple(v[i].tolist()), tuple(u[i].tolist()))
            got = _sympy_filter(*s, P)  # type: ignore[arg-type]
            exp = oracle_filter(*s, P)  # type: ignore[arg-type]
            clamped = [max(min(x, BIG), -BIG) for x in got]
            assert clamped == list(exp), fam


# ---- what "exact" means at the branches -----------------------------------------------------


def test_safeguard_compares_the_correctly_rounded_norm_with_eps() -> None:
    # eps = 2**-1060 (subnormal): strict kernels, and ||A||^2 underflows, so the fallback decides.
    prm = cv.FilterParams(eps=2.0**-1060, u_max=2.0)
    below = 2.0**-531 * (1 - 2.0**-53)  # ||A||^2 = 2**-1060 (1 - 2**-52 + ...) < eps, RN(.) == eps
    p, v, u = [below, 0.0], [0.0, 0.0], [-1.0, 0.0]
    assert _flagged_filter(np.array([p]), np.array([v]), np.array([u]), prm)[0]
    assert (Fraction(2 * below) ** 2) < Fraction(prm.eps) and oracle_round(Fraction(2 * below) ** 2) == prm.eps
    out = cv.safety_filter(p, v, u, prm)
    assert out.tolist() == list(oracle_filter(tuple(p), tuple(v), tuple(u), prm))  # type: ignore[arg-type]
    assert out[0] > 0  # projected: RN(||A||^2) >= eps, although ||A||^2 < eps exactly
    # one float further below, RN(||A||^2) < eps: the safeguard fires and u passes unchanged
    further = [2.0**-531 * (1 - 2.0**-14), 0.0]
    assert cv.safety_filter(further, v, u, prm).tolist() == u


def test_saturation_boundary_is_decided_exactly_with_huge_values() -> None:
    s = 2.0**600
    u = np.array([[3 * s, 4 * s], [3 * s, math.nextafter(4 * s, math.inf)]])
    out = cv.saturate(u, 5 * s)
    assert out[0].tolist() == [3 * s, 4 * s]  # ||u|| = u_max exactly: not saturated
    assert out[1].tolist() == list(oracle_saturate(tuple(u[1].tolist()), 5 * s))  # type: ignore[arg-type]
    assert out[1, 1] < u[1, 1]


def test_multiplier_clip_is_decided_by_the_exact_sign() -> None:
    # A u~ = b exactly with an irrational saturation factor would need b = A.u = 0: take
    # v = 0 on the obstacle circle (b = 0) and u perpendicular to A: mu = 0, u* = u~.
    prm = cv.FilterParams(u_max=2.0**-600, eps=2.0**-1060, obstacle_radius=2.0**-600)
    p, v, u = [2.0**-600, 0.0], [0.0, 0.0], [0.0, 2.0**-599]
    out = cv.safety_filter(p, v, u, prm)
    assert out.tolist() == [0.0, 2.0**-600]


# ---- the roundings themselves -----------------------------------------------------------------


@pytest.mark.parametrize("seed", range(4))
def test_round_nearest_equals_integer_rounding(seed: int) -> None:
    rng = np.random.default_rng(seed)
    qs = [Fraction(int(rng.integers(1, 2**62)), int(rng.integers(1, 2**62))) * Fraction(2) ** int(e)
          for e in rng.integers(-1140, 1030, 300)]
    ties = [Fraction(1) + Fraction(1, 2**53), Fraction(1) + Fraction(3, 2**53), Fraction(3, 2**1075),
            Fraction(2) ** 1024 - Fraction(2) ** 970, Fraction(2) ** 1024 - Fraction(2) ** 970 - 1,
            Fraction(1, 2**1075)]
    for q in qs + ties:
        for s in (q, -q):
            assert _fallback.round_nearest(s) == oracle_round(s), s


def test_round_sum_rsqrt_resolves_values_near_a_midpoint() -> None:
    # P + Q/sqrt(n) within 2**-200 of the midpoint 1 + 2**-53 (P = midpoint - Q/sqrt(n)
    # rounded to a 300-bit rational): Ziv's loop must go past 128 bits to decide.
    n, q = Fraction(2), Fraction(1)
    root = Fraction(math.isqrt(2 << 600), 1 << 300)  # sqrt(2) to 300 bits, below it
    p = Fraction(1) + Fraction(1, 2**53) - q / root
    # q/sqrt(n) < q/root: the value lies just below the midpoint, so it rounds down, to 1.0
    assert _fallback.round_sum_rsqrt(p, q, n) == 1.0
    assert _fallback.round_sum_rsqrt(-p, -q, n) == -1.0
    assert _fallback.round_sum_rsqrt(Fraction(0), Fraction(0), Fraction(7)) == 0.0
    third = Fraction(1, 3)
    assert _fallback.round_sum_rsqrt(third, Fraction(2), Fraction(9, 4)) == float(third + Fraction(4, 3))


# ---- the verify row ------------------------------------------------------------------------------


def test_correct_rounding_row_is_confirmed() -> None:
    (c,) = fallback_claims(CheckContext(seed=5, quick=True), per_family=6)
    assert c.id == "ref-fallback-correct-rounding" and c.verdict == "confirmed" and c.states_checked > 0


def _fixed_precision_filter_state(p, v, u, params):  # type: ignore[no-untyped-def]
    # The fallback before issue 14: the formulas at 256 bits, rounded once.
    with mpmath.workprec(256):
        m = [mpmath.mpf(float(x)) for x in (p[0], p[1], v[0], v[1], u[0], u[1])]
        norm = mpmath.sqrt(m[4] ** 2 + m[5] ** 2)
        ox, oy = (mpmath.mpf(c) for c in params.obstacle_center)
        sx, sy = formulas.filter_components(*m, norm, mpmath.mpf(params.lam), mpmath.mpf(params.u_max), ox, oy,
                                            mpmath.mpf(params.obstacle_radius), mpmath.mpf(params.eps))
        return tuple(max(min(float(x), BIG), -BIG) for x in (sx, sy))


def test_correct_rounding_row_refutes_the_fixed_precision_fallback(monkeypatch) -> None:  # type: ignore[no-untyped-def]
    monkeypatch.setattr(_fallback, "filter_state", _fixed_precision_filter_state)
    (c,) = fallback_claims(CheckContext(seed=5, quick=True), per_family=6)
    assert c.verdict == "refuted" and c.counterexample is not None and c.subject == "toolkit"


def test_correct_rounding_row_refutes_a_one_ulp_error(monkeypatch) -> None:  # type: ignore[no-untyped-def]
    good = _fallback.ecbf_state
    monkeypatch.setattr(_fallback, "ecbf_state",
                        lambda p, v, prm: (*good(p, v, prm)[:2], math.nextafter(good(p, v, prm)[2], math.inf)))
    (c,) = fallback_claims(CheckContext(seed=5, quick=True), per_family=6)
    assert c.verdict == "refuted" and c.counterexample["function"] == "ecbf_constraint"


@pytest.mark.parametrize("prm", PARAMS, ids=IDS)
def test_fallback_output_meets_the_exact_half_space_up_to_its_own_rounding(prm: cv.FilterParams) -> None:
    # The issue's symptom, checked on every class: wherever the safeguard does not fire, the
    # exact filter output satisfies A u >= b, so the returned float misses it by at most the
    # rounding of u* (half an ulp per component, times |A|); outputs clamped to the float
    # range are excluded (no float can meet the half-space there).
    rng = np.random.default_rng(41)
    for fam, (p, v, u) in cancellation_states(rng, 12, prm).items():
        flags = _flagged_filter(p, v, u, prm)
        out = cv.safety_filter(p, v, u, prm)
        a, _ = cv.ecbf_constraint(p, v, prm)
        for i in np.flatnonzero(flags):
            if np.abs(out[i]).max() >= BIG:
                continue
            F = Fraction
            ax = 2 * (F(float(p[i, 0])) - F(prm.obstacle_center[0]))
            ay = 2 * (F(float(p[i, 1])) - F(prm.obstacle_center[1]))
            if _fallback.round_nearest(ax * ax + ay * ay) < prm.eps:
                continue  # the safeguard fired: (16) promises nothing about A u >= b
            res = _residual_exact(p[i].tolist(), v[i].tolist(), out[i], prm)
            slack = abs(ax) * F(math.ulp(out[i, 0])) / 2 + abs(ay) * F(math.ulp(out[i, 1])) / 2
            assert res >= -slack, (fam, i)


@pytest.mark.parametrize("seed", range(3))
def test_barrier_rate_and_nominal_fallbacks_are_correctly_rounded(seed: int) -> None:
    rng = np.random.default_rng(seed)
    n = 60
    sgn = rng.choice([-1.0, 1.0], (n, 2))
    p = sgn * np.ldexp(1.0, rng.integers(500, 1024, (n, 2)))
    p[n // 2:, 0] = sgn[n // 2:, 0] * 2.0**1023  # with g = -p below, p - g overflows
    v = -p * rng.uniform(0.999, 1.001, (n, 2))  # p + v cancels in the nominal law and in d.v
    # goals beside p (cancelling) or opposite it (p - g overflows: the fallback path)
    g = np.where(np.arange(n)[:, None] < n // 2, p * (1 + np.ldexp(1.0, -rng.integers(20, 52, (n, 2)))), -p)
    prm = cv.FilterParams(obstacle_center=(3.0, -1.0))
    h, hd = cv.barrier(p, prm), cv.barrier_rate(p, v, prm)
    un = cv.nominal_pd(p, v, g, 1.0, 0.5)
    F = Fraction
    fell_back = 0
    for i in range(n):
        d = [F(float(p[i, k])) - F(prm.obstacle_center[k]) for k in range(2)]
        w = [F(float(v[i, k])) for k in range(2)]
        assert h[i] == oracle_round(d[0] ** 2 + d[1] ** 2 - 1)
        assert hd[i] == oracle_round(2 * (d[0] * w[0] + d[1] * w[1]))
        exp = [oracle_round(-(F(float(p[i, k])) - F(float(g[i, k]))) - F(1, 2) * w[k]) for k in range(2)]
        with np.errstate(over="ignore", invalid="ignore"):
            float_path = -(p[i] - g[i]) - 0.5 * v[i]
        if not np.isfinite(float_path).all():
            fell_back += 1
            assert un[i].tolist() == exp
    assert fell_back > 0


# ---- lam at the edges of the float range (a review's wrong answers) ----------------------------


def _exact_feasible(p: tuple[float, float], v: tuple[float, float], prm: cv.FilterParams) -> bool:
    """Test (18) in rationals: b <= U_max ||A||, i.e. b <= 0 or b^2 <= U_max^2 ||A||^2."""
    F = Fraction
    ax, ay, b = formulas.ecbf_coefficients(F(p[0]) - F(prm.obstacle_center[0]), F(p[1]) - F(prm.obstacle_center[1]),
                                           F(v[0]), F(v[1]), F(prm.lam), F(prm.obstacle_radius))
    return b <= 0 or b * b <= F(prm.u_max) ** 2 * (ax * ax + ay * ay)


def test_a_subnormal_lam_squared_sends_every_state_to_the_exact_fallback() -> None:
    # lam^2 subnormal, multiplied by ||d||^2 - r^2 up to 2^1000: b was -0.0 for the exact 8.3e-25,
    # the filter [0, 0] for 4.1e-25 and is_feasible True for False (no flag caught it).
    rng = np.random.default_rng(540)
    wrong_before = 0
    for lam, r in ((2.0**-540, 2.0**500), (2.0**-530, 2.0**300), (2.0**-512, 2.0**400), (5e-324, 2.0**1000)):
        prm = cv.FilterParams(lam=lam, u_max=2.0**-90, obstacle_radius=r)
        assert _kernels.lam_underflows(lam)
        p = rng.uniform(-3, 3, (12, 2))
        v = rng.uniform(-1, 1, (12, 2)) * 2.0 ** rng.integers(-100, -60, (12, 1))
        u = rng.uniform(-1, 1, (12, 2)) * 2.0**-90
        assert _flagged_filter(p, v, u, prm).all()
        out, (a, b) = cv.safety_filter(p, v, u, prm), cv.ecbf_constraint(p, v, prm)
        feas, f = cv.is_feasible(p, v, prm), cv.scalar_filter(prm)
        for i in range(12):
            pi, vi, ui = tuple(p[i].tolist()), tuple(v[i].tolist()), tuple(u[i].tolist())
            assert out[i].tolist() == list(oracle_filter(pi, vi, ui, prm))
            assert list(f(*pi, *vi, *ui)) == list(oracle_filter(pi, vi, ui, prm))
            assert [a[i, 0], a[i, 1], b[i]] == list(oracle_ecbf(pi, vi, prm))
            assert bool(feas[i]) == _exact_feasible(pi, vi, prm)
            ax, ay, bf = formulas.ecbf_coefficients(pi[0], pi[1], vi[0], vi[1], lam, r)  # Python floats
            wrong_before += bf != oracle_ecbf(pi, vi, prm)[2]
    assert wrong_before > 20  # the float formula itself is wrong here: what the flag guards


def test_a_large_lam_amplifies_underflow_within_the_bound_and_feasibility_stays_exact() -> None:
    # lam = 2^500: the subnormal spacings of dx*dx, dy*dy, r*r are multiplied by lam^2 = 2^1000, those of
    # dx*vx, dy*vy by 4 lam; b was 4e8 times its former bound's 20 eta. The bound counts them now,
    # and the feasibility kernel's floor grows with it (its decisions exact).
    from cbfverify import rounding

    rng = np.random.default_rng(500)
    for lam, r in ((2.0**500, 2.0**-540), (2.0**300, 2.0**-600), (1e100, 1e-200)):
        prm = cv.FilterParams(lam=lam, u_max=2.0, obstacle_radius=r, eps=1e-300)
        sc = r * 2.0 ** rng.uniform(1, 12, (40, 1))
        p = rng.uniform(-1, 1, (40, 2)) * sc
        v = rng.uniform(-1, 1, (40, 2)) * sc * 2.0 ** rng.uniform(-60, 0, (40, 1))
        a, b = cv.ecbf_constraint(p, v, prm)
        feas = cv.is_feasible(p, v, prm)
        for i in range(40):
            pi, vi = tuple(p[i].tolist()), tuple(v[i].tolist())
            F = Fraction
            exact_b = formulas.ecbf_coefficients(F(pi[0]), F(pi[1]), F(vi[0]), F(vi[1]), F(lam), F(r))[2]
            bound = rounding.b_error_bound(pi[0], pi[1], vi[0], vi[1], lam, r)
            assert abs(F(float(b[i])) - exact_b) <= F(bound), (lam, i)
            assert bool(feas[i]) == _exact_feasible(pi, vi, prm), (lam, i)


def test_barrier_and_its_rate_under_gradual_underflow_are_correctly_rounded() -> None:
    # The contract lists gradual underflow among the states the fallback takes; barrier and
    # barrier_rate sent only non-finite values there (a review: 0.0 for the correctly rounded 5e-324).
    rng = np.random.default_rng(537)
    n = 80
    sc = np.ldexp(1.0, rng.integers(-560, -500, (n, 1)))
    p = rng.uniform(-2, 2, (n, 2)) * sc
    v = rng.uniform(-2, 2, (n, 2)) * np.ldexp(1.0, rng.integers(-560, -400, (n, 1)))
    prm = cv.FilterParams(obstacle_radius=float(np.ldexp(1.25, -537)))
    h, hd = cv.barrier(p, prm), cv.barrier_rate(p, v, prm)
    F = Fraction
    tiny = F(2) ** -968  # a product below it has lost bits (the kernels' _bad_square)
    lost_rate = 0
    for i in range(n):
        d, w = [F(float(x)) for x in p[i]], [F(float(x)) for x in v[i]]
        # r^2 = 1.5625 2^-1074... underflows: every barrier value is the fallback's
        assert h[i] == oracle_round(d[0] ** 2 + d[1] ** 2 - F(prm.obstacle_radius) ** 2), i
        if any(abs(a * b) < tiny and a != 0 and b != 0 for a, b in zip(d, w, strict=True)):
            lost_rate += 1
            assert hd[i] == oracle_round(2 * (d[0] * w[0] + d[1] * w[1])), i
    assert lost_rate > 20
    assert cv.barrier((1.5 * 2.0**-537, 0.0), prm) == 5e-324
