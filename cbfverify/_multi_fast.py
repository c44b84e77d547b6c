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

How the work is laid out (the cost, never the result)
-----------------------------------------------------
States go in blocks of :data:`BLOCK`. For a block, loops over its states that LLVM vectorises
compute each line's data, :math:`\tilde u`'s signs and the farthest violated line
(:func:`_tline`, four lines per pass, two in a last pass), then :math:`w_{j^\ast}` and its test
against every line (:func:`_wline`); then one more such loop settles every state whose
certificate 1 or 2 holds with an answer that passes the quick test of ``multi_rows``' rule
(:func:`_kept_quick`), and a loop over the states left applies the rule's full test or runs the
search, whose first vertex step (the usual end) runs without early exits
(:func:`_first_vertex`) before the full search. On the bench states at K = 8 nearly nine
rows in ten end with certificate 1 or 2 and most of the rest at the first vertex;
``benchmarks/bench_multi.py`` prints the fraction flagged and ``benchmarks/bench_multi_parts.py``
the cost of each part (``fast_rows``' ``depth``).
"""

from __future__ import annotations

import math
import types

import numba
import numpy as np
from numpy.typing import NDArray

from cbfverify import formulas, rounding
from cbfverify._multi_kernels import _GAMMA9

__all__ = ["BLOCK", "DEPTH_FULL", "MAX_STEPS", "fallback_fraction", "fast_rows", "pair_certified", "triple_empty"]

#: Dual active-set steps after the vertex of the first two lines (each adds one violated line).
MAX_STEPS = 2

#: ``fast_rows``' ``depth`` of the fast path as used: certificates 1 and 2, the first vertex step
#: and the search (lower depths stop earlier and flag the rest: they only measure the parts).
DEPTH_FULL = 3

#: States per block: the per-line data of a block is computed first, in loops over the block's
#: states that LLVM vectorises, then each state's certificates read its column. 32 rather than
#: 64: the block's data (~30 KB at K = 8) then stays in a 32 KB L1 (measured 1-3 % faster).
BLOCK = 32

#: Lines per pass of the block loops: each pass computes four lines per state, so that the
#: per-state accumulators are loaded and stored once per four lines instead of once per line
#: (numba has no loop over the lines inside the vectorised loop over the states; the
#: accumulators' loads and stores, once per line, cost more than the arithmetic: measured ~25 %
#: of the block). The scene is padded to a multiple of :data:`_PAD` with unguarded copies of
#: line 0, and a last pass of two lines takes the rest (K = 2 or 6 then computes no padding line).
_GRP = 4
_PAD = 2

# The block's per-state rows S[row * BLOCK + q] (one float64 array, offsets compile-time
# constants: LLVM sees one object with constant dependence distances, and needs a runtime alias
# check only against the per-line array L): the inputs p, v, t; in the domain (see fast_rows);
# t surely feasible; the farthest surely violated line at t and its r / ||A||; w_{j*} (x, y,
# radius) and its certificate; line j*'s data gathered for w_{j*}'s loop; settled by certificate 1
# or 2 (the settling loop of fast_rows), and the answer it writes (x, y, radius).
(_PX, _PY, _VX, _VY, _TX, _TY, _OK, _TOK, _JST, _JR, _WX, _WY, _WR, _WOK, _GAX, _GAY, _GB, _GBS, _GNA,
 _GG, _SET, _UX, _UY, _UR) = range(24)
_NS = 24
# The per-line data _at(L, j, field, q) (one float64 array): A_x, A_y, b, the scale
# B_j, ||A_j||, guarded (16) (1.0 / 0.0), t's sign (-1 surely satisfied or not guarded, 1 surely
# violated, 0 neither), active at t, active at w_{j*} (1.0 / 0.0). Floats throughout: the loops
# that write them compare and select in the vector registers.
_AX, _AY, _B, _BS, _NA, _G, _TS, _TACT, _WACT = range(9)
_NF = 9
_FMAX = 1.7976931348623157e308
# p's nonzero components at least this large: then every nonzero p_x - c_x (c_x 0 or as large)
# is at least 2^-152 > 1e-60 (fast_rows' domain test).
_PMIN = 2.0**-100


def _inline(fn, **callees):  # type: ignore[no-untyped-def]
    """``cbfverify._kernels._jit`` compiled for inlining in numba's IR (the formula's source, unchanged).

    Left to LLVM, four calls of the formulas in one vectorised loop body were not inlined, and
    a call keeps the loop scalar.
    """
    env = dict(fn.__globals__)
    env.update(callees)
    clone = types.FunctionType(fn.__code__, env, fn.__name__, fn.__defaults__, fn.__closure__)
    clone.__qualname__ = fn.__qualname__
    clone.__module__ = fn.__module__
    return numba.njit(cache=True, error_model="numpy", inline="always")(clone)


@numba.njit(cache=True, inline="always")
def _gamma9(k):  # type: ignore[no-untyped-def]
    """``rounding.gamma(9)``, the only gamma ``b_error_bound`` calls, as a constant (``_multi_kernels._gamma9``)."""
    return _GAMMA9


# The very formulas of the other kernels: (11)-(12) and b's error scale.
_ecbf = _inline(formulas.ecbf_coefficients)
_b_bound = _inline(rounding.b_error_bound, gamma=_gamma9)


@numba.njit(cache=True, inline="always")
def _at(L, j, fld, q):  # type: ignore[no-untyped-def]
    """Line ``j``'s field ``fld`` for the block's state ``q`` (the layout above)."""
    return L[(j * _NF + fld) * BLOCK + q]


@numba.njit(cache=True, error_model="numpy", inline="always")
def _mag(a, lo, hi):  # type: ignore[no-untyped-def]
    """``_multi_kernels._mag_ok`` with ``&``/``|`` (the same truth value; no short-circuit branch to vectorise)."""
    m = abs(a)
    return (m == 0) | ((m >= lo) & (m <= hi))


@numba.njit(cache=True, error_model="numpy", inline="always")
def _kept_quick(crho, tx, ty, cx, cy, exact_rel, uu):  # type: ignore[no-untyped-def]
    """:func:`_kept`'s first test, with the scale ``|t|_1 + |c|_1`` alone (True: kept; False: the full test decides)."""
    return crho <= exact_rel * uu * (abs(tx) + abs(ty) + abs(cx) + abs(cy))


