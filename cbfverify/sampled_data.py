r"""Sampled-data-safe filters: the published margins and our own one-step conditions.

The paper's filter enforces the ECBF condition (7) only at the samples; between
them the input is held and h can dip below zero (Remark IV.2; measured by
:func:`cbfverify.intersample.discretization_gap`). Every filter here keeps
:math:`h \ge 0` on the whole hold period, under its stated hypotheses, by replacing
the half-plane (10) by a *tightened* constraint set :math:`C(x_k)` and projecting
:math:`\tilde u = \mathrm{sat}(u_{nom})` (13) onto :math:`C(x_k) \cap \{\|u\| \le U\}`.

Notation. :math:`d = p - p_o`, :math:`A = 2d^\top` (eq. (11)), :math:`z = \dot h + \lambda h`
(the ECBF's relative-degree-one barrier), :math:`\psi = \dot z + \lambda z = \ddot h + 2\lambda\dot h
+ \lambda^2 h = A u - b` (eqs. (9)-(12)), :math:`c_1 = 2\|v\|^2 + 2\lambda\, d\cdot v` (so that
:math:`\dot z(x, u) = c_1 + A u`), U the actuation bound, T the period. Along the
held-input trajectory :math:`q(\tau) = d + v\tau + u\tau^2/2`, :math:`w(\tau) = v + u\tau`
(exact, sympy-checked):

.. math::
    z(\tau) = z_0 + \tau(c_1 + A u) + \tau^2(\lambda\|v\|^2 + B\cdot u) + \tau^3\lambda\, v\cdot u
              + (\tau^3 + \tfrac{\lambda}{4}\tau^4)\|u\|^2, \qquad B = 3v + \lambda d.

The methods (:data:`MARGINS`), each one public name:

Published (Breeden, Garg & Panagou, "Control Barrier Functions in Sampled-Data
Systems", IEEE L-CSS 6:367-372, 2022, arXiv 2103.03677). *The paper's full text
could not be read here* (the search reached only its abstract); the conditions
follow the authors' code, ``github.com/jbreeden-um/phd-code``, folder
``2021/L-CSS CBFs for Sampled Data Systems/`` (``Spacecraft/Constraint.m``,
``Unicycles/Constraint.m``, ``*/OtherNumbers.m``; the method labels are those of
``aa_RunSim.m``). Their barrier is :math:`H \le 0` with relative degree one; for the
double integrator that is :math:`H = -z` with :math:`\Gamma = \lambda`, which turns
their condition :math:`L_fH + L_gH\,u \le -\Gamma H - \nu` into ours,
:math:`A u \ge b + \nu`. Lipschitz constants of this system, in closed form:
:math:`\|\nabla H\| = 2\sqrt{\|v + \lambda d\|^2 + \|d\|^2}`,
:math:`\|\nabla L_fH\| = 2\sqrt{\lambda^2\|v\|^2 + \|2v + \lambda d\|^2}`,
:math:`l_{L_gH} = 2`, :math:`l_f = 1`, :math:`l_g = 0`, :math:`\|\dot x\| = \|(v, u)\|`.

``"bgp-lemma2"`` (:math:`\phi_0^g`, Lemma 2, their earlier global bound)
    :math:`\nu = l_1 k_M (e^{l_2 T} - 1)/l_2`, :math:`l_1 = l_{L_fH} + l_{L_gH}U + \Gamma l_h`,
    :math:`l_2 = l_{L_fH} + l_{L_gH}U` (``OtherNumbers.m``, ``nu0``).
``"bgp-thm1"`` (:math:`\phi_1^l`, Theorem 1)
    :math:`\nu = (\sup_B\|\nabla L_fH\| + l_{L_gH}U + \Gamma\sup_B\|\nabla H\|)\,\Delta T` over the box
    :math:`B = x_0 \pm \Delta T` (per coordinate, as ``lower``/``upper`` in ``Constraint.m``),
    :math:`\Delta = (\|f(x_0)\| + \|g(x_0)\|U)/(1 - (l_f + l_g U)T) = (\|v\| + U)/(1 - T)`
    (``DeltaMax``). The two suprema are of convex functions, so they are attained at one
    of the box's 16 vertices, which are enumerated (the authors use ``fmincon``; exact
    here). No guarantee for :math:`T \ge 1` (their "Invalid Approximation"): :math:`\nu = \infty`.
``"bgp-cor1"`` (:math:`\phi_1^g`, Corollary 1)
    :math:`\nu = (l_{L_fH} + l_{L_gH}U + \Gamma l_h)\,k_M T` with the constants' suprema over
    the :class:`LipschitzDomain` (closed form, attained at aligned d and v).
``"bgp-thm2"`` (:math:`\phi_2^l`, Theorem 2)
    :math:`\nu = \sup_{x \in R(x_0, T),\, \|u\| \le U} [\psi(x_0, u) - \psi(x, u)]` over the exact
    reachable set of the held-input double integrator, :math:`R = \{(d + v\tau + a\tau^2/2,\,
    v + a\tau) : \tau \in [0, T], \|a\| \le U\}` (its position part is the ball of radius
    :math:`U\tau^2/2` around :math:`d + v\tau`), with u independent of a as in their
    theorem. Expanding exactly, :math:`\psi(x_0,u) - \psi(x,u) = -2(v\tau + a\tau^2/2)\cdot u
    - c(\tau)\cdot a - \kappa(\tau)\|a\|^2 - e(\tau)` with :math:`c = \tau(4v + 4\lambda d) +
    \tau^2(6\lambda v + \lambda^2 d) + \tau^3\lambda^2 v`, :math:`\kappa \ge 0`,
    :math:`e = 4\lambda\tau\|v\|^2 + 2\lambda^2\tau\, d\cdot v + \lambda^2\tau^2\|v\|^2`; the supremum
    over u is exact (:math:`2U\|v\tau + a\tau^2/2\|`), over a it is bounded by the triangle and
    Cauchy-Schwarz inequalities (exact to first order in T), and over :math:`\tau` the
    resulting cubic :math:`k_1\tau + k_2\tau^2 + k_3\tau^3` is maximised exactly:
    :math:`k_1 = 2U\|v\| + 4U\|v + \lambda d\| - 4\lambda\|v\|^2 - 2\lambda^2 d\cdot v`,
    :math:`k_2 = U^2 + U\|6\lambda v + \lambda^2 d\| - \lambda^2\|v\|^2`, :math:`k_3 = \lambda^2 U\|v\|`.
    **The authors' code has a bug here**: ``m1_func`` computes
    ``LfH_func(x) - LfH_func(x)`` (identically 0) where the theorem has
    :math:`L_fH(x) - L_fH(x_0)`, in both ``Constraint.m`` files and in the offline
    ``nu2`` of ``OtherNumbers.m`` (the later ``delta_nu2`` block has it right). For this
    system the dropped drift term is :math:`2\|w\|^2 - 2\|v\|^2 + 2\lambda(q\cdot w - d\cdot v)`,
    which is not sign-definite: the bugged margin is not a certificate. We implement
    the theorem, not the bug.
``"bgp-thm3"`` (:math:`\phi_3^l`, Theorem 3)
    The discrete-time-motivated condition ``RHS = -margin - gamma*H/T`` with
    ``gamma = 1``: :math:`\dot z(x_0, u) \ge -z_0/T + \nu`, :math:`\nu = \tfrac T2\max(0, \sup\ddot H)`,
    the supremum over the same reachable set and :math:`\|u\| \le U`. Along a held input
    :math:`\ddot H = -\ddot z = -(6w\cdot u + 2\lambda\|w\|^2 + 2\lambda q\cdot u)`, so
    :math:`\sup\ddot H \le U(\|6v + 2\lambda d\| + T(6U + 2\lambda\|v\|) + \lambda U T^2)
    - 2\lambda\max(0, \|v\| - UT)^2` (both parts non-decreasing in :math:`\tau`, evaluated at T).
``"bgp-cor3"`` (:math:`\phi_3^g`, Corollary 3)
    The same with the global constant :math:`\kappa = \sup_D \ddot H` over the
    :class:`LipschitzDomain`: :math:`\max_{0 \le s \le V'} U(6s + 2\lambda R') - 2\lambda s^2`.

Corollary 2 (an offline constant from a non-convex optimisation) is not implemented.
Departures from the authors' code, all in the direction of exactness: closed-form
suprema instead of ``fmincon`` (which they note "converge[s] to the correct solution
>99% of time steps", i.e. is not a certificate); the disk :math:`\|u\| \le U` instead of
their box ``u_max`` (our actuation set); the global constants are taken over the
domain enlarged by one period's reach, so that :math:`x_k \in D` suffices (they take
them over the safe set with bounds).

Ours:

``"exact"``
    :math:`A u \ge b + \nu` with :math:`\nu = \sup_{[0,T]}(k_1\tau + k_2\tau^2 + k_3\tau^3)^+` bounding
    :math:`\psi(0) - \psi(\tau)` along the *same* held u (no decoupling of u and the
    reachable state): :math:`k_1 = U\|6v + 4\lambda d\| - 4\lambda\|v\|^2 - 2\lambda^2 d\cdot v`,
    :math:`k_2 = U\|6\lambda v + \lambda^2 d\| - \lambda^2\|v\|^2`, :math:`k_3 = \lambda^2 U\|v\|`
    (from :math:`\psi(\tau) - \psi(0) = u\cdot(\tau(6v + 4\lambda d) + \tau^2(6\lambda v + \lambda^2 d)
    + \tau^3\lambda^2 v) + \|u\|^2(3\tau^2 + 2\lambda\tau^3 + \lambda^2\tau^4/4) + \|v\|^2(4\lambda\tau +
    \lambda^2\tau^2) + 2\lambda^2(d\cdot v)\tau`). Each coefficient is at most Theorem 2's (triangle
    inequality), so this margin is never larger than ``"bgp-thm2"``.
``"z-margin"``
    :math:`A u \ge -c_1 - z_0/T + \nu_z`, :math:`\nu_z = \max(0, m_2 T + m_3 T^2)`,
    :math:`m_2 = U\|B\| - \lambda\|v\|^2`, :math:`m_3 = \lambda U\|v\|`: only :math:`z \ge 0` on the
    period is needed (not :math:`\psi \ge 0`), and :math:`z_0 \ge 0` is slack (Theorem Z).
``"one-step"``
    The convex inner approximation of the exact one-step set :math:`\{u : z(\tau; u) \ge 0\
    \forall\tau \in [0, T]\}`: the :math:`\|u\|^2` terms (non-negative) are dropped, which
    leaves a cubic in :math:`\tau` whose coefficients are affine in u; on each of
    ``ONE_STEP_PIECES`` equal pieces of [0, T] its Bernstein coefficients are affine in u,
    and requiring them non-negative is a finite set of half-planes (Theorem O).
    Projection: exact finite active-set argument in 2-D (the candidates of
    :mod:`cbfverify.multi`: :math:`\tilde u`, the line projections, the pairwise vertices,
    the line-circle points; the nearest feasible one).

``"none"`` and ``"none-rate"`` are the joint projections onto the ECBF half-plane (10)
and onto the rate-1/T half-plane :math:`A u \ge -c_1 - z_0/T` without margin: the two unsafe
references of the comparison (:data:`UNSAFE`).
"""

