"""Tests from the third mutation audit (sampled-data filter, intersample bounds, kernel cache, chunks,
several-obstacle Monte Carlo, the invariance proofs).

Each test fails on the mutant its docstring names and passes on the real code: the mutant was
applied, the module's test files run, and it survived them. The tests check public behaviour where
one exists (a state at a decision margin, a tampered file); where the only observable is a
documented closed form (a published margin whose looseness hides a smaller constant from every
soundness sample), the value is recomputed here from the formula in the module docstring.
"""

from __future__ import annotations

import itertools
import math
import os
from fractions import Fraction
from pathlib import Path

import numpy as np
import pytest

from cbfverify import FilterParams, ecbf_constraint
from cbfverify.filters import saturate
from cbfverify.sampled_data import (
    GLOBAL_METHODS,
    LipschitzDomain,
    in_second_order_set,
    multi_sampled_data_feasible,
    sampled_data_feasible,
    sampled_data_filter,
    sampled_data_margin,
)
from tests.tolerances import TOL

PRM = FilterParams()


# ---- sampled_data: hypotheses at their boundaries -------------------------------------------------


def _exact_z(p: list[float], v: list[float], prm: FilterParams) -> Fraction:
    """z = hdot + lam h of the float state, in rational arithmetic (centre at the origin)."""
    h = Fraction(p[0]) ** 2 + Fraction(p[1]) ** 2 - Fraction(prm.obstacle_radius) ** 2
    return 2 * (Fraction(p[0]) * Fraction(v[0]) + Fraction(p[1]) * Fraction(v[1])) + Fraction(prm.lam) * h


# States with h ~ 3 (far from the h test) whose z = hdot + lam h is within a rounding of 0: the float
# evaluation says one thing, the exact value the other (found by perturbing v by ulps around z = 0).
_Z_ROUNDED_IN = ([-1.7792685559431023, -1.426119957348903], [0.5007293452601052, 0.8476673916311436])
_Z_ROUNDED_OUT = ([1.9662155629226508, -0.5448051817850326], [0.09918737534611899, 3.2606736929705957])


def test_exact_s2_membership_decides_z_rounded_across_zero() -> None:
    """Mutants: in_second_order_set's ``unsure`` without its z term (only h near 0 decided exactly),
    and _s2_exact testing ``h >= 0`` only. Both accepted a state whose float z is >= 0 but whose exact
    z is < 0 (outside S2, so outside every theorem's (H1))."""
    p, v = _Z_ROUNDED_IN
    assert in_second_order_set(p, v, PRM)  # the float decision: in
    assert _exact_z(p, v, PRM) < 0
    assert not in_second_order_set(p, v, PRM, exact=True)
    p, v = _Z_ROUNDED_OUT
    assert not in_second_order_set(p, v, PRM)  # the float decision: out
    assert _exact_z(p, v, PRM) >= 0
    assert in_second_order_set(p, v, PRM, exact=True)


@pytest.mark.parametrize("method", ["exact", "bgp-thm2"])
def test_the_safeguard_keeps_the_constraint_at_norm_squared_equal_to_eps(method: str) -> None:
    """Mutant: _filter_flat's safeguard ``||A||^2 >= eps`` made ``> eps``. At ``||A||^2 == eps`` exactly
    the hypothesis (H2) holds (sampled_data_feasible uses ``>=``), so the output must meet the tightened
    constraint; the mutant passed sat(u_nom) through, far below it."""
    prm = FilterParams(eps=4.0, obstacle_radius=0.5)  # ||A||^2 = 4 |d|^2 = 4 = eps at |d| = 1, exactly
    p, v, un = np.array([[1.0, 0.0]]), np.array([[-0.3, 0.0]]), np.array([[-10.0, 0.0]])
    dt = 0.01
    assert in_second_order_set(p, v, prm, exact=True)[0]
    assert sampled_data_feasible(p, v, prm, dt=dt, method=method)[0]
    u = sampled_data_filter(p, v, un, prm, dt=dt, method=method)
    a, b = ecbf_constraint(p, v, prm)
    nu = sampled_data_margin(p, v, prm, dt=dt, method=method)
    # As in test_sampled_data: the slack of 2**-36 dominates the rounding, no tolerance.
    assert float(a[0] @ u[0]) >= float(np.ravel(b)[0] + nu[0])
    assert not np.array_equal(u, saturate(un, prm.u_max))


