r"""Feasibility maps with several obstacles: where the joint problem is empty, where the naive port fails.

``cbfverify feasibility-map --scene FILE.json``. Over a grid of positions :math:`p` at a fixed
velocity (the ``position`` slice of :mod:`cbfverify.maps`), every node outside the obstacles gets
the layers (``layer[i, j]`` at ``(x[j], y[i])``):

``joint_infeasible``
    The joint problem (17) for K obstacles, every ECBF half-plane (11)-(12) and
    :math:`\|u\| \le U_{\max}`, is empty (:func:`cbfverify.multi.multi_feasible`,
    ``norm_bound=True``: exact).
``halfplane_infeasible``
    The half-planes alone have no common point (``norm_bound=False``).
``squeeze``
    ``joint_infeasible`` although every obstacle's own problem passes Proposition II.4's test
    (18): the obstacles *together* leave no admissible command (two obstacles close together
    squeeze the robot).
``naive_violates``
    The sequential composition (:func:`cbfverify.multi.sequential_filter`: the single-obstacle
    projection applied once per obstacle) of the PD nominal (6) toward ``goal`` violates some
    guarded half-plane :math:`A_k u \ge b_k` beyond rounding (a later projection undid an
    earlier one).
``norm_bound_active``
    :func:`cbfverify.multi.multi_filter`'s answer of (17) for the PD nominal has the disk tight
    (its ``norm_active``): on :math:`\|u\| = U_{\max}` within the answer's rounding bound. The
    saturated nominal, on the circle up to the roundings of (13), counts as tight (the float
    :math:`\tilde u` may lie a rounding inside the circle: the exact selection, where a row needs it,
    then finds the disk slack, and so a node of the saturated band can read False).

Nodes inside or on an obstacle (some :math:`h_k \le 0`, decided exactly: :func:`_inside`) are
``inside`` and every layer is False there. The figure draws one panel per layer with the
obstacles; the raw arrays go to an ``.npz`` beside it.
"""

from __future__ import annotations

import json
import math
import time
from collections.abc import Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import NDArray

from cbfverify.errors import InvalidArgument, InvalidParameter
from cbfverify.maps import cell_extent, check_grid, grid_axes, grid_problem
from cbfverify.multi import (
    Obstacle,
    _check_params_domain,
    in_range,
    multi_constraints,
    multi_feasible,
    multi_filter,
    sequential_filter,
)
from cbfverify.nominal import nominal_pd
from cbfverify.output import counted, save_figure, save_npz
from cbfverify.overlays import clipped_circle, overlay_box
from cbfverify.params import FilterParams
from cbfverify.rounding import UNIT_ROUNDOFF
from cbfverify.scene import Scene

__all__ = ["FIELD_LAYERS", "FIELD_MAX_COST", "FieldMap", "FieldMapSpec", "check_field_size", "compute_field_map",
           "render_field_map"]

#: The largest map :func:`compute_field_map` takes, as ``nodes x (K + 6)``: every layer is computed
#: on the whole grid at once, and the peak memory measured at 1000 x 1000 nodes was about 460 MB for
#: K = 2 and 800 MB for K = 8 (``/usr/bin/time -v .venv/bin/python -c "from cbfverify import field_maps;
#: from cbfverify.montecarlo import random_field; field_maps.compute_field_map(random_field(K, 0),
#: field_maps.FieldMapSpec(resolution=1000))"``, less the interpreter's 115 MB), about
#: 60 (K + 6) bytes per node; this cap keeps a map under about 4 GB (2,800^2 nodes at K = 2, 2,000^2
#: at K = 10) instead of letting a large ``--resolution`` exhaust the machine's memory.
FIELD_MAX_COST: int = 64_000_000

#: The layers, in the order of the figure's panels.
FIELD_LAYERS: tuple[str, ...] = ("joint_infeasible", "halfplane_infeasible", "squeeze", "naive_violates",
                                 "norm_bound_active")

