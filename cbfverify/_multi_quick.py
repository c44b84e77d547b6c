r"""The first stage of :func:`cbfverify.multi.multi_filter`'s fast path (K >= 2, no disk): one-expression residuals.

:mod:`cbfverify._multi_fast` proves each answer by a *certificate* (its module docstring): the
candidate minimises a relaxation and satisfies every guarded line surely. Deciding "surely"
there costs most of the kernel: every line's :math:`A_j, b_j`, the scale :math:`B_j` of
:math:`b_j`'s error, :math:`\|A_j\|` and a per-line error estimate, at every candidate. This
module makes the same certificates (1: :math:`\tilde u`; 2: the projection :math:`w_{j^\ast}` on
the farthest violated line; 3: the first vertex step, the vertex of :math:`j^\ast` and the line
:math:`m` most violated at :math:`w_{j^\ast}`) with a cheaper test of the same signs, and flags
every row it cannot settle: :func:`cbfverify.multi._fast_rows` sends those to
:func:`cbfverify._multi_fast.fast_rows` unchanged (which settles what it can by its own
certificates and the dual steps, and flags the rest for ``multi_rows``).

The residual in one expression
------------------------------
With :math:`d = p - p_j` (exact), line j of (11)-(12) is :math:`A_j = 2d^\top`,
:math:`b_j = -(2\|v\|^2 + 4\lambda d^\top v + \lambda^2(\|d\|^2 - r_j^2))`, so its residual at any
point x is

.. math::
    \rho_j(x) = b_j - A_j x = -\left(2\|v\|^2 + d^\top(4\lambda v + 2x) + \lambda^2(\|d\|^2 - r_j^2)\right).

Per state, :math:`P = 2\|v\|^2` and :math:`g = 4\lambda v + 2x` are computed once; per line,
``dx, dy`` (``p - c``, as every kernel computes them), ``D = dx*dx + dy*dy``,
``T = lam*lam * (D - r*r)`` once, and then at each point x only ``R = -((P + (dx*g_x + dy*g_y)) + T)``:
three products and three sums a line instead of the ~40 operations of ``b_j``, its scale, the
product :math:`A_j x` and a per-line estimate.

Its error, rigorously
---------------------
Counting roundings along each term of the sum (standard model, :math:`|\delta| \le u`; ``4*lam``
and ``2*x`` are exact): ``2 vx^2`` takes 4 (square, sum, two outer sums), ``dx * 4 lam vx`` 7 (``p - c``,
``4 lam vx``, ``+ 2x``, the product, its sum, two outer sums), ``dx * 2x`` 6, ``lam^2 dx^2`` 8 (``p - c`` twice,
the square, ``D``'s sum, ``D - r^2``, ``lam*lam``, the product, the outer sum), ``lam^2 r^2`` 5. So

.. math::
    |R - \rho_j(x)| \le \gamma_8 M_j(x) + U, \quad
    M_j(x) = 2\|v\|^2 + |d_x|(4\lambda|v_x| + 2|x_x|) + |d_y|(4\lambda|v_y| + 2|x_y|) + \lambda^2(\|d\|^2 + r_j^2),

with :math:`U` the gradual-underflow allowance (half a subnormal spacing :math:`\eta` per product
that may underflow, times what multiplies it afterwards: at most :math:`(3 + |d_x| + |d_y| +
2\lambda^2)\eta`). A bound for every line at once: :math:`|d_x| \le |p_x| + \max_k |c_{k,x}| =: e_x`
(the same in y) and :math:`r_j \le r_{\max}`, so :math:`M_j(x) \le M(x)`, the same sum with
:math:`e_x, e_y, r_{\max}`: one number per state and point, computed once. Where x is a float
candidate within :math:`\rho_x` of the exact one :math:`x^\ast` (the radius of
``multi_rows``' formulas, the premise of every certificate; 0 for :math:`\tilde u`; a first-order
estimate, as :mod:`cbfverify.multi` documents it, and the one premise here that is not rigorous),
:math:`|\rho_j(x^\ast) - \rho_j(x)| \le \|A_j\|\rho_x \le 2(e_x + e_y)\rho_x`. So with

.. math::
    G(x) = 2\gamma_{12} M(x) + 2(e_x + e_y)\rho_x + (40 + 16\lambda + 8\lambda^2 + 4(e_x + e_y))\eta,

:math:`|R - \rho_j(x^\ast)| \le G(x)` for every line (the factor 2 and :math:`\gamma_{12} > \gamma_8`
cover the roundings of computing :math:`M` and :math:`G` themselves, each at most
:math:`\gamma_{10}` relative on a sum of nonnegative terms). A line is **surely satisfied** at x if
:math:`R < -fG` and **surely violated** if :math:`R > fG`, with ``multi``'s factor :math:`f = 4`;
any other line is *in the band*, and a row that needs its sign is flagged.

The band also covers ``multi_rows``' own estimate at the same candidate
(:math:`e_j \le \gamma_{12}B_j + 16u(|d_x||x_x| + |d_y||x_y|) + \|A_j\|\rho_x`, at most :math:`G`,
since :math:`B_j \le M`), so the outputs of a settled row are those ``fast_rows`` gives the same
candidate: ``u`` and ``error_bound`` are the candidate of ``multi_rows``' formulas (computed by
them: :func:`cbfverify._multi_fast._proj_line`, :func:`cbfverify._multi_fast._vertex_lines`, on
the same line data), and ``active`` is the candidate's own lines and no other, as ``multi_rows``'
rule has it: every other guarded line has :math:`|R| > 4G`, hence :math:`|\rho_j(x^\ast)| > 3G`
and ``multi_rows``' residual more than :math:`2G \ge 2e_j` from zero. The guarded test (16) is
``4*D >= eps``, bit for bit ``fl(||A_j||^2) >= eps`` (``A_j = 2d``: scaling by 4 is exact where
``dx^2`` is normal, which the domain ensures).

What a row needs
----------------
In the domain of :func:`cbfverify._multi_fast.fast_rows` (the same test,
:func:`cbfverify._multi_fast.in_domain`), and one of:

1. every guarded line surely satisfied at :math:`\tilde u`: ``u`` = :math:`\tilde u`, radius 0, no
   active line;
2. :math:`j^\ast`, the surely violated line at :math:`\tilde u` with the largest :math:`R^2/D`
   (the farthest, as :math:`R/\|A\|` ranks them), and every other guarded line surely satisfied at
   :math:`w_{j^\ast}` (finite), whose radius passes the quick test of ``multi_rows``' rule for a
   float answer (:func:`cbfverify._multi_fast._kept_quick`): ``u`` = :math:`w_{j^\ast}`, active
   :math:`\{j^\ast\}`;
3. else :math:`m`, the surely violated line at :math:`w_{j^\ast}` with the largest :math:`R^2/D`, the
   vertex of :math:`\{j^\ast, m\}` (valid, not unsure, finite), every other guarded line surely
   satisfied there, and certificate 3's exclusions (:func:`cbfverify._multi_fast.pair_certified`):
   :math:`j^\ast`'s side holds by the choice of :math:`m` (:math:`w_{j^\ast}` surely violates it);
   :math:`m`'s holds if :math:`\tilde u` surely satisfies :math:`m` or :math:`w_m` surely violates
   :math:`j^\ast`; and the quick test of the rule: ``u`` = the vertex, active its two lines.

Every other row is flagged (its outputs meaningless), as is every row outside the domain.

Where both kernels settle a row by the same certificate they give it the same bits (the same
formulas); on random scenes they settle the same rows (``tests/test_multi_quick.py``). They need
not elsewhere: where two lines tie for :math:`j^\ast` (or m) up to rounding, as near-duplicate
obstacles make them, their residuals may rank them differently, and where a line's residual lies
between the two kernels' bands one calls it sure and the other not; then one may settle a row
(certified) that the other leaves to ``multi_rows``.
Two of the tests above rarely decide anything, and are kept for that agreement: with
:math:`j^\ast` the farthest violated line, :math:`w_m` can
satisfy :math:`j^\ast` only where the two distances tie up to rounding (the minimiser over
both lines is at least as far as line :math:`j^\ast`), so certificate 3's exclusion for m
matters only where rounding misranks them (``tests/test_multi_quick.py`` gives the vertex step
such a ranking); and a projection's radius is at most ~40u of its scale, far inside the rule's
:math:`2^{20}u`, so the rule's quick test in certificate 2 fails only where the full one
(``fast_rows``') passes.
``depth`` 0 and 1 stop after the block phase and after certificates 1-2 (the parts benchmark,
:func:`cbfverify.multi_bench.fast_path_parts`); every depth is a correct first stage, only a
less complete one.
"""

