r"""The range of parameters over which the single-obstacle closed-loop simulation means something.

The reference filter is exact at any magnitude; the closed-loop simulation is not: it forms
products of the parameters and the state in float64, and the attribution's continuous-time
reference integrates a system whose stiffness grows with :math:`\lambda`. Two checks run before
any work (:func:`check_protocol`, called by :func:`cbfverify.montecarlo.study.run_study`), each
refusing with an :class:`~cbfverify.errors.InvalidArgument` that names the parameter (exit 2):

* **magnitudes** (:func:`start_magnitude`): at every start of the boxes with every goal, the
  quantities the first step forms, :math:`2 |v|^2`, :math:`\lambda^2 h`, :math:`4 \lambda |d| |v|`
  (the terms of the ECBF half-space's ``b``, eqs. (11)-(12)), :math:`|d|^2 + r^2` (h) and
  :math:`k_p |p - p_g| + k_d |v|` (the nominal command (6)), are at most :data:`MAGNITUDE_LIMIT`
  = :math:`\text{DBL\_MAX}^{1/4} / 2^{8}` (~4.5e74): an intervention is at most of that size,
  and the statistics take it to the fourth power (Welch-Satterthwaite's degrees of freedom square
  a variance), :math:`4 M^4 \le \text{DBL\_MAX} / 2^{30}`,
  room for sums over :data:`~cbfverify.montecarlo.protocol.MAX_TRIALS` (< 2^30) trials;
* **the continuous-time reference's cost** (:func:`continuous_cost`, with the attribution only): in
  the stiff regime the explicit DOP853 of :mod:`~cbfverify.montecarlo.continuous` is limited by
  stability, not accuracy. Where the ECBF constraint is active the closed loop holds
  :math:`(d/dt + \lambda)^2 h = 0`, a double pole at :math:`-\lambda`; DOP853's stability interval on
  the negative real axis ends near -6 and its step-size controller settles below it (about 4.4
  measured at :math:`\lambda = 1000`), so a step is at most :math:`\rho / \lambda` with
  :data:`STIFF_RHO` = 4, and each of its 12 stages is one evaluation. Over the horizon T at most
  :math:`12 (T / \text{max\_step} + \lambda T / \rho)` evaluations; above
  :data:`CONTINUOUS_NFEV_BUDGET` (about a minute of Python per collision at ~60 us an evaluation)
  the attribution is refused (``--no-attribution`` runs the rows alone). Far beyond it the solver
  cannot run at all: its least step, 10 ulps of t (~3.5e-14 s at 20 s), exceeds :math:`\rho / \lambda`
  from :math:`\lambda \approx 10^{14}`, where ``solve_ivp`` fails ("Required step size is less than
  spacing between numbers").

What the closed loop does after the first step is not bounded up front (the filter's command is
not bounded by :math:`U_{\max}`: past a collision it grows like :math:`\lambda^2 |h|`, and for
:math:`\lambda\,dt > 2` the sampled loop amplifies, :math:`|1 - \lambda\,dt| > 1`): a row whose
state or command leaves this range (a norm or intervention above :data:`MAGNITUDE_LIMIT`, or not
finite) in some trial is reported after the row by
:func:`check_finite_rows`, again naming the parameters, exit 2.
"""

from __future__ import annotations

import math
import sys  # float_info
from collections.abc import Mapping
from typing import Any

from cbfverify.errors import InvalidArgument
from cbfverify.montecarlo.protocol import Protocol
from cbfverify.multi import _check_params_domain
from cbfverify.scene import Scene

__all__ = ["CONTINUOUS_NFEV_BUDGET", "IVP_MAX_STEP", "MAGNITUDE_LIMIT", "STIFF_RHO", "attribution_horizon_limit",
           "attribution_lam_limit", "check_field_protocol", "check_finite_rows", "check_protocol", "continuous_cost",
           "start_magnitude"]

