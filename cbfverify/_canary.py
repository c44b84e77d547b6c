"""A canary at first use: each compiled entry point is checked against its own Python source once per process.

A content-keyed cache (:mod:`cbfverify._cache`) makes stale compiled code unlikely;
the canary makes it *detected*: the first call of each compiled entry point in a
process runs it on a small fixed set of states (:data:`FILTER_STATES`) that covers
every branch of the filter (safeguard, saturation, active and inactive
projection, the fallback flag, the strict underflow flags, signed zeros, the
overflowed multiplier near the centre at huge speed), and compares every output
bit and every flag with the *same function interpreted by CPython*: the kernel's
``py_func`` with each compiled callee replaced, recursively, by its own
interpreted ``py_func`` and ``math.sqrt`` by numpy's (both correctly rounded).
The inputs are numpy float64 scalars, so CPython evaluates the identical IEEE
operations in the identical order (numba contracts nothing into fused
multiply-adds and does not reassociate without ``fastmath``, which cbfverify never
uses): the compiled result must equal the interpreted one bit for bit. On the
dyadic states of the set (:data:`EXACT_STATES`), where every operation is exact,
the result is also compared with :mod:`cbfverify.formulas` in exact rational
arithmetic, which checks the interpretation itself. Kernels whose outputs are
booleans are also compared where those outputs change (:func:`boundary_probes`): far
from a decision boundary a changed formula decides as the true one does.

A mismatch, or an exception raised by the check, discards the cache of every dispatcher the entry
point reaches (numba's index is flushed) and recompiles them, callees first; if the
entry point still disagrees (or fails), :class:`~cbfverify.errors.VerificationError` is raised, and again
on every later call. The generated C library (:mod:`cbfverify.codegen`) is checked
the same way against the interpreted kernel, by :func:`c_library_problem`.

Entry points covered: the batch kernels of :mod:`cbfverify._kernels`
(``filter_batch`` strict and moderate, ``saturate_batch``, ``ecbf_batch``,
``feasibility_batch``, ``nominal_pd_batch``), each scalar filter of
:func:`cbfverify.scalar_filter`, the C library, and every other module-level kernel
that Python code calls (:data:`ENTRY_POINTS`: the Monte Carlo loop, the intersample
minimum and enclosure, the several-obstacle rows and selection, the conformance
bounds, the sweep kernels), each on its own small fixed input and checked by one
:func:`ensure` call at its call site. :func:`classify` sorts any set of dispatchers
into canaried entry points, callees compiled into one, :data:`EXEMPT` (with a reason)
and uncovered; tests/test_canary.py and the ``kernel-canary`` row require the last to
be empty for every dispatcher of the package. :func:`status` is what
:func:`cbfverify._cache.build_info` reports.
"""

from __future__ import annotations

import functools
import math
import threading
import types
from collections.abc import Callable, Sequence
from fractions import Fraction
from typing import Any

import numpy as np
from numba.core.dispatcher import Dispatcher

from cbfverify.errors import VerificationError

__all__ = ["ENTRY_POINTS", "EXACT_STATES", "EXEMPT", "FAMILIES", "FAST_ROWS_STATES", "FILTER_STATES", "classify",
           "ensure", "first_use", "interpreted", "run_all", "status"]

# (p, v, u_nom): p relative to the obstacle centre in units of r, v in units of r * lam,
# u_nom in units of u_max. With Table I parameters (lam = 1, u_max = 2, centre 0, r = 1,
# eps = 1e-10) p and v are absolute and u_nom is twice the value written. The comment
# says which branch each state covers (with Table I parameters).
FILTER_STATES: tuple[tuple[tuple[float, float], tuple[float, float], tuple[float, float]], ...] = (
    ((-2.0, 0.0), (1.0, 0.0), (0.5, 0.0)),      # projection active, unsaturated (exact: mu = 7/16)
    ((-2.0, 0.0), (1.0, 0.0), (0.0, 2.0)),      # saturated by exactly 1/2, then projected (exact)
    ((2.0, 0.0), (0.0, 0.0), (0.5, 0.0)),       # projection inactive, mu < 0 (exact)
    ((0.5, 0.0), (0.0, 0.0), (0.0, 0.0)),       # zero command inside the obstacle: projected (exact)
    ((-1.5, 0.2), (1.0, 0.0), (1.5, 0.3)),      # generic: saturated and projected, rounded
    ((1.2, -0.7), (-0.3, 0.9), (-0.2, 0.1)),    # generic, unsaturated
    ((1e-6, 0.0), (0.5, 0.5), (0.15, -0.2)),    # safeguard fires: ||A||^2 = 4e-12 < eps
    ((5e-6, 1e-7), (0.1, 0.0), (3.0, 4.0)),     # at the safeguard threshold, saturated
    ((1.9e-5, 0.0), (1.1e151, 0.0), (0.5, 0.5)),  # centre at huge speed: the multiplier overflows to -inf
    ((-0.0, 3.0), (-0.0, 0.0), (-0.0, -0.0)),   # signed zeros
    ((1e200, 0.0), (1.0, 0.0), (0.0, 0.0)),     # ||A||^2 overflows: flagged for the fallback
    ((1e-200, 0.0), (0.0, 0.0), (5e-171, 0.0)),  # underflowed squares: flagged by the strict kernel only
    ((3.0, 1.0), (1e-160, -1e-160), (1e155, 1e155)),  # ||u||^2 overflows: flagged
)
#: Indices of :data:`FILTER_STATES` on which every float operation is exact (Table I parameters).
EXACT_STATES: tuple[int, ...] = (0, 1, 2, 3)

_TABLE_I = (1.0, 2.0, 0.0, 0.0, 1.0, 1e-10)  # lam, u_max, ox, oy, r, eps
_BIG = 1.7976931348623157e308  # the largest finite float64

_LOCK = threading.RLock()
_STATUS: dict[str, str] = {}
_FAILURES: dict[str, str] = {}  # entry point -> the mismatch that made it fail
_ERRORS: dict[str, Exception] = {}  # entry point -> the exception its failing check raised, if any


def status() -> dict[str, str]:
    """Entry point -> ``"passed"``, ``"recompiled"`` (passed after a recompilation) or ``"failed"``.

    The scalar filters of every parameter set are summarised as one ``scalar_filter`` entry.
    """
    return {k: v for k, v in _STATUS.items() if not k.startswith("scalar_filter(")}


def record(name: str, outcome: str) -> None:
    """Record the outcome of a canary run elsewhere (the C library's self-check in :mod:`cbfverify.codegen`)."""
    if _STATUS.get(name) not in ("failed", "recompiled"):
        _STATUS[name] = outcome


class _NumpyMath:
    """``math`` for the interpreted kernels: the correctly rounded ``sqrt`` on numpy float64 scalars.

    numpy scalars divide by zero and overflow as IEEE arithmetic does (as the
    kernels, compiled with ``error_model='numpy'``, do); Python floats would raise.
    """

    sqrt = staticmethod(np.sqrt)

    def __getattr__(self, name: str) -> Any:
        return getattr(math, name)


_NPMATH = _NumpyMath()
# id -> (the dispatcher, its interpretation); the dispatcher is kept so that its id is not reused.
_INTERPRETED: dict[int, tuple[Any, Callable[..., Any]]] = {}


class _ModuleProxy:
    """A cbfverify module seen from an interpreted kernel: its dispatchers interpreted (``_kernels.filter_one``)."""

    def __init__(self, module: types.ModuleType) -> None:
        self._module = module

    def __getattr__(self, name: str) -> Any:
        return _swap(getattr(self._module, name))


def _swap(value: Any) -> Any:
    if isinstance(value, Dispatcher):
        return interpreted(value)
    if isinstance(value, types.ModuleType) and value.__name__.startswith("cbfverify"):
        return _ModuleProxy(value)
    if value is math:
        return _NPMATH
    if value is math.sqrt:
        return np.sqrt
    if isinstance(value, float) and not isinstance(value, np.floating):
        return np.float64(value)
    return value


def interpreted(dispatcher: Any) -> Callable[..., Any]:
    """The dispatcher's Python function, with compiled callees (globals and closure) interpreted too."""
    key = id(dispatcher)
    if key in _INTERPRETED and _INTERPRETED[key][0] is dispatcher:
        return _INTERPRETED[key][1]
    fn = dispatcher.py_func
    env = dict(fn.__globals__)
    for name in _names(fn.__code__):
        if name in env:
            env[name] = _swap(env[name])
    closure = None
    if fn.__closure__:
        closure = tuple(types.CellType(_swap(c.cell_contents)) for c in fn.__closure__)
    clone = types.FunctionType(fn.__code__, env, fn.__name__, fn.__defaults__, closure)
    _INTERPRETED[key] = (dispatcher, clone)
    return clone


def _names(code: types.CodeType) -> set[str]:
    out = set(code.co_names)
    for const in code.co_consts:
        if isinstance(const, types.CodeType):
            out |= _names(const)
    return out


def _reachable(dispatcher: Any) -> list[Any]:
    """Every dispatcher ``dispatcher`` calls, transitively, callees before callers (itself last)."""
    order: list[Any] = []
    seen: set[int] = set()

    def visit(d: Any) -> None:
        if id(d) in seen:
            return
        seen.add(id(d))
        fn = d.py_func
        names = _names(fn.__code__)
        values = [fn.__globals__.get(n) for n in names]
        values += [c.cell_contents for c in (fn.__closure__ or ())]
        # A compiled callee reached as a module attribute (``_kernels.filter_one(...)``).
        values += [getattr(m, n, None) for m in list(values) if isinstance(m, types.ModuleType)
                   and m.__name__.startswith("cbfverify") for n in names]
        for val in values:
            if isinstance(val, Dispatcher):
                visit(val)
        order.append(d)

    visit(dispatcher)
    return order