@numba.njit(cache=True, error_model="numpy", inline="always")
def _kept(crho, tx, ty, cx, cy, L, k, q, exact_rel, uu):  # type: ignore[no-untyped-def]
    """``multi_rows``' rule for keeping a float answer: its radius within 2^20 u S (its scale S, the same operations).

    S is the max of ``|t|_1 + |c|_1`` and the guarded ``B_j / ||A_j||``; the second is needed only
    where the radius exceeds the bound with the first (a product by a positive constant is
    monotone in floating point), so it is computed only then, with ``multi_rows``' operations.
    Never applied with at most one guarded line (``multi_rows``' ``single`` rows are always kept).
    """
    s1 = abs(tx) + abs(ty) + abs(cx) + abs(cy)  # _kept_quick's scale, computed once for both tests
    if crho <= exact_rel * uu * s1:
        return True
    bsl = 0.0
    bng = 0
    for j in range(k):
        if _at(L, j, _G, q) == 1.0:
            bng += 1
            sl = _at(L, j, _BS, q) / _at(L, j, _NA, q)
            bsl = sl if sl > bsl else bsl
    sc = max(s1, bsl)
    return (crho <= exact_rel * uu * sc) or bng <= 1


@numba.njit(cache=True, error_model="numpy", inline="always")
def _proj_line(axj, ayj, bj, bsj, naj, gj, tx, ty, gb, uu):  # type: ignore[no-untyped-def]
    """Projection of ``t`` onto the line ``(A_j, b_j)`` (scale ``B_j``, norm ``||A_j||``, guarded ``gj``), its radius.

    ``multi_rows`` verbatim; the one formula of :func:`_proj` and of ``_block``'s vectorised loop.
    """
    a1j = abs(axj) + abs(ayj)
    a2j = axj * axj + ayj * ayj
    mu = (bj - (axj * tx + ayj * ty)) / (a2j if gj else 1.0)
    wx = tx + mu * axj
    wy = ty + mu * ayj
    shift = (gb * bsj + 4 * uu * a1j * (abs(wx) + abs(wy))) / (naj if gj else 1.0)
    rho = 8 * uu * ((abs(tx) + abs(ty)) + abs(mu) * a1j) + shift
    return wx, wy, rho


@numba.njit(cache=True, error_model="numpy", inline="always")
def _proj(L, j, q, tx, ty, gb, uu):  # type: ignore[no-untyped-def]
    """Projection ``w_j`` of ``t`` onto line j (state column ``q``) and its radius: ``multi_rows`` verbatim."""
    return _proj_line(_at(L, j, _AX, q), _at(L, j, _AY, q), _at(L, j, _B, q), _at(L, j, _BS, q), _at(L, j, _NA, q),
                      _at(L, j, _G, q) == 1.0, tx, ty, gb, uu)


@numba.njit(cache=True, error_model="numpy", inline="always")
def _vertex_lines(axi, ayi, bi, bsi, nai, gi, axk, ayk, bk, bsk, nak, gk, gb, uu):  # type: ignore[no-untyped-def]
    """Vertex of lines ``i < k`` from their data (A, b, scale, norm, guarded): (x, y, rho, ok), ``multi_rows`` verbatim.

    ``ok`` = valid, not unsure, finite. The one formula of :func:`_vertex` and of
    :mod:`cbfverify._multi_quick`'s vertex step.
    """
    det = axi * ayk - ayi * axk
    dd = det if det != 0 else 1.0
    vxx = (bi * ayk - bk * ayi) / dd
    vyy = (axi * bk - axk * bi) / dd
    adet = abs(det)
    det_err = 8 * uu * (abs(axi * ayk) + abs(ayi * axk))
    okv = gi and gk and (adet > 0)
    a1i = abs(axi) + abs(ayi)
    a1k = abs(axk) + abs(ayk)
    sni = nai if gi else 1.0
    snk = nak if gk else 1.0
    sv = (gb * bsi + 4 * uu * a1i * (abs(vxx) + abs(vyy))) / sni
    sw = (gb * bsk + 4 * uu * a1k * (abs(vxx) + abs(vyy))) / snk
    ad = adet if adet > 0 else 1.0
    sin_inv = sni * snk / ad
    rho = (sv + sw) * sin_inv + 8 * uu * (abs(bi) * a1k + abs(bk) * a1i) / ad
    unsure = gi and gk and (adet <= det_err)
    ok = okv and not unsure and math.isfinite(vxx) and math.isfinite(vyy) and math.isfinite(rho)
    return vxx, vyy, rho, ok


@numba.njit(cache=True, error_model="numpy", inline="always")
def _vertex(L, i1, j1, q, gb, uu):  # type: ignore[no-untyped-def]
    """Vertex of lines ``i1 < j1``: (x, y, rho, ok), ``ok`` = valid, not unsure, finite (``multi_rows`` verbatim)."""
    return _vertex_lines(_at(L, i1, _AX, q), _at(L, i1, _AY, q), _at(L, i1, _B, q), _at(L, i1, _BS, q),
                         _at(L, i1, _NA, q), _at(L, i1, _G, q) == 1.0, _at(L, j1, _AX, q), _at(L, j1, _AY, q),
                         _at(L, j1, _B, q), _at(L, j1, _BS, q), _at(L, j1, _NA, q), _at(L, j1, _G, q) == 1.0, gb, uu)


@numba.njit(cache=True, error_model="numpy", inline="always")
def _res(L, j, q, x, y, rc, gb, uu):  # type: ignore[no-untyped-def]
    """Line j's residual ``r = b_j - A_j x`` at candidate (x, y) of radius rc and its bound ``e`` (module docstring)."""
    axj = _at(L, j, _AX, q)
    ayj = _at(L, j, _AY, q)
    r = _at(L, j, _B, q) - (axj * x + ayj * y)
    e = _at(L, j, _NA, q) * rc + gb * _at(L, j, _BS, q) + 8 * uu * (abs(axj * x) + abs(ayj * y))
    return r, e


