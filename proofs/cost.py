"""Execution cost: "a strictly bounded, deterministic number of floating-point operations, independent of the state".

Run ``.venv/bin/python -m cbfverify.proofs.cost`` to print the claim rows.

The formulas are traced with a counting number type (:class:`Counted`): every ``+ - * /``,
square root and comparison on a traced value is counted, and the outcome of every comparison
is recorded, so each trace identifies its control-flow path. A straight-line program with ``k``
data-dependent selects has at most ``2^k`` paths; when traces covering all ``2^k`` outcome
vectors have been seen, the maximum count over them bounds every execution.

* ``claim-bounded-flops``: checked as the paper states it (bounded *and* independent of the
  state or nominal command, "no conditional branches beyond the single max") on the paper's
  own (13) + (16) as printed (:func:`paper_filter`): two states with different counts refute
  the independence; the same holds for the implementation's ``filter_components``.
* ``claim-bounded-flops-corrected``: what holds: every path is straight-line, all ``2^k``
  paths are enumerated, so the count is bounded by the maximum; the per-path counts are listed.
"""

from __future__ import annotations

import itertools
import math
from collections import Counter
from collections.abc import Callable
from fractions import Fraction
from typing import Any

from cbfverify.proofs._common import frac_params, print_rows

from cbfverify import formulas
from cbfverify.claims import Claim
from cbfverify.params import FilterParams
from cbfverify.verify import CheckContext, register_check

__all__ = ["Counted", "count_ops", "paper_filter", "prove_bounded", "prove_bounded_corrected", "reference_filter"]


class _Tape:
    """The operation counter and the comparison outcomes of one trace."""

    def __init__(self) -> None:
        self.ops: Counter[str] = Counter()
        self.branches: list[bool] = []


class Counted:
    """A real number (kept exact as a Fraction) that counts every arithmetic operation on it."""

    __slots__ = ("tape", "x")

    def __init__(self, x: Any, tape: _Tape) -> None:
        self.x: Fraction = x.x if isinstance(x, Counted) else Fraction(x)
        self.tape = tape

    def _op(self, name: str, value: Any) -> Counted:
        self.tape.ops[name] += 1
        return Counted(value, self.tape)

    @staticmethod
    def _v(o: Any) -> Fraction:
        return o.x if isinstance(o, Counted) else Fraction(o)

    def __add__(self, o: Any) -> Counted:
        return self._op("add", self.x + self._v(o))

    __radd__ = __add__

    def __sub__(self, o: Any) -> Counted:
        return self._op("add", self.x - self._v(o))

    def __rsub__(self, o: Any) -> Counted:
        return self._op("add", self._v(o) - self.x)

    def __mul__(self, o: Any) -> Counted:
        return self._op("mul", self.x * self._v(o))

    __rmul__ = __mul__

    def __truediv__(self, o: Any) -> Counted:
        return self._op("div", self.x / self._v(o))

    def __rtruediv__(self, o: Any) -> Counted:
        return self._op("div", self._v(o) / self.x)

    def __neg__(self) -> Counted:
        return self._op("neg", -self.x)

    def _cmp(self, result: bool) -> bool:
        self.tape.ops["cmp"] += 1
        self.tape.branches.append(result)
        return result

    def __gt__(self, o: Any) -> bool:
        return self._cmp(self.x > self._v(o))

    def __ge__(self, o: Any) -> bool:
        return self._cmp(self.x >= self._v(o))

    def __lt__(self, o: Any) -> bool:
        return self._cmp(self.x < self._v(o))

    def __le__(self, o: Any) -> bool:
        return self._cmp(self.x <= self._v(o))

    def sqrt(self) -> Counted:
        """Counted square root (exact where the argument is a rational square, else rounded to a Fraction)."""
        n, d = self.x.numerator, self.x.denominator
        rn, rd = math.isqrt(n), math.isqrt(d)
        val = Fraction(rn, rd) if rn * rn == n and rd * rd == d else Fraction(math.sqrt(float(self.x)))
        return self._op("sqrt", val)


FilterFn = Callable[..., tuple[Any, Any]]


def reference_filter(px: Any, py: Any, vx: Any, vy: Any, ux: Any, uy: Any, q: dict[str, Any]) -> tuple[Any, Any]:
    """One filter step as the reference runs it: the norm (2 mul, 1 add, 1 sqrt), then ``filter_components``."""
    norm = (ux * ux + uy * uy).sqrt()
    return formulas.filter_components(px, py, vx, vy, ux, uy, norm, q["lam"], q["u_max"], q["ox"], q["oy"], q["r"],
                                      q["eps"])


