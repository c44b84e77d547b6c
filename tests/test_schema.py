"""Every JSON file a command writes validates against its schema in docs/schema/ (and a broken one does not)."""

from __future__ import annotations

import copy
import json
from pathlib import Path
from typing import Any

import jsonschema
import numpy as np
import pytest

from cbfverify import verify
from cbfverify.cli import main

ROOT = Path(__file__).resolve().parents[1]
SCHEMAS = ROOT / "docs" / "schema"
NAMES = ("verify", "montecarlo", "bench", "check", "intersample", "map", "scene", "sweep", "certify-log")
# A written file -> its schema, where the two names differ. montecarlo and bench write two documents each:
# the single-obstacle one (Table II, Fig. 4) and the several-obstacle one (--scene / --random-obstacles,
# bench --obstacles); each schema is the oneOf of the two ($defs/single_obstacle, $defs/several_obstacles).
SCHEMA_OF = {"check-fail": "check", "montecarlo-scene": "montecarlo", "montecarlo-random": "montecarlo",
             "montecarlo-no-attribution": "montecarlo", "bench-obstacles": "bench"}
# The written files of the two-document schemas -> the document ($defs entry) each is.
DOCUMENT_OF = {"montecarlo": "single_obstacle", "montecarlo-scene": "several_obstacles",
               "montecarlo-random": "several_obstacles", "montecarlo-no-attribution": "several_obstacles",
               "bench": "single_obstacle", "bench-obstacles": "several_obstacles"}


def validator(name: str) -> jsonschema.Draft202012Validator:
    schema = json.loads((SCHEMAS / f"{name}.schema.json").read_text())
    jsonschema.Draft202012Validator.check_schema(schema)
    return jsonschema.Draft202012Validator(schema)


def _explain(e: jsonschema.ValidationError) -> list[str]:
    """The error's lines; for a oneOf ("not valid under any of the given schemas"), the closest document's errors."""
    if not e.context:
        return [f"{list(e.absolute_path)}: {e.message[:300]}"]
    branches: dict[Any, list[jsonschema.ValidationError]] = {}
    for sub in e.context:  # each branch's errors, by the branch's index in oneOf
        branches.setdefault(sub.relative_schema_path[0], []).append(sub)
    closest = min(branches.values(), key=len)
    return [line for sub in closest for line in _explain(sub)]


def assert_valid(name: str, doc: Any) -> None:
    errors = sorted(validator(name).iter_errors(doc), key=lambda e: list(e.path))
    assert not errors, "\n".join([line for e in errors for line in _explain(e)][:5])


@pytest.mark.parametrize("name", NAMES)
def test_schemas_are_valid_draft_2020_12(name: str) -> None:
    validator(name)


