"""Feasibility maps (cbfverify.maps, ``cbfverify feasibility-map``): values, files, errors."""

from __future__ import annotations

import math
import warnings
import xml.etree.ElementTree as ET
import zipfile
from collections.abc import Callable
from dataclasses import replace
from fractions import Fraction
from pathlib import Path
from re import escape as re_escape

import matplotlib.image as mpimg
import numpy as np
import pytest
from PIL import Image

from cbfverify import FilterParams, InvalidArgument, ecbf_constraint, is_feasible, maps, nominal_pd, safety_filter
from cbfverify.cli import main
from cbfverify.maps import (
    AUX_FIELDS,
    LAYERS,
    FeasibilityMap,
    MapSpec,
    compute_map,
    load_npz,
    point_layers,
    position_slice_circles,
    render_map,
    slice_states,
    worst_case_norm,
)
from cbfverify.model import barrier, barrier_rate

PNG_SIGNATURE = b"\x89PNG\r\n\x1a\n"

# Non-square grids (nx != ny) so that a transposed layer cannot pass; dt = 0.2 so
# that the intersample layer is nonzero on a visible band.
SPECS = {
    "position": MapSpec(slice="position", resolution=(37, 29), velocity=(3.0, -0.5), extent=(-6, 2, -3, 3), dt=0.2),
    "radial": MapSpec(slice="radial", resolution=(31, 23), tangential_speed=0.7, direction_deg=150.0,
                      extent=(0.0, 7.0, -2.0, 6.0), dt=0.2),
    "heading": MapSpec(slice="heading", resolution=(27, 35), position=(-3.0, 0.8), extent=(0.0, 6.0, -180, 180),
                       dt=0.2, params=FilterParams(lam=1.5, u_max=1.0, obstacle_center=(0.5, -0.2))),
}


@pytest.fixture(scope="module")
def computed() -> dict[str, FeasibilityMap]:
    return {name: compute_map(spec) for name, spec in SPECS.items()}


# ---- the grid and the slices -------------------------------------------------------------------

@pytest.mark.parametrize("name", list(SPECS))
def test_layer_shapes_and_keys(computed: dict[str, FeasibilityMap], name: str) -> None:
    m = computed[name]
    ny, nx = m.spec.shape
    assert m.x.shape == (nx,) and m.y.shape == (ny,)
    assert set(m.layers) == set(LAYERS) and set(m.fields) == set(AUX_FIELDS)
    for arr in [*m.layers.values(), *m.fields.values()]:
        assert arr.shape == (ny, nx)
        if arr.dtype != np.bool_:
            assert np.isfinite(arr).all()


def test_slice_states_geometry() -> None:
    m = SPECS["position"]
    p, v = slice_states(m)
    x, y = m.axes()
    assert np.array_equal(p[..., 0], np.broadcast_to(x, p.shape[:2]))
    assert np.array_equal(p[..., 1], np.broadcast_to(y[:, None], p.shape[:2]))
    assert np.array_equal(v[3, 5], np.array(m.velocity))

    r = SPECS["radial"]
    p, v = slice_states(r)
    x, y = r.axes()
    o = np.array(r.params.obstacle_center)
    e = np.array([math.cos(math.radians(r.direction_deg)), math.sin(math.radians(r.direction_deg))])
    e_perp = np.array([-e[1], e[0]])
    # 4 ulps of the largest coordinate: one rounding in each of p_o + rho e and -s e + vt e_perp.
    tol = 4 * np.finfo(float).eps * 8.0
    np.testing.assert_allclose(np.linalg.norm(p - o, axis=-1), np.broadcast_to(x, p.shape[:2]), atol=tol)
    np.testing.assert_allclose(-(v @ e), np.broadcast_to(y[:, None], v.shape[:2]), atol=tol)
    np.testing.assert_allclose(v @ e_perp, r.tangential_speed, atol=tol)

    hd = SPECS["heading"]
    p, v = slice_states(hd)
    x, y = hd.axes()
    assert np.array_equal(p[2, 7], np.array(hd.position))
    np.testing.assert_allclose(np.linalg.norm(v, axis=-1), np.broadcast_to(x, v.shape[:2]), atol=tol)
    to_obstacle = np.array(hd.params.obstacle_center) - np.array(hd.position)
    # Head-on (heading 0) points at the obstacle centre; +90 deg is counter-clockwise of it.
    j = hd.resolution[0] - 1
    i0 = int(np.argmin(np.abs(y)))
    assert y[i0] == 0.0 or abs(y[i0]) < 6.0
    vv = v[i0, j]
    cos = vv @ to_obstacle / (np.linalg.norm(vv) * np.linalg.norm(to_obstacle))
    assert cos == pytest.approx(math.cos(math.radians(y[i0])), abs=1e-12)


# ---- every layer equals the pointwise API ------------------------------------------------------

@pytest.mark.parametrize("name", list(SPECS))
def test_map_equals_pointwise_api(computed: dict[str, FeasibilityMap], name: str) -> None:
    m = computed[name]
    rng = np.random.default_rng(7)
    ny, nx = m.spec.shape
    for _ in range(25):
        i, j = int(rng.integers(ny)), int(rng.integers(nx))
        pt = point_layers(m.position[i, j], m.velocity[i, j], m.spec)
        assert set(pt) == set(LAYERS) | set(AUX_FIELDS)
        for key, value in pt.items():
            got = m.layers[key][i, j] if key in m.layers else m.fields[key][i, j]
            # Bit for bit: the batch and the scalar paths evaluate the same IEEE operations.
            assert got == value, (key, i, j, got, value)
    assert m.recheck(n=40, seed=3) == []


@pytest.mark.parametrize("name", list(SPECS))
def test_layers_against_public_api_directly(computed: dict[str, FeasibilityMap], name: str) -> None:
    # An independent restatement of each layer's definition from the public API, on all nodes.
    m = computed[name]
    s, prm = m.spec, m.spec.params
    p = m.position.reshape(-1, 2)
    v = np.ascontiguousarray(m.velocity).reshape(-1, 2)
    shape = s.shape
    u_nom = nominal_pd(p, v, np.array(s.goal), kp=s.kp, kd=s.kd)
    u = safety_filter(p, v, u_nom, prm)
    a, b = ecbf_constraint(p, v, prm)
    h = barrier(p, prm)
    z = barrier_rate(p, v, prm) + prm.lam * h
    assert np.array_equal(m.layers["feasible"], is_feasible(p, v, prm).reshape(shape))
    assert np.array_equal(m.layers["ecbf_margin"], (np.einsum("ij,ij->i", a, u) - b).reshape(shape))
    assert np.array_equal(m.layers["second_order_set"],
                          ((h >= 0) & (z >= 0) & (np.einsum("ij,ij->i", a, a) >= prm.eps)).reshape(shape))
    assert np.array_equal(m.layers["norm_violation_worst"], ((b > 0) & (np.einsum("ij,ij->i", a, a) >= prm.eps))
                          .reshape(shape))
    # ||u*|| > U_max in the PD layer only where the float norm clears the rounding tolerance.
    nrm = np.linalg.norm(u, axis=1).reshape(shape)
    assert not (m.layers["norm_violation_pd"] & (nrm <= prm.u_max)).any()
    assert not (~m.layers["norm_violation_pd"] & (nrm > prm.u_max * (1 + 1e-12))).any()
    # The ECBF constraint holds after filtering except where the safeguard fires.
    assert not m.fields["ecbf_violated"].any()
    assert (m.layers["intersample_dip"] >= 0).all()
    assert (m.layers["intervention"] >= 0).all()


def test_recheck_reports_a_corrupted_layer(computed: dict[str, FeasibilityMap]) -> None:
    m = computed["position"]
    broken = dict(m.layers)
    broken["feasible"] = ~m.layers["feasible"]  # every node wrong
    bad = FeasibilityMap(m.spec, m.x, m.y, m.position, m.velocity, broken, m.fields, m.seconds).recheck(n=5)
    assert bad and all(line.startswith("feasible[") for line in bad)
    # A transposed-by-one grid (a classic i/j slip) is caught too.
    shifted = {k: np.roll(a, 1, axis=1) for k, a in m.layers.items()}
    assert FeasibilityMap(m.spec, m.x, m.y, m.position, m.velocity, shifted, m.fields, m.seconds).recheck(n=10)


# ---- the worst case over the ball, against brute force -----------------------------------------

def _brute_force_gap(worst: Callable[..., np.ndarray], p: np.ndarray, v: np.ndarray, prm: FilterParams,
                     rng: np.random.Generator) -> float:
    """Largest |worst(p, v) - max over sampled admissible commands of ||u*|||, relative to U_max.

    The ball is sampled uniformly (20 000 points) plus 4 096 equally spaced boundary
    points; the maximiser lies on the boundary, where the spacing pi/2048 leaves a
    relative deficit of at most (pi/4096)^2 / 2 < 3e-7 (||u*||^2 = c^2 + U^2 cos^2 dtheta).
    """
    n_in, n_edge = 20_000, 4096
    r = prm.u_max * np.sqrt(rng.random(n_in))
    th = rng.uniform(0, 2 * np.pi, n_in)
    edge = np.linspace(0, 2 * np.pi, n_edge, endpoint=False)
    ball = np.concatenate([np.stack([r * np.cos(th), r * np.sin(th)], 1),
                           prm.u_max * np.stack([np.cos(edge), np.sin(edge)], 1)])
    gap = 0.0
    for k in range(len(p)):
        us = safety_filter(p[k], v[k], ball, prm)
        sampled = float(np.linalg.norm(us, axis=1).max())
        w = float(worst(p[k], v[k], prm))
        gap = max(gap, abs(w - sampled) / prm.u_max)
    return gap


def _states(rng: np.random.Generator, n: int) -> tuple[np.ndarray, np.ndarray]:
    p = rng.uniform(-4, 4, (n, 2))
    v = rng.uniform(-3, 3, (n, 2))
    return p, v


# (pi/4096)^2/2 = 2.9e-7 sampling deficit (see _brute_force_gap) plus rounding (~1e-15): 1e-6.
BRUTE_TOL = 1e-6


def test_worst_case_norm_matches_brute_force(rng: np.random.Generator) -> None:
    prm = FilterParams(lam=1.3, u_max=1.7, obstacle_center=(0.2, -0.1), obstacle_radius=0.8)
    p, v = _states(rng, 40)
    assert _brute_force_gap(worst_case_norm, p, v, prm, rng) < BRUTE_TOL
    # Both regimes were exercised: some states with b > 0 (worst > U), some with b <= 0.
    _, b = ecbf_constraint(p, v, prm)
    assert (b > 0).any() and (b <= 0).any()
    w = worst_case_norm(p, v, prm)
    assert np.array_equal(w > prm.u_max, b > 0)


