"""The casadi-generated C filter: equal to the reference bit for bit, cached, and its check can fail."""

from __future__ import annotations

import numpy as np
import pytest

from cbfverify import _kernels, codegen, formulas, safety_filter
from cbfverify.errors import InvalidArgument, NonFiniteInput, SolverError
from cbfverify.params import FilterParams
from cbfverify.sampling import sample_all

pytestmark = pytest.mark.skipif(codegen.find_compiler() is None, reason="no C compiler")

OTHER = FilterParams(lam=0.7, u_max=1.5, obstacle_center=(0.3, -0.2), obstacle_radius=1.3, eps=1e-8)
# Extreme parameters switch on the kernel's underflow tests (_kernels.needs_strict), which
# the generated flag mirrors term for term.
STRICT = FilterParams(u_max=1e-300)


@pytest.fixture(scope="module")
def cache(tmp_path_factory: pytest.TempPathFactory):
    return tmp_path_factory.mktemp("cbfcache")


def _bits(a: np.ndarray) -> np.ndarray:
    return np.ascontiguousarray(a).view(np.int64)


def _runnable() -> tuple[str, ...]:
    return codegen.c_filter().runnable if codegen.find_compiler() else ()


RUNNABLE = _runnable()


@pytest.mark.parametrize("variant", RUNNABLE)
@pytest.mark.parametrize("params", [FilterParams(), OTHER, STRICT], ids=["table-I", "other", "strict"])
def test_c_equals_reference_bitwise_on_every_stratum(cache, params, variant, rng):
    # Every batch loop this CPU can run (the baseline one everywhere; AVX2 and
    # AVX-512 ones where supported) gives the reference's bits.
    cf = codegen.c_filter(params, directory=cache, variant=variant)
    assert cf.variant == variant
    for name, b in sample_all(400, rng, params).items():
        ref = safety_filter(b.p, b.v, b.u_nom, params)
        got = cf(b.p, b.v, b.u_nom)
        assert np.array_equal(_bits(ref), _bits(got)), name


def test_compare_with_reference_reports_equality(cache, rng):
    cmp = codegen.compare_with_reference(codegen.c_filter(directory=cache), rng, per_stratum=200)
    assert cmp.equal and cmp.mismatches == 0 and cmp.first is None
    assert cmp.states == 200 * len(cmp.per_stratum)


def _broken_ecbf(dx, dy, vx, vy, lam, r):
    # eq. (12) with the sign of the lambda^2 term flipped: the bug the check must catch.
    ax, ay = 2 * dx, 2 * dy
    b = -(2 * (vx * vx + vy * vy) + 4 * lam * (dx * vx + dy * vy) - lam * lam * (dx * dx + dy * dy - r * r))
    return ax, ay, b


def test_broken_c_filter_is_detected(cache, rng):
    bad = codegen.c_filter(directory=cache, ecbf=_broken_ecbf)
    cmp = codegen.compare_with_reference(bad, rng, per_stratum=200)
    assert not cmp.equal
    assert cmp.mismatches > 100
    assert cmp.first is not None and cmp.max_abs_diff > 0
    assert cmp.recheck(bad)  # the stored counterexample still reproduces


def test_cache_is_reused_and_keyed(tmp_path, monkeypatch):
    first = codegen.c_filter(directory=tmp_path)
    assert first.compiled and first.library.is_file()

    def no_compile(*args, **kwargs):
        raise AssertionError("compiled again although the library is cached")

    monkeypatch.setattr(codegen, "_compile", no_compile)
    second = codegen.c_filter(directory=tmp_path)
    assert not second.compiled and second.library == first.library and second.key == first.key
    # Other parameters are other source, hence another key.
    assert codegen.c_source(OTHER) != codegen.c_source(FilterParams())


def test_default_cache_dir_follows_xdg(tmp_path, monkeypatch):
    monkeypatch.setenv("XDG_CACHE_HOME", str(tmp_path))
    assert codegen.cache_dir() == tmp_path / "cbfverify"
    monkeypatch.setenv("XDG_CACHE_HOME", "")
    assert codegen.cache_dir().parts[-2:] == (".cache", "cbfverify")


def test_no_compiler_raises_clear_error(monkeypatch):
    monkeypatch.setattr(codegen, "find_compiler", lambda: None)
    with pytest.raises(codegen.CompilerUnavailable, match="no C compiler"):
        codegen.c_filter()


def test_compile_failure_is_a_solver_error(tmp_path):
    with pytest.raises(SolverError, match="failed"):
        codegen._compile("this is not C;", codegen.find_compiler(), tmp_path / "x.so")


def test_flags_exclude_fast_math_and_contraction():
    assert "-ffast-math" not in codegen.CFLAGS
    assert "-ffp-contract=off" in codegen.CFLAGS


