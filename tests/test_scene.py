import json
import math

import pytest

from cbfverify.errors import InvalidArgument, InvalidType
from cbfverify.multi import Obstacle
from cbfverify.scene import Scene, load_scene, scene_from_dict


def test_roundtrip(tmp_path):
    d = {"obstacles": [{"center": [0.0, 0.0], "radius": 1.0}, {"center": [2.0, 0.5], "radius": 0.6}]}
    f = tmp_path / "s.json"
    f.write_text(json.dumps(d))
    s = load_scene(f)
    assert len(s) == 2 and s.obstacles[1] == Obstacle((2.0, 0.5), 0.6)
    assert s.to_dict() == d
    assert s.inside([0.1, 0.0]) == [0] and s.inside([5.0, 5.0]) == []


@pytest.mark.parametrize("data, fragment", [
    ({"obstacles": []}, "at least one"),
    ({}, "missing key 'obstacles'"),
    ({"obstacles": [], "x": 1}, "unknown key"),
    ([1], "expected an object"),
    ({"obstacles": {"center": [0, 0]}}, "must be a list"),
    ({"obstacles": [{"center": [0, 0], "radius": -1.0}]}, "obstacle 0 radius"),
    ({"obstacles": [{"center": [0, 0], "radius": 0.0}]}, "obstacle 0 radius"),
    ({"obstacles": [{"center": [0, 0], "radius": 1}, {"center": [0, math.nan], "radius": 1}]}, "obstacle 1 center[1]"),
    ({"obstacles": [{"center": [0, 0], "radius": math.inf}]}, "obstacle 0 radius"),
    ({"obstacles": [{"center": [0, 0], "radius": True}]}, "must be a number"),
    ({"obstacles": [{"center": [0, 0, 1], "radius": 1}]}, "'center' must be a list [x, y]"),
    ({"obstacles": [{"centre": [0, 0], "radius": 1}]}, "missing ['center']"),
    ({"obstacles": [{"center": [0, 0], "radius": 1}, {"center": [0, 0], "radius": 1}]},
     "obstacle 1 is identical to obstacle 0"),
])
def test_bad_scenes_name_the_obstacle(data, fragment):
    with pytest.raises(InvalidArgument) as err:
        scene_from_dict(data)
    assert fragment in str(err.value)


def test_overlapping_obstacles_are_allowed():
    s = scene_from_dict({"obstacles": [{"center": [0, 0], "radius": 1}, {"center": [0.5, 0], "radius": 1}]})
    assert s.inside([0.25, 0.0]) == [0, 1]


def test_file_errors_name_the_path(tmp_path):
    with pytest.raises(InvalidArgument, match="cannot be read"):
        load_scene(tmp_path / "missing.json")
    f = tmp_path / "bad.json"
    f.write_text("{not json")
    with pytest.raises(InvalidArgument, match="not valid JSON"):
        load_scene(f)


def test_scene_type_checks():
    with pytest.raises(InvalidType):
        Scene((Obstacle((0, 0), 1), "x"))  # type: ignore[arg-type]
