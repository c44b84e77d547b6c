"""The first stage of the fast path (cbfverify._multi_quick): the one-expression residual and its band.

quick_rows settles rows by certificates 1-3 of cbfverify._multi_fast with a cheaper test of the
same signs (its module docstring). Checked here: on random scenes it settles only rows that
fast_rows settles, with the same bits; the residual's rounding error is within the module's
bound gamma_8 M + U (and not within u M, so the check can fail), and the kernel's band holds that
bound and the candidate's radius term; at near-ties (t on a line, or t's projection on a nearly
parallel line, exactly but for the rounding of a radius) every row it settles is within its bound
of the exact minimiser and is fast_rows' row bit for bit, and without its band (cert = 0) some
are wrong; certificate 3's exclusion rejects a wrong vertex that the test without it accepts;
rows outside the domain and at depth 0 are flagged; and where two lines tie for the farthest up
to rounding (a review's state) the first stage settles, within its bound, a row fast_rows leaves
to multi_rows, so the two agree bit for bit only where they take the same lines. A slow test
compiles mutated copies (a sign test or the band weakened, the vertex's other lines unchecked)
and shows these checks report each. The whole path's contract (the numpy path, the general
kernel on flagged rows) is tests/test_multi_fast.py's, which runs through this stage.
"""

from __future__ import annotations

from fractions import Fraction
from typing import Any

import numpy as np
import pytest

from cbfverify import _multi_quick as mq
from cbfverify import multi
from cbfverify.checks import multi as mcheck
from cbfverify.filters import saturate
from cbfverify.multi import Obstacle
from cbfverify.params import FilterParams
from cbfverify.rounding import gamma
from tests.test_multi_fast import _bits, _exact_dist, fast_flags
from tests.tolerances import U


def quick(p: Any, v: Any, t: Any, obs: list[Obstacle], prm: FilterParams, *, check_w: bool = True,
          depth: int = mq.DEPTH_FULL, cert: float = multi._CERT_FACTOR, kernel: Any = None) -> tuple[Any, ...]:
    """quick_rows alone on the deduplicated obstacles, ``t`` as given (already saturated): (flag, u, bound, active).

    ``kernel``: a mutated copy of quick_rows in its place (the slow test of the mutants, below).
    """
    cen, rad = multi._check_obstacles(obs)
    cen, rad, _ = multi._dedupe(cen, rad)
    p, v, t = (np.ascontiguousarray(np.asarray(x, dtype=np.float64).reshape(-1, 2)) for x in (p, v, t))
    n, k = len(p), len(rad)
    uo, bnd, act, flag = np.empty((n, 2)), np.empty(n), np.empty((n, k), bool), np.empty(n, bool)
    cnt = (kernel or mq.quick_rows)(p, v, t, cen, rad, prm.lam, prm.u_max, prm.eps, multi._LO, multi._HI, cert,
                        multi._EXACT_REL, multi._GAMMA_B, multi._U, check_w, depth, uo, bnd, act, flag)
    assert cnt == int(flag.sum())
    return flag, uo, bnd, act


def exact_residual(p: Any, v: Any, c: Any, r: float, lam: float, x: Any) -> Fraction:
    """rho_j(x) = b_j - A_j x of (11)-(12), exactly, for the float inputs."""
    dx, dy = Fraction(p[0]) - Fraction(c[0]), Fraction(p[1]) - Fraction(c[1])
    vx, vy, la, rr = Fraction(v[0]), Fraction(v[1]), Fraction(lam), Fraction(r)
    b = -(2 * (vx * vx + vy * vy) + 4 * la * (dx * vx + dy * vy) + la * la * (dx * dx + dy * dy - rr * rr))
    return b - 2 * (dx * Fraction(x[0]) + dy * Fraction(x[1]))


@pytest.mark.parametrize(("k", "prm"), [(2, FilterParams()), (3, FilterParams(lam=3.0, u_max=0.5)),
                                        (5, FilterParams(lam=0.2, u_max=5.0)), (8, FilterParams()),
                                        (8, FilterParams(lam=2.0, u_max=1.5, eps=1e-3))])
