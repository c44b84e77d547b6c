r"""A KKT-certified fast path for :func:`cbfverify.multi.multi_filter` with K >= 2 and no disk.

:func:`cbfverify._multi_kernels.multi_rows` builds all :math:`1 + K + K(K-1)/2` candidates of a
state and classifies them; :func:`fast_rows` instead walks a few steps of a dual active-set
search (:math:`O(K)` each) and keeps its answer only where a *certificate* proves it is the
minimiser. Every row it cannot certify is flagged, and :func:`cbfverify.multi.multi_filter` runs
the unchanged ``multi_rows`` (and, after it, the unchanged exact selection) on the flagged rows.

The problem and the certificate
-------------------------------
:math:`u^\star = \arg\min_u \|u - \tilde u\|^2` s.t. :math:`A_j u \ge b_j` for :math:`j \in G` (the
guarded lines, :math:`\mathrm{fl}(\|A_j\|^2) \ge \epsilon`). The objective is strictly convex and
the constraints linear, so the KKT conditions are necessary and sufficient and a KKT point is
*the* minimiser; more usefully: **if** :math:`x` **minimises a relaxation** (the problem over a
subset :math:`S \subseteq G` of the constraints) **and is feasible for all of** :math:`G`, **it is**
:math:`u^\star` (every feasible point is feasible for the relaxation, so none is nearer than
:math:`x`, and the minimiser is unique). Three certificates use this:

1. :math:`\tilde u` satisfies every guarded line: it minimises the relaxation :math:`S = \emptyset`.
2. :math:`w_j = \tilde u + \mu_j A_j` (the projection onto line j, :math:`\mu_j = (b_j - A_j\tilde u)/
   \|A_j\|^2`) with :math:`\tilde u` violating j: :math:`\mu_j > 0` is a KKT multiplier of
   :math:`S = \{j\}` (:math:`w_j - \tilde u = \mu_j A_j`, line j tight), so :math:`w_j` minimises that
   relaxation; if it satisfies every other guarded line, :math:`w_j = u^\star`.
3. The vertex :math:`v_{ij}` of two non-parallel lines. The relaxation :math:`S = \{i, j\}` is
   nonempty (the lines cross) and its minimiser :math:`m` has an active set :math:`I \subseteq
   \{i, j\}`: :math:`IN = \emptyset` means :math:`m = \tilde u`, excluded if :math:`\tilde u` violates i or
   j; :math:`IN = \{i\}` means :math:`m = w_i` with a multiplier :math:`\ge 0`, i.e. :math:`A_i \tilde u \le
   b_i`, excluded if :math:`\tilde u` satisfies i strictly *or* :math:`w_i` violates j (then :math:`w_i`
   is not feasible for the relaxation); the same for :math:`\{j\}`; what is left is :math:`IN = \{i,
   j\}`, the only point on both lines, :math:`v_{ij}`. So, with those exclusions, :math:`v_{ij}`
   minimises the relaxation, and if it satisfies every other guarded line, :math:`v_{ij} = u^\star`.

4. Emptiness: if a relaxation to three lines is nonempty, its minimiser is one of its seven
   candidates (:math:`\tilde u`, three projections, three vertices; the theorem of
   :mod:`cbfverify.multi`) and satisfies the three lines; so if every one of the seven violates
   one of the three (every vertex existing), the relaxation is empty, and so is the constraint
   set, which it contains (:func:`triple_empty`).

Lines outside :math:`G` are not constraints and are ignored.

In floating point each test is made *surely*, with the first-order error estimates of
:mod:`cbfverify.multi` and its safety factor ``f = 4``: for a candidate :math:`x` of radius
:math:`\rho_x` (0 for :math:`\tilde u`, the problem's data), the residual :math:`r = b_j - A_j x` with
:math:`e = \|A_j\|\rho_x + \gamma_{12} B_j + 8u(|A_{j,x} x| + |A_{j,y} y|)` is *surely satisfied* if
:math:`r < -f e` and *surely violated* if :math:`r > f e` (the exact candidate, within
:math:`\rho_x` of the float one, then has a residual of that sign against the exact line). A
vertex must be valid (both lines guarded, :math:`\det \ne 0`) and not ``unsure``
(:math:`|\det| \le` its error: the exact lines might be parallel); every candidate must be
finite. These are the estimates on which ``multi_rows`` already rests its float decisions (not
rigorous bounds: checked by ``multi-kkt`` and the tests, as the module docstring of
:mod:`cbfverify.multi` says); the certificate adds no other assumption.

Each candidate is computed by the formulas of ``multi_rows`` verbatim (the same operations in
the same order, the vertex of lines ``i < j`` as ``multi_rows`` orders them), so a certified
answer is, bit for bit, the float value ``multi_rows`` has for that candidate. The output row:
``u`` that candidate, ``error_bound`` its radius :math:`\rho` (the exact minimiser *is* the exact
candidate, within :math:`\rho`; 0 for :math:`\tilde u`), ``active`` by the formula of ``multi_rows``
(the lines the candidate lies on, and the guarded lines whose residual is within :math:`e`),
``feasible`` True. ``multi_rows``' rule for keeping a float answer is applied unchanged: if
:math:`\rho > 2^{20} u S` (its scale :math:`S`), the row is flagged (and ``multi_rows`` then sends it
to the exact selection as it would have). ``multi_rows`` may choose another candidate within
the error bounds, and reports a bound that also covers its competitors, so the two paths agree
within ``bound_fast + bound_rows`` but not bit for bit (``tests/test_multi_fast.py``).

The search (any heuristic would do: only the certificate decides)
-----------------------------------------------------------------
Residuals of :math:`\tilde u`; if none is violated, certificate 1. Else the surely violated
line :math:`j^\ast` farthest from :math:`\tilde u` (largest :math:`r/\|A\|`): :math:`w_{j^\ast}`, tested
against every line; if some is violated, the most violated one :math:`m` (largest
:math:`r/\|A\|` at :math:`w_{j^\ast}`) gives the active set :math:`\{j^\ast, m\}` and :math:`v_{j^\ast m}`
(certificate 3, building :math:`w_m` only if its exclusion needs it). If that vertex violates a
line :math:`l`, one more dual step: the minimiser of the relaxation with :math:`l` added has
:math:`l` active, so :math:`w_l`, then the vertices of :math:`l` with the two previous lines, are
tried in turn, each with its full certificate; before each such step the three lines (the
vertex's two and :math:`l`) are tested for certificate 4. Up to :data:`MAX_STEPS` such steps; any
ambiguity (a residual neither surely satisfied nor surely violated where the search needs a
sign), a non-finite candidate, or no certified candidate flags the row.
"""

