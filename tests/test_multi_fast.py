"""The KKT-certified fast path of multi_filter for K >= 2 without the disk (cbfverify._multi_fast).

The contract (module docstring of cbfverify._multi_fast): ``feasible`` identical to the numpy
path; a row the fast path certifies is within its ``error_bound`` of the exact minimiser, hence
within ``bound_fast + bound_numpy`` of the numpy path's answer; a row it flags gets exactly what
the general kernel (``multi_rows`` and the exact selection) gives, bit for bit; ``multi_feasible``
is untouched. Checked on random scenes (K = 2..8), on other parameters, on the near-degenerate
families of tests/test_multi_kernel.py, against the independent rational reference of
tests/test_multi.py on samples, and the certificate is shown to reject a wrong vertex that a
certificate without its projection test accepts.
"""

from __future__ import annotations

from fractions import Fraction
from typing import Any

import numpy as np
import pytest

from cbfverify import _multi_fast, _multi_quick, multi
from cbfverify.checks import multi as mcheck
from cbfverify.errors import CBFVerifyError
from cbfverify.filters import saturate
from cbfverify.multi import Obstacle, multi_feasible, multi_filter
from cbfverify.params import FilterParams

FIELDS = ("u", "feasible", "active", "norm_active", "error_bound")


def _bits(a: Any, b: Any) -> bool:
    a, b = np.asarray(a), np.asarray(b)
    if a.dtype == np.float64:
        return a.shape == b.shape and np.array_equal(a.view(np.int64), b.view(np.int64))
    return np.array_equal(a, b)


def fast_flags(p: Any, v: Any, u: Any, obs: list[Obstacle], prm: FilterParams, check_w: bool = True,
               depth: int = _multi_fast.DEPTH_FULL, quick: bool = True) -> tuple[Any, ...]:
    """The fast path on the deduplicated obstacles: (flag, u, bound, active) a row (``quick=False``: fast_rows only)."""
    cen, rad = multi._check_obstacles(obs)
    cen, rad, _ = multi._dedupe(cen, rad)
    p, v = np.ascontiguousarray(p), np.ascontiguousarray(v)
    t = np.ascontiguousarray(saturate(u, prm.u_max))
    n, k = len(p), len(rad)
    uo, bnd, act, flag = np.empty((n, 2)), np.empty(n), np.empty((n, k), bool), np.empty(n, bool)
    cnt = multi._fast_rows(p, v, t, cen, rad, prm, uo, bnd, act, flag, check_w=check_w, depth=depth, quick=quick)
    assert cnt == int(flag.sum())
    return flag, uo, bnd, act


def assert_fast_contract(p: Any, v: Any, u: Any, obs: list[Obstacle], prm: FilterParams) -> tuple[int, int]:
    """The public multi_filter (fast path) against the numpy path and the general kernel; (certified, flagged)."""
    p, v, u = (np.ascontiguousarray(np.asarray(x, dtype=np.float64).reshape(-1, 2)) for x in (p, v, u))
    a = multi_filter(p, v, u, obs, prm)
    ref = multi._multi_filter_numpy(p, v, u, obs, prm)
    gen = multi._multi_filter_impl(p, v, u, obs, prm, norm_bound=False, fast=False)
    assert _bits(a.feasible, ref.feasible)
    assert not a.norm_active.any()
    if len(set(obs)) < 2:
        for f in FIELDS:  # K = 1 never takes this path
            assert _bits(getattr(a, f), getattr(gen, f)), f
        return 0, len(p)
    flag = fast_flags(p, v, u, obs, prm)[0]
    # Flagged rows: the general kernel's outputs, bit for bit.
    for f in FIELDS:
        assert _bits(getattr(a, f)[flag], getattr(gen, f)[flag]), f
    # Rows certified empty (certificate 4, u NaN): infeasible for the numpy path too.
    empty = ~flag & np.isnan(fast_flags(p, v, u, obs, prm)[1][:, 0])
    assert not ref.feasible[empty].any() and np.isnan(a.u[empty]).all()
    # Certified rows: feasible, and within both error bounds of the numpy path's answer.
    c = ~flag & ~empty
    assert a.feasible[c].all()
    dev = np.hypot(*(a.u[c] - ref.u[c]).T)
    assert (dev <= a.error_bound[c] + ref.error_bound[c]).all(), float(np.max(dev - a.error_bound[c]
                                                                               - ref.error_bound[c]))
    assert (a.error_bound[c] >= 0).all()
    a.check()
    return int(c.sum() + empty.sum()), int(flag.sum())