from __future__ import annotations

import math
from collections.abc import Mapping
from dataclasses import dataclass, field
from typing import Any

import numba
import numpy as np
from numpy.typing import ArrayLike, NDArray

from cbfverify import _canary
from cbfverify._arrays import broadcast_vectors, real_scalar
from cbfverify.errors import InvalidArgument, InvalidType
from cbfverify.filters import saturate
from cbfverify.model import barrier, barrier_rate, ecbf_constraint
from cbfverify.params import FilterParams, resolve_params

__all__ = [
    "ALIASES",
    "CERTIFIED",
    "GLOBAL_METHODS",
    "MARGINS",
    "ONE_STEP_PIECES",
    "PUBLISHED",
    "UNSAFE",
    "LipschitzDomain",
    "MarginComparison",
    "check_method",
    "compare_margins",
    "in_second_order_set",
    "multi_in_second_order_set",
    "multi_sampled_data_feasible",
    "multi_sampled_data_filter",
    "sampled_data_constraints",
    "sampled_data_feasible",
    "sampled_data_filter",
    "sampled_data_margin",
]

FloatArray = NDArray[np.float64]

#: The methods of :func:`sampled_data_filter` (see the module docstring).
MARGINS: tuple[str, ...] = ("exact", "z-margin", "one-step", "bgp-lemma2", "bgp-thm1", "bgp-cor1", "bgp-thm2",
                            "bgp-thm3", "bgp-cor3", "none", "none-rate")
#: The two unsafe references (no margin): the ECBF condition (10) and the rate-1/T condition of
#: Theorem Z, each without margin. Every other method is certified.
UNSAFE: tuple[str, ...] = ("none", "none-rate")
#: The published conditions (Breeden, Garg & Panagou 2022).
PUBLISHED: tuple[str, ...] = ("bgp-lemma2", "bgp-thm1", "bgp-cor1", "bgp-thm2", "bgp-thm3", "bgp-cor3")
#: Every method that carries an intersample guarantee (all but :data:`UNSAFE`).
CERTIFIED: tuple[str, ...] = tuple(m for m in MARGINS if m not in UNSAFE)
#: Methods whose constants are global over a :class:`LipschitzDomain`: their hypotheses include x_k in it.
GLOBAL_METHODS: tuple[str, ...] = ("bgp-lemma2", "bgp-cor1", "bgp-cor3")
#: Former names, kept importable: the first-principles reconstructions they used to name
#: were replaced by the faithful conditions (bgp-reachable was Theorem 2 over a ball with
#: term-by-term Cauchy-Schwarz; bgp-lipschitz was Corollary 1).
ALIASES: Mapping[str, str] = {"bgp-reachable": "bgp-thm2", "bgp-lipschitz": "bgp-cor1"}
#: Pieces of [0, T] of the ``"one-step"`` condition (3 half-planes each). One piece: more pieces
#: tighten it by < 0.1 % of the mean intervention (measured at dt = 0.01-0.1) at 3-10x the cost.
ONE_STEP_PIECES = 1

_ECBF_BASE = frozenset({"none", "exact", "bgp-lemma2", "bgp-thm1", "bgp-cor1", "bgp-thm2"})
_RATE_BASE = frozenset({"z-margin", "bgp-thm3", "bgp-cor3", "none-rate"})

#: Relative slack added to every constraint so that the float64 filter meets the exact
#: tightened constraint: the filter's rounding is below gamma_16 ~ 1.8e-15 of the
#: magnitudes of b, A u and the margin (cbfverify.rounding), and the computed output
#: norm exceeds U by at most ~gamma_8 relative; 2**-36 ~ 1.5e-11 dominates both.
_SLACK = 2.0**-36
#: A candidate of the active-set projection is accepted where its float residual is at
#: least -2**-40 of the row's magnitude: below the slack 2**-36 by 15/16 of it, above the
#: residual's own rounding (a dot product and a difference: gamma_3 ~ 3e-16).
_ACCEPT = 2.0**-40


