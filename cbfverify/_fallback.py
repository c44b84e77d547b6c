r"""Certified recomputation of the rare states that float64 cannot carry.

A kernel flags a state when an intermediate overflowed, became NaN, or lost bits
to gradual underflow. Such a state is recomputed here, and the value returned is
the **correctly rounded** (round to nearest, ties to even) float64 of the exact
output of the same formulas (:mod:`cbfverify.formulas`) on the float inputs taken
as exact rationals. A result beyond the float64 range is returned as the largest
finite float64 of its sign (the public functions promise a finite output for
every finite input).

"Exact" is defined at the three places where the filter branches:

* **Saturation (13)** saturates iff :math:`\|u_{nom}\|^2 > U_{\max}^2`, decided in
  rational arithmetic.
* **The safeguard (16)** projects iff :math:`\mathrm{RN}(\|A\|^2) \ge \epsilon`, with
  :math:`A = 2(p - p_o)` exact and RN the rounding of the exact :math:`\|A\|^2` to
  float64 (gradual underflow, overflow to :math:`+\infty`): the float64 value of
  :math:`\|A\|^2` that the contract compares with ``eps``, computed without any
  intermediate rounding.
* **The clip of the multiplier** :math:`\max(0, (b - A\tilde u)/\|A\|^2)` of (14)
  is decided by the exact sign of :math:`b - A\tilde u` (an algebraic number; see
  :func:`_sign_b_minus`).

How: every quantity except the saturation factor :math:`U_{\max}/\|u\|` is a
rational function of the inputs and is computed in exact rationals (python-flint's
``fmpq``, which makes the fallback faster than the 256-bit one it replaced:
``benchmarks/bench_fallback.py``).
Where the saturation factor is irrational (:math:`\|u\|^2` is not the square of a
rational), each output has the form :math:`P + Q/\sqrt{n}` with rationals
:math:`P, Q, n`; it is evaluated in python-flint's ball arithmetic (``arb``) at
increasing precision until both ends of the ball round to the same float64
(Ziv's strategy). Rounding is monotone, so every point of the ball, the exact
value among them, rounds to that float. The loop terminates: for :math:`Q \ne 0`
the value is irrational, hence neither a float64 nor a midpoint between two, so a
narrow enough ball always rounds to one float; for :math:`Q = 0` it is rational and
rounded directly. The rounding of a rational is CPython's ``int / int``, which is
correctly rounded (subnormal range included) and raises ``OverflowError`` exactly
when the rounded value would be infinite.

The public signatures (``filter_state(p, v, u, params)`` and the others) are those
of the earlier fixed-precision fallback: the numba scalar path and the generated-C
path call them unchanged.
"""

from __future__ import annotations

import math
from fractions import Fraction
from typing import Any

import flint
import numpy as np

from cbfverify import formulas
from cbfverify.params import FilterParams

__all__ = [
    "barrier_state",
    "barrier_rate_state",
    "ecbf_state",
    "filter_state",
    "nominal_state",
    "round_nearest",
    "round_sum_rsqrt",
    "saturate_state",
]

_BIG = 1.7976931348623157e308
# Ziv's loop: the first precision, in bits, and the cap. 128 bits resolve the rounding
# of almost every state at once; each retry doubles. The cap is far beyond any input's
# need (the cancellation in P + Q/sqrt(n) is bounded by the bit sizes of P, Q, n, at most
# a few thousand bits for float64 inputs) and exists only so that a bug cannot loop forever.
_PREC0 = 128
_PREC_MAX = 1 << 20

Q = flint.fmpq
Rational = Fraction | int | Any  # Fraction, int or flint.fmpq


def _ratio(q: Rational) -> tuple[int, int]:
    if isinstance(q, Q):
        return int(q.p), int(q.q)
    f = Fraction(q)
    return f.numerator, f.denominator


def _q(x: float) -> Any:
    """The float ``x`` as an exact ``fmpq``."""
    n, d = float(x).as_integer_ratio()
    return Q(n, d)


