"""The several-obstacle closed loop (cbfverify.montecarlo.field / .multi, cbfverify montecarlo --scene)."""

from __future__ import annotations

import json
import math

import numpy as np
import pytest

from cbfverify.cli import main
from cbfverify.errors import InvalidArgument, InvalidParameter
from cbfverify.montecarlo import Protocol, TrialSet
from cbfverify.montecarlo.field import check_field_trials, draw_field_trials, field_h, random_field
from cbfverify.montecarlo.multi import (
    FIELD_CAUSES,
    FieldRow,
    attribute_field,
    default_field_rows,
    field_json,
    field_summary_text,
    run_field_rows,
    run_field_study,
)
from cbfverify.multi import Obstacle
from cbfverify.scene import Scene, scene_from_dict

# Two obstacles 0.2 m apart squeeze the robot, a third behind them: the sequential composition
# undoes one projection with the next and collides; the exact filter does not.
SQUEEZE = Scene((Obstacle((0.0, 0.6), 0.5), Obstacle((0.0, -0.6), 0.5), Obstacle((1.5, 0.0), 0.7)))
# Trials 9 and 91 of seed 0 in SQUEEZE (sequential collides), 0 and 1 (it does not).
TRIALS = TrialSet(
    np.array([[-1.3246378810611592, 0.9280247826262431], [-1.1603690503767679, 0.10408899447150066],
              [-4.0, 1.5], [-5.0, -1.8]]),
    np.array([[0.1187666612577356, -0.07555029895246068], [0.1992458050986835, -0.18280961105001403],
              [0.0, 0.0], [0.1, 0.0]]),
    np.array([[4.045518463838444, -0.383281406360362], [6.368810600672172, 0.5542140372802682],
              [4.0, 1.8], [5.0, -1.9]]))
PROT = Protocol(horizon=10.0)


def test_random_field_seeded_and_non_overlapping() -> None:
    a, b, c = random_field(6, 3), random_field(6, 3), random_field(6, 4)
    assert a == b and a != c and len(a) == 6
    for i, o in enumerate(a.obstacles):
        for q in a.obstacles[i + 1:]:
            assert math.hypot(o.center[0] - q.center[0], o.center[1] - q.center[1]) > o.radius + q.radius
    with pytest.raises(InvalidArgument, match="no room"):
        random_field(500, 0)
    with pytest.raises(InvalidArgument, match="k=0"):
        random_field(0, 0)


def test_trials_outside_every_obstacle_and_deterministic() -> None:
    # An obstacle covering half the start box: its draws are rejected, the rest kept in order.
    sc = Scene((Obstacle((-3.5, 0.0), 1.5), Obstacle((5.0, 0.0), 0.5)))
    t1 = draw_field_trials(300, 7, Protocol(), sc)
    t2 = draw_field_trials(300, 7, Protocol(), sc)
    assert np.array_equal(t1.p0, t2.p0) and np.array_equal(t1.goal, t2.goal) and len(t1) == 300
    assert (field_h(t1.p0, sc) > 0).all() and (field_h(t1.goal, sc) > 0).all()
    with pytest.raises(InvalidArgument, match="covered"):
        draw_field_trials(10, 0, Protocol(), Scene((Obstacle((-3.0, 0.0), 6.0),)))


def test_robot_starting_inside_an_obstacle_is_refused() -> None:
    # Item 7: a start inside (or on) an obstacle is an error naming the trial and the obstacle.
    t = TrialSet(np.array([[-4.0, 0.0], [0.0, 0.55]]), np.zeros((2, 2)), np.array([[4.0, 0.0], [4.0, 0.0]]))
    with pytest.raises(InvalidArgument, match=r"trial 1: start \[0.0, 0.55\] lies inside obstacle 0"):
        check_field_trials(t, SQUEEZE)
    with pytest.raises(InvalidArgument, match="trial 1: start"):
        run_field_rows(t, PROT, SQUEEZE)
    on = TrialSet(np.array([[0.0, 0.1]]), np.zeros((1, 2)), np.array([[4.0, 0.0]]))  # exactly on obstacle 0's circle
    with pytest.raises(InvalidArgument, match="obstacle 0"):
        check_field_trials(on, SQUEEZE)
    goal_in = TrialSet(np.array([[-4.0, 0.0]]), np.zeros((1, 2)), np.array([[1.5, 0.0]]))
    with pytest.raises(InvalidArgument, match="trial 0: goal .* obstacle 2"):
        check_field_trials(goal_in, SQUEEZE)


