r"""Feasibility maps: where the filter's guarantees hold, over 2-D slices of the state space.

A map evaluates, at every node of a grid over a two-dimensional slice of the
state space :math:`x = (p, v) \in \mathbb{R}^4`, a set of *layers*, each a
named array ``layer[i, j]`` at ``(x[j], y[i])``:

``feasible``
    Proposition II.4's exact test (18), :math:`b(x) \le U_{\max}\|A(x)\|`
    (:func:`cbfverify.is_feasible`): the joint problem (17) has a solution.
``norm_violation_pd``
    The saturate-then-project output (13)+(16) for the PD nominal (6) toward
    ``goal`` has :math:`\|u^*\| > U_{\max}` (beyond rounding, see :data:`NORM_RTOL`).
``norm_violation_worst``
    Some admissible saturated command :math:`\|\tilde u\| \le U_{\max}` is mapped
    to :math:`\|u^*(\tilde u)\| > U_{\max}`; by :func:`worst_case_norm` this
    happens exactly where :math:`b(x) > 0` (and the safeguard does not fire).
``intervention``
    :math:`\|u^* - \tilde u\|` for the PD nominal: how far the projection (14) moves the command.
``ecbf_margin``
    :math:`A u^* - b` for the PD nominal: the slack of the ECBF constraint (10)
    after filtering (0 where the projection is active, negative only where the
    safeguard (16) fired).
``second_order_set``
    The state meets every hypothesis of the corrected Theorem IV.1: :math:`h \ge 0`,
    :math:`z = \dot h + \lambda h \ge 0` and :math:`\|A\|^2 \ge \epsilon` (the
    second-order safe set S2 with the safeguard inactive).
``intersample_dip``
    For the zero-order hold of the PD-nominal :math:`u^*` over one sample period
    ``dt``: :math:`\min(h_k, h_{k+1}) - \min_{t\in[0, dt]} h(t) \ge 0`, how far
    :math:`h` sinks between the samples below both sample values (0 when the
    minimum is at a sample, or the difference is within :data:`DIP_ULPS` unit
    roundoffs of the scale of h, i.e. rounding, unless a hidden collision proves it
    positive: then it is reported and ``dip_below_floor`` set). The minimum is
    :func:`cbfverify.intersample.min_h`; the auxiliary field ``hidden_collision``
    marks :math:`h_{\min} < 0 \le h_k, h_{k+1}`: a collision no sample sees (Remark IV.2).

Where float64 cannot certify a node (an intermediate out of range, a clamped
library value, a predicate within its rounding bound of its threshold), its layers
are decided exactly and its fields correctly rounded (:mod:`cbfverify._map_exact`);
``beyond_range`` marks nodes with a saturated value.

The slices (``MapSpec.slice``), with ``x``/``y`` the grid axes:

``position``
    ``x, y`` = position :math:`p` [m]; the velocity is fixed (``MapSpec.velocity``).
``radial``
    ``x`` = distance :math:`\rho = \|p - p_o\|` [m] along the ray from the obstacle
    centre at angle ``direction_deg``; ``y`` = approach speed :math:`s` [m/s]
    (positive = toward the centre); the tangential speed is fixed
    (``tangential_speed``, positive = counter-clockwise about the centre).
    :math:`p = p_o + \rho e`, :math:`v = -s e + v_t e_\perp`.
``heading``
    ``x`` = speed :math:`\sigma = \|v\|` [m/s]; ``y`` = heading :math:`\theta` [deg]
    of :math:`v`, counter-clockwise from the direction toward the obstacle centre
    (:math:`\theta = 0` is head-on); the position is fixed (``MapSpec.position``).

The figures and the ``.npz`` are written by :func:`render_map` and
:meth:`FeasibilityMap.save_npz`; see ``docs/feasibility_maps.md``.
"""

from __future__ import annotations

import dataclasses
import json
import math
import time
from collections.abc import Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import NDArray

from cbfverify import _map_exact
from cbfverify.errors import InvalidArgument, InvalidParameter
from cbfverify.feasibility import is_feasible
from cbfverify.filters import safety_filter, safety_filter_scalar, saturate
from cbfverify.model import barrier, barrier_rate, ecbf_constraint
from cbfverify.nominal import nominal_pd
from cbfverify.output import save_figure, save_npz
from cbfverify.overlays import OVERLAY_MARGIN, OVERLAY_POINTS, clipped_circle, overlay_box
from cbfverify.params import FilterParams, resolve_params
from cbfverify.progress import Progress
from cbfverify.rounding import UNIT_ROUNDOFF, gamma

__all__ = [
    "AUX_FIELDS",
    "DEFAULT_EXTENTS",
    "DIP_ULPS",
    "ECBF_RTOL",
    "GRID_MIN_ULPS",
    "LAYERS",
    "NORM_RTOL",
    "OVERLAY_MARGIN",
    "OVERLAY_POINTS",
    "SLICES",
    "FeasibilityMap",
    "MapSpec",
    "cell_extent",
    "compute_map",
    "check_grid",
    "grid_axes",
    "grid_problem",
    "load_npz",
    "npz_size_estimate",
    "point_layers",
    "position_slice_circles",
    "render_map",
    "slice_states",
    "spec_from_dict",
    "worst_case_norm",
]

FloatArray = NDArray[np.float64]

#: The slices a map can be drawn over.
SLICES: tuple[str, ...] = ("position", "radial", "heading")
#: The layers of every map, in panel order.
LAYERS: tuple[str, ...] = (
    "feasible",
    "norm_violation_pd",
    "norm_violation_worst",
    "intervention",
    "ecbf_margin",
    "second_order_set",
    "intersample_dip",
)
#: Continuous fields saved beside the layers (the values the boolean layers threshold).
AUX_FIELDS: tuple[str, ...] = (
    "feasibility_margin",  # U_max ||A|| - b, test (18) holds iff >= 0
    "u_norm_pd",  # ||u*|| for the PD nominal
    "u_norm_worst",  # max over the ball of ||u*(u~)||, worst_case_norm
    "h",  # barrier (5)
    "z",  # hdot + lam h, the second-order barrier of Theorem IV.1's proof
    "b",  # b(x), eq. (12); b > 0 <=> worst-case norm violation
    "intersample_min_h",  # min over [0, dt] of h under the ZOH of u*
    "hidden_collision",  # h_min < 0 although h_k >= 0 and h_{k+1} >= 0
    "ecbf_violated",  # A u* - b < 0 beyond its rounding bound (only where the safeguard fires)
    "dip_below_floor",  # intersample_dip reported below DIP_ULPS u * scale: certified positive by signs
    "beyond_range",  # some stored value is saturated (largest float) or a nonzero rounded to 0
)
#: Default extent per slice: (xmin, xmax, ymin, ymax) in the slice's units.
DEFAULT_EXTENTS: dict[str, tuple[float, float, float, float]] = {
    "position": (-4.0, 4.0, -3.0, 3.0),
    "radial": (0.0, 4.0, -2.0, 4.0),
    "heading": (0.0, 4.0, -180.0, 180.0),
}
#: Relative tolerance of the ``norm_violation_pd`` test ``||u*|| > U_max (1 + NORM_RTOL)``.
#: Where the projection is inactive and the command saturated, the exact ||u*|| equals
#: U_max, and the float64 saturation output's norm is within gamma_5 of it
#: (rounding.saturation_error_bound) plus gamma_2 for evaluating the norm: gamma_7
#: (the suite's TOL["saturate_norm_rel"]). One more rounding for the product
#: U_max (1 + tol) gives gamma_8. Smaller excesses are indistinguishable from rounding.
NORM_RTOL: float = gamma(8)
#: Relative rounding bound of the ECBF residual ``A u* - b`` (the suite's
#: TOL["ecbf_residual_rel"]): b takes 9 roundings, the dot product 2, the filter's
#: u* 4, the difference 1, so the computed residual is within gamma_16 of the exact
#: one times the sum of the magnitudes of its terms (:func:`_residual_scale`).
ECBF_RTOL: float = gamma(16)
#: A dip counts only above ``DIP_ULPS`` unit roundoffs of the scale of h over the period
#: (:func:`cbfverify.intersample.h_scale` at ``tau = dt``, the largest over [0, dt]).
#: Below it the difference min(h_k, h_{k+1}) - h_min is rounding: min_h is within a few
#: ulps of that scale (its docstring), and h_{k+1} = barrier(p + v dt + u dt^2/2)
#: takes about 8 roundings on each path (gamma_8 of the scale). Measured on the three
#: standard maps at 400 x 400 (docs/feasibility_maps.md), the rounding-level
#: differences stay below 10 u * scale and genuine dips start above 1e6 u * scale, so
#: 64 is a clean separation with room on both sides.
DIP_ULPS: float = 64.0
#: Largest grid a map accepts (nodes); 25 million nodes take about 3 GB of arrays.
MAX_NODES: int = 25_000_000
#: Smallest node spacing of a grid axis, in float64 ulps at the axis's largest magnitude
#: (:func:`grid_problem`). ``numpy.linspace`` rounds twice per node (the product
#: ``i * step`` and the sum with the start), so a node is within about one ulp of its
#: exact place and two neighbours move by at most two ulps relative to each other. With
#: a spacing of at least 4 ulps that is at most half a cell: the nodes stay strictly
#: increasing and each stays in its own cell of the figure's uniform raster. Below it
#: the nodes coincide or bunch, and the map would show a few columns (or one) stretched
#: over an extent that float64 cannot represent at that magnitude.
GRID_MIN_ULPS: float = 4.0


