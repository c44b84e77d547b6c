"""numba-compiled batch kernels built from :mod:`cbfverify.formulas`.

numba compiles the very functions of :mod:`cbfverify.formulas`, so the batch path
and the scalar path evaluate the same operations in the same order. numba does
not contract ``a * b + c`` into a fused multiply-add unless ``fastmath`` asks for
it, which we never do: that keeps the two paths equal bit for bit.

Each kernel also reports the states whose intermediates left the range where
float64 arithmetic is accurate (overflow, or an underflowed square of a nonzero
vector); the callers recompute those states in :mod:`cbfverify._fallback`.
"""

from __future__ import annotations

import math
import types
from typing import Any

import numba
import numpy as np

from cbfverify import formulas

# Largest finite float64: |x| <= _BIG is False for inf and NaN.
_BIG = 1.7976931348623157e308
# 2**-968: a square below this has lost bits to gradual underflow (the smallest
# normal is 2**-1022, and 53 bits of significand need 2**-969 above it).
_TINY = 2.0**-968
# Smallest normal float64: a saturation factor u_max / ||u|| below it is subnormal
# and carries fewer than 53 bits, an error that the product with u then amplifies.
_NORMAL_MIN = 2.2250738585072014e-308



def _jit(fn: Any, **callees: Any) -> Any:
    """Compile ``fn`` with the formulas it calls bound to their compiled twins.

    numba resolves a called function through the caller's globals, where the names
    refer to the plain Python functions; rebinding them here keeps
    :mod:`cbfverify.formulas` free of any numba import.
    """
    env = dict(fn.__globals__)
    env.update(callees)
    clone = types.FunctionType(fn.__code__, env, fn.__name__, fn.__defaults__, fn.__closure__)
    clone.__qualname__ = fn.__qualname__
    clone.__module__ = fn.__module__
    # error_model='numpy': IEEE division (no ZeroDivisionError check, which would
    # put a branch in every loop); the formulas never use a quotient by zero.
    return numba.njit(cache=True, error_model="numpy")(clone)


_ecbf = _jit(formulas.ecbf_coefficients)
_sat = _jit(formulas.saturate_components)
_proj = _jit(formulas.projection_step)
_margin = _jit(formulas.feasibility_margin)
_pd = _jit(formulas.nominal_pd_components)


@numba.njit(cache=True, error_model="numpy")
def _bad_square(sq: float, x: float, y: float) -> bool:
    # Overflowed, NaN, or underflowed although the vector is nonzero.
    # Bitwise operators, not `or`/`and`: short-circuiting would put branches in the loop.
    return (not (sq <= _BIG)) | ((sq < _TINY) & ((x != 0.0) | (y != 0.0)))


@numba.njit(cache=True, error_model="numpy")
def _bad_scale(norm: float, u_max: float) -> bool:
    # Saturating, with a subnormal factor u_max / norm. The quotient is the one the
    # saturation computes (LLVM shares the division). Not `u_max < norm * _NORMAL_MIN`:
    # that product is itself subnormal for every norm < 1, and each subnormal result
    # costs a ~100-cycle microcode assist on x86 (measured: 27 -> 103 ns/state).
    return (norm > u_max) & (u_max / norm < _NORMAL_MIN)


def lam_underflows(lam: float) -> bool:
    r"""Whether ``lam * lam`` is subnormal (or 0): then every state goes to the exact fallback.

    ``b`` of (12) multiplies the computed :math:`\lambda^2` by :math:`\|d\|^2 - r_o^2`, which can be
    as large as 2^1024; a subnormal :math:`\lambda^2` has lost bits to gradual underflow (its
    relative error is unbounded), and no bound of :mod:`cbfverify.rounding` covers the product
    (a reviewer's lam = 2^-540, r = 2^500: ``b`` was -0.0 for the exact 8.3e-25, and
    ``is_feasible`` wrong). A parameter test (``lam < ~1.5e-154``); the kernels test it per
    state (LLVM hoists it out of the loop), so the scalar path and the generated C agree.
    """
    return bool(lam * lam < _NORMAL_MIN)


