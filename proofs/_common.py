"""Shared machinery of the proofs: the model derived from (1), (3), (5), exact test points, claim helpers.

Nothing here types in a result of the paper except the namespace :data:`PAPER`, which holds
the paper's printed expressions *as the thing compared against*. Everything the proofs call
"derived" is computed by sympy from the dynamics (1) and the barrier (5) alone:
:func:`derive_model` differentiates ``h`` along the vector field and isolates the affine form
of condition (7) in ``u``.
"""

from __future__ import annotations

import contextlib
import functools
import math
import os
import sys
from collections.abc import Iterator, Sequence
from dataclasses import dataclass
from fractions import Fraction
from typing import Any

import numpy as np
import sympy as sp

from cbfverify.claims import Claim
from cbfverify.params import FilterParams

__all__ = [
    "PAPER",
    "SYM",
    "Model",
    "Symbols",
    "cases_of_max",
    "derive_model",
    "dyadic",
    "frac_params",
    "is_identity",
    "print_rows",
    "pythagorean_vector",
    "quiet_stdout",
    "rational_state",
]


@dataclass(frozen=True)
class Symbols:
    """The sympy symbols of the model: state, input, obstacle, parameters."""

    px: sp.Symbol
    py: sp.Symbol
    vx: sp.Symbol
    vy: sp.Symbol
    ux: sp.Symbol
    uy: sp.Symbol
    ox: sp.Symbol
    oy: sp.Symbol
    r: sp.Symbol
    lam: sp.Symbol
    umax: sp.Symbol
    t: sp.Symbol

    @property
    def x(self) -> sp.Matrix:
        r"""The state :math:`x = [p^\top, v^\top]^\top`."""
        return sp.Matrix([self.px, self.py, self.vx, self.vy])

    @property
    def u(self) -> sp.Matrix:
        """The input as a column."""
        return sp.Matrix([self.ux, self.uy])

    @property
    def d(self) -> sp.Matrix:
        """The offset :math:`p - p_o` as a column."""
        return sp.Matrix([self.px - self.ox, self.py - self.oy])

    @property
    def v(self) -> sp.Matrix:
        """The velocity as a column."""
        return sp.Matrix([self.vx, self.vy])


def _make_symbols() -> Symbols:
    real = dict(real=True)
    pos = dict(positive=True)
    px, py, vx, vy, ux, uy, ox, oy = sp.symbols("p_x p_y v_x v_y u_x u_y o_x o_y", **real)
    r, lam, umax = sp.symbols("r_o lambda U_max", **pos)
    t = sp.Symbol("t", real=True)
    return Symbols(px, py, vx, vy, ux, uy, ox, oy, r, lam, umax, t)


#: The one set of symbols every proof uses.
SYM = _make_symbols()


@dataclass(frozen=True)
class Model:
    """What :func:`derive_model` derives (every entry a sympy expression in :data:`SYM`)."""

    f: sp.Matrix  # the vector field of (1)
    h: sp.Expr  # (5)
    hdot: sp.Expr  # L_f h
    hddot: sp.Expr  # L_f^2 h, affine in u
    ecbf: sp.Expr  # the left-hand side of (7)
    A: sp.Matrix  # row: coefficient of u in (7)
    b: sp.Expr  # minus the u-free part of (7)


