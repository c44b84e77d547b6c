"""Several obstacles and the joint problem (cbfverify.multi) and the ``multi`` check rows."""

from __future__ import annotations

import dataclasses
import itertools
import math
from fractions import Fraction
from typing import Any

import mpmath
import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

import cbfverify as cv
from cbfverify import bench, multi
from cbfverify._kernels import needs_strict
from cbfverify.checks import multi as mcheck
from cbfverify.errors import InvalidArgument, InvalidParameter, InvalidShape, InvalidType, NonFiniteInput
from cbfverify.multi import (
    MultiFilterResult,
    Obstacle,
    multi_constraints,
    multi_feasible,
    multi_filter,
    sequential_filter,
)
from cbfverify.params import FilterParams
from cbfverify.sampling import sample_all
from cbfverify.strategies import states
from cbfverify.verify import CheckContext
from tests.tolerances import TOL

PRM = FilterParams(obstacle_center=(0.25, -0.5), obstacle_radius=0.75)
OBS1 = [Obstacle.from_params(PRM)]
# states = 20_000: the multi-kkt sweep draws 1000 states, the other rows scale with quick.
CTX = CheckContext(seed=3, states=20_000, quick=True)
REL = TOL["multi_reference_rounding_rel"]
EX = TOL["multi_exact_rel"]


def scene(rng: np.random.Generator, k: int, n: int) -> tuple[list[Obstacle], Any, Any, Any]:
    return mcheck.random_scene(rng, k, n, PRM)


def data_scale(p: Any, v: Any, u_nom: Any, u: Any, obs: list[Obstacle], prm: FilterParams,
               norm_bound: bool = False) -> Any:
    """S = |u~|_1 + |u|_1 + max_k B_k/||A_k|| [+ U_max], written here from eq. (12)'s magnitudes."""
    p, v = np.atleast_2d(p), np.atleast_2d(v)
    ut = cv.saturate(np.atleast_2d(u_nom), prm.u_max)
    uu = np.where(np.isfinite(u), u, 0.0).reshape(-1, 2)
    beta = np.zeros(len(p))
    for o in obs:
        d = p - np.asarray(o.center)
        big_b = (2 * (v**2).sum(axis=1) + 4 * prm.lam * np.abs(d * v).sum(axis=1)
                 + prm.lam**2 * ((d**2).sum(axis=1) + o.radius**2))
        na = 2 * np.hypot(d[:, 0], d[:, 1])
        g = na * na >= prm.eps
        beta = np.maximum(beta, np.where(g, big_b / np.where(na > 0, na, 1.0), 0.0))
    return np.abs(ut).sum(axis=1) + np.abs(uu).sum(axis=1) + beta + (prm.u_max if norm_bound else 0.0)


def ref_qp(p: Any, v: Any, target: Any, obs: list[Obstacle], prm: FilterParams) -> tuple[Fraction, Fraction] | None:
    """Independent exact reference (not the module's code): the half-plane QP by rational enumeration.

    Eqs. (11)-(12) written out here in Fraction from the exact inputs; the safeguard (16) on the
    float ||A||^2 as the filters decide it; candidates u~, its projections, all vertices; the
    feasible one nearest u~ (the minimiser of a strictly convex objective over the polygon).
    """
    F = Fraction
    rows = []
    for o in obs:
        dx, dy = F(float(p[0])) - F(o.center[0]), F(float(p[1])) - F(o.center[1])
        vx, vy, lam = F(float(v[0])), F(float(v[1])), F(prm.lam)
        axf, ayf = 2 * (float(p[0]) - o.center[0]), 2 * (float(p[1]) - o.center[1])
        if axf * axf + ayf * ayf >= prm.eps:
            b = -(2 * (vx * vx + vy * vy) + 4 * lam * (dx * vx + dy * vy) + lam * lam * (dx * dx + dy * dy
                                                                                       - F(o.radius) ** 2))
            rows.append((2 * dx, 2 * dy, b))
    tx, ty = F(float(target[0])), F(float(target[1]))
    cands = [(tx, ty)]
    for ax, ay, b in rows:
        m = (b - ax * tx - ay * ty) / (ax * ax + ay * ay)
        cands.append((tx + m * ax, ty + m * ay))
    for (a1, b1, c1), (a2, b2, c2) in itertools.combinations(rows, 2):
        det = a1 * b2 - b1 * a2
        if det != 0:
            cands.append(((c1 * b2 - c2 * b1) / det, (a1 * c2 - a2 * c1) / det))
    feas = [c for c in cands if all(ax * c[0] + ay * c[1] >= b for ax, ay, b in rows)]
    return min(feas, key=lambda c: (c[0] - tx) ** 2 + (c[1] - ty) ** 2) if feas else None


# ---- API and validation -----------------------------------------------------------------------


def test_obstacle_validation() -> None:
    assert Obstacle((1, 2), 3).center == (1.0, 2.0)
    for bad in [((0.0, 0.0), 0.0), ((0.0, 0.0), -1.0), ((np.nan, 0.0), 1.0), ((0.0,), 1.0), ((0.0, 0.0), np.inf)]:
        with pytest.raises(InvalidParameter):
            Obstacle(*bad)  # type: ignore[arg-type]
    assert Obstacle.from_params(PRM) == Obstacle((0.25, -0.5), 0.75)
    assert hash(Obstacle((0, 0), 1)) == hash(Obstacle((0.0, 0.0), 1.0))


def test_argument_errors() -> None:
    p = np.zeros((3, 2))
    with pytest.raises(InvalidShape):
        multi_filter(np.zeros((3, 3)), p, p, OBS1, PRM)
    with pytest.raises(NonFiniteInput):
        multi_filter(np.full((3, 2), np.nan), p, p, OBS1, PRM)
    with pytest.raises(InvalidArgument):
        multi_filter(p, p, p, [], PRM)
    with pytest.raises(InvalidType):
        multi_filter(p, p, p, [((0, 0), 1)], PRM)  # type: ignore[list-item]
    # Outside the domain: solved exactly (far from the obstacle, at rest: u~ = 0 is the answer);
    # the naive composition, float arithmetic only, refuses it.
    far = np.array([[1e160, 0.0]])
    assert not multi.in_range(far, np.zeros((1, 2)), OBS1, PRM)
    res = multi_filter(far, np.zeros((1, 2)), np.zeros((1, 2)), OBS1, PRM)
    assert res.feasible[0] and (res.u == 0).all() and res.error_bound[0] <= 2 * 2.0**-1074
    with pytest.raises(InvalidArgument, match="outside the domain"):
        sequential_filter(far, np.zeros((1, 2)), np.zeros((1, 2)), OBS1, PRM)


