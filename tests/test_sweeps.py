"""The sweep checks (cbfverify.checks.sweeps): they confirm the reference and catch broken implementations."""

from __future__ import annotations

from fractions import Fraction

import numpy as np
import pytest

import cbfverify as cv
from cbfverify import rounding, sampling
from cbfverify.checks import sweeps
from cbfverify.claims import Report
from cbfverify.feasibility import feasibility_exact
from cbfverify.verify import CheckContext

PRM = cv.FilterParams()
CTX = CheckContext(seed=3, states=26_000, quick=True)
SEARCH = 25  # hypothesis examples per property in these tests: enough for the broken inputs below


# ---- broken implementations: each check must report failure on its own -------------------------

@np.errstate(all="ignore")  # the extreme strata overflow in this plain numpy code
def _lambda2_flipped(p, v, u, params):  # type: ignore[no-untyped-def]
    """Saturate-then-project with the sign of the lambda^2 h term of (12) flipped."""
    s = cv.saturate(u, params.u_max)
    d = np.asarray(p) - np.asarray(params.obstacle_center)
    a = 2 * d
    h = np.einsum("ij,ij->i", d, d) - params.obstacle_radius**2
    b = -(2 * np.einsum("ij,ij->i", v, v) + 4 * params.lam * np.einsum("ij,ij->i", d, v) - params.lam**2 * h)
    a2 = np.einsum("ij,ij->i", a, a)
    with np.errstate(divide="ignore", invalid="ignore"):
        mu = np.where(a2 >= params.eps, np.maximum((b - np.einsum("ij,ij->i", a, s)) / a2, 0.0), 0.0)
    return s + mu[:, None] * a


@np.errstate(all="ignore")
def _overshooting(p, v, u, params):  # type: ignore[no-untyped-def]
    """Projection with the multiplier (25) taken 1.5 times: feasible, but not the minimiser of (15)."""
    s = cv.saturate(u, params.u_max)
    a, b = cv.ecbf_constraint(p, v, params)
    a2 = np.einsum("ij,ij->i", a, a)
    with np.errstate(divide="ignore", invalid="ignore"):
        mu = np.where(a2 >= params.eps, np.maximum((b - np.einsum("ij,ij->i", a, s)) / a2, 0.0), 0.0)
    return s + 1.5 * mu[:, None] * a


def _drifting(p, v, u, params):  # type: ignore[no-untyped-def]
    """Each call moves the output by 1e-6 relative: never idempotent."""
    out = cv.safety_filter(p, v, u, params)
    return out * (1 + 1e-6)


def _clipped(p, v, u, params):  # type: ignore[no-untyped-def]
    """The filter followed by a second saturation: never leaves the ball."""
    return cv.saturate(cv.safety_filter(p, v, u, params), params.u_max)


@np.errstate(all="ignore")
def _wrong_factor(p, v, params):  # type: ignore[no-untyped-def]
    """Test (18) with a factor 1.01 on U_max ||A||."""
    a, b = cv.ecbf_constraint(p, v, params)
    return b <= 1.01 * params.u_max * np.linalg.norm(a, axis=-1)


def _loose_saturate(u, u_max):  # type: ignore[no-untyped-def]
    """Saturation to a ball 1e-9 too large."""
    return cv.saturate(u, u_max * (1 + 1e-9))


# ---- the reference passes ---------------------------------------------------------------------

def test_sweep_claims_confirm_the_reference() -> None:
    thm, prop = sweeps.sweep_claims(CTX, search_examples=SEARCH)
    assert thm.id == "thm-II.2" and thm.verdict == "confirmed", thm.evidence
    assert prop.id == "prop-II.4" and prop.verdict == "confirmed", prop.evidence
    assert thm.states_checked >= 26_000 and prop.states_checked >= 26_000
    cl = thm.details["classes"]
    assert cl["violated"] == 0 and cl["certified"] > 0.6 * 26_000 and cl["safeguard"] > 0
    assert prop.details["solver"]["disagreements"] == []
    assert prop.details["solver"]["states"] >= 1000
    assert thm.recheck_ok() is True


@pytest.mark.parametrize("fn", [sweeps.sat_bound_claim, sweeps.idempotence_claim, sweeps.minimality_claim])
def test_small_checks_confirm_the_reference(fn) -> None:  # type: ignore[no-untyped-def]
    c = fn(CTX, n_states=3000, search_examples=SEARCH)
    assert c.verdict == "confirmed", c.evidence


