"""The reference implementation against an independent high-precision oracle.

The oracle below is written from the paper's equations (6), (11)-(13), (16), (18)
directly, in exact rational arithmetic where the quantity is rational and at 200
bits where a square root enters (saturation). It shares no code with
:mod:`cbfverify.formulas`. Every float result of the reference must lie within the
derived rounding bound of :mod:`cbfverify.rounding` of the oracle's value; the
feasibility test must agree exactly; the scalar fast path must equal the batch
path bit for bit.

A second, exact oracle (:func:`oracle_filter`, :func:`oracle_ecbf`,
:func:`oracle_saturate`: integer rounding and isqrt brackets, no python-flint) decides
the ``ref-fallback-correct-rounding`` row: on states whose float64 intermediates leave
the range, the reference must return the correctly rounded exact value, bit for bit.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass
from fractions import Fraction
from typing import Any

import mpmath
import numpy as np
from numpy.typing import NDArray

from cbfverify import rounding
from cbfverify.claims import Claim
from cbfverify.feasibility import is_feasible
from cbfverify.filters import safety_filter, saturate, scalar_filter
from cbfverify.model import ecbf_constraint
from cbfverify.nominal import nominal_pd
from cbfverify.params import FilterParams
from cbfverify.sampling import sample_all
from cbfverify.verify import CheckContext, register_check

__all__ = [
    "FALLBACK_PARAMS",
    "Implementation",
    "cancellation_states",
    "fallback_claims",
    "oracle_ecbf",
    "oracle_filter",
    "oracle_round",
    "oracle_saturate",
    "reference_claims",
]

_BIG = float(np.finfo(np.float64).max)
_PREC = 200  # bits; the oracle's only rounding (in the saturation's sqrt) is then ~2^-200 relative.


@dataclass(frozen=True)
class Implementation:
    """The functions under test (the reference by default; tests substitute broken ones)."""

    ecbf: Callable[..., Any] = ecbf_constraint
    saturate: Callable[..., Any] = saturate
    filter: Callable[..., Any] = safety_filter
    feasible: Callable[..., Any] = is_feasible
    nominal: Callable[..., Any] = nominal_pd
    scalar: Callable[[FilterParams], Callable[..., tuple[float, float]]] = scalar_filter


# ---- the independent oracle --------------------------------------------------------------

_KP, _KD = 1.0, 0.5  # the nominal gains checked (Table I)


def _mp(q: Fraction) -> Any:
    return mpmath.mpf(q.numerator) / q.denominator


def _oracle_state(s: np.ndarray, prm: FilterParams) -> dict[str, Any]:
    """Exact (rational) or 200-bit values of every reference output for one state."""
    F = Fraction
    px, py, vx, vy, ux, uy, gx, gy = (F(float(x)) for x in s)
    ox, oy = F(prm.obstacle_center[0]), F(prm.obstacle_center[1])
    lam, umax, r, eps = F(prm.lam), F(prm.u_max), F(prm.obstacle_radius), F(prm.eps)
    kp, kd = F(_KP), F(_KD)
    dx, dy = px - ox, py - oy
    ax, ay = 2 * dx, 2 * dy                                                   # (11)
    h = dx**2 + dy**2 - r**2                                                  # (5)
    b = -(2 * (vx**2 + vy**2) + 4 * lam * (dx * vx + dy * vy) + lam**2 * h)    # (12)
    a2 = ax**2 + ay**2
    feasible = b <= 0 or b * b <= umax**2 * a2                                # (18); squared where b > 0
    n2 = ux**2 + uy**2
    m = _mp
    with mpmath.workprec(_PREC):
        norm_u = mpmath.sqrt(m(n2))
        if n2 > umax**2:                                                      # (13), decided exactly
            k = m(umax) / norm_u
            sat = (m(ux) * k, m(uy) * k)
        else:
            sat = (m(ux), m(uy))
        am, bm, a2m = (m(ax), m(ay)), m(b), m(a2)
        branches: list[tuple[Any, Any, Any]] = []  # (ux, uy, mu or None for the safeguard)
        # Within gamma_5 of the threshold the float64 value of ||A||^2 (relative
        # error <= gamma_4) may fall on either side of eps: accept either branch.
        near = abs(a2 - eps) <= F(rounding.gamma(5)) * eps
        if a2 >= eps or near:                                                 # (14)
            mu = max(mpmath.mpf(0), (bm - (am[0] * sat[0] + am[1] * sat[1])) / a2m)
            branches.append((sat[0] + mu * am[0], sat[1] + mu * am[1], mu))
        if a2 < eps or near:                                                  # safeguard (16)
            branches.append((sat[0], sat[1], None))
    return {
        "A": (ax, ay), "b": b, "feasible": feasible, "sat": sat, "branches": branches,
        "d": (m(dx), m(dy)), "v": (m(vx), m(vy)), "norm_u": norm_u,
        "nominal": (-kp * (px - gx) - kd * vx, -kp * (py - gy) - kd * vy),                     # (6)
        "nominal_scale": (kp * abs(px - gx) + kd * abs(vx), kp * abs(py - gy) + kd * abs(vy)),
    }


def _clamp(x: Any) -> Any:
    """The exact value as the reference promises to return it: clamped to the float range."""
    return max(min(x, mpmath.mpf(_BIG)), -mpmath.mpf(_BIG))


def _ulp(x: Any) -> float:
    return math.ulp(float(_clamp(x)))


def _ratio(got: float, exact: Any, bound: Any) -> float:
    """``|got - clamp(exact)| / (bound + ulp)``: <= 1 inside the bound."""
    with mpmath.workprec(_PREC):
        e = _clamp(exact)
        err = abs(mpmath.mpf(got) - e)
        # The bound is widened by one ulp of the result: the fallback path rounds its
        # 256-bit value once to float64, and a clamped value is compared with the clamp.
        tol = mpmath.mpf(bound) + _ulp(exact)
        return float(err / tol) if tol > 0 else (0.0 if err == 0 else float("inf"))


def _state_ratios(i: int, ex: dict[str, Any], got: dict[str, np.ndarray], prm: FilterParams) -> dict[str, Any]:
    """For state ``i``: each output's error as a fraction of its bound, with the values compared."""
    lam, umax, r = mpmath.mpf(prm.lam), mpmath.mpf(prm.u_max), mpmath.mpf(prm.obstacle_radius)
    a_f, b_f, sat_f, out_f, nom_f = got["A"], got["b"], got["sat"], got["filter"], got["nominal"]
    out: dict[str, Any] = {}
    with mpmath.workprec(_PREC):
        d, vv = ex["d"], ex["v"]
        exact_a = [_mp(ex["A"][0]), _mp(ex["A"][1])]
        # A: one rounding of p - p_o, then an exact doubling.
        ra = max(_ratio(a_f[i, k], exact_a[k], rounding.UNIT_ROUNDOFF * abs(exact_a[k])) for k in range(2))
        rb = _ratio(b_f[i], _mp(ex["b"]), rounding.b_error_bound(d[0], d[1], vv[0], vv[1], lam, r))
        out["ref-ecbf"] = (max(ra, rb), [*exact_a, _mp(ex["b"])], [a_f[i, 0], a_f[i, 1], b_f[i]])
        e_sat = rounding.saturation_error_bound(ex["norm_u"], umax)
        out["ref-saturate"] = (max(_ratio(sat_f[i, k], ex["sat"][k], e_sat) for k in range(2)), ex["sat"], sat_f[i])
        best: tuple[float, Any] | None = None
        for br in ex["branches"]:
            if br[2] is None:  # safeguard branch: the output is the saturated command
                bound = e_sat
            else:
                bound = rounding.filter_error_bound(d[0], d[1], vv[0], vv[1], ex["sat"][0], ex["sat"][1], br[2],
                                                    ex["norm_u"], lam, umax, r, mpmath.sqrt)
            ratio = max(_ratio(out_f[i, k], br[k], bound) for k in range(2))
            if best is None or ratio < best[0]:
                best = (ratio, br)
        assert best is not None
        out["ref-filter"] = (best[0], best[1][:2], out_f[i])
        exact_nom = [_mp(x) for x in ex["nominal"]]
        rn = max(_ratio(nom_f[i, k], exact_nom[k], rounding.gamma(3) * _mp(ex["nominal_scale"][k])) for k in range(2))
        out["ref-nominal"] = (rn, exact_nom, nom_f[i])
    return out


