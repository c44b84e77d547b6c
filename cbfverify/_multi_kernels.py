r"""The compiled kernel of :func:`cbfverify.multi.multi_filter` and :func:`cbfverify.multi.multi_feasible`.

One numba loop over the states does, per state and without any ``(n, C, K)`` temporary,
what the numpy path of :mod:`cbfverify.multi` does in four passes: the domain test of
:func:`cbfverify.multi.in_range`, the coefficients (11)-(12) and the scale of :math:`b_k`, the
safeguard (16), the :math:`O(K^2)` candidates with their first-order error radii
(:func:`cbfverify.multi._candidates`) and the three-way classification and choice
(:func:`cbfverify.multi._select_kernel`). Every floating-point operation is the one of the
numpy path, in the same order (numba never contracts ``a * b + c`` into an FMA without
``fastmath``, which is not used), so the outputs agree bit for bit; ``tests/test_multi_kernel.py``
checks it on many generated scenes, near-degenerate ones included.

What it does *differently* is the order of work, never its result:

* a candidate's residuals against the K lines (the :math:`C \times K` inner loop of the numpy
  path) are evaluated lazily, only for the candidates the decision needs: the candidates in
  increasing distance from :math:`\tilde u` until the first surely feasible one (the choice and
  the nearest surely feasible candidate ``q`` are the first of status 1-or-2 and of status 1 in
  that order, ties to the lower index as in the numpy path), then the competitors (candidates
  whose distance minus radius is within ``q``'s reach, a test that needs no residual), then the
  projections that could dominate an ``unsure`` candidate. Where no candidate is surely
  feasible, every candidate is classified (the infeasibility verdict ``no`` needs them all);
* :math:`\|A_k\|` is computed once per line instead of once per (candidate, line) pair (the
  same square root of the same number).

The states it flags (``exact``, or neither surely feasible nor surely infeasible) go, as before,
to the exact selection of :mod:`cbfverify.multi`, unchanged.

One obstacle without the disk has two loops: :func:`single_rows` (the general kernel's decisions
for two candidates, written as selects) and :func:`single_fast`, the same values with the
saturation (13) fused in and flat arrays, so that :func:`cbfverify.multi.multi_filter` needs no
separate finiteness scan, saturation pass or masking at K = 1; any row it cannot settle (outside
the domain, a saturation needing the exact fallback, a non-finite input or projection) sends the
whole batch to the general path, which raises the right error or handles the row.
"""

from __future__ import annotations

import math

import numba
import numpy as np

from cbfverify import formulas, rounding
from cbfverify._kernels import _BIG, _NORMAL_MIN, _TINY, _ecbf, _jit

# The very b_error_bound of cbfverify.rounding (its gamma compiled alongside).
_GAMMA9 = rounding.gamma(9)
#: Candidates multi_rows takes by a scan for the nearest unclassified one before it takes the rest
#: from a heap (the same order; a scan costs O(K^2), the heap O(K^2) once and O(log K) a candidate).
SCAN_STEPS = 16


@numba.njit(cache=True)
def _gamma9(k: int) -> float:
    """``rounding.gamma(9)``, the only gamma ``b_error_bound`` calls, as a constant (no division per call)."""
    return _GAMMA9


# The very b_error_bound of cbfverify.rounding, its gamma(9) bound to the constant.
_b_bound = _jit(rounding.b_error_bound, gamma=_gamma9)


@numba.njit(cache=True, error_model="numpy")
def _mag_ok(a: float, lo: float, hi: float) -> bool:
    m = abs(a)
    return (m == 0) or ((m >= lo) and (m <= hi))


