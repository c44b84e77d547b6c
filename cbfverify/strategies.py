"""Hypothesis strategies for filter parameters and states, one per sampling stratum.

These are the hypothesis twins of the numpy samplers of :mod:`cbfverify.sampling`:
each stratum draws the same few variates (radii, angles, signed relative offsets,
dyadic numerators) with hypothesis, so that a failing example *shrinks* towards a
simple one, and maps them to a state with the same region as the sampler (for the
strata added in issue 5, with the very same transform function). They are public:
use them in your own test suite to fuzz a filter implementation of your own.

Examples
--------
>>> import numpy as np
>>> from hypothesis import given, settings
>>> from cbfverify import FilterParams, safety_filter
>>> from cbfverify.strategies import states
>>> @settings(max_examples=20, database=None, deadline=None)
... @given(states(FilterParams(), strata=["box", "feasibility-boundary"]))
... def test_output_is_finite(s):
...     assert np.all(np.isfinite(safety_filter(s.p, s.v, s.u_nom)))
>>> test_output_is_finite()
"""

from __future__ import annotations

import contextlib
import math
from collections.abc import Callable, Iterable, Iterator
from typing import Any, NamedTuple

import numpy as np
from hypothesis import strategies as st
from hypothesis.strategies import SearchStrategy
from numpy.typing import NDArray

from cbfverify import sampling
from cbfverify.errors import InvalidArgument
from cbfverify.params import FilterParams

__all__ = ["PARAM_RANGES", "State", "filter_params", "pinned_constants", "relative_offsets", "states",
           "stratum_states"]


@contextlib.contextmanager
def pinned_constants() -> Iterator[None]:
    """Run the hypothesis searches inside without the constants hypothesis collects from loaded modules.

    hypothesis (>= 6.131) draws about 5 % of its values from the literal constants of the "local"
    modules (not the standard library, not site-packages) in ``sys.modules`` *when it draws*: a
    seeded search then depended on which modules happened to be imported, so the same ``verify``
    twice in one process gave another ``norm-exceedance`` search the second time (44 against 58
    examples before the shrunk counterexample), as would an editable against a site-packages
    install, or the user's own modules. Inside this context the pool of local constants is empty
    (hypothesis' global constants, the same in every process, stay); on a hypothesis without that
    machinery (its private names absent) it does nothing. Not thread-safe against a hypothesis
    run in another thread of the same process.
    """
    try:
        from hypothesis.internal.conjecture import providers

        get, cache, empty = providers._get_local_constants, providers.CONSTANTS_CACHE, providers.Constants()
        cache.cache.clear()
    except (ImportError, AttributeError):  # another hypothesis: nothing to pin
        yield
        return
    providers._get_local_constants = lambda: empty
    try:
        yield
    finally:
        providers._get_local_constants = get
        cache.cache.clear()  # the permitted-constant tables were built from the empty pool


class State(NamedTuple):
    """One state of the double integrator (1) with a nominal command: each field a float64 array of shape ``(2,)``."""

    p: NDArray[np.float64]
    v: NDArray[np.float64]
    u_nom: NDArray[np.float64]


def _vec(x: float, y: float) -> NDArray[np.float64]:
    return np.array([x, y], dtype=np.float64)


def _finite(lo: float, hi: float) -> SearchStrategy[float]:
    return st.floats(lo, hi, allow_nan=False, allow_infinity=False)


def _angle() -> SearchStrategy[float]:
    # Shrinks to 0: the offset along +x, the simplest direction to read in a report.
    return _finite(0.0, 2.0 * math.pi)


def relative_offsets(lo_exp: float = -15.0, hi_exp: float = -1.0) -> SearchStrategy[float]:
    r"""Signed relative offsets :math:`\delta` with :math:`|\delta| \in [10^{lo}, 10^{hi}]`, or exactly 0.

    The offset of a point from a boundary, as in every ``*-boundary`` stratum: both
    sides, from a few ulps (``1e-15``) to far (``1e-1``). Shrinks to 0 (on the boundary).
    """
    mag = _finite(lo_exp, hi_exp).map(lambda e: 10.0**e)
    return st.one_of(st.just(0.0), st.tuples(st.sampled_from([1.0, -1.0]), mag).map(lambda t: t[0] * t[1]))


def _box(s: float) -> SearchStrategy[NDArray[np.float64]]:
    return st.builds(_vec, _finite(-s, s), _finite(-s, s))


def _unit(th: float) -> NDArray[np.float64]:
    return _vec(math.cos(th), math.sin(th))