from __future__ import annotations

import math

import numba
import numpy as np

from cbfverify._multi_fast import (
    _FMAX,
    _GAMMA9,
    _GRP,
    _PAD,
    _PX,
    _PY,
    _TX,
    _TY,
    _VX,
    _VY,
    BLOCK,
    _b_bound,
    _ecbf,
    _kept_quick,
    _proj_line,
    _vertex_lines,
    in_domain,
    load_block,
    padded_scene,
    scene_domain,
)

__all__ = ["BLOCK", "DEPTH_FULL", "quick_rows"]

#: ``quick_rows``' ``depth`` as used: certificates 1, 2 and the first vertex step.
DEPTH_FULL = 2

_ETA = 5e-324

# Per-state rows S[row * BLOCK + q] (BLOCK, the lines per pass _GRP and the padding _PAD are
# cbfverify._multi_fast's, as are the first six rows, the inputs, which load_block fills): in the
# domain; 2|v|^2; g = 4 lam v + 2x at the current point; e_x, e_y; the band f G at the current
# point; t surely feasible; j* and its R^2/D; line j*'s centre and radius (gathered); w_{j*} (x, y,
# radius), finite, certified; m and its R^2/D; settled, and the answer (x, y, radius).
(_OK, _P2, _GX, _GY, _EX, _EY, _E, _TOK, _JST, _JD, _CX, _CY, _CR, _WX, _WY, _WR,
 _WF, _WOK, _M, _MD, _SET, _UX, _UY, _UR) = range(_TY + 1, 30)