@numba.njit(cache=True, error_model="numpy", inline="always")
def _sign(L, j, q, x, y, rc, f, gb, uu):  # type: ignore[no-untyped-def]
    """Line j at candidate (x, y) of radius rc: -1 surely satisfied, 1 surely violated, 0 neither; and r."""
    r, e = _res(L, j, q, x, y, rc, gb, uu)
    s = -1 if r < -f * e else (1 if r > f * e else 0)
    return s, r


@numba.njit(cache=True, error_model="numpy", inline="always")
def _scan(L, x, y, rc, s1, s2, k, q, f, gb, uu):  # type: ignore[no-untyped-def]
    """Every guarded line but ``s1``, ``s2`` at (x, y): (all surely satisfied, most violated line, its sign).

    "Most violated": the largest ``r / ||A_j||`` among the lines not surely satisfied (a heuristic
    of the search only; the quotient is taken just for those lines).
    """
    ok = True
    worst = -1
    wsign = 0
    wd = -np.inf
    # Branch-free over the lines (the branches of a scan are unpredictable): every line's sign,
    # then selects.
    for j in range(k):
        r, e = _res(L, j, q, x, y, rc, gb, uu)
        skip = (j == s1) | (j == s2) | (_at(L, j, _G, q) != 1.0) | (r < -f * e)
        ok = ok & skip
        d = r / _at(L, j, _NA, q)
        better = (not skip) & ((worst < 0) | (d > wd))
        worst = j if better else worst
        wd = d if better else wd
        wsign = (1 if r > f * e else 0) if better else wsign
    return ok, worst, wsign


@numba.njit(cache=True, error_model="numpy", inline="always")
def _w(L, W, j, q, tx, ty, gb, uu):  # type: ignore[no-untyped-def]
    """The state's projection onto line j, computed once (``W[3, j]`` set) and cached in ``W``; whether finite."""
    if W[3, j] == 0.0:
        W[0, j], W[1, j], W[2, j] = _proj(L, j, q, tx, ty, gb, uu)
        W[3, j] = 1.0
    return math.isfinite(W[0, j]) and math.isfinite(W[1, j]) and math.isfinite(W[2, j])


@numba.njit(cache=True, error_model="numpy", inline="always")
def pair_certified(L, W, i, j, q, tx, ty, f, gb, uu, check_w):  # type: ignore[no-untyped-def]
    r"""Certificate 3's exclusions for the vertex of lines ``i``, ``j``: whether it minimises their relaxation.

    ``S`` is the block's scratch (:func:`scratch`; the state is column ``q``); ``W`` (``(4, K)``)
    caches the state's projections (x, y, radius, computed), filled here on demand. Requires
    ``t`` surely violating ``i`` or ``j`` and, for each of the two lines, ``t`` surely satisfying
    it or its projection surely violating the other line. ``check_w=False`` skips the projection
    exclusions (a deliberately broken certificate, used only by the tests to show that the real
    one rejects a wrong vertex). The vertex's own validity and feasibility against the other
    lines are tested by the caller.
    """
    if not (_at(L, i, _TS, q) == 1.0 or _at(L, j, _TS, q) == 1.0):
        return False
    for side in range(2):
        p = i if side == 0 else j
        o = j if side == 0 else i
        if _at(L, p, _TS, q) == -1.0 or not check_w:
            continue
        if not _w(L, W, p, q, tx, ty, gb, uu):
            return False
        s, _r = _sign(L, o, q, W[0, p], W[1, p], W[2, p], f, gb, uu)
        if s != 1:
            return False
    return True


@numba.njit(cache=True, error_model="numpy", inline="always")
def triple_empty(L, W, a, b, c, q, tx, ty, f, gb, uu):  # type: ignore[no-untyped-def]
    r"""Certificate 4: whether the three guarded lines ``a, b, c`` surely have an empty intersection.

    If the relaxation to these three lines were nonempty, its minimiser would be one of its seven
    candidates (:math:`\tilde u`, the three projections, the three vertices: the theorem of
    :mod:`cbfverify.multi`), feasible for the three; so if each candidate surely violates one of
    the three lines, the relaxation, and with it the whole constraint set, is empty. Every vertex
    must exist surely (valid, not ``unsure``, finite) and every projection be finite, else False:
    the test of ``multi_rows``' ``no``, on three lines instead of all.
    """
    if not (_at(L, a, _TS, q) == 1.0 or _at(L, b, _TS, q) == 1.0 or _at(L, c, _TS, q) == 1.0):
        return False
    for side in range(3):
        p = a if side == 0 else (b if side == 1 else c)
        o1 = b if side == 0 else a
        o2 = c if side != 2 else b
        if not _w(L, W, p, q, tx, ty, gb, uu):
            return False
        s1, _r1 = _sign(L, o1, q, W[0, p], W[1, p], W[2, p], f, gb, uu)
        s2, _r2 = _sign(L, o2, q, W[0, p], W[1, p], W[2, p], f, gb, uu)
        if not (s1 == 1 or s2 == 1):
            return False
        # The vertex of the two other lines (o1 < o2 needs no swap: they are taken in order).
        i1 = o1 if o1 < o2 else o2
        j1 = o2 if o1 < o2 else o1
        vx, vy, vrho, vok = _vertex(L, i1, j1, q, gb, uu)
        if not vok:
            return False
        s3, _r3 = _sign(L, p, q, vx, vy, vrho, f, gb, uu)
        if s3 != 1:
            return False
    return True


