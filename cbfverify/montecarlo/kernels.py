"""The numba kernel of the paper's two built-in rows: every trial, every step, in one compiled loop.

Built from the compiled formulas of :mod:`cbfverify._kernels`; the generic path
(:func:`cbfverify.montecarlo.simulate._generic_step`) evaluates the same floating-point
operations in the same order, so the two agree bit for bit. Both kernels are checked
against their own Python source at their first use in a process (the ``montecarlo``
family of :mod:`cbfverify._canary`, called by :mod:`cbfverify.montecarlo.simulate`).
"""

from __future__ import annotations

import math

import numba

from cbfverify import _kernels

__all__: list[str] = []


# Columns of the per-trial accumulator array.
_A_MINH, _A_FIRST, _A_NOM, _A_SAT, _A_NACT, _A_ACTNOM, _A_ACTSAT, _A_MAXU = range(8)
_NACC = 8
_INTEG = {"euler": 0, "semi-implicit": 1, "zoh": 2}

_filter_one = _kernels.filter_one
_pd = _kernels._pd
_sat = _kernels._sat


@numba.njit(cache=True, error_model="numpy")
def _advance(st, goal, k0, k1, mode, integ, clip, dt, kp, kd, lam, umax, ox, oy, r, eps, acc, rec, record,  # type: ignore[no-untyped-def]  # noqa: E501
             cand, between):
    """Advance every trial from step ``k0`` to ``k1``; ``st`` = (px, py, vx, vy) per trial, updated in place.

    The command of step k is computed from the sample x(t_k) and held for one step. The
    operations and their order are those of the generic path (:func:`_generic_step`),
    so the two agree bit for bit. ``rec[i, k - k0]`` = (px, py, vx, vy, ux, uy, unx, uny)
    when ``record``.

    When ``between``, the arcs that may matter for the exact between-sample minimum are
    written to ``cand`` as (trial, step, px, py, vx, vy, ux, uy) and their number returned.
    An arc is left out only when a rigorous lower bound of h on it exceeds the trial's running
    minimum of h: by the triangle inequality ``|p(tau) - p_o| >= |d| - |v| dt - |u| dt^2/2``,
    so h >= q^2 - r^2 on the arc where q = that bound is >= 0. A skipped arc cannot hold the
    trial's minimum (its minimum is >= the bound > the running minimum), nor be its first
    collision (before that, every sample has h >= 0, so the bound is > 0). The margin 1e-12
    (relative to |d|^2 + r^2 + 1) is a thousand times the rounding error of q^2 - r^2 in
    float64 (a few ulps of |d|^2 + r^2).
    """
    n = st.shape[0]
    nc = 0
    for i in range(n):
        px = st[i, 0]
        py = st[i, 1]
        vx = st[i, 2]
        vy = st[i, 3]
        gx = goal[i, 0]
        gy = goal[i, 1]
        # Accumulators in locals (registers) for the inner loop; written back once per trial.
        minh = acc[i, 0]
        first = acc[i, 1]
        snom = acc[i, 2]
        ssat = acc[i, 3]
        nact = acc[i, 4]
        anom = acc[i, 5]
        asat = acc[i, 6]
        maxu = acc[i, 7]
        for k in range(k0, k1):
            dx = px - ox
            dy = py - oy
            h = dx * dx + dy * dy - r * r
            minh = min(minh, h)
            if h < 0.0 and first < 0.0:
                first = k
            unx, uny = _pd(px, py, vx, vy, gx, gy, kp, kd)
            nn = math.sqrt(unx * unx + uny * uny)
            sx, sy = _sat(unx, uny, nn, umax)
            if mode == 0:
                ux = sx
                uy = sy
            else:
                ux, uy, _bad = _filter_one(px, py, vx, vy, unx, uny, lam, umax, ox, oy, r, eps)
            if clip:
                nu = math.sqrt(ux * ux + uy * uy)
                ux, uy = _sat(ux, uy, nu, umax)
            if record:
                j = k - k0
                rec[i, j, 0] = px
                rec[i, j, 1] = py
                rec[i, j, 2] = vx
                rec[i, j, 3] = vy
                rec[i, j, 4] = ux
                rec[i, j, 5] = uy
                rec[i, j, 6] = unx
                rec[i, j, 7] = uny
            enx = ux - unx
            eny = uy - uny
            esx = ux - sx
            esy = uy - sy
            dn = math.sqrt(enx * enx + eny * eny)
            ds = math.sqrt(esx * esx + esy * esy)
            snom += dn
            ssat += ds
            if ds > 0.0:
                nact += 1.0
                anom += dn
                asat += ds
            nu3 = math.sqrt(ux * ux + uy * uy)
            maxu = max(maxu, nu3)
            if between:
                q = math.sqrt(dx * dx + dy * dy) - math.sqrt(vx * vx + vy * vy) * dt - 0.5 * nu3 * dt * dt
                lb = q * q - r * r if q > 0.0 else -r * r
                if lb - 1e-12 * (dx * dx + dy * dy + r * r + 1.0) <= minh:
                    cand[nc, 0] = i
                    cand[nc, 1] = k
                    cand[nc, 2] = px
                    cand[nc, 3] = py
                    cand[nc, 4] = vx
                    cand[nc, 5] = vy
                    cand[nc, 6] = ux
                    cand[nc, 7] = uy
                    nc += 1
            if integ == 0:
                px, py, vx, vy = px + vx * dt, py + vy * dt, vx + ux * dt, vy + uy * dt
            elif integ == 1:
                vx = vx + ux * dt
                vy = vy + uy * dt
                px = px + vx * dt
                py = py + vy * dt
            else:
                px, py = px + vx * dt + 0.5 * ux * dt * dt, py + vy * dt + 0.5 * uy * dt * dt
                vx, vy = vx + ux * dt, vy + uy * dt
        acc[i, 0] = minh
        acc[i, 1] = first
        acc[i, 2] = snom
        acc[i, 3] = ssat
        acc[i, 4] = nact
        acc[i, 5] = anom
        acc[i, 6] = asat
        acc[i, 7] = maxu
        st[i, 0] = px
        st[i, 1] = py
        st[i, 2] = vx
        st[i, 3] = vy
    return nc


@numba.njit(cache=True, error_model="numpy")
def _final_sample(st, acc, k, ox, oy, r):  # type: ignore[no-untyped-def]
    """Account the last sample x(T) (no command is computed there)."""
    for i in range(st.shape[0]):
        dx = st[i, 0] - ox
        dy = st[i, 1] - oy
        h = dx * dx + dy * dy - r * r
        if h < acc[i, 0]:
            acc[i, 0] = h
        if h < 0.0 and acc[i, 1] < 0.0:
            acc[i, 1] = k
