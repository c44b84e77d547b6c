r"""States at the decision margins of multi_filter's certified fast paths (cbfverify._multi_fast, _multi_disk).

A mutation audit found loosened certificates that every other test passes, because no state
ever put a certificate's decision near its margin. Each test here builds such a state, with
exact arithmetic where the margin is a few roundings wide, and checks the public contract (the
answer within its ``error_bound`` of the exact minimiser, the exact feasibility, a float answer
kept only within :math:`2^{20}u\,S`) or, where a loosened test cannot change an answer, the
documented behaviour (a decision inside the safety factor is not taken in float: the row is
flagged). Where the public route cannot reach a margin (the search's dual steps, three nearly
concurrent lines), the certificate is tested directly, on a hand-built line array, against the
lemma it claims, decided in rational arithmetic. Each test names the mutant it catches.

Mutants of the same audit that cannot change an answer (where the first-order estimates hold),
so have no test here: in ``_first_vertex``, dropping its first test (line j* is surely violated
by construction) or loosening ``s_j == 1`` (the same sign as the required ``msign == 1``) or
``s_m == 1`` (j* is the farthest violated line and w_{j*} surely violates m, which forces w_m to
violate j*); in ``triple_empty``, loosening the projections' test (three pairwise crossing lines
whose three vertices each violate the third line have an empty intersection: a nonempty one has
a boundary edge ending in a feasible vertex); and a certificate-5 error term shrunk by a small
factor (the float error of tau^2 is ~6 % of it on the states below).
"""

from __future__ import annotations

import itertools
import math
from fractions import Fraction
from typing import Any

import numpy as np
import pytest

from cbfverify import _multi_disk, _multi_fast, multi
from cbfverify.checks import multi as mcheck
from cbfverify.multi import Obstacle, multi_feasible, multi_filter
from cbfverify.params import FilterParams
from tests.test_multi import ref_qp
from tests.test_multi_disk import _dist, ref_disk
from tests.test_multi_fast import _exact_dist, fast_flags

F = Fraction
Line = tuple[float, float, float]
ExactLine = tuple[Fraction, Fraction, Fraction]
_ARGS = (multi._CERT_FACTOR, multi._GAMMA_B, multi._U)
# The documented safety factor f of the "surely" tests (multi's and _multi_fast's module
# docstrings), written out: the constructions place residuals between e and f e by it, not by
# the constant under test.
_F = 4.0
# An obstacle whose line is surely satisfied near the origin (A = -2 (50, 50), b ~ -5000): it
# only makes K = 2, the fast paths' least K.
_FAR = Obstacle((50.0, 50.0), 1.0)
_Z = np.zeros((1, 2))


def _line_data(p: Any, obs: list[Obstacle], prm: FilterParams) -> tuple[Any, ...]:
    """The kernels' float line data of state ``p`` (v = 0): A_x, A_y, b, b's scale B, ||A||, guarded."""
    cen, rad = multi._dedupe(*multi._check_obstacles(obs))[:2]
    k = len(rad)
    ax, ay, bb, bs, na = (np.empty(k) for _ in range(5))
    gg = np.empty(k, np.bool_)
    _multi_disk._lines(float(p[0]), float(p[1]), 0.0, 0.0, cen, rad, prm.lam, prm.eps, ax, ay, bb, bs, na, gg)
    return ax, ay, bb, bs, na, gg


def _scale(t: Any, u: Any, obs: list[Obstacle], prm: FilterParams) -> float:
    """The data's scale S of multi's module docstring for one state at p = v = 0 (no disk)."""
    ax, ay, _bb, bs, _na, gg = _line_data((0.0, 0.0), obs, prm)
    return float(mcheck.data_scale(ax[None], ay[None], bs[None], gg[None], np.asarray(t, float).reshape(1, 2),
                                   np.asarray(u, float).reshape(1, 2), prm.u_max, False)[0])


# ---- certificate 1 at its margin: the safety factor (mutant: _CERT_FACTOR 4 -> 1) -----------------


