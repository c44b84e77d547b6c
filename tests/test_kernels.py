"""The compiled kernels compute exactly what cbfverify.formulas computes in plain Python."""

from __future__ import annotations

import math

import numpy as np
import pytest

import cbfverify as cv
from cbfverify import formulas
from cbfverify.sampling import STRATA, sample

P = cv.FilterParams()


@pytest.mark.parametrize("stratum", STRATA)
def test_batch_kernel_equals_python_formulas_bit_for_bit(stratum: str) -> None:
    b = sample(stratum, 400, np.random.default_rng(8), P)
    out = cv.safety_filter(b.p, b.v, b.u_nom, P)
    from cbfverify import _kernels

    for i in range(len(b)):
        px, py = b.p[i]
        vx, vy = b.v[i]
        ux, uy = b.u_nom[i]
        sx, sy, bad = _kernels.filter_one(px, py, vx, vy, ux, uy, P.lam, P.u_max, *P.obstacle_center,
                                          P.obstacle_radius, P.eps)
        if bad:
            continue  # fallback states are checked against the oracle in test_reference_check
        ref = formulas.filter_components(float(px), float(py), float(vx), float(vy), float(ux), float(uy),
                                         math.sqrt(ux * ux + uy * uy), P.lam, P.u_max, *P.obstacle_center,
                                         P.obstacle_radius, P.eps)
        assert np.array([float(x) for x in ref]).view(np.int64).tolist() == out[i].view(np.int64).tolist()
        assert [sx, sy] == out[i].tolist()


def test_moderate_states_never_take_the_fallback() -> None:
    from cbfverify import _kernels

    b = sample("box", 100_000, np.random.default_rng(9), P)
    out = np.empty_like(b.p)
    flags = _kernels.flags_array(len(b))
    assert _kernels.filter_batch(b.p, b.v, b.u_nom, out, flags, P.lam, P.u_max, 0.0, 0.0, 1.0, P.eps) == 0


def test_out_of_range_states_take_the_fallback() -> None:
    from cbfverify import _kernels

    p = np.array([[1e200, 0.0], [1e-200, 0.0], [0.0, 0.0]])
    v = np.array([[1e200, 1.0], [0.0, 0.0], [0.0, 0.0]])
    u = np.array([[0.0, 0.0], [1e-170, 0.0], [1e300, 1e300]])
    out, flags = np.empty_like(p), _kernels.flags_array(3)
    # Strict kernel (extreme parameters): overflow, an underflowed square, everything.
    n = _kernels._filter_batch_strict(p, v, u, out, flags, P.lam, P.u_max, 0.0, 0.0, 1.0, P.eps)
    assert n == 3 and flags.tolist() == [True, True, True]
    # Moderate kernel (Table I): overflow only; the underflowed state is exact on the fast path.
    n = _kernels._filter_batch_moderate(p, v, u, out, flags, P.lam, P.u_max, 0.0, 0.0, 1.0, P.eps)
    assert n == 2 and flags.tolist() == [True, False, True]
    assert out[1].tolist() == [1e-170, 0.0]  # safeguard: |A|^2 < eps, the unsaturated command passes
    assert not _kernels.needs_strict(P.u_max, P.eps)
    assert _kernels.needs_strict(1e-300, P.eps) and _kernels.needs_strict(P.u_max, 1e-300)


def test_each_batch_entry_point_runs_its_canary_once() -> None:
    from cbfverify import _canary, _kernels

    cv.safety_filter([1.0, 2.0], [0.0, 0.0], [0.0, 0.0])
    cv.ecbf_constraint([1.0, 2.0], [0.0, 0.0])
    cv.is_feasible([1.0, 2.0], [0.0, 0.0])
    cv.saturate([3.0, 4.0], 2.0)
    status = _canary.status()
    for name in ("filter_batch(moderate)", "ecbf_batch", "feasibility_batch", "saturate_batch"):
        assert status[name] in ("passed", "recompiled") and name not in _kernels._PENDING
