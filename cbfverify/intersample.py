r"""How far the barrier dips between two samples: exact, rigorous and integrated minima.

Under a zero-order hold the input ``u`` is constant over a sample period, and the
double integrator (1) moves on a parabola,

.. math::
    p(\tau) = p + v\tau + \tfrac12 u\tau^2, \qquad v(\tau) = v + u\tau,

so the barrier (5) along the intersample trajectory is the quartic

.. math::
    h(\tau) = \|d + v\tau + \tfrac12 u\tau^2\|^2 - r_o^2, \qquad d = p - p_o,

whose derivative is twice the cubic

.. math::
    g(\tau) = \tfrac12 h'(\tau) = d\cdot v + (\|v\|^2 + d\cdot u)\tau + \tfrac32 (v\cdot u)\tau^2
              + \tfrac12\|u\|^2\tau^3 .

The minimum over :math:`[0, \Delta t]` is attained at an endpoint or at a real root
of :math:`g` in :math:`(0, \Delta t)`. This module computes it three ways:

* :func:`min_h`: the minimum in float64, a few ulps of the scale of h from the truth;
* :func:`enclose_min_h`: a rigorous enclosure ``lo <= min <= hi`` for every float64 input;
* :func:`integrate_min_h`: adaptive integration of a user-supplied right-hand side
  (scipy ``solve_ivp``), for dynamics other than the double integrator;

and uses them for the closed loop's per-step discretization gap (Remark IV.2,
:func:`discretization_gap`) and for the paper's explicit-Euler step against the
exact zero-order hold (:func:`euler_step_error`).

Conventions: arrays with last axis 2 broadcast over their leading axes (as
:func:`cbfverify.safety_filter`); ``dt`` is a positive finite scalar; times ``tau``
are returned in ``[0, dt]``.
"""

from __future__ import annotations

import math
import numbers
from collections.abc import Callable
from fractions import Fraction
from typing import Any, NamedTuple

import flint
import mpmath
import numba
import numpy as np
from numpy.typing import ArrayLike, NDArray

from cbfverify import _canary, _kernels
from cbfverify._arrays import broadcast_vectors, real_scalar
from cbfverify.errors import InvalidArgument, InvalidShape, InvalidType, NonFiniteInput, SolverError
from cbfverify.params import FilterParams, resolve_params

__all__ = [
    "DiscretizationGap",
    "EulerStepError",
    "discretization_gap",
    "enclose_min_h",
    "euler_step_error",
    "exact_min_sign",
    "h_scale",
    "double_integrator",
    "integrate_min_h",
    "intersample_report",
    "min_h",
]

FloatArray = NDArray[np.float64]

_BIG = 1.7976931348623157e308
_U = 2.0**-53  # unit roundoff of binary64, round to nearest
#: Per-term relative error factor of the enclosure (see :func:`enclose_min_h`):
#: every quantity is evaluated with at most 12 roundings on any path (gamma_12 < 13u),
#: its running-error magnitude with as many again; 32u covers both with room.
_G = 32.0 * _U
#: Absolute allowance for gradual underflow in the scaled problem (all inputs <= 2 in
#: magnitude there): at most ~60 products each losing <= 2**-1075, amplified by
#: factors <= 2**40 at most, is far below 2**-1000.
_UF = 2.0**-1000
#: Outward widening of a computed interval length b - a (one rounding, <= u relative).
_WIDEN = 1.0 + 2.0**-50
#: The enclosure's branch and bound stops refining an interval whose lower bound is
#: within this fraction of the scale of h of the best upper bound (then width <~ 1e-9).
_TOL_REL = 2.0**-32
_MAX_DEPTH = 48
#: Below this scale of h (where h is computed: scaled or not), terms of h may have
#: been lost to underflow; min_h and enclose_min_h then use the exact path.
_SCALE_MIN = 2.0**-960
_STACK = 128


# ---- scalar formulas, written once (compiled by numba; run on Fraction by the exact path) ----


def _qlow(a0: Any, a1: Any, a2: Any, sl: Any, sr: Any, s: Any, g: Any) -> Any:
    """Lower bound of ``a0 + a1 s + a2 s^2`` (``a2 >= 0``) over ``s in [sl, sr]``.

    The minimum is at an endpoint, or at the vertex ``-a1/(2 a2)`` when it lies in
    the interval. The vertex test is widened by ``s/10^6``: a computed vertex has
    relative error ~3u, so a vertex truly inside is never judged outside (and one
    judged inside wrongly only lowers the bound: the global minimum is a valid
    lower bound). ``g`` times the magnitudes bounds the rounding of the evaluation.
    """
    ql = a0 + sl * (a1 + sl * a2)
    qr = a0 + sr * (a1 + sr * a2)
    m = min(ql, qr)
    mag = abs(a0) + abs(a1) * s + a2 * s * s
    if a2 > 0:
        sv = -a1 / (2 * a2)
        tolv = s / 1000000
        if sl - tolv <= sv and sv <= sr + tolv:
            qv = a0 - a1 * a1 / (4 * a2)
            m = min(m, qv)
            mag = mag + abs(a1 * sv)
    return m - g * mag


def _h_upper(dx: Any, dy: Any, vx: Any, vy: Any, ux: Any, uy: Any, rr: Any, c: Any, g: Any, uf: Any
             ) -> tuple[Any, Any, Any]:
    """``(hi, e0, scale)``: an upper bound on h(c), the computed h(c), and its error scale.

    ``e0`` is h at the (exactly representable) time ``c``; its rounding error is at
    most ``g * scale + uf`` (running-error magnitude ``scale``, evaluated on absolute values).
    """
    qx = dx + c * (vx + (c * ux) / 2)
    qy = dy + c * (vy + (c * uy) / 2)
    ax = abs(dx) + c * (abs(vx) + (c * abs(ux)) / 2)
    ay = abs(dy) + c * (abs(vy) + (c * abs(uy)) / 2)
    e0 = qx * qx + qy * qy - rr
    scale = ax * ax + ay * ay + rr
    err = g * scale + uf
    hi = e0 + err
    hi = hi + g * abs(hi) + uf
    return hi, e0, scale


def _taylor_lower(dx: Any, dy: Any, vx: Any, vy: Any, ux: Any, uy: Any, rr: Any,
                  a: Any, b: Any, c: Any, g: Any, uf: Any, widen: Any) -> Any:
    r"""Rigorous lower bound of h over ``[a, b]`` from its exact Taylor expansion at ``c``.

    With :math:`q = d + vc + uc^2/2` and :math:`w = v + uc`, for every ``s``

    .. math::
        h(c + s) = e_0 + e_1 s + s^2 (e_2 + e_3 s + e_4 s^2),\quad
        e_0 = \|q\|^2 - r^2,\ e_1 = 2 q\cdot w,\ e_2 = \|w\|^2 + q\cdot u,\
        e_3 = w\cdot u,\ e_4 = \|u\|^2/4 .

    Over ``s in [sl, sr]`` (``|s| <= S``): :math:`e_1 s \ge \min(e_1 s_l, e_1 s_r)` and
    :math:`s^2 Q(s) \ge S^2 \min(0, \min Q)`. Each computed coefficient carries the
    error bound ``g * (its absolute-value program) + uf``. Where ``c`` is an endpoint,
    a second bound certifies monotonicity: if :math:`h'` keeps one sign on the interval
    (``h'(c+s) = e_1 + s (2e_2 + 3e_3 s + 4e_4 s^2)``, bounded the same way), the
    minimum is h at the lower end, and the bound is :math:`e_0` less its error.
    """
    hx = (c * ux) / 2
    hy = (c * uy) / 2
    qx = dx + c * (vx + hx)
    qy = dy + c * (vy + hy)
    wx = vx + c * ux
    wy = vy + c * uy
    aux = abs(ux)
    auy = abs(uy)
    qax = abs(dx) + c * (abs(vx) + (c * aux) / 2)
    qay = abs(dy) + c * (abs(vy) + (c * auy) / 2)
    wax = abs(vx) + c * aux
    way = abs(vy) + c * auy
    e0 = qx * qx + qy * qy - rr
    e1 = 2 * (qx * wx + qy * wy)
    e2 = wx * wx + wy * wy + qx * ux + qy * uy
    e3 = wx * ux + wy * uy
    e4 = (ux * ux + uy * uy) / 4
    E0 = g * (qax * qax + qay * qay + rr) + uf
    E1 = g * (2 * (qax * wax + qay * way)) + uf
    E2 = g * (wax * wax + way * way + qax * aux + qay * auy) + uf
    E3 = g * (wax * aux + way * auy) + uf
    E4 = g * e4 + uf
    sl = (a - c) * widen
    sr = (b - c) * widen
    s = max(-sl, sr)
    s2 = s * s
    t1 = min(e1 * sl, e1 * sr) - E1 * s
    qm = _qlow(e2, e3, e4, sl, sr, s, g) - (E2 + E3 * s + E4 * s2)
    t2 = min(qm, 0 * qm) * s2
    low = e0 - E0 + t1 + t2
    low = low - g * (abs(e0) + E0 + abs(t1) + abs(t2)) - uf
    base = e0 - E0
    base = base - g * (abs(e0) + E0) - uf
    if c == a and sr > 0:
        rm = _qlow(2 * e2, 3 * e3, 4 * e4, sl, sr, s, g) - (2 * E2 + 3 * E3 * s + 4 * E4 * s2)
        t3 = s * min(rm, 0 * rm)
        lowd = e1 - E1 + t3
        lowd = lowd - g * (abs(e1) + E1 + abs(t3)) - uf
        if lowd >= 0:
            low = max(low, base)
    elif c == b and sl < 0:
        rm = _qlow(2 * e2, 3 * e3, 4 * e4, sl, sr, s, g) - (2 * E2 + 3 * E3 * s + 4 * E4 * s2)
        t3 = s * max(-rm, 0 * rm)
        highd = e1 + E1 + t3
        highd = highd + g * (abs(e1) + E1 + abs(t3)) + uf
        if highd <= 0:
            low = max(low, base)
    return low