@functools.lru_cache(maxsize=1)
def derive_model() -> Model:
    r"""Derive (8)-(12) from the dynamics (1) and the barrier (5), by Lie differentiation.

    The vector field of (1) is :math:`f(x, u) = [v; u]`. Then
    :math:`\dot h = \nabla h \cdot f`, :math:`\ddot h = \nabla \dot h \cdot f`
    (``hdot`` does not depend on ``u`` because :math:`\partial h / \partial v = 0`), and
    the left side of (7) is split into its part linear in ``u`` (coefficient row ``A``) and
    its ``u``-free part, moved to the right: ``b = -(u-free part)``, so that
    ``ecbf == A u - b`` identically.
    """
    s = SYM
    f = sp.Matrix([s.vx, s.vy, s.ux, s.uy])  # (1): pdot = v, vdot = u
    d = s.d
    h = sp.expand((d.T * d)[0] - s.r**2)  # (5): ||p - p_o||^2 - r_o^2
    x = s.x
    hdot = sp.expand((sp.Matrix([h]).jacobian(x) * f)[0])
    hddot = sp.expand((sp.Matrix([hdot]).jacobian(x) * f)[0])
    ecbf = sp.expand(hddot + 2 * s.lam * hdot + s.lam**2 * h)  # (7)
    A = sp.Matrix([ecbf]).jacobian(s.u)  # coefficient row of u (valid once ecbf is shown affine in u)
    b = sp.expand(-ecbf.subs({s.ux: 0, s.uy: 0}))
    return Model(f=f, h=h, hdot=hdot, hddot=hddot, ecbf=ecbf, A=A, b=b)


class _Paper:
    """The paper's printed expressions, eqs. (5), (8), (9), (11), (12): compared against, never used to derive."""

    @staticmethod
    def h() -> sp.Expr:
        s = SYM
        return (s.px - s.ox) ** 2 + (s.py - s.oy) ** 2 - s.r**2

    @staticmethod
    def hdot() -> sp.Expr:
        s = SYM
        return 2 * (s.d.T * s.v)[0]

    @staticmethod
    def hddot() -> sp.Expr:
        s = SYM
        return 2 * (s.vx**2 + s.vy**2) + 2 * (s.d.T * s.u)[0]

    @staticmethod
    def A() -> sp.Matrix:
        return 2 * SYM.d.T

    @staticmethod
    def b() -> sp.Expr:
        s = SYM
        dv = (s.d.T * s.v)[0]
        dd = (s.d.T * s.d)[0]
        return -(2 * (s.vx**2 + s.vy**2) + 4 * s.lam * dv + s.lam**2 * (dd - s.r**2))


#: The paper's expressions (see :class:`_Paper`).
PAPER = _Paper()


def is_identity(lhs: Any, rhs: Any) -> bool:
    """Whether ``lhs - rhs`` is identically zero (expanded, then simplified if needed)."""
    diff = sp.expand(sp.sympify(lhs) - sp.sympify(rhs))
    if diff == 0:
        return True
    return bool(sp.simplify(diff) == 0)


def cases_of_max(expr: sp.Expr, arg: sp.Expr, *, name: str = "c") -> tuple[sp.Expr, sp.Expr, sp.Symbol]:
    """Split ``expr`` containing ``Max(0, arg)`` into its two cases.

    Returns ``(expr_if_arg_le_0, expr_if_arg_gt_0, c)``: in the first ``Max(0, arg)`` is
    replaced by 0, in the second by ``arg``; ``c`` is a fresh real symbol the caller
    may substitute for ``arg`` with a sign assumption.
    """
    c = sp.Symbol(name, real=True)
    mx = sp.Max(0, arg)
    return expr.subs(mx, 0), expr.subs(mx, arg), c


# ---- exact test points ------------------------------------------------------------------


def dyadic(rng: np.random.Generator, lo: float, hi: float, bits: int = 6) -> Fraction:
    """A dyadic rational ``k / 2**bits`` in ``[lo, hi]``; float64 holds it and small products exactly."""
    k = int(rng.integers(int(np.ceil(lo * 2**bits)), int(np.floor(hi * 2**bits)) + 1))
    return Fraction(k, 2**bits)