@pytest.mark.parametrize("method", GLOBAL_METHODS)
def test_global_methods_hypothesis_ends_at_the_domains_edge(method: str) -> None:
    """Mutant: _in_domain's speed bound widened by 1 % (``|v| <= 1.01 speed``). (H3) is ``x_k in D``:
    the global constants are suprema over D enlarged by one period's reach, nothing beyond it, so a
    state a hair outside D (speed or radius times 1 + 2**-20) must fail the hypotheses; on its edge
    (``<=``) it holds."""
    dom = LipschitzDomain(pos_radius=4.0, speed=1.0)
    grow = 1.0 + 2.0**-20
    kw = {"dt": 0.01, "method": method, "domain": dom}
    assert sampled_data_feasible([3.0, 0.0], [0.0, 1.0], PRM, **kw)
    assert sampled_data_feasible([4.0, 0.0], [0.0, 0.5], PRM, **kw)
    assert not sampled_data_feasible([3.0, 0.0], [0.0, grow], PRM, **kw)
    assert not sampled_data_feasible([4.0 * grow, 0.0], [0.0, 0.5], PRM, **kw)
    # The several-obstacle hypotheses ask the same of every obstacle.
    from cbfverify.multi import Obstacle

    obs = [Obstacle((0.0, 0.0), 1.0), Obstacle((0.0, 6.0), 1.0)]
    kw["domain"] = LipschitzDomain(pos_radius=8.0, speed=1.0)  # both obstacles' offsets inside
    assert multi_sampled_data_feasible([3.0, 0.0], [0.0, 1.0], obs, PRM, **kw)
    assert not multi_sampled_data_feasible([3.0, 0.0], [0.0, grow], obs, PRM, **kw)


# ---- sampled_data: published margins that no soundness sample can tell from a smaller constant -----


def test_bgp_theorem_1s_margin_is_its_box_formula() -> None:
    """Mutant: _thm1_kernel's reach ``Delta = (|v| + U)/(1 - T)`` without the division by ``1 - T``
    (a box, and a margin, smaller than Theorem 1's; every sampled claim stays below it). Recomputed from
    the module docstring: the two suprema over the 16 vertices of ``x0 +- Delta T``."""
    lam, U = PRM.lam, PRM.u_max
    for (d, v), T in itertools.product((((3.0, 0.0), (0.0, 0.0)), ((1.5, -2.0), (0.7, 1.1))), (0.01, 0.3)):
        delta = (math.hypot(*v) + U) / (1.0 - T)
        glf = gh = 0.0
        for s in itertools.product((-1.0, 1.0), repeat=4):
            dx, dy, vx, vy = (x + si * delta * T for x, si in zip((*d, *v), s, strict=True))
            glf = max(glf, 2 * math.sqrt(lam**2 * (vx**2 + vy**2) + (2 * vx + lam * dx) ** 2
                                         + (2 * vy + lam * dy) ** 2))
            gh = max(gh, 2 * math.sqrt((vx + lam * dx) ** 2 + (vy + lam * dy) ** 2 + dx**2 + dy**2))
        want = (glf + 2 * U + lam * gh) * delta * T
        got = float(sampled_data_margin(list(d), list(v), PRM, dt=T, method="bgp-thm1"))
        assert got == pytest.approx(want, rel=TOL["sd_margin_closed_form_rel"])