@pytest.fixture(scope="module")
def written(tmp_path_factory: pytest.TempPathFactory) -> dict[str, Any]:
    """Run every command that writes JSON once, into a temporary folder; the parsed files."""
    d = tmp_path_factory.mktemp("outputs")
    (d / "schema_target_filter.py").write_text(
        "from cbfverify import FilterParams, safety_filter\n"
        "P = FilterParams()\n"
        "def good(p, v, u):\n    return safety_filter(p, v, u, P)\n"
        "def bad(p, v, u):\n    return safety_filter(p, v, u, P) * 1.01\n")
    runs = {
        "verify": ["verify", "--quick", "--check", "sat-bound", "--check", "proofs-cost", "--no-progress",
                   "--json", str(d / "verify.json")],
        "montecarlo": ["montecarlo", "--trials", "60", "--readings", "none", "--no-progress",
                       "--json", str(d / "montecarlo.json")],
        "bench": ["bench", "--methods", "closed-form-python", "closed-form-numpy", "--calls", "20", "--batches", "3",
                  "--min-seconds", "0", "--no-progress", "--json", str(d / "bench.json")],
        "intersample": ["intersample", "--p", "-1.2", "0.1", "--v", "1", "0", "--u", "-0.5", "0.3", "--dt", "0.2",
                        "--json", str(d / "intersample.json")],
        "check": ["check", "schema_target_filter:good", "--states", "1300", "--json", str(d / "check.json")],
        "check-fail": ["check", "schema_target_filter:bad", "--states", "1300", "--json", str(d / "check-fail.json")],
        "map": ["feasibility-map", "--resolution", "9", "--no-svg", "--out", str(d / "maps")],
        "sweep": ["sweep", "--lam", "1", "2", "--trials", "20", "--states", "400", "--no-progress",
                  "--out", str(d / "sweep")],
        "certify-log": ["certify-log", str(d / "log.csv"), "--json", str(d / "certify-log.json")],
        # the several-obstacle documents, at tiny sizes
        "montecarlo-scene": ["montecarlo", "--scene", str(ROOT / "docs" / "scenes" / "squeeze.json"), "--trials", "20",
                             "--horizon", "1.0", "--no-progress", "--json", str(d / "montecarlo-scene.json")],
        "montecarlo-random": ["montecarlo", "--random-obstacles", "2", "--trials", "20", "--horizon", "1.0",
                              "--sampled-data", "--no-progress", "--json", str(d / "montecarlo-random.json")],
        "montecarlo-no-attribution": ["montecarlo", "--random-obstacles", "2", "--trials", "20", "--horizon", "1.0",
                                      "--no-attribution", "--no-progress",
                                      "--json", str(d / "montecarlo-no-attribution.json")],
        # ~2 s once the numba cache is warm (the kernels' first compilation, shared with every multi_filter
        # caller, is most of a cold run)
        "bench-obstacles": ["bench", "--obstacles", "2", "--quick", "--no-progress",
                            "--json", str(d / "bench-obstacles.json")],
    }
    # A two-interval log, the first interval the Remark IV.2 gap (unsafe between safe samples).
    (d / "log.csv").write_text(
        "t,px,py,vx,vy,ux,uy\n0.0,-0.20026056449010027,0.9797426735180712,1.334608197535528,0.27279549848645807,"
        "0.36954646925823836,-1.818427316212288\n0.01,-0.18687602,0.98000,1.338,0.2546,0.0,0.0\n"
        "0.02,-0.17349,0.98255,1.338,0.2546,0.0,0.0\n")
    mp = pytest.MonkeyPatch()
    mp.chdir(d)
    mp.syspath_prepend(str(d))
    try:
        status = {name: main(argv) for name, argv in runs.items()}
    finally:
        mp.undo()
    assert status["verify"] == 0 and status["check"] == 0 and status["check-fail"] == 1 and status["map"] == 0
    assert status["sweep"] == 0 and status["certify-log"] == 1  # the log's first interval is unsafe
    assert all(status[name] == 0 for name in ("montecarlo-scene", "montecarlo-random", "montecarlo-no-attribution",
                                              "bench-obstacles"))
    out = {name: json.loads((d / f"{name}.json").read_text()) for name in runs if name not in ("map", "sweep")}
    out["sweep"] = json.loads((d / "sweep" / "sweep.json").read_text())
    with np.load(d / "maps" / "map_position.npz") as data:
        out["map"] = json.loads(str(data["spec"]))
    return out


@pytest.mark.parametrize("name", ["verify", "montecarlo", "bench", "intersample", "check", "check-fail", "map", "sweep",
                                  "certify-log", "montecarlo-scene", "montecarlo-random", "montecarlo-no-attribution",
                                  "bench-obstacles"])
def test_written_file_validates(written: dict[str, Any], name: str) -> None:
    assert_valid(SCHEMA_OF.get(name, name), written[name])


@pytest.mark.parametrize("name", list(DOCUMENT_OF))
def test_written_file_is_exactly_its_own_document(written: dict[str, Any], name: str) -> None:
    # oneOf: the document the file is validates it, the other one does not (their required keys differ).
    schema = json.loads((SCHEMAS / f"{SCHEMA_OF.get(name, name)}.schema.json").read_text())
    assert schema["oneOf"] == [{"$ref": "#/$defs/single_obstacle"}, {"$ref": "#/$defs/several_obstacles"}]
    fits = {doc for doc in ("single_obstacle", "several_obstacles")
            if jsonschema.Draft202012Validator({**schema, "oneOf": [{"$ref": f"#/$defs/{doc}"}]}).is_valid(
                written[name])}
    assert fits == {DOCUMENT_OF[name]}


def test_several_obstacle_documents_hold_what_the_schema_describes(written: dict[str, Any]) -> None:
    scene, rnd, skipped = (written[f"montecarlo-{k}"] for k in ("scene", "random", "no-attribution"))
    assert len(scene["scene"]["obstacles"]) == 3 and len(rnd["scene"]["obstacles"]) == 2
    assert list(rnd["rows"]) == ["nominal", "sequential", "exact", "exact-norm", "sampled-data"]
    assert rnd["functions"]["sampled-data"].startswith("partial(")
    assert all(len(r["hits_per_obstacle"]) == 2 for r in rnd["rows"].values())
    assert "obstacle_center" not in scene["protocol"] and "obstacle_radius" not in scene["protocol"]
    assert isinstance(scene["attribution"], dict) and isinstance(scene["attribution_examples"], dict)
    assert skipped["attribution"] is None and skipped["attribution_examples"] is None
    assert "interrupted" not in scene  # no partial form (test_interrupted_several_obstacle_runs_write_nothing)
    bench = written["bench-obstacles"]
    assert set(bench) == {"rows", "machine"} and [r["K"] for r in bench["rows"]] == [2]


