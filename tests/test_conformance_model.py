"""The stated tolerance, the failure classification, the reference problems and bad input of check_states."""

from __future__ import annotations

import json

import numpy as np
import pytest

from cbfverify import FilterParams, safety_filter
from cbfverify.cli import main
from cbfverify.conformance import (
    CLASSES,
    ConformanceReport,
    Problem,
    Tolerance,
    check_filter,
    check_states,
)
from cbfverify.errors import InvalidArgument, InvalidShape, InvalidType
from cbfverify.multi import Obstacle, multi_filter, multi_filter_halfplanes, sequential_filter
from tests.test_conformance import PROJECTED, derived_bound, make_filter, unit_normal
from tests.tolerances import TOL

PRM = FilterParams()
N = 10_000  # ~660 states per stratum: every bug below shows on hundreds of them


def _noisy(rel: float):
    good = make_filter()

    def f(p, v, u):
        out = good(p, v, u)
        # A QP solver's error: relative to the answer, different on every state.
        rng = np.random.default_rng(p.shape[0])
        return out * (1 + rel * rng.standard_normal(out.shape))

    return f


# ---- tolerance model ---------------------------------------------------------------------------


def test_tolerance_validation_and_preset():
    assert Tolerance().strict
    t = Tolerance.solver(1e-6)
    assert (t.rtol, t.atol) == (1e-6, 1e-6) and not t.strict
    for bad in (-1.0, float("nan"), float("inf"), "1e-6", True):
        with pytest.raises(InvalidArgument):
            Tolerance(rtol=bad)
    with pytest.raises(InvalidArgument, match="not both"):
        check_filter(make_filter(), states=100, rtol=1e-6, tolerance=Tolerance())


def test_solver_noise_fails_strict_as_noise_level_and_passes_with_stated_tolerance():
    noisy = _noisy(1e-7)
    strict = check_filter(noisy, states=N)
    assert not strict.passed and strict.classification == "noise-level"
    assert 1e-8 < strict.worst_rel_error < 1e-6
    assert "noise-level" in strict.explanation()
    stated = check_filter(noisy, states=N, tolerance=Tolerance.solver(1e-6))
    assert stated.passed, stated.summary()


def test_an_error_above_the_stated_tolerance_still_fails():
    # A mutation review: the stated rtol or atol multiplied by 10 inside the allowance passed every
    # test (they only showed noise below the tolerance passing). Gaussian relative noise of sigma 1e-7
    # against a stated rtol of 1e-8 fails where |z| > 0.1, ~92 % of the judged states (measured 9,058 of
    # 9,412); at 10x that rtol it would be where |z| > 1, ~32 %. An offset of 1e-6 fails atol = 2e-7
    # and passes atol = 2e-6.
    noisy = check_filter(_noisy(1e-7), states=N, tolerance=Tolerance(rtol=1e-8), shrink=False)
    assert not noisy.passed and noisy.failures > 0.8 * noisy.states_checked, noisy.summary()
    good = make_filter()

    def offset(p, v, u):
        return good(p, v, u) + 1e-6

    assert not check_filter(offset, states=N, tolerance=Tolerance(atol=2e-7), shrink=False).passed
    assert check_filter(offset, states=N, tolerance=Tolerance(atol=2e-6), shrink=False).passed


