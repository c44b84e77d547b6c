"""The public reference API: values, broadcasting, bad input, the safeguard, the fallback, scalar = batch."""

from __future__ import annotations

import math
from fractions import Fraction

import numpy as np
import pytest
from hypothesis import example, given
from hypothesis import strategies as st

import cbfverify as cv
from cbfverify import FilterParams, multi, sampled_data
from cbfverify.errors import (
    CBFVerifyError,
    InvalidArgument,
    InvalidParameter,
    InvalidShape,
    InvalidType,
    NonFiniteInput,
)
from cbfverify.sampling import STRATA, sample_all
from tests.tolerances import TOL

P = FilterParams()
_ONE = [multi.Obstacle((0.0, 0.0), 1.0)]
BIG = float(np.finfo(np.float64).max)
finite = st.floats(allow_nan=False, allow_infinity=False)
moderate = st.floats(min_value=-1e6, max_value=1e6, allow_nan=False)


def test_public_names_sorted_and_present() -> None:
    assert list(cv.__all__) == sorted(cv.__all__)
    for name in ["FilterParams", "ecbf_constraint", "saturate", "safety_filter", "is_feasible", "nominal_pd",
                 "safety_filter_scalar", "scalar_filter"]:
        assert hasattr(cv, name)


def test_ecbf_constraint_values_match_eqs_11_12() -> None:
    p, v = np.array([1.5, -0.5]), np.array([0.3, 0.7])
    a, b = cv.ecbf_constraint(p, v, P)
    d = p - np.asarray(P.obstacle_center)
    assert a.tolist() == (2 * d).tolist()
    expected = -(2 * v @ v + 4 * P.lam * d @ v + P.lam**2 * (d @ d - P.obstacle_radius**2))
    assert b == pytest.approx(expected, rel=1e-15)
    assert a.shape == (2,) and np.shape(b) == ()


def test_saturate_scales_to_the_ball_and_leaves_the_inside() -> None:
    out = cv.saturate(np.array([[3.0, 4.0], [0.3, 0.4], [0.0, 0.0]]), 2.0)
    np.testing.assert_allclose(out[0], [1.2, 1.6], rtol=TOL["saturate_norm_rel"])
    assert out[1].tolist() == [0.3, 0.4]  # unsaturated: unchanged bit for bit
    assert out[2].tolist() == [0.0, 0.0]


@given(st.tuples(finite, finite), st.floats(min_value=1e-300, max_value=1e300))
def test_saturate_never_exceeds_bound(u: tuple[float, float], u_max: float) -> None:
    out = cv.saturate(np.array(u), u_max)
    assert np.isfinite(out).all()
    assert math.hypot(*out) <= u_max * (1 + TOL["saturate_norm_rel"])


def test_filter_projects_when_unsafe_and_passes_when_safe() -> None:
    # Moving straight at the obstacle with a nominal that pushes on: the constraint is active.
    p, v, u = np.array([-1.5, 0.0]), np.array([1.0, 0.0]), np.array([1.0, 0.0])
    a, b = cv.ecbf_constraint(p, v, P)
    out = cv.safety_filter(p, v, u, P)
    assert a @ u < b                                     # nominal violates (10)
    assert a @ out == pytest.approx(b, rel=1e-14)        # projected onto the boundary line
    # The correction is along A (eq. (14)): out - u parallel to A.
    w = out - u
    assert abs(w[0] * a[1] - w[1] * a[0]) <= 1e-14 * np.linalg.norm(a) * np.linalg.norm(w)
    # Moving away: constraint inactive, the saturated command passes.
    out2 = cv.safety_filter(p, -v, u, P)
    assert out2.tolist() == u.tolist()


def test_safeguard_at_and_near_the_centre() -> None:
    # Slow (2|v|^2 < lam^2 r^2), so b > 0 and the constraint is active near the centre.
    v, u = np.array([0.1, 0.0]), np.array([5.0, 0.0])
    sat = cv.saturate(u, P.u_max)
    # Exactly at the centre, and inside the safeguard disk 4|d|^2 < eps: the saturated command.
    for d in [0.0, 0.4 * math.sqrt(P.eps)]:
        out = cv.safety_filter(np.array([d, 0.0]), v, u, P)
        assert out.tolist() == sat.tolist()
    # Just outside the disk the projection acts (a huge but finite correction, ~ b / |A|).
    p = np.array([0.6 * math.sqrt(P.eps), 0.0])
    out = cv.safety_filter(p, v, u, P)
    a, b = cv.ecbf_constraint(p, v, P)
    assert np.isfinite(out).all() and out[0] > 1e4
    assert a @ out == pytest.approx(b, rel=1e-9)


