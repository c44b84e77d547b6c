"""The compiled kernel of multi_filter / multi_feasible (cbfverify._multi_kernels) against the numpy path.

The contract: the same bits in every output (u, feasible, active, norm_active, error_bound), and
the same states sent to the exact selection. Checked on random scenes (K = 1..8, with and without
the disk), on near-concurrent and near-parallel families (where the exact path is taken), near
tangency of a line with the disk, near the safeguard's threshold, and on repeated obstacles.

Bit identity no longer holds for the public ``multi_filter`` with K >= 2 and no disk: it first
takes the KKT-certified fast path of :mod:`cbfverify._multi_fast`, whose certified rows may pick
another candidate within the error bounds. For that case the bit-for-bit contract is checked on
the general path (``multi._multi_filter_impl(..., fast=False)``: ``multi_rows`` and the exact
selection, what the fast path falls back to), and the public function is checked against the fast
path's own contract (``tests/test_multi_fast.py::assert_fast_contract``) on the same batches.
"""

from __future__ import annotations

import dataclasses
from typing import Any

import numpy as np
import pytest

from cbfverify import _multi_kernels, multi
from cbfverify.checks import multi as mcheck
from cbfverify.errors import InvalidArgument, NonFiniteInput
from cbfverify.filters import safety_filter, saturate
from cbfverify.multi import MultiFilterResult, Obstacle, multi_feasible, multi_filter
from cbfverify.params import FilterParams
from tests.tolerances import TOL

FIELDS = ("u", "feasible", "active", "norm_active", "error_bound")


def same_bits(a: Any, b: Any) -> bool:
    """Equal as bit patterns (NaN == NaN, and -0.0 != +0.0)."""
    a, b = np.asarray(a), np.asarray(b)
    if a.dtype == np.float64:
        return a.shape == b.shape and np.array_equal(a.view(np.int64), b.view(np.int64))
    return np.array_equal(a, b)


def kernel_flags(p: Any, v: Any, t: Any, obs: list[Obstacle], prm: FilterParams, nb: bool) -> tuple[Any, ...]:
    """The kernel's (yes, no, rows resolved exactly) for saturated targets ``t``."""
    cen, rad = multi._check_obstacles(obs)
    cen, rad, _ = multi._dedupe(cen, rad)
    n, k = len(p), len(rad)
    yes, no, ex = np.empty(n, bool), np.empty(n, bool), np.empty(n, bool)
    bad = _multi_kernels.multi_rows(p, v, t, cen, rad, prm.lam, prm.u_max, prm.eps, nb, False, multi._LO,
                                    multi._HI, multi._CERT_FACTOR, multi._EXACT_REL, multi._GAMMA_B, multi._U,
                                    np.empty((n, 2)), yes, no, ex, np.empty(n), np.empty((n, k), bool),
                                    np.empty(n, bool))
    assert bad == -1
    return yes, no, ex | (~yes & ~no)


def numpy_flags(p: Any, v: Any, t: Any, obs: list[Obstacle], prm: FilterParams, nb: bool) -> tuple[Any, ...]:
    cen, rad = multi._check_obstacles(obs)
    cen, rad, _ = multi._dedupe(cen, rad)
    _, _, (_, yes, no, ex, _, _, _) = multi._chunk_eval(p, v, t, cen, rad, prm, nb)
    return yes, no, ex | (~yes & ~no)