def _exact_dist(x: float, y: float, q: tuple[Fraction, Fraction]) -> float:
    return float((Fraction(x) - q[0]) ** 2 + (Fraction(y) - q[1]) ** 2) ** 0.5


# The block's passes (cbfverify._multi_fast._GRP, _PAD): 2 one pass of two lines; 3 one of four
# with a padding line; 5 four and two with a padding line; 6 four and two; 8 two of four; 13
# three of four and one of two with a padding line.
@pytest.mark.parametrize("k", [2, 3, 5, 6, 8, 13])
def test_random_scenes_contract(k: int) -> None:
    prm = FilterParams()
    tot_c = tot_f = 0
    for seed in range(2):
        obs, p, v, u = mcheck.random_scene(np.random.default_rng([seed, k, 18]), k, 1500, prm)
        c, f = assert_fast_contract(p, v, u, obs, prm)
        tot_c, tot_f = tot_c + c, tot_f + f
    # The fast path must actually be used (a path that flagged every row would pass the rest).
    assert tot_c > 0.9 * (tot_c + tot_f)


@pytest.mark.parametrize("prm", [FilterParams(lam=3.0, u_max=0.5), FilterParams(lam=0.2, u_max=10.0, eps=1e-3)])
def test_other_parameters_contract(prm: FilterParams) -> None:
    obs, p, v, u = mcheck.random_scene(np.random.default_rng(6), 4, 1500, prm)
    assert_fast_contract(p, v, u, obs, prm)


@pytest.mark.parametrize("family", [0, 1])
def test_near_degenerate_families_contract(family: int) -> None:
    # Nearly concurrent / parallel lines: some rows must be flagged (unsure vertices, large radii).
    rng = np.random.default_rng(60 + family)
    prm = FilterParams()
    tot_c = tot_f = 0
    for _ in range(40):
        obs, t = mcheck.degenerate_scene(rng, family, 20)
        z = np.zeros_like(t)
        c, f = assert_fast_contract(z, z, t, obs, prm)
        tot_c, tot_f = tot_c + c, tot_f + f
    assert tot_c > 0 and tot_f > 0


def test_certified_rows_within_bound_of_exact_minimiser() -> None:
    # The independent rational reference of tests/test_multi.py on a sample of certified rows.
    from tests.test_multi import ref_qp

    prm = FilterParams()
    rng = np.random.default_rng(181)
    checked = 0
    for k in (2, 4, 8):
        obs, p, v, u = mcheck.random_scene(rng, k, 400, prm)
        a = multi_filter(p, v, u, obs, prm)
        flag = fast_flags(p, v, u, obs, prm)[0]
        t = saturate(u, prm.u_max)
        for i in np.flatnonzero(~flag)[:60]:
            q = ref_qp(p[i], v[i], t[i], obs, prm)
            assert q is not None
            assert _exact_dist(a.u[i, 0], a.u[i, 1], q) <= a.error_bound[i], (k, i)
            checked += 1
    assert checked == 180


def test_rows_outside_domain_and_infeasible_fall_back() -> None:
    prm = FilterParams()
    obs, p, v, u = mcheck.random_scene(np.random.default_rng(7), 3, 300, prm)
    far = p.copy()
    far[5] = [1e70, 0.0]
    assert fast_flags(far, v, u, obs, prm)[0][5]
    # Flagged, then solved exactly (outside in_range), and the other rows keep their bits.
    res = multi_filter(far, v, u, obs, prm)
    rest = multi_filter(np.delete(far, 5, 0), np.delete(v, 5, 0), np.delete(u, 5, 0), obs, prm)
    assert res.feasible[5] and _bits(np.delete(res.u, 5, 0), rest.u)
    # Infeasible rows (random_scene's head-on approaches make some at K = 8): each is either
    # certified empty (certificate 4: u NaN) or flagged and answered as the general path answers it.
    obs8, p8, v8, u8 = mcheck.random_scene(np.random.default_rng(9), 8, 6000, prm)
    ref = multi._multi_filter_numpy(p8, v8, u8, obs8, prm)
    assert (~ref.feasible).sum() > 0
    flag, uo8 = fast_flags(p8, v8, u8, obs8, prm)[:2]
    empty = ~flag & np.isnan(uo8[:, 0])
    assert (flag | empty)[~ref.feasible].all() and empty.any()
    res = multi_filter(p8, v8, u8, obs8, prm)
    assert np.isnan(res.u[~ref.feasible]).all()
    assert_fast_contract(p8, v8, u8, obs8, prm)