def test_quick_rows_settles_what_fast_rows_settles_with_the_same_bits(k: int, prm: FilterParams) -> None:
    obs, p, v, u = mcheck.random_scene(np.random.default_rng([4, k, 19]), k, 4000, prm)
    t = saturate(u, prm.u_max)
    q = quick(p, v, t, obs, prm)
    full = fast_flags(p, v, u, obs, prm, quick=False)
    kept = ~q[0]
    assert kept.mean() > 0.5  # the stage does most of the work
    assert not (kept & full[0]).any()
    for a, b in zip(q[1:], full[1:], strict=True):
        assert _bits(a[kept], b[kept])
    # The stages together: fast_rows' rows, bit for bit (the rows quick_rows leaves go to it), and
    # rows empty_rows proves empty among those fast_rows leaves (u NaN; infeasible: its test below).
    both = fast_flags(p, v, u, obs, prm)
    for a, b in zip(both, full, strict=True):
        assert _bits(a[~full[0]], b[~full[0]])
    extra = ~both[0] & full[0]
    assert not (both[0] & ~full[0]).any() and np.isnan(both[2][extra]).all()


def _extreme_states(rng: np.random.Generator, n: int) -> list[tuple[Any, ...]]:
    """Inputs over 16 decades, half of them with the obstacle's radius |p - c| (a line through x near 0)."""
    out = []
    for i in range(n):
        s = 10.0 ** rng.uniform(-8.0, 8.0, 5)
        p, v, c, x = (rng.uniform(-1.0, 1.0, 2) * s[j] for j in range(4))
        r = float(np.hypot(*(p - c))) if i % 2 else float(s[4])
        out.append((p, v, c, r, float(10.0 ** rng.uniform(-3.0, 3.0)), x))
    return out


def _band_failures(band: Any = mq._band) -> tuple[int, Fraction]:
    """(states where the error exceeds gamma_8 M + U or ``band`` misses that bound, largest error / M).

    The residual R against its exact value on :func:`_extreme_states`; ``band`` (the kernel's G,
    or a mutated copy) at radius 0 must hold the bound, and at a radius rho_x also 2 (e_x + e_y) rho_x.
    """
    worst = Fraction(0)
    fails = 0
    for p, v, c, r, lam, x in _extreme_states(np.random.default_rng(31), 1500):
        dx, dy = p[0] - c[0], p[1] - c[1]
        p2 = 2 * (v[0] * v[0] + v[1] * v[1])
        res = mq._resid(p2, 4 * lam * v[0] + 2 * x[0], 4 * lam * v[1] + 2 * x[1], dx, dy,
                        lam * lam * ((dx * dx + dy * dy) - r * r))
        m = mq._bound_scale(p2, abs(v[0]), abs(v[1]), abs(x[0]), abs(x[1]), abs(p[0]) + abs(c[0]),
                            abs(p[1]) + abs(c[1]), 4 * lam, lam * lam, r * r)
        und = mq.underflow_term(lam, abs(c[0]), abs(c[1]), 2 * max(abs(p[0]), abs(p[1])))
        err = abs(Fraction(res) - exact_residual(p, v, c, r, lam, x))
        bound = Fraction(gamma(8)) * Fraction(m) + Fraction(und)
        # The band G at a point of radius 0 (f = 1) holds the bound, |R - rho_j| <= G; at a float
        # candidate of radius rho_x it also holds ||A_j|| rho_x <= 2 (e_x + e_y) rho_x.
        ex, ey = abs(p[0]) + abs(c[0]), abs(p[1]) + abs(c[1])
        rx = float(np.hypot(*x)) * 1e-9
        fails += not (err <= bound and Fraction(band(m, 0.0, ex, ey, und, 1.0, multi._GAMMA_B)) >= bound
                      and Fraction(band(m, rx, ex, ey, und, 1.0, multi._GAMMA_B))
                      >= bound + 2 * Fraction(ex + ey) * Fraction(rx))
        worst = max(worst, err / Fraction(m))
    return fails, worst


def test_residual_is_within_its_rigorous_bound_and_not_within_u_m() -> None:
    # |R - rho_j(x)| <= gamma_8 M_j(x) + U (module docstring), in exact arithmetic on float inputs;
    # the bound with gamma_1 in place of gamma_8 fails on the same states (the check has teeth: the
    # largest error seen is ~5u M); and the kernel's band G is at least the bound.
    fails, worst = _band_failures()
    assert fails == 0
    assert worst > Fraction(U)


