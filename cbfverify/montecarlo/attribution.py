"""The failure attribution: why one filter trial collided, by the chain of models of Theorem IV.1."""

from __future__ import annotations

from collections.abc import Iterable, Mapping
from dataclasses import dataclass
from typing import Any

import numpy as np
from numpy.typing import NDArray

from cbfverify.errors import InvalidArgument
from cbfverify.feasibility import is_feasible
from cbfverify.filters import safety_filter
from cbfverify.model import barrier, barrier_rate
from cbfverify.montecarlo.continuous import simulate_continuous
from cbfverify.montecarlo.protocol import Protocol, TrialSet
from cbfverify.montecarlo.simulate import Trajectory, _min_h, _norm, trajectory
from cbfverify.params import FilterParams, resolve_params
from cbfverify.progress import Progress

__all__ = ["Attribution", "CAUSES", "attribute", "second_order_margin"]


#: Failure causes, in precedence order. Every cause whose predicate holds is recorded; the
#: *primary* cause follows the chain of models from the theorem to the simulation, continuous
#: time (Theorem IV.1) -> exact sampled data (zero-order hold) -> the reading's integrator: the
#: first model under which the trial collides names it. A collision already in continuous time
#: is explained by the first violated hypothesis of Theorem IV.1 in this order (``unsafe-start``
#: .. ``norm-bound``); one that first appears under the zero-order hold is ``discretization``; one
#: that appears only under Euler is ``integrator``. See docs/montecarlo.md.
CAUSES: dict[str, str] = {
    "unsafe-start": "h(x(0)) < 0: hypothesis (iii) of Theorem IV.1 fails",
    "outside-second-order-set": "h(0) >= 0 but z(0) = hdot(0) + lam h(0) < 0: the start is outside the second-order "
    "safe set S2, Theorem IV.1's missing hypothesis",
    "safeguard": "||A||^2 < eps at a sample before the collision: hypothesis (ii) A != 0 fails numerically and (16) "
    "passes the saturated command unprojected",
    "infeasible": "Proposition II.4's test (18) fails at a sample before the collision: no command in the "
    "actuation ball meets the ECBF constraint there",
    "norm-bound": "the reading clips u* to U_max and clipping changed u* at a sample before the collision "
    "(the applied command can leave the ECBF half-space)",
    "rounding-graze": "the continuous-time closed loop 'collides' no deeper than the rounding error of h itself "
    "at the solver's states (min h >= -gamma_10 (|p - p_o|^2 + r^2), a rigorous bound on evaluating h in "
    "float64 at a given state; the integration's own error, bounded only by the solver's tolerance, and dips "
    "between its steps are not included): a graze whose sign the computation does not decide; the chain does "
    "not count it as a continuous-time collision and the next level names the primary cause",
    "discretization": "the same trial is safe when the filter acts continuously (solve_ivp, event h = 0) but "
    "collides under the exact zero-order hold: the sampled-data gap of Remark IV.2",
    "integrator": "the same trial is safe under the exact zero-order hold but collides under the reading's "
    "integrator (Euler or semi-implicit): an artefact of the integration error",
    "unexplained": "the trial collides at a level (continuous time, zero-order hold, integrator) where none of "
    "the causes of that level applies",
}

_CAUSE_ORDER = tuple(CAUSES)
#: Causes that explain a collision of the continuous-time closed loop (violated hypotheses of Theorem IV.1).
_CONTINUOUS_CAUSES = ("unsafe-start", "outside-second-order-set", "safeguard", "infeasible", "norm-bound")

@dataclass(frozen=True, slots=True)
class Attribution:
    """Why one filter trial collided.

    Attributes
    ----------
    trial
        Trial number: in the study's :class:`~cbfverify.montecarlo.protocol.TrialPlan`, or the index in
        the :class:`TrialSet`.
    primary
        The first cause of :data:`CAUSES` (precedence order) that applies.
    causes
        Every cause that applies (in precedence order; ``unexplained`` only when none does).
    facts
        The evidence: h(0), z(0) = hdot(0) + lam h(0), first collision step, steps where the
        safeguard fired / (18) failed / clipping changed u* before it, the continuous-time run,
        the zero-order-hold rerun.
    """

    trial: int
    primary: str
    causes: tuple[str, ...]
    facts: dict[str, Any]

    def recheck(self, protocol: Protocol) -> bool:
        """Re-derive ``primary`` and ``causes`` from ``facts`` under ``protocol``."""
        return _classify(self.facts, protocol) == (self.primary, self.causes)


