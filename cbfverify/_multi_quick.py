r"""The first stage of :func:`cbfverify.multi.multi_filter`'s fast path (K >= 2, no disk): one-expression residuals.

:mod:`cbfverify._multi_fast` proves each answer by a *certificate* (its module docstring): the
candidate minimises a relaxation and satisfies every guarded line surely. Deciding "surely"
there costs most of the kernel: every line's :math:`A_j, b_j`, the scale :math:`B_j` of
:math:`b_j`'s error, :math:`\|A_j\|` and a per-line error estimate, at every candidate. This
module makes the same certificates (1: :math:`\tilde u`; 2: the projection :math:`w_{j^\ast}` on
the farthest violated line; 3: the first vertex step, the vertex of :math:`j^\ast` and the line
:math:`m` most violated at :math:`w_{j^\ast}`; then the search's first dual step, with
certificate 4 and the vertices of a third line) with a cheaper test of the same signs, and flags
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
   :math:`j^\ast`; and the quick test of the rule: ``u`` = the vertex, active its two lines;
4. else, where that vertex is valid, not unsure and finite and a line :math:`l` is surely violated
   there (the one with the largest :math:`R^2/D`), the search's first dual step
   (:func:`_dual_batch`): certificate 4 for :math:`\{j^\ast, m, l\}` (``u`` and the radius NaN,
   no active line: the constraint set is empty), else the vertex of :math:`\{j^\ast, l\}`, else that
   of :math:`\{m, l\}`, each with every other guarded line surely satisfied, certificate 3's
   exclusions and the rule's quick test.

Every other row is flagged (its outputs meaningless), as is every row outside the domain.
In certificate 4 the three vertex tests imply the others (t's and the projections'): if
:math:`v_{ac}` surely violates b and :math:`v_{bc}` surely violates a (both valid), no point of
line c satisfies a and b (the points of c satisfying a form a half-line ending at :math:`v_{ac}`,
those satisfying b one ending at :math:`v_{bc}`; a common point would put one end in the other
half-line), so :math:`w_c` is infeasible, and with all three the set is empty (:func:`empty_rows`).
The other tests are kept here, as ``triple_empty`` has them.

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
``depth`` 0, 1 and 2 stop after the block phase, after certificates 1-2 and after the first
vertex step (the parts benchmark, :func:`cbfverify.multi_bench.fast_path_parts`); every depth is
a correct first stage, only a less complete one, and settles what a lower one settles with the
same values.

How the work is laid out
------------------------
States go in blocks of :data:`BLOCK` (64, twice ``_multi_fast``'s): the block phase (:func:`_block`: the
lines' residuals at t, :math:`j^\ast`, :math:`w_{j^\ast}` and its residuals, m) and certificates
1-2 in loops over the block that LLVM vectorises. A line's data (``p - c``, :math:`\lambda^2(D -
r^2)`, the guard) is recomputed wherever a later loop needs it, with the same operations (the
same bits): storing it cost more than computing it. The rows that take the vertex step are
gathered (the state and the obstacles of their lines, no per-line data) into a batch of up to
:data:`VBATCH` rows from several blocks, and that step is made for the whole batch in vector
loops (:func:`_vertex_batch`); the dual step likewise, on its own batch (:data:`DBATCH`). One row
at a time those steps waited on their divisions, square roots and early exits (~130 ns a row at
K = 8); a block's few rows at a time were too few for the vector loops.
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
    _b_bound,
    _ecbf,
    _kept_quick,
    _proj_line,
    _vertex_lines,
    in_domain,
    load_block,
    padded_scene,
    scene_domain,
    write_empty,
)

__all__ = ["BLOCK", "DEPTH_FULL", "EMPTY_MAX_K", "empty_rows", "quick_rows"]

#: States per block of the first stage: 64 (blocks of 32, ``_multi_fast``'s, measured 1.08-1.22x the
#: time at K = 2, 4, 8 and 12, 16 1.34-1.53x, 128 0.97-1.07x: docs/multi_obstacle.md).
BLOCK = 64

#: ``quick_rows``' ``depth`` as used: certificates 1, 2, the first vertex step and the first dual step.
DEPTH_FULL = 3

_ETA = 5e-324

# Per-state rows S[row * BLOCK + q] (this module's BLOCK; the lines per pass _GRP and the padding
# _PAD are cbfverify._multi_fast's, as are the first six rows, the inputs, which load_block fills): in the
# domain; 2|v|^2; g = 4 lam v + 2x at the current point; e_x, e_y; the band f G at the current
# point; t surely feasible; j* and its R^2/D; line j*'s centre and radius (gathered); w_{j*} (x, y,
# radius), finite, certified; m and its R^2/D; settled, and the answer (x, y, radius).
(_OK, _P2, _GX, _GY, _EX, _EY, _E, _TOK, _JST, _JD, _CX, _CY, _CR, _WX, _WY, _WR,
 _WF, _WOK, _M, _MD, _SET, _UX, _UY, _UR) = range(_TY + 1, 30)
_NS = 30
# Per-line data _at(L, j, field, q): t's sign (-1 surely satisfied or not guarded, 1 surely
# violated, 0 in the band), the one field a later pass reads (the others, p - c, lam^2 (D - r^2)
# and the guard, are recomputed where needed: six stores a line cost more than the ~7 operations).
_TS = 0
_NF = 1
# Per-row fields of the vertex step's batch C[fld * VBATCH + c] (_vertex_gather): the
# state (p, v, t, 2|v|^2, e_x, e_y); the obstacles of its two lines i1 < j1; j*'s line data (p - c,
# lam^2 (D - r^2)) for its residual at w_m; the exclusion for m needed (1.0 / 0.0); m == i1; i1, j1;
# g and the band at the vertex; the vertex (x, y, radius) and certified (1.0 / 0.0).
(_CPX, _CPY, _CVX, _CVY, _CTX, _CTY, _CP2, _CEX, _CEY, _C1X, _C1Y, _C1R, _C2X, _C2Y, _C2R, _CJX, _CJY, _CJT, _CTM,
 _CMI, _CI1, _CJ1, _CGX, _CGY, _CE, _CUX, _CUY, _CUR, _COK, _CVOK, _CJS, _CMM, _CLN, _CLD) = range(34)
_NC = 34
# ... and of the dual step's batch D[fld * DBATCH + c] (_dual_gather): the state; lines a = j*,
# b = m and c = l (the line most violated at their vertex): obstacle (x, y, radius) and index;
# for each candidate (the vertex of a and l, that of b and l): x, y, radius, g, band and
# certified so far (1.0 / 0.0); certificate 4 holds (1.0 / 0.0).
(_DPX, _DPY, _DVX, _DVY, _DTX, _DTY, _DP2, _DEX, _DEY, _DAX, _DAY, _DAR, _DAI, _DBX, _DBY, _DBR, _DBI, _DCX, _DCY,
 _DCR, _DCI) = range(21)
_DV1, _DV2 = 21, 28  # a candidate's fields: x, y, radius, g_x, g_y, band, ok (offsets 0-6)
_DEMPTY = 35
_ND = 36
#: Rows of the vertex step's batch (several blocks' rows: enough for its vector loops).
VBATCH = 2 * BLOCK
#: The most lines :func:`empty_rows` takes (a vertex's violated lines are bits of an int64).
EMPTY_MAX_K = 60
#: Rows of the dual step's batch: up to VBATCH rows are added at a time, and it is run from VBATCH rows.
DBATCH = 2 * VBATCH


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
def _line_t(px, py, cx, cy, rr, eps, l2):  # type: ignore[no-untyped-def]
    """A line's ``p - c``, ``D``, ``lam^2 (D - r^2)`` (for :func:`_resid`) and its guard: every pass's operations."""
    dx = px - cx
    dy = py - cy
    dd = dx * dx + dy * dy
    return dx, dy, dd, l2 * (dd - rr), 4.0 * dd >= eps


@numba.njit(cache=True, error_model="numpy", inline="always")
def _tl(Lg, i, q, px, py, p2, gx, gy, e, cx, cy, rr, epsj, fj, l2, tok, js, jd):  # type: ignore[no-untyped-def]
    """Line ``i`` of a pass at t: its sign into ``Lg``; the updated accumulators (t feasible, j*, R^2/D)."""
    o = i * _NF * BLOCK
    B = BLOCK
    dx, dy, dd, t3, gj = _line_t(px, py, cx, cy, rr, epsj, l2)
    r = _resid(p2, gx, gy, dx, dy, t3)
    rg = r if gj else -np.inf
    sure = rg < -e
    viol = rg > e
    Lg[o + _TS * B + q] = -1.0 if sure else (1.0 if viol else 0.0)
    d = r * r / dd if viol else -np.inf
    far = d > jd
    return (tok if sure else 0.0), (fj if far else js), (d if far else jd)


@numba.njit(cache=True, error_model="numpy", inline="always")
def _wl(px, py, cx, cy, rr, epsj, l2, p2, gx, gy, e, js, fj, wok, m, md):  # type: ignore[no-untyped-def]
    """Line ``fj`` at w_{j*}, its data recomputed (``_tl``'s operations): certificate 2's test and m, updated."""
    dx, dy, dd, t3, gj = _line_t(px, py, cx, cy, rr, epsj, l2)
    r = _resid(p2, gx, gy, dx, dy, t3)
    skip = (js == fj) | (not gj)
    rg = -np.inf if skip else r
    viol = rg > e
    d = r * r / dd if viol else -np.inf
    far = d > md
    return (wok if rg < -e else 0.0), (fj if far else m), (d if far else md)


@numba.njit(cache=True, error_model="numpy")
def _block(nb, S, L, cen, rad, val, par_ok, lam, lo, hi, f, gb, uu, cxm, cym, rm2, ph, bmax, und):  # type: ignore[no-untyped-def]
    """The block phase: t's signs, j*, w_{j*} and its test, m; loops LLVM vectorises."""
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
        c0x, c0y, r0, u0 = cen[g0, 0], cen[g0, 1], rad[g0] * rad[g0], val[g0]
        c1x, c1y, r1, u1 = cen[g0 + 1, 0], cen[g0 + 1, 1], rad[g0 + 1] * rad[g0 + 1], val[g0 + 1]
        f0 = float(g0)
        if kp - g0 >= _GRP:
            c2x, c2y, r2, u2 = cen[g0 + 2, 0], cen[g0 + 2, 1], rad[g0 + 2] * rad[g0 + 2], val[g0 + 2]
            c3x, c3y, r3, u3 = cen[g0 + 3, 0], cen[g0 + 3, 1], rad[g0 + 3] * rad[g0 + 3], val[g0 + 3]
            for q in range(nb):
                px, py = S[_PX * B + q], S[_PY * B + q]
                p2, gx, gy, e = S[_P2 * B + q], S[_GX * B + q], S[_GY * B + q], S[_E * B + q]
                js, wok, m, md = S[_JST * B + q], S[_WOK * B + q], S[_M * B + q], S[_MD * B + q]
                wok, m, md = _wl(px, py, c0x, c0y, r0, u0, l2, p2, gx, gy, e, js, f0, wok, m, md)
                wok, m, md = _wl(px, py, c1x, c1y, r1, u1, l2, p2, gx, gy, e, js, f0 + 1.0, wok, m, md)
                wok, m, md = _wl(px, py, c2x, c2y, r2, u2, l2, p2, gx, gy, e, js, f0 + 2.0, wok, m, md)
                wok, m, md = _wl(px, py, c3x, c3y, r3, u3, l2, p2, gx, gy, e, js, f0 + 3.0, wok, m, md)
                S[_WOK * B + q] = wok
                S[_M * B + q] = m
                S[_MD * B + q] = md
            g0 += _GRP
        else:
            for q in range(nb):
                px, py = S[_PX * B + q], S[_PY * B + q]
                p2, gx, gy, e = S[_P2 * B + q], S[_GX * B + q], S[_GY * B + q], S[_E * B + q]
                js, wok, m, md = S[_JST * B + q], S[_WOK * B + q], S[_M * B + q], S[_MD * B + q]
                wok, m, md = _wl(px, py, c0x, c0y, r0, u0, l2, p2, gx, gy, e, js, f0, wok, m, md)
                wok, m, md = _wl(px, py, c1x, c1y, r1, u1, l2, p2, gx, gy, e, js, f0 + 1.0, wok, m, md)
                S[_WOK * B + q] = wok
                S[_M * B + q] = m
                S[_MD * B + q] = md
            g0 += _PAD


@numba.njit(cache=True, error_model="numpy", inline="always")
def _vertex_gather(nb, s0, S, L, C, VI, nv, Q, k, cen, rad, lam, check_w):  # type: ignore[no-untyped-def]
    """The block's rows that take the vertex step appended to the batch ``C`` from row ``nv``; the new ``nv``.

    The rows certificates 1-2 did not settle, in the domain, with ``j*``, ``m`` and a finite
    ``w_{j*}``: compacted without a branch (which rows is unpredictable), then gathered: the
    state, the obstacles of the vertex's lines, line j*'s data, and whether m needs its exclusion.
    """
    B = BLOCK
    V = VBATCH
    l2 = lam * lam
    nc = 0
    for q in range(nb):
        take = ((S[_SET * B + q] != 1.0) & (S[_OK * B + q] == 1.0) & (S[_JST * B + q] >= 0) & (S[_M * B + q] >= 0)
                & (S[_WF * B + q] == 1.0))
        Q[nc] = q
        nc += 1 if take else 0
    if k < 2:
        nc = 0
    for c0 in range(nc):
        q = Q[c0]
        c = nv + c0
        VI[c] = s0 + q
        jst = int(S[_JST * B + q])
        mm = int(S[_M * B + q])
        i1 = jst if jst < mm else mm
        j1 = mm if jst < mm else jst
        C[_CPX * V + c] = S[_PX * B + q]
        C[_CPY * V + c] = S[_PY * B + q]
        C[_CVX * V + c] = S[_VX * B + q]
        C[_CVY * V + c] = S[_VY * B + q]
        C[_CTX * V + c] = S[_TX * B + q]
        C[_CTY * V + c] = S[_TY * B + q]
        C[_CP2 * V + c] = S[_P2 * B + q]
        C[_CEX * V + c] = S[_EX * B + q]
        C[_CEY * V + c] = S[_EY * B + q]
        C[_C1X * V + c] = cen[i1, 0]
        C[_C1Y * V + c] = cen[i1, 1]
        C[_C1R * V + c] = rad[i1]
        C[_C2X * V + c] = cen[j1, 0]
        C[_C2Y * V + c] = cen[j1, 1]
        C[_C2R * V + c] = rad[j1]
        # Line j*'s data for its residual at w_m (_tl's operations).
        djx, djy, _dd, djt, _gj = _line_t(S[_PX * B + q], S[_PY * B + q], cen[jst, 0], cen[jst, 1],
                                          rad[jst] * rad[jst], 0.0, l2)
        C[_CJX * V + c] = djx
        C[_CJY * V + c] = djy
        C[_CJT * V + c] = djt
        # The exclusion for m is needed unless t surely satisfies m.
        C[_CTM * V + c] = 1.0 if (check_w and _at(L, mm, _TS, q) != -1.0) else 0.0
        C[_CMI * V + c] = 1.0 if mm == i1 else 0.0
        C[_CI1 * V + c] = float(i1)
        C[_CJ1 * V + c] = float(j1)
        C[_CJS * V + c] = float(jst)
        C[_CMM * V + c] = float(mm)
    return nv + nc


@numba.njit(cache=True, error_model="numpy")
def _vertex_batch(nv, C, k, cen, rad, eps, lam, f, gb, uu, rm2, exact_rel, und):  # type: ignore[no-untyped-def]
    """Certificate 3 (module docstring) for the ``nv`` rows of the batch ``C`` (:func:`_vertex_gather`).

    The vertex, its rule, its band and the exclusion for m for every row in a loop without
    branches, then each other line's test in a loop over the lines (its data recomputed from the
    obstacle, with ``_block``'s operations: the same bits): both loops LLVM vectorises, over up
    to :data:`VBATCH` rows gathered from several blocks. One row at a time, each waiting on its
    divisions, square roots and early exits, took ~130 ns a row at K = 8; one block's few rows
    at a time were too few for the vector loops. Row ``c`` is certified where
    ``C[_COK * VBATCH + c]`` is 1.0, with the vertex ``C[_CUX]``, ``C[_CUY]``, its radius ``C[_CUR]``
    and its lines ``C[_CI1] < C[_CJ1]``: the same tests on the same values as one row at a time,
    and the candidate of ``multi_rows``' formulas (the same bits).
    """
    V = VBATCH
    l2 = lam * lam
    l4 = 4 * lam
    for c in range(nv):
        px = C[_CPX * V + c]
        py = C[_CPY * V + c]
        vx = C[_CVX * V + c]
        vy = C[_CVY * V + c]
        tx = C[_CTX * V + c]
        ty = C[_CTY * V + c]
        p2 = C[_CP2 * V + c]
        ex = C[_CEX * V + c]
        ey = C[_CEY * V + c]
        ax1, ay1, b1, bs1, na1, g1 = _line_data(px, py, vx, vy, C[_C1X * V + c], C[_C1Y * V + c], C[_C1R * V + c],
                                                eps, lam)
        ax2, ay2, b2, bs2, na2, g2 = _line_data(px, py, vx, vy, C[_C2X * V + c], C[_C2Y * V + c], C[_C2R * V + c],
                                                eps, lam)
        x, y, rho, ok = _vertex_lines(ax1, ay1, b1, bs1, na1, g1, ax2, ay2, b2, bs2, na2, g2, gb, uu)
        kept = _kept_quick(rho, tx, ty, x, y, exact_rel, uu)
        avx = abs(vx)
        avy = abs(vy)
        C[_CGX * V + c] = l4 * vx + 2 * x
        C[_CGY * V + c] = l4 * vy + 2 * y
        C[_CE * V + c] = _band(_bound_scale(p2, avx, avy, abs(x), abs(y), ex, ey, l4, l2, rm2), rho, ex, ey, und, f,
                               gb)
        # Certificate 3's exclusions: t surely violates j*; w_{j*} surely violates m (m's choice);
        # m's side: t surely satisfies m, or w_m (t projected on m) surely violates j*.
        mi = C[_CMI * V + c] == 1.0
        wx, wy, wr = _proj_line(ax1 if mi else ax2, ay1 if mi else ay2, b1 if mi else b2, bs1 if mi else bs2,
                                na1 if mi else na2, g1 if mi else g2, tx, ty, gb, uu)
        wfin = (abs(wx) <= _FMAX) & (abs(wy) <= _FMAX) & (abs(wr) <= _FMAX)
        e2 = _band(_bound_scale(p2, avx, avy, abs(wx), abs(wy), ex, ey, l4, l2, rm2), wr, ex, ey, und, f, gb)
        rj = _resid(p2, l4 * vx + 2 * wx, l4 * vy + 2 * wy, C[_CJX * V + c], C[_CJY * V + c], C[_CJT * V + c])
        okm = (C[_CTM * V + c] != 1.0) | (wfin & (rj > e2))
        C[_CUX * V + c] = x
        C[_CUY * V + c] = y
        C[_CUR * V + c] = rho
        C[_COK * V + c] = 1.0 if (ok & kept & okm) else 0.0
        C[_CVOK * V + c] = 1.0 if ok else 0.0
        C[_CLN * V + c] = -1.0
        C[_CLD * V + c] = -np.inf
    # Every other guarded line surely satisfied at the vertex; else l, the surely violated line
    # with the largest R^2/D (the dual step's line).
    for j in range(k):
        cx = cen[j, 0]
        cy = cen[j, 1]
        rr = rad[j] * rad[j]
        fj = float(j)
        for c in range(nv):
            dx, dy, dd, t3, gj = _line_t(C[_CPX * V + c], C[_CPY * V + c], cx, cy, rr, eps, l2)
            r = _resid(C[_CP2 * V + c], C[_CGX * V + c], C[_CGY * V + c], dx, dy, t3)
            e = C[_CE * V + c]
            skip = (C[_CI1 * V + c] == fj) | (C[_CJ1 * V + c] == fj) | (not gj)
            C[_COK * V + c] = C[_COK * V + c] if (skip | (r < -e)) else 0.0
            d = r * r / dd if ((not skip) & (r > e)) else -np.inf
            far = d > C[_CLD * V + c]
            C[_CLN * V + c] = fj if far else C[_CLN * V + c]
            C[_CLD * V + c] = d if far else C[_CLD * V + c]


@numba.njit(cache=True, error_model="numpy", inline="always")
def _vertex_out(nv, C, VI, u_out, bound, active, flag):  # type: ignore[no-untyped-def]
    """The batch's certified rows written out (:func:`_vertex_batch`); their number."""
    V = VBATCH
    done = 0
    for c in range(nv):
        if C[_COK * V + c] != 1.0:
            continue
        i = VI[c]
        done += 1
        flag[i] = False
        u_out[i, 0] = C[_CUX * V + c]
        u_out[i, 1] = C[_CUY * V + c]
        bound[i] = C[_CUR * V + c]
        active[i, int(C[_CI1 * V + c])] = True
        active[i, int(C[_CJ1 * V + c])] = True
    return done


@numba.njit(cache=True, error_model="numpy", inline="always")
def _dual_gather(nv, C, VI, D, DI, nd, cen, rad):  # type: ignore[no-untyped-def]
    """The vertex batch's rows that take the dual step appended to ``D`` from row ``nd``; the new ``nd``.

    Those whose vertex is valid, not unsure and finite but not certified, with a line l surely
    violated there (:func:`_vertex_batch`): the state, and lines j*, m and l (obstacle, index).
    """
    V = VBATCH
    W = DBATCH
    for c in range(nv):
        if not ((C[_COK * V + c] != 1.0) & (C[_CVOK * V + c] == 1.0) & (C[_CLN * V + c] >= 0.0)):
            continue
        DI[nd] = VI[c]
        for src, dst in ((_CPX, _DPX), (_CPY, _DPY), (_CVX, _DVX), (_CVY, _DVY), (_CTX, _DTX), (_CTY, _DTY),
                         (_CP2, _DP2), (_CEX, _DEX), (_CEY, _DEY)):
            D[dst * W + nd] = C[src * V + c]
        for src, dst in ((_CJS, _DAX), (_CMM, _DBX), (_CLN, _DCX)):
            j = int(C[src * V + c])
            D[dst * W + nd] = cen[j, 0]
            D[(dst + 1) * W + nd] = cen[j, 1]
            D[(dst + 2) * W + nd] = rad[j]
            D[(dst + 3) * W + nd] = float(j)
        nd += 1
    return nd


@numba.njit(cache=True, error_model="numpy", inline="always")
def _point(x, y, rho, vx, vy, p2, ex, ey, l4, l2, rm2, und, f, gb):  # type: ignore[no-untyped-def]
    """A candidate's ``g`` and band ``f G`` (module docstring), with ``_block``'s operations."""
    return (l4 * vx + 2 * x, l4 * vy + 2 * y,
            _band(_bound_scale(p2, abs(vx), abs(vy), abs(x), abs(y), ex, ey, l4, l2, rm2), rho, ex, ey, und, f, gb))


@numba.njit(cache=True, error_model="numpy", inline="always")
def _sorted_vertex(i, axi, ayi, bi, bsi, nai, gi, j, axj, ayj, bj, bsj, naj, gj, gb, uu):  # type: ignore[no-untyped-def]
    """The vertex of lines ``i`` and ``j`` (their data) in index order, as ``multi_rows`` takes it (no branch)."""
    s = i < j
    return _vertex_lines(axi if s else axj, ayi if s else ayj, bi if s else bj, bsi if s else bsj, nai if s else naj,
                         gi if s else gj, axj if s else axi, ayj if s else ayi, bj if s else bi, bsj if s else bsi,
                         naj if s else nai, gj if s else gi, gb, uu)


@numba.njit(cache=True, error_model="numpy", inline="always")
def _put(D, fld, c, x, y, rho, gx, gy, e, ok):  # type: ignore[no-untyped-def]
    """A candidate's fields into the dual batch."""
    W = DBATCH
    D[fld * W + c] = x
    D[(fld + 1) * W + c] = y
    D[(fld + 2) * W + c] = rho
    D[(fld + 3) * W + c] = gx
    D[(fld + 4) * W + c] = gy
    D[(fld + 5) * W + c] = e
    D[(fld + 6) * W + c] = 1.0 if ok else 0.0


@numba.njit(cache=True, error_model="numpy", inline="always")
def _test(D, fld, c, p2, dx, dy, t3, skip):  # type: ignore[no-untyped-def]
    """A line (``dx, dy, t3``) at candidate ``fld`` of row ``c``: the candidate stays "ok" only if surely satisfied."""
    W = DBATCH
    r = _resid(p2, D[(fld + 3) * W + c], D[(fld + 4) * W + c], dx, dy, t3)
    D[(fld + 6) * W + c] = D[(fld + 6) * W + c] if (skip | (r < -D[(fld + 5) * W + c])) else 0.0


@numba.njit(cache=True, error_model="numpy")
def _dual_batch(nd, D, k, eps, cen, rad, lam, f, gb, uu, rm2, exact_rel, check_w, und):  # type: ignore[no-untyped-def]
    r"""The first dual step (the search of :mod:`cbfverify._multi_fast`) for the ``nd`` rows of ``D``.

    Lines a = :math:`j^\ast`, b = m, whose vertex is not the minimiser, and l, surely violated at
    that vertex. Tried as ``_multi_fast``'s ``_search`` tries them, each with its full certificate
    made by this module's sure tests: certificate 4 for the three lines (every one of their seven
    candidates surely violates one of them), then the vertex of a and l, then that of b and l
    (certificate 3 with its exclusions); the first that holds is the answer. ``_search`` tries
    :math:`w_l` before the vertices; here it is not a candidate: :math:`j^\ast` is the violated
    line farthest from t, so the minimiser is at least that far from t and :math:`w_l`, nearer,
    violates :math:`j^\ast`, except where rounding misranks two lines at a tie (left to
    ``fast_rows``). Every candidate is computed for every row (no branch), then every other
    line's test in a loop over the lines (its data recomputed, ``_block``'s operations); t's sign
    on the three lines is recomputed the same way (the same bits as the block's).
    """
    W = DBATCH
    l2 = lam * lam
    l4 = 4 * lam
    for c in range(nd):
        px = D[_DPX * W + c]
        py = D[_DPY * W + c]
        vx = D[_DVX * W + c]
        vy = D[_DVY * W + c]
        tx = D[_DTX * W + c]
        ty = D[_DTY * W + c]
        p2 = D[_DP2 * W + c]
        ex = D[_DEX * W + c]
        ey = D[_DEY * W + c]
        ia = D[_DAI * W + c]
        ib = D[_DBI * W + c]
        ic = D[_DCI * W + c]
        ra = D[_DAR * W + c]
        rb = D[_DBR * W + c]
        rc = D[_DCR * W + c]
        dxa, dya, _da, t3a, ga = _line_t(px, py, D[_DAX * W + c], D[_DAY * W + c], ra * ra, eps, l2)
        dxb, dyb, _db, t3b, gb_ = _line_t(px, py, D[_DBX * W + c], D[_DBY * W + c], rb * rb, eps, l2)
        dxc, dyc, _dc, t3c, gc = _line_t(px, py, D[_DCX * W + c], D[_DCY * W + c], rc * rc, eps, l2)
        # t's signs (_tl's): surely violated, surely satisfied or not guarded.
        gtx, gty, et = _point(tx, ty, 0.0, vx, vy, p2, ex, ey, l4, l2, rm2, und, f, gb)
        rta = _resid(p2, gtx, gty, dxa, dya, t3a) if ga else -np.inf
        rtb = _resid(p2, gtx, gty, dxb, dyb, t3b) if gb_ else -np.inf
        rtc = _resid(p2, gtx, gty, dxc, dyc, t3c) if gc else -np.inf
        va, vb, vc = rta > et, rtb > et, rtc > et
        sa, sb, sc = rta < -et, rtb < -et, rtc < -et
        a0, a1, a2, a3, a4, a5 = _line_data(px, py, vx, vy, D[_DAX * W + c], D[_DAY * W + c], ra, eps, lam)
        b0, b1, b2, b3, b4, b5 = _line_data(px, py, vx, vy, D[_DBX * W + c], D[_DBY * W + c], rb, eps, lam)
        c0, c1, c2, c3, c4, c5 = _line_data(px, py, vx, vy, D[_DCX * W + c], D[_DCY * W + c], rc, eps, lam)
        # The three projections of t, each with its g and band.
        wax, way, war = _proj_line(a0, a1, a2, a3, a4, a5, tx, ty, gb, uu)
        wbx, wby, wbr = _proj_line(b0, b1, b2, b3, b4, b5, tx, ty, gb, uu)
        wcx, wcy, wcr = _proj_line(c0, c1, c2, c3, c4, c5, tx, ty, gb, uu)
        fa = (abs(wax) <= _FMAX) & (abs(way) <= _FMAX) & (abs(war) <= _FMAX)
        fb = (abs(wbx) <= _FMAX) & (abs(wby) <= _FMAX) & (abs(wbr) <= _FMAX)
        fc = (abs(wcx) <= _FMAX) & (abs(wcy) <= _FMAX) & (abs(wcr) <= _FMAX)
        gax, gay, ea = _point(wax, way, war, vx, vy, p2, ex, ey, l4, l2, rm2, und, f, gb)
        gbx, gby, eb = _point(wbx, wby, wbr, vx, vy, p2, ex, ey, l4, l2, rm2, und, f, gb)
        gcx, gcy, ec = _point(wcx, wcy, wcr, vx, vy, p2, ex, ey, l4, l2, rm2, und, f, gb)
        # The three vertices.
        abx, aby, abr, abok = _sorted_vertex(ia, a0, a1, a2, a3, a4, a5, ib, b0, b1, b2, b3, b4, b5, gb, uu)
        acx, acy, acr, acok = _sorted_vertex(ia, a0, a1, a2, a3, a4, a5, ic, c0, c1, c2, c3, c4, c5, gb, uu)
        bcx, bcy, bcr, bcok = _sorted_vertex(ib, b0, b1, b2, b3, b4, b5, ic, c0, c1, c2, c3, c4, c5, gb, uu)
        gabx, gaby, eab = _point(abx, aby, abr, vx, vy, p2, ex, ey, l4, l2, rm2, und, f, gb)
        gacx, gacy, eac = _point(acx, acy, acr, vx, vy, p2, ex, ey, l4, l2, rm2, und, f, gb)
        gbcx, gbcy, ebc = _point(bcx, bcy, bcr, vx, vy, p2, ex, ey, l4, l2, rm2, und, f, gb)
        # Surely violated: line b at w_a, and so on.
        b_wa = _resid(p2, gax, gay, dxb, dyb, t3b) > ea
        c_wa = _resid(p2, gax, gay, dxc, dyc, t3c) > ea
        a_wb = _resid(p2, gbx, gby, dxa, dya, t3a) > eb
        c_wb = _resid(p2, gbx, gby, dxc, dyc, t3c) > eb
        a_wc = _resid(p2, gcx, gcy, dxa, dya, t3a) > ec
        b_wc = _resid(p2, gcx, gcy, dxb, dyb, t3b) > ec
        a_bc = _resid(p2, gbcx, gbcy, dxa, dya, t3a) > ebc
        b_ac = _resid(p2, gacx, gacy, dxb, dyb, t3b) > eac
        c_ab = _resid(p2, gabx, gaby, dxc, dyc, t3c) > eab
        # Certificate 4 (_multi_fast.triple_empty): t surely violates one of the three; each
        # projection surely violates one of the two other lines, whose vertex surely violates it.
        empty = ((va | vb | vc) & (fa & (b_wa | c_wa) & bcok & a_bc) & (fb & (a_wb | c_wb) & acok & b_ac)
                 & (fc & (a_wc | b_wc) & abok & c_ab))
        D[_DEMPTY * W + c] = 1.0 if empty else 0.0
        # The candidates' own tests; every other line's test follows. Certificate 3's
        # exclusions (_multi_fast.pair_certified): t surely violates one of the two lines, and
        # for each, t surely satisfies it or its projection surely violates the other.
        pac = ((va | vc) & ((sa | (not check_w)) | (fa & c_wa)) & ((sc | (not check_w)) | (fc & a_wc)))
        pbc = ((vb | vc) & ((sb | (not check_w)) | (fb & c_wb)) & ((sc | (not check_w)) | (fc & b_wc)))
        _put(D, _DV1, c, acx, acy, acr, gacx, gacy, eac,
             acok & pac & _kept_quick(acr, tx, ty, acx, acy, exact_rel, uu))
        _put(D, _DV2, c, bcx, bcy, bcr, gbcx, gbcy, ebc,
             bcok & pbc & _kept_quick(bcr, tx, ty, bcx, bcy, exact_rel, uu))
    # Every other guarded line surely satisfied at each candidate.
    for j in range(k):
        cx = cen[j, 0]
        cy = cen[j, 1]
        rr = rad[j] * rad[j]
        fj = float(j)
        for c in range(nd):
            dx, dy, _dd, t3, gj = _line_t(D[_DPX * W + c], D[_DPY * W + c], cx, cy, rr, eps, l2)
            p2 = D[_DP2 * W + c]
            own_a = D[_DAI * W + c] == fj
            own_b = D[_DBI * W + c] == fj
            own_c = D[_DCI * W + c] == fj
            _test(D, _DV1, c, p2, dx, dy, t3, own_a | own_c | (not gj))
            _test(D, _DV2, c, p2, dx, dy, t3, own_b | own_c | (not gj))


@numba.njit(cache=True, error_model="numpy", inline="always")
def _dual_out(nd, D, DI, u_out, bound, active, flag):  # type: ignore[no-untyped-def]
    """The dual batch's settled rows written out (:func:`_dual_batch`, in ``_search``'s order); their number."""
    W = DBATCH
    done = 0
    for c in range(nd):
        i = DI[c]
        if D[_DEMPTY * W + c] == 1.0:
            done += 1
            write_empty(i, active.shape[1], u_out, bound, active, flag)
            continue
        for fld, la, lb in ((_DV1, _DAI, _DCI), (_DV2, _DBI, _DCI)):
            if D[(fld + 6) * W + c] == 1.0:
                done += 1
                flag[i] = False
                u_out[i, 0] = D[fld * W + c]
                u_out[i, 1] = D[(fld + 1) * W + c]
                bound[i] = D[(fld + 2) * W + c]
                active[i, int(D[la * W + c])] = True
                active[i, int(D[lb * W + c])] = True
                break
    return done


@numba.njit(cache=True, error_model="numpy")
def quick_rows(pf, vf, tf, centres, radii, lam, u_max, eps, lo, hi, cert, exact_rel, gamma_b, uu, check_w, depth,
               u_out, bound, active, flag):  # type: ignore[no-untyped-def]
    """Certified answers by certificates 1-4 with the one-expression residual (module docstring); the flagged count.

    The arguments and outputs of :func:`cbfverify._multi_fast.fast_rows` (``flag[i]`` True where
    the row is not settled: its other outputs are then meaningless), with ``depth`` 0 (the block
    phase alone, every row flagged), 1 (certificates 1 and 2), 2 (and the first vertex step) or
    :data:`DEPTH_FULL` (and the first dual step, with certificate 4). ``check_w`` False drops
    certificate 3's exclusions that test a projection (the tests' broken certificate).
    """
    n = pf.shape[0]
    k = radii.shape[0]
    f = cert
    gb = gamma_b
    B = BLOCK
    S = np.zeros(_NS * B)
    cen, rad, val = padded_scene(centres, radii, eps)
    L = np.zeros(len(rad) * _NF * B)
    C = np.zeros(_NC * VBATCH)
    VI = np.zeros(VBATCH, np.int64)
    Q = np.zeros(B, np.int64)
    nv = 0
    D = np.zeros(_ND * DBATCH)
    DI = np.zeros(DBATCH, np.int64)
    nd = 0
    par_ok, cxm, cym, rm2, ph, bmax = scene_domain(centres, radii, lam, u_max, lo, hi)
    und = underflow_term(lam, cxm, cym, hi)
    count = 0
    uf = u_out.reshape(2 * n)
    for s0 in range(0, n, B):
        nb = min(B, n - s0)
        load_block(S, pf, vf, tf, s0, nb, B)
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
        # Without a branch (which rows are settled, and how, is unpredictable): the row was just
        # cleared, so writing False at line 0 or at j* changes nothing where the row is not w_{j*}'s.
        nset = 0
        for q in range(nb):
            st = S[_SET * B + q] == 1.0
            jq = int(S[_JST * B + q])
            nset += 1 if st else 0
            active[s0 + q, jq if jq >= 0 else 0] = st & (S[_TOK * B + q] != 1.0)
        count += nb - nset
        if depth < 2:
            continue
        nv = _vertex_gather(nb, s0, S, L, C, VI, nv, Q, k, cen, rad, lam, check_w)
        if nv > VBATCH - B or (s0 + B >= n and nv > 0):
            # The vertex batch (and the dual step's batch, from VBATCH rows or at the end).
            _vertex_batch(nv, C, k, cen, rad, eps, lam, f, gb, uu, rm2, exact_rel, und)
            count -= _vertex_out(nv, C, VI, u_out, bound, active, flag)
            if depth >= 3:
                nd = _dual_gather(nv, C, VI, D, DI, nd, cen, rad)
            nv = 0
        if nd > VBATCH or (s0 + B >= n and nd > 0):
            _dual_batch(nd, D, k, eps, cen, rad, lam, f, gb, uu, rm2, exact_rel, check_w, und)
            count -= _dual_out(nd, D, DI, u_out, bound, active, flag)
            nd = 0
    return count


@numba.njit(cache=True, error_model="numpy")
def empty_rows(pf, vf, rows, centres, radii, lam, u_max, eps, lo, hi, cert, gamma_b, uu, u_out, bound, active,
               flag):  # type: ignore[no-untyped-def]
    r"""Certificate 4 over every triple of lines for the states ``rows`` (those the fast path left); the number settled.

    ``_multi_fast``'s certificate 4 tests one triple, the one its search reaches; here every
    triple of guarded lines a < b < c is tested, with this module's sure tests: each of the three
    vertices (valid, not unsure, finite) surely violates the third line. Then the three lines'
    half-planes have an empty intersection P: the points of line c satisfying a form a half-line
    ending at :math:`v_{ac}`, those satisfying b one ending at :math:`v_{bc}`, and a common point
    would put one end in the other half-line, but :math:`v_{ac}` violates b and :math:`v_{bc}`
    violates a; so no point of c is in P, nor, likewise, of a or b. A nonempty P (an intersection
    of half-planes, not the plane) has boundary points, each on one of the three lines and in P:
    so P is empty, and so is the constraint set, inside it. (This also shows that
    ``triple_empty``'s other tests, t's and the projections', follow from its vertex tests.) The
    row is settled as ``fast_rows`` settles its certificate 4 (``u`` and the bound NaN, no active
    line, ``flag`` False). Rows outside the domain of the first stage
    (:func:`cbfverify._multi_fast.in_domain`), or with more than :data:`EMPTY_MAX_K` lines, are
    left as they are. Per row :math:`O(K^3)`: for the few rows the fast path leaves (0.06 % of the
    bench states at K = 8, most with an empty set, which ``multi_rows`` took ~4 us each to show).
    """
    k = radii.shape[0]
    if k < 3 or k > EMPTY_MAX_K:
        return 0
    f = cert
    gb = gamma_b
    l2 = lam * lam
    l4 = 4 * lam
    par_ok, cxm, cym, rm2, ph, bmax = scene_domain(centres, radii, lam, u_max, lo, hi)
    und = underflow_term(lam, cxm, cym, hi)
    ld = np.empty((k, 5))
    lt = np.empty((k, 3))
    gd = np.zeros(k, np.bool_)
    vm = np.zeros((k, k), np.int64)  # bit l of vm[a, b]: the vertex of a and b surely violates l
    settled = 0
    for i in rows:
        px = pf[i, 0]
        py = pf[i, 1]
        vx = vf[i, 0]
        vy = vf[i, 1]
        if not in_domain(px, py, vx, vy, par_ok, lam, lo, hi, cxm, cym, rm2, ph, bmax):
            continue
        p2 = 2 * (vx * vx + vy * vy)
        ex = abs(px) + cxm
        ey = abs(py) + cym
        for j in range(k):
            dx, dy, _dd, t3, _gj = _line_t(px, py, centres[j, 0], centres[j, 1], radii[j] * radii[j], eps, l2)
            lt[j, 0] = dx
            lt[j, 1] = dy
            lt[j, 2] = t3
            ax, ay, b, bs, na, gg = _line_data(px, py, vx, vy, centres[j, 0], centres[j, 1], radii[j], eps, lam)
            ld[j, 0] = ax
            ld[j, 1] = ay
            ld[j, 2] = b
            ld[j, 3] = bs
            ld[j, 4] = na
            gd[j] = gg
        for a in range(k):
            for b in range(a + 1, k):
                x, y, rho, ok = _vertex_lines(ld[a, 0], ld[a, 1], ld[a, 2], ld[a, 3], ld[a, 4], gd[a], ld[b, 0],
                                              ld[b, 1], ld[b, 2], ld[b, 3], ld[b, 4], gd[b], gb, uu)
                bits = 0
                if ok:
                    gx, gy, e = _point(x, y, rho, vx, vy, p2, ex, ey, l4, l2, rm2, und, f, gb)
                    for j in range(k):
                        if j != a and j != b and _resid(p2, gx, gy, lt[j, 0], lt[j, 1], lt[j, 2]) > e:
                            bits |= np.int64(1) << j
                vm[a, b] = bits
        found = False
        for a in range(k):
            for b in range(a + 1, k):
                if vm[a, b] == 0:
                    continue
                for c in range(b + 1, k):
                    if ((vm[a, b] >> c) & 1) == 1 and ((vm[a, c] >> b) & 1) == 1 and ((vm[b, c] >> a) & 1) == 1:
                        found = True
                        break
                if found:
                    break
            if found:
                break
        if found:
            settled += 1
            write_empty(i, k, u_out, bound, active, flag)
    return settled