@pytest.mark.parametrize("data, fragment", [
    ({"obstacles": []}, "at least one obstacle"),
    ({"obstacles": [{"center": [0, 0], "radius": 1}, {"center": [0, 0], "radius": 1}]}, "obstacle 1 is identical"),
    ({"obstacles": [{"center": [0, 0], "radius": float("nan")}]}, "obstacle 0 radius"),
    ({"obstacles": [{"center": [0, 0], "radius": -1.0}]}, "obstacle 0 radius"),
])
def test_bad_scenes_are_clear_errors(data: dict, fragment: str) -> None:
    with pytest.raises((InvalidArgument, InvalidParameter), match=fragment):
        scene_from_dict(data)


def test_squeeze_rows_and_every_collision_attributed() -> None:
    exp = run_field_study(TRIALS, PROT, SQUEEZE, source="squeeze")
    r = exp.results
    assert r["sequential"].collided[:2].all() and not r["sequential"].collided[2:].any()
    assert not r["exact"].collided.any() and not r["exact-norm"].collided.any()
    # The naive composition's collisions come with a violated half-plane before them.
    assert (r["sequential"].violated_steps[:2] > 0).all() and (r["exact"].violated_steps == 0).all()
    atts = [a for a in exp.attributions if a.row == "sequential"]
    assert sorted(a.trial for a in atts) == [0, 1]
    assert all(a.primary == "constraint-violated" and a.recheck(PROT) for a in atts)
    n_col = sum(int(r[row.name].collided.sum()) for row in default_field_rows() if row.attribute)
    assert len(exp.attributions) == n_col  # every collision of a CBF row has a cause
    doc = field_json(exp)
    assert doc["rows"]["sequential"]["collisions"]["count"] == 2
    assert doc["rows"]["sequential"]["hits_per_obstacle"] == [1, 1, 0] or sum(
        doc["rows"]["sequential"]["hits_per_obstacle"]) == 2
    assert set(doc["attribution"]["sequential"]) == set(FIELD_CAUSES)
    json.dumps(doc, allow_nan=False)
    text = field_summary_text(exp)
    assert "sequential" in text and "constraint-violated 2" in text


def test_the_field_attribution_locates_the_first_collision_and_its_obstacle() -> None:
    """``_first_inside`` is the first arc (intersample) or sample (sample) inside some obstacle, and which.

    Mutant caught: the field attribution's first collision step off by one (``k = int(neg[0]) + 1``
    in ``montecarlo.multi._first_inside``) passed every test: none pinned the step, only the causes
    derived from the counts of events before it (safeguard, infeasible, violated). A synthetic
    straight run (u = 0) along y = 0.9: the chord of the unit obstacle at the origin (half-length
    sqrt(1 - 0.81) = 0.436) is crossed between samples 2 and 3 (x = -/+0.446, both outside), and
    sample 6 lies inside the second obstacle (x = 3.12, centre (3, 0.9)), whose circle the arc of
    step 5 enters.
    """
    from cbfverify.montecarlo.multi import FieldTrajectory, _first_inside

    scene = Scene((Obstacle((0.0, 0.0), 1.0), Obstacle((3.0, 0.9), 0.5)))
    sample, inter = Protocol(horizon=0.1), Protocol(horizon=0.1, collision="intersample")
    n, dt = sample.n_steps, sample.dt
    step = 2 * math.sqrt(1 - 0.9**2) + 0.02
    j = np.arange(n + 1, dtype=np.float64)
    p = np.stack([-step / 2 + (j - 2) * step, np.full(n + 1, 0.9)], axis=1)
    zero = np.zeros((n, 2))
    tr = FieldTrajectory(t=j * dt, p=p, v=np.tile([step / dt, 0.0], (n + 1, 1)), h=field_h(p, scene), u=zero,
                         u_nom=zero.copy(), u_pre_clip=zero.copy(), infeasible=np.zeros(n, bool),
                         violated=np.zeros((n, 2), bool))
    assert (tr.h[:, 0] > 0).all() and np.flatnonzero(tr.h[:, 1] < 0)[0] == 6
    assert _first_inside(tr, inter, scene) == (2, 0)
    assert _first_inside(tr, sample, scene) == (6, 1)


