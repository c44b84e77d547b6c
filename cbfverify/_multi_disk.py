r"""The certified fast path of :func:`cbfverify.multi.multi_filter` *with* the disk (17), K >= 2.

The disk problem is :math:`\min_u \|u - \tilde u\|^2` s.t. :math:`A_j u \ge b_j` (the guarded
lines) and :math:`\|u\| \le U`. Dropping the disk leaves the half-plane problem that
:func:`cbfverify._multi_fast.fast_rows` certifies, a *relaxation* of it; so the argument of
that module's certificates applies once more: **if the half-plane minimiser is feasible for
the disk, it is the disk problem's minimiser** (every point feasible for the disk problem is
feasible for the relaxation, so none is nearer to :math:`\tilde u`, and the minimiser is
unique). And if the half-plane set is empty (certificate 4), so is the disk problem's.

:func:`disk_rows` takes the outputs of ``fast_rows`` (the half-plane answer ``x`` of radius
:math:`\rho` on every row it did not flag) and keeps a row when one of the tests below holds;
every other row is flagged, and :func:`cbfverify.multi.multi_filter` runs the unchanged
``multi_rows`` with the disk (and, after it, the unchanged exact selection) on it:

1. ``x`` is *surely inside* the disk by ``multi_rows``' own test for a candidate off the circle:
   :math:`r_D = \|x\|^2 - U^2 < -f e_D`, :math:`e_D = 2U\rho + \rho^2 + 16u(\|x\|^2 + U^2)` (the
   exact candidate, within :math:`\rho` of ``x``, then has a norm below U). The outputs of
   ``fast_rows`` stand; ``norm_active`` is ``multi_rows``' formula :math:`|r_D| \le e_D` (False
   here).
2. ``x`` is :math:`\tilde u` itself (certificate 1: the same bits, radius 0) but not surely
   inside: the saturated command (13) on the circle, up to its roundings. ``multi_rows``
   treats it as feasible for the disk where :math:`r_D \le 16u U^2` and then gives it the
   radius :math:`s = 16u\|\tilde u\|_1` (its "shrink": the exact minimiser, the radial
   projection of :math:`\tilde u` onto the disk where it lies outside, is within s of it if
   every line holds there), and requires every guarded line surely satisfied with that
   margin, :math:`r_j < -f(e_j + \|A_j\| s)`. The same test here, with ``multi_rows``'
   operations (the line data recomputed by its formulas); the row is kept with radius s,
   ``active`` and ``norm_active`` by ``multi_rows``' formulas at that radius.
3. *Certificate 6*, a line-circle point (:func:`_circle_cert`): where :math:`\tilde u` (or, if it
   is not surely inside the disk, its radial projection, within s) surely violates a line j
   whose projection :math:`w_j` is surely outside the disk, the relaxation {line j, disk} is
   minimised by the end of the chord nearest :math:`\tilde u`; if that point surely satisfies
   every other line, it is the answer (radius :math:`\rho_c + s`, ``multi_rows``' radius of its
   line-circle candidates plus the shrink). This takes the rows where the disk binds off
   :math:`\tilde u`.
4. *Certificate 5* (:func:`_line_empties_disk`): a guarded line that surely leaves the whole disk
   on its violated side empties the set (u NaN, as the general path gives an empty set).

A kept row must also pass ``multi_rows``' rule for keeping a float answer with the disk's scale
(the half-plane scale plus U; ``fast_rows`` applied it without the U and not at all with at
most one guarded line, where ``multi_rows`` without the disk keeps every answer): radius at most
:math:`2^{20} u S`, else flagged. Every test is made with the first-order estimates and the
safety factor ``f = 4`` on which ``multi_rows`` rests its float decisions (the module docstring
of :mod:`cbfverify.multi`), most of them ``multi_rows``' own (``_status`` and its outputs); what
is left (a vertex of two lines inside the disk when the half-plane answer lies outside it, a
minimiser where two certificates' margins are too thin) goes to ``multi_rows``.

:func:`feasible_rows` answers :func:`cbfverify.multi.multi_feasible` from ``fast_rows`` run with
the target 0, whose certified answer is the half-plane set's point of least norm: feasible where
it exists (without the disk) or lies surely inside the disk, infeasible where certificate 4 or 5
holds or where it lies surely outside the disk (every point of the set is at least as long).
"""