# The violation test of naive_violates: A_k u - b_k < -2^20 u (|b| + |A_x u_x| + |A_y u_y| + 1), the
# tolerance of the Monte Carlo rows (cbfverify.montecarlo.multi._VIOL_REL): far above the rounding of
# the residual, far below a violation that matters.
_VIOL_REL = 2.0**20 * UNIT_ROUNDOFF


def _finite(name: str, value: Any) -> float:
    if isinstance(value, bool) or not isinstance(value, (int, float)) or not math.isfinite(value):
        raise InvalidParameter(f"{name}={value!r} must be a finite number")
    return float(value)


@dataclass(frozen=True, slots=True)
class FieldMapSpec:
    """A position slice over a scene.

    ``extent`` ``(xmin, xmax, ymin, ymax)`` [m] (default: the scene's bounding box plus 1.5 m),
    ``resolution`` nodes per axis, the fixed ``velocity`` [m/s], the PD nominal's ``goal`` and
    gains, and the filter ``params`` (``lam``, ``u_max``, ``eps``; their obstacle fields are not used).

    Raises
    ------
    InvalidParameter
        For a non-finite or empty extent, one whose grid float64 cannot resolve at
        ``resolution`` (:func:`cbfverify.maps.grid_problem`), a resolution below 2, a
        non-finite velocity, goal or gain, or ``lam`` or ``u_max`` outside [1e-60, 1e60], the
        domain of :mod:`cbfverify.multi` (:func:`cbfverify.multi.in_range`).
    """

    extent: tuple[float, float, float, float] | None = None
    resolution: int = 200
    velocity: tuple[float, float] = (1.0, 0.0)
    goal: tuple[float, float] = (5.0, 0.0)
    kp: float = 1.0
    kd: float = 0.5
    params: FilterParams = field(default_factory=FilterParams)

    def __post_init__(self) -> None:
        # The resolution first: the extent's grid check needs it.
        if isinstance(self.resolution, bool) or not isinstance(self.resolution, int) or self.resolution < 2:
            raise InvalidParameter(f"resolution={self.resolution!r} must be an integer >= 2")
        if self.extent is not None:
            ext = tuple(_finite("extent", x) for x in self.extent)
            if len(ext) != 4 or not (ext[0] < ext[1] and ext[2] < ext[3]):
                raise InvalidParameter(f"extent={self.extent!r} must be (xmin, xmax, ymin, ymax) with min < max")
            check_grid(ext, (self.resolution, self.resolution), error=InvalidParameter)  # type: ignore[arg-type]
            object.__setattr__(self, "extent", ext)
        for name in ("velocity", "goal"):
            val = getattr(self, name)
            try:
                a, b = val
            except (TypeError, ValueError):
                raise InvalidParameter(f"{name}={val!r} must be a pair of finite numbers") from None
            object.__setattr__(self, name, (_finite(name, a), _finite(name, b)))
        object.__setattr__(self, "kp", _finite("kp", self.kp))
        object.__setattr__(self, "kd", _finite("kd", self.kd))
        if not isinstance(self.params, FilterParams):
            raise InvalidParameter(f"params={self.params!r} must be a FilterParams")
        # Outside multi's parameter domain every node is outside in_range, and compute_field_map's
        # refusal blamed the velocity and the extent (a review): name the parameter, before any work.
        _check_params_domain(self.params, see="docs/feasibility_maps.md")

    def extent_for(self, scene: Scene) -> tuple[float, float, float, float]:
        """The extent, or the scene's bounding box with a 1.5 m margin.

        Raises
        ------
        InvalidParameter
            If the default extent's grid cannot be resolved in float64 at ``resolution``
            (:func:`cbfverify.maps.grid_problem`): far from the origin the box's width
            can be below float64's spacing there, and its nodes would coincide. A given
            extent was checked when the spec was made.
        """
        if self.extent is not None:
            return self.extent  # type: ignore[return-value]
        c = np.array([o.center for o in scene.obstacles])
        r = np.array([o.radius for o in scene.obstacles])
        m = 1.5
        ext = (float((c[:, 0] - r).min() - m), float((c[:, 0] + r).max() + m),
               float((c[:, 1] - r).min() - m), float((c[:, 1] + r).max() + m))
        reason = grid_problem(ext, (self.resolution, self.resolution))
        if reason is not None:
            raise InvalidParameter(f"the default extent (the scene's bounding box plus {m:g} m) {ext!r} at "
                                   f"resolution {self.resolution} x {self.resolution}: {reason}; give an explicit "
                                   "extent, or move the scene nearer the origin")
        return ext