def pythagorean_vector(rng: np.random.Generator, norm: Fraction) -> tuple[Fraction, Fraction]:
    """A rational vector of exactly the rational Euclidean norm ``norm``.

    From the parametrisation of Pythagorean triples: ``((m^2 - n^2), 2 m n) / (m^2 + n^2)``
    is a rational unit vector; random signs and order cover every quadrant.
    """
    m, n = (int(x) for x in rng.integers(1, 12, size=2))
    if m == n:
        m += 1
    q = m * m + n * n
    cx, cy = Fraction(m * m - n * n, q), Fraction(2 * m * n, q)
    if rng.integers(2):
        cx, cy = cy, cx
    sx, sy = (1 if rng.integers(2) else -1), (1 if rng.integers(2) else -1)
    return sx * cx * norm, sy * cy * norm


def rational_state(rng: np.random.Generator, params: FilterParams, *, speed: float = 3.0,
                   reach: float = 4.0) -> dict[str, Any]:
    """A random exact state: ``p``, ``v`` dyadic, ``u_nom`` of rational norm (saturated or not).

    Returns a dict with Fraction components ``p``, ``v``, ``u`` and the exact ``norm_u``.
    """
    ox, oy = (Fraction(c) for c in params.obstacle_center)
    p = (ox + dyadic(rng, -reach, reach), oy + dyadic(rng, -reach, reach))
    v = (dyadic(rng, -speed, speed), dyadic(rng, -speed, speed))
    norm = Fraction(int(rng.integers(1, 64)), 16)  # 1/16 .. 4: both sides of U_max = 2
    u = pythagorean_vector(rng, norm)
    return {"p": p, "v": v, "u": u, "norm_u": norm}


def approx(x: Any, spec: str = "g") -> str:
    """An exact number (Fraction, sympy, int) formatted as a float for an evidence line, never raising.

    At extreme parameters (``lam = 1e300``) an exact value can exceed the float64 range, where
    ``float(x)`` raises ``OverflowError``; it is then printed with six significant digits from a
    decimal quotient of its numerator and denominator.
    """
    try:
        f = float(x)
    except OverflowError:
        f = math.inf
    if not math.isinf(f):
        return format(f, spec)
    if isinstance(x, int | Fraction):
        import decimal

        q = Fraction(x)
        with decimal.localcontext() as ctx:
            ctx.prec = 20
            text = format(decimal.Decimal(q.numerator) / decimal.Decimal(q.denominator), spec if "." in spec else ".6g")
        mant, _, exp = text.partition("e")
        if "." in mant:  # as float's "g" prints: no trailing zeros
            mant = mant.rstrip("0").rstrip(".")
        return f"{mant}e{exp}" if exp else mant
    return str(sp.N(x, 6))  # sympy's own printing of a value beyond the float range (or a true infinity)


def frac_params(params: FilterParams) -> dict[str, Fraction]:
    """The parameters as exact rationals (the float values, exactly)."""
    return {
        "lam": Fraction(params.lam), "u_max": Fraction(params.u_max), "r": Fraction(params.obstacle_radius),
        "eps": Fraction(params.eps), "ox": Fraction(params.obstacle_center[0]),
        "oy": Fraction(params.obstacle_center[1]),
    }


# ---- running ----------------------------------------------------------------------------


@contextlib.contextmanager
def quiet_stdout() -> Iterator[None]:
    """Silence the C-level stdout for a block (qpOASES prints its banner on every solve).

    The file descriptor is redirected, not ``sys.stdout``: the banner is a C ``printf``.
    """
    sys.stdout.flush()
    try:
        fd = sys.stdout.fileno()
    except (AttributeError, OSError, ValueError):  # no real descriptor (captured): nothing to redirect
        yield
        return
    saved = os.dup(fd)
    try:
        with open(os.devnull, "w") as null:
            os.dup2(null.fileno(), fd)
            try:
                yield
            finally:
                sys.stdout.flush()
                os.dup2(saved, fd)
    finally:
        os.close(saved)


def print_rows(claims: Sequence[Claim]) -> None:
    """Print claim rows as the ``.venv/bin/python -m cbfverify.proofs.<name>`` entry points do."""
    for c in claims:
        print(f"{c.id:28s} {c.verdict:13s} {c.states_checked:>8,d}  {c.evidence}")
