"""The public docstrings say what the functions do: Raises sections, stated equalities, error messages.

An API review found Raises sections that named two of the four classes a function raises, an
equality with Proposition II.4's test that fails inside the safeguard disk, an equality with the
reference filter that holds only on :func:`cbfverify.multi.in_range`, and an ``Obstacle`` error
naming a field ``Obstacle`` does not have. These tests hold the docstrings to the behaviour, so
that a future gap fails here rather than in a user's ``except`` clause.
"""

from __future__ import annotations

import inspect
import math
import re
from collections.abc import Callable
from typing import Any

import numpy as np
import pytest

import cbfverify as cv
from cbfverify import multi
from cbfverify.errors import CBFVerifyError, InvalidArgument, InvalidParameter
from cbfverify.multi import Obstacle, multi_feasible
from cbfverify.params import FilterParams
from cbfverify.sampling import sample_all

_NAME = re.compile(r"^~?[A-Za-z_][\w.]*$")


def raises_section(obj: object) -> dict[str, str]:
    """The numpydoc Raises section of ``obj``'s docstring: exception class name -> its description.

    ``A, B`` on one line name two classes with one description; a dotted or ``~``-prefixed name
    counts by its last part. An empty dict where the docstring has no Raises section.
    """
    doc = inspect.getdoc(obj) or ""
    lines = doc.splitlines()
    try:
        start = next(i for i, line in enumerate(lines[:-1])
                     if line.strip() == "Raises" and set(lines[i + 1].strip()) == {"-"})
    except StopIteration:
        return {}
    out: dict[str, str] = {}
    current: list[str] = []
    for j in range(start + 2, len(lines)):
        line = lines[j]
        if j + 1 < len(lines) and line.strip() and set(lines[j + 1].strip()) == {"-"}:
            break  # the next section's header
        if line and not line[0].isspace():
            names = [n.strip().strip("`") for n in line.split(",")]
            if not all(_NAME.match(n) for n in names):
                break  # prose after the section
            current = [n.lstrip("~").rsplit(".", 1)[-1] for n in names]
            for n in current:
                out[n] = ""
        elif line.strip():
            for n in current:
                out[n] = (out[n] + " " + line.strip()).strip()
    return out


def test_the_raises_parser_reads_numpydoc() -> None:
    def f() -> None:
        """Summary.

        Raises
        ------
        InvalidShape, NonFiniteInput
            Bad arrays.
        ~cbfverify.errors.InvalidType
            A string.

        Notes
        -----
        Not a class.
        """

    assert raises_section(f) == {"InvalidShape": "Bad arrays.", "NonFiniteInput": "Bad arrays.",
                                 "InvalidType": "A string."}
    assert raises_section(lambda: None) == {}


# ---- 1. multi_feasible and Proposition II.4's test (18) -------------------------------------------

_OFF = FilterParams(obstacle_center=(0.3, -0.7), obstacle_radius=1.2)


def _a2(p: Any, v: Any, prm: FilterParams) -> Any:
    """The float ||A||^2 the safeguard (16) compares with eps (the filter's own arithmetic)."""
    a, _ = cv.ecbf_constraint(p, v, prm)
    with np.errstate(over="ignore"):  # the far strata: inf >= eps, the line kept, as in the filter
        return a[..., 0] * a[..., 0] + a[..., 1] * a[..., 1]


@pytest.mark.parametrize("prm", [FilterParams(), _OFF], ids=["table-I", "off-centre"])
def test_multi_feasible_equals_18_outside_the_safeguard_disk(prm: FilterParams) -> None:
    # Random states of every stratum (the feasibility boundary included), with a centre that
    # makes p - p_o round: where the safeguard keeps the line, both decide (18) exactly.
    rng = np.random.default_rng(18)
    batches = sample_all(300, rng, prm)
    p = np.concatenate([b.p for b in batches.values()])
    v = np.concatenate([b.v for b in batches.values()])
    keep = _a2(p, v, prm) >= prm.eps
    assert keep.sum() > 1000
    p, v = p[keep], v[keep]
    ref = cv.is_feasible(p, v, prm)
    assert 0 < ref.sum() < len(ref)  # both answers present
    np.testing.assert_array_equal(multi_feasible(p, v, [Obstacle.from_params(prm)], prm, norm_bound=True), ref)