def test_multi_feasible_unchanged() -> None:
    prm = FilterParams()
    obs, p, v, _u = mcheck.random_scene(np.random.default_rng(8), 5, 800, prm)
    for nb in (False, True):
        assert _bits(multi_feasible(p, v, obs, prm, norm_bound=nb),
                     multi._multi_feasible_numpy(p, v, obs, prm, norm_bound=nb))


def _block(lines: list[tuple[float, float, float]], t: tuple[float, float]) -> Any:
    """The per-line data L of cbfverify._multi_fast for one state (column 0), lines ``a.u >= b``."""
    k = len(lines)
    mf = _multi_fast
    d = np.zeros(k * mf._NF * mf.BLOCK)

    def at(j: int, fld: int) -> int:
        return (j * mf._NF + fld) * mf.BLOCK

    for j, (ax, ay, b) in enumerate(lines):
        for fld, val in ((mf._AX, ax), (mf._AY, ay), (mf._B, b), (mf._BS, abs(b)), (mf._NA, (ax * ax + ay * ay) ** 0.5),
                         (mf._G, 1.0)):
            d[at(j, fld)] = val
    for j in range(k):
        s, _r = mf._sign(d, j, 0, t[0], t[1], 0.0, multi._CERT_FACTOR, multi._GAMMA_B, multi._U)
        d[at(j, mf._TS)] = s
    return d


def test_certificate_rejects_a_wrong_vertex() -> None:
    # t = 0 violates x >= 1 (line 0) and x + y >= 1/2 (line 1); their vertex (1, -1/2) is feasible,
    # but the minimiser is the projection (1, 0) onto line 0, which satisfies line 1. The vertex is
    # excluded only by certificate 3's projection test: without it the vertex would be certified.
    from tests.test_multi import ref_qp

    lines = [(1.0, 0.0, 1.0), (1.0, 1.0, 0.5)]
    d = _block(lines, (0.0, 0.0))
    assert [_multi_fast._at(d, j, _multi_fast._TS, 0) for j in range(2)] == [1.0, 1.0]
    vx, vy, _rho, ok = _multi_fast._vertex(d, 0, 1, 0, multi._GAMMA_B, multi._U)
    assert ok and (vx, vy) == (1.0, -0.5)
    args = (0, 1, 0, 0.0, 0.0, multi._CERT_FACTOR, multi._GAMMA_B, multi._U)
    assert not _multi_fast.pair_certified(d, np.zeros((4, 2)), *args, True)
    assert _multi_fast.pair_certified(d, np.zeros((4, 2)), *args, False)
    # The same geometry as ECBF lines (v = 0: A = 2(p - c), b = lam^2 (r^2 - |p - c|^2)), solved
    # exactly: the minimiser is not the vertex the broken certificate accepts.
    prm = FilterParams()
    p = np.zeros(2)
    obs = [Obstacle((-0.5, 0.0), (0.25 + 1.0) ** 0.5), Obstacle((-0.5, -0.5), (0.5 + 0.5) ** 0.5)]
    q = ref_qp(p, np.zeros(2), np.zeros(2), obs, prm)
    assert q is not None and q != (Fraction(1), Fraction(-1, 2))
    res = multi_filter(np.zeros((1, 2)), np.zeros((1, 2)), np.zeros((1, 2)), obs, prm)
    assert _exact_dist(res.u[0, 0], res.u[0, 1], q) <= res.error_bound[0]


def test_kernel_without_the_projection_test_is_wrong_on_a_random_row() -> None:
    # The same broken certificate inside the kernel (check_w=False) on a seeded random scene: row
    # 1909 takes a dual step whose first vertex passes every test but the projection one, and is
    # certified wrongly; the real kernel rejects it and certifies the exact minimiser's candidate.
    from tests.test_multi import ref_qp

    prm = FilterParams()
    obs, p, v, u = mcheck.random_scene(np.random.default_rng([2, 8, 5]), 8, 3000, prm)
    i = 1909
    q = ref_qp(p[i], v[i], saturate(u, prm.u_max)[i], obs, prm)
    assert q is not None
    good = fast_flags(p[i:i + 1], v[i:i + 1], u[i:i + 1], obs, prm, True, quick=False)
    broken = fast_flags(p[i:i + 1], v[i:i + 1], u[i:i + 1], obs, prm, False, quick=False)
    assert not good[0][0] and not broken[0][0]
    assert _exact_dist(good[1][0, 0], good[1][0, 1], q) <= good[2][0]
    assert _exact_dist(broken[1][0, 0], broken[1][0, 1], q) > 1e3 * broken[2][0]