def _finite(name: str, value: object) -> float:
    if isinstance(value, bool) or not isinstance(value, (int, float, np.integer, np.floating)):
        raise InvalidArgument(f"{name}={value!r} must be a finite number")
    x = float(value)
    if not math.isfinite(x):
        raise InvalidArgument(f"{name}={value!r} must be a finite number")
    return x


def _pair(name: str, value: object) -> tuple[float, float]:
    try:
        items: tuple[Any, ...] = tuple(value)  # type: ignore[arg-type]
    except TypeError:
        raise InvalidArgument(f"{name}={value!r} must be a pair of finite numbers") from None
    if len(items) != 2:
        raise InvalidArgument(f"{name}={value!r} must be a pair of finite numbers")
    return (_finite(name, items[0]), _finite(name, items[1]))


def _axis_problem(name: str, lo: float, hi: float, n: int) -> str | None:
    """Why ``numpy.linspace(lo, hi, n)`` is no usable grid axis in float64, or ``None``."""
    if not lo < hi:
        # Reachable for an extent computed in float64 (a scene's box plus its margin far from
        # the origin): the rounded bounds coincide although the exact ones differ.
        return (f"the {name} interval is empty in float64 ({name}min={lo!r}, {name}max={hi!r}): its width is "
                f"below float64's resolution at |{name}| = {max(abs(lo), abs(hi)):.6g}")
    width = hi - lo
    if not math.isfinite(width):
        return f"the width of the {name} interval, {name}max - {name}min, overflows float64"
    mag = max(abs(lo), abs(hi))
    ulp = float(np.spacing(mag))
    step = width / (n - 1)
    if step < GRID_MIN_ULPS * ulp:
        return (f"float64 cannot resolve its {n} {name} nodes: their spacing ({name}max - {name}min)/{n - 1} = "
                f"{step:.6g} is below {GRID_MIN_ULPS:g} ulps of float64 at |{name}| = {mag:.6g} "
                f"({GRID_MIN_ULPS:g} x {ulp:.6g} = {GRID_MIN_ULPS * ulp:.6g}), so the nodes would coincide or "
                "bunch; use a wider interval, fewer nodes, or coordinates nearer the origin")
    axis = np.linspace(lo, hi, n)
    # Implied by the spacing test (see GRID_MIN_ULPS); checked on the nodes themselves all the same,
    # since they are what the map is computed and drawn on.
    if not bool(np.all(np.diff(axis) > 0.0)):
        return f"its {n} {name} nodes are not strictly increasing in float64"
    return None


def grid_problem(extent: tuple[float, float, float, float], resolution: tuple[int, int]) -> str | None:
    """Why the grid of ``extent`` at ``resolution`` cannot be represented in float64, or ``None``.

    Parameters
    ----------
    extent
        ``(xmin, xmax, ymin, ymax)``, finite floats.
    resolution
        ``(nx, ny)``, nodes per axis, each >= 2.

    Returns
    -------
    str or None
        ``None`` when each axis ``numpy.linspace(min, max, n)`` is strictly increasing
        with a node spacing of at least :data:`GRID_MIN_ULPS` ulps at the axis's largest
        magnitude (and its width is finite); otherwise the reason, one sentence
        fragment naming the axis, for the caller's error message.
    """
    xmin, xmax, ymin, ymax = extent
    nx, ny = resolution
    return _axis_problem("x", xmin, xmax, nx) or _axis_problem("y", ymin, ymax, ny)


def check_grid(extent: tuple[float, float, float, float], resolution: tuple[int, int], *,
               error: type[InvalidArgument] = InvalidArgument) -> None:
    """Raise ``error`` if float64 cannot represent the grid, naming the extent, resolution and reason.

    The one check of :class:`MapSpec`, :func:`grid_axes` and :class:`cbfverify.field_maps.FieldMapSpec`.
    """
    reason = grid_problem(extent, resolution)
    if reason is not None:
        raise error(f"extent={tuple(extent)!r} at resolution {resolution[0]} x {resolution[1]}: {reason}")


def grid_axes(extent: tuple[float, float, float, float], resolution: tuple[int, int]) -> tuple[FloatArray, FloatArray]:
    """The grid axes ``x`` (length nx) and ``y`` (length ny), end points included.

    The one construction of a map's grid (:class:`MapSpec` and
    :func:`cbfverify.field_maps.compute_field_map`): ``numpy.linspace`` per axis.

    Raises
    ------
    InvalidArgument
        If float64 cannot represent the grid (:func:`grid_problem`).
    """
    check_grid(extent, resolution)
    xmin, xmax, ymin, ymax = extent
    nx, ny = resolution
    return np.linspace(xmin, xmax, nx), np.linspace(ymin, ymax, ny)