def reference_claims(
    ctx: CheckContext, impl: Implementation | None = None, *, per_stratum: int | None = None
) -> list[Claim]:
    """Claim rows comparing ``impl`` (the reference by default) with the oracle."""
    impl = impl or Implementation()
    prm = ctx.params
    n = per_stratum or (150 if ctx.quick else 1500)
    strata = {k: b.stacked() for k, b in sample_all(n, ctx.rng("reference"), prm).items()}
    worst: dict[str, tuple[float, dict[str, Any] | None]] = {
        k: (0.0, None) for k in ("ref-ecbf", "ref-saturate", "ref-filter", "ref-nominal")
    }
    feas_bad: list[dict[str, Any]] = []
    scalar_bad: list[dict[str, Any]] = []
    scalar = impl.scalar(prm)
    total = 0
    with ctx.progress.stage("reference vs oracle", total=n * len(strata), unit="state") as bar:
        for name, s in strata.items():
            p, v, u, g = s[:, 0:2], s[:, 2:4], s[:, 4:6], s[:, 6:8]
            a_f, b_f = impl.ecbf(p, v, prm)
            got = {"A": a_f, "b": b_f, "sat": impl.saturate(u, prm.u_max), "filter": impl.filter(p, v, u, prm),
                   "nominal": impl.nominal(p, v, g, _KP, _KD)}
            feas_f = impl.feasible(p, v, prm)
            for i in range(len(s)):
                ex = _oracle_state(s[i], prm)
                state = {"stratum": name, "p": p[i].tolist(), "v": v[i].tolist(), "u_nom": u[i].tolist()}
                for cid, (ratio, expected, value) in _state_ratios(i, ex, got, prm).items():
                    if ratio > worst[cid][0]:
                        worst[cid] = (ratio, {**state, "expected": [float(_clamp(x)) for x in expected],
                                              "got": [float(x) for x in value], "error_over_bound": ratio})
                if bool(feas_f[i]) != ex["feasible"] and len(feas_bad) < 5:
                    feas_bad.append({**state, "expected": ex["feasible"], "got": bool(feas_f[i])})
                sx, sy = scalar(*(float(x) for x in s[i, :6]))
                same = np.array([sx, sy]).view(np.int64).tolist() == got["filter"][i].view(np.int64).tolist()
                if not same and len(scalar_bad) < 5:
                    scalar_bad.append({**state, "expected": got["filter"][i].tolist(), "got": [sx, sy]})
                bar.advance()
            total += len(s)
    statements = {
        "ref-ecbf": "ecbf_constraint evaluates (11)-(12) within the rounding bound of cbfverify.rounding",
        "ref-saturate": "saturate evaluates (13) within its rounding bound",
        "ref-filter": "safety_filter evaluates (13)+(16) within its rounding bound "
        "(either branch within gamma_5 of eps)",
        "ref-nominal": "nominal_pd evaluates (6) within gamma_3 of its terms",
    }
    claims = []
    for cid, (ratio, cex) in worst.items():
        ok = ratio <= 1.0
        claims.append(Claim(
            id=cid, kind="universal", statement=statements[cid], verdict="confirmed" if ok else "refuted",
            method="exact rational / 200-bit oracle written from the paper, " + ", ".join(strata),
            states_checked=total, subject="toolkit", worst_margin=1.0 - ratio,
            evidence=f"worst error = {ratio:.3g} x derived bound over {total:,} states in {len(strata)} strata",
            counterexample=None if ok else cex, details={"worst_error_over_bound": ratio, "worst_state": cex},
        ))
    claims.append(Claim(
        id="ref-feasible", kind="universal", statement="is_feasible decides (18) exactly for the given float inputs",
        verdict="confirmed" if not feas_bad else "refuted", method="exact rational evaluation of (18)",
        states_checked=total, subject="toolkit",
        evidence="agrees with exact evaluation on every state" if not feas_bad else f"{len(feas_bad)}+ disagreements",
        counterexample=feas_bad[0] if feas_bad else None,
    ))
    claims.append(Claim(
        id="ref-scalar", kind="universal", statement="the scalar fast path equals the batch filter bit for bit",
        verdict="confirmed" if not scalar_bad else "refuted", method="bitwise comparison",
        states_checked=total, subject="toolkit",
        evidence="bitwise equal on every state" if not scalar_bad else f"{len(scalar_bad)}+ mismatches",
        counterexample=scalar_bad[0] if scalar_bad else None,
    ))
    return claims