def test_broadcasting_over_leading_axes() -> None:
    rng = np.random.default_rng(1)
    p = rng.normal(size=(4, 1, 2))
    v = rng.normal(size=(1, 3, 2))
    u = rng.normal(size=(2,))
    out = cv.safety_filter(p, v, u, P)
    assert out.shape == (4, 3, 2)
    for i in range(4):
        for j in range(3):
            assert out[i, j].tolist() == cv.safety_filter(p[i, 0], v[0, j], u, P).tolist()
    a, b = cv.ecbf_constraint(p, v, P)
    assert a.shape == (4, 3, 2) and b.shape == (4, 3)
    assert cv.is_feasible(p, v, P).shape == (4, 3)
    assert cv.nominal_pd(p, v, u).shape == (4, 3, 2)
    assert cv.saturate(p, 1.0).shape == (4, 1, 2)


def test_empty_batches() -> None:
    z = np.empty((0, 2))
    assert cv.safety_filter(z, z, z, P).shape == (0, 2)
    assert cv.is_feasible(z, z, P).shape == (0,)


@pytest.mark.parametrize(
    "call",
    [
        lambda x: cv.safety_filter(x, [0, 0], [0, 0], P),
        lambda x: cv.safety_filter([0, 0], x, [0, 0], P),
        lambda x: cv.safety_filter([0, 0], [0, 0], x, P),
        lambda x: cv.ecbf_constraint(x, [0, 0], P),
        lambda x: cv.is_feasible([0, 0], x, P),
        lambda x: cv.saturate(x, 1.0),
        lambda x: cv.nominal_pd([0, 0], [0, 0], x),
    ],
)
def test_bad_input_is_named(call) -> None:  # type: ignore[no-untyped-def]
    for bad, exc in [([1.0, math.nan], NonFiniteInput), ([math.inf, 0.0], NonFiniteInput),
                     ([1.0, 2.0, 3.0], InvalidShape), (1.0, InvalidShape), ([[1.0, 2.0], [3.0]], InvalidShape),
                     ([10**400, 0], InvalidArgument)]:
        with pytest.raises(exc) as info:
            call(bad)
        assert isinstance(info.value, ValueError) and isinstance(info.value, CBFVerifyError)
        assert any(name in str(info.value) for name in ("p", "v", "u_nom", "u", "goal"))
    # Wrong types are TypeErrors: strings, and complex values, which numpy would silently
    # truncate to their real part (issue 14, item 7).
    for bad in ("ab", ["1", "2"], [1 + 2j, 0.0], np.array([0.5, 1j]), [np.complex64(1), 0.0], {"x": 1}):
        with pytest.raises(InvalidType) as tinfo:
            call(bad)
        assert isinstance(tinfo.value, TypeError) and isinstance(tinfo.value, CBFVerifyError)
        assert any(name in str(tinfo.value) for name in ("p", "v", "u_nom", "u", "goal"))


def test_shapes_that_do_not_broadcast() -> None:
    with pytest.raises(InvalidShape, match="broadcast"):
        cv.safety_filter(np.zeros((3, 2)), np.zeros((4, 2)), [0, 0], P)


def test_bad_gains_and_bounds() -> None:
    for kw in [{"kp": 0.0}, {"kd": -1.0}, {"kp": math.nan}]:
        with pytest.raises(InvalidParameter):
            cv.nominal_pd([0, 0], [0, 0], [1, 1], **kw)
    with pytest.raises(InvalidParameter, match="u_max"):
        cv.saturate([1, 1], 0.0)


def test_nominal_pd_eq_6() -> None:
    out = cv.nominal_pd([-4.0, 0.5], [0.2, -0.1], [5.0, 0.0], kp=1.0, kd=0.5)
    assert out.tolist() == [9.0 - 0.1, -0.5 + 0.05]