def test_brute_force_catches_a_broken_worst_case(rng: np.random.Generator) -> None:
    prm = FilterParams()
    p, v = _states(rng, 40)

    def no_clip(p_: np.ndarray, v_: np.ndarray, prm_: FilterParams) -> np.ndarray:
        # Forgets max(0, .): wrong wherever b < 0.
        a, b = ecbf_constraint(p_, v_, prm_)
        return np.sqrt(prm_.u_max**2 + (b / np.linalg.norm(a, axis=-1)) ** 2)

    def plain_sum(p_: np.ndarray, v_: np.ndarray, prm_: FilterParams) -> np.ndarray:
        # U + c instead of sqrt(U^2 + c^2): the maximiser taken along A instead of across it.
        a, b = ecbf_constraint(p_, v_, prm_)
        return prm_.u_max + np.maximum(b, 0) / np.linalg.norm(a, axis=-1)

    for broken in (no_clip, plain_sum):
        assert _brute_force_gap(broken, p, v, prm, rng) > 100 * BRUTE_TOL


def test_worst_case_norm_under_the_safeguard() -> None:
    prm = FilterParams()
    # At the obstacle centre ||A||^2 = 0 < eps: the command passes unchanged, worst norm U.
    assert float(worst_case_norm([0.0, 0.0], [3.0, 0.0], prm)) == prm.u_max


# ---- closed-form boundaries ---------------------------------------------------------------------

def test_position_slice_circles_are_the_zero_sets() -> None:
    prm = FilterParams(lam=0.8, u_max=2.0, obstacle_center=(1.0, -0.5), obstacle_radius=0.6)
    vel = (2.5, -1.2)
    circ = position_slice_circles(vel, prm)
    ang = np.linspace(0, 2 * np.pi, 64)
    for key in ("h", "z", "b"):
        c, r = circ[key]
        p = c + r * np.stack([np.cos(ang), np.sin(ang)], 1)
        v = np.broadcast_to(np.array(vel), p.shape)
        h = barrier(p, prm)
        val = {"h": h, "z": barrier_rate(p, v, prm) + prm.lam * h, "b": ecbf_constraint(p, v, prm)[1]}[key]
        # Values are O(10); 1e-12 absolute is ~1e3 ulps of them, ample for a few roundings.
        np.testing.assert_allclose(val, 0.0, atol=1e-12)


@pytest.mark.parametrize("vel", [(1.0, 0.0), (0.0, 0.0), (1e10, 0.0)])
def test_position_slice_circles_at_a_lam_whose_square_underflows(vel: tuple[float, float]) -> None:
    # lam * lam = 0 at lam = 1e-300: v2 / lam**2 raised ZeroDivisionError (exit 3 of feasibility-map
    # --lam 1e-300). The circles are |v| / lam = 1e300 (finite), r at v = 0, at infinity past 1e308.
    prm = FilterParams(lam=1e-300)
    circ = position_slice_circles(vel, prm)
    speed = math.hypot(*vel)
    assert circ["h"][1] == prm.obstacle_radius
    expect_z = math.hypot(prm.obstacle_radius, speed / 1e-300)
    assert circ["z"][1] == expect_z
    assert circ["b"][1] == pytest.approx(math.hypot(prm.obstacle_radius, math.sqrt(2.0) * speed / 1e-300))
    if speed == 0.0:
        assert circ["z"][1] == circ["b"][1] == prm.obstacle_radius
        np.testing.assert_array_equal(circ["z"][0], prm.obstacle_center)


def test_cli_position_map_at_a_lam_whose_square_underflows(tmp_path: Path) -> None:
    # The S2 boundary is then the line d . v = 0 and is drawn (as at lam = 1e-100); this was exit 3.
    assert main(["feasibility-map", "--resolution", "8", "--out", str(tmp_path), "--no-progress", "--no-svg",
                 "--lam", "1e-300"]) == 0
    assert (tmp_path / "map_position.png").is_file()


# ---- files ---------------------------------------------------------------------------------------

@pytest.fixture(scope="module")
def rendered(computed: dict[str, FeasibilityMap], tmp_path_factory: pytest.TempPathFactory) -> list[Path]:
    out = tmp_path_factory.mktemp("maps")
    m = computed["radial"]
    return render_map(m, out / "map_radial", dpi=40)


def test_written_png_and_svg_are_valid(rendered: list[Path]) -> None:
    png, svg = rendered
    assert png.suffix == ".png" and svg.suffix == ".svg"
    assert png.read_bytes()[:8] == PNG_SIGNATURE
    with Image.open(png) as im:
        im.verify()
    arr = mpimg.imread(png)
    assert arr.ndim == 3 and arr.shape[0] > 100 and arr.shape[1] > 100
    root = ET.parse(svg).getroot()
    assert root.tag.endswith("svg")


# ---- overlays: the circles are cut to the axes, at a cost that does not grow with their size ----------

def _exact_circle_points(c: tuple[float, float], r: float, box: tuple[float, float, float, float],
                         n: int = 300) -> np.ndarray:
    """Points of the circle (c, r) in ``box``, where it crosses n vertical and n horizontal lines.

    In 60-digit decimals: for a circle of radius 1e8 through a box of a few metres, r**2 - dx**2
    in float64 cancels to noise.
    """
    import decimal

    ctx = decimal.Context(prec=60)
    D = decimal.Decimal
    rr = ctx.multiply(D(r), D(r))
    out = []
    for axis, (lo, hi), (lo2, hi2) in ((0, box[:2], box[2:]), (1, box[2:], box[:2])):
        cu, cw = D(c[axis]), D(c[1 - axis])
        for u in np.linspace(lo, hi, n):
            du = ctx.subtract(D(float(u)), cu)
            q = ctx.subtract(rr, ctx.multiply(du, du))
            if q < 0:
                continue
            for sign in (1, -1):
                w = float(ctx.add(cw, sign * ctx.sqrt(q)))
                if lo2 <= w <= hi2:
                    out.append((float(u), w) if axis == 0 else (w, float(u)))
    return np.array(out).reshape(-1, 2)


def _distance_to_path(points: np.ndarray, verts: np.ndarray, codes: np.ndarray) -> np.ndarray:
    """Distance from each point to the polyline of (verts, codes) (MOVETO starts a new piece)."""
    from matplotlib.path import Path as MplPath

    seg = codes[1:] != MplPath.MOVETO
    a, b = verts[:-1][seg], verts[1:][seg]
    ab = b - a
    t = np.clip(np.einsum("pij,ij->pi", points[:, None, :] - a, ab) / np.maximum((ab * ab).sum(1), 1e-300), 0, 1)
    closest = a + t[..., None] * ab
    return np.linalg.norm(points[:, None, :] - closest, axis=2).min(axis=1)


BOX = (-4.5, 4.5, -3.5, 3.5)
_BIG_V = position_slice_circles((1e8, 0.0), FilterParams())
_OVERLAY_CIRCLES = {
    "inside": ((0.5, -0.2), 1.3),
    "crossing an edge": ((4.0, 1.0), 2.0),
    "centre outside, through a corner": ((6.0, 5.0), 3.0),
    "box inside the circle": ((0.0, 0.0), 10.0),
    "beyond the box": ((20.0, 0.0), 3.0),
    "tiny": ((1.0, 1.0), 1e-9),
    "S2 circle at v = 1e8": (tuple(_BIG_V["z"][0]), _BIG_V["z"][1]),
    "b = 0 circle at v = 1e8 (outside the box)": (tuple(_BIG_V["b"][0]), _BIG_V["b"][1]),
    "radius 1e12 through the box": ((0.3, 1e12), 1e12 + 1.5),
    "radius 1e12 centred in the box": ((0.0, 0.0), 1e12),
}


@pytest.mark.parametrize("case", list(_OVERLAY_CIRCLES))
def test_clipped_circle_is_the_visible_part_at_a_fixed_cost(case: str) -> None:
    from matplotlib.path import Path as MplPath

    from cbfverify.overlays import OVERLAY_POINTS
    from cbfverify.overlays import clipped_circle as _clipped_circle

    c, r = _OVERLAY_CIRCLES[case]
    size = math.hypot(BOX[1] - BOX[0], BOX[3] - BOX[2])
    tol = 1e-4 * size
    exact = _exact_circle_points(c, r, BOX)
    line = _clipped_circle(c, r, BOX)
    if line is None:
        assert len(exact) == 0, case
    else:
        verts, codes = line
        # A fixed number of points whatever the size, all on the circle (to the rounding of c + r e).
        assert len(verts) <= OVERLAY_POINTS + 1 and len(verts) == len(codes) and codes[0] == MplPath.MOVETO
        rounding = 8 * np.finfo(float).eps * (r + max(abs(c[0]), abs(c[1])))
        np.testing.assert_allclose(np.hypot(verts[:, 0] - c[0], verts[:, 1] - c[1]), r, rtol=0, atol=rounding)
        # No piece goes more than one step (at most pi / (OVERLAY_POINTS - 1) of arc) past the box.
        step = min(2 * math.pi * r, 2 * size) * math.pi / (OVERLAY_POINTS - 1)
        assert verts[:, 0].min() >= BOX[0] - step and verts[:, 0].max() <= BOX[1] + step
        assert verts[:, 1].min() >= BOX[2] - step and verts[:, 1].max() <= BOX[3] + step
        # ... and every visible point of the circle is on it (to chord error).
        if len(exact):
            assert _distance_to_path(exact, verts, codes).max() <= tol, case
    # The disk: a polygon holding the grid points of the box inside the circle and none outside
    # (but those within tol of the circle, where the chords may cut either way).
    disk = _clipped_circle(c, r, BOX, disk=True)
    gx, gy = np.meshgrid(np.linspace(BOX[0] + 1e-3, BOX[1] - 1e-3, 61), np.linspace(BOX[2] + 1e-3, BOX[3] - 1e-3, 47))
    grid = np.column_stack([gx.ravel(), gy.ravel()])
    dist = np.hypot(grid[:, 0] - c[0], grid[:, 1] - c[1]) - r
    if disk is None:
        assert (dist > -tol).all(), case
        return
    verts, codes = disk
    assert len(verts) <= OVERLAY_POINTS + 10
    assert (verts[:, 0] >= BOX[0]).all() and (verts[:, 0] <= BOX[1]).all()
    assert (verts[:, 1] >= BOX[2]).all() and (verts[:, 1] <= BOX[3]).all()
    inside = MplPath(verts, codes).contains_points(grid)
    clear = np.abs(dist) > tol
    assert np.array_equal(inside[clear], dist[clear] < 0), case