def needs_strict(u_max: float, eps: float) -> bool:
    """Whether the parameters are extreme enough that underflow can change a filter result.

    With ``eps >= 2**-960`` an underflowed ``||A||^2`` (computed below ``2**-968``) is
    below ``eps`` in float and in exact arithmetic alike, so the safeguard decides
    correctly; with ``u_max >= 2**-480`` an underflowed ``||u||^2`` means no saturation
    in either, and a subnormal factor ``u_max / ||u||`` needs ``||u||^2`` to overflow,
    which the overflow test catches. Outside those ranges the strict kernels also
    flag every underflowed square and subnormal factor (about 40 % slower).
    """
    return bool(u_max < 2.0**-480 or eps < 2.0**-960)


@numba.njit(cache=True, error_model="numpy")
def _filter_one(px, py, vx, vy, ux, uy, lam, u_max, ox, oy, r, eps, strict):  # type: ignore[no-untyped-def]
    n2 = ux * ux + uy * uy
    norm = math.sqrt(n2)
    dx = px - ox
    dy = py - oy
    ax, ay, b = _ecbf(dx, dy, vx, vy, lam, r)
    tx, ty = _sat(ux, uy, norm, u_max)
    sx, sy = _proj(ax, ay, b, tx, ty, eps)
    a2 = ax * ax + ay * ay
    # One comparison catches inf or NaN in any of these (a sum that overflows although
    # its terms do not only sends a harmless state to the fallback).
    bad = (not ((n2 + a2 + abs(b) + abs(sx) + abs(sy)) <= _BIG)) | (lam * lam < _NORMAL_MIN)
    if strict:  # a compile-time constant in each caller below: no branch in the loop
        bad = bad | _bad_square(n2, ux, uy) | _bad_square(a2, dx, dy) | _bad_scale(norm, u_max)
    return sx, sy, bad


@numba.njit(cache=True, error_model="numpy")
def filter_one(px, py, vx, vy, ux, uy, lam, u_max, ox, oy, r, eps):  # type: ignore[no-untyped-def]
    """One state of saturate-then-project, and whether it must go to the fallback (strict test).

    Composes the compiled formulas exactly as :func:`cbfverify.formulas.filter_components`
    does (``tests/test_kernels.py`` checks the two agree bit for bit), keeping the
    intermediates that the range test needs. Valid for every parameter set.
    """
    return _filter_one(px, py, vx, vy, ux, uy, lam, u_max, ox, oy, r, eps, True)


@numba.njit(cache=True, error_model="numpy")
def filter_one_moderate(px, py, vx, vy, ux, uy, lam, u_max, ox, oy, r, eps):  # type: ignore[no-untyped-def]
    """:func:`filter_one` with the overflow test only: for parameters where ``not needs_strict``."""
    return _filter_one(px, py, vx, vy, ux, uy, lam, u_max, ox, oy, r, eps, False)


@numba.njit(cache=True, error_model="numpy")
def _filter_batch(p, v, u, out, flags, lam, u_max, ox, oy, r, eps, strict):  # type: ignore[no-untyped-def]
    n = p.shape[0]
    count = 0
    for i in range(n):
        sx, sy, bad = _filter_one(p[i, 0], p[i, 1], v[i, 0], v[i, 1], u[i, 0], u[i, 1],
                                  lam, u_max, ox, oy, r, eps, strict)
        out[i, 0] = sx
        out[i, 1] = sy
        flags[i] = bad
        count += bad
    return count


@numba.njit(cache=True, error_model="numpy")
def _filter_batch_strict_nb(p, v, u, out, flags, lam, u_max, ox, oy, r, eps):  # type: ignore[no-untyped-def]
    return _filter_batch(p, v, u, out, flags, lam, u_max, ox, oy, r, eps, True)


@numba.njit(cache=True, error_model="numpy")
def _filter_batch_moderate_nb(p, v, u, out, flags, lam, u_max, ox, oy, r, eps):  # type: ignore[no-untyped-def]
    return _filter_batch(p, v, u, out, flags, lam, u_max, ox, oy, r, eps, False)