from __future__ import annotations

import math

import numba
import numpy as np
from numpy.typing import NDArray

from cbfverify._kernels import _ecbf
from cbfverify._multi_kernels import _GAMMA9, _b_bound

__all__ = ["BLOCK", "MAX_STEPS", "fallback_fraction", "fast_rows", "pair_certified", "triple_empty"]

#: Dual active-set steps after the vertex of the first two lines (each adds one violated line).
MAX_STEPS = 2


#: States per block: the per-line data of a block is computed first, in loops over the block's
#: states that LLVM vectorises (measured ~5x faster than the state-by-state loop at K = 8), then
#: each state's search reads its column.
BLOCK = 64

# Fields of the per-line float data D[field, line, state of the block]: A_x, A_y, b, the scale
# B_j, ||A_j||^2 where guarded (else 1: the divisor of the multiplier), ||A_j||, ||A_j|| where
# guarded (else 1), ||A_j||_1, B_j / ||A_j||, and t's residual over ||A_j||. One array (and one
# integer array, IN) rather than twenty: numba increfs and decrefs every array an inlined helper
# receives, and with twenty arrays the atomic counts cost more than the search itself.
_AX, _AY, _B, _BS, _A2G, _NA, _SNA, _A1, _SL, _TD = range(10)
_NF = 10
# Fields of the integer data IN[field, line, state]: the sign of the line at t (-1 surely
# satisfied or not guarded, 1 surely violated, 0 neither), whether the line is guarded (16),
# whether it is active at t (multi_rows' test with radius 0).
_TS, _G, _TACT = range(3)
_NI = 3


