"""Tests of cbfverify.conformance and `cbfverify check`: wrong filters are caught, right ones pass."""

from __future__ import annotations

import inspect
import json
import math
import shutil
import subprocess
import sys
import textwrap
from pathlib import Path

import numpy as np
import pytest
from hypothesis import given, settings

from cbfverify import FilterParams, ecbf_constraint, rounding, safety_filter, saturate, scalar_filter
from cbfverify.cli import main
from cbfverify.conformance import (
    CHECKS,
    MAX_STATES,
    STRATA,
    ConformanceReport,
    Counterexample,
    Problem,
    assert_conforms,
    c_filter,
    check_filter,
    check_states,
    states_over_limit,
)
from cbfverify.conformance.tolerance import Tolerance
from cbfverify.errors import InvalidArgument, InvalidShape, InvalidType
from cbfverify.strategies import states as state_strategy

PRM = FilterParams()
N = 20_000  # states per run in most tests: ~1,500 per stratum, ample for the bugs below


# ---- independent implementations, written here in plain numpy ---------------------------------


def make_filter(prm: FilterParams = PRM, *, b_sign: float = -1.0, cross: float = 4.0, eps: float | None = None,
                saturate_last: bool = False, guard_returns_nominal: bool = False):
    """The filter (13)+(16) written from the paper, in another operation order than cbfverify.formulas.

    The keywords inject the bugs of the tests; the defaults give a correct filter.
    """
    eps = prm.eps if eps is None else eps

    def sat(u):
        n = np.hypot(u[:, 0], u[:, 1])
        k = np.where(n > prm.u_max, prm.u_max / np.where(n > 0, n, 1.0), 1.0)
        return u * k[:, None]

    def project(p, v, s):
        d = p - np.asarray(prm.obstacle_center)
        a = 2.0 * d
        d2 = d[:, 0] ** 2 + d[:, 1] ** 2
        lam = prm.lam
        b = b_sign * (2.0 * (v[:, 0] ** 2 + v[:, 1] ** 2) + cross * lam * (d[:, 0] * v[:, 0] + d[:, 1] * v[:, 1])
                      + lam**2 * d2 - lam**2 * prm.obstacle_radius**2)
        a2 = 4.0 * d2
        with np.errstate(divide="ignore", invalid="ignore"):
            mu = np.maximum((b - a[:, 0] * s[:, 0] - a[:, 1] * s[:, 1]) / a2, 0.0)
        guard = a2 < eps
        mu = np.where(guard, 0.0, mu)
        out = s + mu[:, None] * a
        return out, guard

    def f(p, v, u):
        if saturate_last:
            out, _ = project(p, v, u)
            return sat(out)
        s = sat(u)
        out, guard = project(p, v, s)
        if guard_returns_nominal:
            out = np.where(guard[:, None], u, out)
        return out

    return f


def scalar_python_filter(prm: FilterParams = PRM, cross: float = 4.0):
    """The filter as six floats in, a pair out, in pure Python (another order again)."""
    lam, umax, r, eps = prm.lam, prm.u_max, prm.obstacle_radius, prm.eps
    ox, oy = prm.obstacle_center

    def f(px, py, vx, vy, ux, uy):
        n = math.hypot(ux, uy)
        if n > umax:
            ux, uy = ux * (umax / n), uy * (umax / n)
        dx, dy = px - ox, py - oy
        ax, ay = dx + dx, dy + dy
        b = -(lam * lam * (dx * dx + dy * dy - r * r) + cross * lam * (dx * vx + dy * vy) + 2 * (vx * vx + vy * vy))
        a2 = ax * ax + ay * ay
        if a2 >= eps:
            mu = (b - (ax * ux + ay * uy)) / a2
            if mu > 0:
                return ux + mu * ax, uy + mu * ay
        return ux, uy

    return f


def derived_bound(p: np.ndarray, v: np.ndarray, u_nom: np.ndarray, prm: FilterParams = PRM) -> np.ndarray:
    r"""The reference's derived rounding bound :math:`B` of (14) per state, from :mod:`cbfverify.rounding`.

    :func:`cbfverify.rounding.filter_error_bound` at the float offset, velocity, saturated command
    and clipped multiplier: the derivation the strict model cites, evaluated here in plain Python
    rather than by the checker's compiled batch, so that a test built on it does not move with the
    checker's own arithmetic of the tolerance.
    """
    s = saturate(u_nom, prm.u_max)
    a, b = ecbf_constraint(p, v, prm)
    ox, oy = prm.obstacle_center
    out = np.empty(len(p))
    for i in range(len(p)):
        a2 = a[i, 0] * a[i, 0] + a[i, 1] * a[i, 1]
        mu = max((b[i] - (a[i, 0] * s[i, 0] + a[i, 1] * s[i, 1])) / a2, 0.0)
        out[i] = rounding.filter_error_bound(p[i, 0] - ox, p[i, 1] - oy, v[i, 0], v[i, 1], s[i, 0], s[i, 1], mu,
                                             math.hypot(u_nom[i, 0], u_nom[i, 1]), prm.lam, prm.u_max,
                                             prm.obstacle_radius, math.sqrt)
    return out


def unit_normal(p: np.ndarray, v: np.ndarray, prm: FilterParams = PRM) -> np.ndarray:
    """:math:`A / \\|A\\|` per state: the direction in which the ECBF constraint ``A u >= b`` gains slack."""
    a, _ = ecbf_constraint(p, v, prm)
    return a / np.hypot(a[:, 0], a[:, 1])[:, None]


#: States where the projection (14) is active and the derived bound B is ~100x an ulp of the answer
#: (|p| ~ 1e3, b ~ 1e5..1e6: B ~ 1e-12 against ulps ~ 1e-14), so that an offset of a fraction or a
#: small multiple of a tolerance is not lost to the rounding of the offset (half an ulp: < 1.5 %).
PROJECTED = (np.array([[0.0, -1000.0], [30.0, -700.0], [-250.0, 400.0]]),
             np.array([[0.0, 600.0], [-10.0, 400.0], [100.0, -150.0]]),
             np.array([[0.5, 0.3], [3.0, -1.0], [-0.2, 0.1]]))


def assert_real_counterexample(bad, report: ConformanceReport, prm: FilterParams = PRM) -> None:
    """The counterexample must really fail: the wrong filter, re-run on it, is far from the reference."""
    assert not report.passed
    c = report.counterexample
    assert isinstance(c, Counterexample)
    p, v, u = (np.array([x]) for x in (c.p, c.v, c.u_nom))
    got = np.asarray(bad(p, v, u))[0]
    ref = safety_filter(p, v, u, prm)[0]
    assert np.array_equal(got, np.array(c.got))
    assert np.array_equal(ref, np.array(c.expected)) or c.expected in {tuple(ref)}  # expected is the reference
    err = math.hypot(*(got - ref))
    assert err == pytest.approx(c.error, rel=1e-12, abs=0.0)
    assert err > c.tolerance
    assert c.error_over_tolerance > 1.0
    assert set(c.failed_checks) <= set(CHECKS) and c.failed_checks
    assert report.recheck(bad)
    # The check re-derives the same verdict on the single state.
    assert not check_states(bad, p, v, u, prm, shrink=False).passed


# ---- correct implementations pass ------------------------------------------------------------


def test_independent_numpy_filter_passes_default_sweep():
    rep = check_filter(make_filter())  # default: 100,000 states over every stratum
    assert rep.passed, rep.summary()
    assert rep.counterexample is None
    assert rep.worst_error <= 1.0
    assert {s.stratum for s in rep.per_stratum} == set(STRATA)
    assert sum(s.states for s in rep.per_stratum) == 100_000
    # Rare regions are judged, not skipped: every stratum but "huge" keeps most of its states.
    for s in rep.per_stratum:
        if s.stratum != "huge":
            assert s.judged >= 0.8 * s.states, s


def test_reference_itself_passes():
    rep = check_filter(safety_filter, states=N)
    assert rep.passed, rep.summary()


def test_scalar_mode_passes_for_reference_scalar_path_and_python_port():
    assert check_filter(scalar_filter(PRM), PRM, states=5_000, scalar=True).passed
    assert check_filter(scalar_python_filter(), PRM, states=5_000, scalar=True).passed


def test_more_accurate_implementation_passes():
    # Evaluated in extended precision (x87 long double where available) and rounded once at
    # the end: rounds differently from the reference, and less; the model must accept it.
    f = make_filter()

    def extended(p, v, u):
        ld = np.longdouble
        return np.asarray(f(p.astype(ld), v.astype(ld), u.astype(ld)), dtype=np.float64)

    assert check_filter(extended, states=N).passed