from __future__ import annotations

import math

import numba
import numpy as np

from cbfverify._multi_kernels import _GAMMA9, _active_row, _b_bound, _ecbf


@numba.njit(cache=True, error_model="numpy", inline="always")
def _lines(px, py, vx, vy, centres, radii, lam, eps, AX, AY, BB, BS, NA, GG):  # type: ignore[no-untyped-def]
    """One state's lines into the scratch arrays (length K) by ``multi_rows``' formulas: A, b, b's scale, ||A||, G."""
    for j in range(radii.shape[0]):
        dx = px - centres[j, 0]
        dy = py - centres[j, 1]
        BS[j] = _b_bound(dx, dy, vx, vy, lam, radii[j]) / _GAMMA9
        AX[j], AY[j], BB[j] = _ecbf(dx, dy, vx, vy, lam, radii[j])
        a2j = AX[j] * AX[j] + AY[j] * AY[j]
        NA[j] = math.sqrt(a2j)
        GG[j] = a2j >= eps


@numba.njit(cache=True, error_model="numpy", inline="always")
def _kept(bnd, tx, ty, x, y, u_max, exact_rel, uu, AX, AY, BS, GG):  # type: ignore[no-untyped-def]
    """``multi_rows``' rule for a float answer (x, y) of radius ``bnd`` with the disk's scale (its operations)."""
    sc = abs(tx) + abs(ty) + abs(x) + abs(y)
    for j in range(GG.shape[0]):
        if GG[j]:
            sc = max(sc, BS[j] / math.sqrt(AX[j] * AX[j] + AY[j] * AY[j]))
    sc += u_max
    return bnd <= exact_rel * uu * sc