@numba.njit(cache=True, error_model="numpy", inline="always")
def _mag(a, lo, hi):  # type: ignore[no-untyped-def]
    """``_multi_kernels._mag_ok`` with ``&``/``|`` (the same truth value; no short-circuit branch to vectorise)."""
    m = abs(a)
    return (m == 0) | ((m >= lo) & (m <= hi))


@numba.njit(cache=True, error_model="numpy", inline="always")
def _kept(crho, tx, ty, cx, cy, bsl, bng, exact_rel, uu):  # type: ignore[no-untyped-def]
    """``multi_rows``' rule for keeping a float answer: its radius within 2^20 u S (its scale S, the same operations).

    Never applied with at most one guarded line (``multi_rows``' ``single`` rows are always kept).
    """
    sc = max(abs(tx) + abs(ty) + abs(cx) + abs(cy), bsl)
    return (crho <= exact_rel * uu * sc) or bng <= 1


@numba.njit(cache=True, error_model="numpy", inline="always")
def _proj(D, j, q, tx, ty, gb, uu):  # type: ignore[no-untyped-def]
    """Projection ``w_j`` of ``t`` onto line j (state column ``q``) and its radius: ``multi_rows`` verbatim."""
    axj = D[_AX, j, q]
    ayj = D[_AY, j, q]
    a1j = D[_A1, j, q]
    mu = (D[_B, j, q] - (axj * tx + ayj * ty)) / D[_A2G, j, q]
    wx = tx + mu * axj
    wy = ty + mu * ayj
    shift = (gb * D[_BS, j, q] + 4 * uu * a1j * (abs(wx) + abs(wy))) / D[_SNA, j, q]
    rho = 8 * uu * ((abs(tx) + abs(ty)) + abs(mu) * a1j) + shift
    return wx, wy, rho


@numba.njit(cache=True, error_model="numpy", inline="always")
def _vertex(D, IN, i1, j1, q, gb, uu):  # type: ignore[no-untyped-def]
    """Vertex of lines ``i1 < j1``: (x, y, rho, ok), ``ok`` = valid, not unsure, finite (``multi_rows`` verbatim)."""
    axi = D[_AX, i1, q]
    ayi = D[_AY, i1, q]
    bi = D[_B, i1, q]
    axk = D[_AX, j1, q]
    ayk = D[_AY, j1, q]
    bk = D[_B, j1, q]
    gi = IN[_G, i1, q] == 1
    gk = IN[_G, j1, q] == 1
    det = axi * ayk - ayi * axk
    dd = det if det != 0 else 1.0
    vxx = (bi * ayk - bk * ayi) / dd
    vyy = (axi * bk - axk * bi) / dd
    adet = abs(det)
    det_err = 8 * uu * (abs(axi * ayk) + abs(ayi * axk))
    okv = gi and gk and (adet > 0)
    sv = (gb * D[_BS, i1, q] + 4 * uu * D[_A1, i1, q] * (abs(vxx) + abs(vyy))) / D[_SNA, i1, q]
    sw = (gb * D[_BS, j1, q] + 4 * uu * D[_A1, j1, q] * (abs(vxx) + abs(vyy))) / D[_SNA, j1, q]
    ad = adet if adet > 0 else 1.0
    sin_inv = D[_SNA, i1, q] * D[_SNA, j1, q] / ad
    rho = (sv + sw) * sin_inv + 8 * uu * (abs(bi) * D[_A1, j1, q] + abs(bk) * D[_A1, i1, q]) / ad
    unsure = gi and gk and (adet <= det_err)
    ok = okv and not unsure and math.isfinite(vxx) and math.isfinite(vyy) and math.isfinite(rho)
    return vxx, vyy, rho, ok


@numba.njit(cache=True, error_model="numpy", inline="always")
def _sign(D, j, q, x, y, rc, f, gb, uu):  # type: ignore[no-untyped-def]
    """Line j at candidate (x, y) of radius rc: -1 surely satisfied, 1 surely violated, 0 neither; and r."""
    axj = D[_AX, j, q]
    ayj = D[_AY, j, q]
    r = D[_B, j, q] - (axj * x + ayj * y)
    e = D[_NA, j, q] * rc + gb * D[_BS, j, q] + 8 * uu * (abs(axj * x) + abs(ayj * y))
    s = -1 if r < -f * e else (1 if r > f * e else 0)
    return s, r


