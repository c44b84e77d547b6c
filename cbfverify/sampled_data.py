r"""A sampled-data-safe filter: the ECBF constraint tightened by a certified intersample margin.

The paper's filter enforces the ECBF condition (7) only at the samples; between
them the input is held and h can dip below zero (Remark IV.2; measured by
:func:`cbfverify.intersample.discretization_gap`). Here the half-space (10) is
tightened to :math:`A u \ge b + \nu(x)` with a margin :math:`\nu` that bounds, for
every admissible held input, how much the ECBF quantity

.. math::
    \psi(\tau) = \ddot h + 2\lambda\dot h + \lambda^2 h

can decrease over one period, and the projection is taken onto the tightened
half-space *intersected with the actuation ball* (closed form), so that the input
bound that the margin assumes is met.

Three margins are provided, each a valid certificate under its own hypotheses:

``"exact"`` (this toolkit)
    From the exact zero-order-hold trajectory of (1). With :math:`d = p - p_o`,
    for constant u,

    .. math::
        \psi(\tau) - \psi(0) = u\cdot\big(\alpha(\tau) v + \beta(\tau) d\big)
        + \|u\|^2(3\tau^2 + 2\lambda\tau^3 + \tfrac{\lambda^2}{4}\tau^4)
        + \|v\|^2(4\lambda\tau + \lambda^2\tau^2) + 2\lambda^2 (d\cdot v)\tau,

    :math:`\alpha = 6\tau + 6\lambda\tau^2 + \lambda^2\tau^3`,
    :math:`\beta = 4\lambda\tau + \lambda^2\tau^2`. For :math:`\|u\| \le U`,
    :math:`\psi(0) - \psi(\tau) \le k_1\tau + k_2\tau^2 + k_3\tau^3` with
    :math:`k_1 = U\|6v + 4\lambda d\| - 4\lambda\|v\|^2 - 2\lambda^2 d\cdot v`,
    :math:`k_2 = \lambda U(6\|v\| + \lambda\|d\|) - \lambda^2\|v\|^2`,
    :math:`k_3 = \lambda^2 U\|v\|`, and
    :math:`\nu_{ex} = k_1^+\Delta t + k_2^+\Delta t^2 + k_3\Delta t^3`.
``"bgp-lipschitz"``
    Breeden, Garg and Panagou (IEEE L-CSS 2022), the Lipschitz margin
    :math:`\nu = L\,\Delta\,T`: ``L`` a Lipschitz constant of :math:`x \mapsto \psi(x, u)`
    over the domain (uniform in :math:`\|u\| \le U`), :math:`\Delta` a bound on
    :math:`\|\dot x\|` there, T the period. *Implemented from first principles* (the
    paper's text was not available to us): on the domain
    :math:`\{\|d\| \le R, \|v\| \le V\}` enlarged by one period's reach,
    :math:`\nabla_d\psi = 2u + 4\lambda v + 2\lambda^2 d`, :math:`\nabla_v\psi = 4v + 4\lambda d`,
    so :math:`L = \sqrt{(2U + 4\lambda V' + 2\lambda^2 R')^2 + (4V' + 4\lambda R')^2}`,
    :math:`\Delta = \sqrt{V'^2 + U^2}`.
``"bgp-reachable"``
    Their tighter, state-dependent margin from the reachable set: the supremum of
    :math:`\psi(x_k, u) - \psi(y, u)` over y in an over-approximation of the
    one-period reachable set. *Implemented from first principles* with the ball
    over-approximation :math:`\|\delta p\| \le P = \|v\|T + UT^2/2`,
    :math:`\|\delta v\| \le W = UT`, which gives
    :math:`\nu = 4\|v\|W + 2PU + 4\lambda(\|d\|W + \|v\|P + PW) + 2\lambda^2\|d\|P`.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from numpy.typing import ArrayLike, NDArray

from cbfverify._arrays import broadcast_vectors
from cbfverify.errors import InvalidArgument
from cbfverify.filters import saturate
from cbfverify.model import barrier, barrier_rate, ecbf_constraint
from cbfverify.params import FilterParams

__all__ = [
    "MARGINS",
    "LipschitzDomain",
    "MarginComparison",
    "compare_margins",
    "in_second_order_set",
    "sampled_data_feasible",
    "sampled_data_filter",
    "sampled_data_margin",
]

FloatArray = NDArray[np.float64]

#: The margin methods of :func:`sampled_data_margin`.
MARGINS: tuple[str, ...] = ("exact", "bgp-reachable", "bgp-lipschitz", "none")

#: Relative slack added to the margin so that the float64 filter meets the exact
#: tightened constraint: the filter's rounding is below gamma_16 ~ 1.8e-15 of the
#: magnitudes of b, A u and the margin (cbfverify.rounding), and the computed output
#: norm exceeds U by at most ~gamma_8 relative; 2**-36 ~ 1.5e-11 dominates both.
_SLACK = 2.0**-36


@dataclass(frozen=True, slots=True)
class LipschitzDomain:
    """The bounded domain ``{||p - p_o|| <= pos_radius, ||v|| <= speed}`` of the Lipschitz margin.

    The Lipschitz margin is only valid for states in this domain; the reach of one
    period is added to both bounds before the constants are taken.
    """

    pos_radius: float = 8.0
    speed: float = 4.0

    def __post_init__(self) -> None:
        for name in ("pos_radius", "speed"):
            x = getattr(self, name)
            if isinstance(x, bool) or not isinstance(x, (int, float)) or not (math.isfinite(x) and x > 0):
                raise InvalidArgument(f"{name}={x!r} must be a positive finite number")
            object.__setattr__(self, name, float(x))


def _check_dt(dt: object) -> float:
    if isinstance(dt, bool) or not isinstance(dt, (int, float, np.integer, np.floating)):
        raise InvalidArgument(f"dt={dt!r} must be a positive finite number")
    x = float(dt)
    if not (math.isfinite(x) and x > 0):
        raise InvalidArgument(f"dt={dt!r} must be a positive finite number")
    return x


def _norm(a: FloatArray) -> FloatArray:
    return np.asarray(np.sqrt(np.einsum("ij,ij->i", a, a)))


def _margin_flat(d: FloatArray, v: FloatArray, params: FilterParams, dt: float, method: str,
                 domain: LipschitzDomain) -> FloatArray:
    lam, U, T = params.lam, params.u_max, dt
    nd, nv = _norm(d), _norm(v)
    if method == "none":
        return np.zeros(d.shape[0])
    if method == "exact":
        dv = np.einsum("ij,ij->i", d, v)
        k1 = U * _norm(6.0 * v + 4.0 * lam * d) - 4.0 * lam * nv * nv - 2.0 * lam * lam * dv
        k2 = lam * U * (6.0 * nv + lam * nd) - lam * lam * nv * nv
        k3 = lam * lam * U * nv
        return np.asarray(np.maximum(k1, 0.0) * T + np.maximum(k2, 0.0) * T * T + k3 * T**3)
    if method == "bgp-reachable":
        P = nv * T + 0.5 * U * T * T
        W = U * T
        return np.asarray(4 * nv * W + 2 * P * U + 4 * lam * (nd * W + nv * P + P * W) + 2 * lam * lam * nd * P)
    if method == "bgp-lipschitz":
        Vp = domain.speed + U * T
        Rp = domain.pos_radius + domain.speed * T + 0.5 * U * T * T
        L = math.hypot(2 * U + 4 * lam * Vp + 2 * lam * lam * Rp, 4 * Vp + 4 * lam * Rp)
        delta = math.hypot(Vp, U)
        return np.full(d.shape[0], L * delta * T)
    raise InvalidArgument(f"method={method!r} must be one of {MARGINS}")


def sampled_data_margin(
    p: ArrayLike, v: ArrayLike, params: FilterParams | None = None, *, dt: float, method: str = "exact",
    domain: LipschitzDomain | None = None,
) -> FloatArray:
    r"""The intersample margin :math:`\nu(x) \ge 0` of ``method`` (see the module docstring); shape ``(...)``.

    Parameters
    ----------
    p, v
        Sample states, shape ``(..., 2)``.
    params
        Filter parameters (``lam``, ``u_max``, obstacle).
    dt
        Sample period (zero-order hold).
    method
        One of :data:`MARGINS` (``"none"`` gives 0: the joint projection without margin).
    domain
        Domain of the ``"bgp-lipschitz"`` margin (default :class:`LipschitzDomain`).
    """
    params = FilterParams() if params is None else params
    dt = _check_dt(dt)
    lead, (pf, vf) = broadcast_vectors(p=p, v=v)
    d = pf - np.asarray(params.obstacle_center)
    with np.errstate(over="ignore", invalid="ignore"):
        # beyond the float64 range the margin is +inf (no guarantee there)
        nu = _margin_flat(d, vf, params, dt, method, domain or LipschitzDomain())
    return np.where(np.isnan(nu), np.inf, nu).reshape(lead)


def in_second_order_set(p: ArrayLike, v: ArrayLike, params: FilterParams | None = None, *,
                        exact: bool = False) -> NDArray[np.bool_]:
    """Membership of the second-order safe set S2 = {h >= 0 and hdot + lam h >= 0}.

    With ``exact=False`` the float64 values of h (5) and hdot (8) are compared with 0.
    With ``exact=True`` the decision is exact for the float inputs: states whose float
    margins lie within their rounding bound of 0 (gamma_8 of the magnitudes: at most
    6 roundings on a path of ``hdot + lam h``) are decided in rational arithmetic.
    """
    params = FilterParams() if params is None else params
    lead, (pf, vf) = broadcast_vectors(p=p, v=v)
    h = barrier(pf, params)
    with np.errstate(over="ignore", invalid="ignore"):
        z = barrier_rate(pf, vf, params) + params.lam * h
        out = (h >= 0) & (z >= 0)
        if exact:
            d = np.abs(pf - np.asarray(params.obstacle_center))
            sh = np.einsum("ij,ij->i", d, d) + params.obstacle_radius * params.obstacle_radius
            sz = 2 * np.einsum("ij,ij->i", d, np.abs(vf)) + params.lam * sh
            g8 = 8 * 2.0**-53 / (1 - 8 * 2.0**-53)
            unsure = (np.abs(h) <= 2 * g8 * sh) | (np.abs(z) <= 2 * g8 * sz) | ~np.isfinite(sz)
            for i in np.flatnonzero(unsure):
                out[i] = _s2_exact(pf[i], vf[i], params)
    return np.asarray(out).reshape(lead)


def _s2_exact(p: FloatArray, v: FloatArray, params: FilterParams) -> bool:
    from fractions import Fraction as F

    dx = F(float(p[0])) - F(params.obstacle_center[0])
    dy = F(float(p[1])) - F(params.obstacle_center[1])
    h = dx * dx + dy * dy - F(params.obstacle_radius) ** 2
    z = 2 * (dx * F(float(v[0])) + dy * F(float(v[1]))) + F(params.lam) * h
    return bool(h >= 0 and z >= 0)


def _tightened(pf: FloatArray, vf: FloatArray, params: FilterParams, dt: float, method: str,
               domain: LipschitzDomain) -> tuple[FloatArray, FloatArray, FloatArray]:
    a, b = ecbf_constraint(pf, vf, params)
    d = pf - np.asarray(params.obstacle_center)
    nu = _margin_flat(d, vf, params, dt, method, domain)
    nd, nv = _norm(d), _norm(vf)
    lam, r = params.lam, params.obstacle_radius
    mag = 2 * nv * nv + 4 * lam * nd * nv + lam * lam * (nd * nd + r * r) + 2 * nd * params.u_max + nu
    return a, b + nu + _SLACK * mag, nu


def sampled_data_feasible(
    p: ArrayLike, v: ArrayLike, params: FilterParams | None = None, *, dt: float, method: str = "exact",
    domain: LipschitzDomain | None = None,
) -> NDArray[np.bool_]:
    """Hypothesis (H2) of :func:`sampled_data_filter`: ``b + nu <= U_max ||A||``, ``A != 0`` (Prop. II.4, tightened)."""
    params = FilterParams() if params is None else params
    dt = _check_dt(dt)
    lead, (pf, vf) = broadcast_vectors(p=p, v=v)
    with np.errstate(over="ignore", invalid="ignore"):
        a, bt, _ = _tightened(pf, vf, params, dt, method, domain or LipschitzDomain())
        na = _norm(a)
        ok = (na * na >= params.eps) & (bt <= params.u_max * na) & np.isfinite(bt) & np.isfinite(na)
    return np.asarray(ok).reshape(lead)


def sampled_data_filter(
    p: ArrayLike, v: ArrayLike, u_nom: ArrayLike, params: FilterParams | None = None, *, dt: float,
    method: str = "exact", domain: LipschitzDomain | None = None,
) -> FloatArray:
    r"""Sampled-data-safe filter: saturate, then project onto :math:`\{A u \ge b + \nu\} \cap \{\|u\| \le U_{\max}\}`.

    With ``functools.partial(sampled_data_filter, dt=dt)`` it has the call signature
    of :func:`cbfverify.safety_filter`.

    Algorithm (closed form): :math:`\tilde u = \mathrm{sat}(u_{nom})` (13); the
    half-space projection (14) onto :math:`A u \ge b' = b + \nu` (plus a rounding
    slack of :math:`2^{-36}` of the magnitudes); if that leaves the actuation ball and
    the tightened problem is feasible, the nearest point of the chord
    :math:`\{A u = b'\} \cap \{\|u\| \le U\}` (the projection onto the intersection:
    :math:`\tilde u` is inside the ball and outside the half-space, so the nearest
    point lies on the line, and on the line the distance is a convex quadratic,
    minimised by clamping); where infeasible, :math:`U A^\top/\|A\|`, the input that
    maximises :math:`A u` in the ball (best effort, outside the guarantee); where
    :math:`\|A\|^2 < \epsilon`, the saturated command (16).

    **Theorem (intersample safety).** Let the state :math:`x_k` at a sample satisfy

    * (H1) :math:`x_k \in S_2`: :math:`h(x_k) \ge 0` and :math:`\dot h(x_k) + \lambda h(x_k) \ge 0`;
    * (H2) the tightened problem is feasible: :math:`b(x_k) + \nu(x_k) \le U_{\max}\|A(x_k)\|`
      (:func:`sampled_data_feasible`; implies :math:`A(x_k) \ne 0`);
    * (H3) for ``method="bgp-lipschitz"`` only: the state lies in the ``domain``.

    Let u be the filter's output, held constant on :math:`[t_k, t_k + \Delta t]` for the
    double integrator (1). Then for every :math:`\tau \in [0, \Delta t]`,
    :math:`h(x(t_k+\tau)) \ge e^{-\lambda\tau} h(x_k) \ge 0` and
    :math:`\dot h + \lambda h \ge e^{-\lambda\tau}(\dot h + \lambda h)(x_k) \ge 0`; in particular
    :math:`x_{k+1} \in S_2`, so if (H2) holds at every sample the continuous-time
    trajectory stays in :math:`h \ge 0` for all time.

    *Proof.* (i) Under (H2) the output satisfies :math:`\|u\| \le U_{\max}` and
    :math:`A u \ge b + \nu`: if :math:`A\tilde u \ge b'`, :math:`u = \tilde u` is in the ball;
    otherwise the half-space projection lies on the line :math:`Au = b'`, and if it leaves
    the ball the clamped chord point is on the line and in the ball (the chord is non-empty
    by (H2)). (ii) :math:`\psi(0) = A u - b` (eqs. (9)-(12)); along the held-input
    trajectory, for :math:`\|u\| \le U_{\max}`, :math:`\psi(\tau) \ge \psi(0) - \nu` (the margin's
    derivation, module docstring: the expansion of :math:`\psi(\tau) - \psi(0)` is exact,
    the :math:`\|u\|^2` term is dropped as non-negative, Cauchy-Schwarz bounds the terms
    linear in u; for the BGP margins, the Lipschitz or reachable-set bound on
    :math:`\psi(x_k, u) - \psi(x(\tau), u)`). So :math:`\psi \ge 0` on the period.
    (iii) With :math:`z = \dot h + \lambda h`, :math:`\dot z + \lambda z = \psi \ge 0`, so
    :math:`(e^{\lambda\tau} z)' \ge 0` and :math:`z(\tau) \ge e^{-\lambda\tau} z(0) \ge 0` by (H1);
    likewise :math:`\dot h + \lambda h = z \ge 0` gives :math:`h(\tau) \ge e^{-\lambda\tau} h(0) \ge 0`.
    :math:`\square`

    In float64 the constraint is met up to the filter's rounding, which the slack
    (:math:`2^{-36}` of the magnitudes, against a rounding of ~:math:`\gamma_{16}`) absorbs;
    ``cbfverify verify`` checks the conclusion on adversarial states with
    :func:`cbfverify.intersample.enclose_min_h`.

    Parameters
    ----------
    p, v, u_nom
        Shape ``(..., 2)``, broadcast.
    params
        Filter parameters; Table I defaults when omitted.
    dt
        Sample period of the zero-order hold.
    method
        The margin (:data:`MARGINS`); ``"exact"`` by default.
    domain
        Domain of the Lipschitz margin.

    Returns
    -------
    ndarray, shape ``(..., 2)``
    """
    params = FilterParams() if params is None else params
    dt = _check_dt(dt)
    lead, (pf, vf, uf) = broadcast_vectors(p=p, v=v, u_nom=u_nom)
    with np.errstate(over="ignore", invalid="ignore", divide="ignore"):
        out = _sd_filter_flat(pf, vf, uf, params, dt, method, domain or LipschitzDomain())
    return out.reshape(*lead, 2)


def _sd_filter_flat(pf: FloatArray, vf: FloatArray, uf: FloatArray, params: FilterParams, dt: float, method: str,
                    domain: LipschitzDomain) -> FloatArray:
    U = params.u_max
    s = saturate(uf, U)
    a, bt, _ = _tightened(pf, vf, params, dt, method, domain)
    a2 = np.einsum("ij,ij->i", a, a)
    guarded = a2 >= params.eps
    safe_a2 = np.where(guarded, a2, 1.0)
    mu = np.where(guarded, np.maximum((bt - np.einsum("ij,ij->i", a, s)) / safe_a2, 0.0), 0.0)
    out = s + mu[:, None] * a
    na = np.sqrt(safe_a2)
    # Only a projected point can leave the ball: the saturated command is inside it
    # (up to rounding, which must not send it to the chord branch).
    outside = guarded & (mu > 0) & (np.einsum("ij,ij->i", out, out) > U * U)
    feasible = bt <= U * na
    chord = outside & feasible
    if chord.any():
        an = a[chord] / na[chord, None]
        foot = (bt[chord] / na[chord])[:, None] * an
        tan = np.stack([-an[:, 1], an[:, 0]], axis=1)
        half = np.sqrt(np.maximum(U * U - np.einsum("ij,ij->i", foot, foot), 0.0))
        st = np.clip(np.einsum("ij,ij->i", tan, s[chord]), -half, half)
        out[chord] = foot + st[:, None] * tan
    worst = outside & ~feasible
    if worst.any():
        out[worst] = U * a[worst] / na[worst, None]
    # States beyond the float64 range (a margin or b that overflows) are outside the
    # hypotheses; they get the saturated command rather than a non-finite output.
    bad = ~np.isfinite(out).all(axis=1)
    out[bad] = s[bad]
    return out


@dataclass(frozen=True, slots=True)
class MarginComparison:
    """Conservatism of each margin on the same states (one row per method; see :func:`compare_margins`)."""

    dt: float
    states: int
    in_s2: int
    rows: tuple[dict[str, float | str | int], ...]

    def markdown(self) -> str:
        """The comparison as a Markdown table."""
        head = ("| filter | margin nu: mean | max | S2 states given up (tightened infeasible) "
                "| mean intervention: norm of u - sat(u_nom) | certified intersample violations |\n"
                "|---|---:|---:|---:|---:|---:|\n")
        lines = [f"| {r['method']} | {r['nu_mean']:.4g} | {r['nu_max']:.4g} | {r['given_up']:.4%} "
                 f"| {r['intervention']:.4g} | {r['violations']} |" for r in self.rows]
        return head + "\n".join(lines) + "\n"


def compare_margins(
    p: ArrayLike, v: ArrayLike, u_nom: ArrayLike, params: FilterParams | None = None, *, dt: float,
    domain: LipschitzDomain | None = None,
) -> MarginComparison:
    r"""Compare the paper's filter and the three margins on the same states.

    For each method: the margin's mean and maximum over the states in S2, the
    fraction of S2 whose tightened problem is infeasible (the part of the safe set the
    guarantee gives up; for the paper's filter, Prop. II.4's test), the mean
    intervention :math:`\|u - \mathrm{sat}(u_{nom})\|` over the states where every
    method's hypotheses hold (the same states for all rows), and the number of
    hypothesis states whose intersample minimum is certified negative by
    :func:`cbfverify.intersample.enclose_min_h` (``hi < 0``).
    """
    from cbfverify.feasibility import is_feasible
    from cbfverify.filters import safety_filter
    from cbfverify.intersample import enclose_min_h

    params = FilterParams() if params is None else params
    dt = _check_dt(dt)
    domain = domain or LipschitzDomain()
    lead, (pf, vf, uf) = broadcast_vectors(p=p, v=v, u_nom=u_nom)
    s2 = in_second_order_set(pf, vf, params)
    sat = saturate(uf, params.u_max)
    methods = ("paper", "exact", "bgp-reachable", "bgp-lipschitz")
    feas = {"paper": np.asarray(is_feasible(pf, vf, params))}
    outs = {"paper": safety_filter(pf, vf, uf, params)}
    nus = {"paper": np.zeros(pf.shape[0])}
    for m in methods[1:]:
        feas[m] = sampled_data_feasible(pf, vf, params, dt=dt, method=m, domain=domain)
        outs[m] = sampled_data_filter(pf, vf, uf, params, dt=dt, method=m, domain=domain)
        nus[m] = sampled_data_margin(pf, vf, params, dt=dt, method=m, domain=domain)
    common = s2 & np.logical_and.reduce([feas[m] for m in methods])
    rows: list[dict[str, float | str | int]] = []
    for m in methods:
        hyp = s2 & feas[m]
        _, hi = enclose_min_h(pf[hyp], vf[hyp], outs[m][hyp], dt, params)
        rows.append({
            "method": m,
            "nu_mean": float(nus[m][s2].mean()) if s2.any() else 0.0,
            "nu_max": float(nus[m][s2].max()) if s2.any() else 0.0,
            "given_up": float((s2 & ~feas[m]).sum() / max(int(s2.sum()), 1)),
            "intervention": (float(np.linalg.norm(outs[m][common] - sat[common], axis=1).mean())
                             if common.any() else 0.0),
            "violations": int((hi < 0).sum()),
            "hypothesis_states": int(hyp.sum()),
        })
    return MarginComparison(dt=dt, states=int(pf.shape[0]), in_s2=int(s2.sum()), rows=tuple(rows))