@pytest.mark.parametrize("kappa", [1.5, 2.5, 3.5])
def test_a_residual_within_the_safety_factor_is_not_decided_in_float(kappa: float) -> None:
    """Catches ``multi._CERT_FACTOR = 4.0`` -> ``1.0``.

    u~ satisfies the line ``2y >= b`` (obstacle at (0, -1), p = v = 0) by ``kappa`` times the
    residual's bound e, ``1 < kappa < 4``: inside the safety factor, so certificate 1 must not
    hold and the row is flagged (then decided exactly, and the answer is u~ within its bound).
    The factor is a margin over first-order estimates that hold on this state, so the mutant's
    answer would be right too (u~, bound 0): what it changes is that it decides in float a
    residual the documented rule leaves to the exact path, which only the flag shows.
    """
    prm = FilterParams()
    obs = [Obstacle((0.0, -1.0), 1.5), _FAR]
    ax, ay, bb, bs, _na, _gg = _line_data((0.0, 0.0), obs, prm)

    def e_of(ty: float) -> float:  # _tline's bound of u~'s residual (u~_x = 0)
        return float(multi._GAMMA_B * bs[0] + 8 * multi._U * (abs(ax[0] * 0.0) + abs(ay[0] * ty)))

    ty = (bb[0] + kappa * e_of(bb[0] / 2)) / 2
    t = np.array([[0.0, ty]])
    # The construction's precondition: _tline's residual of u~ and its bound, -4e < r < -e.
    r, e = bb[0] - (ax[0] * 0.0 + ay[0] * ty), e_of(ty)
    assert -_F * e < r < -e
    assert fast_flags(_Z, _Z, t, obs, prm)[0][0]
    res = multi_filter(_Z, _Z, t, obs, prm)
    q = ref_qp(_Z[0], _Z[0], t[0], obs, prm)
    assert q is not None and _exact_dist(res.u[0, 0], res.u[0, 1], q) <= res.error_bound[0]


# ---- multi_rows' rule for a float answer at K = 2 (mutant: _kept's bng <= 1 -> bng <= 2) ---------


def test_a_certified_vertex_beyond_the_rule_is_solved_exactly() -> None:
    """Catches ``_multi_fast._kept``'s final ``bng <= 1`` -> ``bng <= 2``.

    Two guarded lines meeting at an angle of ~1e-6 (x >= 1 and x + 1e-6 y >= 1 + 2.5e-13):
    their vertex is the minimiser and certificate 3 holds, but its radius ~8e-9 exceeds
    2^20 u S (~7e-10), so the row must be solved exactly (``MultiFilterResult.error_bound``: a
    float answer is kept only within 2^20 u S). Only with at most one guarded line does
    ``multi_rows`` keep every answer; with two, the mutant keeps this vertex with its large bound.
    """
    prm = FilterParams()
    eps = 1e-6
    # Lines A u >= b at p = v = 0, lam = 1: centre -A/2, radius sqrt(b + |A|^2/4).
    lines = [(2.0, 0.0, 2.0), (2.0, 2 * eps, 2 * (1 + eps * eps / 4))]
    obs = [Obstacle((-ax / 2, -ay / 2), math.sqrt(b + (ax * ax + ay * ay) / 4)) for ax, ay, b in lines]
    res = multi_filter(_Z, _Z, _Z, obs, prm)
    q = ref_qp(_Z[0], _Z[0], _Z[0], obs, prm)
    assert q is not None and res.feasible[0]
    assert _exact_dist(res.u[0, 0], res.u[0, 1], q) <= res.error_bound[0]
    assert res.error_bound[0] <= multi._EXACT_REL * multi._U * _scale(_Z, res.u, obs, prm)


# ---- the disk: the inside test and certificate 5 at their margins -----------------------------------


def test_a_half_plane_answer_a_rounding_inside_the_circle_is_not_kept() -> None:
    """Catches ``_multi_disk.disk_rows``' inside test without its margin (``dres < -f * derr`` -> ``dres < 0``).

    The line ``2y >= b`` (lam = 1.7, obstacle at (0, -1), p = v = 0) lies at exact distance
    beta* ~ 2 = U from the origin, and the float projection w = (tau, y) of u~ = (tau, 0) has
    y < beta*: tau is chosen (exactly) so that |w|^2 < U^2 in float while the exact w* lies
    outside the circle. Its radius is ~1e-15, but the exact disk minimiser is the chord's end,
    ~2e-10 away (the line is nearly tangent at w*): keeping w as "inside" is wrong by far more
    than its bound.
    """
    prm = FilterParams(lam=1.7)
    r, tau = 1.544047617459601, 4.095290439309897e-07
    obs = [Obstacle((0.0, -1.0), r), _FAR]
    t = np.array([[tau, 0.0]])
    half = multi_filter(_Z, _Z, t, obs, prm)  # the half-plane answer w (certificate 2)
    x, y = half.u[0]
    beta = F(prm.lam) ** 2 * (F(r) ** 2 - 1) / 2  # the exact line is y >= beta
    um = prm.u_max
    assert x == tau and y < beta
    assert x * x + y * y - um * um < 0 < F(tau) ** 2 + beta**2 - F(um) ** 2
    res = multi_filter(_Z, _Z, t, obs, prm, norm_bound=True)
    q = ref_disk(_Z[0], _Z[0], t[0], obs, prm)
    assert q is not None and res.feasible[0]
    assert _dist(res.u[0, 0], res.u[0, 1], q) <= res.error_bound[0]