def _near_ties(rng: np.random.Generator, n: int, prm: FilterParams) -> tuple[list[Obstacle], Any, Any, Any]:
    """States whose t lies on line 0 up to the rounding of the radius: obstacle 0 per state, obstacle 1 far."""
    F = Fraction
    la = F(prm.lam)
    obs: list[Obstacle] = []
    rows: list[tuple[Any, Any, Any]] = []
    while len(rows) < n:
        p, v = rng.uniform(-2.0, 2.0, 2), rng.uniform(-1.0, 1.0, 2)
        t = rng.uniform(-0.7, 0.7, 2) * prm.u_max
        c = p + rng.uniform(-2.0, 2.0, 2)
        dx, dy = F(p[0]) - F(c[0]), F(p[1]) - F(c[1])
        vx, vy = F(v[0]), F(v[1])
        # rho_0(t) = 0 exactly for lam^2 r^2 = 2|v|^2 + d.(4 lam v + 2t) + lam^2 |d|^2; r rounded to float.
        r2 = (2 * (vx * vx + vy * vy) + dx * (4 * la * vx + 2 * F(t[0])) + dy * (4 * la * vy + 2 * F(t[1]))
              + la * la * (dx * dx + dy * dy)) / (la * la)
        if r2 > F(1, 100):
            obs.append(Obstacle((float(c[0]), float(c[1])), float(np.sqrt(float(r2)))))
            rows.append((p, v, t))
    p, v, t = (np.array([w[i] for w in rows]) for i in range(3))
    return obs, p, v, t


def _near_ties_at_w(rng: np.random.Generator, n: int, prm: FilterParams) -> tuple[list[list[Obstacle]], Any, Any, Any]:
    """States whose t violates line 0 and whose exact projection w_0 is on a nearly parallel line 1 (r_1 rounded)."""
    F = Fraction
    la = F(prm.lam)
    scenes: list[list[Obstacle]] = []
    rows: list[tuple[Any, Any, Any]] = []
    while len(rows) < n:
        p, v = rng.uniform(-2.0, 2.0, 2), rng.uniform(-1.0, 1.0, 2)
        t = rng.uniform(-0.7, 0.7, 2) * prm.u_max
        c0 = p + rng.uniform(-1.5, 1.5, 2)
        r0 = float(np.hypot(*(p - c0))) * rng.uniform(1.0, 1.5)
        rho = exact_residual(p, v, c0, r0, prm.lam, t)
        if rho <= 0:
            continue
        ax, ay = 2 * (F(p[0]) - F(c0[0])), 2 * (F(p[1]) - F(c0[1]))
        mu = rho / (ax * ax + ay * ay)
        wx, wy = F(t[0]) + mu * ax, F(t[1]) + mu * ay  # w_0 exactly
        # Line 1 nearly parallel to line 0 (A_j = 2(p - c_j)): where w_0 violates it, the minimiser
        # (their vertex) is far from w_0, beyond w_0's radius.
        th = float(10.0 ** rng.uniform(-7.0, -3.0))
        rot = np.array([[np.cos(th), -np.sin(th)], [np.sin(th), np.cos(th)]])
        c1 = p - rng.uniform(0.5, 2.0) * (rot @ (p - c0))
        dx, dy = F(p[0]) - F(c1[0]), F(p[1]) - F(c1[1])
        vx, vy = F(v[0]), F(v[1])
        r2 = (2 * (vx * vx + vy * vy) + dx * (4 * la * vx + 2 * wx) + dy * (4 * la * vy + 2 * wy)
              + la * la * (dx * dx + dy * dy)) / (la * la)
        if r2 > F(1, 100):
            scenes.append([Obstacle((float(c0[0]), float(c0[1])), r0),
                           Obstacle((float(c1[0]), float(c1[1])), float(np.sqrt(float(r2))))])
            rows.append((p, v, t))
    p, v, t = (np.array([w[i] for w in rows]) for i in range(3))
    return scenes, p, v, t


