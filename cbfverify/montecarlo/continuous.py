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
from cbfverify.montecarlo.protocol import Protocol

__all__ = ["CONTINUOUS_BAND", "ContinuousRun", "IVP_OPTIONS", "simulate_continuous"]


#: solve_ivp tolerances of the continuous-time reference: DOP853 (8th order), rtol 1e-10 and
#: atol 1e-12 on states of size <= 10 give a global error far below the 1e-6 band within which
#: a grazing contact is reported as ``near``; max_step 0.05 s keeps the event function h from
#: skipping a dip shorter than a step (a dip through the unit disc at speeds <= ~5 lasts > 0.05 s
#: unless it is shallower than the band).
IVP_OPTIONS: dict[str, float] = {"rtol": 1e-10, "atol": 1e-12, "max_step": 0.05}
#: |min h| below this is a grazing contact the continuous-time verdict does not decide (see IVP_OPTIONS).
CONTINUOUS_BAND = 1e-6


@dataclass(frozen=True, slots=True)
class ContinuousRun:
    """The closed loop with the controller applied continuously in time (Theorem IV.1's setting)."""

    collided: bool
    min_h: float
    t_min: float
    t_collision: float | None
    near: bool
    nfev: int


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
    return ContinuousRun(collided, mh, float(sol.t[j]), t_col, near, int(sol.nfev))