@pytest.mark.parametrize(("fraction", "passes"), [(0.9, True), (1.1, False)])
def test_the_strict_model_allows_k_times_the_derived_bound_and_no_more(fraction: float, passes: bool) -> None:
    """An error of 0.9 / 1.1 times the strict allowance K B + 2 ulp (K = 4, documented) passes / fails.

    Mutants caught: the strict model's K B multiplied by 10 inside ``Tolerance.allowance``
    (``10 * self.factor * bound``: the report's ``"factor": 4.0``, the one literal that pinned K,
    still reads 4) passed every test; so did K dropped (``bound`` alone, 1 x B). B comes from
    :func:`cbfverify.rounding.filter_error_bound` (the cited derivation), K = 4 and the 2 ulps from
    the package docstring: not from the checker's code. The offset is along A / ||A||, into the
    feasible side: it stays on the projection's ray (the nearest-point check sees no perpendicular
    or backward component) and only loosens A u >= b.
    """
    p, v, u = PROJECTED

    def offset(p_, v_, u_):
        ref = safety_filter(p_, v_, u_, PRM)
        tau = 4.0 * derived_bound(p_, v_, u_) + 2.0 * np.spacing(np.abs(ref).max(axis=1))
        return ref + (fraction * tau)[:, None] * unit_normal(p_, v_)

    rep = check_states(offset, p, v, u, PRM, shrink=False)
    assert rep.states_checked == len(p)
    assert rep.passed is passes, rep.summary()
    # The worst error / tolerance is the fraction chosen, up to the offset's own rounding.
    assert abs(rep.worst_error - fraction) < TOL["conformance_offset_ratio_abs"], rep.worst_error
    if not passes:
        assert rep.failures == len(p) and rep.failures_by_check["reference"] == len(p)
    assert check_states(safety_filter, p, v, u, PRM, shrink=False).passed


def test_a_wrong_formula_still_fails_under_the_solver_tolerance_and_is_systematic():
    rep = check_filter(make_filter(cross=3.0), states=N, tolerance=Tolerance.solver(1e-6))
    assert not rep.passed and rep.classification == "systematic"
    assert rep.failures > 100 and rep.worst_rel_error > 1e-2
    assert not rep.counterexample.extreme and rep.counterexample.reproduces_alone


def test_scale_is_that_of_the_answer_not_of_the_state():
    # Far from the obstacle, moving away: u* = u_nom exactly. A port off by 10 there must fail,
    # although |p| = 1e16 (the projection bound B would be ~1e17 * u there).
    p, v, u = np.array([[1e16, 0.0]]), np.array([[1.0, 0.0]]), np.array([[0.5, 0.0]])
    off = lambda p_, v_, u_: u_ + 10.0  # noqa: E731
    rep = check_states(off, p, v, u, rtol=1e-6, atol=1e-6)
    assert not rep.passed and rep.counterexample.tolerance < 1e-5
    assert check_states(lambda p_, v_, u_: u_.copy(), p, v, u).passed


def test_worst_absolute_and_relative_errors_and_distribution_per_stratum():
    rep = check_filter(_noisy(1e-7), states=N)
    d = rep.to_dict()
    assert d["worst_abs_error"] > 0 and d["worst_rel_error"] > 0
    box = d["per_stratum"]["box"]
    assert set(box["abs_error"]) == {"p50", "p99", "max"} == set(box["rel_error"])
    assert 0 < box["rel_error"]["p50"] <= box["rel_error"]["p99"] <= box["rel_error"]["max"] < 1e-6
    assert "abs p99" in rep.summary()


# ---- failure classification and counterexamples ---------------------------------------------------


def test_garbage_beyond_1e100_fails_as_extreme_only_with_a_separate_counterexample():
    good = make_filter()

    def garbage(p, v, u):
        out = good(p, v, u)
        out[np.abs(np.hstack([p, v, u])).max(axis=1) > 1e100] = 0.0
        return out

    rep = check_filter(garbage, states=N)
    assert not rep.passed and rep.classification == "extreme-magnitude-only"
    assert rep.counterexample.extreme
    large = next(s for s in rep.per_stratum if s.stratum == "large-components")
    assert large.judged > 0.9 * large.states and large.failures > 0.5 * large.judged


def test_ordinary_counterexample_first_and_extreme_one_apart():
    bad = make_filter(cross=3.0)
    rep = check_filter(bad, states=N)
    c = rep.counterexample
    assert not c.extreme and max(abs(x) for x in (*c.p, *c.v, *c.u_nom)) < 1e3
    assert rep.extreme_counterexample is not None and rep.extreme_counterexample.extreme
    assert rep.failure_classes["extreme"] > 0 and rep.failure_classes["ordinary"] > 0


def test_safeguard_only():
    rep = check_filter(make_filter(guard_returns_nominal=True), states=N)
    assert rep.classification == "safeguard-only", rep.summary()