def test_norm_exceedance_is_reproduced() -> None:
    c = sweeps.norm_exceedance_claim(CTX, n_states=3000, search_examples=SEARCH)
    assert c.verdict == "reproduced", c.evidence
    per = c.details["per_stratum"]
    assert per["feasibility-boundary"]["exceed"] > 0 and per["box"]["exceed_feasible"] >= 0


# ---- ... and every check fails on a broken input ------------------------------------------------

def test_thm_ii2_refutes_a_flipped_lambda2() -> None:
    c = sweeps.thm_ii2_claim(CTX, _lambda2_flipped, n_states=5000, search_examples=SEARCH)
    assert c.verdict == "refuted"
    assert c.details["classes"]["violated"] > 0
    assert c.counterexample is not None and "u_star" in c.counterexample
    assert c.recheck_ok() is True


def test_thm_ii2_refutes_nan_output() -> None:
    def nan_filter(p, v, u, params):  # type: ignore[no-untyped-def]
        out = cv.safety_filter(p, v, u, params)
        out[::7] = np.nan
        return out

    c = sweeps.thm_ii2_claim(CTX, nan_filter, n_states=2000, search_examples=0)
    assert c.verdict == "refuted" and c.details["classes"]["violated"] > 0


def test_thm_ii2_search_alone_finds_and_shrinks() -> None:
    c = sweeps.thm_ii2_claim(CTX, _lambda2_flipped, n_states=0, search_examples=200)
    assert c.verdict == "refuted" and c.details["search"]["counterexample"] is not None
    assert c.counterexample is not None and c.counterexample["class"] == "violated"


def test_prop_ii4_refutes_a_wrong_factor() -> None:
    c = sweeps.prop_ii4_claim(CTX, _wrong_factor, n_states=5000, n_exact=300, n_solver=2000, search_examples=SEARCH)
    assert c.verdict == "refuted"
    assert c.counterexample is not None


def test_sat_bound_refutes_a_loose_saturation() -> None:
    c = sweeps.sat_bound_claim(CTX, _loose_saturate, n_states=3000, search_examples=SEARCH)
    assert c.verdict == "refuted" and c.counterexample is not None


def test_idempotence_refutes_a_drifting_filter() -> None:
    c = sweeps.idempotence_claim(CTX, _drifting, n_states=3000, search_examples=SEARCH)
    assert c.verdict == "refuted" and c.counterexample is not None


def test_minimality_refutes_an_overshooting_projection() -> None:
    c = sweeps.minimality_claim(CTX, _overshooting, n_states=2000, search_examples=SEARCH)
    assert c.verdict == "refuted" and c.details["filter_suboptimal"] > 0


def test_norm_exceedance_inconclusive_for_a_clipped_filter() -> None:
    # An existence claim: finding no exceedance is not evidence that none exists (docs/verdicts.md).
    c = sweeps.norm_exceedance_claim(CTX, _clipped, n_states=3000, search_examples=SEARCH)
    assert c.verdict == "inconclusive" and "not evidence against existence" in c.statistics


# ---- determinism ------------------------------------------------------------------------------

def test_same_seed_same_report() -> None:
    ctx = CheckContext(seed=11, states=6000, quick=True)

    def report() -> dict:  # type: ignore[type-arg]
        claims = [*sweeps.sweep_claims(ctx, search_examples=15),
                  sweeps.sat_bound_claim(ctx, n_states=1500, search_examples=15),
                  sweeps.norm_exceedance_claim(ctx, n_states=1500, search_examples=15),
                  sweeps.idempotence_claim(ctx, n_states=1500, search_examples=15),
                  sweeps.minimality_claim(ctx, n_states=800, search_examples=10)]
        return Report(version="test", seed=ctx.seed, claims=tuple(claims)).to_dict(timing=False)

    assert report() == report()


# ---- the pieces ---------------------------------------------------------------------------------

def test_allocate() -> None:
    for n in (0, 13, 26_000, 10_000_000):
        c = sweeps.allocate(n)
        assert sum(c.values()) == n and set(c) == set(sampling.STRATA)
    c = sweeps.allocate(10_000_000)
    assert c["huge"] == c["tiny"] == 1000 and c["box"] > 900_000