def test_states_beyond_the_float64_range_are_counted_not_run():
    good = make_filter()

    def refuses_huge(p, v, u):
        if np.any(np.abs(np.hstack([p, v, u])) > 1e160):
            raise OverflowError("beyond my range")
        return good(p, v, u)

    rep = check_filter(refuses_huge, states=N)
    assert rep.passed, rep.summary()
    huge = next(s for s in rep.per_stratum if s.stratum == "huge")
    assert huge.beyond_range > 0.9 * huge.states and rep.beyond_range >= huge.beyond_range


def test_other_parameters():
    prm = FilterParams(lam=2.5, u_max=0.7, obstacle_center=(3.0, -1.25), obstacle_radius=0.4, eps=1e-8)
    assert check_filter(make_filter(prm), prm, states=N, seed=3).passed
    # The same implementation judged against the wrong parameters does not conform.
    rep = check_filter(make_filter(prm), PRM, states=N, seed=3)
    assert_real_counterexample(make_filter(prm), rep)


# ---- wrong implementations are caught with real, shrunk counterexamples --------------------------


@pytest.mark.parametrize("bug", ["b-sign", "saturate-after-project", "3-lambda", "guard-returns-nominal"])
def test_wrong_filters_are_caught(bug):
    bad = {
        "b-sign": make_filter(b_sign=+1.0),
        "saturate-after-project": make_filter(saturate_last=True),
        "3-lambda": make_filter(cross=3.0),
        "guard-returns-nominal": make_filter(guard_returns_nominal=True),
    }[bug]
    rep = check_filter(bad, states=N, seed=1)
    assert_real_counterexample(bad, rep)
    assert rep.failures > 0 and rep.failures_by_check["reference"] > 0


def test_safeguard_threshold_too_large_is_found_in_its_small_disk():
    # eps = 1e-6 instead of 1e-10: wrong only where 1e-10 <= ||A||^2 < 1e-6, |p - p_o| < 5e-4.
    bad = make_filter(eps=1e-6)
    rep = check_filter(bad, states=N, seed=2)
    assert_real_counterexample(bad, rep)
    c = rep.counterexample
    a2 = 4 * (c.p[0] ** 2 + c.p[1] ** 2)
    assert 1e-10 <= a2 < 1e-6
    # Found by the rare-region strata, not by the bulk.
    by = {s.stratum: s.failures for s in rep.per_stratum}
    assert by["safeguard-threshold"] > 0 and by["box"] == 0


def test_counterexample_is_shrunk():
    bad = make_filter(cross=3.0)
    rep = check_filter(bad, states=N, seed=1)
    c = rep.counterexample
    # Locally minimal: every coordinate is 0 or has few significant digits.
    for x in (*c.p, *c.v, *c.u_nom):
        assert x == 0.0 or len(repr(abs(x)).split("e")[0].replace(".", "").strip("0")) <= 3, c
    unshrunk = check_filter(bad, states=N, seed=1, shrink=False).counterexample
    assert unshrunk != c


def test_tolerance_is_tight_enough_to_see_a_1e_12_perturbation():
    good = make_filter()

    def perturbed(p, v, u):
        return good(p, v, u) * (1 + 1e-12)

    rep = check_filter(perturbed, states=N)
    assert_real_counterexample(perturbed, rep)


def test_same_seed_same_report():
    bad = make_filter(cross=3.0)
    a = check_filter(bad, states=5_000, seed=7).to_dict()
    b = check_filter(bad, states=5_000, seed=7).to_dict()
    a.pop("seconds"), b.pop("seconds")
    assert a == b


def test_states_on_which_the_filter_raises_are_failures():
    good = make_filter()

    def fragile(p, v, u):
        if np.any(np.hypot(p[:, 0], p[:, 1]) < 1e-3):
            raise ZeroDivisionError("too close")
        return good(p, v, u)

    rep = check_filter(fragile, states=5_000)
    assert not rep.passed
    assert rep.counterexample.raised.startswith("ZeroDivisionError")
    assert math.isnan(rep.counterexample.got[0])
    # The states of a raising batch that answer alone, and in a batch without the raising ones,
    # are judged on their answers: the failures are the states it raises on, a systematic class.
    assert rep.classification != "batch-dependent"


def test_a_filter_that_raises_on_every_batch_does_not_conform():
    # A filter that answers one state (and the probe's few) but raises on a real batch: every
    # state answers alone, so nothing explains the batch's exception but the batch itself.
    good = make_filter()

    def batch_shy(p, v, u):
        if len(p) > 4:
            raise RuntimeError("batched call not supported")
        return good(p, v, u)

    rep = check_filter(batch_shy, states=2_000)
    assert not rep.passed and rep.failures > 0
    assert rep.classification == "batch-dependent"
    assert "raised in a batch of" in rep.counterexample.raised and "not alone" in rep.counterexample.raised
    assert "RuntimeError: batched call not supported" in rep.counterexample.raised


def test_a_scalar_filter_that_raises_on_some_states_fails_those_states_alone():
    # A review: a scalar port correct everywhere but at p = p_o exactly (mu computed before the
    # safeguard: ZeroDivisionError) had 993 of 1,000 states failed as "raised in a batch", classified
    # batch-dependent. A scalar filter is called one state at a time: only the raising states fail.
    sf = scalar_filter(PRM)

    def centre_shy(px, py, vx, vy, ux, uy):
        if px == 0.0 and py == 0.0:
            raise ZeroDivisionError("float division by zero")
        return sf(px, py, vx, vy, ux, uy)

    rng = np.random.default_rng(3)
    p = rng.uniform(-3, 3, (60, 2))
    p[::10] = 0.0  # 6 states at the centre
    v, u = rng.uniform(-1, 1, (60, 2)), rng.uniform(-3, 3, (60, 2))
    rep = check_states(centre_shy, p, v, u, PRM, scalar=True)
    assert rep.failures == 6 and rep.classification != "batch-dependent", rep.summary()
    assert "ZeroDivisionError" in rep.counterexample.raised and "in a batch" not in rep.counterexample.raised


def test_a_batch_that_raises_without_its_raising_states_fails_them_too():
    # Raises near the centre (for the whole batch, as vectorised code does) and on any batch of
    # more than 4 states: the batch of the states that answer alone raises too, so they fail.
    good = make_filter()

    def both(p, v, u):
        if np.any(np.hypot(p[:, 0], p[:, 1]) < 1e-3):
            raise ZeroDivisionError("too close")
        if len(p) > 4:
            raise RuntimeError("batched call not supported")
        return good(p, v, u)

    rep = check_filter(both, states=5_000)
    assert not rep.passed
    assert rep.failure_classes["pass_alone"] > 0 and rep.classification == "batch-dependent"


# ---- property checks and strategies in a user's own test suite -----------------------------------


@settings(max_examples=60, database=None, deadline=None)
@given(state_strategy(PRM))
def test_assert_conforms_with_public_strategies(s):
    assert_conforms(make_filter(), s.p, s.v, s.u_nom, PRM)


def test_assert_conforms_raises_on_a_wrong_filter():
    p, v, u = np.array([[0.0, -6.0]]), np.array([[0.0, 3.0]]), np.array([[0.0, 0.0]])
    with pytest.raises(AssertionError, match="DOES NOT CONFORM"):
        assert_conforms(make_filter(cross=3.0), p, v, u, PRM)


@pytest.mark.parametrize("late", [True, False])
def test_the_safeguard_band_excuses_rounding_of_the_threshold_and_no_more(late: bool) -> None:
    """A safeguard threshold off by 1e-12 relative fails at ||A||^2 = eps (1 +- 1e-13), outside the band.

    Mutant caught: the band around ``||A||^2 = eps`` in which either branch of (16) is accepted
    (``reference._BAND = gamma_16``, ~1.8e-15 relative) widened 2**20 times (~1.9e-9) passed every
    test: the other safeguard tests are off by a factor 1e4 (eps = 1e-6 for 1e-10), far outside any
    band. Here the filter guards at eps (1 + 1e-12) (``late``: unprojected where it must project)
    or at eps (1 - 1e-12) (projects where the safeguard must act); the states lie 1e-13 and 3e-13
    relative from eps on the wrong side, 56 and 170 bands out, and the two branches differ by ~1e5
    (mu ~ b / eps with b ~ lam^2 r^2 = 1 at the centre).
    """
    eps = PRM.eps
    bad = make_filter(eps=eps * (1 + 1e-12) if late else eps * (1 - 1e-12))
    rel = np.array([1e-13, 3e-13]) * (1.0 if late else -1.0)
    dx = np.sqrt(eps * (1 + rel)) / 2
    p = np.stack([dx, np.zeros_like(dx)], axis=1)
    a2 = 4 * dx * dx
    # The states are where they are meant to be: on the filter's wrong side, outside the real band.
    assert ((a2 >= eps) & (a2 < eps * (1 + 1e-12)) if late else (a2 < eps) & (a2 >= eps * (1 - 1e-12))).all()
    assert (np.abs(a2 - eps) > 10 * rounding.gamma(16) * eps).all()
    v, u = np.zeros_like(p), np.tile([0.5, 0.3], (len(p), 1))
    rep = check_states(bad, p, v, u, PRM, shrink=False)
    assert rep.states_checked == len(p) and rep.failures == len(p), rep.summary()
    for good in (make_filter(), safety_filter):
        assert check_states(good, p, v, u, PRM, shrink=False).passed