def round_nearest(q: Rational) -> float:
    """``q`` rounded to the nearest float64 (ties to even), beyond the range: the largest finite of its sign."""
    n, d = _ratio(q)
    try:
        # int / int true division is correctly rounded in CPython (Objects/longobject.c,
        # long_true_divide), subnormals included; it raises where the result rounds to inf.
        return n / d
    except OverflowError:
        return _BIG if n > 0 else -_BIG


def _is_square(q: Any) -> Any | None:
    """The nonnegative rational square root of ``q >= 0``, or None when it is irrational."""
    n, d = _ratio(q)
    rn, rd = math.isqrt(n), math.isqrt(d)
    if rn * rn == n and rd * rd == d:
        return Q(rn, rd)
    return None


def _arb_ends(x: Any) -> tuple[Any, Any]:
    """The ball ``x`` as exact rational endpoints ``(mid - rad, mid + rad)``."""
    def dyadic(m: Any, e: Any) -> Any:
        e = int(e)
        return Q(int(m) << e) if e >= 0 else Q(int(m), 1 << -e)

    mid = dyadic(*x.mid().man_exp())
    rad = dyadic(*x.rad().man_exp())
    return mid - rad, mid + rad


def round_sum_rsqrt(p: Rational, q: Rational, n: Rational) -> float:
    r"""The correctly rounded float64 of :math:`P + Q/\sqrt{n}` (``n > 0``), beyond the range clamped.

    Exact rationals in (``Fraction``, ``int`` or ``fmpq``), one float out. Rational cases
    (``Q = 0``, or ``n`` a rational square) are rounded directly; otherwise Ziv's
    strategy on ``arb`` balls (see the module docstring for why it terminates).
    """
    p, q, n = (x if isinstance(x, Q) else Q(*_ratio(x)) for x in (p, q, n))
    if q == 0:
        return round_nearest(p)
    root = _is_square(n)
    if root is not None:
        return round_nearest(p + q / root)
    prec = _PREC0
    while prec <= _PREC_MAX:
        with flint.ctx.workprec(prec):
            x = flint.arb(p) + flint.arb(q) * flint.arb(n).rsqrt()
        if x.is_finite():
            lo, hi = _arb_ends(x)
            r_lo, r_hi = round_nearest(lo), round_nearest(hi)
            if r_lo == r_hi and math.copysign(1.0, r_lo) == math.copysign(1.0, r_hi):
                return r_lo
        prec *= 2
    raise ArithmeticError(f"Ziv's loop did not resolve P + Q/sqrt(n) at {_PREC_MAX} bits: P={p}, Q={q}, n={n}")


def _sign(x: Any) -> int:
    return (x > 0) - (x < 0)


def _sign_b_minus(b: Any, c: Any, u_max: Any, n2: Any) -> int:
    r"""Exact sign of :math:`b - U_{\max} c/\sqrt{n_2}` (``n_2 > 0``, ``U_max > 0``).

    Equal to the sign of :math:`X - Y` with :math:`X = b\sqrt{n_2}`, :math:`Y = U_{\max} c`:
    decided from the signs of X and Y, and where they agree by comparing
    :math:`X^2 = b^2 n_2` with :math:`Y^2` — all rational.
    """
    sx, y = _sign(b), u_max * c
    sy = _sign(y)
    if sx == 0:
        return -sy
    if sy == 0 or sx != sy:
        return sx
    x2, y2 = b * b * n2, y * y
    if x2 == y2:
        return 0
    return sx if x2 > y2 else -sx


def _inputs(*xs: Any) -> list[Any]:
    return [_q(x) for x in xs]


def _ecbf_exact(px: Any, py: Any, vx: Any, vy: Any, params: FilterParams) -> tuple[Any, Any, Any]:
    ox, oy, lam, r = _inputs(params.obstacle_center[0], params.obstacle_center[1], params.lam,
                             params.obstacle_radius)
    ax, ay, b = formulas.ecbf_coefficients(px - ox, py - oy, vx, vy, lam, r)
    return ax, ay, b