def _wrong_rows(scenes: list[list[Obstacle]], p: Any, v: Any, t: Any, prm: FilterParams,
                cert: float, kernel: Any = None) -> tuple[int, int]:
    """(rows quick_rows settles, rows whose answer is farther than its bound from the exact minimiser).

    At the real band (``cert`` = multi's factor) every settled row is also fast_rows', bit for bit.
    """
    from tests.test_multi import ref_qp

    settled = wrong = 0
    for i, obs in enumerate(scenes):
        got = quick(p[i], v[i], t[i], obs, prm, cert=cert, kernel=kernel)
        flag, uo, bnd, _act = got
        if flag[0]:
            continue
        settled += 1
        if cert == multi._CERT_FACTOR:
            full = fast_flags(p[i:i + 1], v[i:i + 1], t[i:i + 1], obs, prm, quick=False)
            assert not full[0][0] and all(_bits(a, b) for a, b in zip(got[1:], full[1:], strict=True))
        q = ref_qp(p[i], v[i], t[i], obs, prm)
        wrong += q is None or _exact_dist(uo[0, 0], uo[0, 1], q) > bnd[0]
    return settled, wrong


def _tie_scenes(where: str, prm: FilterParams) -> tuple[list[list[Obstacle]], Any, Any, Any]:
    """The seeded near-tie states at t (a far second obstacle) or at w_0 (a nearly parallel second line)."""
    if where == "t":
        obs0, p, v, t = _near_ties(np.random.default_rng(77), 300, prm)
        far = Obstacle((40.0, 40.0), 0.5)
        return [[o, far] for o in obs0], p, v, t
    return *_near_ties_at_w(np.random.default_rng(78), 300, prm),


@pytest.mark.parametrize("where", ["t", "w"])
def test_near_ties_are_flagged_not_certified_wrongly_and_the_band_is_what_keeps_them_so(where: str) -> None:
    # t on obstacle 0's line, or t violating line 0 and its exact projection w_0 on line 1 (exactly
    # but for the rounding of a radius): the exact residual there is ~u of the terms, of either
    # sign. Every row quick_rows settles is within its bound of the exact minimiser; with the band
    # removed (cert = 0) some row is settled wrongly.
    prm = FilterParams()
    scenes, p, v, t = _tie_scenes(where, prm)
    settled, wrong = _wrong_rows(scenes, p, v, t, prm, multi._CERT_FACTOR)
    assert wrong == 0
    settled0, wrong0 = _wrong_rows(scenes, p, v, t, prm, 0.0)
    assert wrong0 > 0 and settled0 > settled


def _lines_state(lines: list[tuple[float, float, float]]) -> tuple[list[Obstacle], Any, Any, Any]:
    """Obstacles whose ECBF lines at p = v = 0 are ``a.x >= b`` (a = -2c, b = lam^2 (r^2 - |c|^2), lam = 1)."""
    obs = []
    for ax, ay, b in lines:
        c = (-ax / 2, -ay / 2)
        obs.append(Obstacle(c, float(np.sqrt(b + c[0] ** 2 + c[1] ** 2))))
    z = np.zeros((1, 2))
    return obs, z, z.copy(), z.copy()