# ---- compiled kernels ------------------------------------------------------------------------

# Compiled with the device of cbfverify._kernels._jit (callees rebound to their compiled
# twins), so that the plain functions above stay numba-free and usable on exact numbers.
_jit = _kernels._jit

_qlow_nb = _jit(_qlow)
_h_upper_nb = _jit(_h_upper)
_taylor_lower_nb = _jit(_taylor_lower, _qlow=_qlow_nb)


@numba.njit(cache=True, error_model="numpy")
def _expo(x, fb, ib):  # type: ignore[no-untyped-def]
    # Unbiased exponent field of x (-1023 for zero and subnormals): a bit view through a
    # one-element buffer, ~50x faster than math.frexp in numba.
    fb[0] = x
    return ((ib[0] >> 52) & 0x7FF) - 1023


@numba.njit(cache=True, error_model="numpy")
def _pow2(k, fb, ib):  # type: ignore[no-untyped-def]
    # 2.0**k for -1022 <= k <= 1023, built from its bits.
    ib[0] = (k + 1023) << 52
    return fb[0]


@numba.njit(cache=True, error_model="numpy")
def _scl(x, k, fb, ib):  # type: ignore[no-untyped-def]
    # x * 2**k in (at most) two exact-power multiplications; |k| <= 2044. Rounds only
    # where the result leaves the normal range (then the caller's round trip fails).
    if -1022 <= k <= 1023:
        return x * _pow2(k, fb, ib)
    k1 = k // 2
    return (x * _pow2(k1, fb, ib)) * _pow2(k - k1, fb, ib)


@numba.njit(cache=True, error_model="numpy")
def _scl_exact(x, k, fb, ib):  # type: ignore[no-untyped-def]
    # (x * 2**k, exact?): exact iff scaling back restores x.
    y = _scl(x, k, fb, ib)
    return y, _scl(y, -k, fb, ib) == x


@numba.njit(cache=True, error_model="numpy")
def _scale_state(dx, dy, vx, vy, ux, uy, r, dt, fb, ib):  # type: ignore[no-untyped-def]
    """Rescale time and space by powers of two so that dt in [1, 2) and max |.| in [1, 2).

    Power-of-two scaling is exact unless a value leaves the normal range; each scaled
    value is checked by scaling back. Returns ``ok`` and the scaled state, ``kt``
    (``tau' = tau 2**kt``) and ``m`` (``h' = h 2**(2m)``).
    """
    e = _expo(dt, fb, ib)
    kt = -e
    ok = (e > -1023) & (e < 1024) & (abs(kt) <= 1000)
    if not ok:
        return False, dx, dy, vx, vy, ux, uy, r, dt, 0, 0
    dts = _scl(dt, kt, fb, ib)
    vxs, o1 = _scl_exact(vx, -kt, fb, ib)
    vys, o2 = _scl_exact(vy, -kt, fb, ib)
    uxs, o3 = _scl_exact(ux, -2 * kt, fb, ib)
    uys, o4 = _scl_exact(uy, -2 * kt, fb, ib)
    mx = max(max(max(abs(dx), abs(dy)), max(abs(vxs), abs(vys))), max(max(abs(uxs), abs(uys)), r))
    es = _expo(mx, fb, ib)
    ok = o1 & o2 & o3 & o4 & (mx <= _BIG) & (es > -1023)
    if not ok:
        return False, dx, dy, vx, vy, ux, uy, r, dt, kt, 0
    m = -es
    sdx, q1 = _scl_exact(dx, m, fb, ib)
    sdy, q2 = _scl_exact(dy, m, fb, ib)
    svx, q3 = _scl_exact(vxs, m, fb, ib)
    svy, q4 = _scl_exact(vys, m, fb, ib)
    sux, q5 = _scl_exact(uxs, m, fb, ib)
    suy, q6 = _scl_exact(uys, m, fb, ib)
    sr, q7 = _scl_exact(r, m, fb, ib)
    ok = q1 & q2 & q3 & q4 & q5 & q6 & q7
    return ok, sdx, sdy, svx, svy, sux, suy, sr, dts, kt, m


@numba.njit(cache=True, error_model="numpy")
def _g(c0, c1, c2, c3, t):  # type: ignore[no-untyped-def]
    return ((c3 * t + c2) * t + c1) * t + c0


@numba.njit(cache=True, error_model="numpy")
def _gp(c1, c2, c3, t):  # type: ignore[no-untyped-def]
    return (3.0 * c3 * t + 2.0 * c2) * t + c1


@numba.njit(cache=True, error_model="numpy")
def _root(c0, c1, c2, c3, lo, hi, glo, ghi, tolx):  # type: ignore[no-untyped-def]
    """Root of the cubic g in (lo, hi), given g(lo) < 0 < g(hi): Newton, safeguarded by bisection.

    As ``rtsafe`` (Numerical Recipes, sec. 9.4): a Newton step is taken when it stays
    in the bracket and at least halves the previous step, otherwise a bisection step
    (the geometric mean where ``hi > 16 lo > 0``, an exponential search ``hi 2**-k``,
    k = 1, 2, 4, ... where ``lo = 0``, so that a root many orders of magnitude below the
    bracket's length is reached in a few dozen steps). It stops
    once a Newton step or the bracket is below ``max(tolx, 2**-40 |x|)`` (``tolx`` =
    the smallest subnormal: a purely relative test, since a root far below dt matters
    as much as any), followed by one polishing step. At a simple root Newton is
    quadratic, so the result is accurate to about an ulp; at a multiple root h is flat
    to third order there, so its value is still accurate to rounding level.
    """
    x = lo - glo * (hi - lo) / (ghi - glo)
    if not (lo < x < hi):
        x = 0.5 * (lo + hi)
    dxold = hi - lo
    zstep = 1
    for _ in range(300):
        gx = _g(c0, c1, c2, c3, x)
        if gx == 0.0:
            return x
        if gx < 0.0:
            lo = x
        else:
            hi = x
        xn = x - gx / _gp(c1, c2, c3, x)
        newton = (lo < xn < hi) and abs(xn - x) <= 0.5 * dxold
        if not newton:
            if lo == 0.0 and zstep < 1024:  # exponential search toward 0: hi/2, /4, /16, /256, ...
                xn = hi * 0.5**zstep  # rare branch: the power is exact (zstep <= 512)
                zstep *= 2
            elif lo > 0.0 and hi > 16.0 * lo:
                xn = math.sqrt(lo) * math.sqrt(hi)
            else:
                xn = 0.5 * (lo + hi)
        step = abs(xn - x)
        dxold = step
        x = xn
        # A small Newton step means convergence; a small bisection step does not (the
        # iterate may merely sit near the new midpoint), only a small bracket does.
        # Relative to x (2**-40; the polishing step then squares it): a root near 0 of a
        # strongly curved h needs relative accuracy, whatever dt is.
        tol = max(tolx, abs(x) * 9.094947017729282e-13)
        if (newton and step <= tol) or hi - lo <= tol or not (lo < x < hi):
            gx = _g(c0, c1, c2, c3, x)
            xn = x - gx / _gp(c1, c2, c3, x)
            if lo <= xn <= hi:
                x = xn
            break
    return x


@numba.njit(cache=True, error_model="numpy")
def _candidates(dx, dy, vx, vy, ux, uy, dt, out):  # type: ignore[no-untyped-def]
    """Candidate times in [0, dt] into ``out``; returns ``(count, breakpoints)``.

    ``out[:breakpoints]`` are the sorted breakpoints, ``out[breakpoints:count]`` the roots.

    Breakpoints (0, dt, the critical points and the inflection point of g) cut
    [0, dt] into pieces where g is monotone and of one convexity; each piece on
    which g rises through zero holds one local minimum of h, whose root is appended.
    """
    c0 = dx * vx + dy * vy
    c1 = vx * vx + vy * vy + dx * ux + dy * uy
    c2 = 1.5 * (vx * ux + vy * uy)
    c3 = 0.5 * (ux * ux + uy * uy)
    out[0] = 0.0
    out[1] = dt
    # Common case (small dt): g' = c1 + 2 c2 t + 3 c3 t^2 >= c1 - 2|c2| dt >= 0 on [0, dt],
    # so g is monotone and [0, dt] is the only piece (no square root, no sort).
    if c1 - 2.0 * abs(c2) * dt >= 0.0:
        g1 = _g(c0, c1, c2, c3, dt)
        if c0 < 0.0 and g1 > 0.0:
            out[2] = _root(c0, c1, c2, c3, 0.0, dt, c0, g1, 5e-324)
            return 3, 2
        return 2, 2
    n = 2
    # critical points of g: roots of 3 c3 t^2 + 2 c2 t + c1 (stable quadratic formula)
    qa = 3.0 * c3
    qb = 2.0 * c2
    if qa != 0.0:
        disc = qb * qb - 4.0 * qa * c1
        if disc >= 0.0:
            sq = math.sqrt(disc)
            qq = -0.5 * (qb + sq) if qb >= 0.0 else -0.5 * (qb - sq)
            if qq != 0.0:
                t1 = qq / qa
                t2 = c1 / qq
                if 0.0 < t1 < dt:
                    out[n] = t1
                    n += 1
                if 0.0 < t2 < dt:
                    out[n] = t2
                    n += 1
        ti = -c2 / qa
        if 0.0 < ti < dt:
            out[n] = ti
            n += 1
    elif qb != 0.0:
        t1 = -c1 / qb
        if 0.0 < t1 < dt:
            out[n] = t1
            n += 1
    # insertion sort (at most 5 entries)
    for i in range(1, n):
        key = out[i]
        j = i - 1
        while j >= 0 and out[j] > key:
            out[j + 1] = out[j]
            j -= 1
        out[j + 1] = key
    nb = n
    ga = c0
    for i in range(nb - 1):
        a = out[i]
        b = out[i + 1]
        gb = _g(c0, c1, c2, c3, b)
        if ga < 0.0 and gb > 0.0:
            out[n] = _root(c0, c1, c2, c3, a, b, ga, gb, 5e-324)
            n += 1
        elif ga < 0.0 and gb == 0.0:
            # g vanishes at the breakpoint itself (a multiple root rounds to exactly 0):
            # the breakpoint is the root.
            out[n] = b
            n += 1
        ga = gb
    return n, nb