def _attributed_study() -> Any:
    """Trial 9 of seed 0 in a squeeze (tests/test_montecarlo_field.py): the sequential row collides at step 552."""
    from cbfverify.montecarlo import Protocol, TrialSet
    from cbfverify.montecarlo.multi import default_field_rows, field_json, run_field_study
    from cbfverify.multi import Obstacle
    from cbfverify.scene import Scene

    squeeze = Scene((Obstacle((0.0, 0.6), 0.5), Obstacle((0.0, -0.6), 0.5), Obstacle((1.5, 0.0), 0.7)))
    trials = TrialSet(np.array([[-1.3246378810611592, 0.9280247826262431]]),
                      np.array([[0.1187666612577356, -0.07555029895246068]]),
                      np.array([[4.045518463838444, -0.383281406360362]]))
    exp = run_field_study(trials, Protocol(horizon=6.0), squeeze, rows=default_field_rows()[:2], source="squeeze")
    return json.loads(json.dumps(field_json(exp), allow_nan=False))


def test_attributed_collisions_validate_and_a_broken_example_does_not() -> None:
    doc = _attributed_study()
    examples = doc["attribution_examples"]["sequential/constraint-violated"]
    assert len(examples) == 1 and doc["attribution"] == {"sequential": {**dict.fromkeys(
        [c["id"] for c in doc["causes"]], 0), "constraint-violated": 1}}
    assert doc["seed"] is None  # trials given from Python, without a seed
    assert_valid("montecarlo", doc)
    for breakage in (lambda d: d["attribution_examples"]["sequential/constraint-violated"][0].pop("zoh_collided"),
                     lambda d: d["attribution_examples"]["sequential/constraint-violated"][0].update(causes=[]),
                     lambda d: d["attribution_examples"]["sequential/constraint-violated"][0].update(hit=-1),
                     lambda d: d["attribution"]["sequential"].update(safeguard=-1),
                     lambda d: d.update(attribution_examples={"sequential": examples})):  # not "row/cause"
        broken = copy.deepcopy(doc)
        breakage(broken)
        assert list(validator("montecarlo").iter_errors(broken))


@pytest.mark.parametrize("argv", [
    ["montecarlo", "--scene", str(ROOT / "docs" / "scenes" / "squeeze.json"), "--trials", "20", "--horizon", "1.0"],
    ["bench", "--obstacles", "2", "--quick"],
])
def test_interrupted_several_obstacle_runs_write_nothing(argv: list[str], tmp_path: Path,
                                                          monkeypatch: pytest.MonkeyPatch) -> None:
    # Why the several-obstacle documents have no partial form: an interrupted run leaves the previous file.
    from cbfverify import multi_bench
    from cbfverify.montecarlo import multi

    def stop(*args: object, **kw: object) -> None:
        raise KeyboardInterrupt

    monkeypatch.setattr(multi, "_run_field_row", stop)
    monkeypatch.setattr(multi_bench, "multi_bench", stop)
    out = tmp_path / "previous.json"
    out.write_text('{"previous": true}\n')
    assert main([*argv, "--no-progress", "--json", str(out)]) == 130
    assert out.read_text() == '{"previous": true}\n'


def test_failing_check_report_carries_a_counterexample(written: dict[str, Any]) -> None:
    assert written["check-fail"]["passed"] is False and isinstance(written["check-fail"]["counterexample"], dict)