# ---- the fallback's correct rounding (issue 14, item 1) ------------------------------------
#
# The states the kernels cannot carry in float64 (flagged: an intermediate overflowed or
# lost bits to underflow) are recomputed by cbfverify._fallback, which promises the
# correctly rounded float64 of the exact output. The oracle below decides that value
# independently: its own rounding (integer arithmetic, not CPython's int division), its
# own square root (an integer-isqrt bracket, not python-flint's balls), and the
# paper's formulas written out again. Only the definition of "exact" is shared (the
# README's numerics contract): saturation iff ||u||^2 > U_max^2, the safeguard iff
# RN(||A||^2) >= eps, the clip of the multiplier by its exact sign.

_TWO_1024 = Fraction(2) ** 1024


def oracle_round(q: Fraction) -> float:
    """``q`` rounded to the nearest float64, ties to even, clamped to the finite range (integer arithmetic)."""
    if q == 0:
        return 0.0
    sign, a = (1.0, q) if q > 0 else (-1.0, -q)
    e = a.numerator.bit_length() - a.denominator.bit_length()  # 2**e <= a < 2**(e+2)
    if a < Fraction(2) ** e:
        e -= 1
    elif a >= Fraction(2) ** (e + 1):
        e += 1
    if e >= 1024:
        return sign * _BIG
    qe = max(e - 52, -1074)  # the spacing of float64 numbers at a: 2**qe
    m = a / Fraction(2) ** qe
    n, rem = divmod(m.numerator, m.denominator)
    twice = 2 * rem
    if twice > m.denominator or (twice == m.denominator and n % 2 == 1):
        n += 1
    if Fraction(n) * Fraction(2) ** qe >= _TWO_1024 - Fraction(2) ** 970:
        return sign * _BIG
    return sign * math.ldexp(float(n), qe)  # n <= 2**53: exact