@numba.njit(cache=True, error_model="numpy", inline="always")
def _first_vertex(L, q, k, jst, wx, wy, wr, tx, ty, f, gb, uu, check_w):  # type: ignore[no-untyped-def]
    """The search's first vertex step, without its early exits: (certified, x, y, rho, line 1, line 2).

    For a state whose ``t`` is not surely feasible and whose ``w_{j*}`` (``wx, wy, wr``, the
    block's) is not certified: the line m most violated at ``w_{j*}``, the vertex of ``{j*, m}``,
    its test against the other lines and :func:`pair_certified`'s exclusions, every one computed
    (a valid index stands in where m is missing) and combined at the end, so that the states of a
    block overlap in the pipeline instead of each waiting on its branches. Certified exactly
    where :func:`_search` certifies that vertex as its first step, with the same values; any
    other state takes :func:`_search`.
    """
    wfin = math.isfinite(wx) and math.isfinite(wy) and math.isfinite(wr)
    w_ok, m, msign = _scan(L, wx, wy, wr, jst, -1, k, q, f, gb, uu)
    mm = m if m >= 0 else (1 if jst == 0 else 0)
    i1 = jst if jst < mm else mm
    j1 = mm if jst < mm else jst
    vx, vy, vrho, vok = _vertex(L, i1, j1, q, gb, uu)
    v_ok, _ln, _ls = _scan(L, vx, vy, vrho, i1, j1, k, q, f, gb, uu)
    # pair_certified(i1, j1): the projection onto j* is w_{j*}, the one onto m is computed.
    mx, my, mrho = _proj(L, mm, q, tx, ty, gb, uu)
    mfin = math.isfinite(mx) and math.isfinite(my) and math.isfinite(mrho)
    ts_j = _at(L, jst, _TS, q)
    ts_m = _at(L, mm, _TS, q)
    s_j, _r1 = _sign(L, mm, q, wx, wy, wr, f, gb, uu)  # line m at w_{j*}
    s_m, _r2 = _sign(L, jst, q, mx, my, mrho, f, gb, uu)  # line j* at w_m
    ok_j = (ts_j == -1.0) or (not check_w) or (wfin and s_j == 1)
    ok_m = (ts_m == -1.0) or (not check_w) or (mfin and s_m == 1)
    pair = ((ts_j == 1.0) or (ts_m == 1.0)) and ok_j and ok_m
    cert = wfin and (not w_ok) and (m >= 0) and (msign == 1) and vok and v_ok and pair
    return cert, vx, vy, vrho, i1, j1


@numba.njit(cache=True, error_model="numpy")
def _search(L, W, q, k, jst, tx, ty, f, gb, uu, check_w):  # type: ignore[no-untyped-def]
    """The search of the module docstring for a state whose ``t`` is not surely feasible.

    ``jst`` is the surely violated line farthest from ``t`` (-1: none). Returns (certified, x, y,
    rho, line 1, line 2) with -1 for a line the candidate is not on; (False, NaN, NaN, NaN, -2, -2)
    where certificate 4 proves the constraint set empty (a vertex's lines and the line it violates).
    """
    if jst < 0:
        return False, 0.0, 0.0, 0.0, -1, -1
    # Certificate 2 for w_{j*} (the caller put the block's w_{j*} in W).
    if not _w(L, W, jst, q, tx, ty, gb, uu):
        return False, 0.0, 0.0, 0.0, -1, -1
    w_ok, m, msign = _scan(L, W[0, jst], W[1, jst], W[2, jst], jst, -1, k, q, f, gb, uu)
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
        qx, qy, qrho, qok = _vertex(L, i1, j1, q, gb, uu)
        if not qok:
            return False, 0.0, 0.0, 0.0, -1, -1
        v_ok, ln, lsign = _scan(L, qx, qy, qrho, i1, j1, k, q, f, gb, uu)
        if v_ok:
            if pair_certified(L, W, i1, j1, q, tx, ty, f, gb, uu, check_w):
                return True, qx, qy, qrho, i1, j1
            return False, 0.0, 0.0, 0.0, -1, -1
        if lsign == 1 and triple_empty(L, W, i1, j1, ln, q, tx, ty, f, gb, uu):
            return False, np.nan, np.nan, np.nan, -2, -2
        if lsign != 1 or step >= MAX_STEPS:
            return False, 0.0, 0.0, 0.0, -1, -1
        step += 1
        # The minimiser of the relaxation with ln added has ln active: w_ln, v_{ln p1} or v_{ln p2}.
        if _at(L, ln, _TS, q) == 1.0 and _w(L, W, ln, q, tx, ty, gb, uu):
            wl_ok, _m2, _s2 = _scan(L, W[0, ln], W[1, ln], W[2, ln], ln, -1, k, q, f, gb, uu)
            if wl_ok:
                return True, W[0, ln], W[1, ln], W[2, ln], ln, -1
        for side in range(2):
            o = p1 if side == 0 else p2
            i2 = o if o < ln else ln
            j2 = ln if o < ln else o
            rx, ry, rrho, rok = _vertex(L, i2, j2, q, gb, uu)
            if not rok:
                continue
            r_ok, _l2, _s3 = _scan(L, rx, ry, rrho, i2, j2, k, q, f, gb, uu)
            if r_ok and pair_certified(L, W, i2, j2, q, tx, ty, f, gb, uu, check_w):
                return True, rx, ry, rrho, i2, j2
        # Neither pair certifies: go on from the pair {p1, ln} (the dual step's heuristic).
        p2 = ln


@numba.njit(cache=True, error_model="numpy", inline="always")
def _tline(Lg, i, q, px, py, vx, vy, tx, ty, cx, cy, rj, epsj, fj, tok, js, jd, lam, f, gb, uu):  # type: ignore[no-untyped-def]
    """Line ``i`` of the fused pass: its data into ``Lg``, t's test; the updated accumulators.

    ``epsj`` is eps (the safeguard (16)), or +inf for a padding line (never guarded). The tests
    are written on ``rg``, the residual where the line is guarded and -inf where not (so that an
    unguarded line is surely satisfied and never active), as float selects: LLVM keeps them in
    the vector registers, where boolean combinations cost it packing and unpacking of masks.
    """
    o = i * _NF * BLOCK
    B = BLOCK
    dx = px - cx
    dy = py - cy
    bs = _b_bound(dx, dy, vx, vy, lam, rj) / _GAMMA9
    axj, ayj, bj = _ecbf(dx, dy, vx, vy, lam, rj)
    a2j = axj * axj + ayj * ayj  # multi_rows' a2, the argument of its square root
    gj = a2j >= epsj
    naj = math.sqrt(a2j)
    # t's residual and its bound (radius 0: multi_rows' na * 0.0 term is +0.0 for a finite
    # ||A_j||, and adding it changes no bit).
    r = bj - (axj * tx + ayj * ty)
    e = gb * bs + 8 * uu * (abs(axj * tx) + abs(ayj * ty))
    fe = f * e
    rg = r if gj else -np.inf
    sure = rg < -fe
    viol = rg > fe
    Lg[o + _AX * B + q] = axj
    Lg[o + _AY * B + q] = ayj
    Lg[o + _B * B + q] = bj
    Lg[o + _BS * B + q] = bs
    Lg[o + _NA * B + q] = naj
    Lg[o + _G * B + q] = 1.0 if gj else 0.0
    Lg[o + _TS * B + q] = -1.0 if sure else (1.0 if viol else 0.0)
    Lg[o + _TACT * B + q] = 1.0 if abs(rg) <= e else 0.0
    # The farthest surely violated line (largest r / ||A_j||, ties to the lower index).
    d = r / naj if viol else -np.inf
    far = d > jd
    return (tok if sure else 0.0), (fj if far else js), (d if far else jd)


