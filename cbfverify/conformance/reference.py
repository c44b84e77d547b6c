r"""The reference problems a filter is checked against, and the judgement of its outputs.

:class:`Problem` selects the reference (``cbfverify check --problem``, ``--input-box``, ``--scene``):

* ``paper``: saturate (13), then project (14) with the safeguard (16): :func:`cbfverify.safety_filter`,
  with the derived rounding bound of :mod:`cbfverify.rounding` and the property checks;
* ``qp``: the exact QP (15) *without* the safeguard: the same reference with the smallest positive
  ``eps`` (5e-324), so the projection is taken wherever the float :math:`\|A\|^2 > 0`; where
  :math:`A = 0` exactly the QP is feasible only if :math:`b \le 0` (then :math:`u^* = \tilde u`), and
  states where that cannot be decided from the floats are not judged (``infeasible``);
* ``joint``: the joint problem (17), :func:`cbfverify.multi.multi_filter` with ``norm_bound=True``;
* ``input_box=(UX, UY)``: :math:`\min \|u - u_{nom}\|^2` s.t. every ECBF half-plane (with the safeguard
  per obstacle, unless ``qp``) and :math:`|u_x| \le U_X, |u_y| \le U_Y`: the CBF-QP of the public
  CBF libraries, solved exactly by :func:`cbfverify.multi.multi_filter_halfplanes` (a box is four
  half-planes);
* ``obstacles`` (a scene): several obstacles, :func:`cbfverify.multi.multi_filter` (``paper``: the
  half-planes only; ``joint``: with the disk); the filter is then called as
  ``fn(p, v, u_nom, centers, radii)``.

For the problems solved by :mod:`cbfverify.multi` the strict part of the tolerance uses
``MultiFilterResult.error_bound`` (a first-order estimate of the reference's own error, the
rounding of the exact answer where the state was resolved exactly) plus the saturation's bound
(:func:`cbfverify.rounding.saturation_error_bound`: the minimiser is 1-Lipschitz in
:math:`\tilde u`, and another correct saturation rounds it another way; not with ``input_box``,
whose target is ``u_nom``) in place of the derived bound :math:`B`, and only the reference
comparison is made (no property checks). States outside :func:`cbfverify.multi.in_range` are
counted ``beyond_range``; states where the reference problem is empty are counted ``infeasible``;
neither is judged.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass, field
from typing import Literal

import numba
import numpy as np
from numpy.typing import NDArray

from cbfverify import _canary, _kernels, rounding
from cbfverify.conformance.tolerance import Tolerance
from cbfverify.errors import InvalidArgument, InvalidParameter, InvalidType
from cbfverify.filters import safety_filter, saturate
from cbfverify.multi import _HI, _LO, Obstacle
from cbfverify.params import FilterParams

__all__ = ["CHECKS", "PROBLEMS", "Problem"]

FloatArray = NDArray[np.float64]
BoolArray = NDArray[np.bool_]

#: The checks a state can fail, in report order.
CHECKS: tuple[str, ...] = ("reference", "ecbf-constraint", "nearest-point")
#: Names of the reference problems (``--problem``).
PROBLEMS: tuple[str, ...] = ("paper", "qp", "joint")

_BIG = float(np.finfo(np.float64).max)
# Either branch of (16) is accepted where the exact ||A||^2 is within gamma_12 of eps:
# the reference's own float ||A||^2 has relative error <= gamma_4 (checks/reference.py
# accepts gamma_5 for it), and an implementation may decide the safeguard another way --
# e.g. ||A|| < sqrt(eps), whose two square roots put about gamma_8 on the comparison in
# squared terms. gamma_12 covers both with room. The band is tested on our float value
# of ||A||^2 (relative error <= gamma_4), hence gamma_12 + gamma_4 <= gamma_16: a superset.
_BAND = rounding.gamma(16)
# Smallest positive float: FilterParams with this eps takes the projection branch
# wherever ||A||^2 > 0, which gives the projection candidate inside the band, and the QP (15).
_TINY_EPS = 5e-324
# cbfverify.multi refuses eps < 2**-960 (strict kernels); on its domain (|p - p_k| >= 1e-60,
# ||A||^2 >= 4e-120) eps = 2**-960 never fires, so it is the QP without the safeguard there.
_MULTI_QP_EPS = 2.0**-960


@dataclass(frozen=True, slots=True)
class Problem:
    """Which reference a filter is checked against (module docstring).

    Parameters
    ----------
    name
        ``"paper"`` (default), ``"qp"`` or ``"joint"``.
    input_box
        ``(UX, UY)``: box input limits instead of the disk (``name`` must be ``"joint"`` or ``"qp"``:
        ``"joint"`` keeps the safeguard per obstacle, ``"qp"`` drops it).
    obstacles
        Several obstacles: a sequence of :class:`~cbfverify.multi.Obstacle` or a
        :class:`cbfverify.scene.Scene`; ``None``: the one obstacle of the ``FilterParams``.

    Raises
    ------
    InvalidArgument
        Unknown name, a non-positive box, the box with ``"paper"``, an empty scene.
    """

    name: Literal["paper", "qp", "joint"] = "paper"
    input_box: tuple[float, float] | None = None
    obstacles: tuple[Obstacle, ...] | None = None

    def __post_init__(self) -> None:
        if self.name not in PROBLEMS:
            raise InvalidArgument(f"problem={self.name!r} must be one of {PROBLEMS}")
        if self.input_box is not None:
            try:
                ux, uy = (float(x) for x in self.input_box)
            except (TypeError, ValueError):
                raise InvalidArgument(f"input_box={self.input_box!r} must be a pair (UX, UY)") from None
            if not (math.isfinite(ux) and math.isfinite(uy) and ux > 0 and uy > 0):
                raise InvalidArgument(f"input_box={self.input_box!r} must be two positive finite numbers")
            # The box's rows enter cbfverify.multi's solver (extra_b = -UX, -UY), whose domain is
            # [1e-60, 1e60]: said here, in the box's terms (a review saw "extra_a rows must be ...").
            if not all(_LO <= x <= _HI for x in (ux, uy)):
                raise InvalidArgument(f"input_box={self.input_box!r} (--input-box) must lie in [1e-60, 1e60]: the "
                                      "box QP is solved by cbfverify.multi, whose domain that is")
            if self.name == "paper":
                raise InvalidArgument("input_box replaces the disk of the joint problem: use problem 'joint' "
                                      "(with the safeguard) or 'qp' (without); 'paper' saturates onto the disk")
            object.__setattr__(self, "input_box", (ux, uy))
        if self.obstacles is not None:
            # A Scene (cbfverify.scene, what load_scene returns) stands for its obstacles.
            obs = tuple(getattr(self.obstacles, "obstacles", self.obstacles))
            if not obs or not all(isinstance(o, Obstacle) for o in obs):
                raise InvalidArgument(f"obstacles={self.obstacles!r} must be a nonempty sequence of Obstacle")
            object.__setattr__(self, "obstacles", obs)

    @property
    def uses_multi(self) -> bool:
        """Whether :mod:`cbfverify.multi` is the reference (every problem but the one-obstacle paper/qp)."""
        return self.name == "joint" or self.input_box is not None or self.obstacles is not None

    @property
    def scene(self) -> bool:
        """Whether the filter is called with the obstacles: ``fn(p, v, u_nom, centers, radii)``."""
        return self.obstacles is not None

    def obstacle_list(self, prm: FilterParams) -> tuple[Obstacle, ...]:
        """The obstacles of the problem (the parameters' one when no scene is given)."""
        return self.obstacles if self.obstacles is not None else (Obstacle.from_params(prm),)

    def describe(self) -> str:
        """One line for the report."""
        text = {"paper": "paper: saturate (13) then project (14) with the safeguard (16)",
                "qp": "qp: the exact QP (15) without the safeguard",
                "joint": "joint: the joint problem (17) with the safeguard per obstacle"}[self.name]
        if self.input_box is not None:
            text = (f"{self.name}: min |u - u_nom|^2 s.t. the ECBF half-planes"
                    f"{'' if self.name == 'qp' else ' (safeguard per obstacle)'} and the box "
                    f"|ux| <= {self.input_box[0]:g}, |uy| <= {self.input_box[1]:g}")
        if self.obstacles is not None:
            if self.input_box is None:
                text = {"paper": "saturate (13), then the nearest point of every obstacle's ECBF half-plane "
                                 "(safeguard (16) per obstacle)",
                        "qp": "saturate (13), then the nearest point of every obstacle's ECBF half-plane "
                              "(no safeguard)",
                        "joint": "the joint problem (17): every obstacle's half-plane and |u| <= U_max "
                                 "(safeguard per obstacle)"}[self.name]
                text = f"{self.name}: {text}"
            k = len(self.obstacles)
            text += f"; {k} obstacle{'' if k == 1 else 's'} (cbfverify.multi)"
        return text

    def to_dict(self) -> dict[str, object]:
        """JSON-ready form."""
        return {"name": self.name, "input_box": None if self.input_box is None else list(self.input_box),
                "obstacles": None if self.obstacles is None else
                [{"center": list(o.center), "radius": o.radius} for o in self.obstacles]}


# ---- compiled per-state bounds --------------------------------------------------------------
# The bounds of cbfverify.rounding are plain scalar functions; compiled with the
# same _jit helper as the filter's formulas, the derivation is reused, not retyped.

_gamma = _kernels._jit(rounding.gamma)
_sat_bound = _kernels._jit(rounding.saturation_error_bound, gamma=_gamma)
_b_bound = _kernels._jit(rounding.b_error_bound, gamma=_gamma)
_filter_bound = _kernels._jit(rounding.filter_error_bound, gamma=_gamma, saturation_error_bound=_sat_bound,
                              b_error_bound=_b_bound)


@numba.njit(cache=True, error_model="numpy")
def _sqrt(x):  # type: ignore[no-untyped-def]
    return math.sqrt(x)


@numba.njit(cache=True, error_model="numpy")
def _bounds_batch(p, v, u, out, lam, u_max, ox, oy, r, eps):  # type: ignore[no-untyped-def]
    """Per-state quantities of the tolerance model, from the reference's own compiled formulas.

    Columns of ``out``: 0 ``ax``, 1 ``ay``, 2 ``b``, 3 ``||A||^2``, 4 ``||u_nom||^2``,
    5 the projection bound B, 6 the saturation bound, 7 the bound on b, 8 the
    reference kernel's out-of-range flag, 9 overflow (an intermediate beyond the
    float64 range), 10-11 the reference output, 12-13 the saturated command.
    Columns 10-13 are the float64 kernel's values: meaningful where column 8 is 0
    (elsewhere the caller decides what the exact value is, or does not judge).
    """
    for i in range(p.shape[0]):
        px = p[i, 0]
        py = p[i, 1]
        vx = v[i, 0]
        vy = v[i, 1]
        ux = u[i, 0]
        uy = u[i, 1]
        rx, ry, bad = _kernels.filter_one(px, py, vx, vy, ux, uy, lam, u_max, ox, oy, r, eps)
        dx = px - ox
        dy = py - oy
        ax, ay, b = _kernels._ecbf(dx, dy, vx, vy, lam, r)
        a2 = ax * ax + ay * ay
        n2 = ux * ux + uy * uy
        norm = math.sqrt(n2)
        sx, sy = _kernels._sat(ux, uy, norm, u_max)
        mu = 0.0
        if a2 > 0.0:
            mu = (b - (ax * sx + ay * sy)) / a2
        if not (mu > 0.0):  # also NaN -> 0
            mu = 0.0
        out[i, 0] = ax
        out[i, 1] = ay
        out[i, 2] = b
        out[i, 3] = a2
        out[i, 4] = n2
        out[i, 5] = _filter_bound(dx, dy, vx, vy, sx, sy, mu, norm, lam, u_max, r, _sqrt)
        out[i, 6] = _sat_bound(norm, u_max)
        out[i, 7] = _b_bound(dx, dy, vx, vy, lam, r)
        out[i, 8] = 1.0 if bad else 0.0
        over = not (n2 <= _BIG) or not (a2 <= _BIG) or not (abs(b) <= _BIG)
        out[i, 9] = 1.0 if over else 0.0
        out[i, 10] = rx
        out[i, 11] = ry
        out[i, 12] = sx
        out[i, 13] = sy
    return 0


def _with_eps(prm: FilterParams, eps: float) -> FilterParams:
    return FilterParams(lam=prm.lam, u_max=prm.u_max, obstacle_center=prm.obstacle_center,
                        obstacle_radius=prm.obstacle_radius, eps=eps)


# ---- the reference of a batch of states -------------------------------------------------------


@dataclass(frozen=True, slots=True)
class Reference:
    """The reference's answer on a batch, before the implementation is run (private layout)."""

    judged: BoolArray           # the model applies: the implementation is called and judged
    beyond: BoolArray           # intermediates beyond the reference's range (not judged)
    infeasible: BoolArray       # the reference problem is empty or undecidable from the floats (not judged)
    expected: FloatArray        # (n, 2)
    bound: FloatArray           # the reference's own error bound (strict part of tau)
    alternative: FloatArray     # (n, 2): the other accepted answer inside the safeguard band, else NaN
    alt_bound: FloatArray
    target: FloatArray          # (n, 2): the QP's target (sat(u_nom), or u_nom for the box)
    safeguard: BoolArray        # the safeguard (16) acts on the state (for the failure classification)
    props: dict[str, FloatArray] | None = field(default=None)  # paper problems: property-check data


def reference(problem: Problem, p: FloatArray, v: FloatArray, u: FloatArray, prm: FilterParams) -> Reference:
    """The reference's answer on states ``(n, 2)`` for ``problem``."""
    if problem.uses_multi:
        return _multi_reference(problem, p, v, u, prm)
    return _paper_reference(p, v, u, prm, qp=problem.name == "qp")


def _paper_reference(p: FloatArray, v: FloatArray, u: FloatArray, prm: FilterParams, *, qp: bool) -> Reference:
    n = p.shape[0]
    ox, oy = prm.obstacle_center
    eps = _TINY_EPS if qp else prm.eps
    q = np.empty((n, 14))
    _canary.ensure("conformance")
    _bounds_batch(p, v, u, q, prm.lam, prm.u_max, ox, oy, prm.obstacle_radius, eps)
    ax, ay, b, a2, n2, bnd, esat, eb = (q[:, k] for k in range(8))
    flagged, over = q[:, 8] > 0, q[:, 9] > 0
    ref, sat = q[:, 10:12].copy(), q[:, 12:14].copy()
    band = np.abs(a2 - eps) <= _BAND * eps
    guard = (a2 < eps) & ~band                     # the safeguard branch is mandatory
    proj = (a2 >= eps) & ~band                     # the projection branch is mandatory
    infeasible = np.zeros(n, bool)
    if qp:
        # (15) at A = 0 exactly: feasible iff b <= 0, and then u* = u~. Where the float ||A||^2 is 0
        # but d is not exactly 0 (underflow), or b's sign is within its bound, nothing is judged.
        exact_zero = (p[:, 0] == ox) & (p[:, 1] == oy)
        infeasible = guard & ~(exact_zero & (b < -eb))
        guard = guard & ~infeasible
    # Underflow-only states are judged where the exact answer is u_nom unchanged (the safeguard
    # fires and ||u_nom|| is below u_max beyond its rounding): there the reference's correctly
    # rounded fallback returns u_nom too, so we take it directly. u_max^2 in float64 with overflow
    # to inf allowed (a Python float power would raise OverflowError for u_max > ~1.3e154): every
    # finite ||u_nom||^2 is below an overflowing u_max^2.
    with np.errstate(over="ignore"):
        umax2 = np.float64(prm.u_max) * np.float64(prm.u_max)
    trivial = guard & (n2 <= umax2 * (1 - rounding.gamma(4)))
    ref[flagged & trivial] = u[flagged & trivial]
    sat[flagged & trivial] = u[flagged & trivial]
    with np.errstate(over="ignore", invalid="ignore"):
        na = np.sqrt(a2)
        # A s - b beyond its own rounding: the exact saturated command satisfies the constraint, mu = 0,
        # and the reference returns the float saturated command: only the saturation's bound applies
        # (the projection bound B grows with |p|, |v| even where nothing is projected).
        inactive_margin = (ax * sat[:, 0] + ay * sat[:, 1]) - b
        inactive = proj & (inactive_margin > eb + rounding.gamma(5) * (np.abs(ax * sat[:, 0]) + np.abs(ay * sat[:, 1])
                                                                        + np.abs(b)) + na * esat)
    main_bound = np.where(guard | inactive, esat, bnd)
    ok_range = ~over & (~flagged | trivial) & np.isfinite(main_bound) & np.all(np.abs(ref) < _BIG, axis=1)
    judged = ok_range & ~infeasible
    alternative = np.full_like(ref, np.nan)
    alt_bound = np.full(n, np.nan)
    expected = ref.copy()
    bidx = np.flatnonzero(band & judged)
    if len(bidx):
        # Inside the band both branches of (16) are candidates: the projection (the reference with
        # the smallest eps) and the saturated command.
        expected[bidx] = safety_filter(p[bidx], v[bidx], u[bidx], _with_eps(prm, _TINY_EPS))
        main_bound = main_bound.copy()
        main_bound[bidx] = bnd[bidx]
        alternative[bidx] = sat[bidx]
        alt_bound[bidx] = esat[bidx]
    props = {"ax": ax, "ay": ay, "b": b, "a2": a2, "bnd": bnd, "esat": esat, "eb": eb, "sat": sat,
             "proj": proj.astype(np.float64), "inactive": inactive.astype(np.float64)}
    return Reference(judged=judged, beyond=~ok_range, infeasible=infeasible & ok_range,
                     expected=np.where(judged[:, None], expected, np.nan), bound=main_bound,
                     alternative=alternative, alt_bound=alt_bound, target=sat,
                     safeguard=((a2 < eps) | band) if not qp else np.zeros(n, bool), props=props)


def _box_rows(box: tuple[float, float]) -> tuple[FloatArray, FloatArray]:
    ux, uy = box
    a = np.array([[1.0, 0.0], [-1.0, 0.0], [0.0, 1.0], [0.0, -1.0]])
    return a, np.array([-ux, -ux, -uy, -uy])


def _multi_reference(problem: Problem, p: FloatArray, v: FloatArray, u: FloatArray, prm: FilterParams) -> Reference:
    from cbfverify import multi

    n = p.shape[0]
    obstacles = problem.obstacle_list(prm)
    mprm = _with_eps(prm, _MULTI_QP_EPS) if problem.name == "qp" else prm
    box = problem.input_box
    ok = np.asarray(multi.in_range(p, v, obstacles, mprm), bool).reshape(n)
    if box is not None:
        target = u.copy()
        m = np.abs(u)
        ok &= np.all((m == 0) | ((m >= multi._LO) & (m <= multi._HI)), axis=1)
    else:
        target = saturate(u, prm.u_max)
    expected = np.full((n, 2), np.nan)
    bound = np.full(n, np.nan)
    feasible = np.zeros(n, bool)
    safeguard = np.zeros(n, bool)
    idx = np.flatnonzero(ok)
    if len(idx):
        if box is not None:
            ea, eb = _box_rows(box)
            res = multi.multi_filter_halfplanes(p[idx], v[idx], target[idx], obstacles, mprm, extra_a=ea, extra_b=eb)
        else:
            res = multi.multi_filter(p[idx], v[idx], u[idx], obstacles, mprm, norm_bound=problem.name == "joint")
        feasible[idx] = res.feasible
        expected[idx] = res.u
        # The reference's own error, or where larger (a state it solved exactly) how far the float
        # evaluation of (11)-(12), which every float implementation makes, moves the minimiser.
        fe = np.flatnonzero(res.feasible)
        data = np.zeros(len(idx))
        if len(fe):
            data[fe] = _data_bound(p[idx[fe]], v[idx[fe]], res.u[fe], res.active[fe], res.norm_active[fe],
                                   obstacles, mprm, joint=problem.name == "joint",
                                   extra=_box_rows(box) if box is not None else None)
        bound[idx] = np.maximum(res.error_bound, data)
        if box is None:
            # error_bound takes the float sat(u_nom) as the problem's data; an implementation that
            # saturates another way (hypot, a quotient taken once, extended precision) starts from
            # another rounding of the exact sat(u_nom). The minimiser is a projection onto a convex
            # set, 1-Lipschitz in its target, so the saturation's own bound (13) adds once.
            nu = np.hypot(u[idx, 0], u[idx, 1])
            bound[idx] += np.vectorize(rounding.saturation_error_bound, otypes=[np.float64])(nu, prm.u_max)
        a, bb = multi.multi_constraints(p[idx], v[idx], obstacles, mprm)
        if problem.name != "qp":
            safeguard[idx] = np.any(np.sum(a * a, axis=-1) < prm.eps, axis=-1)
        else:
            # Without the safeguard, an obstacle with A = 0 exactly (p at its centre) is the constraint
            # 0 >= b: feasible only where b < 0 beyond its rounding (multi drops such a row, as the
            # safeguard would). Elsewhere (15) is empty or undecidable from the floats: not judged.
            c = np.array([o.center for o in obstacles])
            r = np.array([o.radius for o in obstacles])
            at_centre = (p[idx, None, 0] == c[None, :, 0]) & (p[idx, None, 1] == c[None, :, 1])
            eb = rounding.b_error_bound(0.0, 0.0, v[idx, None, 0], v[idx, None, 1], prm.lam, r[None, :])
            feasible[idx] &= ~np.any(at_centre & ~(bb < -eb), axis=-1)
    judged = ok & feasible
    return Reference(judged=judged, beyond=~ok, infeasible=ok & ~feasible, expected=expected,
                     bound=np.where(judged, bound, np.nan), alternative=np.full((n, 2), np.nan),
                     alt_bound=np.full(n, np.nan), target=target, safeguard=safeguard, props=None)


def _data_bound(p: FloatArray, v: FloatArray, u: FloatArray, active: BoolArray, norm_active: BoolArray,
                obstacles: Sequence[Obstacle], prm: FilterParams, *, joint: bool,
                extra: tuple[FloatArray, FloatArray] | None = None) -> FloatArray:
    r"""How far the roundings of (11)-(12) that every float implementation makes can move the minimiser ``u``.

    ``MultiFilterResult.error_bound`` bounds the reference's own error against the exact minimiser
    of the problem whose data are the exact values of (11)-(12) at the float inputs. Where the
    reference solved a state exactly that is the final rounding alone, while a float
    implementation evaluates :math:`A_k, b_k` in float64 and solves *that* problem: a correct
    filter then differed from the reference by up to :math:`\gamma B_k/\|A_k\|` (a review:
    concentric obstacles of radii 1 and 1.0000001, 12 of 3,868 states failing at 4.1x the
    tolerance). This is that distance to first order, by :mod:`cbfverify.multi`'s candidate radii
    at ``u``'s active structure: the lines tight at ``u`` or within their data error of it
    (``near``), each moving by :math:`s_k = (\gamma_{12} B_k + 4u\|A_k\|_1\|u\|_1)/\|A_k\|`; a vertex of two
    of them by :math:`(s_i + s_j)/\sin\theta` (pairs whose determinant is within its rounding of 0
    skipped: parallel in float, one line decides); with the disk (``joint``) a chord end, and the
    fixed rows of ``extra`` (a box: exact data) move by 0. The reference's bound is the larger of
    this and its own ``error_bound``.
    """
    from cbfverify import multi

    uu, gb = multi._U, multi._GAMMA_B
    centres, radii = multi._check_obstacles(obstacles)
    ux, uy = u[:, 0:1], u[:, 1:2]
    with np.errstate(over="ignore", invalid="ignore", divide="ignore"):
        # (11)-(12) and b's error scale as the reference computes them (the states are in its range).
        ax, ay, b, bs = multi._coefficients(p, v, centres, radii, prm.lam)
        guarded = ax * ax + ay * ay >= prm.eps
        # How far each line's float data move it, times ||A_k||: b's rounding and A's.
        e_data = gb * bs + 4 * uu * (np.abs(ax) + np.abs(ay)) * (np.abs(ux) + np.abs(uy))
        if extra is not None:  # exact rows (a box): appended, with no data error
            n, m = len(p), len(extra[1])
            ax = np.concatenate([ax, np.broadcast_to(extra[0][None, :, 0], (n, m))], axis=1)
            ay = np.concatenate([ay, np.broadcast_to(extra[0][None, :, 1], (n, m))], axis=1)
            b = np.concatenate([b, np.broadcast_to(extra[1][None, :], (n, m))], axis=1)
            bs = np.concatenate([bs, np.zeros((n, m))], axis=1)
            e_data = np.concatenate([e_data, np.zeros((n, m))], axis=1)
            guarded = np.concatenate([guarded, np.ones((n, m), bool)], axis=1)
            active = np.concatenate([active, np.zeros((n, m), bool)], axis=1)
        a1 = np.abs(ax) + np.abs(ay)
        na = np.sqrt(ax * ax + ay * ay)
        res = b - (ax * ux + ay * uy)
        near = guarded & (active | (np.abs(res) <= 4 * (e_data + 8 * uu * (np.abs(ax * ux) + np.abs(ay * uy)))))
        shift = np.where(near, e_data / np.where(na > 0, na, 1.0), 0.0)
        out = shift.max(axis=1, initial=0.0)
        for i in np.flatnonzero(near.sum(axis=1) >= 2):
            ks = np.flatnonzero(near[i])
            for m, ki in enumerate(ks):
                for kj in ks[m + 1:]:
                    det = ax[i, ki] * ay[i, kj] - ay[i, ki] * ax[i, kj]
                    det_err = 8 * uu * (abs(ax[i, ki] * ay[i, kj]) + abs(ay[i, ki] * ax[i, kj]))
                    if not abs(det) > det_err:
                        continue  # parallel in float: a vertex no float filter forms
                    vb = ((shift[i, ki] + shift[i, kj]) * na[i, ki] * na[i, kj]
                          + 8 * uu * (abs(b[i, ki]) * a1[i, kj] + abs(b[i, kj]) * a1[i, ki])) / abs(det)
                    out[i] = max(out[i], vb)
        if joint:
            # A chord end: the line's distance to 0 moves by s + 4u|beta|, the half-chord with it.
            U = prm.u_max
            beta = np.abs(b) / np.where(na > 0, na, 1.0)
            sb = (gb * bs + 4 * uu * a1 * U) / np.where(na > 0, na, 1.0)
            dbeta = sb + 4 * uu * beta
            tau = np.sqrt(np.maximum(U * U - beta * beta, 0.0))
            dtau2 = 2 * beta * dbeta + dbeta * dbeta + 8 * uu * (U * U + beta * beta)
            dtau = np.where(tau > 0, np.minimum(np.sqrt(dtau2), dtau2 / np.where(tau > 0, tau, 1.0)), np.sqrt(dtau2))
            chord = np.where(near & norm_active[:, None], dbeta + dtau + 8 * uu * (beta + tau + U), 0.0)
            out = np.maximum(out, chord.max(axis=1, initial=0.0))
    return np.where(np.isfinite(out), out, np.inf)


# ---- judging the implementation's outputs -------------------------------------------------------


@dataclass(frozen=True, slots=True)
class Judgement:
    """Per-state verdict of a batch (private layout)."""

    judged: BoolArray
    ratio: FloatArray               # worst error / tolerance over the checks (0 where not judged)
    ratios: dict[str, FloatArray]   # per check
    expected: FloatArray            # (n, 2) nearest accepted candidate
    alternative: FloatArray         # (n, 2) the other accepted candidate inside the band, else NaN
    error: FloatArray               # Euclidean distance got - expected (0 where not judged)
    rel_error: FloatArray           # error / s (0 where not judged; inf where s = 0 < error)
    tol: FloatArray


def judge(ref: Reference, got: FloatArray, tol_model: Tolerance, run: BoolArray) -> Judgement:
    """Apply the tolerance model (package docstring) to the outputs ``got`` of the states ``run``."""
    judged = ref.judged & run
    n = got.shape[0]
    with np.errstate(over="ignore", invalid="ignore", divide="ignore"):
        finite = np.all(np.isfinite(got), axis=1)
        tn = np.hypot(ref.target[:, 0], ref.target[:, 1])

        def cand(expected: FloatArray, bound: FloatArray) -> tuple[FloatArray, FloatArray, FloatArray, FloatArray]:
            scale = np.maximum(np.hypot(expected[:, 0], expected[:, 1]), tn)
            tol = tol_model.allowance(bound, expected, scale)
            err = np.hypot(got[:, 0] - expected[:, 0], got[:, 1] - expected[:, 1])
            err = np.where(finite, err, np.inf)
            # An exact match passes whatever the tolerance (0/0 would read as a failure).
            return err, tol, np.where(err == 0.0, 0.0, err / tol), scale

        err, tol, r_ref, scale = cand(ref.expected, ref.bound)
        expected = ref.expected.copy()
        alternative = ref.alternative.copy()
        bidx = np.flatnonzero(~np.isnan(ref.alternative[:, 0]))
        if len(bidx):
            e2, t2, r2, s2 = (x[bidx] for x in cand(ref.alternative, ref.alt_bound))
            take2 = r2 < r_ref[bidx]
            err[bidx] = np.where(take2, e2, err[bidx])
            tol[bidx] = np.where(take2, t2, tol[bidx])
            r_ref[bidx] = np.where(take2, r2, r_ref[bidx])
            scale[bidx] = np.where(take2, s2, scale[bidx])
            expected[bidx] = np.where(take2[:, None], ref.alternative[bidx], ref.expected[bidx])
            alternative[bidx] = np.where(take2[:, None], ref.expected[bidx], ref.alternative[bidx])
        ratios = {"reference": r_ref}
        if ref.props is not None:
            ratios.update(_property_ratios(ref.props, got, tol))
            made = CHECKS
        else:
            # The problems of cbfverify.multi: only the reference comparison is made; the property
            # checks (one obstacle's half-plane) are not, and a non-finite answer does not fail them.
            made = ("reference",)
        for key in made:
            ratios[key] = np.where(judged, np.where(finite, np.nan_to_num(ratios[key], nan=np.inf), np.inf), 0.0)
        for key in CHECKS:
            ratios.setdefault(key, np.zeros(n))
        ratio = np.maximum.reduce([ratios[key] for key in CHECKS])
        rel = np.where(err == 0.0, 0.0, err / scale)
    return Judgement(judged, ratio, ratios, expected, alternative, np.where(judged, err, 0.0),
                     np.where(judged, rel, 0.0), tol)


def _property_ratios(pr: dict[str, FloatArray], got: FloatArray, tol: FloatArray) -> dict[str, FloatArray]:
    """``ecbf-constraint`` and ``nearest-point`` where the projection branch is mandatory (package doc)."""
    ax, ay, b, a2, bnd, esat, eb, sat = (pr[k] for k in ("ax", "ay", "b", "a2", "bnd", "esat", "eb", "sat"))
    proj, inactive = pr["proj"] > 0, pr["inactive"] > 0
    gx, gy = got[:, 0], got[:, 1]
    na = np.sqrt(a2)
    resid = b - (ax * gx + ay * gy)
    slack_c = na * (tol + bnd) + eb + rounding.gamma(5) * (np.abs(ax * gx) + np.abs(ay * gy) + np.abs(b))
    r_ecbf = np.where(proj, np.maximum(resid, 0.0) / slack_c, 0.0)
    wx, wy = gx - sat[:, 0], gy - sat[:, 1]
    wn = np.hypot(wx, wy)
    s = tol + bnd + esat + rounding.gamma(4) * wn
    perp = np.abs(wx * ay - wy * ax) / na
    along = (wx * ax + wy * ay) / na
    r_near = np.maximum(perp / s, np.maximum(-along, 0.0) / s)
    r_near = np.where(inactive, np.maximum(r_near, wn / s), r_near)
    r_near = np.where(proj, r_near, 0.0)
    return {"ecbf-constraint": r_ecbf, "nearest-point": r_near}


def check_problem_params(problem: Problem, prm: FilterParams) -> None:
    """Refuse parameter sets the problem's reference cannot handle, before any work."""
    if not isinstance(problem, Problem):
        raise InvalidType(f"problem={problem!r} must be a cbfverify.conformance.Problem")
    if problem.uses_multi and _kernels.needs_strict(prm.u_max, prm.eps) and problem.name != "qp":
        raise InvalidParameter(f"u_max={prm.u_max!r}, eps={prm.eps!r}: cbfverify.multi (the reference of "
                               f"{problem.describe()!r}) requires u_max >= 2**-480 and eps >= 2**-960")
    if problem.uses_multi:
        # cbfverify.multi judges no state at all outside its parameter domain (in_range): refuse
        # such parameters here, as bad usage, rather than sweep to a report with nothing judged.
        from cbfverify import multi

        vals = [("lam", prm.lam), ("u_max", prm.u_max)]
        vals += [(f"obstacle {k} radius", o.radius) for k, o in enumerate(problem.obstacle_list(prm))]
        for name, val in vals:
            if not multi._LO <= val <= multi._HI:
                raise InvalidParameter(f"{name}={val!r} is outside [{multi._LO:g}, {multi._HI:g}], the domain of "
                                       f"cbfverify.multi (the reference of {problem.describe()!r}): no state "
                                       "could be judged")


def extreme_mask(p: FloatArray, v: FloatArray, u: FloatArray, centres: Sequence[tuple[float, float]]) -> BoolArray:
    """States with a nonzero component of magnitude outside [1e-20, 1e20] (p - p_k for some k, v or u_nom).

    ``p`` itself is not tested: the problems depend on it only through the offsets ``p - p_k``, so
    a state near obstacles far from the origin is ordinary (a filter failing there fails at
    ordinary magnitudes, and is classified so). For the same reason an obstacle farther than
    1e20 from the state is not tested where some obstacle is nearer: it belongs to the scene the
    user gave, not to an extreme sample (one obstacle at 1e30 had made every failure of a scene
    "extreme-magnitude-only"); where every obstacle is that far, the state is extreme.
    """
    with np.errstate(over="ignore", invalid="ignore"):

        def beyond(a: FloatArray) -> BoolArray:
            m = np.abs(a)
            return np.asarray(((m != 0) & ((m < EXTREME_LO) | (m > EXTREME_HI))).any(axis=1), bool)

        offs = [p - np.asarray(c, dtype=np.float64) for c in centres]
        far = [np.hypot(d[:, 0], d[:, 1]) > EXTREME_HI for d in offs]
        all_far = np.logical_and.reduce(far) if far else np.zeros(p.shape[0], bool)
        out = beyond(v) | beyond(u)
        for d, f in zip(offs, far, strict=True):
            out |= beyond(d) & (~f | all_far)
    return out


#: Magnitudes outside [EXTREME_LO, EXTREME_HI] (any nonzero component of p, p - p_o, v, u_nom) make a
#: state *extreme*: counterexamples are taken from ordinary states first, extreme ones reported apart.
EXTREME_LO = 1e-20
EXTREME_HI = 1e20
