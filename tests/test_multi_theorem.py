"""The several-obstacle theorem (proofs/multi.py), the multi-squeeze row and the field maps (item 3-4 of issue 18)."""

from __future__ import annotations

import json

import numpy as np
import pytest
import sympy as sp
from cbfverify.proofs import multi as pm

from cbfverify import formulas
from cbfverify.checks import multi as mcheck
from cbfverify.cli import main
from cbfverify.feasibility import is_feasible
from cbfverify.field_maps import FIELD_LAYERS, FieldMapSpec, compute_field_map, render_field_map
from cbfverify.multi import Obstacle, multi_filter
from cbfverify.params import FilterParams
from cbfverify.scene import Scene
from cbfverify.verify import CheckContext, registered_checks
from tests.tolerances import TOL

PRM = FilterParams()
# In every S2_k (z_k > 0) and heading straight at obstacle 1 (the lower one of the squeeze).
AT_OBSTACLE_1 = {"p": [-1.6, -0.75], "v": [0.5, 0.0], "goal": [3.0, -0.75]}


def broken_ecbf(dx, dy, vx, vy, lam, r):  # type: ignore[no-untyped-def]
    # 3 lam instead of 4 lam in b: no longer the Lie derivative of z.
    b = -(2 * (vx * vx + vy * vy) + 3 * lam * (dx * vx + dy * vy) + lam * lam * (dx * dx + dy * dy - r * r))
    return 2 * dx, 2 * dy, b


def test_registered_as_a_proof_check() -> None:
    orders = {s.name: s.order for s in registered_checks()}
    assert 100 <= orders["proofs-multi"] <= 199


def test_identity_per_obstacle_and_its_failure_on_a_broken_formula() -> None:
    good = pm.prove_multi_identity(3)
    assert good["per_obstacle"] == [True, True, True] and good["coupled"] == []
    assert pm.prove_multi_identity(2, ecbf=broken_ecbf)["per_obstacle"] == [False, False]
    c = pm.prove_thm_multi(0, np.random.default_rng(0), PRM, ecbf=broken_ecbf)
    assert c.verdict == "refuted" and not c.passed


def test_theorem_proved_with_closed_loop() -> None:
    c = pm.prove_thm_multi(1, np.random.default_rng(2), PRM, states=[AT_OBSTACLE_1])
    assert c.verdict == "proved" and c.states_checked == 2 and c.worst_margin >= -pm.H_TOL


def test_closed_loop_catches_a_filter_that_ignores_an_obstacle() -> None:
    blind = [mcheck.SQUEEZE[0], mcheck.SQUEEZE[2]]  # obstacle 1 left out

    def filt(p, v, un):  # type: ignore[no-untyped-def]
        return np.asarray(multi_filter(p, v, un, blind, PRM, norm_bound=True).u)

    res = pm.closed_loop_multi(AT_OBSTACLE_1["p"], AT_OBSTACLE_1["v"], AT_OBSTACLE_1["goal"], mcheck.SQUEEZE, PRM,
                               horizon=4.0, filt=filt)
    assert res["min_h_feasible"] < -pm.H_TOL
    c = pm.prove_thm_multi(0, np.random.default_rng(0), PRM, filt=filt, states=[AT_OBSTACLE_1])
    assert c.verdict == "inconclusive" and c.counterexample is not None


def test_squeeze_row_confirmed_and_fails_without_a_squeeze() -> None:
    c = mcheck.squeeze_claim(CheckContext(quick=True))
    assert c.verdict == "confirmed", c.evidence
    w = c.details["witness"]
    assert mcheck._squeeze_witness_ok(w, PRM, mcheck.SQUEEZE)
    # A state where the joint problem is feasible is not a squeeze witness.
    assert not mcheck._squeeze_witness_ok({"p": [-3.0, 0.0], "v": [1.0, 0.0]}, PRM, mcheck.SQUEEZE)
    one = (Obstacle((0.0, 0.75), 0.6),)  # one obstacle: the joint problem is its own (18), nothing squeezes
    assert mcheck.squeeze_claim(CheckContext(quick=True), one).verdict == "inconclusive"