@numba.njit(cache=True, error_model="numpy", inline="always")
def _wline(Lg, i, q, x, y, wr, js, fj, wok, f, gb, uu):  # type: ignore[no-untyped-def]
    """Line ``i`` of the pass against w_{j*}: certificate 2's test (the updated flag) and multi_rows' active test at w.

    As float selects (:func:`_tline`): ``rs`` is the residual, or -inf on j* itself and on an
    unguarded line (both pass the test); ``ra`` is ``|r|``, 0 on j* (active), +inf unguarded.
    """
    r, e = _res(Lg, i, q, x, y, wr, gb, uu)
    on = js == fj
    gj = _at(Lg, i, _G, q) == 1.0
    ra = (0.0 if on else abs(r)) if gj else np.inf
    Lg[(i * _NF + _WACT) * BLOCK + q] = 1.0 if ra <= e else 0.0
    rs = -np.inf if (on or not gj) else r
    return wok if rs < -f * e else 0.0


@numba.njit(cache=True, inline="always")
def _tstate(S, q):  # type: ignore[no-untyped-def]
    """State ``q``'s rows a pass of :func:`_tline` reads: p, v, t and the accumulators (t feasible, j*, r / ||A||)."""
    B = BLOCK
    return (S[_PX * B + q], S[_PY * B + q], S[_VX * B + q], S[_VY * B + q], S[_TX * B + q], S[_TY * B + q],
            S[_TOK * B + q], S[_JST * B + q], S[_JR * B + q])


@numba.njit(cache=True, inline="always")
def _tstore(S, q, tok, js, jd):  # type: ignore[no-untyped-def]
    """The accumulators of :func:`_tstate` back into state ``q``'s rows after a pass."""
    B = BLOCK
    S[_TOK * B + q] = tok
    S[_JST * B + q] = js
    S[_JR * B + q] = jd


@numba.njit(cache=True, inline="always")
def _wstate(S, q):  # type: ignore[no-untyped-def]
    """State ``q``'s row values a pass of :func:`_wline` reads: w_{j*} (x, y, radius), j* and its certificate so far."""
    B = BLOCK
    return S[_WX * B + q], S[_WY * B + q], S[_WR * B + q], S[_JST * B + q], S[_WOK * B + q]


@numba.njit(cache=True, inline="always")
def write_empty(i, k, u_out, bound, active, flag):  # type: ignore[no-untyped-def]
    """Row ``i`` settled by certificate 4, the constraint set empty: ``u`` and the bound NaN, no active line."""
    flag[i] = False
    u_out[i, 0] = np.nan
    u_out[i, 1] = np.nan
    bound[i] = np.nan
    for j in range(k):
        active[i, j] = False


@numba.njit(cache=True, error_model="numpy")
def padded_scene(centres, radii, eps):  # type: ignore[no-untyped-def]
    """The scene padded to a multiple of :data:`_PAD` lines: (centres, radii, eps or +inf per line).

    Padding lines are copies of line 0 with the threshold +inf, so never guarded (16): the block
    loops take :data:`_GRP` or :data:`_PAD` lines a pass with no test of the line count.
    """
    k = radii.shape[0]
    kp = (k + _PAD - 1) // _PAD * _PAD
    cen = np.empty((kp, 2))
    rad = np.empty(kp)
    val = np.zeros(kp)
    for j in range(kp):
        jj = j if j < k else 0
        cen[j, 0] = centres[jj, 0]
        cen[j, 1] = centres[jj, 1]
        rad[j] = radii[jj]
        val[j] = eps if j < k else np.inf
    return cen, rad, val


@numba.njit(cache=True, error_model="numpy", inline="always")
def load_block(S, pf, vf, tf, s0, nb, B):  # type: ignore[no-untyped-def]
    """States ``s0 .. s0 + nb`` of the inputs into the first six rows (p, v, t) of a block of ``B`` states.

    ``B`` is :data:`BLOCK` here and the first stage's own block size there (a constant either way,
    once inlined).
    """
    for q in range(nb):
        S[_PX * B + q] = pf[s0 + q, 0]
        S[_PY * B + q] = pf[s0 + q, 1]
        S[_VX * B + q] = vf[s0 + q, 0]
        S[_VY * B + q] = vf[s0 + q, 1]
        S[_TX * B + q] = tf[s0 + q, 0]
        S[_TY * B + q] = tf[s0 + q, 1]


@numba.njit(cache=True, error_model="numpy")
def scene_domain(centres, radii, lam, u_max, lo, hi):  # type: ignore[no-untyped-def]
    """The scene's part of :func:`fast_rows`' domain test: (par_ok, max |c_x|, max |c_y|, r_max^2, hi / 2, B's bound).

    ``par_ok``: ``lam``, ``u_max`` and every radius in [lo, hi], every centre component 0 or of
    magnitude in [2^-100, hi / 2], and lam^2 r_min^2 clear of lo^2 (fast_rows' docstring); the rest
    are the per-state test's constants (:func:`in_domain`).
    """
    k = radii.shape[0]
    par_ok = (lo <= lam <= hi) and (lo <= u_max <= hi)
    cxm = 0.0
    cym = 0.0
    rmin = np.inf
    rmax = 0.0
    for j in range(k):
        par_ok = par_ok and (lo <= radii[j] <= hi)
        par_ok = par_ok and _mag(centres[j, 0], _PMIN, 0.5 * hi) and _mag(centres[j, 1], _PMIN, 0.5 * hi)
        cxm = max(cxm, abs(centres[j, 0]))
        cym = max(cym, abs(centres[j, 1]))
        rmin = min(rmin, radii[j])
        rmax = max(rmax, radii[j])
    lo2 = lo * lo
    hi2 = hi * hi
    # Every B_j >= lam^2 r_j^2 (its third term), so the lower bound of the domain holds for all
    # states where lam^2 r_min^2 clears lo^2 with room for B_j's roundings.
    par_ok = par_ok and (lam * lam * (rmin * rmin)) * (1 - 2.0**-40) >= lo2
    return par_ok, cxm, cym, rmax * rmax, 0.5 * hi, hi2 * (1 - 2.0**-40)