def test_vertex_step_exclusion_rejects_a_wrong_vertex() -> None:
    # Certificate 3's exclusion for m (w_m must violate j* unless t satisfies m). With j* the
    # farthest line it holds by geometry up to rounding (module docstring), so no random row
    # reaches it; the kernel's vertex step is given a state whose j* is the nearer line: t = 0,
    # j*: x >= 1 (distance 1), m: x + 0.1 y >= 2 (distance ~1.99), whose projection satisfies j*.
    # The true minimiser is w_m; the vertex (1, 10) is wrong. With the exclusion it is rejected.
    from tests.test_multi import ref_qp

    prm = FilterParams()
    obs, p, v, t = _lines_state([(1.0, 0.0, 1.0), (1.0, 0.1, 2.0)])
    cen, rad = multi._dedupe(*multi._check_obstacles(obs))[:2]
    B = mq.BLOCK
    S, L = np.zeros(mq._NS * B), np.zeros(2 * mq._NF * B)
    S[[mq._PX * B, mq._PY * B, mq._VX * B, mq._VY * B, mq._TX * B, mq._TY * B]] = 0.0
    par_ok, cxm, cym, rm2, ph, bmax = multi._multi_fast.scene_domain(cen, rad, prm.lam, prm.u_max, multi._LO,
                                                                     multi._HI)
    und = mq.underflow_term(prm.lam, cxm, cym, multi._HI)
    mq._block(1, S, L, cen, rad, np.full(2, prm.eps), par_ok, prm.lam, multi._LO, multi._HI, multi._CERT_FACTOR,
              multi._GAMMA_B, multi._U, cxm, cym, rm2, ph, bmax, und)
    assert S[mq._JST * B] == 1.0  # the block's own j* is the farthest line, m's
    S[mq._JST * B], S[mq._M * B] = 0.0, 1.0  # the broken selection

    def vertex_step(check_w: bool) -> tuple[bool, float, float, float]:
        # The kernel's vertex step on the block's one row: gathered into a batch, then certified.
        V = mq.VBATCH
        C, rows = np.zeros(mq._NC * V), np.zeros(V, np.int64)
        nv = mq._vertex_gather(1, 0, S, L, C, rows, 0, np.zeros(B, np.int64), 2, cen, rad, prm.lam, check_w)
        assert nv == 1
        mq._vertex_batch(nv, C, 2, cen, rad, prm.eps, prm.lam, multi._CERT_FACTOR, multi._GAMMA_B, multi._U, rm2,
                         multi._EXACT_REL, und)
        return C[mq._COK * V] == 1.0, C[mq._CUX * V], C[mq._CUY * V], C[mq._CUR * V]

    good = vertex_step(True)
    broken = vertex_step(False)
    assert not good[0]
    assert broken[0]
    q = ref_qp(p[0], v[0], t[0], obs, prm)
    assert q is not None and _exact_dist(broken[1], broken[2], q) > 1e6 * broken[3]
    # The real path certifies the exact minimiser's candidate.
    f, uo, bnd, _ = quick(p, v, t, obs, prm)
    assert not f[0] and _exact_dist(uo[0, 0], uo[0, 1], q) <= bnd[0]


def _dual_step(obs: list[Obstacle], prm: FilterParams, lines: tuple[int, int, int], check_w: bool = True,
               kernel: Any = None) -> tuple[bool, list[tuple[bool, float, float, float]]]:
    """The dual step (``kernel``: _dual_batch or a mutated copy) on p = v = t = 0, lines a, b, c as given.

    Returns (certificate 4, [(certified, x, y, radius) for the vertices of a and c, of b and c]).
    """
    cen, rad = multi._check_obstacles(obs)
    _ok, cxm, cym, rm2, _ph, _bmax = multi._multi_fast.scene_domain(cen, rad, prm.lam, prm.u_max, multi._LO,
                                                                    multi._HI)
    V = mq.DBATCH
    D = np.zeros(mq._ND * V)
    D[mq._DEX * V], D[mq._DEY * V] = cxm, cym  # |p| + max |c|, p = 0
    for j, fld in zip(lines, (mq._DAX, mq._DBX, mq._DCX), strict=True):
        D[[fld * V, (fld + 1) * V, (fld + 2) * V, (fld + 3) * V]] = cen[j, 0], cen[j, 1], rad[j], float(j)
    und = mq.underflow_term(prm.lam, cxm, cym, multi._HI)
    (kernel or mq._dual_batch)(1, D, len(rad), prm.eps, cen, rad, prm.lam, multi._CERT_FACTOR, multi._GAMMA_B,
                               multi._U, rm2, multi._EXACT_REL, check_w, und)
    return D[mq._DEMPTY * V] == 1.0, [(D[(f + 6) * V] == 1.0, D[f * V], D[(f + 1) * V], D[(f + 2) * V])
                                      for f in (mq._DV1, mq._DV2)]


#: Lines at p = v = 0 (a.x >= b): a: x >= 1 (distance 1 from t = 0), c: x + 0.1 y >= 2 (distance
#: ~1.99, its projection ~(1.98, 0.198) satisfies a), b: 10x + 10y >= -49 (t satisfies it).
_DUAL_LINES = [(1.0, 0.0, 1.0), (1.0, 0.1, 2.0), (10.0, 10.0, -49.0)]