# States p (v = 0, u~ = 0, lam = 1) whose line of the obstacle at 0 with radius sqrt(5) is at exact
# distance beta* <= 2 = U from 0 (it meets the disk: the problem is feasible) but b^2/||A||^2 > U^2
# in float, by less than certificate 5's error term (found by a scan of p near the unit circle).
_TANGENT_STATES = [(0.9988567072631288, -0.0478045850882585), (0.9795278556110789, -0.2013086686706802),
                   (0.09307635319551606, -0.9956589739844782)]


@pytest.mark.parametrize("p", _TANGENT_STATES)
def test_a_line_a_rounding_outside_the_disk_does_not_empty_it(p: tuple[float, float]) -> None:
    """Catches ``_multi_disk._line_empties_disk`` without its error term (``tau2 < -dtau2`` -> ``tau2 < 0``).

    The line of the first obstacle touches the disk in exact arithmetic (tau^2 = U^2 - beta*^2
    >= 0, checked in rational arithmetic) but misses it in float (tau^2 < 0, within the error
    term). No other certificate holds (the projection is neither surely inside nor surely
    outside the circle), so certificate 5 decides: it must not call the set empty. Shrinking the
    term by a small factor cannot be caught this way: the term is ~10x the float error here.
    """
    prm = FilterParams()
    obs = [Obstacle((0.0, 0.0), math.sqrt(5.0)), _FAR]
    ax, ay, bb, _bs, _na, _gg = _line_data(p, obs, prm)
    um = prm.u_max
    tau2 = um * um - bb[0] * bb[0] / (ax[0] * ax[0] + ay[0] * ay[0])
    dx, dy = F(p[0]), F(p[1])
    bstar = F(prm.lam) ** 2 * (F(math.sqrt(5.0)) ** 2 - dx * dx - dy * dy)
    assert tau2 < 0 <= F(um) ** 2 - bstar**2 / (4 * (dx * dx + dy * dy))
    pp = np.array([p])
    res = multi_filter(pp, _Z, _Z, obs, prm, norm_bound=True)
    q = ref_disk(pp[0], _Z[0], _Z[0], obs, prm)
    assert q is not None and res.feasible[0]
    assert _dist(res.u[0, 0], res.u[0, 1], q) <= res.error_bound[0]
    assert multi_feasible(pp, _Z, obs, prm, norm_bound=True)[0]


# States (lam, centre, p) with v = 0, u~ = 0 and the radius sqrt(1 + 2U/lam^2) (the line at distance
# ~U = 2 from 0) whose line misses the disk in exact arithmetic (the problem is infeasible) while
# the float least-norm point of the half-plane set lies inside the circle, within the inside
# test's margin (found by a scan of p near the unit circle about the centre).
_MISSING_STATES = [(1.3, (0.3, -0.1), (-0.6999997173537891, -0.1007518592567453)),
                   (1.3, (-1.7, 0.45), (-1.6715101080273522, 1.449594080642431)),
                   (0.7, (0.3, -0.1), (-0.6222976923534715, 0.28648022805760864))]