@numba.njit(cache=True, error_model="numpy", inline="always")
def in_domain(px, py, vx, vy, par_ok, lam, lo, hi, cxm, cym, rm2, ph, bmax):  # type: ignore[no-untyped-def]
    """The per-state part of :func:`fast_rows`' domain test (its docstring), with :func:`scene_domain`'s constants.

    p's components 0 or in [2^-100, hi / 2], v's in {0} U [lo, hi], and an upper bound of every
    B_j within hi^2 (``bup``: B with |d_x| <= |p_x| + max |c_x|, the same in y, and r_max), as
    ``&`` of selects (no branch: the loop that calls it vectorises).
    """
    avx = abs(vx)
    avy = abs(vy)
    ex = abs(px) + cxm
    ey = abs(py) + cym
    bup = 2 * (avx * avx + avy * avy) + 4 * lam * (ex * avx + ey * avy) + lam * lam * (ex * ex + ey * ey + rm2)
    return (par_ok & _mag(px, _PMIN, ph) & _mag(py, _PMIN, ph) & _mag(vx, lo, hi) & _mag(vy, lo, hi)
            & (bup <= bmax))


@numba.njit(cache=True, error_model="numpy")
def _block(nb, S, L, cen, rad, val, par_ok, lam, lo, hi, f, gb, uu, cxm, cym, rm2, ph, bmax):  # type: ignore[no-untyped-def]
    """The block phase of :func:`fast_rows`: per-line data, t's signs and w_{j*}'s test for ``nb`` states.

    Loops over the block's states without data-dependent branches, so that LLVM vectorises
    them: the domain test, then four lines per pass, two in a last one (:func:`_tline`), the
    gather of line j* and w_{j*}, then the same passes against w_{j*} (:func:`_wline`). The inputs are S's first
    rows (copied by the caller); ``cen``, ``rad``, ``val`` the padded scene (``val``: eps, or
    +inf for a padding line).
    """
    B = BLOCK
    for q in range(nb):
        # The domain (in_range), sufficiently and per state (fast_rows' docstring):
        # p's components 0 or in [2^-100, hi / 2], v's in {0} U [lo, hi], and an upper bound of
        # every B_j within hi^2; the scene's part (centres, radii, lam) is par_ok.
        okq = in_domain(S[_PX * B + q], S[_PY * B + q], S[_VX * B + q], S[_VY * B + q], par_ok, lam, lo, hi, cxm, cym,
                        rm2, ph, bmax)
        S[_OK * B + q] = 1.0 if okq else 0.0
        S[_TOK * B + q] = 1.0
        S[_JST * B + q] = -1.0
        S[_JR * B + q] = -np.inf
    kp = cen.shape[0]
    g0 = 0
    while g0 < kp:
        # Four lines per pass (two in the last if two are left; the scene is padded to a multiple
        # of two with unguarded copies of line 0): t's test, the accumulators and the loads of the
        # state are shared by the lines of a pass.
        c0x, c0y, r0, u0 = cen[g0, 0], cen[g0, 1], rad[g0], val[g0]
        c1x, c1y, r1, u1 = cen[g0 + 1, 0], cen[g0 + 1, 1], rad[g0 + 1], val[g0 + 1]
        f0 = float(g0)
        if kp - g0 >= _GRP:
            c2x, c2y, r2, u2 = cen[g0 + 2, 0], cen[g0 + 2, 1], rad[g0 + 2], val[g0 + 2]
            c3x, c3y, r3, u3 = cen[g0 + 3, 0], cen[g0 + 3, 1], rad[g0 + 3], val[g0 + 3]
            Lg = L[g0 * _NF * B:(g0 + _GRP) * _NF * B]
            for q in range(nb):
                px, py, vx, vy, tx, ty, tok, js, jd = _tstate(S, q)
                tok, js, jd = _tline(Lg, 0, q, px, py, vx, vy, tx, ty, c0x, c0y, r0, u0, f0, tok, js, jd, lam, f, gb,
                                     uu)
                tok, js, jd = _tline(Lg, 1, q, px, py, vx, vy, tx, ty, c1x, c1y, r1, u1, f0 + 1.0, tok, js, jd, lam,
                                     f, gb, uu)
                tok, js, jd = _tline(Lg, 2, q, px, py, vx, vy, tx, ty, c2x, c2y, r2, u2, f0 + 2.0, tok, js, jd,
                                     lam, f, gb, uu)
                tok, js, jd = _tline(Lg, 3, q, px, py, vx, vy, tx, ty, c3x, c3y, r3, u3, f0 + 3.0, tok, js, jd,
                                     lam, f, gb, uu)
                _tstore(S, q, tok, js, jd)
            g0 += _GRP
        else:
            Lg = L[g0 * _NF * B:(g0 + _PAD) * _NF * B]
            for q in range(nb):
                px, py, vx, vy, tx, ty, tok, js, jd = _tstate(S, q)
                tok, js, jd = _tline(Lg, 0, q, px, py, vx, vy, tx, ty, c0x, c0y, r0, u0, f0, tok, js, jd, lam, f, gb,
                                     uu)
                tok, js, jd = _tline(Lg, 1, q, px, py, vx, vy, tx, ty, c1x, c1y, r1, u1, f0 + 1.0, tok, js, jd, lam,
                                     f, gb, uu)
                _tstore(S, q, tok, js, jd)
            g0 += _PAD
    # ---- certificate 2 for w_{j*} (the most common answer where t is not feasible), also over
    # the block: the projection onto each state's farthest violated line, then its residuals
    # against every line in branch-free loops (with multi_rows' active test at w).
    # The line j* of each state, gathered (scalar loads), then w_{j*} in a loop LLVM vectorises.
    for q in range(nb):
        jq = int(S[_JST * B + q])
        jj = jq if jq >= 0 else 0
        o = jj * _NF * B + q
        S[_GAX * B + q] = L[o + _AX * B]
        S[_GAY * B + q] = L[o + _AY * B]
        S[_GB * B + q] = L[o + _B * B]
        S[_GBS * B + q] = L[o + _BS * B]
        S[_GNA * B + q] = L[o + _NA * B]
        S[_GG * B + q] = L[o + _G * B]
    for q in range(nb):
        wxq, wyq, wrq = _proj_line(S[_GAX * B + q], S[_GAY * B + q], S[_GB * B + q], S[_GBS * B + q], S[_GNA * B + q],
                                   S[_GG * B + q] == 1.0, S[_TX * B + q], S[_TY * B + q], gb, uu)
        S[_WX * B + q] = wxq
        S[_WY * B + q] = wyq
        S[_WR * B + q] = wrq
        fin = (abs(wxq) <= _FMAX) & (abs(wyq) <= _FMAX) & (abs(wrq) <= _FMAX)
        S[_WOK * B + q] = 1.0 if ((S[_JST * B + q] >= 0) & fin) else 0.0
    # w_{j*}'s residuals against every line: certificate 2 and multi_rows' active test at w.
    g0 = 0
    while g0 < kp:
        f0 = float(g0)
        if kp - g0 >= _GRP:
            Lg = L[g0 * _NF * B:(g0 + _GRP) * _NF * B]
            for q in range(nb):
                x, y, wr, js, wok = _wstate(S, q)
                wok = _wline(Lg, 0, q, x, y, wr, js, f0, wok, f, gb, uu)
                wok = _wline(Lg, 1, q, x, y, wr, js, f0 + 1.0, wok, f, gb, uu)
                wok = _wline(Lg, 2, q, x, y, wr, js, f0 + 2.0, wok, f, gb, uu)
                wok = _wline(Lg, 3, q, x, y, wr, js, f0 + 3.0, wok, f, gb, uu)
                S[_WOK * B + q] = wok
            g0 += _GRP
        else:
            Lg = L[g0 * _NF * B:(g0 + _PAD) * _NF * B]
            for q in range(nb):
                x, y, wr, js, wok = _wstate(S, q)
                wok = _wline(Lg, 0, q, x, y, wr, js, f0, wok, f, gb, uu)
                wok = _wline(Lg, 1, q, x, y, wr, js, f0 + 1.0, wok, f, gb, uu)
                S[_WOK * B + q] = wok
            g0 += _PAD