def test_bench_reports_the_fallback_fraction() -> None:
    from cbfverify.multi_bench import multi_bench, multi_bench_table

    rows = multi_bench((1, 3), n=400, qp_states=5, repeat=1, seed=2)
    assert rows[0].extra["fast_fallback_fraction"] is None
    frac = rows[1].extra["fast_fallback_fraction"]
    obs, p, v, u = mcheck.random_scene(np.random.default_rng([2, 3]), 3, 400, FilterParams())
    assert frac == float(fast_flags(p, v, u, obs, FilterParams())[0].mean())
    assert "fell back on" in multi_bench_table(rows)


def test_every_depth_is_a_correct_fast_path_and_the_parts_bench_counts_it() -> None:
    # fast_rows' depth stops the fast path after a part and flags the rest: a row settled at a
    # lower depth is settled with the same bits at the full depth, the flagged counts fall with
    # depth, and each depth reaches rows the one below does not (block, certificates 1 and 2,
    # first vertex, search), on a seeded K = 8 scene.
    from cbfverify.multi_bench import PARTS, fast_path_parts

    prm = FilterParams()
    obs, p, v, u = mcheck.random_scene(np.random.default_rng([2, 8, 6]), 8, 4000, prm)
    full = fast_flags(p, v, u, obs, prm, quick=False)
    counts = []
    for depth in range(_multi_fast.DEPTH_FULL + 1):
        got = fast_flags(p, v, u, obs, prm, True, depth, quick=False)
        kept = ~got[0]
        assert not (kept & full[0]).any()
        for a, b in zip(got[1:], full[1:], strict=True):
            assert _bits(a[kept], b[kept])
        counts.append(int(got[0].sum()))
    assert counts[0] == len(p) and counts[0] > counts[1] > counts[2] > counts[3]
    parts = fast_path_parts(8, n=4000, repeat=1, seed=0)
    assert [r["depth"] for r in parts["depths"]] == list(range(len(PARTS)))
    fr = [r["flagged_fraction"] for r in parts["depths"]]
    assert fr[0] == 1.0 and fr == sorted(fr, reverse=True) and all(r["ns"] > 0 for r in parts["depths"])


def test_emptiness_certificate_on_constructed_triples() -> None:
    # Three lines around the origin: x >= 1, y >= 1, x + y <= 1 (i.e. -x - y >= -1) are empty;
    # with the last relaxed to x + y <= 3 they meet in a triangle. t = 0 violates the first two.
    empty_lines = [(1.0, 0.0, 1.0), (0.0, 1.0, 1.0), (-1.0, -1.0, -1.0)]
    open_lines = [(1.0, 0.0, 1.0), (0.0, 1.0, 1.0), (-1.0, -1.0, -3.0)]
    args = (0, 1, 2, 0, 0.0, 0.0, multi._CERT_FACTOR, multi._GAMMA_B, multi._U)
    d = _block(empty_lines, (0.0, 0.0))
    assert _multi_fast.triple_empty(d, np.zeros((4, 3)), *args)
    d = _block(open_lines, (0.0, 0.0))
    assert not _multi_fast.triple_empty(d, np.zeros((4, 3)), *args)


def test_flat_path_equals_the_general_fast_path_bit_for_bit() -> None:
    # multi._multi_fast_flat (float64 C-contiguous inputs of one shape) against the same fast path
    # reached through broadcast_vectors (list inputs): every field bit for bit, on a (2, n/2)
    # leading shape with a duplicated obstacle (k != k_in) and rows flagged, empty and exact.
    prm = FilterParams()
    obs, p, v, u = mcheck.random_scene(np.random.default_rng([3, 8, 18]), 8, 6000, prm)
    obs = [*obs, obs[2]]
    flag = fast_flags(p, v, u, obs, prm)[0]
    assert flag.any()  # multi_rows and the masks on the flagged rows are exercised
    p3, v3, u3 = (x.reshape(2, -1, 2) for x in (p, v, u))
    cen, rad = multi._check_obstacles(obs)
    cen, rad, back = multi._dedupe(cen, rad)
    flat = multi._multi_fast_flat(p3, v3, u3, cen, rad, back, len(obs), prm)
    assert flat is not None  # the flat path itself answered
    gen = multi_filter(p3.tolist(), v3.tolist(), u3.tolist(), obs, prm)
    for f in FIELDS:
        assert _bits(getattr(flat, f), getattr(gen, f)), f
    assert (~flat.feasible).any()
    flat.check()
    # The comparison can fail: perturbed nominal inputs change the answer.
    u4 = u3.copy()
    u4[0] += 0.125
    other = multi._multi_fast_flat(p3, v3, u4, cen, rad, back, len(obs), prm)
    assert other is not None and not all(_bits(getattr(other, f), getattr(gen, f)) for f in FIELDS)