@numba.njit(cache=True, error_model="numpy")
def disk_rows(pf, vf, tf, centres, radii, lam, u_max, eps, cert, exact_rel, gamma_b, uu, u_out, bound, active,
              flag, norm_active):  # type: ignore[no-untyped-def]
    """Keep ``fast_rows``' half-plane answers that are the disk problem's (module docstring); returns the flagged count.

    ``pf, vf, tf`` ``(n, 2)`` (``tf`` saturated), the obstacles deduplicated (K >= 2); ``u_out``,
    ``bound``, ``active`` and ``flag`` are ``fast_rows``' outputs for the same rows, updated in
    place: a row not kept is flagged (its outputs then meaningless), a kept row gets its disk
    radius and ``active``; ``norm_active`` is written for every row not flagged.
    """
    n = pf.shape[0]
    k = radii.shape[0]
    f = cert
    gb = gamma_b
    um2 = u_max * u_max
    count = 0
    AX, AY, BB, BS, NA = np.empty(k), np.empty(k), np.empty(k), np.empty(k), np.empty(k)
    GG = np.empty(k, np.bool_)
    for i in range(n):
        if flag[i]:
            count += 1
            continue
        rc = bound[i]
        if math.isnan(rc):
            # Certificate 4: the half-plane set is empty, and so is the disk problem's.
            norm_active[i] = False
            continue
        x = u_out[i, 0]
        y = u_out[i, 1]
        tx = tf[i, 0]
        ty = tf[i, 1]
        n2 = x * x + y * y
        dres = n2 - um2
        derr = 2 * u_max * rc + rc * rc + 16 * uu * (n2 + um2)
        inside = dres < -f * derr
        if inside:
            # Test 1: fast_rows' outputs stand if the rule keeps them, by its quick test (the scale's
            # first part: a float sum is monotone in each term) or, with the lines, the whole scale.
            norm_active[i] = abs(dres) <= derr
            if rc <= exact_rel * uu * (abs(tx) + abs(ty) + abs(x) + abs(y) + u_max):
                continue
        _lines(pf[i, 0], pf[i, 1], vf[i, 0], vf[i, 1], centres, radii, lam, eps, AX, AY, BB, BS, NA, GG)
        if inside and _kept(rc, tx, ty, x, y, u_max, exact_rel, uu, AX, AY, BS, GG):
            continue
        nt2 = tx * tx + ty * ty
        dt = nt2 - um2
        if (rc == 0.0) and (x == tx) and (y == ty):
            # Test 2: u~ itself on the circle, with multi_rows' shrink s and every guarded line
            # surely satisfied with the margin ||A_j|| s.
            if not inside and dres <= 16 * uu * um2:
                s = 16 * uu * (abs(tx) + abs(ty))
                lines_ok = True
                for j in range(k):
                    if GG[j]:
                        r = BB[j] - (AX[j] * tx + AY[j] * ty)
                        e0 = NA[j] * 0.0 + gb * BS[j] + 8 * uu * (abs(AX[j] * tx) + abs(AY[j] * ty))
                        lines_ok = lines_ok and (r < -f * (e0 + NA[j] * s))
                if lines_ok and _kept(s, tx, ty, x, y, u_max, exact_rel, uu, AX, AY, BS, GG):
                    bound[i] = s
                    _active_row(i, tx, ty, s, -1, -1, gb, uu, AX, AY, BB, BS, NA, GG, active)
                    norm_active[i] = abs(dres) <= 2 * u_max * s + s * s + 16 * uu * (n2 + um2)
                    continue
        elif dt <= 16 * uu * um2:
            # Certificate 6 (a line-circle point), with the shrink of test 2 where u~ is not surely
            # inside the disk.
            s6 = 0.0 if dt < -f * (16 * uu * (nt2 + um2)) else 16 * uu * (abs(tx) + abs(ty))
            ok6, x6, y6, r6, j6 = _circle_cert(tx, ty, u_max, f, gb, uu, s6, AX, AY, BB, BS, NA, GG)
            if ok6 and _kept(r6, tx, ty, x6, y6, u_max, exact_rel, uu, AX, AY, BS, GG):
                u_out[i, 0] = x6
                u_out[i, 1] = y6
                bound[i] = r6
                _active_row(i, x6, y6, r6, j6, -1, gb, uu, AX, AY, BB, BS, NA, GG, active)
                norm_active[i] = True
                continue
        # Not kept: certificate 5 (module docstring), else flagged for multi_rows.
        if _line_empties_disk(u_max, gb, uu, AX, AY, BB, BS, GG):
            u_out[i, 0] = np.nan
            u_out[i, 1] = np.nan
            bound[i] = np.nan
            for j in range(k):
                active[i, j] = False
            norm_active[i] = False
        else:
            flag[i] = True
            count += 1
    return count


@numba.njit(cache=True, error_model="numpy", inline="always")
def _line_empties_disk(u_max, gb, uu, AX, AY, BB, BS, GG):  # type: ignore[no-untyped-def]
    r"""Certificate 5: some guarded line surely leaves the whole disk on its violated side (the set is empty).

    ``multi_rows``' test that line j misses the circle (its line-circle candidates surely do not
    exist: :math:`\tau^2 < -\delta\tau^2`, that kernel's operations) with :math:`b_j > 0`: then
    :math:`A_j u \le \|A_j\| U < b_j` on the whole disk. The lines are :func:`_lines`'.
    """
    for j in range(GG.shape[0]):
        axj, ayj, bj = AX[j], AY[j], BB[j]
        if not GG[j] or not (bj > 0):
            continue
        a2j = axj * axj + ayj * ayj
        naj = math.sqrt(a2j)
        a1j = abs(axj) + abs(ayj)
        beta = bj / naj
        tau2 = u_max * u_max - bj * bj / a2j
        sj = (gb * BS[j] + 4 * uu * a1j * u_max) / naj
        dbeta = sj + 4 * uu * abs(beta)
        dtau2 = 2 * abs(beta) * dbeta + dbeta * dbeta + 8 * uu * (u_max * u_max + beta * beta)
        if tau2 < -dtau2 and math.isfinite(tau2) and math.isfinite(dtau2):
            return True
    return False


