"""The ECBF constraint: eqs. (7), (10)-(12), derived from the model and compared with paper and code.

Run ``.venv/bin/python -m cbfverify.proofs.ecbf`` to print the claim rows.

The left side of (7), ``E(x, u) = hddot + 2 lam hdot + lam^2 h``, is built from the
*derived* derivatives (:func:`cbfverify.proofs._common.derive_model`). ``E`` is shown affine in ``u``
(its Hessian in ``u`` vanishes); ``A`` is its coefficient row and ``b`` minus its ``u``-free
part, so ``E == A u - b`` identically and ``A u >= b`` is the same inequality as (7).

* ``eq-10``: (7) is the affine constraint ``A(x) u >= b(x)``.
* ``eq-11``: the paper's ``A = 2 (p - p_o)^T``.
* ``eq-12``: the paper's ``b``, *and* the paper's ``A u - b`` equals ``E`` identically, so
  ``A u >= b`` is equivalent to (7) with the stated sign convention (the opposite sign is
  shown to break the equivalence).
* ``impl-ecbf`` (toolkit): :func:`cbfverify.formulas.ecbf_coefficients`, run on sympy
  symbols, returns the derived ``A`` and ``b``.
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Any

import sympy as sp
from cbfverify.proofs._common import PAPER, SYM, derive_model, is_identity, print_rows

from cbfverify import formulas
from cbfverify.claims import Claim
from cbfverify.verify import CheckContext, register_check

__all__ = ["ecbf_claims", "impl_ecbf", "prove_eq10", "prove_eq11", "prove_eq12"]


def prove_eq10(ecbf: sp.Expr | None = None) -> Claim:
    """(10): the left side of (7) is affine in ``u``, equal to ``A u - b`` with the derived ``A``, ``b``."""
    m = derive_model()
    s = SYM
    e = m.ecbf if ecbf is None else sp.expand(ecbf)
    hess = sp.hessian(e, (s.ux, s.uy))
    affine = hess.is_zero_matrix
    A = sp.Matrix([e]).jacobian(s.u)
    b = -e.subs({s.ux: 0, s.uy: 0})
    identity = is_identity(e, (A * s.u)[0] - b)
    ok = bool(affine and identity)
    return Claim(
        id="eq-10", kind="proof",
        statement="substituting (8)-(9) into (7) gives the affine constraint A(x) u >= b(x) (10)",
        verdict="proved" if ok else "refuted",
        method="sympy: E = hddot + 2 lam hdot + lam^2 h from the derived derivatives; Hessian in u; E - (A u - b)",
        evidence="E is affine in u (zero Hessian) and E == A u - b identically, with A = dE/du, b = -E(u=0)" if ok
        else f"E is not affine in u (Hessian {hess.tolist()})",
        details={"E": str(e)},
    )


def prove_eq11(A_paper: sp.Matrix | None = None) -> Claim:
    """(11): ``A(x) = 2 (p - p_o)^T`` equals the derived coefficient row of ``u`` in (7)."""
    m = derive_model()
    A = PAPER.A() if A_paper is None else sp.Matrix(A_paper)
    ok = A.shape == (1, 2) and all(is_identity(m.A[k], A[k]) for k in range(2))
    return Claim(
        id="eq-11", kind="proof",
        statement="A(x) = 2 (p - p_o)^T in R^{1x2} (11)", verdict="proved" if ok else "refuted",
        method="sympy: A = d E / d u from the derivation; compared with (11)",
        evidence=f"derived A = {list(m.A)}, equal to (11)" if ok else f"derived A = {list(m.A)}, stated {list(A)}",
        counterexample=None if ok else {"derived": [str(a) for a in m.A], "stated": [str(a) for a in A]},
    )


def prove_eq12(b_paper: sp.Expr | None = None, A_paper: sp.Matrix | None = None) -> Claim:
    """(12), and the equivalence of ``A u >= b`` with (7) under the paper's sign convention.

    Three identities: derived ``b`` == paper ``b``; ``E == A_paper u - b_paper`` (so
    ``A u >= b`` iff ``E >= 0``, which is (7)); and, to show the convention matters,
    ``E != A u + b`` (moving the terms across *without* the sign flip gives another set).
    """
    m = derive_model()
    s = SYM
    b = PAPER.b() if b_paper is None else b_paper
    A = PAPER.A() if A_paper is None else sp.Matrix(A_paper)
    same_b = is_identity(m.b, b)
    equivalent = is_identity(m.ecbf, (A * s.u)[0] - b)
    wrong_sign_differs = not is_identity(m.ecbf, (A * s.u)[0] + b)
    ok = bool(same_b and equivalent and wrong_sign_differs)
    residual = sp.expand(m.ecbf - ((A * s.u)[0] - b))
    return Claim(
        id="eq-12", kind="proof",
        statement="b(x) = -(2||v||^2 + 4 lam (p - p_o)^T v + lam^2 (||p - p_o||^2 - r_o^2)) (12), and "
        "A u >= b is equivalent to the ECBF condition (7) (sign convention of (12))",
        verdict="proved" if ok else "refuted",
        method="sympy: derived b = -E(u = 0) vs (12); E - (A u - b) == 0 identically; E - (A u + b) != 0",
        evidence="derived b equals (12); hddot + 2 lam hdot + lam^2 h == A u - b identically, so A u >= b iff (7); "
        "with the opposite sign the identity fails" if ok else
        f"b equal to (12): {same_b}; E == A u - b: {equivalent} (residual {residual})",
        counterexample=None if ok else {"derived_b": str(m.b), "stated_b": str(sp.expand(b)),
                                        "E_minus_(Au-b)": str(residual)},
        details={"derived_b": str(m.b)},
    )


def impl_ecbf(coefficients: Callable[..., Any] = formulas.ecbf_coefficients) -> Claim:
    """:func:`cbfverify.formulas.ecbf_coefficients` run on sympy symbols equals the derived ``A``, ``b``."""
    m = derive_model()
    s = SYM
    ax, ay, b = coefficients(s.px - s.ox, s.py - s.oy, s.vx, s.vy, s.lam, s.r)
    ok = is_identity(ax, m.A[0]) and is_identity(ay, m.A[1]) and is_identity(b, m.b)
    return Claim(
        id="impl-ecbf", kind="proof",
        statement="cbfverify.formulas.ecbf_coefficients computes the derived A (11) and b (12)",
        verdict="proved" if ok else "refuted", subject="toolkit",
        method="the implementation executed on sympy symbols, compared identically with the derivation",
        evidence="ecbf_coefficients(symbols) == derived (A, b) identically" if ok else
        f"ecbf_coefficients(symbols) = ({ax}, {ay}, {sp.expand(b)}) differs from the derivation",
        counterexample=None if ok else {"implementation": [str(ax), str(ay), str(sp.expand(b))],
                                        "derived": [str(m.A[0]), str(m.A[1]), str(m.b)]},
    )


def ecbf_claims(ctx: CheckContext) -> list[Claim]:
    """Every claim row of this module (purely symbolic: the context's budget does not matter)."""
    return [prove_eq10(), prove_eq11(), prove_eq12(), impl_ecbf()]


@register_check("proofs-ecbf", order=110)
def check_ecbf(ctx: CheckContext) -> list[Claim]:
    """The ECBF constraint (10)-(12) derived from (1), (5), (7)."""
    return ecbf_claims(ctx)


if __name__ == "__main__":
    print_rows(ecbf_claims(CheckContext(quick=True)))