def test_batch_dependent_failures_are_not_shrunk_as_single_states():
    good = make_filter()

    def uses_the_batch(p, v, u):
        # Right on the first state of each call, off on the others (a constraint of the wrong shape).
        out = good(p, v, u)
        out[1:] += 1e-3
        return out

    rep = check_filter(uses_the_batch, states=5_000)
    assert rep.classification == "batch-dependent", rep.summary()
    assert rep.failure_classes["pass_alone"] > 0
    assert not rep.counterexample.reproduces_alone
    assert "DOES NOT REPRODUCE" in rep.summary()


def test_history_dependent_filter_is_batch_dependent():
    good = make_filter()
    state = {"calls": 0}

    def stale(p, v, u):
        # A re-solve that keeps a stale matrix: the first call's answer is right, every later one off.
        state["calls"] += 1
        out = good(p, v, u)
        return out if state["calls"] % 2 else out + 1e-3

    rep = check_filter(stale, states=5_000, shrink=False)
    assert rep.classification == "batch-dependent", rep.summary()


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_a_nondeterministic_filter_is_reported_not_an_internal_error(seed):
    # A filter that answers the same state two ways (noise on ~30 % of its calls, a seeded stream):
    # hypothesis' shrinking raised its Flaky error, an internal error of cbfverify with no message
    # (a reviewer's filter, about one run in three). Now: batch-dependent, and the counterexample
    # shown is one that failed (its batch's values when it passes on its own).
    good = make_filter()
    rng = np.random.default_rng(seed)

    def nondeterministic(p, v, u):
        out = good(p, v, u)
        return out + 1e-3 if rng.random() < 0.3 else out

    rep = check_filter(nondeterministic, states=2_000, seed=seed)
    assert not rep.passed and rep.classification == "batch-dependent", rep.summary()
    assert rep.counterexample.error_over_tolerance > 1.0, rep.summary()
    def multi_nondeterministic(p, v, u, c, r):
        out = multi_filter(p, v, u, [Obstacle(tuple(ck), float(rk)) for ck, rk in zip(c, r, strict=True)]).u
        return out + 1e-3 if rng.random() < 0.3 else out

    mrep = check_filter(multi_nondeterministic, states=2_000, seed=seed,
                        problem=Problem(obstacles=(Obstacle((0.0, 0.0), 1.0), Obstacle((2.5, 0.5), 0.8))))
    assert not mrep.passed and mrep.counterexample.error_over_tolerance > 1.0, mrep.summary()


def test_classes_are_the_documented_ones():
    assert CLASSES == ("batch-dependent", "extreme-magnitude-only", "safeguard-only", "noise-level", "systematic")
    with pytest.raises(InvalidArgument):
        ConformanceReport(passed=False, params=PRM, seed=0, states_checked=1, per_stratum=(), failures=0,
                          failures_by_check={}, worst_error=0.0, worst_abs_error=0.0, counterexample=None)


def test_non_float_outputs_are_failures():
    good = make_filter()
    rep = check_filter(lambda p, v, u: good(p, v, u) + 0j, states=2_000)
    assert not rep.passed and "complex" in rep.counterexample.raised
    rep = check_filter(lambda p, v, u: np.round(good(p, v, u)).astype(np.int64), states=2_000)
    assert not rep.passed and "int64" in rep.counterexample.raised
    rep = check_filter(lambda *a: (1 + 0j, 0.0), states=500, scalar=True)
    assert not rep.passed and "complex" in rep.counterexample.raised


# ---- the reference problems ------------------------------------------------------------------------


def test_problem_qp_drops_the_safeguard():
    no_guard = make_filter(eps=0.0)
    assert check_filter(no_guard, states=N, problem=Problem("qp")).passed
    assert not check_filter(no_guard, states=N).passed  # against the paper's filter it fails ...
    rep = check_filter(make_filter(), states=N, problem=Problem("qp"))  # ... and the paper's against qp
    assert not rep.passed
    assert rep.counterexample.p[0] ** 2 + rep.counterexample.p[1] ** 2 < 1e-9  # inside the safeguard disk