@numba.njit(cache=True, error_model="numpy")
def _min_scaled(dx, dy, vx, vy, ux, uy, r, dt, buf):  # type: ignore[no-untyped-def]
    n, nb = _candidates(dx, dy, vx, vy, ux, uy, dt, buf)
    rr = r * r
    best = np.inf
    tb = 0.0
    # h at 0, dt and the roots of h' only: breakpoints are never minima of h unless
    # they are roots, and then they appear among the roots.
    for j in range(n - nb + 2):
        t = buf[0] if j == 0 else (buf[nb - 1] if j == 1 else buf[nb + j - 2])
        qx = dx + t * (vx + (t * ux) * 0.5)
        qy = dy + t * (vy + (t * uy) * 0.5)
        hv = qx * qx + qy * qy - rr
        if hv < best or (hv == best and t < tb):
            best = hv
            tb = t
    ax = abs(dx) + tb * (abs(vx) + (tb * abs(ux)) * 0.5)
    ay = abs(dy) + tb * (abs(vy) + (tb * abs(uy)) * 0.5)
    return best, tb, ax * ax + ay * ay + rr


@numba.njit(cache=True, error_model="numpy")
def _min_batch(p, v, u, h_out, t_out, flags, ox, oy, r, dt):  # type: ignore[no-untyped-def]
    buf = np.empty(8)
    fb = np.empty(1)
    ib = fb.view(np.int64)
    count = 0
    for i in range(p.shape[0]):
        dx = p[i, 0] - ox
        dy = p[i, 1] - oy
        vx = v[i, 0]
        vy = v[i, 1]
        ux = u[i, 0]
        uy = u[i, 1]
        # Fast path, no rescaling: where every term of p(tau) - p_o over the period and
        # r_o lie within 2**+-250, h cannot overflow and underflow is far below the
        # rounding of h (2**-1074 against u * 2**-500); the tolerances are relative to dt.
        # The cubic g's critical points need more: its discriminant (2 c2)^2 - 12 c3 c1 has
        # terms up to 21 K^2, K = mg^2 / dt^3 (|v| <= mg/dt, |u| <= mg/dt^2), which the two
        # bounds above leave free up to 2**1360: it overflowed for d = -2**160, u = 2**290,
        # dt = 2**-39 (K = 2**541), the critical points became 0 and -inf, the root of g
        # was never bracketed and min_h returned h(0), 1e42 times the true dip. With
        # K in [2**-256, 2**256] the terms stay below 2**517, and a term of relative size
        # 2**-212 (u**4) or more stays above 2**-724, far from the subnormals (smaller ones
        # move g's critical points by far less than h's rounding). Otherwise: rescale.
        mg = max(max(max(abs(dx), abs(dy)), (abs(vx) + abs(vy)) * dt), max((abs(ux) + abs(uy)) * (dt * dt), r))
        fast = (mg >= 5.527147875260445e-76) & (mg <= 1.8092513943330656e75) & (dt >= 8.673617379884035e-19) \
            & (dt <= 1.152921504606847e18)
        if fast:
            kd = mg * (mg / (dt * (dt * dt)))  # dt^3 in [2**-180, 2**180], mg^2/dt^3 <= 2**680: no overflow
            fast = (kd >= 8.636168555094445e-78) & (kd <= 1.157920892373162e77)
        if fast:
            ok = True
            sdx = sdy = svx = svy = sux = suy = sr = sdt = 0.0
            kt = m = 0
        else:
            ok, sdx, sdy, svx, svy, sux, suy, sr, sdt, kt, m = _scale_state(
                dx, dy, vx, vy, ux, uy, r, dt, fb, ib)
        if not ok:
            flags[i] = True
            count += 1
            h_out[i] = 0.0
            t_out[i] = 0.0
            continue
        # A scale of h below 2**-960 where it is computed means terms of h may have lost
        # bits to underflow (e.g. r^2 of a tiny radius): such states take the exact path.
        if fast:
            h_out[i], t_out[i], sc = _min_scaled(dx, dy, vx, vy, ux, uy, r, dt, buf)
            flags[i] = not (sc >= _SCALE_MIN)
            count += flags[i]
            continue
        hv, tv, sc = _min_scaled(sdx, sdy, svx, svy, sux, suy, sr, sdt, buf)
        h_out[i] = _scl(hv, -2 * m, fb, ib)
        t_out[i] = min(_scl(tv, -kt, fb, ib), dt)
        flags[i] = not ((abs(h_out[i]) <= _BIG) & (sc >= _SCALE_MIN))
        count += flags[i]
    return count


@numba.njit(cache=True, error_model="numpy")
def _enclose_scaled(dx, dy, vx, vy, ux, uy, r, dt, buf, sa, sb, sd, g, uf):  # type: ignore[no-untyped-def]
    """Branch and bound over [0, dt] with :func:`_taylor_lower`; returns (lo, hi).

    ``g`` and ``uf`` are the rounding allowances (``_G``, ``_UF``); the tests pass 0
    to build a deliberately unsound enclosure that ignores rounding.
    """
    rr = r * r
    n, _ = _candidates(dx, dy, vx, vy, ux, uy, dt, buf)
    # sort all candidates (roots were appended after the sorted breakpoints)
    for i in range(1, n):
        key = buf[i]
        j = i - 1
        while j >= 0 and buf[j] > key:
            buf[j + 1] = buf[j]
            j -= 1
        buf[j + 1] = key
    hi = np.inf
    best = 0.0
    best_e0 = np.inf
    scale = 0.0
    for i in range(n):
        hu, e0, sc = _h_upper_nb(dx, dy, vx, vy, ux, uy, rr, buf[i], g, uf)
        if hu < hi:
            hi = hu
        if e0 < best_e0:
            best_e0 = e0
            best = buf[i]
            scale = sc
    if not (scale >= _SCALE_MIN):
        return -np.inf, np.nan  # the caller sends the state to the exact path
    tol = _TOL_REL * scale
    # First try: one expansion at the best candidate over the whole period. It succeeds
    # whenever h stays above its tangent there, e.g. a unique, well-separated minimum.
    low = _taylor_lower_nb(dx, dy, vx, vy, ux, uy, rr, 0.0, dt, best, g, uf, _WIDEN)
    if low >= hi - tol:
        return low, hi
    lo = np.inf
    sp = 0
    for i in range(n - 1):
        if buf[i + 1] > buf[i]:
            sa[sp] = buf[i]
            sb[sp] = buf[i + 1]
            sd[sp] = 0
            sp += 1
    it = 0
    while sp > 0:
        sp -= 1
        a = sa[sp]
        b = sb[sp]
        dep = sd[sp]
        it += 1
        ha = _h_upper_nb(dx, dy, vx, vy, ux, uy, rr, a, g, uf)[1]
        hb = _h_upper_nb(dx, dy, vx, vy, ux, uy, rr, b, g, uf)[1]
        c = a if ha <= hb else b
        low = _taylor_lower_nb(dx, dy, vx, vy, ux, uy, rr, a, b, c, g, uf, _WIDEN)
        m = 0.5 * (a + b)
        if a > 0.0 and b > 16.0 * a:
            # Geometric split: a minimum at a far below the interval's length (a root near
            # 0 with a long period) is reached in log(log(b/a)) splits, not log(b/a).
            m = math.sqrt(a) * math.sqrt(b)
        if low >= hi - tol or dep >= _MAX_DEPTH or it > 4000 or sp + 2 > _STACK or not (a < m < b):
            if low < lo:
                lo = low
            continue
        hm = _h_upper_nb(dx, dy, vx, vy, ux, uy, rr, m, g, uf)[0]
        if hm < hi:
            hi = hm
        sa[sp] = a
        sb[sp] = m
        sd[sp] = dep + 1
        sp += 1
        sa[sp] = m
        sb[sp] = b
        sd[sp] = dep + 1
        sp += 1
    return lo, hi


@numba.njit(cache=True, error_model="numpy")
def _unscale_down(x, k, fb, ib):  # type: ignore[no-untyped-def]
    # x * 2**k rounded down: one float outward where the scaling was inexact
    # (underflow), the largest float where it overflowed upward.
    y, ok = _scl_exact(x, k, fb, ib)
    if not ok:
        # Two steps: a two-multiplication scaling can round twice (each < 1 ulp).
        y = np.nextafter(np.nextafter(y, -np.inf), -np.inf)
    return y


@numba.njit(cache=True, error_model="numpy")
def _unscale_up(x, k, fb, ib):  # type: ignore[no-untyped-def]
    y, ok = _scl_exact(x, k, fb, ib)
    if not ok:
        y = np.nextafter(np.nextafter(y, np.inf), np.inf)
    return y


@numba.njit(cache=True, error_model="numpy")
def _enclose_batch(p, v, u, lo_out, hi_out, flags, ox, oy, r, dt, g, uf):  # type: ignore[no-untyped-def]
    buf = np.empty(8)
    sa = np.empty(_STACK)
    sb = np.empty(_STACK)
    sd = np.empty(_STACK, dtype=np.int64)
    fb = np.empty(1)
    ib = fb.view(np.int64)
    count = 0
    for i in range(p.shape[0]):
        # The rounding of p - p_o (one, relative to |p - p_o|, since p and p_o are exact
        # inputs) is one of the <= 12 roundings counted on each path by _G.
        dx = p[i, 0] - ox
        dy = p[i, 1] - oy
        ok, sdx, sdy, svx, svy, sux, suy, sr, sdt, kt, m = _scale_state(
            dx, dy, v[i, 0], v[i, 1], u[i, 0], u[i, 1], r, dt, fb, ib)
        if not ok:
            flags[i] = True
            count += 1
            lo_out[i] = -np.inf
            hi_out[i] = np.inf
            continue
        lo, hi = _enclose_scaled(sdx, sdy, svx, svy, sux, suy, sr, sdt, buf, sa, sb, sd, g, uf)
        if hi != hi:  # scale of h below _SCALE_MIN: sound but needlessly wide here
            flags[i] = True
            count += 1
            continue
        lo_out[i] = _unscale_down(lo, -2 * m, fb, ib)
        hi_out[i] = _unscale_up(hi, -2 * m, fb, ib)
        flags[i] = False
    return count