@dataclass(frozen=True, slots=True)
class FieldMap:
    """The layers of :data:`FIELD_LAYERS` on the grid (``layer[i, j]`` at ``(x[j], y[i])``), and ``inside``."""

    spec: FieldMapSpec
    scene: Scene
    x: NDArray[np.float64]
    y: NDArray[np.float64]
    layers: Mapping[str, NDArray[np.bool_]]
    inside: NDArray[np.bool_]
    seconds: float

    def counts(self) -> dict[str, int]:
        """Nodes per layer (and ``outside``: nodes outside every obstacle)."""
        return {"outside": int((~self.inside).sum()), **{k: int(v.sum()) for k, v in self.layers.items()}}

    def example(self, layer: str) -> dict[str, Any] | None:
        """The first node of ``layer`` (row-major) as a state, or ``None``."""
        idx = np.argwhere(self.layers[layer])
        if not idx.size:
            return None
        i, j = (int(t) for t in idx[0])
        return {"p": [float(self.x[j]), float(self.y[i])], "v": list(self.spec.velocity), "i": i, "j": j}

    def npz_arrays(self) -> dict[str, NDArray[Any]]:
        """``x``, ``y``, ``velocity``, ``centers``, ``radii``, ``inside``, ``spec`` and one array per layer.

        ``spec`` is the map's settings as JSON (extent, resolution, velocity, goal, gains and the
        filter parameters lam, u_max, eps): without it the file did not say which parameters made
        it (a review), as the single-obstacle map's ``spec`` does.
        """
        s = self.spec
        settings = {"extent": list(s.extent_for(self.scene)), "resolution": s.resolution,
                    "velocity": list(s.velocity), "goal": list(s.goal), "kp": s.kp, "kd": s.kd,
                    "params": s.params.to_dict()}
        return {"x": self.x, "y": self.y, "velocity": np.array(self.spec.velocity),
                "centers": np.array([o.center for o in self.scene.obstacles]),
                "radii": np.array([o.radius for o in self.scene.obstacles]), "inside": self.inside,
                "spec": np.array(json.dumps(settings, sort_keys=True)),
                **{k: np.asarray(v) for k, v in self.layers.items()}}

    def save_npz(self, path: str | Path) -> Path:
        """Write :meth:`npz_arrays` atomically and byte-reproducibly (:func:`cbfverify.output.save_npz`)."""
        return save_npz(path, self.npz_arrays(), option="--out")


def check_field_size(spec: FieldMapSpec, scene: Scene) -> None:
    """Refuse a map above :data:`FIELD_MAX_COST` (``InvalidParameter``), before any work."""
    nodes = spec.resolution * spec.resolution
    cost = nodes * (len(scene) + 6)
    if cost > FIELD_MAX_COST:
        raise InvalidParameter(f"resolution={spec.resolution} with {len(scene)} obstacles: {nodes:,} nodes x "
                               f"(K + 6) = {cost:,} is above FIELD_MAX_COST = {FIELD_MAX_COST:,} (about 4 GB of "
                               "memory); lower the resolution")


