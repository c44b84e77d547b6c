"""Statistics of the table: collision rates with Wilson intervals and the mean intervention."""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any

import numpy as np
from scipy import stats

from cbfverify.errors import InvalidArgument
from cbfverify.montecarlo.simulate import MOMENT_FIELDS, RowResult, RowSummary

__all__ = ["INTERVENTION_READINGS", "MeanSummary", "RateSummary", "mean_intervention", "rate", "wilson_interval"]


#: Mean-intervention readings: (reference command, steps averaged over).
#: ``nominal``: :math:`\\|u - u_{nom}\\|`; ``saturated``: :math:`\\|u - \\tilde u\\|`. ``all``: every step of
#: every successful (non-colliding) trial; ``active``: only the steps where the filter changed
#: :math:`\\tilde u` (pooled over successful trials).
INTERVENTION_READINGS: tuple[tuple[str, str], ...] = (
    ("nominal", "all"), ("nominal", "active"), ("saturated", "all"), ("saturated", "active"),
)


@dataclass(frozen=True, slots=True)
class RateSummary:
    """A collision count with its 95% Wilson interval."""

    collisions: int
    trials: int
    rate: float
    ci95: tuple[float, float]

    def contains(self, value: float, decimals: int | None = None) -> bool:
        """Whether ``value`` (printed with ``decimals`` decimals, i.e. +-0.5 10^-decimals) meets the interval."""
        half = 0.0 if decimals is None else 0.5 * 10.0 ** (-decimals)
        return self.ci95[0] <= value + half and value - half <= self.ci95[1]

    def to_dict(self) -> dict[str, Any]:
        """``{"collisions", "rate", "ci95", "trials"}``."""
        return {"collisions": self.collisions, "rate": self.rate, "ci95": list(self.ci95), "trials": self.trials}


def wilson_interval(k: int, n: int, confidence: float = 0.95) -> tuple[float, float]:
    r"""Wilson score interval for a binomial proportion ``k / n`` (no continuity correction).

    .. math::
        \frac{\hat p + z^2/2n \pm z\sqrt{\hat p(1-\hat p)/n + z^2/4n^2}}{1 + z^2/n}

    Computed by ``scipy.stats.binomtest(k, n).proportion_ci(method="wilson")``.
    """
    if n < 1 or not 0 <= k <= n:
        raise InvalidArgument(f"need 0 <= k <= n and n >= 1, got k={k!r}, n={n!r}")
    ci = stats.binomtest(int(k), int(n)).proportion_ci(confidence_level=confidence, method="wilson")
    return (float(ci.low), float(ci.high))


def rate(result: RowResult | RowSummary) -> RateSummary:
    """Collision count, rate and 95% Wilson interval of one row."""
    k = result.collisions if isinstance(result, RowSummary) else int(np.count_nonzero(result.collided))
    n = len(result)
    return RateSummary(k, n, k / n, wilson_interval(k, n))


@dataclass(frozen=True, slots=True)
class MeanSummary:
    """A mean with a 95% interval (Student t over trials, or the delta method for a ratio)."""

    reading: str
    mean: float
    ci95: tuple[float, float]
    trials: int
    steps: int
    #: Standard deviation of the per-trial quantity the interval is over (``all``: the per-trial
    #: means; ``active``: the delta-method residuals, scaled to the ratio); ``None`` if unknown.
    sd: float | None = None

    def contains(self, value: float, decimals: int | None = None) -> bool:
        """Whether ``value`` printed with ``decimals`` decimals is compatible with the interval."""
        half = 0.0 if decimals is None else 0.5 * 10.0 ** (-decimals)
        return self.ci95[0] <= value + half and value - half <= self.ci95[1]

    def to_dict(self) -> dict[str, Any]:
        """JSON-ready dictionary; a statistic undefined for these trials (NaN) is ``null``, as :meth:`text` says."""
        def defined(x: float | None) -> float | None:
            return x if x is not None and math.isfinite(x) else None

        return {"reading": self.reading, "mean": defined(self.mean), "ci95": [defined(x) for x in self.ci95],
                "trials": self.trials, "steps": self.steps, "sd": defined(self.sd)}

    def text(self) -> str:
        """``mean [lo, hi]`` with 4 decimals; ``undefined`` where :meth:`to_dict` has ``null``, with the reason."""
        if not math.isfinite(self.mean):
            return f"undefined ({_why_undefined(self.trials, self.steps)})"
        if not (math.isfinite(self.ci95[0]) and math.isfinite(self.ci95[1])):
            return f"{self.mean:.4f} [undefined: {self.trials} successful trial, no spread to estimate]"
        return f"{self.mean:.4f} [{self.ci95[0]:.4f}, {self.ci95[1]:.4f}]"