@numba.njit(cache=True, error_model="numpy")
def feasible_rows(pf, vf, centres, radii, lam, u_max, eps, cert, gamma_b, uu, norm_bound, u_out, bound, flag,
                  out):  # type: ignore[no-untyped-def]
    r"""Feasibility from ``fast_rows``' answers for the target 0 (module docstring); returns the flagged count.

    With the target 0 the half-plane answer ``x`` is the half-plane set's point of least norm.
    A row ``fast_rows`` did not flag is: infeasible where certificate 4 empties the half-plane
    set; without the disk, feasible otherwise; with it, feasible where ``x`` is surely inside the
    disk (test 1 of the module docstring), infeasible where ``x`` is surely outside it
    (:math:`\|x\|^2 - U^2 > f e_D`: every point of the half-plane set is at least as long as the
    exact ``x``, longer than U) or where certificate 5 holds, and flagged otherwise. ``out`` is
    written on the rows not flagged.
    """
    n = pf.shape[0]
    k = radii.shape[0]
    f = cert
    um2 = u_max * u_max
    count = 0
    AX, AY, BB, BS, NA = np.empty(k), np.empty(k), np.empty(k), np.empty(k), np.empty(k)
    GG = np.empty(k, np.bool_)
    for i in range(n):
        if flag[i]:
            count += 1
            continue
        rc = bound[i]
        if math.isnan(rc):
            out[i] = False
            continue
        if not norm_bound:
            out[i] = True
            continue
        x = u_out[i, 0]
        y = u_out[i, 1]
        n2 = x * x + y * y
        dres = n2 - um2
        derr = 2 * u_max * rc + rc * rc + 16 * uu * (n2 + um2)
        if dres < -f * derr:
            out[i] = True
        elif dres > f * derr:
            out[i] = False
        else:
            _lines(pf[i, 0], pf[i, 1], vf[i, 0], vf[i, 1], centres, radii, lam, eps, AX, AY, BB, BS, NA, GG)
            if _line_empties_disk(u_max, gamma_b, uu, AX, AY, BB, BS, GG):
                out[i] = False
            else:
                flag[i] = True
                count += 1
    return count