# ---- exact path (Fractions) for states the kernels flag -------------------------------------


def _exact_candidates(d: tuple[Fraction, Fraction], v: tuple[Fraction, Fraction], u: tuple[Fraction, Fraction],
                      dt: Fraction) -> list[Fraction]:
    """Rational times in [0, dt]: the breakpoints and roots of g, located at 60 digits (mpmath)."""
    dx, dy = d
    vx, vy = v
    ux, uy = u
    c0 = dx * vx + dy * vy
    c1 = vx * vx + vy * vy + dx * ux + dy * uy
    c2 = Fraction(3, 2) * (vx * ux + vy * uy)
    c3 = Fraction(1, 2) * (ux * ux + uy * uy)
    pts = {Fraction(0), dt}
    # Working precision from the data, not fixed: a root located to 50 digits moves the
    # trajectory by |v| tau 1e-50, which is far more than r_o where the motion per period
    # dwarfs the obstacle (|v| dt ~ 1e252 against r_o ~ 1e181: min_h once returned +BIG for
    # a true -2.9e362). The bits of the cubic's coefficients bound the spread of magnitudes
    # that can cancel; 128 more leave the root's error far below every term of h.
    prec = 128 + max(q.numerator.bit_length() + q.denominator.bit_length() for q in (c0, c1, c2, c3, dt))
    with mpmath.workprec(prec):
        def mp(q: Fraction) -> Any:
            return mpmath.mpf(q.numerator) / q.denominator

        a0, a1, a2, a3, T = mp(c0), mp(c1), mp(c2), mp(c3), mp(dt)

        def g(t: Any) -> Any:
            return ((a3 * t + a2) * t + a1) * t + a0

        # Breakpoints: the critical points of g (stable quadratic formula) and its
        # inflection point; between them g is monotone, and each piece on which g changes
        # sign holds exactly one root, located by Newton steps safeguarded by bisection
        # (geometric where the bracket spans orders of magnitude: roots of 1e-150 next to
        # others of 1e+150 are found as surely as any).
        cuts = [mpmath.mpf(0), T]
        qa, qb, qc = 3 * a3, 2 * a2, a1
        if qa != 0:
            disc = qb * qb - 4 * qa * qc
            if disc >= 0:
                sq = mpmath.sqrt(disc)
                qq = -(qb + sq) / 2 if qb >= 0 else -(qb - sq) / 2
                if qq != 0:
                    cuts += [qq / qa, qc / qq]
            cuts.append(-a2 / (3 * a3))
        elif qb != 0:
            cuts.append(-qc / qb)
        cuts = sorted(t for t in set(cuts) if 0 <= t <= T)
        roots = []
        for a, b in zip(cuts, cuts[1:], strict=False):
            ga, gb = g(a), g(b)
            if ga == 0 or gb == 0 or (ga < 0) == (gb < 0):
                continue
            lo, hi = (a, b) if ga < 0 else (b, a)
            t = (a + b) / 2
            dxold = b - a
            zstep = 1
            for _ in range(600):
                gt = g(t)
                if gt == 0:
                    break
                if gt < 0:
                    lo = t
                else:
                    hi = t
                left, right = min(lo, hi), max(lo, hi)
                gp = (3 * a3 * t + 2 * a2) * t + a1
                tn = t - gt / gp if gp != 0 else t
                # rtsafe: Newton when it stays inside and at least halves the previous step
                if not (left < tn < right) or abs(tn - t) > dxold / 2:
                    if left == 0:  # exponential search toward 0: right / 2, / 4, / 16, / 256, ...
                        tn = right / mpmath.mpf(2) ** zstep
                        zstep *= 2
                    elif right > 16 * left:
                        tn = mpmath.sqrt(left) * mpmath.sqrt(right)
                    else:
                        tn = (left + right) / 2
                done = abs(tn - t) <= abs(tn) * mpmath.mpf(2) ** (32 - prec)
                dxold = abs(tn - t)
                t = tn
                if done:
                    break
            roots.append(t)
        for t in cuts + roots:
            if 0 < t < T:
                # The binary value exactly: the expansion point then sits within
                # 2**(32 - prec) relative of the root, so one Taylor bound closes the enclosure.
                man, exp = t.man_exp
                pts.add(Fraction(int(man)) * Fraction(2) ** int(exp))
    return sorted(q for q in pts if 0 <= q <= dt)