def _sqrt_bracket(n2: Fraction, bits: int) -> tuple[Fraction, Fraction]:
    """``(lo, hi)`` with ``lo <= sqrt(n2) <= hi``, ``hi/lo - 1 < 2**-bits`` (equal where the root is rational)."""
    nd = n2.numerator * n2.denominator  # sqrt(N/D) = sqrt(N D) / D
    k = max(0, bits - nd.bit_length() // 2 + 2)
    m = math.isqrt(nd << (2 * k))
    lo = Fraction(m, n2.denominator << k)
    hi = lo if m * m == nd << (2 * k) else Fraction(m + 1, n2.denominator << k)
    return lo, hi


def _round_bracketed(value: Callable[[Fraction], Fraction], n2: Fraction | None) -> float:
    """The rounding of ``value(sqrt(n2))``, for ``value`` monotone in the root (an affine function of 1/root)."""
    if n2 is None:
        return oracle_round(value(Fraction(1)))
    bits = 64
    while True:
        lo, hi = _sqrt_bracket(n2, bits)
        a, b = value(lo), value(hi)
        ra, rb = oracle_round(min(a, b)), oracle_round(max(a, b))
        if ra == rb and math.copysign(1.0, ra) == math.copysign(1.0, rb):
            return ra
        bits *= 2
        if bits > 1 << 20:  # pragma: no cover - irrational values always resolve
            raise ArithmeticError("the oracle's sqrt bracket did not resolve the rounding")


def oracle_ecbf(p: tuple[float, float], v: tuple[float, float], prm: FilterParams) -> tuple[float, float, float]:
    """The correctly rounded exact ``A``, ``b`` of (11)-(12)."""
    F = Fraction
    dx, dy = F(p[0]) - F(prm.obstacle_center[0]), F(p[1]) - F(prm.obstacle_center[1])
    vx, vy, lam, r = F(v[0]), F(v[1]), F(prm.lam), F(prm.obstacle_radius)
    b = -(2 * (vx**2 + vy**2) + 4 * lam * (dx * vx + dy * vy) + lam**2 * (dx**2 + dy**2 - r**2))   # (12)
    return oracle_round(2 * dx), oracle_round(2 * dy), oracle_round(b)


def oracle_saturate(u: tuple[float, float], u_max: float) -> tuple[float, float]:
    """The correctly rounded exact saturation (13)."""
    ux, uy, um = Fraction(u[0]), Fraction(u[1]), Fraction(u_max)
    n2 = ux**2 + uy**2
    if not n2 > um**2:
        return float(u[0]), float(u[1])
    return (_round_bracketed(lambda s: ux * um / s, n2), _round_bracketed(lambda s: uy * um / s, n2))


def oracle_filter(p: tuple[float, float], v: tuple[float, float], u: tuple[float, float], prm: FilterParams
                  ) -> tuple[float, float]:
    """The correctly rounded exact saturate-then-project (13), (14), (16)."""
    F = Fraction
    dx, dy = F(p[0]) - F(prm.obstacle_center[0]), F(p[1]) - F(prm.obstacle_center[1])
    vx, vy, ux, uy = F(v[0]), F(v[1]), F(u[0]), F(u[1])
    lam, um, r = F(prm.lam), F(prm.u_max), F(prm.obstacle_radius)
    ax, ay = 2 * dx, 2 * dy                                                                     # (11)
    b = -(2 * (vx**2 + vy**2) + 4 * lam * (dx * vx + dy * vy) + lam**2 * (dx**2 + dy**2 - r**2))   # (12)
    a2 = ax**2 + ay**2
    project = oracle_round(a2) >= prm.eps                                                       # (16)
    n2 = ux**2 + uy**2
    sat = n2 > um**2                                                                            # (13)
    c = ax * ux + ay * uy
    if project:
        # sign of b - A u~: with u~ = u U_max / ||u|| compare b ||u|| with U_max c by squares.
        if not sat:
            positive = b > c
        else:
            y = um * c
            positive = (b > 0 and (y <= 0 or b * b * n2 > y * y)) or (b <= 0 and y < 0 and b * b * n2 < y * y)
        project = positive

    def comp(k: int) -> Callable[[Fraction], Fraction]:
        ak = ax if k == 0 else ay

        def value(norm: Fraction) -> Fraction:
            scale = um / norm if sat else F(1)
            tx, ty = ux * scale, uy * scale
            t = tx if k == 0 else ty
            if not project:
                return t
            return t + (b - (ax * tx + ay * ty)) / a2 * ak                                      # (14)
        return value

    root = n2 if sat and n2 > 0 else None
    return _round_bracketed(comp(0), root), _round_bracketed(comp(1), root)


def cancellation_states(rng: np.random.Generator, n: int, prm: FilterParams
                        ) -> dict[str, tuple[NDArray[np.float64], NDArray[np.float64], NDArray[np.float64]]]:
    """Families of states whose float64 intermediates leave the range and whose exact values cancel.

    ``power-of-two``: the issue's family, ``d = (D, -1)``, ``v = lam (-D/2, D/2)``, ``D = 2**k``
    for k in [512, 1020] (b = 2 lam^2 D exactly where lam = 1, from terms ~D^2);
    ``b-cancels``: ``|d|`` up to 2**1000 in a random direction and ``v`` on the circle
    where ``2|v + lam d|^2 = lam^2 |d|^2``, nudged by 2**-10 ... 2**-52 either way (b is
    a tiny residue of huge terms, of either sign); ``huge-command``: moderate states with
    ``||u_nom||^2`` overflowing; ``tiny``: every input below 2**-520 (squares underflow);
    ``mixed``: huge positions with tiny velocities and commands. Each family gets
    ``n`` states (u_nom zero, moderate, or huge).
    """
    o = np.asarray(prm.obstacle_center)
    lam = prm.lam

    def unit(m: int) -> NDArray[np.float64]:
        th = rng.uniform(0.0, 2.0 * np.pi, m)
        return np.stack([np.cos(th), np.sin(th)], axis=1)

    def commands(m: int, big: float) -> NDArray[np.float64]:
        kind = rng.integers(0, 3, m)
        mag = np.where(kind == 0, 0.0, np.where(kind == 1, rng.uniform(0.1, 10.0, m) * prm.u_max, big))
        return unit(m) * mag[:, None]

    k = rng.integers(512, 1021, n).astype(float)
    big = np.ldexp(1.0, k.astype(int))
    p2 = (o + np.stack([big, -np.ones(n)], axis=1), lam * np.stack([-big / 2, big / 2], axis=1), commands(n, 1e300))

    e = rng.integers(520, 1001, n)
    d = unit(n) * np.ldexp(1.0, e)[:, None]
    w = unit(n) * (lam * np.ldexp(1.0, e) / math.sqrt(2.0))[:, None]
    nudge = rng.choice([-1.0, 1.0], n) * np.ldexp(1.0, -rng.integers(10, 53, n))
    vb = -lam * d + w * (1.0 + nudge)[:, None]
    bc = (o + d, vb, commands(n, 1e300))

    huge_u = unit(n) * np.ldexp(1.0, rng.integers(520, 1023, n))[:, None]
    hc = (o + unit(n) * rng.uniform(0.5, 4.0, n)[:, None] * prm.obstacle_radius, unit(n) * 2.0, huge_u)

    def tiny(m: int) -> NDArray[np.float64]:
        return unit(m) * np.ldexp(1.0, -rng.integers(520, 1000, m))[:, None]

    ti = (o + tiny(n), tiny(n), tiny(n))
    mx = (o + unit(n) * np.ldexp(1.0, rng.integers(520, 1020, n))[:, None], tiny(n), tiny(n))
    return {"power-of-two": p2, "b-cancels": bc, "huge-command": hc, "tiny": ti, "mixed": mx}


#: Parameter sets of the correct-rounding row besides the one under test: huge bounds (the
#: issue's FilterParams(eps=1e300, u_max=1e300)) and tiny ones (the strict kernels, where
#: underflow is flagged too).
FALLBACK_PARAMS: tuple[FilterParams, ...] = (
    FilterParams(eps=1e300, u_max=1e300),
    FilterParams(eps=2.0**-1060, u_max=2.0**-600, obstacle_radius=2.0**-600),
)


def fallback_claims(ctx: CheckContext, impl: Implementation | None = None, *, per_family: int | None = None
                    ) -> list[Claim]:
    """The ``ref-fallback-correct-rounding`` row: flagged states equal the oracle's rounding bit for bit."""
    from cbfverify import _kernels

    impl = impl or Implementation()
    n = per_family or (20 if ctx.quick else 200)
    rng = ctx.rng("ref-fallback-correct-rounding")
    bad: list[dict[str, Any]] = []
    compared = 0
    families: list[str] = []
    for prm in (ctx.params, *FALLBACK_PARAMS):
        scalar = impl.scalar(prm)
        for fam, (p, v, u) in cancellation_states(rng, n, prm).items():
            families.append(fam)
            m = p.shape[0]
            ox, oy = prm.obstacle_center
            ff, fe, fs = (_kernels.flags_array(m) for _ in range(3))
            tmp2, tmp1 = np.empty((m, 2)), np.empty(m)
            _kernels.filter_batch(p, v, u, tmp2, ff, prm.lam, prm.u_max, ox, oy, prm.obstacle_radius, prm.eps)
            _kernels.ecbf_batch(p, v, tmp2, tmp1, fe, prm.lam, ox, oy, prm.obstacle_radius)
            _kernels.saturate_batch(u, tmp2, fs, prm.u_max)
            out = impl.filter(p, v, u, prm)
            a_f, b_f = impl.ecbf(p, v, prm)
            sat = impl.saturate(u, prm.u_max)
            for i in range(m):
                pi, vi, ui = (float(p[i, 0]), float(p[i, 1])), (float(v[i, 0]), float(v[i, 1])), \
                    (float(u[i, 0]), float(u[i, 1]))
                checks: list[tuple[str, list[float], list[float]]] = []
                if ff[i]:
                    ex = list(oracle_filter(pi, vi, ui, prm))
                    checks += [("safety_filter", ex, out[i].tolist()),
                               ("scalar_filter", ex, list(scalar(*pi, *vi, *ui)))]
                if fe[i]:
                    checks.append(("ecbf_constraint", list(oracle_ecbf(pi, vi, prm)),
                                   [a_f[i, 0], a_f[i, 1], float(b_f[i])]))
                if fs[i]:
                    checks.append(("saturate", list(oracle_saturate(ui, prm.u_max)), sat[i].tolist()))
                for fn, ex, got in checks:
                    compared += 1
                    # Equal as floats: the sign of a zero result is not part of the promise
                    # (the exact value has none); every other bit is.
                    same = [float(x) for x in ex] == [float(x) for x in got]
                    if not same and len(bad) < 5:
                        bad.append({"function": fn, "family": fam, "p": list(pi), "v": list(vi), "u_nom": list(ui),
                                    "params": prm.to_dict(), "expected": ex, "got": [float(x) for x in got]})
    ok = not bad and compared > 0
    return [Claim(
        id="ref-fallback-correct-rounding", kind="universal",
        statement="on states whose float64 intermediates leave the range, safety_filter, scalar_filter, "
        "ecbf_constraint and saturate return the correctly rounded exact value (the README's numerics contract)",
        verdict="confirmed" if ok else "refuted",
        method="bitwise comparison with an exact oracle (integer rounding, isqrt brackets) on states built to "
        "cancel: " + ", ".join(sorted(set(families))) + f"; {1 + len(FALLBACK_PARAMS)} parameter sets",
        states_checked=compared, subject="toolkit",
        evidence=(f"bitwise equal on all {compared:,} flagged evaluations" if ok else
                  f"{len(bad)}+ of {compared:,} flagged evaluations differ from the correctly rounded value"
                  if compared else "no state reached the fallback: the row tested nothing"),
        counterexample=bad[0] if bad else None, details={"mismatches": bad, "evaluations": compared},
    )]


@register_check("reference", order=10)
def check_reference(ctx: CheckContext) -> list[Claim]:
    """The reference filter against an independent exact oracle, and the fallback's correct rounding."""
    return reference_claims(ctx) + fallback_claims(ctx)