def test_flat_path_leaves_errors_to_the_general_path() -> None:
    # A non-finite p, v or u_nom, a state outside the domain and strict parameters: the flat path
    # returns None and multi_filter raises what the general path raises (same type and message),
    # or, outside the domain, answers as it answers (the exact selection: the same bits).
    prm = FilterParams()
    obs, p, v, u = mcheck.random_scene(np.random.default_rng(11), 3, 200, prm)
    cen, rad = multi._check_obstacles(obs)
    cen, rad, back = multi._dedupe(cen, rad)
    for which, val in ((0, np.nan), (1, np.inf), (2, np.nan), (0, 1e70)):
        arrs = [p.copy(), v.copy(), u.copy()]
        arrs[which][7, 1] = val
        assert multi._multi_fast_flat(*arrs, cen, rad, back, 3, prm) is None
        if val == 1e70:
            flat, gen = multi_filter(*arrs, obs, prm), multi_filter(*(a.tolist() for a in arrs), obs, prm)
            assert all(_bits(getattr(flat, f), getattr(gen, f)) for f in FIELDS)
            continue
        with pytest.raises(CBFVerifyError) as flat_err:
            multi_filter(*arrs, obs, prm)
        with pytest.raises(CBFVerifyError) as gen_err:
            multi_filter(*(a.tolist() for a in arrs), obs, prm)
        assert type(flat_err.value) is type(gen_err.value) and str(flat_err.value) == str(gen_err.value)
    strict = FilterParams(u_max=2.0**-500)
    assert multi._multi_fast_flat(p, v, u, cen, rad, back, 3, strict) is None
    with pytest.raises(multi.InvalidParameter):
        multi_filter(p, v, u, obs, strict)


def _domain_states(rng: np.random.Generator, n: int) -> tuple[Any, Any]:
    """States whose components span 0 and 1e-80..1e70 (log-uniform, random signs): both sides of the domain."""
    def comp(size: tuple[int, ...]) -> Any:
        mag = 10.0 ** rng.uniform(-80, 70, size)
        x = np.where(rng.uniform(size=size) < 0.5, -mag, mag)
        return np.where(rng.uniform(size=size) < 0.1, 0.0, x)

    p = np.where(rng.uniform(size=(n, 1)) < 0.5, comp((n, 2)), rng.uniform(-3, 3, (n, 2)) + comp((n, 2)) * 1e-70)
    v = np.where(rng.uniform(size=(n, 1)) < 0.5, comp((n, 2)), rng.uniform(-2, 2, (n, 2)))
    return p, v


def _unflagged_outside_in_range(kernel: Any, obs: list[Obstacle], p: Any, v: Any, prm: FilterParams) -> int:
    """States ``kernel`` (a fast_rows or a quick_rows: the same arguments) keeps although in_range refuses them."""
    cen, rad = multi._dedupe(*multi._check_obstacles(obs))[:2]
    n, k = len(p), len(rad)
    t = np.zeros((n, 2))
    flag = np.empty(n, bool)
    kernel(np.ascontiguousarray(p), np.ascontiguousarray(v), t, cen, rad, prm.lam, prm.u_max, prm.eps, multi._LO,
           multi._HI, multi._CERT_FACTOR, multi._EXACT_REL, multi._GAMMA_B, multi._U, True, _multi_fast.DEPTH_FULL,
           np.empty((n, 2)),
           np.empty(n), np.empty((n, k), bool), flag)
    return int((~flag & ~multi.in_range(p, v, obs, prm)).sum())