def test_problem_joint():
    obs = [Obstacle.from_params(PRM)]

    def joint(p, v, u):
        return multi_filter(p, v, u, obs, PRM, norm_bound=True).u

    rep = check_filter(joint, states=3_000, problem=Problem("joint"))
    assert rep.passed and rep.states_checked > 1_500
    assert sum(s.infeasible for s in rep.per_stratum) > 0  # (17) is empty on part of the states: not judged
    assert not check_filter(make_filter(), states=3_000, problem=Problem("joint")).passed


def test_input_box_problem_and_its_solver():
    ea = np.array([[1.0, 0.0], [-1.0, 0.0], [0.0, 1.0], [0.0, -1.0]])

    def box(ux, uy):
        def f(p, v, u):
            return multi_filter_halfplanes(p, v, u, [Obstacle.from_params(PRM)], PRM, extra_a=ea,
                                           extra_b=-np.array([ux, ux, uy, uy])).u
        return f

    prob = Problem("joint", input_box=(2.0, 1.5))
    assert check_filter(box(2.0, 1.5), states=3_000, problem=prob).passed
    rep = check_filter(box(2.0, 1.4), states=3_000, problem=prob)
    assert not rep.passed and abs(rep.counterexample.got[1]) <= 1.4 + 1e-12
    with pytest.raises(InvalidArgument, match="replaces the disk"):
        Problem("paper", input_box=(1.0, 1.0))
    for bad in ((0.0, 1.0), (1.0, float("inf")), (1.0,)):
        with pytest.raises(InvalidArgument):
            Problem("joint", input_box=bad)


def test_scene_conformance():
    obs = (Obstacle((0.0, 0.0), 1.0), Obstacle((2.5, 0.5), 0.6))

    def exact(p, v, u, centers, radii):
        assert centers.shape == (2, 2) and radii.shape == (2,)
        return multi_filter(p, v, u, [Obstacle(tuple(c), float(r)) for c, r in zip(centers, radii, strict=True)], PRM).u

    def naive(p, v, u, centers, radii):
        obs_ = [Obstacle(tuple(c), float(r)) for c, r in zip(centers, radii, strict=True)]
        return sequential_filter(p, v, u, obs_, PRM)

    prob = Problem(obstacles=obs)
    assert check_filter(exact, states=N, problem=prob).passed
    rep = check_filter(naive, states=N, problem=prob)
    assert not rep.passed and rep.classification == "systematic"
    assert rep.counterexample.reproduces_alone


def _scene_filter(rel: float):
    """multi_filter after a saturation written another way (one quotient, then a product), off by ``rel``."""

    def f(p, v, u, centers, radii):
        n = np.hypot(u[:, 0], u[:, 1])
        k = np.where(n > PRM.u_max, PRM.u_max / np.where(n > 0, n, 1.0), 1.0) * (1.0 + rel)
        obs = [Obstacle(tuple(c), float(r)) for c, r in zip(centers, radii, strict=True)]
        return multi_filter(p, v, u * k[:, None], obs, PRM).u

    return f


@pytest.mark.parametrize("obs", [(Obstacle((0.0, 0.0), 1.0),), (Obstacle((0.0, 0.0), 1.0), Obstacle((2.5, 0.5), 0.6))])
def test_scene_tolerance_covers_another_correct_saturation_and_no_more(obs):
    # A reviewer's filter: the exact several-obstacle answer after sat(u_nom) by hypot and one
    # quotient failed 71 of 2,316 states at 1.1x the tolerance (error_bound took the reference's
    # own rounding of sat(u_nom) as exact). The saturation's bound now counts; a saturation off
    # by 2^-40 (~4,000 ulps) still fails.
    prob = Problem(obstacles=obs)
    ok = check_filter(_scene_filter(0.0), states=3_000, problem=prob)
    assert ok.passed, ok.summary()
    bad = check_filter(_scene_filter(2.0**-40), states=3_000, problem=prob)
    assert not bad.passed and bad.failures > 100, bad.summary()  # "noise-level": 1e-12 relative