@numba.njit(cache=True, error_model="numpy")
def fast_rows(pf, vf, tf, centres, radii, lam, u_max, eps, lo, hi, cert, exact_rel, gamma_b, uu, check_w, depth,
              u_out, bound, active, flag):  # type: ignore[no-untyped-def]
    r"""Certified answers for the half-plane problem (module docstring); returns the number of flagged rows.

    Per state ``i``: ``flag[i]`` True where no certificate holds (or the state is not surely in
    the domain of :func:`cbfverify.multi.in_range`, below, or the answer's radius fails
    ``multi_rows``' rule for a float answer): the row's other outputs are then meaningless and
    the caller runs ``multi_rows`` on it. Otherwise ``u_out[i]``, ``bound[i]`` and ``active[i, :]``
    are the certified minimiser, its error radius and the active lines (module docstring), or
    NaN, NaN and False where certificate 4 proves the constraint set empty. ``check_w`` is True
    except in a test of the certificate (:func:`pair_certified`).

    ``depth`` is :data:`DEPTH_FULL` (3) but where the cost of the parts is measured
    (:func:`cbfverify.multi_bench.fast_path_parts`): at 0 only the block phase runs and every row
    is flagged; at 1 the rows that certificates 1 and 2 do not settle are flagged; at 2 also those
    the search's first vertex step does not certify. Every depth is a correct fast path (a flagged
    row is decided by ``multi_rows``), only a slower one; a row settled at a lower depth is
    settled with the same values at a higher one.

    The domain is tested per state, by a sufficient condition, instead of per line (the per-line
    minima and maxima cost ~20 % of the block): ``lam``, ``u_max`` and every radius in
    :math:`[10^{-60}, 10^{60}]`; every component of ``p`` and of every centre 0 or of magnitude in
    :math:`[2^{-100}, 10^{60}/2]`; every component of ``v`` 0 or in :math:`[10^{-60}, 10^{60}]`;
    :math:`\lambda^2 r_{\min}^2 (1 - 2^{-40}) \ge 10^{-120}`; and a bound of every :math:`B_j`
    (``bup``: the sum :math:`B` with :math:`|d_x| \le |p_x| + \max_k |c_{k,x}|`, the same in y, and
    :math:`r_{\max}`) at most :math:`10^{120}(1 - 2^{-40})`. It implies ``in_range``: a nonzero
    :math:`p_x - c_x` of two doubles that are 0 or at least :math:`2^{-100}` in magnitude is a
    nonzero multiple of :math:`2^{-152} > 10^{-60}` (or at least :math:`2^{-100}` with a zero or
    opposite signs), and at most :math:`10^{60}`; the computed :math:`B_j` lies within a factor
    :math:`1 \pm 40u` of its bound and of :math:`\lambda^2 r_j^2`, far inside the :math:`2^{-40}`
    margins. A state of ``in_range`` that fails it (a coordinate below :math:`2^{-100}`, say) is
    flagged, and ``multi_rows`` decides it with the exact test, as before.
    """
    n = pf.shape[0]
    k = radii.shape[0]
    f = cert
    gb = gamma_b
    B = BLOCK
    S = np.zeros(_NS * B)
    cen, rad, val = padded_scene(centres, radii, eps)
    L = np.zeros(len(rad) * _NF * B)
    W = np.empty((4, k))
    par_ok, cxm, cym, rm2, ph, bmax = scene_domain(centres, radii, lam, u_max, lo, hi)
    count = 0
    uf = u_out.reshape(2 * n)  # u_out's rows, flat (a loop storing u_out[i, 0], u_out[i, 1] stays scalar)
    for s0 in range(0, n, B):
        nb = min(B, n - s0)
        load_block(S, pf, vf, tf, s0, nb, BLOCK)
        _block(nb, S, L, cen, rad, val, par_ok, lam, lo, hi, f, gb, uu, cxm, cym, rm2, ph, bmax)
        if depth < 1:
            for q in range(nb):
                flag[s0 + q] = True
            count += nb
            continue
        # ---- certificates 1 and 2 where the answer passes the quick test of multi_rows' rule
        # (_kept's first test: the usual case), for every state of the block in a loop without
        # branches (LLVM vectorises it; which certificate holds is unpredictable): u, the
        # radius and the flag are written for every row (a row left flagged has meaningless
        # outputs, a row settled below overwrites them), S[_SET] marks the rows settled here.
        for q in range(nb):
            tk = S[_TOK * B + q] == 1.0
            tx = S[_TX * B + q]
            ty = S[_TY * B + q]
            wx = S[_WX * B + q]
            wy = S[_WY * B + q]
            wr = S[_WR * B + q]
            # t: radius 0, so multi_rows' rule (0 <= 2^20 u S, S >= 0) always keeps it; w_{j*}:
            # _kept's quick test.
            quick = _kept_quick(wr, tx, ty, wx, wy, exact_rel, uu)
            st = (S[_OK * B + q] == 1.0) & (tk | ((S[_WOK * B + q] == 1.0) & quick))
            S[_UX * B + q] = tx if tk else wx
            S[_UY * B + q] = ty if tk else wy
            S[_UR * B + q] = 0.0 if tk else wr
            S[_SET * B + q] = 1.0 if st else 0.0
        # Copied out, one output array per loop (with more, LLVM leaves the loop scalar).
        for q in range(nb):
            uf[2 * (s0 + q)] = S[_UX * B + q]
            uf[2 * (s0 + q) + 1] = S[_UY * B + q]
        for q in range(nb):
            bound[s0 + q] = S[_UR * B + q]
        for q in range(nb):
            flag[s0 + q] = S[_SET * B + q] != 1.0
        # The active lines at t or w_{j*} (every row: the others' are overwritten or meaningless).
        for q in range(nb):
            i = s0 + q
            fa = _TACT if S[_TOK * B + q] == 1.0 else _WACT
            for j in range(k):
                active[i, j] = _at(L, j, fa, q) == 1.0
        # ---- the other rows: w_{j*} under the rule's full test, else the search
        for q in range(nb):
            if S[_SET * B + q] == 1.0:
                continue
            i = s0 + q
            okq = S[_OK * B + q] == 1.0
            tx = S[_TX * B + q]
            ty = S[_TY * B + q]
            wx = S[_WX * B + q]
            wy = S[_WY * B + q]
            wr = S[_WR * B + q]
            if not okq:
                count += 1
                continue
            if S[_WOK * B + q] == 1.0:
                # w_{j*} certified (t is not: an in-domain row with t certified is settled above),
                # its outputs written above: kept if its radius passes the rule's full test.
                if _kept(wr, tx, ty, wx, wy, L, k, q, exact_rel, uu):
                    flag[i] = False
                else:
                    count += 1
                continue
            jst = int(S[_JST * B + q])
            certified = False
            if jst >= 0 and k >= 2:
                if depth < 2:
                    count += 1
                    continue
                certified, cx, cy, crho, on1, on2 = _first_vertex(L, q, k, jst, S[_WX * B + q], S[_WY * B + q],
                                                                  S[_WR * B + q], tx, ty, f, gb, uu, check_w)
            if not certified:
                if depth < 3:
                    count += 1
                    continue
                for j in range(k):
                    W[3, j] = 0.0
                if jst >= 0:
                    W[0, jst] = S[_WX * B + q]
                    W[1, jst] = S[_WY * B + q]
                    W[2, jst] = S[_WR * B + q]
                    W[3, jst] = 1.0
                certified, cx, cy, crho, on1, on2 = _search(L, W, q, k, jst, tx, ty, f, gb, uu, check_w)
            if on1 == -2:
                # Certificate 4: the constraint set is empty (u NaN, as MultiFilterResult has it).
                write_empty(i, k, u_out, bound, active, flag)
                continue
            if not certified:
                count += 1
                continue
            if not _kept(crho, tx, ty, cx, cy, L, k, q, exact_rel, uu):
                count += 1
                continue
            flag[i] = False
            u_out[i, 0] = cx
            u_out[i, 1] = cy
            bound[i] = crho
            # multi_rows' formula, as selects: guarded, and on the candidate's lines or within e.
            for j in range(k):
                r, e = _res(L, j, q, cx, cy, crho, gb, uu)
                active[i, j] = (_at(L, j, _G, q) == 1.0) & ((j == on1) | (j == on2) | (abs(r) <= e))
    return count


