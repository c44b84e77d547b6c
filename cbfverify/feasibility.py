"""Proposition II.4: when the ECBF half-space meets the actuation ball, test (18)."""

from __future__ import annotations

from fractions import Fraction

import numpy as np
from numpy.typing import ArrayLike, NDArray

from cbfverify import _kernels, formulas
from cbfverify._arrays import broadcast_vectors, require_finite
from cbfverify.params import FilterParams, resolve_params

__all__ = ["feasibility_exact", "is_feasible"]


def feasibility_exact(p: tuple[float, float], v: tuple[float, float], params: FilterParams) -> bool:
    r"""Test (18) for one state in exact rational arithmetic.

    The float inputs are exact rationals; :math:`b` is a polynomial in them, so
    :math:`b \le U_{\max}\|A\|` is decided without rounding as
    :math:`b \le 0 \;\lor\; b^2 \le U_{\max}^2 \|A\|^2`.
    """
    F = Fraction
    ox, oy = params.obstacle_center
    dx = F(p[0]) - F(ox)
    dy = F(p[1]) - F(oy)
    ax, ay, b = formulas.ecbf_coefficients(dx, dy, F(v[0]), F(v[1]), F(params.lam), F(params.obstacle_radius))
    return b <= 0 or b * b <= F(params.u_max) ** 2 * (ax * ax + ay * ay)


def is_feasible(p: ArrayLike, v: ArrayLike, params: FilterParams | None = None) -> NDArray[np.bool_]:
    r"""Whether the joint feasible set of (17) is nonempty, by test (18): :math:`b(x) \le U_{\max}\|A(x)\|`.

    The decision is exact for the given float inputs: the float64 margin
    :math:`U_{\max}\|A\| - b` decides every state where it exceeds a rigorous
    bound on its rounding error (see :func:`cbfverify._kernels.feasibility_batch`);
    the rest are decided in rational arithmetic by :func:`feasibility_exact`.

    At :math:`A = 0`, outside the proposition's hypothesis, (18) reads
    :math:`b \le 0`, which is again exactly the condition for the half-space
    :math:`\{u : 0 \ge b\}` to be nonempty; the test is used there unchanged.

    Parameters
    ----------
    p, v
        Shape ``(..., 2)``; leading axes broadcast.
    params
        Filter parameters; Table I defaults when omitted.

    Returns
    -------
    ndarray of bool, shape ``(...)``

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
    lead, (pf, vf) = broadcast_vectors(p=p, v=v, check_finite=False)
    n = pf.shape[0]
    out = np.empty(n, dtype=np.bool_)
    flags = _kernels.flags_array(n)
    ox, oy = params.obstacle_center
    if _kernels.feasibility_batch(pf, vf, out, flags, params.lam, params.u_max, ox, oy, params.obstacle_radius):
        rows = np.flatnonzero(flags)
        require_finite(rows, p=pf, v=vf)
        for i in rows:
            out[i] = feasibility_exact((pf[i, 0], pf[i, 1]), (vf[i, 0], vf[i, 1]), params)
    return out.reshape(lead)[()]