@pytest.mark.parametrize("radii", [(1.0, 1.0000001), (1.0, float(np.nextafter(1.0, 2.0)))])
def test_a_correct_float_filter_conforms_on_concentric_obstacles(radii):
    # A review: the exact QP on the float A_k, b_k (and a brute-force filter) failed 12-98 states
    # of ~3,900 at up to 4.1x the tolerance on two concentric obstacles: the reference solves such
    # states exactly, and its bound was the final rounding alone, not the float evaluation of
    # (11)-(12) that every float filter makes. The larger disk's half-plane implies the other's
    # (same A, larger b), so safety_filter with it alone is a correct filter of the scene.
    obs = (Obstacle((0.0, 0.0), radii[0]), Obstacle((0.0, 0.0), radii[1]))

    def larger_alone(p, v, u, centers, radii_):
        return safety_filter(p, v, u, FilterParams(obstacle_center=tuple(centers[1]), obstacle_radius=radii_[1]))

    def smaller_alone(p, v, u, centers, radii_):  # wrong where the larger disk's constraint binds
        return safety_filter(p, v, u, FilterParams(obstacle_center=tuple(centers[0]), obstacle_radius=radii_[0]))

    prob = Problem(obstacles=obs)
    ok = check_filter(larger_alone, states=5_000, problem=prob)
    assert ok.passed, ok.summary()
    if radii[1] - radii[0] > 1e-9:  # a 1-ulp larger radius is within every float filter's error
        bad = check_filter(smaller_alone, states=5_000, problem=prob)
        assert not bad.passed, bad.summary()


def test_a_far_obstacle_of_the_scene_does_not_make_ordinary_states_extreme():
    from cbfverify.conformance.reference import extreme_mask

    centres = [(0.0, 0.0), (1e30, 0.0)]
    p = np.array([[1.5, 0.3], [1e30 + 1e15, 2.0], [-1e31, 0.0]])
    v = np.array([[1.0, 0.0]] * 3)
    u = np.array([[0.5, 0.5]] * 3)
    # Near obstacle 0 (obstacle 1 far): ordinary. Near obstacle 1 (obstacle 0 far): ordinary too
    # (its offset 1e15, 2 is within range). Both far: extreme.
    assert extreme_mask(p, v, u, centres).tolist() == [False, False, True]
    assert extreme_mask(p[:1], v[:1], u[:1], centres[:1]).tolist() == [False]
    # A reviewer's scene: a filter without saturation fails at ordinary states near obstacle 0, and
    # every failure had read "extreme-magnitude-only".
    obs = (Obstacle((0.0, 0.0), 1.0), Obstacle((1e30, 0.0), 1.0))

    def no_saturation(p, v, u, c, r):
        return multi_filter(p, v, u, [Obstacle(tuple(ck), float(rk)) for ck, rk in zip(c, r, strict=True)],
                            FilterParams(u_max=1e30)).u

    rep = check_filter(no_saturation, states=3_000, problem=Problem(obstacles=obs))
    assert rep.classification == "systematic", rep.summary()
    assert not rep.counterexample.extreme


# ---- bad input to check_states -----------------------------------------------------------------


def test_check_states_bad_input():
    f = make_filter()
    with pytest.raises(InvalidArgument, match="zero states"):
        check_states(f, np.zeros((0, 2)), np.zeros((0, 2)), np.zeros((0, 2)))
    with pytest.raises(InvalidShape, match="shape"):
        check_states(f, [1.0, 2.0, 3.0], [1.0, 2.0, 3.0], [1.0, 2.0, 3.0])  # odd length
    with pytest.raises(InvalidShape):
        check_states(f, np.zeros((3, 3)), np.zeros((3, 3)), np.zeros((3, 3)))
    with pytest.raises(InvalidType, match="complex"):
        check_states(f, [1 + 1j, 2.0], [1.0, 2.0], [1.0, 2.0])
    with pytest.raises(InvalidType):
        check_states(f, ["a", "b"], [1.0, 2.0], [1.0, 2.0])
    assert check_states(f, [3.0, 2.0], [1.0, 0.0], [0.5, 0.5]).passed  # one state as a (2,) array


# ---- the CLI -----------------------------------------------------------------------------------