def second_order_margin(p: Any, v: Any, params: FilterParams | None = None) -> NDArray[np.float64]:
    r"""The second-order margin :math:`z = \dot h + \lambda h`, eqs. (5) and (8).

    A state is in the second-order safe set S2 iff h >= 0 and z >= 0. Theorem IV.1's proof
    bounds :math:`z(t) \ge e^{-\lambda t} z(0)`, which keeps h >= 0 only if
    z(0) >= 0 (owner_map: the corrected hypothesis).
    """
    params = resolve_params(params)
    return barrier_rate(p, v, params) + params.lam * barrier(p, params)


def _first_collision(traj: Trajectory, protocol: Protocol) -> int:
    """First collision step of one trajectory under the protocol's reading (-1 if none)."""
    if protocol.collision == "intersample":
        hm, _ = _min_h()(traj.p[:-1], traj.v[:-1], traj.u, protocol.dt, protocol.params)
        neg = np.flatnonzero(np.asarray(hm) < 0.0)
        if neg.size:
            return int(neg[0])
        neg = np.flatnonzero(traj.h < 0.0)
        return int(neg[0]) - 1 if neg.size else -1
    neg = np.flatnonzero(traj.h < 0.0)
    return int(neg[0]) if neg.size else -1


def _classify(facts: Mapping[str, Any], protocol: Protocol) -> tuple[str, tuple[str, ...]]:
    """Apply the cause predicates to ``facts``; returns (primary, every applicable cause).

    The primary cause is decided by the first model in the chain continuous time -> exact
    zero-order hold -> the reading's integrator under which the trial collides: in continuous
    time, the first violated hypothesis of Theorem IV.1 in :data:`CAUSES` order; under the
    zero-order hold only, ``discretization``; under the integrator only, ``integrator``. A
    continuous-time "collision" no deeper than the rounding bound of h at the solver's states
    (:func:`~cbfverify.montecarlo.continuous.h_rounding_bound`; the integration error is not in
    it) is ``rounding-graze`` and is not counted as a collision at that level: a graze the
    computation does not decide, not a proof of safety.
    """
    cont = facts["continuous"]
    # Facts recorded before the bound existed have no h_rounding: never a graze then.
    graze = bool(cont["collided"]) and cont.get("h_rounding") is not None \
        and float(cont["min_h"]) >= -float(cont["h_rounding"])
    # A graze within the rounding of h is not a continuous-time collision: h >= 0 up to rounding.
    cont_collided = bool(cont["collided"]) and not graze
    applies = {
        "unsafe-start": facts["h0"] < 0.0,
        "outside-second-order-set": facts["h0"] >= 0.0 and facts["z0"] < 0.0,
        "safeguard": facts["safeguard_steps"] > 0,
        "infeasible": facts["infeasible_steps"] > 0,
        "norm-bound": protocol.clip and facts["clipped_steps"] > 0,
        "rounding-graze": graze,
        "discretization": not cont_collided and facts["zoh_collided"],
        "integrator": protocol.integrator != "zoh" and not facts["zoh_collided"],
    }
    causes = tuple(c for c in _CAUSE_ORDER if applies.get(c, False))
    if cont_collided:
        level = [c for c in _CONTINUOUS_CAUSES if applies[c]]
        primary = level[0] if level else "unexplained"
    elif facts["zoh_collided"]:
        primary = "discretization"
    else:
        primary = "integrator" if applies["integrator"] else "unexplained"
    if primary == "unexplained":
        causes = (*causes, "unexplained")
    return primary, causes