def _logmag(lo: float, hi: float) -> SearchStrategy[float]:
    return st.builds(lambda sg, e: sg * 10.0**e, st.sampled_from([1.0, -1.0]), _finite(lo, hi))


# ---- one builder per stratum, mirroring cbfverify.sampling --------------------------------------

_Builder = Callable[[FilterParams], SearchStrategy[State]]


def _st_box(prm: FilterParams) -> SearchStrategy[State]:
    o = np.asarray(prm.obstacle_center)
    return st.builds(lambda d, v, u: State(o + d, v, u), _box(6.0), _box(3.0), _box(6.0))


def _st_radial(prm: FilterParams, radius: float) -> SearchStrategy[State]:
    o = np.asarray(prm.obstacle_center)
    return st.builds(lambda th, dl, v, u: State(o + _unit(th) * (radius * (1 + dl)), v, u),
                     _angle(), relative_offsets(), _box(3.0), _box(6.0))


def _st_safe_boundary(prm: FilterParams) -> SearchStrategy[State]:
    return _st_radial(prm, prm.obstacle_radius)


def _st_safeguard(prm: FilterParams) -> SearchStrategy[State]:
    # ||A||^2 = 4 |d|^2 = eps (1 + delta)^2: both sides of the threshold of (16).
    return _st_radial(prm, math.sqrt(prm.eps) / 2)


def _st_centre(prm: FilterParams) -> SearchStrategy[State]:
    o = np.asarray(prm.obstacle_center, dtype=np.float64)
    return st.builds(lambda v, u: State(o.copy(), v, u), _box(3.0), _box(6.0))


def _st_saturation(prm: FilterParams) -> SearchStrategy[State]:
    o = np.asarray(prm.obstacle_center)
    return st.builds(lambda d, v, th, dl: State(o + d, v, _unit(th) * (prm.u_max * (1 + dl))),
                     _box(4.0), _box(3.0), _angle(), relative_offsets())


def _activation_state(prm: FilterParams, th: float, rr: float, v: NDArray[np.float64], dl: float,
                      t: float) -> State:
    # As sampling._s_activation: u on the line A u = b (1 + delta), moved along the line by t.
    o = np.asarray(prm.obstacle_center)
    d = _unit(th) * rr
    p = o + d
    dx, dy = p - o
    ax, ay = 2 * dx, 2 * dy
    lam, r = prm.lam, prm.obstacle_radius
    b = -(2 * (v[0] ** 2 + v[1] ** 2) + 4 * lam * (dx * v[0] + dy * v[1]) + lam**2 * (dx * dx + dy * dy - r * r))
    a2 = ax * ax + ay * ay
    foot = _vec(ax, ay) * (b * (1 + dl) / a2)
    perp = _vec(-ay, ax) / math.sqrt(a2) * t
    return State(p, v, foot + perp)


def _st_activation(prm: FilterParams) -> SearchStrategy[State]:
    r = prm.obstacle_radius
    return st.builds(lambda th, rr, v, dl, t: _activation_state(prm, th, rr, v, dl, t),
                     _angle(), _finite(r, 3 * r), _box(1.0), relative_offsets(), _finite(-0.5, 0.5))


def _st_huge(prm: FilterParams) -> SearchStrategy[State]:
    m = _logmag(100, 307)
    return st.builds(lambda a, b, c, d, e, f: State(_vec(a, b), _vec(c, d), _vec(e, f)), m, m, m, m, m, m)


def _st_tiny(prm: FilterParams) -> SearchStrategy[State]:
    m = _logmag(-320, -150)
    return st.builds(lambda a, b, c, d, e, f: State(_vec(a, b), _vec(c, d), _vec(e, f)), m, m, m, m, m, m)


def _st_zeros(prm: FilterParams) -> SearchStrategy[State]:
    comp = st.one_of(st.just(0.0), _finite(-3.0, 3.0))
    return st.builds(lambda a, b, c, d, e, f: State(_vec(a, b), _vec(c, d), _vec(e, f)),
                     comp, comp, comp, comp, comp, comp)


def _st_feasibility(prm: FilterParams) -> SearchStrategy[State]:
    o = np.asarray(prm.obstacle_center)
    r = prm.obstacle_radius

    def build(rho: float, th: float, ph: float, dl: float, root: bool, u: NDArray[np.float64]) -> State:
        d, v = sampling.feasibility_boundary_transform(
            np.array([rho]), np.array([th]), np.array([ph]), np.array([dl]), np.array([1.0 if root else 0.0]), prm)
        return State(o + d[0], v[0], u)

    return st.builds(build, _finite(-1.0, 1.0).map(lambda e: r * 10.0**e), _angle(), _angle(),
                     relative_offsets(), st.booleans(), _box(6.0))