def test_infeasibility_events_and_fallback() -> None:
    # Head-on at |v| = |d| = 5 towards an obstacle of radius 0.5: b = lam^2 (|d|^2 + r^2) = 25.25 >
    # U_max ||A|| = 20, so the joint problem (17) is empty (test (18)); exact-norm reports the
    # event and applies its fallback, while the half-planes alone stay feasible.
    t = TrialSet(np.array([[-5.0, 0.0]]), np.array([[5.0, 0.0]]), np.array([[4.0, 3.0]]))
    sc = Scene((Obstacle((0.0, 0.0), 0.5), Obstacle((0.0, 3.0), 0.5)))
    res = run_field_rows(t, Protocol(horizon=0.2), sc)
    assert res["exact-norm"].infeasible_steps[0] > 0
    assert res["nominal"].infeasible_steps[0] == 0 and res["exact"].infeasible_steps[0] == 0


def test_attribution_discretization_vs_integrator_classification() -> None:
    from cbfverify.montecarlo.multi import _classify_field

    base = {"z0_negative": False, "safeguard_steps": 0, "infeasible_steps": 0, "violated_steps": 0,
            "clipped_steps": 0, "zoh_collided": True}
    assert _classify_field(base, PROT)[0] == "discretization"
    assert _classify_field({**base, "zoh_collided": False}, PROT)[0] == "integrator"
    assert _classify_field({**base, "z0_negative": True, "infeasible_steps": 3}, PROT) == (
        "outside-second-order-set", ("outside-second-order-set", "infeasible"))
    assert _classify_field({**base, "clipped_steps": 2}, PROT.replace(clip=True))[0] == "norm-bound"


def test_custom_row_and_duplicate_names() -> None:
    rows = [FieldRow("nominal", default_field_rows()[0].fn, attribute=False)]
    res = run_field_rows(TRIALS.subset([2]), Protocol(horizon=0.5), SQUEEZE, rows)
    assert list(res) == ["nominal"]
    with pytest.raises(InvalidArgument, match="distinct"):
        run_field_rows(TRIALS, PROT, SQUEEZE, rows * 2)
    assert attribute_field(TRIALS, PROT, SQUEEZE, default_field_rows()[1], []) == []


def test_cli_scene_and_random_obstacles(tmp_path) -> None:  # type: ignore[no-untyped-def]
    scene = tmp_path / "s.json"
    scene.write_text(json.dumps(SQUEEZE.to_dict()))
    out = tmp_path / "o.json"
    rc = main(["montecarlo", "--scene", str(scene), "--trials", "3", "--horizon", "0.5", "--no-progress",
               "--json", str(out), "--csv", str(tmp_path / "o.csv"), "--figures", str(tmp_path / "f")])
    assert rc == 0
    doc = json.loads(out.read_text())
    assert doc["trials"] == 3 and set(doc["rows"]) == {"nominal", "sequential", "exact", "exact-norm"}
    assert (tmp_path / "f" / "field_trajectories.png").exists() and (tmp_path / "f" / "field_trajectories.npz").exists()
    assert main(["montecarlo", "--random-obstacles", "3", "--trials", "2", "--horizon", "0.3", "--no-progress"]) == 0
    out2 = tmp_path / "sd.json"
    assert main(["montecarlo", "--scene", str(scene), "--sampled-data", "--trials", "3", "--horizon", "0.5",
                 "--no-progress", "--json", str(out2)]) == 0
    doc2 = json.loads(out2.read_text())
    assert "sampled-data" in doc2["rows"]
    assert doc2["functions"]["sampled-data"] == ("partial(cbfverify.montecarlo.multi._row_sampled_data, dt=0.01, "
                                                 "method='one-step')")
    # --sampled-data-method chooses the several-obstacle row's margin method too
    assert main(["montecarlo", "--scene", str(scene), "--sampled-data", "--sampled-data-method", "exact", "--trials",
                 "3", "--horizon", "0.5", "--no-progress", "--json", str(out2)]) == 0
    assert "method='exact'" in json.loads(out2.read_text())["functions"]["sampled-data"]
    empty = tmp_path / "e.json"
    empty.write_text('{"obstacles": []}')
    assert main(["montecarlo", "--scene", str(empty), "--trials", "2", "--no-progress"]) == 2


def test_overlapping_obstacles_run() -> None:
    # Overlapping obstacles are allowed (the unsafe set is their union; each brings its half-plane).
    sc = Scene((Obstacle((0.0, 0.0), 0.8), Obstacle((0.5, 0.3), 0.8)))
    t = TrialSet(np.array([[-3.0, 0.2]]), np.array([[0.5, 0.0]]), np.array([[4.0, 0.0]]))
    res = run_field_rows(t, Protocol(horizon=0.5), sc)
    assert not any(r.collided[0] for r in res.values() if r.name != "nominal")