def test_bgp_theorem_3s_margin_is_its_closed_form() -> None:
    """Mutant: bgp-thm3's ``- 2 lam max(0, |v| - U T)^2`` made ``- 2 lam |v|^2`` (the speed at the sample
    instead of the least speed reachable in the period: a smaller margin, still above every sampled
    claim). Recomputed from the module docstring at states with ``|v|`` above and below ``U T``."""
    lam, U = PRM.lam, PRM.u_max
    for (d, v), T in itertools.product((((3.0, 0.0), (0.0, 1.0)), ((-1.2, 0.9), (0.1, -0.05))), (0.01, 0.1)):
        nv = math.hypot(*v)
        b = math.hypot(6 * v[0] + 2 * lam * d[0], 6 * v[1] + 2 * lam * d[1])
        kap = U * (b + T * (6 * U + 2 * lam * nv) + lam * U * T * T) - 2 * lam * max(nv - U * T, 0.0) ** 2
        want = 0.5 * T * max(kap, 0.0)
        got = float(sampled_data_margin(list(d), list(v), PRM, dt=T, method="bgp-thm3"))
        assert got == pytest.approx(want, rel=TOL["sd_margin_closed_form_rel"])


@pytest.mark.parametrize("lam", [0.5, 1.0, 4.0])
def test_bgp_corollary_3s_constant_is_the_supremum_over_the_speeds(lam: float) -> None:
    """Mutant: bgp-cor3's maximiser ``min(max(1.5 U/lam, 0), V')`` replaced by ``V'`` (the concave
    ``U(6s + 2 lam R') - 2 lam s^2`` taken at the domain's speed, not at its vertex: a constant below
    the supremum it claims). The margin must be at least the function's value on a dense grid of
    ``[0, V']`` and at most the grid's maximum plus the grid's error."""
    prm = FilterParams(lam=lam)
    dom = LipschitzDomain()
    T, U = 0.01, prm.u_max
    rp = dom.pos_radius + dom.speed * T + 0.5 * U * T * T  # the domain enlarged by one period's reach
    vp = dom.speed + U * T
    s = np.linspace(0.0, vp, 200_001)
    f = U * (6 * s + 2 * lam * rp) - 2 * lam * s * s
    got = float(sampled_data_margin([3.0, 0.0], [0.0, 0.0], prm, dt=T, method="bgp-cor3", domain=dom))
    sup = 0.5 * T * max(float(f.max()), 0.0)
    # Between grid points the concave f exceeds its grid maximum by at most max|f'| * step / 2.
    slack = 0.5 * T * (6 * U + 4 * lam * vp) * (s[1] - s[0]) / 2
    assert sup * (1 - TOL["sd_margin_closed_form_rel"]) <= got <= sup + slack


def _feasibility_edge(p: list[float], v: list[float], method: str, dt: float) -> float:
    """The smallest u_max (to a few ulps) at which ``method``'s tightened set meets the ball, by bisection."""
    def feasible(u_max: float) -> bool:
        return bool(sampled_data_feasible(p, v, FilterParams(u_max=u_max), dt=dt, method=method))

    lo, hi = 1e-3, 1e3
    assert not feasible(lo) and feasible(hi)
    for _ in range(200):
        mid = 0.5 * (lo + hi)
        if mid in (lo, hi):
            break
        lo, hi = (lo, mid) if feasible(mid) else (mid, hi)
    return hi


@pytest.mark.parametrize("method", ["one-step", "exact"])
def test_at_the_feasibility_edge_the_output_stays_in_the_ball(method: str) -> None:
    """Mutant: _project_kernel's ball test ``|u|^2 <= U^2 (1 + 2**-40)`` widened to ``(1 + 2**-20)``
    (a candidate up to ~2.4e-7 outside the actuation bound accepted as feasible). Where the tightened
    set just misses the ball, the mutant called the problem feasible and returned a command above U.
    At the smallest u_max that the hypothesis (H2) accepts, the output must still be in the ball (to
    the rounding of a chord end point) and meet the rows (the projection's acceptance rule)."""
    from cbfverify.sampled_data import sampled_data_constraints

    # In S2 and closing (z = 0 and 0.04, zdot < 0 at u = 0): the rows need braking, so there is an edge.
    for p, v in (([2.0, 0.0], [-0.75, 0.0]), ([2.0, 0.0], [-0.74, 0.1])):
        u_max = _feasibility_edge(p, v, method, 0.05)
        prm = FilterParams(u_max=u_max)
        assert in_second_order_set(p, v, prm, exact=True)
        u = sampled_data_filter(p, v, [5.0, 5.0], prm, dt=0.05, method=method)
        assert float(np.linalg.norm(u)) <= u_max * (1 + TOL["sd_output_norm_rel"])
        a, b = sampled_data_constraints(p, v, prm, dt=0.05, method=method)
        # The rows carry a slack of 2**-36 of their magnitudes above the exact condition; the
        # projection accepts -2**-40 of them: the residual is above -2**-40 * (|b| + |a| |u|).
        res = a @ u - b
        assert np.all(res >= -(2.0**-40) * (np.abs(b) + np.linalg.norm(a, axis=-1) * u_max))