@numba.njit(cache=True, error_model="numpy", inline="always")
def _scan(D, IN, x, y, rc, s1, s2, k, q, f, gb, uu):  # type: ignore[no-untyped-def]
    """Every guarded line but ``s1``, ``s2`` at (x, y): (all surely satisfied, most violated line, its sign).

    "Most violated": the largest ``r / ||A_j||`` among the lines not surely satisfied (a heuristic
    of the search only; the quotient is taken just for those lines).
    """
    ok = True
    worst = -1
    wsign = 0
    wd = -np.inf
    for j in range(k):
        if j == s1 or j == s2 or IN[_G, j, q] == 0:
            continue
        s, r = _sign(D, j, q, x, y, rc, f, gb, uu)
        if s != -1:
            ok = False
            d = r / D[_NA, j, q]
            if worst < 0 or d > wd:
                worst = j
                wd = d
                wsign = s
    return ok, worst, wsign


@numba.njit(cache=True, error_model="numpy", inline="always")
def _w(D, W, j, q, tx, ty, gb, uu):  # type: ignore[no-untyped-def]
    """The state's projection onto line j, computed once (``W[3, j]`` set) and cached in ``W``; whether finite."""
    if W[3, j] == 0.0:
        W[0, j], W[1, j], W[2, j] = _proj(D, j, q, tx, ty, gb, uu)
        W[3, j] = 1.0
    return math.isfinite(W[0, j]) and math.isfinite(W[1, j]) and math.isfinite(W[2, j])


@numba.njit(cache=True, error_model="numpy", inline="always")
def pair_certified(D, IN, W, i, j, q, tx, ty, f, gb, uu, check_w):  # type: ignore[no-untyped-def]
    r"""Certificate 3's exclusions for the vertex of lines ``i``, ``j``: whether it minimises their relaxation.

    ``D`` and ``IN`` are the block's per-line data (``(field, K, block)``; the state is column
    ``q``); ``W`` (``(4, K)``) caches the state's projections (x, y, radius, computed), filled
    here on demand. Requires ``t`` surely violating ``i`` or ``j`` and, for each of the two lines,
    ``t`` surely satisfying it or its projection surely violating the other line.
    ``check_w=False`` skips the projection exclusions (a deliberately broken certificate, used
    only by the tests to show that the real one rejects a wrong vertex). The vertex's own
    validity and feasibility against the other lines are tested by the caller.
    """
    if not (IN[_TS, i, q] == 1 or IN[_TS, j, q] == 1):
        return False
    for side in range(2):
        p = i if side == 0 else j
        o = j if side == 0 else i
        if IN[_TS, p, q] == -1 or not check_w:
            continue
        if not _w(D, W, p, q, tx, ty, gb, uu):
            return False
        s, _r = _sign(D, o, q, W[0, p], W[1, p], W[2, p], f, gb, uu)
        if s != 1:
            return False
    return True


@numba.njit(cache=True, error_model="numpy", inline="always")
def triple_empty(D, IN, W, a, b, c, q, tx, ty, f, gb, uu):  # type: ignore[no-untyped-def]
    r"""Certificate 4: whether the three guarded lines ``a, b, c`` surely have an empty intersection.

    If the relaxation to these three lines were nonempty, its minimiser would be one of its seven
    candidates (:math:`\tilde u`, the three projections, the three vertices: the theorem of
    :mod:`cbfverify.multi`), feasible for the three; so if each candidate surely violates one of
    the three lines, the relaxation, and with it the whole constraint set, is empty. Every vertex
    must exist surely (valid, not ``unsure``, finite) and every projection be finite, else False:
    the test of ``multi_rows``' ``no``, on three lines instead of all.
    """
    if not (IN[_TS, a, q] == 1 or IN[_TS, b, q] == 1 or IN[_TS, c, q] == 1):
        return False
    for side in range(3):
        p = a if side == 0 else (b if side == 1 else c)
        o1 = b if side == 0 else a
        o2 = c if side != 2 else b
        if not _w(D, W, p, q, tx, ty, gb, uu):
            return False
        s1, _r1 = _sign(D, o1, q, W[0, p], W[1, p], W[2, p], f, gb, uu)
        s2, _r2 = _sign(D, o2, q, W[0, p], W[1, p], W[2, p], f, gb, uu)
        if not (s1 == 1 or s2 == 1):
            return False
        # The vertex of the two other lines (o1 < o2 needs no swap: they are taken in order).
        i1 = o1 if o1 < o2 else o2
        j1 = o2 if o1 < o2 else o1
        vx, vy, vrho, vok = _vertex(D, IN, i1, j1, q, gb, uu)
        if not vok:
            return False
        s3, _r3 = _sign(D, p, q, vx, vy, vrho, f, gb, uu)
        if s3 != 1:
            return False
    return True