_NS = 30
# Per-line data _at(L, j, field, q): p - c (x, y), lam^2 (D - r^2), D, guarded (1.0 / 0.0), t's
# sign (-1 surely satisfied or not guarded, 1 surely violated, 0 in the band).
_DX, _DY, _T3, _D, _G, _TS = range(6)
_NF = 6


@numba.njit(cache=True, inline="always")
def _at(L, j, fld, q):  # type: ignore[no-untyped-def]
    """Line ``j``'s field ``fld`` for the block's state ``q``."""
    return L[(j * _NF + fld) * BLOCK + q]


@numba.njit(cache=True, error_model="numpy", inline="always")
def _bound_scale(p2, avx, avy, ax, ay, ex, ey, l4, l2, rm2):  # type: ignore[no-untyped-def]
    """:math:`M(x)` of the module docstring, with ``ax, ay`` = ``|x_x|, |x_y|``."""
    return p2 + ex * (l4 * avx + 2 * ax) + ey * (l4 * avy + 2 * ay) + l2 * ((ex * ex + ey * ey) + rm2)


@numba.njit(cache=True, error_model="numpy", inline="always")
def _band(mst, rho, ex, ey, und, f, gb):  # type: ignore[no-untyped-def]
    """``f G(x)`` (module docstring) from :math:`M(x)`, the candidate's radius and the underflow term ``und``."""
    return f * ((2 * gb * mst + 2 * (ex + ey) * rho) + und)


