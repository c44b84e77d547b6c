r"""Several obstacles, and the joint problem (17), by an exact active-set argument.

The paper treats one circular obstacle and leaves two extensions open: "Extension to
multiple obstacles would require either a QP solver or an active-set argument"
(Section II-G, line 164 of the source text) and "a joint treatment of the ECBF and
actuation-bound constraints (e.g., via an active-set argument)" (Section VI, line 294).
In the plane the active-set argument is exact and cheap; this module implements it.

The problem
-----------
For obstacles :math:`k = 1..K` with centres :math:`p_k` and radii :math:`r_k`, eqs.
(11)-(12) give one half-plane :math:`A_k u \ge b_k` each. With
:math:`\tilde u = \operatorname{sat}_{U_{\max}}(u_{nom})` (13), solve

.. math::
    u^\star = \arg\min_u \|u - \tilde u\|^2 \quad\text{s.t.}\quad
    A_k u \ge b_k \;\; (k \in G), \qquad [\,\|u\| \le U_{\max}\,]

where :math:`G = \{k : \mathrm{fl}(\|A_k\|^2) \ge \epsilon\}` applies the safeguard (16)
per obstacle (a dropped constraint is the single-obstacle filter's fallback to
:math:`\tilde u`), and the bracketed disk is present with ``norm_bound=True``: for
:math:`K = 1` that is the joint problem (17).

Why the optimum is one of finitely many candidates
--------------------------------------------------
The feasible set :math:`C` is closed and convex, the objective strictly convex, so
where :math:`C \neq \emptyset` the minimiser :math:`u^\star` exists and is unique.
Let :math:`I` be the constraints active (tight) at :math:`u^\star`. The minimiser over
:math:`C` is also the minimiser over :math:`C_I` (only the constraints in :math:`I`):
for a convex problem a local minimiser is global, and near :math:`u^\star` the
inactive constraints do not matter. Then, in two dimensions:

* :math:`I = \emptyset` (or only the disk, which :math:`\tilde u` already satisfies):
  :math:`u^\star = \tilde u`;
* :math:`I` contains two lines that are not parallel: :math:`u^\star` is their
  intersection (two independent linear equations in two unknowns);
* all lines of :math:`I` are parallel (hence, all passing through :math:`u^\star`,
  one line :math:`\ell_k`), without the disk: :math:`u^\star` is the projection of
  :math:`\tilde u` onto :math:`\ell_k`, eq. (14) with the multiplier (25);
* one line and the circle: :math:`u^\star \in \ell_k \cap \partial B`, at most two points.

So the candidates are :math:`\tilde u`; the projection :math:`w_k` onto each line;
each pairwise intersection :math:`v_{jk}`; with the disk, each line-circle point
:math:`c_k \pm \tau_k e_k` (:math:`c_k = b_k A_k^\top/\|A_k\|^2`, :math:`e_k \perp A_k`
unit, :math:`\tau_k^2 = U_{\max}^2 - b_k^2/\|A_k\|^2`). The nearest point of the chord
:math:`\ell_k \cap B` is :math:`w_k` or a chord end, so it is covered. :math:`u^\star` is
the feasible candidate nearest :math:`\tilde u` (it is feasible and a candidate, and
nothing feasible is nearer). :math:`C = \emptyset` iff no candidate is feasible; since
nonemptiness does not depend on :math:`\tilde u`, :func:`multi_feasible` decides it with
the target :math:`0`, whose candidates are all rational in the half-plane case.
There are :math:`1 + K + K(K-1)/2\,[+\,2K]` candidates: :math:`O(K^2)`.

Rounding
--------
Each computed candidate carries an a-priori absolute error bound :math:`\rho` (first
order, derived in :func:`_candidates`: rounding of its own formula, the rounding of
:math:`A_k, b_k` moving the lines, amplified by :math:`1/\sin\theta` at a vertex and by
:math:`U/\tau` at a chord end). A candidate is *accepted* for constraint :math:`j` when
the float residual :math:`b_j - A_j c` is at most the bound :math:`E_j` on its error
(:math:`\tilde u` itself is tested strictly, :math:`b_j - A_j\tilde u \le 0`, exactly as
the single-obstacle filter decides). Feasibility is decided exactly: a state is
feasible in float only where a candidate clears every constraint by more than
:math:`4E_j`, infeasible only where every candidate misses some constraint by more than
:math:`4E_j`; the rest go to rational arithmetic (half-planes: exact) or to 256-bit mpmath
(line-circle points, which involve a square root). The bounds and tests are stated in
:func:`_select_kernel`, which evaluates them (numba; the candidates are built in numpy).

What is guaranteed
------------------
Pointwise feasibility of the constraint set and the optimal projection onto it, state by
state. *Not* forward invariance of the safe set for several obstacles: Theorem IV.1
covers one barrier; a nonempty intersection at every instant does not by itself keep the
intersection nonempty along the trajectory.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass
from fractions import Fraction
from typing import Any

import mpmath
import numba
import numpy as np
from numpy.typing import ArrayLike, NDArray

from cbfverify import formulas
from cbfverify._arrays import broadcast_vectors
from cbfverify.errors import InvalidArgument, InvalidParameter, InvalidType
from cbfverify.filters import saturate
from cbfverify.params import FilterParams
from cbfverify.rounding import UNIT_ROUNDOFF, gamma

__all__ = [
    "MultiFilterResult",
    "Obstacle",
    "candidate_count",
    "in_range",
    "multi_constraints",
    "multi_feasible",
    "multi_filter",
    "sequential_filter",
]

FloatArray = NDArray[np.float64]
BoolArray = NDArray[np.bool_]

_U = UNIT_ROUNDOFF
# b of eq. (12) takes <= 9 roundings on its path (rounding.b_error_bound); 12 also covers
# the rounding of d = p - p_o that enters A and b (one more) and the scale sum (two more).
_GAMMA_B = gamma(12)
# Safety factor between the first-order bounds rho/E and the float decisions that claim
# exactness: a decision is taken in float only with a margin of 4x the bound.
_CERT_FACTOR = 4.0
# Rows per chunk: at most 4096, and (rows x candidates x K) at most 2^21 elements (16 MB per
# float array), so that memory stays bounded for any K (K = 8 with the disk: 4096 rows).
_CHUNK = 4096
_CHUNK_ELEMENTS = 2**21


def _chunk_rows(k: int, norm_bound: bool) -> int:
    return max(16, min(_CHUNK, _CHUNK_ELEMENTS // (candidate_count(k, norm_bound=norm_bound) * k)))
# mpmath precision of the line-circle fallback: the decision is at 256 bits, far below
# the float64 rounding it arbitrates (2^-53); a tie within 2^-200 is counted feasible.
_MP_BITS = 256


@dataclass(frozen=True, slots=True)
class Obstacle:
    r"""A circular obstacle :math:`\{p : \|p - c\| < r\}`, eq. (3).

    Parameters
    ----------
    center
        Centre :math:`p_o`, a pair of finite numbers.
    radius
        Radius :math:`r_o > 0`, finite.

    Raises
    ------
    InvalidParameter
        If the centre is not a pair of finite numbers or the radius is not positive finite.
    """

    center: tuple[float, float]
    radius: float

    def __post_init__(self) -> None:
        # Reuse FilterParams' validation so that both accept exactly the same values.
        try:
            fp = FilterParams(obstacle_center=self.center, obstacle_radius=self.radius)
        except InvalidParameter as err:
            raise InvalidParameter(f"Obstacle(center={self.center!r}, radius={self.radius!r}): {err}") from None
        object.__setattr__(self, "center", fp.obstacle_center)
        object.__setattr__(self, "radius", fp.obstacle_radius)

    @classmethod
    def from_params(cls, params: FilterParams) -> Obstacle:
        """The obstacle of a single-obstacle :class:`FilterParams`."""
        return cls(params.obstacle_center, params.obstacle_radius)


@dataclass(frozen=True, slots=True)
class MultiFilterResult:
    r"""Result of :func:`multi_filter`; arrays over the leading shape ``(...)`` of the inputs.

    Parameters
    ----------
    u
        ``(..., 2)`` the minimiser; NaN where the constraint set is empty.
    feasible
        ``(...)`` whether the constraint set is nonempty (decided exactly; see :func:`multi_feasible`).
    active
        ``(..., K)`` constraints tight at ``u`` (within their rounding bound); False where infeasible.
    norm_active
        ``(...)`` the disk :math:`\|u\| \le U_{\max}` is tight at ``u`` (only with ``norm_bound``).
    error_bound
        ``(...)`` first-order a-priori bound on :math:`\|u - u^\star\|` (the chosen candidate's
        :math:`\rho`); NaN where infeasible.
    """

    u: FloatArray
    feasible: BoolArray
    active: BoolArray
    norm_active: BoolArray
    error_bound: FloatArray

    def __post_init__(self) -> None:
        lead = self.feasible.shape
        if self.u.shape != (*lead, 2) or self.active.shape[:-1] != lead or self.norm_active.shape != lead:
            raise InvalidArgument("MultiFilterResult fields have inconsistent shapes")


def _check_obstacles(obstacles: Sequence[Obstacle]) -> tuple[FloatArray, FloatArray]:
    if isinstance(obstacles, Obstacle):
        obstacles = [obstacles]
    try:
        obs = list(obstacles)
    except TypeError:
        raise InvalidType(f"obstacles={obstacles!r} must be a sequence of Obstacle") from None
    if not obs:
        raise InvalidArgument("obstacles must contain at least one Obstacle")
    for o in obs:
        if not isinstance(o, Obstacle):
            raise InvalidType(f"obstacles must contain Obstacle instances, got {o!r}")
    return np.array([o.center for o in obs], dtype=np.float64), np.array([o.radius for o in obs])


def _coefficients(pf: FloatArray, vf: FloatArray, centres: FloatArray, radii: FloatArray,
                  lam: float) -> tuple[FloatArray, FloatArray, FloatArray, FloatArray]:
    """``ax, ay, b`` of (11)-(12), ``(n, K)``, by formulas.ecbf_coefficients, and the scale of b."""
    dx = pf[:, 0:1] - centres[None, :, 0]
    dy = pf[:, 1:2] - centres[None, :, 1]
    vx, vy = vf[:, 0:1], vf[:, 1:2]
    with np.errstate(over="ignore", invalid="ignore"):
        # The very function the single-obstacle path compiles: same operations, same order,
        # elementwise IEEE in numpy (no FMA), hence equal bits.
        ax, ay, b = formulas.ecbf_coefficients(dx, dy, vx, vy, lam, radii[None, :])
        bscale = 2 * (vx * vx + vy * vy) + 4 * lam * (np.abs(dx * vx) + np.abs(dy * vy)) + lam * lam * (
            dx * dx + dy * dy + radii[None, :] ** 2)
    if not (np.isfinite(b).all() and np.isfinite(bscale).all() and np.isfinite(ax * ax + ay * ay).all()):
        # The single-obstacle filter recomputes such states at 256 bits; this module has no
        # extended-range fallback, so it refuses them explicitly rather than return garbage.
        raise InvalidArgument("a state's ECBF coefficients overflow float64 (|p - p_k| or |v| beyond ~1e153); "
                              "cbfverify.multi has no extended-range fallback")
    return np.asarray(ax, dtype=np.float64), np.asarray(ay, dtype=np.float64), b, bscale


def in_range(p: ArrayLike, v: ArrayLike, obstacles: Sequence[Obstacle],
             params: FilterParams | None = None) -> BoolArray:
    """Whether each state's ECBF coefficients (and their scale) are finite in float64.

    The functions of this module refuse a batch containing a state outside this range
    (they have no extended-range fallback); callers filter with this mask first.
    """
    prm = FilterParams() if params is None else params
    centres, radii = _check_obstacles(obstacles)
    lead, (pf, vf) = broadcast_vectors(p=p, v=v)
    dx = pf[:, 0:1] - centres[None, :, 0]
    dy = pf[:, 1:2] - centres[None, :, 1]
    vx, vy = vf[:, 0:1], vf[:, 1:2]
    lam = prm.lam
    with np.errstate(over="ignore", invalid="ignore"):
        # |x| > 1e150 on p - p_k or v: squares of products of coefficients (vertices) would overflow.
        big = 1e150
        ok = (np.abs(dx) < big) & (np.abs(dy) < big) & (np.abs(vx) < big) & (np.abs(vy) < big)
        bscale = 2 * (vx * vx + vy * vy) + 4 * lam * (np.abs(dx * vx) + np.abs(dy * vy)) + lam * lam * (
            dx * dx + dy * dy + radii[None, :] ** 2)
        ok = ok & np.isfinite(bscale) & (bscale < 1e300)
    return np.asarray(np.asarray(ok).all(axis=1)).reshape(lead)[()]


def multi_constraints(p: ArrayLike, v: ArrayLike, obstacles: Sequence[Obstacle],
                      params: FilterParams | None = None) -> tuple[FloatArray, FloatArray]:
    r"""ECBF half-planes :math:`A_k u \ge b_k` of every obstacle, eqs. (11)-(12).

    Computed by :func:`cbfverify.formulas.ecbf_coefficients`, the arithmetic of
    :func:`cbfverify.ecbf_constraint`: with one obstacle the result equals
    ``ecbf_constraint`` with that centre and radius bit for bit.

    Parameters
    ----------
    p, v
        Shape ``(..., 2)``, broadcast.
    obstacles
        The obstacles (at least one).
    params
        Supplies ``lam`` only here (``u_max`` and ``eps`` are used by the filter); its own
        ``obstacle_center`` / ``obstacle_radius`` are NOT used.

    Returns
    -------
    A : ndarray, shape ``(..., K, 2)``
    b : ndarray, shape ``(..., K)``

    Raises
    ------
    InvalidShape, NonFiniteInput, InvalidType, InvalidArgument
        Bad arrays, bad obstacles, or coefficients beyond the float64 range.
    """
    params = FilterParams() if params is None else params
    centres, radii = _check_obstacles(obstacles)
    lead, (pf, vf) = broadcast_vectors(p=p, v=v)
    ax, ay, b, _ = _coefficients(pf, vf, centres, radii, params.lam)
    k = len(radii)
    return np.stack([ax, ay], axis=-1).reshape(*lead, k, 2), b.reshape(*lead, k)


def candidate_count(k: int, *, norm_bound: bool = False) -> int:
    """Number of candidates for ``k`` constraints: ``1 + k + k(k-1)/2`` (+ ``2k`` with the disk)."""
    return 1 + k + k * (k - 1) // 2 + (2 * k if norm_bound else 0)


@dataclass(frozen=True, slots=True)
class _Cands:
    """Candidates of one chunk: points, error radii, and which constraints each lies on."""

    x: FloatArray  # (n, C)
    y: FloatArray  # (n, C)
    rho: FloatArray  # (n, C) first-order error bound; inf where the candidate is invalid
    valid: BoolArray  # (n, C) exists in float
    unsure: BoolArray  # (n, C) might exist exactly although invalid in float (blocks an infeasibility verdict)
    on: BoolArray  # (C, K) the candidate lies on line k by construction
    on_circle: BoolArray  # (C,) the candidate lies on the circle by construction


def _pairs(k: int) -> tuple[NDArray[np.intp], NDArray[np.intp]]:
    i, j = np.triu_indices(k, 1)
    return i.astype(np.intp), j.astype(np.intp)


def _candidates(ax: FloatArray, ay: FloatArray, b: FloatArray, bscale: FloatArray, g: BoolArray,
                tx: FloatArray, ty: FloatArray, u_max: float, norm_bound: bool) -> _Cands:
    r"""Every candidate of the module docstring for target ``(tx, ty)``; rows ``(n,)``, constraints ``(n, K)``.

    Error radii :math:`\rho` (first order in u):

    * :math:`\tilde u`: 0 (it is the problem's data);
    * :math:`w_k = \tilde u + \mu A_k`: :math:`8u(\|\tilde u\|_1 + |\mu|\|A_k\|_1) + s_k`, with the
      line shift :math:`s_k = (\gamma_{12} B_k + 4u\|A_k\|_1\|w_k\|_1)/\|A_k\|` (rounding of b_k and A_k);
    * vertex: :math:`(s_j + s_k)/\sin\theta + 8u(|b_j|\|A_k\|_1 + |b_k|\|A_j\|_1)/|\det|`,
      :math:`\sin\theta = |\det|/(\|A_j\|\|A_k\|)` (two lines moved by s meet within s/sin of the old point);
    * chord end :math:`c \pm \tau e`: :math:`\delta\beta + \delta\tau + 8u(|\beta| + \tau + U)`, with the line's
      distance to 0 :math:`\beta = b/\|A\|` off by :math:`\delta\beta = s + 4u|\beta|`, and
      :math:`\delta\tau \le \min(\sqrt{\delta(\tau^2)}, \delta(\tau^2)/\tau)`,
      :math:`\delta(\tau^2) = 2|\beta|\delta\beta + 8u(U^2 + \beta^2)`.
    """
    n, k = ax.shape
    u = _U
    a2 = ax * ax + ay * ay
    na = np.sqrt(a2)
    a1 = np.abs(ax) + np.abs(ay)
    txc, tyc = tx[:, None], ty[:, None]
    # Projections onto each line: the arithmetic of formulas.projection_step (same order),
    # so that with one obstacle the candidate equals the reference filter's output bit for bit.
    mu = (b - (ax * txc + ay * tyc)) / np.where(g, a2, 1.0)
    wx = txc + mu * ax
    wy = tyc + mu * ay
    safe_na = np.where(g, na, 1.0)
    shift = (_GAMMA_B * bscale + 4 * u * a1 * (np.abs(wx) + np.abs(wy))) / safe_na
    rho_w = 8 * u * ((np.abs(txc) + np.abs(tyc)) + np.abs(mu) * a1) + shift
    xs = [tx[:, None], wx]
    ys = [ty[:, None], wy]
    rhos = [np.zeros((n, 1)), rho_w]
    valid = [np.ones((n, 1), bool), g]
    unsure = [np.zeros((n, 1), bool), np.zeros((n, k), bool)]
    pi, pj = _pairs(k)
    if len(pi):
        det = ax[:, pi] * ay[:, pj] - ay[:, pi] * ax[:, pj]
        vx = (b[:, pi] * ay[:, pj] - b[:, pj] * ay[:, pi]) / np.where(det != 0, det, 1.0)
        vy = (ax[:, pi] * b[:, pj] - ax[:, pj] * b[:, pi]) / np.where(det != 0, det, 1.0)
        adet = np.abs(det)
        # Lines as parallel as rounding can make them: the exact determinant's sign is unknown.
        det_err = 8 * u * (np.abs(ax[:, pi] * ay[:, pj]) + np.abs(ay[:, pi] * ax[:, pj]))
        ok = g[:, pi] & g[:, pj] & (adet > 0)
        sv = (_GAMMA_B * bscale[:, pi] + 4 * u * a1[:, pi] * (np.abs(vx) + np.abs(vy))) / safe_na[:, pi]
        sw = (_GAMMA_B * bscale[:, pj] + 4 * u * a1[:, pj] * (np.abs(vx) + np.abs(vy))) / safe_na[:, pj]
        sin_inv = safe_na[:, pi] * safe_na[:, pj] / np.where(adet > 0, adet, 1.0)
        rho_v = (sv + sw) * sin_inv + 8 * u * (np.abs(b[:, pi]) * a1[:, pj] + np.abs(b[:, pj]) * a1[:, pi]) / np.where(
            adet > 0, adet, 1.0)
        # A vertex whose determinant is within its error of 0 stays a candidate (its bound rho_v
        # is then large) but is marked unsure: the exact lines may be parallel.
        xs.append(vx)
        ys.append(vy)
        rhos.append(rho_v)
        valid.append(ok)
        unsure.append(g[:, pi] & g[:, pj] & (adet <= det_err))
    on_blocks = [np.zeros((1, k), bool), np.eye(k, dtype=bool)]
    if len(pi):
        pv = np.zeros((len(pi), k), bool)
        pv[np.arange(len(pi)), pi] = True
        pv[np.arange(len(pi)), pj] = True
        on_blocks.append(pv)
    circ = [np.zeros(sum(blk.shape[0] for blk in on_blocks), bool)]
    if norm_bound:
        beta = b / safe_na
        cx = b / np.where(g, a2, 1.0) * ax
        cy = b / np.where(g, a2, 1.0) * ay
        ex, ey = -ay / safe_na, ax / safe_na
        tau2 = u_max * u_max - b * b / np.where(g, a2, 1.0)
        tau = np.sqrt(np.maximum(tau2, 0.0))
        s = (_GAMMA_B * bscale + 4 * u * a1 * u_max) / safe_na
        dbeta = s + 4 * u * np.abs(beta)
        dtau2 = 2 * np.abs(beta) * dbeta + 8 * u * (u_max * u_max + beta * beta)
        dtau = np.minimum(np.sqrt(dtau2), dtau2 / np.where(tau > 0, tau, 1.0))
        dtau = np.where(tau > 0, dtau, np.sqrt(dtau2))
        rho_c = dbeta + dtau + 8 * u * (np.abs(beta) + tau + u_max)
        # A float tau^2 below 0 by less than its error may be a tangency in exact arithmetic: the
        # tangent point (tau = 0) is kept, marked unsure (it certifies neither way).
        okc = g & (tau2 >= -dtau2)
        unsure_c = g & (np.abs(tau2) <= dtau2)
        for sign in (1.0, -1.0):
            xs.append(cx + sign * tau * ex)
            ys.append(cy + sign * tau * ey)
            rhos.append(rho_c)
            valid.append(okc)
            unsure.append(unsure_c)
            on_blocks.append(np.eye(k, dtype=bool))
        circ = [circ[0], np.ones(2 * k, bool)]
    x = np.concatenate(xs, axis=1)
    y = np.concatenate(ys, axis=1)
    rho = np.concatenate(rhos, axis=1)
    vmask = np.concatenate(valid, axis=1) & np.isfinite(x) & np.isfinite(y) & np.isfinite(rho)
    return _Cands(x=x, y=y, rho=np.where(vmask, rho, np.inf), valid=vmask,
                  unsure=np.concatenate(unsure, axis=1) | (~vmask & np.concatenate(valid, axis=1)),
                  on=np.concatenate(on_blocks, axis=0), on_circle=np.concatenate(circ))


@numba.njit(cache=True, error_model="numpy")
def _select_kernel(x, y, rho, valid, unsure, on, on_circle, ax, ay, b, bscale, g, tx, ty, u_max,
                   norm_bound, pick, yes, no, active, norm_active):  # type: ignore[no-untyped-def]
    r"""Residuals, their bounds, acceptance, certification and the choice, one row at a time.

    For candidate c and constraint j (skipped where c lies on line j by construction or j is
    outside the guarded set G), the float residual :math:`r = b_j - A_j c` has the bound
    :math:`E_j = \|A_j\|\rho_c + \gamma_{12}B_j + 8u(|A_{jx} c_x| + |A_{jy} c_y|)`: the candidate's
    error moves the residual by at most :math:`\|A_j\|\rho`, b's rounding by :math:`\gamma_{12} B`,
    and the dot product and difference take three roundings of terms bounded by the last sum.
    The disk residual :math:`\|c\|^2 - U^2` (not for chord ends, on the circle by construction) has
    the bound :math:`2U\rho + \rho^2 + 16u(\|c\|^2 + U^2)` (the saturated :math:`\tilde u` has
    relative error :math:`\gamma_5` on its norm, rounding.py).

    * accepted: :math:`r \le E` (:math:`r \le 0` for the target, index 0: the reference's strict
      test), disk residual within its bound (:math:`16u\,U^2` for the target);
    * certainly feasible (``yes``): some candidate, not unsure, clears every line by
      :math:`4(E + \|A_j\| s)` and the disk by 4x its bound, where :math:`s = 16u\|c\|_1`: the
      target candidate within :math:`16u\,U^2` outside the disk (the saturated :math:`\tilde u`)
      still certifies, because the shrunk point :math:`(1 - 16u)c` is inside the disk and moved
      by at most s (only the target qualifies: a constructed point would leave its line);
    * certainly infeasible (``no``): every valid candidate misses a constraint by more than 4x
      its bound, and no invalid candidate is unsure (might exist exactly);
    * the choice: the accepted candidate nearest the target (first on ties); where none is
      accepted, the candidate with the smallest normalised violation :math:`\max r/E`.

    A loop instead of ``(n, C, K)`` numpy temporaries (measured 5-10x faster at K = 8).
    """
    n, nc = x.shape
    k = ax.shape[1]
    f = _CERT_FACTOR
    uu = _U
    gb = _GAMMA_B
    um2 = u_max * u_max
    for i in range(n):
        best = np.inf
        bi = -1
        bestv = np.inf
        bv = 0
        any_clear = False
        all_miss = True
        for c in range(nc):
            if not valid[i, c]:
                if unsure[i, c]:
                    all_miss = False
                continue
            xc = x[i, c]
            yc = y[i, c]
            rc = rho[i, c]
            accept = True
            lines_clear = True
            miss = False
            vmax = -np.inf
            shrink = 16 * uu * (abs(xc) + abs(yc))
            for j in range(k):
                if on[c, j] or not g[i, j]:
                    continue
                na = math.sqrt(ax[i, j] * ax[i, j] + ay[i, j] * ay[i, j])
                r = b[i, j] - (ax[i, j] * xc + ay[i, j] * yc)
                e = na * rc + gb * bscale[i, j] + 8 * uu * (abs(ax[i, j] * xc) + abs(ay[i, j] * yc))
                tol = 0.0 if c == 0 else e
                if not (r <= tol):
                    accept = False
                if not (r < -f * (e + na * shrink)):
                    lines_clear = False
                if r > f * e:
                    miss = True
                vmax = max(vmax, r / max(e, 1e-300))
            disk_clear = True
            if norm_bound and not on_circle[c]:
                n2 = xc * xc + yc * yc
                dres = n2 - um2
                derr = 2 * u_max * rc + rc * rc + 16 * uu * (n2 + um2)
                dtol = 16 * uu * um2 if c == 0 else derr
                if not (dres <= dtol):
                    accept = False
                disk_clear = (dres < -f * derr) or (c == 0 and dres <= 16 * uu * um2)
                if dres > f * derr:
                    miss = True
                vmax = max(vmax, dres / max(derr, 1e-300))
            if (not unsure[i, c]) and lines_clear and disk_clear:
                any_clear = True
            if not miss:
                all_miss = False
            if accept:
                dist = (xc - tx[i]) ** 2 + (yc - ty[i]) ** 2
                if dist < best:
                    best = dist
                    bi = c
            if vmax < bestv:
                bestv = vmax
                bv = c
        p_ = bi if bi >= 0 else bv
        pick[i] = p_
        yes[i] = any_clear
        no[i] = all_miss
        # Tight constraints at the choice: by construction, or within their bound E.
        xc = x[i, p_]
        yc = y[i, p_]
        rc = rho[i, p_]
        for j in range(k):
            if on[p_, j]:
                active[i, j] = True
            elif g[i, j]:
                na = math.sqrt(ax[i, j] * ax[i, j] + ay[i, j] * ay[i, j])
                r = b[i, j] - (ax[i, j] * xc + ay[i, j] * yc)
                e = na * rc + gb * bscale[i, j] + 8 * uu * (abs(ax[i, j] * xc) + abs(ay[i, j] * yc))
                active[i, j] = abs(r) <= e
            else:
                active[i, j] = False
        if norm_bound:
            if on_circle[p_]:
                norm_active[i] = True
            else:
                n2 = xc * xc + yc * yc
                norm_active[i] = abs(n2 - um2) <= 2 * u_max * rc + rc * rc + 16 * uu * (n2 + um2)
        else:
            norm_active[i] = False


def _select(c: _Cands, ax: FloatArray, ay: FloatArray, b: FloatArray, bscale: FloatArray, g: BoolArray,
            tx: FloatArray, ty: FloatArray, u_max: float, norm_bound: bool) -> tuple[Any, ...]:
    """Run :func:`_select_kernel` on one chunk: (pick, yes, no, active, norm_active)."""
    n, k = ax.shape
    pick = np.zeros(n, np.intp)
    yes = np.zeros(n, bool)
    no = np.zeros(n, bool)
    active = np.zeros((n, k), bool)
    norm_active = np.zeros(n, bool)
    _select_kernel(np.ascontiguousarray(c.x), np.ascontiguousarray(c.y), np.ascontiguousarray(c.rho), c.valid,
                   c.unsure, c.on, c.on_circle, ax, ay, b, bscale, g, np.ascontiguousarray(tx),
                   np.ascontiguousarray(ty), float(u_max), bool(norm_bound), pick, yes, no, active, norm_active)
    return pick, yes, no, active, norm_active


def _chunk_eval(pf: FloatArray, vf: FloatArray, tf: FloatArray, centres: FloatArray, radii: FloatArray,
                prm: FilterParams, norm_bound: bool) -> tuple[Any, ...]:
    ax, ay, b, bscale = _coefficients(pf, vf, centres, radii, prm.lam)
    with np.errstate(over="ignore", invalid="ignore", divide="ignore"):
        g = (ax * ax + ay * ay) >= prm.eps  # the safeguard (16), per obstacle, on the float ||A||^2
        c = _candidates(ax, ay, b, bscale, g, tf[:, 0], tf[:, 1], prm.u_max, norm_bound)
        sel = _select(c, ax, ay, b, bscale, g, tf[:, 0], tf[:, 1], prm.u_max, norm_bound)
    return g, c, sel


# ---- exact feasibility ---------------------------------------------------------------------


def _feasible_exact(p: tuple[float, float], v: tuple[float, float], centres: FloatArray, radii: FloatArray,
                    g: NDArray[np.bool_], prm: FilterParams, norm_bound: bool) -> bool:
    r"""Nonemptiness of the constraint set of one state, from the exact rational inputs.

    Target 0: candidates 0, :math:`b_k A_k/\|A_k\|^2`, the vertices (all rational, decided with
    :class:`~fractions.Fraction`, disk included via :math:`\|c\|^2 \le U^2`), and with the disk the
    line-circle points (irrational: decided at 256 bits, ties within 2^-200 relative counted feasible).
    ``g`` is the float safeguard mask, part of the problem's definition.
    """
    F = Fraction
    lam, r_all = F(prm.lam), [F(float(r)) for r in radii]
    rows = []
    for k in np.flatnonzero(g):
        dx = F(float(p[0])) - F(float(centres[k, 0]))
        dy = F(float(p[1])) - F(float(centres[k, 1]))
        rows.append(formulas.ecbf_coefficients(dx, dy, F(float(v[0])), F(float(v[1])), lam, r_all[k]))
    umax2 = F(prm.u_max) ** 2

    def ok(x: Fraction, y: Fraction, skip: tuple[int, ...]) -> bool:
        if norm_bound and x * x + y * y > umax2:
            return False
        return all(ax * x + ay * y >= b for i, (ax, ay, b) in enumerate(rows) if i not in skip)

    if ok(F(0), F(0), ()):
        return True
    for i, (ax, ay, b) in enumerate(rows):
        a2 = ax * ax + ay * ay
        if a2 != 0 and ok(b * ax / a2, b * ay / a2, (i,)):
            return True
    for i in range(len(rows)):
        for j in range(i + 1, len(rows)):
            (axi, ayi, bi), (axj, ayj, bj) = rows[i], rows[j]
            det = axi * ayj - ayi * axj
            if det != 0 and ok((bi * ayj - bj * ayi) / det, (axi * bj - axj * bi) / det, (i, j)):
                return True
    if not norm_bound:
        return False
    with mpmath.workprec(_MP_BITS):
        tiny = mpmath.mpf(2) ** -200
        m = [(mpmath.mpf(ax.numerator) / ax.denominator, mpmath.mpf(ay.numerator) / ay.denominator,
              mpmath.mpf(b.numerator) / b.denominator) for ax, ay, b in rows]
        um = mpmath.mpf(prm.u_max)
        for i, (ax, ay, b) in enumerate(m):
            a2 = ax * ax + ay * ay
            if a2 == 0:
                continue
            tau2 = um * um - b * b / a2
            if tau2 < 0:
                continue
            na = mpmath.sqrt(a2)
            for sgn in (1, -1):
                x = b / a2 * ax - sgn * mpmath.sqrt(tau2) * ay / na
                y = b / a2 * ay + sgn * mpmath.sqrt(tau2) * ax / na
                if all(bx * x + by * y - bb >= -tiny * (abs(bb) + abs(bx * x) + abs(by * y) + 1)
                       for jx, (bx, by, bb) in enumerate(m) if jx != i):
                    return True
    return False


def multi_feasible(p: ArrayLike, v: ArrayLike, obstacles: Sequence[Obstacle], params: FilterParams | None = None,
                   *, norm_bound: bool = False) -> BoolArray:
    r"""Whether :math:`\{u : A_k u \ge b_k,\ k \in G\}` [:math:`\cap \{\|u\| \le U_{\max}\}`] is nonempty.

    Decided for the exact rational values of the float inputs: a float decision where every
    candidate's margin exceeds 4x its error bound (module docstring), otherwise exactly in
    rational arithmetic for the half-planes, and for the line-circle points (with
    ``norm_bound``, whose square root is irrational) at 256 bits with ties within
    :math:`2^{-200}` relative counted feasible. With one obstacle and ``norm_bound`` this is
    Proposition II.4's test (18); without the disk a single guarded half-plane is always
    nonempty. The safeguard set :math:`G` (16) is decided on the float :math:`\|A_k\|^2`, as
    the single-obstacle filter decides it.

    Parameters
    ----------
    p, v
        Shape ``(..., 2)``, broadcast.
    obstacles
        The obstacles.
    params
        ``lam``, ``u_max``, ``eps`` (its obstacle fields are not used).
    norm_bound
        Include the actuation disk (2).

    Returns
    -------
    ndarray of bool, shape ``(...)``
    """
    prm = FilterParams() if params is None else params
    centres, radii = _check_obstacles(obstacles)
    lead, (pf, vf) = broadcast_vectors(p=p, v=v)
    n = pf.shape[0]
    out = np.empty(n, bool)
    step = _chunk_rows(len(radii), norm_bound)
    zero = np.zeros((min(n, step), 2))
    for s in range(0, n, step):
        sl = slice(s, min(s + step, n))
        m = sl.stop - sl.start
        g, _, (_, yes, no, _, _) = _chunk_eval(pf[sl], vf[sl], zero[:m], centres, radii, prm, norm_bound)
        out[sl] = yes
        for i in np.flatnonzero(~yes & ~no):
            r = sl.start + i
            out[r] = _feasible_exact(tuple(pf[r]), tuple(vf[r]), centres, radii, g[i], prm, norm_bound)
    return out.reshape(lead)[()]


# ---- the filter ----------------------------------------------------------------------------


def multi_filter(p: ArrayLike, v: ArrayLike, u_nom: ArrayLike, obstacles: Sequence[Obstacle],
                 params: FilterParams | None = None, *, norm_bound: bool = False) -> MultiFilterResult:
    r"""Exact minimiser of :math:`\|u - \operatorname{sat}(u_{nom})\|^2` over every obstacle's ECBF half-plane.

    .. math::
        \min_u \|u - \tilde u\|^2 \quad \text{s.t.} \quad A_k u \ge b_k \ (k : \|A_k\|^2 \ge \epsilon),
        \quad [\|u\| \le U_{\max}]

    eqs. (11)-(13), the safeguard (16) per obstacle, and with ``norm_bound=True`` the
    joint problem (17) generalised to K obstacles: the "active-set argument" of the
    paper's lines 164 and 294, made exact in the plane (module docstring). With one
    obstacle and no disk the result equals :func:`cbfverify.safety_filter` bit for bit
    (the projection candidate uses the arithmetic of :func:`cbfverify.formulas.projection_step`,
    and :math:`\tilde u` is tested by the same float comparison); values compare equal, with
    only the sign of a zero possibly differing.

    Parameters
    ----------
    p, v, u_nom
        Shape ``(..., 2)``, broadcast.
    obstacles
        The obstacles (K >= 1; O(K^2) candidates per state).
    params
        ``lam``, ``u_max`` and ``eps``; its ``obstacle_center`` / ``obstacle_radius`` are not used.
    norm_bound
        Also impose :math:`\|u\| \le U_{\max}` (2).

    Returns
    -------
    MultiFilterResult
        ``u`` is NaN and ``feasible`` False exactly where the constraint set is empty
        (decided as :func:`multi_feasible` decides it; never a silent fallback).

    Raises
    ------
    InvalidShape, NonFiniteInput, InvalidType, InvalidArgument
        Bad arrays or obstacles; coefficients beyond the float64 range.
    """
    prm = FilterParams() if params is None else params
    centres, radii = _check_obstacles(obstacles)
    lead, (pf, vf, uf) = broadcast_vectors(p=p, v=v, u_nom=u_nom)
    n, k = pf.shape[0], len(radii)
    tf = saturate(uf, prm.u_max)  # (13), the reference's own kernel
    u = np.full((n, 2), np.nan)
    feas = np.zeros(n, bool)
    active = np.zeros((n, k), bool)
    norm_active = np.zeros(n, bool)
    bound = np.full(n, np.nan)
    step = _chunk_rows(k, norm_bound)
    for s in range(0, n, step):
        sl = slice(s, min(s + step, n))
        g, c, (pick, yes, no, act, nact) = _chunk_eval(pf[sl], vf[sl], tf[sl], centres, radii, prm, norm_bound)
        rows = np.arange(sl.stop - sl.start)
        ok = yes.copy()
        # Certainly infeasible where every candidate misses: were the set nonempty, the
        # projection of u~ onto it would be one of these candidates and feasible.
        for i in np.flatnonzero(~yes & ~no):
            r = sl.start + i
            ok[i] = _feasible_exact(tuple(pf[r]), tuple(vf[r]), centres, radii, g[i], prm, norm_bound)
        ok &= c.valid[rows, pick]
        feas[sl] = ok
        u[sl, 0] = np.where(ok, c.x[rows, pick], np.nan)
        u[sl, 1] = np.where(ok, c.y[rows, pick], np.nan)
        bound[sl] = np.where(ok, c.rho[rows, pick], np.nan)
        active[sl] = ok[:, None] & act
        norm_active[sl] = ok & nact
    return MultiFilterResult(u=u.reshape(*lead, 2), feasible=feas.reshape(lead), active=active.reshape(*lead, k),
                             norm_active=norm_active.reshape(lead), error_bound=bound.reshape(lead))


def sequential_filter(p: ArrayLike, v: ArrayLike, u_nom: ArrayLike, obstacles: Sequence[Obstacle],
                      params: FilterParams | None = None) -> FloatArray:
    r"""The naive composition: saturate (13), then project (14)/(16) onto each obstacle's half-plane in turn.

    .. math::
        u_0 = \operatorname{sat}(u_{nom}), \qquad u_k = u_{k-1} + \max\left(0,
        \frac{b_k - A_k u_{k-1}}{\|A_k\|^2}\right) A_k^\top \quad (\|A_k\|^2 \ge \epsilon)

    This is what a user might write from the single-obstacle filter. It is *not* the
    solution of the K-obstacle QP: a later projection can undo an earlier one (see the
    ``remark-II-multi`` row of ``cbfverify verify``). With one obstacle it equals
    :func:`cbfverify.safety_filter`.

    Returns
    -------
    ndarray, shape ``(..., 2)``
    """
    prm = FilterParams() if params is None else params
    centres, radii = _check_obstacles(obstacles)
    lead, (pf, vf, uf) = broadcast_vectors(p=p, v=v, u_nom=u_nom)
    ax, ay, b, _ = _coefficients(pf, vf, centres, radii, prm.lam)
    t = saturate(uf, prm.u_max)
    ux, uy = t[:, 0].copy(), t[:, 1].copy()
    with np.errstate(over="ignore", invalid="ignore"):
        for j in range(len(radii)):
            # formulas.projection_step, written with np.where for arrays (same operations, same order).
            a2 = ax[:, j] * ax[:, j] + ay[:, j] * ay[:, j]
            guarded = a2 >= prm.eps
            mu = (b[:, j] - (ax[:, j] * ux + ay[:, j] * uy)) / np.where(guarded, a2, 1.0)
            mu = np.where(mu > 0, mu, 0.0)
            mu = np.where(guarded, mu, 0.0)
            ux, uy = ux + mu * ax[:, j], uy + mu * ay[:, j]
    return np.stack([ux, uy], axis=-1).reshape(*lead, 2)