def _exact_min(d: tuple[Fraction, Fraction], v: tuple[Fraction, Fraction], u: tuple[Fraction, Fraction],
               r: Fraction, dt: Fraction, tol_rel: Fraction, tol_abs: Fraction | None = None
               ) -> tuple[Fraction, Fraction, Fraction]:
    """``(lo, hi, tau)`` in exact rational arithmetic: the branch and bound of the kernel with no rounding.

    An interval is refined until its bound is within ``tol_rel`` times the scale of h of the best
    upper bound (or ``tol_abs``, where given and smaller), or to depth 80.
    """
    dx, dy = d
    vx, vy = v
    ux, uy = u
    rr = r * r
    zero = Fraction(0)
    cands = _exact_candidates(d, v, u, dt)
    vals = [(_h_upper(dx, dy, vx, vy, ux, uy, rr, c, zero, zero), c) for c in cands]
    (hi, _, scale), best = min(vals, key=lambda x: x[0][0])
    tol = tol_rel * scale if tol_abs is None else min(tol_rel * scale, tol_abs)
    low = _taylor_lower(dx, dy, vx, vy, ux, uy, rr, zero, dt, best, zero, zero, 1)
    if low >= hi - tol:
        return low, hi, best
    lo: Fraction | None = None
    stack = [(a, b, 0) for a, b in zip(cands, cands[1:], strict=False) if b > a]
    while stack:
        a, b, dep = stack.pop()
        ha = _h_upper(dx, dy, vx, vy, ux, uy, rr, a, zero, zero)[0]
        hb = _h_upper(dx, dy, vx, vy, ux, uy, rr, b, zero, zero)[0]
        c = a if ha <= hb else b
        low = _taylor_lower(dx, dy, vx, vy, ux, uy, rr, a, b, c, zero, zero, 1)
        if low >= hi - tol or dep >= 80:
            lo = low if lo is None or low < lo else lo
            continue
        m = (a + b) / 2
        if a > 0 and b > 16 * a:
            # geometric split, as in the kernel: a dyadic point near sqrt(a b)
            ratio = b / a
            m = a * Fraction(2) ** ((ratio.numerator.bit_length() - ratio.denominator.bit_length()) // 2)
        hm = _h_upper(dx, dy, vx, vy, ux, uy, rr, m, zero, zero)[0]
        if hm < hi:
            hi, best = hm, m
        stack += [(a, m, dep + 1), (m, b, dep + 1)]
    assert lo is not None
    return lo, hi, best


def _exact_inputs(p: FloatArray, v: FloatArray, u: FloatArray, params: FilterParams, dt: float
                  ) -> tuple[tuple[Fraction, Fraction], tuple[Fraction, Fraction], tuple[Fraction, Fraction],
                             Fraction, Fraction]:
    F = Fraction
    ox, oy = params.obstacle_center
    return ((F(float(p[0])) - F(ox), F(float(p[1])) - F(oy)), (F(float(v[0])), F(float(v[1]))),
            (F(float(u[0])), F(float(u[1]))), F(params.obstacle_radius), F(dt))


def _h_poly(d: tuple[Fraction, Fraction], v: tuple[Fraction, Fraction], u: tuple[Fraction, Fraction],
            r: Fraction) -> Any:
    """h(tau) as an exact rational polynomial in tau (python-flint ``fmpq_poly``)."""
    (dx, dy), (vx, vy), (ux, uy) = d, v, u
    coeffs = [dx * dx + dy * dy - r * r, 2 * (dx * vx + dy * vy), vx * vx + vy * vy + dx * ux + dy * uy,
              vx * ux + vy * uy, (ux * ux + uy * uy) / 4]
    return flint.fmpq_poly([flint.fmpq(c.numerator, c.denominator) for c in coeffs])


def _roots_in(f: Any, a: Fraction, b: Fraction) -> int:
    """Number of distinct real roots of the squarefree ``f`` in ``(a, b]`` (Sturm's theorem)."""
    seq = [f, f.derivative()]
    while not seq[-1].is_zero() and seq[-1].degree() > 0:
        seq.append(-(seq[-2] % seq[-1]))
    seq = [g for g in seq if not g.is_zero()]

    def changes(x: Fraction) -> int:
        xq = flint.fmpq(x.numerator, x.denominator)
        signs = [sg for sg in ((g(xq) > 0) - (g(xq) < 0) for g in seq) if sg != 0]
        return sum(1 for s0, s1 in zip(signs, signs[1:], strict=False) if s0 != s1)

    return changes(a) - changes(b)


def exact_min_sign(d: tuple[Fraction, Fraction], v: tuple[Fraction, Fraction], u: tuple[Fraction, Fraction],
                   r: Fraction, dt: Fraction) -> int:
    r"""The exact sign (-1, 0, 1) of :math:`\min_{\tau\in[0,\Delta t]} h(\tau)` for rational data.

    h is a rational quartic in :math:`\tau`. Factor it over the rationals,
    :math:`h = c \prod_i f_i^{m_i}`: h changes sign exactly at the roots of the factors
    of odd multiplicity. So the minimum is negative iff h is negative at an end of
    the period or a factor of odd multiplicity has a root inside it (Sturm's theorem
    counts them exactly); otherwise it is zero iff h has a root in the closed period.
    """
    h = _h_poly(d, v, u, r)
    if h.is_zero():
        return 0
    zero, q_dt = flint.fmpq(0), flint.fmpq(dt.numerator, dt.denominator)
    h0, h1 = h(zero), h(q_dt)
    if h0 < 0 or h1 < 0:
        return -1
    _, factors = h.factor()
    for f, mult in factors:
        if f.degree() > 0 and mult % 2 == 1:
            inside = _roots_in(f, Fraction(0), dt) - (1 if f(q_dt) == 0 else 0)
            if inside > 0:
                return -1
    if h0 == 0 or h1 == 0 or any(f.degree() > 0 and _roots_in(f, Fraction(0), dt) > 0 for f, _ in factors):
        return 0
    return 1


def _signed(h: float, sign: int) -> float:
    """``h`` moved to the exact sign ``sign`` without moving it farther from the truth than it was.

    If the truth m has the sign ``sign`` and ``|h - m| <= e`` with ``h`` of the other
    sign, then ``|-h - m| <= e`` too (m lies between 0 and ``h - e`` or ``h + e``):
    the reflected value keeps the error bound and has the right sign.
    """
    if sign == 0:
        return 0.0
    if (h > 0 and sign > 0) or (h < 0 and sign < 0):
        return h
    if h == 0.0:
        return math.copysign(5e-324, sign)
    return -h


def _float_down(q: Fraction) -> float:
    try:
        f = float(q)
    except OverflowError:
        return _BIG if q > 0 else -math.inf
    return f if Fraction(f) <= q else math.nextafter(f, -math.inf)


def _float_up(q: Fraction) -> float:
    try:
        f = float(q)
    except OverflowError:
        return math.inf if q > 0 else -_BIG
    return f if Fraction(f) >= q else math.nextafter(f, math.inf)


def _float_near(q: Fraction) -> float:
    try:
        return float(q)
    except OverflowError:
        return _BIG if q > 0 else -_BIG


# ---- public API ------------------------------------------------------------------------------


def _check_dt(dt: object) -> float:
    return real_scalar("dt", dt)


def min_h(
    p: ArrayLike, v: ArrayLike, u: ArrayLike, dt: float, params: FilterParams | None = None
) -> tuple[FloatArray, FloatArray]:
    r"""Exact minimum of the barrier h between two samples under a zero-order hold.

    .. math::
        h_{\min} = \min_{\tau\in[0,\Delta t]} \|p - p_o + v\tau + \tfrac12 u\tau^2\|^2 - r_o^2

    The minimum is at 0, at ``dt``, or at a real root of the cubic :math:`h'/2` in
    :math:`(0, \Delta t)`. The state is first rescaled by powers of two (exactly) so
    that ``dt`` and the largest magnitude lie in [1, 2); then the breakpoints of the
    cubic (its critical and inflection points) cut the period into pieces on which it
    is monotone, a safeguarded Newton iteration finds each root where it rises
    through zero, and h is evaluated at every breakpoint and root. h is well
    conditioned in :math:`\tau` at a root (:math:`h' = 0` there), so a root to a few
    ulps gives h to rounding level; double roots (h flat to third order) likewise.

    Parameters
    ----------
    p, v, u
        Positions, velocities and the held input (e.g. the filter's output), shape
        ``(..., 2)``, broadcast.
    dt
        Sample period, a positive finite scalar.
    params
        Obstacle (centre, radius); Table I defaults when omitted.

    Returns
    -------
    h_min : ndarray, shape ``(...)``
        The minimum. Its error is at most 12 u times the scale :func:`h_scale`
        (``(|d| + |v| tau + |u| tau^2/2)^2 + r^2``, component-wise) at the true or the
        returned minimiser, whichever is larger (checked against a 50-digit oracle by
        ``cbfverify verify``, claim ``intersample-min-h``). A value beyond the float64
        range is clamped to the largest finite float of its sign.
    tau : ndarray, shape ``(...)``
        A time in ``[0, dt]`` where it is attained (the earliest candidate on ties).

    Notes
    -----
    States whose exact rescaling would under- or overflow are computed in exact
    rational arithmetic (:func:`enclose_min_h`'s exact path with a tolerance of 2**-70
    of the scale), so every finite input has a finite, accurate answer.
    """
    params = resolve_params(params)
    dt = _check_dt(dt)
    lead, (pf, vf, uf) = broadcast_vectors(p=p, v=v, u=u)
    n = pf.shape[0]
    h = np.empty(n)
    t = np.empty(n)
    flags = np.empty(n, dtype=np.bool_)
    ox, oy = params.obstacle_center
    _canary.ensure("intersample.min_h")
    _min_batch(pf, vf, uf, h, t, flags, ox, oy, params.obstacle_radius, dt)
    unsure = np.empty(n, dtype=np.bool_)
    _sign_unsure(pf, vf, uf, h, flags, unsure, ox, oy, params.obstacle_radius, dt, _SIGN_ULPS * _U)
    for i in np.flatnonzero(flags):
        lo, hi, tau = _exact_min(*_exact_inputs(pf[i], vf[i], uf[i], params, dt), Fraction(1, 2**70))
        h[i] = _float_near(hi)
        t[i] = min(max(float(tau), 0.0), dt)
    # The sign is certified: where |h| does not exceed the error bound (12 u times the
    # scale, which is largest at dt; 16 u for room) and on exact-path states, the sign of
    # the true minimum is decided exactly and h is reflected to it if needed (_signed
    # keeps the error bound).
    for i in np.flatnonzero(unsure):
        h[i] = _signed(float(h[i]), exact_min_sign(*_exact_inputs(pf[i], vf[i], uf[i], params, dt)))
    return h.reshape(lead)[()], t.reshape(lead)[()]


#: min_h's sign check threshold, in u times the scale at dt (its error bound is 12).
_SIGN_ULPS = 16.0


@numba.njit(cache=True, error_model="numpy")
def _sign_unsure(p, v, u, h, flags, unsure, ox, oy, r, dt, rel):  # type: ignore[no-untyped-def]
    """Mark the states whose sign min_h must decide exactly; send overflowing scales to the exact path.

    The scale is :func:`h_scale` at ``tau = dt``, the largest over the period (every term
    grows with tau). Where it leaves the float range, an error of 12 u times the scale is
    no longer a float64-sized error, so the state joins ``flags`` (the exact path); every
    flagged state, and every state with ``|h| <= rel * scale``, is marked ``unsure``.
    """
    half = 0.5 * dt * dt
    for i in range(p.shape[0]):
        qx = abs(p[i, 0] - ox) + abs(v[i, 0]) * dt + half * abs(u[i, 0])
        qy = abs(p[i, 1] - oy) + abs(v[i, 1]) * dt + half * abs(u[i, 1])
        sc = qx * qx + qy * qy + r * r
        if not (sc < _BIG):
            flags[i] = True
        unsure[i] = flags[i] or not (abs(h[i]) > rel * sc)


def enclose_min_h(
    p: ArrayLike, v: ArrayLike, u: ArrayLike, dt: float, params: FilterParams | None = None
) -> tuple[FloatArray, FloatArray]:
    r"""Rigorous enclosure ``lo <= min_{tau in [0, dt]} h(tau) <= hi`` for every float64 input.

    The quantity enclosed is the exact real minimum for the float inputs as given
    (the offset ``p - p_o`` taken exactly; its one rounding in float64 is counted below).

    **Proof.** (1) *Exact rescaling.* Time is scaled by :math:`2^{k_t}` (``dt`` to
    [1, 2); :math:`v \to v 2^{-k_t}`, :math:`u \to u 2^{-2k_t}`) and space by
    :math:`2^m` (largest of :math:`|d|, |v|, |u|, r_o` to [1, 2)); then
    :math:`h' = h 2^{2m}` on the same trajectory. Every scaled value is checked to scale
    back exactly; otherwise the state goes to the exact rational path (step 5). The
    rounding of ``p - p_o`` is relative to :math:`|p - p_o|` (p and :math:`p_o` are
    exact inputs), so it is one more rounding on the paths counted in (2). In the scaled
    problem every input is at most 2 in magnitude.

    (2) *Upper bound.* For any representable time ``c`` in [0, dt], h(c) is evaluated
    by a straight-line program of + - * on exact inputs with at most 12 roundings on
    any path. By the standard running-error argument (Higham, *Accuracy and Stability*,
    Lemma 3.1 and sec. 3.1), the error is at most :math:`\gamma_{12}` times the same
    program evaluated on absolute values, which is computed alongside (itself within
    a factor :math:`1 + \gamma_{12}`); ``_G = 32u`` covers the product of both, and
    ``_UF = 2**-1000`` covers gradual underflow (at most ~60 products, each losing at
    most :math:`2^{-1075}`, amplified by factors of at most :math:`2^{40}` since all
    magnitudes are below ~10). ``hi`` is the least such upper bound over the candidate
    times (0, dt, breakpoints and roots of :math:`h'`, bisection midpoints), with the
    final addition rounded outward.

    (3) *Lower bound on an interval.* For ``[a, b]`` and an expansion point ``c`` the
    Taylor expansion of the quartic is exact:
    :math:`h(c+s) = e_0 + e_1 s + s^2(e_2 + e_3 s + e_4 s^2)` with the coefficients of
    :func:`_taylor_lower`, each computed with an error bound as in (2). For
    :math:`s \in [s_l, s_r] \supseteq [a-c, b-c]` (the computed lengths widened by
    :math:`1 + 2^{-50}`, more than their one rounding):
    :math:`e_1 s \ge \min(e_1 s_l, e_1 s_r)` exactly, and
    :math:`s^2 Q(s) \ge S^2\min(0, \min_{[s_l, s_r]} Q)`, with the minimum of the
    quadratic Q taken at the endpoints or its vertex (:func:`_qlow`, a lower bound
    with its own rounding bound). Each coefficient error enters with its largest
    multiplier (:math:`S^k`), and the final sum is lowered by ``_G`` times the sum of
    the magnitudes of its terms. Where ``c`` is an endpoint, a second bound holds:
    if the same reasoning applied to :math:`h'` shows it keeps one sign on the
    interval, h is monotone there and :math:`h \ge e_0 - \text{error}`.

    (4) *Covering.* ``lo`` is the minimum of (3) over the leaves of a bisection of
    [0, dt] (started at the candidate times, refined where the bound is more than
    :math:`2^{-32}` of the scale of h below ``hi``, to depth 48). The leaves cover
    [0, dt], so ``lo`` bounds h below on all of it; the first attempt, one expansion
    at the best candidate over all of [0, dt], is a single leaf covering everything.

    (5) *Unscaling and flagged states.* Both bounds are scaled back by
    :math:`2^{-2m}`; an inexact (underflowed) result is moved one float outward, an
    overflowed one becomes infinite, and the state is flagged (the rounding allowance of
    (2), ~32u times the scale of h, can exceed float64 where the minimum does not). Flagged
    states run the same branch and bound in exact rational arithmetic (no rounding,
    so no error terms), refined to :math:`2^{-40}` of the scale of h, or of ``|hi|`` where the
    former leaves ``lo`` below the float range but not ``hi``, and round ``lo`` down and ``hi``
    up to float64. (6) *Exact sign.* Where the enclosure straddles 0 or came from the exact
    path, the exact sign of the minimum (:func:`exact_min_sign`) clamps ``lo`` to 0 (sign >= 0) or
    ``hi`` to 0 (sign <= 0); a straddling float enclosure with a negative sign takes the exact
    path's bounds as well. Enclosures from the exact path for states the kernel did not flag are
    widened to contain :func:`min_h`'s value (whose sign is certified): intersections and
    widenings of sound enclosures are sound. :math:`\square`

    Returns
    -------
    lo, hi : ndarray, shape ``(...)``
        The enclosure, always sound. On well-conditioned states (motion per period at
        most ~10x the geometry; the ``intersample-enclosure-width`` check) ``hi - lo``
        is at most ~1e-9 of the scale of h (:func:`h_scale`), typically ~1e-14; where
        evaluating h cancels heavily (motion per period far beyond the geometry) it is
        wider, about the rounding of h there. ``hi = inf`` only where the minimum is beyond
        the float64 range (``hi`` is h at a candidate time, a root of h' located to far more
        than float64 precision). ``lo = -inf`` where the minimum is below ``-1.8e308``, and
        otherwise only where the exact branch and bound, refined to :math:`2^{-40}|hi|` but at
        most to depth 80, still ends below the float range: h must then vary by more than
        float64's range over :math:`2^{-80}` of the period near its minimum (a scale of h
        beyond about :math:`2^{1180}`; not met in the tests). The minimum -0.75 of
        ``((1e200, 0.5), (-1e200, 0), u = 0, dt = 1)``, at a scale of 4e400, is enclosed as
        ``[-0.75, -0.75]``.
    """
    return _enclose(p, v, u, dt, params, _G, _UF)


def _enclose(p: ArrayLike, v: ArrayLike, u: ArrayLike, dt: float, params: FilterParams | None, g: float,
             uf_: float) -> tuple[FloatArray, FloatArray]:
    # The enclosure with explicit rounding allowances: (_G, _UF) is the proved one; the
    # tests pass (0, 0), an enclosure that ignores rounding, to show the checker rejects it.
    params = resolve_params(params)
    dt = _check_dt(dt)
    lead, (pf, vf, uf) = broadcast_vectors(p=p, v=v, u=u)
    n = pf.shape[0]
    lo = np.empty(n)
    hi = np.empty(n)
    flags = np.empty(n, dtype=np.bool_)
    ox, oy = params.obstacle_center
    _canary.ensure("intersample.enclose")
    _enclose_batch(pf, vf, uf, lo, hi, flags, ox, oy, params.obstacle_radius, dt, g, uf_)
    # An end that overflowed in unscaling (-inf or inf) is the kernel's rounding allowance, ~32 u
    # times the scale of h, beyond float64, not necessarily the minimum: ((1e200, 0.5), (-1e200, 0),
    # u = 0, dt = 1) has the minimum -0.75 but a scale of 4e400, and was enclosed by (-inf, 0).
    # Such states take the exact path too (rational arithmetic has no rounding allowance).
    widen = ~(np.isfinite(lo) & np.isfinite(hi)) & ~flags
    flags |= widen
    for i in np.flatnonzero(flags):
        args = _exact_inputs(pf[i], vf[i], uf[i], params, dt)
        qlo, qhi, _ = _exact_min(*args, Fraction(1, 2**40))
        if _float_down(qlo) == -math.inf and qhi != 0 and abs(qhi) <= Fraction(_BIG):
            # The tolerance, 2**-40 of a scale of h beyond float64, let lo fall below the float
            # range where hi is inside it: refine to 2**-40 of |hi| instead (lo >= min - tol).
            qlo, qhi, _ = _exact_min(*args, Fraction(1, 2**40), abs(qhi) / 2**40)
        lo[i] = _float_down(qlo)
        hi[i] = _float_up(qhi)
    # Where the enclosure straddles 0 (or came from the exact path), the exact sign of the
    # minimum tightens it, soundly: a minimum of exactly 0 at a huge scale is [0, 0], not
    # (-inf, inf).
    for i in np.flatnonzero(flags | ((lo < 0) & (hi > 0))):
        args = _exact_inputs(pf[i], vf[i], uf[i], params, dt)
        sign = exact_min_sign(*args)
        if sign < 0 and hi[i] > 0 and not flags[i]:
            # Certainly negative, but hi = 0 would say only "may dip" (and a float just below 0 need
            # not bound a minimum of, say, -1e-400): where the float enclosure straddles 0 with a
            # negative minimum (its allowance, ~32 u times the scale of h, exceeds |min|: motion per
            # period far beyond the obstacle), the exact path gives the upper bound h(candidate) < 0.
            qlo, qhi, _ = _exact_min(*args, Fraction(1, 2**40))
            lo[i] = max(lo[i], _float_down(qlo))
            hi[i] = min(hi[i], _float_up(qhi))
            widen[i] = True
        if widen[i]:
            # The exact path's hi is h at a candidate, about the minimum itself, narrower than
            # min_h's error bound (12 u times the scale): widened (still sound) to contain min_h's
            # value, whose sign is certified, so the verdicts stay (hi < 0 where the minimum is).
            hm = float(min_h(pf[i], vf[i], uf[i], dt, params)[0])
            lo[i] = min(lo[i], hm)
            hi[i] = max(hi[i], hm)
        if sign >= 0:
            lo[i] = max(lo[i], 0.0)
        if sign <= 0:
            hi[i] = min(hi[i], 0.0)
    return lo.reshape(lead)[()], hi.reshape(lead)[()]


def h_scale(
    p: ArrayLike, v: ArrayLike, u: ArrayLike, tau: ArrayLike, params: FilterParams | None = None
) -> FloatArray:
    r"""The scale of h at time ``tau``: :math:`(|d|+|v|\tau+|u|\tau^2/2)^2 + r_o^2` (component-wise sums).

    The rounding error of evaluating h(tau) in float64 is a small multiple of the
    unit roundoff times this quantity; accuracies of :func:`min_h` are quoted in it.
    ``tau`` is a finite real scalar or array broadcast over the leading axes. Where the
    float64 evaluation overflows, the scale is computed exactly and rounded; a value
    beyond the float64 range is returned as the largest finite float (never NaN).
    """
    params = resolve_params(params)
    lead, (pf, vf, uf) = broadcast_vectors(p=p, v=v, u=u)
    t = _times(tau, lead)
    d = np.abs(pf - np.asarray(params.obstacle_center))
    r = params.obstacle_radius
    with np.errstate(over="ignore", invalid="ignore"):
        q = d + np.abs(vf) * t[:, None] + 0.5 * np.abs(uf) * (t * t)[:, None]
        s = np.einsum("ij,ij->i", q, q) + r * r
    for i in np.flatnonzero(~np.isfinite(s)):
        # inf (or NaN from 0 * inf where tau * tau overflowed): the exact value, rounded.
        F = Fraction
        ti = F(float(t[i]))
        qs = [abs(F(float(pf[i, k])) - F(params.obstacle_center[k])) + abs(F(float(vf[i, k]))) * ti
              + abs(F(float(uf[i, k]))) * ti * ti / 2 for k in range(2)]
        s[i] = _float_near(qs[0] ** 2 + qs[1] ** 2 + F(r) ** 2)
    return np.minimum(s, _BIG).reshape(lead)[()]


def _times(tau: ArrayLike, lead: tuple[int, ...]) -> FloatArray:
    """``tau`` validated (real, finite) and broadcast to ``lead``, flattened."""
    raw = np.asarray(tau)
    if raw.dtype.kind not in "biuf" and not (raw.dtype.kind == "O" and all(
            isinstance(x, numbers.Real) for x in raw.flat)):
        raise InvalidType(f"tau must be a real number or array, got {tau!r}")
    try:
        arr = np.asarray(raw, dtype=np.float64)
    except OverflowError as err:
        raise InvalidArgument("tau has an entry beyond the float64 range") from err
    if not np.isfinite(arr).all():
        raise NonFiniteInput("tau contains NaN or infinite values")
    try:
        return np.broadcast_to(arr, lead).reshape(-1)
    except ValueError as err:
        raise InvalidShape(f"tau of shape {arr.shape} does not broadcast to the states' shape {lead}") from err


# ---- adaptive integration for a general right-hand side -------------------------------------

#: The explicit solve_ivp methods with dense output that integrate_min_h accepts.
_IVP_METHODS = ("RK23", "RK45", "DOP853")
#: Right-hand-side evaluations per state before integrate_min_h gives up: DOP853 at
#: rtol = atol = 1e-12 needs ~100 on a Table I state; 10^5 is a run of seconds, not a hang.
_MAX_RHS_CALLS = 100_000
#: Largest magnitude of |p - p_o|, |v| dt, |u| dt^2 and r_o that integrate_min_h accepts:
#: h and its rate are then below ~2**1004 and evaluate without overflow in float64.
_INTEGRABLE_MAX = 2.0**500


class _IntegrationStopped(Exception):
    """Raised inside solve_ivp's right-hand side to stop the integration (becomes SolverError)."""


def _check_integrable(pf: FloatArray, vf: FloatArray, uf: FloatArray, dt: float, params: FilterParams) -> None:
    o = np.asarray(params.obstacle_center)
    with np.errstate(over="ignore"):
        mags = [("p - obstacle_center", np.abs(pf - o)), ("v dt", np.abs(vf) * dt), ("u dt^2", np.abs(uf) * dt * dt),
                ("obstacle_radius", np.array([params.obstacle_radius]))]
    for name, m in mags:
        if m.size and not (m.max() <= _INTEGRABLE_MAX):
            raise InvalidArgument(f"integrate_min_h: {name} reaches {float(m.max()):.3g}, beyond its domain "
                                  f"(<= 2**500 = {_INTEGRABLE_MAX:.3g}, where h and its rate stay in float64)")

Rhs = Callable[[NDArray[np.float64], NDArray[np.float64]], ArrayLike]


def double_integrator(x: NDArray[np.float64], u: NDArray[np.float64]) -> NDArray[np.float64]:
    """Right-hand side of the double integrator (1): ``x = [px, py, vx, vy]``, ``xdot = [vx, vy, ux, uy]``."""
    return np.array([x[2], x[3], u[0], u[1]])


def integrate_min_h(
    f: Rhs | None,
    p: ArrayLike,
    v: ArrayLike,
    u: ArrayLike,
    dt: float,
    params: FilterParams | None = None,
    *,
    rtol: float = 1e-12,
    atol: float = 1e-12,
    method: str = "DOP853",
) -> tuple[FloatArray, FloatArray]:
    r"""Minimum of h over one held-input period by adaptive integration of ``xdot = f(x, u)``.

    Integrates ``x = [px, py, vx, vy]`` over [0, dt] with scipy ``solve_ivp`` (dense
    output, tight tolerances) and an event on :math:`\dot h = 2 (p - p_o)\cdot v`
    rising through zero, which marks each local minimum of h; the minimum is taken
    over those events and the endpoints. For a general ``f`` this is the intersample
    analysis beyond the double integrator; for ``f = None`` (the double integrator)
    it agrees with :func:`min_h` to the integrator's tolerance (the 8th-order method
    reproduces the quadratic trajectory exactly up to rounding).

    Parameters
    ----------
    f
        ``f(x, u) -> xdot`` with ``x`` of shape (4,) and ``u`` of shape (2,); ``None``
        for the double integrator (1).
    p, v, u, dt, params
        As in :func:`min_h` (one ``solve_ivp`` call per state: meant for checks and
        small batches, ~1 ms per state).
    rtol, atol
        Integrator tolerances, positive finite numbers.
    method
        ``"RK23"``, ``"RK45"`` or ``"DOP853"`` (explicit, with dense output).

    Returns
    -------
    h_min, tau : ndarray, shape ``(...)``

    Raises
    ------
    InvalidArgument
        For a tolerance that is not positive and finite, an unknown method, or a
        state beyond the domain: every one of :math:`|p - p_o|`, :math:`|v|\Delta t`,
        :math:`|u|\Delta t^2` and :math:`r_o` at most :math:`2^{500}` (so that h and its
        rate evaluate in float64).
    SolverError
        If the integration fails (the scipy message is chained), ``f`` returns a
        non-finite or wrongly shaped derivative, the state becomes non-finite, or a
        state needs more than 100,000 evaluations of ``f``: it stops at once, never hangs.
    """
    from scipy.integrate import solve_ivp

    params = resolve_params(params)
    dt = _check_dt(dt)
    rtol = real_scalar("rtol", rtol)
    atol = real_scalar("atol", atol)
    if method not in _IVP_METHODS:
        raise InvalidArgument(f"method={method!r} must be one of {_IVP_METHODS}")
    if not (f is None or callable(f)):
        raise InvalidType(f"f={f!r} must be a callable f(x, u) -> xdot, or None")
    lead, (pf, vf, uf) = broadcast_vectors(p=p, v=v, u=u)
    _check_integrable(pf, vf, uf, dt, params)
    rhs = double_integrator if f is None else f
    o = np.asarray(params.obstacle_center)
    rr = params.obstacle_radius * params.obstacle_radius
    n = pf.shape[0]
    h = np.empty(n)
    t = np.empty(n)

    def hval(x: NDArray[np.float64]) -> float:
        d = x[:2] - o
        return float(d @ d - rr)

    for i in range(n):
        ui = uf[i].copy()
        calls = [0]

        def fun(tt: float, x: NDArray[np.float64], ui: NDArray[np.float64] = ui, i: int = i,
                calls: list[int] = calls) -> NDArray[np.float64]:
            # Stop at once on a non-finite state or derivative, and after _MAX_RHS_CALLS
            # evaluations: either would otherwise let the step-size control shrink the
            # step forever (a NaN error estimate rejects every step).
            calls[0] += 1
            if calls[0] > _MAX_RHS_CALLS:
                raise _IntegrationStopped(f"state {i}: more than {_MAX_RHS_CALLS} right-hand-side evaluations")
            if not np.isfinite(x).all():
                raise _IntegrationStopped(f"state {i}: the state became non-finite at t={tt!r}: {x.tolist()}")
            xd = np.asarray(rhs(x, ui), dtype=np.float64)
            if xd.shape != (4,) or not np.isfinite(xd).all():
                raise _IntegrationStopped(f"state {i}: f(x, u) returned {xd.tolist()!r} at t={tt!r}; "
                                          "expected 4 finite numbers")
            return xd

        def hdot(_t: float, x: NDArray[np.float64]) -> float:
            return float(2.0 * (x[:2] - o) @ x[2:4])

        hdot.direction = 1.0  # type: ignore[attr-defined]
        x0 = np.concatenate([pf[i], vf[i]])
        try:
            sol = solve_ivp(fun, (0.0, dt), x0, method=method, rtol=rtol, atol=atol, dense_output=True,
                            events=hdot)
        except _IntegrationStopped as err:
            raise SolverError(f"integrate_min_h stopped: {err}") from err
        except (ValueError, TypeError, RuntimeError, ArithmeticError) as err:
            raise SolverError(f"solve_ivp failed on state {i}: {err}") from err
        if sol.status < 0:
            raise SolverError(f"solve_ivp failed on state {i}: {sol.message}")
        cands = [(hval(x0), 0.0), (hval(sol.y[:, -1]), float(sol.t[-1]))]
        for te, ye in zip(sol.t_events[0], sol.y_events[0], strict=True):
            cands.append((hval(ye), float(te)))
        h[i], t[i] = min(cands)
    return h.reshape(lead)[()], t.reshape(lead)[()]


# ---- the closed loop: discretization gap and the Euler step ----------------------------------


class DiscretizationGap(NamedTuple):
    """Per-step discretization gap of the closed loop (Remark IV.2); arrays of shape ``(...)``."""

    #: ``min(h_k, h_k+1) - h_min >= 0``: how far h dips below both samples.
    below_samples: FloatArray
    #: ``max(0, -h_min)``: how far h goes below zero before the next sample.
    below_zero: FloatArray
    #: the exact intersample minimum and its time (:func:`min_h`).
    h_min: FloatArray
    tau: FloatArray
    #: h at the two samples.
    h_k: FloatArray
    h_next: FloatArray
    #: the held input (the filter's output at the sample), shape ``(..., 2)``.
    u: FloatArray


def discretization_gap(
    p: ArrayLike,
    v: ArrayLike,
    u_nom: ArrayLike,
    dt: float,
    params: FilterParams | None = None,
    *,
    filter: Callable[..., ArrayLike] | None = None,
) -> DiscretizationGap:
    """The discretization gap of one sample period of the filtered closed loop (Remark IV.2).

    The filter (by default the paper's saturate-then-project filter (13)+(16),
    :func:`cbfverify.safety_filter`) is evaluated at the sample state, its output is
    held for ``dt`` (exact zero-order hold of (1)), and the exact intersample minimum
    of h is compared with h at the two samples and with 0.

    Parameters
    ----------
    p, v, u_nom
        Sample states and nominal commands, shape ``(..., 2)``.
    dt
        Sample period.
    params
        Filter parameters.
    filter
        ``filter(p, v, u_nom, params) -> u``; e.g.
        ``functools.partial(sampled_data_filter, dt=dt)``.

    Returns
    -------
    DiscretizationGap
    """
    from cbfverify.filters import safety_filter

    params = resolve_params(params)
    dt = _check_dt(dt)
    lead, (pf, vf, unf) = broadcast_vectors(p=p, v=v, u_nom=u_nom)
    filt = safety_filter if filter is None else filter
    u = np.asarray(filt(pf, vf, unf, params), dtype=np.float64)
    if u.shape != pf.shape:
        raise InvalidArgument(f"filter returned commands of shape {u.shape}, expected {pf.shape}")
    if not np.isfinite(u).all():
        raise InvalidArgument("filter returned non-finite commands")
    hm, tau = min_h(pf, vf, u, dt, params)
    o = np.asarray(params.obstacle_center)
    rr = params.obstacle_radius * params.obstacle_radius
    with np.errstate(over="ignore", invalid="ignore"):
        d0 = pf - o
        d1 = d0 + vf * dt + 0.5 * u * dt * dt
        hk = np.einsum("ij,ij->i", d0, d0) - rr
        hn = np.einsum("ij,ij->i", d1, d1) - rr
        below = np.maximum(np.minimum(hk, hn) - hm, 0.0)
    for i in np.flatnonzero(~(np.isfinite(hk) & np.isfinite(hn) & np.isfinite(below))):
        # Overflow: h at both samples exactly (the next sample at its exact position under
        # the hold), each rounded once and clamped; the gap from those exact values.
        e0 = _exact_h(pf[i], params)
        e1 = _exact_h(_exact_hold(pf[i], vf[i], u[i], dt), params)
        hk[i], hn[i] = _float_near(e0), _float_near(e1)
        below[i] = _float_near(max(min(e0, e1) - Fraction(float(hm[i])), Fraction(0)))
    return DiscretizationGap(
        below_samples=below.reshape(lead), below_zero=np.maximum(-hm, 0.0).reshape(lead),
        h_min=hm.reshape(lead), tau=tau.reshape(lead), h_k=hk.reshape(lead), h_next=hn.reshape(lead),
        u=u.reshape(*lead, 2),
    )


class EulerStepError(NamedTuple):
    """One explicit-Euler step against the exact zero-order hold; arrays of shape ``(..., 2)`` / ``(...)``."""

    #: position error, Euler minus exact: ``-u dt^2 / 2`` (explicit) or ``+u dt^2/2`` (semi-implicit).
    dp: FloatArray
    #: velocity error: 0 for both schemes (velocity is integrated exactly).
    dv: FloatArray
    #: h at the Euler position minus h at the exact position.
    dh: FloatArray
    #: exact-ZOH intersample minimum of h minus h at the Euler sample (what a sampled check misses).
    missed: FloatArray


def euler_step_error(
    p: ArrayLike, v: ArrayLike, u: ArrayLike, dt: float, params: FilterParams | None = None,
    *, scheme: str = "explicit",
) -> EulerStepError:
    r"""The paper's Euler step (Section V-A, ``dt = 0.01``) against the exact zero-order hold.

    Explicit Euler: :math:`p_{k+1} = p + v\Delta t`, :math:`v_{k+1} = v + u\Delta t`;
    semi-implicit (symplectic) Euler: :math:`v_{k+1} = v + u\Delta t`,
    :math:`p_{k+1} = p + v_{k+1}\Delta t`. The exact hold gives
    :math:`p + v\Delta t + u\Delta t^2/2`: the one-step position error is
    :math:`\mp u\Delta t^2/2` (local error :math:`O(\Delta t^2)`, global :math:`O(\Delta t)`),
    and its effect on h is :math:`h(p^{E}) - h(p^{ZOH}) = \delta\cdot(2(d + v\Delta t) + (2 \pm 1)\,
    u\Delta t^2/2)` with :math:`\delta = \mp u\Delta t^2/2`. Both ``dp`` and ``dh`` are evaluated
    by these formulas (``dp`` to :math:`\gamma_2` relative, ``dh`` to a few roundings of its
    factors' magnitudes), not as differences of rounded positions and values, which cancel
    where :math:`|p| \gg |u|\Delta t^2` (at :math:`|p| = 10^{12}`, ``dt = 0.01``, the difference was 0);
    where a float intermediate overflows, from the exact positions, rounded once.
    ``missed`` is the exact intersample minimum minus h at the Euler sample: negative where
    the sampled simulation overlooks a dip.
    """
    params = resolve_params(params)
    dt = _check_dt(dt)
    if scheme not in ("explicit", "semi-implicit"):
        raise InvalidArgument(f"scheme={scheme!r} must be 'explicit' or 'semi-implicit'")
    lead, (pf, vf, uf) = broadcast_vectors(p=p, v=v, u=u)
    o = np.asarray(params.obstacle_center)
    rr = params.obstacle_radius * params.obstacle_radius
    with np.errstate(over="ignore", invalid="ignore"):
        euler = pf + vf * dt if scheme == "explicit" else pf + (vf + uf * dt) * dt
        de = euler - o
        he = np.einsum("ij,ij->i", de, de) - rr
        # dp and dh by their formulas, not as differences of the rounded positions and values:
        # at |p| = 1e12, dt = 0.01 the positions' ulp (1.2e-4) exceeds u dt^2/2 = 5e-5 and
        # euler - exact gave 0 (at 1e8 it was off by 1.3e-4 relative). With s = -1 (explicit)
        # or +1 (semi-implicit), dp = s u dt^2/2 (two roundings), and
        #   h(p^E) - h(p^ZOH) = dp . (d^E + d^ZOH) = dp . (2 (d + v dt) + (2 + s) u dt^2/2)
        # (d = p - p_o); each factor is a few roundings relative to its magnitudes (dp: gamma_2).
        sgn = -1.0 if scheme == "explicit" else 1.0
        half = 0.5 * uf * dt * dt
        dp = sgn * half + 0.0  # + 0.0: no -0.0 where u = 0
        d1 = (pf - o) + vf * dt
        dh = np.einsum("ij,ij->i", dp, 2.0 * d1 + (2.0 + sgn) * half)
    hm, _ = min_h(pf, vf, uf, dt, params)
    with np.errstate(over="ignore", invalid="ignore"):
        missed = hm - he
    ok = np.isfinite(dp).all(axis=1) & np.isfinite(dh) & np.isfinite(missed)
    for i in np.flatnonzero(~ok):
        # Overflow: both positions and both values of h exactly, every output rounded once.
        F = Fraction
        xe = _exact_hold(pf[i], vf[i], uf[i], dt)
        dtq = F(dt)
        vq = [F(float(x)) for x in vf[i]]
        uq = [F(float(x)) for x in uf[i]]
        pe = [F(float(pf[i, k])) + (vq[k] if scheme == "explicit" else vq[k] + uq[k] * dtq) * dtq for k in range(2)]
        h_e, h_x = _exact_h(pe, params), _exact_h(xe, params)
        dp[i] = [_float_near(pe[k] - xe[k]) for k in range(2)]
        dh[i] = _float_near(h_e - h_x)
        missed[i] = _float_near(F(float(hm[i])) - h_e)
    return EulerStepError(dp=dp.reshape(*lead, 2), dv=np.zeros_like(pf).reshape(*lead, 2),
                          dh=dh.reshape(lead), missed=missed.reshape(lead))


def _exact_hold(p: FloatArray, v: FloatArray, u: FloatArray, dt: float) -> list[Fraction]:
    """The exact position ``p + v dt + u dt^2 / 2`` after one hold period, in rationals."""
    F = Fraction
    t = F(dt)
    return [F(float(p[k])) + F(float(v[k])) * t + F(float(u[k])) * t * t / 2 for k in range(2)]


def _exact_h(pos: Any, params: FilterParams) -> Fraction:
    """The barrier (5) at a position given as two rationals (or floats), exactly."""
    F = Fraction
    dx = F(pos[0]) - F(params.obstacle_center[0])
    dy = F(pos[1]) - F(params.obstacle_center[1])
    return dx * dx + dy * dy - F(params.obstacle_radius) ** 2



def intersample_report(p: ArrayLike, v: ArrayLike, u: ArrayLike, dt: float, params: FilterParams | None = None
                       ) -> dict[str, Any]:
    """All three analyses of one state, as a JSON-ready dictionary (the ``cbfverify intersample`` command).

    ``consistent`` is True when the enclosure contains :func:`min_h`'s value and the
    integrated value lies within ``1e-9`` of the scale of h of it, or in the enclosure (DOP853 at
    ``rtol = atol = 1e-12`` reproduces the quadratic trajectory to rounding; see the
    ``intersample-integrate`` check). Beyond the integrator's domain (a magnitude above
    2^500) ``h_integrated`` and ``tau_integrated`` are None and only the enclosure is compared.
    ``verdict`` says whether h is certified to stay non-negative over the period
    (``lo >= 0``) or to go negative (``hi < 0``); where the enclosure straddles 0 it is
    decided by :func:`min_h`'s sign, which is certified (exact where it is within rounding of 0),
    and "undecided" is left only for a minimum of exactly 0 (h touches 0).
    """
    params = resolve_params(params)
    pa, va, ua = (np.asarray(x, dtype=np.float64).reshape(2) for x in (p, v, u))
    h, t = min_h(pa, va, ua, dt, params)
    lo, hi = enclose_min_h(pa, va, ua, dt, params)
    hi_: float | None = None
    ti_: float | None = None
    try:
        hx, tx = integrate_min_h(None, pa, va, ua, dt, params)
        hi_, ti_ = float(hx), float(tx)
    except InvalidArgument:  # beyond the integrator's domain: the exact and rigorous answers stand alone
        pass
    sc = float(h_scale(pa, va, ua, t, params))
    # The integrated value agrees where it is within 1e-9 of the scale of h, or inside the rigorous
    # enclosure itself: at tiny magnitudes h's scale underflows to 0 and the first test read
    # |0 - 5e-324| <= 0, "not consistent", though the enclosure held both (a review).
    consistent = bool(lo <= h <= hi) and (hi_ is None or abs(float(hi_) - float(h)) <= 1e-9 * sc
                                         or bool(lo <= hi_ <= hi))
    # Where the minimum is at the sample itself (tau = 0: the state is already inside the obstacle)
    # the period adds nothing: "inside the period" said otherwise (a review).
    where = "at the sample itself (tau = 0)" if t == 0 else "inside the period"
    if lo >= 0:
        verdict = "h >= 0 throughout (certified)"
    elif hi < 0:
        verdict = f"h < 0 {where} (certified)"
    elif h < 0:
        verdict = f"h < 0 {where} (certified by the exact sign of min_h; the enclosure straddles 0)"
    elif h > 0:
        verdict = "h > 0 throughout (certified by the exact sign of min_h; the enclosure straddles 0)"
    else:
        verdict = "undecided: the minimum of h is 0 (h touches the boundary)"
    return {"p": pa.tolist(), "v": va.tolist(), "u": ua.tolist(), "dt": float(dt), "params": params.to_dict(),
            "h_min": float(h), "tau": float(t), "lo": float(lo), "hi": float(hi),
            "h_integrated": hi_, "tau_integrated": ti_,
            "scale": sc, "consistent": consistent, "verdict": verdict}