def test_one_obstacle_map_equals_proposition_II4() -> None:
    o = Obstacle((0.5, -0.2), 0.8)
    spec = FieldMapSpec(resolution=60, velocity=(5.0, 0.5), extent=(-9.0, 3.0, -3.0, 3.0))
    fm = compute_field_map(Scene((o,)), spec)
    xx, yy = np.meshgrid(fm.x, fm.y)
    p = np.stack([xx.ravel(), yy.ravel()], axis=1)
    ref = ~is_feasible(p, np.broadcast_to(spec.velocity, p.shape),
                       FilterParams(obstacle_center=o.center, obstacle_radius=o.radius)).reshape(fm.inside.shape)
    assert np.array_equal(fm.layers["joint_infeasible"], ref & ~fm.inside) and fm.layers["joint_infeasible"].any()
    for name in ("squeeze", "halfplane_infeasible", "naive_violates"):
        assert not fm.layers[name].any(), name  # one half-plane: never empty, one projection never undone


def test_field_map_layers_are_consistent() -> None:
    fm = compute_field_map(Scene(mcheck.SQUEEZE), FieldMapSpec(resolution=90, velocity=(4.0, 0.0),
                                                              extent=mcheck.SQUEEZE_EXTENT))
    L = fm.layers
    assert set(L) == set(FIELD_LAYERS)
    assert not (L["squeeze"] & ~L["joint_infeasible"]).any()
    assert not (L["norm_bound_active"] & L["joint_infeasible"]).any()
    assert not any((v & fm.inside).any() for v in L.values())
    assert L["joint_infeasible"].any() and L["norm_bound_active"].any()
    # Outside the obstacles the half-planes alone are never empty (Farkas: docs/multi_obstacle.md).
    assert not L["halfplane_infeasible"].any()
    # The naive port violates a constraint near two obstacles at a moderate speed.
    slow = compute_field_map(Scene(mcheck.SQUEEZE), FieldMapSpec(resolution=150, velocity=(1.0, 0.0)))
    assert slow.layers["naive_violates"].any()
    assert not slow.layers["halfplane_infeasible"].any()


def test_cli_feasibility_map_scene(tmp_path) -> None:  # type: ignore[no-untyped-def]
    scene = tmp_path / "s.json"
    scene.write_text(json.dumps(Scene(mcheck.SQUEEZE).to_dict()))
    rc = main(["feasibility-map", "--scene", str(scene), "--velocity", "4", "0", "--resolution", "40",
               "--out", str(tmp_path / "m"), "--no-svg", "--lam", "2", "--u-max", "3"])
    assert rc == 0 and (tmp_path / "m" / "map_scene.png").exists()
    with np.load(tmp_path / "m" / "map_scene.npz") as z:
        assert set(FIELD_LAYERS) <= set(z.files) and z["inside"].shape == (40, 40)
        # The file says which settings made it (a review: the parameters were nowhere in it).
        spec = json.loads(str(z["spec"]))
        assert spec["params"]["lam"] == 2.0 and spec["params"]["u_max"] == 3.0 and spec["resolution"] == 40
    assert main(["feasibility-map", "--scene", str(scene), "--slice", "radial", "--out", str(tmp_path / "m")]) == 2
    files = render_field_map(compute_field_map(Scene(mcheck.SQUEEZE), FieldMapSpec(resolution=10)),
                             tmp_path / "r" / "x", formats=("png",))
    assert [f.suffix for f in files] == [".png", ".npz"]


@pytest.mark.parametrize("bad", [{"resolution": 1}, {"extent": (1.0, 0.0, 0.0, 1.0)}, {"velocity": (float("nan"), 0)}])
def test_field_map_spec_validation(bad: dict) -> None:
    from cbfverify.errors import InvalidParameter

    with pytest.raises(InvalidParameter):
        FieldMapSpec(**bad)


# ---- mutation-audit survivors of proofs/multi.py (pm1-pm5) -------------------------------------------

R0, R1 = sp.Symbol("r_0", real=True), sp.Symbol("r_1", real=True)  # prove_multi_identity's own symbols


def test_coupling_is_detected_in_the_formula_under_test() -> None:
    """pm5 (coupling detection switched off): an ecbf that reads obstacle 0's radius for every obstacle.

    Obstacle 1's right side then mentions r_0: it must be listed as coupled (and its identity fails).
    Before the fix the check looked at the derived left side, which never mentions another obstacle.
    """
    def reads_r0(dx, dy, vx, vy, lam, r):  # type: ignore[no-untyped-def]
        return formulas.ecbf_coefficients(dx, dy, vx, vy, lam, R0)

    ident = pm.prove_multi_identity(2, ecbf=reads_r0)
    assert ident["per_obstacle"] == [True, False] and ident["coupled"] == [1]
    assert pm.prove_multi_identity(2)["coupled"] == []