def test_dual_step_exclusion_rejects_a_wrong_vertex() -> None:
    # Certificate 3's exclusions in the dual step: as in the vertex step (above), with a = j* the
    # farthest line they hold by geometry up to rounding, so the dual step is given lines whose a
    # is the nearer: the true minimiser is w_c, the vertex of a and c, (1, 10), is wrong and
    # satisfies b. With the exclusions no candidate is certified (the row goes to fast_rows);
    # without them (check_w False) the wrong vertex is.
    from tests.test_multi import ref_qp

    prm = FilterParams()
    obs, p, v, t = _lines_state(_DUAL_LINES)
    empty, cands = _dual_step(obs, prm, (0, 2, 1))
    assert not empty and not any(c[0] for c in cands)
    empty, cands = _dual_step(obs, prm, (0, 2, 1), check_w=False)
    assert not empty and cands[0][0]
    q = ref_qp(p[0], v[0], t[0], obs, prm)
    assert q is not None and _exact_dist(cands[0][1], cands[0][2], q) > 1e6 * cands[0][3]


def _empty_wrong(kernel: Any = None) -> tuple[int, int]:
    """(rows ``kernel`` (empty_rows or a mutated copy) proves empty, run on every row; those found feasible).

    Random eight- and five-obstacle scenes; the reference is multi_filter without the fast path
    (multi_rows and the exact selection).
    """
    settled = wrong = 0
    for seed, k in ((90, 8), (91, 8), (92, 5)):
        prm = FilterParams()
        obs, p, v, u = mcheck.random_scene(np.random.default_rng(seed), k, 20_000, prm)
        cen, rad = multi._dedupe(*multi._check_obstacles(obs))[:2]
        pf, vf = np.ascontiguousarray(p), np.ascontiguousarray(v)
        n = len(pf)
        flag = np.ones(n, bool)
        (kernel or mq.empty_rows)(pf, vf, np.arange(n), cen, rad, prm.lam, prm.u_max, prm.eps, multi._LO, multi._HI,
                                  multi._CERT_FACTOR, multi._GAMMA_B, multi._U, np.zeros((n, 2)), np.zeros(n),
                                  np.zeros((n, len(rad)), bool), flag)
        ref = multi._multi_filter_impl(p[~flag], v[~flag], u[~flag], obs, prm, norm_bound=False, fast=False)
        settled += int((~flag).sum())
        wrong += int(ref.feasible.sum())
    return settled, wrong


def test_empty_rows_proves_only_empty_sets() -> None:
    # Certificate 4 over every triple, run on every row of random scenes (not only the few the
    # fast path leaves): each row it proves empty is infeasible by multi_rows and the exact
    # selection.
    settled, wrong = _empty_wrong()
    assert settled >= 20 and wrong == 0


def test_out_of_domain_rows_and_depths_are_flagged() -> None:
    prm = FilterParams()
    obs, p, v, u = mcheck.random_scene(np.random.default_rng([4, 6, 3]), 6, 600, prm)
    t = saturate(u, prm.u_max)
    p[5], v[7] = (1e300, 0.0), (1e-200, 0.5)  # |p| > hi / 2; a speed component below lo
    flag = quick(p, v, t, obs, prm)[0]
    assert flag[5] and flag[7] and not flag.all()
    assert quick(p, v, t, obs, prm, depth=0)[0].all()
    one = quick(p, v, t, obs, prm, depth=1)
    two = quick(p, v, t, obs, prm, depth=2)
    three = quick(p, v, t, obs, prm)
    assert one[0].sum() > two[0].sum() > three[0].sum()
    assert not (one[3][~one[0]].sum(axis=1) > 1).any()  # depth 1: no vertex certificate
    assert (two[3][~two[0]].sum(axis=1) == 2).any()
    # What a lower depth settles, a higher one settles the same. Depth 2 never proves a set empty;
    # the dual step does (certificate 4: u and bound NaN), on eight obstacles.
    obs, p, v, u = mcheck.random_scene(np.random.default_rng(88), 8, 4000, prm)
    t = saturate(u, prm.u_max)
    two, three = quick(p, v, t, obs, prm, depth=2), quick(p, v, t, obs, prm)
    assert (~two[0] <= ~three[0]).all() and three[0].sum() < two[0].sum() / 4
    for a, b in zip(two[1:], three[1:], strict=True):
        assert _bits(a[~two[0]], b[~two[0]])
    assert not np.isnan(two[2][~two[0]]).any() and np.isnan(three[2][~three[0]]).any()