def assert_agree(p: Any, v: Any, u: Any, obs: list[Obstacle], prm: FilterParams) -> int:
    """Both paths on one batch, both problems; returns how many rows went to the exact selection."""
    p, v, u = (np.ascontiguousarray(np.asarray(x, dtype=np.float64).reshape(-1, 2)) for x in (p, v, u))
    n_exact = 0
    from tests.test_multi_disk import assert_disk_contract
    from tests.test_multi_fast import assert_fast_contract

    for nb in (False, True):
        a = multi._multi_filter_impl(p, v, u, obs, prm, norm_bound=nb, fast=False)
        b = multi._multi_filter_numpy(p, v, u, obs, prm, norm_bound=nb)
        if not nb:
            assert_fast_contract(p, v, u, obs, prm)
        elif len(set(obs)) < 2:
            # One obstacle with the disk: the public function is the general path.
            assert all(same_bits(getattr(multi_filter(p, v, u, obs, prm, norm_bound=nb), f), getattr(a, f))
                       for f in FIELDS)
        else:
            # Two or more with the disk: the fast paths' contract (tests/test_multi_disk.py).
            assert_disk_contract(p, v, u, obs, prm)
        for f in FIELDS:
            assert same_bits(getattr(a, f), getattr(b, f)), (f, nb, len(obs))
        assert same_bits(multi_feasible(p, v, obs, prm, norm_bound=nb),
                         multi._multi_feasible_numpy(p, v, obs, prm, norm_bound=nb))
        t = saturate(u, prm.u_max)
        ky, kn, kx = kernel_flags(p, v, t, obs, prm, nb)
        ny, nn, nx = numpy_flags(p, v, t, obs, prm, nb)
        assert np.array_equal(ky, ny) and np.array_equal(kn, nn) and np.array_equal(kx, nx)
        n_exact += int(kx.sum())
    return n_exact


@pytest.mark.parametrize("k", [1, 2, 3, 5, 8])
def test_random_scenes_bitwise(k: int) -> None:
    prm = FilterParams()
    for seed in range(2):
        obs, p, v, u = mcheck.random_scene(np.random.default_rng([seed, k, 77]), k, 1000, prm)
        assert_agree(p, v, u, obs, prm)


def test_dense_scene_bitwise_where_the_kernel_takes_candidates_from_its_heap() -> None:
    # 40 small obstacles around the robot: many candidates lie nearer the target than the answer.
    # multi_rows classifies them in (distance, index) order, by a scan for the first SCAN_STEPS and
    # from a heap after; the numpy path classifies every candidate. Bit-equal answers, on rows whose
    # answer has more than SCAN_STEPS valid candidates before it (so the heap decided them).
    prm = FilterParams()
    rng = np.random.default_rng(40)
    k, n = 40, 300
    obs = [Obstacle((float(rng.uniform(-1, 2.5)), float(rng.uniform(-2.5, 2.5))), float(rng.uniform(0.02, 0.4)))
           for _ in range(k)]
    p = np.column_stack([rng.uniform(-1.5, 3, n), rng.uniform(-3, 3, n)])
    v = rng.uniform(-2, 2, (n, 2))
    u = rng.uniform(-3, 3, (n, 2))
    assert_agree(p, v, u, obs, prm)
    cen, rad, _ = multi._dedupe(*multi._check_obstacles(obs))
    t = np.ascontiguousarray(saturate(u, prm.u_max))
    for nb in (False, True):
        _, c, (pick, yes, *_rest) = multi._chunk_eval(p, v, t, cen, rad, prm, nb)
        dist = np.where(c.valid, np.hypot(c.x - t[:, :1], c.y - t[:, 1:]), np.inf)
        rank = (dist < dist[np.arange(n), pick][:, None]).sum(axis=1)
        assert (rank[yes] > _multi_kernels.SCAN_STEPS).sum() >= 20, nb


@pytest.mark.parametrize("prm", [FilterParams(lam=3.0, u_max=0.5), FilterParams(lam=0.2, u_max=10.0, eps=1e-3)])
def test_other_parameters_bitwise(prm: FilterParams) -> None:
    obs, p, v, u = mcheck.random_scene(np.random.default_rng(5), 4, 1500, prm)
    assert_agree(p, v, u, obs, prm)


@pytest.mark.parametrize("family", [0, 1])
def test_near_degenerate_families_bitwise_and_exact_rows_taken(family: int) -> None:
    # Nearly concurrent / nearly parallel lines: the exact selection must be reached, by both paths alike.
    rng = np.random.default_rng(40 + family)
    prm = FilterParams()
    n_exact = 0
    # Family 0 reaches the exact selection about once per 30 scenes (seeded), family 1 every scene.
    for _ in range(60 if family == 0 else 15):
        obs, t = mcheck.degenerate_scene(rng, family, 20)
        z = np.zeros_like(t)
        n_exact += assert_agree(z, z, t, obs, prm)
    assert n_exact > 0