def _render_capturing(monkeypatch: pytest.MonkeyPatch, fmap: FeasibilityMap, stem: Path,
                      **kwargs: object) -> tuple[object, list[Path]]:
    """render_map, also returning the Figure it saved (to look at its artists)."""
    import cbfverify.maps as maps_module

    figs: list[object] = []
    real = maps_module.save_figure

    def capture(fig: object, *args: object, **kw: object) -> Path:
        figs.append(fig)
        return real(fig, *args, **kw)

    monkeypatch.setattr(maps_module, "save_figure", capture)
    written = render_map(fmap, stem, **kwargs)  # type: ignore[arg-type]
    assert figs and all(f is figs[0] for f in figs)
    return figs[0], written


def _overlay_paths(ax: object) -> list[np.ndarray]:
    from matplotlib.patches import PathPatch

    return [p.get_path().vertices for p in ax.patches if isinstance(p, PathPatch)]  # type: ignore[attr-defined]


def test_overlays_at_a_huge_velocity_render_as_fast_as_at_an_ordinary_one(monkeypatch: pytest.MonkeyPatch,
                                                                           tmp_path: Path) -> None:
    # `feasibility-map --resolution 8 --velocity 1e8 0` spent minutes in Agg stroking the dashed S2
    # and dotted b = 0 circles whole (centres ~ -v/lam, -2v/lam, radii ~ |v|, a few metres of them
    # visible), uninterruptibly. The CLI's path: compute_map, then render_map.
    import time

    ordinary = compute_map(MapSpec(slice="position", resolution=8, velocity=(1.0, 0.0)))
    huge = compute_map(MapSpec(slice="position", resolution=8, velocity=(1e8, 0.0)))
    times: dict[str, float] = {"ordinary": math.inf, "huge": math.inf}
    for _ in range(2):  # the best of up to two, against the noise of a shared machine
        for name, fmap in (("ordinary", ordinary), ("huge", huge)):
            t0 = time.perf_counter()
            fig, _ = _render_capturing(monkeypatch, fmap, tmp_path / name, formats=("png",), dpi=40)
            times[name] = min(times[name], time.perf_counter() - t0)
        if not 5.0 * times["ordinary"] <= times["huge"] <= 20.0 * times["ordinary"]:
            break  # passed, or so slow that it is not noise (unfixed, the huge render takes minutes)
    assert times["huge"] < 5.0 * times["ordinary"], times
    # The last figure is the huge one's: each panel has the obstacle and the S2 boundary, here
    # all but the line x = 0 (z = 2 v.d + lam (|d|^2 - r^2) = 0 with |v| = 1e8 in a box of metres);
    # the b = 0 circle passes ~6e7 m away and is not drawn.
    ax = fig.axes[0]  # type: ignore[attr-defined]
    disk, s2 = _overlay_paths(ax)
    np.testing.assert_allclose(np.hypot(disk[:, 0], disk[:, 1]), 1.0, atol=1e-12)
    xmin, xmax = ax.get_xlim()
    ymin, ymax = ax.get_ylim()
    seen = s2[(s2[:, 0] >= xmin) & (s2[:, 0] <= xmax) & (s2[:, 1] >= ymin) & (s2[:, 1] <= ymax)]
    assert len(seen) > 50 and np.abs(seen[:, 0]).max() < 1e-6
    assert seen[:, 1].min() < ymin + 0.1 and seen[:, 1].max() > ymax - 0.1  # across the whole panel


def test_overlay_circles_are_drawn_where_they_are(computed: dict[str, FeasibilityMap],
                                                   monkeypatch: pytest.MonkeyPatch, tmp_path: Path) -> None:
    # An ordinary position map: the obstacle disk, the S2 circle (dashed) and the b = 0 circle
    # (dotted purple) on every panel, where position_slice_circles puts them, cut at the axes.
    m = computed["position"]
    dpi = 100
    fig, (png, _svg) = _render_capturing(monkeypatch, m, tmp_path / "map_position", dpi=dpi)
    circles = position_slice_circles(m.spec.velocity, m.spec.params)
    for ax in fig.axes[:7]:  # type: ignore[attr-defined]
        paths = _overlay_paths(ax)
        assert len(paths) == 3
        for key, verts in zip(("h", "z", "b"), paths, strict=True):
            c, r = circles[key]
            d = np.hypot(verts[:, 0] - c[0], verts[:, 1] - c[1])
            np.testing.assert_allclose(d, r, atol=1e-12)
            (xmin, xmax), (ymin, ymax) = ax.get_xlim(), ax.get_ylim()
            out = (verts[:, 0] < xmin) | (verts[:, 0] > xmax) | (verts[:, 1] < ymin) | (verts[:, 1] > ymax)
            # The disk is in the panel, whole; the other two leave it: cut, reaching past its edges.
            assert not out.any() if key == "h" else out.any() and not out.all(), key
    # In the PNG, the dotted purple (#9467bd) b = 0 circle is where it should be, and not 5 % or 15 %
    # off, on the two panels whose colours have no purple (a blue well above the green, a red above it).
    img = mpimg.imread(png)[..., :3]
    purple = (img[..., 2] - img[..., 1] > 0.15) & (img[..., 0] - img[..., 1] > 0.05)
    scale = dpi / fig.dpi  # type: ignore[attr-defined]
    c, r = circles["b"]

    def purple_near(ax: object, radius: float) -> float:
        t = np.linspace(0.0, 2 * np.pi, 2000)
        pts = np.column_stack([c[0] + radius * np.cos(t), c[1] + radius * np.sin(t)])
        (xmin, xmax), (ymin, ymax) = ax.get_xlim(), ax.get_ylim()  # type: ignore[attr-defined]
        mx, my = 0.03 * (xmax - xmin), 0.03 * (ymax - ymin)
        keep = (pts[:, 0] > xmin + mx) & (pts[:, 0] < xmax - mx) & (pts[:, 1] > ymin + my) & (pts[:, 1] < ymax - my)
        assert keep.sum() > 100
        px = ax.transData.transform(pts[keep]) * scale  # type: ignore[attr-defined]
        cols, rows = np.rint(px[:, 0]).astype(int), np.rint(img.shape[0] - px[:, 1]).astype(int)
        return float(np.mean([purple[i - 2:i + 3, j - 2:j + 3].any() for i, j in zip(rows, cols, strict=True)]))

    for name in ("feasible", "second_order_set"):
        ax = fig.axes[LAYERS.index(name)]  # type: ignore[attr-defined]
        assert purple_near(ax, r) > 0.8, name
        assert max(purple_near(ax, f * r) for f in (0.85, 0.95, 1.05, 1.15)) < 0.02, name


def test_npz_round_trip(computed: dict[str, FeasibilityMap], tmp_path: Path) -> None:
    for name, m in computed.items():
        path = m.save_npz(tmp_path / f"{name}.npz")
        with np.load(path) as data:
            assert np.array_equal(data["x"], m.x) and np.array_equal(data["y"], m.y)
            for key in (*LAYERS, *AUX_FIELDS):
                assert np.array_equal(data[key], (m.layers | m.fields)[key])
            ny, nx = m.spec.shape
            # The states are stored in the smallest shape that broadcasts to the grid, and not
            # at all where they are the grid itself (the axes are stored once).
            assert np.array_equal(np.broadcast_to(data["velocity"], (ny, nx, 2)), m.velocity)
            if name == "position":
                assert data["velocity"].shape == (2,) and "position" not in data.files
            else:
                assert np.array_equal(np.broadcast_to(data["position"], (ny, nx, 2)), m.position)
            assert max(data[k].size for k in ("position", "velocity") if k in data.files) <= 2 * nx * ny
            assert str(data["slice"]) == name
        # load_npz gives back every state at full shape, bit for bit.
        full = load_npz(path)
        assert np.array_equal(full["position"], m.position) and np.array_equal(full["velocity"], m.velocity)
        assert full["slice"] == name and full["spec"] == m.spec.to_dict()
        for key in (*LAYERS, *AUX_FIELDS):
            assert np.array_equal(full[key], (m.layers | m.fields)[key])
        # Compressed: the zip members are deflated.
        with zipfile.ZipFile(path) as zf:
            assert all(i.compress_type == zipfile.ZIP_DEFLATED for i in zf.infolist())


# ---- bad arguments ------------------------------------------------------------------------------

@pytest.mark.parametrize(
    ("kwargs", "match"),
    [
        (dict(extent=(1.0, 1.0, 0.0, 1.0)), "empty"),
        (dict(extent=(0.0, 1.0, 2.0, -2.0)), "empty"),
        (dict(extent=(0.0, 1.0, 2.0)), "four"),
        (dict(extent=(0.0, float("nan"), 0.0, 1.0)), "finite"),
        (dict(resolution=0), "resolution"),
        (dict(resolution=1), "resolution"),
        (dict(resolution=(10, -3)), "resolution"),
        (dict(resolution=(100_000, 100_000)), "nodes"),
        (dict(slice="polar"), "slice"),
        (dict(dt=0.0), "dt"),
        (dict(kp=-1.0), "kp"),
        (dict(velocity=(1.0,)), "velocity"),
        (dict(slice="radial", extent=(-1.0, 2.0, 0.0, 1.0)), "distance"),
        (dict(slice="heading", extent=(-1.0, 2.0, 0.0, 1.0)), "speed"),
    ],
)
def test_bad_spec_raises_invalid_argument(kwargs: dict, match: str) -> None:
    with pytest.raises(InvalidArgument, match=match):
        MapSpec(**kwargs)


def test_spec_is_frozen() -> None:
    s = MapSpec()
    with pytest.raises(AttributeError):
        s.dt = 1.0  # type: ignore[misc]
    assert replace(s, dt=0.5).dt == 0.5


@pytest.mark.parametrize(
    "argv",
    [
        ["--extent", "1", "1", "0", "1"],
        ["--extent", "0", "1", "3", "2"],
        ["--resolution", "0"],
        ["--resolution", "1"],
        ["--dt", "0"],
        ["--dt", "nan"],
        ["--slice", "radial", "--velocity", "1", "0"],
        ["--slice", "radial", "--extent", "-1", "2", "0", "1"],
        ["--lam", "-1"],
        ["--slice", "polar"],
    ],
)
def test_cli_bad_arguments_exit_2_without_traceback(argv: list[str], tmp_path: Path,
                                                    capsys: pytest.CaptureFixture[str]) -> None:
    full = ["feasibility-map", "--out", str(tmp_path / "o"), "--resolution", "8", *argv]
    try:
        status = main(full)
    except SystemExit as exc:  # argparse's own usage errors
        status = exc.code
    err = capsys.readouterr().err
    assert status == 2
    assert "error" in err and "Traceback" not in err