@numba.njit(cache=True, error_model="numpy", inline="always")
def _search(D, IN, W, q, k, jst, tx, ty, f, gb, uu, check_w):  # type: ignore[no-untyped-def]
    """The search of the module docstring for a state whose ``t`` is not surely feasible.

    ``jst`` is the surely violated line farthest from ``t`` (-1: none). Returns (certified, x, y,
    rho, line 1, line 2) with -1 for a line the candidate is not on; (False, NaN, NaN, NaN, -2, -2)
    where certificate 4 proves the constraint set empty (a vertex's lines and the line it violates).
    """
    if jst < 0:
        return False, 0.0, 0.0, 0.0, -1, -1
    # Certificate 2 for w_{j*}.
    if not _w(D, W, jst, q, tx, ty, gb, uu):
        return False, 0.0, 0.0, 0.0, -1, -1
    w_ok, m, msign = _scan(D, IN, W[0, jst], W[1, jst], W[2, jst], jst, -1, k, q, f, gb, uu)
    if w_ok:
        return True, W[0, jst], W[1, jst], W[2, jst], jst, -1
    if msign != 1:
        return False, 0.0, 0.0, 0.0, -1, -1
    # Active set {j*, m}, then up to MAX_STEPS dual steps adding the most violated line.
    p1 = jst
    p2 = m
    step = 0
    while True:
        i1 = p1 if p1 < p2 else p2
        j1 = p2 if p1 < p2 else p1
        qx, qy, qrho, qok = _vertex(D, IN, i1, j1, q, gb, uu)
        if not qok:
            return False, 0.0, 0.0, 0.0, -1, -1
        v_ok, ln, lsign = _scan(D, IN, qx, qy, qrho, i1, j1, k, q, f, gb, uu)
        if v_ok:
            if pair_certified(D, IN, W, i1, j1, q, tx, ty, f, gb, uu, check_w):
                return True, qx, qy, qrho, i1, j1
            return False, 0.0, 0.0, 0.0, -1, -1
        if lsign == 1 and triple_empty(D, IN, W, i1, j1, ln, q, tx, ty, f, gb, uu):
            return False, np.nan, np.nan, np.nan, -2, -2
        if lsign != 1 or step >= MAX_STEPS:
            return False, 0.0, 0.0, 0.0, -1, -1
        step += 1
        # The minimiser of the relaxation with ln added has ln active: w_ln, v_{ln p1} or v_{ln p2}.
        if IN[_TS, ln, q] == 1 and _w(D, W, ln, q, tx, ty, gb, uu):
            wl_ok, _m2, _s2 = _scan(D, IN, W[0, ln], W[1, ln], W[2, ln], ln, -1, k, q, f, gb, uu)
            if wl_ok:
                return True, W[0, ln], W[1, ln], W[2, ln], ln, -1
        for side in range(2):
            o = p1 if side == 0 else p2
            i2 = o if o < ln else ln
            j2 = ln if o < ln else o
            rx, ry, rrho, rok = _vertex(D, IN, i2, j2, q, gb, uu)
            if not rok:
                continue
            r_ok, _l2, _s3 = _scan(D, IN, rx, ry, rrho, i2, j2, k, q, f, gb, uu)
            if r_ok and pair_certified(D, IN, W, i2, j2, q, tx, ty, f, gb, uu, check_w):
                return True, rx, ry, rrho, i2, j2
        # Neither pair certifies: go on from the pair {p1, ln} (the dual step's heuristic).
        p2 = ln