def test_near_tangency_and_safeguard_threshold_bitwise() -> None:
    rng = np.random.default_rng(9)
    o = Obstacle((0.3, -0.2), 0.8)
    # p = c + d, v = 0: b = lam^2 (r^2 - |d|^2) and ||A|| = 2|d|; the line is tangent to the disk of
    # radius U_max where |b| / ||A|| = U_max. Pick U_max so that tangency falls at |d| = 1.7,
    # then put states within a few ulps to 1e-6 of it.
    dn = 1.7
    umax = abs(o.radius**2 - dn**2) / (2 * dn)
    prm = FilterParams(u_max=umax)
    rel = np.concatenate([np.array([0.0]), 10.0 ** rng.uniform(-16, -6, 200) * rng.choice([-1, 1], 200)])
    th = rng.uniform(0, 2 * np.pi, rel.size)
    d = (dn * (1 + rel))[:, None] * np.stack([np.cos(th), np.sin(th)], axis=1)
    p = np.asarray(o.center) + d
    v = np.zeros_like(p)
    u = rng.normal(size=p.shape) * umax
    assert_agree(p, v, u, [o, Obstacle((-1.5, 1.0), 0.5)], prm)
    # ||A||^2 = 4|d|^2 around eps: the safeguard (16) switches a constraint off.
    prm2 = FilterParams(eps=1e-2)
    dd = (0.05 * (1 + rng.uniform(-1e-9, 1e-9, 300)))[:, None] * np.stack([np.cos(th[:1]), np.sin(th[:1])], axis=1)
    p2 = np.asarray(o.center) + dd
    assert_agree(p2, rng.normal(size=p2.shape), rng.normal(size=p2.shape), [o, Obstacle((1.0, 1.0), 0.4)], prm2)
    # One obstacle (the specialised single-line loop) on both sides of the threshold.
    assert_agree(p2, rng.normal(size=p2.shape), rng.normal(size=p2.shape), [o], prm2)


def test_repeated_and_one_ulp_apart_obstacles_bitwise() -> None:
    prm = FilterParams()
    o = Obstacle((0.5, 0.5), 1.0)
    o2 = Obstacle((np.nextafter(0.5, 1.0), 0.5), 1.0)
    (_o,), p, v, u = mcheck.random_scene(np.random.default_rng(3), 1, 800, prm)
    p = p - np.asarray(_o.center) + np.asarray(o.center)
    assert_agree(p, v, u, [o, o, o2], prm)


def test_outside_the_domain_the_kernels_solve_exactly_where_the_numpy_path_refuses() -> None:
    # The numpy path (the kernels' test reference) keeps the old refusal; multi_filter and
    # multi_feasible answer such a state by the exact selection (tests/test_multi.py checks the
    # answers at any scale): here at rest far from the obstacle, u~ = 0 itself.
    prm = FilterParams()
    obs = [Obstacle((0.0, 0.0), 1.0)]
    p = np.array([[2.0, 0.0], [1e70, 0.0]])
    v = np.zeros((2, 2))
    res = multi_filter(p, v, v, obs, prm)
    assert res.feasible.all() and (res.u == 0).all() and multi_feasible(p, v, obs, prm).all()
    for fn in (lambda: multi._multi_filter_numpy(p, v, v, obs, prm),
               lambda: multi._multi_feasible_numpy(p, v, obs, prm)):
        with pytest.raises(InvalidArgument, match="state 1 .* outside the domain of cbfverify.multi"):
            fn()