@numba.njit(cache=True, error_model="numpy", inline="always")
def _circle_cert(tx, ty, u_max, f, gb, uu, shrink, AX, AY, BB, BS, NA, GG):  # type: ignore[no-untyped-def]
    r"""Certificate 6: a line-circle point that is the disk problem's minimiser; (certified, x, y, radius, line).

    ``shrink`` is 0 where :math:`\tilde u` is surely inside the disk, else its radius s (case 2 of
    the module docstring; then :math:`\tilde u'`, its radial projection onto the disk, within s of
    it, stands in for it, and every margin below is widened by s). ``AX, AY, BB, BS, NA, GG``
    are the state's lines (:func:`_lines`).
    For each guarded line j (in index order) that :math:`\tilde u'` surely violates (:math:`r_j >
    f(e_j + \|A_j\|s)`) and whose projection :math:`w_j` (radius :math:`\rho_w + s`) is surely
    outside the disk: the relaxation {line j, disk} has as its minimiser the end of the chord
    (line j within the disk) nearest :math:`\tilde u'` (:math:`\tilde u'` lies in the disk on the
    violated side, so a segment from it to any point of the relaxation's set crosses the chord;
    on the line, the distance grows away from :math:`w_j`, which lies beyond the chord). The
    chord must surely exist (``multi_rows``' line-circle candidates valid and not unsure), its
    nearer end be surely the nearer, and that point surely satisfy every other guarded line at
    the radius :math:`\rho_c + s`: then it is the minimiser (a feasible minimiser of a
    relaxation), and, projection onto a convex set being 1-Lipschitz, the minimiser for
    :math:`\tilde u` is within s of it.
    """
    k = GG.shape[0]
    um2 = u_max * u_max
    for j in range(k):
        if not GG[j]:
            continue
        axj, ayj, bj, bsj, naj = AX[j], AY[j], BB[j], BS[j], NA[j]
        a2j = axj * axj + ayj * ayj
        a1j = abs(axj) + abs(ayj)
        r = bj - (axj * tx + ayj * ty)
        e0 = naj * 0.0 + gb * bsj + 8 * uu * (abs(axj * tx) + abs(ayj * ty))
        if not (r > f * (e0 + naj * shrink)):
            continue
        # w_j, multi_rows' projection candidate, surely outside the disk at its radius plus s.
        mu = (bj - (axj * tx + ayj * ty)) / a2j
        wx = tx + mu * axj
        wy = ty + mu * ayj
        rw = 8 * uu * ((abs(tx) + abs(ty)) + abs(mu) * a1j) + (gb * bsj + 4 * uu * a1j * (abs(wx) + abs(wy))) / naj
        rw = rw + shrink
        nw = wx * wx + wy * wy
        if not (nw - um2 > f * (2 * u_max * rw + rw * rw + 16 * uu * (nw + um2))):
            continue
        # The chord's ends: multi_rows' line-circle candidates of line j, with their radius.
        beta = bj / naj
        cx = bj / a2j * axj
        cy = bj / a2j * ayj
        ex = -ayj / naj
        ey = axj / naj
        tau2 = u_max * u_max - bj * bj / a2j
        tau = math.sqrt(tau2 if tau2 >= 0.0 else 0.0)
        sj = (gb * bsj + 4 * uu * a1j * u_max) / naj
        dbeta = sj + 4 * uu * abs(beta)
        dtau2 = 2 * abs(beta) * dbeta + dbeta * dbeta + 8 * uu * (u_max * u_max + beta * beta)
        q1 = math.sqrt(dtau2)
        q2 = dtau2 / (tau if tau > 0 else 1.0)
        dtau = q1 if q1 <= q2 else q2
        if not (tau > 0):
            dtau = math.sqrt(dtau2)
        rho_c = dbeta + dtau + 8 * uu * (abs(beta) + tau + u_max)
        if not ((tau2 >= -dtau2) and not (abs(tau2) <= dtau2)):
            continue
        xp = cx + 1.0 * tau * ex
        yp = cy + 1.0 * tau * ey
        xm = cx + -1.0 * tau * ex
        ym = cy + -1.0 * tau * ey
        if not (math.isfinite(xp) and math.isfinite(yp) and math.isfinite(xm) and math.isfinite(ym)
                and math.isfinite(rho_c)):
            continue
        dp = math.sqrt((xp - tx) ** 2 + (yp - ty) ** 2)
        dm = math.sqrt((xm - tx) ** 2 + (ym - ty) ** 2)
        rc = rho_c + shrink
        # The nearer end surely the nearer: the two distances apart by more than both radii twice
        # over and the roundings of the distances.
        gap = 2 * (rc + rc) + f * 16 * uu * (abs(xp) + abs(yp) + abs(xm) + abs(ym) + 2 * (abs(tx) + abs(ty)))
        if dp + gap < dm:
            x, y = xp, yp
        elif dm + gap < dp:
            x, y = xm, ym
        else:
            continue
        ok = True
        for m in range(k):
            if m == j or not GG[m]:
                continue
            rm = BB[m] - (AX[m] * x + AY[m] * y)
            em = NA[m] * rc + gb * BS[m] + 8 * uu * (abs(AX[m] * x) + abs(AY[m] * y))
            if not (rm < -f * em):
                ok = False
                break
        if ok:
            return True, x, y, rc, j
    return False, 0.0, 0.0, 0.0, -1