def test_the_per_state_domain_test_implies_in_range() -> None:
    # fast_rows tests the domain per state by a sufficient condition (its docstring): every row it
    # keeps must be in in_range, on states spanning both sides of every bound (p's components 0 or
    # 1e-80..1e70, tiny offsets from the centres, zero and huge velocities), with centres at 0 and
    # at ordinary values; and the rows it flags get the general path's result or its error.
    prm = FilterParams()
    rng = np.random.default_rng([18, 60])
    scenes = [[Obstacle((0.0, 0.0), 0.5), Obstacle((1.0, -0.5), 0.3)],
              [Obstacle((0.0, 1.0), 1e-30), Obstacle((2.5, 0.0), 0.7), Obstacle((-1e30, 3.0), 1e20)]]
    for obs in scenes:
        p, v = _domain_states(rng, 4000)
        assert _unflagged_outside_in_range(_multi_fast.fast_rows, obs, p, v, prm) == 0
        assert _unflagged_outside_in_range(_multi_quick.quick_rows, obs, p, v, prm) == 0  # the same in_domain
        ok = multi.in_range(p, v, obs, prm)
        assert 0 < ok.sum() < len(ok)  # both sides present
        u = rng.uniform(-3, 3, p.shape)
        assert_fast_contract(p[ok], v[ok], u[ok], obs, prm)
    # In in_range but not in the sufficient test (a coordinate in (0, 2^-100), no centre at 0):
    # flagged, and the general path's bits.
    obs = [Obstacle((0.5, 0.5), 0.5), Obstacle((1.0, -0.5), 0.3)]
    p = np.array([[1e-70, 1.5], [0.7, -1e-40], [0.0, 1.5]])
    v = np.array([[0.3, 0.1], [0.0, 0.2], [0.1, 0.1]])
    u = np.array([[0.5, -2.0], [1.0, 1.0], [-0.3, 0.2]])
    assert multi.in_range(p, v, obs, prm).all()
    assert list(fast_flags(p, v, u, obs, prm)[0]) == [True, True, False]
    assert_fast_contract(p, v, u, obs, prm)
    # A centre component in (0, 2^-100) fails the scene's part of the test: every row flagged, the
    # general path's results.
    tiny = [Obstacle((1e-40, 0.5), 0.5), Obstacle((1.0, -0.5), 0.3)]
    assert fast_flags(p, v, u, tiny, prm)[0].all()
    assert_fast_contract(p, v, u, tiny, prm)
    # Outside in_range (p_x - c_x = 1e-70): the same exact answer as the general path.
    obs = scenes[0]
    bad = np.array([[1e-70, 0.0]])
    fast = multi_filter(bad, np.zeros((1, 2)), np.zeros((1, 2)), obs, prm)
    gen = multi._multi_filter_impl(bad, np.zeros((1, 2)), np.zeros((1, 2)), obs, prm, norm_bound=False, fast=False)
    assert all(_bits(getattr(fast, f), getattr(gen, f)) for f in FIELDS)


@pytest.mark.slow  # ~35-90 s: mutated copies of the largest kernels compiled (no cache)
def test_a_weaker_domain_test_is_caught() -> None:
    # The property above can fail: fast_rows and quick_rows compiled with in_domain's lower bound on
    # p dropped (_PMIN -> 0) keep states whose offset p_x - c_x = 1e-70 is below in_range's 1e-60.
    from tests.test_canary import _compiled_from_mutated_source as mutated

    weak_domain = mutated(_multi_fast.in_domain, "_PMIN, ph)", "0.0, ph)", count=2)
    # The blocks' and kernels' own sources unchanged (no-op mutations), calling the weakened test.
    weak_fast = mutated(_multi_fast.fast_rows, "    count = 0\n", "    count = 0\n", callees={
        "_block": mutated(_multi_fast._block, "    B = BLOCK\n", "    B = BLOCK\n",
                          callees={"in_domain": weak_domain})})
    weak_quick = mutated(_multi_quick.quick_rows, "    count = 0\n", "    count = 0\n", callees={
        "_block": mutated(_multi_quick._block, "    l4 = 4 * lam\n", "    l4 = 4 * lam\n",
                          callees={"in_domain": weak_domain})})
    prm = FilterParams()
    obs = [Obstacle((0.0, 0.0), 0.5), Obstacle((1.0, -0.5), 0.3)]
    p = np.array([[1e-70, 1.5], [-1e-65, 0.4]])
    v = np.array([[0.3, 0.1], [0.2, 0.2]])
    assert not multi.in_range(p, v, obs, prm).any()
    for weak, real in ((weak_fast, _multi_fast.fast_rows), (weak_quick, _multi_quick.quick_rows)):
        assert _unflagged_outside_in_range(weak, obs, p, v, prm) == 2
        assert _unflagged_outside_in_range(real, obs, p, v, prm) == 0