def test_the_ecbf_check_fires_beyond_its_slack_and_names_the_constraint() -> None:
    """An output 3x the ECBF check's slack on the infeasible side fails ``ecbf-constraint`` itself.

    Mutant caught: the slack of the ECBF property check (``reference._property_ratios``'s
    ``slack_c``) multiplied by 10 passed every test: the verdict does not move (by design the slack
    covers the reference comparison's tolerance, so an output failing this check fails the
    reference too), but the report's ``failures_by_check`` and the counterexample's
    ``failed_checks`` -- what the report says is wrong -- lose the constraint. The slack is the
    package docstring's ||A|| (tau + B) + E_b + gamma_5 (|A_x u_x| + |A_y u_y| + |b|), with
    tau = 4 B + 2 ulp, B and E_b from cbfverify.rounding; the output is pushed along -A / ||A||.
    """
    p, v, u = PROJECTED

    def inward(p_, v_, u_):
        ref = safety_filter(p_, v_, u_, PRM)
        a, b = ecbf_constraint(p_, v_, PRM)
        na = np.hypot(a[:, 0], a[:, 1])
        bnd = derived_bound(p_, v_, u_)
        tau = 4.0 * bnd + 2.0 * np.spacing(np.abs(ref).max(axis=1))
        d = p_ - np.asarray(PRM.obstacle_center)
        eb = rounding.b_error_bound(d[:, 0], d[:, 1], v_[:, 0], v_[:, 1], PRM.lam, PRM.obstacle_radius)
        slack = na * (tau + bnd) + eb + rounding.gamma(5) * (np.abs(a * ref).sum(axis=1) + np.abs(b))
        return ref - (3.0 * slack / na)[:, None] * unit_normal(p_, v_)

    rep = check_states(inward, p, v, u, PRM, shrink=False)
    assert rep.failures_by_check["ecbf-constraint"] == len(p), rep.summary()
    assert "ecbf-constraint" in rep.counterexample.failed_checks
    assert check_states(safety_filter, p, v, u, PRM, shrink=False).passed


def test_the_nearest_point_check_fires_where_the_constraint_is_inactive() -> None:
    """Where A sat(u_nom) > b strictly, an output moved along +A by 3x the check's scale fails ``nearest-point``.

    Mutant caught: the nearest-point check's inactive case (where the constraint is inactive the
    output must be the saturated nominal: ``|u - sat(u_nom)| <= s``) dropped passed every test. The
    move is along A / ||A||, into the feasible side, so the remaining parts of the check (a
    perpendicular or a backward component) see nothing; as with the ECBF check the verdict is the
    reference's too, and what the mutant loses is the check named in ``failures_by_check`` and in
    the counterexample. The scale is the package docstring's s = tau + B + E_sat + gamma_4 |w|
    with tau = 4 E_sat + 2 ulp (the reference's bound where nothing is projected is E_sat's).
    The states move away from the obstacle: b ~ -20..-60 against A sat(u_nom) of a few units.
    """
    p = np.array([[3.0, 0.0], [0.0, -2.5], [-4.0, 1.0]])
    v = np.array([[1.0, 0.2], [0.3, -1.0], [-1.5, 0.5]])
    u = np.array([[0.5, 0.3], [-0.4, 0.2], [0.1, -0.6]])
    a, b = ecbf_constraint(p, v, PRM)
    assert (a[:, 0] * u[:, 0] + a[:, 1] * u[:, 1] > b + 1.0).all()  # inactive, by far

    def pushed(p_, v_, u_):
        s = saturate(u_, PRM.u_max)
        esat = np.array([rounding.saturation_error_bound(math.hypot(*x), PRM.u_max) for x in u_])
        tau = 4.0 * esat + 2.0 * np.spacing(np.abs(s).max(axis=1))
        scale = tau + derived_bound(p_, v_, u_) + esat
        w = 3.0 * scale / (1 - 3.0 * rounding.gamma(4))  # |w| = 3 (scale + gamma_4 |w|)
        return s + w[:, None] * unit_normal(p_, v_)

    rep = check_states(pushed, p, v, u, PRM, shrink=False)
    assert rep.failures_by_check["nearest-point"] == len(p), rep.summary()
    assert "nearest-point" in rep.counterexample.failed_checks
    assert rep.failures_by_check["ecbf-constraint"] == 0
    assert check_states(safety_filter, p, v, u, PRM, shrink=False).passed


def test_property_checks_fire_without_reference_disagreement_being_the_only_signal():
    # Output pushed across A (perpendicular): violates "nearest point" although A u >= b still holds.
    good = make_filter()

    def sideways(p, v, u):
        out = good(p, v, u)
        d = p - np.asarray(PRM.obstacle_center)
        perp = np.stack([-d[:, 1], d[:, 0]], axis=1)
        return out + 1e-6 * perp

    rep = check_filter(sideways, states=5_000)
    assert rep.failures_by_check["nearest-point"] > 0
    # A filter that never projects violates the ECBF constraint.
    rep2 = check_filter(lambda p, v, u: make_filter(eps=np.inf)(p, v, u), states=5_000)
    assert rep2.failures_by_check["ecbf-constraint"] > 0


# ---- usage errors -----------------------------------------------------------------------------


def test_usage_errors():
    with pytest.raises(InvalidType):
        check_filter(42)  # type: ignore[arg-type]
    with pytest.raises(InvalidArgument, match="signature"):
        check_filter(lambda p, v: p)  # wrong arity
    with pytest.raises(InvalidShape, match=r"shape \(4,\)"):
        check_filter(lambda p, v, u: p[:, 0])
    with pytest.raises(InvalidArgument):
        check_filter(make_filter(), states=0)
    with pytest.raises(InvalidArgument):
        check_filter(make_filter(), strata=["nowhere"])
    with pytest.raises(InvalidArgument):
        ConformanceReport(passed=True, params=PRM, seed=0, states_checked=1, per_stratum=(), failures=1,
                          failures_by_check={}, worst_error=2.0, worst_abs_error=1.0, counterexample=None)


# ---- C implementations through ctypes -----------------------------------------------------------

C_DIR = Path(__file__).parent / "c"


def _build(out: Path, name: str, *sources: str, flags: tuple[str, ...] = ()) -> Path:
    """``out/lib<name>.so`` from ``tests/c/<source>.c`` files (the test is skipped without a C compiler)."""
    cc = shutil.which("cc") or shutil.which("gcc") or shutil.which("clang")
    if cc is None:
        pytest.skip("no C compiler (cc, gcc or clang) on PATH: the ctypes path is not tested")
    lib = out / f"lib{name}.so"
    subprocess.run([cc, "-O2", *flags, "-fPIC", "-shared", *(str(C_DIR / f"{src}.c") for src in sources),
                    "-o", str(lib), "-lm"], check=True, capture_output=True)
    return lib


@pytest.fixture(scope="module")
def c_libs(tmp_path_factory):
    out = tmp_path_factory.mktemp("clib")
    return {name: _build(out, name, name) for name in ("ref_filter", "broken_filter")}


def test_c_reference_passes_and_broken_fails(c_libs):
    good = c_filter(c_libs["ref_filter"], "cbf_filter", PRM)
    assert check_filter(good, PRM, states=N).passed
    bad = c_filter(c_libs["broken_filter"], "cbf_filter_broken", PRM)
    assert_real_counterexample(bad, check_filter(bad, PRM, states=N))
    # The C port with other parameters receives them through its params array.
    prm = FilterParams(lam=0.5, u_max=3.0, obstacle_center=(1.0, 2.0), obstacle_radius=2.0)
    assert check_filter(c_filter(c_libs["ref_filter"], "cbf_filter", prm), prm, states=5_000).passed