def test_a_next_sample_outside_s2_keeps_the_filter_row_from_being_confirmed() -> None:
    """Mutant: sd_filter_claims' ``ok`` without ``k_next == 0`` (the row's statement includes "and the
    next sample in S2"). A filter that keeps h >= 0 over the period (no violation, all certified) but
    leaves S2 at the next sample must not be confirmed."""
    from cbfverify.checks.sampled_data import FilterUnderTest, sd_filter_claims
    from cbfverify.verify import CheckContext

    def toward(p: np.ndarray, v: np.ndarray, un: np.ndarray, prm: FilterParams) -> np.ndarray:
        # Full thrust at the obstacle's centre: z falls by ~2 U |d| dt over the period.
        d = np.asarray(p) - np.asarray(prm.obstacle_center)
        return -prm.u_max * d / np.linalg.norm(d, axis=1, keepdims=True)

    def where(p: np.ndarray, v: np.ndarray, prm: FilterParams) -> np.ndarray:
        # Far enough that h stays positive over one period of 0.01 s (|v| <= 3: |d| moves < 0.04),
        # with z small enough that the thrust takes it below 0.
        d = np.asarray(p) - np.asarray(prm.obstacle_center)
        h = np.sum(d * d, 1) - prm.obstacle_radius**2
        z = 2 * np.sum(d * np.asarray(v), 1) + prm.lam * h
        return (h > 0.5) & (z >= 0) & (z < 0.02)

    (c,) = sd_filter_claims(CheckContext(quick=True, seed=3), [FilterUnderTest("toward", toward, where)], n=20_000,
                            dt=0.01)
    assert c.details["hypothesis_states"] > 0 and c.details["next_not_s2"] > 0, c.details
    assert c.details["violations"] == 0 and c.details["uncertified"] == 0, c.details
    assert c.verdict != "confirmed"


@pytest.mark.parametrize(("ratio", "loose"), [(0.5, True), (0.5 + 2.0**-40, False), (0.7, False)])
def test_a_broken_margin_is_excused_only_where_halving_still_bounds_the_sampled_supremum(
        monkeypatch: pytest.MonkeyPatch, ratio: float, loose: bool) -> None:
    """Mutant: broken_margin_claims' excuse ``max_ratio <= 0.5`` widened to ``<= 0.9``. A halved margin
    bounds the sampled supremum iff the intact margin's ratio (supremum / margin) is at most 1/2; above
    that, a broken method neither check refuted is a miss (refuted at Table I), not "loose"."""
    from types import SimpleNamespace

    import cbfverify.checks.sampled_data as cs
    from cbfverify.sampled_data import CERTIFIED
    from cbfverify.verify import CheckContext

    def inter(ctx: object, filters: object, **kw: object) -> list[SimpleNamespace]:
        return [SimpleNamespace(id=f"sd-filter-{m}-broken", verdict="confirmed", details={"violations": 0})
                for m in CERTIFIED]

    def margins(ctx: object, *, margin_scale: float = 1.0, **kw: object) -> list[SimpleNamespace]:
        return [SimpleNamespace(id=f"sd-margin-sound-{m}", verdict="confirmed",
                                details={"exceeding": 0, "positive_margin_states": 10, "max_ratio": ratio})
                for m in CERTIFIED if m != "one-step"]

    monkeypatch.setattr(cs, "sd_filter_claims", inter)
    monkeypatch.setattr(cs, "margin_sound_claims", margins)
    (c,) = cs.broken_margin_claims(CheckContext(quick=True), n=100)
    half_methods = [m for m in CERTIFIED if m != "one-step"]
    assert "one-step" in c.details["missed"]  # nothing refuted its broken end-point filter
    if loose:
        assert sorted(c.details["loose"]) == sorted(half_methods)
    else:
        assert set(half_methods) <= set(c.details["missed"]) and not c.details["loose"]
    assert c.verdict == "refuted"



