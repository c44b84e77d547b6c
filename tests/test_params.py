from __future__ import annotations

import math

import pytest

from cbfverify import CBFVerifyError, FilterParams, InvalidParameter


def test_defaults_are_table_I() -> None:
    p = FilterParams()
    assert (p.lam, p.u_max, p.obstacle_center, p.obstacle_radius, p.eps) == (1.0, 2.0, (0.0, 0.0), 1.0, 1e-10)


@pytest.mark.parametrize("field", ["lam", "u_max", "obstacle_radius", "eps"])
@pytest.mark.parametrize("bad", [0.0, -1.0, math.nan, math.inf, -math.inf, "1", None, True])
def test_invalid_positive_fields_name_field_and_value(field: str, bad: object) -> None:
    with pytest.raises(InvalidParameter) as info:
        FilterParams(**{field: bad})  # type: ignore[arg-type]
    assert field in str(info.value)
    assert repr(bad) in str(info.value)
    assert isinstance(info.value, ValueError) and isinstance(info.value, CBFVerifyError)


@pytest.mark.parametrize(
    "bad", [(0.0,), (0.0, 1.0, 2.0), (math.nan, 0.0), (0.0, math.inf), "ab", 3.0, None, (True, 0.0)]
)
def test_invalid_centre(bad: object) -> None:
    with pytest.raises(InvalidParameter, match="obstacle_center"):
        FilterParams(obstacle_center=bad)  # type: ignore[arg-type]


def test_frozen_hashable_and_normalised() -> None:
    p = FilterParams(lam=2, obstacle_center=[1, 2])  # type: ignore[arg-type]
    assert p.lam == 2.0 and isinstance(p.lam, float)
    assert p.obstacle_center == (1.0, 2.0)
    assert hash(p) == hash(FilterParams(lam=2.0, obstacle_center=(1.0, 2.0)))
    with pytest.raises(AttributeError):
        p.lam = 3.0  # type: ignore[misc]


def test_dict_round_trip() -> None:
    p = FilterParams(lam=0.5, u_max=3.0, obstacle_center=(1.0, -1.0), obstacle_radius=0.25, eps=1e-12)
    assert FilterParams.from_dict(p.to_dict()) == p
    with pytest.raises(InvalidParameter, match="unknown"):
        FilterParams.from_dict({"lam": 1.0, "gamma": 2.0})


@pytest.mark.parametrize("field", ["lam", "u_max", "obstacle_radius", "eps"])
@pytest.mark.parametrize("bad", [10**400, 1j, {"x": 1}, [1.0], b"1"])
def test_fields_beyond_float64_or_of_wrong_type(field: str, bad: object) -> None:
    with pytest.raises(InvalidParameter, match=field):
        FilterParams(**{field: bad})  # type: ignore[arg-type]


@pytest.mark.parametrize("bad", [(10**400, 0.0), (0.0, 1j), {"x": 1, "y": 2}, ("a", "b")])
def test_centre_beyond_float64_or_of_wrong_type(bad: object) -> None:
    with pytest.raises(InvalidParameter, match="obstacle_center"):
        FilterParams(obstacle_center=bad)  # type: ignore[arg-type]


def test_numpy_reals_are_accepted_and_normalised() -> None:
    import numpy as np

    p = FilterParams(lam=np.float32(0.5), u_max=np.int64(3), obstacle_center=np.array([1.0, 2.0]))
    assert p == FilterParams(lam=0.5, u_max=3.0, obstacle_center=(1.0, 2.0))
    assert all(type(x) is float for x in (p.lam, p.u_max, *p.obstacle_center))


@pytest.mark.parametrize("bad", ["lam=1", None, 3, [("lam", 1.0)]])
def test_from_dict_refuses_non_mappings(bad: object) -> None:
    from cbfverify.errors import InvalidType

    with pytest.raises(InvalidType, match="mapping"):
        FilterParams.from_dict(bad)  # type: ignore[arg-type]


def test_resolve_params() -> None:
    from cbfverify.errors import InvalidType
    from cbfverify.params import resolve_params

    assert resolve_params(None) == FilterParams()
    p = FilterParams(lam=2.0)
    assert resolve_params(p) is p
    with pytest.raises(InvalidType, match="params"):
        resolve_params({"lam": 2.0})


@pytest.mark.parametrize("field_", ["lam", "u_max", "obstacle_radius", "eps"])
def test_a_boolean_parameter_is_named_a_boolean(field_: str) -> None:
    # A review: FilterParams(lam=True) said "lam=True must be a positive finite number", as if the
    # value were out of range; True is 1 to Python, and a boolean here is a mistake.
    with pytest.raises(InvalidParameter, match=rf"^{field_}=True is a boolean; it must be a positive finite number"):
        FilterParams(**{field_: True})


@pytest.mark.parametrize("make", [
    lambda: FilterParams(lam=1j), lambda: FilterParams(eps="1e-10"), lambda: FilterParams(obstacle_center=(1j, 0.0)),
    lambda: __import__("cbfverify").saturate([6.0, -0.2], 1j),
    lambda: __import__("cbfverify").nominal_pd([-1.5, 0.2], [1.0, 0.0], [5.0, 0.0], kp="1"),
    lambda: __import__("cbfverify.multi", fromlist=["Obstacle"]).Obstacle((0.0, 0.0), 1j),
])
def test_a_parameter_that_is_no_real_number_is_a_type_error_and_a_parameter_error(make) -> None:  # type: ignore[no-untyped-def]
    # A review: these raised InvalidParameter (a ValueError) only, where docs/numerics.md's table
    # promises InvalidType (a TypeError) for every non-real input; now both, so neither
    # `except ValueError` nor `except TypeError` misses it.
    from cbfverify.errors import InvalidParameter, InvalidParameterType, InvalidType

    with pytest.raises(InvalidParameterType) as info:
        make()
    assert isinstance(info.value, InvalidParameter) and isinstance(info.value, InvalidType)
    assert isinstance(info.value, ValueError) and isinstance(info.value, TypeError)