# ---- the study in chunks (issue 19): per-chunk draws, identical on every scheduler, resumable ----

# Fast starts (|v| up to 2.5 m/s) into the squeeze: some start outside S2, so the CBF rows collide
# and the attribution runs inside the chunks; 40 trials in chunks of 16 (the last one short).
FAST = Protocol(horizon=2.0, velocity_box=((1.0, 2.5), (-0.5, 0.5)))


def _chunked(executor=None, *, seed: int = 1, chunk_size: int = 16, scene: Scene | None = None):  # type: ignore[no-untyped-def]
    from cbfverify.montecarlo.multi import run_field_montecarlo

    return run_field_montecarlo(40, seed, FAST, scene or load_scene_squeeze(), rows=default_field_rows()[:2],
                                executor=executor, chunk_size=chunk_size)


def load_scene_squeeze() -> Scene:
    from cbfverify.scene import load_scene

    return load_scene("docs/scenes/squeeze.json")


def _doc(exp) -> dict:  # type: ignore[no-untyped-def]
    d = field_json(exp)
    d.pop("seconds")
    return d


def test_chunked_study_draws_per_chunk_and_equals_the_unchunked_study_on_the_same_trials(tmp_path) -> None:  # type: ignore[no-untyped-def]
    from cbfverify import chunks
    from cbfverify.montecarlo.field import draw_chunked_field_trials, draw_field_block

    sc = load_scene_squeeze()
    exp = _chunked()
    # the trials are the concatenation of the blocks each chunk drew itself, block b from its own seed
    trials = draw_chunked_field_trials(40, 1, FAST, sc, chunk_size=16)
    assert np.array_equal(exp.trials.p0, trials.p0) and np.array_equal(exp.trials.goal, trials.goal)
    b1 = draw_field_block(1, 16, 1, FAST, sc)
    assert np.array_equal(trials.v0[16:32], b1.v0) and not np.array_equal(trials.v0[:16], b1.v0)
    # every trial is simulated on its own: the chunked study is the unchunked one on those trials
    whole = run_field_study(trials, FAST, sc, rows=default_field_rows()[:2])
    assert _doc(exp) == _doc(whole)
    assert [(a.trial, a.row, a.primary, a.facts) for a in exp.attributions] == \
        [(a.trial, a.row, a.primary, a.facts) for a in whole.attributions]
    n_seq = int(exp.results["sequential"].collided.sum())
    assert n_seq > 0 and len(exp.attributions) == n_seq  # the comparison covers attributed collisions
    assert all(a.recheck(FAST) for a in exp.attributions)
    # resumable: a second run reuses every chunk and reports the same; another seed draws other trials
    ck = chunks.Checkpoint(tmp_path / "ck")
    first = _chunked(chunks.InProcessExecutor(checkpoint=ck))
    again = chunks.InProcessExecutor(checkpoint=ck)
    second = _chunked(again)
    assert _doc(first) == _doc(second) == _doc(exp)
    assert ck.reused == {"montecarlo-field": (6, 6)}
    assert not np.array_equal(_chunked(seed=2).trials.p0, exp.trials.p0)


def test_a_field_checkpoint_of_another_run_is_refused(tmp_path) -> None:  # type: ignore[no-untyped-def]
    from cbfverify import chunks
    from cbfverify.errors import CheckpointError

    ck = chunks.Checkpoint(tmp_path / "ck")
    _chunked(chunks.InProcessExecutor(checkpoint=ck))
    for kw, field in (({"seed": 2}, "with seed 1; this run's seed is 2"), ({"chunk_size": 20}, "param:chunk"),
                      ({"scene": SQUEEZE}, "param:scene")):
        with pytest.raises(CheckpointError, match="another run") as err:
            _chunked(chunks.InProcessExecutor(checkpoint=ck), **kw)
        assert field in str(err.value) and "another run" in str(err.value)
    # a checkpoint written when the trials were drawn otherwise (an older key) is refused, not mixed in
    kfile = tmp_path / "ck" / "montecarlo-field" / "key.json"
    stored = json.loads(kfile.read_text())
    stored["key"]["param:draw"] = "draw_field_trials(n, seed) in the client"
    stored["sha256"] = "0" * 64
    kfile.write_text(json.dumps(stored))
    with pytest.raises(CheckpointError, match="param:draw"):
        _chunked(chunks.InProcessExecutor(checkpoint=ck))