#: The largest magnitude of a first-step quantity, or of a row's norm or intervention after the run:
#: DBL_MAX^(1/4) / 2^8 (~4.5e74), so that 4 M^4 (a squared variance) <= DBL_MAX / 2^30 (MAX_TRIALS < 2^30).
MAGNITUDE_LIMIT = sys.float_info.max ** 0.25 / 2.0 ** 8
#: Step of DOP853 on the stiff mode, times lambda (stability interval ~[-6, 0]; 4.4 measured at lam = 1000).
STIFF_RHO = 4.0
#: Evaluations of the closed loop's right-hand side the continuous-time reference may need per collision.
CONTINUOUS_NFEV_BUDGET = 1_000_000
# DOP853: 12 stages (evaluations) per accepted step.
_STAGES = 12


#: The continuous-time reference's largest step [s], ``IVP_OPTIONS["max_step"]`` of
#: :mod:`cbfverify.montecarlo.continuous` (which reads it from here, and says why 0.05 s). Kept in
#: this light module because the budget below needs it and ``cbfverify sweep --help`` prints that
#: budget's limits: importing ``continuous`` would load ``scipy.integrate`` with every command's
#: parser (``tests/test_cli.py::test_the_parser_imports_no_monte_carlo_statistics``).
IVP_MAX_STEP = 0.05


def continuous_cost(protocol: Protocol) -> float:
    r"""The most right-hand-side evaluations the continuous-time reference takes on one trial.

    :math:`12 (T / \text{max\_step} + \lambda T / \rho)`: the steps forced by ``max_step`` plus those
    forced by stability on the double pole at :math:`-\lambda` when the ECBF constraint is active for
    the whole horizon (:data:`STIFF_RHO`; see the module docstring).
    """
    t = protocol.horizon
    return _STAGES * (t / IVP_MAX_STEP + protocol.params.lam * t / STIFF_RHO)


def attribution_lam_limit(horizon: float) -> float:
    r"""The largest :math:`\lambda` whose :func:`continuous_cost` at ``horizon`` [s] is within the budget.

    :math:`(B / 12 - T / \text{max\_step})\,\rho / T` with :math:`B` = :data:`CONTINUOUS_NFEV_BUDGET`
    (0 where even :math:`\lambda = 0` exceeds it): the bound :func:`check_protocol` names when it
    refuses, and the one ``cbfverify sweep --help`` prints.
    """
    return max((CONTINUOUS_NFEV_BUDGET / _STAGES - horizon / IVP_MAX_STEP) * STIFF_RHO / horizon, 0.0)


def attribution_horizon_limit(lam: float) -> float:
    r"""The longest horizon [s] whose :func:`continuous_cost` at ``lam`` is within the budget.

    :math:`(B / 12) / (1 / \text{max\_step} + \lambda / \rho)`, :func:`attribution_lam_limit`
    solved for :math:`T`.
    """
    return CONTINUOUS_NFEV_BUDGET / _STAGES / (1 / IVP_MAX_STEP + lam / STIFF_RHO)


def start_magnitude(protocol: Protocol, obstacle: tuple[tuple[float, float], float] | None = None
                    ) -> dict[str, float]:
    """The first step's largest quantities, by the parameter that scales them (see the module docstring).

    ``{"lam": lam^2 h + 4 lam |d| |v|, "obstacle": |d|^2 + r^2, "gains": kp |p - g| + kd |v|,
    "velocity": 2 |v|^2}`` over the start, velocity and goal boxes (``d = p - p_o``), in float64
    (``inf`` where it overflows); b of (12) is at most ``velocity + lam`` in magnitude.
    ``obstacle`` (centre, radius) replaces the protocol's own (one obstacle of a scene).
    """
    prm = protocol.params

    def far(box: tuple[tuple[float, float], tuple[float, float]], cx: float, cy: float) -> float:
        (xlo, xhi), (ylo, yhi) = box
        return math.hypot(max(abs(xlo - cx), abs(xhi - cx)), max(abs(ylo - cy), abs(yhi - cy)))

    (ox, oy), radius = (prm.obstacle_center, prm.obstacle_radius) if obstacle is None else obstacle
    d = far(protocol.start_box, ox, oy)
    speed = far(protocol.velocity_box, 0.0, 0.0)
    # |p - g| <= |p| + |g|, each bounded over its box.
    pg = far(protocol.start_box, 0.0, 0.0) + far(protocol.goal_box, 0.0, 0.0)
    h = d * d + radius * radius
    lam = prm.lam
    return {"lam": lam * lam * h + 4.0 * lam * d * speed, "obstacle": h,
            "gains": protocol.kp * pg + protocol.kd * speed, "velocity": 2.0 * speed * speed}