def filter_state(p: np.ndarray, v: np.ndarray, u: np.ndarray, params: FilterParams) -> tuple[float, float]:
    r"""Saturate-then-project (13), (16) of one state, correctly rounded from the exact value.

    The branches are decided exactly as the module docstring defines. With
    :math:`s = U_{\max}/\|u\|` (saturating) the output is :math:`s u` where the
    multiplier is clipped or the safeguard fires, and otherwise

    .. math::
        u^* = s u + \frac{b - s\,A u}{\|A\|^2} A^\top
            = \frac{b}{\|A\|^2} A^\top + s\left(u - \frac{A u}{\|A\|^2} A^\top\right),

    each component of the form :math:`P + Q/\sqrt{\|u\|^2}` (:func:`round_sum_rsqrt`).
    """
    px, py, vx, vy, ux, uy = _inputs(p[0], p[1], v[0], v[1], u[0], u[1])
    (u_max,) = _inputs(params.u_max)
    ax, ay, b = _ecbf_exact(px, py, vx, vy, params)
    a2 = ax * ax + ay * ay
    # round_nearest clamps an overflowing ||A||^2 to the largest float, which is >= eps as
    # +inf would be: the clamp never changes the safeguard's decision.
    guarded = round_nearest(a2) >= params.eps
    n2 = ux * ux + uy * uy
    if not n2 > u_max * u_max:  # no saturation: u~ = u_nom, everything rational
        if guarded:
            mu = (b - (ax * ux + ay * uy)) / a2
            if mu > 0:
                return round_nearest(ux + mu * ax), round_nearest(uy + mu * ay)
        return float(u[0]), float(u[1])
    # Saturating: u~ = u_max u / sqrt(n2) = u * (u_max / sqrt(n2)).
    if guarded:
        c = ax * ux + ay * uy
        if _sign_b_minus(b, c, u_max, n2) > 0:
            kx, ky = ax / a2, ay / a2
            return (round_sum_rsqrt(b * kx, u_max * (ux - c * kx), n2),
                    round_sum_rsqrt(b * ky, u_max * (uy - c * ky), n2))
    return round_sum_rsqrt(0, u_max * ux, n2), round_sum_rsqrt(0, u_max * uy, n2)


def saturate_state(u: np.ndarray, u_max: float) -> tuple[float, float]:
    """Saturation (13) of one vector, correctly rounded; saturates iff ``||u||^2 > u_max^2`` exactly."""
    ux, uy, um = _inputs(u[0], u[1], u_max)
    n2 = ux * ux + uy * uy
    if not n2 > um * um:
        return float(u[0]), float(u[1])
    return round_sum_rsqrt(0, um * ux, n2), round_sum_rsqrt(0, um * uy, n2)


def ecbf_state(p: np.ndarray, v: np.ndarray, params: FilterParams) -> tuple[float, float, float]:
    """ECBF coefficients (11)-(12) of one state: each the correctly rounded exact value."""
    px, py, vx, vy = _inputs(p[0], p[1], v[0], v[1])
    ax, ay, b = _ecbf_exact(px, py, vx, vy, params)
    return round_nearest(ax), round_nearest(ay), round_nearest(b)


def barrier_state(p: np.ndarray, params: FilterParams) -> float:
    """Barrier (5) of one position, correctly rounded."""
    px, py, ox, oy, r = _inputs(p[0], p[1], params.obstacle_center[0], params.obstacle_center[1],
                                params.obstacle_radius)
    return round_nearest((px - ox) ** 2 + (py - oy) ** 2 - r * r)


def barrier_rate_state(p: np.ndarray, v: np.ndarray, params: FilterParams) -> float:
    """Barrier rate (8) of one state, correctly rounded."""
    px, py, vx, vy, ox, oy = _inputs(p[0], p[1], v[0], v[1], params.obstacle_center[0], params.obstacle_center[1])
    return round_nearest(2 * ((px - ox) * vx + (py - oy) * vy))


def nominal_state(p: np.ndarray, v: np.ndarray, g: np.ndarray, kp: float, kd: float) -> tuple[float, float]:
    """Nominal PD law (6) of one state, correctly rounded."""
    px, py, vx, vy, gx, gy, kp_, kd_ = _inputs(p[0], p[1], v[0], v[1], g[0], g[1], kp, kd)
    ux, uy = formulas.nominal_pd_components(px, py, vx, vy, gx, gy, kp_, kd_)
    return round_nearest(ux), round_nearest(uy)