def test_multi_bench_rows_and_goals() -> None:
    from cbfverify.multi_bench import GOALS, daqp_available, multi_bench, multi_bench_table

    rows = multi_bench((1, 8), n=300, qp_states=10, repeat=1, seed=1)
    assert [r.k for r in rows] == [1, 8]
    for r in rows:
        assert r.safety_filter_ns > 0 and r.multi_ns > 0 and r.osqp_ns > 0
        # Same problem: the QP solvers' answers are near multi_filter's (OSQP at eps 1e-10).
        assert r.osqp_max_dev is not None and r.osqp_max_dev < TOL["multi_osqp_abs"]
        assert {g["ratio"] for g in r.goals()} == {name for k, name, _ in GOALS if k == r.k}
        # The solvers' own times, as they report them, beside the per-state calls that hold them.
        assert 0 < r.extra["osqp_own_run_ns"] < r.osqp_ns
        if daqp_available():
            # Two sweeps (warm-up and the timed round) on the prebuilt arguments: DAQP's answers
            # still agree, so the sweep does not alter the arguments it is given.
            assert r.daqp_max_dev is not None and r.daqp_max_dev < TOL["multi_daqp_abs"]
            assert 0 < r.extra["daqp_own_solve_ns"] < r.daqp_ns
        else:
            assert r.daqp_ns is None and r.extra["daqp_own_solve_ns"] is None
    text = multi_bench_table(rows)
    assert "goals (issue 18)" in text and "K=8" in text and "the solvers' own times" in text
    with pytest.raises(InvalidArgument, match="obstacles=0"):
        multi_bench((0,), n=10)


def test_bench_refuses_too_many_obstacles_before_any_work(capsys, monkeypatch) -> None:  # type: ignore[no-untyped-def]
    # bench --obstacles 100000 ran 43 s, then ran out of memory in multi_rows: an internal error
    # (exit 3) for bad input. Every K is checked first, so K = 8 does not run before the refusal.
    from cbfverify.checks import multi as cmulti
    from cbfverify.cli import main
    from cbfverify.multi_bench import MAX_OBSTACLES, multi_bench

    scenes: list[int] = []
    monkeypatch.setattr(cmulti, "random_scene", lambda rng, k, n, prm: scenes.append(k))
    with pytest.raises(InvalidArgument, match=f"more than {MAX_OBSTACLES:,}"):
        multi_bench((8, MAX_OBSTACLES + 1), n=10)
    assert main(["bench", "--obstacles", "8", "100000", "--quick", "--no-progress"]) == 2
    assert scenes == []  # no scene drawn: nothing ran
    assert "obstacles=100,000 is more than 1,000" in capsys.readouterr().err
    # The help states the limit (written there as a number: the CLI does not import multi_bench).
    with pytest.raises(SystemExit):
        main(["bench", "--help"])
    assert f"at most {MAX_OBSTACLES})" in " ".join(capsys.readouterr().out.split())


def test_multi_bench_with_no_feasible_state_writes_null_not_nan() -> None:
    # Where multi_filter finds no state feasible, the solvers' deviation has nothing to measure:
    # None in the row, null in strict JSON, "n/a" in the table (it was NaN, which no strict JSON
    # reader accepts).
    import json

    from cbfverify import multi_bench as mb

    # At rest inside two discs on either side: b_j > 0 for both, A_1 = -A_2, so -b_1 >= u_x >= b_2
    # has no solution.
    p = np.zeros((3, 2))
    obs = [Obstacle((0.5, 0.0), 1.0), Obstacle((-0.5, 0.0), 1.0), Obstacle((0.0, 0.6), 1.0)]
    ref = multi_filter(p, np.zeros((3, 2)), np.ones((3, 2)), obs, FilterParams())
    assert not ref.feasible.any()
    assert mb._max_dev(np.zeros((3, 2)), ref) is None
    row = mb.MultiBenchRow(k=8, n=3, qp_states=3, safety_filter_ns=10.0, multi_ns=50.0, multi_disk_ns=60.0,
                           multi_numpy_ns=500.0, osqp_ns=5e4, daqp_ns=5e3, osqp_max_dev=None, daqp_max_dev=None)
    doc = json.loads(json.dumps(row.to_dict(), allow_nan=False))
    assert doc["osqp_max_dev"] is None and doc["daqp_max_dev"] is None
    assert "OSQP n/a (no feasible state), DAQP n/a (no feasible state)" in mb.multi_bench_table([row])