def test_shapes_broadcast() -> None:
    rng = np.random.default_rng(0)
    obs, p, v, u = scene(rng, 3, 12)
    A, b = multi_constraints(p.reshape(3, 4, 2), v.reshape(3, 4, 2), obs, PRM)
    assert A.shape == (3, 4, 3, 2) and b.shape == (3, 4, 3)
    r = multi_filter(p.reshape(3, 4, 2), v.reshape(3, 4, 2), u[0], obs, PRM)
    assert r.u.shape == (3, 4, 2) and r.feasible.shape == (3, 4) and r.active.shape == (3, 4, 3)
    assert r.norm_active.shape == (3, 4) and r.error_bound.shape == (3, 4)
    flat = multi_filter(p, v, np.broadcast_to(u[0], p.shape), obs, PRM)
    np.testing.assert_array_equal(r.u.reshape(-1, 2), flat.u)
    assert multi.candidate_count(3) == 7 and multi.candidate_count(3, norm_bound=True) == 13
    assert multi_feasible(p[0], v[0], obs, PRM).shape == ()


# ---- K = 1 ------------------------------------------------------------------------------------


def test_constraints_k1_equal_ecbf_constraint_bitwise() -> None:
    rng = np.random.default_rng(1)
    for batch in sample_all(200, rng, PRM).values():
        keep = multi.in_range(batch.p, batch.v, OBS1, PRM)
        A, b = multi_constraints(batch.p[keep], batch.v[keep], OBS1, PRM)
        A0, b0 = cv.ecbf_constraint(batch.p[keep], batch.v[keep], PRM)
        assert np.array_equal(A[:, 0], A0) and np.array_equal(b[:, 0], b0), batch.stratum


def test_params_obstacle_fields_are_not_used() -> None:
    rng = np.random.default_rng(2)
    obs, p, v, u = scene(rng, 2, 50)
    other = dataclasses.replace(PRM, obstacle_center=(9.0, 9.0), obstacle_radius=0.1)
    assert np.array_equal(multi_filter(p, v, u, obs, PRM).u, multi_filter(p, v, u, obs, other).u, equal_nan=True)


def test_k1_equals_safety_filter_on_every_stratum() -> None:
    rng = np.random.default_rng(3)
    for batch in sample_all(300, rng, PRM).values():
        keep = multi.in_range(batch.p, batch.v, OBS1, PRM)
        p, v, u = batch.p[keep], batch.v[keep], batch.u_nom[keep]
        ref = cv.safety_filter(p, v, u, PRM)
        r = multi_filter(p, v, u, OBS1, PRM)
        assert r.feasible.all(), batch.stratum  # one guarded half-plane is never empty
        assert np.array_equal(r.u, ref), batch.stratum  # equal values (bit for bit up to the sign of 0)
        assert np.array_equal(sequential_filter(p, v, u, OBS1, PRM), ref), batch.stratum


@settings(max_examples=60)
@given(states(PRM))
def test_k1_equals_safety_filter_hypothesis(s: Any) -> None:
    if not multi.in_range(s.p, s.v, OBS1, PRM):
        return
    ref = cv.safety_filter(s.p, s.v, s.u_nom, PRM)
    assert np.array_equal(multi_filter(s.p, s.v, s.u_nom, OBS1, PRM).u, ref)


def _exact17(p: Any, v: Any, u: Any) -> tuple[float, float] | None:
    with mpmath.workprec(256):
        mp = mpmath.mpf
        ox, oy = PRM.obstacle_center
        sol = bench.joint_projection(mp(p[0]) - mp(ox), mp(p[1]) - mp(oy), mp(v[0]), mp(v[1]), mp(u[0]), mp(u[1]),
                                     lam=mp(PRM.lam), u_max=mp(PRM.u_max), r=mp(PRM.obstacle_radius),
                                     sqrt=mpmath.sqrt)
        return None if sol is None else (float(sol[0]), float(sol[1]))


def test_k1_disk_equals_exact_17() -> None:
    rng = np.random.default_rng(4)
    (o,), p, v, u = scene(rng, 1, 1500)
    p = np.asarray(PRM.obstacle_center) + (p - np.asarray(o.center)) * (PRM.obstacle_radius / o.radius)
    r = multi_filter(p, v, u, OBS1, PRM, norm_bound=True)
    np.testing.assert_array_equal(r.feasible, cv.is_feasible(p, v, PRM))
    assert 0 < r.feasible.sum() < len(p)  # both kinds present
    assert r.norm_active.any() and (r.feasible & ~r.norm_active).any()
    scale = data_scale(p, v, u, r.u, OBS1, PRM, True)
    for i in range(len(p)):
        ex = _exact17(p[i], v[i], u[i])
        assert (ex is None) == (not r.feasible[i])
        if ex is not None:
            assert np.abs(r.u[i] - ex).max() <= EX * scale[i], i
    # Nowhere is the output outside the disk by more than the fixed tolerance.
    f = r.feasible
    assert (np.hypot(*r.u[f].T) <= PRM.u_max * (1 + 16 * REL) + EX * scale[f]).all()


def test_k1_disk_feasibility_matches_18_near_the_boundary() -> None:
    rng = np.random.default_rng(5)
    batch = sample_all(400, rng, PRM)["feasibility-boundary"]
    keep = multi.in_range(batch.p, batch.v, OBS1, PRM)
    p, v = batch.p[keep], batch.v[keep]
    A, _ = multi_constraints(p, v, OBS1, PRM)
    g = (A[:, 0] ** 2).sum(axis=1) >= PRM.eps  # the safeguard drops the constraint; (18) does not
    np.testing.assert_array_equal(multi_feasible(p[g], v[g], OBS1, PRM, norm_bound=True),
                                  cv.is_feasible(p[g], v[g], PRM))


# ---- K >= 2 -------------------------------------------------------------------------------------


@pytest.mark.parametrize("norm_bound", [False, True])
def test_permutation_invariance(norm_bound: bool) -> None:
    rng = np.random.default_rng(6)
    obs, p, v, u = scene(rng, 4, 800)
    r0 = multi_filter(p, v, u, obs, PRM, norm_bound=norm_bound)
    for perm in [(3, 2, 1, 0), (1, 3, 0, 2)]:
        r = multi_filter(p, v, u, [obs[i] for i in perm], PRM, norm_bound=norm_bound)
        np.testing.assert_array_equal(r.feasible, r0.feasible)
        f = r0.feasible
        # The exact minimiser is unique; the two computed ones are each within EX * S of it.
        tol = EX * (data_scale(p, v, u, r.u, obs, PRM, norm_bound) + data_scale(p, v, u, r0.u, obs, PRM, norm_bound))
        assert (np.abs(r.u[f] - r0.u[f]).max(axis=1) <= tol[f]).all()
        assert np.isnan(r.u[~f]).all()