@dataclass(frozen=True, slots=True)
class LipschitzDomain:
    """The bounded domain ``{||p - p_o|| <= pos_radius, ||v|| <= speed}`` of the global constants.

    The global-constant methods (:data:`GLOBAL_METHODS`) are only valid for states in
    this domain; the reach of one period is added to both bounds before the constants
    are taken.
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
    # The one check of intersample's dt: a type is InvalidType, a value (an integer beyond float64
    # included) InvalidArgument.
    return real_scalar("dt", dt)


def _resolve_domain(domain: object) -> LipschitzDomain:
    """``domain``, or the default :class:`LipschitzDomain` for ``None``; anything else is an ``InvalidType``."""
    if domain is None:
        return LipschitzDomain()
    if not isinstance(domain, LipschitzDomain):
        raise InvalidType(f"domain={domain!r} must be a LipschitzDomain or None")
    return domain


def check_method(method: object) -> str:
    """``method`` as a name of :data:`MARGINS` (a former name of :data:`ALIASES` resolved).

    Raises
    ------
    cbfverify.errors.InvalidArgument
        If it is not a string naming a method.
    """
    if not isinstance(method, str):
        raise InvalidArgument(f"method={method!r} must be one of {MARGINS}")
    m = ALIASES.get(method, method)
    if m not in MARGINS:
        raise InvalidArgument(f"method={method!r} must be one of {MARGINS}")
    return m


_method = check_method


def _norm(a: FloatArray) -> FloatArray:
    return np.asarray(np.sqrt(np.einsum("ij,ij->i", a, a)))


def _dot(a: FloatArray, b: FloatArray) -> FloatArray:
    return np.asarray(np.einsum("ij,ij->i", a, b))


def _sup_cubic(k1: FloatArray, k2: FloatArray, k3: FloatArray, T: float) -> FloatArray:
    r""":math:`\max(0, \sup_{\tau \in [0, T]} k_1\tau + k_2\tau^2 + k_3\tau^3)`, by its critical points.

    The candidates are 0, T and the real roots of :math:`k_1 + 2k_2\tau + 3k_3\tau^2` in
    (0, T), by the cancellation-free quadratic formula. A root off by a few ulps changes
    the value by second order (the derivative vanishes there), far below ``_SLACK``.
    """
    def f(t: Any) -> Any:
        return ((k3 * t + k2) * t + k1) * t

    best = np.maximum(f(T), 0.0)
    a, b, c = 3.0 * k3, 2.0 * k2, k1
    disc = b * b - 4.0 * a * c
    sq = np.sqrt(np.maximum(disc, 0.0))
    qq = -0.5 * (b + np.where(b >= 0, sq, -sq))
    with np.errstate(divide="ignore", invalid="ignore"):
        r1 = np.where(a != 0, qq / a, np.where(b != 0, -c / b, np.nan))
        r2 = np.where(qq != 0, c / qq, np.nan)
    for r in (r1, r2):
        ok = (disc >= 0) & (r > 0) & (r < T)
        best = np.where(ok, np.maximum(best, f(np.where(ok, r, 0.0))), best)
    return np.asarray(best)


def _enlarged(domain: LipschitzDomain, U: float, T: float) -> tuple[float, float]:
    # One period's reach: |dp| <= V T + U T^2/2, |dv| <= U T.
    return domain.pos_radius + domain.speed * T + 0.5 * U * T * T, domain.speed + U * T


@numba.njit(cache=True, error_model="numpy")
def _thm1_kernel(d, v, lam, U, T, out):  # type: ignore[no-untyped-def]
    """Theorem 1's margin per state: suprema of ||grad LfH||, ||grad H|| over the box's 16 vertices."""
    for i in range(d.shape[0]):
        nv = math.sqrt(v[i, 0] * v[i, 0] + v[i, 1] * v[i, 1])
        delta = (nv + U) / (1.0 - T)
        half = delta * T
        glf = 0.0
        gh = 0.0
        # Both norms are convex in (d, v): their suprema over the box are at vertices.
        for k in range(16):
            dx = d[i, 0] + (half if k & 1 else -half)
            dy = d[i, 1] + (half if k & 2 else -half)
            vx = v[i, 0] + (half if k & 4 else -half)
            vy = v[i, 1] + (half if k & 8 else -half)
            a = 2 * vx + lam * dx
            b = 2 * vy + lam * dy
            glf = max(glf, 2.0 * math.sqrt(lam * lam * (vx * vx + vy * vy) + a * a + b * b))
            c = vx + lam * dx
            e = vy + lam * dy
            gh = max(gh, 2.0 * math.sqrt(c * c + e * e + dx * dx + dy * dy))
        out[i] = (glf + 2.0 * U + lam * gh) * delta * T


def _margin_flat(d: FloatArray, v: FloatArray, params: FilterParams, T: float, method: str,
                 domain: LipschitzDomain) -> FloatArray:
    """The margin nu of a half-plane method (0 for ``"one-step"``, which has none)."""
    lam, U = params.lam, params.u_max
    n = d.shape[0]
    if method in ("none", "none-rate", "one-step"):
        return np.zeros(n)
    nv, dv = _norm(v), _dot(d, v)
    if method == "exact":
        k1 = U * _norm(6.0 * v + 4.0 * lam * d) - 4.0 * lam * nv * nv - 2.0 * lam * lam * dv
        # Cauchy-Schwarz on the tau^2 vector 6 lam v + lam^2 d as a whole (not term by term).
        k2 = U * _norm(6.0 * lam * v + lam * lam * d) - lam * lam * nv * nv
        return _sup_cubic(k1, k2, lam * lam * U * nv, T)
    if method == "z-margin":
        m2 = U * _norm(3.0 * v + lam * d) - lam * nv * nv
        return np.asarray(np.maximum(0.0, m2 * T + lam * U * nv * T * T))
    if method == "bgp-thm2":
        k1 = 2 * U * nv + 4 * U * _norm(v + lam * d) - 4 * lam * nv * nv - 2 * lam * lam * dv
        k2 = U * U + U * _norm(6 * lam * v + lam * lam * d) - lam * lam * nv * nv
        return _sup_cubic(k1, k2, lam * lam * U * nv, T)
    if method == "bgp-thm3":
        kap = (U * (_norm(6 * v + 2 * lam * d) + T * (6 * U + 2 * lam * nv) + lam * U * T * T)
               - 2 * lam * np.maximum(nv - U * T, 0.0) ** 2)
        return np.asarray(0.5 * T * np.maximum(kap, 0.0))
    if method == "bgp-thm1":
        if T >= 1.0:  # (l_f + l_g U) T >= 1: no bound on the reach (their "Invalid Approximation")
            return np.full(n, np.inf)
        out = np.empty(n)
        _canary.ensure("sampled_data.thm1")
        _thm1_kernel(np.ascontiguousarray(d), np.ascontiguousarray(v), float(lam), float(U), float(T), out)
        return out
    # The global constants in Python floats: a product overflows to inf (the margin is then +inf,
    # no guarantee), but ** and math.expm1 raise OverflowError instead, so neither is used on a
    # quantity that grows with T (sqrt and hypot of inf are inf).
    Rp, Vp = _enlarged(domain, U, T)
    a_lfh = 2 * Vp + lam * Rp
    a_h = Vp + lam * Rp
    l_lfh = 2.0 * math.sqrt(lam * lam * Vp * Vp + a_lfh * a_lfh)
    l_h = 2.0 * math.sqrt(a_h * a_h + Rp * Rp)
    k_m = math.hypot(Vp, U)
    l1 = l_lfh + 2.0 * U + lam * l_h
    l2 = l_lfh + 2.0 * U
    if method == "bgp-cor1":
        return np.full(n, l1 * k_m * T)
    if method == "bgp-lemma2":
        return np.full(n, _lemma2_margin(l1 * k_m / l2, l2 * T))
    if method == "bgp-cor3":
        sp = min(max(1.5 * U / lam, 0.0), Vp)  # the maximiser of the concave U (6 s + 2 lam R') - 2 lam s^2
        kg = U * (6 * sp + 2 * lam * Rp) - 2 * lam * sp * sp
        return np.full(n, 0.5 * T * max(kg, 0.0))
    raise InvalidArgument(f"method={method!r} must be one of {MARGINS}")  # pragma: no cover


def _lemma2_margin(c: float, x: float) -> float:
    r"""Lemma 2's :math:`\nu = c\,(e^x - 1)` (:math:`c = l_1 k_M/l_2`, :math:`x = l_2 T`); +inf beyond float64.

    ``math.expm1`` raises OverflowError for :math:`x > \ln(\max\text{float}) \approx 709.78`
    (from ``dt = 4.60`` with Table I's constants and the default domain), although
    :math:`c\,e^x` may still be finite for a small c. There :math:`\nu = c\,e^x(1 - e^{-x})`, and
    :math:`e^{-x} < 2^{-1022}` is far below float64's resolution at 1, so :math:`\nu` is
    :math:`e^{\ln c + x}` to rounding: the argument is rounded by at most :math:`u(|\ln c| + x)`,
    the result's relative error about that. c is a quotient of floats (:math:`\ln c \ge -745`),
    so the result is finite only for :math:`x < 709.79 + 745`: the error is below
    :math:`1455u < 2^{-42}`, inside the filter's slack of :math:`2^{-36}` of each row's magnitudes
    (which include :math:`\nu`). Where c or x is NaN or infinite (constants overflowed upstream),
    the margin is +inf.
    """
    if not (math.isfinite(c) and math.isfinite(x)):
        return math.inf
    if x <= 709.0:
        return c * math.expm1(x)  # a float product: inf, not an exception, where it overflows
    try:
        return math.exp(math.log(c) + x) if c > 0 else 0.0
    except OverflowError:  # beyond the float64 range
        return math.inf


def _in_domain(d: FloatArray, v: FloatArray, method: str, domain: LipschitzDomain) -> NDArray[np.bool_]:
    if method not in GLOBAL_METHODS:
        return np.ones(d.shape[0], dtype=bool)
    return np.asarray((_norm(d) <= domain.pos_radius) & (_norm(v) <= domain.speed))


def sampled_data_margin(
    p: ArrayLike, v: ArrayLike, params: FilterParams | None = None, *, dt: float, method: str = "exact",
    domain: LipschitzDomain | None = None,
) -> FloatArray:
    r"""The margin :math:`\nu(x) \ge 0` of a half-plane ``method`` (module docstring); shape ``(...)``.

    For the ECBF-based methods the constraint is :math:`A u \ge b + \nu`; for
    ``"z-margin"``, ``"bgp-thm3"`` and ``"bgp-cor3"`` it is :math:`A u \ge -c_1 - z_0/T + \nu`.
    ``"one-step"`` has no single margin (0 is returned); ``"none"`` gives 0.

    Parameters
    ----------
    p, v
        Sample states, shape ``(..., 2)``.
    params
        Filter parameters (``lam``, ``u_max``, obstacle).
    dt
        Sample period (zero-order hold).
    method
        One of :data:`MARGINS` (or a name of :data:`ALIASES`).
    domain
        Domain of the global-constant methods (default :class:`LipschitzDomain`).
    """
    params = resolve_params(params)
    dt = _check_dt(dt)
    method = _method(method)
    lead, (pf, vf) = broadcast_vectors(p=p, v=v)
    d = pf - np.asarray(params.obstacle_center)
    with np.errstate(over="ignore", invalid="ignore"):
        # beyond the float64 range the margin is +inf (no guarantee there)
        nu = _margin_flat(d, vf, params, dt, method, _resolve_domain(domain))
    return np.where(np.isnan(nu), np.inf, nu).reshape(lead)[()]


def in_second_order_set(p: ArrayLike, v: ArrayLike, params: FilterParams | None = None, *,
                        exact: bool = False) -> NDArray[np.bool_]:
    """Membership of the second-order safe set S2 = {h >= 0 and hdot + lam h >= 0}.

    With ``exact=False`` the float64 values of h (5) and hdot (8) are compared with 0.
    With ``exact=True`` the decision is exact for the float inputs: states whose float
    margins lie within their rounding bound of 0 (gamma_8 of the magnitudes: at most
    6 roundings on a path of ``hdot + lam h``) are decided in rational arithmetic.
    """
    params = resolve_params(params)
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
    return np.asarray(out).reshape(lead)[()]


def _s2_exact(p: FloatArray, v: FloatArray, params: FilterParams) -> bool:
    from fractions import Fraction as F

    dx = F(float(p[0])) - F(params.obstacle_center[0])
    dy = F(float(p[1])) - F(params.obstacle_center[1])
    h = dx * dx + dy * dy - F(params.obstacle_radius) ** 2
    z = 2 * (dx * F(float(v[0])) + dy * F(float(v[1]))) + F(params.lam) * h
    return bool(h >= 0 and z >= 0)


def _one_step_weights(T: float, pieces: int, endpoint_only: bool) -> FloatArray:
    r"""Weights W (3 pieces x 4): Bernstein coefficient = sum_k W[., k] gamma_k (all W >= 0).

    On the piece :math:`[t, t + h]` the cubic :math:`\zeta = \sum_k \gamma_k\tau^k` has the Taylor
    coefficients :math:`e_0 = \sum_k\gamma_k t^k`, :math:`e_1 = \gamma_1 + 2\gamma_2 t + 3\gamma_3 t^2`,
    :math:`e_2 = \gamma_2 + 3\gamma_3 t`, :math:`e_3 = \gamma_3`, and in :math:`s = (\tau - t)/h`
    the Bernstein coefficients :math:`\beta_0 = e_0`, :math:`\beta_1 = e_0 + h e_1/3`,
    :math:`\beta_2 = e_0 + 2h e_1/3 + h^2 e_2/3`, :math:`\beta_3 = e_0 + h e_1 + h^2 e_2 + h^3 e_3`.
    :math:`\beta_0` of the first piece is :math:`z_0 \ge 0` (hypothesis), of the others the
    previous :math:`\beta_3`: three rows per piece.
    """
    rows = []
    h = T / pieces
    # Products, not **: Python's float ** raises OverflowError where a product gives inf (a huge
    # T; the caller then rescales, _one_step_rows_scaled).
    with np.errstate(over="ignore", invalid="ignore"):
        for j in range(pieces):
            t = j * h
            e0 = np.array([1.0, t, t * t, t * t * t])
            e1 = np.array([0.0, 1.0, 2 * t, 3 * t * t])
            e2 = np.array([0.0, 0.0, 1.0, 3 * t])
            e3 = np.array([0.0, 0.0, 0.0, 1.0])
            rows += [e0 + h * e1 / 3, e0 + 2 * h * e1 / 3 + h * h * e2 / 3, e0 + h * e1 + h * h * e2 + h * h * h * e3]
    w = np.array(rows)
    return w[-1:] if endpoint_only else w


def _weighted(w: FloatArray, x: FloatArray) -> FloatArray:
    """``out[:, r, ...] = sum_k w[r, k] * x[:, k, ...]``, the k summed in order, element by element.

    Not ``x @ w.T`` or ``einsum``: BLAS's matmul and einsum's inner loops choose their kernel and
    summation order (and fused multiply-adds) by the operands' shapes, so a state's rows, and the
    one-step filter's answer, differed in the last bits between a batch of one state and a larger
    batch (a review: 4 of 2,000 states at dt = 0.1), and ``montecarlo.trajectory`` did not
    reproduce the CLI's trial. numpy's multiply and add round each element alone: the same bits
    for every batch size.
    """
    rows, cols = w.shape
    wb = w.reshape(1, rows, cols, *([1] * (x.ndim - 2)))
    out = wb[:, :, 0] * x[:, None, 0]
    for k in range(1, cols):
        out = out + wb[:, :, k] * x[:, None, k]
    return out


def _one_step_rows_scaled(g: FloatArray, G: FloatArray, gm: FloatArray, Gm: FloatArray, T: float,
                          endpoint_only: bool) -> tuple[FloatArray, FloatArray, FloatArray]:
    r"""The one-step rows ``a, b, mag`` of :func:`_rows_flat` for a period that overflows them, each row rescaled.

    With :math:`2^e \le h = T/\text{pieces} < 2^{e+1}`, column k of the weights is homogeneous of
    degree k in (t, h) (each entry a sum of products of k factors t or h), so the weights
    :math:`W'` computed for the period :math:`T 2^{-e}` are the true ones times :math:`2^{-ek}`, exactly
    (power-of-two scaling commutes with rounding; :math:`W'` is of order 1). Row r of a state,
    :math:`\sum_k W_{rk}(g_k + G_k u) \ge 0`, is :math:`2^{S}\sum_k W'_{rk}\, 2^{ek - S}(g_k + G_k u) \ge 0`,
    the same constraint for any S. S is chosen per state and row as the largest
    :math:`ek + \lceil\log_2 m_k\rceil` over the row's columns (:math:`W'_{rk} \ne 0`) with magnitude
    :math:`m_k = gm_k + Gm_k > 0`: every scaled coefficient is below 1 (no overflow; ``dt = 1e200``
    gave ``h**3`` OverflowError, then inf and 0 * inf = NaN), the largest at least 1/2. A scaled
    coefficient lost to underflow is below :math:`2^{-1022}`, far below the row's slack,
    :math:`2^{-36}` of its magnitudes (at least :math:`W'_{rk}/2 \ge 1/6` for the largest). One scale
    per state would not do: the :math:`\tau^3` column's would underflow the :math:`\tau` column of a row
    of degree one, and with it the row's whole constraint on :math:`c_1 + A u`.
    """
    e = math.frexp(T / ONE_STEP_PIECES)[1] - 1
    w = _one_step_weights(math.ldexp(T, -e), ONE_STEP_PIECES, endpoint_only)
    m = gm + Gm  # (n, 4), non-negative
    ek = e * np.arange(4)
    ex = np.where(m > 0, np.frexp(m)[1], -(2**30))  # m_k < 2**ex_k; a zero column never sets S
    n, rows = g.shape[0], w.shape[0]
    a = np.empty((n, rows, 2))
    b = np.empty((n, rows))
    mag = np.empty((n, rows))
    for r in range(rows):
        cols = np.flatnonzero(w[r] != 0)
        S = (ek[cols][None, :] + ex[:, cols]).max(axis=1, keepdims=True)
        f = ek[None, cols] - S  # column k of this row scaled by 2**f
        wr = w[r, cols]
        w1 = wr[None, :]  # _weighted: the same bits whatever the batch
        mag[:, r] = _weighted(w1, np.ldexp(m[:, cols], f))[:, 0]
        a[:, r] = _weighted(w1, np.ldexp(G[:, cols], f[:, :, None]))[:, 0]
        b[:, r] = -(_weighted(w1, np.ldexp(g[:, cols], f))[:, 0]) + _SLACK * mag[:, r]
    return a, b, mag


def _rate_rows_scaled(A: FloatArray, c1: FloatArray, c1_mag: FloatArray, z0: FloatArray, z0_mag: FloatArray,
                      nu: FloatArray, a_mag: FloatArray, T: float) -> tuple[FloatArray, FloatArray, FloatArray]:
    r"""The rate rows :math:`A u \ge -c_1 - z_0/T + \nu` of states whose terms overflow, each divided by :math:`2^E`.

    :math:`E` per state is the largest exponent of the row's magnitudes (``c1_mag``,
    :math:`z_0^{mag}/T` from the exponents of its factors, ``a_mag`` = :math:`2\|d\|U`, nu), so
    every scaled magnitude is below 1 and the largest at least 1/4; :math:`z_0/T` is formed as a
    quotient of two numbers of order 1 times a power of two, never overflowing. The scaled row is
    the same constraint (a positive factor); each scaled term is rounded once more or lost to
    underflow (below :math:`2^{-1074}`), far below the row's slack, :math:`2^{-36}` of its scaled
    magnitude (at least 1/4). A state whose nu is not finite keeps ``b = +inf`` (no guarantee).
    """
    def ex(x: FloatArray) -> NDArray[np.int64]:
        # x < 2**ex(x) for finite x > 0; a zero never sets the scale
        return np.where(x > 0, np.frexp(x)[1], -(2**30)).astype(np.int64)

    eT = math.frexp(T)[1]
    Tm = math.ldexp(T, -eT)  # in [1/2, 1)
    e_z = ex(z0_mag)
    E = np.maximum.reduce([ex(c1_mag), e_z - eT + 1, ex(a_mag), ex(np.where(np.isfinite(nu), nu, 0.0))])
    fin = np.isfinite(nu) & np.isfinite(c1_mag) & np.isfinite(z0_mag) & np.isfinite(a_mag)
    E = np.where(fin, E, 0)
    zq = np.ldexp(z0, -e_z) / Tm  # z0 / T = zq 2**(e_z - eT), |zq| < 2
    zqm = np.ldexp(z0_mag, -e_z) / Tm
    a = np.ldexp(A, -E[:, None])
    mag = np.ldexp(c1_mag, -E) + np.ldexp(zqm, e_z - eT - E) + np.ldexp(a_mag, -E) + np.ldexp(nu, -E)
    b = -np.ldexp(c1, -E) - np.ldexp(zq, e_z - eT - E) + np.ldexp(nu, -E) + _SLACK * mag
    b = np.where(fin, b, np.inf)
    return a, b, np.where(fin, mag, np.inf)


def _rows_flat(pf: FloatArray, vf: FloatArray, params: FilterParams, T: float, method: str,
               domain: LipschitzDomain, *, margin_scale: float = 1.0, endpoint_only: bool = False
               ) -> tuple[FloatArray, FloatArray, FloatArray, FloatArray]:
    """Rows ``a (n, K, 2)``, ``b (n, K)`` of the tightened set ``a_k u >= b_k`` (slack included), nu, magnitudes."""
    lam, U, r = params.lam, params.u_max, params.obstacle_radius
    d = pf - np.asarray(params.obstacle_center)
    A, b_ecbf = ecbf_constraint(pf, vf, params)
    nd, nv, dv = _norm(d), _norm(vf), _dot(d, vf)
    nu = _margin_flat(d, vf, params, T, method, domain) * margin_scale
    h0 = nd * nd - r * r
    z0 = 2.0 * dv + lam * h0
    z0_mag = 2.0 * nd * nv + lam * (nd * nd + r * r)
    c1 = 2.0 * nv * nv + 2.0 * lam * dv
    c1_mag = 2.0 * nv * nv + 2.0 * lam * nd * nv
    if method in _ECBF_BASE:
        mag = 2 * nv * nv + 4 * lam * nd * nv + lam * lam * (nd * nd + r * r) + 2 * nd * U + nu
        return A[:, None, :], (b_ecbf + nu + _SLACK * mag)[:, None], nu, mag[:, None]
    if method in _RATE_BASE:
        mag = c1_mag + z0_mag / T + 2 * nd * U + nu
        b_rate = -c1 - z0 / T + nu + _SLACK * mag
        # A short period overflows z0 / T or its magnitude (dt <= ~2e-308 at Table I: b was +inf or
        # inf - inf = NaN, a trivially met constraint reported infeasible): those states' rows
        # divided by a power of two (_rate_rows_scaled); the others, finite, keep their bits (a
        # finite b near the float64 limit is harmless to the projection: mu overflows to -inf,
        # clipped to 0, or +inf, beyond the ball).
        bad = ~(np.isfinite(b_rate) & np.isfinite(mag))
        if bad.any():
            A = A.copy()
            sel = np.flatnonzero(bad)
            A[sel], b_rate[sel], mag[sel] = _rate_rows_scaled(A[sel], c1[sel], c1_mag[sel], z0[sel], z0_mag[sel],
                                                              nu[sel], 2 * nd[sel] * U, T)
        return A[:, None, :], b_rate[:, None], nu, mag[:, None]
    # one-step: zeta(tau; u) = sum_k (g_k + G_k u) tau^k, the ||u||^2 terms dropped (>= 0)
    g = np.stack([z0, c1, lam * nv * nv, np.zeros_like(z0)], axis=1)
    G = np.stack([np.zeros_like(pf), A, 3.0 * vf + lam * d, lam * vf], axis=1)
    gm = np.stack([z0_mag, c1_mag, lam * nv * nv, np.zeros_like(z0)], axis=1)
    Gm = np.stack([np.zeros_like(z0), 2 * nd * U, _norm(3.0 * vf + lam * d) * U, lam * nv * U], axis=1)
    w = _one_step_weights(T, ONE_STEP_PIECES, endpoint_only)
    mag = _weighted(w, gm + Gm)  # not matmul: the same bits for every batch size (_weighted)
    a = _weighted(w, G)
    b = -_weighted(w, g) + _SLACK * mag
    # Where a long period overflows a state's rows (h^3 and its products; 0 * inf is NaN) or
    # leaves them beyond 2**500 (the projection squares them: |a|^2 <= 2**1001 stays finite), the
    # same constraints rescaled (_one_step_rows_scaled); other rows keep their bits. Rows still
    # non-finite are a state beyond float64: outside the hypotheses.
    big = np.maximum(np.max(np.abs(a), axis=(1, 2)), np.maximum(np.max(np.abs(b), axis=1), np.max(mag, axis=1)))
    bad = ~(big <= 2.0**500)  # NaN included
    if bad.any():
        sel = np.flatnonzero(bad)
        a[sel], b[sel], mag[sel] = _one_step_rows_scaled(g[sel], G[sel], gm[sel], Gm[sel], T, endpoint_only)
    return a, b, nu, mag


@numba.njit(cache=True, error_model="numpy")
def _project_kernel(s, a, b, mag, U, out, feas):  # type: ignore[no-untyped-def]
    """The candidates of :func:`_project`, state by state (see there)."""
    n, K = b.shape
    lim = U * U * (1.0 + _ACCEPT)
    cand = np.empty((1 + K + K * (K - 1) // 2 + 2 * K + K, 2))
    for i in range(n):
        sx, sy = s[i, 0], s[i, 1]
        m = 0
        cand[m, 0], cand[m, 1] = sx, sy
        m += 1
        for k in range(K):
            ax, ay = a[i, k, 0], a[i, k, 1]
            a2 = ax * ax + ay * ay
            if not a2 > 0.0:
                continue
            mu = (b[i, k] - (ax * sx + ay * sy)) / a2
            cand[m, 0], cand[m, 1] = sx + mu * ax, sy + mu * ay
            m += 1
            fx, fy = b[i, k] / a2 * ax, b[i, k] / a2 * ay
            t2 = U * U - (fx * fx + fy * fy)
            if t2 >= 0.0:
                t = math.sqrt(t2 / a2)  # tau / |a|: e = (-ay, ax) / |a|
                cand[m, 0], cand[m, 1] = fx - t * ay, fy + t * ax
                cand[m + 1, 0], cand[m + 1, 1] = fx + t * ay, fy - t * ax
                m += 2
            for j in range(k):
                bx, by = a[i, j, 0], a[i, j, 1]
                det = bx * ay - by * ax
                if det != 0.0:
                    cand[m, 0] = (b[i, j] * ay - b[i, k] * by) / det
                    cand[m, 1] = (bx * b[i, k] - ax * b[i, j]) / det
                    m += 1
        # The best-effort candidates, for an empty set only: U a_k / |a_k|, the command of the ball
        # that most increases row k (the half-plane methods' best effort). Without them, where no
        # line reaches the ball (outside S2, say: every row asks more than U |a_k|) the only
        # candidate in the ball was s itself, and the "best effort" passed sat(u_nom) through.
        m0 = m
        for k in range(K):
            ax, ay = a[i, k, 0], a[i, k, 1]
            na = math.sqrt(ax * ax + ay * ay)
            if na > 0.0 and math.isfinite(na):
                cand[m, 0], cand[m, 1] = U * (ax / na), U * (ay / na)
                m += 1
        best = -1
        bestd = np.inf
        alt = 0
        altv = -np.inf
        for c in range(m):
            x, y = cand[c, 0], cand[c, 1]
            nx2 = x * x + y * y
            if not (nx2 <= lim):
                continue
            ok = True
            worst = np.inf
            for k in range(K):
                r = a[i, k, 0] * x + a[i, k, 1] * y - b[i, k]
                if not (r >= -_ACCEPT * mag[i, k]):
                    ok = False
                rel = r / max(mag[i, k], 1e-300)
                if rel < worst:
                    worst = rel
            if ok and c < m0:  # the minimiser is among the candidates of the theorem
                dd = (x - sx) * (x - sx) + (y - sy) * (y - sy)
                if dd < bestd:
                    bestd = dd
                    best = c
            elif worst > altv:
                altv = worst
                alt = c
        feas[i] = best >= 0
        pick = best if best >= 0 else alt
        out[i, 0], out[i, 1] = cand[pick, 0], cand[pick, 1]


def _project(s: FloatArray, a: FloatArray, b: FloatArray, mag: FloatArray, U: float
             ) -> tuple[FloatArray, NDArray[np.bool_]]:
    r"""Exact projection of ``s`` onto :math:`\{a_k u \ge b_k\ \forall k\} \cap \{\|u\| \le U\}`, and feasibility.

    The finite active-set argument of :mod:`cbfverify.multi` (its module docstring):
    the minimiser is the feasible candidate nearest s among s, the projection onto each
    line, each pairwise intersection and each line-circle point; the set is empty iff
    no candidate is feasible. A candidate is accepted where every float residual is at
    least ``-_ACCEPT`` of its row's magnitude (the rows carry ``_SLACK`` > ``_ACCEPT``, so
    an accepted candidate meets the untightened constraints). Where the set is empty
    the candidate in the ball with the largest smallest relative residual is returned
    (best effort, outside every guarantee), among those candidates and the points
    :math:`U a_k/\|a_k\|` (each row's best command in the ball, the half-plane methods' best
    effort; these are never taken where the set is nonempty).
    """
    n = b.shape[0]
    out = np.zeros((n, 2))
    feas = np.zeros(n, dtype=np.bool_)
    _canary.ensure("sampled_data.project")
    _project_kernel(np.ascontiguousarray(s), np.ascontiguousarray(a), np.ascontiguousarray(b),
                    np.ascontiguousarray(mag), float(U), out, feas)
    return out, feas


def _hyp_flat(pf: FloatArray, vf: FloatArray, params: FilterParams, T: float, method: str,
              domain: LipschitzDomain, **kw: Any) -> NDArray[np.bool_]:
    a, b, _, mag = _rows_flat(pf, vf, params, T, method, domain, **kw)
    A, _ = ecbf_constraint(pf, vf, params)
    na2 = _dot(A, A)
    ok = (na2 >= params.eps) & _in_domain(pf - np.asarray(params.obstacle_center), vf, method, domain)
    if b.shape[1] == 1:
        na = _norm(a[:, 0])
        ok &= (b[:, 0] <= params.u_max * na) & np.isfinite(b[:, 0]) & np.isfinite(na)
    else:
        _, f = _project(np.zeros_like(pf), a, b, mag, params.u_max)
        ok &= f & np.all(np.isfinite(b), axis=1)
    return np.asarray(ok)


def sampled_data_feasible(
    p: ArrayLike, v: ArrayLike, params: FilterParams | None = None, *, dt: float, method: str = "exact",
    domain: LipschitzDomain | None = None,
) -> NDArray[np.bool_]:
    """Hypotheses (H2)-(H3) of :func:`sampled_data_filter` (S2, (H1), is :func:`in_second_order_set`).

    (H2): the tightened set meets the ball and ``||A||^2 >= eps``; (H3): for
    :data:`GLOBAL_METHODS`, the state lies in ``domain``.
    """
    params = resolve_params(params)
    dt = _check_dt(dt)
    method = _method(method)
    lead, (pf, vf) = broadcast_vectors(p=p, v=v)
    with np.errstate(over="ignore", invalid="ignore"):
        ok = _hyp_flat(pf, vf, params, dt, method, _resolve_domain(domain))
    return np.asarray(ok).reshape(lead)[()]


def sampled_data_constraints(
    p: ArrayLike, v: ArrayLike, params: FilterParams | None = None, *, dt: float, method: str = "exact",
    domain: LipschitzDomain | None = None,
) -> tuple[FloatArray, FloatArray]:
    r"""The tightened constraint set of ``method`` as rows :math:`a_k u \ge b_k`: ``a (..., K, 2)``, ``b (..., K)``.

    K is 1 for the half-plane methods and ``3 * ONE_STEP_PIECES`` for ``"one-step"``; the
    rounding slack of the filter (``2**-36`` of each row's magnitudes) is included, so a
    command meeting these rows in float64 meets the exact condition.
    """
    params = resolve_params(params)
    dt = _check_dt(dt)
    method = _method(method)
    lead, (pf, vf) = broadcast_vectors(p=p, v=v)
    with np.errstate(over="ignore", invalid="ignore"):
        a, b, _, _ = _rows_flat(pf, vf, params, dt, method, _resolve_domain(domain))
    k = b.shape[1]
    return a.reshape(*lead, k, 2), b.reshape(*lead, k)


def sampled_data_filter(
    p: ArrayLike, v: ArrayLike, u_nom: ArrayLike, params: FilterParams | None = None, *, dt: float,
    method: str = "exact", domain: LipschitzDomain | None = None,
) -> FloatArray:
    r"""Sampled-data-safe filter: saturate, then project onto the tightened set intersected with the ball.

    With ``functools.partial(sampled_data_filter, dt=dt, method=m)`` it has the call
    signature of :func:`cbfverify.safety_filter`.

    Algorithm: :math:`\tilde u = \mathrm{sat}(u_{nom})` (13), then the exact projection onto
    :math:`C(x_k) \cap \{\|u\| \le U\}` (:func:`sampled_data_constraints`). For a half-plane
    :math:`a u \ge b'` in closed form: the projection (14), and if that leaves the ball,
    the nearest point of the chord :math:`\{a u = b'\} \cap \{\|u\| \le U\}` (the nearest point
    lies on the line since :math:`\tilde u` is in the ball; on the line the distance is a
    convex quadratic, minimised by clamping). For ``"one-step"`` by the finite active-set
    argument (:func:`_project`). Where the set is empty: a best-effort command (for a
    half-plane :math:`U a/\|a\|`), outside the guarantee; where :math:`\|A\|^2 < \epsilon`, the
    saturated command (16).

    **Theorem E (ECBF-based methods: exact, bgp-lemma2/thm1/cor1/thm2).** Let
    (H1) :math:`x_k \in S_2` (:math:`h \ge 0`, :math:`z = \dot h + \lambda h \ge 0`),
    (H2) :math:`b + \nu \le U\|A\|` and :math:`\|A\|^2 \ge \epsilon`, (H3) for the global methods
    :math:`x_k \in D`. Then with the output held for T, :math:`h(\tau) \ge e^{-\lambda\tau}h(x_k) \ge 0`
    and :math:`z(\tau) \ge e^{-\lambda\tau}z(x_k) \ge 0` on [0, T]; so :math:`x_{k+1} \in S_2`.
    *Proof.* Under (H2) the output has :math:`\|u\| \le U` and :math:`A u \ge b + \nu`
    (half-plane projection or chord point, the chord non-empty by (H2)). :math:`\psi(0) = Au - b
    \ge \nu`, and :math:`\psi(\tau) \ge \psi(0) - \nu` by the margin's derivation (module
    docstring: for "exact" the exact expansion of :math:`\psi(\tau) - \psi(0)` along the held
    u, the :math:`\|u\|^2` term dropped, Cauchy-Schwarz on the terms linear in u, the cubic
    maximised over [0, T]; for the BGP methods their theorem with the constants above).
    So :math:`\psi = \dot z + \lambda z \ge 0` on the period, :math:`(e^{\lambda\tau}z)' \ge 0`,
    :math:`z(\tau) \ge e^{-\lambda\tau}z_0 \ge 0`, and likewise :math:`h' + \lambda h = z \ge 0`
    gives :math:`h(\tau) \ge e^{-\lambda\tau}h_0 \ge 0`. :math:`\square`

    **Theorem Z (z-margin, bgp-thm3, bgp-cor3).** Under (H1)-(H3) with the constraint
    :math:`A u \ge -c_1 - z_0/T + \nu`: :math:`z(\tau) \ge 0` and :math:`h(\tau) \ge e^{-\lambda\tau}h_0 \ge 0`
    on [0, T], so :math:`x_{k+1} \in S_2`. *Proof (z-margin).* From the expansion of z,
    dropping :math:`(\tau^3 + \lambda\tau^4/4)\|u\|^2 \ge 0` and by Cauchy-Schwarz with
    :math:`\|u\| \le U`: :math:`z(\tau) \ge z_0 + \tau(c_1 + Au) - m_2\tau^2 - m_3\tau^3`. For
    :math:`\tau \in (0, T]`, :math:`c_1 + Au \ge -z_0/T + \nu_z \ge -z_0/\tau + m_2\tau + m_3\tau^2` (as
    :math:`z_0 \ge 0` and :math:`m_2\tau + m_3\tau^2` is convex, at most its value at 0 or T), so
    :math:`z(\tau) \ge 0`; :math:`h(\tau) \ge e^{-\lambda\tau}h_0` as in Theorem E. *(bgp-thm3/cor3,
    their Theorem 3 with* :math:`\gamma = 1`*)*: :math:`z(\tau) \ge z_0 + \tau\dot z_0 - \kappa\tau^2/2`
    with :math:`\kappa \ge \max(0, \sup -\ddot z)` over the reachable set, so
    :math:`z(\tau) \ge z_0(1 - \tau/T) + \kappa\tau(T - \tau)/2 \ge 0`. :math:`\square`

    **Theorem O (one-step).** Under (H1) and (H2) (the half-planes of
    :func:`sampled_data_constraints` meet the ball; :math:`\|A\|^2 \ge \epsilon`), :math:`z \ge 0`
    and :math:`h \ge e^{-\lambda\tau}h_0 \ge 0` on [0, T]. *Proof.* The output satisfies every
    row. :math:`z(\tau; u) \ge \zeta(\tau; u)` since the dropped :math:`\|u\|^2` terms are
    non-negative for :math:`\tau, \lambda \ge 0` (no bound on u is used). On a piece,
    :math:`\zeta = \sum_i \beta_i B_{i,3}(s)` with the Bernstein basis :math:`B_{i,3} \ge 0`,
    :math:`\sum_i B_{i,3} = 1`, so :math:`\zeta \ge \min_i\beta_i \ge 0` (:math:`\beta_0` is
    :math:`z_0 \ge 0` or the previous piece's :math:`\beta_3`). :math:`\square`

    Recursive feasibility (that (H2) holds again at :math:`x_{k+1}`) is not part of these
    theorems: it is measured and reported by :func:`compare_margins` and ``cbfverify verify``
    (``sd-filter-*`` rows). In float64 the rows carry a slack of :math:`2^{-36}` of their
    magnitudes against a rounding of ~:math:`\gamma_{16}`; ``cbfverify verify`` checks the
    conclusion with :func:`cbfverify.intersample.enclose_min_h`.

    Parameters
    ----------
    p, v, u_nom
        Shape ``(..., 2)``, broadcast.
    params
        Filter parameters; Table I defaults when omitted.
    dt
        Sample period of the zero-order hold.
    method
        One of :data:`MARGINS` (or :data:`ALIASES`); ``"exact"`` by default.
    domain
        Domain of the global-constant methods.

    Returns
    -------
    ndarray, shape ``(..., 2)``
    """
    params = resolve_params(params)
    dt = _check_dt(dt)
    method = _method(method)
    lead, (pf, vf, uf) = broadcast_vectors(p=p, v=v, u_nom=u_nom)
    with np.errstate(over="ignore", invalid="ignore", divide="ignore"):
        out = _filter_flat(pf, vf, uf, params, dt, method, _resolve_domain(domain))
    return out.reshape(*lead, 2)


def _filter_flat(pf: FloatArray, vf: FloatArray, uf: FloatArray, params: FilterParams, dt: float, method: str,
                 domain: LipschitzDomain, **kw: Any) -> FloatArray:
    U = params.u_max
    s = saturate(uf, U)
    a, b, _, mag = _rows_flat(pf, vf, params, dt, method, domain, **kw)
    A, _ = ecbf_constraint(pf, vf, params)
    guarded = _dot(A, A) >= params.eps
    if b.shape[1] > 1:
        out, _ = _project(s, a, b, mag, U)
    else:
        out = _halfplane(s, a[:, 0], b[:, 0], U)
    out[~guarded] = s[~guarded]
    # States beyond the float64 range (a margin or b that overflows) are outside the
    # hypotheses; they get the saturated command rather than a non-finite output.
    bad = ~np.isfinite(out).all(axis=1)
    out[bad] = s[bad]
    return out


def _halfplane(s: FloatArray, a: FloatArray, bt: FloatArray, U: float) -> FloatArray:
    """Closed-form projection of ``s`` (in the ball) onto ``{a u >= bt} ∩ {||u|| <= U}``."""
    a2 = _dot(a, a)
    nz = a2 > 0
    safe_a2 = np.where(nz, a2, 1.0)
    mu = np.where(nz, np.maximum((bt - _dot(a, s)) / safe_a2, 0.0), 0.0)
    out = s + mu[:, None] * a
    na = np.sqrt(safe_a2)
    # Only a projected point can leave the ball: the saturated command is inside it
    # (up to rounding, which must not send it to the chord branch).
    outside = nz & (mu > 0) & (_dot(out, out) > U * U)
    feasible = bt <= U * na
    chord = outside & feasible
    if chord.any():
        an = a[chord] / na[chord, None]
        foot = (bt[chord] / na[chord])[:, None] * an
        tan = np.stack([-an[:, 1], an[:, 0]], axis=1)
        half = np.sqrt(np.maximum(U * U - _dot(foot, foot), 0.0))
        st = np.clip(_dot(tan, s[chord]), -half, half)
        out[chord] = foot + st[:, None] * tan
    worst = outside & ~feasible
    if worst.any():
        out[worst] = U * a[worst] / na[worst, None]
    return out


def _next_state(p: FloatArray, v: FloatArray, u: FloatArray, dt: float) -> tuple[FloatArray, FloatArray]:
    # The exact zero-order hold of (1), evaluated in float64.
    return p + v * dt + 0.5 * u * dt * dt, v + u * dt


@dataclass(frozen=True, slots=True)
class MarginComparison:
    """Conservatism and certification of each filter on the same states (see :func:`compare_margins`).

    ``rows``: one mapping per filter with ``method``, ``nu_mean``, ``nu_max`` (NaN for
    ``"one-step"`` and the paper's filter), ``given_up`` (fraction of S2 whose tightened
    problem is infeasible), ``intervention`` (mean of ||u - sat(u_nom)|| over S2),
    ``extra_intervention`` (the same minus the unsafe ``"none"`` filter's, state by state),
    ``extra_over_rate0`` (the same over ``"none-rate"``), ``violations`` (hypothesis states
    whose intersample minimum is certified negative, ``hi < 0``), ``uncertified``
    (``lo < 0 <= hi``), ``hypothesis_states``, ``next_not_s2`` (hypothesis states whose
    next sample is not in S2, decided exactly on the float next state) and
    ``next_infeasible`` (fraction whose next sample's tightened
    problem is infeasible: the measured failure of recursive feasibility).
    """

    dt: float
    states: int
    in_s2: int
    common: int
    rows: tuple[Mapping[str, Any], ...] = field(default_factory=tuple)

    def row(self, method: str) -> Mapping[str, Any]:
        """The row of ``method``."""
        for r in self.rows:
            if r["method"] == method:
                return r
        raise InvalidArgument(f"method={method!r} is not in this comparison")

    def markdown(self) -> str:
        """The comparison as a Markdown table."""
        head = ("| filter | margin nu: mean | max | S2 given up | mean intervention | extra over none "
                "| extra over none-rate | certified violations | not certified | next sample infeasible |\n"
                "|---|---:|---:|---:|---:|---:|---:|---:|---:|---:|\n")
        lines = [f"| {r['method']} | {r['nu_mean']:.4g} | {r['nu_max']:.4g} | {r['given_up']:.3%} "
                 f"| {r['intervention']:.4g} | {r['extra_intervention']:+.4g} | {r['extra_over_rate0']:+.3g} "
                 f"| {r['violations']} "
                 f"| {r['uncertified']} | {r['next_infeasible']:.3%} |" for r in self.rows]
        return head + "\n".join(lines) + "\n"


def compare_margins(
    p: ArrayLike, v: ArrayLike, u_nom: ArrayLike, params: FilterParams | None = None, *, dt: float,
    domain: LipschitzDomain | None = None, methods: tuple[str, ...] | None = None,
) -> MarginComparison:
    r"""Compare the paper's filter and every method on the same states (the fair table).

    (H1) is decided exactly (:func:`in_second_order_set` with ``exact=True``). Every
    statistic but the certification is over the same states, all of S2: the mean
    intervention includes the states a filter gives up (there it applies its best-effort
    command, outside its guarantee; ``given_up`` says how often). ``common`` counts the
    states where every filter's hypotheses hold. Certification uses :func:`cbfverify.intersample.enclose_min_h` on
    each filter's own hypothesis states.
    """
    from cbfverify.feasibility import is_feasible
    from cbfverify.filters import safety_filter
    from cbfverify.intersample import enclose_min_h

    params = resolve_params(params)
    dt = _check_dt(dt)
    domain = _resolve_domain(domain)
    methods = tuple(_method(m) for m in (methods or MARGINS))
    methods = (*methods, *(m for m in UNSAFE if m not in methods))
    lead, (pf, vf, uf) = broadcast_vectors(p=p, v=v, u_nom=u_nom)
    s2 = in_second_order_set(pf, vf, params, exact=True)
    sat = saturate(uf, params.u_max)
    names = ("paper", *methods)
    feas: dict[str, NDArray[np.bool_]] = {"paper": np.asarray(is_feasible(pf, vf, params))}
    outs: dict[str, FloatArray] = {"paper": safety_filter(pf, vf, uf, params)}
    nus: dict[str, FloatArray] = {"paper": np.full(pf.shape[0], np.nan)}
    for m in methods:
        feas[m] = sampled_data_feasible(pf, vf, params, dt=dt, method=m, domain=domain)
        outs[m] = sampled_data_filter(pf, vf, uf, params, dt=dt, method=m, domain=domain)
        nus[m] = (np.full(pf.shape[0], np.nan) if m == "one-step"
                  else sampled_data_margin(pf, vf, params, dt=dt, method=m, domain=domain))
    common = s2 & np.logical_and.reduce([feas[m] for m in names])
    dist = {m: np.linalg.norm(outs[m] - sat, axis=1) for m in names}
    rows: list[Mapping[str, Any]] = []
    for m in names:
        hyp = s2 & feas[m]
        lo, hi = enclose_min_h(pf[hyp], vf[hyp], outs[m][hyp], dt, params)
        p1, v1 = _next_state(pf[hyp], vf[hyp], outs[m][hyp], dt)
        nxt_s2 = in_second_order_set(p1, v1, params, exact=True)
        nxt_feas = (np.asarray(is_feasible(p1, v1, params)) if m == "paper" else
                                sampled_data_feasible(p1, v1, params, dt=dt, method=m, domain=domain))
        nuv = nus[m][s2]
        nk = int(hyp.sum())
        rows.append({
            "method": m,
            "nu_mean": float(np.mean(nuv)) if nuv.size else float("nan"),
            "nu_max": float(np.max(nuv)) if nuv.size else float("nan"),
            "given_up": float((s2 & ~feas[m]).sum() / max(int(s2.sum()), 1)),
            "intervention": float(dist[m][s2].mean()) if s2.any() else float("nan"),
            "extra_intervention": float((dist[m][s2] - dist["none"][s2]).mean()) if s2.any() else float("nan"),
            "extra_over_rate0": (float((dist[m][s2] - dist["none-rate"][s2]).mean()) if s2.any()
                                 else float("nan")),
            "violations": int((hi < 0).sum()),
            "uncertified": int(((lo < 0) & (hi >= 0)).sum()),
            "hypothesis_states": nk,
            "next_not_s2": int((~nxt_s2).sum()),
            "next_infeasible": float((~nxt_feas).sum() / max(nk, 1)),
        })
    return MarginComparison(dt=dt, states=int(pf.shape[0]), in_s2=int(s2.sum()), common=int(common.sum()),
                            rows=tuple(rows))


# ---- several obstacles (issue 18, item 5) -------------------------------------------------------


def _obstacle_params(obstacles: Any, params: FilterParams) -> list[FilterParams]:
    import dataclasses

    from cbfverify.multi import obstacle_list

    # Validated as cbfverify.multi takes them (one Obstacle, or a sequence; its error classes).
    return [dataclasses.replace(params, obstacle_center=o.center, obstacle_radius=o.radius)
            for o in obstacle_list(obstacles)]


def _multi_rows(pf: FloatArray, vf: FloatArray, prms: list[FilterParams], T: float, method: str,
                domain: LipschitzDomain, **kw: Any) -> tuple[FloatArray, FloatArray, FloatArray, NDArray[np.bool_]]:
    # Every obstacle's rows side by side; an obstacle whose ||A||^2 < eps (the robot at its
    # centre, outside S2) is dropped, as the safeguard (16) does per obstacle in cbfverify.multi.
    aa, bb, mm, guard = [], [], [], []
    for prm in prms:
        a, b, _, mag = _rows_flat(pf, vf, prm, T, method, domain, **kw)
        A, _ = ecbf_constraint(pf, vf, prm)
        g = (_dot(A, A) >= prm.eps) & _in_domain(pf - np.asarray(prm.obstacle_center), vf, method, domain)
        a = np.where(g[:, None, None], a, 0.0)
        b = np.where(g[:, None], b, -_BIG_ROW)
        mag = np.where(g[:, None], mag, 1.0)
        aa.append(a)
        bb.append(b)
        mm.append(mag)
        guard.append(g)
    return (np.concatenate(aa, axis=1), np.concatenate(bb, axis=1), np.concatenate(mm, axis=1),
            np.logical_and.reduce(guard))


#: The right-hand side of a dropped row: always met (its normal is 0).
_BIG_ROW = 1e300


def multi_in_second_order_set(p: ArrayLike, v: ArrayLike, obstacles: Any, params: FilterParams | None = None, *,
                              exact: bool = True) -> NDArray[np.bool_]:
    """Membership of the intersection of every obstacle's S2 (decided exactly by default)."""
    params = resolve_params(params)
    prms = _obstacle_params(obstacles, params)
    return np.logical_and.reduce([in_second_order_set(p, v, prm, exact=exact) for prm in prms])


def multi_sampled_data_feasible(
    p: ArrayLike, v: ArrayLike, obstacles: Any, params: FilterParams | None = None, *, dt: float,
    method: str = "one-step", domain: LipschitzDomain | None = None,
) -> NDArray[np.bool_]:
    """(H2) for several obstacles: every obstacle's tightened rows and the ball have a common point.

    Also requires ``||A_k||^2 >= eps`` for every obstacle (and, for :data:`GLOBAL_METHODS`,
    the state in ``domain`` relative to every obstacle).
    """
    params = resolve_params(params)
    dt = _check_dt(dt)
    method = _method(method)
    prms = _obstacle_params(obstacles, params)
    lead, (pf, vf) = broadcast_vectors(p=p, v=v)
    with np.errstate(over="ignore", invalid="ignore"):
        a, b, mag, guard = _multi_rows(pf, vf, prms, dt, method, _resolve_domain(domain))
        _, f = _project(np.zeros_like(pf), a, b, mag, params.u_max)
        ok = f & guard & np.all(np.isfinite(b), axis=1)
    return np.asarray(ok).reshape(lead)[()]


def multi_sampled_data_filter(
    p: ArrayLike, v: ArrayLike, u_nom: ArrayLike, obstacles: Any, params: FilterParams | None = None, *,
    dt: float, method: str = "one-step", domain: LipschitzDomain | None = None, endpoint_only: bool = False,
) -> FloatArray:
    r"""The sampled-data filter for several obstacles: every obstacle's certificate at once.

    Saturate (13), then project exactly (finite active set, :func:`_project`) onto the
    intersection of every obstacle's tightened rows (:func:`sampled_data_constraints`, with
    ``params``' lam, u_max and eps and the obstacle's centre and radius) and the ball
    :math:`\|u\| \le U`. ``obstacles``: a sequence of :class:`cbfverify.multi.Obstacle`.

    **Theorem M.** If at a sample the state is in every obstacle's S2 (H1) and the joint
    problem is feasible (H2, :func:`multi_sampled_data_feasible`), then with the output
    held for T, :math:`h_k(\tau) \ge e^{-\lambda\tau}h_k(x_k) \ge 0` on [0, T] for every obstacle k,
    and the next sample is in every obstacle's S2. *Proof.* The output satisfies every
    obstacle's rows and :math:`\|u\| \le U`; each obstacle's theorem (E, Z or O of
    :func:`sampled_data_filter`) uses only its own rows, its own S2 and the bound on u.
    :math:`\square` Recursive feasibility is not claimed: two obstacles close together can
    leave no admissible input (measured by ``cbfverify verify``'s ``sd-multi`` row).
    Where the joint problem is infeasible the output is a best effort outside the
    guarantee (the candidate with the largest smallest relative residual). ``endpoint_only``
    is False but in the refutation check of ``verify``'s ``sd-multi`` row and its tests: the
    one-step margin at the hold's endpoint only, a deliberately unsound certificate.

    The default ``method`` is ``"one-step"``, not :func:`sampled_data_filter`'s ``"exact"``: with
    several obstacles the exact method's one row per obstacle left the robot short of its goal
    more often in the ``sd-multi`` closed loops (docs/sampled_data.md, "Several obstacles"), so a
    list of one obstacle here is not :func:`sampled_data_filter`'s default; pass
    ``method="exact"`` for that.
    """
    params = resolve_params(params)
    dt = _check_dt(dt)
    method = _method(method)
    prms = _obstacle_params(obstacles, params)
    lead, (pf, vf, uf) = broadcast_vectors(p=p, v=v, u_nom=u_nom)
    with np.errstate(over="ignore", invalid="ignore", divide="ignore"):
        s = saturate(uf, params.u_max)
        a, b, mag, _ = _multi_rows(pf, vf, prms, dt, method, _resolve_domain(domain),
                                   endpoint_only=bool(endpoint_only))
        out, _ = _project(s, a, b, mag, params.u_max)
        bad = ~np.isfinite(out).all(axis=1)
        out[bad] = s[bad]
    return out.reshape(*lead, 2)