@dataclass(frozen=True, slots=True)
class MapSpec:
    """What a feasibility map shows: the slice, its grid, and the closed loop's parameters.

    Parameters
    ----------
    slice
        ``"position"``, ``"radial"`` or ``"heading"`` (see the module docstring).
    extent
        ``(xmin, xmax, ymin, ymax)`` of the grid in the slice's units; ``None``
        takes :data:`DEFAULT_EXTENTS`. Both intervals must be non-empty; distances
        (radial) and speeds (heading) must be ``>= 0``.
    resolution
        Nodes per axis: ``N`` (an N x N grid) or ``(nx, ny)``; each at least 2.
    velocity
        Fixed velocity [m/s] of the ``position`` slice.
    tangential_speed
        Fixed tangential speed :math:`v_t` [m/s] of the ``radial`` slice.
    direction_deg
        Angle [deg] of the ray from the obstacle centre along which the ``radial``
        slice lies (180: the robot west of the obstacle, as in Table I's start).
    position
        Fixed position [m] of the ``heading`` slice.
    goal, kp, kd
        The PD nominal (6) whose filtered command the PD layers use (Table I).
    dt
        Sample period [s] of the ``intersample_dip`` layer (Table I: 0.01).
    params
        Filter parameters (Table I by default).

    Raises
    ------
    InvalidArgument
        For an unknown slice, an empty or non-finite extent, a resolution below 2
        or above :data:`MAX_NODES` nodes, an extent whose grid float64 cannot resolve
        at that resolution (:func:`grid_problem`), a non-positive ``dt``, ``kp`` or ``kd``.
    """

    slice: str = "position"
    extent: tuple[float, float, float, float] | None = None
    resolution: int | tuple[int, int] = 200
    velocity: tuple[float, float] = (1.0, 0.0)
    tangential_speed: float = 0.0
    direction_deg: float = 180.0
    position: tuple[float, float] = (-2.0, 0.5)
    goal: tuple[float, float] = (5.0, 0.0)
    kp: float = 1.0
    kd: float = 0.5
    dt: float = 0.01
    params: FilterParams = field(default_factory=FilterParams)

    def __post_init__(self) -> None:
        # object.__setattr__: the dataclass is frozen; values are normalised to floats.
        if self.slice not in SLICES:
            raise InvalidArgument(f"slice={self.slice!r} must be one of {SLICES}")
        ext = DEFAULT_EXTENTS[self.slice] if self.extent is None else self.extent
        try:
            items = tuple(ext)
        except TypeError:
            raise InvalidArgument(f"extent={ext!r} must be four finite numbers (xmin, xmax, ymin, ymax)") from None
        if len(items) != 4:
            raise InvalidArgument(f"extent={ext!r} must be four finite numbers (xmin, xmax, ymin, ymax)")
        xmin, xmax, ymin, ymax = (_finite("extent", e) for e in items)
        if not xmin < xmax:
            raise InvalidArgument(f"extent={ext!r} is empty: xmin={xmin!r} must be < xmax={xmax!r}")
        if not ymin < ymax:
            raise InvalidArgument(f"extent={ext!r} is empty: ymin={ymin!r} must be < ymax={ymax!r}")
        if self.slice == "radial" and xmin < 0:
            raise InvalidArgument(f"extent={ext!r}: the radial slice's x is a distance, xmin={xmin!r} must be >= 0")
        if self.slice == "heading" and xmin < 0:
            raise InvalidArgument(f"extent={ext!r}: the heading slice's x is a speed, xmin={xmin!r} must be >= 0")
        object.__setattr__(self, "extent", (xmin, xmax, ymin, ymax))
        res = self.resolution
        pair = (res, res) if isinstance(res, (int, np.integer)) and not isinstance(res, bool) else res
        try:
            nx, ny = pair  # type: ignore[misc]
        except (TypeError, ValueError):
            raise InvalidArgument(f"resolution={res!r} must be an integer >= 2 or a pair of them") from None
        for n in (nx, ny):
            if isinstance(n, bool) or not isinstance(n, (int, np.integer)) or n < 2:
                raise InvalidArgument(f"resolution={res!r} must be an integer >= 2 or a pair of them")
        if int(nx) * int(ny) > MAX_NODES:
            raise InvalidArgument(f"resolution={res!r} gives {int(nx) * int(ny):,} nodes, above {MAX_NODES:,}")
        object.__setattr__(self, "resolution", (int(nx), int(ny)))
        # Checked here, before any work: a grid whose nodes coincide in float64 would give a
        # degenerate map (a few columns stretched over the extent) and no error.
        check_grid((xmin, xmax, ymin, ymax), (int(nx), int(ny)))
        object.__setattr__(self, "velocity", _pair("velocity", self.velocity))
        object.__setattr__(self, "position", _pair("position", self.position))
        object.__setattr__(self, "goal", _pair("goal", self.goal))
        object.__setattr__(self, "tangential_speed", _finite("tangential_speed", self.tangential_speed))
        object.__setattr__(self, "direction_deg", _finite("direction_deg", self.direction_deg))
        for name in ("kp", "kd", "dt"):
            x = _finite(name, getattr(self, name))
            if not x > 0:
                raise InvalidArgument(f"{name}={getattr(self, name)!r} must be a positive finite number")
            object.__setattr__(self, name, x)
        if not isinstance(self.params, FilterParams):
            raise InvalidParameter(f"params={self.params!r} must be a FilterParams")

    @property
    def shape(self) -> tuple[int, int]:
        """Grid shape ``(ny, nx)``: ``layer[i, j]`` is at ``(x[j], y[i])``."""
        nx, ny = self.resolution  # type: ignore[misc]
        return (ny, nx)

    def axes(self) -> tuple[FloatArray, FloatArray]:
        """The grid axes ``x`` (length nx) and ``y`` (length ny), end points included (:func:`grid_axes`)."""
        return grid_axes(self.extent, self.resolution)  # type: ignore[arg-type]

    def axis_labels(self) -> tuple[str, str]:
        """Axis labels with units."""
        if self.slice == "position":
            return "$p_x$ [m]", "$p_y$ [m]"
        if self.slice == "radial":
            return "distance to obstacle centre $\\|p - p_o\\|$ [m]", "approach speed $s$ [m/s]"
        return "speed $\\|v\\|$ [m/s]", "heading from obstacle direction $\\theta$ [deg]"

    def to_dict(self) -> dict[str, Any]:
        """JSON-ready description (saved in the ``.npz`` as ``spec``)."""
        return {
            "slice": self.slice, "extent": list(self.extent),  # type: ignore[arg-type]
            "resolution": list(self.resolution),  # type: ignore[arg-type]
            "velocity": list(self.velocity), "tangential_speed": self.tangential_speed,
            "direction_deg": self.direction_deg, "position": list(self.position), "goal": list(self.goal),
            "kp": self.kp, "kd": self.kd, "dt": self.dt, "params": self.params.to_dict(),
        }


def slice_states(spec: MapSpec) -> tuple[FloatArray, FloatArray]:
    """Positions and velocities of the grid nodes, each of shape ``(ny, nx, 2)``.

    Node ``[i, j]`` is the state at ``(x[j], y[i])`` of the slice (module docstring).
    """
    x, y = spec.axes()
    ny, nx = spec.shape
    o = np.asarray(spec.params.obstacle_center)
    if spec.slice == "position":
        p = np.empty((ny, nx, 2))
        p[..., 0] = x[None, :]
        p[..., 1] = y[:, None]
        v = np.broadcast_to(np.asarray(spec.velocity), (ny, nx, 2))
        return p, v
    if spec.slice == "radial":
        phi = math.radians(spec.direction_deg)
        e = np.array([math.cos(phi), math.sin(phi)])
        e_perp = np.array([-e[1], e[0]])
        p = np.broadcast_to(o + x[:, None] * e, (ny, nx, 2))
        v = -y[:, None, None] * e + spec.tangential_speed * e_perp
        v = np.broadcast_to(v, (ny, nx, 2))
        return p, v
    # heading: the reference direction points from p to the obstacle centre (east if p = p_o).
    pos = np.asarray(spec.position)
    d = o - pos
    beta = math.atan2(d[1], d[0]) if (d[0] != 0.0 or d[1] != 0.0) else 0.0
    ang = beta + np.radians(y)
    v = np.empty((ny, nx, 2))
    v[..., 0] = x[None, :] * np.cos(ang)[:, None]
    v[..., 1] = x[None, :] * np.sin(ang)[:, None]
    return np.broadcast_to(pos, (ny, nx, 2)), v


def worst_case_norm(p: Any, v: Any, params: FilterParams | None = None) -> FloatArray:
    r"""Worst output norm of the filter over every admissible saturated command.

    For a state with :math:`\|A\|^2 \ge \epsilon`, write :math:`\hat a = A^\top/\|A\|`
    and :math:`c = b/\|A\|` (the signed offset of the constraint line :math:`A u = b`
    along :math:`\hat a`). Split :math:`\tilde u = s\hat a + t\hat a_\perp` with
    :math:`s^2 + t^2 \le U^2`. The projection (14) replaces :math:`s` by
    :math:`\max(s, c)` and keeps :math:`t`, so
    :math:`\|u^*\|^2 = \max(s, c)^2 + t^2`. Over the ball:

    * where :math:`s \ge c` the command is unchanged and :math:`\|u^*\| \le U`;
    * where :math:`s < c`, :math:`\|u^*\|^2 = c^2 + t^2 \le c^2 + U^2 - s^2`. If
      :math:`c > 0` the choice :math:`s = 0, t = \pm U` is admissible and gives
      :math:`c^2 + U^2`; if :math:`c \le 0`, :math:`s < c \le 0` forces
      :math:`s^2 > c^2` and the norm stays below :math:`U`.

    Hence

    .. math::
        \max_{\|\tilde u\| \le U} \|u^*(\tilde u)\| = \sqrt{U^2 + \max(0, b/\|A\|)^2},

    attained at :math:`\tilde u = \pm U \hat a_\perp` (the ball's points tangent to the
    constraint's normal), and it exceeds :math:`U` **exactly when** :math:`b > 0`:
    whenever the origin violates the ECBF constraint, some admissible command is pushed
    out of the ball, however feasible (18) the state is. Where the safeguard (16) fires
    the command passes unchanged and the worst norm is :math:`U`.

    Parameters
    ----------
    p, v
        Shape ``(..., 2)``; leading axes broadcast.
    params
        Filter parameters; Table I defaults when omitted.

    Returns
    -------
    ndarray, shape ``(...)``
        Evaluated as ``sqrt(U*U + c*c)`` with ``c = max(0, b) / sqrt(||A||^2)``.
    """
    params = resolve_params(params)
    a, b = ecbf_constraint(p, v, params)
    return _worst_norm_from(a, b, params)


def _worst_norm_from(a: FloatArray, b: FloatArray, params: FilterParams) -> FloatArray:
    a2 = a[..., 0] * a[..., 0] + a[..., 1] * a[..., 1]
    guarded = a2 >= params.eps
    with np.errstate(divide="ignore", invalid="ignore", over="ignore"):
        c = np.where(guarded, np.maximum(b, 0.0) / np.sqrt(np.where(guarded, a2, 1.0)), 0.0)
        u = params.u_max
        return np.asarray(np.sqrt(u * u + c * c))


def _residual_scale(dx: Any, dy: Any, vx: Any, vy: Any, ux: Any, uy: Any, lam: float, r: float) -> Any:
    """Sum of the magnitudes of the terms of ``A u - b`` (floats or arrays alike)."""
    return (abs(2.0 * dx * ux) + abs(2.0 * dy * uy) + 2.0 * (vx * vx + vy * vy)
            + 4.0 * lam * (abs(dx * vx) + abs(dy * vy)) + lam * lam * (dx * dx + dy * dy + r * r))