@numba.njit(cache=True, error_model="numpy")
def _block(nb, bpx, bpy, bvx, bvy, btx, bty, centres, radii, par_ok, lam, eps, lo, hi, f, gb, uu, D, IN, okb, tok, bjst,
           bjd, bsl, bng, bwx, bwy, bwr, wok, wact):  # type: ignore[no-untyped-def]
    """The block phase of :func:`fast_rows`: per-line data, t's signs and w_{j*}'s test for ``nb`` states.

    Loops over the block's states, without data-dependent branches, so that LLVM vectorises them.
    """
    k = radii.shape[0]
    lo2 = lo * lo
    hi2 = hi * hi
    # ---- per-line data (multi_rows verbatim) and t's residuals: branch-free loops over the block.
    # Five loops per line, each storing into few arrays: with more stores (and loads), LLVM gives
    # up the runtime alias checks and leaves the loop scalar (measured ~5x slower at K = 8; the
    # limit is not a fixed count, each split below was timed).
    for q in range(nb):
        okb[q] = par_ok & _mag(bvx[q], lo, hi) & _mag(bvy[q], lo, hi)
        tok[q] = True
        bjst[q] = -1
        bjd[q] = -np.inf
        bsl[q] = 0.0
        bng[q] = 0
    for j in range(k):
        cxj = centres[j, 0]
        cyj = centres[j, 1]
        rj = radii[j]
        axr, ayr, br, bsr, nar = D[_AX, j], D[_AY, j], D[_B, j], D[_BS, j], D[_NA, j]
        for q in range(nb):
            vx = bvx[q]
            vy = bvy[q]
            dx = bpx[q] - cxj
            dy = bpy[q] - cyj
            bs = _b_bound(dx, dy, vx, vy, lam, rj) / _GAMMA9
            okb[q] = okb[q] & _mag(dx, lo, hi) & _mag(dy, lo, hi) & (bs >= lo2) & (bs <= hi2)
            axj, ayj, bj = _ecbf(dx, dy, vx, vy, lam, rj)
            axr[q] = axj
            ayr[q] = ayj
            br[q] = bj
            bsr[q] = bs
        a2r, gr, snr, a1r = D[_A2G, j], IN[_G, j], D[_SNA, j], D[_A1, j]
        for q in range(nb):
            axj = axr[q]
            ayj = ayr[q]
            a2j = axj * axj + ayj * ayj  # multi_rows' a2, the argument of its square root
            gj = a2j >= eps
            a2r[q] = a2j if gj else 1.0
            gr[q] = 1 if gj else 0
            nar[q] = math.sqrt(a2j)  # ||A_j||, moved here: five stores per loop at most
        # A loop of its own: with the four stores in one loop LLVM left it scalar (measured ~15 ns
        # per state at K = 8); gr[q] == 1 is gj, so the values are the same.
        for q in range(nb):
            snr[q] = nar[q] if gr[q] == 1 else 1.0
            a1r[q] = abs(axr[q]) + abs(ayr[q])
        slr, tdr, tsr, tar = D[_SL, j], D[_TD, j], IN[_TS, j], IN[_TACT, j]
        for q in range(nb):
            axj = axr[q]
            ayj = ayr[q]
            naj = nar[q]
            bs = bsr[q]
            gj = gr[q] == 1
            # multi_rows' scale term B_j / ||A_j|| (its sqrt(ax*ax + ay*ay) is naj, bit for bit).
            slr[q] = bs / naj
            tx = btx[q]
            ty = bty[q]
            # t's residual and its bound (radius 0: multi_rows' na * 0.0 term kept, same bits).
            r = br[q] - (axj * tx + ayj * ty)
            e = naj * 0.0 + gb * bs + 8 * uu * (abs(axj * tx) + abs(ayj * ty))
            sure = r < -f * e
            tsr[q] = -1 if (sure | (not gj)) else (1 if r > f * e else 0)
            tdr[q] = r / naj
            tar[q] = 1 if (gj & (abs(r) <= e)) else 0
            tok[q] = tok[q] & (sure | (not gj))
        # The farthest surely violated line at t (ties: the lower index), the largest guarded
        # B_j / ||A_j|| (multi_rows' scale: a max, whose value does not depend on the order of
        # these positive finite numbers) and the number of guarded lines, as selects.
        for q in range(nb):
            far = (tsr[q] == 1) & ((bjst[q] < 0) | (tdr[q] > bjd[q]))
            bjst[q] = j if far else bjst[q]
            bjd[q] = tdr[q] if far else bjd[q]
            gj = gr[q] == 1
            bsl[q] = slr[q] if (gj & (slr[q] > bsl[q])) else bsl[q]
            bng[q] += gr[q]
    # ---- certificate 2 for w_{j*} (the most common answer where t is not feasible), also over
    # the block: the projection onto each state's farthest violated line, then its residuals
    # against every line in branch-free loops (with multi_rows' active test at w).
    for q in range(nb):
        jq = bjst[q]
        jj = jq if jq >= 0 else 0
        wxq, wyq, wrq = _proj(D, jj, q, btx[q], bty[q], gb, uu)
        bwx[q] = wxq
        bwy[q] = wyq
        bwr[q] = wrq
        wok[q] = (jq >= 0) & math.isfinite(wxq) & math.isfinite(wyq) & math.isfinite(wrq)
    for j in range(k):
        axr, ayr, br, bsr, nar, gr, war = D[_AX, j], D[_AY, j], D[_B, j], D[_BS, j], D[_NA, j], IN[_G, j], wact[j]
        for q in range(nb):
            x = bwx[q]
            y = bwy[q]
            axj = axr[q]
            ayj = ayr[q]
            r = br[q] - (axj * x + ayj * y)
            e = nar[q] * bwr[q] + gb * bsr[q] + 8 * uu * (abs(axj * x) + abs(ayj * y))
            on = bjst[q] == j
            gj = gr[q] == 1
            wok[q] = wok[q] & (on | (not gj) | (r < -f * e))
            war[q] = gj & (on | (abs(r) <= e))