# ---- entry points: the canary at first use ------------------------------------------------------------------
# Each batch kernel is called from Python through the wrapper below, whose first call in
# the process runs the canary of cbfverify._canary (compiled code against its own Python
# source on a fixed set of states); later calls cost one set lookup (~40 ns). Kernels
# that other kernels call (filter_one, ...) stay plain dispatchers: numba cannot call a
# Python wrapper from compiled code; their callers' canaries cover them.
_PENDING = {"filter_batch(strict)", "filter_batch(moderate)", "saturate_batch", "ecbf_batch",
            "feasibility_batch", "nominal_pd_batch"}


def _first_use(name: str) -> None:
    from cbfverify import _canary

    _canary.kernel_first_use(name)
    _PENDING.discard(name)


def _filter_batch_strict(p, v, u, out, flags, lam, u_max, ox, oy, r, eps):  # type: ignore[no-untyped-def]
    if "filter_batch(strict)" in _PENDING:
        _first_use("filter_batch(strict)")
    return _filter_batch_strict_nb(p, v, u, out, flags, lam, u_max, ox, oy, r, eps)


def _filter_batch_moderate(p, v, u, out, flags, lam, u_max, ox, oy, r, eps):  # type: ignore[no-untyped-def]
    if "filter_batch(moderate)" in _PENDING:
        _first_use("filter_batch(moderate)")
    return _filter_batch_moderate_nb(p, v, u, out, flags, lam, u_max, ox, oy, r, eps)


def filter_batch(p, v, u, out, flags, lam, u_max, ox, oy, r, eps):  # type: ignore[no-untyped-def]
    """Saturate-then-project on ``(N, 2)`` arrays; returns the number of flagged states.

    Dispatches to the strict or the moderate kernel by :func:`needs_strict`.
    """
    kernel = _filter_batch_strict if needs_strict(u_max, eps) else _filter_batch_moderate
    return kernel(p, v, u, out, flags, lam, u_max, ox, oy, r, eps)


@numba.njit(cache=True, error_model="numpy")
def _saturate_batch_nb(u, out, flags, u_max):  # type: ignore[no-untyped-def]
    """Saturation (13) on an ``(N, 2)`` array; returns the number of flagged states."""
    n = u.shape[0]
    count = 0
    for i in range(n):
        ux = u[i, 0]
        uy = u[i, 1]
        n2 = ux * ux + uy * uy
        norm = math.sqrt(n2)
        sx, sy = _sat(ux, uy, norm, u_max)
        out[i, 0] = sx
        out[i, 1] = sy
        bad = _bad_square(n2, ux, uy) | _bad_scale(norm, u_max)
        flags[i] = bad
        count += bad
    return count


def saturate_batch(u, out, flags, u_max):  # type: ignore[no-untyped-def]
    """Saturation (13) on an ``(N, 2)`` array; returns the number of flagged states."""
    if "saturate_batch" in _PENDING:
        _first_use("saturate_batch")
    return _saturate_batch_nb(u, out, flags, u_max)


@numba.njit(cache=True, error_model="numpy")
def _ecbf_batch_nb(p, v, a_out, b_out, flags, lam, ox, oy, r):  # type: ignore[no-untyped-def]
    """ECBF coefficients (11)-(12) on ``(N, 2)`` arrays; returns the number of flagged states."""
    n = p.shape[0]
    count = 0
    for i in range(n):
        dx = p[i, 0] - ox
        dy = p[i, 1] - oy
        ax, ay, b = _ecbf(dx, dy, v[i, 0], v[i, 1], lam, r)
        a_out[i, 0] = ax
        a_out[i, 1] = ay
        b_out[i] = b
        bad = not (abs(ax) <= _BIG) or not (abs(ay) <= _BIG) or not (abs(b) <= _BIG) or lam * lam < _NORMAL_MIN
        flags[i] = bad
        count += bad
    return count


def ecbf_batch(p, v, a_out, b_out, flags, lam, ox, oy, r):  # type: ignore[no-untyped-def]
    """ECBF coefficients (11)-(12) on ``(N, 2)`` arrays; returns the number of flagged states."""
    if "ecbf_batch" in _PENDING:
        _first_use("ecbf_batch")
    return _ecbf_batch_nb(p, v, a_out, b_out, flags, lam, ox, oy, r)