# inline="always": numba inlines it in its own IR. Left to LLVM, the call (20 array arguments,
# each a struct) was not inlined once the loop had an early exit, and cost ~3x the whole kernel.
@numba.njit(cache=True, error_model="numpy", inline="always")
def _status(c, xs, ys, rho, unsure, onj, onk, on_circ, ax, ay, na, b, bscale, g, k, norm_bound, u_max, t1, f, uu,
            gb):  # type: ignore[no-untyped-def]
    """Classify valid candidate ``c`` exactly as ``_select_kernel`` does: (status, viol)."""
    xc = xs[c]
    yc = ys[c]
    rc = rho[c]
    um2 = u_max * u_max
    shrink = 0.0
    dres = 0.0
    derr = 0.0
    if norm_bound and not on_circ[c]:
        n2 = xc * xc + yc * yc
        dres = n2 - um2
        derr = 2 * u_max * rc + rc * rc + 16 * uu * (n2 + um2)
        if c == 0 and not (dres < -f * derr):
            shrink = 16 * uu * t1
    sure = not unsure[c]
    viol = False
    acc = True
    j = -1
    # Stop at the first violated line: the status is then -1 whatever the others say.
    while j + 1 < k and not viol:
        j += 1
        if j == onj[c] or j == onk[c] or not g[j]:
            continue
        r = b[j] - (ax[j] * xc + ay[j] * yc)
        e = na[j] * rc + gb * bscale[j] + 8 * uu * (abs(ax[j] * xc) + abs(ay[j] * yc))
        if not (r < -f * (e + na[j] * shrink)):
            sure = False
        if not (r <= f * e):
            viol = True
        if not (r <= 0):
            acc = False
    if norm_bound and not on_circ[c]:
        if c == 0:
            if not (dres <= 16 * uu * um2):
                sure = False
                acc = False
                viol = True
        else:
            if not (dres < -f * derr):
                sure = False
            if not (dres <= f * derr):
                viol = True
            if not (dres <= 0):
                acc = False
    if viol:
        return -1, True
    if sure:
        return 1, False
    if acc:
        return 2, False
    return 0, False


@numba.njit(cache=True, error_model="numpy", inline="always")
def _before(dist, a, b):  # type: ignore[no-untyped-def]
    """Candidate ``a`` comes before ``b`` in (distance, index) order: the scan's order (lower index on ties)."""
    return dist[a] < dist[b] or (dist[a] == dist[b] and a < b)


@numba.njit(cache=True, error_model="numpy")
def _sift_down(heap, m, pos, dist):  # type: ignore[no-untyped-def]
    """Restore the heap order of ``heap[:m]`` below ``pos`` (a min-heap by :func:`_before`)."""
    while True:
        left = 2 * pos + 1
        if left >= m:
            return
        s = left
        if left + 1 < m and _before(dist, heap[left + 1], heap[left]):
            s = left + 1
        if not _before(dist, heap[s], heap[pos]):
            return
        heap[s], heap[pos] = heap[pos], heap[s]
        pos = s


@numba.njit(cache=True, error_model="numpy", inline="always")
def _active_row(i, x, y, rc, on1, on2, gb, uu, ax, ay, b, bscale, na, g, active):  # type: ignore[no-untyped-def]
    """``active`` of row ``i`` at the answer (x, y) of radius ``rc`` on lines ``on1``, ``on2`` (-1: none).

    The guarded lines the answer lies on, and the guarded lines whose residual is within its
    estimate ``e``; the formula of :func:`multi_rows` and of ``cbfverify._multi_disk``.
    """
    for j in range(g.shape[0]):
        if (j == on1 or j == on2) and g[j]:
            active[i, j] = True
        elif g[j]:
            r = b[j] - (ax[j] * x + ay[j] * y)
            e = na[j] * rc + gb * bscale[j] + 8 * uu * (abs(ax[j] * x) + abs(ay[j] * y))
            active[i, j] = abs(r) <= e
        else:
            active[i, j] = False