def test_source_comes_from_casadi_and_the_formulas():
    src = codegen.c_source()
    assert "casadi" in src and "cbfverify_filter_batch" in src
    # casadi's own evaluation of the same expression graph agrees with the reference.
    fn = codegen.casadi_filter()
    p, v, u = [1.5, -0.3], [-1.0, 0.4], [-3.0, 2.5]
    u_ca, bad = fn(p, v, u, codegen.parameter_vector())
    assert float(bad) == 0.0
    assert np.array_equal(np.asarray(u_ca).ravel(), safety_filter(p, v, u))
    assert codegen.casadi_filter(ecbf=formulas.ecbf_coefficients).name() == "cbfverify_filter"


def test_signed_zeros_match_bitwise(cache, rng):
    # -0.0 in every input component (sample_all draws +0.0 only): the selects must keep the sign of zero.
    params = FilterParams()
    cf = codegen.c_filter(params, directory=cache)
    base = rng.uniform(-3, 3, (512, 6))
    mask = rng.random((512, 6)) < 0.5
    base[mask] = -0.0
    base[rng.random((512, 6)) < 0.2] = 0.0
    p, v, u = base[:, 0:2], base[:, 2:4], base[:, 4:6]
    assert np.array_equal(_bits(safety_filter(p, v, u, params)), _bits(cf(p, v, u)))


CHUNK = codegen._CHUNK


@pytest.mark.parametrize("variant", RUNNABLE)
@pytest.mark.parametrize("n", [0, 1, 2, 3, 5, 9, CHUNK - 1, CHUNK, CHUNK + 1, 3 * CHUNK + 5])
def test_batch_lengths_and_chunk_edges(cache, rng, n, variant):
    # The C loop runs in chunks of _CHUNK states, vectorised two at a time: every
    # remainder, and a flagged (out-of-range) state on each side of a chunk
    # boundary, must give the reference's bits and flags.
    params = FilterParams()
    cf = codegen.c_filter(params, directory=cache, variant=variant)
    p = rng.uniform(-4, 4, (n, 2))
    v = rng.uniform(-2, 2, (n, 2))
    u = rng.uniform(-5, 5, (n, 2))
    huge = [i for i in (0, CHUNK - 1, CHUNK, n - 1) if 0 <= i < n]
    p[huge] = 1e200  # squares overflow: the kernel's flag, so the 256-bit fallback
    out = np.empty_like(p)
    flags = np.zeros(n, dtype=np.bool_)
    count = cf.raw(p, v, u, out, flags)
    assert count == len(set(huge)) == int(flags.sum())
    assert sorted(np.flatnonzero(flags)) == sorted(set(huge))
    assert np.array_equal(_bits(cf(p, v, u)), _bits(safety_filter(p, v, u, params)))


@pytest.mark.parametrize("bad", [np.nan, np.inf, -np.inf])
@pytest.mark.parametrize("arg", [0, 1, 2])
def test_non_finite_input_is_rejected(cache, rng, bad, arg):
    cf = codegen.c_filter(directory=cache)
    xs = [rng.uniform(-3, 3, (300, 2)) for _ in range(3)]
    xs[arg][257, arg % 2] = bad
    with pytest.raises(NonFiniteInput, match=("p", "v", "u_nom")[arg]):
        cf(*xs)
    with pytest.raises(NonFiniteInput):
        safety_filter(*xs)


def test_default_variant_is_the_last_runnable_and_unknown_ones_are_refused(cache):
    cf = codegen.c_filter(directory=cache)
    assert cf.runnable[0] == "baseline" and cf.variant == cf.runnable[-1]
    assert set(cf.runnable) <= set(codegen.VARIANTS)
    with pytest.raises(InvalidArgument, match="variant must be one of"):
        codegen.c_filter(directory=cache, variant="sse9")


def test_every_variant_is_in_the_source():
    src = codegen.c_source()
    for symbol in ("cbfverify_filter_batch(", "cbfverify_filter_batch_avx2(", "cbfverify_filter_batch_avx512(",
                   "cbfverify_cpu_supports("):
        assert symbol in src


def test_a_library_its_self_check_refuses_refutes_the_codegen_row_instead_of_an_error(tmp_path, monkeypatch):
    # A review: at u_max = 1 casadi rewrote u_x * (1 / m) as u_x / m (one rounding where the reference
    # has two), c_filter's self-check refused the library, and `verify --check latency --u-max 1`
    # ended with a toolkit error and no row at all (its timing row lost too). The parameters are now
    # an input of the casadi function (the next test); a refusal of the self-check, forced here,
    # still refutes the row instead of raising.
    from cbfverify.checks import latency
    from cbfverify.errors import VerificationError
    from cbfverify.verify import CheckContext

    monkeypatch.setenv("XDG_CACHE_HOME", str(tmp_path))
    monkeypatch.setattr(codegen, "_self_check", lambda dll, lib, prm: "state 0: C [0.0, 0.0], reference [1.0, 0.0]")
    prm = FilterParams(u_max=1.0)
    with pytest.raises(VerificationError, match="disagrees with the reference"):
        codegen.c_filter(prm, directory=tmp_path)
    row = latency._codegen_claim(CheckContext(seed=1, quick=True, params=prm))
    assert row.verdict == "refuted" and "self-check" in row.evidence and row.counterexample is not None