#: What each quantity of :func:`start_magnitude` is, for the messages.
_WHAT = {"lam": "lam^2 h + 4 lam |p - p_o| |v| (the ECBF half-space's b, eqs. (11)-(12))",
         "obstacle": "|p - p_o|^2 + r^2 (the barrier h)",
         "gains": "kp |p - p_g| + kd |v| (the nominal command (6))",
         "velocity": "2 |v|^2 (the ECBF half-space's b, eq. (12))"}


def _names(protocol: Protocol) -> dict[str, str]:
    """The parameters that scale each quantity of :func:`start_magnitude`, as a message names them."""
    prm = protocol.params
    return {"lam": f"lam={prm.lam:g}",
            "obstacle": f"obstacle_center={list(prm.obstacle_center)}, obstacle_radius={prm.obstacle_radius:g}",
            "gains": f"kp={protocol.kp:g}, kd={protocol.kd:g}",
            "velocity": f"velocity_box={[list(b) for b in protocol.velocity_box]}"}


def _refuse_large(mag: Mapping[str, float], keys: tuple[str, ...], names: Mapping[str, str],
                  what: Mapping[str, str]) -> None:
    """Raise for the first of ``keys`` whose magnitude exceeds :data:`MAGNITUDE_LIMIT`, naming its parameters."""
    for key in keys:
        if not mag[key] <= MAGNITUDE_LIMIT:
            raise InvalidArgument(f"{names[key]}: {what[key]} reaches {mag[key]:.3g} at the start boxes, above "
                                  f"{MAGNITUDE_LIMIT:.3g} = DBL_MAX^(1/4)/2^8, beyond which the closed-loop "
                                  "simulation's float64 arithmetic overflows; give a smaller value "
                                  "(docs/montecarlo.md)")


#: How :func:`check_protocol` tells the caller of :func:`cbfverify.montecarlo.study.run_study` to avoid
#: the attribution's budget.
_ATTRIBUTION_REMEDY = "give attribution=False (--no-attribution), a smaller lam or a shorter horizon"


def check_protocol(protocol: Protocol, *, attribution: bool, remedy: str = _ATTRIBUTION_REMEDY) -> None:
    """Refuse, before any work, a protocol outside the simulation's range (see the module docstring).

    ``remedy`` ends the message of the attribution's budget: what the caller can change (``cbfverify
    sweep``, which always attributes, has no ``--no-attribution`` to offer).

    Raises
    ------
    InvalidArgument
        A first-step quantity above :data:`MAGNITUDE_LIMIT` (naming ``lam``, ``obstacle_center`` /
        ``obstacle_radius``, ``velocity_box``, or ``kp`` / ``kd``), or, with ``attribution``, a
        continuous-time reference above :data:`CONTINUOUS_NFEV_BUDGET` evaluations (naming ``lam``
        and ``horizon``).
    """
    prm = protocol.params
    _refuse_large(start_magnitude(protocol), ("obstacle", "velocity", "lam", "gains"), _names(protocol), _WHAT)
    if attribution:
        cost = continuous_cost(protocol)
        if not cost <= CONTINUOUS_NFEV_BUDGET:
            lam_max = attribution_lam_limit(protocol.horizon)
            raise InvalidArgument(
                f"lam={prm.lam:g} with horizon={protocol.horizon:g} s: the failure attribution's continuous-time "
                f"reference (explicit DOP853, stiff at large lam) may need {cost:.3g} evaluations per collision, "
                f"above its budget of {CONTINUOUS_NFEV_BUDGET:,} (lam <= {lam_max:.3g} at this "
                f"horizon); {remedy} (docs/montecarlo.md)")