def _st_aligned(prm: FilterParams, sign: float) -> SearchStrategy[State]:
    o = np.asarray(prm.obstacle_center)
    r = prm.obstacle_radius

    def build(rho: float, th: float, speed: float, u: NDArray[np.float64]) -> State:
        d, v = sampling.aligned_transform(np.array([rho]), np.array([th]), np.array([speed]), sign)
        return State(o + d[0], v[0], u)

    return st.builds(build, _finite(-2.0, 1.0).map(lambda e: r * 10.0**e), _angle(), _finite(0.0, 3.0), _box(6.0))


def _st_dyadic(prm: FilterParams) -> SearchStrategy[State]:
    o = np.asarray(prm.obstacle_center)
    (sd, sv, su), (ld, lv, lu) = sampling.DYADIC_STEPS, sampling.DYADIC_LIMITS

    def ints(limit: int, step: float) -> SearchStrategy[NDArray[np.float64]]:
        k = st.integers(-limit, limit)
        return st.builds(lambda a, b: _vec(a * step, b * step), k, k)

    return st.builds(lambda d, v, u: State(o + d, v, u), ints(ld, sd), ints(lv, sv), ints(lu, su))


_BUILDERS: dict[str, _Builder] = {
    "box": _st_box,
    "safe-boundary": _st_safe_boundary,
    "safeguard-threshold": _st_safeguard,
    "centre": _st_centre,
    "saturation-boundary": _st_saturation,
    "activation-boundary": _st_activation,
    "huge": _st_huge,
    "tiny": _st_tiny,
    "zeros": _st_zeros,
    "feasibility-boundary": _st_feasibility,
    "aligned": lambda prm: _st_aligned(prm, 1.0),
    "anti-aligned": lambda prm: _st_aligned(prm, -1.0),
    "dyadic": _st_dyadic,
}
# Every stratum of the numpy samplers has a strategy (tests/test_strategies.py checks it too).
assert tuple(_BUILDERS) == sampling.STRATA, "cbfverify.strategies is out of step with cbfverify.sampling.STRATA"


def _params(params: FilterParams | None) -> FilterParams:
    if params is None:
        return FilterParams()
    if not isinstance(params, FilterParams):
        raise InvalidArgument(f"params={params!r} must be a FilterParams or None")
    return params


def stratum_states(stratum: str, params: FilterParams | None = None) -> SearchStrategy[State]:
    r"""States of one stratum of :data:`cbfverify.sampling.STRATA`.

    Parameters
    ----------
    stratum
        A name from :data:`cbfverify.sampling.STRATA`, e.g. ``"feasibility-boundary"``
        (states with :math:`b \approx U_{\max}\|A\|`, test (18)) or ``"dyadic"``
        (exactly representable rationals for exact re-checks).
    params
        Filter parameters that place the strata (obstacle, radius, ``eps``, ``u_max``);
        Table I when ``None``.

    Returns
    -------
    SearchStrategy[State]

    Raises
    ------
    InvalidArgument
        For an unknown stratum or a ``params`` that is not a :class:`FilterParams`.

    Examples
    --------
    >>> from fractions import Fraction
    >>> from hypothesis import given, settings
    >>> from cbfverify.strategies import stratum_states
    >>> @settings(max_examples=20, database=None)
    ... @given(stratum_states("dyadic"))
    ... def test_dyadic_is_exact(s):
    ...     # 16 p is an integer: the offsets are multiples of 1/16 (Table I centre at 0)
    ...     assert all(Fraction(float(x)) * 16 == int(16 * x) for x in s.p)
    >>> test_dyadic_is_exact()
    """
    if stratum not in _BUILDERS:
        raise InvalidArgument(f"stratum={stratum!r} must be one of {sampling.STRATA}")
    # At extreme parameters (u_max = 1e300, lam = 1e-300, a radius of 1e200) a stratum's formulas
    # can overflow to inf or NaN: such a "state" is not a state, and a filter that refuses it is
    # right to. Discarded here, so that no test or verify row counts the refusal as a failure.
    return _quiet(_BUILDERS[stratum](_params(params))).filter(_finite_state)


@st.composite
def _quiet(draw: st.DrawFn, strategy: SearchStrategy[State]) -> State:
    # The overflow of such a draw is expected (it is then discarded): no RuntimeWarning for it.
    with np.errstate(all="ignore"):
        return draw(strategy)