@pytest.mark.parametrize("norm_bound", [False, True])
def test_feasible_command_is_returned(norm_bound: bool) -> None:
    rng = np.random.default_rng(7)
    obs, p, v, u = scene(rng, 3, 2000)
    A, b = multi_constraints(p, v, obs, PRM)
    ut = cv.saturate(u, PRM.u_max)
    ok = (np.einsum("nkj,nj->nk", A, ut) >= b).all(axis=1)
    assert ok.sum() > 100
    r = multi_filter(p[ok], v[ok], u[ok], obs, PRM, norm_bound=norm_bound)
    assert r.feasible.all() and np.array_equal(r.u, ut[ok]) and not r.active.any()


@pytest.mark.parametrize("k", [2, 3, 5])
@pytest.mark.parametrize("norm_bound", [False, True])
def test_kkt_certifies_every_answer(k: int, norm_bound: bool) -> None:
    rng = np.random.default_rng(10 + k)
    obs, p, v, u = scene(rng, k, 1500)
    r = multi_filter(p, v, u, obs, PRM, norm_bound=norm_bound)
    rep = mcheck.kkt_certify(p, v, u, obs, PRM, r, norm_bound=norm_bound)
    assert rep.certified == rep.feasible > 0
    # Binding is exercised: some answers have two active constraints (a vertex).
    assert (r.active.sum(axis=1) + r.norm_active >= 2).any()
    np.testing.assert_array_equal(r.feasible, multi_feasible(p, v, obs, PRM, norm_bound=norm_bound))


def test_kkt_certify_rejects_a_perturbed_answer() -> None:
    rng = np.random.default_rng(8)
    obs, p, v, u = scene(rng, 3, 500)
    r = multi_filter(p, v, u, obs, PRM)
    moved = dataclasses.replace(r, u=r.u + 1e-6)
    rep = mcheck.kkt_certify(p, v, u, obs, PRM, moved, norm_bound=False)
    assert rep.certified < rep.feasible


def test_dyadic_states_equal_the_exact_rational_qp() -> None:
    rng = np.random.default_rng(9)
    obs = [Obstacle((0.5, 0.25), 0.5), Obstacle((-0.75, 0.5), 0.625), Obstacle((0.0, -1.0), 0.375)]
    p = rng.integers(-16, 17, (300, 2)) / 8.0
    v = rng.integers(-8, 9, (300, 2)) / 8.0
    u = rng.integers(-16, 17, (300, 2)) / 16.0  # |u| <= sqrt(2) < U_max: no saturation, exact target
    r = multi_filter(p, v, u, obs, PRM)
    scale = data_scale(p, v, u, r.u, obs, PRM)
    for i in range(len(p)):
        ex = ref_qp(p[i], v[i], u[i], obs, PRM)
        assert (ex is None) == (not r.feasible[i])
        if ex is not None:
            dev = max(abs(Fraction(float(r.u[i, j])) - ex[j]) for j in range(2))
            assert dev <= EX * scale[i]


def test_multi_feasible_exact_against_rational() -> None:
    rng = np.random.default_rng(11)
    obs, p, v, _ = scene(rng, 5, 400)
    f = multi_feasible(p, v, obs, PRM)
    g = (multi_constraints(p, v, obs, PRM)[0] ** 2).sum(axis=-1) >= PRM.eps
    for i in range(0, len(p), 4):
        assert bool(f[i]) == mcheck.exact_feasible(p[i], v[i], obs, PRM, g[i])


def test_infeasible_rows_are_nan_not_silent() -> None:
    # Robot between two obstacles, rushing at the first at speed lam |d| = 5: b_1 = lam^2 (|d|^2 + r^2)
    # = 26 > U_max ||A_1|| = 20, so with the disk the set is empty (test (18) for that obstacle).
    obs = [Obstacle((-5.0, 0.0), 1.0), Obstacle((5.0, 0.0), 1.0)]
    p, v, u = np.array([[0.0, 0.0]]), np.array([[-5.0, 0.0]]), np.array([[0.0, 0.0]])
    r = multi_filter(p, v, u, obs, PRM, norm_bound=True)
    assert not r.feasible[0] and np.isnan(r.u[0]).all() and not r.active.any() and np.isnan(r.error_bound[0])
    assert not multi_feasible(p, v, obs, PRM, norm_bound=True)[0]


def test_exact_fallback_decides_ties() -> None:
    # Exactly on (18)'s boundary: d = (2, 0), v = (-1, 0), lam = r = 1 give b = 3 and ||A|| = 4,
    # so U_max = 3/4 makes b = U_max ||A||: the set is the single point (3/4, 0). The float
    # margin is 0, inside its error bound: the rational fallback decides.
    obs = [Obstacle((0.0, 0.0), 1.0)]
    p, v, u = np.array([[2.0, 0.0]]), np.array([[-1.0, 0.0]]), np.array([[0.0, 1.0]])
    prm = FilterParams(u_max=0.75)
    assert multi_feasible(p, v, obs, prm, norm_bound=True)[0] and cv.is_feasible(p, v, prm)[0]
    r = multi_filter(p, v, u, obs, prm, norm_bound=True)
    # Resolved exactly and rounded once: within half an ulp.
    assert r.feasible[0] and np.abs(r.u[0] - [0.75, 0.0]).max() <= REL * 0.75
    below = FilterParams(u_max=float(np.nextafter(0.75, 0.0)))
    assert not multi_feasible(p, v, obs, below, norm_bound=True)[0] and not cv.is_feasible(p, v, below)[0]
    assert not multi_filter(p, v, u, obs, below, norm_bound=True).feasible[0]


def test_sequential_filter_can_violate_an_earlier_constraint() -> None:
    claim = mcheck._remark_claim(CTX, mcheck.Solvers(), True)
    assert claim.verdict == "reproduced" and claim.details["naive_violates"] > 0
    # The witness is a state outside both obstacles (a review: the worst one had collided already).
    ce0 = claim.counterexample or {}
    assert all(math.dist(ce0["p"], o[:2]) > o[2] for o in ce0["obstacles"])
    assert claim.recheck_ok() is True
    ce = dict(claim.counterexample or {})
    ce["u_naive"] = [0.0, 0.0]  # tampered evidence must not re-check
    assert claim.recheck is not None and not claim.recheck(dataclasses.replace(claim, counterexample=ce))
    inside = dict(claim.counterexample or {})
    o0 = inside["obstacles"][0]
    inside["p"] = [o0[0], o0[1]]  # a witness inside an obstacle does not re-check either
    assert not claim.recheck(dataclasses.replace(claim, counterexample=inside))


# ---- the check rows catch broken solvers --------------------------------------------------------


def _first_line_only(p, v, u, obstacles, params=None, *, norm_bound=False):  # type: ignore[no-untyped-def]
    """Omits the vertex candidates: at a vertex, returns the projection onto one of its lines."""
    r = multi_filter(p, v, u, obstacles, params, norm_bound=norm_bound)
    A, b = multi_constraints(p, v, obstacles, params)
    ut = cv.saturate(u, params.u_max)
    out = r.u.copy()
    for i in np.flatnonzero(r.active.sum(axis=1) >= 2):
        k = int(np.flatnonzero(r.active[i])[0])
        a = A[i, k]
        out[i] = ut[i] + max(0.0, (b[i, k] - a @ ut[i]) / (a @ a)) * a
    return dataclasses.replace(r, u=out)


