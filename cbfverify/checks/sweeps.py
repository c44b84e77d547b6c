r"""Verification at scale: stratified sweeps and hypothesis search over the state space (issue 5).

Checks 300-399 of ``cbfverify verify``. Each property of the paper's filter is one claim row:

* ``thm-II.2``: :math:`A(x)u^* \ge b(x)` wherever :math:`\|A\|^2 \ge \epsilon`, judged against the
  rigorous rounding bound of :func:`cbfverify.rounding.ecbf_residual`;
* ``prop-II.4``: the closed-form test (18) against an independent decision (extended precision
  with a rigorous bound, exact rationals near the boundary, and OSQP's min-norm QP with
  primal/dual certificates);
* ``sat-bound``: :math:`\|\tilde u\| \le U_{\max}` after the saturation (13);
* ``norm-exceedance``: how often, how far and where :math:`\|u^*\| > U_{\max}` (Section II-F);
* ``idempotence``: filtering :math:`u^*` again returns :math:`u^*` (where :math:`\|u^*\| \le U_{\max}`);
* ``minimality``: :math:`u^*` is the solution of the QP (15), against OSQP.

Every row combines a stratified numpy sweep (:mod:`cbfverify.sampling`, in chunks so that
memory stays bounded) with a hypothesis search (:mod:`cbfverify.strategies`, seeded from
the run's seed, no example database) whose shrunk counterexample, if any, goes in the report.
Each ``*_claim`` function takes the implementation under test as a parameter (the
reference by default), so a test can feed it a broken filter and watch it fail.

Registered checks: ``sweep`` (order 300: ``thm-II.2`` and ``prop-II.4`` from one pass over the
same ``ctx.states`` states, :func:`sweep_claims`), ``sat-bound`` (320), ``norm-exceedance`` (330),
``idempotence`` (340), ``minimality`` (350). See ``docs/verification.md``.
"""

from __future__ import annotations

import functools
import math
import random
from collections.abc import Callable, Iterator
from dataclasses import dataclass
from fractions import Fraction
from typing import Any

import numba
import numpy as np
import osqp
import scipy.sparse as sp
from hypothesis import HealthCheck, Phase, find, settings, target
from hypothesis.errors import NoSuchExample
from numpy.typing import NDArray

from cbfverify import _canary, _kernels, rounding, stats
from cbfverify.chunks import Chunk, plan_groups, run_chunks
from cbfverify.claims import Claim
from cbfverify.errors import SolverError
from cbfverify.feasibility import is_feasible
from cbfverify.filters import safety_filter, saturate
from cbfverify.params import FilterParams
from cbfverify.sampling import STRATA, STRATUM_DOCS, StateBatch, sample
from cbfverify.strategies import State, pinned_constants, states
from cbfverify.verify import CheckContext, register_check

__all__ = [
    "CHUNK",
    "SearchResult",
    "allocate",
    "classify_feasibility",
    "classify_residual",
    "idempotence_claim",
    "minimality_claim",
    "norm_exceedance_claim",
    "prop_ii4_claim",
    "sat_bound_claim",
    "solver_feasibility",
    "sweep_claims",
    "thm_ii2_claim",
]

FilterFn = Callable[..., NDArray[np.float64]]
FeasibleFn = Callable[..., NDArray[np.bool_]]
SaturateFn = Callable[..., NDArray[np.float64]]

#: States per chunk: ~20 extended-precision temporaries of 16 bytes each stay near 100 MB.
CHUNK = 1 << 18
#: Strata whose states the reference evaluates one by one at 256 bits (every intermediate leaves
#: the float64 range: ~0.5 ms a state), so they get a capped share of a sweep.
EXTREME = ("huge", "tiny")
_BIG = float(np.finfo(np.float64).max)
_DT: Any = rounding.SWEEP_DTYPE


# ---- budget ------------------------------------------------------------------------------------