@pytest.mark.parametrize("prm", [FilterParams(), _OFF], ids=["table-I", "off-centre"])
def test_multi_feasible_drops_the_line_inside_the_safeguard_disk(prm: FilterParams) -> None:
    rng = np.random.default_rng(16)
    c = np.asarray(prm.obstacle_center)
    radius = math.sqrt(prm.eps) / 2  # ||A||^2 = 4 ||p - p_o||^2 < eps inside it
    ang = rng.uniform(0, 2 * np.pi, 200)
    mag = radius * rng.uniform(0, 0.999, 200)
    d = np.column_stack([mag * np.cos(ang), mag * np.sin(ang)])
    # The review's states (the centre, 1e-6 and 4e-6 from it), then random ones; slow velocities,
    # so that b ~ lam^2 r^2 > 0 = U_max ||A|| nearly: (18) fails.
    d = np.vstack([[0.0, 0.0], [1e-6, 0.0], [4e-6, 0.0], d])
    p = c + d
    v = np.vstack([np.zeros((3, 2)), rng.normal(0, 0.05, (200, 2))])
    inside = _a2(p, v, prm) < prm.eps
    assert inside.sum() >= 190
    p, v = p[inside], v[inside]
    assert not cv.is_feasible(p, v, prm).any()  # (18) read literally
    assert multi_feasible(p, v, [Obstacle.from_params(prm)], prm, norm_bound=True).all()  # the line dropped
    # The filter solves that problem: the saturated nominal, as the reference returns it.
    u = rng.normal(0, 3, (len(p), 2))
    r = multi.multi_filter(p, v, u, [Obstacle.from_params(prm)], prm, norm_bound=True)
    assert r.feasible.all()
    np.testing.assert_array_equal(r.u, cv.safety_filter(p, v, u, prm))


def test_multi_feasible_docstring_states_where_it_equals_18() -> None:
    doc = " ".join((multi_feasible.__doc__ or "").split())
    # The old sentence claimed the equality without the safeguard's condition.
    assert "With one obstacle and ``norm_bound`` this is Proposition II.4's test (18)" not in doc
    assert "cbfverify.is_feasible" in doc and "Inside the safeguard disk" in doc


# ---- 2. sequential_filter and multi_filter_halfplanes refuse states outside in_range --------------

_ONE = [Obstacle((0.0, 0.0), 1.0)]
_OUTSIDE = [  # (p, v, params): the review's three
    ([0.5, 0.0], [1e-61, 0.0], None),
    ([1e70, 0.0], [0.0, 0.0], None),
    ([0.5, 0.0], [1.0, 0.0], FilterParams(lam=1e-200)),
]


@pytest.mark.parametrize(("p", "v", "prm"), _OUTSIDE)
def test_sequential_filter_raises_as_documented_outside_in_range(p: Any, v: Any, prm: Any) -> None:
    assert not multi.in_range(p, v, _ONE, prm)
    raises = raises_section(multi.sequential_filter)
    assert "InvalidArgument" in raises and "in_range" in raises["InvalidArgument"]
    with pytest.raises(InvalidArgument, match="outside the domain of cbfverify.multi"):
        multi.sequential_filter(p, v, [0.0, 0.0], _ONE, prm)
    with pytest.raises(InvalidArgument, match="outside the domain of cbfverify.multi"):
        multi.multi_filter_halfplanes(p, v, [0.0, 0.0], _ONE, prm, extra_a=[[1.0, 0.0]], extra_b=[-1.0])
    assert "in_range" in raises_section(multi.multi_filter_halfplanes)["InvalidArgument"]
    # The ones that answer such a state say so.
    assert np.isfinite(cv.safety_filter(p, v, [0.0, 0.0], prm)).all()
    assert multi.multi_filter(p, v, [0.0, 0.0], _ONE, prm).feasible


def test_sequential_filter_qualifies_its_equality_with_the_reference() -> None:
    doc = " ".join((multi.sequential_filter.__doc__ or "").split())
    assert "With one obstacle it equals :func:`cbfverify.safety_filter`" not in doc
    assert "on states of :func:`in_range`" in doc


# ---- 3. every public entry point raises only what its Raises section names ------------------------

_P = FilterParams()
_X = [0.5, 2.0]
# The review's bad input classes, each in an array form and a scalar form: every one goes to every
# argument of every function below.
_BAD: dict[str, object] = {
    "string": "ab",
    "string-array": ["a", "b"],
    "bool": True,
    "bool-array": [True, False],
    "complex": 1j,
    "complex-array": [1j, 0.0],
    "masked": np.ma.masked_array(1.0, mask=True),
    "masked-array": np.ma.masked_array([1.0, 2.0], mask=[True, False]),
    "bad-params": {"lam": 1.0},
    "huge-int": 10**400,
    "huge-int-array": [10**400, 0],
    "nan": math.nan,
    "nan-array": [math.nan, 0.0],
    "bad-shape": [1.0, 2.0, 3.0],
}


def _from_dict(data: Any, lam: Any) -> FilterParams:
    return FilterParams.from_dict({"lam": lam} if data is None else data)


