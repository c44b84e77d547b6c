"""Validation and broadcasting of (..., 2) inputs: the same-shape fast path agrees with the general one."""

from __future__ import annotations

import numpy as np
import pytest

from cbfverify import safety_filter
from cbfverify._arrays import broadcast_vectors
from cbfverify.errors import InvalidShape


def _general(**named):
    # The general path, forced: one argument is a non-contiguous copy of itself.
    first = next(iter(named))
    named = dict(named)
    named[first] = np.asfortranarray(np.asarray(named[first], dtype=np.float64))
    return broadcast_vectors(check_finite=False, **named)


@pytest.mark.parametrize("shape", [(2,), (7, 2), (3, 4, 2)])
def test_fast_path_equals_general_path(rng, shape):
    p, v, u = (rng.uniform(-3, 3, shape) for _ in range(3))
    lead_fast, fast = broadcast_vectors(p=p, v=v, u_nom=u, check_finite=False)
    lead_gen, gen = _general(p=p, v=v, u_nom=u)
    assert lead_fast == lead_gen == shape[:-1]
    for a, b in zip(fast, gen, strict=True):
        assert a.shape == b.shape and a.flags.c_contiguous and np.array_equal(a, b)
        assert not a.flags.writeable  # views of the caller's data, protected as in the general path


def test_fast_path_leaves_caller_arrays_writeable(rng):
    p, v, u = (rng.uniform(-3, 3, (5, 2)) for _ in range(3))
    safety_filter(p, v, u)
    assert p.flags.writeable and v.flags.writeable and u.flags.writeable


def test_mismatched_shapes_still_broadcast_or_fail(rng):
    p = rng.uniform(-3, 3, (4, 2))
    lead, (pf, vf) = broadcast_vectors(p=p, v=[0.5, 0.5])
    assert lead == (4,) and vf.shape == (4, 2)
    with pytest.raises(InvalidShape, match="do not broadcast"):
        broadcast_vectors(p=p, v=np.zeros((3, 2)))


@pytest.mark.skipif(np.finfo(np.longdouble).max <= np.finfo(np.float64).max, reason="long double is float64 here")
def test_a_finite_long_double_beyond_float64_is_named_as_out_of_range():
    # A review: 10**4000 as a long double passed numpy's cast with a RuntimeWarning and was then
    # reported as "NaN or infinite"; now the same one-line error as an integer beyond 2**1024.
    import warnings

    from cbfverify.errors import InvalidArgument, NonFiniteInput

    big = np.array([np.longdouble(10) ** 4000, 0.0], dtype=np.longdouble)
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        with pytest.raises(InvalidArgument, match="p has an entry beyond the float64 range"):
            safety_filter(big, [1.0, 0.0], [0.0, 0.0])
        with pytest.raises(NonFiniteInput):
            safety_filter(np.array([np.longdouble("inf"), 0.0]), [1.0, 0.0], [0.0, 0.0])
        assert np.array_equal(safety_filter(np.array([1.5, 0.0], dtype=np.longdouble), [1.0, 0.0], [0.0, 0.0]),
                              safety_filter([1.5, 0.0], [1.0, 0.0], [0.0, 0.0]))
