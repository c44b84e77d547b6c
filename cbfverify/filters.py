"""The saturate-then-project safety filter: saturation (13), safeguarded projection (14)/(16).

Two entry points compute the same numbers: :func:`safety_filter` on arrays, and
:func:`safety_filter_scalar` on six plain floats for a control loop. Both run the
compiled form of :func:`cbfverify.formulas.filter_components`, so they agree bit
for bit (``tests/test_filters.py`` checks it on every stratum of states).
"""

from __future__ import annotations

import functools
import math
import numbers
from collections.abc import Callable

import numba
import numpy as np
from numba.core.errors import NumbaTypeError
from numpy.typing import ArrayLike, NDArray

from cbfverify import _canary, _fallback, _kernels
from cbfverify._arrays import _short, broadcast_vectors, real_scalar, require_finite
from cbfverify.errors import InvalidArgument, InvalidParameter, InvalidParameterType, InvalidType, NonFiniteInput
from cbfverify.params import FilterParams, resolve_params

__all__ = ["safety_filter", "safety_filter_scalar", "saturate", "scalar_filter"]


def _check_u_max(u_max: float) -> float:
    return real_scalar("u_max", u_max, error=InvalidParameter, type_error=InvalidParameterType)


def saturate(u: ArrayLike, u_max: float) -> NDArray[np.float64]:
    r"""Saturation to the actuation ball, eq. (13).

    .. math::
        \operatorname{sat}_{U_{\max}}(u) = u \min\left(1, \frac{U_{\max}}{\|u\|_2}\right)

    Parameters
    ----------
    u
        Commands, shape ``(..., 2)``.
    u_max
        Positive finite bound :math:`U_{\max}`.

    Returns
    -------
    ndarray, shape ``(..., 2)``
        Vectors whose squared norm under- or overflows float64 are recomputed exactly
        and correctly rounded (:mod:`cbfverify._fallback`).

    Raises
    ------
    InvalidShape
        ``u`` whose last axis is not of length 2 (a scalar included), or ragged nesting.
    NonFiniteInput
        A NaN or infinite entry.
    InvalidType
        A non-real entry: a string, a boolean (``True`` is not read as 1.0), a complex number (never
        truncated to its real part), a masked array with masked entries.
    InvalidArgument
        An entry (a Python integer such as ``10**400``) beyond the float64 range.
    InvalidParameter
        ``u_max`` not positive, not finite, or a Python integer beyond the float64 range.
    InvalidParameterType
        ``u_max`` not a real number (a string, a complex number, a boolean, an array): both an
        :class:`~cbfverify.errors.InvalidParameter` and an :class:`~cbfverify.errors.InvalidType`.
    VerificationError
        The compiled kernel disagrees with its Python source at first use (:mod:`cbfverify._canary`):
        a miscompilation, not a bad input.
    """
    u_max = _check_u_max(u_max)
    lead, (uf,) = broadcast_vectors(u=u, check_finite=False)
    n = uf.shape[0]
    out = np.empty_like(uf)
    flags = _kernels.flags_array(n)
    if _kernels.saturate_batch(uf, out, flags, u_max):
        rows = np.flatnonzero(flags)
        require_finite(rows, u=uf)
        for i in rows:
            out[i] = _fallback.saturate_state(uf[i], u_max)
    return out.reshape(*lead, 2)


