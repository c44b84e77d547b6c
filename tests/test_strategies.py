"""The hypothesis strategies of cbfverify.strategies: shapes, regions, API contract."""

from __future__ import annotations

import math
from fractions import Fraction

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from cbfverify import FilterParams, sampling
from cbfverify.errors import InvalidArgument
from cbfverify.model import ecbf_constraint
from cbfverify.strategies import PARAM_RANGES, State, filter_params, states, stratum_states

PRM = FilterParams()
FEW = settings(max_examples=30, database=None, deadline=None)


def test_every_stratum_has_a_strategy() -> None:
    for s in sampling.STRATA:
        stratum_states(s)


@FEW
@given(st.sampled_from(sampling.STRATA).flatmap(lambda s: stratum_states(s, PRM)))
def test_states_are_finite_float_pairs(s: State) -> None:
    assert isinstance(s, State)
    for x in s:
        assert isinstance(x, np.ndarray) and x.shape == (2,) and x.dtype == np.float64
        assert np.all(np.isfinite(x))


@FEW
@given(stratum_states("feasibility-boundary", PRM))
def test_feasibility_boundary_is_near_18(s: State) -> None:
    a, b = ecbf_constraint(s.p, s.v, PRM)
    target = PRM.u_max * float(np.linalg.norm(a))
    # |delta| <= 0.1 by construction; 0.2 leaves room for the rounding of the quadratic's root.
    assert abs(float(b) - target) <= 0.2 * target


@FEW
@given(stratum_states("anti-aligned", PRM))
def test_anti_aligned(s: State) -> None:
    d = s.p - np.asarray(PRM.obstacle_center)
    cross = d[0] * s.v[1] - d[1] * s.v[0]
    # cos/sin rounding: the cross product vanishes to a few ulps of |d||v|. math.hypot, not
    # np.linalg.norm: the stratum draws speeds down to ~1e-170, whose square underflows to 0 in
    # norm's sqrt(v @ v) and left only the 1e-300 floor (a spurious failure under random profiles).
    assert abs(cross) <= 8 * 2.0**-52 * math.hypot(*d) * math.hypot(*s.v) + 1e-300
    assert d @ s.v <= 0.0


@FEW
@given(stratum_states("dyadic", PRM))
def test_dyadic_has_few_bits(s: State) -> None:
    for x, step in zip((s.p, s.v, s.u_nom), sampling.DYADIC_STEPS, strict=True):
        for c in x:
            q = Fraction(float(c)) / Fraction(step)
            assert q.denominator == 1 and abs(q.numerator) < 128


@FEW
@given(stratum_states("safeguard-threshold", PRM))
def test_safeguard_threshold_is_near_eps(s: State) -> None:
    a2 = 4 * float(np.sum((s.p - np.asarray(PRM.obstacle_center)) ** 2))
    assert 0.8 * PRM.eps <= a2 <= 1.22 * PRM.eps  # (1 +- 0.1)^2 with rounding room


@FEW
@given(filter_params(u_max=2.0, obstacle_center=st.just((1.0, -1.0))))
def test_filter_params_fixed_and_drawn(prm: FilterParams) -> None:
    assert prm.u_max == 2.0 and prm.obstacle_center == (1.0, -1.0)
    lo, hi = PARAM_RANGES["lam"]
    assert lo <= prm.lam <= hi
    assert 1e-14 * (1 - 1e-12) <= prm.eps <= 1e-6 * (1 + 1e-12)


@FEW
@given(filter_params().flatmap(lambda prm: st.tuples(st.just(prm), states(prm, strata=["safe-boundary"]))))
def test_states_follow_params(t: tuple[FilterParams, State]) -> None:
    prm, s = t
    rho = float(np.linalg.norm(s.p - np.asarray(prm.obstacle_center)))
    assert math.isclose(rho, prm.obstacle_radius, rel_tol=0.11)


def test_bad_arguments() -> None:
    with pytest.raises(InvalidArgument):
        stratum_states("nowhere")
    with pytest.raises(InvalidArgument):
        states(strata=[])
    with pytest.raises(InvalidArgument):
        states(strata="box")
    with pytest.raises(InvalidArgument):
        states(params={"lam": 1.0})  # type: ignore[arg-type]
    with pytest.raises(InvalidArgument):
        filter_params(gain=1.0)


@pytest.mark.parametrize("prm", [FilterParams(u_max=1e300), FilterParams(lam=1e-300),
                                 FilterParams(obstacle_radius=1e200)])
def test_extreme_parameters_never_give_a_non_finite_state(prm: FilterParams) -> None:
    # At these parameters some strata's formulas overflow: such draws are discarded, not handed to
    # a test (verify counted the filter's refusal of a NaN v as a refutation of Theorem II.2).
    seen = []

    @settings(max_examples=300, database=None, deadline=None, suppress_health_check=list(HealthCheck))
    @given(states(prm))
    def draw(s):  # type: ignore[no-untyped-def]
        seen.append(s)
        assert np.isfinite(s.p).all() and np.isfinite(s.v).all() and np.isfinite(s.u_nom).all()

    draw()
    assert len(seen) > 50


def test_a_seeded_search_does_not_depend_on_the_modules_loaded(tmp_path, monkeypatch) -> None:
    # hypothesis draws some values from the literal constants of the local modules loaded when it
    # draws: the same verify twice in one process gave norm-exceedance's search 44 examples, then 58.
    # Our searches pin that pool (strategies.pinned_constants): the same seed draws the same states
    # after a module full of constants is imported (70 of 100 states differed without it).
    import importlib
    import sys

    from cbfverify.checks.sweeps import _search
    from cbfverify.params import FilterParams

    seen: list[tuple[tuple[float, ...], ...]] = []

    def judge(s):
        seen.append((tuple(s.p), tuple(s.v), tuple(s.u_nom)))
        return False, 0.0, {}

    _search(FilterParams(), judge, seed=5, max_examples=100)
    first = list(seen)
    consts = [3.9990001, 4.0000001, 1e-300, 2.5e10, -7.25, 0.1, *(i * 0.37 for i in range(300)), *range(-50, 400, 3)]
    (tmp_path / "cbfv_constants_probe.py").write_text("".join(f"C{i} = {x!r}\n" for i, x in enumerate(consts)))
    monkeypatch.syspath_prepend(str(tmp_path))
    importlib.import_module("cbfv_constants_probe")
    seen.clear()
    try:
        _search(FilterParams(), judge, seed=5, max_examples=100)
    finally:
        sys.modules.pop("cbfv_constants_probe", None)
    assert len(first) == 100 and seen == first