def test_a_ranking_tie_can_settle_a_row_fast_rows_leaves() -> None:
    # Found by a review: three pairs of near-duplicate obstacles (centres a few ulps apart) at
    # K = 6, where lines 0 and 5 tie for the farthest at t up to rounding. The two kernels rank
    # them differently: the first stage starts from line 5 and certifies the vertex of lines 4
    # and 5 (the exact minimiser's active set), fast_rows starts from line 0 and leaves the row to
    # multi_rows. Both answers are within their bounds of the exact minimiser; their bits differ.
    from tests.test_multi import ref_qp

    h = float.fromhex
    p = np.array([[h("0x1.db2714e285a29p+10"), h("0x1.5f8ad9e29e5bbp+12")]])
    v = np.array([[h("0x1.266ef8efc1e35p+13"), h("0x1.60789aad01f8ap+13")]])
    t = np.array([[h("0x1.6866cd3c7813bp+76"), h("-0x1.b7f436fed5d24p+73")]])  # |t| < u_max: t saturated is t
    cen = [("0x1.59cef42f09e00p+11", "-0x1.b2ee7f242888cp+11"), ("0x1.57d2f6af87a4dp+5", "-0x1.b61159305708dp+12"),
           ("0x1.13997a10611ddp+11", "0x1.655f29da5c8c2p+12"), ("0x1.57d2f6af87a4ap+5", "-0x1.b611593057090p+12"),
           ("0x1.13997a10611e0p+11", "0x1.655f29da5c8c4p+12"), ("0x1.59cef42f09e03p+11", "-0x1.b2ee7f2428889p+11")]
    rad = ["0x1.bac8dcf922a1bp+6", "0x1.3e29dc2ccf977p+8", "0x1.f4da29c6259ddp+3", "0x1.f4da29c6259dfp+3",
           "0x1.3e29dc2ccf979p+8", "0x1.3e29dc2ccf977p+8"]
    obs = [Obstacle((h(a), h(b)), h(r)) for (a, b), r in zip(cen, rad, strict=True)]
    prm = FilterParams(lam=h("0x1.16c524f4198b6p+10"), u_max=1e24, eps=h("0x1.b7cdfd9d7bdbbp-34"))
    # The tie: lines 0 and 5's exact residuals at t agree to 1e-14 relative.
    r0, r5 = (exact_residual(p[0], v[0], obs[j].center, obs[j].radius, prm.lam, t[0]) for j in (0, 5))
    assert abs(r0 - r5) < Fraction(1, 10**14) * abs(r0)
    q = ref_qp(p[0], v[0], t[0], obs, prm)
    assert q is not None
    first = quick(p, v, t, obs, prm)
    alone = fast_flags(p, v, t, obs, prm, quick=False)
    assert not first[0][0] and alone[0][0]
    assert list(np.flatnonzero(first[3][0])) == [4, 5]
    assert _exact_dist(first[1][0, 0], first[1][0, 1], q) <= first[2][0]
    for res in (multi.multi_filter(p, v, t, obs, prm),
                multi._multi_filter_impl(p, v, t, obs, prm, norm_bound=False, fast=False)):
        assert res.feasible[0] and _exact_dist(res.u[0, 0], res.u[0, 1], q) <= res.error_bound[0]


def _kernel_failures(kernel: Any) -> list[str]:
    """What the checks above report of a (mutated) quick_rows: bits against fast_rows, near-ties."""
    out = []
    for k, prm in ((3, FilterParams(lam=3.0, u_max=0.5)), (8, FilterParams())):
        obs, p, v, u = mcheck.random_scene(np.random.default_rng([4, k, 19]), k, 4000, prm)
        q = quick(p, v, saturate(u, prm.u_max), obs, prm, kernel=kernel)
        full = fast_flags(p, v, u, obs, prm, quick=False)
        kept = ~q[0]
        if (kept & full[0]).any() or not all(_bits(a[kept], b[kept]) for a, b in zip(q[1:], full[1:], strict=True)):
            out.append(f"random scene K={k}: not fast_rows' rows")
    for where in ("t", "w"):
        prm = FilterParams()
        try:
            wrong = _wrong_rows(*_tie_scenes(where, prm), prm, multi._CERT_FACTOR, kernel=kernel)[1]
        except AssertionError:
            out.append(f"near-ties at {where}: not fast_rows' rows")
            continue
        if wrong:
            out.append(f"near-ties at {where}: {wrong} rows beyond their bound")
    return out