def test_feasibility_is_exact_on_the_boundary() -> None:
    # Radial approach at distance 4 (|A| = 8, U_max |A| = 16) with inward speed s:
    # b(s) = -(2 s^2 - 16 s + 15), and b = 16 at the irrational s0 = 4 - sqrt(1/2); feasible below it.
    # The two floats adjacent to s0 must be decided as exact rational arithmetic decides them.
    s0 = 4 - math.sqrt(0.5)

    def exact_feasible(s: float) -> bool:
        q = Fraction(s)
        return -(2 * q**2 - 16 * q + 15) <= 16

    grid = [np.nextafter(s0, 0), s0, np.nextafter(s0, 10)]
    got = cv.is_feasible(np.array([[-4.0, 0.0]] * 3), np.array([[x, 0.0] for x in grid]), P)
    assert got.tolist() == [exact_feasible(x) for x in grid]
    assert got[0] and not got[2]


def test_is_feasible_at_A_zero_reads_b_le_0() -> None:
    # At p = p_o, (18) is b <= 0: h = -r^2, so b = -(2|v|^2 - lam^2 r^2) <= 0 iff |v|^2 >= r^2/2.
    assert cv.is_feasible([0.0, 0.0], [1.0, 0.0], P)
    assert not cv.is_feasible([0.0, 0.0], [0.1, 0.0], P)


@pytest.mark.parametrize("stratum", STRATA)
def test_outputs_finite_on_every_stratum(stratum: str) -> None:
    b = sample_all(500, np.random.default_rng(3), P)[stratum]
    for out in [cv.safety_filter(b.p, b.v, b.u_nom, P), cv.saturate(b.u_nom, P.u_max),
                cv.nominal_pd(b.p, b.v, b.goal), cv.ecbf_constraint(b.p, b.v, P)[0], cv.ecbf_constraint(b.p, b.v, P)[1],
                cv.barrier(b.p, P), cv.barrier_rate(b.p, b.v, P)]:
        assert np.isfinite(out).all()


@given(st.tuples(finite, finite), st.tuples(finite, finite), st.tuples(finite, finite))
@example((0.0, 0.0), (0.0, 0.0), (0.0, 0.0))
@example((1e308, -1e308), (1e308, 1e308), (-1e308, 1e308))
@example((5e-324, 0.0), (1e-300, 1e-300), (1e-310, 0.0))
def test_never_nan_or_inf_for_finite_input(p, v, u) -> None:  # type: ignore[no-untyped-def]
    out = cv.safety_filter(np.array(p), np.array(v), np.array(u), P)
    assert np.isfinite(out).all()
    a, b = cv.ecbf_constraint(np.array(p), np.array(v), P)
    assert np.isfinite(a).all() and np.isfinite(b)
    assert np.isfinite(cv.nominal_pd(np.array(p), np.array(v), np.array(u))).all()


def test_overflow_is_clamped_to_largest_finite() -> None:
    a, b = cv.ecbf_constraint([1e300, 0.0], [1e300, 1e300], P)
    assert b == -BIG and a.tolist() == [2e300, 0.0]


def test_fallback_state_agrees_with_fast_path_where_both_apply() -> None:
    # A state in range, pushed through the 256-bit fallback directly: equal to within the bound
    # (here: a correctly rounded result can differ from the fast path by its rounding only).
    from cbfverify import _fallback

    p, v, u = np.array([-1.5, 0.2]), np.array([1.0, 0.1]), np.array([3.0, 0.5])
    fast = cv.safety_filter(p, v, u, P)
    slow = np.array(_fallback.filter_state(p, v, u, P))
    np.testing.assert_allclose(slow, fast, rtol=1e-14)


@pytest.mark.parametrize("stratum", STRATA)
def test_scalar_equals_batch_bit_for_bit(stratum: str) -> None:
    f = cv.scalar_filter(P)
    b = sample_all(300, np.random.default_rng(4), P)[stratum]
    batch = cv.safety_filter(b.p, b.v, b.u_nom, P)
    for i in range(len(b)):
        got = np.array(f(*b.p[i], *b.v[i], *b.u_nom[i]))
        assert got.view(np.int64).tolist() == batch[i].view(np.int64).tolist()


