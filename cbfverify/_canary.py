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
arithmetic, which checks the interpretation itself.

A mismatch discards the cache of every dispatcher the entry point reaches
(numba's index is flushed) and recompiles them, callees first; if the entry point
still disagrees, :class:`~cbfverify.errors.VerificationError` is raised, and again
on every later call. The generated C library (:mod:`cbfverify.codegen`) is checked
the same way against the interpreted kernel, by :func:`c_library_problem`.

Entry points covered: the batch kernels of :mod:`cbfverify._kernels`
(``filter_batch`` strict and moderate, ``saturate_batch``, ``ecbf_batch``,
``feasibility_batch``, ``nominal_pd_batch``), each scalar filter of
:func:`cbfverify.scalar_filter`, and the C library. The Monte Carlo, intersample
and several-obstacle kernels are not canaried (their compiled code is covered by
the content key only; their results are checked by their own ``cbfverify verify``
rows). :func:`status` is what :func:`cbfverify._cache.build_info` reports.
"""

from __future__ import annotations

import math
import threading
import types
from collections.abc import Callable, Sequence
from fractions import Fraction
from typing import Any

import numpy as np
from numba.core.dispatcher import Dispatcher

from cbfverify.errors import VerificationError

__all__ = ["EXACT_STATES", "FILTER_STATES", "first_use", "interpreted", "run_all", "status"]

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

_LOCK = threading.RLock()
_STATUS: dict[str, str] = {}
_FAILURES: dict[str, str] = {}  # entry point -> the mismatch that made it fail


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


def _swap(value: Any) -> Any:
    if isinstance(value, Dispatcher):
        return interpreted(value)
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
        values = [fn.__globals__.get(n) for n in _names(fn.__code__)]
        values += [c.cell_contents for c in (fn.__closure__ or ())]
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
            problem = check()
            if problem is None:
                _STATUS[name] = "passed"
                return
            recompile()
            again = check()
            if again is None:
                _STATUS[name] = "recompiled"
                from cbfverify._cache import warn_once

                warn_once(f"cbfverify: the cached compiled {name} disagreed with its own Python source ({problem}); "
                          "its cache was discarded and it was recompiled, which agrees")
                return
            _STATUS[name] = "failed"
            _FAILURES[name] = again
        if _STATUS[name] == "failed":
            raise VerificationError(
                f"the compiled {name} disagrees with its own Python source (cbfverify.formulas) after its "
                f"cache was discarded and it was recompiled: {_FAILURES[name]}; refusing to run it. Report this "
                "as a bug with `cbfverify verify --check cache` output")


def _reset_for_tests(name: str | None = None) -> None:
    with _LOCK:
        if name is None:
            _STATUS.clear()
            _FAILURES.clear()
        else:
            _STATUS.pop(name, None)
            _FAILURES.pop(name, None)


# ---- the states, as arrays ------------------------------------------------------------------------------


def filter_arrays(lam: float, u_max: float, ox: float, oy: float,
                  r: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """:data:`FILTER_STATES` as ``(N, 2)`` arrays ``p, v, u_nom`` scaled to the parameters."""
    raw = np.array(FILTER_STATES, dtype=np.float64)
    with np.errstate(over="ignore"):
        p = raw[:, 0] * r
        # A zero centre coordinate is not added, so that a signed zero stays signed.
        if ox != 0.0:
            p[:, 0] += ox
        if oy != 0.0:
            p[:, 1] += oy
        v = raw[:, 1] * (r * lam)
        u = raw[:, 2] * u_max
    return np.ascontiguousarray(p), np.ascontiguousarray(v), np.ascontiguousarray(u)


def _bits(*arrays: Any) -> list[bytes]:
    return [np.ascontiguousarray(a).tobytes() for a in arrays]


def compare_kernel(dispatcher: Any, args: Sequence[Any]) -> str | None:
    """Run ``dispatcher`` and its interpretation on copies of ``args``; describe the first difference.

    Every array argument (inputs and outputs) and the return value are compared bit for bit.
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
            rows = np.flatnonzero(np.any(np.atleast_2d(x.reshape(len(x), -1).view(np.uint8)
                                                       != y.reshape(len(y), -1).view(np.uint8)), axis=1))
            i = int(rows[0]) if len(rows) else 0
            state = FILTER_STATES[i] if i < len(FILTER_STATES) else ""
            return (f"{_label(dispatcher)} argument {k}, state {i} {state}: "
                    f"compiled {x[i].tolist()!r}, Python source {y[i].tolist()!r}")
    return None


def _label(dispatcher: Any) -> str:
    return f"{dispatcher.py_func.__module__}.{dispatcher.py_func.__qualname__}"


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

    def feas_args() -> tuple[Any, ...]:
        p, v, _ = pv()
        n = len(p)
        return (p, v, np.zeros(n, dtype=np.bool_), np.zeros(n, dtype=np.bool_), lam, u_max, ox, oy, r)

    def pd_args() -> tuple[Any, ...]:
        p, v, u = pv()
        return (p, v, u, np.zeros_like(p), 1.0, 2.0)

    return {
        "filter_batch(strict)": (k._filter_batch_strict_nb, _filter_check(k._filter_batch_strict_nb)),
        "filter_batch(moderate)": (k._filter_batch_moderate_nb, _filter_check(k._filter_batch_moderate_nb)),
        "saturate_batch": (k._saturate_batch_nb, _simple_check(k._saturate_batch_nb, sat_args)),
        "ecbf_batch": (k._ecbf_batch_nb, _simple_check(k._ecbf_batch_nb, ecbf_args)),
        "feasibility_batch": (k._feasibility_batch_nb, _simple_check(k._feasibility_batch_nb, feas_args)),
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
    n = len(p)
    out, flags = np.zeros((n, 2)), np.zeros(n, dtype=np.bool_)
    raw(p, v, u, out, flags)
    one = _kernels.filter_one if _kernels.needs_strict(params.u_max, params.eps) else _kernels.filter_one_moderate
    py_one = interpreted(one)
    for i in range(n):
        with np.errstate(all="ignore"):
            sx, sy, bad = py_one(*(np.float64(x) for x in (*p[i], *v[i], *u[i], *prm)))
        if bool(bad) != bool(flags[i]):
            return f"state {i} {FILTER_STATES[i]}: C flag {bool(flags[i])}, reference flag {bool(bad)}"
        if not bad and _bits(out[i]) != _bits(np.array([sx, sy], dtype=np.float64)):
            return f"state {i} {FILTER_STATES[i]}: C {out[i].tolist()}, reference {[float(sx), float(sy)]}"
    return None


def run_all() -> dict[str, str]:
    """Run every batch-kernel canary and the Table I scalar canary now (the ``kernel-canary`` row)."""
    from cbfverify.filters import scalar_filter

    for name in kernel_names():
        kernel_first_use(name)
    scalar_filter()
    return status()
