"""The paper's speed claim (Section V-D, Fig. 4) and the generated C filter's self-check.

``latency-500x`` (subject: paper)
    "approximately 500x faster than a standard QP-based implementation (OSQP) solving
    the same constrained problem" (the abstract; 1664.876/3.34 ≈ 498.5 in Section V-D).
    Measured here as ``mean(osqp-fresh) / mean(closed-form-python)`` in one process on
    the same states (:mod:`cbfverify.bench`), the paper's statistic, in each of ``k``
    repeated runs. The paper's 3.34 µs is a Python measurement of a Numba-compiled filter
    called once per timestep, which is what ``closed-form-python`` times
    (:func:`cbfverify.scalar_filter` bound once, called per state from Python);
    ``osqp-fresh`` is the paper's protocol (problem data and solver object built inside the
    timed call, joint problem (17), no warm start).
    **Reading of "approximately 500x"**: within a factor :data:`FACTOR` = 2 of
    :data:`TARGET` = 500, the band [250, 1000] (both a much smaller and a much larger
    speed-up contradict "approximately 500x"; the factor is the reading, stated, not fitted).
    **Test** (:func:`cbfverify.stats.ratio_in_band`): the distribution-free 95 % interval of
    the median run ratio from ``k`` runs (:data:`RUNS`, :data:`RUNS_QUICK`); reproduced when
    it lies inside the band, not-reproduced when it lies outside, inconclusive when it
    straddles 250 or 1000. A single noisy ratio no longer decides the verdict. It is still a
    timing: the row is marked timing-dependent, with the machine in ``details``.

``claim-sub-microsecond`` (subject: paper)
    "deterministic sub-microsecond execution [times] ... with minimal jitter" (Section I, line 17;
    contribution 6, line 26; Sections VI-VII, lines 286 and 292). Read as: the filter's mean
    execution time per call, measured as the paper measures it (``closed-form-python``: one call
    from Python per state), is below 1 µs. **Test** (:func:`cbfverify.stats.median_below`): the
    95 % interval of the median over the ``k`` runs of ``latency-500x`` of each run's mean, against
    1 µs. "Deterministic" and "minimal jitter" state no threshold: the row reports the spread
    (std, p99, max / median) and the paper's own Fig. 4 figures (mean 3.34 µs, std 3.73 µs, max
    144 µs) beside it, and judges neither. Timing-dependent.

``codegen-c-equals-reference`` (subject: toolkit)
    The casadi-generated C filter (:mod:`cbfverify.codegen`) equals
    :func:`cbfverify.safety_filter` bit for bit on every stratum of
    :func:`cbfverify.sampling.sample_all`. Omitted (no row) when no C compiler exists,
    since nothing of the toolkit's can then be checked.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Callable, Sequence
from typing import Any

from cbfverify import bench, codegen, stats
from cbfverify.claims import Claim
from cbfverify.errors import InvalidArgument, SolverError, VerificationError
from cbfverify.params import FilterParams
from cbfverify.verify import CheckContext, register_check

__all__ = ["FACTOR", "PAPER_CLOSED_FORM_US", "PAPER_OSQP_US", "RUNS", "RUNS_QUICK", "SUB_MICROSECOND_US", "TARGET",
           "latency_claim", "sub_microsecond_claim"]

#: The paper's Fig. 4 means (compared against, never used to decide).
PAPER_OSQP_US = 1664.876
PAPER_CLOSED_FORM_US = 3.34
#: The paper's Fig. 4 spread of the closed-form filter (compared against, never used to decide).
PAPER_CLOSED_FORM_STD_US = 3.73
PAPER_CLOSED_FORM_MAX_US = 144.0
#: "sub-microsecond": the bound on the mean execution time per call [µs].
SUB_MICROSECOND_US = 1.0
#: "approximately 500x" and the tolerance factor of its reading: the band [250, 1000].
TARGET = 500.0
FACTOR = 2.0
#: Repeated benchmark runs: 7 (6 under --quick, the fewest whose extremes bracket the median at
#: 95 %: 1 - 2/2^6 = 96.9 %; 7 gives 98.4 %, and the same interval [min, max]).
RUNS = 7
RUNS_QUICK = stats.min_repeats(stats.CONFIDENCE)

_STATEMENT = ("The closed-form filter is approximately 500x faster on average than OSQP solving the joint problem "
              "(17) from scratch per call (paper: 1664.876 us / 3.34 us = 498.5, Fig. 4)")


def latency_claim(results: bench.BenchResult | Sequence[bench.BenchResult], *, target: float = TARGET,
                  factor: float = FACTOR) -> Claim:
    """The ``latency-500x`` row from ``k`` benchmark runs (pure: tests feed it fake timing tables).

    Each run gives ``mean(osqp-fresh) / mean(closed-form-python)``; the verdict is
    :func:`cbfverify.stats.ratio_in_band` on those ratios and the band
    ``[target / factor, target * factor]``. Inconclusive when either method was not timed, or
    when fewer than :func:`cbfverify.stats.min_repeats` runs timed both. The first run's
    other ratios (numpy, C, the half-space QP) are reported in ``details``.
    """
    runs = [results] if isinstance(results, bench.BenchResult) else list(results)
    if not runs:
        raise InvalidArgument("results must hold at least one benchmark run")
    result = runs[0]
    low, high = target / factor, target * factor
    ratios = [r for r in (bench.summary_ratio(x, "osqp-fresh", bench.BASELINE) for x in runs) if r is not None]
    ratio = ratios[0] if ratios else None
    means = {m.id: m.mean_us for m in result.methods if m.mean_us is not None}
    details: dict[str, Any] = {
        "criterion": f"95% order-statistic interval of the median over runs of mean(osqp-fresh) / "
                     f"mean(closed-form-python) inside [{low:g}, {high:g}]",
        "reading": f"'approximately {target:g}x' read as within a factor {factor:g}: [{low:g}, {high:g}]",
        "measured_ratio": ratio,
        "run_ratios": ratios,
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
        "runs": len(runs),
        "machine": {k: result.machine.get(k) for k in ("cpu", "cpu_count", "python", "osqp", "platform")},
        "note": "timing-dependent: the verdict reflects this machine and its load at the time of the run",
    }
    method = (f"cbfverify.bench, {len(runs)} runs x {result.config.calls} calls per method in one process on the "
              "same states; ratio of means per run, interval for the median run ratio")
    common: dict[str, Any] = {"id": "latency-500x", "statement": _STATEMENT, "method": method, "kind": "timing",
                              "states_checked": result.config.calls * len(runs), "details": details,
                              "timing_dependent": True}
    need = stats.min_repeats(stats.CONFIDENCE)
    if len(ratios) < need:
        why = ("osqp-fresh or closed-form-python was not timed" if not ratios else
               f"{len(ratios)} run(s) of {ratio:.4g}x: at least {need} are needed for a 95% interval of the median")
        return Claim(verdict="inconclusive", evidence=why, statistics=f"no interval: {why}", **common)
    test = stats.ratio_in_band(ratios, low, high, label="osqp-fresh / closed-form-python")
    details["test"] = test.to_dict()
    med = _median_ratio(result)
    details["median_ratio_first_run"] = med
    assert test.interval is not None
    evidence = (f"osqp-fresh / closed-form-python over {len(ratios)} runs: median {test.estimate:.4g}x "
                f"[{test.interval.low:.4g}, {test.interval.high:.4g}], {test.statement.rsplit('; ', 1)[1]}; "
                f"paper 498.5x; first run {means['osqp-fresh']:.4g} us / {means[bench.BASELINE]:.3g} us")
    return Claim(verdict=test.verdict, evidence=evidence, statistics=test.statement,  # type: ignore[arg-type]
                 worst_margin=None, **common)


def sub_microsecond_claim(results: Sequence[bench.BenchResult]) -> Claim:
    """The ``claim-sub-microsecond`` row from the runs of ``latency-500x`` (pure: tests feed it fake tables)."""
    runs = list(results)
    timed = [b for b in (_baseline(r) for r in runs) if b is not None]
    means = [m for m in (b.mean_us for b in timed) if m is not None and m > 0]
    common: dict[str, Any] = {
        "id": "claim-sub-microsecond", "kind": "timing", "timing_dependent": True,
        "statement": "deterministic sub-microsecond execution with minimal jitter (lines 17, 26, 286, 292): the "
                     "closed-form filter's mean execution time per call is below 1 us",
        "method": f"cbfverify.bench closed-form-python (one call from Python per state, the paper's measurement), "
                  f"{len(means)} runs; interval for the median of the run means against {SUB_MICROSECOND_US:g} us",
        "states_checked": sum(r.config.calls for r in runs)}
    paper = (f"the paper's own Fig. 4: mean {PAPER_CLOSED_FORM_US:g} us, std {PAPER_CLOSED_FORM_STD_US:g} us, max "
             f"{PAPER_CLOSED_FORM_MAX_US:g} us (its mean is not below 1 us, its std exceeds its mean)")
    need = stats.min_repeats(stats.CONFIDENCE)
    if len(means) < need:
        why = f"{len(means)} run(s) timed closed-form-python: at least {need} are needed for a 95% interval"
        return Claim(verdict="inconclusive", evidence=f"{why}; {paper}", statistics=f"no interval: {why}",
                     details={"run_means_us": means}, **common)
    test = stats.median_below(means, SUB_MICROSECOND_US, label="mean per call", unit=" us")
    first = _baseline(runs[0])
    assert first is not None
    spread = {k: first.stat(k) for k in ("p50", "std", "p99", "max")}
    p50 = spread["p50"] or float("nan")
    jitter = (f"first run's {first.calls:,} calls: median {p50:.3g} us, std {spread['std']:.3g} us, p99 "
              f"{spread['p99']:.3g} us, max {spread['max']:.3g} us ({(spread['max'] or 0) / p50:.0f}x the median; "
              "on a general-purpose OS a call can be preempted: 'deterministic' and 'minimal jitter' state no "
              "threshold and are not judged)")
    return Claim(verdict=test.verdict, statistics=test.statement,  # type: ignore[arg-type]
                 evidence=f"{test.statement}; {jitter}; {paper}",
                 details={"test": test.to_dict(), "run_means_us": means, "spread_first_run_us": spread,
                          "paper_us": {"mean": PAPER_CLOSED_FORM_US, "std": PAPER_CLOSED_FORM_STD_US,
                                       "max": PAPER_CLOSED_FORM_MAX_US},
                          "note": "timing-dependent: the verdict reflects this machine and its load"},
                 **common)


def _baseline(result: bench.BenchResult) -> bench.MethodResult | None:
    try:
        m = result.method(bench.BASELINE)
    except KeyError:
        return None
    return m if m.mean_us is not None else None


def _rechecker(cmp: codegen.Comparison, cf: codegen.CFilter) -> Callable[[Claim], bool]:
    def recheck(_claim: Claim) -> bool:
        return cmp.recheck(cf)

    return recheck


def _refused_again(params: FilterParams) -> bool:
    """Whether :func:`cbfverify.codegen.c_filter` still refuses the library for ``params`` (the row's recheck)."""
    try:
        codegen.c_filter(params)
    except VerificationError:
        return True
    return False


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
    runs = [bench.run_bench(cfg, progress=ctx.progress)]
    # The repeated runs time only the two methods of the ratio, on the same states: k measurements
    # of one quantity, so the verdict rests on an interval for its median, not on one noisy ratio.
    again = dataclasses.replace(cfg, methods=("closed-form-python", "osqp-fresh"))
    for _ in range(1, RUNS_QUICK if ctx.quick else RUNS):
        runs.append(bench.run_bench(again, progress=ctx.progress))
    claims.append(latency_claim(runs))
    claims.append(sub_microsecond_claim(runs))
    if have_cc:
        try:
            claims.append(_codegen_claim(ctx))
        except codegen.CompilerUnavailable:
            pass  # a compiler that is found but cannot run: closed-form-c already says so
    return claims


def _codegen_claim(ctx: CheckContext) -> Claim:
    """``codegen-c-equals-reference``: every batch loop this CPU runs equals safety_filter bit for bit."""
    per = 300 if ctx.quick else 2000
    common = {"id": "codegen-c-equals-reference", "kind": "universal", "subject": "toolkit",
              "statement": "the casadi-generated C filter (cbfverify.codegen) equals safety_filter bit for bit"}
    try:
        first = codegen.c_filter(ctx.params)
    except VerificationError as err:
        # The library's own self-check (13 canary states) found a state where it differs, and
        # c_filter refused it: that is this row's answer, refuted, not a toolkit error (at
        # u_max = 1 casadi rewrites u_x * (1 / m) as u_x / m, one rounding where the reference
        # has two; the whole latency check, its timing row too, used to end in an error).
        return Claim(verdict="refuted", method="the library's self-check on the canary states (cbfverify._canary) "
                     "before any use", states_checked=13, evidence=f"refused by its self-check: {err}",
                     counterexample={"self_check": str(err)}, details={"refused": True},
                     recheck=lambda _claim: _refused_again(ctx.params), **common)  # type: ignore[arg-type]
    except SolverError as err:
        # Not built at all (no directory it could be built in safely, a failed compilation): no
        # evidence either way, and the latency rows beside it still stand.
        return Claim(verdict="inconclusive", method="cbfverify.codegen.c_filter", states_checked=0,
                     evidence=f"the C filter could not be built here: {err}", details={"built": False},
                     **common)  # type: ignore[arg-type]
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
        **common,  # type: ignore[arg-type]
        verdict="confirmed" if failed is None else "refuted",
        method=f"bitwise comparison on sample_all ({per} states per stratum) for each batch loop this CPU runs "
               f"({variants}), {' '.join(codegen.CFLAGS)}",
        states_checked=states,
        evidence=f"bitwise equal on every state, loops {variants}" if failed is None else
        f"{mismatches} of {states} states differ (first in the {failed[1].variant} loop, "
        f"max |diff| {failed[0].max_abs_diff:.3g})",
        counterexample=None if failed is None else {**(failed[0].first or {}), "variant": failed[1].variant},
        details={"per_variant_mismatches": per_variant, "default_variant": first.variant,
                 "library": first.library.name},
        recheck=_rechecker(*shown),
    )