def paper_filter(px: Any, py: Any, vx: Any, vy: Any, ux: Any, uy: Any, q: dict[str, Any]) -> tuple[Any, Any]:
    """(11), (12), (13), (16) transcribed as printed, each case of a ``{`` evaluated only when taken."""
    dx, dy = px - q["ox"], py - q["oy"]
    ax, ay = 2 * dx, 2 * dy
    b = -(2 * (vx * vx + vy * vy) + 4 * q["lam"] * (dx * vx + dy * vy) + q["lam"] * q["lam"] * (dx * dx + dy * dy
                                                                                                - q["r"] * q["r"]))
    norm = (ux * ux + uy * uy).sqrt()
    if norm <= q["u_max"]:  # (13)
        sx, sy = ux, uy
    else:
        sx, sy = q["u_max"] * ux / norm, q["u_max"] * uy / norm
    a2 = ax * ax + ay * ay
    if a2 < q["eps"]:  # (16)
        return sx, sy
    mu = (b - (ax * sx + ay * sy)) / a2
    mu = mu if mu > 0 else 0  # the max of (14)
    return sx + mu * ax, sy + mu * ay


def paper_projection_only(px: Any, py: Any, vx: Any, vy: Any, ux: Any, uy: Any, q: dict[str, Any]
                          ) -> tuple[Any, Any]:
    """(11), (12) and (14) alone, applied to ``u`` as the already saturated command (no (13), no (16))."""
    dx, dy = px - q["ox"], py - q["oy"]
    ax, ay = 2 * dx, 2 * dy
    b = -(2 * (vx * vx + vy * vy) + 4 * q["lam"] * (dx * vx + dy * vy) + q["lam"] * q["lam"] * (dx * dx + dy * dy
                                                                                                - q["r"] * q["r"]))
    mu = (b - (ax * ux + ay * uy)) / (ax * ax + ay * ay)
    mu = mu if mu > 0 else 0  # the max of (14)
    return ux + mu * ax, uy + mu * ay


def count_ops(filt: FilterFn, state: tuple[Fraction, ...], params: FilterParams) -> tuple[int, tuple[bool, ...]]:
    """Total operations of one traced step and its path (the outcomes of its comparisons)."""
    tape = _Tape()
    q = {k: v for k, v in frac_params(params).items()}
    args = [Counted(s, tape) for s in state]
    filt(*args, q)
    return sum(tape.ops.values()), tuple(tape.branches)


def _probe_states(params: FilterParams) -> list[tuple[Fraction, ...]]:
    """Exact states covering every combination of saturated / not, active / not, safeguard / not."""
    q = frac_params(params)
    ox, oy, r = q["ox"], q["oy"], q["r"]
    tiny = Fraction(math.sqrt(params.eps)) / 8  # ||A||^2 = 4 tiny^2 < eps
    out: list[tuple[Fraction, ...]] = []
    for (dxy, v), u in itertools.product(
        (((3 * r, 0), (0, 0)),  # far, at rest: the constraint is inactive for a small u
         ((Fraction(11, 10) * r, 0), (-Fraction(11, 10) * r * q["lam"], 0)),  # near, moving in: active
         ((tiny, 0), (0, 0)),  # in the safeguard disk, at rest: b > 0 = A u
         ((tiny, 0), (0, 10 * r * q["lam"]))),  # in the disk, fast: b < 0 (inactive)
        ((Fraction(3, 5) * q["u_max"] / 2, Fraction(4, 5) * q["u_max"] / 2),  # unsaturated, norm U/2
         (Fraction(3, 5) * q["u_max"] * 2, Fraction(4, 5) * q["u_max"] * 2)),  # saturated, norm 2U
    ):
        vx, vy = (Fraction(c) for c in v)  # type: ignore[call-overload]  # v: a pair of Fractions or ints
        out.append((ox + dxy[0], oy + dxy[1], vx, vy, u[0], u[1]))
        out.append((ox + dxy[0], oy + dxy[1], vx, vy, -u[0], -u[1]))
    return out


def _paths(filt: FilterFn, params: FilterParams) -> tuple[dict[tuple[bool, ...], set[int]], list[tuple[Any, ...]]]:
    paths: dict[tuple[bool, ...], set[int]] = {}
    states = _probe_states(params)
    witnesses: dict[int, tuple[Fraction, ...]] = {}
    for st in states:
        n, path = count_ops(filt, st, params)
        paths.setdefault(path, set()).add(n)
        witnesses.setdefault(n, st)
    return paths, [(n, witnesses[n]) for n in sorted(witnesses)]


def _recheck_counts(claim: Claim) -> bool:
    """Re-trace the two stored states through the printed filter; ``True`` if their counts still differ."""
    c = claim.counterexample or {}
    prm = FilterParams.from_dict(c["params"])
    counts = []
    for key in ("state_a", "state_b"):
        s = c[key]
        st = tuple(Fraction(x) for x in (*s["p"], *s["v"], *s["u_nom"]))
        counts.append(count_ops(paper_filter, st, prm)[0])
    return counts[0] != counts[1]