def safety_filter(
    p: ArrayLike, v: ArrayLike, u_nom: ArrayLike, params: FilterParams | None = None
) -> NDArray[np.float64]:
    r"""Saturate-then-project with the numerical safeguard, eqs. (13) and (16).

    .. math::
        \tilde u = \operatorname{sat}_{U_{\max}}(u_{nom}), \qquad
        u^* = \begin{cases} \tilde u, & \|A\|^2 < \epsilon \\
        \tilde u + \max\left(0, \frac{b - A\tilde u}{\|A\|^2}\right) A^\top & \text{otherwise}
        \end{cases}

    The safeguard compares the float64 value of :math:`\|A\|^2` with
    :math:`\epsilon`. The output is *not* bounded by :math:`U_{\max}` (the paper's
    Section II-F): the projection can leave the actuation ball.

    Parameters
    ----------
    p, v, u_nom
        Positions, velocities, nominal commands: shape ``(..., 2)``, broadcast.
    params
        Filter parameters; Table I defaults when omitted.

    Returns
    -------
    ndarray, shape ``(..., 2)``
        Finite for every finite input. States whose intermediates leave the float64
        range are recomputed by :mod:`cbfverify._fallback`, which returns the
        correctly rounded exact output (saturation decided by
        :math:`\|u_{nom}\|^2 > U_{\max}^2` exactly, the safeguard by the correctly
        rounded :math:`\|A\|^2 \ge \epsilon`); a result beyond the float64 range is
        clamped to the largest finite float.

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
    params = resolve_params(params)
    lead, (pf, vf, uf) = broadcast_vectors(p=p, v=v, u_nom=u_nom, check_finite=False)
    n = pf.shape[0]
    out = np.empty_like(pf)
    flags = _kernels.flags_array(n)
    ox, oy = params.obstacle_center
    if _kernels.filter_batch(
        pf, vf, uf, out, flags, params.lam, params.u_max, ox, oy, params.obstacle_radius, params.eps
    ):
        rows = np.flatnonzero(flags)
        require_finite(rows, p=pf, v=vf, u_nom=uf)
        for i in rows:
            out[i] = _fallback.filter_state(pf[i], vf[i], uf[i], params)
    return out.reshape(*lead, 2)


ScalarFilter = Callable[[float, float, float, float, float, float], tuple[float, float]]


def _zero_signs(params: FilterParams) -> tuple[float, float]:
    """The signs of the obstacle centre's components: the cache key :func:`_compiled_scalar` adds to ``params``.

    ``FilterParams`` compares by value, so ``obstacle_center=(-0.0, -0.0)`` equals ``(0.0, 0.0)``;
    the compiled constants are not equal (``px - (-0.0)`` keeps the sign of a zero ``px``, ``px - 0.0``
    does not), and a cache keyed on ``params`` alone returned the first one's kernel for both
    (``scalar_filter`` then differed from ``safety_filter`` in the sign of zeros, depending on the
    process' history). The other fields are positive (validated): no signed zero there, and
    ``eps = -0.0`` decides the safeguard as ``0.0`` does.
    """
    ox, oy = params.obstacle_center
    return math.copysign(1.0, ox), math.copysign(1.0, oy)


@functools.lru_cache(maxsize=64)
def _compiled_scalar(params: FilterParams, signs: tuple[float, float]) -> ScalarFilter:
    # The parameters become compile-time constants: six arguments instead of twelve
    # halve numba's per-call dispatch cost, and the constants fold exactly (IEEE
    # arithmetic, no fast-math), so the result equals the batch kernel's bit for bit.
    # The rare out-of-range state drops into object mode for the certified fallback
    # inside the compiled function: no Python wrapper on the common path (measured
    # ~460 ns per call against ~700 ns with one).
    lam, u_max, r, eps = params.lam, params.u_max, params.obstacle_radius, params.eps
    ox, oy = params.obstacle_center
    one = _kernels.filter_one if _kernels.needs_strict(u_max, eps) else _kernels.filter_one_moderate

    def slow(px: float, py: float, vx: float, vy: float, ux: float, uy: float) -> tuple[float, float]:
        return _slow_scalar(px, py, vx, vy, ux, uy, params)

    @numba.njit("UniTuple(float64, 2)(float64, float64, float64, float64, float64, float64)", error_model="numpy")
    def kernel(px, py, vx, vy, ux, uy):  # type: ignore[no-untyped-def]
        sx, sy, bad = one(px, py, vx, vy, ux, uy, lam, u_max, ox, oy, r, eps)
        if bad:
            with numba.objmode(sx="float64", sy="float64"):
                sx, sy = slow(px, py, vx, vy, ux, uy)
        return sx, sy

    # The canary (cbfverify._canary): the compiled function against its own Python
    # source on a fixed set of states, once per parameter set; raises VerificationError
    # if it still disagrees after recompiling.
    _canary.scalar_first_use(kernel, params)
    return kernel  # type: ignore[no-any-return]


def scalar_filter(params: FilterParams | None = None) -> ScalarFilter:
    """The scalar fast path for ``params``: a compiled function of six floats.

    Compiled once per distinct ``params`` (about a second) and cached; bind it
    outside the control loop::

        f = scalar_filter(params)
        ux, uy = f(px, py, vx, vy, unx, uny)

    The function raises :class:`~cbfverify.errors.NonFiniteInput` for NaN or infinite
    arguments and numba's ``TypeError`` for arguments that are not real numbers
    (:func:`safety_filter_scalar` turns the latter into :class:`~cbfverify.errors.InvalidType`).
    It converts its arguments as numba's dispatcher does, without a check of its own (that
    would cost about half of its call): a ``bool`` is taken as 0.0 or 1.0, which
    :func:`safety_filter_scalar` and the array functions refuse. (An argument of an array type
    numba does not know, a masked array, raises numba's ``NumbaTypeError``, not a ``TypeError``.)

    Raises
    ------
    InvalidType
        ``params`` not a :class:`~cbfverify.params.FilterParams` (or None).
    VerificationError
        The compiled function disagrees with its Python source on the canary's states
        (:mod:`cbfverify._canary`, at the first use of each parameter set): a miscompilation.
    """
    prm = resolve_params(params)
    return _compiled_scalar(prm, _zero_signs(prm))


def _slow_scalar(
    px: float, py: float, vx: float, vy: float, ux: float, uy: float, params: FilterParams
) -> tuple[float, float]:
    # Reached only for states the kernel flagged: non-finite input, or intermediates
    # outside the float64 range. Non-finite input is an error, as in the batch path.
    for name, x in (("px", px), ("py", py), ("vx", vx), ("vy", vy), ("ux", ux), ("uy", uy)):
        if not math.isfinite(x):
            raise NonFiniteInput(f"{name}={x!r} must be finite")
    return _fallback.filter_state(np.array([px, py]), np.array([vx, vy]), np.array([ux, uy]), params)


def safety_filter_scalar(
    px: float, py: float, vx: float, vy: float, ux: float, uy: float, params: FilterParams | None = None
) -> tuple[float, float]:
    """Scalar fast path of :func:`safety_filter`: plain floats in, a pair of floats out.

    Equal bit for bit to ``safety_filter([px, py], [vx, vy], [ux, uy], params)``.
    For the tightest loop, bind :func:`scalar_filter` once instead.

    Raises
    ------
    NonFiniteInput
        If an argument is NaN or infinite.
    InvalidType
        If an argument is not a real number (a string, a complex number, an array, a masked array),
        or is a boolean (a ``TypeError``; the array functions refuse booleans too); or ``params``
        is not a :class:`~cbfverify.params.FilterParams` (or None).
    InvalidArgument
        If an argument is a Python integer beyond the float64 range (as everywhere in the API).
    VerificationError
        The compiled function disagrees with its Python source at first use (:mod:`cbfverify._canary`):
        a miscompilation, not a bad input.
    """
    args = (px, py, vx, vy, ux, uy)
    names = ("px", "py", "vx", "vy", "ux", "uy")
    for name, x in zip(names, args, strict=True):
        # numba's dispatcher would take a bool as 0.0 / 1.0; the array functions refuse booleans
        # (_arrays.real_array), and so does this one (~0.2 us against the ~10 us of the call).
        if type(x) is bool or type(x) is np.bool_:
            raise InvalidType(f"{name}={x!r} is a boolean, not a real number")
    f = scalar_filter(params)
    try:
        return f(px, py, vx, vy, ux, uy)  # type: ignore[no-any-return]
    # numba's "no matching definition" (a TypeError): not six real numbers; and its NumbaTypeError
    # (not a TypeError) for an array type it cannot type at all, a masked array: without it that
    # leaked as a numba error instead of the documented InvalidType.
    except (TypeError, NumbaTypeError) as err:
        # Only after the failure (the fast path stays as it is): a huge int is a value error, not a type error.
        for name, x in zip(names, args, strict=True):
            if isinstance(x, int) and not isinstance(x, bool):
                try:
                    float(x)
                except OverflowError:
                    raise InvalidArgument(f"{name}={_short(x)} is beyond the float64 range") from None
        if all(isinstance(x, numbers.Real) and not isinstance(x, bool | np.bool_) for x in args):
            # Real numbers numba has no type for (a Fraction, say): the value each stands for,
            # rounded to float64 as the array functions round it.
            fx = [real_scalar(n, x, positive=False) for n, x in zip(names, args, strict=True)]
            return safety_filter_scalar(fx[0], fx[1], fx[2], fx[3], fx[4], fx[5], params)
        raise InvalidType(f"the scalar filter takes six real numbers, got {args!r}") from err
