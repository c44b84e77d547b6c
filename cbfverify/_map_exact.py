r"""The exact evaluation of a feasibility-map node, for the nodes float64 cannot certify.

:func:`cbfverify.maps.compute_map` evaluates every layer in float64. A float64 value decides a
predicate (a sign, or a comparison with a threshold) only where it is farther from the
threshold than its rounding error can reach, and gives a field's value only where no
intermediate left the float64 range. :func:`uncertified` marks the nodes where either fails
(a sum that is not surely of the sign computed; an intermediate that overflowed, underflowed,
or a library value that was clamped to the largest float); :func:`exact_node` recomputes every
layer and field of such a node in rational arithmetic (python-flint's ``fmpq``, as
:mod:`cbfverify._fallback`), from the float inputs and the library's float outputs
(``u*``, ``sat(u_nom)``, ``h_min``) taken as exact rationals:

* every predicate by the exact sign it states;
* every continuous field as the correctly rounded (nearest, ties to even) float64 of its exact
  value (square roots by :func:`cbfverify._fallback.round_sum_rsqrt`); a value beyond the
  float64 range is stored as the largest finite float of its sign, a nonzero value below the
  smallest subnormal as 0, and the node is marked in the field ``beyond_range`` (so is a node
  whose stored value is the largest float, or whose ``u*`` or ``h_min`` the library clamped).

One layer is not among the predicates certified: ``ecbf_violated``, :math:`A u^* - b < -\gamma_{16} S`
(:data:`cbfverify.maps.ECBF_RTOL`, ``S`` the residual's scale). Its threshold is by design the
rounding bound of the residual, and that bound covers the filter's own rounding of ``u*`` (4 of
its 16 roundings), which no recomputation from the float ``u*`` removes: the exact residual of
the float ``u*`` is no closer to the filter's exact residual than the float64 one is. An in-range
node therefore keeps the float64 comparison in the written order (:func:`cbfverify.maps.point_layers`),
even where the residual is within its rounding of the threshold (every node where the projection is
active has a residual of that size); a node out of range, where the float64 values mean nothing, takes
the exact comparison of the exact residual of the float ``u*`` with the threshold on the exact scale.

The tolerance of :func:`uncertified` (:data:`CERTIFY_ULPS`) only chooses which nodes are
recomputed: a loose one costs time, never correctness, since no node is called verified by it.
"""

from __future__ import annotations

from typing import Any

import numpy as np
from numpy.typing import NDArray

from cbfverify import _fallback
from cbfverify.errors import InvalidArgument
from cbfverify.params import FilterParams
from cbfverify.rounding import UNIT_ROUNDOFF

__all__ = ["CERTIFY_ULPS", "SCALE_RANGE", "exact_node", "uncertified"]

_BIG = float(np.finfo(np.float64).max)
#: A float64 value certifies a predicate only where it is farther than ``CERTIFY_ULPS[name]``
#: unit roundoffs of its scale (the sum of the magnitudes of its terms, :func:`uncertified`)
#: from the threshold. Each entry is at least 2k for the value's rounding error gamma_k times
#: its scale (Higham's gamma_k = k u / (1 - k u), k counted on the written order of formulas.py
#: and model.py below): twice the error up to the factor 1/(1 - k u) < 1 + 2**-47. A node within
#: it is recomputed exactly, so a larger entry costs time, never correctness: no node is called
#: verified by it. (u_norm stays at 2k = 4: every saturated unprojected command has a norm within
#: 16 u of its threshold U (1 + gamma_8), and a larger entry would recompute many of them.)
CERTIFY_ULPS: dict[str, float] = {
    # d = p - p_o (1 rounding, entering the square twice), two squares, a sum, - r^2: gamma_5.
    "h": 16.0,
    # 2 d.v (gamma_3 of 2|d.v|) + lam h (gamma_6 of lam (d^2 + r^2)), one more sum: gamma_7.
    "z": 16.0,
    # eq. (12) in its written order: 9 roundings (rounding.b_error_bound).
    "b": 32.0,
    # A = 2 d (d rounded once, entering squared), two squares, a sum: gamma_4; plus half a
    # spacing at eps (u eps), since the safeguard compares RN(exact ||A||^2) with eps: 5.
    # Gradual underflow adds absolute errors, counted apart (_A2_ETAS).
    "a2": 16.0,
    # sqrt(ux^2 + uy^2): gamma_2 under the root, halved by it, plus the root's own rounding: 2 u.
    "u_norm": 4.0,
    # h at the next sample: the position p + v dt + u dt^2/2 - p_o takes 5 roundings per
    # component (gamma_5 of the terms of h_scale), entering the square twice, then h's own gamma_5:
    # gamma_15 of h_scale at dt.
    "h_next": 32.0,
}
#: Smallest positive subnormal: the absolute error of one rounding under gradual underflow is
#: at most half of it (rounding.py's eta).
_ETA = 2.0**-1074
#: The absolute part of the a2 margin, in subnormal spacings: the two squares of ||A||^2 lose at
#: most eta/2 each to gradual underflow (the sum and 2 d are exact there), and RN(||A||^2) >= eps
#: moves the threshold by up to half a spacing at eps (eta/2 where eps is subnormal): 1.5 eta,
#: doubled as every entry of CERTIFY_ULPS. (Nodes with a subnormal ||A||^2 are recomputed anyway,
#: :func:`uncertified`; this covers a normal ||A||^2 next to a subnormal eps.)
_A2_ETAS: float = 4.0
#: Scales (sums of squares and products) outside ``[2**-900, 2**1000]`` are not certified by
#: float64. Above 2**1000 an intermediate may have overflowed (the scales carry constant factors
#: up to 8). Below 2**-900 a product may have lost bits to gradual underflow: that absolute
#: error (at most 2**-1074 per operation, rounding.py's eta) is within 2**-170 of a scale of
#: 2**-900, negligible against CERTIFY_ULPS u, but is not below it for smaller scales.
SCALE_RANGE: tuple[float, float] = (2.0**-900, 2.0**1000)