def prove_bounded(params: FilterParams, *, filt: FilterFn = paper_filter,
                  implementation: FilterFn = reference_filter) -> Claim:
    """The paper's statement: bounded and independent of the state or nominal command.

    Refuted iff two probe states give different counts under ``filt`` (the printed (13)+(16)
    by default); the implementation's counts are reported alongside.
    """
    paths, wit = _paths(filt, params)
    counts = sorted({n for v in paths.values() for n in v})
    impl_counts = sorted({n for v in _paths(implementation, params)[0].values() for n in v})
    # The paper's reasoning is about (14) alone: its count is indeed one number.
    only14 = sorted({n for v in _paths(paper_projection_only, params)[0].values() for n in v})
    independent = len(counts) == 1
    cex = None
    if not independent:
        (n1, s1), (n2, s2) = wit[0], wit[-1]
        cex = {"state_a": {"p": [float(s1[0]), float(s1[1])], "v": [float(s1[2]), float(s1[3])],
                           "u_nom": [float(s1[4]), float(s1[5])], "operations": n1},
               "state_b": {"p": [float(s2[0]), float(s2[1])], "v": [float(s2[2]), float(s2[3])],
                           "u_nom": [float(s2[4]), float(s2[5])], "operations": n2},
               "params": params.to_dict()}
    return Claim(
        id="claim-bounded-flops", kind="universal",
        statement="the filter executes in a strictly bounded, deterministic number of "
        "floating-point operations per timestep, independent of the state or nominal command (no conditional "
        "branches beyond the single max)", verdict="proved" if independent else "refuted",
        method="operation counting by tracing (13)+(16) as printed and cbfverify.formulas with a counting number type",
        states_checked=len(_probe_states(params)),
        evidence=(f"one count for every state: {counts[0]} operations" if independent else
                  f"(13) and (16) are case definitions: the printed filter takes {counts} operations depending on the "
                  f"state/command ({len(paths)} paths; the implementation: {impl_counts}); bounded by {max(counts)}, "
                  f"but not state-independent. (14) alone: {only14} (the paper's argument holds for (14), not for "
                  "the filter (13)+(16))"),
        counterexample=cex, recheck=None if independent else _recheck_counts,
        details={"paper_counts_per_path": {str(k): sorted(v) for k, v in paths.items()},
                 "implementation_counts": impl_counts, "projection_14_alone_counts": only14},
    )


def prove_bounded_corrected(params: FilterParams, *, filt: FilterFn = reference_filter) -> Claim:
    """What holds: each path is straight-line and all ``2^k`` paths are enumerated, so the count is bounded.

    Every trace of ``filt`` must make the same number ``k`` of comparisons (no data-dependent
    loop), each path a single count, and the probes must cover all ``2^k`` outcome vectors
    (otherwise an unseen path could be longer). Then ``max`` over the paths bounds every step.
    """
    paths, _ = _paths(filt, params)
    ks = {len(p) for p in paths}
    straight = len(ks) == 1 and all(len(v) == 1 for v in paths.values())
    k = next(iter(ks)) if len(ks) == 1 else -1
    # Infeasible outcome vectors do not exist here: the three comparisons (saturation, safeguard,
    # sign of mu) are decided by independent inputs, and the probes realise all of them.
    covered = straight and len(paths) == 2**k
    bound = max(n for v in paths.values() for n in v)
    ok = bool(straight and covered)
    per_path = {"".join("T" if b else "F" for b in p): sorted(v)[0] for p, v in sorted(paths.items())}
    return Claim(
        id="claim-bounded-flops-corrected", kind="proof",
        statement="the filter's operation count is bounded by a state-independent "
        "constant (its worst case over all control-flow paths); the count itself depends on which cases of (13) and "
        "(16) and of the max are taken, unless both sides of each case are evaluated and selected",
        verdict="proved" if ok else "refuted", method="counting-type traces of cbfverify.formulas covering every path",
        states_checked=len(_probe_states(params)),
        evidence=f"straight-line paths: {k} comparisons, all {2**k} outcome vectors traced; operations per path "
        f"{per_path}; bound = {bound}" if ok else
        f"not a finite enumerated set of straight-line paths (comparisons per trace: {sorted(ks)}, paths seen: "
        f"{len(paths)})", details={"per_path": per_path, "bound": bound},
    )


def cost_claims(ctx: CheckContext) -> list[Claim]:
    """Every claim row of this module."""
    return [prove_bounded(ctx.params), prove_bounded_corrected(ctx.params)]


@register_check("proofs-cost", order=160)
def check_cost(ctx: CheckContext) -> list[Claim]:
    """Operation count of the filter (Section IV, deterministic execution)."""
    return cost_claims(ctx)


if __name__ == "__main__":
    print_rows(cost_claims(CheckContext(quick=True)))