def _intersample() -> tuple[Any, Any]:
    # Imported late: cbfverify.intersample is the one implementation of the exact
    # intersample minimum (and of the scale its accuracy is quoted in); maps only call it.
    from cbfverify.intersample import h_scale, min_h

    return min_h, h_scale


@dataclass(frozen=True)
class FeasibilityMap:
    """A computed map: the grid, the states, every layer and the auxiliary fields.

    ``layers[name][i, j]`` and ``fields[name][i, j]`` are at ``(x[j], y[i])``, the
    state ``(position[i, j], velocity[i, j])``.
    """

    spec: MapSpec
    x: FloatArray
    y: FloatArray
    position: FloatArray
    velocity: FloatArray
    layers: Mapping[str, NDArray[Any]]
    fields: Mapping[str, NDArray[Any]]
    seconds: float

    def recheck(self, n: int = 32, seed: int = 0) -> list[str]:
        """Recompute ``n`` random nodes pointwise (:func:`point_layers`); the mismatches.

        Returns a list of ``"layer[i, j]: map=.. point=.."`` strings, empty when every
        value agrees (bit for bit: both paths evaluate the same float operations).
        """
        rng = np.random.default_rng(seed)
        ny, nx = self.spec.shape
        bad: list[str] = []
        for _ in range(n):
            i, j = int(rng.integers(ny)), int(rng.integers(nx))
            pt = point_layers(self.position[i, j], self.velocity[i, j], self.spec)
            for name, value in pt.items():
                got = (self.layers.get(name) if name in self.layers else self.fields[name])[i, j]  # type: ignore[index]
                if not (got == value or (np.isnan(got) and np.isnan(value))):
                    bad.append(f"{name}[{i}, {j}]: map={got!r} point={value!r}")
        return bad

    def npz_arrays(self) -> dict[str, Any]:
        """The arrays :meth:`save_npz` writes (see ``docs/feasibility_maps.md``).

        The grid is stored once, as its axes ``x`` and ``y``; the states in the
        smallest shape that broadcasts to ``(ny, nx, 2)``, and not at all where they
        are the grid itself (the position slice's ``position``, ``(x[j], y[i])``).
        :func:`load_npz` gives every state back at full shape.
        """
        ny, nx = self.spec.shape
        out: dict[str, Any] = {"x": self.x, "y": self.y}
        if self.spec.slice == "position":
            out["velocity"] = np.asarray(self.spec.velocity)
        elif self.spec.slice == "radial":
            # position depends on x only, velocity on y only.
            out["position"] = np.ascontiguousarray(self.position[:1, :, :])
            out["velocity"] = np.ascontiguousarray(self.velocity[:, :1, :])
        else:
            out["position"] = np.asarray(self.spec.position)
            out["velocity"] = np.ascontiguousarray(self.velocity)
        out.update({k: np.asarray(a) for k, a in self.layers.items()})
        out.update({k: np.asarray(a) for k, a in self.fields.items()})
        out["slice"] = np.array(self.spec.slice)
        out["spec"] = np.array(json.dumps(self.spec.to_dict()))
        return out

    def save_npz(self, path: str | Path) -> Path:
        """Write :meth:`npz_arrays` to ``path``, compressed (the format of ``numpy.savez_compressed``).

        Atomic and byte-reproducible (:func:`cbfverify.output.save_npz`); the folder is
        created if missing. Returns the path written (``.npz`` appended when missing, as
        numpy does).
        """
        Path(path).parent.mkdir(parents=True, exist_ok=True)
        return save_npz(path, self.npz_arrays(), option="npz")


def spec_from_dict(data: Mapping[str, Any]) -> MapSpec:
    """The :class:`MapSpec` of :meth:`MapSpec.to_dict` (the ``spec`` entry of a map's ``.npz``)."""
    d = dict(data)
    params = FilterParams.from_dict(dict(d.pop("params")))
    d = {k: tuple(v) if isinstance(v, list) else v for k, v in d.items()}
    return MapSpec(**d, params=params)


def load_npz(path: str | Path) -> dict[str, Any]:
    """Every array of a map's ``.npz``, with ``position`` and ``velocity`` at full shape ``(ny, nx, 2)``.

    The file stores the states compactly (:meth:`FeasibilityMap.npz_arrays`); they are
    recomputed from its ``spec`` by :func:`slice_states`, the function that produced
    them, so they equal the map's states bit for bit. ``slice`` and ``spec`` are
    returned as a string and a dictionary.
    """
    with np.load(Path(path), allow_pickle=False) as data:
        out: dict[str, Any] = {k: data[k] for k in data.files}
    out["slice"] = str(out["slice"])
    out["spec"] = json.loads(str(out["spec"]))
    p3, v3 = slice_states(spec_from_dict(out["spec"]))
    out["position"], out["velocity"] = p3, v3
    return out


def npz_size_estimate(spec: MapSpec) -> int:
    """Bytes of the arrays of ``spec``'s ``.npz`` before compression (the upper end of the file's size).

    Measured per node on a 2 x 2 map of the same slice, so that it counts every
    layer and field there is, whatever their dtypes.
    """
    ny, nx = spec.shape
    total = 0.0
    for a in compute_map(dataclasses.replace(spec, resolution=2)).npz_arrays().values():
        a = np.asarray(a)
        lead = a.shape[:2] if a.ndim >= 2 else ()
        if lead == (2, 2):
            total += a.nbytes * (nx * ny) / 4.0  # per node
        elif lead == (1, 2):
            total += a.nbytes * nx / 2.0
        elif lead == (2, 1):
            total += a.nbytes * ny / 2.0
        else:
            total += a.nbytes  # axes are counted below; fixed vectors and strings as they are
    return int(total + 8 * (nx + ny))


#: Nodes per block of :func:`compute_map`: every layer is pointwise, so blocks give the same bits
#: as one call; a block of 2**16 nodes takes a few tens of ms, so Ctrl-C / SIGTERM (seen by Python
#: only between compiled calls) stops a large map promptly (issue 15, item 2).
MAP_BLOCK = 1 << 16


def compute_map(spec: MapSpec, *, progress: Progress | None = None) -> FeasibilityMap:
    """Evaluate every layer of :data:`LAYERS` (and :data:`AUX_FIELDS`) on the grid of ``spec``.

    Vectorised: each quantity is a call of the compiled batch API
    (:func:`cbfverify.is_feasible`, :func:`cbfverify.safety_filter`, ...) on blocks of
    :data:`MAP_BLOCK` nodes; every quantity is pointwise, so node ``[i, j]`` equals the
    pointwise API at that state bit for bit (:func:`point_layers`,
    :meth:`FeasibilityMap.recheck`) whatever the block size.

    ``progress`` (default: silent) shows a bar over the nodes, and one over the nodes recomputed
    exactly where there are many (at huge magnitudes every node is, milliseconds each: a review
    saw a 300 x 300 map run for minutes with nothing on the screen).

    Raises
    ------
    InvalidArgument
        Through :class:`MapSpec` validation; ``NonFiniteInput`` if a slice state
        overflows (an extent beyond ~1e150).
    """
    t0 = time.perf_counter()
    prog = Progress(enabled=False) if progress is None else progress
    ny, nx = spec.shape
    p3, v3 = slice_states(spec)
    p = np.ascontiguousarray(p3).reshape(-1, 2)
    v = np.ascontiguousarray(v3).reshape(-1, 2)
    blocks = []
    with prog.stage("map", total=len(p), unit="node") as bar:
        for i in range(0, len(p), MAP_BLOCK):
            pb, vb = p[i:i + MAP_BLOCK], v[i:i + MAP_BLOCK]
            blocks.append(_map_block(pb, vb, spec, prog))
            bar.advance(len(pb))
    layers = {k: np.concatenate([bl[0][k] for bl in blocks]) for k in blocks[0][0]}
    fields = {k: np.concatenate([bl[1][k] for bl in blocks]) for k in blocks[0][1]}
    shaped = {k: a_.reshape(ny, nx) for k, a_ in layers.items()}
    fshaped = {k: a_.reshape(ny, nx) for k, a_ in fields.items()}
    x, y = spec.axes()
    return FeasibilityMap(spec=spec, x=x, y=y, position=p3, velocity=v3, layers=shaped, fields=fshaped,
                          seconds=time.perf_counter() - t0)