@numba.njit(cache=True, error_model="numpy")
def _feasibility_batch_nb(p, v, out, flags, lam, u_max, ox, oy, r):  # type: ignore[no-untyped-def]
    """Test (18) with a rigorous rounding-error bound per state.

    ``out[i]`` is the decision where the float margin is farther from zero than its
    error bound; ``flags[i]`` marks states that the caller must decide exactly.
    """
    n = p.shape[0]
    count = 0
    # The margin's floor for gradual underflow: 2**-996 covered b_error_bound's 20 subnormal
    # spacings with room; its (20 + 8 lam + 3 lam^2) spacings grow with lam (inf where lam^2
    # overflows: every state then decided exactly), so the floor grows with them.
    floor = 2.0**-996 * (1.0 + (8.0 * lam + 3.0 * lam * lam) / 20.0)
    lam_bad = lam * lam < _NORMAL_MIN
    for i in range(n):
        dx = p[i, 0] - ox
        dy = p[i, 1] - oy
        vx = v[i, 0]
        vy = v[i, 1]
        ax, ay, b = _ecbf(dx, dy, vx, vy, lam, r)
        a2 = ax * ax + ay * ay
        m = _margin(math.sqrt(a2), b, u_max)
        # Sum of the magnitudes of every rounded term of b and of U_max ||A||: the
        # running-error scale of the margin (Higham, Accuracy and Stability, sec. 3.1).
        scale = (
            2.0 * (vx * vx + vy * vy)
            + 4.0 * lam * (abs(dx * vx) + abs(dy * vy))
            + lam * lam * (dx * dx + dy * dy + r * r)
            + u_max * math.sqrt(a2)
        )
        # gamma_16 = 16u/(1-16u) with u = 2**-53 bounds every term's rounding (the
        # deepest term, lam^2 (|d|^2 - r^2), takes 7 roundings, the outer sums 3, and
        # U_max ||A|| takes 6: 16 covers both with room); gradual underflow in the
        # products adds at most 2**-1074 each, 20 of them (handled below).
        err = 16.0 * 1.1102230246251565e-16 / (1.0 - 16.0 * 1.1102230246251565e-16) * scale * 1.0000001
        # The 20 subnormal spacings of gradual underflow are covered by asking |m| > 2**-996
        # as well: adding the subnormal 20 * 2**-1074 to every error would cost a
        # microcode assist per state. Margins that small go to the exact decision.
        decided = (abs(m) > err) & (abs(m) > floor)
        bad = (not decided) or _bad_square(a2, dx, dy) or not (scale <= _BIG) or lam_bad
        out[i] = m >= 0.0
        flags[i] = bad
        count += bad
    return count


def feasibility_batch(p, v, out, flags, lam, u_max, ox, oy, r):  # type: ignore[no-untyped-def]
    """Test (18) with a rigorous rounding-error bound per state.

    ``out[i]`` is the decision where the float margin is farther from zero than its
    error bound; ``flags[i]`` marks states that the caller must decide exactly.
    """
    if "feasibility_batch" in _PENDING:
        _first_use("feasibility_batch")
    return _feasibility_batch_nb(p, v, out, flags, lam, u_max, ox, oy, r)


@numba.njit(cache=True, error_model="numpy")
def _nominal_pd_batch_nb(p, v, g, out, kp, kd):  # type: ignore[no-untyped-def]
    """Nominal PD law (6) on ``(N, 2)`` arrays; returns the number of non-finite outputs."""
    n = p.shape[0]
    count = 0
    for i in range(n):
        ux, uy = _pd(p[i, 0], p[i, 1], v[i, 0], v[i, 1], g[i, 0], g[i, 1], kp, kd)
        out[i, 0] = ux
        out[i, 1] = uy
        bad = not (abs(ux) <= _BIG) or not (abs(uy) <= _BIG)
        count += bad
    return count


def nominal_pd_batch(p, v, g, out, kp, kd):  # type: ignore[no-untyped-def]
    """Nominal PD law (6) on ``(N, 2)`` arrays; returns the number of non-finite outputs."""
    if "nominal_pd_batch" in _PENDING:
        _first_use("nominal_pd_batch")
    return _nominal_pd_batch_nb(p, v, g, out, kp, kd)


def flags_array(n: int) -> np.ndarray:
    """A fresh per-state flag array for the kernels."""
    return np.empty(n, dtype=np.bool_)