Fq = Any  # flint.fmpq

#: The keys of ``values`` that :func:`uncertified` reads.
_VALUE_KEYS: tuple[str, ...] = ("a2", "h", "z", "b", "u_norm", "h_next", "em_scale", "next_scale")


def _bad_scale(scale: NDArray[np.float64], *, zero_ok: bool = False) -> NDArray[np.bool_]:
    lo, hi = SCALE_RANGE
    ok = (scale >= lo) & (scale <= hi)  # False for inf and NaN as well
    if zero_ok:
        ok |= scale == 0.0
    return ~ok


def _near(value: NDArray[np.float64], threshold: Any, scale: NDArray[np.float64], name: str,
          absolute: float = 0.0) -> NDArray[np.bool_]:
    """``value`` within ``CERTIFY_ULPS[name]`` u * scale + ``absolute`` of ``threshold`` (or NaN): not certified."""
    return ~(np.abs(value - threshold) > CERTIFY_ULPS[name] * UNIT_ROUNDOFF * scale + absolute)


def uncertified(p: NDArray[np.float64], v: NDArray[np.float64], u: NDArray[np.float64],
                u_sat: NDArray[np.float64], h_min: NDArray[np.float64], thresholds: dict[str, float],
                values: dict[str, NDArray[np.float64]], params: FilterParams
                ) -> tuple[NDArray[np.bool_], NDArray[np.bool_]]:
    r"""The nodes (flat ``(n,)``) whose float64 values are not certified, for :func:`exact_node`.

    Returns two masks. ``out_of_range``: some scale below lies outside :data:`SCALE_RANGE` (an
    intermediate may have overflowed, underflowed or been clamped), or ``u*``, ``u* - u~`` or
    ``h_min`` is outside it (zero allowed), or ``u*`` or ``h_min`` is the clamped largest float;
    every value of such a node is recomputed. ``undecided``: in range, but some predicate's float
    value is within ``CERTIFY_ULPS[name]`` u times its scale of its threshold; its predicates and
    the fields whose sign they state are recomputed:

    ==========  =====================  =====================================================
    name        threshold              scale
    ==========  =====================  =====================================================
    h           0                      d^2 + r^2
    z           0                      2 |d.v| + lam (d^2 + r^2)
    b           0                      2 v^2 + 4 lam |d.v| + lam^2 (d^2 + r^2)
    a2          eps                    max(||A||^2, eps), plus 4 subnormal spacings
    u_norm      U (1 + NORM_RTOL)      the threshold
    h_next      0                      h_scale at dt
    ==========  =====================  =====================================================

    (``|d.v|`` component-wise.) ``||A||^2`` itself is a scale too: a node where it is outside
    :data:`SCALE_RANGE` is out of range, unless it is 0 with ``p = p_o`` (then exactly 0). The
    scale ``d^2 + r^2`` does not see it (r^2 keeps that sum in range), and below 2**-900 the
    float ``||A||^2`` may have lost bits to gradual underflow, more than any relative margin at a
    subnormal ``eps`` allows; the safeguard (RN of the exact ``||A||^2`` against ``eps``) is then
    decided exactly. ``ecbf_violated`` is not a predicate certified here (module docstring).

    ``values`` holds exactly the float values read (``a2``, ``h``, ``z``, ``b``, ``u_norm``,
    ``h_next``) and the scales ``em_scale`` (of the ECBF residual) and ``next_scale``.

    Raises
    ------
    InvalidArgument
        ``values`` has other keys than these: a value passed in the belief that it is checked.
    """
    if set(values) != set(_VALUE_KEYS):
        raise InvalidArgument(f"uncertified reads exactly the values {sorted(_VALUE_KEYS)}, "
                              f"got {sorted(values)}")
    d = p - np.asarray(params.obstacle_center)
    lam, r = params.lam, params.obstacle_radius
    with np.errstate(over="ignore", invalid="ignore", under="ignore"):
        dd = d[:, 0] * d[:, 0] + d[:, 1] * d[:, 1] + r * r
        dv = np.abs(d[:, 0] * v[:, 0]) + np.abs(d[:, 1] * v[:, 1])
        vv = v[:, 0] * v[:, 0] + v[:, 1] * v[:, 1]
        s_z = 2.0 * dv + lam * dd
        s_b = 2.0 * vv + 4.0 * lam * dv + lam * lam * dd
        a2 = values["a2"]
        # 0 is in range only where it is exact (p = p_o, so A = 0): squares of a nonzero A can
        # underflow to 0 as well.
        a2_exact_zero = (a2 == 0.0) & (d[:, 0] == 0.0) & (d[:, 1] == 0.0)
        uu = np.maximum(np.abs(u[:, 0]), np.abs(u[:, 1]))
        du = np.maximum(np.abs(u[:, 0] - u_sat[:, 0]), np.abs(u[:, 1] - u_sat[:, 1]))
        s_next = values["next_scale"]
        out = (_bad_scale(dd) | _bad_scale(s_z) | _bad_scale(s_b) | _bad_scale(values["em_scale"])
               | _bad_scale(s_next) | _bad_scale(uu * uu, zero_ok=True) | _bad_scale(du * du, zero_ok=True)
               | _bad_scale(np.abs(h_min), zero_ok=True) | (uu >= _BIG) | (np.abs(h_min) >= _BIG)
               | (_bad_scale(a2) & ~a2_exact_zero))
        thr = thresholds["norm"]
        near = (_near(values["h"], 0.0, dd, "h") | _near(values["z"], 0.0, s_z, "z")
                | _near(values["b"], 0.0, s_b, "b")
                | _near(a2, params.eps, np.maximum(a2, params.eps), "a2", _A2_ETAS * _ETA)
                | _near(values["u_norm"], thr, np.full_like(a2, thr), "u_norm")
                | _near(values["h_next"], 0.0, s_next, "h_next"))
    return np.asarray(out), np.asarray(near & ~out)