def test_interrupted_partial_report_validates(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    def stop(ctx):  # type: ignore[no-untyped-def]
        raise KeyboardInterrupt

    monkeypatch.setitem(verify._REGISTRY, "zz-stop", verify.CheckSpec("zz-stop", stop, 999, "stops"))
    assert main(["verify", "--quick", "--check", "sat-bound", "--check", "zz-stop", "--no-progress",
                 "--json", str(tmp_path / "r.json")]) == 130
    doc = json.loads((tmp_path / "r.json").read_text())
    assert doc["interrupted"] is True
    assert_valid("verify", doc)


def test_timing_free_report_validates() -> None:
    rep = verify.run(verify.CheckContext(quick=True, states=2000), select=["sat-bound"])
    assert_valid("verify", rep.to_dict(timing=False))


@pytest.mark.parametrize(
    ("name", "breakage"),
    [
        ("verify", lambda d: d.pop("claims")),
        ("verify", lambda d: d["claims"][0].update(verdict="probably")),
        ("verify", lambda d: d["claims"][0].pop("verdict")),
        ("verify", lambda d: d.pop("counts")),  # always written (README's format)
        ("verify", lambda d: d["claims"][0].pop("kind")),
        ("verify", lambda d: d["claims"][0].update(kind="")),  # every row of verify has one of the five kinds
        ("verify", lambda d: d.update(interrupted="no")),
        ("montecarlo", lambda d: d["rates"]["filter"].update(rate=1.5)),
        ("montecarlo", lambda d: d.pop("protocol")),
        ("bench", lambda d: d["methods"][0].update(kind="quantum")),
        ("bench", lambda d: d.update(methods=[])),
        ("montecarlo-scene", lambda d: d["rows"]["exact"].pop("stalls")),
        ("montecarlo-scene", lambda d: d["rows"]["sequential"]["collisions"].update(rate=1.5)),
        ("montecarlo-scene", lambda d: d["scene"]["obstacles"][0].pop("radius")),
        ("montecarlo-scene", lambda d: d.pop("scene")),
        # the obstacles are the scene's: a protocol that records Table II's obstacle is not this document
        ("montecarlo-scene", lambda d: d["protocol"].update(obstacle_center=[0.0, 0.0], obstacle_radius=1.0)),
        ("montecarlo-random", lambda d: d["rows"]["sampled-data"].update(hits_per_obstacle=[-1, 0])),
        ("montecarlo-random", lambda d: d.pop("attribution")),
        ("montecarlo-no-attribution", lambda d: d.update(attribution="skipped")),
        ("montecarlo-no-attribution", lambda d: d["protocol"].pop("n_steps")),
        ("bench-obstacles", lambda d: d["rows"][0].pop("multi_ns")),
        ("bench-obstacles", lambda d: d["rows"][0]["ratios"].pop("osqp_over_multi")),
        ("bench-obstacles", lambda d: d["rows"][0].update(K=0)),
        ("bench-obstacles", lambda d: d.update(rows=[])),
        ("bench-obstacles", lambda d: d["machine"].pop("cpu")),
        ("check", lambda d: d.update(passed="yes")),
        ("check", lambda d: d.pop("per_stratum")),
        ("intersample", lambda d: d.update(dt=0.0)),
        ("intersample", lambda d: d.update(p=[1.0])),
        ("map", lambda d: d.update(slice="diagonal")),
        ("map", lambda d: d.update(resolution=[1, 5])),
        ("sweep", lambda d: d["rows"][0].update(filter_rate=1.5)),
        ("sweep", lambda d: d["rows"][0].pop("sd_rate")),
        ("sweep", lambda d: d["grid"].pop("dt")),
        ("certify-log", lambda d: d["intervals"][0].update(in_s2="yes")),
        ("certify-log", lambda d: d.pop("unsafe")),
    ],
)
def test_a_broken_file_does_not_validate(written: dict[str, Any], name: str, breakage) -> None:  # type: ignore[no-untyped-def]
    doc = copy.deepcopy(written[name])
    breakage(doc)
    assert list(validator(SCHEMA_OF.get(name, name)).iter_errors(doc))


def test_additional_properties_are_allowed(written: dict[str, Any]) -> None:
    # Other features add fields in parallel; the schemas require the documented keys only.
    for name in ("verify", "montecarlo", "bench", "check", "intersample", "map", "sweep", "certify-log",
                 "montecarlo-scene", "montecarlo-no-attribution", "bench-obstacles"):
        doc = copy.deepcopy(written[name])
        doc["a_field_added_later"] = {"x": 1}
        assert_valid(SCHEMA_OF.get(name, name), doc)


def _strict_json(text: str) -> Any:
    """``json.loads`` that refuses NaN and +-Infinity, as JavaScript's ``JSON.parse`` and RFC 8259 do."""
    def refuse(const: str) -> Any:
        raise ValueError(f"not JSON: {const}")

    return json.loads(text, parse_constant=refuse)


def test_an_infinite_enclosure_bound_is_written_as_valid_json(tmp_path: Path) -> None:
    # intersample and certify-log wrote "-Infinity" (json.dumps' default), which strict parsers refuse.
    # Through the centre of an obstacle of radius 1e200: min h = -1e400, beyond the float range.
    main(["intersample", "--p", "2e200", "0", "--v", "-2e200", "0", "--u", "0", "0", "--dt", "1",
          "--obstacle-radius", "1e200", "--json", str(tmp_path / "i.json")])
    doc = _strict_json((tmp_path / "i.json").read_text())
    assert doc["lo"] == "-inf"
    assert_valid("intersample", doc)
    log = tmp_path / "huge.csv"
    log.write_text("t,px,py,vx,vy,ux,uy\n0,2e200,0,-2e200,0,0,0\n1,0,0,0,0,0,0\n")
    main(["certify-log", str(log), "--obstacle-radius", "1e200", "--json", str(tmp_path / "c.json")])
    doc = _strict_json((tmp_path / "c.json").read_text())
    assert doc["intervals"][0]["min_h_lo"] == "-inf"
    assert_valid("certify-log", doc)
    broken = copy.deepcopy(doc)
    broken["intervals"][0]["min_h_lo"] = "minus infinity"
    with pytest.raises(AssertionError):
        assert_valid("certify-log", broken)
