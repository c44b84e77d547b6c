"""Self-checks of the intersample analysis against a 50-digit oracle, and Remark IV.2's gap.

The oracle is written independently of :mod:`cbfverify.intersample`: it takes the
roots of the cubic :math:`h'/2` from numpy's companion-matrix eigenvalues (real
parts, complex ones included: any time in [0, dt] is a valid candidate), polishes
each by Newton's method at 60 digits (decimal), adds every sign change of the cubic
found by bisection on its monotone pieces (decimal arithmetic throughout, so roots
far smaller than the others are not lost), and evaluates the quartic in mpmath at
50 digits. Missing
a true minimiser could only make the oracle *larger* than the truth, which the
checks would report as a failure of the code under test: the oracle errs on the
side of false alarms, never of false passes.
"""

from __future__ import annotations

import dataclasses
import decimal
import functools
import math
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

import mpmath
import numpy as np
from numpy.typing import NDArray

from cbfverify import intersample
from cbfverify.chunks import Chunk, plan_groups, run_chunks
from cbfverify.claims import Claim
from cbfverify.params import FilterParams, resolve_params
from cbfverify.verify import CheckContext, register_check

__all__ = ["ADVERSARIAL_KINDS", "IntersampleImpl", "adversarial_states", "intersample_claims", "oracle_min_h"]

FloatArray = NDArray[np.float64]
_U = 2.0**-53

#: min_h tolerance in units of u * h_scale: h at a float time is evaluated with at most
#: 11 roundings on any path (gamma_11 < 11.01 u of the scale; cbfverify.intersample's
#: proof, step 2), the float minimiser is within an ulp of the true one where h' = 0
#: (second-order effect, < 1e-30 relative), and unscaling rounds once more: 12.
MIN_H_ULPS = 12.0
#: The oracle's own error: 50 digits, polished roots; 1e-40 of the scale is far above it
#: and far below any float64 rounding (2**-53 ~ 1e-16).
ORACLE_REL = 1e-40
#: Width target of the enclosure on well-conditioned states, relative to the scale.
WIDTH_REL = 1e-6

ADVERSARIAL_KINDS = ("grazing-chord", "tangential", "double-root", "near-zero-u-v", "generic")


def _unit(th: FloatArray) -> tuple[FloatArray, FloatArray]:
    return np.stack([np.cos(th), np.sin(th)], 1), np.stack([-np.sin(th), np.cos(th)], 1)