@given(moderate, moderate, moderate, moderate, moderate, moderate)
def test_scalar_equals_batch_property(px, py, vx, vy, ux, uy) -> None:  # type: ignore[no-untyped-def]
    s = cv.safety_filter_scalar(px, py, vx, vy, ux, uy, P)
    b = cv.safety_filter([px, py], [vx, vy], [ux, uy], P)
    assert np.array(s).view(np.int64).tolist() == b.view(np.int64).tolist()


def test_scalar_path_returns_floats_and_validates() -> None:
    out = cv.safety_filter_scalar(-1.5, 0.0, 1.0, 0.0, 1.0, 0.0)
    assert isinstance(out, tuple) and all(isinstance(x, float) for x in out)
    with pytest.raises(NonFiniteInput, match="vx"):
        cv.safety_filter_scalar(0.0, 0.0, math.nan, 0.0, 0.0, 0.0)
    with pytest.raises(InvalidType):
        cv.safety_filter_scalar(0.0, 0.0, "x", 0.0, 0.0, 0.0)  # type: ignore[arg-type]
    # Ints are real numbers: accepted and converted.
    assert cv.safety_filter_scalar(-2, 0, 1, 0, 1, 0) == cv.safety_filter_scalar(-2.0, 0.0, 1.0, 0.0, 1.0, 0.0)
    # The fallback path through the scalar entry point.
    big = cv.safety_filter_scalar(1e200, 0.0, 1e200, -1e200, 1e300, 0.0)
    assert big == tuple(cv.safety_filter([1e200, 0.0], [1e200, -1e200], [1e300, 0.0]).tolist())


@pytest.mark.parametrize("pos", range(6))
@pytest.mark.parametrize("flag", [True, False, np.True_])
def test_the_scalar_path_refuses_booleans_as_the_array_functions_do(pos: int, flag: object) -> None:
    # safety_filter_scalar(True, ...) was the state px = 1.0 (numba's conversion) where
    # safety_filter([True, 0.0], ...) is refused.
    args: list[object] = [-1.5, 0.2, 1.0, 0.0, 1.0, 0.0]
    args[pos] = flag
    name = ("px", "py", "vx", "vy", "ux", "uy")[pos]
    with pytest.raises(InvalidType, match=f"{name}=.*boolean"):
        cv.safety_filter_scalar(*args)  # type: ignore[arg-type]
    with pytest.raises(InvalidType, match="boolean"):
        cv.safety_filter([flag, flag], [1.0, 0.0], [1.0, 0.0])


def test_scalar_filter_is_cached_per_params() -> None:
    assert cv.scalar_filter(P) is cv.scalar_filter(FilterParams())
    with pytest.raises(NonFiniteInput, match="px"):
        cv.scalar_filter(P)(math.inf, 0.0, 0.0, 0.0, 0.0, 0.0)
    q = FilterParams(lam=2.0)
    f = cv.scalar_filter(q)
    assert f(-1.5, 0.0, 1.0, 0.0, 1.0, 0.0) == tuple(cv.safety_filter([-1.5, 0.0], [1.0, 0.0], [1.0, 0.0], q))


def test_the_scalar_path_takes_real_numbers_numba_has_no_type_for() -> None:
    # A Fraction was "takes six real numbers" although arrays and FilterParams take it.
    got = cv.safety_filter_scalar(Fraction(-3, 2), Fraction(1, 5), 1, 0, Fraction(1), 0)
    assert got == cv.safety_filter_scalar(-1.5, 0.2, 1.0, 0.0, 1.0, 0.0)
    with pytest.raises(InvalidType, match="six real numbers"):
        cv.safety_filter_scalar("1", 0.2, 1.0, 0.0, 1.0, 0.0)  # type: ignore[arg-type]