def _map_block(p: NDArray[np.float64], v: NDArray[np.float64],
               spec: MapSpec, progress: Progress | None = None) -> tuple[dict[str, Any], dict[str, Any]]:
    """Every layer and auxiliary field on the nodes ``p``, ``v`` (flat ``(n, 2)``), as flat arrays."""
    prm = spec.params
    u_nom = nominal_pd(p, v, np.asarray(spec.goal), kp=spec.kp, kd=spec.kd)
    u_sat = saturate(u_nom, prm.u_max)
    u = safety_filter(p, v, u_nom, prm)
    a, b = ecbf_constraint(p, v, prm)
    h = barrier(p, prm)
    dt = spec.dt
    min_h, h_scale = _intersample()
    h_min, _tau = min_h(p, v, u, dt, prm)
    h_min = np.asarray(h_min, dtype=np.float64).reshape(-1)
    next_scale = h_scale(p, v, u, dt, prm)
    d = p - np.asarray(prm.obstacle_center)
    # Overflow and underflow here are expected at huge and tiny magnitudes: every node where they
    # happen (or where a sum is not surely of the sign computed) is recomputed exactly below
    # (_certify), so the float64 values they spoil are never returned.
    with np.errstate(over="ignore", invalid="ignore", under="ignore"):
        a2 = a[:, 0] * a[:, 0] + a[:, 1] * a[:, 1]
        z = barrier_rate(p, v, prm) + prm.lam * h
        u_norm = np.sqrt(u[:, 0] * u[:, 0] + u[:, 1] * u[:, 1])
        dux = u[:, 0] - u_sat[:, 0]
        duy = u[:, 1] - u_sat[:, 1]
        worst = _worst_norm_from(a, b, prm)
        h_next = _h_at(p + v * dt + u * (0.5 * dt * dt), prm)
        dip = np.minimum(h, h_next) - h_min
        dip_floor = DIP_ULPS * UNIT_ROUNDOFF * next_scale
        em = a[:, 0] * u[:, 0] + a[:, 1] * u[:, 1] - b
        scale = _residual_scale(d[:, 0], d[:, 1], v[:, 0], v[:, 1], u[:, 0], u[:, 1], prm.lam, prm.obstacle_radius)
        em_threshold = -(ECBF_RTOL * scale)
        hidden = (h_min < 0.0) & (h >= 0.0) & (h_next >= 0.0)
        # A dip below the rounding floor is still reported where signs certify it (a hidden collision).
        shown = (dip > dip_floor) | (hidden & (dip > 0.0))
        layers = {
            "feasible": is_feasible(p, v, prm),
            "norm_violation_pd": u_norm > prm.u_max * (1.0 + NORM_RTOL),
            "norm_violation_worst": (b > 0.0) & (a2 >= prm.eps),
            "intervention": np.sqrt(dux * dux + duy * duy),
            "ecbf_margin": em,
            "second_order_set": (h >= 0.0) & (z >= 0.0) & (a2 >= prm.eps),
            "intersample_dip": np.where(shown, dip, 0.0),
        }
        fields = {
            "feasibility_margin": prm.u_max * np.sqrt(a2) - b,
            "u_norm_pd": u_norm,
            "u_norm_worst": worst,
            "h": h,
            "z": z,
            "b": b,
            "intersample_min_h": h_min,
            "hidden_collision": hidden,
            "ecbf_violated": em < em_threshold,
            "dip_below_floor": shown & ~(dip > dip_floor),
            "beyond_range": np.zeros(len(p), dtype=np.bool_),
        }
    values = {"a2": a2, "h": h, "z": z, "b": b, "u_norm": u_norm, "em_scale": scale, "h_next": h_next,
              "next_scale": next_scale}
    _certify(layers, fields, p, v, u, u_sat, h_min, values, spec, progress)
    return layers, fields


def _h_at(q: FloatArray, prm: FilterParams) -> FloatArray:
    """``barrier`` at the next samples ``q`` ``(n, 2)``; +inf where ``q`` left the float64 range.

    The next sample overflows at huge ``dt`` (1e160: a review, "p contains NaN or infinite
    values"); there h's scale at ``dt`` overflows too, so :func:`_certify` recomputes the node
    exactly and the +inf is never returned.
    """
    fin = np.isfinite(q).all(axis=1)
    out = np.full(q.shape[0], np.inf)
    if fin.any():
        out[fin] = np.asarray(barrier(q[fin], prm), dtype=np.float64).reshape(-1)
    return out


def _certify(layers: dict[str, Any], fields: dict[str, Any], p: FloatArray, v: FloatArray, u: FloatArray,
             u_sat: FloatArray, h_min: FloatArray, values: dict[str, FloatArray], spec: MapSpec,
             progress: Progress | None = None) -> None:
    """Recompute, in place and exactly, every node whose float64 layers are not certified.

    :func:`cbfverify._map_exact.uncertified` finds them (overflow, underflow, a clamped library
    value: every value is recomputed; or, in range, a predicate's float value within its rounding
    bound of the threshold: the predicates and :data:`_DECIDED_EXACTLY` are);
    :func:`cbfverify._map_exact.exact_node` gives their exact predicates and correctly rounded
    fields. ``feasible`` is exact already (:func:`cbfverify.is_feasible`). The one step shared by
    :func:`compute_map` and :func:`point_layers`, so that both return the same bits.

    ``ecbf_violated`` is not in :data:`_DECIDED_EXACTLY`: in range it keeps its float64 test, since
    its threshold is the residual's rounding bound by design (:mod:`cbfverify._map_exact`). The
    dip's rounding floor is computed exactly there too (the float one under- or overflows where
    the scale leaves the range).
    """
    prm = spec.params
    thr = prm.u_max * (1.0 + NORM_RTOL)
    out, near = _map_exact.uncertified(p, v, u, u_sat, h_min, {"norm": thr}, values, prm)
    todo = np.flatnonzero(out | near)
    # A bar only where the exact nodes take a while (each is milliseconds): not for the few
    # rounding-level nodes of an ordinary map.
    prog = progress if progress is not None and len(todo) >= _EXACT_BAR_MIN else Progress(enabled=False)
    with prog.stage("exact nodes", total=len(todo), unit="node") as bar:
        for i in todo:
            node = _map_exact.exact_node(
                (float(p[i, 0]), float(p[i, 1])), (float(v[i, 0]), float(v[i, 1])),
                (float(u[i, 0]), float(u[i, 1])), (float(u_sat[i, 0]), float(u_sat[i, 1])), float(h_min[i]),
                params=prm, dt=spec.dt, norm_threshold=thr, ecbf_rtol=ECBF_RTOL, dip_ulps=DIP_ULPS)
            # In range, only the undecided predicates and the fields whose sign they state change (by
            # rounding-level amounts); the other fields keep their float64 values in the written order.
            for name in node if out[i] else _DECIDED_EXACTLY:
                (layers if name in layers else fields)[name][i] = node[name]
            bar.advance()


#: Exact nodes in a block from which :func:`_certify` shows a bar (about a second of them).
_EXACT_BAR_MIN = 256


#: What an in-range node whose float64 predicates are undecided takes from the exact evaluation.
_DECIDED_EXACTLY: tuple[str, ...] = ("norm_violation_pd", "norm_violation_worst", "second_order_set",
                                     "hidden_collision", "h", "z", "b", "intersample_dip", "dip_below_floor")