def test_a_c_filter_that_writes_into_its_params_is_named(tmp_path):
    # A review: a correct C port that wrote lam = 99 into its (const) params after each call was
    # judged on later calls with lam = 99, and its counterexample did not reproduce alone. Each call
    # gets a fresh copy now, and a write into it is the call's error, naming params (on the probe
    # batch: a usage error).
    lib = _build(tmp_path, "writes_params", "writes_params", "ref_filter")
    f = c_filter(lib, "cbf_filter_writes_params", PRM)
    with pytest.raises(RuntimeError, match=r"wrote into params .*\[1\.0, 2\.0.* became \[99\.0"):
        f(np.array([[3.0, 0.5]]), np.array([[0.0, 0.0]]), np.array([[1.0, 0.0]]))
    with pytest.raises(InvalidArgument, match="wrote into params"):  # the probe batch: a usage error, exit 2
        check_filter(f, PRM, states=2_000, shrink=False)


def test_a_c_filter_writing_outside_its_arrays_is_named(tmp_path):
    # A review: a C port writing one state past u_out (or into a const input) went unnoticed, or
    # was caught only by glibc's abort. Each array lies between guard words, compared after the
    # call with the inputs: the call is the filter's error, naming the array.
    lib = _build(tmp_path, "out_of_bounds", "out_of_bounds", "ref_filter")
    p, v = np.array([[3.0, 0.5], [2.5, -1.0]]), np.array([[0.0, 0.0], [-1.0, 0.2]])
    u = np.array([[1.0, 0.0], [1.0, 0.5]])
    cases = {"cbf_filter_overrun": r"wrote outside u_out \(2 x 2 doubles\): 2 double\(s\) past its end",
             "cbf_filter_underrun": r"wrote outside u_out \(2 x 2 doubles\): 1 double\(s\) before its start",
             "cbf_filter_writes_input": r"wrote into u_nom \(const double \*\): element \[1, 1\]"}
    for symbol, message in cases.items():
        u0 = u.copy()
        with pytest.raises(RuntimeError, match=message):
            c_filter(lib, symbol, PRM)(p, v, u)
        assert (u == u0).all()  # the caller's array is not the one written
        with pytest.raises(InvalidArgument, match=message.split(" \\(")[0]) as err:  # the probe batch: exit 2
            check_filter(c_filter(lib, symbol, PRM), PRM, states=500, shrink=False)
        assert "expected the signature" not in str(err.value)  # its signature is right


def test_c_load_errors(c_libs, tmp_path):
    with pytest.raises(InvalidArgument, match="cannot load"):
        c_filter(tmp_path / "missing.so", "cbf_filter")
    with pytest.raises(InvalidArgument, match="no symbol"):
        c_filter(c_libs["ref_filter"], "no_such_function")


def test_fast_math_library_is_refused_in_a_subprocess(tmp_path):
    # -ffast-math links crtfastmath, which turns on flush-to-zero for the whole process when
    # the library loads; run in a subprocess so that this test process keeps IEEE arithmetic.
    # --in-process: the library is loaded in the checking process itself, which must refuse it
    # (isolated, the default, it loads in the child: tests/test_conformance_isolation.py).
    lib = _build(tmp_path, "fast", "ref_filter", flags=("-ffast-math",))
    code = ("import sys; from cbfverify.cli import main; "
            f"sys.exit(main(['check', '--c-library', {str(lib)!r}, '--symbol', 'cbf_filter', '--states', '500', "
            "'--in-process']))")
    res = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True)
    if res.returncode == 0:
        pytest.skip("this platform's -ffast-math does not enable flush-to-zero at load time")
    assert res.returncode == 1, res.stderr
    assert "flush-to-zero" in res.stderr and "Traceback" not in res.stderr


def test_cli_c_library(c_libs, tmp_path, capsys):
    assert main(["check", "--c-library", str(c_libs["ref_filter"]), "--symbol", "cbf_filter",
                 "--states", "5000"]) == 0
    js = tmp_path / "c.json"
    assert main(["check", "--c-library", str(c_libs["broken_filter"]), "--symbol", "cbf_filter_broken",
                 "--states", "5000", "--json", str(js)]) == 1
    assert json.loads(js.read_text())["passed"] is False
    assert main(["check", "--c-library", str(c_libs["ref_filter"]), "--symbol", "nope"]) == 2
    assert "no symbol" in capsys.readouterr().err


# ---- the CLI --------------------------------------------------------------------------------


@pytest.fixture
def user_module(tmp_path, monkeypatch):
    """A user's module in the current directory (not installed): `cbfverify check` must find it."""
    (tmp_path / "my_port.py").write_text(textwrap.dedent("""
        import numpy as np
        from tests_conformance_helper import make_filter
        good = make_filter()
        bad = make_filter(cross=3.0)
        not_callable = 3
        def scalar_good(px, py, vx, vy, ux, uy):
            out = good(np.array([[px, py]]), np.array([[vx, vy]]), np.array([[ux, uy]]))[0]
            return float(out[0]), float(out[1])
    """))
    helper = tmp_path / "tests_conformance_helper.py"
    helper.write_text("import numpy as np\nfrom cbfverify import FilterParams\nPRM = FilterParams()\n\n\n"
                      + inspect.getsource(make_filter))
    monkeypatch.chdir(tmp_path)
    monkeypatch.setattr(sys, "path", [p for p in sys.path if p not in ("", str(tmp_path))])
    for name in ("my_port", "tests_conformance_helper"):
        sys.modules.pop(name, None)
    yield tmp_path
    for name in ("my_port", "tests_conformance_helper"):
        sys.modules.pop(name, None)


def test_cli_exit_statuses_and_json(user_module, capsys):
    js = user_module / "out.json"
    assert main(["check", "my_port:good", "--states", "5000", "--json", str(js)]) == 0
    data = json.loads(js.read_text())
    assert data["passed"] is True and data["counterexample"] is None
    assert main(["check", "my_port:bad", "--states", "5000", "--seed", "4", "--json", str(js)]) == 1
    data = json.loads(js.read_text())
    assert set(data) >= {"passed", "states_checked", "worst_error", "counterexample", "per_stratum"}
    assert data["passed"] is False and data["worst_error"] > 1
    assert set(data["counterexample"]) >= {"p", "v", "u_nom", "expected", "got"}
    assert all(len(data["counterexample"][k]) == 2 for k in ("p", "v", "u_nom", "expected", "got"))
    assert set(data["per_stratum"]) == set(STRATA)
    assert sum(s["judged"] for s in data["per_stratum"].values()) == data["states_checked"]
    assert main(["check", "my_port:scalar_good", "--scalar", "--states", "2000"]) == 0
    out = capsys.readouterr().out
    assert "CONFORMS" in out and "DOES NOT CONFORM" in out


@pytest.mark.parametrize("argv, message", [
    (["check", "no_such_module_xyz:f"], "no module named 'no_such_module_xyz'"),
    (["check", "my_port:missing"], "has no attribute 'missing'"),
    (["check", "my_port:not_callable"], "my_port:not_callable is an int, not a callable"),
    (["check", "my_port"], "MODULE:FUNCTION"),
    (["check"], "nothing to check"),
    (["check", "my_port:good", "--c-library", "x.so", "--symbol", "f"], "not both"),
    (["check", "--c-library", "x.so"], "go together"),
    (["check", "--c-library", "missing.so", "--symbol", "f"], "cannot load"),
    (["check", "my_port:good", "--lam", "-1"], "lam=-1.0"),
    (["check", "my_port:good", "--scalar"], "signature"),
    # The CLI names its options, not the library's parameter (scalar=True is not available with a scene).
    (["check", "my_port:good", "--scalar", "--scene", "scene.json"], "error: --scalar is not available with --scene: "),
])
def test_cli_usage_errors_exit_2_with_one_line(user_module, capsys, argv, message):
    (user_module / "scene.json").write_text('{"obstacles": [{"center": [0, 0], "radius": 1}]}')
    assert main(argv) == 2
    err = capsys.readouterr().err
    assert message in err
    assert "Traceback" not in err and len(err.strip().splitlines()) == 1


def test_cli_as_a_subprocess_finds_the_module_in_the_current_directory(user_module):
    exe = Path(sys.executable).with_name("cbfverify")
    if not exe.exists():
        pytest.skip(f"console script not installed next to {sys.executable}")
    res = subprocess.run([str(exe), "check", "my_port:bad", "--states", "2000"], cwd=user_module,
                         capture_output=True, text=True)
    assert res.returncode == 1, res.stderr
    res = subprocess.run([str(exe), "check", "nowhere_mod:f"], cwd=user_module, capture_output=True, text=True)
    assert res.returncode == 2 and "Traceback" not in res.stderr