def attribute(trials: TrialSet, protocol: Protocol, indices: Iterable[int], *,
              progress: Progress | None = None, ids: Iterable[int] | None = None) -> list[Attribution]:
    """Attribute each collision of the paper's filter (the trials at ``indices``) to a cause.

    ``ids``: the trial numbers to record, one per index (default the indices themselves): a
    chunk that redrew a few trials of a large plan records their numbers in the plan.

    For each trial: rerun it step by step (same arithmetic as :func:`run_rows`), find the first
    collision, and evaluate every cause predicate of :data:`CAUSES`:

    * h(0) and z(0) = hdot(0) + lam h(0) (the second-order safe set S2);
    * at every sample before the collision: the safeguard ``||A||^2 < eps``, Proposition II.4's
      test (18) by :func:`cbfverify.is_feasible` (exact), and whether clipping changed u*;
    * the continuous-time closed loop (:func:`simulate_continuous`);
    * the exact zero-order-hold rerun (integrator ``zoh``), where the reading's integrator differs.

    The primary cause follows the chain of models (:func:`_classify`): a trial that collides
    even in continuous time is explained by the first violated hypothesis of Theorem IV.1
    (``unsafe-start`` .. ``norm-bound``, in :data:`CAUSES` order); one that is safe in continuous
    time but collides under the exact zero-order hold, by ``discretization``; one that is safe
    under the exact zero-order hold but collides under Euler, by ``integrator``.
    """
    prm = protocol.params
    progress = Progress(enabled=False) if progress is None else progress
    idx = [int(i) for i in indices]
    names = idx if ids is None else [int(i) for i in ids]
    if len(names) != len(idx):
        raise InvalidArgument(f"ids has {len(names)} entries for {len(idx)} indices")
    out: list[Attribution] = []
    zoh = protocol.replace(integrator="zoh")
    with progress.stage("attribution", total=len(idx), unit="trial") as bar:
        for i, name in zip(idx, names, strict=True):
            p0, v0, g = trials.p0[i], trials.v0[i], trials.goal[i]
            tr = trajectory(p0, v0, g, protocol, safety_filter)
            k = _first_collision(tr, protocol)
            upto = max(k, 0) if k >= 0 else protocol.n_steps
            p, v = tr.p[:upto], tr.v[:upto]
            d = p - np.asarray(prm.obstacle_center)
            a2 = 4.0 * (d[:, 0] * d[:, 0] + d[:, 1] * d[:, 1])
            feas = is_feasible(p, v, prm) if upto else np.ones(0, bool)
            # u* before clipping: the filter on the recorded states (the kernel's own formulas).
            ustar = safety_filter(p, v, tr.u_nom[:upto], prm) if upto else np.zeros((0, 2))
            clipped = np.any(ustar != tr.u[:upto], axis=1) if protocol.clip and upto else np.zeros(upto, bool)
            h0 = float(tr.h[0])
            z0 = float(second_order_margin(p0, v0, prm))
            cont = simulate_continuous(p0, v0, g, protocol)
            if protocol.integrator == "zoh":
                zoh_collided = True
            else:
                zoh_collided = _first_collision(trajectory(p0, v0, g, zoh, safety_filter), zoh) >= 0
            facts: dict[str, Any] = {
                "p0": [float(x) for x in p0], "v0": [float(x) for x in v0], "goal": [float(x) for x in g],
                "h0": h0, "z0": z0, "first_step": k, "t_collision": k * protocol.dt if k >= 0 else None,
                "min_h_sampled": float(tr.h.min()),
                "safeguard_steps": int(np.count_nonzero(a2 < prm.eps)),
                "infeasible_steps": int(np.count_nonzero(~feas)),
                "first_infeasible_step": int(np.flatnonzero(~feas)[0]) if (~feas).any() else None,
                "clipped_steps": int(np.count_nonzero(clipped)),
                "max_norm_ustar": float(_norm(ustar).max()) if upto else 0.0,
                "continuous": {"collided": cont.collided, "min_h": cont.min_h, "t_min": cont.t_min,
                               "t_collision": cont.t_collision, "near": cont.near, "nfev": cont.nfev,
                               "h_rounding": cont.h_rounding},
                "zoh_collided": bool(zoh_collided),
            }
            primary, causes = _classify(facts, protocol)
            out.append(Attribution(name, primary, causes, facts))
            bar.advance()
    return out