def test_the_margin_check_samples_the_end_of_the_period() -> None:
    """Mutant: sampled_claim's times ``linspace(T/12, T, 12)`` without the last one, ``tau = T``. The
    margins of "exact" and "z-margin" bound quantities that grow with tau and are within 1 % of tight
    at T (sampled ratio ~0.997 on these states): scaled by 0.95 they must be refuted, which needs the
    end of the period; at 11 T / 12 the quantity is only ~11/12 of its value at T, below the scaled margin."""
    from cbfverify.checks.sampled_data import margin_sound_claims
    from cbfverify.verify import CheckContext

    claims = margin_sound_claims(CheckContext(quick=True, seed=0), n=250, margin_scale=0.95,
                                 methods=["exact", "z-margin"])
    assert [c.verdict for c in claims] == ["refuted", "refuted"], [c.evidence for c in claims]


# ---- intersample ----------------------------------------------------------------------------------


def test_exact_min_sign_is_negative_when_h_leaves_zero_downwards_and_ends_below_it() -> None:
    """Mutant: exact_min_sign's end test ``h(0) < 0 or h(dt) < 0`` without ``h(dt) < 0``. From the
    boundary (h(0) = 0) straight inward, h = tau (tau - 2) is negative on all of (0, dt] with dt = 1,
    but its factors' roots (0 and 2) are outside (0, dt]: the Sturm count sees no crossing, and the
    mutant answered 0 ("touches zero") for a minimum of -1."""
    from cbfverify.intersample import exact_min_sign

    F = Fraction
    assert exact_min_sign((F(-1), F(0)), (F(1), F(0)), (F(0), F(0)), F(1), F(1)) == -1
    # The same start with the second root inside the period: -1. A touch at tau = 0 that stays out
    # (v tangent, u = |v|^2 / r toward the centre: h = tau^4 / 4): 0.
    assert exact_min_sign((F(-1), F(0)), (F(1), F(0)), (F(0), F(0)), F(1), F(3)) == -1
    assert exact_min_sign((F(-1), F(0)), (F(0), F(1)), (F(1), F(0)), F(1), F(1)) == 0


# ---- the kernel cache -----------------------------------------------------------------------------