@numba.njit(cache=True, error_model="numpy")
def fast_rows(pf, vf, tf, centres, radii, lam, u_max, eps, lo, hi, cert, exact_rel, gamma_b, uu, check_w, u_out,
              bound, active, flag):  # type: ignore[no-untyped-def]
    """Certified answers for the half-plane problem (module docstring); returns the number of flagged rows.

    Per state ``i``: ``flag[i]`` True where no certificate holds (or the state is outside the
    domain of :func:`cbfverify.multi.in_range`, or the answer's radius fails ``multi_rows``' rule
    for a float answer): the row's other outputs are then meaningless and the caller runs
    ``multi_rows`` on it. Otherwise ``u_out[i]``, ``bound[i]`` and ``active[i, :]`` are the certified
    minimiser, its error radius and the active lines (module docstring), or NaN, NaN and False
    where certificate 4 proves the constraint set empty. ``check_w`` is True
    except in a test of the certificate (:func:`pair_certified`).
    """
    n = pf.shape[0]
    k = radii.shape[0]
    f = cert
    gb = gamma_b
    nbk = BLOCK
    D = np.empty((_NF, k, nbk))
    IN = np.empty((_NI, k, nbk), np.int64)
    W = np.empty((4, k))
    okb = np.empty(nbk, np.bool_)
    tok = np.empty(nbk, np.bool_)
    bjst = np.empty(nbk, np.int64)
    bjd = np.empty(nbk)
    bsl = np.empty(nbk)
    bng = np.empty(nbk, np.int64)
    bwx = np.empty(nbk)
    bwy = np.empty(nbk)
    bwr = np.empty(nbk)
    wok = np.empty(nbk, np.bool_)
    wact = np.empty((k, nbk), np.bool_)
    bpx = np.empty(nbk)
    bpy = np.empty(nbk)
    bvx = np.empty(nbk)
    bvy = np.empty(nbk)
    btx = np.empty(nbk)
    bty = np.empty(nbk)
    par_ok = (lo <= lam <= hi) and (lo <= u_max <= hi)
    for j in range(k):
        par_ok = par_ok and (lo <= radii[j] <= hi)
    count = 0
    for s0 in range(0, n, nbk):
        nb = min(nbk, n - s0)
        for q in range(nb):
            bpx[q] = pf[s0 + q, 0]
            bpy[q] = pf[s0 + q, 1]
            bvx[q] = vf[s0 + q, 0]
            bvy[q] = vf[s0 + q, 1]
            btx[q] = tf[s0 + q, 0]
            bty[q] = tf[s0 + q, 1]
        _block(nb, bpx, bpy, bvx, bvy, btx, bty, centres, radii, par_ok, lam, eps, lo, hi, f, gb, uu, D, IN, okb, tok,
               bjst, bjd, bsl, bng, bwx, bwy, bwr, wok, wact)
        # ---- per state: certificate 1, then 2 for w_{j*}, else the search
        for q in range(nb):
            i = s0 + q
            flag[i] = True
            if not okb[q]:
                count += 1
                continue
            tx = btx[q]
            ty = bty[q]
            if tok[q]:
                # t: radius 0, so multi_rows' rule (0 <= 2^20 u S, S >= 0) always keeps it.
                flag[i] = False
                u_out[i, 0] = tx
                u_out[i, 1] = ty
                bound[i] = 0.0
                for j in range(k):
                    active[i, j] = IN[_TACT, j, q] == 1
                continue
            if wok[q]:
                cx = bwx[q]
                cy = bwy[q]
                crho = bwr[q]
                if not _kept(crho, tx, ty, cx, cy, bsl[q], bng[q], exact_rel, uu):
                    count += 1
                    continue
                flag[i] = False
                u_out[i, 0] = cx
                u_out[i, 1] = cy
                bound[i] = crho
                for j in range(k):
                    active[i, j] = wact[j, q]
                continue
            for j in range(k):
                W[3, j] = 0.0
            certified, cx, cy, crho, on1, on2 = _search(D, IN, W, q, k, bjst[q], tx, ty, f, gb, uu, check_w)
            if on1 == -2:
                # Certificate 4: the constraint set is empty (u NaN, as MultiFilterResult has it).
                flag[i] = False
                u_out[i, 0] = np.nan
                u_out[i, 1] = np.nan
                bound[i] = np.nan
                for j in range(k):
                    active[i, j] = False
                continue
            if not certified:
                count += 1
                continue
            if not _kept(crho, tx, ty, cx, cy, bsl[q], bng[q], exact_rel, uu):
                count += 1
                continue
            flag[i] = False
            u_out[i, 0] = cx
            u_out[i, 1] = cy
            bound[i] = crho
            # multi_rows' formula, as selects: guarded, and on the candidate's lines or within e.
            for j in range(k):
                axj = D[_AX, j, q]
                ayj = D[_AY, j, q]
                r = D[_B, j, q] - (axj * cx + ayj * cy)
                e = D[_NA, j, q] * crho + gb * D[_BS, j, q] + 8 * uu * (abs(axj * cx) + abs(ayj * cy))
                active[i, j] = (IN[_G, j, q] == 1) & ((j == on1) | (j == on2) | (abs(r) <= e))
    return count