def _finite_state(s: State) -> bool:
    return bool(np.isfinite(s.p).all() and np.isfinite(s.v).all() and np.isfinite(s.u_nom).all())


def states(params: FilterParams | None = None, *, strata: Iterable[str] | None = None) -> SearchStrategy[State]:
    """States drawn from the union of ``strata`` (all of :data:`cbfverify.sampling.STRATA` by default).

    Parameters
    ----------
    params
        Filter parameters; Table I when ``None``.
    strata
        Names from :data:`cbfverify.sampling.STRATA`; shrinking prefers the first one.

    Returns
    -------
    SearchStrategy[State]
        Each example is a :class:`State` whose fields are finite float64 arrays of shape ``(2,)``
        (where extreme parameters make a stratum's construction overflow, that example is discarded).

    Raises
    ------
    InvalidArgument
        For an unknown or empty ``strata``.

    Examples
    --------
    >>> from hypothesis import given, settings
    >>> from cbfverify import FilterParams, safety_filter
    >>> from cbfverify.model import ecbf_constraint
    >>> from cbfverify.strategies import states
    >>> prm = FilterParams()
    >>> @settings(max_examples=25, database=None, deadline=None)
    ... @given(states(prm, strata=["safe-boundary", "anti-aligned"]))
    ... def test_half_space(s):
    ...     a, b = ecbf_constraint(s.p, s.v, prm)
    ...     u = safety_filter(s.p, s.v, s.u_nom, prm)
    ...     assert a @ u >= b - 1e-9 * (1 + abs(b))
    >>> test_half_space()
    """
    names = sampling.STRATA if strata is None else tuple(strata)
    if isinstance(strata, str):
        raise InvalidArgument(f"strata={strata!r} must be an iterable of stratum names, not a string")
    if not names:
        raise InvalidArgument("strata must name at least one stratum")
    prm = _params(params)
    return st.one_of(*(stratum_states(s, prm) for s in names))


#: Ranges of the fields :func:`filter_params` draws (all positive and finite, as FilterParams demands).
PARAM_RANGES: dict[str, tuple[float, float]] = {
    "lam": (0.1, 10.0),
    "u_max": (0.1, 10.0),
    "obstacle_radius": (0.1, 5.0),
    # drawn log-uniformly: 1e-14 .. 1e-6 covers "machine-precision small" thresholds (Section II-E)
    "eps": (-14.0, -6.0),
}


def filter_params(**fixed: Any) -> SearchStrategy[FilterParams]:
    """Filter parameters with every field not in ``fixed`` drawn from a sensible positive range.

    Parameters
    ----------
    **fixed
        Values (or strategies) for any of ``lam``, ``u_max``, ``obstacle_center``,
        ``obstacle_radius``, ``eps``. Drawn otherwise: ``lam``, ``u_max`` in
        ``[0.1, 10]``, ``obstacle_radius`` in ``[0.1, 5]``, ``eps`` log-uniform in
        ``[1e-14, 1e-6]``, each centre coordinate in ``[-5, 5]``.

    Returns
    -------
    SearchStrategy[FilterParams]

    Raises
    ------
    InvalidArgument
        For an unknown field name.

    Examples
    --------
    >>> from hypothesis import given, settings
    >>> from cbfverify.strategies import filter_params
    >>> @settings(max_examples=10, database=None)
    ... @given(filter_params(u_max=2.0))
    ... def test_fixed(prm):
    ...     assert prm.u_max == 2.0
    >>> test_fixed()
    """
    known = {"lam", "u_max", "obstacle_center", "obstacle_radius", "eps"}
    unknown = set(fixed) - known
    if unknown:
        raise InvalidArgument(f"unknown FilterParams fields {sorted(unknown)!r}; known: {sorted(known)!r}")

    def field(name: str, default: SearchStrategy[Any]) -> SearchStrategy[Any]:
        if name not in fixed:
            return default
        value = fixed[name]
        return value if isinstance(value, SearchStrategy) else st.just(value)

    lo, hi = PARAM_RANGES["eps"]
    return st.builds(
        FilterParams,
        lam=field("lam", _finite(*PARAM_RANGES["lam"])),
        u_max=field("u_max", _finite(*PARAM_RANGES["u_max"])),
        obstacle_center=field("obstacle_center", st.tuples(_finite(-5.0, 5.0), _finite(-5.0, 5.0))),
        obstacle_radius=field("obstacle_radius", _finite(*PARAM_RANGES["obstacle_radius"])),
        eps=field("eps", _finite(lo, hi).map(lambda e: 10.0**e)),
    )
