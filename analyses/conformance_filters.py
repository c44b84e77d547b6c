"""Third-party-style filters for `cbfverify check`: QP filters through qpsolvers (DAQP, OSQP, Clarabel).

Each filter is written the way a user of qpsolvers would write the paper's scenario: one QP per
state, built from the ECBF constraint (11)-(12) computed by hand (not by cbfverify), Table I
parameters. ``docs/conformance.md`` shows them; ``tests/test_conformance_recipes.py`` checks them in
CI and ``analyses/conformance_recipes.py`` prints what the check finds on each. Every function is
module-level, so ``cbfverify check analyses.conformance_filters:NAME`` runs it in the child process.
"""

from __future__ import annotations

import warnings

import numpy as np

LAM, U_MAX, CENTER, RADIUS, EPS = 1.0, 2.0, np.array([0.0, 0.0]), 1.0, 1e-10  # Table I


def ecbf_row(p: np.ndarray, v: np.ndarray, *, damping: float = 2.0) -> tuple[np.ndarray, float]:
    """A u >= b of the ECBF condition hdd + damping*lam*hd + lam^2 h >= 0, with h = |p - c|^2 - r^2.

    ``damping = 2`` is the paper's (11)-(12); the deliberately wrong filter uses 3.
    """
    d = p - CENTER
    h = d @ d - RADIUS**2
    hd = 2.0 * (d @ v)
    # hdd = 2|v|^2 + 2 d.u: the constraint is 2 d.u >= -(2|v|^2 + damping lam hd + lam^2 h).
    return 2.0 * d, -(2.0 * (v @ v) + damping * LAM * hd + LAM**2 * h)


def _saturate(u: np.ndarray) -> np.ndarray:
    n = float(np.hypot(u[0], u[1]))
    return u * (U_MAX / n) if n > U_MAX else u


def _solve(solver: str, target: np.ndarray, a: np.ndarray, b: float, *, lb: np.ndarray | None = None,
           ub: np.ndarray | None = None, **opts: float) -> np.ndarray:
    import qpsolvers

    with warnings.catch_warnings():
        # qpsolvers warns that dense matrices are converted for sparse solvers: irrelevant at n = 2.
        warnings.simplefilter("ignore")
        x = qpsolvers.solve_qp(np.eye(2), -target, G=-a.reshape(1, 2), h=np.array([-b]), lb=lb, ub=ub,
                               solver=solver, **opts)
    if x is None:
        raise RuntimeError(f"{solver}: no solution")
    return np.asarray(x, dtype=np.float64)


def _paper_qp(solver: str, damping: float = 2.0, **opts: float):  # type: ignore[no-untyped-def]
    """Saturate (13), the safeguard (16), then the QP (15) solved by ``solver``: the paper's filter as a QP."""

    def f(p: np.ndarray, v: np.ndarray, u_nom: np.ndarray) -> np.ndarray:
        out = np.empty_like(u_nom)
        for i in range(p.shape[0]):
            s = _saturate(u_nom[i])
            a, b = ecbf_row(p[i], v[i], damping=damping)
            out[i] = s if a @ a < EPS else _solve(solver, s, a, b, **opts)
        return out

    return f


def _box_qp(solver: str, box: float = 2.0, **opts: float):  # type: ignore[no-untyped-def]
    """min |u - u_nom|^2 s.t. the ECBF row (with the safeguard) and |u_x|, |u_y| <= box: the libraries' CBF-QP."""

    def f(p: np.ndarray, v: np.ndarray, u_nom: np.ndarray) -> np.ndarray:
        out = np.empty_like(u_nom)
        lim = np.array([box, box])
        for i in range(p.shape[0]):
            a, b = ecbf_row(p[i], v[i])
            if a @ a < EPS:
                out[i] = np.clip(u_nom[i], -lim, lim)
            else:
                out[i] = _solve(solver, u_nom[i], a, b, lb=-lim, ub=lim, **opts)
        return out

    return f


#: The paper's filter with the QP (15) solved by DAQP (a dual active-set solver: exact up to rounding).
daqp_filter = _paper_qp("daqp")
#: The same with OSQP at tight tolerances (polished).
osqp_filter = _paper_qp("osqp", eps_abs=1e-9, eps_rel=1e-9, polish=True)
#: The same with OSQP at qpsolvers' defaults.
osqp_default_filter = _paper_qp("osqp")
#: The same with Clarabel (interior point) at its defaults.
clarabel_filter = _paper_qp("clarabel")
#: A deliberately wrong filter: damping 3 lam instead of 2 lam on hdot in b (12), solved by DAQP.
daqp_wrong_b_filter = _paper_qp("daqp", damping=3.0)
#: The box-limited CBF-QP (|u_x|, |u_y| <= 2) solved by DAQP: check with --input-box 2 2.
daqp_box_filter = _box_qp("daqp")

#: What the recipes table lists: name -> (filter, options of check_filter / the CLI flags).
RECIPES: dict[str, tuple[str, dict[str, object], str]] = {
    "daqp_filter": ("daqp_filter", {}, ""),
    "daqp_filter @1e-6": ("daqp_filter", {"solver_tolerance": 1e-6}, "--solver-tolerance 1e-6"),
    "osqp_filter @1e-6": ("osqp_filter", {"solver_tolerance": 1e-6}, "--solver-tolerance 1e-6"),
    "osqp_default_filter @1e-6": ("osqp_default_filter", {"solver_tolerance": 1e-6}, "--solver-tolerance 1e-6"),
    "osqp_default_filter @1e-3": ("osqp_default_filter", {"solver_tolerance": 1e-3}, "--solver-tolerance 1e-3"),
    "clarabel_filter @1e-6": ("clarabel_filter", {"solver_tolerance": 1e-6}, "--solver-tolerance 1e-6"),
    "daqp_wrong_b_filter @1e-6": ("daqp_wrong_b_filter", {"solver_tolerance": 1e-6}, "--solver-tolerance 1e-6"),
    "daqp_box_filter box @1e-6": ("daqp_box_filter", {"solver_tolerance": 1e-6, "input_box": (2.0, 2.0)},
                                  "--input-box 2 2 --solver-tolerance 1e-6"),
}