@numba.njit(cache=True, error_model="numpy")
def underflow_term(lam, cxm, cym, hi):  # type: ignore[no-untyped-def]
    r"""G's underflow allowance for a call: :math:`(40 + 16\lambda + 8\lambda^2 + 4(e_x + e_y))\eta` at its largest.

    In the domain :math:`e_x + e_y \le h + \max|c_x| + \max|c_y|` (:math:`|p| \le h/2` a component),
    so one number bounds every state's; at least the smallest normal number, so that no
    product of the kernel's loops has a subnormal result (such a product costs ~100 cycles on x86
    without flush-to-zero: a per-state underflow term here cost ~13 ns a state at K = 8). It adds at
    most 2.2e-308 to G, whose first term is at least :math:`2\gamma_{12}\lambda^2 r^2 \ge 10^{-135}`.
    """
    und = (40 + 16 * lam + 8 * (lam * lam) + 4 * (hi + cxm + cym)) * _ETA
    return max(und, 2.2250738585072014e-308)


@numba.njit(cache=True, error_model="numpy", inline="always")
def _resid(p2, gx, gy, dx, dy, t3):  # type: ignore[no-untyped-def]
    """:math:`R`, the residual of a line (``dx, dy``, ``t3``) at the point whose ``g`` is ``(gx, gy)``."""
    return -((p2 + (dx * gx + dy * gy)) + t3)


@numba.njit(cache=True, error_model="numpy", inline="always")
def _line_data(px, py, vx, vy, cx, cy, rj, epsj, lam):  # type: ignore[no-untyped-def]
    """Line data of ``multi_rows`` for one obstacle (A, b, b's scale, ||A||, guarded), its operations verbatim."""
    dx = px - cx
    dy = py - cy
    bs = _b_bound(dx, dy, vx, vy, lam, rj) / _GAMMA9
    axj, ayj, bj = _ecbf(dx, dy, vx, vy, lam, rj)
    a2j = axj * axj + ayj * ayj
    return axj, ayj, bj, bs, math.sqrt(a2j), a2j >= epsj


@numba.njit(cache=True, error_model="numpy", inline="always")
def _tl(Lg, i, q, px, py, p2, gx, gy, e, cx, cy, rr, epsj, fj, l2, tok, js, jd):  # type: ignore[no-untyped-def]
    """Line ``i`` of a pass at t: its data into ``Lg``, its sign; the updated accumulators (t feasible, j*, R^2/D)."""
    o = i * _NF * BLOCK
    B = BLOCK
    dx = px - cx
    dy = py - cy
    dd = dx * dx + dy * dy
    t3 = l2 * (dd - rr)
    r = _resid(p2, gx, gy, dx, dy, t3)
    gj = 4.0 * dd >= epsj
    rg = r if gj else -np.inf
    sure = rg < -e
    viol = rg > e
    Lg[o + _DX * B + q] = dx
    Lg[o + _DY * B + q] = dy
    Lg[o + _T3 * B + q] = t3
    Lg[o + _D * B + q] = dd
    Lg[o + _G * B + q] = 1.0 if gj else 0.0
    Lg[o + _TS * B + q] = -1.0 if sure else (1.0 if viol else 0.0)
    d = r * r / dd if viol else -np.inf
    far = d > jd
    return (tok if sure else 0.0), (fj if far else js), (d if far else jd)


@numba.njit(cache=True, error_model="numpy", inline="always")
def _wl(Lg, i, q, p2, gx, gy, e, js, fj, wok, m, md):  # type: ignore[no-untyped-def]
    """Line ``i`` of a pass at w_{j*}: certificate 2's test and the most violated line m (the updated values)."""
    o = i * _NF * BLOCK
    B = BLOCK
    r = _resid(p2, gx, gy, Lg[o + _DX * B + q], Lg[o + _DY * B + q], Lg[o + _T3 * B + q])
    skip = (js == fj) | (Lg[o + _G * B + q] != 1.0)
    rg = -np.inf if skip else r
    viol = rg > e
    d = r * r / Lg[o + _D * B + q] if viol else -np.inf
    far = d > md
    return (wok if rg < -e else 0.0), (fj if far else m), (d if far else md)