def test_pruning_never_removes_a_key_directory_of_another_user(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    """Mutant: _prune without its owner test ``st_uid == geteuid()`` (any stale key-named directory
    removed). A directory the user does not own is never theirs to delete, however old; seen through
    a process whose uid differs from the files' (as test_cache.py fakes another user), an old key
    directory stays, while the same directory is pruned for its owner."""
    from cbfverify import _cache

    root = tmp_path / "root"
    old = root / ("a" * 32)
    old.mkdir(parents=True, mode=0o700)
    long_ago = _cache.time.time() - (_cache.PRUNE_AFTER_DAYS + 1) * 86400
    os.utime(old, (long_ago, long_ago))
    real = os.geteuid()
    with monkeypatch.context() as m:
        m.setattr(_cache.os, "geteuid", lambda: real + 4242)  # every file now belongs to someone else
        _cache._prune(root, "c" * 32)
    assert old.is_dir()
    _cache._prune(root, "c" * 32)
    assert not old.exists()


def test_a_key_directory_in_use_is_kept_by_the_next_keys_pruning(tmp_path: Path) -> None:
    """Mutant: _usable_key_dir without ``os.utime(key_dir)`` on reuse. A process that opens an existing
    key directory marks it in use; without that, a directory created long ago and used every day since
    was pruned (deleted under a running process) as soon as another key started."""
    from cbfverify import _cache

    root = tmp_path / "root"
    key, other = "a" * 32, "b" * 32
    for sub in ("numba", "c"):  # complete: reusing it creates nothing in it (which would touch it too)
        (root / key / sub).mkdir(parents=True, mode=0o700)
    root.chmod(0o700)
    (root / key).chmod(0o700)
    long_ago = _cache.time.time() - (_cache.PRUNE_AFTER_DAYS + 1) * 86400
    os.utime(root / key, (long_ago, long_ago))
    assert _cache._usable_key_dir(root, key) is None  # in use now
    assert _cache._usable_key_dir(root, other) is None  # a new key: prunes the stale ones
    assert (root / key / "numba").is_dir()


def test_a_symbolic_link_or_fifo_in_the_key_directory_is_refused(tmp_path: Path) -> None:
    """Mutant: check_file without its ``S_ISREG`` test. A symbolic link is the user's own (lstat), so
    the owner and mode tests pass it, but it can point at a pickle anyone may write; a FIFO would hang
    numba's read. Either in a key directory sends the process elsewhere."""
    from cbfverify import _cache

    key_dir = tmp_path / "key"
    key_dir.mkdir(mode=0o700)
    target = tmp_path / "elsewhere.nbi"
    target.write_bytes(b"not ours to trust")
    link = key_dir / "kernel.nbi"
    link.symlink_to(target)
    assert "not a regular file" in (_cache.check_file(link) or "")
    assert "not a regular file" in (_cache._foreign_files(key_dir) or "")
    link.unlink()
    os.mkfifo(key_dir / "kernel.nbc")
    assert "not a regular file" in (_cache._foreign_files(key_dir) or "")


def test_the_key_covers_modules_imported_only_through_another(tmp_path: Path) -> None:
    """Mutant: kernel_sources without its transitive step (only the modules a numba file imports
    directly). A kernel module that imports a helper which imports the formulas compiles those
    formulas too (issue 20: the stale-kernel bug); an edit to them must change the key."""
    from cbfverify import _cache

    pkg = tmp_path / "cbfverify"
    pkg.mkdir()
    (pkg / "__init__.py").write_text("")
    (pkg / "kern.py").write_text("import numba\nfrom cbfverify import helper\n")
    (pkg / "helper.py").write_text("from cbfverify.formulas import f\n")
    (pkg / "formulas.py").write_text("def f(x):\n    return x\n")
    (pkg / "unrelated.py").write_text("X = 1\n")
    names = {p.name for p in _cache.kernel_sources(pkg)}
    assert names == {"__init__.py", "kern.py", "helper.py", "formulas.py"}  # `from cbfverify import`: the package
    before = _cache.content_key(pkg)
    (pkg / "formulas.py").write_text("def f(x):\n    return 2 * x\n")
    assert _cache.content_key(pkg) != before


# ---- chunks and checkpoints -----------------------------------------------------------------------


def _sums(c: object) -> dict[str, object]:
    """A chunk function whose result depends on the chunk's seed (so chunks differ)."""
    from cbfverify.chunks import Chunk

    assert isinstance(c, Chunk)
    return {"sum": float(c.rng().standard_normal(c.size).sum())}


def test_a_chunk_file_copied_to_another_index_is_refused(tmp_path: Path) -> None:
    """Mutant: _Store.load's header test without ``header["index"] != chunk.index``. A file of the same
    run and size under another chunk's name (chunk 0's results copied over chunk 1's) is a valid file
    with the run's hash: without the index test it was reused as chunk 1, and the reduction counted
    chunk 0 twice."""
    from cbfverify import chunks
    from cbfverify.errors import CheckpointError

    pl = chunks.plan("audit3-index", 30, 10, 5)

    def run() -> chunks.ChunkRun:
        ex = chunks.InProcessExecutor(checkpoint=chunks.Checkpoint(tmp_path / "ck"))
        return chunks.run_chunks(_sums, pl, executor=ex, key={"k": 1})

    first = run()
    d = tmp_path / "ck" / "audit3-index"
    (d / "chunk-000001.npz").write_bytes((d / "chunk-000000.npz").read_bytes())
    with pytest.raises(CheckpointError, match="belongs to another run"):
        run()
    (d / "chunk-000001.npz").unlink()  # recomputed: the same results as the first run
    assert [r["sum"] for r in run().results] == [r["sum"] for r in first.results]


def test_a_chunk_file_whose_header_states_another_size_is_refused(tmp_path: Path) -> None:
    """Mutant: _Store.load without its size test. The body digest covers the body only: a header whose
    size was edited (body, digest, run hash and index intact) passed every other test and was reused
    for a chunk of another size."""
    import io
    import json

    from cbfverify import chunks
    from cbfverify.errors import CheckpointError

    pl = chunks.plan("audit3-size", 20, 10, 5)
    ck = chunks.Checkpoint(tmp_path / "ck")
    chunks.run_chunks(_sums, pl, executor=chunks.InProcessExecutor(checkpoint=ck), key={})
    path = tmp_path / "ck" / "audit3-size" / "chunk-000000.npz"
    with np.load(path) as z:
        meta = json.loads(str(z["__meta__"]))
    buf = io.BytesIO()
    np.savez(buf, __meta__=np.array(json.dumps({"header": {**meta["header"], "size": 9}, "body": meta["body"]})))
    path.write_bytes(buf.getvalue())
    with pytest.raises(CheckpointError, match="its header's size 9 is not the chunk's 10"):
        chunks.run_chunks(_sums, pl, executor=chunks.InProcessExecutor(checkpoint=chunks.Checkpoint(tmp_path / "ck")),
                          key={})


def test_a_plan_with_the_same_sizes_in_other_groups_is_another_run(tmp_path: Path) -> None:
    """Mutant: Checkpoint.key's plan hash over ``(start, size)`` without the chunk's group. Two plans
    whose chunks have the same starts and sizes but other groups (strata in another order) shared a
    key, and the second reused the first's chunks: group "a"'s results under group "b"."""
    from cbfverify import chunks
    from cbfverify.errors import CheckpointError

    def group(c: chunks.Chunk) -> dict[str, object]:
        return {"group": c.group}

    def run(counts: dict[str, int]) -> chunks.ChunkRun:
        ex = chunks.InProcessExecutor(checkpoint=chunks.Checkpoint(tmp_path / "ck"))
        return chunks.run_chunks(group, chunks.plan_groups("audit3-groups", counts, 5, 0), executor=ex, key={})

    assert [r["group"] for r in run({"a": 5, "b": 5}).results] == ["a", "b"]
    with pytest.raises(CheckpointError, match="written for another run"):
        run({"b": 5, "a": 5})


def test_a_partials_keywords_are_part_of_its_checkpoint_key() -> None:
    """Mutant: callable_key without a partial's keywords. Two rows that differ only in a keyword (the
    sample period of a sampled-data row, a margin method) must not share a checkpoint."""
    import functools

    from cbfverify.chunks import callable_key

    assert callable_key(functools.partial(_sums, dt=0.01)) != callable_key(functools.partial(_sums, dt=0.02))
    assert callable_key(functools.partial(_sums, dt=0.01)) == callable_key(functools.partial(_sums, dt=0.01))


def test_a_checks_chunks_of_another_format_are_refused_by_name(tmp_path: Path) -> None:
    """Mutant: Checkpoint.open without its per-check format test. The digest covers the format too, so
    such chunks were still refused, but as "written for another run": the documented refusal names the
    format and says what to do."""
    import json

    from cbfverify import chunks
    from cbfverify.errors import CheckpointError

    pl = chunks.plan("audit3-format", 10, 10, 0)
    ck = chunks.Checkpoint(tmp_path / "ck")
    chunks.run_chunks(_sums, pl, executor=chunks.InProcessExecutor(checkpoint=ck), key={})
    kfile = tmp_path / "ck" / "audit3-format" / "key.json"
    stored = json.loads(kfile.read_text())
    stored["key"]["format"] = 1
    kfile.write_text(json.dumps(stored))
    with pytest.raises(CheckpointError, match="are in checkpoint format 1"):
        chunks.run_chunks(_sums, pl, executor=chunks.InProcessExecutor(checkpoint=chunks.Checkpoint(tmp_path / "ck")),
                          key={})


def test_chunks_out_of_plan_order_are_refused() -> None:
    """Mutant: _run without its test that the indices are 0, 1, ... in plan order. The results come
    back in the order given and a checkpoint stores them by index: a reordered or gapped plan would
    reduce other chunks than the plan names."""
    from cbfverify import chunks
    from cbfverify.errors import InvalidArgument

    pl = chunks.plan("audit3-order", 20, 10, 0)
    with pytest.raises(InvalidArgument, match="chunk indices"):
        chunks.run_chunks(_sums, (pl[1], pl[0]))
    with pytest.raises(InvalidArgument, match="chunk indices"):
        chunks.run_chunks(_sums, (pl[1],))


# ---- several-obstacle Monte Carlo -----------------------------------------------------------------


def test_a_dropped_constraint_is_not_counted_as_violated() -> None:
    """Mutant: _violations without the safeguard's guard ``||A_k||^2 >= eps``. At an obstacle's centre
    its constraint is dropped (16) (``A_k = 0`` and, at rest, ``b_k = lam^2 r_k^2 > 0``: never met): a
    violation count there blamed the command for a constraint no filter applies; the other obstacle's
    is still counted."""
    from cbfverify.montecarlo.multi import _violations
    from cbfverify.multi import Obstacle

    obs = [Obstacle((0.0, 0.0), 1.0), Obstacle((5.0, 0.0), 1.0)]
    p, v = np.array([[0.0, 0.0]]), np.array([[0.0, 0.0]])  # at rest at obstacle 0's centre
    # Thrust at obstacle 1: A_1 u = -10 * 3 = -30 < b_1 = -lam^2 h_1 = -24, violated.
    viol = _violations(p, v, np.array([[3.0, 0.0]]), obs, PRM)
    assert viol.tolist() == [[False, True]]


def test_a_violated_constraint_rules_out_the_discretization_and_integrator_causes() -> None:
    """Mutant: _classify_field's ``hyp_ok`` without ``violated_steps``. The theorem's hypotheses include
    every constraint met at every sample; a collision after a violated half-plane is that violation's,
    not the sampled-data gap's (nor the integrator's)."""
    from types import SimpleNamespace

    from cbfverify.montecarlo.multi import _classify_field

    facts = {"z0_negative": False, "safeguard_steps": 0, "infeasible_steps": 0, "violated_steps": 2,
             "clipped_steps": 0, "zoh_collided": True}
    proto = SimpleNamespace(clip=False)
    assert _classify_field(facts, proto) == ("constraint-violated", ("constraint-violated",))  # type: ignore[arg-type]
    assert _classify_field({**facts, "violated_steps": 0}, proto) == ("discretization", ("discretization",))  # type: ignore[arg-type]


# ---- proofs ---------------------------------------------------------------------------------------


def test_a_counterexample_must_start_in_the_safe_set_exactly() -> None:
    """Mutant: invariance.refutes without (iii), ``h(x(0)) >= 0`` decided exactly. A start a hair inside
    the obstacle (h(0) ~ -2e-9) whose trajectory otherwise meets every test (crosses clearly, returns to
    S2) is no counterexample to Theorem IV.1; the same start a hair outside is one."""
    from cbfverify.proofs import invariance

    def cex(scale: float) -> dict[str, object]:
        return {"p": [-math.sqrt(0.99) * scale, 0.1], "v": [0.3, 0.0],
                "u_nom": {"kind": "pd", "goal": [5.0, 0.0], "kp": 1.0, "kd": 0.5},
                "params": PRM.to_dict(), "horizon": 10.0}

    inside, outside = cex(1 - 1e-9), cex(1 + 1e-9)
    assert not invariance.refutes(inside)[0]
    assert invariance.refutes(outside)[0]