def fallback_fraction(p: NDArray[np.float64], v: NDArray[np.float64], u_nom: NDArray[np.float64],
                      centres: NDArray[np.float64], radii: NDArray[np.float64], lam: float, u_max: float, eps: float,
                      ) -> float:
    """The fraction of rows :func:`fast_rows` flags (sent to ``multi_rows``) for these states and obstacles.

    ``p, v, u_nom`` are ``(n, 2)``, ``u_nom`` unsaturated; the obstacles deduplicated, K >= 2.
    What ``benchmarks/bench_multi.py`` reports as the fast path's fallback fraction.
    """
    from cbfverify import multi
    from cbfverify.filters import saturate

    pf, vf = np.ascontiguousarray(p, dtype=np.float64), np.ascontiguousarray(v, dtype=np.float64)
    tf = np.ascontiguousarray(saturate(u_nom, u_max))
    n, k = pf.shape[0], radii.shape[0]
    flag = np.empty(n, np.bool_)
    cnt = fast_rows(pf, vf, tf, np.ascontiguousarray(centres), np.ascontiguousarray(radii), lam, u_max, eps,
                    multi._LO, multi._HI, multi._CERT_FACTOR, multi._EXACT_REL, multi._GAMMA_B, multi._U, True,
                    np.empty((n, 2)), np.empty(n), np.empty((n, k), np.bool_), flag)
    return int(cnt) / max(n, 1)