def test_centres_that_differ_only_in_the_sign_of_zero_get_their_own_scalar_kernel() -> None:
    # FilterParams((0, 0)) == FilterParams((-0.0, -0.0)): a cache keyed on the params alone handed the
    # second the first's kernel, whose constants differ (px - 0.0 against px - (-0.0)), and the scalar
    # path lost the batch path's signs of zero (a review: 72 of 288 states) depending on call order.
    pos, neg = FilterParams(obstacle_center=(0.0, 0.0)), FilterParams(obstacle_center=(-0.0, -0.0))
    zs = (0.0, -0.0)
    states = [(px, py, 0.0, vy, ux, uy) for px in zs for py in zs for vy in zs for ux in (3.0, -0.0) for uy in zs]
    for first, second in ((pos, neg), (neg, pos)):
        cv.scalar_filter(first)
        f = cv.scalar_filter(second)
        assert f is not cv.scalar_filter(first)
        for x in states:
            want = cv.safety_filter(list(x[:2]), list(x[2:4]), list(x[4:]), second)
            got = np.array(f(*x))
            assert np.array_equal(np.signbit(got), np.signbit(want)) and np.array_equal(got, want), x
            got2 = np.array(cv.safety_filter_scalar(*x, second))
            assert np.array_equal(np.signbit(got2), np.signbit(want)), x


@pytest.mark.parametrize("arg", ["p", "v", "u_nom"])
@pytest.mark.parametrize("bad", [math.nan, math.inf, -math.inf])
def test_one_non_finite_entry_in_a_large_batch_is_found(arg: str, bad: float) -> None:
    # Finiteness is decided on the kernels' flagged states only (no O(N) pre-pass): a
    # single bad entry among 10^5 must still raise, naming its argument.
    rng = np.random.default_rng(5)
    x = {k: rng.normal(size=(100_000, 2)) for k in ("p", "v", "u_nom")}
    x[arg][77_777, 1] = bad
    calls = {
        "p": [lambda: cv.safety_filter(x["p"], x["v"], x["u_nom"], P), lambda: cv.ecbf_constraint(x["p"], x["v"], P),
              lambda: cv.is_feasible(x["p"], x["v"], P)],
        "v": [lambda: cv.safety_filter(x["p"], x["v"], x["u_nom"], P), lambda: cv.ecbf_constraint(x["p"], x["v"], P),
              lambda: cv.is_feasible(x["p"], x["v"], P)],
        "u_nom": [lambda: cv.safety_filter(x["p"], x["v"], x["u_nom"], P), lambda: cv.saturate(x["u_nom"], P.u_max)],
    }[arg]
    for call in calls:
        with pytest.raises(NonFiniteInput, match=r"\b(u_nom|u)\b" if arg == "u_nom" else rf"\b{arg}\b"):
            call()


@pytest.mark.parametrize(
    "call",
    [
        lambda prm: cv.safety_filter([0, 0], [0, 0], [0, 0], prm),
        lambda prm: cv.ecbf_constraint([0, 0], [0, 0], prm),
        lambda prm: cv.is_feasible([0, 0], [0, 0], prm),
        lambda prm: cv.barrier([0, 0], prm),
        lambda prm: cv.barrier_rate([0, 0], [0, 0], prm),
        lambda prm: cv.scalar_filter(prm),
        lambda prm: cv.safety_filter_scalar(0, 0, 0, 0, 0, 0, prm),
        # the several-obstacle and sampled-data functions too
        lambda prm: multi.multi_filter([-1.5, 0.2], [1, 0], [2, 0], _ONE, prm),
        lambda prm: multi.multi_feasible([-1.5, 0.2], [1, 0], _ONE, prm),
        lambda prm: multi.sequential_filter([-1.5, 0.2], [1, 0], [2, 0], _ONE, prm),
        lambda prm: multi.multi_constraints([-1.5, 0.2], [1, 0], _ONE, prm),
        lambda prm: multi.in_range([-1.5, 0.2], [1, 0], _ONE, prm),
        lambda prm: sampled_data.sampled_data_filter([-1.5, 0.2], [1, 0], [2, 0], prm, dt=0.01),
        lambda prm: sampled_data.multi_sampled_data_filter([-1.5, 0.2], [1, 0], [2, 0], _ONE, prm, dt=0.01),
    ],
)
@pytest.mark.parametrize("bad", ["table-I", {"lam": 1.0}, 3.0, (1.0, 2.0)])
def test_params_of_the_wrong_type_are_invalid_type(call, bad) -> None:  # type: ignore[no-untyped-def]
    with pytest.raises(InvalidType, match="params"):
        call(bad)


