"""The numpy samplers of cbfverify.sampling: determinism, shapes, and the region of every stratum."""

from __future__ import annotations

from fractions import Fraction

import numpy as np
import pytest

from cbfverify import FilterParams, is_feasible, sampling
from cbfverify.errors import InvalidArgument
from cbfverify.model import ecbf_constraint

PRM = FilterParams()
ORIGINAL = ("box", "safe-boundary", "safeguard-threshold", "centre", "saturation-boundary",
            "activation-boundary", "huge", "tiny", "zeros")


def test_strata_order_only_grows_at_the_end() -> None:
    assert sampling.STRATA[: len(ORIGINAL)] == ORIGINAL
    assert set(sampling.STRATUM_DOCS) == set(sampling.STRATA)


@pytest.mark.parametrize("stratum", sampling.STRATA)
def test_shapes_finite_and_deterministic(stratum: str) -> None:
    a = sampling.sample(stratum, 500, np.random.default_rng(7), PRM)
    b = sampling.sample(stratum, 500, np.random.default_rng(7), PRM)
    assert len(a) == 500 and a.stacked().shape == (500, 8)
    assert np.all(np.isfinite(a.stacked()))
    assert np.array_equal(a.stacked(), b.stacked())


def test_feasibility_boundary_straddles_18() -> None:
    s = sampling.sample("feasibility-boundary", 20_000, np.random.default_rng(1), PRM)
    a, b = ecbf_constraint(s.p, s.v, PRM)
    rel = (b - PRM.u_max * np.linalg.norm(a, axis=1)) / (PRM.u_max * np.linalg.norm(a, axis=1))
    assert np.all(np.abs(rel) <= 0.11)
    frac = is_feasible(s.p, s.v, PRM).mean()
    assert 0.4 < frac < 0.6  # delta has a symmetric sign


def test_feasibility_boundary_other_params() -> None:
    prm = FilterParams(lam=0.2, u_max=7.0, obstacle_radius=0.3, obstacle_center=(2.0, -1.0))
    s = sampling.sample("feasibility-boundary", 5000, np.random.default_rng(2), prm)
    a, b = ecbf_constraint(s.p, s.v, prm)
    target = prm.u_max * np.linalg.norm(a, axis=1)
    assert np.all(np.abs(b - target) <= 0.11 * target)


@pytest.mark.parametrize(("stratum", "sign"), [("aligned", 1.0), ("anti-aligned", -1.0)])
def test_alignment(stratum: str, sign: float) -> None:
    s = sampling.sample(stratum, 5000, np.random.default_rng(3), PRM)
    d = s.p - np.asarray(PRM.obstacle_center)
    cos = np.einsum("ij,ij->i", d, s.v) / (np.linalg.norm(d, axis=1) * np.linalg.norm(s.v, axis=1))
    assert np.allclose(cos, sign, atol=1e-12)


def test_dyadic_exact() -> None:
    s = sampling.sample("dyadic", 2000, np.random.default_rng(4), PRM)
    for arr, step in zip((s.p, s.v, s.u_nom), sampling.DYADIC_STEPS, strict=True):
        k = arr / step
        assert np.array_equal(k, np.round(k)) and np.all(np.abs(k) < 128)
    # exact: the float64 b equals the rational b on every state (no rounding at all)
    a, b = ecbf_constraint(s.p, s.v, PRM)
    for i in range(200):
        dx, dy = (Fraction(float(x)) for x in s.p[i])
        vx, vy = (Fraction(float(x)) for x in s.v[i])
        exact = -(2 * (vx * vx + vy * vy) + 4 * (dx * vx + dy * vy) + (dx * dx + dy * dy - 1))
        assert Fraction(float(b[i])) == exact


def test_existing_strata_unchanged_by_extension() -> None:
    # sample() of an original stratum draws exactly what it drew before the extension
    rng = np.random.default_rng(11)
    box = sampling.sample("box", 3, rng, PRM)
    rng2 = np.random.default_rng(11)
    o = np.asarray(PRM.obstacle_center)
    p = o + rng2.uniform(-6.0, 6.0, (3, 2))
    assert np.array_equal(box.p, p)


def test_bad_arguments() -> None:
    with pytest.raises(InvalidArgument):
        sampling.sample("nowhere", 3, np.random.default_rng(0))
    with pytest.raises(InvalidArgument):
        sampling.sample("box", -1, np.random.default_rng(0))


@pytest.mark.parametrize("prm", [FilterParams(lam=1e155), FilterParams(obstacle_radius=1e155)])
def test_parameters_whose_squares_overflow_still_sample_finite_states(prm: FilterParams) -> None:
    # lam**2 on a Python float raised OverflowError (an internal error of `cbfverify check`, exit 3);
    # as numpy scalars the square is inf and sample() replaces the non-finite rows.
    for name in sampling.STRATA:
        b = sampling.sample(name, 16, np.random.default_rng(0), prm)
        assert all(np.isfinite(x).all() for x in (b.p, b.v, b.u_nom))