def test_cli_bench_obstacles(tmp_path, capsys) -> None:  # type: ignore[no-untyped-def]
    import json

    from cbfverify.cli import main

    out = tmp_path / "b.json"
    assert main(["bench", "--obstacles", "1", "2", "--quick", "--no-progress", "--json", str(out)]) == 0
    text = capsys.readouterr().out
    assert "goals (issue 18)" in text and "DAQP" in text
    doc = json.loads(out.read_text())
    assert [r["K"] for r in doc["rows"]] == [1, 2] and "ratios" in doc["rows"][0]


# ---- the fused single-obstacle fast path (multi._single_fast / _multi_kernels.single_fast) ----------------------


def _fast_flags(p: Any, v: Any, u: Any, o: Obstacle, prm: FilterParams) -> Any:
    """How many rows the fused K = 1 kernel flags (0: the fast path settles the batch)."""
    n = len(p)
    flag = np.empty(n, bool)
    # Flat (2n,) inputs, as multi._single_fast passes them (the kernel vectorises only so).
    p, v, u = (np.ascontiguousarray(x, dtype=np.float64).reshape(-1) for x in (p, v, u))
    return _multi_kernels.single_fast(p, v, u, o.center[0], o.center[1], o.radius, prm.lam, prm.u_max, prm.eps,
                                      multi._LO, multi._HI, multi._CERT_FACTOR, multi._GAMMA_B, multi._U,
                                      np.empty(2 * n), np.empty(n), np.empty(n, bool), flag), flag


def test_single_fast_path_taken_and_bitwise_on_hard_rows() -> None:
    # The fast path must settle ordinary batches (else the speed-up is never used) and agree with the
    # numpy path bit for bit on rows where t is on the line, inside, saturated, zero and near the safeguard.
    prm = FilterParams(eps=1e-2)
    rng = np.random.default_rng(21)
    (o,), p, v, u = mcheck.random_scene(rng, 1, 2000, prm)
    cnt, _ = _fast_flags(p, v, u, o, prm)
    assert cnt == 0
    u[:50] = 0.0
    u[50:100] *= 1e6  # saturated
    # p = c + d with ||A||^2 = 4|d|^2 (v = 0) a hair around eps: the safeguard on both sides.
    d = 0.05 * (1 + rng.uniform(-1e-12, 1e-12, 100))
    p[100:200] = np.asarray(o.center) + np.stack([d, np.zeros_like(d)], axis=1)
    v[100:200] = 0.0
    assert_agree(p, v, u, [o], prm)
    # t exactly on the line through a second obstacle-free batch: the projection itself as u_nom.
    w = multi_filter(p, v, u, [o], prm).u
    assert_agree(p, v, w, [o], prm)


def test_single_fast_flags_and_falls_back() -> None:
    # Rows the fused kernel cannot settle are flagged (a kernel that flagged nothing would fail here),
    # and multi_filter then answers as the numpy path does: same bits, or the same error.
    prm = FilterParams()
    (o,), p, v, u = mcheck.random_scene(np.random.default_rng(22), 1, 200, prm)
    u2 = u.copy()
    u2[7] = [1e200, 1e200]  # ||u||^2 overflows: saturate's exact fallback
    cnt, flag = _fast_flags(p, v, u2, o, prm)
    assert cnt == 1 and flag[7]
    assert_agree(p, v, u2, [o], prm)
    for arr, name in ((u, "u_nom"), (p, "p"), (v, "v")):
        bad = arr.copy()
        bad[3, 1] = np.nan
        args = {"p": p, "v": v, "u_nom": u, {"u_nom": "u_nom", "p": "p", "v": "v"}[name]: bad}
        assert _fast_flags(args["p"], args["v"], args["u_nom"], o, prm)[0] >= 1
        with pytest.raises(NonFiniteInput, match=name):
            multi_filter(args["p"], args["v"], args["u_nom"], [o], prm)
    far = p.copy()
    far[5] = [1e70, 0.0]
    assert _fast_flags(far, v, u, o, prm)[1][5]
    # Flagged, then solved exactly (far away: u~ itself), the other rows with their bits.
    res = multi_filter(far, v, u, [o], prm)
    rest = multi_filter(np.delete(far, 5, 0), np.delete(v, 5, 0), np.delete(u, 5, 0), [o], prm)
    assert np.array_equal(res.u[5], multi.saturate(u[5], prm.u_max)) and res.feasible[5]
    for f in FIELDS:
        assert np.array_equal(np.delete(getattr(res, f), 5, 0), getattr(rest, f), equal_nan=True), f


