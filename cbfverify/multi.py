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
Each computed candidate carries an a-priori error radius :math:`\rho` (first order in the
unit roundoff u, derived in :func:`_candidates`: rounding of its own formula, the rounding
of :math:`A_k, b_k` moving the lines, amplified by :math:`1/\sin\theta` at a vertex and by
:math:`U/\tau` at a chord end); each float residual :math:`b_j - A_j c` a bound :math:`E_j`.
These are first-order *estimates*, not rigorous bounds (no second-order terms; a safety
factor 4 is applied wherever a decision rests on them). :func:`_select_kernel` classifies
every candidate as surely feasible (every residual below :math:`-4E_j`), surely infeasible
(some residual above :math:`4E_j`) or ambiguous, takes the nearest candidate that is surely
feasible or passes the float test, and computes which candidates could still be the exact
minimiser (those not surely infeasible and not provably farther than the nearest surely
feasible one). Where one of them is a different point, where none is surely feasible, or
where the choice's error estimate exceeds :math:`2^{20}u\,S` (:math:`S = \|\tilde u\|_1 +
\|u\|_1 + \max_k B_k/\|A_k\| [+ U_{\max}]`, :math:`B_k` the magnitude sum of :math:`b_k`), the
state is solved exactly by :func:`_exact_select`: rational enumeration with the target
:math:`\tilde u` (half-planes), 256-bit mpmath for the irrational line-circle points, rounded
once. A float answer is never one that could be on the wrong side of a crossing.

Feasibility: a state is feasible in float only where a candidate clears every constraint by
more than :math:`4E_j`, infeasible only where every candidate misses some constraint by more
than :math:`4E_j`; the rest go to rational arithmetic (half-planes: exact) or to 256-bit mpmath
(line-circle points). This decision is exact for the half-plane problem, and for the disk up
to 256-bit ties, *provided* the first-order bounds hold with the factor 4 (what the
``multi-kkt`` row and the tests check, not a proof) and the state lies in the domain of
:func:`in_range` (magnitudes in :math:`[10^{-60}, 10^{60}]`). Outside it no float decision is
taken: :func:`multi_filter` and :func:`multi_feasible` solve such a state by the exact selection
(rational arithmetic, 256 bits for the line-circle points; milliseconds per state), with the
safeguard (16) decided on the correctly rounded :math:`\|A_k\|^2` as the single-obstacle
fallback decides it; :func:`sequential_filter` and :func:`multi_filter_halfplanes` refuse it.
Parameters for which the reference needs its strict kernels
(:func:`cbfverify._kernels.needs_strict`: ``u_max < 2**-480`` or ``eps < 2**-960``) are refused.

What is guaranteed
------------------
Pointwise feasibility of the constraint set and the optimal projection onto it, state by
state. Over time, in continuous time: the intersection of the second-order safe sets is
forward invariant *while the joint problem stays feasible* (``thm-multi``, ``proofs/multi.py``);
nothing keeps it feasible along the trajectory (``multi-squeeze`` maps where it is not).

Speed
-----
:func:`multi_filter` and :func:`multi_feasible` run the compiled kernel of
:mod:`cbfverify._multi_kernels` (candidates and selection in one numba loop, bit for bit the
numpy path kept as :func:`_multi_filter_numpy` / :func:`_multi_feasible_numpy`); the states it
flags go to the exact selection below, unchanged. One obstacle without the disk takes a fused
fast path (:func:`_single_fast`: saturation inside the kernel, no separate input scan), falling
back to the general path for any row it cannot settle. Two or more obstacles without the disk
first take the KKT-certified fast path of :mod:`cbfverify._multi_fast` (a few O(K) steps of a
dual active-set search per state, kept only where a certificate proves the candidate is the
minimiser; its proof is that module's docstring; from :data:`_QUICK_MIN_K` obstacles up, its
certificates up to the first dual step are first tried by the cheaper residuals of
:mod:`cbfverify._multi_quick`, certified the same way, and the rows the search leaves are tested
for an empty set over every triple of lines), and the rows it cannot certify go to ``multi_rows`` and then,
as before, to the exact selection (:func:`_fast_then_rows`). With the
disk the same fast path runs on the half-plane problem (a relaxation of the disk problem) and
:mod:`cbfverify._multi_disk` keeps its answer where it is provably the disk problem's too (inside
the disk, the saturated command on its circle, a line-circle point, or a set that one line
empties). Certified rows agree with the numpy path within the two error bounds, not bit for bit.
:func:`multi_feasible`
with K >= 2 runs the same fast path with the target 0 (whose answer is the half-plane set's point
of least norm: inside the disk, feasible; surely outside, infeasible) and the general kernel on
the rows it flags; its answers are the same booleans.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Mapping, Sequence
from collections.abc import Set as AbstractSet
from dataclasses import dataclass
from fractions import Fraction
from typing import Any

import mpmath
import numba
import numpy as np
from numpy.typing import ArrayLike, NDArray

from cbfverify import _canary, _multi_disk, _multi_fast, _multi_kernels, _multi_quick, formulas
from cbfverify._arrays import _short, broadcast_vectors, real_array
from cbfverify._kernels import needs_strict
from cbfverify.errors import InvalidArgument, InvalidParameter, InvalidType, NonFiniteInput, VerificationError
from cbfverify.filters import saturate
from cbfverify.params import FilterParams, _centre, _positive_finite, resolve_params
from cbfverify.rounding import UNIT_ROUNDOFF, b_error_bound, gamma

__all__ = [
    "MultiFilterResult",
    "Obstacle",
    "candidate_count",
    "in_range",
    "multi_constraints",
    "multi_feasible",
    "multi_filter",
    "multi_filter_halfplanes",
    "obstacle_list",
    "sequential_filter",
]

FloatArray = NDArray[np.float64]
BoolArray = NDArray[np.bool_]

_U = UNIT_ROUNDOFF
# b of eq. (12) takes <= 9 roundings on its path, d = p - p_k included (rounding.b_error_bound);
# 12 keeps 3 more for the evaluation of the scale B itself (a sum of three rounded terms).
_GAMMA_B = gamma(12)
# Safety factor between the first-order bounds rho/E and the float decisions that claim
# exactness: a decision is taken in float only with a margin of 4x the bound.
_CERT_FACTOR = 4.0
# Float answers are kept only where their error estimate is at most _EXACT_REL u S, with
# S = |u~|_1 + |u|_1 + max_k B_k/||A_k|| [+ U_max] the data's scale (module docstring): 2^20 u
# ~ 2.3e-10 admits vertices up to 1/sin(theta) ~ 1e4 and chords not within ~1e-5 of tangency
# in float (random scenes: no row goes exact), and sends the rest to the exact selection.
_EXACT_REL = 2.0**20
# Rows per chunk: at most 4096, and (rows x candidates x K) at most 2^21 elements (16 MB per
# float array), so that memory stays bounded for any K (K = 8 with the disk: 4096 rows).
_CHUNK = 4096
_CHUNK_ELEMENTS = 2**21


# mpmath precision of the line-circle fallback: the decision is at 256 bits, far below
# the float64 rounding it arbitrates (2^-53); a tie within 2^-200 is counted feasible.
_MP_BITS = 256
# The largest finite float64: an exact answer beyond the range is returned as it (_rounded).
_FMAX = 1.7976931348623157e308


def _chunk_rows(k: int, norm_bound: bool) -> int:
    """Rows per chunk for ``k`` obstacles: (rows x candidates x K) within _CHUNK_ELEMENTS, 16..4096 rows."""
    return max(16, min(_CHUNK, _CHUNK_ELEMENTS // (candidate_count(k, norm_bound=norm_bound) * k)))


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
        If the centre is not a pair of finite numbers or the radius is not positive finite (a
        Python integer beyond the float64 range included). The message names the field,
        ``center`` or ``radius``.
    InvalidParameterType
        If the radius or a component of the centre is not a real number (a string, a complex
        number, a boolean): both an :class:`~cbfverify.errors.InvalidParameter` and an
        :class:`~cbfverify.errors.InvalidType`.
    """

    center: tuple[float, float]
    radius: float

    def __post_init__(self) -> None:
        # FilterParams' own field validators, so that both accept exactly the same values, but
        # called with this class' field names: through FilterParams the message said
        # "obstacle_radius=-1", an argument Obstacle does not have. The radius first, as
        # FilterParams checks it before the centre.
        try:
            radius = _positive_finite("radius", self.radius)
            center = _centre(self.center, "center")
        except InvalidParameter as err:  # the same class (InvalidParameterType for a non-real), the obstacle named
            raise type(err)(f"Obstacle(center={_short(self.center)}, radius={_short(self.radius)}): {err}") from None
        object.__setattr__(self, "center", center)
        object.__setattr__(self, "radius", radius)

    @classmethod
    def from_params(cls, params: FilterParams) -> Obstacle:
        """The obstacle of a single-obstacle :class:`FilterParams`."""
        return cls(params.obstacle_center, params.obstacle_radius)


@dataclass(frozen=True, slots=True)
class MultiFilterResult:
    r"""Result of :func:`multi_filter`; arrays over the leading shape ``(...)`` of the inputs.

    For a single state (leading shape ``()``) ``feasible``, ``norm_active`` and ``error_bound`` are
    numpy scalars (``np.bool_``, ``np.float64``), as :func:`cbfverify.is_feasible` returns, not 0-d arrays.

    Attributes
    ----------
    u
        ``(..., 2)`` the minimiser; NaN where the constraint set is empty.
    feasible
        ``(...)`` whether the constraint set is nonempty (decided as :func:`multi_feasible`
        decides it).
    active
        ``(..., K)`` constraints tight at ``u`` (within their rounding bound); False where infeasible.
    norm_active
        ``(...)`` the disk :math:`\|u\| \le U_{\max}` is tight at ``u`` (only with ``norm_bound``), in the
        same sense: ``u`` is on the circle within the chosen candidate's rounding radius (so a
        saturated command, on the circle up to the roundings of (13), is tight). Where a row is
        solved exactly (``error_bound`` then the rounding's :math:`u\|u\|_1 + 2^{-1073}`),
        ``active`` and ``norm_active`` are those of the exact minimiser, which may find the float
        command a rounding inside the circle.
    error_bound
        ``(...)`` an *estimate* of :math:`\|u - u^\star\|` (NaN where infeasible): first order
        in the unit roundoff, not a rigorous bound. For a float answer it is the largest
        distance from ``u`` to a candidate that could still be the minimiser, plus that
        candidate's first-order radius :math:`\rho`; a float answer is kept only where this is at
        most :math:`2^{20}u\,S` (:data:`_EXACT_REL`, ``S`` the data's scale), otherwise the row is
        solved exactly and the value is the rounding of the exact answer, :math:`u\|u\|_1` (plus
        twice the smallest subnormal), infinite where a component of the exact answer lies beyond
        the float64 range (``u`` then holds the largest finite float64 of its sign).
    """

    u: FloatArray
    feasible: BoolArray
    active: BoolArray
    norm_active: BoolArray
    error_bound: FloatArray

    def __post_init__(self) -> None:
        lead = self.feasible.shape
        if (self.u.shape != (*lead, 2) or self.active.shape[:-1] != lead or self.norm_active.shape != lead
                or self.error_bound.shape != lead):
            raise InvalidArgument("MultiFilterResult fields have inconsistent shapes")
        if lead == ():
            _single_scalars(self)

    @classmethod
    def _trusted(cls, u: FloatArray, feasible: BoolArray, active: BoolArray, norm_active: BoolArray,
                 error_bound: FloatArray) -> MultiFilterResult:
        """Private: the result of arrays whose shapes the caller built consistent, without re-checking them.

        For :func:`_single_fast` only, whose five arrays are reshapes of kernel outputs over one
        leading shape by construction (``tests/test_multi_kernel.py`` rebuilds its results with the
        public, validating constructor). Saves ``__post_init__`` and the frozen ``__init__``: ~1 us
        per call, 1 ns per state at n = 1000. The instance is the same frozen dataclass.
        """
        self = object.__new__(cls)
        for name, value in (("u", u), ("feasible", feasible), ("active", active), ("norm_active", norm_active),
                            ("error_bound", error_bound)):
            object.__setattr__(self, name, value)
        if feasible.ndim == 0:
            _single_scalars(self)
        return self

    def check(self) -> None:
        """Self-check of the invariants: NaN exactly where infeasible, nothing active there, estimates >= 0.

        Raises
        ------
        InvalidArgument
            If an invariant fails.
        """
        f = self.feasible
        fin = np.isfinite(self.u).all(axis=-1)
        if not np.array_equal(fin, f) or np.isfinite(self.u[~f]).any():
            raise InvalidArgument("MultiFilterResult: u must be finite exactly where feasible (NaN elsewhere)")
        if self.active[~f].any() or self.norm_active[~f].any():
            raise InvalidArgument("MultiFilterResult: no constraint may be active where infeasible")
        if not (self.error_bound[f] >= 0).all() or not np.isnan(self.error_bound[~f]).all():
            raise InvalidArgument("MultiFilterResult: error_bound must be >= 0 where feasible, NaN elsewhere")


def _single_scalars(res: MultiFilterResult) -> None:
    """A single state's ``feasible``, ``norm_active``, ``error_bound`` as numpy scalars, not 0-d arrays.

    The convention of :func:`cbfverify.is_feasible` and of every per-state output of one state.
    """
    for name in ("feasible", "norm_active", "error_bound"):
        object.__setattr__(res, name, np.asarray(getattr(res, name))[()])


def obstacle_list(obstacles: Obstacle | Sequence[Obstacle]) -> list[Obstacle]:
    """The obstacles as a list, validated as every function of this module takes them.

    One :class:`Obstacle` stands for a list of one.

    Raises
    ------
    InvalidType
        Not a sequence, an unordered collection (a set, a mapping: ``active[..., k]`` refers to
        ``obstacles[k]``, which a set's iteration order does not fix), or an element that is not an
        :class:`Obstacle`.
    InvalidArgument
        No obstacle.
    """
    if isinstance(obstacles, Obstacle):
        return [obstacles]
    if isinstance(obstacles, AbstractSet | Mapping):
        raise InvalidType(f"obstacles is a {type(obstacles).__name__}, which has no order: give a list or tuple "
                          "(active[..., k] refers to obstacles[k])")
    try:
        obs = list(obstacles)
    except TypeError:
        raise InvalidType(f"obstacles={obstacles!r} must be a sequence of Obstacle") from None
    if not obs:
        raise InvalidArgument("obstacles must contain at least one Obstacle")
    for k, o in enumerate(obs):
        if not isinstance(o, Obstacle):
            raise InvalidType(f"obstacles[{k}]={o!r} must be a cbfverify.multi.Obstacle")
    return obs


def _check_obstacles(obstacles: Obstacle | Sequence[Obstacle]) -> tuple[FloatArray, FloatArray]:
    obs = obstacle_list(obstacles)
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
        # The magnitude sum B of b (rounding.b_error_bound, whose gamma_9 already counts the
        # rounding of d = p - p_k; its (20 + 8 lam + 3 lam^2) eta underflow term, divided back, only enlarges B).
        bscale = b_error_bound(dx, dy, vx, vy, lam, radii[None, :]) / gamma(9)
    if not (np.isfinite(b).all() and np.isfinite(bscale).all() and np.isfinite(ax * ax + ay * ay).all()):
        # The single-obstacle filter recomputes such states at 256 bits; this module has no
        # extended-range fallback, so it refuses them explicitly rather than return garbage.
        raise InvalidArgument("a state's ECBF coefficients overflow float64 (|p - p_k| or |v| beyond ~1e153); "
                              "cbfverify.multi has no extended-range fallback")
    return np.asarray(ax, dtype=np.float64), np.asarray(ay, dtype=np.float64), b, bscale


# The accepted domain (:func:`in_range`). The candidates' formulas multiply up to four data
# magnitudes (b_k^2 in the chord ends, with b ~ |d|^2, |v|^2; b_i a_j in a vertex numerator) and
# the error bounds have no underflow terms: with every nonzero |p - p_k|, |v| component, radius,
# lam and U_max in [1e-60, 1e60] and the scale B_k of b_k in [1e-120, 1e120], every product the
# module forms stays within [1e-240, 1e240] (normal float64, 2.2e-308..1.8e308), or is a
# cancellation whose absolute error the bounds already carry (gamma_12 B_k >= 1e-135, far above
# the subnormal spacing 4.9e-324), and squared distances of candidates stay finite. (The
# half-plane path alone would allow ~1e-100..1e100; b^2 in the disk's chord ends needs this.)
_LO = 1e-60
_HI = 1e60


def _check_params_domain(params: FilterParams, *, see: str) -> None:
    """Refuse ``lam`` or ``u_max`` outside [_LO, _HI] (InvalidParameter), naming the keyword and the CLI option.

    Outside it :func:`in_range` is False for every state, so a caller that filters with it (or a
    filter without the extended-range fallback) would refuse a grid state, blaming the state, not
    the parameter. ``see`` is the document the message points to. Used before any work by the
    several-obstacle Monte Carlo (:func:`cbfverify.montecarlo.limits.check_field_protocol`), the
    scene map (:class:`cbfverify.field_maps.FieldMapSpec`) and the several-obstacle benchmark.
    """
    for name, flag, val in (("lam", "--lam", params.lam), ("u_max", "--u-max", params.u_max)):
        if not _LO <= val <= _HI:
            raise InvalidParameter(f"{name}={val:g} is outside [{_LO:g}, {_HI:g}], the domain of the several-obstacle "
                                   f"filters (cbfverify.multi.in_range); give {flag} a value inside it ({see})")


def _in_range_mask(pf: FloatArray, vf: FloatArray, centres: FloatArray, radii: FloatArray,
                   prm: FilterParams) -> BoolArray:
    dx = pf[:, 0:1] - centres[None, :, 0]
    dy = pf[:, 1:2] - centres[None, :, 1]
    vx, vy = vf[:, 0:1], vf[:, 1:2]

    def mag_ok(a: Any) -> Any:
        m = np.abs(a)
        return (m == 0) | ((m >= _LO) & (m <= _HI))

    with np.errstate(over="ignore", invalid="ignore", under="ignore"):
        ok = mag_ok(dx) & mag_ok(dy) & mag_ok(vx) & mag_ok(vy)
        bscale = b_error_bound(dx, dy, vx, vy, prm.lam, radii[None, :]) / gamma(9)
        ok = ok & (bscale >= _LO**2) & (bscale <= _HI**2)
    par = all(_LO <= float(x) <= _HI for x in (prm.lam, prm.u_max, *radii))
    return np.asarray(np.asarray(ok).all(axis=1) & par, dtype=np.bool_)


def in_range(p: ArrayLike, v: ArrayLike, obstacles: Obstacle | Sequence[Obstacle],
             params: FilterParams | None = None) -> BoolArray:
    r"""Whether each state lies in the domain where this module's error bounds hold.

    The domain: every component of :math:`p - p_k` and :math:`v` is 0 or of magnitude in
    :math:`[10^{-60}, 10^{60}]`, every radius, ``lam`` and ``u_max`` in that range, and the
    magnitude sum :math:`B_k` of :math:`b_k` (:func:`cbfverify.rounding.b_error_bound`) in
    :math:`[10^{-120}, 10^{120}]`. There no product the candidates' formulas form overflows or
    underflows beyond what the bounds carry. :func:`multi_filter` and :func:`multi_feasible`
    solve a state outside it exactly (the exact selection: correct at any magnitude, but
    milliseconds per state instead of nanoseconds); :func:`sequential_filter` and
    :func:`multi_filter_halfplanes` raise :class:`~cbfverify.errors.InvalidArgument` for a batch with
    a state outside it (they have no extended-range fallback); callers filter with this mask first.

    Parameters
    ----------
    p, v
        Shape ``(..., 2)``, broadcast.
    obstacles
        The obstacles.
    params
        ``lam`` and ``u_max`` (its obstacle fields are not used).

    Returns
    -------
    ndarray of bool, shape ``(...)``

    Raises
    ------
    InvalidShape
        An array whose last axis is not of length 2, or leading axes that do not broadcast.
    NonFiniteInput
        A NaN or infinite entry (a state is finite or refused; never False for it).
    InvalidType
        A non-real entry (string, boolean, complex, masked), ``params`` not a
        :class:`~cbfverify.params.FilterParams`, or ``obstacles`` not a sequence of :class:`Obstacle`.
    InvalidArgument
        No obstacle, or an entry (a Python integer) beyond the float64 range.
    """
    prm = resolve_params(params)
    centres, radii = _check_obstacles(obstacles)
    lead, (pf, vf) = broadcast_vectors(p=p, v=v)
    return np.asarray(_in_range_mask(pf, vf, centres, radii, prm)).reshape(lead)[()]


def _check_flag(name: str, value: object) -> bool:
    """A keyword switch as a bool: ``norm_bound="False"`` is truthy, and would turn the disk on."""
    if not isinstance(value, bool | np.bool_):
        raise InvalidType(f"{name}={value!r} must be True or False")
    return bool(value)


def _check_strict(prm: FilterParams) -> None:
    """Refuse parameters that need the reference's strict kernels (InvalidParameter)."""
    if needs_strict(prm.u_max, prm.eps):
        raise InvalidParameter(f"u_max={prm.u_max!r}, eps={prm.eps!r}: parameters this extreme need the "
                               "reference's strict kernels (cbfverify._kernels.needs_strict); cbfverify.multi "
                               "requires u_max >= 2**-480 and eps >= 2**-960")


def _guard(p: FloatArray, v: FloatArray, centres: FloatArray, radii: FloatArray, prm: FilterParams) -> BoolArray:
    """The safeguard mask G (16) of one state, on the float ||A_k||^2 (as the kernels decide it)."""
    ax, ay, _, _ = _coefficients(p.reshape(1, 2), v.reshape(1, 2), centres, radii, prm.lam)
    return np.asarray(((ax * ax + ay * ay) >= prm.eps)[0], dtype=np.bool_)


def _check_domain(pf: FloatArray, vf: FloatArray, centres: FloatArray, radii: FloatArray,
                  prm: FilterParams) -> None:
    """Refuse strict parameters (InvalidParameter) and states outside :func:`in_range` (InvalidArgument)."""
    if needs_strict(prm.u_max, prm.eps):
        # The reference filter routes such parameters through its strict (underflow-flagging)
        # kernels and a 256-bit fallback; this module has neither, so it refuses them.
        raise InvalidParameter(f"u_max={prm.u_max!r}, eps={prm.eps!r}: parameters this extreme need the "
                               "reference's strict kernels (cbfverify._kernels.needs_strict); cbfverify.multi "
                               "requires u_max >= 2**-480 and eps >= 2**-960")
    ok = _in_range_mask(pf, vf, centres, radii, prm)
    if not ok.all():
        i = int(np.flatnonzero(~ok)[0])
        raise InvalidArgument(f"state {i} (p={pf[i].tolist()}, v={vf[i].tolist()}) or the parameters "
                              "(lam, u_max, radii) are outside the domain of cbfverify.multi: nonzero "
                              "|p - p_k|, |v| components, radii, lam, u_max in [1e-60, 1e60] and the scale of "
                              "b_k in [1e-120, 1e120]; filter the batch with cbfverify.multi.in_range")


def _dedupe(centres: FloatArray, radii: FloatArray) -> tuple[FloatArray, FloatArray, NDArray[np.intp]]:
    """Identical obstacles give identical rows (A_k, b_k): keep one of each (sorted), and the map back."""
    key = np.column_stack([centres, radii])
    k = len(key)
    # No two obstacles equal, the common case, by the pairwise test (~3 us at K = 8, where
    # np.unique takes ~30 us: ~0.6 ns per state at n = 50000, most of a call at n = 1). Where it
    # sees a pair equal, np.unique decides, as before (the values are finite: Obstacle checks).
    if k <= 256 and int((key[:, None, :] == key[None, :, :]).all(axis=2).sum()) == k:
        return centres, radii, np.arange(k, dtype=np.intp)
    uniq, inv = np.unique(key, axis=0, return_inverse=True)
    if len(uniq) == len(key):
        return centres, radii, np.arange(len(key), dtype=np.intp)
    return np.ascontiguousarray(uniq[:, :2]), np.ascontiguousarray(uniq[:, 2]), np.asarray(inv, np.intp).ravel()


def multi_constraints(p: ArrayLike, v: ArrayLike, obstacles: Obstacle | Sequence[Obstacle],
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
    InvalidShape
        An array whose last axis is not of length 2, or leading axes that do not broadcast.
    NonFiniteInput
        A NaN or infinite entry.
    InvalidType
        A non-real entry (string, boolean, complex, masked), ``params`` not a
        :class:`~cbfverify.params.FilterParams`, or ``obstacles`` not a sequence of :class:`Obstacle`.
    InvalidArgument
        No obstacle, an entry (a Python integer) beyond the float64 range, or coefficients beyond
        the float64 range (no extended-range fallback here, unlike :func:`cbfverify.ecbf_constraint`).
    """
    params = resolve_params(params)
    centres, radii = _check_obstacles(obstacles)
    lead, (pf, vf) = broadcast_vectors(p=p, v=v)
    ax, ay, b, _ = _coefficients(pf, vf, centres, radii, params.lam)
    k = len(radii)
    return np.stack([ax, ay], axis=-1).reshape(*lead, k, 2), b.reshape(*lead, k)


def candidate_count(k: int, *, norm_bound: bool = False) -> int:
    """Number of candidates for ``k`` constraints: ``1 + k + k(k-1)/2`` (+ ``2k`` with the disk).

    Raises
    ------
    InvalidType
        ``k`` is not an integer (a bool is not), or ``norm_bound`` not a bool.
    InvalidArgument
        ``k`` is negative.
    """
    if isinstance(k, bool | np.bool_) or not isinstance(k, int | np.integer):
        raise InvalidType(f"k={k!r} must be an integer (the number of constraints)")
    if k < 0:
        raise InvalidArgument(f"k={k!r} must be >= 0 (the number of constraints)")
    disk = _check_flag("norm_bound", norm_bound)
    k = int(k)
    return 1 + k + k * (k - 1) // 2 + (2 * k if disk else 0)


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
        dtau2 = 2 * np.abs(beta) * dbeta + dbeta * dbeta + 8 * u * (u_max * u_max + beta * beta)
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
                   norm_bound, pick, yes, no, exact, bound, active, norm_active):  # type: ignore[no-untyped-def]
    r"""Residuals, their bounds, a three-way classification, the choice and its error, one row at a time.

    For candidate c and constraint j (skipped where c lies on line j by construction or j is
    outside the guarded set G), the float residual :math:`r = b_j - A_j c` has the (first-order)
    bound :math:`E_j = \|A_j\|\rho_c + \gamma_{12}B_j + 8u(|A_{jx} c_x| + |A_{jy} c_y|)`: the
    candidate's error moves the residual by at most :math:`\|A_j\|\rho`, b's rounding by
    :math:`\gamma_{12} B`, and the dot product and difference take three roundings of terms
    bounded by the last sum. The disk residual :math:`\|c\|^2 - U^2` (not for chord ends, on the
    circle by construction) has the bound :math:`2U\rho + \rho^2 + 16u(\|c\|^2 + U^2)`.

    Each valid candidate is classified, with the safety factor :math:`f = 4` on every bound:

    * *surely feasible* (status 1): every residual :math:`r < -fE_j`, disk residual below
      :math:`-f` times its bound, and the candidate is not ``unsure``. The target :math:`\tilde u`
      (index 0) within :math:`16u\,U^2` outside the disk (the saturated :math:`\tilde u`) still
      qualifies when the shrunk point :math:`(1 - 16u)\tilde u` (inside the disk, moved by at most
      :math:`s = 16u\|\tilde u\|_1`) clears every line by :math:`f(E + \|A_j\|s)`; its error radius
      is then :math:`s` (the exact minimiser is within :math:`s` of :math:`\tilde u`);
    * *surely infeasible* (status -1): some residual above :math:`fE_j` (or the disk's);
    * *ambiguous* otherwise (status 2 if it passes the float test :math:`r \le 0`, 0 if not).

    The exact minimiser :math:`u^\star` is one of the exact candidates and none surely infeasible
    is it. With :math:`q` the nearest surely feasible candidate, :math:`u^\star` lies within
    :math:`\|q - \tilde u\| + \rho_q` of :math:`\tilde u`; so it is one of the *competitors*: the
    non-infeasible candidates :math:`c` with :math:`\|c - \tilde u\| - \rho_c \le \|q - \tilde u\| + \rho_q`.
    The choice is the nearest candidate of status 1 or 2 (first on ties); its error is at most
    ``bound`` :math:`= \max_c (\|c - \mathrm{choice}\| + \rho_c)` over the competitors. The row is
    flagged ``exact`` (resolved by :func:`_exact_select`) where a competitor is not the same point
    as the choice up to their radii (:math:`\|c - \mathrm{choice}\| > 2(\rho_c + \rho_{ch}) + 16u(\|c\|_1 +
    \|\mathrm{choice}\|_1)`), where no candidate is surely feasible but the row is not surely
    infeasible, or where a candidate that is invalid in float might exist exactly (``unsure``) and is
    not dominated (a vertex is dominated by a surely feasible projection onto one of its lines:
    that projection is at least as near). Exception: a single guarded half-plane without the disk
    keeps the single-obstacle filter's float decision (bit-equality with
    :func:`cbfverify.safety_filter`); its stated error :math:`\|w - \tilde u\| + \rho_w` is then small
    (at most the target's residual bound over :math:`\|A\|` plus :math:`2\rho_w`).

    ``yes``: some candidate surely feasible; ``no``: every valid candidate surely infeasible and
    none unsure. A loop instead of ``(n, C, K)`` numpy temporaries (measured 5-10x faster at K = 8).
    """
    n, nc = x.shape
    k = ax.shape[1]
    f = _CERT_FACTOR
    uu = _U
    gb = _GAMMA_B
    um2 = u_max * u_max
    st = np.empty(nc, np.int64)
    re = np.empty(nc)
    dist = np.empty(nc)
    for i in range(n):
        any_clear = False
        all_miss = True
        undominated_unsure = False
        ng = 0
        for j in range(k):
            if g[i, j]:
                ng += 1
        t1 = abs(tx[i]) + abs(ty[i])
        for c in range(nc):
            st[c] = -1
            re[c] = np.inf
            dist[c] = np.inf
            if not valid[i, c]:
                if unsure[i, c]:
                    all_miss = False
                continue
            xc = x[i, c]
            yc = y[i, c]
            rc = rho[i, c]
            shrink = 0.0
            dres = 0.0
            derr = 0.0
            if norm_bound and not on_circle[c]:
                n2 = xc * xc + yc * yc
                dres = n2 - um2
                derr = 2 * u_max * rc + rc * rc + 16 * uu * (n2 + um2)
                if c == 0 and not (dres < -f * derr):
                    shrink = 16 * uu * t1
            sure = not unsure[i, c]
            viol = False
            acc = True
            for j in range(k):
                if on[c, j] or not g[i, j]:
                    continue
                na = math.sqrt(ax[i, j] * ax[i, j] + ay[i, j] * ay[i, j])
                r = b[i, j] - (ax[i, j] * xc + ay[i, j] * yc)
                e = na * rc + gb * bscale[i, j] + 8 * uu * (abs(ax[i, j] * xc) + abs(ay[i, j] * yc))
                if not (r < -f * (e + na * shrink)):
                    sure = False
                if not (r <= f * e):
                    viol = True
                if not (r <= 0):
                    acc = False
            if norm_bound and not on_circle[c]:
                if c == 0:
                    # The saturated target: inside up to 16u U^2, or its shrunk point is.
                    if not (dres <= 16 * uu * um2):
                        sure = False
                        acc = False
                        viol = True
                else:
                    if not (dres < -f * derr):
                        sure = False
                    if not (dres <= f * derr):
                        viol = True
                    if not (dres <= 0):
                        acc = False
            if not viol:
                all_miss = False
            re[c] = rc + shrink
            dist[c] = math.sqrt((xc - tx[i]) ** 2 + (yc - ty[i]) ** 2)
            if viol:
                st[c] = -1
            elif sure:
                st[c] = 1
                any_clear = True
            elif acc:
                st[c] = 2
            else:
                st[c] = 0
        # Invalid candidates that might exist exactly: dominated or not.
        for c in range(nc):
            if valid[i, c] or not unsure[i, c]:
                continue
            dom = False
            if not on_circle[c]:
                for j in range(k):
                    if on[c, j] and st[1 + j] == 1:
                        dom = True
            if not dom:
                undominated_unsure = True
        q = -1
        ch = -1
        for c in range(nc):
            if st[c] == 1 and (q < 0 or dist[c] < dist[q]):
                q = c
            if (st[c] == 1 or st[c] == 2) and (ch < 0 or dist[c] < dist[ch]):
                ch = c
        yes[i] = any_clear
        no[i] = all_miss and not any_clear
        single = (ng <= 1) and not norm_bound
        need = False
        bnd = np.inf
        if ch < 0:
            ch = 0
            need = not no[i]
        else:
            xh = x[i, ch]
            yh = y[i, ch]
            bnd = re[ch]
            reach = np.inf
            if q >= 0:
                reach = dist[q] + re[q] + 4 * uu * (t1 + abs(x[i, q]) + abs(y[i, q]))
            else:
                need = True
            for c in range(nc):
                if st[c] < 0 or c == ch:
                    continue
                if dist[c] - re[c] > reach:
                    continue
                dd = math.sqrt((x[i, c] - xh) ** 2 + (y[i, c] - yh) ** 2)
                bnd = max(bnd, dd + re[c])
                if dd > 2 * (re[c] + re[ch]) + 16 * uu * (abs(x[i, c]) + abs(y[i, c]) + abs(xh) + abs(yh)):
                    need = True
            if undominated_unsure:
                need = True
            # An answer whose error estimate exceeds 2^20 u S (ill-conditioned vertex, near
            # tangency) is computed exactly instead: every float answer is then accurate to a
            # conditioning-free multiple of the data's scale S.
            sc = abs(tx[i]) + abs(ty[i]) + abs(xh) + abs(yh)
            for j in range(k):
                if g[i, j]:
                    sc = max(sc, bscale[i, j] / math.sqrt(ax[i, j] * ax[i, j] + ay[i, j] * ay[i, j]))
            if norm_bound:
                sc += u_max
            if not (bnd <= _EXACT_REL * uu * sc):
                need = True
        if single:
            need = False
        exact[i] = need
        pick[i] = ch
        bound[i] = bnd
        # Tight constraints at the choice: by construction, or within their bound E.
        xc = x[i, ch]
        yc = y[i, ch]
        rc = re[ch]
        for j in range(k):
            if on[ch, j] and g[i, j]:
                active[i, j] = True
            elif g[i, j]:
                na = math.sqrt(ax[i, j] * ax[i, j] + ay[i, j] * ay[i, j])
                r = b[i, j] - (ax[i, j] * xc + ay[i, j] * yc)
                e = na * rc + gb * bscale[i, j] + 8 * uu * (abs(ax[i, j] * xc) + abs(ay[i, j] * yc))
                active[i, j] = abs(r) <= e
            else:
                active[i, j] = False
        if norm_bound:
            if on_circle[ch]:
                norm_active[i] = True
            else:
                n2 = xc * xc + yc * yc
                norm_active[i] = abs(n2 - um2) <= 2 * u_max * rc + rc * rc + 16 * uu * (n2 + um2)
        else:
            norm_active[i] = False


def _select(c: _Cands, ax: FloatArray, ay: FloatArray, b: FloatArray, bscale: FloatArray, g: BoolArray,
            tx: FloatArray, ty: FloatArray, u_max: float, norm_bound: bool) -> tuple[Any, ...]:
    """Run :func:`_select_kernel` on one chunk: (pick, yes, no, exact, bound, active, norm_active)."""
    n, k = ax.shape
    pick = np.zeros(n, np.intp)
    yes = np.zeros(n, bool)
    no = np.zeros(n, bool)
    exact = np.zeros(n, bool)
    bound = np.zeros(n)
    active = np.zeros((n, k), bool)
    norm_active = np.zeros(n, bool)
    _canary.ensure("multi.select")
    _select_kernel(np.ascontiguousarray(c.x), np.ascontiguousarray(c.y), np.ascontiguousarray(c.rho), c.valid,
                   c.unsure, c.on, c.on_circle, ax, ay, b, bscale, g, np.ascontiguousarray(tx),
                   np.ascontiguousarray(ty), float(u_max), bool(norm_bound), pick, yes, no, exact, bound, active,
                   norm_active)
    return pick, yes, no, exact, bound, active, norm_active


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
        m = _mp_rows(rows)
        return any(_satisfies(x, y, m, i) for x, y, i in _circle_points(m, mpmath.mpf(prm.u_max)))


def _mp_rows(rows: Sequence[tuple[Fraction, Fraction, Fraction]]) -> list[tuple[Any, Any, Any]]:
    """The rational rows ``(A_x, A_y, b)`` at the working precision (one rounding each)."""
    return [(mpmath.mpf(ax.numerator) / ax.denominator, mpmath.mpf(ay.numerator) / ay.denominator,
             mpmath.mpf(b.numerator) / b.denominator) for ax, ay, b in rows]


def _circle_points(mrows: Sequence[tuple[Any, Any, Any]], um: Any) -> list[tuple[Any, Any, int]]:
    """Each line-circle point ``c_k +- tau_k e_k`` with the index of its line, at the working precision."""
    out = []
    for i, (ax, ay, b) in enumerate(mrows):
        a2 = ax * ax + ay * ay
        if a2 == 0:
            continue
        tau2 = um * um - b * b / a2
        if tau2 < 0:
            continue
        na = mpmath.sqrt(a2)
        for sgn in (1, -1):
            out.append((b / a2 * ax - sgn * mpmath.sqrt(tau2) * ay / na,
                        b / a2 * ay + sgn * mpmath.sqrt(tau2) * ax / na, i))
    return out


def _satisfies(x: Any, y: Any, mrows: Sequence[tuple[Any, Any, Any]], skip: int) -> bool:
    """Whether ``(x, y)`` meets every row but ``skip``, up to a tie of 2^-200 of the residual's terms.

    Relative only: an absolute floor would accept clear violations once residuals are tiny,
    which broke scale invariance (the second review's power-of-two rescaling test).
    """
    tiny = mpmath.mpf(2) ** -200
    return all(bx * x + by * y - bb >= -tiny * (abs(bb) + abs(bx * x) + abs(by * y))
               for jx, (bx, by, bb) in enumerate(mrows) if jx != skip)


def _rational_candidates(rows: Sequence[tuple[Fraction, Fraction, Fraction]], tx: Fraction,
                         ty: Fraction) -> list[tuple[Fraction, Fraction]]:
    """The half-plane candidates of the module docstring, in exact rationals.

    The target, its projection onto each line, and each pairwise vertex (parallel pairs have none).
    """
    cands: list[tuple[Fraction, Fraction]] = [(tx, ty)]
    for ax, ay, b in rows:
        a2 = ax * ax + ay * ay
        if a2 != 0:
            mu = (b - ax * tx - ay * ty) / a2
            cands.append((tx + mu * ax, ty + mu * ay))
    for i in range(len(rows)):
        for j in range(i + 1, len(rows)):
            (axi, ayi, bi), (axj, ayj, bj) = rows[i], rows[j]
            det = axi * ayj - ayi * axj
            if det != 0:
                cands.append(((bi * ayj - bj * ayi) / det, (axi * bj - axj * bi) / det))
    return cands


def _rounded(q: Fraction) -> float:
    """``q`` rounded to the nearest float64 (CPython's ``int / int``), or the largest finite float64 of its sign.

    Only a state outside :func:`in_range` can have a minimiser beyond the float64 range (a
    projection ``b_k A_k / ||A_k||^2`` with ``b_k`` near 1e308 ...); the caller reports an infinite
    error bound for it (:func:`_bound_of`), as the single-obstacle fallback returns such a value.
    """
    try:
        return float(q)
    except OverflowError:
        return _FMAX if q > 0 else -_FMAX


def _bound_of(x: float, y: float) -> float:
    """The error bound of an exact answer rounded once: half an ulp per component (2^-1074 for subnormals).

    Infinite for a component clamped to the largest float64 (:func:`_rounded`): the exact value may lie
    beyond it. (256-bit ties of the line-circle points aside, as :func:`_exact_select` says.)
    """
    if abs(x) == _FMAX or abs(y) == _FMAX:
        return math.inf
    return _U * (abs(x) + abs(y)) + 2 * 2.0**-1074


def _exact_guard(p: FloatArray, v: FloatArray, centres: FloatArray, radii: FloatArray,
                 prm: FilterParams) -> NDArray[np.bool_]:
    r"""The safeguard mask G (16) of one state outside :func:`in_range`: :math:`\mathrm{RN}(\|A_k\|^2) \ge \epsilon`.

    There the float :math:`\|A_k\|^2` the kernels compare with :math:`\epsilon` may itself have over-
    or underflowed, so the comparison is made, as the single-obstacle fallback makes it
    (``docs/numerics.md``), with the float64 nearest to the exact :math:`\|A_k\|^2` of the exact
    rational inputs (``+inf`` beyond the range).
    """
    F = Fraction
    out = np.zeros(len(radii), dtype=np.bool_)
    for k in range(len(radii)):
        dx = F(float(p[0])) - F(float(centres[k, 0]))
        dy = F(float(p[1])) - F(float(centres[k, 1]))
        ax, ay, _ = formulas.ecbf_coefficients(dx, dy, F(float(v[0])), F(float(v[1])), F(prm.lam),
                                               F(float(radii[k])))
        try:
            a2 = float(ax * ax + ay * ay)
        except OverflowError:
            a2 = math.inf
        out[k] = a2 >= prm.eps
    return out


def _exact_select(p: tuple[float, float], v: tuple[float, float], t: tuple[float, float], centres: FloatArray,
                  radii: FloatArray, g: NDArray[np.bool_], prm: FilterParams,
                  norm_bound: bool) -> tuple[bool, float, float, list[bool], bool]:
    r"""The exact minimiser of one state, rounded once: (feasible, ux, uy, active (K,), norm_active).

    Half-planes only: every candidate (the target :math:`\tilde u` as the exact rational value of
    the float, its projections, the vertices) in :class:`~fractions.Fraction`, feasibility and
    distances exact, the nearest feasible one rounded to float64 (half an ulp per component).
    With the disk: the rational candidates are tested against the disk exactly; the line-circle
    points and the radial projection :math:`U\tilde u/\|\tilde u\|` of a target exactly outside
    the disk (the float saturation can leave it outside by an ulp) are irrational and computed at
    256 bits (ties within :math:`2^{-200}` relative counted feasible, as :func:`_feasible_exact`),
    distances compared at 256 bits.
    """
    F = Fraction
    lam = F(prm.lam)
    idx = [int(k) for k in np.flatnonzero(g)]
    rows = []
    for k in idx:
        dx = F(float(p[0])) - F(float(centres[k, 0]))
        dy = F(float(p[1])) - F(float(centres[k, 1]))
        rows.append(formulas.ecbf_coefficients(dx, dy, F(float(v[0])), F(float(v[1])), lam, F(float(radii[k]))))
    tx, ty = F(float(t[0])), F(float(t[1]))
    umax2 = F(prm.u_max) ** 2
    cands = _rational_candidates(rows, tx, ty)

    def feas(x: Fraction, y: Fraction) -> bool:
        if norm_bound and x * x + y * y > umax2:
            return False
        return all(ax * x + ay * y >= b for ax, ay, b in rows)

    good = [(x, y) for x, y in cands if feas(x, y)]
    k_all = len(radii)
    if not norm_bound:
        if not good:
            return False, math.nan, math.nan, [False] * k_all, False
        bx, by = min(good, key=lambda c: (c[0] - tx) ** 2 + (c[1] - ty) ** 2)
        act = [False] * k_all
        for k, (ax, ay, b) in zip(idx, rows, strict=True):
            act[k] = ax * bx + ay * by == b
        return True, _rounded(bx), _rounded(by), act, False
    with mpmath.workprec(_MP_BITS):
        mp = mpmath.mpf

        def m(q: Fraction) -> Any:
            return mp(q.numerator) / q.denominator

        tiny = mp(2) ** -200  # relative tie tolerance, as in _satisfies
        mrows = _mp_rows(rows)
        mtx, mty = m(tx), m(ty)
        um = mp(prm.u_max)
        pts = [(m(x), m(y)) for x, y in good]
        irr = []
        n2t = tx * tx + ty * ty
        if n2t > umax2:
            nt = mpmath.sqrt(m(n2t))
            irr.append((mtx * um / nt, mty * um / nt, -1))
        irr += _circle_points(mrows, um)
        pts += [(x, y) for x, y, i in irr if _satisfies(x, y, mrows, i)]
        if not pts:
            return False, math.nan, math.nan, [False] * k_all, False
        bx, by = min(pts, key=lambda c: (c[0] - mtx) ** 2 + (c[1] - mty) ** 2)
        scale = abs(bx) + abs(by) + um
        act = [False] * k_all
        for k, (ax, ay, b) in zip(idx, mrows, strict=True):
            act[k] = bool(abs(ax * bx + ay * by - b) <= tiny * (abs(b) + abs(ax * bx) + abs(ay * by)))
        nact = bool(abs(bx * bx + by * by - um * um) <= tiny * scale * scale)
        return True, float(bx), float(by), act, nact


def multi_feasible(p: ArrayLike, v: ArrayLike, obstacles: Obstacle | Sequence[Obstacle],
                   params: FilterParams | None = None, *, norm_bound: bool = False) -> BoolArray:
    r"""Whether :math:`\{u : A_k u \ge b_k,\ k \in G\}` [:math:`\cap \{\|u\| \le U_{\max}\}`] is nonempty.

    Decided for the exact rational values of the float inputs: a float decision where every
    candidate's margin exceeds 4x its first-order error bound (module docstring), otherwise
    exactly in rational arithmetic for the half-planes, and for the line-circle points (with
    ``norm_bound``, whose square root is irrational) at 256 bits with ties within
    :math:`2^{-200}` relative counted feasible. A float decision is exact where the first-order
    bounds hold with the factor 4 (checked by ``multi-kkt`` and the tests, not proved), on the
    domain of :func:`in_range`; a state outside it is decided exactly by the same rational and
    256-bit test, without a float decision (milliseconds per state). Strict parameters
    (:func:`cbfverify._kernels.needs_strict`) raise :class:`~cbfverify.errors.InvalidParameter`.
    The safeguard set :math:`G` (16) is decided on the float :math:`\|A_k\|^2`, as the
    single-obstacle filter decides it (outside the domain on the correctly rounded one, as its
    fallback does): a line in the safeguard disk is dropped *before* nonemptiness is tested.

    With one obstacle and ``norm_bound``, this equals Proposition II.4's test (18)
    (:func:`cbfverify.is_feasible`, with that obstacle in ``params``) exactly where the safeguard
    keeps the line, :math:`\mathrm{fl}(\|A\|^2) \ge \epsilon`: the set is then the half-plane
    and the disk, whose nonemptiness (18) decides, and both decisions are exact for the float
    inputs. Inside the safeguard disk, :math:`\mathrm{fl}(\|A\|^2) < \epsilon` (the positions
    within about :math:`\sqrt{\epsilon}/2` of the centre; with Table I's :math:`\epsilon`, deep
    inside the obstacle), they differ:
    the line is dropped, the set is the disk alone and this returns True, while
    :func:`cbfverify.is_feasible` applies (18) literally to the nearly vanishing :math:`A` and
    returns False wherever :math:`b > U_{\max}\|A\|` (for example at the centre with
    :math:`v = 0`, where :math:`A = 0` and :math:`b = \lambda^2 r^2 > 0`). This is the answer of
    the problem :func:`multi_filter` solves, which returns :math:`\tilde u` there as
    :func:`cbfverify.safety_filter` does. Without the disk a single guarded half-plane is
    always nonempty.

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

    Raises
    ------
    InvalidShape
        An array whose last axis is not of length 2, or leading axes that do not broadcast.
    NonFiniteInput
        A NaN or infinite entry.
    InvalidType
        A non-real entry (string, boolean, complex, masked), ``params`` not a
        :class:`~cbfverify.params.FilterParams`, ``norm_bound`` not a bool, or ``obstacles`` not
        a sequence of :class:`Obstacle`.
    InvalidArgument
        No obstacle, or an entry (a Python integer) beyond the float64 range. A state outside
        :func:`in_range` is not refused: it is decided exactly.
    InvalidParameter
        Parameters that need the reference's strict kernels (:func:`cbfverify._kernels.needs_strict`).
    VerificationError
        The compiled kernel disagrees with its source at first use (:mod:`cbfverify._canary`): a
        miscompilation, not a bad input.
    """
    return _multi_feasible_impl(p, v, obstacles, params, norm_bound=norm_bound, fast=True)


def _multi_feasible_impl(p: ArrayLike, v: ArrayLike, obstacles: Obstacle | Sequence[Obstacle],
                         params: FilterParams | None, *, norm_bound: bool, fast: bool) -> BoolArray:
    """:func:`multi_feasible`; ``fast=False`` skips the certified fast path of K >= 2 (the benchmark's baseline)."""
    prm = resolve_params(params)
    norm_bound = _check_flag("norm_bound", norm_bound)
    centres, radii = _check_obstacles(obstacles)
    lead, (pf, vf) = broadcast_vectors(p=p, v=v)
    _check_strict(prm)
    centres, radii, _ = _dedupe(centres, radii)
    n = pf.shape[0]
    zero = np.zeros((n, 2))
    k = len(radii)
    pf, vf = np.ascontiguousarray(pf), np.ascontiguousarray(vf)
    out = np.empty(n, bool)
    rows = np.arange(n)
    if fast and k >= 2:
        # The certified fast paths first, with the target 0 (cbfverify._multi_disk.feasible_rows);
        # multi_rows below decides the rows they flag (in order: the first state outside the
        # domain is the first flagged one it reports).
        flag = np.empty(n, bool)
        uo, bnd = np.empty((n, 2)), np.empty(n)
        _fast_rows(pf, vf, zero, centres, radii, prm, uo, bnd, np.empty((n, k), bool), flag)
        nf = _multi_disk.feasible_rows(pf, vf, centres, radii, prm.lam, prm.u_max, prm.eps, _CERT_FACTOR, _GAMMA_B,
                                       _U, bool(norm_bound), uo, bnd, flag, out)
        rows = np.flatnonzero(flag) if nf < n else rows
    if len(rows):
        m = len(rows)
        ps, vs = (pf, vf) if m == n else (pf[rows], vf[rows])
        yes, no = np.empty(m, bool), np.empty(m, bool)
        _canary.ensure("multi.rows")
        bad = _multi_kernels.multi_rows(ps, vs, zero[:m], centres, radii, prm.lam, prm.u_max, prm.eps,
                                        bool(norm_bound), True, _LO, _HI, _CERT_FACTOR, _EXACT_REL, _GAMMA_B, _U,
                                        np.empty((m, 2)), yes, no, np.empty(m, bool), np.empty(m),
                                        np.empty((m, k), bool), np.empty(m, bool))
        if bad >= 0:
            return _outside_domain_feasible(pf, vf, centres, radii, prm, norm_bound, fast).reshape(lead)[()]
        out[rows] = yes
        for r in rows[~yes & ~no]:
            g = _guard(pf[r], vf[r], centres, radii, prm)
            out[r] = _feasible_exact(tuple(pf[r]), tuple(vf[r]), centres, radii, g, prm, norm_bound)
    return out.reshape(lead)[()]


def _multi_feasible_numpy(p: ArrayLike, v: ArrayLike, obstacles: Obstacle | Sequence[Obstacle],
                          params: FilterParams | None = None, *, norm_bound: bool = False) -> BoolArray:
    """The numpy path of :func:`multi_feasible` (candidates in numpy): the reference of the compiled kernel."""
    prm = resolve_params(params)
    centres, radii = _check_obstacles(obstacles)
    lead, (pf, vf) = broadcast_vectors(p=p, v=v)
    _check_domain(pf, vf, centres, radii, prm)
    centres, radii, _ = _dedupe(centres, radii)
    n = pf.shape[0]
    out = np.empty(n, bool)
    step = _chunk_rows(len(radii), norm_bound)
    zero = np.zeros((min(n, step), 2))
    for s in range(0, n, step):
        sl = slice(s, min(s + step, n))
        m = sl.stop - sl.start
        g, _, (_, yes, no, _, _, _, _) = _chunk_eval(pf[sl], vf[sl], zero[:m], centres, radii, prm, norm_bound)
        out[sl] = yes
        for i in np.flatnonzero(~yes & ~no):
            r = sl.start + i
            out[r] = _feasible_exact(tuple(pf[r]), tuple(vf[r]), centres, radii, g[i], prm, norm_bound)
    return out.reshape(lead)[()]


# ---- the filter ----------------------------------------------------------------------------


def _flat_batch(p: ArrayLike, v: ArrayLike, u_nom: ArrayLike) -> tuple[tuple[int, ...], FloatArray, FloatArray,
                                                                         FloatArray] | None:
    """Flat ``(2n,)`` views of three float64 C-contiguous arrays of one shape ``(..., 2)``, or None.

    The common case of :func:`broadcast_vectors` (same shape, contiguous, float64) without its
    per-argument conversion and its read-only marking (the views never leave
    :func:`_single_fast`): ~5 us less per call, 5 ns per state at n = 1000. None for anything
    else, which then takes :func:`broadcast_vectors` and its validation (the same errors).
    """
    if not (type(p) is np.ndarray and type(v) is np.ndarray and type(u_nom) is np.ndarray):
        return None
    shape = p.shape
    if (p.dtype != np.float64 or v.dtype != np.float64 or u_nom.dtype != np.float64 or not shape
            or shape[-1] != 2 or v.shape != shape or u_nom.shape != shape or not p.flags.c_contiguous
            or not v.flags.c_contiguous or not u_nom.flags.c_contiguous):
        return None
    return shape[:-1], p.reshape(-1), v.reshape(-1), u_nom.reshape(-1)


def _saturated(uf: FloatArray, u_max: float) -> FloatArray:
    """:func:`cbfverify.filters.saturate` of the ``(n, 2)`` float64 ``uf``, bit for bit, in one vectorised pass.

    :func:`cbfverify._multi_kernels.saturate_flat` on the raveled array (~1 ns per state against
    ~8 for ``saturate``, whose ``(n, 2)`` loop does not vectorise); any row it flags (under- or
    overflow, a subnormal scale, a non-finite input) and ``saturate`` itself runs, with its exact
    fallback and its errors.
    """
    n = uf.shape[0]
    out = np.empty(2 * n)
    flag = np.empty(n, bool)
    _canary.ensure("multi.rows")
    if n == 0 or _multi_kernels.saturate_flat(np.ascontiguousarray(uf).reshape(-1), float(u_max), out, flag):
        return saturate(uf, u_max)
    return out.reshape(n, 2)


def _single_fast(p: ArrayLike, v: ArrayLike, u_nom: ArrayLike, cx: float, cy: float, r: float, prm: FilterParams,
                 k_in: int) -> MultiFilterResult | None:
    """One guarded line, no disk: :func:`cbfverify._multi_kernels.single_fast`, or None to take the general path.

    ``(cx, cy)`` and ``r`` are the obstacle (given ``k_in`` times, identical). The per-call cost
    matters at K = 1 (the kernel, vectorised, costs about what safety_filter's does per state):
    the inputs are not converted when they are already float64, contiguous and of one shape
    (:func:`_flat_batch`), not scanned for finiteness and not saturated in separate passes (the
    kernel saturates, and flags every row with a non-finite input, outside the domain, or whose
    saturation needs the exact fallback), and the result is built without masking. Any flagged
    row: None, and :func:`multi_filter` redoes the batch on its general path, which raises the
    right error or resolves the row (the same outputs, bit for bit: ``tests/test_multi_kernel.py``).
    """
    flat = _flat_batch(p, v, u_nom)
    if flat is None:
        lead, (pf, vf, uf) = broadcast_vectors(p=p, v=v, u_nom=u_nom, check_finite=False)
        # Flat (2n,) views of the C-contiguous (n, 2) arrays: with 2-D indexing the kernel's
        # loop never vectorises (single_fast's docstring), 3x slower.
        pr, vr, ur = pf.reshape(-1), vf.reshape(-1), uf.reshape(-1)
    else:
        lead, pr, vr, ur = flat
    n = pr.shape[0] // 2
    uo = np.empty(2 * n)
    bnd = np.empty(n)
    active = np.empty(n, bool)
    flag = np.empty(n, bool)
    _canary.ensure("multi.rows")
    if _multi_kernels.single_fast(pr, vr, ur, cx, cy, r, prm.lam, prm.u_max, prm.eps, _LO, _HI, _CERT_FACTOR,
                                  _GAMMA_B, _U, uo, bnd, active, flag):
        return None
    # The obstacle given k_in times is one line: (n,) -> (..., k_in), the same column repeated.
    act2: BoolArray = active.reshape(*lead, 1) if k_in == 1 else np.repeat(active.reshape(*lead, 1), k_in, axis=-1)
    # Shapes (..., 2), (...), (..., k_in), (...), (...) by construction: the trusted constructor.
    return MultiFilterResult._trusted(uo.reshape(*lead, 2), np.ones(lead, bool), act2, np.zeros(lead, bool),
                                      bnd.reshape(lead))


def multi_filter(p: ArrayLike, v: ArrayLike, u_nom: ArrayLike, obstacles: Obstacle | Sequence[Obstacle],
                 params: FilterParams | None = None, *, norm_bound: bool = False) -> MultiFilterResult:
    r"""Minimiser of :math:`\|u - \operatorname{sat}(u_{nom})\|^2` over every obstacle's ECBF half-plane.

    .. math::
        \min_u \|u - \tilde u\|^2 \quad \text{s.t.} \quad A_k u \ge b_k \ (k : \|A_k\|^2 \ge \epsilon),
        \quad [\|u\| \le U_{\max}]

    eqs. (11)-(13), the safeguard (16) per obstacle, and with ``norm_bound=True`` the
    joint problem (17) generalised to K obstacles: the "active-set argument" of the
    paper's lines 164 and 294, made exact in the plane (module docstring): the answer is the
    exact minimiser rounded, or a float candidate whose first-order error estimate
    (``error_bound``) is at most :math:`2^{20}u\,S` and which no other possible minimiser
    contradicts. A state outside the domain of :func:`in_range` (where those estimates do not
    hold) is always solved exactly: the exact minimiser rounded once, at any magnitude of the
    float inputs (milliseconds per state; a component beyond the float64 range is returned as
    the largest finite float64 of its sign, with an infinite ``error_bound``). With one obstacle
    and no disk, on the domain of :func:`in_range` and for parameters that do not need the
    reference's strict kernels (which raise), the result equals :func:`cbfverify.safety_filter`
    value for value (the projection candidate uses the arithmetic of
    :func:`cbfverify.formulas.projection_step`, and :math:`\tilde u` is tested by the same float
    comparison); only the sign of a zero may differ.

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
    InvalidShape
        An array whose last axis is not of length 2, or leading axes that do not broadcast.
    NonFiniteInput
        A NaN or infinite entry.
    InvalidType
        A non-real entry (string, boolean, complex, masked), ``params`` not a
        :class:`~cbfverify.params.FilterParams`, ``norm_bound`` not a bool, or ``obstacles`` not
        a sequence of :class:`Obstacle`.
    InvalidArgument
        No obstacle, or an entry (a Python integer) beyond the float64 range. A state outside
        :func:`in_range` is not refused: it is solved exactly.
    InvalidParameter
        Parameters that need the reference's strict kernels (:func:`cbfverify._kernels.needs_strict`).
    VerificationError
        A compiled kernel disagrees with its source at first use (:mod:`cbfverify._canary`): a
        miscompilation, not a bad input.
    """
    return _multi_filter_impl(p, v, u_nom, obstacles, params, norm_bound=norm_bound, fast=True)


#: The fast path's first stage (:mod:`cbfverify._multi_quick`) runs from this K up, where it pays
#: for itself: since its vertex and dual steps were batched across blocks, at every K >= 2 (the
#: fast path's). Its answers meet the same contract (each certified within its bound of the exact
#: minimiser); on random scenes they are ``fast_rows``' rows with the same bits, and where two lines
#: tie for the farthest up to rounding (near-duplicate obstacles) the two kernels may start from
#: different lines, so that one settles a row the other leaves to ``multi_rows`` (another certified
#: answer: tests/test_multi_quick.py). ``benchmarks/bench_multi_parts.py --k K`` prints the two
#: stages' time over ``fast_rows`` alone; on the bench states it measured 0.89x at K = 2, 0.76x at
#: 3, 0.68x at 4, 0.63x at 5, 0.54-0.55x at 6 and 8 and 0.43x at 12 (one process each K).
_QUICK_MIN_K = 2


def _kernel_args(prm: FilterParams,
                 check_w: bool) -> tuple[float, float, float, float, float, float, float, float, float, bool]:
    """The scalar arguments ``fast_rows`` and ``quick_rows`` share (after the scene, before ``depth``): spelled once."""
    return (prm.lam, prm.u_max, prm.eps, _LO, _HI, _CERT_FACTOR, _EXACT_REL, _GAMMA_B, _U, check_w)


def _quick_rows(pf: FloatArray, vf: FloatArray, tf: FloatArray, centres: FloatArray, radii: FloatArray,
                prm: FilterParams, uo: FloatArray, bnd: FloatArray, active: BoolArray, flag: BoolArray, *,
                check_w: bool = True, depth: int = _multi_quick.DEPTH_FULL) -> int:
    """:func:`cbfverify._multi_quick.quick_rows` alone, arguments and outputs as :func:`_fast_rows`; the flagged count.

    ``depth`` below :data:`cbfverify._multi_quick.DEPTH_FULL` stops it early (the parts bench).
    """
    _canary.ensure("multi.fast")
    return int(_multi_quick.quick_rows(pf, vf, tf, centres, radii, *_kernel_args(prm, check_w), int(depth), uo, bnd,
                                       active, flag))


def _fast_rows(pf: FloatArray, vf: FloatArray, tf: FloatArray, centres: FloatArray, radii: FloatArray,
               prm: FilterParams, uo: FloatArray, bnd: FloatArray, active: BoolArray, flag: BoolArray, *,
               check_w: bool = True, depth: int = _multi_fast.DEPTH_FULL, quick: bool | None = None) -> int:
    """The certified fast path of K >= 2: ``quick_rows``, ``fast_rows`` on rows it left, ``empty_rows`` on the rest.

    :func:`cbfverify._multi_quick.quick_rows` first, then :func:`cbfverify._multi_fast.fast_rows` on
    the rows it leaves, then :func:`cbfverify._multi_quick.empty_rows` (certificate 4 over every
    triple) on the rows both leave; ``quick`` False runs ``fast_rows`` alone.

    ``pf, vf, tf`` ``(n, 2)`` C-contiguous
    float64 (``tf`` saturated), the obstacles deduplicated (K >= 2); fills ``uo`` ``(n, 2)``,
    ``bnd`` ``(n,)``, ``active`` ``(n, K)`` and ``flag`` ``(n,)`` and returns the number of rows
    flagged (left to ``multi_rows``). ``check_w`` and ``depth`` as
    :func:`cbfverify._multi_fast.fast_rows` has them (the tests' broken certificate, the parts
    bench; ``check_w`` also reaches ``quick_rows``); ``quick`` True or False runs the first
    stage or not (the tests, the parts bench), None (the library's calls) from
    :data:`_QUICK_MIN_K` obstacles up.
    """
    _canary.ensure("multi.fast")
    args = _kernel_args(prm, check_w)
    if quick is None:
        quick = len(radii) >= _QUICK_MIN_K
    if not quick:
        return int(_multi_fast.fast_rows(pf, vf, tf, centres, radii, *args, int(depth), uo, bnd, active, flag))
    if _quick_rows(pf, vf, tf, centres, radii, prm, uo, bnd, active, flag, check_w=check_w) == 0:
        return 0
    # The rows quick_rows left, gathered (in order), through fast_rows, and back.
    idx = np.flatnonzero(flag)
    m, k = len(idx), len(radii)
    uo_s, bnd_s, act_s, flag_s = np.empty((m, 2)), np.empty(m), np.empty((m, k), bool), np.empty(m, bool)
    nf = int(_multi_fast.fast_rows(pf[idx], vf[idx], tf[idx], centres, radii, *args, int(depth), uo_s, bnd_s, act_s,
                                   flag_s))
    uo[idx], bnd[idx], active[idx], flag[idx] = uo_s, bnd_s, act_s, flag_s
    if nf and depth == _multi_fast.DEPTH_FULL:
        # The rows both left: certificate 4 over every triple (most of them have an empty set).
        nf -= int(_multi_quick.empty_rows(pf, vf, idx[flag_s], centres, radii, prm.lam, prm.u_max, prm.eps, _LO, _HI,
                                          _CERT_FACTOR, _GAMMA_B, _U, uo, bnd, active, flag))
    return nf


def _disk_rows(pf: FloatArray, vf: FloatArray, tf: FloatArray, centres: FloatArray, radii: FloatArray,
               prm: FilterParams, uo: FloatArray, bnd: FloatArray, active: BoolArray, flag: BoolArray,
               norm_active: BoolArray) -> int:
    """:func:`cbfverify._multi_disk.disk_rows` with this module's constants, after :func:`_fast_rows` on the same rows.

    Keeps the half-plane answers that are the disk problem's (its module docstring), flags the
    others, writes ``norm_active`` on the rows kept; returns the number of flagged rows.
    """
    _canary.ensure("multi.fast")
    return int(_multi_disk.disk_rows(pf, vf, tf, centres, radii, prm.lam, prm.u_max, prm.eps, _CERT_FACTOR,
                                     _EXACT_REL, _GAMMA_B, _U, uo, bnd, active, flag, norm_active))


def _fast_then_rows(pf: FloatArray, vf: FloatArray, tf: FloatArray, centres: FloatArray, radii: FloatArray,
                    prm: FilterParams, uo: FloatArray, yes: BoolArray, no: BoolArray, ex: BoolArray, bnd: FloatArray,
                    active: BoolArray, norm_active: BoolArray, norm_bound: bool = False) -> int:
    """K >= 2: the certified fast paths (:mod:`cbfverify._multi_fast`, ``_multi_disk``), ``multi_rows`` on the rest.

    Fills the outputs of ``multi_rows`` for every row: a certified row is surely feasible and kept
    (``yes``, not ``no``, not ``exact``), or surely infeasible (``no``: certificate 4); every
    flagged row gets ``multi_rows``' own outputs, computed on the gathered flagged rows (order
    kept, so the first state outside the domain is the first flagged one that ``multi_rows``
    reports). Returns ``multi_rows``' domain answer, mapped back.
    """
    n, k = pf.shape[0], len(radii)
    flag = np.empty(n, bool)
    nf = _fast_rows(pf, vf, tf, centres, radii, prm, uo, bnd, active, flag)
    norm_active[:] = False
    if norm_bound:
        nf = _disk_rows(pf, vf, tf, centres, radii, prm, uo, bnd, active, flag, norm_active)
    # Certified rows are surely feasible, except those certified empty (u NaN: certificate 4).
    empty = ~flag & np.isnan(uo[:, 0])
    np.logical_not(empty, out=yes)
    no[:] = empty
    ex[:] = False
    if nf == 0:
        return -1
    idx = np.flatnonzero(flag)
    m = len(idx)
    uo_s, bnd_s, na_s = np.empty((m, 2)), np.empty(m), np.empty(m, bool)
    yes_s, no_s, ex_s, act_s = np.empty(m, bool), np.empty(m, bool), np.empty(m, bool), np.empty((m, k), bool)
    bad = _multi_kernels.multi_rows(pf[idx], vf[idx], tf[idx], centres, radii, prm.lam, prm.u_max, prm.eps,
                                    bool(norm_bound), False, _LO, _HI, _CERT_FACTOR, _EXACT_REL, _GAMMA_B, _U, uo_s,
                                    yes_s, no_s, ex_s, bnd_s, act_s, na_s)
    uo[idx], bnd[idx], yes[idx], no[idx], ex[idx], active[idx], norm_active[idx] = (uo_s, bnd_s, yes_s, no_s, ex_s,
                                                                                    act_s, na_s)
    return int(idx[bad]) if bad >= 0 else bad


def _multi_fast_flat(p: ArrayLike, v: ArrayLike, u_nom: ArrayLike, centres: FloatArray, radii: FloatArray,
                     back: NDArray[np.intp], k_in: int, prm: FilterParams,
                     norm_bound: bool = False) -> MultiFilterResult | None:
    """K >= 2, float64 C-contiguous inputs of one shape: :func:`_fast_then_rows` with less around it.

    The general path's outputs, bit for bit, with its per-batch passes cut: the inputs are read
    through :func:`_flat_batch`'s views (no conversion, no finiteness scan: every row with a
    non-finite ``p`` or ``v`` is outside :func:`in_range`, so :func:`cbfverify._multi_fast.fast_rows`
    flags it, and a non-finite ``u_nom`` is flagged by the flat saturation), ``multi_rows`` and the
    exact selection run on the flagged rows only, with their masks on those rows, and the result
    is built by the trusted constructor. None where the general path must decide (another input
    form, a flagged saturation, a flagged row with a non-finite input, a state outside the
    domain): it then redoes the batch and raises the same error (``tests/test_multi_fast.py``).
    """
    flat = _flat_batch(p, v, u_nom)
    if flat is None:
        return None
    lead, pr, vr, ur = flat
    n = pr.shape[0] // 2
    if n == 0 or needs_strict(prm.u_max, prm.eps):
        return None  # the general path raises InvalidParameter (after its input checks, as before)
    tr = np.empty(2 * n)
    sflag = np.empty(n, bool)
    _canary.ensure("multi.rows")
    if _multi_kernels.saturate_flat(ur, float(prm.u_max), tr, sflag):
        return None
    pf, vf, tf = pr.reshape(n, 2), vr.reshape(n, 2), tr.reshape(n, 2)
    k = len(radii)
    uo = np.empty((n, 2))
    bnd = np.empty(n)
    active = np.empty((n, k), bool)
    flag = np.empty(n, bool)
    nf = _fast_rows(pf, vf, tf, centres, radii, prm, uo, bnd, active, flag)
    na = np.zeros(n, bool)
    if norm_bound:
        nf = _disk_rows(pf, vf, tf, centres, radii, prm, uo, bnd, active, flag, na)
    # Certified rows: feasible exactly where not certified empty (certificate 4: u and bound NaN;
    # a certified candidate and its radius are finite, fast_rows' tests).
    feas = ~np.isnan(bnd)
    if nf:
        idx = np.flatnonzero(flag)
        if not (np.isfinite(pf[idx]).all() and np.isfinite(vf[idx]).all()):
            return None  # broadcast_vectors' NonFiniteInput, on the general path
        m = len(idx)
        ps, vs, ts = pf[idx], vf[idx], tf[idx]
        uo_s, bnd_s, na_s = np.empty((m, 2)), np.empty(m), np.empty(m, bool)
        yes_s, no_s, ex_s, act_s = np.empty(m, bool), np.empty(m, bool), np.empty(m, bool), np.empty((m, k), bool)
        bad = _multi_kernels.multi_rows(ps, vs, ts, centres, radii, prm.lam, prm.u_max, prm.eps, bool(norm_bound),
                                        False, _LO, _HI, _CERT_FACTOR, _EXACT_REL, _GAMMA_B, _U, uo_s, yes_s, no_s,
                                        ex_s, bnd_s, act_s, na_s)
        if bad >= 0:
            return None  # the domain error, raised by the general path for the same first state
        # _multi_filter_impl's masking and exact selection, on the flagged rows (in order).
        ok_s = _settle_rows(ps, vs, ts, centres, radii, prm, bool(norm_bound), uo_s, yes_s, no_s, ex_s, bnd_s, act_s,
                            na_s)
        uo[idx], bnd[idx], feas[idx], active[idx], na[idx] = uo_s, bnd_s, ok_s, act_s, na_s
    if k != k_in:
        active = active[:, back]
    # Shapes (..., 2), (...), (..., k_in), (...), (...) by construction: the trusted constructor.
    return MultiFilterResult._trusted(uo.reshape(*lead, 2), feas.reshape(lead), active.reshape(*lead, k_in),
                                      na.reshape(lead), bnd.reshape(lead))


def _multi_filter_impl(p: ArrayLike, v: ArrayLike, u_nom: ArrayLike, obstacles: Obstacle | Sequence[Obstacle],
                       params: FilterParams | None, *, norm_bound: bool, fast: bool) -> MultiFilterResult:
    """:func:`multi_filter`; ``fast=False`` skips the certified fast path of K >= 2 (the tests' reference)."""
    prm = resolve_params(params)
    norm_bound = _check_flag("norm_bound", norm_bound)
    tried = False  # the fused K = 1 path already ran (and flagged a row): not twice
    if (not norm_bound and isinstance(obstacles, list | tuple) and type(obstacles) in (list, tuple)
            and len(obstacles) == 1 and type(obstacles[0]) is Obstacle and not needs_strict(prm.u_max, prm.eps)):
        tried = True
        # One obstacle in a list, the common K = 1 call: its floats straight from the (validated,
        # frozen) Obstacle, without _check_obstacles' arrays (~2-4 us per call).
        (o,) = obstacles
        one = _single_fast(p, v, u_nom, o.center[0], o.center[1], o.radius, prm, 1)
        if one is not None:
            return one
    centres, radii = _check_obstacles(obstacles)
    k_in = len(radii)
    # One obstacle is its own deduplication (np.unique costs ~30 us per call, 0.7 ns per state at 50k).
    centres, radii, back = (centres, radii, np.zeros(1, np.intp)) if k_in == 1 else _dedupe(centres, radii)
    k = len(radii)
    if k == 1 and not norm_bound and not tried and not needs_strict(prm.u_max, prm.eps):
        one = _single_fast(p, v, u_nom, float(centres[0, 0]), float(centres[0, 1]), float(radii[0]), prm, k_in)
        if one is not None:
            return one
    if fast and k >= 2:
        res = _multi_fast_flat(p, v, u_nom, centres, radii, back, k_in, prm, norm_bound)
        if res is not None:
            return res
    lead, (pf, vf, uf) = broadcast_vectors(p=p, v=v, u_nom=u_nom)
    _check_strict(prm)
    n = pf.shape[0]
    tf = _saturated(uf, prm.u_max)  # (13), saturate's values
    uo = np.empty((n, 2))
    yes, no, ex = np.empty(n, bool), np.empty(n, bool), np.empty(n, bool)
    bnd = np.empty(n)
    active = np.empty((n, k), bool)
    norm_active = np.empty(n, bool)
    # C-contiguous inputs: the kernels are compiled for them (an 'A'-layout view is ~4x slower).
    pf, vf, tf = (np.ascontiguousarray(a) for a in (pf, vf, tf))
    _canary.ensure("multi.rows")
    bad = -2
    if k == 1 and not norm_bound:
        # One line, no disk: the specialised loop (same outputs bit for bit, tests/test_multi_kernel.py).
        bad = _multi_kernels.single_rows(pf, vf, tf, float(centres[0, 0]), float(centres[0, 1]), float(radii[0]),
                                         prm.lam, prm.u_max, prm.eps, _LO, _HI, _CERT_FACTOR, _GAMMA_B, _U, uo, yes,
                                         no, ex, bnd, active, norm_active)
    if bad <= -2 and fast and k >= 2:
        bad = _fast_then_rows(pf, vf, tf, centres, radii, prm, uo, yes, no, ex, bnd, active, norm_active,
                              bool(norm_bound))
    if bad <= -2:
        bad = _multi_kernels.multi_rows(pf, vf, tf, centres, radii, prm.lam, prm.u_max, prm.eps, bool(norm_bound),
                                        False, _LO, _HI, _CERT_FACTOR, _EXACT_REL, _GAMMA_B, _U, uo, yes, no, ex,
                                        bnd, active, norm_active)
    if bad >= 0:
        return _outside_domain(pf, vf, uf, tf, centres, radii, back, lead, prm, bool(norm_bound), fast)
    ok = _settle_rows(pf, vf, tf, centres, radii, prm, bool(norm_bound), uo, yes, no, ex, bnd, active, norm_active)
    if k != k_in:
        active = active[:, back]
    return MultiFilterResult(u=uo.reshape(*lead, 2), feasible=ok.reshape(lead), active=active.reshape(*lead, k_in),
                             norm_active=norm_active.reshape(lead), error_bound=bnd.reshape(lead))


def _domain_split(pf: FloatArray, vf: FloatArray, centres: FloatArray, radii: FloatArray,
                  prm: FilterParams) -> tuple[BoolArray, list[Obstacle]]:
    """The states inside :func:`in_range` of a batch that has some outside, and the (deduplicated) obstacles.

    The obstacles as :class:`Obstacle` objects, for the batch of the states inside.
    """
    inside = _in_range_mask(pf, vf, centres, radii, prm)
    if inside.all():
        # The kernels flagged a state that in_range accepts: their domain tests disagree, a bug of ours.
        raise VerificationError("internal: a compiled multi kernel rejected a state that in_range accepts")
    return inside, [Obstacle((float(c[0]), float(c[1])), float(r)) for c, r in zip(centres, radii, strict=True)]


def _outside_domain(pf: FloatArray, vf: FloatArray, uf: FloatArray, tf: FloatArray, centres: FloatArray,
                    radii: FloatArray, back: NDArray[np.intp], lead: tuple[int, ...], prm: FilterParams,
                    norm_bound: bool, fast: bool) -> MultiFilterResult:
    """A batch with states outside :func:`in_range`: those solved exactly, the others as any batch.

    Outside the domain the float error bounds do not hold (module docstring), so no float answer is
    kept there: each such state is solved by :func:`_exact_select` with the safeguard of
    :func:`_exact_guard` (~1-10 ms per state at K = 8; the answer rounded once, as the exact
    selection of any state). The states inside go through :func:`_multi_filter_impl` again as a
    batch of their own, so their outputs are, bit for bit, what they are in a batch without the others.
    ``centres``, ``radii`` are deduplicated, ``back`` maps the caller's obstacles to them.
    """
    inside, obs = _domain_split(pf, vf, centres, radii, prm)
    n, k = pf.shape[0], len(radii)
    uo = np.full((n, 2), np.nan)
    feas = np.zeros(n, bool)
    active = np.zeros((n, k), bool)
    norm_active = np.zeros(n, bool)
    bnd = np.full(n, np.nan)
    idx = np.flatnonzero(inside)
    if len(idx):
        sub = _multi_filter_impl(pf[idx], vf[idx], uf[idx], obs, prm, norm_bound=norm_bound, fast=fast)
        uo[idx], feas[idx], active[idx] = sub.u, sub.feasible, sub.active
        norm_active[idx], bnd[idx] = sub.norm_active, sub.error_bound
    _resolve_exactly(np.flatnonzero(~inside), pf, vf, tf, centres, radii, prm, norm_bound, _exact_guard, feas, uo,
                     bnd, active, norm_active)
    if k != len(back):
        active = active[:, back]
    return MultiFilterResult(u=uo.reshape(*lead, 2), feasible=feas.reshape(lead),
                             active=active.reshape(*lead, len(back)), norm_active=norm_active.reshape(lead),
                             error_bound=bnd.reshape(lead))


def _outside_domain_feasible(pf: FloatArray, vf: FloatArray, centres: FloatArray, radii: FloatArray,
                             prm: FilterParams, norm_bound: bool, fast: bool) -> BoolArray:
    """:func:`_outside_domain` for :func:`multi_feasible`: exact (:func:`_feasible_exact`) outside, a batch inside."""
    inside, obs = _domain_split(pf, vf, centres, radii, prm)
    out = np.zeros(pf.shape[0], bool)
    idx = np.flatnonzero(inside)
    if len(idx):
        out[idx] = _multi_feasible_impl(pf[idx], vf[idx], obs, prm, norm_bound=norm_bound, fast=fast)
    for r in np.flatnonzero(~inside):
        g = _exact_guard(pf[r], vf[r], centres, radii, prm)
        out[r] = _feasible_exact(tuple(pf[r]), tuple(vf[r]), centres, radii, g, prm, norm_bound)
    return out


def _resolve_exactly(rows: NDArray[np.intp], pf: FloatArray, vf: FloatArray, tf: FloatArray, centres: FloatArray,
                     radii: FloatArray, prm: FilterParams, norm_bound: bool,
                     guard: Callable[[FloatArray, FloatArray, FloatArray, FloatArray, FilterParams], BoolArray],
                     ok: BoolArray, uo: FloatArray, bnd: FloatArray, active: BoolArray, norm_active: BoolArray) -> None:
    """Solve ``rows`` by the exact selection (:func:`_exact_select`), writing their outputs in place.

    ``guard`` decides the safeguard set: :func:`_guard` (the float ``||A_k||^2``, inside the domain)
    or :func:`_exact_guard` (the correctly rounded one, outside). An empty set leaves ``u``, the
    bound and the flags as the caller set them (NaN, False).
    """
    for r in rows:
        g = guard(pf[r], vf[r], centres, radii, prm)
        fe, x, y, a, na = _exact_select(tuple(pf[r]), tuple(vf[r]), tuple(tf[r]), centres, radii, g, prm, norm_bound)
        ok[r] = fe
        if fe:
            uo[r] = x, y
            bnd[r] = _bound_of(x, y)
            active[r] = a
            norm_active[r] = na


def _settle_rows(pf: FloatArray, vf: FloatArray, tf: FloatArray, centres: FloatArray, radii: FloatArray,
                 prm: FilterParams, norm_bound: bool, uo: FloatArray, yes: BoolArray, no: BoolArray, ex: BoolArray,
                 bnd: FloatArray, active: BoolArray, norm_active: BoolArray) -> BoolArray:
    """The kernels' rows made final, in place; returns ``feasible``.

    As in the numpy path: surely feasible rows the kernel did not flag keep its choice; surely
    infeasible rows are NaN; every other row is resolved exactly (:func:`_exact_select`), unchanged.
    """
    ok: BoolArray = yes & ~ex
    if ok.all():
        # Every row surely feasible and kept: nothing to mask, nothing to resolve (the common case).
        return ok
    # Masked in place, on the few rows not kept (np.where over every row cost ~15 ns per state
    # at K = 8, n = 50000): the same values and order as the masks over the whole batch.
    drop = np.flatnonzero(~ok)
    uo[drop] = np.nan
    bnd[drop] = np.nan
    active[drop] = False
    norm_active[drop] = False
    # ex | (~yes & ~no) implies ~ok: the rows to resolve are among the dropped ones, in order.
    _resolve_exactly(drop[ex[drop] | (~yes[drop] & ~no[drop])], pf, vf, tf, centres, radii, prm, norm_bound, _guard,
                     ok, uo, bnd, active, norm_active)
    return ok


def _multi_filter_numpy(p: ArrayLike, v: ArrayLike, u_nom: ArrayLike, obstacles: Obstacle | Sequence[Obstacle],
                        params: FilterParams | None = None, *, norm_bound: bool = False) -> MultiFilterResult:
    """The numpy path of :func:`multi_filter` (candidates in numpy): the reference of the compiled kernel."""
    prm = resolve_params(params)
    norm_bound = _check_flag("norm_bound", norm_bound)
    centres, radii = _check_obstacles(obstacles)
    lead, (pf, vf, uf) = broadcast_vectors(p=p, v=v, u_nom=u_nom)
    _check_domain(pf, vf, centres, radii, prm)
    k_in = len(radii)
    centres, radii, back = _dedupe(centres, radii)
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
        g, c, (pick, yes, no, ex, bnd, act, nact) = _chunk_eval(pf[sl], vf[sl], tf[sl], centres, radii, prm,
                                                                 norm_bound)
        rows = np.arange(sl.stop - sl.start)
        # Surely feasible rows take the kernel's choice; surely infeasible rows (every candidate
        # misses: were the set nonempty, the projection of u~ onto it would be a candidate and
        # feasible) are NaN; every other row is resolved exactly (_exact_select).
        ok = yes & ~ex
        ux = np.where(ok, c.x[rows, pick], np.nan)
        uy = np.where(ok, c.y[rows, pick], np.nan)
        eb = np.where(ok, bnd, np.nan)
        act = ok[:, None] & act
        nact = ok & nact
        for i in np.flatnonzero(ex | (~yes & ~no)):
            r = sl.start + i
            fe, x, y, a, na = _exact_select(tuple(pf[r]), tuple(vf[r]), tuple(tf[r]), centres, radii, g[i], prm,
                                            norm_bound)
            ok[i] = fe
            if fe:
                ux[i], uy[i] = x, y
                # Rounded once: half an ulp per component (2^-1074 for subnormals), 256-bit ties aside.
                eb[i] = _U * (abs(x) + abs(y)) + 2 * 2.0**-1074
                act[i] = a
                nact[i] = na
        feas[sl] = ok
        u[sl, 0] = ux
        u[sl, 1] = uy
        bound[sl] = eb
        active[sl] = act
        norm_active[sl] = nact
    active = active[:, back]
    return MultiFilterResult(u=u.reshape(*lead, 2), feasible=feas.reshape(lead), active=active.reshape(*lead, k_in),
                             norm_active=norm_active.reshape(lead), error_bound=bound.reshape(lead))


def sequential_filter(p: ArrayLike, v: ArrayLike, u_nom: ArrayLike, obstacles: Obstacle | Sequence[Obstacle],
                      params: FilterParams | None = None) -> FloatArray:
    r"""The naive composition: saturate (13), then project (14)/(16) onto each obstacle's half-plane in turn.

    .. math::
        u_0 = \operatorname{sat}(u_{nom}), \qquad u_k = u_{k-1} + \max\left(0,
        \frac{b_k - A_k u_{k-1}}{\|A_k\|^2}\right) A_k^\top \quad (\|A_k\|^2 \ge \epsilon)

    This is what a user might write from the single-obstacle filter. It is *not* the
    solution of the K-obstacle QP: a later projection can undo an earlier one (see the
    ``remark-II-multi`` row of ``cbfverify verify``). With one obstacle, on states of
    :func:`in_range` (the only ones it accepts) and for parameters that do not need the
    reference's strict kernels, it equals :func:`cbfverify.safety_filter`.

    Unlike :func:`cbfverify.safety_filter` and :func:`multi_filter`, which answer every finite
    state (by an exact fallback where float64 does not suffice), it has no extended-range
    fallback: a batch with one state outside :func:`in_range` raises (filter the batch with
    that mask first).

    Parameters
    ----------
    p, v, u_nom
        Shape ``(..., 2)``, broadcast.
    obstacles
        The obstacles (K >= 1), projected onto in their order.
    params
        ``lam``, ``u_max`` and ``eps``; its ``obstacle_center`` / ``obstacle_radius`` are not used.

    Returns
    -------
    ndarray, shape ``(..., 2)``

    Raises
    ------
    InvalidShape
        An array whose last axis is not of length 2, or leading axes that do not broadcast.
    NonFiniteInput
        A NaN or infinite entry.
    InvalidType
        A non-real entry (string, boolean, complex, masked), ``params`` not a
        :class:`~cbfverify.params.FilterParams`, or ``obstacles`` not a sequence of :class:`Obstacle`.
    InvalidArgument
        A state outside :func:`in_range`, e.g. ``v = (1e-61, 0)``, ``p = (1e70, 0)``, or for every
        state parameters outside it (``lam = 1e-200``, a radius beyond 1e60); no obstacle; an entry
        (a Python integer) beyond the float64 range.
    InvalidParameter
        Parameters that need the reference's strict kernels (:func:`cbfverify._kernels.needs_strict`).
    VerificationError
        The compiled saturation kernel disagrees with its source at first use
        (:mod:`cbfverify._canary`): a miscompilation, not a bad input.
    """
    prm = resolve_params(params)
    centres, radii = _check_obstacles(obstacles)
    lead, (pf, vf, uf) = broadcast_vectors(p=p, v=v, u_nom=u_nom)
    _check_domain(pf, vf, centres, radii, prm)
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


# ---- extra fixed half-planes (box input limits) ---------------------------------------------------
# Added for `cbfverify check --input-box` (issue 16): a box |u_x| <= U_X, |u_y| <= U_Y is four fixed
# half-planes, and the active-set argument of the module docstring holds for any set of half-planes.
# A separate function, so that multi_filter and its kernels stay as they are.


def _exact_select_rows(rows: Sequence[tuple[Fraction, Fraction, Fraction]],
                       t: tuple[float, float]) -> tuple[bool, float, float, list[bool]]:
    """Exact minimiser of ``||u - t||^2`` over rational half-planes ``ax x + ay y >= b``, rounded once.

    The half-plane part of :func:`_exact_select` for any rows: every candidate (``t``, its
    projections, the pairwise vertices) in :class:`~fractions.Fraction`; the nearest feasible one.
    """
    tx, ty = Fraction(float(t[0])), Fraction(float(t[1]))
    cands = _rational_candidates(rows, tx, ty)
    good = [(x, y) for x, y in cands if all(ax * x + ay * y >= b for ax, ay, b in rows)]
    if not good:
        return False, math.nan, math.nan, [False] * len(rows)
    bx, by = min(good, key=lambda c: (c[0] - tx) ** 2 + (c[1] - ty) ** 2)
    return True, float(bx), float(by), [ax * bx + ay * by == b for ax, ay, b in rows]


def multi_filter_halfplanes(p: ArrayLike, v: ArrayLike, target: ArrayLike, obstacles: Obstacle | Sequence[Obstacle],
                            params: FilterParams | None = None, *, extra_a: ArrayLike,
                            extra_b: ArrayLike) -> MultiFilterResult:
    r"""Minimiser of :math:`\|u - t\|^2` over every obstacle's ECBF half-plane and fixed half-planes :math:`G u \ge h`.

    .. math::
        \min_u \|u - t\|^2 \quad \text{s.t.} \quad A_k u \ge b_k \ (k : \|A_k\|^2 \ge \epsilon),
        \quad G_m u \ge h_m \ (m = 1..M)

    The same active-set argument and candidates as :func:`multi_filter` (without the disk), with
    the rows :math:`(G_m, h_m)` appended as exact constraints (never guarded), and the target
    :math:`t` taken as given (no saturation). A box :math:`|u_x| \le U_X, |u_y| \le U_Y` is
    ``extra_a = [[1, 0], [-1, 0], [0, 1], [0, -1]]``, ``extra_b = [-UX, -UX, -UY, -UY]``. On states of
    :func:`in_range`, float answers and exact fallbacks follow :func:`multi_filter`'s contract (the
    rows' :math:`h_m` enter the error estimates with the scale :math:`|h_m|`). Unlike
    :func:`multi_filter`, it has no extended-range path: a batch with a state outside
    :func:`in_range` raises (filter the batch with that mask first).

    Parameters
    ----------
    p, v, target
        Shape ``(..., 2)``, broadcast; ``target`` components 0 or of magnitude in [1e-60, 1e60].
    obstacles
        The obstacles (K >= 1).
    params
        ``lam`` and ``eps`` (``u_max`` is not used: no disk, no saturation).
    extra_a, extra_b
        ``(M, 2)`` nonzero rows and ``(M,)`` right-hand sides, finite, magnitudes 0 or in [1e-60, 1e60].

    Returns
    -------
    MultiFilterResult
        ``active`` has shape ``(..., K)`` (the obstacles' constraints); ``norm_active`` is False.

    Raises
    ------
    InvalidShape
        ``p``, ``v`` or ``target`` whose last axis is not of length 2, or leading axes that do not
        broadcast.
    NonFiniteInput
        A NaN or infinite entry (of ``extra_a`` and ``extra_b`` too).
    InvalidType
        A non-real entry (string, boolean, complex, masked; of ``extra_a`` and ``extra_b`` too),
        ``params`` not a :class:`~cbfverify.params.FilterParams`, or ``obstacles`` not a sequence of
        :class:`Obstacle`.
    InvalidArgument
        A state outside :func:`in_range` (refused, not solved exactly as :func:`multi_filter` solves
        it), a target outside the domain, extra rows of the wrong shapes, a zero row or magnitudes
        outside it; no obstacle; an entry (a Python integer) beyond the float64 range.
    InvalidParameter
        Parameters that need the reference's strict kernels (:func:`cbfverify._kernels.needs_strict`).
    VerificationError
        The compiled selection kernel disagrees with its source at first use
        (:mod:`cbfverify._canary`): a miscompilation, not a bad input.
    """
    prm = resolve_params(params)
    centres, radii = _check_obstacles(obstacles)
    lead, (pf, vf, tf) = broadcast_vectors(p=p, v=v, target=target)
    _check_domain(pf, vf, centres, radii, prm)
    # As p is read (cbfverify._arrays, docs/numerics.md): complex, booleans, strings and masked
    # entries refused (np.asarray would drop an imaginary part, a mask, take True as 1.0).
    ea = real_array("extra_a", extra_a)
    eb = real_array("extra_b", extra_b)
    if ea.ndim != 2 or ea.shape[1] != 2 or eb.shape != (ea.shape[0],):
        raise InvalidArgument(f"extra_a (shape {ea.shape}) must be (M, 2) and extra_b (shape {eb.shape}) (M,)")
    for name, arr in (("extra_a", ea), ("extra_b", eb)):
        if not np.isfinite(arr).all():
            raise NonFiniteInput(f"{name} contains NaN or infinite values")

    def in_dom(a: Any) -> Any:
        m = np.abs(a)
        return np.isfinite(a) & ((m == 0) | ((m >= _LO) & (m <= _HI)))

    if not (in_dom(ea).all() and in_dom(eb).all()) or (np.abs(ea).sum(axis=1) == 0).any():
        raise InvalidArgument("extra_a rows must be nonzero and extra_a, extra_b finite, with magnitudes 0 or in "
                              "[1e-60, 1e60]")
    if not in_dom(tf).all():
        i = int(np.flatnonzero(~in_dom(tf).all(axis=1))[0])
        raise InvalidArgument(f"target {i} ({tf[i].tolist()}) is outside the domain of cbfverify.multi "
                              "(components 0 or of magnitude in [1e-60, 1e60])")
    centres, radii, back = _dedupe(centres, radii)
    n, k, m = pf.shape[0], len(radii), ea.shape[0]
    u = np.full((n, 2), np.nan)
    feas = np.zeros(n, bool)
    active = np.zeros((n, k), bool)
    bound = np.full(n, np.nan)
    step = _chunk_rows(k + m, False)
    erows = [(Fraction(float(ea[j, 0])), Fraction(float(ea[j, 1])), Fraction(float(eb[j]))) for j in range(m)]
    # Pairs (i < j) of all k + m rows, in _pairs order: flag the pairs of two exactly parallel fixed rows.
    pi, pj = _pairs(k + m)
    fixed_parallel = np.array([bool(i >= k and j >= k and erows[i - k][0] * erows[j - k][1]
                                    == erows[i - k][1] * erows[j - k][0]) for i, j in zip(pi, pj, strict=True)],
                              dtype=bool)
    for s in range(0, n, step):
        sl = slice(s, min(s + step, n))
        rn = sl.stop - sl.start
        ax, ay, b, bscale = _coefficients(pf[sl], vf[sl], centres, radii, prm.lam)
        with np.errstate(over="ignore", invalid="ignore", divide="ignore"):
            g = (ax * ax + ay * ay) >= prm.eps
            ax2 = np.hstack([ax, np.broadcast_to(ea[:, 0], (rn, m))])
            ay2 = np.hstack([ay, np.broadcast_to(ea[:, 1], (rn, m))])
            b2 = np.hstack([b, np.broadcast_to(eb, (rn, m))])
            # The fixed rows are exact; |h| as their scale only enlarges the error estimates.
            bs2 = np.hstack([bscale, np.broadcast_to(np.abs(eb), (rn, m))])
            g2 = np.hstack([g, np.ones((rn, m), bool)])
            c = _candidates(ax2, ay2, b2, bs2, g2, tf[sl, 0], tf[sl, 1], 1.0, False)
            if fixed_parallel.any():
                # Two fixed rows exactly parallel: their vertex does not exist in exact arithmetic
                # either, so it must not count as "might exist" (which would send every row exact).
                unsure = c.unsure.copy()
                unsure[:, 1 + k + m + np.flatnonzero(fixed_parallel)] = False
                c = _Cands(x=c.x, y=c.y, rho=c.rho, valid=c.valid, unsure=unsure, on=c.on, on_circle=c.on_circle)
            pick, yes, no, ex, bnd, act, _ = _select(c, ax2, ay2, b2, bs2, g2, tf[sl, 0], tf[sl, 1], 1.0, False)
        rows = np.arange(rn)
        ok = yes & ~ex
        ux = np.where(ok, c.x[rows, pick], np.nan)
        uy = np.where(ok, c.y[rows, pick], np.nan)
        ebd = np.where(ok, bnd, np.nan)
        act = ok[:, None] & act[:, :k]
        for i in map(int, np.flatnonzero(ex | (~yes & ~no))):
            r = sl.start + int(i)
            F = Fraction
            orow = []
            for kk in np.flatnonzero(g[i]):
                dx = F(float(pf[r, 0])) - F(float(centres[kk, 0]))
                dy = F(float(pf[r, 1])) - F(float(centres[kk, 1]))
                orow.append(formulas.ecbf_coefficients(dx, dy, F(float(vf[r, 0])), F(float(vf[r, 1])),
                                                       F(prm.lam), F(float(radii[kk]))))
            fe, x, y, a = _exact_select_rows(orow + erows, (float(tf[r, 0]), float(tf[r, 1])))
            ok[i] = fe
            if fe:
                ux[i], uy[i] = x, y
                # Rounded once: half an ulp per component (2^-1074 for subnormals).
                ebd[i] = _U * (abs(x) + abs(y)) + 2 * 2.0**-1074
                act[i] = False
                act[i, np.flatnonzero(g[i])] = a[:len(orow)]
        feas[sl] = ok
        u[sl, 0] = ux
        u[sl, 1] = uy
        bound[sl] = ebd
        active[sl] = act
    active = active[:, back]
    return MultiFilterResult(u=u.reshape(*lead, 2), feasible=feas.reshape(lead),
                             active=active.reshape(*lead, len(back)), norm_active=np.zeros(lead, bool),
                             error_bound=bound.reshape(lead))