def allocate(total: int, *, extreme_cap: int | None = None) -> dict[str, int]:
    """Split ``total`` states over :data:`cbfverify.sampling.STRATA`.

    The extreme strata get ``min(share, extreme_cap)`` states (default cap
    ``max(200, total // 10000)``: 1,000 of 10^7), the others share the rest equally;
    the counts sum to ``total`` exactly.
    """
    cap = max(200, total // 10_000) if extreme_cap is None else extreme_cap
    share = total // len(STRATA)
    counts = {s: min(share, cap) if s in EXTREME else 0 for s in STRATA}
    rest = total - sum(counts.values())
    normal = [s for s in STRATA if s not in EXTREME]
    for i, s in enumerate(normal):
        counts[s] = rest // len(normal) + (1 if i < rest % len(normal) else 0)
    return counts


def _chunks(counts: dict[str, int], rng: np.random.Generator, prm: FilterParams) -> Iterator[StateBatch]:
    for s in STRATA:
        left = counts.get(s, 0)
        while left > 0:
            m = min(CHUNK, left)
            with np.errstate(all="ignore"):
                yield sample(s, m, rng, prm)
            left -= m


def _state(batch: StateBatch, i: int, **extra: Any) -> dict[str, Any]:
    return {"stratum": batch.stratum, "p": batch.p[i].tolist(), "v": batch.v[i].tolist(),
            "u_nom": batch.u_nom[i].tolist(), **extra}


def _f(x: Any) -> float:
    return float(x)


# ---- hypothesis search ------------------------------------------------------------------------

@dataclass(frozen=True, slots=True)
class SearchResult:
    """Outcome of one adversarial hypothesis search.

    Parameters
    ----------
    examples
        Examples hypothesis generated (including its shrinking attempts when it found one).
    counterexample
        The shrunk counterexample, JSON-ready, or ``None``.
    """

    examples: int
    counterexample: dict[str, Any] | None

    @property
    def found(self) -> bool:
        """Whether a counterexample was found."""
        return self.counterexample is not None

    def summary(self) -> str:
        """One line for the evidence column."""
        if self.found:
            return f"hypothesis: shrunk counterexample after {self.examples} examples"
        return f"hypothesis: no counterexample in {self.examples} examples"


def _search(prm: FilterParams, judge: Callable[[State], tuple[bool, float, dict[str, Any]]], *,
            seed: int, max_examples: int, strata: tuple[str, ...] | None = None) -> SearchResult:
    """Search for a state where ``judge`` reports a violation; shrink it.

    ``judge(state) -> (violated, score, info)``; hypothesis is steered towards large
    ``score`` (by :func:`hypothesis.target`). Deterministic: seeded from ``seed``, no database.
    """
    if max_examples <= 0:
        return SearchResult(0, None)
    calls = [0]

    def condition(s: State) -> bool:
        calls[0] += 1
        try:
            bad, score, _ = judge(s)
        except Exception:  # an implementation that raises on a valid state is a counterexample too
            return True
        if math.isfinite(score):
            target(float(max(min(score, 1e300), -1e300)))
        return bad

    cfg = settings(max_examples=max_examples, database=None, deadline=None, derandomize=False,
                   suppress_health_check=list(HealthCheck), report_multiple_bugs=False,
                   phases=(Phase.generate, Phase.target, Phase.shrink))
    try:
        with pinned_constants():  # independent of the modules loaded (strategies.pinned_constants)
            ex = find(states(prm, strata=strata), condition, settings=cfg, random=random.Random(seed))
    except NoSuchExample:
        return SearchResult(calls[0], None)
    try:
        _, score, info = judge(ex)
    except Exception as err:
        info, score = {"raised": f"{type(err).__name__}: {err}"}, math.inf
    cex = {"p": ex.p.tolist(), "v": ex.v.tolist(), "u_nom": ex.u_nom.tolist(), "score": score, **info}
    return SearchResult(calls[0], cex)


def _one(s: State) -> tuple[NDArray[np.float64], NDArray[np.float64], NDArray[np.float64]]:
    return s.p.reshape(1, 2), s.v.reshape(1, 2), s.u_nom.reshape(1, 2)


def _search_budget(ctx: CheckContext) -> int:
    # Examples per property: a few hundred is where hypothesis' targeting and shrinking pay off;
    # fewer under --quick so that the CI budget holds.
    return 100 if ctx.quick else 400


# ---- shared extended-precision pieces -----------------------------------------------------------

def _ext_saturate(u: NDArray[np.float64], u_max: float) -> tuple[Any, Any, Any]:
    U = u.astype(_DT)
    n = np.sqrt(U[:, 0] * U[:, 0] + U[:, 1] * U[:, 1])
    with np.errstate(divide="ignore", invalid="ignore"):
        k = np.where(n > u_max, _DT(u_max) / n, _DT(1))
    return U[:, 0] * k, U[:, 1] * k, n


def _guard_classes(p: NDArray[np.float64], prm: FilterParams) -> tuple[Any, Any, Any, Any, Any, Any]:
    r"""Offsets, ``||A||^2`` (extended) and the masks guarded / dropped / threshold band.

    The float64 value of :math:`\|A\|^2` the filter compares with ``eps`` has relative error
    :math:`\le\gamma_4` (one rounding of ``p - p_o``, squares, sum; the factor 4 is exact), and
    so has ours: :math:`\gamma_8` covers both, so outside the band ``eps (1 +- gamma_8)`` the
    branch (16) takes is known (for the reference the two values are in fact bit-identical).
    """
    P = p.astype(_DT)
    dx = P[:, 0] - _DT(prm.obstacle_center[0])
    dy = P[:, 1] - _DT(prm.obstacle_center[1])
    a2 = 4 * (dx * dx + dy * dy)
    g8 = rounding.gamma(8)
    guarded = a2 >= _DT(prm.eps) * _DT(1 + g8)
    dropped = a2 < _DT(prm.eps) * _DT(1 - g8)
    band = ~guarded & ~dropped
    return dx, dy, a2, guarded, dropped, band


# ---- compiled kernels (float64 with the rigorous bounds of cbfverify.rounding) ------------------
#
# The sweeps run these numba kernels on every state: the bound formulas of cbfverify.rounding are
# compiled from the same source (rounding.*_terms) the numpy wrappers evaluate. A state whose
# inputs leave [SAFE_MIN, SAFE_MAX] (where the float64 derivation stops holding) is flagged and
# re-evaluated in extended precision by the numpy path; so is every state float64 leaves
# undecided (within its rounding bound), since extended precision decides most of them.

# The two sweep kernels below are compiled without numba's on-disk cache: a cached kernel is
# invalidated only when *its own* file changes, not when a function it inlines (the bounds in
# cbfverify/rounding.py) does, and a stale bound would go unnoticed. Compiling costs ~1.5 s a run.
_resid = _kernels._jit(rounding.ecbf_residual_terms)
_ferr = _kernels._jit(rounding.filter_error_bound_terms)
_fmargin = _kernels._jit(rounding.feasibility_margin_terms)
_G8, _G10 = rounding.gamma(8), rounding.gamma(10)
_ETA = 2.0**-1074
_SMIN, _SMAX = rounding.SAFE_MIN, rounding.SAFE_MAX


@numba.njit(cache=True, error_model="numpy")
def _safe(x: float) -> bool:
    a = abs(x)
    return (a == 0.0) | ((a >= _SMIN) & (a <= _SMAX))


@numba.njit(cache=False, error_model="numpy")
def _thm_kernel(p, v, u, out, lam, u_max, ox, oy, r, eps, code, margin, tol, flags):  # type: ignore[no-untyped-def]
    """Per state: the class code of :func:`classify_residual`, the relative margin, the tolerance D."""
    n = p.shape[0]
    for i in range(n):
        px, py, vx, vy, ux, uy = p[i, 0], p[i, 1], v[i, 0], v[i, 1], u[i, 0], u[i, 1]
        qx, qy = out[i, 0], out[i, 1]
        safe = (_safe(px) & _safe(py) & _safe(vx) & _safe(vy) & _safe(ux) & _safe(uy) & _safe(qx) & _safe(qy)
                & _safe(ox) & _safe(oy) & _safe(px - ox) & _safe(py - oy))
        dx = px - ox
        dy = py - oy
        res, scale = _resid(dx, dy, vx, vy, qx, qy, lam, r)
        bound = _G10 * scale + 8.0 * _ETA
        a2 = 4.0 * (dx * dx + dy * dy)
        guarded = a2 >= eps * (1.0 + _G8)
        dropped = a2 < eps * (1.0 - _G8)
        nrm = math.sqrt(ux * ux + uy * uy)
        sx, sy = _kernels._sat(ux, uy, nrm, u_max)
        _, _, b = _kernels._ecbf(dx, dy, vx, vy, lam, r)
        mu = (b - 2.0 * (dx * sx + dy * sy)) / (a2 if guarded else 1.0)
        mu = mu if (mu > 0.0) & guarded else 0.0
        e_f = _ferr(dx, dy, vx, vy, sx, sy, mu, nrm, qx, qy, lam, u_max, r)
        d = math.sqrt(a2) * e_f
        c = 0 if res - bound >= 0.0 else (2 if res + bound < -d else 1)
        if (not guarded) & (not dropped) & (c != 0):
            c = 4
        if dropped:
            c = 3
        if (abs(qx) >= _BIG) | (abs(qy) >= _BIG):
            c = 5
        if not ((abs(qx) <= _BIG) & (abs(qy) <= _BIG)):
            c = 2  # NaN or infinite output: no command at all, a violation
        code[i] = c
        margin[i] = res / scale if scale > 0.0 else 0.0
        tol[i] = d
        flags[i] = (not safe) | (not (scale <= _BIG)) | (not (abs(res) <= _BIG)) | (not (d <= _BIG))


@numba.njit(cache=False, error_model="numpy")
def _feas_kernel(p, v, lam, u_max, ox, oy, r, dec, need, rel, norm_a):  # type: ignore[no-untyped-def]
    """Per state: test (18) decided from the float64 margin where it exceeds its rigorous bound."""
    n = p.shape[0]
    for i in range(n):
        px, py, vx, vy = p[i, 0], p[i, 1], v[i, 0], v[i, 1]
        safe = _safe(px) & _safe(py) & _safe(vx) & _safe(vy) & _safe(ox) & _safe(oy) & _safe(px - ox) & _safe(py - oy)
        dx = px - ox
        dy = py - oy
        m, scale, na = _fmargin(dx, dy, vx, vy, lam, u_max, r)
        bound = _G10 * scale + 8.0 * _ETA
        dec[i] = m >= 0.0
        need[i] = (not safe) | (not (abs(m) > bound)) | (not (scale <= _BIG))
        rel[i] = m / scale if scale > 0.0 else 0.0
        norm_a[i] = na


def classify_residual_fast(p: NDArray[np.float64], v: NDArray[np.float64], u_nom: NDArray[np.float64],
                           u_star: NDArray[np.float64], prm: FilterParams
                           ) -> tuple[NDArray[np.int8], NDArray[np.float64]]:
    """:func:`classify_residual`'s codes and relative margins, by the compiled float64 kernel.

    States the kernel flags (out of the safe range) are classified by :func:`classify_residual`
    in extended precision; states float64 leaves within rounding get their residual and its
    bound re-evaluated in extended precision (:func:`cbfverify.rounding.ecbf_residual`), which
    certifies most of them. Same classes, same rigour, about 20x faster.
    """
    n = p.shape[0]
    code = np.empty(n, dtype=np.int8)
    margin = np.empty(n)
    tol = np.empty(n)
    flags = np.empty(n, dtype=np.bool_)
    ox, oy = prm.obstacle_center
    _canary.ensure("sweeps.theorem")
    _thm_kernel(p, v, u_nom, np.ascontiguousarray(u_star, dtype=np.float64), prm.lam, prm.u_max, ox, oy,
                prm.obstacle_radius, prm.eps, code, margin, tol, flags)
    fl = np.flatnonzero(flags)
    if len(fl):
        c = classify_residual(p[fl], v[fl], u_nom[fl], u_star[fl], prm)
        code[fl] = c["code"]
        margin[fl] = c["margin"].astype(np.float64)
    ref = np.flatnonzero(~flags & ((code == 1) | (code == 4)))
    if len(ref):
        res, bound, scale = rounding.ecbf_residual(p[ref], v[ref], u_star[ref], prm.lam, prm.obstacle_center,
                                                   prm.obstacle_radius)
        cert = res - bound >= 0
        viol = (res + bound < -tol[ref]) & (code[ref] == 1)
        code[ref] = np.where(cert, 0, np.where(viol, 2, code[ref]))
        with np.errstate(divide="ignore", invalid="ignore"):
            margin[ref] = np.where(scale > 0, res / scale, 0).astype(np.float64)
    return code, margin


# ---- thm-II.2 ---------------------------------------------------------------------------------

#: Class codes of :func:`classify_residual`.
RESIDUAL_CLASSES = ("certified", "within-rounding", "violated", "safeguard", "threshold-band", "out-of-range")


def classify_residual(p: NDArray[np.float64], v: NDArray[np.float64], u_nom: NDArray[np.float64],
                      u_star: NDArray[np.float64], prm: FilterParams) -> dict[str, Any]:
    r"""Classify each state's filtered command against Theorem II.2, :math:`A u^* \ge b`.

    With :math:`\hat R, E_R` from :func:`cbfverify.rounding.ecbf_residual` (so the exact
    residual of the float output lies in :math:`[\hat R - E_R, \hat R + E_R]`) and
    :math:`D = \|A\| E_f`, :math:`E_f` the reference filter's forward error bound
    (:func:`cbfverify.rounding.filter_error_bound_array`): the largest deficit
    :math:`b - A u^*` that rounding of a correct float64 filter can produce:

    * ``certified``: :math:`\hat R - E_R \ge 0`, so :math:`A u^* \ge b` holds exactly;
    * ``violated``: :math:`\hat R + E_R < -D`: a deficit beyond any rounding of the filter;
    * ``within-rounding``: neither;
    * ``safeguard``: :math:`\|A\|^2 < \epsilon`: (16) drops the constraint (outside (14));
    * ``threshold-band``: :math:`\|A\|^2` within :math:`\gamma_6` of :math:`\epsilon`, where the
      float64 comparison of (16) may go either way, and not certified;
    * ``out-of-range``: the output was clamped to the largest float64 (exact :math:`u^*` not representable);
      a NaN or infinite output counts as ``violated``.

    Returns
    -------
    dict
        ``code`` (int8 index into :data:`RESIDUAL_CLASSES`), ``residual``, ``bound``,
        ``tolerance``, ``margin`` (:math:`\hat R/\hat S`, relative), all of shape ``(n,)``.
    """
    dx, dy, a2, guarded, dropped, band = _guard_classes(p, prm)
    res, ebound, scale = rounding.ecbf_residual(p, v, u_star, prm.lam, prm.obstacle_center, prm.obstacle_radius)
    sx, sy, nu = _ext_saturate(u_nom, prm.u_max)
    V = v.astype(_DT)
    lam, umax, r = prm.lam, prm.u_max, prm.obstacle_radius
    b = -((2 * (V[:, 0] ** 2 + V[:, 1] ** 2) + 4 * lam * (dx * V[:, 0] + dy * V[:, 1]))
          + lam * lam * (dx * dx + dy * dy - r * r))
    with np.errstate(divide="ignore", invalid="ignore"):
        mu = np.where(guarded, np.maximum((b - 2 * (dx * sx + dy * sy)) / a2, 0), 0)
    us = u_star.astype(_DT)
    e_f = rounding.filter_error_bound_array(dx, dy, V[:, 0], V[:, 1], sx, sy, mu, nu, us[:, 0], us[:, 1],
                                            lam, umax, r)
    tol = np.sqrt(a2) * e_f
    certified = res - ebound >= 0
    violated = res + ebound < -tol
    code = np.where(certified, 0, np.where(violated, 2, 1)).astype(np.int8)
    code = np.where(band & ~certified, 4, code)
    code = np.where(dropped, 3, code)
    code = np.where(np.any(np.abs(u_star) >= _BIG, axis=1), 5, code).astype(np.int8)
    code = np.where(np.all(np.abs(u_star) <= _BIG, axis=1), code, 2).astype(np.int8)  # NaN / inf: violated
    with np.errstate(divide="ignore", invalid="ignore"):
        margin = np.where(scale > 0, res / scale, 0)
    return {"code": code, "residual": res, "bound": ebound, "tolerance": tol, "margin": margin}


def _raw(batch: StateBatch, j: int, out: NDArray[np.float64]) -> dict[str, Any]:
    """One state as it stands (its report entry, :func:`_detail_raw`, is computed once, at the end)."""
    return _state(batch, j, u_star=out[j].tolist())


def _detail_raw(raw: dict[str, Any] | None, prm: FilterParams) -> dict[str, Any] | None:
    """:func:`_detail` of a state kept by :func:`_raw` (the same values: 1-row arrays of the same floats)."""
    if raw is None:
        return None
    p, v, u, out = (np.array([raw[k]], dtype=np.float64) for k in ("p", "v", "u_nom", "u_star"))
    batch = StateBatch(raw["stratum"], p, v, u, np.zeros_like(p))
    return _detail(batch, 0, out, prm)


def _detail(batch: StateBatch, j: int, out: NDArray[np.float64], prm: FilterParams) -> dict[str, Any]:
    """The report entry of one state: its residual, bound and tolerance in extended precision."""
    sl = slice(j, j + 1)
    c = classify_residual(batch.p[sl], batch.v[sl], batch.u_nom[sl], out[sl], prm)
    return _state(batch, j, u_star=out[j].tolist(), residual=_f(c["residual"][0]), bound=_f(c["bound"][0]),
                  tolerance=_f(c["tolerance"][0]), relative_margin=_f(c["margin"][0]),
                  **{"class": RESIDUAL_CLASSES[int(c["code"][0])]})


class _ThmSweep:
    """Accumulates Theorem II.2's classes over chunks of states (one pass may feed several sweeps).

    A chunk's worker runs :meth:`update` on a fresh accumulator and returns :meth:`partial`; the
    client merges the partials (:meth:`merge`) in chunk order, which gives what ``update`` on every
    chunk in that order would (the same comparisons in the same order).
    """

    def __init__(self, prm: FilterParams, filter: FilterFn) -> None:
        self.prm, self.filter = prm, filter
        self.per = {s: [0] * len(RESIDUAL_CLASSES) for s in STRATA}
        self.dropped_violating = 0
        self.worst: tuple[float, dict[str, Any] | None] = (math.inf, None)
        self.first_violation: dict[str, Any] | None = None
        self.total = 0

    def update(self, batch: StateBatch) -> None:
        prm = self.prm
        out = np.asarray(self.filter(batch.p, batch.v, batch.u_nom, prm), dtype=np.float64)
        code, margin = classify_residual_fast(batch.p, batch.v, batch.u_nom, out, prm)
        per_s = self.per[batch.stratum]
        for k, cnt in enumerate(np.bincount(code, minlength=len(RESIDUAL_CLASSES))):
            per_s[k] += int(cnt)
        # a dropped constraint that the passed-through command violates: a relative residual
        # below -2 gamma_10 is negative beyond its bound (gamma_10 S, up to the division's rounding)
        self.dropped_violating += int(np.count_nonzero((code == 3) & (margin < -2 * _G10)))
        judged = code <= 2
        if judged.any():
            idx = np.flatnonzero(judged)
            j = int(idx[int(np.argmin(margin[idx]))])
            if float(margin[j]) < self.worst[0]:
                self.worst = (float(margin[j]), _raw(batch, j, out))
        if self.first_violation is None and np.any(code == 2):
            self.first_violation = _raw(batch, int(np.flatnonzero(code == 2)[0]), out)
        self.total += len(batch)

    def spec(self) -> Callable[[], _ThmSweep]:
        """A maker of a fresh accumulator with this one's configuration (sent to the workers)."""
        return functools.partial(_ThmSweep, self.prm, self.filter)

    def key(self) -> dict[str, Any]:
        """What the results depend on besides the states (the checkpoint key)."""
        return {"thm": _qualname(self.filter)}

    def partial(self) -> dict[str, Any]:
        """The counts so far as a chunk result (JSON and arrays only)."""
        return {"per": {s: c for s, c in self.per.items() if any(c)}, "dropped_violating": self.dropped_violating,
                "worst_margin": self.worst[0], "worst": self.worst[1], "first_violation": self.first_violation,
                "total": self.total}

    def merge(self, part: dict[str, Any]) -> None:
        """Add a chunk's :meth:`partial` (chunks merged in plan order)."""
        for s, cnt in part["per"].items():
            self.per[s] = [a + b for a, b in zip(self.per[s], cnt, strict=True)]
        self.dropped_violating += part["dropped_violating"]
        if part["worst"] is not None and part["worst_margin"] < self.worst[0]:
            self.worst = (part["worst_margin"], part["worst"])
        if self.first_violation is None:
            self.first_violation = part["first_violation"]
        self.total += part["total"]

    def claim(self, ctx: CheckContext, search_examples: int | None) -> Claim:
        prm, filter = self.prm, self.filter

        def judge(s: State) -> tuple[bool, float, dict[str, Any]]:
            p, v, u = _one(s)
            out = np.asarray(filter(p, v, u, prm), dtype=np.float64)
            c = classify_residual(p, v, u, out, prm)
            code = int(c["code"][0])
            res, tol = _f(c["residual"][0]), _f(c["tolerance"][0]) + _f(c["bound"][0])
            score = -res / tol if code <= 2 and tol > 0 else -math.inf
            return code == 2, score, {"u_star": out[0].tolist(), "residual": res, "class": RESIDUAL_CLASSES[code]}

        budget = _search_budget(ctx) if search_examples is None else search_examples
        found = _search(prm, judge, seed=ctx.seed, max_examples=budget)
        per = self.per
        sums = [sum(per[s][k] for s in STRATA) for k in range(len(RESIDUAL_CLASSES))]
        cert, within, viol, drop, bandc, oor = sums
        ok = viol == 0 and not found.found
        ev = (f"A u* >= b certified on {cert:,} states, {within:,} within rounding, {viol:,} violated beyond "
              f"rounding; {drop:,} safeguard states (||A||^2 < eps: (16) drops the constraint, outside (14); "
              f"{self.dropped_violating:,} of them violate it); {bandc:,} in the eps band, {oor:,} out of range; "
              + found.summary())
        return Claim(
            id="thm-II.2",
            statement="Theorem II.2: for x with A(x) != 0 (implemented: ||A||^2 >= eps) the filter (13)-(14) yields "
                      "A(x) u* >= b(x)",
            verdict="confirmed" if ok else "refuted",
            method=f"stratified sweep of {self.total:,} states in {len(STRATA)} strata, residual A u* - b in float64 "
                   f"(compiled) and {np.dtype(_DT).name} with rigorous rounding bounds "
                   "(cbfverify.rounding.ecbf_residual), + hypothesis search",
            states_checked=self.total + found.examples, evidence=ev,
            kind="universal", statistics=stats.sweep_statement(self.total, viol),
            worst_margin=None if self.worst[1] is None else self.worst[0],
            counterexample=found.counterexample if found.found else _detail_raw(self.first_violation, prm),
            recheck=_recheck_thm,
            details={"classes": dict(zip(RESIDUAL_CLASSES, sums, strict=True)),
                     "per_stratum": {s: dict(zip(RESIDUAL_CLASSES, per[s], strict=True)) for s in STRATA},
                     "safeguard_violating_dropped_constraint": self.dropped_violating,
                     "worst_state": _detail_raw(self.worst[1], prm), "params": prm.to_dict(),
                     "search": {"examples": found.examples, "counterexample": found.counterexample},
                     "strata": {s: STRATUM_DOCS[s] for s in STRATA}, "residual_dtype": np.dtype(_DT).name},
        )


def _recheck_thm(c: Claim) -> bool:
    """Re-derive thm-II.2's verdict from its counterexample: its exact residual, in rationals."""
    cex = c.counterexample
    if cex is None or "u_star" not in cex:
        return c.verdict == "confirmed"
    if not all(math.isfinite(float(x)) for x in cex["u_star"]):
        return c.verdict == "refuted"  # a NaN / infinite command violates the constraint by definition
    prm = FilterParams.from_dict(c.details["params"])
    F = Fraction
    dx, dy = F(cex["p"][0]) - F(prm.obstacle_center[0]), F(cex["p"][1]) - F(prm.obstacle_center[1])
    vx, vy = F(cex["v"][0]), F(cex["v"][1])
    ux, uy = F(cex["u_star"][0]), F(cex["u_star"][1])
    lam, r = F(prm.lam), F(prm.obstacle_radius)
    b = -(2 * (vx * vx + vy * vy) + 4 * lam * (dx * vx + dy * vy) + lam * lam * (dx * dx + dy * dy - r * r))
    residual = 2 * (dx * ux + dy * uy) - b
    # refuted iff the exact residual is negative beyond the stated rounding tolerance
    return (residual < -F(cex.get("tolerance", 0.0))) == (c.verdict == "refuted")


def _qualname(fn: Any) -> str:
    return f"{getattr(fn, '__module__', '?')}.{getattr(fn, '__qualname__', type(fn).__name__)}"


#: The states of the last chunk this process sampled, kept alive until the next chunk's are drawn
#: (what the loop before the chunk engine did). Freeing every array of a chunk at its end lets
#: glibc's malloc return the top of the heap to the OS, and the next chunk page-faults the same
#: memory back in: 12 % of the thm-II.2 sweep's time in process at 2^18 states per chunk
#: (benchmarks/bench_dask.py). Holding one chunk's states (~16 MB) keeps that memory mapped;
#: it changes no result (the batch is never read again) and is dropped at the end of a sweep.
_LAST_BATCH: list[StateBatch | None] = [None]


def _sample_chunk(chunk: Chunk, prm: FilterParams) -> StateBatch:
    """The states of ``chunk`` (from its own seed), the previous chunk's kept until they exist."""
    with np.errstate(all="ignore"):
        batch = sample(chunk.group, chunk.size, chunk.rng(), prm)
    _LAST_BATCH[0] = batch
    return batch


def _sweep_chunk(chunk: Chunk, *, prm: FilterParams, makers: tuple[Callable[[], Any], ...]) -> dict[str, Any]:
    """One chunk of a sweep (runs on a worker): sample its states from its own seed, feed fresh accumulators."""
    batch = _sample_chunk(chunk, prm)
    out: dict[str, Any] = {}
    for i, make in enumerate(makers):
        acc = make()
        acc.update(batch)
        out[str(i)] = acc.partial()
    return out


def _sweep(ctx: CheckContext, name: str, n: int, sweeps: list[Any]) -> None:
    """Feed ``n`` stratified states to ``sweeps``, chunked (:mod:`cbfverify.chunks`) on ``ctx.executor``.

    Chunks of :data:`CHUNK` states per stratum, each seeded by (seed, ``name``, chunk index): the
    same states and the same merged counts whatever runs the chunks.
    """
    chunks = plan_groups(name, allocate(n), CHUNK, ctx.seed)
    fn = functools.partial(_sweep_chunk, prm=ctx.params, makers=tuple(s.spec() for s in sweeps))
    key: dict[str, Any] = {"params": ctx.params.to_dict(), "states": n}
    for s in sweeps:
        key.update(s.key())
    try:
        run = run_chunks(fn, chunks, executor=ctx.executor, key=key, progress=ctx.progress, label=f"{name} sweep")
    finally:
        _LAST_BATCH[0] = None
    for part in run.results:
        for i, s in enumerate(sweeps):
            s.merge(part[str(i)])


def thm_ii2_claim(ctx: CheckContext, filter: FilterFn = safety_filter, *, n_states: int | None = None,
                  search_examples: int | None = None) -> Claim:
    """Theorem II.2 on ``n_states`` (default ``ctx.states``) stratified states plus a hypothesis search.

    Parameters
    ----------
    ctx
        The run's context (seed, budget, parameters, progress).
    filter
        The filter under test, ``(p, v, u_nom, params) -> u*`` on ``(n, 2)`` arrays.
    n_states, search_examples
        Overrides of the sweep size and of the hypothesis budget.
    """
    acc = _ThmSweep(ctx.params, filter)
    _sweep(ctx, "thm-II.2", ctx.states if n_states is None else n_states, [acc])
    return acc.claim(ctx, search_examples)


# ---- prop-II.4 ---------------------------------------------------------------------------------

Dyadic = tuple[int, int]  # m * 2**e, exactly


def _dy(x: float) -> Dyadic:
    """A float64 as an exact dyadic rational ``(m, e)``: ``x = m 2^e`` with integer ``m``."""
    f, e = math.frexp(float(x))
    return int(f * 2.0**53), e - 53


def _add(a: Dyadic, b: Dyadic) -> Dyadic:
    e = min(a[1], b[1])
    return (a[0] << (a[1] - e)) + (b[0] << (b[1] - e)), e


def _mul(a: Dyadic, b: Dyadic) -> Dyadic:
    return a[0] * b[0], a[1] + b[1]


def _neg(a: Dyadic) -> Dyadic:
    return -a[0], a[1]


def _exact_feasible(p: Any, v: Any, prm: FilterParams) -> tuple[bool, Dyadic]:
    r"""Test (18) in exact rational arithmetic, written from the paper (shares no code with cbfverify.feasibility).

    Every float64 is a dyadic rational :math:`m 2^e`, and (18) squared is a polynomial in
    the inputs, so it is decided exactly with Python integers: sums align exponents, products
    add them, no rounding and no gcd (several times faster than :class:`fractions.Fraction`,
    which ``tests/test_sweeps.py`` checks it against). Decides
    :math:`b \le 0 \lor U_{\max}^2\|A\|^2 - b^2 \ge 0` and returns the decision and the exact
    deciding quantity (``-b`` where ``b <= 0``, else :math:`U_{\max}^2\|A\|^2 - b^2`).
    """
    dx = _add(_dy(p[0]), _neg(_dy(prm.obstacle_center[0])))
    dy = _add(_dy(p[1]), _neg(_dy(prm.obstacle_center[1])))
    vx, vy = _dy(v[0]), _dy(v[1])
    lam, r, umax = _dy(prm.lam), _dy(prm.obstacle_radius), _dy(prm.u_max)
    two, four = (2, 0), (4, 0)
    d2 = _add(_mul(dx, dx), _mul(dy, dy))
    t2 = _mul(two, _add(_mul(vx, vx), _mul(vy, vy)))
    t3 = _mul(_mul(four, lam), _add(_mul(dx, vx), _mul(dy, vy)))
    t4 = _mul(_mul(lam, lam), _add(d2, _neg(_mul(r, r))))
    b = _neg(_add(_add(t2, t3), t4))                                  # (12)
    if b[0] <= 0:
        return True, _neg(b)
    q = _add(_mul(_mul(umax, umax), _mul(four, d2)), _neg(_mul(b, b)))  # U^2 ||A||^2 - b^2
    return q[0] >= 0, q


def _log10_abs(q: Dyadic) -> float:
    if q[0] == 0:
        return -math.inf
    return math.log10(abs(q[0])) + q[1] * math.log10(2.0)


def classify_feasibility(p: NDArray[np.float64], v: NDArray[np.float64], prm: FilterParams
                         ) -> tuple[NDArray[np.bool_], NDArray[np.bool_], NDArray[np.float64], NDArray[np.float64]]:
    r"""An independent decision of (18) for each state, exact for the given float inputs.

    Three tiers, each rigorous: the float64 margin :math:`U_{\max}\|A\| - b` where it exceeds its
    bound (compiled :func:`cbfverify.rounding.feasibility_margin_terms`, bound
    :func:`cbfverify.rounding.residual_error_bound`); else the extended-precision margin of
    :func:`cbfverify.rounding.feasibility_margin_bound` where it exceeds its bound; else exact
    rational arithmetic (:func:`_exact_feasible`).

    Returns
    -------
    feasible, exact_needed, relative_margin, norm_a
        ``exact_needed`` marks the states the exact tier decided; ``relative_margin`` is the
        margin over its magnitude sum (the distance to the boundary in units of rounding).
    """
    n = p.shape[0]
    dec = np.empty(n, dtype=np.bool_)
    need = np.empty(n, dtype=np.bool_)
    rel = np.empty(n)
    norm_a = np.empty(n)
    ox, oy = prm.obstacle_center
    _canary.ensure("sweeps.feasibility")
    _feas_kernel(p, v, prm.lam, prm.u_max, ox, oy, prm.obstacle_radius, dec, need, rel, norm_a)
    idx = np.flatnonzero(need)
    exact = np.zeros(n, dtype=np.bool_)
    if len(idx):
        m, bound, na = rounding.feasibility_margin_bound(p[idx], v[idx], prm.lam, prm.u_max, prm.obstacle_center,
                                                         prm.obstacle_radius)
        dec[idx] = m >= 0
        norm_a[idx] = na.astype(np.float64)
        scale = bound / rounding.gamma_for(10, _DT)
        with np.errstate(divide="ignore", invalid="ignore"):
            rel[idx] = np.where(scale > 0, m / scale, 0).astype(np.float64)
        still = idx[~(np.abs(m) > bound)]
        exact[still] = True
        for i in still:
            dec[i] = _exact_feasible(p[i], v[i], prm)[0]
    return dec, exact, rel, norm_a


def _osqp_halfspace(a: NDArray[np.float64], beta: NDArray[np.float64], c: NDArray[np.float64]
                    ) -> tuple[NDArray[np.float64], NDArray[np.float64], dict[str, Any]]:
    r"""Solve the block QP :math:`\min \sum_i \frac12\|z_i - c_i\|^2` s.t. :math:`a_i^\top z_i \ge \beta_i` (OSQP).

    One problem for all blocks (they are independent; the block structure makes one sparse
    solve far cheaper than ``n`` small ones). Returns ``z`` ``(n, 2)``, the multipliers
    :math:`\lambda_i \ge 0` and OSQP's info.
    """
    n = a.shape[0]
    P = sp.identity(2 * n, format="csc")
    rows = np.repeat(np.arange(n), 2)
    A = sp.csc_matrix((a.ravel(), (rows, np.arange(2 * n))), shape=(n, 2 * n))
    # eps 1e-12 and polishing: the polished solution solves the active set's KKT system
    # directly (measured error ~1e-14 on O(1) blocks), far inside the tolerances below.
    # Polish only where some constraint is active at c, and not for the search's one-state
    # problems (OSQP's C code prints "polishing not needed" to stdout when it finds no active
    # set); unpolished, OSQP at eps 1e-12 is still far inside the callers' tolerances.
    active = bool(np.any(np.einsum("ij,ij->i", a, c) < beta)) and n > 16
    try:
        m = osqp.OSQP()
        m.setup(P, -c.ravel(), A, beta, np.full(n, np.inf), verbose=False, eps_abs=1e-12, eps_rel=1e-12,
                polishing=active, max_iter=50_000)
        res = m.solve(raise_error=False)  # the status is checked below
    except Exception as err:  # osqp raises its own types; keep them out of our API
        raise SolverError(f"OSQP failed on a block QP of {n} states: {err}") from err
    status = str(res.info.status)
    if res.x is None or "solved" not in status:
        raise SolverError(f"OSQP did not solve the block QP of {n} states: status {status!r}")
    info = {"status": status, "iterations": int(res.info.iter), "polished": int(res.info.status_polish) == 1}
    if active and not info["polished"] and n > 1:
        # unpolished ADMM iterates are accurate to ~eps only; the callers' tolerances assume polishing
        info["warning"] = "OSQP polishing failed; accuracy is that of the ADMM iterate"
    return np.asarray(res.x).reshape(n, 2), np.maximum(-np.asarray(res.y), 0.0), info


def _scaled_halfspace(p: NDArray[np.float64], v: NDArray[np.float64], prm: FilterParams, extra: Any = None
                      ) -> tuple[NDArray[np.float64], Any, Any, NDArray[np.int64], Any]:
    r"""The half-space :math:`A u \ge b` rescaled exactly by powers of two: :math:`a\,z \ge \beta`, :math:`u = 2^k z`.

    ``a = A 2^{-e}`` has largest component in :math:`[1/2, 1)`; ``k`` makes :math:`|\beta| \le 1`
    and ``|extra| <= 1`` (``extra``: further magnitudes that set the scale, e.g. the saturated
    command). Powers of two make every scaling exact, so the scaled problem *is* the
    original one. Returns ``a`` (float64), ``beta`` and its rounding bound (extended), ``k``,
    and ``2^-k`` (extended).
    """
    zero = np.zeros_like(v)
    res, bb, _ = rounding.ecbf_residual(p, v, zero, prm.lam, prm.obstacle_center, prm.obstacle_radius)
    b = -res
    A = 2 * (p.astype(_DT) - np.asarray(prm.obstacle_center, dtype=_DT))
    amax = np.maximum(np.abs(A[:, 0]), np.abs(A[:, 1]))
    _, e = np.frexp(amax)
    a = np.ldexp(A, -e[:, None]).astype(np.float64)   # exact: the float64 value of A scaled by 2^-e
    beta0 = np.ldexp(b, -e)
    eb0 = np.ldexp(bb, -e)
    mag = np.maximum(np.abs(beta0), _DT(prm.u_max))
    if extra is not None:
        mag = np.maximum(mag, extra)
    _, k = np.frexp(mag)
    inv = np.ldexp(np.ones_like(mag), -k)
    return a, beta0 * inv, eb0 * inv, k.astype(np.int64), inv


#: Relative push of OSQP's min-norm point into the half-space before it is checked as a witness:
#: polished OSQP solutions are accurate to ~1e-14 relative (measured), so 1e-11 makes the
#: witness strictly feasible while leaving only states within ~1e-11 of (18) undecided.
_PUSH = 1e-11


def solver_feasibility(p: NDArray[np.float64], v: NDArray[np.float64], prm: FilterParams
                       ) -> tuple[NDArray[np.int8], dict[str, Any]]:
    r"""Decide the joint feasibility of (17) by OSQP, independently of (18), with certificates.

    The half-space :math:`\{A u \ge b\}` meets the ball :math:`\|u\| \le U_{\max}` iff its
    minimum-norm point lies in the ball. OSQP solves the min-norm QP
    :math:`\min \frac12\|z\|^2` s.t. :math:`a z \ge \beta` for all states at once (exactly
    rescaled, see :func:`_scaled_halfspace`), and its output is *verified*, not trusted:

    * **feasible** if the primal point, pushed out by :math:`10^{-11}` relative
      (:math:`w = z(1 + 10^{-11})`, or :math:`w = 0` where :math:`\beta \le 0`), satisfies both
      constraints with margins exceeding their extended-precision rounding bounds;
    * **infeasible** if the dual value :math:`g(\lambda) = \lambda\beta - \frac12\lambda^2\|a\|^2`
      of OSQP's multiplier exceeds :math:`\frac12 U^2` by more than its rounding bound (weak
      duality: every :math:`g(\lambda)`, :math:`\lambda \ge 0`, is a lower bound on the min-norm value);
    * **undecided** otherwise: the state lies within the solver's tolerance (the 1e-11 push and
      OSQP's accuracy) of the boundary. Undecided is not a disagreement.

    Returns
    -------
    decision : int8 array
        1 feasible, 0 infeasible, -1 undecided.
    info : dict
        OSQP's status and iteration count.
    """
    a, beta, eb, _, inv = _scaled_halfspace(p, v, prm)
    ub = _DT(prm.u_max) * inv
    z, lam, info = _osqp_halfspace(a, beta.astype(np.float64), np.zeros_like(a))
    g3 = rounding.gamma_for(4, _DT)
    A_ = a.astype(_DT)
    w = np.where((beta > 0)[:, None], z.astype(_DT) * _DT(1 + _PUSH), _DT(0))
    aw = A_[:, 0] * w[:, 0] + A_[:, 1] * w[:, 1]
    e_aw = g3 * (np.abs(A_[:, 0] * w[:, 0]) + np.abs(A_[:, 1] * w[:, 1]) + np.abs(beta)) + eb
    w2 = w[:, 0] * w[:, 0] + w[:, 1] * w[:, 1]
    feas = (aw - beta > e_aw) & (ub * ub - w2 > g3 * (w2 + ub * ub))
    feas |= (beta + eb <= 0)  # u = 0 is a witness: A 0 = 0 >= b
    L = lam.astype(_DT)
    a2 = A_[:, 0] ** 2 + A_[:, 1] ** 2
    g = L * beta - L * L * a2 / 2
    e_g = g3 * (np.abs(L * beta) + L * L * a2 / 2 + ub * ub / 2) + L * eb
    infeas = g - ub * ub / 2 > e_g
    dec = np.where(feas, 1, np.where(infeas, 0, -1)).astype(np.int8)
    # a state cannot be both; if it were, the certificates would contradict each other
    dec = np.where(feas & infeas, -1, dec).astype(np.int8)
    return dec, info


def _nearest(x: NDArray[np.float64], k: int) -> NDArray[np.int64]:
    """Indices of the ``k`` smallest entries of ``x``, in ascending order (deterministic)."""
    if len(x) > k:
        idx = np.argpartition(x, k)[:k]
        return idx[np.lexsort((idx, x[idx]))]
    return np.lexsort((np.arange(len(x)), x))


class _PropSweep:
    """Accumulates Proposition II.4's comparisons over chunks of states (partials merged as in :class:`_ThmSweep`)."""

    def __init__(self, prm: FilterParams, feasible: FeasibleFn, n: int, k_exact: int, k_solver: int) -> None:
        self.prm, self.feasible, self.n, self.k_exact, self.k_solver = prm, feasible, n, k_exact, min(n, k_solver)
        self.per: dict[str, dict[str, int]] = {s: {"states": 0, "feasible": 0, "exact_needed": 0, "disagree": 0}
                                               for s in STRATA}
        self.pool_m = np.empty(0)
        self.pool_s: list[str] = []
        self.pool_pv = np.empty((0, 4))
        self.pool_impl = np.empty(0, dtype=bool)
        self.solver_p: list[NDArray[np.float64]] = []
        self.solver_v: list[NDArray[np.float64]] = []
        self.solver_impl: list[NDArray[np.bool_]] = []
        self.solver_strata: list[str] = []
        self.disagreements: list[dict[str, Any]] = []
        self.worst = math.inf
        self.total = 0

    def update(self, batch: StateBatch) -> None:
        prm, k_exact = self.prm, self.k_exact
        got = np.asarray(self.feasible(batch.p, batch.v, prm), dtype=bool).reshape(-1)
        ref, need, rel, norm_a = classify_feasibility(batch.p, batch.v, prm)
        bad = got != ref
        st = self.per[batch.stratum]
        st["states"] += len(batch)
        st["feasible"] += int(ref.sum())
        st["exact_needed"] += int(need.sum())
        st["disagree"] += int(bad.sum())
        for j in np.flatnonzero(bad)[: max(0, 5 - len(self.disagreements))]:
            self.disagreements.append(_state(batch, int(j), expected=bool(ref[j]), got=bool(got[j]),
                                             relative_margin=_f(rel[j])))
        cand = np.flatnonzero(norm_a > 0)
        if len(cand):
            arel = np.abs(rel[cand])
            self.worst = min(self.worst, float(arel.min()))
            # the states nearest the boundary, kept for the exact re-check
            keep = cand[_nearest(arel, k_exact)]
            self.pool_m = np.concatenate([self.pool_m, np.abs(rel[keep])])
            self.pool_pv = np.vstack([self.pool_pv, np.hstack([batch.p[keep], batch.v[keep]])])
            self.pool_impl = np.concatenate([self.pool_impl, got[keep]])
            self.pool_s += [batch.stratum] * len(keep)
            if len(self.pool_m) > 4 * k_exact:
                o = _nearest(self.pool_m, k_exact)
                self.pool_m, self.pool_pv, self.pool_impl = self.pool_m[o], self.pool_pv[o], self.pool_impl[o]
                self.pool_s = [self.pool_s[i] for i in o]
        # a deterministic share of each chunk for the solver (A != 0 only): 1.25x the proportional
        # share, since states with A = 0 are skipped; the excess is cut in claim()
        take = min(len(cand), math.ceil(1.25 * self.k_solver * len(batch) / self.n))
        if take:
            sel = cand[:take]
            self.solver_p.append(batch.p[sel])
            self.solver_v.append(batch.v[sel])
            self.solver_impl.append(got[sel])
            self.solver_strata += [batch.stratum] * take
        self.total += len(batch)

    def spec(self) -> Callable[[], _PropSweep]:
        """A maker of a fresh accumulator with this one's configuration (sent to the workers)."""
        return functools.partial(_PropSweep, self.prm, self.feasible, self.n, self.k_exact, self.k_solver)

    def key(self) -> dict[str, Any]:
        """What the results depend on besides the states (the checkpoint key)."""
        return {"prop": _qualname(self.feasible), "k_exact": self.k_exact, "k_solver": self.k_solver}

    def partial(self) -> dict[str, Any]:
        """The state so far as a chunk result (JSON and arrays only)."""
        def cat(xs: list[Any], shape: tuple[int, ...], dt: Any) -> Any:
            return np.concatenate(xs) if xs else np.empty(shape, dtype=dt)

        return {"per": {s: c for s, c in self.per.items() if c["states"]}, "disagreements": self.disagreements,
                "worst": self.worst, "pool_m": self.pool_m, "pool_pv": self.pool_pv, "pool_impl": self.pool_impl,
                "pool_s": self.pool_s, "solver_p": cat(self.solver_p, (0, 2), np.float64),
                "solver_v": cat(self.solver_v, (0, 2), np.float64),
                "solver_impl": cat(self.solver_impl, (0,), np.bool_), "solver_strata": self.solver_strata,
                "total": self.total}

    def merge(self, part: dict[str, Any]) -> None:
        """Add a chunk's :meth:`partial` (chunks merged in plan order): the same pool trimming as :meth:`update`."""
        k_exact = self.k_exact
        for s, c in part["per"].items():
            for k, x in c.items():
                self.per[s][k] += x
        self.disagreements += part["disagreements"][: max(0, 5 - len(self.disagreements))]
        self.worst = min(self.worst, part["worst"])
        if len(part["pool_m"]):
            self.pool_m = np.concatenate([self.pool_m, part["pool_m"]])
            self.pool_pv = np.vstack([self.pool_pv, part["pool_pv"]])
            self.pool_impl = np.concatenate([self.pool_impl, part["pool_impl"]])
            self.pool_s += part["pool_s"]
            if len(self.pool_m) > 4 * k_exact:
                o = _nearest(self.pool_m, k_exact)
                self.pool_m, self.pool_pv, self.pool_impl = self.pool_m[o], self.pool_pv[o], self.pool_impl[o]
                self.pool_s = [self.pool_s[i] for i in o]
        if len(part["solver_p"]):
            self.solver_p.append(part["solver_p"])
            self.solver_v.append(part["solver_v"])
            self.solver_impl.append(part["solver_impl"])
            self.solver_strata += part["solver_strata"]
        self.total += part["total"]

    def claim(self, ctx: CheckContext, search_examples: int | None) -> Claim:
        prm, feasible, k_exact, k_solver = self.prm, self.feasible, self.k_exact, self.k_solver
        pool_m, pool_pv, pool_impl, pool_s = self.pool_m, self.pool_pv, self.pool_impl, self.pool_s
        solver_p, solver_v, solver_impl, solver_strata = self.solver_p, self.solver_v, self.solver_impl, \
            self.solver_strata
        per, disagreements, worst, total = self.per, self.disagreements, self.worst, self.total
        # (a) exact rational evaluation of (18) on the states nearest the boundary
        o = _nearest(pool_m, k_exact)
        exact_bad: list[dict[str, Any]] = []
        exact_feasible = 0
        with ctx.progress.stage("prop-II.4 exact", total=len(o), unit="state") as bar:
            for i in o:
                ex, _ = _exact_feasible(pool_pv[i, :2], pool_pv[i, 2:], prm)
                exact_feasible += ex
                if ex != bool(pool_impl[i]) and len(exact_bad) < 5:
                    exact_bad.append({"stratum": pool_s[i], "p": pool_pv[i, :2].tolist(), "v": pool_pv[i, 2:].tolist(),
                                      "expected": ex, "got": bool(pool_impl[i])})
                bar.advance()
        n_exact_done = len(o)
        max_rel_exact = float(pool_m[o].max()) if len(o) else 0.0
        # (b) OSQP's certified min-norm decision on a proportional sample
        sp_ = np.vstack(solver_p)[:k_solver] if solver_p else np.empty((0, 2))
        sv_ = np.vstack(solver_v)[:k_solver] if solver_v else np.empty((0, 2))
        si_ = np.concatenate(solver_impl)[:k_solver] if solver_impl else np.empty(0, dtype=bool)
        decs: list[NDArray[np.int8]] = []
        infos: list[dict[str, Any]] = []
        with ctx.progress.stage("prop-II.4 OSQP", total=len(sp_), unit="state") as bar:
            for lo in range(0, len(sp_), 50_000):
                try:
                    d, info = solver_feasibility(sp_[lo:lo + 50_000], sv_[lo:lo + 50_000], prm)
                except SolverError as err:  # a solver failure decides nothing: all undecided, reported
                    d = np.full(len(sp_[lo:lo + 50_000]), -1, dtype=np.int8)
                    info = {"error": str(err)}
                decs.append(d)
                infos.append(info)
                bar.advance(len(d))
        dec = np.concatenate(decs) if decs else np.empty(0, dtype=np.int8)
        decided = dec >= 0
        solver_bad_idx = np.flatnonzero(decided & ((dec == 1) != si_))
        solver_bad = [{"stratum": solver_strata[i], "p": sp_[i].tolist(), "v": sv_[i].tolist(),
                       "solver": bool(dec[i] == 1), "got": bool(si_[i])} for i in solver_bad_idx[:5]]

        def judge(s: State) -> tuple[bool, float, dict[str, Any]]:
            p, v, _ = _one(s)
            got = bool(np.asarray(feasible(p, v, prm)).reshape(-1)[0])
            exp, q = _exact_feasible(s.p, s.v, prm)
            # steer towards the boundary: a small |q| scores high (log of a Fraction: exact ints, no overflow)
            score = -_log10_abs(q)
            return got != exp, score, {"expected": exp, "got": got}

        budget = _search_budget(ctx) if search_examples is None else search_examples
        found = _search(prm, judge, seed=ctx.seed, max_examples=budget,
                        strata=("feasibility-boundary", "dyadic", "anti-aligned", "box", "safe-boundary", "huge",
                                "tiny"))
        sweep_bad = sum(per[s]["disagree"] for s in STRATA)
        ok = sweep_bad == 0 and not exact_bad and len(solver_bad_idx) == 0 and not found.found
        n_und = int(np.count_nonzero(~decided))
        ev = (f"(18) agrees with an independent decision on {total - sweep_bad:,}/{total:,} states; exact rationals on "
              f"the {n_exact_done:,} nearest the boundary: {len(exact_bad)} disagreements; OSQP certified "
              f"{int(decided.sum()):,}/{len(dec):,} ({n_und:,} within solver tolerance, undecided), "
              f"{len(solver_bad_idx)} disagreements; " + found.summary())
        firsts: list[dict[str, Any] | None] = [*disagreements, *exact_bad, *solver_bad, None]
        cex = found.counterexample if found.found else firsts[0]
        return Claim(
            id="prop-II.4",
            statement="Proposition II.4: for A(x) != 0 the half-space {A u >= b} meets the ball ||u|| <= U_max iff "
                      "b(x) <= U_max ||A(x)|| (18)",
            verdict="confirmed" if ok else "refuted",
            method=f"closed-form test vs extended-precision margin with rigorous bound on {total:,} stratified states "
                   f"(exact Fraction where undecided), exact Fraction on {n_exact_done:,} nearest the boundary, "
                   f"OSQP min-norm QP with primal/dual certificates on {len(dec):,}, + hypothesis search",
            states_checked=total + found.examples, evidence=ev, worst_margin=worst if math.isfinite(worst) else None,
            kind="universal", statistics=stats.sweep_statement(total, sweep_bad),
            counterexample=cex,
            details={"per_stratum": per, "exact": {"states": n_exact_done, "feasible": int(exact_feasible),
                                                   "max_relative_margin": max_rel_exact, "disagreements": exact_bad},
                     "solver": {"states": int(len(dec)), "feasible": int(np.count_nonzero(dec == 1)),
                                "infeasible": int(np.count_nonzero(dec == 0)), "undecided": n_und,
                                "disagreements": solver_bad, "osqp": infos},
                     "sweep_disagreements": disagreements,
                     "search": {"examples": found.examples, "counterexample": found.counterexample}},
        )




def prop_ii4_claim(ctx: CheckContext, feasible: FeasibleFn = is_feasible, *, n_states: int | None = None,
                   n_exact: int | None = None, n_solver: int | None = None,
                   search_examples: int | None = None) -> Claim:
    """Proposition II.4: the closed-form test (18) against independent decisions.

    Parameters
    ----------
    ctx
        The run's context.
    feasible
        The test under test, ``(p, v, params) -> bool array`` (default :func:`cbfverify.is_feasible`).
    n_states
        Sweep size (default ``ctx.states``): every state is decided independently
        (:func:`classify_feasibility`) and compared.
    n_exact
        The states nearest the boundary (by relative margin) re-decided in exact rationals
        (default 20,000; 2,000 under ``--quick``).
    n_solver
        States decided by OSQP (:func:`solver_feasibility`; default 10^5, 10^4 under ``--quick``).
    search_examples
        Hypothesis budget.
    """
    n = ctx.states if n_states is None else n_states
    acc = _PropSweep(ctx.params, feasible, n, (2_000 if ctx.quick else 20_000) if n_exact is None else n_exact,
                     (10_000 if ctx.quick else 100_000) if n_solver is None else n_solver)
    _sweep(ctx, "prop-II.4", n, [acc])
    return acc.claim(ctx, search_examples)


def sweep_claims(ctx: CheckContext, filter: FilterFn = safety_filter, feasible: FeasibleFn = is_feasible, *,
                 n_states: int | None = None, search_examples: int | None = None) -> list[Claim]:
    """``thm-II.2`` and ``prop-II.4`` from one pass over the same ``n_states`` (default ``ctx.states``) states.

    Equivalent to :func:`thm_ii2_claim` and :func:`prop_ii4_claim` but samples once (sampling is
    about a quarter of a sweep's time), so the default run fits its budget.
    """
    n = ctx.states if n_states is None else n_states
    thm = _ThmSweep(ctx.params, filter)
    prop = _PropSweep(ctx.params, feasible, n, 2_000 if ctx.quick else 20_000, 10_000 if ctx.quick else 100_000)
    _sweep(ctx, "sweep", n, [thm, prop])
    return [thm.claim(ctx, search_examples), prop.claim(ctx, search_examples)]


# ---- saturation (13), norm exceedance, idempotence ----------------------------------------------

def _batch_chunk(chunk: Chunk, *, prm: FilterParams, body: Callable[[StateBatch], dict[str, Any]]) -> dict[str, Any]:
    """One chunk of a small sweep (runs on a worker): its states from its own seed, ``body``'s summary of them."""
    batch = _sample_chunk(chunk, prm)
    return {"stratum": batch.stratum, "n": len(batch), **body(batch)}


def _small_sweep(ctx: CheckContext, name: str, n: int | None, body: Callable[[StateBatch], dict[str, Any]],
                 impl: Any) -> tuple[tuple[dict[str, Any], ...], int]:
    """``body``'s per-chunk summaries (in chunk order) over ``n`` stratified states, chunked on ``ctx.executor``.

    ``body(batch)`` returns JSON-ready values; the caller reduces the summaries in order, which is
    the reduction a single loop over the same chunks would do.
    """
    m = max(len(STRATA) * 100, ctx.states // 10) if n is None else n
    chunks = plan_groups(name, allocate(m), CHUNK, ctx.seed)
    key = {"params": ctx.params.to_dict(), "states": m, "impl": _qualname(impl)}
    try:
        run = run_chunks(functools.partial(_batch_chunk, prm=ctx.params, body=body), chunks,
                         executor=ctx.executor, key=key, progress=ctx.progress, label=f"{name} sweep")
    finally:
        _LAST_BATCH[0] = None
    return run.results, m


def _norm_ext(u: NDArray[np.float64]) -> Any:
    U = u.astype(_DT)
    return np.sqrt(U[:, 0] * U[:, 0] + U[:, 1] * U[:, 1])


def sat_bound_claim(ctx: CheckContext, saturate: SaturateFn = saturate, *, n_states: int | None = None,
                    search_examples: int | None = None) -> Claim:
    r"""The saturation (13) guarantees :math:`\|\tilde u\| \le U_{\max}`: swept and searched.

    Exact statement: true by construction. Float statement judged here: the float64 output's
    exact norm exceeds :math:`U_{\max}` by at most :func:`cbfverify.rounding.saturation_error_bound`
    (:math:`\gamma_5 U_{\max}`). The extended norm has relative error :math:`\le\gamma_3` (ext), so
    ``exceeds`` (certified :math:`\|\tilde u\| > U_{\max}`) and ``beyond`` (certified excess above
    the bound) are decided rigorously.
    """
    prm = ctx.params
    umax = _DT(prm.u_max)
    g = rounding.gamma_for(3, _DT)
    limit = umax + _DT(rounding.saturation_error_bound(prm.u_max, prm.u_max))
    per: dict[str, dict[str, int]] = {}
    max_rel = -math.inf
    beyond_cex: dict[str, Any] | None = None
    total = 0

    def judge_arr(u_nom: NDArray[np.float64]) -> tuple[Any, Any, Any, NDArray[np.float64]]:
        s = np.asarray(saturate(u_nom, prm.u_max))
        nrm = _norm_ext(s)
        exceeds = nrm * (1 - g) > umax
        beyond = nrm * (1 - g) > limit
        return exceeds, beyond, nrm / umax - 1, s

    def body(batch: StateBatch) -> dict[str, Any]:
        exceeds, beyond, rel, s = judge_arr(batch.u_nom)
        cex = None
        if beyond.any():
            j = int(np.flatnonzero(beyond)[0])
            cex = _state(batch, j, u_tilde=s[j].tolist(), relative_excess=_f(rel[j]))
        return {"exceeds_by_rounding": int(np.count_nonzero(exceeds & ~beyond)),
                "beyond_bound": int(np.count_nonzero(beyond)), "max_rel": _f(np.max(rel)), "cex": cex}

    parts, m = _small_sweep(ctx, "sat-bound", n_states, body, saturate)
    for r in parts:
        st = per.setdefault(r["stratum"], {"states": 0, "exceeds_by_rounding": 0, "beyond_bound": 0})
        st["states"] += r["n"]
        st["exceeds_by_rounding"] += r["exceeds_by_rounding"]
        st["beyond_bound"] += r["beyond_bound"]
        max_rel = max(max_rel, r["max_rel"])
        if beyond_cex is None:
            beyond_cex = r["cex"]
        total += r["n"]

    def judge(st_: State) -> tuple[bool, float, dict[str, Any]]:
        _, beyond, rel, s = judge_arr(st_.u_nom.reshape(1, 2))
        return bool(beyond[0]), _f(rel[0]) / rounding.gamma(5), {"u_tilde": s[0].tolist(),
                                                                  "relative_excess": _f(rel[0])}

    budget = _search_budget(ctx) if search_examples is None else search_examples
    found = _search(prm, judge, seed=ctx.seed, max_examples=budget,
                    strata=("saturation-boundary", "box", "huge", "tiny", "zeros"))
    n_beyond = sum(v["beyond_bound"] for v in per.values())
    n_exc = sum(v["exceeds_by_rounding"] for v in per.values())
    ok = n_beyond == 0 and not found.found
    ulps = max_rel / rounding.UNIT_ROUNDOFF
    return Claim(
        id="sat-bound",
        statement="the saturation (13) guarantees ||u~||_2 <= U_max (float64: up to its rounding bound gamma_5 U_max)",
        verdict="confirmed" if ok else "refuted", method=f"stratified sweep of {total:,} commands, norms in "
        f"{np.dtype(_DT).name} with a rigorous bound, + hypothesis search",
        states_checked=total + found.examples,
        evidence=(f"||u~|| <= U_max + gamma_5 U_max on every state; {n_exc:,} float outputs exceed U_max by "
                  f"rounding only (worst ||u~||/U_max - 1 = {max_rel:.3g} = {ulps:.2f} u); " + found.summary())
        if ok else f"{n_beyond:,} outputs exceed U_max beyond the rounding bound; " + found.summary(),
        worst_margin=-max_rel, counterexample=found.counterexample if found.found else beyond_cex,
        kind="universal", statistics=stats.sweep_statement(total, n_beyond),
        details={"per_stratum": per, "max_relative_excess": max_rel,
                 "search": {"examples": found.examples, "counterexample": found.counterexample}},
    )


def _filter_and_bound(filter: FilterFn, p: NDArray[np.float64], v: NDArray[np.float64],
                      u: NDArray[np.float64], prm: FilterParams) -> tuple[NDArray[np.float64], Any, Any]:
    """``filter(p, v, u)`` and the reference's forward error bound at that state (extended)."""
    out = np.asarray(filter(p, v, u, prm))
    dx, dy, a2, guarded, _, _ = _guard_classes(p, prm)
    sx, sy, nu = _ext_saturate(u, prm.u_max)
    V = v.astype(_DT)
    lam, r = prm.lam, prm.obstacle_radius
    b = -((2 * (V[:, 0] ** 2 + V[:, 1] ** 2) + 4 * lam * (dx * V[:, 0] + dy * V[:, 1]))
          + lam * lam * (dx * dx + dy * dy - r * r))
    with np.errstate(divide="ignore", invalid="ignore"):
        mu = np.where(guarded, np.maximum((b - 2 * (dx * sx + dy * sy)) / a2, 0), 0)
    o = out.astype(_DT)
    e = rounding.filter_error_bound_array(dx, dy, V[:, 0], V[:, 1], sx, sy, mu, nu, o[:, 0], o[:, 1],
                                          lam, prm.u_max, r)
    return out, e, guarded


def norm_exceedance_claim(ctx: CheckContext, filter: FilterFn = safety_filter, *, n_states: int | None = None,
                          search_examples: int | None = None) -> Claim:
    r"""How often, how far and where :math:`\|u^*\| > U_{\max}` (Section II-F), per stratum.

    A state counts as exceeding where :math:`\|u^*\| - U_{\max}` is larger than the filter's
    forward error bound (so the exact filter output exceeds too). Exceedances are split by
    feasibility (18): at infeasible states every command of the half-space leaves the ball
    (forced); at feasible ones the filter leaves it although a bounded safe command exists.
    The paper states the possibility (no guarantee of the bound after projection); the
    verdict is ``reproduced`` where exceedances are found.
    """
    prm = ctx.params
    per: dict[str, dict[str, Any]] = {}
    worst: tuple[float, dict[str, Any] | None] = (0.0, None)
    total = 0

    def body(batch: StateBatch) -> dict[str, Any]:
        out, e, _ = _filter_and_bound(filter, batch.p, batch.v, batch.u_nom, prm)
        nrm = _norm_ext(out)
        exc = (nrm - _DT(prm.u_max) > e) & np.all(np.abs(out) < _BIG, axis=1)
        ratio = (nrm / _DT(prm.u_max)).astype(np.float64)
        feas = np.asarray(is_feasible(batch.p, batch.v, prm), dtype=bool)
        r: dict[str, Any] = {"exceed": int(exc.sum()), "exceed_feasible": int(np.count_nonzero(exc & feas)),
                             "exceed_infeasible": int(np.count_nonzero(exc & ~feas)), "max_ratio": None,
                             "quantiles": None, "worst_ratio": None, "worst": None}
        if exc.any():
            r_ = ratio[exc]
            r["max_ratio"] = float(r_.max())
            r["quantiles"] = np.quantile(r_, [0.5, 0.99])
            j = int(np.flatnonzero(exc)[int(np.argmax(r_))])
            r["worst_ratio"] = float(ratio[j])
            r["worst"] = _state(batch, j, u_star=out[j].tolist(), feasible=bool(feas[j]))
        return r

    parts, m = _small_sweep(ctx, "norm-exceedance", n_states, body, filter)
    for r in parts:
        st = per.setdefault(r["stratum"], {"states": 0, "exceed": 0, "exceed_feasible": 0,
                                           "exceed_infeasible": 0, "max_ratio": 1.0, "ratios": []})
        st["states"] += r["n"]
        for k in ("exceed", "exceed_feasible", "exceed_infeasible"):
            st[k] += r[k]
        if r["max_ratio"] is not None:
            st["max_ratio"] = max(st["max_ratio"], r["max_ratio"])
            st["ratios"].append(r["quantiles"])
            if r["stratum"] not in EXTREME and r["worst_ratio"] > worst[0]:
                worst = (r["worst_ratio"], r["worst"])
        total += r["n"]
    for st in per.values():
        qs = st.pop("ratios")
        st["median_ratio"] = float(np.median([q[0] for q in qs])) if qs else None
        st["p99_ratio"] = float(np.max([q[1] for q in qs])) if qs else None
        st["fraction"] = st["exceed"] / st["states"] if st["states"] else 0.0

    def judge(s: State) -> tuple[bool, float, dict[str, Any]]:
        p, v, u = _one(s)
        out, e, _ = _filter_and_bound(filter, p, v, u, prm)
        nrm = _f(_norm_ext(out)[0])
        feas = bool(np.asarray(is_feasible(p, v, prm)).reshape(-1)[0])
        # the interesting exceedance: at a feasible state (a bounded safe command exists)
        return (nrm - prm.u_max > _f(e[0])) and feas, nrm / prm.u_max, {"u_star": out[0].tolist(),
                                                                        "norm_ratio": nrm / prm.u_max}

    budget = _search_budget(ctx) if search_examples is None else search_examples
    found = _search(prm, judge, seed=ctx.seed, max_examples=budget,
                    strata=("box", "anti-aligned", "feasibility-boundary", "activation-boundary"))
    n_exc = sum(s["exceed"] for s in per.values())
    n_feas = sum(s["exceed_feasible"] for s in per.values())
    top = sorted(((s["fraction"], k) for k, s in per.items()), reverse=True)[:3]
    where = ", ".join(f"{k} {f:.1%}" for f, k in top)
    return Claim(
        id="norm-exceedance",
        statement="Section II-F: the projection (14) can push u* outside the ball ||u|| <= U_max "
                  "(no guarantee ||u*||_2 <= U_max after projection)",
        # An existence claim: not finding an exceedance would be inconclusive, never negative.
        verdict="reproduced" if n_exc > 0 else "inconclusive", kind="existence",
        statistics=stats.existence(n_exc, total, rechecked=True, distribution=stats.STRATIFIED,
                                   what="exceedance").statement,
        method=f"stratified sweep of {total:,} states, ||u*|| in {np.dtype(_DT).name} against U_max + the filter's "
               "rounding bound, split by (18), + hypothesis search for an exceedance at a feasible state",
        states_checked=total + found.examples,
        evidence=(f"||u*|| > U_max on {n_exc:,}/{total:,} states ({n_feas:,} of them feasible by (18)); "
                  f"max ||u*||/U_max = {worst[0]:.3g} (stratum {(worst[1] or {}).get('stratum', '-')}; extreme strata "
                  f"excluded); most often: {where}; "
                  + found.summary().replace("counterexample", "feasible-state exceedance")),
        worst_margin=1.0 - worst[0] if worst[1] is not None else None,
        counterexample=found.counterexample if found.found else worst[1],
        details={"per_stratum": per, "worst_state": worst[1],
                 "search": {"examples": found.examples, "feasible_exceedance": found.counterexample}},
    )


def idempotence_claim(ctx: CheckContext, filter: FilterFn = safety_filter, *, n_states: int | None = None,
                      search_examples: int | None = None) -> Claim:
    r"""Idempotence: filtering :math:`u^*` again returns :math:`u^*`, where :math:`\|u^*\| \le U_{\max}`.

    Exact arithmetic: saturation leaves a command of the ball unchanged and the projection
    leaves a point of the half-space unchanged, so :math:`F(F(u)) = F(u)` wherever
    :math:`\|F(u)\| \le U_{\max}`; outside the ball the saturation moves :math:`u^*` and the
    filter is *not* idempotent (counted, not a failure: the paper claims nothing there).
    Float64: :math:`F` is 1-Lipschitz (both steps are projections onto convex sets). Let
    :math:`x = F(u)` exactly, :math:`\hat x` the float output, :math:`\|\hat x - x\| \le E_1`, and
    :math:`E_2` the bound of the second pass. The check takes the states with
    :math:`\|\hat x\| \le U_{\max} + E_1` (so :math:`\|x\| \le U_{\max} + 2E_1`; these include the
    many outputs on the sphere). There :math:`\|F(x) - x\| \le 2E_1` (saturation moves ``x`` by
    :math:`\|x\| - U_{\max}`, and the projection of a point within that distance of ``x``, which
    is in the half-space, moves it by no more), hence
    :math:`\|\hat F(\hat x) - \hat x\| \le E_2 + E_1 + 2E_1 + E_1 = 4E_1 + E_2`. The check counts
    bitwise-equal re-filterings and fails where a change exceeds that tolerance.
    """
    prm = ctx.params
    inside_n = bitwise = outside_n = bad_n = 0
    max_inside = 0.0
    max_outside = 0.0
    bad_cex: dict[str, Any] | None = None
    total = 0

    def judge_arr(p: NDArray[np.float64], v: NDArray[np.float64], u: NDArray[np.float64]
                  ) -> tuple[Any, Any, Any, Any, NDArray[np.float64], NDArray[np.float64]]:
        u1, e1, _ = _filter_and_bound(filter, p, v, u, prm)
        u2, e2, _ = _filter_and_bound(filter, p, v, u1, prm)
        n1 = _norm_ext(u1)
        finite = np.all(np.abs(u1) < _BIG, axis=1)
        # In the ball up to the first pass's rounding: then the exact F(u) lies within 2 E1 of the ball
        # (on the sphere, typically, after saturation), and the derivation in the docstring gives 4 E1 + E2.
        inside = (n1 <= _DT(prm.u_max) + e1) & finite
        change = _norm_ext(u2 - u1) if np.all(np.isfinite(u2 - u1)) else np.abs(u2 - u1).max(axis=1).astype(_DT)
        tol = 4 * e1 + e2
        return inside, change, tol, finite, u1, u2

    def body(batch: StateBatch) -> dict[str, Any]:
        with np.errstate(over="ignore", invalid="ignore"):
            inside, change, tol, finite, u1, u2 = judge_arr(batch.p, batch.v, batch.u_nom)
        same = np.all(u1 == u2, axis=1)
        bad = inside & (change > tol)
        outside = ~inside & finite & ~same
        r: dict[str, Any] = {"inside": int(inside.sum()), "bitwise": int(np.count_nonzero(inside & same)),
                             "outside": int(np.count_nonzero(~inside & finite)), "bad": int(bad.sum()),
                             "max_inside": None, "max_outside": None, "cex": None}
        if inside.any():
            with np.errstate(divide="ignore", invalid="ignore"):
                rel = np.where(tol > 0, change / tol, np.where(change > 0, np.inf, 0))
            r["max_inside"] = _f(np.max(rel[inside]))
        if outside.any():
            r["max_outside"] = _f(np.max((change / _DT(prm.u_max))[outside]))
        if bad.any():
            j = int(np.flatnonzero(bad)[0])
            r["cex"] = _state(batch, j, u_star=u1[j].tolist(), refiltered=u2[j].tolist(),
                              change=_f(change[j]), tolerance=_f(tol[j]))
        return r

    parts, m = _small_sweep(ctx, "idempotence", n_states, body, filter)
    for r in parts:
        inside_n += r["inside"]
        bitwise += r["bitwise"]
        outside_n += r["outside"]
        if r["max_inside"] is not None:
            max_inside = max(max_inside, r["max_inside"])
        if r["max_outside"] is not None:
            max_outside = max(max_outside, r["max_outside"])
        bad_n += r["bad"]
        if bad_cex is None:
            bad_cex = r["cex"]
        total += r["n"]

    def judge(s: State) -> tuple[bool, float, dict[str, Any]]:
        p, v, u = _one(s)
        with np.errstate(over="ignore", invalid="ignore"):
            inside, change, tol, _, u1, u2 = judge_arr(p, v, u)
        t = _f(tol[0])
        score = _f(change[0]) / t if t > 0 else 0.0
        return bool(inside[0] and change[0] > tol[0]), score, {"u_star": u1[0].tolist(), "refiltered": u2[0].tolist()}

    budget = _search_budget(ctx) if search_examples is None else search_examples
    found = _search(prm, judge, seed=ctx.seed, max_examples=budget)
    ok = bad_n == 0 and not found.found
    frac = bitwise / inside_n if inside_n else 1.0
    ev = (f"where ||u*|| <= U_max ({inside_n:,} states): re-filtering is bitwise identical on {frac:.4%}, "
          f"changes at most {max_inside:.3g} x the rounding tolerance 4E1+E2, {bad_n:,} beyond it; "
          f"outside the ball ({outside_n:,} states) saturation moves u* (exactly, not by rounding): max change "
          f"{max_outside:.3g} U_max; " + found.summary())
    return Claim(
        id="idempotence",
        statement="the filter (13)+(16) is idempotent where ||u*|| <= U_max: F(F(u)) = F(u) exactly, and within "
                  "the float64 rounding tolerance 4 E1 + E2 in the implementation (outside the ball it is not)",
        verdict="confirmed" if ok else "refuted",
        method=f"stratified sweep of {total:,} states, two passes, extended-precision norms, + hypothesis search",
        states_checked=total + found.examples, evidence=ev, worst_margin=1.0 - max_inside,
        kind="universal", statistics=stats.sweep_statement(max(inside_n, 1), bad_n),
        counterexample=found.counterexample if found.found else bad_cex,
        details={"inside_ball": inside_n, "bitwise_identical": bitwise, "beyond_tolerance": bad_n,
                 "max_change_over_tolerance": max_inside, "outside_ball": outside_n,
                 "max_outside_change_over_u_max": max_outside,
                 "search": {"examples": found.examples, "counterexample": found.counterexample}},
    )


# ---- minimality (15) against OSQP -------------------------------------------------------------

#: Agreement tolerance with OSQP, relative to the block's scale (<= 1 after the exact rescaling):
#: OSQP at eps 1e-12 with polishing lands within ~1e-14 (measured); 1e-8 leaves four orders of
#: margin for ill-conditioned blocks while a suboptimal filter (say a multiplier off by 1e-6
#: relative) is caught.
QP_TOL = 1e-8


def minimality_classes(p: NDArray[np.float64], v: NDArray[np.float64], u_nom: NDArray[np.float64],
                       u_star: NDArray[np.float64], prm: FilterParams) -> tuple[NDArray[np.int8], Any, dict[str, Any]]:
    r"""Compare ``u_star`` with OSQP's solution of (15) for states with :math:`\|A\|^2 \ge \epsilon` (guarded).

    Codes: 0 agrees (within :data:`QP_TOL`), 1 filter suboptimal (farther from
    :math:`\tilde u` than OSQP's feasible point, beyond the tolerance: a counterexample), 2 the
    solver's point is worse or infeasible (a solver miss, not a counterexample).
    Returns codes, the scaled distance, and OSQP's info.
    """
    sx, sy, _ = _ext_saturate(u_nom, prm.u_max)
    st = np.stack([sx, sy], axis=1)
    mag = np.max(np.abs(st), axis=1)
    a, beta, eb, _, inv = _scaled_halfspace(p, v, prm, extra=mag)
    c = st * inv[:, None]
    z, _, info = _osqp_halfspace(a, beta.astype(np.float64), c.astype(np.float64))
    zs = u_star.astype(_DT) * inv[:, None]
    zq = z.astype(_DT)
    dist = np.sqrt(((zs - zq) ** 2).sum(axis=1))
    agree = dist <= QP_TOL
    A_ = a.astype(_DT)
    f_s = ((zs - c) ** 2).sum(axis=1) / 2
    f_q = ((zq - c) ** 2).sum(axis=1) / 2
    q_feas = A_[:, 0] * zq[:, 0] + A_[:, 1] * zq[:, 1] - beta >= -QP_TOL
    worse = q_feas & (f_s > f_q + QP_TOL)
    code = np.where(agree, 0, np.where(worse, 1, 2)).astype(np.int8)
    return code, dist, info


def minimality_claim(ctx: CheckContext, filter: FilterFn = safety_filter, *, n_states: int | None = None,
                     search_examples: int | None = None) -> Claim:
    """(14) is the solution of the QP (15): :math:`u^*` against OSQP on guarded states of every stratum."""
    prm = ctx.params
    m = (10_000 if ctx.quick else 100_000) if n_states is None else n_states
    # ~16% of the states are safeguard states (excluded below): sample 1.25 m, keep the first m guarded
    chunks = _chunks(allocate(math.ceil(1.25 * m)), ctx.rng("minimality"), prm)
    P, V, U, S = [], [], [], []
    for batch in chunks:
        _, _, _, guarded, _, _ = _guard_classes(batch.p, prm)
        ok_ = guarded & np.all(np.abs(batch.p) < 2.0**500, axis=1) & np.all(np.abs(batch.v) < 2.0**500, axis=1)
        P.append(batch.p[ok_])
        V.append(batch.v[ok_])
        U.append(batch.u_nom[ok_])
        S += [batch.stratum] * int(ok_.sum())
    p, v, u = np.vstack(P)[:m], np.vstack(V)[:m], np.vstack(U)[:m]
    S = S[:m]
    codes: list[NDArray[np.int8]] = []
    dists: list[Any] = []
    infos: list[dict[str, Any]] = []
    outs: list[NDArray[np.float64]] = []
    with ctx.progress.stage("minimality OSQP", total=len(p), unit="state") as bar:
        for lo in range(0, len(p), 50_000):
            sl = slice(lo, lo + 50_000)
            out = np.asarray(filter(p[sl], v[sl], u[sl], prm))
            try:
                code, dist, info = minimality_classes(p[sl], v[sl], u[sl], out, prm)
            except SolverError as err:  # a solver failure is a solver miss (code 2), not a counterexample
                code = np.full(len(out), 2, dtype=np.int8)
                dist = np.zeros(len(out))
                info = {"error": str(err)}
            codes.append(code)
            dists.append(dist)
            infos.append(info)
            outs.append(out)
            bar.advance(len(code))
    code = np.concatenate(codes) if codes else np.empty(0, dtype=np.int8)
    dist = np.concatenate(dists) if dists else np.empty(0)
    outs_ = np.vstack(outs) if outs else np.empty((0, 2))
    n_bad = int(np.count_nonzero(code == 1))
    n_miss = int(np.count_nonzero(code == 2))
    cex = None
    if n_bad:
        j = int(np.flatnonzero(code == 1)[0])
        cex = {"stratum": S[j], "p": p[j].tolist(), "v": v[j].tolist(), "u_nom": u[j].tolist(),
               "u_star": outs_[j].tolist(), "scaled_distance_to_qp": _f(dist[j])}

    def judge(s: State) -> tuple[bool, float, dict[str, Any]]:
        p1, v1, u1 = _one(s)
        _, _, _, guarded, _, _ = _guard_classes(p1, prm)
        if not bool(guarded[0]) or np.any(np.abs(p1) >= 2.0**500) or np.any(np.abs(v1) >= 2.0**500):
            return False, -math.inf, {}
        out = np.asarray(filter(p1, v1, u1, prm))
        try:
            c, d, _ = minimality_classes(p1, v1, u1, out, prm)
        except SolverError:
            return False, -math.inf, {}
        return int(c[0]) == 1, math.log10(_f(d[0]) + 1e-300), {"u_star": out[0].tolist(),
                                                              "scaled_distance_to_qp": _f(d[0])}

    budget = (50 if ctx.quick else 150) if search_examples is None else search_examples
    found = _search(prm, judge, seed=ctx.seed, max_examples=budget,
                    strata=("box", "activation-boundary", "safe-boundary", "anti-aligned", "feasibility-boundary"))
    ok = n_bad == 0 and not found.found
    md = _f(dist.max()) if len(dist) else 0.0
    return Claim(
        id="minimality",
        statement="(14) is the exact solution of (15): u* = argmin 1/2||u - u~||^2 s.t. A u >= b (checked where "
                  "||A||^2 >= eps)",
        verdict="confirmed" if ok else "refuted",
        method=f"OSQP (eps 1e-12, polished) on the block QP of {len(code):,} guarded stratified states, exactly "
               f"rescaled by powers of two; agreement tolerance {QP_TOL:g} of the block scale; + hypothesis search",
        states_checked=len(code) + found.examples,
        evidence=(f"u* equals OSQP's solution on {int(np.count_nonzero(code == 0)):,}/{len(code):,} states "
                  f"(max scaled distance {md:.2g}); filter suboptimal on {n_bad:,}; solver worse on {n_miss:,}; "
                  + found.summary()),
        worst_margin=QP_TOL - md, counterexample=found.counterexample if found.found else cex,
        kind="universal", statistics=stats.sweep_statement(max(len(code), 1), n_bad),
        details={"agree": int(np.count_nonzero(code == 0)), "filter_suboptimal": n_bad, "solver_worse": n_miss,
                 "max_scaled_distance": md, "osqp": infos,
                 "search": {"examples": found.examples, "counterexample": found.counterexample}},
    )


# ---- registration -----------------------------------------------------------------------------

# thm-II.2 and prop-II.4 are combined with their proofs (proofs/feasibility.py): --check sweep runs them too.
@register_check("sweep", order=300, needs=("proofs-feasibility",))
def check_sweep(ctx: CheckContext) -> list[Claim]:
    """thm-II.2 (A u* >= b) and prop-II.4 (test (18)) on ctx.states stratified states each, one pass."""
    return sweep_claims(ctx)


@register_check("sat-bound", order=320)
def check_sat_bound(ctx: CheckContext) -> list[Claim]:
    """The saturation bound (13) ||u~|| <= U_max, swept and searched."""
    return [sat_bound_claim(ctx)]


@register_check("norm-exceedance", order=330)
def check_norm_exceedance(ctx: CheckContext) -> list[Claim]:
    """How often, how far and where ||u*|| > U_max (Section II-F), per stratum."""
    return [norm_exceedance_claim(ctx)]


@register_check("idempotence", order=340)
def check_idempotence(ctx: CheckContext) -> list[Claim]:
    """Filtering u* again changes nothing where ||u*|| <= U_max (exact vs float64)."""
    return [idempotence_claim(ctx)]


@register_check("minimality", order=350)
def check_minimality(ctx: CheckContext) -> list[Claim]:
    """u* solves the QP (15), against OSQP."""
    return [minimality_claim(ctx)]