def test_single_fast_shapes_and_duplicates() -> None:
    # Leading shapes, broadcasting, and one obstacle given twice (deduplicated to K = 1: active (..., 2)).
    prm = FilterParams()
    (o,), p, v, u = mcheck.random_scene(np.random.default_rng(23), 1, 24, prm)
    a = multi_filter(p.reshape(4, 6, 2), v.reshape(4, 6, 2), u[0], [o, o], prm)
    b = multi._multi_filter_numpy(p.reshape(4, 6, 2), v.reshape(4, 6, 2), u[0], [o, o], prm)
    assert a.u.shape == (4, 6, 2) and a.active.shape == (4, 6, 2)
    for f in FIELDS:
        assert same_bits(getattr(a, f), getattr(b, f)), f
    a.check()


def test_concentric_and_redundant_obstacles_bitwise() -> None:
    # Concentric obstacles: the same offset d for every k, so exactly parallel lines A_k (their vertices
    # do not exist); and one near obstacle among seven far ones whose lines are far from u~ (redundant).
    prm = FilterParams()
    rng = np.random.default_rng(31)
    (o,), p, v, u = mcheck.random_scene(rng, 1, 600, prm)
    rings = [Obstacle(o.center, o.radius * s) for s in (1.0, 0.9, 0.75, 0.5)]
    assert_agree(p, v, u, rings, prm)
    far = [Obstacle((o.center[0] + 40.0 * np.cos(a), o.center[1] + 40.0 * np.sin(a)), 0.5)
           for a in np.linspace(0, 2 * np.pi, 7, endpoint=False)]
    assert_agree(p, v, u, [o, *far], prm)


def test_single_fast_every_input_form_bitwise() -> None:
    # multi_filter's K = 1 call path takes plain float64 (..., 2) batches without broadcast_vectors
    # (_flat_batch) and one Obstacle without _check_obstacles; every other form (views, Fortran order,
    # lists, float32, broadcasting, a tuple, a bare Obstacle, the obstacle twice) goes the validated way.
    # All must give the numpy path's bits, and safety_filter's values.
    prm = FilterParams()
    (o,), p, v, u = mcheck.random_scene(np.random.default_rng(24), 1, 60, prm)
    one = FilterParams(obstacle_center=o.center, obstacle_radius=o.radius)
    ref = multi._multi_filter_numpy(p, v, u, [o], prm)
    forms = {
        "plain": (p, v, u),
        "strided view": (np.repeat(p, 2, axis=0)[::2], v, u),
        "fortran": (np.asfortranarray(p), np.asfortranarray(v), np.asfortranarray(u)),
        "lists": (p.tolist(), v.tolist(), u.tolist()),
        "3-d": (p.reshape(3, 20, 2), v.reshape(3, 20, 2), u.reshape(3, 20, 2)),
    }
    for name, (pp, vv, uu) in forms.items():
        for obs in ([o], (o,), o, [o, o]):
            a = multi_filter(pp, vv, uu, obs, prm)  # type: ignore[arg-type]
            k = 2 if isinstance(obs, list) and len(obs) == 2 else 1
            lead = np.asarray(pp).shape[:-1]
            assert a.u.shape == (*lead, 2) and a.active.shape == (*lead, k), (name, obs)
            a.check()
            # Built by MultiFilterResult._trusted: the validating constructor accepts the same fields.
            assert isinstance(a, MultiFilterResult)
            MultiFilterResult(**{f: getattr(a, f) for f in FIELDS})
            with pytest.raises(dataclasses.FrozenInstanceError):
                a.u = a.u  # type: ignore[misc]
            for f in FIELDS:
                want = getattr(ref, f)
                if f == "active":
                    want = np.repeat(want, k, axis=1)
                got = getattr(a, f).reshape(want.shape)
                assert same_bits(got, want), (name, f, obs)
        np.testing.assert_array_equal(multi_filter(pp, vv, uu, [o], prm).u.reshape(-1, 2),
                                      safety_filter(p, v, u, one))
    # One state (lead ()), and broadcasting one state against a batch.
    s = multi_filter(p[0], v[0], u[0], [o], prm)
    assert s.u.shape == (2,) and s.feasible.shape == () and s.active.shape == (1,)
    assert same_bits(s.u, ref.u[0]) and same_bits(s.error_bound, ref.error_bound[0])
    b = multi_filter(p, v[0], u, [o], prm)
    assert same_bits(b.u, multi._multi_filter_numpy(p, v[0], u, [o], prm).u)
    # float32 inputs are converted (the same values as float64 inputs of those values).
    p32, v32, u32 = (x.astype(np.float32) for x in (p, v, u))
    assert same_bits(multi_filter(p32, v32, u32, [o], prm).u,
                     multi._multi_filter_numpy(p32.astype(float), v32.astype(float), u32.astype(float), [o], prm).u)


