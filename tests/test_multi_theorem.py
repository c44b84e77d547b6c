"""The several-obstacle theorem (proofs/multi.py), the multi-squeeze row and the field maps (item 3-4 of issue 18)."""

from __future__ import annotations

import json

import numpy as np
import pytest
from cbfverify.proofs import multi as pm

from cbfverify.checks import multi as mcheck
from cbfverify.cli import main
from cbfverify.feasibility import is_feasible
from cbfverify.field_maps import FIELD_LAYERS, FieldMapSpec, compute_field_map, render_field_map
from cbfverify.multi import Obstacle, multi_filter
from cbfverify.params import FilterParams
from cbfverify.scene import Scene
from cbfverify.verify import CheckContext, registered_checks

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
    # The naive port violates a constraint near two obstacles at a moderate speed.
    slow = compute_field_map(Scene(mcheck.SQUEEZE), FieldMapSpec(resolution=150, velocity=(1.0, 0.0)))
    assert slow.layers["naive_violates"].any()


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