def _flipped_correction(p, v, u, obstacles, params=None, *, norm_bound=False):  # type: ignore[no-untyped-def]
    """Moves the command the wrong way (a sign flip of the correction)."""
    r = multi_filter(p, v, u, obstacles, params, norm_bound=norm_bound)
    ut = cv.saturate(u, params.u_max)
    return dataclasses.replace(r, u=2 * ut - r.u)


def _claims_infeasible(p, v, u, obstacles, params=None, *, norm_bound=False):  # type: ignore[no-untyped-def]
    """Declares every fifth feasible state infeasible."""
    r = multi_filter(p, v, u, obstacles, params, norm_bound=norm_bound)
    f = r.feasible.copy()
    f[::5] = False
    return MultiFilterResult(u=np.where(f[:, None], r.u, np.nan), feasible=f, active=r.active & f[:, None],
                             norm_active=r.norm_active & f, error_bound=np.where(f, r.error_bound, np.nan))


def _ignores_disk(p, v, u, obstacles, params=None, *, norm_bound=False):  # type: ignore[no-untyped-def]
    return multi_filter(p, v, u, obstacles, params, norm_bound=False)


def _one_ulp_off(p, v, u, obstacles, params=None, *, norm_bound=False):  # type: ignore[no-untyped-def]
    r = multi_filter(p, v, u, obstacles, params, norm_bound=norm_bound)
    return dataclasses.replace(r, u=np.nextafter(r.u, np.inf))


@pytest.fixture(scope="module")
def good_claims() -> dict[str, Any]:
    return {c.id: c for c in mcheck.multi_claims(CTX)}


def test_check_rows_pass(good_claims: dict[str, Any]) -> None:
    assert set(good_claims) == {"multi-kkt", "multi-k1-equals-reference", "multi-joint-equals-17", "remark-II-multi",
                                "multi-squeeze"}
    assert good_claims["multi-squeeze"].verdict == "confirmed" and good_claims["multi-squeeze"].subject == "toolkit"
    for cid in ("multi-kkt", "multi-k1-equals-reference", "multi-joint-equals-17"):
        assert good_claims[cid].subject == "toolkit" and good_claims[cid].verdict == "confirmed", cid
    remark = good_claims["remark-II-multi"]
    # The paper's existence claim, reproduced by a re-checked witness, with the existence statement.
    assert remark.subject == "paper" and remark.verdict == "reproduced" and remark.kind == "existence"
    assert remark.statistics.startswith("existence: ")
    assert "Extension to multiple obstacles would require either a QP solver or an active-set argument" in \
        remark.statement


@pytest.mark.parametrize("broken", [_first_line_only, _flipped_correction, _claims_infeasible])
def test_kkt_row_catches_broken_solver(broken: Any) -> None:
    claim = mcheck._kkt_claim(CTX, mcheck.Solvers(filter=broken))
    assert claim.verdict == "refuted" and claim.counterexample is not None


def test_kkt_failure_makes_remark_inconclusive() -> None:
    claim = mcheck._remark_claim(CTX, mcheck.Solvers(), False)
    assert claim.verdict == "inconclusive"


def test_remark_with_a_correct_naive_is_not_confirmed() -> None:
    def exact(p, v, u, obstacles, params=None):  # type: ignore[no-untyped-def]
        return multi_filter(p, v, u, obstacles, params).u

    claim = mcheck._remark_claim(CTX, mcheck.Solvers(naive=exact), True)
    assert claim.verdict == "inconclusive" and claim.details["naive_violates"] == 0


def test_k1_row_catches_one_ulp() -> None:
    assert mcheck._k1_claim(CTX, mcheck.Solvers(filter=_one_ulp_off)).verdict == "refuted"

    def bad_naive(p, v, u, obstacles, params=None):  # type: ignore[no-untyped-def]
        return cv.saturate(u, params.u_max)  # forgets the projection

    assert mcheck._k1_claim(CTX, mcheck.Solvers(naive=bad_naive)).verdict == "refuted"


@pytest.mark.parametrize("broken", [_ignores_disk, _flipped_correction])
def test_joint_row_catches_broken_solver(broken: Any) -> None:
    assert mcheck._joint_claim(CTX, mcheck.Solvers(filter=broken)).verdict == "refuted"


def test_same_seed_same_rows(good_claims: dict[str, Any]) -> None:
    again = {c.id: c for c in mcheck.multi_claims(CTX)}
    for cid, c in good_claims.items():
        assert (c.verdict, c.evidence, c.counterexample) == (again[cid].verdict, again[cid].evidence,
                                                            again[cid].counterexample)


@settings(max_examples=40)
@given(st.integers(2, 4), st.integers(0, 2**32 - 1), st.booleans())
def test_random_scenes_certify(k: int, seed: int, norm_bound: bool) -> None:
    obs, p, v, u = scene(np.random.default_rng(seed), k, 64)
    r = multi_filter(p, v, u, obs, PRM, norm_bound=norm_bound)
    rep = mcheck.kkt_certify(p, v, u, obs, PRM, r, norm_bound=norm_bound)
    assert rep.certified == rep.feasible
    for perm in itertools.islice(itertools.permutations(range(k)), 1, 2):
        r2 = multi_filter(p, v, u, [obs[i] for i in perm], PRM, norm_bound=norm_bound)
        np.testing.assert_array_equal(r2.feasible, r.feasible)


def test_duplicate_and_collinear_obstacles() -> None:
    # A repeated obstacle gives two identical lines (determinant exactly 0); states on the line
    # through three collinear centres give parallel constraint lines.
    rng = np.random.default_rng(12)
    o = Obstacle((0.0, 0.0), 1.0)
    prm = FilterParams()
    (o1,), p, v, u = mcheck.random_scene(rng, 1, 600, prm)
    p = p - np.asarray(o1.center)
    p[:200, 1] = 0.0
    assert np.array_equal(multi_filter(p, v, u, [o, o], prm).u, cv.safety_filter(p, v, u, prm))
    for obs in ([o, o], [o, Obstacle((3.0, 0.0), 1.0), Obstacle((-3.0, 0.0), 0.5)]):
        for nb in (False, True):
            r = multi_filter(p, v, u, obs, prm, norm_bound=nb)
            rep = mcheck.kkt_certify(p, v, u, obs, prm, r, norm_bound=nb)
            assert rep.certified == rep.feasible > 0
            np.testing.assert_array_equal(r.feasible, multi_feasible(p, v, obs, prm, norm_bound=nb))