def test_cli_writes_png_svg_npz(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    out = tmp_path / "maps"
    status = main(["feasibility-map", "--velocity", "2.5", "0.5", "--extent", "-5", "3", "-3", "3",
                   "--resolution", "20", "--out", str(out), "--lam", "1.2", "--u-max", "1.5", "--dt", "0.05",
                   "--goal", "4", "1", "--no-svg"])
    assert status == 0
    assert (out / "map_position.png").read_bytes()[:8] == PNG_SIGNATURE
    assert not (out / "map_position.svg").exists()
    with np.load(out / "map_position.npz") as data:
        assert data["x"].shape == (20,) and data["feasible"].shape == (20, 20)
        assert np.array_equal(data["velocity"], [2.5, 0.5])
        assert data["x"][0] == -5 and data["y"][-1] == 3
    assert "feasible" in capsys.readouterr().out


# ---- the intersample layer against a dense sampling of the held trajectory ----------------------

def _dip_gap(m: FeasibilityMap, rng: np.random.Generator, *, coast: bool = False) -> float:
    """Largest |map's h_min - min of h over 4001 sampled times of [0, dt]| over 40 nodes, relative to h's scale.

    The held trajectory is p + v t + u* t^2/2 with u* the filtered PD command. Sampling
    at spacing dt/4000 misses the minimum by at most h''_max (dt/4000)^2 / 8, which for
    these maps (|v| <= 8, |u*| <= 12, |d| <= 8, dt = 0.2) is below 1e-7 of the scale.
    ``coast=True`` holds u = 0 instead (a deliberately wrong trajectory).
    """
    dt = m.spec.dt
    s, prm = m.spec, m.spec.params
    p = m.position.reshape(-1, 2)
    v = np.ascontiguousarray(m.velocity).reshape(-1, 2)
    dipping = np.flatnonzero(m.layers["intersample_dip"].reshape(-1) > 0)
    assert dipping.size > 0
    idx = rng.choice(dipping, size=min(40, dipping.size), replace=False)
    t = np.linspace(0.0, dt, 4001)[:, None]
    gap = 0.0
    for k in idx:
        u = safety_filter(p[k], v[k], nominal_pd(p[k], v[k], np.array(s.goal), kp=s.kp, kd=s.kd), prm)
        u = 0.0 * u if coast else u
        traj = p[k] + v[k] * t + 0.5 * u * t * t
        sampled = float(barrier(traj, prm).min())
        scale = float(np.abs(barrier(traj, prm)).max()) + prm.obstacle_radius**2
        gap = max(gap, abs(m.fields["intersample_min_h"].reshape(-1)[k] - sampled) / scale)
    return gap


@pytest.mark.parametrize("name", list(SPECS))
def test_intersample_layer_against_dense_sampling(computed: dict[str, FeasibilityMap], name: str) -> None:
    m = computed[name]
    rng = np.random.default_rng(11)
    assert _dip_gap(m, rng) < 1e-7
    # The same comparison against a wrong trajectory (no input held) reports the mismatch.
    assert _dip_gap(m, rng, coast=True) > 1e-4
    # A dip is measured below both samples, so the minimum is never above them.
    f = m.fields
    assert (f["intersample_min_h"] <= f["h"]).all()


def test_radial_and_heading_explicit_boundaries() -> None:
    # The explicit curves of docs/feasibility_maps.md: on each, its closed-form field vanishes.
    prm = FilterParams(lam=1.2, u_max=1.5, obstacle_center=(0.3, -0.4), obstacle_radius=0.9)
    lam, U, r = prm.lam, prm.u_max, prm.obstacle_radius
    vt, phi = 0.4, 2.0
    e = np.array([math.cos(phi), math.sin(phi)])
    e_perp = np.array([-e[1], e[0]])
    o = np.array(prm.obstacle_center)
    rho = np.linspace(0.5, 8.0, 200)
    curves = {
        "margin": lam * rho + np.sqrt(lam**2 * (rho**2 + r**2) / 2 - U * rho - vt**2 + 0j),
        "b": lam * rho - np.sqrt(lam**2 * (rho**2 + r**2) / 2 - vt**2 + 0j),
        "z": lam * (rho**2 - r**2) / (2 * rho),
    }
    for key, s in curves.items():
        ok = np.abs(s.imag) == 0 if np.iscomplexobj(s) else np.ones(rho.shape, bool)
        assert ok.sum() > 20
        s_ok = np.real(s[ok])
        p = o + rho[ok, None] * e
        v = -s_ok[:, None] * e + vt * e_perp
        a, b = ecbf_constraint(p, v, prm)
        field = {"margin": U * np.linalg.norm(a, axis=1) - b, "b": b,
                 "z": barrier_rate(p, v, prm) + lam * barrier(p, prm)}[key]
        # Terms are O(100) at rho = 8: 1e-10 absolute is ~1e4 ulps of them.
        np.testing.assert_allclose(field, 0.0, atol=1e-10)
    # Heading slice: speed = lam D cos(theta) +- sqrt(lam^2 D^2 cos^2 - U D - lam^2 h / 2) zeroes the margin.
    pos = np.array([-3.0, 0.7])
    d_vec = pos - o
    D = float(np.linalg.norm(d_vec))
    h = D * D - r * r
    theta = np.linspace(-0.5, 0.5, 50)
    disc = lam**2 * D**2 * np.cos(theta) ** 2 - U * D - lam**2 * h / 2
    assert (disc > 0).all()
    beta = math.atan2(-d_vec[1], -d_vec[0])
    for sign in (1.0, -1.0):
        speed = lam * D * np.cos(theta) + sign * np.sqrt(disc)
        v = speed[:, None] * np.stack([np.cos(beta + theta), np.sin(beta + theta)], 1)
        a, b = ecbf_constraint(np.broadcast_to(pos, v.shape), v, prm)
        np.testing.assert_allclose(U * np.linalg.norm(a, axis=1) - b, 0.0, atol=1e-10)


def test_same_spec_same_map() -> None:
    spec = replace(SPECS["heading"], resolution=(9, 7))
    a, b = compute_map(spec), compute_map(spec)
    for key in (*LAYERS, *AUX_FIELDS):
        assert np.array_equal((a.layers | a.fields)[key], (b.layers | b.fields)[key])


@pytest.mark.slow
@pytest.mark.parametrize("name", list(SPECS))
def test_full_resolution_map_rechecks(name: str) -> None:
    # The benchmark's 1000 x 1000 grid: finite everywhere and equal to the pointwise API.
    m = compute_map(replace(SPECS[name], resolution=1000))
    assert m.recheck(n=200, seed=5) == []
    for key in (*LAYERS, *AUX_FIELDS):
        arr = (m.layers | m.fields)[key]
        assert arr.shape == (1000, 1000)
        if arr.dtype != np.bool_:
            assert np.isfinite(arr).all()


def test_blocks_give_the_same_bits_as_one_call(monkeypatch):
    # compute_map evaluates blocks of MAP_BLOCK nodes (so that Ctrl-C is seen promptly); every layer
    # is pointwise, so any block size, including one that splits rows unevenly, gives the same bits.
    from cbfverify import maps as m

    spec = m.MapSpec(velocity=(4.0, 0.0), extent=(-4.0, 2.0, -2.0, 2.0), resolution=37)
    monkeypatch.setattr(m, "MAP_BLOCK", 10**9)
    one = m.compute_map(spec)
    monkeypatch.setattr(m, "MAP_BLOCK", 7)
    blocked = m.compute_map(spec)
    for k in one.layers:
        assert np.array_equal(one.layers[k], blocked.layers[k], equal_nan=True), k
    for k in one.fields:
        assert np.array_equal(one.fields[k], blocked.fields[k], equal_nan=True), k


# ---- --scene maps (cbfverify.field_maps): options, files, and grids float64 cannot resolve -------

TWO_OBSTACLES = {"obstacles": [{"center": [5.0, 5.0], "radius": 1.0}, {"center": [5.5, 3.0], "radius": 0.6}]}


def _scene_file(tmp_path: Path, data: dict) -> Path:  # type: ignore[type-arg]
    import json

    path = tmp_path / "scene.json"
    path.write_text(json.dumps(data))
    return path


def _no_field_map(monkeypatch: pytest.MonkeyPatch) -> None:
    """Make any layer computation fail the test: the error must come before any work."""
    from cbfverify import field_maps

    def never(*args: object, **kwargs: object) -> None:
        raise AssertionError("compute_field_map ran although the arguments were rejected")

    monkeypatch.setattr(field_maps, "compute_field_map", never)


def _status(argv: list[str]) -> int:
    try:
        return main(argv)
    except SystemExit as exc:  # argparse's own usage errors
        return int(exc.code)  # type: ignore[arg-type]


def test_cli_scene_no_npz_writes_figures_only_and_explicit_defaults_pass(tmp_path: Path) -> None:
    # --no-npz with --scene used to write DIR/map_scene.npz all the same. The scene-less options
    # given at their parser defaults are accepted (only a changed value is rejected).
    from cbfverify.cli import build_parser

    d = build_parser().parse_args(["feasibility-map", "--out", "x"])
    defaults = ["--tangential-speed", repr(d.tangential_speed), "--direction", repr(d.direction),
                "--position", *map(repr, d.position), "--dt", repr(d.dt),
                "--obstacle-center", *map(repr, d.obstacle_center), "--obstacle-radius", repr(d.obstacle_radius)]
    scene = _scene_file(tmp_path, TWO_OBSTACLES)
    out = tmp_path / "m"
    base = ["feasibility-map", "--scene", str(scene), "--resolution", "3", "--out", str(out)]
    assert main([*base, "--no-npz", *defaults]) == 0
    assert sorted(p.name for p in out.iterdir()) == ["map_scene.png", "map_scene.svg"]
    # A stem with a dot keeps it (the files are appended to it, as for the single-obstacle map).
    assert main([*base, "--no-svg", "--name", "scene.v1"]) == 0
    assert sorted(p.name for p in out.iterdir()) == ["map_scene.png", "map_scene.svg", "scene.v1.npz",
                                                     "scene.v1.png"]


def test_render_field_map_npz_keyword(tmp_path: Path) -> None:
    from cbfverify.field_maps import FieldMapSpec, compute_field_map, render_field_map
    from cbfverify.scene import scene_from_dict

    fmap = compute_field_map(scene_from_dict(TWO_OBSTACLES), FieldMapSpec(resolution=3))
    assert render_field_map(fmap, tmp_path / "a.b", formats=("png",), npz=False) == [tmp_path / "a.b.png"]
    assert sorted(p.name for p in tmp_path.iterdir()) == ["a.b.png"]


def test_scene_map_cells_are_centred_on_their_nodes(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    # A review: render_field_map passed the node range as imshow's extent, so n cells spanned
    # n - 1 spacings and a node's cell lay up to half a cell off it (at 6 x 6, a layer true at
    # (0.6, +-1) was painted over the obstacle on x in [-1, 1]). Now centred, as render_map draws.
    import matplotlib.pyplot as plt

    from cbfverify.field_maps import FieldMapSpec, compute_field_map, render_field_map
    from cbfverify.maps import cell_extent
    from cbfverify.scene import scene_from_dict

    figures: list = []  # type: ignore[type-arg]
    close = plt.close
    monkeypatch.setattr(plt, "close", lambda fig=None: (figures.append(fig), close(fig)))
    fmap = compute_field_map(scene_from_dict(TWO_OBSTACLES), FieldMapSpec(resolution=6))
    render_field_map(fmap, tmp_path / "m", formats=("png",), npz=False)
    (fig,) = figures
    dx, dy = np.diff(fmap.x)[0], np.diff(fmap.y)[0]
    want = (fmap.x[0] - dx / 2, fmap.x[-1] + dx / 2, fmap.y[0] - dy / 2, fmap.y[-1] + dy / 2)
    assert cell_extent(fmap.x, fmap.y) == pytest.approx(want, rel=1e-15)
    for ax in fig.axes:
        for im in ax.get_images():
            assert tuple(im.get_extent()) == pytest.approx(want, rel=1e-15)
            # Each node lies at the centre of its own cell of the raster.
            cols = (fmap.x - want[0]) / (want[1] - want[0]) * len(fmap.x)
            assert np.allclose(cols - np.floor(cols), 0.5)


def test_scene_map_decides_inside_exactly() -> None:
    # A review: nodes (0, -0.3999999999999999) and (-1, -0.3999999999999999) of this grid lie
    # exactly 1.2e-32 outside the first circle, and float64 read them as inside (every layer
    # forced False there); the single-obstacle maps decide h exactly, now the scene maps too.
    from fractions import Fraction

    from cbfverify.field_maps import FieldMapSpec, compute_field_map
    from cbfverify.scene import scene_from_dict

    scene = scene_from_dict({"obstacles": [{"center": [-0.5, -0.4], "radius": 0.5},
                                           {"center": [0.6, 0.5], "radius": 0.3}]})
    fm = compute_field_map(scene, FieldMapSpec(resolution=21, velocity=(0.5, 0.0), extent=(-1.0, 1.0, -1.0, 1.0)))
    xx, yy = np.meshgrid(fm.x, fm.y)
    exact = np.array([[any((Fraction(float(xx[i, j])) - Fraction(o.center[0])) ** 2
                           + (Fraction(float(yy[i, j])) - Fraction(o.center[1])) ** 2 <= Fraction(o.radius) ** 2
                           for o in scene.obstacles) for j in range(21)] for i in range(21)])
    assert np.array_equal(fm.inside, exact)
    assert not fm.inside[np.isclose(yy, -0.4) & np.isclose(xx, 0.0)].any()


def test_cli_scene_unusable_output_file_exits_2_before_any_work(tmp_path: Path, monkeypatch: pytest.MonkeyPatch,
                                                                capsys: pytest.CaptureFixture[str]) -> None:
    scene = _scene_file(tmp_path, TWO_OBSTACLES)
    out = tmp_path / "m"
    (out / "map_scene.npz").mkdir(parents=True)  # a directory where the .npz is to go
    _no_field_map(monkeypatch)
    assert _status(["feasibility-map", "--scene", str(scene), "--resolution", "3", "--out", str(out)]) == 2
    assert "map_scene.npz" in capsys.readouterr().err


@pytest.mark.parametrize("option", [["--tangential-speed", "0.5"], ["--direction", "90"], ["--position", "-4", "1"],
                                    ["--dt", "0.02"], ["--obstacle-center", "5", "5"], ["--obstacle-radius", "3"]])
def test_cli_scene_rejects_options_it_would_ignore(option: list[str], tmp_path: Path,
                                                    monkeypatch: pytest.MonkeyPatch,
                                                    capsys: pytest.CaptureFixture[str]) -> None:
    scene = _scene_file(tmp_path, TWO_OBSTACLES)
    _no_field_map(monkeypatch)
    out = tmp_path / "m"
    status = _status(["feasibility-map", "--scene", str(scene), "--resolution", "3", "--out", str(out), *option])
    err = capsys.readouterr().err
    assert status == 2
    assert option[0] in err and "--scene" in err and "Traceback" not in err
    assert not out.exists()  # rejected before the output directory was made


def test_cli_scene_names_every_ignored_option(tmp_path: Path, monkeypatch: pytest.MonkeyPatch,
                                              capsys: pytest.CaptureFixture[str]) -> None:
    scene = _scene_file(tmp_path, TWO_OBSTACLES)
    _no_field_map(monkeypatch)
    assert _status(["feasibility-map", "--scene", str(scene), "--out", str(tmp_path / "m"),
                    "--tangential-speed", "1", "--position", "0", "0"]) == 2
    err = capsys.readouterr().err
    assert "--tangential-speed" in err and "--position" in err and "--direction" not in err


@pytest.mark.parametrize(("slice_", "option", "named"), [
    ("position", ["--direction", "10"], "--direction 10 applies to the radial slice only, not to --slice position"),
    ("position", ["--tangential-speed", "1"], "--tangential-speed 1 applies to the radial slice only"),
    ("position", ["--position", "1", "1"], "--position 1 1 applies to the heading slice only, not to --slice position"),
    ("radial", ["--position", "1", "1"], "--position 1 1 applies to the heading slice only, not to --slice radial"),
    ("heading", ["--direction", "10", "--tangential-speed", "1"],
     "--tangential-speed 1 applies to the radial slice only; --direction 10 applies to the radial slice only, "
     "not to --slice heading"),
])
def test_cli_rejects_another_slices_option(slice_: str, option: list[str], named: str, tmp_path: Path,
                                           monkeypatch: pytest.MonkeyPatch, capsys: pytest.CaptureFixture[str]) -> None:
    # --direction 10 on the position slice drew the default map, exit 0, as --velocity with --slice
    # radial is refused; a value equal to the default is accepted (harmless).
    _no_map(monkeypatch)
    out = tmp_path / "m"
    assert _status(["feasibility-map", "--slice", slice_, "--resolution", "3", "--out", str(out), *option]) == 2
    err = capsys.readouterr().err
    assert named in err and "Traceback" not in err
    assert not out.exists()


def test_cli_accepts_another_slices_option_at_its_default(tmp_path: Path) -> None:
    from cbfverify.cli import build_parser

    d = build_parser().parse_args(["feasibility-map", "--out", "x"])
    assert main(["feasibility-map", "--resolution", "3", "--no-svg", "--no-npz", "--no-progress", "--out",
                 str(tmp_path), "--direction", repr(d.direction), "--tangential-speed", repr(d.tangential_speed),
                 "--position", *map(repr, d.position)]) == 0


def _unresolvable_hi(lo: float, n: int) -> float:
    """An upper bound whose n nodes from ``lo`` are half the spacing float64 resolves there."""
    from cbfverify.maps import GRID_MIN_ULPS

    hi = lo + 0.5 * GRID_MIN_ULPS * float(np.spacing(lo)) * (n - 1)
    assert hi > lo
    return hi


def test_grid_problem_threshold_and_strict_increase() -> None:
    from cbfverify.maps import GRID_MIN_ULPS, grid_axes, grid_problem

    rng = np.random.default_rng(5)
    for _ in range(200):
        lo = float(rng.choice([-1.0, 1.0]) * 10.0 ** rng.uniform(-3, 20))
        n = int(rng.integers(2, 2000))
        # The ulp at 2|lo| is at least the one at either end (hi is within 1e-11 relative of lo), so
        # this spacing is just above the threshold: accepted, and then the nodes are strictly
        # increasing (grid_problem's own check of them passes): the claim GRID_MIN_ULPS rests on.
        ulp = float(np.spacing(2.0 * abs(lo)))
        hi = lo + GRID_MIN_ULPS * ulp * (n - 1) * (1.0 + 1e-6)
        assert grid_problem((lo, hi, 0.0, 1.0), (n, 2)) is None, (lo, hi, n)
        x, _ = grid_axes((lo, hi, 0.0, 1.0), (n, 2))
        assert np.all(np.diff(x) > 0) and x[0] == lo and x[-1] == hi
    # Below the threshold the check fires, and there the nodes do degenerate: the check has teeth.
    lo, n = 1e20, 300
    hi = lo + float(np.spacing(lo)) * (n - 1) / 4  # a quarter ulp per node
    assert np.unique(np.linspace(lo, hi, n)).size < n
    reason = grid_problem((lo, hi, 0.0, 1.0), (n, n))
    assert reason is not None and "x nodes" in reason and "ulps" in reason
    assert "y nodes" in (grid_problem((0.0, 1.0, lo, hi), (n, n)) or "")
    assert "overflows" in (grid_problem((-1e308, 1e308, 0.0, 1.0), (3, 3)) or "")
    assert "empty" in (grid_problem((1e20, 1e20, 0.0, 1.0), (3, 3)) or "")
    with pytest.raises(InvalidArgument, match="cannot resolve"):
        grid_axes((lo, hi, 0.0, 1.0), (n, n))


@pytest.mark.parametrize("slice_", ["position", "radial", "heading"])
def test_map_spec_rejects_an_unresolvable_extent(slice_: str) -> None:
    n = 300
    lo = 1e15
    with pytest.raises(InvalidArgument, match=r"extent=.*cannot resolve its 300 x nodes"):
        MapSpec(slice=slice_, extent=(lo, _unresolvable_hi(lo, n), 0.0, 1.0), resolution=n)
    with pytest.raises(InvalidArgument, match="cannot resolve its 300 y nodes"):
        MapSpec(slice=slice_, extent=(0.0, 1.0, lo, _unresolvable_hi(lo, n)), resolution=n)


def test_field_map_spec_rejects_unresolvable_extents() -> None:
    from cbfverify.errors import InvalidParameter
    from cbfverify.field_maps import FieldMapSpec
    from cbfverify.scene import scene_from_dict

    lo = 1e12
    with pytest.raises(InvalidParameter, match="cannot resolve its 50 x nodes"):
        FieldMapSpec(extent=(lo, _unresolvable_hi(lo, 50), 0.0, 1.0), resolution=50)
    far = scene_from_dict({"obstacles": [{"center": [1e20, 0.0], "radius": 1.0}]})
    with pytest.raises(InvalidParameter, match=r"default extent .*\(1e\+20, 1e\+20, .*empty in float64"):
        FieldMapSpec(resolution=3).extent_for(far)
    # Near the origin the same scene shape is fine (the check is about magnitude, not the scene).
    near = scene_from_dict({"obstacles": [{"center": [0.0, 0.0], "radius": 1.0}]})
    assert FieldMapSpec(resolution=3).extent_for(near) == (-2.5, 2.5, -2.5, 2.5)


def test_cli_unresolvable_extents_exit_2_before_any_work(tmp_path: Path, monkeypatch: pytest.MonkeyPatch,
                                                         capsys: pytest.CaptureFixture[str]) -> None:
    from cbfverify import maps

    _no_field_map(monkeypatch)

    def never(*args: object, **kwargs: object) -> None:
        raise AssertionError("compute_map ran although the extent was rejected")

    monkeypatch.setattr(maps, "compute_map", never)
    far = _scene_file(tmp_path, {"obstacles": [{"center": [1e20, 0.0], "radius": 1.0}]})
    out = tmp_path / "m"
    # The default extent of a far scene: the reviewer's case (exit 0 and a one-column map before).
    assert _status(["feasibility-map", "--scene", str(far), "--out", str(out)]) == 2
    err = capsys.readouterr().err
    assert "default extent" in err and "float64" in err and "Traceback" not in err
    lo, n = 1e20, 300
    bad = ["--extent", repr(lo), repr(_unresolvable_hi(lo, n)), "0", "1", "--resolution", str(n)]
    assert _status(["feasibility-map", "--scene", str(far), "--out", str(out), *bad]) == 2  # a given one
    err = capsys.readouterr().err
    assert "extent=(1e+20" in err and "cannot resolve" in err
    assert _status(["feasibility-map", "--out", str(out), *bad]) == 2  # the single-obstacle map
    err = capsys.readouterr().err
    assert "extent=(1e+20" in err and "cannot resolve" in err
    assert not out.exists()


def test_contour_grid_stays_within_what_float64_resolves() -> None:
    # render_map's contours use >= 400 nodes an axis; where the spec's own grid is resolvable but
    # 400 nodes are not, that axis keeps the spec's count instead of failing in the middle of a run.
    from cbfverify import maps

    lo, n = 1e6, 3
    hi = lo + 4 * maps.GRID_MIN_ULPS * float(np.spacing(lo))  # twice the minimum spacing at 3 nodes
    assert maps.grid_problem((lo, hi, 0.0, 1.0), (n, n)) is None
    assert maps.grid_problem((lo, hi, 0.0, 1.0), (400, 400)) is not None
    cx, cy, fields = maps._contour_fields(MapSpec(extent=(lo, hi, 0.0, 1.0), resolution=n))
    assert (cx.size, cy.size) == (n, 400) and np.all(np.diff(cx) > 0)
    assert fields["b"].shape == (400, n)


@pytest.mark.parametrize("slice_", ["position", "radial"])
def test_contour_fields_at_a_huge_lam_have_the_exact_fields_signs(slice_: str) -> None:
    # At lam = 1e300, lam^2 overflows: b and the margin saturated at +-1.8e308, whose range
    # matplotlib's contour takes (zmax - zmin: "overflow encountered in scalar subtract" on every
    # map). Now lam is divided out (positive factors keep the zero sets, the only thing drawn):
    # every node finite, of the exact sign, and each field's range finite.
    from fractions import Fraction

    from cbfverify import maps
    from cbfverify.maps import slice_states

    prm = FilterParams(lam=1e300)
    spec = MapSpec(slice=slice_, resolution=401, params=prm)
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        cx, cy, fields = maps._contour_fields(spec)
    p3, v3 = slice_states(MapSpec(slice=slice_, resolution=(cx.size, cy.size), params=prm))
    p, v = p3.reshape(-1, 2), v3.reshape(-1, 2)
    lam, r = Fraction(prm.lam), Fraction(prm.obstacle_radius)
    cxo, cyo = (Fraction(c) for c in prm.obstacle_center)
    rng = np.random.default_rng(0)
    checked = 0
    for i in rng.choice(p.shape[0], 60, replace=False):
        dx, dy = Fraction(p[i, 0]) - cxo, Fraction(p[i, 1]) - cyo
        vx, vy = Fraction(v[i, 0]), Fraction(v[i, 1])
        dd, dv = dx * dx + dy * dy, dx * vx + dy * vy
        z = 2 * dv + lam * (dd - r * r)
        b = -(2 * (vx * vx + vy * vy) + 4 * lam * dv + lam * lam * (dd - r * r))
        scale_z = 2 * abs(dv) + lam * (dd + r * r)
        scale_b = 2 * (vx * vx + vy * vy) + 4 * lam * abs(dv) + lam * lam * (dd + r * r)
        for key, exact, scale in (("z", z, scale_z), ("b", b, scale_b)):
            got = fields[key].reshape(-1)[i]
            assert np.isfinite(got)
            # The sign is the contour's only content; a node within rounding of 0 (far below
            # 1e-9 of its terms' scale) may take either.
            if abs(exact) > Fraction(1, 10**9) * scale:
                checked += 1
                assert (got > 0) == (exact > 0), (key, i)
        assert np.isfinite(fields["feasibility_margin"].reshape(-1)[i])
    assert checked >= 100  # nearly every node's two signs were compared
    for key, fld in fields.items():
        with np.errstate(over="raise"):
            assert np.isfinite(np.nanmax(fld) - np.nanmin(fld)), key


def test_a_scene_map_too_large_for_memory_is_refused_before_any_work(tmp_path: Path) -> None:
    from cbfverify import field_maps
    from cbfverify.montecarlo import random_field

    scene = random_field(8, 0)
    big = field_maps.FieldMapSpec(resolution=2700)  # 7.29e6 nodes x 14 > FIELD_MAX_COST
    with pytest.raises(InvalidArgument, match="above FIELD_MAX_COST"):
        field_maps.compute_field_map(scene, big)
    field_maps.check_field_size(field_maps.FieldMapSpec(resolution=2000), scene)  # 5.6e7: accepted
    f = _scene_file(tmp_path, scene.to_dict())
    out = tmp_path / "out"
    assert main(["feasibility-map", "--scene", str(f), "--resolution", "20000", "--out", str(out)]) == 2
    assert not out.exists()


@pytest.mark.parametrize("velocity", [(1e65, 0.0), (1e-70, 0.0)])
def test_a_velocity_outside_the_domain_names_the_maps_settings(velocity: tuple[float, float]) -> None:
    # Was multi's error for a grid state, advising cbfverify.multi.in_range (a library filter that
    # a CLI user cannot apply): now the map's velocity and extent, and the options to change.
    from cbfverify.field_maps import FieldMapSpec, compute_field_map
    from cbfverify.scene import scene_from_dict

    with pytest.raises(InvalidArgument,
                       match=r"the map's velocity .*\(velocity=, --velocity\) or extent \(extent=, --extent\)"):
        compute_field_map(scene_from_dict(TWO_OBSTACLES), FieldMapSpec(resolution=3, velocity=velocity))


@pytest.mark.parametrize(("flag", "value", "named"), [
    ("--u-max", "1e100", "u_max=1e+100 is outside [1e-60, 1e+60]"),
    ("--lam", "1e300", "lam=1e+300 is outside [1e-60, 1e+60]"),
    ("--lam", "1e-300", "lam=1e-300 is outside [1e-60, 1e+60]"),
])
def test_a_scene_maps_parameter_outside_multis_domain_is_named_before_any_work(
        flag: str, value: str, named: str, tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    # Every node was outside in_range, and the refusal blamed the velocity and the extent ("choose
    # another velocity ... or extent"): now the parameter, its option and the range, as montecarlo's.
    from cbfverify.field_maps import FieldMapSpec

    with pytest.raises(InvalidArgument, match=re_escape(named)):
        FieldMapSpec(resolution=3, params=FilterParams(**{flag[2:].replace("-", "_"): float(value)}))
    f = _scene_file(tmp_path, TWO_OBSTACLES)
    out = tmp_path / "out"
    assert main(["feasibility-map", "--scene", str(f), flag, value, "--resolution", "8", "--no-progress",
                 "--no-svg", "--out", str(out)]) == 2
    err = capsys.readouterr().err
    assert named in err and f"give {flag} a value inside it" in err and "velocity" not in err
    assert not out.exists()


def _no_map(monkeypatch: pytest.MonkeyPatch) -> None:
    """Make the map computation fail the test: a refused command must stop before any work."""
    import cbfverify.maps

    def never(*args: object, **kwargs: object) -> None:
        raise AssertionError("compute_map ran although the arguments were rejected")

    monkeypatch.setattr(cbfverify.maps, "compute_map", never)


@pytest.mark.parametrize("value", ["0", "1", "-3", "1.5", "1e400"])
def test_cli_resolution_below_two_has_one_message_naming_the_real_minimum(value: str, tmp_path: Path,
                                                                         capsys: pytest.CaptureFixture[str]) -> None:
    # --resolution 0 said ">= 1" (positive_int's minimum), --resolution 1 ">= 2"
    assert _status(["feasibility-map", "--out", str(tmp_path / "o"), "--resolution", value]) == 2
    err = capsys.readouterr().err
    assert f"argument --resolution: {value!r} must be a whole number >= 2" in err and ">= 1" not in err


def test_cli_resolution_above_the_node_limit_says_the_memory_and_help_states_it(
        tmp_path: Path, monkeypatch: pytest.MonkeyPatch, capsys: pytest.CaptureFixture[str]) -> None:
    from cbfverify import field_maps, maps
    from cbfverify.cli import feasibility_map

    _no_map(monkeypatch)
    out = tmp_path / "o"
    assert _status(["feasibility-map", "--out", str(out), "--resolution", "5001"]) == 2
    err = capsys.readouterr().err
    assert "--resolution 5,001: 5,001 x 5,001 nodes is above maps.MAX_NODES = 25,000,000 (5,000 a side): its " \
           "arrays would take about 3 GB of memory" in err and not out.exists()
    assert feasibility_map.MAX_RESOLUTION ** 2 <= maps.MAX_NODES < (feasibility_map.MAX_RESOLUTION + 1) ** 2
    assert feasibility_map.FIELD_MAX_COST == field_maps.FIELD_MAX_COST  # the copy --help shows
    with pytest.raises(SystemExit):
        main(["feasibility-map", "--help"])
    text = " ".join(capsys.readouterr().out.split())
    assert "grid nodes per axis, 2 to 5,000" in text and "at most 64,000,000 for K obstacles" in text


def test_cli_out_empty_is_refused_as_sweep_refuses_it(tmp_path: Path, monkeypatch: pytest.MonkeyPatch,
                                                      capsys: pytest.CaptureFixture[str]) -> None:
    # --out '' ran and wrote map_position.* into the current directory (Path('') is '.')
    monkeypatch.chdir(tmp_path)
    _no_map(monkeypatch)
    assert _status(["feasibility-map", "--out", "", "--resolution", "10"]) == 2
    assert "--out '': empty path" in capsys.readouterr().err
    scene = _scene_file(tmp_path, TWO_OBSTACLES)
    _no_field_map(monkeypatch)
    assert _status(["feasibility-map", "--scene", str(scene), "--out", "", "--resolution", "10"]) == 2
    assert "--out '': empty path" in capsys.readouterr().err
    assert sorted(p.name for p in tmp_path.iterdir()) == ["scene.json"]


@pytest.mark.parametrize("name", ["../escaped", "sub/map", "/abs/map", "", ".", "..", "a\0b"])
def test_cli_name_must_be_a_plain_file_stem(name: str, tmp_path: Path, monkeypatch: pytest.MonkeyPatch,
                                            capsys: pytest.CaptureFixture[str]) -> None:
    # --name ../escaped wrote ../escaped.png beside --out, outside it
    _no_map(monkeypatch)
    out = tmp_path / "o"
    (out / "sub").mkdir(parents=True)
    assert _status(["feasibility-map", "--out", str(out), "--resolution", "10", "--name", name]) == 2
    assert f"argument --name: {name!r} is not a plain file name" in capsys.readouterr().err
    assert sorted(p.name for p in tmp_path.rglob("*")) == ["o", "sub"]


def test_cli_scene_file_among_the_outputs_is_refused(tmp_path: Path, monkeypatch: pytest.MonkeyPatch,
                                                     capsys: pytest.CaptureFixture[str]) -> None:
    import json

    scene = tmp_path / "s.png"  # a scene file (JSON) that --out and --name would overwrite with the figure
    scene.write_text(json.dumps(TWO_OBSTACLES))
    _no_field_map(monkeypatch)
    assert _status(["feasibility-map", "--scene", str(scene), "--out", str(tmp_path), "--name", "s",
                    "--resolution", "10"]) == 2
    assert "--out (s.png) " in capsys.readouterr().err and json.loads(scene.read_text()) == TWO_OBSTACLES


# ---- huge and tiny magnitudes: every layer decided exactly (rational arithmetic) ----------------

def _exact_disagreements(m: FeasibilityMap) -> list[tuple[object, ...]]:
    """Nodes where a layer or field differs from its exact definition, recomputed with Fraction.

    Independent of cbfverify._map_exact: the definitions of docs/feasibility_maps.md written out
    again on the float inputs as exact rationals; each float field must be the correctly rounded
    exact value (the largest float where beyond the range, with beyond_range set).
    """
    from fractions import Fraction as F

    big = float(np.finfo(np.float64).max)

    def rn(q: F) -> float:
        try:
            return q.numerator / q.denominator  # int / int: correctly rounded
        except OverflowError:
            return big if q > 0 else -big

    prm = m.spec.params
    ox, oy = (F(c) for c in prm.obstacle_center)
    lam, r = F(prm.lam), F(prm.obstacle_radius)
    everything = m.layers | m.fields
    bad: list[tuple[object, ...]] = []
    ny, nx = m.spec.shape
    for i in range(ny):
        for j in range(nx):
            px, py = (F(float(c)) for c in m.position[i, j])
            vx, vy = (F(float(c)) for c in m.velocity[i, j])
            dx, dy = px - ox, py - oy
            h = dx * dx + dy * dy - r * r
            z = 2 * (dx * vx + dy * vy) + lam * h
            b = -(2 * (vx * vx + vy * vy) + 4 * lam * (dx * vx + dy * vy) + lam * lam * h)
            active = rn(4 * (dx * dx + dy * dy)) >= prm.eps
            exact = {"second_order_set": h >= 0 and z >= 0 and active, "norm_violation_worst": b > 0 and active}
            for key, want in exact.items():
                if bool(m.layers[key][i, j]) != want:
                    bad.append((key, i, j))
            for key, q in (("h", h), ("z", z), ("b", b)):
                got = float(m.fields[key][i, j])
                if got != rn(q) or (abs(got) == big) != bool(m.fields["beyond_range"][i, j] and abs(got) == big):
                    bad.append((key, i, j, got, rn(q)))
            if m.fields["hidden_collision"][i, j] and not m.layers["intersample_dip"][i, j] > 0:
                bad.append(("hidden_collision without a dip", i, j))
            for key, arr in everything.items():
                if arr.dtype != np.bool_ and not np.isfinite(arr[i, j]):
                    bad.append(("not finite", key, i, j))
    return bad


EXTREME = [
    MapSpec(slice="radial", extent=(0.0, 1e200, -1e200, 1e200), resolution=7),
    MapSpec(slice="position", extent=(-1e200, 1e200, -1e200, 1e200), resolution=7, velocity=(1e200, -3e199)),
    MapSpec(slice="heading", extent=(0.0, 1e200, -180.0, 180.0), resolution=7, position=(1e200, 1.0)),
    MapSpec(slice="position", extent=(-1e-200, 1e-200, -1e-200, 1e-200), resolution=7, velocity=(1e-200, 3e-201)),
    MapSpec(slice="radial", extent=(0.0, 1e-200, -1e-200, 1e-200), resolution=7, tangential_speed=1e200),
    MapSpec(slice="heading", extent=(0.0, 1e-200, -180.0, 180.0), resolution=7, position=(1e-200, 0.0)),
]


@pytest.mark.parametrize("spec", EXTREME, ids=lambda s: f"{s.slice}-{s.extent[1]:g}")
def test_extreme_magnitude_maps_equal_the_exact_definitions(spec: MapSpec) -> None:
    # Defect: at extent 1e200, barrier_rate and barrier were each clamped to +-1.8e308 and summed
    # to z = 0, so second_order_set was True where the exact z is -7.5e397 (155 of 441 nodes of
    # the review's 21 x 21 radial map wrong), with overflow warnings only.
    with warnings.catch_warnings():
        warnings.simplefilter("error")  # no overflow RuntimeWarning reaches the user
        m = compute_map(spec)
    assert _exact_disagreements(m) == []
    assert m.recheck(n=6, seed=1) == []


def test_the_reviews_node_is_outside_s2_and_z_saturated() -> None:
    m = compute_map(MapSpec(slice="radial", extent=(0.0, 1e200, -1e200, 1e200), resolution=21))
    # p = (-5e198, 6.1e182), v = (1e199, -1.2e183): exact z = -7.5e397.
    assert m.position[11, 1, 0] == pytest.approx(-5e198) and m.velocity[11, 1, 0] == pytest.approx(1e199)
    assert not m.layers["second_order_set"][11, 1]
    assert m.fields["z"][11, 1] == -np.finfo(np.float64).max and m.fields["beyond_range"][11, 1]


def test_hidden_collision_always_has_a_dip() -> None:
    # Defect: at --velocity 1e200 0, hidden_collision held on 58 nodes while intersample_dip was 0
    # everywhere: the rounding floor 64 u h_scale (h_scale at dt ~ 1e396, clamped) swallowed dips
    # up to ~5.8 that the certified signs prove positive. Now reported, and flagged below the floor.
    m = compute_map(MapSpec(velocity=(1e200, 0.0), resolution=25))
    hidden = m.fields["hidden_collision"]
    assert hidden.any()
    assert (m.layers["intersample_dip"][hidden] > 0).all()
    assert m.fields["dip_below_floor"][hidden].all()
    # Where no dip is below the floor the flag stays off (ordinary maps).
    assert not compute_map(SPECS["position"]).fields["dip_below_floor"].any()


def test_the_safeguard_is_decided_exactly_at_a_subnormal_eps() -> None:
    # Defect: ||A||^2 >= eps was trusted in float64 under gradual underflow: the float ||A||^2 =
    # 3.554959797493e-310 is just below eps, RN(exact ||A||^2) = eps, and the filter projects
    # (u* ~ 5e148), yet point_layers and compute_map said norm_violation_worst=False and
    # u_norm_worst=1: the scale d^2 + r^2 stays in range (r^2) and 8 u eps is below one spacing.
    from cbfverify import _map_exact

    prm = FilterParams(lam=1e-3, u_max=1.0, obstacle_radius=1.0, eps=3.55495979749303e-310)
    p, v = (8.513193302228085e-156, 4.049633901505699e-156), (0.0, 0.0)
    spec = MapSpec(params=prm)
    u_star = safety_filter(np.array(p), np.array(v), nominal_pd(np.array(p), np.array(v), np.asarray(spec.goal),
                                                                kp=spec.kp, kd=spec.kd), prm)
    assert np.hypot(*u_star) > 1e148  # the library projects here
    # The same node as the first of a 2 x 2 map (linspace starts exactly at the extent's minimum).
    fmap = compute_map(MapSpec(params=prm, velocity=v, extent=(p[0], 2 * p[0], p[1], 2 * p[1]), resolution=2))
    assert tuple(fmap.position[0, 0]) == p
    for got in (point_layers(p, v, spec), {k: a[0, 0].item() for k, a in (fmap.layers | fmap.fields).items()}):
        assert got["norm_violation_worst"] is True and not got["beyond_range"]
        assert got["u_norm_worst"] == pytest.approx(5.303745217213301e148, rel=1e-12)
    # Generally: every nonzero ||A||^2 below the normal range is recomputed; an exact 0 (p = p_o) is not.
    n = 3
    pts = np.array([p, (0.0, 0.0), (1e-200, 0.0)])
    zeros = np.zeros((n, 2))
    a2 = 4.0 * (pts[:, 0] ** 2 + pts[:, 1] ** 2)
    values = {"a2": a2, "h": np.full(n, -1.0), "z": np.full(n, -1.0), "b": np.full(n, -1.0),
              "u_norm": np.full(n, 0.5), "h_next": np.full(n, -1.0), "em_scale": np.ones(n), "next_scale": np.ones(n)}
    out, _near = _map_exact.uncertified(pts, zeros, zeros + 0.5, zeros + 0.5, np.full(n, -1.0), {"norm": 1.0},
                                        values, prm)
    assert out.tolist() == [True, False, True]


def _scaled_radial(k: int, vt: float, extent: tuple[float, float, float, float], dt: float, res: int) -> MapSpec:
    """A radial map with p, v, r, U, goal and the extent times 2**k and eps times 2**2k (exact)."""
    s = 2.0**k
    prm = FilterParams(lam=1.0, u_max=2.0 * s, obstacle_radius=s, eps=1e-10 * s * s)
    return MapSpec(slice="radial", tangential_speed=vt * s, extent=tuple(e * s for e in extent),  # type: ignore[arg-type]
                   goal=(5.0 * s, 0.0), resolution=res, params=prm, dt=dt)


def test_the_dip_floor_of_recomputed_nodes_is_exact() -> None:
    # Defect: exact_node compared the dip with the float floor 64 u h_scale, which underflows to 0
    # below scales of ~2**-1020 and is computed from a clamped h_scale above the range: at 2**-515
    # node [14, 11] showed a dip of 5e-324 (min_h's subnormal rounding) where the unscaled map has
    # no dip; at 2**515 (min_h clamped) 315 of 441 nodes showed dips of 1.8e308, the unscaled map none.
    args = (0.1, (0.0, 2.0, -0.5, 0.5), 0.1, 15)
    unscaled = compute_map(_scaled_radial(0, *args)).layers["intersample_dip"] > 0
    assert unscaled.any()  # genuine dips, kept at 2**-515
    small = compute_map(_scaled_radial(-515, *args)).layers["intersample_dip"]
    assert small[14, 11] == 0.0
    assert ((small > 0) == unscaled).all()
    big = compute_map(_scaled_radial(515, 0.5, (0.0, 4.0, -2.0, 4.0), 0.01, 9))
    assert not compute_map(_scaled_radial(0, 0.5, (0.0, 4.0, -2.0, 4.0), 0.01, 9)).layers["intersample_dip"].any()
    assert big.fields["beyond_range"].all()  # min_h clamped: the dip is certified only by signs
    assert not big.layers["intersample_dip"].any()


def test_uncertified_reads_exactly_the_values_it_is_given() -> None:
    # Defect: the ECBF residual and its threshold were passed to uncertified and never read, as if
    # ecbf_violated were certified there; it is not, by design (the _map_exact docstring), and a value
    # passed in that belief is refused.
    from cbfverify import _map_exact

    prm = FilterParams()
    one = np.ones(1)
    values = {k: one for k in ("a2", "h", "z", "b", "u_norm", "h_next", "em_scale", "next_scale")}
    pv = np.ones((1, 2))
    _map_exact.uncertified(pv, pv, pv, pv, one, {"norm": 2.0}, values, prm)
    with pytest.raises(InvalidArgument, match="em_threshold"):
        _map_exact.uncertified(pv, pv, pv, pv, one, {"norm": 2.0}, values | {"em_threshold": one}, prm)
    assert "ecbf_violated" in (_map_exact.__doc__ or "")


def test_certify_ulps_are_at_least_twice_their_derived_roundings() -> None:
    # Defect: the comment said so, but h had 8 for gamma_5 and b 16 for 9 roundings.
    from cbfverify import _map_exact

    derived = {"h": 5, "z": 7, "b": 9, "a2": 5, "u_norm": 2, "h_next": 15}
    assert set(derived) == set(_map_exact.CERTIFY_ULPS)
    assert all(_map_exact.CERTIFY_ULPS[k] >= 2 * n for k, n in derived.items())


def test_a_map_at_tiny_scales_is_drawn(tmp_path: Path) -> None:
    # A review: an obstacle of radius 1e-150 (dips ~1e-300) ended in "internal error: Invalid vmin or
    # vmax", exit 3: matplotlib's log colorbar fails from vmin ~ 1e-292; such dips are drawn linear.
    # Every node is recomputed exactly at these magnitudes (~0.1 s each): a 6 x 6 grid, whose dip
    # band is nonempty (so that the linear scale, not the all-zero panel, is what is drawn).
    status = main(["feasibility-map", "--obstacle-radius", "1e-150", "--slice", "radial", "--extent", "0", "3e-150",
                   "-3e-150", "3e-150", "--resolution", "6", "--out", str(tmp_path), "--no-svg", "--no-progress"])
    assert status == 0 and (tmp_path / "map_radial.png").is_file()
    with np.load(tmp_path / "map_radial.npz") as z:
        dip = z["intersample_dip"]
    assert 0.0 < float(np.nanmax(dip)) < 1e-274  # below the log scale's band of render_map


def test_a_period_whose_next_sample_overflows_is_mapped_exactly() -> None:
    # A review: --dt 1e160 ended in "p contains NaN or infinite values" (the next sample
    # p + v dt + u dt^2/2 overflowed and reached barrier()); those nodes are recomputed exactly,
    # and the scalar twin gives the same bits.
    spec = MapSpec(slice="position", resolution=(6, 5), velocity=(1.0, 0.5), extent=(-6, 2, -3, 3), dt=1e160)
    m = compute_map(spec)
    for i, j in ((0, 0), (2, 3), (4, 5)):
        pt = point_layers(m.position[i, j], m.velocity[i, j], spec)
        for key, value in pt.items():
            got = m.layers[key][i, j] if key in m.layers else m.fields[key][i, j]
            assert got == value or (got != got and value != value), (key, got, value)
    assert m.recheck(n=10, seed=1) == []


@pytest.mark.parametrize("scene", [False, True], ids=["single", "scene"])
def test_an_interrupt_while_writing_a_map_leaves_the_previous_files(tmp_path: Path, monkeypatch: pytest.MonkeyPatch,
                                                                     scene: bool) -> None:
    # A review: Ctrl-C while rendering replaced the PNG and left the older SVG and .npz (exit 130).
    # The three files are staged and replace the previous ones together, or not at all.
    import hashlib
    import json

    import cbfverify.maps as maps
    from cbfverify import field_maps

    out = tmp_path / "maps"
    base = ["feasibility-map", "--resolution", "12", "--out", str(out)]
    if scene:
        scene_file = tmp_path / "scene.json"
        scene_file.write_text(json.dumps(TWO_OBSTACLES))
        base += ["--scene", str(scene_file)]
    assert main([*base, "--velocity", "3", "-1"]) == 0
    before = {p.name: hashlib.sha256(p.read_bytes()).hexdigest() for p in out.iterdir()}
    assert len(before) == 3
    module, name = (field_maps, "render_field_map") if scene else (maps, "render_map")
    real = getattr(module, name)

    def render_then_interrupt(*args, **kwargs):  # type: ignore[no-untyped-def]
        real(*args, **kwargs)  # every figure written (into the staging directory), then Ctrl-C
        raise KeyboardInterrupt

    monkeypatch.setattr(module, name, render_then_interrupt)
    assert main([*base, "--velocity", "2", "0"]) == 130
    after = {p.name: hashlib.sha256(p.read_bytes()).hexdigest() for p in out.iterdir()}
    assert after == before  # nothing replaced, no staging directory left


def test_a_map_shows_progress_over_its_nodes(capsys: pytest.CaptureFixture[str]) -> None:
    # A review: a 300 x 300 map at huge speeds (every node exact, milliseconds each) ran for
    # minutes with nothing on the screen; compute_map takes a Progress, the CLI passes one.
    from cbfverify.progress import Progress

    spec = MapSpec(slice="position", resolution=(4, 3), velocity=(1.0, 0.0))
    quiet = compute_map(spec)
    shown = compute_map(spec, progress=Progress(enabled=True))
    assert "map" in capsys.readouterr().err
    assert all(np.array_equal(quiet.layers[k], shown.layers[k]) for k in quiet.layers)


def test_the_second_order_set_layer_requires_the_safeguards_hypothesis() -> None:
    # A mutation review: the layer without its ||A||^2 >= eps term (in both twins) passed every test.
    # With eps = 5 > 4 r_o^2 the safeguard fires on 1 <= |p - p_o| < sqrt(5)/2: h >= 0 and, at rest,
    # z = lam h >= 0 there, yet those nodes are outside the guarantee's set; beyond, they are inside.
    prm = FilterParams(eps=5.0)
    spec = MapSpec(slice="position", resolution=(41, 3), velocity=(0.0, 0.0), extent=(0.9, 1.5, -0.01, 0.01),
                   params=prm)
    m = compute_map(spec)
    dist = np.hypot(m.position[..., 0], m.position[..., 1])
    layer = m.layers["second_order_set"]
    band = (dist > 1.0 + 1e-9) & (dist < math.sqrt(5.0) / 2 - 1e-9)
    beyond = dist > math.sqrt(5.0) / 2 + 1e-9
    assert band.any() and beyond.any()
    assert not layer[band].any() and layer[beyond].all()
    for i, j in zip(*np.nonzero(band | beyond), strict=True):
        assert point_layers(m.position[i, j], m.velocity[i, j], spec)["second_order_set"] == layer[i, j]


def test_the_residual_scale_bounds_the_residuals_rounding_where_r_squared_dominates() -> None:
    """``|fl(A u - b) - (A u - b)| <= ECBF_RTOL * _residual_scale`` at states where r^2 is the scale.

    Mutant caught: the obstacle's ``r^2`` dropped from ``maps._residual_scale`` passed every test.
    Near the obstacle's centre b = -(2|v|^2 + 4 lam d.v + lam^2 (|d|^2 - r^2)) is ~lam^2 r^2 and
    carries the roundings of lam^2 r^2 (lam = 1.3, r = 0.7: r*r and lam*lam are inexact). Where the
    safeguard fires (offsets and speeds ~1e-7) u* = sat(u_nom) and every other term of the scale is
    below 1e-6 of lam^2 r^2: without r^2 the float residual's error exceeds the stated bound 1e3 to
    1e5 times (measured). Where the projection acts (~1e-3) A u* = b and r^2 is half the scale: the
    residual is at its rounding level there, the regime of the ``ecbf_violated`` threshold, and the
    bound must hold too. The exact residual of the float u* at the float inputs is computed in
    rationals (the filter's own rounding of u*, the rest of ECBF_RTOL, is not at stake here).
    """
    prm = FilterParams(lam=1.3, obstacle_radius=0.7, obstacle_center=(0.1, -0.2))
    o = np.asarray(prm.obstacle_center)
    rng = np.random.default_rng(0)
    off = np.repeat([1e-7, 1e-3], 8)[:, None]
    p = o + rng.normal(size=(16, 2)) * off
    v = rng.normal(size=(16, 2)) * off
    u = safety_filter(p, v, nominal_pd(p, v, np.array([5.0, 0.0])), prm)
    a, b = ecbf_constraint(p, v, prm)
    em = a[:, 0] * u[:, 0] + a[:, 1] * u[:, 1] - b  # as maps._map_block writes it
    d = p - o
    scale = maps._residual_scale(d[:, 0], d[:, 1], v[:, 0], v[:, 1], u[:, 0], u[:, 1], prm.lam, prm.obstacle_radius)
    lam, r = Fraction(prm.lam), Fraction(prm.obstacle_radius)
    errors = []
    for i in range(len(p)):
        dx, dy = Fraction(p[i, 0]) - Fraction(o[0]), Fraction(p[i, 1]) - Fraction(o[1])
        vx, vy = Fraction(v[i, 0]), Fraction(v[i, 1])
        b_exact = -(2 * (vx * vx + vy * vy) + 4 * lam * (dx * vx + dy * vy) + lam * lam * (dx * dx + dy * dy - r * r))
        exact = 2 * dx * Fraction(u[i, 0]) + 2 * dy * Fraction(u[i, 1]) - b_exact
        errors.append(abs(Fraction(em[i]) - exact))
        assert errors[-1] <= Fraction(maps.ECBF_RTOL) * Fraction(scale[i]), (i, float(errors[-1]), scale[i])
    # The bound is tested where it has something to bound (no state rounds exactly).
    assert all(e > 0 for e in errors)
    a2 = a[:, 0] ** 2 + a[:, 1] ** 2
    assert (a2[:8] < prm.eps).all() and (a2[8:] >= prm.eps).all()
    assert (np.hypot(*u[8:].T) > 10 * prm.u_max).all()  # projected: far beyond the saturated command