def fallback_fraction(p: NDArray[np.float64], v: NDArray[np.float64], u_nom: NDArray[np.float64],
                      centres: NDArray[np.float64], radii: NDArray[np.float64], lam: float, u_max: float, eps: float,
                      depth: int = DEPTH_FULL) -> float:
    """The fraction of rows the fast path flags (sent to ``multi_rows``) for these states and obstacles.

    The fast path of :func:`cbfverify.multi._fast_rows`: :mod:`cbfverify._multi_quick`'s first
    stage, then :func:`fast_rows` on the rows it leaves, then certificate 4 over every triple
    (``_multi_quick.empty_rows``) on the rest. ``p, v, u_nom`` are ``(n, 2)``, ``u_nom``
    unsaturated; the obstacles deduplicated, K >= 2. What ``benchmarks/bench_multi.py`` reports
    as the fast path's fallback fraction; with a lower ``depth`` (:func:`fast_rows`'s, on the rows
    the first stage leaves), the fraction left after that part.
    """
    from cbfverify import multi
    from cbfverify.filters import saturate
    from cbfverify.params import FilterParams

    pf, vf = np.ascontiguousarray(p, dtype=np.float64), np.ascontiguousarray(v, dtype=np.float64)
    tf = np.ascontiguousarray(saturate(u_nom, u_max))
    n, k = pf.shape[0], radii.shape[0]
    flag = np.empty(n, np.bool_)
    prm = FilterParams(lam=lam, u_max=u_max, eps=eps)
    cnt = multi._fast_rows(pf, vf, tf, np.ascontiguousarray(centres), np.ascontiguousarray(radii), prm,
                           np.empty((n, 2)), np.empty(n), np.empty((n, k), np.bool_), flag, depth=depth)
    return cnt / max(n, 1)