def _why_undefined(trials: int, steps: int) -> str:
    if trials == 0:
        return "no successful trial"
    return "no active step" if steps == 0 else "not finite"


def mean_intervention(result: RowResult | RowSummary, reference: str = "nominal", steps: str = "all",
                      n_steps: int | None = None) -> MeanSummary:
    r"""Mean intervention magnitude over the successful (non-colliding) trials of one row.

    ``reference``: ``nominal`` for :math:`\|u - u_{nom}\|`, ``saturated`` for :math:`\|u - \tilde u\|`.
    ``steps``: ``all`` averages over every step of every successful trial (all trials have the
    same number of steps, so this is the mean of the per-trial means; 95% Student t interval
    over trials, which are independent); ``active`` pools the steps where the filter changed
    :math:`\tilde u` (a ratio of two trial-level sums; 95% interval by the delta method).

    Computed from the moments of a :class:`RowSummary` (a :class:`RowResult` is summarised first), so
    a row run in chunks and the same row run at once give the same figures up to rounding.
    """
    if reference not in ("nominal", "saturated") or steps not in ("all", "active"):
        raise InvalidArgument(f"reading ({reference!r}, {steps!r}) must be in {INTERVENTION_READINGS}")
    s = result if isinstance(result, RowSummary) else RowSummary.of(result, keep=False)
    m = s.successes
    name = f"{reference}/{steps}"
    undefined = (math.nan, math.nan)
    if m == 0:
        return MeanSummary(name, math.nan, undefined, 0, 0)
    col = MOMENT_FIELDS.index
    z975 = float(stats.norm.ppf(0.975))
    if steps == "all":
        j = col("int_nominal" if reference == "nominal" else "int_saturated")
        mean = float(s.mean[j])
        nst = m * (n_steps or 0)
        if m == 1:
            # One trial: its mean is defined (over its steps), a spread and an interval are not.
            return MeanSummary(name, mean, undefined, m, nst)
        sd = math.sqrt(max(float(s.comoment[j, j]), 0.0) / (m - 1))
        se = sd / math.sqrt(m)
        t = float(stats.t.ppf(0.975, m - 1))
        return MeanSummary(name, mean, (mean - t * se, mean + t * se), m, nst, sd)
    a = col("active_nominal" if reference == "nominal" else "active_saturated")
    c = col("active_steps")
    if s.active_steps_total == 0:
        return MeanSummary(name, math.nan, undefined, m, 0)
    cbar = float(s.mean[c])
    ratio = float(s.mean[a]) / cbar
    if m == 1:
        return MeanSummary(name, ratio, undefined, m, s.active_steps_total)
    # Delta method for a ratio of means: Var(R) ~ Var(s - R c) / (m cbar^2); the residuals have mean 0,
    # and their sum of squares is the quadratic form of the centred cross-products.
    ss = float(s.comoment[a, a] - 2.0 * ratio * s.comoment[a, c] + ratio * ratio * s.comoment[c, c])
    sd = math.sqrt(max(ss, 0.0) / (m - 1)) / cbar
    se = sd / math.sqrt(m)
    return MeanSummary(name, ratio, (ratio - z975 * se, ratio + z975 * se), m, s.active_steps_total, sd)