@pytest.mark.parametrize(
    ("call", "name"),
    [
        (lambda x: cv.saturate([1.0, 1.0], x), "u_max"),
        (lambda x: cv.nominal_pd([0, 0], [0, 0], [1, 1], kp=x), "kp"),
        (lambda x: cv.nominal_pd([0, 0], [0, 0], [1, 1], kd=x), "kd"),
    ],
)
def test_scalar_options_beyond_float64_are_invalid(call, name: str) -> None:  # type: ignore[no-untyped-def]
    for bad in (10**400, -(10**400), 1j, "2"):
        with pytest.raises(CBFVerifyError, match=name):
            call(bad)


def test_scalar_path_refuses_huge_ints_and_complex() -> None:
    # As docs/numerics.md has it: a type is InvalidType, an integer beyond float64 InvalidArgument.
    with pytest.raises(InvalidType):
        cv.safety_filter_scalar(1j, 0.0, 0.0, 0.0, 0.0, 0.0)
    with pytest.raises(InvalidArgument, match="vx=1000"):
        cv.safety_filter_scalar(0.0, 0.0, 10**400, 0.0, 0.0, 0.0)


@pytest.mark.parametrize("call", [
    lambda dt: sampled_data.sampled_data_filter([-1.5, 0.2], [1, 0], [2, 0], dt=dt),
    lambda dt: sampled_data.sampled_data_constraints([-1.5, 0.2], [1, 0], dt=dt),
    lambda dt: sampled_data.sampled_data_feasible([-1.5, 0.2], [1, 0], dt=dt),
    lambda dt: sampled_data.sampled_data_margin([-1.5, 0.2], [1, 0], dt=dt),
    lambda dt: sampled_data.multi_sampled_data_filter([-1.5, 0.2], [1, 0], [2, 0], _ONE, dt=dt),
])
def test_sampled_data_dt_is_checked_as_intersample_checks_it(call) -> None:  # type: ignore[no-untyped-def]
    with pytest.raises(InvalidArgument, match="dt=1000.*float64"):
        call(10**400)
    with pytest.raises(InvalidType, match="dt="):
        call("0.01")
    with pytest.raises(InvalidArgument, match="dt="):
        call(-0.01)


def test_a_domain_or_a_switch_of_the_wrong_type_is_invalid_type() -> None:
    with pytest.raises(InvalidType, match="domain='x'"):
        sampled_data.sampled_data_filter([-1.5, 0.2], [1, 0], [2, 0], dt=0.01, method="bgp-cor1", domain="x")
    for bad in ("False", 0, None):
        with pytest.raises(InvalidType, match="norm_bound"):  # "False" is truthy: it would turn the disk on
            multi.multi_filter([-1.5, 0.0], [1.5, 0.0], [0.0, 2.0], _ONE, norm_bound=bad)
        with pytest.raises(InvalidType, match="norm_bound"):
            multi.multi_feasible([-1.5, 0.0], [1.5, 0.0], _ONE, norm_bound=bad)
    assert multi.multi_filter([-1.5, 0.0], [1.5, 0.0], [0.0, 2.0], _ONE, norm_bound=np.True_).u.shape == (2,)


def test_booleans_and_masked_entries_are_not_states() -> None:
    # Also a bool among floats (numpy converts the list to float64 silently) and in an object array.
    for bad in ([True, False], np.array([[True, False]]), [np.True_, 0.0], [[0.0, False]],
                np.array([True, 1.0], dtype=object)):
        with pytest.raises(InvalidType, match="booleans"):
            cv.safety_filter(bad, [1.0, 0.0], [6.0, -0.2])
    masked = np.ma.array([-1.5, 0.2], mask=[True, False])
    for call in (lambda p: cv.safety_filter(p, [1.0, 0.0], [6.0, -0.2]),
                 lambda p: multi.multi_filter(p, [1.0, 0.0], [6.0, -0.2], _ONE).u):
        with pytest.raises(InvalidType, match="masked"):
            call(masked)
        # nothing masked: the plain array's answer, as a plain ndarray
        out = call(np.ma.array([-1.5, 0.2], mask=False))
        assert type(out) is np.ndarray and np.array_equal(out, call(np.array([-1.5, 0.2])))