def adversarial_states(rng: np.random.Generator, n: int, dt: float, params: FilterParams | None = None
                       ) -> tuple[FloatArray, FloatArray, FloatArray, NDArray[np.str_]]:
    """``n`` adversarial ``(p, v, u, kind)`` states for a hold of length ``dt``.

    Kinds (equal shares): ``grazing-chord`` (two safe samples whose chord crosses the
    obstacle to a depth of 1e-12..1e-2 of the radius), ``tangential`` (closest
    approach r(1 +- 1e-15..1e-3), tiny or zero u), ``double-root`` (circular motion at
    an interior time: h' has a double root there, up to rounding and a perturbation
    of 1e-12..1), ``near-zero-u-v`` (u or v zero or as small as 1e-16), ``generic``.
    """
    prm = resolve_params(params)
    o = np.asarray(prm.obstacle_center)
    r = prm.obstacle_radius
    k = n // 5
    parts: list[tuple[FloatArray, FloatArray, FloatArray]] = []
    nrm, tan = _unit(rng.uniform(0, 2 * np.pi, k))
    depth = r * (1 - 10.0 ** rng.uniform(-12, -2, k))
    chord = np.sqrt(np.maximum(r * r - depth**2, 0.0))[:, None]
    half = chord * (1.0001 + rng.uniform(0.0, 1.0, k)[:, None])
    p0, p1 = depth[:, None] * nrm - half * tan, depth[:, None] * nrm + half * tan
    u = rng.uniform(-2, 2, (k, 2)) * 10.0 ** rng.uniform(-8, 0, (k, 1)) / max(dt, 1.0)
    parts.append((o + p0, (p1 - p0 - 0.5 * u * dt * dt) / dt, u))
    nrm, tan = _unit(rng.uniform(0, 2 * np.pi, k))
    depth = r * (1 + rng.choice([-1.0, 1.0], k) * 10.0 ** rng.uniform(-15, -3, k))
    speed = rng.uniform(0.1, 5, k)[:, None] * r / dt
    s = rng.uniform(-0.5, 0.5, k)[:, None]
    u = np.zeros((k, 2))
    u[k // 2:] = rng.normal(size=(k - k // 2, 2)) * 1e-12 * r / dt**2
    parts.append((o + depth[:, None] * nrm - (s + 0.5) * speed * dt * tan, speed * tan, u))
    nrm, tan = _unit(rng.uniform(0, 2 * np.pi, k))
    t0 = rng.uniform(0.05, 0.95, k)[:, None] * dt
    q0 = nrm * rng.uniform(0.5, 3, k)[:, None] * r
    w0 = tan * rng.uniform(0.1, 5, k)[:, None] * r / dt
    uu = -(np.sum(w0 * w0, 1) / np.sum(q0 * q0, 1))[:, None] * q0 \
        + tan * rng.normal(size=(k, 1)) * 10.0 ** rng.uniform(-12, 0, (k, 1)) * r / dt**2
    parts.append((o + q0 - w0 * t0 + 0.5 * uu * t0**2, w0 - uu * t0, uu))
    p = o + rng.uniform(-3, 3, (k, 2)) * r
    v = rng.uniform(-3, 3, (k, 2)) * 10.0 ** rng.uniform(-16, 0, (k, 1)) * r / dt
    u = rng.uniform(-3, 3, (k, 2)) * 10.0 ** rng.uniform(-16, 0, (k, 1)) * r / dt**2
    v[: k // 3] = 0.0
    u[k // 3: 2 * k // 3] = 0.0
    parts.append((p, v, u))
    m = n - 4 * k
    parts.append((o + rng.uniform(-4, 4, (m, 2)) * r, rng.uniform(-3, 3, (m, 2)) * r / dt,
                  rng.uniform(-3, 3, (m, 2)) * r / dt**2))
    kinds = np.repeat(np.array(ADVERSARIAL_KINDS), [k, k, k, k, m])
    pp, vv, uu2 = (np.ascontiguousarray(np.concatenate(x)) for x in zip(*parts, strict=True))
    return pp, vv, uu2, kinds


def oracle_min_h(p: FloatArray, v: FloatArray, u: FloatArray, dt: float, params: FilterParams | None = None,
                 *, dps: int = 50) -> tuple[Any, Any, Any]:
    """``(h_min, tau, scale)`` at ``dps`` digits for one state (mpmath numbers).

    Candidate times: 0, dt and the real parts of numpy's roots of the cubic, each
    polished by Newton's method in 50-digit decimal arithmetic (C-accelerated, ~50x
    faster than mpmath for this loop); h is then evaluated at every candidate in
    mpmath at ``dps`` digits. Float inputs convert exactly to both number types.
    """
    prm = resolve_params(params)
    D = decimal.Decimal
    ctx = decimal.Context(prec=dps + 10, Emax=999999, Emin=-999999)
    dxd = ctx.subtract(D(float(p[0])), D(prm.obstacle_center[0]))
    dyd = ctx.subtract(D(float(p[1])), D(prm.obstacle_center[1]))
    vxd, vyd, uxd, uyd = (D(float(x)) for x in (v[0], v[1], u[0], u[1]))
    Td = D(dt)
    with decimal.localcontext(ctx):
        c3 = (uxd * uxd + uyd * uyd) / 2
        c2 = 3 * (vxd * uxd + vyd * uyd) / 2
        c1 = vxd * vxd + vyd * vyd + dxd * uxd + dyd * uyd
        c0 = dxd * vxd + dyd * vyd
        # Normalised by the largest magnitude (roots unchanged) so that float conversion
        # neither overflows nor underflows the companion matrix; a leading coefficient that
        # vanishes relative to the others belongs to a root far outside any period.
        cmax = max(abs(c3), abs(c2), abs(c1), abs(c0))
        coeffs = [float(c / cmax) for c in (c3, c2, c1, c0)] if cmax > 0 else []
        while coeffs and abs(coeffs[0]) < 1e-250:
            coeffs = coeffs[1:]
        cands = [D(0), Td]
        if len(coeffs) >= 2 and all(math.isfinite(c) for c in coeffs):
            eps = D(10) ** (-dps)
            with np.errstate(all="ignore"):
                roots = np.roots(coeffs)
            for z in roots:
                if not np.isfinite(z):
                    continue
                t = D(float(np.real(z)))
                for _ in range(40):  # Newton on the exact cubic
                    g = ((c3 * t + c2) * t + c1) * t + c0
                    gp = (3 * c3 * t + 2 * c2) * t + c1
                    if gp == 0:
                        break
                    tn = t - g / gp
                    done = abs(tn - t) <= abs(t) * eps
                    t = tn
                    if done or not (0 <= t <= Td):
                        break
                if 0 < t < Td:
                    cands.append(t)
            cands += _decimal_roots(c0, c1, c2, c3, Td, eps)
    with mpmath.workdps(dps):
        mp = mpmath.mpf
        dx = mp(float(p[0])) - mp(prm.obstacle_center[0])
        dy = mp(float(p[1])) - mp(prm.obstacle_center[1])
        vx, vy, ux, uy = (mp(float(x)) for x in (v[0], v[1], u[0], u[1]))
        R = mp(prm.obstacle_radius)

        def h(t: Any) -> Any:
            qx = dx + vx * t + ux * t * t / 2
            qy = dy + vy * t + uy * t * t / 2
            return qx * qx + qy * qy - R * R

        best = min((h(mp(str(t))), mp(str(t))) for t in cands)
        ax = abs(dx) + abs(vx) * best[1] + abs(ux) * best[1] ** 2 / 2
        ay = abs(dy) + abs(vy) * best[1] + abs(uy) * best[1] ** 2 / 2
        return best[0], best[1], ax * ax + ay * ay + R * R


def _decimal_roots(c0: decimal.Decimal, c1: decimal.Decimal, c2: decimal.Decimal, c3: decimal.Decimal,
                   T: decimal.Decimal, eps: decimal.Decimal) -> list[decimal.Decimal]:
    """Every sign change of the cubic on [0, T], located in the current decimal context.

    The second source of candidates, immune to the eigenvalue solver's absolute
    accuracy (a root of 1e-16 next to roots of order 1 is lost there): the critical
    points (decimal quadratic formula) cut [0, T] into monotone pieces, and each piece
    whose ends differ in sign is bisected with Newton steps to relative precision eps.
    """
    D = decimal.Decimal

    def g(t: decimal.Decimal) -> decimal.Decimal:
        return ((c3 * t + c2) * t + c1) * t + c0

    cuts = [D(0), T]
    a2, a1, a0 = 3 * c3, 2 * c2, c1
    if a2 != 0:
        disc = a1 * a1 - 4 * a2 * a0
        if disc >= 0:
            sq = disc.sqrt()
            q = -(a1 + sq) / 2 if a1 >= 0 else -(a1 - sq) / 2
            if q != 0:
                cuts += [q / a2, a0 / q]
    elif a1 != 0:
        cuts.append(-a0 / a1)
    cuts = sorted(t for t in set(cuts) if 0 <= t <= T)
    out = []
    for a, b in zip(cuts, cuts[1:], strict=False):
        ga, gb = g(a), g(b)
        if ga == 0 or gb == 0 or (ga < 0) == (gb < 0):
            out += [t for t, gt in ((a, ga), (b, gb)) if gt == 0]
            continue
        lo, hi = (a, b) if ga < 0 else (b, a)  # g(lo) < 0 < g(hi)
        t = (a + b) / 2
        for _ in range(400):
            gt = g(t)
            if gt == 0:
                break
            if gt < 0:
                lo = t
            else:
                hi = t
            gp = (3 * c3 * t + 2 * c2) * t + c1
            tn = t - gt / gp if gp != 0 else (lo + hi) / 2
            if not (min(lo, hi) < tn < max(lo, hi)):
                tn = (lo + hi) / 2
            if abs(tn - t) <= abs(tn) * eps or abs(hi - lo) <= abs(tn) * eps:
                t = tn
                break
            t = tn
        out.append(t)
    return out


@dataclass(frozen=True)
class IntersampleImpl:
    """The functions under test (tests substitute broken ones)."""

    min_h: Callable[..., tuple[FloatArray, FloatArray]] = intersample.min_h
    enclose: Callable[..., tuple[FloatArray, FloatArray]] = intersample.enclose_min_h


def _well_conditioned(p: FloatArray, v: FloatArray, u: FloatArray, dt: float, prm: FilterParams) -> NDArray[np.bool_]:
    # Motion over the period no larger than 10x the geometry (|d| + r): then the scale
    # of h varies by at most ~121x over [0, dt] and no float evaluation cancels more.
    d = np.linalg.norm(p - np.asarray(prm.obstacle_center), axis=1)
    move = np.linalg.norm(v, axis=1) * dt + 0.5 * np.linalg.norm(u, axis=1) * dt * dt
    return np.asarray(move <= 10.0 * (d + prm.obstacle_radius))


#: States per chunk of the oracle comparison: ~1-3 s of 50-digit work each.
_ORACLE_CHUNK = 250


def _name(fn: Any) -> str:
    return f"{getattr(fn, '__module__', '?')}.{getattr(fn, '__qualname__', repr(fn))}"


def _oracle_chunk(chunk: Chunk, *, impl: IntersampleImpl, prm: FilterParams) -> dict[str, Any]:
    """One chunk of :func:`intersample_claims` (runs on a worker): its states against the 50-digit oracle."""
    dt = float(chunk.group)
    m = chunk.size
    p, v, u, kinds = adversarial_states(chunk.rng(), m, dt, prm)
    h, tau = impl.min_h(p, v, u, dt, prm)
    lo, hi = impl.enclose(p, v, u, dt, prm)
    # The error of min_h is bounded by the scale at the true minimiser or at the
    # returned time, whichever is larger (two near-equal minima can be evaluated
    # with different conditioning; the float choice between them is within both).
    sc_ret = intersample.h_scale(p, v, u, np.clip(tau, 0.0, dt), prm)
    wc = _well_conditioned(p, v, u, dt, prm)
    out: dict[str, Any] = {"n": m, "worst_ulps": 0.0, "worst_state": None, "misses": [], "by_kind": {}, "n_wc": 0,
                           "wide_ratio": 0.0, "wide": None}
    widths: list[float] = []
    for i in range(m):
        tr, tt, sc = oracle_min_h(p[i], v[i], u[i], dt, prm)
        state = {"p": p[i].tolist(), "v": v[i].tolist(), "u": u[i].tolist(), "dt": dt, "kind": str(kinds[i])}
        with mpmath.workdps(50):
            err = float(abs(mpmath.mpf(float(h[i])) - tr) / max(sc, mpmath.mpf(float(sc_ret[i])))) / _U
            band = sc * ORACLE_REL
            inside = mpmath.mpf(float(lo[i])) <= tr + band and tr - band <= mpmath.mpf(float(hi[i]))
            width = float((mpmath.mpf(float(hi[i])) - mpmath.mpf(float(lo[i]))) / sc)
        if err > out["worst_ulps"]:
            out["worst_ulps"], out["worst_state"] = err, {**state, "got": float(h[i]), "truth": float(tr)}
        if not inside and len(out["misses"]) < 5:
            out["misses"].append({**state, "lo": float(lo[i]), "hi": float(hi[i]), "truth": mpmath.nstr(tr, 30)})
        if not inside:
            out["by_kind"][str(kinds[i])] = out["by_kind"].get(str(kinds[i]), 0) + 1
        if wc[i]:
            out["n_wc"] += 1
            widths.append(width)
            if width > out["wide_ratio"]:
                out["wide_ratio"], out["wide"] = width, {**state, "lo": float(lo[i]), "hi": float(hi[i])}
    out["widths"] = np.asarray(widths, dtype=np.float64)
    return out


def intersample_claims(ctx: CheckContext, impl: IntersampleImpl | None = None, *, n: int | None = None
                       ) -> list[Claim]:
    """Claim rows: min_h accuracy, enclosure soundness and width, on adversarial states."""
    impl = impl or IntersampleImpl()
    prm = ctx.params
    total = n if n is not None else (2000 if ctx.quick else 10_000)
    # 70% at the paper's dt, the rest spread over very small and large periods.
    plan = [(0.01, int(total * 0.7))]
    rest = total - plan[0][1]
    plan += [(1e-7, rest // 3), (1.0, rest // 3), (1e4, rest - 2 * (rest // 3))]
    # chunks of states per period (cbfverify.chunks): each drawn from its own seed, run anywhere,
    # reduced below in chunk order
    chunks = plan_groups("intersample", {repr(dt): m for dt, m in plan}, _ORACLE_CHUNK, ctx.seed)
    run = run_chunks(functools.partial(_oracle_chunk, impl=impl, prm=prm), chunks, executor=ctx.executor,
                     key={"params": prm.to_dict(), "states": total, "min_h": _name(impl.min_h),
                          "enclose": _name(impl.enclose)},
                     progress=ctx.progress, label="intersample vs 50-digit oracle")
    worst_ulps, worst_state = 0.0, None
    misses: list[dict[str, Any]] = []
    widths: list[float] = []
    wide: dict[str, Any] | None = None
    wide_ratio = 0.0
    n_done = n_wc = 0
    by_kind: dict[str, int] = {}
    for r in run.results:
        if r["worst_ulps"] > worst_ulps:
            worst_ulps, worst_state = r["worst_ulps"], r["worst_state"]
        misses += r["misses"][: max(0, 5 - len(misses))]
        for k, c in r["by_kind"].items():
            by_kind[k] = by_kind.get(k, 0) + c
        n_wc += r["n_wc"]
        widths += r["widths"].tolist()
        if r["wide_ratio"] > wide_ratio:
            wide_ratio, wide = r["wide_ratio"], r["wide"]
        n_done += r["n"]
    n_miss = sum(by_kind.values())
    method = (f"50-digit mpmath oracle (numpy roots + Newton, decimal bisection), {n_done:,} adversarial states, "
              "dt in {0.01, 1e-7, 1, 1e4}")
    ok_min = worst_ulps <= MIN_H_ULPS
    claims = [
        Claim(id="intersample-min-h", kind="universal", subject="toolkit", method=method, states_checked=n_done,
              statement=f"min_h equals the exact intersample minimum of h to within {MIN_H_ULPS:g} u of the scale of h "
                        "(h_scale at the true or the returned minimiser, the larger)",
              verdict="confirmed" if ok_min else "refuted", worst_margin=1.0 - worst_ulps / MIN_H_ULPS,
              evidence=f"worst error {worst_ulps:.3g} u x scale over {n_done:,} states (bound {MIN_H_ULPS:g})",
              counterexample=None if ok_min else worst_state,
              details={"worst_ulps_of_scale": worst_ulps, "worst_state": worst_state,
                       "kinds": list(ADVERSARIAL_KINDS)}),
        Claim(id="intersample-enclosure", kind="universal", subject="toolkit", method=method, states_checked=n_done,
              statement="enclose_min_h contains the 50-digit minimum of h on every state (lo <= min <= hi)",
              verdict="confirmed" if n_miss == 0 else "refuted",
              evidence=("contains the truth on every state" if n_miss == 0 else
                        f"{n_miss} enclosures miss the truth ({by_kind})"),
              counterexample=misses[0] if misses else None, details={"misses_by_kind": by_kind, "misses": misses}),
    ]
    wmax = max(widths) if widths else 0.0
    ok_w = wmax <= WIDTH_REL
    claims.append(Claim(
        id="intersample-enclosure-width", kind="universal", subject="toolkit", method=method, states_checked=n_wc,
        statement=f"enclose_min_h is at most {WIDTH_REL:g} wide relative to the scale of h on well-conditioned states "
                  "(motion per period <= 10 (|p - p_o| + r_o))",
        verdict="confirmed" if ok_w else "refuted", worst_margin=1.0 - wmax / WIDTH_REL,
        evidence=f"max width {wmax:.3g} x scale, median {float(np.median(widths)) if widths else 0.0:.3g} "
                 f"over {n_wc:,} well-conditioned states",
        counterexample=None if ok_w else wide, details={"max_width_rel": wmax, "widest": wide}))
    return claims


@register_check("intersample", order=200)
def check_intersample(ctx: CheckContext) -> list[Claim]:
    """min_h and enclose_min_h against a 50-digit oracle on adversarial states."""
    return intersample_claims(ctx)


# ---- the closed loop: Remark IV.2's gap and the sampled-data filter ---------------------------

#: The paper's sample period (Section V-A).
PAPER_DT = 0.01


def grazing_s2_states(rng: np.random.Generator, n: int, params: FilterParams | None = None
                      ) -> tuple[FloatArray, FloatArray, FloatArray]:
    """``n`` states of S2 just outside the obstacle, moving along it: where the gap opens.

    ``h`` is 1e-12..1e-2 of r^2, the radial velocity puts ``hdot + lam h`` anywhere in
    ``[0, lam h]`` (so the state is in S2), the tangential speed is 0.2..3 (times r),
    and the nominal command is uniform in [-6, 6]^2 (mostly saturated).
    """
    prm = resolve_params(params)
    o = np.asarray(prm.obstacle_center)
    r, lam = prm.obstacle_radius, prm.lam
    nrm, tan = _unit(rng.uniform(0, 2 * np.pi, n))
    h0 = r * r * 10.0 ** rng.uniform(-12, -2, n)
    nd = np.sqrt(r * r + h0)
    hdot = lam * h0 * (rng.uniform(0, 1, n) - 1.0)
    v = (hdot / (2 * nd))[:, None] * nrm + (rng.uniform(0.2, 3.0, n) * r * rng.choice([-1.0, 1.0], n))[:, None] * tan
    return o + nd[:, None] * nrm, v, rng.uniform(-6, 6, (n, 2)) * prm.u_max / 2


def _s2_mixture(rng: np.random.Generator, n: int, prm: FilterParams) -> tuple[FloatArray, FloatArray, FloatArray]:
    # Half grazing states, half states of an annulus r..8r (the paper's Monte Carlo
    # starts lie within 7.3 of the centre) with |v_i| <= 3: the same set for every filter.
    k = n // 2
    pg, vg, ug = grazing_s2_states(rng, k, prm)
    nrm, _ = _unit(rng.uniform(0, 2 * np.pi, n - k))
    pa = np.asarray(prm.obstacle_center) + nrm * rng.uniform(1.0, 8.0, n - k)[:, None] * prm.obstacle_radius
    va = rng.uniform(-3, 3, (n - k, 2)) * prm.obstacle_radius
    ua = rng.uniform(-6, 6, (n - k, 2)) * prm.u_max / 2
    return np.concatenate([pg, pa]), np.concatenate([vg, va]), np.concatenate([ug, ua])


def gap_witness_states(rng: np.random.Generator, n: int, params: FilterParams | None = None, dt: float = PAPER_DT
                       ) -> tuple[FloatArray, FloatArray, FloatArray]:
    r"""``n`` grazing states where the paper's filter opens the gap of Remark IV.2 by construction.

    The state touches the obstacle from outside, :math:`h_0 = r^2 10^{[-14, -12]}`, moving
    tangentially (:math:`\dot h_0 \approx 0`, so :math:`x_0 \in S_2`) at speed ``w``; the nominal
    command points into the obstacle and against the motion, at angle :math:`\alpha \in [30°, 60°]`
    from the inward normal, with magnitude above :math:`U_{max}` (so (13) saturates it to
    :math:`U_{max}`). The constraint is then active: (14) replaces the radial component by
    :math:`-w^2/r` and keeps the tangential one, :math:`-s` with :math:`s = U_{max}\sin\alpha`. Under
    the hold, :math:`h(t) \approx t^3 (v^T u^* + \|u^*\|^2 t / 4) \approx t^3 (-w s + s^2 t/4)`, which
    is negative until :math:`t^* = 4 w / s`; the speed :math:`w = f s\,dt/4`, :math:`f \in [0.2, 0.8]`,
    puts :math:`t^*` inside the period, so ``h`` dips to about :math:`-0.1\, t^{*3} w s` (:math:`\sim 10^{-11}`
    at Table I, far above :math:`h_0` and rounding) and is positive again at ``dt``. (The exact
    witness of ``cbfverify.proofs.invariance.prove_remark_IV2_sampled`` is the limit case ``h_0 = 0``.)
    """
    prm = resolve_params(params)
    o = np.asarray(prm.obstacle_center)
    r, umax = prm.obstacle_radius, prm.u_max
    nrm, tan = _unit(rng.uniform(0, 2 * np.pi, n))
    nd = r * np.sqrt(1.0 + 10.0 ** rng.uniform(-14, -12, n))
    alpha = np.deg2rad(rng.uniform(30.0, 60.0, n))
    s = umax * np.sin(alpha)
    w = rng.uniform(0.2, 0.8, n) * s * dt / 4
    side = rng.choice([-1.0, 1.0], n)[:, None]  # direction of travel along the boundary
    v = w[:, None] * side * tan
    mag = umax * rng.uniform(1.0, 3.0, n)[:, None]
    u_nom = mag * (-np.cos(alpha)[:, None] * nrm - np.sin(alpha)[:, None] * side * tan)
    return o + nd[:, None] * nrm, v, u_nom


def _gap_recheck(c: Claim) -> bool:
    """Re-derive a gap witness at 50 digits: h >= 0 at both samples, A u* >= b exactly, and min h < 0."""
    from fractions import Fraction

    from cbfverify import formulas

    cex = c.counterexample
    if cex is None:
        return c.verdict != "reproduced"
    prm = FilterParams.from_dict(cex["params"])
    dt = float(cex["dt"])
    p, v, u = (np.asarray(cex[k], dtype=np.float64) for k in ("p", "v", "u_star"))
    hmin, _, _ = oracle_min_h(p, v, u, dt, prm)
    F = Fraction
    dx, dy = F(p[0]) - F(prm.obstacle_center[0]), F(p[1]) - F(prm.obstacle_center[1])
    ax, ay, b = formulas.ecbf_coefficients(dx, dy, F(v[0]), F(v[1]), F(prm.lam), F(prm.obstacle_radius))
    T = F(dt)
    qx = dx + F(v[0]) * T + F(u[0]) * T * T / 2
    qy = dy + F(v[1]) * T + F(u[1]) * T * T / 2
    r2 = F(prm.obstacle_radius) ** 2
    safe_samples = dx * dx + dy * dy - r2 >= 0 and qx * qx + qy * qy - r2 >= 0
    return bool(safe_samples and ax * F(u[0]) + ay * F(u[1]) >= b and hmin < 0)


#: States per chunk of remark-IV.2-gap: vectorised numpy, ~0.1 s per chunk.
_GAP_CHUNK = 1 << 14
#: Candidate witnesses re-checked at 50 digits (the deepest certified dips, in order).
_GAP_CANDIDATES = 20


def _gap_chunk(chunk: Chunk, *, prm: FilterParams) -> dict[str, Any]:
    """One chunk of :func:`gap_claims` (runs on a worker): its grazing states, their counts and best witnesses.

    ``chunk.group`` is ``"built"`` (:func:`gap_witness_states`) or ``"random"``
    (:func:`grazing_s2_states`); the states come from the chunk's own seed.
    """
    from cbfverify.intersample import discretization_gap, enclose_min_h, euler_step_error
    from cbfverify.model import ecbf_constraint
    from cbfverify.sampled_data import in_second_order_set

    rng = chunk.rng()
    built = chunk.group == "built"
    p, v, un = (gap_witness_states(rng, chunk.size, prm, PAPER_DT) if built
                else grazing_s2_states(rng, chunk.size, prm))
    gap = discretization_gap(p, v, un, PAPER_DT, prm)
    a, b = ecbf_constraint(p, v, prm)
    ecbf_ok = np.einsum("ij,ij->i", a, gap.u) >= b * (1 + np.sign(b) * 1e-12) - 1e-12 * np.abs(b)
    s2x = in_second_order_set(p, v, prm, exact=True)
    both_safe = (gap.h_k >= 0) & (gap.h_next >= 0) & s2x & ecbf_ok
    lo, hi = enclose_min_h(p, v, gap.u, PAPER_DT, prm)
    viol = both_safe & (hi < 0)

    def witness(i: int) -> dict[str, Any]:
        return {"p": p[i].tolist(), "v": v[i].tolist(), "u_nom": un[i].tolist(), "u_star": gap.u[i].tolist(),
                "dt": PAPER_DT, "h_k": float(gap.h_k[i]), "h_next": float(gap.h_next[i]),
                "h_min_enclosure": [float(lo[i]), float(hi[i])], "tau": float(gap.tau[i]), "params": prm.to_dict(),
                "constructed": built}

    # stable sort: equal dips keep the order of the states, so the merge below is deterministic
    cand = np.flatnonzero(viol)[np.argsort(hi[viol], kind="stable")][:_GAP_CANDIDATES]
    eu = euler_step_error(p, v, gap.u, PAPER_DT, prm)
    worst = int(np.argmin(np.where(both_safe, hi, np.inf)))
    return {
        "n": chunk.size, "built": built, "violations": int(viol.sum()), "eligible": int(both_safe.sum()),
        "candidates": [witness(int(i)) for i in cand],
        "worst_hi": float(hi[worst]) if both_safe.any() else None,
        "worst": witness(worst) if both_safe.any() else None,
        "max_below_samples": float(np.max(gap.below_samples[both_safe], initial=0.0)),
        "violations_any_next_sample": int((s2x & ecbf_ok & (hi < 0)).sum()),
        "euler_max_position_error": float(np.max(np.linalg.norm(eu.dp, axis=1), initial=0.0)),
        "euler_max_abs_dh": float(np.max(np.abs(eu.dh), initial=0.0)),
        # x_k in S2 with A u* >= b, h >= 0 at the Euler sample, yet a certified dip below 0
        "euler_sample_safe_but_dip": int((s2x & ecbf_ok & (gap.h_next + eu.dh >= 0) & (hi < 0)).sum()),
    }


def gap_claims(ctx: CheckContext, *, n: int | None = None) -> list[Claim]:
    """Remark IV.2: the paper's filter on grazing S2 states, exact hold of dt = 0.01.

    An existence claim (docs/verdicts.md): half the states are built to open the gap
    (:func:`gap_witness_states`), half are the random grazing states of
    :func:`grazing_s2_states` (whose rate is reported); a certified witness that re-checks at
    50 digits gives ``reproduced``, none gives ``inconclusive`` with the search size, never
    ``not-reproduced``. The states are drawn in chunks of :data:`_GAP_CHUNK` (:mod:`cbfverify.chunks`),
    each from its own seed, and reduced in chunk order: the same report whatever runs them.
    """
    from cbfverify import stats

    prm = ctx.params
    m = n if n is not None else (20_000 if ctx.quick else 200_000)
    n_built = m // 2
    chunks = plan_groups("remark-IV.2-gap", {"built": n_built, "random": m - n_built}, _GAP_CHUNK, ctx.seed)
    run = run_chunks(functools.partial(_gap_chunk, prm=prm), chunks, executor=ctx.executor,
                     key={"params": prm.to_dict(), "states": m}, progress=ctx.progress,
                     label="remark-IV.2 gap")
    res = run.results
    k = sum(r["violations"] for r in res)
    eligible = sum(r["eligible"] for r in res)
    k_built = sum(r["violations"] for r in res if r["built"])
    worst_hi: float | None = None
    worst_w: dict[str, Any] | None = None
    for r in res:  # the first deepest dip in chunk order (np.argmin's rule over the concatenation)
        if r["worst_hi"] is not None and (worst_hi is None or r["worst_hi"] < worst_hi):
            worst_hi, worst_w = r["worst_hi"], r["worst"]
    # The witness shown is the deepest certified dip that also re-checks at 50 digits with A u* >= b
    # exact (the float test admits a rounding-level deficit of the active constraint); the
    # first _GAP_CANDIDATES candidates over all chunks are tried (stable in chunk order).
    cands = sorted((w for r in res for w in r["candidates"]), key=lambda w: w["h_min_enclosure"][1])
    cex = None
    for w in cands[:_GAP_CANDIDATES]:
        if _gap_recheck(Claim(id="x", statement="s", verdict="reproduced", method="m", counterexample=w)):
            cex = w
            break
    if cex is None and k:
        cex = worst_w
    # The paper's explicit-Euler step from the same states, against the exact hold.
    euler = {"max_position_error": max(r["euler_max_position_error"] for r in res),
             "max_abs_dh": max(r["euler_max_abs_dh"] for r in res),
             "euler_sample_safe_but_dip": sum(r["euler_sample_safe_but_dip"] for r in res)}
    claim = Claim(
        id="remark-IV.2-gap", subject="paper", kind="existence",
        statement="Remark IV.2: with the filter applied only at samples (dt = 0.01), h can dip below zero between "
                  "samples even though A u* >= b held at the preceding sample",
        verdict="inconclusive",
        method=f"exact zero-order hold, certified by enclose_min_h (hi < 0), re-checked at 50 digits; {m:,} grazing "
               f"states in S2 ({n_built:,} built to open the gap, {m - n_built:,} random)",
        states_checked=m, worst_margin=worst_hi,
        evidence=(f"{k:,} of {eligible:,} states with h_k >= 0, h_k+1 >= 0, x_k in S2 and A u* >= b dip "
                  f"below 0 in between (deepest dip {-worst_hi if worst_hi is not None else 0.0:.3g}, certified; "
                  f"{k_built:,} of the {n_built:,} built, {k - k_built:,} of the {m - n_built:,} random)" if k else
                  f"no certified intersample violation in {m:,} states"),
        counterexample=cex,
        details={"violations": k, "eligible": eligible,
                 "violations_constructed": k_built, "violations_random": k - k_built,
                 "max_below_samples": max((r["max_below_samples"] for r in res), default=0.0),
                 "violations_any_next_sample": sum(r["violations_any_next_sample"] for r in res),
                 "euler_vs_zoh": euler},
        recheck=_gap_recheck,
    )
    ok = bool(k) and _gap_recheck(claim)
    test = stats.existence(k, m, rechecked=ok, distribution="grazing S2 states (half built to open the gap)",
                           what="witness")
    return [dataclasses.replace(claim, verdict=test.verdict, statistics=test.statement,
                                details={**claim.details, "test": test.to_dict()})]


#: States per chunk of intersample-integrate: solve_ivp per state, ~0.05 s each.
_INTEGRATE_CHUNK = 20
#: The hold of intersample-integrate: long enough for many adaptive steps.
_INTEGRATE_DT = 0.5


def _integrate_chunk(chunk: Chunk, *, prm: FilterParams) -> dict[str, Any]:
    """One chunk of :func:`integrate_claims` (runs on a worker): worst relative disagreement on its states."""
    from cbfverify.intersample import h_scale, integrate_min_h, min_h

    p, v, u, _ = adversarial_states(chunk.rng(), chunk.size, _INTEGRATE_DT, prm)
    hi, _ = integrate_min_h(None, p, v, u, _INTEGRATE_DT, prm)
    hm, tm = min_h(p, v, u, _INTEGRATE_DT, prm)
    err = np.abs(hi - hm) / h_scale(p, v, u, tm, prm)
    return {"n": chunk.size, "worst": float(err.max(initial=0.0))}


def integrate_claims(ctx: CheckContext, *, n: int | None = None) -> list[Claim]:
    """integrate_min_h (solve_ivp, DOP853, rtol = atol = 1e-12) against min_h on the double integrator.

    Adversarial states (:func:`adversarial_states`) in chunks of :data:`_INTEGRATE_CHUNK`, each drawn
    from its own seed (:mod:`cbfverify.chunks`): the same report whatever runs the chunks.
    """
    prm = ctx.params
    m = n if n is not None else (40 if ctx.quick else 200)
    chunks = plan_groups("intersample-integrate", {"": m}, _INTEGRATE_CHUNK, ctx.seed)
    run = run_chunks(functools.partial(_integrate_chunk, prm=prm), chunks, executor=ctx.executor,
                     key={"params": prm.to_dict(), "states": m}, progress=ctx.progress,
                     label="integrate_min_h vs min_h")
    # DOP853 reproduces a quadratic trajectory exactly up to rounding (its order is 8),
    # so the state error is rounding accumulated over the steps (< 1e3 steps of ~u)
    # plus the event time located to ~4 eps by brentq; h changes by 2|q| |dp| + |dp|^2:
    # 1e-10 of the scale covers it with a factor ~100.
    tol = 1e-10
    w = max((r["worst"] for r in run.results), default=0.0)
    return [Claim(
        id="intersample-integrate", kind="universal", subject="toolkit",
        statement="integrate_min_h (adaptive solve_ivp with events) agrees with min_h on the double integrator",
        verdict="confirmed" if w <= tol else "refuted", method=f"DOP853, rtol = atol = 1e-12, {m} adversarial states",
        states_checked=m, worst_margin=1.0 - w / tol,
        evidence=f"worst |difference| = {w:.3g} x scale (tolerance {tol:g})",
    )]


@register_check("remark-IV.2-gap", order=210)
def check_gap(ctx: CheckContext) -> list[Claim]:
    """Remark IV.2's discretization gap, certified on grazing states."""
    return gap_claims(ctx)


@register_check("intersample-integrate", order=205)
def check_integrate(ctx: CheckContext) -> list[Claim]:
    """Adaptive integration against the exact minimum."""
    return integrate_claims(ctx)
