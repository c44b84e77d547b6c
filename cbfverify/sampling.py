"""State generators shared by every check: plain numpy samplers, one per stratum.

A *stratum* is a region of state space where bugs and rounding concentrate. Every
sampler is deterministic given its ``numpy.random.Generator``. The matching
hypothesis strategies are in :mod:`cbfverify.strategies`.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

from cbfverify.errors import InvalidArgument
from cbfverify.params import FilterParams, resolve_params

__all__ = [
    "DYADIC_LIMITS",
    "DYADIC_STEPS",
    "STRATA",
    "STRATUM_DOCS",
    "StateBatch",
    "aligned_transform",
    "feasibility_boundary_transform",
    "sample",
    "sample_all",
]


@dataclass(frozen=True, slots=True)
class StateBatch:
    """``n`` states of one stratum: positions, velocities, nominal commands and PD goals, each ``(n, 2)``."""

    stratum: str
    p: NDArray[np.float64]
    v: NDArray[np.float64]
    u_nom: NDArray[np.float64]
    goal: NDArray[np.float64]

    def __post_init__(self) -> None:
        n = self.p.shape[0]
        for name in ("p", "v", "u_nom", "goal"):
            a = getattr(self, name)
            if a.shape != (n, 2):
                raise InvalidArgument(f"{name} has shape {a.shape}, expected ({n}, 2)")

    def __len__(self) -> int:
        return int(self.p.shape[0])

    def stacked(self) -> NDArray[np.float64]:
        """``(n, 8)`` array of ``px py vx vy ux uy gx gy``."""
        return np.hstack([self.p, self.v, self.u_nom, self.goal])


def _unit(rng: np.random.Generator, n: int) -> NDArray[np.float64]:
    th = rng.uniform(0.0, 2.0 * np.pi, n)
    return np.stack([np.cos(th), np.sin(th)], axis=1)


def _delta(rng: np.random.Generator, n: int) -> NDArray[np.float64]:
    # Signed relative offsets spread log-uniformly from 1e-15 to 1e-1: both sides
    # of a boundary, from a few ulps to far.
    return rng.choice([-1.0, 1.0], n) * 10.0 ** rng.uniform(-15, -1, n)


def _box(rng: np.random.Generator, n: int, s: float) -> NDArray[np.float64]:
    return rng.uniform(-s, s, (n, 2))


def _logmag(rng: np.random.Generator, n: int, lo: float, hi: float) -> NDArray[np.float64]:
    return rng.choice([-1.0, 1.0], (n, 2)) * 10.0 ** rng.uniform(lo, hi, (n, 2))


Sampler = Callable[[np.random.Generator, int, FilterParams], tuple[NDArray[np.float64], ...]]


def _s_box(rng: np.random.Generator, n: int, prm: FilterParams) -> tuple[NDArray[np.float64], ...]:
    o = np.asarray(prm.obstacle_center)
    return o + _box(rng, n, 6.0), _box(rng, n, 3.0), _box(rng, n, 6.0)


def _s_safe_boundary(rng: np.random.Generator, n: int, prm: FilterParams) -> tuple[NDArray[np.float64], ...]:
    o = np.asarray(prm.obstacle_center)
    d = _unit(rng, n) * (prm.obstacle_radius * (1 + _delta(rng, n)))[:, None]
    return o + d, _box(rng, n, 3.0), _box(rng, n, 6.0)


def _s_safeguard(rng: np.random.Generator, n: int, prm: FilterParams) -> tuple[NDArray[np.float64], ...]:
    # ||A||^2 = 4 |d|^2 = eps (1 + delta)^2: both sides of the safeguard threshold (16).
    o = np.asarray(prm.obstacle_center)
    d = _unit(rng, n) * (np.sqrt(prm.eps) / 2 * (1 + _delta(rng, n)))[:, None]
    return o + d, _box(rng, n, 3.0), _box(rng, n, 6.0)


def _s_centre(rng: np.random.Generator, n: int, prm: FilterParams) -> tuple[NDArray[np.float64], ...]:
    o = np.asarray(prm.obstacle_center)
    return np.tile(o, (n, 1)), _box(rng, n, 3.0), _box(rng, n, 6.0)


def _s_saturation(rng: np.random.Generator, n: int, prm: FilterParams) -> tuple[NDArray[np.float64], ...]:
    o = np.asarray(prm.obstacle_center)
    u = _unit(rng, n) * (prm.u_max * (1 + _delta(rng, n)))[:, None]
    return o + _box(rng, n, 4.0), _box(rng, n, 3.0), u


def _s_activation(rng: np.random.Generator, n: int, prm: FilterParams) -> tuple[NDArray[np.float64], ...]:
    # u on the line A u = b (scaled by 1 + delta) and inside the ball, so that
    # saturation leaves it there: the projection's max(0, .) switches here.
    from cbfverify.model import ecbf_constraint

    o = np.asarray(prm.obstacle_center)
    r = prm.obstacle_radius
    p = o + _unit(rng, n) * rng.uniform(r, 3 * r, n)[:, None]
    v = _box(rng, n, 1.0)
    a, b = ecbf_constraint(p, v, prm)
    a2 = np.einsum("ij,ij->i", a, a)
    foot = (b * (1 + _delta(rng, n)) / a2)[:, None] * a
    perp = np.stack([-a[:, 1], a[:, 0]], axis=1) / np.sqrt(a2)[:, None] * rng.uniform(-0.5, 0.5, n)[:, None]
    return p, v, foot + perp


def _s_huge(rng: np.random.Generator, n: int, prm: FilterParams) -> tuple[NDArray[np.float64], ...]:
    return _logmag(rng, n, 100, 307), _logmag(rng, n, 100, 307), _logmag(rng, n, 100, 307)


def _s_tiny(rng: np.random.Generator, n: int, prm: FilterParams) -> tuple[NDArray[np.float64], ...]:
    return _logmag(rng, n, -320, -150), _logmag(rng, n, -320, -150), _logmag(rng, n, -320, -150)


def _s_zeros(rng: np.random.Generator, n: int, prm: FilterParams) -> tuple[NDArray[np.float64], ...]:
    z = np.hstack([_box(rng, n, 3.0), _box(rng, n, 3.0), _box(rng, n, 3.0)])
    z[rng.random((n, 6)) < 0.4] = 0.0
    return z[:, 0:2], z[:, 2:4], z[:, 4:6]


# ---- strata added for the verification sweeps (issue 5); appended at the end of STRATA ----------
#
# Each new stratum is a *deterministic transform* of a few uniform variates, written once here
# and shared with the hypothesis strategies of :mod:`cbfverify.strategies`, which draw the
# same variates with hypothesis (so that they shrink) and call the same transform.


def feasibility_boundary_transform(
    rho: NDArray[np.float64], theta: NDArray[np.float64], phi: NDArray[np.float64],
    delta: NDArray[np.float64], root: NDArray[np.float64], prm: FilterParams,
) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
    r"""Offsets ``d = p - p_o`` and velocities with :math:`b = U_{\max}\|A\|(1 + \delta)`, test (18).

    ``d = rho (cos theta, sin theta)`` and ``v = s (cos phi, sin phi)``; along the
    direction ``w`` the right-hand side (12) is the concave quadratic
    :math:`b(s) = -(2 s^2 + 4\lambda (d^\top w) s + \lambda^2 h)`, and ``s`` is the root
    (``root >= 0.5``: the larger one) of :math:`b(s) = 2 U_{\max}\rho (1 + \delta)`.
    Where that level is out of reach along ``w``, ``w`` is replaced by :math:`-d/\rho`
    (the direction of largest ``b``), and where it is still out of reach ``rho`` is moved
    out by :math:`\rho_0 = 4U_{\max}/\lambda^2 + r_o`, beyond which the level is always
    reached for :math:`|\delta| \le 1` (there :math:`\max_s b = \lambda^2(\rho^2 + r_o^2)
    \ge 4 U_{\max}\rho`).
    """
    # numpy scalars: a square beyond float64 (lam = 1e155, a radius of 1e155) is inf, as in the
    # arrays below, not Python's OverflowError; sample() replaces the non-finite rows.
    lam, umax, r = np.float64(prm.lam), np.float64(prm.u_max), np.float64(prm.obstacle_radius)
    rho = np.asarray(rho, dtype=np.float64)
    theta = np.asarray(theta, dtype=np.float64)
    phi = np.asarray(phi, dtype=np.float64)
    delta = np.asarray(delta, dtype=np.float64)
    root = np.asarray(root, dtype=np.float64)
    ut = np.stack([np.cos(theta), np.sin(theta)], axis=-1)
    w = np.stack([np.cos(phi), np.sin(phi)], axis=-1)

    def disc(rho_: NDArray[np.float64], c: NDArray[np.float64]) -> NDArray[np.float64]:
        target = 2.0 * umax * rho_ * (1.0 + delta)
        return 16.0 * lam**2 * c**2 - 8.0 * (lam**2 * (rho_**2 - r**2) + target)

    c = rho * np.einsum("...i,...i->...", ut, w)
    bad = disc(rho, c) < 0
    w = np.where(bad[..., None], -ut, w)
    c = np.where(bad, -rho, c)
    still = disc(rho, c) < 0
    rho = np.where(still, rho + 4.0 * umax / lam**2 + r, rho)
    c = np.where(still, -rho, c)
    sq = np.sqrt(np.maximum(disc(rho, c), 0.0))
    s = (-4.0 * lam * c + np.where(root >= 0.5, sq, -sq)) / 4.0
    return rho[..., None] * ut, s[..., None] * w


def aligned_transform(
    rho: NDArray[np.float64], theta: NDArray[np.float64], speed: NDArray[np.float64], sign: float,
) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
    r"""Offsets ``d`` and velocities ``v = sign * speed * d/|d|``: aligned (+1) or anti-aligned (-1) with ``p - p_o``.

    On this set :math:`d^\top v = \pm\|d\|\|v\|`, the extremes of the cross term of
    (12): anti-aligned velocities (approaching the obstacle head-on) give the largest ``b``.
    """
    ut = np.stack([np.cos(theta), np.sin(theta)], axis=-1)
    return np.asarray(rho)[..., None] * ut, (sign * np.asarray(speed))[..., None] * ut


def _log_radius(rng: np.random.Generator, n: int, r: float) -> NDArray[np.float64]:
    # Offsets from r/100 to 10 r, log-uniform: inside, on and outside the obstacle.
    return r * 10.0 ** rng.uniform(-2.0, 1.0, n)


def _s_feasibility(rng: np.random.Generator, n: int, prm: FilterParams) -> tuple[NDArray[np.float64], ...]:
    o = np.asarray(prm.obstacle_center)
    rho = prm.obstacle_radius * 10.0 ** rng.uniform(-1.0, 1.0, n)
    theta = rng.uniform(0.0, 2.0 * np.pi, n)
    phi = rng.uniform(0.0, 2.0 * np.pi, n)
    delta = _delta(rng, n)
    root = rng.random(n)
    d, v = feasibility_boundary_transform(rho, theta, phi, delta, root, prm)
    return o + d, v, _box(rng, n, 6.0)


def _s_aligned(rng: np.random.Generator, n: int, prm: FilterParams) -> tuple[NDArray[np.float64], ...]:
    o = np.asarray(prm.obstacle_center)
    d, v = aligned_transform(_log_radius(rng, n, prm.obstacle_radius), rng.uniform(0.0, 2.0 * np.pi, n),
                             rng.uniform(0.0, 3.0, n), 1.0)
    return o + d, v, _box(rng, n, 6.0)


def _s_anti_aligned(rng: np.random.Generator, n: int, prm: FilterParams) -> tuple[NDArray[np.float64], ...]:
    o = np.asarray(prm.obstacle_center)
    d, v = aligned_transform(_log_radius(rng, n, prm.obstacle_radius), rng.uniform(0.0, 2.0 * np.pi, n),
                             rng.uniform(0.0, 3.0, n), -1.0)
    return o + d, v, _box(rng, n, 6.0)


#: Denominators of the dyadic stratum: offsets and velocities are multiples of 1/16, commands of 1/8.
DYADIC_STEPS: tuple[float, float, float] = (1.0 / 16.0, 1.0 / 16.0, 1.0 / 8.0)
#: Largest numerators of the dyadic stratum (|d| <= 6, |v| <= 3, |u_nom| <= 6 per component).
DYADIC_LIMITS: tuple[int, int, int] = (96, 48, 48)


def _s_dyadic(rng: np.random.Generator, n: int, prm: FilterParams) -> tuple[NDArray[np.float64], ...]:
    # Numerators of at most 7 bits over a power of two: with Table I's dyadic parameters every
    # intermediate of (11)-(12) and of A u - b is exact in float64 (products of <= 14 bits, sums
    # of a few more), so ties such as b == U_max ||A|| or A u == b really occur and exact
    # re-checks (Fraction) see the same numbers as the float code. One offset component in
    # four is zero, so that ||A|| is rational and (18) can hold with equality.
    o = np.asarray(prm.obstacle_center)
    (sd, sv, su), (ld, lv, lu) = DYADIC_STEPS, DYADIC_LIMITS
    d = rng.integers(-ld, ld + 1, (n, 2)) * sd
    d[rng.random((n, 2)) < 0.25] = 0.0
    v = rng.integers(-lv, lv + 1, (n, 2)) * sv
    u = rng.integers(-lu, lu + 1, (n, 2)) * su
    return o + d, v.astype(np.float64), u.astype(np.float64)


_SAMPLERS: dict[str, Sampler] = {
    "box": _s_box,
    "safe-boundary": _s_safe_boundary,
    "safeguard-threshold": _s_safeguard,
    "centre": _s_centre,
    "saturation-boundary": _s_saturation,
    "activation-boundary": _s_activation,
    "huge": _s_huge,
    "tiny": _s_tiny,
    "zeros": _s_zeros,
    # Appended for issue 5 (the order only grows at the end: seeds of existing strata are unchanged).
    "feasibility-boundary": _s_feasibility,
    "aligned": _s_aligned,
    "anti-aligned": _s_anti_aligned,
    "dyadic": _s_dyadic,
}

#: Names of the strata, in a fixed order.
STRATA: tuple[str, ...] = tuple(_SAMPLERS)

#: One line per stratum: the region it samples (reported next to per-stratum counts).
STRATUM_DOCS: dict[str, str] = {
    "box": "uniform box: p - p_o in [-6, 6]^2, v in [-3, 3]^2, u_nom in [-6, 6]^2",
    "safe-boundary": "near the safe-set boundary h = 0: |p - p_o| = r_o (1 + delta), |delta| in [1e-15, 1e-1]",
    "safeguard-threshold": "near the centre, ||A||^2 = eps (1 + delta)^2 on both sides of the safeguard (16)",
    "centre": "exactly at the obstacle centre (A = 0)",
    "saturation-boundary": "||u_nom|| = U_max (1 + delta): both sides of the saturation (13)",
    "activation-boundary": "saturated command on the line A u = b (1 + delta): the max(0, .) of (14) switches",
    "huge": "every component of magnitude 1e100 to 1e307",
    "tiny": "every component of magnitude 1e-320 to 1e-150 (subnormal to tiny normal)",
    "zeros": "box states with 40% of the components exactly zero",
    "feasibility-boundary": "b = U_max ||A|| (1 + delta): both sides of the feasibility test (18)",
    "aligned": "v parallel to p - p_o (moving away), |p - p_o| in [r/100, 10 r]",
    "anti-aligned": "v antiparallel to p - p_o (head-on approach), |p - p_o| in [r/100, 10 r]",
    "dyadic": "dyadic rationals with <= 7-bit numerators (p - p_o, v in 1/16 Z, u_nom in 1/8 Z): exact arithmetic",
}


def sample(stratum: str, n: int, rng: np.random.Generator, params: FilterParams | None = None) -> StateBatch:
    """``n`` states of ``stratum`` (one of :data:`STRATA`); goals are uniform in ``[-6, 6]^2``."""
    if stratum not in _SAMPLERS:
        raise InvalidArgument(f"stratum={stratum!r} must be one of {STRATA}")
    if isinstance(n, bool) or not isinstance(n, (int, np.integer)) or n < 0:
        raise InvalidArgument(f"n={n!r} must be a non-negative integer")
    params = resolve_params(params)
    # A stratum's construction can overflow for extreme parameters (e.g. lam = 1e5 with
    # u_max = 1e200 in the feasibility-boundary formula); every state handed out is
    # finite all the same: non-finite rows are replaced by the box stratum's draws.
    with np.errstate(over="ignore", invalid="ignore", divide="ignore"):
        p, v, u = (np.asarray(a, dtype=np.float64) for a in _SAMPLERS[stratum](rng, int(n), params))
    bad = ~(np.isfinite(p).all(axis=1) & np.isfinite(v).all(axis=1) & np.isfinite(u).all(axis=1))
    if bad.any():
        # Copied only here: the samplers' arrays may be views of one another.
        p, v, u = p.copy(), v.copy(), u.copy()
        p[bad], v[bad], u[bad] = _s_box(rng, int(bad.sum()), params)
    goal = _box(rng, int(n), 6.0)
    return StateBatch(stratum, np.ascontiguousarray(p), np.ascontiguousarray(v), np.ascontiguousarray(u), goal)


def sample_all(n: int, rng: np.random.Generator, params: FilterParams | None = None) -> dict[str, StateBatch]:
    """``n`` states of every stratum, drawn in the order of :data:`STRATA`."""
    return {s: sample(s, n, rng, params) for s in STRATA}