def test_chunked_study_identical_on_a_local_cluster_and_through_the_cli(tmp_path) -> None:  # type: ignore[no-untyped-def]
    pytest.importorskip("distributed", reason="the dask extra (pip install -e '.[dask]') is not installed")
    from cbfverify import chunks

    with chunks.make_executor("dask-local", 2) as local:
        assert _doc(_chunked(local)) == _doc(_chunked())
    scene = tmp_path / "s.json"
    scene.write_text(json.dumps(SQUEEZE.to_dict()))
    base = ["montecarlo", "--scene", str(scene), "--trials", "30", "--horizon", "1.0", "--no-progress",
            "--sampled-data"]
    assert main([*base, "--json", str(tmp_path / "a.json")]) == 0
    assert main([*base, "--scheduler", "dask-local", "--workers", "2", "--checkpoint", str(tmp_path / "ck"),
                 "--json", str(tmp_path / "b.json")]) == 0
    assert main([*base, "--checkpoint", str(tmp_path / "ck"), "--json", str(tmp_path / "c.json")]) == 0
    a, b, c = (json.loads((tmp_path / f).read_text()) for f in ("a.json", "b.json", "c.json"))
    for d in (a, b, c):
        d.pop("seconds")
    assert a == b == c and set(a["rows"]) == {"nominal", "sequential", "exact", "exact-norm", "sampled-data"}
    # another seed in the same checkpoint: refused, exit status 2
    assert main([*base, "--seed", "5", "--checkpoint", str(tmp_path / "ck")]) == 2


# ---- figures of every row, skipped attribution, options that do not apply to a field ----


def test_plot_field_draws_every_row_that_ran(tmp_path) -> None:  # type: ignore[no-untyped-def]
    import dataclasses

    from cbfverify.montecarlo.figures import plot_field
    from cbfverify.montecarlo.multi import sampled_data_field_row

    rows = (*default_field_rows(), sampled_data_field_row(0.01))
    exp = run_field_study(TRIALS.subset([2, 3]), Protocol(horizon=0.3), SQUEEZE, rows=rows, attribution=False)
    assert [r.name for r in exp.rows] == list(exp.results)
    plot_field(exp, tmp_path / "f", trajectories=2)
    with np.load(tmp_path / "f" / "field_trajectories.npz") as data:
        drawn = {k.removeprefix("p_") for k in data.files if k.startswith("p_")}
    assert drawn == set(exp.results) and "sampled-data" in drawn  # one panel per row, not the default four
    # assembled without its rows: a row it cannot re-simulate is an error, not a missing panel
    bare = dataclasses.replace(exp, rows=())
    with pytest.raises(InvalidArgument, match="sampled-data"):
        plot_field(bare, tmp_path / "g", trajectories=1)
    assert plot_field(bare, tmp_path / "g", trajectories=1, rows=rows)[-1].name == "field_trajectories.npz"


def test_skipped_field_attribution_is_null_not_zero_counts() -> None:
    from cbfverify.montecarlo.multi import run_field_montecarlo

    exp = run_field_montecarlo(40, 1, FAST, load_scene_squeeze(), rows=default_field_rows()[:2], attribution=False,
                               chunk_size=16)
    assert exp.results["sequential"].collided.any() and not exp.attributed
    doc = field_json(exp)
    assert doc["attribution"] is None and doc["attribution_examples"] is None
    assert "causes: not attributed" in field_summary_text(exp)


@pytest.mark.parametrize("option", [["--readings", "full"], ["--readings", "none"], ["--obstacle-center", "1", "2"],
                                    ["--obstacle-radius", "0.5"]])
@pytest.mark.parametrize("field", [["--scene", "docs/scenes/squeeze.json"], ["--random-obstacles", "3"]])
def test_table_ii_only_options_refused_with_a_field(option: list[str], field: list[str], tmp_path,  # type: ignore[no-untyped-def]
                                                    capsys) -> None:
    out = tmp_path / "o.json"
    assert main(["montecarlo", *field, *option, "--trials", "2", "--no-progress", "--json", str(out)]) == 2
    err = capsys.readouterr().err
    assert f"{option[0]} " in err and f"not used with {field[0]}" in err and not out.exists()