def check_field_protocol(protocol: Protocol, scene: Scene) -> None:
    """:func:`check_protocol`'s magnitudes for every obstacle of a scene, and the domain of :mod:`cbfverify.multi`.

    The several-obstacle rows call :func:`cbfverify.multi.sequential_filter`, which refuses a state
    outside :func:`cbfverify.multi.in_range`: ``lam`` and ``u_max`` must lie in its ``[1e-60, 1e60]``
    (a parameter outside it puts every state outside; the scene's radii are checked by the scene).
    The magnitudes of :func:`start_magnitude` are checked with each obstacle in turn. Called before
    any work by :func:`cbfverify.montecarlo.multi.run_field_study` and ``run_field_montecarlo``.

    Raises
    ------
    InvalidArgument
        Naming ``lam``, ``u_max``, ``velocity_box``, ``kp`` / ``kd``, or the obstacle (its index in
        the scene, centre and radius).
    """
    prm = protocol.params
    _check_params_domain(prm, see="docs/montecarlo.md")
    what = {"obstacle": "|p - p_k|^2 + r_k^2 (its barrier h_k)",
            "lam": f"lam^2 h_k + 4 lam |p - p_k| |v| (its ECBF half-space's b, lam={prm.lam:g})"}
    for k, ob in enumerate(scene.obstacles):  # radii and centres: in the domain already (scene.RADIUS_RANGE)
        where = f"obstacle {k} (center {list(ob.center)}, radius {ob.radius:g})"
        _refuse_large(start_magnitude(protocol, (ob.center, ob.radius)), ("obstacle", "lam"),
                      {"obstacle": where, "lam": where}, what)
    # The quantities no obstacle scales: the protocol's own velocity box and gains.
    _refuse_large(start_magnitude(protocol), ("velocity", "gains"), _names(protocol), _WHAT)


def check_finite_rows(results: Mapping[str, Any], protocol: Protocol) -> None:
    """Refuse a run in which a row's closed loop left float64 (``diverged`` trials of its result).

    ``results`` maps a row's name to its :class:`~cbfverify.montecarlo.simulate.RowSummary` or
    :class:`~cbfverify.montecarlo.simulate.RowResult` (both count their ``diverged`` trials).

    Raises
    ------
    InvalidArgument
        Naming the row and what can make its loop leave float64: ``lam`` and ``dt`` (the sampled
        loop amplifies for lam dt > 2), and ``u_max`` where it admits commands above
        :data:`MAGNITUDE_LIMIT` (the sampled-data filter's commands reach it with a huge ``u_max``).
    """
    prm = protocol.params
    for name, res in results.items():
        bad = int(getattr(res, "diverged", 0))
        if bad:
            total = int(getattr(res, "trials", len(res)))
            amplifies = prm.lam * protocol.dt > 2
            big_u = prm.u_max > MAGNITUDE_LIMIT
            causes = []
            if amplifies:
                causes.append(f"lam dt = {prm.lam * protocol.dt:.3g} > 2, where the sampled ECBF loop amplifies "
                              "(|1 - lam dt| > 1): give a smaller lam or dt")
            if big_u:
                causes.append(f"u_max = {prm.u_max:g} admits commands above {MAGNITUDE_LIMIT:.3g}: give a u_max of "
                              f"at most {MAGNITUDE_LIMIT:.3g}")
            if not causes:
                # Neither parameter lets a saturated loop grow: the row's own commands did.
                causes.append(f"neither lam dt = {prm.lam * protocol.dt:.3g} (<= 2) nor u_max lets the loop grow, so "
                              "the row's own commands left the range: check what it returns")
            raise InvalidArgument(
                f"lam={prm.lam:g}, dt={protocol.dt:g}, u_max={prm.u_max:g}: row {name!r}'s closed loop left the "
                f"simulation's float64 range (a command or intervention above {MAGNITUDE_LIMIT:.3g}, or overflowing) "
                f"in {bad:,} of {total:,} trials, so its interventions and norms are not meaningful; "
                + "; ".join(causes) + " (docs/montecarlo.md)")