def _inside(p: NDArray[np.float64], c: NDArray[np.float64], r: NDArray[np.float64]) -> NDArray[np.bool_]:
    r"""Whether some :math:`h_k(p) = \|p - c_k\|^2 - r_k^2 \le 0`, decided exactly.

    In float64 a node a rounding outside a circle read as inside (a review: h = +1.2e-32 exactly,
    every layer forced False; the single-obstacle maps decide h exactly). The float value decides
    where it is farther from 0 than its rounding error: at most 5 roundings of terms summing to
    :math:`\|d\|^2 + r^2` (bounded by :math:`\gamma_8` of it here, with room), plus subnormal
    spacings; nodes within that band are decided in rational arithmetic.
    """
    from fractions import Fraction

    with np.errstate(over="ignore", invalid="ignore"):
        d = p[:, None, :] - c[None]
        dd = (d * d).sum(axis=2)
        h = dd - r * r
        scale = dd + r * r
    g8 = 8 * 2.0**-53 / (1 - 8 * 2.0**-53)
    unsure = ~(np.abs(h) > g8 * scale + 8 * 2.0**-1074)  # NaN or inf (overflow) counts as unsure
    inside = (h <= 0.0) & ~unsure
    for i, k in zip(*np.nonzero(unsure), strict=True):
        dx, dy = Fraction(p[i, 0]) - Fraction(c[k, 0]), Fraction(p[i, 1]) - Fraction(c[k, 1])
        if dx * dx + dy * dy <= Fraction(r[k]) ** 2:
            inside[i, k] = True
    return inside.any(axis=1)


def compute_field_map(scene: Scene, spec: FieldMapSpec | None = None) -> FieldMap:
    """Evaluate every layer of :data:`FIELD_LAYERS` on the position grid of ``spec`` over ``scene``."""
    t0 = time.perf_counter()
    spec = FieldMapSpec() if spec is None else spec
    if not isinstance(scene, Scene):
        raise InvalidArgument(f"scene={scene!r} must be a cbfverify.scene.Scene")
    check_field_size(spec, scene)
    prm = spec.params
    n = spec.resolution
    # The grid of cbfverify.maps (the same construction and float64 check); extent_for has
    # checked the default extent already, so grid_axes does not raise here.
    x, y = grid_axes(spec.extent_for(scene), (n, n))
    px, py = np.meshgrid(x, y)
    p = np.stack([px.ravel(), py.ravel()], axis=1)
    v = np.broadcast_to(np.array(spec.velocity), p.shape).copy()
    obs: tuple[Obstacle, ...] = scene.obstacles
    c = np.array([o.center for o in obs])
    r = np.array([o.radius for o in obs])
    inside = _inside(p, c, r)
    out = ~inside
    po, vo = p[out], v[out]
    # The layers' functions have no extended-range fallback: a map whose velocity (or extent, with
    # the scene) leaves their domain is refused naming the map's settings, not a grid state.
    dom = in_range(po, vo, obs, prm)
    if not dom.all():
        i = int(np.flatnonzero(~dom)[0])
        raise InvalidArgument(
            f"the map's velocity {tuple(spec.velocity)} over its extent {spec.extent_for(scene)} puts position "
            f"{po[i].tolist()} outside the domain of cbfverify.multi (components of v and of p - p_k 0 or of "
            "magnitude in [1e-60, 1e60], b_k's scale in [1e-120, 1e120]): choose another velocity (velocity=, "
            "--velocity) or extent (extent=, --extent)")
    un = nominal_pd(po, vo, np.array(spec.goal), spec.kp, spec.kd)
    joint = ~multi_feasible(po, vo, obs, prm, norm_bound=True)
    half = ~multi_feasible(po, vo, obs, prm)
    alone = np.ones(len(po), bool)
    for o in obs:
        alone &= multi_feasible(po, vo, [o], prm, norm_bound=True)  # (18) for this obstacle alone
    seq = sequential_filter(po, vo, un, obs, prm)
    a, b = multi_constraints(po, vo, obs, prm)
    ax, ay = a[..., 0], a[..., 1]
    g = ax * ax + ay * ay >= prm.eps
    res = ax * seq[:, 0:1] + ay * seq[:, 1:2] - b
    mag = np.abs(b) + np.abs(ax * seq[:, 0:1]) + np.abs(ay * seq[:, 1:2]) + 1.0
    naive = (g & (res < -_VIOL_REL * mag)).any(axis=1)
    sol = multi_filter(po, vo, un, obs, prm, norm_bound=True)
    vals = {"joint_infeasible": joint, "halfplane_infeasible": half, "squeeze": joint & alone,
            "naive_violates": naive, "norm_bound_active": sol.norm_active & sol.feasible}
    layers: dict[str, NDArray[np.bool_]] = {}
    for k in FIELD_LAYERS:
        full = np.zeros(len(p), bool)
        full[out] = vals[k]
        layers[k] = full.reshape(n, n)
    return FieldMap(spec, scene, x, y, layers, inside.reshape(n, n), time.perf_counter() - t0)