@pytest.mark.parametrize(("lam", "centre", "p"), _MISSING_STATES)
def test_a_least_norm_point_a_rounding_inside_the_circle_is_not_feasible(
        lam: float, centre: tuple[float, float], p: tuple[float, float]) -> None:
    """Catches the inside tests of ``_multi_disk`` without their margin (``dres < -f * derr`` -> ``dres < 0``).

    Both of them: ``feasible_rows``' (``multi_feasible``) and ``disk_rows``' (``multi_filter``
    with u~ = 0, whose half-plane answer is the same least-norm point). The exact line lies
    beyond the circle (b*^2 / ||A*||^2 > U^2, rational arithmetic), so the set is empty, but the
    float least-norm point w has |w|^2 < U^2: only the margin keeps it from being taken as a
    feasible point inside the disk.
    """
    prm = FilterParams(lam=lam)
    um = prm.u_max
    radius = math.sqrt(1 + 2 * um / lam**2)
    obs = [Obstacle(centre, radius), _FAR]
    pp = np.array([p])
    w = multi_filter(pp, _Z, _Z, obs, prm).u[0]  # the half-plane set's least-norm point
    dx, dy = F(p[0]) - F(centre[0]), F(p[1]) - F(centre[1])
    bstar = F(lam) ** 2 * (F(radius) ** 2 - dx * dx - dy * dy)
    assert w[0] * w[0] + w[1] * w[1] - um * um < 0
    assert bstar > 0 and bstar**2 / (4 * (dx * dx + dy * dy)) > F(um) ** 2
    assert ref_disk(pp[0], _Z[0], _Z[0], obs, prm) is None
    assert not multi_feasible(pp, _Z, obs, prm, norm_bound=True)[0]
    res = multi_filter(pp, _Z, _Z, obs, prm, norm_bound=True)
    assert not res.feasible[0] and np.isnan(res.u[0]).all()


# ---- certificates 3 and 4 on hand-built lines (the search's dual steps) ---------------------------


def _hand_built(lines: list[Line], t: tuple[float, float]) -> Any:
    """The per-line array L of ``_multi_fast`` for one state (column 0): lines ``a.u >= b``, guarded, B = |b|.

    The lines are exact (these floats); B = |b| is the scale of b's error the kernels assume,
    so every residual carries the bound ``gamma_12 |b| + ...`` of a computed line.
    """
    mf = _multi_fast
    d = np.zeros(len(lines) * mf._NF * mf.BLOCK)

    def at(j: int, fld: int) -> int:
        return (j * mf._NF + fld) * mf.BLOCK

    for j, (ax, ay, b) in enumerate(lines):
        for fld, val in ((mf._AX, ax), (mf._AY, ay), (mf._B, b), (mf._BS, abs(b)),
                         (mf._NA, math.sqrt(ax * ax + ay * ay)), (mf._G, 1.0)):
            d[at(j, fld)] = val
    for j in range(len(lines)):
        d[at(j, mf._TS)] = mf._sign(d, j, 0, t[0], t[1], 0.0, *_ARGS)[0]
    return d


def _exact(lines: list[Line]) -> list[ExactLine]:
    return [(F(ax), F(ay), F(b)) for ax, ay, b in lines]


def _relaxation_min(lines: list[ExactLine], t: tuple[float, float]) -> tuple[Fraction, Fraction] | None:
    """The exact minimiser of ``|u - t|`` over the lines (the active-set candidates), None where empty."""
    tx, ty = F(t[0]), F(t[1])
    cands = [(tx, ty)]
    for ax, ay, b in lines:
        m = (b - ax * tx - ay * ty) / (ax * ax + ay * ay)
        cands.append((tx + m * ax, ty + m * ay))
    for (a1, b1, c1), (a2, b2, c2) in itertools.combinations(lines, 2):
        det = a1 * b2 - b1 * a2
        if det != 0:
            cands.append(((c1 * b2 - c2 * b1) / det, (a1 * c2 - a2 * c1) / det))
    feas = [c for c in cands if all(ax * c[0] + ay * c[1] >= b for ax, ay, b in lines)]
    return min(feas, key=lambda c: (c[0] - tx) ** 2 + (c[1] - ty) ** 2) if feas else None


def _assert_pair_lemma(lines: list[Line], t: tuple[float, float]) -> None:
    """If ``pair_certified(0, 1)`` holds, the vertex minimises the relaxation to lines 0 and 1 (within its radius)."""
    d = _hand_built(lines, t)
    vx, vy, vrho, ok = _multi_fast._vertex(d, 0, 1, 0, multi._GAMMA_B, multi._U)
    assert ok
    if _multi_fast.pair_certified(d, np.zeros((4, 2)), 0, 1, 0, t[0], t[1], *_ARGS, True):
        q = _relaxation_min(_exact(lines), t)
        assert q is not None and _exact_dist(vx, vy, q) <= vrho