@pytest.mark.parametrize("prm", [FilterParams(lam=3.0, u_max=0.5), FilterParams(lam=0.2, u_max=10.0)])
def test_other_parameters_certify(prm: FilterParams) -> None:
    obs, p, v, u = mcheck.random_scene(np.random.default_rng(13), 5, 800, prm)
    for nb in (False, True):
        r = multi_filter(p, v, u, obs, prm, norm_bound=nb)
        rep = mcheck.kkt_certify(p, v, u, obs, prm, r, norm_bound=nb)
        assert rep.certified == rep.feasible > 0


def test_agrees_with_osqp() -> None:
    obs, p, v, u = scene(np.random.default_rng(14), 3, 40)
    r = multi_filter(p, v, u, obs, PRM)
    A, b = multi_constraints(p, v, obs, PRM)
    ut = cv.saturate(u, PRM.u_max)
    g = (A**2).sum(axis=-1) >= PRM.eps
    for i in range(len(p)):
        with bench.quiet_c_stdout():
            x, status = mcheck._osqp_halfplane(ut[i], A[i], b[i], g[i])
        assert status in ("solved", "trivial") and r.feasible[i]
        assert np.abs(x - r.u[i]).max() <= TOL["multi_osqp_abs"]


# ---- review regressions: ambiguous selections, range, strict parameters, independent certificates -----


def test_wedge_outside_regression() -> None:
    # Reviewer's counterexample (Table I parameters): robot at rest at the origin, outside two
    # obstacles whose lines cross at an angle of 2^-25; targets just beside the vertex. The old
    # selection returned the projection onto one line, 5.7e-8 from the true vertex (certified).
    prm = FilterParams()
    s = 2.0**-25
    obs = [Obstacle((0.0, -1.0), 0.999), Obstacle((s, -1.0), 0.999 * float(np.sqrt(1 + s * s)))]
    z = np.zeros(2)
    A, b = multi_constraints(z, z, obs, prm)
    xv = float((b[0] * A[1, 1] - b[1] * A[0, 1]) / (A[0, 0] * A[1, 1] - A[0, 1] * A[1, 0]))
    t = np.stack([xv + np.geomspace(1e-10, 1e-5, 200), np.full(200, -1.9)], axis=1)
    zz = np.zeros_like(t)
    r = multi_filter(zz, zz, t, obs, prm)
    assert r.feasible.all()
    scale = data_scale(zz, zz, t, r.u, obs, prm)
    worst = 0.0
    for i in range(len(t)):
        ex = ref_qp(z, z, t[i], obs, prm)
        assert ex is not None
        dev = max(abs(Fraction(float(r.u[i, j])) - ex[j]) for j in range(2))
        worst = max(worst, float(dev / Fraction(float(scale[i]))))
        assert dev <= EX * scale[i], (i, r.u[i].tolist(), [float(ex[0]), float(ex[1])])
    assert worst <= EX
    # The certificate with data-derived tolerances still passes the correct answers.
    rep = mcheck.kkt_certify(zz, zz, t, obs, prm, r, norm_bound=False)
    assert rep.certified == rep.feasible


def test_case213_regression() -> None:
    # Reviewer's case: p = v = 0, three nearly collinear centres; the old answer [-0.339, 0.215]
    # violated constraint 2 by 8.25e-9 exactly; the exact optimum is near (59.06, 213.53).
    prm = FilterParams(lam=1.0, u_max=2.0)
    obs = [Obstacle((0.7354112797367934, -0.20478270584793126), 1.0815534295441567),
           Obstacle((-1.260826664644101, 0.351088588524574), 0.8405821773802963),
           Obstacle((1.1691883932507108, -0.32557108303551063), 1.5512004159520008)]
    t = np.array([[-0.3391071268014315, 0.2154129708800585]])
    z = np.zeros((1, 2))
    r = multi_filter(z, z, t, obs, prm)
    ex = ref_qp(z[0], z[0], t[0], obs, prm)
    assert ex is not None and r.feasible[0]
    dev = max(abs(Fraction(float(r.u[0, j])) - ex[j]) for j in range(2))
    assert dev <= EX * data_scale(z, z, t, r.u, obs, prm)[0]


@pytest.mark.parametrize("family", [0, 1])
def test_near_concurrent_and_near_parallel_families_exact(family: int) -> None:
    rng = np.random.default_rng(20 + family)
    prm = FilterParams()
    n_exact = 0
    for _ in range(25):
        obs, t = mcheck.degenerate_scene(rng, family, 20)
        z = np.zeros_like(t)
        r = multi_filter(z, z, t, obs, prm)
        scale = data_scale(z, z, t, r.u, obs, prm)
        ts = cv.saturate(t, prm.u_max)
        for i in range(len(t)):
            ex = ref_qp(z[i], z[i], ts[i], obs, prm)
            assert (ex is None) == (not r.feasible[i])
            if ex is not None:
                dev = max(abs(Fraction(float(r.u[i, j])) - ex[j]) for j in range(2))
                assert dev <= EX * scale[i]
                n_exact += 1
    assert n_exact > 200


def test_in_range_boundary() -> None:
    obs = [Obstacle((0.0, 0.0), 1e-50)]
    prm = FilterParams(u_max=1e-50, eps=1e-250)
    zero = np.zeros((1, 2))
    inside = np.array([[3e-50, 1e-60]])  # smallest nonzero component exactly at the bound
    below = np.array([[3e-50, 9e-61]])
    assert multi.in_range(inside, zero, obs, prm) and not multi.in_range(below, zero, obs, prm)
    assert multi_filter(inside, zero, zero, obs, prm).feasible[0]
    # Below the edge the state is solved exactly (here as inside: at rest, outside the obstacle).
    out = multi_filter(below, zero, zero, obs, prm)
    assert out.feasible[0] and (out.u == 0).all() and multi_feasible(below, zero, obs, prm)
    with pytest.raises(InvalidArgument, match="outside the domain"):
        sequential_filter(below, zero, zero, obs, prm)
    assert multi.in_range(np.array([[1e60, 0.0]]), zero, OBS1, PRM)
    assert not multi.in_range(np.array([[1.01e60, 0.0]]), zero, OBS1, PRM)
    # Radii and parameters outside [1e-60, 1e60] put every state outside.
    assert not multi.in_range(zero, zero, [Obstacle((0.0, 0.0), 1e-61)], PRM)
    assert not multi.in_range(zero, zero, OBS1, FilterParams(u_max=1e61))


@pytest.mark.parametrize("s", [1e-55, 1e55])
def test_scaled_scenes_certify_near_the_domain_edge(s: float) -> None:
    # The whole problem scaled by s (u_max with it): the certificates' tolerances are relative to
    # the data's scale, so they hold unchanged; the disk path (b^2 in the chord ends) included.
    prm = FilterParams(u_max=2.0 * s, eps=1e-250 if s < 1 else 1e-10)
    obs0, p, v, u = mcheck.random_scene(np.random.default_rng(18), 3, 300, FilterParams())
    obs = [Obstacle((o.center[0] * s, o.center[1] * s), o.radius * s) for o in obs0]
    p, v, u = p * s, v * s, u * s
    assert multi.in_range(p, v, obs, prm).all()
    for nb in (False, True):
        r = multi_filter(p, v, u, obs, prm, norm_bound=nb)
        rep = mcheck.kkt_certify(p, v, u, obs, prm, r, norm_bound=nb)
        assert rep.certified == rep.feasible > 0