def test_huge_u_max_is_not_an_internal_error():
    # u_max**2 once overflowed in the reference's triage (OverflowError, exit 3) for u_max > ~1.3e154.
    from cbfverify.cli import main

    rc = main(["check", "cbfverify:safety_filter", "--problem", "qp", "--u-max", "1e200", "--states", "2000",
               "--in-process", "--no-progress"])
    assert rc in (0, 1)


def test_check_json_path_is_checked_first_and_dash_is_stdout(tmp_path, capsys):
    from cbfverify.cli import main

    # A missing folder: exit 2 before the sweep (the JSON is never written).
    assert main(["check", "cbfverify:safety_filter", "--states", "500", "--in-process", "--no-progress",
                 "--json", str(tmp_path / "missing" / "r.json")]) == 2
    assert "--json" in capsys.readouterr().err
    # '-': the JSON report alone on stdout, the summary on stderr.
    assert main(["check", "cbfverify:safety_filter", "--states", "500", "--in-process", "--no-progress",
                 "--json", "-"]) == 0
    out = capsys.readouterr().out
    assert json.loads(out)["passed"] is True


def _check_never_run(*args, **kwargs):  # type: ignore[no-untyped-def]
    raise AssertionError("the check started although its options are refused")


@pytest.mark.parametrize("argv, message", [
    # --states 1e12 was an exit 3 (877 GiB could not be allocated); --timeout 1e300 overflowed the wait
    (["--states", "1e12"], r"--states 1,000,000,000,000 is above MAX_STATES = 10,000,000: .* [0-9.e+]+ GB of memory"),
    (["--states", "10000001"], "MAX_STATES = 10,000,000"),
    (["--timeout", "1e300"], r"--timeout 1e\+300 is above 604,800 s \(a week\)"),
    (["--stratum", "box", "--stratum", "far", "--stratum", "box"], "--stratum box far box lists a value twice: box"),
    # A second --scene replaced the first silently (the check ran on b.json alone); so did every
    # single-valued option: each is refused when given twice.
    (["--scene", "{tmp}/scene.json", "--scene", "{tmp}/b.json"],
     r"^cbfverify check: error: --scene \S+scene.json --scene \S+b.json: --scene is given twice, give it once"),
    (["--seed", "1", "--seed", "2", "--seed", "3"], "--seed 1 --seed 2 --seed 3: --seed is given 3 times"),
    (["--input-box", "1", "1", "--input-box", "2", "2"], "--input-box 1.0 1.0 --input-box 2.0 2.0: --input-box is"),
    (["--json", "-", "--json", "{tmp}/r.json"], "--json is given twice"),
    (["--solver-tolerance", "1e-6", "--solver-tolerance", "1e-3"], "--solver-tolerance is given twice"),
    (["--problem", "qp", "--problem", "joint"], "--problem is given twice"),
    (["--json", "{tmp}/scene.json", "--scene", "{tmp}/scene.json"], "is the input --scene"),
    (["--json", "{tmp}/lib.so"], "is the input --c-library"),
    (["--json", ""], "--json '': empty path"),
])
def test_cli_refuses_sizes_repeats_and_inputs_as_outputs_before_any_work(argv, message, tmp_path, monkeypatch,
                                                                        capsys):
    import re

    import cbfverify.conformance as conformance_pkg

    monkeypatch.setattr(conformance_pkg, "check_filter", _check_never_run)
    (tmp_path / "scene.json").write_text('{"obstacles": [{"center": [0, 0], "radius": 1}]}')
    (tmp_path / "lib.so").write_text("not a library")
    target = ["--c-library", str(tmp_path / "lib.so"), "--symbol", "f"] if "lib.so" in " ".join(argv) else \
        ["cbfverify:safety_filter"]
    assert main(["check", *target, *(a.replace("{tmp}", str(tmp_path)) for a in argv)]) == 2
    err = capsys.readouterr().err
    assert re.search(message, err), err
    assert "Traceback" not in err and len(err.strip().splitlines()) == 1
    assert (tmp_path / "scene.json").read_text().startswith('{"obstacles"')  # the inputs are untouched
    assert (tmp_path / "lib.so").read_text() == "not a library"


def test_check_filter_refuses_the_states_check_refuses_with_the_memory_they_would_take():
    # Only the CLI's --states had a limit: check_filter(fn, states=10**12) tried to allocate 460 TB.
    with pytest.raises(InvalidArgument, match=r"^states=1,000,000,000,000 is above MAX_STATES = 10,000,000: "
                                              r".* 460 bytes each: 4.6e\+05 GB of memory$"):
        check_filter(_check_never_run, states=10**12)
    with pytest.raises(InvalidArgument, match="MAX_STATES"):
        check_filter(_check_never_run, states=MAX_STATES + 1)
    assert states_over_limit(MAX_STATES) is None  # the limit itself is allowed, by the CLI too (one constant)


def test_cli_help_states_the_limits(capsys):
    with pytest.raises(SystemExit):
        main(["check", "--help"])
    text = " ".join(capsys.readouterr().out.split())
    assert "at most 10,000,000, about 4.6 GB of memory" in text and "at most 604,800, a week" in text


def test_a_slack_safeguard_at_ordinary_offsets_is_found_by_the_near_centre_stratum():
    # A soft safeguard, mu = (b - A s) / (|A|^2 + 1e-24) and no hard guard, checked against the QP (15)
    # (no safeguard, --problem qp; the saturation out of reach): wrong where |A|^2 is not >> 1e-24,
    # i.e. |p - p_o| below ~1e-11 -- ordinary magnitudes (>= 1e-20) that only the near-centre stratum
    # samples (the rest of them at extreme ones, reported apart). The same bug as cbfjax's slack term
    # (docs/conformance.md), written here without JAX.
    prm = FilterParams(u_max=1e150)

    def slack(p, v, u):
        d = p - np.asarray(prm.obstacle_center)
        a = 2.0 * d
        lam = prm.lam
        b = -(2.0 * (v[:, 0] ** 2 + v[:, 1] ** 2) + 4 * lam * (d[:, 0] * v[:, 0] + d[:, 1] * v[:, 1])
              + lam**2 * (d[:, 0] ** 2 + d[:, 1] ** 2) - lam**2 * prm.obstacle_radius**2)
        mu = np.maximum(b - a[:, 0] * u[:, 0] - a[:, 1] * u[:, 1], 0.0) / (a[:, 0] ** 2 + a[:, 1] ** 2 + 1e-24)
        return u + mu[:, None] * a

    rep = check_filter(slack, prm, states=N, seed=3, problem=Problem("qp"))
    by = {s.stratum: s.failures for s in rep.per_stratum}
    assert not rep.passed and by["near-centre"] > 0
    assert rep.classification == "systematic" and not rep.counterexample.extreme
    assert math.hypot(*rep.counterexample.p) < 1e-9  # found where the slack acts, nowhere else
    # Without the stratum every ordinary failure disappears: the bug hid there.
    rest = check_filter(slack, prm, states=N, seed=3, problem=Problem("qp"),
                        strata=[s for s in STRATA if s != "near-centre"])
    assert rest.classification == "extreme-magnitude-only" or rest.passed


# ---- zero judged states, the extreme mask, the classification's figures (review of issue 18) ----


def _nan_filter(p, v, u):  # type: ignore[no-untyped-def]
    return np.full(np.shape(p), np.nan)


def test_zero_judged_states_are_inconclusive_not_a_pass() -> None:
    # 1e300-sized states are beyond cbfverify.multi's domain (the joint problem's reference):
    # nothing is judged, so a NaN filter must not "conform" there.
    p, v, u = [[1e300, 1e300]], [[1e300, 0.0]], [[0.0, 0.0]]
    rep = check_states(_nan_filter, p, v, u, PRM, problem=Problem("joint"))
    assert rep.states_checked == 0 and rep.inconclusive and not rep.passed and rep.verdict == "inconclusive"
    assert "none of the 1 states could be judged (1 beyond the reference's range" in rep.explanation()
    with pytest.raises(AssertionError, match="could be judged"):
        assert_conforms(_nan_filter, p, v, u, PRM, problem=Problem("joint"))
    # One judged state is evidence again: the NaN filter fails on it.
    rep2 = check_states(_nan_filter, [[1e300, 1e300], [-3.0, 0.5]], [[1e300, 0.0], [1.0, 0.0]],
                        [[0.0, 0.0], [1.0, 0.0]], PRM, problem=Problem("joint"), shrink=False)
    assert rep2.states_checked == 1 and rep2.failures == 1 and not rep2.inconclusive