def point_layers(p: Any, v: Any, spec: MapSpec) -> dict[str, Any]:
    """Every layer and auxiliary field at one state, through the pointwise API.

    The independent twin of :func:`compute_map` for one state: the scalar fast path
    :func:`cbfverify.safety_filter_scalar` instead of the batch filter, plain Python
    floats instead of array arithmetic (the same IEEE operations in the same order,
    so the values agree bit for bit). A state whose float64 values are not certified is
    recomputed exactly by the same step as in the map (:func:`_certify`).

    Parameters
    ----------
    p, v
        One position and one velocity, each a pair of floats.
    spec
        Supplies the goal, gains, ``dt`` and filter parameters (its slice is ignored).
    """
    prm = spec.params
    px, py = (float(c) for c in p)
    vx, vy = (float(c) for c in v)
    pa = np.array([px, py])
    va = np.array([vx, vy])
    unx, uny = (float(c) for c in nominal_pd(pa, va, np.asarray(spec.goal), kp=spec.kp, kd=spec.kd))
    sx, sy = (float(c) for c in saturate(np.array([unx, uny]), prm.u_max))
    ux, uy = safety_filter_scalar(px, py, vx, vy, unx, uny, prm)
    a, b_arr = ecbf_constraint(pa, va, prm)
    ax, ay, b = float(a[0]), float(a[1]), float(b_arr)
    h = float(barrier(pa, prm))
    dt = spec.dt
    ua = np.array([ux, uy])
    min_h, h_scale = _intersample()
    h_min_arr, _ = min_h(pa, va, ua, dt, prm)
    h_min = float(np.asarray(h_min_arr).reshape(()))
    next_scale = float(h_scale(pa, va, ua, dt, prm))
    ox, oy = prm.obstacle_center
    # Python floats give inf silently on overflow; the numpy scalars (barrier_rate, barrier) would
    # warn: silenced as in _map_block, for the same reason (uncertified nodes are recomputed).
    with np.errstate(over="ignore", invalid="ignore", under="ignore"):
        a2 = ax * ax + ay * ay
        z = float(barrier_rate(pa, va, prm)) + prm.lam * h
        u_norm = math.sqrt(ux * ux + uy * uy)
        c = max(b, 0.0) / math.sqrt(a2) if a2 >= prm.eps else 0.0
        h_next = float(_h_at((pa + va * dt + ua * (0.5 * dt * dt)).reshape(1, 2), prm)[0])
        dip = min(h, h_next) - h_min
        dip_floor = DIP_ULPS * UNIT_ROUNDOFF * next_scale
        dux, duy = ux - sx, uy - sy
        em = ax * ux + ay * uy - b
        scale = _residual_scale(px - ox, py - oy, vx, vy, ux, uy, prm.lam, prm.obstacle_radius)
        em_threshold = -(ECBF_RTOL * scale)
        hidden = h_min < 0.0 and h >= 0.0 and h_next >= 0.0
        shown = dip > dip_floor or (hidden and dip > 0.0)
        out: dict[str, Any] = {
            "feasible": bool(is_feasible(pa, va, prm)),
            "norm_violation_pd": u_norm > prm.u_max * (1.0 + NORM_RTOL),
            "norm_violation_worst": b > 0.0 and a2 >= prm.eps,
            "intervention": math.sqrt(dux * dux + duy * duy),
            "ecbf_margin": em,
            "second_order_set": h >= 0.0 and z >= 0.0 and a2 >= prm.eps,
            "intersample_dip": dip if shown else 0.0,
            "feasibility_margin": prm.u_max * math.sqrt(a2) - b,
            "u_norm_pd": u_norm,
            "u_norm_worst": math.sqrt(prm.u_max * prm.u_max + c * c),
            "h": h,
            "z": z,
            "b": b,
            "intersample_min_h": h_min,
            "hidden_collision": hidden,
            "ecbf_violated": em < em_threshold,
            "dip_below_floor": shown and not dip > dip_floor,
            "beyond_range": False,
        }
    arrays = {k: np.array([x]) for k, x in out.items()}
    values = {k: np.array([x], dtype=np.float64) for k, x in
              (("a2", a2), ("h", h), ("z", z), ("b", b), ("u_norm", u_norm), ("em_scale", scale),
               ("h_next", h_next), ("next_scale", next_scale))}
    layers = {k: arrays[k] for k in LAYERS}
    fields = {k: arrays[k] for k in AUX_FIELDS}
    _certify(layers, fields, pa[None, :], va[None, :], ua[None, :], np.array([[sx, sy]]), np.array([h_min]),
             values, spec)
    return {k: (layers | fields)[k][0].item() for k in out}


def position_slice_circles(velocity: Any, params: FilterParams | None = None) -> dict[str, tuple[FloatArray, float]]:
    r"""Closed-form boundaries of the position slice at fixed velocity ``v``: circles.

    With :math:`d = p - p_o`, completing the square:

    * S2 boundary :math:`z = 2 d^\top v + \lambda(\|d\|^2 - r_o^2) = 0`:
      :math:`\|d + v/\lambda\|^2 = r_o^2 + \|v\|^2/\lambda^2`;
    * worst-case norm boundary :math:`b = 0` (eq. (12)):
      :math:`\|d + 2v/\lambda\|^2 = r_o^2 + 2\|v\|^2/\lambda^2`;
    * the safe-set boundary :math:`h = 0`: :math:`\|d\| = r_o`.

    ``z >= 0`` and ``b <= 0`` hold *outside* their circles. The feasibility boundary
    :math:`U\|A\| = b` is not a circle (it is the polar curve
    :math:`\lambda^2\rho^2 + (2U + 4\lambda\|v\|\cos\alpha)\rho + 2\|v\|^2 - \lambda^2 r_o^2 = 0`,
    with :math:`\alpha` the angle between :math:`d` and :math:`v`) and is drawn as
    the zero contour of the exact margin.

    Returns
    -------
    dict
        ``{"h": (centre, radius), "z": (centre, radius), "b": (centre, radius)}``.
    """
    params = resolve_params(params)
    vx, vy = _pair("velocity", velocity)
    o = np.asarray(params.obstacle_center)
    lam, r = params.lam, params.obstacle_radius
    vv = np.array([vx, vy])
    # |v| / lam, not v2 / lam**2: at lam = 1e-300 lam * lam underflows to 0 and the division raised
    # ZeroDivisionError (0 / 0 at v = 0), although |v| / lam = 1e300 is finite. A float division by a
    # nonzero lam overflows to inf instead of raising, and hypot neither overflows in the square nor
    # loses r beside a huge |v| / lam; an infinite radius or centre is a circle at infinity, which
    # overlays.clipped_circle draws as absent.
    s = math.hypot(vx, vy) / lam
    # Drawn circles only: at huge speeds their centres and radii overflow to inf (the overlay is
    # then off the figure), which is no reason for a RuntimeWarning on the command line.
    with np.errstate(over="ignore"):
        return {
            "h": (o.copy(), r),
            "z": (o - vv / lam, math.hypot(r, s)),
            "b": (o - 2.0 * vv / lam, math.hypot(r, math.sqrt(2.0) * s)),
        }


# ---- rendering ------------------------------------------------------------------------------

_PANEL_TITLES = {
    "feasible": "feasible: test (18), $b \\leq U_{max}\\|A\\|$",
    "norm_violation_pd": "norm_violation_pd: $\\|u^*\\|/U_{max}$, PD nominal",
    "norm_violation_worst": "norm_violation_worst: $\\mathrm{max}_{\\|\\tilde u\\| \\leq U_{max}}\\|u^*\\|/U_{max}$",
    "intervention": "intervention: $\\|u^* - \\tilde u\\|$ [m/s$^2$]",
    "ecbf_margin": "ecbf_margin: $A u^* - b$ [m$^2$/s$^2$]",
    "second_order_set": "second_order_set: $h\\geq 0,\\ \\dot h + \\lambda h \\geq 0$",
    "intersample_dip": "intersample_dip: $\\min(h_k,h_{k+1}) - \\mathrm{min}_{[0,dt]}\\, h$ [m$^2$]",
}


def _title(spec: MapSpec) -> str:
    prm = spec.params
    o = prm.obstacle_center
    head = {
        "position": f"position slice, $v$ = ({spec.velocity[0]:g}, {spec.velocity[1]:g}) m/s",
        "radial": f"radial slice, ray at {spec.direction_deg:g}$^\\circ$, $v_t$ = {spec.tangential_speed:g} m/s",
        "heading": f"heading slice, $p$ = ({spec.position[0]:g}, {spec.position[1]:g}) m",
    }[spec.slice]
    return (f"{head}   |   $\\lambda$ = {prm.lam:g}, $U_{{max}}$ = {prm.u_max:g} m/s$^2$, "
            f"$p_o$ = ({o[0]:g}, {o[1]:g}) m, $r_o$ = {prm.obstacle_radius:g} m, $\\epsilon$ = {prm.eps:g}, "
            f"PD goal ({spec.goal[0]:g}, {spec.goal[1]:g}), $k_p$ = {spec.kp:g}, $k_d$ = {spec.kd:g}, "
            f"dt = {spec.dt:g} s")


def cell_extent(x: FloatArray, y: FloatArray) -> tuple[float, float, float, float]:
    """The ``imshow`` extent that centres each grid node in its cell: the node range widened by half a cell.

    ``x``, ``y`` are a map's uniform node axes (at least 2 nodes each). With the node range itself as
    the extent, the raster's n cells span n - 1 spacings, and a node's cell lies up to half a cell
    off it (a review: a scene map drew a layer true at (0.6, 1) over the obstacle at x in [-1, 1]).
    """
    dx = (float(x[-1]) - float(x[0])) / (len(x) - 1)
    dy = (float(y[-1]) - float(y[0])) / (len(y) - 1)
    return (float(x[0]) - dx / 2, float(x[-1]) + dx / 2, float(y[0]) - dy / 2, float(y[-1]) + dy / 2)