def discard_and_recompile(dispatcher: Any) -> None:
    """Flush the disk cache of every dispatcher ``dispatcher`` reaches and recompile them, callees first."""
    for d in _reachable(dispatcher):
        cache = getattr(d, "_cache", None)
        if cache is not None:
            try:
                cache.flush()
            except OSError:
                pass  # a read-only cache: the recompiled code is then used from memory only
        if d.signatures:
            d.recompile()


def first_use(name: str, check: Callable[[], str | None], recompile: Callable[[], None]) -> None:
    """Run the canary ``check`` of entry point ``name`` unless it already ran in this process.

    ``check`` returns a description of the first mismatch, or ``None``. On a mismatch,
    ``recompile`` is called and ``check`` runs again.

    Raises
    ------
    VerificationError
        If the entry point still disagrees after recompiling (and on every later call).
    """
    state = _STATUS.get(name)
    if state in ("passed", "recompiled"):
        return
    with _LOCK:
        state = _STATUS.get(name)
        if state is None:
            problem, first_error = _run_check(check)
            if problem is None:
                _STATUS[name] = "passed"
                return
            recompile()
            again, error = _run_check(check)
            if again is None:
                _STATUS[name] = "recompiled"
                from cbfverify._cache import warn_once

                what = ("could not be loaded or run" if first_error is not None else
                        "disagreed with its own Python source")
                warn_once(f"cbfverify: the cached compiled {name} {what} ({problem}); its cache was discarded and "
                          "it was recompiled, which agrees with its own Python source")
                return
            _STATUS[name] = "failed"
            _FAILURES[name] = again
            if error is not None:
                _ERRORS[name] = error
        if _STATUS[name] == "failed":
            what = ("still fails" if name in _ERRORS else
                    "disagrees with its own Python source (cbfverify.formulas)")
            raise VerificationError(
                f"the compiled {name} {what} after its cache was discarded and it was recompiled: "
                f"{_FAILURES[name]}; refusing to run it. Report this as a bug with `cbfverify verify --check cache` "
                "output") from _ERRORS.get(name)



def _run_check(check: Callable[[], str | None]) -> tuple[str | None, Exception | None]:
    """``check()``, with an exception it raises turned into a mismatch: (description or None, the exception).

    The canary's first call of a kernel is where numba first loads its cache entry, and a
    corrupted or truncated entry (index or data file) raises whatever unpickling garbage raises:
    ``UnpicklingError``, ``EOFError``, ``ValueError``, ``TypeError``, ``AttributeError``,
    ``ImportError``, ... no narrower list is complete. Any ``Exception`` is therefore handled as a
    stale result: the cache is discarded and the kernel recompiled from its source, which is
    harmless when the cause lies elsewhere (a compile error, a bug of the canary's own): it
    recurs on the second check and is raised as ``VerificationError``, chained to it.
    ``MemoryError`` is not a property of the cache and propagates; ``BaseException`` outside
    ``Exception`` (``KeyboardInterrupt``, ``SystemExit``) is never caught.
    """
    try:
        return check(), None
    except MemoryError:
        raise
    except Exception as exc:  # any exception a corrupted cache entry can raise (see the docstring)
        return f"raised {type(exc).__module__}.{type(exc).__qualname__}: {exc}", exc


def _reset_for_tests(name: str | None = None) -> None:
    with _LOCK:
        if name is None:
            _STATUS.clear()
            _FAILURES.clear()
            _ERRORS.clear()
            _ENSURED.clear()
        else:
            _STATUS.pop(name, None)
            _FAILURES.pop(name, None)
            _ERRORS.pop(name, None)
            _ENSURED.difference_update(f for f, names in FAMILIES.items() if name in names or name == f)


# ---- the states, as arrays ------------------------------------------------------------------------------