def test_strict_parameters_refused_and_k1_equality_just_above() -> None:
    strict = FilterParams(eps=1e-300)  # eps < 2^-960: the reference's strict kernels
    assert needs_strict(strict.u_max, strict.eps)
    z = np.zeros((1, 2))
    for fn in (lambda: multi_filter(z + 2, z, z, OBS1, strict), lambda: multi_feasible(z + 2, z, OBS1, strict),
               lambda: sequential_filter(z + 2, z, z, OBS1, strict)):
        with pytest.raises(InvalidParameter, match="needs_strict"):
            fn()
    ok = dataclasses.replace(PRM, eps=2.0**-960)
    assert not needs_strict(ok.u_max, ok.eps)
    rng = np.random.default_rng(15)
    for batch in sample_all(100, rng, ok).values():
        keep = multi.in_range(batch.p, batch.v, OBS1, ok)
        p, v, u = batch.p[keep], batch.v[keep], batch.u_nom[keep]
        assert np.array_equal(multi_filter(p, v, u, OBS1, ok).u, cv.safety_filter(p, v, u, ok)), batch.stratum


def test_duplicates_are_removed() -> None:
    rng = np.random.default_rng(16)
    obs, p, v, u = scene(rng, 2, 300)
    r = multi_filter(p, v, u, obs, PRM)
    r8 = multi_filter(p, v, u, obs * 4, PRM)
    assert np.array_equal(r.u, r8.u, equal_nan=True) and r8.active.shape == (300, 8)
    np.testing.assert_array_equal(r8.active[:, :2], r.active)
    np.testing.assert_array_equal(r8.active[:, 6:], r.active)


def test_result_check_method() -> None:
    obs, p, v, u = scene(np.random.default_rng(17), 3, 50)
    r = multi_filter(p, v, u, obs, PRM)
    r.check()
    with pytest.raises(InvalidArgument):
        MultiFilterResult(u=r.u, feasible=r.feasible, active=r.active, norm_active=r.norm_active,
                          error_bound=r.error_bound[:3])
    bad = dataclasses.replace(r, u=np.where(r.feasible[:, None], np.nan, r.u))
    with pytest.raises(InvalidArgument):
        bad.check()


def _sloppy(p, v, u, obstacles, params=None, *, norm_bound=False):  # type: ignore[no-untyped-def]
    """The reviewer's selfbound.py: 3e-8 toward u~ (infeasible), claiming an error bound that covers it."""
    r = multi_filter(p, v, u, obstacles, params, norm_bound=norm_bound)
    ut = cv.saturate(u, params.u_max)
    scale = 1 + np.abs(ut).sum(-1) + np.abs(r.u).sum(-1)
    d = ut - r.u
    n = np.hypot(*d.T)
    step = np.where(n > 0, 3e-8 / np.where(n > 0, n, 1), 0)
    return dataclasses.replace(r, u=r.u + step[:, None] * d, error_bound=np.where(r.feasible, 5e-7 * scale, np.nan))


def test_kkt_row_catches_self_bounding_solver() -> None:
    claim = mcheck._kkt_claim(CTX, mcheck.Solvers(filter=_sloppy))
    assert claim.verdict == "refuted"
    tot = claim.details["totals"]
    assert tot["certified"] < tot["feasible"]
    assert claim.details["dyadic"]["mismatch"] > 0 and claim.details["degenerate"]["mismatch"] > 0
    rep_joint = mcheck._joint_claim(CTX, mcheck.Solvers(filter=_sloppy))
    assert rep_joint.verdict == "refuted"


def test_kkt_row_catches_broken_feasibility() -> None:
    def flipped(p, v, obstacles, params=None, *, norm_bound=False):  # type: ignore[no-untyped-def]
        return ~np.asarray(multi_feasible(p, v, obstacles, params, norm_bound=norm_bound))

    claim = mcheck._kkt_claim(CTX, mcheck.Solvers(feasible=flipped))
    assert claim.verdict == "refuted" and claim.details["totals"]["feasibility_disagree"] > 0


def test_osqp_feasibility_disagreements_count() -> None:
    claim = mcheck._kkt_claim(CTX, mcheck.Solvers(filter=_claims_infeasible))
    assert claim.details["osqp"]["feasibility_disagree"] > 0 and claim.details["osqp_disagree"] > 0


# A state from the second review: feasibility of the disk problem changed under an exact
# power-of-two rescaling, because the 256-bit tie tolerance had an absolute term (2^-200)
# that dominates once residuals are ~1e-60. The set is empty at every scale.
_REVIEW2 = {
    "p": [-4.036757776608594e-29, -3.43929929445712e-31],
    "v": [-4.0234581327329075e-32, 1.9710245662093472e-32],
    "u": [1.9715249742985533e-30, -2.4613493692008704e-30],
    "obs": [((-3.952816643862139e-29, -4.4221799877440216e-29), 4.2759682226492204e-29),
            ((-4.062178651336002e-29, 1.274979325614151e-29), 1.4164836160165697e-29),
            ((-4.018576529721678e-29, -9.84766814859264e-30), 8.319872375573009e-30),
            ((-4.0425576008899594e-29, 2.5709964652022283e-30), 3.8718380499581314e-30),
            ((-4.041535772218569e-29, 2.1536334009957504e-30), 3.43469044883077e-30)],
    "lam": 1.2856232576884599, "u_max": 6.0285021508308905e-30, "eps": 1.5954139449824103e-60,
}


@pytest.mark.parametrize("k", [0, 40, 96, 120])
def test_disk_feasibility_is_invariant_under_power_of_two_rescaling(k):
    s = 2.0**k  # exact: A scales by s, b and eps by s^2, so the decision must not change
    d = _REVIEW2
    obs = [Obstacle((c[0] * s, c[1] * s), r * s) for c, r in d["obs"]]
    prm = FilterParams(lam=d["lam"], u_max=d["u_max"] * s, eps=d["eps"] * s * s)
    p, v, u = (np.array(d[x]) * s for x in ("p", "v", "u"))
    res = multi_filter(p, v, u, obs, prm, norm_bound=True)
    assert not bool(multi_feasible(p, v, obs, prm, norm_bound=True))
    assert not bool(res.feasible) and np.isnan(res.u).all()