def test_assert_conforms_rejects_unjudged_examples_inside_hypothesis() -> None:
    from hypothesis import strategies as hst
    from hypothesis.errors import Unsatisfiable

    seen: list[float] = []

    @settings(max_examples=20, database=None, deadline=None)
    @given(hst.sampled_from([1e300, -1e300]))
    def only_unjudged(x: float) -> None:
        seen.append(x)
        assert_conforms(_nan_filter, [[x, x]], [[x, 0.0]], [[0.0, 0.0]], PRM, problem=Problem("joint"))

    # Every example is rejected (none passes vacuously), so hypothesis reports the test unsatisfiable.
    with pytest.raises(Unsatisfiable):
        only_unjudged()
    assert seen

    @settings(max_examples=20, database=None, deadline=None)
    @given(hst.sampled_from([1e300, -3.0]))
    def mixed(x: float) -> None:
        assert_conforms(make_filter(), [[x, 0.5]], [[1.0, 0.0]], [[1.0, 0.0]], PRM)

    mixed()  # the judged examples conform; the others are rejected, not failed


def test_the_extreme_mask_looks_at_the_offsets_not_at_p() -> None:
    from cbfverify.conformance.reference import extreme_mask

    c = (2e20, 0.0)
    near = np.array([[2e20 + 2.0**22, 0.0]])  # |p| > 1e20, p - c = 4.2e6: ordinary
    v, u = np.array([[1.0, 0.0]]), np.array([[1.0, 1.0]])
    assert not extreme_mask(near, v, u, [c])[0]
    assert extreme_mask(near, v, u, [(0.0, 0.0)])[0]  # the same p, an obstacle at the origin: extreme
    assert extreme_mask(np.array([[1.0, 0.0]]), np.array([[1e21, 0.0]]), u, [c])[0]  # v extreme


def test_the_classification_quotes_the_ordinary_failures() -> None:
    # Huge errors at an extreme state, small ones at an ordinary state: the systematic class is
    # about the ordinary failures, and its figures must be theirs.
    def f(p, v, u):  # type: ignore[no-untyped-def]
        out = np.array(safety_filter(p, v, u, PRM), dtype=np.float64)
        big = np.abs(np.asarray(p)).max(axis=1) > 1e20
        out[big] = 1e300
        out[~big] += 1e-3
        return out

    rep = check_states(f, [[-3.0, 0.5], [1e30, 1e30]], [[1.0, 0.0], [1.0, 0.0]], [[1.0, 0.0], [0.5, 0.0]], PRM,
                       shrink=False)
    assert rep.failures == 2 and rep.classification == "systematic"
    assert 0 < rep.ordinary_worst_error < rep.worst_error
    assert f"worst {rep.ordinary_worst_error:.3g} x tolerance" in rep.explanation()
    assert rep.to_dict()["ordinary_worst_error"] == rep.ordinary_worst_error


@pytest.mark.parametrize("prm, fragment", [
    (FilterParams(u_max=1e-70), "u_max=1e-70 is outside [1e-60, 1e+60]"),
    (FilterParams(lam=1e70), "lam=1e+70 is outside"),
    (FilterParams(obstacle_radius=1e-70), "obstacle 0 radius=1e-70 is outside"),
])
def test_parameters_outside_multis_domain_are_refused_before_any_work(prm: FilterParams, fragment: str) -> None:
    with pytest.raises(InvalidArgument, match=fragment.replace("[", r"\[").replace("+", r"\+")):
        check_states(make_filter(prm), [[-3.0, 0.5]], [[1.0, 0.0]], [[1.0, 0.0]], prm, problem=Problem("joint"))
    # the paper problem has its own reference, with no such domain: not refused
    check_states(make_filter(prm), [[-3.0, 0.5]], [[1.0, 0.0]], [[1.0, 0.0]], prm)


def test_the_probe_batch_is_drawn_around_the_scene() -> None:
    # A scene far from the origin (inside cbfverify.scene's bounds), lam = 3: states near the origin
    # are outside cbfverify.multi's domain (B_k > 1e120), so a probe drawn there made a correct
    # filter raise and the check blame its signature.
    from cbfverify import multi

    obs = (multi.Obstacle((5e59, 0.0), 1.0),)
    prm = FilterParams(lam=3.0)

    def good(p, v, u, centers, radii):  # type: ignore[no-untyped-def]
        o = [multi.Obstacle(tuple(c), float(r)) for c, r in zip(centers, radii, strict=True)]
        return multi.multi_filter(p, v, u, o, prm).u

    assert not bool(multi.in_range([0.0, 0.0], [1.0, 0.0], obs, prm))
    rep = check_filter(good, prm, states=16, strata=("box",), problem=Problem(obstacles=obs), shrink=False)
    assert rep.failures == 0


def test_a_non_finite_output_is_not_told_that_atol_covers_it() -> None:
    # The exact answer is 0 here (u_nom = 0, the constraint inactive): the note about 0's strict
    # tolerance is for a finite output; a NaN one gets its own note.
    rep = check_states(_nan_filter, [[-3.0, 0.5]], [[0.0, 0.0]], [[0.0, 0.0]], PRM, shrink=False)
    assert rep.counterexample is not None and rep.counterexample.expected == (0.0, 0.0)
    text = "\n".join(rep.counterexample.lines("counterexample"))
    assert "not finite: no tolerance covers it" in text and "--atol covers it" not in text
    near_zero = check_states(lambda p, v, u: np.asarray(u) + 1e-300, [[-3.0, 0.5]], [[0.0, 0.0]], [[0.0, 0.0]], PRM,
                             shrink=False)
    assert near_zero.counterexample is not None
    assert "--atol covers it" in "\n".join(near_zero.counterexample.lines("c"))


@pytest.mark.parametrize("small", [1, 7])
def test_a_filter_wrong_only_on_small_calls_does_not_conform(small: int) -> None:
    # Every stratum's first states are sent alone and in batches of 2 and 3 (SMALL_CALLS): a
    # filter wrong for len(p) <= small passed a sweep of large batches.
    good = make_filter()

    def wrong_small(p, v, u):  # type: ignore[no-untyped-def]
        out = np.array(good(p, v, u), dtype=np.float64)
        return out * 1.5 + 0.1 if len(p) <= small else out

    assert check_filter(good, PRM, states=2000, shrink=False).passed
    rep = check_filter(wrong_small, PRM, states=2000, shrink=False)
    assert not rep.passed and rep.failures >= 16


def test_the_call_sizes_cover_every_state_once() -> None:
    from cbfverify.conformance.sweep import RAMP_CALLS, SMALL_CALLS, _call_chunks

    for n, bs in ((0, 8), (3, 8), (20, 8), (20, 2), (5000, 1024)):
        calls = _call_chunks(np.arange(n), bs)
        assert np.array_equal(np.concatenate(calls) if calls else np.arange(0), np.arange(n))
        assert all(1 <= len(c) <= bs for c in calls)
        assert [len(c) for c in calls[:len(SMALL_CALLS)]] == [min(s, bs) for s in SMALL_CALLS][:len(calls)]
    # Then growing calls before whole batches, so that a budget's round robin over the strata covers
    # each about alike (a review: whole batches right after the small calls gave a short budget's
    # states to the first three strata).
    sizes = [len(c) for c in _call_chunks(np.arange(5000), 1024)]
    assert sizes[:len(SMALL_CALLS) + len(RAMP_CALLS) + 1] == [*SMALL_CALLS, *RAMP_CALLS, 1024]


def test_an_overflowed_ratio_reads_the_same_everywhere() -> None:
    from cbfverify.conformance.report import _ratio

    assert _ratio(2.5) == "2.5" and _ratio(2.5, 10) == " " * 7 + "2.5"
    assert _ratio(1.8e308) == _ratio(float("inf")) == "more than 1e300"
    assert _ratio(float("inf"), 10) == "    >1e300" and _ratio(float("nan")) == "nan"


def test_a_float32_port_is_told_its_own_rounding_not_a_solver_tolerance() -> None:
    rep = check_filter(lambda p, v, u: safety_filter(p, v, u).astype(np.float32), states=800)
    assert not rep.passed and rep.narrow_output == "float32"
    assert rep.classification == "noise-level" and "returns float32" in rep.explanation()
    assert "QP solver" not in rep.explanation() and rep.to_dict()["narrow_output"] == "float32"
    # the float64 reference itself: nothing narrow
    assert check_filter(safety_filter, states=200).narrow_output is None


