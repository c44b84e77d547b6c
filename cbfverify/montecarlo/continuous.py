"""The continuous-time counterpart of the closed loop (Theorem IV.1's setting), by ``solve_ivp``."""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any

import numpy as np
from numpy.typing import NDArray
from scipy.integrate import solve_ivp

from cbfverify.errors import InvalidArgument, SolverError
from cbfverify.montecarlo.kernels import _filter_one
from cbfverify.montecarlo.limits import IVP_MAX_STEP
from cbfverify.montecarlo.protocol import Protocol

__all__ = ["CONTINUOUS_BAND", "ContinuousRun", "IVP_OPTIONS", "h_rounding_bound", "simulate_continuous"]


#: solve_ivp tolerances of the continuous-time reference: DOP853 (8th order), rtol 1e-10 and
#: atol 1e-12 on states of size <= 10 give a global error far below the 1e-6 band within which
#: a grazing contact is reported as ``near``; max_step 0.05 s keeps the event function h from
#: skipping a dip shorter than a step (a dip through the unit disc at speeds <= ~5 lasts > 0.05 s
#: unless it is shallower than the band).
IVP_OPTIONS: dict[str, float] = {"rtol": 1e-10, "atol": 1e-12, "max_step": IVP_MAX_STEP}
#: |min h| below this is a grazing contact the continuous-time verdict does not decide (see IVP_OPTIONS).
CONTINUOUS_BAND = 1e-6


#: Unit roundoff of float64, 2^-53.
_U = 2.0 ** -53


def h_rounding_bound(dx2_plus_dy2: float, r: float) -> float:
    r"""A rigorous bound on the rounding error of ``h = (x - ox)**2 + (y - oy)**2 - r*r`` in float64.

    For float inputs x, ox, ..., each difference, square, the sum and the final subtraction are
    one correctly rounded operation each (numpy's ``**2`` is a multiply), so the computed value is
    :math:`h + \theta_5 (d_x^2 + d_y^2) + \theta_2 r^2` with :math:`|\theta_k| \le \gamma_k = k u / (1 - k u)`
    (Higham, Lemma 3.1), whence :math:`|\tilde h - h| \le \gamma_5 (d_x^2 + d_y^2 + r^2)`. Evaluated
    from the *computed* squares (within :math:`\gamma_3` of the exact ones) and rounded once more,
    :math:`\gamma_{10}` covers both (the factor 2 over :math:`\gamma_5` is the slack, not a tolerance).
    A computed h of magnitude below this bound does not have a decided sign at that state.
    """
    return 10.0 * _U / (1.0 - 10.0 * _U) * (float(dx2_plus_dy2) + r * r)


@dataclass(frozen=True, slots=True)
class ContinuousRun:
    """The closed loop with the controller applied continuously in time (Theorem IV.1's setting).

    ``h_rounding``: :func:`h_rounding_bound` at the state of ``min_h``; a collision no deeper than it
    (``-h_rounding <= min_h``) is a graze float64 does not decide at the solver's own state.
    """

    collided: bool
    min_h: float
    t_min: float
    t_collision: float | None
    near: bool
    nfev: int
    h_rounding: float = 0.0

    @property
    def rounding_graze(self) -> bool:
        """Collided, but no deeper than the rounding of h itself (:func:`h_rounding_bound`)."""
        return self.collided and self.min_h >= -self.h_rounding


def simulate_continuous(p0: Any, v0: Any, goal: Any, protocol: Protocol, *,
                        controller: str = "filter") -> ContinuousRun:
    r"""Integrate :math:`\dot p = v,\ \dot v = u(x)` with ``scipy.integrate.solve_ivp`` over the horizon.

    ``controller``: ``"filter"`` (saturate-then-project, clipped if the protocol clips) or
    ``"nominal"`` (saturated PD). The event ``h = 0`` (falling) marks a collision; the run continues
    through it so that the depth is known.
    Tolerances: :data:`IVP_OPTIONS`.
    """
    if controller not in ("filter", "nominal"):
        raise InvalidArgument(f"controller={controller!r} must be 'filter' or 'nominal'")
    prm = protocol.params
    ox, oy = prm.obstacle_center
    r = prm.obstacle_radius
    lam, umax, eps = prm.lam, prm.u_max, prm.eps
    g = np.asarray(goal, dtype=np.float64)
    kp, kd, clip = protocol.kp, protocol.kd, protocol.clip
    use_filter = controller == "filter"

    def rhs(_t: float, x: NDArray[np.float64]) -> list[float]:
        px, py, vx, vy = float(x[0]), float(x[1]), float(x[2]), float(x[3])
        unx = -kp * (px - g[0]) - kd * vx
        uny = -kp * (py - g[1]) - kd * vy
        if use_filter:
            ux, uy, _ = _filter_one(px, py, vx, vy, unx, uny, lam, umax, ox, oy, r, eps)
        else:
            nn = math.hypot(unx, uny)
            s = umax / nn if nn > umax else 1.0
            ux, uy = unx * s, uny * s
        if clip:
            nu = math.hypot(ux, uy)
            if nu > umax:
                ux, uy = ux * umax / nu, uy * umax / nu
        return [vx, vy, ux, uy]

    def hit(_t: float, x: NDArray[np.float64]) -> float:
        return float((x[0] - ox) ** 2 + (x[1] - oy) ** 2 - r * r)

    # Not terminal: the run continues through a collision so that its depth is known
    # (a crossing deeper than the band is decided; a shallower one is a grazing contact).
    hit.terminal = False  # type: ignore[attr-defined]
    hit.direction = -1  # type: ignore[attr-defined]
    x0 = np.array([*np.asarray(p0, float), *np.asarray(v0, float)])
    try:
        sol = solve_ivp(rhs, (0.0, protocol.horizon), x0, method="DOP853", events=hit, **IVP_OPTIONS)
    except Exception as err:  # scipy raises plain ValueError/RuntimeError
        raise SolverError(f"solve_ivp failed on the continuous-time closed loop from p0={p0!r}: {err}") from err
    if sol.status < 0:
        raise SolverError(f"solve_ivp failed on the continuous-time closed loop from p0={p0!r}: {sol.message}")
    hs = (sol.y[0] - ox) ** 2 + (sol.y[1] - oy) ** 2 - r * r
    j = int(np.argmin(hs))
    t_col = float(sol.t_events[0][0]) if sol.t_events[0].size else (0.0 if hs[0] < 0 else None)
    collided = t_col is not None
    mh = float(hs[j])
    near = abs(mh) < CONTINUOUS_BAND
    d2 = float((sol.y[0, j] - ox) ** 2 + (sol.y[1, j] - oy) ** 2)
    return ContinuousRun(collided, mh, float(sol.t[j]), t_col, near, int(sol.nfev), h_rounding_bound(d2, r))