@numba.njit(cache=True, error_model="numpy")
def _block(nb, S, L, cen, rad, val, par_ok, lam, lo, hi, f, gb, uu, cxm, cym, rm2, ph, bmax, und):  # type: ignore[no-untyped-def]
    """The block phase: per-line data and t's signs, j*, w_{j*} and its test, m; loops LLVM vectorises."""
    B = BLOCK
    l2 = lam * lam
    l4 = 4 * lam
    for q in range(nb):
        px = S[_PX * B + q]
        py = S[_PY * B + q]
        vx = S[_VX * B + q]
        vy = S[_VY * B + q]
        tx = S[_TX * B + q]
        ty = S[_TY * B + q]
        okq = in_domain(px, py, vx, vy, par_ok, lam, lo, hi, cxm, cym, rm2, ph, bmax)
        S[_OK * B + q] = 1.0 if okq else 0.0
        p2 = 2 * (vx * vx + vy * vy)
        ex = abs(px) + cxm
        ey = abs(py) + cym
        S[_P2 * B + q] = p2
        S[_GX * B + q] = l4 * vx + 2 * tx
        S[_GY * B + q] = l4 * vy + 2 * ty
        S[_EX * B + q] = ex
        S[_EY * B + q] = ey
        S[_E * B + q] = _band(_bound_scale(p2, abs(vx), abs(vy), abs(tx), abs(ty), ex, ey, l4, l2, rm2), 0.0, ex, ey,
                              und, f, gb)
        S[_TOK * B + q] = 1.0
        S[_JST * B + q] = -1.0
        S[_JD * B + q] = -np.inf
    kp = cen.shape[0]
    g0 = 0
    while g0 < kp:
        c0x, c0y, r0, u0 = cen[g0, 0], cen[g0, 1], rad[g0] * rad[g0], val[g0]
        c1x, c1y, r1, u1 = cen[g0 + 1, 0], cen[g0 + 1, 1], rad[g0 + 1] * rad[g0 + 1], val[g0 + 1]
        f0 = float(g0)
        if kp - g0 >= _GRP:
            c2x, c2y, r2, u2 = cen[g0 + 2, 0], cen[g0 + 2, 1], rad[g0 + 2] * rad[g0 + 2], val[g0 + 2]
            c3x, c3y, r3, u3 = cen[g0 + 3, 0], cen[g0 + 3, 1], rad[g0 + 3] * rad[g0 + 3], val[g0 + 3]
            Lg = L[g0 * _NF * B:(g0 + _GRP) * _NF * B]
            for q in range(nb):
                px, py, p2 = S[_PX * B + q], S[_PY * B + q], S[_P2 * B + q]
                gx, gy, e = S[_GX * B + q], S[_GY * B + q], S[_E * B + q]
                tok, js, jd = S[_TOK * B + q], S[_JST * B + q], S[_JD * B + q]
                tok, js, jd = _tl(Lg, 0, q, px, py, p2, gx, gy, e, c0x, c0y, r0, u0, f0, l2, tok, js, jd)
                tok, js, jd = _tl(Lg, 1, q, px, py, p2, gx, gy, e, c1x, c1y, r1, u1, f0 + 1.0, l2, tok, js, jd)
                tok, js, jd = _tl(Lg, 2, q, px, py, p2, gx, gy, e, c2x, c2y, r2, u2, f0 + 2.0, l2, tok, js, jd)
                tok, js, jd = _tl(Lg, 3, q, px, py, p2, gx, gy, e, c3x, c3y, r3, u3, f0 + 3.0, l2, tok, js, jd)
                S[_TOK * B + q] = tok
                S[_JST * B + q] = js
                S[_JD * B + q] = jd
            g0 += _GRP
        else:
            Lg = L[g0 * _NF * B:(g0 + _PAD) * _NF * B]
            for q in range(nb):
                px, py, p2 = S[_PX * B + q], S[_PY * B + q], S[_P2 * B + q]
                gx, gy, e = S[_GX * B + q], S[_GY * B + q], S[_E * B + q]
                tok, js, jd = S[_TOK * B + q], S[_JST * B + q], S[_JD * B + q]
                tok, js, jd = _tl(Lg, 0, q, px, py, p2, gx, gy, e, c0x, c0y, r0, u0, f0, l2, tok, js, jd)
                tok, js, jd = _tl(Lg, 1, q, px, py, p2, gx, gy, e, c1x, c1y, r1, u1, f0 + 1.0, l2, tok, js, jd)
                S[_TOK * B + q] = tok
                S[_JST * B + q] = js
                S[_JD * B + q] = jd
            g0 += _PAD
    # Line j*'s obstacle, gathered (scalar loads), then w_{j*} by multi_rows' formulas in a loop
    # LLVM vectorises, with g and the band at w.
    for q in range(nb):
        jq = int(S[_JST * B + q])
        jj = jq if jq >= 0 else 0
        S[_CX * B + q] = cen[jj, 0]
        S[_CY * B + q] = cen[jj, 1]
        S[_CR * B + q] = rad[jj]
    eps = val[0]
    for q in range(nb):
        vx = S[_VX * B + q]
        vy = S[_VY * B + q]
        tx = S[_TX * B + q]
        ty = S[_TY * B + q]
        axj, ayj, bj, bsj, naj, gj = _line_data(S[_PX * B + q], S[_PY * B + q], vx, vy, S[_CX * B + q],
                                                S[_CY * B + q], S[_CR * B + q], eps, lam)
        wx, wy, wr = _proj_line(axj, ayj, bj, bsj, naj, gj, tx, ty, gb, uu)
        S[_WX * B + q] = wx
        S[_WY * B + q] = wy
        S[_WR * B + q] = wr
        fin = (abs(wx) <= _FMAX) & (abs(wy) <= _FMAX) & (abs(wr) <= _FMAX)
        S[_WF * B + q] = 1.0 if fin else 0.0
        S[_WOK * B + q] = 1.0 if ((S[_JST * B + q] >= 0) & fin) else 0.0
        ex = S[_EX * B + q]
        ey = S[_EY * B + q]
        S[_GX * B + q] = l4 * vx + 2 * wx
        S[_GY * B + q] = l4 * vy + 2 * wy
        S[_E * B + q] = _band(_bound_scale(S[_P2 * B + q], abs(vx), abs(vy), abs(wx), abs(wy), ex, ey, l4, l2, rm2), wr,
                              ex, ey, und, f, gb)
        S[_M * B + q] = -1.0
        S[_MD * B + q] = -np.inf
    g0 = 0
    while g0 < kp:
        f0 = float(g0)
        if kp - g0 >= _GRP:
            Lg = L[g0 * _NF * B:(g0 + _GRP) * _NF * B]
            for q in range(nb):
                p2, gx, gy, e = S[_P2 * B + q], S[_GX * B + q], S[_GY * B + q], S[_E * B + q]
                js, wok, m, md = S[_JST * B + q], S[_WOK * B + q], S[_M * B + q], S[_MD * B + q]
                wok, m, md = _wl(Lg, 0, q, p2, gx, gy, e, js, f0, wok, m, md)
                wok, m, md = _wl(Lg, 1, q, p2, gx, gy, e, js, f0 + 1.0, wok, m, md)
                wok, m, md = _wl(Lg, 2, q, p2, gx, gy, e, js, f0 + 2.0, wok, m, md)
                wok, m, md = _wl(Lg, 3, q, p2, gx, gy, e, js, f0 + 3.0, wok, m, md)
                S[_WOK * B + q] = wok
                S[_M * B + q] = m
                S[_MD * B + q] = md
            g0 += _GRP
        else:
            Lg = L[g0 * _NF * B:(g0 + _PAD) * _NF * B]
            for q in range(nb):
                p2, gx, gy, e = S[_P2 * B + q], S[_GX * B + q], S[_GY * B + q], S[_E * B + q]
                js, wok, m, md = S[_JST * B + q], S[_WOK * B + q], S[_M * B + q], S[_MD * B + q]
                wok, m, md = _wl(Lg, 0, q, p2, gx, gy, e, js, f0, wok, m, md)
                wok, m, md = _wl(Lg, 1, q, p2, gx, gy, e, js, f0 + 1.0, wok, m, md)
                S[_WOK * B + q] = wok
                S[_M * B + q] = m
                S[_MD * B + q] = md
            g0 += _PAD