def scene_exact(p, v, u, centers, radii):
    """A several-obstacle filter for the CLI test (module level: importable as MODULE:FUNCTION)."""
    return multi_filter(p, v, u, [Obstacle(tuple(c), float(r)) for c, r in zip(centers, radii, strict=True)]).u


def scene_naive(p, v, u, centers, radii):
    return sequential_filter(p, v, u, [Obstacle(tuple(c), float(r)) for c, r in zip(centers, radii, strict=True)])


def test_cli_scene(tmp_path):
    scene = tmp_path / "scene.json"
    scene.write_text(json.dumps({"obstacles": [{"center": [0, 0], "radius": 1.0},
                                               {"center": [2.5, 0.5], "radius": 0.6}]}))
    base = ["--scene", str(scene), "--states", "3000", "--in-process", "--no-progress"]
    assert main(["check", "tests.test_conformance_model:scene_exact", *base]) == 0
    js = tmp_path / "r.json"
    assert main(["check", "tests.test_conformance_model:scene_naive", *base, "--json", str(js)]) == 1
    d = json.loads(js.read_text())
    assert len(d["problem"]["obstacles"]) == 2 and d["classification"] == "systematic"


def test_cli_tolerance_problem_and_usage(tmp_path, capsys):
    # In-process (--in-process) so that this test spawns no child; isolation is tested separately.
    js = tmp_path / "r.json"
    base = ["check", "cbfverify:safety_filter", "--states", "3000", "--in-process", "--no-progress"]
    assert main([*base, "--solver-tolerance", "1e-6", "--json", str(js)]) == 0
    d = json.loads(js.read_text())
    assert d["tolerance"] == {"factor": 4.0, "ulps": 2.0, "rtol": 1e-6, "atol": 1e-6} and d["verdict"] == "conforms"
    assert main([*base, "--problem", "qp", "--json", str(js)]) == 1
    d = json.loads(js.read_text())
    assert d["verdict"] == "does not conform" and d["classification"] in CLASSES and d["problem"]["name"] == "qp"
    assert "does not conform (" in capsys.readouterr().err
    assert main([*base, "--input-box", "1", "1", "--problem", "paper"]) == 2
    assert main([*base, "--solver-tolerance", "1e-6", "--rtol", "1e-3"]) == 2
    scene = tmp_path / "scene.json"
    scene.write_text(json.dumps({"obstacles": [{"center": [0, 0], "radius": 1.0}]}))
    assert main([*base, "--scene", str(scene)]) == 2  # safety_filter does not take (centers, radii)
    assert main([*base, "--scene", str(tmp_path / "missing.json")]) == 2
    err = capsys.readouterr().err
    assert "Traceback" not in err


def test_exact_halfplane_selection_agrees_with_the_float_path():
    # multi_filter_halfplanes' exact fallback (_exact_select_rows), run on every state, against its
    # float answer: the same minimiser, up to the float path's error estimate.
    from fractions import Fraction as F

    from cbfverify import formulas
    from cbfverify.multi import _exact_select_rows

    rng = np.random.default_rng(11)
    n = 200
    p, v, u = rng.uniform(-3, 3, (n, 2)), rng.uniform(-4, 4, (n, 2)), rng.uniform(-4, 4, (n, 2))
    ea = np.array([[1.0, 0.0], [-1.0, 0.0], [0.0, 1.0], [0.0, -1.0]])
    eb = -np.array([1.0, 1.0, 0.5, 0.5])  # a small box: some states are infeasible
    res = multi_filter_halfplanes(p, v, u, [Obstacle.from_params(PRM)], PRM, extra_a=ea, extra_b=eb)
    box_rows = [(F(float(a[0])), F(float(a[1])), F(float(b))) for a, b in zip(ea, eb, strict=True)]
    for i in range(n):
        row = formulas.ecbf_coefficients(F(float(p[i, 0])), F(float(p[i, 1])), F(float(v[i, 0])), F(float(v[i, 1])),
                                         F(PRM.lam), F(PRM.obstacle_radius))
        fe, x, y, _ = _exact_select_rows([row, *box_rows], (float(u[i, 0]), float(u[i, 1])))
        assert fe == bool(res.feasible[i])
        if fe:
            assert np.hypot(x - res.u[i, 0], y - res.u[i, 1]) <= res.error_bound[i] + 1e-15
    assert (~res.feasible).sum() > 5 and res.feasible.sum() > 50  # both cases were exercised