def _rn(q: Fq) -> tuple[float, bool]:
    """``q`` correctly rounded; and whether it is saturated (the largest float) or a nonzero rounded to 0."""
    x = _fallback.round_nearest(q)
    return x, abs(x) >= _BIG or (x == 0.0 and q != 0)


def _rn_sqrt(q: Fq) -> tuple[float, bool]:
    r""":math:`\sqrt{q}` (``q >= 0``) correctly rounded, with the flag of :func:`_rn`."""
    if q == 0:
        return 0.0, False
    x = _fallback.round_sum_rsqrt(0, q, q)  # q / sqrt(q)
    return x, abs(x) >= _BIG or x == 0.0


def _rn_margin(u_max: Fq, a2: Fq, b: Fq) -> tuple[float, bool]:
    r""":math:`U\sqrt{\|A\|^2} - b` correctly rounded, with the flag of :func:`_rn`."""
    if a2 == 0:
        return _rn(-b)
    x = _fallback.round_sum_rsqrt(-b, u_max * a2, a2)  # -b + U a2 / sqrt(a2)
    # The exact margin is 0 iff U ||A|| = b, i.e. b >= 0 and U^2 ||A||^2 = b^2.
    exact_zero = b >= 0 and u_max * u_max * a2 == b * b
    return x, abs(x) >= _BIG or (x == 0.0 and not exact_zero)