def render_map(fmap: FeasibilityMap, stem: str | Path, *, formats: tuple[str, ...] = ("png", "svg"),
               dpi: int = 130) -> list[Path]:
    r"""Draw every layer of ``fmap`` as one panel of a figure; write ``stem.<fmt>`` for each format.

    Each panel carries the obstacle (position slice: the disk; radial slice: the band
    :math:`\rho < r_o`), the closed-form boundaries -- feasibility :math:`U\|A\| = b`
    (zero contour of the exact margin), the S2 boundary :math:`\dot h + \lambda h = 0`
    and the worst-case norm boundary :math:`b = 0` (exact circles in the position
    slice, zero contours of the closed-form fields elsewhere) -- labelled axes with
    units, and a colorbar. Uses matplotlib's object API with the Agg canvas (no
    pyplot state, no display needed).

    The circles (and the radial slice's band) are drawn only over the part that can be
    visible, :data:`OVERLAY_POINTS` points each (:func:`cbfverify.overlays.clipped_circle`): at a velocity of
    1e8 m/s the S2 and b = 0 circles have radii ~1e8 m, and handed to Agg whole they took
    minutes to stroke; the cost of a figure does not depend on the size of its overlays.

    Returns
    -------
    list of Path
        The files written.
    """
    from matplotlib import colormaps, colors
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure
    from matplotlib.lines import Line2D
    from matplotlib.patches import Patch, PathPatch, Rectangle
    from matplotlib.path import Path as MplPath
    from matplotlib.ticker import MultipleLocator

    spec = fmap.spec
    prm = spec.params
    x, y = fmap.x, fmap.y
    ext = cell_extent(x, y)
    xl, yl = spec.axis_labels()

    height = 9.6
    if spec.slice == "position":
        # Equal aspect: size the rows to the panels (~3.3 in wide) plus titles and labels.
        height = min(12.0, max(6.0, 2.0 * 3.3 * (ext[3] - ext[2]) / (ext[1] - ext[0]) + 2.6))
    fig = Figure(figsize=(19.0, height))
    fig.subplots_adjust(left=0.045, right=0.975, bottom=0.07, top=0.9, wspace=0.32, hspace=0.3)
    FigureCanvasAgg(fig)
    axs = fig.subplots(2, 4, sharex=True, sharey=True)
    fig.suptitle(_title(spec), fontsize=11)
    f = fmap.fields
    # Contours of the closed-form fields on a grid of at least 400 nodes a side, so
    # that the boundaries stay smooth on a coarse map.
    cx, cy, cf = _contour_fields(spec)
    # Overlays are cut to the extent enlarged by OVERLAY_MARGIN (the cut ends and edges fall outside the
    # axes, which clip them): whatever a circle's size, it costs OVERLAY_POINTS points (overlays.clipped_circle).
    box = overlay_box(ext)
    circles = position_slice_circles(spec.velocity, prm) if spec.slice == "position" else None
    arcs: dict[str, tuple[FloatArray, NDArray[np.uint8]] | None] = {}
    if circles is not None:
        arcs = {key: clipped_circle(c, r, box, disk=key == "h") for key, (c, r) in circles.items()}

    def overlay(ax: Any) -> None:
        if spec.slice == "position":
            if arcs["h"] is not None:
                ax.add_patch(PathPatch(MplPath(*arcs["h"]), facecolor="0.45", edgecolor="black", lw=1.0, zorder=3,
                                       alpha=0.8))
            for key, style in (("z", dict(color="black", ls="--", lw=1.2)),
                               ("b", dict(color="tab:purple", ls=":", lw=1.4))):
                arc = arcs[key]
                if arc is not None:
                    ax.add_patch(PathPatch(MplPath(*arc), fill=False, zorder=4, **style))
            ax.plot(*spec.goal, marker="*", ms=11, color="gold", mec="black", zorder=5, ls="none")
        else:
            if spec.slice == "radial" and ext[0] < prm.obstacle_radius:
                # The band rho < r_o, its right edge at most just past the axes (cut like the circles).
                right = min(prm.obstacle_radius, box[1])
                ax.add_patch(Rectangle((ext[0], ext[2]), right - ext[0], ext[3] - ext[2],
                                       facecolor="0.45", edgecolor="black", alpha=0.85, zorder=3))
            for key, style in (("z", dict(colors="black", linestyles="--", linewidths=1.2)),
                               ("b", dict(colors="tab:purple", linestyles=":", linewidths=1.4))):
                if np.nanmin(cf[key]) < 0 < np.nanmax(cf[key]):
                    ax.contour(cx, cy, cf[key], levels=[0.0], zorder=4, **style)
        if np.nanmin(cf["feasibility_margin"]) < 0 < np.nanmax(cf["feasibility_margin"]):
            ax.contour(cx, cy, cf["feasibility_margin"], levels=[0.0], colors="black", linewidths=1.6, zorder=4)
        ax.set_xlim(ext[0], ext[1])
        ax.set_ylim(ext[2], ext[3])
        if spec.slice == "position":
            ax.set_aspect("equal")  # circles stay circles
        elif spec.slice == "heading" and ext[3] - ext[2] >= 90:
            ax.yaxis.set_major_locator(MultipleLocator(90 if ext[3] - ext[2] >= 270 else 45))

    def show(ax: Any, data: NDArray[Any], cmap: Any, norm: Any, label: str, *, ticks: Any = None,
             ticklabels: Any = None, extend: str = "neither") -> None:
        im = ax.imshow(data, origin="lower", extent=ext, aspect="auto", cmap=cmap, norm=norm,
                       interpolation="nearest", zorder=1)
        cb = fig.colorbar(im, ax=ax, fraction=0.06, pad=0.02, extend=extend, ticks=ticks)
        if ticklabels is not None:
            cb.ax.set_yticklabels(ticklabels)
        cb.set_label(label, fontsize=8)
        cb.ax.tick_params(labelsize=7)

    def binary(ax: Any, data: NDArray[Any], no: str, yes: str, c_no: str, c_yes: str) -> None:
        cmap = colors.ListedColormap([c_no, c_yes])
        show(ax, data.astype(np.float64), cmap, colors.BoundaryNorm([-0.5, 0.5, 1.5], 2), "",
             ticks=[0, 1], ticklabels=[no, yes])

    # Saturated values (the largest float, beyond_range) are shown clipped to +-DISPLAY_LIMIT
    # (_display); the remaining overflow is matplotlib's, in normalising the contour fields of
    # closed-form curves near the float limit. Drawing only: the arrays saved are unaffected.
    with np.errstate(over="ignore", invalid="ignore"):
        L = fmap.layers
        panels = dict(zip(LAYERS, axs.flat, strict=False))  # 7 layers, 8 axes
        binary(panels["feasible"], L["feasible"], "infeasible", "feasible", "#d6604d", "#d1e5f0")
        # Norm ratios: diverging at 1 (= U_max); the colour scale stops at the 99th
        # percentile (at least 1.5) so that a few huge values do not wash out the map.
        ratio = _display(f["u_norm_pd"] / prm.u_max)
        top = max(1.5, float(np.nanpercentile(ratio, 99)))
        show(panels["norm_violation_pd"], ratio, "RdBu_r", colors.TwoSlopeNorm(1.0, 0.0, top), "$\\|u^*\\|/U_{max}$",
             extend="max" if np.nanmax(ratio) > top else "neither")
        _outline(panels["norm_violation_pd"], x, y, L["norm_violation_pd"], "darkred")
        wr = _display(f["u_norm_worst"] / prm.u_max)
        topw = max(1.5, float(np.nanpercentile(wr, 99)))
        show(panels["norm_violation_worst"], wr, "Reds", colors.Normalize(1.0, topw),
             "worst $\\|u^*\\|/U_{max}$", extend="max" if np.nanmax(wr) > topw else "neither")
        iv = _display(L["intervention"])
        topi = max(float(np.nanpercentile(iv, 99.5)), 1e-12)
        show(panels["intervention"], iv, "magma_r", colors.Normalize(0.0, topi), "$\\|u^* - \\tilde u\\|$ [m/s$^2$]",
             extend="max" if np.nanmax(iv) > topi else "neither")
        em = _display(L["ecbf_margin"])
        # Residuals within the rounding bound (ECBF_RTOL) are shown as 0: they are exact
        # zeros of the active projection, and their sign is noise.
        shown = np.where(f["ecbf_violated"], em, np.maximum(em, 0.0))
        lin = max(1e-3, 0.01 * float(np.nanpercentile(np.abs(shown), 95)))
        lo, hi = float(np.nanmin(shown)), float(np.nanmax(shown))
        show(panels["ecbf_margin"], shown, "viridis",
             colors.SymLogNorm(lin, vmin=min(lo, 0.0), vmax=max(hi, lin)), "$A u^* - b$ [m$^2$/s$^2$] (symlog)")
        _outline(panels["ecbf_margin"], x, y, f["ecbf_violated"], "red")
        binary(panels["second_order_set"], L["second_order_set"], "outside S2", "in S2", "#f4a582", "#92c5de")
        dip = _display(L["intersample_dip"])
        # The dip is nonzero only on the band where hdot changes sign within one period
        # (width ~ ||v|| dt): a log scale over six decades, zero shown as the background.
        topd = float(np.nanmax(dip))
        # matplotlib's colorbar for a LogNorm raised "Invalid vmin or vmax" from vmin ~ 1e-292
        # (measured with matplotlib 3.x): the log scale only well inside the float64 range.
        if 1e-280 <= topd * 1e-6 and topd <= 1e280:
            dcmap = colormaps["YlOrBr"].with_extremes(bad="#fffff2", under="#fffff2")
            show(panels["intersample_dip"], np.ma.masked_equal(dip, 0.0), dcmap, colors.LogNorm(topd * 1e-6, topd),
                 "dip [m$^2$] (log)", extend="min")
        elif topd > 0.0:
            # Dips so small (an obstacle of radius 1e-150: h ~ 1e-300) or large that matplotlib's
            # log colorbar fails (exit 3 in a review): a linear scale.
            show(panels["intersample_dip"], dip, "YlOrBr", colors.Normalize(0.0, topd), "dip [m$^2$] (linear)")
        else:
            show(panels["intersample_dip"], dip, "YlOrBr", colors.Normalize(0.0, 1.0), "dip [m$^2$] (all zero)")
        _outline(panels["intersample_dip"], x, y, f["hidden_collision"], "red")
    for name, ax in panels.items():
        overlay(ax)
        ax.set_title(_PANEL_TITLES[name], fontsize=9.5)
    for ax in axs[-1, :]:
        ax.set_xlabel(xl)
    for ax in axs[:, 0]:
        ax.set_ylabel(yl)
    for ax in axs[0, :]:
        ax.tick_params(labelbottom=True)
    # The eighth panel: the legend of the overlays and a one-line summary of each layer.
    leg = axs.flat[7]
    leg.cla()
    leg.set_axis_off()
    handles = [
        Line2D([], [], color="black", lw=1.6, label="feasibility boundary $U_{max}\\|A\\| = b$ (18)"),
        Line2D([], [], color="black", ls="--", lw=1.2, label="S2 boundary $\\dot h + \\lambda h = 0$"),
        Line2D([], [], color="tab:purple", ls=":", lw=1.4,
               label="$b = 0$; worst case $\\|u^*\\| > U_{max}$ where $b > 0$"),
        Patch(facecolor="0.45", edgecolor="black", label="obstacle $h < 0$"),
        Line2D([], [], color="darkred", lw=1.0, label="outline: $\\|u^*\\| > U_{max}$ (PD)"),
        Line2D([], [], color="red", lw=1.0, label="outline: hidden collision / $Au^*<b$"),
    ]
    if spec.slice == "position" and ext[0] <= spec.goal[0] <= ext[1] and ext[2] <= spec.goal[1] <= ext[3]:
        handles.append(Line2D([], [], marker="*", ms=11, color="gold", mec="black", ls="none", label="PD goal"))
    leg.legend(handles=handles, loc="upper left", fontsize=9, frameon=False)
    n = L["feasible"].size
    lines = [f"{k}: {100.0 * float(np.count_nonzero(L[k])) / n:.1f}% of nodes"
             for k in ("feasible", "norm_violation_pd", "norm_violation_worst", "second_order_set")]
    lines.append(f"hidden collisions: {int(np.count_nonzero(f['hidden_collision']))} nodes")
    lines.append(f"max intervention {float(np.nanmax(iv)):.3g} m/s$^2$, max dip {float(np.nanmax(dip)):.3g} m$^2$")
    # No timings in the figure: regenerating it must not change it.
    lines.append(f"grid {len(x)} x {len(y)} nodes")
    leg.text(0.0, 0.35, "\n".join(lines), transform=leg.transAxes, fontsize=9, va="top", family="monospace")

    stem = Path(stem)
    stem.parent.mkdir(parents=True, exist_ok=True)  # as for the CLI's --out: created if missing
    written = []
    for fmt in formats:
        out = stem.with_name(f"{stem.name}.{fmt}")
        # Atomic and byte-reproducible (fixed SVG salt, no date): regenerating a tracked figure changes nothing.
        save_figure(fig, out, fmt=fmt, dpi=dpi)
        written.append(out)
    return written


