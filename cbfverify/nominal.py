"""The nominal goal-seeking controller, eq. (6)."""

from __future__ import annotations

import numpy as np
from numpy.typing import ArrayLike, NDArray

from cbfverify import _fallback, _kernels
from cbfverify._arrays import broadcast_vectors, real_scalar
from cbfverify.errors import InvalidParameter, InvalidParameterType

__all__ = ["nominal_pd"]

def _gain(name: str, value: float) -> float:
    return real_scalar(name, value, error=InvalidParameter, type_error=InvalidParameterType)


def nominal_pd(
    p: ArrayLike, v: ArrayLike, goal: ArrayLike, kp: float = 1.0, kd: float = 0.5
) -> NDArray[np.float64]:
    """Decoupled PD law, eq. (6): :math:`u_{nom} = -k_p (p - p_g) - k_d v`.

    Parameters
    ----------
    p, v, goal
        Float arrays of shape ``(..., 2)``; leading axes broadcast.
    kp, kd
        Positive finite gains (Table I: 1.0 and 0.5).

    Returns
    -------
    ndarray, shape ``(..., 2)``
        Components beyond the float64 range are clamped to the largest finite float.

    Raises
    ------
    InvalidShape
        An array whose last axis is not of length 2 (a scalar included), ragged nesting, or leading
        axes that do not broadcast.
    NonFiniteInput
        A NaN or infinite entry.
    InvalidType
        A non-real entry: a string, a boolean (``True`` is not read as 1.0), a complex number (never
        truncated to its real part), a masked array with masked entries.
    InvalidArgument
        An entry (a Python integer such as ``10**400``) beyond the float64 range.
    InvalidParameter
        ``kp`` or ``kd`` not positive, not finite, or a Python integer beyond the float64 range.
    InvalidParameterType
        ``kp`` or ``kd`` not a real number (a string, a complex number, a boolean, an array): both
        an :class:`~cbfverify.errors.InvalidParameter` and an :class:`~cbfverify.errors.InvalidType`.
    VerificationError
        The compiled kernel disagrees with its Python source at first use (:mod:`cbfverify._canary`):
        a miscompilation, not a bad input.
    """
    kp = _gain("kp", kp)
    kd = _gain("kd", kd)
    lead, (pf, vf, gf) = broadcast_vectors(p=p, v=v, goal=goal)
    out = np.empty_like(pf)
    if _kernels.nominal_pd_batch(pf, vf, gf, out, kp, kd):
        for i in np.flatnonzero(~np.isfinite(out).all(axis=1)):
            out[i] = _fallback.nominal_state(pf[i], vf[i], gf[i], kp, kd)
    return out.reshape(*lead, 2)
