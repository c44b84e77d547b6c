"""Tests of the several-obstacle sampled-data filter (issue 18, item 5)."""

from __future__ import annotations

import numpy as np
import pytest

from cbfverify import FilterParams, InvalidArgument
from cbfverify.checks.intersample import _s2_mixture
from cbfverify.checks.sampled_data import multi_claims
from cbfverify.errors import InvalidType
from cbfverify.multi import Obstacle
from cbfverify.sampled_data import (
    multi_in_second_order_set,
    multi_sampled_data_feasible,
    multi_sampled_data_filter,
    sampled_data_feasible,
    sampled_data_filter,
)
from cbfverify.verify import CheckContext
from tests.tolerances import TOL

PRM = FilterParams()


@pytest.mark.parametrize("method", ["one-step", "z-margin", "exact"])
def test_one_obstacle_equals_the_single_obstacle_filter(method: str) -> None:
    p, v, un = _s2_mixture(np.random.default_rng(1), 4000, PRM)
    one = [Obstacle.from_params(PRM)]
    f = sampled_data_feasible(p, v, PRM, dt=0.05, method=method)
    assert np.array_equal(f, multi_sampled_data_feasible(p, v, one, PRM, dt=0.05, method=method))
    a = sampled_data_filter(p, v, un, PRM, dt=0.05, method=method)
    b = multi_sampled_data_filter(p, v, un, one, PRM, dt=0.05, method=method)
    # Same optimum where feasible; the closed form and the active-set candidates round differently.
    assert np.max(np.abs(a[f] - b[f])) <= TOL["sd_multi_vs_single_abs"]
    from cbfverify.sampled_data import in_second_order_set

    assert np.array_equal(multi_in_second_order_set(p, v, one, PRM), in_second_order_set(p, v, PRM, exact=True))


def test_row_confirms_the_filter_and_refutes_the_broken_one() -> None:
    ctx = CheckContext(quick=True, seed=1)
    (ok,) = multi_claims(ctx, n=1500, dt=0.05, methods=("one-step",), trials=8)
    assert ok.verdict == "confirmed", ok.evidence
    (bad,) = multi_claims(ctx, n=1500, dt=0.05, methods=("one-step",), endpoint_only=True, trials=4)
    assert bad.verdict == "refuted" and bad.counterexample is not None


def test_collisions_after_the_joint_problem_became_infeasible_do_not_refute_the_theorem() -> None:
    # A review: at lam = 2 the closed loop's joint one-step problem became infeasible in every trial
    # before its collisions, and the row refuted Theorem M (whose hypothesis is a feasible joint
    # problem; recursive feasibility is not claimed): `verify --check sd-multi --lam 2` exited 3.
    ctx = CheckContext(quick=True, seed=0, params=FilterParams(lam=2.0))
    (row,) = multi_claims(ctx, n=1000, dt=0.01, methods=("one-step",), trials=20)
    assert row.details["loop_trials_infeasible"] > 0 and row.details["loop_collisions_after_infeasible"] > 0
    assert row.details["loop_collisions"] == 0 and row.verdict == "confirmed", row.evidence


def test_bad_obstacles_are_named() -> None:
    with pytest.raises(InvalidArgument, match="obstacles"):
        multi_sampled_data_filter([2.0, 0.0], [0.0, 0.0], [0.0, 0.0], [], PRM, dt=0.01)
    with pytest.raises(InvalidType, match=r"obstacles\[1\]"):  # multi_filter's class for it
        multi_sampled_data_feasible([2.0, 0.0], [0.0, 0.0], [Obstacle((0.0, 0.0), 1.0), (3.0, 1.0)], PRM, dt=0.01)


def test_bad_obstacles_are_the_toolkits_errors_as_in_multi_filter() -> None:
    # obstacles=None, an int, a bare Obstacle or a tuple in its place: Python's TypeError before.
    from cbfverify.multi import Obstacle, multi_filter
    from cbfverify.sampled_data import multi_in_second_order_set, multi_sampled_data_feasible, multi_sampled_data_filter

    o = Obstacle((0.0, 0.0), 1.0)
    p, v, u = np.array([-1.5, 0.2]), np.array([1.0, 0.0]), np.array([1.5, -1.0])
    calls = (lambda obs: multi_sampled_data_filter(p, v, u, obs, dt=0.01),
             lambda obs: multi_sampled_data_feasible(p, v, obs, dt=0.01),
             lambda obs: multi_in_second_order_set(p, v, obs),
             lambda obs: multi_filter(p, v, u, obs))
    for fn in calls:
        for bad, err in ((None, InvalidType), (3, InvalidType), ([(0.0, 0.0)], InvalidType), ([], InvalidArgument)):
            with pytest.raises(err):
                fn(bad)
        fn(o)  # one Obstacle stands for a list of one, everywhere
    one = multi_sampled_data_filter(p, v, u, o, dt=0.01)
    assert np.array_equal(one, multi_sampled_data_filter(p, v, u, [o], dt=0.01))
    with pytest.raises(TypeError, match="multi_sampled_data_filter.*'foo'"):
        multi_sampled_data_filter(p, v, u, [o], dt=0.01, foo=1)  # type: ignore[call-arg]