@numba.njit(cache=True, error_model="numpy")
def multi_rows(pf, vf, tf, centres, radii, lam, u_max, eps, norm_bound, feas_only, lo, hi, cert, exact_rel, gamma_b,
               uu, u_out, yes, no, exact, bound, active, norm_active):  # type: ignore[no-untyped-def]
    """Every state of the batch; returns the index of the first state outside the domain, or -1.

    Outputs per state ``i``: ``u_out[i]`` the choice, ``yes``/``no`` (surely feasible / surely
    infeasible), ``exact`` (resolve exactly), ``bound`` (the error estimate), ``active[i, :]`` and
    ``norm_active`` at the choice: the values of ``cbfverify.multi._select_kernel``. With
    ``feas_only`` only ``yes`` and ``no`` are meaningful (the target is then 0, and the first
    surely feasible candidate in index order settles ``yes``).
    """
    n = pf.shape[0]
    k = radii.shape[0]
    npair = k * (k - 1) // 2
    nc = 1 + k + npair + (2 * k if norm_bound else 0)
    f = cert
    gb = gamma_b
    lo2 = lo * lo
    hi2 = hi * hi
    # Per-line data of the current state.
    ax = np.empty(k)
    ay = np.empty(k)
    b = np.empty(k)
    bscale = np.empty(k)
    a2 = np.empty(k)
    na = np.empty(k)
    safe_na = np.empty(k)
    a1 = np.empty(k)
    g = np.empty(k, np.bool_)
    # Per-candidate data: the lines each lies on by construction (-1: none), the circle.
    onj = np.full(nc, -1, np.int64)
    onk = np.full(nc, -1, np.int64)
    on_circ = np.zeros(nc, np.bool_)
    for j in range(k):
        onj[1 + j] = j
    p = 0
    for i1 in range(k):
        for j1 in range(i1 + 1, k):
            onj[1 + k + p] = i1
            onk[1 + k + p] = j1
            p += 1
    if norm_bound:
        for s in range(2):
            for j in range(k):
                onj[1 + k + npair + s * k + j] = j
                on_circ[1 + k + npair + s * k + j] = True
    xs = np.empty(nc)
    ys = np.empty(nc)
    rho = np.empty(nc)
    valid = np.empty(nc, np.bool_)
    unsure = np.empty(nc, np.bool_)
    st = np.empty(nc, np.int64)
    done = np.empty(nc, np.bool_)
    re = np.empty(nc)
    dist = np.empty(nc)
    heap = np.empty(nc, np.int64)
    um2 = u_max * u_max
    par_ok = (lo <= lam <= hi) and (lo <= u_max <= hi)
    for j in range(k):
        par_ok = par_ok and (lo <= radii[j] <= hi)
    first_bad = -1
    for i in range(n):
        px = pf[i, 0]
        py = pf[i, 1]
        vx = vf[i, 0]
        vy = vf[i, 1]
        tx = tf[i, 0]
        ty = tf[i, 1]
        # ---- domain (in_range) and coefficients (11)-(12), the scale B_k, the safeguard (16)
        ok = par_ok and _mag_ok(vx, lo, hi) and _mag_ok(vy, lo, hi)
        for j in range(k):
            dx = px - centres[j, 0]
            dy = py - centres[j, 1]
            bs = _b_bound(dx, dy, vx, vy, lam, radii[j]) / _GAMMA9
            ok = ok and _mag_ok(dx, lo, hi) and _mag_ok(dy, lo, hi) and (bs >= lo2) and (bs <= hi2)
            axj, ayj, bj = _ecbf(dx, dy, vx, vy, lam, radii[j])
            ax[j] = axj
            ay[j] = ayj
            b[j] = bj
            bscale[j] = bs
            a2[j] = axj * axj + ayj * ayj
            na[j] = math.sqrt(a2[j])
            g[j] = a2[j] >= eps
            safe_na[j] = na[j] if g[j] else 1.0
            a1[j] = abs(axj) + abs(ayj)
        if not ok:
            if first_bad < 0:
                first_bad = i
            yes[i] = False
            no[i] = False
            exact[i] = False
            continue
        # ---- candidates (cbfverify.multi._candidates, same operations in the same order)
        xs[0] = tx
        ys[0] = ty
        rho[0] = 0.0
        valid[0] = True
        unsure[0] = False
        t1 = abs(tx) + abs(ty)
        for j in range(k):
            c = 1 + j
            mu = (b[j] - (ax[j] * tx + ay[j] * ty)) / (a2[j] if g[j] else 1.0)
            wx = tx + mu * ax[j]
            wy = ty + mu * ay[j]
            shift = (gb * bscale[j] + 4 * uu * a1[j] * (abs(wx) + abs(wy))) / safe_na[j]
            xs[c] = wx
            ys[c] = wy
            rho[c] = 8 * uu * ((abs(tx) + abs(ty)) + abs(mu) * a1[j]) + shift
            valid[c] = g[j]
            unsure[c] = False
        p = 0
        for i1 in range(k):
            for j1 in range(i1 + 1, k):
                c = 1 + k + p
                p += 1
                det = ax[i1] * ay[j1] - ay[i1] * ax[j1]
                dd = det if det != 0 else 1.0
                vxx = (b[i1] * ay[j1] - b[j1] * ay[i1]) / dd
                vyy = (ax[i1] * b[j1] - ax[j1] * b[i1]) / dd
                adet = abs(det)
                det_err = 8 * uu * (abs(ax[i1] * ay[j1]) + abs(ay[i1] * ax[j1]))
                okv = g[i1] and g[j1] and (adet > 0)
                sv = (gb * bscale[i1] + 4 * uu * a1[i1] * (abs(vxx) + abs(vyy))) / safe_na[i1]
                sw = (gb * bscale[j1] + 4 * uu * a1[j1] * (abs(vxx) + abs(vyy))) / safe_na[j1]
                ad = adet if adet > 0 else 1.0
                sin_inv = safe_na[i1] * safe_na[j1] / ad
                xs[c] = vxx
                ys[c] = vyy
                rho[c] = (sv + sw) * sin_inv + 8 * uu * (abs(b[i1]) * a1[j1] + abs(b[j1]) * a1[i1]) / ad
                valid[c] = okv
                unsure[c] = g[i1] and g[j1] and (adet <= det_err)
        if norm_bound:
            for j in range(k):
                a2g = a2[j] if g[j] else 1.0
                beta = b[j] / safe_na[j]
                cx = b[j] / a2g * ax[j]
                cy = b[j] / a2g * ay[j]
                ex = -ay[j] / safe_na[j]
                ey = ax[j] / safe_na[j]
                tau2 = u_max * u_max - b[j] * b[j] / a2g
                # np.maximum(tau2, 0.0) returns its first argument unless it is smaller.
                tau = math.sqrt(tau2 if tau2 >= 0.0 else 0.0)
                s = (gb * bscale[j] + 4 * uu * a1[j] * u_max) / safe_na[j]
                dbeta = s + 4 * uu * abs(beta)
                dtau2 = 2 * abs(beta) * dbeta + dbeta * dbeta + 8 * uu * (u_max * u_max + beta * beta)
                q1 = math.sqrt(dtau2)
                q2 = dtau2 / (tau if tau > 0 else 1.0)
                dtau = q1 if q1 <= q2 else q2  # np.minimum (no NaN here: inputs finite)
                if not (tau > 0):
                    dtau = math.sqrt(dtau2)
                rho_c = dbeta + dtau + 8 * uu * (abs(beta) + tau + u_max)
                okc = g[j] and (tau2 >= -dtau2)
                unc = g[j] and (abs(tau2) <= dtau2)
                for sgn in range(2):
                    sign = 1.0 if sgn == 0 else -1.0
                    c = 1 + k + npair + sgn * k + j
                    xs[c] = cx + sign * tau * ex
                    ys[c] = cy + sign * tau * ey
                    rho[c] = rho_c
                    valid[c] = okc
                    unsure[c] = unc
        # Validity needs finite values; a constructed candidate that is not finite might exist exactly.
        for c in range(nc):
            vm = valid[c] and math.isfinite(xs[c]) and math.isfinite(ys[c]) and math.isfinite(rho[c])
            unsure[c] = unsure[c] or ((not vm) and valid[c])
            valid[c] = vm
            if not vm:
                rho[c] = np.inf
        # ---- selection (cbfverify.multi._select_kernel), residuals evaluated lazily
        ng = 0
        for j in range(k):
            if g[j]:
                ng += 1
        for c in range(nc):
            done[c] = False
            st[c] = -1
            re[c] = np.inf
            dist[c] = np.inf
            if valid[c]:
                shrink = 0.0
                if c == 0 and norm_bound:
                    n2 = tx * tx + ty * ty
                    dres = n2 - um2
                    derr = 2 * u_max * rho[0] + rho[0] * rho[0] + 16 * uu * (n2 + um2)
                    if not (dres < -f * derr):
                        shrink = 16 * uu * t1
                re[c] = rho[c] + shrink
                dist[c] = math.sqrt((xs[c] - tx) ** 2 + (ys[c] - ty) ** 2)
        any_clear = False
        if feas_only:
            for c in range(nc):
                if valid[c]:
                    s_, _v = _status(c, xs, ys, rho, unsure, onj, onk, on_circ, ax, ay, na, b, bscale, g, k,
                                     norm_bound, u_max, t1, f, uu, gb)
                    st[c] = s_
                    done[c] = True
                    if s_ == 1:
                        any_clear = True
                        break
            q = -1
            ch = -1
        else:
            # Candidates in increasing (distance, index) until the first surely feasible one: a
            # scan for the nearest one not yet classified, for the first SCAN_STEPS of them, then
            # the rest in that order from a heap. The same order either way (the scan keeps the
            # lower index on equal distances, the heap's key is (distance, index)), so the same
            # result; the heap keeps a dense scene, where hundreds of candidates can come before
            # the first surely feasible one, from costing a scan of all O(K^2) per candidate
            # (O(K^4) per state before).
            q = -1
            ch = -1
            steps = 0
            m = -1  # candidates left in the heap; -1 until it is built
            while True:
                if steps < SCAN_STEPS:
                    best = -1
                    for c in range(nc):
                        if valid[c] and not done[c] and (best < 0 or dist[c] < dist[best]):
                            best = c
                else:
                    if m < 0:
                        # A binary heap of the candidates left, keyed by (distance, index): built in
                        # O(nc), each pop O(log nc) (numba's argsort of the ~3,400 candidates at K = 80
                        # cost more than the scans it replaced).
                        m = 0
                        for c in range(nc):
                            if valid[c] and not done[c]:
                                heap[m] = c
                                m += 1
                        for pos in range(m // 2 - 1, -1, -1):
                            _sift_down(heap, m, pos, dist)
                    best = -1
                    if m > 0:
                        best = heap[0]
                        m -= 1
                        heap[0] = heap[m]
                        _sift_down(heap, m, 0, dist)
                if best < 0:
                    break
                steps += 1
                s_, _v = _status(best, xs, ys, rho, unsure, onj, onk, on_circ, ax, ay, na, b, bscale, g, k,
                                 norm_bound, u_max, t1, f, uu, gb)
                st[best] = s_
                done[best] = True
                if ch < 0 and (s_ == 1 or s_ == 2):
                    ch = best
                if s_ == 1:
                    q = best
                    any_clear = True
                    break
        yes[i] = any_clear
        if not any_clear:
            # ``no``: every valid candidate surely infeasible and none invalid-but-unsure.
            all_miss = True
            for c in range(nc):
                if not valid[c]:
                    if unsure[c]:
                        all_miss = False
                    continue
                if not done[c]:
                    s_, _v = _status(c, xs, ys, rho, unsure, onj, onk, on_circ, ax, ay, na, b, bscale, g, k,
                                     norm_bound, u_max, t1, f, uu, gb)
                    st[c] = s_
                    done[c] = True
                if st[c] != -1:
                    all_miss = False
                    break
            no[i] = all_miss
            # Not surely feasible: the row is resolved exactly unless surely infeasible (the
            # numpy path's ``exact`` flag is then irrelevant; its bound is discarded).
            exact[i] = False
            bound[i] = np.inf
            u_out[i, 0] = np.nan
            u_out[i, 1] = np.nan
            for j in range(k):
                active[i, j] = False
            norm_active[i] = False
            continue
        no[i] = False
        if feas_only:
            continue
        single = (ng <= 1) and not norm_bound
        need = False
        xh = xs[ch]
        yh = ys[ch]
        bnd = re[ch]
        reach = dist[q] + re[q] + 4 * uu * (t1 + abs(xs[q]) + abs(ys[q]))
        for c in range(nc):
            if not valid[c] or c == ch:
                continue
            if dist[c] - re[c] > reach:
                continue
            if not done[c]:
                s_, _v = _status(c, xs, ys, rho, unsure, onj, onk, on_circ, ax, ay, na, b, bscale, g, k,
                                 norm_bound, u_max, t1, f, uu, gb)
                st[c] = s_
                done[c] = True
            if st[c] < 0:
                continue
            dd = math.sqrt((xs[c] - xh) ** 2 + (ys[c] - yh) ** 2)
            bnd = max(bnd, dd + re[c])
            if dd > 2 * (re[c] + re[ch]) + 16 * uu * (abs(xs[c]) + abs(ys[c]) + abs(xh) + abs(yh)):
                need = True
        # Invalid candidates that might exist exactly, not dominated by a surely feasible projection.
        for c in range(nc):
            if valid[c] or not unsure[c]:
                continue
            dom = False
            if not on_circ[c]:
                for j in range(k):
                    if j == onj[c] or j == onk[c]:
                        pc = 1 + j
                        if valid[pc] and not done[pc]:
                            s_, _v = _status(pc, xs, ys, rho, unsure, onj, onk, on_circ, ax, ay, na, b, bscale, g,
                                             k, norm_bound, u_max, t1, f, uu, gb)
                            st[pc] = s_
                            done[pc] = True
                        if st[pc] == 1:
                            dom = True
            if not dom:
                need = True
        sc = abs(tx) + abs(ty) + abs(xh) + abs(yh)
        for j in range(k):
            if g[j]:
                sc = max(sc, bscale[j] / math.sqrt(ax[j] * ax[j] + ay[j] * ay[j]))
        if norm_bound:
            sc += u_max
        if not (bnd <= exact_rel * uu * sc):
            need = True
        if single:
            need = False
        exact[i] = need
        bound[i] = bnd
        u_out[i, 0] = xh
        u_out[i, 1] = yh
        rc = re[ch]
        _active_row(i, xh, yh, rc, onj[ch], onk[ch], gb, uu, ax, ay, b, bscale, na, g, active)
        if norm_bound:
            if on_circ[ch]:
                norm_active[i] = True
            else:
                n2 = xh * xh + yh * yh
                norm_active[i] = abs(n2 - um2) <= 2 * u_max * rc + rc * rc + 16 * uu * (n2 + um2)
        else:
            norm_active[i] = False
    return first_bad


@numba.njit(cache=True, error_model="numpy")
def single_rows(pf, vf, tf, cx, cy, r, lam, u_max, eps, lo, hi, cert, gamma_b, uu, u_out, yes, no, exact, bound,
                active, norm_active):  # type: ignore[no-untyped-def]
    """:func:`multi_rows` specialised to one obstacle without the disk: the same outputs, bit for bit.

    With one guarded line there are two candidates, the target ``t`` and its projection ``w``
    (always surely feasible: it lies on the only line), and the row is ``single`` (never sent to
    the exact selection). The general kernel's decisions reduce to the target's status: surely
    feasible (1), accepted (2), or neither; the choice is ``t`` for 1 and 2, ``w`` otherwise, and the
    error ``bound`` is ``max(0, |w - t| + rho_w)`` (``t`` chosen, ``w`` a competitor), or ``rho_w``
    (``w`` chosen, ``t`` surely infeasible), or ``max(rho_w, |t - w|)`` (``w`` chosen, ``t`` of status
    0). Written as selects so that the loop has no data-dependent branch but the domain test.
    Returns the first state outside the domain or -1; a state whose projection is not finite
    (impossible inside the domain) returns ``-2 - i`` so that the caller uses :func:`multi_rows`.
    """
    n = pf.shape[0]
    f = cert
    gb = gamma_b
    lo2 = lo * lo
    hi2 = hi * hi
    par_ok = (lo <= lam <= hi) and (lo <= u_max <= hi) and (lo <= r <= hi)
    first_bad = -1
    for i in range(n):
        px = pf[i, 0]
        py = pf[i, 1]
        vx = vf[i, 0]
        vy = vf[i, 1]
        tx = tf[i, 0]
        ty = tf[i, 1]
        dx = px - cx
        dy = py - cy
        bs = _b_bound(dx, dy, vx, vy, lam, r) / _GAMMA9
        ok = (par_ok and _mag_ok(vx, lo, hi) and _mag_ok(vy, lo, hi) and _mag_ok(dx, lo, hi) and _mag_ok(dy, lo, hi)
              and (bs >= lo2) and (bs <= hi2))
        if not ok:
            if first_bad < 0:
                first_bad = i
            yes[i] = False
            no[i] = False
            exact[i] = False
            continue
        ax, ay, b = _ecbf(dx, dy, vx, vy, lam, r)
        a2 = ax * ax + ay * ay
        na = math.sqrt(a2)
        g = a2 >= eps
        safe_na = na if g else 1.0
        a1 = abs(ax) + abs(ay)
        t1 = abs(tx) + abs(ty)
        # The projection w (candidate 1) and its radius, as in multi_rows.
        mu = (b - (ax * tx + ay * ty)) / (a2 if g else 1.0)
        wx = tx + mu * ax
        wy = ty + mu * ay
        shift = (gb * bs + 4 * uu * a1 * (abs(wx) + abs(wy))) / safe_na
        rho1 = 8 * uu * ((abs(tx) + abs(ty)) + abs(mu) * a1) + shift
        if g and not (math.isfinite(wx) and math.isfinite(wy) and math.isfinite(rho1)):
            return -2 - i
        # The target's status against the line (no residual where the line is dropped).
        rr = b - (ax * tx + ay * ty)
        e = na * 0.0 + gb * bs + 8 * uu * (abs(ax * tx) + abs(ay * ty))
        sure = (not g) or (rr < -f * (e + na * 0.0))
        viol = g and not (rr <= f * e)
        acc = (not g) or (rr <= 0)
        st0 = -1 if viol else (1 if sure else (2 if acc else 0))
        take_t = st0 == 1 or st0 == 2
        d1 = math.sqrt((wx - tx) ** 2 + (wy - ty) ** 2)
        if take_t:
            # t chosen; w (if valid) a competitor when within reach (q = t for status 1, q = w for 2).
            if st0 == 1:
                reach = 0.0 + 0.0 + 4 * uu * (t1 + abs(tx) + abs(ty))
            else:
                reach = d1 + rho1 + 4 * uu * (t1 + abs(wx) + abs(wy))
            comp = g and not (d1 - rho1 > reach)
            bnd = max(0.0, d1 + rho1) if comp else 0.0
            ux = tx
            uy = ty
            act = g and (abs(rr) <= e)
        else:
            dd = math.sqrt((tx - wx) ** 2 + (ty - wy) ** 2)
            bnd = max(rho1, dd + 0.0) if st0 == 0 else rho1
            ux = wx
            uy = wy
            act = True
        yes[i] = True
        no[i] = False
        exact[i] = False
        bound[i] = bnd
        u_out[i, 0] = ux
        u_out[i, 1] = uy
        active[i, 0] = act
        norm_active[i] = False
    return first_bad


_sat = _jit(formulas.saturate_components)


@numba.njit(cache=True, error_model="numpy")
def single_fast(pf, vf, uf, cx, cy, r, lam, u_max, eps, lo, hi, cert, gamma_b, uu, u_out, bound,
                active, flag):  # type: ignore[no-untyped-def]
    """:func:`single_rows` fused with the saturation (13) and without a branch: the loop vectorises.

    Takes the *unsaturated* ``uf`` and saturates it as :func:`cbfverify.filters.saturate` does
    (the same compiled :func:`cbfverify.formulas.saturate_components` on the same norm), so that
    the per-call cost of a separate saturation pass and its arrays disappears. Every quantity of
    :func:`single_rows` is computed for every row and the outcome chosen by selects (no early
    exit, no data-dependent branch), so that LLVM vectorises the loop (AVX2: four states per
    iteration); the values are those of :func:`single_rows`, operation for operation, except
    three that cannot change a bit: ``+ 0.0`` on a number >= 0, ``max(0, x)`` of an ``x >= 0``,
    and ``|t - w|`` taken as ``|w - t|``. Vectorising changes no bit either: every lane does the
    same IEEE operations (correctly rounded division and square root, no FMA, no reassociation).

    Every array is flat: ``pf``, ``vf``, ``uf`` and ``u_out`` are ``(2n,)`` (state ``i`` at ``2i,
    2i + 1``: the ``(n, 2)`` C-contiguous arrays raveled, a view), ``bound``, ``active`` and ``flag``
    ``(n,)``; the caller guarantees the lengths (no bounds check). Why flat: indexed as ``pf[i, 0]``,
    a 2-D array's row stride is its runtime ``shape[1]``, and LLVM versions the vector loop on
    ``shape[1] == 1`` (its unit-stride case), so for ``(n, 2)`` inputs only the scalar loop with its
    branches ever ran (measured: 35 ns per state, against 12 ns flat, the same bits).

    ``flag[i]`` marks a row this fast path does not settle: outside the domain, a saturation
    that :func:`cbfverify.filters.saturate` would send to its exact fallback (under- or overflow
    of ``||u||^2``, a subnormal scale; every non-finite ``u`` among them), or a non-finite
    projection. Returns the number of flagged rows; with any, the caller discards the outputs
    and takes the general path (which raises the right error or handles the row).
    """
    n = pf.shape[0] // 2
    f = cert
    gb = gamma_b
    lo2 = lo * lo
    hi2 = hi * hi
    par_ok = (lo <= lam <= hi) and (lo <= u_max <= hi) and (lo <= r <= hi)
    count = 0
    for i in range(n):
        px = pf[2 * i]
        py = pf[2 * i + 1]
        vx = vf[2 * i]
        vy = vf[2 * i + 1]
        qx = uf[2 * i]
        qy = uf[2 * i + 1]
        # ---- saturation (13): cbfverify._kernels._saturate_batch_nb, its flag included
        n2 = qx * qx + qy * qy
        norm = math.sqrt(n2)
        tx, ty = _sat(qx, qy, norm, u_max)
        sat_bad = (not (n2 <= _BIG)) | ((n2 < _TINY) & ((qx != 0.0) | (qy != 0.0))) | (
            (norm > u_max) & (u_max / norm < _NORMAL_MIN))
        # ---- single_rows, as selects
        dx = px - cx
        dy = py - cy
        bs = _b_bound(dx, dy, vx, vy, lam, r) / _GAMMA9
        ok = (par_ok & _mag_ok(vx, lo, hi) & _mag_ok(vy, lo, hi) & _mag_ok(dx, lo, hi) & _mag_ok(dy, lo, hi)
              & (bs >= lo2) & (bs <= hi2))
        ax, ay, b = _ecbf(dx, dy, vx, vy, lam, r)
        a2 = ax * ax + ay * ay
        na = math.sqrt(a2)
        g = a2 >= eps
        safe_na = na if g else 1.0
        a1 = abs(ax) + abs(ay)
        t1 = abs(tx) + abs(ty)
        mu = (b - (ax * tx + ay * ty)) / (a2 if g else 1.0)
        wx = tx + mu * ax
        wy = ty + mu * ay
        shift = (gb * bs + 4 * uu * a1 * (abs(wx) + abs(wy))) / safe_na
        rho1 = 8 * uu * ((abs(tx) + abs(ty)) + abs(mu) * a1) + shift
        w_bad = g & ~(math.isfinite(wx) & math.isfinite(wy) & math.isfinite(rho1))
        rr = b - (ax * tx + ay * ty)
        # single_rows' ``na * 0.0 +`` terms dropped: +0.0 added to a number >= 0 returns it (na
        # is finite on the domain; a row off the domain is flagged and its outputs discarded).
        e = gb * bs + 8 * uu * (abs(ax * tx) + abs(ay * ty))
        sure = (not g) | (rr < -f * e)
        viol = g & (not (rr <= f * e))
        acc = (not g) | (rr <= 0)
        st1 = (not viol) & sure
        take_t = (not viol) & (sure | acc)
        d1 = math.sqrt((wx - tx) ** 2 + (wy - ty) ** 2)
        # t chosen: w a competitor when within reach (q = t for status 1, q = w for status 2).
        reach = (4 * uu * (t1 + abs(tx) + abs(ty))) if st1 else (
            d1 + rho1 + 4 * uu * (t1 + abs(wx) + abs(wy)))
        comp = g & (not (d1 - rho1 > reach))
        # max(0, d1 + rho1) of single_rows is d1 + rho1: both are >= 0 and finite where comp.
        bnd_t = (d1 + rho1) if comp else 0.0
        # w chosen: t of status 0 (neither accepted nor surely infeasible) or -1. single_rows'
        # |t - w| is d1 bit for bit: (a - b)**2 == (b - a)**2 exactly (negation is exact).
        bnd_w = rho1 if viol else max(rho1, d1)
        bad = sat_bad | (not ok) | w_bad
        flag[i] = bad
        count += bad
        bound[i] = bnd_t if take_t else bnd_w
        # Flat outputs like the flat inputs: a 2-D array's row stride is its runtime shape[1] (docstring).
        u_out[2 * i] = tx if take_t else wx
        u_out[2 * i + 1] = ty if take_t else wy
        active[i] = (g & (abs(rr) <= e)) if take_t else True
    return count



@numba.njit(cache=True, error_model="numpy")
def saturate_flat(uf, u_max, out, flag):  # type: ignore[no-untyped-def]
    """Saturation (13) on flat ``(2n,)`` arrays, as :func:`cbfverify.filters.saturate`'s kernel; returns the flag count.

    ``cbfverify._kernels._saturate_batch_nb`` operation for operation (the same compiled
    :func:`cbfverify.formulas.saturate_components` on the same norm, the same flag: the
    expression of :func:`single_fast`), on the raveled ``(n, 2)`` arrays: indexed ``u[i, 0]`` the
    loop never vectorises (LLVM versions it on ``shape[1] == 1``, :func:`single_fast`'s
    docstring), flat it does. ``flag[i]`` (``(n,)``) marks a row whose saturation
    :func:`cbfverify.filters.saturate` sends to its exact fallback (every non-finite ``u`` among
    them); with any, the caller calls ``saturate`` itself. ``out`` (``(2n,)``) holds the saturated
    vectors of the unflagged rows, bit for bit those of ``saturate``.
    """
    n = uf.shape[0] // 2
    count = 0
    for i in range(n):
        qx = uf[2 * i]
        qy = uf[2 * i + 1]
        n2 = qx * qx + qy * qy
        norm = math.sqrt(n2)
        tx, ty = _sat(qx, qy, norm, u_max)
        bad = (not (n2 <= _BIG)) | ((n2 < _TINY) & ((qx != 0.0) | (qy != 0.0))) | (
            (norm > u_max) & (u_max / norm < _NORMAL_MIN))
        out[2 * i] = tx
        out[2 * i + 1] = ty
        flag[i] = bad
        count += bad
    return count