@pytest.mark.parametrize("case", ["metres", "tiny"])
def test_a_line_whose_b_cancels_to_zero_does_not_make_an_empty_set_feasible(case: str) -> None:
    # A reviewer's states: obstacle 0's float b_k is exactly -0.0 (2 v_y^2 cancels r^2), its exact
    # b_k / ||A_k|| far beyond U (about 719 m/s^2 against U = 2), so {A_0 u >= b_0, ||u|| <= U} is
    # empty. The chord's tau^2 error had only the first-order 2|beta| dbeta, 0 at beta = 0: the
    # chord of line 0 counted as surely existing, and the set as surely feasible.
    if case == "metres":
        prm, vy, r, cx, un = FilterParams(), 10040000.0, 14198704.166225875, -1e-05, (1.0, 1.0)
    else:
        prm = FilterParams(lam=1.0, u_max=1e-40, eps=1e-80)
        vy, r, cx, un = 1.0049999999999997e-24, 1.4212846301849601e-24, -1e-34, (1e-40, 0.0)
    obs = [Obstacle((cx, 0.0), r), Obstacle((5.0, 5.0), 1.0)]
    p, v, u = np.array([[0.0, 0.0]]), np.array([[0.0, vy]]), np.array([un])
    b = Fraction(r) ** 2 - 2 * Fraction(vy) ** 2 - Fraction(cx) ** 2  # exact b_0; A_0 = (-2 cx, 0)
    assert b > 0 and (b / (2 * abs(Fraction(cx)))) ** 2 > Fraction(prm.u_max) ** 2  # exact: empty
    assert multi.in_range(p, v, obs, prm).all()
    for o in (obs, obs[:1]):
        assert not multi_filter(p, v, u, o, prm, norm_bound=True).feasible[0]
        assert not multi._multi_filter_impl(p, v, u, o, prm, norm_bound=True, fast=False).feasible[0]
        assert not multi._multi_filter_numpy(p, v, u, o, prm, norm_bound=True).feasible[0]
        assert not multi_feasible(p, v, o, prm, norm_bound=True)[0]
        assert not multi._multi_feasible_numpy(p, v, o, prm, norm_bound=True)[0]


def test_b_cancelling_to_zero_is_decided_exactly_on_a_generated_family() -> None:
    # The class of the reviewer's state: 2 v_y^2 + c_x^2 cancels r^2 to within two ulps of r, so the
    # float b_0 is 0 (or a few ulps of b's scale) while the exact b_0 / ||A_0|| lies far beyond U
    # or far inside it. One obstacle and, with a second far one whose constraint is slack, two
    # (the fast path). Feasibility against the exact test (18) for obstacle 0, written here.
    rng = np.random.default_rng(2024)
    prm = FilterParams()
    far = Obstacle((5.0, 5.0), 1.0)
    zero_b = 0
    for _ in range(600):
        cx = -float(10.0 ** rng.uniform(-4.5, -4.0))  # ||A_0||^2 = 4 cx^2 above eps
        vy = float(10.0 ** rng.uniform(3.0, 8.0))
        r0 = math.sqrt(2 * vy * vy + cx * cx)
        r = float(r0 + np.spacing(r0) * int(rng.integers(-2, 3)))
        obs0 = Obstacle((cx, 0.0), r)
        p, v = np.array([[0.0, 0.0]]), np.array([[0.0, vy]])
        b = Fraction(r) ** 2 - 2 * Fraction(vy) ** 2 - Fraction(cx) ** 2
        want = b <= 0 or b * b <= (Fraction(prm.u_max) * 2 * abs(Fraction(cx))) ** 2
        zero_b += float(multi_constraints(p, v, [obs0], prm)[1][0, 0]) == 0.0 and not want
        for o in ([obs0], [obs0, far]):
            assert bool(multi_feasible(p, v, o, prm, norm_bound=True)[0]) == want, (cx, vy, r)
            assert bool(multi_filter(p, v, [[1.0, 1.0]], o, prm, norm_bound=True).feasible[0]) == want, (cx, vy, r)
    # The family reaches the float b = 0 of an empty set (the state the first-order estimate missed).
    assert zero_b >= 5


# ---- states outside in_range: the exact selection at any magnitude ---------------------------------


def _scaled(s: float, obs: list[Obstacle], prm: FilterParams) -> tuple[list[Obstacle], FilterParams]:
    """The scene and parameters scaled by the power of two ``s``: (11)-(12) scale A by s, b by s^2, so u* by s."""
    return ([Obstacle((o.center[0] * s, o.center[1] * s), o.radius * s) for o in obs],
            FilterParams(lam=prm.lam, u_max=prm.u_max * s, eps=prm.eps * s * s))


def _scaled_mismatches(s: float, k: int, norm_bound: bool, n: int, seed: int) -> list[str]:
    """Where ``multi_filter`` / ``multi_feasible`` on the scaled batch (every state outside the domain)
    disagree with the unscaled batch (inside it): feasibility must be identical, and ``u / s`` within
    the two error bounds of the unscaled answer (the scaling is exact: powers of two, no underflow)."""
    obs, p, v, u = mcheck.random_scene(np.random.default_rng(seed), k, n, PRM)
    sobs, sprm = _scaled(s, obs, PRM)
    assert not multi.in_range(p * s, v * s, sobs, sprm).any()
    a = multi_filter(p * s, v * s, u * s, sobs, sprm, norm_bound=norm_bound)
    b = multi_filter(p, v, u, obs, PRM, norm_bound=norm_bound)
    fa = multi_feasible(p * s, v * s, sobs, sprm, norm_bound=norm_bound)
    bad = []
    for i in range(n):
        if not (a.feasible[i] == b.feasible[i] == fa[i]):
            bad.append(f"state {i}: feasible {a.feasible[i]}, {fa[i]} scaled against {b.feasible[i]}")
        elif b.feasible[i]:
            err = float(np.abs(a.u[i] / s - b.u[i]).sum())
            if not err <= b.error_bound[i] + a.error_bound[i] / s:
                bad.append(f"state {i}: |u/s - u| = {err:.3g} beyond the bounds")
            if not (a.active[i] == b.active[i]).all():
                bad.append(f"state {i}: active {a.active[i]} against {b.active[i]}")
    return bad


@pytest.mark.parametrize("s", [2.0**-250, 2.0**250])
@pytest.mark.parametrize(("k", "norm_bound"), [(1, False), (3, False), (8, False), (2, True), (5, True)])
def test_states_outside_the_domain_are_solved_exactly_at_any_scale(s: float, k: int, norm_bound: bool) -> None:
    # Was InvalidArgument for the whole batch. The scaled batch is answered by the exact selection,
    # the unscaled one by the kernels: the same problem, so the same answers within the bounds.
    assert _scaled_mismatches(s, k, norm_bound, 60, seed=k) == []