@pytest.mark.parametrize("kappa", [1.5, 2.5, 3.5])
def test_the_pair_certificate_needs_the_projection_surely_violating(kappa: float) -> None:
    """Catches ``_multi_fast.pair_certified``'s ``if s != 1`` -> ``if s == -1`` (an unsure sign taken as violated).

    u~ = 0 violates x >= 1 (line 0) and x + y >= beta (line 1); the projection w_1 = (beta/2,
    beta/2) satisfies line 0 by ``kappa`` times its bound e, ``1 < kappa < 4`` (exactly: beta
    is chosen so). Then w_1 minimises the relaxation, and the vertex (1, beta - 1), ~1.4 kappa e
    away, does not: its radius is ~1.1e-14 < that. The real certificate finds the sign unsure and
    refuses; the mutant certifies the vertex. Hand-built: on the public route this pair arises
    only at a dual step of the search (at the first vertex, line j* is the farthest violated
    line, which makes this projection surely violate it), and a state whose dual step meets
    this margin is a squeeze of four lines within ~1e-7.
    """
    e0 = 0.0
    beta = 2.0
    for _ in range(3):  # the bound e of line 0 at w_1 depends (weakly) on beta: iterate
        d = _hand_built([(1.0, 0.0, 1.0), (1.0, 1.0, beta)], (0.0, 0.0))
        wx, wy, wr = _multi_fast._proj(d, 1, 0, 0.0, 0.0, multi._GAMMA_B, multi._U)
        e0 = _multi_fast._res(d, 0, 0, wx, wy, wr, multi._GAMMA_B, multi._U)[1]
        beta = 2 * (1 + kappa * e0)
    lines = [(1.0, 0.0, 1.0), (1.0, 1.0, beta)]
    d = _hand_built(lines, (0.0, 0.0))
    wx, wy, wr = _multi_fast._proj(d, 1, 0, 0.0, 0.0, multi._GAMMA_B, multi._U)
    s, r = _multi_fast._sign(d, 0, 0, wx, wy, wr, *_ARGS)
    e = _multi_fast._res(d, 0, 0, wx, wy, wr, multi._GAMMA_B, multi._U)[1]
    assert s == 0 and -_F * e < r < -e  # the construction: inside the factor
    assert 1 - F(beta) / 2 < 0  # w_1 exactly satisfies line 0
    _assert_pair_lemma(lines, (0.0, 0.0))


@pytest.mark.parametrize("t", [(0.0, 0.0), (0.25, -0.5)])
def test_the_pair_certificate_needs_a_violated_line(t: tuple[float, float]) -> None:
    """Catches ``_multi_fast.pair_certified`` without its first test (u~ surely violating line i or j).

    u~ surely satisfies both lines x >= -1 and y >= -1: the relaxation's minimiser is u~, not
    their vertex (-1, -1), and with both projection tests skipped (u~ satisfies both lines)
    only the first test refuses. Hand-built: the search meets such a pair only at a dual step
    (the pair of the second line and the added one; every pair with j* passes the test).
    """
    _assert_pair_lemma([(1.0, 0.0, -1.0), (0.0, 1.0, -1.0)], t)


def test_the_emptiness_certificate_needs_sure_signs_at_the_vertices() -> None:
    """Catches ``_multi_fast.triple_empty``'s ``if s3 != 1`` -> ``if s3 == -1`` (an unsure vertex taken as violating).

    x >= 1, y >= 1, x + 3y <= 4 + delta: a triangle of side ~delta (delta a few ulps of 4, its
    residuals within 4e), nonempty in exact arithmetic. Each vertex satisfies the third line by
    ~delta, inside the factor; every projection surely violates one of the other lines, so only
    the vertices' signs refuse the emptiness the mutant claims. Hand-built: the search asks for
    certificate 4 only where the first vertex surely violates the third line, and its other
    two vertices then lie on the same side of that margin only for three lines concurrent
    within ~1e-15.
    """
    t = (0.0, 0.0)
    for ulps in (1, 2, 4):
        lines = [(1.0, 0.0, 1.0), (0.0, 1.0, 1.0), (-1.0, -3.0, -(4.0 + ulps * 2.0**-50))]
        d = _hand_built(lines, t)
        # The construction: every vertex's sign against the third line unsure, the set nonempty.
        for (i, j), o in (((1, 2), 0), ((0, 2), 1), ((0, 1), 2)):
            vx, vy, vrho, ok = _multi_fast._vertex(d, i, j, 0, multi._GAMMA_B, multi._U)
            assert ok and _multi_fast._sign(d, o, 0, vx, vy, vrho, *_ARGS)[0] == 0
        assert _relaxation_min(_exact(lines), t) is not None
        assert not _multi_fast.triple_empty(d, np.zeros((4, 3)), 0, 1, 2, 0, t[0], t[1], *_ARGS)