def test_cli_field_every_row_in_the_figure_and_no_attribution(tmp_path) -> None:  # type: ignore[no-untyped-def]
    out, figs = tmp_path / "o.json", tmp_path / "f"
    # the defaults given explicitly are accepted: only a value the field would ignore is refused
    rc = main(["montecarlo", "--scene", "docs/scenes/squeeze.json", "--sampled-data", "--no-attribution",
               "--readings", "one", "--obstacle-radius", "1", "--obstacle-center", "0", "0", "--trials", "2",
               "--horizon", "0.3", "--no-progress", "--json", str(out), "--figures", str(figs)])
    assert rc == 0
    doc = json.loads(out.read_text())
    assert doc["attribution"] is None
    # Table II's single obstacle is not recorded as if it were part of the scene's study
    assert "obstacle_center" not in doc["protocol"] and "obstacle_radius" not in doc["protocol"]
    with np.load(figs / "field_trajectories.npz") as data:
        assert {f"p_{r}" for r in doc["rows"]} <= set(data.files) and "p_sampled-data" in data.files


def test_the_field_figure_frames_the_trajectories_not_a_huge_obstacle() -> None:
    # A wall modelled as a disk of radius ~1e6 m set the axes to +-1e6 m (matplotlib autoscales to
    # a whole Circle patch) and hid every trajectory; it is now clipped to the trajectories' box.
    from cbfverify.montecarlo.figures import _field_extent
    from cbfverify.scene import scene_from_dict

    paths = {"exact": np.array([[[0.0, 0.0], [4.0, 1.0]]])}
    p0, goal = np.array([[0.0, 0.0]]), np.array([[4.0, 1.0]])
    scene = scene_from_dict({"obstacles": [{"center": [2.0, -1.0], "radius": 0.5},
                                           {"center": [0.0, 1e6], "radius": 999_990.0}]})
    x0, x1, y0, y1 = _field_extent(paths, p0, goal, scene)
    assert -0.3 < x0 < 0 and 4 < x1 < 4.3 and -1.8 < y0 < -1.5 and 1 < y1 < 1.3  # the small disk included


def test_a_velocity_below_the_domain_reaches_the_filters_as_zero() -> None:
    # A parked robot's velocity decays geometrically; montecarlo --scene --horizon 1500 reached
    # components below 1e-60 and ended with cbfverify.multi's domain error about one state.
    from cbfverify.montecarlo.multi import V_FLOOR, default_field_rows, field_trajectory
    from cbfverify.multi import in_range

    scene = scene_from_dict({"obstacles": [{"center": [0.0, 0.0], "radius": 1.0},
                                           {"center": [2.5, 1.0], "radius": 0.5}]})
    obs = scene.obstacles
    p = np.array([[-3.0, 0.3]])
    # V_FLOOR is the lower edge of the domain: the smallest accepted nonzero magnitude.
    assert in_range(p, np.array([[V_FLOOR, 0.0]]), obs).all()
    assert not in_range(p, np.array([[np.nextafter(V_FLOOR, 0.0), 0.0]]), obs).any()
    prot = Protocol(horizon=0.05)
    for row in default_field_rows():
        tr = field_trajectory((-3.0, 0.3), (1e-61, -3e-70), (4.0, -0.5), prot, scene, row)
        assert np.isfinite(tr.u).all(), row.name


@pytest.mark.parametrize(("args", "named"), [
    (["--lam", "1e100"], "lam=1e+100 is outside [1e-60, 1e+60]"),
    (["--lam", "1e-70"], "lam=1e-70 is outside"),
    (["--u-max", "1e70"], "u_max=1e+70 is outside"),
    (["--lam", "1e40"], "obstacle 0 (center"),  # the magnitude bound, with the obstacle named
    (["--kp", "1e300"], "kp=1e+300"),
])
def test_the_field_study_refuses_parameters_beyond_its_range_up_front(args, named, capsys) -> None:  # type: ignore[no-untyped-def]
    # Before any work, one line naming the argument (the filters raised from inside the run,
    # naming an internal state, or a coefficient overflow, before).
    with __import__("warnings").catch_warnings():
        __import__("warnings").simplefilter("error", RuntimeWarning)
        assert main(["montecarlo", "--random-obstacles", "3", "--trials", "2", "--horizon", "0.3", "--no-progress",
                     *args]) == 2
    err = capsys.readouterr().err
    assert named in err and len(err.strip().splitlines()) == 1, err
    with pytest.raises(InvalidArgument, match="outside"):
        run_field_study(draw_field_trials(2, 0, Protocol(horizon=0.3), SQUEEZE),
                        Protocol(horizon=0.3, params=__import__("cbfverify").FilterParams(lam=1e100)), SQUEEZE)