# name -> (the object whose docstring is read, the callable, valid keyword arguments, (argument,
# bad input) pairs that are valid calls: True is a valid norm_bound, 10**400 a valid count).
_Entry = tuple[object, Callable[..., object], dict[str, Any], set[tuple[str, str]]]
_FLAG_OK = {("norm_bound", "bool")}
_ENTRIES: dict[str, _Entry] = {
    "barrier": (cv.barrier, cv.barrier, dict(p=[3.0, 0.0], params=_P), set()),
    "barrier_rate": (cv.barrier_rate, cv.barrier_rate, dict(p=[3.0, 0.0], v=_X, params=_P), set()),
    "ecbf_constraint": (cv.ecbf_constraint, cv.ecbf_constraint, dict(p=[3.0, 0.0], v=_X, params=_P), set()),
    "is_feasible": (cv.is_feasible, cv.is_feasible, dict(p=[3.0, 0.0], v=_X, params=_P), set()),
    "nominal_pd": (cv.nominal_pd, cv.nominal_pd, dict(p=[3.0, 0.0], v=_X, goal=_X, kp=1.0, kd=0.5), set()),
    "safety_filter": (cv.safety_filter, cv.safety_filter, dict(p=[3.0, 0.0], v=_X, u_nom=_X, params=_P), set()),
    "safety_filter_scalar": (cv.safety_filter_scalar, cv.safety_filter_scalar,
                             dict(px=3.0, py=0.0, vx=0.5, vy=2.0, ux=0.5, uy=2.0, params=_P), set()),
    "saturate": (cv.saturate, cv.saturate, dict(u=_X, u_max=2.0), set()),
    "scalar_filter": (cv.scalar_filter, cv.scalar_filter, dict(params=_P), set()),
    "FilterParams": (FilterParams, FilterParams, dict(lam=1.0, u_max=2.0, obstacle_center=(0.0, 0.0),
                                                       obstacle_radius=1.0, eps=1e-10), set()),
    "FilterParams.from_dict": (FilterParams.from_dict, _from_dict, dict(data=None, lam=1.0),
                               {("data", "bad-params")}),  # {"lam": 1.0} is valid data
    "multi.Obstacle": (Obstacle, Obstacle, dict(center=(0.0, 0.0), radius=1.0), set()),
    "multi.obstacle_list": (multi.obstacle_list, multi.obstacle_list, dict(obstacles=_ONE), set()),
    "multi.candidate_count": (multi.candidate_count, multi.candidate_count, dict(k=2, norm_bound=False),
                              _FLAG_OK | {("k", "huge-int")}),
    "multi.in_range": (multi.in_range, multi.in_range, dict(p=[3.0, 0.0], v=_X, obstacles=_ONE, params=_P), set()),
    "multi.multi_constraints": (multi.multi_constraints, multi.multi_constraints,
                                dict(p=[3.0, 0.0], v=_X, obstacles=_ONE, params=_P), set()),
    "multi.multi_feasible": (multi_feasible, multi_feasible,
                             dict(p=[3.0, 0.0], v=_X, obstacles=_ONE, params=_P, norm_bound=False), _FLAG_OK),
    "multi.multi_filter": (multi.multi_filter, multi.multi_filter,
                           dict(p=[3.0, 0.0], v=_X, u_nom=_X, obstacles=_ONE, params=_P, norm_bound=False), _FLAG_OK),
    "multi.sequential_filter": (multi.sequential_filter, multi.sequential_filter,
                                dict(p=[3.0, 0.0], v=_X, u_nom=_X, obstacles=_ONE, params=_P), set()),
    "multi.multi_filter_halfplanes": (multi.multi_filter_halfplanes, multi.multi_filter_halfplanes,
                                      dict(p=[3.0, 0.0], v=_X, target=_X, obstacles=_ONE, params=_P,
                                           extra_a=[[1.0, 0.0]], extra_b=[-1.0]), set()),
}


def test_every_public_entry_point_is_covered() -> None:
    # A new public function must join _ENTRIES (and so have its Raises section checked).
    top = {n for n in cv.__all__ if callable(getattr(cv, n))
           and not (isinstance(getattr(cv, n), type) and issubclass(getattr(cv, n), BaseException | Warning))}
    mod = {f"multi.{n}" for n in multi.__all__ if n != "MultiFilterResult"}
    assert top | mod | {"FilterParams.from_dict"} == set(_ENTRIES)


