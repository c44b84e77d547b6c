"""The paper's speed claim (Section V-D, Fig. 4) and the generated C filter's self-check.

``latency-500x`` (subject: paper)
    "approximately 500x faster than a standard QP-based implementation (OSQP) solving
    the same constrained problem" (the abstract; 1664.876/3.34 ≈ 498.5 in Section V-D).
    Measured here as ``mean(osqp-fresh) / mean(closed-form-python)`` in one process on
    the same states (:mod:`cbfverify.bench`). The paper's 3.34 µs is a Python
    measurement of a Numba-compiled filter called once per timestep, which is what
    ``closed-form-python`` times (:func:`cbfverify.scalar_filter` bound once, called per
    state from Python); ``osqp-fresh`` is the paper's protocol (problem data and solver
    object built inside the timed call, joint problem (17), no warm start).
    **Criterion**: reproduced when the measured ratio lies within a factor
    :data:`FACTOR` = 2 of :data:`TARGET` = 500, i.e. in [250, 1000]; otherwise
    not-reproduced (both a much smaller and a much larger speed-up contradict
    "approximately 500x"). The verdict depends on the machine and its load: it is a
    timing, recorded with the machine in ``details``.

``codegen-c-equals-reference`` (subject: toolkit)
    The casadi-generated C filter (:mod:`cbfverify.codegen`) equals
    :func:`cbfverify.safety_filter` bit for bit on every stratum of
    :func:`cbfverify.sampling.sample_all`. Omitted (no row) when no C compiler exists,
    since nothing of the toolkit's can then be checked.
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Any

from cbfverify import bench, codegen
from cbfverify.claims import Claim
from cbfverify.verify import CheckContext, register_check

__all__ = ["FACTOR", "PAPER_CLOSED_FORM_US", "PAPER_OSQP_US", "TARGET", "latency_claim"]

#: The paper's Fig. 4 means (compared against, never used to decide).
PAPER_OSQP_US = 1664.876
PAPER_CLOSED_FORM_US = 3.34
#: "approximately 500x" and the tolerance factor of the criterion.
TARGET = 500.0
FACTOR = 2.0

_STATEMENT = ("The closed-form filter is approximately 500x faster on average than OSQP solving the joint problem "
              "(17) from scratch per call (paper: 1664.876 us / 3.34 us = 498.5, Fig. 4)")


def latency_claim(result: bench.BenchResult, *, target: float = TARGET, factor: float = FACTOR) -> Claim:
    """The ``latency-500x`` row from a benchmark result (pure: tests feed it fake timing tables).

    Reproduced iff ``target / factor <= mean(osqp-fresh) / mean(closed-form-python) <= target * factor``;
    inconclusive when either method was not timed.
    """
    ratio = bench.summary_ratio(result, "osqp-fresh", bench.BASELINE)
    means = {m.id: m.mean_us for m in result.methods if m.mean_us is not None}
    details: dict[str, Any] = {
        "criterion": f"{target / factor:g} <= mean(osqp-fresh) / mean(closed-form-python) <= {target * factor:g}",
        "measured_ratio": ratio,
        "paper_ratio": PAPER_OSQP_US / PAPER_CLOSED_FORM_US,
        "paper_means_us": {"closed-form": PAPER_CLOSED_FORM_US, "osqp-fresh": PAPER_OSQP_US},
        "means_us": means,
        "other_ratios": {f"osqp-fresh/{k}": bench.summary_ratio(result, "osqp-fresh", k)
                         for k in ("closed-form-numpy", "closed-form-c") if k in means}
        | ({"osqp-halfspace/closed-form-python (like-for-like, (15))":
            bench.summary_ratio(result, "osqp-halfspace", bench.BASELINE)} if "osqp-halfspace" in means else {}),
        "osqp_fresh_max_abs_error_vs_17": next((m.max_abs_error_vs_reference for m in result.methods
                                                if m.id == "osqp-fresh"), None),
        "calls": result.config.calls,
        "machine": {k: result.machine.get(k) for k in ("cpu", "cpu_count", "python", "osqp", "platform")},
        "note": "timing-dependent: the verdict reflects this machine and its load at the time of the run",
    }
    method = (f"cbfverify.bench, {result.config.calls} calls per method in one process on the same states; "
              f"ratio of means")
    if ratio is None:
        return Claim(id="latency-500x", statement=_STATEMENT, verdict="inconclusive", method=method,
                     states_checked=result.config.calls, evidence="osqp-fresh or closed-form-python was not timed",
                     details=details, timing_dependent=True)
    ok = target / factor <= ratio <= target * factor
    cf, qp = means[bench.BASELINE], means["osqp-fresh"]
    # The median ratio is reported beside the verdict (which uses means, the paper's statistic):
    # on a shared machine one preempted call can move a mean of microsecond calls by several x.
    med = _median_ratio(result)
    details["median_ratio"] = med
    evidence = (f"osqp-fresh {qp:.4g} us / closed-form-python {cf:.3g} us = {ratio:.4g}x "
                f"({'within' if ok else 'outside'} [{target / factor:g}, {target * factor:g}]; paper 498.5x"
                + (f"; medians: {med:.4g}x)" if med is not None else ")"))
    return Claim(id="latency-500x", statement=_STATEMENT, verdict="reproduced" if ok else "not-reproduced",
                 method=method, states_checked=result.config.calls, evidence=evidence,
                 worst_margin=None, details=details, timing_dependent=True)


def _rechecker(cmp: codegen.Comparison, cf: codegen.CFilter) -> Callable[[Claim], bool]:
    def recheck(_claim: Claim) -> bool:
        return cmp.recheck(cf)

    return recheck


def _median_ratio(result: bench.BenchResult) -> float | None:
    try:
        a, b = result.method("osqp-fresh").stat("p50"), result.method(bench.BASELINE).stat("p50")
    except KeyError:
        return None
    return None if a is None or b is None or b <= 0 else a / b


@register_check("latency", order=600)
def check_latency(ctx: CheckContext) -> list[Claim]:
    """Speed-up over OSQP (Fig. 4) and the generated C filter's bitwise equality."""
    claims: list[Claim] = []
    # --quick: 200 calls (a few seconds of OSQP); default: the paper's 1000 trials.
    calls = 200 if ctx.quick else 1000
    methods = ["closed-form-python", "closed-form-numpy", "osqp-fresh", "osqp-halfspace"]
    have_cc = codegen.find_compiler() is not None
    if have_cc:
        methods.insert(2, "closed-form-c")
    cfg = bench.BenchConfig(calls=calls, batches=20 if ctx.quick else 100, seed=ctx.seed, methods=tuple(methods),
                            params=ctx.params, min_seconds=0.3 if ctx.quick else 1.0)
    claims.append(latency_claim(bench.run_bench(cfg, progress=ctx.progress)))
    if have_cc:
        try:
            claims.append(_codegen_claim(ctx))
        except codegen.CompilerUnavailable:
            pass  # a compiler that is found but cannot run: closed-form-c already says so
    return claims