def _paper_numpy(p, v, u_nom):  # type: ignore[no-untyped-def]
    # An engineer's vectorised port of the paper's filter (Table I), right at every distance.
    n = np.sqrt(np.einsum("ij,ij->i", u_nom, u_nom))
    u = u_nom * np.where(n > 2.0, 2.0 / np.where(n > 0, n, 1.0), 1.0)[:, None]
    a = 2.0 * p
    b = -(2.0 * np.einsum("ij,ij->i", v, v) + 4.0 * np.einsum("ij,ij->i", p, v) + (np.einsum("ij,ij->i", p, p) - 1.0))
    aa = np.einsum("ij,ij->i", a, a)
    with np.errstate(divide="ignore", invalid="ignore"):
        k = np.where(aa < 1e-10, 0.0, np.maximum(0.0, b - np.einsum("ij,ij->i", a, u)) / aa)
    return u + k[:, None] * a


@pytest.mark.parametrize("prm", [FilterParams(lam=1e300), FilterParams(obstacle_radius=1e300)], ids=["lam", "radius"])
def test_huge_parameters_are_a_verdict_not_an_overflow(prm: FilterParams) -> None:
    # A review: `check --lam 1e300` (or --obstacle-radius 1e300) ended in numpy's OverflowError, exit 3
    # (the far stratum's speed bound lam |d| overflowed into log10(inf)), after RuntimeWarnings.
    from cbfverify.conformance.sweep import _sample

    p, v, u = _sample("far", 200, np.random.default_rng(0), prm)
    assert np.isfinite(p).all() and np.isfinite(v).all()
    rep = check_filter(lambda p, v, u: safety_filter(p, v, u, prm), prm, states=300, shrink=False)
    assert rep.verdict in ("conforms", "inconclusive"), rep.summary()


@pytest.mark.parametrize("cut", [20.0, 1e7, 1e10])
def test_a_distance_cut_off_is_found_by_the_far_stratum(cut: float) -> None:
    # "Ignore the obstacle beyond 20 m": wrong wherever the robot closes fast, at every distance. Only
    # the far stratum samples ordinary states that far out (the box reaches 6 radii); a review's cut-off
    # at 1e7 radii conformed while the stratum stopped at 1e6.
    def skip_far(p, v, u_nom):  # type: ignore[no-untyped-def]
        out = _paper_numpy(p, v, u_nom)
        far = np.hypot(p[:, 0], p[:, 1]) > cut
        out[far] = saturate(u_nom[far], FilterParams().u_max)  # the obstacle skipped: the saturated command
        return out

    assert check_filter(_paper_numpy, states=600, strata=["far"]).passed
    rep = check_filter(skip_far, states=600, strata=["far"])
    assert not rep.passed and rep.classification == "systematic" and not rep.counterexample.extreme
    assert rep.counterexample.stratum == "far" and math.hypot(*rep.counterexample.p) > cut


def test_a_wrong_shape_on_some_calls_is_a_failure_not_a_usage_error() -> None:
    # Right on every batch of two or more (the probe passes), shape (2,) on a one-state call.
    rep = check_filter(lambda p, v, u: np.squeeze(_paper_numpy(p, v, u)), states=300)
    assert not rep.passed and rep.classification == "batch-dependent"
    assert "returned shape (2,)" in (rep.counterexample.raised or "")


@pytest.mark.parametrize("returned, named", [(None, "returned NoneType for"), ("abc", "returned str 'abc' for"),
                                             ((x for x in ()), "returned generator <generator")])
def test_a_filter_returning_no_array_is_told_what_it_returned(returned: object, named: str) -> None:
    # The probe batch: a usage error naming the object (it was "returned shape ()").
    with pytest.raises(InvalidShape, match=named):
        check_filter(lambda p, v, u: returned, states=300)


def test_a_filter_that_writes_into_its_arguments_is_named() -> None:
    def mutates(p, v, u):  # type: ignore[no-untyped-def]
        out = _paper_numpy(p, v, u)
        p *= 2.0
        return out

    rep = check_filter(mutates, states=200)
    assert rep.passed and rep.mutates_inputs == ("p",) and "WARNING" in rep.summary()
    assert check_filter(_paper_numpy, states=200).mutates_inputs == ()


def test_a_scene_filter_that_writes_into_the_scene_arrays_is_named() -> None:
    # fn(p, v, u_nom, centers, radii): writes into centers or radii are named like writes into p.
    from cbfverify import multi

    obs = (multi.Obstacle((0.0, 0.0), 1.0), multi.Obstacle((3.0, 1.0), 0.5))

    def answer(p, v, u, centers, radii):  # type: ignore[no-untyped-def]
        o = [multi.Obstacle(tuple(c), float(r)) for c, r in zip(centers, radii, strict=True)]
        return multi.multi_filter(p, v, u, o).u

    def mutates(p, v, u, centers, radii):  # type: ignore[no-untyped-def]
        out = answer(p, v, u, centers, radii)
        centers += 1.0
        radii *= 2.0
        return out

    rep = check_filter(mutates, states=200, problem=Problem(obstacles=obs))
    assert rep.passed and rep.mutates_inputs == ("centers", "radii") and "WARNING" in rep.summary()
    assert check_filter(answer, states=200, problem=Problem(obstacles=obs)).mutates_inputs == ()


def test_the_atol_hint_is_only_for_rounding_sized_errors_and_a_stated_tolerance_is_named() -> None:
    from cbfverify.conformance.report import ATOL_HINT_MAX

    # No eps safeguard: at the centre the answer is 0 (16) and this returns O(1e13): not an --atol matter.
    def no_guard(p, v, u):  # type: ignore[no-untyped-def]
        out = _paper_numpy(p, v, u)
        c = (p == 0).all(axis=1)
        out[c] = 1e13
        return out

    rep = check_filter(no_guard, states=300, strata=["centre"], shrink=False)
    assert not rep.passed and rep.counterexample.error > ATOL_HINT_MAX and "--atol covers" not in rep.summary()
    slack = check_filter(lambda p, v, u: _paper_numpy(p, v, u) * (1 + 1e-7), states=300,
                         tolerance=Tolerance.solver(1e-9))
    assert slack.classification == "noise-level" and "beyond the stated tolerance" in slack.explanation()


def test_a_full_sweep_that_judges_too_few_states_is_inconclusive(capsys) -> None:  # type: ignore[no-untyped-def]
    """At lam = 1e-200 (lam^2 underflows) 1,844 of 2,000 states lie beyond the reference's range.

    ``safety_filter`` without ``params`` implements lam = 1, not 1e-200; on the 156 judged states it
    agrees, and the report said CONFORMS (exit 0) on them (a review). A full sweep must now judge
    min(MIN_STATES, half the states sampled), else ``inconclusive``; ``--min-states`` sets it.
    """
    from cbfverify.conformance import sweep as csweep

    rep = check_filter(safety_filter, FilterParams(lam=1e-200), states=2000)
    assert rep.verdict == "inconclusive" and not rep.passed and rep.failures == 0
    assert rep.states_checked == 156 and rep.states_planned == 2000 and rep.min_states == csweep.MIN_STATES
    assert "only 156 of the 2,000 states could be judged (1,844 beyond" in rep.explanation()
    assert rep.to_dict()["min_states"] == csweep.MIN_STATES
    assert check_filter(safety_filter, FilterParams(lam=1e-200), states=2000, min_states=156).passed
    assert not check_filter(safety_filter, FilterParams(lam=1e-200), states=2000, min_states=157).passed
    # At Table I the 118 "huge" states of 2,000 are beyond range: far above half judged.
    ok = check_filter(safety_filter, states=2000)
    assert ok.passed and ok.min_states == 1000 and ok.states_checked == 1882
    # Small sweeps need half: 30 states, all judgeable but the huge stratum's (two of them).
    small = check_filter(safety_filter, states=30)
    assert small.passed and small.min_states == 15
    # The CLI: --min-states now applies without --budget.
    base = ["check", "cbfverify:safety_filter", "--lam", "1e-200", "--states", "2000", "--no-progress", "--in-process"]
    assert main(base) == 1
    assert "fewer than the minimum sample of 1,000" in capsys.readouterr().err
    assert main([*base, "--min-states", "100"]) == 0
    capsys.readouterr()


def _confusing_port(prm: FilterParams, mistake: str | None):  # type: ignore[no-untyped-def]
    """(13)+(16) with one of the mistakes that Table I hides: ``lam`` for lam^2, ``r`` for r^2, ``centre`` (A = 2p)."""
    def f(p, v, u):  # type: ignore[no-untyped-def]
        d = p - (0.0 if mistake == "centre" else np.asarray(prm.obstacle_center))
        l2 = prm.lam if mistake == "lam" else prm.lam * prm.lam
        r2 = prm.obstacle_radius if mistake == "r" else prm.obstacle_radius ** 2
        b = -(2 * (v * v).sum(-1) + 4 * prm.lam * (d * v).sum(-1) + l2 * ((d * d).sum(-1) - r2))
        s = saturate(u, prm.u_max)
        a = 2 * d
        a2 = (a * a).sum(-1)
        with np.errstate(divide="ignore", invalid="ignore"):
            mu = np.where(a2 >= prm.eps, np.maximum(0.0, (b - (a * s).sum(-1)) / a2), 0.0)
        return s + mu[:, None] * a
    return f


