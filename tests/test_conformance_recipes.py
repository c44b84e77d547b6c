"""The recipes of docs/conformance.md: QP filters through qpsolvers (DAQP, OSQP, Clarabel), checked in CI.

The filters live in analyses/conformance_filters.py (written as a qpsolvers user would write them);
analyses/conformance_recipes.py prints the full table at 20,000 states. Run in this process here
(isolate=False) to keep the suite fast; `cbfverify check` runs the same functions isolated.
"""

from __future__ import annotations

import importlib.util

import numpy as np
import pytest

from cbfverify.conformance import Problem, Tolerance, check_filter

needs_qpsolvers = pytest.mark.skipif(
    importlib.util.find_spec("qpsolvers") is None or importlib.util.find_spec("daqp") is None,
    reason="qpsolvers and daqp are in the test extra: pip install -e '.[test]'")

N = 3_000  # ~200 per stratum; a per-state QP costs ~50-100 us


@needs_qpsolvers
def test_daqp_filter_conforms_at_ordinary_magnitudes_with_the_solver_tolerance():
    from analyses.conformance_filters import daqp_filter

    rep = check_filter(daqp_filter, states=N, tolerance=Tolerance.solver(1e-6), shrink=False)
    # Whatever DAQP does at magnitudes beyond 1e20, no ordinary state fails.
    assert rep.passed or (rep.classification == "extreme-magnitude-only" and rep.failure_classes["ordinary"] == 0), \
        rep.summary()


@needs_qpsolvers
def test_wrong_b_fails_as_systematic_even_with_the_solver_tolerance():
    from analyses.conformance_filters import daqp_wrong_b_filter

    rep = check_filter(daqp_wrong_b_filter, states=N, tolerance=Tolerance.solver(1e-6))
    assert not rep.passed and rep.classification == "systematic"
    assert rep.failure_classes["ordinary"] > 100 and not rep.counterexample.extreme


@needs_qpsolvers
def test_daqp_box_filter_conforms_to_the_box_problem_and_a_wrong_box_does_not():
    from analyses.conformance_filters import daqp_box_filter

    assert check_filter(daqp_box_filter, states=N, tolerance=Tolerance.solver(1e-6),
                        problem=Problem("joint", input_box=(2.0, 2.0))).passed
    rep = check_filter(daqp_box_filter, states=N, tolerance=Tolerance.solver(1e-6),
                       problem=Problem("joint", input_box=(2.0, 1.5)), shrink=False)
    assert not rep.passed and rep.classification == "systematic"


@needs_qpsolvers
@pytest.mark.parametrize("name", ["osqp_filter", "clarabel_filter"])
def test_osqp_and_clarabel_filters_are_checked_and_their_errors_measured(name):
    import analyses.conformance_filters as filters

    rep = check_filter(getattr(filters, name), states=1_500, tolerance=Tolerance.solver(1e-6), shrink=False)
    # The finding itself is in docs/conformance.md (analyses/conformance_recipes.py); here: the check
    # runs on the filter, judges most states, and measures a solver-sized error on the box stratum.
    box = next(s for s in rep.per_stratum if s.stratum == "box")
    assert rep.states_checked > 0.9 * 1_500 and 0 < box.rel_error["p99"] < 1e-4


@needs_qpsolvers
def test_box_reference_agrees_with_daqp():
    import qpsolvers

    from cbfverify import FilterParams, ecbf_constraint
    from cbfverify.multi import Obstacle, multi_filter_halfplanes

    prm = FilterParams()
    rng = np.random.default_rng(3)
    p, v, u = rng.uniform(-4, 4, (300, 2)), rng.uniform(-2, 2, (300, 2)), rng.uniform(-6, 6, (300, 2))
    ea = np.array([[1.0, 0.0], [-1.0, 0.0], [0.0, 1.0], [0.0, -1.0]])
    eb = -np.array([2.0, 2.0, 1.5, 1.5])
    res = multi_filter_halfplanes(p, v, u, [Obstacle.from_params(prm)], prm, extra_a=ea, extra_b=eb)
    a, b = ecbf_constraint(p, v, prm)
    for i in range(300):
        x = qpsolvers.solve_qp(np.eye(2), -u[i], G=-a[i:i + 1], h=-b[i:i + 1], lb=-np.array([2.0, 1.5]),
                               ub=np.array([2.0, 1.5]), solver="daqp")
        assert (x is None) == (not res.feasible[i])
        if x is not None:
            # DAQP (active set, factorizations of 2x2 systems) is within ~1e-14 of the exact answer
            # on these O(1) states; 1e-12 leaves two orders of margin.
            assert np.max(np.abs(x - res.u[i])) <= 1e-12


needs_cbfpy = pytest.mark.skipif(importlib.util.find_spec("cbfpy") is None,
                                 reason="cbfpy is not installed (pip install cbfpy): its recipe is not checked")


@needs_cbfpy
def test_cbfpy_wrapper_solves_the_box_qp_and_its_defaults_do_not():
    import os

    os.environ.setdefault("JAX_ENABLE_X64", "1")
    from analyses.conformance_cbfpy import cbfpy_default, cbfpy_hard

    prob = Problem("qp", input_box=(2.0, 2.0))
    hard = check_filter(cbfpy_hard, states=1_500, tolerance=Tolerance.solver(1e-6), problem=prob, shrink=False)
    # The wrapper poses the same problem: away from solver failures the errors are at rounding level.
    box = next(s for s in hard.per_stratum if s.stratum == "box")
    assert box.failures == 0 and box.abs_error["p99"] < 1e-9, hard.summary()
    # At its defaults (a relaxed QP with slack penalty 1e3, solver_tol 1e-3) cbfpy solves another problem.
    soft = check_filter(cbfpy_default, states=1_500, tolerance=Tolerance.solver(1e-3), problem=prob, shrink=False)
    assert not soft.passed and soft.classification == "systematic"