@numba.njit(cache=True, error_model="numpy")
def _vertex_step(S, L, q, k, cen, rad, eps, lam, f, gb, uu, rm2, exact_rel, check_w, und):  # type: ignore[no-untyped-def]
    """Certificate 3 for state ``q`` of the block (module docstring): (certified, x, y, rho, line 1, line 2)."""
    B = BLOCK
    jst = int(S[_JST * B + q])
    mm = int(S[_M * B + q])
    if jst < 0 or mm < 0 or S[_WF * B + q] != 1.0:
        return False, 0.0, 0.0, 0.0, -1, -1
    px = S[_PX * B + q]
    py = S[_PY * B + q]
    vx = S[_VX * B + q]
    vy = S[_VY * B + q]
    tx = S[_TX * B + q]
    ty = S[_TY * B + q]
    i1 = jst if jst < mm else mm
    j1 = mm if jst < mm else jst
    ax1, ay1, b1, bs1, na1, g1 = _line_data(px, py, vx, vy, cen[i1, 0], cen[i1, 1], rad[i1], eps, lam)
    ax2, ay2, b2, bs2, na2, g2 = _line_data(px, py, vx, vy, cen[j1, 0], cen[j1, 1], rad[j1], eps, lam)
    x, y, rho, ok = _vertex_lines(ax1, ay1, b1, bs1, na1, g1, ax2, ay2, b2, bs2, na2, g2, gb, uu)
    if not ok or not _kept_quick(rho, tx, ty, x, y, exact_rel, uu):
        return False, 0.0, 0.0, 0.0, -1, -1
    l2 = lam * lam
    l4 = 4 * lam
    p2 = S[_P2 * B + q]
    ex = S[_EX * B + q]
    ey = S[_EY * B + q]
    avx = abs(vx)
    avy = abs(vy)
    # Every other guarded line surely satisfied at the vertex.
    gx = l4 * vx + 2 * x
    gy = l4 * vy + 2 * y
    e = _band(_bound_scale(p2, avx, avy, abs(x), abs(y), ex, ey, l4, l2, rm2), rho, ex, ey, und, f, gb)
    for j in range(k):
        if j == i1 or j == j1 or _at(L, j, _G, q) != 1.0:
            continue
        if not (_resid(p2, gx, gy, _at(L, j, _DX, q), _at(L, j, _DY, q), _at(L, j, _T3, q)) < -e):
            return False, 0.0, 0.0, 0.0, -1, -1
    # Certificate 3's exclusions: t surely violates j*; w_{j*} surely violates m (m's choice);
    # m's side: t surely satisfies m, or w_m surely violates j*.
    if check_w and _at(L, mm, _TS, q) != -1.0:
        if mm == i1:
            wx, wy, wr = _proj_line(ax1, ay1, b1, bs1, na1, g1, tx, ty, gb, uu)
        else:
            wx, wy, wr = _proj_line(ax2, ay2, b2, bs2, na2, g2, tx, ty, gb, uu)
        if not (math.isfinite(wx) and math.isfinite(wy) and math.isfinite(wr)):
            return False, 0.0, 0.0, 0.0, -1, -1
        gx = l4 * vx + 2 * wx
        gy = l4 * vy + 2 * wy
        e = _band(_bound_scale(p2, avx, avy, abs(wx), abs(wy), ex, ey, l4, l2, rm2), wr, ex, ey, und, f, gb)
        if not (_resid(p2, gx, gy, _at(L, jst, _DX, q), _at(L, jst, _DY, q), _at(L, jst, _T3, q)) > e):
            return False, 0.0, 0.0, 0.0, -1, -1
    return True, x, y, rho, i1, j1