def test_single_fast_runs_once_on_a_flagged_batch(monkeypatch: pytest.MonkeyPatch) -> None:
    # A batch the fused kernel flags goes to the general path once (not through the fused kernel twice).
    prm = FilterParams()
    (o,), p, v, u = mcheck.random_scene(np.random.default_rng(25), 1, 50, prm)
    u[4] = [1e200, 1e200]  # ||u||^2 overflows: flagged
    calls = []
    real = _multi_kernels.single_fast

    def counting(*args: Any) -> Any:
        calls.append(1)
        return real(*args)

    monkeypatch.setattr(_multi_kernels, "single_fast", counting)
    a = multi_filter(p, v, u, [o], prm)
    assert len(calls) == 1
    for f in FIELDS:
        assert same_bits(getattr(a, f), getattr(multi._multi_filter_numpy(p, v, u, [o], prm), f)), f
    calls.clear()
    multi_filter(p[:4], v[:4], u[:4], [o], prm)
    assert len(calls) == 1  # and the fast path is taken where nothing is flagged


def test_flat_saturation_is_saturate_bit_for_bit_and_defers_its_flagged_rows(monkeypatch: pytest.MonkeyPatch
                                                                               ) -> None:
    # multi._saturated (the flat kernel) against filters.saturate: ordinary, saturated, zero and
    # signed-zero commands bit for bit; a batch with a row saturate sends to its exact fallback
    # (||u||^2 overflowing, underflowing, a subnormal scale) goes to saturate itself.
    rng = np.random.default_rng(1818)
    u = np.vstack([rng.normal(scale=3.0, size=(200, 2)), [[0.0, 0.0], [-0.0, 0.0], [2.0, 0.0], [0.0, -2.0]]])
    got = multi._saturated(u, 2.0)
    assert np.array_equal(got.view(np.int64), saturate(u, 2.0).view(np.int64))
    for hard in ([1e160, 0.0], [1e-170, 1e-170], [1e300, 1e300]):
        uh = np.vstack([u[:3], [hard]])
        out, flag = np.empty(8), np.empty(4, bool)
        assert _multi_kernels.saturate_flat(uh.ravel(), 2.0, out, flag) == 1 and flag[3]
        assert np.array_equal(multi._saturated(uh, 2.0).view(np.int64), saturate(uh, 2.0).view(np.int64))
    # A kernel that never flags would return its own (overflowed) value: the deferral is what fixes it.
    monkeypatch.setattr(_multi_kernels, "saturate_flat", lambda uf, um, out, flag: (out.__setitem__(
        slice(None), 0.0), 0)[1])
    assert not np.array_equal(multi._saturated(u, 2.0), saturate(u, 2.0))
    with pytest.raises(NonFiniteInput):
        monkeypatch.undo()
        multi._saturated(np.array([[np.nan, 0.0]]), 2.0)