#: Largest magnitude a panel shows: matplotlib's colour normalisation computes vmax - vmin and
#: 10**log10(vmax), which overflow near the largest float; 2**1000 leaves room for both.
DISPLAY_LIMIT: float = 2.0**1000


def _display(a: NDArray[Any]) -> NDArray[np.float64]:
    """``a`` clipped to +-:data:`DISPLAY_LIMIT` for drawing (a no-op at ordinary magnitudes)."""
    return np.clip(np.asarray(a, dtype=np.float64), -DISPLAY_LIMIT, DISPLAY_LIMIT)


def _outline(ax: Any, x: FloatArray, y: FloatArray, mask: NDArray[Any], color: str) -> None:
    """Outline the region where ``mask`` holds (the 0.5 contour of the boolean)."""
    m = np.asarray(mask, dtype=np.float64)
    if 0.0 < m.mean() < 1.0:
        ax.contour(x, y, m, levels=[0.5], colors=color, linewidths=0.9, zorder=4)


def _contour_fields(spec: MapSpec) -> tuple[FloatArray, FloatArray, dict[str, FloatArray]]:
    """The closed-form fields b, z, U||A|| - b on a grid fine enough for smooth contours."""
    nx, ny = spec.resolution  # type: ignore[misc]
    xmin, xmax, ymin, ymax = spec.extent  # type: ignore[misc]
    # An axis keeps its own node count where 400 nodes would be finer than float64 resolves
    # there (the spec's own grid passed grid_problem; a finer one need not).
    fx = 400 if nx < 400 and _axis_problem("x", xmin, xmax, 400) is None else nx
    fy = 400 if ny < 400 and _axis_problem("y", ymin, ymax, 400) is None else ny
    fine = MapSpec(**{**{k: getattr(spec, k) for k in MapSpec.__dataclass_fields__}, "resolution": (fx, fy)})
    p3, v3 = slice_states(fine)
    p = np.ascontiguousarray(p3).reshape(-1, 2)
    v = np.ascontiguousarray(v3).reshape(-1, 2)
    prm = spec.params
    shape = fine.shape
    cx, cy = fine.axes()
    d = p - np.asarray(prm.obstacle_center)
    lam, r, u_max = prm.lam, prm.obstacle_radius, prm.u_max
    mag = max(float(np.max(np.abs(d))), float(np.max(np.abs(v))), r, u_max)
    if 2.0**-200 <= mag <= 2.0**200 and lam <= 2.0**200:
        # Ordinary magnitudes: the library's own fields, as every figure drawn so far.
        a, b = ecbf_constraint(p, v, prm)
        a2 = a[:, 0] * a[:, 0] + a[:, 1] * a[:, 1]
        z = barrier_rate(p, v, prm) + prm.lam * barrier(p, prm)
        return cx, cy, {"b": b.reshape(shape), "z": z.reshape(shape),
                        "feasibility_margin": (prm.u_max * np.sqrt(a2) - b).reshape(shape)}
    # Huge or tiny magnitudes: d, v, r and U scaled by 2**-k (exactly, but for underflow), which
    # scales z, b and the margin by 2**-2k and keeps their zero sets, the only thing drawn; in
    # float64 the unscaled fields overflow, or saturate and cancel to wrong signs. A huge lam
    # (lam^2 overflows beyond ~1.3e154) is divided out likewise: z by s = lam, b and the margin by
    # s^2 (positive factors: the same zero sets), each term divided before it is summed.
    k = math.frexp(mag)[1]
    d, v = np.ldexp(d, -k), np.ldexp(v, -k)
    r, u_max = math.ldexp(r, -k), math.ldexp(u_max, -k)
    s = lam if lam > 1.0 else 1.0
    ls = lam / s  # 1 where lam is divided out, else lam
    with np.errstate(under="ignore"):  # r^2 below 2**-1074 next to terms of order 1: negligible
        dd = d[:, 0] * d[:, 0] + d[:, 1] * d[:, 1]
        dv = d[:, 0] * v[:, 0] + d[:, 1] * v[:, 1]
        z = 2.0 * dv / s + ls * (dd - r * r)
        b = -(2.0 * (v[:, 0] * v[:, 0] + v[:, 1] * v[:, 1]) / s / s + 4.0 * ls * dv / s + ls * ls * (dd - r * r))
        margin = u_max * np.sqrt(4.0 * dd) / s / s - b
    return cx, cy, {"b": b.reshape(shape), "z": z.reshape(shape), "feasibility_margin": margin.reshape(shape)}
