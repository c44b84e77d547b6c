"""The model: double integrator (1), barrier h (5), its derivatives (8)-(9), the ECBF half-space (10)-(12)."""

from __future__ import annotations

import numpy as np
from numpy.typing import ArrayLike, NDArray

from cbfverify import _fallback, _kernels
from cbfverify._arrays import broadcast_vectors, require_finite
from cbfverify.params import FilterParams, resolve_params

__all__ = ["barrier", "barrier_rate", "ecbf_constraint"]

_BIG = np.finfo(np.float64).max


def _default(params: FilterParams | None) -> FilterParams:
    return resolve_params(params)


def ecbf_constraint(
    p: ArrayLike, v: ArrayLike, params: FilterParams | None = None
) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
    r"""ECBF half-space :math:`A(x) u \ge b(x)`, eqs. (10)-(12).

    .. math::
        A(x) = 2 (p - p_o)^\top, \qquad
        b(x) = -\left(2\|v\|^2 + 4\lambda (p - p_o)^\top v + \lambda^2(\|p - p_o\|^2 - r_o^2)\right)

    Parameters
    ----------
    p, v
        Positions and velocities, float arrays of shape ``(..., 2)``; leading axes broadcast.
    params
        Filter parameters; Table I defaults when omitted.

    Returns
    -------
    A : ndarray, shape ``(..., 2)``
    b : ndarray, shape ``(...)``
        The formulas evaluated in float64 in their written order; where an intermediate
        overflows, the correctly rounded exact values (:mod:`cbfverify._fallback`). A
        value beyond the float64 range is returned as the largest finite float of its sign.

    Raises
    ------
    InvalidShape
        An array whose last axis is not of length 2 (a scalar included), ragged nesting, or leading
        axes that do not broadcast.
    NonFiniteInput
        A NaN or infinite entry.
    InvalidType
        A non-real entry: a string, a boolean (``True`` is not read as 1.0), a complex number (never
        truncated to its real part), a masked array with masked entries; ``params`` not a
        :class:`~cbfverify.params.FilterParams` (or None).
    InvalidArgument
        An entry (a Python integer such as ``10**400``) beyond the float64 range.
    VerificationError
        The compiled kernel disagrees with its Python source at first use (:mod:`cbfverify._canary`):
        a miscompilation, not a bad input.
    """
    params = _default(params)
    lead, (pf, vf) = broadcast_vectors(p=p, v=v, check_finite=False)
    n = pf.shape[0]
    a = np.empty((n, 2))
    b = np.empty(n)
    flags = _kernels.flags_array(n)
    ox, oy = params.obstacle_center
    if _kernels.ecbf_batch(pf, vf, a, b, flags, params.lam, ox, oy, params.obstacle_radius):
        rows = np.flatnonzero(flags)
        require_finite(rows, p=pf, v=vf)
        for i in rows:
            a[i, 0], a[i, 1], b[i] = _fallback.ecbf_state(pf[i], vf[i], params)
    return a.reshape(*lead, 2), b.reshape(lead)[()]


def barrier(p: ArrayLike, params: FilterParams | None = None) -> NDArray[np.float64]:
    r"""Barrier :math:`h = \|p - p_o\|^2 - r_o^2`, eq. (5).

    Parameters
    ----------
    p
        Positions, shape ``(..., 2)``.
    params
        Filter parameters; Table I defaults when omitted.

    Returns
    -------
    ndarray, shape ``(...)``
        A value beyond the float64 range is clamped to the largest finite float64.

    Raises
    ------
    InvalidShape
        ``p`` whose last axis is not of length 2 (a scalar included), or ragged nesting.
    NonFiniteInput
        A NaN or infinite entry.
    InvalidType
        A non-real entry: a string, a boolean (``True`` is not read as 1.0), a complex number (never
        truncated to its real part), a masked array with masked entries; ``params`` not a
        :class:`~cbfverify.params.FilterParams` (or None).
    InvalidArgument
        An entry (a Python integer such as ``10**400``) beyond the float64 range.
    """
    params = _default(params)
    lead, (pf,) = broadcast_vectors(p=p)
    d = pf - np.asarray(params.obstacle_center)
    r = params.obstacle_radius
    with np.errstate(over="ignore", invalid="ignore", under="ignore"):
        h = np.einsum("ij,ij->i", d, d) - r * r
        # Gradual underflow (a square of a nonzero number below 2**-968 has lost bits, as the
        # kernels' _bad_square says) sends the state to the fallback too, as the contract lists it.
        lost = ((d * d < _kernels._TINY) & (d != 0)).any(axis=1) | (r * r < _kernels._TINY)
    for i in np.flatnonzero(~np.isfinite(h) | lost):
        h[i] = _fallback.barrier_state(pf[i], params)
    return h.reshape(lead)[()]


def barrier_rate(p: ArrayLike, v: ArrayLike, params: FilterParams | None = None) -> NDArray[np.float64]:
    r"""Barrier rate :math:`\dot h = 2 (p - p_o)^\top v`, eq. (8).

    Parameters
    ----------
    p, v
        Positions and velocities, shape ``(..., 2)``; leading axes broadcast.
    params
        Filter parameters; Table I defaults when omitted.

    Returns
    -------
    ndarray, shape ``(...)``
        A value beyond the float64 range is clamped to the largest finite float64.

    Raises
    ------
    InvalidShape
        An array whose last axis is not of length 2 (a scalar included), ragged nesting, or leading
        axes that do not broadcast.
    NonFiniteInput
        A NaN or infinite entry.
    InvalidType
        A non-real entry: a string, a boolean (``True`` is not read as 1.0), a complex number (never
        truncated to its real part), a masked array with masked entries; ``params`` not a
        :class:`~cbfverify.params.FilterParams` (or None).
    InvalidArgument
        An entry (a Python integer such as ``10**400``) beyond the float64 range.
    """
    params = _default(params)
    lead, (pf, vf) = broadcast_vectors(p=p, v=v)
    d = pf - np.asarray(params.obstacle_center)
    with np.errstate(over="ignore", invalid="ignore", under="ignore"):
        hd = 2.0 * np.einsum("ij,ij->i", d, vf)
        # A product of two nonzero numbers below 2**-968 has lost bits to gradual underflow: fallback.
        lost = ((np.abs(d * vf) < _kernels._TINY) & (d != 0) & (vf != 0)).any(axis=1)
    for i in np.flatnonzero(~np.isfinite(hd) | lost):
        hd[i] = _fallback.barrier_rate_state(pf[i], vf[i], params)
    return hd.reshape(lead)[()]