def test_an_exact_path_that_ignores_the_disk_outside_the_domain_is_caught(monkeypatch: pytest.MonkeyPatch) -> None:
    real = multi._exact_select

    def no_disk(*args: Any) -> Any:
        return real(*args[:-1], False)

    monkeypatch.setattr(multi, "_exact_select", no_disk)
    assert len(_scaled_mismatches(2.0**-250, 2, True, 60, seed=2)) > 5


def test_a_batch_mixing_both_sides_of_the_domain_keeps_the_inside_rows_bits() -> None:
    obs, p, v, u = mcheck.random_scene(np.random.default_rng(7), 3, 300, PRM)
    pf, vf = p.copy(), v.copy()
    pf[5] = [1e70, 0.0]  # far beyond the domain: at rest far away, u~ itself
    vf[9] = [1e-70, 0.0]  # a velocity component below it (a parked robot's)
    for nb in (False, True):
        res = multi_filter(pf, vf, u, obs, PRM, norm_bound=nb)
        keep = np.setdiff1d(np.arange(300), [5, 9])
        alone = multi_filter(pf[keep], vf[keep], u[keep], obs, PRM, norm_bound=nb)
        for f in ("u", "feasible", "active", "norm_active", "error_bound"):
            assert np.array_equal(getattr(res, f)[keep], getattr(alone, f), equal_nan=True), f
        one = multi_filter(pf[[9]], np.array([[0.0, 0.0]]), u[[9]], obs, PRM, norm_bound=nb)
        assert res.feasible[9] and np.abs(res.u[9] - one.u[0]).sum() <= 1e-12 * (1 + np.abs(one.u[0]).sum())
        assert multi_feasible(pf, vf, obs, PRM, norm_bound=nb)[[5, 9]].all()
    t = multi.saturate(u[5], PRM.u_max)
    assert np.array_equal(multi_filter(pf, vf, u, obs, PRM).u[5], t)


def test_an_exact_answer_beyond_the_float_range_is_the_largest_float_with_an_infinite_bound() -> None:
    # lam = 10 (k1 = 20, k0 = 100), d = (-1e307, 0), v = (1e308, 0) toward the obstacle: b is about
    # 100 |d|^2 and the projection's step b / ||A|| about 50 |d| = 5e308, beyond float64 (the float
    # kernels' intermediates overflow: the state is outside the domain).
    prm = FilterParams(lam=10.0)
    p, v, obs = [[-1e307, 0.0]], [[1e308, 0.0]], [Obstacle((0.0, 0.0), 1.0)]
    assert not multi.in_range(p, v, obs, prm)
    res = multi_filter(p, v, [[0.0, 0.0]], obs, prm)
    assert res.feasible[0] and res.u[0, 0] == -np.finfo(float).max and res.error_bound[0] == np.inf
    assert res.u[0, 1] == 0 and res.active[0, 0]
    exact = multi._rounded(Fraction(-3) * Fraction(10**200) ** 2)  # any value that large clamps the same
    assert exact == -np.finfo(float).max


def test_the_exact_safeguard_compares_the_correctly_rounded_norm() -> None:
    # ||A||^2 = 4 |p - c|^2 with |p - c| = 2^-600: 2^-1198 rounds to 0 in float64 but not exactly;
    # RN(2^-1198) = 0 < eps, unguarded: the line is no constraint and u~ is the answer.
    obs = [Obstacle((0.0, 0.0), 1.0)]
    g = multi._exact_guard((2.0**-600, 0.0), (0.0, 0.0), np.zeros((1, 2)), np.ones(1), PRM)
    assert not g[0]
    g = multi._exact_guard((1e-70, 0.0), (0.0, 0.0), np.zeros((1, 2)), np.ones(1), FilterParams(eps=4e-140))
    assert g[0] == (float(Fraction(4) * Fraction(1e-70) ** 2) >= 4e-140)
    res = multi_filter([[2.0**-600, 0.0]], [[0.0, 0.0]], [[1.0, 0.5]], obs, PRM)
    assert res.feasible[0] and (res.u[0] == [1.0, 0.5]).all() and not res.active[0, 0]


@pytest.mark.parametrize("k, flag, error", [(-1, False, InvalidArgument), (2.5, False, InvalidType),
                                            (True, False, InvalidType), (3, "x", InvalidType)])
def test_candidate_count_refuses_what_is_not_a_count(k: Any, flag: Any, error: type[Exception]) -> None:
    with pytest.raises(error):
        multi.candidate_count(k, norm_bound=flag)


@pytest.mark.parametrize("ea, eb, error", [
    (np.array([[1 + 1j, 0.0], [-1.0, 0.0]]), [0.0, -1.0], InvalidType),  # was solved with 1 + 0j
    ([[1.0, 0.0]], np.array([0.5 + 3j]), InvalidType),
    (np.ma.masked_array([[1.0, 0.0]], mask=[[True, False]]), [0.5], InvalidType),  # the mask was dropped
    ([[True, False]], [0.0], InvalidType),  # booleans were 1.0 and 0.0
    ([["a", "b"]], [1.0], InvalidType),  # a raw ValueError
    ([[1.0, 0.0], [1.0]], [0.0, 0.0], InvalidShape),  # a raw numpy ValueError
    ([[10**400, 0]], [0.5], InvalidArgument),  # a raw OverflowError
    ([[np.nan, 0.0]], [1.0], NonFiniteInput),
])
def test_halfplanes_reads_its_extra_rows_as_p_is_read(ea: Any, eb: Any, error: type[Exception]) -> None:
    # docs/numerics.md's table of input handling, for extra_a / extra_b as for p.
    obs = [Obstacle((0.0, 0.0), 1.0), Obstacle((2.5, 0.5), 0.8)]
    p, v, t = np.array([1.2, 1.1]), np.array([0.4, -0.9]), np.array([1.5, -1.0])
    with pytest.raises(error):
        multi.multi_filter_halfplanes(p, v, t, obs, PRM, extra_a=ea, extra_b=eb)


@pytest.mark.parametrize("make", [set, frozenset, lambda obs: dict.fromkeys(obs),
                                  lambda obs: dict.fromkeys(obs).keys()],
                         ids=["set", "frozenset", "dict", "keys"])
def test_obstacles_without_an_order_are_refused(make: Any) -> None:
    # active[..., k] refers to obstacles[k]: a set's (or a mapping's) iteration order fixes no k.
    obs = [Obstacle((0.0, 0.0), 1.0), Obstacle((2.5, 0.5), 0.8), Obstacle((-2.0, 1.0), 0.5)]
    p, v, u = np.array([1.2, 1.1]), np.array([0.4, -0.9]), np.array([1.5, -1.0])
    with pytest.raises(InvalidType, match="no order"):
        multi_filter(p, v, u, make(obs), PRM)
    with pytest.raises(InvalidType, match="no order"):
        multi_feasible(p, v, make(obs), PRM)
    multi_filter(p, v, u, tuple(obs), PRM)  # a tuple, a list and a generator keep their order
    multi_filter(p, v, u, (o for o in obs), PRM)