def test_a_collision_is_blamed_on_the_hit_obstacles_start_not_anothers() -> None:
    # A review: in a scene of 20 overlapping obstacles (seed 4, trial 8) the sequential row hits
    # obstacle 7, which starts inside its S2 (z_7(0) = 1.75), after violating its half-plane on 171
    # steps; only obstacle 2 starts outside its S2, and the collision was filed under
    # outside-second-order-set ("z_k(0) < 0 for some k"). Obstacle k's invariance uses no other
    # obstacle's data: the cause is now the hit obstacle's.
    from pathlib import Path

    scene = scene_from_dict(json.loads((Path(__file__).parent / "scene_20_overlapping.json").read_text()))
    trial = TrialSet(np.array([[-1.3891032348152503, 0.6486473905800114]]),
                     np.array([[-0.2575381150536369, -0.4555923798246303]]),
                     np.array([[4.602376420138682, 1.0259135265209913]]))
    row = next(r for r in default_field_rows() if r.name == "sequential")
    (att,) = attribute_field(trial, Protocol(), scene, row, [0])
    z0 = att.facts["z0"]
    assert att.facts["hit"] == 7 and z0[7] > 0 and any(z < 0 for z in z0), att.facts
    assert not att.facts["z0_negative"] and att.primary == "constraint-violated", (att.primary, att.causes)
    assert att.facts["violated_steps"] > 0 and att.recheck(Protocol())


# ---- the attribution's window and obstacle, the sampled-data row's events (a fourth mutation audit) ----

def _synthetic_collision(violated: np.ndarray):  # type: ignore[no-untyped-def]
    """A straight run (u = 0) along y = 0 into obstacle 0 (unit disk at the origin), first inside at sample 6.

    Obstacle 1 (radius 0.3 at (0, 3)) is never approached. Samples x_j = -1.5 + 0.1 j: x_5 = -1.0 is on
    the circle (h = 0, not inside), x_6 = -0.9 is inside (h = -0.19). ``violated`` (10, 2) is the
    trajectory's per-step, per-obstacle violation record; everything else holds (feasible, no
    clipping, no safeguard: ||A_0||^2 = 4 |p|^2 >= 4 * 0.81).
    """
    from cbfverify.montecarlo.multi import FieldTrajectory

    scene = Scene((Obstacle((0.0, 0.0), 1.0), Obstacle((0.0, 3.0), 0.3)))
    prot = Protocol(horizon=0.1)
    n, dt = prot.n_steps, prot.dt
    j = np.arange(n + 1, dtype=np.float64)
    p = np.stack([-1.5 + 0.1 * j, np.zeros(n + 1)], axis=1)
    zero = np.zeros((n, 2))
    tr = FieldTrajectory(t=j * dt, p=p, v=np.tile([0.1 / dt, 0.0], (n + 1, 1)), h=field_h(p, scene), u=zero,
                         u_nom=zero.copy(), u_pre_clip=zero.copy(), infeasible=np.zeros(n, bool),
                         violated=np.asarray(violated, dtype=bool))
    assert np.flatnonzero(tr.h.min(axis=1) < 0)[0] == 6 and (tr.h[:, 1] > 0).all()
    # the recorded start: at rest outside both obstacles, so z_k(0) = lam h_k(0) > 0 for both
    trial = TrialSet(p[:1].copy(), np.zeros((1, 2)), np.array([[4.0, 0.0]]))
    return scene, prot, trial, tr


def _attribute_synthetic(monkeypatch: pytest.MonkeyPatch, violated: np.ndarray):  # type: ignore[no-untyped-def]
    from cbfverify.montecarlo import multi

    scene, prot, trial, tr = _synthetic_collision(violated)
    # the reading's run and its zero-order-hold rerun both return the synthetic trajectory
    monkeypatch.setattr(multi, "field_trajectory", lambda *args, **kwargs: tr)
    row = next(r for r in default_field_rows() if r.name == "exact")
    (att,) = attribute_field(trial, prot, scene, row, [0])
    assert att.facts["first_sample_inside"] == 6 and att.facts["hit"] == 0 and not att.facts["z0_negative"]
    assert att.facts["safeguard_steps"] == 0 and att.facts["infeasible_steps"] == 0 and att.recheck(prot)
    return att