@pytest.mark.parametrize("problem", [Problem(), Problem("qp"), Problem("joint")])
def test_every_state_is_judged_beyond_range_or_infeasible(problem):
    rep = check_filter(make_filter(), states=1_500, problem=problem, shrink=False)
    for s in rep.per_stratum:
        assert s.judged + s.beyond_range + s.infeasible + s.not_run == s.states, s


@pytest.mark.parametrize("problem", [Problem(obstacles=(Obstacle((0.0, 0.0), 1.0),)), Problem(name="joint"),
                                     Problem(name="joint", input_box=(2.0, 2.0))], ids=["scene", "joint", "input-box"])
def test_a_non_finite_answer_fails_only_the_checks_made(problem):
    # The problems of cbfverify.multi make only the reference comparison; a NaN answer was counted
    # under ecbf-constraint and nearest-point too (failures_by_check {reference: 5, ecbf-constraint: 5, ...}).
    def nan(p, v, u, *scene):
        return np.full_like(u, np.nan)

    rep = check_filter(nan, states=200, problem=problem, shrink=False)
    assert rep.failures == rep.states_checked > 0
    assert rep.failures_by_check == {"reference": rep.failures, "ecbf-constraint": 0, "nearest-point": 0}
    assert rep.counterexample.failed_checks == ("reference",)
    # The one-obstacle problems make all three: a non-finite answer fails each at every judged state.
    paper = check_filter(nan, states=200, shrink=False)
    assert paper.failures_by_check == dict.fromkeys(("reference", "ecbf-constraint", "nearest-point"),
                                                    paper.failures)


def test_the_reference_line_counts_obstacles_in_the_singular_and_plural():
    one = Problem(obstacles=(Obstacle((0.0, 0.0), 1.0),)).describe()
    assert one.endswith("; 1 obstacle (cbfverify.multi)"), one
    two = Problem(obstacles=(Obstacle((0.0, 0.0), 1.0), Obstacle((3.0, 0.0), 1.0))).describe()
    assert two.endswith("; 2 obstacles (cbfverify.multi)"), two


def test_solver_tolerance_help_names_the_osqp_settings_of_the_analysis(capsys):
    # The help said "OSQP at eps 1e-8"; docs/conformance.md and analyses/conformance_filters.py use 1e-9.
    import re
    from pathlib import Path

    root = Path(__file__).resolve().parents[1]
    analysis = (root / "analyses" / "conformance_filters.py").read_text()
    eps = re.search(r'osqp_filter = _paper_qp\("osqp", eps_abs=([0-9e.-]+), eps_rel=\1, polish=True\)', analysis)
    assert eps, "analyses/conformance_filters.py's osqp_filter changed: update this test and the help"
    with pytest.raises(SystemExit):
        main(["check", "--help"])
    text = " ".join(capsys.readouterr().out.split())
    assert f"OSQP at eps_abs = eps_rel = {eps.group(1)} with polishing" in text, text
    docs = " ".join((root / "docs" / "conformance.md").read_text().split())
    assert f"OSQP at `eps_abs = eps_rel = {eps.group(1)}`" in docs


def test_the_json_example_of_the_docs_has_the_keys_of_a_real_report():
    # The example omitted ordinary_worst_error and ordinary_worst_rel_error, which every report has.
    import re
    from pathlib import Path

    page = (Path(__file__).resolve().parents[1] / "docs" / "conformance.md").read_text()
    block = re.search(r"## JSON \(`--json`.*?```json\n(.*?)```", page, re.S)
    assert block, "docs/conformance.md has no JSON example"
    example = json.loads(block.group(1))
    real = check_filter(make_filter(cross=3.0), states=2_000, shrink=False).to_dict()
    assert list(example) == list(real)
    assert list(example["counterexample"]) == list(real["counterexample"])
    assert list(example["per_stratum"]["box"]) == list(real["per_stratum"]["box"])