@pytest.mark.slow  # ~1-3 min: mutated copies of the kernels compiled (no cache)
def test_mutated_first_stages_are_caught() -> None:
    # Each test of the band's role above can fail: quick_rows compiled with one sign test or the
    # band weakened is reported by the checks above (the real kernel passes them in the default
    # suite). The rule's quick test in certificate 2 is not mutated: dropping it is equivalent
    # (module docstring: a projection's radius always passes the full rule, which fast_rows applies).
    from tests.test_canary import _compiled_from_mutated_source as mutated

    def with_block(**callees: Any) -> Any:
        block = mutated(mq._block, "    l4 = 4 * lam\n", "    l4 = 4 * lam\n", callees=callees)  # no-op: a copy
        return mutated(mq.quick_rows, "    count = 0\n", "    count = 0\n", callees={"_block": block})

    def with_dual(find: tuple[str, str] = ("    W = DBATCH\n", "    W = DBATCH\n"), **callees: Any) -> Any:
        dual = mutated(mq._dual_batch, *find, callees=callees)
        return mutated(mq.quick_rows, "    count = 0\n", "    count = 0\n", callees={"_dual_batch": dual})

    kernels = {
        "t: surely satisfied at 0": with_block(_tl=mutated(mq._tl, "    sure = rg < -e\n", "    sure = rg < 0.0\n")),
        "t: surely violated at 0": with_block(_tl=mutated(mq._tl, "    viol = rg > e\n", "    viol = rg > 0.0\n")),
        "w: surely satisfied at 0": with_block(_wl=mutated(mq._wl, "(wok if rg < -e else 0.0)",
                                                             "(wok if rg < 0.0 else 0.0)")),
        "vertex: other lines unchecked": mutated(mq.quick_rows, "    count = 0\n", "    count = 0\n", callees={
            "_vertex_batch": mutated(mq._vertex_batch, "if (skip | (r < -e)) else 0.0",
                                     "if (skip | (r < 1e300)) else 0.0")}),
        "dual step: other lines unchecked": with_dual(_test=mutated(mq._test, "(skip | (r < -D[(fld + 5) * W + c]))",
                                                                     "(skip | (r < 1e300))")),
        "certificate 4: a vertex's test dropped": with_dual(
            find=("& bcok & a_bc)", "& bcok)")),
    }
    for name, kernel in kernels.items():
        assert _kernel_failures(kernel), name
    # The dual step's exclusion for l, on the constructed lines of its test (random rows never
    # reach it, as for the vertex step's exclusion for m).
    dual = mutated(mq._dual_batch, "& ((sc | (not check_w)) | (fc & a_wc)))", ")")
    assert _dual_step(_lines_state(_DUAL_LINES)[0], FilterParams(), (0, 2, 1), kernel=dual)[1][0][0]
    # Not mutated: certificate 4's projection tests. Each is implied by the two vertex tests it is
    # combined with (module docstring), so dropping one changes no answer.
    # Certificate 4 over every triple (empty_rows): with one of its vertex tests dropped, rows with
    # a nonempty set are declared empty.
    assert _empty_wrong(mutated(mq.empty_rows, "((vm[a, c] >> b) & 1) == 1 and ", ""))[1] > 0
    for old, new in (("(2 * gb * mst + 2 * (ex + ey) * rho)", "(gb * mst / 2 + 2 * (ex + ey) * rho)"),
                     ("(2 * gb * mst + 2 * (ex + ey) * rho)", "(2 * gb * mst + 0 * (ex + ey) * rho)")):
        assert _band_failures(mutated(mq._band, old, new))[0] > 0, new