def _exact_residual(p, v, u, prm):  # type: ignore[no-untyped-def]
    F = Fraction
    dx, dy = F(p[0]) - F(prm.obstacle_center[0]), F(p[1]) - F(prm.obstacle_center[1])
    vx, vy, ux, uy = F(v[0]), F(v[1]), F(u[0]), F(u[1])
    lam, r = F(prm.lam), F(prm.obstacle_radius)
    b = -(2 * (vx * vx + vy * vy) + 4 * lam * (dx * vx + dy * vy) + lam * lam * (dx * dx + dy * dy - r * r))
    return 2 * (dx * ux + dy * uy) - b


@pytest.mark.parametrize("dtype", [rounding.SWEEP_DTYPE, np.float64])
def test_residual_bound_holds(dtype) -> None:  # type: ignore[no-untyped-def]
    prm = cv.FilterParams(lam=1.3, obstacle_center=(0.25, -0.5), obstacle_radius=0.7)
    rng = np.random.default_rng(5)
    for s in sampling.STRATA:
        b = sampling.sample(s, 40, rng, prm)
        u = cv.safety_filter(b.p, b.v, b.u_nom, prm)
        res, bound, _ = rounding.ecbf_residual(b.p, b.v, u, prm.lam, prm.obstacle_center, prm.obstacle_radius,
                                               dtype=dtype)
        for i in range(len(b)):
            if not np.isfinite(bound[i]):
                assert dtype is np.float64  # only float64 gives up (out-of-range inputs)
                continue
            exact = _exact_residual(b.p[i], b.v[i], u[i], prm)
            got = Fraction(*res[i].as_integer_ratio())  # exact, also for extended precision
            assert abs(got - exact) <= Fraction(*bound[i].as_integer_ratio()), s


def test_fast_and_extended_classification_agree() -> None:
    rng = np.random.default_rng(9)
    for s in sampling.STRATA:
        b = sampling.sample(s, 400, rng, PRM)
        u = cv.safety_filter(b.p, b.v, b.u_nom, PRM)
        fast, _ = sweeps.classify_residual_fast(b.p, b.v, b.u_nom, u, PRM)
        ext = sweeps.classify_residual(b.p, b.v, b.u_nom, u, PRM)["code"]
        # both rigorous: neither may call a state violated that the other certifies
        assert not np.any((fast == 0) & (ext == 2)) and not np.any((fast == 2) & (ext == 0)), s
        assert np.array_equal(fast >= 3, ext >= 3), s


def test_exact_feasible_matches_fraction() -> None:
    rng = np.random.default_rng(4)
    for s in ("feasibility-boundary", "dyadic", "huge", "tiny", "box"):
        b = sampling.sample(s, 60, rng, PRM)
        for i in range(len(b)):
            got, _ = sweeps._exact_feasible(b.p[i], b.v[i], PRM)
            assert got == feasibility_exact(tuple(b.p[i]), tuple(b.v[i]), PRM), s


def test_classify_feasibility_is_exact() -> None:
    rng = np.random.default_rng(8)
    for s in ("feasibility-boundary", "dyadic", "huge", "tiny"):
        b = sampling.sample(s, 300, rng, PRM)
        dec, _, _, _ = sweeps.classify_feasibility(b.p, b.v, PRM)
        assert np.array_equal(dec, cv.is_feasible(b.p, b.v, PRM)), s


def test_solver_certificates_never_contradict() -> None:
    b = sampling.sample("feasibility-boundary", 3000, np.random.default_rng(2), PRM)
    dec, info = sweeps.solver_feasibility(b.p, b.v, PRM)
    exact = cv.is_feasible(b.p, b.v, PRM)
    decided = dec >= 0
    assert np.array_equal(dec[decided] == 1, exact[decided])
    # undecided only within the solver's tolerance of (18): |delta| below ~1e-10 of the stratum's
    # log-uniform 1e-15..1e-1 offsets, about a third of it
    assert decided.mean() > 0.6
    m, _, na = rounding.feasibility_margin_bound(b.p, b.v, PRM.lam, PRM.u_max, PRM.obstacle_center,
                                                 PRM.obstacle_radius)
    assert np.all(np.abs(m[~decided] / (PRM.u_max * na[~decided])) < 1e-8)
    assert "solved" in info["status"]


def test_search_finds_nothing_on_a_true_property() -> None:
    r = sweeps._search(PRM, lambda s: (False, 0.0, {}), seed=0, max_examples=20)
    assert not r.found and r.examples >= 1 and "no counterexample in" in r.summary()