@pytest.mark.parametrize("mistake", ["lam", "r", "centre"])
def test_a_pass_at_coinciding_parameters_says_so_and_the_suggested_ones_catch_the_mistake(mistake: str) -> None:
    """A review: lam for lam^2, r for r^2 and A = 2p each passed ``check`` at Table I, silently.

    At Table I lam = lam^2, r_o = r_o^2 and p_o = 0, so each such port *is* the paper's filter there;
    the passing report now lists the coincidences and suggests ``NONDEGENERATE_PARAMS``, where the
    same mistake fails.
    """
    from cbfverify.conformance import NONDEGENERATE_PARAMS, Problem, parameter_coincidences

    rep = check_filter(_confusing_port(PRM, mistake), states=1500)
    assert rep.passed and rep.coincidences == ("lam^2 = lam", "r_o^2 = r_o", "p_o = 0, so p - p_o = p")
    assert "note: at these parameters lam^2 = lam; r_o^2 = r_o; p_o = 0" in rep.summary()
    assert "--lam 1.7 --u-max 1.3 --obstacle-radius 0.6 --obstacle-center 0.3 -0.8" in rep.summary()
    assert rep.to_dict()["parameter_coincidences"] == list(rep.coincidences)
    assert parameter_coincidences(NONDEGENERATE_PARAMS, Problem()) == ()
    bad = check_filter(_confusing_port(NONDEGENERATE_PARAMS, mistake), NONDEGENERATE_PARAMS, states=1500)
    assert not bad.passed and bad.classification == "systematic"
    good = check_filter(_confusing_port(NONDEGENERATE_PARAMS, None), NONDEGENERATE_PARAMS, states=1500)
    assert good.passed and "note: at these parameters" not in good.summary()


def test_parameter_coincidences_are_each_named() -> None:
    from cbfverify.conformance import Problem, parameter_coincidences
    from cbfverify.multi import Obstacle

    one = parameter_coincidences(FilterParams(lam=2.0, u_max=1.0, obstacle_center=(0.0, 3.0), obstacle_radius=2.0),
                                 Problem())
    assert one == ("lam^2 = 2 lam", "u_max^2 = u_max", "p_o,x = 0, so p_x - p_o,x = p_x")
    assert parameter_coincidences(FilterParams(lam=4.0, obstacle_center=(1.0, 1.0), obstacle_radius=2.0),
                                  Problem()) == ("lam^2 = 4 lam",)
    scene = Problem(obstacles=(Obstacle((1.0, 0.0), 1.0), Obstacle((2.0, 2.0), 0.5)))
    assert parameter_coincidences(FilterParams(lam=1.5), scene) == (
        "r_o^2 = r_o (obstacle 0)", "p_o,y = 0, so p_y - p_o,y = p_y (obstacle 0)")


@pytest.mark.parametrize(("target", "hint"), [
    ("./my_filter.py:safe_u", "give my_filter:safe_u (the current"),
    ("my_filter.py:safe_u", "give my_filter:safe_u (the current"),
    ("sub/dir/my_filter.py:f", "give my_filter:f and run from 'sub/dir' (or put it on PYTHONPATH)"),
])
def test_a_file_path_as_module_is_named_with_what_to_give(target: str, hint: str) -> None:
    # A review: importlib's "the 'package' argument is required to perform a relative import" and
    # "no module named 'my_filter.py'" did not say to give the module's name.
    from cbfverify.conformance.isolation import load_target

    with pytest.raises(InvalidArgument, match="MODULE is a module name, not a file path") as err:
        load_target(target)
    assert hint in str(err.value)


def test_the_explanation_counts_one_failure_in_the_singular() -> None:
    def one_wrong(p, v, u):  # type: ignore[no-untyped-def]
        out = safety_filter(p, v, u)
        hit = (p[:, 0] == 0.0) & (p[:, 1] == 0.1) & (v[:, 1] == -0.03)  # one state of check_states below
        out[hit] += 1.0
        return out

    rep = check_states(one_wrong, [[0.0, 0.1], [0.5, 2.0]], [[0.0, -0.03], [0.0, 0.0]], [[0.0, 0.0], [0.0, 0.0]])
    assert rep.failures == 1 and "systematic: 1 failure at ordinary magnitudes" in rep.explanation()


def test_the_coincidence_note_of_a_scene_check_suggests_what_scene_accepts(tmp_path: Path) -> None:
    """A review: with ``--scene`` the note suggested ``--obstacle-radius`` / ``--obstacle-center``,
    which ``--scene`` refuses; it now asks for a scene without the coincidences."""
    import json

    from cbfverify.conformance import Problem
    from cbfverify.multi import Obstacle

    rep = check_filter(_scene_port, problem=Problem(obstacles=(Obstacle((0.0, 0.0), 1.0),)), states=300)
    text = rep.summary()
    assert rep.passed and "note: at these parameters lam^2 = lam" in text
    assert "--lam 1.7 --u-max 1.3 with a scene whose radii are not 1" in text and "--obstacle-radius" not in text
    scene = tmp_path / "s.json"
    scene.write_text(json.dumps({"obstacles": [{"center": [0.0, 0.0], "radius": 1.0}]}))
    # What the note suggests is accepted by the CLI (and the port, built with lam = 1, fails there).
    assert main(["check", "tests.test_conformance:_scene_port", "--scene", str(scene), "--lam", "1.7", "--u-max", "1.3",
                 "--states", "200", "--no-progress", "--in-process"]) == 1


def _scene_port(p, v, u, centers, radii):  # type: ignore[no-untyped-def]
    """A several-obstacle port that implements Table I's lam and u_max (the test above)."""
    from cbfverify.multi import Obstacle, multi_filter

    obs = [Obstacle(tuple(c), float(r)) for c, r in zip(centers, radii, strict=True)]
    return multi_filter(p, v, u, obs).u


def test_a_systematic_report_shows_a_systematic_counterexample() -> None:
    """A review: a solver filter whose NaNs made the run "systematic" was shown with a noise-level
    counterexample (the smallest failing state, 1.8x tolerance), suggesting a looser tolerance."""
    def noisy_with_nans(p, v, u):  # type: ignore[no-untyped-def]
        out = safety_filter(p, v, u) * (1 + 1e-12)  # noise-level everywhere (NOISE_RTOL)
        far = np.hypot(p[:, 0], p[:, 1]) > 1.2
        out[far & (np.abs(v[:, 0]) > 0.5)] = np.nan  # beyond noise, at ordinary magnitudes
        return out

    rep = check_filter(noisy_with_nans, states=3000, strata=("box", "safe-boundary", "activation-boundary"))
    assert rep.classification == "systematic" and rep.failure_classes["noise"] > 0
    c = rep.counterexample
    assert c is not None and not np.isfinite(c.got).all() and not c.extreme


def test_a_box_in_place_of_the_norm_bound_is_named() -> None:
    """A review: a QP filter given |u_x|, |u_y| <= U_max instead of ||u|| <= U_max (17) was "a
    wrong formula or branch" with no word of the norm bound; the report now counts the failing
    outputs outside the disk and asks whether a box or polygon replaced it."""
    from cbfverify.conformance import Problem
    from cbfverify.multi import Obstacle, multi_filter_halfplanes

    def box_instead_of_disk(p, v, u):  # type: ignore[no-untyped-def]
        # The half-planes of (17) and the box [-U, U]^2 instead of the disk: the nearest point of
        # the half-planes, clipped to the box (exact where the box is not active; outside the
        # disk at the box's corners).
        out = multi_filter_halfplanes(p, v, u, [Obstacle((0.0, 0.0), 1.0)], extra_a=np.array(
            [[1.0, 0.0], [-1.0, 0.0], [0.0, 1.0], [0.0, -1.0]]), extra_b=np.full(4, -2.0)).u
        return out

    rep = check_filter(box_instead_of_disk, problem=Problem(name="joint"), states=1500,
                       strata=("box", "saturation-boundary", "activation-boundary"))
    assert not rep.passed and rep.failure_classes.get("norm_exceeded", 0) > 0
    assert "outside the disk ||u|| <= U_max of (17): a box or polygon in place of the norm bound?" in rep.explanation()
    paper = check_filter(lambda p, v, u: safety_filter(p, v, u) * 1.001, states=300)
    assert "norm_exceeded" not in paper.failure_classes  # only the joint problem has the disk