@pytest.mark.parametrize("name", sorted(_ENTRIES))
def test_each_bad_input_raises_a_class_the_docstring_names(name: str) -> None:
    doc_obj, f, kwargs, valid = _ENTRIES[name]
    f(**kwargs)  # the valid call works
    named = set(raises_section(doc_obj))
    assert named, f"{name} has no Raises section"
    wrong = []
    for arg in kwargs:
        for bad_name, bad in _BAD.items():
            if (arg, bad_name) in valid:
                continue
            try:
                f(**{**kwargs, arg: bad})
            except Exception as err:  # noqa: BLE001  any class: the test is which one
                # The exact class: a subclass raised under its parent's name is a gap too (an
                # ``except InvalidShape`` reader would not know NonFiniteInput comes as well).
                if type(err).__name__ not in named or not isinstance(err, CBFVerifyError):
                    wrong.append(f"{arg}={bad_name}: {type(err).__module__}.{type(err).__name__}")
            else:
                wrong.append(f"{arg}={bad_name}: no exception")
    assert not wrong, f"{name} (Raises names {sorted(named)}): {wrong}"


def test_the_documented_classes_exist() -> None:
    import cbfverify.errors as errors

    for name, (doc_obj, *_rest) in _ENTRIES.items():
        for cls in raises_section(doc_obj):
            assert issubclass(getattr(errors, cls), CBFVerifyError), (name, cls)


# ---- 4. Obstacle's errors name Obstacle's fields ---------------------------------------------------


@pytest.mark.parametrize(("center", "radius", "field"), [
    ((0, 0), -1, "radius=-1"),
    ((0, 0), math.inf, "radius=inf"),
    ((0, 0), "x", "radius='x'"),
    ((0, math.nan), 1, "center=(0, nan)"),
    ((0, 0, 0), 1, "center=(0, 0, 0)"),
    ((0, "x"), 1, "center=(0, 'x')"),
])
def test_obstacle_errors_name_its_own_fields(center: Any, radius: Any, field: str) -> None:
    with pytest.raises(InvalidParameter) as info:
        Obstacle(center, radius)
    msg = str(info.value)
    assert f": {field} must be" in msg
    assert "obstacle_radius" not in msg and "obstacle_center" not in msg


def test_a_single_state_gives_numpy_scalars_and_a_batch_arrays() -> None:
    """A review: per-state outputs of one state were numpy scalars from some functions
    (``is_feasible``, ``barrier``) and 0-d arrays from others (``in_second_order_set``,
    ``sampled_data_feasible``, ``min_h``, ``MultiFilterResult.feasible`` ...). Now every one is a
    numpy scalar for a single state (``np.generic``) and an array of the leading shape for a batch.
    """
    import cbfverify as cv
    from cbfverify import intersample, multi
    from cbfverify import sampled_data as sd
    from cbfverify.multi import Obstacle

    one = Obstacle((0.0, 0.0), 1.0)
    two = [one, Obstacle((3.0, 0.0), 1.0)]
    p, v, u = [0.5, 1.2], [0.3, -0.1], [1.0, 0.0]
    calls = {
        "is_feasible": lambda p, v, u: cv.is_feasible(p, v),
        "barrier": lambda p, v, u: cv.barrier(p),
        "barrier_rate": lambda p, v, u: cv.barrier_rate(p, v),
        "ecbf_constraint b": lambda p, v, u: cv.ecbf_constraint(p, v)[1],
        "in_second_order_set": lambda p, v, u: sd.in_second_order_set(p, v),
        "sampled_data_feasible": lambda p, v, u: sd.sampled_data_feasible(p, v, dt=0.01),
        "sampled_data_margin": lambda p, v, u: sd.sampled_data_margin(p, v, dt=0.01),
        "multi_in_second_order_set": lambda p, v, u: sd.multi_in_second_order_set(p, v, two),
        "multi_sampled_data_feasible": lambda p, v, u: sd.multi_sampled_data_feasible(p, v, two, dt=0.01),
        "min_h h": lambda p, v, u: intersample.min_h(p, v, u, 0.01)[0],
        "min_h t": lambda p, v, u: intersample.min_h(p, v, u, 0.01)[1],
        "enclose_min_h lo": lambda p, v, u: intersample.enclose_min_h(p, v, u, 0.01)[0],
        "h_scale": lambda p, v, u: intersample.h_scale(p, v, u, 0.01),
        "multi_feasible": lambda p, v, u: multi.multi_feasible(p, v, two),
    }
    for k_obs in ([one], two):
        for nb in (False, True):
            for field in ("feasible", "norm_active", "error_bound"):
                calls[f"multi_filter {len(k_obs)} {nb} {field}"] = (
                    lambda p, v, u, k_obs=k_obs, nb=nb, field=field:
                    getattr(multi.multi_filter(p, v, u, k_obs, norm_bound=nb), field))
    for name, fn in calls.items():
        single = fn(p, v, u)
        assert isinstance(single, np.generic) and not isinstance(single, np.ndarray), (name, type(single))
        batch = fn([p, p, p], [v, v, v], [u, u, u])
        assert isinstance(batch, np.ndarray) and batch.shape == (3,), (name, type(batch))
        assert batch[0] == single or (np.isnan(batch[0]) and np.isnan(single)), name