# Parameters at which casadi's folding of a constant operand was not IEEE-exact (a review): u_max = 1
# (u_x * (1 / m) into u_x / m), a centre component -0.0 (p_x - (-0.0) into p_x), and the two with
# lam = r = 1 (products by 1 folded away).
FOLDING = (FilterParams(u_max=1.0), FilterParams(obstacle_center=(-0.0, 0.0)),
           FilterParams(obstacle_center=(0.0, -0.0)),
           FilterParams(obstacle_center=(-0.0, -0.0), u_max=1.0, lam=1.0, obstacle_radius=1.0))


@pytest.mark.parametrize("params", FOLDING, ids=["u_max=1", "centre=(-0,0)", "centre=(0,-0)", "all"])
def test_parameters_casadi_used_to_fold_give_the_reference_bit_for_bit(cache, rng, params):
    # Every stratum (signed zeros included) on every variant this CPU runs; the self-check refused
    # the first two before the parameters became the casadi function's input.
    for variant in RUNNABLE:
        cf = codegen.c_filter(params, directory=cache, variant=variant)
        cmp = codegen.compare_with_reference(cf, rng, per_stratum=300)
        assert cmp.equal, (variant, cmp.first)
    fn = codegen.casadi_filter(params)
    p, v, u = [-0.0, 3.0], [-0.0, 0.0], [-0.0, -0.0]
    u_ca, _bad = fn(p, v, u, codegen.parameter_vector(params))
    ref = safety_filter(p, v, u, params)
    assert np.array_equal(np.asarray(u_ca).ravel().view(np.int64), ref.view(np.int64))


def test_codegen_row_confirms_every_variant_and_refutes_a_broken_filter(monkeypatch, tmp_path):
    from cbfverify.checks import latency
    from cbfverify.verify import CheckContext

    ctx = CheckContext(seed=1, quick=True)
    good = latency._codegen_claim(ctx)
    assert good.verdict == "confirmed"
    assert set(good.details["per_variant_mismatches"]) == set(RUNNABLE)
    real = codegen.c_filter
    # The same row on a filter generated with the sign of (12)'s lambda^2 term flipped.
    monkeypatch.setattr(codegen, "c_filter", lambda params=None, **kw: real(params, ecbf=_broken_ecbf,
                                                                             directory=tmp_path, **kw))
    bad = latency._codegen_claim(ctx)
    assert bad.verdict == "refuted" and bad.counterexample is not None
    assert bad.counterexample["variant"] in RUNNABLE
    assert bad.recheck is not None and bad.recheck(bad)


@pytest.mark.parametrize("variant", RUNNABLE)
def test_centre_at_huge_speed_equals_reference_bitwise(cache, rng, variant):
    # Issue 14 item 5: near the centre at huge speed (Table I: p ~ (1.9e-5, 0), v ~ (1.1e151, 0))
    # the multiplier overflows to -inf; the C loop must clip it to 0 as the kernel does, not turn
    # it into NaN and take the fallback (one ulp away). The whole class, not only that state.
    cf = codegen.c_filter(directory=cache, variant=variant)
    for params in (FilterParams(), OTHER):
        b = codegen.extra_strata(2000, rng, params)["centre-huge-speed"]
        p = np.vstack([b.p, [[1.9e-5, 0.0]]])
        v = np.vstack([b.v, [[1.1e151, 0.0]]])
        u = np.vstack([b.u_nom, [[1.0, 1.0]]])
        cfp = cf if params == FilterParams() else codegen.c_filter(params, directory=cache, variant=variant)
        out, flags = np.empty_like(p), np.zeros(len(p), dtype=np.bool_)
        cfp.raw(p, v, u, out, flags)
        ref_out, ref_flags = np.empty_like(p), np.zeros(len(p), dtype=np.bool_)
        ox, oy = params.obstacle_center
        _kernels.filter_batch(p, v, u, ref_out, ref_flags, params.lam, params.u_max, ox, oy,
                              params.obstacle_radius, params.eps)
        assert np.array_equal(flags, ref_flags)  # the same flagging rule
        assert np.array_equal(_bits(cfp(p, v, u)), _bits(safety_filter(p, v, u, params)))
        assert (~flags).sum() > len(p) // 2  # most of the class is not flagged: the clip path is exercised


def test_compare_with_reference_covers_the_extra_strata(cache, rng):
    cmp = codegen.compare_with_reference(codegen.c_filter(directory=cache), rng, per_stratum=100)
    assert set(codegen.EXTRA_STRATA) <= set(cmp.per_stratum) and cmp.equal