def test_the_attribution_counts_the_violations_of_the_obstacle_hit_only(monkeypatch: pytest.MonkeyPatch) -> None:
    """Another obstacle's violated half-plane is not a cause of a collision with obstacle 0.

    Mutant caught (mf5): the attribution's violation count over *any* obstacle
    (``tr.violated[:upto].any(axis=1)`` for ``tr.violated[:upto, hit]`` in ``attribute_field``)
    passed every test: in the tests' runs the hit obstacle's half-plane was violated whenever another
    was. Here obstacle 1's is violated at steps 1-3, before the collision with obstacle 0 at sample 6,
    and obstacle 0's never: no hypothesis of obstacle 0's invariance fails, so the collision is the
    sampled-data gap (the synthetic zero-order-hold rerun collides too), not ``constraint-violated``.
    """
    viol = np.zeros((10, 2), bool)
    viol[1:4, 1] = True
    att = _attribute_synthetic(monkeypatch, viol)
    assert att.facts["violated_steps"] == 0, att.facts
    assert att.primary == "discretization" and att.causes == ("discretization",), (att.primary, att.causes)


def test_the_attribution_window_ends_before_the_collision_step(monkeypatch: pytest.MonkeyPatch) -> None:
    """Events at the first sample inside, or after it, are not causes of the collision.

    Mutant caught (mf6): the window ``upto = k + 1`` (for ``upto = k``) in ``attribute_field``,
    which counts the command applied at the collision sample k itself, passed every test. Obstacle
    0's half-plane is violated exactly at step 6 (the first sample inside) and at step 8, never
    before: the command at sample 6 is applied once the robot is already inside, so it cannot have
    caused the entry; with the window closed at k the collision is ``discretization``.
    """
    viol = np.zeros((10, 2), bool)
    viol[[6, 8], 0] = True
    att = _attribute_synthetic(monkeypatch, viol)
    assert att.facts["violated_steps"] == 0, att.facts
    assert att.primary == "discretization", (att.primary, att.causes)
    # control: the same violation one step earlier, at step 5 (x = -1.0, on the circle), is counted
    viol[5, 0] = True
    att = _attribute_synthetic(monkeypatch, viol)
    assert att.facts["violated_steps"] == 1 and att.primary == "constraint-violated", att.facts


def test_the_sampled_data_row_records_its_infeasibility_events() -> None:
    """Head-on at 5 m/s into a small obstacle: the tightened joint problem is empty, the row says so.

    Mutant caught (mf9): the sampled-data row's infeasibility flag always False (``_row_sampled_data``
    returning ``np.zeros(len(p), bool)`` for ``~multi_sampled_data_feasible(...)``) passed every
    test: no test ran the row where its problem is empty. At p = (-5, 0), v = (5, 0) towards a disk
    of radius 0.5 at the origin, b = lam^2 (|d|^2 + r^2) = 25.25 > U_max ||A|| = 20 already for the
    untightened joint problem (17) (test_infeasibility_events_and_fallback), so the tightened one is
    empty too at step 0; the row's per-step flag is exactly ~multi_sampled_data_feasible at each
    sample of its own trajectory, and the per-trial count is their number.
    """
    from cbfverify.montecarlo.multi import field_trajectory, sampled_data_field_row
    from cbfverify.sampled_data import multi_sampled_data_feasible

    t = TrialSet(np.array([[-5.0, 0.0]]), np.array([[5.0, 0.0]]), np.array([[4.0, 3.0]]))
    sc = Scene((Obstacle((0.0, 0.0), 0.5), Obstacle((0.0, 3.0), 0.5)))
    prot = Protocol(horizon=0.2)
    row = sampled_data_field_row(prot.dt)
    assert not multi_sampled_data_feasible(t.p0, t.v0, sc.obstacles, prot.params, dt=prot.dt)[0]
    res = run_field_rows(t, prot, sc, [row])["sampled-data"]
    tr = field_trajectory(t.p0[0], t.v0[0], t.goal[0], prot, sc, row)
    expect = ~multi_sampled_data_feasible(tr.p[:-1], tr.v[:-1], sc.obstacles, prot.params, dt=prot.dt)
    assert tr.infeasible[0] and np.array_equal(tr.infeasible, expect)
    assert res.infeasible_steps[0] == int(expect.sum()) > 0
    assert res.summary()["infeasible_trials"]["count"] == 1