def filter_arrays(lam: float, u_max: float, ox: float, oy: float,
                  r: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """:data:`FILTER_STATES` as ``(N, 2)`` arrays ``p, v, u_nom`` scaled to the parameters.

    Every value is finite: a unit or a scaled value beyond float64 (extreme parameters, such as
    ``lam = r = 1e300``) is clamped to the largest finite float of its sign. Unclamped, the velocity
    unit ``r lam`` would be infinite, ``0 * inf`` NaN, and every state non-finite: an input the
    filter refuses, so a canary of nothing. Clamped, the states are the most extreme finite inputs
    of their branch (mostly the overflow flag, which is what such parameters reach).
    """
    raw = np.array(FILTER_STATES, dtype=np.float64)
    with np.errstate(over="ignore"):
        v_unit = min(r * lam, _BIG)  # a Python float product: inf on overflow, no warning
        p = np.clip(raw[:, 0] * r, -_BIG, _BIG)
        # A zero centre coordinate is not added, so that a signed zero stays signed.
        if ox != 0.0:
            p[:, 0] += ox
        if oy != 0.0:
            p[:, 1] += oy
        p = np.clip(p, -_BIG, _BIG)
        v = np.clip(raw[:, 1] * v_unit, -_BIG, _BIG)
        u = np.clip(raw[:, 2] * u_max, -_BIG, _BIG)
    return np.ascontiguousarray(p), np.ascontiguousarray(v), np.ascontiguousarray(u)


def _canonical(a: Any) -> Any:
    """``a`` with every NaN replaced by the one quiet NaN (a float array; anything else unchanged).

    IEEE 754 leaves a NaN result's sign and payload open: x86's 0 * inf is the negative "default
    NaN", numpy's may be positive, and the compiler may reorder operations that pick one. A kernel
    and its source agree when both give NaN (a review: a mutant whose kernel and source both gave
    NaN was reported as "compiled nan, Python source nan"); every other bit is compared.
    """
    a = np.asarray(a)
    if a.dtype.kind in "fc" and np.isnan(a).any():
        a = np.where(np.isnan(a), np.array(np.nan, dtype=a.dtype), a)
    return a


def _bits(*arrays: Any) -> list[bytes]:
    return [np.ascontiguousarray(_canonical(a)).tobytes() for a in arrays]


def compare_kernel(dispatcher: Any, args: Sequence[Any], labels: Sequence[Any] = FILTER_STATES) -> str | None:
    """Run ``dispatcher`` and its interpretation on copies of ``args``; describe the first difference.

    Every array argument (inputs and outputs) and the return value are compared bit for bit.
    ``labels[i]`` names state ``i`` in the description (the canary states by default).
    """
    a1 = [np.copy(a) if isinstance(a, np.ndarray) else a for a in args]
    a2 = [np.copy(a) if isinstance(a, np.ndarray) else np.float64(a) if isinstance(a, float) else a for a in args]
    got = dispatcher(*a1)
    with np.errstate(all="ignore"):
        want = interpreted(dispatcher)(*a2)
    if _bits(np.asarray(got)) != _bits(np.asarray(want)):
        return f"{_label(dispatcher)} returned {got!r}, its Python source {want!r}"
    for k, (x, y) in enumerate(zip(a1, a2, strict=True)):
        if isinstance(x, np.ndarray) and isinstance(y, np.ndarray) and _bits(x) != _bits(y):
            xc, yc = np.ascontiguousarray(_canonical(x)), np.ascontiguousarray(_canonical(y))
            rows = np.flatnonzero(np.any(np.atleast_2d(xc.reshape(len(xc), -1).view(np.uint8)
                                                       != yc.reshape(len(yc), -1).view(np.uint8)), axis=1))
            i = int(rows[0]) if len(rows) else 0
            state = labels[i] if i < len(labels) else ""
            return (f"{_label(dispatcher)} argument {k}, state {i} {state}: "
                    f"compiled {x[i].tolist()!r}, Python source {y[i].tolist()!r}")
    return None


def _label(dispatcher: Any) -> str:
    return f"{dispatcher.py_func.__module__}.{dispatcher.py_func.__qualname__}"


# ---- boolean outputs: probes at the decision boundaries ----------------------------------------------------
# A kernel whose outputs are booleans (a decision, a flag) hides a changed formula on every
# state far from its decision boundary: test (18) with 3 lambda for 4 lambda decides the 13
# filter states as the true test does. Such kernels are also probed along one-parameter
# families of states that cross their boundaries: the *compiled* kernel is bisected (on the
# bit patterns of a positive float parameter, so at most 64 steps) to adjacent floats t-, t+
# where its outputs change, and the canary then compares it with its interpretation at both,
# and at the ends of the family. Whatever the compiled code computes, this is sound: if its
# boundary is not the source's (to within one ulp of t), the interpretation decides t- and t+
# alike while the compiled kernel does not, so one of them differs; and a compiled kernel
# with no boundary in the family differs at one of its ends. The bisection costs compiled
# calls only (microseconds); the interpretation runs on the few probes.


def boundary_probes(decide: Callable[[np.ndarray], np.ndarray], lo: np.ndarray, hi: np.ndarray,
                    flips: int = 3, sections: int = 32) -> np.ndarray:
    """Probe parameters of ``len(lo)`` one-parameter families: their ends and both sides of each change found.

    Parameters
    ----------
    decide
        ``t`` (shape ``(n, q)``, positive floats) -> the boolean outputs of the compiled kernel on
        the state of family ``i`` at each ``t[i, j]``, shape ``(n, q, m)``.
    lo, hi
        The families' ends, ``0 < lo < hi``.
    flips
        How many successive changes to look for in each family, from ``lo`` towards ``hi``.
    sections
        Points per step of the search: each compiled call narrows the interval ``sections``-fold.

    Returns
    -------
    ndarray, shape ``(n, 2 + 2 * flips)``
        ``lo``, ``hi``, then for each change the adjacent floats on either side of it (a family
        with fewer changes repeats ``hi``).
    """
    lo = np.ascontiguousarray(lo, dtype=np.float64)
    hi = np.ascontiguousarray(hi, dtype=np.float64)
    n = len(lo)
    rows = np.arange(n)
    frac = np.arange(1, sections) / sections
    top = hi.view(np.int64)
    a = lo.view(np.int64).copy()
    ends = decide(np.stack([lo, hi], axis=1))
    ra, rtop = ends[:, 0], ends[:, 1]
    probes = [lo, hi]
    for _ in range(flips):
        live = np.any(rtop != ra, axis=1)
        b = top.copy()
        # Invariant: the outputs at a are ra, those at b are not (positive floats order as their bits).
        while True:
            gap = b - a
            open_ = live & (gap > 1)
            if not open_.any():
                break
            pts = np.minimum(a[:, None] + np.maximum((gap[:, None] * frac).astype(np.int64), 1), b[:, None])
            differs = np.any(decide(pts.view(np.float64)) != ra[:, None, :], axis=2)
            j = np.where(differs.any(axis=1), differs.argmax(axis=1), len(frac))  # the first that differs
            b = np.where(open_ & (j < len(frac)), pts[rows, np.minimum(j, len(frac) - 1)], b)
            a = np.where(open_ & (j > 0), pts[rows, np.maximum(j - 1, 0)], a)
        a = np.where(live, a, top)
        b = np.where(live, b, top)
        probes += [a.view(np.float64), b.view(np.float64)]
        a = b  # the next change, from the far side of this one
        ra = decide(a.view(np.float64)[:, None])[:, 0]
    return np.stack(probes, axis=1)


#: Parameter sets ``(lam, u_max, ox, oy, r)`` of the boundary probes, several magnitudes apart;
#: none has a unit ``lam`` or ``u_max``, which would hide a changed power or factor of them.
BOUNDARY_PARAMS: tuple[tuple[float, float, float, float, float], ...] = (
    (1.0, 2.0, 0.0, 0.0, 1.0),                  # Table I
    (0.37, 0.83, 1.7, -2.3, 0.61),
    (2.9e3, 4.1e5, -3.3e4, 1.2e4, 17.0),
    (3.1e-3, 7.3e-7, 2.1e-2, 5.3e-3, 2.3e-4),
)
# (|d| / r, direction of d, angle of v off the head-on approach): candidate geometries, |d| / r
# outside the obstacle in units of max(1, U / (lam^2 r)) (where lam^2 |d|^2 is comparable with
# 2 U |d|, so that test (18) can be crossed); the first ones crossable give up to eight roots.
_BOUNDARY_GEOMETRY: tuple[tuple[float, float, float], ...] = (
    (0.6, 0.7, 0.3), (1.5, 2.3, 0.2), (3.0, -1.1, 0.9), (10.0, 4.0, 0.5), (40.0, -2.6, 0.1),
)


def _feasibility_roots(lam: float, u_max: float, ox: float, oy: float,
                       r: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """States ``p``, velocity directions ``w`` and speeds ``s`` (rounded) where ``v = s w`` meets test (18).

    With ``v = s w`` the margin ``U ||A|| - b`` is ``2 s^2 |w|^2 + 4 lam s d.w + lam^2 (|d|^2 - r^2)
    + 2 U |d|``, a quadratic in ``s``: each geometry where its minimum is negative gives its two
    roots (up to eight states), every term of ``b`` of comparable size there.
    """
    ps, ws, roots = [], [], []
    unit = max(1.0, u_max / (lam * lam * r))
    for rho, theta, alpha in _BOUNDARY_GEOMETRY:
        rho = rho * unit if rho > 1.0 else rho
        p = np.array([ox + rho * r * math.cos(theta), oy + rho * r * math.sin(theta)])
        w = -np.array([math.cos(theta + alpha), math.sin(theta + alpha)])
        d = p - (ox, oy)
        dw, w2 = float(d @ w), float(w @ w)
        const = lam * lam * (float(d @ d) - r * r) + 2.0 * u_max * math.sqrt(float(d @ d))
        vertex = -lam * dw / w2
        low = const - 2.0 * lam * lam * dw * dw / w2
        if not (vertex > 0.0 and low < -1e-3 * abs(const)):
            continue
        half = math.sqrt(-low / (2.0 * w2))
        for root in (vertex + half, vertex - half):
            if root > 0.0:
                ps.append(p)
                ws.append(w)
                roots.append(root)
        if len(ps) >= 8:
            break
    return np.array(ps), np.array(ws), np.array(roots)


# The probes' families span s (1 -+ 2**-30) about each computed root (which is accurate to far
# better): wide enough to hold the flagged band of the rounding-error test on either side of the
# decision, narrow enough for ~24 bisection steps per change. A formula that moves the
# boundary farther shows at the ends. The ladder adds states decided either way.
_BRACKET = 2.0**-30
_LADDER = (2.0**-3, 2.0**-12, 2.0**-21)


def probe_call(kernel: Any, lo: np.ndarray, hi: np.ndarray, make_args: Callable[[np.ndarray, int], tuple[Any, ...]],
               outputs: Sequence[int], flips: int = 3, ladder: bool = True) -> tuple[Any, ...]:
    """The arguments of ``kernel`` at the boundary probes of its families (:func:`boundary_probes`) and a ladder.

    ``make_args(t, q)`` builds a call on ``len(lo) * q`` states, family ``i``'s ``q`` states at
    rows ``i q`` to ``i q + q - 1`` with the parameters ``t`` (flat, in that order); ``outputs``
    are the positions of its boolean output arrays. With ``ladder``, each family also gets the
    parameters ``sqrt(lo hi) (1 -+ x)`` for ``x`` in ``_LADDER``, decided either way.
    """
    n = len(lo)

    def decide(t: np.ndarray) -> np.ndarray:
        q = t.shape[1]
        args = make_args(np.ascontiguousarray(t).ravel(), q)
        kernel(*args)
        return np.stack([args[k] for k in outputs], axis=1).reshape(n, q, len(outputs))

    t = boundary_probes(decide, lo, hi, flips)
    if ladder:
        mid = np.sqrt(lo * hi)[:, None]
        t = np.hstack([t, mid * np.array([1.0 + x for x in _LADDER] + [1.0 - x for x in _LADDER])])
    return make_args(np.ascontiguousarray(t).ravel(), t.shape[1])


def _speeds(p: np.ndarray, w: np.ndarray) -> Callable[[np.ndarray, int], tuple[np.ndarray, np.ndarray]]:
    # The states of the families v = s w at p: positions and velocities for the flat speeds s.
    def states(s: np.ndarray, q: int) -> tuple[np.ndarray, np.ndarray]:
        return np.repeat(p, q, axis=0), np.ascontiguousarray(np.repeat(w, q, axis=0) * s[:, None])

    return states


def _feasibility_boundary_calls(kernel: Any) -> list[tuple[Any, ...]]:
    """The arguments of ``kernel`` (``_feasibility_batch_nb``) at its boundary probes, one call per parameter set."""
    calls = []
    # Two of the sets, far apart in magnitude and with no unit lam or u_max: each set is one more
    # compiled bisection (~2 ms of numpy around its calls), and the canary's budget is per process.
    for prm in (BOUNDARY_PARAMS[1], BOUNDARY_PARAMS[2]):
        p, w, root = _feasibility_roots(*prm)
        states = _speeds(p, w)

        def make_args(s: np.ndarray, q: int, states: Any = states, prm: tuple[float, ...] = prm) -> tuple[Any, ...]:
            pq, vq = states(s, q)
            return (pq, vq, np.zeros(len(s), dtype=np.bool_), np.zeros(len(s), dtype=np.bool_), *prm)

        calls.append(probe_call(kernel, root * (1.0 - _BRACKET), root * (1.0 + _BRACKET), make_args, (2, 3)))
    return calls


def _multi_boundary_families() -> list[tuple[tuple[float, float, float, float, float], np.ndarray, np.ndarray,
                                             np.ndarray, np.ndarray, np.ndarray]]:
    """Per parameter set ``(lam, u_max, ox, oy, r)``: the families of test (18) with a second obstacle far off.

    ``(prm, p, w, root, centres, radii)``, at two of :data:`BOUNDARY_PARAMS` and two of their
    families (the interpreted kernels cost ~0.1 ms per state). The second obstacle (radius r, some thousand radii
    away, left behind by every family) constrains nothing near the first one's boundary: there
    the state is feasible with the actuation disk exactly where test (18) holds for the first
    (the half-plane's point of least norm has the norm b / ||A||), so ``multi_feasible``'s
    kernels cross their decision there.
    """
    out = []
    for prm in (BOUNDARY_PARAMS[1], BOUNDARY_PARAMS[3]):
        lam, u_max, ox, oy, r = prm
        p, w, root = (a[:2] for a in _feasibility_roots(*prm))  # the two roots of one geometry
        far = 1e3 * r * max(1.0, u_max / (lam * lam * r))
        centres = np.array([[ox, oy], [ox - 0.6 * far, oy + 0.8 * far]])
        out.append((prm, p, w, root, centres, np.array([r, r])))
    return out


def _multi_boundary_calls(kernel: Any, outputs: tuple[int, ...],
                          args_of: Callable[..., tuple[Any, ...]]) -> list[tuple[Any, ...]]:
    """``kernel``'s boundary probes (:func:`probe_call`) on each family of :func:`_multi_boundary_families`.

    ``args_of(pq, vq, centres, radii, lam, u_max)`` builds the kernel's arguments for the states
    ``pq, vq`` of a family; ``outputs`` are the positions of its boolean outputs.
    """
    calls = []
    for (lam, u_max, _ox, _oy, _r), p, w, root, centres, radii in _multi_boundary_families():
        states = _speeds(p, w)

        def make_args(s: np.ndarray, q: int, states: Any = states, centres: np.ndarray = centres,
                      radii: np.ndarray = radii, lam: float = lam, u_max: float = u_max) -> tuple[Any, ...]:
            pq, vq = states(s, q)
            return args_of(pq, vq, centres, radii, lam, u_max)

        calls.append(probe_call(kernel, root * (1.0 - _BRACKET), root * (1.0 + _BRACKET), make_args, outputs,
                                ladder=False))
    return calls


def _multi_rows_boundary_calls() -> list[tuple[Any, ...]]:
    # multi_rows' feasibility-only variant with the disk (outputs yes, no: booleans only).
    from cbfverify import _multi_kernels, multi

    eps = _TABLE_I[5]

    def args_of(pq: np.ndarray, vq: np.ndarray, centres: np.ndarray, radii: np.ndarray, lam: float,
                u_max: float) -> tuple[Any, ...]:
        n, k = len(pq), len(radii)
        return (pq, vq, np.zeros((n, 2)), centres, radii, lam, u_max, eps, True, True, multi._LO, multi._HI,
                multi._CERT_FACTOR, multi._EXACT_REL, multi._GAMMA_B, multi._U, np.zeros((n, 2)),
                np.zeros(n, np.bool_), np.zeros(n, np.bool_), np.zeros(n, np.bool_), np.zeros(n),
                np.zeros((n, k), np.bool_), np.zeros(n, np.bool_))

    return _multi_boundary_calls(_multi_kernels.multi_rows, (17, 18), args_of)


def _feasible_rows_boundary_calls() -> list[tuple[Any, ...]]:
    # feasible_rows (outputs out, flag: booleans only) on fast_rows' answers for the target 0, with
    # the disk (without it these states are all feasible); fast_rows is compiled (canaried before
    # it in its family).
    from cbfverify import _multi_disk, _multi_fast, multi

    eps = _TABLE_I[5]

    def args_of(pq: np.ndarray, vq: np.ndarray, centres: np.ndarray, radii: np.ndarray, lam: float,
                u_max: float) -> tuple[Any, ...]:
        n, k = len(pq), len(radii)
        uo, bnd, flag = np.zeros((n, 2)), np.zeros(n), np.zeros(n, np.bool_)
        _multi_fast.fast_rows(pq, vq, np.zeros((n, 2)), centres, radii, lam, u_max, eps, multi._LO,
                              multi._HI, multi._CERT_FACTOR, multi._EXACT_REL, multi._GAMMA_B, multi._U, True,
                              _multi_fast.DEPTH_FULL, uo, bnd, np.zeros((n, k), np.bool_), flag)
        # norm_bound True: with the disk (without it these states are all feasible).
        return (pq, vq, centres, radii, lam, u_max, eps, multi._CERT_FACTOR, multi._GAMMA_B, multi._U,
                True, uo, bnd, flag, np.zeros(n, np.bool_))

    return _multi_boundary_calls(_multi_disk.feasible_rows, (13, 14), args_of)


def _sign_unsure_boundary_calls() -> list[tuple[Any, ...]]:
    # sign_unsure (output unsure: booleans only) with h crossing rel * scale, for each state not
    # flagged, at two (centre, radius, dt): |h| from 2**-1074 to 1e300.
    from cbfverify import intersample

    p, v, u = _intersample_states()
    rel = intersample._SIGN_ULPS * intersample._U
    calls = []
    for ox, oy, r, dt in ((0.0, 0.0, 1.0, 0.5), (0.3, -0.7, 1.7, 0.37)):

        def make_args(h: np.ndarray, q: int, ox: float = ox, oy: float = oy, r: float = r,
                      dt: float = dt) -> tuple[Any, ...]:
            n = len(h)
            return (np.repeat(p, q, axis=0), np.repeat(v, q, axis=0), np.repeat(u, q, axis=0), h,
                    np.zeros(n, dtype=np.bool_), np.zeros(n, dtype=np.bool_), ox, oy, r, dt, rel)

        lo, hi = np.full(len(p), 5e-324), np.full(len(p), 1e300)
        calls.append(probe_call(entry_dispatcher("intersample.sign_unsure"), lo, hi, make_args, (4, 5), flips=1))
    return calls


# ---- the batch kernels of cbfverify._kernels --------------------------------------------------------------


def _exact_filter_problem(out: np.ndarray) -> str | None:
    # On the dyadic states every operation is exact: the output is the rational value of
    # the formulas, norm included (|u| = 1 or 4 or 0 there).
    from cbfverify import formulas

    lam, u_max, ox, oy, r, eps = (Fraction(x) for x in _TABLE_I)
    for i in EXACT_STATES:
        (px, py), (vx, vy), (ux, uy) = (tuple(Fraction(c) for c in vec) for vec in FILTER_STATES[i])
        ux, uy = ux * u_max, uy * u_max
        n2 = ux * ux + uy * uy
        norm = Fraction(math.isqrt(n2.numerator), math.isqrt(n2.denominator))
        if norm * norm != n2:
            return f"canary state {i} is not exact (|u|^2 = {n2})"
        want = formulas.filter_components(px, py, vx, vy, ux, uy, norm, lam, u_max, ox, oy, r, eps)
        if (Fraction(float(out[i, 0])), Fraction(float(out[i, 1]))) != tuple(want):
            return f"state {i}: {out[i].tolist()} != exact {[str(w) for w in want]}"
    return None


def _filter_check(kernel: Any) -> Callable[[], str | None]:
    def check() -> str | None:
        p, v, u = filter_arrays(*_TABLE_I[:5])
        n = len(p)
        args = (p, v, u, np.zeros((n, 2)), np.zeros(n, dtype=np.bool_), *_TABLE_I)
        problem = compare_kernel(kernel, args)
        if problem is None:
            out, flags = np.zeros((n, 2)), np.zeros(n, dtype=np.bool_)
            kernel(p, v, u, out, flags, *_TABLE_I)
            problem = _exact_filter_problem(out)
        return problem

    return check


def _simple_check(kernel: Any, make_args: Callable[[], tuple[Any, ...]]) -> Callable[[], str | None]:
    return lambda: compare_kernel(kernel, make_args())


def _kernel_entries() -> dict[str, tuple[Any, Callable[[], str | None]]]:
    from cbfverify import _kernels as k

    lam, u_max, ox, oy, r, _eps = _TABLE_I

    def pv() -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        return filter_arrays(lam, u_max, ox, oy, r)

    def sat_args() -> tuple[Any, ...]:
        u = pv()[2]
        return (u, np.zeros_like(u), np.zeros(len(u), dtype=np.bool_), u_max)

    def ecbf_args() -> tuple[Any, ...]:
        p, v, _ = pv()
        n = len(p)
        return (p, v, np.zeros((n, 2)), np.zeros(n), np.zeros(n, dtype=np.bool_), lam, ox, oy, r)

    def feas_check() -> str | None:
        # The 13 filter states (the flags' branches), then the boundary of test (18) at several
        # parameter sets: the kernel's outputs are booleans, which a changed formula leaves alone
        # on any state far from that boundary.
        p, v, _ = pv()
        n = len(p)
        problem = compare_kernel(k._feasibility_batch_nb, (p, v, np.zeros(n, dtype=np.bool_),
                                                           np.zeros(n, dtype=np.bool_), lam, u_max, ox, oy, r))
        if problem is not None:
            return problem
        for args in _feasibility_boundary_calls(k._feasibility_batch_nb):
            problem = compare_kernel(k._feasibility_batch_nb, args, labels=())
            if problem is not None:
                return f"at the boundary of test (18), parameters {args[4:]}: {problem}"
        return None

    def pd_args() -> tuple[Any, ...]:
        p, v, u = pv()
        return (p, v, u, np.zeros_like(p), 1.0, 2.0)

    return {
        "filter_batch(strict)": (k._filter_batch_strict_nb, _filter_check(k._filter_batch_strict_nb)),
        "filter_batch(moderate)": (k._filter_batch_moderate_nb, _filter_check(k._filter_batch_moderate_nb)),
        "saturate_batch": (k._saturate_batch_nb, _simple_check(k._saturate_batch_nb, sat_args)),
        "ecbf_batch": (k._ecbf_batch_nb, _simple_check(k._ecbf_batch_nb, ecbf_args)),
        "feasibility_batch": (k._feasibility_batch_nb, feas_check),
        "nominal_pd_batch": (k._nominal_pd_batch_nb, _simple_check(k._nominal_pd_batch_nb, pd_args)),
    }


_ENTRIES: dict[str, tuple[Any, Callable[[], str | None]]] | None = None


def kernel_first_use(name: str) -> None:
    """The canary of the batch kernel ``name`` of :mod:`cbfverify._kernels` (a key of its entry table)."""
    global _ENTRIES
    if _STATUS.get(name) in ("passed", "recompiled"):
        return
    if _ENTRIES is None:
        _ENTRIES = _kernel_entries()
    kernel, check = _ENTRIES[name]
    first_use(name, check, lambda: discard_and_recompile(kernel))


def kernel_names() -> tuple[str, ...]:
    """The batch-kernel entry points the canary covers."""
    return ("filter_batch(strict)", "filter_batch(moderate)", "saturate_batch", "ecbf_batch",
            "feasibility_batch", "nominal_pd_batch")


# ---- the scalar path --------------------------------------------------------------------------------------


def scalar_problem(fn: Any, params: Any) -> str | None:
    """Compare a compiled scalar filter (:func:`cbfverify.scalar_filter`) with its interpretation."""
    ox, oy = params.obstacle_center
    p, v, u = filter_arrays(params.lam, params.u_max, ox, oy, params.obstacle_radius)
    py_fn = interpreted(fn)
    for i in range(len(p)):
        args = (*p[i], *v[i], *u[i])
        if not all(math.isfinite(x) for x in args):
            continue  # scaled out of range by extreme parameters: an input error, not a branch
        got = fn(*(float(x) for x in args))
        with np.errstate(all="ignore"):
            want = py_fn(*(np.float64(x) for x in args))
        if _bits(np.asarray(got, dtype=np.float64)) != _bits(np.asarray(want, dtype=np.float64)):
            return f"scalar filter on state {i} {args}: compiled {got!r}, Python source {want!r}"
    return None


def scalar_first_use(fn: Any, params: Any) -> None:
    """The canary of one compiled scalar filter (each parameter set compiles its own)."""
    name = f"scalar_filter({params!r})"
    first_use(name, lambda: scalar_problem(fn, params), lambda: discard_and_recompile(fn))
    # Reported once under a short name: every scalar filter of the process passed so far.
    record("scalar_filter", _STATUS[name])


# ---- the C library ----------------------------------------------------------------------------------------


def c_library_problem(raw: Callable[..., int], params: Any) -> str | None:
    """Compare a C library's batch loop ``raw(p, v, u, out, flags)`` with the interpreted reference kernel.

    Outputs of unflagged states and every flag must equal those of
    :func:`cbfverify._kernels.filter_one` (strict or moderate, as the C flag
    mirrors) interpreted on the same states.
    """
    from cbfverify import _kernels

    ox, oy = params.obstacle_center
    prm = (params.lam, params.u_max, ox, oy, params.obstacle_radius, params.eps)
    p, v, u = filter_arrays(params.lam, params.u_max, ox, oy, params.obstacle_radius)
    labels: list[Any] = list(FILTER_STATES)
    # The safeguard (16) at this eps, where it decides the output: at rest near the centre
    # (b ~ lam^2 r^2 > 0, so the projection is active) with ||A||^2 = 4 d^2 = eps / 2 (it fires:
    # the saturated command, 0) and 2 eps (it does not: a large projected command). The fixed
    # states above sit at Table I's eps only (a review: a library built for eps = 1e-12 passed).
    for frac in (0.125, 0.5):
        d = math.sqrt(params.eps * frac)
        if math.isfinite(d) and d > 0.0 and math.isfinite(ox + d):
            p = np.vstack([p, [[ox + d, oy]]])
            v = np.vstack([v, [[0.0, 0.0]]])
            u = np.vstack([u, [[0.0, 0.0]]])
            labels.append(((ox + d, oy), (0.0, 0.0), (0.0, 0.0)))
    p, v, u = (np.ascontiguousarray(a) for a in (p, v, u))
    n = len(p)
    out, flags = np.zeros((n, 2)), np.zeros(n, dtype=np.bool_)
    raw(p, v, u, out, flags)
    one = _kernels.filter_one if _kernels.needs_strict(params.u_max, params.eps) else _kernels.filter_one_moderate
    py_one = interpreted(one)
    for i in range(n):
        with np.errstate(all="ignore"):
            sx, sy, bad = py_one(*(np.float64(x) for x in (*p[i], *v[i], *u[i], *prm)))
        if bool(bad) != bool(flags[i]):
            return f"state {i} {labels[i]}: C flag {bool(flags[i])}, reference flag {bool(bad)}"
        if not bad and _bits(out[i]) != _bits(np.array([sx, sy], dtype=np.float64)):
            return f"state {i} {labels[i]}: C {out[i].tolist()}, reference {[float(sx), float(sy)]}"
    return None




# ---- every other compiled entry point: the generic canary ---------------------------------------------------
# Each entry point below is a module-level dispatcher that Python code calls directly. Its
# canary runs it and its interpretation (compare_kernel) on every argument tuple its
# ``calls`` builder returns: a handful of states (and, for the loops, of steps), built from
# FILTER_STATES, chosen so that every branch of the kernel runs; the comment of each builder
# says which. The argument *types* are those of the call site (a different type would make
# numba compile, and the canary check, another specialisation). A family is what one hook
# checks: ``ensure(family)`` at the call site, before the first call of its kernels.


def _moderate_states(n: int = 8) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    # The first n canary states (no overflow): the extreme ones are added per kernel where they are a branch.
    p, v, u = filter_arrays(*_TABLE_I[:5])
    return p[:n].copy(), v[:n].copy(), u[:n].copy()


def _montecarlo_calls() -> list[tuple[Any, ...]]:
    # Trials: filter active head-on (and colliding: h < 0 sets the first collision step), inside
    # the obstacle from the start, the safeguard at the centre, a generic oblique approach. The
    # configurations run both modes (saturated PD / filter), the three integrators, clip on and
    # off, the record and the between-sample candidates on and off.
    p0 = np.array([[-2.0, 0.0], [0.5, 0.0], [1e-6, 0.0], [-1.5, 0.2]])
    v0 = np.array([[1.5, 0.0], [0.0, 0.0], [0.5, 0.5], [1.0, 0.0]])
    goal = np.array([[3.0, 0.0], [2.0, 1.0], [0.1, -0.2], [3.0, 0.1]])
    lam, u_max, ox, oy, r, eps = _TABLE_I
    n, k0, k1 = len(p0), 0, 3
    calls = []
    for mode, integ, clip, record, between in ((0, 0, False, True, True), (1, 0, True, False, True),
                                                (1, 1, False, True, False), (1, 2, True, True, True)):
        st = np.ascontiguousarray(np.hstack([p0, v0]))
        acc = np.zeros((n, 8))
        acc[:, 0] = np.inf
        acc[:, 1] = -1.0
        rec = np.zeros((n, k1 - k0, 8)) if record else np.zeros((0, 0, 8))
        cand = np.zeros((n * (k1 - k0), 8)) if between else np.zeros((0, 8))
        calls.append((st, goal, k0, k1, mode, integ, clip, 0.25, 1.0, 2.0, lam, u_max, ox, oy, r, eps, acc, rec,
                      record, cand, between))
    return calls


def _final_sample_calls() -> list[tuple[Any, ...]]:
    # One state inside (a new minimum, the first collision), one outside, one already collided.
    st = np.array([[0.5, 0.0, 0.0, 0.0], [3.0, 1.0, 0.0, 0.0], [0.0, 0.2, 0.0, 0.0]])
    acc = np.zeros((3, 8))
    acc[:, 0] = [0.0, -1.0, -0.5]
    acc[:, 1] = [-1.0, -1.0, 2.0]
    return [(st, acc, 7, 0.0, 0.0, 1.0)]


def _intersample_states() -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    # The moderate canary states (interior minima, the ends, zero motion), plus: tiny values
    # (the rescaled path), huge ones (rescaled), values that cannot be rescaled (flagged), and
    # uniform motion (u = 0) with its minimum inside the period, at tau = 0.2.
    p, v, u = _moderate_states(6)
    extra_p = np.array([[1e-80, 3e-80], [1e80, 0.0], [1e300, 1e300], [-0.2, 1.5]])
    extra_v = np.array([[1e-79, 0.0], [-1e80, 1e79], [1e300, 0.0], [1.0, 0.0]])
    extra_u = np.array([[0.0, 1e-78], [1e81, 0.0], [1e300, 0.0], [0.0, 0.0]])
    return (np.ascontiguousarray(np.vstack([p, extra_p])), np.ascontiguousarray(np.vstack([v, extra_v])),
            np.ascontiguousarray(np.vstack([u, extra_u])))


# States of a random search (seeded) whose interpretation reaches the rarer branches of the
# intersample kernels, with their dt: the cubic's third stationary point and the root finder's
# bracketing steps (the three refinements: toward 0, geometric, bisection), and the enclosure's
# branch and bound (its first Taylor bound not tight enough; its interval split and hi tightened).
_INTERSAMPLE_HARD: tuple[tuple[float, tuple[tuple[float, float], tuple[float, float], tuple[float, float]]], ...] = (
    (1.0, ((-0.39095423117842104, -0.12859612030943535), (-2.7560290529937044, 12.940638143982072),
           (0.10067243153057943, -0.2711162478965969))),
    (1.0, ((0.37486304513279944, -1.5808554455055794), (2.1154245813660975, 5.68793030687371),
           (-4.231075877172385, -11.378951623330767))),
    (2.0, ((-0.11001076471125099, -0.4458281530112322), (0.01936328483771538, -0.16308492324351012),
           (-0.04512900333451565, 0.3261593585213474))),
    (2.0, ((0.9142151189977501, 1.0100366835752226), (1.1184453655989488, -2.0199072851705604),
           (-0.235699368607321, -12.656369792245638))),
    (2.0, ((-0.46611015268597605, 1.4357836689067494), (-11.392946703429757, -7.796379162397446),
           (22.781302691302386, 15.605021030798053))),
    (0.5, ((1.187546171524501, 0.13787289283264367), (1.017486474381074, -1.3066112595978296),
           (-4.1168679360574725, 18.27518567008105))),   # the enclosure splits geometrically
    (0.5, ((-12.331146156756589, 3.084393775771597), (-1.0009248488718936, -1.2506957588019882),
           (1.7669068013414209, -2.5221647701749235))),  # the enclosure splits and tightens hi
)


def _intersample_batches() -> list[tuple[tuple[np.ndarray, np.ndarray, np.ndarray], float]]:
    # dt = 0.5 (the fast path where in range), dt = 2**-70 (outside the fast range: rescaled),
    # a subnormal dt (cannot be rescaled: every state flagged), and the hard states.
    base = _intersample_states()
    out = [(base, 0.5), (base, 2.0**-70), (tuple(a[:2].copy() for a in base), 1e-310)]
    for dt in (0.5, 1.0, 2.0):
        rows = np.array([s for d, s in _INTERSAMPLE_HARD if d == dt])
        out.append(((np.ascontiguousarray(rows[:, 0]), np.ascontiguousarray(rows[:, 1]),
                     np.ascontiguousarray(rows[:, 2])), dt))
    return out  # type: ignore[return-value]


def _min_h_calls() -> list[tuple[Any, ...]]:
    return [(p, v, u, np.zeros(len(p)), np.zeros(len(p)), np.zeros(len(p), dtype=np.bool_), 0.0, 0.0, 1.0, dt)
            for (p, v, u), dt in _intersample_batches()]


def _sign_unsure_calls() -> list[tuple[Any, ...]]:
    from cbfverify import intersample

    p, v, u = _intersample_states()
    n = len(p)
    # h: zero, tiny and clear values (unsure and sure); flags: one already set; the last
    # state's scale overflows (flagged by the kernel).
    h = np.array([0.0, 1e-20, -3.0, 2.5, 1e-30, -1e-18, 1.0, 1e159, 0.0, 0.5][:n])
    flags = np.zeros(n, dtype=np.bool_)
    flags[1] = True
    # Its only output is a boolean: also probed where it changes (_sign_unsure_boundary_calls).
    return [(p, v, u, h, flags, np.zeros(n, dtype=np.bool_), 0.0, 0.0, 1.0, 0.5,
             intersample._SIGN_ULPS * intersample._U), *_sign_unsure_boundary_calls()]


def _enclose_calls() -> list[tuple[Any, ...]]:
    from cbfverify import intersample

    return [(p, v, u, np.zeros(len(p)), np.zeros(len(p)), np.zeros(len(p), dtype=np.bool_), 0.0, 0.0, 1.0, dt,
             intersample._G, intersample._UF) for (p, v, u), dt in _intersample_batches()]


def _multi_inputs() -> tuple[np.ndarray, ...]:
    # Two obstacles (the centre one of Table I and one at (2.5, 0) of radius 1/2): the moderate
    # canary states (active, inactive, saturated, the safeguard at a centre), one state between
    # the obstacles where both constraints are active, and one outside the kernels' domain.
    from cbfverify.filters import saturate

    p, v, u = _moderate_states(8)
    p = np.ascontiguousarray(np.vstack([p, [[1.25, 0.1], [1e70, 0.0]]]))
    v = np.ascontiguousarray(np.vstack([v, [[0.5, -0.3], [1.0, 0.0]]]))
    u = np.vstack([u, [[0.0, 3.0], [0.0, 0.0]]])
    t = np.ascontiguousarray(saturate(u, _TABLE_I[1]))
    return p, v, t, np.array([[0.0, 0.0], [2.5, 0.0]]), np.array([1.0, 0.5])


def _multi_rows_calls() -> list[tuple[Any, ...]]:
    from cbfverify import multi

    p, v, t, centres, radii = _multi_inputs()
    lam, u_max, _ox, _oy, _r, eps = _TABLE_I
    n, k = len(p), len(radii)
    calls = []
    # With and without the actuation disk; the selection and the feasibility-only variant.
    for norm_bound, feas_only in ((True, False), (False, False), (True, True)):
        calls.append((p, v, np.zeros((n, 2)) if feas_only else t, centres, radii, lam, u_max, eps, norm_bound,
                      feas_only, multi._LO, multi._HI, multi._CERT_FACTOR, multi._EXACT_REL, multi._GAMMA_B,
                      multi._U, np.zeros((n, 2)), np.zeros(n, np.bool_), np.zeros(n, np.bool_),
                      np.zeros(n, np.bool_), np.zeros(n), np.zeros((n, k), np.bool_), np.zeros(n, np.bool_)))
    # The feasibility-only variant's outputs are booleans: also probed where they change.
    return calls + _multi_rows_boundary_calls()


#: The states of :func:`_four_scene` that ``fast_rows``' own canary runs (the disk's and the
#: feasibility kernel's run all 48): of 295 one-operator mutants of ``cbfverify/_multi_fast.py``
#: (each arithmetic, comparison and boolean operator of its kernels changed in turn), these 10
#: detect every one that the 48 states detect and the two-obstacle states do not, each mutant by
#: two of them where two of the 48 detect it (``tests/test_canary.py``, under ``-m slow``). The
#: interpreted twin of ``fast_rows`` costs ~0.15 ms a state: 48 states three times were ~7 ms.
FAST_ROWS_STATES: tuple[int, ...] = (3, 4, 7, 8, 9, 13, 15, 23, 25, 36)


def _four_scene() -> tuple[np.ndarray, ...]:
    # A seeded four-obstacle scene of 48 states whose rows reach every certificate, the dual steps
    # and the fallback flag of the fast path: (p, v, t saturated, centres, radii).
    from cbfverify.checks.multi import random_scene
    from cbfverify.filters import saturate
    from cbfverify.params import FilterParams

    obs, p4, v4, u4 = random_scene(np.random.default_rng(18), 4, 48, FilterParams())
    return (np.ascontiguousarray(p4), np.ascontiguousarray(v4), np.ascontiguousarray(saturate(u4, _TABLE_I[1])),
            np.array([o.center for o in obs]), np.array([o.radius for o in obs]))


#: The states of :func:`_dual_scene` (a seeded eight-obstacle scene of 4,000 states): rows that
#: the first stage's dual step settles by certificate 4 (491, 752) and by a vertex (117, 257),
#: rows it leaves to ``fast_rows`` (877, 1079), and two settled by certificate 1 or 2 (0, 1).
DUAL_STATES: tuple[int, ...] = (0, 1, 117, 257, 491, 752, 877, 1079)


def _dual_scene() -> tuple[np.ndarray, ...]:
    # Eight obstacles, the states DUAL_STATES, where the first stage's dual step decides rows (the
    # four-obstacle scene's rows all end at its first vertex step): (p, v, t saturated, centres, radii).
    from cbfverify.checks.multi import random_scene
    from cbfverify.filters import saturate
    from cbfverify.params import FilterParams

    obs, p8, v8, u8 = random_scene(np.random.default_rng(88), 8, 4000, FilterParams())
    sel = list(DUAL_STATES)
    return (np.ascontiguousarray(p8[sel]), np.ascontiguousarray(v8[sel]),
            np.ascontiguousarray(saturate(u8[sel], _TABLE_I[1])), np.array([o.center for o in obs]),
            np.array([o.radius for o in obs]))


def _fast_rows_calls() -> list[tuple[Any, ...]]:
    # The certified fast path (K >= 2, no disk): the two-obstacle states (one outside the domain),
    # and the states FAST_ROWS_STATES of the four-obstacle scene; with the certificate's projection
    # test on and (the tests' broken variant) off.
    from cbfverify import multi

    lam, u_max, _ox, _oy, _r, eps = _TABLE_I
    p, v, t, centres, radii = _multi_inputs()
    p4, v4, t4, c4, r4 = _four_scene()
    sel = list(FAST_ROWS_STATES)
    calls = []
    two = (p, v, t, centres, radii)
    four = (np.ascontiguousarray(p4[sel]), np.ascontiguousarray(v4[sel]), np.ascontiguousarray(t4[sel]), c4, r4)
    # The full depth (3), and the lower ones that only the parts benchmark uses (0: the block
    # alone; 2: no search past the first vertex step).
    for (pp, vv, tt, cc, rr), check_w, depth in ((two, True, 3), (four, True, 3), (four, False, 3), (two, True, 0),
                                                 (four, True, 2)):
        n, k = len(pp), len(rr)
        calls.append((pp, vv, tt, cc, rr, lam, u_max, eps, multi._LO, multi._HI, multi._CERT_FACTOR,
                      multi._EXACT_REL, multi._GAMMA_B, multi._U, check_w, depth, np.zeros((n, 2)), np.zeros(n),
                      np.zeros((n, k), np.bool_), np.zeros(n, np.bool_)))
    return calls


def _quick_rows_calls() -> list[tuple[Any, ...]]:
    # The first stage of the fast path (cbfverify._multi_quick): the states of _fast_rows_calls
    # (two obstacles, one state outside the domain; the four-obstacle scene's, every certificate
    # to the first vertex step), the eight-obstacle states of the dual step, every depth, and the
    # broken certificate (check_w False) of the tests.
    from cbfverify import multi

    lam, u_max, _ox, _oy, _r, eps = _TABLE_I
    p, v, t, centres, radii = _multi_inputs()
    p4, v4, t4, c4, r4 = _four_scene()
    calls = []
    eight = _dual_scene()
    for (pp, vv, tt, cc, rr), check_w, depth in (((p, v, t, centres, radii), True, 3), ((p4, v4, t4, c4, r4), True, 3),
                                                 ((p4, v4, t4, c4, r4), False, 3), (eight, True, 3), (eight, False, 3),
                                                 ((p4, v4, t4, c4, r4), True, 2), ((p4, v4, t4, c4, r4), True, 1),
                                                 ((p, v, t, centres, radii), True, 0)):
        n, k = len(pp), len(rr)
        calls.append((pp, vv, tt, cc, rr, lam, u_max, eps, multi._LO, multi._HI, multi._CERT_FACTOR,
                      multi._EXACT_REL, multi._GAMMA_B, multi._U, check_w, depth, np.zeros((n, 2)), np.zeros(n),
                      np.zeros((n, k), np.bool_), np.zeros(n, np.bool_)))
    return calls


def _empty_rows_calls() -> list[tuple[Any, ...]]:
    # Certificate 4 over every triple (cbfverify._multi_quick.empty_rows) on every state of the
    # eight-obstacle scene (two of them with an empty set, which it proves; the others not), and
    # on the two-obstacle states (fewer than three lines: nothing to test).
    from cbfverify import multi

    lam, u_max, _ox, _oy, _r, eps = _TABLE_I
    calls = []
    for pp, vv, _tt, cc, rr in (_dual_scene(), _multi_inputs()):
        n, k = len(pp), len(rr)
        calls.append((pp, vv, np.arange(n), cc, rr, lam, u_max, eps, multi._LO, multi._HI, multi._CERT_FACTOR,
                      multi._GAMMA_B, multi._U, np.zeros((n, 2)), np.zeros(n), np.ones((n, k), np.bool_),
                      np.ones(n, np.bool_)))
    return calls


def _fast_outputs(target_zero: bool) -> list[tuple[Any, ...]]:
    # fast_rows' own outputs, (p, v, t, centres, radii, u, bound, active, flag), on the
    # four-obstacle scene and the two-obstacle states of _fast_rows_calls (t saturated, or 0 for
    # the feasibility question), computed here by the compiled fast_rows (canaried on its own:
    # the inputs' origin does not matter to a canary, which compares a kernel with its
    # interpretation).
    from cbfverify import _multi_fast, multi

    lam, u_max, _ox, _oy, _r, eps = _TABLE_I
    out = []
    for pp, vv, tt, cc, rr in (_four_scene(), _multi_inputs()):  # the whole scene, then the two obstacles
        n, k = len(pp), len(rr)
        tt = np.zeros((n, 2)) if target_zero else tt
        uo, bnd, act, flag = np.zeros((n, 2)), np.zeros(n), np.zeros((n, k), np.bool_), np.zeros(n, np.bool_)
        _multi_fast.fast_rows(pp, vv, tt, cc, rr, lam, u_max, eps, multi._LO, multi._HI, multi._CERT_FACTOR,
                              multi._EXACT_REL, multi._GAMMA_B, multi._U, True, _multi_fast.DEPTH_FULL, uo, bnd, act,
                              flag)
        out.append((pp, vv, tt, cc, rr, uo, bnd, act, flag))
    return out


def _disk_rows_calls() -> list[tuple[Any, ...]]:
    # The disk's acceptance of the fast path's answers (answers inside the disk, saturated commands
    # on its circle that keep or lose their shrink margin, line-circle points, answers outside it,
    # sets one line empties, flagged rows).
    from cbfverify import multi

    lam, u_max, _ox, _oy, _r, eps = _TABLE_I
    return [(pp, vv, tt, cc, rr, lam, u_max, eps, multi._CERT_FACTOR, multi._EXACT_REL, multi._GAMMA_B, multi._U,
             uo, bnd, act, flag, np.zeros(len(pp), np.bool_))
            for pp, vv, tt, cc, rr, uo, bnd, act, flag in _fast_outputs(False)]


def _feasible_rows_calls() -> list[tuple[Any, ...]]:
    # Feasibility from fast_rows' answers for the target 0, with and without the disk (least-norm
    # points inside, outside and near the disk's circle, sets emptied by one line or by three,
    # flagged rows).
    from cbfverify import multi

    lam, u_max, _ox, _oy, _r, eps = _TABLE_I
    return [(pp, vv, cc, rr, lam, u_max, eps, multi._CERT_FACTOR, multi._GAMMA_B, multi._U, norm_bound, uo, bnd,
             flag, np.zeros(len(pp), np.bool_))
            for pp, vv, _tt, cc, rr, uo, bnd, _act, flag in _fast_outputs(True) for norm_bound in (True, False)
            ] + _feasible_rows_boundary_calls()  # its outputs are booleans: also probed where they change


def _single_rows_calls() -> list[tuple[Any, ...]]:
    from cbfverify import multi

    p, v, t, _centres, _radii = _multi_inputs()
    lam, u_max, ox, oy, r, eps = _TABLE_I
    n = len(p)
    return [(p, v, t, ox, oy, r, lam, u_max, eps, multi._LO, multi._HI, multi._CERT_FACTOR, multi._GAMMA_B,
             multi._U, np.zeros((n, 2)), np.zeros(n, np.bool_), np.zeros(n, np.bool_), np.zeros(n, np.bool_),
             np.zeros(n), np.zeros((n, 1), np.bool_), np.zeros(n, np.bool_))]


def _single_fast_calls() -> list[tuple[Any, ...]]:
    # The fused saturation + one-line kernel on the unsaturated commands of the multi states
    # (saturated and not, one outside the domain: flagged), and on one with ||u||^2 overflowing.
    from cbfverify import multi

    p, v, _t, _centres, _radii = _multi_inputs()
    _p, _v, u = _moderate_states(8)
    u = np.vstack([u, [[0.0, 3.0], [1e160, 0.0]]])
    lam, u_max, ox, oy, r, eps = _TABLE_I
    n = len(p)
    # The kernel takes flat (2n,) inputs (state i at 2i, 2i + 1), as multi._single_fast passes them.
    return [(p.ravel(), v.ravel(), np.ascontiguousarray(u).ravel(), ox, oy, r, lam, u_max, eps, multi._LO, multi._HI,
             multi._CERT_FACTOR, multi._GAMMA_B, multi._U, np.zeros(2 * n), np.zeros(n), np.zeros(n, np.bool_),
             np.zeros(n, np.bool_)),
            (p[:-1].ravel(), v[:-1].ravel(), np.ascontiguousarray(u[:-1]).ravel(), ox, oy, r, lam, u_max, eps,
             multi._LO, multi._HI, multi._CERT_FACTOR, multi._GAMMA_B, multi._U, np.zeros(2 * n - 2), np.zeros(n - 1),
             np.zeros(n - 1, np.bool_), np.zeros(n - 1, np.bool_))]


def _saturate_flat_calls() -> list[tuple[Any, ...]]:
    # The flat saturation of multi._saturated on the commands of _single_fast_calls (saturated and
    # not, ||u||^2 overflowing: flagged), raveled as multi._saturated passes them.
    _p, _v, u = _moderate_states(8)
    u = np.ascontiguousarray(np.vstack([u, [[0.0, 3.0], [1e160, 0.0], [0.0, 0.0]]]))
    n = len(u)
    return [(u.ravel(), _TABLE_I[1], np.zeros(2 * n), np.zeros(n, np.bool_))]


def _select_calls() -> list[tuple[Any, ...]]:
    # The candidates of the two-obstacle states, built by multi's own numpy path as multi._chunk_eval does.
    from cbfverify import multi

    p, v, t, centres, radii = _multi_inputs()
    p, v, t = p[:-1], v[:-1], t[:-1]  # the selection only sees states inside the domain
    lam, u_max, _ox, _oy, _r, eps = _TABLE_I
    n, k = len(p), len(radii)
    calls = []
    for norm_bound in (True, False):
        ax, ay, b, bscale = multi._coefficients(p, v, centres, radii, lam)
        with np.errstate(over="ignore", invalid="ignore", divide="ignore"):
            g = (ax * ax + ay * ay) >= eps
            c = multi._candidates(ax, ay, b, bscale, g, t[:, 0], t[:, 1], u_max, norm_bound)
        calls.append((np.ascontiguousarray(c.x), np.ascontiguousarray(c.y), np.ascontiguousarray(c.rho), c.valid,
                      c.unsure, c.on, c.on_circle, ax, ay, b, bscale, g, np.ascontiguousarray(t[:, 0]),
                      np.ascontiguousarray(t[:, 1]), float(u_max), bool(norm_bound), np.zeros(n, np.intp),
                      np.zeros(n, bool), np.zeros(n, bool), np.zeros(n, bool), np.zeros(n),
                      np.zeros((n, k), bool), np.zeros(n, bool)))
    return calls


def _bounds_calls() -> list[tuple[Any, ...]]:
    # Every canary state (the filter's branches, the overflow and underflow flags), with the
    # parameters' eps and with the QP problem's tiny eps (the safeguard never fires).
    from cbfverify.conformance import reference

    p, v, u = filter_arrays(*_TABLE_I[:5])
    lam, u_max, ox, oy, r, eps = _TABLE_I
    return [(p, v, u, np.zeros((len(p), 14)), lam, u_max, ox, oy, r, e) for e in (eps, reference._TINY_EPS)]


def _thm_calls() -> list[tuple[Any, ...]]:
    # Every canary state with the reference output, and with the output moved off the
    # constraint (violations, NaN): the class codes 0-5 and the out-of-range flag.
    from cbfverify import _kernels

    p, v, u = filter_arrays(*_TABLE_I[:5])
    lam, u_max, ox, oy, r, eps = _TABLE_I
    n = len(p)
    out = np.zeros((n, 2))
    # Through the canaried wrapper: the strict kernel's own canary runs first (and handles its cache).
    _kernels._filter_batch_strict(p, v, u, out, np.zeros(n, dtype=np.bool_), *_TABLE_I)
    moved = out.copy()
    moved[:, 0] += np.array([0.5, -0.5, 1e-17, 0.0, 3.0, -1.0, 0.0, np.nan, 1e300, 0.0, 0.0, 0.0, 0.0])[:n]
    return [(p, v, u, np.ascontiguousarray(q), lam, u_max, ox, oy, r, eps, np.zeros(n, dtype=np.int8),
             np.zeros(n), np.zeros(n), np.zeros(n, dtype=np.bool_)) for q in (out, moved)]


def _feas_calls() -> list[tuple[Any, ...]]:
    p, v, _u = filter_arrays(*_TABLE_I[:5])
    lam, u_max, ox, oy, r, _eps = _TABLE_I
    n = len(p)
    return [(p, v, lam, u_max, ox, oy, r, np.zeros(n, dtype=np.bool_), np.zeros(n, dtype=np.bool_),
             np.zeros(n), np.zeros(n))]


def _thm1_calls() -> list[tuple[Any, ...]]:
    # Theorem 1's margin (sampled_data, method "bgp-thm1"): the moderate canary states relative
    # to the centre; every state visits all 16 box vertices (the loop has no other branch).
    p, v, _u = _moderate_states(8)
    lam, u_max = _TABLE_I[0], _TABLE_I[1]
    return [(p, v, lam, u_max, 0.1, np.zeros(len(p)))]


def _project_calls() -> list[tuple[Any, ...]]:
    # The tightened sets of sampled_data built by its own numpy path (_rows_flat): one row
    # (an ECBF method, "exact") and the one-step rows, at a period where some sets are empty.
    from cbfverify import sampled_data
    from cbfverify.filters import saturate
    from cbfverify.params import FilterParams

    p, v, u = _moderate_states(8)
    s = np.ascontiguousarray(saturate(u, _TABLE_I[1]))
    calls = []
    for method, period in (("exact", 0.1), ("one-step", 0.1), ("one-step", 0.6)):
        a, b, _nu, mag = sampled_data._rows_flat(p, v, FilterParams(), period, method,
                                                 sampled_data.LipschitzDomain())
        calls.append((s, np.ascontiguousarray(a), np.ascontiguousarray(b), np.ascontiguousarray(mag),
                      float(_TABLE_I[1]), np.zeros((len(p), 2)), np.zeros(len(p), dtype=np.bool_)))
    return calls


#: Entry point -> (module, attribute of its dispatcher, builder of its canary's argument tuples).
ENTRY_POINTS: dict[str, tuple[str, str, Callable[[], list[tuple[Any, ...]]]]] = {
    "montecarlo.advance": ("cbfverify.montecarlo.kernels", "_advance", _montecarlo_calls),
    "montecarlo.final_sample": ("cbfverify.montecarlo.kernels", "_final_sample", _final_sample_calls),
    "intersample.min_batch": ("cbfverify.intersample", "_min_batch", _min_h_calls),
    "intersample.sign_unsure": ("cbfverify.intersample", "_sign_unsure", _sign_unsure_calls),
    "intersample.enclose_batch": ("cbfverify.intersample", "_enclose_batch", _enclose_calls),
    "multi.multi_rows": ("cbfverify._multi_kernels", "multi_rows", _multi_rows_calls),
    "multi.single_rows": ("cbfverify._multi_kernels", "single_rows", _single_rows_calls),
    "multi.single_fast": ("cbfverify._multi_kernels", "single_fast", _single_fast_calls),
    "multi.fast_rows": ("cbfverify._multi_fast", "fast_rows", _fast_rows_calls),
    "multi.quick_rows": ("cbfverify._multi_quick", "quick_rows", _quick_rows_calls),
    "multi.empty_rows": ("cbfverify._multi_quick", "empty_rows", _empty_rows_calls),
    "multi.disk_rows": ("cbfverify._multi_disk", "disk_rows", _disk_rows_calls),
    "multi.feasible_rows": ("cbfverify._multi_disk", "feasible_rows", _feasible_rows_calls),
    "multi.saturate_flat": ("cbfverify._multi_kernels", "saturate_flat", _saturate_flat_calls),
    "multi.select_kernel": ("cbfverify.multi", "_select_kernel", _select_calls),
    "conformance.bounds_batch": ("cbfverify.conformance.reference", "_bounds_batch", _bounds_calls),
    "sweeps.thm_kernel": ("cbfverify.checks.sweeps", "_thm_kernel", _thm_calls),
    "sweeps.feas_kernel": ("cbfverify.checks.sweeps", "_feas_kernel", _feas_calls),
    "sampled_data.thm1_kernel": ("cbfverify.sampled_data", "_thm1_kernel", _thm1_calls),
    "sampled_data.project_kernel": ("cbfverify.sampled_data", "_project_kernel", _project_calls),
}

#: Family (the argument of :func:`ensure` at a call site) -> the entry points it checks.
FAMILIES: dict[str, tuple[str, ...]] = {
    "montecarlo": ("montecarlo.advance", "montecarlo.final_sample"),
    "intersample.min_h": ("intersample.min_batch", "intersample.sign_unsure"),
    "intersample.enclose": ("intersample.enclose_batch",),
    "multi.rows": ("multi.multi_rows", "multi.single_rows", "multi.single_fast", "multi.saturate_flat"),
    "multi.fast": ("multi.quick_rows", "multi.empty_rows", "multi.fast_rows", "multi.disk_rows", "multi.feasible_rows"),
    "multi.select": ("multi.select_kernel",),
    "conformance": ("conformance.bounds_batch",),
    "sweeps.theorem": ("sweeps.thm_kernel",),
    "sweeps.feasibility": ("sweeps.feas_kernel",),
    "sampled_data.thm1": ("sampled_data.thm1_kernel",),
    "sampled_data.project": ("sampled_data.project_kernel",),
}

_ENSURED: set[str] = set()  # families whose every entry point passed in this process
_STATES: dict[str, int] = {}  # entry point -> states (rows, trials) its canary ran


def states_checked(name: str) -> int:
    """How many states (rows of the leading array, over every canary call) entry point ``name``'s canary ran."""
    if name in _STATES:
        return _STATES[name]
    return len(FILTER_STATES)  # the batch kernels, the scalar filters and the C library run FILTER_STATES


def entry_dispatcher(name: str) -> Any:
    """The dispatcher of entry point ``name`` (a key of :data:`ENTRY_POINTS`), looked up now."""
    import importlib

    module, attr, _calls = ENTRY_POINTS[name]
    return getattr(importlib.import_module(module), attr)


def entry_problem(name: str) -> str | None:
    """Compare entry point ``name`` with its interpretation on every canary call; the first difference."""
    kernel = entry_dispatcher(name)
    calls = ENTRY_POINTS[name][2]()
    _STATES[name] = sum(next((len(a) for a in args if isinstance(a, np.ndarray) and a.ndim), 0) for args in calls)
    for k, args in enumerate(calls):
        problem = compare_kernel(kernel, args)
        if problem is not None:
            return f"call {k}: {problem}"
    return None


def ensure(family: str) -> None:
    """The canary of every entry point of ``family`` (a key of :data:`FAMILIES`), once per process.

    Called at the call site before the kernels' first use; later calls cost one set lookup.

    Raises
    ------
    VerificationError
        If an entry point still disagrees with its Python source after recompiling.
    """
    if family in _ENSURED:
        return
    for name in FAMILIES[family]:
        first_use(name, functools.partial(entry_problem, name), functools.partial(_recompile_entry, name))
    _ENSURED.add(family)


def _recompile_entry(name: str) -> None:
    discard_and_recompile(entry_dispatcher(name))


def run_all() -> dict[str, str]:
    """Run every canary now: batch kernels, the Table I scalar filter, every family (``kernel-canary``)."""
    from cbfverify.filters import scalar_filter

    for name in kernel_names():
        kernel_first_use(name)
    scalar_filter()
    for family in FAMILIES:
        ensure(family)
    return status()


# ---- coverage: every dispatcher of the package is canaried, reached by a canaried one, or exempt -------------

#: Dispatchers (by ``module.qualname`` of their Python source) deliberately not canaried as
#: entry points of their own, and why. Any other module-level dispatcher must be an entry
#: point (:func:`kernel_names`, :data:`ENTRY_POINTS`) or compiled into one (tests/test_canary.py).
EXEMPT: dict[str, str] = {
    "cbfverify._kernels.filter_one_moderate":
        "compiled into the scalar filters of cbfverify.scalar_filter whose parameters do not need the strict "
        "kernel; each such filter runs its own canary (scalar_first_use) at its first use, and the C library's "
        "self-check interprets it",
}


def entry_dispatchers() -> dict[str, Any]:
    """Every canaried entry point -> its dispatcher (the batch kernels and :data:`ENTRY_POINTS`)."""
    from cbfverify import _kernels

    out = {name: _kernels_dispatcher(_kernels, name) for name in kernel_names()}
    out.update((name, entry_dispatcher(name)) for name in ENTRY_POINTS)
    return out


def _kernels_dispatcher(module: Any, name: str) -> Any:
    attr = {"filter_batch(strict)": "_filter_batch_strict_nb", "filter_batch(moderate)": "_filter_batch_moderate_nb"}
    return getattr(module, attr.get(name, f"_{name}_nb"))


def classify(dispatchers: Sequence[Any]) -> dict[str, list[str]]:
    """Sort ``dispatchers`` into ``entry`` (canaried), ``callee`` (compiled into one), ``exempt`` and ``uncovered``."""
    entries = entry_dispatchers()
    entry_ids = {id(d) for d in entries.values()}
    reached = {id(c) for d in entries.values() for c in _reachable(d)}
    out: dict[str, list[str]] = {"entry": [], "callee": [], "exempt": [], "uncovered": []}
    for d in dispatchers:
        label = _label(d)
        kind = ("entry" if id(d) in entry_ids else "callee" if id(d) in reached
                else "exempt" if label in EXEMPT else "uncovered")
        out[kind].append(label)
    return {k: sorted(set(v)) for k, v in out.items()}
