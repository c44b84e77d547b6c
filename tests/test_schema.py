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

SCHEMAS = Path(__file__).resolve().parents[1] / "docs" / "schema"
NAMES = ("verify", "montecarlo", "bench", "check", "intersample", "map", "scene", "sweep", "certify-log")


def validator(name: str) -> jsonschema.Draft202012Validator:
    schema = json.loads((SCHEMAS / f"{name}.schema.json").read_text())
    jsonschema.Draft202012Validator.check_schema(schema)
    return jsonschema.Draft202012Validator(schema)


def assert_valid(name: str, doc: Any) -> None:
    errors = sorted(validator(name).iter_errors(doc), key=lambda e: list(e.path))
    assert not errors, "\n".join(f"{list(e.path)}: {e.message}" for e in errors[:5])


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
    out = {name: json.loads((d / f"{name}.json").read_text()) for name in runs if name not in ("map", "sweep")}
    out["sweep"] = json.loads((d / "sweep" / "sweep.json").read_text())
    with np.load(d / "maps" / "map_position.npz") as data:
        out["map"] = json.loads(str(data["spec"]))
    return out


@pytest.mark.parametrize("name", ["verify", "montecarlo", "bench", "intersample", "check", "check-fail", "map", "sweep",
                                  "certify-log"])
def test_written_file_validates(written: dict[str, Any], name: str) -> None:
    assert_valid(name.removesuffix("-fail"), written[name])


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
        ("verify", lambda d: d.update(interrupted="no")),
        ("montecarlo", lambda d: d["rates"]["filter"].update(rate=1.5)),
        ("montecarlo", lambda d: d.pop("protocol")),
        ("bench", lambda d: d["methods"][0].update(kind="quantum")),
        ("bench", lambda d: d.update(methods=[])),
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
    assert list(validator(name).iter_errors(doc))


def test_additional_properties_are_allowed(written: dict[str, Any]) -> None:
    # Other features add fields in parallel; the schemas require the documented keys only.
    for name in ("verify", "montecarlo", "bench", "check", "intersample", "map", "sweep", "certify-log"):
        doc = copy.deepcopy(written[name])
        doc["a_field_added_later"] = {"x": 1}
        assert_valid(name, doc)