def render_field_map(fmap: FieldMap, stem: str | Path, *, formats: tuple[str, ...] = ("png", "svg"),
                     npz: bool = True) -> list[Path]:
    """One panel per layer with the obstacles drawn; ``stem.png``/``.svg`` and the arrays ``stem.npz``.

    Parameters
    ----------
    fmap
        The computed map.
    stem
        Path without the extension: the files are ``stem`` plus ``.png``, ``.svg``, ``.npz``
        (appended, as :func:`cbfverify.maps.render_map` does, so a stem with a dot keeps it).
    formats
        The figure formats.
    npz
        Also write the arrays (:meth:`FieldMap.save_npz`) to ``stem.npz``.

    Returns
    -------
    list of Path
        The files written, the figures first.
    """
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    from matplotlib.colors import ListedColormap
    from matplotlib.patches import PathPatch
    from matplotlib.path import Path as MplPath

    stem = Path(stem)
    stem.parent.mkdir(parents=True, exist_ok=True)
    spec, prm = fmap.spec, fmap.spec.params
    ext = cell_extent(fmap.x, fmap.y)  # each cell centred on its node, as render_map draws them
    box = overlay_box(ext)
    # Each panel as tall as the map's aspect asks (clamped), and constrained layout: with a fixed
    # height, a scene taller than wide shrank its panels under the figure title, which then lay
    # over the panel titles.
    aspect = (ext[3] - ext[2]) / (ext[1] - ext[0])
    panel_h = min(max(3.2 * aspect, 1.6), 9.0)
    fig, axes = plt.subplots(1, len(FIELD_LAYERS), figsize=(3.6 * len(FIELD_LAYERS), panel_h + 1.2), sharey=True,
                             layout="constrained")
    cmap = ListedColormap(["white", "tab:red"])
    counts = fmap.counts()
    for ax, name in zip(axes, FIELD_LAYERS, strict=True):
        ax.imshow(fmap.layers[name].astype(float), origin="lower", extent=ext, cmap=cmap, vmin=0, vmax=1,
                  interpolation="nearest", aspect="equal")
        for o in fmap.scene.obstacles:
            # The visible part only, at a fixed cost: a whole disk of radius 1e10 beside a map of a few
            # metres took Agg tens of seconds (overlays.clipped_circle).
            disk = clipped_circle(o.center, o.radius, box, disk=True)
            if disk is not None:
                ax.add_patch(PathPatch(MplPath(*disk), facecolor="0.55", edgecolor="none", alpha=0.8))
        ax.set_title(f"{name}\n{counts[name]:,} of {counts['outside']:,} nodes", fontsize=9)
        ax.set_xlabel("$p_x$ [m]")
    axes[0].set_ylabel("$p_y$ [m]")
    fig.suptitle(f"{counted(len(fmap.scene), 'obstacle')}, v = ({spec.velocity[0]:g}, {spec.velocity[1]:g}) m/s, "
                 f"PD goal ({spec.goal[0]:g}, {spec.goal[1]:g}), $\\lambda$={prm.lam:g}, $U_{{max}}$={prm.u_max:g} "
                 "(red: the layer holds; grey: obstacles)", fontsize=9)
    files: list[Path] = []
    for fmt in formats:
        path = stem.with_name(f"{stem.name}.{fmt}")
        save_figure(fig, path, option="--out", dpi=130, bbox_inches="tight")
        files.append(path)
    plt.close(fig)
    if npz:
        files.append(fmap.save_npz(stem.with_name(f"{stem.name}.npz")))
    return files