def test_coupling_alone_refutes_the_symbolic_proof() -> None:
    """pm1 (``symbolic`` drops ``not coupled``): every identity holds, but obstacles 0 and 2 read r_1.

    The added term ``(r_1 + 1)^2 - expand((r_1 + 1)^2)`` cancels exactly (so every per-obstacle
    identity holds) but not in floats: the constraint of obstacle 0 would depend on obstacle 1's
    radius. The verdict must be ``refuted`` (with n = 0 trajectories the numeric part passes
    vacuously, so only the coupling clause can refute).
    """
    def cancels(dx, dy, vx, vy, lam, r):  # type: ignore[no-untyped-def]
        ax, ay, b = formulas.ecbf_coefficients(dx, dy, vx, vy, lam, r)
        return ax, ay, b + (R1 + 1) ** 2 - sp.expand((R1 + 1) ** 2)

    ident = pm.prove_multi_identity(ecbf=cancels)
    assert ident["per_obstacle"] == [True, True, True] and ident["coupled"] == [0, 2]
    c = pm.prove_thm_multi(0, np.random.default_rng(0), PRM, ecbf=cancels)
    assert c.verdict == "refuted" and not c.passed


def test_closed_loop_reports_every_obstacles_barrier() -> None:
    """pm2 (``pre`` keeps only part of h): the filter blind to obstacle 1 enters obstacle 1 only.

    Obstacles 0 and 2 stay clear, so only a minimum over every obstacle's h (and every grid point
    of the feasible part) shows the violation; the per-obstacle minima say which one.
    """
    blind = [mcheck.SQUEEZE[0], mcheck.SQUEEZE[2]]

    def filt(p, v, un):  # type: ignore[no-untyped-def]
        return np.asarray(multi_filter(p, v, un, blind, PRM, norm_bound=True).u)

    res = pm.closed_loop_multi(AT_OBSTACLE_1["p"], AT_OBSTACLE_1["v"], AT_OBSTACLE_1["goal"], mcheck.SQUEEZE, PRM,
                               horizon=4.0, filt=filt)
    per = res["min_h_per_obstacle"]
    assert len(per) == 3 and per[0] > 0 and per[2] > 0 and per[1] < -pm.H_TOL
    assert res["t_infeasible"] is None and res["min_h_feasible"] == min(per)


def test_squeeze_states_lie_in_every_second_order_safe_set() -> None:
    """pm3 (``squeeze_states`` drops ``z >= 0``): every start must be in every S2_k (h_k >= 0 and z_k >= 0).

    The theorem's hypothesis is x(0) in the intersection; random states heading +x into the squeeze
    often have z_k < 0 for an obstacle ahead, and only the z filter keeps them out.
    """
    c = np.array([o.center for o in mcheck.SQUEEZE])
    r = np.array([o.radius for o in mcheck.SQUEEZE])
    states = pm.squeeze_states(60, np.random.default_rng(0), mcheck.SQUEEZE, PRM)
    assert len(states) == 60
    for st in states:
        d = np.asarray(st["p"]) - c
        h = (d * d).sum(axis=1) - r * r
        z = 2 * (d @ np.asarray(st["v"])) + PRM.lam * h
        assert (h >= -TOL["multi_boundary_h_abs"]).all() and (z >= 0).all(), st


def test_a_small_closed_loop_violation_is_not_accepted() -> None:
    """pm4 (``H_TOL`` loosened to 1e-2): a filter for obstacles shrunk by 1e-4 dips h_k to ~-1.2e-4.

    From rest on obstacle 1's boundary (h = z = 0, in every S2_k) with the goal behind it, the
    shrunk filter lets the robot sink into the true obstacle 1 towards h_1 = (r - d)^2 - r^2 =
    -1.2e-4 while the true joint problem stays feasible: far above integration error (1e-9),
    far below 1e-2. The row must not prove the theorem for that filter.
    """
    delta = 1e-4
    shrunk = [Obstacle(o.center, o.radius - delta) for o in mcheck.SQUEEZE]
    at_rest = {"p": [-0.6, -0.75], "v": [0.0, 0.0], "goal": [3.0, -0.75]}
    c = pm.prove_thm_multi(0, np.random.default_rng(0), PRM, filt=pm.joint_filter(shrunk, PRM), states=[at_rest])
    bound = (0.6 - delta) ** 2 - 0.6**2  # h_1 can go no lower under the shrunk filter
    assert bound <= c.worst_margin < -1e-5 and c.details["worst_trajectory"]["t_infeasible"] is None
    assert c.verdict == "inconclusive" and c.counterexample is not None