def exact_node(p: tuple[float, float], v: tuple[float, float], u: tuple[float, float],
               u_sat: tuple[float, float], h_min: float, *, params: FilterParams, dt: float,
               norm_threshold: float, ecbf_rtol: float, dip_ulps: float) -> dict[str, Any]:
    r"""Every layer and field of one node but ``feasible``, exactly (see the module docstring).

    Parameters
    ----------
    p, v
        The node's state.
    u, u_sat
        The filter's output :math:`u^*` and the saturated nominal :math:`\tilde u` (floats).
    h_min
        :func:`cbfverify.intersample.min_h` at the node (its sign is certified).
    params, dt
        Filter parameters and the sample period.
    norm_threshold, ecbf_rtol, dip_ulps
        The float thresholds of ``norm_violation_pd`` and ``ecbf_violated``, and the dip's
        rounding floor in u times the scale of h over the period (:data:`cbfverify.maps.DIP_ULPS`).

    Returns
    -------
    dict
        The layers and fields of :func:`cbfverify.maps.point_layers` except ``feasible``
        (already exact), plus ``beyond_range``.
    """
    q = _fallback._q
    px, py, vx, vy, ux, uy, sx, sy = (q(c) for c in (*p, *v, *u, *u_sat))
    ox, oy = params.obstacle_center
    lam, r, u_max, t = q(params.lam), q(params.obstacle_radius), q(params.u_max), q(dt)
    dx, dy = px - q(ox), py - q(oy)
    ax, ay = 2 * dx, 2 * dy
    a2 = ax * ax + ay * ay
    h = dx * dx + dy * dy - r * r
    z = 2 * (dx * vx + dy * vy) + lam * h
    b = -(2 * (vx * vx + vy * vy) + 4 * lam * (dx * vx + dy * vy) + lam * lam * (dx * dx + dy * dy - r * r))
    # The safeguard (16) as the fallback decides it: project iff RN(||A||^2) >= eps (overflow: +inf).
    # (round_nearest clamps an overflow to the largest float, which is >= every finite eps, as inf is.)
    active = _fallback.round_nearest(a2) >= params.eps
    un2 = ux * ux + uy * uy
    thr = q(norm_threshold)
    iv2 = (ux - sx) ** 2 + (uy - sy) ** 2
    em = ax * ux + ay * uy - b
    em_scale = (abs(ax * ux) + abs(ay * uy) + 2 * (vx * vx + vy * vy) + 4 * lam * (abs(dx * vx) + abs(dy * vy))
                + lam * lam * (dx * dx + dy * dy + r * r))
    half = t * t / 2
    nx, ny = dx + vx * t + ux * half, dy + vy * t + uy * half
    h_next = nx * nx + ny * ny - r * r
    hm = q(h_min)
    hidden = h_min < 0.0 and h >= 0 and h_next >= 0
    dip = min(h, h_next) - hm
    # The rounding floor, exactly: DIP_ULPS u times h_scale at dt (intersample.h_scale's formula on
    # the exact offset), plus one subnormal spacing for min_h's own rounding to float. In float64
    # (maps.py) the floor underflows to 0 where the scale is below ~2**-1020 and is computed from a
    # scale clamped to the largest float above it: rounding-level dips then passed it (a map scaled
    # by 2**-515 showed a dip of 5e-324 where the unscaled map has none). Both terms are needed:
    # below the normal range min_h's value is a multiple of 2**-1074, an error that no relative
    # floor covers.
    absx, absy = abs(dx) + abs(vx) * t + abs(ux) * half, abs(dy) + abs(vy) * t + abs(uy) * half
    floor = q(dip_ulps) * q(UNIT_ROUNDOFF) * (absx * absx + absy * absy + r * r) + q(_ETA)
    worst2 = u_max * u_max + (b * b / a2 if active and b > 0 else 0)
    out: dict[str, Any] = {}
    flags: list[bool] = []

    def put(name: str, value: tuple[float, bool]) -> None:
        out[name] = value[0]
        flags.append(value[1])

    put("intervention", _rn_sqrt(iv2))
    put("ecbf_margin", _rn(em))
    put("feasibility_margin", _rn_margin(u_max, a2, b))
    put("u_norm_pd", _rn_sqrt(un2))
    put("u_norm_worst", _rn_sqrt(worst2))
    put("h", _rn(h))
    put("z", _rn(z))
    put("b", _rn(b))
    put("intersample_min_h", (h_min, False))
    dip_value, dip_beyond = _rn(dip)
    # A dip is reported where it is certainly positive: above the rounding floor, or below it but
    # certified by signs (a hidden collision: h_min < 0 <= h_k, h_{k+1}; min_h's sign is exact).
    # A clamped h_min (the largest float standing for a larger value) gives no dip but by signs:
    # the exact minimum may be anywhere beyond it.
    h_min_clamped = abs(h_min) >= _BIG
    above = dip > floor and not h_min_clamped
    shown = dip > 0 and (above or hidden)
    put("intersample_dip", (dip_value if shown else 0.0, dip_beyond and shown))
    out["dip_below_floor"] = bool(shown and not above)
    out["norm_violation_pd"] = bool(un2 > thr * thr)
    out["norm_violation_worst"] = bool(b > 0 and active)
    out["second_order_set"] = bool(h >= 0 and z >= 0 and active)
    out["hidden_collision"] = bool(hidden)
    out["ecbf_violated"] = bool(em < -q(ecbf_rtol) * em_scale)
    # The library's own clamped outputs: u* or h_min at the largest float stand for larger values.
    clamped = max(abs(u[0]), abs(u[1])) >= _BIG or abs(h_min) >= _BIG
    out["beyond_range"] = bool(any(flags) or clamped)
    return out