@numba.njit(cache=True, error_model="numpy")
def quick_rows(pf, vf, tf, centres, radii, lam, u_max, eps, lo, hi, cert, exact_rel, gamma_b, uu, check_w, depth,
               u_out, bound, active, flag):  # type: ignore[no-untyped-def]
    """Certified answers by certificates 1-3 with the one-expression residual (module docstring); the flagged count.

    The arguments and outputs of :func:`cbfverify._multi_fast.fast_rows` (``flag[i]`` True where
    the row is not settled: its other outputs are then meaningless), with ``depth`` 0 (the block
    phase alone, every row flagged), 1 (certificates 1 and 2) or :data:`DEPTH_FULL` (and the
    first vertex step). ``check_w`` False drops certificate 3's exclusion for m (the tests'
    broken certificate).
    """
    n = pf.shape[0]
    k = radii.shape[0]
    f = cert
    gb = gamma_b
    B = BLOCK
    S = np.zeros(_NS * B)
    cen, rad, val = padded_scene(centres, radii, eps)
    L = np.zeros(len(rad) * _NF * B)
    par_ok, cxm, cym, rm2, ph, bmax = scene_domain(centres, radii, lam, u_max, lo, hi)
    und = underflow_term(lam, cxm, cym, hi)
    count = 0
    uf = u_out.reshape(2 * n)
    for s0 in range(0, n, B):
        nb = min(B, n - s0)
        load_block(S, pf, vf, tf, s0, nb)
        _block(nb, S, L, cen, rad, val, par_ok, lam, lo, hi, f, gb, uu, cxm, cym, rm2, ph, bmax, und)
        if depth < 1:
            for q in range(nb):
                flag[s0 + q] = True
            count += nb
            continue
        for q in range(nb):
            tk = S[_TOK * B + q] == 1.0
            tx = S[_TX * B + q]
            ty = S[_TY * B + q]
            wx = S[_WX * B + q]
            wy = S[_WY * B + q]
            wr = S[_WR * B + q]
            quick = _kept_quick(wr, tx, ty, wx, wy, exact_rel, uu)
            st = (S[_OK * B + q] == 1.0) & (tk | ((S[_WOK * B + q] == 1.0) & quick))
            S[_UX * B + q] = tx if tk else wx
            S[_UY * B + q] = ty if tk else wy
            S[_UR * B + q] = 0.0 if tk else wr
            S[_SET * B + q] = 1.0 if st else 0.0
        for q in range(nb):
            uf[2 * (s0 + q)] = S[_UX * B + q]
            uf[2 * (s0 + q) + 1] = S[_UY * B + q]
        for q in range(nb):
            bound[s0 + q] = S[_UR * B + q]
        for q in range(nb):
            flag[s0 + q] = S[_SET * B + q] != 1.0
        # No active line at t; j* alone at w_{j*} (every other guarded line is out of the band).
        active[s0:s0 + nb, :] = False
        for q in range(nb):
            if S[_SET * B + q] == 1.0:
                if S[_TOK * B + q] != 1.0:
                    active[s0 + q, int(S[_JST * B + q])] = True
                continue
            if depth < 2 or S[_OK * B + q] != 1.0 or k < 2:
                count += 1
                continue
            ok, x, y, rho, i1, j1 = _vertex_step(S, L, q, k, cen, rad, eps, lam, f, gb, uu, rm2, exact_rel, check_w,
                                                 und)
            if not ok:
                count += 1
                continue
            i = s0 + q
            flag[i] = False
            u_out[i, 0] = x
            u_out[i, 1] = y
            bound[i] = rho
            active[i, i1] = True
            active[i, j1] = True
    return count