def _codegen_claim(ctx: CheckContext) -> Claim:
    """``codegen-c-equals-reference``: every batch loop this CPU runs equals safety_filter bit for bit."""
    per = 300 if ctx.quick else 2000
    first = codegen.c_filter(ctx.params)
    states, mismatches = 0, 0
    per_variant: dict[str, dict[str, int]] = {}
    failed: tuple[codegen.Comparison, codegen.CFilter] | None = None
    last: tuple[codegen.Comparison, codegen.CFilter] | None = None
    for variant in first.runnable:
        cf = first if variant == first.variant else codegen.c_filter(ctx.params, variant=variant)
        cmp = codegen.compare_with_reference(cf, ctx.rng(f"codegen-c-{variant}"), per_stratum=per)
        states += cmp.states
        mismatches += cmp.mismatches
        per_variant[variant] = cmp.per_stratum
        last = (cmp, cf)
        if failed is None and not cmp.equal:
            failed = (cmp, cf)
    variants = ", ".join(first.runnable)
    shown = failed or last  # the comparison whose first mismatch (if any) the row carries
    assert shown is not None  # runnable always holds the baseline loop
    return Claim(
        id="codegen-c-equals-reference",
        statement="the casadi-generated C filter (cbfverify.codegen) equals safety_filter bit for bit",
        verdict="confirmed" if failed is None else "refuted",
        method=f"bitwise comparison on sample_all ({per} states per stratum) for each batch loop this CPU runs "
               f"({variants}), {' '.join(codegen.CFLAGS)}",
        states_checked=states, subject="toolkit",
        evidence=f"bitwise equal on every state, loops {variants}" if failed is None else
        f"{mismatches} of {states} states differ (first in the {failed[1].variant} loop, "
        f"max |diff| {failed[0].max_abs_diff:.3g})",
        counterexample=None if failed is None else {**(failed[0].first or {}), "variant": failed[1].variant},
        details={"per_variant_mismatches": per_variant, "default_variant": first.variant,
                 "library": first.library.name},
        recheck=_rechecker(*shown),
    )
